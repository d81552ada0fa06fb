"""Plant, sensors, estimator and controller are separate: no controller reads the plant's state."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_twin.model import GraspParams, ModelOptions, reference_from_seed
from grasp_twin.model.estimation.estimator import MeasuredState
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.sensors import IdealSensors, Measurement, SensorSpec
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.evaluate import evaluate
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.registry import ControllerSpec, make_controller

THG = STATE_NAMES.index("theta_g")


class OffsetJawSensors(IdealSensors):
    """Ideal sensors whose jaw encoder reads 0.01 rad high: what a controller sees is not the truth."""

    name = "offset-jaw"

    def measure(self, x):
        y = super().measure(x)
        values = y.values.copy()
        values[y.names.index("theta_g")] += 0.01
        return Measurement(values, y.names)


class OffsetSpec:
    def build(self, plant_model):
        return OffsetJawSensors(plant_model)


class Spy:
    """Holds the plant's holding voltages and records every state it is given."""

    name = "spy"

    def __init__(self, params):
        self.params, self.seen = params, []

    def reset(self, reference, x0):
        self.seen.append(np.array(x0))
        self.u = equilibrium(self.params, theta_g=float(x0[THG]) - 0.01).u

    def act(self, x, k):
        self.seen.append(np.array(x))
        return self.u


def test_the_controller_gets_the_measurement_not_the_state():
    p = GraspParams()
    spy = Spy(p)
    res = run_closed_loop(spy, reference_from_seed(0), 20, p, sensors=OffsetSpec())
    seen, truth = np.array(spy.seen[1:]), res.episode.X[:-1]
    assert seen.shape == truth.shape
    np.testing.assert_allclose(seen[:, THG], truth[:, THG] + 0.01, rtol=0, atol=1e-12)
    others = [i for i in range(len(STATE_NAMES)) if i != THG]
    np.testing.assert_allclose(seen[:, others], truth[:, others], rtol=1e-15, atol=0)
    assert res.episode.setup["sensors"]["name"] == "offset-jaw"


def test_a_state_controller_on_proximal_sensors_needs_an_estimator():
    p = GraspParams()
    with pytest.raises(ValueError, match="theta_g, omega_g, which the sensors do not measure"):
        run_closed_loop(
            make_controller(ControllerSpec("lqr"), p),
            reference_from_seed(0),
            5,
            p,
            sensors=SensorSpec(channels="proximal"),
        )


def test_lqr_designed_on_the_default_model_runs_on_a_plant_with_lower_kv():
    design = GraspParams()
    plant = Plant(design.replace(k_v=0.95 * design.k_v))
    ref = reference_from_seed(1000)
    nominal = run_closed_loop(make_controller(ControllerSpec("lqr"), design), ref, 400, design)
    mismatch = run_closed_loop(make_controller(ControllerSpec("lqr"), design), ref, 400, plant=plant)
    assert mismatch.episode.setup["plant"]["params"]["k_v"] == pytest.approx(0.95 * 0.0438)
    assert mismatch.episode.setup["controller"]["design_params"]["k_v"] == 0.0438
    assert mismatch.episode.survived
    # the same controller on another plant does something else (k_v sets the holding voltage)
    assert not np.allclose(mismatch.episode.U, nominal.episode.U)
    # it starts from the plant's own equilibrium, not the controller's
    np.testing.assert_allclose(mismatch.episode.X[0], equilibrium(plant.params, float(ref(0.0))).x)


def test_evaluate_names_design_and_plant_parameters():
    design = GraspParams()
    plant = design.replace(k_v=0.95 * design.k_v)
    out = evaluate(ControllerSpec("pid"), [1000], 50, design, workers=1, plant_params=plant)
    assert out["design_params"]["k_v"] == 0.0438 and out["plant_params"]["k_v"] == pytest.approx(0.95 * 0.0438)
    same = evaluate(ControllerSpec("pid"), [1000], 50, design, workers=1)
    assert out["per_reference"][0]["angle_err_mean_rad"] != same["per_reference"][0]["angle_err_mean_rad"]


def test_an_extra_state_option_runs_through_model_harness_and_estimator():
    # The current sensors' low-pass filter adds two states; the controller's model has eight.
    options = ModelOptions(current_filter=2e-5)
    plant = Plant(GraspParams(), options)
    m = plant.model()
    assert m.nx == 10 and m.state_names[-2:] == ("I_f1", "I_f2")
    eq = equilibrium(options=options)
    assert eq.I_f1 == pytest.approx(eq.I_1, rel=1e-12)  # the filter settles on the current at rest
    res = run_closed_loop(
        make_controller(ControllerSpec("pid"), GraspParams()), reference_from_seed(0), 200, plant=plant
    )
    assert res.episode.X.shape[1] == 10 and res.episode.survived
    assert res.episode.metrics().angle_err_pct < 5.0


def test_filtered_current_channel_lags_the_current():
    # dI_f/dt = (I − I_f)/τ_f: after a voltage step the measured current trails the true one
    from grasp_twin.model.sim.simulate import make_simulator

    options = ModelOptions(current_filter=2e-3)  # slow against the 1 ms step, so it visibly lags
    sim = make_simulator("casadi", options=options)
    x = equilibrium(options=options).x
    x1 = sim.step(x, equilibrium().u + [2.0, 2.0])
    y = IdealSensors(sim.model).measure(x1)
    i1, if1 = x1[sim.model.index("I_1")], x1[sim.model.index("I_f1")]
    assert y["I_1"] == if1 and abs(if1 - eq_current()) < abs(i1 - eq_current())


def eq_current():
    return equilibrium().I_1


def test_measured_state_refuses_other_channels():
    est = MeasuredState(STATE_NAMES, SensorSpec().build(Plant().model()).channels)
    with pytest.raises(ValueError, match="differ from the ones the estimator was built for"):
        est.update(Measurement(np.zeros(2), ("theta_m1", "theta_m2")), np.zeros(2))
