"""``grasp``: the command line on top of model → analysis.

Every command that computes figures can print them as JSON (``--json``) for scripts;
otherwise tables go to the terminal with rich.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Digital twin of a tendon-driven surgical grasper: simulate, linearise, generate code.")
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks (ratios against a baseline in the same run).")
app.add_typer(bench_app, name="bench")
console = Console()

ParamsOpt = Annotated[Path | None, typer.Option("--params", help="TOML file of parameters (SI units).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]


def _params(path: Path | None):
    from model.params import GraspParams, ParameterError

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
    from model.params import GraspParams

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
    from model.equilibrium import equilibrium
    from model.linearize import linearize, modes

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
def _simulate(controller: str, seed: int, steps: int, out: Path, p, friction: str) -> dict[str, Any]:
    from analysis import plot_episode, read_voltages_csv, write_episode
    from model.episode import run_open_loop
    from model.dynamics import ModelOptions
    from model.equilibrium import equilibrium
    from model.reference import reference_from_seed
    from model.simulate import make_simulator

    ref = reference_from_seed(seed)
    eq = equilibrium(p, theta_g=float(ref(0.0)))
    if controller == "hold":
        U = np.tile(eq.u, (steps, 1))
    elif controller.startswith("open-loop:"):
        try:
            U = read_voltages_csv(controller.split(":", 1)[1])
        except (ValueError, OSError) as exc:
            raise typer.BadParameter(str(exc), param_hint="--controller") from None
        if U.shape[0] < steps:
            raise typer.BadParameter(f"the CSV has {U.shape[0]} rows, fewer than --steps {steps}",
                                     param_hint="--controller")
        U = U[:steps]
    else:
        raise typer.BadParameter(f"unknown controller {controller!r}; use hold or open-loop:FILE.csv",
                                 param_hint="--controller")
    sim = make_simulator("c", p, ModelOptions(friction=friction))  # type: ignore[arg-type]
    ep = run_open_loop(sim, ref, eq.x, U)
    extra = {"controller": controller, "seed": seed, "friction": friction, "reference": ref.to_dict()}
    files = write_episode(ep, out, extra)
    files["plot"] = plot_episode(ep, out / "episode.png", title=f"{controller}, seed {seed}")
    return {"metrics": ep.metrics().to_dict(), "files": {k: str(v) for k, v in files.items()}}


@app.command()
def simulate(
    controller: Annotated[str, typer.Option(help="hold | open-loop:FILE.csv (header V_1,V_2, one row per step)")]
    = "hold",
    seed: Annotated[int, typer.Option(help="Seed of the reference.")] = 0,
    steps: Annotated[int, typer.Option(min=1, help="Control steps of 1 ms.")] = 3000,
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/simulate"),
    friction: Annotated[str, typer.Option(help="sign | stick-slip | viscous")] = "sign",
    params_file: ParamsOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run a controller from the equilibrium at the reference's start; write CSV, metrics and a plot."""
    res = _simulate(controller, seed, steps, out, _params(params_file), friction)
    if as_json:
        _emit_json(res)
        return
    _print_metrics(res["metrics"], title=f"{controller}, seed {seed}")
    console.print("wrote " + ", ".join(res["files"].values()))


def _print_metrics(m: dict[str, Any], title: str) -> None:
    table = Table(title=title)
    for col in ("force err mean [%]", "force err max [N]", "angle err [%]", "angle err [rad]", "survived"):
        table.add_column(col, justify="right")
    pct = "–" if m["angle_err_pct"] is None else f"{m['angle_err_pct']:.3g}"
    table.add_row(f"{m['force_err_mean_pct']:.3g}", f"{m['force_err_max_N']:.3g}", pct,
                  f"{m['angle_err_mean_rad']:.3g}", str(m["survived"]))
    console.print(table)


# --- codegen ----------------------------------------------------------------------------
@app.command()
def codegen(out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/codegen"),
            friction: Annotated[str, typer.Option(help="sign | stick-slip | viscous")] = "sign",
            params_file: ParamsOpt = None) -> None:
    """Standalone C (sources, header, example, Makefile) of the control step and the outputs."""
    from model.dynamics import GraspModel, ModelOptions
    from model.export import export_standalone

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
    from analysis.bench import bench_sim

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


# --- demo -------------------------------------------------------------------------------
@app.command()
def demo(out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/demo"),
         steps: Annotated[int, typer.Option(min=1)] = 1000, seed: int = 0) -> None:
    """Parameters, the linearisation summary and a short simulated episode with its plot."""
    p = _params(None)
    params(None, False)
    _print_modes(_linear_summary(p, 0.0))
    res = _simulate("hold", seed, steps, out, p, "sign")
    _print_metrics(res["metrics"], title=f"holding voltages, open loop, {steps} ms, reference seed {seed}")
    console.print("wrote " + ", ".join(res["files"].values()))


if __name__ == "__main__":
    app()
