"""The env's randomised plants: a new plant per reset from np_random, no new build, recorded."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.env import GraspForceEnv


def test_each_reset_draws_a_new_plant_without_a_new_build():
    env = GraspForceEnv(plant_spread=1.0, max_steps=5)
    sim, ext = env.sim, env.sim._ext
    drawn = []
    for k in range(3):
        env.reset(seed=k) if k == 0 else env.reset()
        drawn.append(env.plant_params)
        assert env.sim.params == env.plant_params  # the simulator runs the drawn plant
        # the episode starts at the drawn plant's own equilibrium
        eq = equilibrium(env.plant_params, theta_g=float(env.reference(0.0)))
        np.testing.assert_allclose(env.x, eq.x, rtol=1e-12)
        env.step(np.zeros(2, np.float32))
    assert len(set(drawn)) == 3 and GraspParams() not in drawn
    assert env.sim is sim and env.sim._ext is ext  # runtime coefficients: one build for every plant
    bounds = PlantDistribution().bounds()
    for p in drawn:
        for name, (lo, hi) in bounds.items():
            assert lo <= getattr(p, name) <= hi, name


def test_the_draws_follow_the_env_seed_and_options_params_still_override():
    a, b = GraspForceEnv(plant_spread=1.0), GraspForceEnv(plant_spread=1.0)
    a.reset(seed=5)
    b.reset(seed=5)
    assert a.plant_params == b.plant_params
    b.reset(seed=6)
    assert a.plant_params != b.plant_params
    mine = GraspParams().replace(R=9.0)
    a.reset(options={"params": mine})
    assert a.plant_params == mine
    # spread 0: the nominal plant every episode
    zero = GraspForceEnv(plant_spread=0.0)
    zero.reset(seed=1)
    assert zero.plant_params == GraspParams()


def test_the_distribution_is_recorded_in_settings_and_bad_values_are_refused():
    env = GraspForceEnv(plant_spread=0.5)
    s = env.settings()
    assert s["config"]["plant_spread"] == 0.5 and s["config"]["plant_preset"] == "paper"
    assert s["plant_distribution"]["spreads"]["R"] == pytest.approx(0.5 * 0.175)
    assert "plant_distribution" not in GraspForceEnv().settings()
    with pytest.raises(SettingError, match=r"EnvConfig.plant_spread must be ≥ 0 \[–\], got -1.0"):
        GraspForceEnv(plant_spread=-1.0)
    with pytest.raises(ValueError, match=r"unknown plant preset 'nope'; choose one of paper, realistic"):
        GraspForceEnv(plant_preset="nope")
    with pytest.raises(ValueError, match="give either params or plant_spread"):
        GraspForceEnv(params=GraspParams(), plant_spread=1.0)
