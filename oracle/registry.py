"""Controllers by name, built from a picklable spec (what parallel workers receive).

:data:`CONTROLLERS` is the one registry of controllers (:mod:`model.registry`): the oracles
and baselines live here; a controller from a higher package (the learned policy, the
residual) is named by ``"module:Class"`` entries, imported only when it is built, so this
package never imports the higher one (as Gymnasium's registry does for envs). An entry's
factory is called ``(params, settings)`` (``(params)`` where it has no settings).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from grasp_twin.model.params import GraspParams
from grasp_twin.model.registry import Entry, Registry
from grasp_twin.model.settings import SettingError, parse_value

from .cmaes import CMAESOracle, CMAESSettings
from .fast_cmaes import FastCMAESOracle, FastCMAESSettings
from .harness import Controller, HoldController
from .lqr import LQRIntegral, LQRSettings
from .mpc import GradientMPC, MPCSettings
from .pid import DecoupledPID, PIDSettings
from .qp_mpc import QPMPC, QPMPCSettings

CONTROLLERS = Registry(
    "controller",
    [
        Entry("hold", HoldController, "open loop: the starting equilibrium's holding voltages"),
        Entry("pid", DecoupledPID, "decoupled PID, common mode on the force, differential on the jaw", PIDSettings),
        Entry("lqr", LQRIntegral, "LQR with integral action on the linearised step", LQRSettings),
        Entry(
            "cmaes",
            CMAESOracle,
            "the paper's receding-horizon CMA-ES oracle, pycma; w_dV=0 is the paper's cost",
            CMAESSettings,
        ),
        Entry("cmaes-fast", FastCMAESOracle, "the CMA-ES oracle in NumPy, batched over episodes", FastCMAESSettings),
        Entry("mpc", GradientMPC, "gradient MPC, Gauss-Newton on the exact plant", MPCSettings),
        Entry("mpc-qp", QPMPC, "constrained gradient MPC, a box-constrained QP per iteration", QPMPCSettings),
        Entry(
            "policy",
            "grasp_twin.learning.policy:PolicyController",
            "a learned policy: the shipped one, or policy:PATH an exported folder",
            "grasp_twin.learning.policy:PolicySettings",
        ),
        Entry(
            "residual",
            "grasp_twin.learning.residual_controller:ResidualController",
            "residual:PATH, a trained correction on a classical base controller",
            "grasp_twin.learning.residual_controller:ResidualSettings",
        ),
    ],
)
"""Controller name → entry."""


def oracle_names() -> tuple[str, ...]:
    """The controllers of this package (not learned): what can label data."""
    return CONTROLLERS.names(lambda e: not e.deferred)


def _classes(name: str) -> tuple[type | None, type]:
    """(settings dataclass or None, controller class) of a registered controller, imported if deferred."""
    entry = CONTROLLERS.entry(name)
    return entry.load_settings(), entry.load_factory()  # type: ignore[return-value]


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    """An entry of :data:`CONTROLLERS`."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Overrides of the controller's settings dataclass fields."""

    def __post_init__(self) -> None:
        if self.name not in CONTROLLERS:
            raise ValueError(CONTROLLERS.unknown(self.name))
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


def parse_controller(text: str) -> ControllerSpec:
    """``NAME[:key=value,…]`` → the spec of an oracle of this package with those settings, each value read
    as its field's type (:func:`model.settings.parse_value`) and the record built once (ranges checked);
    a one-line ``ValueError`` naming what was wrong otherwise. A learned controller is not named here:
    its ``policy:PATH`` is a folder, not a setting."""
    name, _, pairs = text.partition(":")
    if name not in oracle_names():
        raise ValueError(f"controller {text!r}: one of {', '.join(oracle_names())}, optionally NAME:key=value,…")
    cls = _classes(name)[0]
    settings: dict[str, Any] = {}
    for item in filter(None, pairs.split(",")):
        key, eq, value = (s.strip() for s in item.partition("="))
        if not eq or cls is None:
            raise ValueError(f"controller {text!r}: settings are key=value pairs of {name}'s settings, got {item!r}")
        try:
            settings[key] = parse_value(cls, key, value)
        except SettingError as exc:
            raise ValueError(f"controller {text!r}: {exc}") from None
    try:
        return ControllerSpec(name, settings)
    except SettingError as exc:
        raise ValueError(f"controller {text!r}: {exc}") from None
