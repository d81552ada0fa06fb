"""The distillation's optional inputs (learning.distil_inputs): the previous action and the error integrals."""

import json

import numpy as np
import pytest

from grasp_twin.learning.distil import (
    DistilSettings,
    _episode,
    input_scales,
    loop_matrices,
    lqr_linear_law,
    observations,
    rest_observations,
    student_labels,
    train_distil,
)
from grasp_twin.learning.distil_inputs import INPUTS, along
from grasp_twin.learning.policy import (
    PolicyController,
    PolicyError,
    PolicySettings,
    float64_copy,
    load_policy,
    network_jacobian,
)
from grasp_twin.learning.rounds import round_dir as _round_dir
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.dynamics import T_CONTROL
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.env import observation_labels
from grasp_twin.oracle.harness import run_closed_loop

BOTH = ("previous_action", "error_integrals")
TINY = DistilSettings(
    hidden=(16,),
    teacher_episodes=1,
    rounds=1,
    rollouts=1,
    steps=40,
    updates=30,
    batch=32,
    selection_seeds=(900,),
    selection_steps=100,
    operating_points=1,
    inputs=BOTH,
)
NAMES = [n for n, _ in observation_labels("tracking")]


@pytest.fixture(scope="module")
def both_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("distil-inputs") / "run"
    return out, train_distil(TINY, out, workers=1)


def _errors(obs: np.ndarray) -> np.ndarray:
    return obs[:, [NAMES.index("force_err"), NAMES.index("angle_err")]].astype(float)


def _recomputed(obs: np.ndarray, U: np.ndarray, u_start: np.ndarray, V_max: float) -> np.ndarray:
    """The extra entries by their definition, independently of learning.distil_inputs: u_{k−1} (u_{−1} the
    start's holding voltages) and z_k = Δt·Σ_{j<k} e_j over the steps j whose voltage did not saturate."""
    prev = np.vstack([u_start, U[:-1]])
    running = ~np.any(np.abs(U) >= V_max, axis=1)
    inc = T_CONTROL * _errors(obs) * running[:, None]
    z = np.vstack([np.zeros(2), np.cumsum(inc, axis=0)[:-1]])
    return np.hstack([prev, z])


def test_the_default_is_the_memoryless_observation():
    s = DistilSettings()
    assert s.inputs == () and s.record()["inputs"] == [] and TINY.record()["inputs"] == list(BOTH)
    assert student_labels(s.inputs) == observation_labels("tracking")
    assert [i.name for i in input_scales(GraspParams())] == NAMES
    W, b = lqr_linear_law(GraspParams())
    W2, b2 = lqr_linear_law(GraspParams(), BOTH)
    assert W2.shape == (2, len(NAMES) + 4) and np.array_equal(W2[:, : len(NAMES)], W) and np.array_equal(b, b2)
    A, B, O = loop_matrices(GraspParams())
    A2, B2, O2 = loop_matrices(GraspParams(), BOTH)
    nx = A.shape[0]
    assert np.array_equal(A2[:nx, :nx], A) and np.array_equal(B2[:nx], B) and np.array_equal(O2[: len(NAMES), :nx], O)
    # the data of the default: the observations alone, 13 entries, as before
    rec = DistilSettings(steps=20).record()
    ep = _episode((rec, 3, 1.0, None, 0))
    assert ep["obs"].shape == (20, len(NAMES))
    np.testing.assert_array_equal(ep["obs"], observations(GraspParams(), ep["states"], 3))


def test_bad_inputs_are_refused_by_name():
    with pytest.raises(SettingError, match="'history'"):
        DistilSettings(inputs=("history",))
    with pytest.raises(SettingError, match="order"):
        DistilSettings(inputs=("error_integrals", "previous_action"))
    with pytest.raises(SettingError, match="twice"):
        DistilSettings(inputs=("previous_action", "previous_action"))
    scales = {s.name: s for s in input_scales(GraspParams(), BOTH)}
    assert scales["V_1_prev"].unit == "V" and scales["force_err_int"].unit == "N·s"
    assert scales["angle_err_int"].unit == "rad·s" and all(s.scale > 0 for s in scales.values())


def test_the_episodes_extra_entries_are_its_applied_voltages_and_error_integrals():
    """Behaviour cloning's data: the plant's states labelled, the student's input the observation of each
    followed by the teacher's previous applied voltage and the integrals of the errors before it."""
    params = GraspParams()
    ep = _episode((TINY.record(), 2, 1.0, None, 0))
    obs, n = ep["obs"], len(NAMES)
    np.testing.assert_array_equal(obs[:, :n], observations(params, ep["states"], 2))
    u_start = equilibrium(params, theta_g=float(reference_from_seed(2)(0.0))).u
    want = _recomputed(obs[:, :n], ep["labels"], u_start, params.V_max)
    np.testing.assert_allclose(obs[:, n:], want, rtol=1e-6, atol=1e-12)


class _Saturating:
    """A network stand-in that records its inputs and holds the start's voltages, but for a few steps where
    it asks for more than V_max (the integration must freeze there)."""

    def __init__(self, u_hold: np.ndarray, steps: set[int]) -> None:
        self.u_hold, self.steps, self.seen = u_hold, steps, []

    def __call__(self, w):
        import torch

        k = len(self.seen)
        self.seen.append(w.numpy()[0].copy())
        u = self.u_hold + (np.array([40.0, 30.0]) if k in self.steps else 0.01 * np.sin(k))
        return torch.as_tensor(u[None])


def test_the_policys_own_states_follow_the_applied_voltage_and_freeze_when_saturated():
    params = GraspParams()
    ref = reference_from_seed(5)
    u_start = equilibrium(params, theta_g=float(ref(0.0))).u
    card = {"observation": "tracking", "controller_inputs": list(BOTH)}
    fake = _Saturating(u_start, {4, 9})
    ctrl = PolicyController(params, network=(fake, card))
    res = run_closed_loop(ctrl, ref, 15)
    seen = np.array(fake.seen)
    n, U = len(NAMES), res.episode.U
    assert np.abs(U[4]).max() == params.V_max  # saturated at the plant too
    obs = observations(params, res.episode.X[: len(U)], 5)
    np.testing.assert_allclose(seen[: len(U), :n], obs, rtol=0, atol=0)
    np.testing.assert_allclose(seen[: len(U), n:], _recomputed(obs, U, u_start, params.V_max), rtol=1e-6, atol=1e-15)
    np.testing.assert_array_equal(seen[5, n + 2 :], seen[4, n + 2 :])  # step 4 saturated: z_5 = z_4
    # the same recurrence as the data's
    np.testing.assert_allclose(along(_errors(obs), U, u_start, BOTH, params.V_max), seen[: len(U), n:], rtol=1e-6)


def test_the_augmented_loop_is_a_finite_difference_of_one_closed_loop_step(both_run):
    """A + B·J·O of loop_matrices against central differences of one step of [x; u_{k−1}; z] ↦ its
    successor (the plant's exact linear part, the policy's observation, network and integrator)."""
    out, _ = both_run
    net = float64_copy(load_policy(_round_dir(out, 1) / "policy").net)
    params = GraspParams()
    A, B, O = loop_matrices(params, BOTH)
    A_d, B_d, O_x = loop_matrices(params)
    nx, n = A_d.shape[0], len(NAMES)
    w_op = rest_observations([0.1], BOTH, params)[0].astype(np.float64)
    J = network_jacobian(net, w_op)
    E = O_x[[NAMES.index("force_err"), NAMES.index("angle_err")]]

    def step(s):
        import torch

        x, u_prev, z = s[:nx], s[nx : nx + 2], s[nx + 2 :]
        w = w_op.copy()
        w[:n] += O_x @ x  # the observation's deviations from the rest's
        w[n:] += np.concatenate([u_prev, z])
        with torch.no_grad():
            u = net(torch.as_tensor(w[None]))[0].numpy() - net(torch.as_tensor(w_op[None]))[0].numpy()
        return np.concatenate([A_d @ x + B_d @ u, u, z + T_CONTROL * E @ x])

    # steps of 10⁻⁴ of the smallest input scale that reads each state: the network is linear to rounding there
    scales = np.array([s.scale for s in input_scales(params, BOTH)])
    h = 1e-4 * np.array([scales[O[:, j] != 0].min() for j in range(nx + 4)])
    fd = np.column_stack([(step(h[j] * e) - step(-h[j] * e)) / (2 * h[j]) for j, e in enumerate(np.eye(nx + 4))])
    np.testing.assert_allclose(A + B @ J @ O, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())


def test_grasp_analyze_linearises_the_policy_with_its_own_states(both_run):
    """The analysis's loop carries u_{k−1} and z as states: its spectral radius is the training's, at the
    integrals where the policy holds the rest."""
    from grasp_twin.oracle.stability import analyze_point

    out, _ = both_run
    folder = _round_dir(out, 1) / "policy"
    card = json.loads((folder / "card.json").read_text())
    assert card["controller_inputs"] == list(BOTH) and card["observation_size"] == len(NAMES) + 4
    ctrl = PolicyController(GraspParams(), PolicySettings(str(folder)))
    point = analyze_point(ctrl, 0.1)
    assert sum(lab.startswith("controller.") for lab in point.closed_loop.state_labels) == 4
    A, B, O = loop_matrices(GraspParams(), BOTH)
    w = rest_observations([0.1], BOTH)[0].astype(np.float64)
    x_op = equilibrium(GraspParams(), theta_g=0.1).x
    w[-2:] = ctrl.rest_integrals(0.1, x_op, point.u_op)
    w[len(NAMES) : len(NAMES) + 2] = point.u_op
    J = network_jacobian(float64_copy(load_policy(folder).net), w)
    mine = float(np.abs(np.linalg.eigvals(A + B @ J @ O)).max())
    assert mine == pytest.approx(point.spectral_radius, rel=2e-2)
    sel = json.loads((_round_dir(out, 1) / "selection.json").read_text())
    assert sel["selection"]["spectral_radius"][0] is not None


def test_a_card_with_unknown_inputs_is_refused(both_run, tmp_path):
    import shutil

    out, _ = both_run
    folder = tmp_path / "p"
    shutil.copytree(_round_dir(out, 1) / "policy", folder)
    card = json.loads((folder / "card.json").read_text())
    card["controller_inputs"] = ["previous_voltage"]
    (folder / "card.json").write_text(json.dumps(card))
    with pytest.raises(PolicyError, match="previous_voltage"):
        load_policy(folder)
    assert set(INPUTS) == set(BOTH)


def test_a_policy_on_its_previous_action_alone_rests_where_it_holds_its_voltage():
    """Without integrals the loop rests where π(o(x̂), u) = u (not at F_ref): rest_point through held_output."""
    from grasp_twin.learning.distil import new_network
    from grasp_twin.oracle.stability import analyze_point

    s = DistilSettings(hidden=(8,), inputs=("previous_action",))
    net = new_network(s, GraspParams(), {}).eval()
    card = {"observation": "tracking", "controller_inputs": ["previous_action"]}
    ctrl = PolicyController(GraspParams(), network=(net, card))
    point = analyze_point(ctrl, 0.1)
    x = equilibrium(GraspParams(), theta_g=point.theta_g, force=point.force).x
    np.testing.assert_allclose(ctrl.held_output(0.1, x, point.u_op), point.u_op, atol=1e-5)
    assert sum(lab.startswith("controller.") for lab in point.closed_loop.state_labels) == 2
    assert point.spectral_radius < 1.0  # the LQR's law with a small MLP beside it


def test_a_name_alone_is_refused_as_not_a_list():
    with pytest.raises(SettingError, match=r'\["previous_action"\]'):
        DistilSettings(inputs="previous_action")  # type: ignore[arg-type]


def test_in_the_dagger_mixture_the_learners_states_follow_the_applied_voltage():
    from grasp_twin.oracle.harness import Mixture
    from grasp_twin.oracle.lqr import LQRIntegral

    params = GraspParams()
    ref = reference_from_seed(6)
    u_start = equilibrium(params, theta_g=float(ref(0.0))).u
    fake = _Saturating(u_start + 0.5, {3})  # the learner's voltages far from the teacher's
    ctrl = PolicyController(params, network=(fake, {"observation": "tracking", "controller_inputs": list(BOTH)}))
    mix = Mixture(LQRIntegral(params), ctrl, beta=0.5, seed=1)
    res = run_closed_loop(mix, ref, 12)
    U, seen, n = res.episode.U, np.array(fake.seen), len(NAMES)
    assert 0 < sum(mix.chosen) < len(mix.chosen)
    obs = observations(params, res.episode.X[: len(U)], 6)
    np.testing.assert_allclose(seen[: len(U), n:], _recomputed(obs, U, u_start, params.V_max), rtol=1e-6, atol=1e-15)
