"""Gradient MPC: Gauss-Newton on the exact plant with sensitivities from the symbolic model.

The same horizon, bounds and objective family as the CMA-ES oracle, in a smooth form: the
squares of the same weighted errors, sampled at the end of each control step,

    J(V) = Σ_{h=1}^{H} (w_θ·(θ_g,h − θ_ref,h))² + (w_F·(F_g,h − F_ref))² + ρ·Σ_h ‖V_h − V_{h−1}‖²,

with |V_i| ≤ V_max. Each control step runs a few Gauss-Newton iterations:

1. the nominal trajectory of the current plan from the exact reference plant (the
   generated C rollout, sign friction: no model error in the prediction of the errors);
2. the sensitivities ∂y_h/∂V_j from the model linearised at the current state with the
   Coulomb terms smoothed (friction law ``"tanh"``), discretised exactly over 1 ms
   (matrix exponential): the model is linear apart from friction, so this is the exact
   derivative of a smoothed plant, and the smoothing is what lets a gradient see that a
   jaw at rest resists being moved (sign() has derivative 0, so with it the linear model
   believes the jaw moves freely);
3. the condensed least-squares step (2H unknowns, closed form), clipped to the bounds.

Warm start: the previous plan shifted by one step.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.sim.simulate import make_simulator
from grasp_twin.model.symbolic.dynamics import T_CONTROL, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium

from .friction import SimulableFriction
from .harness import MAX_HORIZON, NotReset, check_state
from .linear import SmoothedStep, condensed_sensitivity


@dataclass(frozen=True)
class MPCSettings:
    horizon: int = setting(5, "control steps", min=1, min_inclusive=True, max=MAX_HORIZON)
    """H, control steps planned ahead [control steps]."""
    w_theta: float = setting(1.0, "1/rad", min=0.0, min_inclusive=True)
    """Angle weight [1/rad] (squared in the objective)."""
    w_F: float = setting(0.01, "1/N", min=0.0, min_inclusive=True)
    """Force weight [1/N] (squared in the objective)."""
    rate_weight: float = setting(1e-8, "1/V²", min=0.0, min_inclusive=True)
    """ρ, weight of voltage changes between steps [1/V²]: regularises the least squares."""
    iterations: int = setting(2, "iterations", min=1, min_inclusive=True)
    """Gauss-Newton iterations per control step [iterations]."""
    smoothing: float = setting(1e-3, "rad/s", min=0.0)
    """ε of the tanh friction in the sensitivity model [rad/s]. Small ε makes a jaw at rest
    look stiff to the linear model, so the step pushes through stiction; on references
    0 and 1 (1.5 s) ε = 0.1 gave 5.7–9.3 % angle error, 0.02 about 1 %, 0.001 0.2–0.3 %."""
    friction: SimulableFriction = "sign"
    """Friction law of the plant model that predicts the nominal trajectory: "sign",
    "stick-slip" or "viscous"."""

    def __post_init__(self) -> None:
        validate(self)
        if self.w_theta == 0 and self.w_F == 0:
            raise SettingError("MPCSettings: w_theta [1/rad] and w_F [1/N] are both 0: the objective has no target")


class GradientMPC:
    name = "mpc"

    def __init__(self, params: GraspParams, settings: MPCSettings | None = None) -> None:
        self.params = params
        self.settings = s = settings or MPCSettings()
        self.sim = make_simulator("c", params, ModelOptions(friction=s.friction))  # type: ignore[arg-type]
        self._discrete = SmoothedStep(params, s.smoothing)
        self.nx, self.nu = self._discrete.nx, self._discrete.nu
        model = self.sim.model
        y = ca.vertcat(model.named_outputs["F_g"], model.named["theta_g"])  # F_g, θ_g: linear in x
        self._C = np.array(ca.evalf(ca.jacobian(y, model.x)))
        self._W = np.array([s.w_F, s.w_theta])
        H, nu = s.horizon, self.nu
        # first differences of the plan, V_h − V_{h−1} (V_{−1} is the last applied voltage)
        D = np.eye(H * nu) - np.eye(H * nu, k=-nu)
        self._reg = s.rate_weight * D.T @ D
        self._D = D
        self.reference: Reference | None = None
        self.plan = np.zeros((H, nu))
        self._last = np.zeros(nu)

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        x0 = check_state(self.name, x0)
        self.reference = reference
        u0 = equilibrium(self.params, theta_g=float(x0[STATE_NAMES.index("theta_g")])).u
        self.plan = np.tile(u0, (self.settings.horizon, 1))
        self._last = u0.copy()

    def act(self, x: np.ndarray, k: int) -> np.ndarray:
        if self.reference is None:
            raise NotReset(self.name)
        s, H, nu, vmax = self.settings, self.settings.horizon, self.nu, self.params.V_max
        t = (k + np.arange(1, H + 1)) * T_CONTROL
        target = np.stack([np.full(H, self.params.F_ref), self.reference(t)], axis=1)  # (H, 2): F_g, θ_g
        S = condensed_sensitivity(self._C, *self._discrete(x, self.plan[0]), H, self._W)
        lhs = S.T @ S + self._reg
        U = self.plan.copy()
        for _ in range(s.iterations):
            X = self.sim.rollout(x, U)
            y = X[1:] @ self._C.T
            r = ((y - target) * self._W).ravel()
            dU_prev = self._D @ U.ravel() - np.concatenate([self._last, np.zeros((H - 1) * nu)])
            step = np.linalg.solve(lhs, -(S.T @ r + s.rate_weight * self._D.T @ dU_prev))
            U = np.clip(U + step.reshape(H, nu), -vmax, vmax)
        self.plan = np.vstack([U[1:], U[-1:]])
        self._last = U[0].copy()
        return U[0]
