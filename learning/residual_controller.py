"""The residual as a controller of the closed-loop harness, and its linear law.

:class:`ResidualController` (registered as ``residual``, ``--controller residual:PATH``) runs the
loop of :class:`learning.residual.ResidualEnv` in the harness: the base controller on the
harness's estimate, the sensors' measurement (it declares ``wants_measurement``; never the
plant's state), and the correction network of a residual folder (:func:`learning.residual.load_residual`).
It refuses to run on another estimator than its card's (``check_estimator``, asked by the harness
before the first step) unless ``ResidualSettings.any_estimator``. ``linear_law`` is its law at a
rest of the loop for :mod:`oracle.stability`: through the base's voltages (the voltage target) or
through the base's force setpoint (:func:`setpoint_gains`, the force target).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import Measurement
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import validate
from grasp_twin.model.task.env import ObservationVariant, observation_mask, observe
from grasp_twin.model.task.history import Window
from grasp_twin.oracle.harness import NotReset, check_state
from grasp_twin.oracle.registry import ControllerSpec, make_controller

from .residual import (
    ResidualConfig,
    ResidualError,
    base_at_setpoints,
    load_residual,
    residual_labels,
    residual_observation,
)


def estimator_text(spec: EstimatorSpec) -> str:
    """``spec`` as ``--estimator NAME[:key=value,…]`` (the settings that differ from the defaults)."""
    default = EstimatorSpec(spec.name)
    pairs = [
        f"{f.name}={getattr(spec, f.name)}"
        for f in fields(EstimatorSpec)
        if f.name != "name" and getattr(spec, f.name) != getattr(default, f.name)
    ]
    return spec.name + (":" + ",".join(pairs) if pairs else "")


def estimator_difference(spec: EstimatorSpec, estimator, design_model) -> list[str]:
    """How the built ``estimator`` (``EstimatorSpec.build``'s, for ``design_model``) differs from ``spec``:
    its name, then each of spec's settings that the estimator uses (empty: the same estimator)."""
    want = "measured-state" if spec.name == "measured" else spec.name
    name = getattr(estimator, "name", type(estimator).__name__)
    if name != want:
        return [f"name {name!r}, trained {want!r}"]
    settings = getattr(estimator, "settings", {})
    skip = {"name", "structure"} | ({"prediction"} if spec.name == "ekf-adaptive" else set())
    out = [
        f"{f.name} {settings[f.name]!r}, trained {getattr(spec, f.name)!r}"
        for f in fields(EstimatorSpec)
        if f.name not in skip and f.name in settings and settings[f.name] != getattr(spec, f.name)
    ]
    if spec.name == "ekf-adaptive" and "filter_options" in settings:
        trained = spec.filter_model(design_model).options.key()
        if json.loads(json.dumps(settings["filter_options"])) != json.loads(json.dumps(trained)):
            out.append(
                f"the filter's structure {settings['filter_options']!r}, trained {trained!r} "
                f"(structure {spec.structure!r})"
            )
    return out


@lru_cache(maxsize=8)
def _checked(path: str, stamp: tuple) -> None:
    load_residual(path)


@dataclass(frozen=True)
class ResidualSettings:
    path: str = ""
    """Folder with the residual's ``policy.safetensors`` and ``card.json`` (``--controller residual:PATH``)."""
    any_estimator: bool = False
    """Run on an estimator other than the one the card was trained with, or on another design (calibrated or
    not), for a robustness study; by default the harness refuses the first
    (:meth:`ResidualController.check_estimator`) and the command line the second (``check_calibration``)."""

    def __post_init__(self) -> None:
        validate(self)
        if not self.path:
            raise ResidualError(
                "the residual controller needs a trained correction: residual:PATH, a folder with "
                "policy.safetensors and card.json (grasp train residual writes one)"
            )
        folder = Path(self.path)
        stamp = tuple(
            (f.stat().st_mtime_ns, f.stat().st_size) if f.exists() else None
            for f in (folder / "policy.safetensors", folder / "card.json")
        )
        _checked(self.path, stamp)  # once per file version: settings are built in every worker


class ResidualDesignError(ResidualError):
    """A residual run on another design than its training's (calibrated or not): ``check_calibration``."""


class ResidualController:
    """The base controller on the harness's estimate plus the bounded correction (module docstring)."""

    name = "residual"
    wants_measurement = True

    def __init__(self, params: GraspParams, settings: ResidualSettings | None = None) -> None:
        import torch

        if settings is None:
            raise ResidualError("the residual controller needs ResidualSettings(path=…)")
        loaded = load_residual(settings.path)
        net = loaded.net

        def policy(o: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return net(torch.from_numpy(o[None])).numpy()[0]

        self._build(params, settings, loaded.card, loaded.config, loaded.variant, policy, net)

    @classmethod
    def of_policy(
        cls,
        params: GraspParams,
        policy: Callable[[np.ndarray], np.ndarray],
        config: ResidualConfig,
        variant: ObservationVariant,
    ) -> ResidualController:
        """The residual of ``policy`` in memory (one residual observation o → π(o) ∈ [−1, 1]^n, the
        learner's env's action), no folder or card: a training run's live actor, for its selection
        episodes. It has no linear law (no network to differentiate)."""
        self = cls.__new__(cls)
        self._build(params, None, {}, config, variant, policy, None)
        return self

    def _build(
        self,
        params: GraspParams,
        settings: ResidualSettings | None,
        card: dict,
        config: ResidualConfig,
        variant: ObservationVariant,
        policy: Callable[[np.ndarray], np.ndarray],
        net,
    ) -> None:
        import torch

        self.params = params
        self.settings = settings
        self.card, self.config = card, config
        self.base = make_controller(ControllerSpec(config.base), params)
        self._policy, self._net, self._torch = policy, net, torch
        self._mask = observation_mask(variant)
        n_o = len(residual_labels(variant, self.config.include_estimate, self.config.include_base))
        n_a = self.config.action_size
        self._window = Window(self.config.history, n_o, n_a) if self.config.history else None
        self.reference: Reference | None = None
        self.last_correction = np.zeros(n_a)
        """The correction of the latest step: volts per motor [V], or the force setpoint's [N]."""
        self._a = np.zeros(n_a)  # the latest normalised correction, the window's action entry
        self._started = False

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        x0 = check_state(self.name, x0)
        self.base.reset(reference, x0)
        self.reference = reference
        self.last_correction = np.zeros(self.config.action_size)
        self._a = np.zeros(self.config.action_size)
        self._started = False

    @property
    def trained_estimator(self) -> EstimatorSpec | None:
        """The estimator of the card's training (``training.estimator``); None for a card without one."""
        spec = self.card.get("training", {}).get("estimator") if isinstance(self.card.get("training"), dict) else None
        return EstimatorSpec(**spec) if isinstance(spec, dict) else None

    @property
    def trained_calibrated(self) -> bool:
        """Whether the card's training designed each episode's base on the plant's bench calibration
        (``training.settings.calibrate``); False for a card without it."""
        training = self.card.get("training")
        settings = training.get("settings") if isinstance(training, dict) else None
        return bool(settings.get("calibrate", False)) if isinstance(settings, dict) else False

    def check_calibration(self, calibrated: bool) -> None:
        """Refuse (:class:`ResidualDesignError`) a design other than the training's, unless ``any_estimator``: a
        residual trained on calibrated instruments run on the nominal design, or the reverse (the correction
        was learnt on the errors of that design's estimate)."""
        if self.settings is None or self.settings.any_estimator or calibrated == self.trained_calibrated:
            return
        how = "each instrument's bench calibration" if self.trained_calibrated else "the nominal design"
        raise ResidualDesignError(
            f"the residual {self.settings.path} was trained with its base designed on {how}; "
            f"{'give --calibrate' if self.trained_calibrated else 'drop --calibrate'}, or any_estimator=true to "
            "run it anyway"
        )

    def check_estimator(self, estimator) -> None:
        """Refuse (:class:`ResidualError`) a built estimator other than the card's, unless ``any_estimator``:
        the correction was learnt on that estimate's own errors (x̂ and u_base are its inputs; a force
        setpoint offset makes up for that estimate's force bias), so on another it is another, untested
        controller. The harness calls it before the first step."""
        trained = self.trained_estimator
        if trained is None or self.settings is None or self.settings.any_estimator:
            return
        diff = estimator_difference(trained, estimator, Plant(self.params).model())
        if diff:
            raise ResidualError(
                f"the residual {self.settings.path} was trained on the estimator {trained.name!r} "
                f"and is run on another ({'; '.join(diff)}); give the card's estimator "
                f"(--estimator {estimator_text(trained)}), or any_estimator=true to run it anyway"
            )

    def act(self, x: np.ndarray, k: int, y: Measurement | None = None) -> np.ndarray:
        if self.reference is None:
            raise NotReset(self.name)
        if not isinstance(y, Measurement):
            raise TypeError(
                f"controller {self.name!r} reads the measurement: call act(x, k, y) with the sensors' "
                f"Measurement y (it has wants_measurement = True), got {type(y).__name__}"
            )
        c = self.config
        force, new = c.setpoint, k % c.action_repeat == 0
        # the base's voltage: what the correction adds to, or (force target) the observation's u_base at F_ref with
        # the integrators held, needed only when a new setpoint is chosen
        u_base = np.asarray(self.base.act(x, k, advance=not force), dtype=float) if new or not force else None
        if new:  # a new correction at each agent step, held in between (as in ResidualEnv)
            obs, _ = observe(y, k, self.reference, self.params.F_ref, self._mask)
            o = residual_observation(obs, x, u_base, c.include_estimate, c.include_base)
            if self._window is not None:
                o = self._window.push(o, self._a) if self._started else self._window.reset(o)
            self._started = True
            pi = np.asarray(self._policy(o), dtype=float)
            self._a = np.clip(pi, -1.0, 1.0)
            self.last_correction = c.bound * self._a
        vmax = self.params.V_max
        if force:
            return np.clip(base_at_setpoints(self.base, x, k, c, self.last_correction, self.params.F_ref), -vmax, vmax)
        return np.clip(u_base + self.last_correction, -vmax, vmax)

    def linear_law(self, theta: float, x_op: np.ndarray, y_op: np.ndarray, u_op: np.ndarray, channels: tuple[str, ...]):
        """The linear law at a rest of the loop (``oracle.stability``): the base's law plus the
        correction's slopes, u = u_b + ΔV·π(o), o = [obs(y), x̂, u_b], so with J = ∂π/∂o =
        [J_y | J_x | J_u] (autograd, float64) and u_b = C·z + D·x̂ the loop sees
        C' = C + ΔV·J_u·C, D' = D + ΔV·(J_x + J_u·D) and the measurement through Dy = ΔV·J_y·∂obs/∂y.
        At the rest the base's integrator holds u_op: u_b solves u_b + ΔV·π(o(u_b)) = u_op.
        A window (``history``) or a held correction (``action_repeat`` > 1) has no such law yet.

        The force target (:meth:`_force_law`) enters through the base's setpoint instead."""
        from grasp_twin.oracle.stability import controller_law

        c = self.config
        if self._net is None:
            raise TypeError(f"controller {self.name!r}: no linear law for a policy in memory (of_policy)")
        if c.history or c.action_repeat != 1:
            raise TypeError(
                f"controller {self.name!r}: no linear law for a residual with a window (history "
                f"{c.history}) or a held correction (action_repeat {c.action_repeat})"
            )
        base = controller_law(self.base, theta, x_op)
        if c.target == "setpoints":
            raise TypeError(f"controller {self.name!r}: no linear law for the setpoints target yet (force only)")
        if c.target == "force":
            return self._force_law(base, theta, x_op, y_op, u_op, channels)
        from grasp_twin.oracle.stability import Linear

        J_y, O_y, J_x, J_u = self._slopes(
            theta, x_op, y_op, channels, lambda pi: np.asarray(u_op, dtype=float) - c.delta_v_max * pi
        )
        D = base.D + (J_x if J_x is not None else 0.0) + J_u @ base.D
        return Linear(base.A, base.B, base.C + J_u @ base.C, D, Dy=J_y @ O_y)

    def _slopes(self, theta: float, x_op: np.ndarray, y_op: np.ndarray, channels: tuple[str, ...], u_b_of):
        """The correction's slopes ∂(bound·π)/∂o at the rest, split as [J_y | J_x | J_u] (J_x None without x̂,
        J_u zero without u_b), and ∂obs/∂y; ``u_b_of(π)`` is the base's voltage in o at the rest given π there
        (iterated to its fixed point: a contraction while bound·|∂π/∂u_b| is small)."""
        from .policy import float64_copy, network_jacobian, observation_slopes, rest_observation

        c = self.config
        y_op = np.asarray(y_op, dtype=float)
        obs_of = rest_observation(self._mask, self.params.F_ref, theta, channels)
        O_y = observation_slopes(obs_of, y_op)
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        net64, torch, obs_op = self._net64, self._torch, obs_of(y_op)

        def o_of(u_b: np.ndarray) -> np.ndarray:
            return np.asarray(
                residual_observation(obs_op, x_op, u_b, c.include_estimate, c.include_base), dtype=np.float64
            )

        u_b = u_b_of(np.zeros(c.action_size))
        for _ in range(50):  # the correction at the rest
            with torch.no_grad():
                pi = net64(torch.from_numpy(o_of(u_b)[None])).numpy()[0]
            u_b = u_b_of(np.clip(pi, -1.0, 1.0))
        J = c.bound * network_jacobian(net64, o_of(u_b))
        n_obs, n_x = O_y.shape[0], len(x_op) if c.include_estimate else 0
        J_y, J_x = J[:, :n_obs], (J[:, n_obs : n_obs + n_x] if n_x else None)
        J_u = J[:, n_obs + n_x :] if c.include_base else np.zeros((c.action_size, 2))
        return J_y, O_y, J_x, J_u

    def _force_law(
        self, base, theta: float, x_op: np.ndarray, y_op: np.ndarray, u_op: np.ndarray, channels: tuple[str, ...]
    ):
        """The force target's law. The base with its setpoint as an input (:func:`setpoint_gains`): z⁺ = A·z +
        B·x̂ + g_z·δF, u = C·z + D·x̂ + g_u·δF. The residual's δF = j·δo, j = ΔF_max·∂π/∂o = [j_y | j_x | j_u],
        o = [obs(y), x̂, u_n] with u_n = C·z + D·x̂ the base's voltage at F_ref (integrators held), so
        δF = j_y·O_y·δy + (j_x + j_u·D)·δx̂ + j_u·C·z and the loop sees A' = A + g_z·j_u·C,
        B' = B + g_z·(j_x + j_u·D), C' = C + g_u·j_u·C, D' = D + g_u·(j_x + j_u·D), the measurement through
        By = g_z·j_y·O_y and Dy = g_u·j_y·O_y. At the rest u_n = u_op − g_u·ΔF (the law is affine in F)."""
        from grasp_twin.oracle.stability import Linear

        g_z, g_u = setpoint_gains(self.base, theta, len(x_op))
        u_op = np.asarray(u_op, dtype=float)
        J_y, O_y, J_x, J_u = self._slopes(
            theta, x_op, y_op, channels, lambda pi: u_op - g_u * self.config.delta_f_max * pi[0]
        )
        jx = (J_x if J_x is not None else 0.0) + J_u @ base.D  # (1, n): δF per δx̂
        jz = J_u @ base.C  # (1, n_z): δF per controller state
        jy = J_y @ O_y  # (1, n_y): δF per δy
        gz, gu = g_z[:, None], g_u[:, None]
        return Linear(base.A + gz @ jz, base.B + gz @ jx, base.C + gu @ jz, base.D + gu @ jx, Dy=gu @ jy, By=gz @ jy)


def setpoint_gains(base, theta: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(g_z, g_u): how the base's integrators and voltages move per newton of force setpoint F* − F_ref
    [1/N·(state units), V/N], from its law with the feedforward x_ff + s_x·δF, u_ff + s_u·δF
    (``Feedforward.force_slope``). LQR: u = u_ff − K_x·(x̂ − x_ff) − K_z·z, z⁺ = z + T·(C·x̂ − [F*, θ_ref]), so
    g_u = s_u + K_x·s_x, g_z = −T·e_1. PID: e = x_ff − x̂, v_c = ½(u_ff,1 + u_ff,2) + W_c·e + …,
    z⁺ = z + T·[P_c·e, P_d·e, e_jaw], so g_v = [½(s_u,1 + s_u,2) + W_c·s_x, ½(s_u,1 − s_u,2) + W_d·s_x],
    g_u = [[1, 1], [1, −1]]·g_v, g_z = T·[P_c·s_x, P_d·s_x, 0] (θ-independent: the feedforward is affine)."""
    from grasp_twin.model.symbolic.dynamics import T_CONTROL
    from grasp_twin.oracle.lqr import LQRIntegral
    from grasp_twin.oracle.pid import DecoupledPID

    sx, su = base.ff.force_slope()
    if isinstance(base, LQRIntegral):
        return np.array([-T_CONTROL, 0.0]), su + base.K[:, :n] @ sx
    if isinstance(base, DecoupledPID):
        Pc, Pd, Wc, Wd = base.modal_rows(n)
        g_v = np.array([0.5 * (su[0] + su[1]) + Wc @ sx, 0.5 * (su[0] - su[1]) + Wd @ sx])
        return T_CONTROL * np.array([Pc @ sx, Pd @ sx, 0.0]), np.array([[1.0, 1.0], [1.0, -1.0]]) @ g_v
    raise TypeError(f"no force setpoint for the base controller {getattr(base, 'name', base)!r} (lqr or pid)")


__all__ = [
    "ResidualController",
    "ResidualDesignError",
    "ResidualSettings",
    "estimator_difference",
    "estimator_text",
    "setpoint_gains",
]
