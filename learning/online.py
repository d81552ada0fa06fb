"""Online TD3 fine-tuning (d3rlpy), initialised from the offline IQL model, resumable.

The start is IQL's actor and critics, targets included, copied into TD3 and checked
(:func:`learning.backends.d3rlpy.transfer_from_iql`, which says why not by d3rlpy's
``copy_policy_from``); the scalers are IQL's.

The online loop is the trainer's (:func:`learning.trainer.train_online`, the d3rlpy backend
:mod:`learning.backends.d3rlpy`), so that it can resume exactly: the replay buffer starts with the
offline dataset and grows by the online episodes; exploration is Gaussian noise in volts
from the run's own generator; after each episode the learner (weights, optimiser moments,
update count), the online episodes as arrays, the random states and the evaluation
history are checkpointed atomically in a weights-only file, and a restart rebuilds the
buffer (offline episodes, then the online ones in order) and continues from the next
episode, bit for bit (tested; the update count matters: TD3 updates its actor every
second update). Every ``eval_every`` steps
the greedy policy runs on held-out references (:func:`oracle.rollout.rollout_policy`, the episode
``grasp evaluate`` runs) and the best model is kept in ``best.pt``
(a weights-only learner file, what :func:`learning.runs.load_run` and export read).
``run.json`` records the settings, the offline dataset's identity and the IQL run; a
restart with other settings or data is refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.settings import setting, validate
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.oracle.rollout import rollout_policy  # the evaluation rollout: grasp evaluate's episode

from .backends.d3rlpy import EpisodeReplay, d3rlpy_learner, load_checkpoint, restore_random, transfer_from_iql
from .offline import dataset_record, quiet_d3rlpy
from .runs import check_record, save_learner
from .selection import with_stability
from .taskenv import TaskEnv
from .trainer import SELECTION_SEEDS, START_KEPT, Schedule, new_state, rates_per_s, resumed_state, train_online


@dataclass(frozen=True)
class TD3Settings:
    steps: int = setting(200_000, "env steps", min=1, min_inclusive=True)
    """Environment steps (the paper: 2·10⁵) [–]."""
    batch_size: int = setting(1024, "transitions", min=1, min_inclusive=True)
    """Transitions per update (the paper: 1024) [–]."""
    learning_rate: float = setting(3e-4, "–", min=0.0, max=0.1)
    """Actor and critic learning rate (the paper: 3·10⁻⁴), at most 0.1 (Adam at 1e9 turns the weights
    into NaN within an update) [–]."""
    target_noise: float = setting(0.2, "normalised action", min=0.0, min_inclusive=True)
    """Target-policy smoothing σ, in the normalised action space [–]."""
    target_clip: float = setting(0.5, "normalised action", min=0.0, min_inclusive=True)
    """Clip of the target smoothing noise, normalised [–]."""
    exploration_std: float = setting(0.5, "V", min=0.0, min_inclusive=True)
    """σ of the Gaussian exploration noise on the actor's voltages [V] (every TD3 arm and the IQL
    arm). 0.5 V, not the 0.05 V it was: 0.05 V held 10 ms from rest on both motors moves the grasp
    force by 2·10⁻⁶ N (the motors' friction takes it), against 0.025 N for 0.5 V, and the jaw by
    6·10⁻⁷ rad differentially against 2.4·10⁻⁴ rad (paper plant, measured): at 0.05 V the online
    transitions were the offline policy's own and taught the critic nothing about other actions.
    0.5 V is ~2 % of V_max, so exploring does not by itself drop the grasp."""
    episode_steps: int = setting(3000, "control steps", min=1, min_inclusive=True)
    """Length of an online episode [control steps]."""
    warmup: int = setting(0, "env steps", min=0, min_inclusive=True)
    """Online steps before updates start (the buffer already holds the offline data) [–]."""
    eval_every: int = setting(10_000, "env steps", min=1, min_inclusive=True)
    """Steps between evaluations on the selection references [–]."""
    eval_steps: int = setting(1000, "control steps", min=1, min_inclusive=True)
    """Length of an evaluation episode [control steps]."""
    seed: int = setting(0, "–", min=0, min_inclusive=True)
    """Seed of the run's generators."""

    def __post_init__(self) -> None:
        validate(self)


def make_td3(iql, settings: TD3Settings, env: GraspForceEnv, critic_layer_norm: bool = False):
    """d3rlpy's TD3 with the IQL networks' widths and scalers; ``critic_layer_norm`` puts a
    LayerNorm after each hidden activation of the critics (d3rlpy's ``use_layer_norm``)."""
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    hidden = [m.out_features for m in iql.impl.modules.policy._encoder._layers if hasattr(m, "out_features")]
    enc = VectorEncoderFactory(hidden_units=hidden)
    critic_enc = VectorEncoderFactory(hidden_units=hidden, use_layer_norm=True) if critic_layer_norm else enc
    td3 = d3rlpy.algos.TD3Config(
        batch_size=settings.batch_size,
        gamma=iql.config.gamma,
        actor_learning_rate=settings.learning_rate,
        critic_learning_rate=settings.learning_rate,
        target_smoothing_sigma=settings.target_noise,
        target_smoothing_clip=settings.target_clip,
        observation_scaler=iql.observation_scaler,
        action_scaler=iql.action_scaler,
        actor_encoder_factory=enc,
        critic_encoder_factory=critic_enc,
    ).create(device="cpu:0")
    td3.build_with_env(env)
    return td3


def check_observations(episodes: list[dict[str, np.ndarray]]) -> np.ndarray:
    """The observations the transfer is checked on: the offline dataset's first 256 steps."""
    from .offline import to_mdp_arrays

    return to_mdp_arrays(episodes)["observations"][:256]


def train_td3(
    iql,
    offline_episodes: list[dict[str, np.ndarray]],
    settings: TD3Settings,
    out: Path,
    params: GraspParams | None = None,
    stop_after_episodes: int | None = None,
    progress: Callable[[int], None] | None = None,
    dataset_id: str | None = None,
    init: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Fine-tune online into ``out`` (resuming from ``out/checkpoint.pt`` if present).

    ``init`` describes the IQL run for the record (its folder and settings). A resume must
    have the settings, plant, dataset and ``init`` of ``out/run.json``; ``RunError`` otherwise.
    """
    import d3rlpy
    import torch

    from .offline import make_mdp, to_mdp_arrays

    quiet_d3rlpy()
    p = params if params is not None else GraspParams()
    env = GraspForceEnv(p, max_steps=settings.episode_steps)
    d3rlpy.seed(settings.seed)
    torch.set_num_threads(1)
    td3 = make_td3(iql, settings, env)
    transfer_check = transfer_from_iql(iql, td3, check_observations(offline_episodes))
    rng = np.random.default_rng(settings.seed)
    ckpt = out / "checkpoint.pt"
    record = {
        "kind": "td3",
        "settings": asdict(settings),
        "params": p.to_dict(),
        "dataset": dataset_record(offline_episodes, dataset_id),
        "init": init,
    }
    check_record(out, record, resuming=ckpt.exists())
    state, payload = new_state(), None
    if ckpt.exists():
        td3, payload = load_checkpoint(ckpt)
        state = resumed_state(payload["state"])
    replay = EpisodeReplay(
        make_mdp(to_mdp_arrays(offline_episodes)).episodes, payload["online"] if payload is not None else ()
    )
    if payload is not None:
        restore_random(payload, rng)
    learner = d3rlpy_learner(
        td3,
        replay,
        rng,
        settings.exploration_std,
        settings.batch_size,
        lambda ev: save_learner(td3, out / "best.pt", evaluation=ev),
        ckpt,
    )

    def evaluate(step: int) -> dict[str, Any]:
        ev = rollout_policy(td3.predict, p, SELECTION_SEEDS, settings.eval_steps)
        return {"step": step, "mean_return": ev["mean_return"], "all_survived": ev["all_survived"]}

    schedule = Schedule(settings.steps, settings.warmup, settings.eval_every)
    evaluate = with_stability(evaluate, lambda: td3, TaskEnv.paper(p))  # an unstable loop is never kept
    run = train_online(learner, env, schedule, state, evaluate, stop_after_episodes, progress)
    wall, steps_here = run["wall_s_this_run"], run["steps_this_run"]
    return {
        "steps": state["step"],
        "steps_this_run": steps_here,
        "wall_s": wall,
        "env_steps_per_s": rates_per_s(steps_here, wall),
        "evals": state["evals"],
        "best": state["best"],
        "start_kept": run["start_kept"],
        **({"note": START_KEPT} if run["start_kept"] else {}),
        "transfer": transfer_check,
        "algo": td3,
    }
