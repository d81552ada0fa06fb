"""Inference latency of an exported policy: batch 1, one thread, per runtime."""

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
