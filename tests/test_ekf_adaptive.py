"""The stiffness-adaptive EKF: its augmented model against the symbolic model, the tension-equivalent
state, and the scale it learns in closed loop on a plant whose tendon stiffness is not the model's."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from grasp_twin.model import GraspParams, reference_from_seed
from grasp_twin.model.estimation.ekf_adaptive import AdaptiveEKF, scaled_stiffness
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.symbolic.dynamics import GraspModel
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.lqr import LQRIntegral
from grasp_twin.oracle.pid import DecoupledPID

MODEL = Plant().model()
PROXIMAL = SensorSpec("realistic", "proximal")
F_REF = GraspParams().F_ref


def _adaptive(structure: str = "design", **settings) -> AdaptiveEKF:
    est = EstimatorSpec("ekf-adaptive", structure=structure, **settings).build(MODEL, PROXIMAL.build(MODEL))
    assert isinstance(est, AdaptiveEKF)
    return est


def _moving_state(model: GraspModel) -> np.ndarray:
    x = equilibrium(model.params, theta_g=0.05, options=replace(model.options, friction="sign")).x.copy()
    for name, v in (("omega_m1", 3.0), ("omega_m2", -2.0), ("omega_g", 0.07)):
        x[model.index(name)] = v
    return x


@pytest.mark.parametrize("structure", ["design", "realistic"])
def test_the_augmented_model_is_the_model_with_the_stiffness_scaled(structure):
    est = _adaptive(structure)
    smooth = GraspModel(
        est.filter_model.params, replace(est.filter_model.options, friction="tanh", smoothing=est.settings["smoothing"])
    )
    x, u = _moving_state(est.filter_model), np.array([3.5, 2.0])
    for s in (0.7, 1.3):
        f, A, _ = (np.asarray(m) for m in est._fz(np.append(x, np.log(s)), u))
        want = np.asarray(scaled_stiffness(smooth, s).ode(x, u)).ravel()
        np.testing.assert_allclose(f.ravel()[:-1], want, rtol=1e-9, atol=1e-9 * np.max(np.abs(want)))
        # ∂f/∂λ against a central difference of the scaled model in ln s
        h = 1e-5
        fd = (
            np.asarray(scaled_stiffness(smooth, s * np.exp(h)).ode(x, u)).ravel()
            - np.asarray(scaled_stiffness(smooth, s * np.exp(-h)).ode(x, u)).ravel()
        ) / (2 * h)
        np.testing.assert_allclose(A[:-1, -1], fd, rtol=1e-6, atol=1e-7 * np.max(np.abs(fd)))
        assert np.all(A[-1] == 0)  # λ is a random walk


def test_the_tension_equivalent_state_carries_the_scaled_tensions():
    est = _adaptive("realistic")  # asymmetric filter model, symmetric controller model
    x = _moving_state(est.filter_model)
    T = np.asarray(est.filter_model.tensions(x)).ravel()
    for s in (1.0, 0.85):
        xt = est.equivalent(x, s)
        np.testing.assert_allclose(np.asarray(MODEL.outputs(xt)).ravel()[:2], s * T, rtol=1e-10)
        np.testing.assert_allclose(MODEL.grasp_force(xt), est.filter_model.grasp_force(x) * s, rtol=1e-10)
        for name in ("theta_g", "omega_g", "I_1", "I_2"):
            assert xt[MODEL.index(name)] == x[est.filter_model.index(name)]
    same = _adaptive("design")
    np.testing.assert_allclose(
        same.equivalent(_moving_state(MODEL), 1.0), _moving_state(MODEL), rtol=1e-12, atol=1e-15
    )  # its own model at s = 1: the identity


def _run(plant: Plant, estimator: EstimatorSpec, steps: int, controller: str = "lqr"):
    ctrl = LQRIntegral(GraspParams()) if controller == "lqr" else DecoupledPID(GraspParams())
    return run_closed_loop(ctrl, reference_from_seed(0), steps, plant=plant, sensors=PROXIMAL, estimator=estimator)


@pytest.mark.parametrize("controller", ["lqr", "pid"])
def test_the_scale_converges_on_a_softer_tendon_and_the_controller_then_holds_the_true_force(controller):
    p = GraspParams()
    soft = Plant(p.replace(E=0.85 * p.E))  # k_w × 0.85
    plain = _run(soft, EstimatorSpec("ekf"), 600, controller)
    adaptive = _run(soft, EstimatorSpec("ekf-adaptive"), 600, controller)
    # measured 2026-12-15: ŝ within 1 % of 0.85 from 32 ms on, 0.849 at 0.6 s; tolerance ±1.5 %
    assert adaptive.episode.setup["estimator"]["scale"] == pytest.approx(0.85, rel=0.015)
    err = lambda r: np.mean(np.abs(r.episode.F_g[300:] - F_REF))  # noqa: E731  second half: after convergence
    # measured: plain 1.88 N (the 15 % the nominal k_w hides), adaptive 0.007 N (LQR) and 0.006 N (PID);
    # estimate F̂_g error over the whole run 1.89 N against 0.042 N
    assert err(plain) > 0.1 * F_REF
    assert err(adaptive) < 0.01 * err(plain)
    assert adaptive.estimator_stats()["est_F_g_err_mean_N"] < 0.05 * plain.estimator_stats()["est_F_g_err_mean_N"]


def test_on_the_nominal_stiffness_it_stays_the_plain_ekf():
    plant = Plant()
    plain = _run(plant, EstimatorSpec("ekf"), 300)
    adaptive = _run(plant, EstimatorSpec("ekf-adaptive"), 300)
    assert adaptive.episode.setup["estimator"]["scale"] == pytest.approx(1.0, abs=0.01)
    # measured: F̂_g within 0.037 N of the plain EKF's after 50 ms, θ̂_g within 2.1 mrad, F_g within 0.031 N
    np.testing.assert_allclose(adaptive.F_g_hat[50:], plain.F_g_hat[50:], atol=0.005 * F_REF)
    th = MODEL.index("theta_g")
    np.testing.assert_allclose(adaptive.X_hat[:, th], plain.X_hat[:, th], atol=5e-3)
    np.testing.assert_allclose(adaptive.episode.F_g[100:], plain.episode.F_g[100:], atol=0.005 * F_REF)


def test_the_scale_weight_gives_the_controller_a_power_of_the_scale():
    est = _adaptive()
    x = _moving_state(MODEL)
    weighted = _adaptive(scale_weight=0.5)
    for e in (est, weighted):
        e.reset(PROXIMAL.build(MODEL).measure(x))
        e.z[-1] = np.log(0.81)
    np.testing.assert_allclose(weighted._rolled(), est.equivalent(est.z[:-1], 0.9), rtol=1e-12)
    with pytest.raises(ValueError, match="scale_weight"):
        EstimatorSpec("ekf-adaptive", scale_weight=1.5)


def test_estimator_spec_refuses_an_unknown_structure():
    with pytest.raises(ValueError, match="structure must be 'design' or a plant preset"):
        EstimatorSpec("ekf-adaptive", structure="nope")


def test_the_goal_plants_force_floor_from_proximal_signals():
    """F_g = r_p/(2·r_tip)·(T_d1 + T_d2): r_tip is in no equation of motion and r_p only in the jaw's
    (seen as J_G/r_p², b_g/r_p², τ_c,g/r_p, all randomised), so an exact tension still misses the force
    by the plant's r_p/r_tip factor; and the currents read the tension through η, η_b, r_s, k_t. The
    figures docs/results/sensorless.md quotes for the goal plants (realistic, quarter spread, seed 0)."""
    from grasp_twin.model.realism.force_path import geometry_factor
    from grasp_twin.model.realism.presets import records
    from grasp_twin.model.realism.randomize import PlantDistribution

    nominal, options = records("realistic")

    def currents(p: GraspParams) -> float:  # I_1 + I_2 holding F_ref at rest [A]
        e = equilibrium(p, theta_g=0.0, options=options)
        return e.I_1 + e.I_2

    plants = [pl.params for pl in PlantDistribution("realistic", 0.25).samples(0, 5)]
    geometry = np.array([geometry_factor(p, nominal) - 1 for p in plants])
    current_path = np.array([currents(nominal) / currents(p) - 1 for p in plants])
    np.testing.assert_allclose(geometry, [-0.036, -0.039, 0.054, -0.003, 0.047], atol=6e-4)
    np.testing.assert_allclose(current_path, [-0.033, -0.102, 0.025, 0.070, 0.022], atol=6e-4)
    assert np.mean(np.abs(geometry)) > 0.02 and np.max(np.abs(geometry)) * F_REF > 0.5  # the goal: 2 %, 0.5 N
