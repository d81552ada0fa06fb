"""Sensors: the stage between the plant and every controller.

The plant's state is never handed to a controller; the harness and the environment give
it what the sensors measure, y = h(x) (:attr:`GraspModel.measure`, channels by name in
:data:`model.names.MEASUREMENTS`), through an estimator where the controller needs a state
(:mod:`model.estimator`). A sensor model owns its random generator (seeded at reset), as
Gymnasium's functional envs keep ``observation(state, rng, params)`` apart from
``transition``. Here there are ideal sensors; quantisation, noise and delay come with the
sensorless work as further models of the same interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from .dynamics import GraspModel
from .names import MEASUREMENT_NAMES, PROXIMAL_MEASUREMENTS

ChannelSet = Literal["all", "proximal"]


@dataclass(frozen=True)
class Measurement:
    """One sample of the sensors: values of named channels (units of :data:`model.names.MEASUREMENTS`)."""

    values: np.ndarray
    """Measured values, in the order of ``names``."""
    names: tuple[str, ...]
    """Channel names."""

    def __getitem__(self, name: str) -> float:
        try:
            return float(self.values[self.names.index(name)])
        except ValueError:
            raise KeyError(f"channel {name!r} is not measured; measured: {', '.join(self.names)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def as_dict(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.values)}


class Sensors(Protocol):
    name: str
    channels: tuple[str, ...]

    def reset(self, rng: np.random.Generator) -> None: ...

    def measure(self, x: np.ndarray) -> Measurement: ...


def channels_of(which: ChannelSet | tuple[str, ...]) -> tuple[str, ...]:
    """The channel names of a named set ("all", "proximal") or of an explicit tuple, checked."""
    if which == "all":
        return MEASUREMENT_NAMES
    if which == "proximal":
        return PROXIMAL_MEASUREMENTS
    if isinstance(which, str):
        raise ValueError(f"channels must be 'all', 'proximal' or a tuple of channel names, got {which!r}")
    unknown = [c for c in which if c not in MEASUREMENT_NAMES]
    if unknown or not which:
        raise ValueError(f"unknown measurement channel(s) {unknown}; channels are {', '.join(MEASUREMENT_NAMES)}")
    return tuple(which)


class IdealSensors:
    """y = h(x) exactly, at the control instant, for the chosen channels."""

    name = "ideal"

    def __init__(self, model: GraspModel, channels: ChannelSet | tuple[str, ...] = "all") -> None:
        self.channels = channels_of(channels)
        rows = [model.measurement_index(c) for c in self.channels]
        self._C = None if model.measure_matrix is None else np.ascontiguousarray(model.measure_matrix[rows])
        self._rows = rows
        self._h = model.measure
        self.nx = model.nx

    def reset(self, rng: np.random.Generator) -> None:
        """Ideal sensors draw nothing; the generator is the interface's."""

    def measure(self, x: np.ndarray) -> Measurement:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.nx,):
            raise ValueError(f"the sensors measure a plant of {self.nx} states, got a state of shape {x.shape}")
        y = self._C @ x if self._C is not None else np.asarray(self._h(x), dtype=float).ravel()[self._rows]
        return Measurement(y, self.channels)

    def describe(self) -> dict:
        return {"name": self.name, "channels": list(self.channels)}


@dataclass(frozen=True)
class SensorSpec:
    """Which sensor model and which channels: a picklable description, built per plant."""

    name: Literal["ideal"] = "ideal"
    """Sensor model: "ideal" (y = h(x) exactly)."""
    channels: ChannelSet = "all"
    """Measured channels: "all" (proximal and distal) or "proximal" (motor side only)."""

    def __post_init__(self) -> None:
        if self.name != "ideal":
            raise ValueError(f"sensor model must be 'ideal', got {self.name!r}")
        channels_of(self.channels)

    def build(self, plant_model: GraspModel) -> IdealSensors:
        return IdealSensors(plant_model, self.channels)


__all__ = ["Measurement", "Sensors", "IdealSensors", "SensorSpec", "channels_of"]
