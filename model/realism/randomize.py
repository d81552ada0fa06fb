"""Randomised plants: a seeded distribution of parameters around a preset.

Each parameter's spread comes from the confidence its source states in the parameter table
(``GraspParams`` field metadata ``source`` ends with a parenthesised word, e.g. "(low)",
"(med–high)")::

    confidence   relative spread s      factor range [1/(1+s), 1+s]
    high         0.02                   0.980 … 1.020
    med–high     0.06                   0.943 … 1.060
    med          0.10                   0.909 … 1.100
    low–med      0.175                  0.851 … 1.175
    low          0.25                   0.800 … 1.250

(a two-word confidence takes the mean of its two spreads). ``spread_scale`` multiplies
every s. A field may instead carry its own relative spread as metadata ``"spread"``
(a realism parameter whose range the realism reference gives directly). New fields of the parameter
record are picked up from that metadata with no change here.

Distribution: each randomised value is ``nominal · f`` with ``ln f`` uniform on
``[−ln(1+s), ln(1+s)]`` (log-uniform), independently per field. Why log-uniform rather than
a truncated normal: a stated tolerance is a bound, not a standard deviation, and a bounded
law keeps every draw inside it; in the logarithm the law is symmetric in ratio (×1.25 is
as likely as ÷1.25) and stays positive at any scale, so no draw needs clipping at zero.
The standard deviation of ``ln f`` is ``ln(1+s)/√3``. A field with an upper limit
(``eta``, ``fill``, ``alpha`` ≤ 1) is truncated there: the draw is log-uniform on the
interval cut at the limit, never clipped onto it.

Not randomised: ``F_ref`` (the task) and ``V_max`` (the supply), and any field whose source
states no confidence (listed as ``fixed`` in :meth:`PlantDistribution.describe`).
The structural options are the preset's. Every plant returned holds ``F_ref`` in
equilibrium within ``V_max`` at each of ``check_angles``; a draw that does not is drawn
again, up to ``max_tries`` times, then refused with the reason.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields

import numpy as np

from ..params import GraspParams, ParameterError
from ..settings import SettingError, setting, validate
from ..symbolic.equilibrium import NoEquilibrium, equilibrium
from ..symbolic.linearize import UnstableSubstep, check_substep_stable
from .plant import Plant
from .presets import preset, records

CONFIDENCE_SPREAD: dict[str, float] = {"high": 0.02, "med": 0.10, "low": 0.25}
"""Relative spread s of each confidence word of the parameter table [–]."""

NOT_RANDOMISED: tuple[str, ...] = ("F_ref", "V_max")
"""Fields that define the task (F_ref) and the supply (V_max), not the plant's uncertainty."""

_WORDS = "|".join(CONFIDENCE_SPREAD)
_CONFIDENCE = re.compile(rf"^\s*({_WORDS})\b(?:\s*[–-]\s*({_WORDS})\b)?")


def confidence_spread(source: str) -> float | None:
    """The relative spread stated by a source text's last parenthesis, or None if it states none.

    "est. (low–med)" → 0.175; "dVRK … (high)" → 0.02; "the paper" → None.
    """
    groups = re.findall(r"\(([^()]*)\)", source)
    if not groups:
        return None
    m = _CONFIDENCE.match(groups[-1])
    if m is None:
        return None
    words = [w for w in m.groups() if w]
    return sum(CONFIDENCE_SPREAD[w] for w in words) / len(words)


class NoPlant(NoEquilibrium):
    """No draw of the distribution within ``max_tries`` has a holding equilibrium."""


MAX_SPREAD_SCALE = 4.0
"""Largest spread scale: four times the stated uncertainty, a low-confidence factor in [0.5, 2]
(beyond it the draws stop being instruments of one kind) [–]."""


@dataclass(frozen=True)
class PlantDistribution:
    """Plants drawn around a preset, each parameter within its stated uncertainty."""

    preset: str = "paper"
    """Name of the nominal plant in :data:`model.realism.presets.PRESETS`."""
    spread_scale: float = setting(1.0, "–", min=0.0, min_inclusive=True, max=MAX_SPREAD_SCALE)
    """Multiplies every relative spread (0: every draw is the nominal plant), at most
    :data:`MAX_SPREAD_SCALE` [–]."""
    max_tries: int = setting(100, "draws", min=1, min_inclusive=True)
    """Draws per plant before refusing a distribution whose draws hold no equilibrium [draws]."""
    check_angles: tuple[float, ...] = (0.0,)
    """Jaw angles at which every plant must hold F_ref within V_max [rad] (the references start
    within ±0.45 rad, where the holding voltage barely changes; add angles to check them)."""

    def __post_init__(self) -> None:
        validate(self)
        preset(self.preset)  # a ValueError naming the known presets
        angles = self.check_angles
        if (
            not isinstance(angles, tuple)
            or not angles
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in angles)
        ):
            raise SettingError(
                f"PlantDistribution.check_angles must be a non-empty tuple of finite jaw angles [rad], got {angles!r}"
            )
        object.__setattr__(self, "check_angles", tuple(float(a) for a in angles))

    # --- the law --------------------------------------------------------------------------
    @property
    def nominal(self) -> Plant:
        """The preset's plant: the median of every randomised parameter."""
        params, options = records(self.preset)
        return Plant(params, options)

    def spreads(self) -> dict[str, float]:
        """Relative spread s of each randomised field, scaled [–] (the fields in record order)."""
        out = {}
        for f in fields(self.nominal.params):
            if f.name in NOT_RANDOMISED:
                continue
            s = f.metadata.get("spread")
            s = confidence_spread(f.metadata.get("source", "")) if s is None else float(s)
            if s is not None:
                out[f.name] = s * self.spread_scale
        return out

    def fixed(self) -> tuple[str, ...]:
        """Fields held at the nominal value: the task, the supply, and those with no stated confidence."""
        spread = self.spreads()
        return tuple(f.name for f in fields(self.nominal.params) if f.name not in spread)

    def _factors(self) -> dict[str, tuple[float, float]]:
        """Support [f_low, f_high] of the factor f on each randomised field's nominal value [–]."""
        p = self.nominal.params
        meta = {f.name: f.metadata for f in fields(p)}
        out = {}
        for name, s in self.spreads().items():
            x, f_lo, f_hi = getattr(p, name), 1.0 / (1.0 + s), 1.0 + s
            if meta[name].get("max") is not None and x > 0:  # truncated at the field's limit (eta ≤ 1)
                f_hi = min(f_hi, meta[name]["max"] / x)
            out[name] = (f_lo, f_hi)
        return out

    def bounds(self) -> dict[str, tuple[float, float]]:
        """Support [low, high] of each randomised field, in its unit (after truncation at its limit)."""
        p = self.nominal.params
        return {
            name: tuple(sorted((getattr(p, name) * lo, getattr(p, name) * hi)))  # type: ignore[misc]
            for name, (lo, hi) in self._factors().items()
        }

    # --- draws ----------------------------------------------------------------------------
    def _draw(self, rng: np.random.Generator) -> GraspParams:
        p = self.nominal.params
        factors = self._factors()
        u = rng.random(len(factors))  # one uniform per randomised field, in record order
        values = {
            name: getattr(p, name) * math.exp(math.log(lo) + ui * (math.log(hi) - math.log(lo)))
            for (name, (lo, hi)), ui in zip(factors.items(), u)
        }
        return p.replace(**values)

    def sample(self, rng: np.random.Generator) -> Plant:
        """One plant with a holding equilibrium at every ``check_angles`` and a stable 2 µs Euler
        substep there (:func:`model.symbolic.linearize.check_substep_stable`), drawn from ``rng``; a draw
        that fails either is drawn again."""
        options = self.nominal.options
        why = ""
        for _ in range(self.max_tries):
            try:  # a wide spread can draw a value outside a field's range (asym_r_s ≤ −0.5): drawn again
                params = self._draw(rng)
                for theta in self.check_angles:
                    equilibrium(params, theta_g=theta, options=options)
                check_substep_stable(params, theta_g=self.check_angles[0], options=options)
            except (NoEquilibrium, UnstableSubstep, ParameterError) as exc:
                why = str(exc)
                continue
            return Plant(params, options)
        raise NoPlant(
            f"no plant drawn around preset {self.preset!r} at spread scale {self.spread_scale:g} holds "
            f"F_ref on a stable simulation in {self.max_tries} draws (the last: {why}); "
            "lower the spread scale"
        )

    def plant(self, seed: int, index: int) -> Plant:
        """Plant ``index`` of seed ``seed``: drawn from its own generator ``default_rng((seed, index))``,
        so it does not depend on how many plants are drawn beside it."""
        for what, v in (("seed", seed), ("index", index)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"plant {what} must be an integer ≥ 0, got {v!r}")
        return self.sample(np.random.default_rng((int(seed), int(index))))

    def samples(self, seed: int, k: int) -> list[Plant]:
        """Plants 0 … k−1 of ``seed`` (``samples(s, k)[i] == plant(s, i)``)."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"number of plants must be an integer ≥ 1, got {k!r}")
        return [self.plant(seed, i) for i in range(int(k))]

    def describe(self) -> dict:
        """The distribution as plain data: preset, law, spreads and support of each field, fixed fields."""
        return {
            "preset": self.preset,
            "spread_scale": self.spread_scale,
            "law": "log-uniform",
            "max_tries": self.max_tries,
            "check_angles": list(self.check_angles),
            "spreads": self.spreads(),
            "bounds": {k: list(v) for k, v in self.bounds().items()},
            "fixed": list(self.fixed()),
            "options": self.nominal.describe()["options"],
        }


__all__ = ["CONFIDENCE_SPREAD", "NOT_RANDOMISED", "NoPlant", "PlantDistribution", "confidence_spread"]
