"""Compute per control step of the controllers, as ratios to the CMA-ES oracle measured in the same run.

Here rather than in ``analysis`` (which reads files and draws figures and must not depend
on the controllers): it runs them.
"""

from __future__ import annotations

from collections.abc import Callable

from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed

from .harness import run_closed_loop
from .registry import ControllerSpec, make_controller


def bench_controllers(steps: int = 200, seed: int = 1000,
                      names: tuple[str, ...] = ("cmaes", "cmaes-fast", "mpc", "mpc-qp", "lqr", "pid"),
                      progress: Callable[[str], None] | None = None) -> dict:
    """Compute per control step of each controller on the same reference, in this one process.

    Ratios are the CMA-ES oracle's median compute over each controller's (higher: cheaper).
    """
    p = GraspParams()
    ref = reference_from_seed(seed)
    rows = {}
    for name in names:
        if progress:
            progress(name)
        res = run_closed_loop(make_controller(ControllerSpec(name), p), ref, steps, p)
        rows[name] = res.compute_stats() | {"angle_err_pct": res.episode.metrics().angle_err_pct,
                                            "force_err_max_N": res.episode.metrics().force_err_max_N}
    base = rows["cmaes"]["compute_median_s"] if "cmaes" in rows else None
    return {"steps": steps, "seed": seed, "controllers": rows,
            "cmaes_over": {n: base / r["compute_median_s"] for n, r in rows.items()} if base else {}}
