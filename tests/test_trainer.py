"""The one online trainer (learning/trainer.py): its schedule, selection and resume on a scripted learner."""

from __future__ import annotations

import numpy as np

from grasp_twin.learning.trainer import Learner, Rates, Schedule, new_state, resumed_state, train_online


class _Env:
    """Episodes of four steps; the observation counts the steps."""

    def reset(self, seed=None, options=None):
        self.k = 0
        return np.zeros(1, np.float32), {}

    def step(self, a):
        self.k += 1
        return np.full(1, self.k, np.float32), -1.0, False, self.k == 4, {}


def _learner(log: list, saved: dict) -> Learner:
    return Learner(
        act=lambda obs: np.zeros(1),
        record=lambda *a: log.append(("record", a[-1])),
        update=lambda step: log.append(("update", step)),
        save_best=lambda ev: log.append(("best", ev["step"])),
        save_checkpoint=lambda st: saved.update(state=resumed_state(dict(st, evals=list(st["evals"])))),
        end_episode=lambda term: log.append(("end", term)),
    )


def _evaluate(step: int) -> dict:
    return {"step": step, "mean_return": -step, "all_survived": step != 8}  # later is worse, and step 8 loses a grasp


def test_the_loop_updates_after_warmup_selects_with_the_guard_and_resumes_equal():
    schedule = Schedule(steps=10, updates_after=3, eval_every=4)
    log, saved = [], {}
    state = new_state()
    run = train_online(_learner(log, saved), _Env(), schedule, state, _evaluate)
    assert run["steps_this_run"] == 10 and state["updates"] == 7 == run["updates_this_run"]
    assert [s for k, s in log if k == "update"] == list(range(4, 11))
    assert [e["step"] for e in state["evals"]] == [0, 4, 8] and state["best"]["step"] == 0  # the start kept
    assert [k for k, _ in log].count("end") == 3 and log[-1] == ("end", False)  # 4 + 4 + 2 steps
    assert [a for k, a in log if k == "record"][-1] is True  # the run's last step ends its episode
    # stopped after one episode, then resumed from the checkpoint's state: the same steps, evaluations and best
    log2, saved2 = [], {}
    part = train_online(_learner(log2, saved2), _Env(), schedule, new_state(), _evaluate, stop_after_episodes=1)
    assert part["steps_this_run"] == 4
    state2 = saved2["state"]
    train_online(_learner(log2, saved2), _Env(), schedule, state2, _evaluate)
    assert state2["evals"] == state["evals"] and state2["best"] == state["best"] and state2["updates"] == 7
    assert [k for k, _ in log2 if k == "best"] == ["best"]  # the start, once


def test_rates_hold_the_actor_then_release_it():
    residual = Rates(3e-4, 1e-5, actor_hold_until=100)
    assert [residual.actor(t, 0) for t in (50, 100, 101)] == [0.0, 0.0, 1e-5]
    warmup = Rates(3e-4, 3e-5, critic_only_updates=10)
    assert warmup.critic_only(9) and not warmup.critic_only(10)
    assert warmup.actor(5, 9) == 3e-4 and warmup.actor(5, 10) == 3e-5
    assert Rates(3e-4).actor(1, 0) == 3e-4


def _scripted(returns: dict[int, float], unstable: tuple[int, ...] = ()):
    """Selection records by step: the given returns, every grasp kept, ``stable`` false at ``unstable``."""
    return lambda step: {
        "step": step,
        "mean_return": returns[step],
        "all_survived": True,
        "stable": step not in unstable,
    }


def test_a_fine_tune_keeps_its_start_unless_it_beats_it_on_selection():
    from grasp_twin.learning.trainer import START_KEPT, start_kept

    schedule = Schedule(steps=8, updates_after=0, eval_every=4)
    log, saved = [], {}
    state = new_state()
    worse = train_online(_learner(log, saved), _Env(), schedule, state, _scripted({0: -1.0, 4: -2.0, 8: -1.0}))
    assert state["evals"][0]["step"] == 0 and ("best", 0) == log[0]  # the start: evaluated and saved before any update
    assert worse["start_kept"] and start_kept(state) and state["best"]["step"] == 0  # a tie does not beat it
    assert "start is kept" in START_KEPT
    state = new_state()
    beat = train_online(_learner([], {}), _Env(), schedule, state, _scripted({0: -1.0, 4: -2.0, 8: -0.5}))
    assert not beat["start_kept"] and state["best"]["step"] == 8


def test_selection_never_keeps_an_unstable_loop_whatever_its_return():
    from grasp_twin.learning.trainer import better, selectable

    schedule = Schedule(steps=8, updates_after=0, eval_every=4)
    state = new_state()
    run = train_online(_learner([], {}), _Env(), schedule, state, _scripted({0: -1.0, 4: -0.1, 8: -0.5}, (4,)))
    assert state["best"]["step"] == 8 and not run["start_kept"]  # step 4 returned more, but its ρ ≥ 1
    unstable_start = {"mean_return": -1.0, "all_survived": True, "stable": False}
    assert better({"mean_return": -9.0, "all_survived": True, "stable": True}, unstable_start)
    assert not selectable(unstable_start) and selectable({"mean_return": 0.0, "all_survived": True})  # no record: kept


def test_selection_runs_on_at_least_ten_references_apart_from_training_and_evaluation():
    from grasp_twin.learning import finetune, online, sb3
    from grasp_twin.learning.trainer import ONLINE_SEED_BASE, SELECTION_SEEDS

    assert len(set(SELECTION_SEEDS)) == len(SELECTION_SEEDS) >= 10
    assert not set(SELECTION_SEEDS) & (set(range(900)) | set(range(1000, 1100)) | {ONLINE_SEED_BASE})
    assert (
        online.SELECTION_SEEDS is finetune.SELECTION_SEEDS is sb3.SELECTION_SEEDS is SELECTION_SEEDS
    )  # one definition
