"""An exported policy as a controller of the closed-loop harness.

It is given the harness's state estimate (never the plant's state), maps it through its
design model's measurement function to the channels the env observes, builds the env's
observation from them with :func:`model.env.observe` (one definition), runs the
TorchScript actor on one thread, and returns volts. ``SHIPPED`` is the policy committed
with the repository, used when ``--controller policy`` has no path.

:func:`load_policy` checks a policy before anything runs: the file is TorchScript, the
card (``card.json``, optional) is JSON, and the network matches the card: its input size
is the observation variant's, its parameter count (counted on the loaded network) the
card's, and it maps one observation to two finite voltages. ``PolicySettings`` runs the
check when it is built, so ``--controller policy:PATH`` is refused before an episode starts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, get_args

import numpy as np

from grasp_twin.model.env import ObservationVariant, observation_labels, observation_mask, observe
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.sensors import IdealSensors
from grasp_twin.oracle.harness import check_state
from grasp_twin.model.settings import validate

SHIPPED = Path(__file__).resolve().parent.parent / "policies" / "grasp-td3"


def float64_copy(net):
    """A float64 copy of a TorchScript network, for exact slopes: a ReLU network's slopes change
    within ~1e-5 of an input, below float32's resolution there."""
    import copy
    import warnings

    with warnings.catch_warnings():  # .double() reads each parameter's .grad, which TorchScript warns of
        warnings.simplefilter("ignore", UserWarning)
        return copy.deepcopy(net).double()


def network_jacobian(net64, o: np.ndarray) -> np.ndarray:
    """∂net/∂o of a float64 network (:func:`float64_copy`) at one input o, shape (outputs, inputs)."""
    import torch

    v = torch.from_numpy(np.asarray(o, dtype=np.float64)[None])
    return torch.autograd.functional.jacobian(lambda w: net64(w)[0], v)[:, 0, :].numpy()


class PolicyError(ValueError):
    """A policy file or card that is missing, unreadable, or does not match the network."""


@dataclass(frozen=True)
class LoadedPolicy:
    net: Any
    """The TorchScript actor: observations [physical units] → volts."""
    card: dict[str, Any]
    """The card (empty when the folder has none)."""
    observations: int
    """Input size of the network [entries]."""
    parameters: int
    """Trainable parameters counted on the network [–]."""


def _files(path: Path) -> tuple[Path, Path]:
    if path.is_dir():
        return path / "policy.pt", path / "card.json"
    return path, path.parent / "card.json"


def load_policy(path: str | Path) -> LoadedPolicy:
    """The policy at ``path`` (a folder with ``policy.pt`` and ``card.json``, or the ``.pt`` itself), checked."""
    import torch

    path = Path(path)
    pt, card_file = _files(path)
    if not pt.is_file():
        raise PolicyError(f"no TorchScript policy at {pt}" + ("" if path.exists() else f" ({path} does not exist)"))
    card: dict[str, Any] = {}
    if card_file.exists():
        try:
            card = json.loads(card_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise PolicyError(f"{card_file} is not a JSON card ({exc})") from None
        if not isinstance(card, dict):
            raise PolicyError(f"{card_file} is not a JSON object")
    torch.set_num_threads(1)
    try:
        net = torch.jit.load(str(pt)).eval()
    except Exception as exc:  # noqa: BLE001 (torch raises RuntimeError, ValueError, … for a bad file)
        raise PolicyError(f"{pt} is not a TorchScript policy ({type(exc).__name__})") from None
    variant = card.get("observation", "full")
    if variant not in get_args(ObservationVariant):
        raise PolicyError(f"{card_file}: unknown observation variant {variant!r}; "
                          f"known: {', '.join(get_args(ObservationVariant))}")
    expected = int(observation_mask(variant).sum())
    n_obs = int(net.mean.shape[0]) if hasattr(net, "mean") else None
    if n_obs != expected:
        raise PolicyError(f"{pt} takes {n_obs} observations, but the card's variant {variant!r} has {expected} "
                          f"({', '.join(n for n, _ in observation_labels(variant))})")
    if "observation_size" in card and card["observation_size"] != n_obs:
        raise PolicyError(f"{card_file} gives {card['observation_size']} observations, the network in {pt} "
                          f"takes {n_obs}")
    n_par = sum(int(p.numel()) for p in net.parameters())
    if "parameters" in card and card["parameters"] != n_par:
        raise PolicyError(f"{card_file} gives {card['parameters']} parameters, the network in {pt} has {n_par}")
    with torch.no_grad():
        out = net(torch.zeros(1, n_obs))
    if tuple(out.shape) != (1, 2) or not torch.isfinite(out).all():
        raise PolicyError(f"{pt} maps one observation to {tuple(out.shape)} outputs, not two finite voltages")
    return LoadedPolicy(net, card, n_obs, n_par)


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
    """Folder with ``policy.pt`` and ``card.json`` (or the ``policy.pt`` file itself)."""

    def __post_init__(self) -> None:
        validate(self)
        check_policy(self.path)


class PolicyController:
    name = "policy"

    def __init__(self, params: GraspParams, settings: PolicySettings | None = None) -> None:
        import torch

        self.params = params
        self.settings = settings or PolicySettings()
        policy = load_policy(self.settings.path)
        self.card = policy.card
        self._net = policy.net
        self._torch = torch
        self._mask = observation_mask(self.card.get("observation", "full"))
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

    def observation_jacobian(self) -> tuple[np.ndarray, list[str]]:
        """∂obs/∂x̂, shape (n_obs, n_states), and the entries' names, by the observation's definition
        (:func:`model.env.observe`): a channel is its row of the design model's measurement
        matrix, F_g − F_ref the row of F_g, θ_g − θ_ref that of θ_g; the reference entries do not
        depend on the state. Exact while h is linear (``GraspModel.measure_matrix``)."""
        from grasp_twin.model.dynamics import GraspModel
        from grasp_twin.model.env import observation_labels

        model = GraspModel(self.params)
        if model.measure_matrix is None:
            raise ValueError("the design model's measurement h(x) is not linear; its Jacobian depends on x")
        H = model.measure_matrix
        names = [n for n, _ in observation_labels(self.card.get("observation", "full"))]
        rows = []
        for name in names:
            channel = {"force_err": "F_g", "angle_err": "theta_g"}.get(name, name)
            rows.append(np.zeros(model.nx) if name in ("theta_ref", "theta_ref_rate")
                        else H[model.measurement_index(channel)])
        return np.array(rows, dtype=float), names

    def jacobian(self, x: np.ndarray, k: int) -> np.ndarray:
        """∂u/∂x̂ at the estimate x [V per state unit], shape (2, n_states): the network's Jacobian
        with respect to its observation (autograd, float64 on a copy of the network) times
        :meth:`observation_jacobian`. Call :meth:`reset` first (the reference sets the observation)."""
        if self.reference is None or self._sensors is None:
            raise RuntimeError(f"controller {self.name!r}: call reset(reference, x0) before jacobian(x, k)")
        obs, _ = observe(self._sensors.measure(x), k, self.reference, self.params.F_ref, self._mask)
        if getattr(self, "_net64", None) is None:
            self._net64 = float64_copy(self._net)
        J = network_jacobian(self._net64, obs)
        O, _ = self.observation_jacobian()
        return np.asarray(J, dtype=float) @ O
