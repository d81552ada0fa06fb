"""The closed-loop harness every controller runs in.

A controller is anything with ``reset(reference, x0)`` and ``act(x, k) -> [V_1, V_2]``:
``x`` is the plant state at t_k = k·T_c (the controller picks what it measures from it),
the voltages are held from t_k to t_{k+1}. The harness runs it on the reference plant (the
C backend: 500 Euler substeps of 2 µs per 1 ms step) from the equilibrium at the
reference's start, stops when the grasp is lost (|F_g − F_ref| > band), and times the
controller's own compute for each step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from grasp_twin.model.episode import Episode
from grasp_twin.model.dynamics import T_CONTROL, ModelOptions
from grasp_twin.model.equilibrium import equilibrium
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.simulate import Simulator, make_simulator


class Controller(Protocol):
    name: str

    def reset(self, reference: Reference, x0: np.ndarray) -> None: ...

    def act(self, x: np.ndarray, k: int) -> np.ndarray: ...


@dataclass(frozen=True)
class ClosedLoopResult:
    episode: Episode
    """States, voltages, F_g and θ_ref at every control instant."""
    compute_s: np.ndarray
    """Wall-clock time of each ``act`` call [s]."""

    def compute_stats(self) -> dict[str, float]:
        """Median and 99th percentile of the controller's compute per step [s]."""
        return {"compute_median_s": float(np.median(self.compute_s)),
                "compute_p99_s": float(np.percentile(self.compute_s, 99))}

    def summary(self) -> dict:
        return self.episode.metrics().to_dict() | self.compute_stats()


def run_closed_loop(controller: Controller, reference: Reference, steps: int, params: GraspParams | None = None,
                    friction: str = "sign", force_band: float = 2.5, sim: Simulator | None = None) -> ClosedLoopResult:
    """Run ``controller`` for ``steps`` control steps on the reference plant."""
    p = params if params is not None else GraspParams()
    if sim is None:
        sim = make_simulator("c", p, ModelOptions(friction=friction))  # type: ignore[arg-type]
    x = equilibrium(p, theta_g=float(reference(0.0))).x
    controller.reset(reference, x.copy())
    X, U, F, dts = [x], [], [float(sim.outputs(x)[2])], []
    survived = True
    for k in range(steps):
        t0 = time.perf_counter()
        u = np.asarray(controller.act(x.copy(), k), dtype=float)
        dts.append(time.perf_counter() - t0)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"controller {controller.name!r} returned {u!r} at step {k}; need 2 finite voltages [V]")
        x = sim.step(x, u)
        X.append(x)
        U.append(np.clip(u, -p.V_max, p.V_max))  # logged as applied; the model saturates the same way
        F.append(float(sim.outputs(x)[2]))
        if abs(F[-1] - p.F_ref) > force_band:
            survived = False
            break
    t = np.arange(len(X)) * T_CONTROL
    ep = Episode(t=t, X=np.array(X), U=np.array(U), F_g=np.array(F), theta_ref=reference(t), F_ref=p.F_ref,
                 survived=survived)
    return ClosedLoopResult(ep, np.array(dts))


class HoldController:
    """Open loop: the holding voltages of the starting equilibrium, forever."""

    name = "hold"

    def __init__(self, params: GraspParams) -> None:
        self.params = params
        self._u = np.zeros(2)

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        self._u = equilibrium(self.params, theta_g=float(x0[4])).u

    def act(self, x: np.ndarray, k: int) -> np.ndarray:
        return self._u
