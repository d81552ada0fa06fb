"""An exported policy as a controller of the closed-loop harness.

It is given the harness's state estimate (never the plant's state), maps it through its
design model's measurement function to the channels the env observes, builds the env's
observation from them with :func:`model.task.env.observe` (one definition), runs the
actor on one thread, and returns volts. ``SHIPPED`` is the default policy committed with the
repository, used when ``--controller policy`` has no path (``PAPER_POLICY`` the paper's pipeline's).

:func:`load_policy` checks a policy before anything runs, and runs nothing from its folder:
the card (``card.json``) is a JSON object; the network is built from the card's
``architecture`` and filled from ``policy.safetensors`` once the file's SHA-256 is the card's
(:mod:`learning.weights`); it maps observations to two voltages; its input size is the
observation variant's (or, with a ``history`` of k, the window's: k·(observations + 2)) and its
parameter count the card's. ``PolicySettings`` runs the check when it is built, so
``--controller policy:PATH`` is refused before an episode starts.

A windowed policy (card ``history`` k ≥ 1, trained on :class:`model.task.wrappers.HistoryObservation`'s
windows) reads what the env gave it: the sensors' measurement, not the estimate. Its controller
declares ``wants_measurement``, builds the observation from the measurement y_k with
:func:`model.task.env.observe` and keeps the window with :class:`model.task.history.Window`: each slot the
observation and the voltage that led to it, saturated at ±V_max as the env's action space clips
it; at reset every slot holds the first observation and 0 V, as the wrapper's.

A policy distilled with optional inputs (card ``controller_inputs``, :mod:`learning.distil_inputs`:
the previous applied voltage, the integrals of the force and angle errors) reads the observation
followed by those entries, which the controller keeps as its own states (:class:`ControllerState`),
told the voltage applied where it does not choose it (:meth:`PolicyController.applied`, the DAgger
mixture). Its linear law has them as states (:meth:`PolicyController.linear_law`), so ``grasp
analyze`` linearises its loop with them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, get_args

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.sensors import IdealSensors, Measurement
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import validate
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.model.task.env import (
    ObservationVariant,
    observation_labels,
    observation_mask,
    observation_matrix,
    observe,
)
from grasp_twin.model.task.history import Window
from grasp_twin.oracle.harness import NotReset, check_state

from .distil_inputs import ERRORS, ControllerState, check_inputs, input_labels, start_voltage
from .weights import WEIGHTS, WeightsError, load_weights

SHIPPED = Path(__file__).resolve().parent.parent / "policies" / "grasp-distil"
"""The default ``policy``: the QP-MPC distilled by DAgger (``grasp train distil``)."""
PAPER_POLICY = SHIPPED.parent / "grasp-td3"
"""The paper's pipeline: CMA-ES data, offline IQL, then IQL online."""


def float64_copy(net):
    """A float64 copy of a network, for exact slopes: a ReLU network's slopes change
    within ~1e-5 of an input, below float32's resolution there."""
    import copy

    return copy.deepcopy(net).double()


def network_jacobian(net64, o: np.ndarray) -> np.ndarray:
    """∂net/∂o of a float64 network (:func:`float64_copy`) at one input o, shape (outputs, inputs)."""
    import torch

    v = torch.from_numpy(np.asarray(o, dtype=np.float64)[None])
    return torch.autograd.functional.jacobian(lambda w: net64(w)[0], v)[:, 0, :].numpy()


def rest_observation(
    mask: np.ndarray, F_ref: float, theta: float, channels: tuple[str, ...], feedforward: Feedforward | None = None
):
    """y ↦ the env's observation (:func:`model.task.env.observe`, float64) of a measurement of ``channels``
    with the reference held at θ [rad]: what a controller reads at a rest of its loop (the linear laws);
    ``feedforward`` the design model's steady motion, for the "tracking" variant."""
    from grasp_twin.oracle.stability import constant_reference

    ref = constant_reference(theta)
    return lambda y: observe(
        Measurement(np.asarray(y, dtype=float), tuple(channels)), 0, ref, F_ref, mask, feedforward
    )[0].astype(np.float64)


def observation_slopes(obs_of, y_op: np.ndarray) -> np.ndarray:
    """∂o/∂y of :func:`rest_observation`'s map at y_op, by central differences of unit steps (exact:
    the observation is affine in the measurement)."""
    y_op = np.asarray(y_op, dtype=float)
    return np.column_stack([(obs_of(y_op + e) - obs_of(y_op - e)) / 2.0 for e in np.eye(len(y_op))])


class PolicyError(ValueError):
    """A policy file or card that is missing, unreadable, or does not match the network."""


@dataclass(frozen=True)
class LoadedPolicy:
    net: Any
    """The actor (:func:`learning.weights.network`): observations [physical units] → volts."""
    card: dict[str, Any]
    """The card (empty when the folder has none)."""
    observations: int
    """Input size of the network [entries]."""
    parameters: int
    """Trainable parameters counted on the network [–]."""


def _files(path: Path) -> tuple[Path, Path]:
    """The folder's weights file and card (``path``: the folder, or a file in it)."""
    folder = path if path.is_dir() else path.parent
    return folder / WEIGHTS, folder / "card.json"


def read_card(card_file: Path, error: type[ValueError] = ValueError) -> dict[str, Any]:
    """A policy folder's card: a JSON object of at most 16 MiB, else ``error`` naming what is wrong."""
    if not card_file.is_file():
        raise error(f"no card at {card_file} (a policy folder holds {WEIGHTS} and card.json)")
    if card_file.stat().st_size > 16 * 2**20:
        raise error(f"{card_file} is {card_file.stat().st_size} bytes, beyond the 16 MiB bound of a card")
    try:
        card = json.loads(card_file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{card_file} is not a JSON card ({exc})") from None
    if not isinstance(card, dict):
        raise error(f"{card_file} is not a JSON object")
    return card


def load_policy(path: str | Path) -> LoadedPolicy:
    """The policy at ``path`` (a folder with ``policy.safetensors`` and ``card.json``, or a file in it),
    checked. Nothing in the folder is executed: TorchScript and ONNX files there are exports, not read."""
    import torch

    path = Path(path)
    weights, card_file = _files(path)
    if not path.exists():
        raise PolicyError(f"no policy at {path} (it does not exist)")
    if path.is_file() and path.name != WEIGHTS:
        raise PolicyError(f"{path} is a file: a policy is a folder with {WEIGHTS} and card.json (or its {WEIGHTS})")
    if not weights.is_file():
        legacy = weights.with_name("policy.pt").is_file()
        raise PolicyError(
            f"no {WEIGHTS} in {weights.parent}"
            + (
                ": its policy.pt is TorchScript, a program the toolkit does not load from a folder (it can run code); "
                "`grasp export --run RUN` writes the weights from the run's checkpoint"
                if legacy
                else ""
            )
        )
    card = read_card(card_file, PolicyError)
    torch.set_num_threads(1)
    try:
        net, arch = load_weights(weights.parent, card, str(card_file))
    except WeightsError as exc:
        raise PolicyError(str(exc)) from None
    if not arch.bounded or arch.outputs != 2:  # box or clip: both hold low and high, checked below
        raise PolicyError(
            f'{card_file}: a policy maps observations to two voltages in [low, high] (output "box" or '
            f'"clip", outputs 2); the architecture gives {arch.outputs} {arch.output!r} outputs'
        )
    variant = card.get("observation", "full")
    if variant not in get_args(ObservationVariant):
        raise PolicyError(
            f"{card_file}: unknown observation variant {variant!r}; known: {', '.join(get_args(ObservationVariant))}"
        )
    history = card.get("history", 0)
    if isinstance(history, bool) or not isinstance(history, int) or history < 0:
        raise PolicyError(f"{card_file}: history must be a window length ≥ 0 [agent steps], got {history!r}")
    n_slot = int(observation_mask(variant).sum())
    extra = _controller_inputs(card, str(card_file))
    if extra and (history or variant != "tracking"):
        raise PolicyError(
            f"{card_file}: controller_inputs {list(extra)} follow the memoryless 'tracking' observation; "
            f"the card gives the variant {variant!r} with a history of {history}"
        )
    expected = n_slot * (history or 1) + 2 * history + len(input_labels(extra))
    n_obs = arch.inputs
    if n_obs != expected:
        window = f" in a window of {history} (each + 2 voltages)" if history else ""
        raise PolicyError(
            f"{weights} takes {n_obs} observations, but the card's variant {variant!r} has {n_slot}"
            f"{window}: {expected} ({', '.join(n for n, _ in observation_labels(variant) + input_labels(extra))})"
        )
    if "observation_size" in card and card["observation_size"] != n_obs:
        raise PolicyError(
            f"{card_file} gives {card['observation_size']} observations, the network in {weights} takes {n_obs}"
        )
    n_par = sum(int(p.numel()) for p in net.parameters())
    if "parameters" in card and card["parameters"] != n_par:
        raise PolicyError(f"{card_file} gives {card['parameters']} parameters, the network in {weights} has {n_par}")
    if not bool((net.std > 0).all()) or not bool((net.high > net.low).all()):
        raise PolicyError(f"{weights}: the input divisor std must be positive and high > low [V]")
    return LoadedPolicy(net, card, n_obs, n_par)


def _controller_inputs(card: dict[str, Any], where: str) -> tuple[str, ...]:
    """The card's ``controller_inputs`` (none: ()), or PolicyError naming the bad value."""
    from grasp_twin.model.settings import SettingError

    raw = card.get("controller_inputs", [])
    if not isinstance(raw, list) or not all(isinstance(n, str) for n in raw):
        raise PolicyError(f"{where}: controller_inputs must be a list of input names, got {raw!r}")
    try:
        return check_inputs(raw, f"{where}: controller_inputs")
    except SettingError as exc:
        raise PolicyError(str(exc)) from None


@lru_cache(maxsize=8)
def _checked(path: str, stamp: tuple) -> None:
    load_policy(path)


def check_policy(path: str | Path) -> None:
    """:func:`load_policy`'s checks, once per file version (settings are built in every worker)."""
    pt, card = _files(Path(path))
    stamp = tuple((f.stat().st_mtime_ns, f.stat().st_size) if f.exists() else None for f in (pt, card))
    _checked(str(path), stamp)


@dataclass(frozen=True)
class PolicySettings:
    path: str = str(SHIPPED)
    """Folder with ``policy.safetensors`` and ``card.json`` (or a file in it)."""

    def __post_init__(self) -> None:
        validate(self)
        check_policy(self.path)


class PolicyController:
    name = "policy"
    wants_measurement = False
    """True (set per instance) for a windowed policy: it reads the sensors' measurement (module docstring)."""

    def __init__(self, params: GraspParams, settings: PolicySettings | None = None, network=None) -> None:
        """``network``: an actor (observations → volts, a torch module) with its card (``card``
        the observation variant and history) instead of a folder's: a learner in training
        (:mod:`learning.selection`); ``settings`` are then not read."""
        import torch

        self.params = params
        if network is None:
            self.settings = settings or PolicySettings()
            policy = load_policy(self.settings.path)
            self.card, self._net = policy.card, policy.net
        else:
            self._net, self.card = network
        self._torch = torch
        variant = self.card.get("observation", "full")
        self._mask = observation_mask(variant)
        self._ff = Feedforward(params) if variant == "tracking" else None  # the design model's, as the env's
        self.history = int(self.card.get("history", 0))
        """Window length k of a windowed policy [agent steps]; 0: it reads the estimate."""
        self.wants_measurement = self.history > 0
        self._window = Window(self.history, int(self._mask.sum()), 2) if self.history else None
        self._u = np.zeros(2)  # the latest voltage, saturated: the next slot's action entry
        self._started = False
        self.inputs = _controller_inputs(self.card, "the policy's card")
        """The optional inputs after the observation (:mod:`learning.distil_inputs`); (): memoryless."""
        self._state = ControllerState(self.inputs, params.V_max) if self.inputs else None
        names = [n for n, _ in observation_labels(variant)]
        self._error_at = [names.index(e) for e in ERRORS] if self.inputs else []
        self._errors = np.zeros(2)  # e_k of the latest observation [N, rad]: the integrals' next increment
        self.reference: Reference | None = None
        self._sensors: IdealSensors | None = None

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        from grasp_twin.model.symbolic.dynamics import GraspModel

        if self._sensors is None:
            self._sensors = IdealSensors(GraspModel(self.params))
        check_state(self.name, x0)
        self.reference = reference
        self._u = np.zeros(2)
        self._started = False
        if self._state is not None:
            self._state.reset(start_voltage(self.params, reference))
            self._u = self._state.u_prev.copy()

    def act(self, x: np.ndarray, k: int, y: Measurement | None = None) -> np.ndarray:
        if self.reference is None or self._sensors is None:
            raise NotReset(self.name)
        if self._window is None:
            obs, _ = observe(self._sensors.measure(x), k, self.reference, self.params.F_ref, self._mask, self._ff)
            if self._state is not None:
                if self._started:  # to this step: the previous step's errors and applied voltage
                    self._state.advance(self._errors, self._u)
                self._started = True
                self._errors = obs[self._error_at].astype(float)
                obs = np.concatenate([obs, self._state.entries().astype(np.float32)])
        else:
            if not isinstance(y, Measurement):
                raise TypeError(
                    f"controller {self.name!r} (a window of {self.history}) reads the measurement: call "
                    f"act(x, k, y) with the sensors' Measurement y, got {type(y).__name__}"
                )
            o, _ = observe(y, k, self.reference, self.params.F_ref, self._mask, self._ff)
            obs = self._window.push(o, self._u) if self._started else self._window.reset(o)
            self._started = True
        with self._torch.no_grad():
            u = self._net(self._torch.from_numpy(obs[None])).numpy()[0].astype(float)
        vmax = self.params.V_max
        self._u = np.clip(u, -vmax, vmax)
        return u

    def applied(self, u: np.ndarray) -> None:
        """The voltages the loop applied this step where another controller chose them (the DAgger
        mixture): the previous action and the integrals' anti-windup follow what the plant got. A
        windowed policy keeps its own voltages in its window (as it ran alone)."""
        if self._state is not None:
            vmax = self.params.V_max
            self._u = np.clip(np.asarray(u, dtype=float), -vmax, vmax)

    def observation_jacobian(self) -> tuple[np.ndarray, list[str]]:
        """∂obs/∂x̂, shape (n_obs, n_states), and the entries' names, by the observation's definition
        (:func:`model.task.env.observe`): a channel is its row of the design model's measurement
        matrix, F_g − F_ref the row of F_g, θ_g − θ_ref that of θ_g, a deviation that of its
        channel (its steady-motion value moves with the reference only); the reference entries do not depend on
        the state. Exact while h is linear (``GraspModel.measure_matrix``)."""
        from grasp_twin.model.symbolic.dynamics import GraspModel

        variant = self.card.get("observation", "full")
        names = [n for n, _ in observation_labels(variant)]
        return observation_matrix(GraspModel(self.params), variant), names

    def jacobian(self, x: np.ndarray, k: int) -> np.ndarray:
        """∂u/∂x̂ at the estimate x [V per state unit], shape (2, n_states): the network's Jacobian
        with respect to its observation (autograd, float64 on a copy of the network) times
        :meth:`observation_jacobian`. Call :meth:`reset` first (the reference sets the observation)."""
        if self.reference is None or self._sensors is None:
            raise RuntimeError(f"controller {self.name!r}: call reset(reference, x0) before jacobian(x, k)")
        if self._state is not None:
            raise TypeError(
                f"controller {self.name!r} reads its own states {list(self.inputs)}: its law is linear_law, "
                "not the memoryless jacobian(x, k)"
            )
        obs, _ = observe(self._sensors.measure(x), k, self.reference, self.params.F_ref, self._mask, self._ff)
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        J = network_jacobian(self._net64, obs)
        O, _ = self.observation_jacobian()
        return np.asarray(J, dtype=float) @ O

    # --- a windowed policy's linear law (oracle.stability) ----------------------------------
    def _window_at(self, o: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.tile(np.concatenate([np.asarray(o, np.float64), np.asarray(u, np.float64)]), self.history)

    def _obs_of(self, theta: float, channels: tuple[str, ...]):
        return rest_observation(self._mask, self.params.F_ref, theta, channels, self._ff)

    @property
    def rest_output(self):
        """For a windowed policy, :meth:`_rest_output` (``oracle.stability.rest_point`` finds its rest
        with it); None for a memoryless one, whose rest is found through act()."""
        return self._rest_output if self._window is not None else None

    @property
    def linear_law(self):
        """For a windowed policy, :meth:`_window_law`, for one with controller inputs :meth:`_inputs_law`
        (``oracle.stability.controller_law``); None for a memoryless one, whose law is :meth:`jacobian`."""
        if self._state is not None:
            return self._inputs_law
        return self._window_law if self._window is not None else None

    @property
    def law_reads_voltage(self) -> bool:
        """Whether :attr:`linear_law` is given the rest's voltages too (a policy with controller inputs:
        its previous action rests there, and its integrals where it holds them)."""
        return self._state is not None

    @property
    def integral_action(self) -> bool:
        """Whether its loop rests with the errors at zero (the integrals' rest), at (θ_ref, F_ref)."""
        return "error_integrals" in self.inputs

    @property
    def held_output(self):
        """For a policy whose previous action is its only state, :meth:`_held_output`
        (``oracle.stability.rest_point`` finds its rest with it); None otherwise."""
        return self._held_output if self.inputs == ("previous_action",) else None

    def _input_at(self, theta: float, x: np.ndarray, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The student's input (float64) at the estimate x with the reference held at θ [rad], the previous
        voltage u [V] and the integrals z [N·s, rad·s]."""
        from grasp_twin.oracle.stability import constant_reference

        assert self._sensors is not None
        o = observe(self._sensors.measure(x), 0, constant_reference(theta), self.params.F_ref, self._mask, self._ff)[0]
        parts = {"previous_action": np.asarray(u, float), "error_integrals": np.asarray(z, float)}
        return np.concatenate([o.astype(np.float64), *(parts[n] for n in self.inputs)])

    def _net_at(self, w: np.ndarray) -> np.ndarray:
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        with self._torch.no_grad():
            return self._net64(self._torch.from_numpy(w[None])).numpy()[0]

    def _held_output(self, theta: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The voltages at the estimate x with the previous voltage u: at a rest of its loop they equal u."""
        self._ensure_sensors()
        return self._net_at(self._input_at(theta, x, u, np.zeros(2)))

    def _ensure_sensors(self) -> None:
        if self._sensors is None:
            from grasp_twin.model.symbolic.dynamics import GraspModel

            self._sensors = IdealSensors(GraspModel(self.params))

    def rest_integrals(self, theta: float, x: np.ndarray, u: np.ndarray, iterations: int = 100) -> np.ndarray:
        """The integrals z [N·s, rad·s] at which the network holds u at the rest x (errors zero there):
        π(o(x), u, z) = u, by Newton from z = 0 (the network's slopes in z by autograd), each step halved
        until it reduces the residual (a full step overshoots where the tanh layers bend). The network
        may hold u at more than one z; this is the one Newton reaches from zero."""
        from grasp_twin.oracle.stability import NoRestPoint

        self._ensure_sensors()
        at = len(input_labels(self.inputs)) - 2 + int(self._mask.sum())  # the integrals are the last entries
        u = np.asarray(u, float)

        def residual(z: np.ndarray) -> np.ndarray:
            return self._net_at(self._input_at(theta, x, u, z)) - u

        z = np.zeros(2)
        r = residual(z)
        for _ in range(iterations):
            if np.max(np.abs(r)) < 1e-9:
                return z
            Jz = network_jacobian(self._net64, self._input_at(theta, x, u, z))[:, at : at + 2]
            try:
                dz = np.linalg.solve(Jz, r)
            except np.linalg.LinAlgError:
                break
            for _half in range(14):  # the shortest step is taken if none reduces it (out of a shallow dip)
                r_new = residual(z - dz)
                if np.linalg.norm(r_new) < np.linalg.norm(r):
                    break
                dz = dz / 2
            z, r = z - dz, r_new
        raise NoRestPoint(
            f"controller {self.name!r}: no integrals found at which it holds the rest at θ_ref = {theta:.4g} rad "
            f"(the voltages {np.abs(r).max():.3g} V from the holding ones {np.round(u, 4).tolist()} V)"
        )

    def _inputs_law(self, theta: float, x_op: np.ndarray, u_op: np.ndarray):
        """The linear law of a policy with controller inputs at the rest (x_op, u_op), its states
        s = [u_{k−1}; z] (those present): with J = ∂π/∂w split into J_o (the observation's entries), J_u,
        J_z, and O = ∂o/∂x̂, E its errors' rows,

            u = J_o·O·x̂ + J_u·u_{k−1} + J_z·z,   u_{k−1}⁺ = u,   z⁺ = z + Δt·E·x̂

        (unsaturated: integration running; the previous voltage the unsaturated one)."""
        from grasp_twin.model.symbolic.dynamics import T_CONTROL
        from grasp_twin.oracle.stability import Linear

        self._ensure_sensors()
        z_op = self.rest_integrals(theta, x_op, u_op) if self.integral_action else np.zeros(2)
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        J = network_jacobian(self._net64, self._input_at(theta, x_op, u_op, z_op))
        O, names = self.observation_jacobian()
        n_o, nx = O.shape
        D = J[:, :n_o] @ O
        C = J[:, n_o:]
        n_c = C.shape[1]
        A, B = np.zeros((n_c, n_c)), np.zeros((n_c, nx))
        at = 0
        for name in self.inputs:
            if name == "previous_action":
                A[at : at + 2], B[at : at + 2] = C, D
            else:
                A[at : at + 2, at : at + 2] = np.eye(2)
                B[at : at + 2] = T_CONTROL * O[[names.index(e) for e in ERRORS]]
            at += 2
        return Linear(A, B, C, D)

    def _rest_output(self, theta: float, y: np.ndarray, u: np.ndarray, channels: tuple[str, ...]) -> np.ndarray:
        """The voltages of a windowed policy whose every slot holds (o(y), u) with the reference held
        at θ [rad]: at a rest of its loop they equal u."""
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        w = self._window_at(self._obs_of(theta, channels)(y), u)
        with self._torch.no_grad():
            return self._net64(self._torch.from_numpy(w[None])).numpy()[0]

    def _window_law(
        self, theta: float, x_op: np.ndarray, y_op: np.ndarray, u_op: np.ndarray, channels: tuple[str, ...]
    ):
        """A windowed policy's linear law at a rest (every slot (o_op, u_op)): its state is the
        window's past, z = [o_{t−k+1}, …, o_{t−1}, a_{t−k}, …, a_{t−1}], and with J = ∂π/∂w
        split by slot (J_o,i, J_a,i; oldest first; autograd, float64) and O_y = ∂o/∂y,

            u_t = Σ_{i<k−1} J_o,i·o_{t−k+1+i} + Σ_{i<k} J_a,i·a_{t−k+i} + J_o,k−1·O_y·y_t,
            z⁺ = shift(z) with o_t = O_y·y_t and a_t = u_t appended.

        It reads the measurement only (D = 0 on x̂); unsaturated (the window keeps the saturated
        voltage)."""
        from grasp_twin.oracle.stability import Linear

        obs_of = self._obs_of(theta, channels)
        y_op = np.asarray(y_op, dtype=float)
        O_y = observation_slopes(obs_of, y_op)
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        J = network_jacobian(self._net64, self._window_at(obs_of(y_op), u_op))
        k, n_o, m = self.history, O_y.shape[0], 2
        slot = n_o + m
        Jo = [J[:, i * slot : i * slot + n_o] for i in range(k)]
        Ja = [J[:, i * slot + n_o : (i + 1) * slot] for i in range(k)]
        no, na = n_o * (k - 1), m * k  # states: the k − 1 older observations, then the k past voltages
        C = np.hstack([*Jo[:-1], *Ja]) if k > 1 else np.hstack(Ja)
        Dy = Jo[-1] @ O_y
        A, By = np.zeros((no + na, no + na)), np.zeros((no + na, len(y_op)))
        for i in range(k - 2):  # the observations move one slot older
            A[i * n_o : (i + 1) * n_o, (i + 1) * n_o : (i + 2) * n_o] = np.eye(n_o)
        if k > 1:
            By[no - n_o : no] = O_y  # o_t enters the newest observation slot
        for i in range(k - 1):  # the voltages move one slot older
            A[no + i * m : no + (i + 1) * m, no + (i + 1) * m : no + (i + 2) * m] = np.eye(m)
        A[no + na - m :] = C  # a_t = u_t
        By[no + na - m :] = Dy
        return Linear(A, np.zeros((no + na, len(x_op))), C, np.zeros((2, len(x_op))), Dy=Dy, By=By)
