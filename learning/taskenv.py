"""The env an online stage acts in: the env its offline data came from, with the offline run's window.

Fine-tuning a policy in another env than the one its data were recorded in changes its task
under it: a policy trained on proximal signals of randomised realistic plants would be handed
the paper plant's full observation. :class:`TaskEnv` is that env as data — the recorded
``GraspForceEnv`` settings (observation, sensors, plant preset and spread, reward: the
dataset's ``env_config``), the plant (fixed, or None: drawn from each episode's seed when the
settings spread it) and the history window k of the IQL run (0: none; k ≥ 1 wraps the env in
:class:`model.task.wrappers.HistoryObservation`, as the run's windows were built from the data).
The online loops, their selection and their held-out figures all build their envs from it.

``record()`` is what a run's ``run.json`` keeps of it: None for the paper task (the defaults,
no window), so that the runs made before this existed still match their records and resume.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import gymnasium as gym
import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.task.env import EnvConfig, GraspForceEnv
from grasp_twin.model.task.wrappers import HistoryObservation

OPT_IN_REWARD = ("reward_scale", "lambda_dV", "penalty_basis", "penalty_gamma")
"""``EnvConfig``'s reward settings added after v1 (off by default): a record holds them only where set."""


def env_settings(config: dict[str, Any]) -> dict[str, Any]:
    """``GraspForceEnv`` settings from a dataset's recorded ``env_config`` (JSON: the sensors as a
    dict), less ``max_steps``, which an evaluation sets."""
    from grasp_twin.model.realism.sensors import SensorSpec

    known = {f.name for f in fields(EnvConfig)} - {"max_steps"}
    out = {k: v for k, v in config.items() if k in known}
    if isinstance(out.get("sensors"), dict):
        out["sensors"] = SensorSpec(**out["sensors"])
    return out


@dataclass(frozen=True)
class TaskEnv:
    """An online stage's env (module docstring)."""

    settings: dict[str, Any] = field(default_factory=dict)
    """``GraspForceEnv`` settings (``EnvConfig`` fields less ``max_steps``); empty: the defaults, GraspForce-v1."""
    params: GraspParams | None = None
    """The plant of every episode; None: the preset's, or drawn per episode where ``plant_spread`` is set."""
    history: int = 0
    """The policy's window of (observation, previous action) slots [agent steps]; 0: the env's observation."""

    def __post_init__(self) -> None:
        if isinstance(self.history, bool) or not isinstance(self.history, int) or self.history < 0:
            raise ValueError(f"TaskEnv.history must be a window length ≥ 0 [agent steps], got {self.history!r}")
        if "max_steps" in self.settings:
            raise ValueError("TaskEnv.settings exclude max_steps [control steps]: each use sets it")
        EnvConfig(**self.settings)  # every setting checked (and a typo refused) here, not at first use
        if self.params is not None and self.settings.get("plant_spread") is not None:
            raise ValueError("a TaskEnv with a plant spread draws each episode's plant: give params None")

    @staticmethod
    def paper(params: GraspParams | None = None) -> TaskEnv:
        """The paper's task: GraspForce-v1's defaults on ``params`` (default: the paper plant), no window."""
        return TaskEnv({}, params if params is not None else GraspParams())

    @staticmethod
    def of_dataset(description: dict[str, Any], history: int = 0) -> TaskEnv:
        """The env a dataset was recorded in (:func:`learning.datasets.dataset_description`), with a window."""
        settings = env_settings(description["env_config"])
        spread = settings.get("plant_spread") is not None
        params = None if spread else GraspParams(**description["params"]) if "params" in description else GraspParams()
        return TaskEnv(settings, params, history)

    def is_paper(self) -> bool:
        """GraspForce-v1's defaults on the paper plant without a window (what the online stage always ran)."""
        return (
            not self.history and self.params == GraspParams() and replace(EnvConfig(), **self.settings) == EnvConfig()
        )

    def record(self) -> dict[str, Any] | None:
        """What a run's record keeps (JSON); None for the paper task."""
        if self.is_paper():
            return None
        config = asdict(replace(EnvConfig(), **self.settings))
        config.pop("max_steps")
        for name in OPT_IN_REWARD:  # at their defaults, left out: the records made before them still match
            if config[name] == getattr(EnvConfig(), name):
                config.pop(name)
        return json.loads(
            json.dumps(
                {
                    "config": config,
                    "params": None if self.params is None else self.params.to_dict(),
                    "history": self.history,
                }
            )
        )

    def make(self, max_steps: int) -> gym.Env:
        """A fresh env of ``max_steps`` control steps (windowed where ``history`` is set)."""
        env = GraspForceEnv(self.params, **(self.settings | {"max_steps": max_steps}))
        return HistoryObservation(env, self.history) if self.history else env

    def rollout(self, predict: Callable[[np.ndarray], np.ndarray], seeds: Sequence[int], steps: int) -> dict[str, Any]:
        """:func:`learning.online.rollout_policy` in this env."""
        from .online import rollout_policy

        return rollout_policy(predict, self.params, seeds, steps, history=self.history, **self.settings)


__all__ = ["TaskEnv", "env_settings"]


def online_task_env(dataset_id: str, history: int = 0) -> TaskEnv:
    """The env an online stage from an offline run acts in: its dataset's, with the run's window of
    ``history`` steps; the paper's for a dataset that records no env (collected before datasets
    described theirs), refused (DatasetError) for a windowed run, which needs its data's env."""
    from .datasets import DatasetError, dataset_description

    try:
        description = dataset_description(dataset_id)
    except DatasetError as exc:
        if history:
            raise DatasetError(f"{exc}; a windowed run's online stage needs its data's env") from None
        return TaskEnv.paper()
    return TaskEnv.of_dataset(description, history)
