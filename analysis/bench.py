"""Speed of the simulator backends, as ratios against Numba measured in the same run.

Every figure is the median over repeats of one control step (500 substeps) on the same
voltage sequence from the equilibrium. "single" is one Python call per control step (as
an environment steps); "rollout" is the kernel's own loop over control steps, which
shows the kernel without the call; "batch" is one call for many trajectories, reported
per trajectory; "c_batch_plants" is the same batch with a plant per trajectory (64
parameter sets, R and k_v spread by ±5 %). The kernels take the plant as data (its
coefficient vector, :mod:`model.symbolic.coefficients`), the Numba baseline too.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from grasp_twin.model.sim.build import c_flags
from grasp_twin.model.sim.simulate import make_simulator
from grasp_twin.model.sim.toolchain import describe
from grasp_twin.model.symbolic.dynamics import SUBSTEPS, GraspModel, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium


def _median_time(fn: Callable[[], object], per: int, repeats: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) / per)
    return float(np.median(times))


def bench_sim(
    steps: int = 1000,
    batch: int = 64,
    repeats: int = 15,
    friction: str = "sign",
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Per-step times [µs] of each backend and their ratios to Numba (higher is faster)."""
    model = GraspModel(options=ModelOptions(friction=friction))  # type: ignore[arg-type]
    sims = {b: make_simulator(b, model=model) for b in ("numba", "c", "casadi")}
    eq = equilibrium(model.params)
    rng = np.random.default_rng(0)
    U = eq.u + rng.normal(0.0, 1.0, (steps, 2))
    X0 = eq.x + np.zeros((batch, model.nx))
    UB = eq.u + rng.normal(0.0, 1.0, (batch, 2))
    per: dict[str, float] = {}

    # The kernels take the plant as data (the coefficient vector, or the model for casadi).
    def single(sim):
        def run(c=sim._current):
            x = eq.x
            for k in range(steps):
                x = sim._step(x, U[k], c)

        return run

    for name in ("numba", "c"):
        if progress:
            progress(name)
        sim = sims[name]
        per[name] = _median_time(single(sim), steps, repeats)
        per[f"{name}_rollout"] = _median_time(lambda s=sim: s._rollout(eq.x, U, s._current), steps, repeats)
        per[f"{name}_batch"] = _median_time(lambda s=sim: s._step_batch(X0, UB, s._current), batch, repeats)
    if progress:
        progress("casadi")
    n_vm = max(steps // 20, 10)
    sim = sims["casadi"]
    per["casadi"] = _median_time(lambda: sim._rollout(eq.x, U[:n_vm], sim._current), n_vm, max(repeats // 5, 3))
    per["c_batch"] = per.pop("c_batch")
    plants = sims["c"].plants(
        [
            model.params.replace(
                R=model.params.R * (0.95 + 0.1 * j / batch), k_v=model.params.k_v * (1.05 - 0.1 * j / batch)
            )
            for j in range(batch)
        ]
    )
    per["c_batch_plants"] = _median_time(lambda: sims["c"]._step_batch(X0, UB, plants.coefficients), batch, repeats)
    us = {k: v * 1e6 for k, v in per.items()}
    base = us["numba"]
    return {
        "per_step_us": us,
        "ratio_vs_numba": {k: base / v for k, v in us.items() if k != "numba"},
        "ns_per_substep": {k: v * 1e3 / SUBSTEPS for k, v in us.items()},
        "settings": {"steps": steps, "batch": batch, "repeats": repeats, "friction": friction, "statistic": "median"},
        "c_build": describe(c_flags()),
    }
