"""The CMA-ES oracles' voltage-change term w_dV·Σ_h ‖V^h − V^{h−1}‖²: its value, what it does to
the dither, that both oracles rank by the same J, and that w_dV = 0 is the paper's oracle."""

import numpy as np
import pytest

from grasp_twin.learning.collect import CollectConfig
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle import cmaes, fast_cmaes
from grasp_twin.oracle.cmaes import CMAESOracle, CMAESSettings, voltage_change_cost
from grasp_twin.oracle.fast_cmaes import FastCMAESOracle, FastCMAESSettings, substep_offsets
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.lockstep import run_lockstep

P = GraspParams()


def test_the_term_is_the_weighted_sum_of_squared_changes_from_the_last_applied_pair():
    # two groups of two sequences (H = 2), each group with its own last applied pair
    U = np.array(
        [
            [[1.0, 2.0], [4.0, 2.0]],  # from (0, 0): (1, 2) then (3, 0) → 1 + 4 + 9 + 0 = 14
            [[0.0, 0.0], [0.0, 0.0]],  # from (0, 0): no change → 0
            [[1.0, 1.0], [1.0, -1.0]],  # from (1, 1): (0, 0) then (0, −2) → 4
            [[-1.0, 1.0], [-1.0, 1.0]],  # from (1, 1): (−2, 0) then (0, 0) → 4
        ]
    )
    prev = np.array([[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(voltage_change_cost(U, prev, 0.5), 0.5 * np.array([14.0, 0.0, 4.0, 4.0]))
    # one pair for every sequence
    np.testing.assert_allclose(voltage_change_cost(U[:1], np.zeros(2), 2.0), [28.0])


def _plans(horizon: int, n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-P.V_max, P.V_max, (n, horizon, 2))


def test_both_oracles_rank_candidates_by_the_same_cost():
    s = {"horizon": 3, "w_dV": 0.01}
    ref = reference_from_seed(0)
    x0 = equilibrium(P, theta_g=float(ref(0.0))).x
    slow, fast = CMAESOracle(P, CMAESSettings(**s)), FastCMAESOracle(P, FastCMAESSettings(**s))
    slow.reset(ref, x0)
    fast.reset(ref, x0)
    # the last applied pair is the start plan's first at the start of both
    np.testing.assert_array_equal(slow.u_prev, fast.search.u_prev[0])
    U, r = _plans(3, 6), ref(substep_offsets(3))
    for prev in (slow.u_prev.copy(), np.array([3.0, -5.0])):
        slow.u_prev, fast.search.u_prev[0] = prev, prev
        J = slow.cost(x0, U, r)
        np.testing.assert_allclose(fast.cost(x0, U, r), J, rtol=1e-12)
        paper = slow.sim.horizon_cost(x0, U, r, 1.0, 0.01)
        np.testing.assert_allclose(J - paper, voltage_change_cost(U, prev, 0.01), rtol=1e-9)
    # after a step, each oracle's V^{−1} is the pair it returned
    slow.u_prev = np.zeros(2)
    assert np.array_equal(slow.act(x0, 0), slow.u_prev)
    assert np.array_equal(fast.act(x0, 0), fast.search.u_prev[0])


def test_the_default_weight_cuts_the_dither_of_the_batched_oracle():
    # training reference 0, 200 steps: the mean |ΔV| a step fell to about 0.4× the paper's cost's
    # when measured (0.38× over seeds 0–3 × 1000 steps, the docs' comparison); a default too
    # small to matter would not pass
    ref = reference_from_seed(0)
    base = run_closed_loop(FastCMAESOracle(P, FastCMAESSettings(w_dV=0.0)), ref, 200, P).episode
    damped = run_closed_loop(FastCMAESOracle(P, FastCMAESSettings()), ref, 200, P).episode
    assert FastCMAESSettings().w_dV > 0
    assert damped.metrics().dv_mean_V < 0.5 * base.metrics().dv_mean_V
    assert damped.survived and damped.metrics().force_err_max_N < 0.15


def test_zero_weight_is_the_papers_cost_on_the_unchanged_code_path(monkeypatch):
    # w_dV = 0 never evaluates the term, so the voltages are the paper's oracle's bit for bit
    def refuse(*args):
        raise AssertionError("the voltage-change term was evaluated with w_dV = 0")

    monkeypatch.setattr(cmaes, "voltage_change_cost", refuse)
    monkeypatch.setattr(fast_cmaes, "voltage_change_cost", refuse)
    ref = reference_from_seed(1)
    run_closed_loop(CMAESOracle(P, CMAESSettings(horizon=2, generations=3, w_dV=0.0)), ref, 5, P)
    run_closed_loop(FastCMAESOracle(P, FastCMAESSettings(generations=3, w_dV=0.0)), ref, 5, P)
    run_lockstep(FastCMAESSettings(generations=3, w_dV=0.0), [ref, reference_from_seed(2)], 5)
    with pytest.raises(AssertionError, match="w_dV = 0"):  # and the patch does catch a call
        run_closed_loop(FastCMAESOracle(P, FastCMAESSettings(generations=3, w_dV=1e-3)), ref, 2, P)


def test_a_collection_on_the_papers_cost_keeps_the_identity_it_had_before_the_setting():
    # collections recorded before w_dV existed resume with --set w_dV=0; other weights are other data
    paper = CollectConfig(oracle="cmaes-fast", oracle_settings={"w_dV": 0.0}).identity()
    assert "w_dV" not in paper["oracle_settings"]
    assert CollectConfig(oracle="cmaes-fast").identity()["oracle_settings"]["w_dV"] == FastCMAESSettings().w_dV
