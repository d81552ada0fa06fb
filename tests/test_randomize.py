"""Randomised plants: seeded, within the stated spreads, each with a holding equilibrium."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
import pytest

from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism import presets
from grasp_twin.model.realism.randomize import NoPlant, PlantDistribution, confidence_spread
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.dynamics import ModelOptions
from grasp_twin.model.symbolic.equilibrium import equilibrium


def _add_preset(monkeypatch, name, params):
    """A preset of the paper's options registered for the test's duration."""
    monkeypatch.setitem(presets.PRESETS, name, presets.preset_entry(name, "a test's preset", params, ModelOptions()))


@pytest.mark.parametrize(
    "source, spread",
    [
        ("est. from a Maxon RE 25 winding scaled to k_t (low–med)", 0.175),  # R
        ("dVRK io-config generator, Classic instrument axes (high)", 0.02),  # k_v
        ("est. (low; tension-proportional friction is a known refinement)", 0.25),  # tau_c_g
        ("instrument shaft length (low: real tendons are part hypotube)", 0.25),  # L_w
        ("dVRK large needle driver, yaw axis to tip (med–high)", 0.06),  # r_tip
        ("7×19 rope geometry (med)", 0.10),
        ("the paper", None),  # F_ref
        ("a (lowish) guess", None),
    ],
)
def test_the_confidence_word_of_each_source_gives_its_spread(source, spread):
    got = confidence_spread(source)
    assert got == (None if spread is None else pytest.approx(spread))


def test_the_task_and_the_supply_are_not_randomised_and_every_table_field_is():
    d = PlantDistribution()
    assert set(d.fixed()) == {"F_ref", "V_max"}
    assert set(d.spreads()) == {f.name for f in fields(GraspParams)} - {"F_ref", "V_max"}
    for p in d.samples(3, 5):
        assert (p.params.F_ref, p.params.V_max) == (12.57, 24.0)


def test_same_seed_same_plants_other_seed_other_plants():
    d = PlantDistribution()
    a, b, c = d.samples(7, 3), d.samples(7, 3), d.samples(8, 3)
    assert a == b
    assert all(x.params != y.params for x, y in zip(a, c))
    assert len({p.params for p in a}) == 3
    # plant k does not depend on how many are drawn beside it
    assert d.samples(7, 5)[:3] == a and d.plant(7, 2) == a[2]


def test_every_field_stays_in_its_bounds_and_the_spread_matches_the_stated_one():
    d = PlantDistribution()
    nominal, bounds, spreads = d.nominal.params, d.bounds(), d.spreads()
    rng = np.random.default_rng(0)
    draws = [d._draw(rng) for _ in range(3000)]  # the law itself (the equilibrium check rejects none here)
    for name, s in spreads.items():
        v = np.array([getattr(p, name) for p in draws])
        lo, hi = bounds[name]
        assert lo <= v.min() and v.max() <= hi, name
        x = getattr(nominal, name)
        if x == 0.0:  # a relative spread keeps a zero nominal at zero (e.g. no pre-tension, no asymmetry)
            assert np.all(v == 0.0), name
            continue
        if hi < x * (1 + s) * (1 - 1e-12):  # truncated at its upper limit (eta, eta_b ≤ 1)
            assert hi == pytest.approx(GraspParams.__dataclass_fields__[name].metadata["max"]), name
            continue
        assert (lo, hi) == (pytest.approx(x / (1 + s)), pytest.approx(x * (1 + s)))
        # ln f is uniform on [−ln(1+s), ln(1+s)]: std ln(1+s)/√3, median 1 (3000 draws: ±4 %)
        ln = np.log(v / x)
        assert ln.std() == pytest.approx(math.log(1 + s) / math.sqrt(3), rel=0.04), name
        assert abs(np.median(ln)) < 0.1 * math.log(1 + s), name
        # and the extremes are reached: the support is the stated one, not narrower
        assert ln.min() < -0.97 * math.log(1 + s) and ln.max() > 0.97 * math.log(1 + s), name


def test_the_spread_scale_multiplies_every_spread_and_zero_gives_the_nominal_plant():
    one, two = PlantDistribution().spreads(), PlantDistribution(spread_scale=2.0).spreads()
    assert two == {k: pytest.approx(2 * v) for k, v in one.items()}
    zero = PlantDistribution(spread_scale=0.0)
    assert all(p.params == zero.nominal.params for p in zero.samples(1, 3))


def test_every_sampled_plant_holds_the_force_in_equilibrium_at_the_check_angles():
    d = PlantDistribution(spread_scale=2.0, check_angles=(-0.45, 0.0, 0.45))
    for p in d.samples(11, 6):
        for theta in d.check_angles:
            eq = equilibrium(p.params, theta_g=theta, options=p.options)
            assert eq.force == pytest.approx(p.params.F_ref, rel=1e-6)
            assert np.abs(eq.u).max() <= p.params.V_max


def test_draws_without_equilibrium_are_drawn_again_and_refused_after_max_tries(monkeypatch):
    # a preset whose supply cannot hold F_ref: the holding voltage is ≈ 3.0 V at the defaults
    _add_preset(monkeypatch, "weak", GraspParams(V_max=1.0))
    with pytest.raises(NoPlant, match=r"preset 'weak'.*in 4 draws.*V_max = 1 V"):
        PlantDistribution("weak", max_tries=4).plant(0, 0)
    # at V_max = 3.05 V only the draws that need less than it are kept
    _add_preset(monkeypatch, "tight", GraspParams(V_max=3.05))
    for p in PlantDistribution("tight").samples(0, 4):
        assert np.abs(equilibrium(p.params).u).max() <= 3.05


def test_a_new_field_with_a_stated_confidence_is_randomised_without_a_change(monkeypatch):
    @dataclass(frozen=True)
    class MoreParams(GraspParams):
        mu_phi: float = field(
            default=0.3,
            metadata={"unit": "–", "source": "realism reference §2 (low)", "min": 0.0, "strict": False, "max": None},
        )
        k_ratio: float = field(
            default=1.0,
            metadata={"unit": "–", "source": "asymmetry", "spread": 0.05, "min": 0.0, "strict": True, "max": None},
        )
        guess: float = field(
            default=2.0, metadata={"unit": "–", "source": "nobody says", "min": 0.0, "strict": True, "max": None}
        )

    _add_preset(monkeypatch, "more", MoreParams())
    d = PlantDistribution("more")
    assert d.spreads()["mu_phi"] == 0.25 and d.spreads()["k_ratio"] == 0.05
    assert "guess" in d.fixed() and "guess" in d.describe()["fixed"]
    p = d.plant(0, 0).params
    assert isinstance(p, MoreParams) and p.mu_phi != 0.3 and p.guess == 2.0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"preset": "nope"}, r"unknown plant preset 'nope'; choose one of paper, realistic"),
        ({"spread_scale": -1.0}, r"spread_scale must be ≥ 0"),
        ({"spread_scale": float("nan")}, r"spread_scale must be finite"),
        ({"max_tries": 0}, r"max_tries must be ≥ 1"),
        ({"check_angles": ()}, r"check_angles must be a non-empty tuple"),
        ({"check_angles": (float("inf"),)}, r"check_angles"),
    ],
)
def test_bad_distributions_are_refused(kwargs, message):
    with pytest.raises((SettingError, ValueError), match=message):
        PlantDistribution(**kwargs)


def test_bad_seeds_and_counts_are_refused():
    d = PlantDistribution()
    with pytest.raises(ValueError, match="number of plants must be an integer ≥ 1, got 0"):
        d.samples(0, 0)
    with pytest.raises(ValueError, match="plant seed must be an integer ≥ 0, got -1"):
        d.plant(-1, 0)


def test_draws_whose_euler_substep_is_unstable_are_drawn_again(monkeypatch):
    # explicit Euler on the electrical pole −R/L needs R·Δt/L ≤ 2: L = R·Δt/2 is the edge, so about
    # half the draws (L lower or R higher) are unstable, and none of them may be kept
    from grasp_twin.model.symbolic.dynamics import DT_SUBSTEP
    from grasp_twin.model.symbolic.linearize import substep_stability

    p0 = GraspParams()
    _add_preset(monkeypatch, "edge", p0.replace(L=p0.R * DT_SUBSTEP / 2))
    kept = PlantDistribution("edge").samples(0, 4)
    assert all(substep_stability(p.params)[0] <= 1 + 1e-9 for p in kept)
    _add_preset(monkeypatch, "stiff", p0.replace(L=1e-6))
    with pytest.raises(NoPlant, match=r"preset 'stiff'.*in 3 draws.*explicit-Euler plant is unstable"):
        PlantDistribution("stiff", max_tries=3).plant(0, 0)
