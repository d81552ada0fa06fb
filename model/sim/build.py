"""Compile-once cache for the generated simulators, checked on every load.

The generated code takes the plant as data (:mod:`model.symbolic.coefficients`), so a build depends
on the model's structure (:class:`ModelOptions`) alone: every parameter set of one
structure shares one library. Each build lives in its own folder under the cache root
(``$GRASP_CACHE_DIR``, default ``~/.cache/grasp-twin``), named by the options and a build
key, a hash of the generated source, the compiler's identity, its flags and the CPU's
feature set (:mod:`model.sim.toolchain`; ``GRASP_PORTABLE=1`` selects the portable build). The key is embedded
in what is built (``BUILD_KEY`` in the C extension and in the generated Numba module); a
library is loaded only if the manifest written after its build names this key and its
SHA-256 (:func:`model.sim.toolchain.verified`): a stale, foreign, edited, truncated or garbage
file is rebuilt, never loaded. Files are written to a temporary name and renamed
(:mod:`model.atomic`), so a crash or a concurrent build never leaves a half-written
library behind.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
from importlib.machinery import ExtensionFileLoader
from pathlib import Path
from types import ModuleType

from ..atomic import atomic_path, write_text_atomic
from ..symbolic.coefficients import kernel_forms
from ..symbolic.dynamics import GraspModel, ModelOptions
from .kernels import c_extension_source, c_header, c_source, numba_source
from .toolchain import CC, arch_flags, build_parts, cpu_features, env_switch, portable, verified, write_manifest

# The kernel itself is C99 and warning-free under -Wall -Wextra -Werror (tests compile it
# so); the binding around it needs Python.h, which is C11. In the native build,
# -freciprocal-math turns divisions by constants into multiplications and
# -ffp-contract=fast allows FMAs, as Numba's fastmath does; finite-math is not assumed, so
# the NaN checks stay valid, and neither signed zeros nor traps matter to sign()
# (comparisons treat −0 as 0). The portable build keeps IEEE arithmetic in source order.
NATIVE_MATH = ("-freciprocal-math", "-ffp-contract=fast", "-fno-trapping-math", "-fno-signed-zeros")
BLOCK = 16
"""Trajectories a block of the batched kernel [–] (16 measured fastest with AVX-512)."""


def c_flags(portable_build: bool | None = None) -> tuple[str, ...]:
    """gcc's flags for the simulator's extension (``None``: the build ``GRASP_PORTABLE`` names)."""
    portable_build = portable() if portable_build is None else portable_build
    # -fno-trapping-math changes no result (nothing here reads the FP exception flags), and
    # without it gcc does not vectorise the batch's selects: the portable build keeps it
    math = ("-fno-trapping-math",) if portable_build else NATIVE_MATH
    return (
        "-std=c11",
        *arch_flags(portable_build),
        "-fno-math-errno",
        *math,
        "-fPIC",
        "-shared",
        "-Wall",
        "-Wextra",
        "-Werror",
    )


def cache_root() -> Path:
    return Path(os.environ.get("GRASP_CACHE_DIR", Path.home() / ".cache" / "grasp-twin"))


def _digest(*parts: str) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


def _options(of: GraspModel | ModelOptions | None) -> ModelOptions:
    if of is None:
        return ModelOptions()
    return of.options if isinstance(of, GraspModel) else of


def write_c_sources(of: GraspModel | ModelOptions | None, out: Path) -> list[Path]:
    """Write ``grasp_twin.c`` and ``grasp_twin.h`` of the model's structure into ``out``."""
    forms = kernel_forms(_options(of))
    out.mkdir(parents=True, exist_ok=True)
    files = [(out / "grasp_twin.c", c_source(forms)), (out / "grasp_twin.h", c_header(forms, BLOCK))]
    for path, text in files:
        write_text_atomic(path, text)
    return [p for p, _ in files]


#: Extension modules loaded in this process, by library path (a path is loaded once).
_LOADED: dict[str, ModuleType] = {}


def _compile(options: ModelOptions, folder: Path, lib: Path, key: str, include: str, flags: tuple[str, ...]) -> None:
    write_c_sources(options, folder)
    write_text_atomic(folder / "grasp_twin_ext.c", c_extension_source(key))
    with atomic_path(lib) as tmp:
        cmd = [CC, *flags, f"-I{include}", str(folder / "grasp_twin_ext.c"), "-o", str(tmp), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the generated simulator failed ({' '.join(cmd)}):\n{proc.stderr}")
    write_manifest(lib, key)  # after the library is in place: what verified() checks before a load


def _load_extension(lib: Path) -> ModuleType:
    loader = ExtensionFileLoader("grasp_twin_ext", str(lib))
    spec = importlib.util.spec_from_file_location("grasp_twin_ext", lib, loader=loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def build_c(of: GraspModel | ModelOptions | None = None) -> ModuleType:
    """The compiled CPython module of the generated simulator of a structure (a model's
    options), compiling it on first use, or when the cached library is not this build."""
    options = _options(of)
    forms = kernel_forms(options)
    src, hdr = c_source(forms), c_header(forms, BLOCK)
    include = sysconfig.get_paths()["include"]
    flags = c_flags()
    key = _digest(src, hdr, c_extension_source(""), include, *build_parts(flags))
    folder = cache_root() / f"c-{options.key()}-{key}"
    lib = folder / ("grasp_twin_ext" + sysconfig.get_config_var("EXT_SUFFIX"))
    if not verified(lib, key, "the simulator's library"):  # missing, stale, foreign, edited or truncated
        _compile(options, folder, lib, key, include, flags)
    module = _LOADED.get(str(lib))
    if module is None:
        module = _load_extension(lib)
    if getattr(module, "BUILD_KEY", None) != key:
        raise RuntimeError(f"{lib} holds build {getattr(module, 'BUILD_KEY', None)!r}, not {key!r}; remove it")
    _LOADED[str(lib)] = module
    return module


NUMBA_CACHE_ENV = "GRASP_NUMBA_CACHE"


def numba_cache() -> bool:
    """Whether ``GRASP_NUMBA_CACHE=1`` asks Numba to keep the baseline's machine code on disk.
    Off by default: Numba's cache index files are pickles, loaded as code, so a cache folder
    anyone else can write to could run theirs; on, the first call of a process skips a few
    seconds of compiling."""
    return env_switch(NUMBA_CACHE_ENV, "Numba's cache on disk", "compiled in memory")


def load_numba(of: GraspModel | ModelOptions | None = None) -> ModuleType:
    """The generated Numba module of a structure. Its source is written to the cache folder
    (Numba's own cache, when :func:`numba_cache` is on, sits beside it) but executed from the
    source generated here, so neither an edited file nor a planted bytecode file runs."""
    forms = kernel_forms(_options(of))
    cache = numba_cache()
    key = _digest(numba_source(forms, "", cache), cpu_features())
    src = numba_source(forms, key, cache)
    folder = cache_root() / f"numba-{_options(of).key()}-{key}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"grasp_numba_{key}.py"
    # one module name per file: a module is never imported twice under one name (Numba's
    # dispatchers do not survive being dropped and re-created in one process)
    name = f"grasp_numba_{key}_{_digest(str(path.resolve()))[:8]}"
    try:
        current = path.read_text()
    except (OSError, UnicodeDecodeError):
        current = None
    if current != src:  # missing, stale, foreign or edited; so is what Numba cached from it
        shutil.rmtree(folder / "__pycache__", ignore_errors=True)
        write_text_atomic(path, src)
    module = sys.modules.get(name)
    if module is None:
        module = ModuleType(name)
        module.__file__ = str(path)  # Numba's cache locator finds the source (and its cache) by it
        sys.modules[name] = module
        try:
            exec(compile(src, str(path), "exec"), module.__dict__)  # the generated text, no .pyc read
        except BaseException:
            del sys.modules[name]
            raise
    if getattr(module, "BUILD_KEY", None) != key:
        raise RuntimeError(f"{path} holds build {getattr(module, 'BUILD_KEY', None)!r}, not {key!r}")
    return module
