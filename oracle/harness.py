"""The closed-loop harness every controller runs in: plant → sensors → estimator → controller.

A controller is anything with ``reset(reference, x0)`` and ``act(x, k) -> [V_1, V_2]``,
where ``x`` is the *estimator's* state of the controller's own model (its
``state_names``, the nominal states by default) at t_k = k·T_c; the voltages are held
from t_k to t_{k+1}. A controller that also reads the raw measurement declares
``wants_measurement = True`` and is called ``act(x, k, y)`` with the sensors'
:class:`model.realism.sensors.Measurement` y at t_k (the sample the estimator has just used; a
residual policy's observation is built from it). The harness never hands a controller the
plant's state: each step it
integrates the true plant (:class:`model.realism.plant.Plant`, the C backend: 500 Euler substeps of
2 µs per 1 ms step), samples the sensors (:mod:`model.realism.sensors`), and passes the
measurement through the estimator (:mod:`model.estimation.estimator`; by default the measured-state
estimator of full-state sensing). Episodes start from the plant's equilibrium at the
reference's start and stop as the env's do (:mod:`model.task.loop`, the one stepping core of both):
when the grasp is lost (|F_g − F_ref| > band), the jaw reaches its stop (|θ_g| > 1.5 rad) or the
plant's state leaves its bounds (a runaway controller is a lost grasp, not an error); the
controller's own compute is timed for each step.

:class:`Mixture` is a controller made of two, a teacher and a learner, both called every step
and one of them applied (with probability β, or as a per-step chooser says): DAgger's
rollouts, evaluated like any controller.

"Designed on one model, run on another" is the controller built with its parameters
(``make_controller(spec, design_params)``) and the harness given another ``plant``.

The estimate x̂_k is recorded beside the true x_k; where the estimator is model-based
(it has a ``model``, as the EKF), the summary carries its errors against the true plant
over k = 1 … N (:func:`model.task.metrics.estimator_errors`): the jaw angle, the distal
force, the grip torque and the tendon tensions on the jaw, F̂_g and T̂ being those of the
estimator's model at x̂ (τ̂_g = F̂_g·r_tip with its model's r_tip).

:func:`run_closed_loop` returns the whole episode; :func:`stream_closed_loop` runs the same
steps and hands them to a :class:`model.sim.trajectory.TrajectoryStream` a chunk at a time, so a
long episode (``grasp simulate``) is written as it runs, in memory that does not grow with it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

from grasp_twin.model.estimation.estimator import Estimator, EstimatorSpec, MeasuredState
from grasp_twin.model.names import OUTPUT, STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import Measurement, Sensors, SensorSpec
from grasp_twin.model.reference import Reference
from grasp_twin.model.sim.episode import Episode
from grasp_twin.model.sim.simulate import Simulator, make_simulator
from grasp_twin.model.sim.trajectory import CHUNK_STEPS, TrajectoryStream
from grasp_twin.model.symbolic.dynamics import T_CONTROL, GraspModel, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.loop import FORCE_BAND, JAW_LIMIT, End, Loop
from grasp_twin.model.task.metrics import estimator_errors


class SensorFactory(Protocol):
    """Anything that builds a sensor model for a plant's model (``SensorSpec`` is one)."""

    def build(self, plant_model: GraspModel) -> Sensors: ...


class Controller(Protocol):
    name: str
    """Registry name."""

    def reset(self, reference: Reference, x0: np.ndarray) -> None: ...

    def act(self, x: np.ndarray, k: int) -> np.ndarray: ...


def wants_measurement(controller: object) -> bool:
    """Whether ``controller`` is called ``act(x, k, y)`` with the measurement y (its
    ``wants_measurement`` attribute; False when absent)."""
    return getattr(controller, "wants_measurement", False) is True


@dataclass(frozen=True)
class ClosedLoopResult:
    episode: Episode
    """True states, applied voltages, F_g and θ_ref at every control instant, and the setup."""
    compute_s: np.ndarray
    """Wall-clock time of each ``act`` call [s]."""
    X_hat: np.ndarray | None = None
    """The estimator's state at every control instant, shape (N + 1, n̂), columns named by
    ``estimate_names`` (the controller model's states) [SI units]."""
    estimate_names: tuple[str, ...] = ()
    """Names of the columns of ``X_hat``."""
    F_g_hat: np.ndarray | None = None
    """F_g of the estimator's model at x̂, shape (N + 1,) [N]; None where the estimator has no model."""
    T_hat: np.ndarray | None = None
    """The tensions on the jaw (F_s1, F_s2) of the estimator's model at x̂, shape (N + 1, 2) [N];
    None where the estimator has no model."""
    T: np.ndarray | None = None
    """The plant's tensions on the jaw (F_s1, F_s2: T_d1, T_d2 with friction nodes) at every control
    instant, shape (N + 1, 2) [N]; kept where ``T_hat`` is."""
    r_tip_hat: float | None = None
    """The tip radius of the estimator's model, for its grip torque τ̂_g = F̂_g·r_tip [m]."""

    def compute_stats(self) -> dict[str, float]:
        """Median and 99th percentile of the controller's compute per step [s]."""
        return {
            "compute_median_s": float(np.median(self.compute_s)),
            "compute_p99_s": float(np.percentile(self.compute_s, 99)),
        }

    def estimator_stats(self) -> dict[str, float]:
        """The estimate's jaw-angle, distal-force, grip-torque and tension errors over k = 1 … N (empty
        without a model-based estimator)."""
        if self.X_hat is None or self.F_g_hat is None:
            return {}
        ep = self.episode
        th = self.X_hat[1:, self.estimate_names.index("theta_g")]
        return estimator_errors(
            ep.state("theta_g")[1:],
            th,
            ep.F_g[1:],
            self.F_g_hat[1:],
            ep.r_tip,
            self.r_tip_hat,
            None if self.T is None else self.T[1:],
            None if self.T_hat is None else self.T_hat[1:],
        )

    def summary(self) -> dict:
        return self.episode.metrics().to_dict() | self.compute_stats() | self.estimator_stats()


def describe_controller(controller: Controller) -> dict:
    """The controller's name, settings and the model it was designed on, as plain data."""
    if isinstance(controller, Mixture):
        return controller.describe()
    out: dict = {"name": controller.name}
    settings = getattr(controller, "settings", None)
    if settings is not None:
        out["settings"] = asdict(settings)
    params = getattr(controller, "params", None)
    if isinstance(params, GraspParams):
        out["design_params"] = params.to_dict()
    return out


class Mixture:
    """A teacher and a learner as one controller: both act at every step (each keeps its own state,
    integrators and windows, as if it ran alone; a learner with an ``applied(u)`` method is told the
    voltages applied, whoever chose them), and the step applies the teacher's voltages
    with probability ``beta`` (a draw per step from a generator seeded with ``seed`` at every
    reset), or where ``choose(k)`` says so, and the learner's otherwise::

        mix = Mixture(teacher, learner, beta=0.3, seed=0)         # DAgger's β-mixture
        mix = Mixture(teacher, learner, choose=lambda k: k < 500)  # or any per-step chooser
        res = run_closed_loop(mix, reference, steps, plant=plant, sensors=..., estimator=...)
        mix.teacher_U, mix.chosen  # the teacher's voltages at every step [V] (DAgger's labels), and where applied

    Both read the harness's one estimate, built for the teacher's model (their ``state_names``
    must be equal); a controller that wants the measurement gets it. The compute time of a step
    is both controllers' together.
    """

    name = "mix"
    wants_measurement = True

    def __init__(
        self,
        teacher: Controller,
        learner: Controller,
        beta: float | None = None,
        seed: int = 0,
        choose: Callable[[int], bool] | None = None,
    ) -> None:
        if (beta is None) == (choose is None):
            raise ValueError("Mixture: give either beta (the teacher's probability per step) or choose(k)")
        if beta is not None and not 0.0 <= beta <= 1.0:
            raise ValueError(f"Mixture: beta must be in [0, 1] [–], got {beta!r}")
        names = [tuple(getattr(c, "state_names", STATE_NAMES)) for c in (teacher, learner)]
        if names[0] != names[1]:
            raise ValueError(f"Mixture: the teacher's states {names[0]} differ from the learner's {names[1]}")
        self.teacher, self.learner, self.beta, self.seed, self.choose = teacher, learner, beta, seed, choose
        self.state_names = names[0]
        design = getattr(teacher, "params", None)
        if design is not None:
            self.params = design  # the estimator is built for the teacher's model
        self.teacher_U: list[np.ndarray] = []
        """The teacher's voltages at every step of the latest episode [V]."""
        self.chosen: list[bool] = []
        """Whether the teacher's voltages were applied, at every step of the latest episode."""
        self._rng = np.random.default_rng(seed)

    def check_estimator(self, estimator: object) -> None:
        for c in (self.teacher, self.learner):
            check = getattr(c, "check_estimator", None)
            if callable(check):
                check(estimator)

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        self.teacher.reset(reference, x0)
        self.learner.reset(reference, x0)
        self._rng = np.random.default_rng(self.seed)
        self.teacher_U, self.chosen = [], []

    def act(self, x: np.ndarray, k: int, y: Measurement | None = None) -> np.ndarray:
        u_t, u_l = (
            np.asarray(c.act(x, k, y) if wants_measurement(c) else c.act(x, k), dtype=float)
            for c in (self.teacher, self.learner)
        )
        teacher = bool(self.choose(k)) if self.choose is not None else bool(self._rng.random() < self.beta)
        self.teacher_U.append(u_t)
        self.chosen.append(teacher)
        u = u_t if teacher else u_l
        told = getattr(self.learner, "applied", None)
        if callable(told):  # a learner whose states follow the applied voltage (its previous action, anti-windup)
            told(u)
        return u

    def describe(self) -> dict:
        return {
            "name": self.name,
            "teacher": describe_controller(self.teacher),
            "learner": describe_controller(self.learner),
            "beta": self.beta,
            "seed": self.seed,
            "chooser": self.choose is not None,
        }


class EpisodeRun:
    """One closed-loop episode advanced a control step at a time: the plant, its sensors and the
    estimator, from the plant's equilibrium at the reference's start. :func:`run_closed_loop`
    drives one with one controller; lock-step runs (:mod:`oracle.lockstep`) drive many with one
    batched search, so an episode is the same mechanics either way.

    ``design`` is the controller's model (its parameters and ``state_names``): what an
    :class:`EstimatorSpec` is built for. ``start_force``: the force the plant's starting rest holds
    [N] (None: its F_ref; :func:`drawn_start_force`).
    """

    def __init__(
        self,
        reference: Reference,
        plant: Plant,
        design: GraspParams | None = None,
        state_names: tuple[str, ...] = STATE_NAMES,
        force_band: float = FORCE_BAND,
        sim: Simulator | None = None,
        sensors: SensorSpec | SensorFactory | None = None,
        estimator: Estimator | EstimatorSpec | None = None,
        sensor_seed: int = 0,
        jaw_limit: float = JAW_LIMIT,
        start_force: float | None = None,
    ) -> None:
        self.reference, self.plant, self.force_band = reference, plant, force_band
        plant_model = self._plant_model = plant.model()
        if sim is None:
            sim = make_simulator("c", model=plant_model)
        elif sim.model.key() != plant_model.key():
            raise ValueError("the simulator given is not of the plant given")
        self.sim = sim
        sens = self.sensors = (sensors or SensorSpec()).build(plant_model)
        sens.reset(np.random.default_rng(sensor_seed))
        if isinstance(estimator, EstimatorSpec):
            model = Plant(design or GraspParams()).model()
            if model.state_names != tuple(state_names):
                raise ValueError(
                    f"the controller has the states {tuple(state_names)}; the estimator's model has {model.state_names}"
                )
            estimator = estimator.build(model, sens)
        if estimator is None and state_names:
            estimator = MeasuredState(tuple(state_names), sens.channels)
        # a controller of no states (one that reads the measurement only, as a policy on the env's
        # observations) runs without an estimator
        self.estimator = est = estimator
        self._state_names = tuple(state_names)
        p = plant.params
        x = equilibrium(p, theta_g=float(reference(0.0)), force=start_force, options=plant.options).x
        # the env's stepping core (model.task.loop): one definition of a control step for training and evaluation
        self.loop = Loop(sim, sens, x, p.F_ref, p.V_max, est, force_band, jaw_limit)
        self.X, self.U, self.X_hat, self.dts = [x], [], [self.x_hat.copy()], []
        self.F = [self.loop.F_g]
        self.survived, self.done = True, False
        self.end: End | None = None
        """Why the episode ended: "force" (the grasp lost), "jaw" (the jaw at its stop), "diverged"; None if it
        ran on."""
        self.k0 = 0
        """Index of the first instant the lists hold (0 until :meth:`drain` hands rows over) [steps]."""

    @property
    def y(self) -> Measurement:
        """The latest sample: what a controller that wants the measurement gets."""
        return self.loop.y

    @property
    def x_hat(self) -> np.ndarray:
        """The estimator's latest state (no entries without an estimator)."""
        return self.loop.x_hat if self.loop.x_hat is not None else np.zeros(0)

    def advance(self, u: np.ndarray, compute_s: float, who: str = "controller") -> None:
        """Apply the controller's voltages u [V] (saturated at ±V_max by the plant) for one
        control step; ``compute_s`` is what the controller took to choose them [s]. The episode
        ends where the grasp is lost, the jaw reaches its stop or the plant diverges (a lost grasp)."""
        if self.done:
            raise RuntimeError(f"the episode has ended ({self.end})")
        u = np.asarray(u, dtype=float)
        k = self.k0 + len(self.U)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"{who} returned {u!r} at step {k}; need 2 finite voltages [V]")
        step = self.loop.step(u)
        if step.end is not None:
            self.survived, self.done, self.end = False, True, step.end
        if step.diverged is not None:  # no state to record: the episode ends at the last finite one
            return
        self.X.append(step.x)
        self.U.append(step.u)
        self.dts.append(compute_s)
        self.F.append(step.F_g)
        self.X_hat.append(self.x_hat.copy())

    def setup(self, controller: dict) -> dict:
        """What ran, as plain data: the plant, the sensors, the estimator and ``controller`` (its description)."""
        est = self.estimator
        return {
            "plant": self.plant.describe(),
            "sensors": self.sensors.describe(),
            "estimator": (None if est is None else est.describe() if hasattr(est, "describe") else {"name": est.name}),
            "controller": controller,
        }

    def drain(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Hand over the rows complete so far and keep only the latest instant: (t, X, U, F_g,
        compute_s) of instants k0 … k − 1, each with the voltages applied after it. What
        :meth:`result` then returns starts at the latest instant; a streamed episode is written
        chunk by chunk (:func:`stream_closed_loop`), not returned."""
        n = len(self.U)
        t = (self.k0 + np.arange(n)) * T_CONTROL
        out = (
            t,
            np.array(self.X[:n], dtype=float).reshape(n, len(self.X[-1])),
            np.array(self.U).reshape(-1, 2),
            np.array(self.F[:n]),
            np.array(self.dts),
        )
        self.X, self.F, self.X_hat = self.X[n:], self.F[n:], self.X_hat[n:]
        self.U, self.dts, self.k0 = [], [], self.k0 + n
        return out

    def result(self, controller: dict) -> ClosedLoopResult:
        """The episode so far, with ``controller`` (its description) in the setup."""
        est, p = self.estimator, self.plant.params
        t = (self.k0 + np.arange(len(self.X))) * T_CONTROL
        setup = self.setup(controller)
        ep = Episode(
            t=t,
            X=np.array(self.X),
            U=np.array(self.U).reshape(-1, 2),
            F_g=np.array(self.F),
            theta_ref=self.reference(t),
            F_ref=p.F_ref,
            survived=self.survived,
            state_names=self._plant_model.state_names,
            setup=setup,
            V_max=p.V_max,
            r_tip=p.r_tip,
            r_p=p.r_p,
        )
        est_model = getattr(est, "model", None)
        X_hat = np.array(self.X_hat)
        names = tuple(getattr(est, "state_names", self._state_names))
        if not isinstance(est_model, GraspModel):
            return ClosedLoopResult(ep, np.array(self.dts), X_hat, names)
        # the outputs [F_s1, F_s2, F_g] of both models: F_s,i are the tensions on the jaw (T_d,i with nodes)
        Y_hat = np.asarray(est_model.outputs.map(len(X_hat))(X_hat.T), dtype=float)
        Y = np.asarray(self._plant_model.outputs.map(len(ep.X))(ep.X.T), dtype=float)
        jaw = [OUTPUT["F_s1"], OUTPUT["F_s2"]]
        return ClosedLoopResult(
            ep,
            np.array(self.dts),
            X_hat,
            names,
            Y_hat[OUTPUT["F_g"]],
            Y_hat[jaw].T,
            Y[jaw].T,
            est_model.params.r_tip,
        )


def _start(
    controller: Controller,
    reference: Reference,
    params: GraspParams | None,
    friction: str,
    force_band: float,
    sim: Simulator | None,
    plant: Plant | None,
    sensors,
    estimator,
    sensor_seed: int,
    jaw_limit: float = JAW_LIMIT,
    start_force: float | None = None,
) -> EpisodeRun:
    """The episode of ``controller`` at its first instant, the controller reset on it."""
    if plant is None:
        plant = Plant(params if params is not None else GraspParams(), ModelOptions(friction=friction))  # type: ignore[arg-type]
    design = getattr(controller, "params", None)
    run = EpisodeRun(
        reference,
        plant,
        design if isinstance(design, GraspParams) else None,
        tuple(getattr(controller, "state_names", STATE_NAMES)),
        force_band,
        sim,
        sensors,
        estimator,
        sensor_seed,
        jaw_limit,
        start_force,
    )
    check = getattr(controller, "check_estimator", None)
    if callable(check):  # a controller bound to the estimator it was trained on refuses another, before any step
        check(run.estimator)
    controller.reset(reference, run.x_hat.copy())
    return run


def _drive(
    controller: Controller, run: EpisodeRun, steps: int, every: int = 0, each: Callable[[], None] | None = None
) -> None:
    """Up to ``steps`` control steps of ``controller`` on ``run``, timing each ``act``; ``each``
    is called after every ``every`` steps (not after the last, nor once the grasp is lost)."""
    measured = wants_measurement(controller)
    who = f"controller {controller.name!r}"
    for k in range(steps):
        t0 = time.perf_counter()
        u = controller.act(run.x_hat, k, run.y) if measured else controller.act(run.x_hat, k)
        dt = time.perf_counter() - t0
        run.advance(u, dt, who)
        if run.done:
            break
        if each is not None and (k + 1) % every == 0 and k + 1 < steps:
            each()


def run_closed_loop(
    controller: Controller,
    reference: Reference,
    steps: int,
    params: GraspParams | None = None,
    friction: str = "sign",
    force_band: float = FORCE_BAND,
    sim: Simulator | None = None,
    *,
    plant: Plant | None = None,
    sensors: SensorSpec | SensorFactory | None = None,
    estimator: Estimator | EstimatorSpec | None = None,
    sensor_seed: int = 0,
    jaw_limit: float = JAW_LIMIT,
    start_force: float | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` for ``steps`` control steps on the plant.

    The plant is ``plant``, or else the parameters ``params`` with the friction law
    ``friction``; ``sim`` (optional) is a simulator of that plant. The sensors default to
    ideal full-state sensing and the estimator to :class:`MeasuredState` of the
    controller's model; an :class:`EstimatorSpec` is built for the controller's model
    (its ``params``, the paper's structure) and the sensors. The sensors' generator is
    seeded with ``sensor_seed``. The episode ends early where |F_g − F_ref| > ``force_band`` [N] or
    |θ_g| > ``jaw_limit`` [rad] (the env's ends), or the plant diverges. The plant starts at rest at
    θ_ref(0) holding ``start_force`` [N] (None: its F_ref, exactly; :func:`drawn_start_force`).
    """
    run = _start(
        controller,
        reference,
        params,
        friction,
        force_band,
        sim,
        plant,
        sensors,
        estimator,
        sensor_seed,
        jaw_limit,
        start_force,
    )
    _drive(controller, run, steps)
    return run.result(describe_controller(controller))


PROGRESS_STEPS = 1_000
"""Control steps between two reports of a streamed episode's progress [steps]: 1 s of the
episode, a fraction of a second to some seconds of computing."""


@dataclass(frozen=True)
class StreamedRun:
    """A closed-loop episode written as it ran (:func:`stream_closed_loop`): what is not in its rows."""

    survived: bool
    """True if the episode ran to its end (the grasp held, the jaw off its stop)."""
    steps: int
    """Control steps run N [steps] (fewer than asked where the episode ended early)."""
    setup: dict
    """What ran: the plant, the sensors, the estimator and the controller (plain data)."""


def stream_closed_loop(
    controller: Controller,
    reference: Reference,
    steps: int,
    into: TrajectoryStream,
    *,
    plant: Plant | None = None,
    sensors: SensorSpec | SensorFactory | None = None,
    estimator: Estimator | EstimatorSpec | None = None,
    sensor_seed: int = 0,
    force_band: float = FORCE_BAND,
    chunk: int = CHUNK_STEPS,
    progress: Callable[[int], None] | None = None,
    start_force: float | None = None,
) -> StreamedRun:
    """:func:`run_closed_loop`'s episode (the same steps, bit for bit, from the rest holding
    ``start_force`` [N], None: F_ref), its rows and compute times handed to ``into`` every ``chunk``
    control steps instead of held: memory does not grow with ``steps`` beyond ``into``'s 8 bytes a
    step. ``progress(n)`` is told of every n steps done. The estimator's errors
    (``ClosedLoopResult.estimator_stats``) are not kept."""
    if chunk < 1:
        raise ValueError(f"chunk must be ≥ 1 [control steps], got {chunk}")
    run = _start(
        controller,
        reference,
        None,
        "sign",
        force_band,
        None,
        plant,
        sensors,
        estimator,
        sensor_seed,
        start_force=start_force,
    )
    into.voltage_limit(run.plant.params.V_max)
    into.geometry(run.plant.params.r_tip, run.plant.params.r_p)
    told = 0  # steps progress has been told of

    def tell() -> None:
        nonlocal told
        if progress is not None:
            progress(run.k0 + len(run.U) - told)
        told = run.k0 + len(run.U)

    def hand_over() -> None:
        t, X, U, F, dts = run.drain()
        into.rows(t, X, U, F, reference(t), dts)

    def each() -> None:
        if len(run.U) >= chunk:
            hand_over()
        tell()

    # a slow controller's bar moves every PROGRESS_STEPS steps, not only every chunk (a divisor of both)
    _drive(controller, run, steps, chunk if chunk <= PROGRESS_STEPS else math.gcd(chunk, PROGRESS_STEPS), each)
    hand_over()
    tell()
    t_end = run.k0 * T_CONTROL
    into.last(t_end, run.X[-1], run.F[-1], float(reference(np.array([t_end]))[0]))
    if progress is not None and run.k0 < steps:  # a lost grasp ends the episode early: the bar still completes
        progress(steps - run.k0)
    return StreamedRun(run.survived, run.k0, run.setup(describe_controller(controller)))


MAX_HORIZON = 200
"""Longest prediction horizon of a planning controller (CMA-ES, MPC, QP-MPC) [control steps]:
0.2 s ahead, 40 times the paper's H = 5; the plans grow with H (a QP of 2H voltages, a search
in 2H dimensions), and H = 10⁵ asked for hundreds of GiB."""


class NotReset(RuntimeError):
    """``act`` called before ``reset``."""

    def __init__(self, name: str) -> None:
        super().__init__(f"controller {name!r}: call reset(reference, x0) before act(x, k)")


def check_state(name: str, x0: np.ndarray, n: int = len(STATE_NAMES)) -> np.ndarray:
    """A controller's state argument as a float vector of its model's n states, or a clear error."""
    x = np.asarray(x0, dtype=float)
    if x.shape != (n,) or not np.all(np.isfinite(x)):
        raise ValueError(
            f"controller {name!r}: the state must be {n} finite values ({', '.join(STATE_NAMES)}), got shape {x.shape}"
        )
    return x


class HoldController:
    """Open loop: the holding voltages of the starting equilibrium, forever."""

    name = "hold"

    def __init__(self, params: GraspParams) -> None:
        self.params = params
        self._u = np.zeros(2)

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        x0 = check_state(self.name, x0)
        self._u = equilibrium(self.params, theta_g=float(x0[STATE_NAMES.index("theta_g")])).u
        self._ready = True

    def act(self, x: np.ndarray, k: int) -> np.ndarray:
        if not getattr(self, "_ready", False):
            raise NotReset(self.name)
        return self._u.copy()
