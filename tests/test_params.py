import dataclasses

import pytest

from grasp_twin.model.params import GraspParams, ParameterError


def test_derived_quantities_match_design_page():
    # model reference §4, "Derived at these values": k_w ≈ 17 994 N/m, m_w ≈ 0.366 g, J_G ≈ 2.094e-8 kg·m²
    p = GraspParams()
    assert p.k_w == pytest.approx(17994, rel=1e-4)
    assert p.m_w == pytest.approx(0.366e-3, rel=2e-3)
    assert p.J_G == pytest.approx(2.094e-8, rel=1e-3)
    assert p.J_m == pytest.approx(p.J_r + 0.5 * p.m_w * (p.r_s / p.gear_ratio) ** 2)
    assert p.k_t == p.k_v


@pytest.mark.parametrize(
    "name, value, unit",
    [
        ("R", -8.1, "Ω"),
        ("L", 0.0, "H"),
        ("J_g", -1e-8, "kg·m²"),
        ("E", 0.0, "Pa"),
        ("rho", -1.0, "kg/m³"),
        ("eta", 1.2, "–"),
    ],
)
def test_invalid_values_are_refused_naming_field_and_unit(name, value, unit):
    with pytest.raises(ParameterError) as err:
        GraspParams(**{name: value})
    assert repr(name) in str(err.value) and unit in str(err.value)


def test_zero_friction_is_allowed_but_negative_is_not():
    assert GraspParams(tau_c_g=0.0, b_m=0.0).tau_c_g == 0.0
    with pytest.raises(ParameterError, match="tau_c_g"):
        GraspParams(tau_c_g=-1e-3)


@pytest.mark.parametrize("value", ["8.1", True, None, float("nan"), float("inf")])
def test_wrong_types_and_non_finite_are_refused(value):
    with pytest.raises(ParameterError, match="'R'"):
        GraspParams(R=value)


def test_record_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        GraspParams().R = 1.0  # type: ignore[misc]


def test_toml_round_trip(tmp_path):
    p = GraspParams(R=7.5, tau_c_g=2e-3)
    p.to_toml(tmp_path / "p.toml")
    assert GraspParams.from_toml(tmp_path / "p.toml") == p


def test_toml_unknown_key_and_bad_value_name_the_line(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("R = 8.1\nk_vv = 0.04\n")
    with pytest.raises(ParameterError, match=r"unknown parameter 'k_vv'.*line 2"):
        GraspParams.from_toml(f)
    f.write_text("R = 8.1\n\nk_v = -0.04\n")
    with pytest.raises(ParameterError, match=r"'k_v' must be > 0 \[N·m/A\].*line 3"):
        GraspParams.from_toml(f)
    f.write_text('R = "eight"\n')
    with pytest.raises(ParameterError, match="'R' must be a real number"):
        GraspParams.from_toml(f)


def test_digest_tracks_values():
    assert GraspParams().digest() == GraspParams().digest()
    assert GraspParams().digest() != GraspParams(R=8.2).digest()
