"""Fine-tuning a distilled policy online (learning.distil_finetune): resume, the kept start, the losses, alignment.

Tiny budgets on the shipped distilled policy: episodes of 20 control steps, selection episodes of 30.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from grasp_twin.learning.distil import observations
from grasp_twin.learning.distil_finetune import (
    FinetuneSettings,
    Nets,
    Replay,
    StartError,
    train_finetune,
    update_step,
)
from grasp_twin.learning.policy import PAPER_POLICY, SHIPPED, load_policy
from grasp_twin.learning.trainer import ONLINE_SEED_BASE, START_KEPT
from grasp_twin.model.params import GraspParams
from grasp_twin.model.settings import SettingError

TINY = dict(
    steps=60,
    episode_steps=20,
    learning_starts=20,
    eval_every=20,
    eval_steps=30,
    operating_points=0,
    critic_warmup=5,
    policy_delay=1,
    batch_size=16,
    hidden=(16,),
    actor_lr=1e-4,
)


def _tensors(path):
    from safetensors.torch import load_file

    return load_file(str(path))


def _checkpoint(folder):
    return torch.load(folder / "checkpoint.pt", weights_only=True)


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ft") / "whole"
    return out, train_finetune(SHIPPED, FinetuneSettings(method="td3bc", **TINY), out)


def test_a_resumed_run_ends_equal_to_an_uninterrupted_one(whole_run, tmp_path):
    whole, res = whole_run
    cut = tmp_path / "cut"
    settings = FinetuneSettings(method="td3bc", **TINY)
    first = train_finetune(SHIPPED, settings, cut, stop_after_episodes=1)
    assert first["steps"] == 20 and not (cut / "result.json").exists()
    again = train_finetune(SHIPPED, settings, cut)
    assert again["steps"] == res["steps"] == 60 and again["updates"] == res["updates"] == 40
    a, b = _checkpoint(whole), _checkpoint(cut)
    for name in ("actor", "q0", "q1", "value", "actor_target"):
        for k, v in a["nets"][name].items():
            assert torch.equal(v, b["nets"][name][k]), f"{name}.{k} differs after the resume"
    assert torch.equal(a["replay"]["labels"], b["replay"]["labels"])
    assert (whole / "best" / "policy.safetensors").read_bytes() == (cut / "best" / "policy.safetensors").read_bytes()
    assert [e["mean_return"] for e in again["evals"]] == [e["mean_return"] for e in res["evals"]]


def test_other_settings_do_not_resume_a_run(whole_run):
    from grasp_twin.learning.runs import RunError

    whole, _ = whole_run
    with pytest.raises(RunError, match="other settings"):
        train_finetune(SHIPPED, FinetuneSettings(method="td3", **TINY), whole)


def test_the_reward_is_scaled_so_that_the_starts_discounted_return_is_minus_one(whole_run):
    # r = −s·c with s = (1 − γ)/c̄₀: over N steps at the start's mean cost the return is −(1 − γ)·N,
    # the discounted return of an endless episode at that cost −1
    whole, res = whole_run
    s = FinetuneSettings(method="td3bc", **TINY)
    record = json.loads((whole / "run.json").read_text())
    assert record["reward_scale"] == pytest.approx((1 - s.gamma) / record["start_cost_per_step"], rel=1e-12)
    assert res["evals"][0]["step"] == 0
    assert res["evals"][0]["mean_return"] == pytest.approx(-(1 - s.gamma) * s.eval_steps, rel=1e-9)


def test_the_replay_lines_up_with_the_visited_states_and_their_labels(whole_run):
    from grasp_twin.oracle.labels import LabelJob, label_trajectories
    from grasp_twin.oracle.qp_mpc import QPMPCSettings

    whole, _ = whole_run
    rep = {k: v.numpy() if hasattr(v, "numpy") else v for k, v in _checkpoint(whole)["replay"].items()}
    n = TINY["episode_steps"]
    assert rep["size"] == rep["labelled"] == TINY["steps"]
    for e in range(TINY["steps"] // n):
        rows = slice(e * n, (e + 1) * n)
        X, seed = rep["states"][rows], ONLINE_SEED_BASE + e
        # the observation each action was taken on is the "tracking" observation of the stored state
        np.testing.assert_allclose(rep["obs"][rows], observations(GraspParams(), X, seed), rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(rep["next_obs"][rows][:-1], rep["obs"][rows][1:])
        want = label_trajectories(GraspParams(), [LabelJob(seed, 0, X)], QPMPCSettings(), workers=1)[0]
        np.testing.assert_array_equal(rep["labels"][rows], want)


def test_a_frozen_actor_keeps_its_start_and_says_so(tmp_path):
    res = train_finetune(SHIPPED, FinetuneSettings(method="td3", **(TINY | {"actor_lr": 0.0})), tmp_path / "frozen")
    assert res["start_kept"] and res["note"] == START_KEPT and res["best"]["step"] == 0
    # an unchanged actor is not evaluated again: its later selections carry the start's figures
    assert [e.get("same_actor_as_step") for e in res["evals"]] == [None, 0, 0, 0]
    assert {e["mean_return"] for e in res["evals"]} == {res["evals"][0]["mean_return"]}
    got, start = _tensors(tmp_path / "frozen" / "best" / "policy.safetensors"), _tensors(SHIPPED / "policy.safetensors")
    assert got.keys() == start.keys() and all(torch.equal(got[k], start[k]) for k in got)
    card = load_policy(tmp_path / "frozen" / "best").card
    assert card["stage"] == "distil-finetune" and card["finetune"]["is_start"]


def test_td3bc_without_its_q_term_clones_the_teacher_and_leaves_the_linear_law():
    # bc_lambda = 0: the actor's loss is the label error alone, which its updates must lower
    s = FinetuneSettings(method="td3bc", bc_lambda=0.0, critic_warmup=0, policy_delay=1, actor_lr=1e-3, batch_size=64)
    start = load_policy(SHIPPED).net
    nets = Nets(start, s, GraspParams().V_max)
    rng = np.random.default_rng(0)
    rep = Replay(256, 13, 8)
    rep.obs[:] = observations(GraspParams(), np.tile(_rest_state(), (256, 1)), 900) + rng.normal(0, 1e-3, (256, 13))
    with torch.no_grad():
        base = start(torch.as_tensor(rep.obs)).numpy()
    rep.labels[:] = base + 0.3  # the teacher 0.3 V above the start on both motors
    rep.act[:] = base
    rep.next_obs[:] = rep.obs
    rep.size = rep.labelled = 256

    def error() -> float:
        with torch.no_grad():
            return float(np.abs(nets.actor(torch.as_tensor(rep.obs)).numpy() - rep.labels).mean())

    before = error()
    for i in range(60):
        update_step(nets, rep, s, rng, i)
    assert error() < 0.5 * before
    assert torch.equal(nets.actor.skip.weight, start.skip.weight)


def _rest_state() -> np.ndarray:
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    return equilibrium(GraspParams(), theta_g=float(reference_from_seed(900)(0.0))).x


def test_a_start_that_is_not_distilled_is_refused(tmp_path):
    with pytest.raises(StartError, match="must be a distilled policy"):
        train_finetune(PAPER_POLICY, FinetuneSettings(**TINY), tmp_path / "td3start")


def test_settings_name_the_bad_value():
    with pytest.raises(SettingError, match="method must be one of td3, td3bc, iql"):
        FinetuneSettings(method="sac")
    with pytest.raises(SettingError, match=r"target_noise must be ≥ 0 \[V\]"):
        FinetuneSettings(target_noise=-0.1)
    with pytest.raises(SettingError, match="hidden must be widths"):
        FinetuneSettings(hidden=(0,))


def test_the_export_of_a_run_is_its_kept_policy_with_a_card_that_says_so(whole_run, tmp_path):
    from grasp_twin.learning.distil_export import export_finetuned

    whole, res = whole_run
    card = export_finetuned(whole, tmp_path / "exported", eval_seeds="1000", eval_steps=30, workers=1)
    assert card["stage"] == "distil-finetune" and card["start_kept"] == res["start_kept"]
    assert (START_KEPT in card["how_made"]) == res["start_kept"]
    assert card["export_check"]["c_err_over_bound"] <= 1.0  # the C within its stated error bound
    got = _tensors(tmp_path / "exported" / "policy.safetensors")
    kept = _tensors(whole / "best" / "policy.safetensors")
    assert all(torch.equal(got[k], kept[k]) for k in kept)
    assert card["evaluation"]["table"]["references"] == 1
