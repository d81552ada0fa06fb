"""The scripted bench routine of a calibration, run on the simulator: a bench log for any plant.

The routine is the decoupled PID (:class:`oracle.pid.DecoupledPID`, designed on the nominal
parameters, slow gains, its loops on the motors' encoders) tracking a script of jaw angles and
force setpoints, while the fixture records the jaw. At each jaw angle of
:attr:`BenchRoutine.jaw_angles` the setpoint climbs through :attr:`BenchRoutine.force_levels` and
comes down again, so every inner level is reached once loading and once unloading (the
transmission's friction makes the two differ, and the calibration reads both); between angles the
jaw opens or closes at the lowest level. Each level is held for :attr:`BenchRoutine.hold` after a
cosine ramp of :attr:`BenchRoutine.move`::

    F*(t), θ*(t):  ramp ─ hold ─ ramp ─ hold ─ …    (a hold: both targets still)

The setpoints are where the routine aims, not what the plant does: a drawn plant's stiffness
moves the actual force off F* by tens of %, which is what the fixture records and the fit uses.

The log (:class:`model.estimation.bench_log.BenchLog`) holds the instrument's own readings through
its sensor model (``sensors``: the dVRK figures of ``realistic`` by default) and the fixture's,
the true jaw angle and grip force plus the fixture's own noise: a jaw encoder of
:attr:`BenchRoutine.fixture_angle_noise` and a load cell of :attr:`BenchRoutine.fixture_force_noise`
(standard deviations, white, independent per sample).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from grasp_twin.model.estimation.bench_log import FIXTURE, PROXIMAL, BenchLog
from grasp_twin.model.estimation.calibrate import CalibrateSettings, Calibration, calibrate
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.symbolic.dynamics import T_CONTROL

from .harness import EpisodeRun
from .pid import DecoupledPID, PIDSettings

_THG = STATE_NAMES.index("theta_g")
_BENCH_BAND = 1e9  # N: the bench has no grasp to lose; every setpoint is a force the routine asks for


@dataclass(frozen=True)
class BenchRoutine:
    """The script of the bench routine and the fixture's sensors."""

    jaw_angles: tuple[float, ...] = (0.0, -0.3, 0.3)
    """Jaw angles the routine squeezes at, in order [rad] (the references reach ±0.45 rad)."""
    force_levels: tuple[float, ...] = (0.4, 0.7, 1.0, 1.3)
    """Force setpoints of each squeeze, ascending, as multiples of F_ref [–]; climbed and descended."""
    hold: float = setting(0.2, "s", min=0.0, max=10.0)
    """Time each setpoint is held [s]."""
    move: float = setting(0.06, "s", min=0.0, max=10.0)
    """Time of each cosine ramp between setpoints [s]."""
    cycles: int = setting(1, "cycles", min=1, min_inclusive=True, max=100)
    """Repetitions of the whole script [cycles] (a longer log for the same routine)."""
    bandwidth_common: float = setting(2 * np.pi * 10, "rad/s", min=0.0)
    """Bandwidth of the routine's force loop [rad/s] (the PID's ``bandwidth_common``): a quarter of the
    PID's default, so that a drawn plant far from the nominal model does not chatter at ±V_max."""
    bandwidth_differential: float = setting(2 * np.pi * 20, "rad/s", min=0.0)
    """Bandwidth of the routine's jaw loop on the motor differential [rad/s]. The outer loop on the
    fixture's jaw angle is off: through the transmission's backlash its integral hunts."""
    fixture_angle_noise: float = setting(5e-4, "rad", min=0.0, min_inclusive=True)
    """Standard deviation of the fixture's jaw-angle reading [rad] (a jaw encoder of ~0.03°)."""
    fixture_force_noise: float = setting(0.02, "N", min=0.0, min_inclusive=True)
    """Standard deviation of the fixture's load cell [N] (0.04 % of a 50 N cell's full scale)."""

    def __post_init__(self) -> None:
        validate(self)
        for name, unit in (("jaw_angles", "rad"), ("force_levels", "× F_ref")):
            if isinstance(getattr(self, name), list):  # a TOML array
                object.__setattr__(self, name, tuple(getattr(self, name)))
            v = getattr(self, name)
            if not isinstance(v, tuple) or not v or not all(isinstance(a, (int, float)) and np.isfinite(a) for a in v):
                raise SettingError(
                    f"BenchRoutine.{name} must be a non-empty tuple of finite numbers [{unit}], got {v!r}"
                )
        if any(abs(a) > 0.6 for a in self.jaw_angles):
            raise SettingError(f"BenchRoutine.jaw_angles must lie within ±0.6 rad, got {self.jaw_angles!r}")
        lv = self.force_levels
        if len(lv) < 2 or any(b <= a for a, b in itertools.pairwise(lv)) or lv[0] <= 0 or lv[-1] > 1.6:
            raise SettingError(
                f"BenchRoutine.force_levels must be ≥ 2 ascending multiples of F_ref in (0, 1.6] [–], got {lv!r}"
            )

    def script(self) -> list[tuple[float, float, bool]]:
        """The targets in order: (jaw angle [rad], force setpoint [× F_ref], hold) per segment; every
        segment but the first follows a ramp from the one before."""
        levels = list(self.force_levels)
        squeeze = levels + levels[-2::-1]  # up, then down: each inner level from both sides
        out: list[tuple[float, float, bool]] = []
        for _ in range(self.cycles):
            for a in self.jaw_angles:
                out += [(a, f, True) for f in squeeze]
        return out

    @property
    def steps(self) -> int:
        """Control steps of the routine [steps]."""
        per = round(self.hold / T_CONTROL) + round(self.move / T_CONTROL)
        return len(self.script()) * per


class _Schedule:
    """The script as functions of time: θ*(t) (the PID's reference, with its rate) and F*(t)."""

    def __init__(self, routine: BenchRoutine, F_ref: float) -> None:
        script = routine.script()
        n_move, n_hold = round(routine.move / T_CONTROL), round(routine.hold / T_CONTROL)
        self.theta, self.force, self.segment = [], [], []
        a0, f0 = script[0][0], 1.0  # the plant starts holding F_ref (the harness's start)
        hold = 0
        for a, f, _ in script:
            s = 0.5 - 0.5 * np.cos(np.pi * (np.arange(n_move) + 1) / max(n_move, 1))
            self.theta += list(a0 + (a - a0) * s)
            self.force += list(F_ref * (f0 + (f - f0) * s))
            self.segment += [-1] * n_move
            self.theta += [a] * n_hold
            self.force += [F_ref * f] * n_hold
            self.segment += [hold] * n_hold
            hold, a0, f0 = hold + 1, a, f
        self.theta_arr = np.asarray([script[0][0]] + self.theta)
        self.rate_arr = np.gradient(self.theta_arr, T_CONTROL)

    def __call__(self, t: float) -> np.ndarray:
        return np.asarray(self.theta_arr[min(int(round(float(t) / T_CONTROL)), len(self.theta_arr) - 1)])

    def rate(self, t: float) -> np.ndarray:
        return np.asarray(self.rate_arr[min(int(round(float(t) / T_CONTROL)), len(self.rate_arr) - 1)])


def run_bench(
    plant: Plant,
    routine: BenchRoutine | None = None,
    design: GraspParams | None = None,
    sensors: SensorSpec | None = None,
    seed: int = 0,
) -> BenchLog:
    """The bench log of ``routine`` on ``plant``: the PID designed on ``design`` (default: the paper's
    parameters), the instrument's channels through ``sensors`` (default: ``realistic``), the
    fixture's noise from ``numpy.random.default_rng(seed)`` and the sensors' from the same seed.

    Starts from the plant's equilibrium holding F_ref at the first jaw angle."""
    routine = routine or BenchRoutine()
    design = design or GraspParams()
    sens = sensors or SensorSpec(name="realistic", channels="all")
    if sens.channels != "all":
        raise ValueError("the bench routine reads the fixture: its sensors must measure channels='all'")
    sched = _Schedule(routine, plant.params.F_ref)
    pid = DecoupledPID(
        design,
        PIDSettings(
            bandwidth_common=routine.bandwidth_common,
            bandwidth_differential=routine.bandwidth_differential,
            outer_ratio=0.0,
        ),
    )
    run = EpisodeRun(sched, plant, design, sensors=sens, sensor_seed=seed, force_band=_BENCH_BAND)  # type: ignore[arg-type]
    pid.reset(sched, run.x_hat)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    n = len(sched.force)
    rows = {c: np.empty(n + 1) for c in PROXIMAL}
    truth = {c: np.empty(n + 1) for c in FIXTURE}
    V = np.empty((n, 2))

    def record(k: int) -> None:
        y = run.y
        for c in PROXIMAL:
            rows[c][k] = y[c]
        truth["theta_g"][k] = run.X[-1][_THG]
        truth["F_g"][k] = run.F[-1]

    record(0)
    for k in range(n):
        u = pid.act(run.x_hat, k, force_target=sched.force[k])
        run.advance(u, 0.0, who="the bench routine")
        if run.done:
            raise RuntimeError(f"the bench routine's plant ended at step {k} ({run.end})")
        V[k] = run.U[-1]
        record(k + 1)
    noise = {"theta_g": routine.fixture_angle_noise, "F_g": routine.fixture_force_noise}
    fixture = {c: truth[c] + rng.normal(0.0, noise[c], n + 1) for c in FIXTURE}
    return BenchLog(
        t=np.arange(n + 1) * T_CONTROL,
        segment=np.asarray([-1] + sched.segment),
        channels=rows | fixture,
        V=V,
        source=f"bench routine {asdict(routine)} on a {plant.options.gearbox}-gearbox plant, seed {seed}",
    )


def calibrate_plants(
    plants: Sequence[Plant],
    nominal: GraspParams,
    routine: BenchRoutine | None = None,
    settings: CalibrateSettings | None = None,
) -> list[Calibration]:
    """Each plant's calibration: the bench routine run on plant k (its sensors' and fixture's noise
    seeded by k), then the fit from ``nominal``."""
    return [calibrate_plant(pl, nominal, routine, settings, seed=k) for k, pl in enumerate(plants)]


def calibrate_plant(
    plant: Plant,
    nominal: GraspParams,
    routine: BenchRoutine | None = None,
    settings: CalibrateSettings | None = None,
    seed: int = 0,
) -> Calibration:
    """One plant's calibration: the bench routine run on it (its sensors' and fixture's noise seeded by
    ``seed``, :func:`run_bench`), then the fit from ``nominal``."""
    return calibrate(run_bench(plant, routine, nominal, seed=seed), nominal, settings)


def calibration_record(
    plants: Sequence[Plant], cals: Sequence[Calibration], routine: BenchRoutine, settings: CalibrateSettings
) -> dict[str, Any]:
    """The calibrations as plain data, each with the error of its combinations against the plant's own
    (:meth:`Calibration.errors_against`)."""
    return {
        "routine": asdict(routine),
        "settings": asdict(settings),
        "per_plant": [
            {"plant": k, **cal.to_dict(), **cal.errors_against(pl.params)}
            for k, (pl, cal) in enumerate(zip(plants, cals))
        ],
    }


__all__ = ["BenchRoutine", "calibrate_plant", "calibrate_plants", "calibration_record", "run_bench"]
