"""Compute per control step of the controllers, as ratios to the CMA-ES oracle measured in the same run.

Here rather than in ``analysis`` (which reads files and draws figures and must not depend
on the controllers): it runs them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed

from .harness import run_closed_loop
from .lockstep import run_lockstep
from .registry import ControllerSpec, make_controller

BENCH_CONTROLLERS = ("cmaes", "cmaes-fast", "mpc", "mpc-qp", "lqr", "pid")
"""The controllers :func:`bench_controllers` times by default."""


def bench_rows(names: tuple[str, ...] = BENCH_CONTROLLERS, lockstep: int = 16) -> int:
    """How many rows (each a ``progress`` call) :func:`bench_controllers` makes: one per controller,
    and the lock-step ``cmaes-fast`` row where ``lockstep`` > 1 and it is among ``names``."""
    return len(names) + (lockstep > 1 and "cmaes-fast" in names)


def bench_controllers(
    steps: int = 200,
    seed: int = 1000,
    names: tuple[str, ...] = BENCH_CONTROLLERS,
    progress: Callable[[str], None] | None = None,
    lockstep: int = 16,
) -> dict:
    """Compute per control step of each controller on the same reference, in this one process.

    With ``cmaes-fast`` among ``names`` and ``lockstep`` > 1, a row for it run as collection
    runs it too: ``lockstep`` episodes in lock step, its batched search time per episode.
    Ratios are the CMA-ES oracle's median compute over each controller's (higher: cheaper).
    """
    p = GraspParams()
    ref = reference_from_seed(seed)
    rows = {}
    for name in names:
        if progress:
            progress(name)
        res = run_closed_loop(make_controller(ControllerSpec(name), p), ref, steps, p)
        rows[name] = res.compute_stats() | {
            "angle_err_pct": res.episode.metrics().angle_err_pct,
            "force_err_max_N": res.episode.metrics().force_err_max_N,
        }
    if lockstep > 1 and "cmaes-fast" in names:
        # the batched oracle as collection runs it: episodes seed … seed + E − 1 in lock step, its
        # compute per step per episode; the row's errors are episode 0's, on the same reference as above
        if progress:
            progress(f"cmaes-fast × {lockstep}")
        spec = ControllerSpec("cmaes-fast")
        oracle = make_controller(spec, p)
        timings: list[float] = []
        res = run_lockstep(
            oracle.settings, [reference_from_seed(seed + e) for e in range(lockstep)], steps, params=p, timings=timings
        )[0]
        per = np.asarray(timings) / lockstep
        m = res.episode.metrics()
        rows[f"cmaes-fast ×{lockstep} lock step"] = {
            "compute_median_s": float(np.median(per)),
            "compute_p99_s": float(np.percentile(per, 99)),
            "angle_err_pct": m.angle_err_pct,
            "force_err_max_N": m.force_err_max_N,
        }
    base = rows["cmaes"]["compute_median_s"] if "cmaes" in rows else None
    return {
        "steps": steps,
        "seed": seed,
        "controllers": rows,
        "cmaes_over": {n: base / r["compute_median_s"] for n, r in rows.items()} if base else {},
    }
