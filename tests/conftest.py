"""Shared fixtures. Generated code is built into a fresh cache per test session, so the
suite exercises the build (and never reuses a developer's cache)."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

os.environ["GRASP_CACHE_DIR"] = tempfile.mkdtemp(prefix="grasp-cache-")
atexit.register(shutil.rmtree, os.environ["GRASP_CACHE_DIR"], ignore_errors=True)  # each process removes its own
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does: small matrices, parallel episodes
os.environ.setdefault("MPLBACKEND", "Agg")

from grasp_twin.model import GraspModel, ModelOptions, equilibrium, make_simulator  # noqa: E402


@pytest.fixture(scope="session")
def model() -> GraspModel:
    return GraspModel()


@pytest.fixture(scope="session")
def sims(model):
    """The three backends of the default model (sign friction)."""
    return {b: make_simulator(b, model=model) for b in ("casadi", "numba", "c")}


@pytest.fixture(scope="session")
def stick_model() -> GraspModel:
    return GraspModel(options=ModelOptions(friction="stick-slip"))


@pytest.fixture(scope="session")
def eq():
    return equilibrium()


@pytest.fixture(scope="session")
def moving_case(sims, eq):
    """A start state and 200 voltage pairs under which no velocity crosses zero.

    Motor 1 turns forward, motor 2 backward (the differential mode), so the jaw slides at
    ≈ 3 rad/s while the common mode holds the force; the voltages vary by ±0.3 V at 5 and
    7 Hz. ``test_moving_case_has_no_zero_crossing`` checks the claim substep by substep.
    """
    dv = 1.5
    x0 = sims["c"].rollout(eq.x, np.tile(eq.u + [dv, -dv], (150, 1)))[-1]
    k = np.arange(200)
    U = eq.u + np.stack([dv + 0.3 * np.sin(2 * np.pi * 5 * k / 1000), -dv + 0.3 * np.cos(2 * np.pi * 7 * k / 1000)], 1)
    return x0, U


@pytest.fixture(scope="session")
def chatter_case(eq):
    """From rest, voltages oscillating around the holding ones: velocities cross zero often."""
    k = np.arange(200)
    return eq.x, eq.u + 0.8 * np.stack([np.sin(2 * np.pi * 20 * k / 1000), np.sin(2 * np.pi * 13 * k / 1000 + 1)], 1)
