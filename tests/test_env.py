"""GraspForce-v1 (ENV_ID) against Gymnasium's conformance suite and the model reference §5."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.env import ENV_ID, GraspForceEnv, observation_labels


@pytest.fixture
def env():
    return GraspForceEnv()


def test_check_env_with_warnings_as_errors_save_the_normalisation_advice():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The env keeps volts; RescaleAction gives learners [−1, 1] (see its docstring).
        warnings.filterwarnings("ignore", message=".*recommend using a symmetric and normalized space.*")
        # gymnasium calls every id below the newest (v2: the "tracking" observation) out of date; v1 stays supported
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        check_env(gym.make(ENV_ID).unwrapped)  # made, so that it has a spec
        check_env(gym.make(ENV_ID, observation="proximal").unwrapped)
        # noisy, quantised and delayed sensors: the seed still fixes every observation
        check_env(gym.make(ENV_ID, observation="proximal", sensors=SensorSpec("realistic", "proximal")).unwrapped)


def test_registered_with_a_string_entry_point():
    spec = gym.spec(ENV_ID)
    assert spec.entry_point == "grasp_twin.model.task.env:GraspForceEnv"
    e = gym.make(ENV_ID, lambda_F=0.01, max_steps=5)
    assert e.unwrapped.config.lambda_F == 0.01


def test_same_seed_same_episode_step_for_step():
    a, b = GraspForceEnv(), GraspForceEnv()
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    assert np.array_equal(oa, ob)
    rng = np.random.default_rng(0)
    for _ in range(50):
        act = rng.uniform(-4, 4, 2).astype(np.float32) + 3.0
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4] and ra[4] == rb[4]
    oc, _ = a.reset(seed=12)
    assert not np.array_equal(oc, oa)


def test_reset_is_the_equilibrium_at_the_references_start(env):
    obs, info = env.reset(seed=5)
    ref = env.reference
    eq = equilibrium(theta_g=float(ref(0.0)))
    assert np.array_equal(env.x, eq.x)
    assert info["theta_ref"] == ref(0.0) and info["force_err"] == pytest.approx(0.0, abs=1e-12)
    assert obs[9] == np.float32(ref(0.0)) and obs[11] == np.float32(ref.rate(0.0))
    given = reference_from_seed(99)
    env.reset(options={"reference": given})
    assert env.reference is given


def test_reward_is_the_design_page_equation():
    env = GraspForceEnv(lambda_F=0.02, lambda_theta=2.0)
    env.reset(seed=1)
    _, r, _, _, info = env.step(np.array([5.0, 1.0], np.float32))
    assert r == pytest.approx(-(0.02 * abs(info["force_err"]) + 2.0 * abs(info["angle_err"])), rel=1e-12)
    assert info["t"] == pytest.approx(1e-3) and info["theta_ref"] == pytest.approx(env.reference(1e-3))
    assert info["F_g"] == pytest.approx(env.sim.outputs(env.x)[2])


def test_losing_the_grasp_terminates_and_the_clock_truncates():
    env = GraspForceEnv()
    env.reset(seed=2)
    for _k in range(200):
        _, _, term, trunc, info = env.step(np.array([24.0, 24.0], np.float32))  # squeeze: force rises
        if term:
            break
    assert term and not trunc and info["force_err"] > 2.5
    short = GraspForceEnv(max_steps=3)
    short.reset(seed=2)
    outs = [short.step(np.array(short.sim.model.params.V_max * 0 + equilibrium().u, np.float32)) for _ in range(3)]
    assert [o[3] for o in outs] == [False, False, True] and not any(o[2] for o in outs)


def test_bad_actions(env):
    env.reset(seed=3)
    x = env.x.copy()
    for bad in ([np.nan, 3.0], [3.0, np.inf]):
        with pytest.raises(ValueError, match=r"finite voltages \[V\]"):
            env.step(np.array(bad, np.float32))
        assert np.array_equal(env.x, x) and env.steps == 0  # state untouched
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, np.float32))
    # a finite action beyond the box saturates at ±V_max in the actuator model
    a, b = GraspForceEnv(), GraspForceEnv()
    a.reset(seed=3)
    b.reset(seed=3)
    assert np.array_equal(a.step(np.array([100.0, -100.0]))[0], b.step(np.array([24.0, -24.0]))[0])


def test_pickle_round_trip_continues_identically(env):
    env.reset(seed=4)
    env.step(np.array([3.5, 2.5], np.float32))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(5):
        act = np.array([3.2, 2.8], np.float32)
        assert np.array_equal(env.step(act)[0], clone.step(act)[0])
    assert np.array_equal(env.np_random.random(3), clone.np_random.random(3))


def test_observation_variants_and_spaces():
    full, prox = GraspForceEnv(), GraspForceEnv(observation="proximal")
    assert full.observation_space.shape == (12,) and prox.observation_space.shape == (8,)
    names = [n for n, _ in observation_labels("proximal")]
    assert not {"theta_g", "omega_g", "angle_err", "force_err", "F_g"} & set(names)  # nothing distal
    assert np.all(np.isfinite(full.observation_space.high)) and full.action_space.high[0] == 24.0
    of, _ = full.reset(seed=6)
    op, _ = prox.reset(seed=6)
    keep = [n for n, _ in observation_labels("full")]
    assert np.array_equal(op, of[[keep.index(n) for n in names]])


def test_info_keys_are_the_same_at_reset_and_step(env):
    _, i0 = env.reset(seed=0)
    i1 = env.step(np.zeros(2, np.float32))[4]
    assert set(i0) == set(i1) == {"F_g", "theta_ref", "force_err", "angle_err", "t"}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"lambda_F": -1.0}, "lambda_F"),
        ({"observation": "x"}, "observation"),
        ({"max_steps": 0}, "max_steps"),
        ({"backend": "gpu"}, "backend"),
        ({"friction": "coulomb"}, "friction"),
        ({"params": {"R": -1.0}}, "'R'"),
    ],
)
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GraspForceEnv(**kwargs)


def test_made_by_module_path_without_a_prior_import():
    import subprocess
    import sys

    code = (
        "import gymnasium as g; e = g.make('grasp_twin.model.task.env:GraspForce-v0'); "
        "print(type(e.unwrapped).__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "GraspForceEnv"


def test_the_jaw_stop_terminates():
    env = GraspForceEnv()
    env.reset(seed=0)
    for _ in range(2000):  # the differential mode spins the jaw while the force stays in its band
        _, _, term, _, info = env.step(np.array([24.0, -24.0], np.float32))
        if term:
            break
    assert term and abs(env.x[4]) > 1.5 and abs(info["force_err"]) < 2.5


def test_step_after_the_episode_ended_raises():
    env = GraspForceEnv(max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        *_, trunc, _ = env.step(env.action_space.sample() * 0)
    assert trunc
    with pytest.raises(RuntimeError, match="the episode has ended"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=1)  # a reset starts a new one
    env.step(np.zeros(2, np.float32))


def test_an_unknown_reference_family_is_refused():
    from grasp_twin.model.reference import Reference

    with pytest.raises(ValueError, match="reference family must be 'sin' or 'cos', got 'tan'"):
        Reference("tan", (0.1, 0.02, 0.01), (0.5, 1.0, 1.5), 0.0, -0.13)
    with pytest.raises(ValueError, match=r"frequencies must be > 0 \[Hz\]"):
        Reference("sin", (0.1, 0.02, 0.01), (0.0, 1.0, 1.5), 0.0, -0.13)


def test_per_episode_parameters_at_reset():
    env = GraspForceEnv()
    nominal, _ = env.reset(seed=3)
    weak = GraspParams().replace(k_v=0.0438 * 0.95)
    obs, _ = env.reset(seed=3, options={"params": weak})
    assert env.plant_params == weak
    # same reference, other plant: the holding currents differ (I = τ_load / k_t)
    i1 = [n for n, _ in observation_labels("full")].index("I_1")
    assert obs[i1] == pytest.approx(nominal[i1] / 0.95, rel=1e-5)
    again, _ = env.reset(seed=3)  # a reset without the option is the env's own plant again
    np.testing.assert_array_equal(again, nominal)
    with pytest.raises(TypeError, match=r"options\['params'\] must be a GraspParams or a dict"):
        env.reset(options={"params": 3})


def test_per_episode_parameters_need_no_new_build():
    env = GraspForceEnv()
    sim, ext = env.sim, env.sim._ext
    for k in range(3):
        plant = GraspParams().replace(R=8.1 * (1 + 0.05 * k))
        env.reset(seed=k, options={"params": plant})
        env.step(np.zeros(2, np.float32))
        assert env.sim.params == plant
    # the same simulator and compiled module for every plant of the structure (runtime coefficients)
    assert env.sim is sim and env.sim._ext is ext


def test_a_plant_with_an_extra_state_option_runs_in_the_env():
    env = GraspForceEnv(current_filter=1e-3, max_steps=20)
    obs, _ = env.reset(seed=0)
    assert env.x.shape == (10,) and obs.shape == env.observation_space.shape == (12,)
    labels = [n for n, _ in observation_labels("full")]
    u = equilibrium(theta_g=float(env.reference(0.0))).u + 2.0
    i1 = labels.index("I_1")
    obs1, *_ = env.step(u.astype(np.float32))
    # the observed current is the filter's state, which trails the armature current
    assert obs1[i1] == pytest.approx(env.x[env.sim.model.index("I_f1")], rel=1e-6)
    assert obs1[i1] != pytest.approx(env.x[env.sim.model.index("I_1")], rel=1e-3)
    with pytest.raises(ValueError, match="current_filter"):
        GraspForceEnv(current_filter=1e-9)


def test_an_offset_start_draws_the_held_force_from_the_envs_generator():
    # EnvConfig.start_spread s: each reset holds F_ref·(1 + ε), ε ~ U(−s, s), reproducibly from the seed;
    # s = 0 draws nothing (the episodes of an env from before it, the same references after it)
    env = GraspForceEnv(start_spread=0.1)
    starts = [env.reset(seed=k)[1]["F_g"] / env.params.F_ref - 1 for k in range(40)]
    assert max(abs(e) for e in starts) <= 0.1 + 1e-9 and np.std(starts) > 0.03  # U(−0.1, 0.1): std 0.058
    assert env.reset(seed=3)[1]["F_g"] / env.params.F_ref - 1 == pytest.approx(starts[3], abs=1e-12)
    plain, offset = GraspForceEnv(), GraspForceEnv(start_spread=0.1)
    for k in range(3):
        assert plain.reset(seed=k)[1]["F_g"] == pytest.approx(plain.params.F_ref, rel=1e-9)
        offset.reset(seed=k)
        assert plain.reference == offset.reference  # drawn before the start's ε
    assert "start_spread" not in plain.settings()["config"] and offset.settings()["config"]["start_spread"] == 0.1
    with pytest.raises(SettingError, match=r"start_spread must be ≤ 0.15"):
        GraspForceEnv(start_spread=0.2)
