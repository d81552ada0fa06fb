"""One map over independent jobs: serially, on a local process pool, or on a Ray cluster.

The results come back in the jobs' order whichever way they ran, so a computation whose
jobs depend only on their own inputs gives the same answer in all three. It lives in
``model`` (it knows nothing of the twin) so that the oracles and the learning pipeline
both use it without either importing the other.
"""

from __future__ import annotations

import atexit
import os
import socket
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Any, TypeVar

T = TypeVar("T")

CONNECT_TIMEOUT = 5.0
"""How long to wait for a Ray cluster's address to answer before refusing it [s] (ray.init itself
retries for minutes against an address where nothing listens)."""


class ClusterUnreachable(ConnectionError):
    """A Ray address where nothing answers."""


def check_reachable(ray_address: str, timeout: float = CONNECT_TIMEOUT) -> None:
    """Refuse a ``host:port`` (or ``ray://host:port``) Ray address that does not accept a TCP
    connection within ``timeout`` [s]; ``"local"`` and ``"auto"`` are Ray's to resolve."""
    if ray_address in ("local", "auto"):
        return
    hostport = ray_address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ClusterUnreachable(f"Ray address {ray_address!r} is not HOST:PORT (or 'local', 'auto')")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ClusterUnreachable(
            f"nothing answers at {ray_address} within {timeout:g} s "
            f"({exc.strerror or type(exc).__name__}): is the Ray head running there?"
        ) from None


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


_KEPT: dict[int, ProcessPoolExecutor] = {}
"""Local pools kept between calls (``parallel_map(..., keep=True)``), by their number of processes."""


def close_pools() -> None:
    """Shut down the local pools that ``keep=True`` left running (also done at exit)."""
    while _KEPT:
        _KEPT.popitem()[1].shutdown(cancel_futures=True)


atexit.register(close_pools)


def _kept_pool(workers: int) -> ProcessPoolExecutor:
    if workers not in _KEPT:
        _KEPT[workers] = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    return _KEPT[workers]


def parallel_map(
    fn: Callable[[T], Any],
    jobs: Sequence[T],
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
    keep: bool = False,
) -> list[Any]:
    """``[fn(j) for j in jobs]``; ``workers`` local processes (default: all cores), or Ray when
    ``ray_address`` is given (``"local"`` starts a local instance, else ``ray.init(address)``).

    ``keep``: the local pool outlives the call and serves the next ``keep`` call with as many
    workers (a spawned process imports the package, seconds, which a caller that maps often
    pays once; what its processes cached stays with them); :func:`close_pools` ends it."""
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
        import ray  # noqa: PLC0415 (optional and heavy: only for a cluster)

        started = not ray.is_initialized()
        if started:
            check_reachable(ray_address)
            ray.init(
                address=None if ray_address == "local" else ray_address, include_dashboard=False, log_to_driver=False
            )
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
    if keep:
        pool = _kept_pool(workers)
        try:
            return list(tick(pool.map(fn, jobs)))
        except BrokenProcessPool:  # a worker died: the next call starts a fresh pool
            _KEPT.pop(workers, None)
            raise
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
        return list(tick(pool.map(fn, jobs)))
