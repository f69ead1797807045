"""
The hardware check of the first day: does every device answer, and is what it says plausible.

No ROS import. :func:`check_can` opens the configured CAN buses itself (python-can), listens
for the drives' heartbeats, reads each drive's identity 0x1018:1-4, error register 0x1001 and
device name 0x1008 by SDO upload (:class:`~bitnaza_drivers.legs.cia402.SdoReader`, one
transfer per drive at a time), then starts the nodes (NMT start: PDOs only, no controlword is
ever sent, so no drive leaves *switch on disabled*) and sends SYNC at the control rate for
``listen_s``: the drives answer with TPDO1 (statusword, rod position) and the force sensors
with their DBC frame, from which the rate, the mean, the noise rms and the stuck-value check
come. At the end the nodes found pre-operational are put back there. :func:`check_imu`
opens the MTi-300's serial port, enters Config, asks for the device id, product code,
firmware and the stored output configuration (nothing is written to the device), returns to
Measurement and times the MTData2 stream and its filter status bit.

Both need the devices to themselves: stop ``leg_can_driver`` and ``mti300_driver`` first.
:class:`HardwareReport` prints one table and one line per missing or implausible device;
:attr:`HardwareReport.ok` is the exit status.
"""
import collections
import enum
import math
import re
import statistics
import subprocess
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Deque, Dict, List, Optional, Sequence, Tuple

import can

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.imu import xbus_framing as xbus
from bitnaza_drivers.imu.xbus_handshake import decode_device_id, decode_firmware_revision
from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.force_sensor import default_dbc_path, ForceSensorBank
from bitnaza_drivers.legs.slcan_bus import SlcanBus
from bitnaza_msgs_py import robot
from bitnaza_msgs_py.contract import LEG_NUMBERS

# What each drive is asked by SDO upload: identity, error register, device name.
DRIVE_OBJECTS: Tuple[Tuple[int, int], ...] = tuple(
    (cia402.OD_IDENTITY, sub) for sub in range(1, 5)) + (
    (cia402.OD_ERROR_REGISTER, 0), (cia402.OD_DEVICE_NAME, 0))

NMT_NAMES = {cia402.HB_BOOTUP: 'boot-up', cia402.HB_STOPPED: 'stopped',
             cia402.HB_OPERATIONAL: 'operational',
             cia402.HB_PRE_OPERATIONAL: 'pre-operational'}


class HardwareCheckError(ValueError):
    """The check's settings are inconsistent (legs missing, on two buses, bad values)."""


class Verdict(enum.Enum):
    """The outcome of one device's check."""

    OK = 'ok'
    MISSING = 'MISSING'
    IMPLAUSIBLE = 'IMPLAUSIBLE'
    SKIPPED = 'skipped'


# -- settings -------------------------------------------------------------------------------
@dataclass(frozen=True)
class BusSettings:
    """One CAN bus: python-can interface, channel, bit rate and the legs wired to it."""

    interface: str
    channel: str
    bitrate: int
    legs: Tuple[int, ...]


@dataclass(frozen=True)
class CanCheckConfig:
    """
    Settings of the CAN part (the keys of ``leg_can_driver.yaml``).

    :param buses: the buses and their legs
    :param dbc_path: force frame layout ('' = the package's legs.dbc)
    :param cycle_rate_hz: SYNC rate, the rate the force sensors must answer at
    :param counts_per_metre: drive position units per metre
    :param sensor_node_base: leg i's force sensor is CANopen node sensor_node_base + i
    :param force_range_n: the load cells' rated range [N]
    :param stuck_noise_n: a force whose rms over the window is at most this is stuck [N]
    :param stroke_m: the rods' stroke [m]: a position outside is implausible
    :param listen_s: how long the sensors are sampled (noise rms over this window) [s]
    :param prelisten_s: time to hear heartbeats before the nodes are started [s]
    :param sdo_timeout_s: time to wait for one SDO answer [s]
    :param min_rate_ratio: a sensor answering fewer than this share of the SYNCs is too slow
    :param drain_s: frames still arriving this long after the last SYNC are counted [s]
    """

    buses: Tuple[BusSettings, ...]
    dbc_path: str = ''
    cycle_rate_hz: float = 250.0
    counts_per_metre: float = 1_000_000.0
    sensor_node_base: int = 0x10
    force_range_n: Tuple[float, float] = robot.FORCE_SENSOR_RANGE_N
    stuck_noise_n: float = 0.005
    stroke_m: Tuple[float, float] = robot.STROKE_M
    listen_s: float = 1.0
    prelisten_s: float = 0.3
    sdo_timeout_s: float = 0.1
    min_rate_ratio: float = 0.8
    drain_s: float = 0.25

    def __post_init__(self) -> None:
        """Reject legs missing or wired twice, and non-positive rates and times."""
        legs = [leg for bus in self.buses for leg in bus.legs]
        if len(legs) != len(set(legs)):
            raise HardwareCheckError(f'a leg is on two buses: {legs}')
        unknown = sorted(set(legs) - set(LEG_NUMBERS))
        if unknown:
            raise HardwareCheckError(f'unknown legs {unknown} (the robot has {LEG_NUMBERS})')
        for name in ('cycle_rate_hz', 'counts_per_metre', 'listen_s', 'sdo_timeout_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise HardwareCheckError(f'{name} must be > 0, got {value!r}')

    @property
    def legs(self) -> Tuple[int, ...]:
        """Return every leg on any bus, sorted."""
        return tuple(sorted(leg for bus in self.buses for leg in bus.legs))


@dataclass(frozen=True)
class ImuCheckConfig:
    """
    Settings of the IMU part (the keys of ``mti300_driver.yaml``).

    :param port: serial device of the MTi-300
    :param baudrate: its baud rate
    :param listen_s: how long the MTData2 stream is timed [s]
    :param answer_timeout_s: time for the device to answer one request [s]
    :param rate_tolerance: the measured rate may differ this much (relative) from the
        stored output configuration's
    """

    port: str
    baudrate: int = 115200
    listen_s: float = 1.0
    answer_timeout_s: float = 1.0
    rate_tolerance: float = 0.2


# -- results --------------------------------------------------------------------------------
@dataclass
class BusResult:
    """One bus: up or not, bit rate, bus state and error frames where the interface says."""

    settings: BusSettings
    up: bool = False
    state: str = 'unknown'
    error_frames: int = 0
    frames: int = 0
    link: Optional['LinkInfo'] = None
    sent: int = 0
    send_errors: int = 0
    last_send_error: str = ''
    syncs: int = 0
    problems: List[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        """Return e.g. 'socketcan:can0'."""
        return f'{self.settings.interface}:{self.settings.channel}'


@dataclass
class DriveResult:
    """One CiA 402 drive as heard and read."""

    leg: int
    bus: str
    heard: bool = False
    nmt_state: Optional[int] = None
    identity: Dict[str, int] = field(default_factory=dict)
    error_register: Optional[int] = None
    device_name: Optional[str] = None
    statusword: Optional[int] = None
    position_m: Optional[float] = None
    tpdos: int = 0
    sdo_errors: List[str] = field(default_factory=list)
    problems: List[str] = field(default_factory=list)

    @property
    def node(self) -> int:
        """Return the drive's CANopen node id (= its leg number)."""
        return self.leg

    @property
    def state_text(self) -> str:
        """Return the decoded statusword, e.g. 'switch on disabled (0x0040)'."""
        if self.statusword is None:
            return '-'
        text = cia402.state_of(self.statusword).value
        flags = [name for bit, name in ((cia402.SW_WARNING, 'warning'),
                                        (cia402.SW_INTERNAL_LIMIT, 'internal limit'))
                 if self.statusword & bit]
        return f'{text}{", " + ", ".join(flags) if flags else ""} (0x{self.statusword:04X})'


@dataclass
class SensorResult:
    """One force sensor over the listening window."""

    leg: int
    bus: str
    frames: int = 0
    syncs: int = 0
    invalid_frames: int = 0
    valid_samples: int = 0
    rate_hz: float = 0.0
    mean_n: float = math.nan
    rms_noise_n: float = math.nan
    min_n: float = math.nan
    max_n: float = math.nan
    last_reason: str = ''
    problems: List[str] = field(default_factory=list)


@dataclass
class ImuResult:
    """The MTi-300 as asked and timed."""

    port: str
    opened: bool = False
    answered: bool = False
    device_id: Optional[int] = None
    product_code: Optional[str] = None
    firmware: Optional[str] = None
    output_configuration: List[Tuple[int, int]] = field(default_factory=list)
    packets: int = 0
    lost_packets: int = 0
    rate_hz: float = 0.0
    status_word: Optional[int] = None
    filter_valid_share: float = 0.0
    problems: List[str] = field(default_factory=list)


def _verdict(problems: Sequence[str], missing: bool) -> Verdict:
    if missing:
        return Verdict.MISSING
    return Verdict.IMPLAUSIBLE if problems else Verdict.OK


@dataclass
class HardwareReport:
    """Everything the check found; :meth:`table` prints it, :attr:`ok` is the verdict."""

    buses: List[BusResult] = field(default_factory=list)
    drives: List[DriveResult] = field(default_factory=list)
    sensors: List[SensorResult] = field(default_factory=list)
    imu: Optional[ImuResult] = None
    imu_expected: bool = True

    def problems(self) -> List[str]:
        """Return one line per missing or implausible device (empty: all present, plausible)."""
        lines = []
        for bus in self.buses:
            lines += [f'bus {bus.name}: {p}' for p in bus.problems]
        for drive in self.drives:
            lines += [f'drive of leg {drive.leg} (node {drive.node}, {drive.bus}): {p}'
                      for p in drive.problems]
        for sensor in self.sensors:
            lines += [f'force sensor of leg {sensor.leg} ({sensor.bus}): {p}'
                      for p in sensor.problems]
        if self.imu is not None:
            lines += [f'MTi-300 on {self.imu.port}: {p}' for p in self.imu.problems]
        elif self.imu_expected:
            lines.append('MTi-300: not checked')
        return lines

    @property
    def ok(self) -> bool:
        """Return True when everything expected is present and plausible."""
        return not self.problems()

    def table(self) -> str:
        """Return the whole report as plain text, one table per kind of device."""
        rows: List[Tuple[str, ...]] = []
        out: List[str] = []

        def section(title: str, header: Tuple[str, ...], body: List[Tuple[str, ...]]) -> None:
            widths = [max(len(str(r[i])) for r in [header] + body) for i in range(len(header))]
            out.append(title)
            out.append('  ' + '  '.join(h.ljust(w) for h, w in zip(header, widths)))
            for r in body:
                out.append('  ' + '  '.join(str(c).ljust(w) for c, w in zip(r, widths)))
            out.append('')

        rows = [(b.name, 'up' if b.up else 'DOWN', str(b.settings.bitrate) if b.link is None
                 or b.link.bitrate is None else str(b.link.bitrate), b.state,
                 '-' if b.link is None or b.link.tx_errors is None
                 else f'tx {b.link.tx_errors} rx {b.link.rx_errors}',
                 str(b.error_frames), str(b.frames), f'{b.send_errors}/{b.sent}',
                 ','.join(map(str, b.settings.legs))) for b in self.buses]
        section('CAN buses', ('bus', 'opened', 'bit/s', 'state', 'error counters',
                              'error frames', 'frames received', 'send errors', 'legs'), rows)
        rows = []
        for d in self.drives:
            ident = d.identity
            ident_text = (f"{ident.get('vendor', 0):08X}/{ident.get('product', 0):08X}/"
                          f"{ident.get('revision', 0):08X}/{ident.get('serial', 0):08X}"
                          if len(ident) == 4 else '-')
            position = '-' if d.position_m is None else f'{d.position_m * 1e3:.2f} mm'
            register = '-' if d.error_register is None else \
                f'0x{d.error_register:02X} {cia402.error_register_text(d.error_register)}'
            rows.append((str(d.leg), str(d.node), 'yes' if d.heard else 'NO',
                         NMT_NAMES.get(d.nmt_state, '-') if d.nmt_state is not None else '-',
                         ident_text, register, d.state_text, position, d.device_name or '-',
                         _verdict(d.problems, not d.heard).value))
        section('Drives (CiA 402)', ('leg', 'node', 'heard', 'NMT', 'vendor/product/rev/serial',
                                     '0x1001', 'statusword', 'rod', 'name', 'verdict'), rows)
        rows = []
        for s in self.sensors:
            rows.append((str(s.leg), f'{s.frames}/{s.syncs}', f'{s.rate_hz:.1f} Hz',
                         _fmt(s.mean_n, 'N'), _fmt(s.rms_noise_n, 'N', 3),
                         f'{_fmt(s.min_n, "", 1)} .. {_fmt(s.max_n, "N", 1)}',
                         str(s.invalid_frames), s.last_reason or '-',
                         _verdict(s.problems, s.frames == 0).value))
        section('Force sensors', ('leg', 'frames/SYNCs', 'rate', 'mean', 'noise rms', 'min .. max',
                                  'invalid', 'last reason', 'verdict'), rows)
        if self.imu is not None:
            i = self.imu
            config = ', '.join(f'{xdi:04X}@{rate}' for xdi, rate in i.output_configuration)
            rows = [(i.port, 'yes' if i.answered else 'NO',
                     '-' if i.device_id is None else f'{i.device_id:08X}',
                     i.product_code or '-', i.firmware or '-', config or '-',
                     f'{i.rate_hz:.1f} Hz', '-' if i.status_word is None
                     else f'0x{i.status_word:08X}', f'{100 * i.filter_valid_share:.0f} %',
                     _verdict(i.problems, not i.answered).value)]
            section('MTi-300', ('port', 'answers', 'device id', 'product', 'firmware',
                                'output configuration', 'rate', 'status word', 'filter valid',
                                'verdict'), rows)
        else:
            out.append('MTi-300: not checked' if self.imu_expected else 'MTi-300: skipped')
            out.append('')
        problems = self.problems()
        if problems:
            out.append(f'{len(problems)} problem(s):')
            out += [f'  {p}' for p in problems]
        else:
            out.append('all devices present and plausible')
        return '\n'.join(out)


def _fmt(value: float, unit: str, digits: int = 1) -> str:
    if value is None or not math.isfinite(value):
        return '-'
    return f'{value:.{digits}f}{" " + unit if unit else ""}'


# -- the CAN check --------------------------------------------------------------------------
BusFactory = Callable[[BusSettings], can.BusABC]


def open_bus(settings: BusSettings) -> can.BusABC:
    """Open one bus with python-can as ``leg_can_driver`` does."""
    if settings.interface == 'virtual':
        return can.Bus(interface='virtual', channel=settings.channel,
                       receive_own_messages=False)
    if settings.interface == 'slcan':
        return SlcanBus(settings.channel, bitrate=settings.bitrate)
    return can.Bus(interface=settings.interface, channel=settings.channel,
                   bitrate=settings.bitrate)


class _Reader(can.Listener):
    """Hands received frames over to the check's loop (python-can Notifier thread)."""

    def __init__(self) -> None:
        self.queue: Deque[Tuple[can.Message, float]] = collections.deque(maxlen=100_000)
        self.error: Optional[str] = None

    def on_message_received(self, msg: can.Message) -> None:
        self.queue.append((msg, time.monotonic()))

    def on_error(self, exc: Exception) -> None:
        self.error = str(exc)


def _bus_state(bus: can.BusABC) -> str:
    # BusABC.state answers ACTIVE for every interface that does not implement it: only an
    # interface's own property says something.
    if getattr(type(bus), 'state', None) is getattr(can.BusABC, 'state', None):
        return 'not reported'
    try:
        return str(bus.state.name).lower()
    except (AttributeError, NotImplementedError, can.CanError, OSError):
        return 'unknown'


@dataclass(frozen=True)
class LinkInfo:
    """
    A SocketCAN interface as the kernel reports it (``ip -details -statistics link show``).

    :param up: the interface is up
    :param state: the controller state, e.g. 'error-active', 'error-passive', 'bus-off'
    :param bitrate: the configured bit rate [bit/s] (None if not shown)
    :param tx_errors: transmit error counter (None if not shown)
    :param rx_errors: receive error counter (None if not shown)
    """

    up: bool
    state: Optional[str]
    bitrate: Optional[int]
    tx_errors: Optional[int]
    rx_errors: Optional[int]


_LINK_FLAGS = re.compile(r'^\d+:\s+\S+:\s+<([^>]*)>')
_CAN_STATE = re.compile(r'\bcan\s+(?:<[^>]*>\s+)?state\s+([A-Z-]+)'
                        r'(?:\s+\(berr-counter tx (\d+) rx (\d+)\))?')
_BITRATE = re.compile(r'\bbitrate (\d+)')


def parse_ip_link(text: str) -> LinkInfo:
    """Parse the output of ``ip -details -statistics link show <channel>``."""
    flags = _LINK_FLAGS.search(text.strip())
    up = flags is not None and 'UP' in flags.group(1).split(',')
    state = _CAN_STATE.search(text)
    bitrate = _BITRATE.search(text)
    return LinkInfo(up, state.group(1).lower() if state else None,
                    int(bitrate.group(1)) if bitrate else None,
                    int(state.group(2)) if state and state.group(2) else None,
                    int(state.group(3)) if state and state.group(3) else None)


def read_socketcan_link(channel: str) -> Optional[LinkInfo]:
    """Return the kernel's view of a SocketCAN channel (None when ``ip`` cannot tell)."""
    try:
        done = subprocess.run(['ip', '-details', '-statistics', 'link', 'show', channel],
                              capture_output=True, text=True, timeout=2.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return parse_ip_link(done.stdout) if done.returncode == 0 else None


LinkReader = Callable[[str], Optional[LinkInfo]]


def judge_link(result: 'BusResult', link: Optional[LinkInfo]) -> None:
    """Add the problems of a SocketCAN link (down, error-passive, bus-off, wrong bit rate)."""
    if link is None:
        return
    result.link = link
    if link.state:
        result.state = link.state
    if not link.up:
        result.problems.append(f'interface down (sudo ip link set {result.settings.channel} '
                               f'type can bitrate {result.settings.bitrate}; sudo ip link set '
                               f'{result.settings.channel} up)')
    if link.state in ('error-passive', 'bus-off', 'stopped'):
        result.problems.append(f'controller {link.state} (error counters tx {link.tx_errors} '
                               f'rx {link.rx_errors})')
    if link.bitrate is not None and link.bitrate != result.settings.bitrate:
        result.problems.append(f'bit rate {link.bitrate} bit/s, the configuration says '
                               f'{result.settings.bitrate}')


def check_can(config: CanCheckConfig, bus_factory: BusFactory = open_bus,
              clock: Callable[[], float] = time.monotonic,
              sleep: Callable[[float], None] = time.sleep,
              link_reader: LinkReader = read_socketcan_link
              ) -> Tuple[List[BusResult], List[DriveResult], List[SensorResult]]:
    """
    Open the buses, read and listen to every drive and sensor, close the buses.

    :param config: the buses, legs and plausibility limits
    :param bus_factory: opens one bus (tests hand in slcan on a pty or virtual buses)
    :param clock: monotonic time [s]
    :param sleep: waits between cycles
    :param link_reader: the kernel's view of a SocketCAN channel (state, error counters,
        bit rate); asked for ``socketcan`` buses only
    :returns: (bus results, drive results, sensor results), sorted by leg
    """
    bank = ForceSensorBank(config.dbc_path or default_dbc_path(), config.legs,
                           timeout_s=max(0.05, 3.0 / config.cycle_rate_hz),
                           sensor_node_base=config.sensor_node_base,
                           range_n=config.force_range_n)
    buses: List[BusResult] = []
    drives: Dict[int, DriveResult] = {}
    sensors: Dict[int, SensorResult] = {}
    opened: List[Tuple[BusResult, can.BusABC, _Reader, can.Notifier]] = []
    for settings in config.buses:
        result = BusResult(settings)
        buses.append(result)
        for leg in settings.legs:
            drives[leg] = DriveResult(leg, result.name)
            sensors[leg] = SensorResult(leg, result.name)
        try:
            bus = bus_factory(settings)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            result.problems.append(f'cannot open: {exc}')
            for leg in settings.legs:
                drives[leg].problems.append('not heard (its bus is down)')
                sensors[leg].problems.append('silent (its bus is down)')
            continue
        result.up = True
        reader = _Reader()
        opened.append((result, bus, reader, can.Notifier(bus, [reader], timeout=0.01)))
    try:
        _listen(config, opened, bank, drives, sensors, clock, sleep)
    finally:
        for result, bus, _, notifier in opened:
            notifier.stop(timeout=1.0)
            result.state = _bus_state(bus)
            bus.shutdown()
    for result in buses:
        if result.settings.interface == 'socketcan':
            judge_link(result, link_reader(result.settings.channel))
    for result, _, reader, _ in opened:
        if reader.error:
            result.problems.append(f'receive error: {reader.error}')
        if result.state in ('error', 'passive'):
            result.problems.append(f'bus state {result.state}')
        # A few lost writes under load are no fault of the bus; many are (a full queue, no
        # acknowledgement: nobody else on the bus, or a wrong bit rate).
        if result.send_errors > max(2, 0.02 * result.sent):
            result.problems.append(f'{result.send_errors} of {result.sent} frames not sent '
                                   f'(last: {result.last_send_error})')
    for leg in drives:
        _judge_drive(drives[leg], config)
        _judge_sensor(sensors[leg], config)
    return buses, [drives[k] for k in sorted(drives)], [sensors[k] for k in sorted(sensors)]


def _send(bus: can.BusABC, result: BusResult, frame: cia402.Frame) -> bool:
    result.sent += 1
    try:
        bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False),
                 timeout=0.01)
    except (can.CanError, OSError, ValueError) as exc:
        result.send_errors += 1
        result.last_send_error = str(exc)
        return False
    return True


def _listen(config: CanCheckConfig, opened, bank: ForceSensorBank,
            drives: Dict[int, DriveResult], sensors: Dict[int, SensorResult],
            clock: Callable[[], float], sleep: Callable[[float], None]) -> None:
    period = 1.0 / config.cycle_rate_hz
    readers = {leg: cia402.SdoReader(leg, DRIVE_OBJECTS, timeout_s=config.sdo_timeout_s)
               for result, _, _, _ in opened for leg in result.settings.legs}
    sensor_ids = bank.frame_ids
    link_of = {leg: (result, bus) for result, bus, _, _ in opened
               for leg in result.settings.legs}
    values: Dict[int, List[float]] = {leg: [] for leg in sensors}
    frames_at_start: Dict[int, int] = {}
    start = clock()
    sync_start: Optional[float] = None
    started = False
    # Enough for the listening window and every SDO upload of a silent drive timing out.
    deadline = start + config.prelisten_s + config.listen_s + config.drain_s \
        + 2.0 * config.sdo_timeout_s * len(DRIVE_OBJECTS)
    while True:
        now = clock()
        for result, bus, reader, _ in opened:
            while reader.queue:
                msg, stamp = reader.queue.popleft()
                if msg.is_error_frame:
                    result.error_frames += 1
                    continue
                result.frames += 1
                if msg.is_extended_id or msg.is_remote_frame:
                    continue
                reply = _dispatch(msg, stamp, bank, drives, readers, config, started)
                if reply is not None:
                    _send(bus, result, reply)
                leg = sensor_ids.get(msg.arbitration_id)
                if started and leg is not None:
                    reading = bank.reading(leg, stamp)
                    if reading.valid:
                        values[leg].append(reading.force_n)
                    sensors[leg].last_reason = reading.reason
        for leg, sdo in readers.items():
            request = sdo.step(now)
            if request is not None:
                _send(link_of[leg][1], link_of[leg][0], request)
        if not started and now - start >= config.prelisten_s:
            started = True
            for result, bus, _, _ in opened:
                for leg in result.settings.legs:
                    _send(bus, result, cia402.nmt(cia402.NMT_START, leg))
                    _send(bus, result, cia402.nmt(cia402.NMT_START,
                                                  config.sensor_node_base + leg))
            frames_at_start = {leg: bank.counts(leg)['frames'] for leg in sensors}
        if started:
            if sync_start is None:
                sync_start = now
            if now - sync_start < config.listen_s:
                for result, bus, _, _ in opened:
                    if _send(bus, result, cia402.sync()):
                        result.syncs += 1
        listening_done = sync_start is not None and \
            now - sync_start >= config.listen_s + config.drain_s
        if (listening_done and all(r.done for r in readers.values())) or now > deadline:
            break
        sleep(max(0.0, period - (clock() - now)))
    # Put back in pre-operational what was found there (PDOs stop; SDO still answers).
    for result, bus, _, _ in opened:
        for leg in result.settings.legs:
            if drives[leg].nmt_state in (cia402.HB_PRE_OPERATIONAL, cia402.HB_BOOTUP):
                _send(bus, result, cia402.nmt(cia402.NMT_PRE_OPERATIONAL, leg))
                _send(bus, result, cia402.nmt(cia402.NMT_PRE_OPERATIONAL,
                                              config.sensor_node_base + leg))
    window = config.listen_s
    syncs = {leg: result.syncs for result, _, _, _ in opened for leg in result.settings.legs}
    for leg, sensor in sensors.items():
        counts = bank.counts(leg)
        sensor.frames = counts['frames'] - frames_at_start.get(leg, 0)
        sensor.invalid_frames = counts['invalid_frames']
        sensor.syncs = syncs.get(leg, 0)
        sensor.rate_hz = sensor.frames / window
        data = values[leg]
        sensor.valid_samples = len(data)
        if data:
            sensor.mean_n = statistics.fmean(data)
            sensor.rms_noise_n = statistics.pstdev(data) if len(data) > 1 else 0.0
            sensor.min_n, sensor.max_n = min(data), max(data)
    for leg, sdo in readers.items():
        _take_sdo(drives[leg], sdo)


def _dispatch(msg: can.Message, stamp: float, bank: ForceSensorBank,
              drives: Dict[int, DriveResult], readers: Dict[int, cia402.SdoReader],
              config: CanCheckConfig, started: bool) -> Optional[cia402.Frame]:
    cob, data = msg.arbitration_id, bytes(msg.data)
    if bank.handle(cob, data, stamp) is not None:
        return None
    node, function = cob & 0x7F, cob & 0x780
    drive = drives.get(node)
    if drive is None:
        return None
    if function == cia402.HEARTBEAT_BASE and len(data) == 1:
        state = cia402.decode_heartbeat(data)
        if not drive.heard or state != cia402.HB_BOOTUP:
            # The state as found: the first heartbeat before the check started the node.
            if drive.nmt_state is None or not started:
                drive.nmt_state = state
        drive.heard = True
    elif function == cia402.SDO_TX_BASE and node in readers:
        drive.heard = True
        return readers[node].on_reply(data, stamp)
    elif function == cia402.TPDO1_BASE:
        try:
            statusword, position, _ = cia402.decode_tpdo1(data)
        except cia402.CanOpenError as exc:
            drive.problems.append(f'malformed TPDO1: {exc}')
            return None
        drive.heard = True
        drive.tpdos += 1
        drive.statusword = statusword
        drive.position_m = position / config.counts_per_metre
    return None


def _take_sdo(drive: DriveResult, reader: cia402.SdoReader) -> None:
    for (index, sub), upload in reader.results.items():
        if upload.state != cia402.UploadState.DONE:
            drive.sdo_errors.append(upload.error or f'{upload.label}: not read')
            continue
        if index == cia402.OD_IDENTITY:
            drive.identity[cia402.IDENTITY_FIELDS[sub - 1]] = upload.value() or 0
        elif index == cia402.OD_ERROR_REGISTER:
            drive.error_register = upload.value()
        elif index == cia402.OD_DEVICE_NAME:
            drive.device_name = upload.text()


def _judge_drive(drive: DriveResult, config: CanCheckConfig) -> None:
    if drive.problems and not drive.heard:
        return          # its bus is down: said once
    if not drive.heard:
        drive.problems.append('not heard (no heartbeat, no SDO answer, no TPDO1)')
        return
    identity_errors = [e for e in drive.sdo_errors if e.startswith('0x1018')]
    if identity_errors:
        drive.problems.append('identity 0x1018 not read: ' + identity_errors[0])
    if drive.error_register is None:
        errors = [e for e in drive.sdo_errors if e.startswith('0x1001')]
        drive.problems.append('error register 0x1001 not read'
                              + (f': {errors[0]}' if errors else ''))
    elif drive.error_register:
        drive.problems.append(f'error register 0x{drive.error_register:02X} '
                              f'({cia402.error_register_text(drive.error_register)})')
    if drive.statusword is None:
        drive.problems.append('no TPDO1 (statusword, rod position) after NMT start and SYNC')
    else:
        state = cia402.state_of(drive.statusword)
        if state in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE,
                     cia402.State.UNKNOWN):
            drive.problems.append(f'statusword {drive.state_text}')
    if drive.position_m is not None:
        low, high = config.stroke_m
        if not low - 1e-3 <= drive.position_m <= high + 1e-3:
            drive.problems.append(f'rod position {drive.position_m * 1e3:.1f} mm outside the '
                                  f'stroke {low * 1e3:.0f} .. {high * 1e3:.0f} mm')


def _judge_sensor(sensor: SensorResult, config: CanCheckConfig) -> None:
    if sensor.problems:
        return          # its bus is down: said once
    expected = config.cycle_rate_hz
    if sensor.frames == 0:
        sensor.problems.append(f'silent (no frame in {config.listen_s:.1f} s of SYNC at '
                               f'{expected:.0f} Hz)')
        return
    if sensor.frames < config.min_rate_ratio * sensor.syncs:
        sensor.problems.append(f'{sensor.frames} frames for {sensor.syncs} SYNCs '
                               f'({sensor.rate_hz:.1f} frames/s): it must answer every SYNC')
    if sensor.invalid_frames:
        sensor.problems.append(f'{sensor.invalid_frames} invalid frame(s), last reason: '
                               f'{sensor.last_reason or "-"}')
    if math.isfinite(sensor.rms_noise_n):
        low, high = config.force_range_n
        if not (low <= sensor.min_n and sensor.max_n <= high):
            sensor.problems.append(f'value outside the rated range {low:.0f} .. {high:.0f} N')
        if sensor.valid_samples > 2 and sensor.rms_noise_n <= config.stuck_noise_n:
            sensor.problems.append(f'stuck at {sensor.mean_n:.2f} N (noise rms '
                                   f'{sensor.rms_noise_n:.4f} N over {config.listen_s:.1f} s; '
                                   f'a live load cell moves more than '
                                   f'{config.stuck_noise_n} N)')


# -- the IMU check --------------------------------------------------------------------------
def open_serial(port: str, baudrate: int):
    """Open the IMU port as ``mti300_driver`` does (non-blocking reads)."""
    import serial
    return serial.Serial(port, baudrate, timeout=0, write_timeout=0.5)


def check_imu(config: ImuCheckConfig, port_factory=open_serial,
              clock: Callable[[], float] = time.monotonic,
              sleep: Callable[[float], None] = time.sleep) -> ImuResult:
    """
    Ask the MTi-300 who it is and what it sends, then time its stream (nothing is written).

    :param config: port, baud rate, listening time, tolerances
    :param port_factory: ``f(port, baudrate)`` returning an open port with non-blocking reads
    :param clock: monotonic time [s]
    :param sleep: waits between reads
    :returns: the result, with one problem line per missing or implausible item
    """
    result = ImuResult(config.port)
    try:
        port = port_factory(config.port, config.baudrate)
    except (OSError, ValueError) as exc:      # pyserial's SerialException is an OSError
        result.problems.append(f'absent: cannot open the port ({exc})')
        return result
    result.opened = True
    parser = xbus.XbusParser()
    try:
        session = _ImuSession(port, parser, clock, sleep, config.answer_timeout_s)
        if session.ask(xbus.MID_GOTO_CONFIG, b'', xbus.MID_GOTO_CONFIG_ACK, resend_s=0.1) \
                is None:
            result.problems.append(f'absent: no answer to GoToConfig within '
                                   f'{config.answer_timeout_s} s at {config.baudrate} baud')
            return result
        result.answered = True
        msg = session.ask(xbus.MID_REQ_DID, b'', xbus.MID_DEVICE_ID)
        if msg is not None:
            result.device_id = decode_device_id(msg.payload)
        msg = session.ask(xbus.MID_REQ_PRODUCT_CODE, b'', xbus.MID_PRODUCT_CODE)
        if msg is not None:
            result.product_code = msg.payload.rstrip(b'\0 ').decode('ascii', 'replace')
        msg = session.ask(xbus.MID_REQ_FW_REV, b'', xbus.MID_FIRMWARE_REV)
        if msg is not None:
            result.firmware = decode_firmware_revision(msg.payload)
        msg = session.ask(xbus.MID_SET_OUTPUT_CONFIGURATION, b'', xbus.MID_OUTPUT_CONFIGURATION)
        if msg is not None:
            result.output_configuration = [(int(x), int(r)) for x, r in
                                           mtdata2.decode_output_configuration(msg.payload)]
        if session.ask(xbus.MID_GOTO_MEASUREMENT, b'', xbus.MID_GOTO_MEASUREMENT_ACK) is None:
            result.problems.append('no answer to GoToMeasurement')
            return result
        stamps, valid = session.stream(config.listen_s)
    except xbus.XbusError as exc:
        result.problems.append(f'protocol error: {exc}')
        return result
    finally:
        try:
            port.close()
        except (OSError, ValueError):
            pass
    result.packets = len(stamps)
    result.rate_hz = _stream_rate_hz(stamps)
    counters = [c for _, _, _, c in stamps if c is not None]
    result.lost_packets = sum((b - a - 1) & 0xFFFF for a, b in zip(counters, counters[1:]))
    words = [w for _, w, _, _ in stamps if w is not None]
    result.status_word = words[-1] if words else None
    result.filter_valid_share = valid / len(stamps) if stamps else 0.0
    _judge_imu(result, config)
    return result


class _ImuSession:
    """Request/answer over a non-blocking port, skipping streamed data while waiting."""

    def __init__(self, port, parser, clock, sleep, timeout_s: float) -> None:
        self.port, self.parser = port, parser
        self.clock, self.sleep, self.timeout_s = clock, sleep, timeout_s

    def _messages(self):
        data = self.port.read(4096)
        return self.parser.feed(data) if data else []

    def ask(self, mid: int, payload: bytes, answer: int, resend_s: float = 0.0):
        """Send ``mid`` and return the ``answer`` message (None on time-out)."""
        frame = xbus.encode_frame(mid, payload)
        self.port.write(frame)
        start = sent = self.clock()
        while self.clock() - start < self.timeout_s:
            for msg in self._messages():
                if msg.mid == answer:
                    return msg
                if msg.mid == xbus.MID_ERROR and mid != xbus.MID_GOTO_CONFIG:
                    return None         # e.g. 0x04: request not supported
            if resend_s and self.clock() - sent >= resend_s:
                self.port.write(frame)
                sent = self.clock()
            self.sleep(0.005)
        return None

    def stream(self, duration_s: float):
        """
        Read MTData2 for ``duration_s``.

        :returns: ([(receive time, status word, SampleTimeFine, packet counter)], the number
            of packets with the orientation-valid bit)
        """
        out: List[Tuple[float, Optional[int], Optional[int], Optional[int]]] = []
        valid = 0
        start = self.clock()
        while self.clock() - start < duration_s:
            now = self.clock()
            for msg in self._messages():
                if msg.mid != xbus.MID_MTDATA2:
                    continue
                try:
                    packet = mtdata2.decode_mtdata2(msg.payload)
                except xbus.XbusError:
                    continue
                out.append((now, packet.status_word, packet.sample_time_fine,
                            packet.packet_counter))
                if packet.status_word is not None and \
                        packet.status_word & mtdata2.STATUS_ORIENTATION_VALID:
                    valid += 1
            self.sleep(0.002)
        return out, valid


def _stream_rate_hz(stamps) -> float:
    """Return the device's output rate: on its own clock (SampleTimeFine) when sent."""
    if len(stamps) < 2:
        return 0.0
    fine = [f for _, _, f, _ in stamps if f is not None]
    if len(fine) == len(stamps):
        span = (fine[-1] - fine[0]) % mtdata2.SAMPLE_TIME_FINE_WRAP
        if span > 0:
            return (len(fine) - 1) * mtdata2.SAMPLE_TIME_FINE_HZ / span
    span_s = stamps[-1][0] - stamps[0][0]
    return (len(stamps) - 1) / span_s if span_s > 0 else 0.0


def _judge_imu(result: ImuResult, config: ImuCheckConfig) -> None:
    if result.device_id is None:
        result.problems.append('no device id (ReqDID unanswered)')
    elif result.device_id >> 16 != 0x0370:
        result.problems.append(f'device id {result.device_id:08X} is not an MTi-300 (0370xxxx)')
    if result.packets == 0:
        result.problems.append(f'no MTData2 in {config.listen_s:.1f} s of measurement')
        return
    rates = [r for _, r in result.output_configuration if r != mtdata2.RATE_EVERY_PACKET]
    expected = max(rates) if rates else None
    if result.lost_packets > 0.05 * (result.packets + result.lost_packets):
        result.problems.append(f'{result.lost_packets} packets lost (packet counter gaps) '
                               f'of {result.packets + result.lost_packets}')
    if expected and abs(result.rate_hz - expected) > config.rate_tolerance * expected:
        result.problems.append(f'{result.rate_hz:.1f} packets/s, the stored output '
                               f'configuration says {expected} Hz')
    if result.status_word is None:
        result.problems.append('no status word in MTData2 (the filter status is unknown)')
    elif result.filter_valid_share < 0.5:
        result.problems.append(f'orientation filter not valid (status word '
                               f'0x{result.status_word:08X}, bit 1 clear in '
                               f'{100 * (1 - result.filter_valid_share):.0f} % of packets)')


def run_check(can_config: Optional[CanCheckConfig], imu_config: Optional[ImuCheckConfig],
              bus_factory: BusFactory = open_bus, port_factory=open_serial) -> HardwareReport:
    """Run the CAN check and the IMU check side by side; return the report."""
    report = HardwareReport(imu_expected=imu_config is not None)
    imu_box: List[ImuResult] = []
    thread = None
    if imu_config is not None:
        thread = threading.Thread(target=lambda: imu_box.append(
            check_imu(imu_config, port_factory)), name='imu-check', daemon=True)
        thread.start()
    if can_config is not None:
        report.buses, report.drives, report.sensors = check_can(can_config, bus_factory)
    if thread is not None:
        thread.join()
        report.imu = imu_box[0] if imu_box else None
    return report
