"""Closed-loop analysis: a controller, its estimator, the sensors and the plant linearised together.

At an operating point — the plant's equilibrium holding F_ref with the jaw at rest at θ_op,
the reference held at θ_ref = θ_op — every part of the loop of :mod:`oracle.harness` is a
linear discrete-time system at the control period T_c = 1 ms (deviations from the point):

* plant: x⁺ = Φ·x + Γ·u, the zero-order-hold discretisation Φ = e^{A·T_c}, Γ = ∫₀^T e^{Aτ}dτ·B
  of :func:`model.symbolic.linearize.linearize` (Coulomb excluded, as it excludes it). The simulated
  plant is 500 explicit-Euler substeps of 2 µs, whose own linear part differs from this by
  O(λ·2 µs) on each mode (≈ 2 % on the electrical pole, ≈ 9.4e3 1/s, far less on the rest);
* sensors: y_k = H·x_{k−d}, H = ∂h/∂x (``GraspModel.measure``) with the difference velocity
  (θ_k − θ_{k−1})/T_c where the sensors compute it, and a delay line of d samples; the
  encoder's rounding and the current noise are not linear and are left out;
* estimator: none (x̂ = the channels named like the controller model's states), or the EKF's
  steady-state form: the filter a step behind d samples, x̄⁻⁺ = Φ_m·x̄ + Γ_m·u_{k−d},
  x̄ = x̄⁻ + K·(y − H·x̄⁻), x̂ = Φ_m^d·x̄ + Σ Φ_m^{d−1−i}·Γ_m·u_{k−d+i}, with the mean's
  prediction (Φ_m, Γ_m) the one the EKF uses (``"plant"``: the design model's step, Coulomb
  excluded, ZOH as the plant's; ``"linear"``: the tanh-smoothed step) and K the steady-state
  Kalman gain of its covariance recursion at the point (the discrete Riccati equation with the
  smoothed Φ, its W, V and R), i.e. what its gain converges to while the estimate stays there;
  or the stiffness-adaptive EKF's the same way on its state [x; ln s], its output the tension-
  equivalent state it gives the controller, linearised in x and ln s (:mod:`oracle.filter_law`),
  at the rest of its model that fits the plant's rest readings (its ŝ there);
* controller: LQR and PID by their exact linear laws, integrators included (unsaturated,
  conditional integration running); a controller with a ``linear_law(θ, x̂_op) -> Linear``
  method by that (inputs x̂, outputs the voltages, its own states: the hook for a controller
  with a memory, linearised at (θ_ref, F_ref) as integral action rests); any other controller
  with a ``jacobian(x, k)`` method (the exported policy: autograd through its observation map)
  as the memoryless law u = J·x̂, at the rest its loop settles to (:func:`rest_point`).

The loops that matter are broken at the plant input in modal coordinates,
[V_c, V_d] = T·[V_1, V_2] with T = :func:`model.symbolic.linearize.modal_split`: the common mode sets
the grasp force, the differential mode turns the jaw. Each loop is broken one at a time,
the other closed, on the controller's side of the estimator (the estimator is given the
voltage the controller commands, as in the harness): L_i(z) is minus the transfer from the
injection at mode i of the plant input to mode i of the controller's output, so the loop
closes as 1 + L_i = 0 and ``control.stability_margins`` reads its margins.

States whose rows of Φ − I and Γ are zero (a friction node in its stick band, realistic
preset) keep an eigenvalue at exactly 1 that no controller moves; they are reported as
frozen and left out of the spectral radius. With the nodes stuck the jaw hangs between fixed
springs, out of the motors' reach: a controller's integral of the jaw error then keeps an
eigenvalue at 1 (flagged "marginal"), the linear picture of the backlash.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import control
import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import Reference, reference_from_seed
from grasp_twin.model.settings import setting, validate
from grasp_twin.model.symbolic.dynamics import T_CONTROL, GraspModel, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.linearize import linearize, modal_split

from .filter_law import Linear, Undetectable, adaptive_rest, delayed_filter_law, ekf_adaptive_law, steady_gain, zoh
from .lqr import LQRIntegral
from .pid import DecoupledPID

MARGINAL = 1e-9
"""|ρ − 1| within which a spectral radius is marginal (an eigenvalue at 1 to rounding) [–]."""
MODES = ("common", "differential")
"""The modal loops, in the order of the rows of ``modal_split()``."""


@dataclass(frozen=True)
class Thresholds:
    """What a loop must keep to pass: margins below these are flagged."""

    gain_margin: float = setting(6.0, "dB", min=0.0, min_inclusive=True)
    """Smallest gain margin of each modal loop [dB]."""
    phase_margin: float = setting(30.0, "deg", min=0.0, min_inclusive=True, max=180.0)
    """Smallest phase margin of each modal loop [deg]."""

    def __post_init__(self) -> None:
        validate(self)


def constant_reference(theta: float) -> Reference:
    """θ_ref(t) = θ [rad] for all t (the reference held at an operating point)."""
    return Reference("sin", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 0.0, float(theta))


def _measure_jacobian(model: GraspModel, x: np.ndarray) -> np.ndarray:
    return np.asarray(ca.Function("H", [model.x], [ca.jacobian(model.measure(model.x), model.x)])(x), dtype=float)


# --- the parts ----------------------------------------------------------------------------
def sensor_law(model: GraspModel, spec: SensorSpec, x_op: np.ndarray) -> tuple[Linear, tuple[str, ...]]:
    """The sensors as a linear system from the plant's state to the channels (and their names)."""
    sensors = spec.build(model)
    channels = sensors.channels
    H_all = _measure_jacobian(model, x_op)
    H = H_all[[model.measurement_index(c) for c in channels]]
    ny, nx = H.shape
    diff = (
        []
        if spec.name == "ideal" or spec.velocity != "difference"
        else [
            (channels.index(w), model.measurement_index(a))
            for a, w in (("theta_m1", "omega_m1"), ("theta_m2", "omega_m2"))
            if w in channels
        ]
    )
    # sample s_k = H_s·x_k + G_s·θ_prev,  θ_prev⁺ = H_θ·x_k
    na = len(diff)
    Hs, Gs, Ht = H.copy(), np.zeros((ny, na)), np.zeros((na, nx))
    for j, (iw, ia) in enumerate(diff):
        Hs[iw] = H_all[ia] / T_CONTROL
        Gs[iw, j] = -1.0 / T_CONTROL
        Ht[j] = H_all[ia]
    d = int(spec.delay or 0)
    ns = na + d * ny
    A, B, C, D = np.zeros((ns, ns)), np.zeros((ns, nx)), np.zeros((ny, ns)), np.zeros((ny, nx))
    B[:na] = Ht
    if d == 0:
        C[:, :na], D = Gs, Hs
    else:  # line slots: newest (ŝ_{k−1}) first, oldest (ŝ_{k−d}) read out
        s0 = na
        A[s0 : s0 + ny, :na], B[s0 : s0 + ny] = Gs, Hs
        for i in range(1, d):
            A[s0 + i * ny : s0 + (i + 1) * ny, s0 + (i - 1) * ny : s0 + i * ny] = np.eye(ny)
        C[:, s0 + (d - 1) * ny :] = np.eye(ny)
    return Linear(A, B, C, D), channels


def ekf_law(
    design: GraspModel,
    spec: EstimatorSpec,
    sensors_spec: SensorSpec,
    plant_model: GraspModel,
    x_op: np.ndarray,
    u_op: np.ndarray,
    channels: tuple[str, ...],
) -> tuple[Linear, np.ndarray]:
    """The EKF's steady-state linear update at (x_op, u_op) of the design model: inputs [y; u]
    (the channels, the commanded voltages), output x̂; and its gain K (states × used channels)."""
    ekf = spec.build(design, sensors_spec.build(plant_model))
    # the EKF's own pieces (model/estimation/ekf.py): its smoothed discretisation, noise and measurement rows
    Phi_s, Gam_s, Gw, _ = ekf.discretise(x_op, u_op)
    Q = Gw @ ekf._W @ Gw.T + Gam_s @ ekf._V @ Gam_s.T
    H = np.asarray(ekf._h(x_op)[1], dtype=float)
    K, _ = steady_gain(Phi_s, H, Q, ekf._R)
    if ekf.prediction == "plant":
        sys = linearize(design.params, x_op, u_op, options=design.options)
        Phi, Gam = zoh(np.asarray(sys.A), np.asarray(sys.B))
    else:
        Phi, Gam = Phi_s, Gam_s
    return delayed_filter_law(Phi, Gam, K, H, ekf._pos, len(channels), ekf.delay), K


def measured_law(state_names: tuple[str, ...], channels: tuple[str, ...]) -> Linear:
    """x̂ = the channels named like the states (inputs [y; u], u unused)."""
    D = np.zeros((len(state_names), len(channels) + 2))
    for i, name in enumerate(state_names):
        D[i, channels.index(name)] = 1.0
    return Linear.static(D)


def controller_law(
    controller,
    theta: float,
    x_op: np.ndarray,
    y_op: np.ndarray | None = None,
    u_op: np.ndarray | None = None,
    channels: tuple[str, ...] = (),
) -> Linear:
    """The controller's linear law at the operating point: inputs x̂ (the design model's states),
    outputs [V_1, V_2], states its integrators. Unsaturated: conditional integration running.
    A controller that reads the measurement too (``wants_measurement``) is given the rest's
    measurement ``y_op`` (of ``channels``) and voltages ``u_op`` and returns ``Dy`` as well."""
    T = T_CONTROL
    n = len(x_op)
    if isinstance(controller, LQRIntegral):
        # u = u_ff − K_x·(x̂ − x_ff) − K_z·z,   z⁺ = z + T·(C·x̂ − [F_ref, θ_ref])
        Kx, Kz = controller.K[:, :n], controller.K[:, n:]
        return Linear(np.eye(2), T * controller.C, -Kz, -Kx)
    if isinstance(controller, DecoupledPID):
        return _pid_law(controller, theta, n)
    own = getattr(controller, "linear_law", None)
    if own is not None:  # a controller with a state of its own (a history, a residual on an integrator)
        if getattr(controller, "wants_measurement", False) is True:
            return own(theta, x_op, y_op, u_op, channels)
        if getattr(controller, "law_reads_voltage", False) is True:  # its states rest with the held voltage
            return own(theta, x_op, u_op)
        return own(theta, x_op)
    jac = getattr(controller, "jacobian", None)
    if jac is None:
        raise TypeError(
            f"controller {controller.name!r} has no linear law (lqr, pid, or a controller with "
            "jacobian(x, k), the exported policy)"
        )
    controller.reset(constant_reference(theta), x_op)
    return Linear.static(np.asarray(jac(x_op, 0), dtype=float))


def _pid_law(pid: DecoupledPID, theta: float, n: int) -> Linear:
    """z = [∫e_c, ∫e_d, ∫(θ_ref − θ_g)]; e = x_ff(θ_ref + K_o·z_3) − x̂ (rate 0), so
    δe = a_x·K_o·z_3 − δx̂ with a_x, a_u the feedforward's slopes in θ (it is affine in θ)."""
    T, h = T_CONTROL, 1e-3
    (xp, up), (xm, um) = pid.ff.at(theta + h, 0.0), pid.ff.at(theta - h, 0.0)
    ax, au = (xp - xm) / (2 * h), (up - um) / (2 * h)
    ig = STATE_NAMES.index("theta_g")
    Pc, Pd, Wc, Wd = pid.modal_rows(n)
    ko = pid.k_outer
    Ez = np.zeros((n, 3))
    Ez[:, 2] = ax * ko  # δe = Ez·z − δx̂
    kic, kid = pid.gains_c[1], pid.gains_d[1]
    # v = [v_c; v_d] = Vz·z + Vx·δx̂
    Vz = np.vstack(
        [
            Wc @ Ez + np.array([kic, 0.0, 0.5 * (au[0] + au[1]) * ko]),
            Wd @ Ez + np.array([0.0, kid, 0.5 * (au[0] - au[1]) * ko]),
        ]
    )
    Vx = -np.vstack([Wc, Wd])
    to_u = np.array([[1.0, 1.0], [1.0, -1.0]])  # V_1 = v_c + v_d, V_2 = v_c − v_d
    ejaw = np.zeros(n)
    ejaw[ig] = -1.0
    A = np.eye(3) + T * np.vstack([Pc @ Ez, Pd @ Ez, np.zeros(3)])
    B = T * np.vstack([-Pc, -Pd, ejaw])
    return Linear(A, B, to_u @ Vz, to_u @ Vx)


# --- the loop -----------------------------------------------------------------------------
def _system(
    law: Linear, inputs: list[str], outputs: list[str], name: str, extra: list[str] | None = None
) -> control.StateSpace:
    """One part of the loop as a named discrete system; ``extra`` names the measurement inputs of a
    controller that reads it besides its estimate (``Linear.By``, ``Linear.Dy``)."""
    B, D = law.B, law.D
    if extra:
        n_y = len(extra)
        B = np.hstack([B, law.By if law.By is not None else np.zeros((law.A.shape[0], n_y))])
        D = np.hstack([D, law.Dy if law.Dy is not None else np.zeros((law.C.shape[0], n_y))])
        inputs = inputs + extra
    return control.ss(
        law.A,
        B,
        law.C,
        D,
        T_CONTROL,
        inputs=inputs,
        outputs=outputs,
        states=[f"{name}.{i}" for i in range(law.A.shape[0])],
        name=name,
    )


def _assemble(
    Phi: np.ndarray, Gam: np.ndarray, sens: Linear, est: Linear, ctl: Linear
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the loop broken at the plant input: input the plant's voltages w [V],
    output the controller's voltages r [V]; state [plant, sensors, estimator, controller].
    The parts are joined by their signal names with ``control.interconnect``: the plant's state
    x into the sensors, their measurement y into the estimator (and into a controller that reads
    it), the estimate x̂ into the controller, and its voltages r back into the estimator."""
    nx, ny, nu = Phi.shape[0], sens.C.shape[0], Gam.shape[1]
    if np.any(est.D[:, ny:]):
        raise ValueError(
            "an estimator whose estimate feeds the commanded voltage straight through has an algebraic loop"
        )
    x, y = [f"x[{i}]" for i in range(nx)], [f"y[{i}]" for i in range(ny)]
    xh, w, r = (
        [f"xh[{i}]" for i in range(est.C.shape[0])],
        [f"w[{i}]" for i in range(nu)],
        [f"r[{i}]" for i in range(nu)],
    )
    reads_y = ctl.Dy is not None or ctl.By is not None
    parts = [
        _system(Linear(Phi, Gam, np.eye(nx), np.zeros((nx, nu))), w, x, "plant"),
        _system(sens, x, y, "sensors"),
        _system(est, y + r, xh, "estimator"),
        _system(ctl, xh, r, "controller", y if reads_y else None),
    ]
    loop = control.interconnect(parts, inplist=w, outlist=r, inputs=w, outputs=r, check_unused=False)
    if np.any(loop.D):
        raise ValueError("the loop broken at the plant input has a feedthrough: an algebraic loop")
    return np.asarray(loop.A), np.asarray(loop.B), np.asarray(loop.C)


@dataclass(frozen=True)
class Pole:
    z: complex
    """Closed-loop eigenvalue of the 1 ms step [–]."""
    frequency: float
    """Natural frequency |s| of its continuous equivalent s = ln(z)/T_c [rad/s] (inf for z = 0)."""
    damping: float
    """Damping ratio −Re(s)/|s| [–] (1 for z = 0, a pure delay; NaN for z = 1)."""


def pole(z: complex) -> Pole:
    """z with its continuous-equivalent frequency and damping, s = ln(z)/T_c (principal branch)."""
    z = complex(z)
    if abs(z) < 1e-300:
        return Pole(z, math.inf, 1.0)
    if abs(z - 1.0) < 1e-12:  # an integrator, to rounding
        return Pole(z, 0.0, math.nan)
    s = np.log(z) / T_CONTROL
    wn = abs(s)
    return Pole(z, float(wn), float(-s.real / wn) if wn > 0 else math.nan)


@dataclass(frozen=True)
class Margins:
    gain_db: float
    """Upper gain margin: the smallest gain increase that destabilises, 20·log10(GM) at the phase
    crossovers where |L| < 1 [dB]; inf where there is none."""
    gain_lower_db: float
    """Lower gain margin: the smallest gain decrease that destabilises (a conditionally stable
    loop, e.g. two integrators), at the phase crossovers where |L| > 1 [dB, ≤ 0]; −inf where none."""
    phase_deg: float
    """Phase margin, the smallest over the gain crossovers [deg]; inf where |L| never crosses 1."""
    phase_crossover: float
    """Frequency of the upper gain margin [rad/s] (NaN if none)."""
    gain_crossover: float
    """Frequency of the phase margin [rad/s] (NaN if none)."""
    stability_margin: float
    """min |1 + L(e^{jωT})|, the distance of the Nyquist curve from −1 [–]."""


def frequency_response(L: control.StateSpace, w: np.ndarray) -> np.ndarray:
    """L(e^{jωT}) of a SISO discrete state space at the frequencies w [rad/s]: one batched solve
    of (zI − A)·v = B (what ``control.frequency_response`` computes, some 50× faster here)."""
    A, B, C, D = (np.asarray(M, dtype=float) for M in (L.A, L.B, L.C, L.D))
    z = np.exp(1j * w * L.dt)
    n = A.shape[0]
    v = np.linalg.solve(z[:, None, None] * np.eye(n) - A, np.broadcast_to(B, (len(w), n, 1)))
    return (C @ v)[:, 0, 0] + D[0, 0]


def loop_margins(L: control.StateSpace, points: int = 2000) -> Margins:
    """The margins of the SISO loop L (closed as 1 + L = 0), from ``control.stability_margins``
    on L's exact frequency response at ``points`` frequencies, log-spaced from 1e-2 rad/s to the
    Nyquist frequency π/T_c (every crossover, so the upper and lower gain margins are told apart;
    a negative L(−1) is the crossover at π/T_c, where the grid ends).

    Its default ``"poly"`` method goes through a transfer function, which for the ~20 states of
    these loops finds crossovers that the frequency response does not have (seen on PID: a
    phase margin of 21° where the response's is 58°); the response is computed from the state
    space (:func:`frequency_response`).
    """
    dt = L.dt if L.dt not in (None, True) else T_CONTROL
    w = np.logspace(-2, np.log10(np.pi / dt), points)
    H = frequency_response(L, w)
    mag, phase = np.abs(H), np.degrees(np.unwrap(np.angle(H)))
    gm, pm, _sm, wpc, wgc, _ = (
        np.atleast_1d(np.asarray(v, dtype=float)) for v in control.stability_margins((mag, phase, w), returnall=True)
    )
    # at the Nyquist frequency L is real: negative there, it is a phase crossover the grid ends on
    nyq = float(np.real(H[-1]))
    if nyq < 0 and not np.any(np.isclose(wpc, w[-1], rtol=1e-6)):
        gm, wpc = np.append(gm, -1.0 / nyq), np.append(wpc, w[-1])
    db = 20 * np.log10(np.where(gm > 0, gm, np.nan))
    up, low = np.isfinite(db) & (db > 0), np.isfinite(db) & (db < 0)
    i_up = int(np.argmin(np.where(up, db, np.inf))) if up.any() else None
    i_pm = int(np.argmin(pm)) if pm.size else None
    return Margins(
        float(db[i_up]) if i_up is not None else math.inf,
        float(db[low].max()) if low.any() else -math.inf,
        float(pm[i_pm]) if i_pm is not None else math.inf,
        float(wpc[i_up]) if i_up is not None else math.nan,
        float(wgc[i_pm]) if i_pm is not None else math.nan,
        float(np.abs(1 + H).min()),
    )


@dataclass
class PointAnalysis:
    theta: float
    """Operating point: the reference held at θ_ref = θ [rad]."""
    theta_g: float
    """The jaw's angle at the loop's rest there [rad] (θ for integral action; a policy's may differ)."""
    force: float
    """The grasp force at the loop's rest [N] (F_ref for integral action)."""
    u_op: np.ndarray
    """The plant's holding voltages there [V]."""
    closed_loop: control.StateSpace
    """The whole loop (plant, sensors, estimator, controller), input the plant's voltages added to
    the controller's [V], output the controller's voltages [V]; dt = T_c."""
    open_loop: control.StateSpace
    """The loop broken at the plant input: from the plant's voltages to the controller's [V]."""
    loops: dict[str, control.StateSpace]
    """L_i of each modal loop (the other closed), closed as 1 + L_i = 0."""
    margins: dict[str, Margins]
    """The margins of each L_i."""
    poles: list[Pole]
    """Closed-loop eigenvalues, the frozen states' left out, largest |z| first."""
    frozen: list[str]
    """Plant states that no input or state moves (a stuck friction node), their eigenvalue 1 left out."""
    spectral_radius: float
    """max |z| of ``poles`` [–]."""
    flags: list[str] = field(default_factory=list)
    """What fails: instability, a margin below its threshold, saturation at the point (sentences)."""
    codes: list[str] = field(default_factory=list)
    """The same as short tags: "unstable", "GM common", "GM↓ differential", "PM common", "saturated"."""
    estimator: dict = field(default_factory=dict)
    """The adaptive filter's point (ekf-adaptive; empty otherwise): its ŝ there, the eigenvalue and
    time constant of its stiffness mode, σ of ln s, its spectral radius (``AdaptiveLaw.describe``)."""

    def summary(self) -> dict:
        """Plain data; a margin or frequency is null where the loop has none (no crossover; z = 0 or 1)."""

        def num(v: float) -> float | None:  # JSON has no NaN or ∞: null (no such crossover, or z = 1)
            return None if v is None or not math.isfinite(v) else v

        least = min(self.poles, key=lambda p: p.damping if np.isfinite(p.damping) else math.inf)
        return {
            "theta_rad": self.theta,
            "theta_g_rad": self.theta_g,
            "F_g_N": self.force,
            "u_op_V": self.u_op.tolist(),
            "spectral_radius": self.spectral_radius,
            "least_damped": {
                "z": [least.z.real, least.z.imag],
                "frequency_rad_s": num(least.frequency),
                "damping": num(least.damping),
            },
            "poles": [
                {"z": [p.z.real, p.z.imag], "frequency_rad_s": num(p.frequency), "damping": num(p.damping)}
                for p in self.poles
            ],
            "frozen_states": self.frozen,
            "margins": {
                m: {
                    "gain_dB": num(g.gain_db),
                    "gain_lower_dB": num(g.gain_lower_db),
                    "phase_deg": num(g.phase_deg),
                    "phase_crossover_rad_s": num(g.phase_crossover),
                    "gain_crossover_rad_s": num(g.gain_crossover),
                    "stability_margin": g.stability_margin,
                }
                for m, g in self.margins.items()
            },
            "flags": self.flags,
            "codes": self.codes,
        } | ({"estimator": self.estimator} if self.estimator else {})


class NoRestPoint(ValueError):
    """A memoryless controller whose loop has no rest near the reference within V_max."""


def rest_point(controller, theta: float, plant: Plant, estimate, iterations: int = 100, measure=None):
    """(θ_g [rad], F_g [N], Equilibrium) where a controller without integral action holds the plant at
    rest with the reference held at θ: u(x̂) = the holding voltage of the plant's rest at (θ_g, F_g);
    Newton from (θ, F_ref) with the slopes by central differences (the equilibria are smooth). A
    controller with a window (``rest_output(θ, y, u, channels)``: its output with every slot at
    (y, u)) is given ``measure(eq) -> (y, channels)`` and its rest is rest_output = u; one whose state is
    the previous voltage (``held_output(θ, x̂, u)``: its output with that state at u) rests where
    held_output = u."""
    controller.reset(
        constant_reference(theta),
        estimate(equilibrium(plant.params, theta_g=theta, options=plant.options), theta, plant.params.F_ref),
    )
    windowed = getattr(controller, "rest_output", None)
    held = getattr(controller, "held_output", None)

    def residual(v: np.ndarray):
        eq = equilibrium(plant.params, theta_g=float(v[0]), force=float(v[1]), options=plant.options)
        if held is not None:
            x_hat = estimate(eq, float(v[0]), float(v[1]))
            return np.asarray(held(theta, x_hat, eq.u), dtype=float) - eq.u, eq
        if windowed is not None:
            y, channels = measure(eq)
            return np.asarray(windowed(theta, y, eq.u, channels), dtype=float) - eq.u, eq
        return np.asarray(controller.act(estimate(eq, float(v[0]), float(v[1])), 0), dtype=float) - eq.u, eq

    v = np.array([theta, plant.params.F_ref])
    steps = np.array([1e-4, 1e-3])
    r, eq = residual(v)
    for _ in range(iterations):
        if np.max(np.abs(r)) < 1e-5:
            return float(v[0]), float(v[1]), eq
        J = np.column_stack([(residual(v + e)[0] - residual(v - e)[0]) / (2 * e.max()) for e in np.diag(steps)])
        try:
            dv = np.linalg.solve(J, r)
        except np.linalg.LinAlgError:  # the voltages do not move with (θ_g, F_g) here (a saturated network)
            raise NoRestPoint(
                f"controller {controller.name!r}: no rest of the loop found near θ_ref = {theta:.4g} rad "
                f"(its voltages do not depend on the rest's angle and force there: singular slopes, "
                f"{np.abs(r).max():.3g} V from holding)"
            ) from None
        # backtracking: a network's ReLU kinks make the slopes piecewise, and a full step can overshoot one
        r_new, eq_new = r, eq
        for _half in range(12):
            try:
                r_new, eq_new = residual(v - dv)
            except ValueError:  # a step to where the plant holds no rest (e.g. a negative force): shorter
                dv = dv / 2
                continue
            if np.max(np.abs(r_new)) < np.max(np.abs(r)):
                break
            dv = dv / 2
        else:
            raise NoRestPoint(
                f"controller {controller.name!r}: no rest of the loop found near θ_ref = {theta:.4g} "
                f"rad (Newton stalled {np.abs(r).max():.3g} V from holding)"
            )
        v, r, eq = v - dv, r_new, eq_new
        steps = np.minimum(steps, np.maximum(np.abs(dv), [1e-7, 1e-6]))  # slopes on the scale of the step
    raise NoRestPoint(
        f"controller {controller.name!r}: no rest of the loop found near θ_ref = {theta:.4g} rad "
        f"(the voltages still {np.abs(r).max():.3g} V from holding after {iterations} Newton steps)"
    )


def operating_points(seed: int, points: int, duration: float = 3.0) -> list[float]:
    """θ_ref [rad] of the reference of ``seed`` at ``points`` instants evenly over [0, duration) [s]."""
    ref = reference_from_seed(seed)
    return [float(ref(t)) for t in np.arange(points) * (duration / points)]


def analyze_point(
    controller,
    theta: float,
    plant: Plant | None = None,
    design: GraspParams | None = None,
    sensors: SensorSpec | None = None,
    estimator: EstimatorSpec | None = None,
    thresholds: Thresholds | None = None,
) -> PointAnalysis:
    """The loop of ``controller`` (built on ``design``) on ``plant`` through ``sensors`` and
    ``estimator`` (None: the measured state), linearised at the rest holding F_ref at θ [rad]."""
    plant = plant or Plant()
    design = design or getattr(controller, "params", None) or GraspParams()
    sensors = sensors or SensorSpec()
    th = thresholds or Thresholds()
    pm = plant.model()
    design_model = Plant(design, ModelOptions()).model()
    names = design_model.state_names
    measured = estimator is None or estimator.name == "measured"
    channels = sensors.build(pm).channels
    if measured:
        H_op = _measure_jacobian(pm, equilibrium(plant.params, theta_g=theta, options=plant.options).x)
        readout = (
            measured_law(names, channels).D[:, : len(channels)] @ H_op[[pm.measurement_index(c) for c in channels]]
        )

    adaptive = estimator is not None and estimator.name == "ekf-adaptive"
    filt = estimator.build(design_model, sensors.build(pm)) if adaptive else None
    rests: dict[tuple[float, float], tuple[np.ndarray, float]] = {}

    def filter_rest(eq_plant, th: float, force: float) -> tuple[np.ndarray, float]:
        key = (th, force)
        if key not in rests:
            rests[key] = adaptive_rest(filt, pm, eq_plant.x, th, force)
        return rests[key]

    def estimate(eq_plant, th: float, force: float) -> np.ndarray:
        # at rest: the measured channels of the plant (h linear), the design model's rest there (EKF),
        # or the tension-equivalent state of the adaptive filter's rest (ekf-adaptive)
        if measured:
            return readout @ eq_plant.x
        if adaptive:
            x_f, lam = filter_rest(eq_plant, th, force)
            return filt.equivalent(x_f, math.exp(filt._w * lam))
        return equilibrium(design, theta_g=th, force=force).x

    def measure(eq_plant) -> tuple[np.ndarray, tuple[str, ...]]:
        y = np.asarray(pm.measure(eq_plant.x), dtype=float).ravel()
        return y[[pm.measurement_index(c) for c in channels]], channels

    windowed = getattr(controller, "rest_output", None) is not None
    if not windowed and (
        isinstance(controller, (LQRIntegral, DecoupledPID))
        or (getattr(controller, "linear_law", None) is not None and getattr(controller, "integral_action", True))
    ):
        # integral action (and a controller's own law, which is taken to have it unless it says
        # ``integral_action`` False): rest at (θ_ref, F_ref)
        eq = equilibrium(plant.params, theta_g=theta, options=plant.options)
        theta_g, force = theta, plant.params.F_ref
    else:
        theta_g, force, eq = rest_point(controller, theta, plant, estimate, measure=measure)
    lin = linearize(plant.params, eq.x, eq.u, options=plant.options)
    Phi, Gam = zoh(np.asarray(lin.A), np.asarray(lin.B))
    sens, _ = sensor_law(pm, sensors, eq.x)
    x_hat = estimate(eq, theta_g, force)
    estimator_info: dict = {}
    if measured:
        est = measured_law(names, channels)
    elif adaptive:
        x_f, lam = filter_rest(eq, theta_g, force)
        adapt = ekf_adaptive_law(filt, x_f, lam, np.asarray(eq.u, dtype=float), channels)
        est, estimator_info = adapt.law, adapt.describe()
    else:
        est, _ = ekf_law(design_model, estimator, sensors, pm, x_hat, eq.u, channels)
    y_op = measure(eq)[0] if getattr(controller, "wants_measurement", False) is True else None
    ctl = controller_law(controller, theta, x_hat, y_op, np.asarray(eq.u, dtype=float), channels)
    A, B, C = _assemble(Phi, Gam, sens, est, ctl)
    dt = T_CONTROL
    labels = (
        [f"plant.{n}" for n in pm.state_names]
        + [f"sensors.{i}" for i in range(sens.A.shape[0])]
        + [f"estimator.{i}" for i in range(est.A.shape[0])]
        + [f"controller.{i}" for i in range(ctl.A.shape[0])]
    )
    inputs, outputs = ["V_1", "V_2"], ["V_1 (controller)", "V_2 (controller)"]
    Acl = A + B @ C
    open_loop = control.ss(A, B, C, np.zeros((2, 2)), dt, states=labels, inputs=inputs, outputs=outputs)
    closed = control.ss(Acl, B, C, np.zeros((2, 2)), dt, states=labels, inputs=inputs, outputs=outputs)
    M = modal_split()
    Bm, Cm = B @ np.linalg.inv(M), M @ C
    loops, margins = {}, {}
    for i, mode in enumerate(MODES):
        j = 1 - i
        Ai = A + np.outer(Bm[:, j], Cm[j])
        loops[mode] = control.ss(
            Ai,
            Bm[:, [i]],
            -Cm[[i]],
            0.0,
            dt,
            states=labels,
            inputs=[f"V_{mode[0]}"],
            outputs=[f"-V_{mode[0]} (controller)"],
            name=f"L_{mode}",
        )
        margins[mode] = loop_margins(loops[mode])
    nx = Phi.shape[0]
    frozen_idx = [
        i
        for i in range(nx)
        if np.allclose(Phi[i], np.eye(nx)[i], atol=1e-12, rtol=0) and np.allclose(Gam[i], 0.0, atol=1e-12, rtol=0)
    ]
    keep = [i for i in range(Acl.shape[0]) if i not in frozen_idx]
    z = np.linalg.eigvals(Acl[np.ix_(keep, keep)])
    poles = sorted((pole(v) for v in z), key=lambda p: -abs(p.z))
    rho = float(max(abs(p.z) for p in poles))
    flags, codes = [], []
    if rho > 1.0 + MARGINAL:
        flags.append(f"unstable: spectral radius {rho:.6g} > 1")
        codes.append("unstable")
    elif rho >= 1.0 - MARGINAL:
        flags.append(
            f"marginal: spectral radius 1 within {MARGINAL:g} (an eigenvalue at z = 1 no input moves: "
            "an integrator the plant cannot reach)"
        )
        codes.append("marginal")
    for mode, g in margins.items():
        if g.gain_db < th.gain_margin:
            flags.append(f"{mode} gain margin {g.gain_db:.3g} dB < {th.gain_margin:g} dB")
            codes.append(f"GM {mode}")
        if g.gain_lower_db > -th.gain_margin:
            flags.append(f"{mode} lower gain margin {g.gain_lower_db:.3g} dB > −{th.gain_margin:g} dB")
            codes.append(f"GM↓ {mode}")
        if g.phase_deg < th.phase_margin:
            flags.append(f"{mode} phase margin {g.phase_deg:.3g}° < {th.phase_margin:g}°")
            codes.append(f"PM {mode}")
    if np.any(np.abs(eq.u) >= plant.params.V_max):
        flags.append(f"saturated at the point: u = {eq.u.round(3).tolist()} V, V_max = {plant.params.V_max:g} V")
        codes.append("saturated")
    return PointAnalysis(
        theta,
        theta_g,
        force,
        np.asarray(eq.u, dtype=float),
        closed,
        open_loop,
        loops,
        margins,
        poles,
        [pm.state_names[i] for i in frozen_idx],
        rho,
        flags,
        codes,
        estimator_info,
    )


def analyze(
    controller,
    thetas: list[float],
    plant: Plant | None = None,
    design: GraspParams | None = None,
    sensors: SensorSpec | None = None,
    estimator: EstimatorSpec | None = None,
    thresholds: Thresholds | None = None,
) -> list[PointAnalysis]:
    """:func:`analyze_point` at each operating point θ in ``thetas`` [rad]."""
    return [analyze_point(controller, float(t), plant, design, sensors, estimator, thresholds) for t in thetas]


__all__ = [
    "MODES",
    "Linear",
    "Margins",
    "NoRestPoint",
    "PointAnalysis",
    "Pole",
    "Thresholds",
    "Undetectable",
    "analyze",
    "analyze_point",
    "constant_reference",
    "controller_law",
    "ekf_law",
    "loop_margins",
    "operating_points",
    "pole",
    "rest_point",
    "sensor_law",
    "zoh",
]
