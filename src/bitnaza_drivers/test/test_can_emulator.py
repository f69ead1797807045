"""The CAN emulator on its own: 402 transitions, kinematics, external physics, slcan acks."""
import os
import time

import can
import pytest
from can_fixtures import no_leaked_buses  # noqa: F401 - fixture

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.cia402 import State
from bitnaza_drivers.mock.can_emulator import EmulatedDrive, LegCanEmulator
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus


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


# -- the object dictionary and the heartbeat consumer --------------------------------------
def _sdo(emu, mbus, frame):
    emu.process(can.Message(arbitration_id=frame[0], data=frame[1]), time.monotonic())
    msg = mbus.recv(1.0)
    while msg is not None and msg.arbitration_id & 0x780 != cia402.SDO_TX_BASE:
        msg = mbus.recv(1.0)
    return cia402.decode_sdo_reply(bytes(msg.data))


@pytest.fixture
def pair():
    channel = f'emu-od-{time.monotonic_ns()}'
    ebus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    mbus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    yield ebus, mbus
    mbus.shutdown()
    ebus.shutdown()


def test_sdo_object_dictionary(pair):
    ebus, mbus = pair
    emu = LegCanEmulator(ebus)
    assert _sdo(emu, mbus, cia402.sdo_upload(2, 0x6007, 0)).value == cia402.ABORT_FAULT
    assert _sdo(emu, mbus, cia402.sdo_download(2, 0x6007, 0, 3, 2)).kind == 'download'
    assert _sdo(emu, mbus, cia402.sdo_upload(2, 0x6007, 0)).value == 3
    assert emu.od_value(2, 0x6007) == 3 and emu.od_value(1, 0x6007) == cia402.ABORT_FAULT
    reply = _sdo(emu, mbus, cia402.sdo_download(2, 0x6007, 0, 7, 2))
    assert (reply.kind, reply.code) == ('abort', cia402.SDO_ABORT_VALUE_RANGE)
    assert _sdo(emu, mbus, cia402.sdo_download(2, 0x2010, 0, 20, 2)).kind == 'download'
    assert _sdo(emu, mbus, cia402.sdo_upload(2, 0x2010, 0)).value == 20   # vendor area
    reply = _sdo(emu, mbus, cia402.sdo_download(2, 0x1800, 1, 1, 4))
    assert (reply.kind, reply.code) == ('abort', cia402.SDO_ABORT_NO_OBJECT)
    emu.refuse_sdo(2, 0x1016, 1)
    assert _sdo(emu, mbus, cia402.sdo_download(2, 0x1016, 1, 5, 4)).kind == 'abort'
    assert emu.drives[2].consumer_time_s == 0.0


def _enable(emu, leg, now_s):
    for cw in (0x06, 0x07, 0x0F):
        emu.process(can.Message(arbitration_id=0x200 + leg,
                                data=cia402.rpdo1(leg, cw, 50000)[1]), now_s)
        emu.process(can.Message(arbitration_id=0x080, data=b''), now_s)


def _heartbeat(emu, now_s, node=0x7F):
    emu.process(can.Message(arbitration_id=0x700 + node, data=b'\x05'), now_s)


@pytest.mark.parametrize('mode', ['configured', 'on', 'off'])
def test_heartbeat_consumer_modes(pair, mode):
    ebus, mbus = pair
    emu = LegCanEmulator(ebus, consumer=mode, consumer_time_s=0.1)
    emu.process(can.Message(arbitration_id=0, data=b'\x01\x00'), 0.0)
    configured_leg, plain_leg = 1, 2
    emu.process(can.Message(arbitration_id=0x601, data=cia402.sdo_download(
        1, 0x1016, 1, (0x7F << 16) | 150, 4)[1]), 0.0)
    emu.process(can.Message(arbitration_id=0x601, data=cia402.sdo_download(
        1, 0x6007, 0, 3, 2)[1]), 0.0)
    for leg in (configured_leg, plain_leg):
        _enable(emu, leg, 0.0)
        assert emu.drive_state(leg) == State.OPERATION_ENABLED
    _heartbeat(emu, 1.0)
    emu.tick(1.14)
    assert emu.drive_state(configured_leg) == State.OPERATION_ENABLED     # 140 < 150 ms
    emu.tick(1.16)
    # 'configured': only the configured drive stops; 'on': both (plain one after 100 ms,
    # with the default 0x6007 = fault); 'off': none.
    expect = {'configured': (State.QUICK_STOP_ACTIVE, State.OPERATION_ENABLED),
              'on': (State.QUICK_STOP_ACTIVE, State.FAULT),
              'off': (State.OPERATION_ENABLED, State.OPERATION_ENABLED)}[mode]
    assert (emu.drive_state(configured_leg), emu.drive_state(plain_leg)) == expect
    if mode != 'off':
        d = emu.drives[configured_leg]
        assert d.stop_s == 1.16 and d.stop_reason == 'heartbeat consumer: quick stop'
        emu.tick(1.8)                               # the ramp ends (or 0.5 s): fault
        assert emu.drive_state(configured_leg) == State.FAULT
        assert emu.drives[configured_leg].fault_code == 0x8130
        emcy = set()
        while (msg := mbus.recv(0.05)) is not None:
            if msg.arbitration_id == 0x080 + configured_leg:
                emcy.add(cia402.decode_emcy(bytes(msg.data)).code)
        assert emcy == {0x8130}
        # Enable operation is refused while the fault is pending or latched.
        _enable(emu, configured_leg, 1.9)
        assert emu.drive_state(configured_leg) == State.FAULT


@pytest.mark.parametrize('option, state', [(1, State.FAULT), (2, State.SWITCH_ON_DISABLED),
                                           (0, State.OPERATION_ENABLED)])
def test_abort_connection_option(pair, option, state):
    ebus, mbus = pair
    emu = LegCanEmulator(ebus)
    emu.process(can.Message(arbitration_id=0, data=b'\x01\x00'), 0.0)
    for index, sub, value, size in ((0x6007, 0, option, 2), (0x1016, 1, (0x7F << 16) | 50, 4)):
        emu.process(can.Message(arbitration_id=0x603, data=cia402.sdo_download(
            3, index, sub, value, size)[1]), 0.0)
    _enable(emu, 3, 0.0)
    _heartbeat(emu, 0.0)
    _heartbeat(emu, 0.01, node=0x7E)           # another node's heartbeat does not count
    emu.tick(0.061)
    assert emu.drive_state(3) == state


def test_reboot_forgets_the_configuration(pair):
    ebus, mbus = pair
    emu = LegCanEmulator(ebus)
    emu.process(can.Message(arbitration_id=0x604, data=cia402.sdo_download(
        4, 0x1016, 1, (0x7F << 16) | 50, 4)[1]), 0.0)
    assert emu.drives[4].consumer_time_s == 0.05
    emu.reboot(4)
    assert emu.drives[4].consumer_time_s == 0.0 and emu.od_value(4, 0x1016, 1) == 0
    ids = []
    while (msg := mbus.recv(0.05)) is not None:
        ids.append((msg.arbitration_id, bytes(msg.data)))
    assert (0x704, b'\x00') in ids


def test_cli_status_file_and_clean_sigterm(tmp_path):
    import json
    import signal
    import subprocess
    import sys
    link, status = tmp_path / 'can', tmp_path / 'status.json'
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, '-m', 'bitnaza_drivers.mock.can_emulator', '--link',
                             str(link), '--status-file', str(status),
                             '--heartbeat-consumer', 'on'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    try:
        slave = proc.stdout.readline().strip()
        assert slave.startswith('/dev/pts/')
        deadline = time.monotonic() + 10.0
        while not status.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert os.path.islink(link) and os.readlink(link) == slave
        data = json.loads(status.read_text())
        assert sorted(data['drives']) == ['1', '2', '3', '4', '5', '6']
        assert data['drives']['1']['state'] == 'switch on disabled'
        assert data['drives']['1']['consumer_time_s'] == 0.15
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err
    assert not os.path.lexists(link)


def _read(emu, mbus, leg, index, sub):
    """Read one object with the client's SdoUpload, as the hardware check does."""
    upload = cia402.SdoUpload(leg, index, sub)
    frame = upload.start(time.monotonic())
    while frame is not None:
        emu.process(can.Message(arbitration_id=frame[0], data=frame[1]), time.monotonic())
        msg = mbus.recv(1.0)
        while msg is not None and msg.arbitration_id != cia402.SDO_TX_BASE + leg:
            msg = mbus.recv(1.0)
        assert msg is not None, 'no SDO answer'
        frame = upload.on_reply(bytes(msg.data), time.monotonic())
    return upload


def test_sdo_upload_identity_error_register_and_device_name(pair):
    ebus, mbus = pair
    emu = LegCanEmulator(ebus)
    assert _read(emu, mbus, 3, 0x1018, 0).value() == 4
    identity = [_read(emu, mbus, 3, 0x1018, sub).value() for sub in (1, 2, 3, 4)]
    assert identity == list(emu.drives[3].identity)
    assert identity[3] != _read(emu, mbus, 4, 0x1018, 4).value(), 'serials differ per drive'
    name = _read(emu, mbus, 3, 0x1008, 0)
    assert name.state == cia402.UploadState.DONE
    assert name.text() == 'BITNAZA emulated CiA 402 cylinder' and len(name.data) > 7
    assert _read(emu, mbus, 3, 0x1001, 0).value() == 0
    emu.inject_drive_fault(3)
    assert _read(emu, mbus, 3, 0x1001, 0).value() == 0x01, 'generic error bit in fault'


def test_sdo_upload_aborts_name_the_right_code(pair):
    ebus, mbus = pair
    emu = LegCanEmulator(ebus)
    missing = _read(emu, mbus, 2, 0x1234, 0)
    assert missing.abort_code == cia402.SDO_ABORT_NO_OBJECT
    assert 'object does not exist' in missing.error
    assert _read(emu, mbus, 2, 0x1018, 7).abort_code == cia402.SDO_ABORT_NO_SUBINDEX
    assert _read(emu, mbus, 2, 0x1016, 9).abort_code == cia402.SDO_ABORT_NO_SUBINDEX
    reply = _sdo(emu, mbus, cia402.sdo_download(2, 0x1018, 1, 5, 4))
    assert (reply.kind, reply.code) == ('abort', cia402.SDO_ABORT_READ_ONLY)
    # A segment request with the wrong toggle is aborted with 0x05030000.
    _sdo(emu, mbus, cia402.sdo_upload(2, 0x1008, 0))
    reply = _sdo(emu, mbus, cia402.sdo_upload_segment_request(2, 1))
    assert (reply.kind, reply.code) == ('abort', cia402.SDO_ABORT_TOGGLE)
    # A segment request with no upload in progress is not a valid command.
    reply = _sdo(emu, mbus, cia402.sdo_upload_segment_request(2, 0))
    assert (reply.kind, reply.code) == ('abort', cia402.SDO_ABORT_UNKNOWN_COMMAND)
