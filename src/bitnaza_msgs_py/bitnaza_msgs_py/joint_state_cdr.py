"""
sensor_msgs/JointState in its wire form (CDR), without rclpy's message objects.

Every hop of the force loop is a JointState (``/legs/force``, ``/legs/force_desired``, the six
``/leg_<i>/cylinder_command``, ``/legs/cylinder_state``). Between processes rclpy builds a
Python ``JointState`` for every message it takes (with its ``Header`` and ``Time``, each
field set through a checking property) and converts one back on every publish: about 40 us
of a process's CPU per message received and as much per message sent here, half of what a
hop costs (docs/latency.md, "The wire form of the loop's messages"). With a raw subscription
(``raw=True``) rclpy hands over the serialised bytes instead, and ``Publisher.publish``
takes bytes; this module decodes and encodes them:

* :func:`decode_joint_state` turns the bytes into a :class:`JointSample`, a light object
  with the fields of a JointState (``header.stamp.sec`` and ``.nanosec``,
  ``header.frame_id``, ``name``, ``position``, ``velocity``, ``effort``), so the contract's
  parsers read it as they read a message. Any malformed input raises :class:`CdrError`
  with the reason: never a partial sample, never an exception of another kind.
* :func:`encode_joint_state` writes any JointState-shaped object (a message or a sample) as
  the bytes rclpy's own serialisation gives (the tests compare them byte for byte).
* :class:`JointStateCallback` is the callback of a raw subscription: it decodes, hands the
  sample to the node's callback, and reports bytes it cannot decode to the node's error
  handler instead of raising. Given a message object (an in-process delivery), it passes it
  through unchanged.

The encoding is plain CDR as the ROS 2 middleware writes it (XCDR1, the 4-byte
encapsulation header, then each field aligned to its size counted from the end of that
header), little-endian: what Fast DDS writes on every host the suite runs on (x86-64 and
arm64); a big-endian message is refused with the reason. This module does not import rclpy.
"""
import struct
from typing import Callable, Dict, List, Sequence, Tuple, Union

# Bounds on what a decoded message may hold: far above the contract's six legs, far below
# what would let a corrupt length allocate memory or hold the executor.
MAX_NAMES = 64
MAX_VALUES = 64
MAX_STRING_BYTES = 256

_CDR_LE = b'\x00\x01'
_HEADER_LE = _CDR_LE + b'\x00\x00'
_ORIGIN = 4                       # alignment counts from the end of the encapsulation header

_U32_LE = struct.Struct('<I')
_STAMP_LE = struct.Struct('<iI')
_MIDDLE_START = _ORIGIN + 8       # header.frame_id follows the stamp

# The last few encoded frame-id-and-names blocks seen, newest first, with what they decode
# to: (bytes, frame_id, names).
_RECENT_SIZE = 8
_RECENT_MIDDLES: List[Tuple[bytes, str, Tuple[str, ...]]] = []

# (frame_id, names) -> the encoded frame_id and name sequence (a publisher's names do not
# change, so this is built once per topic); bounded (emptied when full) so that odd callers
# cannot grow it.
_CACHE_SIZE = 64
_MIDDLE_CACHE: Dict[Tuple[str, Tuple[str, ...]], bytes] = {}
# (the middle's length modulo 8, the three value counts) -> the Struct of the values.
_TAIL_CACHE: Dict[Tuple[int, int, int, int], struct.Struct] = {}


class CdrError(ValueError):
    """Bytes that are not a JointState in CDR, or a value that cannot be encoded."""


class SampleTime:
    """A time stamp with the fields of builtin_interfaces/Time: ``sec``, ``nanosec``."""

    __slots__ = ('sec', 'nanosec')

    def __init__(self, sec: int = 0, nanosec: int = 0) -> None:
        """Hold ``sec`` [s] and ``nanosec`` [ns]."""
        self.sec = sec
        self.nanosec = nanosec

    @classmethod
    def from_nanoseconds(cls, nanoseconds: int) -> 'SampleTime':
        """Return the stamp of a time in integer nanoseconds (>= 0)."""
        sec, nanosec = divmod(int(nanoseconds), 1_000_000_000)
        return cls(sec, nanosec)

    def __eq__(self, other) -> bool:
        """Compare with any object that has ``sec`` and ``nanosec``."""
        return (getattr(other, 'sec', None), getattr(other, 'nanosec', None)) == \
            (self.sec, self.nanosec)

    def __repr__(self) -> str:
        """Show the two fields."""
        return f'SampleTime(sec={self.sec}, nanosec={self.nanosec})'


class SampleHeader:
    """A header with the fields of std_msgs/Header: ``stamp``, ``frame_id``."""

    __slots__ = ('stamp', 'frame_id')

    def __init__(self, stamp=None, frame_id: str = '') -> None:
        """Hold a stamp (any object with ``sec`` and ``nanosec``) and a frame id."""
        self.stamp = SampleTime() if stamp is None else stamp
        self.frame_id = frame_id


class JointSample:
    """
    The fields of a sensor_msgs/JointState, as plain Python values.

    The contract's parsers (``bitnaza_msgs_py.messages``) read it as they read a message. A
    decoded sample holds tuples (a receiver must not change what it was given); a publisher
    may keep one sample, change its stamp and values in place and publish it again, as the
    controllers do with their command.
    """

    __slots__ = ('header', 'name', 'position', 'velocity', 'effort')

    def __init__(self, stamp=None, name: Sequence[str] = (),
                 position: Sequence[float] = (), velocity: Sequence[float] = (),
                 effort: Sequence[float] = (), frame_id: str = '') -> None:
        """Hold the fields; ``stamp`` is any object with ``sec`` and ``nanosec``."""
        self.header = SampleHeader(stamp, frame_id)
        self.name = name
        self.position = position
        self.velocity = velocity
        self.effort = effort

    def __repr__(self) -> str:
        """Show the fields."""
        return (f'JointSample(stamp={self.header.stamp!r}, frame_id={self.header.frame_id!r}, '
                f'name={list(self.name)}, position={list(self.position)}, '
                f'velocity={list(self.velocity)}, effort={list(self.effort)})')

    def to_cdr(self) -> bytes:
        """Return the sample as the bytes of a serialised JointState."""
        return encode_joint_state(self)


def decode_joint_state(data: Union[bytes, bytearray, memoryview]) -> JointSample:
    """
    Decode a serialised sensor_msgs/JointState.

    :param data: the bytes a raw subscription receives (encapsulation header included)
    :returns: the sample; ``name`` and the three value fields are tuples
    :raises CdrError: not a JointState in plain CDR, a length beyond the data or the
        bounds of this module, a string that is not NUL-terminated UTF-8
    """
    if not isinstance(data, bytes):
        data = bytes(data)
    size = len(data)
    if size < _ORIGIN + 12:
        raise CdrError(f'{size} bytes are too short for a JointState')
    if data[:2] != _CDR_LE:
        raise CdrError(f'unsupported CDR encapsulation 0x{data[0]:02x}{data[1]:02x} (plain '
                       'little-endian CDR, 0x0001, expected)')
    sec, nanosec = _STAMP_LE.unpack_from(data, _ORIGIN)
    if nanosec >= 1_000_000_000:
        raise CdrError(f'stamp nanosec {nanosec} is not below 10^9')
    # The frame id and the names are the same in every message of a publisher: bytes seen
    # before decode to what they decoded to then.
    for middle, frame_id, names in _RECENT_MIDDLES:
        if data.startswith(middle, _MIDDLE_START):
            offset = _MIDDLE_START + len(middle)
            break
    else:
        frame_id, names, offset = _decode_middle(data)
        if len(_RECENT_MIDDLES) >= _RECENT_SIZE:
            _RECENT_MIDDLES.pop()
        _RECENT_MIDDLES.insert(0, (data[_MIDDLE_START:offset], frame_id, names))
    fields: List[Tuple[float, ...]] = []
    for field in ('position', 'velocity', 'effort'):
        offset += (_ORIGIN - offset) % 4
        if offset + 4 > size:
            raise CdrError(f'data ends before the {field} sequence')
        (count,) = _U32_LE.unpack_from(data, offset)
        offset += 4
        if count > MAX_VALUES:
            raise CdrError(f'{count} {field} values: more than {MAX_VALUES}')
        if count:
            offset += (_ORIGIN - offset) % 8
            end = offset + 8 * count
            if end > size:
                raise CdrError(f'data ends inside the {count} {field} values')
            fields.append(struct.unpack_from(f'<{count}d', data, offset))
            offset = end
        else:
            fields.append(())
    position, velocity, effort = fields
    return JointSample(SampleTime(sec, nanosec), names, position, velocity, effort, frame_id)


def _decode_middle(data: bytes) -> Tuple[str, Tuple[str, ...], int]:
    """Return the frame id, the names and the offset after them."""
    offset = _MIDDLE_START
    frame_id, offset = _read_string(data, offset, 'header.frame_id')
    offset += (_ORIGIN - offset) % 4
    if offset + 4 > len(data):
        raise CdrError('data ends before the name sequence')
    (count,) = _U32_LE.unpack_from(data, offset)
    offset += 4
    if count > MAX_NAMES:
        raise CdrError(f'{count} names: more than {MAX_NAMES}')
    names: List[str] = []
    for i in range(count):
        offset += (_ORIGIN - offset) % 4
        name, offset = _read_string(data, offset, f'name[{i}]')
        names.append(name)
    return frame_id, tuple(names), offset


def _read_string(data: bytes, offset: int, what: str) -> Tuple[str, int]:
    """Return a CDR string at ``offset`` (already aligned) and the offset after it."""
    if offset + 4 > len(data):
        raise CdrError(f'data ends before {what}')
    (length,) = _U32_LE.unpack_from(data, offset)
    offset += 4
    if length == 0 or length > MAX_STRING_BYTES + 1:
        raise CdrError(f'{what}: string length {length} (1 to {MAX_STRING_BYTES + 1} with '
                       'its NUL)')
    end = offset + length
    if end > len(data):
        raise CdrError(f'{what}: data ends inside the string')
    if data[end - 1] != 0:
        raise CdrError(f'{what}: the string is not NUL-terminated')
    try:
        text = data[offset:end - 1].decode('utf-8')
    except UnicodeDecodeError as exc:
        raise CdrError(f'{what}: not UTF-8 ({exc.reason})') from None
    if '\x00' in text:
        raise CdrError(f'{what}: a NUL inside the string')
    return text, end


def encode_joint_state(msg) -> bytes:
    """
    Encode a JointState-shaped object (a message or a :class:`JointSample`) little-endian.

    :raises CdrError: a stamp outside int32 seconds / nanoseconds below 10^9, a name or
        frame id that is not a string or is longer than the bounds, a value that is not a
        number
    """
    header = msg.header
    stamp = header.stamp
    try:
        head = _STAMP_LE.pack(stamp.sec, stamp.nanosec)
    except (struct.error, TypeError) as exc:
        raise CdrError(f'stamp ({stamp.sec!r}, {stamp.nanosec!r}) cannot be encoded: '
                       f'{exc}') from None
    if stamp.nanosec >= 1_000_000_000:
        raise CdrError(f'stamp nanosec {stamp.nanosec} is not below 10^9')
    key = (header.frame_id, tuple(msg.name))
    middle = _MIDDLE_CACHE.get(key)
    if middle is None:
        middle = _encode_middle(*key)
    position, velocity, effort = msg.position, msg.velocity, msg.effort
    counts = (len(middle) % 8, len(position), len(velocity), len(effort))
    tail = _TAIL_CACHE.get(counts)
    if tail is None:
        tail = _tail_struct(*counts)
    try:
        values = tail.pack(counts[1], *position, counts[2], *velocity, counts[3], *effort)
    except (struct.error, TypeError) as exc:
        raise CdrError(f'the values cannot be encoded: {exc}') from None
    return b''.join((_HEADER_LE, head, middle, values))


def _tail_struct(middle_mod_8: int, position: int, velocity: int,
                 effort: int) -> struct.Struct:
    """Return the Struct of the three value sequences (their counts) after the middle."""
    counts = (position, velocity, effort)
    if any(count > MAX_VALUES for count in counts):
        raise CdrError(f'{max(counts)} values in a field: more than {MAX_VALUES}')
    fmt = '<'
    offset = 8 + middle_mod_8              # from the origin, modulo 8 is what matters
    for count in counts:
        pad = (-offset) % 4
        fmt += 'x' * pad + 'I'
        offset += pad + 4
        if count:
            pad = (-offset) % 8
            fmt += 'x' * pad + f'{count}d'
            offset += pad + 8 * count
    tail = struct.Struct(fmt)
    if len(_TAIL_CACHE) >= _CACHE_SIZE:
        _TAIL_CACHE.clear()                # odd callers must not evict the hot keys for good
    _TAIL_CACHE[(middle_mod_8, position, velocity, effort)] = tail
    return tail


def _encode_middle(frame_id: str, names: Tuple[str, ...]) -> bytes:
    """Return header.frame_id and the name sequence, encoded from offset 8 of the origin."""
    if len(names) > MAX_NAMES:
        raise CdrError(f'{len(names)} names: more than {MAX_NAMES}')
    out = bytearray(_encode_string(frame_id, 'header.frame_id'))
    offset = 8 + len(out)
    pad = (-offset) % 4
    out += b'\x00' * pad + _U32_LE.pack(len(names))
    for i, name in enumerate(names):
        pad = (-(8 + len(out))) % 4
        out += b'\x00' * pad + _encode_string(name, f'name[{i}]')
    middle = bytes(out)
    if len(_MIDDLE_CACHE) >= _CACHE_SIZE:
        _MIDDLE_CACHE.clear()
    _MIDDLE_CACHE[(frame_id, names)] = middle
    return middle


def _encode_string(text: str, what: str) -> bytes:
    if not isinstance(text, str):
        raise CdrError(f'{what} is a {type(text).__name__}, not a string')
    raw = text.encode('utf-8')
    if len(raw) > MAX_STRING_BYTES or b'\x00' in raw:
        raise CdrError(f'{what}: {len(raw)} bytes or a NUL (at most {MAX_STRING_BYTES}, none)')
    return _U32_LE.pack(len(raw) + 1) + raw + b'\x00'


class JointStateCallback:
    """
    The callback of a raw JointState subscription.

    Bytes are decoded and the sample handed to ``callback``; bytes that do not decode go to
    ``on_error(exc)`` (the node counts and logs them, as it does a message that breaks the
    contract) and never raise into the executor. Anything else (a message or a sample
    delivered in-process) is handed to ``callback`` as it is.
    """

    __slots__ = ('callback', 'on_error', 'decode_errors')

    def __init__(self, callback: Callable[[object], None],
                 on_error: Callable[[CdrError], None]) -> None:
        """Wrap ``callback``; ``on_error`` gets each :class:`CdrError`."""
        self.callback = callback
        self.on_error = on_error
        self.decode_errors = 0

    def __call__(self, data) -> None:
        """Decode ``data`` if it is bytes, then call the node's callback."""
        if isinstance(data, (bytes, bytearray, memoryview)):
            try:
                data = decode_joint_state(data)
            except CdrError as exc:
                self.decode_errors += 1
                self.on_error(exc)
                return
        self.callback(data)
