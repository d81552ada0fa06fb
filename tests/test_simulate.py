"""The three backends of the control step agree with each other and with the symbolic model."""

import casadi as ca
import numpy as np
import pytest

from grasp_twin.model import GraspModel, GraspParams, ModelOptions, SimulationDiverged, coulomb_quanta, make_simulator
from grasp_twin.model.sim.build import build_c, cache_root


def _rel(a, b):
    """Largest elementwise relative difference."""
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))


def _rel_scaled(a, b):
    """Largest difference relative to each state's range over the run, at least 1e-3 of its
    unit (a stuck jaw rests at round-off, ~1e-18 rad, which is no scale to compare to)."""
    return float(np.max(np.abs(a - b).max(axis=0) / np.maximum(np.abs(b).max(axis=0), 1e-3)))


def test_moving_case_has_no_zero_crossing(model, moving_case):
    """The premise of the exact-agreement test, checked at every one of its 100 000 substeps."""
    x, U = moving_case
    acc = model.substep_direct.mapaccum(500)
    for u in U:
        traj = np.asarray(acc(x, ca.repmat(ca.DM(u), 1, 500)))
        v = traj[[1, 3, 5], :]
        assert np.all(np.sign(v) == np.sign(v[:, :1])) and np.all(np.abs(v) > 1.0)
        x = traj[:, -1]


def test_backends_agree_exactly_where_no_velocity_crosses_zero(sims, moving_case):
    x0, U = moving_case
    X = {b: s.rollout(x0, U) for b, s in sims.items()}
    assert _rel(X["c"], X["numba"]) < 1e-9
    assert _rel(X["c"], X["casadi"]) < 1e-6 and _rel(X["numba"], X["casadi"]) < 1e-6


def test_backends_agree_within_coulomb_quanta_where_velocities_chatter(sims, chatter_case):
    # model reference §3: where a velocity crosses zero, backends that round differently flip
    # differently; the difference is a few quanta τ_c·Δt/J in velocity, what those quanta
    # integrate to in position over the run, and their back-EMF current k_v·q/R.
    x0, U = chatter_case
    p = GraspParams()
    q = coulomb_quanta(p)
    T = len(U) * 1e-3
    tol = 5 * np.array(
        [q[1] * T, q[1], q[3] * T, q[3], q[5] * T * p.J_G / p.J_m, q[5], p.k_v * q[1] / p.R, p.k_v * q[3] / p.R]
    )
    X = {b: s.rollout(x0, U) for b, s in sims.items()}
    for other in ("numba", "casadi"):
        assert np.all(np.abs(X["c"] - X[other]).max(axis=0) <= tol), other
    # it is a chattering case: the jaw velocity changes sign between control steps
    assert np.any(np.diff(np.sign(X["casadi"][1:, 5])) != 0)


def test_step_rollout_and_batch_are_the_same_step(sims, moving_case):
    x0, U = moving_case
    for name, sim in sims.items():
        X = sim.rollout(x0, U[:20])
        stepped = [x0]
        for u in U[:20]:
            stepped.append(sim.step(stepped[-1], u))
        assert np.array_equal(np.array(stepped), X), name
    c = sims["c"]
    X = c.rollout(x0, U[:40])
    # 40 trajectories: more than two blocks of 16 plus a tail, with distinct states and voltages
    batch = c.step_batch(X[:40], U[:40])
    assert _rel(batch, X[1:41]) < 1e-12
    nb = sims["numba"].step_batch(X[:40], U[:40])
    assert _rel(batch, nb) < 1e-9


@pytest.mark.parametrize("friction", ["stick-slip"])
def test_friction_option_reaches_every_backend(friction, stick_model, chatter_case):
    x0, U = chatter_case
    X = {b: make_simulator(b, model=stick_model).rollout(x0, U[:50]) for b in ("casadi", "numba", "c")}
    assert _rel_scaled(X["c"], X["casadi"]) < 1e-6 and _rel_scaled(X["c"], X["numba"]) < 1e-6
    sign = make_simulator("c").rollout(x0, U[:50])
    assert not np.allclose(sign[:, 5], X["c"][:, 5])  # the laws differ where the jaw sticks


def test_divergence_names_state_and_step(eq):
    # An inductance of 10 nH puts the electrical pole at R/L = 8e8 1/s: explicit Euler at
    # 2 µs is unstable (|1 − Δt·R/L| ≫ 1) and the currents blow up within a few substeps.
    m = GraspModel(GraspParams(L=1e-8))
    U = np.tile(eq.u + [0.5, 0.0], (5, 1))
    for name in ("casadi", "numba", "c"):
        sim = make_simulator(name, model=m)
        message = r"I_1 = .* at control step 0, substep \d+ \(\|I_1\| bound 20 A\)"
        with pytest.raises(SimulationDiverged, match=message) as err:
            sim.rollout(eq.x, U)
        assert err.value.state == "I_1" and 0 < err.value.substep < 20, name
        # in a batch, the diverging trajectory is named (the first one rests exactly at x = 0, u = 0)
        with pytest.raises(SimulationDiverged, match="trajectory 1"):
            sim.step_batch(np.stack([np.zeros(8), eq.x]), np.array([[0.0, 0.0], eq.u + [0.5, 0.0]]))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_voltage_is_refused(sims, eq, bad):
    for sim in sims.values():
        with pytest.raises(ValueError, match=r"V_2 = .* is not finite \[V\]"):
            sim.step(eq.x, [3.0, bad])


def test_wrong_shapes_are_refused(sims, eq):
    with pytest.raises(ValueError, match="8 states"):
        sims["c"].step(eq.x[:7], eq.u)
    with pytest.raises(ValueError, match="2 voltages"):
        sims["c"].step(eq.x, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="voltage pairs"):
        sims["c"].step_batch(np.stack([eq.x, eq.x]), eq.u[None, :])


def test_outputs_agree_with_the_symbolic_model(sims, moving_case):
    x0, U = moving_case
    X = sims["c"].rollout(x0, U[:10])
    ref = np.asarray(sims["c"].model.outputs(X.T)).T
    assert _rel(np.array([sims["c"].outputs(x) for x in X]), ref) < 1e-13
    assert _rel(sims["casadi"].outputs(X), ref) == 0.0


def test_build_cache_is_keyed_by_structure_and_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path))
    m = GraspModel()
    lib = build_c(m).__file__
    mtime = (tmp_path / lib).stat().st_mtime_ns
    assert build_c(m).__file__ == lib and (tmp_path / lib).stat().st_mtime_ns == mtime  # loaded, not rebuilt
    # another parameter set is data for the same library; another friction law is another build
    other = build_c(GraspModel(GraspParams(R=8.2))).__file__
    stick = build_c(GraspModel(options=ModelOptions(friction="stick-slip"))).__file__
    assert other == lib and (tmp_path / lib).stat().st_mtime_ns == mtime and stick != lib
    assert cache_root() == tmp_path and all(str(tmp_path) in p for p in (lib, stick))
    assert len(list(tmp_path.glob("c-*"))) == 2 and not list(tmp_path.rglob("*.tmp"))


def test_simulators_pickle(sims, moving_case):
    import pickle

    x0, U = moving_case
    for sim in sims.values():
        clone = pickle.loads(pickle.dumps(sim))
        assert np.array_equal(clone.rollout(x0, U[:5]), sim.rollout(x0, U[:5]))
    # the plant travels with it
    c = make_simulator("c")
    c.set_params(GraspParams(R=8.5))
    clone = pickle.loads(pickle.dumps(c))
    assert clone.params == GraspParams(R=8.5) and np.array_equal(clone.rollout(x0, U[:5]), c.rollout(x0, U[:5]))


def test_the_smoothed_law_is_refused_for_simulation():
    with pytest.raises(ValueError, match="tanh friction law is for derivatives"):
        make_simulator("c", options=ModelOptions(friction="tanh"))


def test_horizon_cost_agrees_across_backends_and_with_its_definition(sims, moving_case):
    # the CMA-ES objective: Σ over every substep of w_θ·|θ_g − ref| + w_F·|F_g − F_ref|
    x0, U = moving_case
    rng = np.random.default_rng(3)
    cand = U[:3][None] + rng.normal(0, 0.2, (4, 3, 2))  # 4 candidates, H = 3, still sliding
    ref = 0.5 + 0.01 * np.sin(np.arange(1500) * 1e-3)
    costs = {b: s.horizon_cost(x0, cand[:2] if b == "casadi" else cand, ref, 1.0, 0.01) for b, s in sims.items()}
    assert costs["c"] == pytest.approx(costs["numba"], rel=1e-9)
    assert costs["c"][:2] == pytest.approx(costs["casadi"], rel=1e-9)
    # by hand from the reference substep, for the first candidate
    m, x, total = sims["c"].model, x0.copy(), 0.0
    step = m.substep_direct.mapaccum(500)
    for h in range(3):
        traj = np.asarray(step(x, ca.repmat(ca.DM(cand[0, h]), 1, 500)))
        F = np.asarray(m.outputs(traj))[2]
        total += np.sum(np.abs(traj[4] - ref[h * 500 : (h + 1) * 500]) + 0.01 * np.abs(F - m.params.F_ref))
        x = traj[:, -1]
    assert costs["c"][0] == pytest.approx(total, rel=1e-9)
    with pytest.raises(ValueError, match="ref must hold 1500"):
        sims["c"].horizon_cost(x0, cand, ref[:10], 1.0, 0.01)


def test_horizon_cost_of_many_start_states_in_one_call_equals_one_call_each(sims, moving_case):
    # G episodes' populations stacked: sequence j starts from x0[j // (n/G)] along ref[j // (n/G)]
    x0, U = moving_case
    rng = np.random.default_rng(5)
    X0 = np.stack([x0, x0 + 1e-3 * rng.normal(size=x0.shape), x0 - 2e-3 * rng.normal(size=x0.shape)])
    REF = 0.5 + 0.01 * rng.normal(size=(3, 1000))
    cand = U[:2][None] + rng.normal(0, 0.2, (9, 2, 2))  # G = 3 groups of 3 candidates, H = 2
    for b in ("c", "numba"):
        sim = sims[b]
        want = np.concatenate([sim.horizon_cost(X0[g], cand[3 * g : 3 * g + 3], REF[g], 1.0, 0.01) for g in range(3)])
        assert np.array_equal(sim.horizon_cost(X0, cand, REF, 1.0, 0.01), want)  # 17 sequences pad two blocks too
        assert np.array_equal(sim.horizon_cost_unchecked(X0, cand, REF, 1.0, 0.01), want)
    casadi = sims["casadi"].horizon_cost(X0[1:], cand[[3, 6]], REF[1:], 1.0, 0.01)
    assert casadi == pytest.approx(np.r_[want[3], want[6]], rel=1e-9)  # groups of one on the reference backend
    with pytest.raises(ValueError, match="multiple of G"):
        sims["c"].horizon_cost(X0[:2], cand, REF[:2], 1.0, 0.01)
    with pytest.raises(ValueError, match=r"ref must hold \(3, 1000\)"):
        sims["c"].horizon_cost(X0, cand, REF[0], 1.0, 0.01)


def test_unchecked_batch_step_equals_the_checked_one_and_bounds_flag_divergence(sims, moving_case):
    x0, U = moving_case
    X = np.stack([x0, x0 * 1.001])
    for b in ("c", "numba"):
        sim = sims[b]
        np.testing.assert_array_equal(sim.step_batch_unchecked(X, U[:2]), sim.step_batch(X, U[:2]))
    bad = X.copy()
    bad[1, 0] = np.inf
    assert sims["c"].within_bounds(bad).tolist() == [True, False]
