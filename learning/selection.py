"""Stability at selection: each candidate's closed loop linearised, so that an unstable one is never kept.

At every selection of an online run (:func:`learning.trainer.train_online`) the candidate — the
learner as it is, not yet exported — is made a controller of the harness the way ``grasp analyze
policy:PATH`` makes an exported policy one (:class:`learning.policy.PolicyController`, here on the
learner's actor, :func:`learning.export.actor_module`), and its loop with the task's plant and
sensors (the EKF estimating the state where they are proximal) is linearised by
:func:`oracle.stability.analyze_point` at :data:`STABILITY_POINTS`
operating points along the first selection reference (:func:`oracle.stability.operating_points`).
The record gains ``spectral_radii`` (one per point; None where the loop has no rest there, with
the reason in ``no_rest``) and ``stable``: every radius found < 1. :func:`learning.trainer.better`
never keeps a candidate with ``stable`` false.

A point without a rest (Newton stalls: the loop limit-cycles there) has no linearisation; it is
recorded, and does not by itself rule the candidate out (the shipped policies have such points).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .taskenv import TaskEnv
from .trainer import SELECTION_SEEDS

STABILITY_POINTS = 5
"""Operating points of the linearisation at each selection [–]."""


def _env(task: TaskEnv):
    """The task's env of one agent step (its plant, options and sensors are what is read)."""
    return task.make(int(task.settings.get("action_repeat", 1))).unwrapped


def actor_controller(algo, task: TaskEnv):
    """The d3rlpy learner ``algo``'s greedy actor as a :class:`learning.policy.PolicyController` on the
    task's design plant: a copy, so that the learner's modules and their training flags stay as they are."""
    from .export import actor_module
    from .policy import PolicyController

    variant = task.settings.get("observation", "full")
    net = actor_module(algo)
    params = _env(task).params
    return PolicyController(params, network=(net, {"observation": variant, "history": task.history}))


def spectral_radii(controller, task: TaskEnv, points: int = STABILITY_POINTS) -> dict[str, Any]:
    """ρ of the closed loop of ``controller`` on the task's nominal plant and sensors at ``points``
    operating points of the first selection reference: ``spectral_radii`` [–] (None: no rest),
    ``no_rest`` (the reasons) and ``stable`` (every radius found < 1)."""
    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.realism.plant import Plant
    from grasp_twin.oracle.stability import NoRestPoint, analyze_point, operating_points

    env = _env(task)
    plant = Plant(env.params, env.options)
    sensors = env.config.sensors
    # proximal sensors measure no full state: the EKF estimates it, as `grasp analyze --estimator ekf`
    # (a windowed policy reads the measurement alone; the filter's own poles are then its error's)
    estimator = None if sensors.channels == "all" else EstimatorSpec("ekf")
    radii: list[float | None] = []
    no_rest: list[str] = []
    for theta in operating_points(SELECTION_SEEDS[0], points):
        try:
            radii.append(float(analyze_point(controller, theta, plant, env.params, sensors, estimator).spectral_radius))
        except NoRestPoint as exc:
            radii.append(None)
            no_rest.append(str(exc))
    found = [r for r in radii if r is not None]
    return {"spectral_radii": radii, "no_rest": no_rest, "stable": all(r < 1.0 for r in found)}


def selection_figures(ev: dict[str, Any], at: int) -> dict[str, Any]:
    """A selection's record from a greedy rollout (:meth:`learning.taskenv.TaskEnv.rollout`) at env step
    ``at``: the mean return, whether every grasp held, the mean angle and force errors over the
    references, the worst force instant and the grasps lost."""
    rows = ev["episodes"]
    angles = [r["angle_err_pct"] for r in rows if r["angle_err_pct"] is not None]
    return {
        "step": at,
        "mean_return": ev["mean_return"],
        "all_survived": ev["all_survived"],
        "angle_err_pct": float(np.mean(angles)) if angles else None,
        "force_err_mean_pct": float(np.mean([r["force_err_mean_pct"] for r in rows])),
        "force_err_max_N": float(np.max([r["force_err_max_N"] for r in rows])),
        "grasps_lost": int(sum(not r["survived"] for r in rows)),
    }


def with_stability(
    evaluate: Callable[[int], dict[str, Any]], algo_of: Callable[[], Any], task: TaskEnv
) -> Callable[[int], dict[str, Any]]:
    """``evaluate`` with :func:`spectral_radii` of the learner ``algo_of()`` (a d3rlpy learner holding
    the candidate's actor) added to each record."""

    def evaluate_stable(step: int) -> dict[str, Any]:
        ev = evaluate(step)
        return ev | spectral_radii(actor_controller(algo_of(), task), task)

    return evaluate_stable


__all__ = ["STABILITY_POINTS", "actor_controller", "selection_figures", "spectral_radii", "with_stability"]
