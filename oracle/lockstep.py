"""Many episodes of the fast CMA-ES oracle in lock step: one batched search per control step.

Each episode is what :func:`oracle.harness.run_closed_loop` runs for a
:class:`FastCMAESOracle` (the plant's equilibrium at the reference's start, ideal
full-state sensing through the measured-state estimator, the episode ended when
|F_g − F_ref| exceeds the band), but all of them advance one control step together so
that the strategy updates are batched across episodes. An episode's voltages depend only
on its own reference and seed, not on which episodes run beside it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
from grasp_twin.model.dynamics import T_CONTROL, ModelOptions
from grasp_twin.model.episode import Episode
from grasp_twin.model.equilibrium import equilibrium
from grasp_twin.model.estimator import MeasuredState
from grasp_twin.model.names import OUTPUT, STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.plant import Plant
from grasp_twin.model.reference import Reference
from grasp_twin.model.sensors import SensorSpec
from grasp_twin.model.simulate import make_simulator

from .fast_cmaes import BatchedCMAES, FastCMAESOracle, FastCMAESSettings, start_plan, substep_offsets


def run_lockstep(settings: FastCMAESSettings, references: Sequence[Reference], steps: int,
                 plant: Plant | None = None, params: GraspParams | None = None, seeds: Sequence[int] | None = None,
                 force_band: float = 2.5, timings: list[float] | None = None) -> list[Episode]:
    """Run one episode per reference for ``steps`` control steps, all in lock step.

    ``plant`` is the true system (default: ``params`` with the settings' friction law);
    ``params`` the model the oracle plans on (default: the plant's). ``seeds`` one per
    episode (default: ``settings.seed`` for each, as one-at-a-time runs of the controller).
    ``timings`` (optional) receives the wall time of each control step's batched search [s].
    """
    design = params if params is not None else (plant.params if plant is not None else GraspParams())
    if plant is None:
        plant = Plant(design, ModelOptions(friction=settings.friction))  # type: ignore[arg-type]
    E = len(references)
    seeds = [settings.seed] * E if seeds is None else list(seeds)
    if len(seeds) != E:
        raise ValueError(f"run_lockstep: {len(seeds)} seeds for {E} references")
    plant_model = plant.model()
    sim = make_simulator("c", model=plant_model)
    oracle_sim = make_simulator("c", design, ModelOptions(friction=settings.friction))  # type: ignore[arg-type]
    search = BatchedCMAES(oracle_sim, design, settings, E)
    sensors = [SensorSpec().build(plant_model) for _ in range(E)]
    for sens in sensors:
        sens.reset(np.random.default_rng(0))  # as the harness's default sensor_seed
    ests = [MeasuredState(STATE_NAMES, s.channels) for s in sensors]
    p = plant.params
    X = [[equilibrium(p, theta_g=float(r(0.0)), options=plant.options).x] for r in references]
    x_hat = np.stack([est.reset(s.measure(xs[0])) for est, s, xs in zip(ests, sensors, X)])
    search.reset(np.stack([start_plan(design, xh, settings.horizon) for xh in x_hat]), seeds)
    F_G = OUTPUT["F_g"]
    U: list[list[np.ndarray]] = [[] for _ in range(E)]
    F = [[float(sim.outputs(xs[0])[F_G])] for xs in X]
    alive = np.ones(E, bool)
    survived = np.ones(E, bool)
    offsets = substep_offsets(settings.horizon)
    for k in range(steps):
        if not alive.any():
            break
        refs = np.stack([r(k * T_CONTROL + offsets) for r in references])
        t0 = time.perf_counter()
        plans = search.solve(x_hat, refs, alive)
        if timings is not None:
            timings.append(time.perf_counter() - t0)
        for e in np.flatnonzero(alive):
            u = plans[e, 0]
            x = sim.step(X[e][-1], u)
            X[e].append(x)
            U[e].append(np.clip(u, -p.V_max, p.V_max))
            F[e].append(float(sim.outputs(x)[F_G]))
            x_hat[e] = ests[e].update(sensors[e].measure(x), U[e][-1])
            if abs(F[e][-1] - p.F_ref) > force_band:
                alive[e] = survived[e] = False
    controller = {"name": FastCMAESOracle.name, "settings": asdict(settings), "design_params": design.to_dict()}
    out = []
    for e, ref in enumerate(references):
        t = np.arange(len(X[e])) * T_CONTROL
        setup = {"plant": plant.describe(), "sensors": sensors[e].describe(),
                 "estimator": ests[e].describe() if hasattr(ests[e], "describe") else {"name": ests[e].name},
                 "controller": controller | {"seed": seeds[e]}}
        out.append(Episode(t=t, X=np.array(X[e]), U=np.array(U[e]).reshape(-1, 2), F_g=np.array(F[e]),
                           theta_ref=ref(t), F_ref=p.F_ref, survived=bool(survived[e]),
                           state_names=plant_model.state_names, setup=setup))
    return out
