"""An exported policy as a controller of the closed-loop harness.

It is given the harness's state estimate (never the plant's state), maps it through its
design model's measurement function to the channels the env observes, builds the env's
observation from them with :func:`model.env.observe` (one definition), runs the TorchScript actor on one thread, and returns volts. ``SHIPPED`` is
the policy committed with the repository, used when ``--controller policy`` has no path.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grasp_twin.model.env import observation_mask, observe
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.sensors import IdealSensors
from grasp_twin.oracle.harness import check_state

SHIPPED = Path(__file__).resolve().parent.parent / "policies" / "grasp-td3"


@dataclass(frozen=True)
class PolicySettings:
    path: str = str(SHIPPED)
    """Folder with ``policy.pt`` and ``card.json`` (or the ``policy.pt`` file itself)."""


class PolicyController:
    name = "policy"

    def __init__(self, params: GraspParams, settings: PolicySettings | None = None) -> None:
        import torch

        self.params = params
        self.settings = settings or PolicySettings()
        path = Path(self.settings.path)
        folder = path if path.is_dir() else path.parent
        pt = folder / "policy.pt" if path.is_dir() else path
        if not pt.exists():
            raise FileNotFoundError(f"no TorchScript policy at {pt}")
        card = json.loads((folder / "card.json").read_text()) if (folder / "card.json").exists() else {}
        self.card = card
        torch.set_num_threads(1)
        self._net = torch.jit.load(str(pt)).eval()
        self._torch = torch
        self._mask = observation_mask(card.get("observation", "full"))
        self.reference: Reference | None = None
        self._sensors: IdealSensors | None = None

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        from grasp_twin.model.dynamics import GraspModel

        if self._sensors is None:
            self._sensors = IdealSensors(GraspModel(self.params))
        check_state(self.name, x0)
        self.reference = reference

    def act(self, x: np.ndarray, k: int) -> np.ndarray:
        if self.reference is None or self._sensors is None:
            raise RuntimeError(f"controller {self.name!r}: call reset(reference, x0) before act(x, k)")
        obs, _ = observe(self._sensors.measure(x), k, self.reference, self.params.F_ref, self._mask)
        with self._torch.no_grad():
            return self._net(self._torch.from_numpy(obs[None])).numpy()[0].astype(float)
