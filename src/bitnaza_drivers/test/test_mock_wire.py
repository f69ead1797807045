"""The mock robot's wire face in one process: the real drivers over the device emulators."""
import math
import os
import sys
import tempfile
import threading
import time

import numpy as np
import pytest
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState
from std_srvs.srv import SetBool

from bitnaza_drivers.mock.mock_wire import (build_mock_wire_graph, EMULATOR_LOG_LENGTH, main,
                                            MockWireNode)
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import build_cylinder_command, parse_imu, parse_leg_forces
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.param_fuzz import fuzz_parameters
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched

pytestmark = pytest.mark.ros

WEIGHT_PER_LEG_N = 712.86          # m g / 6
EMULATOR_THREADS = ('mti300_emulator', 'leg-can-emulator', 'can-rx-')


class WireHarness:
    """The wire graph, a probe node publishing commands, one executor."""

    def __init__(self, context, overrides=()):
        self.nodes = build_mock_wire_graph(
            context=context, mock_overrides=[Parameter('course', value='flat'),
                                             *[Parameter(k, value=v) for k, v in overrides]])
        self.mock = self.nodes[0]
        assert isinstance(self.mock, MockWireNode)
        self.tmpdir = os.path.dirname(self.mock.imu_port)
        self.probe = rclpy.create_node('wire_probe', context=context)
        self.executor = make_executor('auto', context=context)
        for node in [*self.nodes, self.probe]:
            self.executor.add_node(node)
        self.imu, self.force = [], []
        p = self.probe
        subs = [p.create_subscription(Imu, contract.IMU_DATA.name, self.imu.append,
                                      qos_for(contract.IMU_DATA)),
                p.create_subscription(JointState, contract.LEGS_FORCE.name, self.force.append,
                                      qos_for(contract.LEGS_FORCE))]
        self.command_pubs = [p.create_publisher(JointState, contract.cylinder_command_topic(i),
                                                qos_for(contract.CYLINDER_COMMAND))
                             for i in contract.LEG_NUMBERS]
        assert wait_for_matched(self.executor, subs + self.command_pubs, 15.0)
        self.enable = p.create_client(SetBool, contract.LEGS_ENABLE.name)
        self.set_params = p.create_client(SetParameters, '/mock_hardware/set_parameters')
        for client in (self.enable, self.set_params):
            assert client.wait_for_service(timeout_sec=15.0)
        self.velocities = None

    def spin(self, duration_s):
        """Spin ``duration_s``, publishing ``self.velocities`` (if set) at ~50 Hz."""
        deadline = time.monotonic() + duration_s
        next_command = 0.0
        while time.monotonic() < deadline:
            if self.velocities is not None and time.monotonic() >= next_command:
                stamp = self.mock.get_clock().now().to_msg()    # simulated with sim_time
                for leg, pub, v in zip(contract.LEG_NUMBERS, self.command_pubs,
                                       self.velocities):
                    pub.publish(build_cylinder_command(stamp, leg, v))
                next_command = time.monotonic() + 0.02
            self.executor.spin_once(timeout_sec=0.005)

    def call(self, client, request, timeout_s=10.0):
        future = client.call_async(request)
        deadline = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < deadline:
            self.spin(0.01)
        assert future.done(), 'no service answer'
        return future.result()

    def targets(self):
        emu = self.mock.can_emulator
        return np.array([emu.target_velocity_m_per_s(leg) for leg in contract.LEG_NUMBERS])

    def extension(self):
        return self.mock.simulator.rod_extension_m()

    def close(self):
        self.executor.shutdown()
        for node in [*self.nodes, self.probe]:
            node.destroy_node()


@pytest.fixture
def wire(ros_context):
    h = WireHarness(ros_context)
    yield h
    h.close()
    # Every emulator and driver thread has ended, the pty and its directory are gone.
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and any(
            t.name.startswith(EMULATOR_THREADS) for t in threading.enumerate()):
        time.sleep(0.05)
    assert not [t.name for t in threading.enumerate() if t.name.startswith(EMULATOR_THREADS)]
    assert not os.path.exists(h.tmpdir)


def test_drivers_publish_the_simulated_robot_and_commands_move_its_rods(wire):
    h = wire
    assert wait_for(h.executor, lambda: h.imu and h.force, 15.0), 'drivers publish nothing'
    h.imu.clear()
    h.force.clear()
    start = time.monotonic()
    h.spin(3.0)
    elapsed = time.monotonic() - start
    imu_rate = len(h.imu) / elapsed
    force_rate = len(h.force) / elapsed
    # Two shared cores: generous bounds around the nominal 20 Hz and 250 Hz.
    assert 12.0 < imu_rate < 23.0, imu_rate
    assert 120.0 < force_rate < 280.0, force_rate
    imu = parse_imu(h.imu[-1])
    assert imu.orientation_valid
    sim = h.mock.simulator
    # IMU model noise (0.1 deg bias + 0.1 deg Gauss-Markov + white): within 0.6 deg of truth.
    assert abs(imu.roll_rad - sim.roll_rad) < math.radians(0.6)
    assert abs(imu.pitch_rad - sim.pitch_rad) < math.radians(0.6)
    fed = h.mock.last_imu                       # what went over the wire (float32)
    assert imu.roll_rad == pytest.approx(fed.roll_rad, abs=1e-3)
    assert imu.pitch_rad == pytest.approx(fed.pitch_rad, abs=1e-3)
    assert imu.linear_acceleration_m_per_s2[2] == pytest.approx(9.81, abs=0.05)
    forces = np.array(parse_leg_forces(h.force[-1]))
    assert np.isfinite(forces).all()
    assert forces == pytest.approx([WEIGHT_PER_LEG_N] * 6, abs=30.0)
    # Nothing moves before /legs/enable; then leg 1 follows its command both ways.
    h.velocities = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]
    h.spin(0.3)
    assert h.extension() == pytest.approx([0.080] * 6, abs=1e-6)
    response = h.call(h.enable, SetBool.Request(data=True))
    assert response.success, response.message
    before = h.extension()
    h.spin(1.0)
    moved = h.extension() - before
    assert 0.02 < moved[0] < 0.06, moved                  # ~0.05 m/s for ~1 s
    assert np.abs(moved[1:]).max() < 2e-3, moved
    assert h.targets()[0] == pytest.approx(0.05, abs=1e-6)
    h.velocities = [-0.05, 0.0, 0.0, 0.0, 0.0, 0.0]
    before = h.extension()
    h.spin(0.6)
    moved = h.extension() - before
    assert -0.04 < moved[0] < -0.01, moved


def test_silent_force_sensor_set_through_the_parameter_service_stops_every_leg(wire):
    h = wire
    assert wait_for(h.executor, lambda: h.force and np.isfinite(
        parse_leg_forces(h.force[-1])).all(), 15.0)
    h.velocities = [0.02] * 6
    assert h.call(h.enable, SetBool.Request(data=True)).success
    h.spin(0.5)
    assert h.targets() == pytest.approx([0.02] * 6, abs=1e-6)
    request = SetParameters.Request(
        parameters=[Parameter('fault.force_silent_leg', value=3).to_parameter_msg()])
    result = h.call(h.set_params, request).results[0]
    assert result.successful, result.reason
    h.force.clear()
    h.spin(0.5)
    efforts = np.array(parse_leg_forces(h.force[-1]))
    assert math.isnan(efforts[2]) and np.isfinite(np.delete(efforts, 2)).all()
    assert h.targets() == pytest.approx([0.0] * 6, abs=1e-9)      # every drive stopped
    held = h.extension()
    h.spin(0.3)
    assert h.extension() == pytest.approx(held, abs=2e-4)
    assert not h.call(h.enable, SetBool.Request(data=True)).success


def _ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_sim_time_wire_face_publishes_clock_and_the_drivers_stamp_on_it(ros_context):
    h = WireHarness(ros_context, overrides=[('sim_time', True)])
    try:
        mock = h.mock
        assert mock.sim_clock is not None
        for node in h.nodes:
            assert node.get_parameter('use_sim_time').value is True, node.get_name()
        clock = []
        h.probe.create_subscription(ClockMsg, '/clock', clock.append, 10)
        assert wait_for(h.executor, lambda: h.force and clock and np.isfinite(
            parse_leg_forces(h.force[-1])).all(), 15.0), 'drivers publish nothing'
        h.velocities = [0.02] * 6
        # The drivers' force timeout is wall time: on a starved machine enabling may be
        # refused (force stale) a few times first.
        deadline = time.monotonic() + 15.0
        while not h.call(h.enable, SetBool.Request(data=True)).success:
            assert time.monotonic() < deadline, 'enable refused for 15 s'
            h.spin(0.1)
        h.force.clear()
        ticks0, sim0 = mock.stats['ticks'], mock.simulator.time_s
        h.spin(1.5)
        ticks = mock.stats['ticks'] - ticks0
        # One fixed 4 ms step per tick; the drivers' stamps are the simulated clock.
        assert mock.simulator.time_s - sim0 == pytest.approx(ticks * 0.004, abs=1e-9)
        assert len(h.force) > 100
        stamps = [_ns(m.header.stamp) for m in h.force]
        assert all(b >= a for a, b in zip(stamps, stamps[1:]))
        assert abs(stamps[-1] - mock.sim_clock.now_ns) < 200_000_000
        assert (h.extension() > 0.080 + 0.01).all()           # the drives moved the rods
        # The emulators' test logs stay bounded (1.5 s is ~2000 RPDOs).
        assert len(mock.can_emulator.received) <= EMULATOR_LOG_LENGTH
        assert len(mock.imu_emulator.received) <= EMULATOR_LOG_LENGTH
    finally:
        h.close()


def test_parameter_fuzz_of_the_wire_face(wire):
    """Random sets of the mock's parameters: it survives, answers, keeps ticking; the
    drives never get a target beyond the cylinders' top speed."""
    h = wire
    mock = h.mock
    assert wait_for(h.executor, lambda: h.force, 15.0)
    h.velocities = [0.02] * 6

    def check():
        sim = mock.simulator
        if not all(math.isfinite(x) for x in (sim.roll_rad, sim.pitch_rad, sim.heave_m)):
            return 'non-finite simulator state'
        targets = h.targets()
        if not (np.isfinite(targets).all() and np.abs(targets).max() <= 0.3 + 1e-9):
            return f'drive targets {targets.tolist()}'
        h.force.clear()
        h.imu.clear()
        h.spin(0.005)
        return None

    ticks_before = mock.stats['ticks']
    report = fuzz_parameters(h.executor, mock, cases=60, seed=3, check=check)
    assert report.exceptions == [], report.exceptions[:3]
    assert report.failures == [], report.failures[:5]
    assert report.unanswered == 0
    assert report.accepted > 5 and report.rejected > 5, str(report)
    assert mock.stats['ticks'] > ticks_before + 50


# -- main(): a start-up error is a reason and 2, a callback's error a traceback and 1 ---------
def _no_emulator_threads_left():
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and any(
            t.name.startswith(EMULATOR_THREADS) for t in threading.enumerate()):
        time.sleep(0.05)
    return not [t.name for t in threading.enumerate() if t.name.startswith(EMULATOR_THREADS)]


def test_main_refuses_bad_start_up_parameters_with_the_reason_and_exit_code_2(
        ros_domain, monkeypatch, capfd):
    import bitnaza_drivers.mock.mock_wire as mock_wire

    def started(*_args, **_kwargs):
        raise AssertionError('the graph started with a start-up error')
    monkeypatch.setattr(mock_wire, 'spin_until_shutdown', started)   # fail, never hang
    monkeypatch.setenv('AMENT_PREFIX_PATH', sys.prefix)     # config/ of the source tree
    # A value the file does not set: a global -p loses to the node's --params-file.
    assert main(args=['mock_wire', '--ros-args', '-p', 'force_rate_hz:=5.0']) == 2
    err = capfd.readouterr().err
    assert err.startswith('[mock_wire] ') and 'force_rate_hz' in err, err
    assert 'Traceback' not in err
    assert _no_emulator_threads_left()


def test_main_ends_a_callback_error_with_its_traceback_and_exit_code_1(
        ros_domain, monkeypatch, capfd):
    calls = []
    original = MockWireNode._tick

    def failing_tick(self):
        calls.append(1)
        if len(calls) == 50:
            # A ValueError too: only a start-up error may end with code 2 and no traceback.
            raise ValueError('injected in the wire tick')
        original(self)
    monkeypatch.setattr(MockWireNode, '_tick', failing_tick)
    monkeypatch.setenv('AMENT_PREFIX_PATH', sys.prefix)
    assert main(args=['mock_wire']) == 1
    assert len(calls) == 50                     # it stopped at the error
    err = capfd.readouterr().err
    assert 'stopping after an error' in err
    assert 'ValueError: injected in the wire tick' in err
    assert _no_emulator_threads_left()          # every node destroyed: emulators stopped


def test_start_up_values_are_refused_before_a_pty_a_bus_or_a_temp_dir_exists(
        ros_context, tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, 'tempdir', str(tmp_path))     # the node's own temp dir
    with pytest.raises(ValueError, match='must differ'):
        MockWireNode(context=ros_context, parameter_overrides=[
            Parameter('fault.force_silent_leg', value=2),
            Parameter('fault.force_stuck_leg', value=2)])
    assert list(tmp_path.iterdir()) == []
    assert _no_emulator_threads_left()
