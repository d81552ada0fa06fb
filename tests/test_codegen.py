"""The standalone C builds warning-free with the strictest flags and matches the Python backends."""

import shutil
import subprocess

import numpy as np
import pytest

from grasp_twin.model import GraspModel, GraspParams, make_simulator
from grasp_twin.model.symbolic.coefficients import kernel_coefficients
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.export import export_standalone

_PLANTS = [GraspParams(), GraspParams(R=8.6, k_v=0.0416, b_m=0.0, F_ref=11.0)]


@pytest.mark.skipif(shutil.which("make") is None or shutil.which("gcc") is None, reason="needs make and gcc")
def test_standalone_c_compiles_with_werror_and_matches(tmp_path):
    sources = []
    for n, p in enumerate(_PLANTS):
        model, out = GraspModel(p), tmp_path / f"plant{n}"
        files = export_standalone(model, out)
        assert {f.name for f in files} == {"grasp_twin.c", "grasp_twin.h", "example.c", "Makefile"}
        sources.append((out / "grasp_twin.c").read_text() + (out / "grasp_twin.h").read_text())
        proc = subprocess.run(["make", "-C", str(out)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        assert "-std=c99 -O3 -Wall -Wextra -Werror" in proc.stdout  # the flags were really used
        run = subprocess.run([str(out / "example")], capture_output=True, text=True, check=True).stdout
        rows = np.array([[float(v) for v in line.split()] for line in run.splitlines()])
        assert rows.shape == (10, 3)
        eq = equilibrium(p)
        X = make_simulator("numba", model=model).rollout(eq.x, np.tile(eq.u, (1000, 1)))
        F = make_simulator("c", model=model).outputs(X[100::100])[:, 2]
        # no velocity leaves zero by much here, so allow the chatter the model reference describes
        assert rows[:, 1] == pytest.approx(F, abs=1e-6)
        assert rows[:, 2] == pytest.approx(X[100::100, model.index("theta_g")], abs=1e-6)
        assert abs(rows[-1, 1] - p.F_ref) < 0.05  # it holds this plant's F_ref
    # the library is the structure's: the plant is data in the example, not code
    assert sources[0] == sources[1]


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_coefficients_equal_the_symbolic_models(tmp_path):
    # grasp_coefficients (emitted C) against the CasADi Function it was emitted from
    export_standalone(GraspModel(), tmp_path)
    p = _PLANTS[1]
    vals = ", ".join(f"{v:.17g}" for v in p.to_dict().values())
    (tmp_path / "coef.c").write_text(f"""#include <stdio.h>
#include "grasp_twin.h"
int main(void) {{
    const double p[GRASP_NP] = {{{vals}}};
    double c[GRASP_NC];
    grasp_coefficients(p, c);
    for (int k = 0; k < GRASP_NC; ++k) printf("%.17g\\n", c[k]);
    return 0;
}}
""")
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            str(tmp_path / "coef.c"),
            str(tmp_path / "grasp_twin.c"),
            "-lm",
            "-o",
            str(tmp_path / "coef"),
        ],
        check=True,
    )
    out = subprocess.run([str(tmp_path / "coef")], capture_output=True, text=True, check=True).stdout
    assert np.array([float(v) for v in out.split()]) == pytest.approx(kernel_coefficients(p), rel=1e-14)
