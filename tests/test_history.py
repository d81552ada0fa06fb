"""HistoryObservation: the window holds the last k observations and applied actions, oldest first."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.task.env import GraspForceEnv, observation_labels
from grasp_twin.model.task.wrappers import HistoryObservation


def _env(**kw):
    return GraspForceEnv(observation="proximal", sensors=SensorSpec("realistic", "proximal"), max_steps=50, **kw)


def test_window_is_the_last_k_observations_and_actions_in_order():
    k = 4
    wrapped, raw = HistoryObservation(_env(), k), _env()
    w, _ = wrapped.reset(seed=5)
    o, _ = raw.reset(seed=5)
    n = len(o) + 2
    assert w.shape == (k * n,)
    slots = w.reshape(k, n)
    for j in range(k):  # reset: every slot is o_0, no action applied yet (zeros)
        np.testing.assert_array_equal(slots[j, :-2], o)
        np.testing.assert_array_equal(slots[j, -2:], 0.0)
    rng = np.random.default_rng(1)
    obs, acts = [o], []
    for t in range(7):
        a = rng.uniform(-3, 3, 2).astype(np.float32)
        a[1] = 40.0 if t == 2 else a[1]  # beyond V_max: the window holds the applied (saturated) 24 V
        w, r, _term, _trunc, _ = wrapped.step(a)
        o, r_raw, *_ = raw.step(a)
        assert r == r_raw
        obs.append(o)
        acts.append(np.clip(a, -24, 24))
        slots = w.reshape(k, n)
        for j in range(k):  # slot j (oldest first) is step t+1−(k−1)+j; before the episode: o_0 and zeros
            s = t + 1 - (k - 1) + j
            np.testing.assert_array_equal(slots[j, :-2], obs[max(s, 0)])
            np.testing.assert_array_equal(slots[j, -2:], acts[s - 1] if s >= 1 else 0.0)
    assert acts[2][1] == 24.0


def test_labels_name_every_entry_with_its_unit():
    wrapped = HistoryObservation(_env(), 3)
    names = [n for n, _ in wrapped.labels]
    assert len(wrapped.labels) == wrapped.observation_space.shape[0] == 3 * 10
    assert names[:2] == ["theta_m1[t-2]", "omega_m1[t-2]"] and names[-3:] == ["theta_ref_rate[t]", "V_1[t]", "V_2[t]"]
    units = dict(observation_labels("proximal"))
    assert dict(wrapped.labels)["I_1[t-1]"] == units["I_1"] == "A" and dict(wrapped.labels)["V_2[t-2]"] == "V"


def test_a_new_episode_refills_the_window():
    wrapped = HistoryObservation(_env(), 3)
    wrapped.reset(seed=0)
    for _ in range(5):
        wrapped.step(np.array([1.0, -1.0], np.float32))
    w, _ = wrapped.reset(seed=1)
    slots = w.reshape(3, -1)
    assert np.all(slots == slots[-1]) and np.all(slots[:, -2:] == 0.0)


def test_check_env_passes():
    check_env(HistoryObservation(_env(), 3), skip_render_check=True)


@pytest.mark.parametrize("k", [0, -1, 2.5, True])
def test_bad_window_length_is_refused(k):
    with pytest.raises(ValueError, match="k must be an integer ≥ 1"):
        HistoryObservation(_env(), k)


def test_labels_of_the_wrong_size_are_refused():
    with pytest.raises(ValueError, match="3 observation and 2 action labels for an env with 8 observations"):
        HistoryObservation(_env(), 2, labels=[("a", ""), ("b", ""), ("c", "")])


def test_a_recorded_episode_windows_as_the_wrapper_gave_it():
    """Offline data and the online env see the same windows: an episode replayed through the
    wrapper equals ``windowed_episode`` of its recorded observations and actions (actions beyond
    ±V_max clipped as the wrapper clips them)."""
    import gymnasium as gym

    from grasp_twin.model.task.history import windowed_episode

    obs: list[np.ndarray] = []

    class Record(gym.Wrapper):  # what the env returned, beneath the window
        def reset(self, **kw):
            o, info = self.env.reset(**kw)
            obs.append(o)
            return o, info

        def step(self, a):
            o, *rest = self.env.step(a)
            obs.append(o)
            return (o, *rest)

    env = GraspForceEnv(observation="proximal", sensors=SensorSpec("realistic", channels="proximal"))
    wrapped = HistoryObservation(Record(env), 3)
    rng = np.random.default_rng(4)
    w, _ = wrapped.reset(seed=2)
    acts, windows = [], [w]
    for _ in range(12):
        a = rng.uniform(-30.0, 30.0, 2).astype(np.float32)  # some beyond the ±24 V the actuator saturates at
        w, *_ = wrapped.step(a)
        acts.append(a)
        windows.append(w)
    got = windowed_episode(np.array(obs), np.array(acts), 3, env.action_space.low, env.action_space.high)
    np.testing.assert_array_equal(got, np.array(windows))
    with pytest.raises(ValueError, match="one more observation than actions"):
        windowed_episode(np.array(obs), np.array(acts[:-2]), 3)


def test_the_gymnasium_wrappers_live_in_one_module():
    import inspect

    import gymnasium as gym

    from grasp_twin.learning import residual_train, sb3
    from grasp_twin.model.task import history, wrappers

    def defined(module):
        return {
            n
            for n, c in vars(module).items()
            if inspect.isclass(c) and issubclass(c, gym.Wrapper) and c.__module__ == module.__name__
        }

    assert defined(wrappers) == {"HistoryObservation", "ScaledEnv", "StandardisedObservation"}
    assert not any(defined(m) for m in (history, sb3, residual_train))
