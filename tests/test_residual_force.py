"""The force-target residual: a bounded correction of the base controller's force setpoint. Zero at its
start (the base bit for bit), a constant one moves the held force by itself, its env and controller are
one loop, its linear law is the slopes of ``act``, and it runs only on the estimator it was trained on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from grasp_twin.learning.residual import (
    ResidualConfig,
    ResidualEnv,
    ResidualError,
    load_residual,
    residual_labels,
    residual_network,
    save_residual,
)
from grasp_twin.learning.residual_controller import ResidualController, ResidualSettings, setpoint_gains
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.presets import preset
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.registry import ControllerSpec, make_controller

PROXIMAL = SensorSpec("realistic", "proximal")
FORCE = ResidualConfig(target="force", delta_f_max=0.8)
N_IN = len(residual_labels("proximal", True, True))


def _net(config: ResidualConfig, scale: float = 0.0, seed: int = 0, bias: float | None = None):
    import torch

    n = len(config.labels("proximal"))
    net = residual_network(np.zeros(n), np.ones(n), hidden=(16,), outputs=config.action_size)
    if scale:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for m in net.body:
                if isinstance(m, torch.nn.Linear):
                    m.weight.copy_(scale * torch.randn(m.weight.shape, generator=g))
                    m.bias.copy_(
                        torch.full(m.bias.shape, bias) if bias is not None else torch.randn(m.bias.shape, generator=g)
                    )
    return net


def _save(folder, config: ResidualConfig = FORCE, net=None, estimator: EstimatorSpec | None = None):
    from dataclasses import asdict

    extra = {"training": {"estimator": asdict(estimator)}} if estimator is not None else None
    return save_residual(folder, net if net is not None else _net(config), config, "proximal", extra)


@pytest.fixture(scope="module")
def realistic():
    plant = PlantDistribution("realistic", spread_scale=1.0).plant(7, 0)
    return preset("realistic").params, plant, reference_from_seed(1003), EstimatorSpec("ekf")


@pytest.mark.parametrize("base", ["lqr", "pid"])
def test_zero_force_residual_is_the_base_bit_for_bit(tmp_path, realistic, base):
    design, plant, ref, ekf = realistic
    folder = _save(tmp_path / "zero", ResidualConfig(base=base, target="force"))
    kw = {"plant": plant, "sensors": PROXIMAL, "estimator": ekf, "sensor_seed": 3}
    a = run_closed_loop(make_controller(ControllerSpec(base), design), ref, 250, **kw)
    b = run_closed_loop(make_controller(ControllerSpec("residual", {"path": str(folder)}), design), ref, 250, **kw)
    assert a.episode.survived and np.abs(np.diff(a.episode.U, axis=0)).max() > 0.1
    np.testing.assert_array_equal(b.episode.U, a.episode.U)
    np.testing.assert_array_equal(b.X_hat, a.X_hat)


@pytest.mark.parametrize("base", ["lqr", "pid"])
def test_the_setpoint_hook_keeps_the_law_and_a_constant_offset_moves_the_held_force(base):
    """force_target=None and F_ref are the law bit for bit, advance=False leaves the integrators; on the
    paper's plant with its full state measured, a setpoint 0.5 N above F_ref is held 0.5 N above it."""
    p = GraspParams()
    ref = reference_from_seed(0)
    x0 = equilibrium(p, theta_g=float(ref(0.0))).x
    c1, c2 = make_controller(ControllerSpec(base), p), make_controller(ControllerSpec(base), p)
    c1.reset(ref, x0)
    c2.reset(ref, x0)
    x = x0 + 1e-3
    np.testing.assert_array_equal(c1.act(x, 5), c2.act(x, 5, force_target=p.F_ref))
    z = c1._z.copy()
    c1.act(x, 6, force_target=p.F_ref + 2.0, advance=False)
    np.testing.assert_array_equal(c1._z, z)

    class Offset:
        name, params = "offset", p

        def __init__(self):
            self.inner = make_controller(ControllerSpec(base), p)

        def reset(self, reference, x0):
            self.inner.reset(reference, x0)

        def act(self, x, k):
            return self.inner.act(x, k, force_target=p.F_ref + 0.5)

    from grasp_twin.model.reference import Reference

    hold = Reference("sin", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 0.0, 0.1)
    out = run_closed_loop(Offset(), hold, 1500, params=p)
    # the model's F_g at the end: within 1 % of the offset (the Coulomb band lets the PID's jaw rest a little off)
    assert out.episode.F_g[-1] - p.F_ref == pytest.approx(0.5, abs=5e-3)


@pytest.mark.parametrize("target", ["force", "setpoints"])
def test_force_env_is_one_loop_with_the_controller_and_bounded(tmp_path, realistic, target):
    """A non-zero correction: the env's greedy steps and the harness's controller give the same voltages
    (noise-free proximal sensors); every correction within its bounds (±ΔF_max, and ±Δθ_max for the jaw),
    the action one entry per setpoint."""
    import torch

    design, plant, ref, ekf = realistic
    cfg = ResidualConfig(base="pid", target=target, delta_f_max=0.8, delta_theta_max=0.05, action_repeat=2, history=2)
    n_a = cfg.action_size
    folder = _save(tmp_path / "n", cfg, _net(cfg, scale=0.05, seed=3))
    sensors = SensorSpec("ideal", "proximal")
    res = make_controller(ControllerSpec("residual", {"path": str(folder)}), design)
    out = run_closed_loop(res, ref, 60, plant=plant, sensors=sensors, estimator=ekf)
    env = ResidualEnv(
        GraspForceEnv(plant_preset="realistic", observation="proximal", sensors=sensors, max_steps=60), cfg, ekf
    )
    assert env.action_space.shape == (n_a,) and cfg.labels("proximal")[-1] == (f"a_{n_a}[t]", "–")
    scripted = load_residual(folder).net
    obs, _ = env.reset(seed=0, options={"reference": ref, "params": plant.params})
    us, corrections = [], set()
    for _ in range(30):
        with torch.no_grad():
            a = scripted(torch.from_numpy(obs[None])).numpy()[0]
        obs, _, _term, _trunc, info = env.step(a)
        us.append(info["u"])
        corrections.add(float(info["correction"][0]))
    assert len(corrections) > 1 and max(abs(c) for c in corrections) > 0.05
    np.testing.assert_array_equal(np.array(us), out.episode.U[1::2])
    env.reset(seed=1)
    for a in (-30.0, 30.0):
        _, _, _, _, info = env.step(np.full(n_a, a, np.float32))
        assert abs(info["correction"][0]) == pytest.approx(0.8)  # clipped at ±ΔF_max
        assert n_a == 1 or abs(info["correction"][1]) == pytest.approx(0.05)  # and at ±Δθ_max
    with pytest.raises(ValueError, match=f"{n_a} finite value"):
        env.step(np.zeros(3, np.float32))


def test_cards_voltage_unchanged_and_old_cards_load_as_voltage(tmp_path):
    volt = json.loads((_save(tmp_path / "v", ResidualConfig()) / "card.json").read_text())
    assert "target" not in volt and "delta_f_max" not in volt  # a voltage card as before the force target
    assert load_residual(tmp_path / "v").config.target == "voltage"
    force = json.loads((_save(tmp_path / "f") / "card.json").read_text())
    assert force["target"] == "force" and force["delta_f_max"] == 0.8
    assert load_residual(tmp_path / "f").config == FORCE
    bad = save_residual(
        tmp_path / "b", residual_network(np.zeros(N_IN), np.ones(N_IN), hidden=(8,)), FORCE, "proximal"
    )  # two outputs for a one-entry correction
    with pytest.raises(ResidualError, match=r"the architecture gives 2 .unit. outputs, not 1 in \[−1, 1\]"):
        load_residual(bad)


def test_the_controller_refuses_another_estimator_than_its_cards(tmp_path, realistic):
    design, plant, ref, ekf = realistic
    adaptive = EstimatorSpec("ekf-adaptive", scale_weight=0.74, structure="realistic")
    folder = str(_save(tmp_path / "a", estimator=adaptive))
    kw = {"plant": plant, "sensors": PROXIMAL, "sensor_seed": 3}
    ctl = make_controller(ControllerSpec("residual", {"path": folder}), design)
    assert ctl.trained_estimator == adaptive
    run_closed_loop(ctl, ref, 3, estimator=adaptive, **kw)  # its own: runs
    for other, what in (
        (ekf, "name 'ekf', trained 'ekf-adaptive'"),
        (EstimatorSpec("ekf-adaptive", scale_weight=1.0, structure="realistic"), "scale_weight 1.0, trained 0.74"),
        (EstimatorSpec("ekf-adaptive", scale_weight=0.74), "the filter's structure"),
    ):
        with pytest.raises(ResidualError, match=what) as info:
            run_closed_loop(ctl, ref, 3, estimator=other, **kw)
        assert "--estimator ekf-adaptive:scale_weight=0.74,structure=realistic" in str(info.value)
    anyway = ResidualController(design, ResidualSettings(folder, any_estimator=True))
    assert run_closed_loop(anyway, ref, 3, estimator=ekf, **kw).episode.survived


@pytest.mark.parametrize("base", ["lqr", "pid"])
def test_the_force_residuals_linear_law_is_the_slopes_of_act(tmp_path, base):
    """The law of :meth:`ResidualController._force_law` against central differences of ``act`` at step 0
    (integrators zero): the voltages' feedthroughs D (x̂) and Dy (y), and the integrators' inputs B and By
    (their one-step increments); at zero output it is the base's law (same poles and margins)."""
    import torch

    from grasp_twin.model.realism.sensors import Measurement
    from grasp_twin.model.symbolic.dynamics import GraspModel
    from grasp_twin.oracle.stability import analyze_point, constant_reference, controller_law

    p, theta, ekf = GraspParams(), -0.1, EstimatorSpec("ekf")
    cfg = ResidualConfig(base=base, target="force", delta_f_max=0.8)
    zero = make_controller(ControllerSpec("residual", {"path": str(_save(tmp_path / "z", cfg))}), p)
    a = analyze_point(zero, theta, sensors=PROXIMAL, estimator=ekf)
    b = analyze_point(make_controller(ControllerSpec(base), p), theta, sensors=PROXIMAL, estimator=ekf)
    np.testing.assert_allclose(a.spectral_radius, b.spectral_radius, rtol=1e-12)
    for mode in a.margins:
        np.testing.assert_allclose(a.margins[mode].gain_db, b.margins[mode].gain_db, rtol=1e-9)

    m = GraspModel(p)
    x_op = equilibrium(p, theta_g=theta).x
    channels = PROXIMAL.build(m).channels
    y_op = np.asarray(m.measure(x_op), dtype=float).ravel()[[m.measurement_index(c) for c in channels]]
    ref = constant_reference(theta)
    net = _net(cfg, scale=0.02, bias=10.0)  # every hidden unit active near the point: no ReLU kink
    with torch.no_grad():
        net.body[-2].weight *= 1e-2  # the last layer's pre-activation off tanh's tails
        net.body[-2].bias.zero_()
    for _ in range(2):  # the last bias set so that ΔF ≈ 0.02·ΔF_max at the point: its setpoint clear of saturation
        ctl = make_controller(ControllerSpec("residual", {"path": str(_save(tmp_path / "n", cfg, net))}), p)
        ctl.reset(ref, x_op)
        ctl.act(x_op, 0, Measurement(y_op, channels))
        with torch.no_grad():
            net.body[-2].bias -= float(np.arctanh(ctl.last_correction[0] / cfg.delta_f_max)) - 0.02
    plain = make_controller(ControllerSpec(base), p)

    def step(x, y):  # the voltages and the integrators after one step from zero: the residual's less the base's
        ctl.reset(ref, x_op)
        plain.reset(ref, x_op)
        u = ctl.act(x, 0, Measurement(np.asarray(y, dtype=float), channels)) - plain.act(x, 0)
        return np.concatenate([u, ctl.base._z - plain._z])

    u_op = ctl.act(x_op, 0, Measurement(y_op, channels))
    law = ctl.linear_law(theta, x_op, y_op, u_op, channels)
    assert 0.01 < ctl.last_correction[0] < 0.03
    base_law = controller_law(ctl.base, theta, x_op)
    _g_z, g_u = setpoint_gains(ctl.base, theta, len(x_op))
    assert np.abs(g_u).max() > 10.0  # volts per newton of setpoint: the hook is not a no-op
    for arg, n, (D, B) in ((0, len(x_op), (law.D - base_law.D, law.B - base_law.B)), (1, len(y_op), (law.Dy, law.By))):
        op = (x_op, y_op)[arg]
        assert np.abs(D).max() > 1e-3 and np.abs(B).max() > 0  # the correction moves the voltages and integrators
        for i in range(n):
            # x̂ moves the base's volts by up to ~10⁵ V per unit: small steps, clear of the ±24 V saturation; y the
            # network's alone (the base's part is subtracted): steps large enough to see it over float32 rounding
            h = (1e-4 if arg == 0 else 1e-2) * max(1.0, abs(op[i]))
            hi, lo = op.copy(), op.copy()
            hi[i] += h
            lo[i] -= h
            fd = step(*((hi, y_op) if arg == 0 else (x_op, hi))) - step(*((lo, y_op) if arg == 0 else (x_op, lo)))
            fd /= 2 * h
            np.testing.assert_allclose(D[:, i], fd[:2], rtol=2e-2, atol=2e-2 * np.abs(D).max())
            np.testing.assert_allclose(B[:, i], fd[2:], rtol=2e-2, atol=2e-2 * np.abs(B).max())


def test_evaluate_refuses_another_estimator_in_one_line_before_work(tmp_path):
    from typer.testing import CliRunner

    from grasp_twin.cli.app import app

    folder = _save(tmp_path / "a", estimator=EstimatorSpec("ekf-adaptive", scale_weight=0.74, structure="realistic"))
    out = CliRunner().invoke(
        app,
        [
            "evaluate",
            "--controller",
            f"residual:{folder}",
            "--seeds",
            "0",
            "--steps",
            "5",
            "--plant",
            "realistic",
            "--sensors",
            "realistic",
            "--observation",
            "proximal",
            "--estimator",
            "ekf",
            "--out",
            str(tmp_path / "ev"),
        ],
    )
    assert out.exit_code == 2, out.output
    lines = [ln for ln in out.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--estimator: the residual" in lines[0] and "trained 'ekf-adaptive'" in lines[0]
    assert not (tmp_path / "ev").exists()


def test_a_residual_is_refused_on_another_design_than_its_trainings_calibrated_or_not(tmp_path, realistic):
    # a correction learnt on calibrated bases runs only with --calibrate, and one learnt without, only without
    from dataclasses import asdict

    from typer.testing import CliRunner

    from grasp_twin.cli.app import app

    design, _plant, _ref, ekf = realistic
    training = {"estimator": asdict(ekf)}
    cal = str(
        save_residual(
            tmp_path / "c", _net(FORCE), FORCE, "proximal", {"training": training | {"settings": {"calibrate": True}}}
        )
    )
    plain = str(_save(tmp_path / "p", estimator=ekf))
    assert make_controller(ControllerSpec("residual", {"path": cal}), design).trained_calibrated
    assert not make_controller(ControllerSpec("residual", {"path": plain}), design).trained_calibrated
    common = ["evaluate", "--seeds", "1000", "--steps", "5", "--workers", "1", "--plant", "realistic", "--plants", "1"]
    common += [
        "--observation",
        "proximal",
        "--sensors",
        "realistic",
        "--estimator",
        "ekf",
        "--out",
        str(tmp_path / "o"),
    ]
    for folder, extra, message in (
        (cal, [], "trained with its base designed on each instrument's bench calibration; give --calibrate"),
        (plain, ["--calibrate"], "trained with its base designed on the nominal design; drop --calibrate"),
    ):
        res = CliRunner().invoke(app, [*common, "--controller", f"residual:{folder}", *extra])
        assert res.exit_code == 2 and f"Error: --calibrate: the residual {folder} was {message}" in res.output, (
            res.output
        )
    anyway = ResidualController(design, ResidualSettings(cal, any_estimator=True))
    anyway.check_calibration(False)  # a robustness study may run it anyway
