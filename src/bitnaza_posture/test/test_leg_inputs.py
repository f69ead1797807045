"""The input rules both leg controllers share: stamps, load-cell range, velocity clamp, limits."""
import math

import pytest

from bitnaza_msgs_py import robot
from bitnaza_msgs_py.parameter_table import ParameterTable
from bitnaza_posture.leg_inputs import (clamp_velocity, desired_range_reason,
                                        force_sample_fault, InputLimits, limit_rows,
                                        stamp_fault, StampFault, WATCHDOG_TIMEOUT_RANGE_S)
from bitnaza_posture.planner import PlannerConfig


def test_stamp_ahead_beyond_the_tolerance_or_older_than_the_age_is_refused():
    assert stamp_fault(10.04, 10.0, 0.05, 0.1) is None
    assert stamp_fault(9.91, 10.0, 0.05, 0.1) is None
    rule, text = stamp_fault(10.06, 10.0, 0.05, 0.1)
    assert rule is StampFault.FUTURE and rule.value == 'stamp_future'
    assert 'in the future' in text and 'stamp_tolerance_s = 0.05' in text
    rule, text = stamp_fault(9.8, 10.0, 0.05, 0.1, 'desired_stamp_max_age_s')
    assert rule is StampFault.OLD and text.startswith('0.200 s old')
    assert 'desired_stamp_max_age_s = 0.1' in text


def test_force_sample_outside_the_rated_range_or_not_finite_is_a_fault():
    low, high = robot.FORCE_SENSOR_RANGE_N
    assert force_sample_fault(high, 'leg_1') is None
    assert force_sample_fault(math.nan, 'leg_1')[0] == 'force_invalid'
    assert force_sample_fault(math.inf, 'leg_1')[0] == 'force_invalid'
    rule, text = force_sample_fault(high + 1.0, 'leg_2')
    assert rule == 'force_range' and 'leg_2' in text and 'rated range' in text
    assert force_sample_fault(low - 1.0, 'leg_2')[0] == 'force_range'


@pytest.mark.parametrize('command, limit, expected', [
    (0.1, 0.2, 0.1), (0.5, 0.2, 0.2), (-0.5, 0.2, -0.2), (math.nan, 0.2, 0.0),
    (math.inf, 0.2, 0.0), (5.0, 10.0, robot.CYLINDER_TOP_SPEED_M_PER_S),
    (-5.0, 10.0, -robot.CYLINDER_TOP_SPEED_M_PER_S),
])
def test_velocity_clamp_never_exceeds_the_limit_nor_the_top_speed(command, limit, expected):
    assert clamp_velocity(command, limit) == expected


def test_limits_default_to_the_planners_force_range_and_keep_the_hard_maxima():
    limits = InputLimits()
    config = PlannerConfig()
    assert (limits.force_desired_min_n, limits.force_desired_max_n) == (config.force_min_n,
                                                                        config.force_max_n)
    assert InputLimits(max_velocity_m_per_s=9.0).velocity_limit_m_per_s == \
        robot.CYLINDER_TOP_SPEED_M_PER_S
    assert InputLimits(watchdog_timeout_s=0.5).watchdog_period_s == 0.05
    assert InputLimits(watchdog_timeout_s=0.005).watchdog_period_s == 0.005
    table = ParameterTable({'limits': InputLimits()}, limit_rows())
    for name in ('watchdog_timeout_s', 'desired_stamp_max_age_s'):
        p = table.row(name).param
        assert (p.low, p.high) == WATCHDOG_TIMEOUT_RANGE_S and p.high == 0.5
    assert table.row('max_velocity_m_per_s').param.high == robot.CYLINDER_TOP_SPEED_M_PER_S
    assert table.build({'watchdog_timeout_s': 0.2})['limits'].watchdog_timeout_s == 0.2


def test_an_empty_desired_range_is_refused():
    assert desired_range_reason({'force_desired_min_n': 100.0,
                                 'force_desired_max_n': 3000.0}) is None
    reason = desired_range_reason({'force_desired_min_n': 3000.0,
                                   'force_desired_max_n': 3000.0})
    assert 'must be <' in reason
