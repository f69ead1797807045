"""
CANopen (CiA 301) frames and the CiA 402 drive state machine, without ROS.

Only the few frames the leg driver needs are encoded here: NMT, SYNC, heartbeat, EMCY,
expedited SDO download, and the compact PDO layout of the legs' drives (RPDO1 = controlword
u16 + target velocity i32, TPDO1 = statusword u16 + position actual i32 + torque actual i16,
all little-endian). :class:`DriveStateMachine` is the non-blocking enable sequence: call
:meth:`DriveStateMachine.step` once per control cycle with the last statusword; it returns
the controlword to send and never waits.
"""
import enum
import struct
from dataclasses import dataclass
from typing import Optional, Tuple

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
    """Return (acknowledged, index, subindex, abort code or 0) of an SDO response."""
    if len(data) != 8:
        raise CanOpenError(f'SDO needs 8 bytes, got {len(data)}')
    command, index, subindex, code = struct.unpack('<BHBI', bytes(data))
    if command == 0x80:
        return False, index, subindex, code
    return command == 0x60, index, subindex, 0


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
        if index != OD_MODES_OF_OPERATION:
            return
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
