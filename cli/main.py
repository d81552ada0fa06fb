"""``grasp``: the command line on top of model → analysis.

Every command that computes figures can print them as JSON (``--json``) for scripts;
otherwise tables go to the terminal with rich.
"""

from __future__ import annotations

import os

# The controllers' matrices are 10×10: BLAS threads only add latency (OpenBLAS's thread
# wake-ups gave the MPC a p99 of 8 ms instead of 0.4 ms) and fight the episode-level
# parallelism. Set before NumPy loads; worker processes inherit it.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated, Any  # noqa: E402

import numpy as np  # noqa: E402
import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import Progress  # noqa: E402
from rich.table import Table  # noqa: E402

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Digital twin of a tendon-driven surgical grasper: simulate, linearise, generate code.")
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks (ratios against a baseline in the same run).")
app.add_typer(bench_app, name="bench")
console = Console(width=None if sys.stdout.isatty() else 150)  # tables stay readable when piped to a file

ParamsOpt = Annotated[Path | None, typer.Option("--params", help="TOML file of parameters (SI units).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]


def _params(path: Path | None):
    from grasp_twin.model.params import GraspParams, ParameterError

    if path is None:
        return GraspParams()
    try:
        return GraspParams.from_toml(path)
    except (ParameterError, OSError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--params") from None


def _emit_json(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=2, default=_jsonable))


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, complex):
        return [o.real, o.imag]
    raise TypeError(type(o).__name__)


# --- params -----------------------------------------------------------------------------
@app.command()
def params(params_file: ParamsOpt = None, as_json: JsonOpt = False) -> None:
    """The parameter table with units and sources, and the derived quantities."""
    from grasp_twin.model.params import GraspParams

    p = _params(params_file)
    if as_json:
        _emit_json(p.to_dict() | {name: getattr(p, name) for name in GraspParams.DERIVED})
        return
    table = Table(title="Grasp twin parameters (SI)")
    for col in ("name", "value", "unit", "source"):
        table.add_column(col)
    for name, unit, source in GraspParams.table():
        table.add_row(name, f"{getattr(p, name):.6g}", unit, source)
    for name in GraspParams.DERIVED:
        table.add_row(name, f"{getattr(p, name):.6g}", GraspParams.unit(name), "derived")
    console.print(table)


# --- linearize --------------------------------------------------------------------------
def _linear_summary(p, theta: float) -> dict[str, Any]:
    from grasp_twin.model.equilibrium import equilibrium
    from grasp_twin.model.linearize import linearize, modes

    eq = equilibrium(p, theta_g=theta)
    sys = linearize(p, eq.x, eq.u)
    return {
        "theta_g": theta,
        "x_eq": eq.x, "u_eq": eq.u,
        "states": list(sys.state_labels), "inputs": list(sys.input_labels), "outputs": list(sys.output_labels),
        "A": sys.A, "B": sys.B, "C": sys.C, "D": sys.D,
        "modes": [{"eigenvalue": [m.eigenvalue.real, m.eigenvalue.imag], "frequency_rad_s": m.frequency,
                   "damping": None if math.isnan(m.damping) else m.damping} for m in modes(sys)],
        "coulomb": "excluded (viscous friction only; sign() has no derivative)",
    }


def _print_modes(summary: dict[str, Any]) -> None:
    table = Table(title=f"Modes at the equilibrium, θ_g = {summary['theta_g']:g} rad (Coulomb terms excluded)")
    for col in ("eigenvalue [1/s]", "ω_n [rad/s]", "ζ"):
        table.add_column(col, justify="right")
    for m in summary["modes"]:
        re, im = m["eigenvalue"]
        table.add_row(f"{re:.4g} {'+' if im >= 0 else '-'} {abs(im):.4g}j", f"{m['frequency_rad_s']:.4g}",
                      "–" if m["damping"] is None else f"{m['damping']:.3f}")
    console.print(table)


@app.command()
def linearize(theta: Annotated[float, typer.Option(help="Jaw angle of the equilibrium [rad].")] = 0.0,
              params_file: ParamsOpt = None, as_json: JsonOpt = False) -> None:
    """A, B, C, D and the eigenvalues (damping, frequency) at the equilibrium holding F_ref."""
    summary = _linear_summary(_params(params_file), theta)
    if as_json:
        _emit_json(summary)
        return
    np.set_printoptions(precision=4, linewidth=140)
    for key in ("A", "B", "C", "D"):
        console.print(f"[bold]{key}[/bold] =\n{np.array2string(summary[key])}")
    console.print(f"states: {', '.join(summary['states'])}; inputs: {', '.join(summary['inputs'])}; "
                  f"outputs: {', '.join(summary['outputs'])}")
    _print_modes(summary)


# --- simulate ---------------------------------------------------------------------------
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Controller setting NAME=VALUE (repeatable).")]
ControllerOpt = Annotated[str, typer.Option(
    help="hold | open-loop:FILE.csv (header V_1,V_2, one row per step) | pid | lqr | cmaes | mpc | policy[:PATH]")]


def _settings(pairs: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs or []:
        name, sep, value = pair.partition("=")
        if not sep:
            raise typer.BadParameter(f"expected NAME=VALUE, got {pair!r}", param_hint="--set")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


def _spec(controller: str, pairs: list[str] | None):
    from grasp_twin.oracle.registry import ControllerSpec

    settings = _settings(pairs)
    if controller.startswith("policy:"):  # policy:PATH, an exported policy folder; plain "policy" is the shipped one
        controller, settings["path"] = "policy", controller.split(":", 1)[1]
    try:
        return ControllerSpec(controller, settings)
    except (ValueError, TypeError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--controller/--set") from None


def _simulate(controller: str, seed: int, steps: int, out: Path, p, friction: str,
              settings: list[str] | None = None) -> dict[str, Any]:
    from grasp_twin.analysis import plot_episode, read_voltages_csv, write_episode
    from grasp_twin.model.dynamics import ModelOptions
    from grasp_twin.model.episode import run_open_loop
    from grasp_twin.model.equilibrium import equilibrium
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.model.simulate import make_simulator

    ref = reference_from_seed(seed)
    extra: dict[str, Any] = {"controller": controller, "seed": seed, "friction": friction, "reference": ref.to_dict()}
    if controller.startswith("open-loop:"):
        try:
            U = read_voltages_csv(controller.split(":", 1)[1])
        except (ValueError, OSError) as exc:
            raise typer.BadParameter(str(exc), param_hint="--controller") from None
        if U.shape[0] < steps:
            raise typer.BadParameter(f"the CSV has {U.shape[0]} rows, fewer than --steps {steps}",
                                     param_hint="--controller")
        eq = equilibrium(p, theta_g=float(ref(0.0)))
        sim = make_simulator("c", p, ModelOptions(friction=friction))  # type: ignore[arg-type]
        ep = run_open_loop(sim, ref, eq.x, U[:steps])
    else:
        from grasp_twin.oracle.harness import run_closed_loop
        from grasp_twin.oracle.registry import make_controller

        spec = _spec(controller, settings)
        res = run_closed_loop(make_controller(spec, p, friction), ref, steps, p, friction)
        ep = res.episode
        extra |= res.compute_stats() | {"settings": spec.settings}
    files = write_episode(ep, out, extra)
    files["plot"] = plot_episode(ep, out / "episode.png", title=f"{controller}, seed {seed}")
    return {"metrics": ep.metrics().to_dict() | {k: v for k, v in extra.items() if k.startswith("compute")},
            "files": {k: str(v) for k, v in files.items()}}


@app.command()
def simulate(
    controller: ControllerOpt = "hold",
    seed: Annotated[int, typer.Option(help="Seed of the reference.")] = 0,
    steps: Annotated[int, typer.Option(min=1, help="Control steps of 1 ms.")] = 3000,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/simulate"),
    friction: Annotated[str, typer.Option(help="sign | stick-slip | viscous")] = "sign",
    settings: SetOpt = None,
    params_file: ParamsOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run a controller from the equilibrium at the reference's start; write CSV, metrics and a plot."""
    res = _simulate(controller, seed, steps, out, _params(params_file), friction, settings)
    if as_json:
        _emit_json(res)
        return
    _print_metrics(res["metrics"], title=f"{controller}, seed {seed}")
    console.print("wrote " + ", ".join(res["files"].values()))


def _print_metrics(m: dict[str, Any], title: str) -> None:
    _print_table({"": m}, title)


def _print_table(rows: dict[str, dict[str, Any]], title: str) -> None:
    """One row per controller: metrics of an episode, or mean/worst of an evaluation."""
    table = Table(title=title)
    cols = ("controller", "force err mean [%]", "force err max [N]", "angle err [%]", "angle err [rad]",
            "survived", "compute median [ms]", "compute p99 [ms]")
    for col in cols:
        table.add_column(col, justify="right")

    def cell(v: Any, fmt: str = ".3g") -> str:
        if v is None:
            return "–"
        if isinstance(v, dict) and "mean" in v:
            return f"{v['mean']:{fmt}} / {v['worst']:{fmt}}"
        if isinstance(v, dict):
            return f"{v['count']}/{v['of']}"
        return f"{v:{fmt}}" if isinstance(v, float) else str(v)

    for name, m in rows.items():
        ms = [m.get(k) for k in ("compute_median_s", "compute_p99_s")]
        table.add_row(name, *(cell(m[k]) for k in ("force_err_mean_pct", "force_err_max_N", "angle_err_pct",
                                                    "angle_err_mean_rad", "survived")),
                      *("–" if v is None else f"{1e3 * v:.3g}" for v in ms))
    console.print(table)


# --- evaluate and sweeps -----------------------------------------------------------------
WorkersOpt = Annotated[int | None, typer.Option(help="Local worker processes (default: all cores).")]
RayOpt = Annotated[str | None, typer.Option("--ray", help="Run on Ray: 'local' or a cluster address.")]
sweep_app = typer.Typer(no_args_is_help=True, help="Studies of the CMA-ES oracle (JSON + PNG under a run folder).")
app.add_typer(sweep_app, name="sweep")


def _progress_run(total: int, label: str, fn):
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task(label, total=total)
        return fn(lambda: bar.update(task, advance=1))


def _seeds(text: str) -> list[int]:
    from grasp_twin.oracle.evaluate import parse_seeds

    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--seeds") from None


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    from grasp_twin.model.atomic import write_json_atomic

    write_json_atomic(path, obj, default=_jsonable)


@app.command()
def evaluate(
    controller: Annotated[str, typer.Option(help="pid | lqr | cmaes | mpc | hold | policy[:PATH]")] = "pid",
    seeds: Annotated[str, typer.Option(help="References: A:B (seeds A … B−1) or a,b,c; the default set is held out "
                                            "from data collection, which draws seeds from 0.")] = "1000:1020",
    steps: Annotated[int, typer.Option(min=1)] = 3000,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/evaluate/CONTROLLER).")] = None,
    friction: Annotated[str, typer.Option(help="sign | stick-slip")] = "sign",
    settings: SetOpt = None,
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
    params_file: ParamsOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """The metrics over many references (mean and worst) and the controller's compute per step."""
    from grasp_twin.analysis import plot_evaluation
    from grasp_twin.oracle.evaluate import evaluate as run_evaluation

    spec, seed_list, p = _spec(controller, settings), _seeds(seeds), _params(params_file)
    res = _progress_run(len(seed_list), f"evaluating {controller}", lambda tick: run_evaluation(
        spec, seed_list, steps, p, friction, workers, ray_address, progress=tick))
    folder = out or Path("runs/evaluate") / spec.name
    _write_json(folder / "evaluation.json", res)
    plot_evaluation(res, folder / "evaluation.png")
    if as_json:
        _emit_json(res)
        return
    _print_table({controller: res["table"]}, f"{controller} on {len(seed_list)} references of {steps} steps "
                                             "(mean / worst)")
    console.print(f"wrote {folder / 'evaluation.json'}, {folder / 'evaluation.png'}")


@app.command()
def compare(files: Annotated[list[Path], typer.Argument(help="evaluation.json files of `grasp evaluate`.")],
            as_json: JsonOpt = False) -> None:
    """One table of several evaluations (e.g. the policy next to the oracles and baselines)."""
    rows, meta = {}, set()
    for f in files:
        res = json.loads(f.read_text())
        label = res["controller"] + (f" {res['settings']}" if res.get("settings") else "")
        rows[label] = res["table"]
        meta.add((res["steps"], res["friction"], tuple(r["seed"] for r in res["per_reference"])))
    if len(meta) != 1:
        raise typer.BadParameter("the evaluations ran on different references, lengths or friction laws")
    steps, friction, seeds = meta.pop()
    if as_json:
        _emit_json(rows)
        return
    _print_table(rows, f"{len(seeds)} references (seeds {seeds[0]}…{seeds[-1]}), {steps} steps, {friction} friction; "
                       "mean / worst")


def _log_range(text: str) -> list[float]:
    try:
        lo, hi, n = text.split(":")
        return [float(v) for v in np.logspace(np.log10(float(lo)), np.log10(float(hi)), int(n))]
    except ValueError:
        raise typer.BadParameter(f"expected LO:HI:N, got {text!r}", param_hint="--weights") from None


@sweep_app.command("pareto")
def sweep_pareto(
    weights: Annotated[str, typer.Option(help="w_F range LO:HI:N, log-spaced [1/N].")] = "1e-4:1:9",
    seeds: Annotated[str, typer.Option(help="References: A:B or a,b,c.")] = "0:2",
    steps: Annotated[int, typer.Option(min=1)] = 1000,
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/sweep/pareto"),
    settings: SetOpt = None,
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
) -> None:
    """Episode-level Pareto analysis of the CMA-ES oracle: w_F swept with w_θ fixed; the knee."""
    from grasp_twin.analysis import plot_front
    from grasp_twin.oracle import sweeps

    ws, seed_list, base = _log_range(weights), _seeds(seeds), _settings(settings)
    res = _progress_run(len(ws) * len(seed_list), "pareto sweep", lambda tick: sweeps.pareto(
        ws, seed_list, steps, None, base, workers, ray_address, progress=tick))
    _write_json(out / "pareto.json", res)
    front = res["front"]
    plot_front([r["angle_err_sum_rad"] for r in front], [r["force_err_sum_N"] for r in front],
               [f"{r['w_F']:.0e}" for r in front], "cumulative |θ_g − θ_ref| [rad·steps]",
               "cumulative |F_g − F_ref| [N·steps]", out / "pareto.png",
               highlight=[r["w_F"] for r in front].index(res["knee"]["w_F"]))
    table = Table(title=f"Pareto front (w_θ = {res['w_theta']}); knee at w_F = {res['knee']['w_F']:.3g}")
    for col in ("w_F [1/N]", "Σ angle err [rad]", "Σ force err [N]", "angle err [%]", "force err max [N]",
                "survived"):
        table.add_column(col, justify="right")
    for r in front:
        table.add_row(*(f"{r[k]:.3g}" for k in ("w_F", "angle_err_sum_rad", "force_err_sum_N", "angle_err_pct",
                                                 "force_err_max_N", "survived")))
    console.print(table)
    console.print(f"wrote {out / 'pareto.json'}, {out / 'pareto.png'}")


@sweep_app.command("horizon")
def sweep_horizon(
    horizons: Annotated[str, typer.Option(help="H values: A:B (A … B−1) or a,b,c.")] = "1:11",
    seeds: Annotated[str, typer.Option(help="References: A:B or a,b,c.")] = "0:2",
    steps: Annotated[int, typer.Option(min=1)] = 1000,
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/sweep/horizon"),
    settings: SetOpt = None,
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
) -> None:
    """CMA-ES error and compute per step against the horizon H."""
    from grasp_twin.analysis import plot_front
    from grasp_twin.oracle import sweeps

    hs, seed_list, base = _seeds(horizons), _seeds(seeds), _settings(settings)
    res = _progress_run(len(hs) * len(seed_list), "horizon sweep", lambda tick: sweeps.horizon(
        hs, seed_list, steps, None, base, workers, ray_address, progress=tick))
    _write_json(out / "horizon.json", res)
    rows = res["rows"]
    labels = [f"{1e3 * r['compute_median_s']:.1f} ms" for r in rows]
    plot_front([r["horizon"] for r in rows], [r["angle_err_pct"] for r in rows], labels, "horizon H [control steps]",
               "angle error [% of stroke]", out / "horizon.png", logx=False)
    table = Table(title="CMA-ES against the horizon")
    for col in ("H", "angle err [%]", "force err mean [%]", "force err max [N]", "compute median [ms]"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(str(r["horizon"]), f"{r['angle_err_pct']:.3g}", f"{r['force_err_mean_pct']:.3g}",
                      f"{r['force_err_max_N']:.3g}", f"{1e3 * r['compute_median_s']:.3g}")
    console.print(table)
    console.print(f"wrote {out / 'horizon.json'}, {out / 'horizon.png'}")


# --- codegen ----------------------------------------------------------------------------
@app.command()
def codegen(out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/codegen"),
            friction: Annotated[str, typer.Option(help="sign | stick-slip | viscous")] = "sign",
            params_file: ParamsOpt = None) -> None:
    """Standalone C (sources, header, example, Makefile) of the control step and the outputs."""
    from grasp_twin.model.dynamics import GraspModel, ModelOptions
    from grasp_twin.model.export import export_standalone

    files = export_standalone(GraspModel(_params(params_file), ModelOptions(friction=friction)), out)  # type: ignore[arg-type]
    console.print("wrote " + ", ".join(str(f) for f in files) + f"\nbuild with: make -C {out}")


# --- bench ------------------------------------------------------------------------------
@bench_app.command("sim")
def bench_sim_cmd(
    steps: Annotated[int, typer.Option(min=10, help="Control steps per timed run.")] = 1000,
    batch: Annotated[int, typer.Option(min=1, help="Trajectories per batched call.")] = 64,
    repeats: Annotated[int, typer.Option(min=3, help="Timed runs; medians are reported.")] = 15,
    as_json: JsonOpt = False,
) -> None:
    """Each backend's time per control step and its speed ratio to Numba, from one run."""
    from grasp_twin.analysis.bench import bench_sim

    with Progress(console=console, transient=True, disable=as_json) as bar:
        task = bar.add_task("benchmarking", total=3)
        res = bench_sim(steps=steps, batch=batch, repeats=repeats,
                        progress=lambda name: bar.update(task, advance=1, description=f"benchmarking {name}"))
    if as_json:
        _emit_json(res)
        return
    table = Table(title=f"µs per control step (500 substeps), median of {repeats}; × Numba = speed ratio")
    for col in ("backend", "µs / step", "ns / substep", "× Numba"):
        table.add_column(col, justify="right")
    for name, us in res["per_step_us"].items():
        label = {"numba": "numba (baseline)", "c_batch": f"c, batch {batch} (per trajectory)",
                 "numba_batch": f"numba, batch {batch} (per trajectory)"}.get(name, name)
        ratio = 1.0 if name == "numba" else res["ratio_vs_numba"][name]
        table.add_row(label, f"{us:.3f}", f"{res['ns_per_substep'][name]:.2f}", f"{ratio:.2f}")
    console.print(table)


@bench_app.command("controllers")
def bench_controllers_cmd(
    steps: Annotated[int, typer.Option(min=5, help="Control steps on the reference.")] = 200,
    seed: Annotated[int, typer.Option(help="Seed of the reference.")] = 1000,
    as_json: JsonOpt = False,
) -> None:
    """Each controller's compute per step on one reference, all in this process; ratios to CMA-ES."""
    from grasp_twin.analysis.bench import bench_controllers

    with Progress(console=console, transient=True, disable=as_json) as bar:
        task = bar.add_task("benchmarking", total=4)
        res = bench_controllers(steps, seed, progress=lambda n: bar.update(task, advance=1,
                                                                           description=f"running {n}"))
    if as_json:
        _emit_json(res)
        return
    table = Table(title=f"compute per control step, {steps} steps of reference {seed}, one process")
    for col in ("controller", "median [ms]", "p99 [ms]", "CMA-ES median / this", "angle err [%]", "force max [N]"):
        table.add_column(col, justify="right")
    for name, r in res["controllers"].items():
        table.add_row(name, f"{1e3 * r['compute_median_s']:.3g}", f"{1e3 * r['compute_p99_s']:.3g}",
                      f"{res['cmaes_over'][name]:.3g}", f"{r['angle_err_pct']:.3g}", f"{r['force_err_max_N']:.3g}")
    console.print(table)


# --- demo -------------------------------------------------------------------------------
@app.command()
def demo(out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/demo"),
         steps: Annotated[int, typer.Option(min=1, help="Control steps of the controller comparison.")] = 300,
         seed: int = 0) -> None:
    """Parameters, the linearisation, and every controller on one short reference, plotted together."""
    from grasp_twin.analysis import plot_episode
    from grasp_twin.oracle.harness import run_closed_loop
    from grasp_twin.oracle.registry import ControllerSpec, make_controller
    from grasp_twin.model.reference import reference_from_seed

    p = _params(None)
    params(None, False)
    _print_modes(_linear_summary(p, 0.0))
    from grasp_twin.learning.policy import SHIPPED

    ref = reference_from_seed(seed)
    episodes, rows = {}, {}
    names = ("hold", "pid", "lqr", "mpc", "cmaes") + (("policy",) if (SHIPPED / "policy.pt").exists() else ())
    for name in names:
        with console.status(f"running {name} for {steps} ms"):
            res = run_closed_loop(make_controller(ControllerSpec(name), p), ref, steps, p)
        episodes[name], rows[name] = res.episode, res.summary()
    _print_table(rows, f"every controller on reference {seed}, {steps} ms")
    path = plot_episode(episodes, out / "controllers.png", title=f"reference {seed}")
    _write_json(out / "controllers.json", rows)
    console.print(f"wrote {path}, {out / 'controllers.json'}")


from . import learn  # noqa: E402,F401  (registers collect, train, export, bench policy)

if __name__ == "__main__":
    app()
