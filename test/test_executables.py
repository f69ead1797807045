"""
Each installed executable starts the way ``ros2 run`` starts it, shows up in the ROS graph,
takes ``ros2 param set`` calls over the parameter services and ends cleanly (exit code 0, no
traceback) on each of SIGINT (Ctrl-C), SIGTERM, SIGHUP (a closed SSH session) and SIGQUIT.

(``ros2 run PKG EXE ARGS`` runs ``install/PKG/lib/PKG/EXE ARGS``; the ros2 CLI itself is not
on PyPI, so the test runs that file directly with the same arguments.)
"""
import os
import signal
import subprocess
import time

import pytest
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter

from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.testing import wait_for

pytestmark = pytest.mark.ros

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
INSTALL = os.path.join(TOP, 'install')


def _share(pkg, name):
    return os.path.join(INSTALL, pkg, 'share', pkg, 'config', name)


# (package, executable, arguments, node namespace, node name, (param, good, bad) or None)
CASES = [
    ('bitnaza_posture', 'funnel_controller',
     ['-r', '__ns:=/leg_3', '-p', 'leg:=3', '--params-file',
      _share('bitnaza_posture', 'funnel_controller.yaml')],
     '/leg_3', 'funnel_controller', ('funnel.b', 5.0, -1.0)),
    ('bitnaza_posture', 'impedance_controller',
     ['-r', '__ns:=/leg_2', '-p', 'leg:=2', '--params-file',
      _share('bitnaza_posture', 'impedance_controller.yaml')],
     '/leg_2', 'impedance_controller', ('impedance.k', 120.0, -5.0)),
    ('bitnaza_posture', 'posture_planner',
     ['--params-file', _share('bitnaza_posture', 'posture_planner.yaml')],
     '/', 'posture_planner', ('force_rate_limit_n_per_s', 1500.0, -1.0)),
    ('bitnaza_drivers', 'mock_hardware',
     ['--params-file', _share('bitnaza_drivers', 'mock_hardware.yaml')],
     '/', 'mock_hardware', None),
    ('bitnaza_drivers', 'mti300_driver',
     ['--params-file', _share('bitnaza_drivers', 'mti300_driver.yaml'),
      '-p', 'port:=/nonexistent/tty_for_test'],
     '/', 'mti300_driver', ('rate_hz', 40, 33)),
    ('bitnaza_drivers', 'leg_can_driver',
     ['--params-file', _share('bitnaza_drivers', 'leg_can_driver.yaml'),
      '-p', 'interface:=virtual', '-p', 'channel:=exec_test'],
     '/', 'leg_can_driver', None),
]


def _set(executor, node, target, name, value):
    client = node.create_client(SetParameters, f'{target}/set_parameters')
    assert client.wait_for_service(timeout_sec=20.0), f'{target}/set_parameters not offered'
    future = client.call_async(SetParameters.Request(
        parameters=[Parameter(name, value=value).to_parameter_msg()]))
    assert wait_for(executor, future.done, 20.0)
    node.destroy_client(client)
    return future.result().results[0]


STOP_SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT]


@pytest.mark.parametrize('signum', STOP_SIGNALS, ids=lambda s: signal.Signals(s).name)
@pytest.mark.parametrize('case', CASES, ids=[c[1] for c in CASES])
def test_executable_runs_like_ros2_run(case, signum, ros_context):
    package, exe, args, namespace, name, param = case
    path = os.path.join(INSTALL, package, 'lib', package, exe)
    assert os.path.isfile(path), f'{path} missing: run make setup'
    process = subprocess.Popen([path, '--ros-args', *args], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, env=dict(os.environ))
    probe = rclpy.create_node('exec_probe', context=ros_context)
    executor = make_executor('single', context=ros_context)
    executor.add_node(probe)
    target = (namespace.rstrip('/') + '/' + name)
    try:
        def present():
            return (name, namespace) in probe.get_node_names_and_namespaces()
        assert wait_for(executor, present, 30.0), \
            f'{target} never appeared; process said: {_output(process)}'
        assert process.poll() is None, f'{exe} died: {_output(process)}'
        if param is not None:
            pname, good, bad = param
            result = _set(executor, probe, target, pname, good)
            assert result.successful, result.reason
            result = _set(executor, probe, target, pname, bad)
            assert not result.successful and result.reason, 'an invalid value was accepted'
        time.sleep(0.5)
        assert process.poll() is None, f'{exe} died: {_output(process)}'
    finally:
        executor.shutdown()
        probe.destroy_node()
        if process.poll() is None:
            process.send_signal(signum)
        try:
            code = process.wait(timeout=15.0)
        except subprocess.TimeoutExpired:
            process.kill()
            code = process.wait()
    output = _output(process)
    assert code == 0, f'{exe} exit code {code} after {signal.Signals(signum).name}: {output}'
    assert 'Traceback' not in output and 'FATAL' not in output, output


def _output(process):
    if process.poll() is None:
        return '(still running)'
    return (process.stdout.read() or '')[-3000:]
