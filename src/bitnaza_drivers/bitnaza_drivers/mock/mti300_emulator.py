"""
An Xsens MTi-300 emulator on a pseudo-terminal (ROS-free).

The emulator owns a pty pair and publishes the slave behind a stable symlink (``link_path``)
that the driver opens; an unplug closes the pty, a replug creates a new one behind the same
symlink, exactly what a USB-serial adapter does to ``/dev/serial/by-id/...``. It answers the
configuration messages like the device (acks, DeviceID 0x0370xxxx, firmware revision, the
output-configuration echo, error 0x04 for unknown messages, Config/Measurement state) and
streams MTData2 at the configured rate from an orientation source::

    emu = Mti300Emulator('/tmp/mti300', state=ImuState(roll_rad=0.1))
    emu.start()                       # a thread of its own
    emu.set_state(roll_rad=0.2)       # or Mti300Emulator(source=callable)
    emu.unplug(); emu.replug()
    emu.stop()
"""
import argparse
import math
import os
import select
import shutil
import signal
import sys
import tempfile
import threading
import time
import tty
from dataclasses import dataclass, replace
from typing import Callable, List, Optional, Sequence, Tuple, Union

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.imu import xbus_framing as framing
from bitnaza_msgs_py.geometry import quaternion_to_matrix, quaternion_to_rpy, rpy_to_quaternion

GRAVITY_M_PER_S2 = 9.80665


@dataclass(frozen=True)
class ImuState:
    """What the emulated sensor measures (ENU orientation, sensor-frame rates, specific force)."""

    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    rate_of_turn_rad_per_s: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    acceleration_m_per_s2: Tuple[float, float, float] = (0.0, 0.0, GRAVITY_M_PER_S2)
    status_word: int = mtdata2.STATUS_SELFTEST_OK | mtdata2.STATUS_ORIENTATION_VALID


StateSource = Callable[[], Union[ImuState, Sequence]]


def _as_state(value) -> ImuState:
    if isinstance(value, ImuState):
        return value
    roll, pitch, yaw, rates, accel, status = value
    return ImuState(float(roll), float(pitch), float(yaw), tuple(rates), tuple(accel),
                    int(status))


# Power-up output configuration (what the device has stored): 100 Hz, Float32, ENU.
DEFAULT_CONFIGURATION = mtdata2.driver_output_configuration(100)


class Mti300Emulator:
    """
    MTi-300 device emulator behind a pty symlink.

    :param link_path: symlink the driver opens (default: a fresh path in a temp dir)
    :param source: callable returning an :class:`ImuState` or a tuple (roll, pitch, yaw
        [rad, ENU], rates [rad/s], acceleration [m/s^2], status word); None uses the
        settable state
    :param state: the initial settable state
    :param precision: force this precision on every real item (None: as configured)
    :param frame: force this orientation frame (None: as configured)
    :param device_id: DeviceID answer (0x0370xxxx is an MTi-300)
    :param firmware: firmware revision (major, minor, revision)
    :param start_in_measurement: stream after power-up/replug like a device with a stored
        configuration (True), or wait in Config
    :param configuration: the stored output configuration
    """

    def __init__(self, link_path: Optional[str] = None, source: Optional[StateSource] = None,
                 state: ImuState = ImuState(), precision: Optional[int] = None,
                 frame: Optional[int] = None, device_id: int = 0x03701234,
                 firmware: Tuple[int, int, int] = (1, 8, 2),
                 start_in_measurement: bool = True,
                 configuration: Sequence[Tuple[int, int]] = DEFAULT_CONFIGURATION):
        self._tmpdir: Optional[str] = None
        if link_path is None:
            self._tmpdir = tempfile.mkdtemp(prefix='mti300_')
            link_path = os.path.join(self._tmpdir, 'ttyMTi300')
        self.link_path = link_path
        self.source = source
        self.precision = precision
        self.frame = frame
        self.device_id = int(device_id)
        self.firmware = tuple(firmware)
        self.start_in_measurement = bool(start_in_measurement)
        self.configuration = [tuple(c) for c in configuration]
        self.measuring = False
        self.plugged = False
        self.packet_counter = 0
        self.frames_sent = 0
        self.bytes_dropped = 0
        self.received: List[int] = []          # MIDs received, for tests
        # Fault: answer every SetOutputConfiguration with this device error code (None: no).
        self.refuse_output_configuration: Optional[int] = None
        self._state = state
        self._lock = threading.RLock()
        self._master: Optional[int] = None
        self._slave: Optional[int] = None
        self._parser = framing.XbusParser()
        self._thread: Optional[threading.Thread] = None
        self._running = False
        self._next_sample = 0.0
        self._t0 = time.monotonic()
        self._garbage = bytearray()
        self._corrupt = 0
        self._skip = 0

    # -- state -----------------------------------------------------------------------------
    def set_state(self, state: Optional[ImuState] = None, **fields) -> None:
        """Replace the settable state, or change some of its fields by keyword."""
        with self._lock:
            self._state = replace(state or self._state, **fields)

    @property
    def state(self) -> ImuState:
        """Return the settable state."""
        return self._state

    @property
    def rate_hz(self) -> int:
        """Return the streaming rate of the current output configuration."""
        rates = [r for _, r in self.configuration if r != mtdata2.RATE_EVERY_PACKET]
        return max(rates) if rates else mtdata2.DEVICE_RATE_HZ

    # -- faults ----------------------------------------------------------------------------
    def inject_garbage(self, data: Union[bytes, int]) -> None:
        """Send ``data`` (or that many pseudo-random bytes) before the next frame."""
        if isinstance(data, int):
            data = bytes((i * 37 + 11) & 0xFF for i in range(data))
        with self._lock:
            self._garbage += data

    def corrupt_checksums(self, count: int = 1) -> None:
        """Send the next ``count`` MTData2 frames with a wrong checksum."""
        with self._lock:
            self._corrupt += int(count)

    def skip_packets(self, count: int = 1) -> None:
        """Make a gap of ``count`` in the packet counter."""
        with self._lock:
            self._skip += int(count)

    def unplug(self) -> None:
        """Close the pty (the driver sees a hang-up); the symlink is removed."""
        with self._lock:
            self._close_pty()

    def replug(self) -> None:
        """Create a new pty behind the same symlink, power up (WakeUp, then stream)."""
        with self._lock:
            if not self.plugged:
                self._open_pty()

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> 'Mti300Emulator':
        """Plug in and start the emulator thread; return self."""
        with self._lock:
            if not self.plugged:
                self._open_pty()
        self._running = True
        self._thread = threading.Thread(target=self._run, name='mti300_emulator', daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread, unplug (the symlink is removed) and remove an own temp dir."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            self._close_pty()
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)     # recreated by a restart

    def __enter__(self) -> 'Mti300Emulator':
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _open_pty(self) -> None:
        if self._tmpdir is not None:
            os.makedirs(self._tmpdir, exist_ok=True)
        master, slave = os.openpty()
        tty.setraw(slave)               # no echo or line discipline before a driver opens it
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.link_path + '.new'
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link_path)
        self.plugged = True
        self._parser.reset()
        self.measuring = self.start_in_measurement
        self._next_sample = time.monotonic()
        self._write(framing.encode_frame(framing.MID_WAKEUP))

    def _close_pty(self) -> None:
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self.plugged = False
        self.measuring = False

    # -- the device ------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        try:
            written = os.write(self._master, data)
        except (BlockingIOError, OSError):
            written = 0                  # nobody reads: the bytes are lost on the wire
        self.bytes_dropped += len(data) - written

    def _run(self) -> None:
        while self._running:
            with self._lock:
                master = self._master
            if master is None:
                time.sleep(0.01)
                continue
            now = time.monotonic()
            timeout = max(0.0, min(0.02, self._next_sample - now)) if self.measuring else 0.02
            try:
                ready, _, _ = select.select([master], [], [], timeout)
            except (OSError, ValueError):
                continue                 # unplugged under our feet
            with self._lock:
                if self._master != master:
                    continue
                if ready:
                    try:
                        data = os.read(master, 4096)
                    except (BlockingIOError, OSError):
                        data = b''
                    for msg in self._parser.feed(data):
                        self._handle(msg)
                now = time.monotonic()
                if self.measuring and now >= self._next_sample:
                    # SampleTimeFine follows the device's own schedule, not our jitter.
                    self._send_sample(self._next_sample)
                    period = 1.0 / self.rate_hz
                    self._next_sample += period
                    if self._next_sample < now - 0.1:
                        self._next_sample = now + period    # fell far behind: skip ahead

    def _reply(self, mid: int, payload: bytes = b'') -> None:
        self._write(framing.encode_frame(mid, payload))

    def _handle(self, msg: framing.Message) -> None:
        self.received.append(msg.mid)
        mid = msg.mid
        if mid == framing.MID_GOTO_CONFIG:
            self.measuring = False
            self._reply(framing.MID_GOTO_CONFIG_ACK)
        elif mid == framing.MID_GOTO_MEASUREMENT:
            self._reply(framing.MID_GOTO_MEASUREMENT_ACK)
            self.measuring = True
            self._next_sample = time.monotonic()
        elif mid == framing.MID_REQ_DID:
            self._reply(framing.MID_DEVICE_ID, self.device_id.to_bytes(4, 'big'))
        elif mid == framing.MID_WAKEUP_ACK:
            self.measuring = False
        elif mid == framing.MID_RESET:
            self._reply(framing.MID_RESET_ACK)
            self.measuring = self.start_in_measurement
            self._reply(framing.MID_WAKEUP)
        elif self.measuring:
            self._reply(framing.MID_ERROR, b'\x04')     # config messages need Config state
        elif mid == framing.MID_REQ_FW_REV:
            self._reply(framing.MID_FIRMWARE_REV, bytes(self.firmware))
        elif mid == framing.MID_REQ_PRODUCT_CODE:
            self._reply(framing.MID_PRODUCT_CODE, b'MTi-300-2A8G4')
        elif mid == framing.MID_REQ_BAUDRATE and not msg.payload:
            self._reply(framing.MID_REQ_BAUDRATE_ACK, b'\x02')
        elif mid == framing.MID_SET_OUTPUT_CONFIGURATION:
            self._set_output(msg.payload)
        else:
            self._reply(framing.MID_ERROR, b'\x04')

    def _set_output(self, payload: bytes) -> None:
        if self.refuse_output_configuration is not None:
            self._reply(framing.MID_ERROR, bytes([self.refuse_output_configuration]))
            return
        try:
            config = mtdata2.decode_output_configuration(payload)
        except framing.PayloadError:
            self._reply(framing.MID_ERROR, b'\x21')
            return
        if not payload:            # a request: echo the current configuration
            self._reply(framing.MID_OUTPUT_CONFIGURATION,
                        mtdata2.encode_output_configuration(self.configuration))
            return
        for _, rate in config:
            if rate != mtdata2.RATE_EVERY_PACKET and mtdata2.rate_error(rate):
                self._reply(framing.MID_ERROR, b'\x35')
                return
        self.configuration = [tuple(c) for c in config]
        self._reply(framing.MID_OUTPUT_CONFIGURATION, payload)

    def _sample(self) -> ImuState:
        if self.source is None:
            return self._state
        try:
            return _as_state(self.source())
        except Exception:          # a broken source must not kill the device thread
            return replace(self._state, status_word=0)

    def _send_sample(self, now: float) -> None:
        if self._skip:
            self.packet_counter = (self.packet_counter + self._skip) & 0xFFFF
            self._skip = 0
        self.packet_counter = (self.packet_counter + 1) & 0xFFFF
        payload = self._encode(self._sample(), now)
        frame = bytearray(framing.encode_frame(framing.MID_MTDATA2, payload))
        if self._corrupt:
            self._corrupt -= 1
            frame[-1] ^= 0x5A
        if self._garbage:
            frame[0:0] = self._garbage
            self._garbage = bytearray()
        self._write(bytes(frame))
        self.frames_sent += 1

    def _encode(self, s: ImuState, now: float) -> bytes:
        items = bytearray()
        q_enu = rpy_to_quaternion(s.roll_rad, s.pitch_rad, s.yaw_rad)
        ticks = int(round((now - self._t0) * mtdata2.SAMPLE_TIME_FINE_HZ))
        for xdi, _ in self.configuration:
            kind = xdi & mtdata2.XDI_TYPE_MASK
            precision = xdi & mtdata2.XDI_PRECISION_MASK if self.precision is None \
                else self.precision
            frame = xdi & mtdata2.XDI_FRAME_MASK if self.frame is None else self.frame
            if frame not in (mtdata2.FRAME_ENU, mtdata2.FRAME_NED, mtdata2.FRAME_NWU):
                frame = mtdata2.FRAME_ENU
            q = mtdata2.from_enu(q_enu, frame)
            args = dict(precision=precision, frame=frame)
            try:
                if kind == mtdata2.XDI_PACKET_COUNTER:
                    args['packet_counter'] = self.packet_counter
                elif kind == mtdata2.XDI_SAMPLE_TIME_FINE:
                    args['sample_time_fine'] = ticks
                elif kind == mtdata2.XDI_QUATERNION:
                    args['quaternion'] = q
                elif kind == mtdata2.XDI_ROTATION_MATRIX:
                    args['rotation_matrix'] = quaternion_to_matrix(q)
                elif kind == mtdata2.XDI_EULER_ANGLES:
                    args['euler_deg'] = quaternion_to_rpy(*q, degrees=True)
                elif kind == mtdata2.XDI_ACCELERATION:
                    args['acceleration_m_per_s2'] = s.acceleration_m_per_s2
                elif kind == mtdata2.XDI_RATE_OF_TURN:
                    args['rate_of_turn_rad_per_s'] = s.rate_of_turn_rad_per_s
                elif kind == mtdata2.XDI_STATUS_WORD:
                    args['status_word'] = s.status_word
                elif kind == mtdata2.XDI_TEMPERATURE:
                    args['temperature_c'] = 25.0
                else:
                    continue
                items += mtdata2.encode_mtdata2(**args)
            except framing.PayloadError:
                continue            # a value the precision cannot hold: item left out
        return bytes(items)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


def main(args=None) -> int:
    """
    Run the emulator as a process; print the pty symlink path.

    SIGINT, SIGTERM, SIGHUP and SIGQUIT all end it the same clean way: the thread stops,
    the pty closes, the symlink is removed, exit code 0.
    """
    parser = argparse.ArgumentParser(description='Xsens MTi-300 emulator on a pty.')
    parser.add_argument('--link', default='/tmp/ttyMTi300', help='symlink path to create')
    parser.add_argument('--roll-deg', type=float, default=0.0)
    parser.add_argument('--pitch-deg', type=float, default=0.0)
    parser.add_argument('--yaw-deg', type=float, default=0.0)
    parser.add_argument('--sway-deg', type=float, default=0.0,
                        help='amplitude of a 0.2 Hz roll/pitch sway added to the pose')
    parser.add_argument('--precision', choices=sorted(mtdata2.PRECISION_NAMES), default=None,
                        help='force a precision (default: as configured by the driver)')
    parser.add_argument('--frame', choices=sorted(mtdata2.FRAME_NAMES), default=None,
                        help='force an orientation frame (default: as configured)')
    parser.add_argument('--rate-hz', type=int, default=100, help='stored output rate')
    parser.add_argument('--invalid', action='store_true', help='status bit 1 cleared')
    opts = parser.parse_args(args)
    if mtdata2.rate_error(opts.rate_hz):
        parser.error(mtdata2.rate_error(opts.rate_hz))
    t0 = time.monotonic()
    status = mtdata2.STATUS_SELFTEST_OK | (0 if opts.invalid else mtdata2.STATUS_ORIENTATION_VALID)

    def source() -> ImuState:
        w = 2 * math.pi * 0.2
        t = time.monotonic() - t0
        sway = math.radians(opts.sway_deg)
        return ImuState(math.radians(opts.roll_deg) + sway * math.sin(w * t),
                        math.radians(opts.pitch_deg) + sway * math.cos(w * t),
                        math.radians(opts.yaw_deg),
                        (sway * w * math.cos(w * t), -sway * w * math.sin(w * t), 0.0),
                        (0.0, 0.0, GRAVITY_M_PER_S2), status)

    emulator = Mti300Emulator(
        opts.link, source=source,
        precision=None if opts.precision is None else mtdata2.PRECISION_NAMES[opts.precision],
        frame=None if opts.frame is None else mtdata2.FRAME_NAMES[opts.frame],
        configuration=mtdata2.driver_output_configuration(opts.rate_hz))
    stop = threading.Event()
    previous = {}

    def on_signal(signum, frame) -> None:
        stop.set()
    for signum in STOP_SIGNALS:
        previous[signum] = signal.signal(signum, on_signal)
    try:
        emulator.start()
        print(emulator.link_path, flush=True)
        while not stop.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        emulator.stop()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return 0


if __name__ == '__main__':
    sys.exit(main())
