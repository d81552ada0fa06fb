"""``GraspForce-v1``: hold a grasp force while the jaw tracks a multi-harmonic reference.

(``GraspForce-v0``, the paper's task, stays registered: see the version history.)

## Description

Two DC motors pull an antagonistic pair of elastic tendons over the pulley of one jaw
(the digital twin of :mod:`model.symbolic.dynamics`). The agent sets both motor voltages once per
millisecond; the plant integrates 500 explicit-Euler substeps of 2 µs with the voltages
held. The grasp force F_g must stay at F_ref while the jaw angle θ_g follows θ_ref(t), a
reference drawn from the paper's multi-harmonic family (:mod:`model.reference`).

``EnvConfig(action_repeat=k)`` holds each action for k control steps (the agent's step is
Δt = k·1 ms; the sensors still sample every millisecond and the observation is the last
sample); the reward sums the k steps' costs, and the episode ends at the first control step
that terminates. Use it to give a learner a coarser time step (see Discount below).

## Action space

``Box(-V_max, V_max, (2,), float32)`` in volts (V_max = 24 V by default). Learners that
want [−1, 1] wrap the env in ``gymnasium.wrappers.RescaleAction``.

| index | action | unit |
|---|---|---|
| 0 | V_1, motor 1 voltage | V |
| 1 | V_2, motor 2 voltage | V |

A finite action outside the box is saturated at ±V_max by the actuator model (the one
clip in the physics); a NaN or infinite action raises ``ValueError`` and leaves the
state untouched.

## Observation space

Every entry is read by name from the sensors' measurement (:mod:`model.realism.sensors`; ideal
by default, ``sensors=SensorSpec("realistic", …)`` for encoder counts, current noise and
a one-sample delay) and the reference; the env never builds an observation from the
plant's state. The sensors' generator is drawn from ``np_random`` at each reset (after
the reference; ideal sensors draw nothing), so a seed fixes the measurement sequence too.

``Box(low, high, (n,), float32)``, bounded by the physical limits of ``model.names``.
Variant ``"full"`` (default, n = 12):

| index | observation | unit |
|---|---|---|
| 0 | θ_m1, motor 1 angle | rad |
| 1 | ω_m1, motor 1 velocity | rad/s |
| 2 | θ_m2, motor 2 angle | rad |
| 3 | ω_m2, motor 2 velocity | rad/s |
| 4 | θ_g, jaw angle | rad |
| 5 | ω_g, jaw velocity | rad/s |
| 6 | I_1, motor 1 current | A |
| 7 | I_2, motor 2 current | A |
| 8 | F_g − F_ref, grasp-force error | N |
| 9 | θ_ref(t), jaw reference | rad |
| 10 | θ_g − θ_ref, tracking error | rad |
| 11 | dθ_ref/dt, reference rate | rad/s |

Variant ``"proximal"`` (n = 8) keeps what is measured at the motors and the reference,
and nothing that needs a distal sensor or a model of the transmission (no θ_g, ω_g, F_g
or error of either):

| index | observation | unit |
|---|---|---|
| 0 | θ_m1, motor 1 angle | rad |
| 1 | ω_m1, motor 1 velocity | rad/s |
| 2 | θ_m2, motor 2 angle | rad |
| 3 | ω_m2, motor 2 velocity | rad/s |
| 4 | I_1, motor 1 current | A |
| 5 | I_2, motor 2 current | A |
| 6 | θ_ref(t), jaw reference | rad |
| 7 | dθ_ref/dt, reference rate | rad/s |

Variant ``"tracking"`` (n = 13, ``GraspForce-v2``'s default) holds what ``"full"`` holds, as
deviations from the design model's steady motion along the reference: x_ff(θ_ref, θ̇_ref), the
state that slides the jaw at θ̇_ref through θ_ref holding F_ref, viscous and Coulomb friction
balanced (:class:`model.symbolic.feedforward.Feedforward`: affine in θ_ref and θ̇_ref, plus the
Coulomb step spread over one quantum, s = clip(θ̇_ref/w, −1, 1)). Under a controller that tracks,
every entry but the reference's is near zero, and a linear law of these entries is the LQR's
u_ff − K·(x − x_ff) exactly; the acceleration is what a planner's preview would add. The
deviations are formed in float64 from the measurement, then rounded: float32 keeps ~2·10⁻⁶ rad
of a 26 rad motor angle but ~10⁻¹⁰ rad of its deviation.

| index | observation | unit |
|---|---|---|
| 0 | F_g − F_ref, grasp-force error | N |
| 1 | θ_ref(t), jaw reference | rad |
| 2 | θ_g − θ_ref, tracking error | rad |
| 3 | dθ_ref/dt, reference rate | rad/s |
| 4 | d²θ_ref/dt², reference acceleration | rad/s² |
| 5 | s, the feedforward's friction direction clip(θ̇_ref/w, −1, 1) | – |
| 6 | θ_m1 − θ_m1,ff, motor 1 angle from its steady motion | rad |
| 7 | ω_m1 − ω_m1,ff, motor 1 velocity from its steady motion | rad/s |
| 8 | θ_m2 − θ_m2,ff, motor 2 angle from its steady motion | rad |
| 9 | ω_m2 − ω_m2,ff, motor 2 velocity from its steady motion | rad/s |
| 10 | ω_g − θ̇_ref, jaw velocity error | rad/s |
| 11 | I_1 − I_1,ff, motor 1 current from its steady motion | A |
| 12 | I_2 − I_2,ff, motor 2 current from its steady motion | A |

It runs on sensors of any channel set; ``"full"`` and ``"tracking"`` need the distal channels
(``SensorSpec(channels="all")``).

## Reward

The cost of control step j (after the action, at t_j = j·1 ms):

    c_j = λ_F·|F_g − F_ref| + λ_θ·|θ_g − θ_ref| + λ_ΔV·Σ_i |V_i,j − V_i,j−1|

with λ_F = 0.005 /N, λ_θ = 1 /rad and λ_ΔV = 0 /V (``lambda_dV``; off: v1's cost) by default.
V_i,j is motor i's voltage applied over step j (saturated at ±V_max), and V_i,−1 the starting
equilibrium's holding voltage (``env.u_start``), so that an agent that starts by holding pays
nothing; with ``action_repeat`` the held action changes only at an agent step's first control
step. The reward of an agent step of k = ``action_repeat`` control steps j = 1..k:

    r = −s·(Σ_j c_j + P·[terminated])

``EnvConfig(reward="penalised")`` (v1, default): P is the terminal penalty
(``EnvConfig.terminal_penalty``). ``reward="paper"`` (v0): P = 0, the paper's reward.
s = ``reward_scale`` (None: 1, v1's reward) scales costs and penalty alike, so that it changes
the return's units and nothing of its order.

Scale. At the defaults a good controller's step costs ~10⁻⁴ while a critic's outputs start at
O(10⁻²) of noise: targets that small teach a critic nothing before its noise is gone, and an
IQL trained on them acts like behaviour cloning. ``EnvConfig.unit_scale(gamma)`` returns

    s = 1 / (k·c_max·(1 − γ^(N/k))/(1 − γ))        (γ per agent step; 1/(c_max·N) for γ = None)

the s at which the worst-case discounted cost of holding a whole episode is 1 (the bound of
the next paragraphs, scaled), so that every discounted return lies in [−1, 0] while the grasp
is held.

Why a penalty: every c_j ≥ 0, so with P = 0 losing the grasp ENDS the cost: driving both
motors to −24 V releases the grasp within some 15 ms at a small cost, and scores better
than holding it for 3 s with any controller that does not track the jaw almost perfectly
(docs/results/learning.md, "Why GraspForce-v1 has a terminal penalty", has the figures).
The paper's reward tells an agent that cannot track to drop the grasp.

The bound. While the episode runs (|F_g − F_ref| ≤ force_band, |θ_g| ≤ jaw_limit and the
reference within ±Θ_ref = 0.441 rad, the family's largest |θ_ref|), a control step costs
at most

    c_max = λ_F·force_band + λ_θ·(jaw_limit + Θ_ref) + λ_ΔV·4·V̄       (1.954 by default)

(V̄ = 24 V: two motors, each swinging at most 2·V̄ in a step; a plant with a larger V_max needs
an explicit P when λ_ΔV > 0)
(``EnvConfig.max_step_cost``; the bound clips nothing: the cost is the physics', the
terminating step's included, and only makes ending worse). From a state with R control
steps left from which the grasp can be held, holding returns at least −c_max·R
undiscounted, and at least −k·c_max·(1 − γ^(R/k))/(1 − γ) discounted by γ per agent step;
ending at once returns at most −P. Both are at least −c_max·N (N = max_steps), so

    P ≥ c_max·N                     (undiscounted; ≥ k·c_max/(1 − γ) suffices for γ)

makes ending early never better than holding to the end, from any such state, for the
discounted and the undiscounted return alike (Bellman's principle carries the one-step
comparison to every later one). ``EnvConfig.terminal_penalty_bound(gamma)`` computes it.
The default, ``terminal_penalty=None``, is twice that, P = 2·c_max·N (11 721 at N = 3000),
so it scales with the episode length: the factor 2 keeps a drop worse than holding even
for a critic whose estimate of holding is off by as much as the whole worst-case cost of
holding (learned values are approximate, and the worst case is rarely reached). A
reference given at reset beyond ±Θ_ref is refused under the derived default (the bound
would not hold); give ``terminal_penalty`` explicitly for such references.

For a learner that discounts, the undiscounted P is far beyond anything it can compare it
with (11 721 against a largest discounted return of 196 at γ = 0.99005, 1 ms steps) and
dominates its critic's targets. ``penalty_basis="discounted"`` with ``penalty_gamma`` = the
learner's γ per agent step (``IQLSettings().gamma`` for the offline runs: exp(−Δt/τ_γ)) derives
P = 2·``terminal_penalty_bound(penalty_gamma)``, the same factor 2 over the bound that
suffices for that γ. It does not hold for an undiscounted return, so score such an env's
episodes with that γ.

Discount. The env has none; a learner's γ per agent step follows from a horizon in
seconds, γ = exp(−Δt/τ_γ) with Δt = k·1 ms (:func:`discount`): the same τ_γ is the same
task at any ``action_repeat``.

## Starting state

The static equilibrium of the episode's plant that holds F_ref at θ_g = θ_ref(0) (zero
velocities, holding currents), with a fresh reference drawn from ``np_random`` (or given
as ``options={"reference": Reference}``). ``options={"params": GraspParams | dict}`` runs
this episode on a plant with those parameters (domain randomisation, mismatch studies);
a reset without it returns to the env's own parameters. ``options={"start_force": F₀}`` [N] starts
at the rest holding F₀ instead of F_ref (an offset start: ``model.task.start.drawn_start_force`` draws
one per reference and plant, as ``grasp evaluate --start-spread`` does; a start at F_ref exactly
tells a controller with memory where F_ref lies on the plant); ``EnvConfig(start_spread=s)`` draws
F₀ = F_ref·(1 + ε), ε ~ U(−s, s), from ``np_random`` at each reset instead. ``EnvConfig(plant_spread=s)`` draws a new
plant per reset instead, from ``np_random``, around ``plant_preset`` (``model.realism.randomize``;
the drawn parameters are ``env.plant_params``, the law is in ``settings()``). The action space stays the
env's: a plant with another V_max saturates at its own.

## Episode end

Terminated when |F_g − F_ref| > 2.5 N (grasp lost) or |θ_g| > 1.5 rad (the jaw at its
mechanical stop, an addition to the paper: see ``EnvConfig.jaw_limit``), checked at every
control step, with the penalty P in v1; truncated (no penalty) after ``max_steps`` = 3000
control steps (3 s), i.e. 3000/k agent steps (``max_steps`` must be a multiple of k).
``step`` after the episode ended raises ``RuntimeError`` (reset first).

## Info

``F_g`` [N], ``theta_ref`` [rad], ``force_err`` = F_g − F_ref [N], ``angle_err`` =
θ_g − θ_ref [rad] and ``t`` [s], at reset and at every step: the TRUE plant's values
(for metrics and the reward), never the measured ones.

## Version history

* v1 (settings): ``reward_scale``, ``lambda_dV`` and ``penalty_basis``/``penalty_gamma`` were
  added off by default: v1's rewards are unchanged, its datasets stay valid.
* v2: v1 with the ``"tracking"`` observation as its default (the rewards, dynamics and episode
  end are v1's): the input of the distilled policies (``grasp train distil``).
* v1: the terminal penalty P (``reward="penalised"``, default P = 2·c_max·max_steps) and
  ``action_repeat``; everything else as v0. An episode that never terminates has the same
  rewards in both, so v0 datasets whose episodes all hold the grasp are also v1 data.
* v0: first release; the paper's reward (no penalty: dropping the grasp scored better than
  holding it). Still registered, ``gymnasium.make("GraspForce-v0")`` is ``reward="paper"``,
  for the datasets and policies made with it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..names import INPUTS, MEASUREMENT_NAMES, OUTPUTS, STATES
from ..params import GraspParams
from ..realism.presets import preset
from ..realism.randomize import MAX_SPREAD_SCALE, PlantDistribution
from ..realism.sensors import ChannelSet, IdealSensors, Measurement, SensorSpec
from ..reference import Reference, sample_reference
from ..settings import SettingError, setting, validate
from ..sim.simulate import BACKENDS, make_simulator
from ..symbolic.dynamics import FRICTION_LAWS, T_CONTROL, FrictionLaw, GraspModel
from ..symbolic.equilibrium import equilibrium
from ..symbolic.feedforward import Feedforward
from .loop import FORCE_BAND, JAW_LIMIT, Loop
from .start import START_SPREAD_MAX

ObservationVariant = Literal["full", "proximal", "tracking"]
OBSERVATION_CHANNELS: dict[str, ChannelSet] = {"full": "all", "proximal": "proximal", "tracking": "all"}
"""Observation variant → the channel set its sensors measure (``SensorSpec.channels``)."""
RewardVariant = Literal["penalised", "paper"]
PenaltyBasis = Literal["undiscounted", "discounted"]
#: Θ_ref: the largest |θ_ref| of the reference family (model.reference): |θ_0| + Σ|A_k| ≤ 2·Σ max|A_k|
#: = 2·0.15·(1 + 0.35 + 0.12) rad.
REFERENCE_ANGLE_BOUND = 0.441  # rad
#: V̄: the actuator's voltage bound (model.names), what the ΔV term of c_max is bounded with.
VOLTAGE_BOUND = next(s.bound for s in INPUTS if s.name == "V_1")  # V
PENALTY_MARGIN = 2.0
"""The derived terminal penalty is this many times the bound c_max·max_steps (see the Reward section)."""


@dataclass(frozen=True)
class EnvConfig:
    """Settings of ``GraspForce-v1`` (the parameters of the plant are a separate record);
    ``reward="paper"`` is ``GraspForce-v0``."""

    lambda_F: float = 0.005
    """Force weight of the reward [1/N]."""
    lambda_theta: float = 1.0
    """Angle weight of the reward [1/rad]."""
    reward: RewardVariant = "penalised"
    """Reward variant: "penalised" (v1: the costs and the terminal penalty) or "paper" (v0: the
    costs only, so that dropping the grasp ends them; see the Reward section)."""
    terminal_penalty: float | None = setting(None, "reward units", min=0.0, min_inclusive=True)
    """P, subtracted from the reward of the step that terminates [the reward's unit: cost
    per control step, dimensionless]; None: 2·c_max·max_steps, twice the bound that makes
    ending early never better than holding (the Reward section). Only with "penalised"."""
    reward_scale: float | None = setting(None, "–", min=0.0)
    """s, multiplying the whole reward, costs and penalty alike: r = −s·(Σ c_j + P·[terminated]);
    None: 1, the v1 reward. ``EnvConfig.unit_scale(gamma)`` gives the s that makes the worst-case
    discounted cost of holding an episode 1 (the Reward section) [–]."""
    lambda_dV: float = setting(0.0, "1/V", min=0.0, min_inclusive=True)
    """Weight of the voltage change Σ_i |V_i,j − V_i,j−1| in the cost of control step j [1/V]
    (the applied voltages, saturated; V_−1 the starting equilibrium's holding voltages); 0: v1's cost."""
    penalty_basis: PenaltyBasis = "undiscounted"
    """The bound the derived P is twice of: "undiscounted" (v1: c_max·max_steps) or "discounted"
    (k·c_max·(1 − γ^(N/k))/(1 − γ) with γ = ``penalty_gamma``, the learner's discount per agent step;
    far smaller, so that the penalty does not swamp a discounted critic's targets)."""
    penalty_gamma: float | None = setting(None, "per agent step", min=0.0, min_inclusive=True, max=1.0)
    """γ of the "discounted" penalty basis: the learner's discount per agent step [–]; None otherwise."""
    action_repeat: int = setting(1, "control steps", min=1, min_inclusive=True, max=1000)
    """k: each action is held for k control steps of 1 ms, the reward sums their costs; the
    agent's step is k ms [control steps]. ``max_steps`` must be a multiple of it."""
    observation: ObservationVariant = "full"
    """Observation variant: "full", "proximal" (motor side and reference only: no jaw angle,
    jaw velocity, force or force error) or "tracking" (``GraspForce-v2``'s: the full observation's
    information as deviations from the design model's steady motion along the reference)."""
    sensors: SensorSpec = SensorSpec()
    """The sensors the observation is read from (``SensorSpec``: preset "ideal" or "realistic",
    channels "all" or "proximal"); the reward and ``info`` use the true plant."""
    max_steps: int = 3000
    """Episode length before truncation [control steps of 1 ms]."""
    force_band: float = FORCE_BAND
    """Termination when |F_g − F_ref| exceeds it [N]."""
    jaw_limit: float = JAW_LIMIT
    """Termination when |θ_g| exceeds it: the jaw's mechanical stop [rad]. Not in the paper,
    whose only end is the force band; but the differential mode leaves the force alone, so
    an exploring policy can spin the jaw with the grasp "held" until the state leaves its
    physical bounds. The references stay within ±0.45 rad."""
    friction: FrictionLaw = "sign"
    """Coulomb friction law of the plant (see model.symbolic.dynamics)."""
    backend: str = "c"
    """Simulator backend: "c" (fast), "numba" or "casadi"."""
    current_filter: float | None = None
    """Time constant of the plant's current-sensor low-pass filter [s], or None (see
    ``ModelOptions.current_filter``: two more plant states; the current entries of the
    observation then read the filtered currents)."""
    plant_preset: str = "paper"
    """Nominal plant (``model.realism.presets.PRESETS``): its parameters, unless the env is given
    ``params``, and its structural options besides ``friction`` and ``current_filter``."""
    start_spread: float = setting(0.0, "–", min=0.0, min_inclusive=True, max=START_SPREAD_MAX)
    """s: each reset starts the plant at rest holding F_ref·(1 + ε), ε ~ U(−s, s) from ``np_random``
    (drawn after the reference; ``model.task.start``) [–]; 0: F_ref exactly, as before it (no draw)."""
    plant_spread: float | None = setting(None, "–", min=0.0, min_inclusive=True, max=MAX_SPREAD_SCALE)
    """Randomised plants: each reset draws a plant from ``np_random`` out of
    ``PlantDistribution(plant_preset, spread_scale=plant_spread)`` (``model.realism.randomize``: every
    parameter within its stated uncertainty × this scale), with no compile; None: the nominal
    plant every episode. ``reset(options={"params": …})`` still overrides the draw [–]."""

    def __post_init__(self) -> None:
        validate(self)  # types from the annotations (finite floats, integers, the Literal choices)
        for name, unit in (("lambda_F", "1/N"), ("lambda_theta", "1/rad"), ("lambda_dV", "1/V")):
            if not getattr(self, name) >= 0:
                raise SettingError(f"EnvConfig.{name} must be ≥ 0 [{unit}], got {getattr(self, name)!r}")
        if not self.max_steps >= 1:
            raise SettingError(f"EnvConfig.max_steps must be ≥ 1 [control steps], got {self.max_steps!r}")
        if self.max_steps % self.action_repeat:
            raise SettingError(
                f"EnvConfig.max_steps ({self.max_steps} control steps) must be a multiple of "
                f"action_repeat ({self.action_repeat} control steps)"
            )
        if self.reward == "paper" and self.terminal_penalty is not None:
            raise SettingError(
                f"EnvConfig.terminal_penalty ({self.terminal_penalty!r} reward units) needs "
                "reward='penalised': the paper's reward has no terminal penalty"
            )
        if not self.force_band > 0:
            raise SettingError(f"EnvConfig.force_band must be > 0 [N], got {self.force_band!r}")
        if not 0 < self.jaw_limit < _THETA_G_BOUND:
            raise SettingError(f"EnvConfig.jaw_limit must be in (0, {_THETA_G_BOUND:g}) [rad], got {self.jaw_limit!r}")
        if self.friction == "tanh":  # in FrictionLaw for the MPC's derivatives; the plant cannot run it
            raise SettingError(
                "EnvConfig.friction 'tanh' is not simulable (a smoothed law for derivatives only); "
                f"choose one of {', '.join(repr(f) for f in FRICTION_LAWS if f != 'tanh')}"
            )
        if self.penalty_basis == "discounted":
            if self.penalty_gamma is None or not 0.0 <= self.penalty_gamma < 1.0:
                raise SettingError(
                    "EnvConfig.penalty_basis 'discounted' needs penalty_gamma, the learner's discount in [0, 1) "
                    f"[per agent step], got {self.penalty_gamma!r}"
                )
            if self.terminal_penalty is not None:
                raise SettingError(
                    "EnvConfig.penalty_basis 'discounted' derives P; give either it or terminal_penalty "
                    "[reward units], not both"
                )
        elif self.penalty_gamma is not None:
            raise SettingError(
                f"EnvConfig.penalty_gamma ({self.penalty_gamma!r} per agent step) is for penalty_basis "
                "'discounted'; the basis is 'undiscounted'"
            )
        preset(self.plant_preset)  # a ValueError naming the known presets
        if not isinstance(self.sensors, SensorSpec):
            raise SettingError(f"EnvConfig.sensors must be a SensorSpec, got {type(self.sensors).__name__}")
        if self.observation in ("full", "tracking") and self.sensors.channels != "all":
            raise SettingError(
                f"EnvConfig: the {self.observation!r} observation reads the distal channels, which sensors with "
                f"channels={self.sensors.channels!r} do not measure; use observation='proximal'"
            )
        if self.backend not in BACKENDS:
            raise SettingError(
                f"EnvConfig.backend must be one of {', '.join(map(repr, BACKENDS))}, got {self.backend!r}"
            )

    # --- the reward's scale (see the Reward section of the module docstring) ---------------
    @property
    def max_step_cost(self) -> float:
        """c_max = λ_F·force_band + λ_θ·(jaw_limit + Θ_ref) + λ_ΔV·4·V̄: the largest cost of a control
        step before the episode ends (V̄ = 24 V, the actuator's bound: two motors, each swinging at most
        2·V̄) [reward units per control step, before the scale s]."""
        swing = 4.0 * VOLTAGE_BOUND if self.lambda_dV else 0.0  # no term: the v1 figure to the last bit
        return (
            self.lambda_F * self.force_band
            + self.lambda_theta * (self.jaw_limit + REFERENCE_ANGLE_BOUND)
            + self.lambda_dV * swing
        )

    def step_cost(self, force_err: float, angle_err: float, dV: float = 0.0) -> float:
        """c_j = λ_F·|F_g − F_ref| + λ_θ·|θ_g − θ_ref| + λ_ΔV·ΔV of a control step, from its errors
        [N, rad] and ΔV = Σ_i |V_i,j − V_i,j−1| [V] [reward units, before the scale s]: the env's reward
        and the evaluation rollout's return (oracle.rollout) alike."""
        cost = self.lambda_F * abs(force_err) + self.lambda_theta * abs(angle_err)
        return cost + self.lambda_dV * dV if self.lambda_dV else cost

    @staticmethod
    def voltage_change(u: np.ndarray, u_before: np.ndarray) -> float:
        """ΔV = Σ_i |V_i,j − V_i,j−1| of the applied voltages of two control steps [V]."""
        return float(np.abs(np.asarray(u, float) - np.asarray(u_before, float)).sum())

    @property
    def scale(self) -> float:
        """s as applied: ``reward_scale``, or 1 [–]."""
        return 1.0 if self.reward_scale is None else self.reward_scale

    def reward_of(self, cost: float, terminated: bool) -> float:
        """r = −s·(Σ c_j + P·[terminated]) of an agent step whose control steps cost ``cost`` in all
        [reward units]: the env's and the evaluation rollout's (one definition)."""
        r = -cost - (self.penalty if terminated else 0.0)
        return r * self.reward_scale if self.reward_scale is not None else r

    def unit_scale(self, gamma: float | None = None) -> float:
        """The s that makes the worst-case discounted cost of holding a whole episode 1:
        s = 1 / (k·c_max·(1 − γ^(N/k))/(1 − γ)) with γ the learner's discount per agent step
        (``gamma=None``: 1/(c_max·N), undiscounted) [–]. Give it as ``reward_scale``."""
        return 1.0 / self.terminal_penalty_bound(gamma)

    @property
    def agent_step(self) -> float:
        """Δt = action_repeat·1 ms, the time between two actions [s]."""
        return self.action_repeat * T_CONTROL

    def terminal_penalty_bound(self, gamma: float | None = None) -> float:
        """The least P for which ending early never beats holding to the end [reward units]:
        c_max·max_steps undiscounted (``gamma=None``), k·c_max·(1 − γ^(N/k))/(1 − γ) with γ per
        agent step. The undiscounted bound is the larger for every γ in [0, 1)."""
        if gamma is None:
            return self.max_step_cost * self.max_steps
        if not 0.0 <= gamma < 1.0:
            raise SettingError(f"gamma must be in [0, 1) [per agent step], got {gamma!r}")
        k, n = self.action_repeat, self.max_steps // self.action_repeat
        return k * self.max_step_cost * (1.0 - gamma**n) / (1.0 - gamma)

    @property
    def penalty(self) -> float:
        """P as applied, before the scale s [reward units]: 0 for the paper's reward, else
        ``terminal_penalty`` or its derived default, twice the bound of ``penalty_basis``
        (2·c_max·max_steps, or 2·``terminal_penalty_bound(penalty_gamma)``)."""
        if self.reward == "paper":
            return 0.0
        if self.terminal_penalty is not None:
            return self.terminal_penalty
        gamma = self.penalty_gamma if self.penalty_basis == "discounted" else None
        return PENALTY_MARGIN * self.terminal_penalty_bound(gamma)


def discount(horizon: float, step: float = T_CONTROL) -> float:
    """γ per step of ``step`` seconds for a discount horizon τ_γ = ``horizon`` [s]: γ = exp(−Δt/τ_γ).

    A reward Δ seconds ahead weighs exp(−Δ/τ_γ), whatever the step; 1/(1 − γ) ≈ τ_γ/Δt steps.
    """
    for name, value in (("horizon", horizon), ("step", step)):
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise SettingError(f"discount: {name} must be a finite time > 0 [s], got {value!r}")
    return math.exp(-step / horizon)


_STATE_ENTRIES = tuple(s.name for s in STATES)  # the first entries of the full observation, measured by name
#: What the proximal variant keeps: the motor side's channels and the reference.
_PROXIMAL_ENTRIES = ("theta_m1", "omega_m1", "theta_m2", "omega_m2", "I_1", "I_2", "theta_ref", "theta_ref_rate")
#: The tracking variant's deviations: entry → the state channel it reads, less the channel's value in the
#: design model's steady motion along the reference (θ_g's deviation is angle_err).
DEVIATIONS = {
    "theta_m1_dev": "theta_m1",
    "omega_m1_dev": "omega_m1",
    "theta_m2_dev": "theta_m2",
    "omega_m2_dev": "omega_m2",
    "omega_g_dev": "omega_g",
    "I_1_dev": "I_1",
    "I_2_dev": "I_2",
}
#: What the tracking variant keeps: both errors, the reference (angle, rate, acceleration and the
#: feedforward's friction direction) and the deviations.
_TRACKING_ENTRIES = (
    "force_err",
    "theta_ref",
    "angle_err",
    "theta_ref_rate",
    "theta_ref_accel",
    "theta_ref_dir",
    *DEVIATIONS,
)
_THETA_REF_BOUND = np.pi  # rad; the family reaches at most 2·Σ|A_k| ≈ 0.44 rad
_RATE_BOUND = 50.0  # rad/s; the family reaches at most ≈ 2.2 rad/s
_ACCEL_BOUND = 2000.0  # rad/s²; the family reaches at most ≈ 20 rad/s²
_F_BOUND = next(s.bound for s in OUTPUTS if s.name == "F_g")
_THETA_G_BOUND = next(s.bound for s in STATES if s.name == "theta_g")


def _all_labels() -> list[tuple[str, str]]:
    """Every entry an observation variant may hold, (name, unit), in the observations' order."""
    units = {s.name: s.unit for s in STATES}
    full = [(s.name, s.unit) for s in STATES] + [
        ("force_err", "N"),
        ("theta_ref", "rad"),
        ("angle_err", "rad"),
        ("theta_ref_rate", "rad/s"),
    ]
    return (
        full
        + [("theta_ref_accel", "rad/s²"), ("theta_ref_dir", "–")]
        + [(name, units[channel]) for name, channel in DEVIATIONS.items()]
    )


_ALL_LABELS = _all_labels()
_FULL_COUNT = len(STATES) + 4


def observation_labels(variant: ObservationVariant) -> list[tuple[str, str]]:
    """(name, unit) of each observation entry."""
    if variant == "full":
        return _ALL_LABELS[:_FULL_COUNT]
    keep = _PROXIMAL_ENTRIES if variant == "proximal" else _TRACKING_ENTRIES
    return [lab for lab in _ALL_LABELS if lab[0] in keep]


def entry_channel(name: str) -> str | None:
    """The measured channel an observation entry is a function of, with unit slope (``force_err``:
    F_g; ``angle_err``: θ_g; a deviation: its channel); None for the reference's entries."""
    if name in REFERENCE_ENTRIES:
        return None
    return {"force_err": "F_g", "angle_err": "theta_g"}.get(name, DEVIATIONS.get(name, name))


REFERENCE_ENTRIES = ("theta_ref", "theta_ref_rate", "theta_ref_accel", "theta_ref_dir")
"""Entries that are functions of the reference alone, not of the plant's state."""


def observation_matrix(model: GraspModel, variant: ObservationVariant) -> np.ndarray:
    """∂o/∂x of a variant's observation, shape (n_obs, nx), by :func:`observe`'s definition: each entry
    the row of its channel (:func:`entry_channel`) in the model's measurement matrix, the reference's
    entries zero. Exact while h is linear (``GraspModel.measure_matrix``); ValueError otherwise."""
    H = model.measure_matrix
    if H is None:
        raise ValueError("the design model's measurement h(x) is not linear; its Jacobian depends on x")
    rows = []
    for name, _ in observation_labels(variant):
        channel = entry_channel(name)
        rows.append(np.zeros(model.nx) if channel is None else H[model.measurement_index(channel)])
    return np.array(rows, dtype=float)


def observation_mask(variant: ObservationVariant) -> np.ndarray:
    """Which of every possible entry (:func:`observation_labels` of all variants, in order) a variant keeps."""
    keep = dict(observation_labels(variant))
    return np.array([n in keep for n, _ in _ALL_LABELS])


_ALL_NAMES = tuple(n for n, _ in _ALL_LABELS)


def observe(
    y: Measurement,
    k: int,
    reference: Reference,
    F_ref: float,
    mask: np.ndarray,
    feedforward: Feedforward | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """The observation at control step k (t = k·T_c) from the measurement y, and the
    signals it was made of (measured: ``F_g``, ``force_err``, ``angle_err`` where the
    variant reads them, and ``theta_ref``, ``t``).

    Every entry is read from a measured channel by name (the sensors' ``Measurement``), so
    the observation never touches the plant's state, and a variant reads only the
    channels it keeps (the proximal one runs on proximal sensors). One definition for the
    env and for anything that runs a policy outside it. The tracking variant's entries (e.g.
    θ_m1 − θ_m1,ff(θ_ref, θ̇_ref), and the friction direction) need the design model's
    ``feedforward``; the deviations are formed in float64 before the observation is rounded to float32.
    """
    t = k * T_CONTROL
    ref = float(reference(t))
    signals: dict[str, float] = {"theta_ref": ref, "t": t}
    keep = [n for n, m in zip(_ALL_NAMES, mask) if m]
    x_ff = None
    rate = float(reference.rate(t))  # every variant reads it; the tracking one's x_ff and s too
    if any(n in DEVIATIONS or n == "theta_ref_dir" for n in keep):
        if feedforward is None:
            raise ValueError(
                "the tracking observation's entries are relative to the design model's steady motion: pass its "
                "model.symbolic.feedforward.Feedforward as feedforward"
            )
        x_ff = feedforward.at(ref, rate)[0]
    values = []
    for name in keep:
        if name == "force_err":
            signals["F_g"] = y["F_g"]
            signals["force_err"] = value = signals["F_g"] - F_ref
        elif name == "angle_err":
            signals["angle_err"] = value = y["theta_g"] - ref
        elif name == "theta_ref":
            value = ref
        elif name == "theta_ref_rate":
            value = rate
        elif name == "theta_ref_accel":
            value = float(reference.acceleration(t))
        elif name == "theta_ref_dir":
            assert feedforward is not None
            value = feedforward.direction(rate)
        elif name in DEVIATIONS:
            assert feedforward is not None and x_ff is not None
            channel = DEVIATIONS[name]
            value = y[channel] - x_ff[feedforward.state_names.index(channel)]
        else:
            value = y[name]
        values.append(value)
    return np.array(values, dtype=np.float32), signals


def _bounds(variant: ObservationVariant) -> np.ndarray:
    by_name = {s.name: s.bound for s in STATES} | {
        "force_err": _F_BOUND,
        "theta_ref": _THETA_REF_BOUND,
        "angle_err": _THETA_G_BOUND + _THETA_REF_BOUND,
        "theta_ref_rate": _RATE_BOUND,
    }
    # a deviation is a channel (within its bound) less its steady-motion value (within the same bound)
    by_name |= {name: 2.0 * by_name[channel] for name, channel in DEVIATIONS.items()} | {
        "theta_ref_dir": 1.0,
        "theta_ref_accel": _ACCEL_BOUND,
    }
    return np.array([by_name[n] for n, _ in observation_labels(variant)])


class GraspForceEnv(gym.Env):
    __doc__ = __doc__
    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self, params: GraspParams | dict | None = None, render_mode: str | None = None, **settings: Any
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"GraspForce has no render modes, got render_mode={render_mode!r}")
        self.config = replace(EnvConfig(), **settings)
        nominal_plant = preset(self.config.plant_preset)
        nominal, structure = nominal_plant.params, nominal_plant.options
        self.params = _as_params(params, "params") if params is not None else nominal
        self.options = replace(structure, friction=self.config.friction, current_filter=self.config.current_filter)
        if self.config.lambda_dV and self.config.terminal_penalty is None and self.params.V_max > VOLTAGE_BOUND:
            # c_max bounds the ΔV term with V̄: a wider supply would swing beyond it
            raise ValueError(
                f"the ΔV term's bound in c_max assumes V_max ≤ {VOLTAGE_BOUND:g} V, the plant has "
                f"{self.params.V_max:g} V; give EnvConfig.terminal_penalty explicitly [reward units]"
            )
        self.plants = self._distribution(params is not None)
        self.sim = make_simulator(self.config.backend, self.params, self.options)
        self.plant_params = self.params  # of the current episode: options={"params": …} at reset
        self._build_sensors()
        self.measurement: Measurement | None = None
        self._loop: Loop | None = None  # the episode's stepping core (model.task.loop), made at reset
        self.sensor_seed: int | None = None
        """Seed of the episode's sensor generator, drawn at reset (None: ideal sensors draw nothing) [–]."""
        self._ended = False
        vmax = np.float32(self.params.V_max)
        self.action_space = spaces.Box(-vmax, vmax, shape=(2,), dtype=np.float32)
        high = _bounds(self.config.observation).astype(np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._keep = observation_mask(self.config.observation)
        self.feedforward = Feedforward(self.params) if self.config.observation == "tracking" else None
        """The design model's steady motion the "tracking" observation is relative to (None for the others)."""
        self.reference: Reference | None = None
        self.x = np.zeros(self.sim.nx)
        self.u_start = np.zeros(2)
        self._u_before = self.u_start
        self.steps = 0

    # --- helpers --------------------------------------------------------------------------
    def _signals(self) -> tuple[np.ndarray, dict[str, float]]:
        assert self.reference is not None
        assert self._loop is not None
        self.measurement = self._loop.y  # sampled by the loop, once per control step
        obs, _ = observe(
            self.measurement, self.steps, self.reference, self.plant_params.F_ref, self._keep, self.feedforward
        )
        truth = self.measurement if self._truth is self._sensors else self._truth.measure(self.x)
        t = self.steps * T_CONTROL
        ref = float(self.reference(t))
        F_g = truth["F_g"]
        info = {
            "F_g": F_g,
            "theta_ref": ref,
            "force_err": F_g - self.plant_params.F_ref,
            "angle_err": truth["theta_g"] - ref,
            "t": t,
        }
        return obs, info

    def _distribution(self, own_params: bool) -> PlantDistribution | None:
        """The randomised plants of ``plant_spread``, drawn around the preset (so not with own params)."""
        if self.config.plant_spread is None:
            return None
        if own_params:
            raise ValueError(
                "randomised plants are drawn around EnvConfig.plant_preset: give either params or "
                "plant_spread, not both"
            )
        return PlantDistribution(self.config.plant_preset, spread_scale=self.config.plant_spread)

    def _use_plant(self, params: GraspParams) -> None:
        if params != self.plant_params:
            self.sim.set_params(params)  # runtime coefficients: no compile
            self._build_sensors()  # h(x) depends on the parameters (F_g)
        self.plant_params = params

    def _build_sensors(self) -> None:
        """The sensors of the held plant, and h(x) exactly for info and reward (the same object when
        the sensors are ideal and measure every channel: then the measurement is the truth)."""
        self._sensors = self.config.sensors.build(self.sim.model)
        ideal_all = type(self._sensors) is IdealSensors and self._sensors.channels == MEASUREMENT_NAMES
        self._truth = self._sensors if ideal_all else IdealSensors(self.sim.model)

    @property
    def sensor_model(self):
        """The sensors of the current episode's plant (their channels and noise model: what an
        estimator of this env's measurements is built for)."""
        return self._sensors

    # --- Gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"reference", "params", "start_force"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; known: 'reference', 'params', 'start_force'")
        start_force = options.get("start_force")
        if start_force is not None and (
            isinstance(start_force, bool)
            or not isinstance(start_force, (int, float))
            or not 0.0 < float(start_force) < float("inf")
        ):
            raise ValueError(f"options['start_force'] must be a finite force > 0 [N], got {start_force!r}")
        ref = options.get("reference")
        if ref is not None and not isinstance(ref, Reference):
            raise TypeError(f"options['reference'] must be a model.reference.Reference, got {type(ref).__name__}")
        plant = options.get("params")
        if plant is not None:
            self._use_plant(_as_params(plant, "options['params']"))
        elif self.plants is not None:  # a new plant every episode, from the env's generator
            self._use_plant(self.plants.sample(self.np_random).params)
        else:
            self._use_plant(self.params)
        if ref is not None and self.config.reward == "penalised" and self.config.terminal_penalty is None:
            reach = abs(ref.offset) + sum(abs(a) for a in ref.amplitudes)
            if reach > REFERENCE_ANGLE_BOUND:
                raise ValueError(
                    f"options['reference'] reaches |θ_ref| = {reach:.4g} rad, beyond the "
                    f"{REFERENCE_ANGLE_BOUND} rad the derived terminal penalty is bounded for; "
                    "give EnvConfig.terminal_penalty explicitly [reward units]"
                )
        self.reference = ref if ref is not None else sample_reference(self.np_random)
        if start_force is None and self.config.start_spread > 0:
            eps = float(self.np_random.uniform(-1.0, 1.0))
            start_force = self.plant_params.F_ref * (1.0 + self.config.start_spread * eps)
        start = equilibrium(
            self.plant_params,
            theta_g=float(self.reference(0.0)),
            force=None if start_force is None else float(start_force),
            options=self.options,
        )
        self.x = start.x
        self.u_start = np.asarray(start.u, dtype=float)
        """The starting equilibrium's holding voltages, V_−1 of the ΔV term [V]."""
        self._u_before = self.u_start
        self.sensor_seed = None
        if self.config.sensors.name != "ideal":  # after the reference: an ideal env's draws are as before
            self.sensor_seed = int(self.np_random.integers(2**63))
            self._sensors.reset(np.random.default_rng(self.sensor_seed))
        p, cfg = self.plant_params, self.config
        self._loop = Loop(self.sim, self._sensors, self.x, p.F_ref, p.V_max, None, cfg.force_band, cfg.jaw_limit)
        self.steps = 0
        self._ended = False
        return self._signals()

    def step(self, action):
        if self.reference is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise RuntimeError("the episode has ended (terminated or truncated): call reset() before step()")
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (2,):
            raise ValueError(f"action must be [V_1, V_2] in volts, shape (2,), got shape {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"action must be finite voltages [V], got {u.tolist()}")
        cfg, cost, terminated = self.config, 0.0, False
        assert self._loop is not None
        for _ in range(cfg.action_repeat):  # the action held; the sensors sample every control step
            step = self._loop.step(
                u
            )  # the harness's step too (model.task.loop): saturation, plant, end checks, sensors
            if step.diverged is not None:
                raise step.diverged
            self.x = step.x
            self.steps += 1
            obs, info = self._signals()
            dV = cfg.voltage_change(step.u, self._u_before) if cfg.lambda_dV else 0.0
            self._u_before = step.u
            cost += cfg.step_cost(info["force_err"], info["angle_err"], dV)
            terminated = step.end is not None
            if terminated:
                break
        reward = cfg.reward_of(cost, terminated)
        truncated = (not terminated) and self.steps >= cfg.max_steps
        self._ended = terminated or truncated
        return obs, float(reward), bool(terminated), bool(truncated), info

    def settings(self) -> dict[str, Any]:
        """Everything that defines this env, for dataset metadata and model cards."""
        config = asdict(self.config)
        if not config["start_spread"]:  # the record of an env from before the offset start
            del config["start_spread"]
        out = {
            "params": self.params.to_dict(),
            "config": config,
            "terminal_penalty": self.config.penalty,
        }  # P as applied (the config may say None: derived)
        if self.plants is not None:  # the episodes' plants are drawn: record the law they come from
            out["plant_distribution"] = self.plants.describe()
        return out


def _as_params(p: Any, what: str) -> GraspParams:
    if isinstance(p, GraspParams):
        return p
    if isinstance(p, dict):
        return GraspParams(**p)
    raise TypeError(f"{what} must be a GraspParams or a dict of its fields, got {type(p).__name__}")


ENV_V0 = "GraspForce-v0"
"""The paper's task (``reward="paper"``): for the datasets and policies made with it."""
ENV_ID = "GraspForce-v1"
"""The current task: what new collections and training use."""
ENV_V2 = "GraspForce-v2"
"""v1 with the "tracking" observation: what distilled policies read."""
ENV_VERSIONS: dict[str, dict[str, Any]] = {
    ENV_V0: {"reward": "paper"},
    ENV_ID: {"reward": "penalised"},
    ENV_V2: {"reward": "penalised", "observation": "tracking"},
}
"""Each registered id and the settings that make it (the rest are ``EnvConfig``'s defaults)."""


def register_envs() -> None:
    """Register ``GraspForce-v0``, ``-v1`` and ``-v2`` (idempotent). Importing ``model`` does it;
    so does ``gymnasium.make("grasp_twin.model.task.env:GraspForce-v1")``, which imports this module first."""
    for env_id, kwargs in ENV_VERSIONS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="grasp_twin.model.task.env:GraspForceEnv", kwargs=dict(kwargs))


register_envs()
