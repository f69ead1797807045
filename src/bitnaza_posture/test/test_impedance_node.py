"""impedance_controller node, launch-free: probes feed the leg topics."""
import math
import os
import time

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

    def now(self):
        return self.node.get_clock().now().to_msg()

    def feed(self, stamp, force_n, desired_n=SHARE, preset_m=0.08, rod_m=0.08):
        stamp = self.now() if stamp is None else stamp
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
            rig.feed(None, SHARE)
            wait_for(rig.executor, lambda: False, 0.03)
        answered = []
        for k in range(40):
            stamp = rig.now()
            rig.feed(stamp, SHARE + 200.0)
            answered.append(messages.seconds_from_time(stamp))
            wait_for(rig.executor, lambda: False, 0.02)
        assert wait_for(rig.executor, lambda: any(
            abs(messages.seconds_from_time(m.header.stamp) - answered[-1]) < 1e-6
            for m in rig.commands), 5.0)
        replies = [m for m in rig.commands
                   if messages.seconds_from_time(m.header.stamp) in answered]
        assert len(replies) >= 30
        assert all(math.isfinite(v) for v in rig.velocities())
        assert messages.parse_cylinder_command(replies[-1], LEG) < 0.0    # yields
        assert rig.node.controller.displacement_m() < 0.0
        assert DiagnosticStatus.ERROR not in rig.levels()[-1:]
    finally:
        rig.close()


def test_static_reference_and_sign_of_less_force(ros_context):
    rig = _Rig(ros_context, [Parameter('force_reference', value='static')])
    try:
        for k in range(40):
            # The planner topic says 2000 N, ignored with the static reference.
            rig.feed(None, SHARE - 200.0, desired_n=2000.0)
            wait_for(rig.executor, lambda: False, 0.02)
        assert wait_for(rig.executor, lambda: len(rig.commands) > 20, 5.0)
        assert rig.velocities()[-1] > 0.0       # less load than m*g/6: extend
    finally:
        rig.close()


def test_watchdog_stale_inputs_zero_velocity_error(ros_context):
    rig = _Rig(ros_context, [Parameter('watchdog_timeout_s', value=0.5)])   # loaded CI
    try:
        # Only the force stream: the foot trajectory and rod state are missing.
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not rig.levels():
            rig.force.publish(messages.build_leg_forces(rig.now(), [SHARE + 500] * 6))
            wait_for(rig.executor, lambda: False, 0.02)
        assert len(rig.commands) >= 5
        assert all(v == 0.0 for v in rig.velocities())
        # Inputs never received yet: waiting is a WARN (start-up is quiet), not an ERROR.
        assert rig.levels() and DiagnosticStatus.ERROR not in rig.levels()
        assert DiagnosticStatus.WARN in rig.levels()
        # The force stream that was flowing stops: ERROR, and the timer keeps sending zero.
        assert wait_for(rig.executor, lambda: DiagnosticStatus.ERROR in rig.levels(), 5.0)
        count = len(rig.commands)
        assert wait_for(rig.executor, lambda: len(rig.commands) >= count + 3, 5.0)
        assert all(v == 0.0 for v in rig.velocities())
        # NaN force of this leg: zero velocity; wrong names ignored; never NaN.
        rig.feed(None, math.nan)
        wrong = messages.build_leg_joint_state(rig.now(), names=['x'], effort=[1.0])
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
        assert rig.node.controller.filter.dc_gain() == pytest.approx(1 / 200.0)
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


# -- plausibility rules, safety limits and parameter fuzz (issue 7) ----------------------
def _offset(rig, seconds):
    return (rig.node.get_clock().now() + rclpy.duration.Duration(seconds=seconds)).to_msg()


def _prime(rig, timeout_s=10.0):
    """Feed every input until the controller answers with a (negative) velocity."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rig.feed(None, SHARE + 200.0)
        if wait_for(rig.executor, lambda: rig.velocities() and rig.velocities()[-1] < 0.0,
                    0.02):
            return
    raise AssertionError('the controller never answered a fresh sample')


@pytest.mark.parametrize('force_n, rule', [(20000.0, 'force_range'), (-1e6, 'force_range'),
                                           (math.nan, 'force_invalid')])
def test_force_outside_the_sensor_range_stops_the_rod_and_says_why(ros_context, force_n,
                                                                   rule):
    rig = _Rig(ros_context, [Parameter('watchdog_timeout_s', value=0.5)])
    try:
        _prime(rig)
        bad = rig.now()
        rig.feed(bad, force_n)
        assert wait_for(rig.executor, lambda: rig.node.rejected[rule] >= 1, 5.0)
        assert wait_for(rig.executor, lambda: any(m.header.stamp == bad
                                                  for m in rig.commands), 5.0)
        reply = next(m for m in rig.commands if m.header.stamp == bad)
        assert messages.parse_cylinder_command(reply, LEG) == 0.0
        assert wait_for(rig.executor, lambda: any(
            s.level == DiagnosticStatus.ERROR and rule in s.message
            for a in rig.diagnostics for s in a.status), 5.0)
    finally:
        rig.close()


def test_future_and_old_force_stamps_stop_the_rod_and_are_counted(ros_context):
    rig = _Rig(ros_context, [Parameter('watchdog_timeout_s', value=0.5)])
    try:
        _prime(rig)
        for seconds, rule in [(1000.0, 'stamp_future'), (-1000.0, 'stamp_old')]:
            rig.feed(None, SHARE + 200.0)
            forces = [SHARE] * 6
            forces[LEG - 1] = SHARE + 200.0
            bad = _offset(rig, seconds)
            rig.force.publish(messages.build_leg_forces(bad, forces))
            assert wait_for(rig.executor, lambda: rig.node.rejected[rule] == 1, 5.0), rule
            assert wait_for(rig.executor, lambda: rig.velocities()[-1] == 0.0, 5.0)
            assert not any(m.header.stamp == bad for m in rig.commands)   # node-clock stamp
            assert rule in rig.node.stop_kind.value
        _prime(rig)                                        # fresh samples: control again
    finally:
        rig.close()


def test_desired_force_outside_the_planner_limits_is_rejected(ros_context):
    rig = _Rig(ros_context, [Parameter('watchdog_timeout_s', value=0.5)])
    try:
        _prime(rig)
        for value in (-1e6, 5000.0, 50.0):
            before = rig.node.rejected['desired_range']
            rig.desired.publish(messages.build_leg_forces(rig.now(), [value] * 6))
            assert wait_for(rig.executor,
                            lambda: rig.node.rejected['desired_range'] == before + 1, 5.0)
            assert rig.node.force_desired_n == SHARE
        rig.desired.publish(messages.build_leg_forces(_offset(rig, 1000.0), [900.0] * 6))
        assert wait_for(rig.executor, lambda: rig.node.rejected['desired_stamp'] == 1, 5.0)
        assert rig.node.force_desired_n == SHARE
        rig.state.publish(messages.build_cylinder_state(rig.now(), [1e300] * 6, [0.0] * 6))
        assert wait_for(rig.executor, lambda: rig.node.rejected['position_range'] == 1, 5.0)
        assert rig.node.rod_position_m == pytest.approx(0.08)
    finally:
        rig.close()


def test_safety_limits_cannot_be_loosened_live(ros_context):
    rig = _Rig(ros_context)
    try:
        for name, value in [('watchdog_timeout_s', 10.0), ('max_velocity_m_per_s', 1.0),
                            ('max_velocity_m_per_s', 0.31), ('stamp_tolerance_s', 5.0),
                            ('impedance.m', 1e-300), ('impedance.k', 1.7e308),
                            ('output_unit_m', 5e-324)]:
            result = rig.node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful and name in result.reason, (name, value)
        assert rig.node.set_parameters([Parameter('watchdog_timeout_s', value=0.5)])[0] \
            .successful
        assert 'hard maximum 0.5 s' in rig.node.describe_parameter(
            'watchdog_timeout_s').description
        assert rig.node.describe_parameter('max_velocity_m_per_s').floating_point_range[0] \
            .to_value == robot.CYLINDER_TOP_SPEED_M_PER_S
    finally:
        rig.close()


def test_random_parameter_sets_keep_commands_finite_and_bounded(ros_context):
    from bitnaza_msgs_py.param_fuzz import fuzz_parameters
    rig = _Rig(ros_context)
    try:
        rig.probe.create_timer(0.01, lambda: rig.feed(None, SHARE + 300.0 * math.sin(
            7.0 * rig.node.get_clock().now().nanoseconds * 1e-9)))
        assert wait_for(rig.executor, lambda: any(v != 0.0 for v in rig.velocities()), 5.0)

        def check():
            for v in rig.velocities():
                if not (math.isfinite(v) and abs(v) <= robot.CYLINDER_TOP_SPEED_M_PER_S):
                    return f'command {v!r}'
            return None

        report = fuzz_parameters(rig.executor, rig.node, cases=150, seed=3, check=check)
        assert report.exceptions == [], report.exceptions[:2]
        assert report.failures == [], report.failures[:5]
        assert report.unanswered == 0
        assert report.accepted > 10 and report.rejected > 10, str(report)
        count = len(rig.commands)
        assert wait_for(rig.executor, lambda: len(rig.commands) > count + 5, 5.0)
        assert check() is None
    finally:
        rig.close()
