import numpy as np
import pytest

from grasp_twin.model.task.metrics import episode_metrics


def test_metrics_on_a_hand_computed_case():
    # F errors 0.1, −0.3, 0.2 N on F_ref = 10 N; angle errors 0.01, 0.02, 0.03 rad; stroke 0.5 rad
    F = np.array([10.1, 9.7, 10.2])
    ref = np.array([0.0, 0.5, 0.25])
    th = ref + [0.01, -0.02, 0.03]
    m = episode_metrics(F, th, ref, F_ref=10.0, survived=True)
    assert m.force_err_mean_pct == pytest.approx(100 * 0.2 / 10)
    assert m.force_err_max_N == pytest.approx(0.3)
    assert m.angle_err_mean_rad == pytest.approx(0.02)
    assert m.angle_err_pct == pytest.approx(100 * 0.02 / 0.5)
    assert m.survived and m.steps == 3


def test_metrics_refuse_mismatched_input_and_flag_a_still_reference():
    with pytest.raises(ValueError, match="equal, non-empty"):
        episode_metrics([1.0, 2.0], [0.0], [0.0], 1.0, True)
    with pytest.raises(ValueError, match="F_ref"):
        episode_metrics([1.0], [0.0], [0.0], 0.0, True)
    assert episode_metrics([1.0], [0.1], [0.0], 1.0, False).angle_err_pct is None
