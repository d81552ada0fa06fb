"""Offline IQL (d3rlpy) on the oracle dataset, with checkpoints that resume exactly.

Minari → d3rlpy: d3rlpy's own ``get_minari`` misaligns every episode after the first (it
concatenates the N + 1 observations of each episode but splits by the N flags), so the
conversion here takes ``observations[:-1]``, the actions, rewards and per-step
termination / truncation flags of each episode, clearing a truncation where the episode
also terminated (d3rlpy refuses a step that is both); :func:`check_alignment` verifies it.

Scalers: observations standardised with mean and std computed by NumPy (d3rlpy's own fit
loops in Python per transition); actions min-max scaled with the actuator bounds ±V_max.

Discount by time, not by step: ``IQLSettings.discount_horizon`` τ_γ [s] gives γ = exp(−Δt/τ_γ) per
transition of Δt (:func:`grasp_twin.model.task.env.discount`); the datasets record every control
step, so Δt = 1 ms. τ_γ = 0.1 s (γ = 0.99005, the paper's 0.99 to 5·10⁻⁵): long against the
plant's fast dynamics (electrical 0.1 ms, motors 5 ms, the jaw's ring-down 4 ms) and the
oracles' 5 ms look-ahead, short against the 3 s episode; the reward is dense (every step),
so nothing delayed needs a longer horizon, and τ_γ = 1 s would make the targets ten times
larger. Stating it in seconds keeps the task the same when the agent's step changes
(``EnvConfig.action_repeat``): γ per step would silently shorten or lengthen the horizon.

n-step returns (``IQLSettings.n_steps`` = n, d3rlpy's ``MultiStepTransitionPicker``): the
critic's target is Σ_{i<n} γ^i·r_{t+i} + γ^n·V(s_{t+n}) (the episode's end cuts it short),
so one update carries the value n ms back instead of 1 ms (Q-learning slows as the time
step shrinks: Tallec et al., arXiv 1901.09732). The n − 1 later actions are the data's (the
oracle's), which suits IQL, whose critics evaluate the data's policy anyway.
Measured in docs/results/learning.md ("How fast IQL's critic learns at each time scale"); the default stays n = 1.

Resuming: every ``checkpoint_every`` updates the model (weights and optimiser states,
with its configuration and scalers: :mod:`learning.runs`), the update count and the random
states (NumPy's global generator, which d3rlpy samples batches with, and torch's) are
written atomically; a restart loads them and continues, so an interrupted run ends equal
to an uninterrupted one. ``run.json`` records the settings and the dataset's identity; a
restart with other settings or another dataset is refused.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.task.env import discount

from .datasets import episodes_digest
from .runs import check_record, load_learner, save_learner

V_MAX_DEFAULT = 24.0


def quiet_d3rlpy() -> None:
    """d3rlpy logs every build at INFO through structlog; keep warnings only."""
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))


@dataclass(frozen=True)
class IQLSettings:
    updates: int = setting(1_000_000, "updates", min=1, min_inclusive=True)
    """Gradient updates (the paper: 10⁶) [–]."""
    batch_size: int = setting(256, "transitions", min=1, min_inclusive=True)
    """Transitions per update (the paper: 256) [–]."""
    learning_rate: float = setting(3e-4, "–", min=0.0, max=0.1)
    """Actor and critic learning rate (the paper: 3·10⁻⁴), at most 0.1 (Adam at 1e9 turns the weights
    into NaN within an update) [–]."""
    expectile: float = setting(0.7, "–", min=0.0, max=1.0, max_inclusive=False)
    """IQL expectile τ, in (0, 1) (the paper: 0.7) [–]."""
    temperature: float = setting(3.0, "–", min=0.0)
    """IQL advantage temperature β (the paper: 3.0) [–]."""
    discount_horizon: float = setting(0.1, "s", min=0.0, max=1000.0)
    """Discount horizon τ_γ [s]: γ = exp(−Δt/τ_γ) per transition of Δt = 1 ms (see the module
    docstring); the paper's γ = 0.99 is τ_γ ≈ 0.0995 s."""
    n_steps: int = setting(1, "transitions", min=1, min_inclusive=True, max=100)
    """Transitions summed into one critic target, the n of n-step returns [transitions of 1 ms]."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layers of actor and critics: ≈ 70k actor parameters, as the paper's 71k."""
    history: int = setting(0, "agent steps", min=0, min_inclusive=True, max=1000)
    """0: the policy sees the env's observation; k ≥ 1: the window of the last k (observation,
    previous action) pairs, oldest first (:class:`model.task.wrappers.HistoryObservation`), built
    from each recorded episode by :func:`windowed_episodes` [agent steps]."""
    checkpoint_every: int = setting(5000, "updates", min=1, min_inclusive=True)
    """Updates between checkpoints [–]."""
    seed: int = setting(0, "–", min=0, min_inclusive=True)
    """Seed of NumPy's, torch's and Python's generators for this run."""

    @property
    def gamma(self) -> float:
        """γ per transition of the datasets (1 ms), from ``discount_horizon`` [–]."""
        return discount(self.discount_horizon, T_CONTROL)

    def __post_init__(self) -> None:
        validate(self)
        hidden = self.hidden
        if (
            not isinstance(hidden, (tuple, list))
            or not hidden
            or not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden)
        ):
            raise SettingError(
                f"IQLSettings.hidden must be a non-empty list of layer widths ≥ 1 [units], got {hidden!r}"
            )
        object.__setattr__(self, "hidden", tuple(hidden))


def episodes_from_minari(dataset) -> list[dict[str, np.ndarray]]:
    out = []
    for ep in dataset.iterate_episodes():
        out.append(
            {
                "observations": np.asarray(ep.observations, np.float32),
                "actions": np.asarray(ep.actions, np.float32),
                "rewards": np.asarray(ep.rewards, np.float32),
                "terminations": np.asarray(ep.terminations, bool),
                "truncations": np.asarray(ep.truncations, bool),
            }
        )
    return out


def windowed_episodes(episodes: list[dict[str, np.ndarray]], history: int) -> list[dict[str, np.ndarray]]:
    """The episodes with each observation replaced by the window :class:`model.task.wrappers.HistoryObservation`
    gives at that step (:func:`model.task.history.windowed_episode`); ``history`` 0 returns them unchanged."""
    from grasp_twin.model.task.history import windowed_episode

    if not history:
        return episodes
    return [ep | {"observations": windowed_episode(ep["observations"], ep["actions"], history)} for ep in episodes]


def to_mdp_arrays(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Per-step arrays for d3rlpy: each episode's first N observations with its N actions."""
    obs, act, rew, term, tout = [], [], [], [], []
    for ep in episodes:
        n = ep["actions"].shape[0]
        if ep["observations"].shape[0] != n + 1:
            raise ValueError(f"an episode has {ep['observations'].shape[0]} observations for {n} actions; need N + 1")
        t = ep["terminations"].astype(np.float32)
        to = (ep["truncations"] & ~ep["terminations"]).astype(np.float32)
        if not (t[-1] or to[-1]):
            to[-1] = 1.0  # an episode cut short by the recorder still ends here
        obs.append(ep["observations"][:-1])
        act.append(ep["actions"])
        rew.append(ep["rewards"])
        term.append(t)
        tout.append(to)
    return {
        "observations": np.concatenate(obs),
        "actions": np.concatenate(act),
        "rewards": np.concatenate(rew),
        "terminals": np.concatenate(term),
        "timeouts": np.concatenate(tout),
    }


def make_mdp(arrays: dict[str, np.ndarray], n_steps: int = 1, gamma: float | None = None):
    """The d3rlpy dataset; ``n_steps`` > 1 samples n-step transitions (rewards summed with ``gamma``)."""
    from d3rlpy.dataset import MDPDataset, MultiStepTransitionPicker

    picker = None
    if n_steps > 1:
        if gamma is None:
            raise ValueError("n-step transitions need the discount gamma [per transition]")
        picker = MultiStepTransitionPicker(n_steps=n_steps, gamma=gamma)
    return MDPDataset(
        arrays["observations"],
        arrays["actions"],
        arrays["rewards"],
        arrays["terminals"],
        timeouts=arrays["timeouts"],
        transition_picker=picker,
    )


def check_alignment(episodes: list[dict[str, np.ndarray]], mdp) -> None:
    """Every d3rlpy episode holds its Minari episode's observations[:-1], actions and rewards."""
    if len(mdp.episodes) != len(episodes):
        raise AssertionError(f"{len(mdp.episodes)} d3rlpy episodes for {len(episodes)} recorded")
    for i, (ep, d) in enumerate(zip(episodes, mdp.episodes)):
        if not (
            np.array_equal(d.observations, ep["observations"][:-1])
            and np.array_equal(d.actions, ep["actions"])
            and np.allclose(d.rewards.ravel(), ep["rewards"])
        ):
            raise AssertionError(f"episode {i} is misaligned between Minari and d3rlpy")


def scalers(observations: np.ndarray, v_max: float):
    from d3rlpy.preprocessing import MinMaxActionScaler, StandardObservationScaler

    mean = observations.mean(axis=0)
    std = observations.std(axis=0)
    std = np.where(std > 1e-8, std, 1.0)  # a constant observation is left unscaled, not divided by 0
    return (
        StandardObservationScaler(mean=mean, std=std),
        MinMaxActionScaler(minimum=np.full(2, -v_max), maximum=np.full(2, v_max)),
    )


def make_iql(settings: IQLSettings, observations: np.ndarray, v_max: float):
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    obs_scaler, act_scaler = scalers(observations, v_max)
    enc = VectorEncoderFactory(hidden_units=list(settings.hidden))
    return d3rlpy.algos.IQLConfig(
        batch_size=settings.batch_size,
        gamma=settings.gamma,
        actor_learning_rate=settings.learning_rate,
        critic_learning_rate=settings.learning_rate,
        expectile=settings.expectile,
        weight_temp=settings.temperature,
        observation_scaler=obs_scaler,
        action_scaler=act_scaler,
        actor_encoder_factory=enc,
        critic_encoder_factory=enc,
        value_encoder_factory=enc,
    ).create(device="cpu:0")


def _rng_state() -> dict[str, Any]:
    """NumPy's, torch's and Python's generator states as tensors and plain values (a weights-only file)."""
    import torch

    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    import torch

    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.int64).astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_checkpoint(algo, folder: Path, step: int, extra: dict[str, Any] | None = None) -> Path:
    """``folder/checkpoint.pt``: the learner (configuration, scalers, module and optimiser states),
    the update count and the random states, atomically, in a weights-only file."""
    return save_learner(algo, folder / "checkpoint.pt", step=step, rng=_rng_state(), extra=extra or {})


def load_checkpoint(path: Path, restore_rng: bool = True) -> tuple[Any, int, dict[str, Any]]:
    """The learner of a checkpoint, its update count and extras; restores the random states."""
    algo, payload = load_learner(path)
    algo.set_grad_step(payload["step"])
    if restore_rng:
        _set_rng_state(payload["rng"])
    return algo, payload["step"], payload["extra"]


def settings_record(settings: IQLSettings) -> dict[str, Any]:
    """The settings as ``run.json`` keeps them; ``history`` only when set, so that the records of
    runs made before it existed still match (and resume)."""
    record = asdict(settings)
    if not record["history"]:
        record.pop("history")
    return record


def dataset_record(episodes: list[dict[str, np.ndarray]], dataset_id: str | None) -> dict[str, Any]:
    """The identity of a dataset as run records keep it (see :func:`learning.datasets.load_episodes_of`)."""
    return {
        "id": dataset_id,
        "episodes": len(episodes),
        "transitions": int(sum(len(e["actions"]) for e in episodes)),
        "digest": episodes_digest(episodes),
    }


def train_iql(
    episodes: list[dict[str, np.ndarray]],
    settings: IQLSettings,
    out: Path,
    v_max: float = V_MAX_DEFAULT,
    stop_after: int | None = None,
    progress: Callable[[int], None] | None = None,
    dataset_id: str | None = None,
) -> dict[str, Any]:
    """Train (or resume) IQL into ``out``; ``stop_after`` ends early after that many updates this
    call (to interrupt deliberately). Returns throughput and the final losses.

    A resume (``out/checkpoint.pt`` present) must have the settings, ``v_max`` and dataset
    of ``out/run.json``; :class:`learning.runs.RunError` otherwise.
    """
    import d3rlpy
    import torch

    quiet_d3rlpy()
    inputs = windowed_episodes(episodes, settings.history)
    arrays = to_mdp_arrays(inputs)
    mdp = make_mdp(arrays, settings.n_steps, settings.gamma)
    check_alignment(inputs, mdp)
    ckpt = out / "checkpoint.pt"
    record = {
        "kind": "iql",
        "settings": settings_record(settings),
        "v_max": v_max,
        "dataset": dataset_record(episodes, dataset_id),
    }
    check_record(out, record, resuming=ckpt.exists())
    d3rlpy.seed(settings.seed)
    torch.set_num_threads(1)  # bitwise-reproducible updates on the CPU
    step = 0
    if ckpt.exists():
        algo, step, _ = load_checkpoint(ckpt)
    else:
        algo = make_iql(settings, arrays["observations"], v_max)
        algo.build_with_dataset(mdp)
    t0, done_here, losses = time.perf_counter(), 0, {}
    while step < settings.updates:
        losses = algo.update(mdp.sample_transition_batch(settings.batch_size))
        step += 1
        done_here += 1
        if step % settings.checkpoint_every == 0 or step == settings.updates:
            save_checkpoint(algo, out, step, {"losses": {k: float(v) for k, v in losses.items()}})
            if progress:
                progress(step)
        if stop_after is not None and done_here >= stop_after:
            break
    wall = time.perf_counter() - t0
    return {
        "updates": step,
        "updates_this_run": done_here,
        "wall_s": wall,
        "updates_per_s": done_here / wall if wall > 0 else None,
        "losses": losses,
        "transitions": int(arrays["actions"].shape[0]),
        "algo": algo,
    }
