"""The learning pipeline end to end at a tiny scale, and its resumability."""

import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("d3rlpy")
pytest.importorskip("minari")

from grasp_twin.cli.main import app
from grasp_twin.learning.collect import CollectConfig, build_dataset, collect_episodes, load_episodes
from grasp_twin.learning.offline import (
    IQLSettings,
    check_alignment,
    episodes_from_minari,
    make_mdp,
    to_mdp_arrays,
    train_iql,
)
from grasp_twin.learning.online import TD3Settings, train_td3

runner = CliRunner()


@pytest.fixture(autouse=True)
def _minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output + repr(res.exception)
    return res.stdout  # warnings on stderr stay out of the JSON


def _cfg(n=3, steps=40):
    return CollectConfig(oracle="pid", episodes=n, max_steps=steps)


def test_pipeline_end_to_end_from_the_cli(tmp_path):
    out = json.loads(
        _ok(
            [
                "collect",
                "--oracle",
                "mpc",
                "--episodes",
                "2",
                "--steps",
                "60",
                "--out",
                "grasp/t-v0",
                "--workers",
                "1",
                "--json",
            ]
        )
    )
    assert out["episodes"] == 2 and out["total_steps"] == 120 and out["transitions_per_s"] > 0
    iql_dir, td3_dir, pol = tmp_path / "iql", tmp_path / "td3", tmp_path / "policy"
    _ok(
        [
            "train",
            "iql",
            "--dataset",
            "grasp/t-v0",
            "--updates",
            "40",
            "--out",
            str(iql_dir),
            "--set",
            "batch_size=32",
            "--set",
            "checkpoint_every=20",
        ]
    )
    assert json.loads((iql_dir / "result.json").read_text())["updates"] == 40
    _ok(
        [
            "train",
            "td3",
            "--init",
            str(iql_dir),
            "--steps",
            "60",
            "--out",
            str(td3_dir),
            "--set",
            "batch_size=64",
            "--set",
            "episode_steps=30",
            "--set",
            "eval_every=30",
            "--set",
            "eval_steps=20",
        ]
    )
    res = json.loads((td3_dir / "result.json").read_text())
    assert json.loads((td3_dir / "run.json").read_text())["library"] == "sb3"  # the default
    assert res["steps"] == 60 and res["transfer"] == {
        "max_observation_diff": 0.0,
        "max_action_diff_V": 0.0,
        "max_q_diff": 0.0,
        "max_target_action_diff": 0.0,
        "max_target_q_diff": 0.0,
    }
    assert [e["step"] for e in res["evals"]] == [0, 30, 60]  # the transferred policy is evaluated first
    assert res["best"] in res["evals"]
    _ok(["export", "--run", str(td3_dir), "--out", str(pol), "--eval-seeds", "1000:1001", "--eval-steps", "20"])
    card = json.loads((pol / "card.json").read_text())
    assert "partial" not in card  # a finished run
    # a run that stopped early (as if killed at 40 of 100 000 updates) exports only when asked, and says so
    record = json.loads((iql_dir / "run.json").read_text())
    record["settings"]["updates"] = 100_000
    (iql_dir / "run.json").write_text(json.dumps(record))
    early_res = runner.invoke(
        app,
        [
            "export",
            "--run",
            str(iql_dir),
            "--out",
            str(tmp_path / "early"),
            "--eval-seeds",
            "1000",
            "--eval-steps",
            "5",
        ],
    )
    assert early_res.exit_code == 2 and "the run stopped at 40 of its 100000 updates" in early_res.output
    assert not (tmp_path / "early").exists()
    _ok(
        [
            "export",
            "--run",
            str(iql_dir),
            "--out",
            str(tmp_path / "early"),
            "--eval-seeds",
            "1000",
            "--eval-steps",
            "5",
            "--allow-partial",
        ]
    )
    early = json.loads((tmp_path / "early" / "card.json").read_text())["partial"]
    assert early == {"done": 40, "planned": 100_000, "unit": "updates"}
    record["settings"]["updates"] = 40
    (iql_dir / "run.json").write_text(json.dumps(record))
    import torch

    from grasp_twin.learning.policy import load_policy

    assert sum(p.numel() for p in load_policy(pol).net.parameters()) == card["parameters"]
    # the paper's policy: ≈ 71k parameters; (256, 256) hidden layers on 12 observations and 2 actions
    assert card["parameters"] == 12 * 256 + 256 + 256 * 256 + 256 + 256 * 2 + 2 == 69634
    assert card["fp32_bytes"] == 4 * 69634
    # the exported files against the trained model, here, not the card's own export check
    import onnxruntime as ort

    from grasp_twin.learning.datasets import load_episodes_of
    from grasp_twin.learning.runs import load_run

    obs = np.concatenate([e["observations"] for e in load_episodes_of("grasp/t-v0")[0]])
    want = load_run(td3_dir).algo.predict(obs)
    with torch.no_grad():
        got_w = load_policy(pol).net(torch.from_numpy(obs)).numpy()  # what the toolkit loads
    got_ts = torch.jit.load(str(pol / "policy.pt"))(torch.from_numpy(obs)).detach().numpy()  # the exports
    got_onnx = ort.InferenceSession(str(pol / "policy.onnx")).run(None, {"observation": obs})[0]
    assert max(np.abs(got_w - want).max(), np.abs(got_ts - want).max()) < 1e-5 and np.abs(got_onnx - want).max() < 1e-4
    assert card["evaluation"]["table"]["references"] == 1 and card["stage"] == "td3"
    # the card says what the weights are (the kept step) and takes its observation from the data's env
    assert (
        card["best"]["step"] == res["best"]["step"] and card["best"]["selection_return"] == res["best"]["mean_return"]
    )
    assert (
        card["env"]["id"] == "GraspForce-v1" and card["observation"] == card["env"]["config"]["observation"] == "full"
    )
    from grasp_twin.learning.online import rollout_policy
    from grasp_twin.model.params import GraspParams

    kept = load_run(td3_dir).algo
    assert card["evaluation"]["mean_return"] == rollout_policy(kept.predict, GraspParams(), [1000], 20)["mean_return"]
    _ok(
        [
            "export",
            "--run",
            str(iql_dir),
            "--out",
            str(tmp_path / "pol-iql"),
            "--eval-seeds",
            "1000:1001",
            "--eval-steps",
            "20",
        ]
    )
    iql_card = json.loads((tmp_path / "pol-iql" / "card.json").read_text())
    assert iql_card["stage"] == "iql" and iql_card["best"]["updates"] == 40  # the final checkpoint, nothing selected
    ev = json.loads(
        _ok(
            [
                "evaluate",
                "--controller",
                f"policy:{pol}",
                "--seeds",
                "1000:1001",
                "--steps",
                "20",
                "--workers",
                "1",
                "--out",
                str(tmp_path / "ev"),
                "--json",
            ]
        )
    )
    assert ev["per_reference"][0]["steps"] <= 20
    bench = json.loads(_ok(["bench", "policy", "--path", str(pol), "--calls", "200", "--json"]))
    assert set(bench["runtimes"]) == {"torchscript", "onnxruntime", "c_ctypes", "c_inside"}
    assert bench["parameters"] == 69634 and bench["c_check"]["source"] == "policy.c"  # the exported C file


def test_conversion_is_aligned_on_episodes_of_different_lengths(tmp_path):
    cfg = _cfg(3, 40)
    collect_episodes(cfg, tmp_path / "w")
    eps = load_episodes(tmp_path / "w", cfg.seeds)
    eps[1] = {
        k: (v[:11] if k == "observations" else v[:10])
        if k in ("observations", "actions", "rewards", "terminations", "truncations")
        else v
        for k, v in eps[1].items()
    }  # cut short: neither flag set
    eps[1]["terminations"] = eps[1]["terminations"].copy()
    eps[1]["terminations"][-1] = True
    eps[1]["truncations"] = np.zeros(10, bool)
    arrays = to_mdp_arrays(eps)
    mdp = make_mdp(arrays)
    check_alignment(eps, mdp)
    assert [len(e.actions) for e in mdp.episodes] == [40, 10, 40]
    assert mdp.episodes[1].terminated and not mdp.episodes[0].terminated


def test_interrupted_collection_ends_equal_to_an_uninterrupted_one(tmp_path):
    cfg = _cfg(3, 30)
    collect_episodes(cfg, tmp_path / "a")
    whole = build_dataset("grasp/a-v0", cfg, tmp_path / "a")
    # "killed" after one episode, with a half-written file left by the episode in flight
    collect_episodes(_cfg(1, 30), tmp_path / "b")
    (tmp_path / "b" / "episode_000001.npz0123.tmp.npz").write_bytes(b"partial")
    again = collect_episodes(cfg, tmp_path / "b")
    assert again["recorded"] == 2 and again["skipped"] == 1
    resumed = build_dataset("grasp/b-v0", cfg, tmp_path / "b")
    for ea, eb in zip(episodes_from_minari(whole), episodes_from_minari(resumed)):
        for k in ea:
            assert np.array_equal(ea[k], eb[k]), k


def test_interrupted_training_ends_equal_to_an_uninterrupted_run(tmp_path):
    import torch

    cfg = _cfg(2, 40)
    collect_episodes(cfg, tmp_path / "w")
    eps = load_episodes(tmp_path / "w", cfg.seeds)
    s = IQLSettings(updates=30, checkpoint_every=10, batch_size=16)
    full = train_iql(eps, s, tmp_path / "iql_a")
    train_iql(eps, s, tmp_path / "iql_b", stop_after=15)  # stops between checkpoints
    resumed = train_iql(eps, s, tmp_path / "iql_b")
    sa, sb = (r["algo"].impl.modules.policy.state_dict() for r in (full, resumed))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    t = TD3Settings(steps=45, batch_size=32, episode_steps=15, eval_every=10**9)
    a = train_td3(full["algo"], eps, t, tmp_path / "td3_a")
    train_td3(full["algo"], eps, t, tmp_path / "td3_b", stop_after_episodes=1)
    b = train_td3(full["algo"], eps, t, tmp_path / "td3_b")
    for part in ("q_funcs", "policy", "targ_q_funcs", "targ_policy"):
        sa, sb = (getattr(r["algo"].impl.modules, part).state_dict() for r in (a, b))
        assert all(torch.equal(sa[k], sb[k]) for k in sa), part
    assert a["algo"].grad_step == b["algo"].grad_step == 45
    torch.load(tmp_path / "td3_b" / "checkpoint.pt", weights_only=True)  # no pickled objects
    assert os.path.exists(tmp_path / "td3_b" / "best.pt")


def test_the_shipped_policy_runs_from_a_fresh_clone(tmp_path):
    import torch

    from grasp_twin.learning.policy import SHIPPED, load_policy

    card = json.loads((SHIPPED / "card.json").read_text())
    net = load_policy(SHIPPED).net
    counted = sum(p.numel() for p in net.parameters())  # on the network, not the card's own claim
    # the paper's policy has ≈ 71k parameters; (256, 256) hidden layers on the 13 tracking observations,
    # 2 actions, and the linear path (2 × 13)
    assert counted == card["parameters"] == 13 * 256 + 256 + 256 * 256 + 256 + 256 * 2 + 2 + 2 * 13 <= 71_000
    import onnxruntime as ort

    obs = np.random.default_rng(0).normal(net.mean.numpy(), net.std.numpy(), (256, 13)).astype(np.float32)
    with torch.no_grad():
        got_w = net(torch.from_numpy(obs)).numpy()
    got_ts = torch.jit.load(str(SHIPPED / "policy.pt"))(torch.from_numpy(obs)).detach().numpy()  # our own export
    got_onnx = ort.InferenceSession(str(SHIPPED / "policy.onnx")).run(None, {"observation": obs})[0]
    # the weights and both export formats agree
    assert max(np.abs(got_onnx - got_w).max(), np.abs(got_ts - got_w).max()) < 1e-4 and np.abs(got_w).max() <= 24.0
    steps = card["evaluation"]["steps"]
    ev = json.loads(
        _ok(
            [
                "evaluate",
                "--controller",
                "policy",
                "--seeds",
                "1000:1001",
                "--steps",
                str(steps),
                "--workers",
                "1",
                "--out",
                str(tmp_path),
                "--json",
            ]
        )
    )
    m, table = ev["per_reference"][0], card["evaluation"]["table"]
    # One held-out reference of the card's evaluation, run again here: near the card's worst figures.
    # The card was measured on the machine that trained the policy; torch's float32 kernels round
    # per CPU (vector width, FMA), and this policy holds the grasp in a saturated limit cycle whose
    # path follows the rounding, so the card's worst is a bound here only with a margin (25 %).
    assert card["evaluation"]["seeds"].startswith("1000:") and m["survived"]
    for key in ("force_err_mean_pct", "force_err_max_N", "angle_err_pct"):
        assert m[key] <= table[key]["worst"] * 1.25, key
    # and ahead of the paper's fine-tuned TD3 (model reference §6: 1.16 % force, 5.16 % angle) on those means
    assert m["force_err_mean_pct"] < 1.16 and m["angle_err_pct"] < 5.16


def test_selection_prefers_keeping_the_grasp_over_a_short_episodes_return():
    from grasp_twin.learning.trainer import better as _better

    lost_early = {"mean_return": -0.1, "all_survived": False}
    held = {"mean_return": -1.5, "all_survived": True}
    assert _better(held, lost_early) and not _better(lost_early, held)
    assert _better({"mean_return": -1.0, "all_survived": True}, held)
