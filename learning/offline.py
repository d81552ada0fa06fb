"""Offline IQL (d3rlpy) on the oracle dataset, with checkpoints that resume exactly.

Minari → d3rlpy: d3rlpy's own ``get_minari`` misaligns every episode after the first (it
concatenates the N + 1 observations of each episode but splits by the N flags), so the
conversion here takes ``observations[:-1]``, the actions, rewards and per-step
termination / truncation flags of each episode, clearing a truncation where the episode
also terminated (d3rlpy refuses a step that is both); :func:`check_alignment` verifies it.

Scalers: observations standardised with mean and std computed by NumPy (d3rlpy's own fit
loops in Python per transition); actions min-max scaled with the actuator bounds ±V_max.

Discount γ = 0.99: at 1 kHz an effective horizon of 1/(1 − γ) = 100 steps is 0.1 s — long
against the plant's fast dynamics (electrical 0.1 ms, motors 5 ms, the jaw's ring-down
4 ms) and the oracles' 5 ms look-ahead, short against the 3 s episode, and the reward is
dense (every step), so nothing delayed needs a longer horizon. γ = 0.999 (1 s) would make
the targets ten times larger and slower to learn for no signal the task needs.

Resuming: every ``checkpoint_every`` updates the model (weights and optimiser states),
the update count and the random states (NumPy's global generator, which d3rlpy samples
batches with, and torch's) are written atomically; a restart loads them and continues,
so an interrupted run ends equal to an uninterrupted one.
"""

from __future__ import annotations

import io
import json
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import atomic_path

V_MAX_DEFAULT = 24.0


def quiet_d3rlpy() -> None:
    """d3rlpy logs every build at INFO through structlog; keep warnings only."""
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))


@dataclass(frozen=True)
class IQLSettings:
    updates: int = 1_000_000
    """Gradient updates (the paper: 10⁶) [–]."""
    batch_size: int = 256
    """Transitions per update (the paper: 256) [–]."""
    learning_rate: float = 3e-4
    """Actor and critic learning rate (the paper: 3·10⁻⁴)."""
    expectile: float = 0.7
    """IQL expectile τ (the paper: 0.7) [–]."""
    temperature: float = 3.0
    """IQL advantage temperature β (the paper: 3.0) [–]."""
    gamma: float = 0.99
    """Discount per 1 ms step (see the module docstring) [–]."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layers of actor and critics: ≈ 70k actor parameters, as the paper's 71k."""
    checkpoint_every: int = 5000
    """Updates between checkpoints [–]."""
    seed: int = 0
    """Seed of NumPy's, torch's and Python's generators for this run."""


def episodes_from_minari(dataset) -> list[dict[str, np.ndarray]]:
    out = []
    for ep in dataset.iterate_episodes():
        out.append({"observations": np.asarray(ep.observations, np.float32),
                    "actions": np.asarray(ep.actions, np.float32), "rewards": np.asarray(ep.rewards, np.float32),
                    "terminations": np.asarray(ep.terminations, bool), "truncations": np.asarray(ep.truncations, bool)})
    return out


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
    return {"observations": np.concatenate(obs), "actions": np.concatenate(act), "rewards": np.concatenate(rew),
            "terminals": np.concatenate(term), "timeouts": np.concatenate(tout)}


def make_mdp(arrays: dict[str, np.ndarray]):
    from d3rlpy.dataset import MDPDataset

    return MDPDataset(arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"],
                      timeouts=arrays["timeouts"])


def check_alignment(episodes: list[dict[str, np.ndarray]], mdp) -> None:
    """Every d3rlpy episode holds its Minari episode's observations[:-1], actions and rewards."""
    if len(mdp.episodes) != len(episodes):
        raise AssertionError(f"{len(mdp.episodes)} d3rlpy episodes for {len(episodes)} recorded")
    for i, (ep, d) in enumerate(zip(episodes, mdp.episodes)):
        if not (np.array_equal(d.observations, ep["observations"][:-1]) and np.array_equal(d.actions, ep["actions"])
                and np.allclose(d.rewards.ravel(), ep["rewards"])):
            raise AssertionError(f"episode {i} is misaligned between Minari and d3rlpy")


def scalers(observations: np.ndarray, v_max: float):
    from d3rlpy.preprocessing import MinMaxActionScaler, StandardObservationScaler

    mean = observations.mean(axis=0)
    std = observations.std(axis=0)
    std = np.where(std > 1e-8, std, 1.0)  # a constant observation is left unscaled, not divided by 0
    return (StandardObservationScaler(mean=mean, std=std),
            MinMaxActionScaler(minimum=np.full(2, -v_max), maximum=np.full(2, v_max)))


def make_iql(settings: IQLSettings, observations: np.ndarray, v_max: float):
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    obs_scaler, act_scaler = scalers(observations, v_max)
    enc = VectorEncoderFactory(hidden_units=list(settings.hidden))
    return d3rlpy.algos.IQLConfig(
        batch_size=settings.batch_size, gamma=settings.gamma, actor_learning_rate=settings.learning_rate,
        critic_learning_rate=settings.learning_rate, expectile=settings.expectile, weight_temp=settings.temperature,
        observation_scaler=obs_scaler, action_scaler=act_scaler, actor_encoder_factory=enc,
        critic_encoder_factory=enc, value_encoder_factory=enc).create(device="cpu:0")


def _rng_state() -> dict[str, Any]:
    import torch

    return {"numpy": np.random.get_state(), "torch": torch.get_rng_state(), "python": random.getstate()}


def _set_rng_state(state: dict[str, Any]) -> None:
    import torch

    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])


def save_checkpoint(algo, folder: Path, step: int, extra: dict[str, Any] | None = None) -> Path:
    """``folder/checkpoint.pt``: model and optimiser states, update count, random states (atomic)."""
    import torch

    buf = io.BytesIO()
    algo.impl.save_model(buf)  # the Learnable API wants a path; its impl takes a file
    payload = {"model": buf.getvalue(), "step": step, "rng": _rng_state(), "extra": extra or {}}
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / "checkpoint.pt") as tmp:
        torch.save(payload, tmp)
    return folder / "checkpoint.pt"


def load_checkpoint(algo, path: Path) -> tuple[int, dict[str, Any]]:
    import torch

    payload = torch.load(path, weights_only=False)
    algo.impl.load_model(io.BytesIO(payload["model"]))
    algo.set_grad_step(payload["step"])
    _set_rng_state(payload["rng"])
    return payload["step"], payload["extra"]


def train_iql(episodes: list[dict[str, np.ndarray]], settings: IQLSettings, out: Path, v_max: float = V_MAX_DEFAULT,
              stop_after: int | None = None, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Train (or resume) IQL into ``out``; ``stop_after`` ends early after that many updates this
    call (to interrupt deliberately). Returns throughput and the final losses."""
    import d3rlpy
    import torch

    quiet_d3rlpy()
    arrays = to_mdp_arrays(episodes)
    mdp = make_mdp(arrays)
    check_alignment(episodes, mdp)
    d3rlpy.seed(settings.seed)
    torch.set_num_threads(1)  # bitwise-reproducible updates on the CPU
    algo = make_iql(settings, arrays["observations"], v_max)
    algo.build_with_dataset(mdp)
    out.mkdir(parents=True, exist_ok=True)
    (out / "settings.json").write_text(json.dumps(asdict(settings), indent=2))
    step = 0
    if (out / "checkpoint.pt").exists():
        step, _ = load_checkpoint(algo, out / "checkpoint.pt")
    t0, done_here, losses = time.perf_counter(), 0, {}
    while step < settings.updates:
        losses = algo.update(mdp.sample_transition_batch(settings.batch_size))
        step += 1
        done_here += 1
        if step % settings.checkpoint_every == 0 or step == settings.updates:
            save_checkpoint(algo, out, step, {"losses": losses})
            if progress:
                progress(step)
        if stop_after is not None and done_here >= stop_after:
            break
    wall = time.perf_counter() - t0
    return {"updates": step, "updates_this_run": done_here, "wall_s": wall,
            "updates_per_s": done_here / wall if wall > 0 else None, "losses": losses,
            "transitions": int(arrays["actions"].shape[0]), "algo": algo}
