"""The online stage on stable-baselines3: the scaling wrapper, the transfer from IQL, and a run that resumes."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("d3rlpy")
pytest.importorskip("stable_baselines3")

import torch

from grasp_twin.cli.main import app
from grasp_twin.learning.backends.sb3 import transfer_from_iql, transfer_to_d3rlpy, verify_transfer
from grasp_twin.learning.offline import IQLSettings, make_iql, scalers
from grasp_twin.learning.online import TD3Settings, make_td3
from grasp_twin.learning.sb3 import make_sb3_td3
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.model.task.wrappers import ScaledEnv

TINY = IQLSettings(hidden=(32, 32), updates=10, batch_size=16, checkpoint_every=5)


def _observations(n=512):
    # spread over several standard deviations per entry, far from zero mean
    rng = np.random.default_rng(0)
    return (rng.normal(size=(n, 12)) * rng.uniform(0.01, 50, 12) + rng.uniform(-5, 5, 12)).astype(np.float32)


@pytest.fixture(scope="module")
def iql():
    algo = make_iql(TINY, _observations(), 24.0)
    algo.create_impl((12,), 2)
    with torch.no_grad():  # biases away from d3rlpy's zero initialisation, so each one is tested
        m = algo.impl.modules  # the target critics apart from the critics: each must land in its own place
        for p in [*m.policy.parameters(), *m.q_funcs.parameters(), *m.targ_q_funcs.parameters()]:
            p.add_(0.05 * torch.randn_like(p))
    return algo


def test_the_wrapper_is_d3rlpys_scalers_bit_for_bit():
    obs = _observations()
    obs_scaler, act_scaler = scalers(obs, 24.0)
    env = ScaledEnv(GraspForceEnv(max_steps=5), obs_scaler, act_scaler)
    assert env.action_space.low.tolist() == [-1, -1] and env.action_space.high.tolist() == [1, 1]
    want = obs_scaler.transform(torch.from_numpy(obs)).numpy()
    assert np.array_equal(env.observation(obs), want)
    a = np.random.default_rng(1).uniform(-1, 1, (256, 2)).astype(np.float32)
    volts = act_scaler.reverse_transform(torch.from_numpy(a)).numpy()
    assert np.array_equal(env.action(a), volts)
    assert np.array_equal(env.normalise(volts), act_scaler.transform(torch.from_numpy(volts)).numpy())
    assert env.action(np.array([-1.0, 1.0])).tolist() == [-24.0, 24.0]  # the actuator bounds, ±V_max
    # reset and step: the raw env driven with the volts, seen through the scaler
    raw = GraspForceEnv(max_steps=5)
    opts = {"reference": reference_from_seed(3)}
    o_w, _ = env.reset(seed=3, options=opts)
    o_r, _ = raw.reset(seed=3, options=opts)
    assert np.array_equal(o_w, obs_scaler.transform(torch.from_numpy(o_r[None])).numpy()[0])
    o_w, r_w, *_ = env.step(np.array([0.3, -0.2], np.float32))
    o_r, r_r, *_ = raw.step(env.action(np.array([0.3, -0.2], np.float32)))
    assert r_w == r_r and np.array_equal(o_w, env.observation(o_r))


def test_the_wrapper_refuses_missing_or_mismatched_scalers():
    _, act_scaler = scalers(_observations(), 24.0)
    with pytest.raises(ValueError, match="needs the model's observation and action scalers"):
        ScaledEnv(GraspForceEnv(max_steps=5), None, act_scaler)
    small, _ = scalers(_observations()[:, :9], 24.0)
    with pytest.raises(ValueError, match="scalers are for 9 observations and 2 actions; the env has 12 and 2"):
        ScaledEnv(GraspForceEnv(max_steps=5), small, act_scaler)


def test_sb3_td3_acts_and_values_as_the_iql_model_after_the_transfer(iql):
    obs = _observations()
    env = ScaledEnv(GraspForceEnv(max_steps=5), iql.observation_scaler, iql.action_scaler)
    model = make_sb3_td3(iql, TD3Settings(), env, buffer_size=10)
    # the transfer has something to change: SB3's own initialisation acts otherwise
    assert np.abs(env.action(model.predict(env.observation(obs), deterministic=True)[0]) - iql.predict(obs)).max() > 0.1
    transfer_from_iql(iql, model, env, obs)
    diffs = verify_transfer(iql, model, env, obs)
    # the same float32 operations on both sides: equal, not just within verify's 1e-5 V / 1e-4 bounds
    assert diffs == dict.fromkeys(diffs, 0.0)
    # through SB3's public predict (its own unscaling to the wrapper's [-1, 1] box), not ours
    got = env.action(model.predict(env.observation(obs), deterministic=True)[0])
    assert np.abs(got - iql.predict(obs)).max() <= 1e-5  # [V]
    a = iql.predict(obs)
    q_sb3 = (
        torch.cat(model.critic(torch.from_numpy(env.observation(obs)), torch.from_numpy(env.normalise(a))), dim=1)
        .mean(dim=1)
        .detach()
        .numpy()
    )
    assert np.abs(q_sb3 - iql.predict_value(obs, a)).max() <= 1e-5  # d3rlpy's value is the critics' mean
    # and back into a d3rlpy TD3 learner (the file format of best.pt)
    td3 = make_td3(iql, TD3Settings(), env.env)
    transfer_to_d3rlpy(model, td3)
    assert np.array_equal(td3.predict(obs), iql.predict(obs))
    assert verify_transfer(td3, model, env, obs)["max_target_q_diff"] == 0.0


@pytest.mark.parametrize("part", ["actor", "actor_target", "critic", "critic_target"])
def test_the_transfer_check_fails_when_any_network_differs(iql, part):
    obs = _observations(64)
    env = ScaledEnv(GraspForceEnv(max_steps=5), iql.observation_scaler, iql.action_scaler)
    model = make_sb3_td3(iql, TD3Settings(), env, buffer_size=10)
    transfer_from_iql(iql, model, env, obs)
    module = getattr(model.policy, part)
    if part.startswith("critic"):
        module = module.q_networks[1]  # the second critic alone
    with torch.no_grad():
        next(p for p in module.parameters() if p.dim() == 2).add_(0.05)
    with pytest.raises(AssertionError, match="the SB3 model differs from the d3rlpy one"):
        verify_transfer(iql, model, env, obs)


def test_the_transfer_refuses_layers_sb3_does_not_have():
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    obs = _observations(64)
    obs_scaler, act_scaler = scalers(obs, 24.0)
    ln = d3rlpy.algos.IQLConfig(
        observation_scaler=obs_scaler,
        action_scaler=act_scaler,
        critic_encoder_factory=VectorEncoderFactory([32, 32], use_layer_norm=True),
        actor_encoder_factory=VectorEncoderFactory([32, 32]),
    ).create(device="cpu:0")
    ln.create_impl((12,), 2)
    env = ScaledEnv(GraspForceEnv(max_steps=5), obs_scaler, act_scaler)
    with pytest.raises(ValueError, match=r"\['Linear', 'ReLU', 'LayerNorm', .* are not the MLP"):
        make_sb3_td3(ln, TD3Settings(), env, buffer_size=10)


def test_an_interrupted_sb3_run_ends_equal_and_its_folder_reads_as_a_td3_run(tmp_path, monkeypatch):
    from grasp_twin.learning.collect import CollectConfig, collect_episodes, load_episodes
    from grasp_twin.learning.offline import train_iql
    from grasp_twin.learning.online import train_td3
    from grasp_twin.learning.runs import RunError, load_run
    from grasp_twin.learning.sb3 import train_sb3

    cfg = CollectConfig(oracle="pid", episodes=2, max_steps=30)
    collect_episodes(cfg, tmp_path / "w")
    eps = load_episodes(tmp_path / "w", cfg.seeds)
    iql = train_iql(eps, TINY, tmp_path / "iql")["algo"]
    t = TD3Settings(steps=40, batch_size=16, episode_steps=15, eval_every=20, eval_steps=10)
    a = train_sb3(iql, eps, t, tmp_path / "a")
    train_sb3(iql, eps, t, tmp_path / "b", stop_after_episodes=1)
    b = train_sb3(iql, eps, t, tmp_path / "b")
    assert b["steps_this_run"] == 25  # resumed after the first 15-step episode
    sa, sb = a["algo"].policy.state_dict(), b["algo"].policy.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # actors, critics and targets, bit for bit
    assert a["algo"]._n_updates == b["algo"]._n_updates == 40 and a["evals"] == b["evals"]
    assert [e["step"] for e in a["evals"]] == [0, 20, 40] and a["best"] in a["evals"]
    assert a["transfer"]["max_action_diff_V"] == 0.0
    torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)  # no pickled objects
    run = load_run(tmp_path / "a")  # best.pt is a d3rlpy learner: export and the card read it as any TD3 run
    assert run.kind == "td3" and run.record["library"] == "sb3"
    assert json.loads((tmp_path / "a" / "run.json").read_text())["settings"]["steps"] == 40
    # a d3rlpy resume of an SB3 run folder is refused, not mixed
    with pytest.raises(RunError, match="library"):
        train_td3(iql, eps, t, tmp_path / "b")


def test_train_td3_refuses_an_unknown_library():
    res = CliRunner().invoke(app, ["train", "td3", "--init", "nowhere", "--library", "jax"])
    assert res.exit_code == 2
    assert "--library: unknown library 'jax'; choose sb3 or d3rlpy" in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_sb3_refuses_a_setting_its_loop_does_not_implement():
    from dataclasses import dataclass

    from grasp_twin.learning.sb3 import check_implemented
    from grasp_twin.model.settings import SettingError

    @dataclass(frozen=True)
    class WithRemedy(TD3Settings):  # a field another method adds to the d3rlpy loop
        bc_weight: float = 0.0

    check_implemented(WithRemedy(steps=5, exploration_std=0.2))  # every field it has, and the new one at its default
    with pytest.raises(SettingError, match=r"WithRemedy.bc_weight = 2.5 is not implemented on stable-baselines3"):
        check_implemented(WithRemedy(bc_weight=2.5))


def test_bench_online_runs_both_libraries_from_the_same_start(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    runner = CliRunner()

    def ok(args):
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output + repr(res.exception)
        return res.stdout

    ok(["collect", "--oracle", "pid", "--episodes", "2", "--steps", "30", "--out", "grasp/b-v0", "--workers", "1"])
    ok(
        [
            "train",
            "iql",
            "--dataset",
            "grasp/b-v0",
            "--updates",
            "10",
            "--out",
            str(tmp_path / "iql"),
            "--set",
            "batch_size=16",
            "--set",
            "checkpoint_every=5",
        ]
    )
    res = json.loads(
        ok(
            [
                "bench",
                "online",
                "--init",
                str(tmp_path / "iql"),
                "--steps",
                "20",
                "--updates",
                "3",
                "--out",
                str(tmp_path / "b"),
                "--json",
                "--set",
                "batch_size=16",
                "--set",
                "episode_steps=10",
                "--set",
                "eval_every=10",
                "--set",
                "eval_steps=5",
            ]
        )
    )
    d3, sb = res["libraries"]["d3rlpy"], res["libraries"]["sb3"]
    assert [e["step"] for e in d3["evals"]] == [e["step"] for e in sb["evals"]] == [0, 10, 20]
    # the transferred start acts the same on both libraries, through whole selection episodes
    assert d3["evals"][0] == sb["evals"][0]
    assert d3["updates_per_s"] > 0 and sb["updates_per_s"] > 0
    assert json.loads((tmp_path / "b" / "sb3" / "run.json").read_text())["library"] == "sb3"
    refused = runner.invoke(app, ["bench", "online", "--init", str(tmp_path / "nowhere")])
    assert refused.exit_code == 2 and "--init: no run folder at" in refused.output
