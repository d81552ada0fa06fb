"""The stable-baselines3 backend of the online trainer: SB3's TD3 on its own replay buffer.

The replay is SB3's ``ReplayBuffer``: the offline transitions first (:func:`fill_offline`, scaled,
with their true next observations), then the online steps; a batch is SB3's own uniform draw or
an arm's mixture (:func:`sample_rows`). One update is SB3's ``TD3.train`` for one gradient step
(its rates through :func:`split_rate_td3` where the actor's differs), or :func:`td3_update`, the
same step with an arm's changes. The exploratory action is the actor's normalised action plus
Gaussian noise from the run's generator, clipped to [−1, 1]. The checkpoint
(:func:`save_checkpoint`) is a weights-only file of the policy, both optimisers, the update count,
the online transitions and every random state.

The start is IQL's networks (:func:`transfer_from_iql`). d3rlpy's IQL actor is a ``NormalPolicy``:
encoder [Linear, ReLU]×k, then a mean head ``_mu`` whose tanh is the greedy action (the log-std
head only shapes IQL's advantage-weighted regression and has no counterpart); SB3's TD3 actor is
``mu = [Linear, ReLU]×k, Linear, Tanh``, so the encoder's linear layers and ``_mu`` go into it one
to one. Each d3rlpy critic is ``[Linear, ReLU]×k`` on ``cat(x̃, ã)`` then ``_fc``, SB3's ``qf{i}``
the same MLP on the same concatenation. :func:`verify_transfer` checks greedy actions [V] and every
Q-value, targets included; :func:`transfer_to_d3rlpy` copies a model back into a d3rlpy learner.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import atomic_path
from grasp_twin.model.task.wrappers import ScaledEnv

from ..offline import _rng_state, _set_rng_state
from ..runs import generator_state, set_generator_state
from ..trainer import Learner, Rates

CHECKPOINT_FORMAT = 1
_BUFFER = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def import_sb3():
    """stable_baselines3, imported without the notice that the legacy ``gym`` package (a
    d3rlpy dependency, found by SB3's compatibility probe) prints on stderr."""
    with contextlib.redirect_stderr(io.StringIO()):
        import stable_baselines3
    return stable_baselines3


# the TD3Settings fields SB3's loop implements; a field added for a d3rlpy-only remedy is refused when set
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


def check_implemented(settings) -> None:
    """Refuse settings SB3's loop would ignore: any field of the settings dataclass outside
    :data:`IMPLEMENTED` that is not at its default (a remedy implemented for d3rlpy only)."""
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


# --- the transfer between d3rlpy's networks and SB3's -----------------------------------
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


def layer_widths(iql) -> tuple[list[int], list[int]]:
    """The hidden widths of IQL's actor and critics (ValueError where they are not the MLP the transfer maps)."""
    src = iql.impl.modules
    actor = [m.out_features for m in _d3_actor(src.policy)[:-1]]
    return actor, [m.out_features for m in _d3_critic(src.q_funcs[0])[:-1]]


def transfer_from_iql(iql, model, env: ScaledEnv, observations: np.ndarray) -> dict[str, float]:
    """Copy IQL's actor (encoder + mean head) into SB3's actor and target actor (IQL has no target
    actor), IQL's critics and target critics into SB3's critic and target critic, then check the
    copy on ``observations`` (:func:`verify_transfer`, whose figures it returns)."""
    src, pol = iql.impl.modules, model.policy
    for actor in (pol.actor, pol.actor_target):
        _copy(_d3_actor(src.policy), _sb3_actor(actor), "actor")
    for d3_qs, critic in ((src.q_funcs, pol.critic), (src.targ_q_funcs, pol.critic_target)):
        for i, (q, lin) in enumerate(zip(d3_qs, _sb3_critics(critic), strict=True)):
            _copy(_d3_critic(q), lin, f"critic {i}")
    return verify_transfer(iql, model, env, observations)


def transfer_to_d3rlpy(model, td3) -> None:
    """SB3's networks into a d3rlpy TD3 learner (actor, target actor, critics, target critics; the
    file format of ``best.pt``). The critics go over module by module, LayerNorm ones included (an
    arm's fresh critics), after checking their kinds and shapes."""
    import torch

    pol, dst = model.policy, td3.impl.modules
    for actor, d3 in ((pol.actor, dst.policy), (pol.actor_target, dst.targ_policy)):
        _copy(_sb3_actor(actor), _d3_actor(d3), "actor")
    for critic, d3_qs in ((pol.critic, dst.q_funcs), (pol.critic_target, dst.targ_q_funcs)):
        for i, (seq, q) in enumerate(zip(critic.q_networks, d3_qs, strict=True)):
            src = [m for m in seq if any(True for _ in m.parameters())]
            to = [m for m in q._encoder._layers if any(True for _ in m.parameters())] + [q._fc]
            if [(type(m), tuple(m.weight.shape)) for m in src] != [(type(m), tuple(m.weight.shape)) for m in to]:
                raise ValueError(f"critic {i}: the SB3 and d3rlpy layers differ ({src} against {to})")
            with torch.no_grad():
                for s, d in zip(src, to):
                    d.weight.copy_(s.weight)
                    d.bias.copy_(s.bias)


def sb3_predict(model, env: ScaledEnv) -> Callable[[np.ndarray], np.ndarray]:
    """Greedy volts of the SB3 actor for raw observations (a batch)."""
    import torch

    def predict(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = model.policy.actor(torch.from_numpy(env.observation(obs))).numpy()
        return env.action(a)

    return predict


def verify_transfer(d3, model, env: ScaledEnv, observations: np.ndarray) -> dict[str, float]:
    """Greedy actions [V] and the Q-values of every critic (online and target) of the
    d3rlpy model ``d3`` (IQL or TD3) and of SB3's TD3 on ``observations``; SB3's side sees
    the observations through ``env`` (the wrapper), d3rlpy's through its own scaler.
    Raises outside :func:`learning.backends.d3rlpy.check_transfer`'s tolerance."""
    import torch

    from .d3rlpy import check_transfer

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
    check_transfer(
        diffs, "the SB3 model differs from the d3rlpy one", "action in V, observation and target action normalised"
    )
    return diffs


def fill_offline(buffer, episodes: list[dict[str, np.ndarray]], env: ScaledEnv) -> int:
    """The offline transitions, scaled, at the start of SB3's buffer: each step's
    observation and its true next one; a terminated episode's last step is terminal, a
    truncated one's a timeout (bootstrapped). Returns their count."""
    rows = {k: [] for k in _BUFFER}
    for ep in episodes:
        n = len(ep["actions"])
        obs = env.observation(ep["observations"])
        term = np.asarray(ep["terminations"], bool)
        done = term | np.asarray(ep["truncations"], bool)
        done[-1] = True  # an episode cut short by the recorder ends here too
        rows["observations"].append(obs[:-1])
        rows["next_observations"].append(obs[1:])
        rows["actions"].append(env.normalise(ep["actions"]))
        rows["rewards"].append(np.asarray(ep["rewards"], np.float32))
        rows["dones"].append(done.astype(np.float32))
        rows["timeouts"].append((done & ~term).astype(np.float32))
        if obs.shape[0] != n + 1:
            raise ValueError(f"an episode has {obs.shape[0]} observations for {n} actions; need N + 1")
    arrays = {k: np.concatenate(v) for k, v in rows.items()}
    _write(buffer, 0, arrays)
    return len(arrays["rewards"])


def _write(buffer, start: int, arrays: dict[str, np.ndarray]) -> None:
    n = len(arrays["rewards"])
    if start + n > buffer.buffer_size:
        raise ValueError(f"{start + n} transitions do not fit the replay buffer of {buffer.buffer_size}")
    for k in _BUFFER:
        getattr(buffer, k)[start : start + n] = np.asarray(arrays[k]).reshape((n, 1) + getattr(buffer, k).shape[2:])
    buffer.pos = start + n


def save_checkpoint(model, n_offline: int, path: Path, state: dict[str, Any], rng: np.random.Generator) -> None:
    """SB3's policy (actors, critics, targets), both optimisers, the update count, the online
    transitions (rows from ``n_offline`` on), the random states and the run's state, atomically, in
    a weights-only file (SB3's own ``save`` zip holds cloudpickled objects, which this package never reads)."""
    import torch

    rb = model.replay_buffer
    online = {k: torch.from_numpy(getattr(rb, k)[n_offline : rb.pos].copy()) for k in _BUFFER}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "library": "sb3",
        "policy": model.policy.state_dict(),
        "actor_optimizer": model.actor.optimizer.state_dict(),
        "critic_optimizer": model.critic.optimizer.state_dict(),
        "n_updates": int(model._n_updates),
        "online": online,
        "rng": _rng_state(),
        "explore_rng": generator_state(rng),
        "state": state,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: Path, model, n_offline: int, rng: np.random.Generator) -> dict[str, Any]:
    """Restore a checkpoint of :func:`save_checkpoint` into ``model`` (its online rows after the
    ``n_offline`` ones already written) and every random state; returns the run's state."""
    import torch

    from ..runs import RunError

    try:
        payload = torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001 (corrupt, truncated, or another format)
        raise RunError(f"{path} is not an SB3 checkpoint of this version ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT or payload.get("library") != "sb3":
        raise RunError(f"{path} is not an SB3 checkpoint of format {CHECKPOINT_FORMAT}")
    model.policy.load_state_dict(payload["policy"])
    model.actor.optimizer.load_state_dict(payload["actor_optimizer"])
    model.critic.optimizer.load_state_dict(payload["critic_optimizer"])
    model._n_updates = payload["n_updates"]
    _write(model.replay_buffer, n_offline, {k: v.numpy() for k, v in payload["online"].items()})
    _set_rng_state(payload["rng"])
    set_generator_state(rng, payload["explore_rng"])
    return payload["state"]


def sample_rows(buffer, n_offline: int, batch_size: int, share: float | None) -> np.ndarray:
    """Rows of SB3's buffer for one batch. ``share`` None: SB3's own uniform draw over the
    filled rows (``ReplayBuffer.sample``); else round(share·B) rows from the offline ones
    [0, n_offline) and the rest from the online ones, all offline while there are none."""
    upper = buffer.buffer_size if buffer.full else buffer.pos
    if share is None:
        return np.random.randint(0, upper, size=batch_size)
    k = round(share * batch_size) if upper > n_offline else batch_size
    parts = [np.random.randint(0, n_offline, size=k)] if k else []
    if batch_size - k:
        parts.append(np.random.randint(n_offline, upper, size=batch_size - k))
    return np.concatenate(parts)


def td3_update(
    model,
    rows: np.ndarray,
    n_offline: int,
    critic_lr: float,
    actor_lr: float,
    critic_only: bool,
    alpha: float | None,
    bc_lambda: float,
) -> None:
    """One gradient step of SB3's ``TD3.train`` on the buffer rows ``rows``, with the arm's
    changes: ``critic_only`` leaves the actor and target actor alone (the critics and their
    targets go on), ``alpha`` not None uses the TD3+BC actor loss (module docstring) with the
    BC term on the rows below ``n_offline``. None and False: SB3's step exactly."""
    import torch as th
    from stable_baselines3.common.utils import polyak_update
    from torch.nn import functional as F

    model.policy.set_training_mode(True)
    for opt, lr in ((model.actor.optimizer, actor_lr), (model.critic.optimizer, critic_lr)):
        for group in opt.param_groups:
            group["lr"] = lr
    model._n_updates += 1
    data = model.replay_buffer._get_samples(rows)
    with th.no_grad():
        noise = data.actions.clone().data.normal_(0, model.target_policy_noise)
        noise = noise.clamp(-model.target_noise_clip, model.target_noise_clip)
        next_actions = (model.actor_target(data.next_observations) + noise).clamp(-1, 1)
        next_q = th.cat(model.critic_target(data.next_observations, next_actions), dim=1)
        next_q, _ = th.min(next_q, dim=1, keepdim=True)
        target_q = data.rewards + (1 - data.dones) * model.gamma * next_q
    current_q = model.critic(data.observations, data.actions)
    critic_loss = sum(F.mse_loss(q, target_q) for q in current_q)
    model.critic.optimizer.zero_grad()
    critic_loss.backward()
    model.critic.optimizer.step()
    if model._n_updates % model.policy_delay != 0:
        return
    if not critic_only:
        pi = model.actor(data.observations)
        q1 = model.critic.q1_forward(data.observations, pi)
        if alpha is None:
            actor_loss = -q1.mean()
        else:
            actor_loss = -bc_lambda / q1.abs().mean().detach() * q1.mean()
            offline = th.from_numpy(rows < n_offline)
            if alpha > 0 and bool(offline.any()):
                actor_loss = actor_loss + alpha * F.mse_loss(pi[offline], data.actions[offline])
        model.actor.optimizer.zero_grad()
        actor_loss.backward()
        model.actor.optimizer.step()
    polyak_update(model.critic.parameters(), model.critic_target.parameters(), model.tau)
    if not critic_only:
        polyak_update(model.actor.parameters(), model.actor_target.parameters(), model.tau)


def split_rate_td3(base):
    """SB3's TD3 with the actor's and the critic's learning rates apart, the actor's held at 0 through
    the critic's warm-up. SB3 has one schedule (``learning_rate``) for both optimisers, applied by
    ``_update_learning_rate`` at every ``train`` call; this subclass overrides that method, the place
    SB3 sets rates, with the run's :class:`learning.trainer.Rates` at the env step ``step`` (set by
    the learner before each ``train``)."""

    class SplitRateTD3(base):
        rates: Rates | None = None
        """The run's learning rates."""
        step: int = 0
        """The env step of the next update [–]."""

        def _update_learning_rate(self, optimizers) -> None:
            assert self.rates is not None
            for g in self.actor.optimizer.param_groups:
                g["lr"] = float(self.rates.actor(self.step, self._n_updates))
            for g in self.critic.optimizer.param_groups:
                g["lr"] = self.rates.learning_rate

    return SplitRateTD3


def sb3_learner(
    model,
    rng: np.random.Generator,
    exploration_std: float,
    noise_divisor,
    n_offline: int,
    checkpoint: Path,
    save_best: Callable[[dict[str, Any]], None],
    batch_size: int,
    update: Callable[[int], None] | None = None,
    need_batch: bool = False,
) -> Learner:
    """SB3's TD3 ``model`` as the trainer's learner. The exploration noise is drawn in the units
    of ``exploration_std`` and divided by ``noise_divisor`` into the normalised action (volts:
    half the action range; 1 where it is already normalised). ``update``: one update at an env
    step (default: SB3's ``TD3.train``, the model's rates); ``need_batch``: no update before the
    buffer holds a batch."""
    import torch

    actor, rb = model.policy.actor, model.replay_buffer
    n_a = int(np.prod(model.action_space.shape))

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = actor(torch.from_numpy(obs[None])).numpy()[0]
        return np.clip(a + rng.normal(0.0, exploration_std, n_a) / noise_divisor, -1.0, 1.0).astype(np.float32)

    def record(obs, a, r, term, trunc, nxt, ends) -> None:
        rb.add(
            obs[None],
            nxt[None],
            a[None],
            np.array([r], np.float32),
            np.array([term or trunc]),
            [{"TimeLimit.truncated": bool(trunc and not term)}],
        )

    def train(step: int) -> None:
        if hasattr(model, "rates"):
            model.step = step
        model.train(gradient_steps=1, batch_size=batch_size)

    return Learner(
        act=act,
        record=record,
        update=update or train,
        save_best=save_best,
        save_checkpoint=lambda st: save_checkpoint(model, n_offline, checkpoint, st, rng),
        ready=(lambda: rb.size() >= batch_size) if need_batch else None,
    )


def arm_update(
    model,
    rates: Rates,
    n_offline: int,
    batch_size: int,
    share: float | None,
    alpha: Callable[[int], float] | None,
    bc_lambda: float,
) -> Callable[[int], None]:
    """One :func:`td3_update` per env step with the run's ``rates`` (critic-only updates first),
    batches from :func:`sample_rows` and the TD3+BC weight ``alpha(step)`` (None: SB3's actor loss)."""

    def update(step: int) -> None:
        done = model._n_updates  # updates before this one
        rows = sample_rows(model.replay_buffer, n_offline, batch_size, share)
        td3_update(
            model,
            rows,
            n_offline,
            rates.learning_rate,
            rates.actor(step, done),
            rates.critic_only(done),
            alpha(step) if alpha is not None else None,
            bc_lambda,
        )

    return update


__all__ = [
    "CHECKPOINT_FORMAT",
    "IMPLEMENTED",
    "arm_update",
    "check_implemented",
    "fill_offline",
    "import_sb3",
    "layer_widths",
    "load_checkpoint",
    "sample_rows",
    "save_checkpoint",
    "sb3_learner",
    "sb3_predict",
    "split_rate_td3",
    "td3_update",
    "transfer_from_iql",
    "transfer_to_d3rlpy",
    "verify_transfer",
]
