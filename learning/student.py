"""A privileged teacher and a sensing student: DAgger over the randomised plants, proximal windows in.

The sensorless task's learned controller. Each episode runs on a plant drawn from the randomised
preset (:class:`model.realism.randomize.PlantDistribution`, a new plant per episode) and carries two
views of it:

* the **teacher** (privileged, only on the simulator): a controller of the registry (the PID by
  default) designed on that plant's own parameters and reading its true state through ideal sensors
  of every channel (:class:`model.estimation.estimator.MeasuredState`): jaw angle and grip force
  included;
* the **student**: a network reading a window of the last k slots of the proximal observation
  (``GraspForce``'s "proximal" variant: motor angles, velocities and currents from the realistic
  sensors, and the reference) with the voltage that led to each (:class:`model.task.history.Window`,
  the mechanics a windowed policy runs with in :class:`learning.policy.PolicyController`). It never
  sees the plant's parameters, its state or a distal channel.

Round 0 (behaviour cloning) is the teacher's own episodes; round r ≥ 1 (DAgger, Ross et al., AISTATS
2011) runs the student of round r − 1 mixed with the teacher (the teacher's voltage applied with
probability β_r = β₁·decayʳ⁻¹ per step) and labels every visited state with the teacher's voltage
there, the teacher running alongside on the true state (its integrators follow the visited
trajectory). The data are aggregated; after each round the student is trained on all of it from the
previous round's weights on

    L = mean ‖π(w) − u*‖² + λ_T·mean ‖π(w) − π(w′)‖²        [V²]

(w a window, u* the teacher's label, w′ the window of the next step of the same episode: the
temporal smoothness term of CAPS, Mysore et al., ICRA 2021), then run alone on the selection plants
(a plant seed of their own) × the selection references. **A round that loses a grasp there is never
kept**; of the others the kept one has the lowest force error plus angle error, both in per cent
(of F_ref and of the stroke).

The windows are formed from the voltages *applied* (the teacher's or the student's), as the plant
received them: what the student sees when it runs alone. Inputs are scaled by fixed figures of the
plant distribution, not of the data (:func:`student_scales`): each motor channel centred on its mean
rest value over the distribution's plants and divided by its spread there (or by what the fastest
reference asks, for the velocities), so that every drawn plant's rest lies within a few units.

The start: an episode that starts at the drawn plant's rest holding F_ref exactly tells a student with
a window where F_ref lies on that plant (its motor angles and currents at t = 0), and a student that holds
what it starts with holds the force whatever the plant's force path: measured, a student trained so held
the force to ~1 % on plants whose r_p/r_tip was 6–26 % off nominal, and followed a change of r_tip (which
enters no equation of motion) by 0.1 % where 1.5 % was due. So each episode starts holding F_ref·(1 + ε),
ε ~ U(−s, s) drawn apart from the plant (``start_spread``, :func:`model.task.start.drawn_start_force`), and
the evaluations of a student use the same start (``grasp evaluate --start-spread``).

Plant seeds: the training episodes draw plant (``plant_seed``, i) for episode i of the run, the
selection plants (``selection_plant_seed``, 0 … n − 1). The evaluations' goal plants are plant seed 0
and the estimator's training side plant seed 1: both are refused as training or selection seeds.

Files (``out``), as :mod:`learning.distil`'s: ``run.json`` (kind "student", the settings); per round
``rounds/rNN/data.npz`` (windows, labels, episode index, step; written atomically when all its episodes
are in), ``policy/`` (a windowed policy folder, ``--controller policy:PATH``) and ``selection.json``;
``curve.json`` and ``best.json``. A rerun skips what is on disk and continues (a round's training is a
function of the previous weights, the aggregated data and the seed); other settings are refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import write_json_atomic
from grasp_twin.model.estimation.estimator import MeasuredState
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.parallel import parallel_map
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.sim.simulate import make_simulator
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.model.task.env import ENV_V2, ObservationVariant, observation_labels, observation_mask, observe
from grasp_twin.model.task.history import Window, windowed_episode
from grasp_twin.model.task.loop import Loop
from grasp_twin.model.task.metrics import episode_metrics
from grasp_twin.model.task.start import START_SPREAD_MAX, drawn_start_force
from grasp_twin.oracle.registry import ControllerSpec, parse_controller

from .distil import REFERENCE_RATE_BOUND, InputScale
from .rounds import Rounds, caps_fit, check_plant_seeds, episode_data, fresh_init, lost_then_errors, run_rounds
from .runs import check_record
from .weights import WEIGHTS, Architecture

KIND = "student"
VARIANT: ObservationVariant = "proximal"
SCALE_PLANTS = 64
"""Plants of the distribution (its seed :data:`SCALE_SEED`) whose rests set the input scales [plants]."""
SCALE_SEED = 99
SCALE_THETAS = (-0.3, 0.0, 0.3)
"""Jaw angles of the rests the scales are taken at [rad]."""


@dataclass(frozen=True)
class StudentSettings:
    """A privileged-teacher / sensing-student run (module docstring)."""

    plant: str = "realistic"
    """The randomised preset the episodes' plants are drawn around."""
    plant_spread: float = setting(0.25, "–", min=0.0, max=10.0)
    """Scale of every parameter's stated spread (1: the full stated uncertainty) [–]."""
    sensors: str = "realistic"
    """The student's sensor model (its channels are the proximal ones)."""
    teacher: str = "pid"
    """The teacher, ``NAME[:key=value,…]`` (:func:`oracle.registry.parse_controller`): an oracle of the
    registry designed on each drawn plant's own parameters, reading the true state."""
    history: int = setting(8, "agent steps", min=1, min_inclusive=True, max=64)
    """k, the student's window of (proximal observation, voltage) slots [agent steps]."""
    hidden: tuple[int, ...] = (256, 256)
    """Widths of the student's hidden layers [units]."""
    activation: str = "tanh"
    """Hidden activation, "tanh" or "relu"."""
    teacher_episodes: int = setting(24, "episodes", min=1, min_inclusive=True, max=10_000)
    """Round 0: the teacher's episodes, on training references 0 … n − 1, one plant each [episodes]."""
    rounds: int = setting(8, "rounds", min=0, min_inclusive=True, max=1000)
    """DAgger rounds after behaviour cloning [rounds]."""
    rollouts: int = setting(24, "episodes", min=1, min_inclusive=True, max=10_000)
    """Episodes of each DAgger round, each on a new plant and a new reference [episodes]."""
    beta0: float = setting(0.5, "–", min=0.0, min_inclusive=True, max=1.0, max_inclusive=True)
    """β₁, the teacher's share of the applied steps in round 1 [–]."""
    beta_decay: float = setting(0.5, "–", min=0.0, min_inclusive=True, max=1.0, max_inclusive=True)
    """β_r = β₁·decayʳ⁻¹ [–]."""
    steps: int = setting(3000, "control steps", min=10, min_inclusive=True, max=1_000_000)
    """Episode length [control steps of 1 ms]."""
    updates: int = setting(6000, "updates", min=1, min_inclusive=True, max=10_000_000)
    """Gradient steps of each round's training [updates]."""
    batch: int = setting(256, "samples", min=1, min_inclusive=True, max=1_000_000)
    """Minibatch size [samples]."""
    learning_rate: float = setting(1e-3, "–", min=0.0, max=1.0)
    """Adam's step size at the start of a round, cosine-decayed to 1 % by its end [–]."""
    lambda_T: float = setting(0.1, "–", min=0.0, min_inclusive=True, max=1e6)
    """λ_T, weight of the temporal smoothness term [–]."""
    plant_seed: int = setting(10, "–", min=0, min_inclusive=True, max=2**31 - 1)
    """Seed of the training plants [–]; not 0 or 1 (:data:`RESERVED_PLANT_SEEDS`)."""
    selection_plant_seed: int = setting(3, "–", min=0, min_inclusive=True, max=2**31 - 1)
    """Seed of the selection plants [–]; not 0, 1 or the training seed."""
    selection_plants: int = setting(4, "plants", min=1, min_inclusive=True, max=1000)
    """Selection plants [plants]."""
    selection_seeds: tuple[int, ...] = (900, 901, 902)
    """References the kept round is chosen on, each on every selection plant: apart from the training
    ones (0 …) and the held-out ones (1000 …)."""
    start_spread: float = setting(0.1, "–", min=0.0, min_inclusive=True, max=START_SPREAD_MAX, max_inclusive=True)
    """s: each episode's plant starts at rest holding F_ref·(1 + ε), ε ~ U(−s, s)
    (:func:`model.task.start.drawn_start_force`, drawn per reference and plant) [–]; 0: F_ref exactly, a start
    that tells the student where F_ref lies on the plant (module docstring)."""
    seed: int = setting(0, "–", min=0, min_inclusive=True, max=2**31 - 1)
    """Seed of the initial weights, the minibatches and the mixture's draws [–]."""

    def __post_init__(self) -> None:
        validate(self)
        if self.activation not in ("tanh", "relu"):
            raise SettingError(f'StudentSettings.activation: "tanh" or "relu", got {self.activation!r}')
        check_plant_seeds("StudentSettings", self, self.teacher_episodes + self.rounds * self.rollouts)
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden):
            raise SettingError(f"StudentSettings.hidden: widths ≥ 1 [units], got {list(self.hidden)}")
        self.distribution()  # the preset and the spread: refused here, before any work
        self.teacher_spec()

    def teacher_spec(self) -> ControllerSpec:
        try:
            return parse_controller(self.teacher)
        except ValueError as exc:
            raise SettingError(f"StudentSettings.teacher: {exc}") from None

    def distribution(self) -> PlantDistribution:
        try:
            return PlantDistribution(self.plant, spread_scale=self.plant_spread)
        except ValueError as exc:
            raise SettingError(f"StudentSettings.plant / plant_spread: {exc}") from None

    def record(self) -> dict[str, Any]:
        return asdict(self) | {"hidden": list(self.hidden), "selection_seeds": list(self.selection_seeds)}

    def beta(self, r: int) -> float:
        return 1.0 if r == 0 else self.beta0 * self.beta_decay ** (r - 1)

    def episodes(self, r: int) -> range:
        """The episode indices of round r: each its reference seed and its plant's index [–]."""
        if r == 0:
            return range(self.teacher_episodes)
        start = self.teacher_episodes + (r - 1) * self.rollouts
        return range(start, start + self.rollouts)


def student_labels(history: int) -> list[tuple[str, str]]:
    """(name, unit) of the window's entries, oldest slot first: each slot the proximal observation and the
    voltage that led to it (``name[-j]``: j steps before the latest)."""
    slot = observation_labels(VARIANT) + [("V_1", "V"), ("V_2", "V")]
    return [(f"{n}[-{history - 1 - i}]", u) for i in range(history) for n, u in slot]


@dataclass(frozen=True)
class StudentScale(InputScale):
    """An entry's centre and scale: the network reads (w − shift) / scale."""

    shift: float = 0.0
    """[the entry's unit]"""


def student_scales(settings: StudentSettings) -> list[StudentScale]:
    """The window's fixed input scales, from the plant distribution and the references' bounds (module
    docstring): the rests of :data:`SCALE_PLANTS` plants of the distribution (seed :data:`SCALE_SEED`) at the
    jaw angles :data:`SCALE_THETAS` holding F_ref; a motor angle, current or voltage centred on its mean
    there and divided by its standard deviation (at least 1 V for a voltage); a velocity by the motor's
    speed at the references' fastest rate on the preset's nominal model; the reference's entries by
    their bounds."""
    from .distil import REFERENCE_ANGLE_BOUND

    dist = settings.distribution()
    plants = dist.samples(SCALE_SEED, SCALE_PLANTS)
    names = STATE_NAMES
    rests = []
    for plant in plants:
        for th in SCALE_THETAS:
            eq = equilibrium(plant.params, theta_g=th, options=plant.options)
            x, u = np.asarray(eq.x, float), np.asarray(eq.u, float)
            rests.append(
                {n: x[names.index(n)] for n in ("theta_m1", "theta_m2", "I_1", "I_2")} | {"V_1": u[0], "V_2": u[1]}
            )
    ff = Feedforward(dist.nominal.params)
    x_fast = ff.at(0.0, REFERENCE_RATE_BOUND)[0]
    why_rest = f"mean and spread of the rest value over {SCALE_PLANTS} plants of the distribution"
    table: dict[str, tuple[float, float, str]] = {
        "theta_ref": (0.0, REFERENCE_ANGLE_BOUND, "the references' largest |θ_ref|"),
        "theta_ref_rate": (0.0, REFERENCE_RATE_BOUND, "the references' fastest rate"),
    }
    for n in ("omega_m1", "omega_m2"):
        table[n] = (0.0, float(abs(x_fast[names.index(n)])), "the motor's speed at the references' fastest rate")
    for n in ("theta_m1", "theta_m2", "I_1", "I_2", "V_1", "V_2"):
        v = np.array([r[n] for r in rests])
        spread = float(v.std())
        table[n] = (float(v.mean()), max(spread, 1.0) if n.startswith("V") else spread, why_rest)
    out = []
    for name, unit in student_labels(settings.history):
        base = name.split("[")[0]
        shift, scale, why = table[base]
        out.append(StudentScale(name, unit, scale, why, shift))
    return out


def architecture(settings: StudentSettings) -> Architecture:
    return Architecture(
        inputs=len(student_labels(settings.history)),
        hidden=tuple(settings.hidden),
        outputs=2,
        activation=settings.activation,  # type: ignore[arg-type]
        output="clip",
    )


# --- an episode: the student's view and the teacher's ------------------------------------------
@dataclass(frozen=True)
class EpisodeJob:
    settings: dict[str, Any]
    """The run's settings record."""
    plant_seed: int
    plant_index: int
    reference_seed: int
    beta: float
    """The teacher's share of the applied steps (1: the teacher alone; 0: the student alone)."""
    policy: str | None
    """The student's policy folder; None: the teacher alone."""
    mix_seed: int
    label: bool = True
    """Whether the teacher runs (labels); False: the student alone, for selection."""


def sensor_seed(job: EpisodeJob) -> int:
    """The seed of the student's sensors in an episode: one per (plant seed, plant, reference) [–], the
    integer whose 32-bit words they are (``default_rng`` of it draws as ``default_rng([seed, plant,
    reference])`` does), so that a policy's episode can be replayed by the harness's ``sensor_seed``."""
    return int(job.plant_seed) + (int(job.plant_index) << 32) + (int(job.reference_seed) << 64)


def run_episode(job: EpisodeJob) -> dict[str, Any]:
    """One episode (module docstring): the windows the student saw, the teacher's labels, the metrics."""
    from grasp_twin.oracle.registry import make_controller

    from .policy import load_policy

    settings = StudentSettings(**_settings_args(job.settings))
    dist = settings.distribution()
    plant = dist.plant(job.plant_seed, job.plant_index)
    p = plant.params
    model = plant.model()
    ref = reference_from_seed(job.reference_seed)
    sim = make_simulator("c", model=model)
    sens = SensorSpec(name=settings.sensors, channels="proximal").build(model)
    sens.reset(np.random.default_rng(sensor_seed(job)))
    F0 = drawn_start_force(p.F_ref, settings.start_spread, job.reference_seed, job.plant_index)
    x0 = np.asarray(equilibrium(p, theta_g=float(ref(0.0)), force=F0, options=plant.options).x, dtype=float)
    loop = Loop(sim, sens, x0, p.F_ref, p.V_max)
    ideal = SensorSpec().build(model)
    truth = MeasuredState(STATE_NAMES, ideal.channels)
    x_t = truth.reset(ideal.measure(x0))
    teacher = None
    if job.label or job.policy is None:
        teacher = make_controller(settings.teacher_spec(), p)  # privileged: the plant's own parameters
        teacher.reset(ref, x_t)
    net = load_policy(job.policy).net if job.policy is not None else None
    if net is not None:
        import torch  # on first use (seconds to import), once an episode, not a step
    mask = observation_mask(VARIANT)
    window = Window(settings.history, int(mask.sum()), 2)
    rng = np.random.default_rng(job.mix_seed)
    obs, applied, labels = [], [], []
    jaw = model.index("theta_g")
    F, TH = [loop.F_g], [x0[jaw]]
    o = observe(loop.y, 0, ref, p.F_ref, mask)[0]
    w = window.reset(o)
    obs.append(o)
    survived = True
    for k in range(settings.steps):
        u_t = np.asarray(teacher.act(x_t, k), dtype=float) if teacher is not None else None
        u = u_t
        if net is not None and (u_t is None or rng.random() >= job.beta):
            with torch.no_grad():
                u = net(torch.from_numpy(w[None])).numpy()[0].astype(float)
        assert u is not None
        step = loop.step(u)
        if step.diverged is not None:
            survived = False
            break
        applied.append(step.u)
        if u_t is not None:
            labels.append(u_t)
        F.append(step.F_g)
        TH.append(step.x[jaw])
        if step.end is not None:
            survived = False
            break
        o = observe(step.y, k + 1, ref, p.F_ref, mask)[0]
        obs.append(o)
        w = window.push(o, step.u)
        x_t = truth.update(ideal.measure(step.x), step.u)
    n = len(applied)
    t = np.arange(n + 1) * 1e-3
    m = episode_metrics(np.array(F)[1:], np.array(TH)[1:], ref(t)[1:], p.F_ref, survived, np.array(applied), p.V_max)
    out: dict[str, Any] = {"metrics": m.to_dict(), "survived": survived}
    if job.label:
        if len(obs) == n:  # ended: no observation after the last step
            obs.append(obs[-1])
        W = windowed_episode(np.array(obs[: n + 1]), np.array(applied).reshape(n, 2), settings.history)[:n]
        out |= {"obs": W, "labels": np.array(labels[:n], dtype=np.float32).reshape(n, 2), "k": np.arange(n)}
    return out


def _settings_args(record: dict[str, Any]) -> dict[str, Any]:
    return record | {"hidden": tuple(record["hidden"]), "selection_seeds": tuple(record["selection_seeds"])}


def gather(
    settings: StudentSettings, r: int, policy: Path | None, workers: int | None, ray_address: str | None
) -> dict[str, np.ndarray]:
    """Round r's labelled episodes, aggregated: windows, labels, episode index, step, survival."""
    beta = settings.beta(r)
    jobs = [
        EpisodeJob(
            settings.record(),
            settings.plant_seed,
            i,
            i,
            beta,
            None if policy is None else str(policy),
            settings.seed * 100_003 + i,
        )
        for i in settings.episodes(r)
    ]
    eps = parallel_map(run_episode, jobs, workers, ray_address)
    return episode_data(settings.episodes(r), eps)


def select(policy: Path, settings: StudentSettings, workers: int | None, ray_address: str | None) -> dict[str, Any]:
    """The student alone on the selection plants × references: mean force and angle errors, grasps lost."""
    jobs = [
        EpisodeJob(settings.record(), settings.selection_plant_seed, i, s, 0.0, str(policy), 0, label=False)
        for i in range(settings.selection_plants)
        for s in settings.selection_seeds
    ]
    eps = parallel_map(run_episode, jobs, workers, ray_address)
    ms = [e["metrics"] for e in eps]
    return {
        "force_err_mean_pct": float(np.mean([m["force_err_mean_pct"] for m in ms])),
        "force_err_max_N": float(np.mean([m["force_err_max_N"] for m in ms])),
        "angle_err_pct": float(np.mean([m["angle_err_pct"] for m in ms])),
        "dv_mean_V": float(np.mean([m["dv_mean_V"] for m in ms])),
        "lost": int(sum(not e["survived"] for e in eps)),
        "episodes": len(eps),
    }


score = lost_then_errors


def new_network(settings: StudentSettings):
    import torch

    from .weights import network

    torch.manual_seed(settings.seed)
    net = fresh_init(network(architecture(settings)))
    scales = student_scales(settings)
    V_max = settings.distribution().nominal.params.V_max
    with torch.no_grad():
        net.mean.copy_(torch.as_tensor([s.shift for s in scales], dtype=torch.float32))
        net.std.copy_(torch.as_tensor([s.scale for s in scales], dtype=torch.float32))
        net.low.fill_(-V_max)
        net.high.fill_(V_max)
    return net


def train_round(net, data: dict[str, np.ndarray], settings: StudentSettings, r: int) -> dict[str, float]:
    """``settings.updates`` Adam steps of the module docstring's loss on ``data``; minibatches from a
    generator seeded by (seed, r)."""
    s = settings
    fit = caps_fit(net, data, s.updates, s.batch, s.learning_rate, s.lambda_T, s.seed * 1_000 + r)
    return {"action_mse_V2": fit.pop("fit"), "temporal_V2": fit.pop("temporal")} | fit


def save_policy(folder: Path, net, settings: StudentSettings, extra: dict[str, Any]) -> Path:
    """``folder`` as a windowed policy (``card.json`` and ``policy.safetensors``), atomically, the card last."""
    import hashlib

    from .weights import save_weights

    folder.mkdir(parents=True, exist_ok=True)
    path = save_weights(folder, net)
    arch = architecture(settings)
    card = {
        "stage": KIND,
        "observation": VARIANT,
        "history": settings.history,
        "env": {
            "id": ENV_V2,
            "observation": VARIANT,
            "sensors": settings.sensors,
            "plant": settings.plant,
            "plant_spread": settings.plant_spread,
        },
        "action": "volts [V_1, V_2], saturated at ±V_max",
        "architecture": arch.record(),
        "observation_size": arch.inputs,
        "parameters": sum(int(p.numel()) for p in net.parameters()),
        "input_scales": [asdict(s) for s in student_scales(settings)],
        "teacher": {
            "controller": settings.teacher,
            "privileged": "designed on each drawn plant's parameters, reading its true state (ideal sensors)",
        },
        "digests": {WEIGHTS: hashlib.sha256(path.read_bytes()).hexdigest()},
    } | extra
    write_json_atomic(folder / "card.json", card)
    return folder


def train_student(
    settings: StudentSettings,
    out: str | Path,
    workers: int | None = None,
    ray_address: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the DAgger of the module docstring into ``out`` (:func:`learning.rounds.run_rounds`);
    returns the curve and the kept round."""
    out = Path(out)
    record = {"kind": KIND, "format": 1, "settings": settings.record()}
    check_record(out, record, resuming=(out / "run.json").exists())
    rounds = Rounds(
        count=settings.rounds + 1,
        gather=lambda r, prev: gather(settings, r, prev, workers, ray_address),
        new_network=lambda _agg: new_network(settings),
        train=lambda net, agg, r: train_round(net, agg, settings, r),
        save=lambda folder, net, r: save_policy(folder, net, settings, {"round": r}),
        select=lambda folder: select(folder, settings, workers, ray_address),
        score=score,
        beta=settings.beta,
        episodes=lambda r: len(settings.episodes(r)),
        line=_line,
        kept=lambda best: best["score"][0] == 0,
    )
    return run_rounds(out, rounds, log or (lambda _line: None))


def _line(e: dict[str, Any]) -> str:
    s = e["selection"]
    return (
        f"round {e['round']:2d}  β {e['beta']:.3f}  labels {e['labels_total']:8d}  "
        f"held {e['rollouts_held']}/{e['episodes']}  "
        f"fit {e['fit']['action_mse_V2']:.3g} V²  selection: force {s['force_err_mean_pct']:.3g} %  "
        f"max {s['force_err_max_N']:.3g} N  angle {s['angle_err_pct']:.3g} %  |ΔV| {s['dv_mean_V']:.3g} V  "
        f"lost {s['lost']}/{s['episodes']}"
    )


__all__ = [
    "KIND",
    "EpisodeJob",
    "StudentScale",
    "StudentSettings",
    "run_episode",
    "select",
    "sensor_seed",
    "student_labels",
    "student_scales",
    "train_student",
]
