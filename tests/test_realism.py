"""Transmission realism (realism reference §2–3): the options' equations written out by hand, every
backend against the CasADi reference, passivity at every substep and an energy balance,
equilibrium and linearisation per option, and the clamped-jaw hysteresis loop."""

import json

import casadi as ca
import numpy as np
import pytest
from typer.testing import CliRunner

from grasp_twin.cli.app import app
from grasp_twin.model import GraspModel, GraspParams, ModelOptions, make_simulator
from grasp_twin.model.realism.hysteresis import clamped_sweep
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.presets import preset
from grasp_twin.model.symbolic.coefficients import kernel_forms
from grasp_twin.model.symbolic.dynamics import DT_SUBSTEP
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.symbolic.linearize import linearize

ALL_ON = ModelOptions(tendon_slack=True, tendon_friction=True, asymmetry=True, gearbox="directional")
SLACK = ModelOptions(tendon_slack=True)
ASYM = dict(asym_k_w=0.04, asym_r_s=-0.03, asym_k_v=0.02, asym_R=-0.05)


def _plants():
    """Three plants around the realistic preset: parameters scaled by up to ±15 %, deviations drawn."""
    rng = np.random.default_rng(3)
    base = GraspParams(T0=4.0, mu_t=0.05, **ASYM)
    out = []
    for _ in range(3):
        change = {
            n: getattr(base, n) * rng.uniform(0.85, 1.0 if n in ("eta", "eta_b", "fill", "alpha") else 1.15)
            for n in base.to_dict()
        }
        out.append(base.replace(**change))
    return out


def _rel(a, b, floor=1e-6):
    """Largest relative difference; values below ``floor`` (a stuck jaw's 1e-17 rad and 1e-15 rad/s
    of round-off) count absolutely."""
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), floor)))


def _hand_ode(p, o, x, v):
    """The options' equations as the docstring of dynamics._equations writes them, in NumPy."""
    th1, w1, th2, w2, thg, wg, i1, i2 = x[:8]
    d = lambda val, dev: (val * (1 + dev), val * (1 - dev)) if o.asymmetry else (val, val)  # noqa: E731
    kw, rs, kt, R = d(p.k_w, p.asym_k_w), d(p.r_s, p.asym_r_s), d(p.k_v, p.asym_k_v), d(p.R, p.asym_R)
    u = np.array([rs[0] * th1, rs[1] * th2]) / p.gear_ratio
    y = np.array([p.r_p * thg, -p.r_p * thg])
    w = np.array([w1, w2])
    T0 = p.T0 if (o.tendon_slack or o.tendon_friction) else 0.0
    clip = (lambda t: np.maximum(0.0, t)) if (o.tendon_slack or o.tendon_friction) else (lambda t: t)
    if o.tendon_friction:
        q = x[8:10]
        kp, kd = np.array(kw) / p.node_split, np.array(kw) / (1 - p.node_split)
        Tp, Td = clip(T0 + kp * (u - q)), clip(T0 + kd * (q - y))
        E = np.exp(p.mu_t * p.wrap_angle)
        b = p.node_time * (kp + E * kd)
        qdot = (np.maximum(0, Tp - E * Td) - np.maximum(0, Td - E * Tp)) / b
    else:
        Tp = Td = clip(T0 + np.array(kw) * (u - y))
    if o.gearbox == "directional":  # 1/η while driving (ω·T > 0), η_b while back-driven
        factor = np.where(w * Tp > 0, 1 / p.eta, np.where(w * Tp < 0, p.eta_b, 0.5 * (1 / p.eta + p.eta_b)))
    else:
        factor = np.full(2, 1 / p.eta)
    load = np.array(rs) / p.gear_ratio * factor * Tp
    sgn = np.sign
    dw = (np.array([kt[0] * i1, kt[1] * i2]) - p.b_m * w - p.tau_c_m * sgn(w) - load) / p.J_m
    dwg = (p.r_p * (Td[0] - Td[1]) - p.b_g * wg - p.tau_c_g * sgn(wg)) / p.J_G
    dI = (v - np.array(kt) * w - np.array(R) * np.array([i1, i2])) / p.L
    out = [w1, dw[0], w2, dw[1], wg, dwg, dI[0], dI[1]]
    return np.array(out + (list(qdot) if o.tendon_friction else [])), Tp, Td


@pytest.mark.parametrize(
    "options", [ALL_ON, SLACK, ModelOptions(asymmetry=True), ModelOptions(tendon_friction=True)], ids=lambda o: o.key()
)
def test_the_options_solve_the_equations_written_by_hand(options):
    rng = np.random.default_rng(1)
    for p in _plants():
        m = GraspModel(p, options)
        eq = equilibrium(p, options=options)
        for _ in range(5):
            x = eq.x + rng.normal(0, 1, m.nx) * np.array([2, 5, 2, 5, 0.05, 3, 0.2, 0.2] + [2e-4] * (m.nx - 8))
            v = rng.uniform(-10, 10, 2)
            want, _Tp, Td = _hand_ode(p, options, x, v)
            got = np.asarray(m.ode_applied(x, v)).ravel()
            assert np.allclose(got, want, rtol=1e-10, atol=1e-9 * np.abs(want).max()), got - want
            F = np.asarray(m.outputs(x)).ravel()
            assert np.allclose(F, [Td[0], Td[1], p.r_p / (2 * p.r_tip) * Td.sum()], rtol=1e-12, atol=1e-12)
    # a tendon pushed below zero stretch carries nothing: slack
    m = GraspModel(GraspParams(), SLACK)
    assert np.asarray(m.tensions(np.zeros(8))).ravel().tolist() == [0.0, 0.0]


def test_the_paper_structure_is_unchanged():
    # the paper's kernel (21 coefficients, key and states as before the options existed)
    assert ModelOptions().key() == "sign-2e-06-0.1" and kernel_forms(ModelOptions()).nc == 21
    assert GraspModel().nx == 8 and preset("paper") == Plant()


def _moving(p, o, steps):
    """A start where every body moves (the jaw at 5–9 rad/s, well past the nodes' stick band) and
    keeps moving for ``steps``: no velocity near zero, so no Coulomb chatter (model reference §3),
    and the backends can be held to round-off. At 1.5 V for 100 steps the jaw of some plants
    was still inside the band, stuck at a torque balance that each build rounds its own way."""
    eq = equilibrium(p, options=o)
    dv = 4.0
    x0 = make_simulator("c", params=p, options=o).rollout(eq.x, np.tile(eq.u + [dv, -dv], (150, 1)))[-1]
    k = np.arange(steps)
    U = eq.u + np.stack([dv + 0.3 * np.sin(2 * np.pi * 5 * k / 1000), -dv + 0.3 * np.cos(2 * np.pi * 7 * k / 1000)], 1)
    return x0, U


@pytest.mark.parametrize(
    "options", [ALL_ON, SLACK, ModelOptions(friction="stick-slip", tendon_friction=True)], ids=lambda o: o.key()
)
def test_every_backend_matches_the_reference_with_the_options(options):
    plants = _plants()
    c, ref = make_simulator("c", options=options), make_simulator("casadi", options=options)
    backends = {"c": c} | ({"numba": make_simulator("numba", options=options)} if options is ALL_ON else {})
    starts = []
    for p in plants:
        x0, U = _moving(p, options, 8)
        starts.append((x0, U))
        want = ref.rollout(x0, U, params=p)
        for name, sim in backends.items():
            assert _rel(sim.rollout(x0, U, params=p), want) < 1e-6, name
    # a plant per trajectory in one batch call, and the horizon cost, against the reference
    X = np.stack([s[0] for s in starts])
    U0 = np.stack([s[1][0] for s in starts])
    want = np.stack([ref.step(x, u, params=p) for x, u, p in zip(X, U0, plants)])
    Useq = np.stack([s[1][:1] for s in starts])
    ref_cost = np.array(
        [ref.horizon_cost(X[j], Useq[j : j + 1], np.zeros(500), 1.0, 0.005, params=p)[0] for j, p in enumerate(plants)]
    )
    for name, sim in backends.items():
        assert _rel(sim.step_batch(X, U0, params=plants), want) < 1e-6, name
        cost = np.array(
            [
                sim.horizon_cost(X[j], Useq[j : j + 1], np.zeros(500), 1.0, 0.005, params=p)[0]
                for j, p in enumerate(plants)
            ]
        )
        assert _rel(cost, ref_cost) < 1e-6, name


def _substeps(m, x, U):
    acc = m.substep.mapaccum(500)
    X = [np.asarray(x, float)[:, None]]
    for u in U:
        X.append(np.asarray(acc(X[-1][:, -1], ca.repmat(ca.DM(u), 1, 500))))
    return np.hstack(X)


def test_friction_nodes_only_dissipate_and_the_energy_balance_closes():
    p = GraspParams(T0=5.0, mu_t=0.01, **ASYM)  # μΦ ≈ 0.03: the nodes stick and slide
    o = ALL_ON
    m = GraspModel(p, o)
    eq = equilibrium(p, options=o)
    k = np.arange(30)
    U = eq.u + 12.0 * np.stack(
        [np.sign(np.sin(2 * np.pi * 50 * k / 1000 + 0.1)), np.sign(np.sin(2 * np.pi * 35 * k / 1000 + 1))], 1
    )
    X = _substeps(m, eq.x, U)[:, :-1]  # every substep's start state
    V = np.repeat(np.clip(U, -p.V_max, p.V_max), 500, axis=0).T
    T = np.asarray(m.tensions(X))  # T_p1, T_p2, T_d1, T_d2
    xdot = np.asarray(m.ode_applied(X, V))
    qd = xdot[[m.index("q_1"), m.index("q_2")]]
    node_power = (T[:2] - T[2:]) * qd
    assert node_power.min() >= 0.0  # friction never creates energy, at any substep
    assert (qd != 0).mean() > 0.05 and (qd == 0).mean() > 0.05  # and the run has both slip and stick
    # energy balance, left-point sums of the Euler substeps: supplied = Δ stored + dissipated
    ix = {n: m.index(n) for n in m.state_names}
    w, cur = X[[ix["omega_m1"], ix["omega_m2"]]], X[[ix["I_1"], ix["I_2"]]]
    wg = X[ix["omega_g"]]
    R = np.array([p.R * (1 + p.asym_R), p.R * (1 - p.asym_R)])[:, None]
    rs = np.array([p.r_s * (1 + p.asym_r_s), p.r_s * (1 - p.asym_r_s)])[:, None]
    kw = np.array([p.k_w * (1 + p.asym_k_w), p.k_w * (1 - p.asym_k_w)])[:, None]
    kp, kd = kw / p.node_split, kw / (1 - p.node_split)
    a, b = 0.5 * (1 / p.eta + p.eta_b), 0.5 * (1 / p.eta - p.eta_b)
    gear_loss = rs / p.gear_ratio * w * (a * T[:2] + b * np.sign(w) * np.abs(T[:2]) - T[:2])
    assert gear_loss.min() >= -1e-12  # the directional gearbox is passive too
    loss = (
        (R * cur**2).sum(0)
        + (p.b_m * w**2 + p.tau_c_m * np.abs(w)).sum(0)
        + p.b_g * wg**2
        + p.tau_c_g * np.abs(wg)
        + gear_loss.sum(0)
        + node_power.sum(0)
    )
    supplied = (V * cur).sum(0)

    def stored(x):
        t = np.asarray(m.tensions(x)).ravel()
        return (
            0.5 * p.L * (x[ix["I_1"]] ** 2 + x[ix["I_2"]] ** 2)
            + 0.5 * p.J_m * (x[ix["omega_m1"]] ** 2 + x[ix["omega_m2"]] ** 2)
            + 0.5 * p.J_G * x[ix["omega_g"]] ** 2
            + (t[:2] ** 2 / (2 * kp.ravel())).sum()
            + (t[2:] ** 2 / (2 * kd.ravel())).sum()
        )

    x_end = _substeps(m, eq.x, U)[:, -1]
    e_in, e_loss = supplied.sum() * DT_SUBSTEP, loss.sum() * DT_SUBSTEP
    delta = stored(x_end) - stored(eq.x)
    # to Euler accuracy: the residual is O(Δt) of the energy that flowed
    assert abs(e_in - delta - e_loss) < 2e-3 * e_in, (e_in, delta, e_loss)
    # the symmetric gearbox (η in both directions) gives energy back when back-driven: not passive
    sym_loss = rs / p.gear_ratio * w * T[:2] * (1 / p.eta - 1)
    assert sym_loss.min() < 0


@pytest.mark.parametrize("options", [ALL_ON, SLACK, ModelOptions(tendon_friction=True)], ids=lambda o: o.key())
def test_equilibrium_holds_the_force_with_each_option(options):
    p = GraspParams(T0=6.0, **ASYM)
    eq = equilibrium(p, 0.05, options=options)
    m = GraspModel(p, options)
    assert eq.force == pytest.approx(p.F_ref, rel=1e-10)
    # at rest ode = 0 on every row but the kinematic ones, the nodes included
    xdot = np.asarray(m.ode_applied(eq.x, eq.u)).ravel()
    assert np.abs(xdot).max() < 1e-6
    if options.tendon_friction:  # the symmetric state in the stick band: T_p = T_d
        T = np.asarray(m.tensions(eq.x)).ravel()
        assert np.allclose(T[:2], T[2:], rtol=1e-10)
    if not options.asymmetry:  # the pre-tension moves the motors' zero by T0·τ/(r_s·k_w)
        shift = p.T0 * p.gear_ratio / (p.r_s * p.k_w)
        base = equilibrium(p, 0.05)
        assert eq.theta_m1 == pytest.approx(base.theta_m1 - shift, rel=1e-9)


def test_a_sticking_node_adds_no_dynamics_to_the_linearisation():
    plant = preset("realistic")
    sys = linearize(plant.params, options=plant.options)
    names = list(plant.model().state_names)
    q = [names.index("q_1"), names.index("q_2")]
    assert np.all(sys.A[q, :] == 0.0)  # in stick, q̇ = 0 whatever the state does
    lam = np.linalg.eigvals(sys.A)
    assert np.sum(np.abs(lam) < 1e-6) == 2 and lam.real.max() < 1e-9  # only the two nodes' zero poles


def test_paper_plant_has_no_hysteresis():
    s = clamped_sweep(preset("paper"), amplitude=2.0, period=0.2)
    assert abs(s.loop_width_N) < 1e-9 and abs(s.force_width_N) < 1e-9


@pytest.mark.parametrize("mu_t", [0.016, 0.1])
def test_node_loop_width_is_the_notes_back_of_envelope(mu_t):
    # realism reference §2: the proximal tension crosses the band ΔT = 2·T·sinh(μΦ) before the jaw side moves
    p = GraspParams(mu_t=mu_t)
    s = clamped_sweep(Plant(p, ModelOptions(tendon_friction=True)), amplitude=12.0 if mu_t > 0.05 else 4.0, period=1.0)
    T = p.F_ref * p.r_tip / p.r_p
    assert s.loop_width_N == pytest.approx(2 * T * np.sinh(p.mu_phi), rel=0.01)  # the rest is the node's lag
    assert s.backlash_jaw_rad == pytest.approx(s.loop_width_N / (p.k_w / p.node_split * p.r_p), rel=1e-12)
    # at s = 0.5, T0 = 0, the two sliding branches' distal tensions differ by the factor E = e^(μΦ)
    lo = p.F_ref - 0.5 * s.force_width_N
    assert (lo + s.force_width_N) / lo == pytest.approx(np.exp(p.mu_phi), rel=0.01)


def test_a_long_sweep_runs_in_chunks_and_keeps_a_bounded_number_of_samples(monkeypatch):
    # memory must not grow with the period (a 100 s sweep held 2·10⁷ samples, 23 GB): chunks of
    # CHUNK steps, and at most MAX_SAMPLES_PER_PERIOD samples of the last period
    from grasp_twin.model.realism import hysteresis

    plant = preset("realistic")
    whole = clamped_sweep(plant, amplitude=4.0, period=0.2)
    monkeypatch.setattr(hysteresis, "CHUNK", 3000)  # 40 000 steps: 13 chunks and a tail of 1000
    chunked = clamped_sweep(plant, amplitude=4.0, period=0.2)
    np.testing.assert_allclose(chunked.force, whole.force, rtol=1e-12)
    monkeypatch.setattr(hysteresis, "MAX_SAMPLES_PER_PERIOD", 500)
    few = clamped_sweep(plant, amplitude=4.0, period=0.2)
    assert len(few.force) <= 500 < len(whole.force) == 20_000
    assert few.loop_width_N == pytest.approx(whole.loop_width_N, rel=0.02)  # 0.4 ms apart still resolves it
    with pytest.raises(ValueError, match="at least 0.01 s"):
        clamped_sweep(plant, period=1e-3)


def test_hysteresis_command_writes_the_loop_and_refuses_bad_input(tmp_path):
    runner = CliRunner()
    res = runner.invoke(
        app, ["hysteresis", "--plant", "realistic", "--out", str(tmp_path), "--json", "--period", "0.5"]
    )
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "hysteresis.json").read_text())
    assert (tmp_path / "hysteresis.png").stat().st_size > 10_000
    assert data["plant"] == "realistic" and data["loop_width_N"] == pytest.approx(
        data["expected_loop_width_N"], rel=0.02
    )
    for args, where in (
        (["--plant", "bogus"], "--plant"),
        (["--amplitude", "-1"], "--amplitude"),
        (["--period", "0"], "--period"),
        (["--period", "1e-9"], "[0.01, 100] [s]"),
        (["--period", "101"], "--period"),
    ):
        res = runner.invoke(app, ["hysteresis", "--out", str(tmp_path), *args])
        assert res.exit_code == 2 and where in res.output and len(res.output.strip().splitlines()) == 1


def test_presets_and_the_new_parameters_refuse_what_they_cannot_be():
    from grasp_twin.model.params import ParameterError

    real = preset("realistic")
    o = real.options
    assert o.tendon_friction and o.tendon_slack and o.asymmetry and o.gearbox == "directional"
    assert real.params.mu_phi == pytest.approx(0.05, rel=0.01)  # docs/reference/realism.md's μΦ and its backlash
    with pytest.raises(ValueError, match="paper, realistic"):
        preset("lab")
    for bad, what in (
        ({"node_split": 1.0}, "< 1"),
        ({"node_time": 1e-6}, "> 1e-06"),
        ({"asym_R": -0.5}, "> -0.5"),
        ({"eta_b": 1.5}, "≤ 1"),
        ({"T0": -1.0}, "≥ 0"),
    ):
        with pytest.raises(ParameterError, match=what):
            GraspParams(**bad)
    with pytest.raises(ValueError, match="gearbox"):
        ModelOptions(gearbox="lossless")
    # every new field carries a source with a confidence word, as the randomised plants read it
    new = {"T0", "mu_t", "wrap_angle", "node_split", "node_time", "asym_k_w", "asym_r_s", "asym_k_v", "asym_R", "eta_b"}
    table = {name: source for name, _, source in GraspParams.table()}
    assert new <= set(table)
    for name in new:
        assert any(table[name].endswith(f"({w})") for w in ("low", "med", "high")), name


def test_linearisation_with_slack_or_equal_sides_is_the_papers():
    # at rest both tendons are taut, so slack changes nothing to first order; asymmetry with
    # zero deviations and a directional gearbox with η_b = 1/η are the paper's model exactly
    paper = linearize()
    for options, params in (
        (SLACK, GraspParams()),
        (ModelOptions(asymmetry=True), GraspParams()),
        (ModelOptions(gearbox="directional"), GraspParams(eta=1.0, eta_b=1.0)),
    ):
        base = paper if params == GraspParams() else linearize(params)
        sys = linearize(params, options=options)
        assert np.allclose(sys.A, base.A, rtol=1e-12, atol=1e-9) and np.allclose(sys.B, base.B, rtol=1e-12)
    # with the deviations on, the two sides' modes separate: the electrical poles −R_i/L differ
    lam = np.sort(np.linalg.eigvals(linearize(GraspParams(asym_R=0.05), options=ModelOptions(asymmetry=True)).A).real)
    assert lam[0] < np.sort(np.linalg.eigvals(paper.A).real)[0]
