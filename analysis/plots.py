"""Plots of episodes: jaw angle against its reference, grasp force against F_ref."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers or in CI
import matplotlib.pyplot as plt

from grasp_twin.model.atomic import atomic_path
from grasp_twin.model.sim.episode import Episode
from grasp_twin.model.sim.trajectory import PlotTrace


def plot_episode(
    episodes: Episode | PlotTrace | Mapping[str, Episode | PlotTrace], path: str | Path, title: str = ""
) -> Path:
    """Two panels, θ_g vs θ_ref [rad] and F_g vs F_ref [N], for one or several labelled episodes
    (or their :class:`model.sim.trajectory.PlotTrace`: a streamed episode's, every stride-th step)."""
    eps = {"": episodes} if isinstance(episodes, (Episode, PlotTrace)) else dict(episodes)
    fig, (ax_a, ax_f) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    first = next(iter(eps.values()))
    ax_a.plot(first.t, first.theta_ref, "k--", lw=1.2, label="θ_ref")
    ax_f.axhline(first.F_ref, color="k", ls="--", lw=1.2, label="F_ref")
    for label, ep in eps.items():
        ax_a.plot(ep.t, ep.state("theta_g"), lw=1.0, label=f"θ_g {label}".strip())
        ax_f.plot(ep.t, ep.F_g, lw=1.0, label=f"F_g {label}".strip())
    ax_a.set_ylabel("jaw angle [rad]")
    ax_f.set_ylabel("grasp force [N]")
    ax_f.set_xlabel("t [s]")
    for ax in (ax_a, ax_f):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_evaluation(result: dict, path: str | Path) -> Path:
    """Per-reference angle error [% of stroke] and largest force error [N] of an evaluation."""
    rows = result["per_reference"]
    seeds = [r["seed"] for r in rows]
    fig, (ax_a, ax_f) = plt.subplots(1, 2, figsize=(10, 3.5))
    ax_a.bar(range(len(rows)), [r["angle_err_pct"] or 0.0 for r in rows])
    ax_f.bar(range(len(rows)), [r["force_err_max_N"] for r in rows], color="C1")
    for ax, lab in ((ax_a, "angle error [% of stroke]"), (ax_f, "max |F_g − F_ref| [N]")):
        ax.set_xticks(range(len(rows)), [str(s) for s in seeds], fontsize=7)
        ax.set_xlabel("reference seed")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"{result['controller']}, {result['steps']} steps per reference")
    fig.tight_layout()
    return _save(fig, path)


def plot_front(
    x: list[float],
    y: list[float],
    labels: list[str],
    xlabel: str,
    ylabel: str,
    path: str | Path,
    highlight: int | None = None,
    logx: bool = True,
    logy: bool = True,
) -> Path:
    """A labelled curve (a Pareto front or a sweep), one point highlighted."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(x, y, "o-")
    for xi, yi, lab in zip(x, y, labels):
        ax.annotate(lab, (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
    if highlight is not None:
        ax.plot([x[highlight]], [y[highlight]], "r*", ms=14, label="knee")
        ax.legend()
    ax.set_xscale("log" if logx else "linear")
    ax.set_yscale("log" if logy else "linear")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return _save(fig, path)


def plot_pareto(res: dict[str, Any], path: str | Path) -> Path:
    """``grasp sweep pareto``'s front (cumulative angle against force error), its knee highlighted."""
    front = res["front"]
    return plot_front(
        [r["angle_err_sum_rad"] for r in front],
        [r["force_err_sum_N"] for r in front],
        [f"{r['w_F']:.0e}" for r in front],
        "cumulative |θ_g − θ_ref| [rad·steps]",
        "cumulative |F_g − F_ref| [N·steps]",
        path,
        highlight=[r["w_F"] for r in front].index(res["knee"]["w_F"]),
    )


def plot_horizon(res: dict[str, Any], path: str | Path) -> Path:
    """``grasp sweep horizon``'s angle error against H, each point labelled with its median compute."""
    rows = res["rows"]
    return plot_front(
        [r["horizon"] for r in rows],
        [r["angle_err_pct"] for r in rows],
        [f"{1e3 * r['compute_median_s']:.1f} ms" for r in rows],
        "horizon H [control steps]",
        "angle error [% of stroke]",
        path,
        logx=False,
    )


def plot_hysteresis(sweep, path: str | Path, title: str = "") -> Path:
    """Distal grasp force [N] against motor angle [rad] of a clamped-jaw sweep
    (:class:`grasp_twin.model.realism.hysteresis.Sweep`), winding up and releasing in two colours."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for mask, label, colour in ((sweep.rising, "winding up", "C0"), (~sweep.rising, "releasing", "C3")):
        ax.plot(sweep.motor_angle[mask], sweep.force[mask], ".", ms=1.5, color=colour, label=label)
    ax.set_xlabel("motor angle θ_m − θ_m,rest [rad]")
    ax.set_ylabel("grasp force F_g [N]")
    ax.set_title(
        (title + "\n" if title else "") + f"loop width {sweep.loop_width_N:.3g} N (2·T·sinh(μΦ) = "
        f"{sweep.expected_loop_width_N:.3g} N), backlash {sweep.backlash_jaw_rad:.3g} rad at the jaw",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8, markerscale=6)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=path.suffix) as tmp:  # the suffix names the format
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def plot_friction_sweep(res: dict, path: str | Path) -> Path:
    """Force and angle error of each controller against the plant's tendon-path friction μΦ."""
    fig, (ax_f, ax_a) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name in dict.fromkeys(r["controller"] for r in res["rows"]):
        rows = [r for r in res["rows"] if r["controller"] == name]
        mu = [r["mu_phi"] for r in rows]
        ax_f.plot(mu, [r["force_err_mean_pct"] for r in rows], "o-", label=name)
        ax_a.plot(mu, [r["angle_err_pct"] for r in rows], "o-", label=name)
    for ax, ylabel in ((ax_f, "force error, mean [% of F_ref]"), (ax_a, "angle error [% of stroke]")):
        ax.set_xlabel("tendon-path friction μΦ [–]")
        ax.set_ylabel(ylabel)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    ax_a.legend()
    fig.suptitle(
        f"{res['preset']} plant, {res['observation']} observation, {len(res['seeds'])} references × "
        f"{res['steps']} steps; controllers designed on the paper's model"
    )
    fig.tight_layout()
    return _save(fig, path)
