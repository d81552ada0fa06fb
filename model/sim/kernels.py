"""Source code of the fast simulators, written from the symbolic model.

The plant is data: every function takes the runtime coefficient vector ``c``
(:mod:`model.symbolic.coefficients`, ``GRASP_NC`` doubles computed from the parameters by
``grasp_coefficients``), so one build serves every parameter set of its structure.

:func:`c_source` is a self-contained C99 translation unit (only ``<math.h>``):

* ``grasp_coefficients(p, c)`` — the coefficients of the parameters p[GRASP_NP];
* ``grasp_control_step(c, x, u, x_next)`` — one control period, ``GRASP_SUBSTEPS`` Euler
  substeps with u held, state kept in registers;
* ``grasp_rollout(c, x0, U, n, X)`` — n control steps, every state written;
* ``grasp_step_batch(c, c_stride, n, X, U, X_next, status)`` — n independent trajectories,
  laid out as struct-of-arrays in blocks of ``GRASP_BLOCK`` so the compiler vectorises
  across them; one plant (c_stride 0) or one per trajectory (c_stride GRASP_NC);
* ``grasp_cost_batch(c, ...)`` — the receding-horizon cost of n voltage sequences (in groups
  that share a start state and a reference: many episodes' populations in one call);
* ``grasp_outputs(c, x, y)`` — tendon tensions and grasp force.

Each step returns 0, or ``1 + step·GRASP_NX + i`` for the first state i that left its
physical bound (or became non-finite) at the end of control step ``step``.
:func:`numba_source` is the same loop as Python for ``numba.njit(fastmath=True)``.
"""

from __future__ import annotations

from ..symbolic.coefficients import PARAM_NAMES, KernelForms
from ..symbolic.dynamics import DT_SUBSTEP, SUBSTEPS
from ..symbolic.emit import emit


def _indent(lines: list[str], n: int) -> str:
    return "\n".join(" " * n + line for line in lines)


class _Refs:
    """Input references of emitted code, recording which coefficients it reads."""

    def __init__(self, *args: str) -> None:
        self.args = args  # per argument: a format with {i}; "k{i}" for the coefficients
        self.used: set[int] = set()

    def __call__(self, a: int, i: int) -> str:
        if self.args[a] == "k{i}":
            self.used.add(i)
        return self.args[a].format(i=i)


def _loads(used: set[int], src: str, lang: str = "c") -> str:
    """Local copies of the coefficients the code reads (unused ones would be warnings)."""
    if not used:
        return ""
    if lang == "c":
        return "const double " + ", ".join(f"k{i} = {src}[{i}]" for i in sorted(used)) + ";"
    return "; ".join(f"k{i} = {src}[{i}]" for i in sorted(used))


def _structure(forms: KernelForms) -> str:
    o = forms.options
    base = f"friction {o.friction}, stick_time {o.stick_time!r}, smoothing {o.smoothing!r}"
    # the realism options are named only when on: the paper's source (and build key) is unchanged
    extra = [
        name
        for name, on in (
            ("tendon slack", o.tendon_slack),
            ("friction nodes", o.tendon_friction),
            ("asymmetry", o.asymmetry),
            ("directional gearbox", o.gearbox != "symmetric"),
        )
        if on
    ]
    return base + "".join(f", {e}" for e in extra)


def _theta_g(forms: KernelForms) -> int:
    return next(i for i, s in enumerate(forms.states) if s.name == "theta_g")


def c_source(forms: KernelForms) -> str:
    nx, nu = forms.nx, forms.nu
    states = forms.states
    # Saturation, once per control step: one trajectory, and lane b of a block.
    r_sat = _Refs("u[{i}]", "k{i}")
    sat, nws = emit(forms.saturate, "c", r_sat, lambda a, i: f"v{i}", prefix="q")
    r_satb = _Refs("U[j * GRASP_NU + {i}]", "k{i}")
    satb, _ = emit(forms.saturate, "c", r_satb, lambda a, i: f"v[{i}][b]", prefix="q")
    satp, _ = emit(
        forms.saturate, "c", _Refs("U[j * GRASP_NU + {i}]", "kk[{i}][b]"), lambda a, i: f"v[{i}][b]", prefix="q"
    )
    # One substep, reading scalars s<i>, v<i> (saturated voltages) and writing n<i>.
    r_sub = _Refs("s{i}", "v{i}", "k{i}")
    sub, nw = emit(forms.substep, "c", r_sub, lambda a, i: f"n{i}", sign_select=True)
    # The same substep on lane b of a block: one plant (k<i>), or one per lane (kk[i][b]).
    r_subb = _Refs("s[{i}][b]", "v[{i}][b]", "k{i}")
    subb, nwb = emit(forms.substep_serial, "c", r_subb, lambda a, i: f"t[{i}][b]")
    subp, _ = emit(forms.substep_serial, "c", _Refs("s[{i}][b]", "v[{i}][b]", "kk[{i}][b]"), lambda a, i: f"t[{i}][b]")
    r_out = _Refs("x[{i}]", "k{i}")
    outl, nwo = emit(forms.outputs, "c", r_out, lambda a, i: f"y[{i}]")
    # Grasp force of lane b of the block's new state, for the cost.
    r_fg = _Refs("t[{i}][b]", "k{i}")
    fgl, nwf = emit(forms.grasp_force, "c", r_fg, lambda a, i: "fg", prefix="f")
    fgp, _ = emit(forms.grasp_force, "c", _Refs("t[{i}][b]", "kk[{i}][b]"), lambda a, i: "fg", prefix="f")
    coef, nwc = emit(forms.coefficients, "c", lambda a, i: f"p[{i}]", lambda a, i: f"c[{i}]", prefix="r")
    decl = lambda n, w="w": "double " + ", ".join(f"{w}{i}" for i in range(n)) + ";"  # noqa: E731
    svars = ", ".join(f"s{i} = x0[{i}]" for i in range(nx))
    nvars = ", ".join(f"n{i}" for i in range(nx))
    vvars = ", ".join(f"v{i}" for i in range(nu))
    copy_back = " ".join(f"s{i} = n{i};" for i in range(nx))
    store = " ".join(f"x1[{i}] = s{i};" for i in range(nx))
    bounds = ", ".join(f"{s.bound:.17g}" for s in states)
    names = ", ".join(s.name for s in states)
    cost_used = r_satb.used | r_subb.used | r_fg.used

    def cost_loop(sat_: list[str], sub_: list[str], fg_: list[str], f_ref: str, plants: bool) -> str:
        """The cost's loop over blocks, one plant (coefficients k<i>) or one per lane (kk[i][b])."""
        kk = "double kk[GRASP_NC][GRASP_BLOCK];" if plants else ""
        load = (
            (
                "int jj = (j0 + b < n) ? j0 + b : n - 1;\n                "
                "for (int i = 0; i < GRASP_NC; ++i) kk[i][b] = c[jj * c_stride + i];"
            )
            if plants
            else ""
        )
        return f"""int bad_count = 0;
    for (int j0 = 0; j0 < n; j0 += GRASP_BLOCK) {{
        double s[GRASP_NX][GRASP_BLOCK], v[GRASP_NU][GRASP_BLOCK], t[GRASP_NX][GRASP_BLOCK], acc[GRASP_BLOCK];
        {kk}
        const double *rp[GRASP_BLOCK];
        for (int b = 0; b < GRASP_BLOCK; ++b) {{
            {load}
            const int g = ((j0 + b < n) ? j0 + b : n - 1) / group;
            for (int i = 0; i < GRASP_NX; ++i) s[i][b] = x0[g * GRASP_NX + i];
            rp[b] = ref + (long)g * H * GRASP_SUBSTEPS;
            acc[b] = 0.0;
        }}
        for (int h = 0; h < H; ++h) {{
            for (int b = 0; b < GRASP_BLOCK; ++b) {{
                int j = ((j0 + b < n) ? j0 + b : n - 1) * H + h;
                {decl(nws, "q")}
{_indent(sat_, 16)}
            }}
            for (int k = 0; k < GRASP_SUBSTEPS; ++k) {{
                const int hk = h * GRASP_SUBSTEPS + k;
                for (int b = 0; b < GRASP_BLOCK; ++b) {{
                    {decl(nwb)}
                    {decl(nwf, "f")}
                    double fg;
{_indent(sub_, 20)}
{_indent(fg_, 20)}
                    acc[b] += w_theta * fabs(t[{_theta_g(forms)}][b] - rp[b][hk]) + w_F * fabs(fg - {f_ref});
                }}
                for (int i = 0; i < GRASP_NX; ++i)
                    for (int b = 0; b < GRASP_BLOCK; ++b) s[i][b] = t[i][b];
            }}
        }}
        for (int b = 0; b < GRASP_BLOCK && j0 + b < n; ++b) {{
            double xb[GRASP_NX];
            for (int i = 0; i < GRASP_NX; ++i) xb[i] = s[i][b];
            int bad = grasp_check(xb) != 0;
            cost[j0 + b] = bad ? INFINITY : acc[b];
            bad_count += bad;
        }}
    }}
    return bad_count;"""

    return f"""/* Generated by model.sim.kernels from the CasADi model ({_structure(forms)}). Do not edit.
 * State x = [{names}] (SI units), input u = [V_1, V_2] [V].
 * One control step = {SUBSTEPS} explicit Euler substeps of {DT_SUBSTEP!r} s, u held.
 * The plant is the coefficient vector c[GRASP_NC] (see grasp_twin.h). */
#include <math.h>
#include "grasp_twin.h"

static const double grasp_bound[GRASP_NX] = {{{bounds}}};

/* 0 if every state is finite and within its physical bound, else 1 + index of the first that is not. */
static int grasp_check(const double *x) {{
    for (int i = 0; i < GRASP_NX; ++i)
        if (!(fabs(x[i]) <= grasp_bound[i])) return 1 + i;
    return 0;
}}

void grasp_coefficients(const double *p, double *c) {{
    {decl(nwc, "r")}
{_indent(coef, 4)}
}}

int grasp_control_step(const double *c, const double *x0, const double *u, double *x1) {{
    {_loads(r_sat.used | r_sub.used, "c")}
    double {svars};
    double {vvars};
    double {nvars};
    {decl(nws, "q")}
    {decl(nw)}
{_indent(sat, 4)}
    for (int k = 0; k < GRASP_SUBSTEPS; ++k) {{
{_indent(sub, 8)}
        {copy_back}
    }}
    {store}
    return grasp_check(x1);
}}

int grasp_rollout(const double *c, const double *x0, const double *U, int n, double *X) {{
    for (int i = 0; i < GRASP_NX; ++i) X[i] = x0[i];
    for (int k = 0; k < n; ++k) {{
        int bad = grasp_control_step(c, X + k * GRASP_NX, U + k * GRASP_NU, X + (k + 1) * GRASP_NX);
        if (bad) return k * GRASP_NX + bad;
    }}
    return 0;
}}

/* One plant for the whole block: its coefficients are scalars (broadcast). */
static void grasp_block(const double *c, double s[GRASP_NX][GRASP_BLOCK], const double v[GRASP_NU][GRASP_BLOCK]) {{
    {_loads(r_subb.used, "c")}
    double t[GRASP_NX][GRASP_BLOCK];
    for (int k = 0; k < GRASP_SUBSTEPS; ++k) {{
        for (int b = 0; b < GRASP_BLOCK; ++b) {{
            {decl(nwb)}
{_indent(subb, 12)}
        }}
        for (int i = 0; i < GRASP_NX; ++i)
            for (int b = 0; b < GRASP_BLOCK; ++b) s[i][b] = t[i][b];
    }}
}}

/* One plant per lane: coefficients laid out like the states, kk[coefficient][lane]. */
static void grasp_block_plants(const double kk[GRASP_NC][GRASP_BLOCK], double s[GRASP_NX][GRASP_BLOCK],
                               const double v[GRASP_NU][GRASP_BLOCK]) {{
    double t[GRASP_NX][GRASP_BLOCK];
    for (int k = 0; k < GRASP_SUBSTEPS; ++k) {{
        for (int b = 0; b < GRASP_BLOCK; ++b) {{
            {decl(nwb)}
{_indent(subp, 12)}
        }}
        for (int i = 0; i < GRASP_NX; ++i)
            for (int b = 0; b < GRASP_BLOCK; ++b) s[i][b] = t[i][b];
    }}
}}

int grasp_step_batch(const double *c, int c_stride, int n, const double *X0, const double *U, double *X1,
                     int *status) {{
    int bad_count = 0;
    {_loads(r_satb.used, "c")}
    for (int j0 = 0; j0 < n; j0 += GRASP_BLOCK) {{
        double s[GRASP_NX][GRASP_BLOCK], v[GRASP_NU][GRASP_BLOCK], kk[GRASP_NC][GRASP_BLOCK];
        for (int b = 0; b < GRASP_BLOCK; ++b) {{
            int j = (j0 + b < n) ? j0 + b : n - 1; /* pad the last block with a copy */
            {decl(nws, "q")}
            for (int i = 0; i < GRASP_NX; ++i) s[i][b] = X0[j * GRASP_NX + i];
            if (c_stride == 0) {{
{_indent(satb, 16)}
            }} else {{
                for (int i = 0; i < GRASP_NC; ++i) kk[i][b] = c[j * c_stride + i];
{_indent(satp, 16)}
            }}
        }}
        if (c_stride == 0) grasp_block(c, s, v);
        else grasp_block_plants(kk, s, v);
        for (int b = 0; b < GRASP_BLOCK && j0 + b < n; ++b) {{
            int j = j0 + b;
            for (int i = 0; i < GRASP_NX; ++i) X1[j * GRASP_NX + i] = s[i][b];
            status[j] = grasp_check(X1 + j * GRASP_NX);
            bad_count += status[j] != 0;
        }}
    }}
    return bad_count;
}}

/* Cost of n voltage sequences U[n][H][GRASP_NU]: the sum over every substep of
 * w_theta·|theta_g − ref| + w_F·|F_g − F_ref|, ref[H·GRASP_SUBSTEPS] the reference at each
 * substep's end, F_ref = c[GRASP_C_F_REF] of the plant. Sequences come in groups of `group`
 * consecutive ones that share a start state x0[g][GRASP_NX] and a reference ref[g][...], g = j / group
 * (group = n, or < 1: one x0 and one ref for all), so many episodes' populations take one call.
 * Non-finite final states give cost = +inf and are counted in the return value. */
static int grasp_cost_one_plant(const double *c, int n, int H, const double *x0, int group, const double *U,
                                const double *ref, double w_theta, double w_F, double *cost) {{
    {_loads(cost_used, "c")}
    const double F_ref = c[GRASP_C_F_REF];
    {cost_loop(satb, subb, fgl, "F_ref", False)}
}}

static int grasp_cost_plants(const double *c, int c_stride, int n, int H, const double *x0, int group,
                             const double *U, const double *ref, double w_theta, double w_F, double *cost) {{
    {cost_loop(satp, subp, fgp, "kk[GRASP_C_F_REF][b]", True)}
}}

int grasp_cost_batch(const double *c, int c_stride, int n, int H, const double *x0, int group, const double *U,
                     const double *ref, double w_theta, double w_F, double *cost) {{
    if (group < 1) group = n > 0 ? n : 1;
    return c_stride == 0 ? grasp_cost_one_plant(c, n, H, x0, group, U, ref, w_theta, w_F, cost)
                         : grasp_cost_plants(c, c_stride, n, H, x0, group, U, ref, w_theta, w_F, cost);
}}

void grasp_outputs(const double *c, const double *x, double *y) {{
    {_loads(r_out.used, "c")}
    {decl(nwo)}
{_indent(outl, 4)}
}}
"""


def c_header(forms: KernelForms, block: int = 8) -> str:
    ny = forms.outputs.size1_out(0)
    coef_doc = "\n".join(f" *   c[{k:2d}]  {name}" for k, name in enumerate(forms.names))
    param_doc = ", ".join(PARAM_NAMES)
    return f"""/* Generated by model.sim.kernels from the CasADi model ({_structure(forms)}). Do not edit. */
#ifndef GRASP_TWIN_H
#define GRASP_TWIN_H

#define GRASP_NX {forms.nx}        /* states: {", ".join(s.name for s in forms.states)} */
#define GRASP_NU {forms.nu}        /* inputs: V_1, V_2 [V] */
#define GRASP_NY {ny}        /* outputs: F_s1, F_s2, F_g [N] */
#define GRASP_NP {forms.np}       /* physical parameters, SI units: {param_doc} */
#define GRASP_NC {forms.nc}       /* runtime coefficients of the plant (below) */
#define GRASP_C_F_REF {forms.f_ref}  /* index of F_ref [N] in c */
#define GRASP_SUBSTEPS {SUBSTEPS}  /* Euler substeps per control step */
#define GRASP_DT {DT_SUBSTEP!r}  /* substep [s] */
#define GRASP_BLOCK {block}      /* trajectories per vectorised block */

/* The plant as data: c[GRASP_NC], the parameter-dependent entries of the folded Euler substep
 * x+ = M·x + N·v + G·phi(x) + c0 and of the outputs, the saturation and F_ref:
{coef_doc}
 * Fill it with grasp_coefficients from the GRASP_NP physical parameters. */
void grasp_coefficients(const double *p, double *c);
/* One control step (1 ms): x_next from x and u held. Returns 0, or 1 + index of a diverged state. */
int grasp_control_step(const double *c, const double *x, const double *u, double *x_next);
/* n control steps from x0 with U[n][GRASP_NU]; X[n + 1][GRASP_NX]. Returns 0 or 1 + step*GRASP_NX + state. */
int grasp_rollout(const double *c, const double *x0, const double *U, int n, double *X);
/* n trajectories, one control step each; status[j] as grasp_control_step's. Returns how many diverged.
 * c_stride 0: one plant c[GRASP_NC] for all; c_stride GRASP_NC: c[n][GRASP_NC], one per trajectory. */
int grasp_step_batch(const double *c, int c_stride, int n, const double *X, const double *U, double *X_next,
                     int *status);
/* Cost of n voltage sequences over H control steps (see grasp_twin.c), c and c_stride as in
 * grasp_step_batch; sequence j starts from x0[j / group] with reference ref[j / group] (group < 1: one
 * for all). Returns how many diverged. */
int grasp_cost_batch(const double *c, int c_stride, int n, int H, const double *x0, int group, const double *U,
                     const double *ref, double w_theta, double w_F, double *cost);
/* y = [F_s1, F_s2, F_g] at x. */
void grasp_outputs(const double *c, const double *x, double *y);

#endif
"""


def numba_source(forms: KernelForms, build_key: str, cache: bool = False) -> str:
    """The Numba module of the kernels; ``cache``: Numba keeps their machine code on disk
    (``njit(cache=True)``, pickled index files beside the module, which it loads as code)."""
    nx = forms.nx
    r_sat = _Refs("u[{i}]", "k{i}")
    sat, _ = emit(forms.saturate, "py", r_sat, lambda a, i: f"v{i}", prefix="q")
    r_sub = _Refs("s{i}", "v{i}", "k{i}")
    sub, _ = emit(forms.substep, "py", r_sub, lambda a, i: f"n{i}", sign_select=True)
    r_out = _Refs("x[{i}]", "k{i}")
    outl, _ = emit(forms.outputs, "py", r_out, lambda a, i: f"y[{i}]")
    r_satj = _Refs("U[h, {i}]", "k{i}")
    satj, _ = emit(forms.saturate, "py", r_satj, lambda a, i: f"v{i}", prefix="q")
    r_fg = _Refs("s{i}", "k{i}")
    fgl, _ = emit(forms.grasp_force, "py", r_fg, lambda a, i: "fg", prefix="f")
    load_x0 = "\n".join(f"        s{i} = x0[{i}]" for i in range(nx))
    load = "\n".join(f"    s{i} = x[{i}]" for i in range(nx))
    copy_back = "\n".join(f"        s{i} = n{i}" for i in range(nx))
    store = "\n".join(f"    out[{i}] = s{i}" for i in range(nx))
    return f'''"""Generated by model.sim.kernels from the CasADi model ({_structure(forms)}). Do not edit.

Every function takes the plant as its first argument, the coefficient vector c (model.symbolic.coefficients).
"""
import numpy as np
from numba import njit

BUILD_KEY = "{build_key}"
NC = {forms.nc}
SUBSTEPS = {SUBSTEPS}
CACHE = {bool(cache)}


@njit(fastmath=True, cache=CACHE)
def control_step(c, x, u, out):
    {_loads(r_sat.used | r_sub.used, "c", "py")}
{load}
{_indent(sat, 4)}
    for _k in range(SUBSTEPS):
{_indent(sub, 8)}
{copy_back}
{store}


@njit(fastmath=True, cache=CACHE)
def rollout(c, x0, U, X):
    X[0, :] = x0
    for k in range(U.shape[0]):
        control_step(c, X[k], U[k], X[k + 1])


@njit(fastmath=True, cache=CACHE)
def step_batch(c, X, U, out):
    for j in range(X.shape[0]):
        control_step(c, X[j], U[j], out[j])


@njit(fastmath=True, cache=CACHE)
def step_batch_plants(C, X, U, out):
    for j in range(X.shape[0]):
        control_step(C[j], X[j], U[j], out[j])


@njit(fastmath=True, cache=CACHE)
def cost_one(c, x0, U, ref, w_theta, w_F):
    {_loads(r_satj.used | r_sub.used | r_fg.used, "c", "py")}
    F_ref = c[{forms.f_ref}]
{_indent([ln.strip() for ln in load_x0.splitlines()], 4)}
    acc = 0.0
    for h in range(U.shape[0]):
{_indent(satj, 8)}
        for k in range(SUBSTEPS):
{_indent(sub, 12)}
{_indent([f"s{i} = n{i}" for i in range(nx)], 12)}
{_indent(fgl, 12)}
            acc += w_theta * abs(s{_theta_g(forms)} - ref[h * SUBSTEPS + k]) + w_F * abs(fg - F_ref)
    return acc


@njit(fastmath=True, cache=CACHE)
def cost_batch(c, X0, U, REF, w_theta, w_F, cost):
    # X0 (G, nx), REF (G, H*SUBSTEPS): sequence j starts from group j // (n // G)
    group = U.shape[0] // X0.shape[0]
    for j in range(U.shape[0]):
        cost[j] = cost_one(c, X0[j // group], U[j], REF[j // group], w_theta, w_F)


@njit(fastmath=True, cache=CACHE)
def cost_batch_plants(C, X0, U, REF, w_theta, w_F, cost):
    group = U.shape[0] // X0.shape[0]
    for j in range(U.shape[0]):
        cost[j] = cost_one(C[j], X0[j // group], U[j], REF[j // group], w_theta, w_F)


@njit(fastmath=True, cache=CACHE)
def outputs(c, x, y):
    {_loads(r_out.used, "c", "py")}
{_indent(outl, 4)}
'''


def c_extension_source(build_key: str) -> str:
    """A CPython module around ``grasp_twin.c``: calling it costs ~0.1 µs, where ctypes costs µs.

    ``build_key`` is embedded as the module's ``BUILD_KEY``, compared on load (model.sim.build).
    """
    return r"""/* Generated by model.sim.kernels: CPython binding of grasp_twin.c. Do not edit. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "grasp_twin.c"

#define GRASP_BUILD_KEY "@BUILD_KEY@"

static int arg(PyObject *o, Py_buffer *b, Py_ssize_t n_doubles, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, b, flags) < 0) return -1;
    if (b->format == NULL || b->format[0] != 'd' || b->format[1] != 0 || b->len < n_doubles * 8) {
        PyBuffer_Release(b);
        PyErr_Format(PyExc_ValueError, "%s: need a C-contiguous float64 buffer of at least %zd values",
                     name, n_doubles);
        return -1;
    }
    return 0;
}

static PyObject *py_step(PyObject *self, PyObject *const *a, Py_ssize_t n) {
    (void)self;
    Py_buffer c, x, u, o;
    if (n != 4) { PyErr_SetString(PyExc_TypeError, "step(c, x, u, out)"); return NULL; }
    if (arg(a[0], &c, GRASP_NC, 0, "c") < 0) return NULL;
    if (arg(a[1], &x, GRASP_NX, 0, "x") < 0) { PyBuffer_Release(&c); return NULL; }
    if (arg(a[2], &u, GRASP_NU, 0, "u") < 0) { PyBuffer_Release(&c); PyBuffer_Release(&x); return NULL; }
    if (arg(a[3], &o, GRASP_NX, 1, "out") < 0) {
        PyBuffer_Release(&c); PyBuffer_Release(&x); PyBuffer_Release(&u); return NULL;
    }
    int r = grasp_control_step((const double *)c.buf, (const double *)x.buf, (const double *)u.buf, (double *)o.buf);
    PyBuffer_Release(&c); PyBuffer_Release(&x); PyBuffer_Release(&u); PyBuffer_Release(&o);
    return PyLong_FromLong(r);
}

static PyObject *py_rollout(PyObject *self, PyObject *const *a, Py_ssize_t n) {
    (void)self;
    Py_buffer c, x, u, o;
    if (n != 4) { PyErr_SetString(PyExc_TypeError, "rollout(c, x0, U, X)"); return NULL; }
    if (arg(a[0], &c, GRASP_NC, 0, "c") < 0) return NULL;
    if (arg(a[1], &x, GRASP_NX, 0, "x0") < 0) { PyBuffer_Release(&c); return NULL; }
    if (arg(a[2], &u, 0, 0, "U") < 0) { PyBuffer_Release(&c); PyBuffer_Release(&x); return NULL; }
    Py_ssize_t steps = u.len / (8 * GRASP_NU);
    if (arg(a[3], &o, (steps + 1) * GRASP_NX, 1, "X") < 0) {
        PyBuffer_Release(&c); PyBuffer_Release(&x); PyBuffer_Release(&u); return NULL;
    }
    int r = grasp_rollout((const double *)c.buf, (const double *)x.buf, (const double *)u.buf, (int)steps,
                          (double *)o.buf);
    PyBuffer_Release(&c); PyBuffer_Release(&x); PyBuffer_Release(&u); PyBuffer_Release(&o);
    return PyLong_FromLong(r);
}

/* c holds GRASP_NC values (one plant for all) or len(X) x GRASP_NC (one per trajectory). */
static PyObject *py_step_batch(PyObject *self, PyObject *const *a, Py_ssize_t n) {
    (void)self;
    Py_buffer c, x, u, o, s;
    if (n != 5) { PyErr_SetString(PyExc_TypeError, "step_batch(c, X, U, out, status)"); return NULL; }
    if (arg(a[1], &x, 0, 0, "X") < 0) return NULL;
    Py_ssize_t m = x.len / (8 * GRASP_NX);
    if (arg(a[0], &c, GRASP_NC, 0, "c") < 0) { PyBuffer_Release(&x); return NULL; }
    int stride = c.len == 8 * GRASP_NC ? 0 : GRASP_NC;
    if (stride && c.len != 8 * GRASP_NC * m) {
        PyBuffer_Release(&x); PyBuffer_Release(&c);
        PyErr_Format(PyExc_ValueError, "c: need %d coefficients, or %zd rows of %d (one per trajectory)",
                     GRASP_NC, m, GRASP_NC);
        return NULL;
    }
    if (arg(a[2], &u, m * GRASP_NU, 0, "U") < 0) { PyBuffer_Release(&x); PyBuffer_Release(&c); return NULL; }
    if (arg(a[3], &o, m * GRASP_NX, 1, "out") < 0) {
        PyBuffer_Release(&x); PyBuffer_Release(&c); PyBuffer_Release(&u); return NULL;
    }
    if (PyObject_GetBuffer(a[4], &s, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0 || s.len < m * (Py_ssize_t)sizeof(int)) {
        if (!PyErr_Occurred()) {
            PyBuffer_Release(&s); PyErr_SetString(PyExc_ValueError, "status: need an intc buffer");
        }
        PyBuffer_Release(&x); PyBuffer_Release(&c); PyBuffer_Release(&u); PyBuffer_Release(&o); return NULL;
    }
    int r = grasp_step_batch((const double *)c.buf, stride, (int)m, (const double *)x.buf, (const double *)u.buf,
                             (double *)o.buf, (int *)s.buf);
    PyBuffer_Release(&x); PyBuffer_Release(&c); PyBuffer_Release(&u); PyBuffer_Release(&o); PyBuffer_Release(&s);
    return PyLong_FromLong(r);
}

static PyObject *py_cost_batch(PyObject *self, PyObject *const *a, Py_ssize_t n) {
    (void)self;
    Py_buffer k, x, u, r, c;
    if (n != 7) { PyErr_SetString(PyExc_TypeError, "cost_batch(c, x0, U, ref, w_theta, w_F, cost)"); return NULL; }
    double w_theta = PyFloat_AsDouble(a[4]), w_F = PyFloat_AsDouble(a[5]);
    if (PyErr_Occurred()) return NULL;
    if (arg(a[0], &k, GRASP_NC, 0, "c") < 0) return NULL;
    if (arg(a[1], &x, GRASP_NX, 0, "x0") < 0) { PyBuffer_Release(&k); return NULL; }
    if (arg(a[6], &c, 0, 1, "cost") < 0) { PyBuffer_Release(&k); PyBuffer_Release(&x); return NULL; }
    Py_ssize_t m = c.len / 8;
    /* G start states (and G references): sequences in G equal groups */
    Py_ssize_t G = x.len / (8 * GRASP_NX);
    if (x.len != 8 * GRASP_NX * G || (m > 0 && m % G != 0)) {
        PyBuffer_Release(&k); PyBuffer_Release(&x); PyBuffer_Release(&c);
        PyErr_Format(PyExc_ValueError, "x0: need G rows of %d states with len(cost) = %zd a multiple of G",
                     GRASP_NX, m);
        return NULL;
    }
    int stride = k.len == 8 * GRASP_NC ? 0 : GRASP_NC;
    if (stride && k.len != 8 * GRASP_NC * m) {
        PyBuffer_Release(&k); PyBuffer_Release(&x); PyBuffer_Release(&c);
        PyErr_Format(PyExc_ValueError, "c: need %d coefficients, or %zd rows of %d (one per sequence)",
                     GRASP_NC, m, GRASP_NC);
        return NULL;
    }
    if (arg(a[2], &u, 0, 0, "U") < 0) { PyBuffer_Release(&k); PyBuffer_Release(&x); PyBuffer_Release(&c); return NULL; }
    Py_ssize_t H = m > 0 ? u.len / (8 * GRASP_NU * m) : 0;
    if (H < 1 || u.len != 8 * GRASP_NU * m * H) {
        PyErr_SetString(PyExc_ValueError, "U must hold len(cost) x H x GRASP_NU values");
        PyBuffer_Release(&k); PyBuffer_Release(&x); PyBuffer_Release(&c); PyBuffer_Release(&u); return NULL;
    }
    if (arg(a[3], &r, G * H * GRASP_SUBSTEPS, 0, "ref") < 0) {
        PyBuffer_Release(&k); PyBuffer_Release(&x); PyBuffer_Release(&c); PyBuffer_Release(&u); return NULL;
    }
    int bad = grasp_cost_batch((const double *)k.buf, stride, (int)m, (int)H, (const double *)x.buf, (int)(m / G),
                               (const double *)u.buf, (const double *)r.buf, w_theta, w_F, (double *)c.buf);
    PyBuffer_Release(&k); PyBuffer_Release(&x); PyBuffer_Release(&u); PyBuffer_Release(&r); PyBuffer_Release(&c);
    return PyLong_FromLong(bad);
}

static PyObject *py_outputs(PyObject *self, PyObject *const *a, Py_ssize_t n) {
    (void)self;
    Py_buffer c, x, y;
    if (n != 3) { PyErr_SetString(PyExc_TypeError, "outputs(c, x, y)"); return NULL; }
    if (arg(a[0], &c, GRASP_NC, 0, "c") < 0) return NULL;
    if (arg(a[1], &x, GRASP_NX, 0, "x") < 0) { PyBuffer_Release(&c); return NULL; }
    if (arg(a[2], &y, GRASP_NY, 1, "y") < 0) { PyBuffer_Release(&c); PyBuffer_Release(&x); return NULL; }
    grasp_outputs((const double *)c.buf, (const double *)x.buf, (double *)y.buf);
    PyBuffer_Release(&c); PyBuffer_Release(&x); PyBuffer_Release(&y);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))py_step, METH_FASTCALL, "step(c, x, u, out) -> status"},
    {"rollout", (PyCFunction)(void (*)(void))py_rollout, METH_FASTCALL, "rollout(c, x0, U, X) -> status"},
    {"step_batch", (PyCFunction)(void (*)(void))py_step_batch, METH_FASTCALL,
     "step_batch(c, X, U, out, status) -> n_bad"},
    {"cost_batch", (PyCFunction)(void (*)(void))py_cost_batch, METH_FASTCALL,
     "cost_batch(c, x0, U, ref, w_theta, w_F, cost) -> n_bad"},
    {"outputs", (PyCFunction)(void (*)(void))py_outputs, METH_FASTCALL, "outputs(c, x, y)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef moduledef = {PyModuleDef_HEAD_INIT, "grasp_twin_ext", NULL, -1, methods,
                                       NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit_grasp_twin_ext(void) {
    PyObject *m = PyModule_Create(&moduledef);
    if (m == NULL) return NULL;
    if (PyModule_AddStringConstant(m, "BUILD_KEY", GRASP_BUILD_KEY) < 0
        || PyModule_AddIntConstant(m, "NC", GRASP_NC) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
""".replace("@BUILD_KEY@", build_key)
