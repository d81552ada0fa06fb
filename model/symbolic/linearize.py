"""Linearisation of the symbolic model into a python-control ``StateSpace``.

The Jacobians are exact (CasADi's algorithmic differentiation of :class:`GraspModel`'s
ODE). The Coulomb terms are left out: sign() has no derivative at zero and a zero one
elsewhere, so the linear model is that of the ``"viscous"`` friction option. Outputs are
y = [F_g, θ_g] (N, rad).

What the linearisation shows (model reference §2): F_s1 + F_s2 ∝ θ_m1 + θ_m2, so the grasp
force is set by the common mode of the motor angles, and the jaw by the differential
mode; :func:`modal_split` gives that change of coordinates.

With friction nodes (``ModelOptions.tendon_friction``) the operating point has each node in
its stick band (T_p = T_d, :mod:`model.symbolic.equilibrium`), where q̇ is zero on a neighbourhood:
the nodes' rows of A are zero (two zero poles) and each tendon acts as two springs, k_p to
the motor and k_d to the jaw, anchored at a fixed node. With μΦ = 0 the operating point
sits on the band's edge, where the clip has no derivative (CasADi takes one side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import control
import numpy as np

from ..names import INPUTS
from ..params import GraspParams
from .dynamics import DT_SUBSTEP, GraspModel, ModelOptions
from .equilibrium import equilibrium

LINEAR_OUTPUTS = (("F_g", "N"), ("theta_g", "rad"))


def jacobians(model: GraspModel, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """(A, B, C, D) of ẋ = f(x, u), y = [F_g, θ_g] at (x, u), from the symbolic model."""
    A = ca.Function("A", [model.x, model.u], [ca.jacobian(model.xdot, model.x)])
    B = ca.Function("B", [model.x, model.u], [ca.jacobian(model.xdot, model.u)])
    y = ca.vertcat(model.named_outputs["F_g"], model.named["theta_g"])
    C = ca.Function("C", [model.x, model.u], [ca.jacobian(y, model.x)])
    D = ca.Function("D", [model.x, model.u], [ca.jacobian(y, model.u)])
    return tuple(np.array(F(x, u), dtype=float) for F in (A, B, C, D))


def linearize(
    params: GraspParams | None = None,
    x: np.ndarray | None = None,
    u: np.ndarray | None = None,
    theta_g: float = 0.0,
    options: ModelOptions | None = None,
) -> control.StateSpace:
    """Linear model at (x, u); by default at the equilibrium holding F_ref at ``theta_g`` [rad].

    Coulomb friction is excluded (the ``"viscous"`` model), so the result is the same on
    either side of a velocity's zero. Saturation is inactive at any |u| < V_max.
    """
    p = params if params is not None else GraspParams()
    if x is None or u is None:
        eq = equilibrium(p, theta_g=theta_g, options=options)
        x = eq.x if x is None else x
        u = eq.u if u is None else u
    model = GraspModel(p, replace(options or ModelOptions(), friction="viscous"))
    A, B, C, D = jacobians(model, np.asarray(x, float), np.asarray(u, float))
    return control.ss(
        A,
        B,
        C,
        D,
        states=list(model.state_names),
        inputs=[s.name for s in INPUTS],
        outputs=[n for n, _ in LINEAR_OUTPUTS],
        name="grasp_twin",
    )


class UnstableSubstep(ValueError):
    """The fixed 2 µs explicit-Euler substep of the simulators is unstable for a parameter set."""


def substep_stability(
    params: GraspParams | None = None, theta_g: float = 0.0, options: ModelOptions | None = None
) -> tuple[float, complex]:
    """max |1 + λ·Δt| over the linearised modes λ [1/s] at the equilibrium holding F_ref at
    ``theta_g`` [rad], with Δt the simulators' substep, and the λ that attains it.

    Explicit Euler is stable on a mode only if |1 + λ·Δt| ≤ 1: above it the simulation
    diverges within a few substeps (an inductance or inertia too small for the fixed step).
    """
    lam = np.linalg.eigvals(np.asarray(linearize(params, theta_g=theta_g, options=options).A))
    gain = np.abs(1.0 + lam * DT_SUBSTEP)
    i = int(np.argmax(gain))
    return float(gain[i]), complex(lam[i])


def check_substep_stable(
    params: GraspParams | None = None, theta_g: float = 0.0, options: ModelOptions | None = None
) -> None:
    """Raise :class:`UnstableSubstep`, naming the mode, if :func:`substep_stability` exceeds 1."""
    gain, lam = substep_stability(params, theta_g, options)
    if gain > 1.0 + 1e-9:
        raise UnstableSubstep(
            f"the {DT_SUBSTEP * 1e6:g} µs explicit-Euler plant is unstable with these parameters: the linearised "
            f"mode λ = {lam.real:.4g}{lam.imag:+.4g}j 1/s gives |1 + λ·Δt| = {gain:.3g} > 1 "
            "(an inductance L [H] or inertia [kg·m²] too small for the step?)"
        )


@dataclass(frozen=True)
class Mode:
    eigenvalue: complex
    """Pole [1/s]."""
    frequency: float
    """Natural frequency |λ| [rad/s]."""
    damping: float
    """Damping ratio −Re(λ)/|λ| (1 for a real stable pole, NaN at λ = 0) [–]."""


def modes(sys: control.StateSpace) -> list[Mode]:
    """Eigenvalues with natural frequency and damping, fastest first."""
    lam = np.linalg.eigvals(sys.A)
    lam = lam[np.argsort(-np.abs(lam), kind="stable")]
    tiny = 1e-9 * float(np.max(np.abs(lam)))  # round-off of a structural zero eigenvalue
    out = []
    for z in lam:
        z = complex(0.0) if abs(z) < tiny else z
        wn = float(abs(z))
        out.append(Mode(complex(z), wn, float(-z.real / wn) if wn > 0 else float("nan")))
    return out


def linear_summary(p: GraspParams, theta: float, x_eq: np.ndarray, u_eq: np.ndarray) -> dict[str, Any]:
    """What ``grasp linearize`` reports at the holding equilibrium ``(x_eq, u_eq)`` of jaw angle
    ``theta`` [rad]: the labelled A, B, C, D and each mode's eigenvalue [1/s], natural frequency
    [rad/s] and damping [–] (None for a real mode's NaN, which JSON cannot hold)."""
    sys = linearize(p, x_eq, u_eq)
    return {
        "theta_g": theta,
        "x_eq": x_eq,
        "u_eq": u_eq,
        "states": list(sys.state_labels),
        "inputs": list(sys.input_labels),
        "outputs": list(sys.output_labels),
        "A": sys.A,
        "B": sys.B,
        "C": sys.C,
        "D": sys.D,
        "modes": [
            {
                "eigenvalue": [m.eigenvalue.real, m.eigenvalue.imag],
                "frequency_rad_s": m.frequency,
                "damping": None if math.isnan(m.damping) else m.damping,
            }
            for m in modes(sys)
        ],
        "coulomb": "excluded (viscous friction only; sign() has no derivative)",
    }


def modal_split() -> np.ndarray:
    """T with [θ_c, θ_d] = T·[θ_m1, θ_m2]: common mode (→ F_g) and differential mode (→ θ_g)."""
    return np.array([[0.5, 0.5], [0.5, -0.5]])
