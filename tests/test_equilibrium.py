import numpy as np
import pytest

from grasp_twin.model import GraspModel, GraspParams
from grasp_twin.model.symbolic.equilibrium import equilibrium


def test_holding_state_matches_design_page(eq):
    # model reference §4: F_s1 = F_s2 = 78.56 N, θ_m ≈ 26.219 rad, I ≈ 0.3734 A, V ≈ 3.024 V at θ_g = 0
    assert eq.tensions == pytest.approx([78.5625, 78.5625], rel=1e-6)
    assert eq.theta_m1 == pytest.approx(26.219, abs=5e-4) and eq.theta_m2 == pytest.approx(26.219, abs=5e-4)
    assert eq.I_1 == pytest.approx(0.3734, abs=1e-4) and eq.I_2 == pytest.approx(0.3734, abs=1e-4)
    assert eq.u == pytest.approx([3.024, 3.024], abs=1e-3)
    assert eq.force == pytest.approx(12.57, rel=1e-12)


@pytest.mark.parametrize("theta_g, force", [(0.2, 12.57), (-0.3, 5.0), (0.05, 20.0)])
def test_equilibrium_is_a_rest_point_of_the_model(theta_g, force):
    e = equilibrium(theta_g=theta_g, force=force)
    m = GraspModel()
    xdot = np.asarray(m.ode(e.x, e.u)).ravel()
    # each rate vanishes to round-off of its own terms (the tension torque alone gives ~1e7 rad/s² on the jaw)
    p_ = GraspParams()
    scale = np.array(
        [
            1,
            p_.r_s * e.tensions[0] / (p_.gear_ratio * p_.eta * p_.J_m),
            1,
            p_.r_s * e.tensions[1] / (p_.gear_ratio * p_.eta * p_.J_m),
            1,
            p_.r_p * e.tensions[0] / p_.J_G,
            e.u[0] / p_.L,
            e.u[1] / p_.L,
        ]
    )
    assert np.all(np.abs(xdot) <= 1e-14 * scale)
    assert e.force == pytest.approx(force, rel=1e-12) and e.theta_g == theta_g
    # the antagonistic split: the motors differ by 2·τ·r_p·θ_g/r_s, tensions are equal
    p = GraspParams()
    assert e.theta_m1 - e.theta_m2 == pytest.approx(2 * p.gear_ratio * p.r_p * theta_g / p.r_s, rel=1e-9)
    assert e.tensions[0] == pytest.approx(e.tensions[1], rel=1e-12)


def test_unreachable_force_is_refused():
    with pytest.raises(ValueError, match="V_max"):
        equilibrium(force=2000.0)
