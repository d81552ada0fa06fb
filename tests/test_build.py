"""Build-cache integrity: a cached library or generated module is used only if it is the
build made for this model (its embedded key); anything else is rebuilt, never loaded."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from grasp_twin.model import ModelOptions, make_simulator
from grasp_twin.model.sim.build import build_c, load_numba
from grasp_twin.model.sim.toolchain import verified


def _holds_key(path: Path, key: str) -> bool:
    """Whether the file is the build with this key as its manifest records it (warnings kept quiet)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return verified(path, key)


def test_a_foreign_or_garbage_library_is_rebuilt_not_loaded(tmp_path, monkeypatch, sims, moving_case):
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "a"))
    ext = build_c(ModelOptions())
    lib, key = ext.__file__, ext.BUILD_KEY
    stick = build_c(ModelOptions(friction="stick-slip"))
    assert stick.BUILD_KEY != key and _holds_key(lib_path := Path(lib), key)
    # another build's library put in its place (renamed onto it, as a writer would: this
    # process has the library mapped, and overwriting a mapped file in place corrupts it)
    shutil.copyfile(stick.__file__, lib + ".foreign")
    os.replace(lib + ".foreign", lib)
    assert not _holds_key(lib_path, key)
    again = build_c(ModelOptions())
    assert again.__file__ == lib and again.BUILD_KEY == key and _holds_key(lib_path, key)
    # a garbage file where the library should be, in a cache this process never loaded from
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "b"))
    fresh = lib.replace(str(tmp_path / "a"), str(tmp_path / "b"))
    Path(fresh).parent.mkdir(parents=True)
    Path(fresh).write_bytes(b"\x7fELF not really a library")
    built = build_c(ModelOptions())
    assert built.__file__ == fresh and built.BUILD_KEY == key and _holds_key(Path(fresh), key)
    # a damaged file that holds the key in its bytes (what the old check looked for): no manifest, rebuilt
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "c"))
    damaged = Path(lib.replace(str(tmp_path / "a"), str(tmp_path / "c")))
    damaged.parent.mkdir(parents=True)
    damaged.write_bytes(b"\x7fELF truncated " + key.encode())
    with pytest.warns(RuntimeWarning, match="no readable manifest"):
        assert build_c(ModelOptions()).BUILD_KEY == key and damaged.stat().st_size > 10_000
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "b"))
    sim = make_simulator("c")
    assert sim.library_path == fresh
    x0, U = moving_case  # no velocity crosses zero: the backends agree to round-off
    X, ref = sim.rollout(x0, U[:5]), sims["casadi"].rollout(x0, U[:5])
    assert np.max(np.abs(X - ref) / np.abs(ref)) < 1e-6
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.parametrize("damage", ["truncated", "edited"])
def test_a_library_that_is_not_what_its_build_wrote_is_rebuilt_before_it_is_mapped(tmp_path, monkeypatch, damage):
    """A library cut short (which used to die with SIGBUS when mapped) or edited in place (which
    used to load and change the physics) with its manifest intact: the digest refuses it, it is
    rebuilt with a warning, and the rebuilt one computes the model."""
    import shutil as sh

    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "a"))
    built = Path(build_c(ModelOptions()).__file__)
    # a copy in a cache this process never mapped (damaging a mapped file would hit this process)
    sh.copytree(built.parent, tmp_path / "b" / built.parent.name)
    lib = tmp_path / "b" / built.parent.name / built.name
    data = lib.read_bytes()
    lib.write_bytes(data[:24_800] if damage == "truncated" else data[:-64] + bytes(64))
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "b"))
    with pytest.warns(RuntimeWarning, match="is not the file its build wrote"):
        again = build_c(ModelOptions())
    assert again.__file__ == str(lib) and lib.read_bytes() != data[:24_800] and len(lib.read_bytes()) > 24_800


def test_an_edited_numba_module_is_rewritten_before_it_is_imported(tmp_path, monkeypatch):
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "a"))
    mod = load_numba(ModelOptions())
    path = Path(mod.__file__)
    src = path.read_text()
    assert f'BUILD_KEY = "{mod.BUILD_KEY}"' in src and str(tmp_path / "a") in str(path)
    # in a cache this process never loaded from: an edit that would silently change the
    # physics (10 substeps per control step) and a foreign module (another structure's)
    other = Path(load_numba(ModelOptions(friction="stick-slip")).__file__)
    for root, text in (("b", src.replace("SUBSTEPS = 500", "SUBSTEPS = 10")), ("c", other.read_text())):
        monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / root))
        there = Path(str(path).replace(str(tmp_path / "a"), str(tmp_path / root)))
        there.parent.mkdir(parents=True)
        there.write_text(text)
        again = load_numba(ModelOptions())
        assert again.__file__ == str(there) and there.read_text() == src, root
        assert again.SUBSTEPS == 500 and again.BUILD_KEY == mod.BUILD_KEY and again is not mod
    # edited after it was loaded: the file is restored on the next load
    path.write_text(src.replace("SUBSTEPS = 500", "SUBSTEPS = 10"))
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "a"))
    assert load_numba(ModelOptions()) is mod and path.read_text() == src


@pytest.mark.parametrize("what", ["c", "numba"])
def test_a_new_plant_builds_nothing(tmp_path, monkeypatch, what):
    from grasp_twin.model import GraspParams

    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path))
    make_simulator(what)
    before = sorted(p.name for p in tmp_path.iterdir())
    sim = make_simulator(what, params=GraspParams(R=7.0, b_m=0.0))
    sim.set_params(GraspParams(k_v=0.04))
    assert sorted(p.name for p in tmp_path.iterdir()) == before and len(before) == 1


def test_the_numba_baseline_reads_no_cache_or_bytecode_it_did_not_make(tmp_path, monkeypatch):
    """Numba's cache index files are pickles, loaded as code: off unless GRASP_NUMBA_CACHE=1; and
    the module runs from the source generated in this process, so a planted .pyc is never read."""
    import shutil as sh

    from grasp_twin.model.sim.build import numba_cache

    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "a"))
    monkeypatch.delenv("GRASP_NUMBA_CACHE", raising=False)
    assert not numba_cache()
    mod = load_numba(ModelOptions(friction="viscous"))
    assert mod.CACHE is False and "cache=CACHE" in Path(mod.__file__).read_text()
    # the same build's folder elsewhere, with bytecode and a Numba index planted beside the source
    there = tmp_path / "b" / Path(mod.__file__).parent.name
    sh.copytree(Path(mod.__file__).parent, there)
    (there / "__pycache__").mkdir(exist_ok=True)
    for name in (Path(mod.__file__).stem + ".cpython-311.pyc", "control_step-1.py311.nbi"):
        (there / "__pycache__" / name).write_bytes(b"planted: this raises if it is ever read")
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "b"))
    again = load_numba(ModelOptions(friction="viscous"))
    assert again.__file__ == str(there / Path(mod.__file__).name) and again.BUILD_KEY == mod.BUILD_KEY
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    eq = equilibrium()
    X = make_simulator("numba", options=ModelOptions(friction="viscous")).rollout(eq.x, np.tile(eq.u, (2, 1)))
    assert np.allclose(X[-1], eq.x, rtol=1e-9)  # the kernels run and hold the rest: nothing planted was read
    monkeypatch.setenv("GRASP_NUMBA_CACHE", "1")
    cached = load_numba(ModelOptions(friction="viscous"))  # another build: its source says CACHE = True
    assert cached.CACHE is True and cached.BUILD_KEY != mod.BUILD_KEY
    monkeypatch.setenv("GRASP_NUMBA_CACHE", "maybe")
    with pytest.raises(RuntimeError, match="GRASP_NUMBA_CACHE='maybe' is not a switch"):
        numba_cache()
