"""Estimators: what a state-feedback controller is given instead of the plant's state.

An estimator maps the sensors' measurements (and the voltages it applied) to a state of
the *controller's* model, in that model's state order. The plant may have other states
(an added sensor filter) or other parameters; the estimate is all the controller sees.

:class:`MeasuredState` is the estimator of full-state sensing: every state of the
controller's model is read from the measured channel of the same name. It refuses
sensors that do not measure them (proximal-only sensing needs a model-based estimator).
:class:`model.estimation.ekf.EKF` is that estimator: an extended Kalman filter on the controller's
model. :class:`EstimatorSpec` is the picklable description of either, built per run for
the controller's model and the sensors, by its entry in :data:`ESTIMATORS`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal, Protocol

import numpy as np

from ..params import GraspParams
from ..realism.sensors import IdealSensors, Measurement, NoiseModel
from ..registry import Entry, Registry
from ..settings import SettingError, setting, validate
from ..symbolic.dynamics import GraspModel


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
            raise ValueError(
                f"the controller's model has the state(s) {', '.join(missing)}, which the sensors do "
                f"not measure (measured: {', '.join(channels)}); a model-based estimator is needed"
            )
        self.state_names = tuple(state_names)
        self.channels = tuple(channels)
        self._rows = np.array([self.channels.index(n) for n in self.state_names])

    def _read(self, y: Measurement) -> np.ndarray:
        if y.names != self.channels:
            raise ValueError(
                f"measurement channels {y.names} differ from the ones the estimator was built for {self.channels}"
            )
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

    name: str = "measured"
    """An entry of :data:`ESTIMATORS`: "measured", the measured channels named like the states
    (full-state sensing); "ekf", the extended Kalman filter of :mod:`model.estimation.ekf` (any channels,
    proximal-only included); "ekf-adaptive", that filter augmented with the tendon-stiffness scale
    ln s, giving the controller the state of its model that has the estimated tensions
    (:mod:`model.estimation.ekf_adaptive`)."""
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

    stiffness_noise: float = setting(0.05, "1/√s", min=0.0, min_inclusive=True)
    """ekf-adaptive: standard deviation σ_λ of the random walk of λ = ln s per √second
    [1/√s] (E[Δλ²] = σ_λ²·T_c a step); 0 holds s constant once learnt. On the runs of
    ``initial_stiffness_std`` (start σ 0.01) 0.02, 0.05 and 0.1 gave 6.7, 6.5 and 7.3 % mean
    force error, the last losing 5 of 25 grasps."""
    initial_stiffness_std: float = setting(0.01, "–", min=0.0)
    """ekf-adaptive: standard deviation of ln s at the start [–]. Small, so that ŝ moves at the
    random walk's pace: chosen on LQR runs (realistic preset, 5 plants of plant seed 1 at a
    quarter spread, references 0–4, 1 s, proximal realistic sensors): with 0.08 or 0.2 the
    start's transient, which the filter's model (no friction node) gets wrong, swung ŝ by
    ~20 % in 10 ms and grasps were lost on one plant; with 0.01 none of the 25. On the paper's plant with
    k_w × 0.85 it still converges in ~30 ms."""
    scale_weight: float = setting(1.0, "–", min=0.0, min_inclusive=True, max=1.0)
    """ekf-adaptive: the controller is given the tensions at ŝ^w [–]: 1 the filter's estimate;
    below 1 its Bayesian combination with the nominal model, for plants whose current-to-
    tension gain is as uncertain as their stiffness (:mod:`model.estimation.ekf_adaptive`)."""
    structure: str = "design"
    """ekf-adaptive: the structure the filter runs on: "design" (the controller's model) or a
    plant preset's name (:data:`model.realism.presets.PRESETS`): the design parameters with the
    preset's realism parameters and its structural options, friction nodes left out (their
    states cannot be mapped to the controller's model)."""

    def __post_init__(self) -> None:
        validate(self)
        if self.name not in ESTIMATORS:
            raise SettingError(f"EstimatorSpec.name: {ESTIMATORS.unknown(self.name)}")
        if self.structure != "design":
            from ..realism.presets import PRESETS  # noqa: PLC0415 (presets → plant → the C kernels: where a preset is named)

            if self.structure not in PRESETS:
                raise ValueError(
                    f"EstimatorSpec.structure must be 'design' or a plant preset "
                    f"({', '.join(PRESETS)}), got {self.structure!r}"
                )

    def filter_model(self, design_model: GraspModel) -> GraspModel:
        """The model the adaptive filter runs on, by ``structure`` (the friction nodes left out)."""
        if self.structure == "design":
            return design_model

        from ..realism.presets import records  # noqa: PLC0415 (as above)

        params, options = records(self.structure)
        paper = GraspParams()  # the preset's realism parameters: where it departs from the paper's record
        realism = {f: getattr(params, f) for f in paper.to_dict() if getattr(params, f) != getattr(paper, f)}
        return GraspModel(
            design_model.params.replace(**realism),
            replace(options, tendon_friction=False, friction=design_model.options.friction),
        )

    def build(self, design_model: GraspModel, sensors: IdealSensors) -> Estimator:
        """The estimator for a controller designed on ``design_model`` reading ``sensors``
        (a built sensor model: its channels and, for the EKF, its noise model)."""
        return ESTIMATORS.entry(self.name).load_factory()(self, design_model, sensors)

    def filter_settings(self) -> dict:
        """The settings both Kalman filters take."""
        return dict(
            smoothing=self.smoothing,
            torque_noise_jaw=self.torque_noise_jaw,
            torque_noise_motor=self.torque_noise_motor,
            voltage_noise=self.voltage_noise,
            initial_theta_g_std=self.initial_theta_g_std,
        )


def _noise(sensors: IdealSensors) -> NoiseModel:
    return (
        sensors.noise_model()
        if hasattr(sensors, "noise_model")
        else NoiseModel(dict.fromkeys(sensors.channels, 0.0), 0, ())
    )


def _measured(spec: EstimatorSpec, design_model: GraspModel, sensors: IdealSensors) -> Estimator:
    return MeasuredState(design_model.state_names, sensors.channels)


def _ekf(spec: EstimatorSpec, design_model: GraspModel, sensors: IdealSensors) -> Estimator:
    from .ekf import EKF  # noqa: PLC0415 (the filters load the simulators: only where one is built)

    return EKF(design_model, sensors.channels, _noise(sensors), prediction=spec.prediction, **spec.filter_settings())  # type: ignore[arg-type]


def _ekf_adaptive(spec: EstimatorSpec, design_model: GraspModel, sensors: IdealSensors) -> Estimator:
    from .ekf_adaptive import AdaptiveEKF  # noqa: PLC0415 (as above)

    return AdaptiveEKF(
        spec.filter_model(design_model),
        design_model,
        sensors.channels,
        _noise(sensors),
        stiffness_noise=spec.stiffness_noise,
        scale_weight=spec.scale_weight,
        initial_stiffness_std=spec.initial_stiffness_std,
        **spec.filter_settings(),
    )  # type: ignore[arg-type]


ESTIMATORS = Registry(
    "estimator",
    [
        Entry(
            "measured",
            _measured,
            "the measured channels named like the controller's states, for full-state sensing",
            EstimatorSpec,
        ),
        Entry(
            "ekf",
            _ekf,
            "extended Kalman filter on the controller's model, any channels, proximal-only included",
            EstimatorSpec,
        ),
        Entry(
            "ekf-adaptive",
            _ekf_adaptive,
            "the EKF with the tendon-stiffness scale ln s, giving estimated tensions",
            EstimatorSpec,
        ),
    ],
)
"""Estimator name → entry, whose factory is called ``(spec, design_model, sensors)``: the command
line's ``--estimator`` choices (besides "none": the harness default)."""


__all__ = ["ESTIMATORS", "Estimator", "EstimatorSpec", "MeasuredState"]
