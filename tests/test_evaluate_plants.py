"""Evaluation over randomised plants × references: a row per pair, on the plant drawn for it."""

from __future__ import annotations

import pytest

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.oracle.evaluate import EpisodeTask, aggregate, evaluate, run_episode
from grasp_twin.oracle.registry import ControllerSpec

SPEC = ControllerSpec("hold")


@pytest.fixture(scope="module")
def two_by_two():
    return evaluate(SPEC, [3, 4], 40, workers=1, plants=PlantDistribution(spread_scale=2.0), plant_seed=9, n_plants=2)


def test_two_plants_by_two_references_give_four_rows_on_the_right_plants(two_by_two):
    res = two_by_two
    d = PlantDistribution(spread_scale=2.0)
    expected = [p.params.to_dict() for p in d.samples(9, 2)]
    assert res["plants"]["params"] == expected and expected[0] != expected[1]
    assert res["plants"]["seed"] == 9 and res["plants"]["count"] == 2
    assert res["plants"]["distribution"] == d.describe()
    assert [(r["plant"], r["seed"]) for r in res["per_reference"]] == [(0, 3), (0, 4), (1, 3), (1, 4)]
    assert res["table"]["references"] == 4
    assert [(pp["plant"], pp["params"], pp["table"]["references"]) for pp in res["per_plant"]] == [
        (0, expected[0], 2),
        (1, expected[1], 2),
    ]
    # the controller is designed on the nominal model; each row ran on its own plant: the same
    # row again, run alone on that plant's parameters, gives the same metrics
    task = EpisodeTask(SPEC, 4, 40, GraspParams().to_dict(), plant_params=expected[1])
    alone = run_episode(task).summary()
    row = res["per_reference"][3]
    assert row["force_err_max_N"] == pytest.approx(alone["force_err_max_N"], rel=1e-12)
    assert row["angle_err_mean_rad"] == pytest.approx(alone["angle_err_mean_rad"], rel=1e-12)


def test_a_mismatched_plant_shows_in_the_force_error(two_by_two):
    # hold runs the nominal holding voltages: on the nominal plant the force stays at F_ref, on a
    # drawn one (other R, k_v, eta, …) it settles elsewhere
    nominal = evaluate(SPEC, [3, 4], 40, workers=1)
    assert nominal["plants"] is None and "per_plant" not in nominal
    assert nominal["table"]["force_err_max_N"]["worst"] < 1e-3
    assert two_by_two["table"]["force_err_max_N"]["worst"] > 10 * nominal["table"]["force_err_max_N"]["worst"]


def test_the_per_plant_table_is_the_aggregate_of_its_rows(two_by_two):
    rows = [r for r in two_by_two["per_reference"] if r["plant"] == 1]
    table = aggregate([r | {"compute_s": [0.0]} for r in rows])
    for key in ("force_err_mean_pct", "force_err_max_N", "angle_err_mean_rad"):
        assert two_by_two["per_plant"][1]["table"][key] == table[key]


def test_plants_and_plant_params_together_are_refused():
    with pytest.raises(ValueError, match="either plant_params or a plant distribution"):
        evaluate(SPEC, [3], 10, workers=1, plants=PlantDistribution(), plant_params=GraspParams())


def test_the_estimator_travels_with_the_task_and_proximal_sensing_needs_a_model_based_one():
    res = evaluate(SPEC, [3], 10, workers=1, estimator=EstimatorSpec("measured"))
    assert res["estimator"]["name"] == "measured"
    # the measured state has no model: no estimator errors; the controller's grip figures are there
    row = res["per_reference"][0]
    assert not any(k.startswith("est_") for k in row) and not any(k.startswith("est_") for k in res["table"])
    assert row["grip_torque_err_max_mNm"] == pytest.approx(row["force_err_max_N"] * GraspParams().r_tip * 1e3)
    assert res["table"]["tension_err_max_N"]["worst"] == pytest.approx(row["tension_err_max_N"])
    with pytest.raises(ValueError, match="a model-based estimator is needed"):
        evaluate(SPEC, [3], 10, workers=1, sensors=SensorSpec(channels="proximal"), estimator=EstimatorSpec())
    with pytest.raises(
        ValueError, match="EstimatorSpec.name: unknown estimator 'kalman'; choose one of measured, ekf, ekf-adaptive"
    ):
        EstimatorSpec("kalman")


def test_the_table_carries_the_estimators_errors_against_the_true_plant():
    from grasp_twin.oracle.evaluate import aggregate

    rows = [
        {
            "force_err_mean_pct": 0.1,
            "force_err_max_N": 0.01,
            "angle_err_pct": 1.0,
            "angle_err_mean_rad": 1e-3,
            "survived": True,
            "compute_s": [1e-4],
            "est_theta_g_err_mean_rad": e,
            "est_theta_g_err_max_rad": 2 * e,
            "est_F_g_err_mean_N": 0.0,
            "est_F_g_err_max_N": 0.0,
            "grip_torque_err_rms_mNm": 10 * e,
            "tension_err_mean_N": 100 * e,
            "est_grip_torque_err_rms_mNm": e,
            "est_tension_err_max_N": 5 * e,
        }
        for e in (1e-3, 3e-3)
    ]
    t = aggregate(rows)
    assert t["est_theta_g_err_mean_rad"] == {"mean": pytest.approx(2e-3), "worst": pytest.approx(3e-3)}
    assert t["grip_torque_err_rms_mNm"] == {"mean": pytest.approx(0.02), "worst": pytest.approx(0.03)}
    assert t["tension_err_mean_N"] == {"mean": pytest.approx(0.2), "worst": pytest.approx(0.3)}
    assert t["est_grip_torque_err_rms_mNm"] == {"mean": pytest.approx(2e-3), "worst": pytest.approx(3e-3)}
    assert t["est_tension_err_max_N"] == {"mean": pytest.approx(1e-2), "worst": pytest.approx(1.5e-2)}
    # a row without the grip figures (an evaluation from before them): absent from the table, not None
    old = aggregate([{k: v for k, v in rows[0].items() if "grip" not in k and "tension" not in k}])
    assert not any("grip" in k or "tension" in k for k in old)
    assert "est_theta_g_err_mean_rad" not in aggregate([{k: v for k, v in rows[0].items() if not k.startswith("est")}])


def test_a_start_spread_starts_each_episode_off_f_ref_by_its_own_draw_and_zero_is_f_ref_exactly():
    from grasp_twin.model.task.start import START_SPREAD_MAX, drawn_start_force

    F = GraspParams().F_ref
    assert drawn_start_force(F, 0.0, 3, 1) is None  # every start before the spread existed
    draws = [drawn_start_force(F, 0.1, s, k) for s in range(40) for k in (None, 0, 1)]
    eps = [d / F - 1 for d in draws]
    assert max(abs(e) for e in eps) <= 0.1 and max(eps) > 0.05 and min(eps) < -0.05
    assert drawn_start_force(F, 0.1, 3, 1) == drawn_start_force(F, 0.1, 3, 1) != drawn_start_force(F, 0.1, 3, 2)
    for bad in (-0.01, START_SPREAD_MAX + 0.01, True):
        with pytest.raises(ValueError, match=r"start spread must be in \[0, 0.15\] \[–\]"):
            drawn_start_force(F, bad, 0)
    # the evaluation's episodes start there: the first instant holds the drawn force, the record says so
    d = PlantDistribution(spread_scale=1.0)
    res = evaluate(SPEC, [3, 4], 40, workers=1, plants=d, plant_seed=9, n_plants=2, start_spread=0.1)
    plants = d.samples(9, 2)
    ep = run_episode(
        EpisodeTask(
            SPEC,
            4,
            40,
            GraspParams().to_dict(),
            plant_params=plants[1].params.to_dict(),
            plant_options={k: v for k, v in vars(plants[1].options).items() if k != "friction"},
            plant=1,
            start_force=drawn_start_force(plants[1].params.F_ref, 0.1, 4, 1),
        )
    )
    assert ep.episode.F_g[0] == pytest.approx(drawn_start_force(plants[1].params.F_ref, 0.1, 4, 1), abs=1e-9)
    assert res["start_spread"] == 0.1
    row = next(r for r in res["per_reference"] if (r["plant"], r["seed"]) == (1, 4))
    assert row["force_err_mean_pct"] == pytest.approx(ep.summary()["force_err_mean_pct"], rel=1e-12)
    with pytest.raises(ValueError, match="lock step"):
        evaluate(ControllerSpec("cmaes-fast"), [3], 40, workers=1, start_spread=0.1)
