"""Trained runs: self-contained, loaded without pickles, resumed only as they were; the transfer
check that can fail; datasets that name the env; files with the user's umask."""

import json
import os
import stat

import numpy as np
import pytest

pytest.importorskip("d3rlpy")
pytest.importorskip("minari")

from grasp_twin.learning.collect import CollectConfig, collect_dataset
from grasp_twin.learning.datasets import load_episodes_of
from grasp_twin.learning.offline import IQLSettings, make_iql, train_iql
from grasp_twin.learning.runs import RunError, load_run
from grasp_twin.model.settings import SettingError


@pytest.fixture(autouse=True)
def _minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def _collect(dataset_id, n, steps=30):
    return collect_dataset(dataset_id, CollectConfig(oracle="pid", episodes=n, max_steps=steps))


TINY = IQLSettings(updates=6, checkpoint_every=3, batch_size=16, hidden=(16, 16))


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_files_get_the_permissions_of_the_umask(tmp_path, mask, mode):
    from grasp_twin.model.atomic import write_json_atomic, write_text_atomic

    old = os.umask(mask)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
        write_json_atomic(tmp_path / "b.json", {"a": 1})
    finally:
        os.umask(old)
    for name in ("a.txt", "b.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode
    assert json.loads((tmp_path / "b.json").read_text()) == {"a": 1}


def test_settings_records_refuse_wrong_types_and_ranges():
    from grasp_twin.learning.online import TD3Settings

    with pytest.raises(SettingError, match=r"IQLSettings.updates must be ≥ 1 \[updates\], got 0"):
        IQLSettings(updates=0)
    with pytest.raises(SettingError, match="IQLSettings.hidden"):
        IQLSettings(hidden=(256, -1))
    with pytest.raises(SettingError, match=r"IQLSettings.discount_horizon must be > 0 \[s\], got 0.0"):
        IQLSettings(discount_horizon=0.0)
    with pytest.raises(SettingError, match=r"IQLSettings.n_steps must be ≥ 1 \[transitions\], got 0"):
        IQLSettings(n_steps=0)
    with pytest.raises(TypeError, match="gamma"):  # the discount is set by its horizon in seconds
        IQLSettings(gamma=0.99)
    with pytest.raises(SettingError, match=r"TD3Settings.steps must be ≥ 1 \[env steps\], got -1"):
        TD3Settings(steps=-1)
    with pytest.raises(SettingError, match="TD3Settings.batch_size must be an integer"):
        TD3Settings(batch_size=2.5)
    with pytest.raises(SettingError, match="CollectConfig.episodes"):
        CollectConfig(episodes=0)
    with pytest.raises(ValueError, match="unknown setting"):
        CollectConfig(oracle="pid", oracle_settings={"nope": 1})
    assert IQLSettings(hidden=[8, 8]).hidden == (8, 8)  # JSON gives lists


def test_a_dataset_names_the_namespaced_entry_point_and_its_identity():
    _, ds = _collect("grasp/e-v0", 1, 10)
    assert ds.spec.env_spec.entry_point == "grasp_twin.model.task.env:GraspForceEnv"
    meta = json.loads(ds.storage.metadata["description"])
    assert meta["entry_point"] == "grasp_twin.model.task.env:GraspForceEnv" and meta["oracle"] == "pid"
    assert meta["env_config"]["max_steps"] == 10 and meta["seeds"] == [0, 1]


def test_a_trained_policy_does_not_change_when_episodes_are_added_to_its_dataset(tmp_path):
    _collect("grasp/grow-v0", 2)
    eps, ident = load_episodes_of("grasp/grow-v0")
    train_iql(eps, TINY, tmp_path / "iql", dataset_id=ident["id"])
    obs = np.stack([e["observations"][5] for e in eps]).astype(np.float32)
    before = load_run(tmp_path / "iql").algo.predict(obs)
    _collect("grasp/grow-v0", 5)  # same settings, three more episodes
    eps2, ident2 = load_episodes_of("grasp/grow-v0")
    assert ident2["episodes"] == 5 and ident2["digest"] != ident["digest"]
    # the premise: scalers fitted on the grown dataset differ, so recomputing them at load would change actions
    refit = make_iql(TINY, np.concatenate([e["observations"][:-1] for e in eps2]), 24.0)
    run = load_run(tmp_path / "iql")
    assert not np.allclose(refit.observation_scaler.mean, run.algo.observation_scaler.mean)
    assert np.array_equal(run.algo.predict(obs), before)
    assert run.kind == "iql" and run.dataset["digest"] == ident["digest"]


def test_resuming_with_other_settings_or_another_dataset_is_refused(tmp_path):
    from dataclasses import replace

    _collect("grasp/r-v0", 2)
    eps, ident = load_episodes_of("grasp/r-v0")
    train_iql(eps, TINY, tmp_path / "iql", stop_after=3, dataset_id=ident["id"])
    with pytest.raises(RunError, match=r"settings.learning_rate: recorded 0.0003, now 0.001"):
        train_iql(eps, replace(TINY, learning_rate=1e-3), tmp_path / "iql", dataset_id=ident["id"])
    changed = [dict(e) for e in eps]
    changed[1]["rewards"] = changed[1]["rewards"] * 2  # same counts, other data
    with pytest.raises(RunError, match="dataset.digest: recorded"):
        train_iql(changed, TINY, tmp_path / "iql", dataset_id=ident["id"])
    with pytest.raises(RunError, match="dataset.episodes: recorded 2, now 1"):
        train_iql(eps[:1], TINY, tmp_path / "iql", dataset_id=ident["id"])
    assert train_iql(eps, TINY, tmp_path / "iql", dataset_id=ident["id"])["updates"] == 6  # as it was: resumes


def test_resuming_td3_with_other_settings_is_refused(tmp_path):
    from grasp_twin.learning.online import TD3Settings, train_td3

    _collect("grasp/t3-v0", 1, 20)
    eps, ident = load_episodes_of("grasp/t3-v0")
    iql = train_iql(eps, TINY, tmp_path / "iql", dataset_id=ident["id"])["algo"]
    t = TD3Settings(steps=20, batch_size=16, episode_steps=10, eval_every=10**9, eval_steps=5)
    train_td3(iql, eps, t, tmp_path / "td3", stop_after_episodes=1, dataset_id=ident["id"])
    # the default exploration is 0.5 V (it was 0.05 V: below the plant's response to matter)
    with pytest.raises(RunError, match="settings.exploration_std: recorded 0.5, now 0.1"):
        train_td3(
            iql, eps, TD3Settings(**{**t.__dict__, "exploration_std": 0.1}), tmp_path / "td3", dataset_id=ident["id"]
        )
    res = train_td3(iql, eps, t, tmp_path / "td3", dataset_id=ident["id"])
    assert res["steps"] == 20
    best = load_run(tmp_path / "td3")
    assert best.kind == "td3" and best.algo.predict(eps[0]["observations"][:2]).shape == (2, 2)


def test_verify_transfer_fails_when_any_target_network_differs(tmp_path):
    import torch

    from grasp_twin.learning.backends.d3rlpy import transfer_from_iql, verify_transfer
    from grasp_twin.learning.online import TD3Settings, make_td3
    from grasp_twin.model.task.env import GraspForceEnv

    obs = np.random.default_rng(0).normal(size=(64, 12)).astype(np.float32)
    iql = make_iql(TINY, obs, 24.0)
    iql.create_impl((12,), 2)
    env = GraspForceEnv(max_steps=5)

    def fresh():
        td3 = make_td3(iql, TD3Settings(), env)
        transfer_from_iql(iql, td3, obs)
        return td3

    assert verify_transfer(iql, fresh(), obs)["max_target_q_diff"] == 0.0
    for part in ("targ_q_funcs", "targ_policy", "q_funcs", "policy"):
        td3 = fresh()
        module = getattr(td3.impl.modules, part)
        if part.startswith("targ_q"):
            module = module[1]  # the second critic alone: each is compared on its own
        with torch.no_grad():
            next(p for p in module.parameters() if p.dim() == 2).add_(0.05)
        with pytest.raises(AssertionError, match="transfer changed the model"):
            verify_transfer(iql, td3, obs)


def test_run_folders_are_read_without_unpickling(tmp_path):
    import torch

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_text(json.dumps({"kind": "iql", "dataset": {"id": "grasp/x-v0"}}))
    torch.save({"format": 2, "config": "{}", "modules": Payload()}, tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(RunError, match="is not a learner file of this version"):
        load_run(tmp_path / "run")
    assert not marker.exists()  # the pickled call never ran


def test_a_failed_build_leaves_the_previous_dataset_in_place():
    import minari

    _collect("grasp/keep-v0", 1, 10)

    def broken(**_):
        raise RuntimeError("disk full")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(minari, "create_dataset_from_buffers", broken)
        with pytest.raises(RuntimeError, match="disk full"):
            _collect("grasp/keep-v0", 2, 10)
    _, ident = load_episodes_of("grasp/keep-v0")
    assert ident["episodes"] == 1
    assert list(minari.list_local_datasets()) == ["grasp/keep-v0"]  # no staging folder is listed


def test_a_collection_of_an_older_version_resumes_with_its_settings_and_refuses_others(tmp_path):
    from dataclasses import asdict

    from grasp_twin.learning.collect import collect_episodes
    from grasp_twin.learning.datasets import DatasetError

    cfg = CollectConfig(oracle="pid", episodes=2, max_steps=10)
    work = tmp_path / "old"
    collect_episodes(CollectConfig(oracle="pid", episodes=1, max_steps=10), work)
    (work / "collection.json").unlink()  # as the older version left it: config.json only
    (work / "config.json").write_text(json.dumps(asdict(cfg)))
    with pytest.raises(DatasetError, match="max_steps: recorded 10, now 11"):
        collect_episodes(CollectConfig(oracle="pid", episodes=2, max_steps=11), work)
    assert collect_episodes(cfg, work)["recorded"] == 1
    assert json.loads((work / "collection.json").read_text()) == cfg.identity()


def test_a_write_removes_what_killed_writes_of_the_same_file_left_behind(tmp_path):
    # SIGKILL runs no cleanup: export's policy.pt.XXXXXXXX.pt temporaries stayed for good
    import time

    from grasp_twin.model.atomic import STALE_AFTER, atomic_path

    target = tmp_path / "policy.pt"
    stale, fresh, other = (
        tmp_path / "policy.pt.abcd1234.pt",
        tmp_path / "policy.pt.efgh5678.pt",
        tmp_path / "policy.pt.keep.me.pt",
    )
    for f in (stale, fresh, other):
        f.write_bytes(b"half a file")
    old = time.time() - 2 * STALE_AFTER
    os.utime(stale, (old, old))
    os.utime(other, (old, old))
    with atomic_path(target, suffix=".pt") as tmp:
        tmp.write_bytes(b"the whole file")
    assert target.read_bytes() == b"the whole file"
    # the old temporary is gone; one that may be a concurrent write, and a file not of mkstemp's form, stay
    assert not stale.exists() and fresh.exists() and other.exists()


def test_a_resumed_collection_records_a_cut_short_episode_again_and_refuses_an_unreadable_record(tmp_path):
    # both were tracebacks on resume: np.load of a truncated .npz, json.loads of a cut collection.json
    from grasp_twin.learning.collect import collect_episodes, load_episodes
    from grasp_twin.learning.datasets import DatasetError

    cfg = CollectConfig(oracle="pid", episodes=3, max_steps=10)
    work = tmp_path / "w"
    collect_episodes(cfg, work)
    whole = load_episodes(work, cfg.seeds)
    victim = sorted(work.glob("episode_*.npz"))[1]
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(DatasetError, match="is not a whole episode file"):
        load_episodes(work, cfg.seeds)
    with pytest.warns(RuntimeWarning, match="is not a whole episode file: recording it again"):
        assert collect_episodes(cfg, work)["recorded"] == 1
    again = load_episodes(work, cfg.seeds)
    assert all(np.array_equal(a[k], b[k]) for a, b in zip(again, whole) for k in a)  # the same episode, anew
    (work / "collection.json").write_text('{"env": ')
    with pytest.raises(DatasetError, match="collection.json is not readable JSON"):
        collect_episodes(cfg, work)


def test_the_update_flop_counts_are_the_layers_products():
    from grasp_twin.learning.bench import iql_update_flops, mlp_flops

    # one layer 3 → 2 at batch 5: 2·5·6 forward; backward adds the weights' gradients only (no input grad)
    assert mlp_flops([3, 2], 5, False) == 60.0
    assert mlp_flops([3, 2], 5, True) == 120.0
    # two layers 3 → 4 → 2: forward 2·5·(12 + 8) = 200; backward 2·200 − 2·5·12 (the first input's grad)
    assert mlp_flops([3, 4, 2], 5, True) == 200.0 + 400.0 - 120.0
    # IQL: two trained critics, five critic and three value forwards besides the trained value and actor
    q, v, a = [14, 256, 256, 1], [12, 256, 256, 1], [12, 256, 256, 4]
    expected = (
        2 * mlp_flops(q, 256, True)
        + 4 * mlp_flops(q, 256, False)
        + 2 * mlp_flops(v, 256, False)
        + mlp_flops(v, 256, True)
        + mlp_flops(a, 256, True)
    )
    assert iql_update_flops(256) == pytest.approx(expected)
