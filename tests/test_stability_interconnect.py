"""The loop of ``grasp analyze`` is joined by ``control.interconnect``: held equal, part for part, to the
block assembly written out by hand (what the analysis computed before), on every kind of part."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_twin.learning.policy import SHIPPED, PolicyController, PolicySettings
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.presets import preset
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.oracle import stability
from grasp_twin.oracle.lqr import LQRIntegral
from grasp_twin.oracle.pid import DecoupledPID

P = GraspParams()
REALISTIC = preset("realistic")


def _by_hand(Phi, Gam, sens, est, ctl):
    """The loop's (A, B, C) in blocks, state [plant, sensors, estimator, controller]: x⁺ = Φx + Γw,
    y = D_s x + C_s s, x̂ = D_e,y y + C_e e, r = D_c x̂ + D_c,y y + C_c z."""
    nx, ns, ne, nz = Phi.shape[0], sens.A.shape[0], est.A.shape[0], ctl.A.shape[0]
    ny = sens.C.shape[0]
    N = nx + ns + ne + nz
    sx, ss_, se, sz = slice(0, nx), slice(nx, nx + ns), slice(nx + ns, nx + ns + ne), slice(nx + ns + ne, N)
    Y = np.zeros((ny, N))
    Y[:, sx], Y[:, ss_] = sens.D, sens.C
    Xh = est.D[:, :ny] @ Y
    Xh[:, se] += est.C
    R = ctl.D @ Xh
    if ctl.Dy is not None:
        R += ctl.Dy @ Y
    R[:, sz] += ctl.C
    A, B = np.zeros((N, N)), np.zeros((N, Gam.shape[1]))
    A[sx, sx], B[sx] = Phi, Gam
    A[ss_, sx], A[ss_, ss_] = sens.B, sens.A
    A[se] = est.B[:, :ny] @ Y + est.B[:, ny:] @ R
    A[se, se] += est.A
    A[sz] = ctl.B @ Xh
    if ctl.By is not None:
        A[sz] += ctl.By @ Y
    A[sz, sz] += ctl.A
    return A, B, R


CASES = {
    "lqr": (lambda: LQRIntegral(P), {}),
    "pid-ekf-proximal": (
        lambda: DecoupledPID(P),
        {"sensors": SensorSpec("realistic", channels="proximal"), "estimator": EstimatorSpec("ekf")},
    ),
    "lqr-ekf-adaptive": (
        lambda: LQRIntegral(P),
        {"sensors": SensorSpec("realistic", channels="proximal"), "estimator": EstimatorSpec("ekf-adaptive")},
    ),
    "policy": (lambda: PolicyController(P, PolicySettings(str(SHIPPED))), {}),
    # reads the measurement besides the estimate: the controller's By and Dy
    "windowed-policy-realistic": (
        lambda: PolicyController(REALISTIC.params, PolicySettings(str(SHIPPED.parent / "grasp-sensorless"))),
        {
            "plant": REALISTIC,
            "design": REALISTIC.params,
            "sensors": SensorSpec("realistic", channels="proximal"),
            "estimator": EstimatorSpec("ekf"),
        },
    ),
}


@pytest.mark.parametrize("case", CASES)
def test_interconnect_joins_the_loop_as_the_hand_assembly(case, monkeypatch):
    make, kwargs = CASES[case]
    seen = []
    joined = stability._assemble

    def both(*parts):
        seen.append(parts)
        return joined(*parts)

    monkeypatch.setattr(stability, "_assemble", both)
    res = stability.analyze_point(make(), 0.1, **kwargs)
    (parts,) = seen
    got, want = joined(*parts), _by_hand(*parts)
    for g, w, name in zip(got, want, "ABC"):
        assert g.shape == w.shape, name
        # the same sums of the same products; interconnect's own matrix algebra rounds differently
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(w).max()), err_msg=name)
    assert res.closed_loop.nstates == want[0].shape[0]
    A, B, C = want
    rho = max(abs(np.linalg.eigvals(A + B @ C)))
    assert res.spectral_radius <= rho + 1e-9  # frozen stick-band states apart, the same eigenvalues
