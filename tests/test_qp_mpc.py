"""The constrained MPC: its QP against an independent solve, its sensitivities against the linearised
model, tracking."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_twin.model import GraspParams, reference_from_seed
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.qp_mpc import QPMPC, QPMPCSettings
from grasp_twin.oracle.registry import ControllerSpec, make_controller

P = GraspParams()


def _problem(offset: float, rate_weight: float, solver: str = "daqp", H: int = 4):
    """The Gauss-Newton QP terms of the first step of reference 0, the target angle shifted by ``offset`` [rad]."""
    c = QPMPC(P, QPMPCSettings(horizon=H, rate_weight=rate_weight, solver=solver))  # type: ignore[arg-type]
    ref = reference_from_seed(0)
    x0 = equilibrium(P, theta_g=float(ref(0.0))).x
    c.reset(ref, x0)
    t = np.arange(1, H + 1) * T_CONTROL
    target = np.stack([np.full(H, P.F_ref), ref(t) + offset], axis=1)
    r, S = c._fd(x0, c.plan, target)
    Hq, g = c.qp_terms(c.plan, r, S, c._warm.last)
    return c, Hq, g


def _q(Hq, g, d):
    return 0.5 * d @ Hq @ d + g @ d


def test_without_an_active_bound_the_qp_step_is_the_unconstrained_gauss_newton_step():
    c, Hq, g = _problem(offset=1e-3, rate_weight=1e-4)
    free = np.linalg.solve(Hq, -g)  # independent: the normal equations in NumPy
    assert np.all(np.abs(c.plan.ravel() + free) < P.V_max - 1.0)  # no bound near: the case this test is about
    np.testing.assert_allclose(c.solve_qp(c.plan, Hq, g, c._warm.lam)[0], free, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("solver", ["daqp", "qpoases", "osqp"])
def test_a_saturating_step_is_the_constrained_optimum_not_the_clipped_one(solver):
    c, Hq, g = _problem(offset=0.3, rate_weight=1e-8, solver=solver)
    U = c.plan.ravel()
    lb, ub = -P.V_max - U, P.V_max - U
    d = c.solve_qp(c.plan, Hq, g, c._warm.lam)[0]
    assert np.all(d >= lb - 1e-9) and np.all(d <= ub + 1e-9)
    clipped = np.clip(np.linalg.solve(Hq, -g), lb, ub)
    assert np.any(np.isclose(d, lb) | np.isclose(d, ub))  # a voltage saturates
    assert not np.allclose(d, clipped, atol=1e-3)
    assert _q(Hq, g, d) < _q(Hq, g, clipped) - 1e-6 * abs(_q(Hq, g, clipped))
    # KKT of the box QP: the gradient vanishes on free variables and points outward on active ones
    grad = Hq @ d + g
    free = (d > lb + 1e-6) & (d < ub - 1e-6)
    scale = np.abs(Hq).max() * P.V_max
    assert np.all(np.abs(grad[free]) <= 1e-6 * scale)
    assert np.all(grad[np.isclose(d, ub)] <= 1e-6 * scale) and np.all(grad[np.isclose(d, lb)] >= -1e-6 * scale)


def test_finite_difference_sensitivities_match_the_linearised_model_away_from_zero_velocity():
    """With every velocity one-signed over the horizon the Coulomb terms are constant, the
    plant is affine, and the exact plant's differences equal the linearised model's S
    (up to 2 µs Euler against the exact discretisation)."""
    H = 3
    fd = QPMPC(P, QPMPCSettings(horizon=H, fd_step=1e-3, fd_basis="pulse"))
    lin = QPMPC(P, QPMPCSettings(horizon=H, sensitivity="tanh"))
    ref = reference_from_seed(0)
    x = equilibrium(P, theta_g=0.0).x
    u = np.array([18.0, -14.0])
    x = fd.sim.rollout(x, np.tile(u, (30, 1)))[-1]  # 30 ms of a hard push: the motors and the jaw moving
    U = np.tile(u, (H, 1))
    X = fd.sim.rollout(x, U)
    names = fd.sim.model.state_names
    for v in ("omega_m1", "omega_m2", "omega_g"):
        w = X[:, names.index(v)]
        assert np.all(np.abs(w) > 1e-2) and len(set(np.sign(w))) == 1, v  # the condition of this test
    fd.reset(ref, x)
    target = np.zeros((H, 2))
    _, S_fd = fd._fd(x, U, target)
    S_lin = lin._tanh_S(x, u)
    np.testing.assert_allclose(S_fd, S_lin, rtol=2e-3, atol=2e-3 * np.abs(S_lin).max())


def test_a_zero_rate_weight_is_refused_with_its_unit():
    with pytest.raises(SettingError, match=r"rate_weight.*1/V²"):
        QPMPCSettings(rate_weight=0.0)


@pytest.mark.parametrize("friction", ["sign", "stick-slip"])
def test_tracks_a_training_reference_with_either_friction_law(friction):
    ref = reference_from_seed(0)
    c = make_controller(ControllerSpec("mpc-qp"), P, friction=friction)
    res = run_closed_loop(c, ref, 300, P, friction=friction)
    m = res.episode.metrics()
    assert res.episode.survived and c.qp_failures == 0
    # measured 2026-12-14 with the defaults (reference 0, 300 steps): angle 0.043 % (sign) and
    # 0.18 % (stick-slip: w_F = 0.3, three iterations), force 0.003 / 0.0016 %; the mpc there:
    # 0.56 % and 22 %
    assert m.angle_err_pct < BOUND[friction]
    assert m.force_err_mean_pct < 0.03


BOUND = {"sign": 0.1, "stick-slip": 0.5}


def test_later_iterations_reuse_the_sensitivities_with_a_fresh_residual(monkeypatch):
    # iterations 3, sensitivity_updates 2: two finite-difference passes (2H + 1 rollouts each) and one
    # rollout of the plan for the third residual, per control step
    c = make_controller(ControllerSpec("mpc-qp", {"iterations": 3, "sensitivity_updates": 2}), P)
    ref = reference_from_seed(0)
    x0 = equilibrium(P, theta_g=float(ref(0.0))).x
    c.reset(ref, x0)
    calls = {"fd": 0, "rollout": 0}
    fd, rollout = c._fd, c.sim.rollout
    monkeypatch.setattr(c, "_fd", lambda *a: (calls.__setitem__("fd", calls["fd"] + 1), fd(*a))[1])
    monkeypatch.setattr(
        c.sim, "rollout", lambda *a: (calls.__setitem__("rollout", calls["rollout"] + 1), rollout(*a))[1]
    )
    c.act(x0, 0)
    assert calls == {"fd": 2, "rollout": 1}
    assert make_controller(ControllerSpec("mpc-qp"), P, friction="stick-slip").iterations == 3
    assert make_controller(ControllerSpec("mpc-qp"), P).iterations == 2


def test_label_is_pure_and_act_is_label_with_its_own_warm_start():
    # repeating act at one state drifts (its plan moves on); label with the same warm start does not
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    p = GraspParams()
    ref = reference_from_seed(0)
    x = equilibrium(p, theta_g=float(ref(0.0))).x
    mpc = QPMPC(p)
    first, warm = mpc.label(x, 0, ref)
    for _ in range(3):
        again, warm_again = mpc.label(x, 0, ref)
        np.testing.assert_array_equal(again, first)
        for a, b in zip((warm.plan, warm.last, warm.lam), (warm_again.plan, warm_again.last, warm_again.lam)):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(warm.last, first)
    # act from reset is label from the cold start, then label from the warm start it returned
    mpc.reset(ref, x)
    np.testing.assert_array_equal(mpc.act(x, 0), first)
    x1 = x + 1e-4
    np.testing.assert_array_equal(mpc.act(x1, 1), mpc.label(x1, 1, ref, warm)[0])
