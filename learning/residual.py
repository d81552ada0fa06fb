"""Residual policies: a bounded learned correction on a classical controller running on the estimator.

The voltages at control step k are

    u_k = sat( u_base(x̂_k, k) + ΔV_max·clip(π(o_j), −1, 1) ),     j = ⌊k/r⌋ (the agent step)

with u_base the LQR (or PID) designed on the nominal model, x̂_k the estimator's state
(an EKF on proximal-only sensors), sat the saturation at ±V_max, ΔV_max the bound of the
correction [V] and r the residual's action repeat (the correction held for r control
steps while the base controller runs every step). π is an MLP ending in tanh whose last
layer is zero at the start, so the correction is exactly 0 V and u_k IS the classical
controller's voltage, bit for bit (tested on the realistic plant with proximal sensors and
the EKF). The correction is bounded by ΔV_max whatever π outputs (the clip).

That voltage correction cannot move the held force: the base's integrator cancels any constant
one. ``ResidualConfig(target="force")`` corrects the base's force SETPOINT instead,

    u_k = sat( u_base(x̂_k, k; F*_j) ),     F*_j = F_ref + ΔF_max·clip(π(o_j), −1, 1),

one entry (the common mode, which alone sets the force; the jaw angle is left to the base's own
loops), ΔF_max [N] its bound. ``target="setpoints"`` (the PID base) moves the jaw's reference as well,

    θ*_k = θ_ref(t_k) + Δθ_max·a_2,j        [rad]

the reference of the PID's outer jaw loop and of its feedforward (``act(…, angle_offset=…)``), so that a
correction can make up for the estimator's jaw error on the motor side (a lag that turns with the
motion's direction on the realistic transmission), which the base's integrators, tracking θ̂_g, cannot. The base
takes the setpoint through ``act(x, k, force_target=F*)``: its feedforward moved to hold F* on the
nominal model (``Feedforward.force_slope``), the LQR's force integral on F̂_g − F*, so a constant
correction shifts the force the loop holds by itself. The observation is the same; its u_base is
then the base's voltage at F_ref with its integrators held (``advance=False``), known before π runs.

The correction was learnt on one estimator's errors (x̂ and u_base are inputs; a setpoint offset
makes up for that estimate's force bias), so the controller refuses another estimator than its
card's (:meth:`learning.residual_controller.ResidualController.check_estimator`, called by the harness
before the first step; ``any_estimator=true`` runs it anyway, for a robustness study).

The observation o_j (:func:`residual_labels`, names and units as data) is the env's
observation (:func:`model.task.env.observe`: the proximal variant reads the motor side and the
reference only), then optionally the estimator's state x̂ and the base controller's
output u_base at that step: one definition for the env and for the controller. With
``ResidualConfig(history=k)`` the policy sees instead the window of the last k (o, previous
normalised correction) pairs (:class:`model.task.history.Window`, the mechanics of
``HistoryObservation``), kept the same way by the env and the controller.

A calibrated instrument (``ResidualEnv(calibrate=True)``): each episode's plant is first run through the
bench routine and fitted (:func:`oracle.bench_routine.calibrate_plant`, the fixture's and sensors' noise
seeded from the env's generator after its other draws), and the base and the estimator are designed on
that fit, as ``grasp evaluate --calibrate`` designs them for each plant.

* :class:`ResidualEnv` is the Gymnasium env of the learner: its action is the normalised
  correction a ∈ [−1, 1]² (volts = ΔV_max·a; a ∈ [−1, 1], newtons = ΔF_max·a for the force
  target), the base controller and the estimator run inside it, and the reward is the wrapped
  ``GraspForce-v1`` env's, summed over the r control steps. ``info`` adds ``u_base`` [V],
  ``correction`` [V or N] and ``u`` [V].
* :class:`learning.residual_controller.ResidualController` (registered as ``residual``, ``--controller residual:PATH``)
  is the same loop in the harness: the base controller, the harness's estimator (its x̂)
  and the sensors' measurement (it declares ``wants_measurement``; never the plant's state),
  and the correction network from its weights file with its card.

A residual folder (``policy.safetensors`` + ``card.json``, :mod:`learning.weights`; ``policy.pt``
beside them is a TorchScript export, never loaded): the network maps o [physical
units] to π(o) ∈ [−1, 1]² (or [−1, 1] for the force target), standardising its inputs with its own
``mean`` and ``std`` buffers; the card names the base controller, the target and its bound
(a voltage card without ``target``: as before it), ΔV_max, the action repeat, the observation
variant, which extras are in o, and the input labels. :func:`load_residual` checks them
against each other before anything runs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from grasp_twin.model.estimation.calibrate import Calibration
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.names import STATES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.task.env import GraspForceEnv, ObservationVariant, observation_labels, observation_mask
from grasp_twin.model.task.history import Window, window_labels
from grasp_twin.oracle.bench_routine import calibrate_plant
from grasp_twin.oracle.registry import ControllerSpec, make_controller

from .cards import digests
from .weights import WEIGHTS, WeightsError, from_layers, from_module, load_weights, save_weights

BaseController = Literal["lqr", "pid"]
BASES: tuple[str, ...] = get_args(BaseController)
Target = Literal["voltage", "force", "setpoints"]
TARGETS: tuple[str, ...] = get_args(Target)
CARD_KIND = "residual"
_FORCE_FIELDS = ("target", "delta_f_max")  # absent from the card and record of a voltage residual (as before them)
_ANGLE_FIELDS = ("delta_theta_max",)  # absent but for the setpoints target (force-target cards as before it)


@dataclass(frozen=True)
class ResidualConfig:
    """What the residual adds to its base controller, and what it observes."""

    base: BaseController = "lqr"
    """The classical controller under the correction, designed on the nominal model."""
    target: Target = "voltage"
    """What the correction moves: "voltage", ΔV_max·a added to the base's voltages (a ∈ [−1, 1]²);
    "force", the base's force setpoint F* = F_ref + ΔF_max·a (a ∈ [−1, 1], one entry: the common mode);
    "setpoints", that and the jaw's reference θ_ref + Δθ_max·a_2 (the PID base only)."""
    delta_v_max: float = setting(2.0, "V", min=0.0, max=48.0)
    """ΔV_max, the bound of each motor's correction [V] (target "voltage"); at most 48 V, the whole
    actuator range 2·V_max (a larger bound only saturates)."""
    delta_f_max: float = setting(1.0, "N", min=0.0, max=2.5)
    """ΔF_max, the bound of the force setpoint's correction [N] (target "force"): about the mean force error of
    the PID on the adaptive EKF on the training plants (0.65 N); at most 2.5 N, the env's force band
    (a correction beyond it moves the setpoint out of the grasp)."""
    delta_theta_max: float = setting(0.1, "rad", min=0.0, max=0.5)
    """Δθ_max, the bound of the jaw reference's correction [rad] (target "setpoints"): about twice the PID's
    mean jaw error on the adaptive EKF on the realistic plants (0.03–0.05 rad)."""
    action_repeat: int = setting(1, "control steps", min=1, min_inclusive=True, max=1000)
    """r: the correction is held for r control steps; the base controller runs every step [control steps]."""
    include_estimate: bool = True
    """Whether o carries the estimator's state x̂ (the design model's states)."""
    include_base: bool = True
    """Whether o carries the base controller's voltages u_base."""
    history: int = setting(0, "agent steps", min=0, min_inclusive=True, max=1000)
    """0: the policy sees o_j; k ≥ 1: the window of the last k (o, previous normalised correction a) pairs,
    oldest first (``model.task.history.Window``: at reset every slot o_0 and a = 0) [agent steps]."""

    def __post_init__(self) -> None:
        validate(self)
        if self.target == "setpoints" and self.base != "pid":
            raise SettingError(
                f"ResidualConfig.target 'setpoints' moves the PID's jaw reference; base {self.base!r} has none (pid)"
            )

    @property
    def action_size(self) -> int:
        """Entries of the normalised correction a: 2 (a voltage per motor, or force and jaw setpoints) or 1
        (the force setpoint)."""
        return 1 if self.target == "force" else 2

    @property
    def setpoint(self) -> bool:
        """Whether the correction moves the base's setpoints (force, or force and jaw), not its voltages."""
        return self.target != "voltage"

    @property
    def bound(self) -> float | np.ndarray:
        """The correction's bound: ΔV_max [V], ΔF_max [N], or [ΔF_max [N], Δθ_max [rad]]."""
        if self.target == "setpoints":
            return np.array([self.delta_f_max, self.delta_theta_max])
        return self.delta_f_max if self.target == "force" else self.delta_v_max

    def labels(self, variant: ObservationVariant) -> list[tuple[str, str]]:
        """(name, unit) of each input of the policy: o's entries, or the window's."""
        labels = residual_labels(variant, self.include_estimate, self.include_base)
        if not self.history:
            return labels
        return window_labels([*labels, *((f"a_{i + 1}", "–") for i in range(self.action_size))], self.history)

    def record(self) -> dict[str, Any]:
        """The settings as plain data for a card or a run record; a voltage residual's without the force
        target's fields, so that its card and run.json are those written before the force target."""
        out = {f.name: getattr(self, f.name) for f in fields(ResidualConfig)}
        if self.target == "voltage":
            for name in _FORCE_FIELDS:
                out.pop(name)
        if self.target != "setpoints":
            for name in _ANGLE_FIELDS:
                out.pop(name)
        return out


def base_at_setpoints(base, x_hat: np.ndarray, k: int, config: ResidualConfig, correction: np.ndarray, F_ref: float):
    """The base's voltages at step k at the corrected setpoints (``config.setpoint``): F* = F_ref + ΔF [N] and,
    for the setpoints target, the jaw reference moved by Δθ [rad]; the one definition of the env and the
    controller."""
    if config.target == "setpoints":
        return np.asarray(
            base.act(x_hat, k, force_target=F_ref + correction[0], angle_offset=correction[1]), dtype=float
        )
    return np.asarray(base.act(x_hat, k, force_target=F_ref + correction[0]), dtype=float)


def residual_labels(variant: ObservationVariant, include_estimate: bool, include_base: bool) -> list[tuple[str, str]]:
    """(name, unit) of each entry of o: the env's observation, then x̂ (``<state>_hat``), then u_base.

    x̂ is in the harness's design-model state order (the paper structure, ``model.names.STATES``)."""
    labels = list(observation_labels(variant))
    if include_estimate:
        labels += [(f"{s.name}_hat", s.unit) for s in STATES]
    if include_base:
        labels += [("u_base_1", "V"), ("u_base_2", "V")]
    return labels


def residual_observation(
    obs: np.ndarray, x_hat: np.ndarray, u_base: np.ndarray, include_estimate: bool, include_base: bool
) -> np.ndarray:
    """o = [obs, x̂ (optional), u_base (optional)] as float32 (see :func:`residual_labels`)."""
    parts = [np.asarray(obs, np.float32)]
    if include_estimate:
        parts.append(np.asarray(x_hat, np.float32))
    if include_base:
        parts.append(np.asarray(u_base, np.float32))
    return np.concatenate(parts)


class ResidualEnv(gym.Env):
    """The residual learner's env (see the module docstring): action a ∈ [−1, 1]², the
    correction ΔV_max·a [V] on the base controller, which runs on the estimator inside."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        env: GraspForceEnv,
        config: ResidualConfig | None = None,
        estimator: EstimatorSpec | None = None,
        calibrate: bool = False,
    ) -> None:
        if not isinstance(env, GraspForceEnv):
            raise TypeError(f"ResidualEnv wraps a GraspForceEnv, got {type(env).__name__}")
        if env.config.action_repeat != 1:
            raise SettingError(
                f"ResidualEnv: the wrapped env holds each action for {env.config.action_repeat} "
                "control steps, but the base controller must run every step; give "
                "ResidualConfig.action_repeat instead [control steps]"
            )
        self.env = env
        self.config = c = config or ResidualConfig()
        self.estimator_spec = estimator or EstimatorSpec("ekf")
        self.nominal = env.params  # the nominal plant: what an instrument is known as before its calibration
        self.calibrate = calibrate
        """Whether each episode's base and estimator are designed on the plant's bench calibration."""
        self.calibration: Calibration | None = None
        """The episode's calibration (``calibrate``), None before the first reset or without."""
        self._design_on(self.nominal)
        self._mask = observation_mask(env.config.observation)
        self.labels = c.labels(env.config.observation)
        """(name, unit) of each observation entry."""
        n_o = len(residual_labels(env.config.observation, c.include_estimate, c.include_base))
        self._window = Window(c.history, n_o, c.action_size) if c.history else None
        self.action_space = spaces.Box(-1.0, 1.0, shape=(c.action_size,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(len(self.labels),), dtype=np.float32)
        self.x_hat: np.ndarray | None = None
        self._u_base = np.zeros(2)
        self._obs = np.zeros(0, np.float32)

    def _design_on(self, design: GraspParams) -> None:
        """The base controller and the estimator designed on ``design`` (the nominal plant, or a calibration)."""
        self.design = design
        self.base = make_controller(ControllerSpec(self.config.base), design)
        self._estimator = self.estimator_spec.build(Plant(design).model(), self.env._sensors)

    def _observe(self, obs: np.ndarray, a: np.ndarray | None) -> np.ndarray:
        """o at the current control step (or the window ending in it, after the normalised action a; None at
        reset); runs the base controller there (its u_base is the next step's; for the force target the
        voltage at F_ref with its integrators held: the step itself runs it at the corrected setpoint)."""
        assert self.x_hat is not None
        c = self.config
        self._u_base = np.asarray(self.base.act(self.x_hat, self.env.steps, advance=not c.setpoint), dtype=float)
        o = residual_observation(obs, self.x_hat, self._u_base, c.include_estimate, c.include_base)
        if self._window is None:
            return o
        return self._window.reset(o) if a is None else self._window.push(o, a)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, options=options)
        if self.calibrate:  # the bench's noise drawn after the episode's other draws, which stay as without it
            g = self.env
            plant = Plant(g.plant_params, g.options)
            self.calibration = calibrate_plant(plant, self.nominal, seed=int(g.np_random.integers(2**31)))
            self._design_on(self.calibration.params)
        self.x_hat = self._estimator.reset(self.env.measurement)
        self.base.reset(self.env.reference, self.x_hat.copy())
        return self._observe(obs, None), info

    def step(self, action):
        if self.x_hat is None:
            raise RuntimeError("call reset() before step()")
        c = self.config
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (c.action_size,) or not np.all(np.isfinite(a)):
            bound = {"force": "ΔF_max", "setpoints": "(ΔF_max, Δθ_max)"}.get(c.target, "ΔV_max")
            raise ValueError(
                f"the residual's action must be {c.action_size} finite value{'s' * (c.action_size > 1)} "
                f"in [-1, 1] (the correction / {bound}), got {a.tolist() if a.size < 10 else a.shape}"
            )
        a = np.clip(a, -1.0, 1.0)
        correction = c.bound * a
        vmax, plant_vmax = self.design.V_max, self.env.plant_params.V_max
        total = 0.0
        for i in range(c.action_repeat):
            if c.setpoint:  # the base at the corrected setpoints, every control step
                k, F_ref = self.env.steps, self.design.F_ref
                self._u_base = base_at_setpoints(self.base, self.x_hat, k, c, correction, F_ref)
                u = np.clip(self._u_base, -vmax, vmax)
            else:
                if i:
                    self._u_base = np.asarray(self.base.act(self.x_hat, self.env.steps), dtype=float)
                u = np.clip(self._u_base + correction, -vmax, vmax)
            obs, reward, terminated, truncated, info = self.env.step(u)
            total += reward
            self.x_hat = self._estimator.update(self.env.measurement, np.clip(u, -plant_vmax, plant_vmax))
            info |= {"u_base": self._u_base.copy(), "correction": correction.copy(), "u": u}
            if terminated or truncated:
                break
        return self._observe(obs, a), float(total), terminated, truncated, info

    def settings(self) -> dict[str, Any]:
        return {
            "env": self.env.settings(),
            "residual": self.config.record(),
            "estimator": asdict(self.estimator_spec),
            "inputs": [list(lab) for lab in self.labels],
        } | ({"calibrate": True} if self.calibrate else {})


def make_residual_env(
    config: ResidualConfig | None = None,
    estimator: EstimatorSpec | None = None,
    calibrate: bool = False,
    **env_settings: Any,
) -> ResidualEnv:
    """A :class:`ResidualEnv` on ``GraspForce-v1`` with the goal setting by default: the realistic
    preset, randomised plants (a quarter of the stated spreads, as the goal setting of
    docs/results/sensorless.md), realistic proximal sensors, the proximal observation; ``calibrate``:
    each episode's plant calibrated on the bench first (the module docstring)."""
    settings = {
        "plant_preset": "realistic",
        "plant_spread": 0.25,
        "observation": "proximal",
        "sensors": SensorSpec("realistic", "proximal"),
    } | env_settings
    return ResidualEnv(GraspForceEnv(**settings), config, estimator, calibrate)


# --- the network and its file -------------------------------------------------------------
def residual_network(
    mean: np.ndarray, std: np.ndarray, hidden: tuple[int, ...] = (128, 128), mu=None, outputs: int = 2
):
    """The correction network: o ↦ tanh(MLP((o − mean)/std)), ReLU hidden layers. ``mu`` (an SB3
    TD3 actor's ``mu``: [Linear, ReLU]×k, Linear, Tanh) gives its layers; else a fresh MLP whose
    last layer (``outputs`` wide: ``ResidualConfig.action_size``) is zero (π ≡ 0: the base controller exactly)."""
    import torch
    from torch import nn

    class ResidualNet(nn.Module):
        def __init__(self, body: nn.Module, mean: torch.Tensor, std: torch.Tensor) -> None:
            super().__init__()
            self.body = body
            self.register_buffer("mean", mean)
            self.register_buffer("std", std)

        def forward(self, o: torch.Tensor) -> torch.Tensor:
            return self.body((o - self.mean) / self.std)

    mean_t = torch.as_tensor(np.asarray(mean, np.float32))
    std_t = torch.as_tensor(np.asarray(std, np.float32))
    if mean_t.ndim != 1 or std_t.shape != mean_t.shape or not bool((std_t > 0).all()):
        raise ValueError(
            f"the input standardisation needs a mean and a positive std of one size, got shapes "
            f"{tuple(mean_t.shape)} and {tuple(std_t.shape)}"
        )
    if mu is None:
        layers: list[nn.Module] = []
        width = mean_t.shape[0]
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        last = nn.Linear(width, outputs)
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
        mu = nn.Sequential(*layers, last, nn.Tanh())
    else:
        import copy

        mu = copy.deepcopy(mu)
    return ResidualNet(mu, mean_t, std_t).eval()


def save_residual(
    folder: str | Path, net, config: ResidualConfig, variant: ObservationVariant, extra: dict[str, Any] | None = None
) -> Path:
    """Write ``policy.safetensors`` (the weights, :mod:`learning.weights`), ``policy.pt``
    (TorchScript, an export for deployment) and ``card.json`` into ``folder``; returns the folder."""
    import torch

    from grasp_twin.model.atomic import atomic_path, write_json_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    labels = config.labels(variant)
    if hasattr(net, "body"):
        body = list(net.body)  # [Linear, act]×k, Linear, Tanh (residual_network's)
        if len(body) < 2 or not isinstance(body[-1], torch.nn.Tanh):
            raise ValueError("a residual network ends in a Linear layer and tanh")
        flat, arch = from_layers(body[:-2], body[-2], net.mean, net.std)
    else:  # a network of learning.weights (the DAgger residual's), its output in [−1, 1]
        flat, arch = from_module(net)
        if arch.output != "unit" or arch.outputs != config.action_size:
            raise ValueError(f"a residual network gives {config.action_size} outputs in [−1, 1] (output 'unit')")
    save_weights(folder, flat)
    with atomic_path(folder / "policy.pt", suffix=".pt") as tmp:
        if hasattr(net, "body"):
            torch.jit.script(net).save(str(tmp))
        else:  # learning.weights' network: traced (its output kind is a Python constant)
            torch.jit.trace(flat, torch.zeros(1, len(labels))).save(str(tmp))
    card = {
        "kind": CARD_KIND,
        **config.record(),
        "observation": variant,
        "inputs": [list(lab) for lab in labels],
        "observation_size": len(labels),
        "parameters": sum(int(p.numel()) for p in net.parameters()),
        "architecture": arch.record(),
        **(extra or {}),
        "files": {"weights": WEIGHTS, "torchscript": "policy.pt"},
        "digests": digests(folder, (WEIGHTS, "policy.pt")),
    }
    write_json_atomic(folder / "card.json", card)
    return folder


@dataclass(frozen=True)
class LoadedResidual:
    net: Any
    """The network (:func:`learning.weights.network`, output ``unit``): o [physical units] → π(o) ∈ [−1, 1]^n
    (n = ``config.action_size``)."""
    card: dict[str, Any]
    config: ResidualConfig
    variant: ObservationVariant
    labels: list[tuple[str, str]]


class ResidualError(ValueError):
    """A residual file or card that is missing, unreadable, or does not match the network."""


def load_residual(path: str | Path) -> LoadedResidual:
    """The residual at ``path`` (a folder with ``policy.safetensors`` and ``card.json``), checked: the
    card is a residual's, its inputs are what its settings make, and the network its architecture
    builds from the verified weights takes that many inputs and gives the correction's number of
    outputs (two voltages, or one force setpoint). Nothing in the folder is executed."""
    import torch

    from .policy import read_card

    folder = Path(path)
    weights, card_file = folder / WEIGHTS, folder / "card.json"
    if not weights.is_file() or not card_file.is_file():
        legacy = (
            " (its policy.pt is TorchScript, which the toolkit does not load: it can run code)"
            if (folder / "policy.pt").is_file() and not weights.is_file()
            else ""
        )
        raise ResidualError(
            f"a residual is a folder with {WEIGHTS} and card.json; {folder} has "
            f"{'no ' + WEIGHTS if not weights.is_file() else 'no card.json'}{legacy}"
        )
    card = read_card(card_file, ResidualError)
    kind = card.get("kind")
    if kind != CARD_KIND:
        raise ResidualError(f"{card_file} is not a residual's card (kind {kind!r}, need {CARD_KIND!r})")
    given = {
        k: card[k]
        for k in (
            "base",
            "target",
            "delta_v_max",
            "delta_f_max",
            "delta_theta_max",
            "action_repeat",
            "include_estimate",
            "include_base",
            "history",
        )
        if k in card
    }
    try:
        config = ResidualConfig(**given)  # a card from before the force target has none: "voltage"
    except (ValueError, TypeError) as exc:
        raise ResidualError(f"{card_file}: {exc}") from None
    variant = card.get("observation", "proximal")
    if variant not in get_args(ObservationVariant):
        raise ResidualError(
            f"{card_file}: unknown observation variant {variant!r}; known: {', '.join(get_args(ObservationVariant))}"
        )
    labels = config.labels(variant)
    if "inputs" in card and [tuple(x) for x in card["inputs"]] != labels:
        raise ResidualError(
            f"{card_file} lists the inputs {[x[0] for x in card['inputs']]}, but its settings make "
            f"{[n for n, _ in labels]}"
        )
    torch.set_num_threads(1)
    try:
        net, arch = load_weights(folder, card, str(card_file))
    except WeightsError as exc:
        raise ResidualError(str(exc)) from None
    if arch.inputs != len(labels):
        raise ResidualError(
            f"{weights} takes {arch.inputs} inputs, but the card's observation ({variant!r}"
            f"{', x̂' if config.include_estimate else ''}{', u_base' if config.include_base else ''}"
            f"{f', a window of {config.history}' if config.history else ''}) has {len(labels)}"
        )
    n_a = config.action_size
    if arch.output != "unit" or arch.outputs != n_a:
        raise ResidualError(
            f"{card_file}: the architecture gives {arch.outputs} {arch.output!r} outputs, not {n_a} "
            f"in [−1, 1] (the {config.target} target's correction)"
        )
    if not bool((net.std > 0).all()):
        raise ResidualError(f"{weights}: the input divisor std must be positive")
    return LoadedResidual(net, card, config, variant, labels)


__all__ = [
    "BASES",
    "TARGETS",
    "LoadedResidual",
    "ResidualConfig",
    "ResidualEnv",
    "ResidualError",
    "base_at_setpoints",
    "load_residual",
    "make_residual_env",
    "residual_labels",
    "residual_network",
    "residual_observation",
    "save_residual",
]
