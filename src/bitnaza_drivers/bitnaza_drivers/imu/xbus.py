"""
The Xsens Xbus protocol (MTi-300 over RS422), ROS-free.

Framing ``FA FF MID LEN DATA CS`` with both length forms, the checksum, an incremental
parser that survives split reads, garbage, ``FA`` inside payloads and corrupt frames (it
drops one byte and rescans), MTData2 items in all four precisions and three frames
(orientation converted to ENU for REP-145), encoders for every message the driver and the
emulator exchange, the configuration handshake as a small state machine the caller steps,
and a host time-stamp estimator. Errors are :class:`XbusError` subclasses; nothing here
logs, sleeps or touches a port.
"""
import math
import struct
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

PREAMBLE = 0xFA
BUS_ID = 0xFF
EXTENDED_LENGTH = 0xFF
MAX_PAYLOAD_BYTES = 2048
STANDARD_OVERHEAD = 5
EXTENDED_OVERHEAD = 7

# Message ids (the reply or ack of a request is MID + 1).
MID_REQ_DID = 0x00
MID_DEVICE_ID = 0x01
MID_CONFIGURATION = 0x0D
MID_GOTO_MEASUREMENT = 0x10
MID_GOTO_MEASUREMENT_ACK = 0x11
MID_REQ_FW_REV = 0x12
MID_FIRMWARE_REV = 0x13
MID_REQ_BAUDRATE = 0x18
MID_REQ_BAUDRATE_ACK = 0x19
MID_REQ_PRODUCT_CODE = 0x1C
MID_PRODUCT_CODE = 0x1D
MID_GOTO_CONFIG = 0x30
MID_GOTO_CONFIG_ACK = 0x31
MID_MTDATA2 = 0x36
MID_WAKEUP = 0x3E
MID_WAKEUP_ACK = 0x3F
MID_RESET = 0x40
MID_RESET_ACK = 0x41
MID_ERROR = 0x42
MID_EMTS = 0x91
MID_SET_OUTPUT_CONFIGURATION = 0xC0
MID_OUTPUT_CONFIGURATION = 0xC1

ERROR_NAMES: Dict[int, str] = {
    0x04: 'invalid message',
    0x20: 'baud rate out of range',
    0x21: 'invalid parameter',
    0x28: 'device error',
    0x29: 'data overflow (output configuration too large for the baud rate)',
    0x2A: 'buffer overflow',
    0x35: 'output configuration error',
}

BAUD_CODES: Dict[int, int] = {115200: 0x02, 230400: 0x01, 460800: 0x00, 921600: 0x0A}

# Data identifiers (matched on xdi & 0xFFF0).
XDI_TEMPERATURE = 0x0810
XDI_PACKET_COUNTER = 0x1020
XDI_SAMPLE_TIME_FINE = 0x1060
XDI_QUATERNION = 0x2010
XDI_ROTATION_MATRIX = 0x2020
XDI_EULER_ANGLES = 0x2030
XDI_ACCELERATION = 0x4020
XDI_FREE_ACCELERATION = 0x4030
XDI_RATE_OF_TURN = 0x8020
XDI_MAGNETIC_FIELD = 0xC020
XDI_STATUS_WORD = 0xE020
XDI_TYPE_MASK = 0xFFF0
XDI_PRECISION_MASK = 0x0003
XDI_FRAME_MASK = 0x000C
RATE_EVERY_PACKET = 0xFFFF

# Precisions (XDI bits 0-1) and coordinate frames (XDI bits 2-3).
FLOAT32 = 0
FP1220 = 1
FP1632 = 2
FLOAT64 = 3
PRECISION_NAMES: Dict[str, int] = {'float32': FLOAT32, 'fp1220': FP1220, 'fp1632': FP1632,
                                   'float64': FLOAT64}
PRECISION_BYTES: Dict[int, int] = {FLOAT32: 4, FP1220: 4, FP1632: 6, FLOAT64: 8}
FRAME_ENU = 0x0
FRAME_NED = 0x4
FRAME_NWU = 0x8
FRAME_NAMES: Dict[str, int] = {'enu': FRAME_ENU, 'ned': FRAME_NED, 'nwu': FRAME_NWU}

STATUS_SELFTEST_OK = 1 << 0
STATUS_ORIENTATION_VALID = 1 << 1
STATUS_ANY_CLIPPING = 1 << 19

SAMPLE_TIME_FINE_HZ = 10_000
SAMPLE_TIME_FINE_WRAP = 864_000_000
DEVICE_RATE_HZ = 400
BITS_PER_BYTE_8N1 = 10

# Rotation from each local frame to ENU, as a quaternion (w, x, y, z): q_enu = Q * q_local.
_SQRT_HALF = math.sqrt(0.5)
_LOCAL_TO_ENU: Dict[int, Tuple[float, float, float, float]] = {
    FRAME_ENU: (1.0, 0.0, 0.0, 0.0),
    FRAME_NED: (0.0, _SQRT_HALF, _SQRT_HALF, 0.0),    # x=N->y, y=E->x, z=D->-z
    FRAME_NWU: (_SQRT_HALF, 0.0, 0.0, _SQRT_HALF),    # Rz(+90 deg)
}


class XbusError(Exception):
    """Base of every error this module raises."""


class FrameError(XbusError):
    """A byte string is not one well-formed Xbus frame."""


class ChecksumError(FrameError):
    """A frame's checksum does not sum to zero."""


class PayloadError(XbusError):
    """A payload (MTData2 items, a reply) is malformed."""


class DeviceError(XbusError):
    """The device sent an Error message (MID 0x42)."""

    def __init__(self, code: int):
        self.code = int(code)
        self.name = error_name(code)
        super().__init__(f'device error 0x{self.code:02X}: {self.name}')


class HandshakeError(XbusError):
    """The configuration handshake failed (timeout, refused or mismatched configuration)."""


class ConfigurationMismatchError(HandshakeError):
    """The device applied another output configuration than the one requested (a fault)."""


def error_name(code: int) -> str:
    """Return the name of a device error code (MID 0x42 payload)."""
    return ERROR_NAMES.get(int(code), f'unknown error 0x{int(code):02X}')


# ---------------------------------------------------------------------------------------
# Framing
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Message:
    """One decoded Xbus frame: message id, payload, frame size and stream end position."""

    mid: int
    payload: bytes = b''
    size: int = 0
    end: int = 0


def checksum(body: bytes) -> int:
    """Return the checksum byte for ``body`` (every byte after ``FA``, checksum excluded)."""
    return (-sum(body)) & 0xFF


def encode_frame(mid: int, payload: bytes = b'') -> bytes:
    """
    Encode one Xbus frame.

    :param mid: message id, 0..255
    :param payload: message data; 255 bytes or more use the extended length form
    :returns: the frame bytes
    :raises FrameError: for a bad mid or a payload over 2048 bytes
    """
    if not 0 <= mid <= 0xFF:
        raise FrameError(f'message id must be a byte, got {mid!r}')
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise FrameError(f'payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}')
    if len(payload) < EXTENDED_LENGTH:
        body = bytes((BUS_ID, mid, len(payload))) + payload
    else:
        body = bytes((BUS_ID, mid, EXTENDED_LENGTH)) + struct.pack('>H', len(payload)) + payload
    return bytes((PREAMBLE,)) + body + bytes((checksum(body),))


def decode_frame(frame: bytes) -> Message:
    """
    Decode exactly one complete frame.

    :raises FrameError: wrong preamble, bus id, length or size
    :raises ChecksumError: the checksum does not pass
    """
    frame = bytes(frame)
    if len(frame) < STANDARD_OVERHEAD:
        raise FrameError(f'a frame has at least 5 bytes, got {len(frame)}')
    if frame[0] != PREAMBLE or frame[1] != BUS_ID:
        raise FrameError(f'frame starts with {frame[:2].hex(" ")}, expected fa ff')
    if frame[3] == EXTENDED_LENGTH:
        if len(frame) < EXTENDED_OVERHEAD:
            raise FrameError('extended frame shorter than 7 bytes')
        length = (frame[4] << 8) | frame[5]
        start = 6
    else:
        length = frame[3]
        start = 4
    if length > MAX_PAYLOAD_BYTES:
        raise FrameError(f'payload length {length} exceeds {MAX_PAYLOAD_BYTES}')
    if len(frame) != start + length + 1:
        raise FrameError(f'frame of {len(frame)} bytes declares {length} payload bytes')
    if sum(frame[1:]) & 0xFF:
        raise ChecksumError(f'bad checksum 0x{frame[-1]:02X} in {frame[:4].hex(" ")} frame')
    return Message(frame[2], frame[start:-1], len(frame), len(frame))


class XbusParser:
    """
    Incremental Xbus frame parser.

    Feed it whatever a read returned; it returns the complete, checksum-valid frames and
    keeps the rest. A bad candidate (wrong bus id, oversized length, bad checksum) costs
    one byte and a rescan, so a frame hidden behind a false ``FA`` is still found.

    Counters: ``frames`` (accepted), ``checksum_failures``, ``resyncs`` (bytes dropped),
    ``bytes_in`` (bytes fed; :attr:`Message.end` is a position in that count).
    """

    def __init__(self, max_payload_bytes: int = MAX_PAYLOAD_BYTES):
        self._buf = bytearray()
        self._base = 0             # stream position of self._buf[0]
        self._max = int(max_payload_bytes)
        self.frames = 0
        self.checksum_failures = 0
        self.resyncs = 0
        self.bytes_in = 0

    @property
    def pending(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect); counters are kept."""
        self._base += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes) -> List[Message]:
        """
        Add received bytes; return the frames completed by them, in order.

        :param data: bytes as read from the port (any split)
        :returns: the decoded messages; never raises on bad input
        """
        buf = self._buf
        buf += data
        self.bytes_in += len(data)
        out: List[Message] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                self.resyncs += n - pos
                pos = n
                break
            self.resyncs += start - pos
            pos = start
            if n - pos < 4:
                break
            if buf[pos + 1] != BUS_ID:
                pos += 1
                self.resyncs += 1
                continue
            length = buf[pos + 3]
            head = 4
            if length == EXTENDED_LENGTH:
                if n - pos < 6:
                    break
                length = (buf[pos + 4] << 8) | buf[pos + 5]
                head = 6
                if length > self._max:
                    pos += 1
                    self.resyncs += 1
                    continue
            end = pos + head + length + 1
            if end > n:
                break
            if sum(buf[pos + 1:end]) & 0xFF:
                self.checksum_failures += 1
                self.resyncs += 1
                pos += 1
                continue
            self.frames += 1
            out.append(Message(buf[pos + 2], bytes(buf[pos + head:end - 1]), end - pos,
                               self._base + end))
            pos = end
        if pos:
            del buf[:pos]
            self._base += pos
        return out


# ---------------------------------------------------------------------------------------
# Numbers
# ---------------------------------------------------------------------------------------
_FP1220_SCALE = float(1 << 20)
_FP1632_SCALE = float(1 << 32)


def encode_reals(values: Sequence[float], precision: int = FLOAT32) -> bytes:
    """
    Encode reals in one of the four Xbus precisions (big-endian).

    :raises PayloadError: for an unknown precision or a value out of the fixed-point range
    """
    out = bytearray()
    for value in values:
        value = float(value)
        if precision == FLOAT32:
            out += struct.pack('>f', value)
        elif precision == FLOAT64:
            out += struct.pack('>d', value)
        elif precision == FP1220:
            raw = round(value * _FP1220_SCALE) if math.isfinite(value) else 1 << 31
            if not -(1 << 31) <= raw < (1 << 31):
                raise PayloadError(f'{value!r} is outside the FP12.20 range')
            out += struct.pack('>i', raw)
        elif precision == FP1632:
            raw = round(value * _FP1632_SCALE) if math.isfinite(value) else 1 << 47
            if not -(1 << 47) <= raw < (1 << 47):
                raise PayloadError(f'{value!r} is outside the FP16.32 range')
            out += struct.pack('>Ih', raw & 0xFFFFFFFF, raw >> 32)
        else:
            raise PayloadError(f'unknown precision {precision!r}')
    return bytes(out)


def decode_reals(data: bytes, precision: int, count: int) -> Tuple[float, ...]:
    """
    Decode ``count`` reals of ``precision`` from ``data``.

    :raises PayloadError: when ``data`` does not hold exactly ``count`` values
    """
    width = PRECISION_BYTES.get(precision)
    if width is None:
        raise PayloadError(f'unknown precision {precision!r}')
    if len(data) != width * count:
        raise PayloadError(f'{len(data)} bytes for {count} values of {width} bytes')
    if precision == FLOAT32:
        return struct.unpack(f'>{count}f', data)
    if precision == FLOAT64:
        return struct.unpack(f'>{count}d', data)
    if precision == FP1220:
        return tuple(v / _FP1220_SCALE for v in struct.unpack(f'>{count}i', data))
    words = struct.unpack('>' + 'Ih' * count, data)
    return tuple(((words[2 * i + 1] << 32) | words[2 * i]) / _FP1632_SCALE
                 for i in range(count))


# ---------------------------------------------------------------------------------------
# Rotations (quaternions w, x, y, z)
# ---------------------------------------------------------------------------------------
def quaternion_multiply(a: Sequence[float], b: Sequence[float]
                        ) -> Tuple[float, float, float, float]:
    """Return the Hamilton product a * b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quaternion_conjugate(q: Sequence[float]) -> Tuple[float, float, float, float]:
    """Return the conjugate (the inverse rotation of a unit quaternion)."""
    return (q[0], -q[1], -q[2], -q[3])


def to_enu(q_local: Sequence[float], frame: int) -> Tuple[float, float, float, float]:
    """Return the orientation relative to ENU of one given relative to ``frame``."""
    return quaternion_multiply(_LOCAL_TO_ENU[frame], q_local)


def from_enu(q_enu: Sequence[float], frame: int) -> Tuple[float, float, float, float]:
    """Return the orientation relative to ``frame`` of one given relative to ENU."""
    return quaternion_multiply(quaternion_conjugate(_LOCAL_TO_ENU[frame]), q_enu)


def matrix_to_quaternion(m: Sequence[Sequence[float]]) -> Tuple[float, float, float, float]:
    """Return the unit quaternion (w >= 0) of a rotation matrix given as rows."""
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s,
             (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(max(1e-30, 1.0 + m[0][0] - m[1][1] - m[2][2]))
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s,
             (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(max(1e-30, 1.0 + m[1][1] - m[0][0] - m[2][2]))
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s,
             (m[1][2] + m[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(max(1e-30, 1.0 + m[2][2] - m[0][0] - m[1][1]))
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s,
             0.25 * s)
    return _normalised(q if q[0] >= 0.0 else tuple(-v for v in q))


def quaternion_to_matrix(q: Sequence[float]) -> Tuple[Tuple[float, float, float], ...]:
    """Return the rotation matrix (rows) of a unit quaternion."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def euler_deg_to_quaternion(roll_deg: float, pitch_deg: float, yaw_deg: float
                            ) -> Tuple[float, float, float, float]:
    """Return the quaternion of R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees."""
    cr, sr = math.cos(math.radians(roll_deg) / 2), math.sin(math.radians(roll_deg) / 2)
    cp, sp = math.cos(math.radians(pitch_deg) / 2), math.sin(math.radians(pitch_deg) / 2)
    cy, sy = math.cos(math.radians(yaw_deg) / 2), math.sin(math.radians(yaw_deg) / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def quaternion_to_euler_deg(q: Sequence[float]) -> Tuple[float, float, float]:
    """Return roll, pitch, yaw [deg] of a unit quaternion (inverse of the above)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def _normalised(q: Sequence[float]) -> Tuple[float, float, float, float]:
    norm = math.sqrt(sum(v * v for v in q))
    if not math.isfinite(norm) or norm < 1e-9:
        raise PayloadError(f'not a rotation: {tuple(q)!r}')
    return tuple(v / norm for v in q)   # type: ignore[return-value]


# ---------------------------------------------------------------------------------------
# MTData2
# ---------------------------------------------------------------------------------------
@dataclass
class MtData2:
    """
    One decoded MTData2 packet; absent items are None.

    Orientation fields hold what the device sent (frame in ``orientation_frame``);
    :meth:`orientation_enu` returns it as an ENU quaternion for REP-145.
    """

    packet_counter: Optional[int] = None
    sample_time_fine: Optional[int] = None
    quaternion: Optional[Tuple[float, float, float, float]] = None
    rotation_matrix: Optional[Tuple[Tuple[float, float, float], ...]] = None
    euler_deg: Optional[Tuple[float, float, float]] = None
    orientation_frame: int = FRAME_ENU
    acceleration_m_per_s2: Optional[Tuple[float, float, float]] = None
    free_acceleration_m_per_s2: Optional[Tuple[float, float, float]] = None
    rate_of_turn_rad_per_s: Optional[Tuple[float, float, float]] = None
    magnetic_field: Optional[Tuple[float, float, float]] = None
    temperature_c: Optional[float] = None
    status_word: Optional[int] = None
    unknown_xdis: List[int] = field(default_factory=list)

    @property
    def orientation_valid(self) -> bool:
        """Return True unless a status word says the filter orientation is invalid."""
        return self.status_word is None or bool(self.status_word & STATUS_ORIENTATION_VALID)

    def orientation_enu(self) -> Optional[Tuple[float, float, float, float]]:
        """
        Return the orientation as a unit quaternion relative to ENU, or None.

        Prefers the quaternion, then the rotation matrix, then Euler angles.

        :raises PayloadError: for a degenerate or non-finite orientation
        """
        if self.quaternion is not None:
            q = _normalised(self.quaternion)
        elif self.rotation_matrix is not None:
            if not all(math.isfinite(v) for row in self.rotation_matrix for v in row):
                raise PayloadError('non-finite rotation matrix')
            q = matrix_to_quaternion(self.rotation_matrix)
        elif self.euler_deg is not None:
            if not all(math.isfinite(v) for v in self.euler_deg):
                raise PayloadError('non-finite Euler angles')
            q = euler_deg_to_quaternion(*self.euler_deg)
        else:
            return None
        return _normalised(to_enu(q, self.orientation_frame))


_VECTOR_ITEMS = {
    XDI_ACCELERATION: 'acceleration_m_per_s2',
    XDI_FREE_ACCELERATION: 'free_acceleration_m_per_s2',
    XDI_RATE_OF_TURN: 'rate_of_turn_rad_per_s',
    XDI_MAGNETIC_FIELD: 'magnetic_field',
}


def iter_items(payload: bytes) -> Iterable[Tuple[int, bytes]]:
    """
    Yield (xdi, data) of each MTData2 item, walking by the SIZE bytes.

    :raises PayloadError: when an item runs past the end of the payload
    """
    pos = 0
    n = len(payload)
    while pos < n:
        if n - pos < 3:
            raise PayloadError(f'{n - pos} trailing bytes after the last MTData2 item')
        xdi = (payload[pos] << 8) | payload[pos + 1]
        size = payload[pos + 2]
        if pos + 3 + size > n:
            raise PayloadError(f'item 0x{xdi:04X} of {size} bytes runs past the payload')
        yield xdi, payload[pos + 3:pos + 3 + size]
        pos += 3 + size


def decode_mtdata2(payload: bytes) -> MtData2:
    """
    Decode an MTData2 payload; unknown items are skipped by size and listed.

    :raises PayloadError: for a malformed item (bad size, truncated payload)
    """
    out = MtData2()
    for xdi, data in iter_items(payload):
        kind = xdi & XDI_TYPE_MASK
        precision = xdi & XDI_PRECISION_MASK
        if kind == XDI_PACKET_COUNTER:
            if len(data) != 2:
                raise PayloadError(f'PacketCounter of {len(data)} bytes')
            out.packet_counter = (data[0] << 8) | data[1]
        elif kind == XDI_SAMPLE_TIME_FINE:
            if len(data) != 4:
                raise PayloadError(f'SampleTimeFine of {len(data)} bytes')
            out.sample_time_fine = struct.unpack('>I', data)[0]
        elif kind == XDI_STATUS_WORD:
            if len(data) != 4:
                raise PayloadError(f'StatusWord of {len(data)} bytes')
            out.status_word = struct.unpack('>I', data)[0]
        elif kind == XDI_QUATERNION:
            qw, qx, qy, qz = decode_reals(data, precision, 4)
            out.quaternion = (qw, qx, qy, qz)
            out.orientation_frame = _frame_of(xdi)
        elif kind == XDI_ROTATION_MATRIX:
            v = decode_reals(data, precision, 9)
            # Column-major on the wire: element (row i, column j) is v[3 * j + i].
            out.rotation_matrix = tuple((v[i], v[3 + i], v[6 + i]) for i in range(3))
            out.orientation_frame = _frame_of(xdi)
        elif kind == XDI_EULER_ANGLES:
            roll, pitch, yaw = decode_reals(data, precision, 3)
            out.euler_deg = (roll, pitch, yaw)
            out.orientation_frame = _frame_of(xdi)
        elif kind in _VECTOR_ITEMS:
            setattr(out, _VECTOR_ITEMS[kind], decode_reals(data, precision, 3))
        elif kind == XDI_TEMPERATURE:
            out.temperature_c = decode_reals(data, precision, 1)[0]
        else:
            out.unknown_xdis.append(xdi)
    return out


def _frame_of(xdi: int) -> int:
    frame = xdi & XDI_FRAME_MASK
    if frame not in _LOCAL_TO_ENU:
        raise PayloadError(f'XDI 0x{xdi:04X} has the reserved frame bits 0xC')
    return frame


def encode_item(xdi: int, data: bytes) -> bytes:
    """Encode one MTData2 item (XDI, SIZE, DATA)."""
    if len(data) > 0xFF:
        raise PayloadError(f'item of {len(data)} bytes does not fit a SIZE byte')
    return struct.pack('>HB', xdi, len(data)) + bytes(data)


def encode_mtdata2(packet_counter: Optional[int] = None,
                   sample_time_fine: Optional[int] = None,
                   quaternion: Optional[Sequence[float]] = None,
                   rotation_matrix: Optional[Sequence[Sequence[float]]] = None,
                   euler_deg: Optional[Sequence[float]] = None,
                   acceleration_m_per_s2: Optional[Sequence[float]] = None,
                   free_acceleration_m_per_s2: Optional[Sequence[float]] = None,
                   rate_of_turn_rad_per_s: Optional[Sequence[float]] = None,
                   magnetic_field: Optional[Sequence[float]] = None,
                   temperature_c: Optional[float] = None,
                   status_word: Optional[int] = None,
                   precision: int = FLOAT32, frame: int = FRAME_ENU,
                   extra_items: Sequence[Tuple[int, bytes]] = ()) -> bytes:
    """
    Encode an MTData2 payload; orientation values are given relative to ``frame``.

    ``rotation_matrix`` is given as rows and written column-major, as the device does.

    :returns: the payload (wrap it with ``encode_frame(MID_MTDATA2, ...)``)
    """
    items = bytearray()
    if packet_counter is not None:
        items += encode_item(XDI_PACKET_COUNTER, struct.pack('>H', packet_counter & 0xFFFF))
    if sample_time_fine is not None:
        items += encode_item(XDI_SAMPLE_TIME_FINE,
                             struct.pack('>I', sample_time_fine % SAMPLE_TIME_FINE_WRAP))
    if euler_deg is not None:
        items += encode_item(XDI_EULER_ANGLES | frame | precision,
                             encode_reals(euler_deg, precision))
    if quaternion is not None:
        items += encode_item(XDI_QUATERNION | frame | precision,
                             encode_reals(quaternion, precision))
    if rotation_matrix is not None:
        column_major = [rotation_matrix[i][j] for j in range(3) for i in range(3)]
        items += encode_item(XDI_ROTATION_MATRIX | frame | precision,
                             encode_reals(column_major, precision))
    for xdi, values in ((XDI_ACCELERATION, acceleration_m_per_s2),
                        (XDI_FREE_ACCELERATION, free_acceleration_m_per_s2),
                        (XDI_RATE_OF_TURN, rate_of_turn_rad_per_s),
                        (XDI_MAGNETIC_FIELD, magnetic_field)):
        if values is not None:
            items += encode_item(xdi | precision, encode_reals(values, precision))
    if temperature_c is not None:
        items += encode_item(XDI_TEMPERATURE | precision,
                             encode_reals([temperature_c], precision))
    if status_word is not None:
        items += encode_item(XDI_STATUS_WORD, struct.pack('>I', status_word & 0xFFFFFFFF))
    for xdi, data in extra_items:
        items += encode_item(xdi, data)
    return bytes(items)


# ---------------------------------------------------------------------------------------
# Configuration messages
# ---------------------------------------------------------------------------------------
OutputConfiguration = List[Tuple[int, int]]


def encode_output_configuration(config: Sequence[Tuple[int, int]]) -> bytes:
    """Encode a SetOutputConfiguration payload from (xdi, rate_hz or 0xFFFF) pairs."""
    return b''.join(struct.pack('>HH', xdi, rate) for xdi, rate in config)


def decode_output_configuration(payload: bytes) -> OutputConfiguration:
    """
    Decode an output configuration (request or ack echo) into (xdi, rate) pairs.

    :raises PayloadError: when the length is not a multiple of 4
    """
    if len(payload) % 4:
        raise PayloadError(f'output configuration of {len(payload)} bytes (not 4 per item)')
    return [struct.unpack('>HH', payload[i:i + 4]) for i in range(0, len(payload), 4)]


def driver_output_configuration(rate_hz: int, precision: int = FLOAT32,
                                frame: int = FRAME_ENU) -> OutputConfiguration:
    """
    Return the driver's output configuration at ``rate_hz``.

    SampleTimeFine, PacketCounter, Quaternion, Acceleration, RateOfTurn and StatusWord.

    :raises ValueError: when ``rate_hz`` does not divide 400 Hz
    """
    reason = rate_error(rate_hz)
    if reason:
        raise ValueError(reason)
    return [(XDI_SAMPLE_TIME_FINE, rate_hz), (XDI_PACKET_COUNTER, rate_hz),
            (XDI_QUATERNION | frame | precision, rate_hz),
            (XDI_ACCELERATION | precision, rate_hz), (XDI_RATE_OF_TURN | precision, rate_hz),
            (XDI_STATUS_WORD, rate_hz)]


def rate_error(rate_hz) -> Optional[str]:
    """Return why ``rate_hz`` is not a valid MTi output rate, or None when it is."""
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int):
        return f'rate_hz must be an integer, got {rate_hz!r}'
    if not 1 <= rate_hz <= DEVICE_RATE_HZ or DEVICE_RATE_HZ % rate_hz:
        divisors = [d for d in range(1, DEVICE_RATE_HZ + 1) if DEVICE_RATE_HZ % d == 0]
        return f'rate_hz = {rate_hz} is not a divisor of {DEVICE_RATE_HZ} Hz; use one of ' \
               f'{divisors}'
    return None


_ITEM_VALUES = {XDI_QUATERNION: 4, XDI_ROTATION_MATRIX: 9, XDI_EULER_ANGLES: 3,
                XDI_ACCELERATION: 3, XDI_FREE_ACCELERATION: 3, XDI_RATE_OF_TURN: 3,
                XDI_MAGNETIC_FIELD: 3, XDI_TEMPERATURE: 1}
_ITEM_BYTES = {XDI_PACKET_COUNTER: 2, XDI_SAMPLE_TIME_FINE: 4, XDI_STATUS_WORD: 4}


def mtdata2_frame_bytes(config: Sequence[Tuple[int, int]]) -> int:
    """Return the wire size of the MTData2 frame an output configuration produces."""
    payload = 0
    for xdi, _ in config:
        kind = xdi & XDI_TYPE_MASK
        if kind in _ITEM_VALUES:
            payload += 3 + _ITEM_VALUES[kind] * PRECISION_BYTES[xdi & XDI_PRECISION_MASK]
        else:
            payload += 3 + _ITEM_BYTES.get(kind, 0)
    return payload + (STANDARD_OVERHEAD if payload < EXTENDED_LENGTH else EXTENDED_OVERHEAD)


def link_load(config: Sequence[Tuple[int, int]], baudrate: int) -> float:
    """Return the fraction of an 8N1 link at ``baudrate`` the configuration's stream uses."""
    rates = [r for _, r in config if r != RATE_EVERY_PACKET]
    rate = max(rates) if rates else DEVICE_RATE_HZ
    return rate * mtdata2_frame_bytes(config) * BITS_PER_BYTE_8N1 / float(baudrate)


def decode_firmware_revision(payload: bytes) -> str:
    """Return 'major.minor.rev' (3 or 11 byte forms)."""
    if len(payload) < 3:
        raise PayloadError(f'firmware revision of {len(payload)} bytes')
    text = f'{payload[0]}.{payload[1]}.{payload[2]}'
    if len(payload) >= 11:
        build, svn = struct.unpack('>II', payload[3:11])
        text += f' build {build} rev {svn}'
    return text


def decode_device_id(payload: bytes) -> int:
    """Return the device id (4 bytes; 8-byte ids use their low word)."""
    if len(payload) not in (4, 8):
        raise PayloadError(f'device id of {len(payload)} bytes')
    return struct.unpack('>I', payload[-4:])[0]


# ---------------------------------------------------------------------------------------
# Configuration handshake (a state machine the caller steps: no I/O, no sleeping)
# ---------------------------------------------------------------------------------------
class Handshake:
    """
    GoToConfig, ReqDID, ReqFWRev, SetOutputConfiguration, GoToMeasurement.

    The caller writes what :meth:`start`, :meth:`handle` and :meth:`poll` return. GoToConfig
    is resent every ``resend_s`` while the device streams (its ack may sit behind queued
    MTData2 frames); the other requests are resent too, and any step not acknowledged
    within ``step_timeout_s`` fails the handshake. The output-configuration ack must echo
    exactly what was requested.
    """

    STEPS = ('goto_config', 'req_did', 'req_fw_rev', 'set_output', 'goto_measurement')
    _REQUESTS = {
        'goto_config': (MID_GOTO_CONFIG, MID_GOTO_CONFIG_ACK),
        'req_did': (MID_REQ_DID, MID_DEVICE_ID),
        'req_fw_rev': (MID_REQ_FW_REV, MID_FIRMWARE_REV),
        'set_output': (MID_SET_OUTPUT_CONFIGURATION, MID_OUTPUT_CONFIGURATION),
        'goto_measurement': (MID_GOTO_MEASUREMENT, MID_GOTO_MEASUREMENT_ACK),
    }

    def __init__(self, output_configuration: Sequence[Tuple[int, int]],
                 resend_s: float = 0.1, step_timeout_s: float = 2.0):
        self.output_configuration: OutputConfiguration = [
            (xdi, rate) for xdi, rate in output_configuration]
        self.resend_s = float(resend_s)
        self.step_timeout_s = float(step_timeout_s)
        self.step: Optional[str] = None
        self.done = False
        self.device_id: Optional[int] = None
        self.firmware: Optional[str] = None
        self.applied_configuration: Optional[OutputConfiguration] = None
        self.frames_sent = 0
        self._step_start = 0.0
        self._last_send = 0.0

    def start(self, now_s: float) -> bytes:
        """Begin the handshake; return the first frame to write."""
        self.done = False
        return self._enter('goto_config', now_s)

    def _request(self, step: str) -> bytes:
        mid = self._REQUESTS[step][0]
        payload = encode_output_configuration(self.output_configuration) \
            if step == 'set_output' else b''
        self.frames_sent += 1
        return encode_frame(mid, payload)

    def _enter(self, step: Optional[str], now_s: float) -> bytes:
        self.step = step
        if step is None:
            self.done = True
            return b''
        self._step_start = self._last_send = now_s
        return self._request(step)

    def _next(self, now_s: float) -> bytes:
        index = self.STEPS.index(self.step) + 1
        return self._enter(self.STEPS[index] if index < len(self.STEPS) else None, now_s)

    def handle(self, msg: Message, now_s: float) -> bytes:
        """
        Process one received message; return bytes to write (possibly empty).

        :raises DeviceError: the device answered a configuration request with an error
        :raises ConfigurationMismatchError: the configuration ack differs from the request
        :raises PayloadError: a malformed reply
        """
        if self.step is None:
            return b''
        if msg.mid == MID_ERROR:
            code = msg.payload[0] if msg.payload else 0
            if self.step == 'goto_config':
                return b''     # a stale complaint about something sent before this session
            if self.step == 'req_fw_rev' and code == 0x04:
                self.firmware = 'unknown'
                return self._next(now_s)
            raise DeviceError(code)
        if msg.mid != self._REQUESTS[self.step][1]:
            return b''         # queued MTData2, WakeUp, Configuration, eMTS...: skip
        if self.step == 'req_did':
            self.device_id = decode_device_id(msg.payload)
        elif self.step == 'req_fw_rev':
            self.firmware = decode_firmware_revision(msg.payload)
        elif self.step == 'set_output':
            applied: OutputConfiguration = [
                (xdi, rate) for xdi, rate in decode_output_configuration(msg.payload)]
            self.applied_configuration = applied
            if applied != self.output_configuration:
                raise ConfigurationMismatchError(
                    f'device applied output configuration {_format_config(applied)} '
                    f'instead of {_format_config(self.output_configuration)}')
        return self._next(now_s)

    def poll(self, now_s: float) -> bytes:
        """
        Return a resend when due (empty otherwise).

        :raises HandshakeError: when the current step timed out
        """
        if self.step is None:
            return b''
        if now_s - self._step_start > self.step_timeout_s:
            raise HandshakeError(f'no answer to {self.step} within {self.step_timeout_s} s')
        if now_s - self._last_send >= self.resend_s:
            self._last_send = now_s
            return self._request(self.step)
        return b''


def _format_config(config: Sequence[Tuple[int, int]]) -> str:
    return '[' + ', '.join(f'{xdi:04X}@{rate}' for xdi, rate in config) + ']'


# ---------------------------------------------------------------------------------------
# Time stamps
# ---------------------------------------------------------------------------------------
def wire_time_s(frame_bytes: int, baudrate: int) -> float:
    """Return the time ``frame_bytes`` take on an 8N1 link at ``baudrate``."""
    return frame_bytes * BITS_PER_BYTE_8N1 / float(baudrate)


class StampEstimator:
    """
    Sample time stamps from host receive times, de-jittered with SampleTimeFine.

    The raw stamp is the host time the frame's last byte arrived minus its wire time.
    Host latency only ever adds delay, so with SampleTimeFine the estimator tracks the
    smallest offset between host time and device time (a minimum filter that jumps down at
    once and creeps up by ``drift_gain`` per sample to follow clock drift). A backwards or
    implausible jump of SampleTimeFine (a device reset) or a raw stamp more than
    ``reset_s`` away restarts it.
    """

    def __init__(self, baudrate: int, use_sample_time_fine: bool = True,
                 drift_gain: float = 0.01, reset_s: float = 0.1):
        self.baudrate = int(baudrate)
        self.use_sample_time_fine = bool(use_sample_time_fine)
        self.drift_gain = float(drift_gain)
        self.reset_s = float(reset_s)
        self.resets = 0
        self._last_ticks: Optional[int] = None
        self._device_s = 0.0
        self._offset_s: Optional[float] = None

    def reset(self) -> None:
        """Forget the device clock (after a reconnect)."""
        self._last_ticks = None
        self._offset_s = None

    def stamp(self, receive_time_s: float, frame_bytes: int,
              sample_time_fine: Optional[int] = None) -> float:
        """
        Return the sample time [s, host clock] of one frame.

        :param receive_time_s: host time the frame's last byte arrived
        :param frame_bytes: the frame's size on the wire
        :param sample_time_fine: the packet's SampleTimeFine ticks, if any
        """
        raw = receive_time_s - wire_time_s(frame_bytes, self.baudrate)
        if not self.use_sample_time_fine or sample_time_fine is None:
            return raw
        ticks = int(sample_time_fine) % SAMPLE_TIME_FINE_WRAP
        if self._last_ticks is None:
            self._device_s = 0.0
        else:
            delta = (ticks - self._last_ticks) % SAMPLE_TIME_FINE_WRAP
            if delta > SAMPLE_TIME_FINE_WRAP // 2:
                self._offset_s = None       # went backwards: the device restarted
                self._device_s = 0.0
                self.resets += 1
            else:
                self._device_s += delta / SAMPLE_TIME_FINE_HZ
        self._last_ticks = ticks
        offset = raw - self._device_s
        if self._offset_s is None or abs(offset - self._offset_s) > self.reset_s:
            if self._offset_s is not None:
                self.resets += 1
            self._offset_s = offset
        elif offset < self._offset_s:
            self._offset_s = offset
        else:
            self._offset_s += self.drift_gain * (offset - self._offset_s)
        return self._device_s + self._offset_s
