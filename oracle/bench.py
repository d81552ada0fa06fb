"""Compute per control step of the controllers, as ratios to the CMA-ES oracle measured in the same run;
the teacher's labelling rate for DAgger, as a ratio to one process measured in the same run.

Here rather than in ``analysis`` (which reads files and draws figures and must not depend
on the controllers): it runs them.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from grasp_twin.model.parallel import check_reachable, close_pools, default_workers
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed

from .harness import run_closed_loop
from .labels import LabelJob, label_trajectories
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


def label_bench_jobs(references: int = 4, steps: int = 500, seed: int = 1000) -> list[LabelJob]:
    """The trajectories :func:`bench_labels` labels: the LQR's closed loop (a cheap stand-in for a
    student) on references seed … seed + references − 1, ``steps`` visited states each."""
    p = GraspParams()
    lqr = make_controller(ControllerSpec("lqr"), p)
    return [
        LabelJob(s, 0, run_closed_loop(lqr, reference_from_seed(s), steps, p).episode.X[:steps])
        for s in range(seed, seed + references)
    ]


def bench_labels(
    references: int = 4,
    steps: int = 500,
    repeats: int = 3,
    chunk: int = 250,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Teacher labels per second [labels/s] of :func:`~grasp_twin.oracle.labels.label_trajectories`
    with ``workers`` processes (or Ray at ``ray_address``), and in this one process as the baseline,
    each the median over ``repeats`` calls on the same trajectories (:func:`label_bench_jobs`).

    Each is measured as a trainer that labels every iteration sees it: after a first, untimed call
    that builds the teacher (and starts the kept worker pool, or connects to Ray). That first
    call's time is reported apart [s]: it holds the workers' start, seconds, paid once per process.
    With Ray, this process connects once, before the first call, and the workers are Ray's.
    """
    p = GraspParams()
    jobs = label_bench_jobs(references, steps)
    n = sum(len(j.states) for j in jobs)

    def rate(w: int | None, ray: str | None, name: str) -> tuple[float, float, list[np.ndarray]]:
        times = []
        for r in range(repeats + 1):
            if progress:
                progress(f"{name}, " + ("first call" if r == 0 else f"run {r} of {repeats}"))
            t0 = time.perf_counter()
            labels = label_trajectories(p, jobs, chunk=chunk, workers=w, ray_address=ray)
            times.append(time.perf_counter() - t0)
        return n / float(np.median(times[1:])), times[0], labels

    serial, serial_first, base = rate(1, None, "1 process")
    w = None if ray_address is not None else (default_workers() if workers is None else workers)
    where = f"Ray at {ray_address}" if ray_address is not None else f"{w} processes"
    if ray_address is not None:  # connected once, as a trainer would: parallel_map then keeps the connection
        import ray  # noqa: PLC0415 (optional and heavy: only for a cluster)

        check_reachable(ray_address)
        ray.init(address=None if ray_address == "local" else ray_address, include_dashboard=False, log_to_driver=False)
    try:
        par, par_first, labels = rate(w, ray_address, where)
    finally:
        close_pools()  # the cores back to whoever runs next
        if ray_address is not None:
            ray.shutdown()
    return {
        "labels": n,
        "chunk": chunk,
        "repeats": repeats,
        "workers": w,
        "ray_address": ray_address,
        "labels_per_s": par,
        "serial_labels_per_s": serial,
        "speedup": par / serial,
        "first_call_s": par_first,
        "serial_first_call_s": serial_first,
        "identical": all(np.array_equal(a, b) for a, b in zip(base, labels, strict=True)),
        "statistic": "median",
    }
