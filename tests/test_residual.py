"""The residual policy: zero at its start (the classical controller bit for bit), bounded, its
env and controller one loop, and its files checked before anything runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from grasp_twin.learning.residual import (
    ResidualConfig,
    ResidualEnv,
    ResidualError,
    load_residual,
    make_residual_env,
    residual_labels,
    residual_network,
    save_residual,
)
from grasp_twin.learning.residual_controller import ResidualController, ResidualSettings
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.realism.presets import preset
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.registry import ControllerSpec, make_controller

PROXIMAL = SensorSpec("realistic", "proximal")
N_IN = len(residual_labels("proximal", True, True))  # 8 proximal + 8 x̂ + 2 u_base


def _stats(n: int = N_IN):
    return np.zeros(n), np.ones(n)


def _save(folder, net=None, config: ResidualConfig | None = None):
    config = config or ResidualConfig()
    n = len(config.labels("proximal"))
    return save_residual(
        folder, net if net is not None else residual_network(*_stats(n), hidden=(16,)), config, "proximal"
    )


def _loud(n: int = N_IN, scale: float = 50.0, seed: int = 0):
    """A network whose last layer is far from zero: its tanh saturates, the correction sits at ±ΔV_max."""
    import torch

    net = residual_network(*_stats(n), hidden=(16,))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.body:
            if isinstance(m, torch.nn.Linear):
                m.weight.copy_(scale * torch.randn(m.weight.shape, generator=g))
                m.bias.copy_(torch.randn(m.bias.shape, generator=g))
    return net


@pytest.fixture(scope="module")
def realistic():
    """A randomised realistic plant (the nominal realistic design), a reference and the EKF on proximal sensors."""
    nominal = preset("realistic")
    plant = PlantDistribution("realistic", spread_scale=1.0).plant(7, 0)
    return nominal.params, plant, reference_from_seed(1003), EstimatorSpec("ekf")


@pytest.mark.parametrize("base", ["lqr", "pid"])
def test_zero_residual_is_the_base_bit_for_bit_in_the_harness(tmp_path, realistic, base):
    design, plant, ref, ekf = realistic
    folder = _save(tmp_path / "zero", config=ResidualConfig(base=base))
    classical = make_controller(ControllerSpec(base), design)
    res = make_controller(ControllerSpec("residual", {"path": str(folder)}), design)
    kw = {"plant": plant, "sensors": PROXIMAL, "estimator": ekf, "sensor_seed": 3}
    a = run_closed_loop(classical, ref, 250, **kw)
    b = run_closed_loop(res, ref, 250, **kw)
    assert a.episode.survived and len(a.episode.U) == 250
    assert np.abs(np.diff(a.episode.U, axis=0)).max() > 0.1  # the voltages move: a real closed loop, not a hold
    np.testing.assert_array_equal(b.episode.U, a.episode.U)
    np.testing.assert_array_equal(b.X_hat, a.X_hat)
    assert b.episode.setup["controller"]["name"] == "residual"


def test_residual_env_with_zero_correction_is_the_lqr_on_the_ekf(realistic):
    """The env's inner loop is the harness's: the same voltages as the LQR driven by hand on the same env."""
    env = make_residual_env(max_steps=150)
    _obs, _ = env.reset(seed=12)
    us = []
    for _ in range(150):
        _, _, term, trunc, info = env.step(np.zeros(2, np.float32))
        np.testing.assert_array_equal(info["correction"], 0.0)
        us.append(info["u"])
        if term or trunc:
            break
    assert trunc and not term
    # by hand: a fresh env on the same seed, the LQR on an EKF built the same way
    ref_env = GraspForceEnv(
        plant_preset="realistic", plant_spread=0.25, observation="proximal", sensors=PROXIMAL, max_steps=150
    )
    ref_env.reset(seed=12)
    from grasp_twin.model.realism.plant import Plant

    est = EstimatorSpec("ekf").build(Plant(ref_env.params).model(), ref_env._sensors)
    lqr = make_controller(ControllerSpec("lqr"), ref_env.params)
    x_hat = est.reset(ref_env.measurement)
    lqr.reset(ref_env.reference, x_hat.copy())
    vmax = ref_env.plant_params.V_max
    for k, u_env in enumerate(us):
        u = lqr.act(x_hat, k)
        np.testing.assert_array_equal(u_env, u)
        ref_env.step(u)
        x_hat = est.update(ref_env.measurement, np.clip(u, -vmax, vmax))
    assert env.env.plant_params == ref_env.plant_params != ref_env.params  # a drawn plant, not the nominal one


def test_correction_is_bounded_in_the_env_and_the_controller(tmp_path, realistic):
    cfg = ResidualConfig(delta_v_max=1.5)
    env = make_residual_env(cfg, max_steps=40)
    env.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(40):  # actions far outside [-1, 1]: the correction is clipped at ±ΔV_max
        _, _, term, trunc, info = env.step(rng.uniform(-20, 20, 2).astype(np.float32))
        assert np.all(np.abs(info["correction"]) <= 1.5)
        assert np.all(np.abs(info["u"]) <= env.design.V_max)
        if term or trunc:
            break
    with pytest.raises(ValueError, match="2 finite values"):
        env.step(np.array([np.nan, 0.0]))
    design, plant, ref, ekf = realistic
    res = ResidualController(design, ResidualSettings(str(_save(tmp_path / "loud", _loud(), cfg))))
    out = run_closed_loop(res, ref, 30, plant=plant, sensors=PROXIMAL, estimator=ekf, sensor_seed=3)
    assert np.abs(res.last_correction).max() == pytest.approx(1.5, rel=1e-3)  # saturated: the bound is reached
    lqr = make_controller(ControllerSpec("lqr"), design)
    base = run_closed_loop(lqr, ref, 30, plant=plant, sensors=PROXIMAL, estimator=ekf, sensor_seed=3)
    assert np.abs(out.episode.U[0] - base.episode.U[0]).max() <= 1.5 + 1e-12  # same start: u differs by ≤ ΔV_max


def test_action_repeat_holds_the_correction(tmp_path, realistic):
    cfg = ResidualConfig(action_repeat=3)
    design, plant, ref, ekf = realistic
    res = ResidualController(design, ResidualSettings(str(_save(tmp_path / "r3", _loud(scale=0.3, seed=1), cfg))))
    seen, act = [], res.act

    def recording(x, k, y):
        u = act(x, k, y)
        seen.append(res.last_correction.copy())
        return u

    res.act = recording
    run_closed_loop(res, ref, 9, plant=plant, sensors=PROXIMAL, estimator=ekf, sensor_seed=3)
    groups = np.array(seen).reshape(3, 3, 2)
    assert np.all(groups == groups[:, :1])  # held within an agent step
    assert np.any(groups[1:, 0] != groups[:-1, 0])  # and chosen anew at the next
    env = make_residual_env(cfg, max_steps=30)
    env.reset(seed=4)
    _, _, _, _, info = env.step(np.array([0.3, -0.2], np.float32))
    assert env.env.steps == 3  # one agent step = 3 control steps
    np.testing.assert_allclose(info["correction"], [0.6, -0.4], rtol=1e-6)


def test_residual_env_passes_check_env():
    env = make_residual_env(max_steps=30)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (N_IN,)
    names = [n for n, _ in env.labels]
    assert names[:8] == ["theta_m1", "omega_m1", "theta_m2", "omega_m2", "I_1", "I_2", "theta_ref", "theta_ref_rate"]
    assert names[8].endswith("_hat") and names[-2:] == ["u_base_1", "u_base_2"]


def test_wrong_input_size_and_bad_files_are_refused_naming_the_sizes(tmp_path):
    bad = save_residual(tmp_path / "bad", residual_network(*_stats(12), hidden=(8,)), ResidualConfig(), "proximal")
    with pytest.raises(ResidualError, match=rf"takes 12 inputs, but the card's observation .* has {N_IN}"):
        load_residual(bad)
    with pytest.raises(ResidualError, match="takes 12 inputs"):
        ControllerSpec("residual", {"path": str(bad)})  # refused when the spec is built, before any episode
    with pytest.raises(ResidualError, match="needs a trained correction"):
        ControllerSpec("residual")
    with pytest.raises(ResidualError, match="no policy.safetensors"):
        load_residual(tmp_path / "missing")
    good = _save(tmp_path / "good")
    card = json.loads((good / "card.json").read_text())
    (good / "card.json").write_text(json.dumps(card | {"kind": "policy"}))
    with pytest.raises(ResidualError, match="not a residual's card"):
        load_residual(good)
    (good / "card.json").write_text(json.dumps(card | {"delta_v_max": -1.0}))
    with pytest.raises(ResidualError, match="delta_v_max"):
        load_residual(good)
    (good / "card.json").write_text(json.dumps(card | {"include_base": False}))
    with pytest.raises(ResidualError, match="lists the inputs"):
        load_residual(good)
    (good / "card.json").write_text(json.dumps(card))
    (good / "policy.safetensors").write_bytes(b"not weights")
    with pytest.raises(ResidualError, match="is not the file its card describes"):  # its digest, first
        load_residual(good)
    (good / "card.json").write_text(json.dumps({k: v for k, v in card.items() if k != "digests"}))
    with pytest.raises(ResidualError, match="records no SHA-256 of policy.safetensors"):
        load_residual(good)


def test_the_controller_refuses_a_call_without_the_measurement(tmp_path, realistic):
    design, _, ref, _ = realistic
    res = ResidualController(design, ResidualSettings(str(_save(tmp_path / "z"))))
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    res.reset(ref, equilibrium(design, theta_g=float(ref(0.0))).x)
    with pytest.raises(TypeError, match="reads the measurement"):
        res.act(np.zeros(8), 0)


def test_residual_env_refuses_an_inner_action_repeat():
    with pytest.raises(ValueError, match="ResidualConfig.action_repeat"):
        ResidualEnv(GraspForceEnv(action_repeat=2, max_steps=10))


@pytest.mark.parametrize("history", [0, 3])
def test_env_and_controller_are_one_loop_with_a_nonzero_correction(tmp_path, realistic, history):
    """The greedy correction in ResidualEnv and the controller in the harness give the same voltages
    (noise-free proximal sensors, so both measure the same; the EKF, a drawn realistic plant)."""
    import torch

    design, plant, ref, ekf = realistic
    cfg = ResidualConfig(delta_v_max=1.0, action_repeat=2, history=history)
    net = _loud(len(cfg.labels("proximal")), scale=0.05, seed=3)
    folder = _save(tmp_path / "n", net, cfg)
    sensors = SensorSpec("ideal", "proximal")
    res = make_controller(ControllerSpec("residual", {"path": str(folder)}), design)
    out = run_closed_loop(res, ref, 60, plant=plant, sensors=sensors, estimator=ekf)
    env = ResidualEnv(
        GraspForceEnv(plant_preset="realistic", observation="proximal", sensors=sensors, max_steps=60), cfg, ekf
    )
    scripted = load_residual(folder).net
    obs, _ = env.reset(seed=0, options={"reference": ref, "params": plant.params})
    us, corrections = [], set()
    for _ in range(30):
        with torch.no_grad():
            a = scripted(torch.from_numpy(obs[None])).numpy()[0]
        obs, _, term, trunc, info = env.step(a)
        assert not term and trunc == (len(us) == 29)  # truncated at max_steps = 60 control steps
        us.append(info["u"])
        corrections.add(tuple(info["correction"]))
    assert len(corrections) > 1 and max(abs(c) for cs in corrections for c in cs) > 0.05  # not zero, not constant
    assert env.observation_space.shape == (len(cfg.labels("proximal")),) == (max(history, 1) * N_IN + 2 * history,)
    np.testing.assert_array_equal(np.array(us), out.episode.U[1::2])  # info["u"] is the last of the 2 steps


def test_the_harness_hands_the_measurement_only_to_controllers_that_want_it():
    """wants_measurement = True: act(x̂, k, y) with y the sensors' sample at t_k (here ideal proximal: h(x_k)'s
    motor-side rows, no distal channel); without it the controller is called act(x̂, k)."""
    from grasp_twin.model import GraspModel, GraspParams
    from grasp_twin.model.realism.sensors import IdealSensors
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    p = GraspParams()
    u_hold = equilibrium(p, theta_g=0.0).u

    class Probe:
        name, wants_measurement = "probe", True

        def __init__(self):
            self.seen = []

        def reset(self, reference, x0):
            pass

        def act(self, x, k, *y):
            self.seen.append(y)
            return u_hold + 0.5 * np.sin(k / 3)

    probe, plain = Probe(), Probe()
    plain.wants_measurement = False
    sensors = SensorSpec("ideal", "proximal")
    ref = reference_from_seed(0)
    out = run_closed_loop(probe, ref, 12, params=p, sensors=sensors, estimator=EstimatorSpec("ekf"))
    run_closed_loop(plain, ref, 3, params=p, sensors=sensors, estimator=EstimatorSpec("ekf"))
    assert all(y == () for y in plain.seen) and all(len(y) == 1 for y in probe.seen)
    truth = IdealSensors(GraspModel(p)).measure
    for k, (y,) in enumerate(probe.seen):
        assert "theta_g" not in y.names and "F_g" not in y.names
        full = truth(out.episode.X[k])
        np.testing.assert_array_equal(y.values, [full[n] for n in y.names])


def test_history_window_labels_and_refusal():
    cfg = ResidualConfig(history=2)
    names = [n for n, _ in cfg.labels("proximal")]
    assert len(names) == 2 * (N_IN + 2) and names[0] == "theta_m1[t-1]" and names[-2:] == ["a_1[t]", "a_2[t]"]
    env = make_residual_env(cfg, max_steps=10)
    w, _ = env.reset(seed=0)
    slots = w.reshape(2, -1)
    assert np.all(slots[0] == slots[1]) and np.all(slots[:, -2:] == 0.0)  # reset: o_0 twice, no correction yet
    w, *_ = env.step(np.array([0.5, 3.0], np.float32))
    np.testing.assert_array_equal(w.reshape(2, -1)[1, -2:], [0.5, 1.0])  # the newest slot's a: the clipped action


def test_a_window_network_for_a_card_without_one_is_refused(tmp_path):
    n = len(ResidualConfig(history=2).labels("proximal"))
    bad = save_residual(tmp_path / "w", residual_network(*_stats(n), hidden=(8,)), ResidualConfig(), "proximal")
    with pytest.raises(ResidualError, match=rf"takes {n} inputs, but .* has {N_IN}"):
        load_residual(bad)


def test_the_residuals_linear_law_is_its_bases_at_zero_and_the_slopes_of_act_otherwise(tmp_path):
    """`grasp analyze residual:PATH`: an untrained residual's loop is the LQR's (same poles and
    margins); a non-zero one's law (the base's plus ΔV·∂π/∂o through [obs(y), x̂, u_b]) has the
    feedthroughs of x̂ and y that finite differences of ``act`` give."""
    from grasp_twin.model.params import GraspParams
    from grasp_twin.model.realism.sensors import Measurement
    from grasp_twin.model.symbolic.dynamics import GraspModel
    from grasp_twin.model.symbolic.equilibrium import equilibrium
    from grasp_twin.oracle.stability import analyze_point, constant_reference

    p, theta, ekf = GraspParams(), -0.1, EstimatorSpec("ekf")
    zero = make_controller(ControllerSpec("residual", {"path": str(_save(tmp_path / "z"))}), p)
    lqr = make_controller(ControllerSpec("lqr"), p)
    a = analyze_point(zero, theta, sensors=PROXIMAL, estimator=ekf)
    b = analyze_point(lqr, theta, sensors=PROXIMAL, estimator=ekf)
    np.testing.assert_allclose(a.spectral_radius, b.spectral_radius, rtol=1e-12)
    for mode in a.margins:
        np.testing.assert_allclose(a.margins[mode].gain_db, b.margins[mode].gain_db, rtol=1e-9)

    import torch

    net = _loud(scale=0.02)
    with torch.no_grad():  # every hidden unit active near the point: no ReLU kink within the differences
        for lay in [m for m in net.body if isinstance(m, torch.nn.Linear)][:-1]:
            lay.bias.fill_(10.0)
    ctl = make_controller(ControllerSpec("residual", {"path": str(_save(tmp_path / "n", net))}), p)
    m = GraspModel(p)
    x_op = equilibrium(p, theta_g=theta).x
    channels = PROXIMAL.build(m).channels
    y_op = np.asarray(m.measure(x_op), dtype=float).ravel()[[m.measurement_index(c) for c in channels]]
    ref = constant_reference(theta)

    def u(x, y):
        ctl.reset(ref, x_op)
        return ctl.act(x, 0, Measurement(np.asarray(y, dtype=float), channels))

    u_op = u(x_op, y_op)
    law = ctl.linear_law(theta, x_op, y_op, u_op, channels)
    assert np.abs(ctl.last_correction).max() > 1e-3  # the correction is not zero here
    for arg, n, D in ((0, len(x_op), law.D), (1, len(y_op), law.Dy)):
        op = (x_op, y_op)[arg]
        for i in range(n):
            # x̂ moves the LQR's volts by ~160 V/rad: small steps, clear of the ±24 V saturation; y only the
            # network's ~1e-3 V per unit, in float32 (~1e-7 V of rounding): steps large enough to see it
            h = (1e-4 if arg == 0 else 1e-2) * max(1.0, abs(op[i]))
            hi, lo = op.copy(), op.copy()
            hi[i] += h
            lo[i] -= h
            fd = (u(*((hi, y_op) if arg == 0 else (x_op, hi))) - u(*((lo, y_op) if arg == 0 else (x_op, lo)))) / (2 * h)
            np.testing.assert_allclose(D[:, i], fd, rtol=1e-2, atol=1e-2 * np.abs(D).max() + 5e-5)


@pytest.mark.parametrize("field, value, bound", [("delta_v_max", 1e9, "≤ 48"), ("delta_f_max", 1e6, "≤ 2.5")])
def test_a_residual_bound_beyond_what_the_plant_can_use_is_refused(field, value, bound):
    # 1e9 V only saturates at ±V_max; a 1e6 N setpoint correction leaves the grasp's force band
    with pytest.raises(ValueError, match=f"ResidualConfig.{field} must be {bound}"):
        ResidualConfig(**{field: value})
