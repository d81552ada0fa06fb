"""`grasp simulate` writes its trajectory as the episode runs (model/sim/trajectory.py): the same
bytes as the in-memory episode's file, a chunk at a time, in memory that does not grow with
the steps, and nothing under the final name until the episode has ended."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from grasp_twin.analysis.files import write_episode
from grasp_twin.cli.app import app
from grasp_twin.model import GraspParams, make_simulator, reference_from_seed, run_open_loop
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.sim.episode import stream_open_loop
from grasp_twin.model.sim.trajectory import stream_trajectory
from grasp_twin.model.symbolic.equilibrium import equilibrium
from grasp_twin.model.task.metrics import MetricSums, episode_metrics
from grasp_twin.oracle import harness
from grasp_twin.oracle.harness import run_closed_loop, stream_closed_loop
from grasp_twin.oracle.registry import ControllerSpec, make_controller

runner = CliRunner()
F_REF = GraspParams().F_ref


class Push:
    """The hold voltages, 5 V more on both motors from step ``at`` on: the grasp is lost some 55 steps later."""

    name = "push"

    def __init__(self, at: int = 0) -> None:
        self.at = at

    def reset(self, reference, x0):
        self._u = equilibrium(theta_g=float(reference(0.0))).u

    def act(self, x, k):
        return self._u if k < self.at else self._u + 5.0


class Fails:
    """The hold voltages until step ``at``, where it raises (an interrupted run)."""

    name = "fails"

    def __init__(self, at: int) -> None:
        self.at = at

    def reset(self, reference, x0):
        self._u = equilibrium(theta_g=float(reference(0.0))).u

    def act(self, x, k):
        if k == self.at:
            raise KeyboardInterrupt
        return self._u


def _streamed(tmp_path, controller, steps, chunk, seed=2, **kw):
    ref = reference_from_seed(seed)
    with stream_trajectory(tmp_path / "trajectory.csv", Plant().model().state_names, F_REF, **kw) as ts:
        run = stream_closed_loop(controller, ref, steps, ts, plant=Plant(), chunk=chunk)
    return run, ts


@pytest.mark.parametrize("controller, steps", [("lqr", 50), ("push", 100)], ids=["survives", "grasp lost"])
def test_a_streamed_closed_loop_is_the_in_memory_episode_byte_for_byte(tmp_path, controller, steps):
    # 7 steps a chunk: several chunks and a short last one; the same file, metrics, compute statistics
    make = (
        (lambda: make_controller(ControllerSpec("lqr"), GraspParams()))
        if controller == "lqr"
        else (lambda: Push(at=20))
    )
    res = run_closed_loop(make(), reference_from_seed(2), steps, plant=Plant())
    whole = write_episode(res.episode, tmp_path / "memory")["trajectory"].read_bytes()
    (tmp_path / "stream").mkdir()
    run, ts = _streamed(tmp_path / "stream", make(), steps, chunk=7)
    assert (tmp_path / "stream" / "trajectory.csv").read_bytes() == whole
    assert run.survived == res.episode.survived == (controller == "lqr") and run.steps == res.episode.steps
    assert ts.metrics(run.survived) == res.episode.metrics()  # one block of metrics: to the bit
    assert ts.largest_chunk <= 7 and len(ts.compute_s) == run.steps
    assert run.setup == res.episode.setup
    trace = ts.trace()  # a short episode's plot draws every instant
    assert trace.stride == 1 and np.array_equal(trace.t, res.episode.t)
    assert np.array_equal(trace.F_g, res.episode.F_g) and np.array_equal(trace.theta_g, res.episode.state("theta_g"))


@pytest.mark.parametrize("volts", [3.0, 8.0], ids=["survives", "grasp lost"])
def test_a_streamed_open_loop_is_the_in_memory_episode_byte_for_byte(tmp_path, volts):
    sim, ref = make_simulator("c"), reference_from_seed(1)
    x0 = equilibrium(theta_g=float(ref(0.0))).x
    U = volts + np.random.default_rng(0).normal(0, 1, (120, 2))
    ep = run_open_loop(sim, ref, x0, U)
    whole = write_episode(ep, tmp_path / "memory")["trajectory"].read_bytes()
    with stream_trajectory(tmp_path / "trajectory.csv", sim.model.state_names, F_REF) as ts:
        survived, n, setup = stream_open_loop(sim, ref, x0, U, ts, chunk=6)
    assert (tmp_path / "trajectory.csv").read_bytes() == whole
    assert (survived, n, setup) == (ep.survived, ep.steps, ep.setup) and survived == (volts < 5)
    assert ts.metrics(survived) == ep.metrics() and ts.largest_chunk <= 6


def test_the_stream_holds_one_chunk_whatever_the_steps(tmp_path, monkeypatch):
    """What grows with the steps is the compute time of each (8 bytes): the episode's lists hold
    one chunk, the writer is handed one at a time, the plot's trace stays within its points."""
    held = []
    advance = harness.EpisodeRun.advance

    def spy(self, *args, **kwargs):
        advance(self, *args, **kwargs)
        held.append(len(self.X) + len(self.X_hat) + len(self.F))

    monkeypatch.setattr(harness.EpisodeRun, "advance", spy)
    run, ts = _streamed(
        tmp_path, make_controller(ControllerSpec("hold"), GraspParams()), 300, chunk=8, plot_points=16, metric_block=8
    )
    assert run.survived and ts.rows_written == 301 and max(held) <= 3 * (8 + 1) and ts.largest_chunk <= 8
    assert ts.compute_s.itemsize == 8 and len(ts.compute_s) == 300
    assert len(ts._waiting) <= 2  # the metrics' values not yet summed: at most two chunks'
    trace = ts.trace()
    assert len(trace.t) <= 16 + 1 and trace.stride == 32 and trace.t[-1] == pytest.approx(0.3)
    k = np.rint(trace.t[:-1] / 1e-3).astype(int)
    assert np.all(k % trace.stride == 0) and np.all(np.diff(k) == trace.stride)  # every stride-th instant
    # the metrics summed over blocks of 8 steps are the whole episode's to rounding
    res = run_closed_loop(
        make_controller(ControllerSpec("hold"), GraspParams()), reference_from_seed(2), 300, plant=Plant()
    )
    whole, streamed = res.episode.metrics().to_dict(), ts.metrics(run.survived).to_dict()
    assert streamed == pytest.approx(whole, rel=1e-12) and streamed["force_err_max_N"] == whole["force_err_max_N"]


def test_metric_sums_over_chunks_are_episode_metrics():
    rng = np.random.default_rng(3)
    F, th, ref = F_REF + rng.normal(0, 0.1, 1000), rng.normal(0, 0.2, 1000), np.sin(np.arange(1000) / 90)
    whole = episode_metrics(F, th, ref, F_REF, True)
    assert MetricSums(F_REF).add(F, th, ref).metrics(True) == whole  # one chunk: the same reductions
    sums = MetricSums(F_REF)
    for lo in range(0, 1000, 77):
        sums = sums.add(F[lo : lo + 77], th[lo : lo + 77], ref[lo : lo + 77])
    assert sums.metrics(True).to_dict() == pytest.approx(whole.to_dict(), rel=1e-13) and sums.steps == 1000
    assert MetricSums(F_REF).add(F[:5], th[:5], np.zeros(5)).metrics(False).angle_err_pct is None  # no stroke
    with pytest.raises(ValueError, match="at least one step"):
        MetricSums(F_REF).metrics(True)


def test_an_interrupted_run_leaves_the_old_file_and_no_temporary(tmp_path):
    old = tmp_path / "trajectory.csv"
    old.write_text("an earlier run\n")
    with pytest.raises(KeyboardInterrupt):
        _streamed(tmp_path, Fails(at=30), 100, chunk=7)  # four chunks written, then the interrupt
    assert old.read_text() == "an earlier run\n" and [p.name for p in tmp_path.iterdir()] == ["trajectory.csv"]


def test_simulate_writes_what_the_in_memory_episode_would(tmp_path):
    out = json.loads(
        runner.invoke(
            app,
            [
                "simulate",
                "--controller",
                "lqr",
                "--seed",
                "2",
                "--steps",
                "40",
                "--out",
                str(tmp_path / "cli"),
                "--json",
            ],
        ).output
    )
    res = run_closed_loop(
        make_controller(ControllerSpec("lqr"), GraspParams()), reference_from_seed(2), 40, plant=Plant()
    )
    files = write_episode(res.episode, tmp_path / "memory")
    assert (tmp_path / "cli" / "trajectory.csv").read_bytes() == files["trajectory"].read_bytes()
    written = json.loads((tmp_path / "cli" / "metrics.json").read_text())
    memory = json.loads(files["metrics"].read_text())
    assert {k: written[k] for k in memory} == memory  # the same metrics and setup, beside the run's own keys
    assert out["metrics"]["steps"] == 40 and (tmp_path / "cli" / "episode.png").stat().st_size > 10_000
    assert not [p for p in (tmp_path / "cli").iterdir() if p.suffix == ".tmp"]


def test_simulate_steps_are_bounded_by_time_not_memory(tmp_path):
    from grasp_twin.cli.main import SIMULATE_MAX_STEPS

    assert SIMULATE_MAX_STEPS == 10_000_000
    res = runner.invoke(app, ["simulate", "--steps", str(SIMULATE_MAX_STEPS + 1), "--out", str(tmp_path)])
    assert res.exit_code == 2 and "streams to disk" in res.output and len(res.output.strip().splitlines()) == 1


def test_progress_is_told_of_every_step_once(tmp_path):
    told = []
    ref = reference_from_seed(0)
    with stream_trajectory(tmp_path / "a.csv", Plant().model().state_names, F_REF) as ts:
        stream_closed_loop(Push(at=20), ref, 2500, ts, plant=Plant(), chunk=2000, progress=told.append)
    assert sum(told) == 2500 and ts.largest_chunk <= 2000  # the grasp was lost early: the rest told at the end
    told.clear()
    with stream_trajectory(tmp_path / "b.csv", Plant().model().state_names, F_REF) as ts:
        stream_closed_loop(
            make_controller(ControllerSpec("hold"), GraspParams()),
            ref,
            2500,
            ts,
            plant=Plant(),
            chunk=2000,
            progress=told.append,
        )
    assert told == [1000, 1000, 500] and ts.largest_chunk == 2000  # a bar that moves between chunks


def test_metric_sums_carry_the_grip_figures_of_episode_metrics():
    rng = np.random.default_rng(4)
    F, th, ref = F_REF + rng.normal(0, 0.1, 600), rng.normal(0, 0.2, 600), np.sin(np.arange(600) / 90)
    geo = {"r_tip": 0.01, "r_p": 0.0016}
    whole = episode_metrics(F, th, ref, F_REF, True, **geo)
    assert MetricSums(F_REF, **geo).add(F, th, ref).metrics(True) == whole  # one chunk: to the bit
    sums = MetricSums(F_REF, **geo)
    for i in range(0, 600, 70):
        sums = sums.add(F[i : i + 70], th[i : i + 70], ref[i : i + 70])
    chunked = sums.metrics(True)
    assert chunked.to_dict() == pytest.approx(whole.to_dict(), rel=1e-12)
    assert chunked.grip_torque_err_rms_mNm > chunked.grip_torque_err_mean_mNm > 0
    assert MetricSums(F_REF).add(F, th, ref).metrics(True).tension_err_mean_N is None  # no geometry, no figures
