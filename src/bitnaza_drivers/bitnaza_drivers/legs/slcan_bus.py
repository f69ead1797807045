r"""
A buffered slcan (Lawicel, CANable) bus for the driver side of a USB-CAN serial adapter.

python-can 4.6's ``interface='slcan'`` reads the serial port one byte per call (about 84 us
of CPU per frame) and raises on the first malformed line; behind a busy host it falls behind,
bytes are lost, the parser raises and the driver takes the bus down (docs/latency.md).
:class:`SlcanBus` reads everything the port holds in one system call, splits the lines on
``\r``, and parses them against the slcan grammar:

* a line that does not parse (bad hex, wrong length, an id out of range, an unknown command,
  a line cut by lost bytes, binary garbage) is dropped and counted in :attr:`SlcanBus.stats`;
  the frames after it still parse (a cut line is resynchronised on the next frame's letter);
* only the port itself failing (a read error, a hang-up, the device gone) raises
  :class:`can.CanOperationError`, which is what takes the bus down.

It writes each frame with one non-blocking write and no ``tcdrain`` (python-can's ``flush``
after every frame costs about 120 us per frame); a write the port accepts only in part keeps
the rest and completes it before the next line, so a line is never cut on the wire.

Classic CAN only (``t``, ``T``, ``r``, ``R``); the adapter's timestamp mode (``Z1``) must be
off, as it is after power-up. POSIX serial ports (a tty, a pty) only.
"""
import binascii
import collections
import os
import re
import select
import threading
import time
from dataclasses import dataclass
from typing import Any, Deque, Dict, Optional, Tuple

import can

try:
    import serial
except ImportError:     # pragma: no cover - pyserial is an exec_depend of the package
    serial = None

#: slcan ``S`` command per bit rate (as python-can's slcan and the Lawicel protocol).
BITRATE_CODES = {10_000: b'S0', 20_000: b'S1', 50_000: b'S2', 100_000: b'S3',
                 125_000: b'S4', 250_000: b'S5', 500_000: b'S6', 750_000: b'S7',
                 1_000_000: b'S8', 83_300: b'S9'}

#: A line without a terminator longer than this is garbage (the longest valid line,
#: ``T`` + 8 id digits + DLC + 16 data digits, has 26 characters).
MAX_LINE = 64

_OK = b'\r'
_BELL = b'\x07'
# Every frame letter; none of them is a hex digit, so a line cut by lost bytes and run into
# the next one is split again at the next frame's letter.
_START = re.compile(rb'[tTrRzZ]')
_FRAME = re.compile(rb'([tr])([0-9A-Fa-f]{3})([0-8])([0-9A-Fa-f]*)'
                    rb'|([TR])([0-9A-Fa-f]{8})([0-8])([0-9A-Fa-f]*)')


@dataclass
class SlcanStats:
    """What the receive and send paths counted (read from any thread; written by one)."""

    frames_received: int = 0
    acks: int = 0
    ok_replies: int = 0
    error_replies: int = 0
    lines_dropped: int = 0
    bytes_dropped: int = 0
    frames_sent: int = 0
    partial_writes: int = 0
    last_dropped: str = ''


class SlcanBus(can.BusABC):
    """python-can bus over an slcan serial adapter: one read per call, corrupt lines dropped."""

    def __init__(self, channel: str, bitrate: Optional[int] = None, tty_baudrate: int = 115200,
                 listen_only: bool = False, rtscts: bool = False, **kwargs: Any) -> None:
        """
        Open the serial port, set the bit rate and open the CAN channel.

        :param channel: the serial port (``/dev/ttyACM0``), optionally ``port@baudrate``
        :param bitrate: CAN bit rate (one of :data:`BITRATE_CODES`); None keeps the adapter's
        :param tty_baudrate: the serial port's baud rate (ignored by USB CDC adapters)
        :param listen_only: open with ``L`` (no acknowledgements, no sends) instead of ``O``
        :raises ValueError: an unknown bit rate or an empty channel
        :raises can.CanInitializationError: the port cannot be opened or configured
        """
        if serial is None:
            raise can.CanInterfaceNotImplementedError('pyserial is not installed')
        if not channel:
            raise ValueError('slcan: a serial port is needed')
        if bitrate is not None and bitrate not in BITRATE_CODES:
            raise ValueError(f'slcan: bit rate {bitrate} not one of {sorted(BITRATE_CODES)}')
        kwargs.pop('sleep_after_open', None)     # python-can's option; nothing to wait for
        port_name = str(channel)
        if '@' in port_name:
            port_name, baud = port_name.split('@', 1)
            tty_baudrate = int(baud)
        self.stats = SlcanStats()
        self._rx: Deque[can.Message] = collections.deque()
        self._buffer = bytearray()
        self._tx_rest = b''
        self._tx_lock = threading.Lock()
        self._closed = False
        self._listen_only = listen_only
        try:
            self._port = serial.Serial(port_name, baudrate=tty_baudrate, rtscts=rtscts,
                                       timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise can.CanInitializationError(f'slcan: cannot open {port_name}: {exc}') from exc
        self._fd = self._port.fileno()
        os.set_blocking(self._fd, False)
        self.channel_info = f'slcan {port_name}'
        try:
            # Empty lines first: they end whatever half command the adapter holds.
            setup = b'\r\r\rC\r'
            if bitrate is not None:
                setup += BITRATE_CODES[bitrate] + b'\r'
            setup += b'L\r' if listen_only else b'O\r'
            self._write_all(setup, 0.5)
        except can.CanOperationError as exc:
            self._port.close()
            raise can.CanInitializationError(f'slcan: cannot configure {port_name}: '
                                             f'{exc}') from exc
        super().__init__(channel=port_name, **kwargs)

    # -- receive -------------------------------------------------------------------------
    def _recv_internal(self, timeout: Optional[float]) -> Tuple[Optional[can.Message], bool]:
        rx = self._rx
        if rx:
            return rx.popleft(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([self._fd], [], [], remaining)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f'slcan port failed: {exc}') from exc
            if ready:
                try:
                    data = os.read(self._fd, 4096)
                except BlockingIOError:
                    data = None
                except OSError as exc:
                    raise can.CanOperationError(f'slcan port failed: {exc}') from exc
                if data == b'':
                    raise can.CanOperationError('slcan port closed (hang-up)')
                if data:
                    self.feed(data, time.time())
                    if rx:
                        return rx.popleft(), False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def feed(self, data: bytes, timestamp: float) -> int:
        """
        Parse received bytes; complete frames are queued for :meth:`recv`.

        :param data: bytes as read from the port (any split: a line may span two calls)
        :param timestamp: the frames' timestamp (``time.time()`` of the read)
        :returns: the number of frames queued
        """
        buf = self._buffer
        buf += data
        if _BELL in data:
            # The adapter's error reply ends a line as the OK reply does.
            buf[:] = buf.replace(_BELL, _BELL + _OK)
        end = buf.rfind(_OK)
        if end < 0:
            if len(buf) > MAX_LINE:
                self._drop(bytes(buf))
                buf.clear()
            return 0
        lines = bytes(buf[:end]).split(_OK)
        del buf[:end + 1]
        if len(buf) > MAX_LINE:
            self._drop(bytes(buf))
            buf.clear()
        count = 0
        for line in lines:
            if self._line(line, timestamp):
                count += 1
        return count

    def _line(self, line: bytes, timestamp: float) -> bool:
        if not line:
            self.stats.ok_replies += 1
            return False
        if line[-1:] == _BELL:
            self.stats.error_replies += 1
            if len(line) > 1:
                self._drop(line[:-1])
            return False
        start = 0
        for letter in _START.finditer(line):
            start = letter.start()
        if start > 0:
            self._drop(line[:start])
            line = line[start:]
        if line in (b'z', b'Z'):
            self.stats.acks += 1
            return False
        match = _FRAME.fullmatch(line)
        if match is None:
            self._drop(line)
            return False
        if match.group(1) is not None:
            kind, ident, dlc, hexdata = match.group(1, 2, 3, 4)
            extended = False
        else:
            kind, ident, dlc, hexdata = match.group(5, 6, 7, 8)
            extended = True
        arbitration_id = int(ident, 16)
        length = int(dlc)
        remote = kind in (b'r', b'R')
        if arbitration_id > (0x1FFFFFFF if extended else 0x7FF) or \
                len(hexdata) != (0 if remote else 2 * length):
            self._drop(line)
            return False
        self._rx.append(can.Message(
            arbitration_id=arbitration_id, is_extended_id=extended, is_remote_frame=remote,
            dlc=length, data=None if remote else binascii.unhexlify(hexdata),
            timestamp=timestamp, channel=self.channel_info))
        self.stats.frames_received += 1
        return True

    def _drop(self, raw: bytes) -> None:
        self.stats.lines_dropped += 1
        self.stats.bytes_dropped += len(raw)
        self.stats.last_dropped = repr(raw[:MAX_LINE])

    # -- send ----------------------------------------------------------------------------
    @staticmethod
    def encode(msg: can.Message) -> bytes:
        r"""Return the slcan line of a classic CAN frame, ``\r`` included."""
        if msg.is_fd:
            raise ValueError('slcan: CAN FD frames are not supported')
        if msg.is_extended_id:
            head = b'R%08X%d' if msg.is_remote_frame else b'T%08X%d'
        else:
            head = b'r%03X%d' if msg.is_remote_frame else b't%03X%d'
        line = head % (msg.arbitration_id, msg.dlc)
        if not msg.is_remote_frame:
            line += binascii.hexlify(bytes(msg.data)).upper()
        return line + _OK

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        """
        Write one frame; a line the port took only in part is completed before the next.

        :param timeout: seconds to wait for room in the port (None: wait as long as it takes)
        :raises can.CanOperationError: no room within ``timeout`` (the frame is not sent) or
            the port failed
        """
        if self._listen_only:
            raise can.CanOperationError('slcan: opened listen-only')
        self._write_all(self.encode(msg), timeout)
        self.stats.frames_sent += 1

    def _write_all(self, line: bytes, timeout: Optional[float]) -> None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._tx_lock:
            if self._tx_rest:
                self._tx_rest = self._write_some(self._tx_rest, deadline)
                if self._tx_rest:
                    raise can.CanOperationError('slcan port full: frame not sent')
            rest = self._write_some(line, deadline)
            if rest == line:
                raise can.CanOperationError('slcan port full: frame not sent')
            if rest:
                # Started: the rest goes out before any other line, so no line is ever cut.
                self.stats.partial_writes += 1
                self._tx_rest = rest

    def _write_some(self, data: bytes, deadline: Optional[float]) -> bytes:
        view = memoryview(data)
        while view:
            try:
                written = os.write(self._fd, view)
            except BlockingIOError:
                written = 0
            except OSError as exc:
                raise can.CanOperationError(f'slcan port failed: {exc}') from exc
            view = view[written:]
            if not view:
                break
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0.0:
                break
            try:
                select.select([], [self._fd], [], remaining)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f'slcan port failed: {exc}') from exc
        return bytes(view)

    # -- the rest of a python-can bus ----------------------------------------------------
    def fileno(self) -> int:
        """Return the serial port's file descriptor (for :class:`can.Notifier`)."""
        return self._fd

    def shutdown(self) -> None:
        """Close the CAN channel (``C``) and the serial port."""
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        try:
            with self._tx_lock:
                self._write_some(b'C\r', time.monotonic() + 0.05)
        except can.CanOperationError:
            pass
        try:
            self._port.close()
        except (serial.SerialException, OSError):
            pass


def diagnostic_counts(bus: Optional[can.BusABC]) -> Dict[str, object]:
    """Return an slcan bus's drop and error counters for ``/diagnostics`` ({} for others)."""
    if not isinstance(bus, SlcanBus):
        return {}
    st = bus.stats
    return {'slcan_lines_dropped': st.lines_dropped, 'slcan_bytes_dropped': st.bytes_dropped,
            'slcan_error_replies': st.error_replies, 'slcan_partial_writes': st.partial_writes,
            'slcan_last_dropped': st.last_dropped}
