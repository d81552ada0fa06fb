"""``grasp collect``, ``grasp train iql|td3|compare|residual|residual-dagger|distil|student`` and ``grasp study
scaling`` (the exported policy's commands are :mod:`grasp_twin.cli.policy`'s)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from .common import (
    MAX_STEPS,
    MAX_STEPS_WHY,
    ParamsOpt,
    RayOpt,
    SetOpt,
    WorkersOpt,
    at_least,
    at_most,
    console,
    controllers,
    estimators,
    listing,
    load_params,
    parse_int_list,
    preset_help,
    sensor_models,
)
from .common import emit_json as _emit_json
from .learnopts import MAX_UPDATES
from .learnopts import dataset_episodes as _dataset
from .learnopts import iql_start as _iql_start
from .learnopts import make as _make
from .learnopts import overrides as _overrides
from .learnopts import progress_bar as _bar
from .learnopts import refuse as _fail
from .learnopts import task_env as _task_env
from .learnopts import writable as _writable
from .provenance import record_run

app = typer.Typer()  # this module's commands; grasp_twin.cli.app merges them into `grasp`

train_app = typer.Typer(no_args_is_help=True, help="Offline IQL, then online TD3 (resumable from checkpoints).")
app.add_typer(train_app, name="train")
study_app = typer.Typer(no_args_is_help=True, help="Studies of the learning pipeline (resumable; JSON, table, PNG).")
app.add_typer(study_app, name="study")


def _oracles() -> tuple[str, ...]:
    """The controllers that can label data (``learning.collect``): this package's, not the learned ones."""
    from grasp_twin.oracle.registry import oracle_names

    return oracle_names()


@app.command()
def collect(
    oracle: Annotated[
        str, listing(typer.Option(), lambda: f"The oracle: {controllers().listing(_oracles())}.")
    ] = "mpc",
    episodes: Annotated[
        int, typer.Option(callback=at_most(1_000_000, "episodes"), help="Episodes, one reference each (at most 10⁶).")
    ] = 10,
    out: Annotated[str, typer.Option(help="Minari dataset id, e.g. grasp/mpc-v0.")] = "grasp/mpc-v0",
    steps: Annotated[
        int,
        typer.Option(
            callback=at_most(MAX_STEPS, "control steps", MAX_STEPS_WHY),
            help=f"Steps per episode (at most {MAX_STEPS}).",
        ),
    ] = 3000,
    first_seed: Annotated[int, typer.Option(help="Reference seeds start here (evaluation uses 1000+).")] = 0,
    workers: WorkersOpt = None,  # refused beside --ray in either order (a bare min=1 let --ray … --workers N run)
    ray_address: RayOpt = None,
    settings: SetOpt = None,
    plant: Annotated[
        str,
        listing(
            typer.Option("--plant"),
            preset_help("Plant preset the episodes run on (the oracle is designed on the paper's parameters):"),
        ),
    ] = "paper",
    plant_spread: Annotated[
        float | None,
        typer.Option(
            "--plant-spread",
            help="Randomised plants: a new plant per episode within each parameter's stated "
            "uncertainty × this scale (drawn from the episode's seed).",
        ),
    ] = None,
    sensors: Annotated[
        str, listing(typer.Option("--sensors"), lambda: f"Sensor model: {sensor_models().listing()}.")
    ] = "ideal",
    observation: Annotated[str, typer.Option("--observation", help="full | proximal (motor side only).")] = "full",
    estimator: Annotated[
        str,
        listing(
            typer.Option("--estimator"),
            lambda: f"What the oracle reads: {estimators().listing()}; with settings as NAME:key=value,….",
        ),
    ] = "measured",
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Record oracle episodes in GraspForce-v1 into a Minari dataset; rerun the same command to resume.
    With --plant/--plant-spread/--sensors/--observation/--estimator the episodes are the
    sensorless problem's: drawn plants, the observation the env gives, the oracle reading its
    estimate (what it would have on the instrument).

    Refused (exit 2) for a malformed id, an id being collected by another process, or an id
    whose episodes were recorded with other settings."""
    from grasp_twin.learning.collect import CollectConfig, collect_dataset
    from grasp_twin.learning.datasets import DatasetError, check_dataset_id, datasets_root
    from grasp_twin.oracle.registry import CONTROLLERS, _classes

    from .common import check_sensors, estimator_option

    try:
        check_dataset_id(out)
    except DatasetError as exc:
        _fail(str(exc), "--out")
    if oracle not in _oracles():
        _fail(CONTROLLERS.unknown(oracle, names=_oracles(), kind="oracle"), "--oracle")
    settings_cls = _classes(oracle)[0]
    if settings and not settings_cls:
        _fail(f"the {oracle} oracle has no settings", "--set")
    oracle_settings = _overrides(settings_cls, settings) if settings_cls else {}
    check_sensors(sensors)
    est_name, est_settings = estimator_option(estimator, plant, allow_none=False)
    est = {} if est_name == "measured" and not est_settings else {"name": est_name} | est_settings
    cfg = _make(
        CollectConfig,
        {
            "oracle": oracle,
            "oracle_settings": oracle_settings,
            "episodes": episodes,
            "first_seed": first_seed,
            "max_steps": steps,
            "observation": observation,
            "sensors": sensors,
            "plant_preset": plant,
            "plant_spread": plant_spread,
            "estimator": est,
        },
        "--episodes/--steps/--first-seed/--set/--plant/--plant-spread/--sensors/--observation/--estimator",
    )
    bar, task = _bar(episodes, f"collecting {oracle} episodes")
    try:
        with bar:
            stats, ds = collect_dataset(out, cfg, workers, ray_address, progress=lambda: bar.update(task, advance=1))
    except DatasetError as exc:
        _fail(str(exc), "--out")
    res = stats | {
        "dataset": out,
        "episodes": ds.total_episodes,
        "total_steps": ds.total_steps,
        "path": str(datasets_root() / out),
    }
    if as_json:
        _emit_json(res)
        return
    console.print(
        f"dataset {out}: {ds.total_episodes} episodes, {ds.total_steps} transitions; recorded "
        f"{stats['recorded']} now ({stats['skipped']} already on disk) in {stats['wall_s']:.1f} s"
        + (f", {stats['transitions_per_s']:.0f} transitions/s" if stats["transitions_per_s"] else "")
    )


@train_app.command("iql")
def train_iql_cmd(
    dataset: Annotated[str, typer.Option(help="Minari dataset id.")],
    updates: Annotated[
        int | None,
        typer.Option(
            callback=at_most(MAX_UPDATES, "updates"), help="Gradient updates (default: the paper's 10⁶; at most 10⁸)."
        ),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/iql/DATASET).")] = None,
    settings: SetOpt = None,
) -> None:
    """Offline IQL on the dataset; checkpoints every K updates; rerun to resume (same settings and dataset)."""
    from grasp_twin.learning.offline import IQLSettings, train_iql
    from grasp_twin.learning.runs import RunError
    from grasp_twin.model.atomic import write_json_atomic

    overrides = _overrides(IQLSettings, settings) | ({"updates": updates} if updates is not None else {})
    s = _make(IQLSettings, overrides, "--updates/--set")
    folder = out or Path("runs/iql") / dataset.replace("/", "__")
    eps, ident = _dataset(dataset, "--dataset")
    _writable(folder, "--out", "run.json")
    bar, task = _bar(s.updates, "IQL updates")
    try:
        with bar:
            res = train_iql(eps, s, folder, progress=lambda n: bar.update(task, completed=n), dataset_id=ident["id"])
    except RunError as exc:
        _fail(str(exc), "--out")
    res.pop("algo")
    write_json_atomic(folder / "result.json", res)
    record_run(folder, "train-iql")
    console.print(
        f"IQL: {res['updates']} updates ({res['updates_this_run']} now, "
        f"{res['updates_per_s'] or 0:.0f} updates/s) on {res['transitions']} transitions → {folder}"
    )


@study_app.command("scaling")
def study_scaling_cmd(
    dataset: Annotated[str, typer.Option(help="Minari dataset id; its first N episodes (seed order) train each run.")],
    episodes: Annotated[str, typer.Option(help="Episode counts N, increasing: a,b,c.")] = "10,30,100",
    updates: Annotated[str, typer.Option(help="IQL update counts U, increasing: each run's checkpoints.")] = (
        "5000,20000,50000"
    ),
    eval_seeds: Annotated[str, typer.Option(help="Held-out references: A:B (seeds A … B−1) or a,b,c.")] = "1000:1020",
    eval_steps: Annotated[
        int,
        typer.Option(
            callback=at_least(
                2,
                "control steps",
                " (the angle error is a share of the reference's stroke)",
                maximum=MAX_STEPS,
                max_why=MAX_STEPS_WHY,
            ),
            help="Control steps of 1 ms per held-out reference.",
        ),
    ] = 3000,
    out: Annotated[Path | None, typer.Option(help="Study folder (default runs/scaling/DATASET).")] = None,
    workers: WorkersOpt = None,
    settings: Annotated[
        list[str] | None,
        typer.Option("--set", help="IQL setting NAME=VALUE (repeatable; the update counts come from --updates)."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print scaling.json instead of the table.")] = False,
) -> None:
    """Held-out quality of offline IQL against the episodes it learns from and its updates: one
    run per N, evaluated at each U (return, angle and force errors, survival). Writes
    scaling.json, scaling.md and scaling.png; rerun the same command to resume. The held-out
    figures are reported only: nothing is chosen by them."""
    from grasp_twin.analysis.scaling import COLUMNS, scaling_rows, write_scaling_report
    from grasp_twin.learning.datasets import DatasetError, check_dataset_id
    from grasp_twin.learning.offline import IQLSettings
    from grasp_twin.learning.scaling import ScalingSpec, StudyError, load_study_data, parse_grid, run_study

    try:
        grid_n = parse_grid(episodes, "episode counts", "episodes")
    except StudyError as exc:
        _fail(str(exc), "--episodes")
    try:
        grid_u = parse_grid(updates, "update counts", "updates")
    except StudyError as exc:
        _fail(str(exc), "--updates")
    seeds = parse_int_list(eval_seeds, "--eval-seeds")
    overrides = _overrides(IQLSettings, settings)
    if "updates" in overrides:
        _fail("the update counts are given by --updates, not --set updates=…", "--set")
    iql = _make(IQLSettings, overrides | {"updates": grid_u[-1]})
    spec = _make(
        ScalingSpec,
        {
            "dataset": dataset,
            "episodes": grid_n,
            "updates": grid_u,
            "eval_seeds": tuple(seeds),
            "eval_steps": eval_steps,
            "iql": iql,
        },
        "--episodes/--updates/--eval-seeds",
    )
    try:
        check_dataset_id(dataset)
        data = load_study_data(dataset)
    except DatasetError as exc:
        _fail(str(exc), "--dataset")
    folder = out or Path("runs/scaling") / dataset.replace("/", "__")
    _writable(folder, "--out")

    def shown(cell: dict[str, Any]) -> None:
        angle = cell["angle_err_pct"]["mean"]
        console.print(
            f"N={cell['episodes']} U={cell['updates']}: held-out angle err "
            f"{'–' if angle is None else f'{angle:.4g}'} % of stroke, return {cell['return_mean']:.4g}, "
            f"survived {cell['survived']['count']}/{cell['survived']['of']}"
        )

    try:
        res = run_study(spec, folder, workers, data=data, on_cell=None if as_json else shown)
    except StudyError as exc:
        _fail(
            str(exc), {"episodes": "--episodes", "eval_seeds": "--eval-seeds", "iql": "--set"}.get(exc.about, "--out")
        )
    files = write_scaling_report(res, folder)
    record_run(folder, "study-scaling")
    if as_json:
        _emit_json(res)
        return
    table = Table(
        title=escape(
            f"scaling study on {dataset}: held-out references {eval_seeds}, {eval_steps} steps "
            "(reported, not used to choose)"
        )
    )
    for name, unit in COLUMNS:
        table.add_column(escape(f"{name} [{unit}]" if unit != "–" else name), justify="right")
    for row in scaling_rows(res["cells"]):
        table.add_row(*row)
    console.print(table)
    console.print(
        f"{len(res['computed_now'])} of {len(res['cells'])} cells computed now; "
        f"{folder / 'scaling.json'}, {files['table']}, {files['figure']}"
    )


@train_app.command("td3")
def train_td3_cmd(
    init: Annotated[Path, typer.Option(help="IQL run folder (its checkpoint.pt).")],
    steps: Annotated[
        int | None,
        typer.Option(
            callback=at_most(MAX_UPDATES, "env steps"),
            help="Environment steps (default: the paper's 2·10⁵; at most 10⁸).",
        ),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/td3/<IQL folder name>).")] = None,
    settings: SetOpt = None,
    # sb3 by default: 1.6-2.3x the updates/s of d3rlpy at batch 1024, same selected model
    # (docs/results/learning.md, "TD3 on stable-baselines3 or on d3rlpy")
    library: Annotated[str, typer.Option(help="sb3 (stable-baselines3) | d3rlpy: the TD3 implementation.")] = "sb3",
) -> None:
    """Online TD3 from the IQL model (actor, critics, targets, scalers); rerun to resume (same settings)."""
    from grasp_twin.learning.online import TD3Settings, train_td3
    from grasp_twin.learning.runs import RunError
    from grasp_twin.model.atomic import write_json_atomic

    if library not in ("sb3", "d3rlpy"):
        _fail(f"unknown library {library!r}; choose sb3 or d3rlpy", "--library")
    s = _make(
        TD3Settings,
        _overrides(TD3Settings, settings) | ({"steps": steps} if steps is not None else {}),
        "--steps/--set",
    )
    if library == "sb3":
        from grasp_twin.learning.sb3 import check_implemented
        from grasp_twin.learning.sb3 import train_sb3 as train_td3  # same arguments, files and result keys

        try:
            check_implemented(s)
        except ValueError as exc:
            _fail(str(exc), "--set")
    folder = out or Path("runs/td3") / init.name
    iql, eps, ident = _iql_start(init, folder)
    bar, task = _bar(s.steps, "TD3 env steps")
    try:
        with bar:
            res = train_td3(
                iql.algo,
                eps,
                s,
                folder,
                progress=lambda n: bar.update(task, completed=n),
                dataset_id=ident["id"],
                init={"iql_run": str(init.resolve()), "iql_record": iql.record},
            )
    except RunError as exc:
        _fail(str(exc), "--out")
    res.pop("algo")
    write_json_atomic(folder / "result.json", res, default=str)
    record_run(folder, "train-td3")
    console.print(
        f"TD3 ({library}): {res['steps']} env steps ({res['env_steps_per_s'] or 0:.0f}/s); transfer check "
        f"{res['transfer']}; best {res['best']} → {folder}"
    )


@train_app.command("compare")
def train_compare_cmd(
    init: Annotated[Path, typer.Option(help="IQL run folder (its checkpoint.pt): the start of every arm.")],
    arms: Annotated[
        str,
        typer.Option(
            help="Comma-separated arms: paper, warmup, bc, iql, mixed, layernorm (learning/finetune.py ARMS)."
        ),
    ] = "paper,warmup,bc,iql,mixed",
    steps: Annotated[
        int | None,
        typer.Option(
            callback=at_most(MAX_UPDATES, "env steps"),
            help="Env steps of each arm (default: the paper's 2·10⁵; at most 10⁸).",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="Folder of the arms' runs (default runs/compare/<IQL folder name>); rerun to resume."),
    ] = None,
    settings: Annotated[
        list[str] | None,
        typer.Option("--set", help="TD3 setting NAME=VALUE, or an arm's ARM.FIELD=VALUE (repeatable)."),
    ] = None,
    heldout: Annotated[
        str,
        typer.Option(
            help="Held-out references A:B or a,b,c on which the start and each "
            "arm's kept model run once at the end ('none': skip)."
        ),
    ] = "1000:1020",
    heldout_steps: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "control steps", maximum=MAX_STEPS, max_why=MAX_STEPS_WHY),
            help="Control steps per held-out reference.",
        ),
    ] = 3000,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Fine-tuning remedies against each other from the same IQL start, on the selection
    references: each arm its own resumable run folder; a JSON and Markdown table, with each
    kept model's figures on held-out references (reported, not used to choose)."""
    from grasp_twin.learning.finetune import ArmSettings, arm_overrides, check_heldout, compare, markdown, parse_arms
    from grasp_twin.learning.offline import load_checkpoint, windowed_episodes
    from grasp_twin.learning.online import TD3Settings
    from grasp_twin.learning.runs import RunError
    from grasp_twin.learning.sb3 import check_implemented
    from grasp_twin.model.settings import parse_value

    try:
        names = parse_arms(arms)
    except ValueError as exc:
        _fail(str(exc), "--arms")
    heldout_seeds = [] if heldout == "none" else parse_int_list(heldout, "--heldout")
    try:
        check_heldout(heldout_seeds)
    except ValueError as exc:
        _fail(str(exc), "--heldout")
    td3_pairs = [p for p in settings or [] if "." not in p.partition("=")[0]]
    arm_pairs: dict[str, Any] = {}
    for pair in settings or []:
        key, sep, value = pair.partition("=")
        if "." in key and sep:
            try:
                arm_pairs[key] = parse_value(ArmSettings, key.partition(".")[2], value)
            except ValueError as exc:
                _fail(str(exc), "--set")
    s = _make(
        TD3Settings,
        _overrides(TD3Settings, td3_pairs) | ({"steps": steps} if steps is not None else {}),
        "--steps/--set",
    )
    try:
        check_implemented(s)
        chosen = arm_overrides(arm_pairs, names)
    except (ValueError, TypeError) as exc:
        _fail(str(exc), "--set")
    folder = out or Path("runs/compare") / init.name
    iql, eps, ident = _iql_start(init, folder, marker=None)  # a comparison holds arms, not one run
    task_env = _task_env(iql, ident)
    eps = windowed_episodes(eps, task_env.history)
    bar, task = _bar(s.steps * len(chosen), "fine-tuning arms, env steps")
    done: dict[str, int] = {}

    def progress(name: str, n: int) -> None:
        done[name] = n
        bar.update(task, completed=sum(done.values()))

    try:
        with bar:
            table = compare(
                lambda: load_checkpoint(init / "checkpoint.pt", restore_rng=False)[0],
                eps,
                s,
                chosen,
                folder,
                dataset_id=ident["id"],
                n_steps=iql.record["settings"].get("n_steps", 1),
                init={"iql_run": str(init.resolve()), "iql_record": iql.record},
                progress=progress,
                heldout_seeds=heldout_seeds,
                heldout_steps=heldout_steps,
                task=task_env,
            )
    except RunError as exc:
        _fail(str(exc), "--out")
    record_run(folder, "train-compare")
    if as_json:
        _emit_json(table)
        return
    console.print(escape(markdown(table)))
    console.print(f"→ {folder / 'compare.json'}, {folder / 'compare.md'}")


@train_app.command("distil")
def train_distil_cmd(
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/distil"),
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
    settings: SetOpt = None,
    params_file: ParamsOpt = None,
) -> None:
    """Distil the QP-MPC (mpc-qp) into a policy on GraspForce-v2's 'rest' observation: behaviour cloning on the
    teacher's episodes, then DAgger rounds (the policy mixed with the teacher, every visited state labelled by
    the teacher); each round selected on held-apart references with its closed loop linearised; rerun to resume
    (same settings). --set NAME=VALUE sets DistilSettings (e.g. rounds=6, updates=6000, lambda_T=0.1).
    --params: the model the student learns on, the teacher's and the plant's (e.g. an instrument's
    calibration). Then `grasp export --run RUN --out FOLDER` writes the kept round as a policy."""
    from grasp_twin.learning.distil import DistilSettings, train_distil
    from grasp_twin.learning.runs import RunError

    model = {} if params_file is None else {"model": load_params(params_file).to_dict()}
    s = _make(DistilSettings, _overrides(DistilSettings, settings) | model, "--set")
    _writable(out, "--out", "run.json")
    try:
        res = train_distil(s, out, workers=workers, ray_address=ray_address, log=console.print)
    except RunError as exc:
        _fail(str(exc), "--out")
    record_run(out, "train-distil")
    console.print(f"kept round {res['best']} → {res['best_policy']} (grasp export --run {out} --out FOLDER)")


@train_app.command("residual-dagger")
def train_residual_dagger_cmd(
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/residual-dagger"),
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
    settings: SetOpt = None,
) -> None:
    """A residual on the PID's setpoints, force and jaw (on the adaptive EKF, proximal sensors), learned by DAgger
    from a privileged label: each applied setpoint less the error it left on the simulator's true plant, over the
    randomised realistic plants; each round selected on plants of their own seed, one that loses a grasp there
    never kept; rerun to resume (same settings). --set NAME=VALUE sets ResidualDaggerSettings (e.g.
    plant_spread=1, rounds=4). The kept round is a residual folder: --controller residual:PATH."""
    from grasp_twin.learning.residual_dagger import ResidualDaggerSettings, train_residual_dagger
    from grasp_twin.learning.runs import RunError

    s = _make(ResidualDaggerSettings, _overrides(ResidualDaggerSettings, settings), "--set")
    _writable(out, "--out", "run.json")
    try:
        res = train_residual_dagger(s, out, workers=workers, ray_address=ray_address, log=console.print)
    except RunError as exc:
        _fail(str(exc), "--out")
    record_run(out, "train-residual-dagger")
    if res["curve"][res["best"]]["score"][0] != 0:
        _fail(f"every round lost a grasp on the selection plants (see {out / 'curve.json'}); nothing to keep", "--set")
    console.print(f"kept round {res['best']} → {res['best_policy']} (--controller residual:{res['best_policy']})")


@train_app.command("student")
def train_student_cmd(
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/student"),
    workers: WorkersOpt = None,
    ray_address: RayOpt = None,
    settings: SetOpt = None,
) -> None:
    """The sensorless task's learned controller: DAgger from a privileged teacher (the PID designed on each drawn
    plant's own parameters, reading its true state) to a student reading a window of proximal measurements and
    voltages, over the randomised realistic plants (a new plant each episode); each round selected on plants of
    their own seed, a round that loses a grasp there never kept; rerun to resume (same settings). --set
    NAME=VALUE sets StudentSettings (e.g. plant_spread=1, rounds=8, history=8). Then `grasp export --run RUN
    --out FOLDER` writes the kept round as a policy, evaluated on the goal plants (plant seed 0)."""
    from grasp_twin.learning.runs import RunError
    from grasp_twin.learning.student import StudentSettings, train_student

    s = _make(StudentSettings, _overrides(StudentSettings, settings), "--set")
    _writable(out, "--out", "run.json")
    try:
        res = train_student(s, out, workers=workers, ray_address=ray_address, log=console.print)
    except RunError as exc:
        _fail(str(exc), "--out")
    record_run(out, "train-student")
    if res["curve"][res["best"]]["score"][0] != 0:
        _fail(f"every round lost a grasp on the selection plants (see {out / 'curve.json'}); nothing to keep", "--set")
    console.print(f"kept round {res['best']} → {res['best_policy']} (grasp export --run {out} --out FOLDER)")


@train_app.command("finetune")
def train_finetune_cmd(
    start: Annotated[Path, typer.Option(help="Distilled policy folder, the start.")] = Path("policies/grasp-distil"),
    method: Annotated[
        str,
        typer.Option(
            help="The arm: td3 (the paper's TD3), td3bc (TD3+BC toward the teacher's labels), iql (IQL online)."
        ),
    ] = "td3bc",
    steps: Annotated[
        int | None,
        typer.Option(callback=at_most(MAX_UPDATES, "env steps"), help="Env steps (default 15 000; at most 10⁸)."),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/finetune/METHOD).")] = None,
    settings: SetOpt = None,
) -> None:
    """Fine-tune a distilled policy online (new critics, the linear law frozen, the teacher labelling every
    online state for td3bc), selected on the 12 selection references with its loop linearised; a fine-tune
    that does not beat its start keeps it. Rerun to resume (same settings). --set NAME=VALUE sets
    FinetuneSettings (e.g. actor_lr=1e-5, critic_warmup=5000). Then `grasp export --run RUN --out FOLDER`."""
    from grasp_twin.learning.distil_finetune import FinetuneSettings, StartError, train_finetune
    from grasp_twin.learning.policy import PolicyError
    from grasp_twin.learning.runs import RunError

    fixed = {"method": method} | ({"steps": steps} if steps is not None else {})
    s = _make(FinetuneSettings, _overrides(FinetuneSettings, settings) | fixed, "--method/--steps/--set")
    folder = out if out is not None else Path("runs/finetune") / method
    _writable(folder, "--out", "run.json")
    bar, task = _bar(s.steps, f"fine-tuning ({s.method})")
    try:
        with bar:
            res = train_finetune(start, s, folder, progress=lambda n: bar.update(task, completed=n))
    except RunError as exc:
        _fail(str(exc), "--out")
    except (PolicyError, StartError) as exc:
        _fail(str(exc), "--start")
    record_run(folder, "train-finetune")
    best = res["best"]
    kept = "start kept" if res["start_kept"] else f"kept step {best['step']}"
    console.print(
        f"{kept}: "
        f"selection return {best['mean_return']:.4g}, force {best['force_err_mean_pct']:.4g} %, angle "
        f"{best['angle_err_pct']:.4g} %, |ΔV| {best['dv_mean_V']:.3g} V; {res['updates_per_s'] or 0:.0f} updates/s "
        f"(grasp export --run {folder} --out FOLDER)"
    )


@train_app.command("residual")
def train_residual_cmd(
    base: Annotated[str, typer.Option(help="Classical controller under the correction: lqr | pid.")] = "lqr",
    steps: Annotated[
        int | None,
        typer.Option(
            callback=at_most(MAX_UPDATES, "agent steps"), help="Agent steps of the run (default 10⁵; at most 10⁸)."
        ),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/residual/<base>).")] = None,
    estimator: Annotated[
        str,
        listing(
            typer.Option(),
            lambda: (
                f"What the base controller reads: {estimators().listing()}; with settings as NAME:key=value,… "
                "(the adaptive filter on the --set plant_preset structure)."
            ),
        ),
    ] = "ekf",
    settings: SetOpt = None,
) -> None:
    """Online TD3 (stable-baselines3) of a bounded residual on the LQR/PID running on the estimator, proximal
    sensors, randomised realistic plants; --set target=force corrects the base's force setpoint instead of its
    voltages; starts at the base controller exactly; rerun to resume (same settings).
    Writes RUN/best and RUN/last, run with --controller residual:RUN/best and the same --estimator."""
    from grasp_twin.learning.residual import BASES
    from grasp_twin.learning.residual_train import ResidualTrainSettings, train_residual
    from grasp_twin.learning.runs import RunError
    from grasp_twin.model.atomic import write_json_atomic
    from grasp_twin.model.estimation.estimator import EstimatorSpec

    from .common import estimator_option

    if base not in BASES:
        _fail(f"unknown base controller {base!r}; choose {' or '.join(BASES)}", "--base")
    pairs = _overrides(ResidualTrainSettings, settings)
    if "base" in pairs:
        _fail("give the base controller with --base", "--set base")
    if "estimator" in pairs:
        _fail("give the estimator with --estimator", "--set estimator")
    est_name, est_settings = estimator_option(estimator, pairs.get("plant_preset", "realistic"), allow_none=False)
    if est_name == "measured":
        _fail("the residual's sensors are proximal: the estimator must estimate (ekf or ekf-adaptive)", "--estimator")
    est = _make(EstimatorSpec, {"name": est_name} | est_settings, "--estimator")
    s = _make(
        ResidualTrainSettings,
        pairs | {"base": base, "estimator": est} | ({"steps": steps} if steps is not None else {}),
        "--steps/--set",
    )
    folder = out or Path("runs/residual") / base
    _writable(folder, "--out", "run.json")
    bar, task = _bar(s.steps, "residual TD3 agent steps")
    try:
        with bar:
            res = train_residual(s, folder, progress=lambda n: bar.update(task, completed=n))
    except RunError as exc:
        _fail(str(exc), "--out")
    write_json_atomic(folder / "result.json", res)
    record_run(folder, "train-residual")
    console.print(
        f"residual on {base} (sb3 TD3): {res['steps']} agent steps ({res['env_steps_per_s'] or 0:.0f}/s); "
        f"best {res['best']} → {folder / 'best'} (--controller residual:{folder / 'best'})"
    )
