"""Constrained gradient MPC: SQP/Gauss-Newton iterations, each a box-constrained QP solved by CasADi's conic.

The horizon problem is that of :mod:`oracle.mpc` (the squares of the weighted errors at
the end of each control step, plus a small penalty on voltage changes),

    J(V) = Σ_{h=1}^{H} (w_θ·(θ_g,h − θ_ref,h))² + (w_F·(F_g,h − F_ref))² + ρ·Σ_h ‖V_h − V_{h−1}‖²,
    subject to −V_max ≤ V_h,i ≤ V_max,

condensed over the 2H voltages. Each iteration linearises the errors around the plan U,
r(U + ΔU) ≈ r + S·ΔU, and solves the QP

    min_ΔU ½·ΔUᵀ(SᵀS + ρDᵀD)ΔU + (Sᵀr + ρDᵀ(DU − e))ᵀΔU,   −V_max − U ≤ ΔU ≤ V_max − U

(D the first differences, e the last applied voltage in the first block) with
``ca.conic`` (daqp, qpOASES, OSQP or qrqp; sparsity fixed, so the solver is built once,
and warm-started from the previous step's multipliers). Where a voltage saturates this is
the constrained optimum of the model, not the unconstrained step clipped to the box.

The nominal errors r always come from the exact plant (the generated C kernel, with the
plant's friction law). The sensitivities S, by ``sensitivity``:

* ``"fd"``: forward differences of the same exact plant, all 2H + 1 trajectories (the plan
  and one perturbed voltage each) advanced together, one batched kernel call per control
  step: the plant's own stick-slip behaviour, for either friction law. A perturbation is a
  pulse (one voltage at one step) or, by default, a push held from one step to the end of
  the horizon, ΔU = D⁻¹·δ·e_j, mapped back to pulses by S = S_step·D: a pulse never winds
  the tendons far enough to unstick the jaw, so it sees ∂θ_g/∂V = 0 there;
* ``"tanh"``: the model linearised at the current state with its Coulomb terms smoothed
  (τ_c·tanh(ω/ε)), discretised exactly over 1 ms, as :mod:`oracle.mpc` does;
* ``"fd-tanh"`` (default): "fd", and "tanh" for an iteration where no push moves the jaw
  within the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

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

QPSolver = Literal["daqp", "qpoases", "osqp", "qrqp"]
Sensitivity = Literal["fd", "tanh", "fd-tanh"]
_SOLVER_OPTS: dict[str, dict] = {
    "daqp": {},
    "qpoases": {"printLevel": "none", "sparse": False},
    "osqp": {
        "warm_start_primal": True,
        "warm_start_dual": True,
        "osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 4000, "polish": False},
    },
    "qrqp": {"print_iter": False, "print_header": False},
}


@dataclass(frozen=True)
class WarmStart:
    """What one step of the QP MPC hands the next: all of its memory."""

    plan: np.ndarray
    """Voltages of the horizon the iterations start from, shape (H, 2) [V]."""
    last: np.ndarray
    """The voltage applied in the step before, shape (2,) [V] (the rate penalty's V_{−1})."""
    lam: np.ndarray
    """The QP's bound multipliers, shape (2H,), its warm start [–]."""


@dataclass(frozen=True)
class QPMPCSettings:
    horizon: int = setting(10, "control steps", min=1, min_inclusive=True, max=MAX_HORIZON)
    """H, control steps planned ahead [control steps]."""
    w_theta: float = setting(1.0, "1/rad", min=0.0, min_inclusive=True)
    """Angle weight [1/rad] (squared in the objective)."""
    w_F: float | None = setting(None, "1/N", min=0.0, min_inclusive=True)
    """Force weight [1/N] (squared in the objective); None: 0.01 with the sign law, 0.3 with
    stick-slip (chosen on training references 0–3 × 1000 steps: on stick-slip 0.01 left the
    force 0.017 % off, 0.3 holds it to 0.0008 % at about the same jaw tracking; on the sign
    law 0.3 would cost 3.5× the angle error)."""
    rate_weight: float = setting(1e-8, "1/V²", min=0.0, min_inclusive=True)
    """ρ, weight of voltage changes between steps [1/V²]: regularises the QP's Hessian."""
    iterations: int | None = setting(None, "iterations", min=1, min_inclusive=True)
    """SQP (Gauss-Newton) iterations per control step, each one QP [iterations]; None: 2 with the
    sign law, 3 with stick-slip (chosen with ``w_F`` on training references 0–3 × 1000 steps: at
    w_F = 0.3 a third iteration on the second's sensitivities cut the jaw error on stick-slip
    from 0.099 to 0.028 % of stroke; with fresh ones 0.046 %)."""
    sensitivity_updates: int = setting(2, "iterations", min=1, min_inclusive=True)
    """How many of the iterations recompute the finite-difference sensitivities (2H + 1
    rollouts); a later iteration reuses the last ones with the residual of one rollout of its
    plan (a Gauss–Newton step with a frozen Jacobian) [iterations]."""
    sensitivity: Sensitivity = "fd-tanh"
    """How ∂r/∂V is obtained: "fd" (finite differences of the exact plant) or "tanh"
    (the smoothed linearised model), or "fd-tanh" (finite differences, and the smoothed
    model where no push moves the jaw within the horizon: the jaw stuck, ∂θ_g/∂V = 0)."""
    fd_step: float | None = setting(None, "V", min=0.0)
    """Voltage perturbation of the finite differences [V] (taken towards 0 V, so inside the
    bounds); None: 4 V with the sign law, 12 V with stick-slip (chosen on training
    references 0–2: a push must wind the tendons past the jaw's stiction to be seen)."""
    fd_basis: Literal["pulse", "step"] = "step"
    """Directions of the "fd" perturbations: "pulse" (one voltage at one step) or "step"
    (one voltage from a step to the end of the horizon, then mapped back by the first
    differences D), a held push that can wind the tendons past the jaw's stiction."""
    smoothing: float = setting(1e-3, "rad/s", min=0.0)
    """ε of the tanh friction of the "tanh" sensitivities [rad/s]."""
    solver: QPSolver = "daqp"
    """CasADi conic plugin that solves each QP."""
    friction: SimulableFriction = "sign"
    """Friction law of the plant model that predicts (and, for "fd", differentiates) the
    trajectory: "sign", "stick-slip" or "viscous"."""

    def __post_init__(self) -> None:
        validate(self)
        if self.w_theta == 0 and self.w_F == 0:  # None is a positive default
            raise SettingError("QPMPCSettings: w_theta [1/rad] and w_F [1/N] are both 0: the objective has no target")
        if self.rate_weight == 0:
            raise SettingError(
                "QPMPCSettings.rate_weight must be > 0 [1/V²]: it keeps the QP's Hessian "
                "positive definite where the plant does not respond to a voltage (stiction), got 0"
            )


class QPMPC:
    """Receding-horizon SQP with box-constrained QPs; see the module docstring."""

    name = "mpc-qp"

    def __init__(self, params: GraspParams, settings: QPMPCSettings | None = None) -> None:
        self.params = params
        self.settings = s = settings or QPMPCSettings()
        self.sim = make_simulator("c", params, ModelOptions(friction=s.friction))  # type: ignore[arg-type]
        model = self.sim.model
        y = ca.vertcat(model.named_outputs["F_g"], model.named["theta_g"])  # F_g, θ_g: linear in x
        self._C = np.array(ca.evalf(ca.jacobian(y, model.x)))
        self.nx, self.nu = model.nx, model.nu
        stick = s.friction == "stick-slip"
        self.w_F = s.w_F if s.w_F is not None else (0.3 if stick else 0.01)
        self.iterations = s.iterations if s.iterations is not None else (3 if stick else 2)
        self._W = np.array([self.w_F, s.w_theta])
        if s.sensitivity in ("tanh", "fd-tanh"):
            self._discrete = SmoothedStep(params, s.smoothing)
        self.fd_step = s.fd_step if s.fd_step is not None else (12.0 if s.friction == "stick-slip" else 4.0)
        """The finite differences' voltage perturbation in use [V]."""
        H, nu = s.horizon, self.nu
        n = H * nu
        self._D = np.eye(n) - np.eye(n, k=-nu)  # V_h − V_{h−1}; V_{−1} is the last applied voltage
        self._reg = s.rate_weight * self._D.T @ self._D
        self._basis = np.eye(n) if s.fd_basis == "pulse" else np.linalg.inv(self._D)  # step: D⁻¹, held pushes
        self._qp = ca.conic(
            "qp",
            s.solver,
            {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity(0, n)},
            {"error_on_fail": False, **_SOLVER_OPTS[s.solver]},
        )
        self.qp_failures = 0
        """QPs the solver did not solve in this episode (the clipped unconstrained step was taken instead)."""
        self.reference: Reference | None = None
        self._warm = WarmStart(np.zeros((H, nu)), np.zeros(nu), np.zeros(n))

    def cold_start(self, x: np.ndarray) -> WarmStart:
        """The start of an episode at x: the plan holds the equilibrium voltages at x's jaw angle, and
        the last voltage too (what :meth:`reset` starts from)."""
        u0 = equilibrium(self.params, theta_g=float(np.asarray(x)[STATE_NAMES.index("theta_g")])).u
        return WarmStart(np.tile(u0, (self.settings.horizon, 1)), u0.copy(), np.zeros(self.settings.horizon * self.nu))

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        x0 = check_state(self.name, x0)
        self.reference = reference
        self._warm = self.cold_start(x0)
        self.qp_failures = 0

    @property
    def plan(self) -> np.ndarray:
        """The plan the next :meth:`act` starts from, shape (H, 2) [V]."""
        return self._warm.plan

    # --- sensitivities ------------------------------------------------------------------
    def _errors(self, X: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Weighted errors at the step ends, X (H, nx) -> (2H,) in (h, [F_g, θ_g]) order."""
        return ((X @ self._C.T - target) * self._W).ravel()

    def _fd(self, x: np.ndarray, U: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """r(U) and S = ∂r/∂U by forward differences of the exact plant: 2H + 1 trajectories in lock step."""
        H, nu, d = self.settings.horizon, self.nu, self.fd_step
        n = H * nu
        dirs = np.where(U.ravel() > 0, -d, d)  # towards 0 V: a saturated voltage still moves the plant
        Us = np.repeat(U.reshape(1, n), n + 1, axis=0)
        Us[1:] += (self._basis * dirs[None, :]).T
        Us = np.clip(Us, -self.params.V_max, self.params.V_max).reshape(n + 1, H, nu)
        Xs = np.repeat(x[None], n + 1, axis=0)
        Y = np.empty((n + 1, H, self.nx))
        for h in range(H):  # the held plant; states checked below, once, not per call
            # a perturbation of block j leaves steps < j as planned: only rows 0 … (h + 1)·nu differ yet
            m = (h + 1) * nu + 1
            Xs[:m] = self.sim.step_batch_unchecked(np.ascontiguousarray(Xs[:m]), np.ascontiguousarray(Us[:m, h]))
            Xs[m:] = Xs[0]
            Y[:, h] = Xs
        if not self.sim.within_bounds(Y).all():
            for h in range(H):  # the checked call, which raises SimulationDiverged naming the state
                x_h = Y[:, h - 1] if h else np.repeat(x[None], n + 1, axis=0)
                self.sim.step_batch(x_h, Us[:, h])
        R = ((Y @ self._C.T - target) * self._W).reshape(n + 1, 2 * H)
        S = ((R[1:] - R[0]) / dirs[:, None]).T
        return R[0], (S if self.settings.fd_basis == "pulse" else S @ self._D)

    def _tanh_S(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """S of the smoothed model linearised at (x, u), discretised exactly (as :mod:`oracle.mpc`)."""
        return condensed_sensitivity(self._C, *self._discrete(x, u), self.settings.horizon, self._W)

    # --- one QP -------------------------------------------------------------------------
    def qp_terms(self, U: np.ndarray, r: np.ndarray, S: np.ndarray, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hessian and gradient of the Gauss-Newton model ½·ΔUᵀ·Hq·ΔU + gᵀ·ΔU of J/2 around U, with
        ``last`` the voltage applied before the plan's first [V]."""
        e = np.concatenate([last, np.zeros(U.size - self.nu)])
        Hq = S.T @ S + self._reg
        g = S.T @ r + self.settings.rate_weight * self._D.T @ (self._D @ U.ravel() - e)
        return Hq, g

    def solve_qp(self, U: np.ndarray, Hq: np.ndarray, g: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step ΔU of the box-constrained QP around the plan U (H, nu), warm-started from the
        multipliers ``lam``, and the solution's multipliers; the clipped unconstrained step (and
        ``lam`` unchanged) where the solver fails (counted in ``qp_failures``)."""
        vmax = self.params.V_max
        lb, ub = -vmax - U.ravel(), vmax - U.ravel()
        Hs = 0.5 * (Hq + Hq.T)
        sol = self._qp(h=Hs, g=g, lbx=lb, ubx=ub, x0=np.zeros_like(g), lam_x0=lam)
        if not self._qp.stats().get("success", True):
            self.qp_failures += 1
            return np.clip(np.linalg.solve(Hs, -g), lb, ub), lam
        # clipped: round-off of the solver's feasibility
        return np.clip(np.asarray(sol["x"]).ravel(), lb, ub), np.asarray(sol["lam_x"]).ravel()

    def act(self, x: np.ndarray, k: int) -> np.ndarray:
        if self.reference is None:
            raise NotReset(self.name)
        u, self._warm = self.label(x, k, self.reference, self._warm)
        return u

    def label(
        self, x: np.ndarray, k: int, reference: Reference, warm: WarmStart | None = None
    ) -> tuple[np.ndarray, WarmStart]:
        """The voltages [V] at state x and control step k of ``reference``, from the warm start ``warm``
        (None: :meth:`cold_start` at x), and the warm start of the next step (the plan shifted by one,
        this step's voltage as the last, the multipliers shifted with the plan). Pure: it reads and
        changes nothing of the controller (``qp_failures`` apart), so the same arguments give the same
        voltages in any order; :meth:`act` is this call with the warm start it keeps."""
        s, H, nu = self.settings, self.settings.horizon, self.nu
        x = np.asarray(x, dtype=float)
        warm = self.cold_start(x) if warm is None else warm
        t = (k + np.arange(1, H + 1)) * T_CONTROL
        target = np.stack([np.full(H, self.params.F_ref), reference(t)], axis=1)  # (H, 2): F_g, θ_g
        U, lam = warm.plan.copy(), warm.lam
        S_tanh = self._tanh_S(x, U[0]) if s.sensitivity == "tanh" else None
        S = None
        for it in range(self.iterations):
            if S_tanh is None and S is not None and it >= s.sensitivity_updates:  # type: ignore[operator]
                r = self._errors(self.sim.rollout(x, U)[1:], target)  # fresh residual, last S
            elif S_tanh is None:
                r, S = self._fd(x, U, target)
                if s.sensitivity == "fd-tanh" and not np.any(S[1::2]):  # the jaw stuck under every push
                    S = self._tanh_S(x, U[0])
            else:
                r, S = self._errors(self.sim.rollout(x, U)[1:], target), S_tanh
            Hq, g = self.qp_terms(U, r, S, warm.last)
            step, lam = self.solve_qp(U, Hq, g, lam)
            U = U + step.reshape(H, nu)
        vmax = self.params.V_max
        U = np.clip(U, -vmax, vmax)
        nxt = WarmStart(np.vstack([U[1:], U[-1:]]), U[0].copy(), np.concatenate([lam[nu:], lam[-nu:]]))
        return U[0].copy(), nxt
