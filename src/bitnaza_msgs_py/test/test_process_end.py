"""
Every way a process of the suite ends runs its nodes' clean-up (node_tools.run_node).

A node started by ``run_node`` in a process of its own: SIGINT, SIGTERM, SIGHUP and SIGQUIT,
also while a timer callback is running, end it with exit code 0, no traceback, and
``destroy_node`` reached; an exception in a callback ends it with exit code 1 after
``destroy_node``. With rclpy's own handlers SIGHUP and SIGQUIT would kill the process
without any clean-up, and SIGTERM would shut the context down inside the callback.
"""
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

pytestmark = pytest.mark.ros

TOP = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))))

NODE_SCRIPT = textwrap.dedent("""
    import sys, time
    from rclpy.node import Node
    from bitnaza_msgs_py.node_tools import run_node

    MODE = sys.argv[1]

    class Probe(Node):
        def __init__(self):
            super().__init__('process_end_probe')
            self.ticks = 0
            self.create_timer(0.01, self._tick)

        def _tick(self):
            self.ticks += 1
            if self.ticks == 20:
                print('READY', flush=True)
            if MODE == 'busy' and self.ticks > 20:
                time.sleep(0.3)           # a signal lands inside this callback
            if MODE == 'raise' and self.ticks == 30:
                raise RuntimeError('callback failure on purpose')

        def destroy_node(self):
            print('DESTROYED after', self.ticks, 'ticks', flush=True)
            super().destroy_node()

    sys.exit(run_node(Probe, args=['--ros-args', '--log-level', 'warn']))
""")


def _start(mode, domain):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain),
               PYTHONPATH=os.pathsep.join([os.path.join(TOP, 'src', 'bitnaza_msgs_py'),
                                           os.environ.get('PYTHONPATH', '')]))
    return subprocess.Popen([sys.executable, '-c', NODE_SCRIPT, mode], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_ready(proc, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if 'READY' in line:
            return lines
    proc.kill()
    raise AssertionError(f'the node never got ready: {"".join(lines)}')


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM, signal.SIGHUP,
                                    signal.SIGQUIT], ids=lambda s: signal.Signals(s).name)
@pytest.mark.parametrize('mode', ['idle', 'busy'])
def test_every_stop_signal_runs_destroy_node_and_exits_0(ros_domain, signum, mode):
    proc = _start(mode, ros_domain)
    _wait_ready(proc)
    time.sleep(0.05)
    proc.send_signal(signum)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert 'DESTROYED' in out, out
    assert 'Traceback' not in out and 'FATAL' not in out, out


def test_an_exception_in_a_callback_still_runs_destroy_node(ros_domain):
    proc = _start('raise', ros_domain)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 1, out
    assert 'callback failure on purpose' in out, out
    assert out.index('callback failure on purpose') < out.index('DESTROYED'), out
    assert 'DESTROYED after 30 ticks' in out, out
