"""Joint state–stiffness estimation: the EKF of :mod:`model.estimation.ekf` augmented with the tendon-stiffness scale.

The controllers read the force through the nominal tendon stiffness k_w; on a plant whose
k_w is off by s (k_w,true = s·k_w,nominal) the regulated motor angles hold s·F_ref. The
tension is also seen, independently of k_w, in the motor torque balance (model reference §2),
k_t·I_i = r_s/(τ·η)·F_si + b_m·ω_mi + τ_f: a filter that fits both the angles and the
currents can tell s. State of the filter z = [x; λ], λ = ln s (s > 0 at any λ):

    ẋ = f(x, u; s·k_w),   λ̇ = w_λ,   E[w_λ²] = σ_λ² per second (a random walk).

f(x, u; s·k_w) is the estimator model's own ODE (:class:`GraspModel`) with the tendon's
Young's modulus E scaled by s (k_w = E·A_w·α/L_w is the only use of E). Without a pre-tension
the model is affine in k_w (the tensions are k_w·Δℓ, or max(0, k_w·Δℓ) with slack, and enter
A·z = b linearly), so two instances of the model give it exactly for every s:

    f(x, u; s) = f₁(x, u) + (s − 1)·(f₂(x, u) − f₁(x, u)),   f₁ at E, f₂ at 2·E,

which the constructor checks against a third instance (s = 0.85) and refuses otherwise (a
pre-tension T0 keeps it affine while no tendon is slack; the tensions T(x; s) take the same form).
The mean steps the generated C simulator of the estimator model at E·ŝ (parameters are
runtime data, no compile); covariance, correction (y = h(x) does not depend on s: λ is seen
through the dynamics) and the sensor delay are those of :class:`model.estimation.ekf.EKF`.

What the controller is given: x̂ is mapped to the **tension-equivalent state** of the
controller's model — its jaw angle, velocities and currents, and the motor angles (and
rates) at which the controller's model has the estimated tensions T̂ = T(x̂; ŝ·k_w):

    F_s,des(θ̃_m, θ̂_g) = T̂,   ∂F_s,des/∂q·q̃̇ = ∂T/∂q(x̂; ŝ)·q̂̇,   q = (θ_m1, θ_m2, θ_g)

(linear: the controller model's tensions are linear in the positions). A controller that
regulates its model's force F_g = r_p/(2·r_tip)·(F_s1 + F_s2) to F_ref then regulates the
estimated true force r_p/(2·r_tip)·(T̂_1 + T̂_2) to F_ref: with ŝ = s, the plant's. With the
estimator's model the controller's and ŝ = 1 the map is the identity.

``scale_weight`` w < 1 gives the controller ŝ^w instead: the currents see the tension through
the gearbox's efficiencies, the spool radius and the motor constant, which a randomised plant
also changes, so ln ŝ carries an error of its own (σ_c) beside the prior spread of the nominal
model's force gain (σ_a); w = σ_a²/(σ_a² + σ_c²) is their Bayesian combination in the logarithm
(docs/results/sensorless.md, "The stiffness-adaptive EKF", gives both for the realistic preset).

The estimator's model may have another structure than the controller's (the plant
preset's transmission, e.g. the directional gearbox, whose back-driven efficiency changes
what the currents say about the tension by a factor (1/η + η_b)/2 against 1/η at rest) as
long as it has the same states; friction nodes (extra states) are left out.
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import scipy.linalg

from ..realism.sensors import Measurement, NoiseModel
from ..sim.simulate import make_simulator
from ..symbolic.dynamics import T_CONTROL, GraspModel
from .ekf import EKF, delayed_update

_POSITIONS = ("theta_m1", "theta_m2", "theta_g")
_RATES = ("omega_m1", "omega_m2", "omega_g")
_CHECK_SCALE = 0.85  # the third instance the two-point form is checked against


def scaled_stiffness(model: GraspModel, s: float) -> GraspModel:
    """The model with k_w ×s (Young's modulus E ×s: k_w = E·A_w·α/L_w is its only use)."""
    return GraspModel(model.params.replace(E=model.params.E * s), model.options)


class AdaptiveEKF:
    """EKF of [x; ln s]; ``reset(y0) -> x̃``, ``update(y, u) -> x̃`` in the controller model's state order."""

    name = "ekf-adaptive"

    def __init__(
        self,
        filter_model: GraspModel,
        design_model: GraspModel,
        channels: tuple[str, ...],
        noise: NoiseModel,
        *,
        stiffness_noise: float = 0.05,
        initial_stiffness_std: float = 0.01,
        scale_weight: float = 1.0,
        scale_bounds: tuple[float, float] = (0.5, 2.0),
        **ekf_settings,
    ) -> None:
        """``filter_model``: the model the filter runs on (nominal k_w); ``design_model``: the
        controller's, whose states x̃ are given out. ``stiffness_noise`` σ_λ [1/√s],
        ``initial_stiffness_std`` σ of ln s at the start [–], ``scale_weight`` w: the controller is
        given the tensions at ŝ^w [–], ``scale_bounds`` (s_min, s_max) [–]; the rest are
        :class:`model.estimation.ekf.EKF`'s settings."""
        if not 0.0 <= scale_weight <= 1.0:
            raise ValueError(f"scale_weight must be in [0, 1] [–], got {scale_weight!r}")
        if filter_model.state_names != design_model.state_names:
            raise ValueError(
                f"the estimator's model has the states {filter_model.state_names}; the controller's "
                f"has {design_model.state_names} (friction nodes cannot be mapped: leave them out)"
            )
        lo, hi = scale_bounds
        if not 0 < lo < 1 < hi:
            raise ValueError(f"scale_bounds must be 0 < s_min < 1 < s_max [–], got {scale_bounds!r}")
        self.base = EKF(filter_model, channels, noise, **ekf_settings)  # R, h, W, V, reset, the sensor delay
        self.filter_model, self.model = filter_model, design_model  # ``model``: what x̃ (and F̂_g) is of
        self.state_names = design_model.state_names
        self.channels, self.used, self.delay = self.base.channels, self.base.used, self.base.delay
        self.settings = self.base.settings | {
            "stiffness_noise": stiffness_noise,
            "initial_stiffness_std": initial_stiffness_std,
            "scale_weight": scale_weight,
            "scale_bounds": [lo, hi],
            "filter_options": filter_model.options.key(),
        }
        self._w = scale_weight
        self._q_lam = stiffness_noise**2 * T_CONTROL
        self._lam0_var = initial_stiffness_std**2
        self._lam_bounds = (np.log(lo), np.log(hi))
        nx, nu = filter_model.nx, filter_model.nu
        self.nx, self.nu = nx, nu
        # f(x, u; s) from two instances of the smoothed model, affine in s (checked on a third)
        smooth_opts = replace(filter_model.options, friction="tanh", smoothing=self.base.settings["smoothing"])
        smooth = GraspModel(filter_model.params, smooth_opts)
        x, u, lam = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("lam")
        f1 = smooth.ode(x, u)
        df = scaled_stiffness(smooth, 2.0).ode(x, u) - f1
        fz = ca.vertcat(f1 + (ca.exp(lam) - 1.0) * df, 0)
        z = ca.vertcat(x, lam)
        self._fz = ca.Function("aekf_f", [z, u], [fz, ca.jacobian(fz, z), ca.jacobian(fz, u)])
        self._check_affine(smooth, ca.Function("aekf_fs", [x, u, lam], [fz[:nx]]))
        # tensions T(x; s) by the same two-point form (affine in s), and the controller model's, by position
        pos = [filter_model.index(n) for n in _POSITIONS]
        T1 = filter_model.tensions(x)
        T2 = scaled_stiffness(filter_model, 2.0).tensions(x)
        if T1.numel() != 2:
            raise ValueError("the estimator's model must have two tendon tensions (no friction nodes)")
        Ts = T1 + (ca.exp(lam) - 1.0) * (T2 - T1)
        self._T = ca.Function("aekf_T", [x, lam], [Ts, ca.jacobian(Ts, x)[:, pos]])
        Td = design_model.outputs(x)[:2]  # F_s1, F_s2 of the controller's model
        self._Td = ca.Function("aekf_Td", [x], [Td, ca.jacobian(Td, x)[:, pos]])
        self.sim = make_simulator("c", model=filter_model)
        self._E0 = filter_model.params.E
        self._s_sim = 1.0
        self._G = np.zeros((nx + 1, 3))
        self._G[:nx] = self.base._G
        self.z = np.zeros(nx + 1)
        self.P = np.eye(nx + 1)
        self._pending: list[np.ndarray] = []
        self._k = self._j = 0

    def _check_affine(self, smooth: GraspModel, fs: ca.Function) -> None:
        """Refuse a model that is not affine in k_w at a few states near rest."""
        ref = scaled_stiffness(smooth, _CHECK_SCALE)
        rng = np.random.default_rng(0)
        bounds = smooth.bounds()
        for _ in range(3):
            x = rng.uniform(-0.05, 0.05, smooth.nx) * bounds
            u = rng.uniform(-5, 5, smooth.nu)
            a = np.asarray(fs(x, u, np.log(_CHECK_SCALE))).ravel()
            b = np.asarray(ref.ode(x, u)).ravel()
            if not np.allclose(a, b, rtol=1e-9, atol=1e-9 * np.max(np.abs(b))):
                raise ValueError(
                    "the estimator's model is not affine in the tendon stiffness k_w: "
                    "f(x, u; s) cannot be written from two instances"
                )

    # --- the pieces ---------------------------------------------------------------------------
    @property
    def scale(self) -> float:
        """ŝ = k̂_w/k_w,nominal of the filter's instant [–]."""
        return float(np.exp(self.z[-1]))

    def discretise(self, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
        """(Φ, Γ, Γ_w, Ψ·f) of the augmented smoothed model at (z, u) over one control step."""
        f, A, B = (np.asarray(m, dtype=float) for m in self._fz(z, u))
        n, m, w = self.nx + 1, self.nu, 3
        aug = np.zeros((n + m + w + 1, n + m + w + 1))
        aug[:n, :n], aug[:n, n : n + m], aug[:n, n + m : n + m + w], aug[:n, -1] = A, B, self._G, f.ravel()
        E = scipy.linalg.expm(aug * T_CONTROL)
        return E[:n, :n], E[:n, n : n + m], E[:n, n + m : n + m + w], E[:n, -1]

    def _step_mean(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        s = float(np.exp(z[-1]))
        if s != self._s_sim:  # the C step of the model at E·ŝ (runtime parameters, no compile)
            self.sim.set_params(self.filter_model.params.replace(E=self._E0 * s))
            self._s_sim = s
        return np.append(self.sim.step(z[:-1], u), z[-1])

    def _predict(self, u: np.ndarray) -> None:
        Phi, Gam, Gw, _ = self.discretise(self.z, u)
        self.z = self._step_mean(self.z, u)
        self.P = Phi @ self.P @ Phi.T + Gw @ self.base._W @ Gw.T + Gam @ self.base._V @ Gam.T
        self.P[-1, -1] += self._q_lam

    def _correct(self, y: Measurement) -> None:
        if y.names != self.channels:
            raise ValueError(
                f"measurement channels {y.names} differ from the ones the estimator was built for {self.channels}"
            )
        h, H = (np.asarray(m, dtype=float) for m in self.base._h(self.z[:-1]))
        H = np.hstack([H, np.zeros((H.shape[0], 1))])  # y = h(x): no direct view of s
        r = y.values[self.base._pos] - h.ravel()
        PHt = self.P @ H.T
        K = np.linalg.solve(H @ PHt + self.base._R, PHt.T).T
        self.z = self.z + K @ r
        self.z[-1] = np.clip(self.z[-1], *self._lam_bounds)
        IKH = np.eye(self.nx + 1) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ self.base._R @ K.T

    def equivalent(self, x: np.ndarray, s: float) -> np.ndarray:
        """The controller model's state with the tensions T(x; s·k_w) of the filter's model (see the module)."""
        T_hat, J = (np.asarray(v, dtype=float) for v in self._T(x, np.log(s)))
        m, d = self.filter_model, self.model
        out = np.array([x[m.index(name)] for name in d.state_names])
        qd = np.array([x[m.index(n)] for n in _RATES])
        motors = [d.index(n) for n in _POSITIONS[:2]]
        for _ in range(2):  # Newton on the motor angles: F_s,des(θ̃_m, θ̂_g) = T̂ (one step where it is linear)
            Td, Jd = (np.asarray(v, dtype=float) for v in self._Td(out))
            out[motors] += np.linalg.solve(Jd[:, :2], T_hat.ravel() - Td.ravel())
        Td, Jd = (np.asarray(v, dtype=float) for v in self._Td(out))
        out[[d.index(n) for n in _RATES[:2]]] = np.linalg.solve(Jd[:, :2], J @ qd - Jd[:, 2] * qd[2])
        return out

    def _rolled(self) -> np.ndarray:
        z = self.z
        for u in self._pending:
            z = self._step_mean(z, u)
        return self.equivalent(z[:-1], float(np.exp(self._w * z[-1])))

    # --- the estimator interface -----------------------------------------------------------------
    def reset(self, y0: Measurement) -> np.ndarray:
        """At rest as :meth:`model.estimation.ekf.EKF.reset`, with ŝ = 1 and σ(ln s) = ``initial_stiffness_std``."""
        x0 = self.base.reset(y0)
        self.z = np.append(x0, 0.0)
        self.P = scipy.linalg.block_diag(self.base.P, self._lam0_var)
        self._pending, self._k, self._j = [], 0, 0
        return self.equivalent(x0, 1.0)

    def update(self, y: Measurement, u_applied: np.ndarray) -> np.ndarray:
        """x̃_{k+1} from the measurement read at t_{k+1} and the voltages applied from t_k [V]."""
        return delayed_update(self, y, u_applied)

    def describe(self) -> dict:
        return {
            "name": self.name,
            "states": list(self.state_names),
            "channels_used": list(self.used),
            "delay": self.delay,
            "scale": self.scale,
            "scale_given": self.scale**self._w,
            **self.settings,
        }


__all__ = ["AdaptiveEKF", "scaled_stiffness"]
