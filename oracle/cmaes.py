"""The paper's receding-horizon CMA-ES oracle (pycma).

At each control step, optimise the 2H voltages V = [V_1⁰, V_2⁰, …, V_1^{H−1}, V_2^{H−1}]
over a horizon of H control steps by rolling the twin forward H ms and accumulating, over
every internal substep,

    J(V) = Σ_{h=0}^{H−1} Σ_{j=1}^{500}  w_θ·|θ_g(t_hj) − θ_ref(t_hj)| + w_F·|F_g(t_hj) − F_ref|

subject to |V_i| ≤ V_max (pycma's bound handling); warm-start from the previous solution
shifted by one step (its last pair repeated); apply the first pair. Each generation's
population is evaluated in one batched call of the generated C (``horizon_cost``).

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


@dataclass(frozen=True)
class CMAESSettings:
    horizon: int = setting(5, "control steps", min=1, min_inclusive=True, max=MAX_HORIZON)
    """H, control steps planned ahead (the paper found no gain beyond 5) [control steps]."""
    w_theta: float = setting(1.0, "1/rad", min=0.0, min_inclusive=True)
    """Angle weight per substep [1/rad]."""
    w_F: float = setting(0.01, "1/N", min=0.0, min_inclusive=True)
    """Force weight per substep [1/N]."""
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
        self.rng = np.random.default_rng(s.seed)
        self.evaluations = 0
        self._offsets = np.arange(1, s.horizon * SUBSTEPS + 1) * DT_SUBSTEP

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        x0 = check_state(self.name, x0)
        self.reference = reference
        theta_g = float(x0[STATE_NAMES.index("theta_g")])
        self.plan = np.tile(equilibrium(self.params, theta_g=theta_g).u, (self.settings.horizon, 1))
        self.rng = np.random.default_rng(self.settings.seed)
        self.evaluations = 0

    def _randn(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)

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
            cost = self.sim.horizon_cost(x, np.asarray(cand).reshape(-1, H, 2), ref, s.w_theta, s.w_F)
            es.tell(cand, cost.tolist())
            self.evaluations += len(cand)
        best = np.asarray(es.result.xbest).reshape(H, 2)
        self.plan = np.vstack([best[1:], best[-1:]])  # warm start: shift by one step
        return best[0]
