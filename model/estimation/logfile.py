"""Reading the logs the fits take (a trajectory, a bench log): CSV rows of numbers at the control instants."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..names import INPUT_NAMES
from ..symbolic.dynamics import T_CONTROL


def read_rows(path: Path, error: type[Exception], what: str, needs: str) -> tuple[list[str], list[list[str]]]:
    """The header (stripped) and the non-empty rows of a CSV file; ``error`` names the file where it cannot
    be read (``what``: the kind of log) or is empty (``needs``: what the file must hold)."""
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read the {what}: {getattr(exc, 'strerror', None) or exc}") from None
    if not rows:
        raise error(f"{path}: empty file; need {needs}")
    return [h.strip() for h in rows[0]], [r for r in rows[1:] if r]


def parse_columns(
    path: Path,
    header: list[str],
    body: list[list[str]],
    columns: Sequence[str],
    error: type[Exception],
    units: dict[str, str] | None = None,
) -> np.ndarray:
    """The ``columns`` of ``body`` as numbers, shape (rows, columns); every cell must be a finite number but
    the voltages of the last row (nothing follows it), left NaN where empty. ``error`` names the line, the
    column and, given ``units``, its unit. Refuses instants that do not step by T_c (column ``t``)."""
    col = {c: header.index(c) for c in columns}
    unit = (lambda n: f" [{units[n]}]") if units else (lambda n: "")
    data = np.full((len(body), len(columns)), np.nan)
    for i, row in enumerate(body):
        last = i == len(body) - 1
        for j, name in enumerate(columns):
            cell = row[col[name]].strip() if col[name] < len(row) else ""
            if last and name in INPUT_NAMES and cell == "":
                continue  # the last instant has no voltage after it
            try:
                value = float(cell)
            except ValueError:
                raise error(f"{path}, line {i + 2}: {name} = {cell!r} is not a number{unit(name)}") from None
            if not math.isfinite(value):
                raise error(f"{path}, line {i + 2}: {name} = {cell!r} is not finite{unit(name)}")
            data[i, j] = value
    if "t" in columns:
        dt = np.diff(data[:, list(columns).index("t")])
        bad = np.flatnonzero(np.abs(dt - T_CONTROL) > 1e-6 * T_CONTROL)
        if bad.size:
            k = int(bad[0])
            raise error(
                f"{path}, line {k + 3}: t steps by {dt[k]:.6g} s from the line before; the model's "
                f"control period is T_c = {T_CONTROL:g} s"
            )
    return data


__all__ = ["parse_columns", "read_rows"]
