"""The closed-loop harness, the controllers' design pieces, and each controller on the plant."""

import numpy as np
import pytest

from grasp_twin.model import GraspModel, GraspParams, ModelOptions, make_simulator, steady_motion
from grasp_twin.model.reference import Reference, reference_from_seed
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.oracle.cmaes import CMAESOracle, CMAESSettings
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.linear import control_step_matrices, motor_modes
from grasp_twin.oracle.lqr import LQRIntegral
from grasp_twin.oracle.registry import ControllerSpec, make_controller
from grasp_twin.oracle.sweeps import knee

P = GraspParams()


class _Ramp:
    """A scripted plant: the jaw steps by 1 mrad per control step and F_g rises by 0.1 N per step."""

    model = GraspModel()

    def step(self, x, u):
        return x + np.array([0, 0, 0, 0, 1e-3, 0, 0, 0])

    def outputs(self, x):
        k = round((x[4] - self.theta0) / 1e-3)
        return np.array([0.0, 0.0, P.F_ref + 0.1 * k])


class _Zero:
    name = "zero"

    def reset(self, reference, x0):
        self.x0 = x0

    def act(self, x, k):
        return np.zeros(2)


def test_harness_metrics_on_a_hand_computed_case():
    # reference θ_ref(t) = 0.05·sin(2π·t) − 0.05 (one harmonic), the scripted jaw θ_g,k = θ_0 + k·1e-3,
    # F_g,k = F_ref + 0.1·k: the band of 2.5 N is left at k = 26, so the episode has 26 steps.
    ref = Reference("sin", (0.05, 0.0, 0.0), (1.0, 2.0, 3.0), 0.0, -0.05)
    plant = _Ramp()
    plant.theta0 = float(ref(0.0))
    res = run_closed_loop(_Zero(), ref, 100, P, sim=plant)
    m = res.episode.metrics()
    k = np.arange(1, 27)
    theta_ref = ref(k * 1e-3)
    err = np.abs(plant.theta0 + k * 1e-3 - theta_ref)
    assert not m.survived and m.steps == 26
    assert m.force_err_max_N == pytest.approx(2.6)
    assert m.force_err_mean_pct == pytest.approx(100 * np.mean(0.1 * k) / P.F_ref)
    assert m.angle_err_mean_rad == pytest.approx(err.mean())
    assert m.angle_err_pct == pytest.approx(100 * err.mean() / np.ptp(theta_ref))
    assert res.compute_s.shape == (26,) and np.all(res.compute_s >= 0)
    stats = res.compute_stats()
    assert 0 <= stats["compute_median_s"] <= stats["compute_p99_s"]


def test_feedforward_is_the_models_quasi_steady_motion():
    ff = Feedforward(P, friction_band=0.0)
    m = GraspModel()
    for theta, omega in [(0.1, 0.5), (-0.2, -1.3), (0.05, 0.0)]:
        x, u = ff.at(theta, omega)
        e = steady_motion(P, theta, omega)
        assert x == pytest.approx(e.x, rel=1e-9, abs=1e-9) and u == pytest.approx(e.u, rel=1e-9)
        acc = np.asarray(m.ode(x, u)).ravel()[[1, 3, 5]]
        assert np.abs(acc).max() < 1e-5  # rad/s², against terms of ~1e7
    # with the default band of one jaw quantum (≈ 0.29 rad/s) the Coulomb terms ramp in
    banded = Feedforward(P)
    assert banded.friction_band == pytest.approx(P.tau_c_g * 2e-6 / P.J_G)
    assert banded.at(0.1, 0.5)[1] == pytest.approx(ff.at(0.1, 0.5)[1])  # beyond the band: the same
    w = banded.friction_band / 2
    coulomb_step = ff.at(0.0, 1e-12)[1] - ff.at(0.0, 0.0)[1]  # the voltage jump at ω_g = 0⁺
    assert np.all(np.abs(coulomb_step) > 1e-3)
    assert banded.at(0.1, w)[1] == pytest.approx(ff.at(0.1, w)[1] - 0.5 * coulomb_step, rel=1e-9)


def test_control_step_matrices_are_the_plants_linear_part():
    Ad, Bd = control_step_matrices(P)
    sim = make_simulator("c", model=GraspModel(P, ModelOptions(friction="viscous")))
    eq = equilibrium(P)
    dx = np.array([0.01, 2.0, -0.01, -1.0, 0.002, 0.3, 0.01, -0.01])
    du = np.array([0.3, -0.2])
    x1 = sim.step(eq.x + dx, eq.u + du) - sim.step(eq.x, eq.u)
    assert x1 == pytest.approx(Ad @ dx + Bd @ du, rel=1e-8, abs=1e-12)


def test_pid_gains_place_the_poles():
    common, diff, jaw_gain = motor_modes(P)
    assert jaw_gain == pytest.approx(P.r_s / (P.gear_ratio * P.r_p), rel=1e-12)
    assert abs(diff.a) < 1e-6 * abs(common.a)  # a free jaw loads the differential mode with no spring
    w, z = 300.0, 0.8
    kp, ki, kd = common.pid_gains(w, z)
    # closed loop s³ + (g·K_d − b)s² + (g·K_p − a)s + g·K_i
    poles = np.roots([1, common.g * kd - common.b, common.g * kp - common.a, common.g * ki])
    want = np.roots(np.polymul([1, w], [1, 2 * z * w, w**2]))
    assert np.sort_complex(poles) == pytest.approx(np.sort_complex(want), rel=1e-9)


def test_the_pids_dither_is_its_force_setpoint_moved_by_a_square_wave():
    # A·sgn(sin 2π f t) on F*: each step's voltages are those of the plain PID told that setpoint
    from grasp_twin.oracle.pid import DecoupledPID, PIDSettings

    s = PIDSettings(dither_force=0.5, dither_half_period=12)
    assert [s.dither(k) for k in (0, 11, 12, 23, 24, 47, 48)] == [0.5, 0.5, -0.5, -0.5, 0.5, -0.5, 0.5]
    assert PIDSettings().dither(5) == 0.0
    ref, x0 = reference_from_seed(2), equilibrium(P, theta_g=float(reference_from_seed(2)(0.0))).x
    dithered, plain = DecoupledPID(P, s), DecoupledPID(P)
    dithered.reset(ref, x0)
    plain.reset(ref, x0)
    rng = np.random.default_rng(0)
    for k in range(40):
        x = x0 + rng.normal(0.0, 1e-3, x0.shape)
        u = dithered.act(x, k, force_target=P.F_ref + 0.1)
        np.testing.assert_array_equal(u, plain.act(x, k, force_target=P.F_ref + 0.1 + s.dither(k)))
    with pytest.raises(ValueError, match=r"dither_half_period must be ≥ 1 \[control steps\]"):
        PIDSettings(dither_half_period=0)


def test_lqr_closed_loop_is_stable():
    assert np.abs(LQRIntegral(P).closed_loop_poles).max() < 1.0


@pytest.mark.parametrize("name", ["pid", "lqr", "mpc"])
def test_controllers_track_and_hold_on_a_short_episode(name):
    ref = reference_from_seed(1)
    res = run_closed_loop(make_controller(ControllerSpec(name), P), ref, 400, P)
    hold = run_closed_loop(make_controller(ControllerSpec("hold"), P), ref, 400, P).episode.metrics()
    m = res.episode.metrics()
    assert m.survived and m.force_err_max_N < 0.15
    assert m.angle_err_pct < 3.0 and m.angle_err_pct < 0.1 * hold.angle_err_pct


def _small_cmaes(seed=0):
    # the paper's cost (w_dV = 0), on which the thresholds below were set: a budget this small
    # has a worst force error that varies with the seed (0.004–0.3 N over seeds 0–5, either cost)
    return CMAESOracle(P, CMAESSettings(horizon=3, popsize=8, generations=12, seed=seed, w_dV=0.0))


def test_cmaes_tracks_and_is_reproducible_from_its_seed():
    ref = reference_from_seed(2)
    np.random.seed(1)
    a = run_closed_loop(_small_cmaes(5), ref, 60, P)
    np.random.seed(2)  # the global generator is not the oracle's
    b = run_closed_loop(_small_cmaes(5), ref, 60, P)
    c = run_closed_loop(_small_cmaes(6), ref, 60, P)
    assert np.array_equal(a.episode.U, b.episode.U)
    assert not np.array_equal(a.episode.U, c.episode.U)
    hold = run_closed_loop(make_controller(ControllerSpec("hold"), P), ref, 60, P).episode.metrics()
    m = a.episode.metrics()
    assert m.force_err_max_N < 0.05 and m.angle_err_mean_rad < 0.2 * hold.angle_err_mean_rad


def test_cmaes_leaves_numpys_global_generator_alone():
    state = np.random.get_state()[1].copy()
    run_closed_loop(_small_cmaes(), reference_from_seed(0), 5, P)
    assert np.array_equal(np.random.get_state()[1], state)


def test_knee_of_a_synthetic_front():
    x = np.logspace(0, 4, 9)
    y = np.where(np.arange(9) <= 4, 1e4 / x**0.1, 1e4 / x[4] ** 0.1 / (x / x[4]) ** 3)  # bends at index 4
    # two power laws (slopes −0.1 and −3.1 in log-log) meeting at index 4: the bend is exactly there
    assert knee(x, y) == 4
    assert knee(x[::-1], y[::-1]) == 4  # either order of the front
    assert knee(x, 1e4 / x) in range(9)  # a straight front has no knee but still names a point


def test_bad_specs_are_refused():
    with pytest.raises(ValueError, match="unknown controller"):
        ControllerSpec("ppo")
    with pytest.raises(ValueError, match="unknown setting"):
        ControllerSpec("cmaes", {"horizn": 3})


def test_friction_sweep_sets_the_plants_mu_phi_and_more_friction_costs_force():
    from grasp_twin.oracle.sweeps import friction

    res = friction(["pid"], [0.0, 0.4], [1000], 200, workers=1)
    assert [(r["controller"], r["mu_phi"]) for r in res["rows"]] == [("pid", 0.0), ("pid", 0.4)]
    low, high = res["rows"]
    # a stick band of 2·T·sinh(μΦ) ≈ 65 N at μΦ = 0.4 (realism reference §2) separates the motor-side tension
    # from the jaw's: the controller, designed on the frictionless model, misses the distal force by more
    assert high["force_err_mean_pct"] > 2 * low["force_err_mean_pct"]
    with pytest.raises(ValueError, match="increasing order"):
        friction(["pid"], [0.4, 0.0], [1000], 200, workers=1)
    with pytest.raises(ValueError, match="no tendon-path friction to sweep"):
        friction(["pid"], [0.0, 0.4], [1000], 200, preset_name="paper", workers=1)
