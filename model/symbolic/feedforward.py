"""Reference feedforward from the model: the quasi-steady state of a jaw sliding along θ_ref.

For the jaw at θ_g moving at ω_g with F_g = F_ref, :func:`model.symbolic.equilibrium.steady_motion`
gives the state and voltages with zero accelerations, viscous and Coulomb friction
included. Those are affine in (θ_g, ω_g) on each side of ω_g = 0, with a Coulomb step at
zero:  x_ff = x_0 + a·θ_g + b·ω_g + c·sign(ω_g)  (and the same for u_ff). They are affine
in the held force too, x_ff(F) = x_ff + s·(F − F_ref), with s independent of (θ_g, ω_g)
(linear tendons); :meth:`force_slope` reads s off one more solve, on first use. The four
vectors are read off five solves of the model at construction; :meth:`at` then costs a
few multiply-adds per control step.

The Coulomb step is spread over a velocity band: sign(ω_g) becomes clip(ω_g/w, −1, 1). On
this plant the natural w is one Coulomb quantum of the jaw, τ_c,g·Δt/J_G ≈ 0.29 rad/s: the
explicit-Euler sign law dithers the jaw's velocity by that much around zero, so its mean
friction torque is a saturated-linear function of the velocity within one quantum. A
step at the reference's reversal instead kicks the motors through the whole stiction
band at once and the jaw overshoots; with the band, PID tracked references 0–3 to 0.28 %
of stroke instead of 0.75 %, LQR to 0.20 % instead of 0.62 %.
"""

from __future__ import annotations

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.symbolic.dynamics import coulomb_quanta
from grasp_twin.model.symbolic.equilibrium import steady_motion


class Feedforward:
    def __init__(self, params: GraspParams, friction_band: float | None = None) -> None:
        # friction_band [rad/s]: None → one Coulomb quantum of the jaw; 0 → a plain sign()
        jaw_quantum = float(coulomb_quanta(params, ("omega_g",))[0])
        self.friction_band = jaw_quantum if friction_band is None else friction_band

        def xu(theta: float, omega: float) -> np.ndarray:
            e = steady_motion(params, theta_g=theta, omega_g=omega)
            return np.concatenate([e.x, e.u])

        base = xu(0.0, 0.0)
        self.state_names = steady_motion(params, 0.0, 0.0).state_names
        """Names of the entries of x_ff (the model's states)."""
        self._x0 = base
        self._a = (xu(0.1, 0.0) - base) / 0.1
        self._b = xu(0.0, 2.0) - xu(0.0, 1.0)
        self._c = xu(0.0, 1.0) - base - self._b
        self.nx = len(base) - 2
        self._params = params
        self._force_slope: tuple[np.ndarray, np.ndarray] | None = None

    def force_slope(self) -> tuple[np.ndarray, np.ndarray]:
        """(∂x_ff/∂F, ∂u_ff/∂F) [per N]: the feedforward of a setpoint F is x_ff + ∂x_ff/∂F·(F − F_ref)."""
        if self._force_slope is None:
            p = self._params
            e0, e1 = steady_motion(p, 0.0, 0.0), steady_motion(p, 0.0, 0.0, force=p.F_ref + 1.0)
            self._force_slope = (np.asarray(e1.x - e0.x, dtype=float), np.asarray(e1.u - e0.u, dtype=float))
        return self._force_slope

    def direction(self, omega_g: float) -> float:
        """s, the Coulomb step's share at jaw velocity ``omega_g`` [rad/s]: clip(ω_g/w, −1, 1) [–]."""
        w = self.friction_band
        return float(np.sign(omega_g)) if w <= 0 else float(np.clip(omega_g / w, -1.0, 1.0))

    def affine(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x_0, a, b, c) of [x_ff; u_ff] = x_0 + a·θ_g + b·ω_g + c·s, each (nx + 2,) [SI units]."""
        return self._x0.copy(), self._a.copy(), self._b.copy(), self._c.copy()

    def at(self, theta_g: float, omega_g: float) -> tuple[np.ndarray, np.ndarray]:
        """(x_ff, u_ff) for the jaw at ``theta_g`` [rad] sliding at ``omega_g`` [rad/s]."""
        v = self._x0 + self._a * theta_g + self._b * omega_g + self._c * self.direction(omega_g)
        return v[: self.nx], v[self.nx :]

    def along(self, reference: Reference, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(x_ff, u_ff) on the reference at time t [s]."""
        return self.at(float(reference(t)), float(reference.rate(t)))
