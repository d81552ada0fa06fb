"""The calibration bench log: what a fixture at the jaw and the instrument's own sensors record.

Before use, an instrument is mounted on a bench whose fixture measures the distal side (a jaw
encoder and a load cell at the tips) while a scripted routine opens, closes and squeezes. The
log holds one row per control instant t_k = k·T_c:

| column | unit | what |
|---|---|---|
| ``t`` | s | time of the row, stepping by T_c = 1 ms |
| ``segment`` | – | index of the routine's hold the row belongs to (0, 1, …), −1 while it moves |
| ``theta_m1``, ``theta_m2`` | rad | motor angles, as the instrument's encoders read them |
| ``omega_m1``, ``omega_m2`` | rad/s | motor velocities, as the drive reads them |
| ``I_1``, ``I_2`` | A | motor currents, as the drive reads them |
| ``V_1``, ``V_2`` | V | voltages applied from t_k to t_{k+1} (empty on the last row) |
| ``theta_g`` | rad | jaw angle, read by the fixture's encoder |
| ``F_g`` | N | grip force at the tips, read by the fixture's load cell |

A proximal-only log (no fixture) lacks the last two columns. A hold is a stretch the routine keeps
its targets still; the calibration (:mod:`.calibrate`) reads only the settled part of each hold, so
a log from another routine needs only to mark its holds.
:func:`read_bench_log` refuses a missing column, a cell that is not a finite number, instants that
do not step by T_c and a log with too few holds, naming the file, line and column.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import write_text_atomic
from ..names import INPUT_NAMES
from .logfile import parse_columns, read_rows

#: The log's columns in file order, with their units.
BENCH_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t", "s"),
    ("segment", "–"),
    ("theta_m1", "rad"),
    ("theta_m2", "rad"),
    ("omega_m1", "rad/s"),
    ("omega_m2", "rad/s"),
    ("I_1", "A"),
    ("I_2", "A"),
    ("V_1", "V"),
    ("V_2", "V"),
    ("theta_g", "rad"),
    ("F_g", "N"),
)
BENCH_NAMES: tuple[str, ...] = tuple(n for n, _ in BENCH_COLUMNS)
#: The channels the instrument itself measures (what a controller reads in use).
PROXIMAL: tuple[str, ...] = ("theta_m1", "theta_m2", "omega_m1", "omega_m2", "I_1", "I_2")
#: The channels only the fixture measures.
FIXTURE: tuple[str, ...] = ("theta_g", "F_g")
MIN_HOLDS = 4
"""Fewest holds a log needs [holds]: the fit has a few factors and each hold gives four equations."""


class BenchLogError(ValueError):
    """A bench log the calibration cannot use; the message names the file, line and column."""


@dataclass(frozen=True)
class BenchLog:
    """A bench log as arrays: N + 1 rows of every column (the voltages N rows: none follows the last)."""

    t: np.ndarray
    """Control instants, shape (N + 1,) [s]."""
    segment: np.ndarray
    """Hold index of each row, −1 while moving, shape (N + 1,) [–]."""
    channels: dict[str, np.ndarray]
    """The measured columns by name (:data:`PROXIMAL` and :data:`FIXTURE`), each shape (N + 1,) [units of
    :data:`BENCH_COLUMNS`]."""
    V: np.ndarray
    """Voltages applied from t_k to t_{k+1}, shape (N, 2) [V]."""
    source: str = ""
    """Where the log came from (a path, or the routine and plant that made it), for reports."""

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        bad = [k for k, v in self.channels.items() if v.shape != (n,)]
        if self.segment.shape != (n,) or bad or self.V.shape != (n - 1, 2):
            raise ValueError(f"bench log arrays disagree in length (rows {n}; check {', '.join(bad) or 'segment, V'})")
        missing = [c for c in PROXIMAL if c not in self.channels]
        if missing:
            raise ValueError(f"bench log lacks the channel(s) {', '.join(missing)}")

    @property
    def holds(self) -> int:
        """Number of holds the log marks [holds]."""
        seg = self.segment[self.segment >= 0]
        return int(np.unique(seg).size)

    @property
    def duration(self) -> float:
        """Length of the log [s]."""
        return float(self.t[-1] - self.t[0])

    def write_csv(self, path: str | Path) -> Path:
        """Write the log as CSV (header of :data:`BENCH_NAMES`), atomically."""
        lines = [",".join(n for n in BENCH_NAMES if n not in FIXTURE or n in self.channels)]
        for k in range(self.t.shape[0]):
            cells = [f"{self.t[k]:.6f}", str(int(self.segment[k]))]
            cells += [repr(float(self.channels[c][k])) for c in PROXIMAL]
            cells += [repr(float(v)) for v in self.V[k]] if k < self.V.shape[0] else ["", ""]
            cells += [repr(float(self.channels[c][k])) for c in FIXTURE if c in self.channels]
            lines.append(",".join(cells))
        path = Path(path)
        write_text_atomic(path, "\n".join(lines) + "\n")
        return path


def read_bench_log(path: str | Path) -> BenchLog:
    """The bench log of a CSV file with the :data:`BENCH_COLUMNS` header (other columns are ignored)."""
    path = Path(path)
    header, body = read_rows(path, BenchLogError, "bench log", f"a header of {', '.join(BENCH_NAMES)} and rows")
    # a fixture's log has both of its columns, a proximal-only log neither
    fixture = any(c in header for c in FIXTURE)
    present = [c for c in BENCH_NAMES if fixture or c not in FIXTURE]
    missing = [c for c in present if c not in header]
    if missing:
        raise BenchLogError(f"{path}: missing column(s) {', '.join(missing)}; a bench log has {', '.join(BENCH_NAMES)}")
    if len(body) < 2:
        raise BenchLogError(f"{path}: {len(body)} rows; a bench log needs at least 2 control instants")
    data = parse_columns(path, header, body, present, BenchLogError, dict(BENCH_COLUMNS))
    get = {n: data[:, j] for j, n in enumerate(present)}
    seg = get["segment"]
    if np.any(seg != np.round(seg)) or np.any(seg < -1):
        k = int(np.flatnonzero((seg != np.round(seg)) | (seg < -1))[0])
        raise BenchLogError(f"{path}, line {k + 2}: segment = {seg[k]!r}; a hold index ≥ 0, or −1 while moving")
    log = BenchLog(
        t=get["t"],
        segment=seg.astype(int),
        channels={c: get[c] for c in PROXIMAL + FIXTURE if c in get},
        V=np.column_stack([get[n] for n in INPUT_NAMES])[:-1],
        source=str(path),
    )
    if log.holds < MIN_HOLDS:
        raise BenchLogError(
            f"{path}: {log.holds} hold(s) marked in segment; the calibration needs at least {MIN_HOLDS}"
        )
    return log


__all__ = [
    "BENCH_COLUMNS",
    "BENCH_NAMES",
    "FIXTURE",
    "MIN_HOLDS",
    "PROXIMAL",
    "BenchLog",
    "BenchLogError",
    "read_bench_log",
]
