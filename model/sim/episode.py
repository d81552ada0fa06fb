"""One episode on the twin as arrays, with the time convention of the trajectory CSV.

Control instants t_k = k·T_c, k = 0 … N. ``X[k]`` is the state at t_k, ``U[k]`` the
voltages applied from t_k to t_{k+1} (k < N), ``F_g[k]`` and ``theta_ref[k]`` at t_k.
Metrics are over k = 1 … N, the states the actions produced (model reference §6).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from ..names import OUTPUT, STATE_NAMES
from ..reference import Reference
from ..symbolic.dynamics import T_CONTROL
from ..task.metrics import EpisodeMetrics, episode_metrics
from .simulate import Simulator
from .trajectory import CHUNK_STEPS, TrajectoryStream


@dataclass(frozen=True)
class Episode:
    t: np.ndarray
    """Control instants, shape (N + 1,) [s]."""
    X: np.ndarray
    """States at t, shape (N + 1, nx), columns named by ``state_names`` (SI units)."""
    U: np.ndarray
    """Voltages applied from t_k to t_{k+1}, shape (N, nu) [V]."""
    F_g: np.ndarray
    """Grasp force at t, shape (N + 1,) [N]."""
    theta_ref: np.ndarray
    """Jaw reference at t, shape (N + 1,) [rad]."""
    F_ref: float
    """Force to hold [N]."""
    survived: bool
    """False if |F_g − F_ref| left the force band before the end."""
    state_names: tuple[str, ...] = STATE_NAMES
    """Names of the columns of X (the plant's states)."""
    setup: dict = field(default_factory=dict)
    """What ran: the true plant, the sensors, the estimator, the controller and the model it was
    designed on (plain data, written into the metrics file)."""
    V_max: float | None = None
    """The plant's actuator limit, for the metrics' saturated share [V]; None: no share."""
    r_tip: float | None = None
    """The plant's tip radius, for the metrics' grip torque [m]; None: no grip figures."""
    r_p: float | None = None
    """The plant's pulley radius, for the metrics' tendon tension [m]; None as ``r_tip``."""

    def state(self, name: str) -> np.ndarray:
        """One state's trajectory by name, shape (N + 1,)."""
        try:
            return self.X[:, self.state_names.index(name)]
        except ValueError:
            raise KeyError(f"unknown state {name!r}; states are {', '.join(self.state_names)}") from None

    @property
    def steps(self) -> int:
        return self.U.shape[0]

    def metrics(self) -> EpisodeMetrics:
        return episode_metrics(
            self.F_g[1:],
            self.state("theta_g")[1:],
            self.theta_ref[1:],
            self.F_ref,
            self.survived,
            self.U,
            self.V_max,
            self.r_tip,
            self.r_p,
        )


def run_open_loop(
    sim: Simulator, reference: Reference, x0: np.ndarray, U: np.ndarray, force_band: float = 2.5
) -> Episode:
    """Apply the voltage sequence ``U`` (N, 2) [V] from ``x0``; stop early if the grasp is lost.
    The episode records the voltages the plant received, saturated at ±V_max (the actuator's clip),
    not the ones asked for."""
    U = np.atleast_2d(np.asarray(U, dtype=float))
    X = sim.rollout(x0, U)
    vmax = sim.model.params.V_max
    U = np.clip(U, -vmax, vmax)  # what the actuator applied: the same clip as the plant's
    F_g = sim.outputs(X)[:, OUTPUT["F_g"]]
    F_ref = sim.model.params.F_ref
    lost = np.flatnonzero(np.abs(F_g[1:] - F_ref) > force_band)
    n = U.shape[0] if lost.size == 0 else int(lost[0]) + 1
    t = np.arange(n + 1) * T_CONTROL
    return Episode(
        t=t,
        X=X[: n + 1],
        U=U[:n],
        F_g=F_g[: n + 1],
        theta_ref=reference(t),
        F_ref=F_ref,
        survived=lost.size == 0,
        state_names=sim.model.state_names,
        setup={
            "plant": {"params": sim.model.params.to_dict(), "options": asdict(sim.model.options)},
            "controller": {"name": "open-loop"},
        },
        V_max=vmax,
        r_tip=sim.model.params.r_tip,
        r_p=sim.model.params.r_p,
    )


def stream_open_loop(
    sim: Simulator,
    reference: Reference,
    x0: np.ndarray,
    U: np.ndarray,
    into: TrajectoryStream,
    force_band: float = 2.5,
    chunk: int = CHUNK_STEPS,
    progress: Callable[[int], None] | None = None,
) -> tuple[bool, int, dict]:
    """:func:`run_open_loop`'s episode (the same states, bit for bit: a rollout continued from its
    last state is the same steps), rolled out and handed to ``into`` ``chunk`` steps at a time;
    ``progress(n)`` is told of every n steps done. Returns (survived, steps run, setup)."""
    if chunk < 1:
        raise ValueError(f"chunk must be ≥ 1 [control steps], got {chunk}")
    U = np.atleast_2d(np.asarray(U, dtype=float))
    vmax, F_ref = sim.model.params.V_max, sim.model.params.F_ref
    x, k0, survived = np.asarray(x0, dtype=float), 0, True
    into.voltage_limit(vmax)
    into.geometry(sim.model.params.r_tip, sim.model.params.r_p)
    F_last = float(sim.outputs(np.atleast_2d(x))[0, OUTPUT["F_g"]])
    while k0 < U.shape[0]:
        Uc = U[k0 : k0 + chunk]
        X = sim.rollout(x, Uc)  # X[0] = x, the chunk's first instant
        F_g = sim.outputs(X)[:, OUTPUT["F_g"]]
        lost = np.flatnonzero(np.abs(F_g[1:] - F_ref) > force_band)
        n = Uc.shape[0] if lost.size == 0 else int(lost[0]) + 1
        t = (k0 + np.arange(n + 1)) * T_CONTROL
        into.rows(t[:n], X[:n], np.clip(Uc[:n], -vmax, vmax), F_g[:n], reference(t[:n]))
        if progress is not None:
            progress(n)
        x, k0, F_last = X[n], k0 + n, float(F_g[n])
        if lost.size:
            survived = False
            break
    t_end = k0 * T_CONTROL
    into.last(t_end, x, F_last, float(reference(np.array([t_end]))[0]))
    if progress is not None and k0 < U.shape[0]:
        progress(U.shape[0] - k0)
    return (
        survived,
        k0,
        {
            "plant": {"params": sim.model.params.to_dict(), "options": asdict(sim.model.options)},
            "controller": {"name": "open-loop"},
        },
    )
