"""LQR with integral action, designed on the linearised control step (python-control).

Plant for the design: the exact linear part of the reference plant's 1 ms step (Coulomb
excluded, :func:`oracle.linear.control_step_matrices`) around the reference feedforward
(:class:`model.symbolic.feedforward.Feedforward`), augmented with the integrals of the force and
angle errors:

    ξ_{k+1} = [A_d 0; T·C I]·ξ_k + [B_d; 0]·δu_k,   ξ = [x − x_ff; ∫(F_g − F_ref); ∫(θ_g − θ_ref)]

with C the rows of F_g and θ_g. Weights by Bryson's rule from the tolerances below;
``control.dlqr`` gives K and u = u_ff − K·ξ, saturated at ±V_max, with conditional
integration as anti-windup.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import setting, validate
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.model.symbolic.linearize import linearize

from .harness import NotReset, check_state
from .linear import control_step_matrices


@dataclass(frozen=True)
class LQRSettings:
    force_tol: float = setting(0.01, "N", min=0.0)
    """Bryson scale of the grasp-force error [N]."""
    angle_tol: float = setting(1e-3, "rad", min=0.0)
    """Bryson scale of the jaw-angle error [rad]."""
    integral_time: float = setting(0.005, "s", min=0.0)
    """Time over which a tolerated error may persist before its integral weighs as much [s]."""
    voltage_tol: float = setting(5.0, "V", min=0.0)
    """Bryson scale of the voltage deviation from the feedforward [V]."""

    def __post_init__(self) -> None:
        validate(self)  # Bryson's rule divides by each scale: all must be > 0


class LQRIntegral:
    name = "lqr"

    def __init__(self, params: GraspParams, settings: LQRSettings | None = None) -> None:
        self.params = params
        self.settings = s = settings or LQRSettings()
        Ad, Bd = control_step_matrices(params)
        C = np.asarray(linearize(params).C)  # rows: F_g, θ_g
        nx, nu = Bd.shape
        A = np.block([[Ad, np.zeros((nx, 2))], [T_CONTROL * C, np.eye(2)]])
        B = np.vstack([Bd, np.zeros((2, nu))])
        Cz = np.block([[C, np.zeros((2, 2))], [np.zeros((2, nx)), np.eye(2)]])
        tol = np.array([s.force_tol, s.angle_tol, s.force_tol * s.integral_time, s.angle_tol * s.integral_time])
        Q = Cz.T @ np.diag(1.0 / tol**2) @ Cz
        R = np.eye(nu) / s.voltage_tol**2
        K, _, poles = control.dlqr(A, B, Q, R)
        self.K = np.asarray(K)
        self.closed_loop_poles = np.asarray(poles)
        self.C = C
        self.ff = Feedforward(params)
        self.reference: Reference | None = None
        self._z = np.zeros(2)

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        check_state(self.name, x0)
        self.reference = reference
        self._z = np.zeros(2)

    def act(self, x: np.ndarray, k: int, force_target: float | None = None, advance: bool = True) -> np.ndarray:
        """The voltages [V] at step k from the estimate x. ``force_target`` [N]: the force setpoint F* of
        this step instead of F_ref (the feedforward moved to hold it, x_ff + ∂x_ff/∂F·(F* − F_ref), and
        the force integral on F_g − F*; None: F_ref, the law above exactly). ``advance`` False: the voltage
        the law commands now, the integrals left as they are."""
        if self.reference is None:
            raise NotReset(self.name)
        t = k * T_CONTROL
        ref = float(self.reference(t))
        x_ff, u_ff = self.ff.at(ref, float(self.reference.rate(t)))
        f_set = self.params.F_ref
        if force_target is not None:
            f_set = float(force_target)
            sx, su = self.ff.force_slope()
            x_ff, u_ff = x_ff + sx * (f_set - self.params.F_ref), u_ff + su * (f_set - self.params.F_ref)
        xi = np.concatenate([x - x_ff, self._z])
        u = u_ff - self.K @ xi
        y = self.C @ x
        err = np.array([y[0] - f_set, y[1] - ref])
        vmax = self.params.V_max
        if advance and np.all(np.abs(u) < vmax):  # conditional integration: hold the integrals while saturated
            self._z += T_CONTROL * err
        return np.clip(u, -vmax, vmax)
