"""``grasp sweep pareto|horizon|friction``: studies of the CMA-ES oracle and of every controller against
the tendon path's friction (JSON + PNG under a run folder); the grids and the runs are
:mod:`grasp_twin.oracle.sweeps`'s, the plots :mod:`grasp_twin.analysis`'s."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .common import (
    EVAL_STEPS_CHECK,
    EVAL_STEPS_HELP,
    JsonOpt,
    RayOpt,
    SetOpt,
    WorkersOpt,
    check_out_dir,
    console,
    emit_json,
    fail,
    listing,
    parse_int_list,
    plant_errors,
    progress_run,
    typed_settings,
    unit_table,
)
from .common import controllers as registered_controllers
from .provenance import record_run, write_json

sweep_app = typer.Typer(no_args_is_help=True, help="Studies of the CMA-ES oracle (JSON + PNG under a run folder).")
"""``grasp sweep`` (added to ``grasp`` by :mod:`grasp_twin.cli.main`)."""


def _seeds(text: str) -> list[int]:
    return parse_int_list(text, "--seeds")


def _log_range(text: str) -> list[float]:
    """``--weights LO:HI:N`` (:func:`oracle.sweeps.log_range`), or its error in one line."""
    from grasp_twin.oracle.sweeps import log_range

    try:
        return log_range(text)
    except ValueError as exc:
        fail(str(exc), f"--weights {text}")


def _sweep_base(pairs: list[str] | None, swept: str, oracle: str) -> dict[str, Any]:
    from grasp_twin.oracle.registry import _classes
    from grasp_twin.oracle.sweeps import SWEEP_ORACLES

    if oracle not in SWEEP_ORACLES:
        fail(f"must be one of {', '.join(SWEEP_ORACLES)}, got {oracle!r}", "--oracle")
    cls = _classes(oracle)[0]
    if cls is None:  # both sweep oracles have a settings record
        raise TypeError(f"{oracle} has no settings record")
    base = typed_settings(cls, pairs)
    if swept in base:
        fail(f"{swept} is what this sweep varies; it cannot also be set", "--set")
    return base


SweepOracleOpt = Annotated[
    str,
    typer.Option(
        "--oracle",
        help="cmaes (pycma, the paper's oracle) | cmaes-fast (the batched one: the same objective and budget, "
        "each grid point's episodes in lock step; faster).",
    ),
]


@sweep_app.command("pareto")
def sweep_pareto(
    weights: Annotated[str, typer.Option(help="w_F range LO:HI:N, log-spaced, 0 < LO < HI [1/N], N ≥ 3.")] = "1e-4:1:9",
    seeds: Annotated[str, typer.Option(help="References: A:B or a,b,c.")] = "0:2",
    steps: Annotated[int, typer.Option(callback=EVAL_STEPS_CHECK, help=EVAL_STEPS_HELP)] = 1000,
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/sweep/pareto"),
    oracle: SweepOracleOpt = "cmaes",
    settings: SetOpt = None,
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
) -> None:
    """Episode-level Pareto analysis of the CMA-ES oracle: w_F swept with w_θ fixed; the knee."""
    from grasp_twin.analysis import plot_pareto
    from grasp_twin.analysis.tables import PARETO_COLUMNS, pareto_rows, sweep_budget
    from grasp_twin.oracle import sweeps

    ws, seed_list, base = _log_range(weights), _seeds(seeds), _sweep_base(settings, "w_F", oracle)
    check_out_dir(out)
    res = progress_run(
        len(ws) * len(seed_list),
        "pareto sweep",
        lambda tick: sweeps.pareto(
            ws, seed_list, steps, None, base, workers, ray_address, progress=tick, oracle=oracle
        ),
    )
    write_json(out / "pareto.json", res)
    plot_pareto(res, out / "pareto.png")
    record_run(out, "sweep-pareto", [out / "pareto.json", out / "pareto.png"])
    table = unit_table(
        f"Pareto front ({sweep_budget(res)}; w_θ = {res['w_theta']} 1/rad); knee at w_F = {res['knee']['w_F']:.3g} 1/N",
        PARETO_COLUMNS,
        label="w_F [1/N]",
    )
    for row in pareto_rows(res):
        table.add_row(*row)
    console.print(table)
    console.print(f"wrote {out / 'pareto.json'}, {out / 'pareto.png'}")


@sweep_app.command("horizon")
def sweep_horizon(
    horizons: Annotated[str, typer.Option(help="H values ≥ 1 [control steps]: A:B (A … B−1) or a,b,c.")] = "1:11",
    seeds: Annotated[str, typer.Option(help="References: A:B or a,b,c.")] = "0:2",
    steps: Annotated[int, typer.Option(callback=EVAL_STEPS_CHECK, help=EVAL_STEPS_HELP)] = 1000,
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/sweep/horizon"),
    oracle: SweepOracleOpt = "cmaes",
    settings: SetOpt = None,
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
) -> None:
    """CMA-ES error and compute per step against the horizon H."""
    from grasp_twin.analysis import plot_horizon
    from grasp_twin.analysis.tables import HORIZON_COLUMNS, horizon_rows, sweep_budget
    from grasp_twin.oracle import sweeps
    from grasp_twin.oracle.harness import MAX_HORIZON

    hs = parse_int_list(horizons, "--horizons", "horizons", 1, MAX_HORIZON, "horizons")

    if max(hs) > MAX_HORIZON:
        fail(f"H = {max(hs)} is beyond the planners' {MAX_HORIZON} [control steps]", "--horizons")
    seed_list, base = _seeds(seeds), _sweep_base(settings, "horizon", oracle)
    check_out_dir(out)
    res = progress_run(
        len(hs) * len(seed_list),
        "horizon sweep",
        lambda tick: sweeps.horizon(
            hs, seed_list, steps, None, base, workers, ray_address, progress=tick, oracle=oracle
        ),
    )
    write_json(out / "horizon.json", res)
    plot_horizon(res, out / "horizon.png")
    record_run(out, "sweep-horizon", [out / "horizon.json", out / "horizon.png"])
    table = unit_table(f"CMA-ES against the horizon ({sweep_budget(res)})", HORIZON_COLUMNS, label="H [control steps]")
    for row in horizon_rows(res):
        table.add_row(*row)
    console.print(table)
    console.print(f"wrote {out / 'horizon.json'}, {out / 'horizon.png'}")


@sweep_app.command("friction")
def sweep_friction(
    controllers: Annotated[
        str, listing(typer.Option(), lambda: f"Comma-separated controllers of {', '.join(registered_controllers())}.")
    ] = "pid,lqr,mpc",
    mu_phi: Annotated[str, typer.Option("--mu-phi", help="μΦ values ≥ 0 [–], increasing, comma-separated.")] = (
        ",".join(f"{m:g}" for m in (0.0, 0.025, 0.05, 0.1, 0.2, 0.4, 0.9))
    ),
    observation: Annotated[
        str,
        typer.Option(
            help="full (ideal sensors of every channel) | proximal (realistic proximal sensors through the EKF)."
        ),
    ] = "full",
    seeds: Annotated[str, typer.Option(help="References: A:B or a,b,c.")] = "1000:1005",
    steps: Annotated[int, typer.Option(callback=EVAL_STEPS_CHECK, help=EVAL_STEPS_HELP)] = 3000,
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/sweep/friction"),
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Every controller against the plant's tendon-path friction μΦ (the realistic preset; the
    controllers designed on the paper's model)."""
    from grasp_twin.analysis import plot_friction_sweep
    from grasp_twin.analysis.tables import FRICTION_COLUMNS, friction_rows
    from grasp_twin.oracle import sweeps
    from grasp_twin.oracle.registry import CONTROLLERS

    names = [c.strip() for c in controllers.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown:
        fail(CONTROLLERS.unknown(unknown[0]), "--controllers")
    if not names or len(set(names)) != len(names):
        fail(f"need distinct known controllers ({', '.join(CONTROLLERS)}), got {controllers!r}", "--controllers")
    try:
        grid = sweeps.mu_phi_grid(mu_phi)
    except ValueError as exc:
        fail(str(exc), "--mu-phi")
    if observation not in ("full", "proximal"):
        fail(f"must be 'full' or 'proximal', got {observation!r}", "--observation")
    seed_list = _seeds(seeds)
    check_out_dir(out)
    with plant_errors():
        res = progress_run(
            len(names) * len(grid) * len(seed_list),
            "friction sweep",
            lambda tick: sweeps.friction(
                names, grid, seed_list, steps, observation, workers=workers, ray_address=ray_address, progress=tick
            ),
        )
    write_json(out / "friction.json", res)
    plot_friction_sweep(res, out / "friction.png")
    record_run(out, "sweep-friction", [out / "friction.json", out / "friction.png"])
    if as_json:
        emit_json(res)
        return
    table = unit_table(
        f"Controllers against tendon-path friction ({res['observation']} observation)",
        FRICTION_COLUMNS,
        label="controller",
    )
    for row in friction_rows(res):
        table.add_row(*row)
    console.print(table)
    console.print(f"wrote {out / 'friction.json'}, {out / 'friction.png'}")
