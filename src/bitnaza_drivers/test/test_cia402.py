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


# -- SDO upload, expedited and segmented ------------------------------------------------------
class UploadServer:
    """A minimal SDO upload server: integers expedited, bytes segmented."""

    def __init__(self, objects, bad_toggle=False):
        self.objects, self.bad_toggle = objects, bad_toggle
        self.segmented = None

    def answer(self, frame):
        cob, data = frame
        node = cob - cia402.SDO_RX_BASE
        command, index, sub, _ = cia402.decode_sdo_request(data)
        if command & 0xEF == 0x60 and self.segmented is not None:
            payload, offset = self.segmented
            toggle = (command >> 4) & 1
            if self.bad_toggle:
                toggle ^= 1
            chunk = payload[offset:offset + 7]
            last = offset + len(chunk) >= len(payload)
            self.segmented = None if last else (payload, offset + len(chunk))
            return cia402.sdo_upload_segment(node, toggle, chunk, last)[1]
        if (index, sub) not in self.objects:
            return cia402.sdo_abort(node, index, sub, cia402.SDO_ABORT_NO_OBJECT)[1]
        value = self.objects[(index, sub)]
        if isinstance(value, bytes):
            self.segmented = (value, 0)
            return cia402.sdo_upload_initiate_segmented(node, index, sub, len(value))[1]
        return cia402.sdo_upload_response(node, index, sub, value[0], value[1])[1]


def _transfer(upload, server, now_s=0.0):
    frames = [upload.start(now_s)]
    while frames[-1] is not None and len(frames) < 100:
        frames.append(upload.on_reply(server.answer(frames[-1]), now_s))
    return [f for f in frames if f is not None]


def test_segment_golden_frames():
    assert cia402.sdo_upload_segment_request(5, 0) == (0x605, bytes.fromhex('6000000000000000'))
    assert cia402.sdo_upload_segment_request(5, 1)[1][0] == 0x70
    assert cia402.sdo_upload_initiate_segmented(5, 0x1008, 0, 30) == (
        0x585, bytes.fromhex('410810001e000000'))
    # toggle 1, 3 bytes (n = 4 unused), last: 0x10 | 4 << 1 | 1 = 0x19
    assert cia402.sdo_upload_segment(5, 1, b'abc', True) == (
        0x585, bytes.fromhex('1961626300000000'))
    assert cia402.decode_sdo_upload_segment(bytes.fromhex('1961626300000000')) == (
        1, b'abc', True)
    with pytest.raises(cia402.CanOpenError):
        cia402.decode_sdo_upload_segment(bytes.fromhex('4161626300000000'))
    with pytest.raises(cia402.CanOpenError):
        cia402.sdo_upload_segment(5, 0, b'12345678', False)


def test_expedited_upload():
    server = UploadServer({(0x1018, 4): (0xC0FFEE01, 4), (0x1001, 0): (0x11, 1)})
    upload = cia402.SdoUpload(7, 0x1018, 4)
    frames = _transfer(upload, server)
    assert len(frames) == 1 and frames[0] == (0x607, bytes.fromhex('4018100400000000'))
    assert upload.state == cia402.UploadState.DONE and upload.value() == 0xC0FFEE01
    upload = cia402.SdoUpload(7, 0x1001, 0)
    _transfer(upload, server)
    assert upload.data == b'\x11' and upload.value() == 0x11
    assert cia402.error_register_text(0x11) == 'generic, communication'
    assert cia402.error_register_text(0) == 'no error'


@pytest.mark.parametrize('text', [b'x' * 5, b'BITNAZA cylinder', b'y' * 14, b'z' * 7])
def test_segmented_upload_reassembles_any_length(text):
    server = UploadServer({(0x1008, 0): text})
    upload = cia402.SdoUpload(7, 0x1008, 0)
    frames = _transfer(upload, server)
    assert upload.state == cia402.UploadState.DONE and upload.text() == text.decode()
    segments = frames[1:]
    assert len(segments) == -(-len(text) // 7)
    assert [f[1][0] for f in segments] == [0x60 if i % 2 == 0 else 0x70
                                           for i in range(len(segments))], 'toggle alternates'


def test_segmented_upload_wrong_toggle_fails():
    server = UploadServer({(0x1008, 0): b'BITNAZA cylinder'}, bad_toggle=True)
    upload = cia402.SdoUpload(7, 0x1008, 0)
    _transfer(upload, server)
    assert upload.state == cia402.UploadState.FAILED
    assert upload.error == '0x1008:0: toggle bit not alternated' and upload.value() is None


def test_upload_abort_is_named():
    upload = cia402.SdoUpload(7, 0x2222, 3)
    _transfer(upload, UploadServer({}))
    assert upload.state == cia402.UploadState.FAILED
    assert upload.abort_code == cia402.SDO_ABORT_NO_OBJECT
    assert upload.error == '0x2222:3: read refused (SDO abort 0x06020000 object does not exist)'
    assert cia402.sdo_abort_text(0x06090011) == 'SDO abort 0x06090011 sub-index does not exist'
    assert cia402.sdo_abort_text(0x12345678).endswith('unknown code')


def test_upload_ignores_other_objects_and_times_out_without_waiting():
    upload = cia402.SdoUpload(7, 0x1018, 1, timeout_s=0.1)
    upload.start(0.0)
    other = cia402.sdo_upload_response(7, 0x1017, 0, 100, 2)[1]
    assert upload.on_reply(other, 0.01) is None and upload.state == cia402.UploadState.WAITING
    upload.poll(0.05)
    assert upload.state == cia402.UploadState.WAITING
    upload.poll(0.11)
    assert upload.state == cia402.UploadState.FAILED
    assert upload.error == '0x1018:1: no SDO answer within 0.1 s' and upload.abort_code == 0


def test_reader_reads_a_list_one_at_a_time_and_retries_silence():
    server = UploadServer({(0x1018, 1): (0xB17, 4), (0x1008, 0): b'a longer name'})
    reader = cia402.SdoReader(3, [(0x1018, 1), (0x1008, 0), (0x1018, 9)], timeout_s=0.05)
    sent, t, silent_once = [], 0.0, True
    while not reader.done and t < 2.0:
        frame = reader.step(t)
        while frame is not None:
            sent.append(frame)
            if silent_once and frame[1][:4] == bytes.fromhex('40081000'):
                silent_once = False             # the first initiate of 0x1008 is lost
                break
            frame = reader.on_reply(server.answer(frame), t)
        t += 0.004
    assert reader.done
    assert reader.results[(0x1018, 1)].value() == 0xB17
    assert reader.results[(0x1008, 0)].text() == 'a longer name'
    assert reader.results[(0x1018, 9)].abort_code == cia402.SDO_ABORT_NO_OBJECT
    initiates = [f for f in sent if f[1][0] == 0x40]
    assert len(initiates) == 4, 'one retry after the lost initiate, no retry after an abort'
