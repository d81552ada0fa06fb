"""Export of a distillation run (:mod:`learning.distil`): its kept round as a policy folder with a card.

The kept round is the one ``best.json`` names (chosen on the selection references, never on
held-out ones). Its network is written with the TorchScript, ONNX and C exports, each checked
against it on 1024 of the run's labelled observations (:func:`learning.export.export_actor`),
and the card says how the policy was made (teacher, data, rounds, the loss, the input scales),
carries the DAgger curve on the selection references and the held-out evaluation of ``grasp
evaluate``'s rollout.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import write_json_atomic

from .distil import KIND
from .rounds import load_data, round_dir
from .runs import RunError, read_record


def how_made(record: dict[str, Any], best: int) -> str:
    s = record["settings"]
    return (
        f"Distilled from the QP-MPC (mpc-qp) on GraspForce-v2's 'rest' observation: behaviour cloning on "
        f"{s['teacher_episodes']} teacher episodes of {s['steps']} steps, then {s['rounds']} DAgger rounds of "
        f"{s['rollouts']} rollouts (teacher share β = {s['beta0']}·{s['beta_decay']}^(r−1)), each round trained "
        f"{s['updates']} Adam updates on all labels so far (action error + CAPS smoothness, λ_T = {s['lambda_T']}, "
        f"λ_S = {s['lambda_S']}); round {best} kept on {len(s['selection_seeds'])} selection references "
        "(stable loop at every operating point, then the errors and |ΔV| in units of the goals)."
        + (
            f" Inputs after the observation, states of the controller: {', '.join(s['inputs'])}."
            if s.get("inputs")
            else ""
        )
    )


def curve_rows(curve: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The DAgger learning curve as plain rows: labels and the selection figures of each round."""
    rows = []
    for e in curve:
        t = e["selection"]["table"]
        radii = list(e["selection"]["spectral_radius"])
        rows.append(
            {
                "round": e["round"],
                "beta": e["beta"],
                "labels_total": e["labels_total"],
                "force_err_mean_pct": t["force_err_mean_pct"]["mean"],
                "force_err_max_N": t["force_err_max_N"]["worst"],
                "angle_err_pct": t["angle_err_pct"]["mean"],
                "dv_mean_V": t["dv_mean_V"]["mean"],
                "held": f"{t['survived']['count']}/{t['survived']['of']}",
                "spectral_radius_max": None if any(r is None for r in radii) else max(radii, default=None),
                "action_mse_V2": e["fit"]["action_mse_V2"],
                "labels_per_s": e.get("labels_per_s"),
                "updates_per_s": e["fit"].get("updates_per_s"),
            }
        )
    return rows


def kept_round_card(
    policy, folder: Path, record: dict[str, Any], r: int, how: str, rows: Callable[[list], list]
) -> dict[str, Any]:
    """The card of a round loop's kept round r (:mod:`learning.rounds`): the round's own card, how it was made,
    the run's record, the selection that kept it and the curve (``rows`` of ``curve.json``)."""
    from .collect import code_version

    curve = json.loads((folder / "curve.json").read_text())
    return {k: v for k, v in policy.card.items() if k != "digests"} | {
        "stage": record["kind"],
        "how_made": how,
        "run": str(folder),
        "training": record,
        "kept_round": r,
        "selection": curve[r]["selection"],
        "dagger_curve": rows(curve),
        "commit": code_version(),
    }


def write_and_evaluate(
    policy, card: dict[str, Any], folder: Path, out: Path, observations: np.ndarray, evaluation: Callable[[Path], dict]
) -> dict[str, Any]:
    """The policy's exports into ``out``, each checked against the network on 1024 of the run's
    ``observations`` (a fixed draw), then the card with ``evaluation(out)``, the held-out evaluation of
    the exported policy; a card without it says so until it is written."""
    import torch

    from .export import export_actor
    from .weights import Architecture

    idx = np.sort(np.random.default_rng(0).choice(len(observations), size=min(1024, len(observations)), replace=False))
    obs = observations[idx]
    with torch.no_grad():
        want = policy.net(torch.as_tensor(obs)).numpy()
    card["evaluation"] = {"pending": "the export stopped before its held-out evaluation; run `grasp export` again"}
    arch = Architecture.from_record(policy.card["architecture"], str(folder))
    card = export_actor(policy.net, arch, out, obs, card, want)
    card["evaluation"] = evaluation(out)
    write_json_atomic(out / "card.json", card, default=str)
    return card


def paper_evaluation(eval_seeds: str, eval_steps: int, workers, progress) -> Callable[[Path], dict]:
    """The card's held-out evaluation of a policy of the paper's task: ``grasp evaluate``'s harness on the paper
    plant with ideal sensors."""
    from grasp_twin.oracle.evaluate import evaluate, parse_seeds
    from grasp_twin.oracle.registry import ControllerSpec

    seeds = parse_seeds(eval_seeds)

    def run(out: Path) -> dict:
        ev = evaluate(
            ControllerSpec("policy", {"path": str(out)}), seeds, eval_steps, workers=workers, progress=progress
        )
        return {
            "seeds": eval_seeds,
            "steps": eval_steps,
            "table": ev["table"],
            "table_setting": "the harness: the paper plant, ideal sensors",
        }

    return run


def export_distilled(
    run_folder: str | Path,
    out: Path,
    eval_seeds: str = "1000:1020",
    eval_steps: int = 3000,
    workers: int | None = None,
    progress=None,
) -> dict[str, Any]:
    """Export the kept round of the distillation run ``run_folder`` into ``out`` (module docstring)."""

    from grasp_twin.oracle.evaluate import parse_seeds

    from .policy import load_policy

    parse_seeds(eval_seeds)  # bad seeds refused before any work
    folder = Path(run_folder)
    record = read_record(folder)
    if record["kind"] != KIND:
        raise RunError(f"{folder} is a {record['kind']} run, not a distillation run")
    best_file = folder / "best.json"
    if not best_file.is_file():
        raise RunError(f"{folder}: the distillation has not finished (no best.json); rerun `grasp train distil`")
    best = json.loads(best_file.read_text())
    r = int(best["round"])
    policy = load_policy(round_dir(folder, r) / "policy")
    data = [load_data(round_dir(folder, i) / "data.npz")["obs"] for i in range(r + 1)]
    obs = np.concatenate(data)
    card = kept_round_card(policy, folder, record, r, how_made(record, r), curve_rows)
    return write_and_evaluate(
        policy, card, folder, out, obs, paper_evaluation(eval_seeds, eval_steps, workers, progress)
    )


def export_finetuned(
    run_folder: str | Path,
    out: Path,
    eval_seeds: str = "1000:1020",
    eval_steps: int = 3000,
    workers: int | None = None,
    progress=None,
) -> dict[str, Any]:
    """Export the kept policy of a fine-tuning run (:mod:`learning.distil_finetune`) into ``out``: its
    ``best/`` folder with the exports checked on 1024 of the run's online observations, the card saying
    whether the start was kept, and the held-out evaluation."""
    import torch

    from grasp_twin.oracle.evaluate import parse_seeds

    from .collect import code_version
    from .distil_finetune import KIND as FINETUNE
    from .policy import load_policy
    from .trainer import SELECTION_SEEDS, START_KEPT

    parse_seeds(eval_seeds)  # bad seeds refused before any work
    folder = Path(run_folder)
    record = read_record(folder)
    if record["kind"] != FINETUNE:
        raise RunError(f"{folder} is a {record['kind']} run, not a fine-tuning run")
    if not (folder / "result.json").is_file():
        raise RunError(f"{folder}: the fine-tuning has not finished (no result.json); rerun `grasp train finetune`")
    result = json.loads((folder / "result.json").read_text())
    policy = load_policy(folder / "best")
    obs = torch.load(folder / "checkpoint.pt", weights_only=True)["replay"]["obs"].numpy()
    s = record["settings"]
    kept = bool(result["start_kept"])
    card = {k: v for k, v in policy.card.items() if k not in ("digests",)} | {
        "stage": FINETUNE,
        "how_made": (
            f"Fine-tuned online from the distilled policy {record['start']['path']} by {s['method']} for "
            f"{s['steps']} env steps (critics new, {s['critic_warmup']} critic-only updates first, the linear law "
            f"frozen), checkpoints chosen on {len(SELECTION_SEEDS)} selection references by the "
            "scaled return, a lost grasp or an unstable loop ruling one out. "
            + (START_KEPT + "." if kept else f"Kept: step {result['best']['step']}.")
        ),
        "run": str(folder),
        "training": record,
        "start_kept": kept,
        "selection_curve": result["evals"],
        "commit": code_version(),
    }
    return write_and_evaluate(
        policy, card, folder, out, obs, paper_evaluation(eval_seeds, eval_steps, workers, progress)
    )


__all__ = [
    "curve_rows",
    "export_distilled",
    "export_finetuned",
    "how_made",
    "kept_round_card",
    "paper_evaluation",
    "write_and_evaluate",
]
