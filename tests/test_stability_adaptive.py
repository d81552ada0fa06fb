"""The stiffness-adaptive EKF's steady-state linear law (oracle/filter_law.py) against the filter itself
(model/estimation/ekf_adaptive.py), against the plain EKF's law where the stiffness state is frozen, and in the loop."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import Measurement, SensorSpec
from grasp_twin.model.symbolic.dynamics import GraspModel, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.filter_law import Undetectable, adaptive_rest, ekf_adaptive_law
from grasp_twin.oracle.lqr import LQRIntegral
from grasp_twin.oracle.stability import analyze_point, ekf_law, sensor_law

P = GraspParams()
THETA = 0.1
PROXIMAL = SensorSpec("realistic", "proximal")


def _markov(law, steps: int) -> np.ndarray:
    """D, C·B, C·A·B, …: the law's impulse response from [y; u] over ``steps`` samples."""
    out, AkB = [law.D], law.B
    for _ in range(steps - 1):
        out.append(law.C @ AkB)
        AkB = law.A @ AkB
    return np.array(out)


def test_the_law_is_one_step_of_the_filter_at_its_converged_covariance():
    """(a) The real filter, its covariance converged at a rest, fed small impulses of each channel and
    each voltage: its estimate's central differences over 6 steps against the law's impulse response.
    Viscous friction: the filter's mean is the C step of its model, which with Coulomb's sign() would
    not be differentiable at rest (the law excludes Coulomb, as the plant's linearisation does)."""
    model = GraspModel(P, ModelOptions(friction="viscous"))
    sensors = PROXIMAL.build(model)
    est = EstimatorSpec("ekf-adaptive", scale_weight=0.74).build(model, sensors)  # w ≠ 1: its factor tested
    eq = equilibrium(P, theta_g=THETA, options=model.options)
    x_f, lam = adaptive_rest(est, model, eq.x, THETA, P.F_ref)
    np.testing.assert_allclose(x_f, eq.x, atol=1e-9)  # the filter's model is the plant's: its own rest, ŝ = 1
    assert abs(lam) < 1e-9
    _, channels = sensor_law(model, PROXIMAL, eq.x)
    adapt = ekf_adaptive_law(est, x_f, lam, eq.u, channels)
    y_all = np.asarray(model.measure(eq.x), dtype=float).ravel()
    y_op = np.array([y_all[model.measurement_index(c)] for c in channels])  # at rest: the velocities 0

    est.reset(Measurement(y_op, channels))
    for _ in range(1500):  # λ's mode settles in ~14 ms, its covariance at twice that rate
        x0 = est.update(Measurement(y_op, channels), eq.u)
    np.testing.assert_allclose(est.z, adapt.z_op, atol=1e-9)  # the rest is the filter's fixed point
    Phi_s, Gam_s, Gw, _ = est.discretise(est.z, eq.u)
    Q = Gw @ est.base._W @ Gw.T + Gam_s @ est.base._V @ Gam_s.T
    Q[-1, -1] += est._q_lam
    np.testing.assert_allclose(Phi_s @ est.P @ Phi_s.T + Q, adapt.P, rtol=1e-6, atol=1e-9 * np.abs(adapt.P).max())
    saved = (est.z.copy(), est.P.copy(), [u.copy() for u in est._pending], est._k, est._j)

    ny, steps = len(channels), 6
    scale = np.array([1e-4 if c.startswith(("theta", "omega")) else 1e-5 for c in channels] + [1e-3, 1e-3])
    want = _markov(adapt.law, steps)  # (steps, nd, ny + 2)
    for j in range(ny + 2):
        resp = []
        for sign in (1.0, -1.0):
            est.z, est.P, est._pending, est._k, est._j = (
                saved[0].copy(),
                saved[1].copy(),
                [u.copy() for u in saved[2]],
                saved[3],
                saved[4],
            )
            y, u_prev, got = y_op.copy(), eq.u.copy(), []
            for k in range(steps):  # the law's input at k is [y_k; u_k]; the filter's update(y_k, u_{k−1})
                y = y_op + (sign * scale[j] * np.eye(ny + 2)[j, :ny] if k == 0 else 0.0)
                got.append(est.update(Measurement(y, channels), u_prev) - x0)
                u_prev = eq.u + (sign * scale[j] * np.eye(ny + 2)[j, ny:] if k == 0 else 0.0)
            resp.append(np.array(got))
        fd = (resp[0] - resp[1]) / (2 * scale[j])
        lin = want[:, :, j]
        # each estimated state within 1.5 % of its peak response (measured ≤ 0.95 %, θ_g and ω_g; the
        # filter's mean is 500 Euler substeps, whose Jacobian differs from the law's exact hold by up
        # to 0.66 % a row at this point); a channel the filter does not use moves nothing
        peak = np.abs(lin).max(axis=0)
        assert np.all(np.abs(fd - lin).max(axis=0) <= 0.015 * peak + 1e-12), (j, np.abs(fd - lin).max(axis=0), peak)
        if j < ny and channels[j] not in est.used:
            assert np.abs(fd).max() < 1e-9


def test_with_the_stiffness_frozen_it_is_the_plain_ekf():
    """(b) σ_λ → 0 at ŝ = 1 on the filter's own model: the controller sees the plain EKF's estimate.
    The λ mode's gain goes as σ_λ (its pole to 1): over 300 samples its share is ~σ_λ·300 ms of it."""
    model = GraspModel(P)
    eq = equilibrium(P, theta_g=THETA)
    _, channels = sensor_law(model, PROXIMAL, eq.x)
    plain, _ = ekf_law(model, EstimatorSpec("ekf"), PROXIMAL, model, eq.x, eq.u, channels)
    frozen = ekf_adaptive_law(
        EstimatorSpec("ekf-adaptive", stiffness_noise=1e-7).build(model, PROXIMAL.build(model)),
        eq.x,
        0.0,
        eq.u,
        channels,
    )
    live = ekf_adaptive_law(
        EstimatorSpec("ekf-adaptive").build(model, PROXIMAL.build(model)), eq.x, 0.0, eq.u, channels
    )
    a, b, c = (_markov(law, 300) for law in (plain, frozen.law, live.law))
    peak = np.abs(a).max()
    assert np.abs(b - a).max() < 1e-4 * peak
    assert np.abs(c - a).max() > 1e-2 * peak  # the live stiffness state does change it (the test can fail)
    assert abs(frozen.stiffness_pole) > 1 - 1e-5 and abs(live.stiffness_pole) < 0.95


def test_on_a_softer_tendon_the_filter_rests_at_its_scale():
    """A plant with k_w × 0.85: the filter's model at E·ŝ fits its rest readings exactly at ŝ = 0.85
    (the scale the real filter converges to, tests/test_ekf_adaptive.py), and the loop is analysed there."""
    soft = Plant(P.replace(E=0.85 * P.E))
    model = GraspModel(P)
    est = EstimatorSpec("ekf-adaptive").build(model, PROXIMAL.build(soft.model()))
    eq = equilibrium(soft.params, theta_g=THETA)
    x_f, lam = adaptive_rest(est, soft.model(), eq.x, THETA, P.F_ref)
    assert np.exp(lam) == pytest.approx(0.85, rel=1e-7)
    np.testing.assert_allclose(x_f, eq.x, rtol=1e-9, atol=1e-12)
    res = analyze_point(
        LQRIntegral(P), THETA, plant=soft, design=P, sensors=PROXIMAL, estimator=EstimatorSpec("ekf-adaptive")
    )
    assert res.estimator["scale"] == pytest.approx(0.85, rel=1e-7) and res.spectral_radius < 1


def test_the_stiffness_is_seen_through_the_tension_and_not_without_one():
    """λ is detectable at a rest holding a force (the currents see the tension, the encoders its
    stretch): its mode's eigenvalue moves towards 1 as the force falls, and at no force there is no
    stabilising gain (Undetectable, not a law with an eigenvalue at 1)."""
    model = GraspModel(P)
    est = EstimatorSpec("ekf-adaptive").build(model, PROXIMAL.build(model))
    poles = []
    for force in (P.F_ref, 1.0):
        eq = equilibrium(P, theta_g=THETA, force=force)
        poles.append(abs(ekf_adaptive_law(est, eq.x, 0.0, eq.u, est.channels).stiffness_pole))
    # measured: 0.930 (τ 14 ms) at F_ref = 12.57 N, 0.994 (τ 0.17 s) at 1 N
    assert poles[0] == pytest.approx(0.930, abs=2e-3) and poles[0] < poles[1] < 1
    eq = equilibrium(P, theta_g=THETA, force=0.0)
    with pytest.raises(Undetectable, match="without a tension"):
        ekf_adaptive_law(est, eq.x, 0.0, eq.u, est.channels)


def test_lqr_through_the_adaptive_filter_separates_and_is_stable():
    """(c) The nominal plant, its model in the filter: the loop's eigenvalues are the LQR's (full state),
    the adaptive filter's Φ_m·(I − K·H) on [x; λ] with the mean's step, and zeros (the delay line, the
    previous encoder angles, the pending voltages) — λ's included, inside the unit circle; margins finite."""
    lqr = LQRIntegral(P)
    spec = EstimatorSpec("ekf-adaptive")
    res = analyze_point(lqr, THETA, sensors=PROXIMAL, estimator=spec)
    full = analyze_point(lqr, THETA)
    assert res.closed_loop.nstates == 8 + 2 + 6 + 9 + 2 + 2
    assert res.spectral_radius < 1 and res.estimator["scale"] == pytest.approx(1.0, abs=1e-12)
    model = GraspModel(P)
    eq = equilibrium(P, theta_g=THETA)
    _, channels = sensor_law(model, PROXIMAL, eq.x)
    est = spec.build(model, PROXIMAL.build(model))
    adapt = ekf_adaptive_law(est, eq.x, 0.0, eq.u, channels)
    filt = adapt.law.A[:9, :9]  # the law's prior block: Φ_m·(I − K·H) on [x; λ]
    want = np.concatenate([[p.z for p in full.poles], np.linalg.eigvals(filt)])
    got = np.array([p.z for p in res.poles])
    # each expected pole is there. The cluster near 0 (delay line, pending voltages) is defective: a
    # Jordan block of size k moves by ~(rounding·‖A‖)^(1/k), so two correct assemblies that round
    # differently (by hand, or control.interconnect) place it up to ~10⁻⁵ apart; 10⁻⁴ there, 10⁻⁵ elsewhere
    for w in want:
        assert np.min(np.abs(got - w)) < (1e-4 if abs(w) < 1e-3 else 1e-5), w
    assert np.max(sorted(np.abs(got))[: len(got) - len(want)]) < 1e-4
    assert np.max(np.abs(np.linalg.eigvals(filt))) < 1
    for m in res.margins.values():
        assert np.isfinite(m.gain_db) and np.isfinite(m.phase_deg) and m.stability_margin > 0


def test_analyze_takes_the_adaptive_estimator_and_its_settings():
    runner = CliRunner()
    args = [
        "analyze",
        "lqr",
        "--points",
        "1",
        "--sensors",
        "realistic",
        "--observation",
        "proximal",
        "--json",
        "--estimator",
    ]
    one, half = (
        json.loads(runner.invoke(app, [*args, e]).output)["controllers"]["lqr"][0]
        for e in ("ekf-adaptive", "ekf-adaptive:scale_weight=0.5")
    )
    assert one["estimator"]["scale"] == pytest.approx(1.0) and 0 < one["spectral_radius"] < 1
    # the weight scales the controller's view of λ: the same filter and, the true λ being 0, the same
    # eigenvalues (separation holds at any weight), but another loop at the plant input
    assert one["estimator"]["stiffness_pole"] == pytest.approx(half["estimator"]["stiffness_pole"])
    assert one["spectral_radius"] == pytest.approx(half["spectral_radius"], abs=1e-9)
    gm = lambda r: r["margins"]["common"]["gain_dB"]  # noqa: E731
    assert abs(gm(one) - gm(half)) > 0.05, (gm(one), gm(half))
