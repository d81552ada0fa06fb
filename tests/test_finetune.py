"""Fine-tuning arms (learning/finetune.py): each remedy's defining property, the selection guard, resume, the driver."""

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("d3rlpy")
pytest.importorskip("stable_baselines3")

import torch

from grasp_twin.cli.main import app
from grasp_twin.learning import finetune
from grasp_twin.learning.backends.sb3 import sample_rows, transfer_from_iql
from grasp_twin.learning.finetune import ARMS, ArmSettings, train_iql_arm, train_td3_arm
from grasp_twin.learning.offline import IQLSettings, load_checkpoint, train_iql
from grasp_twin.learning.online import TD3Settings, check_observations, rollout_policy
from grasp_twin.learning.sb3 import make_sb3_td3
from grasp_twin.learning.trainer import better as _better
from grasp_twin.model.settings import SettingError
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.model.task.wrappers import ScaledEnv

TINY = IQLSettings(hidden=(32, 32), updates=10, batch_size=16, checkpoint_every=5)
T = TD3Settings(steps=30, batch_size=16, episode_steps=10, eval_every=10, eval_steps=8)


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    """A tiny dataset (PID episodes) and a tiny IQL run on it; ``load()`` gives a fresh copy of the IQL learner."""
    from grasp_twin.learning.collect import CollectConfig, collect_episodes, load_episodes

    root = tmp_path_factory.mktemp("start")
    cfg = CollectConfig(oracle="pid", episodes=2, max_steps=30)
    collect_episodes(cfg, root / "w")
    eps = load_episodes(root / "w", cfg.seeds)
    train_iql(eps, TINY, root / "iql")
    return SimpleNamespace(eps=eps, load=lambda: load_checkpoint(root / "iql" / "checkpoint.pt", restore_rng=False)[0])


def _equal(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _start_model(iql, settings, eps):
    """SB3's TD3 as the arms start it: the IQL networks transferred."""
    env = ScaledEnv(GraspForceEnv(max_steps=5), iql.observation_scaler, iql.action_scaler)
    model = make_sb3_td3(iql, settings, env, buffer_size=10)
    transfer_from_iql(iql, model, env, check_observations(eps))
    return model, env


def test_the_paper_arm_is_train_sb3_bit_for_bit(start, tmp_path):
    from grasp_twin.learning.sb3 import train_sb3

    iql = start.load()
    a = train_sb3(iql, start.eps, T, tmp_path / "sb3")
    b = train_td3_arm(iql, start.eps, T, ARMS["paper"], tmp_path / "paper")
    assert _equal(a["algo"].policy, b["algo"].policy)  # actors, critics, targets: our step is SB3's own
    assert a["algo"]._n_updates == b["algo"]._n_updates == 30
    assert [(e["step"], e["mean_return"]) for e in a["evals"]] == [(e["step"], e["mean_return"]) for e in b["evals"]]


def test_warmup_freezes_the_actor_then_releases_it_at_the_lower_rate_and_resumes_exactly(start, tmp_path):
    iql = start.load()
    arm = replace(ARMS["warmup"], rollout_steps=10, critic_only_updates=10, actor_lr_release=1e-5)
    fresh, _ = _start_model(iql, T, start.eps)
    # 10 rollout steps (no update), 10 critic-only updates: stopped after the second 10-step episode
    part = train_td3_arm(iql, start.eps, T, arm, tmp_path / "b", stop_after_episodes=2)["algo"]
    assert part._n_updates == 10 and part.replay_buffer.pos == 20  # WSRL: no offline data in the buffer
    assert _equal(part.policy.actor, fresh.policy.actor) and _equal(part.policy.actor_target, fresh.policy.actor_target)
    assert not _equal(part.policy.critic, fresh.policy.critic)  # the critics did learn
    resumed = train_td3_arm(iql, start.eps, T, arm, tmp_path / "b")["algo"]
    assert not _equal(resumed.policy.actor, fresh.policy.actor)  # released
    assert [g["lr"] for g in resumed.actor.optimizer.param_groups] == [1e-5]
    assert [g["lr"] for g in resumed.critic.optimizer.param_groups] == [T.learning_rate]
    whole = train_td3_arm(iql, start.eps, T, arm, tmp_path / "a")["algo"]
    assert _equal(whole.policy, resumed.policy) and whole._n_updates == resumed._n_updates == 20


def test_the_bc_weight_falls_linearly_to_zero():
    arm = ArmSettings(bc_alpha0=2.0, bc_anneal_steps=100)
    assert [arm.alpha(t) for t in (0, 25, 50, 100, 150)] == [2.0, 1.5, 1.0, 0.0, 0.0]
    assert ArmSettings().alpha(0) == 0.0  # no BC term
    with pytest.raises(SettingError, match="bc_anneal_steps must be ≥ 1 env step when bc_alpha0 > 0"):
        ArmSettings(bc_alpha0=1.0)


def test_a_huge_bc_weight_holds_the_actor_at_the_datas_actions(start, tmp_path):
    iql = start.load()
    t = replace(T, learning_rate=1e-2, eval_every=10**6)
    obs = np.concatenate([e["observations"][:-1] for e in start.eps])
    model, env = _start_model(iql, t, start.eps)
    data = env.normalise(np.concatenate([e["actions"] for e in start.eps]))

    def gap(m):  # mean squared distance of the actor from the data's actions, normalised units
        with torch.no_grad():
            return float(((m.policy.actor(torch.from_numpy(env.observation(obs))).numpy() - data) ** 2).mean())

    bc = train_td3_arm(iql, start.eps, t, ArmSettings(bc_alpha0=1e6, bc_anneal_steps=10**6), tmp_path / "bc")["algo"]
    paper = train_td3_arm(iql, start.eps, t, ARMS["paper"], tmp_path / "paper")["algo"]
    # measured: start 0.092, BC 0.057, paper 0.48 (a large learning rate, so that the paper's actor drifts)
    assert gap(bc) < gap(model) and gap(bc) < 0.25 * gap(paper)


def test_the_layernorm_arm_keeps_iqls_actor_with_fresh_layernorm_critics_and_saves_them_exactly(start, tmp_path):
    from grasp_twin.learning.backends.sb3 import transfer_to_d3rlpy, verify_transfer
    from grasp_twin.learning.finetune import layer_norm_critics
    from grasp_twin.learning.online import make_td3
    from grasp_twin.learning.runs import load_learner

    iql = start.load()
    model, env = _start_model(iql, T, start.eps)
    actor = {k: v.clone() for k, v in model.policy.actor.state_dict().items()}
    layer_norm_critics(model)
    kinds = [type(m).__name__ for m in model.policy.critic.q_networks[0]]
    assert kinds == ["Linear", "ReLU", "LayerNorm", "Linear", "ReLU", "LayerNorm", "Linear"]
    assert _equal(model.policy.critic, model.policy.critic_target) and model.critic is model.policy.critic
    assert {id(p) for g in model.critic.optimizer.param_groups for p in g["params"]} == {
        id(p) for p in model.policy.critic.parameters()
    }  # the optimiser moves the new critics
    assert all(torch.equal(actor[k], v) for k, v in model.policy.actor.state_dict().items())
    obs = np.concatenate([e["observations"][:-1] for e in start.eps])
    td3 = make_td3(iql, T, env.env, critic_layer_norm=True)
    transfer_to_d3rlpy(model, td3)
    assert verify_transfer(td3, model, env, obs) == dict.fromkeys(verify_transfer(td3, model, env, obs), 0.0)
    res = train_td3_arm(iql, start.eps, T, ARMS["layernorm"], tmp_path / "ln")
    paper = train_td3_arm(iql, start.eps, T, ARMS["paper"], tmp_path / "paper")
    assert res["evals"][0] == paper["evals"][0]  # the same start policy
    assert res["transfer"]["critics"] == "fresh, LayerNorm (not transferred)"
    train_td3_arm(iql, start.eps, T, ARMS["layernorm"], tmp_path / "ln2", stop_after_episodes=1)
    again = train_td3_arm(iql, start.eps, T, ARMS["layernorm"], tmp_path / "ln2")  # resumed: LayerNorm critics too
    assert _equal(again["algo"].policy, res["algo"].policy) and again["evals"] == res["evals"]
    best, _ = load_learner(tmp_path / "ln" / "best.pt")
    assert any(type(m).__name__ == "LayerNorm" for m in best.impl.modules.q_funcs[0]._encoder._layers)


def test_mixed_batches_draw_their_share_from_the_offline_rows():
    buf = SimpleNamespace(buffer_size=1000, full=False, pos=300)
    rows = sample_rows(buf, 200, 64, 0.5)
    assert (rows[:32] < 200).all() and ((rows[32:] >= 200) & (rows[32:] < 300)).all()
    assert (sample_rows(buf, 200, 64, 0.25) < 200).sum() == 16
    assert (sample_rows(SimpleNamespace(buffer_size=1000, full=False, pos=200), 200, 64, 0.5) < 200).all()  # no online
    np.random.seed(3)
    want = np.random.randint(0, 300, size=64)
    np.random.seed(3)
    assert np.array_equal(sample_rows(buf, 200, 64, None), want)  # uniform: SB3's own draw


def test_iql_online_trains_the_same_object_with_its_scalers_and_resumes_exactly(start, tmp_path):
    iql = start.load()
    before = {k: v.clone() for k, v in iql.impl.modules.policy.state_dict().items()}
    scalers = (iql.observation_scaler, iql.action_scaler)
    arrays = [np.array(a) for a in (scalers[0].mean, scalers[0].std, scalers[1].minimum, scalers[1].maximum)]
    step0 = iql.grad_step
    # only rollouts: the object is untouched, and the start is what was evaluated first
    res = train_iql_arm(iql, start.eps, T, replace(ARMS["iql"], rollout_steps=30), tmp_path / "frozen")
    assert res["algo"] is iql and iql.grad_step == step0
    assert all(torch.equal(before[k], v) for k, v in iql.impl.modules.policy.state_dict().items())
    res = train_iql_arm(iql, start.eps, T, ARMS["iql"], tmp_path / "a")
    assert res["algo"] is iql and iql.grad_step == step0 + 30 and res["updates"] == 30
    assert not all(torch.equal(before[k], v) for k, v in iql.impl.modules.policy.state_dict().items())
    assert (iql.observation_scaler, iql.action_scaler) == scalers  # the same scaler objects, and unchanged
    assert all(
        np.array_equal(a, np.array(b))
        for a, b in zip(arrays, (scalers[0].mean, scalers[0].std, scalers[1].minimum, scalers[1].maximum))
    )
    b_algo = start.load()
    train_iql_arm(b_algo, start.eps, T, ARMS["iql"], tmp_path / "b", stop_after_episodes=1)
    b = train_iql_arm(b_algo, start.eps, T, ARMS["iql"], tmp_path / "b")
    assert b["steps_this_run"] == 20 and b["algo"] is b_algo and b_algo.grad_step == iql.grad_step
    for part in ("policy", "q_funcs", "targ_q_funcs", "value_func"):
        assert _equal(getattr(iql.impl.modules, part), getattr(b_algo.impl.modules, part)), part
    assert [e["mean_return"] for e in res["evals"]] == [e["mean_return"] for e in b["evals"]]
    from grasp_twin.learning.runs import load_run

    run = load_run(tmp_path / "a")
    assert run.kind == "iql-online" and run.record["arm"]["method"] == "iql" and run.record["sampler"] == "numpy"


def test_iql_online_with_n_step_targets_resumes_exactly_on_d3rlpys_buffer(start, tmp_path):
    a, b = start.load(), start.load()
    ra = train_iql_arm(a, start.eps, T, ARMS["iql"], tmp_path / "a", n_steps=3)
    train_iql_arm(b, start.eps, T, ARMS["iql"], tmp_path / "b", n_steps=3, stop_after_episodes=1)
    rb = train_iql_arm(b, start.eps, T, ARMS["iql"], tmp_path / "b", n_steps=3)
    assert ra["sampler"] == rb["sampler"] == "d3rlpy" and ra["evals"] == rb["evals"]
    for part in ("policy", "q_funcs", "targ_q_funcs", "value_func"):
        assert _equal(getattr(a.impl.modules, part), getattr(b.impl.modules, part)), part


def test_the_numpy_replay_holds_d3rlpys_transitions(start):
    from d3rlpy.dataset import BasicTransitionPicker

    from grasp_twin.learning.backends.d3rlpy import FlatReplay
    from grasp_twin.learning.offline import make_mdp, to_mdp_arrays

    eps = [dict(e) for e in start.eps]
    eps[1] = {
        k: eps[1][k][:13] if k == "observations" else eps[1][k][:12] for k in ("observations", "actions", "rewards")
    }
    eps[1]["terminations"] = np.r_[np.zeros(11, bool), True]  # the second episode ends in a lost grasp
    eps[1]["truncations"] = np.zeros(12, bool)
    mdp, flat, pick = make_mdp(to_mdp_arrays(eps)), FlatReplay(eps, 5), BasicTransitionPicker()
    assert flat.size == flat.n_offline == 30 + 12
    row = 0
    for ep, d3 in zip(eps, mdp.episodes):
        for j in range(d3.transition_count):  # d3rlpy keeps 29 of the first episode's 30 (no last next obs)
            t, got = pick(d3, j), flat.rows(np.array([row + j]))
            assert np.array_equal(got.observations[0], t.observation) and np.array_equal(got.actions[0], t.action)
            assert got.rewards[0, 0] == np.float32(t.reward[0]) and got.terminals[0, 0] == t.terminal  # d3rlpy: float32
            if not t.terminal:  # d3rlpy zeroes the next observation of a terminal step; ours is the true one
                assert np.array_equal(got.next_observations[0], t.next_observation)
        row += len(ep["actions"])
    # one IQL update on either batch of the same transitions (a terminal one included): the same losses and weights
    from d3rlpy.dataset import TransitionMiniBatch

    pairs = [(0, 3), (0, 17), (1, 4), (1, 11), (0, 28), (1, 0)] * 3
    x, y = start.load(), start.load()
    lx = x.update(TransitionMiniBatch.from_transitions([pick(mdp.episodes[e], j) for e, j in pairs]))
    ly = y.update(flat.rows(np.array([30 * e + j for e, j in pairs])))
    assert lx == ly and _equal(x.impl.modules.policy, y.impl.modules.policy)
    assert _equal(x.impl.modules.value_func, y.impl.modules.value_func)
    assert flat.terminals[:, 0].tolist() == [0.0] * 41 + [1.0] + [0.0] * 5
    assert np.array_equal(flat.next_observations[29], eps[0]["observations"][30])  # the step d3rlpy drops
    flat.add(eps[0]["observations"][0], np.ones(2), -1.0, True, eps[0]["observations"][1])
    saved = flat.online()
    again = FlatReplay(eps, 5)
    again.load_online(saved)
    assert again.size == 43 and np.array_equal(again.actions[42], [1, 1]) and again.terminals[42, 0] == 1.0


def test_selection_never_keeps_a_policy_that_loses_a_grasp():
    held = {"mean_return": -1.5, "all_survived": True}
    lost = {"mean_return": -0.1, "all_survived": False}
    lost_less = {"mean_return": -0.05, "all_survived": False}
    assert not _better(lost, held) and _better(held, lost)
    assert not _better(lost_less, lost)  # a start that loses a grasp is not replaced by another that does
    assert _better({"mean_return": -1.0, "all_survived": True}, held)
    assert not _better({"mean_return": -2.0, "all_survived": True}, held)


@pytest.mark.parametrize("arm", list(ARMS))
def test_every_arm_keeps_the_start_when_later_policies_lose_a_grasp(start, tmp_path, monkeypatch, arm):
    # scripted selection episodes: the start keeps every grasp; every later policy loses one with a better return
    calls = []

    def scripted(predict, params, seeds, steps):
        kept = not calls
        calls.append(kept)
        row = {"angle_err_pct": 1.0, "force_err_mean_pct": 1.0, "force_err_max_N": 0.1, "survived": kept}
        return {"mean_return": -1.0 if kept else -0.01, "all_survived": kept, "episodes": [row] * len(seeds)}

    monkeypatch.setattr(
        finetune.TaskEnv, "rollout", lambda task, predict, seeds, steps: scripted(predict, task.params, seeds, steps)
    )
    a = replace(
        ARMS[arm],
        rollout_steps=0,
        critic_only_updates=min(ARMS[arm].critic_only_updates, 5),
        bc_anneal_steps=min(ARMS[arm].bc_anneal_steps, 20),
    )
    res = finetune.train_arm(start.load(), start.eps, T, a, tmp_path / arm)
    assert calls == [True, False, False, False]  # steps 0, 10, 20, 30
    assert res["best"]["step"] == 0 and res["best"]["all_survived"]
    from grasp_twin.learning.runs import load_learner

    _, saved = load_learner(tmp_path / arm / "best.pt")
    assert saved["evaluation"]["step"] == 0
    from grasp_twin.learning.selection import STABILITY_POINTS
    from grasp_twin.learning.trainer import START_KEPT

    assert res["start_kept"] and res["note"] == START_KEPT  # the run says so
    assert len(saved["evaluation"]["spectral_radii"]) == STABILITY_POINTS  # the radii in the selection record
    assert isinstance(saved["evaluation"]["stable"], bool)


def test_the_linearisation_at_selection_is_grasp_analyze_of_the_exported_policy(start, tmp_path):
    from grasp_twin.learning.export import export_policy
    from grasp_twin.learning.policy import PolicyController, PolicySettings
    from grasp_twin.learning.selection import actor_controller, spectral_radii
    from grasp_twin.learning.taskenv import TaskEnv
    from grasp_twin.model.params import GraspParams

    iql, task = start.load(), TaskEnv.paper()
    before = [m.training for m in iql.impl.modules.policy.modules()]
    live = spectral_radii(actor_controller(iql, task), task)
    assert [m.training for m in iql.impl.modules.policy.modules()] == before  # the learner left as it was
    export_policy(iql, tmp_path / "p", check_observations(start.eps), {"observation": "full", "stage": "test"})
    exported = spectral_radii(PolicyController(GraspParams(), PolicySettings(str(tmp_path / "p"))), task)
    assert live["no_rest"] == exported["no_rest"] and live["stable"] == exported["stable"]
    np.testing.assert_allclose(
        [np.nan if r is None else r for r in live["spectral_radii"]],
        [np.nan if r is None else r for r in exported["spectral_radii"]],
        rtol=1e-6,
    )


def test_arm_settings_refuse_contradictions():
    with pytest.raises(SettingError, match="need the offline data in the buffer"):
        ArmSettings(keep_offline=False, offline_share=0.5)
    with pytest.raises(SettingError, match="the iql method takes rollout_steps only"):
        ArmSettings(method="iql", offline_share=0.5)
    with pytest.raises(SettingError, match="method must be one of td3, iql"):
        ArmSettings(method="cql")
    with pytest.raises(SettingError, match="offline_share"):
        ArmSettings(offline_share=1.5)


runner = CliRunner()


def _one_line_refusal(args, text):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert text in res.output and len(res.output.strip().splitlines()) == 1, res.output


def test_compare_refuses_bad_arms_and_settings_before_work(tmp_path):
    _one_line_refusal(
        ["train", "compare", "--init", "nowhere", "--arms", "paper,cql"],
        "--arms: unknown arm 'cql'; choose from paper, warmup, bc, iql, mixed, layernorm",
    )
    _one_line_refusal(
        ["train", "compare", "--init", "nowhere", "--arms", "paper,paper"], "--arms: an arm is named twice"
    )
    _one_line_refusal(
        ["train", "compare", "--init", "nowhere", "--arms", "paper", "--set", "bc.bc_alpha0=2"],
        "--set: bc.bc_alpha0: arm 'bc' is not compared here (paper)",
    )
    _one_line_refusal(
        ["train", "compare", "--init", "nowhere", "--arms", "bc", "--set", "bc.alpha=2"],
        "--set: ArmSettings: unknown setting 'alpha'",
    )
    _one_line_refusal(
        ["train", "compare", "--init", "nowhere", "--heldout", "899:905"],
        "--heldout: held-out references [900, 901, 902, 903, 904] are selection references",  # 12 now: 900–911
    )
    _one_line_refusal(
        ["train", "compare", "--init", str(tmp_path / "nowhere"), "--arms", "bc"], "--init: no run folder at"
    )


def test_compare_writes_the_table_and_a_rerun_resumes(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))

    def ok(args):
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output + repr(res.exception)
        return res.stdout

    ok(["collect", "--oracle", "pid", "--episodes", "2", "--steps", "30", "--out", "grasp/f-v0", "--workers", "1"])
    ok(
        [
            "train",
            "iql",
            "--dataset",
            "grasp/f-v0",
            "--updates",
            "10",
            "--out",
            str(tmp_path / "iql"),
            "--set",
            "batch_size=16",
            "--set",
            "checkpoint_every=5",
            "--set",
            "hidden=[32, 32]",
        ]
    )
    args = [
        "train",
        "compare",
        "--init",
        str(tmp_path / "iql"),
        "--steps",
        "20",
        "--out",
        str(tmp_path / "cmp"),
        "--json",
        "--set",
        "batch_size=16",
        "--set",
        "episode_steps=10",
        "--set",
        "eval_every=10",
        "--set",
        "eval_steps=5",
        "--set",
        "warmup.rollout_steps=5",
        "--set",
        "warmup.critic_only_updates=5",
        "--set",
        "bc.bc_anneal_steps=10",
        "--heldout",
        "1000,1001",
        "--heldout-steps",
        "6",
    ]
    table = json.loads(ok(args))
    assert list(table["rows"]) == ["baseline", "paper", "warmup", "bc", "iql", "mixed"]
    base, paper = table["rows"]["baseline"], table["rows"]["paper"]
    assert base["best_step"] is None and set(base) == set(finetune.ROW_KEYS) | {"heldout"}
    # held-out figures: each kept model (best.pt) rolled out once on the held-out references, no other model
    from grasp_twin.learning.runs import load_learner
    from grasp_twin.model.params import GraspParams

    for name in ("paper", "iql"):
        best, _ = load_learner(tmp_path / "cmp" / name / "best.pt")
        again_ev = rollout_policy(best.predict, GraspParams(), [1000, 1001], 6)
        assert table["rows"][name]["heldout"]["mean_return"] == again_ev["mean_return"], name
    assert table["heldout_seeds"] == [1000, 1001] and table["heldout_steps"] == 6
    assert table["arms"]["warmup"]["rollout_steps"] == 5 and table["arms"]["bc"]["bc_anneal_steps"] == 10
    # the IQL start's greedy policy, evaluated by the baseline and as every arm's step 0, is the same
    for name in ("paper", "iql"):
        ev0 = json.loads((tmp_path / "cmp" / name / "summary.json").read_text())["evals"][0]
        assert ev0["step"] == 0 and ev0["mean_return"] == base["selection_return"], name
    assert paper["updates_per_s"] > 0 and paper["wall_s"] > 0
    again = json.loads(ok(args))  # every arm finished: nothing is trained, the same table
    for name, row in table["rows"].items():
        assert again["rows"][name] == row, name
    assert "| baseline |" in (tmp_path / "cmp" / "compare.md").read_text()
