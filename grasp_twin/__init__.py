"""grasp-twin: a digital twin of a tendon-driven surgical grasper, its oracles and learned controllers.

One import package with the repository's folders as subpackages (``pyproject.toml`` maps
them): ``grasp_twin.model`` (the symbolic model and everything derived from it),
``grasp_twin.oracle`` (controllers and their harness), ``grasp_twin.learning`` (datasets,
IQL, TD3, export), ``grasp_twin.analysis`` (files, figures, benchmarks) and
``grasp_twin.cli`` (the ``grasp`` command). Importing ``grasp_twin`` registers the
Gymnasium environments.
"""

from .model.task.env import register_envs

register_envs()

__all__ = ["register_envs"]
