"""posture_planner node, launch-free: probes feed /imu/data and /legs/force."""
import math
import os

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState

from bitnaza_msgs_py import contract, messages, robot
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched
from bitnaza_posture.posture_planner_node import PosturePlannerNode

pytestmark = pytest.mark.ros
SHARE = robot.STATIC_LEG_FORCE_N
LEFT, RIGHT = [0, 4, 5], [1, 2, 3]


class _Rig:
    """The node under test, a probe node and one executor."""

    def __init__(self, context, overrides=()):
        self.node = PosturePlannerNode(context=context, parameter_overrides=list(overrides))
        self.probe = rclpy.create_node('probe', context=context)
        self.executor = make_executor('single', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.imu = self.probe.create_publisher(Imu, contract.IMU_DATA.name,
                                               qos_for(contract.IMU_DATA))
        self.force = self.probe.create_publisher(JointState, contract.LEGS_FORCE.name,
                                                 qos_for(contract.LEGS_FORCE))
        self.ref = self.probe.create_publisher(Vector3Stamped, contract.POSTURE_REFERENCE.name,
                                               qos_for(contract.POSTURE_REFERENCE))
        self.received = []
        self.diagnostics = []
        self.probe.create_subscription(JointState, contract.LEGS_FORCE_DESIRED.name,
                                       self.received.append,
                                       qos_for(contract.LEGS_FORCE_DESIRED))
        self.probe.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                       self.diagnostics.append, qos_for(contract.DIAGNOSTICS))
        assert wait_for_matched(self.executor, [self.imu, self.force, self.ref], 10.0)

    def send_imu(self, roll=0.0, pitch=0.0, rates=(0.0, 0.0, 0.0)):
        self.imu.publish(messages.build_imu_from_rpy(1.0, roll, pitch, 0.0, rates,
                                                     [0.0, 0.0, robot.GRAVITY_M_PER_S2]))

    def spin(self, seconds):
        wait_for(self.executor, lambda: False, seconds)

    def last_forces(self):
        return np.array(messages.parse_leg_forces(self.received[-1]))

    def levels(self):
        return [s.level for a in self.diagnostics for s in a.status
                if s.name == 'posture_planner']

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


def test_force_desired_per_force_sample_sum_and_sign(ros_context):
    rig = _Rig(ros_context, [Parameter('rate_hz', value=5.0)])
    try:
        rig.send_imu()
        assert wait_for(rig.executor, lambda: rig.node._planner.status(0.0).imu_received, 5.0)
        stamps = []
        for k in range(20):
            stamp = 100.0 + 0.004 * k
            stamps.append(stamp)
            rig.force.publish(messages.build_leg_forces(stamp, [SHARE] * 6))
            rig.spin(0.01)
        assert wait_for(rig.executor, lambda: len(rig.received) >= 15, 5.0)
        answered = [messages.seconds_from_time(m.header.stamp) for m in rig.received]
        assert sum(any(abs(a - s) < 1e-6 for s in stamps) for a in answered) >= 15
        forces = rig.last_forces()
        assert forces.sum() == pytest.approx(6 * SHARE, abs=1.0)
        # Positive roll (left side up): the right legs must push harder.
        deadline_ok = False
        for k in range(150):
            if k % 10 == 0:
                rig.send_imu(roll=math.radians(2.0))
            rig.force.publish(messages.build_leg_forces(101.0 + 0.01 * k, [SHARE] * 6))
            rig.spin(0.01)
            if rig.received and (rig.last_forces()[RIGHT].sum()
                                 - rig.last_forces()[LEFT].sum()) > 30.0:
                deadline_ok = True
                break
        assert deadline_ok, rig.last_forces()
        assert rig.last_forces().min() >= 100.0
    finally:
        rig.close()


def _set(rig, name, value):
    client = rig.probe.create_client(SetParameters, '/posture_planner/set_parameters')
    assert client.wait_for_service(timeout_sec=10.0)
    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    future = client.call_async(request)
    assert wait_for(rig.executor, future.done, 10.0)
    return future.result().results[0]


def test_reference_via_parameter_service_and_topic(ros_context):
    rig = _Rig(ros_context)
    try:
        result = _set(rig, 'reference.roll_rad', 0.05)
        assert result.successful, result.reason
        assert rig.node._planner.reference[0] == pytest.approx(0.05)
        result = _set(rig, 'reference.roll_rad', 0.5)
        assert not result.successful and 'reference.roll_rad' in result.reason
        result = _set(rig, 'force_min_n', 900.0)     # above the static share
        assert not result.successful and 'static share' in result.reason
        result = _set(rig, 'law', 'magic')
        assert not result.successful and 'not one of' in result.reason
        msg = Vector3Stamped()
        msg.vector.x, msg.vector.y = -0.02, 0.03
        rig.ref.publish(msg)
        assert wait_for(rig.executor,
                        lambda: rig.node._planner.reference == pytest.approx((-0.02, 0.03)),
                        5.0)
        bad = Vector3Stamped()
        bad.vector.x = math.nan
        rig.ref.publish(bad)
        rig.spin(0.3)
        assert rig.node._planner.reference == pytest.approx((-0.02, 0.03))
        # Level body, reference roll -0.02: the moment rolls toward negative roll.
        rig.send_imu()
        assert wait_for(rig.executor, lambda: len(rig.received) > 0 and (
            rig.last_forces()[RIGHT].sum() - rig.last_forces()[LEFT].sum()) > 5.0, 5.0)
        # A gain change keeps the topic's reference.
        assert _set(rig, 'gains.kp_roll', 20.0).successful
        assert rig.node._planner.reference == pytest.approx((-0.02, 0.03))
        assert rig.node._planner.config.kp_roll == 20.0
    finally:
        rig.close()


def test_stale_imu_holds_static_share_with_error_diagnostic(ros_context):
    rig = _Rig(ros_context, [Parameter('imu_timeout_s', value=0.2),
                             Parameter('diagnostics_period_s', value=0.2)])
    try:
        rig.send_imu(roll=math.radians(3.0))
        assert wait_for(rig.executor, lambda: DiagnosticStatus.OK in rig.levels() or
                        DiagnosticStatus.WARN in rig.levels(), 5.0)
        assert wait_for(rig.executor, lambda: DiagnosticStatus.ERROR in rig.levels(), 5.0)
        # The timer fallback keeps publishing; the rate limit reaches the static share.
        assert wait_for(rig.executor, lambda: len(rig.received) > 0 and np.allclose(
            rig.last_forces(), SHARE, atol=0.01), 5.0)
        status = [s for a in rig.diagnostics for s in a.status
                  if s.level == DiagnosticStatus.ERROR][-1]
        assert 'stale' in status.message
    finally:
        rig.close()


def test_bad_messages_are_ignored_without_crash(ros_context):
    rig = _Rig(ros_context, [Parameter('rate_hz', value=2.0)])
    try:
        bad = messages.build_imu_from_rpy(1.0, 0.0, 0.0, 0.0, [0.0, 0.0, 0.0], [0, 0, 9.81])
        bad.angular_velocity.x = math.nan
        rig.imu.publish(bad)
        wrong = messages.build_leg_joint_state(1.0, names=['a', 'b', 'c', 'd', 'e', 'f'],
                                               effort=[SHARE] * 6)
        rig.force.publish(wrong)
        rig.spin(0.5)
        assert not rig.node._planner.status(0.0).imu_received
        before = len(rig.received)
        for k in range(5):
            rig.force.publish(wrong)
            rig.spin(0.02)
        assert len(rig.received) - before <= 2    # only the 2 Hz timer, no reply to junk
        rig.send_imu(roll=0.01)
        rig.force.publish(messages.build_leg_forces(5.0, [SHARE] * 6))
        assert wait_for(rig.executor, lambda: any(
            messages.seconds_from_time(m.header.stamp) == 5.0 for m in rig.received), 5.0)
        assert rig.node._planner.status(0.0).imu_received
    finally:
        rig.close()


def test_config_file_loads_and_every_key_is_declared(ros_context, config_dir):
    path = os.path.join(config_dir, 'posture_planner.yaml')
    with open(path) as f:
        keys = yaml.safe_load(f)['posture_planner']['ros__parameters']
    node = PosturePlannerNode(context=ros_context,
                              cli_args=['--ros-args', '--params-file', path])
    try:
        undeclared = [k for k in keys if not node.has_parameter(k)]
        assert not undeclared, f'keys the node never declares: {undeclared}'
        for key, value in keys.items():
            assert node.get_parameter(key).value == value, key
            assert node.describe_parameter(key).description, key
    finally:
        node.destroy_node()
