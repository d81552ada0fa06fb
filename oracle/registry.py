"""Controllers by name, built from a picklable spec (what parallel workers receive).

The oracles and baselines live here; a controller from a higher package (the learned
policy) is named by a ``"module:Class"`` entry point, imported only when it is built, so
this package never imports the higher one (as Gymnasium's registry does for envs).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from typing import Any

from grasp_twin.model.params import GraspParams

from .cmaes import CMAESOracle, CMAESSettings
from .fast_cmaes import FastCMAESOracle, FastCMAESSettings
from .harness import Controller, HoldController
from .lqr import LQRIntegral, LQRSettings
from .mpc import GradientMPC, MPCSettings
from .pid import DecoupledPID, PIDSettings
from .qp_mpc import QPMPC, QPMPCSettings

CONTROLLERS: dict[str, tuple[type | None, type]] = {
    "hold": (None, HoldController),
    "pid": (PIDSettings, DecoupledPID),
    "lqr": (LQRSettings, LQRIntegral),
    "cmaes": (CMAESSettings, CMAESOracle),
    "cmaes-fast": (FastCMAESSettings, FastCMAESOracle),
    "mpc": (MPCSettings, GradientMPC),
    "mpc-qp": (QPMPCSettings, QPMPC),
}
ENTRY_POINTS: dict[str, tuple[str, str]] = {
    "policy": ("grasp_twin.learning.policy:PolicySettings", "grasp_twin.learning.policy:PolicyController"),
    "residual": ("grasp_twin.learning.residual_controller:ResidualSettings",
                 "grasp_twin.learning.residual_controller:ResidualController"),
}


def _load(ref: str) -> type:
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


def _classes(name: str) -> tuple[type | None, type]:
    if name in CONTROLLERS:
        return CONTROLLERS[name]
    settings_ref, cls_ref = ENTRY_POINTS[name]
    return _load(settings_ref), _load(cls_ref)


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    """One of CONTROLLERS."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Overrides of the controller's settings dataclass fields."""

    def __post_init__(self) -> None:
        if self.name not in CONTROLLERS and self.name not in ENTRY_POINTS:
            raise ValueError(f"unknown controller {self.name!r}; choose one of "
                             f"{', '.join([*CONTROLLERS, *ENTRY_POINTS])}")
        cls = _classes(self.name)[0]
        known = {f.name for f in dataclasses.fields(cls)} if cls else set()
        unknown = set(self.settings) - known
        if unknown:
            raise ValueError(f"{self.name}: unknown setting(s) {sorted(unknown)}; known: {sorted(known)}")
        if cls:
            cls(**self.settings)  # types, ranges, and a policy's files: refused before any episode runs


def make_controller(spec: ControllerSpec, params: GraspParams, friction: str = "sign") -> Controller:
    """Build the controller; planners that carry a model plan with the plant's friction law."""
    settings_cls, cls = _classes(spec.name)
    if settings_cls is None:
        return cls(params)
    overrides = dict(spec.settings)
    if "friction" in {f.name for f in dataclasses.fields(settings_cls)}:
        overrides.setdefault("friction", friction)
    return cls(params, settings_cls(**overrides))
