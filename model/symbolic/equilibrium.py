"""Static equilibrium: the state and voltages that hold a grasp force at a jaw angle.

At rest (all velocities zero, sign(0) = 0) friction exerts no torque, so the holding state
solves f(x, u) = 0 with θ_g and F_g prescribed. The unknowns w = [θ_m1, θ_m2, I_1, I_2,
V_1, V_2] satisfy the five non-trivial rows of ẋ = f(x, u) = 0 (both motor accelerations,
the jaw acceleration and both current rates) and F_g(x) = F. A CasADi Newton rootfinder
solves them on the symbolic model; the model is linear at rest, so one step converges.

The same solve with the jaw sliding at ω_g (the motors at ±τ·r_p·ω_g/r_s, which keeps
θ_m1 + θ_m2 and so F_g constant) gives the quasi-steady state of a moving jaw: zero
accelerations with viscous and Coulomb friction at those velocities. It is the
feedforward of the classical controllers (:func:`steady_motion`).

Transmission options: with friction nodes (``ModelOptions.tendon_friction``) a node at
rest can sit anywhere in its stick band (q̇ = 0 for e^(−μΦ) ≤ T_d/T_p ≤ e^(μΦ)), so its
rate row is no equation; the solve takes the symmetric state T_p = T_d instead (also for
:func:`steady_motion`, where a sliding node would carry the band's difference: there it is
the friction-free feedforward). Slack and the pre-tension T0 move the motor angles; the
directional gearbox at rest (sign(0) = 0) transmits with the mean factor (1/η + η_b)/2.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from ..names import OUTPUT, STATE_NAMES
from ..params import GraspParams
from .dynamics import GraspModel, ModelOptions


class NoEquilibrium(ValueError):
    """No state holds the force at the jaw angle (and velocity) within the voltage limit.

    The holding voltage grows with F_ref (about R·I per motor, I ∝ F_ref) and falls with
    nothing the controller can change, so a parameter set with F_ref too high for V_max (or
    V_max too low for F_ref) has no starting state: the message names both and the need.
    """


@dataclass(frozen=True)
class Equilibrium:
    x: np.ndarray
    """Holding state, in the model's state order (``state_names``) [SI units]."""
    u: np.ndarray
    """Holding voltages [V_1, V_2] [V]."""
    tensions: np.ndarray
    """Tendon tensions [F_s1, F_s2] [N]."""
    force: float
    """Grasp force F_g [N]."""
    state_names: tuple[str, ...] = STATE_NAMES
    """Names of the entries of x."""

    def __getattr__(self, name: str) -> float:
        names = object.__getattribute__(self, "state_names")
        if name in names:
            return float(self.x[names.index(name)])
        raise AttributeError(name)


# States set by the operating point rather than solved for: the jaw angle and every velocity.
# Their own rate rows are kinematic (θ̇ = ω) and hold by construction, so they are not residuals.
_KINEMATIC = {"theta_m1": "omega_m1", "theta_m2": "omega_m2", "theta_g": "omega_g"}


@lru_cache(maxsize=16)
def _model(params: GraspParams, options: ModelOptions) -> GraspModel:
    return GraspModel(params, options)


def _options(options: ModelOptions | None) -> ModelOptions:
    # At rest the friction law does not matter (sign(0) = 0, a stuck body needs no torque);
    # moving, the sign law gives the sliding friction. Other structural options are kept.
    base = options if options is not None else ModelOptions()
    return replace(base, friction="sign")


@lru_cache(maxsize=16)
def _solver(params: GraspParams, options: ModelOptions) -> tuple[ca.Function, tuple[str, ...]]:
    model = _model(params, options)
    names = model.state_names
    unknown = tuple(n for n in names if n != "theta_g" and not n.startswith("omega_"))
    w = ca.SX.sym("w", len(unknown) + model.nu)
    theta_g, force, omega_g = ca.SX.sym("theta_g"), ca.SX.sym("F"), ca.SX.sym("omega_g")
    omega_m = params.gear_ratio * params.r_p / params.r_s * omega_g
    given = {"theta_g": theta_g, "omega_g": omega_g, "omega_m1": omega_m, "omega_m2": -omega_m}
    values = given | {n: w[k] for k, n in enumerate(unknown)}
    x = ca.vertcat(*(values[n] for n in names))
    u = w[len(unknown) :]
    xdot = model.ode_applied(x, u)  # solve for the voltage itself; check V_max after
    # rows scaled to torques [N·m], voltages [V], currents [A] and force [N], so that one
    # absolute tolerance means the same everywhere (the jaw's acceleration row alone is ~1e7 rad/s²)
    p = params
    scale = {"omega_m1": p.J_m, "omega_m2": p.J_m, "omega_g": p.J_G, "I_1": p.L, "I_2": p.L}
    if options.current_filter is not None:
        scale |= {"I_f1": options.current_filter, "I_f2": options.current_filter}
    rows = [n for n in names if n not in _KINEMATIC]
    # A friction node in stick may rest anywhere in its band (q̇ = 0 there: a singular row); the
    # equilibrium takes the symmetric state T_p = T_d [N], the one a node slid into from either side
    # would leave at zero friction.
    if options.tendon_friction:
        T = model.tensions(x)
        node_row = {"q_1": T[0] - T[2], "q_2": T[1] - T[3]}
        scale |= {"q_1": 1.0, "q_2": 1.0}
    else:
        node_row = {}
    missing = set(rows) - set(scale)
    if missing:
        raise NotImplementedError(f"equilibrium: no residual scale for the state(s) {sorted(missing)}")
    residual = ca.vertcat(
        *(node_row[n] if n in node_row else scale[n] * xdot[names.index(n)] for n in rows),
        model.outputs(x)[OUTPUT["F_g"]] - force,
    )
    g = ca.Function("g", [w, ca.vertcat(theta_g, force, omega_g)], [residual])
    return ca.rootfinder("equilibrium", "newton", g, {"abstol": 1e-12, "max_iter": 20}), unknown


def equilibrium(
    params: GraspParams | None = None,
    theta_g: float = 0.0,
    force: float | None = None,
    options: ModelOptions | None = None,
) -> Equilibrium:
    """The rest state holding ``force`` [N] (default F_ref) at jaw angle ``theta_g`` [rad]."""
    return steady_motion(params, theta_g, 0.0, force, options)


def steady_motion(
    params: GraspParams | None = None,
    theta_g: float = 0.0,
    omega_g: float = 0.0,
    force: float | None = None,
    options: ModelOptions | None = None,
) -> Equilibrium:
    """Quasi-steady state holding ``force`` [N] with the jaw at ``theta_g`` [rad] sliding at
    ``omega_g`` [rad/s]: zero accelerations, friction included (``omega_g = 0`` is rest).

    ``options`` are the model's structural options (states they add are solved for too).
    """
    p = params if params is not None else GraspParams()
    opts = _options(options)
    F = p.F_ref if force is None else float(force)
    if not (np.isfinite(theta_g) and np.isfinite(F) and np.isfinite(omega_g)):
        raise ValueError(
            f"equilibrium needs finite theta_g [rad], omega_g [rad/s] and force [N], "
            f"got {theta_g!r}, {omega_g!r}, {F!r}"
        )
    solver, unknown = _solver(p, opts)
    model = _model(p, opts)
    # Initial guess from the model reference's closed form; Newton refines it on the model.
    Fs = F * p.r_tip / p.r_p
    stretch = (Fs - (p.T0 if opts.nonlinear_tensions else 0.0)) / p.k_w  # T0 only with slack / nodes
    th = p.gear_ratio / p.r_s * stretch
    dth = p.gear_ratio * p.r_p / p.r_s * theta_g
    i0 = p.r_s * Fs / (p.gear_ratio * p.eta * p.k_t)
    start = {"theta_m1": th + dth, "theta_m2": th - dth}
    if opts.tendon_friction:  # the node where both segments carry Fs: y_i + (Fs − T0)/k_d
        s_d = stretch * (1.0 - p.node_split)
        start |= {"q_1": p.r_p * theta_g + s_d, "q_2": -p.r_p * theta_g + s_d}
    guess = [start.get(n, i0) for n in unknown] + [p.R * i0, p.R * i0]
    where = f"θ_g = {theta_g:g} rad" + (f", ω_g = {omega_g:g} rad/s" if omega_g else "")
    force_name = "F_ref" if force is None else "F_g"
    try:
        w = np.asarray(solver(guess, [theta_g, F, omega_g]), dtype=float).ravel()
    except RuntimeError as exc:  # CasADi's Newton did not converge: no usable holding state
        raise NoEquilibrium(
            f"no equilibrium holds {force_name} = {F:g} N at {where} with these parameters "
            f"(the rootfinder failed: {str(exc).splitlines()[-1]})"
        ) from None
    if not np.all(np.isfinite(w)):
        raise NoEquilibrium(f"no equilibrium holds {force_name} = {F:g} N at {where}: the solve gave {w.tolist()}")
    omega_m = p.gear_ratio * p.r_p / p.r_s * omega_g
    values = {"theta_g": theta_g, "omega_g": omega_g, "omega_m1": omega_m, "omega_m2": -omega_m}
    values |= {n: w[k] for k, n in enumerate(unknown)}
    x = np.array([values[n] for n in model.state_names])
    u = w[len(unknown) :].copy()
    if np.any(np.abs(u) > p.V_max):
        hint = "" if omega_g else ": lower F_ref [N] or raise V_max [V]"
        raise NoEquilibrium(
            f"no equilibrium holds {force_name} = {F:g} N at {where} within V_max = {p.V_max:g} V "
            f"(needs {np.abs(u).max():.4g} V){hint}"
        )
    y = np.asarray(model.outputs(x), dtype=float).ravel()
    return Equilibrium(
        x=x,
        u=u,
        tensions=y[[OUTPUT["F_s1"], OUTPUT["F_s2"]]],
        force=float(y[OUTPUT["F_g"]]),
        state_names=model.state_names,
    )
