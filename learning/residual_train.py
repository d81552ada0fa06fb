"""Training a residual policy online with stable-baselines3's TD3, resumable.

The learner is :class:`learning.residual.ResidualEnv` on the realistic randomised plants
(``GraspForce-v1``'s reward, a new plant drawn per episode) behind a fixed
standardisation of its observation; SB3's TD3 actor ends in tanh, so its output is the
normalised correction a ∈ [−1, 1]² (one entry for the force target) directly. Its last Linear layer (and the target
actor's) is zeroed before the first step, so the run starts AT the base controller: the
first evaluation is the LQR's (or PID's) own.

Standardisation: the mean and standard deviation of each observation entry over
``stats_steps`` control steps of the base controller alone (zero correction) on the
references :data:`STATS_SEEDS`, std floored at 10⁻⁶·(1 + |mean|) for an entry that does
not move; fixed for the run and written into the exported network (``mean``/``std``).

Discount: γ = exp(−Δt/τ_γ) per agent step Δt = r·1 ms (:func:`model.task.env.discount`).

The loop is the one online trainer (:func:`learning.trainer.train_online` on the SB3 backend,
:mod:`learning.backends.sb3`: exploration from the run's own generator, one SB3 ``TD3.train``
update per agent step after ``warmup`` once the buffer holds a batch, its rates through the
documented subclass :func:`learning.backends.sb3.split_rate_td3` where the actor's differs,
evaluation on :data:`learning.trainer.SELECTION_SEEDS` every ``eval_every`` steps — the live
actor as a :class:`learning.residual_controller.ResidualController` in the one evaluation rollout,
:func:`evaluate_residual` — the best kept by survival then return), with the backend's
checkpoint format: after each episode the policy, optimisers, update count, the transitions,
the random states and the run's state go to ``checkpoint.pt`` atomically; rerunning the same
command resumes from it, and other settings are refused (``run.json``). The best and the last networks are written as
residual folders ``best/`` and ``last/`` (``policy.pt`` + ``card.json``) that
``--controller residual:RUN/best`` runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.realism.randomize import MAX_SPREAD_SCALE
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import setting, validate
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.task.env import discount
from grasp_twin.model.task.start import START_SPREAD_MAX
from grasp_twin.model.task.wrappers import StandardisedObservation

from .residual import ResidualConfig, ResidualEnv, make_residual_env, residual_network, save_residual
from .runs import check_record
from .trainer import SELECTION_SEEDS, Rates, Schedule, new_state, rates_per_s, resumed_state, train_online

STATS_SEEDS = (800, 801)
"""References of the base-only rollouts that fix the standardisation (held out from training and selection)."""


@dataclass(frozen=True)
class ResidualTrainSettings(ResidualConfig):
    """The residual (:class:`learning.residual.ResidualConfig`: base controller, ΔV_max, action
    repeat, what it observes) and how it is trained."""

    plant_preset: str = "realistic"
    """Nominal plant (``model.realism.presets``): the base controller's and the estimator's model."""
    plant_spread: float = setting(0.25, "–", min=0.0, min_inclusive=True, max=MAX_SPREAD_SCALE)
    """Randomised plants around the preset, this many times each parameter's stated uncertainty [–]; 0.25 is
    the goal setting of docs/results/sensorless.md (at 1 the LQR and PID on the EKF lose the grasp within ~25 ms)."""
    start_spread: float = setting(0.0, "–", min=0.0, min_inclusive=True, max=START_SPREAD_MAX)
    """s: each episode starts holding F_ref·(1 + ε), ε ~ U(−s, s) (``EnvConfig.start_spread``) [–]; 0: F_ref
    exactly, which a residual with a window can learn to hold (``model.task.start``)."""
    sensors: Literal["realistic", "ideal"] = "realistic"
    """Sensor preset, proximal channels only."""
    calibrate: bool = False
    """Whether each episode's instrument is calibrated on the bench first and the base and the estimator
    designed on the fit (``ResidualEnv(calibrate=True)``): the residual of ``grasp evaluate --calibrate``."""
    estimator: EstimatorSpec = EstimatorSpec("ekf")
    """The estimator the base controller and the observation's x̂ run on (``--estimator``), built for the
    nominal plant; the residual is run on it alone (``ResidualController.check_estimator``)."""
    lambda_force: float = setting(0.005, "1/N", min=0.0, min_inclusive=True)
    """λ_F, the force weight of the reward (``EnvConfig.lambda_F``; λ_θ stays 1/rad) [1/N]. At the env's
    0.005 /N the PID's mean force error (≈ 0.65 N) weighs a tenth of its angle error (≈ 0.037 rad): a
    force-setpoint residual trained on it lowered the angle error and not the force's."""
    lambda_dv: float = setting(0.0, "1/V", min=0.0, min_inclusive=True, max=1.0)
    """λ_ΔV, the weight of the applied voltages' change Σ_i |V_i,j − V_i,j−1| in the reward
    (``EnvConfig.lambda_dV``) [1/V]; 0: none, the reward of the runs before it. A residual trained without
    it may hold its errors by dithering (a force correction of 0.5 N that moved the voltages 7 V a step)."""
    steps: int = setting(100_000, "agent steps", min=1, min_inclusive=True)
    """Agent steps of the whole run (r control steps each) [–]."""
    batch_size: int = setting(256, "transitions", min=1, min_inclusive=True)
    """Transitions per update [–]."""
    learning_rate: float = setting(3e-4, "–", min=0.0, max=0.1)
    """Actor and critic learning rate (Adam), at most 0.1 (beyond, the weights turn NaN) [–]."""
    actor_learning_rate: float | None = setting(None, "–", min=0.0, max=0.1)
    """The actor's own learning rate (Adam); None: ``learning_rate``. Adam moves every last-layer weight by
    about the rate per update, in one direction while ∂Q/∂a keeps its sign, so with 128 units at 3e-4 a
    one-entry correction ran into its tanh bound within ~10³ updates and stayed there (the force target) [–]."""
    critic_warmup: int = setting(0, "agent steps", min=0, min_inclusive=True)
    """Updates after ``warmup`` in which only the critics learn (the actor's rate 0): the actor then follows
    a critic fitted to the base controller's data, not a random one [–]."""
    horizon: float = setting(0.1, "s", min=0.0)
    """τ_γ, the discount horizon: γ = exp(−r·1 ms/τ_γ) per agent step [s]."""
    exploration_std: float = setting(0.1, "normalised action", min=0.0, min_inclusive=True)
    """Gaussian exploration on a ∈ [−1, 1] (σ·ΔV_max volts, or σ·ΔF_max newtons) [–]."""
    target_noise: float = setting(0.2, "normalised action", min=0.0, min_inclusive=True)
    """Target-policy smoothing σ [–]."""
    target_clip: float = setting(0.5, "normalised action", min=0.0, min_inclusive=True)
    """Clip of the target smoothing noise [–]."""
    hidden: int = setting(128, "units", min=1, min_inclusive=True)
    """Width of each hidden layer of the actor and the critics [–]."""
    layers: int = setting(2, "layers", min=1, min_inclusive=True, max=8)
    """Hidden layers of the actor and the critics [–]."""
    episode_steps: int = setting(3000, "control steps", min=1, min_inclusive=True)
    """Length of a training episode [control steps]; a multiple of ``action_repeat``."""
    warmup: int = setting(1000, "agent steps", min=0, min_inclusive=True)
    """Agent steps before the updates start [–]."""
    eval_every: int = setting(10_000, "agent steps", min=1, min_inclusive=True)
    """Agent steps between evaluations on the selection references [–]."""
    eval_steps: int = setting(1000, "control steps", min=1, min_inclusive=True)
    """Length of an evaluation episode [control steps]; a multiple of ``action_repeat``."""
    stats_steps: int = setting(1000, "control steps", min=1, min_inclusive=True)
    """Length of each base-only rollout that fixes the standardisation [control steps]."""
    seed: int = setting(0, "–", min=0, min_inclusive=True)
    """Seed of the run's generators."""

    def __post_init__(self) -> None:
        validate(self)
        from grasp_twin.model.realism.presets import preset
        from grasp_twin.model.settings import SettingError

        preset(self.plant_preset)
        _ = self.residual  # the residual's own checks (the setpoints target needs the PID), before any work
        if not isinstance(self.estimator, EstimatorSpec) or self.estimator.name == "measured":
            raise SettingError(
                f"ResidualTrainSettings.estimator must be an EstimatorSpec that estimates from the "
                f"proximal sensors (ekf or ekf-adaptive), got {self.estimator!r}"
            )
        for name in ("episode_steps", "eval_steps", "stats_steps"):
            if getattr(self, name) % self.action_repeat:
                raise SettingError(
                    f"ResidualTrainSettings.{name} ({getattr(self, name)} control steps) must be a "
                    f"multiple of action_repeat ({self.action_repeat} control steps)"
                )

    @property
    def residual(self) -> ResidualConfig:
        return ResidualConfig(**{f.name: getattr(self, f.name) for f in fields(ResidualConfig)})

    def env(self, max_steps: int) -> ResidualEnv:
        return make_residual_env(
            self.residual,
            self.estimator,
            plant_preset=self.plant_preset,
            plant_spread=self.plant_spread,
            sensors=SensorSpec(self.sensors, "proximal"),
            max_steps=max_steps,
            start_spread=self.start_spread,
            calibrate=self.calibrate,
            **({} if self.lambda_force == 0.005 else {"lambda_F": self.lambda_force}),
            **({"lambda_dV": self.lambda_dv} if self.lambda_dv else {}),
        )

    def record(self) -> dict[str, Any]:
        """The settings as plain data (run.json, the card): without the force target's fields for a voltage
        residual and without the estimator when it is the EKF's default, the record of a run from before them."""
        out = asdict(self)
        if self.target == "voltage":
            for name in ("target", "delta_f_max"):
                out.pop(name)
        if self.target != "setpoints":
            out.pop("delta_theta_max")
        if self.estimator == EstimatorSpec("ekf"):
            out.pop("estimator")
        for name, default in (
            ("actor_learning_rate", None),
            ("critic_warmup", 0),
            ("lambda_force", 0.005),
            ("lambda_dv", 0.0),
            ("calibrate", False),
            ("start_spread", 0.0),
        ):
            if out[name] == default:
                out.pop(name)
        return out


def observation_stats(env: ResidualEnv, seeds, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and floored std of each observation entry over base-only rollouts (see the module docstring)."""
    rows = []
    for s in seeds:
        obs, _ = env.reset(seed=s, options={"reference": reference_from_seed(s)})
        rows.append(obs)
        for _ in range(steps // env.config.action_repeat):
            obs, _, term, trunc, _ = env.step(np.zeros(env.config.action_size, np.float32))
            rows.append(obs)
            if term or trunc:
                break
    o = np.asarray(rows, np.float64)
    mean, std = o.mean(axis=0), o.std(axis=0)
    return mean, np.maximum(std, 1e-6 * (1.0 + np.abs(mean)))


def _greedy(model, norm: StandardisedObservation) -> Callable[[np.ndarray], np.ndarray]:
    import torch

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return model.policy.actor(torch.from_numpy(norm.observation(obs)[None])).numpy()[0]

    return act


def evaluate_residual(env: ResidualEnv, act: Callable[[np.ndarray], np.ndarray], seeds, steps: int) -> dict[str, Any]:
    """Greedy episodes on the references ``seeds``: mean return, survival. ``act`` is the correction of
    one observation of ``env`` (a ∈ [−1, 1]^n); it runs as :class:`learning.residual_controller.ResidualController`
    in the one evaluation rollout (:func:`oracle.harness.run_closed_loop`) on ``env``'s draws for each
    seed (its plant, sensor seed, estimator and design, calibrated where the env calibrates) from the rest
    holding F_ref exactly, scored with the env's
    return (:func:`oracle.rollout.episode_return`; its ΔV term from that rest's holding voltages)."""
    from grasp_twin.model.realism.plant import Plant
    from grasp_twin.model.realism.sensors import IdealSensors
    from grasp_twin.model.symbolic.equilibrium import equilibrium
    from grasp_twin.oracle.harness import run_closed_loop
    from grasp_twin.oracle.rollout import episode_return

    from .residual_controller import ResidualController

    g = env.env
    returns, alive = [], []
    for s in seeds:
        ref = reference_from_seed(s)
        env.reset(seed=s, options={"reference": ref})  # the episode's plant, sensor seed and design: the env's
        cfg, p = g.config, g.plant_params
        ctl = ResidualController.of_policy(env.design, act, env.config, cfg.observation)
        ep = run_closed_loop(
            ctl,
            ref,
            steps,
            plant=Plant(p, g.options),
            sensors=cfg.sensors,
            estimator=env.estimator_spec,
            sensor_seed=g.sensor_seed or 0,
            force_band=cfg.force_band,
            jaw_limit=cfg.jaw_limit,
        ).episode
        # summed per agent step of the residual (r control steps), as the env sums its return
        scored = replace(cfg, action_repeat=env.config.action_repeat)
        u_start = equilibrium(p, theta_g=float(ref(0.0)), options=g.options).u if cfg.lambda_dV else None
        ret = episode_return(scored, IdealSensors(g.sim.model), ep.X, ref, p.F_ref, not ep.survived, ep.U, u_start)
        returns.append(ret[0])
        alive.append(ep.survived)
    return {"mean_return": float(np.mean(returns)), "all_survived": all(alive), "returns": returns}


def train_residual(
    settings: ResidualTrainSettings,
    out: Path,
    progress: Callable[[int], None] | None = None,
    stop_after_episodes: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) the run in ``out``; returns the steps, rates, evaluations and the best."""
    import torch
    from torch import nn

    from .backends.sb3 import import_sb3, load_checkpoint, sb3_learner, split_rate_td3

    torch.set_num_threads(1)
    s = settings
    out = Path(out)
    sb3 = import_sb3()
    from stable_baselines3.common.logger import Logger

    env = s.env(s.episode_steps)
    eval_env = s.env(s.eval_steps)
    mean, std = observation_stats(s.env(s.stats_steps), STATS_SEEDS, s.stats_steps)
    norm = StandardisedObservation(env, mean, std)
    gamma = discount(s.horizon, s.action_repeat * T_CONTROL)
    split = s.actor_learning_rate is not None or s.critic_warmup  # else SB3's one constant rate, as before these
    model = (split_rate_td3(sb3.TD3) if split else sb3.TD3)(
        "MlpPolicy",
        norm,
        learning_rate=s.learning_rate,
        buffer_size=s.steps + 1,
        learning_starts=s.warmup,
        batch_size=s.batch_size,
        tau=0.005,
        gamma=gamma,
        train_freq=1,
        gradient_steps=1,
        policy_delay=2,
        target_policy_noise=s.target_noise,
        target_noise_clip=s.target_clip,
        seed=s.seed,
        device="cpu",
        policy_kwargs={"net_arch": [s.hidden] * s.layers, "activation_fn": nn.ReLU},
    )
    model.set_logger(Logger(folder=None, output_formats=[]))
    if split:  # the actor's rate 0 through the critics' warm-up, then its own
        model.rates = Rates(s.learning_rate, s.actor_learning_rate, actor_hold_until=s.warmup + s.critic_warmup)
    with torch.no_grad():  # zero correction at the start: the base controller exactly
        last = model.policy.actor.mu[-2]
        last.weight.zero_()
        last.bias.zero_()
    model.policy.actor_target.load_state_dict(model.policy.actor.state_dict())
    ckpt = out / "checkpoint.pt"
    record = {
        "kind": "residual",
        "library": "sb3",
        "settings": s.record(),
        "gamma": gamma,
        "inputs": [list(lab) for lab in env.labels],
        "mean": mean.tolist(),
        "std": std.tolist(),
    }
    check_record(out, record, resuming=ckpt.exists())
    rng = np.random.default_rng(s.seed)
    state = resumed_state(load_checkpoint(ckpt, model, 0, rng)) if ckpt.exists() else new_state()
    act = _greedy(model, norm)
    card_extra = {
        "training": {
            "run": str(out.resolve()),
            "settings": s.record(),
            "gamma": gamma,
            "env": env.settings()["env"]["config"],
            "estimator": asdict(env.estimator_spec),
        }
    }

    def export(name: str, evaluation: dict[str, Any] | None) -> None:
        net = residual_network(mean, std, mu=model.policy.actor.mu, outputs=s.action_size)
        save_residual(
            out / name,
            net,
            s.residual,
            env.env.config.observation,
            card_extra | {"evaluation": evaluation, "step": state["step"]},
        )

    def evaluate(step: int) -> dict[str, Any]:  # the base controller itself is the first candidate
        ev = evaluate_residual(eval_env, act, SELECTION_SEEDS, s.eval_steps)
        return {"step": step, "mean_return": ev["mean_return"], "all_survived": ev["all_survived"]}

    learner = sb3_learner(
        model, rng, s.exploration_std, 1.0, 0, ckpt, lambda ev: export("best", ev), s.batch_size, need_batch=True
    )
    run = train_online(
        learner, norm, Schedule(s.steps, s.warmup, s.eval_every), state, evaluate, stop_after_episodes, progress
    )
    export("last", state["evals"][-1] if state["evals"] else None)
    wall, steps_here = run["wall_s_this_run"], run["steps_this_run"]
    return {
        "library": "sb3",
        "steps": state["step"],
        "steps_this_run": steps_here,
        "wall_s": wall,
        "env_steps_per_s": rates_per_s(steps_here, wall),
        "updates_per_s": rates_per_s(run["updates_this_run"], run["update_s_this_run"]),
        "evals": state["evals"],
        "best": state["best"],
        "gamma": gamma,
    }


__all__ = ["STATS_SEEDS", "ResidualTrainSettings", "evaluate_residual", "observation_stats", "train_residual"]
