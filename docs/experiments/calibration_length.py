"""How long a bench log must be: the calibration's error against the log's length, and the force error of
a controller designed on it.

Routines (``grasp_twin.oracle.bench_routine.BenchRoutine``), from the shortest: one jaw angle and three
levels (5 holds), the default script (3 angles, 4 levels: 21 holds) with holds of 0.02 … 0.4 s, and the
default twice over (42 holds), and the levels near the operating force (0.7–1.3 × F_ref: at the three
angles, 15 holds; at one, 5 holds of 0.1 s). Plants: ``--plants`` drawn at the full stated spread from plant seed 2,
apart from the training side (seed 1) and the held-out goal plants (seed 0). For each routine and plant:
the errors of the calibrated combinations G_θ (force per motor angle), G_I (force per current) and G_j
(jaw per motor difference) against the plant's own, then, on the first ``--closed-loop`` plants, the
PID through the plain EKF designed on that calibration on references 0 … ``--refs``−1 of 3000 steps.

    .venv/bin/python docs/experiments/calibration_length.py [--plants 10] [--closed-loop 5] [--refs 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plants", type=int, default=10)
    ap.add_argument("--closed-loop", type=int, default=5)
    ap.add_argument("--refs", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--only", nargs="*", help="Routines whose name contains one of these.")
    args = ap.parse_args()

    from grasp_twin.model.estimation.calibrate import calibrate
    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.params import GraspParams
    from grasp_twin.model.realism.randomize import PlantDistribution
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.oracle.bench_routine import BenchRoutine, run_bench
    from grasp_twin.oracle.evaluate import EpisodeTask, aggregate, run_tasks
    from grasp_twin.oracle.registry import ControllerSpec

    base = BenchRoutine()
    routines = {"5 holds × 0.2 s": replace(base, jaw_angles=(0.0,), force_levels=(0.7, 1.0, 1.3))}
    routines |= {f"21 holds × {h:g} s": replace(base, hold=h) for h in (0.02, 0.05, 0.1, 0.2, 0.4)}
    routines["42 holds × 0.2 s"] = replace(base, cycles=2)
    # the levels near the operating force: the default's three angles, and one angle with shorter holds
    routines["15 holds × 0.2 s, levels 0.7–1.3"] = replace(base, force_levels=(0.7, 1.0, 1.3))
    routines["5 holds × 0.1 s"] = replace(routines["5 holds × 0.2 s"], hold=0.1)
    if args.only:
        routines = {k: v for k, v in routines.items() if any(o in k for o in args.only)}
    plants = PlantDistribution("realistic").samples(2, args.plants)
    nominal = GraspParams()
    sens = SensorSpec("realistic", "proximal")
    opts = {k: v for k, v in asdict(plants[0].options).items() if k != "friction"}
    rows = []
    for name, routine in routines.items():
        errs: dict[str, list[float]] = {g: [] for g in ("G_theta", "G_I", "G_jaw")}
        designs = []
        for k, plant in enumerate(plants):
            log = run_bench(plant, routine, nominal, seed=k)
            cal = calibrate(log, nominal)
            for g, e in cal.errors_against(plant.params)["gain_errors"].items():
                errs[g].append(abs(e))
            designs.append(cal.params)
        tasks = [
            EpisodeTask(
                ControllerSpec("pid"),
                s,
                args.steps,
                designs[k].to_dict(),
                "sign",
                plants[k].params.to_dict(),
                sens,
                opts,
                k,
                EstimatorSpec("ekf"),
            )
            for k in range(min(args.closed_loop, len(plants)))
            for s in range(args.refs)
        ]
        table = aggregate(run_tasks(tasks, 1, None, None)) if tasks else {}
        row = {
            "routine": name,
            "log_s": round(routine.steps * 1e-3, 3),
            **{f"{g}_err_mean_pct": 100 * float(np.mean(v)) for g, v in errs.items()},
            **{f"{g}_err_max_pct": 100 * float(np.max(v)) for g, v in errs.items()},
        }
        if table:
            row |= {
                "pid_ekf_force_err_mean_pct": table["force_err_mean_pct"]["mean"],
                "pid_ekf_force_err_max_N": table["force_err_max_N"]["mean"],
                "held": f"{table['survived']['count']}/{table['survived']['of']}",
            }
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
