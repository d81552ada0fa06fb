"""One map over independent jobs: serially, on a local process pool, or on a Ray cluster.

The results come back in the jobs' order whichever way they ran, so a computation whose
jobs depend only on their own inputs gives the same answer in all three. It lives in
``model`` (it knows nothing of the twin) so that the oracles and the learning pipeline
both use it without either importing the other.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any, TypeVar

T = TypeVar("T")


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def parallel_map(fn: Callable[[T], Any], jobs: Sequence[T], workers: int | None = None,
                 ray_address: str | None = None, progress: Callable[[], None] | None = None) -> list[Any]:
    """``[fn(j) for j in jobs]``; ``workers`` local processes (default: all cores), or Ray when
    ``ray_address`` is given (``"local"`` starts a local instance, else ``ray.init(address)``)."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be an integer ≥ 1 [processes], got {workers!r}")
    if ray_address is not None and not ray_address.strip():
        raise ValueError("ray_address must be 'local' or a cluster address, got an empty string")

    def tick(results):
        for r in results:
            if progress:
                progress()
            yield r

    if ray_address is not None:
        import ray

        started = not ray.is_initialized()
        if started:
            ray.init(address=None if ray_address == "local" else ray_address, include_dashboard=False,
                     log_to_driver=False)
        try:
            remote = ray.remote(fn)
            refs = [remote.remote(j) for j in jobs]
            return list(tick(ray.get(r) for r in refs))
        finally:
            if started:
                ray.shutdown()
    workers = default_workers() if workers is None else workers
    if workers <= 1 or len(jobs) <= 1:
        return list(tick(fn(j) for j in jobs))
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
        return list(tick(pool.map(fn, jobs)))
