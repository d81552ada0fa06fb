"""The four registries: every entry offered by the command's --help and named by its refusal of an
unknown name, an entry registered later (here, by the test) included, with no edit of the CLI."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.model.estimation.estimator import ESTIMATORS
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.presets import PRESETS, preset_entry
from grasp_twin.model.realism.sensors import SENSOR_MODELS
from grasp_twin.model.registry import Entry, Registry
from grasp_twin.model.symbolic.dynamics import ModelOptions
from grasp_twin.oracle.harness import HoldController
from grasp_twin.oracle.registry import CONTROLLERS, oracle_names

runner = CliRunner()
WIDE = {"terminal_width": 10_000, "max_content_width": 10_000}  # one line per option: no name wrapped

# (registry, command, option, an entry of that kind for the test to register)
KINDS = {
    "controller": (
        CONTROLLERS,
        ["simulate", "--steps", "2"],
        "--controller",
        Entry("test-hold", HoldController, "a test's controller"),
    ),
    "estimator": (
        ESTIMATORS,
        ["simulate", "--steps", "2"],
        "--estimator",
        Entry("test-measured", ESTIMATORS["measured"].factory, "a test's estimator", ESTIMATORS["measured"].settings),
    ),
    "sensor model": (
        SENSOR_MODELS,
        ["simulate", "--steps", "2"],
        "--sensors",
        Entry(
            "test-ideal",
            SENSOR_MODELS["ideal"].factory,
            "a test's sensors",
            SENSOR_MODELS["ideal"].settings,
            SENSOR_MODELS["ideal"].defaults,
        ),
    ),
    "plant preset": (
        PRESETS,
        ["simulate", "--steps", "2"],
        "--plant",
        preset_entry("test-paper", "a test's plant", GraspParams(), ModelOptions()),
    ),
}
# other commands that list a kind in their help
ALSO = [
    ("plant preset", ["hysteresis"]),
    ("sensor model", ["collect"]),
    ("estimator", ["collect"]),
    ("estimator", ["evaluate"]),
    ("controller", ["evaluate"]),
    ("plant preset", ["collect"]),
]


def _help(command: list[str]) -> str:
    res = runner.invoke(app, [*command[:1], "--help"], **WIDE)
    assert res.exit_code == 0, res.output
    return res.output


def _refusal(command: list[str], option: str, value: str, tmp_path) -> str:
    res = runner.invoke(app, [*command, option, value, "--out", str(tmp_path / "o")], **WIDE)
    assert res.exit_code == 2, res.output
    return res.output


@pytest.mark.parametrize("kind", KINDS)
def test_every_entry_is_in_the_help_and_in_the_refusal_of_an_unknown_name(kind, tmp_path):
    registry, command, option, _ = KINDS[kind]
    assert registry.kind == kind and len(registry) >= 2
    text, refusal = _help(command), _refusal(command, option, "no-such-name", tmp_path)
    assert f"unknown {kind} 'no-such-name'; choose one of" in refusal
    for name, entry in registry.items():
        assert f"{name} ({entry.description})" in text, name
        assert name in refusal.split("choose one of", 1)[1], name


@pytest.mark.parametrize("kind, command", ALSO)
def test_the_other_commands_list_the_same_entries(kind, command):
    registry = KINDS[kind][0]
    text = _help(command)
    assert all(f"{n} ({e.description})" in text for n, e in registry.items())


@pytest.mark.parametrize("kind", KINDS)
def test_an_entry_registered_later_is_offered_and_named_without_editing_the_cli(kind, tmp_path, monkeypatch):
    registry, command, option, entry = KINDS[kind]
    assert entry.name not in _help(command)
    monkeypatch.setitem(registry, entry.name, entry)
    assert f"{entry.name} ({entry.description})" in _help(command)
    assert entry.name in _refusal(command, option, "no-such-name", tmp_path)


def test_the_collect_oracles_are_the_unlearned_controllers(tmp_path):
    assert "policy" not in oracle_names() and {"cmaes", "mpc", "pid"} <= set(oracle_names())
    res = runner.invoke(app, ["collect", "--oracle", "policy", "--out", "grasp/t-v0"], **WIDE)
    assert res.exit_code == 2 and f"unknown oracle 'policy'; choose one of {', '.join(oracle_names())}" in res.output


def test_a_registry_refuses_a_taken_name_a_bad_name_and_a_mismatched_key():
    r = Registry("thing", [Entry("a", dict, "the first")])
    with pytest.raises(ValueError, match="a thing named 'a' is already registered"):
        r.register(Entry("a", dict, "again"))
    with pytest.raises(ValueError, match="without ':'"):
        Entry("a:b", dict, "a name with a colon")
    with pytest.raises(ValueError, match="one non-empty line"):
        Entry("b", dict, "two\nlines")
    with pytest.raises(ValueError, match="an Entry of that name"):
        r["c"] = Entry("d", dict, "another name")
    with pytest.raises(ValueError, match=r"unknown thing 'z'; choose one of a"):
        r.entry("z")
    assert r.unknown("z", also=("none",)) == "unknown thing 'z'; choose one of none, a"
    assert Entry("lazy", "grasp_twin.model.params:GraspParams", "deferred").load_factory() is GraspParams
