"""The native and portable builds, and build keys that a cache from another machine cannot match."""

import numpy as np
import pytest

from grasp_twin.learning import cexport
from grasp_twin.model import ModelOptions, make_simulator
from grasp_twin.model.sim import build as simbuild
from grasp_twin.model.sim import toolchain


@pytest.mark.parametrize("flags", [simbuild.c_flags, cexport.c_flags], ids=["simulator", "policy"])
def test_the_portable_build_targets_no_native_cpu_and_contracts_nothing(flags):
    native, portable = flags(False), flags(True)
    assert "-march=native" in native and "-ffp-contract=fast" in native
    assert "-march=native" not in portable and "-mprefer-vector-width=512" not in portable
    assert "-ffp-contract=off" in portable and "-ffp-contract=fast" not in portable
    assert not any(f in portable for f in ("-freciprocal-math", "-ffast-math", "-fno-signed-zeros", "-Ofast"))


def test_the_switch_is_read_from_the_environment_and_a_bad_value_is_refused(monkeypatch):
    for value, want in (("1", True), ("true", True), ("0", False), ("", False)):
        monkeypatch.setenv("GRASP_PORTABLE", value)
        assert toolchain.portable() is want
    monkeypatch.setenv("GRASP_PORTABLE", "1")
    assert simbuild.c_flags() == simbuild.c_flags(True)
    monkeypatch.setenv("GRASP_PORTABLE", "maybe")
    with pytest.raises(toolchain.ToolchainError, match="GRASP_PORTABLE='maybe'.*1.*0"):
        simbuild.c_flags()


def test_the_key_holds_the_compiler_its_flags_and_the_cpu(monkeypatch):
    compiler, cpu = toolchain.compiler_id(), toolchain.cpu_features()
    assert "gcc" in compiler.lower() and "|" in compiler  # version line and target triple
    assert cpu.split(":")[0] and "sse2" in cpu.split(":")[1].split()  # every x86-64 CPU lists sse2
    src, hdr = "int x;\n", "#define GRASP_POLICY_OBSERVATIONS 1\n#define GRASP_POLICY_ACTIONS 1\n"
    monkeypatch.setenv("GRASP_PORTABLE", "0")
    here, _ = cexport.library_path(src, hdr)
    monkeypatch.setenv("GRASP_PORTABLE", "1")
    assert cexport.library_path(src, hdr)[0] != here
    monkeypatch.setenv("GRASP_PORTABLE", "0")
    monkeypatch.setattr(toolchain, "cpu_features", lambda: "x86_64:fpu sse sse2")  # a CPU without AVX
    assert cexport.library_path(src, hdr)[0] != here
    monkeypatch.setattr(toolchain, "cpu_features", lambda: cpu)
    monkeypatch.setattr(toolchain, "compiler_id", lambda cc="gcc": "gcc (other) 14.1.0 | x86_64-linux-gnu")
    assert cexport.library_path(src, hdr)[0] != here


def test_a_cache_copied_from_another_machine_is_rebuilt_not_loaded(tmp_path, monkeypatch):
    """The cache built on a machine with other CPU features is left alone here: this
    machine's build has another key, so another folder, and compiles its own library."""
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(toolchain, "cpu_features", lambda: "x86_64:fpu sse sse2 avx512f")
    foreign = simbuild.build_c(ModelOptions())
    monkeypatch.undo()
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path))
    here = simbuild.build_c(ModelOptions())
    assert here.BUILD_KEY != foreign.BUILD_KEY and here.__file__ != foreign.__file__
    assert len(list(tmp_path.glob("c-*"))) == 2


def test_the_portable_simulator_computes_what_the_native_one_does(tmp_path, monkeypatch, sims, moving_case):
    # no velocity crosses zero on this case (design: backends agree to 1e-9 relative there);
    # the two builds differ only in rounding (FMA, reciprocal divisions, vector width)
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("GRASP_PORTABLE", "1")
    portable = make_simulator("c")
    monkeypatch.setenv("GRASP_PORTABLE", "0")
    native = make_simulator("c")
    assert portable.library_path != native.library_path
    x0, U = moving_case
    X, ref = portable.rollout(x0, U[:5]), native.rollout(x0, U[:5])
    assert np.max(np.abs(X - ref) / np.maximum(np.abs(ref), 1e-12)) < 1e-9
