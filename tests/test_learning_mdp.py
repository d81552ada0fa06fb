"""Learning on GraspForce-v1: new collections are v1, v0 datasets still load and train, n-step
targets and the discount per unit time."""

import json

import numpy as np
import pytest

pytest.importorskip("d3rlpy")
pytest.importorskip("minari")

from grasp_twin.learning.collect import CollectConfig, collect_dataset
from grasp_twin.learning.datasets import DatasetError, episodes_folder, load_episodes_of, load_minari, publish_dataset
from grasp_twin.learning.offline import IQLSettings, make_iql, make_mdp, to_mdp_arrays, train_iql
from grasp_twin.model.task.env import ENV_ID, ENV_V0

TINY = IQLSettings(updates=4, checkpoint_every=2, batch_size=16, hidden=(16, 16))


@pytest.fixture(autouse=True)
def _minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def _cfg(n=2, steps=20):
    return CollectConfig(oracle="pid", episodes=n, max_steps=steps)


def test_a_new_collection_is_v1_and_a_v0_one_is_not_resumed_into_it():
    _, data = collect_dataset("grasp/new-v0", _cfg())
    env = data.recover_environment().unwrapped
    assert data.spec.env_spec.id == ENV_ID and env.config.reward == "penalised" and env.config.penalty > 0
    assert json.loads(data.storage.metadata["description"])["env_id"] == ENV_ID
    # an unfinished collection recorded in v0: its rewards differ from v1's where an episode ended early
    work = episodes_folder("grasp/new-v0")
    ident = json.loads((work / "collection.json").read_text())
    (work / "collection.json").write_text(json.dumps(ident | {"env_id": ENV_V0}))
    with pytest.raises(DatasetError, match="env_id"):
        collect_dataset("grasp/new-v0", _cfg(3))


def test_a_v0_dataset_still_loads_recovers_the_papers_reward_and_trains(tmp_path):
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    _, v1 = collect_dataset("grasp/src-v0", _cfg())
    buffers = [
        EpisodeBuffer(
            id=i,
            seed=i,
            observations=ep.observations,
            actions=ep.actions,
            rewards=ep.rewards,
            terminations=ep.terminations,
            truncations=ep.truncations,
        )
        for i, ep in enumerate(v1.iterate_episodes())
    ]
    with pytest.warns(DeprecationWarning, match="out of date"):  # Gymnasium's note that v1 exists
        env = gym.make(ENV_V0, max_steps=20)
    publish_dataset(
        "grasp/old-v0",
        lambda: minari.create_dataset_from_buffers(
            dataset_id="grasp/old-v0",
            buffer=buffers,
            env=env,
            algorithm_name="pid",
            author="test",
            code_permalink="https://example.invalid",
            action_space=env.action_space,
            observation_space=env.observation_space,
        ),
    )
    old = load_minari("grasp/old-v0")
    assert old.spec.env_spec.id == ENV_V0
    assert old.recover_environment().unwrapped.config.reward == "paper"
    episodes, ident = load_episodes_of("grasp/old-v0")
    assert ident["episodes"] == 2 and ident["transitions"] == 40
    assert train_iql(episodes, TINY, tmp_path / "iql")["updates"] == 4


def test_n_step_targets_sum_the_discounted_rewards_and_stop_at_the_end():
    n, gamma = 3, IQLSettings().gamma
    ep = {
        "observations": np.arange(11, dtype=np.float32)[:, None].repeat(2, 1),
        "actions": np.zeros((10, 2), np.float32),
        "rewards": -np.arange(1, 11, dtype=np.float32),
        "terminations": np.eye(10, dtype=bool)[-1],
        "truncations": np.zeros(10, bool),
    }
    mdp = make_mdp(to_mdp_arrays([ep]), n, gamma)
    episode = mdp.episodes[0]
    t = mdp.transition_picker(episode, 2)
    assert t.interval == 3 and t.reward[0] == pytest.approx(-(3 + 4 * gamma + 5 * gamma**2), rel=1e-6)
    assert t.next_observation[0] == 5.0 and t.terminal == 0.0
    last = mdp.transition_picker(episode, 8)  # two steps before the terminal end: cut short, terminal
    assert last.interval == 2 and last.terminal == 1.0
    one = make_mdp(to_mdp_arrays([ep])).transition_picker(episode, 2)
    assert one.interval == 1 and one.reward[0] == -3.0
    with pytest.raises(ValueError, match="gamma"):
        make_mdp(to_mdp_arrays([ep]), 3)


def test_the_discount_comes_from_the_horizon_in_seconds():
    assert IQLSettings(discount_horizon=1.0).gamma == pytest.approx(np.exp(-1e-3))
    algo = make_iql(IQLSettings(discount_horizon=0.5, hidden=(8,)), np.zeros((4, 12), np.float32), 24.0)
    assert algo.config.gamma == pytest.approx(np.exp(-2e-3))
