"""
The input rules both leg controllers share (funnel and impedance nodes; no ROS).

One home for the safety limits every leg controller applies to its inputs and its output:
the hard ranges of the watchdog and stamp parameters, their defaults (:class:`InputLimits`,
the accepted desired-force range taken from the planner's force limits), their parameter
rows, the stamp rule (a stamp too far ahead of the node clock or too old), the load cell's
rated range and the velocity clamp. A node keeps only what is its own (its stop kinds, its
counters, what it does with a verdict).
"""
import enum
import math
from dataclasses import dataclass
from typing import Any, List, Mapping, Optional, Tuple

from bitnaza_msgs_py import robot
from bitnaza_msgs_py.parameter_table import Param
from bitnaza_posture.planner import PlannerConfig

# Hard limits of the safety parameters: no live change can loosen them beyond these.
WATCHDOG_TIMEOUT_RANGE_S = (0.005, 0.5)
STAMP_TOLERANCE_RANGE_S = (0.001, 0.5)
LOG_THROTTLE_S = 1.0


@dataclass(frozen=True)
class InputLimits:
    """
    A leg controller's input and output limits (SI units).

    :param watchdog_timeout_s: largest age of a force sample and of the desired force
    :param stamp_tolerance_s: largest lead of a stamp over the node clock
    :param desired_stamp_max_age_s: largest age of a desired-force stamp (the force sample
        the planner answers plus its latency)
    :param force_desired_min_n: lowest accepted desired force (the planner's force_min_n)
    :param force_desired_max_n: highest accepted desired force (the planner's force_max_n)
    :param max_velocity_m_per_s: rod velocity command limit (at most the top speed)
    """

    watchdog_timeout_s: float = 0.1
    stamp_tolerance_s: float = 0.05
    desired_stamp_max_age_s: float = 0.25
    force_desired_min_n: float = PlannerConfig.force_min_n
    force_desired_max_n: float = PlannerConfig.force_max_n
    max_velocity_m_per_s: float = robot.CYLINDER_TOP_SPEED_M_PER_S

    @property
    def velocity_limit_m_per_s(self) -> float:
        """Return the command clamp: the parameter, never above the cylinders' top speed."""
        return min(self.max_velocity_m_per_s, robot.CYLINDER_TOP_SPEED_M_PER_S)

    @property
    def watchdog_period_s(self) -> float:
        """Return the period of the silence watchdog: half the timeout, 5 to 50 ms."""
        return max(0.005, min(0.05, self.watchdog_timeout_s / 2.0))


def limit_rows(source: str = 'limits',
               max_velocity_field: Optional[str] = None) -> List[Param]:
    """
    Return the parameter rows of :class:`InputLimits` (source ``source`` of the table).

    :param max_velocity_field: where ``max_velocity_m_per_s`` comes from when the node's core
        holds it (e.g. ``impedance.max_velocity_m_per_s``); default the limits' own
    """
    sensor_low, sensor_high = robot.FORCE_SENSOR_RANGE_N
    rows = [
        Param('watchdog_timeout_s', 'largest age of the force sample and of the desired '
              'force before the command is zeroed (safety limit: hard maximum '
              f'{WATCHDOG_TIMEOUT_RANGE_S[1]} s)', 's', *WATCHDOG_TIMEOUT_RANGE_S,
              field=f'{source}.watchdog_timeout_s'),
        Param('stamp_tolerance_s', 'largest amount a force or desired-force stamp may lie '
              'ahead of the node clock (safety limit: hard maximum '
              f'{STAMP_TOLERANCE_RANGE_S[1]} s)', 's', *STAMP_TOLERANCE_RANGE_S,
              field=f'{source}.stamp_tolerance_s'),
        Param('desired_stamp_max_age_s', 'largest age of a desired-force stamp (the planner '
              'stamps F* with the force sample it answers, so this is the age of that sample '
              'plus the planner latency; safety limit: hard maximum '
              f'{WATCHDOG_TIMEOUT_RANGE_S[1]} s)', 's', *WATCHDOG_TIMEOUT_RANGE_S,
              field=f'{source}.desired_stamp_max_age_s'),
    ]
    rows.append(Param('max_velocity_m_per_s', 'rod velocity command limit (safety limit: '
                      'at most the cylinders top speed)', 'm/s', 0.0,
                      robot.CYLINDER_TOP_SPEED_M_PER_S, open_low=True,
                      field=max_velocity_field or f'{source}.max_velocity_m_per_s'))
    rows += [
        Param('force_desired_min_n', 'lowest accepted desired force (planner force_min_n)',
              'N', sensor_low, sensor_high, field=f'{source}.force_desired_min_n'),
        Param('force_desired_max_n', 'highest accepted desired force (planner force_max_n)',
              'N', sensor_low, sensor_high, field=f'{source}.force_desired_max_n'),
    ]
    return rows


def desired_range_reason(values: Mapping[str, Any]) -> Optional[str]:
    """Return why the accepted desired-force range of ``values`` is empty (None: it is not)."""
    low, high = float(values['force_desired_min_n']), float(values['force_desired_max_n'])
    if not low < high:
        return f'force_desired_min_n = {low} must be < force_desired_max_n = {high}'
    return None


class StampFault(str, enum.Enum):
    """Why a stamp is not accepted."""

    FUTURE = 'stamp_future'
    OLD = 'stamp_old'


def stamp_fault(stamp_s: float, now_s: float, tolerance_s: float, max_age_s: float,
                max_age_name: str = 'watchdog_timeout_s') -> Optional[Tuple[StampFault, str]]:
    """
    Return why a stamp is refused at ``now_s`` and the text saying so (None: accepted).

    A stamp more than ``tolerance_s`` ahead of the node clock is ``stamp_future``; one older
    than ``max_age_s`` is ``stamp_old``.
    """
    ahead_s = stamp_s - now_s
    if ahead_s > tolerance_s:
        return StampFault.FUTURE, (f'stamped {ahead_s:.3f} s in the future '
                                   f'(> stamp_tolerance_s = {tolerance_s} s)')
    if -ahead_s > max_age_s:
        return StampFault.OLD, f'{-ahead_s:.3f} s old (> {max_age_name} = {max_age_s} s)'
    return None


def force_sample_fault(force_n: float, leg_name: str) -> Optional[Tuple[str, str]]:
    """Return ``('force_invalid' | 'force_range', text)`` for a bad force sample, else None."""
    if not math.isfinite(force_n):
        return 'force_invalid', f'force sensor of {leg_name} invalid ({force_n!r})'
    low, high = robot.FORCE_SENSOR_RANGE_N
    if not low <= force_n <= high:
        return 'force_range', (f'force {force_n:.6g} N of {leg_name} is outside the sensor '
                               f'rated range [{low:g}, {high:g}] N')
    return None


def clamp_velocity(velocity_m_per_s: float, limit_m_per_s: float) -> float:
    """Return the command to send: 0 for a non-finite value, else clamped to +-limit."""
    if not math.isfinite(velocity_m_per_s):
        return 0.0
    limit = min(limit_m_per_s, robot.CYLINDER_TOP_SPEED_M_PER_S)
    return max(-limit, min(limit, velocity_m_per_s))
