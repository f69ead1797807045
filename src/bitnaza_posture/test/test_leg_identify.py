"""
leg_identify against the mock robot (mock_hardware, topic face) with a known plant.

The identified K must be within 5 % of the physics' and the lag within 20 %, also after
changing the physics (K x 1.4, a slower actuator); a force limit aborts with zero velocity
commanded from then on; the node refuses to move legs that are not enabled or a robot that
is not on the ground.
"""
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import rclpy
import yaml
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from bitnaza_drivers.mock.mock_hardware_node import MockHardwareNode
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import parse_cylinder_command, seconds_from_time
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for
from bitnaza_posture import funnel
from bitnaza_posture.funnel_controller_node import FunnelControllerNode
from bitnaza_posture.system.leg_identify import LegIdentifyNode, Outcome

pytestmark = pytest.mark.ros

LEG = 2
# The mock and leg_identify share one process on a loaded 2-core machine: a stall of 0.1 s
# happens. These tolerances keep the mock's stop rules and leg_identify's stale rule from
# firing on the test machine's stalls; the stale-sensor test breaks the rule on purpose.
MOCK_TOLERANCE = [Parameter('command_timeout_s', value=0.3),
                  Parameter('force_timeout_s', value=0.3)]
STALE_TIMEOUT_S = 0.3


class Harness:
    """The mock robot, leg_identify and a probe of leg 2's commands on one executor."""

    def __init__(self, context, tmp_path, stiffness=36000.0, tau=0.02, auto_enable=True,
                 identify=()):
        self.simulator = RobotSimulator(SimulationParameters(
            spring_stiffness_n_per_m=stiffness, cylinder_time_constant_s=tau))
        self.mock = MockHardwareNode(simulator=self.simulator, context=context,
                                     parameter_overrides=[
                                         Parameter('auto_enable', value=auto_enable),
                                         Parameter('diagnostics_period_s', value=0.2),
                                         *MOCK_TOLERANCE])
        self.out = str(tmp_path / 'identification')
        overrides = [Parameter('legs', value=str(LEG)), Parameter('duration_s', value=2.5),
                     Parameter('output_dir', value=self.out),
                     Parameter('start_timeout_s', value=3.0),
                     Parameter('stale_timeout_s', value=STALE_TIMEOUT_S)]
        overrides += [Parameter(name, value=value) for name, value in identify]
        self.node = LegIdentifyNode(context=context, parameter_overrides=overrides)
        self.probe = rclpy.create_node('probe', context=context)
        self.commands = []
        self.probe.create_subscription(
            JointState, contract.cylinder_command_topic(LEG),
            lambda m: self.commands.append((seconds_from_time(m.header.stamp),
                                            parse_cylinder_command(m, LEG))),
            qos_for(contract.CYLINDER_COMMAND))
        self.executor = make_executor(context=context)
        for node in (self.mock, self.node, self.probe):
            self.executor.add_node(node)

    def run(self, timeout_s=60.0):
        assert wait_for(self.executor, lambda: self.node.finished, timeout_s), \
            f'leg_identify still {self.node.state.value} after {timeout_s} s'

    def close(self):
        for node in (self.node, self.mock, self.probe):
            self.executor.remove_node(node)
            node.destroy_node()


@pytest.fixture
def harness_factory(ros_context, tmp_path):
    made = []

    def make(**kwargs):
        h = Harness(ros_context, tmp_path, **kwargs)
        made.append(h)
        return h
    yield make
    for h in made:
        h.close()


@pytest.mark.parametrize('stiffness, tau', [(36000.0, 0.02), (36000.0 * 1.4, 0.05)],
                         ids=['nominal', 'stiffer-slower'])
def test_identification_follows_the_plant(harness_factory, ros_context, config_dir, stiffness,
                                          tau):
    h = harness_factory(stiffness=stiffness, tau=tau)
    h.run()
    assert h.node.outcome == Outcome.IDENTIFIED, h.node.reason
    r = h.node.results
    assert r['stiffness_n_per_m'] == pytest.approx(stiffness, rel=0.05)
    assert r['time_constant_s'] == pytest.approx(tau, rel=0.2)
    assert 3.0 < r['noise_rms_n'] < 7.0, 'the mock sensors have 5 N of noise'
    # The parameter file loads into funnel_controller and is feasible there.
    with open(h.node.yaml_path) as f:
        values = yaml.safe_load(f)['/**']['ros__parameters']
    assert values['plant.stiffness'] == pytest.approx(stiffness, rel=0.05)
    params = funnel.FunnelParameters(
        a_n=values['funnel.a'], b_per_s=values['funnel.b'], xi_n=values['funnel.xi'],
        rho5=values['event.rho5'], varrho=values['event.varrho'], u_max=values['u_max'],
        kp_n_per_s=values['plant.kp'], stiffness_n_per_m=values['plant.stiffness'],
        force_rate_bound_n_per_s=values['force_rate_bound_n_per_s'],
        disturbance_rate_bound_n_per_s=values['disturbance_rate_bound_n_per_s'])
    assert funnel.feasibility(params).feasible
    # Loaded after the package's file, as docs/commissioning.md says: every key declared,
    # every value taken (require_feasible would refuse an infeasible set at start-up).
    controller = FunnelControllerNode(
        context=ros_context, namespace=f'/leg_{LEG}',
        parameter_overrides=[Parameter('leg', value=LEG)],
        cli_args=['--ros-args',
                  '--params-file', os.path.join(config_dir, 'funnel_controller.yaml'),
                  '--params-file', h.node.yaml_path])
    try:
        for name, value in values.items():
            assert controller.get_parameter(name).value == value, name
    finally:
        controller.destroy_node()
    report = open(os.path.join(h.out, 'identification.md')).read()
    assert '## Where the corrected Theorem 1 holds' in report
    assert os.path.isfile(os.path.join(h.out, f'identification_leg_{LEG}.png'))
    assert json.load(open(os.path.join(h.out, 'identification.json')))['outcome'] == \
        'identified'
    moving = [v for _, v in h.commands if v != 0.0]
    assert moving and max(abs(v) for v in moving) <= 0.01 + 1e-12, 'small bounded steps'
    assert h.commands[-1][1] == 0.0


def test_a_force_limit_aborts_with_zero_velocity(harness_factory):
    # 713 N static, 5 N noise: 760 N is reached only by the excitation (K_eff x 2.6 mm).
    h = harness_factory(identify=[('force_max_n', 760.0)])
    h.run()
    assert h.node.outcome == Outcome.ABORTED
    assert 'force' in h.node.reason and 'outside the limits 200 .. 760 N' in h.node.reason
    stop = h.node.stopped_at_stamp_s
    assert any(v != 0.0 for t, v in h.commands if t < stop), 'the leg was moving'
    after = [v for t, v in h.commands if t >= stop]
    assert len(after) >= 5 and all(v == 0.0 for v in after), after
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline and abs(h.simulator.rod_velocity_m_per_s()[LEG - 1]) > 1e-4:
        h.executor.spin_once(timeout_sec=0.01)
    assert abs(h.simulator.rod_velocity_m_per_s()[LEG - 1]) <= 1e-4, 'the rod stopped'


@pytest.mark.parametrize('case', ['not enabled', 'not on the ground'])
def test_refuses_with_a_reason(harness_factory, case):
    if case == 'not enabled':
        h = harness_factory(auto_enable=False)
        expected = 'the legs are not enabled'
    else:
        h = harness_factory(identify=[('ground_force_min_n', 1000.0)])
        expected = 'the robot is not on the ground: legs [1, 2, 3, 4, 5, 6] carry less than'
    h.run(timeout_s=20.0)
    assert h.node.outcome == Outcome.REFUSED
    assert h.node.reason.startswith(expected), h.node.reason
    assert all(v == 0.0 for _, v in h.commands), 'nothing moved'


def test_a_stale_sensor_aborts_with_zero_velocity(harness_factory):
    h = harness_factory(identify=[('duration_s', 10.0)])
    assert wait_for(h.executor, lambda: any(v != 0.0 for _, v in h.commands), 20.0)
    h.executor.remove_node(h.mock)          # the driver goes silent mid-motion
    h.run(timeout_s=10.0)
    h.executor.add_node(h.mock)             # for close()
    assert h.node.outcome == Outcome.ABORTED
    assert h.node.reason.startswith('stale sensor data: no sample for'), h.node.reason
    stop = h.node.stopped_at_stamp_s
    # The stamps went through builtin_interfaces/Time (integer ns) and back to float: allow
    # that rounding (well under a microsecond), nothing more.
    assert max(t for t, v in h.commands if v != 0.0) <= stop + 1e-6, 'no motion answered later'
    tail = h.commands[[i for i, (_, v) in enumerate(h.commands) if v != 0.0][-1] + 1:]
    assert len(tail) >= 5, 'zero velocity kept being commanded after the abort'


def test_ctrl_c_of_the_executable_leaves_zero_velocity(ros_context, tmp_path):
    """SIGINT to ``leg_identify`` (run as ros2 run runs it) mid-motion: zero from then on."""
    simulator = RobotSimulator()
    mock = MockHardwareNode(simulator=simulator, context=ros_context, parameter_overrides=[
        Parameter('auto_enable', value=True), Parameter('diagnostics_period_s', value=0.2),
        *MOCK_TOLERANCE])
    probe = rclpy.create_node('probe', context=ros_context)
    received = []
    probe.create_subscription(
        JointState, contract.cylinder_command_topic(LEG),
        lambda m: received.append((time.monotonic(), parse_cylinder_command(m, LEG))),
        qos_for(contract.CYLINDER_COMMAND))
    executor = make_executor(context=ros_context)
    executor.add_node(mock)
    executor.add_node(probe)
    src = os.path.join(os.path.dirname(__file__), '..', '..')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.join(src, pkg) for pkg in ('bitnaza_posture', 'bitnaza_drivers',
                                            'bitnaza_msgs_py')]
        + [os.environ.get('PYTHONPATH', '')]))
    process = subprocess.Popen(
        [sys.executable, '-m', 'bitnaza_posture.system.leg_identify', '--ros-args',
         '-p', f"legs:='{LEG}'", '-p', 'duration_s:=20.0',
         '-p', f'stale_timeout_s:={STALE_TIMEOUT_S}', '-p', 'start_timeout_s:=30.0',
         '-p', f'output_dir:={tmp_path}'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sent = exited = None
    try:
        moving = wait_for(executor, lambda: sum(v != 0.0 for _, v in received) > 20
                          or process.poll() is not None, 40.0) and process.poll() is None
        if moving:
            process.send_signal(signal.SIGINT)
            sent = time.monotonic()
            exited = wait_for(executor, lambda: process.poll() is not None, 15.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        output = process.stdout.read()
        executor.remove_node(mock)
        executor.remove_node(probe)
        mock.destroy_node()
        probe.destroy_node()
    assert sent is not None, f'leg_identify never moved the leg:\n{output}'
    assert exited, f'leg_identify did not exit after SIGINT:\n{output}'
    assert process.returncode == 1, output
    assert 'SIGINT: stopped by the operator' in output
    late = [v for t, v in received if t > sent + 0.3]
    assert late and all(v == 0.0 for v in late), late
    assert received[-1][1] == 0.0
    assert 'Traceback' not in output
