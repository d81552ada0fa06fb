"""Plots of episodes: jaw angle against its reference, grasp force against F_ref."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers or in CI
import matplotlib.pyplot as plt  # noqa: E402

from model.episode import Episode  # noqa: E402


def plot_episode(episodes: Episode | Mapping[str, Episode], path: str | Path, title: str = "") -> Path:
    """Two panels, θ_g vs θ_ref [rad] and F_g vs F_ref [N], for one or several labelled episodes."""
    eps = {"": episodes} if isinstance(episodes, Episode) else dict(episodes)
    fig, (ax_a, ax_f) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    first = next(iter(eps.values()))
    ax_a.plot(first.t, first.theta_ref, "k--", lw=1.2, label="θ_ref")
    ax_f.axhline(first.F_ref, color="k", ls="--", lw=1.2, label="F_ref")
    for label, ep in eps.items():
        ax_a.plot(ep.t, ep.X[:, 4], lw=1.0, label=f"θ_g {label}".strip())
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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
