"""Simulators of the 1 ms control step, all derived from :class:`model.symbolic.dynamics.GraspModel`.

Three backends of the same step (``SUBSTEPS`` explicit-Euler substeps of ``DT_SUBSTEP``,
voltage held):

* ``"casadi"`` — the CasADi virtual machine on the folded substep: the slow reference.
* ``"numba"`` — the substep emitted as Python and compiled with ``@njit(fastmath=True)``,
  the paper's approach; the baseline every speed figure is measured against.
* ``"c"`` — the substep emitted as C, inlined into loops over substeps and over a batch,
  compiled natively (or with ``GRASP_PORTABLE=1`` portably) into the build cache (:mod:`model.sim.build`).

The plant is data, not code: a simulator is built for a structure (the model's
:class:`ModelOptions`, which the generated code is compiled for) and holds one parameter
set, changed without a compile:

* ``sim.set_params(p)`` makes ``p`` the plant of every later call (it costs one
  evaluation of the kernel coefficients, ~30 µs; the env sets its per-episode plant so);
* ``params=`` on ``step``, ``rollout``, ``step_batch``, ``horizon_cost`` and ``outputs``
  runs one call on another plant without changing the held one;
* ``step_batch(X, U, params=[p_0, …, p_{n-1}])`` gives each trajectory its own plant; for
  repeated calls on the same plants, ``plants = sim.plants([...])`` computes their
  coefficients once and ``params=plants`` reuses them.

Every backend refuses non-finite voltages (``ValueError``) and raises
:class:`SimulationDiverged`, naming the state, control step and substep, when a state
becomes non-finite or leaves its physical bound (``model.names.STATES``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from ..names import INPUTS, OPTION_STATES, STATES
from ..params import GraspParams
from ..symbolic.coefficients import kernel_forms
from ..symbolic.dynamics import SUBSTEPS, GraspModel, ModelOptions
from .build import build_c, load_numba


class SimulationDiverged(RuntimeError):
    """A state became non-finite or left its physical bound."""

    def __init__(
        self,
        state: str,
        value: float,
        step: int,
        substep: int | None,
        trajectory: int | None = None,
        bound: float | None = None,
        unit: str | None = None,
    ):
        self.state, self.value, self.step, self.substep, self.trajectory = state, value, step, substep, trajectory
        sig = next((s for s in STATES + OPTION_STATES if s.name == state), None)
        self.bound = bound if bound is not None else (sig.bound if sig else float("nan"))
        self.unit = unit if unit is not None else (sig.unit if sig else "")
        where = f"control step {step}" + (f", substep {substep}" if substep is not None else "")
        if trajectory is not None:
            where += f", trajectory {trajectory}"
        super().__init__(f"{state} = {value!r} at {where} (|{state}| bound {self.bound:g} {self.unit})")

    def __reduce__(self):  # a worker process's exception must unpickle in the parent
        return (
            SimulationDiverged,
            (self.state, self.value, self.step, self.substep, self.trajectory, self.bound, self.unit),
        )


class Plants:
    """The plants of a batch, one per trajectory, with their kernel coefficients computed
    once (``Simulator.plants``); pass as ``step_batch(..., params=plants)``."""

    def __init__(self, params: Sequence[GraspParams], coefficients: np.ndarray) -> None:
        self.params = tuple(params)
        self.coefficients = coefficients
        """(n, nc) kernel coefficients, row j those of ``params[j]``."""

    def __len__(self) -> int:
        return len(self.params)


def _simulable(model: GraspModel | None) -> ModelOptions:
    options = model.options if model is not None else ModelOptions()
    if options.friction == "tanh":
        raise ValueError(
            "the tanh friction law is for derivatives: its stiffness τ_c/(ε·J) makes the 2 µs "
            "explicit Euler plant unstable; simulate with 'sign' or 'stick-slip'"
        )
    return options


def _as_params(p: Any, what: str = "params") -> GraspParams:
    if not isinstance(p, GraspParams):
        raise TypeError(f"{what} must be a GraspParams, got {type(p).__name__}")
    return p


class Simulator:
    """Common interface: ``step``, ``rollout``, ``step_batch``, ``horizon_cost``, ``outputs``,
    ``set_params``, ``plants``.

    ``model`` gives the structure (its options) and, unless ``params`` is given, the plant.
    """

    name: ClassVar[str]

    def __init__(self, model: GraspModel | None = None, params: GraspParams | None = None) -> None:
        model = model if model is not None else GraspModel()
        self.options: ModelOptions = _simulable(model)
        self.nx, self.nu = model.nx, model.nu
        self.states = model.states
        self._bounds = model.bounds()
        self._forms = kernel_forms(self.options)
        self._models: dict[GraspParams, GraspModel] = {model.params: model}
        self.set_params(params if params is not None else model.params)

    def __reduce__(self):
        return (_rebuild, (type(self), self.options, self.params))

    # --- the plant --------------------------------------------------------------------
    def set_params(self, params: GraspParams) -> None:
        """Make ``params`` the plant of every later call (no compile)."""
        self.params = _as_params(params)
        self._current = self._handle(self.params)

    @property
    def model(self) -> GraspModel:
        """The symbolic model of the plant held now (built on first use, ~10 ms)."""
        return self._model_of(self.params)

    def plants(self, params: Sequence[GraspParams]) -> Plants:
        """Per-trajectory plants for ``step_batch``, their coefficients computed once."""
        params = [_as_params(p, f"params[{j}]") for j, p in enumerate(params)]
        if not params:
            raise ValueError("plants: need at least one GraspParams")
        return Plants(params, self._forms.of_many(params))

    def _model_of(self, params: GraspParams) -> GraspModel:
        model = self._models.get(params)
        if model is None:
            if len(self._models) >= 64:  # a bounded cache: randomised plants are many
                self._models.pop(next(iter(self._models)))
            model = self._models[params] = GraspModel(params, self.options)
        return model

    def _handle(self, params: GraspParams) -> Any:
        """What the backend's kernels take for one plant (the coefficient vector)."""
        return self._forms.of(params)

    def _handles(self, plants: Plants) -> Any:
        """... and for one plant per trajectory (the (n, nc) coefficient rows)."""
        return plants.coefficients

    def _single(self, params: GraspParams | None) -> Any:
        return self._current if params is None else self._handle(_as_params(params))

    def _batch(self, params: Any, n: int) -> Any:
        if params is None:
            return self._current
        if isinstance(params, GraspParams):
            return self._handle(params)
        if not isinstance(params, Plants):
            params = self.plants(params)
        if len(params) != n:
            raise ValueError(f"params: {len(params)} plants for {n} trajectories")
        return self._handles(params)

    @staticmethod
    def _params_at(params: Any, j: int, default: GraspParams) -> GraspParams:
        if params is None:
            return default
        if isinstance(params, GraspParams):
            return params
        return params.params[j] if isinstance(params, Plants) else params[j]

    def _first_bad(self, x: np.ndarray) -> int | None:
        ok = np.abs(x) <= self._bounds  # False for NaN
        return None if ok.all() else int(np.argmin(ok))

    def _diverged_at(
        self, i: int, x: np.ndarray, step: int, substep: int | None, trajectory: int | None
    ) -> SimulationDiverged:
        s = self.states[i]
        return SimulationDiverged(s.name, float(x[i]), step, substep, trajectory, s.bound, s.unit)

    # --- input checks -------------------------------------------------------------------
    def _check_state(self, x: np.ndarray, what: str = "x") -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape[-1] != self.nx:
            raise ValueError(
                f"{what} must have {self.nx} states ({', '.join(s.name for s in self.states)}) "
                f"in its last axis, got shape {x.shape}"
            )
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.argwhere(bad)[0][-1])
            raise ValueError(f"{what}: state {self.states[i].name} is not finite [{self.states[i].unit}]")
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

    def _diverged(
        self,
        x_prev: np.ndarray,
        u: np.ndarray,
        step: int,
        trajectory: int | None = None,
        params: GraspParams | None = None,
    ):
        """Replay the failing control step substep by substep to name where it went wrong."""
        model = self._model_of(params if params is not None else self.params)
        x = np.array(x_prev, dtype=float)
        for j in range(SUBSTEPS):
            x = np.asarray(model.substep(x, u), dtype=float).ravel()
            i = self._first_bad(x)
            if i is not None:
                return self._diverged_at(i, x, step, j + 1, trajectory)
        # The fast backend diverged but the reference did not (round-off at the edge).
        i = self._first_bad(x)
        return self._diverged_at(i or 0, x, step, None, trajectory)

    # --- the interface ------------------------------------------------------------------
    def step(self, x: np.ndarray, u: np.ndarray, params: GraspParams | None = None) -> np.ndarray:
        """State one control period after x, with u [V] held (on ``params``, default the held plant)."""
        x, u = self._check_state(x), self._check_u(u)
        out = self._step(x, u, self._current if params is None else self._single(params))
        if self._first_bad(out) is not None:
            raise self._diverged(x, u, 0, params=params)
        return out

    def rollout(self, x0: np.ndarray, U: np.ndarray, params: GraspParams | None = None) -> np.ndarray:
        """States at every control instant, shape (len(U) + 1, nx), from x0 under U (n, nu) [V]."""
        x0, U = self._check_state(x0, "x0"), self._check_u(np.atleast_2d(U), "U")
        X = self._rollout(x0, U, self._single(params))
        ok = np.all(np.abs(X) <= self._bounds, axis=1)
        if not ok.all():
            k = int(np.argmin(ok))
            raise self._diverged(X[k - 1], U[k - 1], k - 1, params=params)
        return X

    def step_batch(
        self, X: np.ndarray, U: np.ndarray, params: GraspParams | Sequence[GraspParams] | Plants | None = None
    ) -> np.ndarray:
        """One control step of many trajectories: X (n, nx), U (n, nu) -> (n, nx).

        ``params``: None (the held plant), one GraspParams for all, or one per trajectory
        (a sequence of n GraspParams, or ``Plants`` from :meth:`plants`).
        """
        X, U = self._check_state(np.atleast_2d(X), "X"), self._check_u(np.atleast_2d(U), "U")
        if X.shape[0] != U.shape[0]:
            raise ValueError(f"X has {X.shape[0]} states but U has {U.shape[0]} voltage pairs")
        out = self._step_batch(X, U, self._batch(params, X.shape[0]))
        ok = np.all(np.abs(out) <= self._bounds, axis=1)
        if not ok.all():
            j = int(np.argmin(ok))
            raise self._diverged(X[j], U[j], 0, trajectory=j, params=self._params_at(params, j, self.params))
        return out

    def horizon_cost(
        self,
        x0: np.ndarray,
        U: np.ndarray,
        ref: np.ndarray,
        w_theta: float,
        w_F: float,
        params: GraspParams | Sequence[GraspParams] | Plants | None = None,
    ) -> np.ndarray:
        """Cost of n voltage sequences U (n, H, nu) [V] from x0, summed over every substep:

            J = Σ_h Σ_j  w_θ·|θ_g(t_hj) − ref[h·SUBSTEPS + j]| + w_F·|F_g(t_hj) − F_ref|

        with ref [rad] the reference at each substep's end, shape (H·SUBSTEPS,), and F_ref
        that of the plant. This is the receding-horizon oracle's objective (the paper's eq.
        for J(V)). ``params`` as in :meth:`step_batch` (a plant per sequence allowed).

        Many problems in one call: x0 (G, nx) and ref (G, H·SUBSTEPS) with n a multiple of G;
        sequence j starts from x0[j // (n/G)] and follows ref[j // (n/G)] (G episodes'
        populations, each of n/G candidates, stacked in order).
        """
        x0 = self._check_state(x0, "x0")
        U = self._check_u(U, "U")
        if U.ndim != 3:
            raise ValueError(f"U must have shape (n, H, {self.nu}), got {U.shape}")
        X0 = np.atleast_2d(x0)
        G, n, m = X0.shape[0], U.shape[0], U.shape[1] * SUBSTEPS
        if x0.ndim > 2 or n % G:
            raise ValueError(
                f"x0 must be one state or G rows with n = {n} sequences a multiple of G, got shape {x0.shape}"
            )
        ref = np.ascontiguousarray(ref, dtype=np.float64)
        if ref.shape != ((m,) if x0.ndim == 1 else (G, m)) or not np.all(np.isfinite(ref)):
            want = f"{m}" if x0.ndim == 1 else f"({G}, {m})"
            raise ValueError(
                f"ref must hold {want} finite angles [rad] (one row per start state), got shape {ref.shape}"
            )
        cost = np.empty(n)
        self._horizon_cost(X0, U, ref.reshape(G, m), float(w_theta), float(w_F), cost, self._batch(params, n))
        if not np.all(np.isfinite(cost)):
            j = int(np.argmin(np.isfinite(cost)))
            raise self._diverged(
                X0[j // (n // G)], U[j, 0], 0, trajectory=j, params=self._params_at(params, j, self.params)
            )
        return cost

    def step_batch_unchecked(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """:meth:`step_batch` on the held plant without the input and divergence checks, for
        inner loops whose inputs are known good: X (n, nx), U (n, nu), C-contiguous float64.
        Check the results with :meth:`within_bounds` (or call :meth:`step_batch` to have a
        divergence named)."""
        return self._step_batch(X, U, self._current)

    def within_bounds(self, X: np.ndarray) -> np.ndarray:
        """Whether each state (rows of X, last axis the states) is finite and inside every
        state's physical bound."""
        return np.all(np.abs(X) <= self._bounds, axis=-1)

    def horizon_cost_unchecked(
        self, X0: np.ndarray, U: np.ndarray, REF: np.ndarray, w_theta: float, w_F: float
    ) -> np.ndarray:
        """:meth:`horizon_cost` of G problems on the held plant without the input checks, for
        inner loops whose inputs are known good (an optimiser's clipped candidates): X0 (G, nx),
        U (n, H, nu) with n a multiple of G, REF (G, H·SUBSTEPS), all C-contiguous float64. A
        sequence that diverges has a non-finite cost (call :meth:`horizon_cost` to have it named)."""
        cost = np.empty(U.shape[0])
        self._horizon_cost(X0, U, REF, float(w_theta), float(w_F), cost, self._current)
        return cost

    def outputs(self, x: np.ndarray, params: GraspParams | None = None) -> np.ndarray:
        """[F_s1, F_s2, F_g] at x [N] (rows for a batch)."""
        model = self._model_of(_as_params(params) if params is not None else self.params)
        x = np.asarray(x, dtype=float)
        y = np.asarray(model.outputs(x.reshape(-1, self.nx).T)).T
        return y.reshape(x.shape[:-1] + (3,))

    # --- backend hooks (inputs already checked; ``plant`` from _single / _batch) ----------
    def _step(self, x: np.ndarray, u: np.ndarray, plant: Any) -> np.ndarray:
        raise NotImplementedError

    def _rollout(self, x0: np.ndarray, U: np.ndarray, plant: Any) -> np.ndarray:
        X = np.empty((U.shape[0] + 1, self.nx))
        X[0] = x0
        for k in range(U.shape[0]):
            X[k + 1] = self._step(X[k], U[k], plant)
            if self._first_bad(X[k + 1]) is not None:
                X[k + 2 :] = np.nan
                break
        return X

    def _step_batch(self, X: np.ndarray, U: np.ndarray, plant: Any) -> np.ndarray:
        plants = plant if isinstance(plant, list) else [plant] * X.shape[0]
        return np.stack([self._step(x, u, p) for x, u, p in zip(X, U, plants)])

    def _horizon_cost(self, X0, U, REF, w_theta, w_F, cost, plant) -> None:
        """X0 (G, nx), REF (G, H·SUBSTEPS): sequence j from row j // (n/G)."""
        group = U.shape[0] // X0.shape[0]
        for j in range(U.shape[0]):
            model: GraspModel = plant[j] if isinstance(plant, list) else plant
            F_ref, th = model.params.F_ref, model.index("theta_g")
            x, acc, ref = X0[j // group], 0.0, REF[j // group]
            for h in range(U.shape[1]):
                for k in range(SUBSTEPS):
                    x = np.asarray(model.substep(x, U[j, h]), dtype=float).ravel()
                    acc += w_theta * abs(x[th] - ref[h * SUBSTEPS + k]) + w_F * abs(model.grasp_force(x) - F_ref)
            cost[j] = acc


def _rebuild(cls: type[Simulator], options: ModelOptions, params: GraspParams) -> Simulator:
    return cls(GraspModel(params, options))


class CasadiSimulator(Simulator):
    """CasADi VM on ``substep.fold(SUBSTEPS)`` of the symbolic model of each plant: the slow
    reference (its plant is the GraspModel itself, not the kernels' coefficients)."""

    name = "casadi"

    def _handle(self, params: GraspParams) -> GraspModel:
        return self._model_of(params)

    def _handles(self, plants: Plants) -> list[GraspModel]:
        return [self._model_of(p) for p in plants.params]

    def _step(self, x: np.ndarray, u: np.ndarray, plant: GraspModel) -> np.ndarray:
        return np.asarray(plant.control_step(x, u), dtype=float).ravel()


class NumbaSimulator(Simulator):
    """The substep emitted as Python, ``@njit(fastmath=True)``: the speed baseline."""

    name = "numba"

    def __init__(self, model: GraspModel | None = None, params: GraspParams | None = None) -> None:
        self._mod = load_numba(_simulable(model))
        super().__init__(model, params)
        self._mod.control_step(self._current, np.zeros(self.nx), np.zeros(self.nu), np.empty(self.nx))  # JIT now

    def _step(self, x: np.ndarray, u: np.ndarray, plant: np.ndarray) -> np.ndarray:
        out = np.empty(self.nx)
        self._mod.control_step(plant, x, u, out)
        return out

    def _rollout(self, x0: np.ndarray, U: np.ndarray, plant: np.ndarray) -> np.ndarray:
        X = np.empty((U.shape[0] + 1, self.nx))
        self._mod.rollout(plant, x0, U, X)
        return X

    def _step_batch(self, X: np.ndarray, U: np.ndarray, plant: np.ndarray) -> np.ndarray:
        out = np.empty_like(X)
        if plant.ndim == 1:
            self._mod.step_batch(plant, X, U, out)
        else:
            self._mod.step_batch_plants(plant, X, U, out)
        return out

    def _horizon_cost(self, x0, U, ref, w_theta, w_F, cost, plant) -> None:
        if plant.ndim == 1:
            self._mod.cost_batch(plant, x0, U, ref, w_theta, w_F, cost)
        else:
            self._mod.cost_batch_plants(plant, x0, U, ref, w_theta, w_F, cost)

    def outputs(self, x: np.ndarray, params: GraspParams | None = None) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim == 1:
            y = np.empty(3)
            self._mod.outputs(self._single(params), x, y)
            return y
        return super().outputs(x, params)


class CSimulator(Simulator):
    """Generated C as a CPython extension; ``step_batch`` is vectorised across trajectories."""

    name = "c"

    def __init__(self, model: GraspModel | None = None, params: GraspParams | None = None) -> None:
        self._ext = build_c(_simulable(model))
        self.library_path = self._ext.__file__
        super().__init__(model, params)

    def _step(self, x: np.ndarray, u: np.ndarray, plant: np.ndarray) -> np.ndarray:
        out = np.empty(self.nx)
        self._ext.step(plant, x, u, out)
        return out

    def _rollout(self, x0: np.ndarray, U: np.ndarray, plant: np.ndarray) -> np.ndarray:
        X = np.full((U.shape[0] + 1, self.nx), np.nan)
        self._ext.rollout(plant, x0, U, X)
        return X

    def _step_batch(self, X: np.ndarray, U: np.ndarray, plant: np.ndarray) -> np.ndarray:
        out = np.empty_like(X)
        self._ext.step_batch(plant, X, U, out, np.zeros(X.shape[0], dtype=np.intc))
        return out

    def _horizon_cost(self, x0, U, ref, w_theta, w_F, cost, plant) -> None:
        self._ext.cost_batch(plant, x0, U, ref, w_theta, w_F, cost)

    def outputs(self, x: np.ndarray, params: GraspParams | None = None) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim == 1:
            y = np.empty(3)
            self._ext.outputs(self._single(params), x, y)
            return y
        return super().outputs(x, params)


BACKENDS: dict[str, type[Simulator]] = {"casadi": CasadiSimulator, "numba": NumbaSimulator, "c": CSimulator}


def make_simulator(
    backend: str = "c",
    params: GraspParams | None = None,
    options: ModelOptions | None = None,
    model: GraspModel | None = None,
) -> Simulator:
    """A simulator of ``model`` (or of a model built from params and options); its plant
    changes later with ``set_params`` at no compile."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if model is None:
        model = GraspModel(params, options)
    return BACKENDS[backend](model)
