"""The critic's time scale: how well IQL's Q matches the data's discounted return after U updates.

Data: the PID controller's episodes in GraspForce-v1 (deterministic, one action per state,
so IQL's expectile value is the behaviour's value and the Monte-Carlo return G_t is the
exact target). Arms: the discount horizon τ_γ [s] (γ = exp(−1 ms/τ_γ) per transition) and
n-step targets. A fixed γ = 0.99 PER STEP at action_repeat 5 is τ_γ ≈ 0.5 s: that arm shows
what choosing γ per step instead of per unit time silently changes. Metric, on held-out
episodes and on two training episodes (the fit itself, without generalisation):
RMSE(Q(s_t, a_t) − G_t) / std(G_t) and the correlation of Q with G, over the steps whose
return is complete to within e^{-5} (t ≤ T − 5·τ_γ).

    .venv/bin/python docs/experiments/timescale.py [--updates 2500] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--updates", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import d3rlpy
    import torch

    from grasp_twin.learning.collect import CollectConfig, collect_episodes, load_episodes
    from grasp_twin.learning.offline import IQLSettings, make_iql, make_mdp, quiet_d3rlpy, to_mdp_arrays

    torch.set_num_threads(1)
    quiet_d3rlpy()
    cfg = CollectConfig(oracle="pid", episodes=args.episodes, max_steps=args.steps)
    with tempfile.TemporaryDirectory() as work:
        collect_episodes(cfg, Path(work))
        episodes = load_episodes(Path(work), cfg.seeds)
    train, test = episodes[:-2], episodes[-2:]
    arrays = to_mdp_arrays(train)
    checkpoints = sorted({args.updates // 5, args.updates // 2, args.updates})
    rows = []

    def score(algo, eps, g, tau):
        q, G = [], []
        for ep in eps:
            r = ep["rewards"]
            ret = np.zeros(len(r) + 1)
            for t in range(len(r) - 1, -1, -1):
                ret[t] = r[t] + g * ret[t + 1]
            keep = len(r) - int(5 * tau / 1e-3)
            q.append(algo.predict_value(ep["observations"][:keep], ep["actions"][:keep]))
            G.append(ret[:keep])
        q, G = np.concatenate(q), np.concatenate(G)
        return {
            "rel_rmse": round(float(np.sqrt(np.mean((q - G) ** 2)) / G.std()), 3),
            "corr": round(float(np.corrcoef(q, G)[0, 1]), 3),
        }

    for tau, n in ((0.1, 1), (0.1, 5), (0.5, 1)):
        s = IQLSettings(discount_horizon=tau, n_steps=n, updates=args.updates)
        g = s.gamma
        mdp = make_mdp(arrays, n, g)
        d3rlpy.seed(0)
        algo = make_iql(s, arrays["observations"], 24.0)
        algo.build_with_dataset(mdp)
        t0, errs = time.perf_counter(), {}
        for u in range(1, args.updates + 1):
            algo.update(mdp.sample_transition_batch(s.batch_size))
            if u in checkpoints:
                errs[u] = {"held_out": score(algo, test, g, tau), "train": score(algo, train[:2], g, tau)}
        wall = time.perf_counter() - t0
        row = {"horizon_s": tau, "n_steps": n, "gamma": round(g, 6), "scores": errs, "wall_s": round(wall, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
