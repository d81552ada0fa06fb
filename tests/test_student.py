"""The privileged-teacher / sensing-student DAgger (learning.student): the student's view, the teacher's
labels, the scales, the selection rule, resume and export."""

import json

import numpy as np
import pytest

from grasp_twin.learning.policy import PolicyController, PolicySettings, load_policy
from grasp_twin.learning.rounds import load_data as _load_data
from grasp_twin.learning.rounds import round_dir as _round_dir
from grasp_twin.learning.runs import RunError
from grasp_twin.learning.student import (
    EpisodeJob,
    StudentSettings,
    run_episode,
    score,
    sensor_seed,
    student_labels,
    student_scales,
    train_student,
)
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.env import observation_labels
from grasp_twin.model.task.start import drawn_start_force
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.pid import DecoupledPID

TINY = StudentSettings(
    hidden=(16,),
    history=3,
    teacher_episodes=2,
    rounds=1,
    rollouts=2,
    steps=60,
    updates=40,
    batch=32,
    selection_plants=1,
    selection_seeds=(900,),
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("student") / "run"
    return out, train_student(TINY, out, workers=1)


def test_the_scales_hold_every_drawn_plants_rest_within_a_few_units():
    # the scales come from one set of the distribution's plants; the rests of others (another seed) must
    # land within a few units of them, or a plant the student has not seen reads as an outlier
    s = StudentSettings(plant_spread=1.0, history=1)
    scales = student_scales(s)
    assert [x.name for x in scales] == [n for n, _ in student_labels(1)]
    assert all(x.scale > 0 and np.isfinite(x.shift) and x.why for x in scales)
    by = {x.name.split("[")[0]: x for x in scales}
    worst = 0.0
    for plant in s.distribution().samples(7, 20):
        eq = equilibrium(plant.params, theta_g=0.2, options=plant.options)
        x = dict(zip(plant.model().state_names, np.asarray(eq.x, float)))
        for name in ("theta_m1", "theta_m2", "I_1", "I_2"):
            worst = max(worst, abs(x[name] - by[name].shift) / by[name].scale)
    assert 0.1 < worst < 5.0


def test_the_window_names_follow_the_proximal_observation_and_the_voltages():
    names = [n for n, _ in student_labels(2)]
    slot = [n for n, _ in observation_labels("proximal")] + ["V_1", "V_2"]
    assert names == [f"{n}[-1]" for n in slot] + [f"{n}[-0]" for n in slot]


def test_refused_settings_name_what_is_wrong():
    with pytest.raises(SettingError, match="plant_seed: plant seeds"):
        StudentSettings(plant_seed=0)
    with pytest.raises(SettingError, match="selection_plant_seed: plant seeds"):
        StudentSettings(selection_plant_seed=1)
    with pytest.raises(SettingError, match="apart from the training plants"):
        StudentSettings(plant_seed=5, selection_plant_seed=5)
    with pytest.raises(SettingError, match="selection_seeds: references apart"):
        StudentSettings(teacher_episodes=4, rounds=0, selection_seeds=(3,))
    with pytest.raises(SettingError, match="selection_seeds: references apart"):
        StudentSettings(selection_seeds=(1000,))


def test_the_teacher_is_the_pid_on_the_drawn_plants_own_parameters_and_true_state():
    # with β = 1 the applied voltages are the labels (saturated), and they are what the PID designed on the
    # drawn plant gives on that plant's true state (ideal sensors) in the harness
    job = EpisodeJob(TINY.record(), TINY.plant_seed, 3, 5, 1.0, None, 0)
    ep = run_episode(job)
    plant = TINY.distribution().plant(TINY.plant_seed, 3)
    F0 = drawn_start_force(plant.params.F_ref, TINY.start_spread, 5, 3)
    res = run_closed_loop(DecoupledPID(plant.params), reference_from_seed(5), TINY.steps, plant=plant, start_force=F0)
    assert F0 is not None and abs(res.episode.F_g[0] - F0) < 1e-6 and abs(F0 / plant.params.F_ref - 1) > 1e-3
    n = len(ep["labels"])
    assert n == TINY.steps and ep["survived"]
    np.testing.assert_allclose(ep["labels"], res.episode.U[:n], atol=1e-5)
    # another plant of the distribution is another teacher
    other = run_episode(EpisodeJob(TINY.record(), TINY.plant_seed, 4, 5, 1.0, None, 0))
    assert np.abs(other["labels"] - ep["labels"]).max() > 1e-3


def test_each_window_is_the_proximal_measurement_and_the_applied_voltage_before_it(tiny_run):
    out, _ = tiny_run
    d = _load_data(_round_dir(out, 1) / "data.npz")
    w, lab, k, ep = d["obs"], d["labels"], d["k"], d["episode"]
    slot = len(observation_labels("proximal")) + 2
    first = np.flatnonzero(ep == ep[0])
    assert w.shape[1] == TINY.history * slot and lab.shape == (len(w), 2)
    # the newest slot of the window at step k holds the voltage applied at step k − 1; the next window's
    # second-newest slot is this one's newest (a shift by one slot)
    i = first[5]
    np.testing.assert_array_equal(w[i + 1, (TINY.history - 2) * slot :][:slot], w[i, (TINY.history - 1) * slot :])
    assert k[i] == 5


def test_a_student_replays_in_the_harness_as_the_windowed_policy_it_is_exported_as(tiny_run):
    # the student of the run, alone (β = 0), gives the voltages PolicyController gives in grasp evaluate's
    # harness on the same plant, reference and sensor noise: what it was selected on is what is evaluated
    out, _ = tiny_run
    policy = _round_dir(out, 1) / "policy"
    job = EpisodeJob(TINY.record(), TINY.selection_plant_seed, 0, 900, 0.0, str(policy), 0, label=False)
    ep = run_episode(job)
    plant = TINY.distribution().plant(TINY.selection_plant_seed, 0)
    ctrl = PolicyController(plant.params, PolicySettings(str(policy)))
    assert ctrl.wants_measurement and ctrl.history == TINY.history
    h = run_closed_loop(
        ctrl,
        reference_from_seed(900),
        TINY.steps,
        plant=plant,
        sensors=SensorSpec("realistic", channels="proximal"),
        estimator=EstimatorSpec("ekf"),
        sensor_seed=sensor_seed(job),
        start_force=drawn_start_force(plant.params.F_ref, TINY.start_spread, 900, 0),
    )
    m = h.episode.metrics().to_dict()
    for key in ("force_err_mean_pct", "force_err_max_N", "angle_err_pct"):
        assert ep["metrics"][key] == pytest.approx(m[key], rel=1e-6)


def test_a_round_that_loses_a_grasp_sorts_after_every_round_that_does_not():
    held = {"lost": 0, "force_err_mean_pct": 9.0, "angle_err_pct": 30.0}
    lost_one = {"lost": 1, "force_err_mean_pct": 0.1, "angle_err_pct": 0.1}
    assert score(held) < score(lost_one)
    assert score({**held, "angle_err_pct": 1.0}) < score(held)


def test_a_run_resumes_to_the_same_policy_and_refuses_other_settings(tiny_run, tmp_path):
    out, res = tiny_run
    again = train_student(TINY, out, workers=1)
    assert again["curve"] == res["curve"]
    # an interrupted run: the last round's training and selection gone, its data kept
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    last = _round_dir(copy, TINY.rounds)
    shutil.rmtree(last / "policy")
    (last / "selection.json").unlink()
    resumed = train_student(TINY, copy, workers=1)
    a = load_policy(_round_dir(out, TINY.rounds) / "policy").card["digests"]
    b = load_policy(_round_dir(copy, TINY.rounds) / "policy").card["digests"]
    assert a == b and resumed["curve"][-1]["selection"] == res["curve"][-1]["selection"]
    with pytest.raises(RunError, match="other settings"):
        train_student(StudentSettings(**{**TINY.record(), "hidden": (8,), "selection_seeds": (900,)}), out, workers=1)


def test_the_export_is_the_kept_round_with_its_card_and_a_held_out_evaluation(tiny_run, tmp_path):
    from grasp_twin.learning.student_export import export_student

    out, _ = tiny_run
    folder = tmp_path / "policy"
    card = export_student(out, folder, eval_seeds="1000", eval_steps=20)
    best = json.loads((out / "best.json").read_text())
    kept = load_policy(_round_dir(out, best["round"]) / "policy")
    loaded = load_policy(folder)
    w = _load_data(_round_dir(out, 0) / "data.npz")["obs"][:16]
    import torch

    with torch.no_grad():
        np.testing.assert_array_equal(loaded.net(torch.as_tensor(w)).numpy(), kept.net(torch.as_tensor(w)).numpy())
    assert card["stage"] == "student" and card["history"] == TINY.history and card["observation"] == "proximal"
    assert card["kept_round"] == best["round"] and len(card["dagger_curve"]) == TINY.rounds + 1
    assert card["evaluation"]["table"]["survived"]["of"] == 5  # the five goal plants × one reference
    assert "privileged" in card["teacher"] and "true state" in card["how_made"]
