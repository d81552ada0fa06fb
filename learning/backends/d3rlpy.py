"""The d3rlpy backend of the online trainer: d3rlpy's TD3 and IQL learners with their replay.

A learner's exploratory action is its greedy action plus Gaussian noise in volts from the run's
generator; one update is the learner's own ``update`` on a batch of the replay. Two replays:
:class:`EpisodeReplay`, d3rlpy's ``ReplayBuffer`` (the offline episodes, then the online ones in
their order; n-step targets through the offline dataset's transition picker), and
:class:`FlatReplay`, one-step transitions as NumPy arrays. The checkpoint is a weights-only
learner file (:func:`learning.runs.save_learner`) with the update count, the online transitions,
every random state and the run's state; :func:`load_checkpoint` reads it back. The start of a TD3
run is IQL's networks (:func:`transfer_from_iql`, checked by :func:`verify_transfer`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..offline import _rng_state, _set_rng_state
from ..runs import generator_state, load_learner, save_learner, set_generator_state
from ..trainer import Learner


class EpisodeReplay:
    """d3rlpy's ``ReplayBuffer``: the offline episodes, then the online ones (``online``, as
    :meth:`online` saved them). ``clip_on_record``: the episode is closed when its last step is
    recorded (before that step's update; the IQL arm) rather than after the update (TD3's loop):
    d3rlpy adds a terminal transition at the close, so the two differ in that update's draw."""

    extra: dict[str, Any] = {}  # the checkpoint of d3rlpy's buffer has no mark (its format since the start)

    def __init__(
        self, offline_episodes: list, online: list[dict[str, Any]] = (), picker=None, clip_on_record: bool = False
    ) -> None:
        from d3rlpy.dataset import Episode, InfiniteBuffer, ReplayBuffer

        self.n_offline = len(offline_episodes)
        saved = [
            Episode(
                observations=e["observations"].numpy(),
                actions=e["actions"].numpy(),
                rewards=e["rewards"].numpy(),
                terminated=e["terminated"],
            )
            for e in online
        ]
        self.buffer = ReplayBuffer(
            InfiniteBuffer(),
            episodes=list(offline_episodes) + saved,
            **({"transition_picker": picker} if picker is not None else {}),
        )
        self.clip_on_record = clip_on_record

    def record(self, obs, action, reward: float, terminated: bool, truncated: bool, next_obs, ends: bool) -> None:
        self.buffer.append(obs, action, np.array([reward], np.float32))
        if ends and self.clip_on_record:
            self.buffer.clip_episode(bool(terminated))

    def end_episode(self, terminated: bool) -> None:
        if not self.clip_on_record:
            self.buffer.clip_episode(bool(terminated))

    def sample(self, batch_size: int):
        return self.buffer.sample_transition_batch(batch_size)

    def online(self) -> list[dict[str, Any]]:
        """The online episodes as tensors, in their order."""
        import torch

        return [
            {
                "observations": torch.from_numpy(np.asarray(e.observations)),
                "actions": torch.from_numpy(np.asarray(e.actions)),
                "rewards": torch.from_numpy(np.asarray(e.rewards)),
                "terminated": bool(e.terminated),
            }
            for e in self.buffer.episodes[self.n_offline :]
        ]


class FlatReplay:
    """One-step transitions as flat NumPy arrays, sampled uniformly for IQL's update:
    d3rlpy's ``sample_transition_batch`` picks and stacks transitions one at a time in
    Python (9–21 ms for a batch of 1024 here, docs/results/speed.md), this is one fancy-index per array.

    Every recorded step is a transition with its true next observation (the data's N + 1
    observations), terminal where the episode terminated there; d3rlpy's own buffer drops
    the last step of an episode that did not terminate (it keeps N observations). Next
    actions are zeros: IQL reads none. Rows [0, n_offline) are the offline data."""

    _KEYS = ("observations", "actions", "rewards", "next_observations", "terminals")

    def __init__(self, episodes: list[dict[str, np.ndarray]], extra: int) -> None:
        obs = [np.asarray(e["observations"], np.float32) for e in episodes]
        parts = {
            "observations": [o[:-1] for o in obs],
            "next_observations": [o[1:] for o in obs],
            "actions": [np.asarray(e["actions"], np.float32) for e in episodes],
            "rewards": [np.asarray(e["rewards"], np.float32).reshape(-1, 1) for e in episodes],
            "terminals": [np.asarray(e["terminations"], np.float32).reshape(-1, 1) for e in episodes],
        }
        self.n_offline = int(sum(len(e["actions"]) for e in episodes))
        self.size = self.n_offline
        for k, v in parts.items():
            rows = np.concatenate(v)
            arr = np.zeros((self.n_offline + extra,) + rows.shape[1:], np.float32)
            arr[: self.n_offline] = rows
            setattr(self, k, arr)

    def add(self, obs, action, reward: float, terminated: bool, next_obs) -> None:
        i = self.size
        if i >= len(self.rewards):
            raise ValueError(f"the replay of {len(self.rewards)} transitions is full")
        self.observations[i], self.actions[i], self.next_observations[i] = obs, action, next_obs
        self.rewards[i, 0], self.terminals[i, 0] = reward, float(terminated)
        self.size = i + 1

    def record(self, obs, action, reward: float, terminated: bool, truncated: bool, next_obs, ends: bool) -> None:
        self.add(obs, action, reward, terminated, next_obs)

    end_episode = None  # every step is a whole transition: nothing to close
    extra = {"sampler": "numpy"}  # the checkpoint's mark (an n-step run's buffer has none)

    def rows(self, idx: np.ndarray):
        from d3rlpy.dataset import TransitionMiniBatch

        a = self.actions[idx]
        return TransitionMiniBatch(
            observations=self.observations[idx],
            actions=a,
            rewards=self.rewards[idx],
            next_observations=self.next_observations[idx],
            next_actions=np.zeros_like(a),
            terminals=self.terminals[idx],
            intervals=np.ones((len(idx), 1), np.float32),
            transitions=[],
        )

    def sample(self, batch_size: int):
        return self.rows(np.random.randint(0, self.size, size=batch_size))

    def online(self) -> dict[str, Any]:
        import torch

        return {k: torch.from_numpy(getattr(self, k)[self.n_offline : self.size].copy()) for k in self._KEYS}

    def load_online(self, saved: dict[str, Any]) -> None:
        n = len(saved["rewards"])
        for k in self._KEYS:
            getattr(self, k)[self.n_offline : self.n_offline + n] = saved[k].numpy()
        self.size = self.n_offline + n


def save_checkpoint(algo, replay, path: Path, state: dict[str, Any], rng: np.random.Generator) -> None:
    """The learner (weights, optimiser moments, update count), the replay's online transitions,
    the random states and the run's state, atomically, in a weights-only file."""
    save_learner(
        algo,
        path,
        grad_step=int(algo.grad_step),
        online=replay.online(),
        rng=_rng_state(),
        explore_rng=generator_state(rng),
        state=state,
        **replay.extra,
    )


def load_checkpoint(path: Path) -> tuple[Any, dict[str, Any]]:
    """A checkpoint's learner (its update count set) and the file's entries."""
    algo, payload = load_learner(path)
    algo.set_grad_step(payload["grad_step"])
    return algo, payload


def restore_random(payload: dict[str, Any], rng: np.random.Generator) -> None:
    """Every random state of a checkpoint: NumPy's, torch's, Python's and the exploration's ``rng``
    (after the replay is built: d3rlpy's buffer draws from NumPy's generator)."""
    _set_rng_state(payload["rng"])
    set_generator_state(rng, payload["explore_rng"])


def d3rlpy_learner(
    algo,
    replay,
    rng: np.random.Generator,
    exploration_std: float,
    batch_size: int,
    save_best: Callable[[dict[str, Any]], None],
    checkpoint: Path,
) -> Learner:
    """``algo`` (a d3rlpy learner acting in volts) on ``replay`` as the trainer's learner."""

    def act(obs: np.ndarray) -> np.ndarray:
        return algo.predict(obs[None])[0] + rng.normal(0.0, exploration_std, 2).astype(np.float32)

    return Learner(
        act=act,
        record=replay.record,
        update=lambda step: algo.update(replay.sample(batch_size)),
        save_best=save_best,
        save_checkpoint=lambda st: save_checkpoint(algo, replay, checkpoint, st, rng),
        end_episode=replay.end_episode,
    )


def transfer_from_iql(iql, td3, observations: np.ndarray) -> dict[str, float]:
    """Copy IQL's actor and critics (and their targets) into d3rlpy's TD3 ``td3``, then check the
    copy on ``observations`` (:func:`verify_transfer`, whose figures it returns).

    d3rlpy's ``copy_policy_from`` refuses IQL's ``NormalPolicy`` into TD3's ``DeterministicPolicy``,
    but the modules match by name: ``_encoder`` ↔ ``_encoder``, IQL ``_mu`` ↔ TD3 ``_fc`` (both
    squash with tanh, so the greedy actions are equal); the twin critics have equal state dicts.
    The target actor and critics are copied too (``copy_q_function_from`` leaves the targets alone)."""
    src, dst = iql.impl.modules, td3.impl.modules
    for pol in (dst.policy, dst.targ_policy):
        pol._encoder.load_state_dict(src.policy._encoder.state_dict())
        pol._fc.load_state_dict(src.policy._mu.state_dict())
    dst.q_funcs.load_state_dict(src.q_funcs.state_dict())
    dst.targ_q_funcs.load_state_dict(src.targ_q_funcs.state_dict())
    return verify_transfer(iql, td3, observations)


def verify_transfer(iql, td3, observations: np.ndarray) -> dict[str, float]:
    """Greedy actions and Q-values of both models on ``observations``, and the same for the
    targets (TD3's target actor against IQL's actor, TD3's target critics against IQL's
    target critics, each critic on its own); raises if any differ."""
    import torch

    a_iql, a_td3 = iql.predict(observations), td3.predict(observations)
    q_iql, q_td3 = iql.predict_value(observations, a_iql), td3.predict_value(observations, a_iql)
    src, dst = iql.impl.modules, td3.impl.modules
    with torch.no_grad():
        x = iql.observation_scaler.transform(torch.as_tensor(observations, dtype=torch.float32))
        a = iql.action_scaler.transform(torch.as_tensor(a_iql, dtype=torch.float32))
        ta_iql, ta_td3 = src.policy(x).squashed_mu, dst.targ_policy(x).squashed_mu
        tq_iql = torch.stack([q(x, a).q_value for q in src.targ_q_funcs])
        tq_td3 = torch.stack([q(x, a).q_value for q in dst.targ_q_funcs])
    diffs = {
        "max_action_diff_V": float(np.abs(a_iql - a_td3).max()),
        "max_q_diff": float(np.abs(q_iql - q_td3).max()),
        "max_target_action_diff": float((ta_iql - ta_td3).abs().max()),
        "max_target_q_diff": float((tq_iql - tq_td3).abs().max()),
    }
    check_transfer(diffs, "transfer changed the model", "action in V, target action normalised")
    return diffs


def check_transfer(diffs: dict[str, float], what: str, units: str) -> None:
    """The one tolerance of every transfer check (both backends): an action within 10⁻⁵ V, a target
    action within 10⁻⁶ (normalised), a Q-value within 10⁻⁴, observations exactly equal."""
    if (
        diffs["max_action_diff_V"] > 1e-5
        or diffs["max_target_action_diff"] > 1e-6
        or max(diffs["max_q_diff"], diffs["max_target_q_diff"]) > 1e-4
        or diffs.get("max_observation_diff", 0.0) > 0
    ):
        raise AssertionError(f"{what}: {diffs} ({units})")


__all__ = [
    "EpisodeReplay",
    "FlatReplay",
    "check_transfer",
    "d3rlpy_learner",
    "load_checkpoint",
    "restore_random",
    "save_checkpoint",
    "transfer_from_iql",
    "verify_transfer",
]
