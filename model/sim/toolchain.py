"""The C compiler, its flags, and the key of what it builds on this machine.

Two builds of the generated C exist, chosen by ``GRASP_PORTABLE``:

- **native** (default): ``-O3 -march=native -mprefer-vector-width=512`` and the contractions
  each module allows (fused multiply-adds; for the simulator, reciprocal divisions). Fastest
  here, and its floating-point results depend on the CPU: on a machine with other vector
  units the same source rounds differently (within float rounding, never more).
- **portable** (``GRASP_PORTABLE=1``): ``-O3 -march=x86-64-v2`` on x86-64 (gcc's default
  target elsewhere) with ``-ffp-contract=off`` and no reciprocal or fast-math flag: IEEE
  arithmetic in source order, the same on every CPU that runs it, libm's functions (the
  machine's glibc) aside. Slower where wide vectors and FMAs paid (``grasp bench sim``).

Every compiled artifact (the simulator's extension, a policy's library) is keyed by
:func:`build_parts`: the compiler's identity (``gcc --version`` and its target), the flags,
and the CPU's architecture and feature flags. A cache or folder copied from a machine that
differs in any of them holds another key and is rebuilt here, never run.

A library is loaded only if it is byte for byte what a build here wrote: after a successful
build, :func:`write_manifest` records the key and the file's SHA-256 beside it, and
:func:`verified` checks both before anything maps the file. An edited, truncated, foreign
or unrecorded library is rebuilt (with a warning where a file was there), never loaded.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import shutil
import subprocess
import warnings
from pathlib import Path

from ..atomic import write_json_atomic

CC = "gcc"
PORTABLE_ENV = "GRASP_PORTABLE"
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")


class ToolchainError(RuntimeError):
    """No usable C compiler, or a build setting that cannot be read."""


def env_switch(name: str, on: str, off: str) -> bool:
    """An on/off environment variable (1/true/yes/on; unset, 0/false/no/off), or a
    :class:`ToolchainError` naming the variable, its value and what 1 and 0 mean."""
    value = os.environ.get(name, "").strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise ToolchainError(f"{name}={os.environ[name]!r} is not a switch: use 1 ({on}) or 0 ({off})")


def portable() -> bool:
    """Whether ``GRASP_PORTABLE`` asks for the portable build."""
    return env_switch(PORTABLE_ENV, "portable build", "native build")


def arch_flags(portable_build: bool | None = None) -> tuple[str, ...]:
    """Target and optimisation flags of the chosen build (``None``: read ``GRASP_PORTABLE``)."""
    if portable() if portable_build is None else portable_build:
        # x86-64-v2 (SSE4.2, POPCNT) runs on every x86-64 CPU of the last fifteen years
        target = ("-march=x86-64-v2",) if platform.machine() in ("x86_64", "AMD64") else ()
        return ("-O3", *target, "-ffp-contract=off")
    # 512-bit vectors measured fastest on an AVX-512 machine; gcc ignores the preference elsewhere
    return ("-O3", "-march=native", "-mprefer-vector-width=512")


@functools.cache
def compiler_id(cc: str = CC) -> str:
    """The compiler's identity: the first line of ``cc --version`` and its target triple."""
    if shutil.which(cc) is None:
        raise ToolchainError(f"no C compiler: {cc!r} is not on PATH (the generated simulator and policies need gcc)")
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[:1]
    target = subprocess.run([cc, "-dumpmachine"], capture_output=True, text=True).stdout.strip()
    return f"{version[0] if version else cc} | {target}"


def cpu_features() -> str:
    """This CPU's architecture and its sorted feature flags (``/proc/cpuinfo``; the
    architecture alone where that file is missing)."""
    try:
        line = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    except OSError:
        line = ""
    return platform.machine() + ":" + " ".join(sorted(line.partition(":")[2].split()))


def build_parts(flags: tuple[str, ...]) -> tuple[str, ...]:
    """What a build's key must hold besides its sources: compiler, flags, CPU."""
    return (compiler_id(), " ".join(flags), cpu_features())


def describe(flags: tuple[str, ...]) -> str:
    """One line naming the build (for benchmarks and cards)."""
    return f"{'portable' if portable() else 'native'} build: {CC} {' '.join(flags)}"


def _manifest(lib: Path) -> Path:
    return lib.with_name(lib.name + ".manifest.json")


def file_digest(path: Path) -> str | None:
    """SHA-256 of a file's bytes, or None if it cannot be read."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def write_manifest(lib: Path, key: str) -> None:
    """Record a library just built: its key, its SHA-256 and its size (written after the library)."""
    write_json_atomic(_manifest(lib), {"key": key, "sha256": file_digest(lib), "bytes": lib.stat().st_size})


def verified(lib: Path, key: str, what: str = "library") -> bool:
    """Whether ``lib`` is the build with this key exactly as it was written here (its manifest's
    key and digest), checked without loading it. A file that is there but fails the check
    gets a warning naming why; it is to be rebuilt, never loaded."""
    lib = Path(lib)
    if not lib.exists():
        return False
    try:
        record = json.loads(_manifest(lib).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        record = None
    if not isinstance(record, dict):
        why = "has no readable manifest"
    elif record.get("key") != key:
        why = f"is recorded as build {record.get('key')!r}, not {key!r}"
    elif record.get("sha256") != file_digest(lib):
        why = f"is not the file its build wrote ({lib.stat().st_size} bytes, {record.get('bytes')} recorded)"
    else:
        return True
    warnings.warn(f"{what} {lib} {why}: rebuilding it", RuntimeWarning, stacklevel=3)
    return False
