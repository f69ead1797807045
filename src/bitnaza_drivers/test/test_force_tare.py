"""
The force-sensor tare: the ROS-free core, then /legs/tare on the CAN driver and the mock.

Each refusal (legs enabled, a sensor stale, the spread too large) is provoked and its reason
asserted; an accepted tare is seen on /legs/force, on /diagnostics, in the parameter and in
the file, which loads into a new node with ``--params-file``.
"""
import math
import os
import time

import can
import pytest
import rclpy
import yaml
from can_fixtures import no_leaked_buses, unique_channel  # noqa: F401 - fixture
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.force_tare import (default_output_path, ForceTare, offsets_document,
                                             read_offsets, TareConfig, TareError, TareRefusal,
                                             write_offsets)
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.contract import LEG_NUMBERS as LEGS
from bitnaza_msgs_py.messages import build_cylinder_command, parse_leg_forces
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched

NAN = math.nan
ZEROS = (0.0,) * 6


def _fed(tare, forces, cycles, enabled=False):
    for _ in range(cycles):
        tare.feed(forces, enabled)
    return tare


# -- the core -------------------------------------------------------------------------------
def test_accepted_tare_is_the_mean_and_is_subtracted():
    tare = ForceTare(TareConfig(samples=4, max_spread_n=1.0))
    for k in range(4):
        tare.feed([10.0 * leg + (0.2 if k % 2 else -0.2) for leg in LEGS], False)
    result = tare.request()
    assert result.accepted and result.refusal is None
    assert result.offsets_n == pytest.approx([10.0 * leg for leg in LEGS])
    assert result.spreads_n == pytest.approx([0.4] * 6)
    assert result.samples == (4,) * 6
    assert result.message.startswith('tare: offsets [N] leg_1 10.000, leg_2 20.000')
    assert tare.offsets_n == ZEROS                     # applied by the owner, not here
    tare.config = TareConfig(samples=4, max_spread_n=1.0, offsets_n=result.offsets_n)
    corrected = tare.corrected([12.0, 20.0, NAN, 40.0, 50.0, 60.0])
    assert corrected[:2] == pytest.approx((2.0, 0.0)) and math.isnan(corrected[2])


def test_refused_while_the_legs_are_enabled_and_until_a_window_passed_disabled():
    tare = _fed(ForceTare(TareConfig(samples=5)), [100.0] * 6, 10, enabled=True)
    result = tare.request()
    assert result.refusal is TareRefusal.ENABLED and not result.accepted
    assert result.message.startswith('tare refused (legs enabled): disable the legs')
    assert result.offsets_n == ZEROS
    _fed(tare, [100.0] * 6, 4)                         # disabled for 4 of 5 cycles
    result = tare.request()
    assert result.refusal is TareRefusal.ENABLED
    assert 'the legs were enabled 4 cycles ago; 5 samples' in result.message
    _fed(tare, [100.0] * 6, 1)
    assert tare.request().accepted


def test_refused_when_a_sensor_was_stale_within_the_window():
    tare = ForceTare(TareConfig(samples=5))
    assert tare.request().refusal is TareRefusal.STALE          # nothing yet
    _fed(tare, [100.0] * 6, 5)
    tare.feed([100.0, 100.0, NAN, 100.0, 100.0, 100.0], False)   # leg_3 once invalid
    _fed(tare, [100.0] * 6, 3)
    result = tare.request()
    assert result.refusal is TareRefusal.STALE
    assert result.message == ('tare refused (sensor stale): leg_3: 3 of 5 fresh samples')
    _fed(tare, [100.0] * 6, 2)
    assert tare.request().accepted


def test_refused_when_the_spread_exceeds_the_limit():
    tare = ForceTare(TareConfig(samples=3, max_spread_n=2.0))
    for value in (100.0, 101.0, 102.5):                # leg_6 spreads 2.5 N (moving robot)
        tare.feed([100.0] * 5 + [value], False)
    result = tare.request()
    assert result.refusal is TareRefusal.SPREAD
    assert 'leg_6: 2.500 N > tare.max_spread_n = 2 N' in result.message
    assert 'leg_5' not in result.message
    tare.feed([100.0] * 5 + [102.0], False)           # the window moves on: 101 .. 102.5
    tare.feed([100.0] * 5 + [102.0], False)
    assert tare.request().accepted


def test_a_new_window_length_starts_again_and_bad_settings_are_rejected():
    tare = _fed(ForceTare(TareConfig(samples=3)), [1.0] * 6, 3)
    assert tare.request().accepted
    tare.config = TareConfig(samples=6)
    assert tare.request().refusal is TareRefusal.STALE
    tare.config = TareConfig(samples=6, max_spread_n=5.0)     # same length: window kept
    _fed(tare, [1.0] * 6, 6)
    assert tare.request().accepted
    for bad in (dict(samples=0), dict(max_spread_n=0.0), dict(offsets_n=(0.0,) * 5),
                dict(offsets_n=(NAN,) * 6)):
        with pytest.raises(TareError):
            TareConfig(**bad)
    with pytest.raises(TareError):
        tare.feed([1.0] * 5, False)


def test_offsets_file_loads_back_and_replaces_atomically(tmp_path, monkeypatch):
    path = write_offsets(str(tmp_path / 'sub' / 'offsets.yaml'), '/leg_can_driver',
                         [1.23456, -2.0, 3.0, 4.0, 5.0, 6.0])
    assert read_offsets(path, '/leg_can_driver') == (1.2346, -2.0, 3.0, 4.0, 5.0, 6.0)
    assert read_offsets(path, 'leg_can_driver')[0] == 1.2346
    with open(path, encoding='utf-8') as handle:
        assert yaml.safe_load(handle) == offsets_document('/leg_can_driver',
                                                          [1.23456, -2, 3, 4, 5, 6])
    with pytest.raises(TareError, match='no block'):
        read_offsets(path, '/mock_hardware')
    assert os.listdir(tmp_path / 'sub') == ['offsets.yaml']     # no temporary left
    monkeypatch.setenv('ROS_HOME', str(tmp_path))
    assert default_output_path() == str(tmp_path / 'leg_force_offsets.yaml')


# -- the nodes ------------------------------------------------------------------------------
class Probe:
    """A probe node beside the node under test: forces, diagnostics, the services."""

    def __init__(self, context, node):
        self.node = node
        self.probe = rclpy.create_node('tare_probe', context=context)
        self.executor = make_executor('single', context=context)
        self.executor.add_node(node)
        self.executor.add_node(self.probe)
        self.forces = []
        self.diagnostics = []
        self.velocity = None
        p = self.probe
        subs = [p.create_subscription(JointState, contract.LEGS_FORCE.name, self.forces.append,
                                      qos_for(contract.LEGS_FORCE)),
                p.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                      self.diagnostics.append, qos_for(contract.DIAGNOSTICS))]
        self.pubs = [p.create_publisher(JointState, contract.cylinder_command_topic(leg),
                                        qos_for(contract.CYLINDER_COMMAND)) for leg in LEGS]
        p.create_timer(0.01, self._command)
        assert wait_for_matched(self.executor, subs + self.pubs, 10.0)
        self.tare_client = p.create_client(Trigger, contract.LEGS_TARE.name)
        self.enable_client = p.create_client(SetBool, contract.LEGS_ENABLE.name)

    def _command(self):
        if self.velocity is not None:
            stamp = self.probe.get_clock().now().to_msg()
            for leg, pub in zip(LEGS, self.pubs):
                pub.publish(build_cylinder_command(stamp, leg, self.velocity))

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(request)
        assert wait_for(self.executor, future.done, 10.0)
        return future.result()

    def tare(self):
        return self.call(self.tare_client, Trigger.Request())

    def enable(self, on=True):
        return self.call(self.enable_client, SetBool.Request(data=on))

    def wait_cycles(self, count, counter, timeout_s=30.0):
        """Spin until ``counter()`` grew by ``count`` (a starved node cycles slower)."""
        start = counter()
        assert wait_for(self.executor, lambda: counter() >= start + count, timeout_s), \
            f'{counter() - start} of {count} cycles in {timeout_s} s'

    def spin(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.005)

    def fresh_forces(self, count=1, timeout_s=10.0):
        """Return the mean of the next ``count`` messages of /legs/force."""
        start = len(self.forces)
        assert wait_for(self.executor, lambda: len(self.forces) >= start + count, timeout_s)
        rows = [parse_leg_forces(m) for m in self.forces[start:start + count]]
        return [sum(r[i] for r in rows) / count for i in range(6)]

    def wait_all_valid(self, timeout_s=30.0):
        assert wait_for(self.executor, lambda: self.forces and all(
            math.isfinite(f) for f in parse_leg_forces(self.forces[-1])), timeout_s), \
            'forces never all valid'

    def overall(self):
        """Return the key-values of the node's overall status in the last /diagnostics."""
        name = self.node.get_name()
        assert wait_for(self.executor, lambda: any(
            s.name == name for a in self.diagnostics[-1:] for s in a.status), 10.0)
        status = next(s for s in self.diagnostics[-1].status if s.name == name)
        return {kv.key: kv.value for kv in status.values}

    def close(self):
        self.executor.shutdown()
        self.probe.destroy_node()


class DriverRig:
    """leg_can_driver on a virtual bus with the CAN emulator."""

    FORCES = [650.0 + 10.0 * leg for leg in LEGS]

    def __init__(self, context, overrides=()):
        from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
        from bitnaza_drivers.mock.can_emulator import LegCanEmulator
        channel = unique_channel()
        self.ebus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
        self.mbus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
        self.emu = LegCanEmulator(self.ebus)
        for leg, force in zip(LEGS, self.FORCES):
            self.emu.set_force(leg, force)
        self.emu.start()
        self.node = LegCanDriverNode(self.mbus, context=context, parameter_overrides=[
            # Generous: this machine stalls a process for up to ~0.25 s under load.
            Parameter('command_timeout_s', value=0.4), Parameter('force_timeout_s', value=0.4),
            Parameter('diagnostics_period_s', value=0.2), Parameter('tare.samples', value=50)]
            + [Parameter(k, value=v) for k, v in overrides])
        self.io = Probe(context, self.node)

    def ready(self):
        self.io.wait_all_valid()
        assert wait_for(self.io.executor, lambda: all(
            d.configured for d in self.node.master.drives.values()), 30.0)
        # A full window of 50 samples, however slowly a loaded machine runs the cycle: the
        # tare takes one sample per sense phase, and a starved executor can run the next
        # tick before a SYNC's sense phase (that SYNC gives no sample).
        self.io.wait_cycles(60, lambda: self.node.stats['sense_phases'])

    def close(self):
        self.io.close()
        self.node.destroy_node()
        self.emu.stop()
        self.mbus.shutdown()
        self.ebus.shutdown()


@pytest.fixture
def driver(ros_context, no_leaked_buses, tmp_path):  # noqa: F811
    rig = DriverRig(ros_context, overrides=[('tare.output_path',
                                             str(tmp_path / 'offsets.yaml'))])
    yield rig
    rig.close()


def test_driver_tare_accepted_applied_reported_written_and_loadable(
        driver, ros_context, tmp_path):
    from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
    rig = driver
    rig.ready()
    assert rig.io.fresh_forces(5) == pytest.approx(rig.FORCES, abs=0.5)
    response = rig.io.tare()
    assert response.success, response.message
    path = str(tmp_path / 'offsets.yaml')
    assert response.message.endswith(f'written to {path}')
    offsets = list(rig.node.get_parameter('force_offset_n').value)
    assert offsets == pytest.approx(rig.FORCES, abs=0.2)
    # Applied before publishing: the published forces are now about zero.
    assert rig.io.fresh_forces(10) == pytest.approx(ZEROS, abs=0.2)
    assert read_offsets(path, '/leg_can_driver') == pytest.approx(offsets, abs=1e-3)
    assert wait_for(rig.io.executor, lambda: rig.io.overall()['force_offset_n'].startswith(
        f'{offsets[0]:.3f}'), 5.0)
    assert rig.io.overall()['tare'].startswith('tare: offsets [N] leg_1 ')
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    loaded = LegCanDriverNode(bus, context=ros_context,
                              cli_args=['--ros-args', '--params-file', path])
    try:
        assert list(loaded.get_parameter('force_offset_n').value) == \
            pytest.approx(offsets, abs=1e-3)
    finally:
        loaded.destroy_node()
        bus.shutdown()


def test_driver_tare_refused_while_enabled_and_right_after(driver):
    rig = driver
    rig.ready()
    assert rig.io.enable().success
    response = rig.io.tare()
    assert not response.success
    assert response.message.startswith('tare refused (legs enabled)'), response.message
    assert rig.io.enable(False).success
    response = rig.io.tare()
    assert not response.success
    # Between the two calls a cycle or two may have run, never 50.
    assert 'the legs were enabled ' in response.message
    assert ' cycles ago; 50 samples with the legs disabled' in response.message
    assert list(rig.node.get_parameter('force_offset_n').value) == list(ZEROS)
    assert rig.io.fresh_forces(3) == pytest.approx(rig.FORCES, abs=0.5)


def test_driver_tare_refused_with_a_silent_sensor(driver):
    rig = driver
    rig.ready()
    rig.emu.silence_sensor(5)
    assert wait_for(rig.io.executor, lambda: math.isnan(parse_leg_forces(
        rig.io.forces[-1])[4]), 5.0)
    response = rig.io.tare()
    assert not response.success
    assert response.message.startswith('tare refused (sensor stale): leg_5: 0 of 50'), \
        response.message
    assert 'leg_4' not in response.message
    assert list(rig.node.get_parameter('force_offset_n').value) == list(ZEROS)


def test_driver_tare_refused_when_the_spread_is_too_large(ros_context, no_leaked_buses,  # noqa
                                                          tmp_path):
    # The emulator's load cells have 0.05 N of noise: a 0.001 N limit cannot be met.
    rig = DriverRig(ros_context, overrides=[('tare.max_spread_n', 0.001),
                                            ('tare.output_path', str(tmp_path / 'o.yaml'))])
    try:
        rig.ready()
        response = rig.io.tare()
        assert not response.success
        assert response.message.startswith('tare refused (spread too large): leg_1: '), \
            response.message
        assert '> tare.max_spread_n = 0.001 N' in response.message
        assert not os.path.exists(tmp_path / 'o.yaml')
        assert wait_for(rig.io.executor,
                        lambda: rig.io.overall()['tare'] == response.message, 5.0)
    finally:
        rig.close()


def test_the_stop_rules_judge_the_raw_force_not_the_tared_one(ros_context, tmp_path,
                                                              no_leaked_buses):  # noqa: F811
    """After a tare of ~670 N a raw 2100 N is out of a 2000 N range, published ~1430 N."""
    rig = DriverRig(ros_context, overrides=[('force_max_n', 2000.0),
                                            ('tare.output_path', str(tmp_path / 'o.yaml'))])
    try:
        rig.ready()
        assert rig.io.tare().success
        assert rig.io.enable().success, 'enable'
        rig.io.velocity = 0.01
        assert wait_for(rig.io.executor, lambda: all(
            rig.emu.last_rpdo(leg)[1] == 10000 for leg in LEGS), 5.0)
        rig.emu.set_force(2, 1900.0)                # raw in range, published ~1230 N
        rig.io.spin(0.3)
        assert rig.node.last_result.decision.enabled
        assert rig.io.fresh_forces(3)[1] == pytest.approx(1900.0 - 670.0, abs=0.5)
        rig.emu.set_force(2, 2100.0)                # raw out of range, tared ~1430 N
        assert wait_for(rig.io.executor, lambda: all(
            rig.emu.last_rpdo(leg)[1] == 0 for leg in LEGS), 3.0)
        reasons = rig.node.last_result.decision.reasons
        assert any(r.startswith('leg_2: force') for r in reasons), reasons
        assert all(rig.emu.drive_state(leg) != cia402.State.OPERATION_ENABLED
                   or rig.emu.last_rpdo(leg)[1] == 0 for leg in LEGS)
    finally:
        rig.io.velocity = None
        rig.close()


# -- the mock ---------------------------------------------------------------------------------
class MockRig:
    """mock_hardware (topic face), low sensor noise so that published values are exact."""

    def __init__(self, context, tmp_path, overrides=()):
        from bitnaza_drivers.mock.mock_hardware_node import MockHardwareNode
        self.path = str(tmp_path / 'mock_offsets.yaml')
        self.node = MockHardwareNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in [
                ('force_noise_stddev_n', 0.5), ('force_bias_stddev_n', 20.0), ('seed', 3),
                ('command_timeout_s', 0.4), ('force_timeout_s', 0.4),
                ('diagnostics_period_s', 0.2), ('tare.samples', 50),
                ('tare.output_path', self.path), *overrides]])
        self.io = Probe(context, self.node)

    def full_window(self):
        """Spin until the mock ticked more than a window (50 samples)."""
        self.io.wait_cycles(60, lambda: self.node.stats['ticks'])

    def close(self):
        self.io.close()
        self.node.destroy_node()


def test_mock_tare_accepted_applied_written_and_loadable(ros_context, tmp_path):
    from bitnaza_drivers.mock.mock_hardware_node import MockHardwareNode
    rig = MockRig(ros_context, tmp_path)
    try:
        rig.io.wait_all_valid()
        rig.full_window()
        before = rig.io.fresh_forces(20)
        response = rig.io.tare()
        assert response.success, response.message
        offsets = list(rig.node.get_parameter('force_offset_n').value)
        assert offsets == pytest.approx(before, abs=1.0)
        assert len(set(round(o) for o in offsets)) > 1          # the biases differ per leg
        assert rig.io.fresh_forces(20) == pytest.approx(ZEROS, abs=1.0)
        assert read_offsets(rig.path, '/mock_hardware') == pytest.approx(offsets, abs=1e-3)
        assert wait_for(rig.io.executor, lambda: rig.io.overall()[
            'force_offset_n'].startswith(f'{offsets[0]:.3f}'), 5.0)
        loaded = MockHardwareNode(context=ros_context,
                                  cli_args=['--ros-args', '--params-file', rig.path])
        try:
            assert list(loaded.get_parameter('force_offset_n').value) == \
                pytest.approx(offsets, abs=1e-3)
        finally:
            loaded.destroy_node()
    finally:
        rig.close()


@pytest.mark.parametrize('case', ['enabled', 'stale', 'spread'])
def test_mock_tare_refusals_name_their_reason(ros_context, tmp_path, case):
    overrides = {'stale': [('fault.force_silent_leg', 3)],
                 'spread': [('tare.max_spread_n', 0.01)]}.get(case, [])
    rig = MockRig(ros_context, tmp_path, overrides)
    try:
        rig.full_window()
        if case == 'enabled':
            rig.io.wait_all_valid()
            rig.io.velocity = 0.0
            assert rig.io.enable().success
        response = rig.io.tare()
        assert not response.success
        expected = {'enabled': 'tare refused (legs enabled)',
                    'stale': 'tare refused (sensor stale): leg_3: 0 of 50 fresh samples',
                    'spread': 'tare refused (spread too large): leg_1: '}[case]
        assert response.message.startswith(expected), response.message
        assert list(rig.node.get_parameter('force_offset_n').value) == list(ZEROS)
        assert not os.path.exists(rig.path)
    finally:
        rig.io.velocity = None
        rig.close()
