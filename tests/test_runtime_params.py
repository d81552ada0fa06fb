"""Runtime parameters: every backend takes the plant as data, agrees with the CasADi
reference on random plants without a recompile, and runs a plant per trajectory."""

import casadi as ca
import numpy as np
import pytest
from test_coefficients import random_plants

from grasp_twin.model import GraspModel, GraspParams, SimulationDiverged, coulomb_quanta, make_simulator
from grasp_twin.model.sim.simulate import Plants
from grasp_twin.model.symbolic.equilibrium import equilibrium


def _rel(a, b):
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))


def _crosses_zero(model, x, U):
    """Whether a motor or jaw velocity changes sign at any substep of the reference run."""
    acc = model.substep_direct.mapaccum(500)
    for u in U:
        traj = np.asarray(acc(x, ca.repmat(ca.DM(u), 1, 500)))
        v = traj[[model.index(n) for n in ("omega_m1", "omega_m2", "omega_g")], :]
        if not np.all(np.sign(v) == np.sign(v[:, :1])):
            return True
        x = traj[:, -1]
    return False


@pytest.fixture(scope="module")
def plants():
    return random_plants(3, seed=11) + [GraspParams(b_m=0.0, tau_c_m=0.0)]


def _moving_case(p, steps=20):
    """conftest's moving case on plant p: the jaw sliding, every velocity away from zero."""
    eq = equilibrium(p)
    dv = 1.5
    x0 = make_simulator("c", params=p).rollout(eq.x, np.tile(eq.u + [dv, -dv], (150, 1)))[-1]
    k = np.arange(steps)
    U = eq.u + np.stack([dv + 0.3 * np.sin(2 * np.pi * 5 * k / 1000), -dv + 0.3 * np.cos(2 * np.pi * 7 * k / 1000)], 1)
    return x0, U


def test_every_backend_matches_the_reference_on_random_plants_without_recompiling(sims, plants):
    c, nb = make_simulator("c"), make_simulator("numba")
    lib, ext, mod = c.library_path, c._ext, nb._mod
    for p in plants:
        x0, U = _moving_case(p)
        # the premise of the 1e-6 agreement (model reference §3): no velocity crosses zero
        assert not _crosses_zero(GraspModel(p), x0, U), p
        ref = make_simulator("casadi", params=p).rollout(x0, U)
        c.set_params(p)
        nb.set_params(p)
        X = {
            "c": c.rollout(x0, U),
            "numba": nb.rollout(x0, U),
            "c per call": sims["c"].rollout(x0, U, params=p),
            "numba per call": sims["numba"].rollout(x0, U, params=p),
            "casadi set": None,
        }
        sims["casadi"].set_params(p)
        X["casadi set"] = sims["casadi"].rollout(x0, U)
        for name, Xb in X.items():
            assert _rel(Xb, ref) < 1e-6, (name, p)
        assert _rel(X["c"], X["numba"]) < 1e-9
        assert not np.allclose(ref, sims["casadi"].rollout(x0, U, params=GraspParams()))  # the plants differ
        # no compile: the same library and module objects, loaded once
        fresh = make_simulator("c", params=p)
        assert fresh.library_path == lib and fresh._ext is ext and make_simulator("numba", params=p)._mod is mod
    sims["casadi"].set_params(GraspParams())
    # a per-call plant leaves the held one alone
    assert sims["c"].params == GraspParams() and np.array_equal(sims["c"].rollout(x0, U), sims["c"].rollout(x0, U))


def test_zero_friction_coefficients_keep_the_pattern_and_agree(moving_case):
    # b_m = 0 and τ_c,m = 0: the folded model drops those terms, the kernels keep a zero
    # coefficient in the same place; results agree with the reference all the same
    x0, U = moving_case
    p = GraspParams(b_m=0.0, tau_c_m=0.0, b_g=0.0)
    ref = make_simulator("casadi", params=p).rollout(x0, U[:30])
    for backend in ("c", "numba"):
        sim = make_simulator(backend)
        assert _rel(sim.rollout(x0, U[:30], params=p), ref) < 1e-6, backend
    # on a chattering start the motors now have no quantum at all: only the jaw's remains
    assert coulomb_quanta(p)[1] == 0.0


@pytest.mark.parametrize("backend", ["c", "numba", "casadi"])
def test_a_plant_per_trajectory_equals_separate_runs(sims, moving_case, plants, backend):
    x0, U = moving_case
    X = sims["c"].rollout(x0, U[:40])
    n = 18 if backend == "casadi" else 40  # more than two blocks of 16 plus a tail for the fast ones
    per = [plants[j % len(plants)] for j in range(n)]
    sim = sims[backend]
    batch = sim.step_batch(X[:n], U[:n], params=per)
    grouped = np.empty_like(batch)
    for k, p in enumerate(plants):  # each plant's trajectories as a one-plant batch
        grouped[k :: len(plants)] = sim.step_batch(X[k : n : len(plants)], U[k : n : len(plants)], params=p)
    assert _rel(batch, grouped) < 1e-14
    # a single trajectory sums in another order (balanced tree, see model.symbolic.dynamics)
    single = np.stack([sim.step(X[j], U[j], params=per[j]) for j in range(n)])
    assert _rel(batch, single) < 1e-10
    table = sim.plants(per)
    assert isinstance(table, Plants) and np.array_equal(sim.step_batch(X[:n], U[:n], params=table), batch)
    # one plant for all, given per call, is the held-plant batch of that plant
    assert np.array_equal(
        sim.step_batch(X[:n], U[:n], params=plants[0]), sim.step_batch(X[:n], U[:n], params=[plants[0]] * n)
    )
    if backend != "casadi":
        assert _rel(batch, sims["casadi"].step_batch(X[:n], U[:n], params=per)) < 1e-6


def test_bad_plants_are_refused(sims, eq):
    X, U = np.stack([eq.x] * 3), np.stack([eq.u] * 3)
    with pytest.raises(ValueError, match="2 plants for 3 trajectories"):
        sims["c"].step_batch(X, U, params=[GraspParams()] * 2)
    with pytest.raises(TypeError, match=r"params\[1\] must be a GraspParams, got dict"):
        sims["numba"].step_batch(X, U, params=[GraspParams(), {"R": 8.0}, GraspParams()])
    with pytest.raises(TypeError, match="params must be a GraspParams, got float"):
        sims["c"].set_params(8.1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="c: need a C-contiguous float64 buffer of at least 21 values"):
        sims["c"]._ext.step_batch(np.zeros(5), X, U, np.empty_like(X), np.zeros(3, dtype=np.intc))


def test_divergence_in_a_batch_names_the_trajectory_of_the_unstable_plant(eq):
    # L = 10 nH: the electrical pole at R/L = 8e8 1/s is unstable for the 2 µs explicit step
    # (test_simulate); only trajectory 2 gets that plant
    per = [GraspParams(), GraspParams(), GraspParams(L=1e-8)]
    X, U = np.stack([eq.x] * 3), np.stack([eq.u + [0.5, 0.0]] * 3)
    for backend in ("c", "numba"):
        with pytest.raises(SimulationDiverged, match=r"I_1 = .* substep \d+, trajectory 2"):
            make_simulator(backend).step_batch(X, U, params=per)


def test_horizon_cost_and_outputs_follow_the_plant(sims, moving_case):
    x0, U = moving_case
    p = GraspParams(F_ref=10.0, k_v=0.042)
    rng = np.random.default_rng(3)
    cand = U[:2][None] + rng.normal(0, 0.2, (2, 2, 2))
    ref = 0.5 + 0.01 * np.sin(np.arange(1000) * 1e-3)
    costs = {b: s.horizon_cost(x0, cand, ref, 1.0, 0.01, params=p) for b, s in sims.items()}
    assert costs["c"] == pytest.approx(costs["casadi"], rel=1e-9)
    assert costs["numba"] == pytest.approx(costs["casadi"], rel=1e-9)
    assert costs["c"] != pytest.approx(sims["c"].horizon_cost(x0, cand, ref, 1.0, 0.01), rel=0.001)
    y = GraspModel(p).outputs(x0)
    assert _rel(sims["c"].outputs(x0, params=p), np.asarray(y).ravel()) < 1e-13
    assert _rel(sims["numba"].outputs(x0, params=p), np.asarray(y).ravel()) < 1e-13
    assert _rel(sims["casadi"].outputs(x0, params=p), np.asarray(y).ravel()) < 1e-13


def test_set_params_is_cheap_enough_for_a_reset(monkeypatch):
    # The env sets a plant per episode: no compile and no symbolic model built, only the
    # coefficients evaluated (what it costs is a benchmark's to say, not a timed assertion's).
    from grasp_twin.model.sim import build

    sim = make_simulator("c")
    plants = random_plants(20, seed=3)

    def no_compile(*args, **kwargs):
        raise AssertionError("set_params compiled a kernel")

    monkeypatch.setattr(build, "_compile", no_compile)
    monkeypatch.setattr(build, "load_numba", no_compile)
    for p in plants:
        sim.set_params(p)
        assert sim.params == p
    assert not sim._models.get(plants[-1])


def test_horizon_cost_with_a_plant_per_sequence_equals_one_plant_calls(sims, moving_case, plants):
    # 18 sequences (a block of 16 plus a tail), plants cycling; each equals its one-plant call
    x0, U = moving_case
    rng = np.random.default_rng(4)
    cand = U[:2][None] + rng.normal(0, 0.2, (18, 2, 2))
    ref = 0.5 + 0.01 * np.sin(np.arange(1000) * 1e-3)
    per = [plants[j % len(plants)] for j in range(18)]
    for backend in ("c", "numba"):
        sim = sims[backend]
        mixed = sim.horizon_cost(x0, cand, ref, 1.0, 0.01, params=per)
        one = np.array([sim.horizon_cost(x0, cand[j : j + 1], ref, 1.0, 0.01, params=per[j])[0] for j in range(18)])
        assert mixed == pytest.approx(one, rel=1e-12), backend
        assert np.array_equal(sim.horizon_cost(x0, cand, ref, 1.0, 0.01, params=sim.plants(per)), mixed)
    ref_cost = sims["casadi"].horizon_cost(x0, cand[:4], ref, 1.0, 0.01, params=per[:4])
    assert sims["c"].horizon_cost(x0, cand[:4], ref, 1.0, 0.01, params=per[:4]) == pytest.approx(ref_cost, rel=1e-9)
