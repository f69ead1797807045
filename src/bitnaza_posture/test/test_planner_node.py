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
from bitnaza_posture.posture_planner_node import ImuState, PosturePlannerNode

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
        assert wait_for(rig.executor, lambda: rig.node.planner.status(0.0).imu_received, 5.0)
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
        assert rig.node.planner.reference[0] == pytest.approx(0.05)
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
                        lambda: rig.node.planner.reference == pytest.approx((-0.02, 0.03)),
                        5.0)
        bad = Vector3Stamped()
        bad.vector.x = math.nan
        rig.ref.publish(bad)
        rig.spin(0.3)
        assert rig.node.planner.reference == pytest.approx((-0.02, 0.03))
        # Level body, reference roll -0.02: the moment rolls toward negative roll.
        rig.send_imu()
        assert wait_for(rig.executor, lambda: len(rig.received) > 0 and (
            rig.last_forces()[RIGHT].sum() - rig.last_forces()[LEFT].sum()) > 5.0, 5.0)
        # A gain change keeps the topic's reference.
        assert _set(rig, 'gains.kp_roll', 20.0).successful
        assert rig.node.planner.reference == pytest.approx((-0.02, 0.03))
        assert rig.node.planner.config.kp_roll == 20.0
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
        assert _value(status, 'imu_state') == 'stale'
        assert rig.node.imu_state is ImuState.STALE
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
        assert not rig.node.planner.status(0.0).imu_received
        assert rig.node.imu_state is ImuState.WAITING
        before = len(rig.received)
        for k in range(5):
            rig.force.publish(wrong)
            rig.spin(0.02)
        assert len(rig.received) - before <= 2    # only the 2 Hz timer, no reply to junk
        rig.send_imu(roll=0.01)
        rig.force.publish(messages.build_leg_forces(5.0, [SHARE] * 6))
        assert wait_for(rig.executor, lambda: any(
            messages.seconds_from_time(m.header.stamp) == 5.0 for m in rig.received), 5.0)
        assert rig.node.planner.status(0.0).imu_received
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


# -- IMU plausibility, fault policy, safety limits, parameter fuzz (issue 7) -------------
def _imu(roll=0.0, pitch=0.0, rates=(0.0, 0.0, 0.0), accel=(0.0, 0.0, robot.GRAVITY_M_PER_S2)):
    return messages.build_imu_from_rpy(1.0, roll, pitch, 0.0, rates, list(accel))


def _statuses(rig):
    return [s for a in rig.diagnostics for s in a.status if s.name == 'posture_planner']


def _value(status, key):
    return next((kv.value for kv in status.values if kv.key == key), None)


def _drive(rig, seconds, imu=None, period_s=0.01):
    """Publish force samples (and optionally IMU samples) for ``seconds``."""
    steps = int(seconds / period_s)
    for k in range(steps):
        if imu is not None and k % 2 == 0:
            rig.imu.publish(imu)
        rig.force.publish(messages.build_leg_forces(
            rig.node.get_clock().now().to_msg(), [SHARE] * 6))
        rig.spin(period_s)


def test_implausible_acceleration_and_rates_are_rejected_and_counted(ros_context):
    rig = _Rig(ros_context, [Parameter('diagnostics_period_s', value=0.2)])
    try:
        _drive(rig, 0.3, imu=_imu())
        assert rig.received and np.allclose(rig.last_forces(), SHARE, atol=5.0)
        rig.imu.publish(_imu(accel=(0.0, 0.0, 1e6)))            # the a_z = 1e6
        rig.imu.publish(_imu(rates=(0.0, 9.0, 0.0)))            # > 450 deg/s
        assert wait_for(rig.executor, lambda: rig.node.imu_rejected['acceleration_range'] == 1
                        and rig.node.imu_rejected['rate_range'] == 1, 5.0)
        _drive(rig, 0.3, imu=_imu())
        # Today the 1e6 sample pinned all six forces at the floor for 9 s.
        assert np.allclose(rig.last_forces(), SHARE, atol=5.0), rig.last_forces()
        assert wait_for(rig.executor, lambda: any(
            _value(s, 'rejected.acceleration_range') == '1' for s in _statuses(rig)), 5.0)
    finally:
        rig.close()


def test_roll_bias_against_gravity_is_an_error_and_not_levelled(ros_context):
    rig = _Rig(ros_context, [Parameter('imu_check.gravity_samples', value=5),
                             Parameter('diagnostics_period_s', value=0.2)])
    try:
        _drive(rig, 1.0, imu=_imu(roll=math.radians(20.0)))     # body level, IMU says 20 deg
        assert rig.node.imu_rejected['gravity_mismatch'] > 0
        assert wait_for(rig.executor, lambda: any(
            s.level == DiagnosticStatus.ERROR and 'gravity_mismatch' in s.message
            and _value(s, 'imu_state') == 'implausible' for s in _statuses(rig)), 5.0)
        assert rig.node.imu_state is ImuState.IMPLAUSIBLE
        forces = rig.last_forces()
        # Not "levelled" into a real roll: no left/right moment, the static share.
        assert forces.max() - forces.min() < 1.0, forces
        assert np.allclose(forces, SHARE, atol=1.0)
        # A plausible IMU again: the fault clears and the planner plans.
        _drive(rig, 0.6, imu=_imu(roll=math.radians(2.0),
                                  accel=[robot.GRAVITY_M_PER_S2 * v for v in
                                         (0.0, math.sin(math.radians(2.0)),
                                          math.cos(math.radians(2.0)))]))
        assert rig.node.planner.imu_fault is None
        assert rig.last_forces()[RIGHT].sum() - rig.last_forces()[LEFT].sum() > 10.0
    finally:
        rig.close()


def test_stop_legs_policy_withholds_force_desired_and_the_controller_holds_zero(ros_context):
    from bitnaza_posture.funnel_controller_node import FunnelControllerNode
    rig = _Rig(ros_context, [Parameter('imu_fault_policy', value='stop_legs'),
                             Parameter('imu_timeout_s', value=0.2),
                             Parameter('rate_hz', value=50.0),
                             Parameter('diagnostics_period_s', value=0.2)])
    controller = FunnelControllerNode(context=ros_context, namespace='/leg_3',
                                      parameter_overrides=[Parameter('leg', value=3),
                                                           Parameter('watchdog_timeout_s',
                                                                     value=0.5)])
    rig.executor.add_node(controller)
    commands = []
    rig.probe.create_subscription(JointState, contract.cylinder_command_topic(3),
                                  commands.append, qos_for(contract.CYLINDER_COMMAND))
    try:
        _drive(rig, 0.5)                                       # no IMU yet: nothing published
        assert rig.received == [] and rig.node.withheld_count > 0
        levels = [s.level for s in _statuses(rig)]
        assert levels and DiagnosticStatus.ERROR not in levels       # waiting is a WARN
        assert 'legs stopped' in _statuses(rig)[-1].message
        _drive(rig, 0.5, imu=_imu())
        assert len(rig.received) > 10
        assert controller.stop_reason is None and commands
        count = len(rig.received)
        _drive(rig, 0.6)                                       # the IMU stops
        assert len(rig.received) - count <= 25                # only until imu_timeout_s
        frozen = len(rig.received)
        _drive(rig, 0.3)
        assert len(rig.received) == frozen
        assert 'desired force' in controller.stop_reason
        assert all(messages.parse_cylinder_command(c, 3) == 0.0 for c in commands[-5:])
        assert wait_for(rig.executor, lambda: any(
            s.level == DiagnosticStatus.ERROR and 'IMU stale: legs stopped' in s.message
            for s in _statuses(rig)), 5.0)
    finally:
        rig.executor.remove_node(controller)
        controller.destroy_node()
        rig.close()


def test_imu_timeout_and_force_limits_cannot_be_loosened(ros_context):
    rig = _Rig(ros_context)
    try:
        for name, value in [('imu_timeout_s', 10.0), ('imu_timeout_s', 0.51),
                            ('force_max_n', 20000.0), ('imu_fault_policy', 'ignore'),
                            ('mass_kg', 1e-300)]:
            result = _set(rig, name, value)
            assert not result.successful and name in result.reason, (name, value)
        assert _set(rig, 'imu_timeout_s', 0.5).successful
        described = rig.node.describe_parameter('imu_timeout_s')
        assert 'hard maximum 0.5 s' in described.description
        assert 'stop_legs' in rig.node.describe_parameter('imu_fault_policy').description
    finally:
        rig.close()


def test_random_parameter_sets_keep_the_desired_forces_finite_and_in_range(ros_context):
    from bitnaza_msgs_py.param_fuzz import fuzz_parameters
    rig = _Rig(ros_context)
    try:
        def feed():
            rig.imu.publish(_imu(roll=0.02 * math.sin(7.0 * rig.spin_count)))
            rig.spin_count += 1
            rig.force.publish(messages.build_leg_forces(
                rig.node.get_clock().now().to_msg(), [SHARE] * 6))

        rig.spin_count = 0
        rig.probe.create_timer(0.01, feed)
        assert wait_for(rig.executor, lambda: len(rig.received) > 5, 5.0)
        high = robot.FORCE_SENSOR_RANGE_N[1]

        def check():
            for m in rig.received:
                values = list(m.effort)
                if len(values) != 6 or not all(math.isfinite(v) and 0.0 < v <= high
                                               for v in values):
                    return f'desired forces {values}'
            return None

        report = fuzz_parameters(rig.executor, rig.node, cases=150, seed=2, check=check)
        assert report.exceptions == [], report.exceptions[:2]
        assert report.failures == [], report.failures[:5]
        assert report.unanswered == 0
        assert report.accepted > 10 and report.rejected > 10, str(report)
        assert check() is None and len(rig.received) > 100
    finally:
        rig.close()
