"""``grasp`` commands on the twin, the oracles and the baselines: params, linearize, simulate,
evaluate, compare, codegen, bench sim / controllers / labels, and ``sweep`` (:mod:`grasp_twin.cli.sweep`);
:mod:`grasp_twin.cli.demo` runs them as the demo.

Every command that computes figures can print them as JSON (``--json``) for scripts;
otherwise tables go to the terminal with rich, each column with its unit. The commands are
registered on :data:`commands`; :mod:`grasp_twin.cli.app` merges them with the learning
commands into ``grasp``. Every input is checked (:mod:`grasp_twin.cli.common`) before the
command simulates anything.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.progress import Progress

from .common import (
    EVAL_STEPS_CHECK,
    EVAL_STEPS_HELP,
    BenchSetOpt,
    CalibrateOpt,
    CalibrateSetOpt,
    EstimatorOpt,
    FrictionOpt,
    JsonOpt,
    ObservationOpt,
    ParamsOpt,
    PlantOptionOpt,
    PlantParamsOpt,
    PlantPresetOpt,
    PlantSeedOpt,
    PlantsOpt,
    PlantSpreadOpt,
    RayOpt,
    SeedOpt,
    SensorsOpt,
    SetOpt,
    StartSpreadOpt,
    WorkersOpt,
    at_least,
    bench_app,
    check_equilibria,
    check_out_dir,
    check_plant,
    check_trained_estimator,
    console,
    emit_json,
    fail,
    listing,
    load_params,
    parse_int_list,
    path_controller,
    plant_errors,
    progress_run,
    read_json,
    scenario_file,
    scenario_of_options,
    scenario_parts,
    typed_settings,
    unit_table,
    with_calibration,
)
from .common import controllers as registered_controllers
from .provenance import record_run, write_json

# the sweeps are cli.sweep's; their commands and the weights' parser are also found here (the demo, the tests)
from .sweep import _log_range, sweep_app, sweep_friction, sweep_horizon, sweep_pareto  # noqa: F401

commands = typer.Typer()
"""This module's commands (merged into ``grasp`` by :mod:`grasp_twin.cli.app`)."""
commands.add_typer(sweep_app, name="sweep")


# --- params -----------------------------------------------------------------------------
@commands.command()
def params(params_file: ParamsOpt = None, as_json: JsonOpt = False) -> None:
    """The parameter table with units and sources, and the derived quantities."""
    from grasp_twin.model.params import GraspParams

    p = load_params(params_file)
    if as_json:
        emit_json(p.to_dict() | {name: getattr(p, name) for name in GraspParams.DERIVED})
        return
    table = unit_table("Grasp twin parameters (SI)", [], label="name")
    for col in ("value", "unit", "source"):  # the unit of each row's value is in its own column
        table.add_column(col)
    for name, unit, source in GraspParams.table():
        table.add_row(name, f"{getattr(p, name):.6g}", unit, source)
    for name in GraspParams.DERIVED:
        table.add_row(name, f"{getattr(p, name):.6g}", GraspParams.unit(name), "derived")
    console.print(table)


# --- linearize --------------------------------------------------------------------------
def _jaw_stop() -> float:
    """|θ_g| of the jaw's mechanical stop [rad] (``EnvConfig.jaw_limit``, where episodes end)."""
    from grasp_twin.model.task.env import EnvConfig

    return EnvConfig().jaw_limit


def _linear_summary(p, theta: float) -> dict[str, Any]:
    from grasp_twin.model.symbolic.linearize import linear_summary

    eq = check_equilibria(p, [theta])
    return linear_summary(p, theta, eq.x, eq.u)


def _print_modes(summary: dict[str, Any]) -> None:
    table = unit_table(
        f"Modes at the equilibrium, θ_g = {summary['theta_g']:g} rad (Coulomb terms excluded)",
        [("eigenvalue", "1/s"), ("ω_n", "rad/s"), ("ζ", "–")],
    )
    for m in summary["modes"]:
        re, im = m["eigenvalue"]
        table.add_row(
            f"{re:.4g} {'+' if im >= 0 else '-'} {abs(im):.4g}j",
            f"{m['frequency_rad_s']:.4g}",
            "–" if m["damping"] is None else f"{m['damping']:.3f}",
        )
    console.print(table)


@commands.command()
def linearize(
    theta: Annotated[float, typer.Option(help="Jaw angle of the equilibrium [rad].")] = 0.0,
    params_file: ParamsOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """A, B, C, D and the eigenvalues (damping, frequency) at the equilibrium holding F_ref."""
    stop = _jaw_stop()
    if not abs(theta) <= stop:  # also NaN
        fail(f"θ_g = {theta:g} rad is beyond the jaw's mechanical stop (|θ_g| ≤ {stop:g} rad)", "--theta")
    summary = _linear_summary(load_params(params_file), theta)
    if as_json:
        emit_json(summary)
        return
    np.set_printoptions(precision=4, linewidth=140)
    for key in ("A", "B", "C", "D"):
        console.print(f"[bold]{key}[/bold] =\n{np.array2string(summary[key])}")
    console.print(
        f"states: {', '.join(summary['states'])}; inputs: {', '.join(summary['inputs'])}; "
        f"outputs: {', '.join(summary['outputs'])}"
    )
    _print_modes(summary)


# --- simulate ---------------------------------------------------------------------------
ControllerOpt = Annotated[
    str,
    listing(
        typer.Option(),
        lambda: (
            "open-loop:FILE.csv (header V_1,V_2, one row per step) or a controller: "
            f"{registered_controllers().listing()}."
        ),
    ),
]


def controller_spec(controller: str, pairs: list[str] | None, friction: str = "sign"):
    """The controller named on the command line with its ``--set`` values, parsed by the type
    of its settings record and checked by building that record (nothing runs yet)."""
    from grasp_twin.oracle.registry import CONTROLLERS, ControllerSpec, _classes

    # policy:PATH, an exported policy folder (plain "policy" is the shipped one); residual:PATH, a trained residual
    name, fixed = path_controller(controller, "--controller")
    if controller == "residual":
        fail("residual needs a trained correction: residual:PATH (grasp train residual writes one)", "--controller")
    if name not in CONTROLLERS:
        fail(f"{CONTROLLERS.unknown(name)}, or open-loop:FILE.csv for simulate", "--controller")
    cls = _classes(name)[0]
    if cls is None:
        if pairs:
            fail(f"{name} has no settings", "--set")
        return ControllerSpec(name)
    if "friction" in cls.__dataclass_fields__:  # planners plan with the plant's law unless told otherwise
        fixed.setdefault("friction", friction)
    settings = typed_settings(cls, pairs, fixed, where="--controller" if "path" in fixed and not pairs else "--set")
    return ControllerSpec(name, {k: v for k, v in fixed.items() if k == "path"} | settings)


def _simulate(
    controller: str,
    seed: int,
    steps: int,
    out: Path,
    p,
    friction: str,
    settings: list[str] | None = None,
    plant=None,
    sensors=None,
    estimator=None,
    plant_info: dict[str, Any] | None = None,
    progress=None,
    start_force: float | None = None,
    calibrated: bool = False,
) -> dict[str, Any]:
    """``p``: the parameters the controller is designed on; ``plant``: the true plant (default: p);
    ``sensors``/``estimator``: ``SensorSpec``/``EstimatorSpec`` (default: ideal, the measured state);
    ``start_force``: the force the plant's starting rest holds [N] (None: its F_ref); ``calibrated``:
    whether ``p`` is the plant's bench calibration.
    The trajectory is written as the episode runs (:mod:`model.sim.trajectory`); ``progress(n)`` is
    told of every n steps done."""
    from grasp_twin.analysis import plot_episode, read_voltages_csv, write_metrics
    from grasp_twin.model.realism.plant import Plant
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.model.symbolic.dynamics import ModelOptions
    from grasp_twin.oracle.simulation import simulate_episode

    ref = reference_from_seed(seed)
    extra: dict[str, Any] = {"controller": controller, "seed": seed, "friction": friction, "reference": ref.to_dict()}
    if plant_info is not None:
        extra["plant"] = plant_info
    if start_force is not None:
        extra["start_force"] = start_force
    # every input checked before the run: controller and settings, the plant, the output folder
    U = None
    if controller.startswith("open-loop:"):
        try:
            U = read_voltages_csv(controller.split(":", 1)[1])
        except (ValueError, OSError) as exc:
            fail(str(exc), "--controller")
        if U.shape[0] < steps:
            fail(f"the CSV has {U.shape[0]} rows, fewer than --steps {steps}", "--controller")
        spec = None
    else:
        spec = controller_spec(controller, settings, friction)
    if plant is None:
        plant = Plant(p, ModelOptions(friction=friction))  # type: ignore[arg-type]
    if spec is not None:
        check_trained_estimator(spec, p, plant, sensors or SensorSpec(), estimator, calibrated)
    check_plant(p, [float(ref(0.0))])
    if plant.params != p:
        check_plant(plant.params, [float(ref(0.0))], "--plant-params")
    check_out_dir(out)
    files = {"trajectory": out / "trajectory.csv"}
    with plant_errors():
        run = simulate_episode(
            spec, U, ref, steps, files["trajectory"], p, friction, plant, sensors, estimator, progress, start_force
        )
    extra |= run.stats
    trajectory, survived, setup = run.trajectory, run.survived, run.setup
    metrics = trajectory.metrics(survived)
    files["metrics"] = write_metrics(out, metrics, extra, setup)
    # every step of an episode up to PLOT_POINTS long is drawn, every 2nd, 4th, … of a longer one
    files["plot"] = plot_episode(trajectory.trace(), out / "episode.png", title=f"{controller}, seed {seed}")
    return {
        "metrics": metrics.to_dict() | {k: v for k, v in extra.items() if k.startswith("compute")},
        "files": {k: str(v) for k, v in files.items()},
    }


SIMULATE_MAX_STEPS = 10_000_000
"""Longest episode ``simulate`` runs [control steps]: 10⁴ s. Its trajectory streams to disk, so
time and disk bound it, not memory: ~60 µs a step for the cheapest controller (hold; a planner
takes longer), about 10 min, and ~250 bytes a CSV row, about 2.5 GB. Memory grows by the
controller's compute time of each step only (8 bytes a step, 80 MB at the bound)."""
SIMULATE_MAX_STEPS_WHY = (
    " (10⁴ s; the trajectory streams to disk: ~2.5 GB of CSV and ~10 min for the cheapest controller at the bound)"
)


@commands.command()
def simulate(
    controller: ControllerOpt = "hold",
    seed: SeedOpt = 0,
    steps: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "control steps", maximum=SIMULATE_MAX_STEPS, max_why=SIMULATE_MAX_STEPS_WHY),
            help=f"Control steps of 1 ms, at most {SIMULATE_MAX_STEPS} (the trajectory is written to disk as it runs).",
        ),
    ] = 3000,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/simulate"),
    friction: FrictionOpt = "sign",
    settings: SetOpt = None,
    params_file: ParamsOpt = None,
    plant_params_file: PlantParamsOpt = None,
    plant_option: PlantOptionOpt = None,
    plant_preset: PlantPresetOpt = None,
    plants: PlantsOpt = None,
    plant_seed: PlantSeedOpt = 0,
    plant_spread: PlantSpreadOpt = None,
    sensors: SensorsOpt = "ideal",
    observation: ObservationOpt = "full",
    estimator: EstimatorOpt = "none",
    calibrate: CalibrateOpt = False,
    bench_set: BenchSetOpt = None,
    calibrate_set: CalibrateSetOpt = None,
    start_spread: StartSpreadOpt = 0.0,
    as_json: JsonOpt = False,
) -> None:
    """Run a controller from the plant's equilibrium at the reference's start; write CSV, metrics and a plot.

    The controller is designed on --params; the plant is --plant-params or the --plant preset
    (default: the same as --params). With --plants K, one run per randomised plant, in OUT/plant-k.
    With --calibrate, each plant is calibrated on the bench first and the run is designed on its
    calibration (calibration.json beside the run). With --start-spread, each plant's rest holds the
    force `grasp evaluate` starts the same reference and plant from.
    """
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.model.task.start import drawn_start_force
    from grasp_twin.oracle.bench_routine import calibrate_plants

    p = load_params(params_file)
    scenario = with_calibration(
        scenario_of_options(
            p,
            friction,
            plant_option,
            plant_params_file,
            plant_preset,
            plants,
            plant_seed,
            plant_spread,
            sensors,
            observation,
            estimator,
        ),
        calibrate,
        bench_set,
        calibrate_set,
    )
    scenario = dataclasses.replace(scenario, start_spread=start_spread)  # checked with the rest by scenario_parts
    parts = scenario_parts(scenario, [float(reference_from_seed(seed)(0.0))])
    info = parts.describe()
    designs = [p] * len(parts.plants)
    if calibrate:
        cals = calibrate_plants(parts.plants, p, scenario.bench_routine(), scenario.calibration_settings())
        designs = [c.params for c in cals]

    def run_all(tick) -> dict[str, Any]:
        runs = {}
        for k, plant in enumerate(parts.plants):
            # the metrics name the plant when it is not the default (--params): a preset or a drawn one
            here = (
                info | {"params": plant.params.to_dict()} | ({"index": k} if parts.distribution else {})
                if plant_preset is not None or plants is not None
                else None
            )
            folder = out / f"plant-{k}" if parts.distribution else out
            key = f"plant {k}" if parts.distribution else controller
            runs[key] = _simulate(
                controller,
                seed,
                steps,
                folder,
                designs[k],
                friction,
                settings,
                plant,
                parts.sensors,
                parts.estimator,
                here,
                tick,
                # plant index k of a distribution, none for one plant: evaluate's draw for (seed, plant)
                drawn_start_force(plant.params.F_ref, scenario.start_spread, seed, k if parts.distribution else None),
                calibrate,
            )
            if calibrate:
                write_json(folder / "calibration.json", cals[k].to_dict())
                runs[key]["files"]["calibration"] = str(folder / "calibration.json")
        return runs

    # a bar of the control steps on the console, none among the lines of --json
    runs = run_all(None) if as_json else progress_run(len(parts.plants) * steps, f"simulating {controller}", run_all)
    record_run(out, "simulate", [f for r in runs.values() for f in r["files"].values()])
    if parts.distribution is None:
        res = runs[controller] | ({"plant": info} if plant_preset is not None else {})
    else:
        res = {"plants": info, "runs": runs}
    if as_json:
        emit_json(res)
        return
    _print_table({k: r["metrics"] for k, r in runs.items()}, title=f"{controller}, seed {seed}")
    console.print("wrote " + ", ".join(v for r in runs.values() for v in r["files"].values()))


def _print_table(rows: dict[str, dict[str, Any]], title: str) -> None:
    """One row per controller: metrics of an episode, or mean / worst of an evaluation; then, where
    any ran with a model-based estimator, its errors against the true plant (a row per such controller)."""
    from grasp_twin.analysis.tables import (
        ESTIMATOR_COLUMNS,
        METRIC_COLUMNS,
        estimator_cells,
        has_estimator_errors,
        metric_cells,
    )

    table = unit_table(title, METRIC_COLUMNS, label="controller")
    for name, m in rows.items():
        table.add_row(name, *metric_cells(m))
    console.print(table)
    estimated = {name: m for name, m in rows.items() if has_estimator_errors(m)}
    if estimated:
        est = unit_table(f"{title}: the estimator against the true plant", ESTIMATOR_COLUMNS, label="controller")
        for name, m in estimated.items():
            est.add_row(name, *estimator_cells(m))
        console.print(est)


# --- evaluate and compare ----------------------------------------------------------------
def _seeds(text: str) -> list[int]:
    return parse_int_list(text, "--seeds")


@commands.command()
def evaluate(
    controller: Annotated[
        str, listing(typer.Option(), lambda: f"A controller: {registered_controllers().listing()}.")
    ] = "pid",
    seeds: Annotated[
        str,
        typer.Option(
            help="References: A:B (seeds A … B−1) or a,b,c; the default set is held out "
            "from data collection, which draws seeds from 0."
        ),
    ] = "1000:1020",
    steps: Annotated[int, typer.Option(callback=EVAL_STEPS_CHECK, help=EVAL_STEPS_HELP)] = 3000,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/evaluate/CONTROLLER).")] = None,
    friction: FrictionOpt = "sign",
    settings: SetOpt = None,
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
    params_file: ParamsOpt = None,
    plant_params_file: PlantParamsOpt = None,
    plant_option: PlantOptionOpt = None,
    plant_preset: PlantPresetOpt = None,
    plants: PlantsOpt = None,
    plant_seed: PlantSeedOpt = 0,
    plant_spread: PlantSpreadOpt = None,
    sensors: SensorsOpt = "ideal",
    observation: ObservationOpt = "full",
    estimator: EstimatorOpt = "none",
    calibrate: CalibrateOpt = False,
    bench_set: BenchSetOpt = None,
    calibrate_set: CalibrateSetOpt = None,
    start_spread: StartSpreadOpt = 0.0,
    scenario_path: Annotated[
        Path | None,
        typer.Option(
            "--scenario",
            help="A TOML scenario (design parameters, plant or plants, sensors, observation, estimator) "
            "in place of those options.",
        ),
    ] = None,
    as_json: JsonOpt = False,
    ctx: typer.Context = None,  # type: ignore[assignment]  # Typer's; None where a command calls it (the demo)
) -> None:
    """The metrics over many references (mean and worst) and the controller's compute per step.

    The controller is designed on --params; the plant is --plant-params or the --plant preset
    (default: the same as --params); --plants K runs every reference on K randomised plants.
    A --scenario file gives all of these at once.
    """
    from grasp_twin.analysis import plot_evaluation
    from grasp_twin.model.reference import reference_starts
    from grasp_twin.oracle.evaluate import evaluate_scenario

    seed_list = _seeds(seeds)
    starts = reference_starts(seed_list)
    if scenario_path is None:
        p = load_params(params_file)
        check_plant(p, starts)
        scenario = scenario_of_options(
            p,
            friction,
            plant_option,
            plant_params_file,
            plant_preset,
            plants,
            plant_seed,
            plant_spread,
            sensors,
            observation,
            estimator,
        )
        scenario = dataclasses.replace(
            with_calibration(scenario, calibrate, bench_set, calibrate_set), start_spread=start_spread
        )
        parts = scenario_parts(scenario, starts)
    else:
        if ctx is None:
            raise ValueError("--scenario is read from the command line (its context says which options it replaces)")
        scenario = scenario_file(ctx, scenario_path)
        p, friction, plant_seed = scenario.design, scenario.friction, scenario.plant_seed
        check_plant(p, starts, f"--scenario {scenario_path}: design")
        parts = scenario_parts(
            scenario, starts, {f.name: f"--scenario {scenario_path}: {f.name}" for f in dataclasses.fields(scenario)}
        )
    spec = controller_spec(controller, settings, friction)
    check_trained_estimator(spec, p, parts.plants[0], parts.sensors, parts.estimator, scenario.calibrate)
    from grasp_twin.oracle.evaluate import LOCKSTEP

    if scenario.start_spread and spec.name in LOCKSTEP:
        fail(f"{spec.name} runs in lock step from the plants' own rests: it takes no start spread", "--start-spread")
    folder = check_out_dir(out or Path("runs/evaluate") / spec.name)
    with plant_errors():
        res = progress_run(
            len(seed_list) * len(parts.plants),
            f"evaluating {controller}",
            lambda tick: evaluate_scenario(spec, seed_list, steps, scenario, parts, workers, ray_address, tick),
        )
    write_json(folder / "evaluation.json", res)
    plot_evaluation(res, folder / "evaluation.png")
    record_run(folder, "evaluate", [folder / "evaluation.json", folder / "evaluation.png"])
    if as_json:
        emit_json(res)
        return
    rows = {controller: res["table"]} | {f"  plant {pp['plant']}": pp["table"] for pp in res.get("per_plant", [])}
    on = f" × {len(parts.plants)} plants ({parts.preset}, seed {plant_seed})" if parts.distribution is not None else ""
    _print_table(rows, f"{controller} on {len(seed_list)} references{on} of {steps} steps (mean / worst)")
    for c in res.get("calibration", {}).get("per_plant", []):
        g, g0 = c["gain_errors"]["G_theta"], c["nominal_gain_errors"]["G_theta"]
        console.print(
            f"plant {c['plant']} calibrated on {c['holds']} holds ({c['duration_s']:.1f} s): force per motor angle "
            f"G_θ {100 * g:+.2f} % against the plant (nominal {100 * g0:+.1f} %)"
        )
    console.print(f"wrote {folder / 'evaluation.json'}, {folder / 'evaluation.png'}")


def _read_evaluation(path: Path) -> dict[str, Any]:
    from grasp_twin.oracle.evaluate import evaluation_gaps

    res = read_json(path, "FILES", "an evaluation.json of `grasp evaluate`")
    missing = evaluation_gaps(res)
    if missing:
        fail(f"{path} is not an evaluation of `grasp evaluate` (no {', '.join(missing)})", "FILES")
    return res


@commands.command()
def compare(
    files: Annotated[list[Path], typer.Argument(help="evaluation.json files of `grasp evaluate`.")],
    as_json: JsonOpt = False,
) -> None:
    """One table of several evaluations (e.g. the policy next to the oracles and baselines)."""
    from grasp_twin.oracle.evaluate import comparison

    rows, meta = comparison([_read_evaluation(f) for f in files])
    if len(meta) != 1:
        fail("the evaluations ran on different references, lengths or friction laws", "FILES")
    steps, friction, seeds = meta.pop()
    if as_json:
        emit_json(rows)
        return
    _print_table(
        rows,
        f"{len(seeds)} references (seeds {seeds[0]}…{seeds[-1]}), {steps} steps, {friction} friction; mean / worst",
    )


# --- codegen ----------------------------------------------------------------------------
@commands.command()
def codegen(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/codegen"),
    friction: FrictionOpt = "sign",
    params_file: ParamsOpt = None,
) -> None:
    """Standalone C (sources, header, example, Makefile) of the control step and the outputs."""
    from grasp_twin.model.symbolic.dynamics import GraspModel, ModelOptions
    from grasp_twin.model.symbolic.export import export_standalone

    p = load_params(params_file)
    check_out_dir(out)
    files = export_standalone(GraspModel(p, ModelOptions(friction=friction)), out)  # type: ignore[arg-type]
    record_run(out, "codegen", files)
    console.print("wrote " + ", ".join(str(f) for f in files) + f"\nbuild with: make -C {out}")


# --- bench ------------------------------------------------------------------------------
@bench_app.command("sim")
def bench_sim_cmd(
    steps: Annotated[
        int,
        typer.Option(callback=at_least(10, "control steps", maximum=1_000_000), help="Control steps per timed run."),
    ] = 1000,
    batch: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "trajectories", maximum=65536), help="Trajectories per batched call, at most 65536."
        ),
    ] = 64,
    repeats: Annotated[
        int, typer.Option(callback=at_least(3, "runs", maximum=1000), help="Timed runs; medians are reported.")
    ] = 15,
    as_json: JsonOpt = False,
) -> None:
    """Each backend's time per control step and its speed ratio to Numba, from one run."""
    from grasp_twin.analysis.bench import bench_sim
    from grasp_twin.analysis.tables import BENCH_SIM_COLUMNS, bench_sim_rows, c_build_note

    with Progress(console=console, transient=True, disable=as_json) as bar:
        task = bar.add_task("benchmarking", total=3)
        res = bench_sim(
            steps=steps,
            batch=batch,
            repeats=repeats,
            progress=lambda name: bar.update(task, advance=1, description=f"benchmarking {name}"),
        )
    if as_json:
        emit_json(res)
        return
    table = unit_table(
        f"time per control step (500 substeps), median of {repeats}; speed ratio = Numba's time / this",
        BENCH_SIM_COLUMNS,
        label="backend",
    )
    for row in bench_sim_rows(res, batch):
        table.add_row(*row)
    console.print(table)
    console.print(c_build_note(res), highlight=False, markup=False)


@bench_app.command("controllers")
def bench_controllers_cmd(
    steps: Annotated[
        int,
        typer.Option(callback=at_least(5, "control steps", maximum=100_000), help="Control steps on the reference."),
    ] = 200,
    seed: SeedOpt = 1000,
    lockstep: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "episodes", maximum=256),
            help="Episodes of the lock-step cmaes-fast row (1: no such row).",
        ),
    ] = 16,
    as_json: JsonOpt = False,
) -> None:
    """Each controller's compute per step on one reference, all in this process; ratios to CMA-ES."""
    from grasp_twin.analysis.tables import BENCH_CONTROLLER_COLUMNS, bench_controller_rows
    from grasp_twin.oracle.bench import bench_controllers, bench_rows

    total = bench_rows(lockstep=lockstep)
    with Progress(console=console, transient=True, disable=as_json) as bar:
        task = bar.add_task("benchmarking", total=total)
        res = bench_controllers(
            steps, seed, progress=lambda n: bar.update(task, advance=1, description=f"running {n}"), lockstep=lockstep
        )
    if as_json:
        emit_json(res)
        return
    table = unit_table(
        f"compute per control step, {steps} steps of reference {seed}, one process",
        BENCH_CONTROLLER_COLUMNS,
        label="controller",
    )
    for row in bench_controller_rows(res):
        table.add_row(*row)
    console.print(table)


@bench_app.command("labels")
def bench_labels_cmd(
    references: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "references", maximum=1000), help="Trajectories to label, one per reference."
        ),
    ] = 4,
    steps: Annotated[
        int,
        typer.Option(callback=at_least(1, "states", maximum=100_000), help="Visited states per trajectory."),
    ] = 500,
    repeats: Annotated[
        int, typer.Option(callback=at_least(1, "runs", maximum=100), help="Timed calls of each; medians are reported.")
    ] = 3,
    chunk: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "states", maximum=100_000),
            help="States per chunk, each labelled from the teacher's cold start.",
        ),
    ] = 250,
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """The mpc-qp teacher's labels per second for DAgger (oracle.labels), with --workers processes or
    on --ray, and in one process as the baseline, measured in the same run.

    The trajectories are the LQR's closed loop on references 1000 …. The rates follow a first,
    untimed call that builds the teacher and starts the workers; its time is shown apart.
    """
    from grasp_twin.analysis.tables import BENCH_LABEL_COLUMNS, bench_label_rows
    from grasp_twin.oracle.bench import bench_labels

    with Progress(console=console, transient=True, disable=as_json) as bar:
        task = bar.add_task("benchmarking", total=2 * (repeats + 1))
        res = bench_labels(
            references,
            steps,
            repeats,
            chunk,
            workers,
            ray_address,
            progress=lambda n: bar.update(task, advance=1, description=f"labelling: {n}"),
        )
    if as_json:
        emit_json(res)
        return
    table = unit_table(
        f"{res['labels']} labels ({references} × {steps} states, chunks of {chunk}), median of {repeats} calls "
        "after the first",
        BENCH_LABEL_COLUMNS,
        label="where",
    )
    for row in bench_label_rows(res):
        table.add_row(*row)
    console.print(table)
    if not res["identical"]:  # the labels depend only on the inputs and the chunk: a difference is a bug
        fail("the parallel labels differ from the one-process labels", "bench labels")


def __getattr__(name: str):
    # ``grasp_twin.cli.main:app`` was the entry point before the commands were split from the app;
    # resolved lazily so that this module never imports the app module that imports it.
    if name == "app":
        from .app import app

        return app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
