"""
The ``mock_hardware`` node: the simulated BITNAZA behind the drivers' topic face.

Thin: the physics is :class:`bitnaza_drivers.mock.physics.RobotSimulator`, the stop rules are the
CAN driver's :class:`bitnaza_drivers.legs.leg_safety.LegSafetySupervisor`. A timer at
``force_rate_hz`` feeds the supervisor, steps the physics by the wall time since the last tick
times ``real_time_factor`` (``tick_step_s``: the world does not wait for a late computer)
with the velocities it allows, and publishes
``/legs/force`` (NaN effort for an invalid sensor) and ``/legs/cylinder_state``; a timer at
``imu_rate_hz`` publishes ``/imu/data`` and ``/imu/rpy`` (MTi-300 model); another publishes
``/legs/foot_trajectory`` (terrain knowledge). It consumes ``/leg_<i>/cylinder_command`` and
serves ``/legs/enable``, ``/legs/stop`` and ``/legs/recover`` like the CAN driver.

Faults are injected with the live ``fault.*`` parameters: a silent or stuck force sensor,
a silent IMU, a drive fault (the cylinder freezes; the supervisor stops every leg) and a lost
drive heartbeat (the supervisor stops every leg).

With ``sim_time: true`` the node is the graph's clock: every tick advances a simulated clock
by a fixed step (``real_time_factor / force_rate_hz``), publishes it on ``/clock``, steps the
physics by exactly that step and stamps every message with it; the IMU and the foot
trajectory are published when due on that clock, and the stop rules run on it. A starved
process then slows simulated time instead of starving the controllers (which follow
``/clock`` with ``use_sim_time``). The node's own timers always run on the steady clock.
"""
import math
import sys
import time
from dataclasses import fields
from typing import Dict, Optional, Tuple

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState

from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig
from bitnaza_drivers.legs.operator_interface import (create_command_subscriptions,
                                                     create_leg_services,
                                                     declare_safety_parameters, safety_config)
from bitnaza_drivers.mock.courses import CourseError, load_course
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_drivers.mock.sensor_models import ImuNoiseParameters, RateGate
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import (build_cylinder_state, build_diagnostic_status,
                                      build_foot_trajectory, build_imu_from_rpy,
                                      build_leg_forces, build_rpy)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.qos import qos_for

IMU_KEYS = ('angle_white_stddev_rad', 'angle_bias_stddev_rad', 'angle_markov_stddev_rad',
            'angle_markov_time_constant_s', 'yaw_bias_stddev_rad',
            'gyro_noise_density_rad_per_s_sqrt_hz', 'gyro_bias_stddev_rad_per_s',
            'accel_noise_density_m_per_s2_sqrt_hz', 'accel_bias_stddev_m_per_s2')
IMU_UNITS = {'rad': 'rad', 's': 's', 'rad_per_s_sqrt_hz': 'rad/s/sqrt(Hz)',
             'rad_per_s': 'rad/s', 'm_per_s2_sqrt_hz': 'm/s^2/sqrt(Hz)', 'm_per_s2': 'm/s^2'}


def _imu_unit(key: str) -> str:
    for suffix in sorted(IMU_UNITS, key=len, reverse=True):
        if key.endswith('_' + suffix):
            return IMU_UNITS[suffix]
    return '1'


def declare_mock_parameters(p: ParameterSet) -> None:
    """
    Declare the mock robot's parameters (both faces share ``mock_hardware.yaml``).

    :param p: the node's parameter set (``finish()`` is left to the caller)
    """
    p.declare_string('course', 'flat', 'terrain course: a name (flat, parallel, '
                     'separated, rough) or a YAML path', read_only=True)
    p.declare_float('speed_m_per_s', 0.3, 'forward speed along the course', 'm/s',
                    0.0, 3.0, read_only=True)
    p.declare_float('start_delay_s', 0.0, 'stand still this long (simulated) before '
                    'driving', 's', 0.0, 3600.0, read_only=True)
    p.declare_bool('drive_after_enable', False, 'hold the robot until the legs are first '
                   'enabled, then stand start_delay_s and drive', read_only=True)
    p.declare_int('seed', 0, 'seed of the sensor noise and of rough ground', 0,
                  2 ** 31 - 1, read_only=True)
    p.declare_float('force_rate_hz', 250.0, 'force loop and physics timer rate', 'Hz',
                    10.0, 2000.0, read_only=True)
    p.declare_float('imu_rate_hz', 20.0, 'IMU output rate', 'Hz', 1.0, 400.0,
                    read_only=True)
    p.declare_float('foot_trajectory_rate_hz', 50.0, 'preset foot trajectory rate', 'Hz',
                    1.0, 1000.0, read_only=True)
    p.declare_float('real_time_factor', 1.0, 'simulated seconds per wall second', '1',
                    0.01, 100.0, read_only=True)
    p.declare_bool('sim_time', False, 'be the clock of the graph: publish /clock, step the '
                   'physics by exactly real_time_factor / force_rate_hz per tick and stamp '
                   'and time everything on that clock (run the other nodes with '
                   'use_sim_time); false: step by the wall time since the last tick',
                   read_only=True)
    p.declare_bool('auto_enable', False, 'enable the legs as soon as every force sensor '
                   'is fresh (otherwise wait for /legs/enable)', read_only=True)
    p.declare_float('force_noise_stddev_n', 5.0, 'force sensor white noise', 'N',
                    0.0, 1000.0, read_only=True)
    p.declare_float('force_bias_stddev_n', 0.0, 'spread of the force sensor biases', 'N',
                    0.0, 1000.0, read_only=True)
    defaults = ImuNoiseParameters()
    for key in IMU_KEYS:
        p.declare_float(f'imu.{key}', getattr(defaults, key), f'IMU model {key}',
                        _imu_unit(key), 1e-3 if key.endswith('constant_s') else 0.0,
                        1e4, read_only=True)
    p.declare_float('cylinder_time_constant_s', 0.02, 'rod velocity lag', 's',
                    1e-4, 10.0, read_only=True)
    p.declare_float('max_substep_s', 0.004, 'largest physics integration step', 's',
                    1e-5, 0.05, read_only=True)
    # The stop rules, with the CAN driver's names and defaults.
    declare_safety_parameters(p)
    p.declare_float('diagnostics_period_s', 1.0, 'diagnostics publishing period', 's',
                    0.05, 60.0, read_only=True)
    # Fault injection (live).
    p.declare_int('fault.force_silent_leg', 0, 'leg whose force sensor is silent '
                  '(0 = none)', 0, 6)
    p.declare_int('fault.force_stuck_leg', 0, 'leg whose force sensor repeats its last '
                  'value (0 = none)', 0, 6)
    p.declare_bool('fault.imu_silent', False, 'the IMU publishes nothing (unplugged)')
    p.declare_int('fault.drive_fault_leg', 0, 'leg whose drive is in fault: its cylinder '
                  'freezes and every leg stops (0 = none)', 0, 6)
    p.declare_int('fault.heartbeat_lost_leg', 0, 'leg whose drive heartbeat is lost: '
                  'every leg stops (0 = none)', 0, 6)
    p.add_check(lambda v: 'stroke_min_m must be < stroke_max_m'
                if v['stroke_min_m'] >= v['stroke_max_m'] else None)
    p.add_check(lambda v: 'force_silent_leg and force_stuck_leg must differ'
                if v['fault.force_silent_leg'] and
                v['fault.force_silent_leg'] == v['fault.force_stuck_leg'] else None)


MAX_TICK_STEPS = 12      # the longest physics step of one tick, in tick periods
HOLD_S = 1e9             # start delay while the robot waits for its legs to be enabled
CLOCK_TOPIC = '/clock'   # rosgraph_msgs/Clock, what use_sim_time follows
# Reliable keep-last 1: matches rclpy's best-effort /clock subscription and reliable tools.
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
SIM_CLOCK_START_S = 1.0  # the simulated clock's first value: no message is stamped 0


class SimClock:
    """
    The simulated clock of ``sim_time``: integer nanoseconds, a fixed step per tick.

    ROS-free; :meth:`advance` is called once per tick. Integer nanoseconds keep hours of
    ticks exact (no float drift between the physics step and the published clock).
    """

    def __init__(self, step_s: float, start_s: float = SIM_CLOCK_START_S) -> None:
        """
        Create a clock at ``start_s`` that advances ``step_s`` per tick.

        :raises ValueError: a step that is not finite and > 0 or rounds to 0 ns
        """
        step_ns = round(step_s * 1e9) if step_s == step_s and abs(step_s) < 1e6 else 0
        if step_ns <= 0:
            raise ValueError(f'sim clock step must be > 0, got {step_s!r} s')
        self.step_ns = int(step_ns)
        self.now_ns = int(round(start_s * 1e9))

    @property
    def step_s(self) -> float:
        """Return the step per tick [s]."""
        return self.step_ns * 1e-9

    @property
    def now_s(self) -> float:
        """Return the current time [s]."""
        return self.now_ns * 1e-9

    def advance(self) -> int:
        """Advance one step; return the new time [ns]."""
        self.now_ns += self.step_ns
        return self.now_ns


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


def start_when_enabled(node, enabled: bool) -> None:
    """With ``drive_after_enable``: start the course clock the first time ``enabled``."""
    if enabled and node.params.values['drive_after_enable'] and not node.driving_scheduled:
        node.simulator.schedule_start(float(node.params.values['start_delay_s']))
        node.driving_scheduled = True
        node.get_logger().info('legs enabled: driving in '
                               f"{node.params.values['start_delay_s']:.1f} s")


def tick_step_s(now_s: float, last_tick_s: Optional[float], period_s: float,
                sim_dt_s: float) -> Tuple[float, bool]:
    """
    Return the physics step of a tick [s] and whether the tick came late.

    The world does not wait for the computer: the step is the wall time since the last tick
    (scaled by sim_dt_s / period_s, the real-time factor), so a late tick sees the plant a
    late controller would see on the robot; a stall longer than MAX_TICK_STEPS periods is
    cut short (the simulated world pauses) to keep the integration accurate.
    """
    if last_tick_s is None:
        return sim_dt_s, False
    elapsed = now_s - last_tick_s
    return (min(elapsed, MAX_TICK_STEPS * period_s) * sim_dt_s / period_s,
            elapsed > 1.5 * period_s)


def begin_tick(face, wall_s: float) -> float:
    """
    Start one tick of either mock face; return the physics step to take [s].

    Counts a late tick in ``face.stats['overruns']``; with sim time the step is the fixed
    one, whatever the wall time did, and the advanced clock is published on /clock.
    """
    dt, late = tick_step_s(wall_s, face._last_tick_s, face._period_s, face._sim_dt_s)
    face.stats['overruns'] += int(late)
    face._last_tick_s = wall_s
    if face.sim_clock is not None:
        dt = face.sim_clock.step_s
        face._clock_pub.publish(clock_message(face.sim_clock.advance()))
    return dt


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
        p = ParameterSet(self, on_change=self._apply)
        self.params = p
        declare_mock_parameters(p)
        v = p.values
        self.supervisor = LegSafetySupervisor(self._safety_config(v))
        self.simulator = simulator if simulator is not None else self._build_simulator(v)
        self.stats: Dict[str, float] = dict(ticks=0, overruns=0, bad_commands=0,
                                            enable_requests=0, imu_samples=0, commands=0)
        self.last_decision = None
        self.ever_enabled = False
        self._auto_enable_pending = bool(v['auto_enable'])
        p.finish()          # applies the fault parameters to the simulator
        self._period_s = 1.0 / v['force_rate_hz']
        self._sim_dt_s = v['real_time_factor'] / v['force_rate_hz']
        # sim_time: this node is the clock; otherwise the stop rules run on monotonic time.
        self.sim_clock: Optional[SimClock] = SimClock(self._sim_dt_s) if v['sim_time'] \
            else None
        if self.sim_clock is not None:
            self._sim_dt_s = self.sim_clock.step_s
            follow_own_clock(self)
        else:
            warn_if_clockless(self)
        self._forces = np.zeros(contract.LEG_COUNT)
        self.driving_scheduled = False
        self._allowed_velocities: Tuple[float, ...] = (0.0,) * contract.LEG_COUNT
        self._force_pub = self.create_publisher(JointState, contract.LEGS_FORCE.name,
                                                qos_for(contract.LEGS_FORCE))
        self._state_pub = self.create_publisher(JointState, contract.LEGS_CYLINDER_STATE.name,
                                                qos_for(contract.LEGS_CYLINDER_STATE))
        self._foot_pub = self.create_publisher(JointState, contract.LEGS_FOOT_TRAJECTORY.name,
                                               qos_for(contract.LEGS_FOOT_TRAJECTORY))
        self._imu_pub = self.create_publisher(Imu, contract.IMU_DATA.name,
                                              qos_for(contract.IMU_DATA))
        self._rpy_pub = self.create_publisher(Vector3Stamped, contract.IMU_RPY.name,
                                              qos_for(contract.IMU_RPY))
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS) \
            if self.sim_clock is not None else None
        create_command_subscriptions(self, self._on_command, self._count_bad_command)
        create_leg_services(self, self._enable, self._quick_stop, self._recover)
        self._diag = DiagnosticsPublisher(self)
        self._wall_start_s = time.monotonic()
        self._last_tick_s: Optional[float] = None
        # The node's own timers run on the steady clock: with use_sim_time a ROS-time timer
        # would wait for the /clock this node itself publishes.
        wall = steady_clock()
        self._timer = self.create_timer(self._period_s, self._tick, clock=wall)
        self._imu_gate: Optional[RateGate] = None
        self._foot_gate: Optional[RateGate] = None
        if self.sim_clock is None:
            self._imu_timer = self.create_timer(1.0 / v['imu_rate_hz'], self._publish_imu,
                                                clock=wall)
            self._foot_timer = self.create_timer(1.0 / v['foot_trajectory_rate_hz'],
                                                 self._publish_foot_trajectory, clock=wall)
        else:       # due on the simulated clock, published from the tick
            self._imu_gate = RateGate(v['imu_rate_hz'], self.sim_clock.now_s)
            self._foot_gate = RateGate(v['foot_trajectory_rate_hz'], self.sim_clock.now_s)
            self._clock_pub.publish(clock_message(self.sim_clock.now_ns))
        self._diag_timer = self.create_timer(v['diagnostics_period_s'], self._publish_diag,
                                             clock=wall)
        self.get_logger().info(
            f'mock robot on course {self.simulator.course.name!r} at '
            f'{self.simulator.params.speed_m_per_s} m/s, physics at {v["force_rate_hz"]} Hz '
            f'x {v["real_time_factor"]} real time'
            f'{" on the simulated clock (/clock)" if self.sim_clock else ""}; legs '
            f'{"enable automatically" if v["auto_enable"] else "wait for /legs/enable"}')

    # -- set-up ---------------------------------------------------------------------------
    @staticmethod
    def _safety_config(v: Dict[str, object]) -> SafetyConfig:
        return safety_config(v)

    @staticmethod
    def _build_simulator(v: Dict[str, object]) -> RobotSimulator:
        imu_fields = {f.name for f in fields(ImuNoiseParameters)}
        imu = ImuNoiseParameters(rate_hz=float(v['imu_rate_hz']),
                                 **{k: float(v[f'imu.{k}']) for k in IMU_KEYS
                                    if k in imu_fields})
        params = SimulationParameters(
            speed_m_per_s=float(v['speed_m_per_s']),
            start_delay_s=HOLD_S if v['drive_after_enable'] else float(v['start_delay_s']),
            cylinder_time_constant_s=float(v['cylinder_time_constant_s']),
            max_substep_s=float(v['max_substep_s']),
            force_noise_stddev_n=float(v['force_noise_stddev_n']),
            force_bias_stddev_n=float(v['force_bias_stddev_n']), imu=imu)
        try:
            course = load_course(str(v['course']), seed=int(v['seed']))
        except CourseError as exc:
            raise ValueError(f'course: {exc}') from exc
        return RobotSimulator(params, course, seed=int(v['seed']))

    def _apply(self, values: Dict[str, object]) -> None:
        if not hasattr(self, 'simulator'):
            return
        self.supervisor.config = self._safety_config(values)
        sim = self.simulator
        sim.force_model.clear_faults()
        if values['fault.force_silent_leg']:
            sim.set_force_sensor_fault(int(values['fault.force_silent_leg']), 'silent')
        if values['fault.force_stuck_leg']:
            sim.set_force_sensor_fault(int(values['fault.force_stuck_leg']), 'stuck')
        faulted = int(values['fault.drive_fault_leg'])
        for leg in contract.LEG_NUMBERS:
            sim.set_drive_fault(leg, leg == faulted)

    # -- time -----------------------------------------------------------------------------
    def now_s(self) -> float:
        """Return the time of the stop rules [s]: the simulated clock, else monotonic."""
        return self.sim_clock.now_s if self.sim_clock is not None else time.monotonic()

    def _stamp(self):
        if self.sim_clock is not None:
            return Time(nanoseconds=self.sim_clock.now_ns).to_msg()
        return self.get_clock().now().to_msg()

    # -- callbacks ------------------------------------------------------------------------
    # The shared intake and services hand over a monotonic receive time; the mock's stop
    # rules run on its own clock (the simulated one with sim_time), so it is replaced here.
    def _on_command(self, leg: int, velocity_m_per_s: float, *_receive_time) -> None:
        self.supervisor.command(leg, velocity_m_per_s, self.now_s())
        self.stats['commands'] += 1

    def _count_bad_command(self, *_details) -> None:
        self.stats['bad_commands'] += 1

    def _enable(self, on: bool, *_receive_time) -> Tuple[bool, str]:
        self.stats['enable_requests'] += 1
        return self.supervisor.set_enabled(on, self.now_s())

    def _quick_stop(self, *_receive_time) -> None:
        self.supervisor.quick_stop(self.now_s())

    def _recover(self, *_receive_time) -> None:
        self.supervisor.recover(self.now_s())

    # -- the cycle ------------------------------------------------------------------------
    def _tick(self) -> None:
        dt = begin_tick(self, time.monotonic())
        now = self.now_s()
        sim = self.simulator
        v = self.params.values
        sup = self.supervisor
        if v['fault.drive_fault_leg']:
            sup.drive_fault(int(v['fault.drive_fault_leg']), 'injected (fault.drive_fault_leg)')
        if v['fault.heartbeat_lost_leg']:
            sup.heartbeat_lost(int(v['fault.heartbeat_lost_leg']))
        # As a CAN cycle does: the drives ran the last decision's velocities over the elapsed
        # interval; then the sensors answer; then the supervisor decides the next interval
        # (sense before decide: a late tick does not make this tick's samples look stale).
        sim.step(dt, self._allowed_velocities)
        forces = sim.force_sample(out=self._forces)
        silent = sim.force_model.silent
        for leg, force in zip(contract.LEG_NUMBERS, forces.tolist()):
            if not silent[leg - 1]:       # a silent sensor sends nothing: it goes stale
                # The value too: the supervisor's range and stuck rules apply to it, as on
                # the CAN driver.
                finite = math.isfinite(force)
                sup.force_sample(leg, finite, now, force_n=force if finite else None)
        for leg, extension in zip(contract.LEG_NUMBERS, sim.rod_extension_m().tolist()):
            sup.rod_position(leg, extension)
        decision = sup.evaluate(now)
        self.last_decision = decision
        self._allowed_velocities = decision.velocities_m_per_s
        self.ever_enabled = self.ever_enabled or sup.enabled
        start_when_enabled(self, sup.enabled)
        if self._auto_enable_pending:
            ok, _ = sup.set_enabled(True, now)
            self._auto_enable_pending = not ok
            if ok:
                self.get_logger().info('legs enabled automatically')
        stamp = self._stamp()
        self._force_pub.publish(build_leg_forces(stamp, forces.tolist()))
        self._state_pub.publish(build_cylinder_state(stamp, sim.rod_extension_m().tolist(),
                                                     sim.rod_velocity_m_per_s().tolist()))
        if self._imu_gate is not None and self._imu_gate.due(now):
            self._publish_imu()
        if self._foot_gate is not None and self._foot_gate.due(now):
            self._publish_foot_trajectory()
        self.stats['ticks'] += 1

    def _publish_imu(self) -> None:
        if self.params.values['fault.imu_silent']:
            return
        reading = self.simulator.imu_sample()
        stamp = self._stamp()
        p = self.simulator.params.imu
        angle_stddev = (p.angle_white_stddev_rad ** 2 + p.angle_bias_stddev_rad ** 2
                        + p.angle_markov_stddev_rad ** 2) ** 0.5
        self._imu_pub.publish(build_imu_from_rpy(
            stamp, reading.roll_rad, reading.pitch_rad, reading.yaw_rad,
            reading.angular_velocity_rad_per_s, reading.linear_acceleration_m_per_s2,
            orientation_stddev_rad=max(angle_stddev, 1e-6),
            angular_velocity_stddev_rad_per_s=max(
                p.gyro_noise_density_rad_per_s_sqrt_hz * (p.rate_hz / 2.0) ** 0.5, 1e-6),
            linear_acceleration_stddev_m_per_s2=max(
                p.accel_noise_density_m_per_s2_sqrt_hz * (p.rate_hz / 2.0) ** 0.5, 1e-6)))
        self._rpy_pub.publish(build_rpy(stamp, reading.roll_rad, reading.pitch_rad,
                                        reading.yaw_rad))
        self.stats['imu_samples'] += 1

    def _publish_foot_trajectory(self) -> None:
        extension, rate = self.simulator.foot_trajectory()
        self._foot_pub.publish(build_foot_trajectory(self._stamp(), extension.tolist(),
                                                     rate.tolist()))

    def status(self) -> Tuple[str, str]:
        """
        Return the diagnostic level and message of the mock's legs.

        Waiting is not an error: before the first tick and while waiting for ``/legs/enable``
        (or, enabled, for the first command) the level is WARN or OK; ERROR means a quick
        stop (a stream that was flowing stopped, a stop request) or a latched fault.
        """
        decision = self.last_decision
        if decision is None:
            return 'WARN', 'starting: no tick yet'
        if decision.quick_stop or self.supervisor.faults():
            return 'ERROR', '; '.join(decision.reasons[:4]) or 'stopped'
        if decision.enabled:
            if not self.stats['commands']:
                return 'OK', 'enabled: waiting for the first command'
            return 'OK', '; '.join(decision.reasons[:4]) if decision.reasons else 'moving'
        if decision.stop_all and decision.reasons[:1] != ['not enabled']:
            return 'WARN', 'stopping: ' + '; '.join(decision.reasons[:4])
        waiting = 'waiting for /legs/enable' if not self.ever_enabled else 'disabled'
        if self._auto_enable_pending:
            waiting = 'waiting to enable automatically (every force sensor fresh)'
        return 'WARN', waiting

    def diagnostics(self) -> list:
        """Return the node's DiagnosticStatus list."""
        sim = self.simulator
        s = self.stats
        level, message = self.status()
        wall_s = max(1e-9, time.monotonic() - self._wall_start_s)
        v = self.params.values
        return [build_diagnostic_status('mock_hardware', level, message, {
            'course': sim.course.name, 'sim_time_s': f'{sim.time_s:.3f}',
            'clock': 'sim (/clock)' if self.sim_clock is not None else 'wall',
            'clock_s': f'{self.now_s():.3f}' if self.sim_clock is not None else '',
            'x_m': f'{sim.x_m:.3f}', 'roll_rad': f'{sim.roll_rad:.5f}',
            'pitch_rad': f'{sim.pitch_rad:.5f}', 'heave_m': f'{sim.heave_m:.4f}',
            'in_contact': ','.join(str(int(c)) for c in sim.in_contact()),
            'sim_per_wall': f'{sim.time_s / wall_s:.3f}', 'ticks': s['ticks'],
            'overruns': s['overruns'], 'bad_commands': s['bad_commands'],
            'commands': s['commands'],
            'rejected_commands': sim.rejected_commands, 'imu_samples': s['imu_samples'],
            'enabled': self.supervisor.enabled,
            'faults': ','.join(f'{k}={v[k]}' for k in sorted(v) if k.startswith('fault.')
                               and v[k])}, hardware_id='mock')]

    def _publish_diag(self) -> None:
        self._diag.publish(self.diagnostics())


def main(args=None) -> int:
    """Run the mock robot."""
    return run_node(MockHardwareNode, args=args)


if __name__ == '__main__':
    sys.exit(main())
