"""Golden frames of the CANopen codecs and the enable state machine step by step."""
import pytest
from hypothesis import given, settings, strategies as st

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.cia402 import DriveStateMachine, Goal, State


def test_golden_frames():
    assert cia402.nmt(cia402.NMT_START, 0) == (0x000, b'\x01\x00')
    assert cia402.nmt(cia402.NMT_RESET_NODE, 3) == (0x000, b'\x81\x03')
    assert cia402.sync() == (0x080, b'')
    assert cia402.sync(0x1FF) == (0x080, b'\xff')
    assert cia402.heartbeat(0x7F) == (0x77F, b'\x05')
    assert cia402.heartbeat(2, cia402.HB_BOOTUP) == (0x702, b'\x00')
    assert cia402.decode_heartbeat(b'\x7f') == cia402.HB_PRE_OPERATIONAL
    assert cia402.rpdo1(3, 0x0F, -1000) == (0x203, bytes.fromhex('0f0018fcffff'))
    assert cia402.decode_rpdo1(bytes.fromhex('0f0018fcffff')) == (0x0F, -1000)
    assert cia402.tpdo1(5, 0x0637, 80000, -12) == (0x185, bytes.fromhex('370680380100f4ff'))
    assert cia402.decode_tpdo1(bytes.fromhex('370680380100f4ff')) == (0x0637, 80000, -12)
    assert cia402.sdo_download(1, 0x6060, 0, 9, 1) == (0x601, bytes.fromhex('2f60600009000000'))
    assert cia402.sdo_download(1, 0x1017, 0, 100, 2) == (0x601,
                                                         bytes.fromhex('2b17100064000000'))
    assert cia402.decode_sdo_request(bytes.fromhex('2f60600009000000')) == (0x2F, 0x6060, 0, 9)
    assert cia402.decode_sdo_response(bytes.fromhex('6060600000000000')) == (True, 0x6060, 0, 0)
    assert cia402.decode_sdo_response(cia402.sdo_abort(1, 0x6060, 0, 0x06090030)[1]) == \
        (False, 0x6060, 0, 0x06090030)


def test_emcy_decode():
    cob, data = cia402.emcy(4, 0x2310, 0x03, b'\x01\x02')
    assert cob == 0x084 and data == bytes.fromhex('1023030102000000')
    e = cia402.decode_emcy(data)
    assert (e.code, e.register, e.vendor) == (0x2310, 0x03, b'\x01\x02\x00\x00\x00')
    assert 'over-current' in e.text and not e.is_reset
    assert cia402.decode_emcy(bytes(8)).is_reset
    assert 'RPDO timeout' in cia402.decode_emcy(cia402.emcy(1, 0x8250)[1]).text


@pytest.mark.parametrize('sw, state', [
    (0x0040, State.SWITCH_ON_DISABLED), (0x0250, State.SWITCH_ON_DISABLED),
    (0x0021, State.READY_TO_SWITCH_ON), (0x0031, State.READY_TO_SWITCH_ON),
    (0x0233, State.SWITCHED_ON), (0x0637, State.OPERATION_ENABLED),
    (0x0007, State.QUICK_STOP_ACTIVE), (0x000F, State.FAULT_REACTION_ACTIVE),
    (0x0008, State.FAULT), (0x0218, State.FAULT), (0x0000, State.NOT_READY_TO_SWITCH_ON)])
def test_statusword_states(sw, state):
    assert cia402.state_of(sw) == state


def _steps(sm, sw, now):
    return sm.step(sw, now)


def test_enable_sequence_step_by_step():
    sm = DriveStateMachine(1, cia402.MODE_CYCLIC_SYNC_VELOCITY, timeout_s=1.0)
    assert sm.step(0x0040, 0.0) == (cia402.CW_DISABLE_VOLTAGE, None)   # goal OFF
    sm.set_goal(Goal.ENABLE, 0.0)
    cw, sdo = sm.step(0x0040, 0.004)
    assert cw == cia402.CW_SHUTDOWN and sdo == (0x601, bytes.fromhex('2f60600009000000'))
    cw, sdo = sm.step(0x0021, 0.008)
    assert cw == cia402.CW_SHUTDOWN and sdo is None, 'waits for the mode acknowledgement'
    sm.on_sdo_response(bytes.fromhex('6060600000000000'))
    assert sm.mode_confirmed
    assert sm.step(0x0021, 0.012) == (cia402.CW_SWITCH_ON, None)
    assert sm.step(0x0021, 0.016) == (cia402.CW_SWITCH_ON, None), 'no progress yet: repeat'
    assert sm.step(0x0023, 0.020) == (cia402.CW_ENABLE_OPERATION, None)
    assert not sm.operation_enabled
    assert sm.step(0x0027, 0.024) == (cia402.CW_ENABLE_OPERATION, None)
    assert sm.operation_enabled and sm.error is None
    sm.set_goal(Goal.QUICK_STOP, 0.03)
    assert sm.step(0x0027, 0.03)[0] == cia402.CW_QUICK_STOP
    sm.set_goal(Goal.OFF, 0.04)
    assert sm.step(0x0027, 0.04)[0] == cia402.CW_SWITCH_ON


def test_fault_reset_is_a_bit7_edge():
    sm = DriveStateMachine(2)
    sm.set_goal(Goal.FAULT_RESET, 0.0)
    words = [sm.step(0x0008, 0.004 * i)[0] for i in range(4)]
    assert words == [0x80, 0x00, 0x80, 0x00], 'bit 7 rises every other cycle'
    assert sm.step(0x0040, 0.02)[0] == cia402.CW_DISABLE_VOLTAGE
    assert sm.goal == Goal.OFF


def test_enable_from_fault_resets_first():
    sm = DriveStateMachine(2)
    sm.step(0x0008, 0.0)           # last controlword 0x00: the next one raises bit 7
    sm.set_goal(Goal.ENABLE, 0.0)
    assert sm.step(0x0008, 0.004)[0] == cia402.CW_FAULT_RESET


def test_enable_timeout_sets_error():
    sm = DriveStateMachine(3, timeout_s=0.1)
    sm.set_goal(Goal.ENABLE, 0.0)
    sm.on_sdo_response(bytes.fromhex('6060600000000000'))
    for i in range(40):
        sm.step(0x0040, 0.004 * i)          # the drive never leaves switch on disabled
    assert sm.error and 'no progress' in sm.error


def test_sdo_abort_sets_error():
    sm = DriveStateMachine(3)
    sm.set_goal(Goal.ENABLE, 0.0)
    sm.on_sdo_response(cia402.sdo_abort(3, 0x6060, 0, 0x06090030)[1])
    assert 'refused' in sm.error


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=12))
def test_random_frames_never_raise_untyped(data):
    for decode in (cia402.decode_tpdo1, cia402.decode_rpdo1, cia402.decode_emcy,
                   cia402.decode_heartbeat, cia402.decode_sdo_response,
                   cia402.decode_sdo_request):
        try:
            decode(data)
        except cia402.CanOpenError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0xFFFF), st.sampled_from(list(Goal)))
def test_state_machine_total(statusword, goal):
    sm = DriveStateMachine(1)
    sm.set_goal(goal, 0.0)
    cw, sdo = sm.step(statusword, 0.0)
    assert 0 <= cw <= 0xFFFF


# -- SDO upload and the non-blocking configurator ------------------------------------------
def test_sdo_upload_golden_frames():
    assert cia402.sdo_upload(2, 0x1016, 1) == (0x602, bytes.fromhex('4016100100000000'))
    assert cia402.sdo_upload_response(2, 0x6007, 0, 3, 2) == (
        0x582, bytes.fromhex('4b07600003000000'))
    reply = cia402.decode_sdo_reply(bytes.fromhex('431610010a007f00'))
    assert (reply.kind, reply.index, reply.subindex, reply.value, reply.size) == (
        'upload', 0x1016, 1, 0x007F000A, 4)
    assert cia402.decode_sdo_reply(cia402.sdo_download_response(2, 0x1017, 0)[1]).kind == \
        'download'
    abort = cia402.decode_sdo_reply(cia402.sdo_abort(2, 0x6007, 0, 0x06090030)[1])
    assert (abort.kind, abort.code) == ('abort', 0x06090030)
    with pytest.raises(cia402.CanOpenError):
        cia402.decode_sdo_reply(b'\x43\x00')
    # A read-back reply of 0x6060 is not a refusal of the mode write.
    machine = DriveStateMachine(1)
    machine.on_sdo_response(cia402.sdo_upload_response(1, 0x6060, 0, 9, 1)[1])
    assert machine.error is None and not machine.mode_confirmed


def test_sdo_write_parse_and_compare():
    w = cia402.parse_sdo_write('0x2010, 0, 2, -20')
    assert (w.index, w.subindex, w.size, w.value) == (0x2010, 0, 2, -20)
    assert w.matches(0xFFEC) and not w.matches(20)
    for bad in ('0x2010,0,2', '0x2010,0,3,1', 'x,0,2,1', '0x2010,0,1,300', '0x12345,0,1,1'):
        with pytest.raises(cia402.CanOpenError):
            cia402.parse_sdo_write(bad)


WRITES = (cia402.SdoWrite(0x6007, 0, 2, 3, 'abort connection'),
          cia402.SdoWrite(0x1016, 1, 4, (127 << 16) | 150, 'heartbeat consumer'))


class FakeServer:
    """An SDO server that stores what it gets (or refuses, or stays silent)."""

    def __init__(self, refuse=None, offset=0):
        self.od, self.refuse, self.offset = {}, refuse, offset

    def answer(self, frame):
        cob, data = frame
        command, index, sub, value = cia402.decode_sdo_request(data)
        node = cob - cia402.SDO_RX_BASE
        if (index, sub) == self.refuse:
            return cia402.sdo_abort(node, index, sub, 0x08000020)[1]
        if command == 0x40:
            value, size = self.od[(index, sub)]
            return cia402.sdo_upload_response(node, index, sub, value + self.offset, size)[1]
        self.od[(index, sub)] = (value, 4 - ((command >> 2) & 3))
        return cia402.sdo_download_response(node, index, sub)[1]


def _run(config, server, cycles=40, dt=0.004):
    sent = []
    for i in range(cycles):
        frame = config.step(i * dt)
        if frame is not None:
            sent.append(frame)
            if server is not None:
                config.on_reply(server.answer(frame))
    return sent


def test_configurator_writes_reads_back_and_compares():
    config = cia402.SdoConfigurator(3, WRITES)
    assert config.status == 'not configured' and config.step(0.0) is None   # idle
    config.restart()
    server = FakeServer()
    sent = _run(config, server)
    assert config.done and config.error is None and config.status == 'configured'
    assert [d[0] for _, d in sent] == [0x2B, 0x40, 0x23, 0x40]   # write, read, write, read
    assert all(cob == 0x603 for cob, _ in sent)
    assert server.od[(0x1016, 1)] == ((127 << 16) | 150, 4)


def test_configurator_abort_names_the_object():
    config = cia402.SdoConfigurator(3, WRITES)
    config.restart()
    _run(config, FakeServer(refuse=(0x1016, 1)))
    assert not config.done and not config.active
    assert '0x1016:1 (heartbeat consumer): write refused (SDO abort 0x08000020' in config.error


def test_configurator_read_back_mismatch():
    config = cia402.SdoConfigurator(3, WRITES)
    config.restart()
    _run(config, FakeServer(offset=1))
    assert config.error == '0x6007:0 (abort connection): read back 4 instead of 3'


def test_configurator_times_out_after_retries_without_waiting():
    config = cia402.SdoConfigurator(3, WRITES, timeout_s=0.05, retries=2)
    config.restart()
    sent = _run(config, None, cycles=100)      # 0.4 s of cycles, nobody answers
    assert len(sent) == 3                       # first try + 2 retries, spaced by the timeout
    assert config.timeouts == 3 and not config.done
    assert config.error.startswith('0x6007:0 (abort connection): no SDO answer (write)')
    config.restart()                            # e.g. after recover: tries again
    assert config.error is None and config.step(1.0) is not None
    # Replies of other objects or other kinds are ignored.
    config.on_reply(cia402.sdo_download_response(3, 0x1017, 0)[1])
    assert config.status.startswith('configuring 0x6007:0') and config.error is None
