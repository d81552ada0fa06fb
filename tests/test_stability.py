"""Closed-loop analysis (oracle/stability.py, ``grasp analyze``): each linear form held against an
independent computation or the nonlinear harness."""

from __future__ import annotations

import copy
import json
import math

import control
import numpy as np
import pytest
import scipy.linalg
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.symbolic.dynamics import T_CONTROL, GraspModel, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.linearize import linearize
from grasp_twin.oracle.harness import EpisodeRun
from grasp_twin.oracle.lqr import LQRIntegral
from grasp_twin.oracle.pid import DecoupledPID
from grasp_twin.oracle.stability import (
    analyze_point,
    constant_reference,
    controller_law,
    ekf_law,
    loop_margins,
    sensor_law,
)

P = GraspParams()
THETA = 0.1


@pytest.fixture(scope="module")
def lqr():
    return LQRIntegral(P)


@pytest.fixture(scope="module")
def lqr_point(lqr):
    return analyze_point(lqr, THETA)


def _zoh(theta: float):
    eq = equilibrium(P, theta_g=theta)
    sys = linearize(P, eq.x, eq.u)
    n = sys.A.shape[0]
    E = scipy.linalg.expm(np.block([[sys.A, sys.B], [np.zeros((2, n + 2))]]) * T_CONTROL)
    return eq, E[:n, :n], E[:n, n:]


def test_lqr_closed_loop_eigenvalues_are_those_of_its_own_gain(lqr, lqr_point):
    # independent: ξ = [x; ∫e], A_aug − B_aug·K with the LQR's own K and C, the plant's ZOH step
    _, Phi, Gam = _zoh(THETA)
    n = Phi.shape[0]
    A = np.block([[Phi, np.zeros((n, 2))], [T_CONTROL * lqr.C, np.eye(2)]])
    B = np.vstack([Gam, np.zeros((2, 2))])
    expected = np.sort_complex(np.linalg.eigvals(A - B @ lqr.K))
    got = np.sort_complex(np.array([p.z for p in lqr_point.poles]))
    assert got == pytest.approx(expected, abs=1e-9)
    assert lqr_point.spectral_radius == pytest.approx(np.abs(expected).max(), abs=1e-12)
    # the design's own poles (on the Euler step) agree to the Euler/ZOH difference (O(λ·2 µs))
    assert np.abs(lqr.closed_loop_poles).max() == pytest.approx(lqr_point.spectral_radius, abs=2e-3)
    # the differential loop's phase crossover is at the Nyquist frequency, where L is real
    Lnyq = float(np.real(np.squeeze(lqr_point.loops["differential"](-1.0))))
    assert lqr_point.margins["differential"].gain_db == pytest.approx(-20 * math.log10(-Lnyq), abs=1e-9)


def test_linear_loop_follows_the_nonlinear_harness_after_a_small_pulse(lqr, lqr_point):
    # viscous plant (the linear model's), reference held at θ; a pulse of 2 V on motor 1 for 1 ms
    plant = Plant(P, ModelOptions(friction="viscous"))
    ref = constant_reference(THETA)
    steps, pulse = 150, np.array([2.0, 0.0])

    def run(kick: np.ndarray) -> np.ndarray:
        ctrl = LQRIntegral(P)
        ep = EpisodeRun(ref, plant, P)
        ctrl.reset(ref, ep.x_hat.copy())
        for k in range(steps):
            ep.advance(ctrl.act(ep.x_hat, k) + (kick if k == 0 else 0.0), 0.0)
        X = np.array(ep.X)
        return np.column_stack([ep.F, X[:, list(ep._plant_model.state_names).index("theta_g")]])

    d = run(pulse) - run(np.zeros(2))  # the pulse's response (the start transient cancels)
    A, B = np.asarray(lqr_point.closed_loop.A), np.asarray(lqr_point.closed_loop.B)
    C = np.zeros((2, A.shape[0]))
    C[:, :8] = np.asarray(linearize(P, *(lambda e: (e.x, e.u))(equilibrium(P, theta_g=THETA))).C)  # F_g, θ_g
    xi, lin = np.zeros(A.shape[0]), []
    for k in range(steps + 1):  # x_{k+1} = A·x_k + B·w_k, w the pulse at k = 0
        lin.append(C @ xi)
        xi = A @ xi + (B @ pulse if k == 0 else 0.0)
    lin = np.array(lin)
    peak = np.abs(d).max(axis=0)
    assert peak[0] > 1e-3 and peak[1] > 1e-5  # the pulse moved both the force [N] and the jaw [rad]
    err = np.abs(d - lin).max(axis=0)
    assert err[0] < 0.03 * peak[0] and err[1] < 0.03 * peak[1], (err, peak)


def test_margins_of_a_first_order_loop_are_the_analytic_ones():
    # L(z) = k·b/(z − a): |L(−1)| = k·b/(1 + a) gives GM = (1 + a)/(k·b) at ω = π/T;
    # |e^{jω} − a| = k·b gives cos(ωT) = (1 + a² − (kb)²)/(2a) and PM = 180° − ∠(e^{jωT} − a)
    a, b, k = 0.9, 0.1, 5.0
    L = control.ss([[a]], [[b]], [[k]], [[0.0]], T_CONTROL)
    m = loop_margins(L)
    assert m.gain_db == pytest.approx(20 * math.log10((1 + a) / (k * b)), abs=1e-3)
    wT = math.acos((1 + a * a - (k * b) ** 2) / (2 * a))
    pm = 180.0 - math.degrees(np.angle(np.exp(1j * wT) - a))
    assert m.phase_deg == pytest.approx(pm, abs=1e-2)
    assert m.gain_crossover == pytest.approx(wT / T_CONTROL, rel=1e-3)
    assert m.phase_crossover == pytest.approx(math.pi / T_CONTROL, rel=1e-3)


def test_each_modal_loop_closed_again_gives_the_closed_loop(lqr_point):
    want = np.sort_complex(np.linalg.eigvals(np.asarray(lqr_point.closed_loop.A)))
    for mode, L in lqr_point.loops.items():
        got = np.sort_complex(control.poles(control.feedback(L, 1)))
        assert got == pytest.approx(want, abs=1e-8), mode


@pytest.mark.parametrize("make", [LQRIntegral, DecoupledPID])
def test_exact_laws_match_finite_differences_of_act(make):
    ctrl = make(P)
    eq = equilibrium(P, theta_g=THETA)
    ctrl.reset(constant_reference(THETA), eq.x)
    law = controller_law(ctrl, THETA, eq.x)
    z0 = np.array(ctrl._z, dtype=float)

    def step(x, z):
        c = copy.deepcopy(ctrl)
        c._z = z.copy()
        u = c.act(x, 0)
        return u, c._z.copy()

    n, nz = len(eq.x), len(z0)
    for j in range(n + nz):
        h = 1e-6
        dx, dz = np.zeros(n), np.zeros(nz)
        (dx if j < n else dz)[j if j < n else j - n] = h
        (up, zp), (um, zm) = step(eq.x + dx, z0 + dz), step(eq.x - dx, z0 - dz)
        du, dznext = (up - um) / (2 * h), (zp - zm) / (2 * h)
        col_u = law.D[:, j] if j < n else law.C[:, j - n]
        col_z = law.B[:, j] if j < n else law.A[:, j - n]
        assert du == pytest.approx(col_u, rel=1e-5, abs=1e-6 * (1 + np.abs(col_u).max()))
        assert dznext == pytest.approx(col_z, rel=1e-5, abs=1e-9)


def test_policy_jacobian_matches_finite_differences():
    import torch

    from grasp_twin.learning.policy import PolicyController
    from grasp_twin.model.task.env import observe

    pol = PolicyController(P)
    eq = equilibrium(P, theta_g=THETA)
    pol.reset(constant_reference(THETA), eq.x)
    J = pol.jacobian(eq.x, 0)
    O, _names = pol.observation_jacobian()
    # the observation's map: finite differences of observe() itself (affine in x; float32 rounding)
    sens = pol._sensors
    obs = lambda x: observe(sens.measure(x), 0, pol.reference, P.F_ref, pol._mask, pol._ff)[0].astype(float)  # noqa: E731
    for i in range(len(eq.x)):
        e = np.zeros(len(eq.x))
        e[i] = 1e-2
        assert (obs(eq.x + e) - obs(eq.x - e)) / 2e-2 == pytest.approx(O[:, i], abs=2e-3)
    # the network's: central differences in float64 (its slopes change within ~1e-5 of an input)
    net = pol._net64
    o = obs(eq.x)
    Jn = np.zeros((2, len(o)))
    for i in range(len(o)):
        e = np.zeros(len(o))
        e[i] = 1e-7
        f = lambda v: net(torch.from_numpy(v[None]))[0].detach().numpy()  # noqa: E731
        Jn[:, i] = (f(o + e) - f(o - e)) / 2e-7
    assert J == pytest.approx(Jn @ O, rel=1e-5, abs=1e-6 * np.abs(J).max())


def test_ekf_steady_state_gain_is_where_its_covariance_recursion_converges():
    design = GraspModel(P)
    spec, sensors = EstimatorSpec("ekf"), SensorSpec("realistic", channels="proximal")
    eq = equilibrium(P, theta_g=THETA)
    _, channels = sensor_law(design, sensors, eq.x)
    _, K = ekf_law(design, spec, sensors, design, eq.x, eq.u, channels)
    ekf = spec.build(design, sensors.build(design))
    Phi, Gam, Gw, _ = ekf.discretise(eq.x, eq.u)
    Q = Gw @ ekf._W @ Gw.T + Gam @ ekf._V @ Gam.T
    H = np.asarray(ekf._h(eq.x)[1])
    Pk = np.eye(len(eq.x))
    for _ in range(20000):  # the filter's own recursion, Joseph form, at a fixed estimate
        Pm = Phi @ Pk @ Phi.T + Q
        Kk = np.linalg.solve(H @ Pm @ H.T + ekf._R, H @ Pm).T
        IKH = np.eye(len(eq.x)) - Kk @ H
        Pk = IKH @ Pm @ IKH.T + Kk @ ekf._R @ Kk.T
    assert K == pytest.approx(Kk, rel=1e-4, abs=1e-6 * np.abs(Kk).max())


def test_proximal_ekf_loop_separates_into_the_lqr_and_the_filter_poles(lqr, lqr_point):
    # design = plant and the EKF's prediction the plant's step: the separation principle gives
    # eig(loop) = eig(A − B·K) ∪ eig(Φ·(I − K_f·H)) ∪ {0: the delay line, the previous encoder
    # angles, the pending voltages}
    sensors, spec = SensorSpec("realistic", channels="proximal"), EstimatorSpec("ekf")
    res = analyze_point(lqr, THETA, sensors=sensors, estimator=spec)
    # plant 8 + previous encoder angles 2 + a delay line of 6 channels + EKF prior 8 + a pending pair 2 + LQR 2
    assert res.closed_loop.nstates == 8 + 2 + 6 + 8 + 2 + 2
    eq, Phi, _ = _zoh(THETA)
    design = GraspModel(P)
    _, channels = sensor_law(design, sensors, eq.x)
    _, Kf = ekf_law(design, spec, sensors, design, eq.x, eq.u, channels)
    H = np.asarray(spec.build(design, sensors.build(design))._h(eq.x)[1])
    want = np.concatenate([[p.z for p in lqr_point.poles], np.linalg.eigvals(Phi @ (np.eye(8) - Kf @ H))])
    got = np.array([p.z for p in res.poles])
    for w in want:  # each expected pole is there (a double one may split by ~√rounding)
        assert np.min(np.abs(got - w)) < 1e-6, w
    rest = sorted(np.abs(got))[: len(got) - len(want)]
    # zeros of a delay line: a defective block, which rounding moves by ~(rounding·‖A‖)^(1/k); the
    # interconnected loop rounds otherwise than a hand assembly and puts them ~1.4·10⁻⁶ from 0
    assert np.max(rest) < 1e-5
    assert res.spectral_radius == pytest.approx(lqr_point.spectral_radius, abs=1e-9)


runner = CliRunner()


def test_an_absurd_pid_gain_is_flagged_unstable():
    r = runner.invoke(app, ["analyze", "pid", "--set", "bandwidth_common=2000", "--points", "1", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    point = out["controllers"]["pid"][0]
    assert point["spectral_radius"] > 1 and "unstable" in point["codes"]
    assert out["flagged"]["pid"] == 1


def test_a_margin_threshold_flags_what_it_should():
    r = runner.invoke(app, ["analyze", "lqr", "--points", "1", "--phase-margin", "40", "--json"])
    assert r.exit_code == 0, r.output
    codes = json.loads(r.output)["controllers"]["lqr"][0]["codes"]
    # paper plant: PM 38.4° (common), 36.3° (differential); GM 3.65 dB (differential, at π/T_c)
    assert codes == ["PM common", "GM differential", "PM differential"]


@pytest.mark.parametrize(
    "args, where",
    [
        (["hold"], "CONTROLLER"),
        (["lqr", "pid", "--set", "force_tol=0.1"], "--set"),
        (["pid", "--set", "bandwidth_common=-1"], "--set"),
        (["lqr", "--points", "0"], "--points"),
        (["lqr", "--gain-margin", "-1"], "--gain-margin"),
        (["lqr", "--plant", "nowhere"], "--plant"),
        (["lqr", "--observation", "proximal"], "--observation"),
        (["policy:/nonexistent"], "CONTROLLER"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, where):
    r = runner.invoke(app, ["analyze", *args])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and where in lines[0], r.output


def test_continuous_equivalent_of_a_discrete_pole():
    from grasp_twin.oracle.stability import pole

    s = complex(-300.0, 2000.0)  # rad/s: ω_n = |s|, ζ = 300/|s|
    p = pole(np.exp(s * T_CONTROL))
    assert p.frequency == pytest.approx(abs(s), rel=1e-12)
    assert p.damping == pytest.approx(300.0 / abs(s), rel=1e-12)
    assert pole(0.0).frequency == math.inf and math.isnan(pole(1.0).damping)


def test_a_controller_s_own_linear_law_is_used(lqr, lqr_point):
    # the hook for controllers with a memory: here the LQR's law handed over by another object
    class Own:
        name, params = "own", P

        def linear_law(self, theta, x_op):
            return controller_law(lqr, theta, x_op)

    got = np.sort_complex(np.array([p.z for p in analyze_point(Own(), THETA).poles]))
    assert got == pytest.approx(np.sort_complex(np.array([p.z for p in lqr_point.poles])), abs=1e-12)
