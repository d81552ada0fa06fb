"""Estimators: what a state-feedback controller is given instead of the plant's state.

An estimator maps the sensors' measurements (and the voltages it applied) to a state of
the *controller's* model, in that model's state order. The plant may have other states
(an added sensor filter) or other parameters; the estimate is all the controller sees.

:class:`MeasuredState` is the estimator of full-state sensing: every state of the
controller's model is read from the measured channel of the same name. It refuses
sensors that do not measure them (proximal-only sensing needs a model-based estimator,
the EKF/MHE of the sensorless work).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .dynamics import GraspModel
from .sensors import Measurement


class Estimator(Protocol):
    name: str

    def reset(self, y0: Measurement) -> np.ndarray: ...

    def update(self, y: Measurement, u_applied: np.ndarray) -> np.ndarray: ...


class MeasuredState:
    """x̂ = the measured channels named like the controller model's states."""

    name = "measured-state"

    def __init__(self, state_names: tuple[str, ...], channels: tuple[str, ...]) -> None:
        """``state_names``: the controller model's states (``GraspModel.state_names``)."""
        missing = [n for n in state_names if n not in channels]
        if missing:
            raise ValueError(f"the controller's model has the state(s) {', '.join(missing)}, which the sensors do "
                             f"not measure (measured: {', '.join(channels)}); a model-based estimator is needed")
        self.state_names = tuple(state_names)
        self.channels = tuple(channels)
        self._rows = np.array([self.channels.index(n) for n in self.state_names])

    def _read(self, y: Measurement) -> np.ndarray:
        if y.names != self.channels:
            raise ValueError(f"measurement channels {y.names} differ from the ones the estimator was built for "
                             f"{self.channels}")
        return y.values[self._rows].copy()

    def reset(self, y0: Measurement) -> np.ndarray:
        return self._read(y0)

    def update(self, y: Measurement, u_applied: np.ndarray) -> np.ndarray:
        return self._read(y)

    def describe(self) -> dict:
        return {"name": self.name, "states": list(self.state_names)}


EstimatorBuilder = Callable[..., Estimator]
"""``builder(model, channels, **settings)``: an estimator of ``model``'s states (the controller's
model) from the measured ``channels``."""

ESTIMATORS: dict[str, EstimatorBuilder] = {
    "measured": lambda model, channels: MeasuredState(model.state_names, channels),
}
"""Estimators by name; the command line's ``--estimator`` choices are these (and "none")."""


@dataclass(frozen=True)
class EstimatorSpec:
    """Which estimator, by name and settings: a picklable description, built per episode."""

    name: str = "measured"
    """A key of :data:`ESTIMATORS`."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Keyword settings of its builder."""

    def __post_init__(self) -> None:
        if self.name not in ESTIMATORS:
            raise ValueError(f"unknown estimator {self.name!r}; known: {', '.join(ESTIMATORS)}")

    def build(self, model: GraspModel, channels: tuple[str, ...]) -> Estimator:
        """The estimator of ``model``'s states (the controller's model) from the sensors' ``channels``."""
        return ESTIMATORS[self.name](model, tuple(channels), **self.settings)


__all__ = ["ESTIMATORS", "Estimator", "EstimatorBuilder", "EstimatorSpec", "MeasuredState"]
