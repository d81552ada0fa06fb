"""The EKF: its Jacobians and discretisation against the model, and closed loops through it on proximal sensors."""

from __future__ import annotations

import pickle
from dataclasses import replace

import numpy as np
import pytest
import scipy.signal

from grasp_twin.model import GraspParams, coulomb_quanta, reference_from_seed
from grasp_twin.model.estimation.ekf import EKF
from grasp_twin.model.estimation.estimator import EstimatorSpec, MeasuredState
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.symbolic.dynamics import T_CONTROL, GraspModel
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.registry import ControllerSpec, make_controller

MODEL = Plant().model()
PROXIMAL = SensorSpec("realistic", "proximal")


def _ekf(sensors: SensorSpec = PROXIMAL, **settings) -> EKF:
    ekf = EstimatorSpec("ekf", **settings).build(MODEL, sensors.build(MODEL))
    assert isinstance(ekf, EKF)
    return ekf


def _moving_state() -> np.ndarray:
    x = equilibrium(theta_g=0.05).x.copy()
    for name, v in (("omega_m1", 3.0), ("omega_m2", -2.0), ("omega_g", 0.07)):  # velocities near ε: tanh curves
        x[MODEL.index(name)] = v
    return x


def test_jacobians_match_finite_differences_of_the_smoothed_model():
    ekf = _ekf()
    smooth = GraspModel(GraspParams(), replace(MODEL.options, friction="tanh", smoothing=ekf.settings["smoothing"]))
    x, u = _moving_state(), np.array([3.5, 2.0])
    f, A, B = (np.asarray(m) for m in ekf._f(x, u))
    np.testing.assert_allclose(f.ravel(), np.asarray(smooth.ode(x, u)).ravel(), rtol=1e-12, atol=1e-9)
    ode = lambda xx, uu: np.asarray(smooth.ode(xx, uu), dtype=float).ravel()  # noqa: E731
    scale = np.maximum(np.abs(x), 1.0)
    for j in range(MODEL.nx):
        h = 1e-6 * scale[j]
        e = np.zeros(MODEL.nx)
        e[j] = h
        fd = (ode(x + e, u) - ode(x - e, u)) / (2 * h)
        np.testing.assert_allclose(A[:, j], fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(fd)) + 1e-9)
    for j in range(MODEL.nu):
        e = np.zeros(MODEL.nu)
        e[j] = 1e-6
        np.testing.assert_allclose(B[:, j], (ode(x, u + e) - ode(x, u - e)) / 2e-6, rtol=1e-6, atol=1e-9)
    # the measurement Jacobian: h is linear, so H is the model's measure matrix on the used rows
    h, H = (np.asarray(m) for m in ekf._h(x))
    rows = [MODEL.measurement_index(c) for c in ekf.used]
    np.testing.assert_allclose(H, MODEL.measure_matrix[rows], rtol=1e-14, atol=0)


def test_discretisation_is_the_zero_order_hold_of_the_linearisation():
    ekf = _ekf()
    x, u = _moving_state(), np.array([3.5, 2.0])
    Phi, Gam, Gw, dx = ekf.discretise(x, u)
    f, A, B = (np.asarray(m) for m in ekf._f(x, u))
    Ad, BGd, *_ = scipy.signal.cont2discrete((A, np.hstack([B, ekf._G]), np.eye(MODEL.nx), 0), T_CONTROL, "zoh")
    np.testing.assert_allclose(Phi, Ad, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.hstack([Gam, Gw]), BGd, rtol=1e-7, atol=1e-9 * np.abs(BGd).max())
    # Ψ·f: the affine step of the linearisation, ∫₀^T e^{Aτ}dτ·f(x, u)
    psi = scipy.signal.cont2discrete((A, f.reshape(-1, 1), np.eye(MODEL.nx), 0), T_CONTROL, "zoh")[1]
    np.testing.assert_allclose(dx, psi.ravel(), rtol=1e-7, atol=1e-9 * np.abs(psi).max())


def test_the_start_is_the_rest_state_of_the_measured_motors():
    # at rest the tendon torques on the jaw balance: the jaw angle follows from the motor angles alone
    ekf = _ekf(SensorSpec("realistic", "proximal", encoder_counts=0, current_noise=0.0, current_lsb=0.0))
    sens = SensorSpec("ideal", "proximal").build(MODEL)
    for theta_g in (-0.2, 0.0, 0.13):
        x0 = equilibrium(theta_g=theta_g).x
        np.testing.assert_allclose(ekf.reset(sens.measure(x0)), x0, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("controller", ["lqr", "pid"])
def test_lqr_and_pid_through_the_ekf_on_proximal_realistic_sensors_keep_the_grasp(controller):
    p = GraspParams()
    ref = reference_from_seed(1)
    res = run_closed_loop(
        make_controller(ControllerSpec(controller), p),
        ref,
        400,
        p,
        sensors=PROXIMAL,
        estimator=EstimatorSpec("ekf"),
        sensor_seed=1,
    )
    m = res.summary()
    assert m["survived"]
    # measured (seed 1, 400 steps, nominal plant): mean jaw error 0.10 mrad (LQR) / 0.09 mrad (PID),
    # max 5.6 / 4.3 mrad; distal force error mean 1.4e-4 N, max 4.6e-4 N (one encoder count is 3.8e-4 N)
    assert m["est_theta_g_err_mean_rad"] < 1e-3 and m["est_theta_g_err_max_rad"] < 0.02
    assert m["est_F_g_err_mean_N"] < 1e-3 and m["est_F_g_err_max_N"] < 5e-3
    assert m["force_err_max_N"] < 0.1 and m["angle_err_mean_rad"] < 5e-3  # ideal sensors: 0.07 mrad (LQR)
    # the grip torque and tensions: the plant's F_g·r_tip against F_ref·r_tip, and the estimator's
    # model (here the plant's parameters: the same r_tip) against the plant
    assert m["grip_torque_err_mean_mNm"] == pytest.approx(m["force_err_mean_pct"] / 100 * p.F_ref * p.r_tip * 1e3)
    assert m["tension_err_max_N"] == pytest.approx(m["force_err_max_N"] * p.r_tip / p.r_p)
    assert m["grip_torque_err_rms_mNm"] >= m["grip_torque_err_mean_mNm"]
    assert m["est_grip_torque_err_mean_mNm"] == pytest.approx(m["est_F_g_err_mean_N"] * p.r_tip * 1e3, rel=1e-9)
    assert m["est_grip_torque_err_max_mNm"] >= m["est_grip_torque_err_rms_mNm"] >= m["est_grip_torque_err_mean_mNm"]
    # the tensions on the jaw: their mean is F_g·r_tip/r_p for the plant and the filter's model alike,
    # so the tensions' common error is that of F̂_g; their difference (the jaw's torque) errs on its own
    T, T_hat = res.T[1:], res.T_hat[1:]
    np.testing.assert_allclose(T.mean(axis=1), res.episode.F_g[1:] * p.r_tip / p.r_p, rtol=1e-12)
    assert m["est_tension_err_mean_N"] == pytest.approx(np.abs(T_hat - T).mean(), rel=1e-12)
    assert m["est_tension_err_mean_N"] >= m["est_F_g_err_mean_N"] * p.r_tip / p.r_p * (1 - 1e-9)
    assert 0 < m["est_tension_err_mean_N"] < 0.05 and m["est_tension_err_max_N"] < 1.0
    assert res.X_hat.shape == res.episode.X.shape and res.estimate_names == MODEL.state_names
    assert res.episode.setup["estimator"]["name"] == "ekf"
    assert res.episode.setup["estimator"]["channels_used"] == ["theta_m1", "theta_m2", "I_1", "I_2"]
    # the same sensor seed, the same run
    again = run_closed_loop(
        make_controller(ControllerSpec(controller), p),
        ref,
        50,
        p,
        sensors=PROXIMAL,
        estimator=EstimatorSpec("ekf"),
        sensor_seed=1,
    )
    np.testing.assert_array_equal(again.X_hat, res.X_hat[:51])


def test_estimator_spec_builds_either_and_only_a_model_based_one_reports_errors():
    spec = EstimatorSpec("ekf", smoothing=0.05)
    assert pickle.loads(pickle.dumps(spec)) == spec
    assert isinstance(EstimatorSpec().build(MODEL, SensorSpec().build(MODEL)), MeasuredState)
    p = GraspParams()
    plain = run_closed_loop(make_controller(ControllerSpec("lqr"), p), reference_from_seed(0), 5, p)
    assert not any(k.startswith("est_") for k in plain.summary())
    assert plain.T is None and plain.T_hat is None and "grip_torque_err_mean_mNm" in plain.summary()
    with pytest.raises(ValueError, match="EstimatorSpec.smoothing must be > 0"):
        EstimatorSpec("ekf", smoothing=0.0)


def test_the_delay_is_undone_by_rolling_the_filter_forward():
    # exact sensors one sample late: the EKF's estimate is the state now, not the one measured
    p = GraspParams()
    late = SensorSpec("realistic", "proximal", encoder_counts=0, current_noise=0.0, current_lsb=0.0, velocity="ideal")
    res = run_closed_loop(
        make_controller(ControllerSpec("lqr"), p),
        reference_from_seed(2),
        200,
        p,
        sensors=late,
        estimator=EstimatorSpec("ekf"),
    )
    X, X_hat = res.episode.X, res.X_hat
    i = MODEL.index("theta_m1")
    err_now = np.abs(X_hat[1:, i] - X[1:, i]).max()
    err_late = np.abs(X[:-1, i] - X[1:, i]).max()  # reading the late sample as the state: 0.12 rad
    # Exact up to the Coulomb chatter (model reference §3): the filter's update rounds
    # differently from the plant's step, and where a motor or the jaw sticks one flip of the
    # sign law moves its velocity by a quantum τ_c·Δt/J, which then integrates for a control
    # step. Measured 7e-13 rad (motor) and 7e-12 rad (jaw) with the native build here, 3.2e-6
    # and 6.3e-4 rad with the portable one; a few quanta·T_c allow any build, and stay far
    # below what reading the late sample costs.
    q = coulomb_quanta(p)
    assert err_now < 20 * q[MODEL.index("omega_m1")] * T_CONTROL and err_late > 0.1
    jaw = res.summary()["est_theta_g_err_max_rad"]  # exact sensors, the exact model: the jaw too
    assert jaw < 5 * q[MODEL.index("omega_g")] * T_CONTROL


def test_estimator_errors_are_mean_and_max_of_the_absolute_differences():
    from grasp_twin.model.task.metrics import estimator_errors

    e = estimator_errors([0.0, 0.1, 0.2], [0.0, 0.13, 0.19], [12.0, 12.5, 13.0], [12.2, 12.5, 12.6])
    assert e == pytest.approx(
        {
            "est_theta_g_err_mean_rad": 0.04 / 3,
            "est_theta_g_err_max_rad": 0.03,
            "est_F_g_err_mean_N": 0.2,
            "est_F_g_err_max_N": 0.4,
        }
    )
    with pytest.raises(ValueError, match="equal, non-empty arrays"):
        estimator_errors([0.0], [0.0, 1.0], [1.0], [1.0])


def test_estimator_grip_torque_and_tension_errors_on_hand_computed_values():
    from grasp_twin.model.task.metrics import estimator_errors

    z = [0.0, 0.0, 0.0]
    F, F_hat = [12.0, 12.5, 13.0], [12.2, 12.5, 12.6]
    T = np.full((3, 2), 40.0)
    T_hat = T + [[0.1, -0.3], [0.0, 0.0], [0.2, 0.0]]
    e = estimator_errors(z, z, F, F_hat, 0.01, 0.01, T, T_hat)
    # |ΔF| = 0.2, 0, 0.4 N at r_tip 10 mm: 2, 0, 4 mN·m; RMS √(20/3) ≥ the mean 2
    assert e["est_grip_torque_err_mean_mNm"] == pytest.approx(2.0)
    assert e["est_grip_torque_err_max_mNm"] == pytest.approx(4.0)
    assert e["est_grip_torque_err_rms_mNm"] == pytest.approx(np.sqrt(20 / 3))
    # over the steps and both tendons: (0.1 + 0.3 + 0.2)/6, max 0.3
    assert e["est_tension_err_mean_N"] == pytest.approx(0.1) and e["est_tension_err_max_N"] == pytest.approx(0.3)
    # τ̂ is the estimator's model's: a tip 10 % longer errs by 10 % of the torque at the exact force
    off = estimator_errors(z, z, F, F, 0.01, 0.011)
    assert off["est_grip_torque_err_max_mNm"] == pytest.approx(13.0 * 0.001 * 1e3)
    assert not any(k.startswith("est_tension") for k in off)
    assert "est_grip_torque_err_mean_mNm" not in estimator_errors(z, z, F, F_hat)  # no radii: the old record
    with pytest.raises(ValueError, match="tensions must be"):
        estimator_errors(z, z, F, F_hat, T=T[:2], T_hat=T_hat[:2])
