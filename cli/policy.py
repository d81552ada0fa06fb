"""``grasp export``, ``grasp export-c``, ``grasp bench policy`` and ``grasp bench online``: a trained
run made a policy folder, and the policy's and the online stage's speed."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from .common import MAX_STEPS, MAX_STEPS_WHY, SetOpt, at_least, bench_app, console, parse_int_list
from .common import emit_json as _emit_json
from .learnopts import iql_start as _iql_start
from .learnopts import make as _make
from .learnopts import overrides as _overrides
from .learnopts import refuse as _fail
from .learnopts import writable as _writable
from .provenance import record_run

commands = typer.Typer()
"""This module's commands (merged into ``grasp`` by :mod:`grasp_twin.cli.app`)."""


@commands.command("export")
def export_cmd(
    run: Annotated[
        Path,
        typer.Option(
            help="TD3 run folder (best.pt), IQL run folder (checkpoint.pt), distillation, student or fine-tuning run."
        ),
    ],
    out: Annotated[Path, typer.Option(help="Policy folder.")] = Path("policies/grasp-td3"),
    eval_seeds: Annotated[str, typer.Option(help="Held-out references for the card's metrics.")] = "1000:1020",
    eval_steps: Annotated[
        int, typer.Option(callback=at_least(1, "control steps", maximum=MAX_STEPS, max_why=MAX_STEPS_WHY))
    ] = 3000,
    allow_partial: Annotated[
        bool,
        typer.Option(
            "--allow-partial",
            help="Export a run that stopped before its planned updates or steps (the card records how far it got).",
        ),
    ] = False,
) -> None:
    """The actor's weights (safetensors, what the toolkit loads) and its TorchScript, ONNX and C exports, each
    checked equal to the model, and a card with the architecture, every file's digest and a held-out evaluation."""
    from grasp_twin.learning.datasets import DatasetError
    from grasp_twin.learning.export import export_with_card
    from grasp_twin.learning.runs import RunError, read_record, unfinished

    parse_int_list(eval_seeds, "--eval-seeds")
    try:
        read_record(run)
        partial = unfinished(run)
    except RunError as exc:
        _fail(str(exc), "--run")
    if partial is not None and not allow_partial:
        _fail(
            f"the run stopped at {partial['done']} of its {partial['planned']} {partial['unit']}: rerun its "
            f"command to finish it, or export it as it is with --allow-partial (the card then says so)",
            "--run",
        )
    _writable(out, "--out", "card.json")
    try:
        kind = read_record(run)["kind"]
        if kind == "distil":
            from grasp_twin.learning.distil_export import export_distilled

            card = export_distilled(run, out, eval_seeds, eval_steps)
        elif kind == "student":
            from grasp_twin.learning.student_export import export_student

            card = export_student(run, out, eval_seeds, eval_steps)
        elif kind == "distil-finetune":
            from grasp_twin.learning.distil_export import export_finetuned

            card = export_finetuned(run, out, eval_seeds, eval_steps)
        else:
            card = export_with_card(run, out, eval_seeds, eval_steps, partial=partial)
    except (RunError, DatasetError) as exc:
        _fail(str(exc), "--run")
    record_run(out, "policy")
    console.print(
        f"exported {card['parameters']} parameters ({card['fp32_bytes'] / 1024:.0f} KiB FP32) to {out}; "
        f"export check {card['export_check']}"
    )


@commands.command("export-c")
def export_c_cmd(
    policy: Annotated[Path | None, typer.Option("--policy", help="Policy folder (default: the shipped one).")] = None,
    for_commit: Annotated[
        bool,
        typer.Option(
            "--for-commit", help="Check the C, keep its figures in the card, remove the generated files (to commit)."
        ),
    ] = False,
) -> None:
    """(Re)write a policy folder's C export (policy.c, policy.h) from its weights, checked
    equal to it within float32 rounding, and record it in the card (files, export_check)."""
    from grasp_twin.learning.cexport import export_c
    from grasp_twin.learning.policy import SHIPPED, PolicyError

    folder = policy or SHIPPED
    try:
        card = export_c(folder, for_commit=for_commit)
    except PolicyError as exc:
        _fail(str(exc), "--policy")
    record_run(folder, "policy")  # the folder's files changed: its manifest names them as they are now
    check = card["export_check"]
    done = "checked (files removed: --for-commit)" if for_commit else "wrote"
    console.print(
        f"{done} {folder / 'policy.c'} and policy.h; C against the weights: max difference "
        f"{check['c_max_diff_V']:.2g} V over {check['c_checked_observations']} observations"
    )


@bench_app.command("policy")
def bench_policy_cmd(
    path: Annotated[
        Path | None, typer.Option("--policy", "--path", help="Policy folder (default: the shipped one).")
    ] = None,
    calls: Annotated[int, typer.Option(callback=at_least(100, "calls", maximum=10_000_000))] = 5000,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Inference latency per call (p50, p99), batch 1, one thread: TorchScript, ONNX Runtime (both made in memory
    from the folder's verified weights), C."""
    from grasp_twin.analysis.tables import BENCH_POLICY_COLUMNS, bench_policy_rows
    from grasp_twin.learning.bench import bench_policy
    from grasp_twin.learning.policy import SHIPPED, PolicyError

    try:
        res = bench_policy(path or SHIPPED, calls)
    except PolicyError as exc:
        _fail(str(exc), "--policy")
    if as_json:
        _emit_json(res)
        return
    # escaped: rich reads "[µs]" as a style tag and drops it, which hid the units before
    table = Table(
        title=escape(
            f"policy inference latency per call [µs], batch 1, one thread, {calls} calls; "
            f"{res['parameters']} parameters ({res['fp32_bytes'] / 1024:.0f} KiB in FP32), "
            f"{res['flops']['total'] / 1e3:.1f} kFLOP"
        )
    )
    for col in BENCH_POLICY_COLUMNS:
        table.add_column(escape(col), justify="right")
    for row in bench_policy_rows(res):
        table.add_row(*row)
    console.print(table)
    console.print(
        f"C source: {res['c_check']['source']}; equal to the weights within "
        f"{res['c_check']['max_diff_V']:.2g} V on {res['c_check']['checked_observations']} observations"
    )
    console.print(f"C {res['c_build']}", highlight=False, markup=False)


@bench_app.command("online")
def bench_online_cmd(
    init: Annotated[Path, typer.Option(help="IQL run folder (its checkpoint.pt).")],
    steps: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "env steps", maximum=1_000_000), help="Environment steps of each library's run."
        ),
    ] = 2000,
    out: Annotated[Path, typer.Option(help="Folder of the two runs (d3rlpy/, sb3/); rerun to resume.")] = Path(
        "runs/bench-online"
    ),
    updates: Annotated[
        int, typer.Option(callback=at_least(1, "updates", maximum=1_000_000), help="Updates timed per library.")
    ] = 200,
    settings: SetOpt = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """TD3 on d3rlpy against TD3 on stable-baselines3 from the same IQL start and budget:
    updates/s, env steps/s, and the best model on the selection references."""
    from grasp_twin.analysis.tables import BENCH_ONLINE_COLUMNS, bench_online_rows
    from grasp_twin.learning.bench import bench_online
    from grasp_twin.learning.online import TD3Settings
    from grasp_twin.learning.runs import RunError
    from grasp_twin.model.atomic import write_json_atomic

    s = _make(TD3Settings, _overrides(TD3Settings, settings) | {"steps": steps}, "--steps/--set")
    from grasp_twin.learning.sb3 import check_implemented

    try:
        check_implemented(s)
    except ValueError as exc:
        _fail(str(exc), "--set")
    iql, eps, ident = _iql_start(init, out, marker=None)  # a benchmark folder holds a run per library
    try:
        res = bench_online(
            iql.algo,
            eps,
            s,
            out,
            updates,
            dataset_id=ident["id"],
            init={"iql_run": str(init.resolve()), "iql_record": iql.record},
        )
    except RunError as exc:
        _fail(str(exc), "--out")
    write_json_atomic(out / "bench.json", res)
    record_run(out, "bench-online", [out / "bench.json"])
    if as_json:
        _emit_json(res)
        return
    table = Table(
        title=escape(
            f"TD3 online, {s.steps} env steps, batch {s.batch_size}, one thread; best model on "
            f"the selection references {res['selection_seeds']}, {s.eval_steps} steps"
        )
    )
    for col in BENCH_ONLINE_COLUMNS:
        table.add_column(escape(col), justify="right")
    for row in bench_online_rows(res):
        table.add_row(*row)
    console.print(table)


@bench_app.command("updates")
def bench_updates_cmd(
    learners: Annotated[
        str, typer.Option(help="Comma-separated learners: bc, distil, iql, td3.")
    ] = "bc,distil,iql,td3",
    updates: Annotated[
        int, typer.Option(callback=at_least(1, "updates", maximum=1_000_000), help="Updates per timed run.")
    ] = 200,
    repeats: Annotated[
        int, typer.Option(callback=at_least(1, "runs", maximum=100), help="Timed runs of each; medians are reported.")
    ] = 3,
    batch: Annotated[int, typer.Option(callback=at_least(1, "samples", maximum=65_536), help="Minibatch size.")] = 256,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Gradient updates per second of each learner at --batch on one thread, in one process: behaviour
    cloning and the distillation's loss on the distilled network, offline IQL (d3rlpy, the paper's 2×256),
    and the fine-tuning TD3 step; medians of --repeats runs, ratios against bc. For bc and iql, the bound
    their matrix products set at this machine's single-thread rate of the networks' largest product."""
    from grasp_twin.learning.bench import UPDATE_LEARNERS, bench_updates

    names = tuple(n.strip() for n in learners.split(",") if n.strip())
    bad = [n for n in names if n not in UPDATE_LEARNERS]
    if bad or not names:
        _fail(f"unknown learner(s) {bad or learners!r}; choose from {', '.join(UPDATE_LEARNERS)}", "--learners")
    res = bench_updates(names, updates, repeats, batch)
    if as_json:
        _emit_json(res)
        return
    for name, rate in res["updates_per_s"].items():
        ratio = res["ratio_to_bc"][name] if res["ratio_to_bc"] else float("nan")
        bound = res["bound_updates_per_s"].get(name)
        at_most = f"; its matrix products alone allow ≤ {bound:.0f}/s here" if bound is not None else ""
        console.print(f"{name}: {rate:.0f} updates/s (×{ratio:.2f} of bc), batch {batch}, one thread{at_most}")
    gflops = res["matmul_flop_per_s"] / 1e9
    console.print(f"this machine's float32 product ({batch}×256)·(256×256), one thread: {gflops:.1f} GFLOP/s")
