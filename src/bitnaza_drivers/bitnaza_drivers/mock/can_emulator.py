r"""
An emulator of the legs' CAN devices: six CiA 402 drives and six force sensors.

No ROS import. :class:`LegCanEmulator` runs on any python-can bus (``virtual`` in one
process) or on :class:`SlcanPtyBus`, the adapter side of an slcan link over a pseudo-terminal
(it acknowledges every frame with ``z\r`` like a real adapter), so the driver can use
python-can's ``slcan`` interface on the pty's slave end from another thread or process.

Drives (node = leg): NMT, boot-up and heartbeat producer, the 402 state machine driven by the
controlword (RPDOs applied at SYNC), CSV or PV (mode written by SDO 0x6060), rod kinematics
with speed and stroke limits, TPDO1 on SYNC, EMCY on faults, and an object dictionary served
by expedited SDO download and upload: 0x1016:1 heartbeat consumer ((node << 16) | time_ms),
0x1017 producer heartbeat, 0x6007 abort-connection option, 0x6060 mode, and the
manufacturer area 0x2000-0x5FFF (any value stored, for vendor guards such as an RPDO timeout);
read-only: identity 0x1018:0-4, error register 0x1001 (bit 0 in fault, bit 4 after a lost
master) and the device name 0x1008 (a segmented upload). Unknown objects are aborted with
0x06020000, unknown sub-indices of a known object with 0x06090011, writes to read-only
objects with 0x06010002.
The consumer, as on a real drive, is active once 0x1016 is written (``consumer='configured'``,
the default; ``'on'``: active from power-on with ``consumer_time_s``; ``'off'``: never). On
expiry the drive sends EMCY 0x8130 and, if operation is enabled, reacts as 0x6007 says: 3
quick stop (ramp to zero, then fault), 2 disable voltage, 1 fault, 0 nothing. A reboot (NMT
reset) forgets the configuration. Sensors (node 0x10 + leg): the DBC frame on every SYNC with
a rolling counter and a little noise (``force_noise_n``, as a live load cell has).

Standalone (``python -m bitnaza_drivers.mock.can_emulator``) it serves an slcan pty, can write its
drives' state to a JSON status file for tests in other processes (``--status-file``) and ends
cleanly on SIGTERM, SIGINT and SIGHUP, removing its pty link.

A physics simulation can own the rods: construct with ``external_kinematics=True``, read
:meth:`LegCanEmulator.target_velocity_m_per_s` and call
:meth:`LegCanEmulator.set_rod_state` every step; without it the emulator integrates the
commanded velocity between SYNCs. Forces come from :meth:`LegCanEmulator.set_force` or a
``force_source(leg, t_s) -> N`` callable.
"""
import argparse
import json
import math
import os
import random
import signal
import sys
import threading
import time
from typing import Callable, Dict, Iterable, List, Optional, Tuple

import can

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.cia402 import State
from bitnaza_drivers.legs.force_sensor import default_dbc_path, ForceSensorBank
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus
from bitnaza_msgs_py import contract, robot

CONSUMER_MODES = ('on', 'configured', 'off')
EMCY_HEARTBEAT = 0x8130
# Object dictionary defaults after power-on or reset: (index, sub) -> (value, size).
OD_DEFAULTS: Dict[Tuple[int, int], Tuple[int, int]] = {
    (cia402.OD_CONSUMER_HEARTBEAT, 0): (1, 1),
    (cia402.OD_CONSUMER_HEARTBEAT, 1): (0, 4),
    (cia402.OD_PRODUCER_HEARTBEAT, 0): (100, 2),
    (cia402.OD_ABORT_CONNECTION_OPTION, 0): (cia402.ABORT_FAULT, 2),
    (cia402.OD_MODES_OF_OPERATION, 0): (cia402.MODE_CYCLIC_SYNC_VELOCITY, 1),
}
# Read-only objects served by SDO upload: identity 0x1018 (sub 0 = 4 entries), error
# register 0x1001 (from the drive's state) and the device name 0x1008 (segmented).
EMULATOR_VENDOR_ID = 0x00000B17
EMULATOR_PRODUCT_CODE = 0x04020001
EMULATOR_REVISION = 0x00010003
EMULATOR_DEVICE_NAME = 'BITNAZA emulated CiA 402 cylinder'
READ_ONLY_OBJECTS = (cia402.OD_IDENTITY, cia402.OD_ERROR_REGISTER, cia402.OD_DEVICE_NAME)


class EmulatedDrive:
    """One CiA 402 electric cylinder."""

    def __init__(self, node: int, counts_per_metre: float = 1e6,
                 max_velocity_m_per_s: float = 0.2, stroke_m: Tuple[float, float] = robot.STROKE_M,
                 extension_m: float = 0.08, acceleration_m_per_s2: float = 2.0) -> None:
        """Create a drive in NMT pre-operational, switch on disabled."""
        self.node = node
        self.counts_per_metre = counts_per_metre
        self.max_velocity_m_per_s = max_velocity_m_per_s
        self.stroke_m = stroke_m
        self.acceleration_m_per_s2 = acceleration_m_per_s2
        self.extension_m = extension_m
        self.velocity_m_per_s = 0.0
        self.torque_raw = 0
        self.state = State.SWITCH_ON_DISABLED
        self.nmt = cia402.HB_PRE_OPERATIONAL
        self.mode = cia402.MODE_CYCLIC_SYNC_VELOCITY
        self.controlword = 0
        self._pending: Optional[Tuple[int, int]] = None
        self.target_counts = 0
        self.heartbeat_enabled = True
        self.silent = False
        self.fault_code = 0
        self.rpdo_count = 0
        self.od: Dict[Tuple[int, int], Tuple[int, int]] = dict(OD_DEFAULTS)
        self.sdo_refused: Dict[Tuple[int, int], int] = {}   # (index, sub) -> abort code
        self.sdo_silent = False
        self.readback_offset = 0
        self.identity = (EMULATOR_VENDOR_ID, EMULATOR_PRODUCT_CODE, EMULATOR_REVISION,
                         0x00C0FFEE + node)
        self.device_name = EMULATOR_DEVICE_NAME.encode()
        # The segmented upload in progress: (index, sub, data, offset, next toggle).
        self.upload: Optional[Tuple[int, int, bytes, int, int]] = None
        # Heartbeat consumer: active when consumer_time_s > 0; counting from the first
        # master heartbeat seen after it was armed.
        self.consumer_time_s = 0.0
        self.consumer_node = 0
        self.master_hb_s: Optional[float] = None
        self.consumer_expired = False
        self.pending_fault = 0            # fault to enter once a quick stop has ended
        self.quick_stop_started_s: Optional[float] = None
        # What tests read: when and why the drive stopped, what the master sent.
        self.stop_s: Optional[float] = None
        self.stop_reason = ''
        self.quick_stop_cw_s: Optional[float] = None
        self.disable_cw_s: Optional[float] = None
        self.enabled_s: Optional[float] = None
        self.motion_s: Optional[float] = None     # last kinematics step

    def reset_od(self) -> None:
        """Forget the SDO configuration (power-on or NMT reset)."""
        self.od = dict(OD_DEFAULTS)
        self.mode = cia402.MODE_CYCLIC_SYNC_VELOCITY
        self.consumer_time_s = 0.0
        self.consumer_node = 0
        self.master_hb_s = None
        self.consumer_expired = False

    @property
    def target_velocity_m_per_s(self) -> float:
        """Return the velocity the drive is trying to reach now [m/s]."""
        if self.state == State.OPERATION_ENABLED:
            v = self.target_counts / self.counts_per_metre
            return max(-self.max_velocity_m_per_s, min(self.max_velocity_m_per_s, v))
        return 0.0

    @property
    def error_register(self) -> int:
        """Return 0x1001: bit 0 generic in fault, bit 4 communication after a lost master."""
        register = 0
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) or self.fault_code:
            register |= 0x01
        if self.consumer_expired:
            register |= 0x10
        return register

    def read_only_object(self, index: int, sub: int) -> Optional[Tuple[int, int]]:
        """Return (value, size) of a read-only integer object, None if there is none."""
        if index == cia402.OD_IDENTITY:
            if sub == 0:
                return len(self.identity), 1
            if 1 <= sub <= len(self.identity):
                return self.identity[sub - 1], 4
        elif index == cia402.OD_ERROR_REGISTER and sub == 0:
            return self.error_register, 1
        return None

    def has_index(self, index: int) -> bool:
        """Return True if the object dictionary has any sub-index of ``index``."""
        return index in READ_ONLY_OBJECTS or any(i == index for i, _ in self.od)

    @property
    def statusword(self) -> int:
        """Return the drive's statusword, bit 11 set at a stroke end."""
        sw = cia402.STATUSWORDS[self.state]
        if self.extension_m <= self.stroke_m[0] or self.extension_m >= self.stroke_m[1]:
            sw |= cia402.SW_INTERNAL_LIMIT
        return sw

    def on_rpdo(self, data: bytes) -> None:
        """Buffer RPDO1 (applied at the next SYNC)."""
        self._pending = cia402.decode_rpdo1(data)
        self.rpdo_count += 1

    def apply_pending(self) -> None:
        """Apply the buffered RPDO: controlword transitions and target velocity."""
        if self._pending is None:
            return
        cw, target = self._pending
        self._pending = None
        previous, self.controlword = self.controlword, cw
        self.target_counts = target
        s = self.state
        if s == State.FAULT:
            if cw & 0x80 and not previous & 0x80 and not self.fault_code:
                self.state = State.SWITCH_ON_DISABLED
            return
        if cw & 0x80:
            return
        now_s = time.monotonic()
        if cw & 0x06 == 0x02 and self.quick_stop_cw_s is None and s in (
                State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            self.quick_stop_cw_s = now_s
        if cw & 0x02 == 0 and s != State.SWITCH_ON_DISABLED and self.disable_cw_s is None:
            self.disable_cw_s = now_s
        if cw & 0x02 == 0:                          # disable voltage
            self.state = State.SWITCH_ON_DISABLED
        elif cw & 0x06 == 0x02:                     # quick stop
            self.state = State.QUICK_STOP_ACTIVE if s == State.OPERATION_ENABLED \
                else (State.SWITCH_ON_DISABLED if s != State.QUICK_STOP_ACTIVE else s)
        elif cw & 0x07 == 0x06:                     # shutdown
            if s in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED,
                     State.READY_TO_SWITCH_ON):
                self.state = State.READY_TO_SWITCH_ON
        elif cw & 0x0F == 0x07:                     # switch on / disable operation
            if s in (State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED, State.SWITCHED_ON):
                self.state = State.SWITCHED_ON
        elif cw & 0x0F == 0x0F:                     # enable operation
            if s in (State.SWITCHED_ON, State.QUICK_STOP_ACTIVE, State.OPERATION_ENABLED) \
                    and not self.pending_fault:
                if s != State.OPERATION_ENABLED:
                    self.enabled_s = now_s
                    self.stop_s, self.stop_reason = None, ''
                    self.quick_stop_cw_s = self.disable_cw_s = None
                self.state = State.OPERATION_ENABLED

    def integrate(self, dt_s: float) -> None:
        """Advance the rod by ``dt_s`` (used when no external physics owns it)."""
        dt_s = max(0.0, min(dt_s, 0.1))
        target = self.target_velocity_m_per_s
        if self.state == State.OPERATION_ENABLED and self.mode == cia402.MODE_PROFILE_VELOCITY:
            step = self.acceleration_m_per_s2 * dt_s
            target = self.velocity_m_per_s + max(-step, min(step, target - self.velocity_m_per_s))
        elif self.state == State.QUICK_STOP_ACTIVE:
            step = 4.0 * self.acceleration_m_per_s2 * dt_s
            target = self.velocity_m_per_s - max(-step, min(step, self.velocity_m_per_s))
        self.velocity_m_per_s = target
        self.extension_m += target * dt_s
        low, high = self.stroke_m
        if self.extension_m <= low or self.extension_m >= high:
            self.extension_m = max(low, min(high, self.extension_m))
            self.velocity_m_per_s = 0.0

    def fault(self, code: int) -> None:
        """Enter FAULT with error ``code`` (the EMCY is sent by the emulator)."""
        self.fault_code = code
        self.pending_fault = 0
        self.state = State.FAULT
        self.velocity_m_per_s = 0.0

    def lose_master(self, now_s: float) -> None:
        """React to the expiry of the heartbeat consumer as 0x6007 says."""
        option = self.od[(cia402.OD_ABORT_CONNECTION_OPTION, 0)][0]
        if option >= 0x8000:
            option -= 0x10000
        if self.state != State.OPERATION_ENABLED or option == cia402.ABORT_NO_ACTION:
            return
        self.stop_s = now_s
        if option == cia402.ABORT_QUICK_STOP:
            self.state = State.QUICK_STOP_ACTIVE
            self.pending_fault = EMCY_HEARTBEAT
            self.quick_stop_started_s = now_s
            self.stop_reason = 'heartbeat consumer: quick stop'
        elif option == cia402.ABORT_DISABLE_VOLTAGE:
            self.state = State.SWITCH_ON_DISABLED
            self.velocity_m_per_s = 0.0
            self.stop_reason = 'heartbeat consumer: disable voltage'
        else:
            self.fault(EMCY_HEARTBEAT)
            self.stop_reason = 'heartbeat consumer: fault'

    def finish_quick_stop(self, now_s: float) -> None:
        """Enter the pending fault once the quick-stop ramp has ended (or 0.5 s passed)."""
        if self.pending_fault and self.state == State.QUICK_STOP_ACTIVE and (
                abs(self.velocity_m_per_s) < 1e-9 or self.quick_stop_started_s is None
                or now_s - self.quick_stop_started_s > 0.5):
            self.fault(self.pending_fault)

    def tpdo(self) -> cia402.Frame:
        """Return TPDO1 with the present state."""
        return cia402.tpdo1(self.node, self.statusword,
                            int(round(self.extension_m * self.counts_per_metre)), self.torque_raw)


class EmulatedForceSensor:
    """One load-cell amplifier answering SYNC."""

    def __init__(self, leg: int, node: int) -> None:
        """Create a sensor of ``leg`` at CANopen node ``node`` (pre-operational)."""
        self.leg = leg
        self.node = node
        self.force_n = 0.0
        self.status: Dict[str, int] = {}
        self.counter = 0
        self.frozen = False
        self.silent = False
        self.stuck_n: Optional[float] = None    # a dead bridge: one value, counter moving
        self.nmt = cia402.HB_PRE_OPERATIONAL
        self.noise = random.Random(node)


class LegCanEmulator:
    """Six drives and six force sensors on one python-can bus."""

    def __init__(self, bus: can.BusABC, dbc_path: Optional[str] = None,
                 legs: Iterable[int] = contract.LEG_NUMBERS, counts_per_metre: float = 1e6,
                 heartbeat_period_s: float = 0.1, master_node_id: int = 0x7F,
                 master_heartbeat_timeout_s: float = 0.0,
                 force_source: Optional[Callable[[int, float], float]] = None,
                 external_kinematics: bool = False, sensor_node_base: int = 0x10,
                 max_velocity_m_per_s: float = 0.2, extension_m: float = 0.08,
                 consumer: str = 'configured', consumer_time_s: float = 0.15,
                 force_noise_n: float = 0.05) -> None:
        """
        Create the devices; :meth:`start` runs them on a thread of their own.

        :param bus: the python-can bus the emulator speaks on (it does not own it)
        :param dbc_path: force frame layout (default: the package's legs.dbc)
        :param legs: the legs emulated on this bus
        :param master_heartbeat_timeout_s: > 0: the consumer is on from power-on with this
            time (the older spelling of ``consumer='on', consumer_time_s=...``)
        :param force_source: ``f(leg, t_s) -> force [N]``, overrides :meth:`set_force`
        :param external_kinematics: True: rods only move through :meth:`set_rod_state`
        :param consumer: heartbeat consumer: 'configured' (on once 0x1016 is written, as a
            real drive), 'on' (from power-on, ``consumer_time_s``) or 'off' (never)
        :param consumer_time_s: consumer time of ``consumer='on'`` before configuration
        :param force_noise_n: standard deviation of the sensors' noise [N] (0: none)
        """
        if master_heartbeat_timeout_s > 0:
            consumer, consumer_time_s = 'on', master_heartbeat_timeout_s
        if consumer not in CONSUMER_MODES:
            raise ValueError(f'consumer must be one of {CONSUMER_MODES}, got {consumer!r}')
        self.consumer = consumer
        self.consumer_time_s = float(consumer_time_s)
        self.force_noise_n = float(force_noise_n)
        self.bus = bus
        self.legs = tuple(legs)
        self.sensors_dbc = ForceSensorBank(dbc_path or default_dbc_path(), self.legs)
        self.drives = {leg: EmulatedDrive(leg, counts_per_metre,
                                          max_velocity_m_per_s=max_velocity_m_per_s,
                                          extension_m=extension_m) for leg in self.legs}
        self.sensors = {leg: EmulatedForceSensor(leg, sensor_node_base + leg)
                        for leg in self.legs}
        self.heartbeat_period_s = heartbeat_period_s
        self.master_node_id = master_node_id
        self.force_source = force_source
        self.external_kinematics = external_kinematics
        self.sync_count = 0
        self.received: List[can.Message] = []     # RPDOs kept for tests (bounded)
        self._lock = threading.RLock()
        self._last_sync_s: Optional[float] = None
        self._next_hb_s = 0.0
        self._master_hb_s: Optional[float] = None
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        for drive in self.drives.values():
            self._power_on(drive)

    def _power_on(self, drive: EmulatedDrive) -> None:
        drive.reset_od()
        if self.consumer == 'on':
            drive.consumer_time_s = self.consumer_time_s
            drive.consumer_node = self.master_node_id

    # -- public API for tests and physics simulations ----------------------------------
    def set_force(self, leg: int, force_n: float) -> None:
        """Set the force [N] leg ``leg``'s sensor reports (compression positive)."""
        self.sensors[leg].force_n = float(force_n)

    def set_sensor_status(self, leg: int, **bits: int) -> None:
        """Set status signals of a sensor, e.g. ``status_over_range=1`` (0 clears)."""
        self.sensors[leg].status.update(bits)

    def freeze_counter(self, leg: int, frozen: bool = True) -> None:
        """Freeze (or unfreeze) a sensor's rolling counter."""
        self.sensors[leg].frozen = frozen

    def stick_sensor(self, leg: int, force_n: Optional[float]) -> None:
        """Make a sensor repeat ``force_n`` exactly, counter still moving (None: live again)."""
        self.sensors[leg].stuck_n = None if force_n is None else float(force_n)

    def silence_sensor(self, leg: int, silent: bool = True) -> None:
        """Stop (or resume) a sensor's frames."""
        self.sensors[leg].silent = silent

    def inject_drive_fault(self, leg: int, code: int = 0x2310) -> None:
        """Put a drive in FAULT and send its EMCY (default 0x2310 over-current)."""
        with self._lock:
            self.drives[leg].fault(code)
            self._send(*cia402.emcy(leg, code, 0x03))

    def clear_drive_fault(self, leg: int) -> None:
        """Remove the fault condition (the master must still reset with the bit-7 edge)."""
        self.drives[leg].fault_code = 0

    def refuse_sdo(self, leg: int, index: int, subindex: int = 0,
                   code: int = 0x08000020) -> None:
        """Make drive ``leg`` abort every SDO transfer of one object (tests)."""
        self.drives[leg].sdo_refused[(index, subindex)] = code

    def reboot(self, leg: int) -> None:
        """Reboot drive ``leg``: configuration lost, switch on disabled, boot-up frame."""
        with self._lock:
            drive = self.drives[leg]
            self._power_on(drive)
            drive.state = State.SWITCH_ON_DISABLED
            drive.nmt = cia402.HB_PRE_OPERATIONAL
            drive.fault_code = drive.pending_fault = 0
            self._send(*cia402.heartbeat(leg, cia402.HB_BOOTUP))

    def inject_heartbeat_loss(self, leg: int, lost: bool = True) -> None:
        """Stop (or resume) a drive's heartbeat; ``lost`` also silences its TPDOs."""
        self.drives[leg].heartbeat_enabled = not lost
        self.drives[leg].silent = lost

    def target_velocity_m_per_s(self, leg: int) -> float:
        """Return the rod velocity drive ``leg`` is commanded to now [m/s] (0 unless enabled)."""
        return self.drives[leg].target_velocity_m_per_s

    def set_rod_state(self, leg: int, extension_m: float, velocity_m_per_s: float) -> None:
        """Set the rod state from an external simulation (reported in the next TPDO1)."""
        drive = self.drives[leg]
        drive.extension_m = float(extension_m)
        drive.velocity_m_per_s = float(velocity_m_per_s)

    def rod_extension_m(self, leg: int) -> float:
        """Return the rod extension of drive ``leg`` [m]."""
        return self.drives[leg].extension_m

    def drive_state(self, leg: int) -> State:
        """Return the 402 state of drive ``leg``."""
        return self.drives[leg].state

    def last_rpdo(self, leg: int) -> Optional[Tuple[int, int]]:
        """Return the last (controlword, target counts) applied by drive ``leg``."""
        drive = self.drives[leg]
        return drive.controlword, drive.target_counts

    def od_value(self, leg: int, index: int, subindex: int = 0) -> Optional[int]:
        """Return the value of an object of drive ``leg`` (None if it does not exist)."""
        entry = self.drives[leg].od.get((index, subindex))
        return None if entry is None else entry[0]

    def status(self) -> Dict[str, object]:
        """Return the drives' state for tests in other processes (JSON-able)."""
        with self._lock:
            drives = {}
            for leg, d in self.drives.items():
                drives[str(leg)] = {
                    'state': d.state.value, 'nmt': d.nmt, 'controlword': d.controlword,
                    'target_counts': d.target_counts, 'extension_m': d.extension_m,
                    'velocity_m_per_s': d.velocity_m_per_s, 'fault_code': d.fault_code,
                    'consumer_time_s': d.consumer_time_s, 'master_hb_s': d.master_hb_s,
                    'stop_s': d.stop_s, 'stop_reason': d.stop_reason,
                    'quick_stop_cw_s': d.quick_stop_cw_s, 'disable_cw_s': d.disable_cw_s,
                    'enabled_s': d.enabled_s, 'rpdos': d.rpdo_count,
                    'abort_connection_option': d.od[(cia402.OD_ABORT_CONNECTION_OPTION, 0)][0]}
            return {'monotonic_s': time.monotonic(), 'pid': os.getpid(),
                    'sync_count': self.sync_count, 'drives': drives}

    def write_status(self, path: str) -> None:
        """Write :meth:`status` to ``path`` atomically (rename of a temporary file)."""
        tmp = f'{path}.tmp'
        with open(tmp, 'w') as f:
            json.dump(self.status(), f)
        os.replace(tmp, path)

    # -- running --------------------------------------------------------------------------
    def start(self) -> 'LegCanEmulator':
        """Send the boot-ups and start the receive/heartbeat thread."""
        for leg in self.legs:
            self._send(*cia402.heartbeat(leg, cia402.HB_BOOTUP))
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name='leg-can-emulator',
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (the bus stays open: its owner shuts it down)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> 'LegCanEmulator':
        """Start on entering a ``with`` block."""
        return self.start()

    def __exit__(self, *exc) -> None:
        """Stop on leaving the ``with`` block."""
        self.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                # Short: the consumer is checked between frames (a cycle's resolution).
                msg = self.bus.recv(0.002)
            except (can.CanError, OSError, ValueError):
                time.sleep(0.01)
                continue
            # Everything already queued first (after a stall of this thread, the master's
            # last heartbeat may be waiting): only then judge the consumer.
            count = 0
            while msg is not None:
                self.process(msg, time.monotonic())
                count += 1
                if count >= 256:
                    break
                try:
                    msg = self.bus.recv(0.0)
                except (can.CanError, OSError, ValueError):
                    break
            self.tick(time.monotonic())

    def tick(self, now_s: float) -> None:
        """Produce heartbeats and watch the master's heartbeat (call often)."""
        with self._lock:
            if now_s >= self._next_hb_s:
                self._next_hb_s = now_s + self.heartbeat_period_s
                for drive in self.drives.values():
                    if drive.heartbeat_enabled:
                        self._send(*cia402.heartbeat(drive.node, drive.nmt))
            for leg, drive in self.drives.items():
                if drive.state == State.QUICK_STOP_ACTIVE and not self.external_kinematics \
                        and drive.motion_s is not None:
                    # The drive ramps down on its own clock, with or without SYNC.
                    drive.integrate(now_s - drive.motion_s)
                    drive.motion_s = now_s
                drive.finish_quick_stop(now_s)
                if drive.consumer_time_s <= 0 or drive.master_hb_s is None \
                        or drive.consumer_expired:
                    continue
                if now_s - drive.master_hb_s > drive.consumer_time_s:
                    drive.consumer_expired = True
                    drive.lose_master(now_s)
                    self._send(*cia402.emcy(leg, EMCY_HEARTBEAT, 0x11))

    def process(self, msg: can.Message, now_s: float) -> None:
        """React to one frame from the master."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        cob, data = msg.arbitration_id, bytes(msg.data)
        with self._lock:
            try:
                if cob == cia402.NMT_ID and len(data) == 2:
                    self._nmt(data[0], data[1])
                elif cob == cia402.SYNC_ID:
                    self._sync(now_s)
                elif cob & 0x780 == cia402.HEARTBEAT_BASE and len(data) == 1:
                    self._master_hb(cob & 0x7F, now_s)
                elif cob & 0x780 == cia402.RPDO1_BASE and (cob & 0x7F) in self.drives:
                    drive = self.drives[cob & 0x7F]
                    if drive.nmt == cia402.HB_OPERATIONAL:
                        drive.on_rpdo(data)
                        if len(self.received) < 100_000:
                            self.received.append(msg)
                elif cob & 0x780 == cia402.SDO_RX_BASE and (cob & 0x7F) in self.drives:
                    self._sdo(self.drives[cob & 0x7F], data, now_s)
            except cia402.CanOpenError:
                pass        # a malformed frame from the master is ignored, like a device

    def _nmt(self, command: int, node: int) -> None:
        targets = [d for d in self.drives.values() if node in (0, d.node)]
        sensors = [s for s in self.sensors.values() if node in (0, s.node)]
        for dev in targets + sensors:
            if command == cia402.NMT_START:
                dev.nmt = cia402.HB_OPERATIONAL
            elif command == cia402.NMT_STOP:
                dev.nmt = cia402.HB_STOPPED
            elif command == cia402.NMT_PRE_OPERATIONAL:
                dev.nmt = cia402.HB_PRE_OPERATIONAL
            elif command in (cia402.NMT_RESET_NODE, cia402.NMT_RESET_COMMUNICATION):
                dev.nmt = cia402.HB_PRE_OPERATIONAL
                if isinstance(dev, EmulatedDrive):
                    if command == cia402.NMT_RESET_NODE:
                        self._power_on(dev)
                    dev.state = State.SWITCH_ON_DISABLED
                    self._send(*cia402.heartbeat(dev.node, cia402.HB_BOOTUP))

    def _master_hb(self, node: int, now_s: float) -> None:
        for drive in self.drives.values():
            if drive.consumer_time_s > 0 and node == drive.consumer_node:
                drive.master_hb_s = now_s
                drive.consumer_expired = False

    def _sdo(self, drive: EmulatedDrive, data: bytes, now_s: float) -> None:
        command, index, sub, value = cia402.decode_sdo_request(data)
        node = drive.node
        if drive.sdo_silent:
            return
        if (index, sub) in drive.sdo_refused:
            self._send(*cia402.sdo_abort(node, index, sub, drive.sdo_refused[(index, sub)]))
            return
        if command & 0xEF == 0x60 and data[1:] == b'\0' * 7 and drive.upload is not None:
            self._upload_segment(drive, (command >> 4) & 1)
            return
        drive.upload = None
        known = (index, sub) in drive.od or 0x2000 <= index <= 0x5FFF
        if command == 0x40:                                  # upload (read)
            self._upload(drive, index, sub)
            return
        if index in READ_ONLY_OBJECTS:
            code = cia402.SDO_ABORT_READ_ONLY if value is not None \
                else cia402.SDO_ABORT_UNKNOWN_COMMAND
            self._send(*cia402.sdo_abort(node, index, sub, code))
            return
        if value is None:
            self._send(*cia402.sdo_abort(node, index, sub, cia402.SDO_ABORT_UNKNOWN_COMMAND))
            return
        if not known:
            self._send(*cia402.sdo_abort(node, index, sub, cia402.SDO_ABORT_NO_OBJECT))
            return
        size = 4 - ((command >> 2) & 0x3)
        if index == cia402.OD_MODES_OF_OPERATION:
            if value not in (cia402.MODE_PROFILE_VELOCITY, cia402.MODE_CYCLIC_SYNC_VELOCITY):
                self._send(*cia402.sdo_abort(node, index, sub, cia402.SDO_ABORT_VALUE_RANGE))
                return
            drive.mode = value
        elif index == cia402.OD_PRODUCER_HEARTBEAT:
            self.heartbeat_period_s = max(0.01, value / 1000.0)
        elif index == cia402.OD_ABORT_CONNECTION_OPTION:
            signed = value - 0x10000 if size == 2 and value >= 0x8000 else value
            if not -1 <= signed <= 3:
                self._send(*cia402.sdo_abort(node, index, sub, cia402.SDO_ABORT_VALUE_RANGE))
                return
        elif index == cia402.OD_CONSUMER_HEARTBEAT:
            if sub != 1:
                self._send(*cia402.sdo_abort(node, index, sub, cia402.SDO_ABORT_READ_ONLY))
                return
            if self.consumer != 'off':
                drive.consumer_node = (value >> 16) & 0x7F
                drive.consumer_time_s = (value & 0xFFFF) / 1000.0
                drive.master_hb_s = None        # counts from the next master heartbeat
                drive.consumer_expired = False
        drive.od[(index, sub)] = (value, size)
        self._send(*cia402.sdo_download_response(node, index, sub))

    def _upload(self, drive: EmulatedDrive, index: int, sub: int) -> None:
        node = drive.node
        if index == cia402.OD_DEVICE_NAME and sub == 0:
            data = drive.device_name
            drive.upload = (index, sub, data, 0, 0)
            self._send(*cia402.sdo_upload_initiate_segmented(node, index, sub, len(data)))
            return
        entry = drive.read_only_object(index, sub)
        if entry is None and (index, sub) in drive.od:
            stored, size = drive.od[(index, sub)]
            entry = stored + drive.readback_offset, size
        if entry is None:
            code = cia402.SDO_ABORT_NO_SUBINDEX if drive.has_index(index) \
                else cia402.SDO_ABORT_NO_OBJECT
            self._send(*cia402.sdo_abort(node, index, sub, code))
            return
        self._send(*cia402.sdo_upload_response(node, index, sub, entry[0], entry[1]))

    def _upload_segment(self, drive: EmulatedDrive, toggle: int) -> None:
        if drive.upload is None:
            return
        index, sub, data, offset, expected = drive.upload
        if toggle != expected:
            drive.upload = None
            self._send(*cia402.sdo_abort(drive.node, index, sub, cia402.SDO_ABORT_TOGGLE))
            return
        chunk = data[offset:offset + 7]
        last = offset + len(chunk) >= len(data)
        drive.upload = None if last else (index, sub, data, offset + len(chunk), toggle ^ 1)
        self._send(*cia402.sdo_upload_segment(drive.node, toggle, chunk, last))

    def _sync(self, now_s: float) -> None:
        self.sync_count += 1
        dt = 0.0 if self._last_sync_s is None else now_s - self._last_sync_s
        self._last_sync_s = now_s
        t = now_s - self._t0
        for leg in self.legs:
            drive = self.drives[leg]
            if drive.nmt == cia402.HB_OPERATIONAL:
                drive.apply_pending()
                if not self.external_kinematics:
                    drive.integrate(dt if drive.motion_s is None else now_s - drive.motion_s)
                    drive.motion_s = now_s
                if not drive.silent:
                    self._send(*drive.tpdo())
            sensor = self.sensors[leg]
            if sensor.nmt == cia402.HB_OPERATIONAL and not sensor.silent:
                if not sensor.frozen:
                    sensor.counter = (sensor.counter + 1) & 0xF
                force = sensor.force_n
                if self.force_source is not None:
                    try:
                        force = float(self.force_source(leg, t))
                    except Exception:  # noqa: B902 - a user callable must not kill the bus
                        force = math.nan
                if not math.isfinite(force):
                    force = 0.0
                    status = dict(sensor.status, status_adc_fault=1)
                else:
                    status = sensor.status
                if sensor.stuck_n is not None:
                    force = sensor.stuck_n
                elif self.force_noise_n > 0:
                    force += sensor.noise.gauss(0.0, self.force_noise_n)
                force = max(-2e7, min(2e7, force))
                data = self.sensors_dbc.encode(leg, force, sensor.counter, **status)
                self._send(self.sensors_dbc.frame_id(leg), data)

    def _send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                      is_extended_id=False), timeout=0.01)
        except (can.CanError, OSError, ValueError):
            pass


def main(args=None) -> int:
    """Run the emulator standalone: on an slcan pty (prints its path) or a python-can bus."""
    parser = argparse.ArgumentParser(description='Emulate six CiA 402 drives and six force '
                                     'sensors of the BITNAZA legs.')
    parser.add_argument('--interface', default='slcan-pty',
                        help="'slcan-pty' (default: create a pty) or a python-can interface")
    parser.add_argument('--channel', default='emu', help='python-can channel')
    parser.add_argument('--link', default='', help='symlink to create to the pty slave')
    parser.add_argument('--legs', default='1,2,3,4,5,6', help='legs on this bus')
    parser.add_argument('--force-n', type=float, default=robot.STATIC_LEG_FORCE_N,
                        help='force of every sensor')
    parser.add_argument('--dbc', default=None, help='DBC file (default legs.dbc)')
    parser.add_argument('--duration-s', type=float, default=0.0, help='0: until signalled')
    parser.add_argument('--heartbeat-consumer', choices=CONSUMER_MODES, default='configured',
                        help="drives' master heartbeat consumer: 'configured' (default, as a "
                        "real drive: on once the master writes 0x1016), 'on' (from power-on, "
                        "--consumer-time-s) or 'off'")
    parser.add_argument('--consumer-time-s', type=float, default=0.15,
                        help='consumer time of --heartbeat-consumer on')
    parser.add_argument('--master-node-id', type=int, default=0x7F,
                        help='the master node id (--heartbeat-consumer on)')
    parser.add_argument('--status-file', default='',
                        help='write the state of the drives as JSON here every 10 ms')
    opts = parser.parse_args(args)
    if opts.interface == 'slcan-pty':
        bus: can.BusABC = SlcanPtyBus()
        print(bus.slave_name, flush=True)
        if opts.link:
            if os.path.lexists(opts.link):
                os.unlink(opts.link)
            os.symlink(bus.slave_name, opts.link)
    else:
        bus = can.Bus(interface=opts.interface, channel=opts.channel)
    legs = [int(x) for x in opts.legs.split(',') if x.strip()]
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, lambda *_: stop.set())
    emulator = LegCanEmulator(bus, opts.dbc, legs, master_node_id=opts.master_node_id,
                              consumer=opts.heartbeat_consumer,
                              consumer_time_s=opts.consumer_time_s)
    for leg in legs:
        emulator.set_force(leg, opts.force_n)
    emulator.start()
    end_s = time.monotonic() + opts.duration_s if opts.duration_s > 0 else math.inf
    try:
        while not stop.is_set() and time.monotonic() < end_s:
            if opts.status_file:
                emulator.write_status(opts.status_file)
            stop.wait(0.01 if opts.status_file else min(1.0, end_s - time.monotonic()))
    finally:
        emulator.stop()
        if opts.status_file:
            emulator.write_status(opts.status_file)
        bus.shutdown()
        if opts.link and os.path.islink(opts.link):
            os.unlink(opts.link)
    return 0


if __name__ == '__main__':
    sys.exit(main())
