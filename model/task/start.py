"""An episode's start: the plant at rest holding a force drawn apart from the plant.

Every episode starts at the static equilibrium of its plant at θ_g = θ_ref(0). Holding F_ref exactly
there tells a controller with memory where F_ref lies on that plant (its motor angles and currents at
t = 0), and one that holds what it starts with then holds the force whatever the plant's force path. A
start holding F_ref·(1 + ε), ε ~ U(−s, s) drawn apart from the plant, takes that away: holding the
start is then off by |ε| (s/2 on average). The harness draws ε per (reference, plant) from a stream of
its own (:func:`drawn_start_force`); the env from its generator (``EnvConfig.start_spread``).
"""

from __future__ import annotations

import numpy as np

START_SPREAD_MAX = 0.15
"""The largest start spread s [–]: a start 15 % off F_ref stays inside the 2.5 N band of the paper's
F_ref with room for the first transient."""


def drawn_start_force(F_ref: float, spread: float, reference_seed: int, plant: int | None = None) -> float | None:
    """The force an episode's plant starts holding at rest [N]: F_ref·(1 + ε), ε ~ U(−s, s) with s =
    ``spread`` [–], drawn from ``default_rng([reference_seed, plant index (0 for none), 0x57A27])``, a
    stream of its own; None for s = 0 (the plant's F_ref exactly, every episode's start before this).

    Why: an episode that starts at the true plant's rest holding F_ref exactly tells a controller
    with memory where F_ref lies on that plant (its motor angles and currents at t = 0); one that
    holds what it starts with then holds the force whatever the plant's force path. A start drawn
    apart from the plant takes that away: holding the start is then off by |ε| (s/2 on average)."""
    if isinstance(spread, bool) or not isinstance(spread, (int, float)) or not 0.0 <= spread <= START_SPREAD_MAX:
        raise ValueError(f"the start spread must be in [0, {START_SPREAD_MAX}] [–], got {spread!r}")
    if spread == 0.0:
        return None
    eps = np.random.default_rng([int(reference_seed), 0 if plant is None else int(plant), 0x57A27]).uniform(-1, 1)
    return float(F_ref * (1.0 + spread * eps))


__all__ = ["START_SPREAD_MAX", "drawn_start_force"]
