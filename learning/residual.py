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
loops, whose angle error is already what the goal asks to keep), ΔF_max [N] its bound. The base
takes the setpoint through ``act(x, k, force_target=F*)``: its feedforward moved to hold F* on the
nominal model (``Feedforward.force_slope``), the LQR's force integral on F̂_g − F*, so a constant
correction shifts the force the loop holds by itself. The observation is the same; its u_base is
then the base's voltage at F_ref with its integrators held (``advance=False``), known before π runs.

The correction was learnt on one estimator's errors (x̂ and u_base are inputs; a setpoint offset
makes up for that estimate's force bias), so the controller refuses another estimator than its
card's (:meth:`ResidualController.check_estimator`, called by the harness before the first step;
``any_estimator=true`` runs it anyway, for a robustness study).

The observation o_j (:func:`residual_labels`, names and units as data) is the env's
observation (:func:`model.env.observe`: the proximal variant reads the motor side and the
reference only), then optionally the estimator's state x̂ and the base controller's
output u_base at that step: one definition for the env and for the controller. With
``ResidualConfig(history=k)`` the policy sees instead the window of the last k (o, previous
normalised correction) pairs (:class:`model.history.Window`, the mechanics of
``HistoryObservation``), kept the same way by the env and the controller.

* :class:`ResidualEnv` is the Gymnasium env of the learner: its action is the normalised
  correction a ∈ [−1, 1]² (volts = ΔV_max·a; a ∈ [−1, 1], newtons = ΔF_max·a for the force
  target), the base controller and the estimator run inside it, and the reward is the wrapped
  ``GraspForce-v1`` env's, summed over the r control steps. ``info`` adds ``u_base`` [V],
  ``correction`` [V or N] and ``u`` [V].
* :class:`ResidualController` (registered as ``residual``, ``--controller residual:PATH``)
  is the same loop in the harness: the base controller, the harness's estimator (its x̂)
  and the sensors' measurement (it declares ``wants_measurement``; never the plant's state),
  and the correction network from a TorchScript file with its card.

A residual file (``policy.pt`` + ``card.json``): the TorchScript network maps o [physical
units] to π(o) ∈ [−1, 1]² (or [−1, 1] for the force target), standardising its inputs with its own
``mean`` and ``std`` buffers; the card names the base controller, the target and its bound
(a voltage card without ``target``: as before it), ΔV_max, the action repeat, the observation
variant, which extras are in o, and the input labels. :func:`load_residual` checks them
against each other before anything runs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
from grasp_twin.model.env import GraspForceEnv, ObservationVariant, observation_labels, observation_mask, observe
from grasp_twin.model.estimator import EstimatorSpec
from grasp_twin.model.history import Window, window_labels
from grasp_twin.model.names import STATES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.plant import Plant
from grasp_twin.model.reference import Reference
from grasp_twin.model.sensors import Measurement, SensorSpec
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.oracle.harness import NotReset, check_state
from grasp_twin.oracle.registry import ControllerSpec, make_controller
from gymnasium import spaces

BaseController = Literal["lqr", "pid"]
BASES: tuple[str, ...] = get_args(BaseController)
Target = Literal["voltage", "force"]
TARGETS: tuple[str, ...] = get_args(Target)
CARD_KIND = "residual"
_FORCE_FIELDS = ("target", "delta_f_max")  # absent from the card and record of a voltage residual (as before them)


@dataclass(frozen=True)
class ResidualConfig:
    """What the residual adds to its base controller, and what it observes."""

    base: BaseController = "lqr"
    """The classical controller under the correction, designed on the nominal model."""
    target: Target = "voltage"
    """What the correction moves: "voltage", ΔV_max·a added to the base's voltages (a ∈ [−1, 1]²);
    "force", the base's force setpoint F* = F_ref + ΔF_max·a (a ∈ [−1, 1], one entry: the common mode)."""
    delta_v_max: float = setting(2.0, "V", min=0.0)
    """ΔV_max, the bound of each motor's correction [V] (target "voltage")."""
    delta_f_max: float = setting(1.0, "N", min=0.0)
    """ΔF_max, the bound of the force setpoint's correction [N] (target "force"): about the mean force error of
    the PID on the adaptive EKF on the training plants (0.65 N)."""
    action_repeat: int = setting(1, "control steps", min=1, min_inclusive=True, max=1000)
    """r: the correction is held for r control steps; the base controller runs every step [control steps]."""
    include_estimate: bool = True
    """Whether o carries the estimator's state x̂ (the design model's states)."""
    include_base: bool = True
    """Whether o carries the base controller's voltages u_base."""
    history: int = setting(0, "agent steps", min=0, min_inclusive=True, max=1000)
    """0: the policy sees o_j; k ≥ 1: the window of the last k (o, previous normalised correction a) pairs,
    oldest first (``model.history.Window``: at reset every slot o_0 and a = 0) [agent steps]."""

    def __post_init__(self) -> None:
        validate(self)

    @property
    def action_size(self) -> int:
        """Entries of the normalised correction a: 2 (a voltage per motor) or 1 (the force setpoint)."""
        return 1 if self.target == "force" else 2

    @property
    def bound(self) -> float:
        """The correction's bound: ΔV_max [V] or ΔF_max [N]."""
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
        return out


def residual_labels(variant: ObservationVariant, include_estimate: bool, include_base: bool) -> list[tuple[str, str]]:
    """(name, unit) of each entry of o: the env's observation, then x̂ (``<state>_hat``), then u_base.

    x̂ is in the harness's design-model state order (the paper structure, ``model.names.STATES``)."""
    labels = list(observation_labels(variant))
    if include_estimate:
        labels += [(f"{s.name}_hat", s.unit) for s in STATES]
    if include_base:
        labels += [("u_base_1", "V"), ("u_base_2", "V")]
    return labels


def residual_observation(obs: np.ndarray, x_hat: np.ndarray, u_base: np.ndarray, include_estimate: bool,
                         include_base: bool) -> np.ndarray:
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

    def __init__(self, env: GraspForceEnv, config: ResidualConfig | None = None,
                 estimator: EstimatorSpec | None = None) -> None:
        if not isinstance(env, GraspForceEnv):
            raise TypeError(f"ResidualEnv wraps a GraspForceEnv, got {type(env).__name__}")
        if env.config.action_repeat != 1:
            raise SettingError(f"ResidualEnv: the wrapped env holds each action for {env.config.action_repeat} "
                               "control steps, but the base controller must run every step; give "
                               "ResidualConfig.action_repeat instead [control steps]")
        self.env = env
        self.config = c = config or ResidualConfig()
        self.estimator_spec = estimator or EstimatorSpec("ekf")
        self.design = env.params  # the nominal plant: what the base controller and the estimator's model are
        self.base = make_controller(ControllerSpec(c.base), self.design)
        self._estimator = self.estimator_spec.build(Plant(self.design).model(), env._sensors)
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

    def _observe(self, obs: np.ndarray, a: np.ndarray | None) -> np.ndarray:
        """o at the current control step (or the window ending in it, after the normalised action a; None at
        reset); runs the base controller there (its u_base is the next step's; for the force target the
        voltage at F_ref with its integrators held: the step itself runs it at the corrected setpoint)."""
        assert self.x_hat is not None
        c = self.config
        self._u_base = np.asarray(self.base.act(self.x_hat, self.env.steps, advance=c.target != "force"),
                                  dtype=float)
        o = residual_observation(obs, self.x_hat, self._u_base, c.include_estimate, c.include_base)
        if self._window is None:
            return o
        return self._window.reset(o) if a is None else self._window.push(o, a)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, options=options)
        self.x_hat = self._estimator.reset(self.env.measurement)
        self.base.reset(self.env.reference, self.x_hat.copy())
        return self._observe(obs, None), info

    def step(self, action):
        if self.x_hat is None:
            raise RuntimeError("call reset() before step()")
        c = self.config
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (c.action_size,) or not np.all(np.isfinite(a)):
            bound = "ΔF_max" if c.target == "force" else "ΔV_max"
            raise ValueError(f"the residual's action must be {c.action_size} finite value{'s' * (c.action_size > 1)} in [-1, 1] (the "
                             f"correction / {bound}), got {a.tolist() if a.size < 10 else a.shape}")
        a = np.clip(a, -1.0, 1.0)
        correction = c.bound * a
        vmax, plant_vmax = self.design.V_max, self.env.plant_params.V_max
        total = 0.0
        for i in range(c.action_repeat):
            if c.target == "force":  # the base at the corrected setpoint, every control step
                self._u_base = np.asarray(self.base.act(self.x_hat, self.env.steps,
                                                        force_target=self.design.F_ref + correction[0]), dtype=float)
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
        return {"env": self.env.settings(), "residual": self.config.record(),
                "estimator": asdict(self.estimator_spec), "inputs": [list(lab) for lab in self.labels]}


def make_residual_env(config: ResidualConfig | None = None, estimator: EstimatorSpec | None = None,
                      **env_settings: Any) -> ResidualEnv:
    """A :class:`ResidualEnv` on ``GraspForce-v1`` with the issue's setting by default: the realistic
    preset, randomised plants (a quarter of the stated spreads, as the README's sensorless table), realistic
    proximal sensors, the proximal observation."""
    settings = {"plant_preset": "realistic", "plant_spread": 0.25, "observation": "proximal",
                "sensors": SensorSpec("realistic", "proximal")} | env_settings
    return ResidualEnv(GraspForceEnv(**settings), config, estimator)


# --- the network and its file -------------------------------------------------------------
def residual_network(mean: np.ndarray, std: np.ndarray, hidden: tuple[int, ...] = (128, 128), mu=None,
                     outputs: int = 2):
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
        raise ValueError(f"the input standardisation needs a mean and a positive std of one size, got shapes "
                         f"{tuple(mean_t.shape)} and {tuple(std_t.shape)}")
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


def save_residual(folder: str | Path, net, config: ResidualConfig, variant: ObservationVariant,
                  extra: dict[str, Any] | None = None) -> Path:
    """Write ``policy.pt`` (TorchScript) and ``card.json`` into ``folder``; returns the folder."""
    import torch
    from grasp_twin.model.atomic import atomic_path, write_json_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    labels = config.labels(variant)
    scripted = torch.jit.script(net)
    with atomic_path(folder / "policy.pt") as tmp:
        scripted.save(str(tmp))
    card = {"kind": CARD_KIND, **config.record(), "observation": variant, "inputs": [list(lab) for lab in labels],
            "observation_size": len(labels), "parameters": sum(int(p.numel()) for p in net.parameters()),
            **(extra or {})}
    write_json_atomic(folder / "card.json", card)
    return folder


@dataclass(frozen=True)
class LoadedResidual:
    net: Any
    """The TorchScript network: o [physical units] → π(o) ∈ [−1, 1]^n (n = ``config.action_size``)."""
    card: dict[str, Any]
    config: ResidualConfig
    variant: ObservationVariant
    labels: list[tuple[str, str]]


class ResidualError(ValueError):
    """A residual file or card that is missing, unreadable, or does not match the network."""


def load_residual(path: str | Path) -> LoadedResidual:
    """The residual at ``path`` (a folder with ``policy.pt`` and ``card.json``), checked: the card is
    a residual's, its inputs are what its settings make, and the network takes that many inputs and
    gives the correction's number of finite outputs (two voltages, or one force setpoint)."""
    import torch

    folder = Path(path)
    pt, card_file = folder / "policy.pt", folder / "card.json"
    if not pt.is_file() or not card_file.is_file():
        raise ResidualError(f"a residual is a folder with policy.pt and card.json; {folder} has "
                            f"{'no policy.pt' if not pt.is_file() else 'no card.json'}")
    try:
        card = json.loads(card_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ResidualError(f"{card_file} is not a JSON card ({exc})") from None
    kind = card.get("kind") if isinstance(card, dict) else None
    if kind != CARD_KIND:
        raise ResidualError(f"{card_file} is not a residual's card (kind {kind!r}, need {CARD_KIND!r})")
    given = {k: card[k] for k in ("base", "target", "delta_v_max", "delta_f_max", "action_repeat",
                                  "include_estimate", "include_base", "history") if k in card}
    try:
        config = ResidualConfig(**given)  # a card from before the force target has none: "voltage"
    except (ValueError, TypeError) as exc:
        raise ResidualError(f"{card_file}: {exc}") from None
    variant = card.get("observation", "proximal")
    if variant not in get_args(ObservationVariant):
        raise ResidualError(f"{card_file}: unknown observation variant {variant!r}; known: "
                            f"{', '.join(get_args(ObservationVariant))}")
    labels = config.labels(variant)
    if "inputs" in card and [tuple(x) for x in card["inputs"]] != labels:
        raise ResidualError(f"{card_file} lists the inputs {[x[0] for x in card['inputs']]}, but its settings make "
                            f"{[n for n, _ in labels]}")
    torch.set_num_threads(1)
    try:
        net = torch.jit.load(str(pt)).eval()
    except Exception as exc:  # noqa: BLE001 (torch raises RuntimeError, ValueError, … for a bad file)
        raise ResidualError(f"{pt} is not a TorchScript network ({type(exc).__name__})") from None
    n_in = int(net.mean.shape[0]) if hasattr(net, "mean") else None
    if n_in != len(labels):
        raise ResidualError(f"{pt} takes {n_in} inputs, but the card's observation ({variant!r}"
                            f"{', x̂' if config.include_estimate else ''}{', u_base' if config.include_base else ''}"
                            f"{f', a window of {config.history}' if config.history else ''}) has {len(labels)}")
    with torch.no_grad():
        out = net(torch.zeros(1, n_in))
    n_a = config.action_size
    if tuple(out.shape) != (1, n_a) or not bool(torch.isfinite(out).all()):
        raise ResidualError(f"{pt} maps one observation to {tuple(out.shape)} outputs, not {n_a} finite value(s) "
                            f"(the {config.target} target's correction)")
    return LoadedResidual(net, card, config, variant, labels)


def estimator_text(spec: EstimatorSpec) -> str:
    """``spec`` as ``--estimator NAME[:key=value,…]`` (the settings that differ from the defaults)."""
    default = EstimatorSpec(spec.name)
    pairs = [f"{f.name}={getattr(spec, f.name)}" for f in fields(EstimatorSpec)
             if f.name != "name" and getattr(spec, f.name) != getattr(default, f.name)]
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
    out = [f"{f.name} {settings[f.name]!r}, trained {getattr(spec, f.name)!r}" for f in fields(EstimatorSpec)
           if f.name not in skip and f.name in settings and settings[f.name] != getattr(spec, f.name)]
    if spec.name == "ekf-adaptive" and "filter_options" in settings:
        trained = spec.filter_model(design_model).options.key()
        if json.loads(json.dumps(settings["filter_options"])) != json.loads(json.dumps(trained)):
            out.append(f"the filter's structure {settings['filter_options']!r}, trained {trained!r} "
                       f"(structure {spec.structure!r})")
    return out


@lru_cache(maxsize=8)
def _checked(path: str, stamp: tuple) -> None:
    load_residual(path)


@dataclass(frozen=True)
class ResidualSettings:
    path: str = ""
    """Folder with the residual's ``policy.pt`` and ``card.json`` (``--controller residual:PATH``)."""
    any_estimator: bool = False
    """Run on an estimator other than the one the card was trained with (a robustness study); by default the
    harness refuses it (:meth:`ResidualController.check_estimator`)."""

    def __post_init__(self) -> None:
        validate(self)
        if not self.path:
            raise ResidualError("the residual controller needs a trained correction: residual:PATH, a folder with "
                                "policy.pt and card.json (grasp train residual writes one)")
        folder = Path(self.path)
        stamp = tuple((f.stat().st_mtime_ns, f.stat().st_size) if f.exists() else None
                      for f in (folder / "policy.pt", folder / "card.json"))
        _checked(self.path, stamp)  # once per file version: settings are built in every worker


class ResidualController:
    """The base controller on the harness's estimate plus the bounded correction (module docstring)."""

    name = "residual"
    wants_measurement = True

    def __init__(self, params: GraspParams, settings: ResidualSettings | None = None) -> None:
        import torch

        if settings is None:
            raise ResidualError("the residual controller needs ResidualSettings(path=…)")
        self.params = params
        self.settings = settings
        loaded = load_residual(settings.path)
        self.card, self.config = loaded.card, loaded.config
        self.base = make_controller(ControllerSpec(loaded.config.base), params)
        self._net, self._torch = loaded.net, torch
        self._mask = observation_mask(loaded.variant)
        n_o = len(residual_labels(loaded.variant, self.config.include_estimate, self.config.include_base))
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

    def check_estimator(self, estimator) -> None:
        """Refuse (:class:`ResidualError`) a built estimator other than the card's, unless ``any_estimator``:
        the correction was learnt on that estimate's own errors (x̂ and u_base are its inputs; a force
        setpoint offset makes up for that estimate's force bias), so on another it is another, untested
        controller. The harness calls it before the first step."""
        trained = self.trained_estimator
        if trained is None or self.settings.any_estimator:
            return
        diff = estimator_difference(trained, estimator, Plant(self.params).model())
        if diff:
            raise ResidualError(f"the residual {self.settings.path} was trained on the estimator {trained.name!r} "
                                f"and is run on another ({'; '.join(diff)}); give the card's estimator "
                                f"(--estimator {estimator_text(trained)}), or any_estimator=true to run it anyway")

    def act(self, x: np.ndarray, k: int, y: Measurement | None = None) -> np.ndarray:
        if self.reference is None:
            raise NotReset(self.name)
        if not isinstance(y, Measurement):
            raise TypeError(f"controller {self.name!r} reads the measurement: call act(x, k, y) with the sensors' "
                            f"Measurement y (it has wants_measurement = True), got {type(y).__name__}")
        c = self.config
        force = c.target == "force"
        if force and k % c.action_repeat:  # the held setpoint (as in ResidualEnv)
            return np.clip(self.base.act(x, k, force_target=self.params.F_ref + self.last_correction[0]),
                           -self.params.V_max, self.params.V_max)
        u_base = np.asarray(self.base.act(x, k, advance=not force), dtype=float)
        if k % c.action_repeat == 0:  # a new correction at each agent step, held in between (as in ResidualEnv)
            obs, _ = observe(y, k, self.reference, self.params.F_ref, self._mask)
            o = residual_observation(obs, x, u_base, c.include_estimate, c.include_base)
            if self._window is not None:
                o = self._window.push(o, self._a) if self._started else self._window.reset(o)
            self._started = True
            with self._torch.no_grad():
                pi = self._net(self._torch.from_numpy(o[None])).numpy()[0].astype(float)
            self._a = np.clip(pi, -1.0, 1.0)
            self.last_correction = c.bound * self._a
        vmax = self.params.V_max
        if force:
            return np.clip(self.base.act(x, k, force_target=self.params.F_ref + self.last_correction[0]), -vmax, vmax)
        return np.clip(u_base + self.last_correction, -vmax, vmax)

    def linear_law(self, theta: float, x_op: np.ndarray, y_op: np.ndarray, u_op: np.ndarray,
                   channels: tuple[str, ...]):
        """The linear law at a rest of the loop (``oracle.stability``): the base's law plus the
        correction's slopes, u = u_b + ΔV·π(o), o = [obs(y), x̂, u_b], so with J = ∂π/∂o =
        [J_y | J_x | J_u] (autograd, float64) and u_b = C·z + D·x̂ the loop sees
        C' = C + ΔV·J_u·C, D' = D + ΔV·(J_x + J_u·D) and the measurement through Dy = ΔV·J_y·∂obs/∂y.
        At the rest the base's integrator holds u_op: u_b solves u_b + ΔV·π(o(u_b)) = u_op.
        A window (``history``) or a held correction (``action_repeat`` > 1) has no such law yet.

        The force target (:meth:`_force_law`) enters through the base's setpoint instead."""
        from grasp_twin.oracle.stability import controller_law

        c = self.config
        if c.history or c.action_repeat != 1:
            raise TypeError(f"controller {self.name!r}: no linear law for a residual with a window (history "
                            f"{c.history}) or a held correction (action_repeat {c.action_repeat})")
        base = controller_law(self.base, theta, x_op)
        if c.target == "force":
            return self._force_law(base, theta, x_op, y_op, u_op, channels)
        from grasp_twin.oracle.stability import Linear

        J_y, O_y, J_x, J_u = self._slopes(theta, x_op, y_op, channels, lambda pi: np.asarray(u_op, dtype=float)
                                          - c.delta_v_max * pi)
        D = base.D + (J_x if J_x is not None else 0.0) + J_u @ base.D
        return Linear(base.A, base.B, base.C + J_u @ base.C, D, Dy=J_y @ O_y)

    def _slopes(self, theta: float, x_op: np.ndarray, y_op: np.ndarray, channels: tuple[str, ...], u_b_of):
        """The correction's slopes ∂(bound·π)/∂o at the rest, split as [J_y | J_x | J_u] (J_x None without x̂,
        J_u zero without u_b), and ∂obs/∂y; ``u_b_of(π)`` is the base's voltage in o at the rest given π there
        (iterated to its fixed point: a contraction while bound·|∂π/∂u_b| is small)."""
        from grasp_twin.oracle.stability import constant_reference

        from .policy import float64_copy, network_jacobian

        c = self.config
        ref = constant_reference(theta)
        y_op = np.asarray(y_op, dtype=float)

        def obs_of(y: np.ndarray) -> np.ndarray:
            return observe(Measurement(np.asarray(y, dtype=float), tuple(channels)), 0, ref, self.params.F_ref,
                           self._mask)[0].astype(np.float64)

        O_y = np.column_stack([(obs_of(y_op + e) - obs_of(y_op - e)) / 2.0 for e in np.eye(len(y_op))])
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        net64, torch, obs_op = self._net64, self._torch, obs_of(y_op)

        def o_of(u_b: np.ndarray) -> np.ndarray:
            return np.asarray(residual_observation(obs_op, x_op, u_b, c.include_estimate, c.include_base),
                              dtype=np.float64)

        u_b = u_b_of(np.zeros(c.action_size))
        for _ in range(50):  # the correction at the rest
            with torch.no_grad():
                pi = net64(torch.from_numpy(o_of(u_b)[None])).numpy()[0]
            u_b = u_b_of(np.clip(pi, -1.0, 1.0))
        J = c.bound * network_jacobian(net64, o_of(u_b))
        n_obs, n_x = O_y.shape[0], len(x_op) if c.include_estimate else 0
        J_y, J_x = J[:, :n_obs], (J[:, n_obs:n_obs + n_x] if n_x else None)
        J_u = J[:, n_obs + n_x:] if c.include_base else np.zeros((c.action_size, 2))
        return J_y, O_y, J_x, J_u

    def _force_law(self, base, theta: float, x_op: np.ndarray, y_op: np.ndarray, u_op: np.ndarray,
                   channels: tuple[str, ...]):
        """The force target's law. The base with its setpoint as an input (:func:`setpoint_gains`): z⁺ = A·z +
        B·x̂ + g_z·δF, u = C·z + D·x̂ + g_u·δF. The residual's δF = j·δo, j = ΔF_max·∂π/∂o = [j_y | j_x | j_u],
        o = [obs(y), x̂, u_n] with u_n = C·z + D·x̂ the base's voltage at F_ref (integrators held), so
        δF = j_y·O_y·δy + (j_x + j_u·D)·δx̂ + j_u·C·z and the loop sees A' = A + g_z·j_u·C,
        B' = B + g_z·(j_x + j_u·D), C' = C + g_u·j_u·C, D' = D + g_u·(j_x + j_u·D), the measurement through
        By = g_z·j_y·O_y and Dy = g_u·j_y·O_y. At the rest u_n = u_op − g_u·ΔF (the law is affine in F)."""
        from grasp_twin.oracle.stability import Linear

        g_z, g_u = setpoint_gains(self.base, theta, len(x_op))
        u_op = np.asarray(u_op, dtype=float)
        J_y, O_y, J_x, J_u = self._slopes(theta, x_op, y_op, channels,
                                          lambda pi: u_op - g_u * self.config.delta_f_max * pi[0])
        jx = (J_x if J_x is not None else 0.0) + J_u @ base.D  # (1, n): δF per δx̂
        jz = J_u @ base.C  # (1, n_z): δF per controller state
        jy = J_y @ O_y  # (1, n_y): δF per δy
        gz, gu = g_z[:, None], g_u[:, None]
        return Linear(base.A + gz @ jz, base.B + gz @ jx, base.C + gu @ jz, base.D + gu @ jx, Dy=gu @ jy,
                      By=gz @ jy)


def setpoint_gains(base, theta: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(g_z, g_u): how the base's integrators and voltages move per newton of force setpoint F* − F_ref
    [1/N·(state units), V/N], from its law with the feedforward x_ff + s_x·δF, u_ff + s_u·δF
    (``Feedforward.force_slope``). LQR: u = u_ff − K_x·(x̂ − x_ff) − K_z·z, z⁺ = z + T·(C·x̂ − [F*, θ_ref]), so
    g_u = s_u + K_x·s_x, g_z = −T·e_1. PID: e = x_ff − x̂, v_c = ½(u_ff,1 + u_ff,2) + W_c·e + …,
    z⁺ = z + T·[P_c·e, P_d·e, e_jaw], so g_v = [½(s_u,1 + s_u,2) + W_c·s_x, ½(s_u,1 − s_u,2) + W_d·s_x],
    g_u = [[1, 1], [1, −1]]·g_v, g_z = T·[P_c·s_x, P_d·s_x, 0] (θ-independent: the feedforward is affine)."""
    from grasp_twin.model.dynamics import T_CONTROL
    from grasp_twin.model.names import STATE_NAMES
    from grasp_twin.oracle.lqr import LQRIntegral
    from grasp_twin.oracle.pid import DecoupledPID

    sx, su = base.ff.force_slope()
    if isinstance(base, LQRIntegral):
        return np.array([-T_CONTROL, 0.0]), su + base.K[:, :n] @ sx
    if isinstance(base, DecoupledPID):
        i1, w1, i2, w2 = (STATE_NAMES.index(s) for s in ("theta_m1", "omega_m1", "theta_m2", "omega_m2"))
        Pc, Pd, Qc, Qd = (np.zeros(n) for _ in range(4))
        Pc[[i1, i2]], Pd[[i1, i2]] = (0.5, 0.5), (0.5, -0.5)
        Qc[[w1, w2]], Qd[[w1, w2]] = (0.5, 0.5), (0.5, -0.5)
        (kpc, _, kdc), (kpd, _, kdd) = base.gains_c, base.gains_d
        g_v = np.array([0.5 * (su[0] + su[1]) + (kpc * Pc + kdc * Qc) @ sx,
                        0.5 * (su[0] - su[1]) + (kpd * Pd + kdd * Qd) @ sx])
        return T_CONTROL * np.array([Pc @ sx, Pd @ sx, 0.0]), np.array([[1.0, 1.0], [1.0, -1.0]]) @ g_v
    raise TypeError(f"no force setpoint for the base controller {getattr(base, 'name', base)!r} (lqr or pid)")


__all__ = ["BASES", "TARGETS", "setpoint_gains", "estimator_difference", "estimator_text", "LoadedResidual", "ResidualConfig", "ResidualController", "ResidualEnv", "ResidualError",
           "ResidualSettings", "load_residual", "make_residual_env", "residual_labels", "residual_network",
           "residual_observation", "save_residual"]
