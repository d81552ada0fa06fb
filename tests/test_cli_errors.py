"""Every bad input to a `grasp` command: exit status 2, one line naming the problem, no traceback,
and found before any simulation starts (the work functions are replaced by ones that fail)."""

from __future__ import annotations

import importlib
import json

import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.cli.common import unit_table
from grasp_twin.model.sim.simulate import SimulationDiverged

runner = CliRunner()
# by module path: ``grasp_twin.oracle.evaluate`` as an attribute is the function the package re-exports
harness, evaluate_mod, sweeps_mod, simulation_mod = (
    importlib.import_module(f"grasp_twin.oracle.{m}") for m in ("harness", "evaluate", "sweeps", "simulation")
)


@pytest.fixture
def no_work(monkeypatch):
    """Any episode that starts fails the test: the error must come first."""

    def started(*args, **kwargs):
        raise AssertionError("the work started before the bad input was refused")

    monkeypatch.setattr(harness, "run_closed_loop", started)
    monkeypatch.setattr(simulation_mod, "stream_closed_loop", started)  # simulate's episode
    monkeypatch.setattr(simulation_mod, "stream_open_loop", started)
    monkeypatch.setattr(evaluate_mod, "run_tasks", started)
    monkeypatch.setattr(sweeps_mod, "run_tasks", started)


@pytest.fixture
def files(tmp_path):
    (tmp_path / "high_force.toml").write_text("F_ref = 500.0\n")
    (tmp_path / "low_voltage.toml").write_text("V_max = 1.0\n")
    (tmp_path / "stiff.toml").write_text("L = 1e-6\n")  # electrical pole −R/L = −8.1e6 1/s: Euler at 2 µs blows up
    (tmp_path / "not_json.json").write_text("pid was good\n")
    (tmp_path / "not_eval.json").write_text(json.dumps({"controller": "pid", "steps": 30}))
    (tmp_path / "latin1.toml").write_bytes("# résistance\nR = 8.1\n".encode("latin-1"))  # not UTF-8
    (tmp_path / "latin1.json").write_bytes('{"note": "résumé"}'.encode("latin-1"))
    (tmp_path / "a_file").write_text("")
    return tmp_path


def _refused(args, message, cwd=None):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in res.output, res.output
    assert "Traceback" not in res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("Error:")]
    assert len(lines) == 1, res.output  # one line names the problem
    return res.output


SIM = ["simulate", "--steps", "2"]
EVAL = ["evaluate", "--seeds", "0:2", "--steps", "5", "--workers", "1"]

CASES = [
    # --set values parsed by the settings record's field type, then range-checked
    (
        SIM + ["--controller", "mpc", "--set", "horizon=abc"],
        "MPCSettings.horizon must be an integer [control steps], got 'abc'",
    ),
    (SIM + ["--controller", "mpc", "--set", "horizon=0"], "MPCSettings.horizon must be ≥ 1 [control steps], got 0"),
    (
        SIM + ["--controller", "cmaes", "--set", "horizon=2.5"],
        "CMAESSettings.horizon must be an integer [control steps], got float 2.5",
    ),
    (SIM + ["--controller", "cmaes", "--set", "sigma0=NaN"], "CMAESSettings.sigma0 must be finite [V], got nan"),
    (SIM + ["--controller", "lqr", "--set", "voltage_tol=0"], "LQRSettings.voltage_tol must be > 0 [V], got 0.0"),
    (SIM + ["--controller", "pid", "--set", "bandwith_common=10"], "unknown setting 'bandwith_common'"),
    (SIM + ["--controller", "pid", "--set", "damping"], "expected NAME=VALUE, got 'damping'"),
    (SIM + ["--controller", "hold", "--set", "horizon=3"], "hold has no settings"),
    (SIM + ["--controller", "lqg"], "unknown controller 'lqg'"),
    (EVAL + ["--controller", "policy:/nonexistent/policy"], "no policy at /nonexistent/policy"),
    (EVAL + ["--ray", ""], "--ray: give 'local' or a cluster address"),
    # an address where nothing listens: ray.init retried for minutes
    (EVAL[:-2] + ["--ray", "127.0.0.1:1"], "--ray: nothing answers at 127.0.0.1:1 within 5 s"),
    (EVAL[:-2] + ["--ray", "headnode"], "--ray: Ray address 'headnode' is not HOST:PORT"),
    (
        EVAL + ["--controller", "cmaes", "--set", "friction=tanh"],
        "CMAESSettings.friction must be one of 'sign', 'stick-slip', 'viscous', got 'tanh'",
    ),
    # friction laws: only those the plant can be simulated with
    (SIM + ["--friction", "coulomb"], "'coulomb' is not a friction law of the plant; choose one of sign, stick-slip"),
    (SIM + ["--friction", "tanh"], "'tanh' is not a friction law of the plant (a smoothed law for derivatives only"),
    (EVAL + ["--friction", "tanh"], "not simulable"),
    (["codegen", "--friction", "coulomb"], "choose one of sign, stick-slip, viscous"),
    # seeds, workers, steps
    (SIM + ["--seed", "-1"], "--seed: must be ≥ 0 [–] (NumPy takes seeds ≥ 0), got -1"),
    (["bench", "controllers", "--seed", "-2"], "--seed: must be ≥ 0"),
    (EVAL[:-4] + ["--seeds", "-1:2", "--steps", "5"], "seeds must be ≥ 0, got -1"),
    (EVAL[:-4] + ["--seeds", "1,1,1", "--steps", "5"], "seeds must not repeat (each would count twice): 1"),
    (EVAL[:-4] + ["--seeds", "5:2", "--steps", "5"], "seeds range '5:2' is empty or reversed"),
    (EVAL[:-4] + ["--seeds", "a,b", "--steps", "5"], "seeds must be 'A:B' (A … B−1) or a list"),
    (EVAL[:-2] + ["--workers", "0"], "--workers: must be ≥ 1 [processes], got 0"),
    (
        ["evaluate", "--seeds", "0:2", "--steps", "1"],
        "--steps: must be ≥ 2 [control steps] (the angle error is a share of the reference's stroke",
    ),
    (["sweep", "horizon", "--steps", "1"], "--steps: must be ≥ 2 [control steps]"),
    (SIM[:1] + ["--steps", "0"], "--steps: must be ≥ 1 [control steps], got 0"),
    # sweep ranges
    (
        ["sweep", "pareto", "--weights", "1:1e-4:5"],
        "the range is reversed or empty: LO = 1 must be below HI = 0.0001 [1/N]",
    ),
    (["sweep", "pareto", "--weights", "0:1:3"], "LO and HI must be finite and > 0 [1/N], got 0 and 1"),
    (["sweep", "pareto", "--weights", "1e-3:1:2"], "N must be ≥ 3 (the knee is a point between the ends), got 2"),
    (["sweep", "pareto", "--weights", "1e-3:1"], "expected LO:HI:N"),
    (["sweep", "pareto", "--set", "w_F=0.1"], "w_F is what this sweep varies"),
    (["sweep", "horizon", "--horizons", "5:2"], "horizons range '5:2' is empty or reversed"),
    (["sweep", "horizon", "--horizons", "0:3"], "horizons must be ≥ 1, got 0 (in '0:3')"),
    (["sweep", "horizon", "--horizons", "2,2"], "horizons must not repeat"),
    (["sweep", "horizon", "--set", "popsize=1"], "CMAESSettings.popsize must be ≥ 2 [candidates], got 1"),
    (["sweep", "pareto", "--oracle", "pid"], "--oracle: must be one of cmaes, cmaes-fast, got 'pid'"),
    (["sweep", "horizon", "--oracle", "cmaes-fast", "--set", "tolfun_window=0"], "tolfun_window must be ≥ 1"),
    # sizes with an upper bound (each asked for hundreds of GiB or hours without a word)
    (
        SIM + ["--controller", "cmaes", "--set", "horizon=100000"],
        "CMAESSettings.horizon must be ≤ 200 [control steps], got 100000",
    ),
    (SIM + ["--controller", "mpc-qp", "--set", "horizon=5000"], "QPMPCSettings.horizon must be ≤ 200"),
    (SIM + ["--controller", "mpc", "--set", "horizon=201"], "MPCSettings.horizon must be ≤ 200"),
    (
        ["sweep", "horizon", "--horizons", "1,100000"],
        "--horizons: H = 100000 is beyond the planners' 200 [control steps]",
    ),
    (["sweep", "horizon", "--set", "popsize=100000000"], "CMAESSettings.popsize must be ≤ 10000 [candidates]"),
    (["bench", "sim", "--batch", "100000000"], "--batch: must be ≤ 65536 [trajectories], got 100000000"),
    (
        SIM[:1] + ["--steps", "100000000"],
        "--steps: must be ≤ 10000000 [control steps] (10⁴ s; the trajectory streams to disk",
    ),
    (EVAL[:-4] + ["--seeds", "0", "--steps", "100000000"], "--steps: must be ≤ 1000000 [control steps]"),
    (["collect", "--episodes", "10000000"], "--episodes: must be ≤ 1000000 [episodes]"),
    (["collect", "--steps", "100000000"], "--steps: must be ≤ 1000000 [control steps]"),
    (["train", "iql", "--dataset", "grasp/none", "--updates", "1000000000"], "--updates: must be ≤ 100000000"),
    (["bench", "policy", "--calls", "1000000000"], "--calls: must be ≤ 10000000 [calls]"),
    (["sweep", "friction", "--mu-phi", "0,1e6"], "--mu-phi: μΦ = 1e+06 is beyond 2 [–]"),
    (["sweep", "pareto", "--weights", "1e-3:1:100000000"], "N must be ≤ 100 (each weight costs a CMA-ES episode"),
    (["analyze", "lqr", "--points", "1000000"], "--points: must be ≤ 100 [points], got 1000000"),
    (
        ["train", "iql", "--dataset", "grasp/none", "--set", "learning_rate=1e9"],
        "IQLSettings.learning_rate must be ≤ 0.1",
    ),
    # options that contradict each other, or repeat
    (EVAL[:-2] + ["--workers", "2", "--ray", "local"], "--ray: --workers counts local processes and --ray runs"),
    (EVAL[:-2] + ["--ray", "local", "--workers", "2"], "--workers: --workers counts local processes"),
    (["analyze", "lqr", "lqr"], "CONTROLLERS: each controller once: lqr lqr names one twice"),
    # the jaw's mechanical stop
    (["linearize", "--theta", "2"], "--theta: θ_g = 2 rad is beyond the jaw's mechanical stop (|θ_g| ≤ 1.5 rad)"),
    (["linearize", "--theta", "-1.6"], "beyond the jaw's mechanical stop"),
]


@pytest.mark.parametrize("args, message", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_input_is_refused_before_the_work(args, message, no_work, tmp_path):
    _refused(args + (["--out", str(tmp_path / "out")] if args[0] in ("simulate", "evaluate", "sweep") else []), message)


FILE_CASES = [
    # parameter files whose episode cannot start, or whose plant cannot be simulated
    (SIM + ["--params", "{d}/high_force.toml"], "--params: no equilibrium holds F_ref = 500 N at θ_g = "),
    (SIM + ["--params", "{d}/high_force.toml"], "within V_max = 24 V (needs 120.3 V)"),
    (SIM + ["--params", "{d}/low_voltage.toml"], "within V_max = 1 V (needs 3.024 V)"),
    (EVAL + ["--params", "{d}/low_voltage.toml"], "no equilibrium holds F_ref = 12.57 N"),
    (["linearize", "--params", "{d}/high_force.toml"], "no equilibrium holds F_ref = 500 N at θ_g = 0 rad"),
    (SIM + ["--params", "{d}/stiff.toml"], "the 2 µs explicit-Euler plant is unstable with these parameters"),
    (EVAL + ["--params", "{d}/stiff.toml"], "|1 + λ·Δt| = 15.2 > 1"),
    (SIM + ["--params", "{d}/missing.toml"], "--params: cannot read"),
    (SIM + ["--params", "{d}/latin1.toml"], "latin1.toml: not a UTF-8 text file (byte 3), so not TOML"),
    (["compare", "{d}/latin1.json"], "latin1.json is not an evaluation.json of `grasp evaluate`: not UTF-8 text"),
    # compare: missing, not JSON, not an evaluation
    (["compare", "{d}/missing.json"], "cannot read {d}/missing.json: No such file or directory"),
    (
        ["compare", "{d}/not_json.json"],
        "{d}/not_json.json is not an evaluation.json of `grasp evaluate`: not valid JSON",
    ),
    (
        ["compare", "{d}/not_eval.json"],
        "{d}/not_eval.json is not an evaluation of `grasp evaluate` (no friction, per_reference, table)",
    ),
    # an output folder that cannot be written is found before the run
    (SIM + ["--out", "{d}/a_file/sub"], "--out: cannot write to {d}/a_file/sub"),
    (SIM + ["--out", "{d}/a_file"], "--out: {d}/a_file exists and is not a folder"),
    (EVAL + ["--out", "{d}/a_file/sub"], "--out: cannot write to"),
    (["sweep", "pareto", "--out", "{d}/a_file/sub"], "--out: cannot write to"),
    (["codegen", "--out", "{d}/a_file/sub"], "--out: cannot write to"),
    (["demo", "--out", "{d}/a_file/sub"], "--out: cannot write to"),
]


@pytest.mark.parametrize("args, message", FILE_CASES, ids=[" ".join(a) for a, _ in FILE_CASES])
def test_bad_files_are_refused_before_the_work(args, message, no_work, files):
    d = str(files)
    args = [a.format(d=d) for a in args]
    if "--out" not in args and args[0] in ("simulate", "evaluate"):
        args += ["--out", d + "/out"]
    _refused(args, message.format(d=d))


def test_a_simulation_that_diverges_is_one_line_naming_state_step_and_bound(monkeypatch, tmp_path):
    def diverges(*args, **kwargs):
        raise SimulationDiverged("I_1", 59.85, 3, 8)

    monkeypatch.setattr(simulation_mod, "stream_closed_loop", diverges)
    _refused(
        ["simulate", "--controller", "pid", "--steps", "5", "--out", str(tmp_path)],
        "--params: the simulation diverged: I_1 = 59.85 at control step 3, substep 8 (|I_1| bound 20 A)",
    )
    assert not [f for f in tmp_path.iterdir() if f.name.startswith("trajectory.csv")]  # no file, no temporary


def test_every_table_column_of_numbers_names_its_unit():
    from rich.console import Console

    with pytest.raises(ValueError, match="needs a unit"):
        unit_table("t", [("force err", "N"), ("survived", "")], label="controller")
    console = Console(record=True, width=200)
    console.print(unit_table("t", [("force err", "N"), ("compute median", "ms"), ("angle", "rad")], label="name"))
    text = console.export_text()  # a bracketed lower-case word is rich markup unless escaped: it vanished before
    assert "compute median [ms]" in text and "angle [rad]" in text and "force err [N]" in text


def test_printed_tables_show_their_units(tmp_path, monkeypatch):
    from grasp_twin.cli.common import console

    monkeypatch.setattr(console, "width", 400)  # no header wrapped over two lines
    res = runner.invoke(app, ["simulate", "--controller", "lqr", "--steps", "5", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    for header in ("force err max [N]", "survived [episodes]", "compute median [ms]", "compute p99 [ms]"):
        assert header in res.output


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--plant-option", "friction=sign"], "the plant's friction law is set with --friction"),
        (["--plant-option", "current_filter=1e-7"], "current_filter must be None or a time constant > 2e-06 s"),
        (["--plant-option", "current_filter=abc"], "ModelOptions.current_filter must be a real number"),
        (["--plant-option", "spring=1"], "ModelOptions: unknown setting 'spring'"),
    ],
)
def test_bad_plant_options_are_refused(no_work, extra, message):
    _refused(SIM + ["--controller", "pid"] + extra, message)
    _refused(EVAL + ["--controller", "pid"] + extra, message)


def test_a_plant_parameter_file_without_equilibrium_is_refused(no_work, files):
    _refused(EVAL + ["--controller", "lqr", "--plant-params", str(files / "high_force.toml")], "--plant-params")


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--controllers", "pid,ppo"], "unknown controller 'ppo'; choose one of hold, pid"),
        (["--controllers", "pid,pid"], "need distinct known controllers"),
        (["--mu-phi", "0.4,0.1"], "in increasing order"),
        (["--mu-phi", "0,abc"], "must be comma-separated numbers μΦ [–]"),
        (["--mu-phi", "-0.1,0.2"], "μΦ ≥ 0"),
        (["--observation", "distal"], "must be 'full' or 'proximal'"),
    ],
)
def test_bad_friction_sweeps_are_refused(no_work, extra, message):
    _refused(["sweep", "friction", "--steps", "5", "--seeds", "0:1"] + extra, message)


def _commands(cmd, path=()):
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _commands(sub, (*path, name))


def test_help_keeps_every_unit_in_square_brackets():
    # a unit written "[dB]" in an option's help must reach the user: help is rendered as plain
    # text (rich markup would read "[dB]" as a tag and drop it)
    import re

    import typer

    checked = 0
    for path, cmd in _commands(typer.main.get_command(app)):
        if not path or hasattr(cmd, "commands"):
            continue
        out = " ".join(runner.invoke(app, [*path, "--help"], terminal_width=200).output.split())
        for p in cmd.params:
            for unit in re.findall(r"\[[^\]]{1,20}\]", p.help or ""):
                assert unit in out, (" ".join(path), p.name, unit)
                checked += 1
    assert checked >= 10  # the units of many options are checked, not none


# Integer options that do not size work or memory: any seed is as cheap as another; worker
# processes are capped by the jobs there are.
UNBOUNDED_BY_NATURE = {"--seed", "--plant-seed", "--first-seed", "--workers"}


def test_every_size_option_has_an_upper_bound():
    """Each integer option that sets how much is computed or held (steps, episodes, updates,
    plants, points, calls, …) refuses a value beyond a bound stated in its check, so no accepted
    input runs for days or exhausts memory."""
    import typer

    unbounded = []
    for path, cmd in _commands(typer.main.get_command(app)):
        if not path or hasattr(cmd, "commands"):
            continue
        ctx = cmd.context_class(cmd, info_name=" ".join(path))
        for p in cmd.params:
            record = p.get_help_record(ctx) if p.param_type_name == "option" else None
            if record is None or "<int" not in record[0] or set(p.opts) & UNBOUNDED_BY_NATURE:
                continue
            if getattr(p.callback, "maximum", None) is None and getattr(p, "max", None) is None:
                unbounded.append(f"grasp {' '.join(path)} {p.opts[0]}")
    assert not unbounded, unbounded
