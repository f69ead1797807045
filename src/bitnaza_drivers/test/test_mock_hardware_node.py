"""
MockHardwareNode in one process: topics and rates, enable, commands, stop rules, faults.

The harness runs the mock on its simulated clock (``sim_time``) unless a test asks for wall
time: its ``spin(duration)`` lasts ``duration`` of the mock's clock, so the stop rules'
windows are exact however loaded the machine is. The wall-time tests say so.
"""
import gc
import math
import os
import time
import tracemalloc
from dataclasses import fields

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState
from std_srvs.srv import SetBool, Trigger

from bitnaza_drivers.legs.leg_safety import SafetyConfig
from bitnaza_drivers.mock.courses import load_course
from bitnaza_drivers.mock.mock_hardware_node import (clock_message, MockHardwareNode, SimClock,
                                                     TABLE)
from bitnaza_drivers.mock.mock_robot import FaultInjection, MockRobotSettings
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import (build_cylinder_command, parse_imu, parse_leg_forces,
                                      seconds_from_time)
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.param_fuzz import fuzz_parameters
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched

pytestmark = pytest.mark.ros

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..', '..'))


class Harness:
    """The node under test, a probe node and one executor."""

    def __init__(self, context, overrides=(), simulator=None, sim_time=True):
        overrides = dict([('sim_time', sim_time), *overrides])
        params = [Parameter(k, value=v) for k, v in overrides.items()]
        self.node = MockHardwareNode(simulator=simulator, context=context,
                                     parameter_overrides=params)
        self.probe = rclpy.create_node('mock_probe', context=context)
        self.executor = make_executor('single', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.got = {name: [] for name in ('imu', 'rpy', 'force', 'state', 'foot', 'diag')}
        p = self.probe
        subs = [
            p.create_subscription(Imu, contract.IMU_DATA.name, self.got['imu'].append,
                                  qos_for(contract.IMU_DATA)),
            p.create_subscription(Vector3Stamped, contract.IMU_RPY.name,
                                  self.got['rpy'].append, qos_for(contract.IMU_RPY)),
            p.create_subscription(JointState, contract.LEGS_FORCE.name,
                                  self.got['force'].append, qos_for(contract.LEGS_FORCE)),
            p.create_subscription(JointState, contract.LEGS_CYLINDER_STATE.name,
                                  self.got['state'].append,
                                  qos_for(contract.LEGS_CYLINDER_STATE)),
            p.create_subscription(JointState, contract.LEGS_FOOT_TRAJECTORY.name,
                                  self.got['foot'].append,
                                  qos_for(contract.LEGS_FOOT_TRAJECTORY)),
            p.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                  self.got['diag'].append, qos_for(contract.DIAGNOSTICS)),
        ]
        self.command_pubs = [p.create_publisher(JointState, contract.cylinder_command_topic(i),
                                                qos_for(contract.CYLINDER_COMMAND))
                             for i in contract.LEG_NUMBERS]
        assert wait_for_matched(self.executor, subs + self.command_pubs, 10.0)
        self.enable = p.create_client(SetBool, contract.LEGS_ENABLE.name)
        self.stop = p.create_client(Trigger, contract.LEGS_STOP.name)
        self.recover = p.create_client(Trigger, contract.LEGS_RECOVER.name)
        for client in (self.enable, self.stop, self.recover):
            assert client.wait_for_service(timeout_sec=10.0)

    def now(self):
        """Return the mock's stop-rule time [s] (simulated with sim_time, else monotonic)."""
        return self.node.now_s()

    def spin(self, duration_s, velocity_m_per_s=None):
        """
        Spin ``duration_s`` of the mock's clock; command at 50 Hz of it if a velocity is given.

        On the simulated clock a starved machine makes this take longer in wall time (up to
        20 times plus 5 s), never shorter in the mock's time.
        """
        deadline = self.now() + duration_s
        wall_deadline = time.monotonic() + 20.0 * duration_s + 5.0
        next_command = -1.0
        while self.now() < deadline and time.monotonic() < wall_deadline:
            if velocity_m_per_s is not None and self.now() >= next_command:
                stamp = self.node.get_clock().now().to_msg()
                for leg, pub in zip(contract.LEG_NUMBERS, self.command_pubs):
                    pub.publish(build_cylinder_command(stamp, leg, velocity_m_per_s))
                next_command = self.now() + 0.02
            self.executor.spin_once(timeout_sec=0.005)

    def call(self, client, request, velocity_m_per_s=None):
        future = client.call_async(request)
        deadline = time.monotonic() + 5.0
        while not future.done() and time.monotonic() < deadline:
            self.spin(0.01, velocity_m_per_s)
        assert future.done()
        return future.result()

    def set_parameter(self, name, value):
        result = self.node.set_parameters([Parameter(name, value=value)])[0]
        assert result.successful, result.reason

    def extension(self):
        return self.node.simulator.rod_extension_m()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


@pytest.fixture
def harness(ros_context):
    h = Harness(ros_context)
    yield h
    h.close()


def test_publishes_the_driver_topics_with_names_units_and_rates(harness):
    h = harness
    for received in h.got.values():
        received.clear()
    start = h.now()
    h.spin(1.5)
    elapsed = h.now() - start           # of the mock's simulated clock
    force_rate = len(h.got['force']) / elapsed
    imu_rate = len(h.got['imu']) / elapsed
    # The nominal rates are 250 and 20 Hz of the mock's clock; the margin is for samples a
    # starved probe drops (best-effort sensor QoS).
    assert 200.0 < force_rate < 255.0, force_rate
    assert 16.0 < imu_rate < 21.5, imu_rate
    assert len(h.got['rpy']) >= 0.8 * len(h.got['imu'])
    assert 40.0 < len(h.got['foot']) / elapsed < 51.5
    assert h.got['diag'], 'no diagnostics'
    force = h.got['force'][-1]
    assert list(force.name) == list(contract.LEG_NAMES)
    forces = np.array(parse_leg_forces(force))
    assert forces == pytest.approx([712.86] * 6, abs=30.0)       # N, m g / 6 + noise
    state = h.got['state'][-1]
    assert list(state.name) == list(contract.LEG_NAMES)
    assert list(state.position) == pytest.approx([0.080] * 6)     # m, working extension
    assert list(state.velocity) == pytest.approx([0.0] * 6)
    imu = parse_imu(h.got['imu'][-1])
    assert h.got['imu'][-1].header.frame_id == contract.IMU_FRAME_ID
    assert imu.linear_acceleration_m_per_s2[2] == pytest.approx(9.81, abs=0.05)
    assert abs(imu.roll_rad) < math.radians(1.0) and abs(imu.pitch_rad) < math.radians(1.0)
    assert imu.orientation_valid
    rpy = h.got['rpy'][-1].vector
    assert abs(rpy.x) < math.radians(1.0)
    foot = h.got['foot'][-1]
    assert list(foot.position) == pytest.approx([0.080] * 6)
    stamps = [seconds_from_time(m.header.stamp) for m in h.got['force']]
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))
    status = h.got['diag'][-1].status[0]
    assert status.name == 'mock_hardware'
    assert status.level == b'\x01' and 'waiting for /legs/enable' in status.message


def test_nothing_moves_until_enabled_then_commands_move_the_rods(harness):
    h = harness
    h.spin(0.4, velocity_m_per_s=0.05)
    assert h.extension() == pytest.approx([0.080] * 6)          # not enabled: nothing moves
    response = h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.05)
    assert response.success, response.message
    h.spin(0.5, velocity_m_per_s=0.05)
    moved = h.extension() - 0.080
    assert (moved > 0.015).all() and (moved < 0.030).all()      # ~0.05 m/s for ~0.5 s
    assert h.node.last_decision.enabled
    # Stop commanding: the command goes stale and every leg stops.
    h.spin(0.4)
    assert h.node.last_decision.stop_all
    assert any('stale' in r for r in h.node.last_decision.reasons)
    held = h.extension()
    h.spin(0.2)
    assert h.extension() == pytest.approx(held, abs=1e-4)
    assert h.node.simulator.rod_velocity_m_per_s() == pytest.approx([0.0] * 6, abs=1e-4)


def test_silent_force_sensor_publishes_nan_and_stops_every_leg(harness):
    h = harness
    assert h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.02).success
    h.spin(0.3, velocity_m_per_s=0.02)
    assert h.node.last_decision.enabled
    h.set_parameter('fault.force_silent_leg', 3)
    h.got['force'].clear()
    h.spin(0.3, velocity_m_per_s=0.02)
    efforts = np.array(parse_leg_forces(h.got['force'][-1]))
    assert math.isnan(efforts[2]) and np.isfinite(np.delete(efforts, 2)).all()
    assert h.node.last_decision.stop_all
    assert any('leg_3' in r for r in h.node.last_decision.reasons)
    held = h.extension()
    h.spin(0.2, velocity_m_per_s=0.02)
    assert h.extension() == pytest.approx(held, abs=1e-4)
    # Enabling is refused while the sensor is silent; allowed again once it is back.
    assert not h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.02).success
    h.set_parameter('fault.force_silent_leg', 0)
    h.spin(0.1, velocity_m_per_s=0.02)
    assert h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.02).success


def test_drive_fault_and_stop_service_stop_all_legs_until_recovered(ros_context):
    sim = RobotSimulator(course=load_course('flat'), seed=4)
    h = Harness(ros_context, overrides=[('auto_enable', True)], simulator=sim)
    try:
        assert h.node.simulator is sim
        h.spin(0.4, velocity_m_per_s=0.02)
        assert h.node.last_decision.enabled                      # auto_enable
        assert (h.extension() > 0.082).all()
        h.set_parameter('fault.drive_fault_leg', 2)
        h.spin(0.2, velocity_m_per_s=0.02)
        decision = h.node.last_decision
        assert decision.stop_all and decision.quick_stop
        assert any('drive fault' in r for r in decision.reasons)
        assert sim.drive_faults()[1]
        # Latched: clearing the fault is not enough, recover then enable.
        h.set_parameter('fault.drive_fault_leg', 0)
        assert not h.call(h.enable, SetBool.Request(data=True), 0.02).success
        assert h.call(h.recover, Trigger.Request(), 0.02).success
        assert h.call(h.enable, SetBool.Request(data=True), 0.02).success
        h.spin(0.2, velocity_m_per_s=0.02)
        assert h.node.last_decision.enabled
        assert h.call(h.stop, Trigger.Request(), 0.02).success
        h.spin(0.1, velocity_m_per_s=0.02)
        assert h.node.last_decision.quick_stop
        h.set_parameter('fault.heartbeat_lost_leg', 5)
        assert h.call(h.recover, Trigger.Request(), 0.02).success
        h.spin(0.05, velocity_m_per_s=0.02)
        reply = h.call(h.enable, SetBool.Request(data=True), 0.02)
        assert not reply.success and 'heartbeat' in reply.message
    finally:
        h.close()


def test_imu_unplug_silences_the_imu_topics(harness):
    h = harness
    h.set_parameter('fault.imu_silent', True)
    h.spin(0.1)
    h.got['imu'].clear()
    h.got['force'].clear()
    h.spin(0.5)
    assert h.got['imu'] == [] and len(h.got['force']) > 30


def test_bad_commands_are_counted_not_fatal(harness):
    h = harness
    msg = JointState(name=['leg_9'], velocity=[0.1])
    h.command_pubs[0].publish(msg)
    assert wait_for(h.executor, lambda: h.node.stats['bad_commands'] >= 1, 3.0)


def test_invalid_parameters_are_rejected(ros_context):
    with pytest.raises(ValueError):
        MockHardwareNode(context=ros_context,
                         parameter_overrides=[Parameter('course', value='no_such_course')])
    node = MockHardwareNode(context=ros_context)
    try:
        result = node.set_parameters([Parameter('fault.force_silent_leg', value=7)])[0]
        assert not result.successful
        result = node.set_parameters([Parameter('stroke_min_m', value=0.159)])[0]
        assert not result.successful
    finally:
        node.destroy_node()


# -- sim time (/clock) ------------------------------------------------------------------------
STEP_S = 0.004          # 1 / force_rate_hz at real_time_factor 1


def _sim_harness(ros_context, overrides=()):
    h = Harness(ros_context, overrides=overrides, sim_time=True)
    h.clock = []
    h.probe.create_subscription(ClockMsg, '/clock', h.clock.append, 10)
    assert wait_for(h.executor, lambda: len(h.clock) > 5, 5.0), 'no /clock'
    return h


def _ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_sim_time_publishes_clock_and_steps_a_fixed_amount_per_tick(ros_context):
    h = _sim_harness(ros_context)
    try:
        node = h.node
        assert node.get_parameter('use_sim_time').value is True
        for received in h.got.values():
            received.clear()
        h.clock.clear()
        ticks0, sim0 = node.stats['ticks'], node.simulator.time_s
        h.spin(1.5)
        ticks = node.stats['ticks'] - ticks0
        assert ticks > 100
        # The physics moved exactly one fixed step per tick, whatever the wall time did.
        assert node.simulator.time_s - sim0 == pytest.approx(ticks * STEP_S, abs=1e-9)
        clock = [_ns(m.clock) for m in h.clock]
        assert len(clock) > 50
        steps = np.diff(clock)
        assert (steps > 0).all() and (steps % 4_000_000 == 0).all(), steps[:10]
        # Every message is stamped on the simulated clock: forces on every tick, the IMU
        # every 50 ms and the foot trajectory every 20 ms of simulated time.
        force = [_ns(m.header.stamp) for m in h.got['force']]
        assert set(force) <= set(range(clock[0] - 40_000_000, clock[-1] + 8_000_000,
                                       4_000_000))
        imu = np.diff([_ns(m.header.stamp) for m in h.got['imu']])
        assert len(imu) > 5 and (imu % 4_000_000 == 0).all()
        assert (np.abs(imu - 50_000_000) <= 4_000_000).all(), imu
        foot = np.diff([_ns(m.header.stamp) for m in h.got['foot']])
        assert len(foot) > 20 and (np.abs(foot - 20_000_000) <= 4_000_000).all(), foot
        # The stop rules and the node clock tell the simulated time.
        assert node.now_s() == pytest.approx(node.sim_clock.now_ns * 1e-9)
        assert node.get_clock().ros_time_is_active
        assert abs(node.get_clock().now().nanoseconds - node.sim_clock.now_ns) <= 50_000_000
        status = node.diagnostics()[0]
        assert {kv.key: kv.value for kv in status.values}['clock'] == 'sim (/clock)'
        # use_sim_time cannot be turned off while the mock is the clock.
        result = node.set_parameters([Parameter('use_sim_time', value=False)])[0]
        assert not result.successful and 'sim_time' in result.reason
    finally:
        h.close()


def _stall(h, stall_s):
    """Starve the whole process for ``stall_s`` (nothing spins, no command is sent)."""
    time.sleep(stall_s)
    h.spin(0.1, velocity_m_per_s=0.01)


def test_sim_time_a_starved_process_slows_simulated_time_instead_of_stopping(ros_context):
    h = _sim_harness(ros_context)
    try:
        assert h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.01).success
        h.spin(0.3, velocity_m_per_s=0.01)
        assert h.node.last_decision.enabled
        sim_before, ticks_before = h.node.simulator.time_s, h.node.stats['ticks']
        _stall(h, 0.6)          # six command timeouts of wall time
        decision = h.node.last_decision
        assert decision.enabled and not decision.stop_all, decision.reasons
        assert h.node.stats['overruns'] >= 1             # the stall is still counted
        advanced = h.node.simulator.time_s - sim_before
        assert advanced == pytest.approx((h.node.stats['ticks'] - ticks_before) * STEP_S,
                                         abs=1e-9)
        assert advanced < 0.3       # the 0.6 s stall cost no simulated time
    finally:
        h.close()


def test_wall_time_the_same_stall_trips_the_command_timeout(ros_context):
    h = Harness(ros_context, sim_time=False)  # the contrast: on wall time the world goes on
    try:
        _wall_stall_trips(h)
    finally:
        h.close()


def _wall_stall_trips(h):
    assert h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.01).success
    h.spin(0.3, velocity_m_per_s=0.01)
    assert h.node.last_decision.enabled
    _stall(h, 0.6)
    decision = h.node.last_decision
    assert decision.stop_all and any('command stale' in r for r in decision.reasons), \
        decision.reasons


def test_sim_clock_is_exact_and_refuses_a_zero_step():
    clock = SimClock(0.004)
    assert clock.now_ns == 1_000_000_000            # SIM_CLOCK_START_S: never stamp 0
    for _ in range(900_000):                        # an hour at 250 Hz
        clock.advance()
    assert clock.now_ns == 1_000_000_000 + 900_000 * 4_000_000
    assert clock_message(clock.now_ns).clock.sec == 3601
    for bad in (0.0, -0.004, 1e-12, float('nan'), float('inf')):
        with pytest.raises(ValueError):
            SimClock(bad)


# -- diagnostics: waiting is not an error -----------------------------------------------------
def test_diagnostics_waiting_is_warn_or_ok_and_a_stop_is_error(ros_context):
    h = Harness(ros_context, overrides=[('diagnostics_period_s', 0.05)])
    levels = {b'\x00': 'OK', b'\x01': 'WARN', b'\x02': 'ERROR'}

    def published(velocity_m_per_s=None):
        """Return (level, message) of the next /diagnostics, commanding while waiting."""
        h.got['diag'].clear()
        deadline = time.monotonic() + 5.0
        while not h.got['diag'] and time.monotonic() < deadline:
            h.spin(0.01, velocity_m_per_s)
        assert h.got['diag'], 'no diagnostics'
        status = h.got['diag'][-1].status[0]
        return levels[status.level], status.message

    try:
        h.spin(0.3)
        assert published() == ('WARN', 'waiting for /legs/enable')
        assert h.call(h.enable, SetBool.Request(data=True)).success
        h.spin(0.2)
        assert published() == ('OK', 'enabled: waiting for the first command')
        h.spin(0.3, velocity_m_per_s=0.01)
        assert published(velocity_m_per_s=0.01) == ('OK', 'moving')
        h.spin(0.4)                     # the commands stop: a flowing stream stopped
        level, message = published()
        assert level == 'ERROR' and 'command stale' in message, message
        # Disabled on purpose after recovering: WARN again, not ERROR.
        assert h.call(h.recover, Trigger.Request()).success
        assert h.call(h.enable, SetBool.Request(data=True)).success
        assert h.call(h.enable, SetBool.Request(data=False)).success
        h.spin(0.1)
        assert published() == ('WARN', 'disabled')
    finally:
        h.close()


def test_diagnostics_before_the_first_tick_are_a_warning(ros_context):
    node = MockHardwareNode(context=ros_context)
    try:
        assert node.status() == ('WARN', 'starting: no tick yet')
        assert node.diagnostics()[0].level == b'\x01'
    finally:
        node.destroy_node()


# -- bounded buffers -------------------------------------------------------------------------
def test_nothing_grows_per_tick(ros_context):
    """Thousands of ticks (enabled, commanded, IMU due, faults toggled) keep memory flat."""
    node = MockHardwareNode(context=ros_context, parameter_overrides=[
        Parameter('sim_time', value=True), Parameter('course', value='rough'),
        Parameter('drive_after_enable', value=True)])
    robot = node.robot
    try:
        def run(ticks):
            for i in range(ticks):
                for leg in contract.LEG_NUMBERS:
                    robot.command(leg, 0.01 if (i // 500) % 2 else -0.01)
                node.tick()
                if i % 250 == 0:
                    node.diagnostics()
        for _ in range(3):
            node.tick()
        assert robot.set_enabled(True)[0]
        run(2000)
        node.set_parameters([Parameter('fault.force_stuck_leg', value=2)])
        run(500)                    # 2 s: the stuck rule stops the legs
        assert any('force stuck' in r for r in node.last_decision.reasons)
        node.set_parameters([Parameter('fault.force_stuck_leg', value=0)])
        run(5)
        robot.recover()
        assert robot.set_enabled(True)[0]
        # A leak of one float per tick would be ~190 kB over the 8 000 measured ticks;
        # caches and free lists settle in the first 3 000 traced ticks and do not grow after.
        tracemalloc.start()
        try:
            run(3000)
            # A full collection empties CPython's free lists (tuples, floats, ...): a free list
            # that filled between the snapshots read as growth (up to 2000 six-tuples,
            # 172 kB) without any object kept.
            gc.collect()
            first = tracemalloc.take_snapshot()
            run(8000)               # 32 s of simulated time
            gc.collect()
            second = tracemalloc.take_snapshot()
        finally:
            tracemalloc.stop()
        diff = second.compare_to(first, 'lineno')
        growth = sum(s.size_diff for s in diff)
        assert node.last_decision.enabled, node.last_decision.reasons
        assert node.stats['imu_samples'] >= 13500 // 12.5 - 2
        assert node.simulator.x_m > 3.0           # it really drove the rough course
        assert growth < 96 * 1024, [str(s) for s in diff[:5]]
    finally:
        node.destroy_node()


# -- force plausibility on the topic face (the CAN driver's rules, leg_safety) -------------
def test_stuck_force_sensor_stops_every_leg(harness):
    h = harness
    assert h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.01).success
    h.spin(0.3, velocity_m_per_s=0.01)
    assert h.node.last_decision.enabled
    h.set_parameter('fault.force_stuck_leg', 4)
    h.spin(0.25, velocity_m_per_s=0.01)          # stuck for less than force_stuck_time_s
    assert h.node.last_decision.enabled, h.node.last_decision.reasons
    h.got['force'].clear()
    h.spin(0.6, velocity_m_per_s=0.01)
    decision = h.node.last_decision
    assert decision.stop_all
    assert any(r.startswith('leg_4') and 'force stuck' in r for r in decision.reasons), \
        decision.reasons
    stuck = {parse_leg_forces(m)[3] for m in h.got['force']}
    assert len(stuck) == 1                         # the value really repeated
    assert not h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.01).success


def test_force_outside_the_rated_range_stops_every_leg(harness):
    h = harness
    assert h.call(h.enable, SetBool.Request(data=True), velocity_m_per_s=0.01).success
    h.spin(0.3, velocity_m_per_s=0.01)
    assert h.node.last_decision.enabled
    sim = h.node.simulator
    real = sim.force_sample

    def overloaded(out=None):
        forces = real(out=out)
        forces[0] = 20000.0                          # +20 kN on leg 1
        return forces
    sim.force_sample = overloaded
    h.spin(0.2, velocity_m_per_s=0.01)
    decision = h.node.last_decision
    assert decision.stop_all
    assert any(r.startswith('leg_1') and 'range' in r for r in decision.reasons), \
        decision.reasons
    held = h.extension()
    h.spin(0.2, velocity_m_per_s=0.01)
    assert h.extension() == pytest.approx(held, abs=1e-4)


# -- parameter fuzz through the real services --------------------------------------------------
def _finite(values):
    return all(math.isfinite(v) for v in values)


@pytest.mark.parametrize('sim_time,seed', [(False, 1), (True, 2)])
def test_parameter_fuzz_survives_answers_and_publishes_only_finite_values(
        ros_context, sim_time, seed):
    """
    Random sets of every parameter through ``/mock_hardware/set_parameters``.

    Tiny, huge, boundary, out-of-range, non-finite and wrongly typed values; between the
    cases the legs are kept enabled and commanded. The node must survive and answer, keep
    ticking, and publish finite values only (NaN effort only for a leg that was made silent),
    rods inside the stroke and no faster than the cylinders' top speed.
    """
    h = Harness(ros_context, overrides=[('sim_time', sim_time), ('course', 'rough')])
    try:
        node = h.node
        silent_legs = set()
        direction = [1.0]

        def check():
            v = node.params.values
            if v['fault.force_silent_leg']:
                silent_legs.add(int(v['fault.force_silent_leg']))
            for msg in h.got['force']:
                for leg, effort in zip(contract.LEG_NUMBERS, msg.effort):
                    if not math.isfinite(effort) and leg not in silent_legs:
                        return f'leg_{leg} force {effort} (never silent)'
            for msg in h.got['state']:
                if not (_finite(msg.position) and _finite(msg.velocity)):
                    return f'non-finite cylinder state {list(msg.position)}'
                if not all(-1e-9 <= p <= 0.160 + 1e-9 for p in msg.position):
                    return f'rod outside the stroke: {list(msg.position)}'
                if not all(abs(x) <= 0.3 + 1e-9 for x in msg.velocity):
                    return f'rod faster than the top speed: {list(msg.velocity)}'
            for msg in h.got['imu']:
                values = [msg.orientation.x, msg.orientation.y, msg.orientation.z,
                          msg.orientation.w, msg.angular_velocity.x, msg.angular_velocity.y,
                          msg.angular_velocity.z, msg.linear_acceleration.x,
                          msg.linear_acceleration.y, msg.linear_acceleration.z]
                if not _finite(values):
                    return f'non-finite IMU sample {values}'
            for msg in h.got['foot']:
                if not (_finite(msg.position) and _finite(msg.velocity)):
                    return 'non-finite foot trajectory'
            for key in ('force', 'state', 'imu', 'foot', 'rpy', 'diag'):
                h.got[key].clear()      # checked: keep the probe's buffers small
            sim = node.simulator
            if not _finite([sim.roll_rad, sim.pitch_rad, sim.heave_m, sim.x_m]):
                return 'non-finite simulator state'
            # Keep the legs moving: command, and re-enable after a stop (refusals are fine).
            if node.stats['ticks'] % 200 < 8:
                direction[0] = -direction[0]
            stamp = node.get_clock().now().to_msg()
            for leg, pub in zip(contract.LEG_NUMBERS, h.command_pubs):
                pub.publish(build_cylinder_command(stamp, leg, 0.2 * direction[0]))
            if not node.supervisor.enabled:
                h.enable.call_async(SetBool.Request(data=True))
            return None

        ticks_before = node.stats['ticks']
        report = fuzz_parameters(h.executor, node, cases=150, seed=seed, check=check)
        assert report.exceptions == [], report.exceptions[:3]
        assert report.failures == [], report.failures[:5]
        assert report.unanswered == 0
        assert report.accepted > 10 and report.rejected > 10, str(report)
        assert node.stats['ticks'] > ticks_before + 100          # it kept ticking
        h.spin(0.2)
        assert h.got['force'], 'no force samples after the fuzz'
    finally:
        h.close()


# -- one parameter table: defaults from the core, in the docs, the file trimmed ---------------
def _comparable(settings):
    """Return the settings as plain values (the leg geometry's numpy arrays left out)."""
    physics = {f.name: getattr(settings.physics, f.name) for f in fields(settings.physics)
               if f.name != 'geometry'}
    return {**{f.name: getattr(settings, f.name) for f in fields(settings)}, 'physics': physics}


def test_parameter_defaults_come_from_the_core_dataclasses():
    defaults = TABLE.defaults()
    physics = SimulationParameters()
    core = MockRobotSettings()
    assert defaults['speed_m_per_s'] == physics.speed_m_per_s
    assert defaults['start_delay_s'] == physics.start_delay_s
    assert defaults['imu_rate_hz'] == physics.imu.rate_hz
    assert defaults['imu.angle_bias_stddev_rad'] == physics.imu.angle_bias_stddev_rad
    assert defaults['force_noise_stddev_n'] == physics.force_noise_stddev_n
    assert defaults['max_substep_s'] == physics.max_substep_s
    assert defaults['force_rate_hz'] == core.force_rate_hz
    assert defaults['course'] == core.course and defaults['seed'] == core.seed
    assert defaults['fault.force_stuck_leg'] == 0 and defaults['fault.imu_silent'] is False
    assert defaults['command_timeout_s'] == SafetyConfig().command_timeout_s
    # The values map back onto the core's (nested) dataclasses.
    built = TABLE.build(defaults)
    assert _comparable(built['mock']) == _comparable(core)
    assert built['safety'] == SafetyConfig()
    changed = TABLE.build({**defaults, 'imu_rate_hz': 100.0, 'fault.drive_fault_leg': 3,
                           'cylinder_time_constant_s': 0.05})['mock']
    assert changed.physics.imu.rate_hz == 100.0
    assert changed.physics.cylinder_time_constant_s == 0.05
    assert changed.faults == FaultInjection(drive_fault_leg=3)


def test_the_node_declares_every_row_of_the_table(ros_context):
    node = MockHardwareNode(context=ros_context)
    try:
        names = set(node.list_parameters([], 0).names)
        assert names - set(TABLE.names) == {'use_sim_time', 'start_type_description_service'}
        for row in TABLE:
            assert node.get_parameter(row.name).value == row.default, row.name
            descriptor = node.describe_parameters([row.name])[0]
            assert descriptor.read_only == row.param.read_only, row.name
    finally:
        node.destroy_node()


def test_docs_show_the_parameter_table():
    with open(os.path.join(TOP, 'docs', 'mock_robot.md'), encoding='utf-8') as handle:
        doc = handle.read()
    assert TABLE.markdown() in doc, 'docs/mock_robot.md: paste TABLE.markdown() again'


# What a run is expected to choose: kept in the file even where it equals the default.
RUN_CHOICES = ('course', 'speed_m_per_s', 'start_delay_s', 'drive_after_enable', 'seed',
               'sim_time', 'auto_enable')


def test_the_parameter_file_holds_only_run_choices_and_changed_values():
    with open(os.path.join(TOP, 'config', 'mock_hardware.yaml'), encoding='utf-8') as handle:
        values = yaml.safe_load(handle)['mock_hardware']['ros__parameters']
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update({f'{key}.{k}': v for k, v in value.items()})
        else:
            flat[key] = value
    copies = [k for k, v in flat.items() if k in TABLE and v == TABLE.row(k).default
              and k not in RUN_CHOICES and not k.startswith('fault.')]
    assert copies == [], f'mock_hardware.yaml repeats defaults: {copies}'
    assert set(flat) <= set(TABLE.names)
