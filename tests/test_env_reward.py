"""GraspForce-v1's terminal penalty on the drop manoeuvre, the paper's reward (v0), action repeat."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from grasp_twin.model.estimation.estimator import MeasuredState
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import Reference, reference_from_seed, sample_reference
from grasp_twin.model.settings import SettingError
from grasp_twin.model.task.env import ENV_ID, ENV_V0, ENV_V2, REFERENCE_ANGLE_BOUND, EnvConfig, GraspForceEnv, discount
from grasp_twin.oracle.registry import ControllerSpec, make_controller

SEED = 0
RELEASE = np.array([-24.0, -24.0], np.float32)


def _gamma() -> float:
    """The learning default's discount per 1 ms step (IQLSettings' horizon of 0.1 s)."""
    from grasp_twin.learning.offline import IQLSettings

    return IQLSettings().gamma


def _returns(rewards, gamma):
    r = np.asarray(rewards)
    return float(r.sum()), float((gamma ** np.arange(len(r)) * r).sum())


def _open_loop(env, action, steps):
    env.reset(seed=SEED, options={"reference": reference_from_seed(SEED)})
    rewards = []
    for _ in range(steps):
        _, r, term, trunc, _ = env.step(action)
        rewards.append(r)
        if term or trunc:
            break
    return rewards, term


def _closed_loop(env, name):
    ref = reference_from_seed(SEED)
    env.reset(seed=SEED, options={"reference": ref})
    est = MeasuredState(STATE_NAMES, env.measurement.names)
    x_hat = est.reset(env.measurement)
    ctrl = make_controller(ControllerSpec(name, {}), GraspParams())
    ctrl.reset(ref, x_hat.copy())
    rewards, term, trunc, k = [], False, False, 0
    while not (term or trunc):
        a = np.asarray(ctrl.act(x_hat, k), np.float32)
        _, r, term, trunc, _ = env.step(a)
        x_hat = est.update(env.measurement, a.astype(float))
        rewards.append(r)
        k += 1
    return rewards, term


def test_release_is_the_fastest_drop_and_v1_scores_it_below_holding_where_v0_scores_it_above():
    gamma = _gamma()
    paper = GraspForceEnv(reward="paper")
    # the four ±24 V corners: squeezing (+,+) and releasing (−,−) leave the force band, the
    # differential ones spin the jaw into its stop; releasing is the fastest (measured: 14 ms)
    ends = {}
    for a in ([24, 24], [-24, -24], [24, -24], [-24, 24]):
        rewards, term = _open_loop(paper, np.array(a, np.float32), 200)
        assert term
        ends[tuple(a)] = len(rewards)
    assert min(ends, key=ends.get) == (-24, -24) and 10 <= ends[(-24, -24)] <= 20
    drop_v0, _ = _open_loop(paper, RELEASE, 200)
    drop_v1, _ = _open_loop(GraspForceEnv(), RELEASE, 200)
    P = EnvConfig().penalty
    # the same physics; only the terminating step's reward differs, by exactly P
    assert drop_v1[:-1] == drop_v0[:-1] and drop_v1[-1] == pytest.approx(drop_v0[-1] - P, rel=1e-12)
    for name in ("hold", "lqr"):
        v1, term = _closed_loop(GraspForceEnv(), name)
        v0, _ = _closed_loop(GraspForceEnv(reward="paper"), name)
        assert not term and len(v1) == 3000 and v1 == v0  # held to the end: the same rewards in both
        for i in range(2):  # undiscounted, discounted with the learning default γ
            hold_ret = _returns(v1, gamma)[i]
            assert _returns(drop_v1, gamma)[i] < hold_ret  # v1: dropping is worse than holding
            if name == "hold" or i == 0:
                # v0 (the bug): the drop's −0.16 beats the hold's −280 / −4.8 (discounted) and the
                # LQR's −1.7 undiscounted (discounted, the LQR's −0.012 already beats it)
                assert _returns(drop_v0, gamma)[i] > hold_ret


def test_the_derived_penalty_scales_with_the_episode_and_bounds_every_finishing_return():
    gamma = _gamma()
    c_max = 0.005 * 2.5 + 1.0 * (1.5 + 0.441)  # λ_F·band + λ_θ·(jaw limit + Θ_ref), the defaults
    for n in (300, 3000):
        cfg = EnvConfig(max_steps=n)
        assert cfg.max_step_cost == pytest.approx(c_max, rel=1e-12)
        assert cfg.terminal_penalty_bound() == pytest.approx(c_max * n) and cfg.penalty == pytest.approx(2 * c_max * n)
        for g in (0.9, gamma, 0.999, 0.99999):  # the discounted bound never exceeds the undiscounted one
            assert cfg.terminal_penalty_bound(g) <= cfg.terminal_penalty_bound()
        assert cfg.terminal_penalty_bound(0.9) == pytest.approx(c_max / 0.1, rel=1e-9)  # → c_max/(1 − γ)
    # a short episode: dropping scores below the WORST return of any episode that finishes
    short = GraspForceEnv(max_steps=300)
    drop, _ = _open_loop(short, RELEASE, 300)
    worst_finish = -short.config.max_step_cost * 300
    assert _returns(drop, gamma)[0] < _returns(drop, gamma)[1] < worst_finish
    held, term = _closed_loop(GraspForceEnv(max_steps=300), "hold")  # the poorest holder: no tracking
    assert not term and len(held) == 300 and max(-np.array(held)) < short.config.max_step_cost
    assert _returns(held, gamma)[0] > worst_finish


def test_the_reference_family_stays_inside_the_bound_and_a_wider_reference_is_refused():
    rng = np.random.default_rng(0)
    reach = [abs(r.offset) + sum(map(abs, r.amplitudes)) for r in (sample_reference(rng) for _ in range(3000))]
    assert 0.35 < max(reach) <= REFERENCE_ANGLE_BOUND
    wide = Reference("sin", (0.4, 0.1, 0.02), (0.5, 1.0, 1.5), 0.0, -0.52)
    with pytest.raises(ValueError, match=r"reaches \|θ_ref\| = 1.04 rad.*terminal_penalty explicitly"):
        GraspForceEnv().reset(options={"reference": wide})
    GraspForceEnv(terminal_penalty=1e4).reset(options={"reference": wide})  # stated: accepted
    GraspForceEnv(reward="paper").reset(options={"reference": wide})


def test_an_explicit_penalty_is_what_the_terminating_step_loses():
    drop_v0, _ = _open_loop(GraspForceEnv(reward="paper"), RELEASE, 200)
    drop, _ = _open_loop(GraspForceEnv(terminal_penalty=50.0), RELEASE, 200)
    assert drop[:-1] == drop_v0[:-1] and drop[-1] == pytest.approx(drop_v0[-1] - 50.0, rel=1e-12)
    none, _ = _open_loop(GraspForceEnv(terminal_penalty=0.0), RELEASE, 200)
    assert none == drop_v0
    assert EnvConfig(max_steps=3).penalty == pytest.approx(2 * 1.9535 * 3)
    # recorded as applied, for dataset metadata and cards
    assert GraspForceEnv(max_steps=3).settings()["terminal_penalty"] == pytest.approx(2 * 1.9535 * 3)
    assert GraspForceEnv(reward="paper").settings()["terminal_penalty"] == 0.0


def test_every_version_is_registered_and_v1_and_v2_pass_check_env():
    assert ENV_ID == "GraspForce-v1" and ENV_V0 == "GraspForce-v0"
    v0, v1 = gym.make(ENV_V0).unwrapped, gym.make(ENV_ID).unwrapped
    assert v0.config.reward == "paper" and v0.config.penalty == 0.0 and v0.config.action_repeat == 1
    assert v1.config == EnvConfig() and v1.config.penalty > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*recommend using a symmetric and normalized space.*")
        # gymnasium calls every id below the newest (v2: the "tracking" observation) out of date; v1 stays supported
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        check_env(v1)
        check_env(gym.make(ENV_ID, action_repeat=3, max_steps=30).unwrapped)
        v2 = gym.make(ENV_V2).unwrapped
        assert v2.config == EnvConfig(observation="tracking") and v2.observation_space.shape == (13,)
        check_env(v2)


@pytest.mark.parametrize("sensors", [SensorSpec(), SensorSpec("realistic", "proximal")])
def test_action_repeat_holds_the_action_and_sums_the_costs(sensors):
    k, obs_kind = 4, "full" if sensors.channels == "all" else "proximal"
    fine = GraspForceEnv(max_steps=40, sensors=sensors, observation=obs_kind)
    coarse = GraspForceEnv(max_steps=40, action_repeat=k, sensors=sensors, observation=obs_kind)
    assert coarse.config.agent_step == pytest.approx(4e-3)
    o1, _ = fine.reset(seed=7)
    o2, _ = coarse.reset(seed=7)
    assert np.array_equal(o1, o2)
    rng = np.random.default_rng(1)
    for j in range(10):
        a = (rng.uniform(-3, 3, 2) + 3.0).astype(np.float32)
        outs = [fine.step(a) for _ in range(k)]
        obs, r, term, trunc, info = coarse.step(a)
        # the sensors sampled every ms (noise and delay line alike): the same last observation
        assert np.array_equal(obs, outs[-1][0]) and np.array_equal(coarse.x, fine.x)
        assert r == pytest.approx(sum(o[1] for o in outs), rel=1e-12) and info == outs[-1][4]
        assert trunc == (j == 9) and not term
    assert coarse.steps == 40


def test_action_repeat_ends_at_the_control_step_that_terminates():
    fine, _ = _open_loop(GraspForceEnv(), RELEASE, 200)
    env = GraspForceEnv(action_repeat=5)
    coarse, term = _open_loop(env, RELEASE, 200)
    assert term and env.steps == len(fine) == 14 and len(coarse) == 3  # 5 + 5 + 4 control steps
    assert sum(coarse) == pytest.approx(sum(fine), rel=1e-12)  # the penalty once, at the end


def test_discount_per_unit_time():
    assert discount(0.1) == pytest.approx(np.exp(-0.01)) and discount(0.1, 5e-3) == pytest.approx(np.exp(-0.05))
    assert discount(0.1, 5e-3) == pytest.approx(discount(0.1) ** 5)  # the same horizon at any step
    assert _gamma() == pytest.approx(0.99005, abs=1e-5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"action_repeat": 0}, r"EnvConfig.action_repeat must be ≥ 1 \[control steps\], got 0"),
        ({"action_repeat": 7}, r"max_steps \(3000 control steps\) must be a multiple of action_repeat \(7 control"),
        ({"terminal_penalty": -1.0}, r"EnvConfig.terminal_penalty must be ≥ 0 \[reward units\], got -1.0"),
        ({"terminal_penalty": float("inf")}, r"EnvConfig.terminal_penalty must be finite \[reward units\]"),
        (
            {"reward": "paper", "terminal_penalty": 5.0},
            r"terminal_penalty \(5.0 reward units\) needs reward='penalised'",
        ),
        ({"reward": "sparse"}, r"EnvConfig.reward must be one of 'penalised', 'paper', got 'sparse'"),
    ],
)
def test_bad_reward_settings_are_refused(kwargs, match):
    with pytest.raises(SettingError, match=match):
        EnvConfig(**kwargs)


def test_bad_discounts_are_refused():
    with pytest.raises(SettingError, match=r"horizon must be a finite time > 0 \[s\], got 0"):
        discount(0)
    with pytest.raises(SettingError, match=r"horizon must be a finite time > 0 \[s\], got True"):
        discount(True)
    with pytest.raises(SettingError, match=r"step must be a finite time > 0 \[s\], got -0.001"):
        discount(0.1, -1e-3)
    with pytest.raises(SettingError, match=r"gamma must be in \[0, 1\) \[per agent step\], got 1.0"):
        EnvConfig().terminal_penalty_bound(1.0)


# --- the opt-in reward terms: scale, ΔV, the discounted penalty ---------------------------
def test_the_scaled_reward_is_the_unscaled_times_the_scale_penalty_included():
    plain, scaled = GraspForceEnv(max_steps=300), GraspForceEnv(max_steps=300, reward_scale=0.25)
    r1, t1 = _open_loop(plain, RELEASE, 300)  # the drop: costs, then the penalty
    r2, t2 = _open_loop(scaled, RELEASE, 300)
    assert t1 and t2 and len(r1) == len(r2)
    np.testing.assert_allclose(r2, 0.25 * np.asarray(r1), rtol=1e-12, atol=0)
    assert EnvConfig().scale == 1.0 and EnvConfig(reward_scale=None).reward_of(2.0, False) == -2.0


def test_unit_scale_makes_the_worst_discounted_cost_of_holding_one():
    g = _gamma()
    for cfg in (EnvConfig(), EnvConfig(action_repeat=5, lambda_dV=0.01)):
        gk = g**cfg.action_repeat  # γ per agent step
        assert cfg.unit_scale(gk) * cfg.terminal_penalty_bound(gk) == pytest.approx(1.0, rel=1e-12)
    assert EnvConfig().unit_scale(g) == pytest.approx((1 - g) / (1.9535 * (1 - g**3000)), rel=1e-12)
    assert EnvConfig().unit_scale() == pytest.approx(1 / 11721 * 2, rel=1e-12)  # undiscounted: 1/(c_max·N)


def test_the_dv_term_on_a_hand_made_three_step_sequence():
    env = GraspForceEnv(lambda_F=0.0, lambda_theta=0.0, lambda_dV=0.5, max_steps=3)
    env.reset(seed=SEED, options={"reference": reference_from_seed(SEED)})
    u0 = env.u_start.copy()  # V_−1: the starting equilibrium's holding voltages
    actions = [u0 + [1.0, -2.0], u0 + [1.0, -2.0], np.array([30.0, u0[1]])]  # the last saturates at 24 V
    rewards = [env.step(np.asarray(a, np.float32))[1] for a in actions]
    a0 = np.asarray(actions[0], np.float32).astype(float)  # the action as the env receives it
    want = [
        0.5 * np.abs(a0 - u0).sum(),
        0.0,  # the same voltages: no change
        0.5 * (abs(24.0 - a0[0]) + abs(u0[1] - a0[1])),
    ]
    np.testing.assert_allclose(-np.asarray(rewards), want, rtol=1e-6)
    assert EnvConfig(lambda_dV=0.5).max_step_cost == pytest.approx(1.9535 + 0.5 * 4 * 24.0)
    assert EnvConfig(lambda_dV=0.0).max_step_cost == 1.9535  # off: v1's c_max


def test_the_discounted_penalty_is_twice_the_discounted_bound():
    g = _gamma()
    cfg = EnvConfig(penalty_basis="discounted", penalty_gamma=g)
    assert cfg.penalty == pytest.approx(2 * cfg.terminal_penalty_bound(g), rel=1e-12)
    assert cfg.penalty == pytest.approx(2 * 196.33, rel=1e-4) and EnvConfig().penalty == pytest.approx(11721)
    env = GraspForceEnv(max_steps=300, penalty_basis="discounted", penalty_gamma=g)
    rewards, term = _open_loop(env, RELEASE, 300)
    costs, _ = _open_loop(GraspForceEnv(max_steps=300, reward="paper"), RELEASE, 300)
    assert term and rewards[-1] == pytest.approx(costs[-1] - EnvConfig(max_steps=300).terminal_penalty_bound(g) * 2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            {"penalty_basis": "discounted"},
            r"needs penalty_gamma, the learner's discount in \[0, 1\) \[per agent step\]",
        ),
        ({"penalty_basis": "discounted", "penalty_gamma": 0.99, "terminal_penalty": 5.0}, "not both"),
        ({"penalty_gamma": 0.99}, r"penalty_gamma \(0.99 per agent step\) is for penalty_basis 'discounted'"),
        ({"penalty_basis": "sum"}, r"EnvConfig.penalty_basis must be one of 'undiscounted', 'discounted'"),
        ({"lambda_dV": -1.0}, r"EnvConfig.lambda_dV must be ≥ 0 \[1/V\], got -1.0"),
        ({"reward_scale": 0.0}, r"EnvConfig.reward_scale must be > 0"),
    ],
)
def test_bad_opt_in_reward_settings_are_refused(kwargs, match):
    with pytest.raises(SettingError, match=match):
        EnvConfig(**kwargs)


def test_check_env_passes_with_the_opt_in_terms():
    env = GraspForceEnv(max_steps=50, reward_scale=0.01, lambda_dV=0.01, penalty_basis="discounted", penalty_gamma=0.99)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
