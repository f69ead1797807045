"""
MTData2, ROS-free: the measurement packet's items, their four precisions and three frames.

Data identifiers (XDI), the reals in float32, FP12.20, FP16.32 and float64, the decoder
(:func:`decode_mtdata2`, orientation in the frame the device used and converted to ENU for
REP-145 by :meth:`MtData2.orientation_enu`), the encoder the emulator and the tests use, and
the output configuration (which items at which rate, its size on the wire and the link load
it makes). Errors are :class:`~bitnaza_drivers.imu.xbus_framing.PayloadError`.

The Xsens frame conversions (:func:`to_enu`, :func:`from_enu`) live here and not in
:mod:`bitnaza_msgs_py.geometry`: they are keyed by the XDI frame bits, i.e. protocol; the
rotation arithmetic they use is geometry's.
"""
import math
import struct
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from bitnaza_drivers.imu.xbus_framing import (BITS_PER_BYTE_8N1, EXTENDED_LENGTH,
                                              EXTENDED_OVERHEAD, PayloadError,
                                              STANDARD_OVERHEAD)
from bitnaza_msgs_py.geometry import (matrix_to_quaternion, normalised, quaternion_conjugate,
                                      quaternion_multiply, Quaternion, rpy_to_quaternion)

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

# SampleTimeFine counts 10 kHz ticks and wraps once a day.
SAMPLE_TIME_FINE_HZ = 10_000
SAMPLE_TIME_FINE_WRAP = 864_000_000
DEVICE_RATE_HZ = 400

# Rotation from each local frame to ENU, as a quaternion (w, x, y, z): q_enu = Q * q_local.
_SQRT_HALF = math.sqrt(0.5)
_LOCAL_TO_ENU: Dict[int, Tuple[float, float, float, float]] = {
    FRAME_ENU: (1.0, 0.0, 0.0, 0.0),
    FRAME_NED: (0.0, _SQRT_HALF, _SQRT_HALF, 0.0),    # x=N->y, y=E->x, z=D->-z
    FRAME_NWU: (_SQRT_HALF, 0.0, 0.0, _SQRT_HALF),    # Rz(+90 deg)
}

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


def to_enu(q_local: Sequence[float], frame: int) -> Quaternion:
    """Return the orientation relative to ENU of one given relative to XDI ``frame``."""
    return quaternion_multiply(_LOCAL_TO_ENU[frame], q_local)


def from_enu(q_enu: Sequence[float], frame: int) -> Quaternion:
    """Return the orientation relative to XDI ``frame`` of one given relative to ENU."""
    return quaternion_multiply(quaternion_conjugate(_LOCAL_TO_ENU[frame]), q_enu)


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
        try:
            if self.quaternion is not None:
                q = normalised(self.quaternion)
            elif self.rotation_matrix is not None:
                if not all(math.isfinite(v) for row in self.rotation_matrix for v in row):
                    raise PayloadError('non-finite rotation matrix')
                q = matrix_to_quaternion(self.rotation_matrix)
            elif self.euler_deg is not None:
                if not all(math.isfinite(v) for v in self.euler_deg):
                    raise PayloadError('non-finite Euler angles')
                q = rpy_to_quaternion(*self.euler_deg, degrees=True)
            else:
                return None
            return normalised(to_enu(q, self.orientation_frame))
        except ValueError as exc:       # geometry's degenerate rotation: a bad payload
            raise PayloadError(str(exc)) from exc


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
