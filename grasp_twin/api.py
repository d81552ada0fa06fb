"""The toolkit from Python: the calls a script needs, each a door to the module that does the work.

    from grasp_twin import api

    run = api.simulate("lqr", seed=0, steps=3000)            # one closed-loop episode
    print(run.episode.metrics())                             # force and angle errors, survival
    table = api.evaluate("pid", seeds=[1000, 1001])          # mean / worst over references
    ref = api.reference(0)
    u = api.label("mpc-qp", run.episode.X[500], ref, 500)    # an oracle's voltages at one state [V]
    point = api.linearise("lqr", theta=0.1)                  # the loop at a rest: poles, margins

Controllers are named as on the command line (``api.NAMES``, with settings as keyword
arguments of the controller's settings dataclass) or given built. A plant is the design's
parameters unless ``plant`` (:func:`plant`, a preset or parameters) says otherwise; sensors and
estimator default to ideal full-state sensing read directly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.presets import PRESETS, preset
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import Reference, reference_from_seed
from grasp_twin.oracle.evaluate import evaluate as _evaluate
from grasp_twin.oracle.harness import ClosedLoopResult, Controller, run_closed_loop
from grasp_twin.oracle.registry import CONTROLLERS, ControllerSpec, make_controller
from grasp_twin.oracle.stability import PointAnalysis, analyze_point

NAMES: tuple[str, ...] = tuple(CONTROLLERS)
"""Every controller name (the command line's ``--controller``)."""


def reference(seed: int) -> Reference:
    """The jaw-angle reference θ_ref(t) [rad] of a seed (the env's and the command line's)."""
    return reference_from_seed(seed)


def plant(name_or_params: str | GraspParams) -> Plant:
    """A plant: a preset by name (``api.PRESETS``: ``paper``, ``realistic``, …) or parameters with the paper's
    structure."""
    if isinstance(name_or_params, str):
        return preset(name_or_params)
    return Plant(name_or_params)


def controller(name: str | Controller, params: GraspParams | None = None, **settings: Any) -> Controller:
    """A controller by name, designed on ``params`` (default: the paper's instrument), with ``settings`` the
    fields of its settings dataclass; a built controller is returned as it is."""
    if not isinstance(name, str):
        if settings:
            raise ValueError("settings are for a controller given by name, not a built one")
        return name
    return make_controller(ControllerSpec(name, settings), params or GraspParams())


def simulate(
    ctrl: str | Controller,
    seed: int = 0,
    steps: int = 3000,
    *,
    params: GraspParams | None = None,
    plant: Plant | None = None,
    sensors: SensorSpec | None = None,
    estimator: EstimatorSpec | None = None,
    **settings: Any,
) -> ClosedLoopResult:
    """One closed-loop episode of ``steps`` control steps of 1 ms on reference ``seed``, from the plant's
    equilibrium at the reference's start: states, voltages, grasp force and compute time per step
    (:func:`oracle.harness.run_closed_loop`)."""
    design = params or GraspParams()
    return run_closed_loop(
        controller(ctrl, design, **settings),
        reference(seed),
        steps,
        design,
        plant=plant,
        sensors=sensors,
        estimator=estimator,
    )


def evaluate(
    name: str,
    seeds: Sequence[int] = range(1000, 1020),
    steps: int = 3000,
    *,
    params: GraspParams | None = None,
    plant: Plant | None = None,
    sensors: SensorSpec | None = None,
    estimator: EstimatorSpec | None = None,
    workers: int | None = 1,
    **settings: Any,
) -> dict[str, Any]:
    """A controller on several references: every reference's metrics and the table of their mean and
    worst (``"per_reference"``, ``"table"``; :func:`oracle.evaluate.evaluate`). The default seeds are the
    held-out references."""
    kwargs: dict[str, Any] = {}
    if plant is not None:
        kwargs = {"plant_params": plant.params, "plant_options": plant.options, "friction": plant.options.friction}
    return _evaluate(
        ControllerSpec(name, settings),
        list(seeds),
        steps,
        params,
        workers=workers,
        sensors=sensors,
        estimator=estimator,
        **kwargs,
    )


def label(
    name: str, x: np.ndarray, ref: Reference, k: int, *, params: GraspParams | None = None, **settings: Any
) -> np.ndarray:
    """The voltages [V] (unsaturated, as the controller returns them) that controller ``name`` gives at
    plant state ``x`` and control step ``k`` of reference ``ref``: a label for imitation.

    Pure: nothing of an earlier call carries over. The controller is built for the call; one with a
    ``label`` method of its own (the QP MPC: from its cold start at x) is asked through it, any other
    is reset at (ref, x) and asked once (an integrator at zero). For many labels, build the controller
    once (:func:`controller`) and call its ``label`` yourself: the setup is then paid once."""
    x = np.asarray(x, dtype=float)
    ctrl = controller(name, params, **settings)
    if callable(getattr(ctrl, "label", None)):
        return np.asarray(ctrl.label(x, k, ref)[0], dtype=float)
    ctrl.reset(ref, x)
    return np.asarray(ctrl.act(x, k), dtype=float)


def linearise(
    ctrl: str | Controller,
    theta: float,
    *,
    params: GraspParams | None = None,
    plant: Plant | None = None,
    sensors: SensorSpec | None = None,
    estimator: EstimatorSpec | None = None,
    **settings: Any,
) -> PointAnalysis:
    """The closed loop (plant, sensors, estimator, controller) linearised at its rest with the reference
    held at θ [rad]: poles, spectral radius, the modal loops' margins, and flags
    (:func:`oracle.stability.analyze_point`)."""
    design = params or GraspParams()
    return analyze_point(
        controller(ctrl, design, **settings), theta, plant=plant, design=design, sensors=sensors, estimator=estimator
    )


__all__ = [
    "NAMES",
    "PRESETS",
    "EstimatorSpec",
    "GraspParams",
    "SensorSpec",
    "controller",
    "evaluate",
    "label",
    "linearise",
    "plant",
    "reference",
    "simulate",
]
