"""Many episodes of the fast CMA-ES oracle in lock step: one batched search per control step.

Each episode is what :func:`oracle.harness.run_closed_loop` runs for a
:class:`FastCMAESOracle` (the same :class:`oracle.harness.EpisodeRun`: the plant's
equilibrium at the reference's start, its sensors and estimator, the episode ended when
|F_g − F_ref| exceeds the band), but all of them advance one control step together so
that one batched search serves every episode. An episode's voltages depend only
on its own reference and seed, not on which episodes run beside it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import Reference
from grasp_twin.model.sim.simulate import Simulator, make_simulator
from grasp_twin.model.symbolic.dynamics import T_CONTROL, ModelOptions

from .fast_cmaes import BatchedCMAES, FastCMAESOracle, FastCMAESSettings, start_plan, substep_offsets
from .harness import ClosedLoopResult, EpisodeRun


def run_lockstep(
    settings: FastCMAESSettings,
    references: Sequence[Reference],
    steps: int,
    plant: Plant | None = None,
    params: GraspParams | None = None,
    seeds: Sequence[int] | None = None,
    force_band: float = 2.5,
    timings: list[float] | None = None,
    *,
    plants: Sequence[Plant] | None = None,
    sensors: SensorSpec | None = None,
    estimator: EstimatorSpec | None = None,
    sensor_seeds: Sequence[int] | None = None,
) -> list[ClosedLoopResult]:
    """Run one episode per reference for ``steps`` control steps, all in lock step.

    ``plant`` is the true system of every episode (default: ``params`` with the settings'
    friction law), or ``plants`` one per episode; ``params`` the model the oracle plans on
    (default: the plant's). ``sensors``, ``estimator`` and ``sensor_seeds`` (one per
    episode, default 0) as :func:`oracle.harness.run_closed_loop` takes them: the search
    starts each step from the estimator's state, never the plant's. ``seeds`` one per episode
    (default: ``settings.seed`` for each, as one-at-a-time runs of the controller).
    ``timings`` (optional) receives the wall time of each control step's batched search [s];
    each episode's ``compute_s`` is that time shared among the episodes the step searched for.
    """
    E = len(references)
    if plants is not None and plant is not None:
        raise ValueError("run_lockstep: give plant or plants, not both")
    if plants is None:
        base = plant if plant is not None else Plant(params or GraspParams(), ModelOptions(friction=settings.friction))  # type: ignore[arg-type]
        plants = [base] * E
    design = params if params is not None else plants[0].params
    seeds = [settings.seed] * E if seeds is None else list(seeds)
    sensor_seeds = [0] * E if sensor_seeds is None else list(sensor_seeds)
    for what, seq in (("plants", plants), ("seeds", seeds), ("sensor_seeds", sensor_seeds)):
        if len(seq) != E:
            raise ValueError(f"run_lockstep: {len(seq)} {what} for {E} references")
    sims: dict[Plant, Simulator] = {}  # episodes on the same plant share its simulator
    runs = []
    for ref, pl, ss in zip(references, plants, sensor_seeds):
        if pl not in sims:
            sims[pl] = make_simulator("c", model=pl.model())
        runs.append(EpisodeRun(ref, pl, design, STATE_NAMES, force_band, sims[pl], sensors, estimator, ss))
    oracle_sim = make_simulator("c", design, ModelOptions(friction=settings.friction))  # type: ignore[arg-type]
    search = BatchedCMAES(oracle_sim, design, settings, E)
    search.reset(np.stack([start_plan(design, r.x_hat, settings.horizon) for r in runs]), seeds)
    offsets = substep_offsets(settings.horizon)
    for k in range(steps):
        alive = np.array([not r.done for r in runs])
        if not alive.any():
            break
        refs = np.stack([r(k * T_CONTROL + offsets) for r in references])
        x_hat = np.stack([r.x_hat for r in runs])
        t0 = time.perf_counter()
        plans = search.solve(x_hat, refs, alive)
        dt = time.perf_counter() - t0
        if timings is not None:
            timings.append(dt)
        for e in np.flatnonzero(alive):
            runs[e].advance(plans[e, 0], dt / alive.sum(), FastCMAESOracle.name)
    controller = {"name": FastCMAESOracle.name, "settings": asdict(settings), "design_params": design.to_dict()}
    return [run.result(controller | {"seed": sd}) for run, sd in zip(runs, seeds)]
