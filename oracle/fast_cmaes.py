"""A receding-horizon CMA-ES oracle in NumPy, batched over episodes that advance in lock step.

The objective is that of the pycma oracle (:mod:`oracle.cmaes`): the horizon cost
``sim.horizon_cost`` of the 2H voltages V over H control steps,

    J(V) = Σ_h Σ_j  w_θ·|θ_g(t_hj) − θ_ref(t_hj)| + w_F·|F_g(t_hj) − F_ref|
           + w_dV · Σ_h ‖V^h − V^{h−1}‖²,   |V_i| ≤ V_max,

warm-started by the previous plan shifted one step, V^{−1} each episode's last applied pair
(the same :func:`oracle.cmaes.voltage_change_cost`, added outside the kernel; skipped for
``w_dV = 0``, the paper's cost). The search is the standard
(μ/μ_w, λ)-CMA-ES with the constants of Hansen's tutorial (arXiv:1604.00772, table 1):
μ = ⌊λ/2⌋, w_i ∝ ln(μ + ½) − ln i, cumulative step-size adaptation, rank-one and rank-μ
covariance updates. Box handling by *repair*: each candidate is clipped to ±V_max, and the
clipped candidate is both what is evaluated and what the update learns from (its step
y = (clip(x) − m)/σ), so the directions the clipping makes flat cannot inflate σ; the mean
stays in the box (a weighted mean of points in it).

Batching: ``BatchedCMAES`` holds E independent strategies (arrays with a leading episode
axis; one ``np.linalg.eigh`` on the stack of E covariances). One generation samples every
active episode's population and evaluates all of them in one ``horizon_cost`` call (each
episode's candidates with its own start state and reference: the kernel takes one x0 and one
reference per group of sequences).

What cuts generations: ``carry`` keeps σ and C across control steps (C shifted with the
plan, its scale moved into σ, σ raised to at least ``sigma_min_carry``, and the new last
pair of voltages, which no earlier step planned, searched with standard deviation
``tail_sigma``) instead of a restart at σ0; each episode stops on its own ``tolfun`` (the spread of its
best cost over the last ``tolfun_window`` generations and of the current population both
below ``tolfun``) or after ``generations``.

Each episode has its own ``numpy.random.Generator`` seeded by ``seed`` (never NumPy's
global one), so an episode's voltages do not depend on which others run beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import setting
from grasp_twin.model.sim.simulate import Simulator, make_simulator
from grasp_twin.model.symbolic.dynamics import DT_SUBSTEP, SUBSTEPS, T_CONTROL, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium

from .cmaes import CMAESSettings, voltage_change_cost
from .harness import NotReset, check_state


@dataclass(frozen=True)
class FastCMAESSettings(CMAESSettings):
    """The pycma oracle's settings (the same objective, horizon, budget and seed), and what the
    batched search adds. Read ``popsize`` as λ (μ = ⌊λ/2⌋ parents), ``sigma0`` as the step size at
    the episode's start (and of every step without ``carry``), and ``seed`` as the seed of each
    episode's own generator."""

    tolfun_window: int = setting(3, "generations", min=1, min_inclusive=True)
    """Generations over which the best cost must have settled: an episode's search stops when its
    best cost over them and its current population's costs each spread less than ``tolfun``
    [generations]."""
    carry: bool = True
    """Keep the search distribution (σ, C, evolution paths) across control steps instead of
    restarting at σ0 each step."""
    tail_sigma: float | None = setting(24.0, "V", min=0.0)
    """With ``carry``: the standard deviation of the plan's new last pair of voltages at each
    step's start [V] (the default spans the ±24 V box: that pair is unknown, and the wider it
    is searched the better the plan tracked on training references); None: that of the
    carried search (σ)."""
    sigma_min_carry: float = setting(1.0, "V", min=0.0, min_inclusive=True)
    """With ``carry``: the step size each control step starts from is at least this [V]. The
    search must re-explore each step (the horizon moves on): a carried, collapsed σ tracks
    worse, so by default only C's shape and the paths carry over (chosen with ``tail_sigma``
    on training references: docs/results/paper-model.md, "The batched CMA-ES oracle")."""


class BatchedCMAES:
    """E receding-horizon CMA-ES searches in lock step (one per episode)."""

    def __init__(self, sim: Simulator, params: GraspParams, settings: FastCMAESSettings, episodes: int) -> None:
        s = self.settings = settings
        self.sim, self.params, self.E = sim, params, episodes
        self.n = n = 2 * s.horizon
        lam = self.lam = s.popsize
        mu = self.mu = lam // 2
        w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
        self.w = w / w.sum()
        self.mueff = mueff = 1.0 / np.sum(self.w**2)
        self.cs = (mueff + 2) / (n + mueff + 5)
        self.ds = 1 + 2 * max(0.0, np.sqrt((mueff - 1) / (n + 1)) - 1) + self.cs
        self.cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
        self.c1 = 2 / ((n + 1.3) ** 2 + mueff)
        self.cmu = min(1 - self.c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
        # lazy eigendecomposition every λ/((c1 + cμ)·n·10) generations (Hansen's tutorial, B.2)
        self.eigen_every = max(1, int(lam / ((self.c1 + self.cmu) * n * 10)))
        self.chiN = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
        self.evaluations = np.zeros(episodes, dtype=np.int64)
        self.generations_run = np.zeros(episodes, dtype=np.int64)
        self.reset(np.zeros((episodes, n)), [s.seed] * episodes)

    def reset(self, plans: np.ndarray, seeds: Sequence[int]) -> None:
        """Start every episode's search afresh from the plans (E, 2H) [V] with its own seed."""
        E, n = self.E, self.n
        self.plan = np.array(plans, dtype=float).reshape(E, n)
        self.u_prev = self.plan[:, :2].copy()
        """Each episode's V^{−1} of the voltage-change term: the pair applied last (at the start:
        the start plan's first) [V]."""
        self.rngs = [np.random.default_rng(int(sd)) for sd in seeds]
        self.sigma = np.full(E, self.settings.sigma0)
        self.C = np.tile(np.eye(n), (E, 1, 1))
        self.ps = np.zeros((E, n))
        self.pc = np.zeros((E, n))
        self.evaluations[:] = 0
        self.generations_run[:] = 0

    def _shift(self) -> None:
        """Warm start: the plan and (with ``carry``) the covariance shifted one control step."""
        self.plan = np.concatenate([self.plan[:, 2:], self.plan[:, -2:]], axis=1)
        s = self.settings
        if not s.carry:
            self.sigma[:] = s.sigma0
            self.C[:] = np.eye(self.n)
            self.ps[:] = 0
            self.pc[:] = 0
            return
        # C's overall scale moves into σ (mean variance 1), so that σ alone says how wide the search is
        scale = np.maximum(np.trace(self.C, axis1=1, axis2=2) / self.n, 1e-300)
        C = np.zeros_like(self.C)
        C[:, :-2, :-2] = self.C[:, 2:, 2:] / scale[:, None, None]
        self.sigma = np.clip(self.sigma * np.sqrt(scale), s.sigma_min_carry, self.params.V_max)
        # the new last pair of voltages is unknown: std ``tail_sigma`` [V] (in C's units: / σ)
        tail = 1.0 if s.tail_sigma is None else (s.tail_sigma / self.sigma) ** 2
        C[:, -2, -2] = C[:, -1, -1] = tail
        self.C = C
        self.ps = np.concatenate([self.ps[:, 2:], np.zeros((self.E, 2))], axis=1)
        self.pc = np.concatenate([self.pc[:, 2:], np.zeros((self.E, 2))], axis=1)

    def _costs(
        self,
        X0: np.ndarray,
        cand: np.ndarray,
        refs: np.ndarray,
        params: Sequence[GraspParams] | None,
        idx: np.ndarray,
    ) -> np.ndarray:
        """Costs of the episodes idx's candidates cand (k, c, 2H) from X0 (k, nx) along refs (k, m):
        one batched call for all of them. A non-finite cost goes through the checked path, which
        names what diverged."""
        k, c = cand.shape[:2]
        U = np.ascontiguousarray(cand.reshape(k * c, self.settings.horizon, 2))
        X0, refs = np.ascontiguousarray(X0), np.ascontiguousarray(refs)
        s = self.settings
        cost = None
        if params is None:
            cost = self.sim.horizon_cost_unchecked(X0, U, refs, s.w_theta, s.w_F)
            if not np.all(np.isfinite(cost)):
                cost = None
        if cost is None:
            per = None if params is None else [p for p in params for _ in range(c)]
            cost = self.sim.horizon_cost(X0, U, refs, s.w_theta, s.w_F, params=per)
        if s.w_dV:  # 0: the paper's cost, untouched
            cost = cost + voltage_change_cost(U, self.u_prev[idx], s.w_dV)
        return cost.reshape(k, c)

    def solve(
        self,
        X0: np.ndarray,
        refs: np.ndarray,
        active: np.ndarray | None = None,
        params: Sequence[GraspParams] | None = None,
    ) -> np.ndarray:
        """One control step of every active episode: the best plans (E, H, 2) [V].

        ``X0`` (E, nx) start states, ``refs`` (E, H·SUBSTEPS) references at each substep
        [rad]; ``params`` a design plant per episode (default: the oracle's). Inactive
        episodes keep their plan and distribution untouched.
        """
        s, E, n, lam, mu = self.settings, self.E, self.n, self.lam, self.mu
        H, vmax = s.horizon, self.params.V_max
        refs = np.ascontiguousarray(refs, dtype=np.float64)
        act = np.ones(E, bool) if active is None else np.asarray(active, bool).copy()
        m = np.clip(self.plan, -vmax, vmax)
        best_x = m.copy()
        best_f = np.full(E, np.inf)
        hist = np.full((E, s.tolfun_window), np.inf)
        C = self.C
        X0 = np.ascontiguousarray(X0, dtype=np.float64)
        ia = np.flatnonzero(act)
        if ia.size:  # the warm start itself is a candidate (pycma's xbest may be it too)
            best_f[ia] = self._costs(X0[ia], m[ia, None, :], refs[ia], _pick(params, ia), ia)[:, 0]
            self.evaluations[ia] += 1
        D2, B = np.linalg.eigh(C)
        D = np.sqrt(np.maximum(D2, 1e-20))
        running = act.copy()
        for g in range(s.generations):
            idx = np.flatnonzero(running)
            if idx.size == 0:
                break
            z = np.stack([self.rngs[e].standard_normal((lam, n)) for e in idx])  # (k, λ, n)
            BD = B[idx] * D[idx][:, None, :]
            y = z @ BD.transpose(0, 2, 1)
            x = m[idx][:, None, :] + self.sigma[idx][:, None, None] * y
            xc = np.clip(x, -vmax, vmax)
            f = self._costs(X0[idx], xc, refs[idx], _pick(params, idx), idx)
            self.evaluations[idx] += lam
            self.generations_run[idx] += 1
            order = np.argsort(f, axis=1, kind="stable")
            rows = np.arange(idx.size)[:, None]  # indexing by (rows, order): take_along_axis's values, cheaper
            fb = f[rows[:, 0], order[:, 0]]
            better = fb < best_f[idx]
            bi = idx[better]
            best_f[bi] = fb[better]
            best_x[bi] = xc[better, order[better, 0]]
            # repair: the update learns from the clipped candidates it evaluated, so the clipped
            # (flat) directions do not inflate σ through the evolution path
            y = (xc - m[idx][:, None, :]) / self.sigma[idx][:, None, None]
            z = np.einsum("knj,kln->klj", B[idx], y) / D[idx][:, None, :]
            sel = order[:, :mu]
            y_sel = y[rows, sel]  # (k, μ, n)
            z_sel = z[rows, sel]
            y_w = np.einsum("i,kin->kn", self.w, y_sel)
            z_w = np.einsum("i,kin->kn", self.w, z_sel)
            m[idx] = np.clip(m[idx] + self.sigma[idx][:, None] * y_w, -vmax, vmax)  # clip: rounding only
            ps = (1 - self.cs) * self.ps[idx] + np.sqrt(self.cs * (2 - self.cs) * self.mueff) * np.einsum(
                "knj,kj->kn", B[idx], z_w
            )
            ps_norm = np.linalg.norm(ps, axis=1)
            hs = ps_norm / np.sqrt(1 - (1 - self.cs) ** (2 * (self.generations_run[idx]))) / self.chiN < 1.4 + 2 / (
                n + 1
            )
            pc = (1 - self.cc) * self.pc[idx] + hs[:, None] * np.sqrt(self.cc * (2 - self.cc) * self.mueff) * y_w
            rank_mu = np.einsum("i,kin,kim->knm", self.w, y_sel, y_sel)
            decay = 1 - self.c1 - self.cmu + (~hs) * self.c1 * self.cc * (2 - self.cc)
            Ck = decay[:, None, None] * C[idx] + self.c1 * pc[:, :, None] * pc[:, None, :] + self.cmu * rank_mu
            Ck = 0.5 * (Ck + Ck.transpose(0, 2, 1))
            C[idx] = Ck
            self.ps[idx], self.pc[idx] = ps, pc
            self.sigma[idx] *= np.exp((self.cs / self.ds) * (ps_norm / self.chiN - 1))
            if (g + 1) % self.eigen_every == 0:  # the tutorial's lazy eigendecomposition
                D2k, Bk = np.linalg.eigh(Ck)
                B[idx], D[idx] = Bk, np.sqrt(np.maximum(D2k, 1e-20))
            hist[idx] = np.concatenate([hist[idx, 1:], best_f[idx, None]], axis=1)
            if s.tolfun > 0:
                settled = (np.ptp(hist[idx], axis=1) < s.tolfun) & (np.ptp(f, axis=1) < s.tolfun)
                running[idx[settled]] = False
        self.C = C
        out = np.where(act[:, None], best_x, self.plan).reshape(E, H, 2)
        self.plan = np.where(act[:, None], best_x, self.plan)
        self.u_prev[act] = best_x[act, :2]  # what the caller applies: each plan's first pair
        self._shift()
        return out


class FastCMAESOracle:
    """One episode of :class:`BatchedCMAES` (E = 1), as a controller of the harness."""

    name = "cmaes-fast"

    def __init__(
        self, params: GraspParams, settings: FastCMAESSettings | None = None, sim: Simulator | None = None
    ) -> None:
        self.params = params
        self.settings = s = settings or FastCMAESSettings()
        self.sim = sim or make_simulator("c", params, ModelOptions(friction=s.friction))  # type: ignore[arg-type]
        self.search = BatchedCMAES(self.sim, params, s, 1)
        self.reference: Reference | None = None
        self._offsets = substep_offsets(s.horizon)

    @property
    def evaluations(self) -> int:
        return int(self.search.evaluations[0])

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        x0 = check_state(self.name, x0)
        self.reference = reference
        self.search.reset(start_plan(self.params, x0, self.settings.horizon)[None], [self.settings.seed])

    def cost(self, x: np.ndarray, U: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """J of n candidate sequences U (n, H, 2) [V] from x along ref (H·SUBSTEPS,) [rad], with
        V^{−1} = the search's ``u_prev``: what the search ranks (:meth:`CMAESOracle.cost`'s J) [cost units]."""
        cand = np.asarray(U, dtype=float).reshape(1, -1, self.search.n)
        x0, r = np.asarray(x, dtype=float)[None], np.asarray(ref, dtype=float)[None]
        return self.search._costs(x0, cand, r, None, np.array([0]))[0]

    def act(self, x: np.ndarray, k: int) -> np.ndarray:
        if self.reference is None:
            raise NotReset(self.name)
        ref = self.reference(k * T_CONTROL + self._offsets)
        return self.search.solve(np.asarray(x, float)[None], ref[None])[0, 0]


def _pick(params: Sequence[GraspParams] | None, idx: np.ndarray) -> list[GraspParams] | None:
    return None if params is None else [params[e] for e in idx]


def substep_offsets(horizon: int) -> np.ndarray:
    """Times of every substep's end over the horizon, from the control instant [s]."""
    return np.arange(1, horizon * SUBSTEPS + 1) * DT_SUBSTEP


def start_plan(params: GraspParams, x0: np.ndarray, horizon: int) -> np.ndarray:
    """The holding voltages of the equilibrium at x0's jaw angle, over the horizon, flat (2H,) [V]."""
    theta_g = float(x0[STATE_NAMES.index("theta_g")])
    return np.tile(equilibrium(params, theta_g=theta_g).u, horizon)
