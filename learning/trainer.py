"""The one online trainer: collection, schedule, checkpoint selection and resume of every online run.

TD3 fine-tuning (:mod:`learning.online` on d3rlpy, :mod:`learning.sb3` on stable-baselines3), the
fine-tuning arms (:mod:`learning.finetune`) and the residual (:mod:`learning.residual_train`) are
this loop with an algorithm plugged in: a :class:`Learner` from a library backend
(:mod:`learning.backends`) supplies the exploratory action, the replay (the offline data first,
then the online transitions; a batch may mix both, ``learning.backends.sb3.sample_rows``), one
update, and saving its state. The loop:

* collects episode i on the reference ``reference_from_seed(seed_base + i)``, one action of the
  learner per env step (its exploration noise drawn from the run's own generator, so that a
  resume continues the same draws), each transition recorded into the learner's replay;
* updates once per env step after ``Schedule.updates_after`` steps (the warm-up, plus an arm's
  frozen rollout) once the learner is ``ready``; the learning rates and the critic-only updates
  of the run are its :class:`Rates`, which the backend applies through the library's own hook;
* every ``eval_every`` steps (and at step 0: the start is the first candidate) scores the greedy
  policy with the one evaluation rollout (:func:`oracle.harness.run_closed_loop`, through the
  caller's ``evaluate``) on the 12 :data:`SELECTION_SEEDS` and keeps the best by :func:`better` — a
  candidate that loses a grasp on any selection reference, or whose closed loop linearised at the
  operating points has a spectral radius ≥ 1 (:func:`learning.selection.with_stability`), never
  replaces the best; the start is evaluated before any update, so a run whose fine-tuned
  checkpoints never beat it keeps it (``start_kept`` in the result, :data:`START_KEPT`);
* after each episode has the learner write its checkpoint atomically (weights, optimiser
  moments, update count, the online transitions, every random state and :func:`new_state`'s
  run state), so that an interrupted run resumed ends equal to an uninterrupted one (tested for
  every loop), and reports the step count to ``progress``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from grasp_twin.model.reference import reference_from_seed

ONLINE_SEED_BASE = 10_000  # online episodes' references; collection uses 0…, evaluation 1000…
SELECTION_SEEDS = tuple(range(900, 912))
"""References of model selection in every online run (12: three let one lucky reference choose),
apart from the training (0…, 10 000…) and the evaluation (1000…) references."""


@dataclass(frozen=True)
class Schedule:
    """When the loop updates, evaluates and stops (all counts in env steps of the learner's env)."""

    steps: int
    """Steps of the whole run [–]."""
    updates_after: int
    """Steps before the first update (warm-up, and an arm's frozen rollout) [–]."""
    eval_every: int
    """Steps between evaluations on the selection references [–]."""
    seed_base: int = ONLINE_SEED_BASE
    """Online episode i runs on the reference of seed ``seed_base + i`` [–]."""


@dataclass(frozen=True)
class Rates:
    """The learning rates of a run's updates, applied by the backend before each update (SB3: a
    documented subclass of ``TD3._update_learning_rate``, or our own step's rates)."""

    learning_rate: float
    """The critics' rate, and the actor's unless ``actor_rate`` [–]."""
    actor_rate: float | None = None
    """The actor's rate once it learns; None: ``learning_rate`` [–]."""
    actor_hold_until: int = 0
    """Env steps up to which the actor's rate is 0 (the residual's critic warm-up) [–]."""
    critic_only_updates: int = 0
    """First updates that move the critics only: the actor and its target stay as they are (WSRL) [–]."""

    def actor(self, step: int, updates_done: int) -> float:
        """The actor's rate of the update at env step ``step`` after ``updates_done`` updates [–]."""
        if step <= self.actor_hold_until:
            return 0.0
        if self.actor_rate is None or self.critic_only(updates_done):
            return self.learning_rate
        return self.actor_rate

    def critic_only(self, updates_done: int) -> bool:
        """Whether the next update (after ``updates_done``) leaves the actor and its target alone."""
        return updates_done < self.critic_only_updates


@dataclass(frozen=True)
class Learner:
    """What the loop needs of an algorithm on a library backend."""

    act: Callable[[np.ndarray], np.ndarray]
    """One observation of the env → its action, with the exploration noise."""
    record: Callable[[np.ndarray, np.ndarray, float, bool, bool, np.ndarray, bool], None]
    """(obs, action, reward, terminated, truncated, next obs, the episode ends here) into the replay."""
    update: Callable[[int], None]
    """One update at env step t (after the step's transition is recorded)."""
    save_best: Callable[[dict[str, Any]], None]
    """Write the current policy as the run's best, with its evaluation."""
    save_checkpoint: Callable[[dict[str, Any]], None]
    """Write the learner's state and the run state atomically (after each episode)."""
    end_episode: Callable[[bool], None] | None = None
    """Close the episode in the replay after the step's update (d3rlpy TD3's buffer), given ``terminated``."""
    ready: Callable[[], bool] | None = None
    """Whether the replay can give a batch yet (None: always, once past the warm-up)."""


START_KEPT = "fine-tuning did not beat its start on selection; the start is kept"
"""What a run's result and its export's card say when no fine-tuned checkpoint beat the start."""


def selectable(ev: dict[str, Any]) -> bool:
    """Whether an evaluation may be kept at all: it kept the grasp on every selection reference
    and, where its loop was linearised (``stable`` in the record), every spectral radius is < 1."""
    return bool(ev["all_survived"]) and ev.get("stable", True) is not False


def better(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether candidate ``a`` replaces the best ``b``: only if it is :func:`selectable` (the
    guard: a policy that loses a grasp, or whose linearised loop is unstable, is never kept,
    whatever its return), and then if ``b`` is not or ``a``'s return is higher. The start is
    evaluated and saved first, before any update, so the best is the start unless a fine-tuned
    policy beat it by this rule."""
    return selectable(a) and (not selectable(b) or a["mean_return"] > b["mean_return"])


def start_kept(state: dict[str, Any]) -> bool:
    """Whether the run's best is still its start (the evaluation at step 0, before any update)."""
    return bool(state["evals"]) and state["best"] == state["evals"][0]


def new_state() -> dict[str, Any]:
    """A run's state at its start: what a checkpoint keeps of the loop (plain data)."""
    return {"step": 0, "episode": 0, "evals": [], "best": None, "updates": 0, "update_s": 0.0, "wall_s": 0.0}


def resumed_state(saved: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's run state, with the counters a checkpoint written before them lacks."""
    return new_state() | saved


def train_online(
    learner: Learner,
    env,
    schedule: Schedule,
    state: dict[str, Any],
    evaluate: Callable[[int], dict[str, Any]],
    stop_after_episodes: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Run (or continue, from ``state``) the loop of the module docstring on ``env``.

    ``evaluate(step)`` scores the learner's greedy policy on the selection references: a record
    with at least ``mean_return`` and ``all_survived``. Returns this call's figures (``steps_this_run``,
    ``updates_this_run``, ``update_s_this_run``, ``wall_s_this_run``); ``state`` holds the run's."""

    def select() -> None:
        ev = evaluate(state["step"])
        state["evals"].append(ev)
        if state["best"] is None or better(ev, state["best"]):
            state["best"] = ev
            learner.save_best(ev)

    t0 = t_last = time.perf_counter()
    steps_here = episodes_here = updates_here = 0
    update_s = 0.0
    if state["step"] == 0 and not state["evals"]:
        select()
    while state["step"] < schedule.steps:
        seed = schedule.seed_base + state["episode"]
        obs, _ = env.reset(seed=seed, options={"reference": reference_from_seed(seed)})
        while True:
            a = learner.act(obs)
            nxt, r, term, trunc, _ = env.step(a)
            ends = bool(term or trunc or state["step"] + 1 >= schedule.steps)
            learner.record(obs, a, r, term, trunc, nxt, ends)
            obs = nxt
            state["step"] += 1
            steps_here += 1
            if state["step"] > schedule.updates_after and (learner.ready is None or learner.ready()):
                tu = time.perf_counter()
                learner.update(state["step"])
                dt = time.perf_counter() - tu
                update_s += dt
                updates_here += 1
                state["update_s"] += dt
                state["updates"] += 1
            if state["step"] % schedule.eval_every == 0:
                select()
            if ends:
                if learner.end_episode is not None:
                    learner.end_episode(bool(term))
                break
        state["episode"] += 1
        episodes_here += 1
        now = time.perf_counter()
        state["wall_s"] += now - t_last
        t_last = now
        learner.save_checkpoint(state)
        if progress:
            progress(state["step"])
        if stop_after_episodes is not None and episodes_here >= stop_after_episodes:
            break
    return {
        "start_kept": start_kept(state),
        "steps_this_run": steps_here,
        "updates_this_run": updates_here,
        "update_s_this_run": update_s,
        "wall_s_this_run": time.perf_counter() - t0,
    }


def run_summary(state: dict[str, Any], run: dict[str, Any]) -> dict[str, Any]:
    """What a run's result holds of the loop, over every resume: its steps, selections, best, whether
    it kept its start (with :data:`START_KEPT`), wall time, updates and their rate."""
    return {
        "steps": state["step"],
        "steps_this_run": run["steps_this_run"],
        "evals": state["evals"],
        "best": state["best"],
        "start_kept": run["start_kept"],
        **({"note": START_KEPT} if run["start_kept"] else {}),
        "wall_s": state["wall_s"],
        "updates": state["updates"],
        "updates_per_s": rates_per_s(state["updates"], state["update_s"]),
    }


def rates_per_s(count: int, seconds: float) -> float | None:
    """``count`` per second, None where no time was spent."""
    return count / seconds if seconds > 0 else None


__all__ = [
    "ONLINE_SEED_BASE",
    "SELECTION_SEEDS",
    "START_KEPT",
    "Learner",
    "Rates",
    "Schedule",
    "better",
    "new_state",
    "rates_per_s",
    "resumed_state",
    "run_summary",
    "selectable",
    "start_kept",
    "train_online",
]
