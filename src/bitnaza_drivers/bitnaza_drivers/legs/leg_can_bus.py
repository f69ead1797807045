"""
The legs' CAN master cycle, without ROS: drives, force sensors, safety, bus health.

One :class:`LegCanMaster` owns one or more python-can buses (a :class:`BusLink` each, with
the legs wired to it). A control period has two phases. The authoritative one,
:meth:`LegCanMaster.cycle`, at the tick:

1. takes the frames the reader threads handed over since the last phase (drained by count,
   never stopping at the first ``None``); extended-id, RTR and error frames are counted per
   kind and never reach the decoders;
2. updates drives (TPDO1, EMCY, heartbeat, SDO), force sensors (DBC) and the safety supervisor;
3. evaluates :class:`~bitnaza_drivers.legs.leg_safety.LegSafetySupervisor` and steps every drive's
   non-blocking :class:`~bitnaza_drivers.legs.cia402.DriveStateMachine` and its
   :class:`~bitnaza_drivers.legs.cia402.SdoConfigurator`;
4. writes the SDO requests and RPDOs (the latest commands under this decision), then SYNC,
   then (when due) the master heartbeat, on every bus.

Then the *sense* phase, :meth:`LegCanMaster.sense`, as soon as every force frame answering
this SYNC has arrived (a reader thread sees the last one and calls
:attr:`LegCanMaster.on_sensed`, which must only wake the caller's thread) or at the caller's
fallback deadline (``MasterConfig.sense_deadline_fraction`` of the period) when one is
missing: it takes the frames, feeds the force sensors and the supervisor and returns the
forces to publish. The commands computed from them reach :meth:`LegCanMaster.command` before
the next tick and are applied by the drives at the next SYNC: one period from sample to
actuation. Every safety rule is still judged at every tick, on everything received until then.

Ahead of the tick (``MasterConfig.early_rpdo``), :meth:`LegCanMaster.write_commands` writes a
new command's RPDO1 as soon as it is in, under :meth:`LegSafetySupervisor.preview` (the same
rules, judged at that moment, nothing latched): only while the last tick let the legs move,
the drive is in operation enabled and no rule would trip now, and at most once per leg and
SYNC. The tick stays authoritative: it writes each leg's RPDO again unless the one written
ahead is exactly its own decision, so the last RPDO before every SYNC, the one a drive
applies, is always the tick's. The frame leaves the master about a period earlier (the wire
sees the loop's latency, not the cycle's), with at most one more RPDO per leg and cycle on
the bus; the drives (synchronous RPDOs) still actuate at the SYNC.

The drives guard themselves: at :meth:`LegCanMaster.start` and after every boot-up frame the
master writes, reads back and compares (from the cycle, one transfer per drive at a time)
the heartbeat consumer 0x1016:1 = (master node id << 16) | consumer time in ms, the
abort-connection option 0x6007 (3 = quick stop), the producer heartbeat 0x1017 and any extra
vendor writes. A drive not (yet) configured cannot be enabled. Because the master's heartbeat
goes out from the cycle itself (never ``send_periodic``, which the kernel would keep sending
after the process died), a dead or hung master stops every drive within the consumer time.

Reader threads only call ``bus.recv(timeout)`` and append frames to a deque; a failed bus
(reader error, bus-off error frame, repeated send errors) is closed and reopened with
exponential back-off through a bus factory. Nothing here blocks longer than a send timeout.
"""
import collections
import enum
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Deque, Dict, List, Optional, Sequence, Set, Tuple

import can

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.force_sensor import ForceSensorBank
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyDecision
from bitnaza_msgs_py.contract import LEG_NUMBERS as LEGS

CAN_ERR_BUSOFF = 0x40       # SocketCAN error class bit in an error frame's id


class LegCanError(RuntimeError):
    """The master's configuration is inconsistent (legs missing or on two buses)."""


def frame_bits(dlc: int, worst_case_stuffing: bool = True) -> int:
    """
    Return the bits of a CAN 2.0A data frame on the wire (incl. intermission).

    47 + 8 * dlc bits without stuffing; with worst-case stuffing one bit per 4 of the 34 + 8
    * dlc stuffed bits (SOF to CRC): 111 and 135 bits for 8 bytes.
    """
    bits = 47 + 8 * dlc
    if worst_case_stuffing:
        bits += (34 + 8 * dlc - 1) // 4
    return bits


@dataclass
class MasterConfig:
    """
    Settings of the CAN master.

    :param counts_per_metre: drive position/velocity units per metre (per m/s)
    :param mode: 'csv' (cyclic synchronous velocity) or 'pv' (profile velocity)
    :param heartbeat_timeout_s: a drive heard once and silent this long is lost
    :param master_node_id: node id of the master's own heartbeat
    :param master_heartbeat_period_s: period of the master heartbeat
    :param enable_timeout_s: no progress of a drive's state machine this long is a fault
    :param rated_torque_nm: torque actual (per mille of rated) times this / 1000 = N m
    :param sensor_node_base: leg i's force sensor is node sensor_node_base + i
    :param max_frames_per_cycle: drain at most this many frames per bus per cycle
    :param send_timeout_s: timeout of one ``bus.send`` (never None: a stalled port)
    :param send_errors_to_reopen: consecutive send errors that declare the bus down
    :param reopen_backoff_s: (first, max) delay before reopening a failed bus
    :param bitrate: bit rate for the bus load estimate [bit/s]
    :param heartbeat_consumer_time_s: the drives' consumer time of the master heartbeat
        (0: three master heartbeat periods)
    :param abort_connection_option: 0x6007 value (CiA 402: 1 fault, 2 disable voltage,
        3 quick stop)
    :param drive_heartbeat_period_s: the drives' producer heartbeat 0x1017 (0: not written)
    :param extra_sdo_writes: vendor objects written (and read back) after the standard ones
    :param configure_drives: False: no SDO configuration, drives count as configured
    :param sdo_timeout_s: time to wait for one SDO answer before retrying
    :param sdo_retries: retries of one SDO transfer before the drive counts as unconfigurable
    :param sdo_silence_retry_s: a configuration that failed because the drive stayed silent
        starts again after this long (an abort or a wrong read-back waits for recover)
    :param close_stop_time_s: time between the quick stop and the disable voltage on close
    :param sense_deadline_fraction: the sense phase runs at the latest this fraction of the
        period after the tick when a force frame is missing (the caller's fallback timer);
        0.6 leaves an in-process loop (0.5 ms p50, 1.1 ms p99) its time and lets frames
        that come late over a slow adapter still count (docs/latency.md)
    :param early_rpdo: :meth:`LegCanMaster.write_commands` writes a new command's RPDO
        ahead of the tick (the tick resends it only when its decision differs); False:
        every RPDO goes out at the tick
    """

    counts_per_metre: float = 1_000_000.0
    mode: str = 'csv'
    heartbeat_timeout_s: float = 0.5
    master_node_id: int = 0x7F
    master_heartbeat_period_s: float = 0.1
    enable_timeout_s: float = 2.0
    rated_torque_nm: float = 1.0
    sensor_node_base: int = 0x10
    max_frames_per_cycle: int = 512
    send_timeout_s: float = 0.002
    send_errors_to_reopen: int = 20
    reopen_backoff_s: Tuple[float, float] = (0.1, 2.0)
    bitrate: int = 1_000_000
    heartbeat_consumer_time_s: float = 0.0
    abort_connection_option: int = cia402.ABORT_QUICK_STOP
    drive_heartbeat_period_s: float = 0.1
    extra_sdo_writes: Tuple[cia402.SdoWrite, ...] = ()
    configure_drives: bool = True
    sdo_timeout_s: float = 0.1
    sdo_retries: int = 3
    sdo_silence_retry_s: float = 2.0
    close_stop_time_s: float = 0.1
    sense_deadline_fraction: float = 0.6
    early_rpdo: bool = True

    @property
    def consumer_time_s(self) -> float:
        """Return the drives' heartbeat consumer time [s] (default: 3 master periods)."""
        if self.heartbeat_consumer_time_s > 0:
            return self.heartbeat_consumer_time_s
        return 3.0 * self.master_heartbeat_period_s

    def drive_writes(self) -> Tuple[cia402.SdoWrite, ...]:
        """Return the SDO writes that configure one drive's guards, in order."""
        consumer_ms = max(1, min(0xFFFF, int(round(self.consumer_time_s * 1000.0))))
        writes = [cia402.SdoWrite(cia402.OD_ABORT_CONNECTION_OPTION, 0, 2,
                                  int(self.abort_connection_option), 'abort connection'),
                  cia402.SdoWrite(cia402.OD_CONSUMER_HEARTBEAT, 1, 4,
                                  (self.master_node_id << 16) | consumer_ms,
                                  'heartbeat consumer')]
        if self.drive_heartbeat_period_s > 0:
            writes.append(cia402.SdoWrite(
                cia402.OD_PRODUCER_HEARTBEAT, 0, 2,
                max(1, min(0xFFFF, int(round(self.drive_heartbeat_period_s * 1000.0)))),
                'producer heartbeat'))
        return tuple(writes) + tuple(self.extra_sdo_writes)


class GuardState(enum.Enum):
    """Where the configuration of one drive's guard objects stands."""

    OFF = 'off'                        # nothing to write (configure_drives False)
    NOT_CONFIGURED = 'not configured'  # not started yet
    CONFIGURING = 'configuring'
    CONFIGURED = 'configured'
    FAILED = 'failed'                  # abort, wrong read-back or silence: cannot be enabled


class LinkState(enum.Enum):
    """Health of one bus."""

    UP = 'up'
    DOWN = 'down'


@dataclass
class DriveInfo:
    """What the master knows about one leg's drive."""

    leg: int
    machine: cia402.DriveStateMachine
    position_counts: Optional[int] = None
    torque_raw: int = 0
    velocity_m_per_s: float = math.nan
    tpdo_sync_s: Optional[float] = None
    heartbeat_s: Optional[float] = None
    nmt_state: Optional[int] = None
    heartbeat_lost: bool = False
    last_emcy: str = ''
    emcy_count: int = 0
    last_target_counts: int = 0
    last_controlword: int = 0
    in_fault: bool = False
    config: Optional[cia402.SdoConfigurator] = None
    # The RPDO1 (controlword, target) written ahead of the tick since the last SYNC.
    ahead: Optional[Tuple[int, int]] = None

    @property
    def configured(self) -> bool:
        """Return True once every guard object was written and read back equal."""
        return self.config is None or self.config.done

    @property
    def guard_state(self) -> GuardState:
        """Return where the configuration of the drive's guards stands."""
        config = self.config
        if config is None:
            return GuardState.OFF
        if config.error:
            return GuardState.FAILED
        if config.done:
            return GuardState.CONFIGURED
        return GuardState.CONFIGURING if config.active else GuardState.NOT_CONFIGURED

    @property
    def guard_detail(self) -> str:
        """Return the configuration's status text (the object in transfer, the error)."""
        return self.config.status if self.config is not None else GuardState.OFF.value


@dataclass
class BusStats:
    """Counters of one bus."""

    frames_sent: int = 0
    frames_received: int = 0
    bits_sent: int = 0
    bits_received: int = 0
    send_errors: int = 0
    error_frames: int = 0
    extended_frames: int = 0
    remote_frames: int = 0
    bus_off: int = 0
    reopens: int = 0
    reopen_failures: int = 0
    last_error: str = ''


class BusLink:
    """One python-can bus, the legs on it, its reader thread and its health."""

    def __init__(self, bus: Optional[can.BusABC], legs: Sequence[int], name: str = 'can0',
                 factory: Optional[Callable[[], can.BusABC]] = None,
                 recv_timeout_s: float = 0.01) -> None:
        """
        Wrap ``bus`` (or open one with ``factory`` when None).

        :param legs: leg numbers wired to this bus
        :param name: the channel name, for diagnostics
        :param factory: opens a new bus (for reopening); None: a failed bus stays down
        """
        self.name = name
        self.legs = tuple(legs)
        self.factory = factory
        self.stats = BusStats()
        self.rx: Deque[can.Message] = collections.deque()
        # Called from the reader thread with every frame it hands over (the master's
        # sense-phase trigger); must be short and must not raise.
        self.on_frame: Optional[Callable[[can.Message], None]] = None
        self._recv_timeout_s = recv_timeout_s
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._reader_error: Optional[str] = None
        self._consecutive_send_errors = 0
        self.down_since_s: Optional[float] = None
        self._next_open_s = 0.0
        self._backoff_s = 0.0
        if bus is None and factory is None:
            raise LegCanError(f'bus {name}: neither a bus nor a factory given')
        self.bus: Optional[can.BusABC] = bus
        if factory is not None and bus is None:
            try:
                self.bus = factory()
            except (can.CanError, OSError, ValueError) as exc:
                # No bus yet (adapter unplugged, no SocketCAN): start down, reported in
                # diagnostics, reopened by check() with back-off; never a crash at start-up.
                self.stats.reopen_failures += 1
                self.stats.last_error = f'open failed: {exc}'
                self.down_since_s = time.monotonic()
                return
        self._start_reader()

    @property
    def up(self) -> bool:
        """Return True while the bus is open and healthy."""
        return self.bus is not None and self.down_since_s is None

    @property
    def state(self) -> LinkState:
        """Return the bus's health as a state."""
        return LinkState.UP if self.up else LinkState.DOWN

    def _start_reader(self) -> None:
        self._stop = threading.Event()
        self._reader_error = None
        self._thread = threading.Thread(target=self._read, args=(self.bus, self._stop),
                                        name=f'can-rx-{self.name}', daemon=True)
        self._thread.start()

    def _read(self, bus: can.BusABC, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                msg = bus.recv(self._recv_timeout_s)
            except (can.CanError, OSError, ValueError) as exc:
                if not stop.is_set():
                    self._reader_error = f'receive failed: {exc}'
                return
            if msg is not None:
                self.rx.append(msg)
                on_frame = self.on_frame
                if on_frame is not None:
                    on_frame(msg)

    def take(self, limit: int) -> List[can.Message]:
        """Return up to ``limit`` frames handed over by the reader (oldest first)."""
        out: List[can.Message] = []
        rx = self.rx
        while rx and len(out) < limit:
            out.append(rx.popleft())
        return out

    def send(self, arbitration_id: int, data: bytes, timeout_s: float) -> bool:
        """Send one frame; count and swallow errors; return True when sent."""
        bus = self.bus
        if bus is None or not self.up:
            return False
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            bus.send(msg, timeout=timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self.stats.send_errors += 1
            self.stats.last_error = f'send failed: {exc}'
            self._consecutive_send_errors += 1
            return False
        self._consecutive_send_errors = 0
        self.stats.frames_sent += 1
        self.stats.bits_sent += frame_bits(len(data))
        return True

    def check(self, now_s: float, config: MasterConfig) -> Optional[str]:
        """Detect a failed bus, close it and reopen it when the back-off allows."""
        event = None
        if self.up:
            reason = self._reader_error
            if reason is None and self._consecutive_send_errors >= config.send_errors_to_reopen:
                reason = f'{self._consecutive_send_errors} consecutive send errors'
            if reason is not None:
                self.fail(reason, now_s, config)
                event = f'bus {self.name} down: {reason}'
        elif self.factory is not None and now_s >= self._next_open_s:
            try:
                self.bus = self.factory()
            except (can.CanError, OSError, ValueError) as exc:
                self.stats.reopen_failures += 1
                self.stats.last_error = f'reopen failed: {exc}'
                self._backoff_s = min(max(self._backoff_s * 2.0, config.reopen_backoff_s[0]),
                                      config.reopen_backoff_s[1])
                self._next_open_s = now_s + self._backoff_s
                return None
            self.stats.reopens += 1
            self.down_since_s = None
            self._consecutive_send_errors = 0
            self._backoff_s = 0.0
            self._start_reader()
            event = f'bus {self.name} reopened'
        return event

    def fail(self, reason: str, now_s: float, config: MasterConfig) -> None:
        """Mark the bus down and close it (reopened later by :meth:`check`)."""
        self.stats.last_error = reason
        self.down_since_s = now_s
        self._backoff_s = max(self._backoff_s, config.reopen_backoff_s[0])
        self._next_open_s = now_s + self._backoff_s
        self._close_bus(shutdown=self.factory is not None)
        if self.factory is None:
            self.bus = None

    def _close_bus(self, shutdown: bool) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None
        if shutdown and self.bus is not None:
            try:
                self.bus.shutdown()
            except (can.CanError, OSError, ValueError):
                pass

    def close(self, shutdown: bool) -> None:
        """Stop the reader; shut the bus down if ``shutdown`` (when the link owns it)."""
        self._close_bus(shutdown)


@dataclass
class CycleResult:
    """What one cycle measured and decided (indices 0..5 = leg_1..leg_6)."""

    now_s: float
    forces_n: Tuple[float, ...]
    force_reasons: Tuple[str, ...]
    extension_m: Tuple[float, ...]
    velocity_m_per_s: Tuple[float, ...]
    torque_nm: Tuple[float, ...]
    decision: SafetyDecision
    targets_counts: Tuple[int, ...]
    events: List[str] = field(default_factory=list)


@dataclass
class SenseResult:
    """What the sense phase measured (indices 0..5 = leg_1..leg_6)."""

    now_s: float
    forces_n: Tuple[float, ...]
    force_reasons: Tuple[str, ...]
    complete: bool        # every force frame answering this SYNC had arrived


class LegCanMaster:
    """The CANopen master of the six legs (drives + force sensors) over one or more buses."""

    def __init__(self, links: Sequence[BusLink], sensors: ForceSensorBank,
                 supervisor: LegSafetySupervisor, config: Optional[MasterConfig] = None,
                 owns_buses: bool = False) -> None:
        """
        Create the master; call :meth:`start` once, then :meth:`cycle` every period.

        :param links: the buses; every leg 1..6 on exactly one of them
        :param sensors: the force-sensor decoder
        :param supervisor: the safety supervisor (fed and evaluated every cycle)
        :param owns_buses: shut the buses down in :meth:`close`
        :raises LegCanError: a leg missing or on two buses, an unknown mode
        """
        self.config = config or MasterConfig()
        if self.config.mode not in cia402.MODES:
            raise LegCanError(f'mode must be one of {sorted(cia402.MODES)}')
        seen: Dict[int, BusLink] = {}
        for link in links:
            for leg in link.legs:
                if leg in seen or leg not in LEGS:
                    raise LegCanError(f'leg {leg!r} unknown or on two buses')
                seen[leg] = link
        if sorted(seen) != list(LEGS):
            raise LegCanError(f'legs {sorted(set(LEGS) - set(seen))} are on no bus')
        self.links = list(links)
        self._link_of = seen
        self.sensors = sensors
        self.supervisor = supervisor
        self.owns_buses = owns_buses
        mode = cia402.MODES[self.config.mode]
        writes = self.config.drive_writes() if self.config.configure_drives else ()
        self.drives = {leg: DriveInfo(leg, cia402.DriveStateMachine(
            leg, mode, self.config.enable_timeout_s), config=cia402.SdoConfigurator(
                leg, writes, self.config.sdo_timeout_s, self.config.sdo_retries)
            if writes else None) for leg in LEGS}
        self._sensor_leg = {cia402.HEARTBEAT_BASE + self.config.sensor_node_base + leg: leg
                            for leg in LEGS}
        self._last_sync_s: Optional[float] = None
        self._prev_sync_s: Optional[float] = None
        self._next_heartbeat_s = 0.0
        self._recover = False
        self._nmt_start_pending = False
        self._nmt_sent_s: Dict[Tuple[str, int], float] = {}
        self.cycles = 0
        # The sense phase: the force frames awaited since the last SYNC (guarded by the lock:
        # the reader threads remove from it), whether this SYNC's phase is still due, and the
        # events it saw (reported with the next cycle's).
        self.on_sensed: Optional[Callable[[], None]] = None
        self.sense_notify_errors = 0
        self._force_leg = sensors.frame_ids
        self._sense_lock = threading.Lock()
        self._awaited: Set[int] = set()
        self._sense_due = False
        self._sense_events: List[str] = []
        for link in self.links:
            link.on_frame = self._on_frame
        # Ahead of the tick: the legs commanded since the last write_commands, whether the
        # last tick let the legs move, and the RPDOs written ahead (kept by the tick as its
        # own decision, or replaced by it).
        self._commanded: Set[int] = set()
        self._moving = False
        self.rpdos_ahead = 0
        self.rpdos_ahead_replaced = 0

    # -- requests (called from service callbacks, same thread as cycle) -----------------
    def start(self, now_s: float) -> None:
        """
        Configure every drive, then send NMT start to every node on every bus.

        The configuration runs from :meth:`cycle` in pre-operational (as CANopen masters do);
        NMT start follows once every drive is configured or has failed. Force samples
        therefore flow only once the drives guard themselves.
        """
        self._nmt_start_pending = False
        for drive in self.drives.values():
            if drive.config is not None:
                drive.config.restart()
                self._nmt_start_pending = True
        if not self._nmt_start_pending:
            self._nmt_start_all()
        self._next_heartbeat_s = now_s

    def _nmt_start_all(self) -> None:
        for link in self.links:
            link.send(*cia402.nmt(cia402.NMT_START, 0), self.config.send_timeout_s)

    def command(self, leg: int, velocity_m_per_s: float, now_s: float) -> None:
        """
        Store a velocity command [m/s] of ``leg`` (raises SafetyInputError if bad).

        It goes out at the next tick, or earlier from :meth:`write_commands`.
        """
        self.supervisor.command(leg, velocity_m_per_s, now_s)
        self._commanded.add(leg)

    def write_commands(self, now_s: float) -> int:
        """
        Write the RPDO1 of each leg commanded since the last call, ahead of the tick.

        Only with ``early_rpdo``, while the last tick let the legs move and
        :meth:`LegSafetySupervisor.preview` lets them move now (the same limits as the tick),
        to a drive in operation enabled with the controlword the tick last sent, and once
        per leg and SYNC (a later command waits for the tick: a flood of commands never
        floods the bus). Returns the number of RPDOs written.
        """
        commanded, self._commanded = self._commanded, set()
        if not (commanded and self.config.early_rpdo and self._moving):
            return 0
        velocities = self.supervisor.preview(now_s)
        if velocities is None:
            return 0
        cfg = self.config
        written = 0
        for leg in sorted(commanded):
            drive = self.drives[leg]
            if drive.ahead is not None or not drive.machine.operation_enabled \
                    or drive.last_controlword != cia402.CW_ENABLE_OPERATION:
                continue
            ahead = (drive.last_controlword,
                     int(round(velocities[leg - 1] * cfg.counts_per_metre)))
            if self._link_of[leg].send(*cia402.rpdo1(leg, *ahead), cfg.send_timeout_s):
                drive.ahead = ahead
                written += 1
        self.rpdos_ahead += written
        return written

    def enable(self, enabled: bool, now_s: float) -> Tuple[bool, str]:
        """Request enable/disable; returns the supervisor's (accepted, message)."""
        missing = [f'leg_{leg}' for leg, d in self.drives.items()
                   if d.heartbeat_s is None and d.position_counts is None]
        if enabled and missing:
            return False, f'enable refused: no answer from drives {missing}'
        faulted = [f'leg_{leg}' for leg, d in self.drives.items() if d.in_fault]
        if enabled and faulted:
            return False, f'enable refused: drives {faulted} in fault (call recover)'
        unconfigured = [f'leg_{leg}: {d.config.status}' for leg, d in self.drives.items()
                        if not d.configured and d.config is not None]
        if enabled and unconfigured:
            return False, 'enable refused: drive guards not configured (' + \
                '; '.join(unconfigured) + ')'
        return self.supervisor.set_enabled(enabled, now_s)

    def quick_stop(self, now_s: float) -> None:
        """Quick-stop every drive now."""
        self.supervisor.quick_stop(now_s)

    def recover(self, now_s: float) -> None:
        """Reset faults in the supervisor and the drives (bit-7 edge); stay disabled."""
        self.supervisor.recover(now_s)
        for drive in self.drives.values():
            drive.heartbeat_lost = False
            drive.last_emcy = ''
            drive.machine.error = None
            if drive.config is not None and drive.config.error:
                drive.config.restart()           # try the configuration again
        self._recover = True

    # -- the cycle ------------------------------------------------------------------------
    def cycle(self, now_s: float) -> CycleResult:
        """Run one control cycle at ``now_s`` (monotonic seconds)."""
        cfg = self.config
        events, self._sense_events = self._sense_events, []
        for link in self.links:
            event = link.check(now_s, cfg)
            if event:
                events.append(event)
                if link.up:      # reopened: restart its nodes
                    link.send(*cia402.nmt(cia402.NMT_START, 0), cfg.send_timeout_s)
            for msg in link.take(cfg.max_frames_per_cycle):
                self._dispatch(link, msg, now_s, events)
        forces, reasons = self._feed_forces(now_s)
        # Heartbeats, state-machine errors -> supervisor.
        for leg, drive in self.drives.items():
            if (drive.heartbeat_s is not None and not drive.heartbeat_lost
                    and now_s - drive.heartbeat_s > cfg.heartbeat_timeout_s):
                drive.heartbeat_lost = True
                self.supervisor.heartbeat_lost(leg)
                events.append(f'leg_{leg}: drive heartbeat lost')
            if drive.machine.error:
                self.supervisor.drive_fault(leg, drive.machine.error)
        decision = self.supervisor.evaluate(now_s)
        goal = self._goal(decision)
        targets = []
        for leg, drive in self.drives.items():
            machine = drive.machine
            if goal is not None:
                machine.set_goal(goal, now_s)
            controlword, sdo = machine.step(None, now_s)
            velocity = decision.velocities_m_per_s[leg - 1]
            target = 0
            if machine.operation_enabled and not decision.stop_all:
                target = int(round(velocity * cfg.counts_per_metre))
            link = self._link_of[leg]
            if sdo is not None:
                link.send(*sdo, cfg.send_timeout_s)
            if drive.config is not None:
                silent = drive.config.silent_since_s
                if silent is not None and now_s - silent >= cfg.sdo_silence_retry_s:
                    # A drive that only stayed silent (a stalled host, a late boot) is
                    # configured again by itself; it stays disabled until /legs/enable.
                    drive.config.restart()
                request = drive.config.step(now_s)
                if request is not None:
                    link.send(*request, cfg.send_timeout_s)
            # The tick's decision is what the drive applies at this SYNC: the RPDO written
            # ahead stands only when it is exactly that.
            if drive.ahead != (controlword, target):
                if drive.ahead is not None:
                    self.rpdos_ahead_replaced += 1
                link.send(*cia402.rpdo1(leg, controlword, target), cfg.send_timeout_s)
            drive.ahead = None
            drive.last_target_counts = target
            drive.last_controlword = controlword
            targets.append(target)
        self._moving = not decision.stop_all
        self._commanded.clear()        # the tick sent them: write ahead only newer ones
        if self._recover and all(d.machine.goal != cia402.Goal.FAULT_RESET
                                 for d in self.drives.values()):
            self._recover = False
        if self._nmt_start_pending and not any(
                d.config is not None and d.config.active for d in self.drives.values()):
            self._nmt_start_pending = False
            self._nmt_start_all()
        # Armed before SYNC goes out: an answer can arrive before send() returns.
        with self._sense_lock:
            self._awaited = {fid for fid, leg in self._force_leg.items()
                             if self._link_of[leg].up}
            self._sense_due = True
        for link in self.links:
            link.send(*cia402.sync(), cfg.send_timeout_s)
        self._prev_sync_s, self._last_sync_s = self._last_sync_s, now_s
        if now_s >= self._next_heartbeat_s:
            for link in self.links:
                link.send(*cia402.heartbeat(cfg.master_node_id), cfg.send_timeout_s)
            # Drift-free: the gap between two heartbeats is the period plus at most one cycle.
            self._next_heartbeat_s = max(self._next_heartbeat_s + cfg.master_heartbeat_period_s,
                                         now_s)
        self.cycles += 1
        return CycleResult(
            now_s, tuple(forces), tuple(reasons),
            tuple(d.position_counts / cfg.counts_per_metre if d.position_counts is not None
                  else math.nan for d in self.drives.values()),
            tuple(d.velocity_m_per_s for d in self.drives.values()),
            tuple(d.torque_raw * cfg.rated_torque_nm / 1000.0 for d in self.drives.values()),
            decision, tuple(targets), events)

    @property
    def sense_due(self) -> bool:
        """Return True while the last SYNC's sense phase has not run yet."""
        return self._sense_due

    def sense(self, now_s: float) -> Optional[SenseResult]:
        """
        Run the sense phase of the last SYNC: take the frames, feed sensors and supervisor.

        Returns None when this SYNC's phase already ran (the trigger and the fallback both
        call it) or before the first cycle. Decides nothing: the next :meth:`cycle` judges
        every rule again and writes the RPDOs.
        """
        with self._sense_lock:
            if not self._sense_due:
                return None
            self._sense_due = False
            complete = not self._awaited
            self._awaited = set()
        for link in self.links:
            for msg in link.take(self.config.max_frames_per_cycle):
                self._dispatch(link, msg, now_s, self._sense_events)
        forces, reasons = self._feed_forces(now_s)
        return SenseResult(now_s, tuple(forces), tuple(reasons), complete)

    def _on_frame(self, msg: can.Message) -> None:
        # Reader thread: the last awaited force frame of this SYNC wakes the sense phase.
        cob = msg.arbitration_id
        if cob not in self._force_leg or msg.is_error_frame or msg.is_extended_id \
                or msg.is_remote_frame:
            return
        with self._sense_lock:
            awaited = self._awaited
            if cob not in awaited:
                return
            awaited.discard(cob)
            if awaited:
                return
        notify = self.on_sensed
        if notify is None:
            return
        try:
            notify()
        except Exception:  # noqa: B902 - a failed wake-up must not kill the reader
            # The caller's fallback deadline runs the phase instead.
            self.sense_notify_errors += 1

    def _feed_forces(self, now_s: float) -> Tuple[List[float], List[str]]:
        """Feed every leg's force reading to the supervisor; return forces and reasons."""
        forces, reasons = [], []
        for leg in LEGS:
            reading = self.sensors.reading(leg, now_s)
            self.supervisor.force_sample(leg, reading.valid, reading.stamp_s
                                         if reading.stamp_s is not None else now_s,
                                         reading.force_n if reading.valid else None,
                                         reason=reading.reason)
            forces.append(reading.force_n if reading.valid else math.nan)
            reasons.append(reading.reason)
        return forces, reasons

    def _goal(self, decision: SafetyDecision) -> Optional[cia402.Goal]:
        if decision.quick_stop:
            return cia402.Goal.QUICK_STOP
        if self._recover:
            return cia402.Goal.FAULT_RESET
        if self.supervisor.stopping:
            return None           # keep the drives as they are, target 0 (then quick stop)
        if decision.stop_all:
            return cia402.Goal.OFF
        return cia402.Goal.ENABLE

    def _dispatch(self, link: BusLink, msg: can.Message, now_s: float,
                  events: List[str]) -> None:
        stats = link.stats
        if msg.is_error_frame:
            stats.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                stats.bus_off += 1
                link.fail('bus-off', now_s, self.config)
                events.append(f'bus {link.name}: bus-off')
            return
        # Plausibility: the legs' devices send 11-bit data frames only. A 29-bit or remote
        # frame must never be decoded as a PDO, a heartbeat or a force sample.
        if msg.is_extended_id:
            stats.extended_frames += 1
            return
        if msg.is_remote_frame:
            stats.remote_frames += 1
            return
        stats.frames_received += 1
        data = bytes(msg.data)
        stats.bits_received += frame_bits(len(data))
        cob = msg.arbitration_id
        leg = self.sensors.handle(cob, data, now_s)
        if leg is not None:
            return
        function, node = cob & 0x780, cob & 0x7F
        drive = self.drives.get(node) if self._link_of.get(node) is link else None
        if drive is not None:
            try:
                self._drive_frame(drive, function, data, now_s, link, events)
            except cia402.CanOpenError as exc:
                stats.last_error = f'leg_{node}: {exc}'
            return
        sensor_leg = self._sensor_leg.get(cob)
        if sensor_leg is not None and len(data) == 1 and data[0] in (
                cia402.HB_BOOTUP, cia402.HB_PRE_OPERATIONAL):
            self._restart_node(link, self.config.sensor_node_base + sensor_leg, now_s)

    def _drive_frame(self, drive: DriveInfo, function: int, data: bytes, now_s: float,
                     link: BusLink, events: List[str]) -> None:
        leg = drive.leg
        if function == cia402.TPDO1_BASE:
            statusword, position, torque = cia402.decode_tpdo1(data)
            sync_s = self._prev_sync_s if self._last_sync_s is None else self._last_sync_s
            if drive.position_counts is not None and sync_s is not None \
                    and drive.tpdo_sync_s is not None and sync_s > drive.tpdo_sync_s:
                drive.velocity_m_per_s = ((position - drive.position_counts)
                                          / self.config.counts_per_metre
                                          / (sync_s - drive.tpdo_sync_s))
            drive.position_counts, drive.torque_raw, drive.tpdo_sync_s = \
                position, torque, sync_s
            drive.machine.statusword = statusword
            drive.machine.state = cia402.state_of(statusword)
            self.supervisor.rod_position(leg, position / self.config.counts_per_metre)
            fault = bool(statusword & cia402.SW_FAULT)
            if fault and not drive.in_fault:     # latch on the edge, not on every frame
                self.supervisor.drive_fault(leg, f'statusword 0x{statusword:04X} fault')
                events.append(f'leg_{leg}: drive in fault')
            drive.in_fault = fault
        elif function == cia402.EMCY_BASE:
            message = cia402.decode_emcy(data)
            drive.emcy_count += 1
            if not message.is_reset:
                drive.last_emcy = message.text
                self.supervisor.drive_fault(leg, message.text)
                events.append(f'leg_{leg}: {message.text}')
        elif function == cia402.HEARTBEAT_BASE:
            state = cia402.decode_heartbeat(data)
            previous = drive.nmt_state
            drive.nmt_state, drive.heartbeat_s = state, now_s
            if state in (cia402.HB_BOOTUP, cia402.HB_PRE_OPERATIONAL):
                if state == cia402.HB_BOOTUP and previous is not None:
                    self.supervisor.drive_fault(leg, 'drive rebooted')
                    events.append(f'leg_{leg}: drive rebooted')
                if state == cia402.HB_BOOTUP and drive.config is not None:
                    drive.config.restart()    # a reboot forgets the guards: write them again
                self._restart_node(link, leg, now_s)
        elif function == cia402.SDO_TX_BASE:
            drive.machine.on_sdo_response(data)
            if drive.config is not None:
                drive.config.on_reply(data)

    def _restart_node(self, link: BusLink, node: int, now_s: float) -> None:
        key = (link.name, node)
        if now_s - self._nmt_sent_s.get(key, -1e9) >= 0.05:
            self._nmt_sent_s[key] = now_s
            link.send(*cia402.nmt(cia402.NMT_START, node), self.config.send_timeout_s)

    # -- reporting ------------------------------------------------------------------------
    def bus_load(self, elapsed_s: float) -> Dict[str, float]:
        """Return each bus's load estimate (frames sent + received, worst-case stuffing)."""
        out = {}
        for link in self.links:
            bits = link.stats.bits_sent + link.stats.bits_received
            out[link.name] = bits / max(elapsed_s, 1e-9) / self.config.bitrate
        return out

    def close(self) -> None:
        """
        Stop every drive, stop the readers, release owned buses.

        Zero target velocity with quick stop (and SYNC), then, after ``close_stop_time_s``
        of ramp (the master heartbeat kept going meanwhile), disable voltage (and SYNC).
        Bounded: at most a few send time-outs plus ``close_stop_time_s``.
        """
        cfg = self.config
        for leg in self.drives:
            self._link_of[leg].send(*cia402.rpdo1(leg, cia402.CW_QUICK_STOP, 0),
                                    cfg.send_timeout_s)
        for link in self.links:
            link.send(*cia402.sync(), cfg.send_timeout_s)
        end_s = time.monotonic() + max(0.0, cfg.close_stop_time_s)
        while time.monotonic() < end_s:
            for link in self.links:
                link.send(*cia402.heartbeat(cfg.master_node_id), cfg.send_timeout_s)
            time.sleep(max(0.0, min(0.02, end_s - time.monotonic())))
        for leg in self.drives:
            self._link_of[leg].send(*cia402.rpdo1(leg, cia402.CW_DISABLE_VOLTAGE, 0),
                                    cfg.send_timeout_s)
        for link in self.links:
            link.send(*cia402.sync(), cfg.send_timeout_s)
            link.close(shutdown=self.owns_buses)


def monotonic_s() -> float:
    """Return the master's clock (time.monotonic)."""
    return time.monotonic()
