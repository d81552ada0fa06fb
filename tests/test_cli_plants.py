"""`--plant`, `--plants K --plant-seed S`, `--sensors`, `--observation`, `--estimator` on simulate and
evaluate: the runs they give, the choices read from the library, and every bad value in one line."""

from __future__ import annotations

import importlib
import json

import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.cli.common import estimator_choices, sensor_choices
from grasp_twin.model.estimation import estimator as estimator_mod
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism import presets
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.symbolic.dynamics import ModelOptions


def _add_preset(monkeypatch, name, params):
    """A preset of the paper's options registered for the test's duration."""
    monkeypatch.setitem(presets.PRESETS, name, presets.preset_entry(name, "a test's preset", params, ModelOptions()))


runner = CliRunner()
harness, evaluate_mod = (importlib.import_module(f"grasp_twin.oracle.{m}") for m in ("harness", "evaluate"))
SIM = ["simulate", "--controller", "pid", "--steps", "2"]
EVAL = ["evaluate", "--controller", "pid", "--seeds", "0:2", "--steps", "5", "--workers", "1"]


@pytest.fixture
def no_work(monkeypatch):
    def started(*args, **kwargs):
        raise AssertionError("the work started before the bad input was refused")

    monkeypatch.setattr(harness, "run_closed_loop", started)
    monkeypatch.setattr(evaluate_mod, "run_tasks", started)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--plant", "nope"], "Error: --plant: unknown plant preset 'nope'; choose one of paper"),
        (["--plants", "0"], "Error: --plants: must be ≥ 1 [plants], got 0"),
        (["--plants", "2", "--plant-seed", "-1"], "Error: --plant-seed: must be ≥ 0 [–]"),
        (["--plant-spread", "2"], "Error: --plant-spread: scales the spreads of K drawn plants; give the plants too"),
        (["--plants", "2", "--plant-spread", "-1"], "Error: --plant-spread: must be a scale in [0, 4] [–]"),
        (
            ["--plants", "2", "--plant-spread", "nan"],
            "Error: --plant-spread: must be a scale in [0, 4] [–] (× each parameter's stated uncertainty), got nan",
        ),
        # a spread that drew values outside a field's range was a traceback
        (["--plants", "1", "--plant-spread", "1e6"], "Error: --plant-spread: must be a scale in [0, 4] [–]"),
        (["--plant-params", "x.toml", "--plants", "2"], "Error: --plant-params: give either --plant-params"),
        (["--plant-params", "x.toml", "--plant", "paper"], "Error: --plant-params: give either --plant-params"),
        (["--sensors", "noisy"], "Error: --sensors: unknown sensor model 'noisy'; choose one of ideal"),
        (
            ["--observation", "distal"],
            "Error: --observation: unknown observation 'distal'; choose one of full, proximal",
        ),
        (["--estimator", "kalman"], "Error: --estimator: unknown estimator 'kalman'; choose one of none, measured"),
        (
            ["--observation", "proximal"],
            (
                "Error: --observation proximal --estimator none: the controller's model has "
                "the state(s) theta_g, omega_g, which the sensors do not measure"
            ),
        ),
        (["--observation", "proximal", "--estimator", "measured"], "a model-based estimator is needed"),
        (["--estimator", "ekf-adaptive:bogus=1"], "Error: --estimator: EstimatorSpec: unknown setting 'bogus'"),
        (["--estimator", "ekf-adaptive:scale_weight=2"], "Error: --estimator: EstimatorSpec.scale_weight"),
        (["--estimator", "ekf:smoothing"], "Error: --estimator: estimator settings are key=value pairs"),
        (["--estimator", "none:smoothing=1"], "Error: --estimator: --estimator none takes no settings"),
    ],
)
@pytest.mark.parametrize("command", [SIM, EVAL], ids=["simulate", "evaluate"])
def test_bad_plant_sensor_and_estimator_values_are_refused_in_one_line(no_work, tmp_path, command, extra, message):
    res = runner.invoke(app, command + ["--out", str(tmp_path / "o")] + extra)
    assert res.exit_code == 2, res.output
    assert message in res.output
    assert "Traceback" not in res.output
    assert len([ln for ln in res.output.splitlines() if ln.startswith("Error:")]) == 1


def test_a_preset_whose_draws_hold_no_force_is_refused_in_one_line(no_work, tmp_path, monkeypatch):
    _add_preset(monkeypatch, "weak", GraspParams(V_max=1.0))
    res = runner.invoke(app, EVAL + ["--out", str(tmp_path), "--plant", "weak", "--plants", "2"])
    assert res.exit_code == 2 and "Error: --plants: no plant drawn around preset 'weak'" in res.output


def test_the_choices_are_read_from_the_library():
    # the command line offers what the library defines: the sensor presets and the estimators
    from grasp_twin.model.realism.sensors import SENSOR_MODELS

    assert sensor_choices() == tuple(SENSOR_MODELS) == ("ideal", "realistic")
    assert estimator_choices() == ("none", *estimator_mod.ESTIMATORS) == ("none", "measured", "ekf", "ekf-adaptive")


def test_evaluate_over_two_plants_names_the_preset_the_distribution_the_seeds_and_each_plant(tmp_path):
    res = runner.invoke(
        app,
        [
            "evaluate",
            "--controller",
            "hold",
            "--seeds",
            "3:5",
            "--steps",
            "20",
            "--workers",
            "1",
            "--plants",
            "2",
            "--plant-seed",
            "7",
            "--out",
            str(tmp_path),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "evaluation.json").read_text())
    expected = [p.params.to_dict() for p in PlantDistribution().samples(7, 2)]
    assert out["plant_preset"] == "paper" and out["plants"]["distribution"]["preset"] == "paper"
    assert out["plants"]["seed"] == 7 and out["plants"]["generators"] == [[7, 0], [7, 1]]
    assert out["plants"]["params"] == expected
    assert [(r["plant"], r["seed"]) for r in out["per_reference"]] == [(0, 3), (0, 4), (1, 3), (1, 4)]
    assert (out["sensors"]["name"], out["sensors"]["channels"]) == ("ideal", "all") and out["estimator"] is None


def test_a_preset_added_to_the_registry_is_a_plant_of_the_command_line(tmp_path, monkeypatch):
    mine = GraspParams(R=9.0)
    _add_preset(monkeypatch, "mine", mine)
    res = runner.invoke(
        app,
        [
            "evaluate",
            "--controller",
            "hold",
            "--seeds",
            "3",
            "--steps",
            "20",
            "--workers",
            "1",
            "--plant",
            "mine",
            "--estimator",
            "measured",
            "--out",
            str(tmp_path),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "evaluation.json").read_text())
    assert out["plant_preset"] == "mine" and out["plant_params"] == mine.to_dict() and out["plants"] is None
    assert out["design_params"] == GraspParams().to_dict()
    assert out["estimator"]["name"] == "measured"


def test_the_adaptive_ekf_takes_its_settings_and_the_plant_presets_structure(tmp_path):
    res = runner.invoke(
        app,
        [
            "evaluate",
            "--controller",
            "lqr",
            "--seeds",
            "3",
            "--steps",
            "5",
            "--workers",
            "1",
            "--plant",
            "realistic",
            "--observation",
            "proximal",
            "--sensors",
            "realistic",
            "--estimator",
            "ekf-adaptive:scale_weight=0.5,stiffness_noise=0",
            "--out",
            str(tmp_path),
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads((tmp_path / "evaluation.json").read_text())
    assert out["estimator"]["name"] == "ekf-adaptive" and out["estimator"]["structure"] == "realistic"
    assert (out["estimator"]["scale_weight"], out["estimator"]["stiffness_noise"]) == (0.5, 0.0)


def test_simulate_over_two_plants_runs_one_episode_on_each(tmp_path):
    res = runner.invoke(
        app,
        [
            "simulate",
            "--controller",
            "hold",
            "--steps",
            "10",
            "--plants",
            "2",
            "--plant-seed",
            "4",
            "--out",
            str(tmp_path),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    expected = [p.params.to_dict() for p in PlantDistribution().samples(4, 2)]
    for k in range(2):
        metrics = json.loads((tmp_path / f"plant-{k}" / "metrics.json").read_text())
        assert metrics["plant"]["params"] == expected[k] and metrics["plant"]["index"] == k
        assert metrics["setup"]["plant"]["params"] == expected[k]  # what the harness actually ran


def test_simulate_with_a_start_spread_starts_each_plant_where_evaluate_starts_it(tmp_path):
    # the same reference on the same drawn plants: simulate's episodes are evaluate's, start included
    from grasp_twin.model.task.start import drawn_start_force

    common = ["--controller", "pid", "--steps", "30", "--plants", "2", "--plant-seed", "4", "--start-spread", "0.1"]
    sim = runner.invoke(app, ["simulate", *common, "--seed", "5", "--out", str(tmp_path / "s"), "--json"])
    ev = runner.invoke(
        app, ["evaluate", *common, "--seeds", "5", "--workers", "1", "--out", str(tmp_path / "e"), "--json"]
    )
    assert sim.exit_code == 0 and ev.exit_code == 0, sim.output + ev.output
    rows = json.loads((tmp_path / "e" / "evaluation.json").read_text())["per_reference"]
    plants = PlantDistribution().samples(4, 2)
    for k in range(2):
        metrics = json.loads((tmp_path / "s" / f"plant-{k}" / "metrics.json").read_text())
        F0 = drawn_start_force(plants[k].params.F_ref, 0.1, 5, k)
        assert metrics["start_force"] == F0 and abs(F0 / plants[k].params.F_ref - 1) > 1e-3
        first = (tmp_path / "s" / f"plant-{k}" / "trajectory.csv").read_text().splitlines()[:2]
        F_g = float(first[1].split(",")[first[0].split(",").index("F_g")])
        assert F_g == pytest.approx(F0, abs=1e-6)
        for name in ("force_err_mean_pct", "angle_err_pct", "dv_mean_V"):
            assert metrics[name] == pytest.approx(rows[k][name], rel=1e-9)
