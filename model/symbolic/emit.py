"""Straight-line code from a CasADi SX Function, in C or in Python (for Numba).

CasADi's own code generator wraps each Function in work arrays and calls; inside a loop
of 500 substeps those calls dominate (a generated ``fold`` of the substep ran a control step
some five times slower than Numba; ``docs/reference/builds.md``). This module walks
the SX algorithm instruction by instruction and writes it as plain assignments to local
scalars, so the caller can inline the substep into a tight loop over substeps and over a
batch. Both the C and the Numba backend are written from the same walk of the same
Function: there is no hand-written copy of the equations.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca

Ref = Callable[[int, int], str]  # (argument index, nonzero index) -> expression text

_BINARY = {
    ca.OP_ADD: "({a} + {b})",
    ca.OP_SUB: "({a} - {b})",
    ca.OP_MUL: "({a} * {b})",
    ca.OP_DIV: "({a} / {b})",
}
_C_ONLY = {
    ca.OP_NEG: "(-{a})",
    ca.OP_INV: "(1.0 / {a})",
    ca.OP_SQ: "({a} * {a})",
    ca.OP_TWICE: "({a} + {a})",
    ca.OP_SIGN: "(({a} > 0.0) ? 1.0 : (({a} < 0.0) ? -1.0 : 0.0))",
    ca.OP_FABS: "fabs({a})",
    # Ternaries, not fmin/fmax: they vectorise without -ffast-math, and a NaN propagates.
    ca.OP_FMIN: "(({a} < {b}) ? {a} : {b})",
    ca.OP_FMAX: "(({a} > {b}) ? {a} : {b})",
    ca.OP_SQRT: "sqrt({a})",
    ca.OP_TANH: "tanh({a})",
    ca.OP_EXP: "exp({a})",
    ca.OP_SIN: "sin({a})",
    ca.OP_COS: "cos({a})",
    ca.OP_LT: "((double)({a} < {b}))",
    ca.OP_LE: "((double)({a} <= {b}))",
    ca.OP_IF_ELSE_ZERO: "(({a} != 0.0) ? {b} : 0.0)",
}
_PY_ONLY = {
    ca.OP_NEG: "(-{a})",
    ca.OP_INV: "(1.0 / {a})",
    ca.OP_SQ: "({a} * {a})",
    ca.OP_TWICE: "({a} + {a})",
    ca.OP_SIGN: "np.sign({a})",
    ca.OP_FABS: "abs({a})",
    ca.OP_FMIN: "({a} if {a} < {b} else {b})",
    ca.OP_FMAX: "({a} if {a} > {b} else {b})",
    ca.OP_SQRT: "np.sqrt({a})",
    ca.OP_TANH: "np.tanh({a})",
    ca.OP_EXP: "np.exp({a})",
    ca.OP_SIN: "np.sin({a})",
    ca.OP_COS: "np.cos({a})",
    ca.OP_LT: "float({a} < {b})",
    ca.OP_LE: "float({a} <= {b})",
    ca.OP_IF_ELSE_ZERO: "({b} if {a} != 0.0 else 0.0)",
}
_OP_NAMES = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
# k·s where s = sign(·) ∈ {−1, 0, 1}, written as a choice between k, −k and 0 (equal for a
# finite k). A compiler cannot do this itself for a runtime k without assuming finite math
# (k·0 is NaN for an infinite k), and the multiply sits on the latency chain of a trajectory.
_SIGN_SCALE = {
    "c": "(({s} > 0.0) ? {k} : (({s} < 0.0) ? -{k} : 0.0))",
    "py": "({k} if {s} > 0.0 else (-{k} if {s} < 0.0 else 0.0))",
}


def emit(
    f: ca.Function, lang: str, in_ref: Ref, out_ref: Ref, prefix: str = "w", sign_select: bool = False
) -> tuple[list[str], int]:
    """Statements evaluating ``f`` and the number of work scalars ``{prefix}0..`` they use.

    ``lang`` is "c" or "py". Inputs are read through ``in_ref`` and results written to
    ``out_ref`` targets; constants are printed with 17 significant digits (exact doubles).
    ``sign_select`` writes k·sign(·) as a choice (``_SIGN_SCALE``): shorter latency for one
    trajectory; a vectorised batch is faster with the multiply (a blend costs more there).
    """
    if not f.is_a("SXFunction"):
        raise TypeError(f"emit needs an SX Function, got {f.class_name()}")
    ops = {**_BINARY, **(_C_ONLY if lang == "c" else _PY_ONLY)}
    end = ";" if lang == "c" else ""
    lines: list[str] = []
    n_work = 0
    signs: dict[int, int | None] = {}  # work scalars holding a sign() now -> its argument's, while held
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i_in, i_out = f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_OUTPUT:
            lines.append(f"{out_ref(i_out[0], i_out[1])} = {prefix}{i_in[0]}{end}")
            continue
        w = i_out[0]
        n_work = max(n_work, w + 1)
        if op == ca.OP_INPUT:
            rhs = in_ref(i_in[0], i_in[1])
        elif op == ca.OP_CONST:
            rhs = f"{f.instruction_constant(k):.17g}"
            if rhs.lstrip("-").isdigit():  # keep every work scalar a double
                rhs += ".0"
        elif op == ca.OP_ASSIGN:
            rhs = f"{prefix}{i_in[0]}"
        elif sign_select and op == ca.OP_MUL and (i_in[0] in signs) != (i_in[1] in signs):
            s_, k_ = (i_in[0], i_in[1]) if i_in[0] in signs else (i_in[1], i_in[0])
            # compare the sign's argument itself where it is still held (one step less)
            src = signs[s_] if signs[s_] is not None else s_
            rhs = _SIGN_SCALE[lang].format(s=f"{prefix}{src}", k=f"{prefix}{k_}")
        elif op in ops:
            a = f"{prefix}{i_in[0]}"
            b = f"{prefix}{i_in[1]}" if len(i_in) > 1 else ""
            rhs = ops[op].format(a=a, b=b)
        else:
            raise NotImplementedError(f"emit: CasADi operation {_OP_NAMES.get(op, op)} is not supported")
        lines.append(f"{prefix}{w} = {rhs}{end}")
        for held, src in list(signs.items()):
            if src == w:
                signs[held] = None  # the argument is overwritten: compare the sign value
        signs.pop(w, None)
        if op == ca.OP_SIGN:
            signs[w] = i_in[0] if i_in[0] != w else None
    return lines, n_work
