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

Transmission realism (realism reference §2–3), structural options that are all off by default
(the paper's model, as above): ``tendon_slack`` (F_si = max(0, T0 + k_w·Δℓ_i)),
``tendon_friction`` (a massless capstan friction node per tendon, states q_1, q_2 [m]:
T_p,i = max(0, T0 + k_p·(u_i − q_i)) loads motor i, T_d,i = max(0, T0 + k_d·(q_i − y_i))
acts on the jaw and sets F_g, q̇_i = [(T_p − E·T_d)⁺ − (T_d − E·T_p)⁺]/b, E = e^(μΦ)),
``asymmetry`` (per-side k_w, r_s, k_v, R) and ``gearbox="directional"`` (η forward, η_b
back-driven). The tensions they make nonlinear are symbols T of A·z = b, substituted
afterwards, so the Euler substep stays affine in (x, v, φ) with φ extended by T, the
gearbox's sign(ω)·|T| and the nodes' drives D = b·q̇ (:mod:`model.symbolic.coefficients` folds the same form).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, NamedTuple

import casadi as ca
import numpy as np

from ..names import (
    CURRENT_FILTER_STATES,
    DISTAL,
    FRICTION_NODE_STATES,
    INPUTS,
    MEASUREMENTS,
    OUTPUT,
    OUTPUTS,
    STATES,
    Signal,
)
from ..params import GraspParams

FrictionLaw = Literal["sign", "stick-slip", "viscous", "tanh"]
FRICTION_LAWS: tuple[str, ...] = ("sign", "stick-slip", "viscous", "tanh")
GearboxLaw = Literal["symmetric", "directional"]
GEARBOX_LAWS: tuple[str, ...] = ("symmetric", "directional")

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
    tendon_slack: bool = False
    """Tendons cannot push: F_si = max(0, T0 + k_w·Δℓ_i), T0 the pre-tension
    (``GraspParams.T0``). Off: the paper's linear springs F_si = k_w·Δℓ_i (T0 unused)."""
    tendon_friction: bool = False
    """Tendon-path friction, one massless friction node per tendon (realism reference §2): adds the
    states q_1, q_2 [m]; tendon i is a proximal segment k_p = k_w/s to the motor and a
    distal one k_d = k_w/(1 − s) to the jaw, with the capstan stick band e^(±μΦ) on
    T_p/T_d. Includes slack and the pre-tension T0 (both tensions are max(0, ·))."""
    asymmetry: bool = False
    """Per-side values of k_w, r_s, k_v (= k_t) and R: side 1 ×(1 + δ), side 2 ×(1 − δ), δ from
    ``GraspParams.asym_*``. Off: both sides equal (the asym_* fields unused)."""
    gearbox: GearboxLaw = "symmetric"
    """"symmetric" (the paper): the tendon load reaches the motor divided by η in both power
    directions; "directional": divided by η while the motor drives the tendon, multiplied by
    η_b (``GraspParams.eta_b``) while the tendon back-drives the motor. Dividing in both
    directions returns more power to the motor than the tendon gives: not passive."""

    def __post_init__(self) -> None:
        if self.friction not in FRICTION_LAWS:
            raise ValueError(f"friction law must be one of {FRICTION_LAWS}, got {self.friction!r}")
        if not self.stick_time > 0:
            raise ValueError(f"stick_time must be > 0 [s], got {self.stick_time!r}")
        if not self.smoothing > 0:
            raise ValueError(f"smoothing must be > 0 [rad/s], got {self.smoothing!r}")
        if self.current_filter is not None and not (
            np.isfinite(self.current_filter) and self.current_filter > DT_SUBSTEP
        ):
            raise ValueError(
                f"current_filter must be None or a time constant > {DT_SUBSTEP:g} s (the Euler "
                f"substep) [s], got {self.current_filter!r}"
            )
        for name in ("tendon_slack", "tendon_friction", "asymmetry"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.gearbox not in GEARBOX_LAWS:
            raise ValueError(f"gearbox must be one of {GEARBOX_LAWS}, got {self.gearbox!r}")

    @property
    def nonlinear_tensions(self) -> bool:
        """Whether the tendon tensions are max(0, ·) of the positions (slack, friction nodes)."""
        return self.tendon_slack or self.tendon_friction

    def key(self) -> str:
        base = f"{self.friction}-{self.stick_time!r}-{self.smoothing!r}"
        base = base if self.current_filter is None else f"{base}-if{self.current_filter!r}"
        # the realism options add to the key only when on: the paper's key (and cache) is unchanged
        extra = "".join(
            tag
            for on, tag in (
                (self.tendon_slack, "-slack"),
                (self.tendon_friction, "-node"),
                (self.asymmetry, "-asym"),
                (self.gearbox != "symmetric", "-gear"),
            )
            if on
        )
        return base + extra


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
        self.states: tuple[Signal, ...] = (
            STATES
            + (CURRENT_FILTER_STATES if self.options.current_filter else ())
            + (FRICTION_NODE_STATES if self.options.tendon_friction else ())
        )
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
        ex = eqs.extra
        self.A = ca.DM(eqs.A_rows)
        self.inertias, self.velocities = ca.DM(eqs.inertias), eqs.velocities
        z_of, xdot_of = eqs.z_of, eqs.xdot_of
        # The nonlinear tensions (slack, friction nodes) as functions of x; ``close`` puts them in.
        T_of_x = ca.fmax(0, ex.T_pre) if ex.clip else ex.T_pre
        close = _closure(ex, T_of_x, ex.node_E)
        scale, shape, tau_f = _friction(
            self.options,
            eqs,
            tau_sym,
            lambda e: _fold_affine(e, ca.vertcat(self.x, ex.syms), "stick-slip friction"),
            lambda e: e,
        )
        shape, tau_f = close(shape), close(tau_f)
        self.friction_torque = tau_f
        subs = lambda e: close(ca.substitute(ca.substitute(e, tau_sym, tau_f), v_sym, v))  # noqa: E731
        self.z = subs(z_of)
        self.xdot = subs(xdot_of)
        self.y = self.z[3:6]  # [F_s1, F_s2, F_g], the last three unknowns of A·z = b
        self.named_outputs = dict(zip((s.name for s in OUTPUTS), ca.vertsplit(self.y)))

        self.ode = ca.Function("grasp_ode", [self.x, self.u], [self.xdot], ["x", "u"], ["xdot"])
        # The same ODE with the voltage already applied (no saturation): what to solve for a
        # voltage, e.g. at equilibrium, where a saturated input would make the Jacobian singular.
        self.ode_applied = ca.Function(
            "grasp_ode_applied", [self.x, v_sym], [close(ca.substitute(xdot_of, tau_sym, tau_f))], ["x", "v"], ["xdot"]
        )
        # The tendon tensions by segment, (T_p1, T_p2, T_d1, T_d2) with friction nodes, else
        # (F_s1, F_s2) [N]: what loads the motors, the jaw and (with nodes) each node.
        self.tension_names: tuple[str, ...] = ex.T_names or ("F_s1", "F_s2")
        self.algebraic = ca.Function("grasp_z", [self.x, self.u], [self.z], ["x", "u"], ["z"])
        # F_s and F_g depend on positions alone (rows 4–6 of A·z = b hold no accelerations).
        y_of_x = ca.substitute(self.y, self.u, ca.SX.zeros(self.nu))
        if ca.depends_on(y_of_x, self.velocities):
            raise AssertionError("tendon forces must not depend on velocities")
        self.outputs = ca.Function("grasp_outputs", [self.x], [y_of_x], ["x"], ["y"])
        self.grasp_force_fn = ca.Function("grasp_force", [self.x], [y_of_x[OUTPUT["F_g"]]], ["x"], ["F_g"])
        self.tensions = ca.Function("grasp_tensions", [self.x], [T_of_x if ex.T.numel() else y_of_x[:2]], ["x"], ["T"])
        # Euler substep x + Δt·f, written as M·x + N·v + G·τ_f with the constant matrices
        # evaluated once (exact: the map is affine in x, v, τ_f); the tests hold it against
        # x + Δt·ode(x, u). The C and Numba kernels are emitted from the same form with the
        # parameter-dependent entries as runtime data (model/symbolic/coefficients.py).
        # ``saturate`` runs once per control step, ``substep_saturated`` in the inner loop.
        shape_sym = ca.SX.sym("phi", 3)
        euler = ca.substitute(self.x + DT_SUBSTEP * xdot_of, tau_sym, scale * shape_sym)
        # the nonlinear transmission terms (tensions, gearbox direction, node rates) are more
        # entries of φ: the substep stays affine in them, they are computed before it
        # Two association orders of the same sums: a balanced tree (short dependency chain,
        # for one trajectory, which is latency-bound) and a running sum (FMA chains, fewest
        # operations, for a vectorised batch, which is throughput-bound).
        affine_in = ca.vertcat(self.x, v_sym, shape_sym, ex.syms)
        self.saturate = ca.Function("grasp_saturate", [self.u], [v], ["u"], ["v"])
        for attr, tree in (("substep_saturated", True), ("substep_saturated_serial", False)):
            folded = _fold_affine(euler, affine_in, "Euler substep", tree=tree)
            setattr(
                self,
                attr,
                ca.Function(
                    attr, [self.x, v_sym], [close(ca.substitute(folded, shape_sym, shape))], ["x", "v"], ["x_next"]
                ),
            )
        self.substep = ca.Function(
            "grasp_substep", [self.x, self.u], [self.substep_saturated(self.x, v)], ["x", "u"], ["x_next"]
        )
        self.substep_direct = ca.Function(
            "grasp_substep_direct", [self.x, self.u], [self.x + DT_SUBSTEP * self.xdot], ["x", "u"], ["x_next"]
        )

        # Measurement map y = h(x): the one place every consumer (sensors, estimators, the env's
        # observation) reads measurements from. The current channels read the sensor filter's
        # states when the model has them.
        filt = self.options.current_filter is not None
        channel = {
            "theta_m1": th_m1,
            "theta_m2": th_m2,
            "omega_m1": w_m1,
            "omega_m2": w_m2,
            "I_1": named["I_f1"] if filt else i1,
            "I_2": named["I_f2"] if filt else i2,
            "theta_g": th_g,
            "omega_g": w_g,
            "F_g": y_of_x[OUTPUT["F_g"]],
        }
        self.measurements: tuple[Signal, ...] = MEASUREMENTS
        self.measurement_names: tuple[str, ...] = tuple(m.name for m in MEASUREMENTS)
        h = ca.vertcat(*(channel[n] for n in self.measurement_names))
        self.measure = ca.Function("grasp_measure", [self.x], [h], ["x"], ["y"])
        # h is linear here (F_g is linear in the positions): y = C_y·x, evaluated in NumPy at
        # ~1 µs a step where a CasADi call costs ~10 µs. Refused (None) if an option makes it nonlinear.
        jac_h = ca.jacobian(h, self.x)
        self.measure_matrix: np.ndarray | None = (
            None
            if ca.depends_on(jac_h, self.x) or ca.depends_on(ca.substitute(h, self.x, ca.SX.zeros(self.nx)), self.x)
            else np.array(ca.evalf(jac_h))
        )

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
        parameters for this structure (:mod:`model.symbolic.coefficients`; no compile)."""
        from .coefficients import kernel_coefficients  # noqa: PLC0415 (it imports this module: a cycle)

        return kernel_coefficients(self.params, self.options)

    @cached_property
    def control_step(self) -> ca.Function:
        """One control period in the CasADi VM: SUBSTEPS Euler substeps, u held (the slow reference)."""
        folded = self.substep_direct.fold(SUBSTEPS)
        x = ca.MX.sym("x", self.nx)
        u = ca.MX.sym("u", self.nu)
        return ca.Function("grasp_control_step", [x, u], [folded(x, ca.repmat(u, 1, SUBSTEPS))], ["x", "u"], ["x_next"])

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
    """z = A⁻¹·b(x, τ_f, T, g), τ_f, T and g symbols."""
    xdot_of: ca.SX
    """ẋ(x, v, τ_f, T, g, q̇), v the applied (saturated) voltage and the rest symbols."""
    extra: _Extra
    """The nonlinear transmission terms: their symbols and what each stands for."""


class _Extra(NamedTuple):
    """Symbols of the transmission's nonlinear terms (empty for the paper's model) and the
    expressions they stand for; the numeric model substitutes them, the kernels emit them
    with their own runtime coefficients (:mod:`model.symbolic.coefficients`)."""

    T: ca.SX
    """Tensions that are not linear in x (slack, friction node, directional gearbox) [N]."""
    T_names: tuple[str, ...]
    """Their names: (T_p1, T_p2, T_d1, T_d2) with friction nodes, else (F_s1, F_s2)."""
    T_pre: ca.SX
    """Each tension's argument, affine in x: T = max(0, T_pre) where ``clip``, else T_pre [N]."""
    clip: bool
    """Whether the tensions are clipped at zero (tendon slack)."""
    g: ca.SX
    """Directional gearbox: g_i = sign(ω_mi)·|T_i|, the motor-side tensions' power direction [N]."""
    g_of: ca.SX
    """g as a function of x and T."""
    qd: ca.SX
    """Friction nodes' drives D_i = (T_p − E·T_d)⁺ − (T_d − E·T_p)⁺ [N]; q̇_i = D_i/b_i (the 1/b_i
    is folded into the substep's coefficients, one multiply less on the latency chain)."""
    node_E: list
    """Friction nodes: E_i = exp(μ·Φ) [–] ..."""
    node_inv_b: list
    """... and 1/b_i [m/(N·s)]."""

    @property
    def syms(self) -> ca.SX:
        return ca.vertcat(self.T, self.g, self.qd)

    def names(self) -> list[str]:
        return (
            list(self.T_names)
            + [f"g {i}" for i in (1, 2)][: self.g.numel()]
            + [f"node drive {i}" for i in (1, 2)][: self.qd.numel()]
        )


def node_drive(T_p, T_d, E):
    """Friction node drive D = (T_p − E·T_d)⁺ − (T_d − E·T_p)⁺ [N] (realism reference §2): zero while
    e^(−μΦ) ≤ T_d/T_p ≤ e^(μΦ) (stick); its sign is that of T_p − T_d, so (T_p − T_d)·D ≥ 0."""
    return ca.fmax(0, T_p - E * T_d) - ca.fmax(0, T_d - E * T_p)


def node_rate(T_p, T_d, E, inv_b):
    """Friction node velocity q̇ = D/b [m/s], D = :func:`node_drive`."""
    return node_drive(T_p, T_d, E) * inv_b


def _extra_sizes(options: ModelOptions) -> tuple[int, int, int]:
    n_T = 4 if options.tendon_friction else (2 if options.tendon_slack or options.gearbox != "symmetric" else 0)
    return n_T, 2 if options.gearbox != "symmetric" else 0, 2 if options.tendon_friction else 0


def _extra_symbols(options: ModelOptions) -> tuple[ca.SX, ca.SX, ca.SX]:
    n_T, n_g, n_q = _extra_sizes(options)
    return ca.SX.sym("T", n_T), ca.SX.sym("g", n_g), ca.SX.sym("qd", n_q)


def _equations(
    p: Any,
    x: ca.SX,
    v: ca.SX,
    tau: ca.SX,
    state_names: tuple[str, ...],
    options: ModelOptions,
    extra: tuple[ca.SX, ca.SX, ca.SX] | None = None,
) -> _Equations:
    """The coupled form A·z = b(x, τ_f) and the electrical rows, written once.

    ``p`` is a :class:`GraspParams` (numbers: the model's constants are folded) or an object
    with the same attributes as CasADi symbols (the kernels' runtime coefficients,
    :mod:`model.symbolic.coefficients`); both take the same lines below. The states of ``x`` are
    addressed by ``state_names`` (options may add states: the current sensors' filter, the
    friction nodes). ``extra`` holds the symbols (T, g, q̇) of :func:`_extra_symbols`.

    With the transmission options the tendon rows change (realism reference §2–3): tension i is
    T_i = max(0, T0 + k_w,i·Δℓ_i) (slack), or with a friction node at q_i the proximal
    T_p,i = max(0, T0 + k_p,i·(u_i − q_i)) loads motor i and the distal
    T_d,i = max(0, T0 + k_d,i·(q_i − y_i)) acts on the jaw and sets F_g, u_i = r_s,i·θ_mi/τ,
    y_1 = −y_2 = r_p·θ_g; the motor's load is r_s,i/τ·T/η, or with the directional gearbox
    r_s,i/τ·(a·T + b·sign(ω_mi)·|T|), a, b = (1/η ± η_b)/2 (1/η driving, η_b back-driven).
    """
    T, g, qd = extra if extra is not None else _extra_symbols(options)
    named = dict(zip(state_names, ca.vertsplit(x)))
    th_m1, th_m2, th_g = named["theta_m1"], named["theta_m2"], named["theta_g"]
    w_m1, w_m2, w_g, i1, i2 = named["omega_m1"], named["omega_m2"], named["omega_g"], named["I_1"], named["I_2"]

    def sides(value, dev):  # per-side values: the same object on both sides unless asymmetric
        return (value * (1 + dev), value * (1 - dev)) if options.asymmetry else (value, value)

    k_w1, k_w2 = sides(p.k_w, p.asym_k_w)
    r_s1, r_s2 = sides(p.r_s, p.asym_r_s)
    k_t1, k_t2 = sides(p.k_t, p.asym_k_v)
    k_v1, k_v2 = sides(p.k_v, p.asym_k_v)
    R_1, R_2 = sides(p.R, p.asym_R)
    g_F = p.r_p / (2.0 * p.r_tip)
    dl1 = r_s1 * th_m1 / p.gear_ratio - p.r_p * th_g
    dl2 = r_s2 * th_m2 / p.gear_ratio + p.r_p * th_g
    E_node, inv_b = [], []
    if T.numel() == 0:  # the paper's linear tendons; A·z = b, z = [dω_g, dω_m1, dω_m2, F_s1, F_s2, F_g]
        c_s1, c_s2 = r_s1 / (p.gear_ratio * p.eta), r_s2 / (p.gear_ratio * p.eta)
        A_rows = [
            [p.J_G, 0, 0, -p.r_p, p.r_p, 0],
            [0, p.J_m, 0, c_s1, 0, 0],
            [0, 0, p.J_m, 0, c_s2, 0],
            [0, 0, 0, 1, 0, 0],
            [0, 0, 0, 0, 1, 0],
            [0, 0, 0, -g_F, -g_F, 1],
        ]
        b = ca.vertcat(
            -p.b_g * w_g - tau[0],
            k_t1 * i1 - p.b_m * w_m1 - tau[1],
            k_t2 * i2 - p.b_m * w_m2 - tau[2],
            k_w1 * dl1,
            k_w2 * dl2,
            0,
        )
        T_names, T_pre, g_of = (), ca.SX(0, 1), ca.SX(0, 1)
    else:  # tensions are symbols T (clipped, or loading a directional gearbox): the motors' load goes to b
        T0 = p.T0 if options.nonlinear_tensions else 0.0
        if options.tendon_friction:
            s_ = p.node_split
            q1, q2 = named["q_1"], named["q_2"]
            k_p, k_d = (k_w1 / s_, k_w2 / s_), (k_w1 / (1 - s_), k_w2 / (1 - s_))
            u1, u2 = r_s1 * th_m1 / p.gear_ratio, r_s2 * th_m2 / p.gear_ratio
            y1, y2 = p.r_p * th_g, -p.r_p * th_g
            T_names = ("T_p1", "T_p2", "T_d1", "T_d2")
            T_pre = ca.vertcat(
                T0 + k_p[0] * (u1 - q1), T0 + k_p[1] * (u2 - q2), T0 + k_d[0] * (q1 - y1), T0 + k_d[1] * (q2 - y2)
            )
            T_motor, T_jaw = (T[0], T[1]), (T[2], T[3])
            E = ca.exp(p.mu_t * p.wrap_angle)
            E_node = [E, E]
            inv_b = [1.0 / (p.node_time * (k_p[i] + E * k_d[i])) for i in range(2)]
        else:
            T_names = ("F_s1", "F_s2")
            T_pre = ca.vertcat(T0 + k_w1 * dl1, T0 + k_w2 * dl2)
            T_motor = T_jaw = (T[0], T[1])
        if options.gearbox == "symmetric":
            load = [r_s1 / (p.gear_ratio * p.eta) * T_motor[0], r_s2 / (p.gear_ratio * p.eta) * T_motor[1]]
            g_of = ca.SX(0, 1)
        else:
            fwd, back = 1.0 / p.eta, p.eta_b
            a_, b_ = 0.5 * (fwd + back), 0.5 * (fwd - back)
            load = [
                r_s1 / p.gear_ratio * (a_ * T_motor[0] + b_ * g[0]),
                r_s2 / p.gear_ratio * (a_ * T_motor[1] + b_ * g[1]),
            ]
            g_of = ca.vertcat(ca.sign(w_m1) * ca.fabs(T_motor[0]), ca.sign(w_m2) * ca.fabs(T_motor[1]))
        A_rows = [
            [p.J_G, 0, 0, -p.r_p, p.r_p, 0],
            [0, p.J_m, 0, 0, 0, 0],
            [0, 0, p.J_m, 0, 0, 0],
            [0, 0, 0, 1, 0, 0],
            [0, 0, 0, 0, 1, 0],
            [0, 0, 0, -g_F, -g_F, 1],
        ]
        b = ca.vertcat(
            -p.b_g * w_g - tau[0],
            k_t1 * i1 - p.b_m * w_m1 - tau[1] - load[0],
            k_t2 * i2 - p.b_m * w_m2 - tau[2] - load[1],
            T_jaw[0],
            T_jaw[1],
            0,
        )
    if isinstance(p, GraspParams):
        A_sx = ca.sparsify(ca.SX(ca.DM(A_rows)))
    else:  # symbolic entries; the zeros stay structural zeros
        A_sx = ca.sparsify(ca.blockcat([[ca.SX(e) for e in row] for row in A_rows]))
    # The model is affine in (x, v, τ_f, T, g, q̇): written with the friction torque and the
    # nonlinear terms as symbols, the friction law and the tensions are substituted afterwards.
    z_of = ca.simplify(ca.solve(A_sx, b))
    rates = {
        "theta_m1": w_m1,
        "omega_m1": z_of[1],
        "theta_m2": w_m2,
        "omega_m2": z_of[2],
        "theta_g": w_g,
        "omega_g": z_of[0],
        "I_1": (v[0] - k_v1 * w_m1 - R_1 * i1) / p.L,
        "I_2": (v[1] - k_v2 * w_m2 - R_2 * i2) / p.L,
    }
    if options.current_filter is not None:  # structural option; τ_f is a number in either form
        tf = options.current_filter
        rates |= {"I_f1": (i1 - named["I_f1"]) / tf, "I_f2": (i2 - named["I_f2"]) / tf}
    if options.tendon_friction:
        rates |= {"q_1": qd[0] * inv_b[0], "q_2": qd[1] * inv_b[1]}
    xdot_of = ca.vertcat(*(rates[n] for n in state_names))
    extra_ = _Extra(T, T_names, T_pre, options.nonlinear_tensions, g, g_of, qd, E_node, inv_b)
    return _Equations(
        A_rows,
        [p.J_G, p.J_m, p.J_m],
        [p.tau_c_g, p.tau_c_m, p.tau_c_m],
        ca.vertcat(w_g, w_m1, w_m2),
        z_of,
        xdot_of,
        extra_,
    )


def _closure(extra: _Extra, T_value: ca.SX, E: list):
    """Substitutes the nonlinear terms of ``extra``: the node drives and g as functions of T,
    then T by ``T_value`` (an expression of x); E as numbers or runtime coefficients."""
    T = extra.T
    inner_syms, inner = [], []
    if extra.g.numel():
        inner_syms.append(extra.g)
        inner.append(extra.g_of)
    if extra.qd.numel():
        inner_syms.append(extra.qd)
        inner.append(ca.vertcat(*(node_drive(T[i], T[2 + i], E[i]) for i in range(2))))

    def close(e: ca.SX) -> ca.SX:
        if T.numel() == 0:
            return e
        if inner_syms:
            e = ca.substitute(e, ca.vertcat(*inner_syms), ca.vertcat(*inner))
        return ca.substitute(e, T, T_value)

    return close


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
    where a velocity chatters around zero (model reference §3).
    """
    motor, jaw = params.tau_c_m * DT_SUBSTEP / params.J_m, params.tau_c_g * DT_SUBSTEP / params.J_G
    per_name = {"omega_m1": motor, "omega_m2": motor, "omega_g": jaw}
    return np.array([per_name.get(n, 0.0) for n in states])


__all__ = [
    "DT_SUBSTEP",
    "FRICTION_LAWS",
    "GEARBOX_LAWS",
    "OUTPUTS",
    "SUBSTEPS",
    "T_CONTROL",
    "FrictionLaw",
    "GearboxLaw",
    "GraspModel",
    "ModelOptions",
    "coulomb_quanta",
    "node_drive",
    "node_rate",
]
