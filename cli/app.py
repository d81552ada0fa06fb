"""``grasp``: the command line, assembled from its command modules.

``main`` (the twin, oracles, baselines, studies, benchmarks), ``learn`` (datasets, training)
and ``policy`` (export, policy benchmarks) each register their commands on their own Typer and
import only :mod:`grasp_twin.cli.common` (the latter two also what they share,
:mod:`grasp_twin.cli.learnopts`); this module merges them, so none imports another. ``demo``
is the one composite: it runs ``main``'s commands, so it imports ``main`` (and nothing imports
it but this module).
"""

from __future__ import annotations

import typer

from . import analyze, calibrate, demo, identify, learn, main, policy, realism, report
from .common import bench_app

# Help as plain text: rich markup would read a unit written "[dB]" in a help text as a tag and drop it.
app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="Digital twin of a tendon-driven surgical grasper: simulate, linearise, generate code.",
)
app.add_typer(main.commands)
app.add_typer(demo.commands)
app.add_typer(learn.app)
app.add_typer(policy.commands)
app.add_typer(identify.app)
app.add_typer(calibrate.app)
app.add_typer(realism.commands)
app.add_typer(analyze.commands)
app.add_typer(report.commands)
app.add_typer(bench_app, name="bench")

if __name__ == "__main__":
    app()
