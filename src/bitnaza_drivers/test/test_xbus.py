"""The Xbus codec against golden vectors from the wire-format notes, and fuzzed streams."""
import math
import struct

from hypothesis import given, HealthCheck, settings, strategies as st
import pytest

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.imu import xbus_framing as framing
from bitnaza_drivers.imu import xbus_handshake as handshake
from bitnaza_drivers.imu.mtdata2 import decode_mtdata2, decode_reals, encode_mtdata2, encode_reals
from bitnaza_drivers.imu.xbus_framing import decode_frame, encode_frame, XbusParser
from bitnaza_msgs_py.geometry import quaternion_to_rpy, rpy_to_quaternion

GOTO_CONFIG = bytes.fromhex('FA FF 30 00 D1')
GOTO_MEASUREMENT = bytes.fromhex('FA FF 10 00 F1')
# MTData2: PacketCounter 0x0102 and StatusWord 3; checksum worked by hand from the notes.
MTDATA2_SMALL = bytes.fromhex('FA FF 36 0C 10 20 02 01 02 E0 20 04 00 00 00 03 83')
# eMTS-like extended frame: 255 zero bytes, LEN = FF then 00 FF; CS = -(FF+91+FF+00+FF).
EXTENDED = bytes.fromhex('FA FF 91 FF 00 FF') + bytes(255) + bytes.fromhex('72')


def _sample_stream():
    q = rpy_to_quaternion(0.1, -0.2, 0.3)
    data = encode_mtdata2(packet_counter=7, sample_time_fine=123456, quaternion=q,
                          acceleration_m_per_s2=(0.1, 0.2, 9.81),
                          rate_of_turn_rad_per_s=(0.01, -0.02, 0.03), status_word=3)
    return [GOTO_CONFIG, MTDATA2_SMALL, encode_frame(framing.MID_MTDATA2, data), EXTENDED,
            GOTO_MEASUREMENT]


# -- golden vectors ---------------------------------------------------------------------
def test_golden_command_frames():
    assert encode_frame(framing.MID_GOTO_CONFIG) == GOTO_CONFIG
    assert encode_frame(framing.MID_GOTO_MEASUREMENT) == GOTO_MEASUREMENT
    assert decode_frame(GOTO_CONFIG).mid == 0x30


def test_golden_mtdata2_frame():
    payload = encode_mtdata2(packet_counter=0x0102, status_word=3)
    assert encode_frame(framing.MID_MTDATA2, payload) == MTDATA2_SMALL
    packet = decode_mtdata2(decode_frame(MTDATA2_SMALL).payload)
    assert packet.packet_counter == 0x0102
    assert packet.status_word == 3 and packet.orientation_valid


def test_extended_length_frame():
    assert encode_frame(framing.MID_EMTS, bytes(255)) == EXTENDED
    msg = decode_frame(EXTENDED)
    assert (msg.mid, len(msg.payload), msg.size) == (0x91, 255, 255 + 7)
    assert len(encode_frame(0x36, bytes(254))) == 254 + 5       # last standard length
    assert encode_frame(0x36, bytes(2048))[3:6] == bytes.fromhex('FF 08 00')
    with pytest.raises(framing.FrameError):
        encode_frame(0x36, bytes(2049))


def test_oversized_extended_length_is_corrupt():
    body = bytes.fromhex('FF 36 FF 08 01') + bytes(2049)
    frame = b'\xfa' + body + bytes([framing.checksum(body)])
    with pytest.raises(framing.FrameError):
        decode_frame(frame)
    parser = XbusParser()
    got = parser.feed(frame + GOTO_CONFIG)
    assert [m.mid for m in got] == [0x30]
    assert parser.resyncs == len(frame)


def test_bad_checksum_raises_typed():
    with pytest.raises(framing.ChecksumError):
        decode_frame(GOTO_CONFIG[:-1] + b'\xd2')
    with pytest.raises(framing.XbusError):
        decode_frame(b'\xfa\xfe\x30\x00\xd2')


@pytest.mark.parametrize('precision, value, wire', [
    (mtdata2.FLOAT32, 1.0, '3F 80 00 00'),
    (mtdata2.FP1220, 1.0, '00 10 00 00'),
    (mtdata2.FP1220, -1.0, 'FF F0 00 00'),
    (mtdata2.FP1632, -0.5, '80 00 00 00 FF FF'),
    (mtdata2.FP1632, 1.5, '80 00 00 00 00 01'),
    (mtdata2.FLOAT64, 1.0, '3F F0 00 00 00 00 00 00'),
])
def test_number_formats(precision, value, wire):
    assert encode_reals([value], precision) == bytes.fromhex(wire)
    assert decode_reals(bytes.fromhex(wire), precision, 1) == (value,)


@pytest.mark.parametrize('precision, tolerance', [
    (mtdata2.FLOAT32, 1e-6), (mtdata2.FP1220, 2e-6), (mtdata2.FP1632, 1e-9),
    (mtdata2.FLOAT64, 1e-12)])
@pytest.mark.parametrize('frame', [mtdata2.FRAME_ENU, mtdata2.FRAME_NED, mtdata2.FRAME_NWU])
def test_each_precision_and_frame_gives_enu(precision, tolerance, frame):
    rpy = (0.2, -0.3, 1.1)
    q_enu = rpy_to_quaternion(*rpy)
    payload = encode_mtdata2(quaternion=mtdata2.from_enu(q_enu, frame),
                             acceleration_m_per_s2=(0.5, -0.25, 9.8),
                             rate_of_turn_rad_per_s=(0.125, 0.0, -0.5),
                             precision=precision, frame=frame)
    packet = decode_mtdata2(payload)
    assert packet.orientation_frame == frame
    got = quaternion_to_rpy(*packet.orientation_enu())
    assert got == pytest.approx(rpy, abs=10 * tolerance)
    assert packet.acceleration_m_per_s2 == pytest.approx((0.5, -0.25, 9.8), abs=tolerance * 10)
    assert packet.rate_of_turn_rad_per_s == pytest.approx((0.125, 0.0, -0.5), abs=tolerance)


def test_ned_level_heading_north_is_yaw_90_in_enu():
    # Level, x towards north: in NED that is roll 180 deg (sensor z up = -D).
    packet = decode_mtdata2(encode_mtdata2(quaternion=(0.0, 1.0, 0.0, 0.0),
                                           frame=mtdata2.FRAME_NED))
    assert quaternion_to_rpy(*packet.orientation_enu()) == pytest.approx(
        (0.0, 0.0, math.pi / 2), abs=1e-6)
    # Same pose in NWU: sensor x = N = x_nwu, z up: identity.
    packet = decode_mtdata2(encode_mtdata2(quaternion=(1.0, 0.0, 0.0, 0.0),
                                           frame=mtdata2.FRAME_NWU))
    assert quaternion_to_rpy(*packet.orientation_enu()) == pytest.approx(
        (0.0, 0.0, math.pi / 2), abs=1e-6)


def test_rotation_matrix_is_column_major():
    # Rz(90 deg): rows (0 -1 0), (1 0 0), (0 0 1); column-major wire order 0 1 0 -1 0 0 0 0 1.
    wire = encode_reals([0, 1, 0, -1, 0, 0, 0, 0, 1], mtdata2.FLOAT32)
    payload = mtdata2.encode_item(mtdata2.XDI_ROTATION_MATRIX, wire)
    packet = decode_mtdata2(payload)
    assert packet.rotation_matrix == ((0, -1, 0), (1, 0, 0), (0, 0, 1))
    assert quaternion_to_rpy(*packet.orientation_enu()) == pytest.approx(
        (0.0, 0.0, math.pi / 2), abs=1e-6)
    assert encode_mtdata2(rotation_matrix=packet.rotation_matrix) == payload


def test_euler_angles_in_degrees():
    packet = decode_mtdata2(encode_mtdata2(euler_deg=(10.0, -20.0, 30.0)))
    assert quaternion_to_rpy(*packet.orientation_enu()) == pytest.approx(
        (math.radians(10), math.radians(-20), math.radians(30)), abs=1e-6)


def test_unknown_items_skipped_by_size():
    payload = (mtdata2.encode_item(0x7777, b'\x01\x02\x03\x04\x05')
               + encode_mtdata2(packet_counter=9, status_word=1)
               + mtdata2.encode_item(0x0000, b''))
    packet = decode_mtdata2(payload)
    assert packet.packet_counter == 9
    assert packet.status_word == 1 and not packet.orientation_valid
    assert packet.unknown_xdis == [0x7777, 0x0000]


def test_malformed_items_raise_payload_error():
    with pytest.raises(framing.PayloadError):
        decode_mtdata2(bytes.fromhex('10 20 05 00 01'))          # runs past the end
    with pytest.raises(framing.PayloadError):
        decode_mtdata2(bytes.fromhex('20 10 03 00 00 00'))       # 3 bytes of quaternion
    with pytest.raises(framing.PayloadError):
        decode_mtdata2(bytes.fromhex('10 20 02 00 01 E0'))       # trailing byte
    with pytest.raises(framing.PayloadError):
        decode_mtdata2(encode_mtdata2(quaternion=(0, 0, 0, 0))).orientation_enu()


def test_free_acceleration_kept_apart():
    packet = decode_mtdata2(encode_mtdata2(free_acceleration_m_per_s2=(0, 0, 0.5),
                                           temperature_c=21.5))
    assert packet.acceleration_m_per_s2 is None
    assert packet.free_acceleration_m_per_s2 == (0, 0, 0.5)
    assert packet.temperature_c == 21.5


# -- parser -----------------------------------------------------------------------------
def test_split_read_sweep_every_split_point():
    stream = b''.join(_sample_stream())
    expected = [decode_frame(f) for f in _sample_stream()]
    for cut in range(len(stream) + 1):
        parser = XbusParser()
        got = parser.feed(stream[:cut]) + parser.feed(stream[cut:])
        assert [(m.mid, m.payload) for m in got] == [(m.mid, m.payload) for m in expected]
        assert parser.resyncs == 0 and parser.checksum_failures == 0
    parser = XbusParser()
    got = [m for b in stream for m in parser.feed(bytes([b]))]   # one byte at a time
    assert len(got) == len(expected) and parser.frames == len(expected)
    assert got[-1].end == len(stream)


def test_garbage_and_fa_inside_payloads():
    fa_payload = encode_frame(0x36, bytes.fromhex('FA FF 30 00 D1 FA FA'))
    stream = b'\xfa\x00\xfa\xff\x36' + b'\x13' * 7 + fa_payload + b'\xfa' + GOTO_CONFIG
    parser = XbusParser()
    got = parser.feed(stream)
    assert [m.mid for m in got] == [0x36, 0x30]
    assert got[0].payload == bytes.fromhex('FA FF 30 00 D1 FA FA')
    assert parser.resyncs == stream.index(fa_payload) + 1


def test_corrupt_frame_drops_one_byte_and_finds_the_next():
    bad = bytearray(_sample_stream()[2])
    bad[10] ^= 0x40
    parser = XbusParser()
    got = parser.feed(bytes(bad) + GOTO_CONFIG)
    assert [m.mid for m in got] == [0x30]
    assert parser.checksum_failures >= 1
    assert parser.resyncs == len(bad)


_FRAMES = _sample_stream()
_ORIGINALS = {(decode_frame(f).mid, decode_frame(f).payload) for f in _FRAMES}


def _length_offsets(frame: bytes):
    return {3, 4, 5} if frame[3] == 0xFF else {3}


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_single_byte_corruption_is_never_accepted(data):
    index = data.draw(st.integers(0, len(_FRAMES) - 1))
    frame = bytearray(_FRAMES[index])
    offsets = [i for i in range(len(frame)) if i not in _length_offsets(frame)]
    pos = data.draw(st.sampled_from(offsets))
    new = data.draw(st.integers(0, 255).filter(lambda b: b != frame[pos]))
    frame[pos] = new
    stream = b''.join(_FRAMES[:index]) + bytes(frame) + b''.join(_FRAMES[index + 1:])
    parser = XbusParser()
    got = parser.feed(stream)
    assert all((m.mid, m.payload) in _ORIGINALS for m in got)
    assert len(got) == len(_FRAMES) - 1
    assert parser.frames == len(got)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255),
                          st.sampled_from(['set', 'insert', 'delete'])), max_size=6),
       st.integers(1, 64))
def test_random_mutations_never_raise_and_later_frames_survive(mutations, chunk):
    stream = bytearray(b''.join(_FRAMES))
    for pos, value, kind in mutations:
        pos %= len(stream)
        if kind == 'set':
            stream[pos] = value
        elif kind == 'insert':
            stream.insert(pos, value)
        elif len(stream) > 1:
            del stream[pos]
    # Padding resolves any candidate a mutated length made wait, then a clean tail.
    tail = GOTO_CONFIG + GOTO_MEASUREMENT
    stream += bytes(2100) + tail
    parser = XbusParser()
    got = []
    for i in range(0, len(stream), chunk):
        got += parser.feed(bytes(stream[i:i + chunk]))
    assert [m.mid for m in got[-2:]] == [0x30, 0x10]
    for msg in got:
        if msg.mid == framing.MID_MTDATA2:
            try:
                decode_mtdata2(msg.payload).orientation_enu()
            except framing.XbusError:
                pass


@settings(max_examples=1500, deadline=None)
@given(st.integers(0, 255), st.binary(max_size=600).filter(lambda b: 0xFA not in b))
def test_encode_decode_round_trip(mid, payload):
    frame = encode_frame(mid, payload)
    msg = decode_frame(frame)
    assert (msg.mid, msg.payload) == (mid, payload)
    got = XbusParser().feed(b'\x01\x02' + frame)
    assert [(m.mid, m.payload) for m in got] == [(mid, payload)]


@settings(max_examples=1000, deadline=None)
@given(st.floats(-30000.0, 30000.0, allow_nan=False),
       st.sampled_from([mtdata2.FP1220, mtdata2.FP1632, mtdata2.FLOAT64]))
def test_fixed_point_round_trip(value, precision):
    if precision == mtdata2.FP1220:
        value = max(-2000.0, min(2000.0, value))
        tolerance = 2.0 ** -20
    else:
        tolerance = 2.0 ** -32
    (got,) = decode_reals(encode_reals([value], precision), precision, 1)
    assert got == pytest.approx(value, abs=tolerance)


def test_out_of_range_fixed_point_raises():
    with pytest.raises(framing.PayloadError):
        encode_reals([4096.0], mtdata2.FP1220)
    with pytest.raises(framing.PayloadError):
        encode_reals([math.nan], mtdata2.FP1632)


def test_nan_in_float_payload_does_not_crash():
    payload = encode_mtdata2(quaternion=(math.nan, 0, 0, 0), acceleration_m_per_s2=(
        math.nan, math.inf, 0.0))
    packet = decode_mtdata2(payload)
    assert math.isnan(packet.acceleration_m_per_s2[0])
    with pytest.raises(framing.PayloadError):
        packet.orientation_enu()


# -- configuration messages ---------------------------------------------------------------
def test_output_configuration_round_trip_and_rates():
    config = mtdata2.driver_output_configuration(20, mtdata2.FP1632, mtdata2.FRAME_NED)
    payload = mtdata2.encode_output_configuration(config)
    assert payload[:4] == struct.pack('>HH', 0x1060, 20)
    assert mtdata2.decode_output_configuration(payload) == config
    assert (0x2016, 20) in config
    assert mtdata2.rate_error(20) is None and mtdata2.rate_error(400) is None
    assert 'divisor' in mtdata2.rate_error(30)
    with pytest.raises(ValueError):
        mtdata2.driver_output_configuration(0)


def test_frame_size_and_link_load():
    config = mtdata2.driver_output_configuration(20)
    payload = mtdata2.encode_mtdata2(packet_counter=1, sample_time_fine=2,
                                     quaternion=(1, 0, 0, 0), acceleration_m_per_s2=(0, 0, 0),
                                     rate_of_turn_rad_per_s=(0, 0, 0), status_word=3)
    assert mtdata2.mtdata2_frame_bytes(config) == len(encode_frame(0x36, payload)) == 73
    assert mtdata2.link_load(config, 115200) == pytest.approx(20 * 73 * 10 / 115200)
    assert mtdata2.link_load(mtdata2.driver_output_configuration(400), 115200) > 1.0


def test_device_error_names():
    err = framing.DeviceError(0x04)
    assert err.name == 'invalid message' and '0x04' in str(err)
    assert framing.error_name(0x29).startswith('data overflow')
    assert 'unknown' in framing.error_name(0x99)


def test_firmware_and_device_id():
    assert handshake.decode_firmware_revision(b'\x01\x08\x02') == '1.8.2'
    assert handshake.decode_device_id(bytes.fromhex('03701234')) == 0x03701234
    with pytest.raises(framing.PayloadError):
        handshake.decode_device_id(b'\x01')
