"""Sensors: the stage between the plant and every controller.

The plant's state is never handed to a controller; the harness and the environment give
it what the sensors measure, y = h(x) (:attr:`GraspModel.measure`, channels by name in
:data:`model.names.MEASUREMENTS`), through an estimator where the controller needs a state
(:mod:`model.estimation.estimator`). A sensor model owns its random generator (seeded at reset), as
Gymnasium's functional envs keep ``observation(state, rng, params)`` apart from
``transition``.

Two sensor models (:data:`SENSOR_MODELS`, described by :class:`SensorSpec`), figures of the
dVRK Classic controller (realism reference §4):

| effect | ``ideal`` | ``realistic`` |
|---|---|---|
| encoder: angle rounded to a count, Δ = 2π/counts [rad] | exact | 4000 counts per motor turn (Δ = 1.571e-3 rad) |
| motor velocity | exact ω | quantised angle difference over the 1 ms sample, (θ_q,k − θ_q,k−1)/T_c |
| current: I + n, n ~ N(0, σ²), rounded to the ADC's LSB | exact | σ = 1.2 mA rms, LSB = 12.5 A/2¹⁶ = 0.19 mA |
| delay | none | one sample (the value measured at t_{k−1} is read at t_k) |
| distal channels θ_g, ω_g, F_g (``channels="all"``) | exact | exact, delayed like every channel |

The velocity is the angle difference, as a drive without a velocity sensor computes it:
its resolution is one count per sample, Δ/T_c = 1.571 rad/s, i.e. a motor velocity is
known to ±0.8 rad/s per sample (the references move the motors at up to ~20 rad/s); it
carries no information the angles do not, so an estimator should not count it twice
(:meth:`SampledSensors.noise_model`). ``velocity="ideal"`` keeps the exact ω instead.

Distal channels: a real instrument has no sensor at the jaw, so the sensorless setting is
``channels="proximal"``; where a study asks for them (``"all"``, a lab instrument with a
load cell and a jaw encoder) they are exact but sampled and delayed like the rest:
quantisation and noise model what the motor side sees, which is what matters here.

Each call of ``measure`` is one sample (one control period): call it once per control step,
after ``reset``. Before the first sample the plant is taken to have rested where it is (the
delay line and the previous encoder angle are filled with the first sample).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal, NamedTuple, Protocol

import numpy as np

from ..names import MEASUREMENT_NAMES, PROXIMAL_MEASUREMENTS
from ..registry import Entry, Registry
from ..settings import SettingError, setting, validate
from ..symbolic.dynamics import T_CONTROL, GraspModel

ChannelSet = Literal["all", "proximal"]
VelocitySource = Literal["difference", "ideal"]

_ENCODERS = (("theta_m1", "omega_m1"), ("theta_m2", "omega_m2"))  # angle channel, its velocity channel
_CURRENTS = ("I_1", "I_2")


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


class NoiseModel(NamedTuple):
    """What an estimator needs to know of the sensors."""

    std: dict[str, float]
    """Standard deviation of each channel's error, noise and quantisation (Δ/√12) together [channel unit]."""
    delay: int
    """Samples between the plant's state and its measurement [samples]."""
    dependent: tuple[str, ...]
    """Channels computed from other channels (no independent information: the difference velocity)."""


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

    def exact(self, x: np.ndarray) -> np.ndarray:
        """h(x) of the channels, in their order, without any sensor effect."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.nx,):
            raise ValueError(f"the sensors measure a plant of {self.nx} states, got a state of shape {x.shape}")
        return self._C @ x if self._C is not None else np.asarray(self._h(x), dtype=float).ravel()[self._rows]

    def measure(self, x: np.ndarray) -> Measurement:
        return Measurement(self.exact(x), self.channels)

    def noise_model(self) -> NoiseModel:
        return NoiseModel(dict.fromkeys(self.channels, 0.0), 0, ())

    def describe(self) -> dict:
        return {"name": self.name, "channels": list(self.channels)}


class SampledSensors(IdealSensors):
    """Encoders with counts, noisy quantised current sensors and a delay line (see the module table)."""

    def __init__(self, model: GraspModel, spec: SensorSpec) -> None:
        super().__init__(model, spec.channels)
        self.name = spec.name
        self.spec = spec
        self._count = 2 * np.pi / spec.encoder_counts if spec.encoder_counts else 0.0
        pos = {c: i for i, c in enumerate(self.channels)}
        # encoders: (position of the angle channel or None, of its velocity channel or None)
        self._enc = [(pos.get(a), pos.get(w)) for a, w in _ENCODERS]
        self._cur = [pos[c] for c in _CURRENTS if c in pos]
        self._full_rows = [model.measurement_index(a) for a, _ in _ENCODERS]
        self._C_full = None if model.measure_matrix is None else model.measure_matrix
        self._rng = np.random.default_rng(0)
        self._line: list[np.ndarray] = []
        self._prev_angle: np.ndarray | None = None

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._line = []
        self._prev_angle = None

    def _angles(self, x: np.ndarray) -> np.ndarray:
        h = self._C_full @ x if self._C_full is not None else np.asarray(self._h(x), dtype=float).ravel()
        return h[self._full_rows]

    def _quantise(self, angle: np.ndarray) -> np.ndarray:
        return self._count * np.round(angle / self._count) if self._count else angle

    def sample(self, x: np.ndarray) -> np.ndarray:
        """This instant's sample (quantised, noisy), before the delay line."""
        y = self.exact(x).copy()
        angle = self._quantise(self._angles(np.asarray(x, dtype=float)))
        prev = angle if self._prev_angle is None else self._prev_angle  # at rest before the first sample
        self._prev_angle = angle
        for j, (ia, iw) in enumerate(self._enc):
            if ia is not None:
                y[ia] = angle[j]
            if iw is not None and self.spec.velocity == "difference":
                y[iw] = (angle[j] - prev[j]) / T_CONTROL
        noise = self._rng.standard_normal(len(_CURRENTS)) * self.spec.current_noise  # drawn every sample
        lsb = self.spec.current_lsb
        for k, i in enumerate(self._cur):
            value = y[i] + noise[k]
            y[i] = lsb * np.round(value / lsb) if lsb else value
        return y

    def measure(self, x: np.ndarray) -> Measurement:
        y = self.sample(x)
        if not self._line:  # before the first sample the plant rested here
            self._line = [y] * self.spec.delay
        self._line.append(y)
        return Measurement(self._line.pop(0), self.channels)

    def noise_model(self) -> NoiseModel:
        s = self.spec
        std = dict.fromkeys(self.channels, 0.0)
        for a, w in _ENCODERS:
            if a in std:
                std[a] = self._count / np.sqrt(12.0)
            if w in std and s.velocity == "difference":  # one count in one sample, two roundings
                std[w] = self._count / T_CONTROL / np.sqrt(6.0)
        for c in _CURRENTS:
            if c in std:
                std[c] = float(np.hypot(s.current_noise, (s.current_lsb or 0.0) / np.sqrt(12.0)))
        dependent = tuple(w for _, w in _ENCODERS if w in std and s.velocity == "difference" and self._count)
        return NoiseModel(std, s.delay, dependent)

    def describe(self) -> dict:
        return asdict(self.spec) | {"channels": list(self.channels)}


#: Figures of the ``realistic`` preset (realism reference §4: dVRK Classic controller).
REALISTIC = {
    "encoder_counts": 4000,  # counts per motor turn (dVRK Classic PSM; Raven II alike)
    "current_lsb": 12.5 / 2**16,  # A; 16-bit ADC over ±6.25 A: 0.19 mA
    "current_noise": 1.2e-3,  # A rms; measured σ ≈ 1.0–1.3 mA on the Classic current loop
    "delay": 1,  # samples; one at 1 kHz, typical of such controllers
    "velocity": "difference",
}
IDEAL = {"encoder_counts": 0, "current_lsb": 0.0, "current_noise": 0.0, "delay": 0, "velocity": "ideal"}


@dataclass(frozen=True)
class SensorSpec:
    """Which sensor model and which channels: a picklable description, built per plant.

    ``name`` is the sensor model, an entry of :data:`SENSOR_MODELS`; a figure left None takes
    the entry's value (its ``defaults``, the module table), one given overrides it
    (``SensorSpec("realistic", current_noise=0.0)``). The ``ideal`` model measures exactly and
    refuses figures that say otherwise.
    """

    name: str = "ideal"
    """Sensor model: "ideal" (y = h(x) exactly) or "realistic" (dVRK Classic figures)."""
    channels: ChannelSet = "all"
    """Measured channels: "all" (proximal and distal) or "proximal" (motor side only)."""
    encoder_counts: int | None = setting(None, "counts/turn", min=0, min_inclusive=True)
    """Encoder counts per motor turn [counts/turn]; the angle is rounded to a count; 0: exact angles."""
    current_lsb: float | None = setting(None, "A", min=0.0, min_inclusive=True)
    """Resolution of the current sensors, the reading rounded to it [A]; 0: exact."""
    current_noise: float | None = setting(None, "A", min=0.0, min_inclusive=True)
    """Gaussian noise of the current sensors, standard deviation [A] (rms), from the sensors' own generator."""
    delay: int | None = setting(None, "samples", min=0, min_inclusive=True, max=10)
    """Samples of delay between the plant and the reading [samples] (one sample = one control step)."""
    velocity: VelocitySource | None = None
    """Motor velocity channels: "difference" (quantised angle difference over the 1 ms sample,
    as a drive computes it) or "ideal" (the exact ω)."""

    def __post_init__(self) -> None:
        validate(self)  # the channel set, each figure's type and range
        if self.name not in SENSOR_MODELS:
            raise SettingError(f"SensorSpec.name: {SENSOR_MODELS.unknown(self.name)}")
        for key, value in SENSOR_MODELS[self.name].defaults.items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
            elif self.name == "ideal" and getattr(self, key) != value:
                raise SettingError(
                    f"SensorSpec 'ideal' measures exactly: {key} must be {value!r}, got "
                    f"{getattr(self, key)!r} (set sensor figures on name='realistic')"
                )
        validate(self)

    def build(self, plant_model: GraspModel) -> IdealSensors:
        return SENSOR_MODELS.entry(self.name).load_factory()(plant_model, self)


def _ideal(plant_model: GraspModel, spec: SensorSpec) -> IdealSensors:
    return IdealSensors(plant_model, spec.channels)


SENSOR_MODELS = Registry(
    "sensor model",
    [
        Entry("ideal", _ideal, "y = h(x) exactly, at the control instant", SensorSpec, IDEAL),
        Entry(
            "realistic",
            SampledSensors,
            "encoder counts, noisy quantised currents, one sample of delay, as the dVRK Classic",
            SensorSpec,
            REALISTIC,
        ),
    ],
)
"""Sensor model name → entry, whose factory is called ``(plant_model, spec)`` and whose ``defaults``
are the figures a ``SensorSpec`` of that name starts from: the command line's ``--sensors`` choices."""


__all__ = [
    "IDEAL",
    "REALISTIC",
    "SENSOR_MODELS",
    "IdealSensors",
    "Measurement",
    "NoiseModel",
    "SampledSensors",
    "SensorSpec",
    "Sensors",
    "channels_of",
]
