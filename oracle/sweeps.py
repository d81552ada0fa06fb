"""Studies of the CMA-ES oracle: the force-weight Pareto front and the horizon.

* :func:`pareto` sweeps w_F on a log range with w_θ fixed; each weight runs full episodes
  and records the cumulative tracking and force errors. The knee is the point of the
  front farthest from the chord joining its ends, in log-log axes normalised to [0, 1]
  (the "kneedle" criterion), i.e. where a further cut in one error starts to cost the
  other disproportionately.
* :func:`horizon` runs H = 1 … 10 and records errors and compute per step against H.

Either runs the pycma oracle (``"cmaes"``) or the batched one (``"cmaes-fast"``, the same
objective and budget; each grid point's episodes in lock step). Each result records the
oracle and its whole settings record at the base point (the budget its figures are of).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.presets import preset
from grasp_twin.model.realism.sensors import SensorSpec

from .evaluate import MIN_EVAL_STEPS, EpisodeTask, check_seeds, run_tasks
from .registry import ControllerSpec, _classes

#: A knee is an interior point of the front: it needs both ends and one between.
MIN_FRONT_POINTS = 3
#: The oracles a sweep can run: the pycma one and the batched one (its settings extend the former's).
SWEEP_ORACLES = ("cmaes", "cmaes-fast")


MAX_FRONT_POINTS = 100
"""Most weights of a Pareto sweep [–] (each a CMA-ES episode per reference, minutes each)."""
MAX_MU_PHI = 2.0
"""Largest capstan exponent of the friction sweep [–]: μ = 0.3 (steel on steel) over Φ = 2π is 1.9."""


def log_range(text: str) -> list[float]:
    """``LO:HI:N`` → N log-spaced weights w_F [1/N] from LO to HI, with 0 < LO < HI and
    ``MIN_FRONT_POINTS`` ≤ N ≤ ``MAX_FRONT_POINTS`` (a knee needs a point inside), else a ValueError."""

    try:
        lo_s, hi_s, n_s = text.split(":")
        lo, hi, n = float(lo_s), float(hi_s), int(n_s)
    except ValueError:
        raise ValueError("expected LO:HI:N (two weights [1/N] and an integer count)") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo > 0 and hi > 0):
        raise ValueError(f"w_F is log-spaced: LO and HI must be finite and > 0 [1/N], got {lo:g} and {hi:g}")
    if not hi > lo:
        raise ValueError(f"the range is reversed or empty: LO = {lo:g} must be below HI = {hi:g} [1/N]")
    if n < MIN_FRONT_POINTS:
        raise ValueError(f"N must be ≥ {MIN_FRONT_POINTS} (the knee is a point between the ends), got {n}")
    if n > MAX_FRONT_POINTS:  # each point is a CMA-ES episode per reference: minutes each
        raise ValueError(f"N must be ≤ {MAX_FRONT_POINTS} (each weight costs a CMA-ES episode per reference), got {n}")
    return [float(v) for v in np.logspace(np.log10(lo), np.log10(hi), n)]


def mu_phi_grid(text: str) -> list[float]:
    """Comma-separated μΦ [–]: at least two, finite, ≥ 0, increasing, at most ``MAX_MU_PHI``, else a ValueError."""

    try:
        grid = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"must be comma-separated numbers μΦ [–], got {text!r}") from None
    if (
        len(grid) < 2
        or not all(np.isfinite(g) and g >= 0 for g in grid)
        or any(b <= a for a, b in itertools.pairwise(grid))
    ):
        raise ValueError(f"needs ≥ 2 finite values μΦ ≥ 0 [–] in increasing order, got {text!r}")
    if grid[-1] > MAX_MU_PHI:  # steel on steel (μ 0.3) over 2π of wrap is 1.9
        raise ValueError(
            f"μΦ = {grid[-1]:g} is beyond {MAX_MU_PHI:g} [–], the top of a tendon path's range (μ ≤ 0.3 over Φ ≤ 2π)"
        )
    return grid


def oracle_settings(oracle: str, base: dict[str, Any]) -> dict[str, Any]:
    """The whole settings record of ``oracle`` with ``base`` overriding its defaults (checked)."""

    if oracle not in SWEEP_ORACLES:
        raise ValueError(f"a sweep runs one of the CMA-ES oracles {', '.join(SWEEP_ORACLES)}, got {oracle!r}")
    return asdict(_classes(oracle)[0](**base))


def knee(x: np.ndarray, y: np.ndarray) -> int:
    """Index of the knee of a front (x rising, y falling), by distance from the end chord in log-log."""
    lx, ly = np.log10(np.asarray(x, float)), np.log10(np.asarray(y, float))
    lx = (lx - lx.min()) / (np.ptp(lx) or 1.0)
    ly = (ly - ly.min()) / (np.ptp(ly) or 1.0)
    p0, p1 = np.array([lx[0], ly[0]]), np.array([lx[-1], ly[-1]])
    d = p1 - p0
    dist = np.abs(d[0] * (ly - p0[1]) - d[1] * (lx - p0[0])) / (np.hypot(*d) or 1.0)
    return int(np.argmax(dist))


def _grid(
    name: str,
    values: Sequence[Any],
    base: dict[str, Any],
    seeds: Sequence[int],
    steps: int,
    params: GraspParams,
    workers: int | None,
    ray_address: str | None,
    progress: Callable[[], None] | None,
    oracle: str,
) -> list[list[dict[str, Any]]]:
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < MIN_EVAL_STEPS:
        raise ValueError(f"a sweep needs steps ≥ {MIN_EVAL_STEPS} [control steps], got {steps!r}")
    check_seeds(seeds)
    for v in values:  # every grid point's settings, checked before any episode runs
        oracle_settings(oracle, {**base, name: v})
    tasks = [
        EpisodeTask(ControllerSpec(oracle, {**base, name: v}), s, steps, params.to_dict())
        for v in values
        for s in seeds
    ]
    flat = run_tasks(tasks, workers, ray_address, progress)
    return [flat[i * len(seeds) : (i + 1) * len(seeds)] for i in range(len(values))]


def pareto(
    weights: Sequence[float],
    seeds: Sequence[int],
    steps: int,
    params: GraspParams | None = None,
    base: dict[str, Any] | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
    oracle: str = "cmaes",
) -> dict[str, Any]:
    w = np.asarray(weights, dtype=float)
    if w.size < MIN_FRONT_POINTS or not (np.all(np.isfinite(w)) and np.all(w > 0) and np.all(np.diff(w) > 0)):
        raise ValueError(
            f"pareto needs ≥ {MIN_FRONT_POINTS} finite weights w_F > 0 [1/N] in increasing order, got {list(weights)!r}"
        )
    p = params if params is not None else GraspParams()
    runs = _grid(
        "w_F", [float(w) for w in weights], base or {}, seeds, steps, p, workers, ray_address, progress, oracle
    )
    rows = []
    for w, rs in zip(weights, runs):
        rows.append(
            {
                "w_F": float(w),
                "angle_err_sum_rad": float(np.mean([r["angle_err_mean_rad"] * r["steps"] for r in rs])),
                "force_err_sum_N": float(np.mean([r["force_err_mean_pct"] * p.F_ref / 100 * r["steps"] for r in rs])),
                "angle_err_pct": float(np.mean([r["angle_err_pct"] for r in rs])),
                "force_err_max_N": float(np.max([r["force_err_max_N"] for r in rs])),
                "survived": float(np.mean([r["survived"] for r in rs])),
            }
        )
    # a weight that loses the grasp ends its episodes early: its sums are over fewer steps, so
    # the knee is sought among the weights whose episodes all ran to the end
    alive = [r for r in rows if r["survived"] == 1.0] or rows
    i = knee(np.array([r["angle_err_sum_rad"] for r in alive]), np.array([r["force_err_sum_N"] for r in alive]))
    settings = oracle_settings(oracle, base or {})
    settings.pop("w_F")
    return {
        "oracle": oracle,
        "settings": settings,
        "w_theta": settings["w_theta"],
        "seeds": list(seeds),
        "steps": steps,
        "front": rows,
        "knee": alive[i],
    }


def horizon(
    horizons: Sequence[int],
    seeds: Sequence[int],
    steps: int,
    params: GraspParams | None = None,
    base: dict[str, Any] | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
    oracle: str = "cmaes",
) -> dict[str, Any]:
    hs = list(horizons)
    if not hs or len(set(hs)) != len(hs):
        raise ValueError(f"horizon needs distinct horizons H ≥ 1 [control steps], got {hs!r}")
    p = params if params is not None else GraspParams()
    runs = _grid("horizon", hs, base or {}, seeds, steps, p, workers, ray_address, progress, oracle)
    rows = [
        {
            "horizon": int(h),
            "angle_err_pct": float(np.mean([r["angle_err_pct"] for r in rs])),
            "force_err_mean_pct": float(np.mean([r["force_err_mean_pct"] for r in rs])),
            "force_err_max_N": float(np.max([r["force_err_max_N"] for r in rs])),
            "compute_median_s": float(np.median([r["compute_median_s"] for r in rs])),
        }
        for h, rs in zip(horizons, runs)
    ]
    settings = oracle_settings(oracle, base or {})
    settings.pop("horizon")
    return {"oracle": oracle, "settings": settings, "seeds": list(seeds), "steps": steps, "rows": rows}


#: μΦ grid of the friction sweep: none, the realistic preset's 0.05, and up to the top of the
#: reference's range (sliding contact, realism reference §2: μ 0.15–0.3 over Φ = π gives 0.5–0.9).
FRICTION_GRID = (0.0, 0.025, 0.05, 0.1, 0.2, 0.4, 0.9)


def friction(
    controllers: Sequence[str],
    mu_phis: Sequence[float],
    seeds: Sequence[int],
    steps: int,
    observation: str = "full",
    preset_name: str = "realistic",
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Every controller against the tendon-path friction μΦ of the plant.

    The plant is the ``preset_name`` preset with μ set so that μ·Φ takes each value of
    ``mu_phis`` (Φ, the wrap angle, fixed); the controllers are designed on the paper's
    nominal parameters. ``observation`` "full" gives them ideal sensors of every channel
    (the measured-state estimator), "proximal" the realistic proximal sensors through the
    EKF. One row per (controller, μΦ): the mean over the references of the force and angle
    errors, the worst force peak and the share of episodes that kept the grasp.
    """

    mp = np.asarray(mu_phis, dtype=float)
    if mp.size < 2 or not (np.all(np.isfinite(mp)) and np.all(mp >= 0) and np.all(np.diff(mp) > 0)):
        raise ValueError(
            f"the friction sweep needs ≥ 2 finite values μΦ ≥ 0 [–] in increasing order, got {list(mu_phis)!r}"
        )
    if observation not in ("full", "proximal"):
        raise ValueError(f"observation must be 'full' or 'proximal', got {observation!r}")
    if not controllers or len(set(controllers)) != len(controllers):
        raise ValueError(f"the friction sweep needs distinct controllers, got {list(controllers)!r}")
    check_seeds(seeds)
    base = preset(preset_name)
    if not base.options.tendon_friction:
        raise ValueError(f"preset {preset_name!r} has no tendon-path friction to sweep")
    sensors, estimator = (
        (SensorSpec(), None) if observation == "full" else (SensorSpec("realistic", "proximal"), EstimatorSpec("ekf"))
    )
    opts = {k: v for k, v in asdict(base.options).items() if k != "friction"}
    design = GraspParams().to_dict()
    specs = [ControllerSpec(c) for c in controllers]  # refused here, before any episode, if unknown
    tasks = [
        EpisodeTask(
            spec,
            int(s),
            steps,
            design,
            base.options.friction,
            plant_params=base.params.replace(mu_t=float(m) / base.params.wrap_angle).to_dict(),
            sensors=sensors,
            plant_options=opts,
            estimator=estimator,
        )
        for spec in specs
        for m in mp
        for s in seeds
    ]
    flat = run_tasks(tasks, workers, ray_address, progress)
    n = len(seeds)
    rows = []
    for i, (spec, m) in enumerate((spec, m) for spec in specs for m in mp):
        rs = flat[i * n : (i + 1) * n]
        rows.append(
            {
                "controller": spec.name,
                "mu_phi": float(m),
                "force_err_mean_pct": float(np.mean([r["force_err_mean_pct"] for r in rs])),
                "force_err_max_N": float(np.max([r["force_err_max_N"] for r in rs])),
                "angle_err_pct": float(np.mean([r["angle_err_pct"] for r in rs])),
                "survived": float(np.mean([r["survived"] for r in rs])),
            }
        )
    return {
        "preset": preset_name,
        "observation": observation,
        "seeds": list(seeds),
        "steps": steps,
        "design": "paper (nominal parameters)",
        "rows": rows,
    }
