"""The force path's geometry (model.realism.force_path): its closed form against hand arithmetic and an
independent Monte Carlo of the same law, the goal plants' factors, and the closed loop of a controller that
knows everything of its plant but r_p/r_tip."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest

from grasp_twin.model.realism.force_path import (
    blind_design,
    check_geometry_randomised,
    force_path_floor,
    geometry_factor,
    holding_window,
)
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.task.loop import FORCE_BAND

F_REF = 12.57  # the parameter table's F_ref [N]
BETA = FORCE_BAND / F_REF
FULL = PlantDistribution("realistic", 1.0)


def _trapezoid_tail(a: float, b: float, c: float) -> float:
    """P(X − Y > c), X ~ U(±a), Y ~ U(±b), a > b, for a − b ≤ c ≤ a + b: the density falls linearly from
    1/(2a) at a − b to 0 at a + b, so the tail is a triangle of area (a + b − c)²/(8ab)."""
    assert a - b <= c <= a + b
    return (a + b - c) ** 2 / (8 * a * b)


def test_the_closed_form_is_the_trapezoid_by_hand():
    # at the full spread ln f_rp ~ U(±ln 1.25) (r_p "low": s = 0.25) and ln f_rtip ~ U(±ln 1.06) (r_tip
    # "med–high": (0.10 + 0.02)/2); the grasp holds for ln G in [ln(1 − β) − ln τ, ln(1 + β) − ln τ]
    a, b = math.log(1.25), math.log(1.06)
    lo, hi = math.log(1 - BETA), math.log(1 + BETA)
    f = force_path_floor(FULL, F_REF, FORCE_BAND)
    assert f.log_support == pytest.approx((-(a + b), a + b), rel=1e-12)
    # τ* centres the window on the symmetric law: two equal tails beyond half its width
    assert f.best_scale == pytest.approx(math.sqrt(1 - BETA**2), rel=1e-12)
    assert f.lost_share == pytest.approx(2 * _trapezoid_tail(a, b, (hi - lo) / 2), rel=1e-9)  # 0.1226
    # τ = 1: the tails beyond ln(1 + β) and below ln(1 − β)
    assert f.lost_share_nominal == pytest.approx(_trapezoid_tail(a, b, hi) + _trapezoid_tail(a, b, -lo), rel=1e-9)
    assert f.lost_share < f.lost_share_nominal  # 0.1226 < 0.1304: aiming a little low loses fewer
    # a quarter spread: ln G within ±(ln 1.0625 + ln 1.015), inside the band at any τ near 1
    q = force_path_floor(PlantDistribution("realistic", 0.25), F_REF, FORCE_BAND)
    assert q.lost_share == 0 and q.lost_share_nominal == 0
    assert q.log_support[1] == pytest.approx(math.log(1.0625) + math.log(1.015), rel=1e-12)


@pytest.mark.parametrize("spread", [0.25, 1.0, 2.0])
def test_the_closed_form_agrees_with_a_monte_carlo_of_the_law(spread):
    # the law drawn independently: each radius's factor log-uniform on the distribution's stated support
    dist = PlantDistribution("realistic", spread)
    nominal, bounds = dist.nominal.params, dist.bounds()
    rng = np.random.default_rng(7)
    n = 400_000
    log_f = {k: rng.uniform(*np.log(np.array(bounds[k]) / getattr(nominal, k)), n) for k in ("r_p", "r_tip")}
    G = np.exp(log_f["r_p"] - log_f["r_tip"])
    f = force_path_floor(dist, F_REF, FORCE_BAND)
    for tau, share in ((f.best_scale, f.lost_share), (1.0, f.lost_share_nominal)):
        mc = np.mean(np.abs(tau * G - 1) > BETA)
        assert abs(mc - share) < 4 * math.sqrt(max(share * (1 - share), 1e-6) / n)
    err = np.abs(G - 1)
    assert f.mean_error == pytest.approx(err.mean(), abs=4 * err.std() / math.sqrt(n))
    assert f.lost_share <= min(np.mean(np.abs(t * G - 1) > BETA) for t in np.linspace(0.9, 1.1, 41)) + 3e-3


def test_the_goal_plants_factors_and_windows():
    plants = FULL.samples(0, 5)  # the held-out goal plants at the full spread (docs/results/sensorless.md)
    nominal = FULL.nominal.params
    G = np.array([geometry_factor(p.params, nominal) for p in plants])
    np.testing.assert_allclose(G - 1, [-0.1269, -0.1366, 0.2174, -0.0108, 0.1831], atol=6e-4)
    windows = [holding_window(g, BETA) for g in G]
    best = force_path_floor(FULL, F_REF, FORCE_BAND).best_scale
    assert [lo <= 1.0 <= hi for lo, hi in windows] == [True, True, False, True, True]  # plant 2: +2.7 N at τ = 1
    assert all(lo <= best <= hi for lo, hi in windows)  # at τ* = 0.980 every one holds, plant 2 by 0.07 N
    assert max(lo for lo, _ in windows) > 0.92 and min(hi for _, hi in windows) < 0.99  # a window 6 % wide


def test_refusals_name_what_was_wrong():
    with pytest.raises(ValueError, match=r"geometry factor must be finite and > 0 \[–\]"):
        holding_window(0.0, BETA)
    with pytest.raises(ValueError, match=r"relative force band must be in \(0, 1\)"):
        holding_window(1.0, 1.5)
    with pytest.raises(ValueError, match=r"F_ref must be finite and > 0 \[N\]"):
        force_path_floor(FULL, math.nan, FORCE_BAND)
    with pytest.raises(ValueError, match=r"force band must be in \(0, F_ref = 12.57\) \[N\]"):
        force_path_floor(FULL, F_REF, 20.0)
    with pytest.raises(ValueError, match="r_p and r_tip are not both randomised at spread scale 0"):
        check_geometry_randomised(PlantDistribution("realistic", 0.0))


def test_a_controller_blind_only_to_the_geometry_holds_g_tau_f_ref():
    """The privileged PID (the plant's own parameters, its true state) with r_tip set so that its r_p/r_tip is
    the nominal ratio over τ holds the plant's true tensions for τ·F_ref on the nominal geometry: F_g → G·τ·F_ref.
    On goal plant 2 (G = 1.217) that loses the grasp at τ = 1 and holds it at τ* (docs/experiments/blind_geometry.py
    runs the goal plants × 20 references and 100 more plants)."""
    from grasp_twin.oracle.evaluate import EpisodeTask, run_episode
    from grasp_twin.oracle.registry import ControllerSpec

    plant, nominal = FULL.plant(0, 2), FULL.nominal.params
    p = plant.params
    G = geometry_factor(p, nominal)
    opts = {k: v for k, v in asdict(plant.options).items() if k != "friction"}
    best = force_path_floor(FULL, F_REF, FORCE_BAND).best_scale
    ends = {}
    for tau in (1.0, best):
        blind = blind_design(p, nominal, tau)
        assert geometry_factor(blind, nominal) == pytest.approx(1 / tau, rel=1e-12)  # its r_p/r_tip: nominal/τ
        task = EpisodeTask(ControllerSpec("pid"), 1000, 600, blind.to_dict(), "sign", p.to_dict(), plant_options=opts)
        ends[tau] = run_episode(task).episode
    assert not ends[1.0].metrics().survived  # F_g crosses F_ref + 2.5 N on its way to 1.217·F_ref
    held = ends[best]
    assert held.metrics().survived
    F_end = float(np.mean(held.F_g[-100:]))
    assert F_end == pytest.approx(G * best * F_REF, rel=5e-3)  # 1.193·F_ref, within 0.07 N of the band


def test_the_command_prints_the_closed_form_and_each_plants_window():
    import json

    from typer.testing import CliRunner

    from grasp_twin.cli.app import app

    res = CliRunner().invoke(app, ["force-floor", "--plant-spread", "1", "--plants", "5", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    f = force_path_floor(FULL, F_REF, FORCE_BAND)
    assert out["lost_share"] == f.lost_share and out["best_scale"] == f.best_scale  # the same closed form
    assert [r["held_at_1"] for r in out["plants"]] == [True, True, False, True, True]
    assert all(r["held_at_best"] for r in out["plants"])
    assert out["plants"][2]["window"] == list(holding_window(out["plants"][2]["G"], f.band))
