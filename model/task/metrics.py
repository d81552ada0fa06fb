"""The episode metrics (model reference §6): one definition, used by every controller and study.

Over the control steps t = 1 … T of an episode (the states after each action):

* force_err_mean_pct = 100 · mean |F_g − F_ref| / F_ref
* force_err_max_N    = max |F_g − F_ref|
* angle_err_mean_rad = mean |θ_g − θ_ref|
* angle_err_pct      = 100 · angle_err_mean_rad / (max θ_ref − min θ_ref)   (share of the stroke)
* survived           = the episode was not terminated early
* dv_mean_V, dv_p95_V = mean and 95th percentile over k = 1 … N − 1 of the voltage change per step,
                        |ΔV|_k = max_i |V_i,k − V_i,k−1| (the larger of the two motors' changes)
* saturated_share    = share of the N steps with any |V_i,k| ≥ V_max (a voltage at the actuator's limit)
* grip_torque_err_mean_mNm / _max_mNm / _rms_mNm = mean / max / RMS of |τ_g − τ_ref| [mN·m], the grip
                        torque τ_g = F_g·r_tip against τ_ref = F_ref·r_tip (r_tip: the plant's tip radius)
* tension_err_mean_N / _max_N = mean / max of |T̄ − T_ref| [N], the tendons' mean tension on the jaw
                        T̄ = (T_1 + T_2)/2 against the tension that holds F_ref at rest, T_ref = F_ref·r_tip/r_p

The voltage figures need the applied voltages (and V_max), the grip figures the plant's r_tip and
r_p; without them they are None. T_i are the tensions acting on the jaw (F_s,i; T_d,i, the distal
segments, with friction nodes); the jaw's force balance F_g = r_p/(2·r_tip)·(T_1 + T_2) (model
reference §2) makes T̄ = F_g·r_tip/r_p exactly, so the tension error is (r_tip/r_p)·|F_g − F_ref|.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
from numpy.typing import ArrayLike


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
    """True if the episode ran to its end (the grasp held, the jaw off its stop)."""
    steps: int
    """Number of control steps T the means are over [–]."""
    dv_mean_V: float | None = None
    """Mean voltage change per step, the larger motor's |ΔV| [V]; None without voltages or with one step."""
    dv_p95_V: float | None = None
    """95th percentile of the voltage change per step [V]; None as ``dv_mean_V``."""
    saturated_share: float | None = None
    """Share of the steps with a voltage at ±V_max [–]; None without voltages or V_max."""
    grip_torque_err_mean_mNm: float | None = None
    """Mean |F_g − F_ref|·r_tip, the grip-torque error [mN·m]; None without the plant's geometry."""
    grip_torque_err_max_mNm: float | None = None
    """Largest grip-torque error [mN·m]; None as ``grip_torque_err_mean_mNm``."""
    grip_torque_err_rms_mNm: float | None = None
    """RMS grip-torque error √mean((F_g − F_ref)²)·r_tip [mN·m] (≥ the mean); None as the mean."""
    tension_err_mean_N: float | None = None
    """Mean |(T_1 + T_2)/2 − T_ref| of the tensions on the jaw, T_ref = F_ref·r_tip/r_p [N]; None
    without the plant's geometry."""
    tension_err_max_N: float | None = None
    """Largest tension error [N]; None as ``tension_err_mean_N``."""

    def to_dict(self) -> dict:
        """The fields as plain data, the voltage and grip figures only where they were computed
        (older records, and metrics without voltages or geometry, have none)."""
        return {k: v for k, v in asdict(self).items() if v is not None or k not in _OPTIONAL_FIELDS}


_VOLTAGE_FIELDS = ("dv_mean_V", "dv_p95_V", "saturated_share")
GRIP_FIELDS = (
    "grip_torque_err_mean_mNm",
    "grip_torque_err_max_mNm",
    "grip_torque_err_rms_mNm",
    "tension_err_mean_N",
    "tension_err_max_N",
)
"""The grip-torque and tension figures, in the order of the tables."""
_OPTIONAL_FIELDS = _VOLTAGE_FIELDS + GRIP_FIELDS


def voltage_changes(U: np.ndarray, before: ArrayLike | None = None) -> np.ndarray:
    """|ΔV|_k = max_i |V_i,k − V_i,k−1| of the rows of U (N, 2) [V], after the row ``before`` if given."""
    U = np.asarray(U, dtype=float).reshape(-1, 2)
    if before is not None:
        U = np.vstack([np.asarray(before, dtype=float).reshape(1, 2), U])
    return np.abs(np.diff(U, axis=0)).max(axis=1) if len(U) > 1 else np.zeros(0)


def saturated_steps(U: np.ndarray, V_max: float) -> int:
    """Rows of U (N, 2) [V] with any |V_i| ≥ V_max [steps]."""
    return int(np.any(np.abs(np.asarray(U, dtype=float).reshape(-1, 2)) >= V_max, axis=1).sum())


def _voltage_figures(dv: np.ndarray, saturated: int, steps: int, V_max: float | None) -> dict[str, float | None]:
    return {
        "dv_mean_V": float(dv.mean()) if dv.size else None,
        "dv_p95_V": float(np.percentile(dv, 95)) if dv.size else None,
        "saturated_share": saturated / steps if V_max is not None and steps else None,
    }


def _grip_figures(
    force_mean: float, force_max: float, force_sq_mean: float, r_tip: float | None, r_p: float | None
) -> dict[str, float]:
    """The grip figures from the force error's mean [N], max [N] and mean square [N²] and the plant's
    tip and pulley radii [m]: τ error = r_tip·|ΔF|·10³ [mN·m], tension error = (r_tip/r_p)·|ΔF| [N]."""
    if r_tip is None or r_p is None:
        return {}
    if not (r_tip > 0 and r_p > 0):
        raise ValueError(f"r_tip and r_p must be > 0 [m], got {r_tip!r}, {r_p!r}")
    to_mNm, to_T = 1e3 * r_tip, r_tip / r_p
    return {
        "grip_torque_err_mean_mNm": to_mNm * force_mean,
        "grip_torque_err_max_mNm": to_mNm * force_max,
        "grip_torque_err_rms_mNm": to_mNm * float(np.sqrt(force_sq_mean)),
        "tension_err_mean_N": to_T * force_mean,
        "tension_err_max_N": to_T * force_max,
    }


def episode_metrics(
    F_g: np.ndarray,
    theta_g: np.ndarray,
    theta_ref: np.ndarray,
    F_ref: float,
    survived: bool,
    U: np.ndarray | None = None,
    V_max: float | None = None,
    r_tip: float | None = None,
    r_p: float | None = None,
) -> EpisodeMetrics:
    """Metrics from per-step arrays over t = 1 … T (F_g [N], θ_g [rad], θ_ref [rad]); for the
    voltage figures, the voltages applied over the steps, U (T, 2) [V], with the actuator's V_max [V];
    for the grip figures, the plant's tip radius r_tip and pulley radius r_p [m]."""
    F_g, theta_g, theta_ref = (np.asarray(a, dtype=float).ravel() for a in (F_g, theta_g, theta_ref))
    if not (F_g.size == theta_g.size == theta_ref.size) or F_g.size == 0:
        raise ValueError(
            f"metrics need equal, non-empty arrays; got sizes {F_g.size}, {theta_g.size}, {theta_ref.size}"
        )
    if not F_ref > 0:
        raise ValueError(f"F_ref must be > 0 [N], got {F_ref!r}")
    df = np.abs(F_g - F_ref)
    da = np.abs(theta_g - theta_ref)
    stroke = float(theta_ref.max() - theta_ref.min())
    volts = (
        {}
        if U is None
        else _voltage_figures(
            voltage_changes(U),
            saturated_steps(U, V_max) if V_max is not None else 0,
            len(np.asarray(U).reshape(-1, 2)),
            V_max,
        )
    )
    grip = _grip_figures(float(df.mean()), float(df.max()), float(np.square(df).mean()), r_tip, r_p)
    return EpisodeMetrics(
        force_err_mean_pct=float(100.0 * df.mean() / F_ref),
        force_err_max_N=float(df.max()),
        angle_err_mean_rad=float(da.mean()),
        angle_err_pct=float(100.0 * da.mean() / stroke) if stroke > 0 else None,
        survived=bool(survived),
        steps=int(F_g.size),
        **volts,
        **grip,
    )


def estimator_errors(
    theta_g: np.ndarray,
    theta_g_hat: np.ndarray,
    F_g: np.ndarray,
    F_g_hat: np.ndarray,
    r_tip: float | None = None,
    r_tip_hat: float | None = None,
    T: np.ndarray | None = None,
    T_hat: np.ndarray | None = None,
) -> dict[str, float]:
    """An estimator's errors against the true plant over the same steps (t = 1 … T):

    * est_theta_g_err_mean_rad / _max_rad = mean / max |θ̂_g − θ_g|   [rad]
    * est_F_g_err_mean_N / _max_N         = mean / max |F̂_g − F_g|   [N]
    * est_grip_torque_err_mean_mNm / _max_mNm / _rms_mNm = mean / max / RMS of |τ̂_g − τ_g| [mN·m],
      τ̂_g = F̂_g·r̂_tip (the estimator's model), τ_g = F_g·r_tip (the plant's); with both radii [m]
    * est_tension_err_mean_N / _max_N     = mean / max over the steps and both tendons of |T̂_i − T_i| [N];
      with T and T_hat, shape (T, 2), the tensions on the jaw of the plant and of the estimator's model

    F̂_g and T̂ are the distal force and tensions of the estimator's model at its estimate, F_g and T the plant's.
    """
    arrays = [np.asarray(a, dtype=float).ravel() for a in (theta_g, theta_g_hat, F_g, F_g_hat)]
    if len({a.size for a in arrays}) != 1 or arrays[0].size == 0:
        raise ValueError(f"estimator errors need equal, non-empty arrays; got sizes {[a.size for a in arrays]}")
    da = np.abs(arrays[1] - arrays[0])
    df = np.abs(arrays[3] - arrays[2])
    out = {
        "est_theta_g_err_mean_rad": float(da.mean()),
        "est_theta_g_err_max_rad": float(da.max()),
        "est_F_g_err_mean_N": float(df.mean()),
        "est_F_g_err_max_N": float(df.max()),
    }
    if r_tip is not None and r_tip_hat is not None:
        dtau = 1e3 * np.abs(r_tip_hat * arrays[3] - r_tip * arrays[2])
        out |= {
            "est_grip_torque_err_mean_mNm": float(dtau.mean()),
            "est_grip_torque_err_max_mNm": float(dtau.max()),
            "est_grip_torque_err_rms_mNm": float(np.sqrt(np.square(dtau).mean())),
        }
    if T is not None and T_hat is not None:
        T, T_hat = (np.asarray(a, dtype=float) for a in (T, T_hat))
        if T.shape != (arrays[0].size, 2) or T_hat.shape != T.shape:
            raise ValueError(
                f"tensions must be ({arrays[0].size}, 2) arrays [N], got shapes {T.shape} and {T_hat.shape}"
            )
        dT = np.abs(T_hat - T)
        out |= {"est_tension_err_mean_N": float(dT.mean()), "est_tension_err_max_N": float(dT.max())}
    return out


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
    force_err_sq_sum_N2: float = 0.0
    """Σ (F_g − F_ref)² over the steps added, for the grip torque's RMS [N²]."""
    angle_err_sum_rad: float = 0.0
    """Σ |θ_g − θ_ref| over the steps added [rad]."""
    theta_ref_min_rad: float = float("inf")
    """Smallest θ_ref over the steps added [rad]."""
    theta_ref_max_rad: float = float("-inf")
    """Largest θ_ref over the steps added [rad]."""
    V_max: float | None = None
    """The actuator's limit, for the saturated share [V]; None: no share."""
    voltage_steps: int = 0
    """Voltage rows added so far [steps]."""
    saturated_steps: int = 0
    """Of them, rows with a voltage at ±V_max [steps]."""
    dv_V: tuple[np.ndarray, ...] = ()
    """The voltage changes per step so far, a chunk an array (8 bytes a step: the p95 is exact) [V]."""
    u_last: tuple[float, float] | None = None
    """The latest voltage row, the next chunk's ΔV starts from it [V]."""
    r_tip: float | None = None
    """The plant's tip radius, for the grip figures [m]; None: no grip figures."""
    r_p: float | None = None
    """The plant's pulley radius, for the tension figures [m]; None as ``r_tip``."""

    def add(
        self, F_g: np.ndarray, theta_g: np.ndarray, theta_ref: np.ndarray, U: np.ndarray | None = None
    ) -> MetricSums:
        """These sums with the steps of per-step arrays (F_g [N], θ_g [rad], θ_ref [rad]) added, and
        the voltage rows ``U`` (n, 2) [V] applied over those steps (in order; any count per call)."""
        F_g, theta_g, theta_ref = (np.asarray(a, dtype=float).ravel() for a in (F_g, theta_g, theta_ref))
        if not (F_g.size == theta_g.size == theta_ref.size):
            raise ValueError(f"metrics need equal arrays; got sizes {F_g.size}, {theta_g.size}, {theta_ref.size}")
        out = self if U is None or np.asarray(U).size == 0 else self._add_voltages(np.asarray(U, dtype=float))
        if F_g.size == 0:
            return out
        return out._add_errors(F_g, theta_g, theta_ref)

    def _add_voltages(self, U: np.ndarray) -> MetricSums:
        U = U.reshape(-1, 2)
        sat = saturated_steps(U, self.V_max) if self.V_max is not None else 0
        return replace(
            self,
            voltage_steps=self.voltage_steps + len(U),
            saturated_steps=self.saturated_steps + sat,
            dv_V=self.dv_V + (voltage_changes(U, self.u_last),),
            u_last=(float(U[-1, 0]), float(U[-1, 1])),
        )

    def _add_errors(self, F_g: np.ndarray, theta_g: np.ndarray, theta_ref: np.ndarray) -> MetricSums:
        df = np.abs(F_g - self.F_ref)
        da = np.abs(theta_g - theta_ref)
        first = self.steps == 0  # the first chunk's sums are taken as they are: one chunk is episode_metrics exactly
        sq = float(np.square(df).sum())
        return replace(
            self,
            steps=self.steps + int(F_g.size),
            force_err_sum_N=float(df.sum()) if first else self.force_err_sum_N + float(df.sum()),
            force_err_max_N=max(self.force_err_max_N, float(df.max())),
            force_err_sq_sum_N2=sq if first else self.force_err_sq_sum_N2 + sq,
            angle_err_sum_rad=float(da.sum()) if first else self.angle_err_sum_rad + float(da.sum()),
            theta_ref_min_rad=min(self.theta_ref_min_rad, float(theta_ref.min())),
            theta_ref_max_rad=max(self.theta_ref_max_rad, float(theta_ref.max())),
        )

    def metrics(self, survived: bool) -> EpisodeMetrics:
        """The episode's metrics over the steps added (the definitions of :func:`episode_metrics`)."""
        if self.steps == 0:
            raise ValueError("metrics need at least one step")
        if not self.F_ref > 0:
            raise ValueError(f"F_ref must be > 0 [N], got {self.F_ref!r}")
        force_mean, angle_mean = self.force_err_sum_N / self.steps, self.angle_err_sum_rad / self.steps
        stroke = self.theta_ref_max_rad - self.theta_ref_min_rad
        volts = (
            {}
            if not self.voltage_steps
            else _voltage_figures(np.concatenate(self.dv_V), self.saturated_steps, self.voltage_steps, self.V_max)
        )
        return EpisodeMetrics(
            force_err_mean_pct=float(100.0 * force_mean / self.F_ref),
            force_err_max_N=self.force_err_max_N,
            angle_err_mean_rad=angle_mean,
            angle_err_pct=float(100.0 * angle_mean / stroke) if stroke > 0 else None,
            survived=bool(survived),
            steps=self.steps,
            **volts,
            **_grip_figures(
                force_mean, self.force_err_max_N, self.force_err_sq_sum_N2 / self.steps, self.r_tip, self.r_p
            ),
        )
