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
import math
import sys
from typing import Dict, Optional, Tuple

from rclpy.node import Node
from sensor_msgs.msg import JointState

from bitnaza_msgs_py import contract, messages, robot
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.impedance import (ImpedanceConfig, ImpedanceLegController,
                                       PARAMETER_LIMITS)

REFERENCES = ('planner', 'static')
# Hard limits of the safety parameters (the same as the funnel controller's).
WATCHDOG_TIMEOUT_RANGE_S = (0.005, 0.5)
STAMP_TOLERANCE_RANGE_S = (0.001, 0.5)
# Rod and preset positions further than this outside the stroke are implausible.
STROKE_MARGIN_M = 0.05
PRESET_VELOCITY_LIMIT_M_PER_S = 1.0
WAITING_RULES = ('waiting',)
INPUT_RULES = ('force_invalid', 'force_range', 'stamp_future', 'stamp_old', 'numeric_fault',
               'desired_range', 'desired_stamp', 'position_range')


class ImpedanceControllerNode(Node):
    """Impedance control with a preset foot trajectory for one leg."""

    def __init__(self, **kwargs):
        super().__init__('impedance_controller', **kwargs)
        self._controller: Optional[ImpedanceLegController] = None
        self._last: Dict[str, Optional[float]] = {'force': None, 'force_desired': None,
                                                  'foot_trajectory': None,
                                                  'cylinder_state': None}
        self._force_desired_n = math.nan
        self._preset = (math.nan, 0.0)
        self._rod_position_m = math.nan
        self._last_sample_s: Optional[float] = None
        self._fault: Optional[str] = 'waiting for inputs'
        self._fault_rule: Optional[str] = 'waiting'
        self._last_level = ''
        self.rejected: Dict[str, int] = {rule: 0 for rule in INPUT_RULES}
        self.command_count = 0
        self.params = ParameterSet(self, on_change=self._apply)
        p = self.params
        self.leg = p.declare_int('leg', 1, 'leg number (1..6) this controller drives', 1,
                                 contract.LEG_COUNT, read_only=True)
        self._name = contract.leg_name(self.leg)
        lim = PARAMETER_LIMITS
        p.declare_float('impedance.m', 114.0, 'virtual mass m (the filter maps N to the '
                        'output unit)', 'N s^2/output unit', *lim['m'][:2])
        p.declare_float('impedance.c', 62.5, 'virtual damping c', 'N s/output unit',
                        *lim['c'][:2])
        p.declare_float('impedance.k', 109.0, 'virtual stiffness k', 'N/output unit',
                        *lim['k'][:2])
        p.declare_float('output_unit_m', 0.001, 'unit of the filter output (0.001: mm)', 'm',
                        *lim['output_unit_m'][:2])
        p.declare_float('position_gain_per_s', 10.0, 'rod position-loop gain k_pos', '1/s',
                        *lim['position_gain_per_s'][:2])
        p.declare_float('max_velocity_m_per_s', 0.28, 'largest rod speed command (safety '
                        'limit: at most the cylinders top speed)', 'm/s',
                        *lim['max_velocity_m_per_s'][:2], open_low=True)
        p.declare_float('watchdog_timeout_s', 0.1, 'input age beyond which the rod stops '
                        f'(safety limit: hard maximum {WATCHDOG_TIMEOUT_RANGE_S[1]} s)', 's',
                        *WATCHDOG_TIMEOUT_RANGE_S)
        p.declare_float('stamp_tolerance_s', 0.05, 'largest amount a force or desired-force '
                        'stamp may lie ahead of the node clock (safety limit: hard maximum '
                        f'{STAMP_TOLERANCE_RANGE_S[1]} s)', 's', *STAMP_TOLERANCE_RANGE_S)
        p.declare_float('desired_stamp_max_age_s', 0.25, 'largest age of a desired-force stamp '
                        '(the force sample it answers plus the planner latency; safety limit: '
                        f'hard maximum {WATCHDOG_TIMEOUT_RANGE_S[1]} s)', 's',
                        *WATCHDOG_TIMEOUT_RANGE_S)
        sensor_low, sensor_high = robot.FORCE_SENSOR_RANGE_N
        p.declare_float('force_desired_min_n', 100.0, 'lowest accepted desired force '
                        '(planner force_min_n)', 'N', sensor_low, sensor_high)
        p.declare_float('force_desired_max_n', 3000.0, 'highest accepted desired force '
                        '(planner force_max_n)', 'N', sensor_low, sensor_high)
        p.declare_string('force_reference', 'planner', 'force reference: planner '
                         '(/legs/force_desired) or static (m*g/6)', choices=list(REFERENCES))
        self._cmd_pub = self.create_publisher(JointState, contract.CYLINDER_COMMAND_RELATIVE,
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
        p.add_check(self._cross_check)
        p.finish()
        self.create_timer(0.05, self._on_watchdog)
        self.create_timer(1.0, self._publish_diagnostics)

    # -- parameters ----------------------------------------------------------------------
    @staticmethod
    def _config(values: Dict[str, object]) -> ImpedanceConfig:
        return ImpedanceConfig(m=values['impedance.m'], c=values['impedance.c'],
                               k=values['impedance.k'], output_unit_m=values['output_unit_m'],
                               position_gain_per_s=values['position_gain_per_s'],
                               max_velocity_m_per_s=values['max_velocity_m_per_s'])

    def _cross_check(self, values: Dict[str, object]) -> Optional[str]:
        """Return why a would-be parameter set is rejected (None: accepted); never raises."""
        try:
            reasons = self._config(values).validate()
        except (TypeError, ValueError, ArithmeticError) as exc:
            return f'invalid impedance parameters: {exc}'
        if reasons:
            return '; '.join(reasons)
        if not values['force_desired_min_n'] < values['force_desired_max_n']:
            return (f'force_desired_min_n = {values["force_desired_min_n"]} must be < '
                    f'force_desired_max_n = {values["force_desired_max_n"]}')
        return None

    def _apply(self, values: Dict[str, object]) -> None:
        config = self._config(values)
        if self._controller is None:
            self._controller = ImpedanceLegController(config)
        else:
            self._controller.configure(config)

    # -- helpers -------------------------------------------------------------------------
    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _own(self, msg: JointState, field: str, topic: str) -> Optional[float]:
        try:
            (value,) = messages.joint_values(msg, field, names=[self._name])
        except messages.ContractError as exc:
            self.get_logger().warning(f'ignoring {topic} sample: {exc}',
                                      throttle_duration_sec=1.0)
            return None
        return value

    def _stale_input(self, now: float) -> Optional[Tuple[str, str]]:
        needed = ['foot_trajectory', 'cylinder_state']
        if self.params.values['force_reference'] == 'planner':
            needed.append('force_desired')
        timeout = self.params.values['watchdog_timeout_s']
        for key in needed:
            t = self._last[key]
            if t is None:
                return 'waiting', f'waiting for the first /legs/{key} sample'
            if now - t > timeout:
                return 'stale', f'/legs/{key} stale ({now - t:.3f} s > {timeout} s)'
        return None

    def _send(self, stamp, velocity_m_per_s: float) -> None:
        limit = min(self.params.values['max_velocity_m_per_s'],
                    robot.CYLINDER_TOP_SPEED_M_PER_S)
        if not math.isfinite(velocity_m_per_s):
            velocity_m_per_s = 0.0
        velocity_m_per_s = max(-limit, min(limit, velocity_m_per_s))
        self._cmd_pub.publish(messages.build_cylinder_command(stamp, self.leg,
                                                              velocity_m_per_s))
        self.command_count += 1

    def _set_fault(self, rule: Optional[str], fault: Optional[str] = None) -> None:
        """Set (or with None clear) the reason the rod is stopped; log and publish changes."""
        if rule in self.rejected:
            self.rejected[rule] += 1
        changed = rule != self._fault_rule
        self._fault = fault if rule else None
        self._fault_rule = rule
        if changed:
            if rule in WAITING_RULES:
                self.get_logger().info(f'{self._name}: zero velocity: {fault}')
            elif rule:
                self.get_logger().error(f'{self._name}: stopping the rod ({rule}): {fault}',
                                        throttle_duration_sec=1.0)
            self._publish_diagnostics()

    def _reject(self, rule: str, text: str) -> None:
        self.rejected[rule] += 1
        self.get_logger().warning(f'{self._name}: input rejected ({rule}): {text}',
                                  throttle_duration_sec=1.0)

    def _stamp_rule(self, stamp, now: float,
                    max_age_key: str = 'watchdog_timeout_s') -> Optional[Tuple[str, str]]:
        if now == 0.0 and self.get_clock().ros_time_is_active:
            return 'waiting', 'use_sim_time: waiting for the first /clock'
        ahead = messages.seconds_from_time(stamp) - now
        tolerance = self.params.values['stamp_tolerance_s']
        timeout = self.params.values[max_age_key]
        if ahead > tolerance:
            return 'stamp_future', f'stamp {ahead:.3f} s in the future (> {tolerance} s)'
        if -ahead > timeout:
            return 'stamp_old', f'stamp {-ahead:.3f} s old (> {timeout} s)'
        return None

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
        low, high = (self.params.values['force_desired_min_n'],
                     self.params.values['force_desired_max_n'])
        if not low <= value <= high:
            self._reject('desired_range', f'desired force {value:.6g} N outside the planner '
                         f'limits [{low:g}, {high:g}] N')
            return
        now = self._now_s()
        rule = self._stamp_rule(msg.header.stamp, now, 'desired_stamp_max_age_s')
        if rule is not None and rule[0] == 'waiting':
            return          # no time to judge the stamp by yet; the planner sends again
        if rule is not None:
            self._reject('desired_stamp', f'desired force {rule[1]}')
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

    def _on_force(self, msg: JointState) -> None:
        force = self._own(msg, 'effort', contract.LEGS_FORCE.name)
        if force is None:
            return
        now = self._now_s()
        self._last['force'] = now
        sample_s = messages.seconds_from_time(msg.header.stamp)
        dt = 0.0 if self._last_sample_s is None else sample_s - self._last_sample_s
        if not 0.0 <= dt <= self.params.values['watchdog_timeout_s']:
            dt = 0.0            # a stamp jump or a gap: do not integrate across it
        sensor_low, sensor_high = robot.FORCE_SENSOR_RANGE_N
        fault = None
        if not math.isfinite(force):
            fault = 'force_invalid', f'{self._name} force sensor invalid ({force!r})'
        elif not sensor_low <= force <= sensor_high:
            fault = 'force_range', (f'{self._name} force {force:.6g} N outside the sensor '
                                    f'rated range [{sensor_low:g}, {sensor_high:g}] N')
        else:
            stamp_rule = self._stamp_rule(msg.header.stamp, now)
            if stamp_rule is not None:
                fault = stamp_rule[0], f'force sample {stamp_rule[1]}'
            else:
                self._last_sample_s = sample_s
                fault = self._stale_input(now)
        if fault:
            self._set_fault(*fault)
            # A bad stamp is not copied into the stop: a receiver checking stamps keeps it.
            bad_stamp = fault[0] in ('stamp_future', 'stamp_old')
            self._send(self.get_clock().now().to_msg() if bad_stamp else msg.header.stamp, 0.0)
            return
        reference = (self._force_desired_n if self.params.values['force_reference'] == 'planner'
                     else robot.STATIC_LEG_FORCE_N)
        out = self._controller.step(dt, force, reference, self._preset[0], self._preset[1],
                                    self._rod_position_m)
        if out.numeric_fault:
            self._set_fault('numeric_fault', 'non-finite intermediate in the impedance filter')
        elif not out.valid:
            self._set_fault('input_invalid', 'non-finite controller input')
        else:
            self._set_fault(None)
        self._send(msg.header.stamp, out.velocity_m_per_s)

    def _on_watchdog(self) -> None:
        t = self._last['force']
        now = self._now_s()
        if t is None:
            self._set_fault('waiting', 'waiting for the first /legs/force sample')
            self._send(self.get_clock().now().to_msg(), 0.0)
        elif now - t > self.params.values['watchdog_timeout_s']:
            self._set_fault('silent', f'/legs/force stale ({now - t:.3f} s)')
            self._send(self.get_clock().now().to_msg(), 0.0)

    def _publish_diagnostics(self) -> None:
        if not self._fault_rule:
            level, message = 'OK', 'impedance control running'
        elif self._fault_rule in WAITING_RULES:
            level, message = 'WARN', f'zero velocity: {self._fault}'
        else:
            level, message = 'ERROR', f'stopped ({self._fault_rule}): {self._fault}'
        self._last_level = level
        values = {'leg': self.leg, 'force_reference': self.params.values['force_reference'],
                  'displacement_m': f'{self._controller.displacement_m():.6f}',
                  'commands': self.command_count, 'stop_rule': self._fault_rule or ''}
        values.update({f'rejected.{rule}': n for rule, n in self.rejected.items()})
        self._diagnostics.publish([messages.build_diagnostic_status(
            f'{self.get_name()}: {self._name}', level, message, values,
            hardware_id=self._name)])


def main(args=None) -> int:
    """Run the impedance controller of one leg."""
    return run_node(ImpedanceControllerNode, args=args, executor_kind='auto')


if __name__ == '__main__':
    sys.exit(main())
