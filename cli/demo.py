"""``grasp demo``: the toolkit at its real settings in under a minute, and the report of it.

The demo composes the commands of :mod:`grasp_twin.cli.main` (each study runs as its own
command would, with its provenance), so this module imports that one; nothing imports this
module but :mod:`grasp_twin.cli.app`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from grasp_twin.analysis.report import SMOKE
from grasp_twin.model.settings import setting, validate
from grasp_twin.oracle.evaluate import MIN_EVAL_STEPS

from .common import (
    MAX_STEPS,
    MAX_STEPS_WHY,
    SeedOpt,
    at_least,
    check_out_dir,
    console,
    load_params,
)
from .main import (
    _linear_summary,
    _print_modes,
    _print_table,
    evaluate,
    params,
    sweep_friction,
    sweep_horizon,
    sweep_pareto,
)
from .provenance import provenance_as, record_run, write_json

commands = typer.Typer()
"""This module's command (merged into ``grasp`` by :mod:`grasp_twin.cli.app`)."""

SHIPPED_RESULTS = Path(__file__).resolve().parent.parent / "results"
"""Full runs of the studies too long for the demo, shipped with the checkout (their manifest.json
names the command and commit of each)."""
SHIPPED_SWEEPS = ("sweep/pareto", "sweep/horizon")
"""The CMA-ES sweeps under :data:`SHIPPED_RESULTS` (each minutes of the oracle at its budget)."""


@dataclass(frozen=True)
class DemoPlan:
    """What ``grasp demo`` runs. Every study it shows as a result runs at its own episode length and
    the oracle's default budget, on fewer references, plants and grid points than its full command.
    The CMA-ES sweeps cost minutes at that budget: the demo shows their shipped full runs beside a
    smoke run of each (the command working, at the oracle's budget, on short episodes). ``grasp demo
    --steps N`` shortens every episode to N steps; a run whose episodes are then shorter than its
    study's is a smoke run too. A smoke run is labelled so where the demo prints it and in the report."""

    trajectory_steps: int = setting(1000, "control steps", min=MIN_EVAL_STEPS, min_inclusive=True)
    """Length of the one-reference run of every controller (its figure: the trajectories) [control steps]."""
    eval_seeds: str = "1000:1002"
    """Held-out references of the evaluations on the paper's model (the protocol's: 1000:1020) [seeds A:B]."""
    eval_steps: int = setting(3000, "control steps", min=MIN_EVAL_STEPS, min_inclusive=True)
    """Episode length of the evaluations and the friction sweep: the protocol's [control steps]."""
    realistic_seeds: str = "1000:1001"
    """References of the realistic preset's evaluations, each on every drawn plant [seeds A:B]."""
    realistic_plants: int = setting(2, "plants", min=1, min_inclusive=True)
    """Plants drawn around the realistic preset, a quarter of each parameter's spread (the protocol's: 5) [plants]."""
    friction_mu_phi: str = "0,0.05,0.2"
    """μΦ of the friction sweep: none, the realistic preset's, and four times it [–]."""
    friction_seeds: str = "1000:1001"
    """References of the friction sweep (its default: 1000:1005) [seeds A:B]."""
    sweep_oracle: str = "cmaes-fast"
    """The CMA-ES oracle of the Pareto and horizon smoke runs, at its default budget (λ = 10, 40
    generations, H = 5 on the Pareto front): the batched one, that of the shipped full runs."""
    pareto_weights: str = "1e-3:1:4"
    """w_F of the Pareto smoke run, LO:HI:N log-spaced (the full run's: 1e-4:1:9) [1/N]."""
    horizons: str = "1,5"
    """H of the horizon smoke run (the full run's: 1 … 10) [control steps]."""
    sweep_seeds: str = "0:1"
    """References of the Pareto and horizon smoke runs (the full runs': 0:2) [seeds A:B]."""
    sweep_steps: int = setting(1000, "control steps", min=MIN_EVAL_STEPS, min_inclusive=True)
    """Episode length that gives the Pareto and horizon sweeps' figures: theirs [control steps]."""
    sweep_smoke_steps: int = setting(20, "control steps", min=MIN_EVAL_STEPS, min_inclusive=True)
    """Episode length of the Pareto and horizon smoke runs (~20 ms a step an episode at the oracle's
    budget: 1000-step episodes would take minutes) [control steps]."""

    def __post_init__(self) -> None:
        validate(self)


DEMO = DemoPlan()
"""The demo's plan (the command runs this one; its tests read it)."""
DEMO_SMOKE = SMOKE
"""How a run shortened by ``--steps`` is labelled where the demo prints it: the report's label."""


@dataclass(frozen=True)
class DemoRun:
    """One study run of the demo: the command it stands for and the function that does it."""

    label: str
    """What it is, as printed."""
    command: str
    """The ``grasp`` command line that repeats it on its own (recorded as its provenance)."""
    fn: Any
    """The command's function, called with ``kwargs``."""
    kwargs: dict[str, Any]
    """The command's options."""
    smoke: str | None = None
    """Why it is a smoke run (episodes shorter than the plan's), or None: its figures are results."""


def _demo_studies(out: Path, plan: DemoPlan, steps: int | None, policy: bool) -> list[DemoRun]:
    """The study runs of the demo, each as its own command would write it (nothing runs here).
    ``steps``: every episode's length instead of the plan's (shorter ones make smoke runs)."""
    runs = []

    def add(label: str, command: str, fn, length: int, run: int | None = None, **kw) -> None:
        # length: what gives the study's figures; run: what the demo runs unless --steps says otherwise
        n = (length if run is None else run) if steps is None else steps
        short = f"{n} steps an episode, not {length}" if n < length else None
        flags = "".join(
            f" --{k.replace('_', '-')} {v}" for k, v in kw.items() if k in ("sensors", "observation", "estimator")
        )
        runs.append(DemoRun(label, command.format(steps=n, flags=flags), fn, kw | {"steps": n}, short))

    seeds = plan.eval_seeds
    for name in ("pid", "lqr", "mpc") + (("policy",) if policy else ()):
        folder = out / "evaluate" / "paper" / name
        add(
            f"evaluate {name}, paper model",
            f"grasp evaluate --controller {name} --seeds {seeds} --steps {{steps}} --workers 1 --out {folder}",
            evaluate,
            plan.eval_steps,
            controller=name,
            seeds=seeds,
            out=folder,
            workers=1,
        )
    proximal = {"sensors": "realistic", "observation": "proximal", "estimator": "ekf"}
    spread = f"--plant realistic --plants {plan.realistic_plants} --plant-spread 0.25"
    for obs, extra in (("full", {}), ("proximal", proximal)):
        folder = out / "evaluate" / f"realistic-{obs}" / "lqr"
        add(
            f"evaluate lqr, realistic preset × {plan.realistic_plants} plants (a quarter of the spread), "
            f"{obs} observation",
            f"grasp evaluate --controller lqr --seeds {plan.realistic_seeds} --steps {{steps}} {spread}{{flags}} "
            f"--workers 1 --out {folder}",
            evaluate,
            plan.eval_steps,
            controller="lqr",
            seeds=plan.realistic_seeds,
            out=folder,
            workers=1,
            plant_preset="realistic",
            plants=plan.realistic_plants,
            plant_spread=0.25,
            **extra,
        )
    folder = out / "sweep" / "friction"
    add(
        "sweep friction, pid and lqr",
        f"grasp sweep friction --controllers pid,lqr --mu-phi {plan.friction_mu_phi} --seeds {plan.friction_seeds} "
        f"--steps {{steps}} --workers 1 --out {folder}",
        sweep_friction,
        plan.eval_steps,
        controllers="pid,lqr",
        mu_phi=plan.friction_mu_phi,
        seeds=plan.friction_seeds,
        out=folder,
        workers=1,
    )
    oracle, smoke_steps = f"--oracle {plan.sweep_oracle}", plan.sweep_smoke_steps
    folder = out / "sweep" / "pareto"
    add(
        f"sweep pareto, {plan.sweep_oracle} at its default budget",
        f"grasp sweep pareto --weights {plan.pareto_weights} --seeds {plan.sweep_seeds} --steps {{steps}} {oracle} "
        f"--workers 1 --out {folder}",
        sweep_pareto,
        plan.sweep_steps,
        smoke_steps,
        weights=plan.pareto_weights,
        seeds=plan.sweep_seeds,
        out=folder,
        oracle=plan.sweep_oracle,
        workers=1,
    )
    folder = out / "sweep" / "horizon"
    add(
        f"sweep horizon, {plan.sweep_oracle} at its default budget",
        f"grasp sweep horizon --horizons {plan.horizons} --seeds {plan.sweep_seeds} --steps {{steps}} {oracle} "
        f"--workers 1 --out {folder}",
        sweep_horizon,
        plan.sweep_steps,
        smoke_steps,
        horizons=plan.horizons,
        seeds=plan.sweep_seeds,
        out=folder,
        oracle=plan.sweep_oracle,
        workers=1,
    )
    return runs


def _demo_shipped(out: Path, shipped: Path = SHIPPED_RESULTS) -> None:
    """Copy the shipped full runs of the CMA-ES sweeps into OUT/shipped, each one's manifest marked
    with where it was shipped (the report labels its figures a shipped result)."""
    import shutil
    from dataclasses import replace

    from grasp_twin.model.atomic import write_json_atomic
    from grasp_twin.model.manifest import MANIFEST, ManifestError, read_manifest

    for rel in SHIPPED_SWEEPS:
        src, dst = shipped / rel, out / "shipped" / rel
        try:
            m = read_manifest(src, f"sweep-{rel.split('/')[1]}")
        except ManifestError as exc:
            console.print(
                f"  no shipped full run of {rel} ({exc}): `grasp {rel.replace('/', ' ')} --oracle "
                f"cmaes-fast` makes one",
                highlight=False,
                markup=False,
            )
            continue
        shutil.copytree(src, dst)
        write_json_atomic(dst / MANIFEST, replace(m, shipped_from=f"{shipped.name}/{rel}").to_dict())
        command = m.command or "?"
        console.print(
            f"  shipped full run, {rel.replace('/', ' ')}: {command} (copied to {dst})", highlight=False, markup=False
        )


def _run_quietly(run: DemoRun) -> None:
    """A study run with its own table captured (a line per run is printed instead)."""
    with console.status(f"running {run.label}"), console.capture(), provenance_as(run.command, run.smoke, run.kwargs):
        run.fn(**run.kwargs)
    tag = f" [{DEMO_SMOKE}: {run.smoke}]" if run.smoke else ""
    console.print(f"  {run.label}{tag}: {run.command}", highlight=False, markup=False)


def _demo_hysteresis(out: Path) -> None:
    from grasp_twin.analysis.plots import plot_hysteresis
    from grasp_twin.model.realism.hysteresis import clamped_sweep
    from grasp_twin.model.realism.presets import preset

    folder = out / "hysteresis"
    command = f"grasp hysteresis --plant realistic --out {folder}"
    settings = {"plant": "realistic", "amplitude": 4.0, "period": 1.0}
    with console.status("running the hysteresis sweep"), provenance_as(command, settings=settings):
        sweep = clamped_sweep(preset("realistic"), amplitude=4.0, period=1.0)
        plot_hysteresis(sweep, folder / "hysteresis.png", title="realistic plant, jaw clamped")
        write_json(
            folder / "hysteresis.json", {"plant": "realistic", "amplitude_rad": 4.0, "period_s": 1.0} | sweep.summary()
        )
        record_run(folder, "hysteresis", [folder / "hysteresis.json", folder / "hysteresis.png"])
    console.print(f"  hysteresis, realistic preset: {command}", highlight=False, markup=False)


@commands.command()
def demo(
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/demo"),
    steps: Annotated[
        int | None,
        typer.Option(
            callback=at_least(MIN_EVAL_STEPS, "control steps", maximum=MAX_STEPS, max_why=MAX_STEPS_WHY),
            help=f"Control steps of every episode instead of each study's own ({DEMO.trajectory_steps} for the "
            f"controllers, {DEMO.eval_steps} for the evaluations and the friction sweep; the CMA-ES sweeps "
            f"are smoke runs of {DEMO.sweep_smoke_steps}); a study whose episodes this shortens is a smoke "
            f'run, labelled so ("{SMOKE}").',
        ),
    ] = None,
    seed: SeedOpt = 0,
) -> None:
    """Parameters, the linearisation, every controller on one reference (CMA-ES: the batched oracle at
    its default budget), then each study at its own episode length on fewer references and plants
    than its full command: evaluations on the paper's model (PID, LQR, MPC, the policy) and on the
    realistic preset (LQR, full and proximal-only observation), hysteresis, the friction sweep. The
    Pareto and horizon sweeps of the CMA-ES oracle take minutes: their shipped full runs (results/),
    beside a smoke run of each. The report of them all: OUT/report/index.html."""
    from grasp_twin.analysis import plot_episode
    from grasp_twin.analysis.report import build_report
    from grasp_twin.learning.policy import SHIPPED
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.oracle.harness import run_closed_loop
    from grasp_twin.oracle.registry import ControllerSpec, make_controller

    check_out_dir(out)
    p = load_params(None)
    params(None, False)
    _print_modes(_linear_summary(p, 0.0))
    ref = reference_from_seed(seed)
    n = DEMO.trajectory_steps if steps is None else steps
    short = f"{n} steps an episode, not {DEMO.trajectory_steps}" if n < DEMO.trajectory_steps else None
    episodes, rows = {}, {}
    policy = (SHIPPED / "policy.safetensors").exists()
    names = ("hold", "pid", "lqr", "mpc", "cmaes-fast") + (("policy",) if policy else ())
    for name in names:
        with console.status(f"running {name} for {n} ms"):
            res = run_closed_loop(make_controller(ControllerSpec(name), p), ref, n, p)
        episodes[name], rows[name] = res.episode, res.summary()
    _print_table(rows, f"every controller on reference {seed}, {n} ms" + (f" ({DEMO_SMOKE}: {short})" if short else ""))
    path = plot_episode(episodes, out / "controllers.png", title=f"reference {seed}")
    with provenance_as(None, short):
        write_json(out / "controllers.json", rows)
        record_run(out, "demo", [out / "controllers.json", path])
    console.print(f"wrote {path}, {out / 'controllers.json'}")
    console.print(f"each study, on fewer references and grid points than its full command, under {out}:")
    for run in _demo_studies(out, DEMO, steps, policy):
        _run_quietly(run)
    _demo_hysteresis(out)
    _demo_shipped(out)
    with console.status("writing the report"):
        rep = build_report(out, out / "report")
    console.print(
        f"wrote the report: {rep['html']} and {rep['markdown']}; open it with\n"
        f"  xdg-open {rep['html']}\nor file://{Path(rep['html']).resolve()}",
        highlight=False,
        markup=False,
    )
