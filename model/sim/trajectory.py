"""An episode's ``trajectory.csv`` written as it runs, a chunk of control steps at a time.

The rows and their format are those of ``analysis.files.write_episode`` (one formatter,
:func:`format_rows`): row k holds t_k, the state at t_k, the voltages applied from t_k to
t_{k+1} (empty in the last row), F_g and θ_ref at t_k. :func:`stream_trajectory` writes
them to a temporary file beside the target, renamed onto it only when the episode has
ended, so an interrupted run never leaves a partial file under the final name.

What stays in memory, whatever the number of steps N:

* the rows of one chunk (:data:`CHUNK_STEPS`), handed over by the loop that runs the episode;
* the metrics' sums (:class:`model.task.metrics.MetricSums`) and the per-step values of at most
  two chunks not yet added to them;
* the controller's compute time of every step, 8 bytes a step (a median and a 99th
  percentile need them all: no reservoir or histogram, the figures are exact);
* a decimated trace for the plot (:class:`PlotTrace`): every row while there are at most
  :data:`PLOT_POINTS`, then every 2nd, 4th, … (the stride doubles each time the trace fills).
"""

from __future__ import annotations

import csv
from array import array
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO

import numpy as np

from ..atomic import atomic_path
from ..names import OPTION_STATES, STATES, trajectory_columns
from ..task.metrics import EpisodeMetrics, MetricSums

CHUNK_STEPS = 10_000
"""Control steps held in memory before they are written to the trajectory file [steps]: 10 s
of the episode, a few MB of rows."""

PLOT_POINTS = 50_000
"""Most rows of the plot's trace [rows]: 50 s of the episode drawn at every step (more than a
figure has pixels); a longer one is drawn every 2nd, 4th, … step."""


def trajectory_header(state_names: tuple[str, ...]) -> list[str]:
    """The header of ``trajectory.csv`` for a plant of these states."""
    known = {s.name: s for s in STATES + OPTION_STATES}
    return [name for name, _ in trajectory_columns(tuple(known[n] for n in state_names))]


def format_rows(
    t: np.ndarray, X: np.ndarray, U: np.ndarray | None, F_g: np.ndarray, theta_ref: np.ndarray
) -> list[list[str]]:
    """CSV rows of control instants: t [s], X (n, nx), U (n, 2) [V] (None: the last row, no
    voltages after it), F_g [N], θ_ref [rad]; every number as ``repr`` of its float (round-trips)."""
    t_, X_, F_, r_ = (
        np.asarray(t, float).tolist(),
        np.asarray(X, float).tolist(),
        np.asarray(F_g, float).tolist(),
        np.asarray(theta_ref, float).tolist(),
    )
    U_ = np.asarray(U, float).tolist() if U is not None else [None] * len(t_)
    return [
        [repr(tk), *map(repr, xk), *(map(repr, uk) if uk is not None else ("", "")), repr(fk), repr(rk)]
        for tk, xk, uk, fk, rk in zip(t_, X_, U_, F_, r_)
    ]


@dataclass(frozen=True)
class PlotTrace:
    """What the episode plot draws, every ``stride``-th control instant (the last one always)."""

    t: np.ndarray
    """Control instants [s]."""
    theta_g: np.ndarray
    """Jaw angle at t [rad]."""
    theta_ref: np.ndarray
    """Jaw reference at t [rad]."""
    F_g: np.ndarray
    """Grasp force at t [N]."""
    F_ref: float
    """Force to hold [N]."""
    stride: int
    """Control steps between the instants drawn [steps]; 1 is every step."""

    def state(self, name: str) -> np.ndarray:
        """A state's trace by name (the plot draws θ_g only)."""
        if name != "theta_g":
            raise KeyError(f"the plot's trace holds theta_g only, not {name!r}")
        return self.theta_g


class TrajectoryStream:
    """The receiving end of an episode run in chunks: writes the rows to ``fh`` as they come and
    keeps what the metrics, the compute statistics and the plot need (see the module's note).

    Call :meth:`rows` with the complete rows of each chunk in order (k = 0 first), then
    :meth:`last` with the final instant; ``F_ref`` [N] is the force to hold."""

    def __init__(
        self,
        fh: IO[str],
        state_names: tuple[str, ...],
        F_ref: float,
        plot_points: int = PLOT_POINTS,
        metric_block: int = CHUNK_STEPS,
    ) -> None:
        self._fh, self._names = fh, tuple(state_names)
        self._csv = csv.writer(fh, lineterminator="\n")
        self._csv.writerow(trajectory_header(self._names))
        self._theta = self._names.index("theta_g")
        self._sums = MetricSums(F_ref)
        # the metrics' per-step values wait until a block of them is there: an episode of at most
        # metric_block steps is one reduction, its metrics episode_metrics' to the bit
        self._block, self._waiting, self._n_waiting = max(1, int(metric_block)), [], 0
        self.compute_s = array("d")
        """Controller compute time of every step [s] (8 bytes a step)."""
        self.rows_written = 0
        """Rows of the file so far (the header apart) [rows]."""
        self.largest_chunk = 0
        """Most rows handed over at once [rows]: what the writer held at a time."""
        self._plot_points, self._stride = max(2, int(plot_points)), 1
        self._trace: list[array] = [array("d") for _ in range(4)]  # t, θ_g, θ_ref, F_g of rows k ≡ 0 mod stride
        self._end: tuple[int, list[float]] | None = None  # the last row, drawn whatever the stride
        self._closed = False

    def voltage_limit(self, V_max: float) -> None:
        """The plant's actuator limit [V], for the metrics' saturated share: the runner that knows the
        plant tells it before the first rows."""
        self._sums = replace(self._sums, V_max=V_max)

    def geometry(self, r_tip: float, r_p: float) -> None:
        """The plant's tip and pulley radii [m], for the metrics' grip torque and tendon tension: the
        runner that knows the plant tells them before the first rows."""
        self._sums = replace(self._sums, r_tip=r_tip, r_p=r_p)

    def rows(
        self,
        t: np.ndarray,
        X: np.ndarray,
        U: np.ndarray,
        F_g: np.ndarray,
        theta_ref: np.ndarray,
        compute_s: np.ndarray | None = None,
    ) -> None:
        """Complete rows k0 … k1 − 1 (each with the voltages applied after it) and, for a closed
        loop, the controller's compute time of each of their steps [s]."""
        if self._closed:
            raise RuntimeError("the trajectory has its last row")
        n = len(t)
        if not (len(X) == len(U) == len(F_g) == len(theta_ref) == n):
            raise ValueError(f"a chunk needs as many states, voltages, forces and references as instants ({n})")
        self._take(t, X, U, F_g, theta_ref)
        if compute_s is not None:
            self.compute_s.extend(np.asarray(compute_s, dtype=float).tolist())

    def last(self, t: float, x: np.ndarray, F_g: float, theta_ref: float) -> None:
        """The final instant t_N: its state, F_g and θ_ref, no voltages after it."""
        self._take(np.array([t]), np.atleast_2d(x), None, np.array([F_g]), np.array([theta_ref]))
        self._closed = True
        self._fh.flush()

    def _take(self, t, X, U, F_g, theta_ref) -> None:
        n = len(t)
        self._csv.writerows(format_rows(t, X, U, F_g, theta_ref))
        first = self.rows_written
        self.rows_written += n
        self.largest_chunk = max(self.largest_chunk, n)
        # metrics over k = 1 … N: every row but the first of the episode
        lo = 1 if first == 0 else 0
        X, F_g, theta_ref = np.asarray(X, float), np.asarray(F_g, float), np.asarray(theta_ref, float)
        self._waiting.append(
            (
                F_g[lo:],
                X[lo:, self._theta],
                theta_ref[lo:],
                np.zeros((0, 2)) if U is None else np.asarray(U, float).reshape(-1, 2),
            )
        )
        self._n_waiting += n - lo
        if self._n_waiting >= self._block:
            self._add_waiting()
        self._trace_add(first, np.asarray(t, float), X[:, self._theta], theta_ref, F_g, last=U is None)

    def _trace_add(self, first: int, t, theta_g, theta_ref, F_g, last: bool) -> None:
        if last:
            self._end = (first, [float(a[-1]) for a in (t, theta_g, theta_ref, F_g)])
        keep = np.flatnonzero((first + np.arange(len(t))) % self._stride == 0)
        for buf, a in zip(self._trace, (t, theta_g, theta_ref, F_g)):
            buf.extend(a[keep].tolist())
        while len(self._trace[0]) > self._plot_points:
            # the trace holds rows 0, s, 2s, …: every other one of them are those of stride 2s
            self._stride *= 2
            self._trace = [array("d", b[::2]) for b in self._trace]

    def _add_waiting(self) -> None:
        if self._waiting:
            F, th, ref, U = (np.concatenate(a) for a in zip(*self._waiting))
            self._sums = self._sums.add(F, th, ref, U)
        self._waiting, self._n_waiting = [], 0

    @property
    def sums(self) -> MetricSums:
        """The metrics' sums over the rows so far (k = 1 …)."""
        self._add_waiting()
        return self._sums

    def metrics(self, survived: bool) -> EpisodeMetrics:
        """The episode's metrics over k = 1 … N (:func:`model.task.metrics.episode_metrics`)."""
        return self.sums.metrics(survived)

    def compute_stats(self) -> dict[str, float]:
        """Median and 99th percentile of the controller's compute per step [s] (as
        ``ClosedLoopResult.compute_stats``: exact, from every step's time)."""
        c = np.frombuffer(self.compute_s, dtype=float)
        return {"compute_median_s": float(np.median(c)), "compute_p99_s": float(np.percentile(c, 99))}

    def trace(self) -> PlotTrace:
        cols = [np.array(b) for b in self._trace]
        if self._end is not None and self._end[0] % self._stride != 0:  # the plot ends where the episode does
            cols = [np.append(c, v) for c, v in zip(cols, self._end[1])]
        t, th, ref, F = cols
        return PlotTrace(t, th, ref, F, self._sums.F_ref, self._stride)


@contextmanager
def stream_trajectory(
    path: str | Path,
    state_names: tuple[str, ...],
    F_ref: float,
    plot_points: int = PLOT_POINTS,
    metric_block: int = CHUNK_STEPS,
) -> Iterator[TrajectoryStream]:
    """A :class:`TrajectoryStream` into a temporary file beside ``path``, renamed onto ``path``
    when the block ends having written the last row; removed if it raises or never did."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with tmp.open("w", newline="") as fh:
            stream = TrajectoryStream(fh, state_names, F_ref, plot_points, metric_block)
            yield stream
        if not stream._closed:
            raise RuntimeError(f"{path}: the episode ended without its last row")
