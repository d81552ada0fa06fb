"""The Python API (grasp_twin.api) is a door, not a second path: each call gives what the module it
opens gives, and the example script runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from grasp_twin import api
from grasp_twin.model.params import GraspParams
from grasp_twin.oracle.evaluate import evaluate
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.lqr import LQRIntegral
from grasp_twin.oracle.registry import ControllerSpec
from grasp_twin.oracle.stability import analyze_point

ROOT = Path(__file__).resolve().parents[1]


def test_simulate_is_the_harness_episode():
    got = api.simulate("lqr", seed=3, steps=200)
    want = run_closed_loop(LQRIntegral(GraspParams()), api.reference(3), 200, GraspParams())
    np.testing.assert_array_equal(got.episode.X, want.episode.X)
    np.testing.assert_array_equal(got.episode.U, want.episode.U)


def test_evaluate_is_the_evaluation_and_takes_a_plant():
    got = api.evaluate("pid", seeds=[1000], steps=100)
    want = evaluate(ControllerSpec("pid"), [1000], 100, workers=1)
    timed = ("compute_median_s", "compute_p99_s")  # wall-clock, measured anew
    same = {k: v for k, v in want["table"].items() if k not in timed}
    assert {k: v for k, v in got["table"].items() if k not in timed} == same
    real = api.evaluate("pid", seeds=[1000], steps=100, plant=api.plant("realistic"))
    assert (
        real["plant_options"]["tendon_friction"] is True
        and real["table"]["force_err_mean_pct"] != same["force_err_mean_pct"]
    )


def test_a_label_is_pure_the_same_state_gives_the_same_voltages():
    run = api.simulate("lqr", seed=0, steps=120)
    ref, x, k = api.reference(0), run.episode.X[100], 100
    first = api.label("mpc-qp", x, ref, k)
    # a label in between, at another state, changes nothing of the next (no plan carried over)
    api.label("mpc-qp", run.episode.X[20], ref, 20)
    again = api.label("mpc-qp", x, ref, k)
    assert first.shape == (2,) and np.isfinite(first).all()
    np.testing.assert_array_equal(first, again)
    # the LQR's label at a state of its own episode, reset there, is its voltage (its integrator at zero)
    lqr = LQRIntegral(GraspParams())
    lqr.reset(ref, x)
    np.testing.assert_array_equal(api.label("lqr", x, ref, k), lqr.act(x, k))


def test_linearise_is_the_analysis():
    got = api.linearise("lqr", theta=0.1)
    want = analyze_point(LQRIntegral(GraspParams()), 0.1)
    assert got.spectral_radius == want.spectral_radius and got.flags == want.flags


def test_bad_names_and_settings_are_refused_naming_the_choices():
    with pytest.raises(ValueError, match="unknown controller 'lqx'; choose one of hold, pid, lqr"):
        api.controller("lqx")
    with pytest.raises(ValueError, match="unknown setting"):
        api.controller("lqr", horizon=3)
    with pytest.raises(ValueError, match="unknown plant preset 'papr'"):
        api.plant("papr")


def test_the_example_script_runs_and_prints_each_step():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "quickstart.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert [ln.split(",")[0].split(" ")[0] for ln in lines] == ["lqr", "pid", "mpc-qp", "lqr"], out.stdout
