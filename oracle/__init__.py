"""Controllers that solve the force-and-motion task on the twin, and the harness they share.

``harness`` (closed loop, timing) → controllers: ``cmaes`` (the paper's receding-horizon
CMA-ES oracle), ``mpc`` (gradient MPC), ``pid`` (decoupled common/differential PID) and
``lqr`` (LQR with integral action) → ``registry`` (by name) → ``evaluate`` (many
references, local cores or Ray) → ``sweeps`` (Pareto front, horizon); ``stability`` (the
closed loop linearised: eigenvalues and the modal loops' margins).
"""

from .cmaes import CMAESOracle, CMAESSettings
from .evaluate import evaluate
from .harness import ClosedLoopResult, Controller, HoldController, run_closed_loop
from .lqr import LQRIntegral, LQRSettings
from .mpc import GradientMPC, MPCSettings
from .pid import DecoupledPID, PIDSettings
from .registry import CONTROLLERS, ControllerSpec, make_controller

__all__ = [
    "CONTROLLERS",
    "CMAESOracle",
    "CMAESSettings",
    "ClosedLoopResult",
    "Controller",
    "ControllerSpec",
    "DecoupledPID",
    "GradientMPC",
    "HoldController",
    "LQRIntegral",
    "LQRSettings",
    "MPCSettings",
    "PIDSettings",
    "evaluate",
    "make_controller",
    "run_closed_loop",
]
