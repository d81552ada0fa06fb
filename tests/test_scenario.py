"""A scenario is one typed record of what a closed-loop run is made of: built from options, a file or
Python, the same parts and the same figures either way; every part refused by the field it names."""

from __future__ import annotations

import json

import pytest
import tomli_w
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.model.params import GraspParams
from grasp_twin.oracle.scenario import Scenario, ScenarioError

runner = CliRunner()
THETAS = [0.0]


def test_a_scenario_file_runs_what_the_same_options_run(tmp_path):
    (tmp_path / "s.toml").write_text(
        'plant = "realistic"\nplants = 2\nplant_spread = 0.25\nsensors = "realistic"\n'
        'observation = "proximal"\nestimator = "ekf"\n'
    )
    common = ["evaluate", "--controller", "pid", "--seeds", "1000", "--steps", "200", "--workers", "1", "--json"]
    by_file = runner.invoke(app, [*common, "--scenario", str(tmp_path / "s.toml"), "--out", str(tmp_path / "a")])
    by_options = runner.invoke(
        app,
        [
            *common,
            "--plant",
            "realistic",
            "--plants",
            "2",
            "--plant-spread",
            "0.25",
            "--sensors",
            "realistic",
            "--observation",
            "proximal",
            "--estimator",
            "ekf",
            "--out",
            str(tmp_path / "b"),
        ],
    )
    assert by_file.exit_code == 0 and by_options.exit_code == 0, by_file.output + by_options.output
    a, b = json.loads(by_file.stdout), json.loads(by_options.stdout)
    timed = ("compute_median_s", "compute_p99_s")
    for ra, rb in zip(a["per_reference"], b["per_reference"], strict=True):
        assert {k: v for k, v in ra.items() if k not in timed} == {k: v for k, v in rb.items() if k not in timed}
    assert a["scenario"] == b["scenario"] and a["scenario"]["plants"] == 2  # recorded beside the figures
    saved = json.loads((tmp_path / "a" / "evaluation.json").read_text())
    assert saved["scenario"] == a["scenario"]


def test_the_record_written_as_toml_reads_back_as_the_same_scenario(tmp_path):
    s = Scenario(
        design=GraspParams(R=8.0),
        plant="realistic",
        plants=3,
        plant_seed=4,
        plant_spread=0.5,
        sensors="realistic",
        observation="proximal",
        estimator="ekf-adaptive",
        estimator_settings={"scale_weight": 0.7},
    )
    rec = {k: v for k, v in s.record().items() if v is not None and v != {}}
    (tmp_path / "s.toml").write_text(tomli_w.dumps(rec))
    assert Scenario.from_toml(tmp_path / "s.toml") == s


@pytest.mark.parametrize(
    "kwargs, fields, needle",
    [
        ({"plant": "papr"}, ("plant",), "unknown plant preset 'papr'"),
        ({"plants": 0}, ("plants",), "in [1, 1000]"),
        ({"plant_spread": 0.5}, ("plant_spread",), "give the plants too"),
        ({"plants": 2, "plant_spread": 9.0}, ("plant_spread",), "[0, 4]"),
        ({"plant_params": GraspParams(), "plant": "realistic"}, ("plant_params",), "not both"),
        ({"sensors": "sonar"}, ("sensors",), "sonar"),
        ({"observation": "distal"}, ("observation",), "unknown observation 'distal'"),
        ({"estimator": "kalman"}, ("estimator",), "kalman"),
        ({"estimator_settings": {"x": 1}}, ("estimator",), "takes no settings"),
        ({"observation": "proximal"}, ("observation", "estimator"), "choose a model-based one"),
        ({"plant_options": {"friction": "viscous"}}, ("plant_options",), "not a plant option"),
        ({"plant_params": GraspParams(V_max=1.0)}, ("plant_params",), "V_max"),
        ({"start_spread": 0.5}, ("start_spread",), "must be in [0, 0.15] [–]"),
    ],
)
def test_each_part_is_refused_naming_its_field(kwargs, fields, needle):
    with pytest.raises(ScenarioError) as err:
        Scenario(**kwargs).parts(THETAS)
    assert err.value.fields == fields and needle in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("plantz = 1", "unknown key(s) plantz"),
        ("plant = [", "not a readable TOML scenario"),
        ("[design]\nR = -1.0", "R"),
        ('design = "paper"', "design must be a table"),
    ],
)
def test_a_bad_file_is_refused_naming_the_file_and_the_key(tmp_path, text, needle):
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(ScenarioError, match="") as err:
        Scenario.from_toml(tmp_path / "s.toml")
    assert needle in str(err.value) and str(tmp_path / "s.toml") in str(err.value), str(err.value)


def test_the_command_line_refuses_a_file_beside_the_options_it_replaces(tmp_path):
    (tmp_path / "s.toml").write_text('sensors = "realistic"\n')
    res = runner.invoke(app, ["evaluate", "--scenario", str(tmp_path / "s.toml"), "--plant", "realistic"])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2 and lines == [
        "Error: --scenario: the scenario file sets the plant, sensors and estimator; drop --plant"
    ]
