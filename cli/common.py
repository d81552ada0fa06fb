"""What every ``grasp`` command module shares: the console, options, JSON output, and the
checks that turn a bad input into one line and exit status 2 before any work starts.

A user error is reported by :func:`fail` as ``Error: WHERE: WHAT`` on stderr (one line, no
traceback) with exit status 2, the status Click gives its own usage errors. The checks here
run before a command simulates anything, so a bad option costs no waiting.
"""

from __future__ import annotations

import json
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, NoReturn

import click
import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import Progress
from rich.table import Table
from typer.models import ArgumentInfo, OptionInfo

from grasp_twin.oracle.evaluate import MIN_EVAL_STEPS

console = Console(width=None if sys.stdout.isatty() else 150)  # tables stay readable when piped to a file
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks (ratios against a baseline in the same run).")
"""``grasp bench``: one group, filled by the command modules (simulators, controllers, policy)."""


def fail(message: str, where: str | None = None) -> NoReturn:
    """Report a user error in one line on stderr and exit with status 2."""
    typer.echo(f"Error: {where}: {message}" if where else f"Error: {message}", err=True)
    raise typer.Exit(2)


def at_least(
    minimum: int | None, unit: str, why: str = "", maximum: int | None = None, max_why: str = ""
) -> Callable[[click.Context, click.Parameter, Any], Any]:
    """Typer callback of an integer option: ``minimum ≤ value`` (``≤ maximum`` where given; no
    lower bound for ``minimum=None``) or a one-line error with unit, value and why the bound is there."""

    def check(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
        if value is not None and minimum is not None and value < minimum:
            fail(f"must be ≥ {minimum} [{unit}]{why}, got {value}", "/".join(param.opts))
        if value is not None and maximum is not None and value > maximum:
            fail(f"must be ≤ {maximum} [{unit}]{max_why}, got {value}", "/".join(param.opts))
        return value

    check.maximum = maximum  # type: ignore[attr-defined]  # read by the test that every size is bounded
    return check


def at_most(maximum: int, unit: str, why: str = "") -> Callable[[click.Context, click.Parameter, Any], Any]:
    """Typer callback of an integer option whose lower bound its settings record checks: ``value ≤
    maximum`` or a one-line error with unit and value."""
    return at_least(None, unit, maximum=maximum, max_why=why)


MAX_STEPS = 1_000_000
"""Longest episode a command runs [control steps]: 1000 s, whose trajectory (held in memory
until it is written) is about 100 MB. ``simulate`` streams its trajectory to disk and has a
bound of its own (``cli.main.SIMULATE_MAX_STEPS``)."""
MAX_STEPS_WHY = " (1000 s; an episode's trajectory is held in memory until it is written)"


ParamsOpt = Annotated[Path | None, typer.Option("--params", help="TOML file of parameters (SI units).")]
PlantParamsOpt = Annotated[
    Path | None,
    typer.Option(
        "--plant-params",
        help="TOML file of the true plant's parameters (SI units) when they differ from the model "
        "the controller is designed on (--params, which is also the plant's by default).",
    ),
]
PlantOptionOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--plant-option",
        help="Structural option of the plant NAME=VALUE (repeatable), e.g. current_filter=2e-5 "
        "(the current sensors' low-pass time constant [s]); the friction law is --friction.",
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Setting NAME=VALUE (repeatable).")]
_BOTH = "--workers counts local processes and --ray runs the episodes on a cluster's workers: give one of them"


def _workers(ctx: typer.Context, value: int | None) -> int | None:
    if value is not None and value < 1:
        fail(f"must be ≥ 1 [processes], got {value}", "--workers")
    if value is not None and ctx.params.get("ray_address") is not None:  # --ray came first on the line
        fail(_BOTH, "--workers")
    return value


WorkersOpt = Annotated[int | None, typer.Option(callback=_workers, help="Local worker processes (default: all cores).")]


def _ray_address(ctx: typer.Context, value: str | None) -> str | None:
    if value is not None and not value.strip():
        fail("give 'local' or a cluster address, got an empty string", "--ray")
    if value is not None and ctx.params.get("workers") is not None:  # --workers came first on the line
        fail(_BOTH, "--ray")
    if value is not None:
        from grasp_twin.model.parallel import ClusterUnreachable, check_reachable

        try:
            check_reachable(value)
        except ClusterUnreachable as exc:
            fail(str(exc), "--ray")
    return value


RayOpt = Annotated[
    str | None, typer.Option("--ray", callback=_ray_address, help="Run on Ray: 'local' or a cluster address.")
]
SeedOpt = Annotated[
    int, typer.Option(callback=at_least(0, "–", " (NumPy takes seeds ≥ 0)"), help="Seed of the reference (≥ 0).")
]


EVAL_STEPS_HELP = f"Control steps of 1 ms per reference (≥ {MIN_EVAL_STEPS}: the angle error is a share of the stroke)."
EVAL_STEPS_CHECK = at_least(
    MIN_EVAL_STEPS,
    "control steps",
    " (the angle error is a share of the reference's stroke over the steps, and one step has no stroke)",
    maximum=MAX_STEPS,
    max_why=MAX_STEPS_WHY,
)


def progress_run(total: int, label: str, fn):
    """``fn(tick)`` under a transient bar of ``total``; ``tick(n)`` advances it by n (1 by default)."""
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(label, total=total)
        return fn(lambda n=1: bar.update(task, advance=n))


# --- JSON -------------------------------------------------------------------------------
def jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, complex):
        return [o.real, o.imag]
    raise TypeError(type(o).__name__)


def emit_json(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=2, default=jsonable))


def read_json(path: Path, where: str, what: str = "a JSON file") -> Any:
    """The JSON in ``path``, or a one-line error naming the file and what is wrong with it."""
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        fail(f"cannot read {path}: {exc.strerror or exc}", where)
    except UnicodeDecodeError as exc:
        fail(f"{path} is not {what}: not UTF-8 text (byte {exc.start})", where)
    try:
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        fail(f"{path} is not {what}: not valid JSON ({exc})", where)


MAX_SEEDS = 1_000_000
"""Most references one option names [references]: collect's most episodes; ``A:B`` is a list of B − A
integers, so a range beyond it is refused before it is built (0:10⁹ held gigabytes before any work)."""


def parse_int_list(
    text: str, where: str, what: str = "seeds", minimum: int = 0, maximum: int = MAX_SEEDS, unit: str = "references"
) -> list[int]:
    """``A:B`` or ``a,b,c`` as integers (``oracle.evaluate.parse_ints``), at most ``maximum`` of them, or a
    one-line error naming ``where``."""
    from grasp_twin.oracle.evaluate import parse_ints

    lo, sep, hi = text.partition(":")
    try:
        count = int(hi) - int(lo) if sep else text.count(",") + 1
    except ValueError:
        count = 0  # malformed: parse_ints names what is wrong
    if count > maximum:
        fail(f"{what} {text!r} names {count} values; at most {maximum} [{unit}]", where)
    try:
        return parse_ints(text, what, minimum)
    except ValueError as exc:
        fail(str(exc), where)


# --- tables -----------------------------------------------------------------------------
def unit_table(title: str, columns: Sequence[tuple[str, str]], label: str | None = None) -> Table:
    """A table whose every column of numbers names its unit, ``name [unit]``; ``label`` heads a
    first column of row names (controller, backend), the one column without a unit."""
    table = Table(title=title)
    if label is not None:
        table.add_column(escape(label))
    for name, unit in columns:
        if not unit:
            raise ValueError(f"table column {name!r} needs a unit ('–' for a pure number)")
        table.add_column(escape(f"{name} [{unit}]"), justify="right")  # unescaped, rich reads "[ms]" as a style
    return table


# --- settings ---------------------------------------------------------------------------
def split_pairs(pairs: list[str] | None, where: str = "--set") -> dict[str, str]:
    """``["a=1", "b=x"]`` → ``{"a": "1", "b": "x"}``; a repeated name or a missing ``=`` is refused."""
    out: dict[str, str] = {}
    for pair in pairs or []:
        name, sep, value = pair.partition("=")
        name = name.strip()
        if not sep or not name:
            fail(f"expected NAME=VALUE, got {pair!r}", where)
        if name in out:
            fail(f"{name!r} is set twice ({out[name]!r} and {value!r})", where)
        out[name] = value
    return out


def raw_settings(pairs: list[str] | None) -> dict[str, Any]:
    """NAME=VALUE pairs with VALUE read as JSON where it parses (else kept as text), for records
    that are not yet typed settings dataclasses; prefer :func:`typed_settings`."""
    out: dict[str, Any] = {}
    for name, value in split_pairs(pairs).items():
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


def typed_settings(
    cls: type, pairs: list[str] | None, fixed: dict[str, Any] | None = None, where: str = "--set"
) -> dict[str, Any]:
    """NAME=VALUE pairs parsed by the type of ``cls``'s fields, checked by building ``cls``.

    ``fixed`` are values the command supplies (e.g. the plant's friction law) that the pairs
    may override; the returned dict holds only the pairs' values.
    """
    from grasp_twin.model.settings import SettingError, parse_value

    out: dict[str, Any] = {}
    for name, text in split_pairs(pairs, where).items():
        try:
            out[name] = parse_value(cls, name, text)
        except SettingError as exc:
            fail(str(exc), f"{where} {name}={text}")
    try:
        cls(**({**(fixed or {}), **out}))
    except (ValueError, TypeError) as exc:  # SettingError is a ValueError; other records raise their own
        fail(str(exc), " ".join([where, *(pairs or [])]))
    return out


# --- the plant --------------------------------------------------------------------------
def plant_options(friction: str, pairs: list[str] | None) -> dict[str, Any]:
    """``--plant-option`` pairs as ``ModelOptions`` fields (the friction law comes from ``--friction``)."""
    from grasp_twin.model.symbolic.dynamics import ModelOptions

    if any(p.partition("=")[0].strip() == "friction" for p in pairs or []):
        fail("the plant's friction law is set with --friction, not --plant-option", "--plant-option")
    return typed_settings(ModelOptions, pairs, fixed={"friction": friction}, where="--plant-option")


def load_params(path: Path | None, where: str = "--params"):
    from grasp_twin.model.params import GraspParams, ParameterError

    if path is None:
        return GraspParams()
    try:
        return GraspParams.from_toml(path)
    except ParameterError as exc:
        fail(str(exc), where)
    except OSError as exc:
        fail(f"cannot read {path}: {exc.strerror or exc}", where)


def check_equilibria(params, thetas: Sequence[float], where: str = "--params"):
    """The holding equilibrium at each start θ_g in ``thetas`` [rad] (the last one returned),
    or a one-line error naming F_ref, V_max and the voltage it would need."""
    from grasp_twin.model.symbolic.equilibrium import NoEquilibrium, equilibrium

    eq = None
    for theta in dict.fromkeys(float(t) for t in thetas):
        try:
            eq = equilibrium(params, theta_g=theta)
        except NoEquilibrium as exc:
            fail(str(exc), where)
    return eq


def check_plant(params, thetas: Sequence[float], where: str = "--params") -> None:
    """Refuse a parameter set whose episodes cannot start or whose plant cannot be simulated
    (:func:`oracle.scenario.check_plant`: a holding equilibrium at each start θ_g in ``thetas``
    [rad], a stable 2 µs Euler substep), in one line at ``where``."""
    from grasp_twin.oracle.scenario import ScenarioError
    from grasp_twin.oracle.scenario import check_plant as check

    try:
        check(params, thetas)
    except ScenarioError as exc:
        fail(str(exc), where)


@contextmanager
def plant_errors(where: str = "--params") -> Iterator[None]:
    """Turn the errors a running plant raises because of its parameters into one line.

    Only two kinds: a simulation that diverged (the state, control step and bound are in
    its message) and a feedforward or start state that no voltage within V_max can hold.
    """
    from grasp_twin.model.sim.simulate import SimulationDiverged
    from grasp_twin.model.symbolic.equilibrium import NoEquilibrium

    try:
        yield
    except SimulationDiverged as exc:
        fail(f"the simulation diverged: {exc}", where)
    except NoEquilibrium as exc:
        fail(str(exc), where)


# --- files ------------------------------------------------------------------------------
def check_out_dir(path: Path, where: str = "--out") -> Path:
    """Create the output folder and prove it writable now, before any work is done."""
    if path.exists() and not path.is_dir():
        fail(f"{path} exists and is not a folder", where)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".grasp-write-check."):
            pass
    except OSError as exc:
        fail(f"cannot write to {path}: {exc.strerror or exc}", where)
    return path


# --- choices ----------------------------------------------------------------------------
def friction_choice(value: str) -> str:
    """Typer callback of ``--friction``: a law the plant can be simulated with."""
    from grasp_twin.oracle.friction import SIMULABLE_FRICTION

    if value not in SIMULABLE_FRICTION:
        why = " (a smoothed law for derivatives only, not simulable)" if value == "tanh" else ""
        fail(
            f"{value!r} is not a friction law of the plant{why}; choose one of {', '.join(SIMULABLE_FRICTION)}",
            "--friction",
        )
    return value


FrictionOpt = Annotated[str, typer.Option(callback=friction_choice, help="Plant friction: sign | stick-slip | viscous")]


def path_controller(text: str, option: str) -> tuple[str, dict[str, str]]:
    """``policy:PATH`` / ``residual:PATH`` → (the controller's name, {"path": PATH}); any other
    name as it is. An empty PATH is refused in one line naming ``option``."""
    for prefix in ("policy", "residual"):
        if text.startswith(prefix + ":"):
            path = text.split(":", 1)[1]
            if not path:
                fail(f"{prefix}:PATH needs a path", option)
            return prefix, {"path": path}
    return text, {}


# --- help texts written from the registries -------------------------------------------------
class _Listing:
    """A parameter whose help is written when Typer reads it, building the click command (every run,
    every ``--help``), not at import: the names it lists from the registries include an entry
    registered after the CLI was imported (a plugin, a test)."""

    _text: Callable[[], str]
    help = property(lambda self: self._text(), lambda self, value: None)  # Typer's __init__ sets help=None


class _ListingOption(_Listing, OptionInfo):
    pass


class _ListingArgument(_Listing, ArgumentInfo):
    pass


def listing(info: Any, text: Callable[[], str]) -> Any:
    """``typer.Option(…)`` or ``typer.Argument(…)`` with the help ``text()``, written when the command is built."""
    info.__class__ = _ListingOption if isinstance(info, OptionInfo) else _ListingArgument
    info._text = text
    return info


def controllers():
    from grasp_twin.oracle.registry import CONTROLLERS

    return CONTROLLERS


def estimators():
    from grasp_twin.model.estimation.estimator import ESTIMATORS

    return ESTIMATORS


def sensor_models():
    from grasp_twin.model.realism.sensors import SENSOR_MODELS

    return SENSOR_MODELS


def plant_presets():
    from grasp_twin.model.realism.presets import PRESETS

    return PRESETS


def check_preset(value: str | None, where: str = "--plant") -> None:
    """A plant preset's name, or a one-line refusal naming the presets (None: none given)."""
    if value is not None and value not in plant_presets():
        fail(plant_presets().unknown(value), where)


def preset_help(lead: str) -> Callable[[], str]:
    return lambda: f"{lead} {plant_presets().listing()}."


# --- the closed loop's parts: plant preset, randomised plants, sensors, estimator ----------
PlantPresetOpt = Annotated[
    str | None,
    listing(
        typer.Option("--plant"),
        preset_help(
            "Plant preset (default 'paper'): the true plant's parameters and structural options; the controller is "
            "still designed on --params. One of"
        ),
    ),
]
PlantsOpt = Annotated[
    int | None,
    typer.Option(
        "--plants",
        callback=at_least(1, "plants", maximum=1000),
        help="K randomised plants around --plant, each parameter within its stated uncertainty "
        "(model.realism.randomize); at most 1000.",
    ),
]
PlantSeedOpt = Annotated[
    int,
    typer.Option(
        "--plant-seed",
        callback=at_least(0, "–", " (NumPy takes seeds ≥ 0)"),
        help="Seed of the randomised plants (plant k: default_rng((S, k))).",
    ),
]
PlantSpreadOpt = Annotated[
    float | None,
    typer.Option(
        "--plant-spread", help="Scale of every parameter's spread for --plants (default 1: the stated uncertainty)."
    ),
]
StartSpreadOpt = Annotated[
    float,
    typer.Option(
        "--start-spread",
        help="Each episode's plant starts at rest holding F_ref·(1 + ε), ε ~ U(−S, S) drawn per reference and "
        "plant, at most 0.15 (default 0: F_ref exactly, which tells a controller with memory where F_ref lies "
        "on the plant).",
    ),
]
SensorsOpt = Annotated[str, listing(typer.Option("--sensors"), lambda: f"Sensor model: {sensor_models().listing()}.")]
ObservationOpt = Annotated[
    str, typer.Option("--observation", help="full | proximal (the sensors measure only the motor-side channels).")
]
EstimatorOpt = Annotated[
    str,
    listing(
        typer.Option("--estimator"),
        lambda: (
            f"none (the controller reads the measured channels named like its states) or an estimator: "
            f"{estimators().listing()}; optionally with settings: NAME:key=value,key=value "
            "(e.g. ekf-adaptive:scale_weight=0.74)."
        ),
    ),
]


def sensor_choices() -> tuple[str, ...]:
    """The sensor models of :data:`model.realism.sensors.SENSOR_MODELS`."""
    return sensor_models().names()


def estimator_choices() -> tuple[str, ...]:
    """ "none" and the estimators of :data:`model.estimation.estimator.ESTIMATORS`."""
    return ("none", *estimators().names())


def check_sensors(sensors: str) -> None:
    """``--sensors``: a sensor model of the library, or a one-line refusal."""
    if sensors not in sensor_models():
        fail(sensor_models().unknown(sensors), "--sensors")


def estimator_option(text: str, preset: str | None, allow_none: bool = True) -> tuple[str, dict[str, Any]]:
    """``--estimator NAME[:key=value,…]`` → (NAME, its ``EstimatorSpec`` settings), each refused in one
    line if wrong; ``allow_none`` False where something must estimate (the controller needs a state)."""
    name, _, settings = text.partition(":")
    if name not in estimators() and not (allow_none and name == "none"):
        fail(estimators().unknown(name, also=("none",) if allow_none else ()), "--estimator")
    return name, _estimator_settings(name, settings, preset)


def _estimator_settings(name: str, text: str, preset: str | None) -> dict[str, Any]:
    """``key=value,…`` of ``--estimator NAME:…`` as ``EstimatorSpec`` fields, refused in one line if
    wrong. The adaptive EKF runs on the ``--plant`` preset's structure unless told otherwise."""
    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.settings import SettingError, parse_value

    out: dict[str, Any] = {"structure": preset} if name == "ekf-adaptive" and preset is not None else {}
    if text and name == "none":
        fail("--estimator none takes no settings", "--estimator")
    for item in filter(None, text.split(",")):
        key, eq, value = item.partition("=")
        if not eq or key.strip() == "name":
            fail(f"estimator settings are key=value pairs (not the name), got {item!r}", "--estimator")
        try:
            out[key.strip()] = parse_value(EstimatorSpec, key.strip(), value)
        except SettingError as exc:
            fail(str(exc), "--estimator")
    return out


def check_trained_estimator(spec, design, plant, sensors, estimator, calibrated: bool = False) -> None:
    """:func:`oracle.scenario.check_trained_estimator` (the residual given another estimator than its
    own, or another design: ``calibrated`` or not) refused in one line, before any work."""
    from grasp_twin.oracle.scenario import check_trained_estimator as check

    try:
        check(spec, design, plant, sensors, estimator, calibrated)
    except ValueError as exc:
        from grasp_twin.learning.residual_controller import ResidualDesignError

        fail(str(exc), "--calibrate" if isinstance(exc, ResidualDesignError) else "--estimator")


SCENARIO_OPTIONS = {
    "design": "--params",
    "friction": "--friction",
    "plant_params": "--plant-params",
    "plant_options": "--plant-option",
    "plant": "--plant",
    "plants": "--plants",
    "plant_seed": "--plant-seed",
    "plant_spread": "--plant-spread",
    "sensors": "--sensors",
    "observation": "--observation",
    "estimator": "--estimator",
    "calibrate": "--calibrate",
    "bench": "--bench-set",
    "calibration": "--calibrate-set",
    "start_spread": "--start-spread",
}
"""The command-line option of each :class:`oracle.scenario.Scenario` field (where its errors point)."""


def scenario_parts(scenario, thetas: Sequence[float], options: dict[str, str] | None = None):
    """``scenario.parts(thetas)`` (:class:`oracle.scenario.LoopParts`), or its error in one line at the
    option of the field it names (``options``: field → where; default the command line's), with the
    values where several fields fail together (``--observation proximal --estimator none``)."""
    from grasp_twin.oracle.scenario import ScenarioError

    options = options or SCENARIO_OPTIONS
    try:
        return scenario.parts(thetas)
    except ScenarioError as exc:
        names = exc.fields or ("design",)
        if len(names) == 1:
            fail(str(exc), options.get(names[0], names[0]))
        fail(str(exc), " ".join(f"{options.get(n, n)} {getattr(scenario, n)}" for n in names))


def loop_parts(
    design,
    friction: str,
    pairs: list[str] | None,
    plant_params_file: Path | None,
    preset: str | None,
    n_plants: int | None,
    plant_seed: int,
    spread: float | None,
    sensors: str,
    observation: str,
    estimator: str,
    thetas: Sequence[float],
):
    """The parts of the command line's scenario (:func:`scenario_of_options`), checked before any work."""
    return scenario_parts(
        scenario_of_options(
            design,
            friction,
            pairs,
            plant_params_file,
            preset,
            n_plants,
            plant_seed,
            spread,
            sensors,
            observation,
            estimator,
        ),
        thetas,
    )


def scenario_of_options(
    design,
    friction: str,
    pairs: list[str] | None,
    plant_params_file: Path | None,
    preset: str | None,
    n_plants: int | None,
    plant_seed: int,
    spread: float | None,
    sensors: str,
    observation: str,
    estimator: str,
):
    """The command line's :class:`oracle.scenario.Scenario`. The options' own syntax (``NAME:key=value``
    of ``--estimator``, ``key=value`` of ``--plant-option``, the parameter files) is read here, each
    refused in one line; what they mean is the scenario's to check (:func:`scenario_parts`)."""
    from grasp_twin.oracle.scenario import Scenario

    check_preset(preset)
    if plant_params_file is not None and (preset is not None or n_plants is not None):
        fail(
            "give either --plant-params (one plant of your own) or --plant/--plants (presets), not both",
            "--plant-params",
        )
    name, est_settings = estimator_option(estimator, None)
    own = None if plant_params_file is None else load_params(plant_params_file, "--plant-params")
    return Scenario(
        design=design,
        friction=friction,
        plant_params=own,
        plant_options=plant_options(friction, pairs),
        plant=preset,
        plants=n_plants,
        plant_seed=plant_seed,
        plant_spread=spread,
        sensors=sensors,
        observation=observation,
        estimator=name,
        estimator_settings=est_settings,
    )


SCENARIO_FLAGS = (
    "params_file",
    "friction",
    "plant_params_file",
    "plant_option",
    "plant_preset",
    "plants",
    "plant_seed",
    "plant_spread",
    "sensors",
    "observation",
    "estimator",
    "calibrate",
    "bench_set",
    "calibrate_set",
    "start_spread",
)
"""The parameters of a closed-loop command that a ``--scenario`` file replaces."""

CalibrateOpt = Annotated[
    bool,
    typer.Option(
        "--calibrate",
        help="Calibrate each plant on the bench first (the scripted routine of `grasp bench-log`, then the fit of "
        "`grasp calibrate` from --params): the controller and the estimator are designed on each plant's calibration.",
    ),
]
BenchSetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--bench-set", help="With --calibrate: a field of the bench routine NAME=VALUE (repeatable), e.g. hold=0.1."
    ),
]
CalibrateSetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--calibrate-set",
        help="With --calibrate: a setting of the fit NAME=VALUE (repeatable), e.g. prior_scale=0.5.",
    ),
]


def with_calibration(scenario, calibrate: bool, bench: list[str] | None, fit: list[str] | None):
    """``scenario`` with the command line's calibration options (refused in one line where they are wrong)."""
    import dataclasses

    from grasp_twin.model.estimation.calibrate import CalibrateSettings
    from grasp_twin.oracle.bench_routine import BenchRoutine

    if (bench or fit) and not calibrate:
        fail("--bench-set and --calibrate-set take --calibrate", "--calibrate")
    return dataclasses.replace(
        scenario,
        calibrate=calibrate,
        bench=typed_settings(BenchRoutine, bench, where="--bench-set"),
        calibration=typed_settings(CalibrateSettings, fit, where="--calibrate-set"),
    )


def scenario_file(ctx: typer.Context, path: Path):
    """``--scenario FILE``: its :class:`oracle.scenario.Scenario`, refused in one line if the file is not
    one, or if an option it replaces was given too."""
    from grasp_twin.oracle.scenario import Scenario, ScenarioError

    # by name: Typer's context may carry its own copy of click's ParameterSource enum
    given = [
        p.opts[0]
        for p in ctx.command.params
        if p.name in SCENARIO_FLAGS and getattr(ctx.get_parameter_source(p.name), "name", "DEFAULT") != "DEFAULT"
    ]
    if given:
        fail(f"the scenario file sets the plant, sensors and estimator; drop {', '.join(given)}", "--scenario")
    try:
        return Scenario.from_toml(path)
    except ScenarioError as exc:
        fail(str(exc), "--scenario")
