"""The calibration: the bench log's format, the bench routine, the fit against the model, and the
calibrated evaluation."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.model.estimation.bench_log import BENCH_NAMES, BenchLogError, read_bench_log
from grasp_twin.model.estimation.calibrate import (
    CalibrateSettings,
    CalibrationError,
    calibrate,
    gains,
    holds,
    prior_std,
    rest_rows,
)
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.bench_routine import BenchRoutine, run_bench
from grasp_twin.oracle.evaluate import evaluate_scenario
from grasp_twin.oracle.registry import ControllerSpec
from grasp_twin.oracle.scenario import Scenario, ScenarioError

NOMINAL = GraspParams()
#: A paper-structure instrument off its nominal values in every fitted direction.
TRUE = NOMINAL.replace(r_p=NOMINAL.r_p * 1.1, E=NOMINAL.E * 0.8, eta=0.7, r_tip=NOMINAL.r_tip * 0.95)
#: A short routine (two jaw angles, three levels: 10 holds, 1.1 s) for the tests.
SHORT = BenchRoutine(jaw_angles=(0.0, 0.2), force_levels=(0.6, 1.0, 1.3), hold=0.08, move=0.03)
QUIET = BenchRoutine(**(asdict(SHORT) | {"fixture_angle_noise": 0.0, "fixture_force_noise": 0.0}))
runner = CliRunner()


@pytest.fixture(scope="module")
def quiet_log():
    """The routine on the paper-structure instrument TRUE, ideal sensors, a noiseless fixture."""
    return run_bench(Plant(TRUE), QUIET, sensors=SensorSpec("ideal", "all"))


def test_rest_rows_vanish_at_the_models_equilibrium_and_their_derivative_is_the_difference_quotient():
    # the rows are the model's own: at its holding equilibrium the torques are 0 and the force F_ref
    names = ("r_p", "E", "eta")
    f = rest_rows(NOMINAL, names)
    eq = equilibrium(NOMINAL, theta_g=0.2)
    r, dr = f(np.ones(3), eq.x, np.zeros(3))
    r = np.asarray(r).ravel()
    assert np.abs(r[:3]).max() < 1e-12  # N·m; holding torques are ~1.6e-2
    assert r[3] == pytest.approx(NOMINAL.F_ref, rel=1e-9)
    q, phi = np.array([1.05, 0.9, 0.95]), np.array([1.0, -1.0, 1.0])
    _, dr = f(q, eq.x, phi)
    for j in range(3):
        h = np.zeros(3)
        h[j] = 1e-6
        fd = (np.asarray(f(q + h, eq.x, phi)[0]) - np.asarray(f(q - h, eq.x, phi)[0])).ravel() / 2e-6
        assert np.allclose(np.asarray(dr)[:, j], fd, rtol=1e-6, atol=1e-12)


def test_priors_are_the_stated_tolerances_standard_deviations():
    # r_p is "low" (s = 0.25), r_tip "med–high" (0.06): σ = ln(1 + s)/√3 of the log-uniform law
    s = prior_std(("r_p", "r_tip"))
    assert s[0] == pytest.approx(math.log(1.25) / math.sqrt(3))
    assert s[1] == pytest.approx(math.log(1.06) / math.sqrt(3))
    # E carries the tendon's stiffness: E (high), d_w (low, squared), fill and alpha (med), L_w (low)
    var = lambda x: (math.log1p(x) / math.sqrt(3)) ** 2  # noqa: E731
    expected = math.sqrt(var(0.02) + 4 * var(0.25) + var(0.10) + var(0.10) + var(0.25))
    assert prior_std(("E",))[0] == pytest.approx(expected)
    assert prior_std(("r_p",), 0.5)[0] == pytest.approx(0.5 * s[0])
    with pytest.raises(CalibrationError, match="F_ref states no tolerance"):
        prior_std(("F_ref",))


def test_bench_log_round_trip_and_holds(quiet_log, tmp_path):
    path = quiet_log.write_csv(tmp_path / "bench.csv")
    back = read_bench_log(path)
    assert back.holds == quiet_log.holds == 10  # 2 angles × (3 up + 2 down)
    assert np.array_equal(back.segment, quiet_log.segment)
    for c in quiet_log.channels:
        assert np.array_equal(back.channels[c], quiet_log.channels[c])
    assert np.array_equal(back.V, quiet_log.V)
    H = holds(back)
    # each hold's settled force is the fixture's, and a squeeze's second visit to a level came down to it
    assert H.x.shape == (10, len(STATE_NAMES)) and H.F_g.shape == (10,)
    assert H.phi[3, 1] == -1 and H.phi[1, 1] == 1  # hold 1 climbed to 1.0 F_ref, hold 3 came down to it


def test_a_noiseless_log_of_a_paper_plant_gives_its_force_gain_exactly(quiet_log):
    cal = calibrate(quiet_log, NOMINAL)
    true = gains(TRUE)
    # G_θ: the force per motor angle, which the fixture's load cell and the encoders see at every hold
    assert cal.gains["G_theta"]["value"] == pytest.approx(float(true["G_theta"]), rel=1e-9)
    assert cal.gains["G_theta"]["nominal"] / float(true["G_theta"]) == pytest.approx(
        0.95 / (0.8 * 1.1), rel=1e-9
    )  # k_w·r_p/r_tip
    # the current's and the jaw's rows carry stiction that a hold does not resolve: within a few %
    assert cal.gains["G_I"]["value"] == pytest.approx(float(true["G_I"]), rel=0.03)
    assert cal.gains["G_jaw"]["value"] == pytest.approx(float(true["G_jaw"]), rel=0.03)
    assert cal.residual_rms["grip force"] < 1e-9
    assert cal.params.to_dict().keys() == NOMINAL.to_dict().keys()
    assert {f.name for f in cal.fields} == set(CalibrateSettings().fit)
    for f in cal.fields:
        assert f.low <= f.value <= f.high
    assert cal.estimate("eta").high <= 1.0  # the interval stays within the field's range


def test_without_a_prior_an_unidentifiable_set_is_refused(quiet_log):
    # r_p, r_tip, E, eta: three combinations of them are seen, so one direction is free
    with pytest.raises(CalibrationError, match="cannot determine"):
        calibrate(quiet_log, NOMINAL, CalibrateSettings(fit=("r_p", "r_tip", "E", "eta"), prior_scale=0.0))
    cal = calibrate(quiet_log, NOMINAL, CalibrateSettings(fit=("r_p", "E", "eta"), prior_scale=0.0))
    assert cal.gains["G_theta"]["value"] == pytest.approx(float(gains(TRUE)["G_theta"]), rel=1e-9)


def test_calibration_brings_a_drawn_realistic_plants_force_gain_within_two_percent():
    plant = PlantDistribution("realistic").plant(1, 0)  # full stated spread, a training-side plant
    cal = calibrate(run_bench(plant, SHORT, seed=3), NOMINAL)
    true = float(gains(plant.params)["G_theta"])
    assert abs(cal.gains["G_theta"]["nominal"] / true - 1) > 0.05  # the nominal model is far off
    # the short routine; the default one (21 holds of 0.2 s) gives ~0.5 %, the friction nodes' hysteresis
    assert abs(cal.gains["G_theta"]["value"] / true - 1) < 0.02


def test_read_bench_log_refuses_with_the_line_column_and_unit(tmp_path, quiet_log):
    path = quiet_log.write_csv(tmp_path / "ok.csv")
    lines = path.read_text().splitlines()
    cases = {
        "missing": (",".join(BENCH_NAMES[:-1]), "missing column"),
        "nan": (None, "F_g = 'nan' is not finite [N]"),
        "word": (None, "I_1 = 'x' is not a number [A]"),
        "step": (None, "t steps by"),
    }
    for name, (header, msg) in cases.items():
        body = list(lines)
        cells = body[5].split(",")
        if name == "missing":
            body = [header] + [",".join(r.split(",")[:-1]) for r in body[1:]]
        elif name == "nan":
            cells[BENCH_NAMES.index("F_g")] = "nan"
        elif name == "word":
            cells[BENCH_NAMES.index("I_1")] = "x"
        elif name == "step":
            cells[0] = "9.0"
        if name != "missing":
            body[5] = ",".join(cells)
        bad = tmp_path / f"{name}.csv"
        bad.write_text("\n".join(body) + "\n")
        with pytest.raises(BenchLogError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            read_bench_log(bad)
    few = tmp_path / "few.csv"
    few.write_text("\n".join(lines[:120]) + "\n")  # within the first hold or two
    with pytest.raises(BenchLogError, match="hold"):
        read_bench_log(few)


def test_bench_routine_settings_are_checked():
    with pytest.raises(SettingError, match="ascending"):
        BenchRoutine(force_levels=(1.0, 0.5))
    with pytest.raises(SettingError, match="±0.6 rad"):
        BenchRoutine(jaw_angles=(0.9,))
    with pytest.raises(SettingError, match="hold"):
        BenchRoutine(hold=-1.0)
    with pytest.raises(ValueError, match="channels='all'"):
        run_bench(Plant(), SHORT, sensors=SensorSpec("realistic", "proximal"))
    assert BenchRoutine(jaw_angles=[0.0, 0.1]).jaw_angles == (0.0, 0.1)  # a TOML array


def test_calibrated_evaluation_designs_each_plant_on_its_own_fit():
    scenario = Scenario(
        plant="realistic",
        plants=2,
        plant_seed=1,
        sensors="realistic",
        observation="proximal",
        estimator="ekf",
        calibrate=True,
        bench=asdict(SHORT),
    )
    parts = scenario.parts([0.0])
    res = evaluate_scenario(ControllerSpec("pid"), [0], 200, scenario, parts, workers=1)
    cal = res["calibration"]
    assert [c["plant"] for c in cal["per_plant"]] == [0, 1]
    assert cal["routine"] == asdict(SHORT)
    designs = [pp["design_params"] for pp in res["per_plant"]]
    assert designs[0] != designs[1] and all(d != NOMINAL.to_dict() for d in designs)
    assert res["design_params"] == NOMINAL.to_dict()  # what the plants were calibrated from
    for pp, c in zip(res["per_plant"], cal["per_plant"]):
        assert pp["design_params"] == c["params"]
        assert abs(c["gain_errors"]["G_theta"]) < abs(c["nominal_gain_errors"]["G_theta"])
    assert res["scenario"]["calibrate"] is True


def test_scenario_refuses_calibration_settings_without_calibrate(tmp_path):
    with pytest.raises(ScenarioError, match="take calibrate = true") as exc:
        Scenario(bench={"hold": 0.1}).parts([0.0])
    assert exc.value.fields == ("calibrate",)
    with pytest.raises(ScenarioError, match="BenchRoutine") as exc:
        Scenario(calibrate=True, bench={"hold": -1.0}).parts([0.0])
    assert exc.value.fields == ("bench",)
    path = tmp_path / "s.toml"
    path.write_text('calibrate = true\n[calibration]\nfit = ["r_p", "E"]\n')
    s = Scenario.from_toml(path)
    assert s.calibrate and s.calibration_settings().fit == ("r_p", "E")


def test_cli_bench_log_then_calibrate(tmp_path):
    out = tmp_path / "bench" / "b.csv"
    args = ["bench-log", "--out", str(out), "--plant-index", "0", "--plant-seed", "1"]
    sets = [x for k, v in (("hold", 0.08), ("move", 0.03)) for x in ("--set", f"{k}={v}")]
    r = runner.invoke(app, args + sets + ["--set", "jaw_angles=[0.0,0.2]", "--set", "force_levels=[0.6,1.0,1.3]"])
    assert r.exit_code == 0, r.output
    truth = out.with_suffix(".plant.toml")
    assert GraspParams.from_toml(truth) == PlantDistribution("realistic").plant(1, 0).params
    r = runner.invoke(
        app, ["calibrate", "--log", str(out), "--out", str(tmp_path / "cal"), "--truth", str(truth), "--json"]
    )
    assert r.exit_code == 0, r.output
    cal = GraspParams.from_toml(tmp_path / "cal" / "params.toml")
    assert cal != NOMINAL and cal.F_ref == NOMINAL.F_ref
    for bad, where in (
        (["calibrate", "--log", str(tmp_path / "none.csv")], "--log"),
        (["calibrate", "--log", str(out), "--fit", "r_p,nope"], "--fit"),
        (["bench-log", "--out", str(out), "--plant-spread", "0.5"], "--plant-spread"),
        (["evaluate", "--bench-set", "hold=0.1", "--steps", "10"], "--calibrate"),
    ):
        r = runner.invoke(app, bad)
        assert r.exit_code == 2 and where in r.output, r.output


def test_proximal_only_calibration_sees_the_tension_not_the_force_path(quiet_log, tmp_path):
    # without the fixture's columns, the motors' summed row: k_w/η (the tension per motor angle, seen
    # through the currents), with r_p/r_tip left at their prior
    path = tmp_path / "prox.csv"
    lines = quiet_log.write_csv(tmp_path / "full.csv").read_text().splitlines()
    path.write_text("\n".join(",".join(r.split(",")[:-2]) for r in lines) + "\n")
    log = read_bench_log(path)
    assert "F_g" not in log.channels and log.holds == 10
    with pytest.raises(CalibrationError, match="fixture=false"):
        calibrate(log, NOMINAL)
    cal = calibrate(log, NOMINAL, CalibrateSettings(fit=("E", "eta", "r_p", "r_tip"), fixture=False))
    ratio = lambda p: p.k_w / p.eta  # noqa: E731
    assert ratio(cal.params) / ratio(TRUE) == pytest.approx(1.0, abs=0.03)
    assert not cal.estimate("r_tip").learned and not cal.estimate("r_p").learned
    assert list(cal.residual_rms) == ["motor torques, summed"]


def test_cli_simulate_calibrated_runs_on_the_plants_calibration(tmp_path):
    args = [
        "simulate",
        "--controller",
        "pid",
        "--steps",
        "50",
        "--plant",
        "realistic",
        "--plants",
        "1",
        "--plant-seed",
        "1",
        "--calibrate",
        "--out",
        str(tmp_path / "sim"),
        "--json",
    ]
    sets = ["--bench-set", "hold=0.08", "--bench-set", "move=0.03", "--bench-set", "jaw_angles=[0.0,0.2]"]
    r = runner.invoke(app, args + sets)
    assert r.exit_code == 0, r.output
    import json

    cal = json.loads((tmp_path / "sim" / "plant-0" / "calibration.json").read_text())
    metrics = json.loads((tmp_path / "sim" / "plant-0" / "metrics.json").read_text())
    assert metrics["setup"]["controller"]["design_params"] == cal["params"] != NOMINAL.to_dict()
    r = runner.invoke(app, args[:-1] + ["--calibrate-set", "fit=[nope]"])
    assert r.exit_code == 2 and "--calibrate-set" in r.output and "nope" in r.output, r.output
