"""Online TD3 on stable-baselines3, initialised from the offline IQL model, resumable.

The second library of the online stage (:mod:`learning.online` is d3rlpy's). SB3 has no
scalers, so :class:`model.task.wrappers.ScaledEnv` gives its TD3 what the IQL networks saw, with d3rlpy's
own formulas (d3rlpy 2.8.1 ``StandardObservationScaler`` and ``MinMaxActionScaler``)::

    x̃ = (x − μ) / (σ + ε)                       observations, ε = the scaler's eps (10⁻³)
    u = u_min + (ã + 1)/2 · (u_max − u_min)      ã ∈ [−1, 1] → volts

all in float32 as d3rlpy computes them, so the scaled observations are bit-equal.

The start is IQL's actor and critics, targets included, copied into SB3's TD3 and checked
(:func:`learning.backends.sb3.transfer_from_iql`); settings this loop would ignore are refused
(:func:`learning.backends.sb3.check_implemented`).

The loop is the trainer's (:func:`learning.trainer.train_online`), as the d3rlpy path's is
(same references, exploration generator, evaluation on the selection references and
selection rule), on the SB3 backend (:mod:`learning.backends.sb3`); each update is SB3's
own ``TD3.train``: the replay buffer starts with the offline dataset (scaled, with its
true next observations) and grows by the online steps. After each episode the SB3
policy (actors, critics, targets), both optimisers, the update count (the actor is
updated every ``policy_delay`` = 2 updates), the online transitions, the random states
and the run's state are written atomically to a weights-only ``checkpoint.pt``; a
restart continues bit for bit (tested). SB3's own ``save`` is not used: its zip holds
cloudpickled objects, which this package never reads (see :mod:`learning.runs`). The
best model is copied back into a d3rlpy TD3 learner and saved as ``best.pt``, so
:func:`learning.runs.load_run`, export and the card read an SB3 run like a d3rlpy one;
``run.json`` carries ``"library": "sb3"``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.model.task.wrappers import ScaledEnv

from .backends.sb3 import (
    check_implemented,
    fill_offline,
    import_sb3,
    layer_widths,
    load_checkpoint,
    sb3_learner,
    sb3_predict,
    transfer_from_iql,
    transfer_to_d3rlpy,
)
from .offline import dataset_record, quiet_d3rlpy
from .online import SELECTION_SEEDS, TD3Settings, check_observations, make_td3, rollout_policy
from .runs import check_record, save_learner
from .selection import with_stability
from .taskenv import TaskEnv
from .trainer import START_KEPT, Schedule, new_state, rates_per_s, resumed_state, train_online

LIBRARIES = ("sb3", "d3rlpy")


def make_sb3_td3(iql, settings: TD3Settings, env: ScaledEnv, buffer_size: int):
    """SB3's TD3 with the IQL networks' layer widths and ReLU, the run's settings, d3rlpy
    TD3's defaults where the settings have no field (τ = 0.005, actor every 2nd update)."""
    import d3rlpy
    from torch import nn

    sb3 = import_sb3()
    from stable_baselines3.common.logger import Logger

    hidden, critic_hidden = layer_widths(iql)
    defaults = d3rlpy.algos.TD3Config()
    model = sb3.TD3(
        "MlpPolicy",
        env,
        learning_rate=settings.learning_rate,
        buffer_size=buffer_size,
        learning_starts=settings.warmup,
        batch_size=settings.batch_size,
        tau=defaults.tau,
        gamma=iql.config.gamma,
        train_freq=1,
        gradient_steps=1,
        policy_delay=defaults.update_actor_interval,
        target_policy_noise=settings.target_noise,
        target_noise_clip=settings.target_clip,
        seed=settings.seed,
        device="cpu",
        policy_kwargs={
            "net_arch": {"pi": hidden, "qf": critic_hidden},
            "activation_fn": nn.ReLU,
            "n_critics": len(iql.impl.modules.q_funcs),
        },
    )
    model.set_logger(Logger(folder=None, output_formats=[]))  # train() records its losses; nothing is written
    return model


# --- the online loop -------------------------------------------------------------------
def train_sb3(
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
    """:func:`learning.online.train_td3` on stable-baselines3: same arguments, same files
    (``run.json`` with ``"library": "sb3"``, ``checkpoint.pt``, ``best.pt`` as a d3rlpy
    learner), same result keys; ``"algo"`` is the SB3 model at the end of this call."""
    import torch

    check_implemented(settings)
    quiet_d3rlpy()
    torch.set_num_threads(1)
    p = params if params is not None else GraspParams()
    base = GraspForceEnv(p, max_steps=settings.episode_steps)
    env = ScaledEnv(base, iql.observation_scaler, iql.action_scaler)
    n_offline = int(sum(len(e["actions"]) for e in offline_episodes))
    model = make_sb3_td3(iql, settings, env, buffer_size=n_offline + settings.steps)
    transfer_check = transfer_from_iql(iql, model, env, check_observations(offline_episodes))
    best_learner = make_td3(iql, settings, base)  # the file format of best.pt, read by load_run and export
    ckpt = out / "checkpoint.pt"
    record = {
        "kind": "td3",
        "library": "sb3",
        "settings": asdict(settings),
        "params": p.to_dict(),
        "dataset": dataset_record(offline_episodes, dataset_id),
        "init": init,
    }
    check_record(out, record, resuming=ckpt.exists())
    fill_offline(model.replay_buffer, offline_episodes, env)
    rng = np.random.default_rng(settings.seed)
    state = resumed_state(load_checkpoint(ckpt, model, n_offline, rng)) if ckpt.exists() else new_state()
    predict = sb3_predict(model, env)
    half = (env.maximum - env.minimum) / 2  # exploration noise in volts → normalised units

    def save_best(ev: dict[str, Any]) -> None:
        transfer_to_d3rlpy(model, best_learner)
        save_learner(best_learner, out / "best.pt", evaluation=ev, library="sb3")

    def evaluate(step: int) -> dict[str, Any]:
        ev = rollout_policy(predict, p, SELECTION_SEEDS, settings.eval_steps)
        return {"step": step, "mean_return": ev["mean_return"], "all_survived": ev["all_survived"]}

    def candidate():  # the SB3 actor in a d3rlpy learner, what the linearisation reads
        transfer_to_d3rlpy(model, best_learner)
        return best_learner

    learner = sb3_learner(model, rng, settings.exploration_std, half, n_offline, ckpt, save_best, settings.batch_size)
    run = train_online(
        learner,
        env,
        Schedule(settings.steps, settings.warmup, settings.eval_every),
        state,
        with_stability(evaluate, candidate, TaskEnv.paper(p)),
        stop_after_episodes,
        progress,
    )
    wall, steps_here = run["wall_s_this_run"], run["steps_this_run"]
    return {
        "library": "sb3",
        "steps": state["step"],
        "steps_this_run": steps_here,
        "wall_s": wall,
        "env_steps_per_s": rates_per_s(steps_here, wall),
        "updates_per_s": rates_per_s(run["updates_this_run"], run["update_s_this_run"]),
        "evals": state["evals"],
        "best": state["best"],
        "start_kept": run["start_kept"],
        **({"note": START_KEPT} if run["start_kept"] else {}),
        "transfer": transfer_check,
        "algo": model,
    }


__all__ = ["LIBRARIES", "check_implemented", "make_sb3_td3", "train_sb3"]  # check_implemented: the CLI imports it here
