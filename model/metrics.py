"""The episode metrics (model reference §6): one definition, used by every controller and study.

Over the control steps t = 1 … T of an episode (the states after each action):

* force_err_mean_pct = 100 · mean |F_g − F_ref| / F_ref
* force_err_max_N    = max |F_g − F_ref|
* angle_err_mean_rad = mean |θ_g − θ_ref|
* angle_err_pct      = 100 · angle_err_mean_rad / (max θ_ref − min θ_ref)   (share of the stroke)
* survived           = the episode was not terminated early
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class EpisodeMetrics:
    force_err_mean_pct: float
    """Mean absolute grasp-force error as a share of F_ref [%]."""
    force_err_max_N: float
    """Largest absolute grasp-force error [N]."""
    angle_err_mean_rad: float
    """Mean absolute jaw-angle error [rad]."""
    angle_err_pct: float | None
    """Mean absolute jaw-angle error as a share of the reference's stroke [%]; None if the
    reference did not move over the episode (no stroke to normalise by)."""
    survived: bool
    """True if the episode ran to its end without leaving the force band."""
    steps: int
    """Number of control steps T the means are over [–]."""

    def to_dict(self) -> dict:
        return asdict(self)


def episode_metrics(F_g: np.ndarray, theta_g: np.ndarray, theta_ref: np.ndarray, F_ref: float,
                    survived: bool) -> EpisodeMetrics:
    """Metrics from per-step arrays over t = 1 … T (F_g [N], θ_g [rad], θ_ref [rad])."""
    F_g, theta_g, theta_ref = (np.asarray(a, dtype=float).ravel() for a in (F_g, theta_g, theta_ref))
    if not (F_g.size == theta_g.size == theta_ref.size) or F_g.size == 0:
        raise ValueError(f"metrics need equal, non-empty arrays; got sizes {F_g.size}, {theta_g.size}, "
                         f"{theta_ref.size}")
    if not F_ref > 0:
        raise ValueError(f"F_ref must be > 0 [N], got {F_ref!r}")
    df = np.abs(F_g - F_ref)
    da = np.abs(theta_g - theta_ref)
    stroke = float(theta_ref.max() - theta_ref.min())
    return EpisodeMetrics(
        force_err_mean_pct=float(100.0 * df.mean() / F_ref),
        force_err_max_N=float(df.max()),
        angle_err_mean_rad=float(da.mean()),
        angle_err_pct=float(100.0 * da.mean() / stroke) if stroke > 0 else None,
        survived=bool(survived),
        steps=int(F_g.size),
    )


def estimator_errors(theta_g: np.ndarray, theta_g_hat: np.ndarray, F_g: np.ndarray,
                     F_g_hat: np.ndarray) -> dict[str, float]:
    """An estimator's errors against the true plant over the same steps (t = 1 … T):

    * est_theta_g_err_mean_rad / _max_rad = mean / max |θ̂_g − θ_g|   [rad]
    * est_F_g_err_mean_N / _max_N         = mean / max |F̂_g − F_g|   [N]

    F̂_g is the distal force of the estimator's model at its estimate, F_g the plant's.
    """
    arrays = [np.asarray(a, dtype=float).ravel() for a in (theta_g, theta_g_hat, F_g, F_g_hat)]
    if len({a.size for a in arrays}) != 1 or arrays[0].size == 0:
        raise ValueError(f"estimator errors need equal, non-empty arrays; got sizes {[a.size for a in arrays]}")
    da = np.abs(arrays[1] - arrays[0])
    df = np.abs(arrays[3] - arrays[2])
    return {"est_theta_g_err_mean_rad": float(da.mean()), "est_theta_g_err_max_rad": float(da.max()),
            "est_F_g_err_mean_N": float(df.mean()), "est_F_g_err_max_N": float(df.max())}
