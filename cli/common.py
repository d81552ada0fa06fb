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
from rich.table import Table

console = Console(width=None if sys.stdout.isatty() else 150)  # tables stay readable when piped to a file
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks (ratios against a baseline in the same run).")
"""``grasp bench``: one group, filled by the command modules (simulators, controllers, policy)."""

def fail(message: str, where: str | None = None) -> NoReturn:
    """Report a user error in one line on stderr and exit with status 2."""
    typer.echo(f"Error: {where}: {message}" if where else f"Error: {message}", err=True)
    raise typer.Exit(2)


def at_least(minimum: int, unit: str, why: str = "") -> Callable[[click.Context, click.Parameter, Any], Any]:
    """Typer callback of an integer option: ``value ≥ minimum`` or a one-line error with unit and value."""
    def check(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
        if value is not None and value < minimum:
            fail(f"must be ≥ {minimum} [{unit}]{why}, got {value}", "/".join(param.opts))
        return value
    return check


ParamsOpt = Annotated[Path | None, typer.Option("--params", help="TOML file of parameters (SI units).")]
PlantParamsOpt = Annotated[Path | None, typer.Option(
    "--plant-params", help="TOML file of the true plant's parameters (SI units) when they differ from the model "
                           "the controller is designed on (--params, which is also the plant's by default).")]
PlantOptionOpt = Annotated[list[str] | None, typer.Option(
    "--plant-option", help="Structural option of the plant NAME=VALUE (repeatable), e.g. current_filter=2e-5 "
                           "(the current sensors' low-pass time constant [s]); the friction law is --friction.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Setting NAME=VALUE (repeatable).")]
WorkersOpt = Annotated[int | None, typer.Option(callback=at_least(1, "processes"),
                                                help="Local worker processes (default: all cores).")]
def _ray_address(value: str | None) -> str | None:
    if value is not None and not value.strip():
        fail("give 'local' or a cluster address, got an empty string", "--ray")
    return value


RayOpt = Annotated[str | None, typer.Option("--ray", callback=_ray_address,
                                            help="Run on Ray: 'local' or a cluster address.")]
SeedOpt = Annotated[int, typer.Option(callback=at_least(0, "–", " (NumPy takes seeds ≥ 0)"),
                                      help="Seed of the reference (≥ 0).")]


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


def write_json(path: Path, obj: Any) -> None:
    from grasp_twin.model.atomic import write_text_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(obj, indent=2, default=jsonable) + "\n")


def read_json(path: Path, where: str, what: str = "a JSON file") -> Any:
    """The JSON in ``path``, or a one-line error naming the file and what is wrong with it."""
    try:
        text = path.read_text()
    except OSError as exc:
        fail(f"cannot read {path}: {exc.strerror or exc}", where)
    try:
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        fail(f"{path} is not {what}: not valid JSON ({exc})", where)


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


def typed_settings(cls: type, pairs: list[str] | None, fixed: dict[str, Any] | None = None,
                   where: str = "--set") -> dict[str, Any]:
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
    from grasp_twin.model.dynamics import ModelOptions

    if any(p.partition("=")[0].strip() == "friction" for p in pairs or []):
        fail("the plant's friction law is set with --friction, not --plant-option", "--plant-option")
    return typed_settings(ModelOptions, pairs, fixed={"friction": friction}, where="--plant-option")


def load_plant(design, path: Path | None, friction: str, pairs: list[str] | None):
    """The true plant: ``--plant-params`` (else the design parameters) with the structural options."""
    from grasp_twin.model.dynamics import ModelOptions
    from grasp_twin.model.plant import Plant

    params = design if path is None else load_params(path, "--plant-params")
    return Plant(params, ModelOptions(friction=friction, **plant_options(friction, pairs)))  # type: ignore[arg-type]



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
    from grasp_twin.model.equilibrium import NoEquilibrium, equilibrium

    eq = None
    for theta in dict.fromkeys(float(t) for t in thetas):
        try:
            eq = equilibrium(params, theta_g=theta)
        except NoEquilibrium as exc:
            fail(str(exc), where)
    return eq


def check_plant(params, thetas: Sequence[float], where: str = "--params") -> None:
    """Refuse a parameter set whose episodes cannot start or whose plant cannot be simulated.

    * every start θ_g in ``thetas`` [rad] must have a holding equilibrium within V_max;
    * the 2 µs explicit-Euler substep must be stable on the linearised model: every
      eigenvalue λ of A needs |1 + λ·Δt| ≤ 1, or the simulation diverges within a few
      substeps (an inductance or inertia too small for the fixed step).
    """
    from grasp_twin.model.dynamics import DT_SUBSTEP
    from grasp_twin.model.linearize import linearize

    eq = check_equilibria(params, thetas or [0.0], where)
    lam = np.linalg.eigvals(np.asarray(linearize(params, eq.x, eq.u).A))
    gain = np.abs(1.0 + lam * DT_SUBSTEP)
    i = int(np.argmax(gain))
    if gain[i] > 1.0 + 1e-9:
        fail(f"the {DT_SUBSTEP * 1e6:g} µs explicit-Euler plant is unstable with these parameters: the linearised "
             f"mode λ = {lam[i].real:.4g}{lam[i].imag:+.4g}j 1/s gives |1 + λ·Δt| = {gain[i]:.3g} > 1 "
             "(an inductance L [H] or inertia [kg·m²] too small for the step?)", where)


@contextmanager
def plant_errors(where: str = "--params") -> Iterator[None]:
    """Turn the errors a running plant raises because of its parameters into one line.

    Only two kinds: a simulation that diverged (the state, control step and bound are in
    its message) and a feedforward or start state that no voltage within V_max can hold.
    """
    from grasp_twin.model.equilibrium import NoEquilibrium
    from grasp_twin.model.simulate import SimulationDiverged

    try:
        yield
    except SimulationDiverged as exc:
        fail(f"the simulation diverged: {exc}", where)
    except NoEquilibrium as exc:
        fail(str(exc), where)


def reference_starts(seeds: Sequence[int]) -> list[float]:
    """θ_ref(0) [rad] of each seed's reference: where its episode starts."""
    from grasp_twin.model.reference import reference_from_seed

    return [float(reference_from_seed(s)(0.0)) for s in seeds]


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
        fail(f"{value!r} is not a friction law of the plant{why}; choose one of {', '.join(SIMULABLE_FRICTION)}",
             "--friction")
    return value


FrictionOpt = Annotated[str, typer.Option(callback=friction_choice, help="Plant friction: sign | stick-slip | viscous")]

