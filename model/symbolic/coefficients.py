"""The plant as data: the fast kernels' runtime coefficients, derived from the symbolic model.

The Euler substep is affine in (x, v, φ) (:mod:`model.symbolic.dynamics`):

    x⁺ = M(p)·x + N(p)·v + G(p)·φ(x) + c(p),   v = clip(u, ±V_max)

Here the model's own equations (``dynamics._equations``, the lines the numeric model is
built from) are built once per structure (:class:`ModelOptions`) with the parameters p as
CasADi symbols. Every entry of M, N, G, c that depends on p becomes one entry of a
coefficient vector, as do the stick-slip law's affine torque and clip limits ±τ_c, the
outputs' rows, ±V_max and F_ref; entries that do not depend on p (the 1 and Δt of the
position rows) stay compile-time constants. The generated kernels read the vector as
data, so a new :class:`GraspParams` costs one evaluation of :attr:`KernelForms.coefficients`
(µs), no compile.

With the transmission options (slack, friction nodes, directional gearbox) φ gains the
tensions T = max(0, T_pre(x)) (T_pre folded with runtime coefficients like the substep),
the gearbox's sign(ω)·|T| and the nodes' drives D(T) (with E = e^(μΦ) a coefficient): the
nonlinear part is emitted before the affine fold, the way the stick-slip law folds an
affine torque and then clips it.

The sparsity pattern comes from the symbolic Jacobian, so it is structural: a parameter
that happens to be zero (b_m = 0, τ_c = 0) gives a zero coefficient, never a different
pattern or a different library.
"""

from __future__ import annotations

from dataclasses import fields
from functools import cache

import casadi as ca
import numpy as np

from ..params import GraspParams
from .dynamics import (
    DT_SUBSTEP,
    GraspModel,
    ModelOptions,
    _closure,
    _equations,
    _extra_symbols,
    _friction,
    _running_sum,
    _tree_sum,
)

#: The order of :func:`params_vector` (GraspParams' fields).
PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in fields(GraspParams))


class _SymbolicParams:
    """GraspParams' fields as CasADi symbols; the derived quantities are GraspParams' own
    properties (the same code, run on symbols)."""

    def __init__(self, sym: ca.SX) -> None:
        for i, name in enumerate(PARAM_NAMES):
            setattr(self, name, sym[i])


for _name in GraspParams.DERIVED:
    setattr(_SymbolicParams, _name, getattr(GraspParams, _name))


def params_vector(params: GraspParams) -> np.ndarray:
    """The fields of ``params`` in :data:`PARAM_NAMES` order [SI units]."""
    return np.array([getattr(params, n) for n in PARAM_NAMES], dtype=float)


def _identically_zero(e: ca.SX, p: ca.SX) -> bool:
    """True for an entry that is exactly 0 at three random plants (e.g. a·b − a·b, which
    CasADi does not cancel): such an entry is zero as a function of p, a structural zero.
    A real dependence is nonzero at random parameters with probability 1, and an entry
    zero only up to round-off is kept, so this never drops a term."""
    f = ca.Function("entry", [p], [e])
    rng = np.random.default_rng(0)
    nominal = params_vector(GraspParams())
    nominal = np.where(nominal == 0.0, 0.01, nominal)  # a default of 0 (T0, asym_*) must not test as zero
    return all(float(f(nominal * rng.uniform(0.5, 1.0, nominal.size))) == 0.0 for _ in range(3))


class _Coefficients:
    """Collects the parameter-dependent entries, one symbol each (identical ones shared)."""

    def __init__(self, p: ca.SX) -> None:
        self.p = p
        self.exprs: list[ca.SX] = []
        self.syms: list[ca.SX] = []
        self.names: list[list[str]] = []  # every place each coefficient stands

    def term(self, e: ca.SX, name: str) -> ca.SX | float:
        """A float where ``e`` does not depend on p, else the coefficient symbol standing for it."""
        if not ca.depends_on(e, self.p):
            return float(ca.evalf(e))
        if _identically_zero(e, self.p):
            return 0.0
        for k, known in enumerate(self.exprs):
            if ca.is_equal(e, known, 64):
                if name not in self.names[k]:
                    self.names[k].append(name)
                return self.syms[k]
        self.exprs.append(e)
        self.syms.append(ca.SX.sym(f"c{len(self.syms)}"))
        self.names.append([name])
        return self.syms[-1]

    def vector(self, es: ca.SX, names: list[str]) -> ca.SX:
        return ca.vertcat(*[ca.SX(self.term(es[i], names[i])) for i in range(es.numel())])

    def fold(self, expr: ca.SX, syms: ca.SX, rows: list[str], cols: list[str], what: str) -> tuple[ca.SX, ca.SX]:
        """``expr`` as J·syms + c with runtime coefficients: (balanced-tree sums, running sums)."""
        jac = ca.jacobian(expr, syms)
        if ca.depends_on(jac, syms):
            raise ValueError(f"{what} is not affine in its arguments; cannot fold it")
        const = ca.substitute(expr, syms, ca.DM.zeros(syms.shape))
        sp = jac.sparsity()
        tree, serial = [], []
        for i in range(expr.numel()):
            terms = []
            for j in range(syms.numel()):
                if not sp.has_nz(i, j):
                    continue  # structural zero
                k = self.term(jac[i, j], f"{rows[i]}: d/d {cols[j]}")
                if isinstance(k, float):
                    if k != 0.0:
                        terms.append(syms[j] if k == 1.0 else k * syms[j])
                else:
                    terms.append(k * syms[j])
            k = self.term(const[i], f"{rows[i]}: offset")
            if not (isinstance(k, float) and k == 0.0):
                terms.append(ca.SX(k))
            tree.append(_tree_sum(terms) if terms else ca.SX(0.0))
            serial.append(_running_sum(terms) if terms else ca.SX(0.0))
        return ca.vertcat(*tree), ca.vertcat(*serial)


class KernelForms:
    """The kernels' CasADi Functions of one structure, with the plant as an input ``c``.

    ``coefficients(p) -> c`` (p in :data:`PARAM_NAMES` order); ``saturate(u, c) -> v``;
    ``substep(x, v, c) -> x⁺`` (balanced-tree sums, for one latency-bound trajectory) and
    ``substep_serial`` (running sums, for a throughput-bound batch); ``outputs(x, c) ->
    [F_s1, F_s2, F_g]``; ``grasp_force(x, c) -> F_g``. ``names[k]`` says what c[k] is,
    ``f_ref`` is the index of F_ref in c; ``states``, ``nx``, ``nu`` the structure's sizes.
    """

    def __init__(self, options: ModelOptions) -> None:
        self.options = options
        p_sym = ca.SX.sym("p", len(PARAM_NAMES))
        p = _SymbolicParams(p_sym)
        model = GraspModel(options=options)  # the structure's states and inputs (options may add states)
        self.states, self.nx, self.nu = model.states, model.nx, model.nu
        x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
        v_sym, tau_sym, shape_sym = ca.SX.sym("v", self.nu), ca.SX.sym("tau_f", 3), ca.SX.sym("phi", 3)
        reg = _Coefficients(p_sym)
        vel_names = ["omega_g", "omega_m1", "omega_m2"]
        extra = _extra_symbols(options)
        eqs = _equations(p, x, v_sym, tau_sym, model.state_names, options, extra)
        ex = eqs.extra
        xn = list(model.state_names)
        xe, xen = ca.vertcat(x, ex.syms), xn + ex.names()
        # The nonlinear tensions: max(0, ·) of a fold of x with runtime coefficients, in either
        # association order; g and the node drives from them (E a coefficient of its own; 1/b is in
        # the substep's fold).
        T_rows = [f"{n} (before max(0, ·))" if ex.clip else n for n in ex.T_names]
        T_tree, T_serial = reg.fold(ex.T_pre, x, T_rows, xn, "tensions") if ex.T.numel() else (ex.T, ex.T)
        if ex.clip:
            T_tree = ca.vertcat(*(ca.fmax(0, T_tree[i]) for i in range(T_tree.numel())))
            T_serial = ca.vertcat(*(ca.fmax(0, T_serial[i]) for i in range(T_serial.numel())))
        E = [ca.SX(reg.term(e, f"E = exp(mu*Phi) node {i + 1}")) for i, e in enumerate(ex.node_E)]
        close_tree, close_serial = _closure(ex, T_tree, E), _closure(ex, T_serial, E)
        stick_rows = [f"stick torque {n}" for n in vel_names]
        stick = lambda e: reg.fold(e, xe, stick_rows, xen, "stick-slip friction")[1]  # noqa: E731
        sides = iter(("lower", "upper"))  # _friction clips at bound(−τ_c), then at bound(τ_c)

        def bound(e: ca.SX) -> ca.SX:
            side = next(sides)
            return reg.vector(e, [f"stick clip {side} {n}" for n in vel_names])

        scale, shape, _ = _friction(options, eqs, tau_sym, stick, bound)
        lo = ca.SX(reg.term(-p.V_max, "-V_max"))
        hi = ca.SX(reg.term(p.V_max, "V_max"))
        v = ca.fmin(ca.fmax(u, lo), hi)
        euler = ca.substitute(x + DT_SUBSTEP * eqs.xdot_of, tau_sym, scale * shape_sym)
        tree, serial = reg.fold(
            euler,
            ca.vertcat(x, v_sym, shape_sym, ex.syms),
            [f"{n}+" for n in xn],
            xn + [s.name for s in model.inputs] + [f"phi {n}" for n in vel_names] + ex.names(),
            "Euler substep",
        )
        y_of_x = ca.substitute(eqs.z_of[3:6], tau_sym, ca.SX.zeros(3))
        y, _ = reg.fold(y_of_x, xe, ["F_s1", "F_s2", "F_g"], xen, "outputs")
        y = close_tree(y)
        f_ref = reg.term(p.F_ref, "F_ref")
        c = ca.vertcat(*reg.syms)
        self.names: tuple[str, ...] = tuple("; ".join(uses) for uses in reg.names)
        self.nc, self.np = len(reg.syms), len(PARAM_NAMES)
        self.f_ref = next(k for k, s in enumerate(reg.syms) if ca.is_equal(s, f_ref))
        self.coefficients = ca.Function("grasp_coefficients", [p_sym], [ca.vertcat(*reg.exprs)], ["p"], ["c"])
        self.saturate = ca.Function("grasp_saturate", [u, c], [v], ["u", "c"], ["v"])
        for attr, folded, close in (("substep", tree, close_tree), ("substep_serial", serial, close_serial)):
            setattr(
                self,
                attr,
                ca.Function(
                    attr, [x, v_sym, c], [close(ca.substitute(folded, shape_sym, shape))], ["x", "v", "c"], ["x_next"]
                ),
            )
        self.outputs = ca.Function("grasp_outputs", [x, c], [y], ["x", "c"], ["y"])
        self.grasp_force = ca.Function("grasp_force", [x, c], [y[2]], ["x", "c"], ["F_g"])

    def of(self, params: GraspParams) -> np.ndarray:
        """The coefficient vector of one plant, shape (nc,)."""
        return np.asarray(self.coefficients(params_vector(params)), dtype=float).ravel()

    def of_many(self, params: list[GraspParams] | tuple[GraspParams, ...]) -> np.ndarray:
        """One coefficient row per plant, shape (n, nc), in one evaluation."""
        P = np.stack([params_vector(p) for p in params], axis=1)
        return np.ascontiguousarray(np.asarray(self.coefficients(P), dtype=float).T)


@cache
def kernel_forms(options: ModelOptions | None = None) -> KernelForms:
    """The kernels' forms of one structure, built once per process."""
    return KernelForms(options if options is not None else ModelOptions())


def kernel_coefficients(params: GraspParams | None = None, options: ModelOptions | None = None) -> np.ndarray:
    """The coefficient vector the generated kernels of ``options`` take for ``params``."""
    return kernel_forms(options).of(params if params is not None else GraspParams())


__all__ = ["PARAM_NAMES", "KernelForms", "kernel_coefficients", "kernel_forms", "params_vector"]
