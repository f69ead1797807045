"""FunnelControllerNode in one process: probe topics, parameter services, watchdog, YAML."""
import math
import os
import time

import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from bitnaza_msgs_py import contract, robot
from bitnaza_msgs_py.messages import (build_leg_forces, parse_funnel_state,
                                      seconds_from_time)
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched
from bitnaza_posture.funnel_controller_node import FunnelControllerNode, StopKind

pytestmark = pytest.mark.ros

LEG = 3
KP_OVER_K = 5000.0 / 36000.0


class Harness:
    """The node under test, a probe node and one executor."""

    def __init__(self, context, overrides=(), cli_args=None, executor='single'):
        params = [Parameter('leg', value=LEG)] + [Parameter(k, value=v) for k, v in overrides]
        kwargs = dict(context=context, namespace=f'/leg_{LEG}', parameter_overrides=params)
        if cli_args:
            kwargs['cli_args'] = cli_args
        self.node = FunnelControllerNode(**kwargs)
        self.probe = rclpy.create_node('funnel_probe', context=context)
        self.executor = make_executor(executor, context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.commands, self.states, self.diagnostics = [], [], []
        self.desired_n = None
        p = self.probe
        self.force_pub = p.create_publisher(JointState, contract.LEGS_FORCE.name,
                                            qos_for(contract.LEGS_FORCE))
        self.desired_pub = p.create_publisher(JointState, contract.LEGS_FORCE_DESIRED.name,
                                              qos_for(contract.LEGS_FORCE_DESIRED))
        subs = [
            p.create_subscription(JointState, contract.cylinder_command_topic(LEG),
                                  self.commands.append, qos_for(contract.CYLINDER_COMMAND)),
            p.create_subscription(Float64MultiArray, contract.funnel_state_topic(LEG),
                                  self.states.append, qos_for(contract.FUNNEL_STATE)),
            p.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                  self.diagnostics.append, qos_for(contract.DIAGNOSTICS)),
        ]
        assert wait_for_matched(self.executor, [self.force_pub, self.desired_pub, *subs], 10.0)
        self.client = p.create_client(SetParameters, f'/leg_{LEG}/funnel_controller/'
                                      'set_parameters')
        assert self.client.wait_for_service(timeout_sec=10.0)

    def now(self):
        return self.node.get_clock().now()

    def send_desired(self, desired_n):
        """Publish this leg's desired force; wait until the node has taken it (fresh)."""
        forces = [700.0] * 6
        forces[LEG - 1] = desired_n
        before = self.node.desired_updates
        self.desired_pub.publish(build_leg_forces(self.now().to_msg(), forces))
        assert wait_for(self.executor, lambda: self.node.desired_force_n == desired_n
                        and self.node.desired_updates > before, 5.0)
        self.desired_n = desired_n

    def send_force(self, force_n, stamp=None, others=700.0, refresh=True):
        """
        Publish one force sample; return the command answering it (or fail).

        With ``refresh`` the last desired force is sent again first, so that a loaded machine
        (the watchdog is at most 0.5 s) does not make it stale between the steps of a test.
        """
        if refresh and self.desired_n is not None:
            self.send_desired(self.desired_n)
        forces = [others] * 6
        forces[LEG - 1] = force_n
        stamp = stamp if stamp is not None else self.now().to_msg()
        count = len(self.commands)
        self.force_pub.publish(build_leg_forces(stamp, forces))
        assert wait_for(self.executor, lambda: any(
            c.header.stamp == stamp for c in self.commands[count:]), 5.0), 'no command'
        return next(c for c in self.commands[count:] if c.header.stamp == stamp)

    def send_rejected(self, force_n, stamp, rule):
        """Publish a sample with a bad stamp; return the zero command (node-clock stamp)."""
        forces = [700.0] * 6
        forces[LEG - 1] = force_n
        before, count = self.node.rejected[rule], len(self.commands)
        self.force_pub.publish(build_leg_forces(stamp, forces))
        assert wait_for(self.executor, lambda: self.node.rejected[rule] > before, 5.0), rule
        assert wait_for(self.executor, lambda: len(self.commands) > count, 5.0)
        replies = [c for c in self.commands[count:] if c.header.stamp == stamp]
        assert replies == [], 'the stop must not carry the bad stamp'
        return self.commands[-1]

    def set(self, name, value):
        request = SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()])
        future = self.client.call_async(request)
        assert wait_for(self.executor, future.done, 10.0), 'parameter service did not answer'
        return future.result().results[0]

    def spin_for(self, duration_s):
        wait_for(self.executor, lambda: False, duration_s)

    def statuses(self):
        name = f'funnel_controller: leg_{LEG}'
        return [s for arr in self.diagnostics for s in arr.status if s.name == name]

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


@pytest.fixture
def harness(ros_context):
    h = Harness(ros_context, overrides=[('watchdog_timeout_s', 0.5)])
    yield h
    h.close()


def _velocity(command):
    assert list(command.name) == [f'leg_{LEG}']
    (v,) = command.velocity
    assert math.isfinite(v)
    return v


def test_command_sign_value_and_funnel_state(harness):
    h = harness
    h.send_desired(900.0)
    cmd = h.send_force(800.0)                      # e = +100 N, first sample: psi = psi(0)
    assert _velocity(cmd) == pytest.approx(100.0 / 900.0 * KP_OVER_K)
    assert wait_for(h.executor, lambda: len(h.states) >= 1, 5.0)
    state = parse_funnel_state(h.states[-1])
    assert state['error_n'] == pytest.approx(100.0)
    assert state['funnel_n'] == pytest.approx(1000.0)
    assert state['u'] == pytest.approx(100.0 / 900.0)
    assert state['force_measured_n'] == 800.0 and state['force_desired_n'] == 900.0
    assert state['time_s'] == pytest.approx(seconds_from_time(cmd.header.stamp))
    assert state['velocity_command_m_per_s'] == pytest.approx(_velocity(cmd))
    assert h.states[-1].layout.dim[0].label.split(',') == list(contract.FUNNEL_STATE_NAMES)
    cmd = h.send_force(1000.0)                     # e = -100 N: lower the force
    assert _velocity(cmd) < 0.0
    assert h.node.stop_reason is None


def test_state_listener_gets_what_is_published_and_cannot_stop_the_control(harness):
    h = harness
    got = []
    h.node.add_state_listener(got.append)

    def broken(_record):
        raise RuntimeError('observer bug')
    h.node.add_state_listener(broken)
    h.send_desired(900.0)
    h.send_force(800.0)
    cmd = h.send_force(850.0)                      # the control goes on past the bad listener
    assert _velocity(cmd) > 0.0 and h.node.stop_reason is None
    assert h.node.state_listener_errors == 2
    assert wait_for(h.executor, lambda: len(h.states) >= 2, 5.0)
    # The listener's records are the published messages, value for value.
    assert [list(r.values()) for r in got] == [list(m.data) for m in h.states[-2:]]
    assert list(got[-1]) == list(contract.FUNNEL_STATE_NAMES)
    assert got[-1]['error_n'] == pytest.approx(50.0)


def test_parameter_changes_through_the_service(harness):
    h = harness
    h.send_desired(900.0)
    h.send_force(800.0)
    for name, value, words in [
            ('funnel.a', -1.0, ['funnel.a']), ('funnel.b', 0.0, ['funnel.b']),
            ('funnel.xi', 0.0, ['funnel.xi']), ('u_max', 0.0, ['u_max']),
            ('event.rho5', 1.0, ['event.rho5']), ('event.varrho', 0.0, ['event.varrho']),
            ('event.rho5', 0.3, ['infeasible', 'rho5']),
            ('u_max', 0.05, ['infeasible', 'Omega'])]:
        result = h.set(name, value)
        assert not result.successful, (name, value)
        assert all(w in result.reason for w in words), result.reason
    assert not h.set('leg', 4).successful
    assert h.node.controller.params.u_max == 2.0 and h.node.controller.params.rho5 == 0.2

    result = h.set('funnel.b', 5.0)
    assert result.successful, result.reason
    assert h.node.controller.params.b_per_s == 5.0
    assert h.node.feasibility_report.lipschitz_psi_n_per_s == pytest.approx(3750.0)
    assert wait_for(h.executor, lambda: any(
        any(kv.key == 'omega_n_per_s' and float(kv.value) == pytest.approx(5750.0)
            for kv in s.values) for s in h.statuses()), 5.0)
    h.spin_for(0.05)
    count = len(h.states)
    h.send_force(850.0)                            # small error: no event expected
    assert wait_for(h.executor, lambda: len(h.states) > count, 5.0)
    state = parse_funnel_state(h.states[-1])
    tau = state['time_s'] - state['event_time_s']
    assert tau > 0.0 and state['event'] == 0.0
    assert state['funnel_n'] == pytest.approx(750.0 * math.exp(-5.0 * tau) + 250.0)

    # An infeasible set is accepted once require_feasible is off, and applies next tick.
    assert h.set('require_feasible', False).successful
    assert h.set('u_max', 0.05).successful
    assert not h.node.feasibility_report.feasible
    cmd = h.send_force(850.0)
    assert _velocity(cmd) == pytest.approx(0.05 * KP_OVER_K)
    assert wait_for(h.executor, lambda: any(
        s.level == DiagnosticStatus.WARN for s in h.statuses()), 5.0)


def test_watchdog_stops_on_silence_old_samples_and_old_desired(ros_context):
    h = Harness(ros_context, overrides=[('watchdog_timeout_s', 0.3)])
    try:
        h.send_desired(900.0)
        assert _velocity(h.send_force(800.0)) > 0.0
        # Force samples stop: the timer publishes zero and an ERROR diagnostic.
        count, diag_count = len(h.commands), len(h.diagnostics)
        assert wait_for(h.executor, lambda: any(
            _velocity(c) == 0.0 for c in h.commands[count:]), 5.0)
        assert wait_for(h.executor, lambda: any(
            s.level == DiagnosticStatus.ERROR and 'no force sample' in s.message
            for arr in h.diagnostics[diag_count:] for s in arr.status), 5.0)
        # An old sample (stamp 1 s in the past) is answered with zero.
        h.send_desired(900.0)
        old = (h.now() - rclpy.duration.Duration(seconds=1.0)).to_msg()
        assert _velocity(h.send_rejected(800.0, old, 'stamp_old')) == 0.0
        assert 'old' in h.node.stop_reason
        # Fresh again: control resumes (reset from the measured force).
        h.send_desired(900.0)
        assert _velocity(h.send_force(800.0)) == pytest.approx(100.0 / 900.0 * KP_OVER_K)
        # The desired force goes stale while samples keep coming.
        deadline = time.monotonic() + 0.6
        while time.monotonic() < deadline:
            h.spin_for(0.05)
        diag_count = len(h.diagnostics)
        assert _velocity(h.send_force(800.0, refresh=False)) == 0.0
        assert 'desired force' in h.node.stop_reason
        assert wait_for(h.executor, lambda: any(
            s.level == DiagnosticStatus.ERROR and 'desired' in s.message
            for arr in h.diagnostics[diag_count:] for s in arr.status), 5.0)
    finally:
        h.close()


def test_bad_messages_are_ignored_without_nan(harness):
    h = harness
    h.send_desired(900.0)
    assert _velocity(h.send_force(800.0)) > 0.0
    before = h.node.bad_messages
    wrong_names = JointState(name=['a', 'b'], effort=[1.0, 2.0])
    wrong_names.header.stamp = h.now().to_msg()
    wrong_length = JointState(name=list(contract.LEG_NAMES), effort=[1.0, 2.0, 3.0])
    wrong_length.header.stamp = h.now().to_msg()
    count = len(h.commands)
    for msg in (wrong_names, wrong_length):
        h.force_pub.publish(msg)
        h.desired_pub.publish(msg)
    assert wait_for(h.executor, lambda: h.node.bad_messages >= before + 4, 5.0)
    h.spin_for(0.2)
    assert len(h.commands) == count                # nothing answered a malformed sample
    nan_desired = build_leg_forces(h.now().to_msg(), [700.0, 700.0, math.nan] + [700.0] * 3)
    h.desired_pub.publish(nan_desired)
    assert wait_for(h.executor, lambda: h.node.bad_messages >= before + 5, 5.0)
    assert h.node.desired_force_n == 900.0
    # NaN on this leg = invalid sensor: zero command. NaN on another leg: normal control.
    assert _velocity(h.send_force(math.nan)) == 0.0
    assert 'invalid' in h.node.stop_reason
    h.send_desired(900.0)
    assert _velocity(h.send_force(800.0, others=math.nan)) > 0.0
    assert all(math.isfinite(v) for c in h.commands for v in c.velocity)
    for msg in h.states:
        assert all(math.isfinite(v) for v in msg.data)


def test_bytes_that_are_no_joint_state_are_counted_and_answered_by_nothing(harness):
    # The loop's inputs are taken in their wire form (raw) and decoded by the node: what
    # does not decode is counted like a message that breaks the contract, never raised.
    h = harness
    h.send_desired(900.0)
    assert _velocity(h.send_force(800.0)) > 0.0
    valid = serialize_message(build_leg_forces(h.now().to_msg(), [700.0] * 6))
    garbage = [valid[:len(valid) // 2], b'\x00\x07' + valid[2:],
               b'\x00\x01\x00\x00' + b'\xff' * 40]
    before, count = h.node.bad_messages, len(h.commands)
    for data in garbage:
        h.force_pub.publish(data)
        h.desired_pub.publish(data)
    assert wait_for(h.executor, lambda: h.node.bad_messages >= before + 6, 5.0), \
        h.node.bad_messages - before
    h.spin_for(0.2)
    assert h.node.bad_messages == before + 6
    assert len(h.commands) == count                # nothing answered them
    assert h.node.desired_force_n == 900.0         # the last valid desired force is kept
    assert _velocity(h.send_force(800.0)) > 0.0    # and the loop goes on


def test_events_executor_runs_the_loop(ros_context):
    h = Harness(ros_context, overrides=[('watchdog_timeout_s', 0.5)], executor='events')
    try:
        h.send_desired(712.86)
        velocities = [_velocity(h.send_force(712.86 - e)) for e in (50.0, -50.0)]
        assert velocities[0] > 0.0 > velocities[1]
    finally:
        h.close()


def test_parameter_file_loads_and_every_key_is_declared(ros_context, config_dir):
    path = os.path.join(config_dir, 'funnel_controller.yaml')
    with open(path, encoding='utf-8') as handle:
        document = yaml.safe_load(handle)
    keys = document['/**']['ros__parameters']
    node = FunnelControllerNode(context=ros_context, namespace=f'/leg_{LEG}',
                                cli_args=['--ros-args', '--params-file', path],
                                parameter_overrides=[Parameter('leg', value=LEG)])
    try:
        undeclared = [k for k in keys if not node.has_parameter(k)]
        assert not undeclared
        for key, value in keys.items():
            assert node.get_parameter(key).value == value, key
        assert node.get_parameter('leg').value == LEG
        assert node.feasibility_report.feasible
        assert node.get_fully_qualified_name() == f'/leg_{LEG}/funnel_controller'
    finally:
        node.destroy_node()


def test_infeasible_startup_is_refused(ros_context):
    with pytest.raises(ValueError, match='infeasible'):
        FunnelControllerNode(context=ros_context,
                             parameter_overrides=[Parameter('event.rho5', value=0.5)])


# -- plausibility rules, safety limits and parameter fuzz (issue 7) ----------------------
def _diag_value(status, key):
    return next((kv.value for kv in status.values if kv.key == key), None)


def _offset(h, seconds):
    return (h.now() + rclpy.duration.Duration(seconds=seconds)).to_msg()


def test_future_stamp_is_rejected_counted_and_does_not_freeze_the_funnel(harness):
    h = harness
    h.send_desired(900.0)
    assert _velocity(h.send_force(800.0)) > 0.0
    diag_count = len(h.diagnostics)
    assert _velocity(h.send_rejected(800.0, _offset(h, 1000.0), 'stamp_future')) == 0.0
    assert 'future' in h.node.stop_reason and h.node.rejected['stamp_future'] == 1
    assert h.node.stop_kind is StopKind.STAMP_FUTURE and not h.node.stop_kind.waiting
    assert wait_for(h.executor, lambda: any(
        s.level == DiagnosticStatus.ERROR and 'stamp_future' in s.message
        and _diag_value(s, 'rejected.stamp_future') == '1'
        for arr in h.diagnostics[diag_count:] for s in arr.status), 5.0)
    # Normal samples afterwards: control resumes and psi decays again (today: psi(0) forever).
    funnel = []
    deadline = time.monotonic() + 0.4
    while time.monotonic() < deadline:
        h.send_desired(900.0)
        assert _velocity(h.send_force(860.0)) > 0.0
        funnel.append(parse_funnel_state(h.states[-1])['funnel_n'] if h.states else 1000.0)
        h.spin_for(0.02)
    assert h.node.stop_reason is None
    assert wait_for(h.executor, lambda: len(h.states) > 0, 2.0)
    assert parse_funnel_state(h.states[-1])['funnel_n'] < 900.0, funnel
    # A stamp within the tolerance is accepted.
    assert _velocity(h.send_force(860.0, stamp=_offset(h, 0.01))) > 0.0


def test_backwards_stamp_resets_the_funnel_and_is_counted(harness):
    h = harness
    h.send_desired(900.0)
    h.send_force(800.0)
    h.spin_for(0.1)
    h.send_force(800.0)
    earlier = _offset(h, -0.05)
    cmd = h.send_force(850.0, stamp=earlier)
    assert _velocity(cmd) == pytest.approx(50.0 / 950.0 * KP_OVER_K)     # psi(0) again
    assert h.node.rejected['stamp_backwards'] == 1
    assert h.node.controller.counters.time_reversals == 1
    assert wait_for(h.executor, lambda: any(
        parse_funnel_state(m)['event_time_s'] == pytest.approx(seconds_from_time(earlier))
        for m in h.states), 2.0)


@pytest.mark.parametrize('force_n', [20000.0, -1e6, 10000.5])
def test_force_outside_the_sensor_range_holds_zero_and_says_why(harness, force_n):
    h = harness
    h.send_desired(900.0)
    assert _velocity(h.send_force(800.0)) > 0.0
    assert _velocity(h.send_force(force_n)) == 0.0
    assert 'rated range' in h.node.stop_reason
    assert h.node.rejected['force_range'] == 1
    assert wait_for(h.executor, lambda: any(
        s.level == DiagnosticStatus.ERROR and 'force_range' in s.message
        for s in h.statuses()), 5.0)
    h.send_desired(900.0)
    assert _velocity(h.send_force(800.0)) > 0.0          # the limit itself is valid


def test_desired_force_outside_the_planner_limits_is_rejected_and_counted(harness):
    h = harness
    h.send_desired(900.0)
    for value, rule in [(-1e6, 'desired_range'), (5000.0, 'desired_range'),
                        (99.0, 'desired_range'), (math.inf, 'desired_invalid')]:
        before = h.node.rejected[rule]
        forces = [700.0] * 6
        forces[LEG - 1] = value
        h.desired_pub.publish(build_leg_forces(h.now().to_msg(), forces))
        assert wait_for(h.executor, lambda: h.node.rejected[rule] == before + 1, 5.0), value
        assert h.node.desired_force_n == 900.0
    forces = [700.0] * 6
    forces[LEG - 1] = 950.0
    h.desired_pub.publish(build_leg_forces(_offset(h, 1000.0), forces))
    assert wait_for(h.executor, lambda: h.node.rejected['desired_stamp_future'] == 1, 5.0)
    h.desired_pub.publish(build_leg_forces(_offset(h, -100.0), forces))
    assert wait_for(h.executor, lambda: h.node.rejected['desired_stamp_old'] == 1, 5.0)
    h.desired_pub.publish(build_leg_forces(_offset(h, -0.3), forces))    # > 0.25 s
    assert wait_for(h.executor, lambda: h.node.rejected['desired_stamp_old'] == 2, 5.0)
    assert h.node.desired_force_n == 900.0
    h.desired_pub.publish(build_leg_forces(_offset(h, -0.15), forces))   # the sample it
    assert wait_for(h.executor, lambda: h.node.desired_force_n == 950.0, 5.0)  # answers: ok
    h.send_desired(3000.0)                               # the limits themselves are valid
    assert _velocity(h.send_force(800.0)) > 0.0


def test_startup_waiting_is_warn_not_error(ros_context):
    h = Harness(ros_context, overrides=[('watchdog_timeout_s', 0.1)])
    try:
        h.spin_for(1.5)
        levels = [s.level for s in h.statuses()]
        assert levels and all(level == DiagnosticStatus.WARN for level in levels), levels
        assert 'waiting for the first force sample' in h.statuses()[-1].message
        assert all(_velocity(c) == 0.0 for c in h.commands) and h.commands
        h.send_force(800.0)                              # forces flow, no desired force yet
        assert wait_for(h.executor, lambda: 'waiting for the first desired force' in
                        h.statuses()[-1].message, 5.0)
        assert all(s.level == DiagnosticStatus.WARN for s in h.statuses())
        assert h.node.stops == 0
        # A stream that was flowing and stopped is an ERROR.
        assert wait_for(h.executor, lambda: h.statuses()[-1].level == DiagnosticStatus.ERROR
                        and 'no force sample' in h.statuses()[-1].message, 5.0)
    finally:
        h.close()


def test_invalid_force_before_any_valid_sample_is_waiting_after_one_a_fault(ros_context):
    # A CAN driver marks a sensor it has not heard yet NaN: at start-up that is waiting
    # (WARN, no stop counted); once a valid sample came, NaN is a fault (ERROR, a stop).
    h = Harness(ros_context, overrides=[('watchdog_timeout_s', 0.5)])
    try:
        h.send_desired(800.0)
        for _ in range(20):                              # the stream flows, all NaN
            assert _velocity(h.send_force(math.nan)) == 0.0
            h.spin_for(0.02)
        assert h.node.stops == 0 and h.node.rejected['force_invalid'] == 0
        assert 'waiting for a valid force sample' in h.node.stop_reason
        assert h.node.stop_kind is StopKind.WAITING_FORCE and h.node.stop_kind.waiting
        assert all(s.level == DiagnosticStatus.WARN for s in h.statuses()), \
            [(s.level, s.message) for s in h.statuses()]
        h.send_force(800.0)                              # a valid sample: control starts
        assert _velocity(h.send_force(math.nan)) == 0.0
        assert h.node.stops == 1 and h.node.rejected['force_invalid'] == 1
        assert wait_for(h.executor, lambda: h.statuses()[-1].level == DiagnosticStatus.ERROR
                        and 'invalid' in h.statuses()[-1].message, 5.0)
    finally:
        h.close()


def test_safety_limits_cannot_be_loosened_live(harness):
    h = harness
    for name, value in [('watchdog_timeout_s', 10.0), ('watchdog_timeout_s', 0.51),
                        ('max_velocity_m_per_s', 1.0), ('max_velocity_m_per_s', 0.31),
                        ('stamp_tolerance_s', 5.0), ('desired_stamp_max_age_s', 1.0),
                        ('plant.stiffness', 1e-308),
                        ('funnel.a', 1e-300), ('force_desired_max_n', 1e6)]:
        result = h.set(name, value)
        assert not result.successful and name in result.reason, (name, value)
    assert h.set('watchdog_timeout_s', 0.3).successful
    assert h.set('max_velocity_m_per_s', 0.3).successful
    assert not h.set('force_desired_min_n', 3500.0).successful      # above the max
    described = h.node.describe_parameter('watchdog_timeout_s')
    assert 'hard maximum 0.5 s' in described.description
    assert described.floating_point_range[0].to_value == 0.5
    assert h.node.describe_parameter('max_velocity_m_per_s').floating_point_range[0] \
        .to_value == robot.CYLINDER_TOP_SPEED_M_PER_S


def test_issue_reproduction_tiny_a_then_b_is_a_rejection_not_a_crash(harness):
    h = harness
    for name in ('funnel.a', 'funnel.b'):
        result = h.set(name, 1.0e-300)
        assert not result.successful and name in result.reason, result.reason
    h.node.set_parameters([Parameter('require_feasible', value=False)])
    for name, value in [('funnel.a', 1.0), ('funnel.b', 1e-3), ('u_max', 1e-3),
                        ('plant.kp', 10.0)]:
        assert h.set(name, value).successful, name       # smallest accepted values
    h.send_desired(900.0)
    v = _velocity(h.send_force(800.0))
    assert 0.0 < v <= robot.CYLINDER_TOP_SPEED_M_PER_S


def test_random_parameter_sets_through_the_services_keep_commands_finite_and_bounded(
        ros_context):
    from bitnaza_msgs_py.param_fuzz import fuzz_parameters
    h = Harness(ros_context, overrides=[('watchdog_timeout_s', 0.5)])
    try:
        def feed():
            now = h.now().to_msg()
            forces = [700.0] * 6
            forces[LEG - 1] = 900.0
            h.desired_pub.publish(build_leg_forces(now, forces))
            forces[LEG - 1] = 800.0 + 100.0 * math.sin(time.monotonic() * 7.0)
            h.force_pub.publish(build_leg_forces(now, forces))

        h.probe.create_timer(0.01, feed)
        assert wait_for(h.executor, lambda: any(_velocity(c) > 0.0 for c in h.commands), 5.0)

        def check():
            for c in h.commands:
                (v,) = c.velocity
                if not (math.isfinite(v) and abs(v) <= robot.CYLINDER_TOP_SPEED_M_PER_S):
                    return f'command {v!r}'
            for m in h.states:
                if not all(math.isfinite(x) for x in m.data):
                    return f'funnel_state {list(m.data)}'
            return None

        report = fuzz_parameters(h.executor, h.node, cases=150, seed=1, check=check)
        assert report.exceptions == [], report.exceptions[:2]
        assert report.failures == [], report.failures[:5]
        assert report.unanswered == 0
        assert report.accepted > 10 and report.rejected > 10, str(report)
        count = len(h.commands)
        assert wait_for(h.executor, lambda: len(h.commands) > count + 5, 5.0)  # still alive
        assert check() is None
    finally:
        h.close()


def test_use_sim_time_judges_stamps_and_ages_on_the_clock_topic(ros_context):
    from rosgraph_msgs.msg import Clock
    h = Harness(ros_context, overrides=[('watchdog_timeout_s', 0.5), ('use_sim_time', True)])
    try:
        clock_pub = h.probe.create_publisher(Clock, '/clock', 10)

        def set_clock(seconds):
            msg = Clock()
            msg.clock = rclpy.time.Time(seconds=seconds).to_msg()
            clock_pub.publish(msg)
            assert wait_for(h.executor, lambda: abs(
                h.node.get_clock().now().nanoseconds * 1e-9 - seconds) < 1e-6, 5.0)

        def sim(seconds):      # stamps unlike the watchdog's zero commands (stamped now)
            return rclpy.time.Time(seconds=seconds).to_msg()

        # Before the first /clock: nothing to judge a stamp by, a WARN and zero, no ERROR.
        assert _velocity(h.send_force(800.0, stamp=sim(50.0))) == 0.0
        assert 'waiting for the first /clock' in h.node.stop_reason
        assert wait_for(h.executor, lambda: h.statuses() and 'clock' in h.statuses()[-1].message,
                        5.0)
        assert all(s.level == DiagnosticStatus.WARN for s in h.statuses())
        assert h.node.stops == 0
        set_clock(100.0)
        h.send_desired(900.0)                                 # stamped 100 s (sim)
        v = _velocity(h.send_force(800.0, stamp=sim(99.99), refresh=False))   # 10 ms old
        assert v > 0.0, h.node.stop_reason
        h.spin_for(0.7)                 # wall time passes, sim not: no desired_age stop
        assert _velocity(h.send_force(800.0, stamp=sim(99.995), refresh=False)) > 0.0  # fresh
        wall = rclpy.time.Time(nanoseconds=time.time_ns()).to_msg()
        assert _velocity(h.send_rejected(800.0, wall, 'stamp_future')) == 0.0
        assert 'future' in h.node.stop_reason
        set_clock(101.0)                                      # 1 s of sim time later
        assert _velocity(h.send_force(800.0, stamp=sim(100.999), refresh=False)) == 0.0
        assert 'desired force is 1.000 s old' in h.node.stop_reason
    finally:
        h.close()
