"""Every settings record refuses a wrong type or an out-of-range value, naming field, unit and value."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from grasp_twin.model.settings import SettingError, parse_value
from grasp_twin.model.task.env import EnvConfig
from grasp_twin.oracle.cmaes import CMAESSettings
from grasp_twin.oracle.evaluate import EpisodeTask
from grasp_twin.oracle.fast_cmaes import FastCMAESSettings
from grasp_twin.oracle.friction import SIMULABLE_FRICTION
from grasp_twin.oracle.lqr import LQRSettings
from grasp_twin.oracle.mpc import MPCSettings
from grasp_twin.oracle.pid import PIDSettings
from grasp_twin.oracle.registry import ControllerSpec

RECORDS = (CMAESSettings, MPCSettings, PIDSettings, LQRSettings, EnvConfig)

CASES = [
    (CMAESSettings, {"horizon": 0}, "CMAESSettings.horizon must be ≥ 1 [control steps], got 0"),
    (CMAESSettings, {"horizon": 2.5}, "CMAESSettings.horizon must be an integer [control steps], got float 2.5"),
    (CMAESSettings, {"popsize": 1}, "CMAESSettings.popsize must be ≥ 2 [candidates], got 1"),
    (CMAESSettings, {"sigma0": float("nan")}, "CMAESSettings.sigma0 must be finite [V], got nan"),
    (CMAESSettings, {"sigma0": 0.0}, "CMAESSettings.sigma0 must be > 0 [V], got 0.0"),
    (CMAESSettings, {"w_F": -0.1}, "CMAESSettings.w_F must be ≥ 0 [1/N], got -0.1"),
    (CMAESSettings, {"w_F": 0.0, "w_theta": 0.0}, "both 0"),
    (CMAESSettings, {"w_dV": -1e-5}, "CMAESSettings.w_dV must be ≥ 0 [1/V²], got -1e-05"),
    (CMAESSettings, {"w_dV": float("nan")}, "CMAESSettings.w_dV must be finite [1/V²], got nan"),
    (FastCMAESSettings, {"w_dV": -1.0}, "FastCMAESSettings.w_dV must be ≥ 0 [1/V²], got -1.0"),
    (CMAESSettings, {"seed": -1}, "CMAESSettings.seed must be ≥ 0 [–], got -1"),
    (CMAESSettings, {"friction": "tanh"}, "CMAESSettings.friction must be one of 'sign', 'stick-slip', 'viscous'"),
    (MPCSettings, {"iterations": 0}, "MPCSettings.iterations must be ≥ 1 [iterations], got 0"),
    (MPCSettings, {"smoothing": 0.0}, "MPCSettings.smoothing must be > 0 [rad/s], got 0.0"),
    (MPCSettings, {"rate_weight": -1.0}, "MPCSettings.rate_weight must be ≥ 0 [1/V²], got -1.0"),
    (MPCSettings, {"horizon": "5"}, "MPCSettings.horizon must be an integer [control steps], got str '5'"),
    (PIDSettings, {"bandwidth_common": 0.0}, "PIDSettings.bandwidth_common must be > 0 [rad/s], got 0.0"),
    # a loop of the 1 kHz controller cannot be faster than the Nyquist frequency π/T_c = 3141.6 rad/s
    (
        PIDSettings,
        {"bandwidth_differential": 4000.0},
        "PIDSettings.bandwidth_differential must be < 3141.59 [rad/s], got 4000.0",
    ),
    (PIDSettings, {"damping": -0.5}, "PIDSettings.damping must be > 0 [–], got -0.5"),
    (PIDSettings, {"outer_ratio": 1.5}, "PIDSettings.outer_ratio must be ≤ 1 [–], got 1.5"),
    (LQRSettings, {"voltage_tol": 0.0}, "LQRSettings.voltage_tol must be > 0 [V], got 0.0"),
    (LQRSettings, {"force_tol": float("inf")}, "LQRSettings.force_tol must be finite [N], got inf"),
    (LQRSettings, {"integral_time": -1e-3}, "LQRSettings.integral_time must be > 0 [s], got -0.001"),
    (EnvConfig, {"max_steps": 2.5}, "EnvConfig.max_steps must be an integer"),
    (EnvConfig, {"max_steps": 0}, "EnvConfig.max_steps must be ≥ 1 [control steps], got 0"),
    (EnvConfig, {"lambda_F": float("nan")}, "EnvConfig.lambda_F must be finite"),
    (EnvConfig, {"lambda_theta": -1.0}, "EnvConfig.lambda_theta must be ≥ 0 [1/rad], got -1.0"),
    (EnvConfig, {"force_band": 0.0}, "EnvConfig.force_band must be > 0 [N], got 0.0"),
    (EnvConfig, {"jaw_limit": 3.5}, "EnvConfig.jaw_limit must be in (0, 3.2) [rad], got 3.5"),
    (EnvConfig, {"friction": "tanh"}, "EnvConfig.friction 'tanh' is not simulable"),
    (EnvConfig, {"friction": "coulomb"}, "EnvConfig.friction must be one of"),
    (EnvConfig, {"observation": "partial"}, "EnvConfig.observation must be one of 'full', 'proximal', 'tracking'"),
    (EnvConfig, {"backend": "fortran"}, "EnvConfig.backend must be one of 'casadi', 'numba', 'c', got 'fortran'"),
    (
        EpisodeTask,
        {"spec": ControllerSpec("pid"), "seed": -1, "steps": 5, "params": {}},
        "EpisodeTask.seed must be ≥ 0 [–], got -1",
    ),
    (
        EpisodeTask,
        {"spec": ControllerSpec("pid"), "seed": 0, "steps": 0, "params": {}},
        "EpisodeTask.steps must be ≥ 1 [control steps], got 0",
    ),
    (
        EpisodeTask,
        {"spec": ControllerSpec("pid"), "seed": 0, "steps": 5, "params": {}, "friction": "tanh"},
        "EpisodeTask.friction must be one of",
    ),
]


@pytest.mark.parametrize("cls, kwargs, message", CASES, ids=[f"{c.__name__}-{k}" for c, k, _ in CASES])
def test_bad_values_are_refused(cls, kwargs, message):
    with pytest.raises(SettingError) as exc:
        cls(**kwargs)
    assert message in str(exc.value)


@pytest.mark.parametrize("cls", RECORDS)
def test_defaults_are_valid_and_every_field_is_documented_with_a_unit(cls):
    cls()
    # a setting() field carries its unit; the docstring under it gives it in brackets
    src = inspect.getsource(cls)
    for f in dataclasses.fields(cls):
        doc = src.split(f"    {f.name}:", 1)[1].split('"""', 2)[1]
        assert doc.strip(), f"{cls.__name__}.{f.name} has no docstring"
        if cls is not EnvConfig and f.metadata.get("unit") not in (None, "–"):
            assert f"[{f.metadata['unit']}]" in doc, f"{cls.__name__}.{f.name}: unit not in its docstring"


def test_command_line_strings_are_parsed_by_the_field_type():
    assert parse_value(MPCSettings, "horizon", "7") == 7
    assert parse_value(LQRSettings, "voltage_tol", "2") == 2.0 and isinstance(
        parse_value(LQRSettings, "voltage_tol", "2"), float
    )
    with pytest.raises(SettingError, match=r"must be an integer \[control steps\], got 'abc'"):
        parse_value(CMAESSettings, "horizon", "abc")


def test_the_simulable_friction_laws_are_the_model_laws_but_tanh():
    from grasp_twin.model.symbolic.dynamics import FRICTION_LAWS

    assert set(SIMULABLE_FRICTION) == set(FRICTION_LAWS) - {"tanh"}
