"""The scaling study's table and figure, from its plain result (``scaling.json``'s content).

Each cell is a dict with ``episodes``, ``updates``, ``transitions``, ``return_mean``, the
errors ``angle_err_pct``, ``force_err_mean_pct``, ``force_err_max_N`` (each ``{"mean",
"worst"}`` over the held-out references) and ``survived`` (``{"count", "of"}``); ``train``
(or None) has the rate of the updates trained for it. Nothing here imports the learning code.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from grasp_twin.model.atomic import write_text_atomic

from .plots import _save, plt

COLUMNS = (
    ("episodes", "–"),
    ("transitions", "–"),
    ("updates", "–"),
    ("return", "–"),
    ("angle err mean", "% stroke"),
    ("angle err worst", "% stroke"),
    ("force err mean", "% F_ref"),
    ("force err max, worst", "N"),
    ("survived", "refs"),
    ("train rate", "updates/s"),
)


def _num(v: float | None, digits: int = 4) -> str:
    return "–" if v is None else f"{v:.{digits}g}"


def scaling_rows(cells: Sequence[dict[str, Any]]) -> list[list[str]]:
    """One row of strings per cell, in the order of :data:`COLUMNS`."""
    rows = []
    for c in cells:
        rate = (c.get("train") or {}).get("updates_per_s")
        rows.append(
            [
                str(c["episodes"]),
                str(c["transitions"]),
                str(c["updates"]),
                _num(c["return_mean"]),
                _num(c["angle_err_pct"]["mean"]),
                _num(c["angle_err_pct"]["worst"]),
                _num(c["force_err_mean_pct"]["mean"]),
                _num(c["force_err_max_N"]["worst"]),
                f"{c['survived']['count']}/{c['survived']['of']}",
                _num(rate, 3),
            ]
        )
    return rows


def scaling_markdown(result: dict[str, Any]) -> str:
    """A Markdown table of the cells, under a line naming the dataset and the references."""
    study = result["study"]
    seeds = study["eval_seeds"]
    head = (
        f"Scaling study on `{study['dataset']}`: IQL on the first N episodes (seed order), evaluated on "
        f"{len(seeds)} held-out references (seeds {seeds[0]}…{seeds[-1]}), {study['eval_steps']} steps each. "
        "Held-out figures are reported, never used to choose anything.\n\n"
    )
    lines = ["| " + " | ".join(f"{n} [{u}]" if u != "–" else n for n, u in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(r) + " |" for r in scaling_rows(result["cells"])]
    return head + "\n".join(lines) + "\n"


def plot_scaling(result: dict[str, Any], path: str | Path) -> Path:
    """Held-out angle error [% of stroke] and mean return (as −return on a log axis when every return is
    negative) against updates (log x), one line per episode count; a red cross marks a cell that
    lost the grasp on some reference."""
    cells = result["cells"]
    # every reward is negative: −return on a log axis shows held grasps (≈ 1) beside lost ones (the 10⁴ penalty)
    cost = all(c["return_mean"] < 0 for c in cells)
    fig, (ax_a, ax_r) = plt.subplots(1, 2, figsize=(11, 4.2))
    lost_any = False
    for n in dict.fromkeys(c["episodes"] for c in cells):
        rows = sorted((c for c in cells if c["episodes"] == n), key=lambda c: c["updates"])
        u = [c["updates"] for c in rows]
        angle = [float("nan") if c["angle_err_pct"]["mean"] is None else c["angle_err_pct"]["mean"] for c in rows]
        ret = [-c["return_mean"] if cost else c["return_mean"] for c in rows]
        label = f"N = {n} episodes ({rows[0]['transitions']} transitions)"
        ax_a.plot(u, angle, "o-", label=label)
        ax_r.plot(u, ret, "o-", label=label)
        lost = [i for i, c in enumerate(rows) if c["survived"]["count"] < c["survived"]["of"]]
        lost_any |= bool(lost)
        ax_a.plot([u[i] for i in lost], [angle[i] for i in lost], "rx", ms=10, mew=2)
        ax_r.plot([u[i] for i in lost], [ret[i] for i in lost], "rx", ms=10, mew=2)
    if lost_any:
        ax_a.plot([], [], "rx", ms=10, mew=2, label="grasp lost on a reference")
    grid = sorted({c["updates"] for c in cells})
    for ax, ylabel in (
        (ax_a, "angle error, mean [% of stroke]"),
        (ax_r, "−return, mean [–] (lower is better)" if cost else "return, mean [–]"),
    ):
        ax.set_xscale("log")
        ax.set_xticks(grid, [f"{g:g}" for g in grid])
        ax.minorticks_off()
        ax.set_xlabel("IQL updates [–]")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    ax_a.set_yscale("log")
    if cost:
        ax_r.set_yscale("log")
    ax_a.legend(fontsize=8)
    study = result["study"]
    fig.suptitle(
        f"{study['dataset']}: held-out references {study['eval_seeds'][0]}…{study['eval_seeds'][-1]}, "
        f"{study['eval_steps']} steps (reported, not used to choose)",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)


def write_scaling_report(result: dict[str, Any], out: str | Path) -> dict[str, Path]:
    """``scaling.md`` and ``scaling.png`` in ``out``."""
    out = Path(out)
    write_text_atomic(out / "scaling.md", scaling_markdown(result))
    return {"table": out / "scaling.md", "figure": plot_scaling(result, out / "scaling.png")}
