"""An extended Kalman filter of the whole state from what the sensors give (proximal-only included).

On the controller's model (its parameters and structure), per control step T_c = 1 ms:

* prediction of the mean: the exact step of that model, the generated C simulator (500
  Euler substeps, sign friction, voltage held) — ``prediction="plant"``; or the
  linearised step x⁺ = x + Ψ·f(x, u), Ψ = ∫₀^T e^{Aτ}dτ — ``prediction="linear"``;
* covariance: P⁻ = Φ·P·Φᵀ + Γ_w·W·Γ_wᵀ + Γ·V·Γᵀ, with A = ∂f/∂x, B = ∂f/∂u the CasADi
  Jacobians of the smoothed model (``ModelOptions(friction="tanh")``: sign() has no
  derivative) and [Φ Γ Γ_w Ψ·f] from one matrix exponential of the augmented
  [A B G f; 0 0 0 0]·T_c (as the gradient MPC discretises, :mod:`oracle.mpc`);
  W = diag(σ_τ²) unmodelled torques on the jaw and the motors (G = 1/J on their
  velocities), V = σ_V²·I voltage errors;
* correction with the measured channels, y = h(x) (``GraspModel.measure``), R from the
  sensors' noise model (quantisation Δ²/12 and current noise), Joseph form. Channels
  the sensors compute from others (the encoder-difference velocity) are not used.
* a sensor delay of d samples: the filter runs d steps behind (a measurement read at
  t_k is of x_{k−d}) and the estimate given out is its posterior rolled forward through
  the d voltages applied since (mean only).

``reset(y0)`` starts at rest: the velocities zero, the measured positions and currents,
and the jaw angle that balances the jaw at rest (the tendon torques equal, friction
unloaded) — the equilibrium the harness and the env start from. Where the sensors
measure a state directly (channels "all") that state is read instead.
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import scipy.linalg

from ..realism.sensors import Measurement, NoiseModel
from ..sim.simulate import make_simulator
from ..symbolic.dynamics import T_CONTROL, GraspModel

# Smallest standard deviation given to a channel the sensors read exactly (a Kalman gain needs R > 0).
_FLOOR = {"rad": 1e-7, "rad/s": 1e-5, "A": 1e-7, "N": 1e-6}
_BODIES = ("omega_g", "omega_m1", "omega_m2")  # the velocities of GraspModel.inertias, in its order


def delayed_update(filt, y: Measurement, u_applied: np.ndarray) -> np.ndarray:
    """One control step of a filter whose sensors lag by ``filt.delay`` samples: the voltages
    queue, and a measurement of x_{k−d} makes one predict–correct step; the posterior is then
    rolled forward through the queued voltages (``filt._rolled``). Shared by the EKFs."""
    u = np.asarray(u_applied, dtype=float).reshape(filt.nu)
    filt._pending.append(u.copy())
    filt._k += 1
    if filt._k - filt.delay > filt._j:  # the measurement is of x_{k−d}: one filter step
        filt._predict(filt._pending.pop(0))
        filt._j += 1
        filt._correct(y)
    # else: a delayed copy of the first sample, which the filter has used already
    return filt._rolled()


class EKF:
    """Extended Kalman filter; ``reset(y0) -> x̂``, ``update(y, u_applied) -> x̂`` in ``model.state_names`` order."""

    name = "ekf"

    def __init__(
        self,
        model: GraspModel,
        channels: tuple[str, ...],
        noise: NoiseModel,
        *,
        smoothing: float = 1.0,
        prediction: str = "plant",
        torque_noise_jaw: float = 3e-4,
        torque_noise_motor: float = 5e-4,
        voltage_noise: float = 0.05,
        initial_theta_g_std: float = 0.03,
    ) -> None:
        if prediction not in ("plant", "linear"):
            raise ValueError(f"prediction must be 'plant' or 'linear', got {prediction!r}")
        self.model = model
        self.state_names = model.state_names
        self.channels = tuple(channels)
        self.noise = noise
        self.prediction = prediction
        self.settings = {
            "smoothing": smoothing,
            "prediction": prediction,
            "torque_noise_jaw": torque_noise_jaw,
            "torque_noise_motor": torque_noise_motor,
            "voltage_noise": voltage_noise,
            "initial_theta_g_std": initial_theta_g_std,
        }
        nx, nu = model.nx, model.nu
        self.nx, self.nu = nx, nu
        smooth = GraspModel(model.params, replace(model.options, friction="tanh", smoothing=smoothing))
        self._f = ca.Function(
            "ekf_f",
            [smooth.x, smooth.u],
            [smooth.xdot, ca.jacobian(smooth.xdot, smooth.x), ca.jacobian(smooth.xdot, smooth.u)],
        )
        self.sim = make_simulator("c", model=model) if prediction == "plant" else None
        # process noise: torques on the jaw and both motors, each entering its velocity as 1/J
        inertias = np.array(model.inertias).ravel()
        self._G = np.zeros((nx, 3))
        for b, name in enumerate(_BODIES):
            self._G[model.index(name), b] = 1.0 / inertias[b]
        self._W = np.diag([torque_noise_jaw**2, torque_noise_motor**2, torque_noise_motor**2])
        self._V = voltage_noise**2 * np.eye(nu)
        # measurement: the channels used, their rows of h and their noise
        units = {m.name: m.unit for m in model.measurements}
        self.used = tuple(c for c in self.channels if c not in noise.dependent)
        self._pos = np.array([self.channels.index(c) for c in self.used])
        rows = [model.measurement_index(c) for c in self.used]
        jac_h = ca.Function(
            "ekf_H", [model.x], [model.measure(model.x)[rows], ca.jacobian(model.measure(model.x)[rows], model.x)]
        )
        self._h = jac_h
        std = np.array([max(noise.std.get(c, 0.0), _FLOOR.get(units[c], 1e-7)) for c in self.used])
        self._R = np.diag(std**2)
        self.delay = int(noise.delay)
        self._theta_g_std = initial_theta_g_std
        self.x = np.zeros(nx)
        self.P = np.eye(nx)
        self._pending: list[np.ndarray] = []  # voltages applied after the filter's instant, oldest first
        self._k = 0
        self._j = 0

    # --- the pieces -------------------------------------------------------------------------
    def discretise(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
        """(Φ, Γ, Γ_w, Ψ·f(x, u)) of the smoothed model at (x, u) over one control step."""
        f, A, B = (np.asarray(m, dtype=float) for m in self._f(x, u))
        n, m, w = self.nx, self.nu, self._G.shape[1]
        aug = np.zeros((n + m + w + 1, n + m + w + 1))
        aug[:n, :n], aug[:n, n : n + m], aug[:n, n + m : n + m + w], aug[:n, -1] = A, B, self._G, f.ravel()
        E = scipy.linalg.expm(aug * T_CONTROL)
        return E[:n, :n], E[:n, n : n + m], E[:n, n + m : n + m + w], E[:n, -1]

    def _predict(self, u: np.ndarray) -> None:
        Phi, Gam, Gw, dx = self.discretise(self.x, u)
        self.x = self.sim.step(self.x, u) if self.sim is not None else self.x + dx
        self.P = Phi @ self.P @ Phi.T + Gw @ self._W @ Gw.T + Gam @ self._V @ Gam.T

    def _correct(self, y: Measurement) -> None:
        if y.names != self.channels:
            raise ValueError(
                f"measurement channels {y.names} differ from the ones the estimator was built for {self.channels}"
            )
        h, H = (np.asarray(m, dtype=float) for m in self._h(self.x))
        r = y.values[self._pos] - h.ravel()
        PHt = self.P @ H.T
        S = H @ PHt + self._R
        K = np.linalg.solve(S, PHt.T).T
        self.x = self.x + K @ r
        IKH = np.eye(self.nx) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ self._R @ K.T

    def _rolled(self) -> np.ndarray:
        """The posterior of x_{k−d} rolled forward through the voltages applied since: x̂_k."""
        x = self.x
        for u in self._pending:
            x = self.sim.step(x, u) if self.sim is not None else x + self.discretise(x, u)[3]
        return x.copy()

    # --- the estimator interface ---------------------------------------------------------------
    def reset(self, y0: Measurement) -> np.ndarray:
        """x̂_0: at rest, positions and currents from y0, the jaw angle that balances the jaw."""
        if y0.names != self.channels:
            raise ValueError(
                f"measurement channels {y0.names} differ from the ones the estimator was built for {self.channels}"
            )
        m = self.model
        x = np.zeros(self.nx)
        for name in self.state_names:
            if name in self.channels and name not in self.noise.dependent:
                x[m.index(name)] = y0[name]
        for filt, name in (("I_f1", "I_1"), ("I_f2", "I_2")):  # a current filter starts on the measured current
            if filt in self.state_names and name in self.channels:
                x[m.index(filt)] = y0[name]
        if "theta_g" not in self.channels:  # ω̇_g is affine in θ_g at rest: one Newton step solves ω̇_g = 0
            ig, iw = m.index("theta_g"), m.index("omega_g")
            x[ig] = 0.0
            f0, A, _ = (np.asarray(v, dtype=float) for v in self._f(x, np.zeros(self.nu)))
            x[ig] = -f0.ravel()[iw] / A[iw, ig]
        self.x = x
        std = np.array([max(self.noise.std.get(n, 0.0), 1e-6) for n in self.state_names])
        std[m.index("theta_g")] = self._theta_g_std if "theta_g" not in self.channels else std[m.index("theta_g")]
        self.P = np.diag(std**2)
        self._pending, self._k, self._j = [], 0, 0
        return x.copy()

    def update(self, y: Measurement, u_applied: np.ndarray) -> np.ndarray:
        """x̂_{k+1} from the measurement read at t_{k+1} and the voltages applied from t_k [V]."""
        return delayed_update(self, y, u_applied)

    def describe(self) -> dict:
        return {
            "name": self.name,
            "states": list(self.state_names),
            "channels_used": list(self.used),
            "delay": self.delay,
            **self.settings,
        }


__all__ = ["EKF"]
