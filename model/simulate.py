"""Simulators of the 1 ms control step, all derived from :class:`model.dynamics.GraspModel`.

Three backends of the same step (``SUBSTEPS`` explicit-Euler substeps of ``DT_SUBSTEP``,
voltage held):

* ``"casadi"`` — the CasADi virtual machine on the folded substep: the slow reference.
* ``"numba"`` — the substep emitted as Python and compiled with ``@njit(fastmath=True)``,
  the paper's approach; the baseline every speed figure is measured against.
* ``"c"`` — the substep emitted as C, inlined into loops over substeps and over a batch,
  compiled with ``-O3 -march=native`` into the build cache (:mod:`model.build`).

Every backend refuses non-finite voltages (``ValueError``) and raises
:class:`SimulationDiverged`, naming the state, control step and substep, when a state
becomes non-finite or leaves its physical bound (``model.names.STATES``).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from .build import build_c, load_numba
from .dynamics import SUBSTEPS, GraspModel, ModelOptions
from .names import INPUTS, STATES
from .params import GraspParams


class SimulationDiverged(RuntimeError):
    """A state became non-finite or left its physical bound."""

    def __init__(self, state: str, value: float, step: int, substep: int | None, trajectory: int | None = None):
        self.state, self.value, self.step, self.substep, self.trajectory = state, value, step, substep, trajectory
        sig = next(s for s in STATES if s.name == state)
        where = f"control step {step}" + (f", substep {substep}" if substep is not None else "")
        if trajectory is not None:
            where += f", trajectory {trajectory}"
        super().__init__(f"{state} = {value!r} at {where} (|{state}| bound {sig.bound:g} {sig.unit})")


def _bounds() -> np.ndarray:
    return np.array([s.bound for s in STATES])


def _first_bad(x: np.ndarray) -> int | None:
    ok = np.abs(x) <= _BOUNDS  # False for NaN
    return None if ok.all() else int(np.argmin(ok))


_BOUNDS = _bounds()


class Simulator:
    """Common interface: ``step``, ``rollout``, ``step_batch``, ``outputs``."""

    name: ClassVar[str]

    def __init__(self, model: GraspModel | None = None) -> None:
        self.model = model if model is not None else GraspModel()
        self.nx, self.nu = self.model.nx, self.model.nu
        if self.model.options.friction == "tanh":
            raise ValueError("the tanh friction law is for derivatives: its stiffness τ_c/(ε·J) makes the 2 µs "
                             "explicit Euler plant unstable; simulate with 'sign' or 'stick-slip'")

    def __reduce__(self):
        return (type(self), (self.model,))

    # --- input checks -------------------------------------------------------------------
    def _check_state(self, x: np.ndarray, what: str = "x") -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape[-1] != self.nx:
            raise ValueError(f"{what} must have {self.nx} states ({', '.join(s.name for s in STATES)}) "
                             f"in its last axis, got shape {x.shape}")
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.argwhere(bad)[0][-1])
            raise ValueError(f"{what}: state {STATES[i].name} is not finite [{STATES[i].unit}]")
        return x

    def _check_u(self, u: np.ndarray, what: str = "u") -> np.ndarray:
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.shape[-1] != self.nu:
            raise ValueError(f"{what} must hold {self.nu} voltages (V_1, V_2) in its last axis, got shape {u.shape}")
        bad = ~np.isfinite(u)
        if bad.any():
            i = int(np.argwhere(bad)[0][-1])
            raise ValueError(f"{what}: voltage {INPUTS[i].name} = {u[np.nonzero(bad)][0]!r} is not finite [V]")
        return u

    def _diverged(self, x_prev: np.ndarray, u: np.ndarray, step: int, trajectory: int | None = None):
        """Replay the failing control step substep by substep to name where it went wrong."""
        x = np.array(x_prev, dtype=float)
        for j in range(SUBSTEPS):
            x = np.asarray(self.model.substep(x, u), dtype=float).ravel()
            i = _first_bad(x)
            if i is not None:
                return SimulationDiverged(STATES[i].name, float(x[i]), step, j + 1, trajectory)
        # The fast backend diverged but the reference did not (round-off at the edge).
        i = _first_bad(x)
        return SimulationDiverged(STATES[i or 0].name, float(x[i or 0]), step, None, trajectory)

    # --- the interface ------------------------------------------------------------------
    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State one control period after x, with u [V] held."""
        x, u = self._check_state(x), self._check_u(u)
        out = self._step(x, u)
        if _first_bad(out) is not None:
            raise self._diverged(x, u, 0)
        return out

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States at every control instant, shape (len(U) + 1, nx), from x0 under U (n, nu) [V]."""
        x0, U = self._check_state(x0, "x0"), self._check_u(np.atleast_2d(U), "U")
        X = self._rollout(x0, U)
        ok = np.all(np.abs(X) <= _BOUNDS, axis=1)
        if not ok.all():
            k = int(np.argmin(ok))
            raise self._diverged(X[k - 1], U[k - 1], k - 1)
        return X

    def step_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """One control step of many trajectories: X (n, nx), U (n, nu) -> (n, nx)."""
        X, U = self._check_state(np.atleast_2d(X), "X"), self._check_u(np.atleast_2d(U), "U")
        if X.shape[0] != U.shape[0]:
            raise ValueError(f"X has {X.shape[0]} states but U has {U.shape[0]} voltage pairs")
        out = self._step_batch(X, U)
        ok = np.all(np.abs(out) <= _BOUNDS, axis=1)
        if not ok.all():
            j = int(np.argmin(ok))
            raise self._diverged(X[j], U[j], 0, trajectory=j)
        return out

    def horizon_cost(self, x0: np.ndarray, U: np.ndarray, ref: np.ndarray, w_theta: float, w_F: float) -> np.ndarray:
        """Cost of n voltage sequences U (n, H, nu) [V] from x0, summed over every substep:

            J = Σ_h Σ_j  w_θ·|θ_g(t_hj) − ref[h·SUBSTEPS + j]| + w_F·|F_g(t_hj) − F_ref|

        with ref [rad] the reference at each substep's end, shape (H·SUBSTEPS,). This is the
        receding-horizon oracle's objective (the paper's eq. for J(V)).
        """
        x0 = self._check_state(x0, "x0")
        U = self._check_u(U, "U")
        if U.ndim != 3:
            raise ValueError(f"U must have shape (n, H, {self.nu}), got {U.shape}")
        ref = np.ascontiguousarray(ref, dtype=np.float64)
        if ref.shape != (U.shape[1] * SUBSTEPS,) or not np.all(np.isfinite(ref)):
            raise ValueError(f"ref must hold {U.shape[1] * SUBSTEPS} finite angles [rad], got shape {ref.shape}")
        cost = np.empty(U.shape[0])
        self._horizon_cost(x0, U, ref, float(w_theta), float(w_F), cost)
        if not np.all(np.isfinite(cost)):
            j = int(np.argmin(np.isfinite(cost)))
            raise self._diverged(x0, U[j, 0], 0, trajectory=j)
        return cost

    def _horizon_cost(self, x0, U, ref, w_theta, w_F, cost) -> None:
        F_ref = self.model.params.F_ref
        for j in range(U.shape[0]):
            x, acc = x0, 0.0
            for h in range(U.shape[1]):
                for k in range(SUBSTEPS):
                    x = np.asarray(self.model.substep(x, U[j, h]), dtype=float).ravel()
                    acc += w_theta * abs(x[4] - ref[h * SUBSTEPS + k]) + w_F * abs(self.model.grasp_force(x) - F_ref)
            cost[j] = acc

    def outputs(self, x: np.ndarray) -> np.ndarray:
        """[F_s1, F_s2, F_g] at x [N] (rows for a batch)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(self.model.outputs(x.reshape(-1, self.nx).T)).T
        return y.reshape(x.shape[:-1] + (3,))

    # --- backend hooks (inputs already checked) -----------------------------------------
    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        X = np.empty((U.shape[0] + 1, self.nx))
        X[0] = x0
        for k in range(U.shape[0]):
            X[k + 1] = self._step(X[k], U[k])
            if _first_bad(X[k + 1]) is not None:
                X[k + 2:] = np.nan
                break
        return X

    def _step_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return np.stack([self._step(x, u) for x, u in zip(X, U)])


class CasadiSimulator(Simulator):
    """CasADi VM on ``substep.fold(SUBSTEPS)``: the slow reference."""

    name = "casadi"

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(self.model.control_step(x, u), dtype=float).ravel()


class NumbaSimulator(Simulator):
    """The substep emitted as Python, ``@njit(fastmath=True)``: the speed baseline."""

    name = "numba"

    def __init__(self, model: GraspModel | None = None) -> None:
        super().__init__(model)
        self._mod = load_numba(self.model)
        self._mod.control_step(np.zeros(self.nx), np.zeros(self.nu), np.empty(self.nx))  # JIT now

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = np.empty(self.nx)
        self._mod.control_step(x, u, out)
        return out

    def _rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        X = np.empty((U.shape[0] + 1, self.nx))
        self._mod.rollout(x0, U, X)
        return X

    def _step_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        out = np.empty_like(X)
        self._mod.step_batch(X, U, out)
        return out

    def _horizon_cost(self, x0, U, ref, w_theta, w_F, cost) -> None:
        self._mod.cost_batch(x0, U, ref, w_theta, w_F, self.model.params.F_ref, cost)


class CSimulator(Simulator):
    """Generated C as a CPython extension; ``step_batch`` is vectorised across trajectories."""

    name = "c"

    def __init__(self, model: GraspModel | None = None) -> None:
        super().__init__(model)
        self._ext = build_c(self.model)
        self.library_path = self._ext.__file__

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = np.empty(self.nx)
        self._ext.step(x, u, out)
        return out

    def _rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        X = np.full((U.shape[0] + 1, self.nx), np.nan)
        self._ext.rollout(x0, U, X)
        return X

    def _step_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        out = np.empty_like(X)
        self._ext.step_batch(X, U, out, np.zeros(X.shape[0], dtype=np.intc))
        return out

    def _horizon_cost(self, x0, U, ref, w_theta, w_F, cost) -> None:
        self._ext.cost_batch(x0, U, ref, w_theta, w_F, self.model.params.F_ref, cost)

    def outputs(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim == 1:
            y = np.empty(3)
            self._ext.outputs(x, y)
            return y
        return super().outputs(x)


BACKENDS: dict[str, type[Simulator]] = {
    "casadi": CasadiSimulator, "numba": NumbaSimulator, "c": CSimulator}


def make_simulator(backend: str = "c", params: GraspParams | None = None,
                   options: ModelOptions | None = None, model: GraspModel | None = None) -> Simulator:
    """A simulator of ``model`` (or of a model built from params and options)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if model is None:
        model = GraspModel(params, options)
    return BACKENDS[backend](model)
