"""The final actor as a standalone artifact: TorchScript and ONNX, checked equal to the model.

The exported function maps an observation batch (float32, physical units, the env's
order) to voltages: standardise as d3rlpy does, (x − mean)/(std + eps), the actor's MLP, tanh,
and the min-max unscaling to [−V_max, V_max]. It is built here from the actor's own
layers, so both formats hold exactly the trained weights and scalers; TorchScript by
tracing, ONNX with torch's legacy (TorchScript-based) exporter, since d3rlpy's
``save_policy("x.onnx")`` fails on torch 2.13. :func:`export_policy` checks both against
``algo.predict`` on a batch of observations and writes a JSON card beside them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def _actor_module(algo):
    import torch
    from torch import nn

    pol = algo.impl.modules.policy
    head = pol._fc if hasattr(pol, "_fc") else pol._mu
    obs_s, act_s = algo.observation_scaler, algo.action_scaler

    class Actor(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = pol._encoder
            self.head = head
            self.register_buffer("mean", torch.as_tensor(np.asarray(obs_s.mean), dtype=torch.float32))
            # d3rlpy standardises with (x − mean)/(std + eps)
            self.register_buffer("std", torch.as_tensor(np.asarray(obs_s.std) + obs_s.eps, dtype=torch.float32))
            self.register_buffer("low", torch.as_tensor(np.asarray(act_s.minimum), dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(np.asarray(act_s.maximum), dtype=torch.float32))

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            z = torch.tanh(self.head(self.encoder((obs - self.mean) / self.std)))
            return self.low + (z + 1.0) * 0.5 * (self.high - self.low)

    return Actor().eval()


def parameter_count(algo) -> int:
    pol = algo.impl.modules.policy
    head = pol._fc if hasattr(pol, "_fc") else pol._mu
    return sum(p.numel() for m in (pol._encoder, head) for p in m.parameters())


def export_policy(algo, out: Path, observations: np.ndarray, card: dict[str, Any]) -> dict[str, Any]:
    """Write ``policy.pt`` (TorchScript), ``policy.onnx`` and ``card.json`` into ``out``."""
    import onnxruntime as ort
    import torch

    out.mkdir(parents=True, exist_ok=True)
    actor = _actor_module(algo)
    example = torch.as_tensor(observations[:8], dtype=torch.float32)
    with torch.no_grad():
        scripted = torch.jit.trace(actor, example)
    scripted.save(str(out / "policy.pt"))
    torch.onnx.export(actor, (example,), str(out / "policy.onnx"), input_names=["observation"],
                      output_names=["voltage"], dynamic_axes={"observation": {0: "batch"}, "voltage": {0: "batch"}},
                      dynamo=False)
    obs = np.asarray(observations, np.float32)
    want = algo.predict(obs)
    got_ts = torch.jit.load(str(out / "policy.pt"))(torch.as_tensor(obs)).detach().numpy()
    sess = ort.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    got_onnx = sess.run(None, {"observation": obs})[0]
    checks = {"torchscript_max_diff_V": float(np.abs(got_ts - want).max()),
              "onnx_max_diff_V": float(np.abs(got_onnx - want).max()), "checked_observations": int(len(obs))}
    if max(checks["torchscript_max_diff_V"], checks["onnx_max_diff_V"]) > 1e-4:
        raise AssertionError(f"exported policy differs from the trained model: {checks}")
    n = parameter_count(algo)
    card = card | {"parameters": n, "fp32_bytes": 4 * n, "export_check": checks,
                   "files": {"torchscript": "policy.pt", "onnx": "policy.onnx"}}
    (out / "card.json").write_text(json.dumps(card, indent=2, default=str) + "\n")
    return card
