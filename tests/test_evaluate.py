"""Many references: the serial, process-pool and Ray paths give the same results."""

import pytest

from grasp_twin.oracle.evaluate import aggregate, evaluate, parse_seeds
from grasp_twin.oracle.registry import ControllerSpec

SPEC = ControllerSpec("pid")


def _strip(res):
    return [{k: v for k, v in r.items() if not k.startswith("compute")} for r in res["per_reference"]]


def test_parallel_and_ray_paths_equal_the_serial_one():
    serial = evaluate(SPEC, [3, 4, 5], 60, workers=1)
    pool = evaluate(SPEC, [3, 4, 5], 60, workers=2)
    assert _strip(pool) == _strip(serial) and [r["seed"] for r in serial["per_reference"]] == [3, 4, 5]
    ray = pytest.importorskip("ray")
    ray_res = evaluate(SPEC, [3, 4, 5], 60, ray_address="local")
    assert _strip(ray_res) == _strip(serial)
    assert not ray.is_initialized()


def test_aggregate_is_mean_and_worst():
    rows = [
        {
            "force_err_mean_pct": 1.0,
            "force_err_max_N": 0.1,
            "angle_err_pct": 2.0,
            "angle_err_mean_rad": 0.01,
            "survived": True,
            "compute_s": [1e-3, 2e-3],
        },
        {
            "force_err_mean_pct": 3.0,
            "force_err_max_N": 0.3,
            "angle_err_pct": 4.0,
            "angle_err_mean_rad": 0.03,
            "survived": False,
            "compute_s": [3e-3],
        },
    ]
    t = aggregate(rows)
    assert t["force_err_mean_pct"] == {"mean": 2.0, "worst": 3.0}
    assert t["angle_err_mean_rad"]["worst"] == 0.03 and t["survived"] == {"count": 1, "of": 2}
    assert t["compute_median_s"] == pytest.approx(2e-3)


def test_seed_ranges():
    assert parse_seeds("3:6") == [3, 4, 5] and parse_seeds("1,7") == [1, 7]
    with pytest.raises(ValueError, match="A:B"):
        parse_seeds("5:2")


def test_seeds_are_refused_when_negative_or_repeated():
    with pytest.raises(ValueError, match="must not repeat"):
        parse_seeds("1,1,1")  # would count one reference three times
    with pytest.raises(ValueError, match="seeds must be ≥ 0, got -1"):
        parse_seeds("-1:2")
    with pytest.raises(ValueError, match="must not repeat"):
        evaluate(SPEC, [3, 3], 10, workers=1)


def test_an_evaluation_needs_two_steps_and_workers_at_least_one():
    from grasp_twin.model.parallel import parallel_map

    with pytest.raises(ValueError, match="steps ≥ 2"):
        evaluate(SPEC, [0], 1, workers=1)
    with pytest.raises(ValueError, match=r"workers must be an integer ≥ 1 \[processes\], got 0"):
        parallel_map(abs, [1, -2], workers=0)
    assert parallel_map(abs, [1, -2], workers=1) == [1, 2]


def test_aggregate_reports_no_angle_error_rather_than_failing_when_no_reference_moved():
    rows = [
        {
            "force_err_mean_pct": 1.0,
            "force_err_max_N": 0.1,
            "angle_err_pct": None,
            "angle_err_mean_rad": 0.01,
            "survived": True,
            "compute_s": [1e-3],
        }
    ]
    t = aggregate(rows)
    assert t["angle_err_pct"] == {"mean": None, "worst": None} and t["force_err_mean_pct"]["mean"] == 1.0


def test_sweeps_refuse_bad_grids_before_running():
    from grasp_twin.oracle import sweeps

    for weights in ([1.0, 1e-2, 1e-4], [0.0, 0.1, 1.0], [1e-3, 1e-2]):
        with pytest.raises(ValueError, match=r"≥ 3 finite weights w_F > 0 \[1/N\] in increasing order"):
            sweeps.pareto(weights, [0], 5, workers=1)
    with pytest.raises(ValueError, match="distinct horizons"):
        sweeps.horizon([2, 2], [0], 5, workers=1)
    with pytest.raises(ValueError, match="horizon must be ≥ 1"):
        sweeps.horizon([0, 1], [0], 5, workers=1)
