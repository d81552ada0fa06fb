"""The residual's training pipeline end to end (a smoke run, no claims): it starts at the base
controller, resumes bit for bit, exports folders the harness runs; the command refuses bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.learning import residual_train
from grasp_twin.learning.online import SELECTION_SEEDS
from grasp_twin.learning.residual import load_residual
from grasp_twin.learning.residual_train import ResidualTrainSettings, evaluate_residual, train_residual

TINY = ResidualTrainSettings(
    steps=80, warmup=30, batch_size=32, episode_steps=40, eval_steps=20, eval_every=40, stats_steps=20, hidden=16
)


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    folder = tmp_path_factory.mktemp("residual-run") / "a"
    return folder, train_residual(TINY, folder)


def _params(folder):
    return {k: v.numpy().copy() for k, v in load_residual(folder).net.state_dict().items()}


def test_smoke_run_starts_at_the_base_resumes_bit_for_bit_and_exports(tmp_path, run_a):
    a, full = run_a
    assert full["steps"] == 80 and [e["step"] for e in full["evals"]] == [0, 40, 80]
    # the first candidate is the base controller itself: its return with zero correction
    base = evaluate_residual(
        TINY.env(TINY.eval_steps), lambda o: np.zeros(2, np.float32), SELECTION_SEEDS, TINY.eval_steps
    )
    assert full["evals"][0]["mean_return"] == base["mean_return"]
    last = _params(a / "last")
    w = [v for k, v in last.items() if k.endswith("weight")]
    assert np.abs(w[-1]).max() > 0  # the last layer, zero at the start, has learned something
    # stopped after one episode, then resumed: the same network and evaluations
    train_residual(TINY, tmp_path / "b", stop_after_episodes=1)
    resumed = train_residual(TINY, tmp_path / "b")
    assert resumed["evals"] == full["evals"] and resumed["steps_this_run"] < 80
    for k, v in _params(tmp_path / "b" / "last").items():
        np.testing.assert_array_equal(v, last[k])
    card = json.loads((a / "last" / "card.json").read_text())
    assert card["kind"] == "residual" and card["base"] == "lqr" and card["observation"] == "proximal"
    assert card["training"]["estimator"]["name"] == "ekf"
    assert card["parameters"] == sum(v.size for k, v in last.items() if k not in ("mean", "std"))
    # other settings in the same folder are refused
    with pytest.raises(ValueError, match="other settings"):
        train_residual(ResidualTrainSettings(**{**TINY.__dict__, "delta_v_max": 1.0}), a)


def test_the_exported_residual_runs_in_evaluate(run_a):
    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.realism.randomize import PlantDistribution
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.oracle.evaluate import evaluate
    from grasp_twin.oracle.registry import ControllerSpec

    spec = ControllerSpec("residual", {"path": str(run_a[0] / "last")})
    res = evaluate(
        spec,
        [1000],
        20,
        PlantDistribution("realistic").nominal.params,
        workers=1,
        sensors=SensorSpec("realistic", "proximal"),
        estimator=EstimatorSpec("ekf"),
        plants=PlantDistribution("realistic"),
        plant_seed=0,
        n_plants=2,
    )
    assert len(res["per_reference"]) == 2


@pytest.mark.parametrize(
    "args, message",
    [
        (["--base", "mpc"], "--base: unknown base controller 'mpc'; choose lqr or pid"),
        (["--steps", "0"], "steps"),
        (["--set", "base=pid"], "give the base controller with --base"),
        (["--set", "nosuch=1"], "nosuch"),
        (["--set", "episode_steps=100", "--set", "action_repeat=3"], "multiple of action_repeat"),
        (["--estimator", "nosuch"], "--estimator: unknown estimator 'nosuch'"),
        (["--estimator", "measured"], "the estimator must estimate"),
        (["--estimator", "ekf:smoothing=-1"], "smoothing must be > 0"),
        (["--set", "estimator=ekf"], "give the estimator with --estimator"),
        (["--set", "target=current"], "target"),
    ],
)
def test_train_residual_refuses_bad_input(tmp_path, monkeypatch, args, message):
    monkeypatch.setattr(residual_train, "train_residual", lambda *a, **k: pytest.fail("the run started"))
    out = CliRunner().invoke(app, ["train", "residual", "--out", str(tmp_path / "run"), *args])
    assert out.exit_code == 2, out.output
    lines = [ln for ln in out.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0]


@pytest.mark.parametrize(
    "controller, message",
    [
        ("residual", "residual needs a trained correction"),
        ("residual:", "residual:PATH needs a path"),
        ("residual:/no/such/folder", "has no policy.safetensors"),
    ],
)
def test_evaluate_refuses_a_residual_without_a_valid_folder(controller, message):
    out = CliRunner().invoke(app, ["evaluate", "--controller", controller, "--seeds", "0", "--steps", "5"])
    assert out.exit_code == 2, out.output
    lines = [ln for ln in out.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0]


def test_the_estimator_and_target_reach_the_run_and_old_records_are_unchanged(tmp_path, monkeypatch):
    """--estimator (parsed as the loop commands parse it: the adaptive filter on the plant preset's structure)
    and --set target=force reach the settings; a voltage residual on the EKF records what it did before."""
    from grasp_twin.model.estimation.estimator import EstimatorSpec

    seen = {}

    def fake(settings, folder, progress=None):
        seen["s"] = settings
        return {"steps": 0, "env_steps_per_s": None, "best": None}

    monkeypatch.setattr(residual_train, "train_residual", fake)
    out = CliRunner().invoke(
        app,
        [
            "train",
            "residual",
            "--base",
            "pid",
            "--out",
            str(tmp_path / "r"),
            "--estimator",
            "ekf-adaptive:scale_weight=0.74",
            "--set",
            "target=force",
            "--set",
            "delta_f_max=0.5",
        ],
    )
    assert out.exit_code == 0, out.output
    s = seen["s"]
    assert s.estimator == EstimatorSpec("ekf-adaptive", scale_weight=0.74, structure="realistic")
    assert s.target == "force" and s.action_size == 1 and s.env(10).action_space.shape == (1,)
    rec = s.record()
    assert rec["estimator"]["scale_weight"] == 0.74 and rec["target"] == "force" and rec["delta_f_max"] == 0.5
    old = [
        "base",
        "delta_v_max",
        "action_repeat",
        "include_estimate",
        "include_base",
        "history",
        "plant_preset",
        "plant_spread",
        "sensors",
        "steps",
        "batch_size",
        "learning_rate",
        "horizon",
        "exploration_std",
        "target_noise",
        "target_clip",
        "hidden",
        "layers",
        "episode_steps",
        "warmup",
        "eval_every",
        "eval_steps",
        "stats_steps",
        "seed",
    ]  # ResidualTrainSettings' fields before the force target and the estimator
    assert list(TINY.record()) == old


def test_a_force_residual_trains_on_the_adaptive_ekf_and_its_card_names_it(tmp_path):
    from grasp_twin.model.estimation.estimator import EstimatorSpec

    est = EstimatorSpec("ekf-adaptive", scale_weight=0.74, structure="realistic")
    s = ResidualTrainSettings(
        **{**TINY.__dict__, "steps": 40, "eval_every": 40, "base": "pid", "target": "force", "estimator": est}
    )
    res = train_residual(s, tmp_path / "f")
    assert res["evals"][0]["all_survived"]
    loaded = load_residual(tmp_path / "f" / "last")
    assert loaded.config.target == "force" and loaded.card["training"]["estimator"]["name"] == "ekf-adaptive"
    run = json.loads((tmp_path / "f" / "run.json").read_text())
    assert run["settings"]["estimator"]["scale_weight"] == 0.74
    from grasp_twin.learning.residual_controller import ResidualController, ResidualSettings

    ctl = ResidualController(s.env(10).design, ResidualSettings(str(tmp_path / "f" / "last")))
    assert ctl.trained_estimator == est


def test_critic_warmup_holds_the_actor_and_lambda_force_reaches_the_reward(tmp_path):
    """critic_warmup: the actor's rate is 0 until warmup + critic_warmup agent steps, so a run that ends
    inside it exports the zero correction (the base) while a run without it has moved; lambda_force is
    the env's λ_F, lambda_dv its λ_ΔV (recorded only where set)."""
    held = ResidualTrainSettings(**{**TINY.__dict__, "critic_warmup": 60, "actor_learning_rate": 1e-3})
    train_residual(held, tmp_path / "h")
    w = [v for k, v in _params(tmp_path / "h" / "last").items() if k.endswith("weight")]
    assert np.abs(w[-1]).max() == 0.0  # the zero-initialised last layer never moved
    assert held.record()["critic_warmup"] == 60
    env = ResidualTrainSettings(lambda_force=0.1).env(10)
    assert env.env.config.lambda_F == 0.1 and TINY.env(10).env.config.lambda_F == 0.005
    assert ResidualTrainSettings(lambda_dv=2e-3).env(10).env.config.lambda_dV == 2e-3
    assert TINY.env(10).env.config.lambda_dV == 0.0 and "lambda_dv" not in TINY.record()


def _greedy_episodes(env, act, seeds, steps):
    """(return, held) of ``act`` stepped through the ResidualEnv on each reference seed, as the env scores it."""
    from grasp_twin.model.reference import reference_from_seed

    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed, options={"reference": reference_from_seed(seed)})
        ret, term = 0.0, False
        for _ in range(steps // env.config.action_repeat):
            obs, r, term, trunc, _ = env.step(act(obs))
            ret += r
            if term or trunc:
                break
        out.append((ret, not term))
    return out


@pytest.mark.parametrize(
    "kw",
    [{"action_repeat": 2}, {"base": "pid", "target": "force", "history": 2}, {"lambda_dv": 0.01, "action_repeat": 2}],
)
def test_the_selection_episodes_run_in_the_harness_with_the_envs_figures(kw):
    """evaluate_residual runs the correction as a ResidualController in run_closed_loop: the returns and
    survival of the same greedy policy stepped through ResidualEnv, bit for bit (a lost grasp included)."""
    from dataclasses import replace

    s = replace(TINY, eval_steps=100, **kw)
    env = s.env(s.eval_steps)
    w = np.random.default_rng(1).normal(0.0, 0.3, (s.action_size, env.observation_space.shape[0])).astype(np.float32)
    scale = np.abs(env.reset(seed=0)[0]) + 1

    def act(o):
        return np.tanh(w @ (o / scale)).astype(np.float32)

    want = _greedy_episodes(env, act, SELECTION_SEEDS, s.eval_steps)
    got = evaluate_residual(s.env(s.eval_steps), act, SELECTION_SEEDS, s.eval_steps)
    assert got["returns"] == [r for r, _ in want] and got["all_survived"] == all(a for _, a in want)


def test_a_calibrated_residual_designs_each_episode_on_its_bench_fit_and_selects_on_it():
    """calibrate: each reset runs the episode's plant through the bench and designs the base and the
    estimator on the fit (the env's other draws as without it); the selection episode in the harness is
    the env's own, bit for bit, on that design."""
    from dataclasses import replace

    from grasp_twin.model.reference import reference_from_seed

    s = replace(TINY, calibrate=True, eval_steps=60, base="pid", target="force")
    assert s.record()["calibrate"] is True and "calibrate" not in TINY.record()
    env, plain = s.env(s.eval_steps), replace(s, calibrate=False).env(s.eval_steps)
    obs, _ = plain.reset(seed=900, options={"reference": reference_from_seed(900)})
    w = np.random.default_rng(2).normal(0.0, 0.3, (1, env.observation_space.shape[0])).astype(np.float32)
    scale = np.abs(obs) + 1

    def act(o):
        return np.tanh(w @ (o / scale)).astype(np.float32)

    want = _greedy_episodes(env, act, [900], s.eval_steps)  # one calibrated episode, its design kept after it
    assert env.env.plant_params == plain.env.plant_params and env.env.sensor_seed == plain.env.sensor_seed
    assert env.calibration is not None and env.design == env.calibration.params != env.nominal
    assert env.base.params == env.design and plain.design == plain.nominal
    assert env.settings()["calibrate"] is True and "calibrate" not in plain.settings()
    got = evaluate_residual(s.env(s.eval_steps), act, [900], s.eval_steps)
    assert got["returns"] == [want[0][0]] and got["all_survived"] == want[0][1]
