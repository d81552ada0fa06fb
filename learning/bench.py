"""Benchmarks of the learning stage: the inference latency of an exported policy, the online stage on
each TD3 library from the same start, and the gradient updates per second of each learner.

Latency: one observation (batch 1), one thread, per runtime.

Runtimes: TorchScript (torch on one thread, under ``no_grad``), ONNX Runtime (one intra-
and one inter-op thread, CPUExecutionProvider), both made in memory from the folder's verified
weights (:mod:`learning.weights`; the folder's own ``policy.pt`` and ``policy.onnx`` are exports
for deployment and are not read), and the C export (:mod:`learning.cexport`)
twice: called from Python through ctypes with the buffers' addresses prepared once (what
a Python loop pays, the ctypes call included), and timed inside C with
``clock_gettime`` around each call (the function alone, as a C controller would see it).
Each figure is the p50 and p99 of ``calls`` single calls after 100 warm-up calls, all in
one run, with ratios against TorchScript's p50 (higher is faster). The C is the folder's
``policy.c`` when the card lists it and it is the C the weights generate (else generated for
the run), checked against the weights before it is timed.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from grasp_twin.model.sim.toolchain import describe

from .cexport import c_flags


def _percentiles(t: np.ndarray) -> dict[str, float]:
    return {"p50_us": float(np.median(t) * 1e6), "p99_us": float(np.percentile(t, 99) * 1e6)}


def _latency(fn, calls: int) -> dict[str, float]:
    for _ in range(100):
        fn()
    t = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn()
        t[i] = time.perf_counter() - t0
    return _percentiles(t)


def _c_policy(folder: Path, policy):
    """The compiled C policy of the folder and where its source came from; checked against the weights."""
    from .cexport import (
        C_NAME,
        H_NAME,
        CExportError,
        actor_net,
        build_library,
        c_sources,
        card_sources,
        check_c_bounded,
        check_observations,
    )
    from .policy import PolicyError

    source, header = Path(folder) / C_NAME, Path(folder) / H_NAME
    listed = C_NAME in policy.card.get("files", {}).values()
    try:
        net = actor_net(policy.net)
        if listed:
            for f in (source, header):
                if not f.is_file():
                    raise PolicyError(f"the card lists the C export, but there is no {f}")
            try:
                texts = source.read_text(), header.read_text()
            except (OSError, UnicodeDecodeError) as exc:
                raise PolicyError(f"{source} cannot be read ({exc})") from None
            # compiled only if it is the C that the verified weights generate: a received folder's
            # own C never reaches gcc or the loader (a constructor in it would run when mapped)
            want = card_sources(net, policy.card)
            if texts != want:
                which = " and ".join(f.name for f, t, w in zip((source, header), texts, want) if t != w)
                raise PolicyError(
                    f"{which} in {folder} is not the C that its weights generate (edited, or another "
                    f"policy's): refused before compiling; `grasp export-c --policy {folder}` writes it"
                )
            origin, where = C_NAME, str(source)
        else:
            texts, origin, where = c_sources(net), "generated from the weights", "the C generated from the weights"
        c = build_library(*texts, where=where)
    except CExportError as exc:
        raise PolicyError(str(exc)) from None
    if (c.observations, c.actions) != (policy.observations, 2):
        raise PolicyError(
            f"{where} takes {c.observations} observations to {c.actions} actions, the policy {policy.observations} to 2"
        )
    # within float32's rounding bound of the exact (float64) policy, not a fixed number of volts: a clip
    # output passes the head's rounding through unsquashed, and builds round differently per CPU
    check = check_c_bounded(c, policy.net, check_observations(net, 256))
    diff = check["c_max_diff_V"]
    if not check["c_err_over_bound"] <= 1.0:
        raise PolicyError(
            f"{where} does not compute the policy of the weights (max difference {diff:.3g} V, "
            f"{check['c_err_over_bound']:.3g} × float32's rounding bound)"
        )
    return (
        c,
        net,
        {
            "source": origin,
            "max_diff_V": diff,
            "err_over_bound": check["c_err_over_bound"],
            "checked_observations": 256,
        },
    )


def in_memory_exports(net, observations: int):
    """TorchScript (traced) and an ONNX Runtime session (one thread each) of the network ``net``
    (:func:`learning.weights.network`) of ``observations`` inputs, made in memory: what the bench
    times. The output kind and skip path are Python attributes of the module, so tracing and the
    ONNX exporter take their branch as constants (the clip is one clamp between buffers)."""
    import io

    import onnxruntime as ort
    import torch

    example = torch.zeros(8, observations)
    with torch.no_grad():
        ts = torch.jit.trace(net, example)
    buf = io.BytesIO()
    torch.onnx.export(
        net,
        (example,),
        buf,
        input_names=["observation"],
        output_names=["voltage"],
        dynamic_axes={"observation": {0: "batch"}, "voltage": {0: "batch"}},
        dynamo=False,
    )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ts, ort.InferenceSession(buf.getvalue(), opts, providers=["CPUExecutionProvider"])


def bench_policy(folder: Path, calls: int = 5000) -> dict:
    """p50 and p99 latency [µs] of one call per runtime, ratios to TorchScript, the network's
    parameter count and FLOPs.

    Raises :class:`learning.policy.PolicyError` for a folder without a valid policy, or whose C
    export does not compile or compute the policy.
    """
    import ctypes

    import torch

    from .policy import load_policy

    policy = load_policy(folder)
    n_obs = policy.observations
    torch.set_num_threads(1)
    ts, sess = in_memory_exports(policy.net, n_obs)
    c, net, c_check = _c_policy(Path(folder), policy)
    # one typical observation: the scaler's mean (the zero observation saturates some policies)
    x = net.mean.reshape(1, n_obs).astype(np.float32)
    xt = torch.from_numpy(x)
    v = np.empty(2)
    fn, px, pv = c.lib.grasp_policy, ctypes.c_void_p(x.ctypes.data), ctypes.c_void_p(v.ctypes.data)

    def torchscript():
        with torch.no_grad():
            return ts(xt)

    runtimes = {
        "torchscript": _latency(torchscript, calls),
        "onnxruntime": _latency(lambda: sess.run(None, {"observation": x}), calls),
        "c_ctypes": _latency(lambda: fn(px, pv), calls),
    }
    c.time_inside(x, 100)  # warm-up
    runtimes["c_inside"] = _percentiles(c.time_inside(x, calls))
    base = runtimes["torchscript"]["p50_us"]
    return {
        "parameters": policy.parameters,
        "fp32_bytes": 4 * policy.parameters,
        "flops": net.flops(),
        "calls": calls,
        "threads": 1,
        "baseline": "torchscript",
        "statistic": "p50 and p99 of single calls",
        "runtimes": runtimes,
        "ratio_vs_torchscript": {k: base / r["p50_us"] for k, r in runtimes.items() if k != "torchscript"},
        "c_check": c_check,
        "c_build": describe(c_flags()),
    }


def _update_rate(update, updates: int) -> float:
    """Updates per second of ``update()`` (replay sampling included), after 10 to warm up."""
    for _ in range(10):
        update()
    t0 = time.perf_counter()
    for _ in range(updates):
        update()
    return updates / (time.perf_counter() - t0)


def bench_online(
    iql,
    episodes: list[dict[str, np.ndarray]],
    settings,
    out: Path,
    updates: int = 200,
    dataset_id: str | None = None,
    init: dict | None = None,
) -> dict:
    """The online stage on each library (d3rlpy, stable-baselines3) with the same settings,
    start and references, into ``out/d3rlpy`` and ``out/sb3`` (resumable runs): TD3 updates
    per second at the run's batch size (``updates`` timed on the offline buffer, sampling
    included, one thread), the whole loop's env steps per second, and the best model's
    return and metrics on the selection references (mean over them)."""
    import torch

    from grasp_twin.model.task.env import GraspForceEnv
    from grasp_twin.model.task.wrappers import ScaledEnv

    from .backends import d3rlpy as d3rlpy_backend
    from .backends import sb3 as sb3_backend
    from .offline import make_mdp, to_mdp_arrays
    from .online import SELECTION_SEEDS, check_observations, make_td3, rollout_policy, train_td3
    from .runs import load_learner
    from .sb3 import make_sb3_td3, train_sb3

    torch.set_num_threads(1)
    base = GraspForceEnv(max_steps=settings.episode_steps)
    obs_check = check_observations(episodes)
    td3 = make_td3(iql, settings, base)
    d3rlpy_backend.transfer_from_iql(iql, td3, obs_check)
    mdp = make_mdp(to_mdp_arrays(episodes))
    env = ScaledEnv(base, iql.observation_scaler, iql.action_scaler)
    model = make_sb3_td3(iql, settings, env, buffer_size=sum(len(e["actions"]) for e in episodes))
    sb3_backend.transfer_from_iql(iql, model, env, obs_check)
    sb3_backend.fill_offline(model.replay_buffer, episodes, env)
    rates = {
        "d3rlpy": _update_rate(lambda: td3.update(mdp.sample_transition_batch(settings.batch_size)), updates),
        "sb3": _update_rate(lambda: model.train(1, settings.batch_size), updates),
    }
    rows = {}
    for library, train in (("d3rlpy", train_td3), ("sb3", train_sb3)):
        res = train(iql, episodes, settings, out / library, dataset_id=dataset_id, init=init)
        best, _ = load_learner(out / library / "best.pt")
        ev = rollout_policy(best.predict, base.params, SELECTION_SEEDS, settings.eval_steps)
        metrics = {
            k: float(np.mean([e[k] for e in ev["episodes"]]))
            for k in ("angle_err_pct", "force_err_mean_pct", "force_err_max_N")
        }
        rows[library] = {
            "updates_per_s": rates[library],
            "env_steps_per_s": res["env_steps_per_s"],
            "wall_s": res["wall_s"],
            "best_step": res["best"]["step"],
            "selection_return": ev["mean_return"],
            "all_survived": ev["all_survived"],
            **metrics,
            "evals": res["evals"],
        }
    return {
        "steps": settings.steps,
        "batch_size": settings.batch_size,
        "timed_updates": updates,
        "threads": 1,
        "selection_seeds": list(SELECTION_SEEDS),
        "eval_steps": settings.eval_steps,
        "libraries": rows,
    }


UPDATE_LEARNERS = ("bc", "distil", "iql", "td3")
"""The learners :func:`bench_updates` times: behaviour cloning and the distillation's default loss on the
distilled network (:func:`learning.distil.train_round`), offline IQL on d3rlpy with the paper's 2×256
networks, and the fine-tuning TD3 step on the distilled actor (:func:`learning.distil_finetune.update_step`)."""


def _update_data(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` "tracking" observations along references 900 … near the LQR's closed loop (the distilled
    policy's inputs, a few input scales around its rest), with labels of the right size: what an update
    reads, not a dataset."""
    from .distil import input_scales, rest_observations

    rng = np.random.default_rng(seed)
    scales = np.array([s.scale for s in input_scales()])
    rest = rest_observations((-0.3, 0.0, 0.3))
    obs = rest[rng.integers(0, len(rest), n)] + rng.normal(0.0, 1.0, (n, rest.shape[1])) * scales
    episode = np.repeat(np.arange(n // 100 + 1), 100)[:n]
    return {
        "obs": obs,
        "labels": rng.normal(0.0, 1.0, (n, 2)),
        "episode": episode,
        "k": np.arange(n) % 100,
    }


def mlp_flops(widths: Sequence[int], batch: int, backward: bool) -> float:
    """Floating-point operations of a batch through an MLP of layer ``widths`` (inputs … outputs), counting
    its matrix products alone (2 a multiply-add): 2·B·Σ n_i·n_{i+1} forward; a backward pass adds the
    weights' gradients (the same again) and the inputs' gradients of every layer but the first [FLOP]."""
    pairs = list(itertools.pairwise(widths))
    fwd = 2.0 * batch * sum(a * b for a, b in pairs)
    if not backward:
        return fwd
    return 3.0 * fwd - 2.0 * batch * pairs[0][0] * pairs[0][1]


def iql_update_flops(batch: int, obs: int = 12, act: int = 2, hidden: Sequence[int] = (256, 256)) -> float:
    """The matrix products of one IQL update on d3rlpy's networks [FLOP]: two critics Q(s, a) trained
    and the value V(s′) of their target; the value V(s) trained on the two target critics; the actor
    (mean and log-σ heads) trained by the advantage, the target critics and V evaluated again."""
    q, v, a = [obs + act, *hidden, 1], [obs, *hidden, 1], [obs, *hidden, 2 * act]
    critic = 2 * mlp_flops(q, batch, True) + mlp_flops(v, batch, False)
    value = 2 * mlp_flops(q, batch, False) + mlp_flops(v, batch, True)
    actor = 2 * mlp_flops(q, batch, False) + mlp_flops(v, batch, False) + mlp_flops(a, batch, True)
    return critic + value + actor


def matmul_rate(batch: int = 256, width: int = 256, repeats: int = 200) -> float:
    """This machine's single-thread rate of a (batch × width)·(width × width) float32 product, the
    networks' largest, median of ``repeats`` [FLOP/s]: what an update can reach at best."""
    import torch

    torch.set_num_threads(1)
    a, w = torch.randn(batch, width), torch.randn(width, width)
    for _ in range(20):
        a @ w
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ w
        times.append(time.perf_counter() - t0)
    return 2.0 * batch * width * width / float(np.median(times))


def bench_updates(
    learners: tuple[str, ...] = UPDATE_LEARNERS, updates: int = 200, repeats: int = 3, batch: int = 256
) -> dict:
    """Updates per second of each learner at ``batch`` on one thread: the median of ``repeats`` timed
    runs of ``updates`` updates each, the learners' runs interleaved, after 10 untimed updates. A run
    times the updates' loop alone (its batches drawn in it, its setup not). All in this process, on
    the same synthetic data (:func:`_update_data`: rates depend on shapes, not values). Ratios are
    against ``bc``, the baseline."""
    import torch

    from .distil import DistilSettings, train_round, trainable_copy
    from .distil_finetune import FinetuneSettings, Nets, Replay, update_step
    from .offline import IQLSettings, make_iql
    from .policy import SHIPPED, load_policy

    unknown = set(learners) - set(UPDATE_LEARNERS)
    if unknown:
        raise ValueError(f"unknown learners {sorted(unknown)}; choose from {', '.join(UPDATE_LEARNERS)}")
    torch.set_num_threads(1)
    data = _update_data(20_000)
    start = load_policy(SHIPPED).net

    def distil_update(settings: DistilSettings):
        net = trainable_copy(start)

        def run(n: int) -> float:  # the round's own timing: its loop alone, not its setup (the loop's matrices)
            return n / train_round(net, data, replace(settings, updates=n, batch=batch), 0)["updates_per_s"]

        return run

    def iql_update():
        from d3rlpy.dataset import TransitionMiniBatch

        obs = np.asarray(data["obs"][:, :12], np.float32)  # the paper's full observation has 12 entries
        algo = make_iql(IQLSettings(batch_size=batch), obs, 24.0)
        algo.create_impl((12,), 2)
        rng = np.random.default_rng(0)
        act = np.asarray(rng.uniform(-1, 1, (len(obs), 2)), np.float32) * 24.0
        rew = np.asarray(rng.normal(size=(len(obs), 1)), np.float32)

        def run(n: int) -> float:
            t0 = time.perf_counter()
            for _ in range(n):
                i = rng.integers(0, len(obs) - 1, batch)
                algo.update(
                    TransitionMiniBatch(
                        observations=obs[i],
                        actions=act[i],
                        rewards=rew[i],
                        next_observations=obs[i + 1],
                        next_actions=np.zeros_like(act[i]),
                        terminals=np.zeros((batch, 1), np.float32),
                        intervals=np.ones((batch, 1), np.float32),
                        transitions=[],
                    )
                )
            return time.perf_counter() - t0

        return run

    def td3_update():
        settings = FinetuneSettings(method="td3", batch_size=batch, critic_warmup=0)
        nets = Nets(start, settings, 24.0)
        replay = Replay(len(data["obs"]), data["obs"].shape[1], 8)
        replay.obs[:] = data["obs"]
        replay.next_obs[:] = np.roll(data["obs"], -1, axis=0)
        replay.act[:] = data["labels"]
        replay.size = replay.labelled = len(data["obs"])
        rng = np.random.default_rng(0)
        done = [0]

        def run(n: int) -> float:
            t0 = time.perf_counter()
            for _ in range(n):
                update_step(nets, replay, settings, rng, done[0])
                done[0] += 1
            return time.perf_counter() - t0

        return run

    bc = replace(DistilSettings(), lambda_T=0.0, lambda_S=0.0, lambda_J=0.0, lambda_rho=0.0)
    makers = {
        "bc": lambda: distil_update(bc),
        "distil": lambda: distil_update(DistilSettings()),
        "iql": iql_update,
        "td3": td3_update,
    }
    runs = {name: makers[name]() for name in learners}
    for run in runs.values():
        run(10)
    # interleaved: each round times every learner once, so that a shared machine's drifts reach all alike
    seconds: dict[str, list[float]] = {name: [] for name in learners}
    for _ in range(repeats):
        for name, run in runs.items():
            seconds[name].append(run(updates))
    rates = {name: updates / float(np.median(t)) for name, t in seconds.items()}
    base = rates.get("bc")
    # the arithmetic bound: the updates' matrix products at this machine's best single-thread rate
    peak = matmul_rate(batch)
    layers = [m for m in start.encoder.modules() if isinstance(m, torch.nn.Linear)]
    widths = [layers[0].in_features, *[m.out_features for m in layers], start.head.out_features]
    skip = mlp_flops([widths[0], widths[-1]], batch, True)  # the linear law beside the MLP
    flops = {"bc": mlp_flops(widths, batch, True) + skip, "iql": iql_update_flops(batch)}
    return {
        "batch": batch,
        "updates": updates,
        "repeats": repeats,
        "threads": 1,
        "updates_per_s": rates,
        "ratio_to_bc": {k: v / base for k, v in rates.items()} if base else None,
        "matmul_flop_per_s": peak,
        "flops_per_update": {k: v for k, v in flops.items() if k in learners},
        "bound_updates_per_s": {k: peak / v for k, v in flops.items() if k in learners},
    }
