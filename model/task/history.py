"""A stacked window of the last k observations and actions, for proximal-only learning.

With the ``"proximal"`` observation a policy sees the motor side only; the jaw angle, the
distal force and which plant it is on (a randomised one) show only in how the motor-side
signals answer the voltages. :class:`model.task.wrappers.HistoryObservation` gives the policy that answer: at
agent step t its observation is the window, oldest first,

    [o_{t−k+1}, a_{t−k}, o_{t−k+2}, a_{t−k+1}, …, o_t, a_{t−1}]

each slot an observation o_j and the action a_{j−1} that led to it (the action as
applied: clipped to the action space, which the env's actuator saturates at too). At
reset no action has been applied: every slot holds o_0 and the actions are zero
(``initial_action``), so a window never mixes episodes. ``labels`` names each entry with
its unit, ``"I_1[t-2]"`` being I_1 two agent steps back; the names come from the env's
observation labels (:func:`model.task.env.observation_labels`) and its action (V_1, V_2 in V).
"""

from __future__ import annotations

import numpy as np

from .env import observation_labels

ACTION_LABELS = (("V_1", "V"), ("V_2", "V"))
"""(name, unit) of the env's action entries."""


def _slot_name(name: str, lag: int) -> str:
    return f"{name}[t]" if lag == 0 else f"{name}[t-{lag}]"


def window_labels(slot_labels: list[tuple[str, str]], k: int) -> list[tuple[str, str]]:
    """(name, unit) of each entry of a window of k slots, oldest first: ``"I_1[t-2]"``, ``"V_1[t]"``."""
    return [(_slot_name(n, lag), u) for lag in range(k - 1, -1, -1) for n, u in slot_labels]


def input_labels(variant: str, history: int = 0) -> list[tuple[str, str]]:
    """(name, unit) of a policy's inputs: the observation variant's entries, or with ``history``
    k ≥ 1 the window of k (observation, previous action) slots that :class:`HistoryObservation` gives."""
    labels = list(observation_labels(variant))  # type: ignore[arg-type]
    return window_labels([*labels, *ACTION_LABELS], history) if history else labels


class Window:
    """The last k slots [observation, previous action], oldest first, as one float32 vector: the
    mechanics of :class:`HistoryObservation`, shared with controllers that run a windowed policy."""

    def __init__(self, k: int, n_obs: int, n_act: int) -> None:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"the history window length k must be an integer ≥ 1 [agent steps], got {k!r}")
        self.k, self.n_obs, self.n_act = int(k), n_obs, n_act
        self._w = np.zeros((self.k, n_obs + n_act), np.float32)

    def reset(self, obs: np.ndarray, initial_action: np.ndarray | None = None) -> np.ndarray:
        """Every slot o_0 and the action before the first (zeros by default); returns the window."""
        a = np.zeros(self.n_act, np.float32) if initial_action is None else np.asarray(initial_action, np.float32)
        self._w[:] = np.concatenate([np.asarray(obs, np.float32).reshape(self.n_obs), a])
        return self.flat()

    def push(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Drop the oldest slot, append (obs, the action that led to it); returns the window."""
        self._w[:-1] = self._w[1:]
        self._w[-1] = np.concatenate(
            [np.asarray(obs, np.float32).reshape(self.n_obs), np.asarray(action, np.float32).reshape(self.n_act)]
        )
        return self.flat()

    def flat(self) -> np.ndarray:
        return self._w.reshape(-1).copy()


def windowed_episode(
    observations: np.ndarray, actions: np.ndarray, k: int, low: np.ndarray | None = None, high: np.ndarray | None = None
) -> np.ndarray:
    """The windows :class:`HistoryObservation` would have given along a recorded episode, from
    its N + 1 observations and N actions: row t is the window at agent step t (float32, shape
    (N + 1, k·(n_obs + n_act))). The actions enter as applied: clipped to [low, high] when the
    bounds are given, as the wrapper clips them; a dataset's actions already are."""
    obs = np.asarray(observations, np.float32)
    act = np.asarray(actions, np.float32)
    if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act) + 1:
        raise ValueError(f"an episode has one more observation than actions, got {obs.shape} and {act.shape}")
    if low is not None or high is not None:
        act = np.clip(act, low, high).astype(np.float32)
    window = Window(k, obs.shape[1], act.shape[1])
    rows = [window.reset(obs[0])]
    rows += [window.push(o, a) for o, a in zip(obs[1:], act)]
    return np.stack(rows)


__all__ = ["ACTION_LABELS", "Window", "input_labels", "window_labels", "windowed_episode"]
