"""
slcan over a pseudo-terminal: the adapter end of a USB-CAN link, for tests and the emulators.

python-can's ``interface='slcan'`` opens the other end (``SlcanPtyBus().slave_name``), so the
real CAN driver runs unchanged against :class:`~bitnaza_drivers.mock.can_emulator.LegCanEmulator`
as it would against a CANable/Lawicel adapter.
"""
import os
import select
import threading
import time
import tty
from typing import List, Optional, Tuple

import can

#: Bytes kept for a pty that took a write only in part; beyond it whole lines are dropped.
MAX_PENDING = 4096


class SlcanPtyBus(can.BusABC):
    r"""
    The adapter end of an slcan link over a pty: the other end uses ``interface='slcan'``.

    Answers ``t...`` frames with ``z\r`` and commands (``O``, ``C``, ``S8``, ...) with
    ``\r``, as a CANable/Lawicel adapter does.
    """

    def __init__(self, channel: Optional[str] = None, **kwargs) -> None:
        """Open a new pty; :attr:`slave_name` is the path to give python-can's slcan."""
        self._master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        # Never block on a full pty (a dead or stalled reader on the other end): the frame
        # is dropped, as on a bus nobody acknowledges, and the emulator keeps running.
        os.set_blocking(self._master_fd, False)
        self.slave_name = os.ttyname(self._slave_fd)
        self._buffer = bytearray()
        # The part of the output the pty has not taken yet: whole lines after the rest of
        # one a short write cut; written before anything else, so no line is ever cut.
        self._out = bytearray()
        self.lines_dropped = 0
        self._pending: List[can.Message] = []
        self.channel_info = f'slcan pty {self.slave_name}'
        self._lock = threading.Lock()
        self._closed = False
        super().__init__(channel=self.slave_name, **kwargs)

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        """Write one frame as an slcan line."""
        line = f't{msg.arbitration_id:03X}{len(msg.data)}{bytes(msg.data).hex().upper()}\r'
        self._write(line.encode())

    def write_raw(self, data: bytes) -> None:
        """
        Write raw bytes to the driver's end (fault injection: corrupt or cut lines, garbage).

        :raises can.CanOperationError: the pty is full (nothing written) or closed
        """
        self._write(bytes(data))

    def _write(self, data: bytes) -> None:
        with self._lock:
            self._flush_locked()
            if self._out:
                if len(self._out) + len(data) > MAX_PENDING:
                    # Dropped whole, never started: the stream stays made of whole lines.
                    self.lines_dropped += 1
                    raise can.CanOperationError('pty full: frame dropped')
                self._out += data
                return
            try:
                written = os.write(self._master_fd, data)
            except BlockingIOError as exc:
                self.lines_dropped += 1
                raise can.CanOperationError('pty full: frame dropped') from exc
            except OSError as exc:
                raise can.CanOperationError(f'pty write failed: {exc}') from exc
            if written < len(data):
                self._out += data[written:]

    def _flush_locked(self) -> None:
        while self._out:
            try:
                written = os.write(self._master_fd, self._out)
            except BlockingIOError:
                return
            except OSError as exc:
                raise can.CanOperationError(f'pty write failed: {exc}') from exc
            del self._out[:written]

    @property
    def pending_bytes(self) -> int:
        """Return how many bytes wait for room in the pty (the rest of a short write)."""
        return len(self._out)

    def _recv_internal(self, timeout: Optional[float]) -> Tuple[Optional[can.Message], bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._pending:
                return self._pending.pop(0), False
            msg = self._parse()
            if msg is not None:
                return msg, False
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            # Room in the pty wakes this loop too: the rest of a short write goes out even
            # while nothing is received.
            try:
                ready, writable, _ = select.select(
                    [self._master_fd], [self._master_fd] if self._out else [], [], remaining)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f'pty closed: {exc}') from exc
            if writable:
                with self._lock:
                    self._flush_locked()
            if not ready:
                if deadline is not None and time.monotonic() >= deadline:
                    return None, False
                continue
            try:
                self._buffer += os.read(self._master_fd, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise can.CanOperationError(f'pty read failed: {exc}') from exc

    def _parse(self) -> Optional[can.Message]:
        while True:
            end = self._buffer.find(b'\r')
            if end < 0:
                return None
            line = bytes(self._buffer[:end]).decode('ascii', 'replace')
            del self._buffer[:end + 1]
            if line.startswith('t') and len(line) >= 5:
                try:
                    dlc = int(line[4])
                    msg = can.Message(arbitration_id=int(line[1:4], 16),
                                      data=bytes.fromhex(line[5:5 + 2 * dlc]),
                                      is_extended_id=False, timestamp=time.time())
                except ValueError:
                    self._write(b'\x07')
                    continue
                self._write(b'z\r')
                return msg
            self._write(b'\r')

    def shutdown(self) -> None:
        """Close both ends of the pty."""
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        for fd in (self._master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass
