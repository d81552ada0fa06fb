"""One contract for every controller in the registry (in the style of d3rlpy's shared algorithm tester).

Each controller, with settings small enough for a test, must: refuse ``act`` before
``reset`` and a malformed state at ``reset``, with a message naming it; return two finite
voltages within ±V_max; be deterministic (two instances, the same inputs, the same
voltages); and be rebuilt identically from a pickled spec (what parallel workers get).
"""

from __future__ import annotations

import pickle
import tempfile
from functools import lru_cache

import numpy as np
import pytest

from grasp_twin.model import GraspParams, reference_from_seed
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.oracle.registry import CONTROLLERS, ControllerSpec, make_controller

SMALL = {
    "cmaes": {"generations": 3, "horizon": 2},
    "cmaes-fast": {"generations": 3, "horizon": 2},
    "mpc": {"horizon": 3},
    "mpc-qp": {"horizon": 3},
}
NAMES = sorted(CONTROLLERS)


@lru_cache(maxsize=1)
def _zero_residual() -> str:
    """A residual at its start (zero correction), written once for the module."""
    from grasp_twin.learning.residual import ResidualConfig, residual_labels, residual_network, save_residual

    n = len(residual_labels("proximal", True, True))
    return str(
        save_residual(
            tempfile.mkdtemp(prefix="residual-"),
            residual_network(np.zeros(n), np.ones(n), (8,)),
            ResidualConfig(),
            "proximal",
        )
    )


def _spec(name: str) -> ControllerSpec:
    return ControllerSpec(name, {"path": _zero_residual()} if name == "residual" else SMALL.get(name, {}))


def _inputs(steps: int = 6):
    """A start state and states near it (a slightly perturbed equilibrium, as an estimator gives)."""
    ref = reference_from_seed(5)
    x0 = equilibrium(theta_g=float(ref(0.0))).x
    rng = np.random.default_rng(0)
    scale = np.array([1e-3 if n.startswith("theta") else 1e-2 for n in STATE_NAMES])
    return ref, x0, [x0 + scale * rng.standard_normal(len(x0)) for _ in range(steps)]


def _run(controller, ref, x0, xs):
    """The voltages for the states xs; a controller that wants the measurement gets ideal sensors' reading of x."""
    from grasp_twin.model import GraspModel
    from grasp_twin.model.realism.sensors import IdealSensors
    from grasp_twin.oracle.harness import wants_measurement

    controller.reset(ref, x0.copy())
    if not wants_measurement(controller):
        return np.array([controller.act(x.copy(), k) for k, x in enumerate(xs)])
    sensors = IdealSensors(GraspModel())
    return np.array([controller.act(x.copy(), k, sensors.measure(x)) for k, x in enumerate(xs)])


def test_every_registered_controller_is_under_contract():
    assert set(NAMES) == {"hold", "pid", "lqr", "cmaes", "cmaes-fast", "mpc", "mpc-qp", "policy", "residual"}


@pytest.mark.parametrize("name", NAMES)
def test_act_before_reset_is_refused(name):
    c = make_controller(_spec(name), GraspParams())
    with pytest.raises(RuntimeError, match=rf"controller '{name}': call reset\(reference, x0\) before act"):
        c.act(np.zeros(len(STATE_NAMES)), 0)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [np.zeros(3), np.full(len(STATE_NAMES), np.nan)])
def test_a_malformed_start_state_is_refused(name, bad):
    c = make_controller(_spec(name), GraspParams())
    with pytest.raises(ValueError, match=name):
        c.reset(reference_from_seed(0), bad)


@pytest.mark.parametrize("name", NAMES)
def test_voltages_finite_bounded_deterministic_and_rebuilt_from_a_pickled_spec(name):
    spec = _spec(name)
    p = GraspParams()
    ref, x0, xs = _inputs()
    first = _run(make_controller(spec, p), ref, x0, xs)
    assert first.shape == (len(xs), 2) and np.all(np.isfinite(first))
    assert np.all(np.abs(first) <= p.V_max)
    np.testing.assert_array_equal(_run(make_controller(spec, p), ref, x0, xs), first)
    clone = pickle.loads(pickle.dumps(spec))
    np.testing.assert_array_equal(_run(make_controller(clone, p), ref, x0, xs), first)
    # a reset forgets the episode: the second run of one instance equals the first
    c = make_controller(spec, p)
    _run(c, ref, x0, xs)
    np.testing.assert_array_equal(_run(c, ref, x0, xs), first)
