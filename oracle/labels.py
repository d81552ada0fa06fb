"""Teacher labels for distillation (DAgger): the QP-MPC oracle's voltages at visited plant states.

A DAgger trainer rolls out a student policy, records the plant states it visits, and asks the
teacher, :class:`~grasp_twin.oracle.qp_mpc.QPMPC`, what it would apply there. A *label* is the
voltage pair [V] that :meth:`QPMPC.label` returns at one state x and control step k of the
episode's reference, from a warm start.

The warm start is the teacher's memory (its plan, last voltage and QP multipliers), and the
label depends on it. Here it is chained along the visited trajectory, as the MPC would carry it
if it ran along those states: each state's label starts from the warm start the previous
state's label returned. A chain has to start somewhere, and one chain per trajectory would
be serial. So each job's states are cut into consecutive chunks of ``chunk`` states. A chunk's
first state starts cold (:meth:`QPMPC.cold_start`, ``warm=None``), and the chain runs within
the chunk. The chunks are the parallel tasks. Their size is an argument fixed by the caller,
never derived from the number of workers, so the labels depend only on (params, settings,
jobs, chunk). Serial, a local process pool and Ray give the same arrays bit for bit (on one
machine, or on Ray nodes with the same C kernel build: the native build is keyed by the CPU's
features, and ``GRASP_PORTABLE=1`` selects one build for all). A chunk's first label is the one
the MPC would apply had its episode started at that state, not what it would apply having run
along the job's earlier states: the price of the parallelism, paid once every ``chunk`` states.

The teacher is built once per worker process, not once per chunk: a module-level cache keyed
by the (hashable, frozen) parameters and settings. The local pool is kept between calls
(``parallel_map(..., keep=True)``), teachers and all, since a spawned worker imports the
package (seconds) and a trainer labels every iteration. Rates: ``grasp bench labels``, and the
speed results in the docs.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.parallel import parallel_map
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference, reference_from_seed

from .qp_mpc import QPMPC, QPMPCSettings

NX = len(STATE_NAMES)
"""Plant states per row of a job's ``states`` [–]."""


def _is_int(v: object) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


@dataclass(frozen=True, eq=False)  # eq=False: compared by identity (an array's == is not a bool)
class LabelJob:
    """One visited trajectory to label: the states of one episode at consecutive control steps."""

    reference_seed: int
    """Seed of the episode's reference, :func:`~grasp_twin.model.reference.reference_from_seed` [–] (≥ 0)."""
    k0: int
    """Control step of ``states[0]`` [control steps] (≥ 0); row i is at step k0 + i."""
    states: np.ndarray
    """Plant states visited at control steps k0 … k0 + n − 1, shape (n, nx), float64, in
    ``STATE_NAMES`` order (SI units). Stored as a float64 copy."""

    def __post_init__(self) -> None:
        if not _is_int(self.reference_seed) or self.reference_seed < 0:
            raise ValueError(f"LabelJob.reference_seed must be an integer ≥ 0 [–], got {self.reference_seed!r}")
        if not _is_int(self.k0) or self.k0 < 0:
            raise ValueError(f"LabelJob.k0 must be an integer ≥ 0 [control steps], got {self.k0!r}")
        try:
            x = np.array(self.states, dtype=np.float64)  # a copy: the caller's buffer may be reused
        except (TypeError, ValueError):
            raise ValueError(
                f"LabelJob.states must be a float array of shape (n, {NX}) [SI units], got {type(self.states).__name__}"
            ) from None
        if x.ndim != 2 or x.shape[1] != NX:
            raise ValueError(
                f"LabelJob.states must have shape (n, {NX}) ({', '.join(STATE_NAMES)}; SI units), got shape {x.shape}"
            )
        bad = ~np.isfinite(x)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise ValueError(f"LabelJob.states must be finite [SI units]: row {i}, {STATE_NAMES[j]} = {x[i, j]}")
        x.setflags(write=False)
        object.__setattr__(self, "states", x)


@dataclass(frozen=True, eq=False)
class _Chunk:
    """One parallel task: consecutive states of one job, labelled from a cold start."""

    params: GraspParams
    settings: QPMPCSettings
    reference_seed: int
    k0: int
    """Control step of ``states[0]`` [control steps]."""
    states: np.ndarray
    """Shape (m, nx) [SI units]."""
    job: int
    """Index of the job in the caller's list (for error messages) [–]."""
    row: int
    """Row of ``states[0]`` in the job's states (for error messages) [–]."""


_TEACHERS: dict[tuple[GraspParams, QPMPCSettings], QPMPC] = {}
"""This process's teachers: one per (params, settings), built by the first chunk that needs it."""


def worker_teacher(params: GraspParams, settings: QPMPCSettings) -> QPMPC:
    """This process's teacher for (params, settings), built once (its QP too): for a worker that labels
    chunk after chunk, or episode after episode (``learning.distil``)."""
    key = (params, settings)
    if key not in _TEACHERS:
        _TEACHERS[key] = QPMPC(params, settings)
    return _TEACHERS[key]


@lru_cache(maxsize=64)
def _reference(seed: int) -> Reference:
    return reference_from_seed(seed)  # a chunk of a job shares it with the job's other chunks


def _label_chunk(task: _Chunk) -> np.ndarray:
    """Labels of one chunk, shape (m, 2) [V]: cold at its first state, then the chained warm start."""
    teacher = worker_teacher(task.params, task.settings)
    ref = _reference(task.reference_seed)
    out = np.empty((len(task.states), teacher.nu))
    warm = None
    i = 0
    try:
        for i, x in enumerate(task.states):
            out[i], warm = teacher.label(x, task.k0 + i, ref, warm)
    except Exception as exc:
        exc.add_note(f"labelling job {task.job}, state row {task.row + i} (control step {task.k0 + i})")
        raise
    return out


def label_trajectories(
    params: GraspParams,
    jobs: Sequence[LabelJob],
    settings: QPMPCSettings | None = None,
    chunk: int = 250,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[np.ndarray]:
    """The QP-MPC teacher's voltages at every state of every job, one (n, 2) float64 array [V] per
    job, in the jobs' order.

    Each job's states are cut into chunks of ``chunk`` consecutive states [states], each chunk
    labelled from a cold start with the warm start chained within it (module docstring). The
    chunks run through :func:`~grasp_twin.model.parallel.parallel_map`: ``workers`` local
    processes (default: all cores; 1: in this process), or Ray at ``ray_address``. The result
    is the same whichever way they run. The local pool stays up for the next call
    (:func:`~grasp_twin.model.parallel.close_pools` ends it). ``progress(m)``, where given, is called as each chunk
    is done, with the m labels it added (an increment, not a running total).
    """
    if not isinstance(params, GraspParams):
        raise TypeError(f"params must be GraspParams, got {type(params).__name__}")
    settings = QPMPCSettings() if settings is None else settings
    if not isinstance(settings, QPMPCSettings):
        raise TypeError(f"settings must be QPMPCSettings or None, got {type(settings).__name__}")
    if not _is_int(chunk) or chunk < 1:
        raise ValueError(f"chunk must be an integer ≥ 1 [states], got {chunk!r}")
    jobs = list(jobs)
    for j, job in enumerate(jobs):
        if not isinstance(job, LabelJob):
            raise TypeError(f"jobs[{j}] must be a LabelJob, got {type(job).__name__}")
    chunk = int(chunk)
    tasks = [
        _Chunk(params, settings, int(job.reference_seed), int(job.k0) + s, job.states[s : s + chunk], j, s)
        for j, job in enumerate(jobs)
        for s in range(0, len(job.states), chunk)
    ]
    done = iter([len(t.states) for t in tasks])  # parallel_map ticks once per task, in the tasks' order
    tick = (lambda: progress(next(done))) if progress is not None else None
    # keep: a trainer labels every iteration, and a fresh pool would import the package (seconds) each time
    parts = parallel_map(_label_chunk, tasks, workers=workers, ray_address=ray_address, progress=tick, keep=True)
    out: list[list[np.ndarray]] = [[] for _ in jobs]
    for task, labels in zip(tasks, parts, strict=True):
        out[task.job].append(labels)
    return [np.concatenate(p) if p else np.empty((0, 2)) for p in out]
