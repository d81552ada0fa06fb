"""The batched NumPy CMA-ES oracle: the search itself, its tracking against pycma's, seeds, lock step."""

import numpy as np
import pytest

from grasp_twin.learning.collect import CollectConfig, record_episode, record_lockstep
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError
from grasp_twin.oracle.cmaes import CMAESOracle, CMAESSettings
from grasp_twin.oracle.fast_cmaes import BatchedCMAES, FastCMAESOracle, FastCMAESSettings
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.lockstep import run_lockstep
from grasp_twin.oracle.registry import ControllerSpec, make_controller

P = GraspParams()


class Ellipsoid:
    """A stand-in for the simulator: J(V) = Σ_i 10^(2i/(n−1))·(V_i − target_i)², conditioning 100
    (the tests on it set w_dV = 0, so that the target is the optimum)."""

    def __init__(self, target: np.ndarray) -> None:
        self.target = target

    def horizon_cost(self, x0, U, ref, w_theta, w_F, params=None):
        # x0 (G, 1): its value picks the episode's target; sequences in G equal groups, as the simulator's
        X0 = np.atleast_2d(x0)
        rows = X0[np.arange(len(U)) // (len(U) // len(X0)), 0].astype(int)
        d = U.reshape(len(U), -1) - self.target[rows]
        return np.sum(d**2 * np.logspace(0, 2, d.shape[1]), axis=1)

    horizon_cost_unchecked = horizon_cost


def test_the_search_converges_on_an_ill_conditioned_quadratic_and_respects_the_box():
    # episode 0: optimum inside the box; episode 1: optimum beyond +V_max on the first half
    target = np.array([np.linspace(-5, 5, 10), np.r_[np.full(5, 2 * P.V_max), np.zeros(5)]])
    s = FastCMAESSettings(generations=250, tolfun=0, carry=False, w_dV=0.0)
    search = BatchedCMAES(Ellipsoid(target), P, s, 2)
    search.reset(np.zeros((2, 10)), [0, 0])
    X0 = np.array([[0.0], [1.0]])
    plan = search.solve(X0, np.zeros((2, 2500))).reshape(2, 10)
    np.testing.assert_allclose(plan[0], target[0], atol=1e-3)
    np.testing.assert_allclose(plan[1, :5], P.V_max, atol=1e-9)  # clipped candidates: the bound itself
    np.testing.assert_allclose(plan[1, 5:], 0.0, atol=0.05)
    assert np.all(np.abs(plan) <= P.V_max)


def test_tolfun_stops_a_settled_episode_early():
    target = np.zeros((1, 10))
    s = FastCMAESSettings(generations=400, tolfun=1e-8, carry=False, w_dV=0.0)
    search = BatchedCMAES(Ellipsoid(target), P, s, 1)
    search.reset(np.ones((1, 10)), [0])
    search.solve(np.zeros((1, 1)), np.zeros((1, 2500)))
    assert 20 < search.generations_run[0] < 400


def test_carry_shifts_the_plan_and_covariance_and_opens_the_new_tail():
    # after a step: plan and C shifted one control step (two voltages), C's scale moved into σ (≥ the
    # floor), and the new last pair's standard deviation σ·sqrt(C_ii) is tail_sigma [V]
    target = np.array([np.linspace(-5, 5, 10)])
    s = FastCMAESSettings(generations=30, tolfun=0, sigma_min_carry=0.5, tail_sigma=7.0, w_dV=0.0)
    search = BatchedCMAES(Ellipsoid(target), P, s, 1)
    search.reset(np.zeros((1, 10)), [0])
    best = search.solve(np.zeros((1, 1)), np.zeros((1, 2500))).reshape(10)
    np.testing.assert_array_equal(search.plan[0], np.r_[best[2:], best[-2:]])
    assert search.sigma[0] >= 0.5
    np.testing.assert_allclose(search.sigma[0] * np.sqrt(np.diag(search.C[0])[-2:]), 7.0)


def test_tracking_is_within_a_factor_of_pycma_on_the_same_references():
    # 2 references × 150 steps, 20 generations each for both (pycma's reference run is the slow part)
    steps, gens = 150, 20
    fast, ref = [], []
    for seed in (1000, 1001):
        r = reference_from_seed(seed)
        ref.append(run_closed_loop(CMAESOracle(P, CMAESSettings(generations=gens)), r, steps, P).episode.metrics())
        fast.append(
            run_closed_loop(FastCMAESOracle(P, FastCMAESSettings(generations=gens)), r, steps, P).episode.metrics()
        )
    assert all(m.survived for m in fast)
    angle = np.mean([m.angle_err_pct for m in fast]) / np.mean([m.angle_err_pct for m in ref])
    force = np.mean([m.force_err_mean_pct for m in fast]) / np.mean([m.force_err_mean_pct for m in ref])
    assert angle < FACTOR and force < FACTOR, (angle, force)


FACTOR = 2.0
"""Most the fast oracle's mean angle and force errors may exceed pycma's on those runs [–]
(measured: 1.22 and 1.14)."""


def test_same_seed_same_voltages_other_seed_other_voltages():
    r = reference_from_seed(1002)
    runs = [
        run_closed_loop(FastCMAESOracle(P, FastCMAESSettings(generations=4, seed=sd)), r, 15, P).episode.U
        for sd in (3, 3, 4)
    ]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


def test_lock_step_equals_one_episode_at_a_time():
    s = FastCMAESSettings(generations=4, tolfun=1e-3)  # tolfun: episodes stop at different generations
    refs = [reference_from_seed(sd) for sd in (1000, 1001, 1002)]
    together = [res.episode for res in run_lockstep(s, refs, 20, params=P)]
    for r, ep in zip(refs, together):
        alone = run_closed_loop(FastCMAESOracle(P, s), r, 20, P).episode
        np.testing.assert_array_equal(ep.U, alone.U)
        np.testing.assert_array_equal(ep.X, alone.X)
        assert ep.setup["controller"]["name"] == "cmaes-fast"


def test_collection_in_lock_step_records_what_one_episode_at_a_time_records():
    cfg = CollectConfig(oracle="cmaes-fast", episodes=2, max_steps=12, oracle_settings={"generations": 3})
    together = record_lockstep(cfg, [0, 1])
    for seed, arrays in zip((0, 1), together):
        alone = record_episode(cfg, seed)
        assert sorted(arrays) == sorted(alone)
        for k in alone:
            np.testing.assert_array_equal(arrays[k], alone[k])


def test_registry_builds_it_and_refuses_bad_settings():
    c = make_controller(ControllerSpec("cmaes-fast", {"generations": 2}), P, friction="stick-slip")
    assert isinstance(c, FastCMAESOracle) and c.settings.friction == "stick-slip"
    with pytest.raises(SettingError, match="popsize"):
        FastCMAESSettings(popsize=1)
    with pytest.raises(SettingError, match="w_theta"):
        FastCMAESSettings(w_theta=0, w_F=0)


def test_lock_step_on_randomised_plants_through_the_ekf_equals_one_episode_at_a_time():
    # the sensorless setting: each episode its own drawn plant, realistic proximal sensors, the EKF on the
    # nominal model; the search starts from the estimate, and each episode is the harness's episode exactly
    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.realism.randomize import PlantDistribution
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.oracle.evaluate import EpisodeTask, run_lockstep_tasks, run_task

    s = FastCMAESSettings(generations=3, tolfun=1e-3)
    plants = PlantDistribution("realistic", spread_scale=0.25).samples(0, 2)
    sens, est = SensorSpec("realistic", "proximal"), EstimatorSpec("ekf")
    refs = [reference_from_seed(sd) for sd in (1000, 1001)]
    together = run_lockstep(s, refs, 8, params=P, plants=plants, sensors=sens, estimator=est, sensor_seeds=[5, 6])
    for r, pl, sd, res in zip(refs, plants, (5, 6), together):
        alone = run_closed_loop(FastCMAESOracle(P, s), r, 8, plant=pl, sensors=sens, estimator=est, sensor_seed=sd)
        np.testing.assert_array_equal(res.episode.U, alone.episode.U)
        np.testing.assert_array_equal(res.X_hat, alone.X_hat)
        assert res.summary().keys() == alone.summary().keys()
        assert res.episode.setup["estimator"] == alone.episode.setup["estimator"]
    # and through evaluate's tasks: the group gives each task what it alone gives (but the compute)
    tasks = [
        EpisodeTask(
            ControllerSpec("cmaes-fast", {"generations": 3}),
            sd,
            6,
            P.to_dict(),
            plant_params=pl.params.to_dict(),
            sensors=sens,
            estimator=est,
            plant_options={k: v for k, v in pl.options.__dict__.items() if k != "friction"},
            plant=i,
        )
        for i, (pl, sd) in enumerate(zip(plants, (1000, 1001)))
    ]
    for got, task in zip(run_lockstep_tasks(tasks), tasks):
        want = run_task(task)
        assert {k: v for k, v in got.items() if not k.startswith("compute")} == {
            k: v for k, v in want.items() if not k.startswith("compute")
        }
    with pytest.raises(ValueError, match="share their steps"):
        run_lockstep_tasks([tasks[0], EpisodeTask(**{**tasks[1].__dict__, "steps": 5})])


def test_run_tasks_groups_lock_step_tasks_by_what_they_share_and_keeps_their_order():
    # a sweep's grid points differ in their settings: each its own group, every task's result in its place
    from grasp_twin.oracle.evaluate import EpisodeTask, run_task, run_tasks

    specs = [ControllerSpec("cmaes-fast", {"generations": 2, "w_F": w}) for w in (1e-3, 1e-1)]
    tasks = [EpisodeTask(spec, sd, 4, P.to_dict()) for sd in (0, 1) for spec in specs]  # specs interleaved
    ticks = []
    for got, task in zip(run_tasks(tasks, workers=1, progress=lambda: ticks.append(1)), tasks):
        want = run_task(task)
        assert got["seed"] == task.seed and got["force_err_mean_pct"] == want["force_err_mean_pct"]
        assert got["angle_err_mean_rad"] == want["angle_err_mean_rad"]
    assert len(ticks) == len(tasks)
