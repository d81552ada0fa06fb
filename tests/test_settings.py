"""The settings check: types from annotations, ranges from the field, strings parsed by type."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import pytest

from grasp_twin.model.settings import SettingError, parse_value, setting, validate


@dataclass(frozen=True)
class Demo:
    horizon: int = setting(5, "control steps", min=1, min_inclusive=True)
    sigma0: float = setting(0.5, "V", min=0.0)
    law: Literal["sign", "stick-slip"] = "sign"
    limit: float | None = setting(None, "N", min=0.0)

    def __post_init__(self) -> None:
        validate(self)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"horizon": 0}, "Demo.horizon must be ≥ 1 [control steps], got 0"),
        ({"horizon": 2.5}, "Demo.horizon must be an integer [control steps], got float 2.5"),
        ({"horizon": True}, "Demo.horizon must be an integer"),
        ({"sigma0": float("nan")}, "Demo.sigma0 must be finite [V], got nan"),
        ({"sigma0": 0.0}, "Demo.sigma0 must be > 0 [V], got 0.0"),
        ({"law": "coulomb"}, "Demo.law must be one of 'sign', 'stick-slip', got 'coulomb'"),
        ({"limit": -1.0}, "Demo.limit must be > 0 [N], got -1.0"),
    ],
)
def test_bad_values_are_refused_with_field_unit_and_value(kwargs, message):
    with pytest.raises(SettingError) as exc:
        Demo(**kwargs)
    assert message in str(exc.value)


def test_good_values_pass_and_ints_become_floats():
    d = Demo(horizon=3, sigma0=1, limit=None)
    assert d.sigma0 == 1.0 and isinstance(d.sigma0, float)


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("horizon", "abc", "must be an integer [control steps], got 'abc'"),
        ("sigma0", "x", "must be a real number [V], got 'x'"),
        ("nope", "1", "unknown setting 'nope'"),
    ],
)
def test_strings_are_parsed_by_the_field_type(name, text, message):
    with pytest.raises(SettingError) as exc:
        parse_value(Demo, name, text)
    assert message in str(exc.value)


def test_parsed_values_then_validate():
    assert parse_value(Demo, "limit", "none") is None
    assert parse_value(Demo, "sigma0", "2") == 2.0
    with pytest.raises(SettingError, match="finite"):
        Demo(sigma0=parse_value(Demo, "sigma0", "NaN"))
    with pytest.raises(SettingError, match="integer"):
        Demo(horizon=parse_value(Demo, "horizon", "2.5"))
