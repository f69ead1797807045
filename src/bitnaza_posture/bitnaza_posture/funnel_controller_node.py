"""
ROS 2 node of one leg's funnel force controller (thin wrapper over ``funnel``).

``ros2 run bitnaza_posture funnel_controller --ros-args -r __ns:=/leg_3 -p leg:=3
--params-file config/funnel_controller.yaml``

Subscribes ``/legs/force`` (sensor QoS) and ``/legs/force_desired`` (reliable); publishes
``cylinder_command`` and ``funnel_state`` relative to its namespace (``/leg_3/...``) and
``/diagnostics``. One command per force sample, computed in the force callback and stamped
with the sample's stamp. Every time is the node clock's (``use_sim_time`` works).

Input rules (each gives a zero velocity command, is counted and named on ``/diagnostics``):
this leg's force NaN (``force_invalid``) or outside the load cell's rated range
(``force_range``); a force sample stamped more than ``stamp_tolerance_s`` in the future
(``stamp_future``) or older than ``watchdog_timeout_s`` (``stamp_old``); no valid desired
force for ``watchdog_timeout_s`` (``desired_age``); no force sample at all for that long
(``silent``, a timer). A desired force outside [``force_desired_min_n``,
``force_desired_max_n``] or with a stamp in the future or too old is rejected (counted,
logged per leg) and the last valid one is kept. A force stamp that goes backwards resets the
funnel (``stamp_backwards``). Waiting for the first sample of a stream is a WARN, not an
ERROR.
"""
import math
import sys
from typing import Dict, Optional, Tuple

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from bitnaza_msgs_py import contract, robot
from bitnaza_msgs_py.messages import (build_cylinder_command, build_diagnostic_status,
                                      build_funnel_state, ContractError, parse_leg_forces,
                                      seconds_from_time)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.funnel import (feasibility, FeasibilityReport, FunnelController,
                                    FunnelParameters, PARAMETER_LIMITS)

NODE_NAME = 'funnel_controller'
DIAGNOSTICS_PERIOD_S = 1.0
LOG_THROTTLE_S = 1.0

# Hard limits of the safety parameters: no live change can loosen them beyond these.
WATCHDOG_TIMEOUT_RANGE_S = (0.005, 0.5)
STAMP_TOLERANCE_RANGE_S = (0.001, 0.5)
# The planner's default force limits (config/posture_planner.yaml force_min_n, force_max_n).
DEFAULT_FORCE_DESIRED_RANGE_N = (100.0, 3000.0)

# Stop rules whose cause is a stream not started yet: WARN, not ERROR (startup is quiet).
WAITING_RULES = ('waiting_force', 'waiting_desired', 'waiting_clock')
# Counted input rules (diagnostics key rejected.<rule>).
INPUT_RULES = ('force_invalid', 'force_range', 'stamp_future', 'stamp_old',
               'stamp_backwards', 'desired_range', 'desired_invalid', 'desired_stamp_future',
               'desired_stamp_old', 'numeric_fault')

# ROS parameter name -> FunnelParameters field.
PARAMETER_FIELDS = {
    'funnel.a': 'a_n',
    'funnel.b': 'b_per_s',
    'funnel.xi': 'xi_n',
    'event.rho5': 'rho5',
    'event.varrho': 'varrho',
    'u_max': 'u_max',
    'plant.kp': 'kp_n_per_s',
    'plant.stiffness': 'stiffness_n_per_m',
    'force_rate_bound_n_per_s': 'force_rate_bound_n_per_s',
    'disturbance_rate_bound_n_per_s': 'disturbance_rate_bound_n_per_s',
}


# ROS parameter name -> (description, unit) of the funnel parameters.
PARAMETER_TEXT = {
    'funnel.a': ('funnel amplitude a', 'N'),
    'funnel.b': ('funnel decay rate b', '1/s'),
    'funnel.xi': ('funnel floor xi', 'N'),
    'event.rho5': ('event trigger ratio rho5', '1'),
    'event.varrho': ('trigger floor varrho (U-bar >= varrho*u_max)', '1'),
    'u_max': ('input saturation U-hat', '1'),
    'plant.kp': ('force rate per unit input kp', 'N/s'),
    'plant.stiffness': ('leg spring stiffness K (v = kp*u/K)', 'N/m'),
    'force_rate_bound_n_per_s': ('sup|dF*/dt| assumed by the feasibility check', 'N/s'),
    'disturbance_rate_bound_n_per_s': ('sup|force-rate disturbance| assumed by the '
                                       'feasibility check', 'N/s'),
}


def funnel_parameters_from(values: Dict[str, object]) -> FunnelParameters:
    """Return the ``FunnelParameters`` of a node's parameter values."""
    return FunnelParameters(**{field: float(values[name])
                               for name, field in PARAMETER_FIELDS.items()})


class FunnelControllerNode(Node):
    """The funnel force controller of one leg."""

    def __init__(self, **kwargs):
        """
        Create the node.

        :param kwargs: forwarded to ``Node`` (context, parameter_overrides, cli_args, ...)
        :raises ValueError: invalid start-up parameters
        """
        super().__init__(NODE_NAME, **kwargs)
        self._controller: Optional[FunnelController] = None
        self._report: Optional[FeasibilityReport] = None
        self._timer = None
        self._desired_n: Optional[float] = None
        self._desired_rx_s = -math.inf
        self._last_force_rx_s: Optional[float] = None
        self._had_valid_force = False     # a NaN before any valid sample is still start-up
        self._stop_reason: Optional[str] = 'waiting for the first force sample'
        self._stop_kind: Optional[str] = 'waiting_force'
        self.rejected: Dict[str, int] = {rule: 0 for rule in INPUT_RULES}
        self._running = False
        self._needs_reset = True
        self.bad_messages = 0
        self.stops = 0
        self.commands_published = 0

        defaults = FunnelParameters()
        self.params = ParameterSet(self, on_change=self._apply)
        p = self.params
        self.leg = p.declare_int('leg', 1, 'leg number of this controller', 1,
                                 contract.LEG_COUNT, read_only=True)
        for name, field in PARAMETER_FIELDS.items():
            low, high, open_low, open_high = PARAMETER_LIMITS[field]
            description, unit = PARAMETER_TEXT[name]
            p.declare_float(name, getattr(defaults, field), description + ' (hard range)',
                            unit, low, high, open_low=open_low, open_high=open_high)
        p.declare_bool('require_feasible', True,
                       'reject parameter sets that fail the corrected Theorem 1')
        p.declare_float('watchdog_timeout_s', 0.1, 'largest age of the force sample and of '
                        'the desired force before the command is zeroed (safety limit: hard '
                        f'maximum {WATCHDOG_TIMEOUT_RANGE_S[1]} s)', 's',
                        *WATCHDOG_TIMEOUT_RANGE_S)
        p.declare_float('stamp_tolerance_s', 0.05, 'largest amount a force or desired-force '
                        'stamp may lie ahead of the node clock (safety limit: hard maximum '
                        f'{STAMP_TOLERANCE_RANGE_S[1]} s)', 's', *STAMP_TOLERANCE_RANGE_S)
        p.declare_float('desired_stamp_max_age_s', 0.25, 'largest age of a desired-force stamp '
                        '(the planner stamps F* with the force sample it answers, so this is '
                        'the age of that sample plus the planner latency; safety limit: hard '
                        f'maximum {WATCHDOG_TIMEOUT_RANGE_S[1]} s)', 's',
                        *WATCHDOG_TIMEOUT_RANGE_S)
        p.declare_float('max_velocity_m_per_s', robot.CYLINDER_TOP_SPEED_M_PER_S,
                        'rod velocity command limit (safety limit: at most the cylinders '
                        'top speed)', 'm/s', 0.0, robot.CYLINDER_TOP_SPEED_M_PER_S,
                        open_low=True)
        sensor_low, sensor_high = robot.FORCE_SENSOR_RANGE_N
        p.declare_float('force_desired_min_n', DEFAULT_FORCE_DESIRED_RANGE_N[0],
                        'lowest accepted desired force (planner force_min_n)', 'N',
                        sensor_low, sensor_high)
        p.declare_float('force_desired_max_n', DEFAULT_FORCE_DESIRED_RANGE_N[1],
                        'highest accepted desired force (planner force_max_n)', 'N',
                        sensor_low, sensor_high)
        p.add_check(self._check_funnel)
        self._index = self.leg - 1
        self._leg_name = contract.leg_name(self.leg)

        self._command_pub = self.create_publisher(
            JointState, contract.CYLINDER_COMMAND_RELATIVE, qos_for(contract.CYLINDER_COMMAND))
        self._state_pub = self.create_publisher(
            Float64MultiArray, contract.FUNNEL_STATE_RELATIVE, qos_for(contract.FUNNEL_STATE))
        self._diagnostics = DiagnosticsPublisher(self)
        self._clock = self.get_clock()
        # Latency: the messages are built once by the contract helpers and then only their
        # stamp and values change (rclpy serialises on publish, so reuse is safe).
        self._command_msg = build_cylinder_command(0.0, self.leg, 0.0)
        self._state_msg = build_funnel_state({n: 0.0 for n in contract.FUNNEL_STATE_NAMES})
        self._known_names: Optional[Tuple[str, ...]] = None
        self._known_index = 0
        p.finish()      # applies the parameters once: builds the controller and the timer
        self._running = True
        self.create_subscription(JointState, contract.LEGS_FORCE.name, self._on_force,
                                 qos_for(contract.LEGS_FORCE))
        self.create_subscription(JointState, contract.LEGS_FORCE_DESIRED.name,
                                 self._on_desired, qos_for(contract.LEGS_FORCE_DESIRED))
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.get_logger().info(f'{self._leg_name}: {self._report.summary()}')

    # -- parameters ----------------------------------------------------------------------
    @property
    def controller(self) -> FunnelController:
        """Return the core FunnelController (for tests and tools)."""
        return self._controller

    @property
    def feasibility_report(self) -> FeasibilityReport:
        """Return the corrected Theorem 1 / 2 numbers of the parameters in use."""
        return self._report

    @property
    def desired_force_n(self) -> Optional[float]:
        """Return the last valid desired force of this leg [N] (None before the first)."""
        return self._desired_n

    @property
    def stop_reason(self) -> Optional[str]:
        """Return why the command is held at zero, or None while controlling."""
        return self._stop_reason

    def _check_funnel(self, values: Dict[str, object]) -> Optional[str]:
        """Return why a would-be parameter set is rejected (None: accepted); never raises."""
        try:
            params = funnel_parameters_from(values)
        except (TypeError, ValueError) as exc:
            return f'invalid funnel parameters: {exc}'
        reasons = params.validate()
        if reasons:
            return '; '.join(reasons)
        report = feasibility(params)        # guarded: a numeric fault is a reason
        if any(r.startswith('numeric fault') for r in report.reasons):
            return '; '.join(report.reasons)
        if values['require_feasible'] and not report.feasible:
            return 'infeasible (require_feasible is true): ' + '; '.join(report.reasons)
        if not values['force_desired_min_n'] < values['force_desired_max_n']:
            return (f'force_desired_min_n = {values["force_desired_min_n"]} must be < '
                    f'force_desired_max_n = {values["force_desired_max_n"]}')
        return None

    def _apply(self, values: Dict[str, object]) -> None:
        params = funnel_parameters_from(values)
        if self._controller is None:
            self._controller = FunnelController(params)
        else:
            self._controller.set_parameters(params)     # takes effect on the next sample
        self._timeout_s = float(values['watchdog_timeout_s'])
        self._stamp_tolerance_s = float(values['stamp_tolerance_s'])
        self._desired_max_age_s = float(values['desired_stamp_max_age_s'])
        self._max_velocity = min(float(values['max_velocity_m_per_s']),
                                 robot.CYLINDER_TOP_SPEED_M_PER_S)
        self._desired_range_n = (float(values['force_desired_min_n']),
                                 float(values['force_desired_max_n']))
        self._report = feasibility(params, self._controller.initial_error_n)
        period_s = max(0.005, min(0.05, self._timeout_s / 2.0))
        if self._timer is None or abs(self._timer.timer_period_ns * 1e-9 - period_s) > 1e-9:
            if self._timer is not None:
                self.destroy_timer(self._timer)
            self._timer = self.create_timer(period_s, self._on_watchdog)
        if self._running:
            self.get_logger().info(f'parameters applied: {self._report.summary()}')
            self._publish_diagnostics()

    # -- control -------------------------------------------------------------------------
    def _now_s(self) -> float:
        """Return the node clock's time [s] (the /clock time with use_sim_time)."""
        return self._clock.now().nanoseconds * 1e-9

    def _waiting_for_clock(self, now_s: float) -> bool:
        """Return whether use_sim_time is on and no /clock message has arrived yet."""
        return now_s == 0.0 and self._clock.ros_time_is_active

    def _own_force(self, msg: JointState) -> float:
        """Return this leg's force of a /legs/force message; raise ContractError if bad."""
        names = msg.name
        effort = msg.effort
        # Fast path: the names the contract parser validated last time, same order.
        if self._known_names is not None and len(effort) == len(names) \
                and tuple(names) == self._known_names:
            return float(effort[self._known_index])
        value = parse_leg_forces(msg)[self._index]
        self._known_names = tuple(names)
        self._known_index = self._known_names.index(self._leg_name)
        return value

    def _publish_command(self, stamp, velocity_m_per_s: float) -> None:
        if not math.isfinite(velocity_m_per_s):
            velocity_m_per_s = 0.0
        elif abs(velocity_m_per_s) > self._max_velocity:
            velocity_m_per_s = math.copysign(self._max_velocity, velocity_m_per_s)
        msg = self._command_msg
        msg.header.stamp = stamp
        msg.velocity[0] = velocity_m_per_s
        self._command_pub.publish(msg)
        self.commands_published += 1

    def _reject_desired(self, rule: str, text: str) -> None:
        self.rejected[rule] += 1
        self.get_logger().warning(f'{self._leg_name}: desired force rejected ({rule}): {text}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _on_desired(self, msg: JointState) -> None:
        try:
            forces = parse_leg_forces(msg)
        except ContractError as exc:
            self.bad_messages += 1
            self.get_logger().warning(f'ignoring {contract.LEGS_FORCE_DESIRED.name}: {exc}',
                                      throttle_duration_sec=LOG_THROTTLE_S)
            return
        value = forces[self._index]
        if not math.isfinite(value):
            self.bad_messages += 1
            self._reject_desired('desired_invalid', f'non-finite value {value!r}')
            return
        low, high = self._desired_range_n
        if not low <= value <= high:
            self._reject_desired('desired_range', f'{value:.6g} N is outside the planner '
                                 f'limits [{low:g}, {high:g}] N')
            return
        now_s = self._now_s()
        if self._waiting_for_clock(now_s):
            return          # no time to judge the stamp by yet; the planner sends again
        ahead_s = seconds_from_time(msg.header.stamp) - now_s
        if ahead_s > self._stamp_tolerance_s:
            self._reject_desired('desired_stamp_future', f'stamp {ahead_s:.3f} s in the future '
                                 f'(> stamp_tolerance_s = {self._stamp_tolerance_s} s)')
            return
        if -ahead_s > self._desired_max_age_s:
            self._reject_desired('desired_stamp_old', f'stamp {-ahead_s:.3f} s old '
                                 f'(> desired_stamp_max_age_s = {self._desired_max_age_s} s)')
            return
        self._desired_n = value
        self._desired_rx_s = now_s

    def _on_force(self, msg: JointState) -> None:
        now_s = self._now_s()
        try:
            force_n = self._own_force(msg)
        except ContractError as exc:
            self.bad_messages += 1
            self.get_logger().warning(f'ignoring {contract.LEGS_FORCE.name}: {exc}',
                                      throttle_duration_sec=LOG_THROTTLE_S)
            return
        stamp = msg.header.stamp
        self._last_force_rx_s = now_s
        if not math.isfinite(force_n):
            self.bad_messages += 1
            if not self._had_valid_force:
                # The driver marks a sensor it has not heard yet invalid: start-up, not a fault.
                self._stop('waiting_force', f'waiting for a valid force sample of '
                           f'{self._leg_name} (the driver reports it invalid so far)', stamp)
                return
            self._stop('force_invalid', f'force sensor of {self._leg_name} invalid '
                       f'({force_n!r})', stamp)
            return
        sensor_low, sensor_high = robot.FORCE_SENSOR_RANGE_N
        if not sensor_low <= force_n <= sensor_high:
            self._stop('force_range', f'force {force_n:.6g} N of {self._leg_name} is outside '
                       f'the sensor rated range [{sensor_low:g}, {sensor_high:g}] N', stamp)
            return
        self._had_valid_force = True
        if self._waiting_for_clock(now_s):
            self._stop('waiting_clock', 'use_sim_time: waiting for the first /clock', stamp)
            return
        stamp_s = seconds_from_time(stamp)
        age_s = now_s - stamp_s
        if -age_s > self._stamp_tolerance_s:
            # The zero command carries the node clock's stamp: a receiver that checks stamps
            # must not discard the stop because of the sample's bad one.
            self._stop('stamp_future', f'force sample stamped {-age_s:.3f} s in the future '
                       f'(> stamp_tolerance_s = {self._stamp_tolerance_s} s)',
                       self._clock.now().to_msg())
            return
        if age_s > self._timeout_s:
            self._stop('stamp_old', f'force sample is {age_s:.3f} s old '
                       f'(> {self._timeout_s} s)', self._clock.now().to_msg())
            return
        if self._desired_n is None:
            self._stop('waiting_desired', 'waiting for the first desired force', stamp)
            return
        desired_age_s = now_s - self._desired_rx_s
        if desired_age_s > self._timeout_s:
            self._stop('desired_age', f'desired force is {desired_age_s:.3f} s old '
                       f'(> {self._timeout_s} s)', stamp)
            return
        if self._needs_reset:
            # Erratum 8: (re)start the funnel from the measured force.
            self._controller.reset(stamp_s, self._desired_n, force_n)
            self._needs_reset = False
            self._report = feasibility(self._controller.params,
                                       self._controller.initial_error_n)
        step = self._controller.step(stamp_s, self._desired_n, force_n)
        if step.time_reset:
            self.rejected['stamp_backwards'] += 1
            self.get_logger().warning(f'{self._leg_name}: force stamp went backwards: funnel '
                                      'reset at this sample (stamp_backwards)',
                                      throttle_duration_sec=LOG_THROTTLE_S)
        if step.numeric_fault:
            self._stop('numeric_fault', 'non-finite intermediate in the funnel law', stamp)
            return
        velocity = min(self._max_velocity, max(-self._max_velocity,
                                               step.velocity_command_m_per_s))
        step.velocity_command_m_per_s = velocity
        self._publish_command(stamp, velocity)
        state = self._state_msg
        state.data = [float(getattr(step, n)) for n in contract.FUNNEL_STATE_NAMES]
        self._state_pub.publish(state)
        if self._stop_reason is not None:
            self.get_logger().info(f'{self._leg_name}: control running')
            self._stop_reason = None
            self._stop_kind = None
            self._publish_diagnostics()

    def _stop(self, kind: str, reason: str, stamp) -> None:
        """
        Publish a zero command; count the rule; on a new stop cause, log and publish.

        Waiting for a stream's first sample is INFO and a WARN diagnostic; every other cause
        is an ERROR.
        """
        self._publish_command(stamp, 0.0)
        self._needs_reset = True
        self._stop_reason = reason
        if kind in self.rejected:
            self.rejected[kind] += 1
        if kind != self._stop_kind:
            self._stop_kind = kind
            if kind in WAITING_RULES:
                self.get_logger().info(f'{self._leg_name}: zero command: {reason}')
            else:
                self.stops += 1
                self.get_logger().error(f'{self._leg_name}: zero command ({kind}): {reason}',
                                        throttle_duration_sec=LOG_THROTTLE_S)
            self._publish_diagnostics()

    def _on_watchdog(self) -> None:
        if self._last_force_rx_s is None:
            self._stop('waiting_force', 'waiting for the first force sample',
                       self._clock.now().to_msg())
            return
        silent_s = self._now_s() - self._last_force_rx_s
        if silent_s > self._timeout_s:
            self._stop('silent', f'no force sample for {silent_s:.3f} s '
                       f'(> {self._timeout_s} s)', self._clock.now().to_msg())

    # -- diagnostics ---------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        report = self._report
        counters = self._controller.counters
        if self._stop_reason is not None and self._stop_kind in WAITING_RULES:
            level, message = 'WARN', f'zero command: {self._stop_reason}'
        elif self._stop_reason is not None:
            level, message = 'ERROR', f'stopped ({self._stop_kind}): {self._stop_reason}'
        elif not report.feasible:
            level, message = 'WARN', 'running with infeasible parameters'
        else:
            level, message = 'OK', 'running'
        values = {
            'leg': self.leg, 'feasible': report.feasible,
            'feasibility': report.summary(),
            'omega_n_per_s': report.omega_n_per_s, 'varpi_n': report.varpi_n,
            'delta_s': report.delta_s, 'event_threshold_n': report.event_threshold_n,
            'events': counters.events, 'breaches': counters.breaches,
            'violations': counters.violations, 'invalid_inputs': counters.invalid_inputs,
            'bad_messages': self.bad_messages, 'stops': self.stops,
            'commands_published': self.commands_published,
            'stop_rule': self._stop_kind or '',
            'numeric_faults': counters.numeric_faults,
            'stamp_backwards_resets': counters.time_reversals,
        }
        values.update({f'rejected.{rule}': n for rule, n in self.rejected.items()})
        status = build_diagnostic_status(f'{NODE_NAME}: {self._leg_name}', level, message,
                                         values, hardware_id=self._leg_name)
        self._diagnostics.publish([status])


def main(args=None) -> int:
    """Run the node (``ros2 run bitnaza_posture funnel_controller``)."""
    return run_node(lambda: FunnelControllerNode(), args=args)


if __name__ == '__main__':
    sys.exit(main())
