"""Distillation of the QP-MPC into a policy: behaviour cloning, then DAgger, on the one rollout.

The teacher is ``mpc-qp`` (:class:`oracle.qp_mpc.QPMPC`): accurate, smooth, and ~1 ms a step. The
student is a small network on ``GraspForce-v2``'s "tracking" observation (:mod:`model.task.env`) with
fixed input scales (:func:`input_scales`), that costs microseconds. A run is a sequence of rounds:

* round 0 (behaviour cloning): the teacher's own closed-loop episodes on the training
  references, each visited state labelled with the voltage the teacher applied there;
* round r ≥ 1 (DAgger, Ross et al., AISTATS 2011): the policy of round r − 1 runs mixed with the
  teacher (:class:`oracle.harness.Mixture`: the teacher's voltage applied with probability
  β_r = β₀·decayʳ⁻¹ per step), and every visited state is labelled with the teacher's voltage
  there (the teacher runs alongside, its warm start chained along the visited trajectory);
* after each round's data, the student is trained on everything gathered so far (the data
  are aggregated, never replaced) from the previous round's weights, then evaluated on the
  selection references (``grasp evaluate``'s rollout, :func:`oracle.evaluate.evaluate`) and
  linearised in closed loop at operating points (:func:`oracle.stability.analyze`); the kept
  policy is the best selection round whose loop is stable at every point.

The loss of a minibatch of (o, u*) pairs and their successors o′ in the same episode [V²]:

    L = mean ‖π(o) − u*‖² + λ_T·mean ‖π(o) − π(o′)‖² + λ_S·mean ‖π(o) − π(o + σ_S·s⊙ε)‖²
        + λ_J·mean ‖MLP(z + σ_J·e) − MLP(z)‖²/σ_J² + λ_ρ·Σ_θ max(0, ρ(A_d + B_d·∂π/∂o·O) − ρ_max)²

(the temporal and spatial smoothness terms of CAPS, Mysore et al., ICRA 2021; s the input
scales, ε ~ N(0, I); the last term the MLP's gain on the entries that move with the plant's state,
e ~ N(0, I) there, so that where the teacher's data leave the gain free the linear law's stands; the
last, the spectral radius of the loop linearised at rests along the stroke, so that the gains the
teacher's data ask for are kept as far as the loop stays stable).

With ``inputs`` (:mod:`learning.distil_inputs`), the previous applied voltage and/or the integrals of
the errors follow the observation, states of the controller: the loop of the last term carries them
(:func:`loop_matrices`), linearised with the integrals where the network holds the rest's voltage.

The network (:mod:`learning.weights`, ``skip`` and ``output="clip"``) is a linear law plus an MLP,
u = clip(W_s·z + MLP(z), ±V_max) with z = o/s. The linear law starts as the LQR's state feedback
about the steady motion along the reference (:func:`lqr_linear_law`; or the least-squares fit of the round-0 labels)
and by default stays so: the teacher holds its errors near zero, so its data say little of the
gain, and a gain fitted to them made the loop unstable. The hidden layers learn what the teacher
does beyond the linear law (the feedforward of a moving reference, friction), their own gain kept
small by the λ_J term.

Files (``out``): ``run.json`` (kind "distil", the settings), and per round ``rounds/rNN/``:
``data.npz`` (observations, labels, episode index, control step; the round's data, written
atomically when all its episodes are in), ``policy/`` (a policy folder: ``card.json`` and
``policy.safetensors``, loadable by ``--controller policy:PATH``) and ``selection.json`` (its
selection figures and spectral radii). ``curve.json`` gathers the rounds; ``best.json`` names the kept
round. A rerun skips what is on disk and continues: a round's training is a function of the
previous weights, the aggregated data and the seed, so an interrupted run ends with the same
policy as an uninterrupted one. A rerun with other settings is refused.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import write_json_atomic
from grasp_twin.model.parallel import parallel_map
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import IdealSensors
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError, setting, validate
from grasp_twin.model.symbolic.dynamics import T_CONTROL, GraspModel
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.model.task.env import (
    DEVIATIONS,
    ENV_V2,
    REFERENCE_ANGLE_BOUND,
    ObservationVariant,
    observation_labels,
    observation_mask,
    observation_matrix,
    observe,
)
from grasp_twin.oracle.labels import worker_teacher
from grasp_twin.oracle.lqr import LQRIntegral
from grasp_twin.oracle.qp_mpc import QPMPCSettings

from .distil_inputs import ERRORS, INPUTS, along, check_inputs, input_labels, start_voltage
from .rounds import Rounds, fresh_init, run_rounds, successor, trainable_copy
from .runs import check_record
from .weights import WEIGHTS, Architecture

KIND = "distil"
VARIANT: ObservationVariant = "tracking"
REFERENCE_RATE_BOUND = 2.2
"""The largest |dθ_ref/dt| of the reference family (:mod:`model.reference`) [rad/s]."""
REFERENCE_ACCEL_BOUND = 20.0
"""The largest |d²θ_ref/dt²| of the reference family [rad/s²] (19.8 over seeds 0–1999)."""
SELECTION_SEEDS = tuple(range(900, 912))
"""References the kept round is chosen on: apart from the training ones (0 …) and the held-out ones (1000 …)."""


@dataclass(frozen=True)
class InputScale:
    """One observation entry's fixed scale: the network reads o / scale."""

    name: str
    unit: str
    scale: float
    """[the entry's unit]"""
    why: str
    """What the scale is, physically."""


def student_labels(inputs: Sequence[str] = ()) -> list[tuple[str, str]]:
    """(name, unit) of the student's input: the "tracking" observation, then the entries of ``inputs``
    (:mod:`learning.distil_inputs`)."""
    return observation_labels(VARIANT) + input_labels(inputs)


def input_scales(params: GraspParams | None = None, inputs: Sequence[str] = ()) -> list[InputScale]:
    """The student's input scales, from the task's tolerances, the references' bounds and the LQR's
    law (never from data: under a learner's control the entries must stay in the range they had under
    the teacher's). The tolerances are the LQR's Bryson scales: 0.01 N and 10⁻³ rad. ``inputs``: the
    optional inputs' entries follow the observation's."""
    p = params or GraspParams()
    ff = Feedforward(p)
    names = ff.state_names
    force_tol, angle_tol = 0.01, 1e-3

    # a deviation of the plant's state: the one at which the LQR's law commands 1 V, so that a unit of
    # every state input weighs alike in the loop (a unit of 0.016 A, the current of the fastest steady
    # motion, let the network's gain on the currents reach 30× the LQR's and the loop go unstable)
    K = LQRIntegral(p).K[:, : len(names)]

    def one_volt(state: str) -> float:
        return float(1.0 / np.abs(K[:, names.index(state)]).max())

    why_dev = "the deviation at which the LQR's state feedback commands 1 V"
    # the integrals: the one at which the LQR's integral action commands 1 V (its K_z, the same rule as the
    # deviations'); the previous voltage: 1 V, so that a unit of it weighs as a unit of the state inputs
    K_z = np.abs(LQRIntegral(p).K[:, len(names) :]).max(axis=0)
    why_int = "the integral at which the LQR's integral action commands 1 V"
    table = {
        "force_err": (force_tol, "the force tolerance (0.08 % of F_ref)"),
        "theta_ref": (REFERENCE_ANGLE_BOUND, "the references' largest |θ_ref|"),
        "angle_err": (angle_tol, "the angle tolerance"),
        "theta_ref_rate": (REFERENCE_RATE_BOUND, "the references' fastest rate"),
        "theta_ref_accel": (REFERENCE_ACCEL_BOUND, "the references' largest acceleration"),
        "theta_ref_dir": (1.0, "its range"),
    } | {name: (one_volt(channel), why_dev) for name, channel in DEVIATIONS.items()}
    one = "1 V: a unit weighs as a unit of a state input does (1 V through the LQR's law)"
    table |= {"V_1_prev": (1.0, one), "V_2_prev": (1.0, one)}
    table |= {"force_err_int": (float(1.0 / K_z[0]), why_int), "angle_err_int": (float(1.0 / K_z[1]), why_int)}
    return [InputScale(n, u, *table[n]) for n, u in student_labels(inputs)]


@dataclass(frozen=True)
class DistilSettings:
    """A distillation run (module docstring)."""

    hidden: tuple[int, ...] = (256, 256)
    """Widths of the MLP's hidden layers [units]."""
    activation: str = "tanh"
    """Hidden activation, "tanh" or "relu" (tanh: smooth, so the loop's linearisation is continuous)."""
    skip: bool = True
    """The linear law beside the MLP (module docstring); False: the MLP alone."""
    teacher_episodes: int = setting(16, "episodes", min=1, min_inclusive=True, max=10_000)
    """Round 0: the teacher's episodes, on training references 0 … n − 1 [episodes]."""
    rounds: int = setting(4, "rounds", min=0, min_inclusive=True, max=1000)
    """DAgger rounds after behaviour cloning [rounds]."""
    rollouts: int = setting(8, "episodes", min=1, min_inclusive=True, max=10_000)
    """Episodes of each DAgger round, on references not used before [episodes]."""
    beta0: float = setting(0.5, "–", min=0.0, min_inclusive=True, max=1.0, max_inclusive=True)
    """β₁, the teacher's share of the applied steps in round 1 [–]."""
    beta_decay: float = setting(0.5, "–", min=0.0, min_inclusive=True, max=1.0, max_inclusive=True)
    """β_r = β₁·decayʳ⁻¹ [–]."""
    steps: int = setting(3000, "control steps", min=10, min_inclusive=True, max=1_000_000)
    """Episode length [control steps of 1 ms]."""
    updates: int = setting(6000, "updates", min=1, min_inclusive=True, max=10_000_000)
    """Gradient steps of each round's training [updates]."""
    batch: int = setting(256, "samples", min=1, min_inclusive=True, max=1_000_000)
    """Minibatch size [samples]."""
    learning_rate: float = setting(1e-3, "–", min=0.0, max=1.0)
    """Adam's step size at the start of a round, cosine-decayed to 1 % by its end [–]."""
    lambda_T: float = setting(0.1, "–", min=0.0, min_inclusive=True, max=1e6)
    """λ_T, weight of the temporal smoothness term [–] (both terms are in V², as the action error)."""
    lambda_S: float = setting(0.1, "–", min=0.0, min_inclusive=True, max=1e6)
    """λ_S, weight of the spatial smoothness term [–]."""
    sigma_S: float = setting(0.05, "–", min=0.0, min_inclusive=True, max=10.0)
    """σ_S, the spatial term's perturbation in input scales [–]."""
    linear_init: str = "lqr"
    """Start of the linear law (with ``skip``): "lqr", the LQR's state feedback about the feedforward
    with the feedforward's rate term (:func:`lqr_linear_law`: a stable loop to start from), or "ridge",
    the least-squares fit of the round-0 labels on z."""
    linear_trainable: bool = False
    """Train the linear law too; False: it stays as it started (the LQR's), so the loop's gain at
    rest is the LQR's plus the MLP's, which ``lambda_J`` keeps small."""
    lambda_J: float = setting(10.0, "–", min=0.0, min_inclusive=True, max=1e6)
    """λ_J, weight of the MLP's gain term mean ‖MLP(z + σ_J·e) − MLP(z)‖²/σ_J² with e ~ N(0, I) on
    ``gain_entries`` [–]: where the teacher's data do not pin the gain down (it holds the errors near
    zero), the linear law's gain stands. 10: with 1 (and the currents' scale 0.016 A) the network's gain on
    the currents reached 30× the LQR's; with 10 on every state input the angle stayed at 0.8 % of stroke
    on the selection references."""
    gain_entries: tuple[str, ...] = ("omega_m1_dev", "omega_m2_dev", "I_1_dev", "I_2_dev")
    """The inputs the λ_J term perturbs: by default the fast ones, the motors' speeds and currents (a
    current is nearly the previous voltage over R: the gain a copycat learns, and the one that made
    the loop unstable); the jaw's and the tendons' are left to the data."""
    sigma_J: float = setting(0.1, "–", min=0.0, max=10.0)
    """σ_J, the gain term's perturbation in input scales [–]."""
    lambda_rho: float = setting(10.0, "–", min=0.0, min_inclusive=True, max=1e9)
    """λ_ρ, weight of the loop's stability term λ_ρ·Σ_θ max(0, ρ(A_cl(θ)) − ρ_max)² [–], with A_cl = A_d +
    B_d·(∂π/∂o)·O the linearised closed loop at the rest holding F_ref at θ (A_d, B_d the control step's
    exact linear part, O the observation's slopes in the state): differentiable through the network's
    Jacobian, so the gains the teacher's data ask for are kept only as far as the loop stays stable.
    Chosen on the selection references: without it (λ_ρ = 0) the rounds tracked to 0.018 % of stroke
    with ρ ≈ 1.9; with 100 and ρ_max 0.95 the angle stayed above 0.3 %; 10 and 0.999 are the default."""
    rho_max: float = setting(0.999, "–", min=0.0, max=1.0)
    """ρ_max, the spectral radius the stability term allows [–]."""
    stability_thetas: tuple[float, ...] = (-0.3, 0.0, 0.3)
    """Jaw angles of the stability term's rests [rad]."""
    stability_every: int = setting(5, "updates", min=1, min_inclusive=True, max=1_000_000)
    """The stability term is evaluated (and weighted by this) every so many updates [updates]."""
    ridge: float = setting(1e-6, "–", min=0.0, min_inclusive=True, max=1e6)
    """Ridge weight of the linear law's least-squares start, per sample [V² per unit of z²]."""
    selection_seeds: tuple[int, ...] = SELECTION_SEEDS
    """References of the kept round's choice [seeds]."""
    selection_steps: int = setting(3000, "control steps", min=100, min_inclusive=True, max=1_000_000)
    """Length of the selection episodes [control steps]."""
    operating_points: int = setting(5, "points", min=0, min_inclusive=True, max=100)
    """Points of the closed-loop linearisation at each selection (θ_ref of reference 900 over 3 s) [points]."""
    teacher: dict[str, Any] = field(default_factory=dict, hash=False)
    """Settings of the teacher (``QPMPCSettings`` fields); empty: its defaults."""
    model: dict[str, float] = field(default_factory=dict, hash=False)
    """``GraspParams`` fields of the model the student learns on: the teacher's design, the plant of its
    episodes and the student's input scales (e.g. an instrument's calibration, ``grasp calibrate``'s
    params.toml); empty: the paper's parameters."""
    seed: int = setting(0, "–", min=0, min_inclusive=True)
    """Seed of the network's initialisation, the minibatches and the mixture's draws [–]."""
    inputs: tuple[str, ...] = ()
    """Optional inputs after the observation, states of the controller (:mod:`learning.distil_inputs`):
    "previous_action", the voltages applied at the previous step [V, 2 entries; at the start the
    starting equilibrium's holding voltages], and "error_integrals", the integrals of the force and angle
    errors [N·s, rad·s; zero at the start, frozen on a step whose voltage saturated]. Measured against
    the memoryless input ((), the default) on the selection references (docs/results/learning.md,
    "Optional inputs, measured"): each made the kept round worse on every figure (the previous action
    by the copycat shortcut: the teacher's voltage is nearly its last one)."""

    def __post_init__(self) -> None:
        validate(self)
        object.__setattr__(self, "inputs", check_inputs(self.inputs))
        unknown = set(self.gain_entries) - {n for n, _ in student_labels(self.inputs)}
        if unknown:
            raise SettingError(f"DistilSettings.gain_entries: {sorted(unknown)} are not entries of the observation")
        if self.linear_init not in ("lqr", "ridge"):
            raise SettingError(f"DistilSettings.linear_init must be 'lqr' or 'ridge', got {self.linear_init!r}")
        if self.activation not in ("tanh", "relu"):
            raise SettingError(f"DistilSettings.activation must be 'tanh' or 'relu', got {self.activation!r}")
        QPMPCSettings(**self.teacher)  # a bad teacher setting is refused here, naming its unit
        try:
            GraspParams(**self.model)
        except (ValueError, TypeError) as exc:
            raise SettingError(f"DistilSettings.model: {exc}") from None

    @property
    def params(self) -> GraspParams:
        """The model's parameters (:attr:`model` over the paper's)."""
        return GraspParams(**self.model)

    def record(self) -> dict[str, Any]:
        return asdict(self) | {
            "hidden": list(self.hidden),
            "selection_seeds": list(self.selection_seeds),
            "gain_entries": list(self.gain_entries),
            "stability_thetas": list(self.stability_thetas),
            "inputs": list(self.inputs),
        }

    def beta(self, r: int) -> float:
        """The teacher's share of round r's applied steps [–] (round 0: the teacher alone)."""
        return 1.0 if r == 0 else self.beta0 * self.beta_decay ** (r - 1)

    def seeds(self, r: int) -> list[int]:
        """Round r's training references: 0 … teacher_episodes − 1, then rollouts new ones a round."""
        if r == 0:
            return list(range(self.teacher_episodes))
        start = self.teacher_episodes + (r - 1) * self.rollouts
        return list(range(start, start + self.rollouts))


# --- data: the teacher's labels along an episode ---------------------------------------------
def _episode(job: tuple[dict[str, Any], int, float, str | None, int]) -> dict[str, Any]:
    """One labelled episode: (settings record, reference seed, β, policy folder or None, mixture seed)."""
    from grasp_twin.oracle.harness import Mixture, run_closed_loop

    from .policy import PolicyController, PolicySettings

    record, seed, beta, policy, mix_seed = job
    params = GraspParams(**record.get("model", {}))
    teacher = worker_teacher(params, QPMPCSettings(**record["teacher"]))
    ref = reference_from_seed(seed)
    if policy is None:  # behaviour cloning: the teacher alone, its applied voltages the labels
        res = run_closed_loop(teacher, ref, record["steps"], params)
        X, labels = res.episode.X[:-1], res.episode.U
    else:
        mix = Mixture(teacher, PolicyController(params, PolicySettings(policy)), beta=beta, seed=mix_seed)
        res = run_closed_loop(mix, ref, record["steps"], params)
        X, labels = res.episode.X[: len(mix.teacher_U)], np.array(mix.teacher_U).reshape(-1, 2)
    n = min(len(X), len(labels))
    obs = observations(params, X[:n], seed)
    if record.get("inputs"):
        # the controller's states along the episode: its errors and the voltages applied (the teacher's or
        # the mixture's), the labels those of the plant's states X
        names = [m for m, _ in observation_labels(VARIANT)]
        errors = obs[:, [names.index(e) for e in ERRORS]]
        extra = along(errors, res.episode.U[:n], start_voltage(params, ref), record["inputs"], params.V_max)
        obs = np.hstack([obs, extra.astype(np.float32)])
    return {
        "obs": obs,
        "labels": labels[:n],
        "states": X[:n],
        "survived": res.episode.survived,
    }


def observations(params: GraspParams, X: np.ndarray, seed: int, k0: int = 0) -> np.ndarray:
    """The "tracking" observations of the states X (n, nx) at control steps k0 … on the reference of ``seed``."""
    sensors, ref, mask, ff = (
        IdealSensors(GraspModel(params)),
        reference_from_seed(seed),
        observation_mask(VARIANT),
        Feedforward(params),
    )
    return np.stack([observe(sensors.measure(x), k0 + i, ref, params.F_ref, mask, ff)[0] for i, x in enumerate(X)])


def gather(
    settings: DistilSettings,
    r: int,
    policy: Path | None,
    workers: int | None,
    ray_address: str | None,
    progress: Callable[[], None] | None = None,
) -> dict[str, np.ndarray]:
    """Round r's labelled episodes, as arrays: obs (n, the student's inputs), labels (n, 2) [V], the
    visited plant states (n, nx) [SI units] (for relabelling with another teacher), the episode's
    reference seed (n,), the control step k (n,), and whether each episode held its grasp (episodes,)."""
    seeds = settings.seeds(r)
    jobs = [
        (settings.record(), s, settings.beta(r), None if policy is None else str(policy), settings.seed * 100_003 + s)
        for s in seeds
    ]
    # kept: the workers keep their teacher (its QP built once) from round to round
    eps = parallel_map(_episode, jobs, workers=workers, ray_address=ray_address, progress=progress, keep=True)
    obs = np.concatenate([e["obs"] for e in eps])
    labels = np.concatenate([e["labels"] for e in eps]).astype(np.float64)
    states = np.concatenate([e["states"] for e in eps])
    episode = np.concatenate([np.full(len(e["obs"]), s) for s, e in zip(seeds, eps)])
    k = np.concatenate([np.arange(len(e["obs"])) for e in eps])
    return {
        "obs": obs,
        "labels": labels,
        "states": states,
        "episode": episode,
        "k": k,
        "survived": np.array([e["survived"] for e in eps]),
    }


# --- the network and its training -------------------------------------------------------------
def architecture(settings: DistilSettings) -> Architecture:
    return Architecture(
        inputs=len(student_labels(settings.inputs)),
        hidden=tuple(settings.hidden),
        outputs=2,
        activation=settings.activation,  # type: ignore[arg-type]
        output="clip",
        skip=settings.skip,
    )


def new_network(settings: DistilSettings, params: GraspParams, data: dict[str, np.ndarray]):
    """The round-0 network: scales set, the linear law (``linear_init``: the LQR's, or the ridge fit of
    the labels on z), the MLP's output layer scaled down so that the network starts as that law."""
    import torch

    from .weights import network

    torch.manual_seed(settings.seed)
    net = network(architecture(settings))
    fresh = fresh_init(net)
    scales = np.array([s.scale for s in input_scales(params, settings.inputs)])
    with torch.no_grad():
        fresh.std.copy_(torch.as_tensor(scales, dtype=torch.float32))
        fresh.mean.zero_()
        fresh.low.fill_(-params.V_max)
        fresh.high.fill_(params.V_max)
        if settings.skip:
            if settings.linear_init == "lqr":
                W, b = lqr_linear_law(params, settings.inputs)
                W_z = W * scales[None, :]  # per unit of z = o / scale
            else:
                z = data["obs"].astype(np.float64) / scales
                Z = np.hstack([z, np.ones((len(z), 1))])
                reg = settings.ridge * len(z) * np.eye(Z.shape[1])
                reg[-1, -1] = 0.0  # the bias is not shrunk
                fit = np.linalg.solve(Z.T @ Z + reg, Z.T @ data["labels"])
                W_z, b = fit[:-1].T, fit[-1]
            fresh.skip.weight.copy_(torch.as_tensor(W_z, dtype=torch.float32))
            fresh.head.bias.copy_(torch.as_tensor(b, dtype=torch.float32))
            fresh.head.weight.mul_(0.01)
    return fresh


def lqr_linear_law(params: GraspParams, inputs: Sequence[str] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The LQR's state feedback (:class:`oracle.lqr.LQRIntegral`, its integrators left out) about the
    feedforward, as an affine law of the "tracking" observation o [physical units], u = W·o + b [V]:

        u = u_ff(θ_ref, θ̇_ref) − K_x·(x − x_ff(θ_ref, θ̇_ref)),   u_ff = u_0 + a_u·θ_ref + b_u·θ̇_ref + c_u·s

    exactly, since the observation holds x − x_ff (its deviations and angle error), θ_ref, θ̇_ref and s.
    With ``inputs``: the integrals' columns are the LQR's −K_z (its integral action, with the same
    conditional integration), the previous voltage's zero (the LQR reads none)."""
    lqr, ff = LQRIntegral(params), Feedforward(params)
    names = ff.state_names
    nx = len(names)
    K = lqr.K[:, :nx]
    x0, a, b, c = ff.affine()
    state_of = {"angle_err": "theta_g"} | DEVIATIONS
    reference = {"theta_ref": a[nx:], "theta_ref_rate": b[nx:], "theta_ref_dir": c[nx:]}  # the accel: none
    labels = [n for n, _ in student_labels(inputs)]
    integral = {n: i for i, (n, _) in enumerate(INPUTS["error_integrals"])}
    W = np.zeros((2, len(labels)))
    for j, name in enumerate(labels):
        if name in state_of:
            W[:, j] = -K[:, names.index(state_of[name])]
        elif name in reference:
            W[:, j] = reference[name]
        elif name in integral:
            W[:, j] = -lqr.K[:, nx + integral[name]]
    return W, x0[nx:].copy()


def loop_matrices(params: GraspParams, inputs: Sequence[str] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, O) of the loop whose linearisation is A_cl = A + B·(∂π/∂o)·O. Memoryless (``inputs`` ()):
    A_d, B_d, the control step's exact linear part (Coulomb excluded, as :mod:`oracle.stability` and the
    LQR take it), and the "tracking" observation's slopes in the state (each entry the row of its channel
    in the measurement matrix; the reference's entries none). With ``inputs``, the controller's states
    join the plant's, s = [x; u_{k−1}; z] (those present, :mod:`learning.distil_inputs`): u_{k−1}⁺ = u,
    z⁺ = z + Δt·E·x (E the errors' rows of the observation's slopes; unsaturated, integration running),
    and each reads itself into the student's input::

        A = [A_d 0 0; 0 0 0; Δt·E 0 I],   B = [B_d; I; 0],   O = [O_x 0 0; 0 I 0; 0 0 I]."""
    from grasp_twin.oracle.linear import control_step_matrices

    A_d, B_d = control_step_matrices(params)
    O_x = observation_matrix(GraspModel(params), VARIANT)
    inputs = check_inputs(inputs)
    if not inputs:
        return A_d, B_d, O_x
    nx, nu = B_d.shape
    names = [n for n, _ in observation_labels(VARIANT)]
    E = O_x[[names.index(e) for e in ERRORS]]
    n_c = 2 * len(inputs)  # two entries each
    A = np.zeros((nx + n_c, nx + n_c))
    B = np.zeros((nx + n_c, nu))
    A[:nx, :nx], B[:nx] = A_d, B_d
    at = nx
    for name in inputs:
        if name == "previous_action":
            B[at : at + 2] = np.eye(2)
        else:
            A[at : at + 2, :nx] = T_CONTROL * E
            A[at : at + 2, at : at + 2] = np.eye(2)
        at += 2
    O = np.zeros((len(names) + n_c, nx + n_c))
    O[: len(names), :nx] = O_x
    O[len(names) :, nx:] = np.eye(n_c)
    return A, B, O


def rest_observations(
    thetas: Sequence[float], inputs: Sequence[str] = (), params: GraspParams | None = None
) -> np.ndarray:
    """The student's input at the rest holding F_ref with the reference held at each θ [rad]: every entry
    of the "tracking" observation zero but θ_ref (the rest is the steady motion at zero rate); the
    previous voltage the rest's holding one (the feedforward's), the integrals zero (the training's
    stability term moves them to where the network holds that voltage, the loop's rest)."""
    names = [n for n, _ in student_labels(inputs)]
    o = np.zeros((len(thetas), len(names)), dtype=np.float32)
    o[:, names.index("theta_ref")] = thetas
    if "previous_action" in inputs:
        ff = Feedforward(params or GraspParams())
        for i, th in enumerate(thetas):
            o[i, [names.index("V_1_prev"), names.index("V_2_prev")]] = ff.at(float(th), 0.0)[1]
    return o


def train_round(net, data: dict[str, np.ndarray], settings: DistilSettings, r: int) -> dict[str, float]:
    """``settings.updates`` Adam steps of the module docstring's loss on ``data`` (all rounds so far); the
    minibatches and the spatial noise from a generator seeded by (seed, r): a round is reproducible."""
    import torch

    gen = torch.Generator().manual_seed(settings.seed * 1_000 + r)
    obs = torch.as_tensor(data["obs"], dtype=torch.float32)
    lab = torch.as_tensor(data["labels"], dtype=torch.float32)
    succ = torch.as_tensor(successor(data["episode"], data["k"]))
    for p in net.parameters():
        p.requires_grad_(True)
    if getattr(net, "skip", None) is not None and not settings.linear_trainable:
        net.skip.weight.requires_grad_(False)
    net.train()
    trained = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(trained, lr=settings.learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, settings.updates, eta_min=0.01 * settings.learning_rate)
    state_entries = torch.as_tensor(
        [n in settings.gain_entries for n, _ in student_labels(settings.inputs)], dtype=torch.float32
    )

    has_skip = getattr(net, "skip", None) is not None

    def forward(o):
        """The MLP's part and the clipped voltages of a batch (the network's own equations, output "clip")."""
        z = (o - net.mean) / net.std
        m = net.head(net.encoder(z))
        return m, torch.clamp(m + net.skip(z) if has_skip else m, net.low, net.high)

    params = settings.params
    A, B, O = (torch.as_tensor(m, dtype=torch.float64) for m in loop_matrices(params, settings.inputs))
    rests = torch.as_tensor(rest_observations(settings.stability_thetas, settings.inputs, params))
    # with the integrals the loop rests where the network holds the holding voltage, which sets their value
    # there (of the order of their scale): the term follows that rest as the weights move
    holding = torch.as_tensor(
        np.array([Feedforward(params).at(float(t), 0.0)[1] for t in settings.stability_thetas]),
        dtype=torch.float32,
    )
    z_at = slice(rests.shape[1] - 2, rests.shape[1]) if "error_integrals" in settings.inputs else None

    def settle(i: int) -> None:
        """Newton steps on the rest's integrals z: π(o_rest, z) = the holding voltage (no gradient; kept
        from the previous evaluation; back to z = 0 where the network cannot hold it)."""
        assert z_at is not None
        o = rests[i].clone()
        for _ in range(4):
            with torch.no_grad():
                r = forward(o[None])[1][0] - holding[i]
            if float(r.abs().max()) < 1e-6:
                break
            Jz = torch.autograd.functional.jacobian(lambda v: forward(v[None])[1][0], o)[:, z_at].detach()
            try:
                o[z_at] = o[z_at] - torch.linalg.solve(Jz.double(), r.double()).float()
            except RuntimeError:  # singular: the network saturated there
                o[z_at] = 0.0
                break
        if not bool(torch.isfinite(o).all()) or bool((o[z_at].abs() > 100 * net.std[z_at]).any()):
            o[z_at] = 0.0
        rests[i] = o.detach()

    def radius() -> torch.Tensor:
        """The stability term: Σ_θ max(0, ρ(A + B·J(θ)·O) − ρ_max)² (J = ∂u/∂o at the rest, autograd)."""
        total = torch.zeros((), dtype=torch.float64)
        for i in range(len(rests)):
            if z_at is not None:
                settle(i)
            o_rest = rests[i]
            J = torch.autograd.functional.jacobian(lambda o: forward(o[None])[1][0], o_rest, create_graph=True)
            A_cl = A + B @ J.to(torch.float64) @ O
            rho = torch.linalg.eigvals(A_cl).abs().max()
            total = total + torch.relu(rho - settings.rho_max) ** 2
        return total

    scale = net.std.detach()
    sums = {"action": 0.0, "temporal": 0.0, "spatial": 0.0, "gain": 0.0, "stability": 0.0}
    tail = max(1, settings.updates // 10)  # the figures of the round's last tenth
    t0 = time.perf_counter()
    for step in range(settings.updates):
        idx = torch.randint(len(obs), (min(settings.batch, len(obs)),), generator=gen)
        o = obs[idx]
        n = len(o)
        # one pass over the stacked inputs of the terms that weigh: the sample, its successor, its spatial
        # and its gain perturbation (the last on ``gain_entries`` only); the draws are made for all, so
        # a weight set to 0 changes no other term's noise
        noise = torch.randn(o.shape, generator=gen) * settings.sigma_S * scale
        e = torch.randn(o.shape, generator=gen) * state_entries
        parts = {"action": o}
        if settings.lambda_T > 0:
            parts["temporal"] = obs[succ[idx]]
        if settings.lambda_S > 0:
            parts["spatial"] = o + noise
        if settings.lambda_J > 0:
            parts["gain"] = o + settings.sigma_J * e * scale
        m_all, u_all = forward(torch.cat(list(parts.values())))
        at = {name: slice(i * n, (i + 1) * n) for i, name in enumerate(parts)}
        u = u_all[at["action"]]
        action = ((u - lab[idx]) ** 2).sum(1).mean()
        zero = torch.zeros(())
        temporal = ((u - u_all[at["temporal"]]) ** 2).sum(1).mean() if "temporal" in at else zero
        spatial = ((u - u_all[at["spatial"]]) ** 2).sum(1).mean() if "spatial" in at else zero
        gain = (
            ((m_all[at["gain"]] - m_all[at["action"]]) ** 2).sum(1).mean() / settings.sigma_J**2
            if "gain" in at
            else zero
        )
        loss = action + settings.lambda_T * temporal + settings.lambda_S * spatial + settings.lambda_J * gain
        stability = torch.zeros(())
        if settings.lambda_rho > 0 and step % settings.stability_every == 0:
            stability = radius()
            loss = loss + settings.lambda_rho * settings.stability_every * stability.to(loss.dtype)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step >= settings.updates - tail:
            sums["action"] += float(action.detach()) / tail
            sums["temporal"] += float(temporal.detach()) / tail
            sums["spatial"] += float(spatial.detach()) / tail
            sums["gain"] += float(gain.detach()) / tail
            sums["stability"] += float(stability.detach()) / max(1, tail // settings.stability_every)
    seconds = time.perf_counter() - t0
    for p in net.parameters():
        p.requires_grad_(False)
    net.eval()
    return {
        "action_mse_V2": sums["action"],
        "temporal_V2": sums["temporal"],
        "spatial_V2": sums["spatial"],
        "mlp_gain_V2": sums["gain"],
        "stability_term": sums["stability"],
        "updates_per_s": settings.updates / seconds if seconds > 0 else float("nan"),
        "samples": len(obs),
    }


# --- a round's policy folder, its selection ----------------------------------------------------
def save_policy(folder: Path, net, settings: DistilSettings, params: GraspParams, extra: dict[str, Any]) -> Path:
    """``folder`` as a policy (``card.json`` and ``policy.safetensors``), atomically, the card last."""
    import hashlib

    from .weights import save_weights

    folder.mkdir(parents=True, exist_ok=True)
    path = save_weights(folder, net)
    arch = architecture(settings)
    card = (
        {
            "stage": KIND,
            "observation": VARIANT,
            "env": {"id": ENV_V2},
            "action": "volts [V_1, V_2], saturated at ±V_max",
            "architecture": arch.record(),
            "observation_size": arch.inputs,
            "parameters": sum(int(p.numel()) for p in net.parameters()),
            "input_scales": [asdict(s) for s in input_scales(params, settings.inputs)],
            "teacher": {"controller": "mpc-qp", "settings": settings.teacher},
            "digests": {WEIGHTS: hashlib.sha256(path.read_bytes()).hexdigest()},
        }
        | ({"controller_inputs": list(settings.inputs)} if settings.inputs else {})
        | extra
    )
    write_json_atomic(folder / "card.json", card)
    return folder


def select(policy: Path, settings: DistilSettings, workers: int | None, ray_address: str | None) -> dict[str, Any]:
    """The policy's figures on the selection references and its closed loop's spectral radius at
    ``operating_points`` rests (the reference of seed 900 over 3 s)."""
    from grasp_twin.oracle.evaluate import evaluate
    from grasp_twin.oracle.registry import ControllerSpec
    from grasp_twin.oracle.stability import NoRestPoint, analyze, operating_points

    from .policy import PolicyController, PolicySettings

    spec = ControllerSpec("policy", {"path": str(policy)})
    ev = evaluate(
        spec,
        list(settings.selection_seeds),
        settings.selection_steps,
        settings.params,
        workers=workers,
        ray_address=ray_address,
    )
    radii: list[float | None] = []
    if settings.operating_points:
        ctrl = PolicyController(settings.params, PolicySettings(str(policy)))
        for theta in operating_points(settings.selection_seeds[0], settings.operating_points):
            try:
                radii.append(analyze(ctrl, [theta], Plant(settings.params), settings.params)[0].spectral_radius)
            except NoRestPoint:
                radii.append(None)  # no rest within V_max: as unstable as it gets
    return {"table": ev["table"], "spectral_radius": radii}


def score(sel: dict[str, Any]) -> tuple[int, float]:
    """Order of selection (lower is better): a loop unstable at a point or a lost grasp first rules a
    round out; then the sum of the mean force and angle errors and the mean |ΔV| in units of the
    distilled policy's goals (0.005 % of F_ref, 0.02 % of stroke, 0.1 V a step)."""
    t = sel["table"]
    radii = sel["spectral_radius"]
    bad = int(t["survived"]["count"] < t["survived"]["of"]) + int(any(r is None or r >= 1.0 for r in radii))
    value = t["force_err_mean_pct"]["mean"] / 0.005 + t["angle_err_pct"]["mean"] / 0.02 + t["dv_mean_V"]["mean"] / 0.1
    return bad, float(value)


# --- the run --------------------------------------------------------------------------------
def train_distil(
    settings: DistilSettings,
    out: str | Path,
    workers: int | None = None,
    ray_address: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the distillation into ``out`` (:func:`learning.rounds.run_rounds`); returns the curve
    and the kept round."""
    out = Path(out)
    record = {"kind": KIND, "format": 1, "settings": settings.record()}
    check_record(out, record, resuming=(out / "run.json").exists())  # writes run.json, or refuses other settings
    params = settings.params
    rounds = Rounds(
        count=settings.rounds + 1,
        gather=lambda r, prev: gather(settings, r, prev, workers, ray_address),
        new_network=lambda agg: new_network(settings, params, agg),
        train=lambda net, agg, r: train_round(net, agg, settings, r),
        save=lambda folder, net, r: save_policy(folder, net, settings, params, {"round": r}),
        select=lambda folder: select(folder, settings, workers, ray_address),
        score=score,
        beta=settings.beta,
        episodes=lambda r: len(settings.seeds(r)),
        line=_line,
    )
    return run_rounds(out, rounds, log or (lambda _line: None))


def _line(e: dict[str, Any]) -> str:
    t = e["selection"]["table"]
    radii = [r for r in e["selection"]["spectral_radius"] if r is not None]
    return (
        f"round {e['round']} (β {e['beta']:.3g}, {e['labels_total']} labels): force "
        f"{t['force_err_mean_pct']['mean']:.4g} % mean, {t['force_err_max_N']['worst']:.4g} N max; angle "
        f"{t['angle_err_pct']['mean']:.4g} %; |ΔV| {t['dv_mean_V']['mean']:.3g} V; held "
        f"{t['survived']['count']}/{t['survived']['of']}; ρ max {max(radii) if radii else float('nan'):.4g}; "
        f"fit {e['fit']['action_mse_V2']:.3g} V²"
    )


__all__ = [
    "KIND",
    "SELECTION_SEEDS",
    "DistilSettings",
    "InputScale",
    "input_scales",
    "observations",
    "score",
    "train_distil",
    "trainable_copy",
]
