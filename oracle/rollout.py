"""The evaluation rollout of a policy on the env's observations: the harness's episode, the env's return.

Checkpoint selection during training (:mod:`learning.online`, :mod:`learning.sb3`,
:mod:`learning.finetune` through :class:`learning.taskenv.TaskEnv`), the held-out figures of an
export and the scaling study score a greedy ``predict`` (a batch of ``GraspForce-v1``
observations → volts) on seeded references. :func:`rollout_policy` runs it as a controller of
:func:`oracle.harness.run_closed_loop` — the rollout that ``grasp evaluate`` runs, on the one
stepping core of the env and the harness (:mod:`model.task.loop`) — and scores the episode with the
env's reward:

* :class:`ObservationPolicy` builds the env's observation from the sensors' measurement
  (:func:`model.task.env.observe`), holds its action for ``action_repeat`` control steps and, with a
  history k, keeps :class:`model.task.history.HistoryObservation`'s window (each slot the observation
  and the action before it, clipped to the env's action space);
* the plant and the sensors' seed of an episode are the env's draws at a reset with that seed
  (``plant_spread``: a plant drawn from its seed), so the episode is the env's, bit for bit;
* the return sums the env's rewards (:meth:`model.task.env.EnvConfig.step_cost` per control step on the
  true plant, its ΔV term on the applied voltages, summed over an agent step, the terminal penalty where
  the episode ended early, all times the reward's scale: :meth:`model.task.env.EnvConfig.reward_of`);
  the metrics are :func:`model.task.metrics.episode_metrics` of the same true values.

An episode that ends early (the grasp lost, the jaw at its stop, or the plant diverged under a
runaway policy) is a lost grasp in the figures, never an error.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import IdealSensors, Measurement
from grasp_twin.model.reference import Reference, reference_from_seed
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.model.task.env import EnvConfig, GraspForceEnv, observation_mask, observe
from grasp_twin.model.task.history import Window
from grasp_twin.model.task.metrics import episode_metrics

from .harness import run_closed_loop


class ObservationPolicy:
    """``predict`` (observations (n, m) → volts (n, 2)) as a controller of the harness, acting on the
    env's observation of the sensors' measurement (module docstring). It has no state of its own
    model (``state_names`` empty): the harness runs it without an estimator."""

    name = "observation-policy"
    wants_measurement = True
    state_names: tuple[str, ...] = ()

    def __init__(
        self,
        predict: Callable[[np.ndarray], np.ndarray],
        config: EnvConfig,
        F_ref: float,
        V_max: float,
        history: int = 0,
        feedforward: Feedforward | None = None,
    ) -> None:
        """``config``: the env's settings (observation variant, action repeat); ``F_ref`` the episode's
        plant's [N]; ``V_max`` the bound of the env's action space [V]; ``history`` the window k [agent steps];
        ``feedforward`` the env's design steady motion (``GraspForceEnv.feedforward``), which the "tracking"
        observation needs."""
        self.predict, self.config, self.F_ref, self.history = predict, config, F_ref, history
        self.feedforward = feedforward
        self._mask = observation_mask(config.observation)
        self._high = np.float32(V_max)
        self._window = Window(history, int(self._mask.sum()), 2) if history else None
        self.reference: Reference | None = None
        self._u = np.zeros(2)

    def reset(self, reference: Reference, x0: np.ndarray) -> None:
        self.reference = reference

    def act(self, x: np.ndarray, k: int, y: Measurement | None = None) -> np.ndarray:
        if k % self.config.action_repeat:  # the action held, as the env holds it
            return self._u
        assert self.reference is not None and y is not None
        obs, _ = observe(y, k, self.reference, self.F_ref, self._mask, self.feedforward)
        if self._window is not None:
            applied = np.clip(np.asarray(self._u, np.float32), -self._high, self._high)
            obs = self._window.push(obs, applied) if k else self._window.reset(obs)
        self._u = self.predict(obs[None])[0]
        return self._u


def _env_draws(params: GraspParams | None, config: dict[str, Any], seed: int, reference: Reference) -> GraspForceEnv:
    """The env reset with ``seed`` on ``reference``: its plant and sensor seed are the episode's."""
    env = GraspForceEnv(params, **config)
    env.reset(seed=seed, options={"reference": reference})
    return env


def episode_return(
    config: EnvConfig,
    truth: IdealSensors,
    X: np.ndarray,
    reference: Reference,
    F_ref: float,
    ended_early: bool,
    U: np.ndarray | None = None,
    u_start: np.ndarray | None = None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """The env's return of the states X (N + 1, nx) and the true (F_g, θ_ref) of k = 1 … N [N, rad].
    ``U`` (N, 2) the applied voltages and ``u_start`` the starting equilibrium's [V]: needed where the
    cost has its ΔV term (``lambda_dV`` > 0)."""
    ret, n, k_rep = 0.0, len(X) - 1, config.action_repeat
    if config.lambda_dV and (U is None or u_start is None):
        raise ValueError("episode_return: a cost with a ΔV term (lambda_dV > 0 [1/V]) needs U and u_start [V]")
    F, ref = np.empty(n), np.empty(n)
    for j in range(0, n, k_rep):  # one agent step: its control steps' costs summed, as the env sums them
        cost = 0.0
        for i in range(j, min(j + k_rep, n)):
            y = truth.measure(X[i + 1])
            ref[i] = float(reference((i + 1) * T_CONTROL))
            F[i] = y["F_g"]
            dV = 0.0
            if config.lambda_dV:
                assert U is not None and u_start is not None
                dV = config.voltage_change(U[i], U[i - 1] if i else u_start)
            cost += config.step_cost(F[i] - F_ref, y["theta_g"] - ref[i], dV)
        last = j + k_rep >= n
        ret += config.reward_of(cost, ended_early and last)
    return ret, F, ref


def rollout_policy(
    predict: Callable[[np.ndarray], np.ndarray],
    params: GraspParams | None,
    seeds: Sequence[int],
    steps: int,
    history: int = 0,
    **env_settings: Any,
) -> dict[str, Any]:
    """Greedy episodes on the given references: mean return and the model reference's metrics.
    ``env_settings`` are the env's (``EnvConfig`` fields, e.g. the data's observation and
    sensors); ``params`` None with ``plant_spread`` draws each episode's plant from its seed;
    ``history`` k ≥ 1 gives the policy the window of :class:`model.task.history.HistoryObservation`."""
    settings = env_settings | {"max_steps": steps}
    returns, rows = [], []
    # a lost grasp ends an episode early, and a shorter episode has a smaller (negative) return:
    # "survived" travels with the return so that selection can rule such a policy out
    for s in seeds:
        ref = reference_from_seed(s)
        env = _env_draws(params, settings, s, ref)
        cfg, p = env.config, env.plant_params
        res = run_closed_loop(
            ObservationPolicy(predict, cfg, p.F_ref, env.params.V_max, history, env.feedforward),
            ref,
            steps,
            plant=Plant(p, env.options),
            sensors=cfg.sensors,
            sensor_seed=env.sensor_seed or 0,
            force_band=cfg.force_band,
            jaw_limit=cfg.jaw_limit,
        )
        ep = res.episode
        ret, F, th_ref = episode_return(
            cfg, IdealSensors(env.sim.model), ep.X, ref, p.F_ref, not ep.survived, ep.U, env.u_start
        )
        returns.append(ret)
        rows.append(
            episode_metrics(
                F, ep.state("theta_g")[1:], th_ref, p.F_ref, ep.survived, ep.U, p.V_max, p.r_tip, p.r_p
            ).to_dict()
        )
    return {"mean_return": float(np.mean(returns)), "all_survived": all(r["survived"] for r in rows), "episodes": rows}


__all__ = ["ObservationPolicy", "episode_return", "rollout_policy"]
