"""``grasp report``: one self-contained HTML page (and its Markdown twin) from the run folders."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import check_out_dir, console, fail
from .provenance import record_run

commands = typer.Typer()


@commands.command()
def report(
    runs: Annotated[Path, typer.Option(help="Folder searched (recursively) for the runs of grasp commands.")] = Path(
        "runs"
    ),
    out: Annotated[
        Path | None, typer.Option(help="Output folder of index.html, index.md and figures/ (default RUNS/report).")
    ] = None,
    policies: Annotated[
        Path | None,
        typer.Option(help="Folder of exported policies (their card.json; default: the checkout's policies/)."),
    ] = None,
) -> None:
    """The report: the paper's figures, the comparison tables, the estimator's errors, the modes,
    the closed-loop analysis, hysteresis, friction sweep, scaling study and the policies, each with
    the command and commit that made it; sections with no run are listed as "not run yet"."""
    from grasp_twin.analysis.report import ReportError, build_report

    if not runs.is_dir():
        fail(f"{runs} is not a folder (give the folder holding the run folders, e.g. runs)", "--runs")
    if policies is not None and not policies.is_dir():
        fail(f"{policies} is not a folder", "--policies")
    folder = check_out_dir(out if out is not None else runs / "report")
    try:
        res = build_report(runs, folder, policies)
    except ReportError as exc:
        fail(str(exc), "--runs")
    record_run(folder, "report", [res["html"], res["markdown"], *sorted((folder / "figures").glob("*.png"))])
    missing = [(s["title"], m) for s in res["sections"].values() for m in s["missing"]]
    for title, cmd in missing:
        console.print(f"not run yet: {title}: {cmd}", highlight=False, markup=False)
    console.print(
        f"wrote {res['html']} ({res['figures']} figures) and {res['markdown']}; open it with: "
        f"xdg-open {res['html']}  (or file://{Path(res['html']).resolve()})",
        highlight=False,
        markup=False,
    )
