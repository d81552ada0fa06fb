"""The install exposes one import package, ``grasp_twin``; nothing generic like ``model``."""

from __future__ import annotations

import subprocess
import sys


def _run(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd)


def test_no_bare_top_level_packages_from_an_empty_directory(tmp_path):
    for name in ("model", "oracle", "learning", "analysis", "cli"):
        proc = _run(f"import {name}", tmp_path)
        assert proc.returncode != 0 and "No module named" in proc.stderr, name


def test_a_users_model_py_does_not_shadow_the_toolkit(tmp_path):
    # The case that motivated the namespace: ML scripts often sit beside a model.py.
    (tmp_path / "model.py").write_text("raise ImportError('the user module was imported')\n")
    proc = _run("import grasp_twin.oracle, gymnasium as g; print(g.make('GraspForce-v0').spec.entry_point)", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "grasp_twin.model.task.env:GraspForceEnv"


def test_import_grasp_twin_registers_the_env(tmp_path):
    proc = _run(
        "import gymnasium as g; before = 'GraspForce-v0' in g.registry; import grasp_twin; "
        "print(before, 'GraspForce-v0' in g.registry)",
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["False", "True"]


def test_the_command_line_runs_blas_single_threaded(tmp_path):
    # NumPy is loaded by `import grasp_twin` before the CLI can set OPENBLAS_NUM_THREADS: the CLI
    # resizes the pools itself (threads gave the MPC's 10×10 solves a p99 of 8 ms instead of 0.4 ms)
    import os

    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    code = (
        "import grasp_twin.cli.app; from threadpoolctl import threadpool_info; "
        "print(sorted({i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[1]"
