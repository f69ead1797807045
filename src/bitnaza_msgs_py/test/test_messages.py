"""Message helpers: build, parse, reject."""
import math

import pytest

from bitnaza_msgs_py import contract, messages
from bitnaza_msgs_py.messages import ContractError


def test_leg_forces_round_trip_and_order():
    msg = messages.build_leg_forces(12.25, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert msg.header.stamp.sec == 12 and msg.header.stamp.nanosec == 250_000_000
    msg.name = list(reversed(msg.name))       # order on the wire does not matter
    msg.effort = list(reversed(msg.effort))
    assert messages.parse_leg_forces(msg) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)


@pytest.mark.parametrize('mutate,reason', [
    (lambda m: m.effort.pop(), 'values for'),
    (lambda m: m.name.__setitem__(0, 'leg_2'), 'twice'),
    (lambda m: m.name.__setitem__(0, 'wheel_1'), 'missing'),
])
def test_leg_forces_bad_messages_rejected(mutate, reason):
    msg = messages.build_leg_forces(1.0, [700.0] * 6)
    msg.effort = list(msg.effort)
    msg.name = list(msg.name)
    mutate(msg)
    with pytest.raises(ContractError, match=reason):
        messages.parse_leg_forces(msg)


def test_cylinder_command_refuses_nan():
    with pytest.raises(ContractError):
        messages.build_cylinder_command(1.0, 2, float('nan'))
    msg = messages.build_cylinder_command(1.0, 2, 0.01)
    assert list(msg.name) == ['leg_2']
    assert messages.parse_cylinder_command(msg, 2) == pytest.approx(0.01)
    with pytest.raises(ContractError):
        messages.parse_cylinder_command(msg, 3)
    msg.velocity = [math.inf]
    with pytest.raises(ContractError):
        messages.parse_cylinder_command(msg, 2)


def test_funnel_state_round_trip():
    values = {name: float(i) for i, name in enumerate(contract.FUNNEL_STATE_NAMES)}
    msg = messages.build_funnel_state(values)
    assert msg.layout.dim[0].label.split(',') == list(contract.FUNNEL_STATE_NAMES)
    assert messages.parse_funnel_state(msg) == values
    with pytest.raises(ContractError):
        messages.build_funnel_state({'error_n': 1.0})


def test_imu_round_trip_and_absent_fields():
    msg = messages.build_imu_from_rpy(3.0, 0.02, -0.01, 1.0, (0.1, 0.2, 0.3), (0.0, 0.0, 9.81))
    sample = messages.parse_imu(msg)
    assert sample.roll_rad == pytest.approx(0.02)
    assert sample.pitch_rad == pytest.approx(-0.01)
    assert sample.angular_velocity_rad_per_s == pytest.approx((0.1, 0.2, 0.3))
    assert sample.orientation_valid
    assert msg.header.frame_id == 'imu_link'
    absent = messages.build_imu(3.0, None, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))
    assert absent.orientation_covariance[0] == -1.0
    assert not messages.parse_imu(absent).orientation_valid
    msg.angular_velocity.x = float('nan')
    with pytest.raises(ContractError):
        messages.parse_imu(msg)


def test_time_conversion():
    assert messages.seconds_from_time(messages.time_from_seconds(5.999999999)) == \
        pytest.approx(5.999999999)
    with pytest.raises(ContractError):
        messages.time_from_seconds(float('nan'))


def test_the_one_diagnostics_level_rule():
    from diagnostic_msgs.msg import DiagnosticStatus

    from bitnaza_msgs_py.messages import build_diagnostic_status, diagnostic_level, Level
    assert diagnostic_level(fault=True, degraded=False) is Level.ERROR
    assert diagnostic_level(fault=True, degraded=True) is Level.ERROR
    assert diagnostic_level(fault=False, degraded=True) is Level.WARN
    assert diagnostic_level(fault=False) is Level.OK
    assert Level.ERROR == 'ERROR'
    assert build_diagnostic_status('x', Level.WARN, 'm').level == DiagnosticStatus.WARN
    assert build_diagnostic_status('x', 'ERROR', 'm').level == DiagnosticStatus.ERROR
