"""The one stepping core (model.task.loop): the env and the harness run the same control steps, bit for bit."""

import numpy as np
import pytest

from grasp_twin.model.estimation.estimator import EstimatorSpec, MeasuredState
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.oracle.harness import HoldController, Mixture, run_closed_loop
from grasp_twin.oracle.registry import ControllerSpec, make_controller

STEPS = 300

CASES = {
    "ideal": ({}, None),
    "proximal-ekf": ({"observation": "proximal", "sensors": SensorSpec("realistic", "proximal")}, EstimatorSpec("ekf")),
    "randomised-plant": ({"plant_spread": 0.5}, None),
}


def _env_episode(settings, estimator, seed, controller):
    """The controller driven through GraspForceEnv by hand: its estimator on the env's measurements."""
    env = GraspForceEnv(**settings, max_steps=STEPS)
    ref = reference_from_seed(seed)
    env.reset(seed=seed, options={"reference": ref})
    design = controller.params
    est = (
        estimator.build(Plant(design).model(), env.sensor_model)
        if estimator is not None
        else MeasuredState(getattr(controller, "state_names", STATE_NAMES), env.sensor_model.channels)
    )
    x_hat = est.reset(env.measurement)
    controller.reset(ref, x_hat.copy())
    X, U = [env.x.copy()], []
    for k in range(STEPS):
        u = np.asarray(controller.act(x_hat, k), dtype=float)
        _, _, term, trunc, _ = env.step(u)
        applied = np.clip(u, -env.plant_params.V_max, env.plant_params.V_max)
        x_hat = est.update(env.measurement, applied)
        X.append(env.x.copy())
        U.append(applied)
        if term or trunc:
            break
    return env, np.array(X), np.array(U), term


@pytest.mark.parametrize("case", CASES)
def test_env_and_harness_run_the_same_steps(case):
    settings, estimator = CASES[case]
    seed, nominal = 1000, GraspParams()
    env, X, U, _ = _env_episode(settings, estimator, seed, make_controller(ControllerSpec("lqr"), nominal))
    sensors = settings.get("sensors", SensorSpec())
    res = run_closed_loop(
        make_controller(ControllerSpec("lqr"), nominal),
        reference_from_seed(seed),
        STEPS,
        plant=Plant(env.plant_params, env.options),
        sensors=sensors,
        estimator=estimator,
        sensor_seed=env.sensor_seed or 0,
    )
    if case == "randomised-plant":
        assert env.plant_params != nominal
    assert res.episode.survived and len(U) == STEPS
    np.testing.assert_array_equal(res.episode.X, X)  # states, bit for bit
    np.testing.assert_array_equal(res.episode.U, U)  # voltages as applied


class Runaway:
    """Full differential voltage: the jaw spins towards its stop while the force may hold."""

    name = "runaway"

    def reset(self, reference, x0):
        pass

    def act(self, x, k):
        return np.array([24.0, -24.0])


def test_a_runaway_controller_ends_where_the_env_ends_not_with_an_error():
    ref = reference_from_seed(1000)
    res = run_closed_loop(Runaway(), ref, 3000)
    env = GraspForceEnv(max_steps=3000)
    env.reset(seed=0, options={"reference": ref})
    n, term = 0, False
    while not term:
        _, _, term, _, _ = env.step(np.array([24.0, -24.0]))
        n += 1
    assert not res.episode.survived and res.episode.steps == n < 3000
    np.testing.assert_array_equal(res.episode.X[-1], env.x)
    assert res.summary()["survived"] is False


def test_a_mixture_applies_the_teacher_or_the_learner_and_keeps_the_teachers_labels():
    p, ref = GraspParams(), reference_from_seed(1001)
    alone = run_closed_loop(make_controller(ControllerSpec("lqr"), p), ref, 200)
    all_teacher = Mixture(make_controller(ControllerSpec("lqr"), p), HoldController(p), beta=1.0)
    res = run_closed_loop(all_teacher, ref, 200)
    np.testing.assert_array_equal(res.episode.X, alone.episode.X)
    assert all(all_teacher.chosen) and len(all_teacher.teacher_U) == 200
    assert res.episode.setup["controller"]["teacher"]["name"] == "lqr"
    half = Mixture(make_controller(ControllerSpec("lqr"), p), HoldController(p), beta=0.5, seed=3)
    a = run_closed_loop(half, ref, 200)
    chosen = list(half.chosen)
    b = run_closed_loop(half, ref, 200)  # the draws restart at every reset: the same episode
    np.testing.assert_array_equal(a.episode.X, b.episode.X)
    assert chosen == half.chosen and 0 < sum(chosen) < 200
    switch = Mixture(make_controller(ControllerSpec("lqr"), p), HoldController(p), choose=lambda k: k < 50)
    run_closed_loop(switch, ref, 100)
    assert switch.chosen == [k < 50 for k in range(100)]
    with pytest.raises(ValueError, match="either beta"):
        Mixture(HoldController(p), HoldController(p))


def _env_rollout(predict, params, seeds, steps, history=0, **settings):
    """The selection rollout as it was, through the env and its wrapper: the figures rollout_policy must keep."""
    from grasp_twin.model.task.metrics import episode_metrics
    from grasp_twin.model.task.wrappers import HistoryObservation

    returns, rows = [], []
    for s in seeds:
        base = GraspForceEnv(params, **(settings | {"max_steps": steps}))
        env = HistoryObservation(base, history) if history else base
        obs, _ = env.reset(seed=s, options={"reference": reference_from_seed(s)})
        F, th, ref, ret, alive = [], [], [], 0.0, True
        for _ in range(steps):
            obs, r, term, trunc, info = env.step(predict(obs[None])[0])
            ret += r
            F.append(info["F_g"])
            th.append(base.x[base.sim.model.index("theta_g")])
            ref.append(info["theta_ref"])
            if term or trunc:
                alive = not term
                break
        returns.append(ret)
        rows.append(episode_metrics(F, th, ref, base.plant_params.F_ref, alive).to_dict())
    return float(np.mean(returns)), rows


def _linear_policy(n, gain):
    """A fixed linear map of the observation to volts around the holding voltage (float32 like a network's)."""
    w = np.random.default_rng(n).normal(0.0, gain, (n, 2))

    def predict(obs):
        return (3.0 + np.tanh(obs.astype(np.float64) @ w) * 20.0).astype(np.float32)

    return predict


@pytest.mark.parametrize(
    "settings, history, n_obs, gain",
    [
        ({}, 0, 12, 0.001),
        (
            {"observation": "proximal", "sensors": SensorSpec("realistic", "proximal"), "action_repeat": 2},
            2,
            2 * 10,
            0.001,
        ),
        ({"plant_spread": 0.5}, 0, 12, 0.001),
        ({}, 0, 12, 0.5),  # a runaway policy: the grasp lost early, the penalty in the return
        # the opt-in terms: ΔV on the applied voltages (V_−1 the start's), the scale, the discounted penalty
        ({"lambda_dV": 0.01, "reward_scale": 0.005}, 0, 12, 0.001),
        ({"lambda_dV": 0.01, "action_repeat": 2}, 0, 12, 0.001),
        ({"lambda_dV": 0.01, "reward_scale": 0.1, "penalty_basis": "discounted", "penalty_gamma": 0.99}, 0, 12, 0.5),
    ],
)
def test_the_selection_rollout_keeps_the_envs_return_and_metrics(settings, history, n_obs, gain):
    from grasp_twin.learning.online import rollout_policy

    predict = _linear_policy(n_obs, gain)
    params = None if "plant_spread" in settings else GraspParams()
    ret, rows = _env_rollout(predict, params, [1000, 1001], 60, history, **settings)
    new = rollout_policy(predict, params, [1000, 1001], 60, history, **settings)
    assert new["mean_return"] == ret
    if settings.get("action_repeat", 1) == 1:  # the env path sampled the metrics once per agent step; now every step
        assert [{k: r[k] for k in old} for r, old in zip(new["episodes"], rows)] == rows
    assert new["all_survived"] == (gain < 0.1)
