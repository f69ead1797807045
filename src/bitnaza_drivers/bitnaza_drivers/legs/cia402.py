"""
CANopen (CiA 301) frames and the CiA 402 drive state machine, without ROS.

Only the few frames the leg driver needs are encoded here: NMT, SYNC, heartbeat, EMCY,
expedited SDO download, and the compact PDO layout of the legs' drives (RPDO1 = controlword
u16 + target velocity i32, TPDO1 = statusword u16 + position actual i32 + torque actual i16,
all little-endian), SDO upload (expedited and segmented, abort codes named:
:class:`SdoUpload` for one object, :class:`SdoReader` for a list, both stepped, never
waiting), and :class:`SdoConfigurator`, the non-blocking write/read-back/compare of a
drive's guard objects. :class:`DriveStateMachine`
is the non-blocking enable sequence: call
:meth:`DriveStateMachine.step` once per control cycle with the last statusword; it returns
the controlword to send and never waits.
"""
import enum
import struct
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

# -- identifiers (predefined connection set) ---------------------------------------------
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
SDO_TX_BASE = 0x580     # server -> client (response)
SDO_RX_BASE = 0x600     # client -> server (request)
HEARTBEAT_BASE = 0x700

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F

# -- objects --------------------------------------------------------------------------------
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_MODES_OF_OPERATION = 0x6060
OD_TARGET_VELOCITY = 0x60FF
OD_PRODUCER_HEARTBEAT = 0x1017
OD_CONSUMER_HEARTBEAT = 0x1016          # sub 1..n: (node << 16) | time_ms
OD_ABORT_CONNECTION_OPTION = 0x6007     # INTEGER16: what the drive does on a lost master

# 0x6007 values (CiA 402): 0 no action, 1 fault, 2 disable voltage, 3 quick stop.
ABORT_NO_ACTION = 0
ABORT_FAULT = 1
ABORT_DISABLE_VOLTAGE = 2
ABORT_QUICK_STOP = 3

SDO_ABORT_TIMEOUT = 0x05040000
SDO_ABORT_UNKNOWN_COMMAND = 0x05040001
SDO_ABORT_NO_OBJECT = 0x06020000
SDO_ABORT_VALUE_RANGE = 0x06090030
SDO_ABORT_READ_ONLY = 0x06010002

MODE_PROFILE_VELOCITY = 3
MODE_CYCLIC_SYNC_VELOCITY = 9
MODES = {'csv': MODE_CYCLIC_SYNC_VELOCITY, 'pv': MODE_PROFILE_VELOCITY}

# -- controlwords ---------------------------------------------------------------------------
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80
CW_HALT = 0x100

SW_FAULT = 1 << 3
SW_WARNING = 1 << 7
SW_INTERNAL_LIMIT = 1 << 11


class CanOpenError(ValueError):
    """A CANopen frame cannot be decoded (wrong length, identifier or content)."""


class State(enum.Enum):
    """CiA 402 drive states, decoded from the statusword."""

    NOT_READY_TO_SWITCH_ON = 'not ready to switch on'
    SWITCH_ON_DISABLED = 'switch on disabled'
    READY_TO_SWITCH_ON = 'ready to switch on'
    SWITCHED_ON = 'switched on'
    OPERATION_ENABLED = 'operation enabled'
    QUICK_STOP_ACTIVE = 'quick stop active'
    FAULT_REACTION_ACTIVE = 'fault reaction active'
    FAULT = 'fault'
    UNKNOWN = 'unknown'


_STATES = (  # (mask, value, state), checked in this order
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
)

# Statusword of each state as a drive emulator reports it (bit 4 voltage enabled, bit 5
# quick stop not active).
STATUSWORDS = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0031,
    State.SWITCHED_ON: 0x0033,
    State.OPERATION_ENABLED: 0x0037,
    State.QUICK_STOP_ACTIVE: 0x0017,
    State.FAULT_REACTION_ACTIVE: 0x001F,
    State.FAULT: 0x0018,
}


def state_of(statusword: int) -> State:
    """Return the CiA 402 state encoded in ``statusword``."""
    for mask, value, state in _STATES:
        if statusword & mask == value:
            return state
    return State.UNKNOWN


# -- frame codecs ---------------------------------------------------------------------------
Frame = Tuple[int, bytes]     # (arbitration id, data)


def _check_node(node: int) -> None:
    if not 0 <= node <= 127:
        raise CanOpenError(f'node id must be 0..127, got {node!r}')


def nmt(command: int, node: int = 0) -> Frame:
    """Return an NMT command frame (node 0 addresses every node)."""
    _check_node(node)
    return NMT_ID, bytes((command & 0xFF, node))


def sync(counter: Optional[int] = None) -> Frame:
    """Return a SYNC frame, empty or with a 1-byte counter."""
    return SYNC_ID, b'' if counter is None else bytes((counter & 0xFF,))


def heartbeat(node: int, state: int = HB_OPERATIONAL) -> Frame:
    """Return the heartbeat frame of ``node`` (a boot-up frame with ``HB_BOOTUP``)."""
    _check_node(node)
    return HEARTBEAT_BASE + node, bytes((state & 0x7F,))


def decode_heartbeat(data: bytes) -> int:
    """Return the NMT state byte of a heartbeat frame."""
    if len(data) != 1:
        raise CanOpenError(f'heartbeat needs 1 byte, got {len(data)}')
    return data[0] & 0x7F


def rpdo1(node: int, controlword: int, target_velocity: int) -> Frame:
    """Return RPDO1 (controlword u16 + target velocity i32 in drive units)."""
    _check_node(node)
    target = max(-2 ** 31, min(2 ** 31 - 1, int(target_velocity)))
    return RPDO1_BASE + node, struct.pack('<Hi', controlword & 0xFFFF, target)


def decode_rpdo1(data: bytes) -> Tuple[int, int]:
    """Return (controlword, target velocity) of an RPDO1 payload."""
    if len(data) != 6:
        raise CanOpenError(f'RPDO1 needs 6 bytes, got {len(data)}')
    return struct.unpack('<Hi', bytes(data))


def tpdo1(node: int, statusword: int, position: int, torque: int) -> Frame:
    """Return TPDO1 (statusword u16 + position actual i32 + torque actual i16)."""
    _check_node(node)
    position = max(-2 ** 31, min(2 ** 31 - 1, int(position)))
    torque = max(-2 ** 15, min(2 ** 15 - 1, int(torque)))
    return TPDO1_BASE + node, struct.pack('<Hih', statusword & 0xFFFF, position, torque)


def decode_tpdo1(data: bytes) -> Tuple[int, int, int]:
    """Return (statusword, position actual, torque actual) of a TPDO1 payload."""
    if len(data) != 8:
        raise CanOpenError(f'TPDO1 needs 8 bytes, got {len(data)}')
    return struct.unpack('<Hih', bytes(data))


EMCY_TEXT = {
    0x0000: 'error reset / no error',
    0x1000: 'generic error',
    0x2310: 'continuous over-current',
    0x3210: 'DC link over-voltage',
    0x3220: 'DC link under-voltage',
    0x4310: 'drive over-temperature',
    0x5000: 'device hardware',
    0x6000: 'device software',
    0x7300: 'sensor',
    0x8110: 'CAN overrun',
    0x8120: 'CAN error passive',
    0x8130: 'life guard / heartbeat error',
    0x8140: 'recovered from bus off',
    0x8250: 'RPDO timeout',
    0x8611: 'following error',
    0xFF00: 'device specific',
}


@dataclass(frozen=True)
class Emcy:
    """A decoded emergency message."""

    code: int
    register: int
    vendor: bytes

    @property
    def is_reset(self) -> bool:
        """Return True for the 'error reset / no error' EMCY (code 0)."""
        return self.code == 0

    @property
    def text(self) -> str:
        """Return a readable description of the error code."""
        name = EMCY_TEXT.get(self.code) or EMCY_TEXT.get(self.code & 0xFF00) or 'unknown'
        return f'EMCY 0x{self.code:04X} {name} (register 0x{self.register:02X})'


def emcy(node: int, code: int, register: int = 0x01, vendor: bytes = b'') -> Frame:
    """Return an EMCY frame."""
    _check_node(node)
    if node == 0:
        raise CanOpenError('EMCY needs a node id 1..127')
    vendor = bytes(vendor)[:5].ljust(5, b'\0')
    return EMCY_BASE + node, struct.pack('<HB', code & 0xFFFF, register & 0xFF) + vendor


def decode_emcy(data: bytes) -> Emcy:
    """Decode an EMCY payload (8 bytes)."""
    if len(data) != 8:
        raise CanOpenError(f'EMCY needs 8 bytes, got {len(data)}')
    code, register = struct.unpack_from('<HB', bytes(data))
    return Emcy(code, register, bytes(data[3:8]))


def sdo_download(node: int, index: int, subindex: int, value: int, size: int) -> Frame:
    """Return an expedited SDO download request writing ``size`` (1, 2, 4) bytes."""
    _check_node(node)
    if size not in (1, 2, 4):
        raise CanOpenError(f'expedited SDO size must be 1, 2 or 4, got {size}')
    command = 0x23 | ((4 - size) << 2)
    payload = int(value).to_bytes(size, 'little', signed=value < 0).ljust(4, b'\0')
    return SDO_RX_BASE + node, struct.pack('<BHB', command, index, subindex) + payload


def decode_sdo_request(data: bytes) -> Tuple[int, int, int, Optional[int]]:
    """Return (command, index, subindex, value or None) of an SDO request."""
    if len(data) != 8:
        raise CanOpenError(f'SDO needs 8 bytes, got {len(data)}')
    command, index, subindex = struct.unpack_from('<BHB', bytes(data))
    value = None
    if command & 0xE3 == 0x23:
        size = 4 - ((command >> 2) & 0x3)
        value = int.from_bytes(bytes(data[4:4 + size]), 'little')
    return command, index, subindex, value


def sdo_download_response(node: int, index: int, subindex: int) -> Frame:
    """Return the server's acknowledgement of an SDO download."""
    _check_node(node)
    return SDO_TX_BASE + node, struct.pack('<BHB', 0x60, index, subindex) + b'\0' * 4


def sdo_abort(node: int, index: int, subindex: int, code: int) -> Frame:
    """Return an SDO abort transfer frame."""
    _check_node(node)
    return SDO_TX_BASE + node, struct.pack('<BHBI', 0x80, index, subindex, code)


def decode_sdo_response(data: bytes) -> Tuple[bool, int, int, int]:
    """Return (acknowledged, index, subindex, abort code or 0) of an SDO download response."""
    if len(data) != 8:
        raise CanOpenError(f'SDO needs 8 bytes, got {len(data)}')
    command, index, subindex, code = struct.unpack('<BHBI', bytes(data))
    if command == 0x80:
        return False, index, subindex, code
    return command == 0x60, index, subindex, 0


def sdo_upload(node: int, index: int, subindex: int) -> Frame:
    """Return an SDO upload (read) initiate request."""
    _check_node(node)
    return SDO_RX_BASE + node, struct.pack('<BHB', 0x40, index, subindex) + b'\0' * 4


def sdo_upload_response(node: int, index: int, subindex: int, value: int,
                        size: int) -> Frame:
    """Return the server's expedited upload response carrying ``size`` (1, 2, 4) bytes."""
    _check_node(node)
    if size not in (1, 2, 4):
        raise CanOpenError(f'expedited SDO size must be 1, 2 or 4, got {size}')
    command = 0x43 | ((4 - size) << 2)
    payload = (int(value) & ((1 << (8 * size)) - 1)).to_bytes(size, 'little').ljust(4, b'\0')
    return SDO_TX_BASE + node, struct.pack('<BHB', command, index, subindex) + payload


@dataclass(frozen=True)
class SdoReply:
    """
    One decoded SDO server reply.

    :param kind: 'download' (write acknowledged), 'upload' (read, ``value`` set), 'abort'
        (``code`` set) or 'other' (a segmented or unknown reply)
    """

    kind: str
    index: int
    subindex: int
    value: Optional[int] = None
    size: Optional[int] = None
    code: int = 0


def decode_sdo_reply(data: bytes) -> SdoReply:
    """Decode any SDO server reply (download ack, expedited upload, abort)."""
    if len(data) != 8:
        raise CanOpenError(f'SDO needs 8 bytes, got {len(data)}')
    command, index, subindex = struct.unpack_from('<BHB', bytes(data))
    if command == 0x80:
        return SdoReply('abort', index, subindex, code=struct.unpack_from('<I', data, 4)[0])
    if command == 0x60:
        return SdoReply('download', index, subindex)
    if command & 0xE3 == 0x43:
        size = 4 - ((command >> 2) & 0x3)
        return SdoReply('upload', index, subindex,
                        int.from_bytes(bytes(data[4:4 + size]), 'little'), size)
    if command & 0xE3 == 0x42:     # expedited, size not indicated: 4 bytes
        return SdoReply('upload', index, subindex,
                        int.from_bytes(bytes(data[4:8]), 'little'), 4)
    return SdoReply('other', index, subindex)


SDO_ABORT_TOGGLE = 0x05030000
SDO_ABORT_OUT_OF_MEMORY = 0x05040005
SDO_ABORT_UNSUPPORTED_ACCESS = 0x06010000
SDO_ABORT_WRITE_ONLY = 0x06010001
SDO_ABORT_TYPE_MISMATCH = 0x06070010
SDO_ABORT_NO_SUBINDEX = 0x06090011
SDO_ABORT_GENERAL = 0x08000000
SDO_ABORT_DEVICE_STATE = 0x08000022

# CiA 301 abort codes (the ones drives send in practice).
SDO_ABORT_TEXT = {
    SDO_ABORT_TOGGLE: 'toggle bit not alternated',
    SDO_ABORT_TIMEOUT: 'SDO protocol timed out',
    SDO_ABORT_UNKNOWN_COMMAND: 'command specifier not valid',
    SDO_ABORT_OUT_OF_MEMORY: 'out of memory',
    SDO_ABORT_UNSUPPORTED_ACCESS: 'unsupported access to an object',
    SDO_ABORT_WRITE_ONLY: 'attempt to read a write only object',
    SDO_ABORT_READ_ONLY: 'attempt to write a read only object',
    SDO_ABORT_NO_OBJECT: 'object does not exist',
    0x06040041: 'object cannot be mapped to the PDO',
    0x06040042: 'PDO length exceeded',
    0x06040043: 'general parameter incompatibility',
    0x06040047: 'general internal incompatibility',
    0x06060000: 'access failed due to a hardware error',
    SDO_ABORT_TYPE_MISMATCH: 'data type does not match',
    0x06070012: 'data type does not match, length too high',
    0x06070013: 'data type does not match, length too low',
    SDO_ABORT_NO_SUBINDEX: 'sub-index does not exist',
    SDO_ABORT_VALUE_RANGE: 'value range of parameter exceeded',
    0x06090031: 'value of parameter written too high',
    0x06090032: 'value of parameter written too low',
    0x06090036: 'maximum value is less than minimum value',
    SDO_ABORT_GENERAL: 'general error',
    0x08000020: 'data cannot be transferred or stored',
    0x08000021: 'data cannot be transferred or stored because of local control',
    SDO_ABORT_DEVICE_STATE: 'data cannot be transferred in the present device state',
    0x08000023: 'object dictionary not present',
}


def sdo_abort_text(code: int) -> str:
    """Return e.g. 'SDO abort 0x06020000 object does not exist' (any code, never raises)."""
    return f'SDO abort 0x{int(code) & 0xFFFFFFFF:08X} {SDO_ABORT_TEXT.get(code, "unknown code")}'


# -- SDO upload (read), expedited and segmented ---------------------------------------------
OD_DEVICE_TYPE = 0x1000
OD_ERROR_REGISTER = 0x1001
OD_DEVICE_NAME = 0x1008
OD_HARDWARE_VERSION = 0x1009
OD_SOFTWARE_VERSION = 0x100A
OD_IDENTITY = 0x1018        # sub 1 vendor id, 2 product code, 3 revision, 4 serial number
IDENTITY_FIELDS = ('vendor', 'product', 'revision', 'serial')

# Error register 0x1001 bits (CiA 301).
ERROR_REGISTER_BITS = ('generic', 'current', 'voltage', 'temperature', 'communication',
                       'device profile', 'reserved', 'manufacturer')


def error_register_text(value: int) -> str:
    """Return the set bits of error register 0x1001 by name ('no error' for 0)."""
    names = [n for i, n in enumerate(ERROR_REGISTER_BITS) if value & (1 << i)]
    return ', '.join(names) if names else 'no error'


def sdo_upload_segment_request(node: int, toggle: int) -> Frame:
    """Return a client's upload segment request (toggle 0 or 1)."""
    _check_node(node)
    return SDO_RX_BASE + node, bytes((0x60 | ((toggle & 1) << 4),)) + b'\0' * 7


def sdo_upload_initiate_segmented(node: int, index: int, subindex: int, size: int) -> Frame:
    """Return the server's initiate response of a segmented upload of ``size`` bytes."""
    _check_node(node)
    return SDO_TX_BASE + node, struct.pack('<BHBI', 0x41, index, subindex, size)


def sdo_upload_segment(node: int, toggle: int, data: bytes, last: bool) -> Frame:
    """Return the server's upload segment carrying 1..7 bytes of ``data``."""
    _check_node(node)
    data = bytes(data)
    if not 0 < len(data) <= 7:
        raise CanOpenError(f'an SDO segment carries 1..7 bytes, got {len(data)}')
    command = ((toggle & 1) << 4) | ((7 - len(data)) << 1) | (1 if last else 0)
    return SDO_TX_BASE + node, bytes((command,)) + data.ljust(7, b'\0')


def decode_sdo_upload_segment(data: bytes) -> Tuple[int, bytes, bool]:
    """
    Return (toggle, data bytes, last) of a server's upload segment.

    :raises CanOpenError: not 8 bytes, or not an upload segment (command bits 7-5 set)
    """
    if len(data) != 8:
        raise CanOpenError(f'SDO needs 8 bytes, got {len(data)}')
    command = data[0]
    if command & 0xE0:
        raise CanOpenError(f'not an upload segment (command 0x{command:02X})')
    count = 7 - ((command >> 1) & 0x7)
    return (command >> 4) & 1, bytes(data[1:1 + count]), bool(command & 1)


class UploadState(enum.Enum):
    """Where one SDO upload stands."""

    IDLE = 'idle'
    WAITING = 'waiting'
    DONE = 'done'
    FAILED = 'failed'


class SdoUpload:
    """
    Read one object by SDO upload, expedited or segmented, one frame per call, never waiting.

    :meth:`start` returns the initiate request; feed every SDO reply of the node to
    :meth:`on_reply`, which returns the next segment request (or None); call :meth:`poll`
    now and then: it fails the transfer after ``timeout_s`` without an answer. When
    :attr:`state` is DONE, :attr:`data` holds the bytes; FAILED sets :attr:`error` (an
    abort names its code, see :func:`sdo_abort_text`) and :attr:`abort_code`.
    """

    def __init__(self, node: int, index: int, subindex: int = 0, timeout_s: float = 0.2,
                 max_size: int = 4096) -> None:
        """Create the transfer of object ``index:subindex`` of ``node`` (idle)."""
        _check_node(node)
        self.node = node
        self.index = int(index)
        self.subindex = int(subindex)
        self.timeout_s = float(timeout_s)
        self.max_size = int(max_size)
        self.state = UploadState.IDLE
        self.data = b''
        self.error: Optional[str] = None
        self.abort_code = 0
        self._buffer = bytearray()
        self._size: Optional[int] = None
        self._toggle = 0
        self._sent_s: Optional[float] = None

    @property
    def label(self) -> str:
        """Return e.g. '0x1018:1'."""
        return f'0x{self.index:04X}:{self.subindex}'

    def value(self, signed: bool = False) -> Optional[int]:
        """Return the data as a little-endian integer (None unless DONE)."""
        if self.state != UploadState.DONE:
            return None
        return int.from_bytes(self.data, 'little', signed=signed)

    def text(self) -> Optional[str]:
        """Return the data as a visible string, trailing NULs removed (None unless DONE)."""
        if self.state != UploadState.DONE:
            return None
        return self.data.rstrip(b'\0').decode('latin-1')

    def start(self, now_s: float) -> Frame:
        """Begin (or restart) the transfer; return the initiate request to send."""
        self.state = UploadState.WAITING
        self.data, self.error, self.abort_code = b'', None, 0
        self._buffer = bytearray()
        self._size = None
        self._toggle = 0
        self._sent_s = now_s
        return sdo_upload(self.node, self.index, self.subindex)

    def _fail(self, reason: str, code: int = 0) -> None:
        self.state = UploadState.FAILED
        self.error = f'{self.label}: {reason}'
        self.abort_code = code

    def poll(self, now_s: float) -> None:
        """Fail the transfer when the server has been silent longer than the timeout."""
        if self.state == UploadState.WAITING and self._sent_s is not None \
                and now_s - self._sent_s > self.timeout_s:
            self._fail(f'no SDO answer within {self.timeout_s} s')

    def on_reply(self, data: bytes, now_s: float) -> Optional[Frame]:
        """
        Handle one SDO reply of the node; return the next request to send, if any.

        Replies that belong to another transfer (another object's initiate or abort) are
        ignored; a malformed segment or a wrong toggle bit fails the transfer.
        """
        if self.state != UploadState.WAITING or len(data) != 8:
            return None
        command = data[0]
        if self._size is None and not self._buffer:      # waiting for the initiate answer
            index, subindex = struct.unpack_from('<HB', bytes(data), 1)
            if (index, subindex) != (self.index, self.subindex):
                return None
            if command == 0x80:
                code = struct.unpack_from('<I', bytes(data), 4)[0]
                self._fail(f'read refused ({sdo_abort_text(code)})', code)
                return None
            if command & 0xE2 == 0x42:                   # expedited
                size = 4 - ((command >> 2) & 0x3) if command & 0x01 else 4
                self.data = bytes(data[4:4 + size])
                self.state = UploadState.DONE
                return None
            if command & 0xE2 == 0x40:                   # segmented
                # -1: the server did not indicate the size (s bit clear).
                announced = struct.unpack_from('<I', bytes(data), 4)[0] if command & 1 else -1
                if announced > self.max_size:
                    self._fail(f'object of {announced} bytes exceeds {self.max_size}')
                    return None
                self._size = announced
                self._sent_s = now_s
                return sdo_upload_segment_request(self.node, self._toggle)
            return None
        if command == 0x80:
            code = struct.unpack_from('<I', bytes(data), 4)[0]
            self._fail(f'read aborted ({sdo_abort_text(code)})', code)
            return None
        try:
            toggle, chunk, last = decode_sdo_upload_segment(data)
        except CanOpenError as exc:
            self._fail(str(exc))
            return None
        if toggle != self._toggle:
            self._fail('toggle bit not alternated')
            return None
        self._buffer += chunk
        if len(self._buffer) > self.max_size:
            self._fail(f'object longer than {self.max_size} bytes')
            return None
        if last:
            if self._size is not None and self._size >= 0 and len(self._buffer) != self._size:
                self._fail(f'received {len(self._buffer)} bytes, announced {self._size}')
                return None
            self.data = bytes(self._buffer)
            self.state = UploadState.DONE
            return None
        self._toggle ^= 1
        self._sent_s = now_s
        return sdo_upload_segment_request(self.node, self._toggle)


class SdoReader:
    """
    Read a list of objects of one node, one upload outstanding at a time, never waiting.

    Call :meth:`step` once per cycle (it returns the request to send, or None) and hand
    every SDO reply of the node to :meth:`on_reply`. :attr:`results` maps each finished
    object to its :class:`SdoUpload` (DONE or FAILED); :attr:`done` is True when every
    object has been tried.
    """

    def __init__(self, node: int, objects: Sequence[Tuple[int, int]], timeout_s: float = 0.2,
                 retries: int = 1) -> None:
        """Create the reader of ``objects`` [(index, subindex), ...] of ``node``."""
        _check_node(node)
        self.node = node
        self.objects = tuple((int(i), int(s)) for i, s in objects)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.results: Dict[Tuple[int, int], SdoUpload] = {}
        self._position = 0
        self._current: Optional[SdoUpload] = None
        self._tries = 0

    @property
    def done(self) -> bool:
        """Return True when every object was read or failed."""
        return self._position >= len(self.objects)

    def step(self, now_s: float) -> Optional[Frame]:
        """Return the request to send this cycle (a new transfer or a retry), if any."""
        if self.done:
            return None
        if self._current is None:
            index, subindex = self.objects[self._position]
            self._current = SdoUpload(self.node, index, subindex, self.timeout_s)
            self._tries = 1
            return self._current.start(now_s)
        self._current.poll(now_s)
        if self._current.state == UploadState.FAILED and not self._current.abort_code \
                and self._tries <= self.retries:
            self._tries += 1
            return self._current.start(now_s)
        if self._current.state in (UploadState.DONE, UploadState.FAILED):
            self._finish()
            return self.step(now_s)
        return None

    def _finish(self) -> None:
        upload = self._current
        if upload is not None:
            self.results[(upload.index, upload.subindex)] = upload
        self._current = None
        self._position += 1

    def on_reply(self, data: bytes, now_s: float) -> Optional[Frame]:
        """Handle one SDO reply of the node; return a segment request to send, if any."""
        if self._current is None:
            return None
        frame = self._current.on_reply(data, now_s)
        if self._current.state == UploadState.DONE or (
                self._current.state == UploadState.FAILED and self._current.abort_code):
            self._finish()
        return frame


@dataclass(frozen=True)
class SdoWrite:
    """One object the master writes to a drive, then reads back and compares."""

    index: int
    subindex: int
    size: int
    value: int
    name: str = ''

    def __post_init__(self) -> None:
        """Reject writes that cannot be expedited."""
        if not 0 <= self.index <= 0xFFFF or not 0 <= self.subindex <= 0xFF:
            raise CanOpenError(f'SDO object 0x{self.index:X}:{self.subindex} out of range')
        if self.size not in (1, 2, 4):
            raise CanOpenError(f'expedited SDO size must be 1, 2 or 4, got {self.size}')
        bits = 8 * self.size
        if not -(1 << (bits - 1)) <= self.value < (1 << bits):
            raise CanOpenError(f'value {self.value} does not fit in {self.size} bytes')

    @property
    def label(self) -> str:
        """Return e.g. '0x1016:1 (heartbeat consumer)'."""
        text = f'0x{self.index:04X}:{self.subindex}'
        return f'{text} ({self.name})' if self.name else text

    def matches(self, value: int) -> bool:
        """Return True if a read-back ``value`` equals the written one (two's complement)."""
        mask = (1 << (8 * self.size)) - 1
        return (int(value) & mask) == (self.value & mask)


def parse_sdo_write(text: str) -> SdoWrite:
    """
    Parse an extra SDO write ``'index,subindex,size,value'``.

    Each field is an integer (``0x`` hex allowed), e.g. ``'0x2010,0,2,100'``.

    :raises CanOpenError: malformed text or a value that does not fit
    """
    parts = [p.strip() for p in str(text).split(',')]
    if len(parts) != 4:
        raise CanOpenError(f'SDO write {text!r} needs index,subindex,size,value')
    try:
        index, subindex, size, value = (int(p, 0) for p in parts)
    except ValueError as exc:
        raise CanOpenError(f'SDO write {text!r}: {exc}') from exc
    return SdoWrite(index, subindex, size, value, 'extra')


class SdoConfigurator:
    """
    Write a list of objects to one drive by expedited SDO, read each back, compare; never wait.

    Call :meth:`step` once per control cycle: it returns the SDO request to send (or None)
    and handles time-outs and retries; feed every SDO reply of the drive to
    :meth:`on_reply`. One transfer is outstanding at a time. :attr:`done` becomes True when
    every object was written and read back equal; :attr:`error` is set (and the
    configuration stops) when the drive aborts a transfer, reads back another value, or
    stays silent ``retries + 1`` times.
    """

    def __init__(self, node: int, writes: Sequence[SdoWrite], timeout_s: float = 0.1,
                 retries: int = 3) -> None:
        """Create the configurator of drive ``node`` (idle until :meth:`restart`)."""
        _check_node(node)
        self.node = node
        self.writes = tuple(writes)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.done = False
        self.error: Optional[str] = None
        self.active = False
        self.attempts = 0          # transfers sent in all
        self.timeouts = 0
        self.silent_since_s: Optional[float] = None   # set when it failed by silence
        self._index = 0
        self._phase = 'write'      # 'write' or 'read'
        self._sent_s: Optional[float] = None
        self._tries = 0
        self._waiting = False

    def restart(self) -> None:
        """Start (again) from the first object, e.g. at start-up or after a reboot."""
        self.done = not self.writes
        self.error = None
        self.silent_since_s = None
        self.active = bool(self.writes)
        self._index = 0
        self._phase = 'write'
        self._sent_s = None
        self._tries = 0
        self._waiting = False

    @property
    def status(self) -> str:
        """Return 'configured', 'configuring ...', 'not configured' or the error."""
        if self.error:
            return self.error
        if self.done:
            return 'configured'
        if self.active:
            return f'configuring {self.writes[self._index].label} ({self._phase})'
        return 'not configured'

    def _request(self) -> Frame:
        w = self.writes[self._index]
        if self._phase == 'write':
            return sdo_download(self.node, w.index, w.subindex, w.value, w.size)
        return sdo_upload(self.node, w.index, w.subindex)

    def step(self, now_s: float) -> Optional[Frame]:
        """Return the SDO request to send this cycle, if any."""
        if not self.active or self.done or self.error:
            return None
        if self._waiting:
            if self._sent_s is not None and now_s - self._sent_s <= self.timeout_s:
                return None
            self.timeouts += 1
            if self._tries > self.retries:
                w = self.writes[self._index]
                self.error = (f'{w.label}: no SDO answer ({self._phase}) after '
                              f'{self._tries} tries of {self.timeout_s} s')
                self.silent_since_s = now_s
                self.active = False
                return None
        self._waiting = True
        self._sent_s = now_s
        self._tries += 1
        self.attempts += 1
        return self._request()

    def on_reply(self, data: bytes) -> None:
        """Handle one SDO reply of this drive (others' objects are ignored)."""
        if not self.active or not self._waiting:
            return
        try:
            reply = decode_sdo_reply(data)
        except CanOpenError:
            return
        w = self.writes[self._index]
        if (reply.index, reply.subindex) != (w.index, w.subindex):
            return
        verb = 'write' if self._phase == 'write' else 'read'
        if reply.kind == 'abort':
            self.error = f'{w.label}: {verb} refused ({sdo_abort_text(reply.code)})'
            self.active = False
        elif self._phase == 'write' and reply.kind == 'download':
            self._phase, self._waiting, self._tries = 'read', False, 0
        elif self._phase == 'read' and reply.kind == 'upload':
            if reply.value is None or not w.matches(reply.value):
                self.error = f'{w.label}: read back {reply.value} instead of {w.value}'
                self.active = False
                return
            self._index += 1
            self._phase, self._waiting, self._tries = 'write', False, 0
            if self._index >= len(self.writes):
                self.done, self.active = True, False


# -- the non-blocking drive state machine ---------------------------------------------------
class Goal(enum.Enum):
    """What the master wants from one drive."""

    OFF = 'off'                 # stay (or go) to switched on / switch on disabled
    ENABLE = 'enable'
    QUICK_STOP = 'quick stop'
    FAULT_RESET = 'fault reset'


class DriveStateMachine:
    """
    Step a CiA 402 drive towards a goal, one controlword per cycle, never waiting.

    Enable: set the mode of operation by SDO (once per enable), then 0x06 -> wait 0x21,
    0x07 -> wait 0x23, 0x0F -> wait 0x27; a drive in fault is reset with a 0 -> 1 edge of
    bit 7 first. A step that makes no progress for ``timeout_s`` sets :attr:`error`.
    """

    def __init__(self, node: int, mode: int = MODE_CYCLIC_SYNC_VELOCITY,
                 timeout_s: float = 1.0) -> None:
        """
        Create the state machine of drive ``node``.

        :param mode: value written to 0x6060 before enabling (9 CSV, 3 PV)
        :param timeout_s: time without progress before :attr:`error` is set
        """
        _check_node(node)
        self.node = node
        self.mode = mode
        self.timeout_s = timeout_s
        self.goal = Goal.OFF
        self.state = State.UNKNOWN
        self.statusword: Optional[int] = None
        self.error: Optional[str] = None
        self.mode_confirmed = False
        self._sdo_sent_s: Optional[float] = None
        self._last_cw = CW_DISABLE_VOLTAGE
        self._progress_s: Optional[float] = None
        self._progress_state: Optional[State] = None

    def set_goal(self, goal: Goal, now_s: float) -> None:
        """Change the goal (a new ENABLE re-writes the mode of operation)."""
        if goal != self.goal:
            self.error = None
            self._progress_s = now_s
            if goal == Goal.ENABLE:
                self.mode_confirmed = False
                self._sdo_sent_s = None
        self.goal = goal

    @property
    def operation_enabled(self) -> bool:
        """Return True when the drive reports operation enabled and the goal is ENABLE."""
        return self.goal == Goal.ENABLE and self.state == State.OPERATION_ENABLED

    def on_sdo_response(self, data: bytes) -> None:
        """Handle an SDO response of this drive (the mode write acknowledgement)."""
        try:
            ok, index, _, code = decode_sdo_response(data)
        except CanOpenError:
            return
        if index != OD_MODES_OF_OPERATION or (not ok and code == 0):
            return      # another object's reply, or an upload reply (read-back)
        if ok:
            self.mode_confirmed = True
        else:
            self.error = f'mode of operation refused (SDO abort 0x{code:08X})'

    def step(self, statusword: Optional[int], now_s: float) -> Tuple[int, Optional[Frame]]:
        """
        Advance one cycle.

        :param statusword: the last statusword received (None if none yet)
        :returns: (controlword to send, an SDO request frame to send or None)
        """
        if statusword is not None:
            self.statusword = statusword
            self.state = state_of(statusword)
        if self.state != self._progress_state:
            self._progress_state = self.state
            self._progress_s = now_s
        sdo = None
        state = self.state
        cw = CW_DISABLE_VOLTAGE
        if self.goal == Goal.QUICK_STOP:
            cw = CW_QUICK_STOP
        elif self.goal == Goal.OFF:
            if state in (State.OPERATION_ENABLED, State.SWITCHED_ON):
                cw = CW_SWITCH_ON
            elif state == State.READY_TO_SWITCH_ON:
                cw = CW_SHUTDOWN
        elif self.goal == Goal.FAULT_RESET or (self.goal == Goal.ENABLE and state in (
                State.FAULT, State.FAULT_REACTION_ACTIVE)):
            if state == State.FAULT:
                # The reset is the 0 -> 1 edge of bit 7: alternate low and high.
                cw = CW_DISABLE_VOLTAGE if self._last_cw & CW_FAULT_RESET else CW_FAULT_RESET
            elif self.goal == Goal.FAULT_RESET and state != State.FAULT_REACTION_ACTIVE:
                self.goal = Goal.OFF
        elif self.goal == Goal.ENABLE:
            if not self.mode_confirmed:
                if self._sdo_sent_s is None or now_s - self._sdo_sent_s > 0.1:
                    sdo = sdo_download(self.node, OD_MODES_OF_OPERATION, 0, self.mode, 1)
                    self._sdo_sent_s = now_s
                if state in (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
                             State.SWITCHED_ON, State.OPERATION_ENABLED):
                    cw = CW_SHUTDOWN
            elif state == State.SWITCH_ON_DISABLED:
                cw = CW_SHUTDOWN
            elif state == State.READY_TO_SWITCH_ON:
                cw = CW_SWITCH_ON
            elif state in (State.SWITCHED_ON, State.OPERATION_ENABLED):
                cw = CW_ENABLE_OPERATION
        done = (self.goal == Goal.OFF or self.operation_enabled
                or (self.goal == Goal.QUICK_STOP
                    and state in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)))
        if done:
            self._progress_s = now_s
        elif self._progress_s is not None and now_s - self._progress_s > self.timeout_s \
                and self.error is None:
            self.error = f'{self.goal.value}: no progress for {self.timeout_s} s in state ' \
                         f'{state.value}'
        self._last_cw = cw
        return cw, sdo
