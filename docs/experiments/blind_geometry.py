"""A controller that knows everything but the force path's geometry, in closed loop at the full spread.

The privileged PID of the sensing student's teacher (designed on the drawn plant's own parameters, reading
its true state), except that its r_tip is set so that its r_p/r_tip is the nominal ratio over τ: it holds
the true distal tensions that make τ·F_ref on the nominal geometry, so the plant's force is G·τ·F_ref
(``grasp_twin.model.realism.force_path``; G = (r_p/r_tip)/(r_p/r_tip)_nominal). r_tip enters no equation
of motion, so nothing else of its design changes. Run at τ = 1 and at the distribution's τ* on the goal
plants (plant seed 0 at the full spread × ``--refs`` held-out references), and at τ* on ``--plants``
more plants of ``--plant-seed`` × one reference, where the share lost should be the closed form's.

    .venv/bin/python docs/experiments/blind_geometry.py [--refs 20] [--plants 60] [--plant-seed 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--refs", type=int, default=20)
    ap.add_argument("--plants", type=int, default=60)
    ap.add_argument("--plant-seed", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from grasp_twin.model.realism.force_path import blind_design, force_path_floor, geometry_factor, holding_window
    from grasp_twin.model.realism.randomize import PlantDistribution
    from grasp_twin.model.task.loop import FORCE_BAND
    from grasp_twin.oracle.evaluate import EpisodeTask, run_tasks
    from grasp_twin.oracle.registry import ControllerSpec

    dist = PlantDistribution("realistic", 1.0)
    nominal = dist.nominal.params
    floor = force_path_floor(dist, nominal.F_ref, FORCE_BAND)
    opts = {k: v for k, v in asdict(dist.nominal.options).items() if k != "friction"}
    print(json.dumps({"closed_form": floor.describe()}), flush=True)

    def tasks(plants, seeds, tau: float) -> list:
        out = []
        for k, plant in plants:
            p = plant.params
            blind = blind_design(p, nominal, tau)  # r_p/r_tip = nominal's / τ
            for s in seeds:
                out.append(
                    EpisodeTask(
                        ControllerSpec("pid"),
                        s,
                        args.steps,
                        blind.to_dict(),
                        "sign",
                        p.to_dict(),
                        plant_options=opts,
                        plant=k,
                    )
                )
        return out

    def run(name: str, plants, seeds, tau: float) -> dict:
        results = run_tasks(tasks(plants, seeds, tau), args.workers, None, None)
        per_plant: dict[int, list] = {}
        for r in results:
            per_plant.setdefault(r["plant"], []).append(r)
        rows = []
        for k, plant in plants:
            m = per_plant[k]
            G = geometry_factor(plant.params, nominal)
            lo, hi = holding_window(G, floor.band)
            rows.append(
                {
                    "plant": k,
                    "G": G,
                    "window": [lo, hi],
                    "tau_holds": bool(lo <= tau <= hi),
                    "held": sum(bool(x["survived"]) for x in m),
                    "of": len(m),
                    "force_err_mean_pct": float(np.mean([x["force_err_mean_pct"] for x in m])),
                }
            )
        held = sum(r["held"] for r in rows)
        out = {
            "run": name,
            "tau": tau,
            "held": held,
            "of": sum(r["of"] for r in rows),
            "predicted_lost_plants": sum(not r["tau_holds"] for r in rows),
            "plants": rows,
        }
        print(json.dumps(out), flush=True)
        return out

    goal = list(enumerate(dist.samples(0, 5)))
    refs = range(1000, 1000 + args.refs)
    report = [run("goal plants, τ = 1", goal, refs, 1.0), run("goal plants, τ*", goal, refs, floor.best_scale)]
    if args.plants:
        more = list(enumerate(dist.samples(args.plant_seed, args.plants)))
        report.append(run(f"{args.plants} plants of seed {args.plant_seed}, τ*", more, [1000], floor.best_scale))
    if args.json:
        args.json.write_text(json.dumps({"closed_form": floor.describe(), "runs": report}, indent=2))


if __name__ == "__main__":
    main()
