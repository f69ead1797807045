"""
ROS 2 node ``impedance_controller``: the paper's impedance baseline for one leg.

Run one per leg, like the funnel controller::

    ros2 run bitnaza_posture impedance_controller --ros-args -r __ns:=/leg_3 -p leg:=3
        --params-file config/impedance_controller.yaml   (one command line)

Inputs (absolute topics): /legs/force (measured force), /legs/force_desired (the planner's
F*, when ``force_reference`` is ``planner``), /legs/foot_trajectory (preset rod extension),
/legs/cylinder_state (rod extension). Output: the relative ``cylinder_command``
(-> /leg_3/cylinder_command), one per force sample, stamped with that sample's stamp. A
stale input gives a zero velocity and an ERROR diagnostic (waiting for an input's first
sample: zero velocity and a WARN); a timer keeps sending zero velocity while the force stream
itself is silent. Every time is the node clock's (``use_sim_time`` works).

Input rules (zero velocity, counted, named on /diagnostics): this leg's force NaN
(``force_invalid``) or outside the load cell's rated range (``force_range``); a force sample
stamped more than ``stamp_tolerance_s`` ahead of the node clock (``stamp_future``) or older
than ``watchdog_timeout_s`` (``stamp_old``); a non-finite intermediate (``numeric_fault``).
Desired forces outside [``force_desired_min_n``, ``force_desired_max_n``] or with such stamps,
and rod or preset positions outside the stroke (with a margin), are rejected and counted; the
last valid value is kept (and goes stale).
"""
import enum
import math
import sys
from typing import Dict, Optional, Tuple

from rclpy.node import Node
from sensor_msgs.msg import JointState

from bitnaza_msgs_py import contract, messages, robot
from bitnaza_msgs_py.in_process import create_linked_publisher
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.impedance import (ImpedanceConfig, ImpedanceLegController,
                                       PARAMETER_LIMITS)
from bitnaza_posture.leg_inputs import (clamp_velocity, desired_range_reason,
                                        force_sample_fault, InputLimits, limit_rows,
                                        LOG_THROTTLE_S, stamp_fault)

# Rod and preset positions further than this outside the stroke are implausible.
STROKE_MARGIN_M = 0.05
PRESET_VELOCITY_LIMIT_M_PER_S = 1.0
INPUT_RULES = ('force_invalid', 'force_range', 'stamp_future', 'stamp_old', 'numeric_fault',
               'desired_range', 'desired_stamp', 'position_range')


class ForceReference(str, enum.Enum):
    """Where the force reference comes from."""

    PLANNER = 'planner'       # /legs/force_desired
    STATIC = 'static'         # m*g/6


class StopKind(str, enum.Enum):
    """Why the rod is held at zero velocity (the diagnostics key ``stop_rule``)."""

    WAITING = 'waiting'
    STALE = 'stale'
    SILENT = 'silent'
    FORCE_INVALID = 'force_invalid'
    FORCE_RANGE = 'force_range'
    STAMP_FUTURE = 'stamp_future'
    STAMP_OLD = 'stamp_old'
    NUMERIC_FAULT = 'numeric_fault'
    INPUT_INVALID = 'input_invalid'


def _impedance_row(name: str, attribute: str, description: str, unit: str) -> Param:
    low, high, open_low = PARAMETER_LIMITS[attribute]
    return Param(name, description, unit, low, high, open_low=open_low,
                 field=f'impedance.{attribute}')


# The node's parameters: the filter's from ImpedanceConfig, the input limits from
# leg_inputs.InputLimits, and the node's own.
TABLE = ParameterTable({'impedance': ImpedanceConfig(), 'limits': InputLimits()}, [
    Param('leg', 'leg number (1..6) this controller drives', '', 1, contract.LEG_COUNT,
          default=1, read_only=True),
    _impedance_row('impedance.m', 'm', 'virtual mass m (the filter maps N to the output unit)',
                   'N s^2/output unit'),
    _impedance_row('impedance.c', 'c', 'virtual damping c', 'N s/output unit'),
    _impedance_row('impedance.k', 'k', 'virtual stiffness k', 'N/output unit'),
    _impedance_row('output_unit_m', 'output_unit_m', 'unit of the filter output (0.001: mm)',
                   'm'),
    _impedance_row('position_gain_per_s', 'position_gain_per_s', 'rod position-loop gain '
                   'k_pos', '1/s'),
    *limit_rows('limits', max_velocity_field='impedance.max_velocity_m_per_s'),
    Param('force_reference', 'force reference: planner (/legs/force_desired) or static '
          '(m*g/6)', default=ForceReference.PLANNER.value,
          choices=tuple(r.value for r in ForceReference)),
])


class ImpedanceControllerNode(Node):
    """Impedance control with a preset foot trajectory for one leg."""

    def __init__(self, **kwargs):
        super().__init__('impedance_controller', **kwargs)
        self._controller = ImpedanceLegController(ImpedanceConfig())
        self._limits = InputLimits()
        self._reference = ForceReference.PLANNER
        self._last: Dict[str, Optional[float]] = {'force': None, 'force_desired': None,
                                                  'foot_trajectory': None,
                                                  'cylinder_state': None}
        self._force_desired_n = math.nan
        self._preset = (math.nan, 0.0)
        self._rod_position_m = math.nan
        self._last_sample_s: Optional[float] = None
        self._fault: Optional[str] = 'waiting for inputs'
        self._fault_rule: Optional[StopKind] = StopKind.WAITING
        self.rejected: Dict[str, int] = {rule: 0 for rule in INPUT_RULES}
        self.command_count = 0
        self.params = ParameterSet(self, on_change=self._apply)
        self.leg = self.params.declare_table(TABLE)['leg']
        self._name = contract.leg_name(self.leg)
        self._cmd_pub = create_linked_publisher(self, JointState,
                                                contract.CYLINDER_COMMAND_RELATIVE,
                                                qos_for(contract.CYLINDER_COMMAND))
        self._diagnostics = DiagnosticsPublisher(self)
        self.create_subscription(JointState, contract.LEGS_FORCE.name, self._on_force,
                                 qos_for(contract.LEGS_FORCE))
        self.create_subscription(JointState, contract.LEGS_FORCE_DESIRED.name,
                                 self._on_force_desired, qos_for(contract.LEGS_FORCE_DESIRED))
        self.create_subscription(JointState, contract.LEGS_FOOT_TRAJECTORY.name,
                                 self._on_foot_trajectory,
                                 qos_for(contract.LEGS_FOOT_TRAJECTORY))
        self.create_subscription(JointState, contract.LEGS_CYLINDER_STATE.name,
                                 self._on_cylinder_state, qos_for(contract.LEGS_CYLINDER_STATE))
        self.params.add_check(self._cross_check)
        self.params.finish()
        self.create_timer(0.05, self._on_watchdog)
        self.create_timer(1.0, self._publish_diagnostics)

    # -- public state --------------------------------------------------------------------
    @property
    def controller(self) -> ImpedanceLegController:
        """Return the core ImpedanceLegController (for tests and tools)."""
        return self._controller

    @property
    def limits(self) -> InputLimits:
        """Return the input limits in use (the velocity limit is the controller's)."""
        return self._limits

    @property
    def stop_kind(self) -> Optional[StopKind]:
        """Return the rule that holds the rod at zero velocity (None: running)."""
        return self._fault_rule

    @property
    def stop_reason(self) -> Optional[str]:
        """Return why the rod is held at zero velocity (None: running)."""
        return self._fault

    @property
    def force_desired_n(self) -> float:
        """Return the last accepted desired force of this leg [N] (NaN before the first)."""
        return self._force_desired_n

    @property
    def rod_position_m(self) -> float:
        """Return the last accepted rod position of this leg [m] (NaN before the first)."""
        return self._rod_position_m

    # -- parameters ----------------------------------------------------------------------
    def _cross_check(self, values: Dict[str, object]) -> Optional[str]:
        """Return why a would-be parameter set is rejected (None: accepted); never raises."""
        try:
            reasons = TABLE.build(values)['impedance'].validate()
        except (TypeError, ValueError, ArithmeticError) as exc:
            return f'invalid impedance parameters: {exc}'
        if reasons:
            return '; '.join(reasons)
        return desired_range_reason(values)

    def _apply(self, values: Dict[str, object]) -> None:
        built = TABLE.build(values)
        self._controller.configure(built['impedance'])
        self._limits = built['limits']
        self._reference = ForceReference(values['force_reference'])

    # -- helpers -------------------------------------------------------------------------
    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _own(self, msg: JointState, field: str, topic: str) -> Optional[float]:
        try:
            (value,) = messages.joint_values(msg, field, names=[self._name])
        except messages.ContractError as exc:
            self.get_logger().warning(f'ignoring {topic} sample: {exc}',
                                      throttle_duration_sec=LOG_THROTTLE_S)
            return None
        return value

    def _stale_input(self, now: float) -> Optional[Tuple[StopKind, str]]:
        needed = ['foot_trajectory', 'cylinder_state']
        if self._reference is ForceReference.PLANNER:
            needed.append('force_desired')
        timeout = self._limits.watchdog_timeout_s
        for key in needed:
            t = self._last[key]
            if t is None:
                return StopKind.WAITING, f'waiting for the first /legs/{key} sample'
            if now - t > timeout:
                return StopKind.STALE, f'/legs/{key} stale ({now - t:.3f} s > {timeout} s)'
        return None

    def _send(self, stamp, velocity_m_per_s: float) -> None:
        velocity = clamp_velocity(velocity_m_per_s,
                                  self._controller.config.max_velocity_m_per_s)
        self._cmd_pub.publish(messages.build_cylinder_command(stamp, self.leg, velocity))
        self.command_count += 1

    def _set_fault(self, rule: Optional[StopKind], fault: Optional[str] = None) -> None:
        """Set (or with None clear) the reason the rod is stopped; log and publish changes."""
        if rule is not None and rule.value in self.rejected:
            self.rejected[rule.value] += 1
        changed = rule != self._fault_rule
        self._fault = fault if rule else None
        self._fault_rule = rule
        if changed:
            if rule is StopKind.WAITING:
                self.get_logger().info(f'{self._name}: zero velocity: {fault}')
            elif rule is not None:
                self.get_logger().error(f'{self._name}: stopping the rod ({rule.value}): '
                                        f'{fault}', throttle_duration_sec=LOG_THROTTLE_S)
            self._publish_diagnostics()

    def _reject(self, rule: str, text: str) -> None:
        self.rejected[rule] += 1
        self.get_logger().warning(f'{self._name}: input rejected ({rule}): {text}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _waiting_for_clock(self, now: float) -> bool:
        return now == 0.0 and self.get_clock().ros_time_is_active

    def _position_plausible(self, value: float, what: str) -> bool:
        low, high = self._controller.config.stroke_m
        if low - STROKE_MARGIN_M <= value <= high + STROKE_MARGIN_M:
            return True
        self._reject('position_range', f'{what} {value!r} m outside the stroke '
                     f'[{low}, {high}] m')
        return False

    # -- callbacks -----------------------------------------------------------------------
    def _on_force_desired(self, msg: JointState) -> None:
        value = self._own(msg, 'effort', contract.LEGS_FORCE_DESIRED.name)
        if value is None or not math.isfinite(value):
            return
        limits = self._limits
        low, high = limits.force_desired_min_n, limits.force_desired_max_n
        if not low <= value <= high:
            self._reject('desired_range', f'desired force {value:.6g} N outside the planner '
                         f'limits [{low:g}, {high:g}] N')
            return
        now = self._now_s()
        if self._waiting_for_clock(now):
            return          # no time to judge the stamp by yet; the planner sends again
        fault = stamp_fault(messages.seconds_from_time(msg.header.stamp), now,
                            limits.stamp_tolerance_s, limits.desired_stamp_max_age_s,
                            'desired_stamp_max_age_s')
        if fault is not None:
            self._reject('desired_stamp', f'desired force {fault[1]}')
            return
        self._force_desired_n = value
        self._last['force_desired'] = now

    def _on_foot_trajectory(self, msg: JointState) -> None:
        position = self._own(msg, 'position', contract.LEGS_FOOT_TRAJECTORY.name)
        if position is None or not math.isfinite(position) \
                or not self._position_plausible(position, 'preset position'):
            return
        velocity = 0.0
        if len(msg.velocity):
            rate = self._own(msg, 'velocity', contract.LEGS_FOOT_TRAJECTORY.name)
            velocity = rate if rate is not None and math.isfinite(rate) else 0.0
            velocity = max(-PRESET_VELOCITY_LIMIT_M_PER_S,
                           min(PRESET_VELOCITY_LIMIT_M_PER_S, velocity))
        self._preset = (position, velocity)
        self._last['foot_trajectory'] = self._now_s()

    def _on_cylinder_state(self, msg: JointState) -> None:
        value = self._own(msg, 'position', contract.LEGS_CYLINDER_STATE.name)
        if value is not None and math.isfinite(value) \
                and self._position_plausible(value, 'rod position'):
            self._rod_position_m = value
            self._last['cylinder_state'] = self._now_s()

    def _force_fault(self, force: float, stamp_s: float,
                     now: float) -> Optional[Tuple[StopKind, str]]:
        bad_sample = force_sample_fault(force, self._name)
        if bad_sample is not None:
            return StopKind(bad_sample[0]), bad_sample[1]
        if self._waiting_for_clock(now):
            return StopKind.WAITING, 'use_sim_time: waiting for the first /clock'
        fault = stamp_fault(stamp_s, now, self._limits.stamp_tolerance_s,
                            self._limits.watchdog_timeout_s)
        if fault is not None:
            return StopKind(fault[0].value), f'force sample {fault[1]}'
        return None

    def _on_force(self, msg: JointState) -> None:
        force = self._own(msg, 'effort', contract.LEGS_FORCE.name)
        if force is None:
            return
        now = self._now_s()
        self._last['force'] = now
        sample_s = messages.seconds_from_time(msg.header.stamp)
        dt = 0.0 if self._last_sample_s is None else sample_s - self._last_sample_s
        if not 0.0 <= dt <= self._limits.watchdog_timeout_s:
            dt = 0.0            # a stamp jump or a gap: do not integrate across it
        fault = self._force_fault(force, sample_s, now)
        if fault is None:
            self._last_sample_s = sample_s
            fault = self._stale_input(now)
        if fault:
            self._set_fault(*fault)
            # A bad stamp is not copied into the stop: a receiver checking stamps keeps it.
            bad_stamp = fault[0] in (StopKind.STAMP_FUTURE, StopKind.STAMP_OLD)
            self._send(self.get_clock().now().to_msg() if bad_stamp else msg.header.stamp, 0.0)
            return
        reference = (self._force_desired_n if self._reference is ForceReference.PLANNER
                     else robot.STATIC_LEG_FORCE_N)
        out = self._controller.step(dt, force, reference, self._preset[0], self._preset[1],
                                    self._rod_position_m)
        if out.numeric_fault:
            self._set_fault(StopKind.NUMERIC_FAULT,
                            'non-finite intermediate in the impedance filter')
        elif not out.valid:
            self._set_fault(StopKind.INPUT_INVALID, 'non-finite controller input')
        else:
            self._set_fault(None)
        self._send(msg.header.stamp, out.velocity_m_per_s)

    def _on_watchdog(self) -> None:
        t = self._last['force']
        now = self._now_s()
        if t is None:
            self._set_fault(StopKind.WAITING, 'waiting for the first /legs/force sample')
            self._send(self.get_clock().now().to_msg(), 0.0)
        elif now - t > self._limits.watchdog_timeout_s:
            self._set_fault(StopKind.SILENT, f'/legs/force stale ({now - t:.3f} s)')
            self._send(self.get_clock().now().to_msg(), 0.0)

    def _publish_diagnostics(self) -> None:
        rule = self._fault_rule
        waiting = rule is StopKind.WAITING
        level = messages.diagnostic_level(fault=rule is not None and not waiting,
                                          degraded=waiting)
        if rule is None:
            message = 'impedance control running'
        elif waiting:
            message = f'zero velocity: {self._fault}'
        else:
            message = f'stopped ({rule.value}): {self._fault}'
        values = {'leg': self.leg, 'force_reference': self._reference.value,
                  'displacement_m': f'{self._controller.displacement_m():.6f}',
                  'commands': self.command_count,
                  'stop_rule': rule.value if rule is not None else ''}
        values.update({f'rejected.{name}': n for name, n in self.rejected.items()})
        self._diagnostics.publish([messages.build_diagnostic_status(
            f'{self.get_name()}: {self._name}', level, message, values,
            hardware_id=self._name)])


def main(args=None) -> int:
    """Run the impedance controller of one leg."""
    return run_node(ImpedanceControllerNode, args=args, executor_kind='auto')


if __name__ == '__main__':
    sys.exit(main())
