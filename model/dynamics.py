"""The physics, defined once, symbolically in CasADi.

State x = [θ_m1, ω_m1, θ_m2, ω_m2, θ_g, ω_g, I_1, I_2] (rad, rad/s, A), input u = [V_1, V_2]
(V). The mechanics is the paper's coupled form A·z = b(x, u) with

    z = [dω_g/dt, dω_m1/dt, dω_m2/dt, F_s1, F_s2, F_g]       (rad/s², rad/s², rad/s², N, N, N)

    J_G·dω_g/dt − r_p·F_s1 + r_p·F_s2        = −b_g·ω_g − τ_f,g
    J_m·dω_mi/dt + r_s/(τ·η)·F_si            = k_t·I_i − b_m·ω_mi − τ_f,mi      (i = 1, 2)
    F_s1                                     = k_w·(r_s·θ_m1/τ − r_p·θ_g)
    F_s2                                     = k_w·(r_s·θ_m2/τ + r_p·θ_g)
    F_g − r_p/(2·r_tip)·(F_s1 + F_s2)        = 0

and the electrical rows L·dI_i/dt = sat(V_i) − k_v·ω_mi − R·I_i, sat(V) = clip(V, ±V_max).
A is constant and invertible (index 1), so z = A⁻¹·b(x, u) and ẋ = f(x, u) is an ODE.

Friction laws (:class:`ModelOptions.friction`), for each Coulomb torque τ_f:

* ``"sign"`` (default, the paper): τ_f = τ_c·sign(ω), sign(0) = 0.
* ``"stick-slip"``: τ_f = clip(τ_ext + J·ω/t_s, ±τ_c), where τ_ext is the rest of the
  torque on that inertia (its acceleration with τ_f = 0, times J). Where the clip is
  inactive the velocity decays as ω/t_s, so with t_s equal to the Euler substep the body
  stops exactly and stays stuck while |τ_ext| ≤ τ_c (Karnopp-style stiction, no chatter);
  where it is active it equals τ_c·sign(τ_ext + J·ω/t_s), i.e. the sign law whenever the
  velocity does not reach zero within t_s.
* ``"viscous"``: Coulomb terms left out (used for linearisation, where sign() has no
  derivative).
* ``"tanh"``: τ_f = τ_c·tanh(ω/ε), a smooth law whose derivative sees that friction
  resists a start from rest; used for the gradient MPC's sensitivities, too stiff to
  simulate with the 2 µs explicit step (see ``ModelOptions.smoothing``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, NamedTuple

import casadi as ca
import numpy as np

from .names import CURRENT_FILTER_STATES, DISTAL, INPUTS, MEASUREMENTS, OUTPUT, OUTPUTS, STATES, Signal
from .params import GraspParams

FrictionLaw = Literal["sign", "stick-slip", "viscous", "tanh"]
FRICTION_LAWS: tuple[str, ...] = ("sign", "stick-slip", "viscous", "tanh")

#: Reference plant: explicit Euler substep [s] and substeps per control step (1 kHz).
DT_SUBSTEP = 2e-6
SUBSTEPS = 500
T_CONTROL = DT_SUBSTEP * SUBSTEPS


@dataclass(frozen=True)
class ModelOptions:
    """Structural options of the model (what equations, not which numbers)."""

    friction: FrictionLaw = "sign"
    """Coulomb friction law: "sign" (the paper), "stick-slip" or "viscous" (no Coulomb)."""
    stick_time: float = DT_SUBSTEP
    """Stick-slip law only: time constant t_s in which a sticking velocity is stopped [s]."""
    current_filter: float | None = None
    """Time constant τ_f of the current sensors' first-order low-pass filter [s], or None for
    none. When set, the model gains the states I_f1, I_f2 (dI_f/dt = (I − I_f)/τ_f) and the
    current channels of the measurement read them instead of I. It must exceed the Euler
    substep, which it would otherwise make unstable."""
    smoothing: float = 0.1
    """tanh law only: velocity ε of τ_c·tanh(ω/ε) [rad/s]. It adds a stiffness τ_c/(ε·J)
    (1.4e6 1/s on the jaw at the defaults), too stiff for the 2 µs explicit plant: the
    law is for derivatives (the gradient MPC's sensitivities), not for simulation."""

    def __post_init__(self) -> None:
        if self.friction not in FRICTION_LAWS:
            raise ValueError(f"friction law must be one of {FRICTION_LAWS}, got {self.friction!r}")
        if not self.stick_time > 0:
            raise ValueError(f"stick_time must be > 0 [s], got {self.stick_time!r}")
        if not self.smoothing > 0:
            raise ValueError(f"smoothing must be > 0 [rad/s], got {self.smoothing!r}")
        if self.current_filter is not None and not (np.isfinite(self.current_filter)
                                                    and self.current_filter > DT_SUBSTEP):
            raise ValueError(f"current_filter must be None or a time constant > {DT_SUBSTEP:g} s (the Euler "
                             f"substep) [s], got {self.current_filter!r}")

    def key(self) -> str:
        base = f"{self.friction}-{self.stick_time!r}-{self.smoothing!r}"
        return base if self.current_filter is None else f"{base}-if{self.current_filter!r}"


class GraspModel:
    """The symbolic model: CasADi expressions and Functions derived from one definition.

    Attributes are CasADi ``SX`` symbols/expressions; Functions:
    ``ode(x, u) -> ẋ``, ``algebraic(x, u) -> z``, ``outputs(x) -> [F_s1, F_s2, F_g]``,
    ``substep(x, u) -> x + Δt·f(x, u)``.
    """

    def __init__(self, params: GraspParams | None = None, options: ModelOptions | None = None) -> None:
        self.params = params if params is not None else GraspParams()
        self.options = options if options is not None else ModelOptions()
        p = self.params
        #: The model's states, inputs and outputs, in vector order (options may add states:
        #: address them by name through :meth:`index`, never by position).
        self.states: tuple[Signal, ...] = STATES + (CURRENT_FILTER_STATES if self.options.current_filter else ())
        self.inputs: tuple[Signal, ...] = INPUTS
        self.state_names: tuple[str, ...] = tuple(s.name for s in self.states)
        self.nx, self.nu = len(self.states), len(self.inputs)
        self.x = ca.SX.sym("x", self.nx)
        self.u = ca.SX.sym("u", self.nu)
        self.named = dict(zip(self.state_names, ca.vertsplit(self.x)))
        named = self.named
        th_m1, th_m2, th_g = named["theta_m1"], named["theta_m2"], named["theta_g"]
        w_m1, w_m2, w_g, i1, i2 = named["omega_m1"], named["omega_m2"], named["omega_g"], named["I_1"], named["I_2"]
        v = ca.fmin(ca.fmax(self.u, -p.V_max), p.V_max)  # actuator saturation (physics)
        tau_sym = ca.SX.sym("tau_f", 3)
        v_sym = ca.SX.sym("v", self.nu)
        eqs = _equations(p, self.x, v_sym, tau_sym, self.state_names, self.options)
        self.A = ca.DM(eqs.A_rows)
        self.inertias, self.velocities = ca.DM(eqs.inertias), eqs.velocities
        z_of, xdot_of = eqs.z_of, eqs.xdot_of
        scale, shape, tau_f = _friction(self.options, eqs, tau_sym,
                                        lambda e: _fold_affine(e, self.x, "stick-slip friction"), lambda e: e)
        self.friction_torque = tau_f
        subs = lambda e: ca.substitute(ca.substitute(e, tau_sym, tau_f), v_sym, v)  # noqa: E731
        self.z = subs(z_of)
        self.xdot = subs(xdot_of)
        self.y = self.z[3:6]  # [F_s1, F_s2, F_g], the last three unknowns of A·z = b
        self.named_outputs = dict(zip((s.name for s in OUTPUTS), ca.vertsplit(self.y)))

        self.ode = ca.Function("grasp_ode", [self.x, self.u], [self.xdot], ["x", "u"], ["xdot"])
        # The same ODE with the voltage already applied (no saturation): what to solve for a
        # voltage, e.g. at equilibrium, where a saturated input would make the Jacobian singular.
        self.ode_applied = ca.Function("grasp_ode_applied", [self.x, v_sym],
                                       [ca.substitute(xdot_of, tau_sym, tau_f)], ["x", "v"], ["xdot"])
        self.algebraic = ca.Function("grasp_z", [self.x, self.u], [self.z], ["x", "u"], ["z"])
        # F_s and F_g depend on positions alone (rows 4–6 of A·z = b hold no accelerations).
        y_of_x = ca.substitute(self.y, self.u, ca.SX.zeros(self.nu))
        if ca.depends_on(y_of_x, self.velocities):
            raise AssertionError("tendon forces must not depend on velocities")
        self.outputs = ca.Function("grasp_outputs", [self.x], [y_of_x], ["x"], ["y"])
        self.grasp_force_fn = ca.Function("grasp_force", [self.x], [y_of_x[OUTPUT["F_g"]]], ["x"], ["F_g"])
        # Euler substep x + Δt·f, written as M·x + N·v + G·τ_f with the constant matrices
        # evaluated once (exact: the map is affine in x, v, τ_f); the tests hold it against
        # x + Δt·ode(x, u). The C and Numba kernels are emitted from the same form with the
        # parameter-dependent entries as runtime data (model/coefficients.py).
        # ``saturate`` runs once per control step, ``substep_saturated`` in the inner loop.
        shape_sym = ca.SX.sym("phi", 3)
        euler = ca.substitute(self.x + DT_SUBSTEP * xdot_of, tau_sym, scale * shape_sym)
        # Two association orders of the same sums: a balanced tree (short dependency chain,
        # for one trajectory, which is latency-bound) and a running sum (FMA chains, fewest
        # operations, for a vectorised batch, which is throughput-bound).
        affine_in = ca.vertcat(self.x, v_sym, shape_sym)
        self.saturate = ca.Function("grasp_saturate", [self.u], [v], ["u"], ["v"])
        for attr, tree in (("substep_saturated", True), ("substep_saturated_serial", False)):
            folded = _fold_affine(euler, affine_in, "Euler substep", tree=tree)
            setattr(self, attr, ca.Function(attr, [self.x, v_sym], [ca.substitute(folded, shape_sym, shape)],
                                            ["x", "v"], ["x_next"]))
        self.substep = ca.Function(
            "grasp_substep", [self.x, self.u], [self.substep_saturated(self.x, v)], ["x", "u"], ["x_next"])
        self.substep_direct = ca.Function(
            "grasp_substep_direct", [self.x, self.u], [self.x + DT_SUBSTEP * self.xdot], ["x", "u"], ["x_next"])

        # Measurement map y = h(x): the one place every consumer (sensors, estimators, the env's
        # observation) reads measurements from. The current channels read the sensor filter's
        # states when the model has them.
        filt = self.options.current_filter is not None
        channel = {
            "theta_m1": th_m1, "theta_m2": th_m2, "omega_m1": w_m1, "omega_m2": w_m2,
            "I_1": named["I_f1"] if filt else i1, "I_2": named["I_f2"] if filt else i2,
            "theta_g": th_g, "omega_g": w_g, "F_g": y_of_x[OUTPUT["F_g"]],
        }
        self.measurements: tuple[Signal, ...] = MEASUREMENTS
        self.measurement_names: tuple[str, ...] = tuple(m.name for m in MEASUREMENTS)
        h = ca.vertcat(*(channel[n] for n in self.measurement_names))
        self.measure = ca.Function("grasp_measure", [self.x], [h], ["x"], ["y"])
        # h is linear here (F_g is linear in the positions): y = C_y·x, evaluated in NumPy at
        # ~1 µs a step where a CasADi call costs ~10 µs. Refused (None) if an option makes it nonlinear.
        jac_h = ca.jacobian(h, self.x)
        self.measure_matrix: np.ndarray | None = (
            None if ca.depends_on(jac_h, self.x) or ca.depends_on(ca.substitute(h, self.x, ca.SX.zeros(self.nx)),
                                                                  self.x)
            else np.array(ca.evalf(jac_h)))

    def __reduce__(self):
        return (GraspModel, (self.params, self.options))

    def index(self, name: str) -> int:
        """Position of a state in x; KeyError naming the valid states."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise KeyError(f"unknown state {name!r}; this model's states are {', '.join(self.state_names)}") from None

    def measurement_index(self, name: str) -> int:
        """Position of a measurement channel in y = h(x); KeyError naming the valid channels."""
        try:
            return self.measurement_names.index(name)
        except ValueError:
            raise KeyError(f"unknown measurement {name!r}; channels are {', '.join(self.measurement_names)}") from None

    def is_distal(self, channel: str) -> bool:
        """Whether a measurement channel needs a sensor at the jaw (θ_g, ω_g, F_g)."""
        self.measurement_index(channel)
        return channel in DISTAL

    def coulomb_quanta(self) -> np.ndarray:
        """:func:`coulomb_quanta` in this model's state order [rad/s]."""
        return coulomb_quanta(self.params, self.state_names)

    def bounds(self) -> np.ndarray:
        """Physical plausibility bound of each state, in vector order [state units]."""
        return np.array([s.bound for s in self.states])

    def key(self) -> str:
        """Identifies the equations and numbers, for caches of derived artifacts."""
        return f"{self.params.digest()}-{self.options.key()}"

    def kernel_coefficients(self) -> np.ndarray:
        """The plant as the generated kernels take it: the coefficient vector of these
        parameters for this structure (:mod:`model.coefficients`; no compile)."""
        from .coefficients import kernel_coefficients  # built on this module

        return kernel_coefficients(self.params, self.options)

    @cached_property
    def control_step(self) -> ca.Function:
        """One control period in the CasADi VM: SUBSTEPS Euler substeps, u held (the slow reference)."""
        folded = self.substep_direct.fold(SUBSTEPS)
        x = ca.MX.sym("x", self.nx)
        u = ca.MX.sym("u", self.nu)
        return ca.Function("grasp_control_step", [x, u], [folded(x, ca.repmat(u, 1, SUBSTEPS))],
                           ["x", "u"], ["x_next"])

    def grasp_force(self, x: np.ndarray) -> float:
        """F_g at state x [N]."""
        return float(self.outputs(np.asarray(x, dtype=float))[OUTPUT["F_g"]])


class _Equations(NamedTuple):
    A_rows: list
    """A of A·z = b, row by row (numbers, or symbols of the parameters)."""
    inertias: list
    """[J_G, J_m, J_m], the inertias of the three velocities [kg·m²]."""
    tau_c: list
    """[τ_c,g, τ_c,m, τ_c,m], the Coulomb torques on them [N·m]."""
    velocities: ca.SX
    """[ω_g, ω_m1, ω_m2] as entries of x [rad/s]."""
    z_of: ca.SX
    """z = A⁻¹·b(x, τ_f), τ_f a symbol."""
    xdot_of: ca.SX
    """ẋ(x, v, τ_f), v the applied (saturated) voltage and τ_f symbols."""


def _equations(p: Any, x: ca.SX, v: ca.SX, tau: ca.SX, state_names: tuple[str, ...],
               options: ModelOptions) -> _Equations:
    """The coupled form A·z = b(x, τ_f) and the electrical rows, written once.

    ``p`` is a :class:`GraspParams` (numbers: the model's constants are folded) or an object
    with the same attributes as CasADi symbols (the kernels' runtime coefficients,
    :mod:`model.coefficients`); both take the same lines below. The states of ``x`` are
    addressed by ``state_names`` (options may add states: the current sensors' filter).
    """
    named = dict(zip(state_names, ca.vertsplit(x)))
    th_m1, th_m2, th_g = named["theta_m1"], named["theta_m2"], named["theta_g"]
    w_m1, w_m2, w_g, i1, i2 = named["omega_m1"], named["omega_m2"], named["omega_g"], named["I_1"], named["I_2"]
    c_s = p.r_s / (p.gear_ratio * p.eta)
    g = p.r_p / (2.0 * p.r_tip)
    # A·z = b, z = [dω_g, dω_m1, dω_m2, F_s1, F_s2, F_g]
    A_rows = [
        [p.J_G, 0, 0, -p.r_p, p.r_p, 0],
        [0, p.J_m, 0, c_s, 0, 0],
        [0, 0, p.J_m, 0, c_s, 0],
        [0, 0, 0, 1, 0, 0],
        [0, 0, 0, 0, 1, 0],
        [0, 0, 0, -g, -g, 1],
    ]
    b = ca.vertcat(
        -p.b_g * w_g - tau[0],
        p.k_t * i1 - p.b_m * w_m1 - tau[1],
        p.k_t * i2 - p.b_m * w_m2 - tau[2],
        p.k_w * (p.r_s * th_m1 / p.gear_ratio - p.r_p * th_g),
        p.k_w * (p.r_s * th_m2 / p.gear_ratio + p.r_p * th_g),
        0,
    )
    if isinstance(p, GraspParams):
        A_sx = ca.sparsify(ca.SX(ca.DM(A_rows)))
    else:  # symbolic entries; the zeros stay structural zeros
        A_sx = ca.sparsify(ca.blockcat([[ca.SX(e) for e in row] for row in A_rows]))
    # The model is affine in (x, v, τ_f): written with the friction torque as a symbol,
    # the friction law is substituted afterwards.
    z_of = ca.simplify(ca.solve(A_sx, b))
    rates = {
        "theta_m1": w_m1, "omega_m1": z_of[1], "theta_m2": w_m2, "omega_m2": z_of[2],
        "theta_g": w_g, "omega_g": z_of[0],
        "I_1": (v[0] - p.k_v * w_m1 - p.R * i1) / p.L,
        "I_2": (v[1] - p.k_v * w_m2 - p.R * i2) / p.L,
    }
    if options.current_filter is not None:  # structural option; τ_f is a number in either form
        tf = options.current_filter
        rates |= {"I_f1": (i1 - named["I_f1"]) / tf, "I_f2": (i2 - named["I_f2"]) / tf}
    xdot_of = ca.vertcat(*(rates[n] for n in state_names))
    return _Equations(A_rows, [p.J_G, p.J_m, p.J_m], [p.tau_c_g, p.tau_c_m, p.tau_c_m],
                      ca.vertcat(w_g, w_m1, w_m2), z_of, xdot_of)


def _friction(options: ModelOptions, eqs: _Equations, tau: ca.SX, fold, bound) -> tuple:
    """(scale, shape, τ_f) of the friction law, τ_f = scale ∘ shape(x); the scale is folded
    into the substep's constants. ``fold`` writes the stick-slip law's affine torque with
    numeric or runtime coefficients, ``bound`` its clip limits ±τ_c likewise."""
    law = options.friction
    tau_c = ca.vertcat(*eqs.tau_c)
    scale = tau_c if law in ("sign", "tanh") else ca.DM.ones(3)
    if law == "sign":
        shape = ca.sign(eqs.velocities)
        tau_f = tau_c * shape
    elif law == "tanh":
        shape = ca.tanh(eqs.velocities / options.smoothing)
        tau_f = tau_c * shape
    elif law == "viscous":
        shape = tau_f = ca.SX.zeros(3)
    else:  # stick-slip: the torque that would stop the body within t_s, at most τ_c
        inertias = ca.vertcat(*eqs.inertias)
        acc_free = ca.substitute(eqs.z_of[:3], tau, ca.SX.zeros(3))
        want = fold(inertias * acc_free + inertias * eqs.velocities / options.stick_time)
        shape = tau_f = ca.fmin(ca.fmax(want, bound(-tau_c)), bound(tau_c))
    return scale, shape, tau_f


def _fold_affine(expr: ca.SX, syms: ca.SX, what: str, tree: bool = True) -> ca.SX:
    """``expr`` rewritten as J·syms + c with J, c numeric; refuses an expression that is not affine.

    Each row is summed as a balanced tree: the same operations as a running sum, but a
    dependency chain of log2(terms) additions, which is what bounds one trajectory's speed.
    """
    jac = ca.jacobian(expr, syms)
    if ca.depends_on(jac, syms):
        raise ValueError(f"{what} is not affine in its arguments; cannot fold it")
    J = np.array(ca.evalf(jac))
    c = np.array(ca.evalf(ca.substitute(expr, syms, ca.DM.zeros(syms.shape)))).ravel()
    rows = []
    for i in range(J.shape[0]):
        terms = [syms[j] if J[i, j] == 1.0 else J[i, j] * syms[j] for j in np.flatnonzero(J[i])]
        if c[i] != 0.0:
            terms.append(ca.SX(c[i]))
        rows.append((_tree_sum(terms) if tree else _running_sum(terms)) if terms else ca.SX(0.0))
    return ca.vertcat(*rows)


def _running_sum(terms: list) -> ca.SX:
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return total


def _tree_sum(terms: list) -> ca.SX:
    while len(terms) > 1:
        terms = [terms[k] + terms[k + 1] if k + 1 < len(terms) else terms[k] for k in range(0, len(terms), 2)]
    return terms[0]


def coulomb_quanta(params: GraspParams, states: tuple[str, ...] = tuple(s.name for s in STATES)) -> np.ndarray:
    """Velocity jump of one Euler substep of Coulomb friction, τ_c·Δt/J, per state of ``states`` [rad/s].

    Zero for positions and currents; the unit two backends may legitimately differ by
    where a velocity chatters around zero (design page §3).
    """
    motor, jaw = params.tau_c_m * DT_SUBSTEP / params.J_m, params.tau_c_g * DT_SUBSTEP / params.J_G
    per_name = {"omega_m1": motor, "omega_m2": motor, "omega_g": jaw}
    return np.array([per_name.get(n, 0.0) for n in states])


__all__ = ["GraspModel", "ModelOptions", "FrictionLaw", "FRICTION_LAWS", "DT_SUBSTEP", "SUBSTEPS",
           "T_CONTROL", "coulomb_quanta", "OUTPUTS"]
