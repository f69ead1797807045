"""IMU plausibility rules of the posture planner (ROS-free core)."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from bitnaza_msgs_py import robot
from bitnaza_posture.imu_check import (gravity_angle_rad, gravity_direction, ImuCheckConfig,
                                       ImuPlausibility)

G = robot.GRAVITY_M_PER_S2
LEVEL = (0.0, 0.0, G)


def _accel(roll, pitch):
    return tuple(G * v for v in gravity_direction(roll, pitch))


def test_gravity_direction_matches_the_accelerometer_at_rest():
    assert gravity_direction(0.0, 0.0) == (0.0, 0.0, 1.0)
    roll, pitch = math.radians(10.0), math.radians(-4.0)
    assert gravity_angle_rad(roll, pitch, _accel(roll, pitch)) == pytest.approx(0.0, abs=1e-7)
    assert gravity_angle_rad(math.radians(20.0), 0.0, LEVEL) == pytest.approx(
        math.radians(20.0))
    assert math.isnan(gravity_angle_rad(0.0, 0.0, (0.0, 0.0, 0.0)))


@pytest.mark.parametrize('accel, rates, rule', [
    ((0.0, 0.0, 1e6), (0.0, 0.0, 0.0), 'acceleration_range'),
    ((0.0, 0.0, 9.81), (0.0, 0.0, 0.0), None),
    ((-200.5, 0.0, 9.81), (0.0, 0.0, 0.0), 'acceleration_range'),
    ((0.0, 0.0, 9.81), (0.0, 8.0, 0.0), 'rate_range'),
    ((0.0, 0.0, 9.81), (0.0, 0.0, -math.inf), 'rate_range'),
    ((0.0, math.nan, 9.81), (0.0, 0.0, 0.0), 'acceleration_range'),
])
def test_values_outside_the_mti300_ranges_are_rejected(accel, rates, rule):
    check = ImuPlausibility()
    verdict = check.check(0.0, 0.0, rates, accel)
    assert verdict.accepted == (rule is None)
    assert verdict.rule == rule
    if rule:
        assert check.counts[rule] == 1 and 'MTi-300' in verdict.detail


def test_the_range_edges_are_the_robot_constants():
    edge = robot.IMU_ANGULAR_RATE_RANGE_RAD_PER_S
    assert ImuPlausibility().check(0.0, 0.0, (edge, 0.0, 0.0), None).accepted
    assert ImuPlausibility().check(0.0, 0.0, (edge * 1.001, 0.0, 0.0), None).rule == \
        'rate_range'
    assert ImuPlausibility().check(0.0, 0.0, (0.0, 0.0, 0.0),
                                   (robot.IMU_ACCELERATION_RANGE_M_PER_S2 * 1.001, 0.0,
                                    0.0)).rule == 'acceleration_range'


def test_single_sample_spike_is_rejected_and_a_real_change_accepted():
    check = ImuPlausibility()
    assert check.check(0.0, 0.0, (0.0, 0.0, 0.0), LEVEL).accepted
    spike = check.check(0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 150.0))   # in range, 1 sample
    assert not spike.accepted and spike.rule == 'spike' and 'acceleration' in spike.detail
    assert check.check(0.0, 0.0, (0.0, 0.0, 0.0), LEVEL).accepted       # back: spike dropped
    assert not check.check(0.4, 0.0, (0.0, 0.0, 0.0), None).accepted     # roll jump
    assert check.check(0.0, 0.0, (0.0, 0.0, 0.0), None).accepted
    # A step that persists: the first sample is held back, the confirming one accepted.
    assert not check.check(0.0, 0.0, (0.0, 5.0, 0.0), None).accepted
    assert check.check(0.0, 0.0, (0.0, 5.05, 0.0), None).accepted
    assert check.counts['spike'] == 3


def test_gravity_mismatch_when_quasi_static_sets_and_clears_the_fault():
    config = ImuCheckConfig(gravity_samples=5)
    check = ImuPlausibility(config)
    bias = math.radians(20.0)          # the issue: +20 deg roll bias, body level
    verdicts = [check.check(bias, 0.0, (0.0, 0.0, 0.0), LEVEL) for _ in range(6)]
    assert all(v.accepted for v in verdicts[:4])
    assert not verdicts[4].accepted and verdicts[4].rule == 'gravity_mismatch'
    assert verdicts[4].gravity_angle_rad == pytest.approx(bias)
    assert '20.0 deg' in verdicts[4].detail and check.gravity_fault
    # Moving (not quasi-static): the fault holds.
    moving = check.check(bias, 0.0, (0.5, 0.0, 0.0), LEVEL)
    assert not moving.accepted and math.isnan(moving.gravity_angle_rad)
    # Agreement for gravity_samples quasi-static samples clears it.
    verdicts = [check.check(bias, 0.0, (0.0, 0.0, 0.0), _accel(bias, 0.0)) for _ in range(6)]
    assert not verdicts[3].accepted and 'clears after 5' in verdicts[3].detail
    assert verdicts[4].accepted and not check.gravity_fault


def test_a_small_disagreement_or_a_dynamic_body_is_not_a_fault():
    check = ImuPlausibility()
    roll = math.radians(10.0)
    for _ in range(50):                 # 3 deg off: within the 5 deg default
        assert check.check(roll + math.radians(3.0), 0.0, (0.0, 0.0, 0.0),
                           _accel(roll, 0.0)).accepted
    check = ImuPlausibility()
    for _ in range(50):                 # accelerating (|a| != g): no comparison
        assert check.check(math.radians(20.0), 0.0, (0.0, 0.0, 0.0), (0.0, 2.0, 12.0)).accepted


def test_invalid_limits_are_rejected():
    with pytest.raises(ValueError, match='gravity_angle_max_rad'):
        ImuPlausibility(ImuCheckConfig(gravity_angle_max_rad=math.nan))
    with pytest.raises(ValueError, match='gravity_samples'):
        ImuCheckConfig(gravity_samples=0).validate()


@settings(max_examples=300, deadline=None)
@given(samples=st.lists(st.tuples(
    st.floats(-1.5, 1.5), st.floats(-1.5, 1.5),
    st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 3),
    st.one_of(st.none(), st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 3))),
    min_size=1, max_size=20))
def test_every_accepted_sample_is_in_range_and_the_check_never_raises(samples):
    check = ImuPlausibility()
    for roll, pitch, rates, accel in samples:
        verdict = check.check(roll, pitch, rates, accel)
        if verdict.accepted:
            assert all(abs(r) <= robot.IMU_ANGULAR_RATE_RANGE_RAD_PER_S for r in rates)
            if accel is not None:
                assert all(abs(a) <= robot.IMU_ACCELERATION_RANGE_M_PER_S2 for a in accel)
        else:
            assert verdict.rule in check.counts and verdict.detail


@pytest.mark.parametrize('course', ['parallel', 'rough'])
def test_no_false_rejection_over_the_mock_courses(course, monkeypatch):
    """The simulated MTi-300 over the courses (fast path) never trips a rule."""
    from bitnaza_posture.system import closed_loop
    check = ImuPlausibility()
    verdicts = []
    original = closed_loop.RobotSimulator.imu_sample

    def checked(sim):
        reading = original(sim)
        verdicts.append(check.check(reading.roll_rad, reading.pitch_rad,
                                    reading.angular_velocity_rad_per_s,
                                    reading.linear_acceleration_m_per_s2))
        return reading

    monkeypatch.setattr(closed_loop.RobotSimulator, 'imu_sample', checked)
    closed_loop.run_robot_fast(course=course, controller='funnel')
    assert len(verdicts) > 200
    assert [v for v in verdicts if not v.accepted] == []
    angles = [v.gravity_angle_rad for v in verdicts if math.isfinite(v.gravity_angle_rad)]
    assert angles and max(angles) < math.radians(1.0)      # quasi-static samples compared
