"""The configuration handshake state machine and the stamp estimator (both ROS-free)."""
import random

import pytest

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.imu import sample_time
from bitnaza_drivers.imu import xbus_framing as framing
from bitnaza_drivers.imu import xbus_handshake as handshake
from bitnaza_drivers.imu.sample_time import StampEstimator
from bitnaza_drivers.imu.xbus_framing import decode_frame, encode_frame, Message
from bitnaza_drivers.imu.xbus_handshake import Handshake, Step


def _msg(mid, payload=b''):
    return decode_frame(encode_frame(mid, payload))


def _config():
    return mtdata2.driver_output_configuration(20)


def test_handshake_happy_path_with_queued_data():
    hs = Handshake(_config(), resend_s=0.1, step_timeout_s=1.0)
    assert hs.start(0.0) == bytes.fromhex('FA FF 30 00 D1')
    data = _msg(framing.MID_MTDATA2, mtdata2.encode_mtdata2(packet_counter=1))
    assert hs.handle(data, 0.01) == b''            # streaming continues: no ack yet
    assert hs.poll(0.05) == b''
    assert hs.poll(0.11) == bytes.fromhex('FA FF 30 00 D1')   # resend while streaming
    assert hs.handle(data, 0.12) == b''
    assert hs.handle(_msg(framing.MID_GOTO_CONFIG_ACK), 0.13) == encode_frame(framing.MID_REQ_DID)
    out = hs.handle(_msg(framing.MID_DEVICE_ID, bytes.fromhex('03701234')), 0.14)
    assert out == encode_frame(framing.MID_REQ_FW_REV)
    out = hs.handle(_msg(framing.MID_FIRMWARE_REV, b'\x01\x02\x03'), 0.15)
    assert decode_frame(out).mid == framing.MID_SET_OUTPUT_CONFIGURATION
    assert mtdata2.decode_output_configuration(decode_frame(out).payload) == _config()
    echo = mtdata2.encode_output_configuration(_config())
    out = hs.handle(_msg(framing.MID_OUTPUT_CONFIGURATION, echo), 0.16)
    assert out == bytes.fromhex('FA FF 10 00 F1')
    assert not hs.done
    assert hs.handle(_msg(framing.MID_GOTO_MEASUREMENT_ACK), 0.17) == b''
    assert hs.done and hs.device_id == 0x03701234 and hs.firmware == '1.2.3'


def _to_step(hs, step):
    hs.start(0.0)
    replies = {Step.GOTO_CONFIG: (framing.MID_GOTO_CONFIG_ACK, b''),
               Step.REQ_DID: (framing.MID_DEVICE_ID, bytes.fromhex('03700001')),
               Step.REQ_FW_REV: (framing.MID_FIRMWARE_REV, b'\x01\x00\x00')}
    for name in Handshake.STEPS:
        assert hs.step is name
        if name is step:
            return
        hs.handle(_msg(*replies[name]), 0.0)
    raise AssertionError(f'no step {step!r}')


def test_handshake_rejects_mismatched_echo():
    hs = Handshake(_config())
    _to_step(hs, Step.SET_OUTPUT)
    echo = mtdata2.encode_output_configuration(mtdata2.driver_output_configuration(10))
    with pytest.raises(handshake.ConfigurationMismatchError, match='instead of'):
        hs.handle(_msg(framing.MID_OUTPUT_CONFIGURATION, echo), 0.1)


def test_handshake_device_error_and_timeout():
    hs = Handshake(_config())
    _to_step(hs, Step.SET_OUTPUT)
    with pytest.raises(framing.DeviceError) as info:
        hs.handle(_msg(framing.MID_ERROR, b'\x35'), 0.1)
    assert info.value.code == 0x35 and info.value.name == 'output configuration error'
    hs = Handshake(_config(), step_timeout_s=0.5)
    hs.start(0.0)
    with pytest.raises(handshake.HandshakeError, match='goto_config'):
        for i in range(100):
            hs.poll(i * 0.01)


def test_handshake_tolerates_missing_fw_rev():
    hs = Handshake(_config())
    _to_step(hs, Step.REQ_FW_REV)
    out = hs.handle(_msg(framing.MID_ERROR, b'\x04'), 0.1)
    assert decode_frame(out).mid == framing.MID_SET_OUTPUT_CONFIGURATION
    assert hs.firmware == 'unknown'


def test_wire_time():
    assert sample_time.wire_time_s(110, 115200) == pytest.approx(0.00955, abs=1e-5)


def test_stamp_without_sample_time_is_receive_minus_wire_time():
    est = StampEstimator(115200)
    assert est.stamp(10.0, 115) == pytest.approx(10.0 - 115 * 10 / 115200)
    est = StampEstimator(115200, use_sample_time_fine=False)
    assert est.stamp(10.0, 115, 5000) == pytest.approx(10.0 - 115 * 10 / 115200)


def test_stamp_estimator_removes_jitter():
    rng = random.Random(4)
    est = StampEstimator(115200)
    frame = 60
    wire = sample_time.wire_time_s(frame, 115200)
    t0, ticks0 = 1000.0, 864_000_000 - 2000       # wraps after 0.2 s
    errors = []
    for k in range(400):
        true_t = t0 + k * 0.05
        ticks = (ticks0 + k * 500) % mtdata2.SAMPLE_TIME_FINE_WRAP
        latency = 0.002 + rng.uniform(0.0, 0.008)   # USB-serial buffering
        stamp = est.stamp(true_t + wire + latency, frame, ticks)
        if k >= 50:
            errors.append(stamp - true_t)
    raw_jitter = 0.008
    spread = max(errors) - min(errors)
    assert spread < raw_jitter / 4
    assert 0.0 <= min(errors) and max(errors) < 0.004      # near the minimum latency
    assert est.resets == 0


def test_stamp_estimator_restarts_on_device_reset():
    est = StampEstimator(115200)
    for k in range(20):
        est.stamp(5.0 + k * 0.01, 40, 100_000 + k * 100)
    stamp = est.stamp(5.5, 40, 10)                 # the device rebooted
    assert stamp == pytest.approx(5.5 - sample_time.wire_time_s(40, 115200))
    assert est.resets == 1


def test_message_fields():
    msg = Message(0x36, b'\x00', 6, 6)
    assert msg.mid == 0x36 and msg.size == 6
