"""The CAN emulator on its own: 402 transitions, kinematics, external physics, slcan acks."""
import os
import time

import can
import pytest
from can_fixtures import no_leaked_buses  # noqa: F401 - fixture

from bitnaza_drivers import cia402
from bitnaza_drivers.can_emulator import EmulatedDrive, LegCanEmulator, SlcanPtyBus
from bitnaza_drivers.cia402 import State


def _apply(drive, cw, target=0):
    drive.on_rpdo(cia402.rpdo1(drive.node, cw, target)[1])
    drive.apply_pending()
    return drive.state


def test_drive_transitions_and_limits():
    d = EmulatedDrive(1, extension_m=0.159, max_velocity_m_per_s=0.05)
    assert _apply(d, 0x06) == State.READY_TO_SWITCH_ON
    assert _apply(d, 0x07) == State.SWITCHED_ON
    assert _apply(d, 0x0F, 100000) == State.OPERATION_ENABLED
    assert d.target_velocity_m_per_s == 0.05, 'clamped to the drive maximum'
    d.integrate(0.1)
    assert d.extension_m == 0.160 and d.velocity_m_per_s == 0.0
    assert d.statusword & cia402.SW_INTERNAL_LIMIT
    assert _apply(d, 0x02) == State.QUICK_STOP_ACTIVE
    d.fault(0x2310)
    assert _apply(d, 0x80) == State.FAULT, 'fault condition still present'
    d.fault_code = 0
    assert _apply(d, 0x00) == State.FAULT
    assert _apply(d, 0x80) == State.SWITCH_ON_DISABLED


def test_external_kinematics_and_sync_answers(no_leaked_buses):  # noqa: F811
    ebus = can.Bus(interface='virtual', channel='emu-test', receive_own_messages=False)
    mbus = can.Bus(interface='virtual', channel='emu-test', receive_own_messages=False)
    emu = LegCanEmulator(ebus, external_kinematics=True, force_source=lambda leg, t: 10.0 * leg,
                         force_noise_n=0.0)
    try:
        emu.process(can.Message(arbitration_id=0, data=b'\x01\x00'), 0.0)
        emu.set_rod_state(2, 0.05, 0.01)
        emu.process(can.Message(arbitration_id=0x080, data=b''), 0.004)
        frames = {}
        while (msg := mbus.recv(0.2)) is not None:
            frames[msg.arbitration_id] = bytes(msg.data)
        assert cia402.decode_tpdo1(frames[0x182])[1] == 50000
        assert frames[0x193] == bytes.fromhex('b80b00000001')    # 30 N, counter 1
        assert emu.target_velocity_m_per_s(2) == 0.0
    finally:
        mbus.shutdown()
        ebus.shutdown()


def test_slcan_pty_acknowledges(no_leaked_buses):  # noqa: F811
    bus = SlcanPtyBus()
    fd = os.open(bus.slave_name, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, b'O\rt12321122\r')
        msg = bus.recv(1.0)
        assert msg.arbitration_id == 0x123 and bytes(msg.data) == b'\x11\x22'
        bus.send(can.Message(arbitration_id=0x181, data=b'\x01', is_extended_id=False))
        expected = b'\rz\rt181101\r'
        got = b''
        deadline = time.monotonic() + 2.0
        while len(got) < len(expected) and time.monotonic() < deadline:
            got += os.read(fd, 64)
        assert got == expected
    finally:
        os.close(fd)
        bus.shutdown()


def test_bad_frames_from_master_ignored():
    ebus = can.Bus(interface='virtual', channel='emu-bad', receive_own_messages=False)
    try:
        emu = LegCanEmulator(ebus)
        for cob, data in ((0x000, b'\x01'), (0x201, b'\x01'), (0x601, b'\x00' * 3),
                          (0x080, b''), (0x601, bytes(8))):
            emu.process(can.Message(arbitration_id=cob, data=data), 0.0)
        assert emu.drive_state(1) == State.SWITCH_ON_DISABLED
    finally:
        ebus.shutdown()


@pytest.mark.parametrize('leg', [1, 6])
def test_heartbeat_produced(leg):
    ebus = can.Bus(interface='virtual', channel=f'emu-hb{leg}', receive_own_messages=False)
    mbus = can.Bus(interface='virtual', channel=f'emu-hb{leg}', receive_own_messages=False)
    try:
        emu = LegCanEmulator(ebus)
        emu.tick(0.0)
        ids = set()
        while (msg := mbus.recv(0.1)) is not None:
            ids.add(msg.arbitration_id)
        assert 0x700 + leg in ids
        emu.inject_heartbeat_loss(leg)
        emu.tick(1.0)
        ids = set()
        while (msg := mbus.recv(0.1)) is not None:
            ids.add(msg.arbitration_id)
        assert 0x700 + leg not in ids
    finally:
        mbus.shutdown()
        ebus.shutdown()
