"""Each grasp command in a smoke run, with assertions on what it writes."""

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.model import TRAJECTORY_COLUMNS, GraspParams, make_simulator, reference_from_seed
from grasp_twin.model.symbolic.equilibrium import equilibrium

runner = CliRunner()


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res.output


def test_params_json_is_name_to_si_value():
    out = json.loads(_ok(["params", "--json"]))
    assert out["R"] == 8.1 and out["k_w"] == pytest.approx(GraspParams().k_w)
    assert "k_v" in _ok(["params"])


def test_params_file_errors_are_reported(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("R = -1\n")
    res = runner.invoke(app, ["params", "--params", str(f)])
    assert res.exit_code != 0 and "'R' must be > 0" in res.output


def test_simulate_hold_writes_csv_metrics_and_plot(tmp_path):
    out = json.loads(
        _ok(["simulate", "--controller", "hold", "--seed", "3", "--steps", "50", "--out", str(tmp_path), "--json"])
    )
    rows = list(csv.reader((tmp_path / "trajectory.csv").open()))
    assert rows[0] == [n for n, _ in TRAJECTORY_COLUMNS]
    assert len(rows) == 52 and rows[-1][9:11] == ["", ""]  # N + 1 instants; no voltage after the last
    eq = equilibrium(theta_g=float(reference_from_seed(3)(0.0)))
    assert [float(v) for v in rows[1][1:9]] == pytest.approx(eq.x) and float(rows[1][9]) == pytest.approx(eq.u[0])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert (
        metrics["steps"] == 50
        and metrics["survived"]
        and metrics
        == out["metrics"]
        | {k: metrics[k] for k in ("controller", "seed", "friction", "reference", "settings", "setup")}
    )
    setup = metrics["setup"]  # what ran: the plant, the sensors, the estimator, the controller
    assert setup["plant"]["params"] == GraspParams().to_dict() and setup["plant"]["options"]["friction"] == "sign"
    assert setup["sensors"]["name"] == "ideal" and setup["estimator"]["name"] == "measured-state"
    assert setup["controller"]["name"] == "hold" and setup["controller"]["design_params"] == GraspParams().to_dict()
    assert (tmp_path / "episode.png").stat().st_size > 10_000


def test_simulate_open_loop_replays_the_csv(tmp_path):
    U = 3.0 + np.random.default_rng(0).normal(0, 1, (30, 2))
    f = tmp_path / "u.csv"
    f.write_text("V_1,V_2\n" + "\n".join(f"{float(a)!r},{float(b)!r}" for a, b in U) + "\n")
    _ok(["simulate", "--controller", f"open-loop:{f}", "--seed", "1", "--steps", "30", "--out", str(tmp_path / "r")])
    table = list(csv.reader((tmp_path / "r" / "trajectory.csv").open()))[1:]
    rows = np.array([[float(v) for v in r[:9]] for r in table])
    x0 = equilibrium(theta_g=float(reference_from_seed(1)(0.0))).x
    assert np.array_equal(rows[:, 1:9], make_simulator("c").rollout(x0, U))
    # a voltage beyond the supply is applied saturated, and the file says what was applied
    f.write_text("V_1,V_2\n1e9,-1e9\n3.0,3.0\n")
    _ok(["simulate", "--controller", f"open-loop:{f}", "--steps", "2", "--out", str(tmp_path / "s")])
    table = list(csv.reader((tmp_path / "s" / "trajectory.csv").open()))
    cols = table[0].index("V_1"), table[0].index("V_2")
    assert [float(table[1][c]) for c in cols] == [24.0, -24.0]
    f.write_text("V_1,V_2\n3.0,abc\n")
    res = runner.invoke(app, ["simulate", "--controller", f"open-loop:{f}", "--steps", "1", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "V_2 = 'abc' is not a number" in res.output


def test_linearize_json_has_the_modes():
    out = json.loads(_ok(["linearize", "--theta", "0.1", "--json"]))
    assert np.array(out["A"]).shape == (8, 8) and out["outputs"] == ["F_g", "theta_g"]
    lam = sorted(m["eigenvalue"][0] for m in out["modes"])
    assert lam[0] == pytest.approx(-9441, rel=1e-3) and out["modes"][-1]["damping"] is None
    assert "Coulomb" in _ok(["linearize"])


def test_codegen_writes_sources(tmp_path):
    _ok(["codegen", "--out", str(tmp_path)])
    sources = {"grasp_twin.c", "grasp_twin.h", "example.c", "Makefile"}
    assert {p.name for p in tmp_path.iterdir()} == sources | {"manifest.json"}
    from grasp_twin.model.manifest import read_manifest

    assert set(read_manifest(tmp_path, "codegen").files) == sources


def test_bench_sim_json_reports_ratios_against_numba():
    out = json.loads(_ok(["bench", "sim", "--steps", "20", "--batch", "20", "--repeats", "3", "--json"]))
    assert set(out["per_step_us"]) >= {"numba", "c", "c_batch", "casadi"}
    assert set(out["ratio_vs_numba"]) >= {"c", "c_batch"}
    # figures only: a timing is never asserted in the suite (the machine is shared)
    assert all(np.isfinite(v) and v > 0 for v in out["per_step_us"].values())


def test_simulate_a_controller_records_its_compute_time(tmp_path):
    out = json.loads(_ok(["simulate", "--controller", "lqr", "--steps", "40", "--out", str(tmp_path), "--json"]))
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert 0 < m["compute_median_s"] <= m["compute_p99_s"] and out["metrics"]["compute_p99_s"] == m["compute_p99_s"]
    res = runner.invoke(
        app, ["simulate", "--controller", "cmaes", "--set", "horizn=3", "--steps", "2", "--out", str(tmp_path)]
    )
    assert res.exit_code == 2 and "unknown setting" in res.output


def test_evaluate_writes_the_table(tmp_path):
    out = json.loads(
        _ok(
            [
                "evaluate",
                "--controller",
                "pid",
                "--seeds",
                "0:2",
                "--steps",
                "30",
                "--workers",
                "1",
                "--out",
                str(tmp_path),
                "--json",
            ]
        )
    )
    assert [r["seed"] for r in out["per_reference"]] == [0, 1] and out["table"]["survived"] == {"count": 2, "of": 2}
    assert json.loads((tmp_path / "evaluation.json").read_text())["table"] == out["table"]
    assert (tmp_path / "evaluation.png").exists()


def test_sweeps_write_json_and_png(tmp_path):
    small = ["--set", "popsize=6", "--set", "generations=3", "--set", "horizon=2"]
    _ok(
        [
            "sweep",
            "pareto",
            "--weights",
            "1e-3:1e-1:3",
            "--seeds",
            "0:1",
            "--steps",
            "5",
            "--workers",
            "1",
            "--out",
            str(tmp_path / "p"),
            *small,
        ]
    )
    res = json.loads((tmp_path / "p" / "pareto.json").read_text())
    assert [r["w_F"] for r in res["front"]] == pytest.approx([1e-3, 1e-2, 1e-1])
    # the ends of a front lie on its chord (distance 0): with three weights the knee is the middle one
    assert res["knee"]["w_F"] == pytest.approx(1e-2)
    _ok(
        [
            "sweep",
            "horizon",
            "--horizons",
            "1,3",
            "--seeds",
            "0:1",
            "--steps",
            "5",
            "--workers",
            "1",
            "--out",
            str(tmp_path / "h"),
            "--set",
            "popsize=6",
            "--set",
            "generations=3",
        ]
    )
    rows = json.loads((tmp_path / "h" / "horizon.json").read_text())["rows"]
    assert [r["horizon"] for r in rows] == [1, 3] and (tmp_path / "h" / "horizon.png").exists()


def test_bench_controllers_reports_ratios_to_cmaes():
    out = json.loads(_ok(["bench", "controllers", "--steps", "5", "--lockstep", "2", "--json"]))
    assert set(out["controllers"]) == {"cmaes", "cmaes-fast", "mpc", "mpc-qp", "lqr", "pid", "cmaes-fast ×2 lock step"}
    # the lock-step row's episode 0 is the single-episode row's reference and seed: the same voltages
    rows = out["controllers"]
    assert rows["cmaes-fast ×2 lock step"]["angle_err_pct"] == rows["cmaes-fast"]["angle_err_pct"]
    assert out["cmaes_over"]["cmaes"] == 1.0
    assert all(np.isfinite(v) and v > 0 for v in out["cmaes_over"].values())


def test_compare_puts_evaluations_in_one_table(tmp_path):
    for name in ("pid", "lqr"):
        _ok(
            [
                "evaluate",
                "--controller",
                name,
                "--seeds",
                "0:2",
                "--steps",
                "20",
                "--workers",
                "1",
                "--out",
                str(tmp_path / name),
            ]
        )
    rows = json.loads(
        _ok(["compare", str(tmp_path / "pid" / "evaluation.json"), str(tmp_path / "lqr" / "evaluation.json"), "--json"])
    )
    assert set(rows) == {"pid", "lqr"} and rows["pid"]["references"] == 2
    _ok(
        [
            "evaluate",
            "--controller",
            "pid",
            "--seeds",
            "0:3",
            "--steps",
            "20",
            "--workers",
            "1",
            "--out",
            str(tmp_path / "other"),
        ]
    )
    res = runner.invoke(
        app, ["compare", str(tmp_path / "pid" / "evaluation.json"), str(tmp_path / "other" / "evaluation.json")]
    )
    assert res.exit_code == 2 and "different references" in res.output


def test_lqr_designed_on_the_defaults_evaluated_on_a_plant_with_kv_5_percent_lower(tmp_path):
    # the case: --params is the controller's model, --plant-params the true plant
    (tmp_path / "plant.toml").write_text(f"k_v = {0.95 * 0.0438!r}\n")
    args = [
        "evaluate",
        "--controller",
        "lqr",
        "--seeds",
        "1000:1002",
        "--steps",
        "300",
        "--workers",
        "1",
        "--out",
        str(tmp_path / "mismatch"),
        "--json",
    ]
    out = json.loads(_ok(args + ["--plant-params", str(tmp_path / "plant.toml")]))
    assert out["design_params"]["k_v"] == 0.0438
    assert out["plant_params"]["k_v"] == pytest.approx(0.95 * 0.0438, rel=1e-12)
    assert out["table"]["survived"] == {"count": 2, "of": 2}
    nominal = json.loads(_ok(args[:-3] + ["--out", str(tmp_path / "nominal"), "--json"]))
    assert nominal["plant_params"]["k_v"] == 0.0438
    assert out["table"]["angle_err_pct"]["mean"] != nominal["table"]["angle_err_pct"]["mean"]


def test_simulate_on_a_plant_with_an_extra_state(tmp_path):
    # the current sensors' filter adds two states: the CSV, the harness and the estimator follow
    out = json.loads(
        _ok(
            [
                "simulate",
                "--controller",
                "pid",
                "--steps",
                "50",
                "--out",
                str(tmp_path),
                "--plant-option",
                "current_filter=2e-5",
                "--json",
            ]
        )
    )
    header = next(csv.reader((tmp_path / "trajectory.csv").open()))
    assert header[1:11] == [
        "theta_m1",
        "omega_m1",
        "theta_m2",
        "omega_m2",
        "theta_g",
        "omega_g",
        "I_1",
        "I_2",
        "I_f1",
        "I_f2",
    ]
    assert out["metrics"]["survived"]


def test_simulate_through_an_estimator_is_the_harness_episode(tmp_path):
    # `simulate --estimator` used to hand the estimator the channel names instead of the sensors (a crash)
    from grasp_twin.model.estimation.estimator import EstimatorSpec
    from grasp_twin.model.params import GraspParams
    from grasp_twin.model.realism.plant import Plant
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.model.reference import reference_from_seed
    from grasp_twin.oracle.harness import run_closed_loop
    from grasp_twin.oracle.registry import ControllerSpec, make_controller

    _ok(
        [
            "simulate",
            "--controller",
            "lqr",
            "--seed",
            "2",
            "--steps",
            "30",
            "--sensors",
            "realistic",
            "--observation",
            "proximal",
            "--estimator",
            "ekf",
            "--out",
            str(tmp_path),
            "--json",
        ]
    )
    m = json.loads((tmp_path / "metrics.json").read_text())
    spec = SensorSpec("realistic", "proximal")
    plant = Plant()
    est = EstimatorSpec("ekf").build(plant.model(), spec.build(plant.model()))
    res = run_closed_loop(
        make_controller(ControllerSpec("lqr"), GraspParams()),
        reference_from_seed(2),
        30,
        plant=plant,
        sensors=spec,
        estimator=est,
    )
    assert m["force_err_mean_pct"] == pytest.approx(res.episode.metrics().force_err_mean_pct, rel=1e-12)


def _own_default(fn, name):
    import inspect

    return inspect.signature(fn).parameters[name].default


def test_the_demo_runs_each_study_at_its_own_length_and_the_oracles_default_budget(tmp_path):
    # what `grasp demo` shows as a result is one: no study shorter than its own command's default
    # episodes; the CMA-ES sweeps (minutes at the oracle's budget) are smoke runs at that budget
    from grasp_twin.cli import demo, main
    from grasp_twin.oracle.cmaes import CMAESSettings
    from grasp_twin.oracle.sweeps import oracle_settings

    runs = demo._demo_studies(tmp_path, demo.DEMO, None, policy=True)
    sweeps = {main.sweep_pareto, main.sweep_horizon}
    assert {r.fn for r in runs} >= {main.evaluate, main.sweep_friction} | sweeps
    defaults = CMAESSettings()
    for r in runs:
        assert f"--steps {r.kwargs['steps']}" in r.command, r.label
        if r.fn in sweeps:
            assert r.smoke == f"{r.kwargs['steps']} steps an episode, not {_own_default(r.fn, 'steps')}", r.label
            assert not r.kwargs.get("settings") and "--set" not in r.command, r.label  # the oracle's defaults
            st = oracle_settings(r.kwargs["oracle"], {})
            assert st["popsize"] >= defaults.popsize and st["generations"] >= defaults.generations, r.label
            assert st["horizon"] == 5 and f"--oracle {r.kwargs['oracle']}" in r.command, r.label
        else:
            assert r.smoke is None and r.kwargs["steps"] >= _own_default(r.fn, "steps"), r.label


@pytest.mark.parametrize("rel", ["sweep/pareto", "sweep/horizon"])
def test_the_shipped_sweeps_are_full_runs_at_the_oracles_default_budget(rel):
    from grasp_twin.cli import demo, main
    from grasp_twin.model.manifest import read_manifest
    from grasp_twin.oracle.cmaes import CMAESSettings

    assert rel in demo.SHIPPED_SWEEPS
    folder = demo.SHIPPED_RESULTS / rel
    name = rel.split("/")[1]
    res = json.loads((folder / f"{name}.json").read_text())
    fn = {"pareto": main.sweep_pareto, "horizon": main.sweep_horizon}[name]
    st, d = res["settings"], CMAESSettings()
    assert (st["popsize"], st["generations"]) == (d.popsize, d.generations) and st.get("horizon", 5) == d.horizon
    assert res["steps"] >= _own_default(fn, "steps") and len(res["seeds"]) >= 2
    grid = res["front"] if name == "pareto" else res["rows"]
    assert len(grid) == len(
        main._log_range(_own_default(fn, "weights"))
        if name == "pareto"
        else main.parse_int_list(_own_default(fn, "horizons"), "--horizons", "horizons", 1)
    )
    prov = read_manifest(folder, f"sweep-{name}")  # made before manifests: its manifest written after, verified
    assert prov.command.startswith(f"grasp sweep {name} ") and f"--oracle {res['oracle']}" in prov.command
    assert prov.smoke is None and set(prov.files) == {f"{name}.json", f"{name}.png"}
    assert (folder / f"{name}.png").stat().st_size > 10_000


def test_a_shortened_demo_labels_every_shortened_run_a_smoke_run(tmp_path):
    from grasp_twin.cli import demo

    runs = demo._demo_studies(tmp_path, demo.DEMO, 5, policy=False)
    assert runs and all(r.smoke and r.smoke.startswith("5 steps an episode, not ") for r in runs)
    assert all(r.kwargs["steps"] == 5 and "--steps 5" in r.command for r in runs)
    # at a study's own length or longer a run is no smoke run
    runs = demo._demo_studies(tmp_path, demo.DEMO, demo.DEMO.eval_steps, policy=False)
    assert runs and not any(r.smoke for r in runs)


def test_compare_reads_an_evaluation_from_before_the_grip_figures(tmp_path):
    # an evaluation.json without the grip-torque and tension figures: their cells are "–", not a crash
    old_table = {
        "references": 1,
        "force_err_mean_pct": {"mean": 0.1, "worst": 0.1},
        "force_err_max_N": {"mean": 0.01, "worst": 0.01},
        "angle_err_pct": {"mean": 1.0, "worst": 1.0},
        "angle_err_mean_rad": {"mean": 1e-3, "worst": 1e-3},
        "est_theta_g_err_mean_rad": {"mean": 1e-4, "worst": 1e-4},
        "survived": {"count": 1, "of": 1},
        "compute_median_s": 1e-4,
        "compute_p99_s": 2e-4,
    }
    new_table = old_table | {
        "grip_torque_err_mean_mNm": {"mean": 0.25, "worst": 0.5},
        "est_grip_torque_err_rms_mNm": {"mean": 0.125, "worst": 0.375},
    }
    for name, table in (("old", old_table), ("new", new_table)):
        res = {"controller": name, "steps": 20, "friction": "sign", "per_reference": [{"seed": 0}], "table": table}
        (tmp_path / f"{name}.json").write_text(json.dumps(res))
    from grasp_twin.analysis.tables import ESTIMATOR_COLUMNS, METRIC_COLUMNS, estimator_cells, metric_cells

    grip = [i for i, (n, _) in enumerate(METRIC_COLUMNS) if n.startswith(("grip", "tension"))]
    assert [METRIC_COLUMNS[i][1] for i in grip] == ["mN·m"] * 3 + ["N"] * 2
    assert [metric_cells(old_table)[i] for i in grip] == ["–"] * 5
    assert [metric_cells(new_table)[i] for i in grip] == ["0.25 / 0.5"] + ["–"] * 4
    rms = [n for n, _ in ESTIMATOR_COLUMNS].index("τ̂_grip err rms")
    assert estimator_cells(old_table)[rms] == "–" and estimator_cells(new_table)[rms] == "0.125 / 0.375"
    assert estimator_cells(old_table)[0] == "0.1 / 0.1"  # θ̂_g in mrad
    out = _ok(["compare", str(tmp_path / "old.json"), str(tmp_path / "new.json")])
    assert "the estimator against the true plant" in out and "–" in out
