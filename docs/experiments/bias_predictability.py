"""How much of the PID's per-plant force bias the plant's parameters, and the proximal signals, could tell.

The uncalibrated PID through the adaptive filter holds each randomised plant off F_ref by a bias of that
plant. A learned correction of its setpoint can remove only what it can predict from what it sees. This
regresses each episode's bias, across plants, on three sets of inputs, fitted on one set of plants and
scored on others:

* every randomised parameter's log-factor (what full knowledge of the plant would tell);
* the same without r_p and r_tip (at most what any signal of the motor side could tell: neither is seen);
* summary features of the episode's proximal signals over the same window: the means and standard
  deviations of the motor angles (relative to the nominal rest), currents and voltages, the filter's
  state and force estimate, and the reference's mean angle (the true motor-side states stand in for
  their measurements, so this is optimistic).

Episodes: ``--train`` plants of plant seed 10 and ``--test`` plants of seed 11 at ``--spread`` (the goal
setting's quarter), realistic proximal sensors, one reference each (seed 3000 + k), an offset start
(S = 0.1), ``--steps`` control steps; the bias is the mean of (F_g − F_ref)/F_ref over the second half.
Models: ridge regression (alpha by cross-validation on the training plants) and gradient-boosted trees
(scikit-learn). Scores on the test plants: R² and the mean |bias − prediction| against the mean |bias|.

    .venv/bin/python docs/experiments/bias_predictability.py [--train 300] [--test 120] [--dither] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np


def episode_row(task, plant, nominal_rest, randomised) -> dict:
    from grasp_twin.oracle.evaluate import run_episode

    res = run_episode(task)
    ep = res.episode
    n = ep.steps
    w = slice(n // 2 + 1, n + 1)  # the second half's states (k = N/2 + 1 … N)
    F_ref = ep.F_ref
    bias = float(np.mean(ep.F_g[w] - F_ref) / F_ref)
    feats: dict[str, float] = {"theta_ref": float(np.mean(ep.theta_ref[w]))}
    for name in ("theta_m1", "theta_m2", "I_1", "I_2"):
        x = ep.state(name)[w] - nominal_rest[name]
        feats[f"{name}_mean"], feats[f"{name}_std"] = float(np.mean(x)), float(np.std(x))
    U = ep.U[n // 2 :]
    for i in range(2):
        feats[f"V_{i + 1}_mean"], feats[f"V_{i + 1}_std"] = float(np.mean(U[:, i])), float(np.std(U[:, i]))
    if res.X_hat is not None:
        for j, name in enumerate(res.estimate_names):
            feats[f"{name}_hat"] = float(np.mean(res.X_hat[w, j]))
    if res.F_g_hat is not None:
        feats["F_g_hat"] = float(np.mean(res.F_g_hat[w]) - F_ref)
    params = {  # the log-factor of each randomised field (a field around 0, an asymmetry: its value)
        f"ln_{k}": math.log(getattr(plant.params, k) / v) if v else getattr(plant.params, k)
        for k, v in randomised.items()
    }
    return {"bias": bias, "survived": bool(ep.survived), "features": feats, "params": params}


def run(seed: int, count: int, args, spec, estimator, sensors, design, dist) -> list[dict]:
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.model.symbolic.equilibrium import equilibrium
    from grasp_twin.model.task.start import drawn_start_force
    from grasp_twin.oracle.evaluate import EpisodeTask

    nominal = dist.nominal
    opts = {k: v for k, v in asdict(nominal.options).items() if k != "friction"}
    randomised = {k: getattr(nominal.params, k) for k in dist.spreads()}
    rows = []
    for k in range(count):
        plant = dist.plant(seed, k)
        ref_seed = 3000 + k
        rest = equilibrium(design, theta_g=float(reference_from_seed(ref_seed)(0.0)), options=nominal.options)
        nominal_rest = {name: getattr(rest, name) for name in ("theta_m1", "theta_m2", "I_1", "I_2")}
        F0 = drawn_start_force(plant.params.F_ref, 0.1, ref_seed, k)
        task = EpisodeTask(
            spec,
            ref_seed,
            args.steps,
            design.to_dict(),
            "sign",
            plant.params.to_dict(),
            sensors,
            opts,
            k,
            estimator,
            F0,
        )
        rows.append(episode_row(task, plant, nominal_rest, randomised))
    return rows


def score(train: list[dict], test: list[dict], key: str, drop: tuple[str, ...] = ()) -> dict:
    from sklearn.ensemble import GradientBoostingRegressor
    from sklearn.linear_model import RidgeCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    names = [n for n in train[0][key] if n not in drop]
    X = np.array([[r[key][n] for n in names] for r in train])
    Xt = np.array([[r[key][n] for n in names] for r in test])
    y, yt = np.array([r["bias"] for r in train]), np.array([r["bias"] for r in test])
    out = {"inputs": len(names), "test_mean_abs_bias_pct": 100 * float(np.mean(np.abs(yt)))}
    models = {
        "ridge": make_pipeline(StandardScaler(), RidgeCV(alphas=np.logspace(-4, 4, 33))),
        "trees": GradientBoostingRegressor(
            n_estimators=300, max_depth=3, learning_rate=0.05, subsample=0.8, random_state=0
        ),
    }
    for name, model in models.items():
        model.fit(X, y)
        r = yt - model.predict(Xt)
        out[name] = {
            "r2": float(1 - np.sum(r**2) / np.sum((yt - yt.mean()) ** 2)),
            "test_mean_abs_residual_pct": 100 * float(np.mean(np.abs(r))),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", type=int, default=300)
    ap.add_argument("--test", type=int, default=120)
    ap.add_argument("--spread", type=float, default=0.25)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--dither", action="store_true", help="The PID with the ±0.25 N, 41.7 Hz setpoint dither.")
    ap.add_argument("--rows", type=Path, help="Reuse (or write) the episodes' rows here.")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.realism.randomize import PlantDistribution
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.oracle.registry import ControllerSpec

    dist = PlantDistribution("realistic", args.spread)
    design = dist.nominal.params
    settings = {"dither_force": 0.25, "dither_half_period": 12} if args.dither else {}
    spec = ControllerSpec("pid", settings)
    estimator = EstimatorSpec("ekf-adaptive", scale_weight=0.74, structure="realistic")
    sensors = SensorSpec("realistic", "proximal")
    if args.rows is not None and args.rows.exists():
        data = json.loads(args.rows.read_text())
    else:
        data = {
            "train": run(10, args.train, args, spec, estimator, sensors, design, dist),
            "test": run(11, args.test, args, spec, estimator, sensors, design, dist),
        }
        if args.rows is not None:
            args.rows.write_text(json.dumps(data))
    train = [r for r in data["train"] if r["survived"]]
    test = [r for r in data["test"] if r["survived"]]
    report = {
        "episodes": {"train": len(data["train"]), "test": len(data["test"]), "held": len(train) + len(test)},
        "every parameter": score(train, test, "params"),
        "every parameter but r_p, r_tip": score(train, test, "params", ("ln_r_p", "ln_r_tip")),
        "r_p, r_tip alone": score(
            train, test, "params", tuple(n for n in train[0]["params"] if n not in ("ln_r_p", "ln_r_tip"))
        ),
        "proximal features": score(train, test, "features"),
    }
    print(json.dumps(report, indent=2))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
