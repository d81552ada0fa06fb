"""The grasp digital twin: parameters, the symbolic model, and everything derived from it.

Subpackages, as the data flows:

* ``symbolic``: the one symbolic definition (``dynamics``) and what is derived from it:
  the plant's coefficient vector, equilibria, linearisation, the C emitter and standalone code;
* ``sim``: the generated kernels and their verified builds, the simulator backends, open-loop
  episodes and streamed trajectories;
* ``realism``: the true plant (plants, presets, randomised plants, hysteresis) and its sensors;
* ``estimation``: the EKF, the stiffness-adaptive EKF, identification;
* ``task``: one control step of the closed loop (``loop``), the Gymnasium environment, its
  wrappers and history windows, the episode metrics.

At the root, what every layer shares: ``params``, ``names``, ``settings``, ``reference``,
``registry``, ``atomic`` files, ``manifest`` (run folders) and the ``parallel`` map.
"""

from .names import INPUTS, OUTPUTS, STATE_NAMES, STATES, TRAJECTORY_COLUMNS
from .params import GraspParams, ParameterError
from .reference import Reference, reference_from_seed, sample_reference
from .sim.episode import Episode, run_open_loop
from .sim.simulate import BACKENDS, SimulationDiverged, Simulator, make_simulator
from .symbolic.dynamics import DT_SUBSTEP, FRICTION_LAWS, SUBSTEPS, T_CONTROL, GraspModel, ModelOptions, coulomb_quanta
from .symbolic.equilibrium import Equilibrium, equilibrium, steady_motion
from .symbolic.linearize import linearize, modes
from .task.env import ENV_ID, ENV_V0, EnvConfig, GraspForceEnv, discount, register_envs  # registers GraspForce-v0, -v1
from .task.metrics import EpisodeMetrics, episode_metrics

__all__ = [
    "BACKENDS",
    "DT_SUBSTEP",
    "ENV_ID",
    "ENV_V0",
    "FRICTION_LAWS",
    "INPUTS",
    "OUTPUTS",
    "STATES",
    "STATE_NAMES",
    "SUBSTEPS",
    "TRAJECTORY_COLUMNS",
    "T_CONTROL",
    "EnvConfig",
    "Episode",
    "EpisodeMetrics",
    "Equilibrium",
    "GraspForceEnv",
    "GraspModel",
    "GraspParams",
    "ModelOptions",
    "ParameterError",
    "Reference",
    "SimulationDiverged",
    "Simulator",
    "coulomb_quanta",
    "discount",
    "episode_metrics",
    "equilibrium",
    "linearize",
    "make_simulator",
    "modes",
    "reference_from_seed",
    "register_envs",
    "run_open_loop",
    "sample_reference",
    "steady_motion",
]
