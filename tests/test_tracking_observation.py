"""The "tracking" observation (GraspForce-v2): the full observation's information, as deviations from
the design model's steady motion along the reference."""

import numpy as np
import pytest

from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.symbolic.equilibrium import steady_motion
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.model.task.env import (
    DEVIATIONS,
    GraspForceEnv,
    entry_channel,
    observation_labels,
    observation_mask,
    observe,
)

NAMES = [n for n, _ in observation_labels("tracking")]


def test_the_feedforward_is_the_steady_motion_affine_in_angle_and_rate_past_the_friction_band():
    p = GraspParams()
    ff = Feedforward(p)
    x0, a, b, c = ff.affine()
    for theta, omega in ((-0.4, -1.7), (0.2, 0.9), (0.44, 2.2)):
        e = steady_motion(p, theta, omega)
        v = x0 + a * theta + b * omega + c * np.sign(omega)
        assert np.allclose(v[: ff.nx], e.x, rtol=0, atol=1e-9) and np.allclose(v[ff.nx :], e.u, rtol=0, atol=1e-9)
    assert ff.direction(0.5 * ff.friction_band) == pytest.approx(0.5) and ff.direction(-5.0) == -1.0


def test_at_the_start_the_deviations_are_the_rest_state_less_the_steady_motion_and_the_errors_zero():
    env = GraspForceEnv(observation="tracking")
    obs, _ = env.reset(seed=3)
    ff, ref = env.feedforward, env.reference
    x_ff = ff.at(float(ref(0.0)), float(ref.rate(0.0)))[0]
    for name, channel in DEVIATIONS.items():
        assert obs[NAMES.index(name)] == pytest.approx(
            env.x[STATE_NAMES.index(channel)] - x_ff[STATE_NAMES.index(channel)], rel=1e-6, abs=1e-9
        )
    assert abs(obs[NAMES.index("force_err")]) < 1e-9 and abs(obs[NAMES.index("angle_err")]) < 1e-9


def test_the_deviations_are_the_channels_less_their_steady_motion_formed_before_float32_rounds():
    env = GraspForceEnv(observation="tracking")
    env.reset(seed=5)
    for _ in range(20):
        obs, *_ = env.step(np.array([4.0, 2.5]))
    t = env.steps * 1e-3
    th, rate = float(env.reference(t)), float(env.reference.rate(t))
    x_ff = env.feedforward.at(th, rate)[0]
    for name, channel in DEVIATIONS.items():
        i = STATE_NAMES.index(channel)
        # float32 of the deviation: relative 6e-8 of a small number, where float32 of the absolute
        # motor angle (~26 rad) would leave an error of up to 1e-6 rad
        assert obs[NAMES.index(name)] == pytest.approx(env.x[i] - x_ff[i], rel=1e-6, abs=1e-12), name
    assert obs[NAMES.index("theta_ref_dir")] == pytest.approx(env.feedforward.direction(rate), rel=1e-6)
    assert entry_channel("theta_m1_dev") == "theta_m1" and entry_channel("theta_ref_dir") is None


def test_observing_a_deviation_without_the_feedforward_is_refused_by_name():
    env = GraspForceEnv(observation="tracking")
    env.reset(seed=1)
    with pytest.raises(ValueError, match="steady motion.*Feedforward"):
        observe(env.measurement, 0, env.reference, env.params.F_ref, observation_mask("tracking"))
