"""Inference latency of an exported policy: batch 1, one thread, per runtime."""

from __future__ import annotations

import json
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
    import onnxruntime as ort
    import torch

    torch.set_num_threads(1)
    card = json.loads((folder / "card.json").read_text())
    ts = torch.jit.load(str(folder / "policy.pt")).eval()
    n_obs = int(ts.mean.shape[0])
    x = np.zeros((1, n_obs), np.float32)
    xt = torch.from_numpy(x)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(folder / "policy.onnx"), opts, providers=["CPUExecutionProvider"])

    def torchscript(_):
        with torch.no_grad():
            return ts(xt)

    runtimes = {"torchscript": _latency(torchscript, x, calls),
                "onnxruntime": _latency(lambda v: sess.run(None, {"observation": v}), x, calls)}
    return {"parameters": card["parameters"], "fp32_bytes": card["fp32_bytes"], "calls": calls, "threads": 1,
            "runtimes": runtimes}
