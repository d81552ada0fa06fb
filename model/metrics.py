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


@dataclass(frozen=True)
class MetricSums:
    """The sums and extremes :func:`episode_metrics` needs, added a chunk of steps at a time, so an
    episode's metrics need not hold its steps: ``MetricSums(F_ref).add(F_g, θ_g, θ_ref)…metrics(survived)``.

    Over one chunk the metrics are :func:`episode_metrics`' to the bit (the same reductions in
    the same order); over several the means sum the chunks' sums, which may differ from one
    reduction over the whole episode in the last bits (relative 1e-15)."""

    F_ref: float
    """Force to hold [N]."""
    steps: int = 0
    """Control steps added so far [–]."""
    force_err_sum_N: float = 0.0
    """Σ |F_g − F_ref| over the steps added [N]."""
    force_err_max_N: float = 0.0
    """max |F_g − F_ref| over the steps added [N]."""
    angle_err_sum_rad: float = 0.0
    """Σ |θ_g − θ_ref| over the steps added [rad]."""
    theta_ref_min_rad: float = float("inf")
    """Smallest θ_ref over the steps added [rad]."""
    theta_ref_max_rad: float = float("-inf")
    """Largest θ_ref over the steps added [rad]."""

    def add(self, F_g: np.ndarray, theta_g: np.ndarray, theta_ref: np.ndarray) -> MetricSums:
        """These sums with the steps of per-step arrays (F_g [N], θ_g [rad], θ_ref [rad]) added."""
        F_g, theta_g, theta_ref = (np.asarray(a, dtype=float).ravel() for a in (F_g, theta_g, theta_ref))
        if not (F_g.size == theta_g.size == theta_ref.size):
            raise ValueError(f"metrics need equal arrays; got sizes {F_g.size}, {theta_g.size}, {theta_ref.size}")
        if F_g.size == 0:
            return self
        df = np.abs(F_g - self.F_ref)
        da = np.abs(theta_g - theta_ref)
        first = self.steps == 0  # the first chunk's sums are taken as they are: one chunk is episode_metrics exactly
        return MetricSums(self.F_ref, self.steps + int(F_g.size),
                          float(df.sum()) if first else self.force_err_sum_N + float(df.sum()),
                          max(self.force_err_max_N, float(df.max())),
                          float(da.sum()) if first else self.angle_err_sum_rad + float(da.sum()),
                          min(self.theta_ref_min_rad, float(theta_ref.min())),
                          max(self.theta_ref_max_rad, float(theta_ref.max())))

    def metrics(self, survived: bool) -> EpisodeMetrics:
        """The episode's metrics over the steps added (the definitions of :func:`episode_metrics`)."""
        if self.steps == 0:
            raise ValueError("metrics need at least one step")
        if not self.F_ref > 0:
            raise ValueError(f"F_ref must be > 0 [N], got {self.F_ref!r}")
        force_mean, angle_mean = self.force_err_sum_N / self.steps, self.angle_err_sum_rad / self.steps
        stroke = self.theta_ref_max_rad - self.theta_ref_min_rad
        return EpisodeMetrics(
            force_err_mean_pct=float(100.0 * force_mean / self.F_ref),
            force_err_max_N=self.force_err_max_N,
            angle_err_mean_rad=angle_mean,
            angle_err_pct=float(100.0 * angle_mean / stroke) if stroke > 0 else None,
            survived=bool(survived),
            steps=self.steps,
        )
