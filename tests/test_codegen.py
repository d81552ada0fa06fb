"""The standalone C builds warning-free with the strictest flags and matches the Python backends."""

import shutil
import subprocess

import numpy as np
import pytest

from grasp_twin.model import GraspModel, equilibrium, make_simulator
from grasp_twin.model.export import export_standalone


@pytest.mark.skipif(shutil.which("make") is None or shutil.which("gcc") is None, reason="needs make and gcc")
def test_standalone_c_compiles_with_werror_and_matches(tmp_path):
    model = GraspModel()
    files = export_standalone(model, tmp_path)
    assert {f.name for f in files} == {"grasp_twin.c", "grasp_twin.h", "example.c", "Makefile"}
    proc = subprocess.run(["make", "-C", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "-std=c99 -O3 -Wall -Wextra -Werror" in proc.stdout  # the flags were really used
    out = subprocess.run([str(tmp_path / "example")], capture_output=True, text=True, check=True).stdout
    rows = np.array([[float(v) for v in line.split()] for line in out.splitlines()])
    assert rows.shape == (10, 3)
    eq = equilibrium()
    X = make_simulator("numba", model=model).rollout(eq.x, np.tile(eq.u, (1000, 1)))
    F = make_simulator("c", model=model).outputs(X[100::100])[:, 2]
    # no velocity leaves zero by much here, so allow the chatter the design page describes
    assert rows[:, 1] == pytest.approx(F, abs=1e-6)
    assert rows[:, 2] == pytest.approx(X[100::100, 4], abs=1e-6)
