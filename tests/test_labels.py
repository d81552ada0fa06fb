"""Teacher labels for DAgger (oracle.labels): the chained warm start within a chunk, cold chunk starts,
the same arrays serially and on worker processes, the jobs' order, and refused inputs."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_twin.model import GraspParams, parallel, reference_from_seed
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.oracle.harness import run_closed_loop
from grasp_twin.oracle.labels import LabelJob, label_trajectories
from grasp_twin.oracle.qp_mpc import QPMPC
from grasp_twin.oracle.registry import ControllerSpec, make_controller

P = GraspParams()


@pytest.fixture(scope="module")
def visited():
    """States an LQR (a stand-in for a student) visits on references 3 and 4, 40 steps each."""
    lqr = make_controller(ControllerSpec("lqr"), P)
    return {seed: run_closed_loop(lqr, reference_from_seed(seed), 40, P).episode.X[:-1] for seed in (3, 4)}


@pytest.fixture(scope="module")
def teacher():
    return QPMPC(P)


def _hand(teacher, states, k0, seed, chunk):
    """The labels by hand: QPMPC.label chained from warm=None, restarted cold every ``chunk`` states."""
    ref, out, warm = reference_from_seed(seed), [], None
    for i, x in enumerate(states):
        u, warm = teacher.label(x, k0 + i, ref, None if i % chunk == 0 else warm)
        out.append(u)
    return np.array(out)


def test_one_chunk_is_the_teachers_warm_start_chained_from_a_cold_start(visited, teacher):
    X = visited[3][5:30]
    (labels,) = label_trajectories(P, [LabelJob(3, 5, X)], chunk=100, workers=1)
    assert labels.shape == (25, 2) and labels.dtype == np.float64
    np.testing.assert_array_equal(labels, _hand(teacher, X, 5, 3, chunk=100))


def test_labels_of_the_mpcs_own_closed_loop_are_its_voltages():
    # along its own trajectory, from its own cold start, the chained teacher is the MPC as it ran
    res = run_closed_loop(QPMPC(P), reference_from_seed(1000), 30, P)
    (labels,) = label_trajectories(P, [LabelJob(1000, 0, res.episode.X[:-1])], chunk=30, workers=1)
    np.testing.assert_array_equal(labels, res.episode.U)


def test_each_chunk_starts_cold(visited, teacher):
    X, ref = visited[4][:20], reference_from_seed(4)
    (labels,) = label_trajectories(P, [LabelJob(4, 2, X)], chunk=7, workers=1)
    np.testing.assert_array_equal(labels, _hand(teacher, X, 2, 4, chunk=7))
    for row in (0, 7, 14):
        np.testing.assert_array_equal(labels[row], teacher.label(X[row], 2 + row, ref, None)[0])
    # and a chained label is not a cold one (else the test above would not tell them apart)
    assert not np.array_equal(labels[8], teacher.label(X[8], 10, ref, None)[0])


def test_workers_do_not_change_the_labels_and_jobs_come_back_in_order(visited):
    jobs = [
        LabelJob(4, 0, visited[4][:13]),
        LabelJob(3, 7, visited[3][7:9]),
        LabelJob(3, 0, visited[3][:0]),
        LabelJob(4, 20, visited[4][20:40]),
    ]
    ticks: list[int] = []
    serial = label_trajectories(P, jobs, chunk=6, workers=1, progress=ticks.append)
    pooled = label_trajectories(P, jobs, chunk=6, workers=2)
    assert 2 in parallel._KEPT  # the pool, with the teachers its processes built, serves the next call
    again = label_trajectories(P, jobs, chunk=6, workers=2)
    parallel.close_pools()
    assert [a.shape for a in serial] == [(13, 2), (2, 2), (0, 2), (20, 2)]
    for a, b, c in zip(serial, pooled, again, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert ticks == [6, 6, 1, 2, 6, 6, 6, 2]  # one tick per chunk, with its labels
    # a job labelled alone gets the same labels as among others
    np.testing.assert_array_equal(label_trajectories(P, jobs[3:], chunk=6, workers=1)[0], serial[3])


def test_no_jobs_no_labels():
    assert label_trajectories(P, [], workers=2) == []


X_OK = np.zeros((3, len(STATE_NAMES)))


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: LabelJob(0, 0, np.zeros((3, 5))), "LabelJob.states must have shape (n, 8)"),
        (lambda: LabelJob(0, 0, np.zeros(8)), "got shape (8,)"),
        (lambda: LabelJob(0, 0, np.full((2, 8), np.nan)), "LabelJob.states must be finite [SI units]: row 0"),
        (lambda: LabelJob(0, 0, [["a"] * 8]), "LabelJob.states must be a float array"),
        (lambda: LabelJob(0, -1, X_OK), "LabelJob.k0 must be an integer ≥ 0 [control steps], got -1"),
        (lambda: LabelJob(0, 1.5, X_OK), "LabelJob.k0 must be an integer ≥ 0 [control steps], got 1.5"),
        (lambda: LabelJob(-2, 0, X_OK), "LabelJob.reference_seed must be an integer ≥ 0 [–], got -2"),
        (lambda: label_trajectories(P, [LabelJob(0, 0, X_OK)], chunk=0), "chunk must be an integer ≥ 1 [states]"),
        (lambda: label_trajectories(P, [LabelJob(0, 0, X_OK)], workers=0), "workers must be an integer ≥ 1"),
        (lambda: label_trajectories(P, [X_OK]), "jobs[0] must be a LabelJob, got ndarray"),
        (lambda: label_trajectories(P, [], settings=object()), "settings must be QPMPCSettings or None"),
    ],
)
def test_bad_inputs_are_refused_naming_the_input(make, message):
    with pytest.raises((ValueError, TypeError)) as info:
        make()
    assert message in str(info.value)


def test_a_job_keeps_its_own_copy_of_the_states(visited):
    X = visited[3][:4].copy()
    job = LabelJob(3, 0, X)
    X[:] = 0.0
    assert job.states.any() and not job.states.flags.writeable


def test_bench_labels_reports_the_rate_against_one_process():
    import json

    from typer.testing import CliRunner

    from grasp_twin.cli.app import app

    argv = ["bench", "labels", "--workers", "1", "--references", "1", "--steps", "20", "--chunk", "10"]
    res = CliRunner().invoke(app, [*argv, "--repeats", "1", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["labels"] == 20 and out["workers"] == 1 and out["identical"]
    assert out["labels_per_s"] > 0 and out["serial_labels_per_s"] > 0 and out["speedup"] > 0
