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
import enum
import math
import sys
from typing import Callable, Dict, List, Optional, Tuple

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.in_process import create_joint_state_subscription, create_linked_publisher
from bitnaza_msgs_py.messages import (build_diagnostic_status, cylinder_command_sample,
                                      build_funnel_state, ContractError, diagnostic_level,
                                      parse_leg_forces, seconds_from_time)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.funnel import (feasibility, FeasibilityReport, FunnelController,
                                    FunnelParameters, PARAMETER_LIMITS)
from bitnaza_posture.leg_inputs import (clamp_velocity, desired_range_reason,
                                        force_sample_fault, InputLimits, limit_rows,
                                        LOG_THROTTLE_S, stamp_fault)

NODE_NAME = 'funnel_controller'
DIAGNOSTICS_PERIOD_S = 1.0


class StopKind(str, enum.Enum):
    """Why the command is held at zero (the diagnostics key ``stop_rule``)."""

    WAITING_FORCE = 'waiting_force'
    WAITING_DESIRED = 'waiting_desired'
    WAITING_CLOCK = 'waiting_clock'
    FORCE_INVALID = 'force_invalid'
    FORCE_RANGE = 'force_range'
    STAMP_FUTURE = 'stamp_future'
    STAMP_OLD = 'stamp_old'
    DESIRED_AGE = 'desired_age'
    SILENT = 'silent'
    NUMERIC_FAULT = 'numeric_fault'

    @property
    def waiting(self) -> bool:
        """Return whether the cause is a stream not started yet (WARN, not ERROR)."""
        return self in (StopKind.WAITING_FORCE, StopKind.WAITING_DESIRED,
                        StopKind.WAITING_CLOCK)


# Counted input rules (diagnostics key rejected.<rule>).
INPUT_RULES = ('force_invalid', 'force_range', 'stamp_future', 'stamp_old',
               'stamp_backwards', 'desired_range', 'desired_invalid', 'desired_stamp_future',
               'desired_stamp_old', 'numeric_fault')


def _funnel_row(name: str, attribute: str, description: str, unit: str) -> Param:
    low, high, open_low, open_high = PARAMETER_LIMITS[attribute]
    return Param(name, description + ' (hard range)', unit, low, high, open_low=open_low,
                 open_high=open_high, field=f'funnel.{attribute}')


# The node's parameters: the funnel's from FunnelParameters, the input limits from
# leg_inputs.InputLimits, and the node's own.
TABLE = ParameterTable({'funnel': FunnelParameters(), 'limits': InputLimits()}, [
    Param('leg', 'leg number of this controller', '', 1, contract.LEG_COUNT, default=1,
          read_only=True),
    _funnel_row('funnel.a', 'a_n', 'funnel amplitude a', 'N'),
    _funnel_row('funnel.b', 'b_per_s', 'funnel decay rate b', '1/s'),
    _funnel_row('funnel.xi', 'xi_n', 'funnel floor xi', 'N'),
    _funnel_row('event.rho5', 'rho5', 'event trigger ratio rho5', '1'),
    _funnel_row('event.varrho', 'varrho', 'trigger floor varrho (U-bar >= varrho*u_max)', '1'),
    _funnel_row('u_max', 'u_max', 'input saturation U-hat', '1'),
    _funnel_row('plant.kp', 'kp_n_per_s', 'force rate per unit input kp', 'N/s'),
    _funnel_row('plant.stiffness', 'stiffness_n_per_m', 'leg spring stiffness K (v = kp*u/K)',
                'N/m'),
    _funnel_row('force_rate_bound_n_per_s', 'force_rate_bound_n_per_s',
                'sup|dF*/dt| assumed by the feasibility check', 'N/s'),
    _funnel_row('disturbance_rate_bound_n_per_s', 'disturbance_rate_bound_n_per_s',
                'sup|force-rate disturbance| assumed by the feasibility check', 'N/s'),
    Param('require_feasible', 'reject parameter sets that fail the corrected Theorem 1',
          default=True),
    *limit_rows('limits'),
])


def funnel_parameters_from(values: Dict[str, object]) -> FunnelParameters:
    """Return the ``FunnelParameters`` of a node's parameter values."""
    return TABLE.build(values)['funnel']


class FunnelControllerNode(Node):
    """The funnel force controller of one leg."""

    def __init__(self, **kwargs):
        """
        Create the node.

        :param kwargs: forwarded to ``Node`` (context, parameter_overrides, cli_args, ...)
        :raises ValueError: invalid start-up parameters
        """
        super().__init__(NODE_NAME, **kwargs)
        self._controller = FunnelController(FunnelParameters())
        self._report: FeasibilityReport = feasibility(self._controller.params)
        self._limits = InputLimits()
        self._timer = None
        self._desired_n: Optional[float] = None
        self._desired_rx_s = -math.inf
        self._last_force_rx_s: Optional[float] = None
        self._had_valid_force = False     # a NaN before any valid sample is still start-up
        self._stop_reason: Optional[str] = 'waiting for the first force sample'
        self._stop_kind: Optional[StopKind] = StopKind.WAITING_FORCE
        self.rejected: Dict[str, int] = {rule: 0 for rule in INPUT_RULES}
        self._running = False
        self._needs_reset = True
        self.bad_messages = 0
        self.stops = 0
        self.commands_published = 0
        self.desired_updates = 0
        self._state_listeners: List[Callable[[Dict[str, float]], None]] = []
        self.state_listener_errors = 0

        self.params = ParameterSet(self, on_change=self._apply)
        self.leg = self.params.declare_table(TABLE)['leg']
        self.params.add_check(self._check_funnel)
        self._index = self.leg - 1
        self._leg_name = contract.leg_name(self.leg)

        self._command_pub = create_linked_publisher(
            self, JointState, contract.CYLINDER_COMMAND_RELATIVE,
            qos_for(contract.CYLINDER_COMMAND))
        # Linked for its DDS skip: bringup takes the states in-process (add_state_listener),
        # and without another reader the 250 Hz write is dropped by DDS anyway.
        self._state_pub = create_linked_publisher(
            self, Float64MultiArray, contract.FUNNEL_STATE_RELATIVE,
            qos_for(contract.FUNNEL_STATE))
        self._diagnostics = DiagnosticsPublisher(self)
        self._clock = self.get_clock()
        # Latency: the messages are built once by the contract helpers and then only their
        # stamp and values change (serialised on publish, so reuse is safe). The command is
        # a JointSample: written to DDS in its wire form, no message object (in_process).
        self._command_msg = cylinder_command_sample(0.0, self.leg, 0.0)
        self._state_msg = build_funnel_state({n: 0.0 for n in contract.FUNNEL_STATE_NAMES})
        self._known_names: Optional[Tuple[str, ...]] = None
        self._known_index = 0
        self.params.finish()      # applies the parameters once: the controller and the timer
        self._running = True
        # The loop's topics in their wire form: no message object per sample (in_process).
        for topic, callback in ((contract.LEGS_FORCE, self._on_force),
                                (contract.LEGS_FORCE_DESIRED, self._on_desired)):
            create_joint_state_subscription(
                self, topic.name, callback, qos_for(topic),
                lambda exc, name=topic.name: self._ignore(name, exc))
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.get_logger().info(f'{self._leg_name}: {self._report.summary()}')

    # -- public state --------------------------------------------------------------------
    @property
    def controller(self) -> FunnelController:
        """Return the core FunnelController (for tests and tools)."""
        return self._controller

    @property
    def feasibility_report(self) -> FeasibilityReport:
        """Return the corrected Theorem 1 / 2 numbers of the parameters in use."""
        return self._report

    @property
    def limits(self) -> InputLimits:
        """Return the input and output limits in use."""
        return self._limits

    @property
    def desired_force_n(self) -> Optional[float]:
        """Return the last valid desired force of this leg [N] (None before the first)."""
        return self._desired_n

    @property
    def stop_reason(self) -> Optional[str]:
        """Return why the command is held at zero, or None while controlling."""
        return self._stop_reason

    @property
    def stop_kind(self) -> Optional[StopKind]:
        """Return the rule that holds the command at zero, or None while controlling."""
        return self._stop_kind

    # -- parameters ----------------------------------------------------------------------
    def add_state_listener(self, listener: Callable[[Dict[str, float]], None]) -> None:
        """
        Call ``listener(record)`` with every funnel state this node publishes.

        For an observer in the same process (bringup's posture report): the record (the
        ``FUNNEL_STATE_NAMES`` keys, as ``parse_funnel_state`` returns them) without a DDS
        hop, whose deserialising and dispatch cost the 250 Hz loop as much as the
        controllers' own work. ``funnel_state`` is still published. A listener that raises
        is counted (``state_listener_errors``) and logged; the control goes on.
        """
        self._state_listeners.append(listener)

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
        return desired_range_reason(values)

    def _apply(self, values: Dict[str, object]) -> None:
        built = TABLE.build(values)
        self._controller.set_parameters(built['funnel'])     # takes effect on the next sample
        self._limits = built['limits']
        self._report = feasibility(built['funnel'], self._controller.initial_error_n)
        period_s = self._limits.watchdog_period_s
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
        msg = self._command_msg
        msg.header.stamp = stamp
        msg.velocity[0] = clamp_velocity(velocity_m_per_s, self._limits.velocity_limit_m_per_s)
        self._command_pub.publish(msg)
        self.commands_published += 1

    def _ignore(self, topic: str, exc: Exception) -> None:
        """Count and log a message that breaks the contract (or is not a JointState)."""
        self.bad_messages += 1
        self.get_logger().warning(f'ignoring {topic}: {exc}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _reject_desired(self, rule: str, text: str) -> None:
        self.rejected[rule] += 1
        self.get_logger().warning(f'{self._leg_name}: desired force rejected ({rule}): {text}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _on_desired(self, msg: JointState) -> None:
        try:
            forces = parse_leg_forces(msg)
        except ContractError as exc:
            self._ignore(contract.LEGS_FORCE_DESIRED.name, exc)
            return
        value = forces[self._index]
        if not math.isfinite(value):
            self.bad_messages += 1
            self._reject_desired('desired_invalid', f'non-finite value {value!r}')
            return
        limits = self._limits
        low, high = limits.force_desired_min_n, limits.force_desired_max_n
        if not low <= value <= high:
            self._reject_desired('desired_range', f'{value:.6g} N is outside the planner '
                                 f'limits [{low:g}, {high:g}] N')
            return
        now_s = self._now_s()
        if self._waiting_for_clock(now_s):
            return          # no time to judge the stamp by yet; the planner sends again
        fault = stamp_fault(seconds_from_time(msg.header.stamp), now_s,
                            limits.stamp_tolerance_s, limits.desired_stamp_max_age_s,
                            'desired_stamp_max_age_s')
        if fault is not None:
            self._reject_desired(f'desired_{fault[0].value}', fault[1])
            return
        self._desired_n = value
        self._desired_rx_s = now_s
        self.desired_updates += 1

    def _on_force(self, msg: JointState) -> None:
        now_s = self._now_s()
        try:
            force_n = self._own_force(msg)
        except ContractError as exc:
            self._ignore(contract.LEGS_FORCE.name, exc)
            return
        stamp = msg.header.stamp
        self._last_force_rx_s = now_s
        bad_sample = force_sample_fault(force_n, self._leg_name)
        if bad_sample is not None:
            if bad_sample[0] == 'force_invalid':
                self.bad_messages += 1
                if not self._had_valid_force:
                    # The driver marks a sensor it has not heard yet invalid: start-up.
                    self._stop(StopKind.WAITING_FORCE, f'waiting for a valid force sample of '
                               f'{self._leg_name} (the driver reports it invalid so far)',
                               stamp)
                    return
            self._stop(StopKind(bad_sample[0]), bad_sample[1], stamp)
            return
        self._had_valid_force = True
        if self._waiting_for_clock(now_s):
            self._stop(StopKind.WAITING_CLOCK, 'use_sim_time: waiting for the first /clock',
                       stamp)
            return
        limits = self._limits
        stamp_s = seconds_from_time(stamp)
        fault = stamp_fault(stamp_s, now_s, limits.stamp_tolerance_s,
                            limits.watchdog_timeout_s)
        if fault is not None:
            # The zero command carries the node clock's stamp: a receiver that checks stamps
            # must not discard the stop because of the sample's bad one.
            self._stop(StopKind(fault[0].value), f'force sample {fault[1]}',
                       self._clock.now().to_msg())
            return
        if self._desired_n is None:
            self._stop(StopKind.WAITING_DESIRED, 'waiting for the first desired force', stamp)
            return
        desired_age_s = now_s - self._desired_rx_s
        if desired_age_s > limits.watchdog_timeout_s:
            self._stop(StopKind.DESIRED_AGE, f'desired force is {desired_age_s:.3f} s old '
                       f'(> watchdog_timeout_s = {limits.watchdog_timeout_s} s)', stamp)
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
            self._stop(StopKind.NUMERIC_FAULT, 'non-finite intermediate in the funnel law',
                       stamp)
            return
        velocity = clamp_velocity(step.velocity_command_m_per_s,
                                  limits.velocity_limit_m_per_s)
        step.velocity_command_m_per_s = velocity
        self._publish_command(stamp, velocity)
        state = self._state_msg
        state.data = [float(getattr(step, n)) for n in contract.FUNNEL_STATE_NAMES]
        self._state_pub.publish(state)
        if self._state_listeners:
            self._notify_listeners(state.data)
        if self._stop_reason is not None:
            self.get_logger().info(f'{self._leg_name}: control running')
            self._stop_reason = None
            self._stop_kind = None
            self._publish_diagnostics()

    def _notify_listeners(self, values) -> None:
        record = dict(zip(contract.FUNNEL_STATE_NAMES, values))
        for listener in self._state_listeners:
            try:
                listener(record)
            except Exception as exc:  # noqa: B902 - an observer must not stop the control
                self.state_listener_errors += 1
                self.get_logger().error(f'{self._leg_name}: funnel-state listener failed: '
                                        f'{type(exc).__name__}: {exc}',
                                        throttle_duration_sec=LOG_THROTTLE_S)

    def _stop(self, kind: StopKind, reason: str, stamp) -> None:
        """
        Publish a zero command; count the rule; on a new stop cause, log and publish.

        Waiting for a stream's first sample is INFO and a WARN diagnostic; every other cause
        is an ERROR.
        """
        self._publish_command(stamp, 0.0)
        self._needs_reset = True
        self._stop_reason = reason
        if kind.value in self.rejected:
            self.rejected[kind.value] += 1
        if kind != self._stop_kind:
            self._stop_kind = kind
            if kind.waiting:
                self.get_logger().info(f'{self._leg_name}: zero command: {reason}')
            else:
                self.stops += 1
                self.get_logger().error(f'{self._leg_name}: zero command ({kind.value}): '
                                        f'{reason}', throttle_duration_sec=LOG_THROTTLE_S)
            self._publish_diagnostics()

    def _on_watchdog(self) -> None:
        if self._last_force_rx_s is None:
            self._stop(StopKind.WAITING_FORCE, 'waiting for the first force sample',
                       self._clock.now().to_msg())
            return
        silent_s = self._now_s() - self._last_force_rx_s
        timeout_s = self._limits.watchdog_timeout_s
        if silent_s > timeout_s:
            self._stop(StopKind.SILENT, f'no force sample for {silent_s:.3f} s '
                       f'(> watchdog_timeout_s = {timeout_s} s)', self._clock.now().to_msg())

    # -- diagnostics ---------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        report = self._report
        counters = self._controller.counters
        kind = self._stop_kind
        stopped = self._stop_reason is not None
        waiting = stopped and kind is not None and kind.waiting
        level = diagnostic_level(fault=stopped and not waiting,
                                 degraded=waiting or not report.feasible)
        if waiting:
            message = f'zero command: {self._stop_reason}'
        elif stopped:
            message = f'stopped ({kind.value}): {self._stop_reason}'
        elif not report.feasible:
            message = 'running with infeasible parameters'
        else:
            message = 'running'
        values = {
            'leg': self.leg, 'feasible': report.feasible,
            'feasibility': report.summary(),
            'omega_n_per_s': report.omega_n_per_s, 'varpi_n': report.varpi_n,
            'delta_s': report.delta_s, 'event_threshold_n': report.event_threshold_n,
            'events': counters.events, 'breaches': counters.breaches,
            'violations': counters.violations, 'invalid_inputs': counters.invalid_inputs,
            'bad_messages': self.bad_messages, 'stops': self.stops,
            'commands_published': self.commands_published,
            'stop_rule': kind.value if kind is not None else '',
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
