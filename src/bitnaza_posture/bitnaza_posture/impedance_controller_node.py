"""
ROS 2 node ``impedance_controller``: the paper's impedance baseline for one leg.

Run one per leg, like the funnel controller::

    ros2 run bitnaza_posture impedance_controller --ros-args -r __ns:=/leg_3 -p leg:=3
        --params-file config/impedance_controller.yaml   (one command line)

Inputs (absolute topics): /legs/force (measured force), /legs/force_desired (the planner's
F*, when ``force_reference`` is ``planner``), /legs/foot_trajectory (preset rod extension),
/legs/cylinder_state (rod extension). Output: the relative ``cylinder_command``
(-> /leg_3/cylinder_command), one per force sample, stamped with that sample's stamp. A
stale or missing input gives a zero velocity and an ERROR diagnostic; a timer keeps sending
zero velocity while the force stream itself is silent.
"""
import math
from typing import Dict, Optional

from rclpy.node import Node
from sensor_msgs.msg import JointState

from bitnaza_msgs_py import contract, messages, robot
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.impedance import ImpedanceConfig, ImpedanceLegController

REFERENCES = ('planner', 'static')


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
        self._fault = 'waiting for inputs'
        self._last_level = ''
        self.command_count = 0
        self.params = ParameterSet(self, on_change=self._apply)
        p = self.params
        self.leg = p.declare_int('leg', 1, 'leg number (1..6) this controller drives', 1,
                                 contract.LEG_COUNT, read_only=True)
        self._name = contract.leg_name(self.leg)
        p.declare_float('impedance.m', 114.0, 'virtual mass m (the filter maps N to the '
                        'output unit)', 'N s^2/output unit', 0.0, 1e6, open_low=True)
        p.declare_float('impedance.c', 62.5, 'virtual damping c', 'N s/output unit', 0.0,
                        1e6, open_low=True)
        p.declare_float('impedance.k', 109.0, 'virtual stiffness k', 'N/output unit', 0.0,
                        1e6, open_low=True)
        p.declare_float('output_unit_m', 0.001, 'unit of the filter output (0.001: mm)', 'm',
                        0.0, 1.0, open_low=True)
        p.declare_float('position_gain_per_s', 10.0, 'rod position-loop gain k_pos', '1/s',
                        0.0, 200.0)
        p.declare_float('max_velocity_m_per_s', 0.28, 'largest rod speed command', 'm/s', 0.0,
                        1.0, open_low=True)
        p.declare_float('watchdog_timeout_s', 0.1, 'input age beyond which the rod stops',
                        's', 0.001, 10.0)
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
        p.finish()
        self.create_timer(0.05, self._on_watchdog)
        self.create_timer(1.0, self._publish_diagnostics)

    # -- parameters ----------------------------------------------------------------------
    def _apply(self, values: Dict[str, object]) -> None:
        config = ImpedanceConfig(m=values['impedance.m'], c=values['impedance.c'],
                                 k=values['impedance.k'], output_unit_m=values['output_unit_m'],
                                 position_gain_per_s=values['position_gain_per_s'],
                                 max_velocity_m_per_s=values['max_velocity_m_per_s'])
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

    def _stale_input(self, now: float) -> Optional[str]:
        needed = ['foot_trajectory', 'cylinder_state']
        if self.params.values['force_reference'] == 'planner':
            needed.append('force_desired')
        timeout = self.params.values['watchdog_timeout_s']
        for key in needed:
            t = self._last[key]
            if t is None:
                return f'no /legs/{key} received yet'
            if now - t > timeout:
                return f'/legs/{key} stale ({now - t:.3f} s > {timeout} s)'
        return None

    def _send(self, stamp, velocity_m_per_s: float) -> None:
        if not math.isfinite(velocity_m_per_s):
            velocity_m_per_s = 0.0
        self._cmd_pub.publish(messages.build_cylinder_command(stamp, self.leg,
                                                              velocity_m_per_s))
        self.command_count += 1

    def _set_fault(self, fault: Optional[str]) -> None:
        changed = fault != self._fault
        self._fault = fault
        if changed:
            if fault:
                self.get_logger().error(f'stopping the rod: {fault}', throttle_duration_sec=1.0)
            self._publish_diagnostics()

    # -- callbacks -----------------------------------------------------------------------
    def _on_force_desired(self, msg: JointState) -> None:
        value = self._own(msg, 'effort', contract.LEGS_FORCE_DESIRED.name)
        if value is not None and math.isfinite(value):
            self._force_desired_n = value
            self._last['force_desired'] = self._now_s()

    def _on_foot_trajectory(self, msg: JointState) -> None:
        position = self._own(msg, 'position', contract.LEGS_FOOT_TRAJECTORY.name)
        if position is None or not math.isfinite(position):
            return
        velocity = 0.0
        if len(msg.velocity):
            rate = self._own(msg, 'velocity', contract.LEGS_FOOT_TRAJECTORY.name)
            velocity = rate if rate is not None and math.isfinite(rate) else 0.0
        self._preset = (position, velocity)
        self._last['foot_trajectory'] = self._now_s()

    def _on_cylinder_state(self, msg: JointState) -> None:
        value = self._own(msg, 'position', contract.LEGS_CYLINDER_STATE.name)
        if value is not None and math.isfinite(value):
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
        self._last_sample_s = sample_s
        fault = self._stale_input(now)
        if fault is None and not math.isfinite(force):
            fault = f'{self._name} force sensor invalid (NaN)'
        if fault:
            self._set_fault(fault)
            self._send(msg.header.stamp, 0.0)
            return
        reference = (self._force_desired_n if self.params.values['force_reference'] == 'planner'
                     else robot.STATIC_LEG_FORCE_N)
        out = self._controller.step(dt, force, reference, self._preset[0], self._preset[1],
                                    self._rod_position_m)
        self._set_fault(None if out.valid else 'non-finite controller input')
        self._send(msg.header.stamp, out.velocity_m_per_s)

    def _on_watchdog(self) -> None:
        t = self._last['force']
        now = self._now_s()
        if t is None or now - t > self.params.values['watchdog_timeout_s']:
            self._set_fault('no /legs/force received yet' if t is None
                            else f'/legs/force stale ({now - t:.3f} s)')
            self._send(self.get_clock().now().to_msg(), 0.0)

    def _publish_diagnostics(self) -> None:
        level = 'ERROR' if self._fault else 'OK'
        message = self._fault or 'impedance control running'
        self._last_level = level
        values = {'leg': self.leg, 'force_reference': self.params.values['force_reference'],
                  'displacement_m': f'{self._controller.displacement_m():.6f}',
                  'commands': self.command_count}
        self._diagnostics.publish([messages.build_diagnostic_status(
            f'{self.get_name()}: {self._name}', level, message, values,
            hardware_id=self._name)])


def main(args=None) -> int:
    """Run the impedance controller of one leg."""
    # run_node spins the EventsExecutor with spin_once: its spin() in the PyPI rclpy 7.1.6
    # never answers the parameter services (ros2 param set) and ignores Ctrl-C.
    return run_node(ImpedanceControllerNode, args=args, executor_kind='auto')


if __name__ == '__main__':
    main()
