"""Per-instrument calibration: the parameters the proximal signals cannot see, fitted to a bench log.

A bench log (:mod:`.bench_log`) holds the instrument's motor angles and currents beside a
fixture's jaw angle θ_g and grip force F_g, through a routine of holds. At rest the model's
rows (:mod:`model.symbolic.dynamics`, the design model's structure: the paper's) say, per hold h
with ω = 0 and the friction torques of the last motion,

    F_g                = r_p/(2·r_tip)·(F_s1 + F_s2)                      (the force, measured)
    0 = J_m·ω̇_mi       = k_t·I_i − τ_c,m·φ_i − r_s/(τ·η)·F_si            (each motor, i = 1, 2)
    0 = J_G·ω̇_g        = r_p·(F_s1 − F_s2) − τ_c,g·φ_g                   (the jaw)
    F_s1 = k_w·(r_s·θ_m1/τ − r_p·θ_g),   F_s2 = k_w·(r_s·θ_m2/τ + r_p·θ_g)

with φ the sign of each body's motion into the hold (the sliding friction it stopped with; 0
where it did not move). These four rows are the residuals, evaluated by the model's own
equations with the fitted fields as CasADi symbols (``identify.FitParams``), per hold on the
means of the settled part of the hold. Three combinations are what a log of holds determines:

    G_θ = k_w·r_s·r_p/(2·τ·r_tip)     [N/rad]  force per motor angle (θ_m1 + θ_m2)
    G_I = k_t·τ·η·r_p/(2·r_s·r_tip)   [N/A]    force per current (I_1 + I_2) at rest
    G_j = r_s/(2·τ·r_p)               [–]      jaw angle per motor difference (θ_m1 − θ_m2)

and τ_c,m from the holds' two approach directions. The fitted fields (default r_p, r_tip, E,
eta, r_s, k_v, tau_c_m) are more than the combinations, so the fit is a maximum a posteriori
estimate: each field's log-factor λ = ln(value/nominal) has a Gaussian prior of standard
deviation σ = ln(1 + s)/√3, s the relative tolerance the parameter table states (the spread of
:class:`model.realism.randomize.PlantDistribution`, whose log-uniform law has that standard
deviation; E carries the tendon's whole stiffness k_w = E·A·α/L_w, so its σ sums those of E,
d_w (twice), fill, alpha and L_w). Along what the log determines the data decide; along what it
does not, a field stays at its nominal value, and the report says which (posterior against prior
standard deviation).

Weights: each row's residuals divided by their own RMS, re-estimated once after a first fit (the
transmission's friction, which the design model does not have, is what they mostly are).
Confidence intervals: the Gauss–Newton covariance (JᵀJ)⁻¹ in λ, data and prior rows together.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache
from statistics import NormalDist
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from ..names import STATE_NAMES
from ..params import GraspParams
from ..realism.randomize import PlantDistribution
from ..settings import SettingError, setting, validate
from ..symbolic.coefficients import PARAM_NAMES
from ..symbolic.dynamics import ModelOptions, _equations
from .bench_log import BenchLog
from .identify import FitParams

DEFAULT_FIT: tuple[str, ...] = ("r_p", "r_tip", "E", "eta", "r_s", "k_v", "tau_c_m")
"""The fields a calibration fits by default: the force path, the jaw's gearing and the motor friction."""
#: The residual rows of a hold, with their units.
ROWS: tuple[tuple[str, str], ...] = (
    ("jaw torque", "N·m"),
    ("motor 1 torque", "N·m"),
    ("motor 2 torque", "N·m"),
    ("grip force", "N"),
)
#: Fields whose product is the tendon stiffness k_w = E·fill·π·d_w²/4·alpha/L_w; E's prior carries them all.
STIFFNESS_PARTS: dict[str, float] = {"E": 1.0, "d_w": 2.0, "fill": 1.0, "alpha": 1.0, "L_w": 1.0}
GAINS: tuple[tuple[str, str, str], ...] = (
    ("G_theta", "N/rad", "grip force per motor angle θ_m1 + θ_m2"),
    ("G_I", "N/A", "grip force per current I_1 + I_2 at rest"),
    ("G_jaw", "–", "jaw angle per motor difference θ_m1 − θ_m2"),
)
"""The combinations a log of holds determines: (name, unit, meaning)."""


class CalibrationError(ValueError):
    """A log or a setting the calibration cannot use."""


@dataclass(frozen=True)
class CalibrateSettings:
    """What the calibration fits and how it reads the holds."""

    fit: tuple[str, ...] = DEFAULT_FIT
    """Fields of GraspParams to fit (each scaled from its nominal value, so none may be 0 there)."""
    settle: float = setting(0.5, "–", min=0.0, min_inclusive=True, max=0.95)
    """Share of each hold discarded at its start, while the plant settles [–]."""
    prior_scale: float = setting(1.0, "–", min=0.0, min_inclusive=True)
    """Multiplies every prior standard deviation [–]; 0: no prior (a least-squares fit of fields the log
    must then determine alone)."""
    min_move: float = setting(1e-3, "rad", min=0.0, min_inclusive=True)
    """A body whose mean angle changed less than this from the hold before did not move into the hold:
    its friction sign φ is 0 [rad]."""
    confidence: float = setting(0.95, "–", min=0.0, max=1.0, max_inclusive=False)
    """Level of the confidence intervals [–]."""
    fixture: bool = True
    """Whether the log's fixture columns are read. False: a proximal-only calibration, the instrument's
    encoders and currents alone: the one row is the two motors' sum, where the jaw angle cancels, and it
    sees the tension per motor angle, never r_p/r_tip (those stay at their prior)."""

    def __post_init__(self) -> None:
        validate(self)
        if not isinstance(self.fixture, bool):
            raise SettingError(f"CalibrateSettings.fixture must be true or false, got {self.fixture!r}")
        if isinstance(self.fit, list):  # a TOML array
            object.__setattr__(self, "fit", tuple(self.fit))
        if not isinstance(self.fit, tuple) or not self.fit:
            raise SettingError(f"CalibrateSettings.fit must be a non-empty tuple of field names, got {self.fit!r}")
        unknown = [n for n in self.fit if n not in PARAM_NAMES]
        if unknown:
            raise SettingError(
                f"CalibrateSettings.fit: unknown field(s) {', '.join(unknown)}; fields are {', '.join(PARAM_NAMES)}"
            )
        if len(set(self.fit)) != len(self.fit):
            raise SettingError(f"CalibrateSettings.fit names a field twice: {self.fit!r}")


# --- the priors ---------------------------------------------------------------------------
def prior_std(names: tuple[str, ...], scale: float = 1.0) -> np.ndarray:
    """σ of each field's log-factor prior, ln(1 + s)/√3 of its stated tolerance s, × ``scale`` [–]."""
    spread = PlantDistribution().spreads()
    var = lambda n: (math.log1p(spread[n]) / math.sqrt(3.0)) ** 2 if n in spread else 0.0  # noqa: E731
    out = []
    for n in names:
        v = sum(w * w * var(part) for part, w in STIFFNESS_PARTS.items()) if n == "E" else var(n)
        if v == 0.0 and scale > 0:
            raise CalibrationError(
                f"{n} states no tolerance in the parameter table: no prior; fit it with prior_scale=0"
            )
        out.append(math.sqrt(v) * scale)
    return np.asarray(out)


def gains(p: Any) -> dict[str, Any]:
    """The combinations of :data:`GAINS` for parameters ``p`` (numbers or CasADi symbols)."""
    tau = p.gear_ratio
    return {
        "G_theta": p.k_w * p.r_s * p.r_p / (2.0 * tau * p.r_tip),
        "G_I": p.k_t * tau * p.eta * p.r_p / (2.0 * p.r_s * p.r_tip),
        "G_jaw": p.r_s / (2.0 * tau * p.r_p),
    }


# --- the holds ----------------------------------------------------------------------------
_HOLD_CHANNELS = ("theta_m1", "I_1", "theta_m2", "I_2", "theta_g", "F_g")
_NOT_JAW = np.array([0.0 if n == "theta_g" else 1.0 for n in STATE_NAMES])


@dataclass(frozen=True)
class Holds:
    """The settled means of every hold and the signs of the motion into it."""

    x: np.ndarray
    """The design model's state at rest per hold (ω = 0), shape (n, 8) [SI units, :data:`STATE_NAMES`]."""
    phi: np.ndarray
    """Friction signs (φ_g, φ_1, φ_2) of the motion into each hold, shape (n, 3) [–]."""
    F_g: np.ndarray
    """The fixture's grip force per hold, shape (n,) [N]."""
    samples: np.ndarray
    """Rows averaged per hold, shape (n,) [rows]."""


def holds(log: BenchLog, settle: float = 0.5, min_move: float = 1e-3) -> Holds:
    """The means over the last (1 − ``settle``) of each hold, and the directions each body moved into it
    (from the hold before; the first from the log's first row)."""
    ids = np.unique(log.segment[log.segment >= 0])
    means, counts = [], []
    for h in ids:
        rows = np.flatnonzero(log.segment == h)
        keep = rows[int(math.floor(settle * rows.size)) :]
        means.append([float(np.mean(log.channels[c][keep])) if c in log.channels else 0.0 for c in _HOLD_CHANNELS])
        counts.append(keep.size)
    m = np.asarray(means)
    first = np.asarray([[log.channels[c][0] if c in log.channels else 0.0 for c in _HOLD_CHANNELS]])
    prev = np.vstack([first, m[:-1]])
    moved = lambda j: np.where(np.abs(m[:, j] - prev[:, j]) > min_move, np.sign(m[:, j] - prev[:, j]), 0.0)  # noqa: E731
    x = np.zeros((len(ids), len(STATE_NAMES)))
    for _j, c in enumerate(("theta_m1", "I_1", "theta_m2", "I_2", "theta_g")):
        x[:, STATE_NAMES.index(c)] = m[:, _HOLD_CHANNELS.index(c)]
    phi = np.column_stack([moved(4), moved(0), moved(2)])
    return Holds(x=x, phi=phi, F_g=m[:, 5], samples=np.asarray(counts))


# --- the residuals, from the model's equations ------------------------------------------------
@lru_cache(maxsize=16)
def rest_rows(nominal: GraspParams, names: tuple[str, ...]) -> ca.Function:
    """``f(q, x, φ) -> (r, dr/dq)``: the four rest rows of :data:`ROWS` (jaw torque, motor torques [N·m],
    the model's grip force [N]) at state x with friction signs φ, for ``nominal`` with the fields
    ``names`` scaled by the factors q; the measured force is subtracted by the caller."""
    q = ca.SX.sym("q", len(names))
    p = FitParams(nominal, names, q)
    x, v, phi, tau = ca.SX.sym("x", len(STATE_NAMES)), ca.SX.sym("v", 2), ca.SX.sym("phi", 3), ca.SX.sym("tau", 3)
    eqs = _equations(p, x, v, tau, STATE_NAMES, ModelOptions())
    z = ca.substitute(eqs.z_of, tau, ca.vertcat(*eqs.tau_c) * phi)  # z = [ω̇_g, ω̇_m1, ω̇_m2, F_s1, F_s2, F_g]
    r = ca.vertcat(eqs.inertias[0] * z[0], eqs.inertias[1] * z[1], eqs.inertias[2] * z[2], z[5])
    return ca.Function("rest_rows", [q, x, phi], [r, ca.jacobian(r, q)], ["q", "x", "phi"], ["r", "dr"])


# --- the result --------------------------------------------------------------------------
@dataclass(frozen=True)
class FieldEstimate:
    name: str
    unit: str
    nominal: float
    """The design value before calibration [unit]."""
    value: float
    """The calibrated value [unit]."""
    low: float
    """Lower end of the confidence interval [unit]."""
    high: float
    """Upper end of the confidence interval [unit]."""
    posterior_std: float
    """Standard deviation of the log-factor after the fit [–]."""
    prior_std: float
    """Standard deviation of the log-factor before it (0: no prior) [–]."""

    @property
    def learned(self) -> bool:
        """Whether the log narrowed this field: its posterior σ below half its prior's."""
        return self.prior_std == 0.0 or self.posterior_std < 0.5 * self.prior_std


@dataclass(frozen=True)
class Calibration:
    """A calibration: the calibrated parameters with their intervals, and how well the model fits."""

    params: GraspParams
    """The design parameters with the fitted fields calibrated (the others nominal)."""
    fields: tuple[FieldEstimate, ...]
    """Each fitted field."""
    gains: dict[str, dict[str, float]]
    """Each combination of :data:`GAINS`: value, nominal and relative standard deviation [–]."""
    residual_rms: dict[str, float]
    """RMS of each row's residual over the holds [unit of :data:`ROWS`]."""
    holds: int
    """Holds the fit used [holds]."""
    duration: float
    """Length of the log [s]."""
    confidence: float
    """Level of the intervals [–]."""
    source: str
    """The log."""

    def estimate(self, name: str) -> FieldEstimate:
        return next(f for f in self.fields if f.name == name)

    def errors_against(self, true: GraspParams) -> dict[str, dict[str, float]]:
        """Each combination's relative error against a plant's own parameters (known on the simulator, what a
        bench cannot tell): ``{"gain_errors": …, "nominal_gain_errors": …}``, calibrated and nominal [–]."""
        g = {k: float(v) for k, v in gains(true).items()}
        return {
            "gain_errors": {k: self.gains[k]["value"] / g[k] - 1.0 for k in self.gains},
            "nominal_gain_errors": {k: self.gains[k]["nominal"] / g[k] - 1.0 for k in self.gains},
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            "params": self.params.to_dict(),
            "fields": [asdict(f) | {"learned": f.learned} for f in self.fields],
            "gains": self.gains,
            "residual_rms": self.residual_rms,
            "holds": self.holds,
            "duration_s": self.duration,
            "confidence": self.confidence,
            "source": self.source,
        }


def _solve(
    f: ca.Function, H: Holds, lam0: np.ndarray, sigma: np.ndarray, w: np.ndarray, upper: np.ndarray, fixture: bool
):
    n = H.x.shape[0]
    prior = sigma > 0
    m = 4 if fixture else 1

    last: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def parts(lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # least_squares asks for the residuals and the Jacobian at the same λ: the rows are evaluated once
        key = lam.tobytes()
        if key not in last:
            last.clear()
            last[key] = rows(lam)
        return last[key]

    def rows(lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.exp(lam)
        R, D = np.empty((n, 4)), np.empty((n, 4, lam.size))
        for h in range(n):
            r, dr = f(q, H.x[h], H.phi[h])
            R[h], D[h] = np.asarray(r).ravel(), np.asarray(dr) * q  # d/dλ = d/dq · q
        R[:, 3] -= H.F_g
        if not fixture:  # the motors' sum alone: θ_g (unmeasured, set to 0) cancels from it
            return R[:, 1:2] + R[:, 2:3], D[:, 1:2] + D[:, 2:3]
        return R, D

    def res(lam):
        R, _ = parts(lam)
        return np.concatenate([(R / w).ravel(), lam[prior] / sigma[prior]])

    def jac(lam):
        _, D = parts(lam)
        Jp = np.zeros((int(prior.sum()), lam.size))
        Jp[np.arange(int(prior.sum())), np.flatnonzero(prior)] = 1.0 / sigma[prior]
        return np.vstack([(D / w[None, :, None]).reshape(m * n, lam.size), Jp])

    sol = least_squares(res, lam0, jac=jac, bounds=(-np.inf * np.ones_like(upper), upper), method="trf", x_scale=1.0)
    R, _ = parts(sol.x)
    return sol.x, jac(sol.x), R


def calibrate(log: BenchLog, nominal: GraspParams, settings: CalibrateSettings | None = None) -> Calibration:
    """Fit ``settings.fit`` of ``nominal`` to the holds of ``log`` (module docstring)."""
    s = settings or CalibrateSettings()
    names = s.fit
    zero = [n for n in names if getattr(nominal, n) == 0.0]
    if zero:
        raise CalibrationError(f"{', '.join(zero)} = 0 in the nominal parameters: the fit scales nominal values")
    if s.fixture and any(c not in log.channels for c in ("theta_g", "F_g")):
        raise CalibrationError(
            f"{log.source}: the log has no fixture columns (theta_g, F_g); calibrate with fixture=false"
        )
    H = holds(log, s.settle, s.min_move)
    if not s.fixture:
        H = replace(H, x=H.x * _NOT_JAW, F_g=np.zeros_like(H.F_g), phi=H.phi * np.array([0.0, 1.0, 1.0]))
    n, m = H.x.shape[0], 4 if s.fixture else 1
    if m * n + (len(names) if s.prior_scale > 0 else 0) <= len(names):
        raise CalibrationError(f"{n} holds give {m * n} equations for {len(names)} fields; the log needs more holds")
    sigma = prior_std(names, s.prior_scale) if s.prior_scale > 0 else np.zeros(len(names))
    meta = {f.name: f.metadata for f in fields(GraspParams)}
    # a field bounded above (eta ≤ 1) keeps its factor at most bound/nominal
    upper = np.array(
        [math.log(meta[nm]["max"] / getattr(nominal, nm)) if meta[nm]["max"] is not None else np.inf for nm in names]
    )
    f = rest_rows(nominal, names)
    # first pass: each row scaled by a natural size (the motor's and the jaw's Coulomb torques, 1 % of F_ref)
    natural = np.array([nominal.tau_c_g, nominal.tau_c_m, nominal.tau_c_m, 0.01 * nominal.F_ref])
    if not s.fixture:
        natural = np.array([2 * nominal.tau_c_m])
    w, lam = natural, np.zeros(len(names))
    for _ in range(2):
        lam, J, R = _solve(f, H, lam, sigma, w, upper, s.fixture)
        # a row's weight is its RMS, floored at 10⁻⁴ of its natural size: below any sensor's resolution, and
        # a noiseless log's exact rows must not outweigh the others by the round-off's ratio
        w = np.maximum(np.sqrt(np.mean(R**2, axis=0)), 1e-4 * natural)
    lam, J, R = _solve(f, H, lam, sigma, w, upper, s.fixture)
    if s.prior_scale == 0:  # no prior to hold what the log cannot see: refuse a direction it leaves free
        _, sv, Vt = np.linalg.svd(J, full_matrices=False)
        if sv[-1] < 1.0:  # the log leaves a direction's log-factor uncertain by more than e-fold
            free = " + ".join(f"{c:+.2f}·ln {nm}" for c, nm in zip(Vt[-1], names) if abs(c) > 0.05)
            raise CalibrationError(
                f"without a prior the log cannot determine {free} (fitted {', '.join(names)}); fit fewer fields "
                "or keep the prior (prior_scale > 0)"
            )
    cov = np.linalg.pinv(J.T @ J)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    z = NormalDist().inv_cdf(0.5 + s.confidence / 2)
    q = np.exp(lam)
    params = nominal.replace(**{nm: getattr(nominal, nm) * qi for nm, qi in zip(names, q)})
    estimates = tuple(
        FieldEstimate(
            nm,
            GraspParams.unit(nm),
            getattr(nominal, nm),
            getattr(params, nm),
            getattr(nominal, nm) * math.exp(lam[i] - z * std[i]),
            getattr(nominal, nm) * math.exp(min(lam[i] + z * std[i], upper[i])),  # within the field's range
            float(std[i]),
            float(sigma[i]),
        )
        for i, nm in enumerate(names)
    )
    # the combinations' relative σ by the delta method on their log: ∂ln G/∂λ from CasADi
    qs = ca.SX.sym("q", len(names))
    G = gains(FitParams(nominal, names, qs))
    out_gains = {}
    for key, g in G.items():
        grad = np.asarray(ca.Function("g", [qs], [ca.jacobian(ca.log(g), qs)])(q)).ravel() * q
        out_gains[key] = {
            "value": float(gains(params)[key]),
            "nominal": float(gains(nominal)[key]),
            "rel_std": float(math.sqrt(max(grad @ cov @ grad, 0.0))),
        }
    return Calibration(
        params=params,
        fields=estimates,
        gains=out_gains,
        residual_rms=(
            {row: float(np.sqrt(np.mean(R[:, j] ** 2))) for j, (row, _) in enumerate(ROWS)}
            if s.fixture
            else {"motor torques, summed": float(np.sqrt(np.mean(R[:, 0] ** 2)))}
        ),
        holds=n,
        duration=log.duration,
        confidence=s.confidence,
        source=log.source,
    )


def table(cal: Calibration) -> str:
    """The calibration as Markdown: the fields with their intervals, the combinations, the fit's residuals."""
    pct = int(round(100 * cal.confidence))
    lines = [
        f"# Calibration of {cal.source}",
        "",
        f"{cal.holds} holds, {cal.duration:.2f} s of log.",
        "",
        f"| field | unit | nominal | calibrated | {pct} % interval | σ prior → after [ln] | learned from the log |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in cal.fields:
        lines.append(
            f"| {f.name} | {f.unit} | {f.nominal:.5g} | {f.value:.5g} | {f.low:.5g} … {f.high:.5g} | "
            f"{f.prior_std:.3g} → {f.posterior_std:.3g} | {'yes' if f.learned else 'no (prior)'} |"
        )
    units = {k: (u, m) for k, u, m in GAINS}
    lines += ["", "| combination | unit | what | nominal | calibrated | σ [%] |", "|---|---|---|---|---|---|"]
    for k, g in cal.gains.items():
        u, m = units[k]
        lines.append(f"| {k} | {u} | {m} | {g['nominal']:.5g} | {g['value']:.5g} | {100 * g['rel_std']:.3g} |")
    lines += ["", "| residual | RMS |", "|---|---|"]
    units_of = dict(ROWS) | {"motor torques, summed": "N·m"}
    lines += [f"| {row} | {v:.3g} {units_of[row]} |" for row, v in cal.residual_rms.items()]
    return "\n".join(lines) + "\n"


__all__ = [
    "DEFAULT_FIT",
    "GAINS",
    "CalibrateSettings",
    "Calibration",
    "CalibrationError",
    "FieldEstimate",
    "Holds",
    "calibrate",
    "gains",
    "holds",
    "prior_std",
    "rest_rows",
    "table",
]
