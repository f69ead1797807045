"""MockHardwareNode in one process: topics and rates, enable, commands, stop rules, faults."""
import math
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState
from std_srvs.srv import SetBool, Trigger

from bitnaza_drivers.courses import load_course
from bitnaza_drivers.mock_hardware_node import MockHardwareNode
from bitnaza_drivers.physics import RobotSimulator
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import (build_cylinder_command, parse_imu, parse_leg_forces,
                                      seconds_from_time)
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched

pytestmark = pytest.mark.ros


class Harness:
    """The node under test, a probe node and one executor."""

    def __init__(self, context, overrides=(), simulator=None):
        params = [Parameter(k, value=v) for k, v in overrides]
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

    def spin(self, duration_s, velocity_m_per_s=None):
        """Spin for ``duration_s``; publish commands at ~50 Hz when a velocity is given."""
        deadline = time.monotonic() + duration_s
        next_command = 0.0
        while time.monotonic() < deadline:
            if velocity_m_per_s is not None and time.monotonic() >= next_command:
                stamp = self.node.get_clock().now().to_msg()
                for leg, pub in zip(contract.LEG_NUMBERS, self.command_pubs):
                    pub.publish(build_cylinder_command(stamp, leg, velocity_m_per_s))
                next_command = time.monotonic() + 0.02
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
    start = time.monotonic()
    h.spin(1.5)
    elapsed = time.monotonic() - start
    force_rate = len(h.got['force']) / elapsed
    imu_rate = len(h.got['imu']) / elapsed
    # Two shared cores: generous bounds, the nominal rates are 250 and 20 Hz.
    assert 120.0 < force_rate < 280.0, force_rate
    assert 12.0 < imu_rate < 23.0, imu_rate
    assert len(h.got['rpy']) >= 0.8 * len(h.got['imu'])
    assert len(h.got['foot']) / elapsed > 25.0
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
