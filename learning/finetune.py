"""Online fine-tuning remedies as arms of one comparison, each a resumable run from the same IQL start.

Why plain TD3 from IQL degrades (Luo et al., arXiv 2303.17396, "policy collapse"): its actor ascends critics that
were fitted on the oracle's actions only, and outside that support they are unconstrained.
The arms (:data:`ARMS`, each an :class:`ArmSettings`) are the known remedies, kept apart so
that each one's effect can be measured on its own, on the same selection references
(:data:`learning.online.SELECTION_SEEDS`, apart from the training and evaluation references):

``paper``   the paper's TD3 settings, nothing added (bit-equal to :func:`learning.sb3.train_sb3`, tested).
``warmup``  WSRL (Zhou et al., arXiv 2412.07762): the first ``rollout_steps`` env steps roll the
            frozen start policy out into a buffer *without* the offline data (WSRL keeps none), the
            next ``critic_only_updates`` updates move the critics only (the actor and its target
            stay bit-equal to the start), then the actor is released at ``actor_lr_release``.
``bc``      TD3+BC with a decaying weight (Fujimoto & Gu, arXiv 2106.06860; Beeson & Montana,
            arXiv 2211.11802): the actor minimises

                L_π = −λ · mean Q₁(s, π(s)) / mean|Q₁(s, π(s))|  +  α(t) · mean_offline ‖π(s) − a‖²

            over a batch, the second mean over its offline rows only (the oracle's normalised
            actions a), λ = ``bc_lambda`` (TD3+BC's 2.5) and α(t) = α₀ · max(0, 1 − t/K) at env
            step t, α₀ = ``bc_alpha0``, K = ``bc_anneal_steps``.
``iql``     IQL fine-tuned online (Kostrikov et al., arXiv 2110.06169) on the same d3rlpy object:
            its weights, optimiser moments, update count and scalers go on as they are; our loop
            (d3rlpy's ``fit_online`` cannot resume), the offline data in the buffer, the batch size
            of the TD3 settings, the same Gaussian exploration in volts on its greedy action;
            batches from :class:`learning.backends.d3rlpy.FlatReplay` (NumPy; d3rlpy's buffer for n-step
            targets).
``mixed``   RLPD's symmetric sampling (Ball et al., arXiv 2302.02948): a share ``offline_share``
            (½) of every batch is drawn from the offline transitions, the rest from the online ones
            (all offline until the first online step exists).

``layernorm`` LayerNorm critics (RLPD, ReBRAC), a fresh-critic arm, not in the default comparison:
            a LayerNorm inserted into IQL's critics changes the function they compute (it
            normalises each hidden activation vector), so no copy of IQL's weights makes them
            equal, and the SB3 transfer refuses such layers (:func:`learning.backends.sb3.transfer_from_iql`). The
            arm keeps IQL's actor and starts from freshly initialised critics
            [Linear, ReLU, LayerNorm]×k, Linear (d3rlpy's ``use_layer_norm`` order, so that
            ``best.pt`` is a d3rlpy TD3 learner with the same critics): it discards the offline
            value estimate that every other arm starts from, a different experiment.

Every arm is the one online trainer (:func:`learning.trainer.train_online`) with its learner. The
TD3 arms run on stable-baselines3's networks and replay buffer with our own update step
(:func:`learning.backends.sb3.td3_update`: SB3's ``TD3.train`` for one gradient step, same
operations in the same order, plus the arm's changes; its rates are the arm's
:class:`learning.trainer.Rates`) and sampler (:func:`learning.backends.sb3.sample_rows`: SB3's own
draw for a uniform batch). Their checkpoints and ``best.pt`` are :mod:`learning.sb3`'s (the SB3
backend's checkpoint); ``run.json`` records the arm. The IQL arm's checkpoint is the d3rlpy
backend's (a d3rlpy learner with the online transitions). Selection (the guard): a candidate
that loses the grasp on any selection reference never replaces the best model
(:func:`learning.trainer.better`); the start is evaluated and saved first, so ``best.pt`` is
either the start or a policy that kept every grasp.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.settings import SettingError, setting, validate

from .offline import dataset_record, quiet_d3rlpy
from .online import TD3Settings, check_observations, make_td3
from .runs import check_record, load_learner, save_learner
from .selection import selection_figures, with_stability
from .taskenv import TaskEnv
from .trainer import (
    SELECTION_SEEDS,
    Learner,
    Rates,
    Schedule,
    new_state,
    resumed_state,
    run_summary,
    train_online,
)

METHODS = ("td3", "iql")


@dataclass(frozen=True)
class ArmSettings:
    """One remedy's settings on top of :class:`learning.online.TD3Settings` (defaults: nothing added)."""

    method: str = "td3"
    """"td3" (stable-baselines3 TD3 from the IQL actor and critics) or "iql" (IQL itself, online)."""
    keep_offline: bool = True
    """Whether the offline transitions stay in the replay buffer."""
    offline_share: float | None = setting(None, "share of a batch", min=0.0, max=1.0, min_inclusive=True)
    """Share of each batch drawn from the offline transitions (RLPD: 0.5); None: uniform over the buffer [–]."""
    rollout_steps: int = setting(0, "env steps", min=0, min_inclusive=True)
    """Env steps of the frozen start policy into the buffer before any update (counted in the budget) [–]."""
    critic_only_updates: int = setting(0, "updates", min=0, min_inclusive=True)
    """First updates that move the critics only (actor and target actor frozen) [–]."""
    actor_lr_release: float | None = setting(None, "–", min=0.0)
    """Actor learning rate once released; None: the TD3 settings' learning_rate [–]."""
    bc_alpha0: float = setting(0.0, "–", min=0.0, min_inclusive=True)
    """Behaviour-cloning weight α₀ at env step 0 (0: no BC term, SB3's actor loss −mean Q₁) [–]."""
    bc_anneal_steps: int = setting(0, "env steps", min=0, min_inclusive=True)
    """Env steps K over which α falls linearly from α₀ to 0 (needs ≥ 1 when α₀ > 0) [–]."""
    bc_lambda: float = setting(2.5, "–", min=0.0)
    """Weight λ of the normalised Q term of the BC actor loss (TD3+BC's α = 2.5) [–]."""
    layer_norm: bool = False
    """Fresh critics with a LayerNorm after each hidden ReLU (RLPD, ReBRAC) instead of IQL's
    critics; the actor is still IQL's (see the module docstring: no exact transfer exists)."""

    def __post_init__(self) -> None:
        validate(self)
        if self.method not in METHODS:
            raise SettingError(f"ArmSettings.method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.bc_alpha0 > 0 and self.bc_anneal_steps < 1:
            raise SettingError(
                f"ArmSettings.bc_anneal_steps must be ≥ 1 env step when bc_alpha0 > 0, got {self.bc_anneal_steps}"
            )
        if (self.offline_share is not None or self.bc_alpha0 > 0) and not self.keep_offline:
            raise SettingError(
                "ArmSettings.offline_share and bc_alpha0 need the offline data in the buffer (keep_offline = true)"
            )
        if self.method == "iql" and (
            self.offline_share is not None
            or self.bc_alpha0 > 0
            or self.critic_only_updates
            or self.actor_lr_release is not None
            or not self.keep_offline
            or self.layer_norm
        ):
            raise SettingError(
                "ArmSettings: the iql method takes rollout_steps only (IQL keeps its own losses, "
                "learning rates and the offline data)"
            )

    def alpha(self, step: int) -> float:
        """α(t) = α₀ · max(0, 1 − t/K) at env step t [–]."""
        if self.bc_alpha0 == 0:
            return 0.0
        return self.bc_alpha0 * max(0.0, 1.0 - step / self.bc_anneal_steps)


# Defaults for the paper's budget of 2·10⁵ env steps; override with ARM.FIELD=VALUE (grasp train compare --set)
ARMS: dict[str, ArmSettings] = {
    "paper": ArmSettings(),
    "warmup": ArmSettings(keep_offline=False, rollout_steps=5000, critic_only_updates=5000, actor_lr_release=3e-5),
    "bc": ArmSettings(bc_alpha0=1.0, bc_anneal_steps=50_000),
    "iql": ArmSettings(method="iql"),
    "mixed": ArmSettings(offline_share=0.5),
    "layernorm": ArmSettings(layer_norm=True),  # not in the default comparison: fresh critics (module docstring)
}


def parse_arms(text: str) -> list[str]:
    """Arm names from "a,b,c"; ValueError naming an unknown or repeated one."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError(f"no arm named; choose from {', '.join(ARMS)}")
    for n in names:
        if n not in ARMS:
            raise ValueError(f"unknown arm {n!r}; choose from {', '.join(ARMS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"an arm is named twice in {text!r}")
    return names


# --- LayerNorm critics (stable-baselines3) ---------------------------------------------
def layer_norm_critics(model) -> None:
    """Replace SB3's critics (and their targets, equal to them) by fresh ones of the same
    widths with a LayerNorm after each hidden ReLU, and rebuild the critic optimiser."""
    from torch import nn

    pol = model.policy
    for critic in (pol.critic, pol.critic_target):
        for i, old in enumerate(critic.q_networks):
            widths = [m.out_features for m in old if isinstance(m, nn.Linear)]
            layers, n_in = [], next(m for m in old if isinstance(m, nn.Linear)).in_features
            for w in widths[:-1]:
                layers += [nn.Linear(n_in, w), nn.ReLU(), nn.LayerNorm(w)]
                n_in = w
            seq = nn.Sequential(*layers, nn.Linear(n_in, widths[-1]))
            if critic is pol.critic_target:
                seq.load_state_dict(pol.critic.q_networks[i].state_dict())
            critic.q_networks[i] = seq
            critic.add_module(f"qf{i}", seq)
    pol.critic_target.set_training_mode(False)
    lr = pol.critic.optimizer.param_groups[0]["lr"]
    pol.critic.optimizer = pol.optimizer_class(pol.critic.parameters(), lr=lr, **pol.optimizer_kwargs)
    model.critic, model.critic_target = pol.critic, pol.critic_target


# --- the arms on the trainer ----------------------------------------------------------
def _evaluation(predict, task: TaskEnv, steps: int, at: int, seeds: Sequence[int] = SELECTION_SEEDS) -> dict[str, Any]:
    return selection_figures(task.rollout(predict, seeds, steps), at)


def _run(
    learner: Learner,
    predict,
    env,
    task: TaskEnv,
    settings: TD3Settings,
    arm: ArmSettings,
    state: dict[str, Any],
    stop_after_episodes: int | None,
    progress,
    candidate: Callable[[], Any],
) -> dict[str, Any]:
    """The trainer on an arm's learner; the arm's frozen rollout delays the first update. The
    figures are the run's (over every resume): wall time, updates and their rate. ``candidate()``:
    a d3rlpy learner holding the current actor, whose loop is linearised at each selection."""
    schedule = Schedule(settings.steps, settings.warmup + arm.rollout_steps, settings.eval_every)
    run = train_online(
        learner,
        env,
        schedule,
        state,
        with_stability(lambda step: _evaluation(predict, task, settings.eval_steps, step), candidate, task),
        stop_after_episodes,
        progress,
    )
    return run_summary(state, run)


def _record(settings: TD3Settings, arm: ArmSettings, task: TaskEnv, episodes, dataset_id, init, **extra):
    env = task.record()  # only where it is not the paper task: older runs' records stay as they were
    return {
        "kind": "td3" if arm.method == "td3" else "iql-online",
        **extra,
        "arm": asdict(arm),
        "settings": asdict(settings),
        "params": task.params.to_dict() if task.params is not None else None,
        **({"env": env} if env is not None else {}),
        "dataset": dataset_record(episodes, dataset_id),
        "init": init,
    }


def train_td3_arm(
    iql,
    offline_episodes: list[dict[str, np.ndarray]],
    settings: TD3Settings,
    arm: ArmSettings,
    out: Path,
    params: GraspParams | None = None,
    stop_after_episodes: int | None = None,
    progress: Callable[[int], None] | None = None,
    dataset_id: str | None = None,
    init: dict[str, Any] | None = None,
    task: TaskEnv | None = None,
) -> dict[str, Any]:
    """A TD3 arm on stable-baselines3 into ``out`` (resuming from ``out/checkpoint.pt``);
    files as :func:`learning.sb3.train_sb3`'s, ``run.json`` with the arm. ``"algo"``: the SB3 model.
    ``task``: the env (default: the paper's on ``params``); the offline episodes' observations must
    be its (windowed where it has a history)."""
    import torch

    from grasp_twin.model.task.wrappers import ScaledEnv

    from .backends.sb3 import (
        arm_update,
        check_implemented,
        fill_offline,
        load_checkpoint,
        sb3_learner,
        sb3_predict,
        transfer_from_iql,
        transfer_to_d3rlpy,
    )
    from .sb3 import make_sb3_td3

    if arm.method != "td3":
        raise ValueError(f"train_td3_arm runs the td3 method, not {arm.method!r}")
    check_implemented(settings)
    quiet_d3rlpy()
    torch.set_num_threads(1)
    task = task if task is not None else TaskEnv.paper(params)
    base = task.make(settings.episode_steps)
    env = ScaledEnv(base, iql.observation_scaler, iql.action_scaler)
    n_offline = int(sum(len(e["actions"]) for e in offline_episodes)) if arm.keep_offline else 0
    model = make_sb3_td3(iql, settings, env, buffer_size=n_offline + settings.steps + 1)  # + 1: never wraps
    transfer_check = transfer_from_iql(iql, model, env, check_observations(offline_episodes))
    if arm.layer_norm:  # after the check: the actor (and, until here, the critics) were IQL's exactly
        layer_norm_critics(model)
        transfer_check = transfer_check | {"critics": "fresh, LayerNorm (not transferred)"}
    best_learner = make_td3(iql, settings, base, critic_layer_norm=arm.layer_norm)
    ckpt = out / "checkpoint.pt"
    check_record(
        out, _record(settings, arm, task, offline_episodes, dataset_id, init, library="sb3"), resuming=ckpt.exists()
    )
    if arm.keep_offline:
        fill_offline(model.replay_buffer, offline_episodes, env)
    rng = np.random.default_rng(settings.seed)
    state = resumed_state(load_checkpoint(ckpt, model, n_offline, rng)) if ckpt.exists() else new_state()
    half = (env.maximum - env.minimum) / 2  # exploration noise in volts → normalised units
    rates = Rates(settings.learning_rate, arm.actor_lr_release, critic_only_updates=arm.critic_only_updates)

    def save_best(ev):
        transfer_to_d3rlpy(model, best_learner)
        save_learner(best_learner, out / "best.pt", evaluation=ev, library="sb3")

    update = arm_update(
        model,
        rates,
        n_offline,
        settings.batch_size,
        arm.offline_share,
        arm.alpha if arm.bc_alpha0 > 0 else None,
        arm.bc_lambda,
    )
    learner = sb3_learner(
        model, rng, settings.exploration_std, half, n_offline, ckpt, save_best, settings.batch_size, update=update
    )

    def candidate():  # the SB3 actor in a d3rlpy learner, what the linearisation reads
        transfer_to_d3rlpy(model, best_learner)
        return best_learner

    res = _run(
        learner, sb3_predict(model, env), env, task, settings, arm, state, stop_after_episodes, progress, candidate
    )
    return res | {"library": "sb3", "transfer": transfer_check, "algo": model}


def train_iql_arm(
    iql,
    offline_episodes: list[dict[str, np.ndarray]],
    settings: TD3Settings,
    arm: ArmSettings,
    out: Path,
    params: GraspParams | None = None,
    stop_after_episodes: int | None = None,
    progress: Callable[[int], None] | None = None,
    dataset_id: str | None = None,
    init: dict[str, Any] | None = None,
    n_steps: int = 1,
    task: TaskEnv | None = None,
) -> dict[str, Any]:
    """IQL online on the object ``iql`` itself (trained in place; a resume loads the
    checkpoint's modules into it), into ``out``. ``n_steps``: the IQL run's n-step targets,
    kept for the online transitions (d3rlpy's buffer and picker; one-step targets sample
    :class:`FlatReplay`). ``"algo"``: ``iql``."""
    import d3rlpy
    import torch

    from .backends.d3rlpy import EpisodeReplay, FlatReplay, d3rlpy_learner, restore_random
    from .offline import make_mdp, to_mdp_arrays
    from .runs import RunError

    if arm.method != "iql":
        raise ValueError(f"train_iql_arm runs the iql method, not {arm.method!r}")
    quiet_d3rlpy()
    torch.set_num_threads(1)
    task = task if task is not None else TaskEnv.paper(params)
    env = task.make(settings.episode_steps)
    ckpt = out / "checkpoint.pt"
    sampler = "numpy" if n_steps == 1 else "d3rlpy"
    check_record(
        out,
        _record(
            settings, arm, task, offline_episodes, dataset_id, init, library="d3rlpy", n_steps=n_steps, sampler=sampler
        ),
        resuming=ckpt.exists(),
    )
    d3rlpy.seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    state, payload = new_state(), None
    if ckpt.exists():
        _, payload = load_learner(ckpt)  # checks the file; its modules go into the same object
        buf = io.BytesIO()
        torch.save(torch.load(ckpt, weights_only=True)["modules"], buf)
        buf.seek(0)
        iql.impl.load_model(buf)
        iql.set_grad_step(payload["grad_step"])
        state = payload["state"]
        if not isinstance(state, dict) or "updates" not in state or payload.get("sampler", "d3rlpy") != sampler:
            raise RunError(f"{ckpt} is not a checkpoint of an IQL arm with the {sampler} sampler")
    # the replay is built before the random states are restored: d3rlpy's draws from NumPy's generator
    if sampler == "numpy":
        replay = FlatReplay(offline_episodes, settings.steps)
        if payload is not None:
            replay.load_online(payload["online"])
    else:
        mdp = make_mdp(to_mdp_arrays(offline_episodes), n_steps, iql.config.gamma)
        replay = EpisodeReplay(
            mdp.episodes, payload["online"] if payload is not None else (), mdp.transition_picker, clip_on_record=True
        )
    if payload is not None:
        restore_random(payload, rng)
    learner = d3rlpy_learner(
        iql,
        replay,
        rng,
        settings.exploration_std,
        settings.batch_size,
        lambda ev: save_learner(iql, out / "best.pt", evaluation=ev, library="d3rlpy"),
        ckpt,
    )
    res = _run(learner, iql.predict, env, task, settings, arm, state, stop_after_episodes, progress, lambda: iql)
    return res | {"library": "d3rlpy", "sampler": sampler, "algo": iql}


def train_arm(iql, offline_episodes, settings: TD3Settings, arm: ArmSettings, out: Path, **kwargs) -> dict[str, Any]:
    """The arm's loop (:func:`train_td3_arm` or :func:`train_iql_arm`)."""
    if arm.method == "iql":
        return train_iql_arm(iql, offline_episodes, settings, arm, out, **kwargs)
    kwargs.pop("n_steps", None)
    return train_td3_arm(iql, offline_episodes, settings, arm, out, **kwargs)


# --- the comparison --------------------------------------------------------------------
ROW_KEYS = (
    "selection_return",
    "angle_err_pct",
    "force_err_mean_pct",
    "force_err_max_N",
    "grasps_lost",
    "grasp_kept",
    "best_step",
    "updates_per_s",
    "wall_s",
)


def arm_overrides(pairs: dict[str, Any], names: list[str]) -> dict[str, ArmSettings]:
    """The named arms with ``{"ARM.FIELD": value}`` overrides applied (SettingError if invalid)."""
    arms = {n: ARMS[n] for n in names}
    for key, value in pairs.items():
        name, _, field = key.partition(".")
        if name not in arms:
            raise SettingError(f"{key}: arm {name!r} is not compared here ({', '.join(names)})")
        arms[name] = replace(arms[name], **{field: value})
    return arms


def _row(res: dict[str, Any]) -> dict[str, Any]:
    b = res["best"]
    return {
        "selection_return": b["mean_return"],
        "angle_err_pct": b["angle_err_pct"],
        "force_err_mean_pct": b["force_err_mean_pct"],
        "force_err_max_N": b["force_err_max_N"],
        "grasps_lost": b["grasps_lost"],
        "grasp_kept": b["all_survived"],
        "best_step": b["step"],
        "updates_per_s": res["updates_per_s"],
        "wall_s": res["wall_s"],
    }


def check_heldout(seeds: Sequence[int]) -> None:
    """Held-out references must not be selection references (``ValueError`` naming them)."""
    if overlap := sorted(set(seeds) & set(SELECTION_SEEDS)):
        raise ValueError(f"held-out references {overlap} are selection references (seeds {list(SELECTION_SEEDS)})")


def compare(
    iql_loader: Callable[[], Any],
    offline_episodes,
    settings: TD3Settings,
    arms: dict[str, ArmSettings],
    out: Path,
    dataset_id: str | None = None,
    init: dict[str, Any] | None = None,
    n_steps: int = 1,
    progress: Callable[[str, int], None] | None = None,
    heldout_seeds: Sequence[int] = (),
    heldout_steps: int = 3000,
    task: TaskEnv | None = None,
) -> dict[str, Any]:
    """Each arm from the same IQL start (``iql_loader()`` gives a fresh copy per arm: the
    IQL arm trains its copy in place) into ``out/ARM`` (resumable), then the table: the
    IQL start's figures on the selection references (``baseline``) and each arm's best
    model's; written to ``out/compare.json`` and ``out/compare.md``.

    With ``heldout_seeds``, the start and each arm's kept model (``out/ARM/best.pt``, chosen
    on the selection references alone) then run once on those references for
    ``heldout_steps`` steps: the figures to report, never used to choose (``row["heldout"]``).
    ``task``: the env of every arm, its selection and held-out runs (default: the paper's)."""
    from grasp_twin.model.atomic import write_json_atomic, write_text_atomic

    check_heldout(heldout_seeds)  # before any training
    start = iql_loader()
    task = task if task is not None else TaskEnv.paper()
    base = _evaluation(start.predict, task, settings.eval_steps, 0)
    rows: dict[str, dict[str, Any]] = {
        "baseline": {
            "selection_return": base["mean_return"],
            "angle_err_pct": base["angle_err_pct"],
            "force_err_mean_pct": base["force_err_mean_pct"],
            "force_err_max_N": base["force_err_max_N"],
            "grasps_lost": base["grasps_lost"],
            "grasp_kept": base["all_survived"],
            "best_step": None,
            "updates_per_s": None,
            "wall_s": None,
        }
    }
    for name, arm in arms.items():
        res = train_arm(
            iql_loader(),
            offline_episodes,
            settings,
            arm,
            out / name,
            dataset_id=dataset_id,
            init=init,
            n_steps=n_steps,
            progress=(lambda n, name=name: progress(name, n)) if progress else None,
            task=task,
        )
        res.pop("algo")
        row = _row(res)
        write_json_atomic(
            out / name / "summary.json", {"arm": name, "settings": asdict(arm), **row, "evals": res["evals"]}
        )
        rows[name] = row
    if heldout_seeds:
        rows["baseline"]["heldout"] = _evaluation(start.predict, task, heldout_steps, 0, heldout_seeds)
        for name in arms:
            best, _ = load_learner(out / name / "best.pt")
            rows[name]["heldout"] = _evaluation(
                best.predict, task, heldout_steps, rows[name]["best_step"], heldout_seeds
            )
    table = {
        "steps": settings.steps,
        "batch_size": settings.batch_size,
        "eval_steps": settings.eval_steps,
        "selection_seeds": list(SELECTION_SEEDS),
        "heldout_seeds": list(heldout_seeds),
        "heldout_steps": heldout_steps if heldout_seeds else None,
        "arms": {n: asdict(a) for n, a in arms.items()},
        "env": task.record(),
        "rows": rows,
    }
    write_json_atomic(out / "compare.json", table)
    write_text_atomic(out / "compare.md", markdown(table))
    return table


def markdown(table: dict[str, Any]) -> str:
    """The comparison as a Markdown table (means over the selection references; force max: the worst one)."""

    def f(v, fmt):
        return "–" if v is None else (("yes" if v else "no") if isinstance(v, bool) else format(v, fmt))

    head = (
        f"Fine-tuning arms from the same IQL start: {table['steps']} env steps, batch {table['batch_size']}; "
        f"best model on the selection references {table['selection_seeds']}, {table['eval_steps']} steps "
        "(means; force max: the worst reference)\n\n"
        "| arm | return | angle err [%] | force err mean [%] | force err max [N] | grasps lost | best step "
        "| updates/s | wall [s] |\n|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {n} | {f(r['selection_return'], '.4f')} | {f(r['angle_err_pct'], '.3f')} | "
        f"{f(r['force_err_mean_pct'], '.4f')} | {f(r['force_err_max_N'], '.4f')} | {r['grasps_lost']} | "
        f"{f(r['best_step'], 'd')} | {f(r['updates_per_s'], '.1f')} | {f(r['wall_s'], '.1f')} |"
        for n, r in table["rows"].items()
    ]
    text = head + "\n".join(lines) + "\n"
    if table.get("heldout_seeds"):
        seeds = table["heldout_seeds"]
        text += (
            f"\nThe same models once on the held-out references {seeds[0]}–{seeds[-1]} "
            f"({len(seeds)} × {table['heldout_steps']} steps; reported, not used to choose)\n\n"
            "| arm | return | angle err [%] | force err mean [%] | force err max [N] | grasps lost |\n"
            "|---|---|---|---|---|---|\n"
        )
        text += (
            "\n".join(
                f"| {n} | {f(h['mean_return'], '.4f')} | {f(h['angle_err_pct'], '.3f')} | "
                f"{f(h['force_err_mean_pct'], '.4f')} | {f(h['force_err_max_N'], '.4f')} | "
                f"{h['grasps_lost']} |"
                for n, r in table["rows"].items()
                if (h := r.get("heldout"))
            )
            + "\n"
        )
    return text
