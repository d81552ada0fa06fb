"""Benchmarks of the learning stage: inference latency of an exported policy (batch 1, one thread, per
runtime), and the online stage on each TD3 library from the same start."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def _latency(fn, x, calls: int) -> dict[str, float]:
    for _ in range(100):
        fn(x)
    t = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn(x)
        t[i] = time.perf_counter() - t0
    return {"p50_ms": float(np.median(t) * 1e3), "p99_ms": float(np.percentile(t, 99) * 1e3)}


def bench_policy(folder: Path, calls: int = 5000) -> dict:
    """p50 and p99 latency [ms] of one call per runtime; the parameter count is the network's own.

    Raises :class:`learning.policy.PolicyError` for a folder without a valid policy, or without its ONNX file.
    """
    import onnxruntime as ort
    import torch

    from .policy import PolicyError, load_policy

    policy = load_policy(folder)
    onnx = Path(folder) / "policy.onnx"
    if not onnx.is_file():
        raise PolicyError(f"no ONNX policy at {onnx}")
    ts, n_obs = policy.net, policy.observations
    x = np.zeros((1, n_obs), np.float32)
    xt = torch.from_numpy(x)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    try:
        sess = ort.InferenceSession(str(onnx), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 (onnxruntime raises its own error types for a bad file)
        raise PolicyError(f"{onnx} is not an ONNX policy ({type(exc).__name__})") from None

    def torchscript(_):
        with torch.no_grad():
            return ts(xt)

    runtimes = {"torchscript": _latency(torchscript, x, calls),
                "onnxruntime": _latency(lambda v: sess.run(None, {"observation": v}), x, calls)}
    return {"parameters": policy.parameters, "fp32_bytes": 4 * policy.parameters, "calls": calls, "threads": 1,
            "runtimes": runtimes}


def _update_rate(update, updates: int) -> float:
    """Updates per second of ``update()`` (replay sampling included), after 10 to warm up."""
    for _ in range(10):
        update()
    t0 = time.perf_counter()
    for _ in range(updates):
        update()
    return updates / (time.perf_counter() - t0)


def bench_online(iql, episodes: list[dict[str, np.ndarray]], settings, out: Path, updates: int = 200,
                 dataset_id: str | None = None, init: dict | None = None) -> dict:
    """The online stage on each library (d3rlpy, stable-baselines3) with the same settings,
    start and references, into ``out/d3rlpy`` and ``out/sb3`` (resumable runs): TD3 updates
    per second at the run's batch size (``updates`` timed on the offline buffer, sampling
    included, one thread), the whole loop's env steps per second, and the best model's
    return and metrics on the selection references (mean over them)."""
    import torch

    from grasp_twin.model.env import GraspForceEnv

    from .offline import make_mdp, to_mdp_arrays
    from .online import SELECTION_SEEDS, make_td3, rollout_policy, train_td3, transfer
    from .runs import load_learner
    from .sb3 import ScaledEnv, fill_offline, make_sb3_td3, train_sb3, transfer_to_sb3

    torch.set_num_threads(1)
    base = GraspForceEnv(max_steps=settings.episode_steps)
    td3 = make_td3(iql, settings, base)
    transfer(iql, td3)
    mdp = make_mdp(to_mdp_arrays(episodes))
    env = ScaledEnv(base, iql.observation_scaler, iql.action_scaler)
    model = make_sb3_td3(iql, settings, env, buffer_size=sum(len(e["actions"]) for e in episodes))
    transfer_to_sb3(iql, model)
    fill_offline(model.replay_buffer, episodes, env)
    rates = {"d3rlpy": _update_rate(lambda: td3.update(mdp.sample_transition_batch(settings.batch_size)), updates),
             "sb3": _update_rate(lambda: model.train(1, settings.batch_size), updates)}
    rows = {}
    for library, train in (("d3rlpy", train_td3), ("sb3", train_sb3)):
        res = train(iql, episodes, settings, out / library, dataset_id=dataset_id, init=init)
        best, _ = load_learner(out / library / "best.pt")
        ev = rollout_policy(best.predict, base.params, SELECTION_SEEDS, settings.eval_steps)
        metrics = {k: float(np.mean([e[k] for e in ev["episodes"]]))
                   for k in ("angle_err_pct", "force_err_mean_pct", "force_err_max_N")}
        rows[library] = {"updates_per_s": rates[library], "env_steps_per_s": res["env_steps_per_s"],
                         "wall_s": res["wall_s"], "best_step": res["best"]["step"],
                         "selection_return": ev["mean_return"], "all_survived": ev["all_survived"], **metrics,
                         "evals": res["evals"]}
    return {"steps": settings.steps, "batch_size": settings.batch_size, "timed_updates": updates, "threads": 1,
            "selection_seeds": list(SELECTION_SEEDS), "eval_steps": settings.eval_steps, "libraries": rows}
