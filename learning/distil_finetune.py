"""Online fine-tuning of a distilled policy (:mod:`learning.distil`), each method an arm on the one trainer.

The start is a distilled policy folder (default ``policies/grasp-distil``): its network (the frozen
linear law plus the MLP, clip output) is the actor, and only the MLP learns. The critics are new:
nothing offline carries a value estimate of this actor. The arms (:data:`METHODS`, the same budget,
references and selection):

``td3``    the paper's TD3 (Fujimoto et al. 2018): clipped double-Q targets with target-policy
           smoothing, delayed actor updates, actor loss −mean Q₁(s, π(s)).
``td3bc``  TD3+BC (Fujimoto & Gu, arXiv 2106.06860) with the teacher as the data: the actor minimises

               L_π = −λ · mean Q₁(s, π(s)) / mean|Q₁(s, π(s))|  +  mean ‖(π(s) − a*(s)) / σ_BC‖²

           over a batch, a*(s) the QP-MPC's label at the visited state s (every online state is labelled
           after its episode, :func:`oracle.labels.label_trajectories`): the BC term pulls toward the
           teacher where the policy goes now, not toward a fixed dataset. σ_BC (``bc_scale``) is 1 V,
           not TD3+BC's action range: this task's precision is hundredths of a volt, and with the
           error in units of V_max the normalised Q term outweighed the BC term so far that the first
           1000 actor updates took the start's angle error from 0.021 % to 0.82 % of stroke.
``iql``    IQL online (Kostrikov et al., arXiv 2110.06169) with a deterministic actor: V fitted as the
           τ-expectile of min(Q₁, Q₂)(s, a) over the replay's actions, Q to r + γ·V(s′), and the actor
           by advantage-weighted regression, mean w·‖(π(s) − a)/V_max‖² with w = min(exp(β·(Q − V)), 100)
           (IQL's clipped weights; a deterministic actor's log-likelihood is this squared error).

Common to every arm (:class:`FinetuneSettings`):

* the env is GraspForce-v2's (the ``"tracking"`` observation) on the paper plant, with the ΔV term in
  the cost (``lambda_dV``) and the reward scaled so that the start's own discounted return is about
  −1: s = (1 − γ)/c̄₀, c̄₀ the start's mean cost per step on the selection references (measured once,
  kept in ``run.json``). A good policy's cost is ~10⁻⁴ a step; unscaled, the critics' targets would be
  far below their initial noise. The terminal penalty is twice the discounted bound (``"discounted"``);
* the critics (2×256 ReLU) read the actor's scaled input z = (o − mean)/std and a/V_max;
* ``critic_warmup`` critic-only updates first (WSRL, Zhou et al., arXiv 2412.07762): the actor is
  released only once the new critics have seen its own transitions;
* exploration: Gaussian noise of ``exploration_std`` volts on both voltages, the one clip at ±V_max;
* selection (:func:`learning.trainer.train_online`): every ``eval_every`` steps on the 12 selection
  references (900–911), by the scaled return, a lost grasp or a loop linearised at
  ``operating_points`` rests with ρ ≥ 1 (or without a rest) ruling a candidate out; the start is
  evaluated first, so a fine-tune that does not beat it keeps it (``start_kept``, :data:`START_KEPT`).
  An actor unchanged since the last selection (the critic-only warm-up) keeps its figures: the
  rollouts and the linearisation are deterministic, so they are not run again.

Files in the run folder: ``run.json`` (settings, start, reward scale), ``checkpoint.pt`` (every
network, optimiser, replay row, label and random state, written atomically after each episode, so
that a resumed run ends equal to an uninterrupted one), ``best/`` (the kept policy as a policy folder),
``result.json``. ``grasp export --run RUN`` writes ``best/`` with its exports and a held-out evaluation.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from grasp_twin.model.atomic import atomic_path, write_json_atomic
from grasp_twin.model.params import GraspParams
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.task.env import GraspForceEnv

from .distil import trainable_copy
from .runs import RunError, check_record, generator_state, set_generator_state
from .taskenv import TaskEnv
from .trainer import (
    ONLINE_SEED_BASE,
    SELECTION_SEEDS,
    Learner,
    Schedule,
    new_state,
    resumed_state,
    run_summary,
    train_online,
)

KIND = "distil-finetune"
METHODS = ("td3", "td3bc", "iql")
CHECKPOINT_FORMAT = 1


class StartError(ValueError):
    """A start that is not a distilled policy, or one that cannot be fine-tuned (it loses a grasp)."""


@dataclass(frozen=True)
class FinetuneSettings:
    """A fine-tuning run from a distilled policy (module docstring)."""

    method: str = "td3bc"
    """The arm: "td3" (the paper's TD3), "td3bc" (TD3+BC toward the teacher's labels) or "iql"."""
    steps: int = setting(15_000, "env steps", min=1, min_inclusive=True, max=100_000_000)
    """Environment steps of the run [control steps of 1 ms]."""
    episode_steps: int = setting(3000, "control steps", min=2, min_inclusive=True, max=1_000_000)
    """Length of an online episode [control steps]."""
    learning_starts: int = setting(3000, "env steps", min=0, min_inclusive=True)
    """Env steps before the first update: the first episode, so that its states are labelled first [–]."""
    batch_size: int = setting(256, "transitions", min=1, min_inclusive=True, max=1_000_000)
    """Transitions per update [–]."""
    critic_lr: float = setting(3e-4, "–", min=0.0, max=0.1)
    """Adam's step size of the critics (and IQL's value network) [–]."""
    actor_lr: float = setting(1e-5, "–", min=0.0, min_inclusive=True, max=0.1)
    """Adam's step size of the actor's MLP once released; small, since the start is already near the
    teacher [–]. 0 keeps the actor as it started."""
    gamma: float = setting(0.99, "per agent step", min=0.0, max=1.0)
    """Discount per agent step [–]."""
    tau: float = setting(0.005, "–", min=0.0, max=1.0, max_inclusive=True)
    """Polyak rate of the target networks [–]."""
    policy_delay: int = setting(2, "updates", min=1, min_inclusive=True, max=1000)
    """Critic updates per actor update (TD3's delay) [–]."""
    target_noise: float = setting(0.2, "V", min=0.0, min_inclusive=True, max=24.0)
    """σ of the target-policy smoothing noise [V] (TD3's 0.2 of the normalised action would be 4.8 V
    here: far outside what this actor ever does)."""
    target_clip: float = setting(0.5, "V", min=0.0, min_inclusive=True, max=24.0)
    """Clip of the target smoothing noise [V]."""
    exploration_std: float = setting(0.5, "V", min=0.0, min_inclusive=True, max=24.0)
    """σ of the Gaussian exploration noise on each voltage [V] (as TD3Settings': 0.05 V moves nothing)."""
    critic_warmup: int = setting(5000, "updates", min=0, min_inclusive=True)
    """First updates that move the critics only (the actor and its target as they started) [–]."""
    bc_lambda: float = setting(2.5, "–", min=0.0, min_inclusive=True, max=1e6)
    """λ of the normalised Q term of td3bc's actor loss (TD3+BC's 2.5; 0: behaviour cloning alone) [–]."""
    bc_scale: float = setting(1.0, "V", min=0.0, max=24.0)
    """σ_BC, the unit of td3bc's label error ‖(π(s) − a*(s))/σ_BC‖² [V] (module docstring)."""
    expectile: float = setting(0.7, "–", min=0.5, min_inclusive=True, max=1.0)
    """τ of IQL's value expectile (IQL's 0.7 for locomotion) [–]."""
    temperature: float = setting(3.0, "–", min=0.0, min_inclusive=True, max=1e3)
    """β of IQL's advantage weights exp(β·(Q − V)) [–]."""
    lambda_dV: float = setting(1e-3, "1/V", min=0.0, min_inclusive=True, max=1.0)
    """Weight of Σ_i |ΔV_i| in the step cost [1/V] (EnvConfig.lambda_dV): at the start's 0.036 V a step
    it weighs about a quarter of the angle term, so smoothness is part of what the critics value."""
    hidden: tuple[int, ...] = (256, 256)
    """Widths of the critics' hidden layers [units]."""
    eval_every: int = setting(3000, "env steps", min=1, min_inclusive=True)
    """Steps between evaluations on the selection references [–]."""
    eval_steps: int = setting(3000, "control steps", min=1, min_inclusive=True, max=1_000_000)
    """Length of a selection episode [control steps]."""
    operating_points: int = setting(5, "points", min=0, min_inclusive=True, max=100)
    """Rests at which each candidate's loop is linearised (0: none, for tests) [points]."""
    seed: int = setting(0, "–", min=0, min_inclusive=True)
    """Seed of the critics' initialisation, the exploration and the minibatches [–]."""

    def __post_init__(self) -> None:
        validate(self)
        if self.method not in METHODS:
            raise SettingError(f"FinetuneSettings.method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if not self.hidden or any(not isinstance(w, int) or w < 1 for w in self.hidden):
            raise SettingError(f"FinetuneSettings.hidden must be widths ≥ 1 [units], got {self.hidden!r}")

    def record(self) -> dict[str, Any]:
        return asdict(self) | {"hidden": list(self.hidden)}


def task_env(settings: FinetuneSettings, reward_scale: float | None) -> TaskEnv:
    """GraspForce-v2's task on the paper plant with this run's cost, scaled by ``reward_scale``."""
    return TaskEnv(
        {
            "observation": "tracking",
            "lambda_dV": settings.lambda_dV,
            "reward_scale": reward_scale,
            "penalty_basis": "discounted",
            "penalty_gamma": settings.gamma,
        },
        GraspParams(),
    )


def start_reward_scale(predict, settings: FinetuneSettings) -> dict[str, float]:
    """s = (1 − γ)/c̄₀ with c̄₀ the start's mean cost per step on the selection references [–]."""
    ev = task_env(settings, None).rollout(predict, SELECTION_SEEDS, settings.eval_steps)
    if not ev["all_survived"]:
        raise StartError("the start loses a grasp on a selection reference: it is not a start to fine-tune")
    cost = -ev["mean_return"] / settings.eval_steps
    if not cost > 0:
        raise StartError(f"the start's mean cost per step is {cost} (reward units): no scale can be derived")
    return {"reward_scale": (1.0 - settings.gamma) / cost, "start_cost_per_step": cost}


# --- networks ---------------------------------------------------------------------------------------
def _mlp(n_in: int, hidden: tuple[int, ...], gen):
    import torch
    from torch import nn

    layers: list[nn.Module] = []
    for w in hidden:
        layers += [nn.Linear(n_in, w), nn.ReLU()]
        n_in = w
    net = nn.Sequential(*layers, nn.Linear(n_in, 1))
    with torch.no_grad():  # initialised from the run's generator, not torch's global one
        for m in net:
            if isinstance(m, nn.Linear):
                bound = 1.0 / np.sqrt(m.in_features)
                m.weight.uniform_(-bound, bound, generator=gen)
                m.bias.uniform_(-bound, bound, generator=gen)
    return net


def trainable_actor(net):
    """A trainable copy of a loaded distilled network: its MLP learns, its linear law stays frozen."""
    actor = trainable_copy(net)
    actor.skip.weight.requires_grad_(False)
    return actor


def predictor(net):
    """One observation [physical units] → the network's voltages [V], float64 (no gradient)."""
    import torch

    def predict(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.as_tensor(np.asarray(obs, np.float32)[None])).numpy()[0].astype(float)

    return predict


class Nets:
    """The actor, the critics, their targets, IQL's value network and the optimisers of one run."""

    def __init__(self, start_net, settings: FinetuneSettings, v_max: float) -> None:
        import torch

        self.gen = torch.Generator().manual_seed(settings.seed)
        self.actor = trainable_actor(start_net)
        self.actor_target = copy.deepcopy(self.actor)
        n_in = int(self.actor.mean.numel()) + 2
        self.q = [_mlp(n_in, settings.hidden, self.gen) for _ in range(2)]
        self.q_target = [copy.deepcopy(q) for q in self.q]
        self.value = _mlp(n_in - 2, settings.hidden, self.gen)
        self.v_max = v_max
        actor_params = [p for p in self.actor.parameters() if p.requires_grad]
        self.actor_opt = torch.optim.Adam(actor_params, lr=settings.actor_lr)
        self.critic_opt = torch.optim.Adam([p for q in self.q for p in q.parameters()], lr=settings.critic_lr)
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=settings.critic_lr)

    def z(self, obs):
        return (obs - self.actor.mean) / self.actor.std

    def qs(self, nets, obs, act):
        import torch

        x = torch.cat([self.z(obs), act / self.v_max], dim=1)
        return [q(x).squeeze(1) for q in nets]

    def modules(self) -> dict[str, Any]:
        return {
            "actor": self.actor,
            "actor_target": self.actor_target,
            "q0": self.q[0],
            "q1": self.q[1],
            "q0_target": self.q_target[0],
            "q1_target": self.q_target[1],
            "value": self.value,
            "actor_opt": self.actor_opt,
            "critic_opt": self.critic_opt,
            "value_opt": self.value_opt,
        }

    def state(self) -> dict[str, Any]:
        return {k: m.state_dict() for k, m in self.modules().items()} | {"torch_gen": self.gen.get_state()}

    def load(self, saved: dict[str, Any]) -> None:
        for k, m in self.modules().items():
            m.load_state_dict(saved[k])
        self.gen.set_state(saved["torch_gen"])


def _soft(target, source, tau: float) -> None:
    import torch

    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.mul_(1.0 - tau).add_(s, alpha=tau)


class Replay:
    """The online transitions, in arrays sized for the whole run, with the teacher's labels of their states."""

    KEYS = ("obs", "act", "rew", "next_obs", "term", "states", "labels")
    """The arrays a checkpoint keeps (their first ``size`` rows)."""

    def __init__(self, n: int, n_obs: int, nx: int) -> None:
        self.obs = np.zeros((n, n_obs), np.float32)
        self.act = np.zeros((n, 2))
        self.rew = np.zeros(n)
        self.next_obs = np.zeros((n, n_obs), np.float32)
        self.term = np.zeros(n, bool)
        self.states = np.zeros((n, nx))
        """The plant state at each transition's start (what the teacher labels) [SI units]."""
        self.labels = np.zeros((n, 2))
        """The teacher's voltages at ``states`` [V], filled when the episode ends."""
        self.size = 0
        self.labelled = 0
        """Rows [0, labelled) have their labels."""

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k)[: self.size] for k in self.KEYS}

    def load(self, saved: dict[str, Any]) -> None:
        n = int(saved["size"])
        for k in self.KEYS:
            getattr(self, k)[:n] = np.asarray(saved[k])
        self.size, self.labelled = n, int(saved["labelled"])


# --- one update --------------------------------------------------------------------------------------
def update_step(nets: Nets, replay: Replay, settings: FinetuneSettings, rng: np.random.Generator, done: int) -> None:
    """One gradient step of the arm's losses (module docstring) on a uniform batch; the actor (and
    the targets of TD3) every ``policy_delay`` updates once ``done`` ≥ ``critic_warmup``."""
    import torch
    import torch.nn.functional as F

    n = replay.labelled if settings.method == "td3bc" else replay.size
    idx = np.sort(rng.integers(0, n, settings.batch_size))
    o, a, r, o2, term = (
        torch.as_tensor(replay.obs[idx]),
        torch.as_tensor(replay.act[idx], dtype=torch.float32),
        torch.as_tensor(replay.rew[idx], dtype=torch.float32),
        torch.as_tensor(replay.next_obs[idx]),
        torch.as_tensor(replay.term[idx], dtype=torch.float32),
    )
    g = settings.gamma
    with torch.no_grad():
        if settings.method == "iql":
            y = r + g * (1.0 - term) * nets.value(nets.z(o2)).squeeze(1)
        else:
            noise = torch.randn(a.shape, generator=nets.gen) * settings.target_noise
            noise = noise.clamp(-settings.target_clip, settings.target_clip)
            a2 = (nets.actor_target(o2) + noise).clamp(-nets.v_max, nets.v_max)
            y = r + g * (1.0 - term) * torch.minimum(*nets.qs(nets.q_target, o2, a2))
    q1, q2 = nets.qs(nets.q, o, a)
    nets.critic_opt.zero_grad()
    (F.mse_loss(q1, y) + F.mse_loss(q2, y)).backward()
    nets.critic_opt.step()

    if settings.method == "iql":
        with torch.no_grad():
            q_min = torch.minimum(*nets.qs(nets.q_target, o, a))
        diff = q_min - nets.value(nets.z(o)).squeeze(1)
        weight = torch.abs(settings.expectile - (diff < 0).float())
        nets.value_opt.zero_grad()
        (weight * diff**2).mean().backward()
        nets.value_opt.step()
        for t, s in zip(nets.q_target, nets.q):
            _soft(t, s, settings.tau)

    if done < settings.critic_warmup or done % settings.policy_delay:
        return
    pi = nets.actor(o)
    if settings.method == "td3":
        loss = -nets.qs(nets.q, o, pi)[0].mean()
    elif settings.method == "td3bc":
        q = nets.qs(nets.q, o, pi)[0]
        bc = (((pi - torch.as_tensor(replay.labels[idx], dtype=torch.float32)) / settings.bc_scale) ** 2).sum(1).mean()
        loss = -settings.bc_lambda * q.mean() / q.abs().mean().detach() + bc
    else:
        with torch.no_grad():
            adv = torch.minimum(*nets.qs(nets.q_target, o, a)) - nets.value(nets.z(o)).squeeze(1)
            w = torch.exp(settings.temperature * adv).clamp(max=100.0)
        loss = (w * (((pi - a) / nets.v_max) ** 2).sum(1)).mean()
    nets.actor_opt.zero_grad()
    loss.backward()
    nets.actor_opt.step()
    if settings.method != "iql":
        for t, s in zip(nets.q_target, nets.q):
            _soft(t, s, settings.tau)
    _soft(nets.actor_target, nets.actor, settings.tau)


# --- selection -----------------------------------------------------------------------------------------
def evaluation(actor, card: dict[str, Any], task: TaskEnv, settings: FinetuneSettings, step: int) -> dict[str, Any]:
    """The greedy actor on the selection references (the scaled return and the figures) and its loop's
    spectral radius at ``operating_points`` rests; ``stable`` only if every point has a rest and ρ < 1."""

    from .policy import PolicyController
    from .selection import selection_figures, spectral_radii

    net = copy.deepcopy(actor).eval()
    ev = task.rollout(predictor(net), SELECTION_SEEDS, settings.eval_steps)
    rec = selection_figures(ev, step) | {"dv_mean_V": float(np.mean([r["dv_mean_V"] for r in ev["episodes"]]))}
    if settings.operating_points:
        ctrl = PolicyController(task.params or GraspParams(), network=(net, {"observation": card["observation"]}))
        radii = spectral_radii(ctrl, task, settings.operating_points)
        radii["stable"] = bool(radii["stable"] and all(r is not None for r in radii["spectral_radii"]))
        rec |= radii
    return rec


def save_policy_folder(folder: Path, actor, start_card: dict[str, Any], extra: dict[str, Any]) -> Path:
    """``folder`` as a policy (weights, then the card: the start's, with how it was fine-tuned), atomically."""
    from .weights import save_weights

    folder.mkdir(parents=True, exist_ok=True)
    net = copy.deepcopy(actor).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    path = save_weights(folder, net)
    card = {k: v for k, v in start_card.items() if k not in ("digests", "evaluation", "export_check", "files")}
    card |= {"stage": KIND, "finetune": extra, "digests": {path.name: hashlib.sha256(path.read_bytes()).hexdigest()}}
    write_json_atomic(folder / "card.json", card, default=str)
    return folder


# --- the run ---------------------------------------------------------------------------------------------
def train_finetune(
    start: str | Path,
    settings: FinetuneSettings,
    out: str | Path,
    stop_after_episodes: int | None = None,
    progress=None,
    teacher_workers: int | None = 1,
) -> dict[str, Any]:
    """Fine-tune the distilled policy at ``start`` into ``out`` (resuming from ``out/checkpoint.pt``)."""
    import torch

    from grasp_twin.oracle.labels import LabelJob, label_trajectories
    from grasp_twin.oracle.qp_mpc import QPMPCSettings

    from .policy import load_policy

    torch.set_num_threads(1)  # one thread: a second one made updates ten times slower on a loaded machine
    out = Path(out)
    policy = load_policy(start)
    if policy.card.get("observation") != "tracking" or not policy.card.get("architecture", {}).get("skip"):
        raise StartError(
            f"{start}: the start must be a distilled policy (the 'tracking' observation with a linear path); "
            f"its card gives observation {policy.card.get('observation')!r}"
        )
    digest = hashlib.sha256((Path(start) / "policy.safetensors").read_bytes()).hexdigest()
    run_file = out / "run.json"
    ckpt = out / "checkpoint.pt"
    net0 = policy.net
    if run_file.exists():  # the scale is the start's, measured once: read, not measured again
        scale = {k: json.loads(run_file.read_text()).get(k) for k in ("reward_scale", "start_cost_per_step")}
    else:
        scale = start_reward_scale(predictor(net0), settings)
    teacher = policy.card.get("teacher", {}).get("settings", {})
    record = {
        "kind": KIND,
        "format": 1,
        "settings": settings.record(),
        "start": {"path": str(start), "digest": digest},
        "teacher": teacher,
    } | scale
    check_record(out, record, resuming=run_file.exists())
    task = task_env(settings, scale["reward_scale"])
    params = GraspParams()
    env = task.make(settings.episode_steps)
    base = cast(GraspForceEnv, env.unwrapped)  # the plant state the teacher labels is read from it
    nets = Nets(net0, settings, params.V_max)
    replay = Replay(settings.steps, policy.observations, base.sim.nx)
    rng = np.random.default_rng(settings.seed)
    batch_rng = np.random.default_rng([settings.seed, 1])
    state = new_state()
    if ckpt.exists():
        saved = torch.load(ckpt, weights_only=True)
        if saved.get("format") != CHECKPOINT_FORMAT:
            raise RunError(f"{ckpt} is not a fine-tuning checkpoint of format {CHECKPOINT_FORMAT}")
        nets.load(saved["nets"])
        replay.load({k: v.numpy() if hasattr(v, "numpy") else v for k, v in saved["replay"].items()})
        set_generator_state(rng, saved["rng"])
        set_generator_state(batch_rng, saved["batch_rng"])
        state = resumed_state(saved["state"])
    qp = QPMPCSettings(**teacher)
    episode_start = [replay.size]
    noise_std = settings.exploration_std
    greedy = predictor(nets.actor)

    def act(obs: np.ndarray) -> np.ndarray:
        replay.states[replay.size] = base.x  # the state the teacher labels: before this step
        return np.clip(greedy(obs) + rng.normal(0.0, noise_std, 2), -params.V_max, params.V_max)

    def record_step(obs, a, r, term, trunc, nxt, ends) -> None:
        i = replay.size
        replay.obs[i], replay.act[i], replay.rew[i], replay.next_obs[i], replay.term[i] = obs, a, r, nxt, term
        replay.size += 1
        if ends:  # the episode's states labelled by the teacher, its warm start chained along them
            lo = episode_start[0]
            seed = ONLINE_SEED_BASE + state["episode"]
            job = LabelJob(seed, 0, replay.states[lo : replay.size])
            replay.labels[lo : replay.size] = label_trajectories(params, [job], qp, workers=teacher_workers)[0]
            replay.labelled = replay.size
            episode_start[0] = replay.size

    def ready() -> bool:
        return (replay.labelled if settings.method == "td3bc" else replay.size) > 0

    def update(step: int) -> None:
        update_step(nets, replay, settings, batch_rng, state["updates"])

    def save_best(ev: dict[str, Any]) -> None:
        kept = ev["step"] == 0
        save_policy_folder(
            out / "best",
            nets.actor,
            policy.card,
            {
                "method": settings.method,
                "step": ev["step"],
                "selection": ev,
                "start": record["start"],
                "is_start": kept,
            },
        )

    def save_checkpoint(st: dict[str, Any]) -> None:
        payload = {
            "format": CHECKPOINT_FORMAT,
            "nets": nets.state(),
            "replay": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in replay.arrays().items()}
            | {"size": replay.size, "labelled": replay.labelled},
            "rng": generator_state(rng),
            "batch_rng": generator_state(batch_rng),
            "state": st,
        }
        with atomic_path(ckpt, suffix=".pt") as tmp:
            torch.save(payload, tmp)

    last: dict[str, Any] = {}

    def evaluate(step: int) -> dict[str, Any]:
        # the rollouts and the linearisation are deterministic: an actor unchanged since the last
        # selection (the critic-only warm-up) has that selection's figures, so they are not run again
        digest = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in nets.actor.parameters())).hexdigest()
        if last.get("digest") == digest:
            return last["record"] | {"step": step, "same_actor_as_step": last["record"]["step"]}
        rec = evaluation(nets.actor, policy.card, task, settings, step)
        last.update(digest=digest, record=rec)
        return rec

    learner = Learner(act, record_step, update, save_best, save_checkpoint, ready=ready)
    schedule = Schedule(settings.steps, settings.learning_starts, settings.eval_every)
    run = train_online(
        learner,
        env,
        schedule,
        state,
        evaluate,
        stop_after_episodes,
        progress,
    )
    result = {"kind": KIND, "method": settings.method} | run_summary(state, run)
    if state["step"] >= settings.steps:
        write_json_atomic(out / "result.json", result)
    return result


__all__ = [
    "KIND",
    "METHODS",
    "FinetuneSettings",
    "StartError",
    "evaluation",
    "start_reward_scale",
    "task_env",
    "train_finetune",
    "update_step",
]
