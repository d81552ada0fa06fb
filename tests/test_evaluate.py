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
    rows = [{"force_err_mean_pct": 1.0, "force_err_max_N": 0.1, "angle_err_pct": 2.0, "angle_err_mean_rad": 0.01,
             "survived": True, "compute_s": [1e-3, 2e-3]},
            {"force_err_mean_pct": 3.0, "force_err_max_N": 0.3, "angle_err_pct": 4.0, "angle_err_mean_rad": 0.03,
             "survived": False, "compute_s": [3e-3]}]
    t = aggregate(rows)
    assert t["force_err_mean_pct"] == {"mean": 2.0, "worst": 3.0}
    assert t["angle_err_mean_rad"]["worst"] == 0.03 and t["survived"] == {"count": 1, "of": 2}
    assert t["compute_median_s"] == pytest.approx(2e-3)


def test_seed_ranges():
    assert parse_seeds("3:6") == [3, 4, 5] and parse_seeds("1,7") == [1, 7]
    with pytest.raises(ValueError, match="A:B"):
        parse_seeds("5:2")
