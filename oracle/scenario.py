"""A scenario: what a closed-loop run is made of, as one typed record.

The design model (what controllers and estimators are built on) and its friction law; the
true plant (the design's parameters, one set of one's own, a preset, or K plants drawn around
a preset); the sensors and what they measure; the estimator the controller reads. The
command line builds one from its options (``--params``, ``--plant*``, ``--sensors``,
``--observation``, ``--estimator``), ``grasp evaluate --scenario FILE`` from a TOML file
(:meth:`Scenario.from_toml`), a script or a test in Python; :meth:`Scenario.parts` checks every
part before any work and returns them built. A part that cannot run raises
:class:`ScenarioError` naming the field (``ScenarioError.field``), which the command line maps
to its option and a file to its key.

A TOML scenario (every key optional; units as :class:`model.params.GraspParams` states them)::

    friction = "sign"            # the plant's and the planners' friction law
    plant = "realistic"          # a preset; or [plant_params] for one plant of one's own
    plants = 20                  # K plants drawn around the preset …
    plant_seed = 0               # … from this seed
    plant_spread = 0.25          # × each parameter's stated uncertainty [–]
    sensors = "realistic"
    observation = "proximal"
    estimator = "ekf-adaptive"
    calibrate = true             # each plant calibrated on the bench first (oracle.bench_routine)
    start_spread = 0.1           # each episode starts holding F_ref·(1 + ε), ε ~ U(−0.1, 0.1) [–]
    [estimator_settings]         # EstimatorSpec fields
    scale_weight = 0.74
    [design]                     # GraspParams fields of the design model (default: the paper's)
    R = 8.1
    [plant_options]              # ModelOptions fields of the plant besides its friction law
    tendon_slack = true
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.estimation.calibrate import CalibrateSettings
from grasp_twin.model.estimation.estimator import ESTIMATORS, EstimatorSpec, MeasuredState
from grasp_twin.model.params import GraspParams, ParameterError
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.presets import PRESETS, records
from grasp_twin.model.realism.randomize import MAX_SPREAD_SCALE, NoPlant, PlantDistribution
from grasp_twin.model.realism.sensors import SENSOR_MODELS, SensorSpec
from grasp_twin.model.symbolic.dynamics import FrictionLaw, ModelOptions
from grasp_twin.model.symbolic.equilibrium import NoEquilibrium, equilibrium
from grasp_twin.model.symbolic.linearize import UnstableSubstep, check_substep_stable
from grasp_twin.model.task.env import OBSERVATION_CHANNELS
from grasp_twin.model.task.start import START_SPREAD_MAX

from .bench_routine import BenchRoutine

MAX_PLANTS = 1000
"""Most randomised plants a scenario draws [plants] (each is simulated on every reference)."""


class ScenarioError(ValueError):
    """A part of a scenario that cannot run; ``fields`` name it (:class:`Scenario` fields, the first the
    one to change; several where they only fail together, e.g. an estimator on what the sensors measure)."""

    def __init__(self, message: str, *fields: str) -> None:
        super().__init__(message)
        self.fields = fields


@dataclass(frozen=True)
class LoopParts:
    """A scenario's parts, built and checked: the plants, the sensors, the estimator."""

    preset: str
    """The plant preset's name (``paper`` when none was named)."""
    plants: list[Plant]
    """The true plants: one, or the K randomised ones."""
    distribution: PlantDistribution | None
    """What the K plants were drawn from, or None."""
    plant_seed: int | None
    """The seed of the K plants, else None."""
    sensors: SensorSpec
    """The sensors and the channels they measure."""
    estimator: EstimatorSpec | None
    """The estimator, or None: the controller reads the measured channels named like its states."""

    def describe(self) -> dict[str, Any]:
        """The preset, the distribution, the plant seeds and each plant's parameters, as plain data."""
        out: dict[str, Any] = {
            "preset": self.preset,
            "sensors": asdict(self.sensors),
            "estimator": asdict(self.estimator) if self.estimator is not None else None,
        }
        if self.distribution is None:
            return out | {"distribution": None, "params": self.plants[0].params.to_dict()}
        return out | {
            "distribution": self.distribution.describe(),
            "seed": self.plant_seed,
            "generators": [[self.plant_seed, k] for k in range(len(self.plants))],
            "params": [p.params.to_dict() for p in self.plants],
        }


@dataclass(frozen=True)
class Scenario:
    """Everything but the controller and the references that a closed-loop run is made of."""

    design: GraspParams = field(default_factory=GraspParams)
    """The design model's parameters: what controllers and estimators are built on."""
    friction: FrictionLaw = "sign"
    """The friction law of the plant and of the planners' models (``ModelOptions.friction``)."""
    plant_params: GraspParams | None = None
    """One true plant of one's own; None: the preset's, or the design's without a preset."""
    plant_options: dict[str, Any] = field(default_factory=dict)
    """``ModelOptions`` fields of that plant besides its friction law (with ``plant_params`` or no preset)."""
    plant: str | None = None
    """A plant preset (:data:`model.realism.presets.PRESETS`); None: none."""
    plants: int | None = None
    """K plants drawn around the preset (``paper`` if none is named); None: the one plant [plants]."""
    plant_seed: int = 0
    """Seed of the K plants: plant k is drawn from ``default_rng((seed, k))`` [–]."""
    plant_spread: float | None = None
    """Scale of every parameter's stated uncertainty for the K plants (None: 1) [–]."""
    sensors: str = "ideal"
    """The sensor model (:data:`model.realism.sensors.SENSOR_MODELS`)."""
    observation: str = "full"
    """What the sensors measure: ``full`` or ``proximal`` (the motor-side channels)."""
    estimator: str = "none"
    """The estimator (:data:`model.estimation.estimator.ESTIMATORS`), or ``none``."""
    estimator_settings: dict[str, Any] = field(default_factory=dict)
    """``EstimatorSpec`` fields of the estimator besides its name."""
    calibrate: bool = False
    """Calibrate each plant on the bench before its episodes (:mod:`oracle.bench_routine`): the controller
    and the estimator are designed on the plant's calibrated parameters, fitted from ``design``."""
    bench: dict[str, Any] = field(default_factory=dict)
    """``BenchRoutine`` fields of the calibration's bench routine (with ``calibrate``)."""
    calibration: dict[str, Any] = field(default_factory=dict)
    """``CalibrateSettings`` fields of the fit (with ``calibrate``)."""
    start_spread: float = 0.0
    """s: each episode's plant starts at rest holding F_ref·(1 + ε), ε ~ U(−s, s) drawn per reference and
    plant (:func:`model.task.start.drawn_start_force`); 0: F_ref exactly [–]."""

    def bench_routine(self):
        """The bench routine of ``bench`` (ScenarioError, field ``bench``, for a field it does not have)."""
        return _built(BenchRoutine, self.bench, "bench")

    def calibration_settings(self):
        """The fit's settings of ``calibration`` (ScenarioError, field ``calibration``)."""
        return _built(CalibrateSettings, self.calibration, "calibration")

    @classmethod
    def from_toml(cls, path: str | Path) -> Scenario:
        """The scenario of a TOML file (the module docstring's keys); ScenarioError (field ``file``) naming
        the file and the key for anything else."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ScenarioError(f"{path} is not a readable TOML scenario ({exc})", "file") from None
        known = {f.name for f in fields(cls)}
        if unknown := sorted(set(data) - known):
            raise ScenarioError(
                f"{path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}", "file"
            )
        out: dict[str, Any] = dict(data)
        try:
            for key in ("design", "plant_params"):
                if key in out:
                    out[key] = GraspParams(**out[key]) if isinstance(out[key], dict) else _refuse(path, key)
        except (ParameterError, TypeError) as exc:
            raise ScenarioError(f"{path}: {exc}", "file") from None
        for key in ("plant_options", "estimator_settings", "bench", "calibration"):
            if key in out and not isinstance(out[key], dict):
                _refuse(path, key)
        try:
            return cls(**out)
        except TypeError as exc:
            raise ScenarioError(f"{path}: {exc}", "file") from None

    def record(self) -> dict[str, Any]:
        """The scenario as plain data (what it was built from; :meth:`LoopParts.describe` has what was drawn)."""
        return {
            "design": self.design.to_dict(),
            "friction": self.friction,
            "plant_params": None if self.plant_params is None else self.plant_params.to_dict(),
            "plant_options": dict(self.plant_options),
            "plant": self.plant,
            "plants": self.plants,
            "plant_seed": self.plant_seed,
            "plant_spread": self.plant_spread,
            "sensors": self.sensors,
            "observation": self.observation,
            "estimator": self.estimator,
            "estimator_settings": dict(self.estimator_settings),
            "calibrate": self.calibrate,
            "bench": dict(self.bench),
            "calibration": dict(self.calibration),
        } | ({"start_spread": self.start_spread} if self.start_spread else {})

    def parts(self, thetas: Sequence[float]) -> LoopParts:
        """The plants, sensors and estimator, each checked before any work: every plant must hold F_ref at
        each start θ_g in ``thetas`` [rad] and be stable at the Euler substep, and the estimator must be
        buildable on the design model from the channels the sensors measure."""
        if self.plant is not None and self.plant not in PRESETS:
            raise ScenarioError(PRESETS.unknown(self.plant), "plant")
        if self.plant_params is not None and (self.plant is not None or self.plants is not None):
            raise ScenarioError(
                "give either plant_params (one plant of one's own) or a preset and plants, not both", "plant_params"
            )
        if self.plants is not None and not (isinstance(self.plants, int) and 1 <= self.plants <= MAX_PLANTS):
            raise ScenarioError(f"must be a count of plants in [1, {MAX_PLANTS}], got {self.plants!r}", "plants")
        if self.plant_spread is not None and self.plants is None:
            raise ScenarioError("scales the spreads of K drawn plants; give the plants too", "plant_spread")
        spread = self.plant_spread
        if spread is not None and not (np.isfinite(spread) and 0 <= spread <= MAX_SPREAD_SCALE):
            raise ScenarioError(
                f"must be a scale in [0, {MAX_SPREAD_SCALE:g}] [–] (× each parameter's stated "
                f"uncertainty), got {spread}",
                "plant_spread",
            )
        if self.sensors not in SENSOR_MODELS:
            raise ScenarioError(SENSOR_MODELS.unknown(self.sensors), "sensors")
        if self.observation not in OBSERVATION_CHANNELS:
            raise ScenarioError(
                f"unknown observation {self.observation!r}; choose one of {', '.join(OBSERVATION_CHANNELS)}",
                "observation",
            )
        if self.estimator != "none" and self.estimator not in ESTIMATORS:
            raise ScenarioError(ESTIMATORS.unknown(self.estimator, also=("none",)), "estimator")
        if self.estimator == "none" and self.estimator_settings:
            raise ScenarioError("the estimator none takes no settings", "estimator")
        try:
            sensors = SensorSpec(name=self.sensors, channels=OBSERVATION_CHANNELS[self.observation])
        except ValueError as exc:
            raise ScenarioError(str(exc), "sensors", "observation") from None
        if "friction" in self.plant_options:
            raise ScenarioError(
                "the plant's friction law is the scenario's friction, not a plant option", "plant_options"
            )
        try:
            options = ModelOptions(friction=self.friction, **self.plant_options)  # type: ignore[arg-type]
        except (ValueError, TypeError) as exc:
            raise ScenarioError(str(exc), "plant_options") from None
        name = self.plant or "paper"
        if self.plant_params is not None or self.plant is None:
            base = Plant(self.plant_params or self.design, options)
        else:
            params, structure = records(name)
            base = Plant(params, replace(structure, friction=self.friction, **self.plant_options))
        distribution, plants = None, [base]
        if self.plants is not None:
            try:
                distribution = PlantDistribution(name, spread_scale=1.0 if spread is None else spread)
                plants = [Plant(p.params, base.options) for p in distribution.samples(self.plant_seed, self.plants)]
            except (NoPlant, ValueError) as exc:
                raise ScenarioError(str(exc), "plants") from None
        for k, plant in enumerate(plants):
            if plant.params != self.design:
                where = "plant_params" if self.plant_params is not None else ("plants" if distribution else "plant")
                try:
                    check_plant(plant.params, thetas)
                except ScenarioError as exc:
                    raise ScenarioError(f"{f'plant {k}: ' if distribution else ''}{exc}", where) from None
        if (
            isinstance(self.start_spread, bool)
            or not isinstance(self.start_spread, (int, float))
            or not (0.0 <= self.start_spread <= START_SPREAD_MAX)
        ):
            raise ScenarioError(f"must be in [0, {START_SPREAD_MAX}] [–], got {self.start_spread!r}", "start_spread")
        if not isinstance(self.calibrate, bool):
            raise ScenarioError(f"must be true or false, got {self.calibrate!r}", "calibrate")
        if (self.bench or self.calibration) and not self.calibrate:
            raise ScenarioError("bench and calibration settings take calibrate = true", "calibrate")
        self.bench_routine(), self.calibration_settings()  # refused here, before any work
        est = self._estimator(sensors, plants[0])
        return LoopParts(name, plants, distribution, self.plant_seed if distribution else None, sensors, est)

    def _estimator(self, sensors: SensorSpec, plant: Plant) -> EstimatorSpec | None:
        """The estimator, built once on the design model from the sensors' channels (a check: an estimator
        that cannot run on them is refused here, not at the first step)."""
        settings = dict(self.estimator_settings)
        if self.estimator == "ekf-adaptive" and self.plant is not None:
            settings.setdefault("structure", self.plant)  # the adaptive EKF runs on the preset's structure
        try:
            spec = None if self.estimator == "none" else EstimatorSpec(self.estimator, **settings)
        except (ValueError, TypeError) as exc:
            raise ScenarioError(str(exc), "estimator") from None
        built = sensors.build(plant.model())
        design_model = Plant(self.design, ModelOptions(friction=self.friction)).model()  # type: ignore[arg-type]
        try:
            if spec is None:
                MeasuredState(design_model.state_names, built.channels)
            else:
                spec.build(design_model, built)
        except ValueError as exc:
            model_based = [e for e in ESTIMATORS if e != "measured"]
            hint = f"; choose a model-based one ({', '.join(model_based)})" if model_based else " (none exists yet)"
            raise ScenarioError(f"{exc}{hint}", "observation", "estimator") from None
        return spec


def check_plant(params: GraspParams, thetas: Sequence[float]) -> None:
    """Refuse a parameter set whose episodes cannot start or whose plant cannot be simulated (ScenarioError,
    field ``plant``): every start θ_g in ``thetas`` [rad] must have a holding equilibrium within V_max,
    and the 2 µs explicit-Euler substep must be stable on the linearised model (every eigenvalue λ of A
    with |1 + λ·Δt| ≤ 1, or the simulation diverges within a few substeps)."""
    starts = [float(t) for t in thetas] or [0.0]
    for theta in dict.fromkeys(starts):
        try:
            equilibrium(params, theta_g=theta)
        except NoEquilibrium as exc:
            raise ScenarioError(str(exc), "plant") from None
    try:
        check_substep_stable(params, theta_g=starts[-1])
    except UnstableSubstep as exc:
        raise ScenarioError(str(exc), "plant") from None


def check_trained_estimator(
    spec: Any, design: GraspParams, plant: Plant, sensors: SensorSpec, estimator, calibrated: bool = False
) -> None:
    """Refuse (ValueError) a controller ``spec`` bound to the estimator it was trained on (one with
    ``check_estimator``: the residual) when the loop gives it another ``estimator`` (an
    ``EstimatorSpec``, or None for the measured state) on ``plant`` through ``sensors``, or designs it
    otherwise than its training did (``calibrated``: on each plant's bench calibration)."""
    from .registry import _classes, make_controller  # noqa: PLC0415 (the registry loads every oracle)

    if not hasattr(_classes(spec.name)[1], "check_estimator"):
        return
    built = (estimator or EstimatorSpec()).build(Plant(design).model(), sensors.build(plant.model()))
    controller = make_controller(spec, design)
    controller.check_calibration(calibrated)  # type: ignore[attr-defined]  # the residual's, with check_estimator
    controller.check_estimator(built)  # type: ignore[attr-defined]  # the class has it (above)


def _built(cls: type, values: dict[str, Any], key: str) -> Any:
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{cls.__name__}: {exc}", key) from None


def _refuse(path: Path, key: str) -> Any:
    raise ScenarioError(f"{path}: {key} must be a table of fields", "file")


__all__ = ["MAX_PLANTS", "LoopParts", "Scenario", "ScenarioError", "check_plant"]
