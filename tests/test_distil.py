"""Distillation of the QP-MPC (learning.distil): data alignment, determinism, resume, export."""

import json
import shutil

import numpy as np
import pytest

from grasp_twin.learning.distil import DistilSettings, input_scales, train_distil
from grasp_twin.learning.rounds import load_data as _load_data
from grasp_twin.learning.rounds import round_dir as _round_dir
from grasp_twin.learning.rounds import successor as _successor
from grasp_twin.learning.runs import RunError
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.equilibrium import steady_motion
from grasp_twin.model.symbolic.feedforward import Feedforward
from grasp_twin.model.task.env import GraspForceEnv, observation_labels
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.qp_mpc import QPMPC

TINY = DistilSettings(
    hidden=(16,),
    teacher_episodes=2,
    rounds=1,
    rollouts=1,
    steps=40,
    updates=30,
    batch=32,
    selection_seeds=(900,),
    selection_steps=100,
    operating_points=1,
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("distil") / "run"
    return out, train_distil(TINY, out, workers=1)


def test_every_input_has_a_physical_scale():
    p = GraspParams()
    scales = {s.name: s for s in input_scales(p)}
    assert list(scales) == [n for n, _ in observation_labels("tracking")]
    assert all(s.scale > 0 and s.why for s in scales.values())
    # a state deviation's scale is the one at which the LQR commands 1 V on the motor it moves most
    from grasp_twin.oracle.lqr import LQRIntegral

    K = LQRIntegral(p).K
    assert np.abs(K[:, 6]).max() * scales["I_1_dev"].scale == pytest.approx(1.0, rel=1e-12)  # 6: I_1
    assert scales["angle_err"].scale == 1e-3 and scales["force_err"].scale == 0.01


def test_the_successor_of_a_sample_stays_in_its_episode():
    episode = np.array([0, 0, 0, 5, 5, 7])
    k = np.array([0, 1, 2, 0, 1, 0])
    assert _successor(episode, k).tolist() == [1, 2, 2, 4, 4, 5]


def test_behaviour_cloning_data_are_the_teachers_episode_and_the_envs_observations(tiny_run):
    out, _ = tiny_run
    data = _load_data(_round_dir(out, 0) / "data.npz")
    first = data["episode"] == 0
    ref = reference_from_seed(0)
    res = run_closed_loop(QPMPC(GraspParams()), ref, TINY.steps)
    assert np.array_equal(data["labels"][first], res.episode.U)  # the teacher's applied voltages
    assert np.array_equal(data["states"][first], res.episode.X[:-1])
    # the observation of GraspForce-v2 replaying the same voltages, step for step
    env = GraspForceEnv(observation="tracking", max_steps=TINY.steps)
    obs, _ = env.reset(seed=0, options={"reference": ref})
    seen = [obs]
    for u in data["labels"][first][:-1]:
        obs, *_ = env.step(u)
        seen.append(obs)
    assert np.allclose(np.array(seen), data["obs"][first], rtol=1e-6, atol=1e-9)
    assert data["k"][first].tolist() == list(range(TINY.steps))


def test_dagger_labels_every_visited_state_with_the_teachers_chained_warm_start(tiny_run):
    out, _ = tiny_run
    data = _load_data(_round_dir(out, 1) / "data.npz")
    teacher, ref = QPMPC(GraspParams()), reference_from_seed(int(data["episode"][0]))
    warm = None
    for k, x in enumerate(data["states"]):
        u, warm = teacher.label(x, k, ref, warm)
        assert np.array_equal(u, data["labels"][k])


def test_a_resumed_run_ends_with_the_same_policy_and_other_settings_are_refused(tiny_run, tmp_path):
    out, res = tiny_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    last = _round_dir(copy, 1)
    for name in ("selection.json",):
        (last / name).unlink()
    shutil.rmtree(last / "policy")
    again = train_distil(TINY, copy, workers=1)
    a = (_round_dir(out, 1) / "policy" / "policy.safetensors").read_bytes()
    b = (last / "policy" / "policy.safetensors").read_bytes()
    assert a == b and again["best"] == res["best"]
    with pytest.raises(RunError, match="other settings"):
        train_distil(DistilSettings(**{**TINY.__dict__, "updates": 31}), copy, workers=1)


def test_the_curve_and_the_kept_round_are_recorded(tiny_run):
    out, res = tiny_run
    curve = json.loads((out / "curve.json").read_text())
    assert [e["round"] for e in curve] == [0, 1] and curve[0]["beta"] == 1.0 and curve[1]["beta"] == TINY.beta0
    assert curve[1]["labels_total"] == curve[0]["labels"] + curve[1]["labels"]
    assert json.loads((out / "best.json").read_text())["round"] == res["best"]
    for e in curve:
        assert len(e["selection"]["spectral_radius"]) == TINY.operating_points


def test_the_export_is_a_checked_policy_with_its_curve_and_held_out_figures(tiny_run, tmp_path):
    from grasp_twin.learning.distil_export import export_distilled
    from grasp_twin.learning.policy import load_policy

    out, res = tiny_run
    card = export_distilled(out, tmp_path / "pol", eval_seeds="1000:1001", eval_steps=50, workers=1)
    assert card["kept_round"] == res["best"] and len(card["dagger_curve"]) == 2
    assert card["evaluation"]["table"]["references"] == 1 and card["observation"] == "tracking"
    assert max(card["export_check"][k] for k in ("weights_max_diff_V", "onnx_max_diff_V")) < 1e-4
    loaded = load_policy(tmp_path / "pol")
    assert loaded.card["architecture"]["skip"] is True and loaded.card["architecture"]["output"] == "clip"


def test_settings_are_checked_with_their_units():
    with pytest.raises(SettingError, match="beta0"):
        DistilSettings(beta0=1.5)
    with pytest.raises(SettingError, match="activation"):
        DistilSettings(activation="gelu")
    with pytest.raises((SettingError, ValueError, TypeError)):
        DistilSettings(teacher={"horizon": 0})


def test_the_lqr_start_is_the_lqrs_law_with_its_integrators_at_zero():
    from grasp_twin.learning.distil import lqr_linear_law
    from grasp_twin.model.realism.sensors import IdealSensors
    from grasp_twin.model.symbolic.dynamics import GraspModel
    from grasp_twin.model.task.env import observation_mask, observe
    from grasp_twin.oracle.lqr import LQRIntegral

    p = GraspParams()
    W, b = lqr_linear_law(p)
    lqr, ff, ref = LQRIntegral(p), Feedforward(p), reference_from_seed(4)
    lqr.reset(ref, steady_motion(p, float(ref(0.0))).x)
    sensors, mask = IdealSensors(GraspModel(p)), observation_mask("tracking")
    rng = np.random.default_rng(0)
    for k in (100, 700, 1900):
        x = ff.along(ref, k * 1e-3)[0] + rng.normal(0.0, 1e-3, ff.nx)
        o = observe(sensors.measure(x), k, ref, p.F_ref, mask, ff)[0].astype(float)
        theirs = lqr.act(x, k, advance=False)  # its integrators at zero, as the memoryless law has none
        assert np.allclose(W @ o + b, theirs, rtol=0, atol=2e-3), k  # float32 observation: ~1e-4 V


def test_the_linear_law_stays_the_lqrs_unless_it_is_trained(tiny_run):
    from grasp_twin.learning.distil import lqr_linear_law
    from grasp_twin.learning.policy import load_policy

    out, _ = tiny_run
    W, _ = lqr_linear_law(GraspParams())
    scales = np.array([s.scale for s in input_scales(GraspParams())])
    net = load_policy(_round_dir(out, 1) / "policy").net
    assert np.array_equal(net.skip.weight.numpy(), (W * scales[None, :]).astype(np.float32))
    assert np.array_equal(net.std.numpy(), scales.astype(np.float32))


def test_the_stability_terms_loop_is_the_closed_loop_analysis(tiny_run):
    """The training's linearised loop (A_d + B_d·J·O) has the spectral radius `grasp analyze` finds."""
    from grasp_twin.learning.distil import loop_matrices, rest_observations
    from grasp_twin.learning.policy import PolicyController, PolicySettings, float64_copy, load_policy, network_jacobian
    from grasp_twin.oracle.stability import analyze_point

    out, _ = tiny_run
    folder = _round_dir(out, 1) / "policy"
    A, B, O = loop_matrices(GraspParams())
    J = network_jacobian(float64_copy(load_policy(folder).net), rest_observations([0.1])[0])
    mine = float(np.abs(np.linalg.eigvals(A + B @ J @ O)).max())
    theirs = analyze_point(PolicyController(GraspParams(), PolicySettings(str(folder))), 0.1).spectral_radius
    # the analysis linearises at the policy's own rest (a few µrad from the plant's) with the ZOH of the
    # continuous model, the training at the plant's rest with the Euler step's linear part: ~1e-3 apart
    assert mine == pytest.approx(theirs, rel=2e-2)


def test_a_distillation_on_another_model_runs_its_teacher_and_plant_on_it(tmp_path):
    # an instrument's calibration (params.toml of grasp calibrate) is the model the student learns on
    model = GraspParams().replace(r_p=1.7e-3, E=2.1e11, eta=0.9)
    s = DistilSettings(**{**TINY.record(), "rounds": 0, "teacher_episodes": 1, "model": model.to_dict()})
    train_distil(s, tmp_path / "run", workers=1)
    data = _load_data(_round_dir(tmp_path / "run", 0) / "data.npz")
    res = run_closed_loop(QPMPC(model), reference_from_seed(0), s.steps, model)
    assert np.array_equal(data["labels"], res.episode.U)
    assert np.array_equal(data["states"], res.episode.X[:-1])
    assert not np.array_equal(
        res.episode.U, run_closed_loop(QPMPC(GraspParams()), reference_from_seed(0), s.steps).episode.U
    )
    with pytest.raises(SettingError, match="DistilSettings.model"):
        DistilSettings(model={"r_p": -1.0})
