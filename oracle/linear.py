"""Linear models of the control step, derived from the symbolic model, for controller design.

* :func:`control_step_matrices` — the exact linear part of the reference plant's 1 ms step
  (500 Euler substeps, Coulomb excluded): x_{k+1} = A_d·x_k + B_d·u_k + c, from the
  Jacobians of the model's substep, A_d = M⁵⁰⁰, B_d = Σ_j Mʲ·N.
* :class:`SmoothedStep` — the model with its Coulomb terms smoothed (τ_c·tanh(ω/ε)), linearised
  at (x, u) and discretised exactly over one control step (zero-order hold, a matrix
  exponential), and :func:`condensed_sensitivity`, the weighted output sensitivities of a
  horizon of such steps: what the gradient MPCs plan with.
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
import scipy.linalg

from grasp_twin.model.params import GraspParams
from grasp_twin.model.symbolic.dynamics import SUBSTEPS, T_CONTROL, GraspModel, ModelOptions
from grasp_twin.model.symbolic.linearize import linearize


def control_step_matrices(params: GraspParams) -> tuple[np.ndarray, np.ndarray]:
    """(A_d, B_d) of one control step of the viscous-friction model (exact for the Euler plant)."""
    m = GraspModel(params, ModelOptions(friction="viscous"))
    v = ca.SX.sym("v", m.nu)
    step = m.substep_saturated(m.x, v)
    M = np.array(ca.evalf(ca.jacobian(step, m.x)))
    N = np.array(ca.evalf(ca.jacobian(step, v)))
    aug = np.block([[M, N], [np.zeros((m.nu, m.nx)), np.eye(m.nu)]])
    P = np.linalg.matrix_power(aug, SUBSTEPS)
    return P[: m.nx, : m.nx], P[: m.nx, m.nx :]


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
    A, B = _named(sys.A, sys.state_labels, sys.state_labels), _named(sys.B, sys.state_labels, sys.input_labels)
    i_per_w = -A["I_1", "omega_m1"] / A["I_1", "I_1"]  # quasi-static current per unit velocity (back-EMF)
    i_per_v = -B["I_1", "V_1"] / A["I_1", "I_1"]  # … and per volt
    b = A["omega_m1", "omega_m1"] + A["omega_m1", "I_1"] * i_per_w
    g = A["omega_m1", "I_1"] * i_per_v
    # jaw row at rest: 0 = a_1·θ_m1 + a_2·θ_m2 + a_g·θ_g  →  θ_g = jaw_gain·θ_d for θ_m1 = −θ_m2 = θ_d
    jaw_gain = -(A["omega_g", "theta_m1"] - A["omega_g", "theta_m2"]) / A["omega_g", "theta_g"]
    common = MotorMode(a=A["omega_m1", "theta_m1"], b=b, g=g)
    differential = MotorMode(a=A["omega_m1", "theta_m1"] + A["omega_m1", "theta_g"] * jaw_gain, b=b, g=g)
    return common, differential, jaw_gain


class _named:
    """A matrix addressed by (row name, column name), as python-control labels its signals."""

    def __init__(self, M: np.ndarray, rows: list[str], cols: list[str]) -> None:
        self.M, self.rows, self.cols = np.asarray(M), list(rows), list(cols)

    def __getitem__(self, key: tuple[str, str]) -> float:
        return float(self.M[self.rows.index(key[0]), self.cols.index(key[1])])


class SmoothedStep:
    """(Φ, Γ) of the tanh-smoothed model linearised at (x, u), held over one control step.

    sign() has no derivative: a sign-law linear model believes a jaw at rest moves freely,
    the smoothed one sees stiction as a stiff damper (ε [rad/s] sets how stiff).
    """

    def __init__(self, params: GraspParams, smoothing: float) -> None:
        smooth = GraspModel(params, ModelOptions(friction="tanh", smoothing=smoothing))
        self._jac = ca.Function(
            "AB", [smooth.x, smooth.u], [ca.jacobian(smooth.xdot, smooth.x), ca.jacobian(smooth.xdot, smooth.u)]
        )
        self.nx, self.nu = smooth.nx, smooth.nu

    def __call__(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A, B = (np.asarray(m) for m in self._jac(x, u))
        n, m = self.nx, self.nu
        aug = np.zeros((n + m, n + m))
        aug[:n, :n], aug[:n, n:] = A, B
        E = scipy.linalg.expm(aug * T_CONTROL)
        return E[:n, :n], E[:n, n:]


def condensed_sensitivity(
    C: np.ndarray, Phi: np.ndarray, Gam: np.ndarray, horizon: int, weights: np.ndarray
) -> np.ndarray:
    """S[h, j] = W·C·Φ^(h−j)·Γ for j ≤ h: the weighted outputs at the ends of the H steps against
    the H voltage pairs, rows (h, output), columns (j, input), shape (ny·H, nu·H)."""
    ny, nu = C.shape[0], Gam.shape[1]
    CPhi = [C]
    for _ in range(horizon - 1):
        CPhi.append(CPhi[-1] @ Phi)
    S = np.zeros((horizon, ny, horizon, nu))
    for h in range(horizon):
        for j in range(h + 1):
            S[h, :, j, :] = CPhi[h - j] @ Gam
    return (S * weights[None, :, None, None]).reshape(ny * horizon, nu * horizon)
