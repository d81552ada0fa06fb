"""The kernels' runtime coefficients: derived from the symbolic model, structural, and
equal to the model they stand for at any plant."""

import numpy as np
import pytest

from grasp_twin.model import GraspModel, GraspParams, ModelOptions
from grasp_twin.model.symbolic.coefficients import PARAM_NAMES, kernel_coefficients, kernel_forms, params_vector
from grasp_twin.model.symbolic.dynamics import DT_SUBSTEP

_AT_MOST_ONE = {"eta", "fill", "alpha"}  # GraspParams' fields bounded by 1


def random_plants(n, seed=0, spread=0.2):
    """n plants with every parameter drawn within ±spread of its default (the ones bounded
    by 1 from below it), a domain-randomisation draw."""
    rng = np.random.default_rng(seed)
    base = GraspParams()
    out = []
    for _ in range(n):
        change = {}
        for name in PARAM_NAMES:
            hi = 1.0 if name in _AT_MOST_ONE else 1.0 + spread
            change[name] = getattr(base, name) * rng.uniform(1.0 - spread, hi)
        out.append(base.replace(**change))
    return out


def _states(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(0, 1, (n, 8)) * np.array([26, 20, 26, 20, 0.3, 3, 0.5, 0.5])
    X[:, [0, 2]] += 26.2
    return X, np.clip(rng.normal(3, 10, (n, 2)), -20, 20)


def _ev(f, *cols):
    return np.array([np.asarray(f(*args)).ravel() for args in zip(*cols)])


@pytest.mark.parametrize("friction", ["sign", "stick-slip", "viscous"])
def test_parametric_forms_equal_the_folded_model_at_random_plants(friction):
    # One source of truth: the kernels' forms with c = coefficients(p) against the model
    # built with p's numbers folded in (itself held against x + Δt·f in test_model).
    opts = ModelOptions(friction=friction)
    forms = kernel_forms(opts)
    X, V = _states(100, seed=2)
    for p in random_plants(3, seed=1) + [GraspParams(b_m=0.0, tau_c_m=0.0, b_g=0.0)]:
        m, c = GraspModel(p, opts), kernel_coefficients(p, opts)
        C = np.tile(c, (len(X), 1))
        direct = _ev(m.substep_saturated, X, V)
        scale = np.abs(X).max(axis=0) + DT_SUBSTEP * np.abs(_ev(m.ode, X, V)).max(axis=0)
        for form in (forms.substep, forms.substep_serial):
            assert np.all(np.abs(_ev(form, X, V, C) - direct).max(axis=0) <= 1e-13 * scale)
        Y = _ev(m.outputs, X)  # F_g sums tensions of either sign: compare to the tensions' scale
        assert np.abs(_ev(forms.outputs, X, C) - Y).max() <= 1e-13 * np.abs(Y).max()
        assert np.array_equal(_ev(forms.saturate, 30 * V, C), np.clip(30 * V, -p.V_max, p.V_max))
        assert c[forms.f_ref] == p.F_ref


def test_coefficient_pattern_is_structural_and_has_no_dead_entries():
    forms = kernel_forms(ModelOptions())
    m = GraspModel()
    # the kernel does the same work as the substep with the numbers folded in: every
    # parameter-dependent entry is one coefficient, no structural term is lost or added
    assert forms.substep.n_instructions() == m.substep_saturated.n_instructions()
    assert forms.substep_serial.n_instructions() == m.substep_saturated_serial.n_instructions()
    for p in random_plants(3, seed=5):
        c = kernel_coefficients(p)
        assert c.shape == (forms.nc,) and np.all(c != 0.0) and np.all(np.isfinite(c))
    # a parameter that happens to be zero gives a zero coefficient, not another pattern
    zero = GraspParams(b_m=0.0, tau_c_m=0.0)
    c0, c1 = kernel_coefficients(zero), kernel_coefficients(GraspParams())
    assert c0.shape == c1.shape
    changed = {forms.names[k] for k in np.flatnonzero(c0 != c1)}
    # b_m's and τ_c,m's entries (each shared by both motors)
    damping = "omega_m1+: d/d omega_m1; omega_m2+: d/d omega_m2"
    coulomb = "omega_m1+: d/d phi omega_m1; omega_m2+: d/d phi omega_m2"
    assert changed == {damping, coulomb}
    assert c0[forms.names.index(coulomb)] == 0.0 and c0[forms.names.index(damping)] == pytest.approx(1.0)
    # and the vector is the parameters' function, in PARAM_NAMES order
    assert PARAM_NAMES == tuple(GraspParams().to_dict())
    assert np.array_equal(forms.of_many([zero, GraspParams()]), np.stack([c0, c1]))
    assert np.array_equal(GraspModel(zero).kernel_coefficients(), c0)
    assert params_vector(zero)[PARAM_NAMES.index("b_m")] == 0.0


def test_the_stick_slip_law_carries_its_own_coefficients():
    sign, stick = kernel_forms(ModelOptions()), kernel_forms(ModelOptions(friction="stick-slip"))
    clips = {"stick clip lower omega_g", "stick clip upper omega_g"}
    assert clips <= set(stick.names) and not clips & set(sign.names)
    assert any(n.startswith("stick torque omega_g") for n in stick.names)
    c = kernel_coefficients(GraspParams(), ModelOptions(friction="stick-slip"))
    assert c[stick.names.index("stick clip upper omega_g")] == GraspParams().tau_c_g
    assert c[stick.names.index("stick clip lower omega_g")] == -GraspParams().tau_c_g
