"""The transmission's hysteresis: a slow motor sweep with the jaw clamped.

The jaw is held by the simulation (θ_g = 0, ω_g = 0), both motor angles are prescribed,
θ_mi(t) = θ_mi,eq + A·sin(2πt/P) around the rest state that holds F_ref, and what is left
of the model's dynamics are its friction nodes (``ModelOptions.tendon_friction``), whose
rates q̇_i come from the symbolic model's own ODE (the tensions are functions of the
positions alone). Explicit Euler at ``dt``: stable for dt < 2·node_time (realism reference §2).

What it measures (realism reference §2): reversing a tendon's motion moves its proximal tension
across the whole stick band, ΔT = 2·T·sinh(μΦ), before the distal side moves. The loop's
horizontal width Δθ_m at F_g = F_ref, in proximal tension k_p·(r_s/τ)·Δθ_m, is that ΔT;
referred to the jaw it is a backlash ΔT/(k_p·r_p). The paper's plant has no node: its
loop has zero width.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..symbolic.equilibrium import equilibrium
from .plant import Plant


@dataclass(frozen=True)
class Sweep:
    """A clamped-jaw sweep: samples of the last period and the loop's figures."""

    motor_angle: np.ndarray
    """θ_m1 − θ_m1,eq at each sample [rad] (both motors move together)."""
    force: np.ndarray
    """Distal grasp force F_g at each sample [N]."""
    rising: np.ndarray
    """Whether the motors wind up (dθ_m/dt > 0) at each sample."""
    loop_width_N: float
    """Width of the loop on the proximal tension at F_g = F_ref: k_p·(r_s/τ)·Δθ_m [N]."""
    backlash_motor_rad: float
    """Horizontal width Δθ_m of the loop at F_g = F_ref [rad]."""
    backlash_jaw_rad: float
    """The same travel referred to the jaw, ΔT/(k_p·r_p) [rad]."""
    force_width_N: float
    """Vertical width of the loop, F_g falling − rising, at the centre angle [N]."""
    expected_loop_width_N: float
    """The realism reference's back-of-envelope 2·T·sinh(μΦ) at the holding tension T (0 without nodes) [N]."""
    tension_N: float
    """Holding tension T = F_ref·r_tip/r_p [N]."""
    mu_phi: float
    """Capstan exponent μΦ of the plant (0 without friction nodes) [–]."""

    def summary(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "loop_width_N",
                "backlash_motor_rad",
                "backlash_jaw_rad",
                "force_width_N",
                "expected_loop_width_N",
                "tension_N",
                "mu_phi",
            )
        }


def _crossing(theta: np.ndarray, force: np.ndarray, level: float) -> float:
    """Motor angle where a monotone branch of the loop crosses ``level`` (linear interpolation)."""
    order = np.argsort(theta)
    th, f = theta[order], force[order]
    k = np.flatnonzero(np.diff(np.sign(f - level)) != 0)
    if k.size == 0:
        raise ValueError(f"the sweep never crosses F_ref = {level:g} N: raise the amplitude [rad]")
    i = int(k[0])
    return float(th[i] + (level - f[i]) * (th[i + 1] - th[i]) / (f[i + 1] - f[i]))


MIN_STEPS_PER_PERIOD = 1000
"""Euler steps a period needs at the least, so that the loop is resolved [–]."""
MAX_SAMPLES_PER_PERIOD = 200_000
"""Samples of the last period kept for the loop (every k-th step beyond this): memory stays
bounded whatever the period [–]."""
CHUNK = 20_000
"""Euler steps integrated per call: the work arrays' size, independent of the period [–]."""


def clamped_sweep(
    plant: Plant, amplitude: float = 4.0, period: float = 1.0, periods: int = 2, dt: float = 10e-6
) -> Sweep:
    """Sweep ``periods`` periods [s] of amplitude [rad] on the motors with the jaw clamped; the
    loop is read off the last one. ``dt`` [s] is the Euler step of the friction nodes.

    Integrated in chunks of :data:`CHUNK` steps, keeping at most :data:`MAX_SAMPLES_PER_PERIOD`
    samples of the last period, so memory does not grow with the period (the time does)."""
    if not (amplitude > 0 and period > 0 and periods >= 1 and dt > 0):
        raise ValueError(
            f"sweep needs amplitude > 0 [rad], period > 0 [s], periods ≥ 1 and dt > 0 [s], got "
            f"{amplitude!r}, {period!r}, {periods!r}, {dt!r}"
        )
    if period < MIN_STEPS_PER_PERIOD * dt:
        raise ValueError(
            f"period = {period:g} s is under {MIN_STEPS_PER_PERIOD} Euler steps of {dt:g} s: "
            f"the loop needs a period of at least {MIN_STEPS_PER_PERIOD * dt:g} s"
        )
    p, model = plant.params, plant.model()
    if plant.options.tendon_friction and not dt < 2.0 * p.node_time:
        raise ValueError(f"dt = {dt:g} s: the node's explicit Euler needs dt < 2·node_time = {2 * p.node_time:g} s")
    eq = equilibrium(p, 0.0, options=plant.options)
    names = model.state_names
    i1, i2 = model.index("theta_m1"), model.index("theta_m2")
    n = int(round(periods * period / dt))
    per_period = int(round(period / dt))
    stride = max(1, -(-per_period // MAX_SAMPLES_PER_PERIOD))  # ceil: at most that many samples
    first = n - per_period  # the last period's first step (0-based)
    keep = np.arange(first + (-first) % stride, n, stride)  # the steps whose samples are kept
    t = dt * (keep + 1)
    offset = amplitude * np.sin(2.0 * np.pi * t / period)
    # the clamped state: rest values, motor angles prescribed, jaw held at θ_g = 0
    x0 = np.array(eq.x, dtype=float)
    x0[[model.index(k) for k in names if k.startswith("omega_")]] = 0.0
    nodes = [model.index(k) for k in ("q_1", "q_2") if k in names]
    xs = ca.SX.sym("x", model.nx)
    th = ca.SX.sym("th")
    x_at = ca.vertcat(*(xs[k] + th if k in (i1, i2) else xs[k] for k in range(model.nx)))
    if nodes:  # Euler on the nodes' own rows of the model's ODE; the rest of x is held
        xdot = model.ode(x_at, eq.u)
        q = ca.SX.sym("q", len(nodes))
        x_q = ca.vertcat(*(q[nodes.index(k)] if k in nodes else x_at[k] for k in range(model.nx)))
        xdot_q = ca.substitute(
            xdot, xs, ca.vertcat(*(q[nodes.index(k)] if k in nodes else xs[k] for k in range(model.nx)))
        )
        step = ca.Function("node_step", [q, th, xs], [q + dt * ca.vertcat(*(xdot_q[k] for k in nodes))])
        F = ca.Function("force", [q, th, xs], [model.outputs(x_q)[2]])
        chunks = {m: step.mapaccum(m) for m in {min(CHUNK, n), n % CHUNK} if m}
        qk, kept = np.asarray(x0[nodes], dtype=float), []
        for start in range(0, n, CHUNK):
            m = min(CHUNK, n - start)
            drive = amplitude * np.sin(2.0 * np.pi * dt * np.arange(start + 1, start + m + 1) / period)
            Q = np.asarray(chunks[m](qk, drive, x0), dtype=float).reshape(len(nodes), m)
            qk = Q[:, -1]
            mine = keep[(keep >= start) & (keep < start + m)] - start
            kept.append(Q[:, mine])
        Qk = np.concatenate(kept, axis=1)
        force = np.asarray(F.map(len(keep))(Qk, offset, x0), dtype=float).ravel()
    else:
        F = ca.Function("force", [th, xs], [model.outputs(x_at)[2]])
        force = np.asarray(F.map(len(keep))(offset, x0), dtype=float).ravel()
    theta = offset
    rising = np.cos(2.0 * np.pi * t / period) > 0
    up = _crossing(theta[rising], force[rising], p.F_ref)
    down = _crossing(theta[~rising], force[~rising], p.F_ref)
    width_th = abs(up - down)
    k_p = p.k_w / p.node_split if plant.options.tendon_friction else p.k_w
    loop = k_p * p.r_s / p.gear_ratio * width_th
    centre_up = float(np.interp(0.0, np.sort(theta[rising]), force[rising][np.argsort(theta[rising])]))
    centre_dn = float(np.interp(0.0, np.sort(theta[~rising]), force[~rising][np.argsort(theta[~rising])]))
    T = p.F_ref * p.r_tip / p.r_p
    mu_phi = p.mu_phi if plant.options.tendon_friction else 0.0
    return Sweep(
        motor_angle=theta,
        force=force,
        rising=rising,
        loop_width_N=float(loop),
        backlash_motor_rad=float(width_th),
        backlash_jaw_rad=float(loop / (k_p * p.r_p)),
        force_width_N=centre_dn - centre_up,
        expected_loop_width_N=float(2 * T * np.sinh(mu_phi)),
        tension_N=float(T),
        mu_phi=float(mu_phi),
    )


__all__ = ["Sweep", "clamped_sweep"]
