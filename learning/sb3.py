"""Online TD3 on stable-baselines3, initialised from the offline IQL model, resumable.

The second library of the online stage (:mod:`learning.online` is d3rlpy's). SB3 has no
scalers, so :class:`model.task.wrappers.ScaledEnv` gives its TD3 what the IQL networks saw, with d3rlpy's
own formulas (d3rlpy 2.8.1 ``StandardObservationScaler`` and ``MinMaxActionScaler``)::

    x̃ = (x − μ) / (σ + ε)                       observations, ε = the scaler's eps (10⁻³)
    u = u_min + (ã + 1)/2 · (u_max − u_min)      ã ∈ [−1, 1] → volts

all in float32 as d3rlpy computes them, so the scaled observations are bit-equal.

Transfer: d3rlpy's IQL actor is a ``NormalPolicy``: encoder [Linear, ReLU]×k, then a mean
head ``_mu`` whose tanh is the greedy action (``ActionOutput.squashed_mu``; the log-std
head only shapes the exploration of IQL's advantage-weighted regression and has no
counterpart). SB3's TD3 actor is ``mu = [Linear, ReLU]×k, Linear, Tanh``: the encoder's
linear layers and ``_mu`` go into it one to one. Each d3rlpy critic is
``[Linear, ReLU]×k`` on ``cat(x̃, ã)`` then ``_fc``; SB3's critic ``qf{i}`` is the same
MLP on the same concatenation. IQL's target critics go into ``critic_target``, its actor
into ``actor_target`` (IQL has no target actor). :func:`verify_transfer_sb3` checks the
greedy actions [V] and every Q-value, targets included.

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

from .backends.sb3 import fill_offline, import_sb3, load_checkpoint, sb3_learner
from .offline import dataset_record, quiet_d3rlpy
from .online import SELECTION_SEEDS, TD3Settings, make_td3, rollout_policy
from .runs import check_record, save_learner
from .trainer import Schedule, new_state, rates_per_s, resumed_state, train_online

LIBRARIES = ("sb3", "d3rlpy")
# the TD3Settings fields this loop implements; a field added for a d3rlpy-only remedy is refused when set
IMPLEMENTED = frozenset(
    {
        "steps",
        "batch_size",
        "learning_rate",
        "target_noise",
        "target_clip",
        "exploration_std",
        "episode_steps",
        "warmup",
        "eval_every",
        "eval_steps",
        "seed",
    }
)


def check_implemented(settings: TD3Settings) -> None:
    """Refuse settings this loop would ignore: any field outside :data:`IMPLEMENTED` that is
    not at its default (a remedy implemented for d3rlpy only)."""
    from dataclasses import MISSING, fields

    from grasp_twin.model.settings import SettingError

    for f in fields(settings):
        default = (
            f.default
            if f.default is not MISSING
            else (f.default_factory() if f.default_factory is not MISSING else MISSING)
        )
        value = getattr(settings, f.name)
        if f.name not in IMPLEMENTED and value != default:
            raise SettingError(
                f"{type(settings).__name__}.{f.name} = {value!r} is not implemented on "
                "stable-baselines3 (the sb3 library runs plain TD3); use the d3rlpy library"
            )


# --- architecture and transfer ---------------------------------------------------------
def _linears(seq, tail: tuple = ()) -> list:
    """The Linear layers of ``seq`` after checking it is [Linear, ReLU]×k followed by ``tail``."""
    from torch import nn

    kinds = [type(m) for m in seq]
    want = [nn.Linear, nn.ReLU] * ((len(kinds) - len(tail)) // 2) + list(tail)
    if kinds != want:
        raise ValueError(
            f"network layers {[t.__name__ for t in kinds]} are not the MLP the transfer maps "
            f"({[t.__name__ for t in want]}); LayerNorm, dropout or other activations have no "
            "counterpart on the other side"
        )
    return [m for m in seq if isinstance(m, nn.Linear)]


def _d3_actor(policy) -> list:
    """Encoder layers, then the mean head (IQL's ``_mu``) or TD3's ``_fc``; tanh follows in both."""
    return _linears(policy._encoder._layers) + [policy._mu if hasattr(policy, "_mu") else policy._fc]


def _d3_critic(q) -> list:
    return _linears(q._encoder._layers) + [q._fc]


def _sb3_actor(actor) -> list:
    from torch import nn

    return _linears(actor.mu, (nn.Linear, nn.Tanh))


def _sb3_critics(critic) -> list[list]:
    from torch import nn

    return [_linears(q, (nn.Linear,)) for q in critic.q_networks]


def _copy(src: list, dst: list, what: str) -> None:
    import torch

    shapes = [tuple(m.weight.shape) for m in src], [tuple(m.weight.shape) for m in dst]
    if shapes[0] != shapes[1]:
        raise ValueError(f"{what}: layer shapes differ, {shapes[0]} against {shapes[1]}")
    with torch.no_grad():
        for s, d in zip(src, dst):
            d.weight.copy_(s.weight)
            d.bias.copy_(s.bias)


def make_sb3_td3(iql, settings: TD3Settings, env: ScaledEnv, buffer_size: int):
    """SB3's TD3 with the IQL networks' layer widths and ReLU, the run's settings, d3rlpy
    TD3's defaults where the settings have no field (τ = 0.005, actor every 2nd update)."""
    import d3rlpy
    from torch import nn

    sb3 = import_sb3()
    from stable_baselines3.common.logger import Logger

    hidden = [m.out_features for m in _d3_actor(iql.impl.modules.policy)[:-1]]
    critic_hidden = [m.out_features for m in _d3_critic(iql.impl.modules.q_funcs[0])[:-1]]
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


def transfer_to_sb3(iql, model) -> None:
    """Copy IQL's actor (encoder + mean head) into SB3's actor and target actor, and IQL's
    critics and target critics into SB3's critic and target critic."""
    src, pol = iql.impl.modules, model.policy
    for actor in (pol.actor, pol.actor_target):
        _copy(_d3_actor(src.policy), _sb3_actor(actor), "actor")
    for d3_qs, critic in ((src.q_funcs, pol.critic), (src.targ_q_funcs, pol.critic_target)):
        for i, (q, lin) in enumerate(zip(d3_qs, _sb3_critics(critic), strict=True)):
            _copy(_d3_critic(q), lin, f"critic {i}")


def transfer_to_d3rlpy(model, td3) -> None:
    """The reverse, into a d3rlpy TD3 learner (actor, target actor, critics, target critics)."""
    pol, dst = model.policy, td3.impl.modules
    for actor, d3 in ((pol.actor, dst.policy), (pol.actor_target, dst.targ_policy)):
        _copy(_sb3_actor(actor), _d3_actor(d3), "actor")
    for critic, d3_qs in ((pol.critic, dst.q_funcs), (pol.critic_target, dst.targ_q_funcs)):
        for i, (lin, q) in enumerate(zip(_sb3_critics(critic), d3_qs, strict=True)):
            _copy(lin, _d3_critic(q), f"critic {i}")


def sb3_predict(model, env: ScaledEnv) -> Callable[[np.ndarray], np.ndarray]:
    """Greedy volts of the SB3 actor for raw observations (a batch)."""
    import torch

    def predict(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = model.policy.actor(torch.from_numpy(env.observation(obs))).numpy()
        return env.action(a)

    return predict


def verify_transfer_sb3(d3, model, env: ScaledEnv, observations: np.ndarray) -> dict[str, float]:
    """Greedy actions [V] and the Q-values of every critic (online and target) of the
    d3rlpy model ``d3`` (IQL or TD3) and of SB3's TD3 on ``observations``; SB3's side sees
    the observations through ``env`` (the wrapper), d3rlpy's through its own scaler.
    Raises if an action differs by more than 10⁻⁵ V or a Q-value by more than 10⁻⁴."""
    import torch

    src, pol = d3.impl.modules, model.policy
    a_d3 = d3.predict(observations)
    with torch.no_grad():
        x_d3 = d3.observation_scaler.transform(torch.as_tensor(observations, dtype=torch.float32))
        x_sb3 = torch.from_numpy(env.observation(observations))
        a_n = d3.action_scaler.transform(torch.as_tensor(a_d3, dtype=torch.float32))
        ta_d3 = (src.targ_policy if hasattr(src, "targ_policy") else src.policy)(x_d3).squashed_mu
        ta_sb3 = pol.actor_target(x_sb3)
        q = [
            (torch.stack([f(x_d3, a_n).q_value for f in qs]), torch.stack(list(c(x_sb3, a_n))))
            for qs, c in ((src.q_funcs, pol.critic), (src.targ_q_funcs, pol.critic_target))
        ]
    diffs = {
        "max_observation_diff": float((x_d3 - x_sb3).abs().max()),
        "max_action_diff_V": float(np.abs(a_d3 - sb3_predict(model, env)(observations)).max()),
        "max_target_action_diff": float((ta_d3 - ta_sb3).abs().max()),
        "max_q_diff": float((q[0][0] - q[0][1]).abs().max()),
        "max_target_q_diff": float((q[1][0] - q[1][1]).abs().max()),
    }
    if (
        diffs["max_action_diff_V"] > 1e-5
        or diffs["max_target_action_diff"] > 1e-6
        or max(diffs["max_q_diff"], diffs["max_target_q_diff"]) > 1e-4
        or diffs["max_observation_diff"] > 0
    ):
        raise AssertionError(
            f"the SB3 model differs from the d3rlpy one: {diffs} (action in V, observation and "
            "target action normalised)"
        )
    return diffs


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
    transfer_to_sb3(iql, model)
    obs_check = np.concatenate([e["observations"][:-1] for e in offline_episodes])[:256]
    transfer_check = verify_transfer_sb3(iql, model, env, obs_check)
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

    learner = sb3_learner(model, rng, settings.exploration_std, half, n_offline, ckpt, save_best, settings.batch_size)
    run = train_online(
        learner,
        env,
        Schedule(settings.steps, settings.warmup, settings.eval_every),
        state,
        evaluate,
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
        "transfer": transfer_check,
        "algo": model,
    }
