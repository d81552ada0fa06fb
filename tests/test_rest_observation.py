"""The "rest" observation (GraspForce-v2): the full observation's information, relative to the design rest."""

import numpy as np
import pytest

from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.symbolic.equilibrium import equilibrium, rest_line
from grasp_twin.model.task.env import (
    REST_DEVIATIONS,
    GraspForceEnv,
    entry_channel,
    observation_labels,
    observation_mask,
    observe,
)


def test_the_rest_line_is_the_equilibrium_at_every_jaw_angle():
    p = GraspParams()
    line = rest_line(p)
    for theta in (-0.44, -0.1, 0.0, 0.23, 0.44):  # the references' range and beyond the two solves
        e = equilibrium(p, theta)
        assert np.allclose(line.x0 + line.slope * theta, e.x, rtol=0, atol=1e-10)
        assert np.allclose(line.u0 + line.u_slope * theta, e.u, rtol=0, atol=1e-10)
        assert line.state("theta_m2", theta) == pytest.approx(e.theta_m2, abs=1e-10)


def test_at_its_rest_on_the_reference_every_entry_but_the_references_is_zero():
    env = GraspForceEnv(observation="rest")
    obs, _ = env.reset(seed=3)
    names = [n for n, _ in observation_labels("rest")]
    for name, value in zip(names, obs):
        if name not in ("theta_ref", "theta_ref_rate"):
            assert abs(value) < 1e-9, name
    assert obs[names.index("theta_ref")] == pytest.approx(env.reference(0.0), abs=1e-7)


def test_the_deviations_are_the_channels_less_their_rest_formed_before_float32_rounds():
    env = GraspForceEnv(observation="rest")
    env.reset(seed=5)
    for _ in range(20):
        obs, *_ = env.step(np.array([4.0, 2.5]))
    x, th = env.x, env.reference(env.steps * 1e-3)
    names = [n for n, _ in observation_labels("rest")]
    for name, channel in REST_DEVIATIONS.items():
        exact = x[STATE_NAMES.index(channel)] - env.rest.state(channel, th)
        # float32 of the deviation: relative 6e-8 of a small number, where float32 of the absolute
        # motor angle (~26 rad) would leave an error of up to 1e-6 rad
        assert obs[names.index(name)] == pytest.approx(exact, rel=1e-6, abs=1e-12), name
    assert obs[names.index("angle_err")] == pytest.approx(x[STATE_NAMES.index("theta_g")] - th, rel=1e-6)
    assert entry_channel("theta_m1_dev") == "theta_m1" and entry_channel("theta_ref") is None


def test_observing_a_deviation_without_the_rest_line_is_refused_by_name():
    env = GraspForceEnv(observation="rest")
    env.reset(seed=1)
    with pytest.raises(ValueError, match="theta_m1_dev.*rest_line"):
        observe(env.measurement, 0, env.reference, env.params.F_ref, observation_mask("rest"))
