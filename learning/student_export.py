"""Export of a privileged-teacher / sensing-student run (:mod:`learning.student`): its kept round as a policy.

The kept round is the one ``best.json`` names (chosen on the selection plants, never on held-out ones);
a run none of whose rounds kept every selection grasp is refused. The network is written with its
TorchScript, ONNX and C exports, each checked against it on 1024 of the run's windows
(:func:`learning.export.export_actor`); the card says how the student was made and carries the DAgger
curve on the selection plants and a held-out evaluation on the run's own setting: the preset's plants of
plant seed 0 (the goal plants) at the run's spread, realistic proximal sensors, ``grasp evaluate``'s
harness (which runs the EKF beside a windowed policy; the policy reads the measurement, not the estimate),
from the run's start (its ``start_spread``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .rounds import load_data, round_dir
from .runs import RunError, read_record
from .student import KIND

HELDOUT_PLANTS = 5
"""Plants of seed 0 the card's held-out evaluation runs on [plants]."""


def how_made(record: dict[str, Any], best: int) -> str:
    s = record["settings"]
    return (
        f"DAgger from a privileged teacher ({s['teacher']} designed on each drawn plant's own parameters, reading "
        f"its true state) to a student reading a window of {s['history']} proximal observations and voltages "
        f"({s['sensors']} sensors), over plants of the {s['plant']} preset at {s['plant_spread']}× the stated "
        f"spread, a new plant each episode: {s['teacher_episodes']} teacher episodes of {s['steps']} steps, then "
        f"{s['rounds']} rounds of {s['rollouts']} rollouts (teacher share β = {s['beta0']}·{s['beta_decay']}^(r−1)), "
        f"each round {s['updates']} Adam updates on all labels so far (action error + temporal smoothness, "
        f"λ_T = {s['lambda_T']}); round {best} kept on {s['selection_plants']} selection plants (seed "
        f"{s['selection_plant_seed']}) × {len(s['selection_seeds'])} references: no lost grasp, then the lowest "
        "force + angle error."
    )


def curve_rows(curve: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The learning curve as plain rows: labels and the selection figures of each round."""
    return [
        {
            "round": e["round"],
            "beta": e["beta"],
            "labels_total": e["labels_total"],
            "rollouts_held": f"{e['rollouts_held']}/{e['episodes']}",
            **{k: e["selection"][k] for k in ("force_err_mean_pct", "force_err_max_N", "angle_err_pct", "dv_mean_V")},
            "selection_lost": f"{e['selection']['lost']}/{e['selection']['episodes']}",
            "action_mse_V2": e["fit"]["action_mse_V2"],
            "labels_per_s": e.get("labels_per_s"),
            "updates_per_s": e["fit"].get("updates_per_s"),
        }
        for e in curve
    ]


def export_student(
    run_folder: str | Path,
    out: Path,
    eval_seeds: str = "1000:1020",
    eval_steps: int = 3000,
    workers: int | None = None,
    progress=None,
) -> dict[str, Any]:
    """Export the kept round of the student run ``run_folder`` into ``out`` (module docstring)."""
    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.realism.randomize import PlantDistribution
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.oracle.evaluate import evaluate, parse_seeds
    from grasp_twin.oracle.registry import ControllerSpec

    from .distil_export import kept_round_card, write_and_evaluate
    from .policy import load_policy

    seeds = parse_seeds(eval_seeds)  # bad seeds refused before any work
    folder = Path(run_folder)
    record = read_record(folder)
    if record["kind"] != KIND:
        raise RunError(f"{folder} is a {record['kind']} run, not a student run")
    best_file = folder / "best.json"
    if not best_file.is_file():
        raise RunError(f"{folder}: the run has not finished (no best.json); rerun `grasp train student`")
    best = json.loads(best_file.read_text())
    if not best.get("kept", False):
        raise RunError(f"{folder}: every round lost a grasp on the selection plants; there is no policy to export")
    r = int(best["round"])
    policy = load_policy(round_dir(folder, r) / "policy")
    card = kept_round_card(policy, folder, record, r, how_made(record, r), curve_rows)
    windows = np.concatenate([load_data(round_dir(folder, i) / "data.npz")["obs"] for i in range(r + 1)])
    s = record["settings"]

    def evaluation(exported: Path) -> dict:
        ev = evaluate(
            ControllerSpec("policy", {"path": str(exported)}),
            seeds,
            eval_steps,
            workers=workers,
            progress=progress,
            sensors=SensorSpec(name=s["sensors"], channels="proximal"),
            plants=PlantDistribution(s["plant"], spread_scale=s["plant_spread"]),
            plant_seed=0,
            n_plants=HELDOUT_PLANTS,
            estimator=EstimatorSpec("ekf"),
            start_spread=float(s.get("start_spread", 0.0)),
        )
        return {
            "seeds": eval_seeds,
            "steps": eval_steps,
            "table": ev["table"],
            "table_setting": (
                f"the harness: {HELDOUT_PLANTS} {s['plant']} plants of plant seed 0 at {s['plant_spread']}× the "
                f"stated spread, {s['sensors']} proximal sensors (the policy reads the measurement), episodes "
                f"starting at F_ref·(1 + ε), ε ~ U(±{s.get('start_spread', 0.0)}) (the run's start)"
            ),
        }

    return write_and_evaluate(policy, card, folder, out, windows, evaluation)


__all__ = ["curve_rows", "export_student", "how_made"]
