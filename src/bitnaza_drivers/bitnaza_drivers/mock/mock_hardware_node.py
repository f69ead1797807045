"""
The ``mock_hardware`` node: the simulated BITNAZA behind the drivers' topic face.

Thin: the robot is the ROS-free core :class:`bitnaza_drivers.mock.mock_robot.MockRobot`
(the physics, the CAN driver's stop rules, the injected faults, the simulated clock), which
the wire face (:mod:`bitnaza_drivers.mock.mock_wire`) shares. This node only translates
between the core and topics: a timer at ``force_rate_hz`` runs one tick of the core and
publishes ``/legs/force`` (NaN effort for an invalid sensor) and ``/legs/cylinder_state``;
``/imu/data`` and ``/imu/rpy`` (MTi-300 model) come at ``imu_rate_hz`` and
``/legs/foot_trajectory`` (terrain knowledge) at ``foot_trajectory_rate_hz``. It consumes
``/leg_<i>/cylinder_command`` and serves ``/legs/enable``, ``/legs/stop`` and
``/legs/recover`` like the CAN driver (the shared operator interface), feeding the core.

Faults are injected with the live ``fault.*`` parameters (:class:`FaultInjection`): a silent
or stuck force sensor, a silent IMU, a drive fault (the cylinder freezes; the supervisor stops
every leg) and a lost drive heartbeat (the supervisor stops every leg).

With ``sim_time: true`` the node is the graph's clock: every tick advances the core's
simulated clock by a fixed step (``real_time_factor / force_rate_hz``), publishes it on
``/clock`` and stamps every message with it; the IMU and the foot trajectory are published
when due on that clock, and the stop rules run on it. A starved process then slows
simulated time instead of starving the controllers (which follow ``/clock`` with
``use_sim_time``). The node's own timers always run on the steady clock.
"""
import sys
import time
from typing import cast, Dict, List, Optional, Tuple

from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState

from bitnaza_drivers.legs.force_tare import ForceTare, TareConfig
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig, SafetyDecision
from bitnaza_drivers.legs.operator_interface import (check_stop_rules, check_tare,
                                                     create_command_subscriptions,
                                                     create_leg_services, create_tare_service,
                                                     SAFETY, STOP_RULE_PARAMS,
                                                     STOP_RULE_SOURCES, TARE, TARE_PARAMS,
                                                     TARE_SOURCES, tare_diagnostics)
from bitnaza_drivers.mock.mock_robot import (fault_conflict, MockRobot, MockRobotSettings,
                                             SimClock)
from bitnaza_drivers.mock.physics import RobotSimulator
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.in_process import create_linked_publisher
from bitnaza_msgs_py.messages import (build_cylinder_state, build_diagnostic_status,
                                      build_foot_trajectory, build_imu_from_rpy,
                                      build_leg_forces, build_rpy, diagnostic_level, Level)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for

__all__ = ['clock_message', 'MockHardwareNode', 'SimClock', 'TABLE']

MOCK = 'mock'           # the table's source: the core's MockRobotSettings


def _imu_row(key: str, description: str, unit: str, low: float = 0.0) -> Param:
    return Param(f'imu.{key}', f'IMU model: {description}', unit, low, 1e4,
                 field=f'{MOCK}.physics.imu.{key}', read_only=True)


# The mock robot's parameters, both faces (``config/mock_hardware.yaml``): defaults from the
# core's MockRobotSettings (physics: SimulationParameters, its IMU: ImuNoiseParameters;
# faults: FaultInjection), and the stop rules and the tare shared with leg_can_driver.
MOCK_PARAMS: Tuple[Param, ...] = (
    Param('course', 'terrain course: a name (flat, parallel, separated, rough) or a YAML path',
          field=f'{MOCK}.course', read_only=True),
    Param('speed_m_per_s', 'forward speed along the course', 'm/s', 0.0, 3.0,
          field=f'{MOCK}.physics.speed_m_per_s', read_only=True),
    Param('start_delay_s', 'stand still this long (simulated) before driving', 's', 0.0,
          3600.0, field=f'{MOCK}.physics.start_delay_s', read_only=True),
    Param('drive_after_enable', 'hold the robot until the legs are first enabled, then '
          'stand start_delay_s and drive', field=f'{MOCK}.drive_after_enable', read_only=True),
    Param('seed', 'seed of the sensor noise and of rough ground', '', 0, 2 ** 31 - 1,
          field=f'{MOCK}.seed', read_only=True),
    Param('force_rate_hz', 'force loop and physics timer rate', 'Hz', 10.0, 2000.0,
          field=f'{MOCK}.force_rate_hz', read_only=True),
    Param('imu_rate_hz', 'IMU output rate', 'Hz', 1.0, 400.0,
          field=f'{MOCK}.physics.imu.rate_hz', read_only=True),
    Param('foot_trajectory_rate_hz', 'preset foot trajectory rate', 'Hz', 1.0, 1000.0,
          field=f'{MOCK}.foot_trajectory_rate_hz', read_only=True),
    Param('real_time_factor', 'simulated seconds per wall second', '1', 0.01, 100.0,
          field=f'{MOCK}.real_time_factor', read_only=True),
    Param('sim_time', 'be the clock of the graph: publish /clock, step the physics by exactly '
          'real_time_factor / force_rate_hz per tick and stamp and time everything on that '
          'clock (run the other nodes with use_sim_time); false: step by the wall time since '
          'the last tick', field=f'{MOCK}.sim_time', read_only=True),
    Param('auto_enable', 'enable the legs as soon as every force sensor is fresh (otherwise '
          'wait for /legs/enable)', field=f'{MOCK}.auto_enable', read_only=True),
    Param('force_noise_stddev_n', 'force sensor white noise', 'N', 0.0, 1000.0,
          field=f'{MOCK}.physics.force_noise_stddev_n', read_only=True),
    Param('force_bias_stddev_n', 'spread of the force sensor biases', 'N', 0.0, 1000.0,
          field=f'{MOCK}.physics.force_bias_stddev_n', read_only=True),
    _imu_row('angle_white_stddev_rad', 'roll/pitch/yaw white noise', 'rad'),
    _imu_row('angle_bias_stddev_rad', 'spread of the constant roll/pitch bias', 'rad'),
    _imu_row('angle_markov_stddev_rad', 'roll/pitch Gauss-Markov error', 'rad'),
    _imu_row('angle_markov_time_constant_s', 'time constant of the roll/pitch Gauss-Markov '
             'error', 's', low=1e-3),
    _imu_row('yaw_bias_stddev_rad', 'spread of the constant yaw bias', 'rad'),
    _imu_row('gyro_noise_density_rad_per_s_sqrt_hz', 'gyroscope noise density',
             'rad/s/sqrt(Hz)'),
    _imu_row('gyro_bias_stddev_rad_per_s', 'spread of the gyroscope bias', 'rad/s'),
    _imu_row('accel_noise_density_m_per_s2_sqrt_hz', 'accelerometer noise density',
             'm/s^2/sqrt(Hz)'),
    _imu_row('accel_bias_stddev_m_per_s2', 'spread of the accelerometer bias', 'm/s^2'),
    Param('cylinder_time_constant_s', 'rod velocity lag', 's', 1e-4, 10.0,
          field=f'{MOCK}.physics.cylinder_time_constant_s', read_only=True),
    Param('max_substep_s', 'largest physics integration step', 's', 1e-5, 0.05,
          field=f'{MOCK}.physics.max_substep_s', read_only=True),
)
NODE_PARAMS: Tuple[Param, ...] = (
    Param('diagnostics_period_s', 'diagnostics publishing period', 's', 0.05, 60.0,
          default=1.0, read_only=True),
)
# Live: set and cleared while the mock runs (ros2 param set /mock_hardware fault.<name> ...).
FAULT_PARAMS: Tuple[Param, ...] = (
    Param('fault.force_silent_leg', 'leg whose force sensor is silent (0 = none)', '', 0,
          contract.LEG_COUNT, field=f'{MOCK}.faults.force_silent_leg'),
    Param('fault.force_stuck_leg', 'leg whose force sensor repeats its last value '
          '(0 = none)', '', 0, contract.LEG_COUNT, field=f'{MOCK}.faults.force_stuck_leg'),
    Param('fault.imu_silent', 'the IMU publishes nothing (unplugged)',
          field=f'{MOCK}.faults.imu_silent'),
    Param('fault.drive_fault_leg', 'leg whose drive is in fault: its cylinder freezes and '
          'every leg stops (0 = none)', '', 0, contract.LEG_COUNT,
          field=f'{MOCK}.faults.drive_fault_leg'),
    Param('fault.heartbeat_lost_leg', 'leg whose drive heartbeat is lost: every leg stops '
          '(0 = none)', '', 0, contract.LEG_COUNT, field=f'{MOCK}.faults.heartbeat_lost_leg'),
)
TABLE = ParameterTable({MOCK: MockRobotSettings(), **STOP_RULE_SOURCES, **TARE_SOURCES},
                       [*MOCK_PARAMS, *STOP_RULE_PARAMS, *TARE_PARAMS, *NODE_PARAMS,
                        *FAULT_PARAMS])


def declare_mock_parameters(p: ParameterSet) -> Dict[str, object]:
    """
    Declare the mock robot's parameters (:data:`TABLE`; both faces share the file).

    :param p: the node's parameter set (``finish()`` is left to the caller)
    :returns: the declared values
    """
    values = p.declare_table(TABLE)
    p.add_check(check_stop_rules)
    p.add_check(check_tare)
    p.add_check(lambda v: fault_conflict(v['fault.force_silent_leg'],
                                         v['fault.force_stuck_leg']))
    return values


CLOCK_TOPIC = '/clock'   # rosgraph_msgs/Clock, what use_sim_time follows
# Reliable keep-last 1: matches rclpy's best-effort /clock subscription and reliable tools.
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


def clock_message(now_ns: int) -> ClockMsg:
    """Return the /clock message of ``now_ns``."""
    msg = ClockMsg()
    msg.clock.sec, msg.clock.nanosec = divmod(int(now_ns), 1_000_000_000)
    return msg


def steady_clock() -> Clock:
    """Return a steady clock for the mock's own timers (never waits for /clock)."""
    return Clock(clock_type=ClockType.STEADY_TIME)


def follow_own_clock(node: Node) -> None:
    """
    With ``sim_time``: make ``node`` follow ``/clock`` (``use_sim_time``) and keep it so.

    The node publishes the clock itself and hears it back, so ``node.get_clock()`` (used by
    the shared command intake and anything stamping on the node clock) tells the same time
    as the simulator; turning ``use_sim_time`` off later is refused with a reason.
    """
    node.set_parameters([Parameter('use_sim_time', value=True)])

    def keep(parameters) -> SetParametersResult:
        for p in parameters:
            if p.name == 'use_sim_time' and p.value is not True:
                return SetParametersResult(
                    successful=False, reason='use_sim_time must stay true while the mock '
                    'publishes the simulated clock (sim_time is true)')
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(keep)


def warn_if_clockless(node: Node) -> None:
    """Warn when ``use_sim_time`` is set but this mock does not publish ``/clock``."""
    if node.get_parameter('use_sim_time').value:
        node.get_logger().warning(
            'use_sim_time is true but sim_time is false: this mock does not publish /clock; '
            'set sim_time:=true (or nodes on this clock wait for another /clock source)')


class ClockFace:
    """A mock face's side of the simulated clock: ``/clock`` and the stamps."""

    def __init__(self, node: Node, robot: MockRobot) -> None:
        """Publish ``robot``'s simulated clock from ``node`` (nothing without sim_time)."""
        self._node = node
        self._sim_clock = robot.clock
        self._pub = None
        if self._sim_clock is not None:
            follow_own_clock(node)
            self._pub = node.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
            self._pub.publish(clock_message(self._sim_clock.now_ns))
        else:
            warn_if_clockless(node)

    def publish(self, clock_ns: Optional[int]) -> None:
        """Publish a tick's advanced clock (None: no simulated clock)."""
        if self._pub is not None and clock_ns is not None:
            self._pub.publish(clock_message(clock_ns))

    def stamp(self):
        """Return the stamp of now: the simulated clock, else the node clock."""
        if self._sim_clock is not None:
            return Time(nanoseconds=self._sim_clock.now_ns).to_msg()
        return self._node.get_clock().now().to_msg()


class MockHardwareNode(Node):
    """The mock robot: publishes what the drivers publish, obeys what they obey."""

    def __init__(self, simulator: Optional[RobotSimulator] = None, **kwargs) -> None:
        """
        Create the node.

        :param simulator: a ready simulator (tests); None builds one from the parameters
            (``course``, ``speed_m_per_s``, ``seed``, noise, ...), which a given simulator
            makes irrelevant
        :param kwargs: forwarded to :class:`rclpy.node.Node`
        """
        super().__init__('mock_hardware', **kwargs)
        self.params = ParameterSet(self, on_change=self._apply)
        values = declare_mock_parameters(self.params)
        built = TABLE.build(values)
        settings = cast(MockRobotSettings, built[MOCK])
        self.robot = MockRobot(settings, simulator=simulator,
                               safety=cast(SafetyConfig, built[SAFETY]),
                               tare=cast(TareConfig, built[TARE]))
        robot = self.robot
        imu = robot.simulator.params.imu
        # The IMU message's covariances: the model's numbers, never 0 (0 means unknown).
        self._imu_stddev = (max(imu.orientation_stddev_rad(), 1e-6),
                            max(imu.gyro_stddev_rad_per_s(), 1e-6),
                            max(imu.accel_stddev_m_per_s2(), 1e-6))
        # The driver's first hop of the loop, linked in bringup's process as the driver's is.
        self._force_pub = create_linked_publisher(self, JointState, contract.LEGS_FORCE.name,
                                                  qos_for(contract.LEGS_FORCE))
        self._state_pub = create_linked_publisher(self, JointState,
                                                  contract.LEGS_CYLINDER_STATE.name,
                                                  qos_for(contract.LEGS_CYLINDER_STATE))
        self._foot_pub = self.create_publisher(JointState, contract.LEGS_FOOT_TRAJECTORY.name,
                                               qos_for(contract.LEGS_FOOT_TRAJECTORY))
        self._imu_pub = self.create_publisher(Imu, contract.IMU_DATA.name,
                                              qos_for(contract.IMU_DATA))
        self._rpy_pub = self.create_publisher(Vector3Stamped, contract.IMU_RPY.name,
                                              qos_for(contract.IMU_RPY))
        self._clock_face = ClockFace(self, robot)
        create_command_subscriptions(self, self._on_command, self._count_bad_command)
        create_leg_services(self, self._enable, self._quick_stop, self._recover)
        create_tare_service(self, self.tare, lambda: self.supervisor.enabled)
        self._diag = DiagnosticsPublisher(self)
        # The node's own timers run on the steady clock: with use_sim_time a ROS-time timer
        # would wait for the /clock this node itself publishes.
        wall = steady_clock()
        self._wall_timers = [
            self.create_timer(robot.period_s, self._tick, clock=wall),
            self.create_timer(values['diagnostics_period_s'], self._publish_diag, clock=wall)]
        if robot.clock is None:     # on the simulated clock the tick publishes when due
            self._wall_timers += [
                self.create_timer(1.0 / settings.physics.imu.rate_hz, self._publish_imu,
                                  clock=wall),
                self.create_timer(1.0 / settings.foot_trajectory_rate_hz,
                                  self._publish_foot_trajectory, clock=wall)]
        self.params.finish()        # every attribute exists: inject the start-up faults
        self.get_logger().info(
            f'mock robot on course {robot.simulator.course.name!r} at '
            f'{robot.simulator.params.speed_m_per_s} m/s, physics at {settings.force_rate_hz} '
            f'Hz x {settings.real_time_factor} real time'
            f'{" on the simulated clock (/clock)" if robot.clock else ""}; legs '
            f'{"enable automatically" if settings.auto_enable else "wait for /legs/enable"}')

    def _apply(self, values: Dict[str, object]) -> None:
        built = TABLE.build(values)
        self.robot.set_safety(cast(SafetyConfig, built[SAFETY]), cast(TareConfig, built[TARE]))
        self.robot.set_faults(cast(MockRobotSettings, built[MOCK]).faults)

    # -- the core's state, read by tests and tools ------------------------------------------
    @property
    def simulator(self) -> RobotSimulator:
        """Return the core's simulator."""
        return self.robot.simulator

    @property
    def supervisor(self) -> LegSafetySupervisor:
        """Return the core's stop rules (the CAN driver's supervisor)."""
        return cast(LegSafetySupervisor, self.robot.supervisor)

    @property
    def tare(self) -> ForceTare:
        """Return the core's force-sensor tare, whose offsets are subtracted before publishing."""
        return cast(ForceTare, self.robot.tare)

    @property
    def last_decision(self) -> Optional[SafetyDecision]:
        """Return the supervisor's decision of the last tick (None before the first)."""
        return self.robot.last_decision

    @property
    def sim_clock(self) -> Optional[SimClock]:
        """Return the simulated clock (None unless ``sim_time``)."""
        return self.robot.clock

    @property
    def stats(self) -> Dict[str, int]:
        """Return the counters (ticks, overruns, commands, bad_commands, imu_samples, ...)."""
        return self.robot.stats

    def now_s(self) -> float:
        """Return the time of the stop rules [s]: the simulated clock, else monotonic."""
        return self.robot.now_s()

    # -- callbacks ------------------------------------------------------------------------
    # The shared intake and services hand over a monotonic receive time; the mock's stop
    # rules run on the core's clock (the simulated one with sim_time), so it is not used.
    def _on_command(self, leg: int, velocity_m_per_s: float, *_receive_time) -> None:
        self.robot.command(leg, velocity_m_per_s)

    def _count_bad_command(self, *_details) -> None:
        self.robot.count_bad_command()

    def _enable(self, on: bool, *_receive_time) -> Tuple[bool, str]:
        return self.robot.set_enabled(on)

    def _quick_stop(self, *_receive_time) -> None:
        self.robot.quick_stop()

    def _recover(self, *_receive_time) -> None:
        self.robot.recover()

    # -- the cycle ------------------------------------------------------------------------
    def _tick(self) -> None:
        self.tick()

    def tick(self) -> None:
        """Run one cycle of the core now and publish what it sensed (the timer's callback)."""
        tick = self.robot.tick(time.monotonic())
        self._clock_face.publish(tick.clock_ns)
        for event in tick.events:
            self.get_logger().info(event)
        sim = self.robot.simulator
        stamp = self._clock_face.stamp()
        # Published minus the tare's offsets; the stop rules judged the raw values.
        self._force_pub.publish(build_leg_forces(stamp, self.tare.corrected(tick.forces_n)))
        self._state_pub.publish(build_cylinder_state(stamp, sim.rod_extension_m().tolist(),
                                                     sim.rod_velocity_m_per_s().tolist()))
        if tick.imu_due:
            self._publish_imu()
        if tick.foot_due:
            self._publish_foot_trajectory()

    def _publish_imu(self) -> None:
        if not self.robot.imu_plugged:
            return
        reading = self.robot.imu_sample()
        stamp = self._clock_face.stamp()
        angle, gyro, accel = self._imu_stddev
        self._imu_pub.publish(build_imu_from_rpy(
            stamp, reading.roll_rad, reading.pitch_rad, reading.yaw_rad,
            reading.angular_velocity_rad_per_s, reading.linear_acceleration_m_per_s2,
            orientation_stddev_rad=angle, angular_velocity_stddev_rad_per_s=gyro,
            linear_acceleration_stddev_m_per_s2=accel))
        self._rpy_pub.publish(build_rpy(stamp, reading.roll_rad, reading.pitch_rad,
                                        reading.yaw_rad))

    def _publish_foot_trajectory(self) -> None:
        extension, rate = self.robot.foot_trajectory()
        self._foot_pub.publish(build_foot_trajectory(self._clock_face.stamp(), extension.tolist(),
                                                     rate.tolist()))

    def status(self) -> Tuple[Level, str]:
        """
        Return the diagnostic level and message of the mock's legs.

        Waiting is not an error: before the first tick and while waiting for ``/legs/enable``
        (or, enabled, for the first command) the level is WARN or OK; ERROR means a quick
        stop (a stream that was flowing stopped, a stop request) or a latched fault.
        """
        status = self.robot.legs_status()
        return diagnostic_level(status.fault, status.degraded), status.message

    def diagnostics(self) -> List:
        """Return the node's DiagnosticStatus list."""
        robot = self.robot
        level, message = self.status()
        values = robot.state_values()
        values.update({
            'clock_s': f'{robot.now_s():.3f}' if robot.clock is not None else '',
            'bad_commands': robot.stats['bad_commands'], 'commands': robot.stats['commands'],
            'enabled': self.supervisor.enabled, **tare_diagnostics(self.tare)})
        return [build_diagnostic_status('mock_hardware', level, message, values,
                                        hardware_id='mock')]

    def _publish_diag(self) -> None:
        self._diag.publish(self.diagnostics())


def main(args=None) -> int:
    """Run the mock robot."""
    return run_node(MockHardwareNode, args=args)


if __name__ == '__main__':
    sys.exit(main())
