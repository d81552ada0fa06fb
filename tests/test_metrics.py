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


R_TIP, R_P = 0.01, 0.0016  # the paper's tip and pulley radii [m]


def test_a_constant_force_offset_is_a_grip_torque_error_of_offset_times_r_tip():
    # F_g 0.2 N above F_ref at every step: |Δτ| = 0.2 N · 0.01 m = 2 mN·m, mean = max = RMS;
    # the tendons' mean tension 0.2·r_tip/r_p = 1.25 N above T_ref = F_ref·r_tip/r_p
    F = np.full(4, 12.57 + 0.2)
    m = episode_metrics(F, np.zeros(4), np.zeros(4), F_ref=12.57, survived=True, r_tip=R_TIP, r_p=R_P)
    for key in ("grip_torque_err_mean_mNm", "grip_torque_err_max_mNm", "grip_torque_err_rms_mNm"):
        assert getattr(m, key) == pytest.approx(0.2 * R_TIP * 1e3, rel=1e-12)
    assert m.tension_err_mean_N == pytest.approx(0.2 * R_TIP / R_P, rel=1e-12) == m.tension_err_max_N


def test_grip_figures_on_a_hand_computed_case_and_absent_without_the_geometry():
    # force errors 0.1, −0.3, 0.2 N: |Δτ| = 1, 3, 2 mN·m; RMS √((1 + 9 + 4)/3) ≥ the mean 2
    F, z = np.array([10.1, 9.7, 10.2]), np.zeros(3)
    m = episode_metrics(F, z, z, F_ref=10.0, survived=True, r_tip=R_TIP, r_p=R_P)
    assert m.grip_torque_err_mean_mNm == pytest.approx(2.0)
    assert m.grip_torque_err_max_mNm == pytest.approx(3.0)
    assert m.grip_torque_err_rms_mNm == pytest.approx(np.sqrt(14 / 3)) and m.grip_torque_err_rms_mNm >= 2.0
    assert m.tension_err_mean_N == pytest.approx(0.2 * 6.25) and m.tension_err_max_N == pytest.approx(0.3 * 6.25)
    old = episode_metrics(F, z, z, F_ref=10.0, survived=True)  # no geometry: the record as before
    assert old.grip_torque_err_mean_mNm is None and not any(k.startswith(("grip", "tension")) for k in old.to_dict())
    with pytest.raises(ValueError, match="r_tip and r_p"):
        episode_metrics(F, z, z, 10.0, True, r_tip=0.0, r_p=R_P)


def test_the_table_keys_are_the_metrics_grip_fields():
    from grasp_twin.analysis.tables import GRIP_KEYS
    from grasp_twin.model.task.metrics import GRIP_FIELDS, EpisodeMetrics

    assert GRIP_KEYS == GRIP_FIELDS and set(GRIP_FIELDS) <= set(EpisodeMetrics.__dataclass_fields__)


def test_the_mean_tension_on_the_jaw_is_f_g_r_tip_over_r_p_with_friction_nodes():
    # the metrics' tension is F_g·r_tip/r_p: exact by the jaw's force row, the distal tensions T_d with nodes
    from grasp_twin.model import GraspParams
    from grasp_twin.model.names import OUTPUT
    from grasp_twin.model.realism.plant import Plant
    from grasp_twin.model.symbolic.dynamics import ModelOptions
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    p = GraspParams()
    plant = Plant(p, ModelOptions(tendon_slack=True, tendon_friction=True))
    model = plant.model()
    x = equilibrium(p, theta_g=0.1, options=plant.options).x.copy()
    x[model.index("q_1")] += 1e-5  # nodes off rest: T_d1 ≠ T_d2 ≠ T_p
    y = np.asarray(model.outputs(x), dtype=float).ravel()
    T_d = np.asarray(model.tensions(x), dtype=float).ravel()[2:]
    assert model.tension_names[2:] == ("T_d1", "T_d2") and abs(T_d[0] - T_d[1]) > 1e-3
    np.testing.assert_allclose(y[[OUTPUT["F_s1"], OUTPUT["F_s2"]]], T_d, rtol=1e-12)
    assert T_d.mean() == pytest.approx(y[OUTPUT["F_g"]] * p.r_tip / p.r_p, rel=1e-12)
