"""
ROS 2 node of one leg's funnel force controller (thin wrapper over ``funnel``).

``ros2 run bitnaza_posture funnel_controller --ros-args -r __ns:=/leg_3 -p leg:=3
--params-file config/funnel_controller.yaml``

Subscribes ``/legs/force`` (sensor QoS) and ``/legs/force_desired`` (reliable); publishes
``cylinder_command`` and ``funnel_state`` relative to its namespace (``/leg_3/...``) and
``/diagnostics``. One command per force sample, computed in the force callback and stamped
with the sample's stamp. A force sample older than ``watchdog_timeout_s`` (its stamp
against the node clock), a desired force not received for that long, or an invalid (NaN)
force of this leg give a zero velocity command and an ERROR diagnostic; a timer publishes
zero when force samples stop arriving altogether.
"""
import math
import sys
import time
from typing import Dict, Optional, Tuple

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import (build_cylinder_command, build_diagnostic_status,
                                      build_funnel_state, ContractError, parse_leg_forces,
                                      seconds_from_time)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.funnel import (feasibility, FeasibilityReport, FunnelController,
                                    FunnelParameters)

NODE_NAME = 'funnel_controller'
DIAGNOSTICS_PERIOD_S = 1.0
LOG_THROTTLE_S = 1.0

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
        self._stop_reason: Optional[str] = 'no force sample yet'
        self._stop_kind: Optional[str] = 'start'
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
        p.declare_float('funnel.a', defaults.a_n, 'funnel amplitude a', 'N', 0.0, 1e5,
                        open_low=True)
        p.declare_float('funnel.b', defaults.b_per_s, 'funnel decay rate b', '1/s', 0.0, 1e3,
                        open_low=True)
        p.declare_float('funnel.xi', defaults.xi_n, 'funnel floor xi', 'N', 0.0, 1e5,
                        open_low=True)
        p.declare_float('event.rho5', defaults.rho5, 'event trigger ratio rho5', '1', 0.0, 1.0,
                        open_low=True, open_high=True)
        p.declare_float('event.varrho', defaults.varrho, 'trigger floor varrho (U-bar >= '
                        'varrho*u_max)', '1', 0.0, 1.0, open_low=True, open_high=True)
        p.declare_float('u_max', defaults.u_max, 'input saturation U-hat', '1', 0.0, 1e3,
                        open_low=True)
        p.declare_float('plant.kp', defaults.kp_n_per_s, 'force rate per unit input kp',
                        'N/s', 0.0, 1e7, open_low=True)
        p.declare_float('plant.stiffness', defaults.stiffness_n_per_m,
                        'leg spring stiffness K (v = kp*u/K)', 'N/m', 0.0, 1e8, open_low=True)
        p.declare_float('force_rate_bound_n_per_s', defaults.force_rate_bound_n_per_s,
                        'sup|dF*/dt| assumed by the feasibility check', 'N/s', 0.0, 1e6)
        p.declare_float('disturbance_rate_bound_n_per_s',
                        defaults.disturbance_rate_bound_n_per_s,
                        'sup|force-rate disturbance| assumed by the feasibility check', 'N/s',
                        0.0, 1e6)
        p.declare_bool('require_feasible', True,
                       'reject parameter sets that fail the corrected Theorem 1')
        p.declare_float('watchdog_timeout_s', 0.1, 'largest age of the force sample and of '
                        'the desired force before the command is zeroed', 's', 0.001, 10.0)
        p.declare_float('max_velocity_m_per_s', 0.5, 'rod velocity command limit', 'm/s',
                        0.0, 5.0, open_low=True)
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
        params = funnel_parameters_from(values)
        reasons = params.validate()
        if reasons:
            return '; '.join(reasons)
        if values['require_feasible']:
            report = feasibility(params)
            if not report.feasible:
                return ('infeasible (require_feasible is true): ' + '; '.join(report.reasons))
        return None

    def _apply(self, values: Dict[str, object]) -> None:
        params = funnel_parameters_from(values)
        if self._controller is None:
            self._controller = FunnelController(params)
        else:
            self._controller.set_parameters(params)     # takes effect on the next sample
        self._timeout_s = float(values['watchdog_timeout_s'])
        self._max_velocity = float(values['max_velocity_m_per_s'])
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
        if self._clock.ros_time_is_active:      # use_sim_time: the /clock time
            return self._clock.now().nanoseconds * 1e-9
        return time.time_ns() * 1e-9            # the ROS clock is the system clock then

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
        msg = self._command_msg
        msg.header.stamp = stamp
        msg.velocity[0] = velocity_m_per_s
        self._command_pub.publish(msg)
        self.commands_published += 1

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
            self.get_logger().warning(f'ignoring non-finite desired force {value!r} of '
                                      f'{self._leg_name}', throttle_duration_sec=LOG_THROTTLE_S)
            return
        self._desired_n = value
        self._desired_rx_s = self._now_s()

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
            self._stop('sensor', f'force sensor of {self._leg_name} invalid ({force_n!r})',
                       stamp)
            return
        stamp_s = seconds_from_time(stamp)
        age_s = now_s - stamp_s
        if age_s > self._timeout_s:
            self._stop('force_age', f'force sample is {age_s:.3f} s old '
                       f'(> {self._timeout_s} s)', stamp)
            return
        if self._desired_n is None:
            self._stop('no_desired', 'no desired force received yet', stamp)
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
        velocity = min(self._max_velocity, max(-self._max_velocity,
                                               step.velocity_command_m_per_s))
        step.velocity_command_m_per_s = velocity
        self._publish_command(stamp, velocity)
        state = self._state_msg
        state.data = [float(getattr(step, n)) for n in contract.FUNNEL_STATE_NAMES]
        self._state_pub.publish(state)
        if self._stop_reason is not None:
            self.get_logger().info(f'{self._leg_name}: control running again')
            self._stop_reason = None
            self._stop_kind = None
            self._publish_diagnostics()

    def _stop(self, kind: str, reason: str, stamp) -> None:
        """Publish a zero command; on a new stop cause, log and send an ERROR diagnostic."""
        self._publish_command(stamp, 0.0)
        self._needs_reset = True
        self._stop_reason = reason
        if kind != self._stop_kind:
            self._stop_kind = kind
            self.stops += 1
            self.get_logger().error(f'{self._leg_name}: zero command: {reason}',
                                    throttle_duration_sec=LOG_THROTTLE_S)
            self._publish_diagnostics()

    def _on_watchdog(self) -> None:
        now_s = self._now_s()
        if self._last_force_rx_s is None:
            silent_s = math.inf
        else:
            silent_s = now_s - self._last_force_rx_s
        if silent_s > self._timeout_s:
            text = ('no force sample received yet' if self._last_force_rx_s is None
                    else f'no force sample for {silent_s:.3f} s (> {self._timeout_s} s)')
            self._stop('silent', text, self.get_clock().now().to_msg())

    # -- diagnostics ---------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        report = self._report
        counters = self._controller.counters
        if self._stop_reason is not None:
            level, message = 'ERROR', f'stopped: {self._stop_reason}'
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
        }
        status = build_diagnostic_status(f'{NODE_NAME}: {self._leg_name}', level, message,
                                         values, hardware_id=self._leg_name)
        self._diagnostics.publish([status])


def main(args=None) -> int:
    """
    Run the node (``ros2 run bitnaza_posture funnel_controller``).

    ``run_node`` spins the EventsExecutor with ``spin_once`` in a loop: its ``spin()`` in the
    PyPI rclpy 7.1.6 never answers parameter services and ignores SIGINT (ros2/rclpy#1613).
    """
    return run_node(lambda: FunnelControllerNode(), args=args)


if __name__ == '__main__':
    sys.exit(main())
