"""The exported actor as plain C: one function, the weights as constant arrays, no runtime.

``void grasp_policy(const float *obs, double *voltage)`` computes what the policy's
weights (:mod:`learning.weights`) compute in torch, in the same order and in float32 as it does:

    z₀ = (obs − mean) / std                      std already holds d3rlpy's + eps
    zₖ = act(Wₖ zₖ₋₁ + bₖ)                         the encoder's Linear/ReLU/Tanh layers
    p  = W_h z + b_h  (+ W_s z₀)                   the head (and the skip path, if any)
    V  = low + (tanh(p) + 1) · 0.5 · (high − low)  output "box" [V], written as double
    V  = clamp(p, low, high)                       output "clip" [V], written as double

The generator reads the layers from the torch module itself (``encoder._layers``,
``head``, the optional bias-free ``skip``, the buffers ``mean``, ``std``, ``low``, ``high``
and the ``output`` kind), so the C holds exactly the shipped weights; a layer kind it does
not know is refused, never skipped.

Form: fixed-size loops over ``static const float`` arrays, not a fully unrolled
expression. Unrolled, the 69k multiply-adds would be ~3 MB of C that gcc takes minutes
over and cannot vectorise better; with constant trip counts gcc -O3 unrolls and
vectorises the loops itself. A wide layer is stored transposed (``W[in][out]``) and
computed as a sum of columns, so every output is an independent lane and the loop
vectorises without reassociating any sum (no -ffast-math needed); a narrow layer (the
two-volt head) is a row dot product accumulated in 16 fixed partial sums, combined in a
fixed order. A hidden Tanh layer is :data:`TANH_C`, a rational approximation within
:data:`TANH_MAX_ERROR` of tanh that gcc vectorises (libm's ``tanhf`` is a scalar call per
entry: 512 of them were ~70 % of a 2×256 tanh network's call); the box output's two
tanh stay ``tanhf``. The code is C99 with ``<math.h>`` only, warning-free under
-Wall -Wextra -pedantic.

:func:`build_library` compiles the sources with a small harness (a batch loop and a
timer loop, for checks and for :mod:`learning.bench`) into a cached shared library,
loaded with ctypes only once its manifest's key and digest say it is this build
(:func:`model.sim.toolchain.verified`, the pattern of :mod:`model.sim.build`). :func:`check_c`
compares it with the torch module.
"""

from __future__ import annotations

import ctypes
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grasp_twin.model.atomic import atomic_path, write_text_atomic
from grasp_twin.model.sim.build import _digest, cache_root
from grasp_twin.model.sim.toolchain import CC, arch_flags, build_parts, describe, portable, verified, write_manifest

C_NAME, H_NAME = "policy.c", "policy.h"


def c_flags(portable_build: bool | None = None) -> tuple[str, ...]:
    """gcc's flags for a policy's library (``None``: the build ``GRASP_PORTABLE`` names).
    The native build adds -ffp-contract=fast, so gcc fuses multiply-adds (as MKL does for
    torch); neither build reassociates a sum, and both stay within the float32 bound of
    :func:`exact_and_bound`. 512-bit vectors: about half the time a call of gcc's default
    256 on an AVX-512 machine (``grasp bench policy`` measures it)."""
    portable_build = portable() if portable_build is None else portable_build
    fuse = () if portable_build else ("-ffp-contract=fast",)
    return (
        "-std=c99",
        *arch_flags(portable_build),
        *fuse,
        "-fno-math-errno",
        "-fPIC",
        "-shared",
        "-Wall",
        "-Wextra",
        "-pedantic",
        "-Werror",
    )


LANES = 16
"""Partial sums of a narrow layer's dot products [–] (one AVX-512 vector of floats)."""
NARROW = 16
"""Layers with fewer outputs than this are computed as dot products [–]."""
UNIT_ROUNDOFF = 2.0**-24
"""float32's unit roundoff u [–]: the relative error of one rounded operation."""
TANH_MAX_ERROR = 6e-7
"""Largest |grasp_tanh(x) − tanh(x)| of :data:`TANH_C` in float32, either build [–] (~10u).
Over every float32 of [0, 10] (the function is odd and constant past the clamp), gcc 12 on
x86-64: 2.9e-7 native (fused multiply-adds), 4.1e-7 portable (none); the constant leaves
~1.5× for another compiler's contractions. ``tests/test_cexport.py`` checks it over a dense
grid on the machine that builds. It is the per-entry error :func:`exact_and_bound` adds for a
hidden tanh, as 4u was for ``tanhf``."""

TANH_C = """/* tanh(x) ~ y P(y^2) / Q(y^2), y = x clamped to +-7.905 (tanh is 1 there within 3e-7): the
 * 13/6 rational minimax of Eigen's generic_fast_tanh_float, within 6e-7 of tanh, odd; a NaN
 * stays NaN (the comparisons pass it on). Plain arithmetic, so a layer's loop vectorises,
 * where libm's tanhf is a scalar call per entry. */
static float grasp_tanh(float x)
{
    const float c = 7.90531110763549805f;
    const float y = x < -c ? -c : x > c ? c : x;
    const float y2 = y * y;
    float p = -2.76076847742355e-16f, q = 1.19825839466702e-06f;
    p = p * y2 + 2.00018790482477e-13f;
    p = p * y2 + -8.60467152213735e-11f;
    p = p * y2 + 5.12229709037114e-08f;
    p = p * y2 + 1.48572235717979e-05f;
    p = p * y2 + 6.37261928875436e-04f;
    p = p * y2 + 4.89352455891786e-03f;
    q = q * y2 + 1.18534705686654e-04f;
    q = q * y2 + 2.26843463243900e-03f;
    q = q * y2 + 4.89352518554385e-03f;
    return y * p / q;
}
"""


class CExportError(ValueError):
    """A network the C export cannot represent, or C that does not compile or compute the policy."""


@dataclass(frozen=True)
class Layer:
    kind: str
    """``linear``, ``relu`` or ``tanh``."""
    weight: np.ndarray | None = None
    """Linear weight [out, in] (float32), None for an activation."""
    bias: np.ndarray | None = None
    """Linear bias [out] (float32)."""


@dataclass(frozen=True)
class ActorNet:
    """The exported actor's numbers, read from its module."""

    mean: np.ndarray
    """Observation mean [physical units] (float32)."""
    std: np.ndarray
    """Observation divisor, d3rlpy's std + eps [physical units] (float32)."""
    low: np.ndarray
    """Action minimum [V]."""
    high: np.ndarray
    """Action maximum [V]."""
    layers: tuple[Layer, ...]
    """Encoder layers then the head (a linear layer; the output follows it)."""
    skip: np.ndarray | None = None
    """The skip path's weight W_s [actions, observations] (float32), added to the head; None: none."""
    output: str = "box"
    """``box``: tanh rescaled to [low, high]; ``clip``: the head clamped to [low, high]."""

    @property
    def observations(self) -> int:
        return int(self.mean.shape[0])

    @property
    def actions(self) -> int:
        return int(self.low.shape[0])

    @property
    def parameters(self) -> int:
        """Weights and biases [–] (the count :func:`learning.export.parameter_count` gives), the skip's included."""
        skip = 0 if self.skip is None else self.skip.size
        return skip + sum(lay.weight.size + lay.bias.size for lay in self.layers if lay.weight is not None)

    def flops(self) -> dict[str, int]:
        """Floating-point operations of one inference [FLOP]: a linear layer 2·in·out
        (a multiply and an add per weight, the bias as the last add; the skip path's last add
        is the one into the head), the standardisation 2 per observation, an activation 1 per
        entry, tanh and the rescale 4 per action (box), the clamp's two comparisons 2 (clip)."""
        linear = sum(2 * lay.weight.size for lay in self.layers if lay.weight is not None)
        linear += 0 if self.skip is None else 2 * self.skip.size
        width = self.observations
        act = 0
        for lay in self.layers:
            if lay.weight is not None:
                width = lay.weight.shape[0]
            else:
                act += width
        other = 2 * self.observations + act + (2 if self.output == "clip" else 4) * self.actions
        return {"linear": linear, "other": other, "total": linear + other}


def _kind(module) -> str:
    return str(getattr(module, "original_name", type(module).__name__))


def actor_net(module) -> ActorNet:
    """The layers and scalers of an actor laid out as :func:`learning.weights.network`'s."""

    def arr(t) -> np.ndarray:
        return t.detach().cpu().numpy().astype(np.float32).copy()

    try:
        seq, head = module.encoder._layers, module.head
        mean, std, low, high = (arr(getattr(module, n)) for n in ("mean", "std", "low", "high"))
    except AttributeError as exc:
        raise CExportError(f"not an exported actor (encoder._layers, head and the scaler buffers): {exc}") from None
    layers = []
    for name, m in list(seq.named_children()) + [("head", head)]:
        kind = _kind(m)
        if kind == "Linear":
            layers.append(Layer("linear", arr(m.weight), arr(m.bias)))
        elif kind in ("ReLU", "Tanh"):
            layers.append(Layer(kind.lower()))
        elif kind == "Dropout":  # the identity in evaluation
            continue
        else:
            raise CExportError(
                f"layer {name!r} is a {kind}, which the C export does not implement (Linear, ReLU, Tanh, Dropout)"
            )
    if not layers or layers[-1].kind != "linear":
        raise CExportError("the actor's head is not a linear layer")
    for i, lay in enumerate(layers):
        for what, a in (("weight", lay.weight), ("bias", lay.bias)):
            if a is not None and not np.isfinite(a).all():
                raise CExportError(f"layer {i} has a non-finite {what}")
    # d3rlpy's actor (learning.export) names no kind: a box. (A traced module loses the attribute too;
    # a clip read as a box errs by volts, which check_c_bounded refuses.)
    output = getattr(module, "output", "box")
    if output not in ("box", "clip"):
        raise CExportError(f"the actor's output is {output!r}; the C export writes the volts of a box or clip output")
    skip = None
    if (m := getattr(module, "skip", None)) is not None:
        if _kind(m) != "Linear" or getattr(m, "bias", None) is not None:
            what = "a Linear layer with a bias" if _kind(m) == "Linear" else f"a {_kind(m)}"
            raise CExportError(f"the skip path is {what}: the C export implements a bias-free Linear (W_s only)")
        skip = arr(m.weight)
        if skip.shape != (len(low), len(mean)):
            raise CExportError(f"the skip weight is {skip.shape}, the actor's needs ({len(low)}, {len(mean)})")
        if not np.isfinite(skip).all():
            raise CExportError("the skip weight has a non-finite entry")
    return ActorNet(mean, std, low, high, tuple(layers), skip, output)


def _floats(a: np.ndarray, indent: str = "    ", per_line: int = 8) -> str:
    # the shortest text that reads back as the same float32 (numpy's dragon4)
    items = [
        min(
            np.format_float_positional(np.float32(v), unique=True, trim="0"),
            np.format_float_scientific(np.float32(v), unique=True, trim="0"),
            key=len,
        )
        + "f"
        for v in np.ravel(a)
    ]
    return ",\n".join(indent + ", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line))


def _linear(name: str, weight: np.ndarray, bias: np.ndarray | None, src: str, dst: str) -> tuple[list[str], list[str]]:
    """The arrays and the body lines of ``dst = W·src (+ b)``, weights ``W{name}`` and bias ``B{name}``
    (None: no bias, the sum alone, as torch's bias-free Linear)."""
    n_out, n_in = weight.shape
    arrays = [] if bias is None else [f"static const float B{name}[{n_out}] = {{\n{_floats(bias)}\n}};"]
    if n_out >= NARROW:  # transposed: the sum of columns W[i] · x[i], every output its own lane
        arrays.append(f"static const float W{name}[{n_in} * {n_out}] = {{\n{_floats(weight.T)}\n}};")
        start = "0.0f" if bias is None else f"B{name}[j]"
        return arrays, [
            f"    /* Linear {n_in} -> {n_out} */",
            f"    float {dst}[{n_out}];",
            f"    for (int j = 0; j < {n_out}; ++j) {dst}[j] = {start};",
            f"    for (int i = 0; i < {n_in}; ++i) {{",
            f"        const float x = {src}[i];",
            f"        for (int j = 0; j < {n_out}; ++j) {dst}[j] += W{name}[i * {n_out} + j] * x;",
            "    }",
        ]
    # rows: dot products in LANES fixed partial sums, added pairwise
    full, row = n_in - n_in % LANES, f"W{name}[j * {n_in} + "
    arrays.append(f"static const float W{name}[{n_out} * {n_in}] = {{\n{_floats(weight)}\n}};")
    body = [
        f"    /* Linear {n_in} -> {n_out} */",
        f"    float {dst}[{n_out}];",
        f"    for (int j = 0; j < {n_out}; ++j) {{",
        f"        float s[{LANES}] = {{0}};",
        f"        for (int i = 0; i < {full}; i += {LANES})",
        f"            for (int l = 0; l < {LANES}; ++l) s[l] += {row}i + l] * {src}[i + l];",
    ]
    if full < n_in:
        body.append(f"        for (int i = {full}; i < {n_in}; ++i) s[i - {full}] += {row}i] * {src}[i];")
    body += [
        f"        for (int w = {LANES // 2}; w > 0; w /= 2)",
        "            for (int l = 0; l < w; ++l) s[l] += s[l + w];",
        f"        {dst}[j] = {'' if bias is None else f'B{name}[j] + '}s[0];",
        "    }",
    ]
    return arrays, body


def c_sources(net: ActorNet, labels: list[tuple[str, str]] | None = None, note: str = "") -> tuple[str, str]:
    """``policy.c`` and ``policy.h`` of the network; ``labels`` (name, unit) document the inputs."""
    n_obs, n_act = net.observations, net.actions
    flops = net.flops()
    head = [
        f"/* {line} */"
        for line in (
            f"Generated by grasp_twin.learning.cexport from the exported actor{': ' + note if note else ''}.",
            f"{net.parameters} parameters, {flops['total']} FLOP per call; C99, <math.h> only.",
        )
    ]
    inputs = "\n".join(f" *   obs[{i:2d}]  {n} [{u}]" for i, (n, u) in enumerate(labels or []))
    h = "\n".join(
        [
            *head,
            "#ifndef GRASP_POLICY_H",
            "#define GRASP_POLICY_H",
            "",
            f"#define GRASP_POLICY_OBSERVATIONS {n_obs}",
            f"#define GRASP_POLICY_ACTIONS {n_act}",
            "",
            "/* The policy: one observation (physical units, the env's order) to the motor voltages [V].",
            *([" * Observation entries:", inputs] if labels else []),
            " * voltage[0], voltage[1]: V_1, V_2 [V], within [low, high] of the action scaler. */",
            "void grasp_policy(const float *obs, double *voltage);",
            "",
            "#endif",
            "",
        ]
    )
    out = [*head, "#include <math.h>", f'#include "{H_NAME}"', ""]
    if any(lay.kind == "tanh" for lay in net.layers):  # only then: a ReLU network's C is as it was
        out += [TANH_C]
    out += [
        f"static const float MEAN[{n_obs}] = {{\n{_floats(net.mean)}\n}};",
        f"static const float STD[{n_obs}] = {{\n{_floats(net.std)}\n}};",
        f"static const float LOW[{n_act}] = {{\n{_floats(net.low)}\n}};",
        f"static const float HIGH[{n_act}] = {{\n{_floats(net.high)}\n}};",
        "",
    ]
    body = [f"    float z0[{n_obs}];", f"    for (int i = 0; i < {n_obs}; ++i) z0[i] = (obs[i] - MEAN[i]) / STD[i];"]
    if net.skip is not None:  # computed first: z0 is then untouched by any activation in place
        arrays, lines = _linear("S", net.skip, None, "z0", "zs")
        out += arrays
        body += ["    /* the skip path W_s z0 */", *lines[1:]]
    k, width = 0, n_obs
    for lay in net.layers:
        src = f"z{k}"
        if lay.kind == "linear":
            k += 1
            arrays, lines = _linear(str(k), lay.weight, lay.bias, src, f"z{k}")
            out += arrays
            body += lines
            width = lay.weight.shape[0]
        elif lay.kind == "relu":  # NaN stays NaN, as in torch
            body.append(f"    for (int j = 0; j < {width}; ++j) if ({src}[j] < 0.0f) {src}[j] = 0.0f;")
        else:
            body.append(f"    for (int j = 0; j < {width}; ++j) {src}[j] = grasp_tanh({src}[j]);")
    if net.skip is not None:  # torch's head(z) + skip(z0): two rounded sums, then one add
        body.append(f"    for (int j = 0; j < {n_act}; ++j) z{k}[j] += zs[j];")
    if net.output == "clip":  # comparisons, not fminf/fmaxf: a NaN stays NaN, as in torch.clamp
        body += [
            f"    for (int j = 0; j < {n_act}; ++j) {{",
            f"        const float p = z{k}[j];",
            "        voltage[j] = (double)(p < LOW[j] ? LOW[j] : p > HIGH[j] ? HIGH[j] : p);",
            "    }",
        ]
    else:
        body += [
            f"    for (int j = 0; j < {n_act}; ++j) {{",
            f"        const float a = tanhf(z{k}[j]);",
            "        voltage[j] = (double)(LOW[j] + (a + 1.0f) * 0.5f * (HIGH[j] - LOW[j]));",
            "    }",
        ]
    out += ["", "void grasp_policy(const float *obs, double *voltage)", "{", *body, "}", ""]
    return "\n".join(out), h


HARNESS = r"""/* Checks and timing around grasp_policy (not part of the exported files). */
#define _POSIX_C_SOURCE 199309L
#include <time.h>
#include "policy.h"

const char grasp_policy_build_key[] = "@KEY@";

void grasp_policy_batch(const float *obs, double *voltage, long n)
{
    for (long k = 0; k < n; ++k)
        grasp_policy(obs + k * GRASP_POLICY_OBSERVATIONS, voltage + k * GRASP_POLICY_ACTIONS);
}

/* ns[k]: the k-th of n calls on the same observation, timed by CLOCK_MONOTONIC inside C [ns]. */
void grasp_policy_time(const float *obs, double *voltage, long n, double *ns)
{
    struct timespec a, b;
    for (long k = 0; k < n; ++k) {
        clock_gettime(CLOCK_MONOTONIC, &a);
        grasp_policy(obs, voltage);
        clock_gettime(CLOCK_MONOTONIC, &b);
        ns[k] = (double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec);
    }
}
"""


@dataclass(frozen=True)
class CPolicy:
    """A compiled C policy, loaded with ctypes."""

    lib: ctypes.CDLL
    observations: int
    actions: int
    path: Path
    """The shared library [file]."""

    def batch(self, obs: np.ndarray) -> np.ndarray:
        """Volts [n, actions] for observations [n, observations], one C call per row."""
        x = np.ascontiguousarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.observations:
            raise ValueError(f"observations of shape {x.shape}, the policy takes (n, {self.observations})")
        v = np.empty((len(x), self.actions))
        self.lib.grasp_policy_batch(x.ctypes.data, v.ctypes.data, len(x))
        return v

    def time_inside(self, obs: np.ndarray, calls: int) -> np.ndarray:
        """Times of ``calls`` calls on one observation, measured inside C [s]."""
        x = np.ascontiguousarray(obs, dtype=np.float32).reshape(self.observations)
        v, ns = np.empty(self.actions), np.empty(calls)
        self.lib.grasp_policy_time(x.ctypes.data, v.ctypes.data, calls, ns.ctypes.data)
        return ns * 1e-9


def _header_sizes(header: str) -> tuple[int, int]:
    sizes = {}
    for line in header.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "#define" and parts[1].startswith("GRASP_POLICY_") and parts[2].isdigit():
            sizes[parts[1]] = int(parts[2])
    try:
        return sizes["GRASP_POLICY_OBSERVATIONS"], sizes["GRASP_POLICY_ACTIONS"]
    except KeyError as exc:
        raise CExportError(f"the header defines no {exc.args[0]}") from None


def library_path(source: str, header: str) -> tuple[str, Path]:
    """The build key of these sources (with the harness, compiler, flags and CPU) and its library in the cache."""
    key = _digest(source, header, HARNESS, *build_parts(c_flags()))
    return key, cache_root() / f"policy-{key}" / "libgrasp_policy.so"


def build_library(source: str, header: str, where: str = "the generated policy") -> CPolicy:
    """Compile ``source`` (a ``policy.c``) with ``header`` and the harness into a cached
    library, or reuse the cached one that holds this build's key; ``where`` names the
    source in errors. Raises :class:`CExportError` if gcc refuses it."""
    n_obs, n_act = _header_sizes(header)
    key, lib = library_path(source, header)
    folder = lib.parent

    def compile_() -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for name, text in ((C_NAME, source), (H_NAME, header), ("harness.c", HARNESS.replace("@KEY@", key))):
            write_text_atomic(folder / name, text)
        with atomic_path(lib, suffix=".so") as tmp:
            cmd = [CC, *c_flags(), str(folder / C_NAME), str(folder / "harness.c"), "-o", str(tmp), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                first = next((ln for ln in proc.stderr.splitlines() if "error" in ln), proc.stderr.strip()[:200])
                raise CExportError(f"{where} does not compile: {first.replace(str(folder) + '/', '')}")
        write_manifest(lib, key)  # after the library is in place: what verified() checks before CDLL

    if not verified(lib, key, "the policy's library"):  # missing, stale, foreign, edited or truncated
        compile_()
    handle = ctypes.CDLL(str(lib))
    got = ctypes.c_char_p(ctypes.addressof(ctypes.c_char.in_dll(handle, "grasp_policy_build_key"))).value
    if got != key.encode():
        raise CExportError(f"{lib} holds build {got!r}, not {key!r}; remove it")
    handle.grasp_policy_batch.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
    handle.grasp_policy_time.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p]
    handle.grasp_policy.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    for f in (handle.grasp_policy_batch, handle.grasp_policy_time, handle.grasp_policy):
        f.restype = None
    return CPolicy(handle, n_obs, n_act, lib)


def check_observations(net: ActorNet, n: int = 4096, seed: int = 0) -> np.ndarray:
    """Observations around the scaler: N(mean, (3·std)²) per entry, so some saturate the tanh [physical units]."""
    rng = np.random.default_rng(seed)
    return rng.normal(net.mean, 3.0 * net.std, (n, net.observations)).astype(np.float32)


def exact_and_bound(net: ActorNet, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The network in float64 on float32 inputs (its weights are float32 numbers, so this is
    the exact policy up to 1e-16) and a bound on how far any float32 evaluation in any
    summation order can be from it, per action [V].

    The standard forward-error bound of a rounded dot product, propagated layer by layer:
    a linear layer of fan-in n gives e_out = |W|·e_in + (n + 1)·u·(|W|·|z| + |b|) (u = 2⁻²⁴,
    one rounding per multiply-add and the bias), ReLU is 1-Lipschitz, a hidden tanh is
    1-Lipschitz and adds its evaluation's error (:data:`TANH_MAX_ERROR`, which covers both
    the C's approximation and torch's tanh, ≤ a few u), the head's tanh scales
    the error by its largest slope within it (sech², the mean value theorem) and adds 4u,
    the standardisation adds 2u·|z| and the rescale (high − low)/2 and 2u of the volts. The skip
    path is a bias-free layer of fan-in n on z₀ (n·u·|W_s|·|z₀|), its add to the head one more
    rounding; the clip output is exact and 1-Lipschitz, so the head's error is the volts'. It is a
    worst case (a real sum errs ~√n·u), so it accepts every correct summation order and still
    refuses a wrong weight, index or activation, which errs by volts."""
    u = UNIT_ROUNDOFF
    z = (np.asarray(observations, np.float64) - net.mean.astype(np.float64)) / net.std.astype(np.float64)
    e = 2.0 * u * np.abs(z)
    if net.skip is not None:
        ws = net.skip.astype(np.float64)
        zs, es = z @ ws.T, e @ np.abs(ws).T + ws.shape[1] * u * (np.abs(z) @ np.abs(ws).T)
    for lay in net.layers:
        if lay.kind == "linear":
            w, b = lay.weight.astype(np.float64), lay.bias.astype(np.float64)
            mag = np.abs(z) @ np.abs(w).T + np.abs(b)
            z = z @ w.T + b
            e = e @ np.abs(w).T + (w.shape[1] + 1) * u * mag
        elif lay.kind == "relu":
            z = np.maximum(z, 0.0)
        else:
            # |f(a) − tanh(b)| ≤ |f(a) − tanh(a)| + |a − b|: the approximation's error, then 1-Lipschitz
            z, e = np.tanh(z), e + TANH_MAX_ERROR
    if net.skip is not None:
        z, e = z + zs, e + es + u * (np.abs(z) + np.abs(zs))
    if net.output == "clip":
        return np.clip(z, net.low.astype(np.float64), net.high.astype(np.float64)), e
    y = np.tanh(z)
    # mean value theorem: |tanh(a) − tanh(b)| ≤ |a − b|·sech²(c) at the c of [a − e, a + e] nearest 0
    e = e / np.cosh(np.maximum(np.abs(z) - e, 0.0)) ** 2 + 4.0 * u
    half = (net.high.astype(np.float64) - net.low.astype(np.float64)) / 2.0
    v = net.low.astype(np.float64) + (y + 1.0) * half
    return v, e * half + 2.0 * u * np.abs(v)


def check_c(policy: CPolicy, module, observations: np.ndarray) -> float:
    """Largest |C − torch| over the observations [V] (``module``: the actor in torch)."""
    return check_c_bounded(policy, module, observations)["c_max_diff_V"]


def check_c_bounded(policy: CPolicy, module, observations: np.ndarray) -> dict[str, float]:
    """C and torch (``module``, the actor) against the exact policy and its float32 rounding bound
    (:func:`exact_and_bound`): the largest |C − torch| [V], each runtime's largest
    error [V], and the largest error as a share of the bound at that observation [–]
    (≤ 1 for a correct float32 evaluation)."""
    import torch

    x = np.ascontiguousarray(observations, dtype=np.float32)
    with torch.no_grad():
        ts = module(torch.from_numpy(x)).numpy().astype(np.float64)
    c = policy.batch(x)
    exact, bound = exact_and_bound(actor_net(module), x)
    return {
        "c_max_diff_V": float(np.abs(c - ts).max()),
        "c_max_err_V": float(np.abs(c - exact).max()),
        "torch_max_err_V": float(np.abs(ts - exact).max()),
        "max_bound_V": float(bound.max()),
        "c_err_over_bound": float((np.abs(c - exact) / bound).max()),
        "torch_err_over_bound": float((np.abs(ts - exact) / bound).max()),
    }


def card_sources(net: ActorNet, card: dict) -> tuple[str, str]:
    """The C source and header that a policy card's network generates: the inputs named from the
    card's observation variant and window, the card's stage as the note (what :func:`export_c`
    writes, and what a folder's own ``policy.c`` must equal to be compiled)."""
    from grasp_twin.model.task.history import input_labels

    return c_sources(
        net, input_labels(card.get("observation", "full"), int(card.get("history", 0))), str(card.get("stage", ""))
    )


def write_c_export(
    module, out: Path, observations: np.ndarray, variant: str = "full", note: str = "", history: int = 0
) -> dict[str, float | int]:
    """Generate, compile and check the C export of ``module`` (the actor read from its weights file)
    against it on ``observations`` plus :func:`check_observations`; then write
    ``policy.c`` and ``policy.h`` into ``out`` (atomically; nothing is written if the check
    fails). ``history``: the inputs are a window of that many slots (their names in the header).
    Returns the check's figures for the card's ``export_check``."""
    from grasp_twin.model.task.history import input_labels

    net = actor_net(module)
    source, header = c_sources(net, input_labels(variant, history), note)
    obs = np.concatenate([np.asarray(observations, np.float32).reshape(-1, net.observations), check_observations(net)])
    check = check_c_bounded(build_library(source, header), module, obs)
    for who in ("c", "torch"):  # each within float32 rounding of the exact policy
        if not check[f"{who}_err_over_bound"] <= 1.0:
            raise CExportError(
                f"the {'C export' if who == 'c' else 'torch policy'} is "
                f"{check[f'{who}_max_err_V']:.3g} V from the exact (float64) policy, beyond "
                f"float32 rounding ({check[f'{who}_err_over_bound']:.3g} × the bound)"
            )
    write_text_atomic(out / H_NAME, header)
    write_text_atomic(out / C_NAME, source)
    return check | {
        "c_checked_observations": len(obs),
        "c_against": "policy.safetensors (in torch)",
        "c_build": describe(c_flags()),
    }


def export_c(folder: str | Path, for_commit: bool = False) -> dict:
    """(Re)write the C export of the policy in ``folder`` (``policy.safetensors``, ``card.json``)
    and record it in the card: ``files`` and ``export_check`` gain the C entries.
    ``for_commit``: a policy to be committed keeps the check's figures but not the 1 MB of
    generated source (the C files are removed, the card's ``c_export`` says how to make them).
    Raises :class:`learning.policy.PolicyError` for a folder without a valid policy."""
    import json

    from grasp_twin.model.atomic import write_json_atomic

    from .policy import PolicyError, load_policy

    folder = Path(folder)
    policy = load_policy(folder)
    if not folder.is_dir():
        raise PolicyError(f"{folder} is not a policy folder (policy.safetensors and card.json)")
    card = policy.card
    try:
        checks = write_c_export(
            policy.net,
            folder,
            np.empty((0, policy.observations), np.float32),
            card.get("observation", "full"),
            note=str(card.get("stage", "")),
            history=int(card.get("history", 0)),
        )
    except CExportError as exc:
        raise PolicyError(f"{folder / 'policy.safetensors'}: {exc}") from None
    card = card | {
        "files": card.get("files", {}) | {"c_source": C_NAME, "c_header": H_NAME},
        "export_check": card.get("export_check", {}) | checks,
    }
    if for_commit:
        (folder / C_NAME).unlink()
        (folder / H_NAME).unlink()
        card["files"] = {k: v for k, v in card["files"].items() if k not in ("c_source", "c_header")}
        card["c_export"] = (
            f"generated, not committed (1 MB of C): grasp export-c --policy {folder} writes {C_NAME} and {H_NAME}"
        )
    else:
        card.pop("c_export", None)
    write_json_atomic(folder / "card.json", card, default=str)
    return json.loads((folder / "card.json").read_text())
