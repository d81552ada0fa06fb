"""One control step of the closed loop: the stepping core of the env and of the harness.

At the control instant t_k the plant is in x_k, the sensors have given y_k and the estimator
x̂_k (none in the env: its agent reads the measurement). :meth:`Loop.step` applies the voltages
chosen from them (by a controller, or the env's agent) over [t_k, t_{k+1}]:

1. saturated at ±V_max, the actuator's clip (the model saturates the same way: the record
   holds what the plant received);
2. the plant integrated over the step (the simulator's 500 substeps of 2 µs); a state beyond
   its physical bound (:class:`model.sim.simulate.SimulationDiverged`) ends the episode with the
   state left at x_k;
3. the end checks on the true plant at t_{k+1}: |F_g − F_ref| > ``force_band`` (the grasp
   lost) and |θ_g| > ``jaw_limit`` (the jaw at its mechanical stop);
4. the sensors sampled, y_{k+1}, and the estimator updated with y_{k+1} and the applied voltages.

:class:`model.task.env.GraspForceEnv` and :class:`oracle.harness.EpisodeRun` call it for every
control step, so what a learner trains on and what an evaluation measures are the same steps
(``tests/test_loop.py`` holds their trajectories equal, bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from ..names import OUTPUT
from ..realism.sensors import Measurement, Sensors
from ..sim.simulate import SimulationDiverged, Simulator

FORCE_BAND = 2.5
"""|F_g − F_ref| beyond which the grasp is lost and the episode ends [N]."""
JAW_LIMIT = 1.5
"""|θ_g| beyond which the jaw is at its mechanical stop and the episode ends [rad] (the
references stay within ±0.45 rad; the simulator's own bound, where it raises, is 3.2 rad)."""

End = Literal["force", "jaw", "diverged"]
"""Why an episode ended: the grasp lost, the jaw at its stop, or the plant's state out of its bounds."""


class StateEstimator(Protocol):
    """What the loop needs of an estimator (:mod:`model.estimation.estimator`)."""

    def reset(self, y0: Measurement) -> np.ndarray: ...

    def update(self, y: Measurement, u_applied: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Step:
    """The record of one control step, from t_k to t_{k+1}."""

    k: int
    """Index of the instant the step ends at, k + 1 [control steps]."""
    x: np.ndarray
    """True state at t_{k+1} (x_k where the plant diverged) [SI units]."""
    u: np.ndarray
    """Voltages applied over the step, saturated at ±V_max [V]."""
    F_g: float
    """True grasp force at t_{k+1} [N]."""
    y: Measurement
    """The sensors' sample at t_{k+1}."""
    x_hat: np.ndarray | None
    """The estimator's state at t_{k+1}; None without an estimator."""
    end: End | None
    """Why the episode ended at this step; None while it goes on."""
    diverged: SimulationDiverged | None = None
    """The simulator's error where ``end`` is "diverged"."""


class Loop:
    """The plant, its sensors and (optionally) an estimator, from the state ``x0`` at t_0, advanced
    one control step at a time by :meth:`step` (module docstring). ``F_ref`` and ``V_max`` are the
    true plant's [N, V]; ``y`` and ``x_hat`` are the latest sample and estimate."""

    def __init__(
        self,
        sim: Simulator,
        sensors: Sensors,
        x0: np.ndarray,
        F_ref: float,
        V_max: float,
        estimator: StateEstimator | None = None,
        force_band: float = FORCE_BAND,
        jaw_limit: float = JAW_LIMIT,
    ) -> None:
        self.sim, self.sensors, self.estimator = sim, sensors, estimator
        self.F_ref, self.V_max, self.force_band, self.jaw_limit = F_ref, V_max, force_band, jaw_limit
        self._theta_g = sim.model.index("theta_g")
        self.x = np.asarray(x0, dtype=float)
        self.F_g = self.force(self.x)
        self.y = sensors.measure(self.x)
        self.x_hat = estimator.reset(self.y) if estimator is not None else None
        self.k = 0
        self.end: End | None = None

    def force(self, x: np.ndarray) -> float:
        """The true grasp force F_g at the state x [N]."""
        return float(self.sim.outputs(x)[OUTPUT["F_g"]])

    def step(self, u: np.ndarray) -> Step:
        """Apply the voltages u [V] (finite, shape (2,): the callers check, with their own messages)
        for one control step; returns its record."""
        if self.end is not None:
            raise RuntimeError(f"the episode has ended ({self.end}): start a new one")
        applied = np.clip(u, -self.V_max, self.V_max)
        try:
            x = self.sim.step(self.x, u)  # the model saturates as the clip above does
        except SimulationDiverged as exc:  # the state at t_k stays; the episode ends here
            self.end = "diverged"
            return Step(self.k + 1, self.x, applied, self.F_g, self.y, self.x_hat, "diverged", exc)
        self.x, self.k = x, self.k + 1
        self.F_g = self.force(x)
        if abs(self.F_g - self.F_ref) > self.force_band:
            self.end = "force"
        elif abs(x[self._theta_g]) > self.jaw_limit:
            self.end = "jaw"
        self.y = self.sensors.measure(x)
        if self.estimator is not None:
            self.x_hat = self.estimator.update(self.y, applied)
        return Step(self.k, x, applied, self.F_g, self.y, self.x_hat, self.end)
