"""One episode of ``grasp simulate``: a controller (or recorded voltages) on a plant from its
holding equilibrium at the reference's start, its trajectory streamed to a CSV as it runs.

The command checks every input first (:mod:`grasp_twin.cli.main`) and writes the metrics and the
plot from what :func:`simulate_episode` returns (:mod:`grasp_twin.analysis`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import Reference
from grasp_twin.model.sim.episode import stream_open_loop
from grasp_twin.model.sim.simulate import make_simulator
from grasp_twin.model.sim.trajectory import TrajectoryStream, stream_trajectory
from grasp_twin.model.symbolic.dynamics import ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium

from .harness import stream_closed_loop
from .registry import ControllerSpec, make_controller


@dataclass(frozen=True)
class SimulatedEpisode:
    """An episode of :func:`simulate_episode`, its rows already on disk."""

    trajectory: TrajectoryStream
    """The stream its rows went through: metrics, the plot's trace and compute times."""
    survived: bool
    """Whether the episode ran all its steps [–]."""
    setup: Any
    """The run's setup record (what the metrics file states of it)."""
    stats: dict[str, Any]
    """Compute per step [s] of a closed loop, and the controller's settings; {} for recorded voltages."""


def simulate_episode(
    spec: ControllerSpec | None,
    voltages: np.ndarray | None,
    reference: Reference,
    steps: int,
    path: Path,
    design: GraspParams,
    friction: str,
    plant: Plant,
    sensors: SensorSpec | None = None,
    estimator: EstimatorSpec | None = None,
    progress: Callable[[int], None] | None = None,
    start_force: float | None = None,
) -> SimulatedEpisode:
    """``steps`` control steps of the controller ``spec`` designed on ``design`` (or, with ``spec``
    None, of the recorded ``voltages`` [V], a row per step) on ``plant`` through ``sensors`` and
    ``estimator`` (default: ideal, the measured state), from the plant's rest at θ_ref(0) holding
    ``start_force`` [N] (None: its F_ref; :func:`model.task.start.drawn_start_force`), streamed into the
    CSV ``path``: to a temporary beside it as the rows come, renamed onto it once the episode has ended."""
    stats: dict[str, Any] = {}
    with stream_trajectory(path, plant.model().state_names, plant.params.F_ref) as trajectory:
        if spec is None:
            if voltages is None:
                raise ValueError("give a controller or the voltages of every step")
            sim = make_simulator("c", model=plant.model())
            x0 = equilibrium(plant.params, theta_g=float(reference(0.0)), force=start_force, options=plant.options).x
            survived, _, setup = stream_open_loop(sim, reference, x0, voltages[:steps], trajectory, progress=progress)
        else:
            est = None
            if estimator is not None:  # of the controller's model, from the channels the sensors measure
                model = Plant(design, ModelOptions(friction=friction)).model()  # type: ignore[arg-type]
                est = estimator.build(model, (sensors or SensorSpec()).build(plant.model()))
            run = stream_closed_loop(
                make_controller(spec, design, friction),
                reference,
                steps,
                trajectory,
                plant=plant,
                sensors=sensors,
                estimator=est,
                progress=progress,
                start_force=start_force,
            )
            survived, setup = run.survived, run.setup
            stats = trajectory.compute_stats() | {"settings": spec.settings}
    return SimulatedEpisode(trajectory, survived, setup, stats)
