"""The force path's geometry: the factor no proximal signal tells, and the grasps it costs.

The distal force is F_g = r_p/(2·r_tip)·(T_d1 + T_d2). r_tip enters no equation of motion, and r_p only
the jaw's, where the motor side sees J_G/r_p², b_g/r_p² and τ_c,g/r_p with J_G, b_g and τ_c,g
randomised too. A controller that knows the distal tensions exactly but not the geometry holds

    F_g = G·τ·F_ref,        G = (r_p/r_tip) / (r_p/r_tip)_nominal                       [–]

where τ·F_ref is the force it believes it holds (τ = 1: aiming at F_ref on the nominal geometry). The
grasp is lost when |F_g − F_ref| > ΔF (``model.task.loop.FORCE_BAND``), so it can be held at all only
while

    (1 − β)/G ≤ τ ≤ (1 + β)/G,        β = ΔF/F_ref                                      (1)

(:func:`holding_window`). A controller whose τ does not depend on G (it cannot see it) loses at least
the share of plants outside (1) at the best τ, whatever else it does: P(lost) = E_τ[P(lost | τ)] ≥
min_τ P(lost | τ), and (1) is only the steady state's condition (the episode checks every step).

Under :class:`model.realism.randomize.PlantDistribution` ln G = X − Y, X = ln f_rp ~ U[ln l_p, ln h_p] and
Y = ln f_rtip ~ U[ln l_t, ln h_t] independent (log-uniform factors), so ln G has a trapezoidal density
and every figure below is in closed form (:func:`force_path_floor`): the window (1) is the interval
[ln(1 − β) − ln τ, ln(1 + β) − ln τ] of ln G, of width w = ln((1 + β)/(1 − β)) for every τ.
The distribution's redraws of plants without a holding equilibrium are not in it; a closed-loop run over
drawn plants (docs/experiments/blind_geometry.py, figures in docs/results/sensorless.md) checks the
share it gives.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass

from scipy.integrate import quad

from ..params import GraspParams
from .randomize import PlantDistribution

FIELDS = ("r_p", "r_tip")
"""The geometry of the force path that no proximal signal tells."""


def geometry_factor(params: GraspParams, nominal: GraspParams) -> float:
    """G = (r_p/r_tip)/(r_p/r_tip)_nominal [–]: how much more distal force the plant makes of the tensions
    that make F_ref on the nominal geometry."""
    return (params.r_p / params.r_tip) / (nominal.r_p / nominal.r_tip)


def blind_design(params: GraspParams, nominal: GraspParams, tau: float) -> GraspParams:
    """``params`` with r_tip set so that r_p/r_tip is the nominal ratio over τ [–]: a controller designed on it
    knows the plant but its geometry, and holds the tensions that make τ·F_ref on the nominal geometry, so the
    plant's force is G·τ·F_ref (r_tip enters no equation of motion, so nothing else of the design changes)."""
    if not (tau > 0 and math.isfinite(tau)):
        raise ValueError(f"believed force share τ must be finite and > 0 [–], got {tau!r}")
    return params.replace(r_tip=tau * params.r_p * nominal.r_tip / nominal.r_p)


def holding_window(factor: float, band: float) -> tuple[float, float]:
    """[τ_low, τ_high] = [(1 − β)/G, (1 + β)/G] of (1): the believed force share τ at which a plant of
    geometry factor G holds within the relative band β = ΔF/F_ref [–]."""
    if not (factor > 0 and math.isfinite(factor)):
        raise ValueError(f"geometry factor must be finite and > 0 [–], got {factor!r}")
    _check_band(band)
    return (1.0 - band) / factor, (1.0 + band) / factor


@dataclass(frozen=True)
class ForcePathFloor:
    """What a plant distribution's force-path geometry costs a controller blind to it (module docstring)."""

    preset: str
    """The distribution's plant preset."""
    spread_scale: float
    """Its spread scale [–]."""
    band: float
    """β = ΔF/F_ref, the grasp's relative band [–]."""
    log_support: tuple[float, float]
    """[min, max] of ln G over the distribution [–]."""
    best_scale: float
    """τ*, the believed force share at which the most plants hold (1) [–]: √(1 − β²)·e^(−m), m the centre of
    ln G's law (0 unless a radius's law is truncated)."""
    lost_share: float
    """P(lost) at τ*: the least share of plants a controller blind to G loses [–]."""
    lost_share_nominal: float
    """P(lost) at τ = 1, a controller aiming at F_ref [–]."""
    mean_error: float
    """E|G − 1| at τ = 1: the expected floor on the mean force error with exact tensions [–]."""

    def describe(self) -> dict:
        return asdict(self)


def _check_band(band: float) -> None:
    if not (0 < band < 1):
        raise ValueError(f"relative force band must be in (0, 1) (ΔF/F_ref), got {band!r}")


def _ramp_integral(t: float, x0: float, x1: float) -> float:
    """∫_{−∞}^t clip((s − x0)/(x1 − x0), 0, 1) ds: the integral of a uniform law's CDF."""
    if t <= x0:
        return 0.0
    if t <= x1:
        return (t - x0) ** 2 / (2 * (x1 - x0))
    return (x1 - x0) / 2 + (t - x1)


class _LogFactor:
    """The law of Z = ln G = X − Y, X ~ U[a0, a1], Y ~ U[b0, b1]."""

    def __init__(self, x: tuple[float, float], y: tuple[float, float]) -> None:
        (self.a0, self.a1), (self.b0, self.b1) = x, y

    @property
    def centre(self) -> float:
        """The centre of symmetry of Z: the difference of the two uniforms' centres."""
        return (self.a0 + self.a1) / 2 - (self.b0 + self.b1) / 2

    @property
    def support(self) -> tuple[float, float]:
        return self.a0 - self.b1, self.a1 - self.b0

    def cdf(self, z: float) -> float:
        """P(X − Y ≤ z) = E_Y[F_X(z + Y)]."""
        a0, a1, b0, b1 = self.a0, self.a1, self.b0, self.b1
        return (_ramp_integral(z + b1, a0, a1) - _ramp_integral(z + b0, a0, a1)) / (b1 - b0)

    def pdf(self, z: float) -> float:
        """The trapezoid: the overlap of [z + b0, z + b1] with [a0, a1], over both widths."""
        overlap = min(self.a1, z + self.b1) - max(self.a0, z + self.b0)
        return max(overlap, 0.0) / ((self.a1 - self.a0) * (self.b1 - self.b0))

    def held(self, low: float, high: float) -> float:
        """P(low ≤ Z ≤ high)."""
        return self.cdf(high) - self.cdf(low)


def check_geometry_randomised(distribution: PlantDistribution) -> None:
    """Raise a ValueError unless ``distribution`` randomises both r_p and r_tip (else G is 1)."""
    _log_factor(distribution)


def _log_factor(distribution: PlantDistribution) -> _LogFactor:
    bounds, nominal = distribution.bounds(), distribution.nominal.params
    missing = [f for f in FIELDS if f not in bounds]
    if missing:
        raise ValueError(f"preset {distribution.preset!r} does not randomise {', '.join(missing)}: G is 1")
    (pl, ph), (tl, th) = (tuple(math.log(v / getattr(nominal, f)) for v in bounds[f]) for f in FIELDS)
    if not (ph > pl and th > tl):
        raise ValueError(
            f"r_p and r_tip are not both randomised at spread scale {distribution.spread_scale:g} "
            f"(factors [{math.exp(pl):g}, {math.exp(ph):g}] and [{math.exp(tl):g}, {math.exp(th):g}]): G is 1"
        )
    return _LogFactor((pl, ph), (tl, th))


def force_path_floor(distribution: PlantDistribution, F_ref: float, force_band: float) -> ForcePathFloor:
    """The figures of :class:`ForcePathFloor` for ``distribution``, in closed form; F_ref and the band ΔF [N]."""
    if not (F_ref > 0 and math.isfinite(F_ref)):
        raise ValueError(f"F_ref must be finite and > 0 [N], got {F_ref!r}")
    if not (0 < force_band < F_ref):
        raise ValueError(f"force band must be in (0, F_ref = {F_ref:g}) [N], got {force_band!r}")
    band = force_band / F_ref
    law = _log_factor(distribution)
    lo, hi = math.log(1 - band), math.log(1 + band)

    def lost(log_tau: float) -> float:
        return max(0.0, round(1.0 - law.held(lo - log_tau, hi - log_tau), 12))  # no −1e-16 of rounding

    z0, z1 = law.support
    # ln G's trapezoid is symmetric and unimodal about its centre m, so of the windows of one width the one
    # centred on m holds the most: ln τ* = (ln(1 − β) + ln(1 + β))/2 − m, τ* = √(1 − β²)·e^(−m)
    log_best = (lo + hi) / 2 - law.centre
    kinks = {law.a0 - law.b1, law.a0 - law.b0, law.a1 - law.b1, law.a1 - law.b0}
    edges = sorted(kinks | ({0.0} if z0 < 0.0 < z1 else set()))  # the density's kinks, and |·|'s
    mean_error = sum(
        quad(lambda z: abs(math.exp(z) - 1.0) * law.pdf(z), u, v, limit=200)[0] for u, v in itertools.pairwise(edges)
    )
    return ForcePathFloor(
        preset=distribution.preset,
        spread_scale=distribution.spread_scale,
        band=band,
        log_support=(z0, z1),
        best_scale=math.exp(log_best),
        lost_share=lost(log_best),
        lost_share_nominal=lost(0.0),
        mean_error=float(mean_error),
    )
