"""impedance_controller node, launch-free: probes feed the leg topics."""
import math
import os

import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from bitnaza_msgs_py import contract, messages, robot
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched
from bitnaza_posture.impedance_controller_node import ImpedanceControllerNode

pytestmark = pytest.mark.ros
SHARE = robot.STATIC_LEG_FORCE_N
LEG = 3


class _Rig:
    def __init__(self, context, overrides=()):
        self.node = ImpedanceControllerNode(
            context=context, namespace=contract.leg_namespace(LEG),
            parameter_overrides=[Parameter('leg', value=LEG), *overrides])
        self.probe = rclpy.create_node('probe', context=context)
        self.executor = make_executor('single', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        p = self.probe
        self.force = p.create_publisher(JointState, contract.LEGS_FORCE.name,
                                        qos_for(contract.LEGS_FORCE))
        self.desired = p.create_publisher(JointState, contract.LEGS_FORCE_DESIRED.name,
                                          qos_for(contract.LEGS_FORCE_DESIRED))
        self.foot = p.create_publisher(JointState, contract.LEGS_FOOT_TRAJECTORY.name,
                                       qos_for(contract.LEGS_FOOT_TRAJECTORY))
        self.state = p.create_publisher(JointState, contract.LEGS_CYLINDER_STATE.name,
                                        qos_for(contract.LEGS_CYLINDER_STATE))
        self.commands = []
        self.diagnostics = []
        p.create_subscription(JointState, contract.cylinder_command_topic(LEG),
                              self.commands.append, qos_for(contract.CYLINDER_COMMAND))
        p.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                              self.diagnostics.append, qos_for(contract.DIAGNOSTICS))
        assert wait_for_matched(self.executor, [self.force, self.desired, self.foot,
                                                self.state], 10.0)

    def feed(self, stamp, force_n, desired_n=SHARE, preset_m=0.08, rod_m=0.08):
        self.desired.publish(messages.build_leg_forces(stamp, [desired_n] * 6))
        self.foot.publish(messages.build_foot_trajectory(stamp, [preset_m] * 6, [0.0] * 6))
        self.state.publish(messages.build_cylinder_state(stamp, [rod_m] * 6, [0.0] * 6))
        forces = [SHARE] * 6
        forces[LEG - 1] = force_n
        self.force.publish(messages.build_leg_forces(stamp, forces))

    def velocities(self):
        return [messages.parse_cylinder_command(m, LEG) for m in self.commands]

    def levels(self):
        return [s.level for a in self.diagnostics for s in a.status
                if s.hardware_id == contract.leg_name(LEG)]

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


def test_more_force_retracts_leg_one_command_per_sample(ros_context):
    rig = _Rig(ros_context)
    try:
        # Prime the other inputs, then a force 200 N above the planner's F*.
        for k in range(3):
            rig.feed(10.0 + 0.01 * k, SHARE)
            wait_for(rig.executor, lambda: False, 0.03)
        answered = []
        for k in range(40):
            stamp = 11.0 + 0.01 * k
            rig.feed(stamp, SHARE + 200.0)
            answered.append(stamp)
            wait_for(rig.executor, lambda: False, 0.02)
        assert wait_for(rig.executor, lambda: any(
            abs(messages.seconds_from_time(m.header.stamp) - answered[-1]) < 1e-6
            for m in rig.commands), 5.0)
        replies = [m for m in rig.commands
                   if 11.0 <= messages.seconds_from_time(m.header.stamp) < 12.0]
        assert len(replies) >= 30
        assert all(math.isfinite(v) for v in rig.velocities())
        assert messages.parse_cylinder_command(replies[-1], LEG) < 0.0    # yields
        assert rig.node._controller.displacement_m() < 0.0
        assert DiagnosticStatus.ERROR not in rig.levels()[-1:]
    finally:
        rig.close()


def test_static_reference_and_sign_of_less_force(ros_context):
    rig = _Rig(ros_context, [Parameter('force_reference', value='static')])
    try:
        for k in range(40):
            # The planner topic says 2000 N, ignored with the static reference.
            rig.feed(20.0 + 0.01 * k, SHARE - 200.0, desired_n=2000.0)
            wait_for(rig.executor, lambda: False, 0.02)
        assert wait_for(rig.executor, lambda: len(rig.commands) > 20, 5.0)
        assert rig.velocities()[-1] > 0.0       # less load than m*g/6: extend
    finally:
        rig.close()


def test_watchdog_stale_inputs_zero_velocity_error(ros_context):
    rig = _Rig(ros_context, [Parameter('watchdog_timeout_s', value=0.1)])
    try:
        # Only the force stream: the foot trajectory and rod state are missing.
        for k in range(10):
            rig.force.publish(messages.build_leg_forces(30.0 + 0.01 * k, [SHARE + 500] * 6))
            wait_for(rig.executor, lambda: False, 0.02)
        assert wait_for(rig.executor, lambda: len(rig.commands) >= 5, 5.0)
        assert all(v == 0.0 for v in rig.velocities())
        assert wait_for(rig.executor, lambda: DiagnosticStatus.ERROR in rig.levels(), 5.0)
        # No force stream at all: the watchdog timer keeps sending zero.
        count = len(rig.commands)
        assert wait_for(rig.executor, lambda: len(rig.commands) >= count + 3, 5.0)
        assert all(v == 0.0 for v in rig.velocities())
        # NaN force of this leg: zero velocity; wrong names ignored; never NaN.
        rig.feed(31.0, math.nan)
        wrong = messages.build_leg_joint_state(31.1, names=['x'], effort=[1.0])
        rig.force.publish(wrong)
        wait_for(rig.executor, lambda: False, 0.3)
        assert all(math.isfinite(v) and v == 0.0 for v in rig.velocities())
    finally:
        rig.close()


def test_leg_is_read_only_and_bad_set_rejected(ros_context):
    rig = _Rig(ros_context)
    try:
        assert rig.node.leg == LEG
        assert rig.node.describe_parameter('leg').read_only
        result = rig.node.set_parameters([Parameter('impedance.k', value=0.0)])[0]
        assert not result.successful and 'impedance.k' in result.reason
        result = rig.node.set_parameters([Parameter('force_reference', value='x')])[0]
        assert not result.successful
        result = rig.node.set_parameters([Parameter('impedance.k', value=200.0)])[0]
        assert result.successful
        assert rig.node._controller.filter.dc_gain() == pytest.approx(1 / 200.0)
    finally:
        rig.close()


def test_config_file_loads_with_namespace(ros_context, config_dir):
    path = os.path.join(config_dir, 'impedance_controller.yaml')
    with open(path) as f:
        keys = yaml.safe_load(f)['/**']['ros__parameters']
    node = ImpedanceControllerNode(
        context=ros_context, namespace='/leg_5',
        cli_args=['--ros-args', '--params-file', path, '-p', 'leg:=5'])
    try:
        assert node.leg == 5
        undeclared = [k for k in keys if not node.has_parameter(k)]
        assert not undeclared, f'keys the node never declares: {undeclared}'
        for key, value in keys.items():
            assert node.get_parameter(key).value == value, key
    finally:
        node.destroy_node()
