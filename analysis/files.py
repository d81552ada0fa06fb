"""Files of an episode: ``trajectory.csv``, ``metrics.json``, and voltage CSVs to replay.

``trajectory.csv`` has the header of ``model.names.trajectory_columns`` for the episode's
plant states (``TRAJECTORY_COLUMNS`` for the paper's eight) and one row per control
instant t_k, k = 0 … N: the state, F_g and θ_ref at t_k and the voltages applied from t_k
to t_k + 1 ms. The last row (k = N) has no voltages after it: its V_1 and V_2
cells are empty. ``grasp simulate`` writes the same rows as the episode runs
(:mod:`model.sim.trajectory`, one formatter for both).
"""

from __future__ import annotations

import csv
import io
import json
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import write_text_atomic
from grasp_twin.model.names import INPUT_NAMES
from grasp_twin.model.sim.episode import Episode
from grasp_twin.model.sim.trajectory import format_rows, trajectory_header
from grasp_twin.model.task.metrics import EpisodeMetrics


def trajectory_rows(ep: Episode) -> list[list[str]]:
    n = ep.steps
    return format_rows(ep.t[:n], ep.X[:n], ep.U, ep.F_g[:n], ep.theta_ref[:n]) + format_rows(
        ep.t[n : n + 1], ep.X[n : n + 1], None, ep.F_g[n : n + 1], ep.theta_ref[n : n + 1]
    )


def write_episode(ep: Episode, out: str | Path, extra: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write ``trajectory.csv`` and ``metrics.json`` (metrics plus ``extra``) into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(trajectory_header(ep.state_names))
    w.writerows(trajectory_rows(ep))
    write_text_atomic(out / "trajectory.csv", buf.getvalue())
    return {"trajectory": out / "trajectory.csv", "metrics": write_metrics(out, ep.metrics(), extra, ep.setup)}


def write_metrics(
    out: str | Path, metrics: EpisodeMetrics, extra: dict[str, Any] | None = None, setup: dict | None = None
) -> Path:
    """Write ``metrics.json`` into ``out``: the episode's metrics, then ``extra``, then ``setup``."""
    path = Path(out) / "metrics.json"
    record = metrics.to_dict() | (extra or {}) | ({"setup": setup} if setup else {})
    write_text_atomic(path, json.dumps(record, indent=2) + "\n")
    return path


def read_voltages_csv(path: str | Path) -> np.ndarray:
    """Voltages (N, 2) [V] from a CSV with header ``V_1,V_2`` and one row per control step.

    Refuses a missing header, a non-numeric or non-finite cell (naming row and column);
    values beyond ±v_max are legal and saturate in the actuator model.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:  # a ValueError, but one that did not name the file
        raise ValueError(f"{path}: not a UTF-8 text file (byte {exc.start}), so not a CSV of voltages") from None
    with io.StringIO(text, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != list(INPUT_NAMES):
            raise ValueError(f"{path}: header must be {','.join(INPUT_NAMES)}, got {header!r}")
        rows = array("d")  # 16 bytes a row, not a list of lists: a long replay's file is read whole
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != 2:
                raise ValueError(f"{path}, line {lineno}: need 2 voltages [V], got {len(row)} cells")
            vals = []
            for name, cell in zip(INPUT_NAMES, row):
                try:
                    v = float(cell)
                except ValueError:
                    raise ValueError(f"{path}, line {lineno}: {name} = {cell!r} is not a number [V]") from None
                if not np.isfinite(v):
                    raise ValueError(f"{path}, line {lineno}: {name} = {cell!r} is not finite [V]")
                vals.append(v)
            rows.extend(vals)
    if not rows:
        raise ValueError(f"{path}: no voltage rows after the header")
    return np.frombuffer(rows, dtype=float).reshape(-1, 2).copy()
