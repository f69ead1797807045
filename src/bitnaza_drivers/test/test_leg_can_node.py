"""leg_can_driver against the emulator, launch-free (virtual bus; one slcan-over-pty test)."""
import math
import os
import time

import can
import pytest
import rclpy
import rclpy.duration
import rclpy.time
import yaml
from can_fixtures import no_leaked_buses, unique_channel  # noqa: F401 - fixture
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import DescribeParameters
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
from bitnaza_drivers.legs.slcan_bus import SlcanBus
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus
from bitnaza_msgs_py import contract, robot
from bitnaza_msgs_py.lifecycle_tools import ManagedState
from bitnaza_msgs_py.messages import build_cylinder_command, parse_leg_forces
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched

pytestmark = pytest.mark.ros
LEGS = contract.LEG_NUMBERS
FORCES = [650.0 + 10.0 * leg for leg in LEGS]


class Harness:
    """Emulator + driver node + a probe node that commands and listens."""

    def __init__(self, context, slcan=False, overrides=(), emulator_kwargs=None, refuse=None):
        if slcan:
            self.ebus = SlcanPtyBus()
            self.mbus = SlcanBus(self.ebus.slave_name, bitrate=1_000_000)
        else:
            channel = unique_channel()
            self.ebus_channel = channel
            self.ebus = can.Bus(interface='virtual', channel=channel,
                                receive_own_messages=False)
            self.mbus = can.Bus(interface='virtual', channel=channel,
                                receive_own_messages=False)
        self.emu = LegCanEmulator(self.ebus, **(emulator_kwargs or {}))
        for leg, force in zip(LEGS, FORCES):
            self.emu.set_force(leg, force)
        if refuse is not None:
            self.emu.refuse_sdo(*refuse)
        self.emu.start()
        self.node = LegCanDriverNode(self.mbus, context=context, parameter_overrides=[
            # Generous: this machine stalls a process for up to ~0.25 s under other suites' load.
            Parameter('command_timeout_s', value=0.4), Parameter('force_timeout_s', value=0.4),
            Parameter('diagnostics_period_s', value=0.2)] + [
                Parameter(name, value=value) for name, value in overrides])
        self.probe = rclpy.create_node('probe', context=context)
        self.executor = make_executor('single', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.forces = None
        self.state = None
        self.velocity = 0.0
        self.stamp_offset_s = 0.0
        self.commanding = True
        self.raw_command = None          # bytes to publish instead of the commands
        self.probe.create_subscription(JointState, contract.LEGS_FORCE.name,
                                       lambda m: setattr(self, 'forces', m),
                                       qos_for(contract.LEGS_FORCE))
        self.probe.create_subscription(JointState, contract.LEGS_CYLINDER_STATE.name,
                                       lambda m: setattr(self, 'state', m),
                                       qos_for(contract.LEGS_CYLINDER_STATE))
        self.pubs = {leg: self.probe.create_publisher(JointState,
                                                      contract.cylinder_command_topic(leg),
                                                      qos_for(contract.CYLINDER_COMMAND))
                     for leg in LEGS}
        self.probe.create_timer(0.01, self._command)
        self.enable_client = self.probe.create_client(SetBool, contract.LEGS_ENABLE.name)
        self.stop_client = self.probe.create_client(Trigger, contract.LEGS_STOP.name)
        self.recover_client = self.probe.create_client(Trigger, contract.LEGS_RECOVER.name)
        assert wait_for_matched(self.executor, list(self.pubs.values()), 10.0)
        # autostart (the default) configures and activates on the first spins.
        assert wait_for(self.executor,
                        lambda: self.node.managed_state is ManagedState.ACTIVE, 10.0)

    def _command(self):
        if self.commanding:
            if self.stamp_offset_s == -math.inf:
                stamp = rclpy.time.Time().to_msg()
            else:
                stamp = (self.probe.get_clock().now()
                         + rclpy.duration.Duration(seconds=self.stamp_offset_s)).to_msg()
            for leg, pub in self.pubs.items():
                pub.publish(self.raw_command if self.raw_command is not None
                            else build_cylinder_command(stamp, leg, self.velocity))

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(request)
        assert wait_for(self.executor, future.done, 10.0)
        return future.result()

    def configured(self):
        return all(d.configured for d in self.node.master.drives.values())

    def enable(self):
        # Generous: over slcan on a pty every drive's guards are written and read back by
        # SDO before NMT start and forces.
        assert wait_for(self.executor, lambda: self.forces is not None and all(
            math.isfinite(f) for f in parse_leg_forces(self.forces))
            and self.configured(), 30.0), 'forces or drive configuration incomplete after 30 s'
        response = self.call(self.enable_client, SetBool.Request(data=True))
        assert response.success, response.message
        assert wait_for(self.executor, lambda: all(
            self.emu.drive_state(leg) == cia402.State.OPERATION_ENABLED for leg in LEGS), 5.0)

    def targets_zero(self):
        return all(self.emu.last_rpdo(leg)[1] == 0 for leg in LEGS)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()
        self.emu.stop()
        self.mbus.shutdown()
        self.ebus.shutdown()


@pytest.fixture
def harness(ros_context, no_leaked_buses):  # noqa: F811
    h = Harness(ros_context)
    yield h
    h.close()


def test_enable_track_publish(harness):
    h = harness
    h.enable()
    assert parse_leg_forces(h.forces) == pytest.approx(FORCES, abs=0.5)
    h.velocity = 0.02
    assert wait_for(h.executor, lambda: all(
        h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0)
    start = [h.emu.rod_extension_m(leg) for leg in LEGS]
    assert wait_for(h.executor, lambda: all(
        h.emu.rod_extension_m(leg) > s + 0.005 for leg, s in zip(LEGS, start)), 5.0)
    assert wait_for(h.executor, lambda: all(
        p > s + 0.004 for p, s in zip(h.state.position, start)), 2.0)
    assert wait_for(h.executor, lambda: all(
        v == pytest.approx(0.02, abs=0.006) for v in h.state.velocity), 2.0), h.state.velocity
    h.velocity = -0.02
    high = [h.emu.rod_extension_m(leg) for leg in LEGS]
    assert wait_for(h.executor, lambda: all(
        h.emu.rod_extension_m(leg) < s - 0.003 for leg, s in zip(LEGS, high)), 5.0)
    diag = h.node.diagnostics()
    assert diag[0].name == 'leg_can_driver' and len(diag) == 1 + 6 + 1
    assert [s.level for s in diag] == [b'\x00'] * 8, [(s.name, s.message) for s in diag]
    values = {kv.key: kv.value for kv in diag[-1].values}
    assert int(values['frames_sent']) > 0 and float(values['bus_load_estimate']) > 0.0
    assert values['state'] == 'up' and diag[-1].message == 'up'
    assert {kv.key: kv.value for kv in diag[0].values}['supervisor_state'] == 'enabled'
    for status in diag[1:7]:
        leg_values = {kv.key: kv.value for kv in status.values}
        assert leg_values['configuration'] == 'configured', leg_values
        assert leg_values['configuration_detail'] == 'configured'


@pytest.mark.parametrize('early', [True, False])
def test_commands_over_dds_are_written_ahead_of_the_tick(ros_context, early,
                                                         no_leaked_buses):  # noqa: F811
    h = Harness(ros_context, overrides=[('early_rpdo', early)])
    try:
        h.enable()
        h.velocity = 0.02
        assert wait_for(h.executor, lambda: all(
            h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0)
        if early:
            # The probe commands at 100 Hz: each command is written ahead from its callback.
            assert wait_for(h.executor, lambda: h.node.master.rpdos_ahead >= 60, 5.0)
        else:
            wait_for(h.executor, lambda: False, 0.5)
            assert h.node.master.rpdos_ahead == 0
        values = {kv.key: kv.value for kv in h.node.diagnostics()[0].values}
        assert int(values['rpdos_ahead']) == h.node.master.rpdos_ahead
        assert int(values['rpdos_ahead_replaced']) <= int(values['rpdos_ahead'])
    finally:
        h.close()


FAULTS = {
    'stale_command': lambda h: setattr(h, 'commanding', False),
    'status_bit': lambda h: h.emu.set_sensor_status(3, status_adc_fault=1),
    'frozen_counter': lambda h: h.emu.freeze_counter(4),
    'silent_sensor': lambda h: h.emu.silence_sensor(5),
    'drive_fault_emcy': lambda h: h.emu.inject_drive_fault(6, 0x2310),
    'heartbeat_loss': lambda h: h.emu.inject_heartbeat_loss(1),
    'legs_stop': lambda h: h.call(h.stop_client, Trigger.Request()),
}
EXPECTED = {'stale_command': 'command stale',
            'status_bit': 'leg_3: force invalid (status_adc_fault)',
            'frozen_counter': 'leg_4: force invalid (counter frozen)',
            'silent_sensor': 'leg_5: force stale',
            'drive_fault_emcy': 'EMCY 0x2310', 'heartbeat_loss': 'leg_1: heartbeat lost',
            'legs_stop': 'quick stop requested'}


@pytest.mark.parametrize('fault', sorted(FAULTS))
def test_every_fault_stops_all_legs(harness, fault):
    h = harness
    h.enable()
    h.velocity = 0.01
    assert wait_for(h.executor, lambda: all(
        h.emu.last_rpdo(leg)[1] == 10000 for leg in LEGS), 5.0)
    t0 = time.monotonic()
    FAULTS[fault](h)
    # One cycle plus the longest timeout (heartbeat 0.5 s), generous margin.
    assert wait_for(h.executor, h.targets_zero, 3.0), [h.emu.last_rpdo(leg) for leg in LEGS]
    elapsed = time.monotonic() - t0
    assert elapsed < 2.0
    reasons = h.node.last_result.decision.reasons
    assert any(EXPECTED[fault] in r for r in reasons), reasons
    assert wait_for(h.executor, lambda: h.node.last_result.decision.quick_stop, 2.0)
    overall = h.node.diagnostics()[0]
    assert overall.level == b'\x02'                      # a stop withholds the output
    assert {kv.key: kv.value for kv in overall.values}['supervisor_state'] == 'stopping'
    moving = [leg for leg in LEGS if h.emu.drive_state(leg) == cia402.State.OPERATION_ENABLED]
    assert wait_for(h.executor, lambda: not [
        leg for leg in LEGS
        if h.emu.drive_state(leg) == cia402.State.OPERATION_ENABLED], 2.0), moving


def test_recover_then_enable(harness):
    h = harness
    h.enable()
    h.emu.inject_drive_fault(2, 0x3210)
    assert wait_for(h.executor, lambda: h.node.master.drives[2].in_fault
                    and h.node.supervisor.faults(), 3.0)
    assert h.targets_zero()
    assert not h.call(h.enable_client, SetBool.Request(data=True)).success
    h.emu.clear_drive_fault(2)
    assert h.call(h.recover_client, Trigger.Request()).success
    assert wait_for(h.executor, lambda: h.emu.drive_state(2) == cia402.State.SWITCH_ON_DISABLED
                    and not h.node.master.drives[2].in_fault, 3.0)
    h.enable()


def test_slcan_pty(ros_context, no_leaked_buses):  # noqa: F811
    h = Harness(ros_context, slcan=True)
    try:
        h.enable()
        assert parse_leg_forces(h.forces) == pytest.approx(FORCES, abs=0.5)
        h.velocity = 0.02
        assert wait_for(h.executor, lambda: all(
            h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0), \
            [(s.name, s.message) for s in h.node.diagnostics()] + \
            [h.emu.last_rpdo(leg) for leg in LEGS]
        h.emu.freeze_counter(2)
        assert wait_for(h.executor, h.targets_zero, 3.0)
    finally:
        h.close()


def test_parameter_file_keys_are_declared(ros_context, config_dir, no_leaked_buses):  # noqa
    path = os.path.join(config_dir, 'leg_can_driver.yaml')
    params = yaml.safe_load(open(path))['leg_can_driver']['ros__parameters']
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    node = LegCanDriverNode(bus, context=ros_context)
    try:
        flat = {}

        def walk(prefix, value):
            if isinstance(value, dict):
                for k, v in value.items():
                    walk(f'{prefix}{k}.', v)
            else:
                flat[prefix[:-1]] = value
        walk('', params)
        for key, value in flat.items():
            assert node.has_parameter(key), key
            declared = node.get_parameter(key).value
            assert type(declared) is type(value) or isinstance(declared, list), key
    finally:
        node.destroy_node()
        bus.shutdown()


# -- command stamps (issue 7, item 6) -------------------------------------------------------
@pytest.mark.parametrize('offset_s, rule', [(1000.0, 'stamp_future'), (-1000.0, 'stamp_old'),
                                            (-math.inf, 'stamp_old'), (0.5, 'stamp_future')],
                         ids=['plus_1000_s', 'minus_1000_s', 'zero_stamp', 'plus_0_5_s'])
def test_commands_with_implausible_stamps_are_rejected_and_counted(harness, offset_s, rule):
    h = harness
    h.enable()
    h.velocity = 0.02
    assert wait_for(h.executor, lambda: all(
        h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0)
    h.stamp_offset_s = offset_s
    # Every such command is refused: the legs stop on the stale-command rule.
    assert wait_for(h.executor, h.targets_zero, 3.0)
    assert any('command stale' in r for r in h.node.last_result.decision.reasons)
    counts = h.node.intake.rejected
    assert all(counts[leg].get(rule, 0) > 3 for leg in LEGS), counts
    assert h.node.stats['bad_commands'] >= 6 * 3
    values = {kv.key: kv.value for kv in h.node.diagnostics()[0].values}
    assert f'leg_3 {rule}' in values['rejected_commands']
    assert not h.call(h.enable_client, SetBool.Request(data=True)).success or \
        wait_for(h.executor, h.targets_zero, 1.0)
    # Fresh stamps drive the legs again once enabled.
    h.stamp_offset_s = 0.0
    h.enable()
    assert wait_for(h.executor, lambda: all(
        h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0)


def test_command_bytes_that_are_no_joint_state_stop_the_legs_and_are_counted(harness):
    # The commands are taken in their wire form and decoded by the driver: bytes that do
    # not decode are refused like a command that breaks the contract, never raised, and
    # without fresh commands the stale-command rule stops the legs.
    h = harness
    h.enable()
    h.velocity = 0.02
    assert wait_for(h.executor, lambda: all(
        h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0)
    valid = serialize_message(build_cylinder_command(h.probe.get_clock().now().to_msg(), 1,
                                                     0.02))
    h.raw_command = valid[:len(valid) // 2]
    assert wait_for(h.executor, h.targets_zero, 3.0)
    assert any('command stale' in r for r in h.node.last_result.decision.reasons)
    counts = h.node.intake.rejected
    assert all(counts[leg].get('contract', 0) > 3 for leg in LEGS), counts
    assert h.node.stats['bad_commands'] >= 6 * 3
    h.raw_command = None
    h.enable()
    assert wait_for(h.executor, lambda: all(
        h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0)


def test_rejected_commands_are_logged_per_leg():
    from bitnaza_drivers.legs.operator_interface import CommandIntake

    class Logger:
        def __init__(self):
            self.lines = []

        def warning(self, text):
            self.lines.append(text)

    class FakeNode:
        logger = Logger()

        def get_logger(self):
            return self.logger

    node = FakeNode()
    intake = CommandIntake(node)
    for i in range(100):                        # leg_1 floods, leg_2 once: both are logged
        intake.reject(1, 'stamp_old', 'old', i * 0.001)
    intake.reject(2, 'stamp_future', 'ahead', 0.1)
    intake.reject(1, 'stamp_old', 'old', 1.05)
    assert [line.split(':')[0] for line in node.logger.lines] == ['leg_1', 'leg_2', 'leg_1']
    assert node.logger.lines[2].endswith('(100 rejected since the last report)')
    assert intake.total() == 102 and intake.rejected[1] == {'stamp_old': 101}


# -- the drives guard themselves: refused configuration ------------------------------------
def test_drive_refusing_its_guards_cannot_be_enabled_reason_everywhere(ros_context,
                                                                       no_leaked_buses):  # noqa
    h = Harness(ros_context, refuse=(4, cia402.OD_CONSUMER_HEARTBEAT, 1))
    try:
        diags = []
        h.probe.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name, diags.append,
                                    qos_for(contract.DIAGNOSTICS))
        assert wait_for(h.executor, lambda: h.node.master.drives[4].config.error is not None
                        and h.forces is not None and all(
                            h.node.master.drives[leg].configured for leg in LEGS if leg != 4),
                        10.0)
        response = h.call(h.enable_client, SetBool.Request(data=True))
        assert not response.success
        assert 'leg_4: 0x1016:1 (heartbeat consumer): write refused (SDO abort 0x08000020' \
            in response.message, response.message
        assert 'leg_1' not in response.message

        def leg_4_error():
            for array in diags:
                for status in array.status:
                    if status.name == 'leg_can_driver: leg_4' and status.level == b'\x02' \
                            and status.message.startswith('guards not configured: 0x1016:1'):
                        return True
            return False
        assert wait_for(h.executor, leg_4_error, 5.0), [
            (st.name, st.level, st.message) for a in diags[-1:] for st in a.status]
        leg_4 = {kv.key: kv.value for kv in h.node.diagnostics()[4].values}
        assert leg_4['configuration'] == 'failed'
        assert leg_4['configuration_detail'].startswith('0x1016:1 (heartbeat consumer)')
        overall = {kv.key: kv.value for kv in h.node.diagnostics()[0].values}
        assert overall['supervisor_state'] == 'disabled'
        assert h.targets_zero()
        assert all(h.emu.drive_state(leg) != cia402.State.OPERATION_ENABLED for leg in LEGS)
    finally:
        h.close()


def test_drives_configured_with_the_parameters(ros_context, no_leaked_buses):  # noqa: F811
    h = Harness(ros_context, overrides=[
        ('heartbeat_consumer_time_s', 0.2), ('abort_connection_option', 1),
        ('drive_heartbeat_period_s', 0.05), ('master_node_id', 100)], emulator_kwargs={
            'master_node_id': 100})
    try:
        h.enable()
        for leg in LEGS:
            assert h.emu.od_value(leg, 0x1016, 1) == (100 << 16) | 200
            assert h.emu.od_value(leg, 0x6007) == 1
            assert h.emu.od_value(leg, 0x1017) == 50
    finally:
        h.close()


@pytest.mark.parametrize('overrides, reason', [
    ([('heartbeat_consumer_time_s', 0.05)], 'at least twice the master heartbeat period'),
    ([('master_heartbeat_period_s', 0.15), ('heartbeat_consumer_time_s', 0.2)],
     'at least twice'),
    ([('drive_heartbeat_period_s', 0.25)], 'drive_heartbeat_period_s must be < '),
])
def test_inconsistent_heartbeats_refused_at_start_up(ros_context, overrides, reason,
                                                     no_leaked_buses):  # noqa: F811
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    try:
        with pytest.raises(ValueError, match=reason):
            LegCanDriverNode(bus, context=ros_context, parameter_overrides=[
                Parameter(n, value=v) for n, v in overrides])
    finally:
        bus.shutdown()


def test_bad_extra_sdo_write_refused_at_start_up(ros_context, no_leaked_buses):  # noqa: F811
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    try:
        with pytest.raises(ValueError, match='drive_sdo_writes: .*needs index,subindex'):
            LegCanDriverNode(bus, context=ros_context, parameter_overrides=[
                Parameter('drive_sdo_writes', Parameter.Type.STRING_ARRAY, ['0x2010,0,2'])])
    finally:
        bus.shutdown()


# -- safety limits cannot be loosened while running (issue 7, item 10) ---------------------
LIMITS = {'command_timeout_s': 10.0, 'force_timeout_s': 10.0, 'max_velocity_m_per_s': 1.0,
          'quick_stop_delay_s': 1.0, 'heartbeat_timeout_s': 5.0,
          'heartbeat_consumer_time_s': 0.4, 'abort_connection_option': 1,
          'force_max_n': 20000.0, 'force_stuck_time_s': 5.0,
          'command_stamp_tolerance_s': 0.5, 'cycle_thread_priority': 50}


def test_safety_limits_are_read_only_and_bounded(harness):
    h = harness
    for name, value in LIMITS.items():
        result = h.node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful, name
        assert 'read-only' in result.reason or 'read only' in result.reason, result.reason
    assert h.node.supervisor.config.command_timeout_s == 0.4
    assert h.node.supervisor.config.max_velocity_m_per_s == 0.3
    client = h.probe.create_client(DescribeParameters, '/leg_can_driver/describe_parameters')
    response = h.call(client, DescribeParameters.Request(names=sorted(LIMITS)))
    for d in response.descriptors:
        assert d.read_only, d.name
        assert 'read-only after start-up' in d.description, (d.name, d.description)
    by_name = {d.name: d for d in response.descriptors}
    assert by_name['max_velocity_m_per_s'].floating_point_range[0].to_value == \
        robot.CYLINDER_TOP_SPEED_M_PER_S
    assert 'top speed' in by_name['max_velocity_m_per_s'].description
    for name in ('command_timeout_s', 'force_timeout_s', 'quick_stop_delay_s',
                 'heartbeat_timeout_s', 'heartbeat_consumer_time_s'):
        assert by_name[name].floating_point_range[0].to_value <= 0.5, name


@pytest.mark.parametrize('name, value', [('max_velocity_m_per_s', 0.31),
                                         ('command_timeout_s', 0.51),
                                         ('force_timeout_s', 10.0),
                                         ('quick_stop_delay_s', 0.6),
                                         ('force_min_n', -20000.0)])
def test_start_up_values_beyond_hard_limits_refused(ros_context, name, value,
                                                    no_leaked_buses):  # noqa: F811
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    try:
        with pytest.raises(Exception, match=name):
            LegCanDriverNode(bus, context=ros_context,
                             parameter_overrides=[Parameter(name, value=value)])
    finally:
        bus.shutdown()


@pytest.mark.parametrize('config', ['leg_can_driver.yaml', 'mock_hardware.yaml'])
def test_config_file_values_are_valid(ros_context, config_dir, config,
                                      no_leaked_buses):  # noqa: F811
    """Every shipped value of the stop rules is within the new bounds (node starts)."""
    from bitnaza_drivers.legs.operator_interface import SAFETY_KEYS
    section = yaml.safe_load(open(os.path.join(config_dir, config)))
    params = next(iter(section.values()))['ros__parameters']
    # The files hold only what differs from the defaults: whatever stop rule they set must
    # still start the driver (the defaults themselves: test_stop_rule_defaults_are_...).
    keys = [k for k in params if k in SAFETY_KEYS or k in (
        'heartbeat_timeout_s', 'master_heartbeat_period_s', 'heartbeat_consumer_time_s',
        'abort_connection_option', 'drive_heartbeat_period_s', 'command_stamp_tolerance_s',
        'cycle_thread_priority', 'sdo_timeout_s', 'sdo_retries', 'cycle_rate_hz')]
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    node = LegCanDriverNode(bus, context=ros_context, parameter_overrides=[
        Parameter(k, value=params[k]) for k in keys])
    try:
        for k in keys:
            assert node.get_parameter(k).value == params[k], k
    finally:
        node.destroy_node()
        bus.shutdown()


# -- real-time priority ---------------------------------------------------------------------
@pytest.mark.parametrize('permitted', [True, False])
def test_cycle_thread_priority(ros_context, monkeypatch, permitted,
                               no_leaked_buses):  # noqa: F811
    import threading
    calls, readers = [], []

    def fake_setscheduler(pid, policy, param):
        calls.append((pid, policy, param.sched_priority, threading.get_ident()))
        readers.append([t.name for t in threading.enumerate() if t.name.startswith('can-rx')])
        if not permitted:
            raise PermissionError(1, 'Operation not permitted')
    monkeypatch.setattr(os, 'sched_setscheduler', fake_setscheduler)
    h = Harness(ros_context, overrides=[('cycle_thread_priority', 80)])
    try:
        assert wait_for(h.executor, lambda: h.node.priority_applied is not None, 5.0)
        assert calls == [(0, os.SCHED_FIFO, 80, threading.get_ident())]  # the cycle's thread
        # Before the bus's reader started: it inherits the policy.
        assert readers == [[]]
        assert [t.name for t in threading.enumerate() if t.name.startswith('can-rx')]
        assert h.node.priority_applied is permitted
        values = {kv.key: kv.value for kv in h.node.diagnostics()[0].values}
        assert values['priority_applied'] == str(permitted)
        h.enable()                                  # the driver works either way
    finally:
        h.close()


# -- CAN plausibility on /diagnostics ---------------------------------------------------------
def test_dropped_frames_counted_on_diagnostics(harness):
    h = harness
    h.enable()
    injector = can.Bus(interface='virtual', channel=h.ebus_channel, receive_own_messages=False)
    try:
        for _ in range(3):
            injector.send(can.Message(arbitration_id=0x183, is_extended_id=True, data=bytes(8)))
            injector.send(can.Message(arbitration_id=0x193, is_remote_frame=True, dlc=6,
                                      is_extended_id=False))
        assert wait_for(h.executor, lambda: h.node.master.links[0].stats.remote_frames == 3,
                        3.0)
        values = {kv.key: kv.value for kv in h.node.diagnostics()[-1].values}
        assert (values['extended_frames'], values['remote_frames']) == ('3', '3')
        assert h.node.last_result.decision.enabled
    finally:
        injector.shutdown()


# -- parameter fuzz through the real services (issue 7, item 9) ----------------------------
def test_parameter_fuzz_node_survives_and_never_commands_out_of_range(harness):
    from bitnaza_msgs_py.param_fuzz import fuzz_parameters
    h = harness
    h.enable()
    h.velocity = 0.35                      # above the top speed: the clamp must hold
    limit = int(robot.CYLINDER_TOP_SPEED_M_PER_S * 1e6)
    applied = []

    def check():
        rpdos = [h.emu.last_rpdo(leg)[1] for leg in LEGS]
        applied.extend(rpdos)
        bad = [t for t in rpdos if abs(t) > limit]
        if bad:
            return f'targets {bad} counts > {limit}'
        result = h.node.last_result
        if not all(math.isfinite(v) and abs(v) <= robot.CYLINDER_TOP_SPEED_M_PER_S
                   for v in result.decision.velocities_m_per_s):
            return f'decision {result.decision.velocities_m_per_s}'
        return None

    cycles = h.node.stats['cycles']
    report = fuzz_parameters(h.executor, h.node, cases=150, seed=1, check=check)
    assert report.exceptions == [], report.exceptions[:2]
    assert report.failures == [], report.failures[:5]
    assert report.unanswered == 0
    assert report.accepted >= 1 and report.rejected > 50, str(report)
    # The parameters that stay live (soft stroke limits) and the bounded ones, harder.
    live = fuzz_parameters(h.executor, h.node, cases=60, seed=2, check=check, names=[
        'stroke_min_m', 'stroke_max_m', 'max_velocity_m_per_s', 'command_timeout_s'])
    assert live.exceptions == [] and live.failures == [] and live.unanswered == 0, str(live)
    assert live.accepted > 10 and live.rejected > 10, str(live)
    assert max(abs(t) for t in applied) == limit          # it moved, at the clamp
    assert h.node.stats['cycles'] > cycles + 50            # the cycle kept running
    assert h.node.supervisor.config.max_velocity_m_per_s == 0.3
    assert h.node.supervisor.config.command_timeout_s == 0.4


# -- the parameter table ------------------------------------------------------------------
def test_stop_rule_defaults_are_the_robots_limits():
    from bitnaza_drivers.legs.leg_can_node import TABLE
    defaults = TABLE.defaults()
    assert defaults['max_velocity_m_per_s'] == robot.CYLINDER_TOP_SPEED_M_PER_S
    assert (defaults['force_min_n'], defaults['force_max_n']) == robot.FORCE_SENSOR_RANGE_N
    assert robot.STROKE_M[0] < defaults['stroke_min_m'] < defaults['stroke_max_m'] \
        < robot.STROKE_M[1]
    assert defaults['command_timeout_s'] <= 0.5 and defaults['force_timeout_s'] <= 0.5


def test_table_defaults_come_from_the_core_dataclasses(ros_context,
                                                       no_leaked_buses):  # noqa: F811
    """Every row with a field takes its core's value (master, safety, tare); the node has it."""
    import dataclasses
    from bitnaza_drivers.legs.force_tare import TareConfig
    from bitnaza_drivers.legs.leg_can_bus import MasterConfig
    from bitnaza_drivers.legs.leg_can_node import TABLE
    from bitnaza_drivers.legs.leg_safety import SafetyConfig
    from bitnaza_drivers.legs.operator_interface import STOP_RULE_PARAMS
    cores = {'master': MasterConfig(), 'safety': SafetyConfig(), 'tare': TareConfig()}
    fields = [row for row in TABLE if row.param.field]
    assert len(fields) >= 27
    for row in fields:
        source, attribute = row.param.field.split('.')
        core = getattr(cores[source], attribute)
        assert row.default == (list(core) if isinstance(core, tuple) else core), row.name
    assert {p.name for p in STOP_RULE_PARAMS} <= set(TABLE.names)
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    node = LegCanDriverNode(bus, context=ros_context, parameter_overrides=[
        Parameter('master_node_id', value=100), Parameter('sdo_retries', value=5),
        Parameter('drive_sdo_writes', Parameter.Type.STRING_ARRAY, ['0x2010,0,2,20'])])
    try:
        for name, default in TABLE.defaults().items():
            if name in ('master_node_id', 'sdo_retries', 'drive_sdo_writes'):
                continue
            value = node.get_parameter(name).value
            assert (list(value) if isinstance(default, list) else value) == default, name
        # The values map back onto the cores the master and the supervisor run with.
        assert (node.config.master_node_id, node.config.sdo_retries) == (100, 5)
        assert node.config.extra_sdo_writes == (cia402.SdoWrite(0x2010, 0, 2, 20, 'extra'),)
        assert dataclasses.replace(node.config, master_node_id=127, sdo_retries=3,
                                   extra_sdo_writes=()) == MasterConfig()
        assert node.supervisor.config == SafetyConfig()
    finally:
        node.destroy_node()
        bus.shutdown()


def test_live_stroke_limits_reach_the_supervisor_and_are_checked(harness):
    h = harness
    result = h.node.set_parameters([Parameter('stroke_max_m', value=0.1)])[0]
    assert result.successful, result.reason
    assert h.node.supervisor.config.stroke_max_m == 0.1
    result = h.node.set_parameters([Parameter('stroke_min_m', value=0.12)])[0]
    assert not result.successful
    assert result.reason == 'stroke_min_m must be < stroke_max_m'
    assert h.node.supervisor.config.stroke_min_m == robot.STROKE_M[0] + 0.002


def test_mock_declares_the_same_stop_rules(ros_context, no_leaked_buses):  # noqa: F811
    """mock_hardware and leg_can_driver: one set of stop-rule rows (names, ranges, flags)."""
    from bitnaza_drivers.legs.operator_interface import STOP_RULE_PARAMS
    from bitnaza_drivers.mock.mock_hardware_node import MockHardwareNode
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    driver = LegCanDriverNode(bus, context=ros_context)
    mock = MockHardwareNode(context=ros_context)
    try:
        names = [p.name for p in STOP_RULE_PARAMS]
        for a, b in zip(driver.describe_parameters(names), mock.describe_parameters(names)):
            assert (a.type, a.read_only, a.description, list(a.floating_point_range)) == \
                (b.type, b.read_only, b.description, list(b.floating_point_range)), a.name
        assert [driver.get_parameter(n).value for n in names] == \
            [mock.get_parameter(n).value for n in names]
    finally:
        mock.destroy_node()
        driver.destroy_node()
        bus.shutdown()


def test_docs_hold_the_parameter_table():
    from bitnaza_drivers.legs.leg_can_node import TABLE
    path = os.path.join(os.path.dirname(__file__), '..', '..', '..', 'docs',
                        'leg_can_driver.md')
    with open(path, encoding='utf-8') as handle:
        text = handle.read()
    assert TABLE.markdown() in text, 'docs/leg_can_driver.md: paste TABLE.markdown() again'
