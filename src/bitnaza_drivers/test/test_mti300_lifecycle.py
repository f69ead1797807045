"""The MTi-300 driver as a managed node, driven through its lifecycle services on a pty."""
import os
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import Transition
import pytest
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

from bitnaza_drivers.imu import xbus_framing as framing
from bitnaza_drivers.imu.mti300_node import (Mti300DriverNode,
                                             open_serial_port)
from bitnaza_drivers.imu.mti300_settings import Session
from bitnaza_drivers.mock.mti300_emulator import ImuState, Mti300Emulator
from bitnaza_msgs_py.lifecycle_tools import ManagedState
from bitnaza_msgs_py.messages import parse_imu
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import DIAGNOSTICS_QOS, SENSOR_QOS
from bitnaza_msgs_py.testing import call_service, LifecycleClient, wait_for

pytestmark = pytest.mark.ros

_CONFIGURE = Transition.TRANSITION_CONFIGURE
_ACTIVATE = Transition.TRANSITION_ACTIVATE
_DEACTIVATE = Transition.TRANSITION_DEACTIVATE
_CLEANUP = Transition.TRANSITION_CLEANUP
_SHUTDOWN = {'unconfigured': Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,
             'inactive': Transition.TRANSITION_INACTIVE_SHUTDOWN,
             'active': Transition.TRANSITION_ACTIVE_SHUTDOWN}


def _fds_on(path):
    """Return how many file descriptors of this process are open on ``path``."""
    target = os.path.realpath(path)
    count = 0
    for fd in os.listdir('/proc/self/fd'):
        try:
            count += os.readlink(f'/proc/self/fd/{fd}') == target
        except OSError:
            pass
    return count


class Orchestrator:
    """The driver, a probe node with the lifecycle clients, both on one executor."""

    def __init__(self, context, port_path, autostart=False, opener=open_serial_port, **params):
        self.ports = []           # every port the driver opened (pyserial objects)

        def factory(path, baudrate):
            port = opener(path, baudrate)
            self.ports.append(port)
            return port
        overrides = [Parameter('port', value=port_path), Parameter('autostart', value=autostart),
                     Parameter('reconnect_backoff_min_s', value=0.1),
                     Parameter('reconnect_backoff_max_s', value=0.5)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = Mti300DriverNode(context=context, port_factory=factory,
                                     parameter_overrides=overrides)
        self.probe = rclpy.create_node('orchestrator', context=context)
        self.imu, self.diag = [], []
        self.probe.create_subscription(Imu, '/imu/data', self.imu.append, SENSOR_QOS)
        self.probe.create_subscription(DiagnosticArray, '/diagnostics', self.diag.append,
                                       DIAGNOSTICS_QOS)
        # The suite's executor (run_node's): it must answer the lifecycle services.
        self.executor = make_executor('events', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.lifecycle = LifecycleClient(self.probe, self.executor, 'mti300_driver')
        assert self.lifecycle.change.wait_for_service(timeout_sec=10.0)
        assert self.lifecycle.get.wait_for_service(timeout_sec=10.0)

    def wait(self, predicate, timeout_s=10.0):
        return wait_for(self.executor, predicate, timeout_s)

    def spin_for(self, duration_s):
        wait_for(self.executor, lambda: False, duration_s)

    def _call(self, client, request):
        return call_service(self.executor, client, request)

    def transition(self, transition_id) -> bool:
        return self.lifecycle.transition(transition_id)

    def state(self) -> str:
        return self.lifecycle.state()

    def status(self, since=0):
        """Wait for a /diagnostics message after the first ``since``; return its status."""
        assert self.wait(lambda: len(self.diag) > since, 10.0), 'no /diagnostics'
        return self.diag[-1].status[0]

    def fresh_status(self):
        """Return a status published after now (the state it reports is the current one)."""
        return self.status(len(self.diag))

    @staticmethod
    def values(status):
        return {kv.key: kv.value for kv in status.values}

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


@pytest.fixture
def orchestrate(ros_context):
    made = []

    def make(port_path, **kwargs):
        rig = Orchestrator(ros_context, port_path, **kwargs)
        made.append(rig)
        return rig
    yield make
    for rig in made:
        rig.close()


@pytest.fixture
def emulator():
    emu = Mti300Emulator(state=ImuState(roll_rad=0.1, pitch_rad=-0.05)).start()
    yield emu
    emu.stop()


def test_full_cycle_through_the_lifecycle_services(orchestrate, emulator):
    rig = orchestrate(emulator.link_path)
    tty = emulator.link_path
    rig.spin_for(0.5)
    # Unconfigured: nothing happens by itself, the device is not touched.
    assert rig.state() == 'unconfigured'
    assert rig.node.managed_state is ManagedState.UNCONFIGURED
    assert emulator.received == [] and rig.ports == [] and rig.imu == []
    status = rig.fresh_status()
    assert rig.values(status)['lifecycle'] == 'unconfigured'
    assert status.level == DiagnosticStatus.WARN
    assert status.message == 'unconfigured: waiting for configure (lifecycle services)'

    # configure: the port opens; the handshake runs while inactive.
    emulator_fds = _fds_on(tty)
    assert rig.transition(_CONFIGURE)
    assert rig.state() == 'inactive'
    assert rig.wait(lambda: rig.node.session is Session.MEASURING, 10.0), 'no handshake'
    assert emulator.rate_hz == 20 and emulator.measuring
    assert rig.node.device_id == 0x03701234 and rig.node.firmware == '1.8.2'
    assert _fds_on(tty) == emulator_fds + 1 and rig.ports[-1].is_open
    # Inactive: the device streams and is read, nothing is published.
    frames0 = int(rig.values(rig.fresh_status())['frames'])
    rig.spin_for(1.0)
    status = rig.fresh_status()
    values = rig.values(status)
    assert int(values['frames']) >= frames0 + 10, 'the inactive driver stopped reading'
    assert values['lifecycle'] == 'inactive' and status.level == DiagnosticStatus.WARN
    assert status.message == 'inactive: the device streams, nothing published'
    assert rig.imu == [] and rig.node.counters['imu_published'] == 0

    # activate: samples arrive.
    assert rig.transition(_ACTIVATE)
    assert rig.state() == 'active'
    assert rig.wait(lambda: len(rig.imu) >= 10, 10.0), 'no imu/data after activate'
    assert parse_imu(rig.imu[-1]).roll_rad == pytest.approx(0.1, abs=1e-5)
    assert rig.wait(lambda: rig.values(rig.status()).get('lifecycle') == 'active'
                    and rig.status().level == DiagnosticStatus.OK, 5.0)

    # deactivate: no more samples, while the device goes on streaming into the port.
    assert rig.transition(_DEACTIVATE)
    assert rig.state() == 'inactive'
    published = rig.node.counters['imu_published']
    rig.spin_for(0.3)                       # samples already on their way over DDS
    received = len(rig.imu)
    frames0 = int(rig.values(rig.fresh_status())['frames'])
    rig.spin_for(1.5)
    assert len(rig.imu) == received, 'samples arrived after deactivate'
    assert rig.node.counters['imu_published'] == published
    assert int(rig.values(rig.fresh_status())['frames']) >= frames0 + 10

    # cleanup: the port is closed.
    assert rig.transition(_CLEANUP)
    assert rig.state() == 'unconfigured'
    assert not rig.ports[-1].is_open
    assert _fds_on(tty) == emulator_fds, 'the driver still holds the port'
    assert rig.node.session is Session.DISCONNECTED
    status = rig.fresh_status()
    assert rig.values(status)['lifecycle'] == 'unconfigured'
    assert rig.values(status)['session'] == 'disconnected'
    requests = len(emulator.received)

    # configure again: a new port, a new handshake, and it streams once active.
    assert rig.transition(_CONFIGURE)
    assert len(rig.ports) == 2 and rig.ports[-1].is_open
    assert rig.wait(lambda: rig.node.session is Session.MEASURING, 10.0)
    assert framing.MID_GOTO_CONFIG in emulator.received[requests:]
    assert framing.MID_GOTO_MEASUREMENT in emulator.received[requests:]
    assert rig.transition(_ACTIVATE)
    count = len(rig.imu)
    assert rig.wait(lambda: len(rig.imu) >= count + 5, 10.0)
    assert rig.node.counters['reconnects'] == 0, 'a configure is not a reconnection'


def test_configure_fails_without_a_device_and_says_why(orchestrate, tmp_path, capfd):
    path = str(tmp_path / 'ttyMTi300')            # nothing there yet
    rig = orchestrate(path)
    assert not rig.transition(_CONFIGURE)
    assert rig.state() == 'unconfigured'
    assert rig.node.managed_state is ManagedState.UNCONFIGURED
    assert rig.ports == [] and rig.node.session is Session.DISCONNECTED
    status = rig.fresh_status()
    assert status.level == DiagnosticStatus.WARN
    assert status.message.startswith(f'unconfigured: configure failed: cannot open {path}')
    assert 'No such file or directory' in status.message
    assert rig.values(status)['lifecycle'] == 'unconfigured'
    assert f'configure failed: cannot open {path}' in capfd.readouterr().err   # logged
    assert not rig.transition(_ACTIVATE), 'an unconfigured driver cannot be activated'
    assert rig.imu == []
    # The same request succeeds once a device is at that path: the reason was the device.
    emu = Mti300Emulator(path).start()
    try:
        assert rig.transition(_CONFIGURE)
        assert rig.transition(_ACTIVATE)
        assert rig.wait(lambda: len(rig.imu) >= 3, 10.0)
        assert rig.fresh_status().message != status.message
    finally:
        rig.transition(_CLEANUP)
        emu.stop()


def test_a_silent_port_never_blocks_the_executor_and_diagnostics_say_why(orchestrate):
    master, slave = os.openpty()        # a port that opens, with no device behind it
    path = os.ttyname(slave)
    try:
        rig = orchestrate(path, configure_timeout_s=0.3)
        # Another node's timer on the same executor, as leg_can_driver's cycle in bringup:
        # its drives stop when the executor is blocked for 0.3 s.
        ticks = []
        rig.probe.create_timer(0.01, lambda: ticks.append(time.monotonic()))
        rig.spin_for(0.3)
        assert rig.transition(_CONFIGURE), 'the port opened: configure succeeds'
        assert rig.state() == 'inactive'
        assert rig.wait(lambda: rig.node.counters['configuration_failures'] >= 2, 10.0)
        status = rig.status()
        assert status.level == DiagnosticStatus.WARN, status
        assert rig.wait(lambda: rig.status().message.startswith(
            'waiting for the device: configuration failed: no answer to goto_config within '
            '0.3 s'), 5.0), rig.status()
        assert rig.transition(_ACTIVATE)
        rig.spin_for(1.0)
        assert rig.imu == [] and rig.node.counters['imu_published'] == 0
        assert os.read(master, 4096).startswith(bytes.fromhex('FA FF 30 00'))  # GoToConfig
        # Each failed handshake closed its port before the next one opened.
        assert len(rig.ports) >= 2 and not any(port.is_open for port in rig.ports[:-1])
        gaps = [b - a for a, b in zip(ticks, ticks[1:])]
        assert len(ticks) > 100 and max(gaps) < 0.25, max(gaps)
    finally:
        os.close(master)
        os.close(slave)


class _RefusingEmulator(Mti300Emulator):
    """A device that answers SetOutputConfiguration with error 0x28 (device error)."""

    def _set_output(self, payload):
        self._reply(framing.MID_ERROR, b'\x28')


def test_a_device_fault_is_an_error_and_nothing_is_published(orchestrate):
    emu = _RefusingEmulator().start()
    try:
        rig = orchestrate(emu.link_path)
        assert rig.transition(_CONFIGURE)
        assert rig.transition(_ACTIVATE)
        assert rig.wait(lambda: rig.node.counters['configuration_failures'] >= 1, 10.0)
        assert rig.wait(lambda: rig.status().level == DiagnosticStatus.ERROR, 5.0)
        status = rig.status()
        assert status.message.startswith('device fault: configuration failed')
        assert '0x28' in status.message
        assert rig.values(status)['lifecycle'] == 'active'
        rig.spin_for(0.5)
        assert rig.imu == [] and rig.node.counters['imu_published'] == 0
    finally:
        emu.stop()


def test_autostart_waits_for_the_device_then_reaches_active_and_streams(orchestrate,
                                                                        tmp_path):
    path = str(tmp_path / 'ttyMTi300')
    rig = orchestrate(path, autostart=True)
    assert rig.wait(lambda: rig.diag and rig.status().message.startswith(
        f'waiting for the device: cannot open {path}'), 10.0), rig.status()
    assert rig.state() == 'unconfigured' and rig.status().level == DiagnosticStatus.WARN
    emu = Mti300Emulator(path, state=ImuState(pitch_rad=0.2)).start()
    try:
        # Retried every AUTOSTART_RETRY_S: active without any service call.
        assert rig.wait(lambda: rig.node.managed_state is ManagedState.ACTIVE,
                        Mti300DriverNode.AUTOSTART_RETRY_S + 10.0)
        assert rig.state() == 'active'
        assert rig.wait(lambda: len(rig.imu) >= 5, 10.0)
        assert parse_imu(rig.imu[-1]).pitch_rad == pytest.approx(0.2, abs=1e-5)
        assert emu.rate_hz == 20
        # An operator's deactivate is not undone by autostart.
        assert rig.transition(_DEACTIVATE)
        rig.spin_for(Mti300DriverNode.AUTOSTART_RETRY_S + 0.5)
        assert rig.state() == 'inactive'
        assert rig.values(rig.fresh_status())['lifecycle'] == 'inactive'
    finally:
        rig.transition(_CLEANUP)
        emu.stop()


class _BrokenPort:
    """A port that opens; the first one made raises an unexpected error on its first write."""

    in_waiting = 0
    broken = [True]

    def __init__(self, path, baudrate):
        self.is_open = True
        self.written = b''

    def read(self, size=1):
        return b''

    def write(self, data):
        if self.broken.pop() if self.broken else False:
            raise RuntimeError('adapter firmware bug')
        self.written += data
        return len(data)

    def close(self):
        self.is_open = False


def test_a_transition_that_raises_closes_the_port_and_leaves_the_node_unconfigured(
        orchestrate):
    rig = orchestrate('/dev/ttyFAKE', opener=_BrokenPort)
    assert not rig.transition(_CONFIGURE)          # on_configure raised: on_error ran
    assert rig.state() == 'unconfigured'
    assert rig.node.managed_state is ManagedState.UNCONFIGURED
    assert len(rig.ports) == 1 and not rig.ports[0].is_open, 'on_error left the port open'
    # The node still works: the next configure opens a port and starts the handshake.
    assert rig.transition(_CONFIGURE)
    assert rig.state() == 'inactive' and rig.ports[1].is_open
    assert rig.ports[1].written.startswith(bytes.fromhex('FA FF 30 00'))      # GoToConfig


def test_autostart_is_read_only(orchestrate, emulator):
    rig = orchestrate(emulator.link_path)
    (result,) = rig.node.set_parameters([Parameter('autostart', value=True)])
    assert not result.successful
    assert rig.node.get_parameter('autostart').value is False


@pytest.mark.parametrize('from_state', ['unconfigured', 'inactive', 'active'])
def test_shutdown_from_any_state_closes_the_port(orchestrate, emulator, from_state):
    rig = orchestrate(emulator.link_path)
    emulator_fds = _fds_on(emulator.link_path)
    if from_state != 'unconfigured':
        assert rig.transition(_CONFIGURE)
    if from_state == 'active':
        assert rig.transition(_ACTIVATE)
        assert rig.wait(lambda: len(rig.imu) >= 3, 10.0)
    assert rig.state() == from_state
    assert rig.transition(_SHUTDOWN[from_state])
    assert rig.state() == 'finalized'
    assert rig.node.managed_state is ManagedState.FINALIZED
    assert all(not port.is_open for port in rig.ports)
    assert _fds_on(emulator.link_path) == emulator_fds
    count = len(rig.imu)
    rig.spin_for(0.5)
    status = rig.fresh_status()
    assert rig.values(status)['lifecycle'] == 'finalized'
    assert status.message.startswith('finalized')
    assert len(rig.imu) <= count + 2          # at most what was in flight
    assert not rig.transition(_CONFIGURE), 'a finalized node cannot be configured again'


def test_an_unmanaged_process_ends_cleanly_on_a_signal_while_unconfigured(ros_domain):
    # autostart false and no orchestrator: the process idles unconfigured, SIGTERM ends it.
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), ROS_DOMAIN_ID=str(ros_domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'bitnaza_drivers.imu.mti300_node', '--ros-args',
         '-p', 'port:=/nonexistent/ttyMTi300', '-p', 'autostart:=false'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        time.sleep(3.0)
        assert proc.poll() is None, 'the unconfigured driver exited by itself'
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=20)
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert code == 0, out
    assert 'Traceback' not in out and 'configure failed' not in out, out
