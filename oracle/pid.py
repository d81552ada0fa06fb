"""Decoupled PID: common mode → grasp force, differential mode → jaw angle.

The model reference shows F_g = r_p/(2·r_tip)·k_w·r_s·(θ_m1 + θ_m2)/τ: the force is set by the
motors' common mode θ_c = (θ_m1 + θ_m2)/2 alone, while the differential mode
θ_d = (θ_m1 − θ_m2)/2 turns the jaw. So:

* common mode: PID on θ_c around the angle that holds F_ref (a force loop, measured at the
  motors: no distal sensor);
* differential mode: PID on θ_d around the motor differential that puts the jaw on a
  target θ_g*, and an outer integral loop on the jaw error that corrects θ_g*
  (θ_g* = θ_ref + K_o·∫(θ_ref − θ_g) dt);
* feedforward: the model's quasi-steady state of the jaw sliding along the reference
  (:class:`model.symbolic.feedforward.Feedforward`) gives the target angles and velocities, the
  holding, back-EMF and Coulomb-friction voltages;
* V_1 = V_c + V_d, V_2 = V_c − V_d, saturated at ±V_max; anti-windup by conditional
  integration (an integrator stops while the voltage is saturated in its direction);
* optionally a dither on the force setpoint, a square wave F* ± A [N] of h control steps each way
  (``dither_force`` A, ``dither_half_period`` h: 1/(2·h·T_c) Hz): the classical remedy for Coulomb
  friction in a transmission, which keeps its nodes sliding so that the jaw follows the motors; off
  by default.

Gains are not tuned by hand: each inner loop places the poles of its reduced model
(:func:`oracle.linear.motor_modes`) at (s + ω)(s² + 2ζω·s + ω²), and the outer loop's
integral gain is its crossover, a fifth of the inner bandwidth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import setting, validate
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.symbolic.feedforward import Feedforward

from .harness import NotReset, check_state
from .linear import motor_modes

_TH1, _W1, _TH2, _W2, _THG = (STATE_NAMES.index(n) for n in ("theta_m1", "omega_m1", "theta_m2", "omega_m2", "theta_g"))


_NYQUIST = np.pi / T_CONTROL  # rad/s: a loop of the 1 kHz controller cannot be faster


@dataclass(frozen=True)
class PIDSettings:
    bandwidth_common: float = setting(2 * np.pi * 40, "rad/s", min=0.0, max=_NYQUIST, max_inclusive=False)
    """Closed-loop bandwidth ω of the common-mode (force) loop [rad/s]; well below the
    1 kHz sampling (ω·T_c ≈ 0.25) and the jaw resonance (2.1e3 rad/s); below the Nyquist
    frequency π/T_c ≈ 3142 rad/s."""
    bandwidth_differential: float = setting(2 * np.pi * 80, "rad/s", min=0.0, max=_NYQUIST, max_inclusive=False)
    """Closed-loop bandwidth ω of the differential-mode (jaw) inner loop [rad/s], below π/T_c."""
    damping: float = setting(0.9, "–", min=0.0)
    """Damping ratio ζ of each inner loop's complex pole pair [–]."""
    outer_ratio: float = setting(0.2, "–", min=0.0, min_inclusive=True, max=1.0)
    """Outer jaw loop crossover as a fraction of the differential bandwidth, at most the
    inner loop's own; 0 turns the outer loop off [–]."""
    dither_force: float = setting(0.0, "N", min=0.0, min_inclusive=True, max=2.5)
    """A, the amplitude of the square-wave dither on the force setpoint [N]; at most 2.5 N, the env's force
    band; 0: none, the law without it exactly."""
    dither_half_period: int = setting(12, "control steps", min=1, min_inclusive=True, max=100_000)
    """h, the steps the dither holds each sign (+A on steps 0 … h − 1, −A on h … 2h − 1, …): a period of 2·h
    control steps, 1/(2·h·T_c) Hz (12: 41.7 Hz) [control steps]."""

    def __post_init__(self) -> None:
        validate(self)

    def dither(self, k: int) -> float:
        """The dither at control step k: +A where ⌊k/h⌋ is even, −A where it is odd [N] (exact in k)."""
        if not self.dither_force:
            return 0.0
        return self.dither_force if (int(k) // self.dither_half_period) % 2 == 0 else -self.dither_force


class DecoupledPID:
    name = "pid"

    def __init__(self, params: GraspParams, settings: PIDSettings | None = None) -> None:
        self.params = params
        self.settings = s = settings or PIDSettings()
        common, diff, self.jaw_gain = motor_modes(params)
        self.gains_c = common.pid_gains(s.bandwidth_common, s.damping)
        self.gains_d = diff.pid_gains(s.bandwidth_differential, s.damping)
        self.k_outer = s.outer_ratio * s.bandwidth_differential
        self.ff = Feedforward(params)
        self.reference: Reference | None = None
        self._z = np.zeros(3)  # integrators: common, differential, outer jaw

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        check_state(self.name, x0)
        self.reference = reference
        self._z = np.zeros(3)

    def modal_rows(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P_c, P_d, W_c, W_d), rows over the n states of the error e = x_ff − x̂: the modal position errors
        e_c = P_c·e, e_d = P_d·e (what the integrators sum) and the proportional–derivative terms W_c·e =
        k_p,c·e_c + k_d,c·ė_c, W_d·e likewise, as :meth:`act` computes them (for the linear laws)."""
        Pc, Pd, Qc, Qd = (np.zeros(n) for _ in range(4))
        Pc[[_TH1, _TH2]], Pd[[_TH1, _TH2]] = (0.5, 0.5), (0.5, -0.5)
        Qc[[_W1, _W2]], Qd[[_W1, _W2]] = (0.5, 0.5), (0.5, -0.5)
        (kpc, _, kdc), (kpd, _, kdd) = self.gains_c, self.gains_d
        return Pc, Pd, kpc * Pc + kdc * Qc, kpd * Pd + kdd * Qd

    def act(
        self,
        x: np.ndarray,
        k: int,
        force_target: float | None = None,
        advance: bool = True,
        angle_offset: float = 0.0,
    ) -> np.ndarray:
        """The voltages [V] at step k from the estimate x. ``force_target`` [N]: the force setpoint F* of
        this step instead of F_ref: the feedforward's state and voltages moved to hold it,
        x_ff + ∂x_ff/∂F·(F* − F_ref) (the common-mode angle that holds F* on the model; None: F_ref, the
        law above exactly). ``angle_offset`` [rad]: the jaw's reference of this step moved by it, θ_ref + Δθ
        (the outer loop's error and the feedforward's target; its rate unchanged). ``advance`` False: the
        voltage the law commands now, the integrators left as they are."""
        if self.reference is None:
            raise NotReset(self.name)
        t = k * T_CONTROL
        ref, rate = float(self.reference(t)) + float(angle_offset), float(self.reference.rate(t))
        e_jaw = ref - x[_THG]
        target = ref + self.k_outer * self._z[2]
        x_ff, u_ff = self.ff.at(target, rate)
        if self.settings.dither_force:
            force_target = (self.params.F_ref if force_target is None else float(force_target)) + self.settings.dither(
                k
            )
        if force_target is not None:
            sx, su = self.ff.force_slope()
            df = float(force_target) - self.params.F_ref
            x_ff, u_ff = x_ff + sx * df, u_ff + su * df
        # modal coordinates: c = (1 + 2)/2, d = (1 − 2)/2
        e = x_ff - x
        e_c = 0.5 * (e[_TH1] + e[_TH2])
        e_d = 0.5 * (e[_TH1] - e[_TH2])
        de_c = 0.5 * (e[_W1] + e[_W2])
        de_d = 0.5 * (e[_W1] - e[_W2])
        kp, ki, kd = self.gains_c
        v_c = 0.5 * (u_ff[0] + u_ff[1]) + kp * e_c + ki * self._z[0] + kd * de_c
        kp, ki, kd = self.gains_d
        v_d = 0.5 * (u_ff[0] - u_ff[1]) + kp * e_d + ki * self._z[1] + kd * de_d
        u = np.array([v_c + v_d, v_c - v_d])
        vmax = self.params.V_max
        sat = np.abs(u) >= vmax
        # conditional integration: freeze an integrator whose error pushes a saturated voltage further
        push_c = np.any(sat & (np.sign(u) == np.sign(e_c)))
        push_d = np.any(sat & (np.sign(u) * np.array([1, -1]) == np.sign(e_d)))
        if not advance:
            return np.clip(u, -vmax, vmax)
        if not push_c:
            self._z[0] += T_CONTROL * e_c
        if not push_d:
            self._z[1] += T_CONTROL * e_d
            self._z[2] += T_CONTROL * e_jaw
        return np.clip(u, -vmax, vmax)
