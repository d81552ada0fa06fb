"""The Python API in one script: simulate, evaluate, label states with an oracle, linearise a loop.

    python examples/quickstart.py            # about a minute
    python examples/quickstart.py --quick    # a few seconds (shorter episodes, fewer labels)

It runs the LQR on one reference, evaluates the PID on two held-out references, labels states of the
LQR's episode with the QP MPC (the data a student network would imitate) and linearises the LQR's
loop at a rest. Every figure it prints is measured here, on this machine.
"""

from __future__ import annotations

import argparse

import numpy as np

from grasp_twin import api


def main(quick: bool = False) -> dict:
    steps, labels = (300, 3) if quick else (3000, 20)

    run = api.simulate("lqr", seed=0, steps=steps)
    m = run.episode.metrics()
    print(
        f"lqr, reference 0, {steps} steps: force error {m.force_err_mean_pct:.3g} % of F_ref, "
        f"angle error {m.angle_err_pct:.3g} % of the stroke, grasp held: {m.survived}"
    )

    table = api.evaluate("pid", seeds=[1000, 1001], steps=steps)["table"]
    print(
        f"pid on references 1000, 1001: force error {table['force_err_mean_pct']['mean']:.3g} % (mean), "
        f"{table['force_err_max_N']['worst']:.3g} N (worst max)"
    )

    ref = api.reference(0)
    ks = np.linspace(0, steps - 1, labels).astype(int)
    X = run.episode.X[ks]
    U = np.array([api.label("mpc-qp", x, ref, int(k)) for x, k in zip(X, ks)])
    print(f"mpc-qp labels of {labels} LQR states: mean |u_mpc − u_lqr| = {np.abs(U - run.episode.U[ks]).mean():.3g} V")

    point = api.linearise("lqr", theta=0.1)
    gm = min(g.gain_db for g in point.margins.values())
    print(
        f"lqr loop at θ_ref = 0.1 rad: spectral radius {point.spectral_radius:.4f}, "
        f"smallest gain margin {gm:.3g} dB, flags: {point.flags or 'none'}"
    )
    return {"metrics": m, "table": table, "labels": U, "point": point}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter episodes and fewer labels")
    main(parser.parse_args().quick)
