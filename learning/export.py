"""The final actor as a policy folder: its weights as data, and TorchScript, ONNX and C as exports.

The policy maps an observation batch (float32, physical units, the env's order) to
voltages: standardise as d3rlpy does, (x − mean)/(std + eps), the actor's MLP, tanh, and the
min-max unscaling to [−V_max, V_max]. :func:`export_policy` copies the trained actor's layers
and scalers into :func:`learning.weights.network` and writes

* ``policy.safetensors``: the weights, which the toolkit loads (no code runs at load), with
  the architecture in the card;
* ``policy.pt`` (TorchScript, by tracing) and ``policy.onnx`` (torch's legacy
  TorchScript-based exporter, since d3rlpy's ``save_policy("x.onnx")`` fails on torch 2.13):
  exports for deployment, which the toolkit never loads from a folder;
* ``policy.c`` / ``policy.h`` (:mod:`learning.cexport`), checked against the weights.

Each is checked against ``algo.predict`` on a batch of observations, and the card records every
file's SHA-256. :func:`export_with_card` does it for a run folder and adds the held-out evaluation
to the card. Every file is written atomically (a failed check replaces nothing), and the card's
parameter count is counted on the network read back from the weights file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import atomic_path, write_json_atomic
from grasp_twin.model.task.history import input_labels

from .cards import digests
from .cexport import C_NAME, H_NAME, write_c_export
from .taskenv import TaskEnv
from .weights import WEIGHTS, from_module, read_weights, write_weights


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


def actor_module(algo):
    """A copy of the d3rlpy learner's actor as :func:`_actor_module` builds it, for a learner in
    training: its modules' training flags are put back (building the actor sets them to eval)."""
    import copy

    flags = [(m, m.training) for m in algo.impl.modules.policy.modules()]
    actor = copy.deepcopy(_actor_module(algo))
    for m, training in flags:
        m.training = training
    return actor


def parameter_count(module) -> int:
    """Trainable parameters of a network (the exported actor: encoder and head) [–]."""
    return sum(int(p.numel()) for p in module.parameters())


def export_policy(algo, out: Path, observations: np.ndarray, card: dict[str, Any]) -> dict[str, Any]:
    """:func:`export_actor` of a d3rlpy learner's actor, checked against ``algo.predict``."""
    actor, arch = from_module(_actor_module(algo))
    return export_actor(actor, arch, out, observations, card, algo.predict(np.asarray(observations, np.float32)))


def export_actor(
    actor, arch, out: Path, observations: np.ndarray, card: dict[str, Any], want: np.ndarray
) -> dict[str, Any]:
    """Write ``policy.safetensors`` (the weights the toolkit loads, :mod:`learning.weights`) and the
    exports ``policy.pt`` (TorchScript), ``policy.onnx``, ``policy.c`` and ``policy.h``
    (:mod:`learning.cexport`) of ``actor`` (a :func:`learning.weights.network` of ``arch``) into ``out``,
    each checked against ``want`` (the trained model's voltages at ``observations``), then ``card.json``
    with the architecture and every file's digest."""
    import onnxruntime as ort
    import torch

    out.mkdir(parents=True, exist_ok=True)
    example = torch.as_tensor(observations[:8], dtype=torch.float32)
    obs = np.asarray(observations, np.float32)
    with (
        atomic_path(out / WEIGHTS, suffix=".safetensors") as st,
        atomic_path(out / "policy.pt", suffix=".pt") as pt,
        atomic_path(out / "policy.onnx", suffix=".onnx") as onnx,
    ):
        write_weights(st, actor)
        # what the toolkit will load: the weights file read back through the card's architecture
        loaded = read_weights(st, arch, None, "the export")
        with torch.no_grad():
            scripted = torch.jit.trace(actor, example)
            got_w = loaded(torch.as_tensor(obs)).numpy()
        scripted.save(str(pt))
        torch.onnx.export(
            actor,
            (example,),
            str(onnx),
            input_names=["observation"],
            output_names=["voltage"],
            dynamic_axes={"observation": {0: "batch"}, "voltage": {0: "batch"}},
            dynamo=False,
        )
        got_ts = torch.jit.load(str(pt))(torch.as_tensor(obs)).detach().numpy()  # our own file, just written
        sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
        got_onnx = sess.run(None, {"observation": obs})[0]
        checks = {
            "weights_max_diff_V": float(np.abs(got_w - want).max()),
            "torchscript_max_diff_V": float(np.abs(got_ts - want).max()),
            "onnx_max_diff_V": float(np.abs(got_onnx - want).max()),
            "checked_observations": len(obs),
        }
        if max(checks["weights_max_diff_V"], checks["torchscript_max_diff_V"], checks["onnx_max_diff_V"]) > 1e-4:
            raise AssertionError(f"exported policy differs from the trained model: {checks}")
        n = parameter_count(loaded)
        # last: the C files are checked against the weights just read back, and written only if that
        # check passes; a failure leaves the old weights and exports in place
        checks |= write_c_export(
            loaded,
            out,
            obs,
            card.get("observation", "full"),
            note=str(card.get("stage", "")),
            history=int(card.get("history", 0)),
        )
    card = card | {
        "parameters": n,
        "fp32_bytes": 4 * n,
        "observation_size": int(obs.shape[1]),
        "architecture": arch.record(),
        "inputs": [list(lab) for lab in input_labels(card.get("observation", "full"), int(card.get("history", 0)))],
        "export_check": checks,
        "files": {
            "weights": WEIGHTS,
            "torchscript": "policy.pt",
            "onnx": "policy.onnx",
            "c_source": C_NAME,
            "c_header": H_NAME,
        },
        "digests": digests(out),
    }
    write_json_atomic(out / "card.json", card, default=str)
    return card


def best_record(run) -> dict[str, Any]:
    """What the exported weights are: an IQL run's final checkpoint (its update count; nothing
    selected), or a fine-tuned run's kept model (the env step it was kept at and the selection
    figures that kept it; step 0 is the untouched offline start)."""
    from .online import SELECTION_SEEDS
    from .trainer import START_KEPT

    if run.kind == "iql":
        return {"what": "final offline checkpoint (no selection)", "updates": run.meta.get("step")}
    ev = run.meta.get("evaluation") or {}
    step = ev.get("step")
    return {
        "what": START_KEPT if step == 0 else "fine-tuned model kept by selection",
        "selection_spectral_radii": ev.get("spectral_radii"),
        "step": step,
        "selection_return": ev.get("mean_return"),
        "selection_angle_err_pct": ev.get("angle_err_pct"),
        "selection_grasps_lost": ev.get("grasps_lost"),
        "selection_seeds": list(SELECTION_SEEDS),
    }


def summarise_episodes(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and worst of each episode's errors (:func:`model.task.metrics.episode_metrics` rows) and survival."""
    out: dict[str, Any] = {}
    for key in ("force_err_mean_pct", "force_err_max_N", "angle_err_pct"):
        vals = [r[key] for r in rows if r.get(key) is not None]
        out[key] = (
            {"mean": float(np.mean(vals)), "worst": float(np.max(vals))} if vals else {"mean": None, "worst": None}
        )
    out["survived"] = {"count": int(sum(bool(r["survived"]) for r in rows)), "of": len(rows)}
    return out


def export_with_card(
    run_folder: str | Path,
    out: Path,
    eval_seeds: str = "1000:1020",
    eval_steps: int = 3000,
    workers: int | None = None,
    progress=None,
    partial: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Export a run's policy (a TD3 run's best model, an IQL run's checkpoint) into ``out``,
    checked on up to 1024 of its dataset's observations, with a card that names the run,
    its dataset and settings, and the policy's metrics on the held-out references ``eval_seeds``.
    ``partial``: how far a run that stopped early got (``done``, ``planned``, ``unit``), recorded.

    Raises :class:`learning.runs.RunError` / :class:`learning.datasets.DatasetError` for a
    run or dataset that cannot be used, ``ValueError`` for bad seeds, before anything is written.
    """
    import json

    from grasp_twin.oracle.evaluate import evaluate, parse_seeds
    from grasp_twin.oracle.registry import ControllerSpec

    from .collect import code_version
    from .datasets import dataset_description, load_episodes_of
    from .offline import to_mdp_arrays, windowed_episodes
    from .runs import load_run

    seeds = parse_seeds(eval_seeds)
    run = load_run(run_folder)
    episodes, dataset = load_episodes_of(run.dataset["id"]) if run.dataset.get("id") else (None, None)
    if episodes is None:
        raise ValueError(f"{run.folder}: the run names no dataset to check the export on")
    history = int(run.record.get("settings", {}).get("history", 0))  # an IQL run's window, kept by fine-tuning
    if run.kind != "iql":
        history = int(run.record.get("init", {}).get("iql_record", {}).get("settings", {}).get("history", 0))
    obs = to_mdp_arrays(windowed_episodes(episodes, history))["observations"]
    idx = np.random.default_rng(0).choice(len(obs), size=min(1024, len(obs)), replace=False)
    result = run.folder / "result.json"
    env = dataset_description(run.dataset["id"])  # the env the data and the policy's inputs come from
    card = (
        {
            "stage": run.kind,
            "best": best_record(run),
            "run": str(run.folder),
            "dataset": run.dataset["id"],
            "dataset_at_export": dataset,
            "training": run.record,
            "result": json.loads(result.read_text()) if result.exists() else None,
            "commit": code_version(),
            "env": {"id": env.get("env_id"), "config": env["env_config"]},
            "observation": env["env_config"].get("observation", "full"),
            "action": "volts [V_1, V_2], saturated at ±V_max",
        }
        | ({"history": history} if history else {})
        | ({"partial": partial} if partial else {})
    )  # a run exported before its planned end says so
    # the card is written twice (the evaluation loads the policy through it): until the second, it says so
    card["evaluation"] = {"pending": "the export stopped before its held-out evaluation; run `grasp export` again"}
    card = export_policy(run.algo, out, obs[np.sort(idx)], card)
    ev = evaluate(ControllerSpec("policy", {"path": str(out)}), seeds, eval_steps, workers=workers, progress=progress)
    # the env's return on the same references, in the data's env (its observation, sensors and plants;
    # GraspForce-v1's reward, its terminal penalty included)
    ret = TaskEnv.of_dataset(env, history).rollout(run.algo.predict, seeds, eval_steps)
    card["evaluation"] = {
        "seeds": eval_seeds,
        "steps": eval_steps,
        "table": ev["table"],
        "table_setting": "the harness: the paper plant, ideal sensors",
        "mean_return": ret["mean_return"],
        "env": env.get("env_id"),
        "env_metrics": summarise_episodes(ret["episodes"]),
    }
    write_json_atomic(out / "card.json", card, default=str)
    return card
