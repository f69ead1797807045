"""Golden frames of the CANopen codecs and the enable state machine step by step."""
import pytest
from hypothesis import given, settings, strategies as st

from bitnaza_drivers import cia402
from bitnaza_drivers.cia402 import DriveStateMachine, Goal, State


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
