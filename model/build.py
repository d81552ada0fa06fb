"""Compile-once cache for the generated simulators.

Each build lives in its own folder under the cache root (``$GRASP_CACHE_DIR``, default
``~/.cache/grasp-twin``), named by the model key (parameter digest and options) and a
hash of the generated source, the compiler flags and the CPU: a different model or
parameter set never overwrites another build's files, and a second process loads the
existing library without rebuilding. Files are written to a temporary name and renamed,
so a crash or a concurrent build never leaves a half-written library behind.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import subprocess
import sys
import sysconfig
from importlib.machinery import ExtensionFileLoader
from pathlib import Path
from types import ModuleType

from .atomic import atomic_path, write_text_atomic
from .dynamics import GraspModel
from .kernels import c_extension_source, c_header, c_source, numba_source

# The kernel itself is C99 and warning-free under -Wall -Wextra -Werror (tests compile it
# so); the binding around it needs Python.h, which is C11. -freciprocal-math turns
# divisions by constants into multiplications and -ffp-contract=fast allows FMAs, as
# Numba's fastmath does; finite-math is not assumed, so the NaN checks stay valid, and
# neither signed zeros nor traps matter to sign() (comparisons treat −0 as 0).
# 512-bit vectors with blocks of 16 trajectories measured fastest on this machine's AVX-512.
C_FLAGS = ("-std=c11", "-O3", "-march=native", "-mprefer-vector-width=512", "-fno-math-errno",
           "-freciprocal-math", "-ffp-contract=fast", "-fno-trapping-math", "-fno-signed-zeros",
           "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror")
BLOCK = 16


def cache_root() -> Path:
    return Path(os.environ.get("GRASP_CACHE_DIR", Path.home() / ".cache" / "grasp-twin"))


def _cpu_tag() -> str:
    try:
        flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + flags


def _digest(*parts: str) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


def write_c_sources(model: GraspModel, out: Path) -> list[Path]:
    """Write ``grasp_twin.c`` and ``grasp_twin.h`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    files = [(out / "grasp_twin.c", c_source(model)), (out / "grasp_twin.h", c_header(model, BLOCK))]
    for path, text in files:
        write_text_atomic(path, text)
    return [p for p, _ in files]


def build_c(model: GraspModel) -> ModuleType:
    """The compiled CPython module of the generated simulator, compiling it on first use."""
    src, hdr, ext = c_source(model), c_header(model, BLOCK), c_extension_source()
    include = sysconfig.get_paths()["include"]
    key = _digest(src, hdr, ext, " ".join(C_FLAGS), include, _cpu_tag())
    folder = cache_root() / f"c-{model.key()}-{key}"
    lib = folder / ("grasp_twin_ext" + sysconfig.get_config_var("EXT_SUFFIX"))
    if not lib.exists():
        write_c_sources(model, folder)
        write_text_atomic(folder / "grasp_twin_ext.c", ext)
        with atomic_path(lib) as tmp:
            cmd = ["gcc", *C_FLAGS, f"-I{include}", str(folder / "grasp_twin_ext.c"), "-o", str(tmp), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"compiling the generated simulator failed ({' '.join(cmd)}):\n{proc.stderr}")
    loader = ExtensionFileLoader("grasp_twin_ext", str(lib))
    spec = importlib.util.spec_from_file_location("grasp_twin_ext", lib, loader=loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def load_numba(model: GraspModel) -> ModuleType:
    """The generated Numba module for ``model`` (source cached on disk so njit can cache too)."""
    src = numba_source(model)
    key = _digest(src, _cpu_tag())
    name = f"grasp_numba_{key}"
    if name in sys.modules:
        return sys.modules[name]
    folder = cache_root() / f"numba-{model.key()}-{key}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.py"
    if not path.exists():
        write_text_atomic(path, src)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module
