"""A policy as data: its weights in a safetensors file, its architecture in its card.

What the toolkit loads from a policy folder runs no code. TorchScript (``policy.pt``) is a
program as well as weights, and PyTorch does not treat it as safe for files from others;
ONNX is a graph for a runtime. Both stay export formats for deployment, written beside the
weights. The toolkit itself reads ``policy.safetensors`` (a header of names, dtypes and
shapes, then raw numbers; its reader parses, never unpickles) and builds the network from the
card's ``architecture``:

    z₀ = (o − mean) / std                       [physical units → –]
    zₖ = act(Wₖ zₖ₋₁ + bₖ),  k = 1 … len(hidden)  act: ReLU or tanh
    p  = W_h z + b_h  (+ W_s z₀ if ``skip``)      the head's pre-activation, z the last zₖ
    u  = low + (tanh(p) + 1)·(high − low)/2     ``output = "box"``  [V]
    u  = tanh(p)                                ``output = "unit"`` ∈ [−1, 1]^outputs
    u  = clamp(p, low, high)                    ``output = "clip"`` [V]

``skip`` (tensor ``skip.weight``, shape (outputs, inputs), no bias: b_h serves) is a linear path
from the scaled input straight to the outputs: a distilled controller whose linear part is a
least-squares fit of its teacher's law (or an LQR gain) W_s, and whose hidden layers learn only
what that law leaves. ``clip`` is the actuator's own saturation at [low, high] (±V_max): near
rest the output is linear in p, so the loop's gain at rest is W_s plus a small network term,
where tanh would bend a linear law by a few tenths of a percent at a few volts. A card without
``skip`` and ``output`` is the network it always was (``skip`` false, ``output`` box).

The bytes are read once: their SHA-256 is compared with the card's before the same bytes
are parsed, so what is checked is what is loaded. The parsed tensors must be exactly the
architecture's (names, shapes, float32, finite); anything else is refused with a
:class:`WeightsError` naming the entry.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

from grasp_twin.model.atomic import atomic_path

if TYPE_CHECKING:
    import torch
    from torch import nn

WEIGHTS = "policy.safetensors"
"""The weights file of a policy folder."""

Activation = Literal["relu", "tanh"]
Output = Literal["box", "unit", "clip"]

MAX_WIDTH = 4096
"""Widest layer a card may name [units]: a 4096² float32 layer is 64 MiB, beyond any policy here."""
MAX_LAYERS = 16
"""Most hidden layers a card may name [–]."""
MAX_BYTES = 256 * 2**20
"""Largest weights file read [bytes] (MAX_LAYERS layers of MAX_WIDTH are far more than any policy)."""


class WeightsError(ValueError):
    """A weights file or architecture that is missing, malformed, or not the card's."""


@dataclass(frozen=True)
class Architecture:
    """The network a card describes (the module docstring's equations)."""

    inputs: int
    """Observation entries o [–]."""
    hidden: tuple[int, ...]
    """Width of each hidden layer [units], input side first."""
    outputs: int
    """Actions [–]: two voltages, or one force setpoint correction."""
    activation: Activation = "relu"
    """The hidden layers' activation."""
    output: Output = "box"
    """``box``: tanh rescaled to [low, high] (buffers ``low``, ``high`` [V]); ``unit``: tanh in [−1, 1];
    ``clip``: the pre-activation clamped to [low, high] [V] (the actuator's saturation)."""
    skip: bool = False
    """A linear path W_s z₀ from the scaled input to the head's pre-activation (``skip.weight``)."""

    def __post_init__(self) -> None:
        sizes = (self.inputs, *self.hidden, self.outputs)
        if any(isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_WIDTH for n in sizes):
            raise WeightsError(
                f"architecture: every size must be an integer in [1, {MAX_WIDTH}] [units], got "
                f"inputs {self.inputs!r}, hidden {list(self.hidden)!r}, outputs {self.outputs!r}"
            )
        if len(self.hidden) > MAX_LAYERS:
            raise WeightsError(f"architecture: at most {MAX_LAYERS} hidden layers, got {len(self.hidden)}")
        for name, value, allowed in (("activation", self.activation, Activation), ("output", self.output, Output)):
            if value not in get_args(allowed):
                raise WeightsError(f"architecture: {name} {value!r} is not one of {', '.join(get_args(allowed))}")
        if not isinstance(self.skip, bool):  # JSON's 0/1 or "false" would silently mean a different network
            raise WeightsError(f"architecture: skip must be true or false, got {self.skip!r}")

    @property
    def bounded(self) -> bool:
        """Whether the network holds the action bounds ``low``, ``high`` [V] (box and clip)."""
        return self.output in ("box", "clip")

    def record(self) -> dict[str, Any]:
        """The card's ``architecture`` entry (JSON); ``skip`` only when true, so a card without
        the skip path reads as it always did."""
        rec = asdict(self) | {"hidden": list(self.hidden)}
        if not self.skip:
            del rec["skip"]
        return rec

    @classmethod
    def from_record(cls, record: Any, where: str) -> Architecture:
        """The architecture of a card's ``architecture`` entry; ``where`` names the card in errors."""
        if not isinstance(record, dict):
            raise WeightsError(f"{where}: no architecture (an object with inputs, hidden, outputs)")
        unknown = set(record) - {"inputs", "hidden", "outputs", "activation", "output", "skip"}
        if unknown or not {"inputs", "hidden", "outputs"} <= set(record):
            raise WeightsError(
                f"{where}: the architecture needs inputs, hidden and outputs (and may give activation, "
                f"output and skip); got {sorted(record)}"
            )
        hidden = record["hidden"]
        if not isinstance(hidden, list):
            raise WeightsError(f"{where}: architecture hidden must be a list of widths [units], got {hidden!r}")
        values: dict[str, Any] = record | {"hidden": tuple(hidden)}
        try:
            return cls(**values)
        except WeightsError as exc:
            raise WeightsError(f"{where}: {exc}") from None


def network(arch: Architecture) -> nn.Module:
    """The torch module of ``arch``, in evaluation mode, with zero weights and unit scalers.
    Its layout (``encoder._layers``, ``head``, buffers ``mean``, ``std``, ``low``, ``high``) is the
    exported actor's, which :mod:`learning.cexport` reads; with ``skip`` it has a bias-free Linear
    ``skip`` as well, and ``output`` names the output kind."""
    # torch on first use (seconds to import): the architecture checks and card readers run without it
    import torch
    from torch import nn

    act = {"relu": nn.ReLU, "tanh": nn.Tanh}[arch.activation]
    layers: list[nn.Module] = []
    width = arch.inputs
    for h in arch.hidden:
        layers += [nn.Linear(width, h), act()]
        width = h

    class Encoder(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self._layers = nn.Sequential(*layers)

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            out: torch.Tensor = self._layers(z)
            return out

    class Actor(nn.Module):
        mean: torch.Tensor
        std: torch.Tensor
        low: torch.Tensor
        high: torch.Tensor

        def __init__(self) -> None:
            super().__init__()
            self.encoder = Encoder()
            self.head = nn.Linear(width, arch.outputs)
            self.register_buffer("mean", torch.zeros(arch.inputs))
            self.register_buffer("std", torch.ones(arch.inputs))
            self.output = arch.output
            """The output kind (plain Python: tracing and ONNX export take its branch as a constant)."""
            self.skip = nn.Linear(arch.inputs, arch.outputs, bias=False) if arch.skip else None
            if arch.bounded:
                self.register_buffer("low", -torch.ones(arch.outputs))
                self.register_buffer("high", torch.ones(arch.outputs))

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            z0 = (obs - self.mean) / self.std
            # a card without skip or clip: the same operations in the same order as ever, its volts bit-identical
            pre = self.head(self.encoder(z0))
            if self.skip is not None:
                pre = pre + self.skip(z0)
            if self.output == "clip":
                return torch.clamp(pre, self.low, self.high)
            z = torch.tanh(pre)
            if self.output == "box":
                return self.low + (z + 1.0) * 0.5 * (self.high - self.low)
            return z

    for p in (net := Actor()).parameters():
        p.requires_grad_(False)
    return net.eval()


def from_layers(
    layers: Iterable[nn.Module],
    head: nn.Module,
    mean: torch.Tensor,
    std: torch.Tensor,
    low: torch.Tensor | None = None,
    high: torch.Tensor | None = None,
    skip: nn.Module | None = None,
    clip: bool = False,
) -> tuple[nn.Module, Architecture]:
    """A :func:`network` holding a trained actor's numbers, and its architecture: ``layers`` the
    hidden Linear/activation pairs, ``head`` the last Linear layer, ``mean`` and ``std`` the input
    scalers, ``low`` and ``high`` [V] the action bounds (None: output ``unit``), ``skip`` a bias-free
    Linear layer from the scaled input to the outputs (None: no skip path), ``clip``: the output
    clamps the head to [low, high] (output ``clip``) rather than rescaling its tanh (``box``).
    A layer it cannot describe is refused."""
    from torch import nn

    layers = list(layers)
    kinds: dict[type[nn.Module], Activation] = {nn.ReLU: "relu", nn.Tanh: "tanh"}
    state: dict[str, torch.Tensor] = {}
    hidden: list[int] = []
    acts: set[Activation] = set()
    for i in range(0, len(layers), 2):
        lin, act = layers[i], layers[i + 1] if i + 1 < len(layers) else None
        if not isinstance(lin, nn.Linear) or act is None or type(act) not in kinds:
            raise WeightsError(
                f"layers {i}, {i + 1} are {type(lin).__name__}, {type(act).__name__}: a policy file "
                "holds Linear layers each followed by ReLU or Tanh"
            )
        hidden.append(lin.out_features)
        acts.add(kinds[type(act)])
        state |= {f"encoder._layers.{i}.weight": lin.weight, f"encoder._layers.{i}.bias": lin.bias}
    if len(acts) > 1:
        raise WeightsError(f"the hidden layers mix activations {sorted(acts)}: a policy file holds one")
    if not isinstance(head, nn.Linear):
        raise WeightsError(f"the last layer is a {type(head).__name__}, not a Linear layer")
    state |= {"head.weight": head.weight, "head.bias": head.bias, "mean": mean, "std": std}
    if (low is None) != (high is None):
        raise WeightsError("the action box needs both low and high [V], or neither (output unit)")
    if clip and low is None:
        raise WeightsError("the clip output clamps to low and high [V]: it needs both")
    if low is not None and high is not None:
        state |= {"low": low, "high": high}
    if skip is not None:
        if not isinstance(skip, nn.Linear) or skip.bias is not None:
            raise WeightsError(
                f"the skip path is a {type(skip).__name__}"
                f"{' with a bias' if isinstance(skip, nn.Linear) else ''}: a policy file holds a bias-free "
                "Linear layer there (the head's bias serves)"
            )
        state |= {"skip.weight": skip.weight}
    arch = Architecture(
        int(mean.shape[0]),
        tuple(hidden),
        int(head.out_features),
        acts.pop() if acts else "relu",
        "unit" if low is None else "clip" if clip else "box",
        skip is not None,
    )
    net = network(arch)
    load_state(net, {k: v.detach().to("cpu", copy=True).float() for k, v in state.items()}, "the trained actor")
    return net, arch


def from_module(module: Any) -> tuple[nn.Module, Architecture]:
    """:func:`from_layers` of a module laid out as :func:`network`'s (``encoder._layers``, ``head``,
    buffers ``mean``, ``std`` and, for the box and clip outputs, ``low``, ``high``; optionally
    ``skip`` and ``output``; a module without ``output`` is a box, or unit without bounds)."""
    return from_layers(
        module.encoder._layers,
        module.head,
        module.mean,
        module.std,
        getattr(module, "low", None),
        getattr(module, "high", None),
        getattr(module, "skip", None),
        getattr(module, "output", None) == "clip",
    )


def load_state(net: nn.Module, tensors: dict[str, Any], where: str) -> None:
    """Put ``tensors`` into ``net``: exactly its entries, shapes and float32, every value finite."""
    import torch

    want = net.state_dict()
    missing, extra = sorted(set(want) - set(tensors)), sorted(set(tensors) - set(want))
    if missing or extra:
        raise WeightsError(
            f"{where} does not hold the card's architecture: "
            + "; ".join(
                s
                for s in (
                    f"missing {', '.join(missing)}" if missing else "",
                    f"unexpected {', '.join(extra)}" if extra else "",
                )
                if s
            )
        )
    for name in want:  # the network's order, not the file's: the first mismatch named is the same every run
        t = tensors[name]
        if tuple(t.shape) != tuple(want[name].shape) or t.dtype != torch.float32:
            raise WeightsError(
                f"{where}: {name} is {t.dtype} {tuple(t.shape)}, the architecture needs float32 "
                f"{tuple(want[name].shape)}"
            )
        if not bool(torch.isfinite(t).all()):
            raise WeightsError(f"{where}: {name} holds a non-finite value")
    net.load_state_dict(tensors, strict=True)


def write_weights(path: str | Path, net: nn.Module) -> None:
    """Write ``net``'s state to ``path`` in the safetensors format (not atomic: :func:`save_weights` is)."""
    from safetensors.torch import save

    # the bytes, written by Python: the file keeps the permissions atomic_path gave it
    Path(path).write_bytes(
        save(
            {k: v.contiguous() for k, v in net.state_dict().items()},
            metadata={"format": "grasp_twin policy weights; architecture in card.json"},
        )
    )


def save_weights(folder: str | Path, net: nn.Module) -> Path:
    """Write ``net``'s state as ``folder/policy.safetensors`` (atomically); returns the path."""
    path = Path(folder) / WEIGHTS
    with atomic_path(path, suffix=".safetensors") as tmp:
        write_weights(tmp, net)
    return path


def read_weights(path: Path, arch: Architecture, digest: str | None, where: str) -> nn.Module:
    """The network of ``arch`` filled from the safetensors file ``path``, whose bytes must have the
    SHA-256 ``digest`` (None: not checked, for a file this process just wrote)."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    if not path.is_file():
        raise WeightsError(f"no {path.name} in {path.parent}")
    if path.stat().st_size > MAX_BYTES:
        raise WeightsError(f"{path} is {path.stat().st_size} bytes, beyond the {MAX_BYTES}-byte bound of a policy")
    data = path.read_bytes()
    if digest is not None and (got := hashlib.sha256(data).hexdigest()) != digest:
        raise WeightsError(
            f"{path} is not the file its card describes (SHA-256 {got[:12]}…, {where} records "
            f"{str(digest)[:12]}…): refused before reading it"
        )
    try:
        tensors = load(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise WeightsError(f"{path} is not a safetensors file ({exc})") from None
    net = network(arch)
    load_state(net, tensors, str(path))
    return net


def load_weights(folder: str | Path, card: dict[str, Any], where: str) -> tuple[nn.Module, Architecture]:
    """The network of a policy folder and its architecture: ``card["architecture"]`` built by
    :func:`network`, filled from ``policy.safetensors`` once its bytes match the card's digest (a
    card must record one). ``where`` names the card in errors."""
    arch = Architecture.from_record(card.get("architecture"), where)
    recorded = card.get("digests")
    digest = recorded.get(WEIGHTS) if isinstance(recorded, dict) else None
    if not isinstance(digest, str):
        raise WeightsError(f"{where} records no SHA-256 of {WEIGHTS}: refused (a card names the weights it describes)")
    return read_weights(Path(folder) / WEIGHTS, arch, digest, where), arch


__all__ = [
    "MAX_BYTES",
    "MAX_LAYERS",
    "MAX_WIDTH",
    "WEIGHTS",
    "Architecture",
    "WeightsError",
    "from_layers",
    "from_module",
    "load_state",
    "load_weights",
    "network",
    "read_weights",
    "save_weights",
    "write_weights",
]
