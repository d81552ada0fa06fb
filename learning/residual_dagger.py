"""A residual on the PID's setpoints (force and jaw), learned by DAgger from a privileged label.

The sensorless task's second learned arm. The controller is :mod:`learning.residual`'s setpoint
residual, run as it is everywhere (``--controller residual:PATH``): the PID designed on the nominal
model, on the adaptive EKF's estimate from proximal-only sensors, its force setpoint and (target
"setpoints", the default) its jaw reference moved by a network reading a window of (o, previous
correction) slots,

    F*_k = F_ref + ΔF_max·a_1,k,   θ*_k = θ_ref(t_k) + Δθ_max·a_2,k,   a_k = π(w_k) ∈ [−1, 1]².

What is new is how π is learnt: not by reinforcement (:mod:`learning.residual_train`) but by
regression on a label that only the simulator knows. The base holds, at quasi-steady state, a force
F = F_ref + g·(F* − F_ref) + b, with b the bias of the estimator's force path on this plant and g ≈ 1
the plant's force per setpoint newton over the design model's. The setpoint that would have held
F_ref is then F_ref − b/g; with g = 1 the label of step k is

    a*_k = clip( a_k − (F_k+1 − F_ref)/ΔF_max, −1, 1 )        [–]

(F_k+1 the true force after the step): the applied setpoint minus the surplus it produced; and the
jaw's likewise, a*_2,k = clip(a_2,k − (θ_g,k+1 − θ_ref,k+1)/Δθ_max, −1, 1), since the base holds its
estimate θ̂_g on θ* and the true jaw sits off it by the estimate's error. Each is a
function of what the loop visited and bounded, unlike a privileged controller's voltage, whose high
gains on errors the student cannot see saturate its labels (``docs/results/sensorless.md``); and
where g ≠ 1 the rounds' fixed point a = −b/(g·ΔF_max) is still the right one (each round moves a by
(1 − g) of its error). Round 0 labels the base alone (a = 0); round r ≥ 1 runs the residual of round
r − 1 alone and labels what it visits (DAgger, Ross et al., AISTATS 2011, with β = 0: the base keeps
the loop stable whatever the correction, so no mixing is needed to stay near the data). The data
are aggregated; each round trains on all of it from the previous round's weights on

    L = mean (π(w) − a*)² + λ_T·mean (π(w) − π(w′))²        [–]

(w′ the next window of the same episode: CAPS's temporal term), then runs alone on the selection
plants × references; a round that loses a grasp there is never kept, then the lowest force plus
angle error (per cent) is.

Plants, start and seeds as :mod:`learning.student`'s: a new plant per episode from the randomised
preset (training plant seed ``plant_seed``, selection ``selection_plant_seed``; 0 and 1, the
evaluations' plants, refused), each episode starting at rest holding F_ref·(1 + ε)
(:func:`model.task.start.drawn_start_force`), since a window that starts at F_ref exactly learns
where F_ref lies. The inputs are standardised by the round-0 data (the base alone), fixed for the run.

Files as the other DAgger runs' (:mod:`learning.rounds`): ``run.json`` (kind "residual-dagger");
per round ``data.npz``, ``policy/`` (a residual folder, its card naming the estimator it was trained
on) and ``selection.json``; ``curve.json``, ``best.json``. A rerun resumes; other settings are refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.parallel import parallel_map
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.task.metrics import episode_metrics
from grasp_twin.model.task.start import START_SPREAD_MAX, drawn_start_force

from .residual import ResidualConfig, ResidualEnv, load_residual, make_residual_env, save_residual
from .rounds import Rounds, caps_fit, check_plant_seeds, episode_data, fresh_init, lost_then_errors, run_rounds
from .runs import check_record
from .weights import Architecture

KIND = "residual-dagger"
STD_FLOOR = 1e-6
"""An input that does not move in the round-0 data is divided by 10⁻⁶·(1 + |mean|) [its unit]."""


@dataclass(frozen=True)
class ResidualDaggerSettings:
    """A force-setpoint residual learned by DAgger from the privileged label (module docstring)."""

    plant: str = "realistic"
    """The randomised preset the episodes' plants are drawn around."""
    plant_spread: float = setting(0.25, "–", min=0.0, max=10.0)
    """Scale of every parameter's stated spread (1: the full stated uncertainty) [–]."""
    sensors: str = "realistic"
    """The sensor model (proximal channels)."""
    scale_weight: float = setting(0.74, "–", min=0.0, min_inclusive=True, max=1.0)
    """The adaptive EKF's ``scale_weight`` (the base's estimator, ``ekf-adaptive``) [–]."""
    target: Literal["force", "setpoints"] = "setpoints"
    """What the correction moves: the force setpoint, or the force setpoint and the jaw's reference."""
    delta_f_max: float = setting(2.5, "N", min=0.0, max=2.5)
    """ΔF_max, the bound of the setpoint's correction [N]; at most 2.5 N, the env's force band."""
    delta_theta_max: float = setting(0.1, "rad", min=0.0, max=0.5)
    """Δθ_max, the bound of the jaw reference's correction [rad] (target "setpoints")."""
    history: int = setting(4, "agent steps", min=1, min_inclusive=True, max=64)
    """k, the window of (o, previous correction) slots [agent steps]."""
    hidden: tuple[int, ...] = (64, 64)
    """Widths of the hidden layers [units] (tanh)."""
    base_episodes: int = setting(48, "episodes", min=1, min_inclusive=True, max=10_000)
    """Round 0: the base alone, on training references 0 … n − 1, one plant each [episodes]."""
    rounds: int = setting(3, "rounds", min=0, min_inclusive=True, max=1000)
    """DAgger rounds after round 0 [rounds]."""
    rollouts: int = setting(32, "episodes", min=1, min_inclusive=True, max=10_000)
    """Episodes of each DAgger round, each on a new plant and reference [episodes]."""
    steps: int = setting(1000, "control steps", min=10, min_inclusive=True, max=1_000_000)
    """Length of a training episode [control steps of 1 ms]: shorter than the evaluations' so that the
    same compute sees more plants (the label's relation does not depend on the time)."""
    selection_steps: int = setting(3000, "control steps", min=10, min_inclusive=True, max=1_000_000)
    """Length of a selection episode [control steps of 1 ms], the evaluations' 3 s."""
    updates: int = setting(4000, "updates", min=1, min_inclusive=True, max=10_000_000)
    """Gradient steps of each round's training [updates]."""
    batch: int = setting(256, "samples", min=1, min_inclusive=True, max=1_000_000)
    """Minibatch size [samples]."""
    learning_rate: float = setting(1e-3, "–", min=0.0, max=1.0)
    """Adam's step size at the start of a round, cosine-decayed to 1 % by its end [–]."""
    lambda_T: float = setting(10.0, "–", min=0.0, min_inclusive=True, max=1e6)
    """λ_T, weight of the temporal smoothness term [–]: high, so that the correction moves slowly (a bias
    of the plant, not the label's step-to-step noise from the jaw's friction)."""
    plant_seed: int = setting(10, "–", min=0, min_inclusive=True, max=2**31 - 1)
    """Seed of the training plants [–]; not 0 or 1."""
    selection_plant_seed: int = setting(3, "–", min=0, min_inclusive=True, max=2**31 - 1)
    """Seed of the selection plants [–]; not 0, 1 or the training seed."""
    selection_plants: int = setting(4, "plants", min=1, min_inclusive=True, max=1000)
    """Selection plants [plants]."""
    selection_seeds: tuple[int, ...] = (900, 901, 902)
    """References of the selection, each on every selection plant: apart from the training ones (0 …)
    and the held-out ones (1000 …)."""
    start_spread: float = setting(0.1, "–", min=0.0, min_inclusive=True, max=START_SPREAD_MAX, max_inclusive=True)
    """s: each episode starts at rest holding F_ref·(1 + ε), ε ~ U(−s, s) [–]."""
    seed: int = setting(0, "–", min=0, min_inclusive=True, max=2**31 - 1)
    """Seed of the initial weights and the minibatches [–]."""

    def __post_init__(self) -> None:
        validate(self)
        check_plant_seeds("ResidualDaggerSettings", self, self.base_episodes + self.rounds * self.rollouts)
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden):
            raise SettingError(f"ResidualDaggerSettings.hidden: widths ≥ 1 [units], got {list(self.hidden)}")
        try:
            PlantDistribution(self.plant, spread_scale=self.plant_spread)
        except ValueError as exc:
            raise SettingError(f"ResidualDaggerSettings.plant / plant_spread: {exc}") from None

    def record(self) -> dict[str, Any]:
        return asdict(self) | {"hidden": list(self.hidden), "selection_seeds": list(self.selection_seeds)}

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> ResidualDaggerSettings:
        tuples: dict[str, Any] = {
            "hidden": tuple(record["hidden"]),
            "selection_seeds": tuple(record["selection_seeds"]),
        }
        return cls(**(record | tuples))

    def config(self) -> ResidualConfig:
        """The residual it trains: the PID's setpoints, x̂ and u_base in o, a window."""
        return ResidualConfig(
            base="pid",
            target=self.target,
            delta_f_max=self.delta_f_max,
            delta_theta_max=self.delta_theta_max,
            history=self.history,
        )

    def estimator(self) -> EstimatorSpec:
        return EstimatorSpec("ekf-adaptive", scale_weight=self.scale_weight, structure=self.plant)

    def env(self, steps: int) -> ResidualEnv:
        return make_residual_env(
            self.config(),
            self.estimator(),
            plant_preset=self.plant,
            plant_spread=None,  # each episode's plant is given at reset
            sensors=SensorSpec(self.sensors, "proximal"),
            max_steps=steps,
        )

    def episodes(self, r: int) -> range:
        """Round r's episode indices: each its reference seed and its plant's index [–]."""
        if r == 0:
            return range(self.base_episodes)
        start = self.base_episodes + (r - 1) * self.rollouts
        return range(start, start + self.rollouts)


def label(a: float, error: float, bound: float) -> float:
    """a* = clip(a − e/bound, −1, 1): the normalised setpoint that would have held the reference (module
    docstring), from the applied one a [–] and the true error after the step (F − F_ref [N] with ΔF_max [N],
    or θ_g − θ_ref [rad] with Δθ_max [rad])."""
    return float(np.clip(a - error / bound, -1.0, 1.0))


@dataclass(frozen=True)
class EpisodeJob:
    settings: dict[str, Any]
    plant_seed: int
    plant_index: int
    reference_seed: int
    policy: str | None
    """A residual folder; None: the base alone (a = 0)."""
    label: bool = True


def run_episode(job: EpisodeJob) -> dict[str, Any]:
    """One episode in the residual's env: the windows, the labels, the metrics."""
    s = ResidualDaggerSettings.from_record(job.settings)
    plant = PlantDistribution(s.plant, spread_scale=s.plant_spread).plant(job.plant_seed, job.plant_index)
    p = plant.params
    steps = s.steps if job.label else s.selection_steps
    env, n_a = s.env(steps), s.config().action_size
    ref = reference_from_seed(job.reference_seed)
    F0 = drawn_start_force(p.F_ref, s.start_spread, job.reference_seed, job.plant_index)
    seed = int(np.random.SeedSequence([job.plant_seed, job.plant_index, job.reference_seed]).generate_state(1)[0])
    obs, info = env.reset(seed=seed, options={"params": p, "reference": ref, "start_force": F0})
    net = load_residual(job.policy).net if job.policy is not None else None
    if net is not None:
        import torch  # on first use, once an episode
    W, labels, F, TH, U = [], [], [], [], []
    survived = True
    bounds = (s.delta_f_max, s.delta_theta_max)
    for _k in range(steps):
        if net is None:
            a = np.zeros(n_a)
        else:
            with torch.no_grad():
                a = net(torch.from_numpy(np.asarray(obs, np.float32)[None])).numpy()[0].astype(float)
        nxt, _r, terminated, truncated, info = env.step(a)
        W.append(obs)
        errors = (info["force_err"], info["angle_err"])
        labels.append([label(float(a[i]), float(errors[i]), bounds[i]) for i in range(n_a)])
        F.append(info["F_g"])
        TH.append(info["theta_ref"] + info["angle_err"])
        U.append(info["u"])
        obs = nxt
        if terminated:
            survived = False
            break
        if truncated:
            break
    n = len(F)
    t = np.arange(1, n + 1) * 1e-3
    m = episode_metrics(np.array(F), np.array(TH), ref(t), p.F_ref, survived, np.array(U), p.V_max)
    out: dict[str, Any] = {"metrics": m.to_dict(), "survived": survived}
    if job.label:
        out |= {
            "obs": np.array(W, dtype=np.float32),
            "labels": np.array(labels, dtype=np.float32).reshape(n, n_a),
            "k": np.arange(n),
        }
    return out


def gather(s: ResidualDaggerSettings, r: int, policy: Path | None, workers: int | None, ray: str | None):
    """Round r's labelled episodes, aggregated."""
    jobs = [EpisodeJob(s.record(), s.plant_seed, i, i, None if policy is None else str(policy)) for i in s.episodes(r)]
    eps = parallel_map(run_episode, jobs, workers, ray)
    return episode_data(s.episodes(r), eps)


def select(policy: Path, s: ResidualDaggerSettings, workers: int | None, ray: str | None) -> dict[str, Any]:
    """The residual alone on the selection plants × references: mean errors and grasps lost."""
    jobs = [
        EpisodeJob(s.record(), s.selection_plant_seed, i, ref, str(policy), label=False)
        for i in range(s.selection_plants)
        for ref in s.selection_seeds
    ]
    ms = [(e["metrics"], e["survived"]) for e in parallel_map(run_episode, jobs, workers, ray)]
    names = ("force_err_mean_pct", "force_err_max_N", "angle_err_pct", "dv_mean_V")
    mean = {k: float(np.mean([m[k] for m, _ in ms])) for k in names}
    return mean | {"lost": int(sum(not ok for _, ok in ms)), "episodes": len(ms)}


score = lost_then_errors


def architecture(s: ResidualDaggerSettings) -> Architecture:
    n = len(s.config().labels("proximal"))
    outputs = s.config().action_size
    return Architecture(inputs=n, hidden=tuple(s.hidden), outputs=outputs, activation="tanh", output="unit")


def new_network(s: ResidualDaggerSettings, data: dict[str, np.ndarray]):
    """A fresh network, standardised by the round-0 data; its last layer zero (π ≡ 0: the base exactly)."""
    import torch

    from .weights import network

    torch.manual_seed(s.seed)
    net = fresh_init(network(architecture(s)))
    mean = data["obs"].astype(np.float64).mean(0)
    std = np.maximum(data["obs"].astype(np.float64).std(0), STD_FLOOR * (1 + np.abs(mean)))
    with torch.no_grad():
        net.mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        net.std.copy_(torch.as_tensor(std, dtype=torch.float32))
        net.head.weight.zero_()
        net.head.bias.zero_()
    return net


def train_round(net, data: dict[str, np.ndarray], s: ResidualDaggerSettings, r: int) -> dict[str, float]:
    """``updates`` Adam steps of the module docstring's loss (the mean over both setpoints); minibatches seeded
    by (seed, r)."""
    fit = caps_fit(net, data, s.updates, s.batch, s.learning_rate, s.lambda_T, s.seed * 1_000 + r, sum_outputs=False)
    return {"label_mse": fit.pop("fit")} | fit


def save_round(folder: Path, net, s: ResidualDaggerSettings, r: int) -> Path:
    """The round's residual folder; its card names the estimator it was trained on (the controller refuses
    another) and how it was made."""
    training = {
        "method": "DAgger on the privileged setpoint label (learning.residual_dagger)",
        "settings": s.record(),
        "round": r,
        "estimator": asdict(s.estimator()),
    }
    return save_residual(folder, net, s.config(), "proximal", {"stage": KIND, "training": training})


def load_round(folder: Path):
    """A saved round's network, trainable (for the next round)."""
    from .rounds import trainable_copy

    return trainable_copy(load_residual(folder).net)


def train_residual_dagger(
    s: ResidualDaggerSettings,
    out: str | Path,
    workers: int | None = None,
    ray_address: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the DAgger of the module docstring into ``out``; returns the curve and the kept round."""
    out = Path(out)
    record = {"kind": KIND, "format": 1, "settings": s.record()}
    check_record(out, record, resuming=(out / "run.json").exists())
    rounds = Rounds(
        count=s.rounds + 1,
        gather=lambda r, prev: gather(s, r, prev, workers, ray_address),
        new_network=lambda agg: new_network(s, agg),
        train=lambda net, agg, r: train_round(net, agg, s, r),
        save=lambda folder, net, r: save_round(folder, net, s, r),
        select=lambda folder: select(folder, s, workers, ray_address),
        score=score,
        beta=lambda r: 0.0,
        episodes=lambda r: len(s.episodes(r)),
        line=_line,
        kept=lambda best: best["score"][0] == 0,
        load=load_round,
    )
    return run_rounds(out, rounds, log or (lambda _line: None))


def _line(e: dict[str, Any]) -> str:
    sel = e["selection"]
    return (
        f"round {e['round']:2d}  labels {e['labels_total']:8d}  held {e['rollouts_held']}/{e['episodes']}  "
        f"fit {e['fit']['label_mse']:.3g}  selection: force {sel['force_err_mean_pct']:.3g} %  "
        f"max {sel['force_err_max_N']:.3g} N  angle {sel['angle_err_pct']:.3g} %  |ΔV| {sel['dv_mean_V']:.3g} V  "
        f"lost {sel['lost']}/{sel['episodes']}"
    )


__all__ = [
    "KIND",
    "EpisodeJob",
    "ResidualDaggerSettings",
    "label",
    "run_episode",
    "select",
    "train_residual_dagger",
]
