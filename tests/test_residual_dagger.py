"""The force-setpoint residual learned by DAgger from the privileged label (learning.residual_dagger): the
label's premise on a biased plant, the episode's alignment, the saved round as a residual, resume; and
the env's offset start and the teacher spec it relies on."""

import json
import re

import numpy as np
import pytest

from grasp_twin.learning.residual import load_residual
from grasp_twin.learning.residual_controller import ResidualController, ResidualSettings
from grasp_twin.learning.residual_dagger import (
    EpisodeJob,
    ResidualDaggerSettings,
    label,
    run_episode,
    train_residual_dagger,
)
from grasp_twin.learning.rounds import load_data, round_dir
from grasp_twin.learning.runs import RunError
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.oracle.registry import parse_controller

TINY = ResidualDaggerSettings(
    hidden=(8,),
    history=2,
    base_episodes=2,
    rounds=1,
    rollouts=1,
    steps=40,
    selection_steps=40,
    updates=30,
    batch=16,
    selection_plants=1,
    selection_seeds=(900,),
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rdag") / "run"
    return out, train_residual_dagger(TINY, out, workers=1)


def test_the_label_is_the_applied_setpoint_less_the_surplus_it_produced():
    assert label(0.2, 0.0, 2.5) == pytest.approx(0.2)  # F = F_ref: keep the setpoint
    assert label(0.2, 0.5, 2.5) == pytest.approx(0.0)  # 0.5 N too much: 0.5 N lower
    assert label(0.0, -10.0, 2.5) == 1.0 and label(0.0, 10.0, 2.5) == -1.0  # bounded by ΔF_max


def test_the_base_alones_mean_label_removes_a_biased_plants_force_error():
    # the premise of the label (the base holds F ≈ F_ref + (F* − F_ref) + b): on a plant whose force path is
    # well off the design model, the setpoint the base-alone episode's labels ask for, held constant, removes
    # most of the base's force error (measured here: 8.1 % → 1.0 % on this plant over 3 s)
    s = ResidualDaggerSettings(steps=1500, history=1, plant_spread=0.25, target="force")
    plant = PlantDistribution("realistic", spread_scale=0.25).plant(10, 0)
    env = s.env(s.steps)

    def episode(a: float) -> tuple[np.ndarray, np.ndarray]:
        env.reset(seed=0, options={"params": plant.params, "reference": reference_from_seed(0)})
        err, lab = [], []
        for _ in range(s.steps):
            _, _, terminated, _, info = env.step(np.array([a]))
            assert not terminated
            err.append(info["force_err"])
            lab.append(label(a, info["force_err"], s.delta_f_max))
        return np.abs(err[-500:]), np.array(lab[-500:])

    base_err, labels = episode(0.0)
    assert base_err.mean() > 0.5  # [N]: a plant the base alone holds well off (else the test shows nothing)
    corrected, _ = episode(float(labels.mean()))
    assert corrected.mean() < 0.3 * base_err.mean()


def test_the_jaw_correction_moves_the_reference_the_base_holds_its_estimate_on():
    # the setpoints target: a constant a_2 moves the PID's jaw reference by Δθ_max·a_2, and the base (whose
    # outer loop tracks its estimate θ̂_g) holds the estimate that far off θ_ref, not its integrators' way back
    from grasp_twin.model.names import STATE_NAMES

    s = ResidualDaggerSettings(steps=1200, history=1)
    env, j = s.env(s.steps), STATE_NAMES.index("theta_g")
    offsets = {}
    for a2 in (0.0, 0.5):
        env.reset(seed=0, options={"reference": reference_from_seed(0)})
        off = []
        for _ in range(s.steps):
            _, _, terminated, _, info = env.step(np.array([0.0, a2]))
            assert not terminated
            off.append(env.x_hat[j] - info["theta_ref"])
        offsets[a2] = float(np.mean(off[-400:]))
    assert offsets[0.5] - offsets[0.0] == pytest.approx(0.5 * s.delta_theta_max, abs=0.1 * s.delta_theta_max)


def test_an_episodes_windows_labels_and_steps_align():
    out = run_episode(EpisodeJob(TINY.record(), TINY.plant_seed, 0, 0, None))
    n = TINY.steps
    assert out["obs"].shape == (n, len(TINY.config().labels("proximal")))
    assert out["labels"].shape == (n, 2) and np.all(np.abs(out["labels"]) <= 1.0)
    assert np.array_equal(out["k"], np.arange(n)) and out["survived"]
    again = run_episode(EpisodeJob(TINY.record(), TINY.plant_seed, 0, 0, None))
    assert np.array_equal(out["obs"], again["obs"]) and np.array_equal(out["labels"], again["labels"])


def test_a_round_is_a_residual_folder_that_runs_only_on_its_estimator(tiny_run):
    out, _res = tiny_run
    folder = round_dir(out, 1) / "policy"
    loaded = load_residual(folder)
    assert loaded.config == TINY.config() and loaded.card["stage"] == "residual-dagger"
    data = load_data(round_dir(out, 1) / "data.npz")
    import torch

    with torch.no_grad():
        a = loaded.net(torch.as_tensor(data["obs"][:5])).numpy()
    assert a.shape == (5, 2) and np.all(np.abs(a) <= 1.0)
    design = PlantDistribution("realistic").nominal.params
    ctrl = ResidualController(design, ResidualSettings(path=str(folder)))
    sensors = SensorSpec("realistic", "proximal").build(Plant(design).model())
    ctrl.check_estimator(TINY.estimator().build(Plant(design).model(), sensors))  # its own: accepted
    with pytest.raises(ValueError, match="trained on the estimator 'ekf-adaptive'"):
        ctrl.check_estimator(EstimatorSpec("ekf").build(Plant(design).model(), sensors))


def test_a_rerun_resumes_to_the_same_curve_and_other_settings_are_refused(tiny_run):
    out, res = tiny_run
    again = train_residual_dagger(TINY, out, workers=1)
    assert json.dumps(again["curve"]) == json.dumps(res["curve"])
    with pytest.raises(RunError):
        train_residual_dagger(ResidualDaggerSettings(**(TINY.__dict__ | {"updates": 31})), out, workers=1)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("plant_seed", 0, "plant seeds (0, 1)"),
        ("selection_plant_seed", 10, "apart from the training plants"),
        ("selection_seeds", (0,), "references apart"),
        ("delta_f_max", 3.0, "must be ≤ 2.5 [N]"),
    ],
)
def test_settings_that_would_mix_training_selection_or_evaluation_are_refused(field, value, message):
    with pytest.raises(SettingError, match=re.escape(message)):
        ResidualDaggerSettings(**{field: value})


def test_the_env_starts_at_the_given_force_and_refuses_a_bad_one():
    env = GraspForceEnv(plant_preset="realistic")
    ref = reference_from_seed(0)
    _, info = env.reset(seed=0, options={"reference": ref, "start_force": 0.9 * env.params.F_ref})
    assert info["F_g"] == pytest.approx(0.9 * env.params.F_ref, rel=1e-6)
    _, info = env.reset(seed=0, options={"reference": ref})
    assert info["F_g"] == pytest.approx(env.params.F_ref, rel=1e-6)
    for bad in (-1.0, float("nan"), True, "12"):
        with pytest.raises(ValueError, match=r"start_force'\] must be a finite force > 0 \[N\]"):
            env.reset(seed=0, options={"start_force": bad})


def test_a_controller_with_settings_is_parsed_by_its_fields_types():
    spec = parse_controller("pid:bandwidth_common=100,outer_ratio=0.1")
    assert spec.name == "pid" and spec.settings == {"bandwidth_common": 100.0, "outer_ratio": 0.1}
    assert parse_controller("hold").settings == {}
    for text, message in [
        ("nothing", "one of hold, pid"),
        ("policy:x", "one of hold, pid"),
        ("pid:gain=1", "unknown setting 'gain'"),
        ("pid:outer_ratio=2", r"outer_ratio must be ≤ 1"),
        ("pid:outer_ratio", "key=value pairs"),
        ("hold:x=1", "key=value pairs"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_controller(text)


def test_the_setpoints_target_needs_the_pid_base():
    from grasp_twin.learning.residual import ResidualConfig

    with pytest.raises(SettingError, match="base 'lqr' has none"):
        ResidualConfig(base="lqr", target="setpoints")
    assert ResidualConfig(base="pid", target="setpoints").record()["delta_theta_max"] == 0.1
    assert "delta_theta_max" not in ResidualConfig(base="pid", target="force").record()  # force cards as before
