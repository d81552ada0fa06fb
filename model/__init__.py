"""The grasp digital twin: parameters, the symbolic model, and everything derived from it.

Layout, as the data flows: ``params`` → ``dynamics`` (the one symbolic definition) →
``equilibrium``, ``linearize``, ``kernels``/``build`` (generated code) → ``simulate``
(backends) → ``env`` (Gymnasium; ``history`` stacks its last observations and actions).
``names``, ``reference`` and ``metrics`` are shared by every higher package.
"""

from .dynamics import DT_SUBSTEP, FRICTION_LAWS, SUBSTEPS, T_CONTROL, GraspModel, ModelOptions, coulomb_quanta
from .env import ENV_ID, ENV_V0, EnvConfig, GraspForceEnv, discount, register_envs  # registers GraspForce-v0, -v1
from .episode import Episode, run_open_loop
from .equilibrium import Equilibrium, equilibrium, steady_motion
from .linearize import linearize, modes
from .metrics import EpisodeMetrics, episode_metrics
from .names import INPUTS, OUTPUTS, STATE_NAMES, STATES, TRAJECTORY_COLUMNS
from .params import GraspParams, ParameterError
from .reference import Reference, reference_from_seed, sample_reference
from .simulate import BACKENDS, SimulationDiverged, Simulator, make_simulator

__all__ = [
    "DT_SUBSTEP", "FRICTION_LAWS", "SUBSTEPS", "T_CONTROL", "GraspModel", "ModelOptions", "coulomb_quanta",
    "Episode", "run_open_loop", "ENV_ID", "ENV_V0", "discount", "EnvConfig", "GraspForceEnv", "register_envs",
    "Equilibrium",
    "equilibrium", "steady_motion", "linearize", "modes", "EpisodeMetrics", "episode_metrics", "INPUTS",
    "OUTPUTS", "STATE_NAMES", "STATES", "TRAJECTORY_COLUMNS", "GraspParams", "ParameterError", "Reference",
    "reference_from_seed", "sample_reference", "BACKENDS", "SimulationDiverged", "Simulator",
    "make_simulator",
]
