"""Identification of the motor friction and the tendon stiffness from a log of proximal signals.

The log is a ``trajectory.csv`` (``grasp simulate``): motor angles θ_mi [rad], velocities
ω_mi [rad/s], currents I_i [A] at the control instants t_k = k·T_c and the voltages V_i [V]
applied from t_k to t_{k+1}. Nothing distal (θ_g, ω_g, F_g) is read.

Why the common mode. Summing the two motor rows of the model (:mod:`model.symbolic.dynamics`)

    J_m·(ω̇_m1 + ω̇_m2) = k_t·(I_1 + I_2) − b_m·(ω_m1 + ω_m2) − τ_c,m·(φ_1 + φ_2)
                         − r_s²·k_w/(τ²·η)·(θ_m1 + θ_m2),     φ_i = sign(ω_mi)

the jaw angle cancels (antagonistic tendons), and so do the jaw's inertia and friction; the
electrical rows sum likewise. The common mode c = [θ_c, ω_c, I_c] (the means of the two
motors' angle, velocity, current) is therefore a three-state system driven by the mean
voltage v_c and the mean friction sign φ_c alone: the proximal log determines it with no
distal state to estimate. This is not assumed: :func:`common_mode_step` derives it from the
model's own equations (``dynamics._equations`` with the parameters as CasADi symbols) and
checks that the projection decouples, so an option that broke the split would be refused.

The same derivation says what the formulation cannot see: the jaw's b_g, τ_c,g and J_g do
not enter the common mode at all (they act on the differential mode through the unmeasured
jaw state), so they are reported as not identified from this log, whatever it excites.

The fit. One Euler substep of the common mode is affine, c⁺ = M(q)·c + N(q)·v_c + G(q)·φ_c + o;
with v_c (zero-order hold) and φ_c constant over a control period, 500 substeps are the
exact 500th power of the augmented matrix, computed symbolically by repeated squaring
(the deviation from the identity kept apart, for precision). That is the reference plant's
own map, so a noise-free log of it is fitted to round-off. Coulomb: the sign law has no
derivative, so the signs are data — φ_i of an interval is sign(ω_mi) at its ends, and an
interval is used only where both motors keep their sign with |ω_mi| above a band at both
ends (else a zero crossing or stiction inside it would make φ unknown). The parameters
enter as relative factors q (estimate = nominal·q; the fields span 1e-8..1e11), and the
unknowns of output-error multiple shooting are q and the initial common-mode state of each
window of consecutive usable intervals; Gauss–Newton eliminates the window states by a QR
projection per window and solves the reduced problem for q by SVD.

The velocity channel is compared as the state ω(t_k); a log whose velocities are differenced
encoder angles should set ``fit_velocity=False`` (they then give the friction signs only).

Confidence intervals come from the Gauss–Newton covariance σ̂²·(J_rᵀJ_r)⁻¹ of the reduced
(projected) Jacobian J_r, residuals weighted per channel by their own RMS (re-estimated
once). Identifiability: the singular values of J_r and the directions of the small ones
(e.g. E and alpha enter only through k_w = E·A·α/L_w: only their product is identifiable),
correlations of the estimates, and every GraspParams field's sensitivity.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from statistics import NormalDist
from typing import Any

import casadi as ca
import numpy as np

from ..names import INPUT_NAMES, STATE_NAMES
from ..params import GraspParams
from ..settings import setting, validate
from ..symbolic.coefficients import PARAM_NAMES
from ..symbolic.dynamics import DT_SUBSTEP, SUBSTEPS, ModelOptions, _equations
from .logfile import parse_columns, read_rows

PROXIMAL_COLUMNS: tuple[str, ...] = ("theta_m1", "theta_m2", "omega_m1", "omega_m2", "I_1", "I_2")
LOG_COLUMNS: tuple[str, ...] = ("t",) + PROXIMAL_COLUMNS + INPUT_NAMES
#: The common-mode channels the fit compares, with their units.
CHANNELS: tuple[tuple[str, str], ...] = (("theta_c", "rad"), ("omega_c", "rad/s"), ("I_c", "A"))
DEFAULT_FIT: tuple[str, ...] = ("tau_c_m", "b_m", "E")
#: Fields that enter the model only through k_w = E·A·α/L_w (d_w, fill and L_w also set the
#: tendon's mass): fitting one of them fits the stiffness, and only their product is identifiable.
STIFFNESS_FIELDS: tuple[str, ...] = ("E", "alpha")


class LogError(ValueError):
    """A log the fit cannot use; the message names the file, line and column."""


@dataclass(frozen=True)
class IdentifySettings:
    """How the log is cut into windows and the fit is run and judged."""

    window: int = setting(40, "control steps", min=2, min_inclusive=True)
    """Longest shooting window [control steps]; a longer run of usable intervals is split."""
    min_window: int = setting(4, "control steps", min=1, min_inclusive=True)
    """Shortest window kept [control steps] (each window adds 3 unknowns)."""
    omega_band: float = setting(0.05, "rad/s", min=0.0, min_inclusive=True)
    """An interval is used only where both motors' |ω| exceed this at both ends [rad/s], so
    that their friction sign is known throughout (the sign chatters in stiction)."""
    max_iter: int = setting(30, "iterations", min=1, min_inclusive=True)
    """Gauss–Newton iterations at most, per weighting pass [iterations]."""
    tol: float = setting(1e-10, "–", min=0.0)
    """Stop when the relative step of every factor is below this [–]."""
    confidence: float = setting(0.95, "–", min=0.0, max=1.0, max_inclusive=False)
    """Level of the confidence intervals [–]."""
    null_tol: float = setting(1e-6, "–", min=0.0)
    """A singular value of the scaled Jacobian below this share of the largest marks a
    direction the log cannot determine [–]."""
    correlation_flag: float = setting(0.95, "–", min=0.0, max=1.0)
    """|correlation| of two estimates above which the report flags the pair [–]."""
    fit_velocity: bool = setting(True)
    """Compare the velocity channel too. Turn off for a log whose velocities are differenced
    encoder angles (a mean over the interval before t_k, not ω(t_k)): they then only give the
    friction signs, and the angles and currents carry the fit."""

    def __post_init__(self) -> None:
        validate(self)
        if self.min_window > self.window:
            raise ValueError(f"min_window ({self.min_window} control steps) must be ≤ window ({self.window})")


# --- the log ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ProximalLog:
    """The proximal signals of a run, at the control instants k = 0 … N."""

    t: np.ndarray
    """Control instants, shape (N + 1,) [s]."""
    theta: np.ndarray
    """Motor angles θ_m1, θ_m2, shape (N + 1, 2) [rad]."""
    omega: np.ndarray
    """Motor velocities ω_m1, ω_m2, shape (N + 1, 2) [rad/s]."""
    current: np.ndarray
    """Currents I_1, I_2, shape (N + 1, 2) [A]."""
    V: np.ndarray
    """Voltages applied from t_k to t_{k+1}, shape (N, 2) [V]."""
    source: str = ""
    """Where the log came from (a path), for reports."""


def read_log(path: str | Path, min_rows: int = 20) -> ProximalLog:
    """The proximal columns and the voltages of a ``trajectory.csv``; other columns are ignored.

    Refuses (:class:`LogError`) a missing column, fewer than ``min_rows`` rows, a cell that
    is not a finite number (the last row's voltages may be empty: nothing follows it), and
    instants that do not step by T_c = 1 ms.
    """
    path = Path(path)
    header, body = read_rows(path, LogError, "log", "a trajectory.csv header and rows")
    missing = [c for c in LOG_COLUMNS if c not in header]
    if missing:
        raise LogError(f"{path}: missing column(s) {', '.join(missing)}; the fit needs {', '.join(LOG_COLUMNS)}")
    if len(body) < min_rows:
        raise LogError(f"{path}: {len(body)} rows, need at least {min_rows} control instants")
    data = parse_columns(path, header, body, LOG_COLUMNS, LogError)
    t = data[:, 0]
    get = lambda *names: data[:, [LOG_COLUMNS.index(n) for n in names]]  # noqa: E731
    return ProximalLog(
        t=t,
        theta=get("theta_m1", "theta_m2"),
        omega=get("omega_m1", "omega_m2"),
        current=get("I_1", "I_2"),
        V=get(*INPUT_NAMES)[:-1],
        source=str(path),
    )


# --- the symbolic common mode -----------------------------------------------------------
class FitParams:
    """GraspParams' fields as numbers, the fitted ones as nominal·q_i (CasADi symbols); the
    derived quantities (k_w, J_m, ...) are GraspParams' own properties run on them."""

    def __init__(self, nominal: GraspParams, names: tuple[str, ...], q: ca.SX) -> None:
        for n in PARAM_NAMES:
            setattr(self, n, getattr(nominal, n))
        for i, n in enumerate(names):
            setattr(self, n, getattr(nominal, n) * q[i])


for _name in GraspParams.DERIVED:
    setattr(FitParams, _name, getattr(GraspParams, _name))


def _common_projection() -> np.ndarray:
    """T with c = T·x: the means of the two motors' angle, velocity and current."""
    T = np.zeros((3, len(STATE_NAMES)))
    for row, (a, b) in enumerate((("theta_m1", "theta_m2"), ("omega_m1", "omega_m2"), ("I_1", "I_2"))):
        T[row, STATE_NAMES.index(a)] = T[row, STATE_NAMES.index(b)] = 0.5
    return T


def _power_deviation(D: ca.SX, n: int) -> ca.SX:
    """E with (I + D)^n = I + E, by repeated squaring on the deviations: (I + a)(I + b) = I + a + b + a·b."""
    result, base = None, D
    while n:
        if n & 1:
            result = base if result is None else result + base + ca.mtimes(result, base)
        n >>= 1
        if n:
            base = base + base + ca.mtimes(base, base)
    return result


@lru_cache(maxsize=32)
def common_mode_step(nominal: GraspParams, names: tuple[str, ...]) -> ca.Function:
    """``f(q) -> (Φ, dΦ/dq)``: one control period of the common mode on the reference plant,

        c_{k+1} = Φ·[c_k; v_c,k; φ_c,k; 1],   Φ (3×6),  dΦ/dq (18 × len(names), column-major),

    for the parameters ``nominal`` with the fields ``names`` scaled by the factors q.
    Raises AssertionError if the model's common mode does not decouple from the rest.
    """
    unknown = [n for n in names if n not in PARAM_NAMES]
    if unknown:
        raise KeyError(f"unknown parameter(s) {', '.join(unknown)}; fields are {', '.join(PARAM_NAMES)}")
    q = ca.SX.sym("q", len(names))
    p = FitParams(nominal, names, q)
    x, v, phi, tau = ca.SX.sym("x", len(STATE_NAMES)), ca.SX.sym("v", 2), ca.SX.sym("phi", 3), ca.SX.sym("tau", 3)
    eqs = _equations(p, x, v, tau, STATE_NAMES, ModelOptions())
    xdot = ca.substitute(eqs.xdot_of, tau, ca.vertcat(*eqs.tau_c) * phi)  # sign law, the signs as data φ
    T = _common_projection()
    c_next = ca.mtimes(ca.DM(T), x + DT_SUBSTEP * xdot)
    Jx, Jv, Jphi = (ca.jacobian(c_next, s) for s in (x, v, phi))
    M = ca.mtimes(Jx, ca.DM(2.0 * T.T))  # T⁺ = 2·Tᵀ (T·Tᵀ = I/2)
    N = Jv[:, 0] + Jv[:, 1]  # c depends on v only through v_c = (V_1 + V_2)/2
    G = Jphi[:, 1] + Jphi[:, 2]  # ... and on the signs only through φ_c = (φ_1 + φ_2)/2
    off = ca.substitute(c_next, ca.vertcat(x, v, phi), ca.DM.zeros(len(STATE_NAMES) + 5))
    coupling = ca.vertcat(
        ca.vec(Jx - ca.mtimes(M, ca.DM(T))), Jv[:, 0] - Jv[:, 1], Jphi[:, 1] - Jphi[:, 2], Jphi[:, 0], off
    )
    check = ca.Function("coupling", [q, x, v, phi], [coupling, ca.vec(Jx)])
    rng = np.random.default_rng(0)
    for _ in range(2):  # the split holds as a function of q, so at random factors too
        gap, scale = (
            np.abs(np.asarray(a)).max()
            for a in check(
                rng.uniform(0.5, 2.0, len(names)),
                rng.normal(size=len(STATE_NAMES)),
                rng.normal(size=2),
                rng.normal(size=3),
            )
        )
        if gap > 1e-12 * max(scale, 1.0):
            raise AssertionError(
                f"the model's common mode couples to the differential/jaw states "
                f"(gap {gap:.3g}); the proximal fit's formulation does not hold"
            )
    aug = ca.SX.zeros(6, 6)
    aug[:3, :3] = M - ca.DM.eye(3)
    aug[:3, 3], aug[:3, 4], aug[:3, 5] = N, G, off
    Phi = (ca.DM.eye(6) + _power_deviation(aug, SUBSTEPS))[:3, :]
    return ca.Function("common_mode_step", [q], [Phi, ca.jacobian(ca.vec(Phi), q)], ["q"], ["Phi", "dPhi"])


# --- data, windows, residuals -----------------------------------------------------------
@dataclass(frozen=True)
class _Windows:
    start: np.ndarray
    """First control instant of each window, shape (n_w,)."""
    length: np.ndarray
    """Intervals in each window, shape (n_w,)."""
    C: np.ndarray
    """Measured common mode at the window's instants, (n_w, W + 1, 3), zero-padded."""
    U: np.ndarray
    """[v_c, φ_c, 1] of each interval, (n_w, W, 3), zero-padded."""
    mask: np.ndarray
    """1 where an instant belongs to its window, (n_w, W + 1)."""
    channel: np.ndarray
    """1 for a channel the fit compares, 0 for one it does not, (3,)."""


def _usable(log: ProximalLog, band: float) -> np.ndarray:
    """Per interval: both motors keep one sign with |ω| > band at both ends."""
    w0, w1 = log.omega[:-1], log.omega[1:]
    ok = (np.sign(w0) == np.sign(w1)) & (np.abs(w0) > band) & (np.abs(w1) > band)
    return ok.all(axis=1)


def _windows(log: ProximalLog, s: IdentifySettings) -> tuple[_Windows, dict[str, int]]:
    ok = _usable(log, s.omega_band)
    c = np.stack([log.theta.mean(axis=1), log.omega.mean(axis=1), log.current.mean(axis=1)], axis=1)
    u = np.stack([log.V.mean(axis=1), np.sign(log.omega[:-1]).mean(axis=1), np.ones(len(log.V))], axis=1)
    starts, lengths = [], []
    k, n = 0, ok.size
    while k < n:
        if not ok[k]:
            k += 1
            continue
        run_end = k
        while run_end < n and ok[run_end]:
            run_end += 1
        for a in range(k, run_end, s.window):
            length = min(s.window, run_end - a)
            if length >= s.min_window:
                starts.append(a)
                lengths.append(length)
        k = run_end
    W = s.window
    nw = len(starts)
    C, U, mask = np.zeros((nw, W + 1, 3)), np.zeros((nw, W, 3)), np.zeros((nw, W + 1))
    for i, (a, length) in enumerate(zip(starts, lengths)):
        C[i, : length + 1] = c[a : a + length + 1]
        U[i, :length] = u[a : a + length]
        mask[i, : length + 1] = 1.0
    counts = {"intervals": int(n), "usable": int(ok.sum()), "in_windows": int(sum(lengths)), "windows": nw}
    channel = np.array([1.0, 1.0 if s.fit_velocity else 0.0, 1.0])
    return _Windows(np.array(starts, dtype=int), np.array(lengths, dtype=int), C, U, mask, channel), counts


def _propagate(win: _Windows, c0: np.ndarray, Phi: np.ndarray, dPhi: np.ndarray):
    """Predicted common mode (n_w, W + 1, 3) and its sensitivities to q (…, 3, n_q) and c0 (…, 3, 3)."""
    nq = dPhi.shape[1]
    P, B = Phi[:, :3], Phi[:, 3:]
    dP = dPhi.reshape(3, 6, nq, order="F").transpose(2, 0, 1)  # [i, row, col] of dΦ/dq_i
    dPP, dB = dP[:, :, :3], dP[:, :, 3:]
    nw, W1 = win.mask.shape
    C = np.zeros((nw, W1, 3))
    Sq, Sc = np.zeros((nw, W1, 3, nq)), np.zeros((nw, W1, 3, 3))
    C[:, 0], Sc[:, 0] = c0, np.eye(3)
    for j in range(W1 - 1):
        Uj = win.U[:, j]
        C[:, j + 1] = C[:, j] @ P.T + Uj @ B.T
        Sq[:, j + 1] = (
            np.einsum("ab,wbi->wai", P, Sq[:, j])
            + np.einsum("iab,wb->wai", dPP, C[:, j])
            + np.einsum("iab,wb->wai", dB, Uj)
        )
        Sc[:, j + 1] = np.einsum("ab,wbc->wac", P, Sc[:, j])
    return C, Sq, Sc


def _reduced(win: _Windows, c0: np.ndarray, q: np.ndarray, f: ca.Function, sigma: np.ndarray):
    """Weighted residuals, the reduced (window states projected out) Jacobian and residual,
    and what is needed to recover the window-state step."""
    Phi, dPhi = (np.asarray(a, dtype=float) for a in f(q))
    C, Sq, Sc = _propagate(win, c0, Phi, dPhi)
    m = win.mask[:, :, None] * win.channel
    r = (m * (C - win.C) / sigma).reshape(len(c0), -1)  # (n_w, (W+1)·3)
    Jq = (m[..., None] * Sq / sigma[:, None]).reshape(len(c0), -1, Sq.shape[-1])
    Jc = (m[..., None] * Sc / sigma[:, None] * sigma[None, :]).reshape(len(c0), -1, 3)  # c0 scaled by σ
    Q, R = np.linalg.qr(Jc)
    Jr = Jq - Q @ (np.swapaxes(Q, 1, 2) @ Jq)
    rr = r - (Q @ (np.swapaxes(Q, 1, 2) @ r[..., None]))[..., 0]
    return r, Jr.reshape(-1, Jq.shape[-1]), rr.ravel(), (Q, R, Jq)


# --- the fit ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimate:
    name: str
    unit: str
    nominal: float
    """The value the fit started from [unit]."""
    value: float
    """Estimate [unit]."""
    std: float | None
    """Standard error [unit]; None where the log cannot determine the field."""
    low: float | None
    """Lower end of the confidence interval [unit]."""
    high: float | None
    """Upper end [unit]."""
    identifiable: bool
    """False where the field lies in a direction the log does not determine."""

    @property
    def factor(self) -> float:
        return self.value / self.nominal


@dataclass(frozen=True)
class Identification:
    estimates: tuple[Estimate, ...]
    params: GraspParams
    """The nominal parameters with the fitted values in place (for an unidentifiable field, the
    minimum-norm value: E·alpha of a product-only pair is right, an unseen field stays nominal)."""
    covariance: np.ndarray
    """Covariance of the relative factors q (NaN rows/columns where unidentifiable) [–]."""
    report: dict[str, Any]
    """Identifiability report, data counts, residuals, settings (plain data)."""

    def estimate(self, name: str) -> Estimate:
        return next(e for e in self.estimates if e.name == name)

    def to_dict(self) -> dict[str, Any]:
        finite = lambda m: [[float(v) if np.isfinite(v) else None for v in row] for row in m]  # noqa: E731
        sd = np.sqrt(np.abs(np.diag(self.covariance)))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = self.covariance / np.outer(sd, sd)
        return {
            "estimates": {e.name: asdict(e) | {"factor": e.factor} for e in self.estimates},
            "params": self.params.to_dict(),
            "covariance_factors": finite(self.covariance),
            "correlation": finite(corr),
            **self.report,
        }


def _gauss_newton(win, c0, q, f, sigma, s: IdentifySettings):
    cost = None
    for it in range(s.max_iter):  # noqa: B007 (the count is returned after the loop)
        r, Jr, rr, (Q, R, Jq) = _reduced(win, c0, q, f, sigma)
        cost = float(r.ravel() @ r.ravel())
        U_, S, Vt = np.linalg.svd(Jr, full_matrices=False)
        keep = S > s.null_tol * S[0]
        dq = -(Vt[keep].T @ ((U_[:, keep].T @ rr) / S[keep]))
        dc = -np.linalg.solve(R, (np.swapaxes(Q, 1, 2) @ (r + Jq @ dq)[..., None]))[..., 0]
        step = 1.0
        while True:  # step halving keeps the cost from rising
            q_new, c0_new = q + step * dq, c0 + step * dc * sigma
            r_new = _reduced(win, c0_new, q_new, f, sigma)[0]
            if float(r_new.ravel() @ r_new.ravel()) <= cost * (1 + 1e-12) or step < 1e-3:
                break
            step /= 2
        q, c0 = q_new, c0_new
        if np.all(np.abs(step * dq) < s.tol * np.maximum(np.abs(q), 1e-12)):
            break
    return q, c0, it + 1


def identify(
    log: ProximalLog,
    nominal: GraspParams | None = None,
    fit: tuple[str, ...] = DEFAULT_FIT,
    settings: IdentifySettings | None = None,
) -> Identification:
    """Fit the fields ``fit`` of ``nominal`` (default GraspParams()) to the proximal log."""
    nominal = nominal if nominal is not None else GraspParams()
    s = settings or IdentifySettings()
    fit = tuple(dict.fromkeys(fit))
    if not fit:
        raise ValueError("name at least one parameter to fit")
    zero = [n for n in fit if getattr(nominal, n) == 0.0]
    if zero:
        raise ValueError(f"cannot fit {', '.join(zero)} as a factor of a nominal value of 0; give a nonzero start")
    f = common_mode_step(nominal, fit)
    win, counts = _windows(log, s)
    n_unknown = len(fit) + 3 * counts["windows"]
    n_data = int(win.channel.sum()) * (counts["in_windows"] + counts["windows"]) if counts["windows"] else 0
    if counts["windows"] == 0 or n_data < 2 * n_unknown + 10:
        raise LogError(
            f"{log.source}: only {counts['usable']} of {counts['intervals']} intervals have both motors "
            f"moving faster than {s.omega_band:g} rad/s without reversing ({counts['windows']} windows "
            f"of ≥ {s.min_window}); excite the motors more or lower omega_band"
        )
    c0 = win.C[:, 0].copy()
    q = np.ones(len(fit))
    # channel weights: first each channel's spread, then (second pass) its own residual RMS
    sigma = np.maximum(win.C[win.mask > 0].std(axis=0), 1e-12)
    iters = []
    for _ in range(2):
        q, c0, it = _gauss_newton(win, c0, q, f, sigma, s)
        iters.append(it)
        r = _reduced(win, c0, q, f, sigma)[0].reshape(len(c0), -1, 3)
        rms = np.sqrt((r**2).sum(axis=(0, 1)) / win.mask.sum())
        floor = 1e-15 * np.maximum(np.abs(win.C[win.mask > 0]).max(axis=0), 1.0)
        sigma = np.where(win.channel > 0, np.maximum(sigma * rms, floor), sigma)
    r, Jr, _, _ = _reduced(win, c0, q, f, sigma)
    dof = max(n_data - n_unknown, 1)
    s2 = float(r.ravel() @ r.ravel()) / dof
    _, S, Vt = np.linalg.svd(Jr, full_matrices=False)
    keep = S > s.null_tol * S[0]
    cov = (Vt[keep].T / S[keep] ** 2) @ Vt[keep] * s2
    null = Vt[~keep]
    identifiable = (
        np.array([np.all(np.abs(null[:, i]) < 1e-3) for i in range(len(fit))])
        if null.size
        else np.ones(len(fit), dtype=bool)
    )
    cov[~identifiable, :] = np.nan
    cov[:, ~identifiable] = np.nan
    z = NormalDist().inv_cdf(0.5 + s.confidence / 2)
    estimates, changes = [], {}
    for i, name in enumerate(fit):
        nom = getattr(nominal, name)
        value = nom * q[i]
        if identifiable[i]:
            std = abs(nom) * math.sqrt(max(cov[i, i], 0.0))
            estimates.append(
                Estimate(name, GraspParams.unit(name), nom, value, std, value - z * std, value + z * std, True)
            )
            changes[name] = value
        else:
            estimates.append(Estimate(name, GraspParams.unit(name), nom, value, None, None, None, False))
            # Gauss–Newton never steps along a null direction, so this keeps what the log does
            # determine: a product-only pair (E, alpha) keeps its product, an unseen field its nominal
            changes[name] = value
    try:
        params = nominal.replace(**changes)
    except ValueError as exc:
        raise LogError(f"{log.source}: the fit left the parameters' admissible range: {exc}") from None
    sens = _sensitivity(win, c0, params, sigma)
    report = {
        "log": log.source,
        "rows": int(log.t.size),
        "data": counts,
        "iterations": iters,
        "residual_rms": {
            name: {"value": float(sigma[k]) if win.channel[k] else None, "unit": unit}
            for k, (name, unit) in enumerate(CHANNELS)
        },
        "residual_variance": s2,
        "identifiability": _identifiability(fit, S, Vt, keep, cov, s, sens["not_seen"]),
        "sensitivity": sens,
        "settings": asdict(s),
        "fit": list(fit),
        "confidence": s.confidence,
        "formulation": "output-error multiple shooting on the proximal common mode (motor sums), "
        "friction signs from the log; jaw parameters do not enter it",
    }
    return Identification(tuple(estimates), params, cov, report)


def _identifiability(fit, S, Vt, keep, cov, s: IdentifySettings, not_seen: list[str]) -> dict[str, Any]:
    rel = S / S[0]
    out: dict[str, Any] = {
        "singular_values": S.tolist(),
        "relative": rel.tolist(),
        "condition": float(S[0] / S[keep][-1]),
        "unidentifiable": [],
        "correlated": [],
    }
    for k in np.flatnonzero(~keep):
        v = Vt[k]
        names = [fit[i] for i in np.flatnonzero(np.abs(v) > 0.05)]
        direction = {fit[i]: round(float(v[i]), 4) for i in np.flatnonzero(np.abs(v) > 0.05)}
        prod = set(names) <= set(STIFFNESS_FIELDS) and len(names) > 1
        if set(names) <= set(not_seen):
            why = (
                "not in the proximal common mode: jaw-side terms act only through the unmeasured jaw state, "
                "which this formulation does not estimate"
            )
        elif prod:
            why = "they enter only through k_w = E·A·α/L_w: only their product is identifiable"
        else:
            why = "the log leaves this combination of relative changes undetermined"
        out["unidentifiable"].append(
            {"parameters": names, "direction": direction, "relative_singular_value": float(rel[k]), "why": why}
        )
    sd = np.sqrt(np.diag(cov))
    for i in range(len(fit)):
        for j in range(i + 1, len(fit)):
            if np.isfinite(cov[i, j]) and sd[i] > 0 and sd[j] > 0:
                rho = float(cov[i, j] / (sd[i] * sd[j]))
                if abs(rho) > s.correlation_flag:
                    out["correlated"].append({"parameters": [fit[i], fit[j]], "correlation": rho})
    return out


def _sensitivity(win: _Windows, c0: np.ndarray, params: GraspParams, sigma: np.ndarray) -> dict[str, Any]:
    """Each field's effect on the residuals (norm of its reduced Jacobian column, relative
    change of the field, in noise units), and the groups of fields the log sees only together."""
    names = tuple(n for n in PARAM_NAMES if getattr(params, n) != 0.0)
    f = common_mode_step(params, names)
    _, Jr, _, _ = _reduced(win, c0, np.ones(len(names)), f, sigma)
    norm = np.linalg.norm(Jr, axis=0)
    top = float(norm.max())
    seen = {n: float(norm[i]) for i, n in enumerate(names)}
    unseen = [n for i, n in enumerate(names) if norm[i] <= 1e-12 * top]
    unseen += [n for n in PARAM_NAMES if n not in names]
    groups: list[list[str]] = []
    live = [i for i in range(len(names)) if norm[i] > 1e-12 * top]
    used: set[int] = set()
    for a in live:
        if a in used:
            continue
        group = [a] + [
            b for b in live if b > a and b not in used and abs(Jr[:, a] @ Jr[:, b]) / (norm[a] * norm[b]) > 1 - 1e-8
        ]
        if len(group) > 1:
            used.update(group)
            groups.append([names[i] for i in group])
    return {"column_norm": seen, "not_seen": unseen, "inseparable_groups": groups}


def table(result: Identification) -> str:
    """The estimates as a small Markdown table (value, confidence interval, factor of nominal)."""
    level = round(100 * result.report["confidence"])
    lines = [f"| parameter | unit | nominal | estimate | {level} % interval | factor |", "|---|---|---|---|---|---|"]
    for e in result.estimates:
        ci = f"{e.low:.4g} … {e.high:.4g}" if e.identifiable else "not identifiable"
        lines.append(f"| {e.name} | {e.unit} | {e.nominal:.4g} | {e.value:.4g} | {ci} | {e.factor:.4f} |")
    ident = result.report["identifiability"]
    for u in ident["unidentifiable"]:
        lines.append(f"\nNot separable: {', '.join(u['parameters'])} ({u['why']}).")
    for c in ident["correlated"]:
        lines.append(f"\nCorrelated: {' and '.join(c['parameters'])} (ρ = {c['correlation']:.3f}).")
    unseen = result.report["sensitivity"]["not_seen"]
    if unseen:
        lines.append(f"\nNot seen by the proximal common mode: {', '.join(unseen)}.")
    return "\n".join(lines) + "\n"


__all__ = [
    "CHANNELS",
    "DEFAULT_FIT",
    "LOG_COLUMNS",
    "PROXIMAL_COLUMNS",
    "Estimate",
    "Identification",
    "IdentifySettings",
    "LogError",
    "ProximalLog",
    "common_mode_step",
    "identify",
    "read_log",
    "table",
]
