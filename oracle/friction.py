"""The friction laws a plant can be simulated with.

``model.symbolic.dynamics`` also defines ``"tanh"``, a smoothed Coulomb law for derivatives only
(the gradient MPC's sensitivity model): its stiffness τ_c/(ε·J) makes the 2 µs explicit
Euler plant unstable, so the simulators refuse it and so does every setting that names the
law of a simulated plant.
"""

from __future__ import annotations

from typing import Literal, get_args

SimulableFriction = Literal["sign", "stick-slip", "viscous"]
SIMULABLE_FRICTION: tuple[str, ...] = get_args(SimulableFriction)

__all__ = ["SIMULABLE_FRICTION", "SimulableFriction"]
