"""Steady-state linear laws of the filters: the delayed Kalman update and the stiffness-adaptive EKF.

Both filters of :mod:`model.estimation.ekf` run d samples behind the sensors and give out their posterior
rolled forward through the d voltages applied since (:func:`model.estimation.ekf.delayed_update`). With a
mean step x⁺ = Φ_m·x + Γ_m·u and a constant gain K that is, in deviations from the point,

    x̄⁻_{k+1} = Φ_m·x̄_k + Γ_m·u_{k−d},   x̄_k = (I − K·H)·x̄⁻_k + K·S·y_k,
    x̂_k = Φ_m^d·x̄_k + Σ_{i<d} Φ_m^{d−1−i}·Γ_m·u_{k−d+i}

(S picks the channels the filter uses out of y): :func:`delayed_filter_law`, states the prior
x̄⁻ and the pending voltages u_{k−d} … u_{k−1}, inputs [y; u], output x̂.

The adaptive filter (:class:`model.estimation.ekf_adaptive.AdaptiveEKF`) has the state z = [x; λ], λ = ln s,
a random walk (λ⁺ = λ, variance σ_λ²·T_c a step), and gives out the tension-equivalent state
x̃ = E(x, e^{w·λ}) of the controller's model (``equivalent``, w = ``scale_weight``). Its law
(:func:`ekf_adaptive_law`) is the above on z, with

* Φ_m, Γ_m: the zero-order hold at T_c of [A_v  a_λ; 0  0], [B_v; 0] — A_v, B_v the Jacobians of
  the filter model at E·ŝ (:func:`model.symbolic.linearize.linearize`, Coulomb excluded, the mean's C step
  being that model's) and a_λ = ∂f/∂λ = ŝ·(f(x, u; 2) − f(x, u; 1)) the filter's own column
  (``_fz``; only the tendon terms enter it, so smoothing the friction does not change it);
* K from the discrete Riccati equation of the filter's covariance recursion at the point: its
  smoothed augmented discretisation (``discretise``), Q = Γ_w·W·Γ_wᵀ + Γ·V·Γᵀ + σ_λ²·T_c on λ,
  H = [∂h/∂x  0] (y = h(x) does not see s), its R;
* the output x̃ = [∂E/∂x  w·∂E/∂ln s]·ẑ, ∂E by central differences of the filter's ``equivalent``
  (affine in x: the tensions are linear in the positions away from slack; smooth in ln s).

The random walk's eigenvalue is 1 in the open filter; the correction moves it inside the unit
circle where λ is detectable: at a rest holding a force the currents see the tension
(k_t·I = r_s/(τ·η)·T + …) and the encoders its stretch, whose ratio is s·k_w. The steady-state
filter's eigenvalue of the λ mode is reported (:class:`AdaptiveLaw`); where λ is not detectable
(no tension: F = 0) the Riccati equation has no stabilising solution and :class:`Undetectable`
is raised rather than a law with an eigenvalue at 1 that the filter would not have either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from grasp_twin.model.symbolic.dynamics import T_CONTROL, GraspModel
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.linearize import linearize


@dataclass(frozen=True)
class Linear:
    """x⁺ = A·x + B·u, y = C·x + D·u (deviations), as plain matrices."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Dy: np.ndarray | None = None
    """A controller's feedthrough of the sensors' measurement besides its estimate (a
    controller that reads both, ``wants_measurement``): y_out += Dy·y_meas. None: none."""
    By: np.ndarray | None = None
    """The measurement into a controller's own state (a window of past measurements):
    x⁺ += By·y_meas. None: none."""

    @staticmethod
    def static(D: np.ndarray) -> Linear:
        D = np.atleast_2d(np.asarray(D, dtype=float))
        return Linear(np.zeros((0, 0)), np.zeros((0, D.shape[1])), np.zeros((D.shape[0], 0)), D)


class Undetectable(ValueError):
    """The filter's Riccati equation has no stabilising solution at the point (a state it cannot see)."""


def zoh(A: np.ndarray, B: np.ndarray, dt: float = T_CONTROL) -> tuple[np.ndarray, np.ndarray]:
    """(Φ, Γ) of ẋ = A·x + B·u with u held over dt [s] (one matrix exponential)."""
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, B
    E = scipy.linalg.expm(aug * dt)
    return E[:n, :n], E[:n, n:]


def steady_gain(Phi: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, P⁻): the Kalman gain where the recursion P⁻ ← Φ·(P⁻ − K·H·P⁻)·Φᵀ + Q converges (the
    prior's discrete Riccati equation). :class:`Undetectable` where it has no stabilising solution."""
    try:
        P = scipy.linalg.solve_discrete_are(Phi.T, H.T, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise Undetectable(
            f"the filter's Riccati equation has no stabilising solution at the point ({exc}): "
            "a state it cannot see there"
        ) from None
    return P @ H.T @ np.linalg.inv(H @ P @ H.T + R), P


def delayed_filter_law(
    Phi: np.ndarray, Gam: np.ndarray, K: np.ndarray, H: np.ndarray, used: np.ndarray, ny: int, delay: int
) -> Linear:
    """The constant-gain filter d = ``delay`` samples behind (the module's equations): inputs
    [y (ny channels); u], output its estimate rolled forward; ``used`` the filter's channels in y."""
    n, m, d = Phi.shape[0], Gam.shape[1], delay
    S = np.zeros((len(used), ny))  # the used channels out of y
    S[np.arange(len(used)), used] = 1.0
    post_e, post_y = np.eye(n) - K @ H, K @ S  # x̄ = (I − K·H)·x̄⁻ + K·S·y
    # states: the prior x̄⁻ (n), then the pending voltages u_{k−d} … u_{k−1} (m each)
    ne = n + d * m
    A, B, C, D = np.zeros((ne, ne)), np.zeros((ne, ny + m)), np.zeros((n, ne)), np.zeros((n, ny + m))
    A[:n, :n], B[:n, :ny] = Phi @ post_e, Phi @ post_y
    if d == 0:
        B[:n, ny:] = Gam
        C[:, :n], D[:, :ny] = post_e, post_y
        return Linear(A, B, C, D)
    A[:n, n : n + m] = Gam  # the oldest pending voltage drives the filter's prediction
    for i in range(d - 1):  # shift the pending voltages, the newest enters last
        A[n + i * m : n + (i + 1) * m, n + (i + 1) * m : n + (i + 2) * m] = np.eye(m)
    B[n + (d - 1) * m :, ny:] = np.eye(m)
    Phid = np.linalg.matrix_power(Phi, d)
    C[:, :n], D[:, :ny] = Phid @ post_e, Phid @ post_y
    for i in range(d):
        C[:, n + i * m : n + (i + 1) * m] = np.linalg.matrix_power(Phi, d - 1 - i) @ Gam
    return Linear(A, B, C, D)


# --- the adaptive filter --------------------------------------------------------------------
def adaptive_rest(
    est, plant_model: GraspModel, x_plant: np.ndarray, theta_g: float, force: float, iterations: int = 20
) -> tuple[np.ndarray, float]:
    """(x*, λ*): the rest of the filter's model at stiffness e^λ nearest the plant's rest measurement
    h(x_plant) on the filter's channels, in its R⁻¹ metric (Gauss–Newton over θ_g [rad], F [N], λ,
    from the plant's θ_g, F and λ = 0). Where the filter's model is the plant's at the rest (the
    command line's presets: ``structure`` follows ``--plant``) the residual is zero there and
    x* = its rest at (θ_g, F), ŝ = 1; that is the real filter's fixed point at the rest, Coulomb
    excluded (tested). Otherwise it is the compromise of a rest, not the filter's own fixed point
    (which leaves the model moving where no rest fits the readings)."""
    fm, E0 = est.filter_model, est.filter_model.params.E
    rows = [plant_model.measurement_index(c) for c in est.used]
    y = np.asarray(plant_model.measure(x_plant), dtype=float).ravel()[rows]
    w = 1.0 / np.sqrt(np.diag(est.base._R))

    def rest(v: np.ndarray) -> np.ndarray:
        return equilibrium(
            fm.params.replace(E=E0 * math.exp(v[2])), theta_g=float(v[0]), force=float(v[1]), options=fm.options
        ).x

    def residual(v: np.ndarray) -> np.ndarray:
        return w * (np.asarray(est.base._h(rest(v))[0], dtype=float).ravel() - y)

    v = np.array([theta_g, force, 0.0])
    steps = np.array([1e-6, 1e-4, 1e-6])
    r = residual(v)
    for _ in range(iterations):
        if np.max(np.abs(r)) < 1e-6:  # a millionth of a noise σ on every channel
            break
        J = np.column_stack([(residual(v + e) - residual(v - e)) / (2 * e.max()) for e in np.diag(steps)])
        v = v - np.linalg.lstsq(J, r, rcond=None)[0]
        r = residual(v)
    return rest(v), float(v[2])


@dataclass(frozen=True)
class AdaptiveLaw:
    law: Linear
    """Inputs [y; u], output x̃ (the controller model's states); states the prior z̄⁻ = [x̄⁻; λ̄⁻] and
    the pending voltages."""
    K: np.ndarray
    """Steady-state gain, (nx + 1) × the used channels; its last row moves λ."""
    P: np.ndarray
    """Steady-state prior covariance of z [units of z²]."""
    z_op: np.ndarray
    """The filter's state at the point, [x*; λ*]."""
    x_tilde: np.ndarray
    """What the controller is given there, E(x*, e^{w·λ*})."""
    stiffness_pole: complex
    """Eigenvalue of the steady-state filter Φ_s·(I − K·H) in which λ participates most (the product
    of its left and right eigenvectors' λ entries) [–]."""
    filter_poles: np.ndarray
    """All eigenvalues of Φ_s·(I − K·H) [–]."""

    def describe(self) -> dict:
        z = self.stiffness_pole
        tau = -T_CONTROL / math.log(abs(z)) if 0 < abs(z) < 1 else math.inf
        return {
            "scale": float(math.exp(self.z_op[-1])),
            "stiffness_pole": [z.real, z.imag],
            "stiffness_time_constant_s": tau if math.isfinite(tau) else None,
            "stiffness_std": float(math.sqrt(self.P[-1, -1])),
            "filter_spectral_radius": float(np.abs(self.filter_poles).max()),
        }


def equivalent_jacobian(est, x: np.ndarray, lam: float, h: float = 1e-6) -> np.ndarray:
    """∂x̃/∂[x; λ] of x̃ = est.equivalent(x, e^{w·λ}), central differences (nd × (nx + 1))."""
    w = est._w
    f = lambda xx, ll: est.equivalent(xx, math.exp(w * ll))  # noqa: E731
    cols = []
    for i in range(len(x)):
        e = np.zeros(len(x))
        e[i] = h * max(1.0, abs(x[i]))
        cols.append((f(x + e, lam) - f(x - e, lam)) / (2 * e[i]))
    cols.append((f(x, lam + h) - f(x, lam - h)) / (2 * h))
    return np.column_stack(cols)


def ekf_adaptive_law(est, x_op: np.ndarray, lam_op: float, u_op: np.ndarray, channels: tuple[str, ...]) -> AdaptiveLaw:
    """The adaptive filter ``est`` (an :class:`model.estimation.ekf_adaptive.AdaptiveEKF`) at the point (x_op of
    its model, λ_op, the voltages u_op [V]) as a steady-state linear law (the module's equations);
    ``channels``: the sensors' channels, the law's y."""
    fm = est.filter_model
    nx = fm.nx
    z_op = np.append(np.asarray(x_op, dtype=float), lam_op)
    s = math.exp(lam_op)
    # the covariance's pieces: the smoothed augmented step, its noise, the random walk's
    Phi_s, Gam_s, Gw, _ = est.discretise(z_op, u_op)
    Q = Gw @ est.base._W @ Gw.T + Gam_s @ est.base._V @ Gam_s.T
    Q[-1, -1] += est._q_lam
    H = np.hstack([np.asarray(est.base._h(x_op)[1], dtype=float), np.zeros((len(est.used), 1))])
    try:
        K, P = steady_gain(Phi_s, H, Q, est.base._R)
    except Undetectable as exc:
        T = np.asarray(est._T(x_op, lam_op)[0], dtype=float).ravel()
        raise Undetectable(
            f"{exc}; the tendon tensions there are {np.round(T, 4).tolist()} N, and without a tension "
            "the stiffness scale ln s is in no reading (its random walk keeps its eigenvalue at 1)"
        ) from None
    # the mean's step: the filter model at E·ŝ, Coulomb excluded, with the filter's own λ column
    sys = linearize(fm.params.replace(E=fm.params.E * s), x_op, u_op, options=fm.options)
    a_lam = np.asarray(est._fz(z_op, u_op)[1], dtype=float)[:nx, -1]
    Ac = np.zeros((nx + 1, nx + 1))
    Ac[:nx, :nx], Ac[:nx, -1] = np.asarray(sys.A), a_lam
    Bc = np.vstack([np.asarray(sys.B), np.zeros((1, fm.nu))])
    Phi, Gam = zoh(Ac, Bc)
    base = delayed_filter_law(Phi, Gam, K, H, est.base._pos, len(channels), est.delay)
    Ez = equivalent_jacobian(est, z_op[:nx], lam_op)
    law = Linear(base.A, base.B, Ez @ base.C, Ez @ base.D)
    evals, right = np.linalg.eig(Phi_s @ (np.eye(nx + 1) - K @ H))
    share = np.abs(np.linalg.inv(right)[:, -1] * right[-1])  # λ's participation factor in each mode
    return AdaptiveLaw(
        law,
        K,
        P,
        z_op,
        est.equivalent(z_op[:nx], math.exp(est._w * lam_op)),
        complex(evals[int(np.argmax(share))]),
        evals,
    )


__all__ = [
    "AdaptiveLaw",
    "Linear",
    "Undetectable",
    "adaptive_rest",
    "delayed_filter_law",
    "ekf_adaptive_law",
    "equivalent_jacobian",
    "steady_gain",
    "zoh",
]
