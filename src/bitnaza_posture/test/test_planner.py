"""Posture planner core: Jacobian, allocation, law, rate limit (no ROS)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bitnaza_msgs_py import robot
from bitnaza_posture.planner import (allocate_forces, BodyModel, force_jacobian,
                                     generalised_to_body_wrench, PlannerConfig,
                                     PosturePlanner, vertical_acceleration_m_per_s2)

GEOMETRY = robot.LegGeometry()
J = force_jacobian(GEOMETRY.body_points_m, GEOMETRY.wheel_points_m)
SHARE = robot.STATIC_LEG_FORCE_N
LEFT = [0, 4, 5]     # leg_1, leg_5, leg_6 (y > 0)
RIGHT = [1, 2, 3]    # leg_2, leg_3, leg_4 (y < 0)
FRONT = [0, 1]       # leg_1, leg_2 (x > 0)
REAR = [3, 4]        # leg_4, leg_5 (x < 0)


def _level_planner(**changes):
    planner = PosturePlanner(PlannerConfig(**changes))
    planner.update_imu(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return planner


def _tilted_geometry():
    """Stewart-like legs: wheels displaced tangentially so J has full rank."""
    body = robot.hexagon_points(0.8, -0.35)
    wheel = body.copy()
    for i, angle in enumerate(robot.LEG_ANGLES_RAD):
        sign = 1.0 if i % 2 == 0 else -1.0
        wheel[i] += [-0.2 * sign * math.sin(angle), 0.2 * sign * math.cos(angle), -0.5]
    return body, wheel


def test_jacobian_column_of_leg_1_by_hand():
    p1 = np.array([0.8 * math.cos(math.radians(30)), 0.4, -0.35])
    b1 = np.array([p1[0], 0.4, -0.35 - 0.35 - 0.08])
    np.testing.assert_allclose(GEOMETRY.body_points_m[0], p1, atol=1e-12)
    np.testing.assert_allclose(GEOMETRY.wheel_points_m[0], b1, atol=1e-12)
    # s_1 points from the wheel up to the body; r_1 x s_1 = (y_1, -x_1, 0) for s_1 = z.
    np.testing.assert_allclose(J[:, 0], [0, 0, 1, 0.4, -p1[0], 0], atol=1e-12)
    for i in range(6):
        s = J[:3, i]
        assert np.linalg.norm(s) == pytest.approx(1.0)
        np.testing.assert_allclose(J[3:, i], np.cross(GEOMETRY.body_points_m[i], s),
                                   atol=1e-12)


def test_jacobian_uses_attachment_relative_to_cog_not_minus_p_cross_b():
    # Shift the origin away from the COG: r_i x s_i changes, -P_i x B_i gives the same
    # only when the origin is the COG (erratum 11) - J must use the given (COG) frame.
    body, wheel = _tilted_geometry()
    jac = force_jacobian(body, wheel)
    for i in range(6):
        s = (body[i] - wheel[i]) / np.linalg.norm(body[i] - wheel[i])
        np.testing.assert_allclose(jac[3:, i], np.cross(body[i], s), atol=1e-12)
    assert np.linalg.matrix_rank(jac) == 6


def test_vertical_legs_rank_3_and_reachable_wrench_reproduced():
    assert np.linalg.matrix_rank(J) == 3
    np.testing.assert_allclose(J[[0, 1, 5], :], 0.0, atol=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(20):
        forces = rng.uniform(400.0, 1000.0, 6)
        wrench = J @ forces
        result = allocate_forces(wrench, J, 100.0, 3000.0, SHARE)
        assert result.reachable, result.residual
        np.testing.assert_allclose(J @ result.forces_n, wrench, atol=1e-3)
        assert not result.saturated.any()


def test_unreachable_wrench_reports_residual():
    wrench = np.array([50.0, 0.0, 6 * SHARE, 0.0, 0.0, 0.0])   # x force: no authority
    result = allocate_forces(wrench, J, 100.0, 3000.0, SHARE)
    assert result.residual[0] == pytest.approx(-50.0)
    assert not result.reachable
    np.testing.assert_allclose(result.forces_n, SHARE, atol=1e-3)
    # A roll moment beyond the limits: all forces on their bounds, a residual left.
    result = allocate_forces([0, 0, 6 * SHARE, 5000.0, 0, 0], J, 100.0, 3000.0, SHARE)
    assert result.saturated.any() and result.residual_norm > 100.0
    assert result.forces_n.min() >= 100.0 and result.forces_n.max() <= 3000.0


def test_general_geometry_full_rank_allocation():
    body, wheel = _tilted_geometry()
    jac = force_jacobian(body, wheel)
    rng = np.random.default_rng(2)
    for _ in range(10):
        wrench = jac @ rng.uniform(500.0, 900.0, 6)
        result = allocate_forces(wrench, jac, 100.0, 3000.0, SHARE)
        np.testing.assert_allclose(jac @ result.forces_n, wrench, atol=1e-2)


@settings(max_examples=150, deadline=None)
@given(fz=st.floats(-2000.0, 20000.0), mx=st.floats(-5000.0, 5000.0),
       my=st.floats(-5000.0, 5000.0), f_min=st.floats(10.0, 500.0),
       span=st.floats(300.0, 4000.0))
def test_forces_always_within_limits(fz, mx, my, f_min, span):
    f_max = f_min + span
    result = allocate_forces([0, 0, fz, mx, my, 0], J, f_min, f_max, SHARE)
    assert np.all(result.forces_n >= f_min - 1e-9)
    assert np.all(result.forces_n <= f_max + 1e-9)
    assert np.all(np.isfinite(result.residual))
    # Never worse than the static share clipped into the box (a feasible point).
    start = np.clip(np.full(6, SHARE), f_min, f_max)
    start_cost = np.linalg.norm(J @ start - [0, 0, fz, mx, my, 0])
    assert result.residual_norm <= start_cost + 1e-6


def test_allocation_rejects_bad_bounds():
    with pytest.raises(ValueError):
        allocate_forces(np.zeros(6), J, 0.0, 100.0, SHARE)    # a wheel cannot pull
    with pytest.raises(ValueError):
        allocate_forces(np.zeros(6), J, 200.0, 100.0, SHARE)


def test_body_model_box():
    model = BodyModel.box()
    inertia = robot.box_inertia_kg_m2()
    q, qd = [0.0, 0.1, -0.05], [0.0, 0.3, -0.2]
    m = model.mass_matrix(q)
    assert m[0, 0] == 436.0 and m[1, 1] == pytest.approx(inertia[0, 0])
    assert m[1, 1] == pytest.approx(436.0 * (1.6 ** 2 + 1.2 ** 2) / 12.0)
    # M' - 2C skew-symmetric (passivity of the Christoffel form).
    dm = (model.mass_matrix([0, 0.1 + 1e-6 * 0.3, 0]) - model.mass_matrix([0, 0.1, 0])) / 1e-6
    skew = dm - 2.0 * model.coriolis_matrix(q, qd)
    np.testing.assert_allclose(skew, -skew.T, atol=1e-3)
    np.testing.assert_allclose(model.gravity_vector(q), [436.0 * 9.81, 0, 0])


def test_static_balance_at_level():
    planner = _level_planner()
    np.testing.assert_allclose(planner.target_forces(0.0), SHARE, atol=1e-3)
    np.testing.assert_allclose(planner.desired_forces(0.0), SHARE, atol=1e-3)
    assert SHARE == pytest.approx(712.86, abs=0.01)


def test_restoring_moment_for_roll_and_pitch():
    planner = _level_planner()
    planner.update_imu(0.05, math.radians(2.0), 0.0, 0.0, 0.0)
    f = planner.target_forces(0.05)
    # Positive roll lifts the left side (y > 0): push the right side harder.
    assert f[RIGHT].sum() > f[LEFT].sum() + 10.0
    assert (J @ f)[3] < 0.0
    assert f.sum() == pytest.approx(436.0 * 9.81 / math.cos(math.radians(2.0)), rel=1e-6)
    planner.update_imu(0.1, 0.0, math.radians(2.0), 0.0, 0.0)
    f = planner.target_forces(0.1)
    # Positive pitch lowers the front (x > 0): push the front legs harder.
    assert f[FRONT].sum() > f[REAR].sum() + 10.0
    assert (J @ f)[4] < 0.0
    # The gyro rate alone gives a damping moment against it.
    planner.update_imu(0.15, 0.0, 0.0, 0.2, 0.0)
    assert (J @ planner.target_forces(0.15))[3] == pytest.approx(
        -robot.box_inertia_kg_m2()[0, 0] * planner.config.kd_roll * 0.2, rel=1e-3)


def test_reference_posture_is_regulated():
    planner = _level_planner()
    planner.set_reference(math.radians(1.0), 0.0)
    assert (J @ planner.target_forces(0.0))[3] > 0.0     # roll toward +1 deg
    planner.update_imu(0.05, math.radians(1.0), 0.0, 0.0, 0.0)
    np.testing.assert_allclose(planner.target_forces(0.05), SHARE / math.cos(
        math.radians(1.0)), atol=1e-2)
    with pytest.raises(ValueError):
        planner.set_reference(math.nan, 0.0)


def test_paper_law_has_no_restoring_moment_and_drifts():
    planner = _level_planner(law='paper')
    planner.update_imu(0.05, math.radians(3.0), math.radians(-2.0), 0.0, 0.0)
    wrench = J @ planner.target_forces(0.05)
    assert abs(wrench[3]) < 1e-2 and abs(wrench[4]) < 1e-2   # offset: no moment
    # The virtual-model law does restore it.
    planner.update_config(law='virtual_model')
    assert (J @ planner.target_forces(0.05))[3] < -50.0
    # Simulated drift: perfect force tracking, roll dynamics I phi'' = Mx.
    for law, expect_decay in (('paper', False), ('virtual_model', True)):
        planner = _level_planner(law=law)
        phi, rate, dt = math.radians(2.0), 0.0, 0.002
        for k in range(int(5.0 / dt)):
            planner.update_imu(k * dt, phi, 0.0, rate, 0.0)
            moment = (J @ planner.target_forces(k * dt))[3]
            rate += moment / robot.box_inertia_kg_m2()[0, 0] * dt
            phi += rate * dt
        if expect_decay:
            assert abs(phi) < math.radians(0.05)
        else:
            assert phi == pytest.approx(math.radians(2.0), rel=1e-3)


# The rate-limit and filter tests use soft gains (omega_n = 4 rad/s) so that their steps stay
# inside the force limits; they test the smoothing, not the gains.
SOFT_GAINS = dict(kp_roll=16.0, kd_roll=7.2, kp_pitch=16.0, kd_pitch=7.2)


def test_rate_limit_bounds_the_change_per_call():
    planner = _level_planner(**SOFT_GAINS)
    last = planner.desired_forces(0.05)
    planner.update_imu(0.05, math.radians(5.0), math.radians(5.0), 0.0, 0.0)
    assert np.abs(planner.target_forces(0.05) - last).max() > 100.0    # a big step
    dt = 0.004
    for k in range(1, 200):
        f = planner.desired_forces(0.05 + k * dt)
        assert np.abs(f - last).max() <= 2000.0 * dt + 1e-9
        assert planner.status(0.05 + k * dt).rate_limited or k > 10
        last = f
        if k % 12 == 0:
            planner.update_imu(0.05 + k * dt, math.radians(5.0), math.radians(5.0), 0, 0)
    np.testing.assert_allclose(last, planner.target_forces(0.05 + 199 * dt), atol=1e-6)
    # A time that goes backwards changes nothing.
    np.testing.assert_allclose(planner.desired_forces(0.0), last)


def test_first_order_filter_smooths():
    planner = _level_planner(filter_time_constant_s=0.1, **SOFT_GAINS)
    planner.desired_forces(0.0)
    planner.update_imu(0.0, math.radians(2.0), 0.0, 0.0, 0.0)
    target = planner.target_forces(0.0)
    f = planner.desired_forces(0.1)
    step = target - SHARE
    np.testing.assert_allclose(f - SHARE, step * (1.0 - math.exp(-1.0)), atol=1e-6)


def test_stale_imu_holds_static_share():
    planner = _level_planner(imu_timeout_s=0.2)
    planner.update_imu(0.0, math.radians(3.0), 0.0, 0.0, 0.0)
    assert planner.imu_fresh(0.1)
    for k in range(100):
        f = planner.desired_forces(k * 0.01)
    assert not planner.imu_fresh(0.99) and not planner.status(0.99).imu_fresh
    np.testing.assert_allclose(f, SHARE, atol=1e-9)
    # No IMU ever: static share.
    fresh = PosturePlanner()
    np.testing.assert_allclose(fresh.desired_forces(5.0), SHARE)
    assert not fresh.status(5.0).imu_received


def test_bad_imu_sample_rejected_and_previous_kept():
    planner = _level_planner()
    with pytest.raises(ValueError):
        planner.update_imu(0.1, math.nan, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(planner.target_forces(0.1), SHARE, atol=1e-3)


def test_heave_damping_and_vertical_acceleration():
    assert vertical_acceleration_m_per_s2(0.0, 0.0, [0, 0, 9.81]) == pytest.approx(0.0)
    roll = 0.1
    at_rest = [0.0, 9.81 * math.sin(roll), 9.81 * math.cos(roll)]   # gravity seen tilted
    assert vertical_acceleration_m_per_s2(roll, 0.0, at_rest) == pytest.approx(0.0, abs=1e-9)
    planner = _level_planner()
    for k in range(1, 5):                       # body accelerating upward
        planner.update_imu(0.05 * k, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert planner.target_forces(0.2).sum() < 6 * SHARE - 50.0
    wrench = generalised_to_body_wrench([100.0, 1.0, 2.0], 0.0, math.pi / 3)
    np.testing.assert_allclose(wrench, [0, 0, 200.0, 1.0, 2.0, 0])


def test_config_validation():
    with pytest.raises(ValueError):
        PosturePlanner(PlannerConfig(law='magic'))
    with pytest.raises(ValueError):
        PosturePlanner(PlannerConfig(force_min_n=800.0))        # above the static share


def test_rod_centering_raises_the_body_when_rods_are_retracted():
    planner = _level_planner()
    cfg = planner.config
    planner.update_rods(0.0, [cfg.working_extension_m - 0.04] * 6, [0.0] * 6)
    planner.update_imu(0.05, 0.0, 0.0, 0.0, 0.0)
    more = planner.target_forces(0.05).sum()
    assert more == pytest.approx(436.0 * (9.81 + cfg.rod_centering_gain_per_s2 * 0.04),
                                 rel=1e-6)
    # extending rods (the body rising) are damped
    planner.update_rods(0.06, [cfg.working_extension_m] * 6, [0.05] * 6)
    planner.update_imu(0.1, 0.0, 0.0, 0.0, 0.0)
    assert planner.target_forces(0.1).sum() == pytest.approx(
        436.0 * (9.81 - cfg.rod_centering_damping_per_s * 0.05), rel=1e-6)
    with pytest.raises(ValueError):
        planner.update_rods(0.2, [float('nan')] * 6, [0.0] * 6)


# -- guards (issue 7) ----------------------------------------------------------------------
def test_imu_fault_holds_the_static_share_until_cleared():
    planner = _level_planner()
    planner.update_imu(0.0, math.radians(3.0), 0.0, 0.0, 0.0, 0.0)
    assert planner.target_forces(0.01)[RIGHT].sum() > planner.target_forces(0.01)[LEFT].sum()
    planner.set_imu_fault('gravity_mismatch: test')
    assert np.allclose(planner.target_forces(0.01), SHARE)
    assert planner.status(0.01).imu_fault == 'gravity_mismatch: test'
    planner.set_imu_fault(None)
    assert not np.allclose(planner.target_forces(0.01), SHARE)


def test_non_finite_intermediate_never_raises_and_never_reaches_the_output(monkeypatch):
    planner = _level_planner()
    out = planner.desired_forces(0.0)
    monkeypatch.setattr(planner, 'generalised_force', lambda: np.array([math.nan, 0.0, 0.0]))
    planner.update_imu(0.01, 0.01, 0.0, 0.0, 0.0, 0.0)          # must not raise
    planner.set_reference(0.02, 0.0)                            # must not raise
    assert planner.numeric_faults == 2
    forces = planner.desired_forces(0.02)
    assert np.all(np.isfinite(forces)) and np.all(forces >= 100.0)
    assert np.allclose(forces, out, atol=2000.0 * 0.02 + 1e-9)
    assert planner.status(0.02).numeric_faults == 2


@pytest.mark.parametrize('changes', [dict(kp_roll=math.nan), dict(force_max_n=math.inf),
                                     dict(mass_kg=math.nan), dict(imu_timeout_s=math.nan),
                                     dict(filter_time_constant_s=math.nan)])
def test_non_finite_settings_are_rejected(changes):
    with pytest.raises(ValueError, match=list(changes)[0]):
        PlannerConfig(**changes).validate()


@settings(max_examples=150, deadline=None)
@given(kp=st.floats(0.0, 2500.0), kd=st.floats(0.0, 200.0), f_max=st.floats(713.0, 10000.0),
       rate=st.floats(1.0, 1e5), tc=st.floats(0.0, 5.0),
       samples=st.lists(st.tuples(st.floats(0.0, 10.0), st.floats(-1.5, 1.5),
                                  st.floats(-1.5, 1.5), st.floats(-8.0, 8.0),
                                  st.floats(-8.0, 8.0), st.floats(-200.0, 200.0)),
                        min_size=1, max_size=15))
def test_any_valid_config_gives_finite_forces_within_the_limits(kp, kd, f_max, rate, tc,
                                                                samples):
    config = PlannerConfig(kp_roll=kp, kd_roll=kd, kp_pitch=kp, kd_pitch=kd,
                           force_max_n=f_max, force_rate_limit_n_per_s=rate,
                           filter_time_constant_s=tc)
    config.validate()
    planner = PosturePlanner(config)
    for t, roll, pitch, rr, pr, az in sorted(samples):
        planner.update_imu(t, roll, pitch, rr, pr, az)
        forces = planner.desired_forces(t)
        assert np.all(np.isfinite(forces))
        assert np.all(forces >= config.force_min_n) and np.all(forces <= f_max)
