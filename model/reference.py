"""The paper's multi-harmonic jaw references (model reference §5), drawn from a seeded generator.

    θ_ref(t) = θ_0 + Σ_{k=1..3} A_k·trig(2π·f_k·t + φ),   trig ∈ {sin, cos}

f_1 ~ U[0.4, 1.0] Hz, f_2 = γ_2·f_1 with γ_2 ~ U[1.5, 2.5), f_3 = γ_3·f_1 with
γ_3 ~ U[2.5, 3.5); A_1 ~ U[0.05, 0.15] rad, A_2 = ρ_2·A_1 with ρ_2 ~ U[0.15, 0.35],
A_3 = ρ_3·A_1 with ρ_3 ~ U[0.03, 0.12]; each A_k's sign flipped with probability ½;
φ ~ U[0, 2π); θ_0 = −Σ A_k. The two families are the sine and the cosine one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np


@dataclass(frozen=True)
class Reference:
    """One multi-harmonic jaw reference."""

    family: Literal["sin", "cos"]
    """Which trigonometric function all three harmonics use."""
    amplitudes: tuple[float, float, float]
    """A_1..A_3, signed [rad]."""
    frequencies: tuple[float, float, float]
    """f_1..f_3 [Hz]."""
    phase: float
    """φ, common to the harmonics [rad]."""
    offset: float
    """θ_0 = −Σ A_k [rad]."""

    def __post_init__(self) -> None:
        if self.family not in ("sin", "cos"):
            raise ValueError(f"reference family must be 'sin' or 'cos', got {self.family!r}")
        for name, unit in (("amplitudes", "rad"), ("frequencies", "Hz")):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(np.isfinite(v) for v in vals):
                raise ValueError(f"reference {name} must be 3 finite values [{unit}], got {vals!r}")
        if any(f <= 0 for f in self.frequencies):
            raise ValueError(f"reference frequencies must be > 0 [Hz], got {self.frequencies!r}")
        for name in ("phase", "offset"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"reference {name} must be finite [rad], got {getattr(self, name)!r}")

    def __call__(self, t: float | np.ndarray) -> np.ndarray:
        """θ_ref at time(s) t [s] → [rad]."""
        t = np.asarray(t, dtype=float)
        trig = np.sin if self.family == "sin" else np.cos
        out = np.full(t.shape, self.offset)
        for a, f in zip(self.amplitudes, self.frequencies):
            out = out + a * trig(2 * np.pi * f * t + self.phase)
        return out

    def rate(self, t: float | np.ndarray) -> np.ndarray:
        """dθ_ref/dt at time(s) t [rad/s]."""
        t = np.asarray(t, dtype=float)
        out = np.zeros(t.shape)
        for a, f in zip(self.amplitudes, self.frequencies):
            w = 2 * np.pi * f
            arg = w * t + self.phase
            out = out + (a * w * np.cos(arg) if self.family == "sin" else -a * w * np.sin(arg))
        return out

    def acceleration(self, t: float | np.ndarray) -> np.ndarray:
        """d²θ_ref/dt² at time(s) t [s] → [rad/s²]."""
        t = np.asarray(t, dtype=float)
        trig = np.sin if self.family == "sin" else np.cos
        out = np.zeros(t.shape)
        for a, f in zip(self.amplitudes, self.frequencies):
            w = 2 * np.pi * f
            out = out - a * w * w * trig(w * t + self.phase)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "family": self.family,
            "amplitudes": list(self.amplitudes),
            "frequencies": list(self.frequencies),
            "phase": self.phase,
            "offset": self.offset,
        }


def sample_reference(rng: np.random.Generator) -> Reference:
    """Draw one reference from the paper's family with the generator ``rng``."""
    family: Literal["sin", "cos"] = "sin" if rng.random() < 0.5 else "cos"
    f1 = rng.uniform(0.4, 1.0)
    freqs = (f1, rng.uniform(1.5, 2.5) * f1, rng.uniform(2.5, 3.5) * f1)
    a1 = rng.uniform(0.05, 0.15)
    amps = np.array([a1, rng.uniform(0.15, 0.35) * a1, rng.uniform(0.03, 0.12) * a1])
    amps *= np.where(rng.random(3) < 0.5, -1.0, 1.0)
    phase = rng.uniform(0.0, 2 * np.pi)
    return Reference(family, (float(amps[0]), float(amps[1]), float(amps[2])), freqs, float(phase), float(-amps.sum()))


def reference_from_seed(seed: int) -> Reference:
    """The reference drawn by ``numpy.random.default_rng(seed)``."""
    return sample_reference(np.random.default_rng(seed))


def reference_starts(seeds: Sequence[int]) -> list[float]:
    """θ_ref(0) [rad] of each seed's reference: where its episode starts."""
    return [float(reference_from_seed(s)(0.0)) for s in seeds]
