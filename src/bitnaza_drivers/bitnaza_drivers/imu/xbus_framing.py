"""
Xbus framing, ROS-free: ``FA FF MID LEN DATA CS`` with both length forms, and its errors.

The message ids (a request's reply or ack is MID + 1), the checksum, the encoder and decoder
of one frame, and :class:`XbusParser`, an incremental parser that survives split reads,
garbage, ``FA`` inside payloads and corrupt frames (it drops one byte and rescans). Every
error of the Xbus modules derives from :class:`XbusError`; nothing here logs, sleeps or
touches a port.
"""
import struct
from dataclasses import dataclass
from typing import Dict, List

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

BITS_PER_BYTE_8N1 = 10          # start bit, 8 data bits, stop bit


class XbusError(Exception):
    """Base of every error the Xbus modules raise."""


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


def error_name(code: int) -> str:
    """Return the name of a device error code (MID 0x42 payload)."""
    return ERROR_NAMES.get(int(code), f'unknown error 0x{int(code):02X}')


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
