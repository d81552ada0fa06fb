import numpy as np
import pytest

from grasp_twin.model import GraspModel, ModelOptions, modes
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.linearize import linearize


def test_jacobians_match_finite_differences_of_the_symbolic_model():
    m = GraspModel(options=ModelOptions(friction="viscous"))
    e = equilibrium(theta_g=0.1)
    x = e.x + np.array([0.01, 3.0, -0.02, -2.0, 0.0, 0.5, 0.01, -0.02])  # away from rest
    u = e.u + [0.5, -0.3]
    sys = linearize(x=x, u=u)
    f = lambda x, u: np.asarray(m.ode(x, u)).ravel()  # noqa: E731
    for j in range(8):
        h = 1e-6 * max(1.0, abs(x[j]))
        dx = np.zeros(8)
        dx[j] = h
        fd = (f(x + dx, u) - f(x - dx, u)) / (2 * h)
        assert sys.A[:, j] == pytest.approx(fd, rel=1e-6, abs=1e-6 * np.abs(sys.A).max())
    for j in range(2):
        du = np.zeros(2)
        du[j] = 1e-6
        assert sys.B[:, j] == pytest.approx((f(x, u + du) - f(x, u - du)) / 2e-6, rel=1e-6, abs=1e-6)
    # outputs: F_g from the model's output function, θ_g
    y = lambda x: np.asarray(m.outputs(x)).ravel()[2]  # noqa: E731
    for j in range(8):
        dx = np.zeros(8)
        dx[j] = 1e-5
        assert sys.C[0, j] == pytest.approx((y(x + dx) - y(x - dx)) / 2e-5, rel=1e-7, abs=1e-9)
    assert sys.C[1] == pytest.approx(np.eye(8)[4]) and np.all(sys.D == 0)


def test_eigenvalues_match_design_page():
    # model reference §4: electrical ≈ −9.44e3 (×2); jaw ≈ −239 ± 2084j (2.10e3 rad/s, ζ ≈ 0.11);
    # motors ≈ −200 (×2); slow drive-train ≈ −2.7; one zero (family of equilibria)
    ms = modes(linearize())
    lam = np.array([m.eigenvalue for m in ms])
    assert np.sort(lam.real[:2]) == pytest.approx([-9.44e3, -9.44e3], rel=1e-3)
    jaw = [m for m in ms if abs(m.eigenvalue.imag) > 1]
    assert len(jaw) == 2
    assert jaw[0].eigenvalue.real == pytest.approx(-239, rel=5e-3)
    assert abs(jaw[0].eigenvalue.imag) == pytest.approx(2084, rel=1e-3)
    assert jaw[0].frequency == pytest.approx(2.10e3, rel=5e-3) and jaw[0].damping == pytest.approx(0.11, abs=0.01)
    assert lam.real[4:6] == pytest.approx([-200, -200], rel=0.02)
    assert lam[6].real == pytest.approx(-2.7, rel=0.03)
    assert lam[7] == 0 and np.isnan(ms[7].damping)


def test_statespace_is_named_and_shows_the_mode_split():
    sys = linearize()
    assert list(sys.state_labels) == [
        "theta_m1",
        "omega_m1",
        "theta_m2",
        "omega_m2",
        "theta_g",
        "omega_g",
        "I_1",
        "I_2",
    ]
    assert list(sys.input_labels) == ["V_1", "V_2"] and list(sys.output_labels) == ["F_g", "theta_g"]
    # common mode → F_g: equal weights on both motor angles; differential mode → jaw torque
    assert sys.C[0, 0] == pytest.approx(sys.C[0, 2], rel=1e-14)
    assert sys.A[5, 0] == pytest.approx(-sys.A[5, 2], rel=1e-14)
