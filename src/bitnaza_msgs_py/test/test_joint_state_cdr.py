"""JointState in its wire form: rclpy's own serialisation is the reference, bad bytes refused."""
import math
import random
import struct

import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from bitnaza_msgs_py import contract, messages
from bitnaza_msgs_py.joint_state_cdr import (CdrError, decode_joint_state, encode_joint_state,
                                             JointSample, JointStateCallback, MAX_NAMES,
                                             MAX_VALUES, SampleTime)

FIELDS = ('position', 'velocity', 'effort')


def _random_message(rng: random.Random, names_pool) -> JointState:
    msg = JointState()
    msg.header.stamp = Time(sec=rng.randint(-2 ** 31, 2 ** 31 - 1),
                            nanosec=rng.randint(0, 999_999_999))
    msg.header.frame_id = rng.choice(['', 'base_link', 'é', 'x' * 17])
    msg.name = rng.choice(names_pool)
    for field in FIELDS:
        count = rng.choice([0, len(msg.name), rng.randint(0, 9)])
        setattr(msg, field, [rng.choice([rng.uniform(-1e4, 1e4), 0.0, -0.0, math.inf, 1e-300])
                             for _ in range(count)])
    return msg


def _same(sample, msg) -> None:
    assert (sample.header.stamp.sec, sample.header.stamp.nanosec) == \
        (msg.header.stamp.sec, msg.header.stamp.nanosec)
    assert sample.header.frame_id == msg.header.frame_id
    assert list(sample.name) == list(msg.name)
    for field in FIELDS:
        assert list(getattr(sample, field)) == list(getattr(msg, field)), field


def test_both_directions_agree_with_rclpy_serialisation():
    # More name sets than the decoder remembers, interleaved: its memory of the names
    # must never give one message's names to another.
    rng = random.Random(7)
    names_pool = [[''.join(rng.choice('leg_1ü') for _ in range(rng.randint(0, 9)))
                   for _ in range(rng.randint(0, 7))] for _ in range(20)]
    names_pool += [list(contract.LEG_NAMES), ['leg_1'], ['leg_10'], []]
    for _ in range(3000):
        msg = _random_message(rng, names_pool)
        wire = serialize_message(msg)
        _same(decode_joint_state(wire), msg)
        assert deserialize_message(encode_joint_state(msg), JointState) == msg
        # A sample encodes to the same message as the message it came from.
        assert deserialize_message(decode_joint_state(wire).to_cdr(), JointState) == msg


def test_nan_values_pass_both_ways():
    # NaN marks an invalid sensor on /legs/force: the wire form must carry it.
    msg = messages.build_leg_forces(3.5, [math.nan, 1.0, 2.0, 3.0, 4.0, 5.0])
    sample = decode_joint_state(serialize_message(msg))
    assert math.isnan(sample.effort[0]) and sample.effort[1:] == (1.0, 2.0, 3.0, 4.0, 5.0)
    back = deserialize_message(encode_joint_state(sample), JointState)
    assert math.isnan(back.effort[0])


def test_a_sample_reads_like_a_message_for_the_contract_parsers():
    forces = [650.0, 700.0, 710.0, 720.0, 730.0, 740.0]
    sample = decode_joint_state(serialize_message(messages.build_leg_forces(12.25, forces)))
    assert messages.parse_leg_forces(sample) == tuple(forces)
    assert messages.seconds_from_time(sample.header.stamp) == 12.25
    command = decode_joint_state(serialize_message(
        messages.build_cylinder_command(1.0, 4, -0.0125)))
    assert messages.parse_cylinder_command(command, 4) == -0.0125
    with pytest.raises(messages.ContractError):
        messages.parse_cylinder_command(command, 5)
    # The samples the nodes publish carry the same content as the builders' messages.
    built = messages.leg_forces_sample(SampleTime(12, 250_000_000), forces)
    assert deserialize_message(built.to_cdr(), JointState) == \
        messages.build_leg_forces(12.25, forces)
    state = messages.cylinder_state_sample(2.0, [0.1] * 6, [0.0] * 6, [1.5] * 6)
    assert deserialize_message(state.to_cdr(), JointState) == \
        messages.build_cylinder_state(2.0, [0.1] * 6, [0.0] * 6, [1.5] * 6)
    cmd = messages.cylinder_command_sample(SampleTime(1, 0), 4, 0.01)
    cmd.velocity[0] = -0.0125                 # a controller changes its sample in place
    assert deserialize_message(cmd.to_cdr(), JointState) == \
        messages.build_cylinder_command(1.0, 4, -0.0125)
    # A decoded stamp goes into a message builder as a stamp.
    assert messages.build_cylinder_command(command.header.stamp, 4, 0.0).header.stamp == \
        Time(sec=1, nanosec=0)
    with pytest.raises(messages.ContractError, match='non-finite'):
        messages.cylinder_command_sample(1.0, 4, math.nan)
    with pytest.raises(messages.ContractError, match='values for'):
        messages.cylinder_state_sample(1.0, [0.1] * 5, [0.0] * 6)


def _valid_wire() -> bytes:
    return serialize_message(messages.build_cylinder_state(
        5.0, [0.1] * 6, [0.01] * 6, [2.0] * 6))


def test_every_truncation_is_refused_with_a_reason():
    msg = messages.build_cylinder_state(5.0, [0.1] * 6, [0.01] * 6, [2.0] * 6)
    wire = encode_joint_state(msg)             # no trailing bytes: every cut loses data
    for size in range(len(wire)):
        with pytest.raises(CdrError):
            decode_joint_state(wire[:size])
    _same(decode_joint_state(wire), msg)
    _same(decode_joint_state(wire + b'\x00' * 12), msg)   # rclpy's own output has a tail


def test_random_corruption_raises_only_cdr_errors():
    # Whatever the bytes, the decoder returns a sample or raises CdrError: nothing else
    # may reach the executor.
    rng = random.Random(11)
    wire = bytearray(_valid_wire())
    decoded = refused = 0
    for _ in range(5000):
        data = bytearray(wire)
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        try:
            sample = decode_joint_state(bytes(data))
        except CdrError:
            refused += 1
            continue
        decoded += 1
        assert len(sample.name) <= MAX_NAMES
        assert all(len(getattr(sample, f)) <= MAX_VALUES for f in FIELDS)
    for _ in range(2000):
        data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 200)))
        try:
            decode_joint_state(b'\x00\x01\x00\x00' + data)
        except CdrError:
            refused += 1
    assert decoded > 1000 and refused > 2000       # both outcomes were exercised


@pytest.mark.parametrize('patch, reason', [
    (lambda w: b'\x00\x00' + w[2:], 'encapsulation'),          # big-endian
    (lambda w: b'\x00\x07' + w[2:], 'encapsulation'),          # XCDR2
    (lambda w: w[:8] + struct.pack('<I', 10 ** 9) + w[12:], 'nanosec'),
    (lambda w: w[:12] + struct.pack('<I', 0) + w[16:], 'string length 0'),
    (lambda w: w[:12] + struct.pack('<I', 10 ** 6) + w[16:], 'string length'),
])
def test_malformed_headers_are_refused_with_the_reason(patch, reason):
    with pytest.raises(CdrError, match=reason):
        decode_joint_state(patch(_valid_wire()))


def _wire_with_names(names_blob: bytes, count: int = 1) -> bytes:
    return (b'\x00\x01\x00\x00' + struct.pack('<iI', 1, 0) + struct.pack('<I', 1) + b'\x00'
            + b'\x00' * 3 + struct.pack('<I', count) + names_blob + b'\x00' * 12)


@pytest.mark.parametrize('blob, count, reason', [
    (struct.pack('<I', 4) + b'leg1', 1, 'not NUL-terminated'),
    (struct.pack('<I', 4) + b'\xff\xfe\x00\x00', 1, 'not UTF-8'),
    (struct.pack('<I', 4) + b'l\x00g\x00', 1, 'NUL inside'),
    (b'', MAX_NAMES + 1, 'more than'),
    (b'', 2 ** 32 - 1, 'more than'),
])
def test_bad_names_are_refused(blob, count, reason):
    with pytest.raises(CdrError, match=reason):
        decode_joint_state(_wire_with_names(blob, count))


def test_a_huge_value_count_is_refused_before_reading():
    wire = encode_joint_state(JointSample(SampleTime(1, 0), ('leg_1',), velocity=[0.5]))
    where = wire.rindex(struct.pack('<I', 1), 0, wire.index(struct.pack('<d', 0.5)))
    forged = wire[:where] + struct.pack('<I', 2 ** 31) + wire[where + 4:]
    with pytest.raises(CdrError, match='more than'):
        decode_joint_state(forged)


@pytest.mark.parametrize('sample, reason', [
    (JointSample(SampleTime(2 ** 31, 0)), 'stamp'),
    (JointSample(SampleTime(1, 10 ** 9)), 'nanosec'),
    (JointSample(SampleTime(1, -1)), 'stamp'),
    (JointSample(SampleTime(1, 0), name=('leg_1', 3)), 'not a string'),
    (JointSample(SampleTime(1, 0), name=('x' * 300,)), 'at most'),
    (JointSample(SampleTime(1, 0), name=('a\x00b',)), 'NUL'),
    (JointSample(SampleTime(1, 0), velocity=['fast']), 'cannot be encoded'),
    (JointSample(SampleTime(1, 0), effort=[0.0] * (MAX_VALUES + 1)), 'more than'),
])
def test_what_cannot_be_encoded_is_refused(sample, reason):
    with pytest.raises(CdrError, match=reason):
        encode_joint_state(sample)


def test_the_callback_decodes_passes_objects_through_and_reports_bad_bytes():
    got, errors = [], []
    callback = JointStateCallback(got.append, errors.append)
    msg = messages.build_leg_forces(1.0, [700.0] * 6)
    callback(serialize_message(msg))
    callback(msg)                              # an in-process delivery: as it is
    callback(b'\x00\x01\x00\x00\x01')          # never raises into the executor
    assert len(got) == 2 and got[1] is msg
    assert isinstance(got[0], JointSample)
    assert messages.parse_leg_forces(got[0]) == (700.0,) * 6
    assert len(errors) == 1 and isinstance(errors[0], CdrError)
    assert 'too short' in str(errors[0]) and callback.decode_errors == 1
