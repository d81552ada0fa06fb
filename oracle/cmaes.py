"""The paper's receding-horizon CMA-ES oracle (pycma).

At each control step, optimise the 2H voltages V = [V_1⁰, V_2⁰, …, V_1^{H−1}, V_2^{H−1}]
over a horizon of H control steps by rolling the twin forward H ms and accumulating, over
every internal substep,

    J(V) = Σ_{h=0}^{H−1} Σ_{j=1}^{500}  w_θ·|θ_g(t_hj) − θ_ref(t_hj)| + w_F·|F_g(t_hj) − F_ref|
           + w_dV · Σ_{h=0}^{H−1} ‖V^h − V^{h−1}‖²

subject to |V_i| ≤ V_max (pycma's bound handling), with V^{−1} the pair applied at the
previous control step (the start plan's first pair at an episode's start); warm-start from
the previous solution shifted by one step (its last pair repeated); apply the first pair.
The first sum is the paper's cost, evaluated for each generation's population in one
batched call of the generated C (``horizon_cost``); the voltage-change term
(:func:`voltage_change_cost`, not in the paper) needs only the candidates and V^{−1}, so it
is added in NumPy outside the kernel, and with ``w_dV = 0`` it is not evaluated at all: the
paper's oracle, bit for bit (``--set w_dV=0``).

Randomness comes from one ``numpy.random.Generator`` seeded by ``seed`` and handed to
pycma as its sampler, so NumPy's global generator is neither used nor reseeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cma
import numpy as np

from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.sim.simulate import make_simulator
from grasp_twin.model.symbolic.dynamics import DT_SUBSTEP, SUBSTEPS, T_CONTROL, ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium

from .friction import SimulableFriction
from .harness import MAX_HORIZON, NotReset, check_state


def voltage_change_cost(U: np.ndarray, u_prev: np.ndarray, w_dV: float) -> np.ndarray:
    """The voltage-change term w_dV · Σ_{h=0}^{H−1} ‖V^h − V^{h−1}‖² of n sequences U (n, H, 2) [V],
    V^{−1} = ``u_prev`` [V]: one pair (2,) for all, or one per group (G, 2) with the sequences in
    G equal groups, as :meth:`Simulator.horizon_cost` groups them [cost units]."""
    U = np.asarray(U, dtype=float)
    prev = np.asarray(u_prev, dtype=float).reshape(-1, U.shape[-1])
    d = np.empty_like(U)
    d[:, 1:] = U[:, 1:] - U[:, :-1]
    # each group's first changes from its own last pair, without copying that pair n/G times
    d[:, 0] = (U[:, 0].reshape(prev.shape[0], -1, U.shape[-1]) - prev[:, None, :]).reshape(-1, U.shape[-1])
    return w_dV * np.einsum("nhi,nhi->n", d, d)


@dataclass(frozen=True)
class CMAESSettings:
    horizon: int = setting(5, "control steps", min=1, min_inclusive=True, max=MAX_HORIZON)
    """H, control steps planned ahead (the paper found no gain beyond 5) [control steps]."""
    w_theta: float = setting(1.0, "1/rad", min=0.0, min_inclusive=True)
    """Angle weight per substep [1/rad]."""
    w_F: float = setting(0.01, "1/N", min=0.0, min_inclusive=True)
    """Force weight per substep [1/N]."""
    w_dV: float = setting(3e-5, "1/V²", min=0.0, min_inclusive=True)
    """Weight of the squared voltage changes of the plan, Σ_h ‖V^h − V^{h−1}‖² from the pair
    applied last [1/V²]; 0: the paper's cost, whose plans dither. Chosen on training references
    (``grasp evaluate --controller cmaes-fast --set w_dV=W --seeds 0:4 --steps 1000``; W: mean
    |ΔV| [V], force error [% of F_ref], angle error [% of stroke]): 0: 18.6, 0.0044, 0.026;
    1e-6: 15.7, 0.0046, 0.026; 1e-5: 9.2, 0.0043, 0.030; 3e-5: 7.2, 0.0042, 0.038; 1e-4: 10.2,
    0.011, 0.43; 1e-3: 6.5, 0.023, 1.05; 1e-2: 3.5, 5.6, 13 (no episode survived): 3e-5 cuts
    |ΔV| to 0.38× for the same force error and 1.45× the angle error, where 1e-4 costs 17× the
    angle error (docs/results/paper-model.md)."""
    popsize: int = setting(10, "candidates", min=2, min_inclusive=True, max=10_000)
    """Candidates per generation (pycma's default for 2H = 10 is 10; a covariance needs ≥ 2) [candidates]."""
    generations: int = setting(40, "generations", min=1, min_inclusive=True, max=100_000)
    """Most generations per control step [generations]."""
    sigma0: float = setting(1.0, "V", min=0.0)
    """Initial step size of the search [V]."""
    tolfun: float = setting(1e-6, "cost units", min=0.0, min_inclusive=True)
    """Stop when the cost's spread over recent generations falls below this; 0 runs every
    generation [cost units]."""
    seed: int = setting(0, "–", min=0, min_inclusive=True)
    """Seed of the oracle's own random generator (NumPy takes seeds ≥ 0) [–]."""
    friction: SimulableFriction = "sign"
    """Friction law of the model the oracle plans on (the plant's, by default): "sign",
    "stick-slip" or "viscous"."""

    def __post_init__(self) -> None:
        validate(self)
        if self.w_theta == 0 and self.w_F == 0:
            raise SettingError(f"{type(self).__name__}: w_theta [1/rad] and w_F [1/N] are both 0: the cost is constant")


class CMAESOracle:
    name = "cmaes"

    def __init__(self, params: GraspParams, settings: CMAESSettings | None = None) -> None:
        self.params = params
        self.settings = s = settings or CMAESSettings()
        self.sim = make_simulator("c", params, ModelOptions(friction=s.friction))  # type: ignore[arg-type]
        self.reference: Reference | None = None
        self.plan = np.zeros((s.horizon, 2))
        self.u_prev = np.zeros(2)
        """V^{−1} of the voltage-change term: the pair applied at the previous step [V]."""
        self.rng = np.random.default_rng(s.seed)
        self.evaluations = 0
        self._offsets = np.arange(1, s.horizon * SUBSTEPS + 1) * DT_SUBSTEP

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        x0 = check_state(self.name, x0)
        self.reference = reference
        theta_g = float(x0[STATE_NAMES.index("theta_g")])
        self.plan = np.tile(equilibrium(self.params, theta_g=theta_g).u, (self.settings.horizon, 1))
        self.u_prev = self.plan[0].copy()
        self.rng = np.random.default_rng(self.settings.seed)
        self.evaluations = 0

    def _randn(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)

    def cost(self, x: np.ndarray, U: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """J of n candidate sequences U (n, H, 2) [V] from x along ref (H·SUBSTEPS,) [rad], with
        V^{−1} = ``u_prev`` [cost units]."""
        s = self.settings
        cost = self.sim.horizon_cost(x, U, ref, s.w_theta, s.w_F)
        if s.w_dV:  # 0: the paper's cost, untouched
            cost = cost + voltage_change_cost(U, self.u_prev, s.w_dV)
        return cost

    def act(self, x: np.ndarray, k: int) -> np.ndarray:
        if self.reference is None:
            raise NotReset(self.name)
        s, vmax, H = self.settings, self.params.V_max, self.settings.horizon
        ref = self.reference(k * T_CONTROL + self._offsets)
        es = cma.CMAEvolutionStrategy(
            np.clip(self.plan.ravel(), -vmax, vmax),
            s.sigma0,
            {
                "bounds": [-vmax, vmax],
                "popsize": s.popsize,
                "maxiter": s.generations,
                "tolfun": s.tolfun,
                "tolfunhist": s.tolfun,
                "seed": float("nan"),
                "randn": self._randn,
                "verbose": -9,
                "verb_log": 0,
                "verb_disp": 0,
            },
        )
        while not es.stop():
            cand = es.ask()
            cost = self.cost(x, np.asarray(cand).reshape(-1, H, 2), ref)
            es.tell(cand, cost.tolist())
            self.evaluations += len(cand)
        best = np.asarray(es.result.xbest).reshape(H, 2)
        self.plan = np.vstack([best[1:], best[-1:]])  # warm start: shift by one step
        self.u_prev = best[0].copy()
        return best[0]
