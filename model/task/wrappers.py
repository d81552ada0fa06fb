"""The Gymnasium wrappers, in one place.

Each changes what an agent sees or sends and nothing else (the reward, the termination and
the info pass through), as Gymnasium's own wrappers do:

| wrapper | observation | action |
|---|---|---|
| :class:`HistoryObservation` | the window of the last k (observation, previous action) slots | unchanged |
| :class:`ScaledEnv` | standardised with a d3rlpy scaler's μ, σ, ε | [−1, 1] → volts |
| :class:`StandardisedObservation` | standardised with a fixed mean and std | unchanged |

The scalers are read by their attributes, so this low package needs no learning library.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .env import GraspForceEnv, observation_labels
from .history import ACTION_LABELS, Window, window_labels


class HistoryObservation(gym.Wrapper):
    """The observation replaced by the window of the last ``k`` (observation, previous action) slots.

    Observation: a flat Box of ``k·(n_obs + n_act)`` float32 entries, oldest slot first,
    ``[o_{t−k+1}, a_{t−k}, …, o_t, a_{t−1}]`` (:mod:`model.task.history`), each in its own unit (the
    env's observation units, the action's volts); ``labels`` names each entry with its unit,
    ``"I_1[t-2]"`` being I_1 two agent steps back. At reset every slot holds o_0 and the action
    slots ``initial_action`` (zeros). Action: unchanged; the window records it as applied,
    clipped to the action space. Reward, termination and info: unchanged.
    """

    def __init__(
        self,
        env: gym.Env,
        k: int,
        labels: list[tuple[str, str]] | None = None,
        action_labels: list[tuple[str, str]] | None = None,
    ) -> None:
        super().__init__(env)
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"HistoryObservation: k must be an integer ≥ 1 [agent steps], got {k!r}")
        obs_space, act_space = env.observation_space, env.action_space
        if not (
            isinstance(obs_space, spaces.Box)
            and isinstance(act_space, spaces.Box)
            and len(obs_space.shape) == 1
            and len(act_space.shape) == 1
        ):
            raise ValueError(
                f"HistoryObservation needs flat Box observation and action spaces, got {obs_space} and {act_space}"
            )
        self.k = int(k)
        n_obs, n_act = obs_space.shape[0], act_space.shape[0]
        base = env.unwrapped
        if labels is None:
            labels = (
                observation_labels(base.config.observation)
                if isinstance(base, GraspForceEnv)
                else [(f"obs_{i}", "") for i in range(n_obs)]
            )
        if action_labels is None:
            action_labels = list(ACTION_LABELS) if n_act == 2 else [(f"action_{i}", "") for i in range(n_act)]
        if len(labels) != n_obs or len(action_labels) != n_act:
            raise ValueError(
                f"HistoryObservation: {len(labels)} observation and {len(action_labels)} action labels "
                f"for an env with {n_obs} observations and {n_act} actions"
            )
        self.slot_labels = [*map(tuple, labels), *map(tuple, action_labels)]
        self.labels = window_labels(self.slot_labels, self.k)
        """(name, unit) of each entry of the window, oldest slot first."""
        self._n_obs, self._n_act = n_obs, n_act
        low = np.concatenate([obs_space.low, act_space.low]).astype(np.float32)
        high = np.concatenate([obs_space.high, act_space.high]).astype(np.float32)
        self.observation_space = spaces.Box(np.tile(low, self.k), np.tile(high, self.k), dtype=np.float32)
        self._low_a, self._high_a = act_space.low.astype(np.float32), act_space.high.astype(np.float32)
        self.initial_action = np.zeros(n_act, np.float32)
        """The action slots' value at reset (no action applied yet) [the action's units]."""
        self._window = Window(self.k, n_obs, n_act)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._window.reset(obs, self.initial_action), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        applied = np.clip(np.asarray(action, np.float32).reshape(self._n_act), self._low_a, self._high_a)
        return self._window.push(obs, applied), reward, terminated, truncated, info


class ScaledEnv(gym.Wrapper):
    """The env as d3rlpy's networks saw it (:mod:`learning.sb3`): standardised observations, actions in [−1, 1].

    Observation: x̃ = (x − μ)/(σ + ε) [–] per entry in float32, μ, σ, ε of the observation scaler
    (any object with ``mean``, ``std``, ``eps``: d3rlpy's ``StandardObservationScaler``); an
    unbounded Box. Action: ã ∈ [−1, 1] per entry [–], applied as u = u_min + (ã + 1)/2·(u_max −
    u_min) [V] with the action scaler's ``minimum`` and ``maximum`` (d3rlpy's
    ``MinMaxActionScaler``). Reward, termination and info: unchanged. ``observation``,
    ``action`` and ``normalise`` are the maps themselves, for batches as well.
    """

    def __init__(self, env: gym.Env, observation_scaler, action_scaler) -> None:
        super().__init__(env)
        if observation_scaler is None or action_scaler is None:
            raise ValueError(
                "ScaledEnv needs the model's observation and action scalers; got "
                f"{type(observation_scaler).__name__} and {type(action_scaler).__name__}"
            )
        self.mean = np.asarray(observation_scaler.mean, np.float32)
        self.denominator = np.asarray(observation_scaler.std, np.float32) + np.float32(observation_scaler.eps)
        self.minimum = np.asarray(action_scaler.minimum, np.float32)
        self.maximum = np.asarray(action_scaler.maximum, np.float32)
        n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
        if self.mean.shape != (n_obs,) or self.minimum.shape != (n_act,):
            raise ValueError(
                f"the scalers are for {self.mean.shape[0]} observations and {self.minimum.shape[0]} "
                f"actions; the env has {n_obs} and {n_act}"
            )
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n_obs,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), np.float32)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        return (np.asarray(obs, np.float32) - self.mean) / self.denominator

    def action(self, a: np.ndarray) -> np.ndarray:
        """Normalised action → volts."""
        return (self.maximum - self.minimum) * (
            (np.asarray(a, np.float32) + np.float32(1.0)) / np.float32(2.0)
        ) + self.minimum

    def normalise(self, volts: np.ndarray) -> np.ndarray:
        """Volts → the normalised action (d3rlpy's ``MinMaxActionScaler.transform``)."""
        return (np.asarray(volts, np.float32) - self.minimum) / (self.maximum - self.minimum) * np.float32(
            2.0
        ) - np.float32(1.0)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.observation(obs), info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(self.action(action))
        return self.observation(obs), r, term, trunc, info


class StandardisedObservation(gym.ObservationWrapper):
    """Observation standardised with fixed statistics, as an exported residual network reads it.

    Observation: õ = (o − mean)/std [–] per entry in float32 (``mean`` in the observation's units,
    ``std`` > 0 in the same), an unbounded Box; the map an exported network applies to its own
    input (:mod:`learning.residual_train`). Action, reward, termination and info: unchanged.
    """

    def __init__(self, env: gym.Env, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__(env)
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        n = env.observation_space.shape[0]
        if self.mean.shape != (n,) or self.std.shape != (n,) or not np.all(self.std > 0):
            raise ValueError(f"the standardisation needs a mean and a positive std of {n} entries")
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)

    def observation(self, obs):
        return (np.asarray(obs, np.float32) - self.mean) / self.std


__all__ = ["HistoryObservation", "ScaledEnv", "StandardisedObservation"]
