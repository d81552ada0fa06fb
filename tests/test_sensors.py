"""Sensor models: encoder counts, current noise and resolution, delay, seeds; the env's proximal observation."""

from __future__ import annotations

import pickle
from dataclasses import asdict

import numpy as np
import pytest

from grasp_twin.model import GraspParams
from grasp_twin.model.names import DISTAL
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import REALISTIC, IdealSensors, SampledSensors, SensorSpec
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.env import GraspForceEnv, observation_labels

COUNT = 2 * np.pi / 4000  # rad per count of a 4000-count encoder (dVRK Classic, realism reference §4)
MODEL = Plant().model()
X0 = equilibrium().x
TH1 = MODEL.index("theta_m1")


def _sensors(seed: int = 0, **figures) -> SampledSensors:
    s = SensorSpec("realistic", **figures).build(MODEL)
    s.reset(np.random.default_rng(seed))
    return s


def test_realistic_preset_has_the_dvrk_figures_and_ideal_measures_exactly():
    spec = SensorSpec("realistic")
    assert (spec.encoder_counts, spec.delay, spec.velocity) == (4000, 1, "difference")
    assert spec.current_lsb == pytest.approx(0.19e-3, rel=0.01)  # 16 bit over ±6.25 A
    assert 1.0e-3 <= spec.current_noise <= 1.3e-3  # measured σ on the Classic current loop
    assert SensorSpec("realistic", current_noise=0.0).current_noise == 0.0  # a figure overrides the preset
    assert isinstance(SensorSpec().build(MODEL), IdealSensors) and SensorSpec().delay == 0
    with pytest.raises(SettingError, match="'ideal' measures exactly: encoder_counts must be 0, got 4000"):
        SensorSpec("ideal", encoder_counts=4000)
    with pytest.raises(SettingError, match=r"SensorSpec.current_noise must be ≥ 0 \[A\], got -0.001"):
        SensorSpec("realistic", current_noise=-1e-3)
    with pytest.raises(
        SettingError, match="SensorSpec.name: unknown sensor model 'noisy'; choose one of ideal, realistic"
    ):
        SensorSpec("noisy")
    spec = SensorSpec("realistic", "proximal")
    assert pickle.loads(pickle.dumps(spec)) == spec == SensorSpec(**asdict(spec))  # the resolved figures round-trip


def test_encoder_reads_whole_counts_and_one_count_is_one_step():
    s = _sensors(delay=0, current_noise=0.0)
    n = round(X0[TH1] / COUNT)
    below, above = X0.copy(), X0.copy()
    below[TH1], above[TH1] = (n + 0.49) * COUNT, (n + 0.51) * COUNT
    a, b = s.measure(below)["theta_m1"], s.measure(above)["theta_m1"]
    assert a == pytest.approx(n * COUNT, rel=1e-15) and b - a == pytest.approx(COUNT, rel=1e-9)
    # the velocity is the count difference over the 1 ms sample, the drive's difference quotient
    assert s.measure(above)["omega_m1"] == 0.0  # the same count twice
    s.reset(np.random.default_rng(0))
    s.measure(below)
    assert s.measure(above)["omega_m1"] == pytest.approx(COUNT / T_CONTROL, rel=1e-9)  # 1.571 rad/s


def test_current_noise_has_its_rms_and_readings_sit_on_the_lsb_grid():
    s = _sensors(seed=3, delay=0)
    true = X0[MODEL.index("I_1")]
    y = np.array([s.measure(X0)["I_1"] for _ in range(20000)])
    lsb, sigma = REALISTIC["current_lsb"], REALISTIC["current_noise"]
    expected = np.hypot(sigma, lsb / np.sqrt(12))  # Gaussian noise, then rounding to the LSB (uniform error)
    assert np.std(y - true) == pytest.approx(expected, rel=0.03)  # 20 000 samples: std within ~1 %
    assert abs(np.mean(y) - true) < 4 * expected / np.sqrt(y.size)
    np.testing.assert_allclose(y / lsb, np.round(y / lsb), rtol=0, atol=1e-6)
    assert s.noise_model().std["I_1"] == pytest.approx(expected)


def test_one_sample_delay():
    s = _sensors(current_noise=0.0, current_lsb=0.0, encoder_counts=0, velocity="ideal")
    exact = IdealSensors(MODEL, s.channels)
    states = [X0 + 1e-3 * k for k in range(5)]
    read = [s.measure(x).values for x in states]
    np.testing.assert_array_equal(read[0], exact.measure(states[0]).values)  # at rest before the first sample
    for k in range(1, 5):
        np.testing.assert_array_equal(read[k], exact.measure(states[k - 1]).values)


def test_the_same_seed_gives_the_same_measurements_and_another_seed_others():
    def run(seed):
        s = _sensors(seed=seed)
        return np.array([s.measure(X0 + 1e-4 * k).values for k in range(50)])

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_proximal_sensors_and_observation_have_no_distal_entry():
    y = SensorSpec("realistic", "proximal").build(MODEL).measure(X0)
    assert not DISTAL & set(y.names)
    names = {n for n, _ in observation_labels("proximal")}
    assert names == {"theta_m1", "omega_m1", "theta_m2", "omega_m2", "I_1", "I_2", "theta_ref", "theta_ref_rate"}


def test_env_reads_realistic_sensors_and_its_info_is_the_truth():
    def episode(seed):
        env = GraspForceEnv(observation="proximal", sensors=SensorSpec("realistic", "proximal"), max_steps=30)
        obs, info = env.reset(seed=seed)
        out = [obs]
        u = equilibrium(theta_g=float(env.reference(0.0))).u.astype(np.float32)
        for _ in range(20):
            obs, _, _, _, info = env.step(u + 0.5)
            out.append(obs)
            truth = IdealSensors(env.sim.model).measure(env.x)
            assert info["F_g"] == truth["F_g"] and info["angle_err"] == truth["theta_g"] - info["theta_ref"]
        return np.array(out), env

    a, env = episode(5)
    labels = [n for n, _ in observation_labels("proximal")]
    i1, th1 = labels.index("I_1"), labels.index("theta_m1")
    assert a.shape[1] == 8 and env.observation_space.contains(a[-1])
    np.testing.assert_allclose(a[:, th1] / COUNT, np.round(a[:, th1] / COUNT), atol=2e-3)  # float32 of whole counts
    assert a[-1, i1] != pytest.approx(env.x[env.sim.model.index("I_1")], abs=1e-5)  # noisy and a sample late
    np.testing.assert_array_equal(a, episode(5)[0])  # the seed fixes the sensor noise too
    assert not np.array_equal(a, episode(6)[0])
    with pytest.raises(SettingError, match="'full' observation reads the distal channels"):
        GraspForceEnv(sensors=SensorSpec("realistic", "proximal"))


def test_an_ideal_env_observes_as_before():
    # the default sensors are ideal and draw nothing: the observation is h(x) exactly
    env = GraspForceEnv(GraspParams(), max_steps=5)
    obs, info = env.reset(seed=2)
    labels = [n for n, _ in observation_labels("full")]
    assert obs[labels.index("force_err")] == np.float32(info["force_err"])
    assert obs[labels.index("theta_m1")] == np.float32(env.x[TH1])
