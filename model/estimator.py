"""Estimators: what a state-feedback controller is given instead of the plant's state.

An estimator maps the sensors' measurements (and the voltages it applied) to a state of
the *controller's* model, in that model's state order. The plant may have other states
(an added sensor filter) or other parameters; the estimate is all the controller sees.

:class:`MeasuredState` is the estimator of full-state sensing: every state of the
controller's model is read from the measured channel of the same name. It refuses
sensors that do not measure them (proximal-only sensing needs a model-based estimator).
:class:`model.ekf.EKF` is that estimator: an extended Kalman filter on the controller's
model. :class:`EstimatorSpec` is the picklable description of either, built per run for
the controller's model and the sensors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, get_args, get_type_hints

import numpy as np

from .dynamics import GraspModel
from .sensors import IdealSensors, Measurement, NoiseModel
from .settings import setting, validate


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


@dataclass(frozen=True)
class EstimatorSpec:
    """Which estimator, with its settings: a picklable description, built per run
    (``build(design_model, sensors)``) for the controller's model and the sensors' channels."""

    name: Literal["measured", "ekf"] = "measured"
    """"measured": the measured channels named like the states (full-state sensing);
    "ekf": the extended Kalman filter of :mod:`model.ekf` (any channels, proximal-only included)."""
    prediction: Literal["plant", "linear"] = "plant"
    """EKF: the mean's prediction, "plant" (the exact C step of the design model) or
    "linear" (the step of the smoothed model linearised at the estimate)."""
    smoothing: float = setting(1.0, "rad/s", min=0.0)
    """EKF: ε of the tanh friction of the Jacobians, τ_c·tanh(ω/ε) [rad/s]. Chosen on LQR runs
    (nominal plant, realistic proximal sensors, references 1000–1009, 1 s): 1 rad/s halved the
    mean jaw-angle error of 0.1 rad/s; 0.01 doubled it."""
    torque_noise_jaw: float = setting(3e-4, "N·m", min=0.0)
    """EKF: standard deviation of an unmodelled torque on the jaw, held over a step [N·m]
    (a tenth of its Coulomb torque τ_c,g = 3e-3 N·m)."""
    torque_noise_motor: float = setting(5e-4, "N·m", min=0.0)
    """EKF: the same on each motor [N·m] (its Coulomb torque τ_c,m = 5e-4 N·m, whose direction
    the estimate cannot know near a reversal; a tenth of it gave twice the jaw-angle error)."""
    voltage_noise: float = setting(0.05, "V", min=0.0, min_inclusive=True)
    """EKF: standard deviation of a voltage error on each motor, held over a step [V]."""
    initial_theta_g_std: float = setting(0.03, "rad", min=0.0)
    """EKF: standard deviation of the starting jaw angle [rad]; the jaw's Coulomb friction
    lets it rest anywhere in a band of ±τ_c,g/(2·k_w·r_p²) ≈ ±0.033 rad at the defaults."""

    def __post_init__(self) -> None:
        validate(self)

    def build(self, design_model: GraspModel, sensors: IdealSensors) -> "Estimator":
        """The estimator for a controller designed on ``design_model`` reading ``sensors``
        (a built sensor model: its channels and, for the EKF, its noise model)."""
        state_names = design_model.state_names
        if self.name == "measured":
            return MeasuredState(state_names, sensors.channels)
        from .ekf import EKF

        noise = sensors.noise_model() if hasattr(sensors, "noise_model") else NoiseModel(
            {c: 0.0 for c in sensors.channels}, 0, ())
        return EKF(design_model, sensors.channels, noise, smoothing=self.smoothing, prediction=self.prediction,
                   torque_noise_jaw=self.torque_noise_jaw, torque_noise_motor=self.torque_noise_motor,
                   voltage_noise=self.voltage_noise, initial_theta_g_std=self.initial_theta_g_std)


#: Estimator names, the command line's ``--estimator`` choices (besides "none": the harness default).
ESTIMATORS: tuple[str, ...] = get_args(get_type_hints(EstimatorSpec)["name"])


__all__ = ["ESTIMATORS", "Estimator", "MeasuredState", "EstimatorSpec"]
