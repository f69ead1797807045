"""leg_can_driver against the emulator, launch-free (virtual bus; one slcan-over-pty test)."""
import math
import os
import time

import can
import pytest
import rclpy
import yaml
from can_fixtures import no_leaked_buses, unique_channel  # noqa: F401 - fixture
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from bitnaza_drivers import cia402
from bitnaza_drivers.can_emulator import LegCanEmulator, SlcanPtyBus
from bitnaza_drivers.leg_can_node import LegCanDriverNode
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import build_cylinder_command, parse_leg_forces
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for, wait_for_matched

pytestmark = pytest.mark.ros
LEGS = contract.LEG_NUMBERS
FORCES = [650.0 + 10.0 * leg for leg in LEGS]


class Harness:
    """Emulator + driver node + a probe node that commands and listens."""

    def __init__(self, context, slcan=False):
        if slcan:
            self.ebus = SlcanPtyBus()
            self.mbus = can.Bus(interface='slcan', channel=self.ebus.slave_name,
                                sleep_after_open=0)
        else:
            channel = unique_channel()
            self.ebus = can.Bus(interface='virtual', channel=channel,
                                receive_own_messages=False)
            self.mbus = can.Bus(interface='virtual', channel=channel,
                                receive_own_messages=False)
        self.emu = LegCanEmulator(self.ebus)
        for leg, force in zip(LEGS, FORCES):
            self.emu.set_force(leg, force)
        self.emu.start()
        self.node = LegCanDriverNode(self.mbus, context=context, parameter_overrides=[
            Parameter('command_timeout_s', value=0.2), Parameter('force_timeout_s', value=0.1),
            Parameter('diagnostics_period_s', value=0.2)])
        self.probe = rclpy.create_node('probe', context=context)
        self.executor = make_executor('single', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.forces = None
        self.state = None
        self.velocity = 0.0
        self.commanding = True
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

    def _command(self):
        if self.commanding:
            stamp = self.probe.get_clock().now().to_msg()
            for leg, pub in self.pubs.items():
                pub.publish(build_cylinder_command(stamp, leg, self.velocity))

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(request)
        assert wait_for(self.executor, future.done, 10.0)
        return future.result()

    def configured(self):
        return all(d.configured for d in self.node.master.drives.values())

    def enable(self):
        assert wait_for(self.executor, lambda: self.forces is not None and all(
            math.isfinite(f) for f in parse_leg_forces(self.forces)) and self.configured(), 10.0)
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
    values = {kv.key: kv.value for kv in diag[-1].values}
    assert int(values['frames_sent']) > 0 and float(values['bus_load_estimate']) > 0.0


FAULTS = {
    'stale_command': lambda h: setattr(h, 'commanding', False),
    'status_bit': lambda h: h.emu.set_sensor_status(3, status_adc_fault=1),
    'frozen_counter': lambda h: h.emu.freeze_counter(4),
    'silent_sensor': lambda h: h.emu.silence_sensor(5),
    'drive_fault_emcy': lambda h: h.emu.inject_drive_fault(6, 0x2310),
    'heartbeat_loss': lambda h: h.emu.inject_heartbeat_loss(1),
    'legs_stop': lambda h: h.call(h.stop_client, Trigger.Request()),
}
EXPECTED = {'stale_command': 'command stale', 'status_bit': 'leg_3: force invalid',
            'frozen_counter': 'leg_4: force invalid', 'silent_sensor': 'leg_5: force',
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
            h.emu.last_rpdo(leg)[1] == 20000 for leg in LEGS), 5.0)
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
