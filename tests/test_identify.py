"""grasp identify: friction and stiffness recovered from simulated proximal logs, within the
stated intervals; unidentifiable pairs flagged; bad logs refused; the LQR re-designed on the
identified parameters holds the force on a mismatched plant."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
from typer.testing import CliRunner

from grasp_twin.analysis.files import write_episode
from grasp_twin.cli.app import app
from grasp_twin.model.estimation.identify import (
    DEFAULT_FIT,
    IdentifySettings,
    LogError,
    ProximalLog,
    _common_projection,
    common_mode_step,
    identify,
    read_log,
    table,
)
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.sim.simulate import make_simulator
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.lqr import LQRIntegral

NOMINAL = GraspParams()
# the mismatched plant of the brief: motor Coulomb +30 %, tendon stiffness −10 % (through E), motor viscous ×2
TRUE = NOMINAL.replace(tau_c_m=1.3 * NOMINAL.tau_c_m, E=0.9 * NOMINAL.E, b_m=2.0 * NOMINAL.b_m)
FACTORS = {"tau_c_m": 1.3, "b_m": 2.0, "E": 0.9}


class Chirped:
    """A controller plus a chirp on both voltages (common mode, 2 → 40 Hz) and a smaller one on
    their difference: the excitation of the identification run."""

    def __init__(self, base, amp: float = 0.6, f0: float = 2.0, f1: float = 40.0, span: float = 2.0) -> None:
        self.base, self.amp, self.f0, self.f1, self.span = base, amp, f0, f1, span
        self.name, self.state_names = f"{base.name}+chirp", STATE_NAMES

    def reset(self, reference, x0):
        self.base.reset(reference, x0)

    def act(self, x, k):
        t = k * 1e-3
        phase = 2 * np.pi * (self.f0 * t + 0.5 * (self.f1 - self.f0) * t * t / self.span)
        return (
            self.base.act(x, k)
            + self.amp * np.sin(phase) * np.array([1.0, 1.0])
            + 0.3 * self.amp * np.sin(1.7 * phase) * np.array([1.0, -1.0])
        )


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """trajectory.csv of the nominal LQR plus a chirp on the mismatched plant (2 s)."""
    res = run_closed_loop(Chirped(LQRIntegral(NOMINAL)), reference_from_seed(3), 2000, plant=Plant(TRUE))
    assert res.episode.survived
    out = tmp_path_factory.mktemp("log")
    return write_episode(res.episode, out)["trajectory"]


def _noisy(log, seed: int):
    """The log with white sensor noise: 1e-4 rad on the angles, 1e-2 rad/s on the velocities, 1 mA
    on the currents (the dVRK's current noise is 1.0–1.3 mA, realism reference §4)."""
    rng = np.random.default_rng(seed)
    return dataclasses.replace(
        log,
        theta=log.theta + rng.normal(0, 1e-4, log.theta.shape),
        omega=log.omega + rng.normal(0, 1e-2, log.omega.shape),
        current=log.current + rng.normal(0, 1e-3, log.current.shape),
    )


def test_the_common_mode_step_is_the_reference_plant_and_its_derivative_is_right():
    # Φ against the C plant (500 Euler substeps) from states with both motors moving one way
    sim = make_simulator("c", TRUE)
    eq = equilibrium(TRUE)
    w1, w2 = STATE_NAMES.index("omega_m1"), STATE_NAMES.index("omega_m2")
    T = _common_projection()
    f = common_mode_step(NOMINAL, tuple(FACTORS))
    q = np.array(list(FACTORS.values()))
    Phi, dPhi = (np.asarray(a) for a in f(q))
    rng = np.random.default_rng(1)
    for _ in range(3):
        x = eq.x.copy()
        x[[w1, w2]] = rng.uniform(20.0, 40.0, 2)  # both motors winding up, fast enough not to reverse in 1 ms
        u = eq.u + TRUE.k_v * x[[w1, w2]] + rng.uniform(0.0, 1.0, 2)
        x1 = sim.step(x, u)
        assert np.all(x1[[w1, w2]] > 0)  # no motor reversed: the signs are data
        pred = Phi @ np.concatenate([T @ x, [u.mean(), 1.0, 1.0]])
        np.testing.assert_allclose(pred, T @ x1, rtol=1e-11, atol=1e-11)
    # central differences of Φ in each factor
    for i in range(q.size):
        h = 1e-4  # round-off of Φ (~1e-13) over h stays below the h² truncation
        dq = np.zeros(q.size)
        dq[i] = h
        fd = (np.asarray(f(q + dq)[0]) - np.asarray(f(q - dq)[0])) / (2 * h)
        np.testing.assert_allclose(dPhi[:, i].reshape(3, 6, order="F"), fd, rtol=1e-5, atol=1e-10)


def test_a_noise_free_log_of_the_plant_gives_its_parameters(logged):
    res = identify(read_log(logged), NOMINAL)
    for name, factor in FACTORS.items():
        assert res.estimate(name).factor == pytest.approx(factor, rel=1e-7)
    assert res.params.k_w == pytest.approx(TRUE.k_w, rel=1e-7)
    assert res.report["identifiability"]["unidentifiable"] == []


def test_a_noisy_log_gives_them_within_the_stated_intervals(logged):
    log = read_log(logged)
    s = IdentifySettings(confidence=0.99)
    res = identify(_noisy(log, 0), NOMINAL, settings=s)
    for name, factor in FACTORS.items():
        e = res.estimate(name)
        assert e.low < NOMINAL.__getattribute__(name) * factor < e.high, (name, e)
        assert e.high - e.low < 0.05 * e.value  # and the interval says something: under ±2.5 %
    # the intervals are calibrated: errors in units of the standard error have RMS ≈ 1 over seeds
    # (8 seeds: the RMS of 24 standard normals lies in [0.6, 1.4] with probability > 0.99)
    z = [
        (e.value - getattr(TRUE, e.name)) / e.std
        for seed in range(1, 9)
        for e in identify(_noisy(log, seed), NOMINAL).estimates
    ]
    assert 0.6 < float(np.sqrt(np.mean(np.square(z)))) < 1.4


def test_a_log_of_encoder_counts_with_differenced_velocities(logged):
    # realism reference §4: 4000 counts per motor turn, current noise σ ≈ 1.2 mA with a 0.19 mA LSB;
    # the velocity is the encoder difference over the interval before t_k (not the state ω(t_k)),
    # so it gives the friction signs only (fit_velocity off) and a band above its 1.57 rad/s quantum
    log = read_log(logged)
    count, lsb = 2 * np.pi / 4000, 1.9e-4
    rng = np.random.default_rng(0)
    theta = np.round(log.theta / count) * count
    omega = np.vstack([log.omega[:1], np.diff(theta, axis=0) / 1e-3])
    current = np.round((log.current + rng.normal(0, 1.2e-3, log.current.shape)) / lsb) * lsb
    coarse = dataclasses.replace(log, theta=theta, omega=omega, current=current)
    res = identify(coarse, NOMINAL, settings=IdentifySettings(omega_band=2.0, fit_velocity=False, confidence=0.99))
    assert res.report["residual_rms"]["omega_c"]["value"] is None
    for name in FACTORS:
        e = res.estimate(name)
        assert e.low < getattr(TRUE, name) < e.high, (name, e)
    assert res.params.k_w == pytest.approx(TRUE.k_w, rel=1e-3)  # the stiffness stays sharp; friction widens


def test_the_report_flags_e_and_alpha_and_what_the_log_does_not_see(logged):
    res = identify(read_log(logged), NOMINAL, fit=("tau_c_m", "b_m", "E", "alpha"))
    (u,) = res.report["identifiability"]["unidentifiable"]
    assert set(u["parameters"]) == {"E", "alpha"} and "product" in u["why"]
    assert u["direction"]["E"] == pytest.approx(-u["direction"]["alpha"])
    assert not res.estimate("E").identifiable and not res.estimate("alpha").identifiable
    assert res.estimate("tau_c_m").identifiable
    # their product still is the plant's: k_w recovered
    assert res.estimate("E").factor * res.estimate("alpha").factor == pytest.approx(0.9, rel=1e-7)
    assert res.params.k_w == pytest.approx(TRUE.k_w, rel=1e-7)
    # the jaw's friction and inertia do not enter the proximal common mode
    sens = res.report["sensitivity"]
    assert {"b_g", "tau_c_g", "J_g"} <= set(sens["not_seen"])
    assert any({"E", "alpha"} <= set(g) for g in sens["inseparable_groups"])
    assert "not identifiable" in table(res)
    # fitting the jaw's Coulomb friction: refused as unidentifiable, with the reason, the rest still fitted
    res = identify(read_log(logged), NOMINAL, fit=("tau_c_m", "b_m", "E", "tau_c_g"))
    (u,) = res.report["identifiability"]["unidentifiable"]
    assert u["parameters"] == ["tau_c_g"] and "jaw" in u["why"]
    assert not res.estimate("tau_c_g").identifiable and res.params.tau_c_g == pytest.approx(NOMINAL.tau_c_g, rel=1e-12)
    assert res.estimate("E").factor == pytest.approx(0.9, rel=1e-7)


def test_a_log_without_motion_is_refused(tmp_path):
    res = run_closed_loop(LQRIntegral(NOMINAL), reference_from_seed(0), 60, plant=Plant(TRUE))
    path = write_episode(res.episode, tmp_path)["trajectory"]
    with pytest.raises(LogError, match="intervals have both motors moving"):
        identify(read_log(path), NOMINAL, settings=IdentifySettings(omega_band=1e3))


# --- the command ----------------------------------------------------------------------------
runner = CliRunner()


def test_grasp_identify_writes_estimates_report_and_params(logged, tmp_path):
    r = runner.invoke(app, ["identify", "--log", str(logged), "--out", str(tmp_path / "id")])
    assert r.exit_code == 0, r.output
    import json

    data = json.loads((tmp_path / "id" / "identify.json").read_text())
    assert data["estimates"]["E"]["factor"] == pytest.approx(0.9, rel=1e-6)
    p = GraspParams.from_toml(tmp_path / "id" / "params.toml")
    assert data["correlation"][0][0] == pytest.approx(1.0)
    r = runner.invoke(app, ["identify", "--log", str(logged), "--out", str(tmp_path / "id2"), "--fit", "E,alpha"])
    assert r.exit_code == 0 and "only their product is identifiable" in r.output
    strict = json.loads(
        (tmp_path / "id2" / "identify.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the JSON")
    )  # no NaN: null where undetermined
    assert strict["estimates"]["E"]["low"] is None and strict["covariance_factors"][0][0] is None
    assert p.E == pytest.approx(TRUE.E, rel=1e-6) and p.b_m == pytest.approx(TRUE.b_m, rel=1e-6)
    assert p.alpha == NOMINAL.alpha  # not fitted: nominal kept
    assert "| tau_c_m |" in (tmp_path / "id" / "identify.md").read_text()


def _rewrite(src, dst, edit):
    rows = list(csv.reader(src.open()))
    edit(rows)
    with dst.open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    return dst


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda rows: [r.pop(j) for j in [rows[0].index("I_2")] for r in rows], "missing column(s) I_2"),
        (lambda rows: rows.__delitem__(slice(6, None)), "rows, need at least"),
        (lambda rows: rows[5].__setitem__(rows[0].index("omega_m1"), "nan"), "line 6: omega_m1 = 'nan' is not finite"),
        (lambda rows: rows[5].__setitem__(rows[0].index("V_1"), ""), "line 6: V_1 = '' is not a number"),
        (lambda rows: rows[7].__setitem__(0, "1.0"), "t steps by"),
    ],
)
def test_a_bad_log_is_refused_in_one_line(logged, tmp_path, edit, message):
    bad = _rewrite(logged, tmp_path / "bad.csv", edit)
    r = runner.invoke(app, ["identify", "--log", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    assert message in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()  # refused before any work or output


@pytest.mark.parametrize(
    "args, message",
    [
        (["--fit", "E,nope"], "unknown parameter(s) nope"),
        (["--fit", ","], "name at least one parameter"),
        (["--set", "window=1"], "window"),
    ],
)
def test_bad_options_are_refused_in_one_line(logged, tmp_path, args, message):
    r = runner.invoke(app, ["identify", "--log", str(logged), "--out", str(tmp_path / "o"), *args])
    assert r.exit_code == 2 and message in r.output and len(r.output.strip().splitlines()) == 1


# --- the closing figure ---------------------------------------------------------------------
def lqr_before_after(
    design: GraspParams,
    plant: GraspParams,
    seeds=(0, 1),
    steps: int = 1500,
    log_steps: int = 2000,
    noise_seed: int | None = None,
    fit: tuple[str, ...] = DEFAULT_FIT,
) -> dict:
    """The LQR's force error on ``plant`` when designed on ``design``, then when re-designed on
    the parameters identified from a log (the design's LQR + chirp) of that plant; with
    ``noise_seed``, the log carries the sensor noise of :func:`_noisy`. Any GraspParams."""

    def run(p: GraspParams, seed: int):
        return run_closed_loop(LQRIntegral(p), reference_from_seed(seed), steps, plant=Plant(plant)).episode.metrics()

    ep = run_closed_loop(Chirped(LQRIntegral(design)), reference_from_seed(3), log_steps, plant=Plant(plant)).episode
    col = lambda *names: np.stack([ep.state(n) for n in names], axis=1)  # noqa: E731
    log = ProximalLog(
        t=ep.t,
        theta=col("theta_m1", "theta_m2"),
        omega=col("omega_m1", "omega_m2"),
        current=col("I_1", "I_2"),
        V=ep.U,
        source="lqr+chirp",
    )
    result = identify(log if noise_seed is None else _noisy(log, noise_seed), design, fit)
    before = [run(design, s) for s in seeds]
    after = [run(result.params, s) for s in seeds]
    mean = lambda ms, k: float(np.mean([getattr(m, k) for m in ms]))  # noqa: E731
    return {
        "identified": result,
        **{
            f"{w}_{k}": mean(ms, k)
            for w, ms in (("before", before), ("after", after))
            for k in ("force_err_mean_pct", "force_err_max_N", "angle_err_mean_rad")
        },
    }


def test_the_lqr_redesigned_on_identified_parameters_holds_the_force():
    fig = lqr_before_after(NOMINAL, TRUE, noise_seed=0)
    # designed on nominal it reads the force through the nominal k_w: ≈ 10 % off (k_w −10 %)
    assert fig["before_force_err_mean_pct"] > 5.0
    assert fig["after_force_err_mean_pct"] < 0.1 * fig["before_force_err_mean_pct"]
