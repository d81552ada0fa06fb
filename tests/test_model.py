"""The symbolic model against the model reference's equations, and its derived forms against it."""

import casadi as ca
import numpy as np
import pytest

from grasp_twin.model import GraspModel, GraspParams, ModelOptions
from grasp_twin.model.symbolic.dynamics import DT_SUBSTEP


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    scale = np.array([26, 20, 26, 20, 0.3, 3, 0.5, 0.5])
    X = rng.normal(0, 1, (n, 8)) * scale
    X[:, [0, 2]] += 26.2
    return X, rng.normal(3, 10, (n, 2))


def test_coupled_form_solves_the_design_page_equations(model):
    # model reference §2, row by row, written out independently of the model's A·z = b
    p = GraspParams()
    X, U = _random_states(20)
    for x, u in zip(X, U):
        th1, w1, th2, w2, thg, wg, i1, i2 = x
        z = np.asarray(model.algebraic(x, u)).ravel()
        dwg, dw1, dw2, F1, F2, Fg = z
        assert F1 == pytest.approx(p.k_w * (p.r_s * th1 / p.gear_ratio - p.r_p * thg), rel=1e-12)
        assert F2 == pytest.approx(p.k_w * (p.r_s * th2 / p.gear_ratio + p.r_p * thg), rel=1e-12)
        assert Fg == pytest.approx(p.r_p / (2 * p.r_tip) * (F1 + F2), rel=1e-12)
        jaw = p.r_p * (F1 - F2) - p.b_g * wg - p.tau_c_g * np.sign(wg)
        assert p.J_G * dwg == pytest.approx(jaw, rel=1e-9, abs=1e-12)
        for dw, w, i, F in ((dw1, w1, i1, F1), (dw2, w2, i2, F2)):
            motor = p.k_t * i - p.b_m * w - p.tau_c_m * np.sign(w) - p.r_s / (p.gear_ratio * p.eta) * F
            assert p.J_m * dw == pytest.approx(motor, rel=1e-9, abs=1e-12)
        xdot = np.asarray(model.ode(x, u)).ravel()
        v = np.clip(u, -p.V_max, p.V_max)
        assert xdot[6] == pytest.approx((v[0] - p.k_v * w1 - p.R * i1) / p.L, rel=1e-12)
        assert xdot[7] == pytest.approx((v[1] - p.k_v * w2 - p.R * i2) / p.L, rel=1e-12)
        assert xdot[[0, 2, 4]] == pytest.approx([w1, w2, wg])


def test_grasp_force_depends_on_the_common_mode_only(model):
    # model reference §2: F_s1 + F_s2 = k_w·r_s·(θ_m1 + θ_m2)/τ, whatever θ_g is
    jac = np.asarray(ca.evalf(ca.jacobian(model.y[2], model.x))).ravel()
    assert jac[0] == pytest.approx(jac[2], rel=1e-14) and jac[0] > 0
    assert np.all(jac[[1, 3, 4, 5, 6, 7]] == 0)


@pytest.mark.parametrize("friction", ["sign", "stick-slip", "viscous"])
def test_folded_substep_equals_euler_on_the_ode(friction):
    # The kernels are emitted from the folded M·x + N·v + G·φ forms; hold both against x + Δt·f(x, u).
    m = GraspModel(options=ModelOptions(friction=friction))
    X, U = _random_states(200, seed=1)
    V = np.clip(U, -24.0, 24.0)
    ev = lambda f, A, B: np.array([np.asarray(f(a, b)).ravel() for a, b in zip(A, B)])  # noqa: E731
    direct = ev(m.substep_direct, X, U)
    # per-state scale: |x| plus one substep's increment (a velocity the stick law stops is
    # exactly 0 in one form and ~1e-17 in the other)
    scale = np.abs(X).max(axis=0) + DT_SUBSTEP * np.abs(ev(m.ode, X, U)).max(axis=0)
    for folded in (ev(m.substep, X, U), ev(m.substep_saturated, X, V), ev(m.substep_saturated_serial, X, V)):
        assert np.all(np.abs(folded - direct).max(axis=0) <= 1e-13 * scale)


def test_stick_slip_holds_a_stuck_jaw_where_the_sign_law_chatters(stick_model, eq):
    # model reference §3: with sign() the jaw velocity flips every substep by a quantum
    # τ_c·Δt/J_G ≈ 0.29 rad/s; the stick law stops it and keeps it at rest (to round-off).
    p = stick_model.params
    x = eq.x.copy()
    x[5] = 0.01  # slow jaw, balanced tensions: friction can hold it
    u = ca.repmat(ca.DM(eq.u), 1, 500)
    stick = np.asarray(stick_model.substep.mapaccum(500)(x, u))[5]
    sign = np.asarray(GraspModel(p).substep.mapaccum(500)(x, u))[5]
    quantum = p.tau_c_g * DT_SUBSTEP / p.J_G
    assert quantum == pytest.approx(0.29, rel=0.02)
    assert np.abs(stick).max() < 1e-12
    assert np.abs(sign[100:]).max() > 0.3 * quantum


def test_stick_slip_equals_the_sign_law_away_from_zero_velocity(stick_model):
    x = np.array([26.2, 40.0, 26.2, -30.0, 0.0, 50.0, 0.37, 0.37])
    sign_model = GraspModel(stick_model.params, ModelOptions(friction="sign"))
    assert np.asarray(stick_model.substep(x, [3, 3])).ravel() == pytest.approx(
        np.asarray(sign_model.substep(x, [3, 3])).ravel(), rel=1e-12
    )


def test_saturation_is_in_the_model(model):
    x = np.array([26.2, 0, 26.2, 0, 0, 0, 0.37, 0.37])
    assert np.asarray(model.ode(x, [100.0, -100.0])).ravel() == pytest.approx(
        np.asarray(model.ode(x, [24.0, -24.0])).ravel()
    )


def test_model_key_and_size_come_from_the_model(model):
    assert model.nx == model.x.numel() == 8 and model.nu == 2
    assert model.key() != GraspModel(options=ModelOptions(friction="stick-slip")).key()
    assert model.key() != GraspModel(GraspParams(R=8.0)).key()


def test_bad_friction_law_is_refused():
    with pytest.raises(ValueError, match="friction law"):
        ModelOptions(friction="coulomb")  # type: ignore[arg-type]
