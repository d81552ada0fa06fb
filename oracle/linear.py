"""Linear models of the control step, derived from the symbolic model, for controller design.

* :func:`control_step_matrices` — the exact linear part of the reference plant's 1 ms step
  (500 Euler substeps, Coulomb excluded): x_{k+1} = A_d·x_k + B_d·u_k + c, from the
  Jacobians of the model's substep, A_d = M⁵⁰⁰, B_d = Σ_j Mʲ·N.
* :func:`motor_modes` — the reduced second-order model of each motor mode with the current
  at its quasi-static value I = (V − k_v·ω)/R (the electrical pole, ≈ 9.4e3 1/s, is far
  above any loop here):  θ̈ = a·θ + b·θ̇ + g·V  for the common mode (θ_m1 + θ_m2)/2, which
  sets F_g and sees the tendon springs, and the differential mode (θ_m1 − θ_m2)/2, which
  turns the jaw and, with the jaw following quasi-statically, sees no spring.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from grasp_twin.model.dynamics import SUBSTEPS, GraspModel, ModelOptions
from grasp_twin.model.linearize import linearize
from grasp_twin.model.params import GraspParams


def control_step_matrices(params: GraspParams) -> tuple[np.ndarray, np.ndarray]:
    """(A_d, B_d) of one control step of the viscous-friction model (exact for the Euler plant)."""
    m = GraspModel(params, ModelOptions(friction="viscous"))
    v = ca.SX.sym("v", m.nu)
    step = m.substep_saturated(m.x, v)
    M = np.array(ca.evalf(ca.jacobian(step, m.x)))
    N = np.array(ca.evalf(ca.jacobian(step, v)))
    aug = np.block([[M, N], [np.zeros((m.nu, m.nx)), np.eye(m.nu)]])
    P = np.linalg.matrix_power(aug, SUBSTEPS)
    return P[: m.nx, : m.nx], P[: m.nx, m.nx:]


@dataclass(frozen=True)
class MotorMode:
    a: float
    """Position coefficient of θ̈ [1/s²] (the tendon spring; ≈ 0 for the differential mode)."""
    b: float
    """Velocity coefficient of θ̈ [1/s] (viscous friction and back-EMF)."""
    g: float
    """Voltage gain of θ̈ [rad/(s²·V)]."""

    def pid_gains(self, bandwidth: float, damping: float) -> tuple[float, float, float]:
        """(K_p [V/rad], K_i [V/(rad·s)], K_d [V·s/rad]) placing the closed loop of PID on this
        mode at (s + ω)(s² + 2ζω·s + ω²), ω = ``bandwidth`` [rad/s], ζ = ``damping``.

        With the plant g/(s² − b·s − a) the characteristic polynomial is
        s³ + (g·K_d − b)·s² + (g·K_p − a)·s + g·K_i; matching coefficients gives the gains.
        """
        w, z = bandwidth, damping
        kd = (w + 2 * z * w + self.b) / self.g
        kp = (w**2 + 2 * z * w * w + self.a) / self.g
        ki = w**3 / self.g
        return kp, ki, kd


def motor_modes(params: GraspParams) -> tuple[MotorMode, MotorMode, float]:
    """(common mode, differential mode, jaw gain θ_g/θ_d) from the linearisation at rest."""
    sys = linearize(params)
    A, B = sys.A, sys.B
    i_per_w = -A[6, 1] / A[6, 6]  # quasi-static current per unit velocity (back-EMF)
    i_per_v = -B[6, 0] / A[6, 6]  # … and per volt
    b = A[1, 1] + A[1, 6] * i_per_w
    g = A[1, 6] * i_per_v
    # jaw row at rest: 0 = A50·θ_m1 + A52·θ_m2 + A54·θ_g  →  θ_g = jaw_gain·θ_d for θ_m1 = −θ_m2 = θ_d
    jaw_gain = -(A[5, 0] - A[5, 2]) / A[5, 4]
    common = MotorMode(a=A[1, 0], b=b, g=g)
    differential = MotorMode(a=A[1, 0] + A[1, 4] * jaw_gain, b=b, g=g)
    return common, differential, jaw_gain
