"""
The legs' operator interface, one implementation for the CAN driver and the mock robot.

``/legs/enable`` (std_srvs/SetBool), ``/legs/stop`` and ``/legs/recover`` (std_srvs/Trigger)
answer and log the same way on the robot and on the mock, so that nothing above the driver
can tell them apart. The stop-rule parameters (:data:`STOP_RULE_PARAMS`, rows for each
node's parameter table with the defaults of
:class:`~bitnaza_drivers.legs.leg_safety.SafetyConfig`) and the command intake
(:func:`create_command_subscriptions`) are shared the same way.

A node composes its table from its own rows and these::

    TABLE = ParameterTable({'mine': MyConfig(), **STOP_RULE_SOURCES},
                           [*MY_ROWS, *STOP_RULE_PARAMS])
    params.declare_table(TABLE)
    params.add_check(check_stop_rules)
    supervisor.config = TABLE.build(values)[SAFETY]
"""
import math
import time
from typing import Callable, Dict, Mapping, Optional, Tuple

from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from bitnaza_drivers.legs.force_tare import (default_output_path, ForceTare, OFFSETS_PARAMETER,
                                             TareConfig, write_offsets)
from bitnaza_drivers.legs.leg_safety import SafetyConfig, SafetyInputError
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.in_process import create_joint_state_subscription
from bitnaza_msgs_py.messages import ContractError, parse_cylinder_command
from bitnaza_msgs_py.parameter_table import Param
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.robot import (CYLINDER_TOP_SPEED_M_PER_S, FORCE_SENSOR_RANGE_N,
                                   STROKE_M)

RECOVER_MESSAGE = 'faults reset; legs stay disabled until /legs/enable'
# Hard limits no parameter may exceed: the cylinders' top speed, timeouts of a few hundred ms.
MAX_TIMEOUT_S = 0.5
READ_ONLY = 'read-only after start-up'
COMMAND_LOG_PERIOD_S = 1.0
SAFETY = 'safety'

# The stop-rule parameters, the same on leg_can_driver and mock_hardware: rows of each
# node's parameter table (:mod:`bitnaza_msgs_py.parameter_table`), defaults from
# :class:`SafetyConfig` (source ``STOP_RULE_SOURCES``). The limits that could loosen the
# safety (timeouts, velocity, quick-stop delay, force plausibility) are read-only after
# start-up and bounded by hard limits; the descriptor says so (``ros2 param describe``).
_FORCE_LOW_N, _FORCE_HIGH_N = FORCE_SENSOR_RANGE_N
STOP_RULE_SOURCES: Mapping[str, object] = {SAFETY: SafetyConfig()}
STOP_RULE_PARAMS: Tuple[Param, ...] = (
    Param('command_timeout_s', f'a command older than this stops all legs ({READ_ONLY}; '
          f'hard limit {MAX_TIMEOUT_S} s)', 's', 0.001, MAX_TIMEOUT_S,
          field='safety.command_timeout_s', read_only=True),
    Param('force_timeout_s', f'a force sensor silent this long is invalid ({READ_ONLY}; '
          f'hard limit {MAX_TIMEOUT_S} s)', 's', 0.001, MAX_TIMEOUT_S,
          field='safety.force_timeout_s', read_only=True),
    Param('stroke_min_m', 'soft lower stroke limit (live; bounded by the stroke)', 'm',
          STROKE_M[0], STROKE_M[1], field='safety.stroke_min_m'),
    Param('stroke_max_m', 'soft upper stroke limit (live; bounded by the stroke)', 'm',
          STROKE_M[0], STROKE_M[1], field='safety.stroke_max_m'),
    Param('max_velocity_m_per_s', f'rod velocity clamp ({READ_ONLY}; hard limit: the top '
          f'speed of the cylinders {CYLINDER_TOP_SPEED_M_PER_S} m/s)', 'm/s', 0.0,
          CYLINDER_TOP_SPEED_M_PER_S, open_low=True, field='safety.max_velocity_m_per_s',
          read_only=True),
    Param('quick_stop_delay_s', f'zero target this long, then quick stop ({READ_ONLY}; hard '
          f'limit {MAX_TIMEOUT_S} s)', 's', 0.0, MAX_TIMEOUT_S,
          field='safety.quick_stop_delay_s', read_only=True),
    Param('force_min_n', f'a force below this is invalid and stops the legs ({READ_ONLY}; '
          f'may only narrow the rated range of the sensors)', 'N', _FORCE_LOW_N,
          _FORCE_HIGH_N, field='safety.force_min_n', read_only=True),
    Param('force_max_n', f'a force above this is invalid and stops the legs ({READ_ONLY}; '
          f'may only narrow the rated range of the sensors)', 'N', _FORCE_LOW_N,
          _FORCE_HIGH_N, field='safety.force_max_n', read_only=True),
    Param('force_stuck_noise_n', f'a force that moves by no more than this for '
          f'force_stuck_time_s is stuck (invalid) ({READ_ONLY})', 'N', 0.0, 100.0,
          field='safety.force_stuck_noise_n', read_only=True),
    Param('force_stuck_time_s', f'time without movement beyond force_stuck_noise_n that '
          f'makes a sensor stuck ({READ_ONLY}; hard limit 5 s)', 's', 0.05, 5.0,
          field='safety.force_stuck_time_s', read_only=True),
    # Read by the command intake (create_command_subscriptions), not by the supervisor.
    Param('command_stamp_tolerance_s', f'a command stamped further than this in the future '
          f'or in the past is rejected and counted ({READ_ONLY}; hard limit '
          f'{MAX_TIMEOUT_S} s)', 's', 0.001, MAX_TIMEOUT_S, default=0.1, read_only=True),
)
SAFETY_KEYS = tuple(p.name for p in STOP_RULE_PARAMS if p.field is not None)


# The force-sensor tare (/legs/tare), the same on both faces: rows for each node's table,
# defaults from TareConfig (source TARE_SOURCES). The offsets are live: the tare sets them
# through the node's own parameters, checked like any change.
TARE = 'tare'
TARE_SOURCES: Mapping[str, object] = {TARE: TareConfig()}
TARE_PARAMS: Tuple[Param, ...] = (
    Param(OFFSETS_PARAMETER, "each leg's force-sensor zero, subtracted before /legs/force is "
          'published (set by /legs/tare; the stop rules judge the raw value)', 'N',
          field='tare.offsets_n', length=contract.LEG_COUNT),
    Param('tare.samples', '/legs/tare averages this many samples per sensor (the last ones '
          'before the request, the legs disabled)', '', 10, 10_000, field='tare.samples'),
    Param('tare.max_spread_n', "/legs/tare is refused when a sensor's samples spread (max - "
          'min) more than this (robot moving, sensor noisy)', 'N', 0.0, 1000.0,
          open_low=True, field='tare.max_spread_n'),
    Param('tare.output_path', '/legs/tare writes the offsets to this parameter file (loads '
          'with --params-file; empty: $ROS_HOME/leg_force_offsets.yaml)',
          field='tare.output_path'),
)


def check_tare(values: Mapping[str, object]) -> Optional[str]:
    """Return why the offsets are implausible (a ParameterSet check), or None."""
    low, high = FORCE_SENSOR_RANGE_N
    offsets = [float(v) for v in values[OFFSETS_PARAMETER]]
    if not all(low <= v <= high for v in offsets):
        return (f"{OFFSETS_PARAMETER} must lie within the sensors' rated range "
                f'[{low:g}, {high:g}] N, got {offsets}')
    return None


def create_tare_service(node: Node, tare: ForceTare,
                        enabled: Optional[Callable[[], bool]] = None) -> None:
    """
    Create ``/legs/tare`` (std_srvs/Trigger) on ``node``; it never waits for samples.

    The node feeds ``tare`` every cycle and applies ``tare.config`` from its parameters;
    ``enabled()`` says whether the legs are enabled at the request (None: as at the last
    cycle). An
    accepted tare sets ``force_offset_n`` through the node's parameters (checked like any
    change), then writes the parameter file; if either fails, the old offsets stay and the
    answer says why. Refusals are logged as warnings, new offsets at info.
    """
    def refuse(response: Trigger.Response, text: str) -> Trigger.Response:
        response.success, response.message = False, text
        node.get_logger().warning(f'/legs/tare: {text}')
        return response

    def on_tare(request: Trigger.Request, response: Trigger.Response):
        result = tare.request(enabled() if enabled is not None else None)
        if not result.accepted:
            return refuse(response, result.message)
        old = list(tare.offsets_n)
        outcome = node.set_parameters([Parameter(OFFSETS_PARAMETER,
                                                 value=list(result.offsets_n))])[0]
        if not outcome.successful:
            return refuse(response, f'tare not applied: {outcome.reason}')
        path = tare.config.output_path or default_output_path()
        try:
            path = write_offsets(path, node.get_fully_qualified_name(), result.offsets_n)
        except OSError as exc:
            node.set_parameters([Parameter(OFFSETS_PARAMETER, value=old)])
            return refuse(response, f'tare not applied: cannot write {path}: {exc}')
        response.success = True
        response.message = f'{result.message}; written to {path}'
        node.get_logger().info(f'/legs/tare: {response.message}')
        return response

    node.create_service(Trigger, contract.LEGS_TARE.name, on_tare)


def tare_diagnostics(tare: ForceTare) -> Dict[str, str]:
    """Return the tare's key-values for a node's overall DiagnosticStatus."""
    last = tare.last_result
    return {OFFSETS_PARAMETER: ', '.join(f'{v:.3f}' for v in tare.offsets_n),
            'tare': last.message if last is not None else 'not requested'}


def check_stop_rules(values: Mapping[str, object]) -> Optional[str]:
    """Return why the stop-rule values are inconsistent (a ParameterSet check), or None."""
    if values['force_min_n'] >= values['force_max_n']:
        return 'force_min_n must be < force_max_n'
    if values['stroke_min_m'] >= values['stroke_max_m']:
        return 'stroke_min_m must be < stroke_max_m'
    return None


def create_leg_services(node: Node, enable: Callable[[bool, float], Tuple[bool, str]],
                        quick_stop: Callable[[float], None],
                        recover: Callable[[float], None]) -> None:
    """
    Create the three services on ``node``.

    :param enable: ``enable(on, now_s) -> (accepted, message)``
    :param quick_stop: ``quick_stop(now_s)``: stop every cylinder now
    :param recover: ``recover(now_s)``: reset faults; the legs stay disabled
    """
    def on_enable(request: SetBool.Request, response: SetBool.Response):
        ok, message = enable(bool(request.data), time.monotonic())
        response.success, response.message = ok, message
        node.get_logger().info(f'/legs/enable {request.data}: {message}')
        return response

    def on_stop(request: Trigger.Request, response: Trigger.Response):
        quick_stop(time.monotonic())
        response.success, response.message = True, 'quick stop'
        node.get_logger().warning('/legs/stop: quick stop of every cylinder')
        return response

    def on_recover(request: Trigger.Request, response: Trigger.Response):
        recover(time.monotonic())
        response.success, response.message = True, RECOVER_MESSAGE
        return response

    node.create_service(SetBool, contract.LEGS_ENABLE.name, on_enable)
    node.create_service(Trigger, contract.LEGS_STOP.name, on_stop)
    node.create_service(Trigger, contract.LEGS_RECOVER.name, on_recover)


class CommandIntake:
    """
    Per-leg counters and throttled logging of rejected cylinder commands.

    :attr:`rejected` counts refusals per leg and rule ('contract', 'stamp_future',
    'stamp_old', 'input'); each leg logs at most once per ``COMMAND_LOG_PERIOD_S`` with the
    number of refusals since its last line (rclpy's throttle keys on the call site, so one
    noisy leg would hide the others).
    """

    def __init__(self, node: Node) -> None:
        """Create the counters of ``node``'s six legs."""
        self._node = node
        self.rejected: Dict[int, Dict[str, int]] = {leg: {} for leg in contract.LEG_NUMBERS}
        self._logged_s: Dict[int, float] = {}
        self._unlogged: Dict[int, int] = {}

    def reject(self, leg: int, rule: str, text: str, now_s: float) -> None:
        """Count one refusal of ``leg``'s command and log it (throttled per leg)."""
        counts = self.rejected.setdefault(leg, {})
        counts[rule] = counts.get(rule, 0) + 1
        self._unlogged[leg] = self._unlogged.get(leg, 0) + 1
        if now_s - self._logged_s.get(leg, -math.inf) >= COMMAND_LOG_PERIOD_S:
            count = self._unlogged.pop(leg)
            self._logged_s[leg] = now_s
            more = f' ({count} rejected since the last report)' if count > 1 else ''
            self._node.get_logger().warning(f'leg_{leg}: command rejected ({rule}): '
                                            f'{text}{more}')

    def total(self) -> int:
        """Return the number of refused commands of all legs."""
        return sum(sum(c.values()) for c in self.rejected.values())


def _stamp_s(msg: JointState) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def create_command_subscriptions(node: Node, command: Callable[[int, float, float], None],
                                 on_rejected: Callable[[], None],
                                 stamp_tolerance_s: Optional[Callable[[], float]] = None
                                 ) -> CommandIntake:
    """
    Subscribe ``/leg_<i>/cylinder_command`` of the six legs on ``node``.

    :param command: ``command(leg, velocity_m_per_s, now_s)``, the supervisor's intake
    :param on_rejected: called for each message refused (wrong name, NaN, out of range, stamp
        too far in the future or the past); the refusal is counted per leg and rule in the
        returned :class:`CommandIntake` and logged per leg (throttled)
    :param stamp_tolerance_s: returns the stamp tolerance [s] (None: the node's
        ``command_stamp_tolerance_s`` parameter if declared, else no stamp check); a command
        whose stamp differs from the node's clock by more than this is rejected
    :returns: the intake's counters
    """
    intake = CommandIntake(node)
    if stamp_tolerance_s is None and node.has_parameter('command_stamp_tolerance_s'):
        def stamp_tolerance_s() -> float:
            return float(node.get_parameter('command_stamp_tolerance_s').value)

    def on_command(leg: int, msg: JointState) -> None:
        now_s = time.monotonic()
        try:
            velocity = parse_cylinder_command(msg, leg)
            if stamp_tolerance_s is not None:
                tolerance = stamp_tolerance_s()
                ahead_s = _stamp_s(msg) - node.get_clock().now().nanoseconds * 1e-9
                if ahead_s > tolerance:
                    on_rejected()
                    intake.reject(leg, 'stamp_future', f'stamp {ahead_s:.3f} s in the future '
                                  f'(> command_stamp_tolerance_s = {tolerance} s)', now_s)
                    return
                if -ahead_s > tolerance:
                    on_rejected()
                    intake.reject(leg, 'stamp_old', f'stamp {-ahead_s:.3f} s old '
                                  f'(> command_stamp_tolerance_s = {tolerance} s)', now_s)
                    return
            command(leg, velocity, now_s)
        except ContractError as exc:
            on_rejected()
            intake.reject(leg, 'contract', str(exc), now_s)
        except SafetyInputError as exc:
            on_rejected()
            intake.reject(leg, 'input', str(exc), now_s)

    def on_undecodable(leg: int, exc: Exception) -> None:
        on_rejected()
        intake.reject(leg, 'contract', str(exc), time.monotonic())

    # In their wire form: no message object per command (bitnaza_msgs_py.in_process).
    for leg in contract.LEG_NUMBERS:
        create_joint_state_subscription(node, contract.cylinder_command_topic(leg),
                                        lambda msg, leg=leg: on_command(leg, msg),
                                        qos_for(contract.CYLINDER_COMMAND),
                                        lambda exc, leg=leg: on_undecodable(leg, exc))
    return intake
