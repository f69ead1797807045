#!/usr/bin/env python3
"""
Wire-to-wire latency of the force loop as deployed (issue 11).

The real ``leg_can_driver``, ``mti300_driver``, ``posture_planner`` and six
``funnel_controller`` against the device emulators, per rate and deployment:

* ``nodes``: one process per node, started as the README starts them (the installed
  executables with the ``config/`` files); the legs' emulators (``LegCanEmulator``) and the
  MTi-300 emulator run in this process, the CAN emulators behind slcan on a pty (one per bus,
  as a USB-CAN adapter), their force sensors loaded by a spring on the emulated rods
  (``plant.stiffness`` of the funnel design) so the loop closes;
* ``bringup``: ``bringup hardware:=mock_wire`` (the mock robot behind the emulators on the
  in-process virtual bus, the real drivers, planner, six controllers on one executor).

The driver runs under ``wire_probe.py`` (hooks that only record, see there), the emulator's
bus is a :class:`wire_probe.RecordingBus`. From the records:

* wire-to-wire: force frame sent by the sensor (emulator) -> the RPDO1 of the same leg that
  carries the command computed from that sample, received by the drive (emulator): written
  ahead of the tick by the driver (``early_rpdo``, the default), else by the next tick;
* same-cycle ratio: share of SYNCs k whose six force frames the driver published in that
  SYNC's sense phase and whose six commands were in before the next tick, so that the
  drives apply them at the next SYNC, none late (arrived after that tick started), none
  reused (the older command sent again);
* loop: ``/legs/force`` publish -> command in the driver's intake (DDS hop, controller,
  DDS hop) and the slack left before the tick that sends it;
* CPU of every process over the measured window, from ``/proc/<pid>/stat``.

``python benchmarks/bench_wire_latency.py [--duration-s 20] [--cases nodes-250 ...]
[--fastdds-xml config/fastdds_loopback.xml] [--executor single] [--profile DIR]``;
``BENCH_WIRE_S`` sets the duration from ``make bench``. DDS on loopback, domains 55-59.
"""
import argparse
import bisect
import gc
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
HERE = os.path.dirname(os.path.abspath(__file__))
PROBE = os.path.join(HERE, 'wire_probe.py')
CONFIG = os.path.join(TOP, 'config')
CLOCK_TICK = os.sysconf('SC_CLK_TCK')
CW_ENABLE_OPERATION = 0x0F

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

sys.path.insert(0, HERE)
from wire_probe import RecordingBus  # noqa: E402


@dataclass
class Case:
    """One row: deployment, cycle rate, CAN buses."""

    deployment: str
    rate_hz: float
    buses: int

    @property
    def name(self) -> str:
        """Return the case's command-line name, e.g. ``nodes-250``."""
        return f'{self.deployment}-{self.rate_hz:.0f}'


CASES = (Case('nodes', 250.0, 1), Case('nodes', 500.0, 2),
         Case('bringup', 250.0, 1), Case('bringup', 500.0, 1),
         Case('robot', 250.0, 1), Case('robot', 500.0, 2))


# -- analysis (pure: records in, figures out) ---------------------------------------------
def percentile(values: Sequence[float], q: float) -> float:
    """Return the q-th percentile of the values (nearest rank); nan for none."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, int(math.ceil(q / 100.0 * len(ordered))) - 1))]


def _syncs_lost(ticks: Sequence[float], syncs: Sequence[float],
                window: Tuple[float, float]) -> int:
    """Return how many ticks in ``window`` have no SYNC at the drives (first bus)."""
    first = bisect.bisect_left(ticks, window[0])
    last = bisect.bisect_right(ticks, window[1])        # ticks[first:last] are inside
    if last <= first or last >= len(ticks):
        return 0
    got = bisect.bisect_left(syncs, ticks[last]) - bisect.bisect_left(syncs, ticks[first])
    return (last - first) - got


def analyse(driver: Dict[str, list], buses: List[Dict[str, list]], legs_of: List[Tuple[int, ...]],
            rate_hz: float, counts_per_metre: float, window: Tuple[float, float],
            sense_deadline_fraction: float = 0.6) -> dict:
    """
    Return the figures of one run from the driver's and the emulators' records.

    A publish belongs to tick n, the last tick (the driver's n-th cycle, 0-based) ended
    before it: the sense phase after tick n (``LegCanMaster.sense``) publishes the answers to
    the SYNC of tick n, from the executor after that tick, or from tick n + 1's own callback
    before its cycle when the executor came late. In time means every published value is a
    frame sent after tick n started (a value of the SYNC before, published again at the
    sense deadline, is not; until 2026-12-15 the analysis still accepted it, from the layout
    before the sense phase) and the commands computed from it are in before tick n + 1
    writes its RPDOs. A published value is
    traced back to its frame by value (0.01 N; the sensors' noise makes them distinct) among
    the frames sent before the publish; the RPDO that carries a command is the leg's first
    one sent after the command reached the driver's intake (python-can's stamp: the send on
    the virtual bus, the adapter's parse on slcan): the driver's RPDO written ahead
    (``early_rpdo``), else the one of the tick that sends it. ``ahead_share`` is the share
    of commands carried by an RPDO sent before that tick. Every time is ``time.monotonic``
    (one clock for every process).

    A tick whose SYNC some sensor answered only after the driver's sense deadline
    (``sense_deadline_fraction`` of the period after the tick started; the driver's default)
    is *device late*: no graph can carry that sample in its cycle. ``same_cycle_devices_in_time``
    is the ratio over the other ticks: the graph's own share, apart from emulators that share
    the machine's two cores with it (on the robot the devices are hardware).
    """
    period_s = 1.0 / rate_hz
    for key in ('ticks', 'forces', 'commands'):
        if not driver.get(key):
            raise ValueError(f'the recorder saw no {key} of leg_can_driver (did the node, its '
                             f'cycle timer, /legs/force or the command topics change? see '
                             f'wire_probe.DriverRecorder)')
    ticks = [t[0] for t in driver['ticks']]
    # A tick's callback first runs the last SYNC's sense phase when the executor came late
    # (both due), then its cycle: a publish or a command inside tick k's callback is the
    # SYNC of tick k - 1's, and such a command goes out in tick k's RPDOs.
    tick_ends = [t[1] for t in driver['ticks']]
    # Per leg: frames (t, value) and RPDOs (t, cw, target), each in time order.
    frames = {leg: [] for leg in range(1, 7)}
    rpdos = {leg: [] for leg in range(1, 7)}
    syncs: List[float] = []
    for bus in buses:
        for _tag, leg, value, t in bus['frames']:
            frames[leg].append((t, value))
        for _tag, leg, cw, target, _t_rx, t_sent in bus['rpdos']:
            rpdos[leg].append((t_sent, cw, target))
        syncs += bus['syncs'] if bus is buses[0] else []
    for leg in frames:
        frames[leg].sort()
        rpdos[leg].sort()
    frame_t = {leg: [f[0] for f in frames[leg]] for leg in frames}
    rpdo_t = {leg: [r[0] for r in rpdos[leg]] for leg in rpdos}
    # Publishes: tick, and per leg the frame (its send time) the value came from.
    pub_tick: Dict[int, int] = {}
    force_time: Dict[int, float] = {}
    sample: Dict[Tuple[int, int], float] = {}
    for stamp, t, efforts in driver['forces']:
        n = bisect.bisect_right(tick_ends, t) - 1
        if n < 1:
            continue
        pub_tick[stamp] = n
        force_time[n] = t
        for leg in range(1, 7):
            value = efforts[leg - 1] if leg - 1 < len(efforts) else math.nan
            if not math.isfinite(value):
                continue
            centi = int(round(value * 100.0))
            i = bisect.bisect_left(frame_t[leg], t) - 1
            while i >= 0 and frame_t[leg][i] > ticks[n] - 6 * period_s:
                if frames[leg][i][1] == centi:
                    sample[(n, leg)] = frame_t[leg][i]
                    break
                i -= 1
    # Commands in force at each tick: the latest received before the tick wrote its RPDOs
    # (before it ended: only an overdue sense phase runs in a tick before its cycle).
    per_leg: Dict[int, List[Tuple[float, int, float]]] = {leg: [] for leg in range(1, 7)}
    for leg, stamp, velocity, t in driver['commands']:
        per_leg[leg].append((t, stamp, velocity))
    cmd_times = {leg: [c[0] for c in per_leg[leg]] for leg in per_leg}
    in_force: Dict[Tuple[int, int], Tuple[int, float, float]] = {}
    for n, start in enumerate(ticks):
        for leg in range(1, 7):
            i = bisect.bisect_left(cmd_times[leg], tick_ends[n]) - 1
            if i >= 0:
                t, stamp, velocity = per_leg[leg][i]
                in_force[(n, leg)] = (pub_tick.get(stamp, -1), velocity, t)
    lo, hi = window
    wire, wire_all6, loop, slack, waited = [], [], [], [], []
    same = late = reused = input_late = lost = counted = ahead = 0
    device_late = same_in_time = 0
    deadline_s = sense_deadline_fraction * period_s
    value_checked = value_mismatch = 0
    mismatches: List[dict] = []
    for n, start in enumerate(ticks):
        if not lo <= start <= hi or n < 1 or n + 6 >= len(ticks):
            continue
        counted += 1
        # In time: every published value is a frame answering the SYNC of tick n, sent after
        # tick n started (the sense phase publishes this SYNC's answers; a value of the SYNC
        # before, published again at the deadline, is a sample of the cycle before).
        published = force_time.get(n, start)
        ok = all(start <= sample.get((n, leg), -math.inf) < published
                 for leg in range(1, 7))
        if not ok:
            input_late += 1
        answered = True
        for leg in range(1, 7):
            i = bisect.bisect_left(frame_t[leg], start)
            if i >= len(frame_t[leg]) or frame_t[leg][i] > start + deadline_s:
                answered = False
        device_late += not answered
        worst = -math.inf
        if n in force_time:
            waited.extend(force_time[n] - sample[(n, leg)] for leg in range(1, 7)
                          if (n, leg) in sample)
        for leg in range(1, 7):
            src = in_force.get((n + 1, leg))
            if src is None or src[0] != n:
                ok = False
                if src is not None and src[0] < n:
                    reused += 1
            carried = next((k for k in range(n + 1, n + 6)
                            if in_force.get((k, leg), (None,))[0] == n), None)
            if carried is None:
                lost += 1          # superseded before any tick sent it
                continue
            if carried > n + 1:
                late += 1
            t_frame = sample.get((n, leg))
            velocity, cmd_t = in_force[(carried, leg)][1:]
            i = bisect.bisect_left(rpdo_t[leg], cmd_t)
            if t_frame is None or i >= len(rpdos[leg]):
                continue
            t_rpdo, cw, target = rpdos[leg][i]
            ahead += t_rpdo < ticks[carried]
            latency = t_rpdo - t_frame
            wire.append(latency)
            worst = max(worst, latency)
            if cw & 0x0F == CW_ENABLE_OPERATION and target != 0:
                value_checked += 1
                if abs(target - round(velocity * counts_per_metre)) > 1:
                    value_mismatch += 1
                    if len(mismatches) < 10:      # in the --json output, to look into
                        mismatches.append({'tick': n, 'leg': leg, 'carried_by_tick': carried,
                                           'tick_start': start, 'frame': t_frame,
                                           'command': cmd_t, 'rpdo': t_rpdo,
                                           'target': target, 'velocity': velocity})
            if n in force_time:
                loop.append(cmd_t - force_time[n])
                slack.append(ticks[n + 1] - cmd_t)
        if ok:
            same += 1
            same_in_time += answered
        if worst > -math.inf:
            wire_all6.append(worst)

    window_rpdos = [r for leg in rpdos for r in rpdos[leg] if lo <= r[0] <= hi]
    enabled_share = sum(1 for r in window_rpdos if r[1] & 0x0F == CW_ENABLE_OPERATION) \
        / max(1, len(window_rpdos))
    inside = [(a, b) for a, b in driver['ticks'] if lo <= a <= hi]
    intervals = [b[0] - a[0] for a, b in zip(inside, inside[1:])]
    return {
        'cycles': counted, 'rate_hz': len(inside) / max(1e-9, hi - lo),
        'enabled_share': enabled_share, 'same_cycle': same / counted if counted else math.nan,
        'input_late': input_late, 'late': late, 'reused': reused, 'lost': lost,
        'device_late': device_late,
        'same_cycle_devices_in_time': same_in_time / (counted - device_late)
        if counted > device_late else math.nan,
        'syncs_lost': _syncs_lost(ticks, syncs, window),
        'wire_ms': [1e3 * percentile(wire, q) for q in (50, 99, 100)],
        'wire_all6_ms': [1e3 * percentile(wire_all6, q) for q in (50, 99, 100)],
        'loop_ms': [1e3 * percentile(loop, q) for q in (50, 99, 100)],
        'frame_to_publish_ms': [1e3 * percentile(waited, q) for q in (50, 99, 100)],
        'slack_ms': [1e3 * percentile(slack, q) for q in (1, 50)],
        'tick_ms': [1e3 * percentile([b - a for a, b in inside], q) for q in (50, 99)],
        'period_p99_ms': 1e3 * percentile(intervals, 99),
        'period_max_ms': 1e3 * max(intervals) if intervals else math.nan,
        'value_checked': value_checked, 'value_mismatch': value_mismatch,
        'mismatch_examples': mismatches,
        'period_s': period_s,
        'ahead_share': ahead / len(wire) if wire else math.nan,
    }


# -- processes ----------------------------------------------------------------------------
def cpu_seconds(pid: int, thread: Optional[int] = None) -> Optional[float]:
    """Return user + system CPU of ``pid`` (or of its thread ``thread``) [s], None if gone."""
    path = f'/proc/{pid}/stat' if thread is None else f'/proc/{pid}/task/{thread}/stat'
    try:
        with open(path) as handle:
            fields = handle.read().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICK


class CpuSampler:
    """Samples the CPU time of named processes every 0.2 s (to cut any window later)."""

    def __init__(self, pids: Dict[str, int], main_threads: Sequence[str] = ()) -> None:
        """Start sampling ``{name: pid}`` (and the main thread of ``main_threads``)."""
        self.pids = dict(pids)
        self._threads = {f'{name} main thread': pids[name] for name in main_threads}
        self.samples: List[Tuple[float, Dict[str, Optional[float]]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            sample = {name: cpu_seconds(pid) for name, pid in self.pids.items()}
            sample.update({name: cpu_seconds(pid, pid) for name, pid in self._threads.items()})
            self.samples.append((time.monotonic(), sample))
            self._stop.wait(0.2)

    def stop(self) -> None:
        """Stop sampling."""
        self._stop.set()
        self._thread.join()

    def share(self, window: Tuple[float, float]) -> Dict[str, float]:
        """Return each process's CPU share of one core over ``window``."""
        inside = [s for s in self.samples if window[0] <= s[0] <= window[1]]
        if len(inside) < 2:
            return {}
        (t0, c0), (t1, c1) = inside[0], inside[-1]
        return {name: (c1[name] - c0[name]) / (t1 - t0) for name in c0
                if c0.get(name) is not None and c1.get(name) is not None}


def child_env(domain: int, fastdds_xml: str) -> Dict[str, str]:
    """Return the environment of the graph's processes."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1')
    if fastdds_xml:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = os.path.abspath(fastdds_xml)
    else:
        env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    return env


def executable(pkg: str, exe: str) -> List[str]:
    """Return the command line of an installed program: what ros2 run starts."""
    return [os.path.join(TOP, 'install', pkg, 'lib', pkg, exe)]


def probe_command(entry: str, record: str = '', profile: str = '', executor: str = '',
                  extra: Sequence[str] = ()) -> List[str]:
    """Return the command running ``entry`` under the recording launcher."""
    cmd = [sys.executable, PROBE]
    if record:
        cmd += ['--record', record]
    if profile:
        cmd += ['--profile', profile]
    if executor:
        cmd += ['--executor', executor]
    return cmd + list(extra) + [entry]


def stop_processes(procs: Dict[str, subprocess.Popen], timeout_s: float = 15.0) -> None:
    """SIGINT each process (the clean stop), then SIGKILL whatever is left."""
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    for proc in procs.values():
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def enable_legs(domain: int, timeout_s: float) -> bool:
    """
    Call /legs/enable until it is accepted (the sensors must report first).

    A drive fault refuses the enable until /legs/recover, as for an operator: ten processes
    starting at once on two cores can hold the driver's heartbeat past the drives' consumer
    time (0.3 s), and every drive then latches EMCY 0x8130. The benchmark recovers once per
    refusal that names a drive fault, then asks again.
    """
    import rclpy
    from rclpy.context import Context
    from std_srvs.srv import SetBool, Trigger
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('bench_wire_enable', context=context)
    try:
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        client = node.create_client(SetBool, '/legs/enable')
        recover = node.create_client(Trigger, '/legs/recover')
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if client.wait_for_service(timeout_sec=0.5):
                future = client.call_async(SetBool.Request(data=True))
                executor.spin_until_future_complete(future, timeout_sec=2.0)
                if future.done() and future.result().success:
                    return True
                if future.done() and 'drive fault' in future.result().message \
                        and recover.wait_for_service(timeout_sec=0.5):
                    print(f'enable refused ({future.result().message[:80]}...): '
                          '/legs/recover', flush=True)
                    executor.spin_until_future_complete(
                        recover.call_async(Trigger.Request()), timeout_sec=2.0)
            time.sleep(0.5)
        return False
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def keep(opts, case: Case, records: dict, tmp: str) -> None:
    """Write the raw records and the processes' logs of a case to ``--keep`` DIR."""
    if opts.keep:
        os.makedirs(opts.keep, exist_ok=True)
        with open(os.path.join(opts.keep, f'{case.name}.json'), 'w') as handle:
            json.dump(records, handle)
        for name in os.listdir(tmp):
            if name.endswith('.log'):
                target = os.path.join(opts.keep, f'{case.name}-{name}')
                shutil.copy(os.path.join(tmp, name), target)


def whole_line_pty():
    r"""
    Return an SlcanPtyBus whose writes never cut a line.

    ``SlcanPtyBus`` writes each line with one non-blocking ``os.write`` and ignores a short
    count: when the driver's reader falls behind and the pty's buffer is nearly full, the
    line is cut and the next one glued to it (``'1z\r'``), python-can's slcan parser raises and
    the driver takes the bus down (a stop). A real adapter drops whole frames, never halves:
    here the rest of a cut line waits up to 50 ms for room (as a USB adapter's buffer would
    stall its sender), after which it is dropped.
    """
    import select as _select
    from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus

    class WholeLinePty(SlcanPtyBus):
        def _write(self, data: bytes) -> None:
            with self._lock:
                view = memoryview(data)
                deadline = time.monotonic() + 0.05
                while view:
                    try:
                        view = view[os.write(self._master_fd, view):]
                    except BlockingIOError:
                        pass
                    except OSError:
                        return
                    if view and not _select.select([], [self._master_fd], [],
                                                   max(0.0, deadline - time.monotonic()))[1]:
                        return
    return WholeLinePty()


class Emulators:
    """The devices in this process: a CAN emulator per bus behind slcan on a pty, an IMU."""

    def __init__(self, case: Case, opts, tmp: str) -> None:
        """Start the emulators of ``case`` (one bus at 250 Hz, two at 500 Hz)."""
        stiffness = 36000.0          # config/funnel_controller.yaml plant.stiffness [N/m]
        # The devices answer a SYNC in hardware time on the robot; here they are threads of
        # this process. --device-priority gives them SCHED_FIFO (threads inherit the policy
        # of the thread that starts them), so a starved emulator does not count as a late
        # graph; the main thread goes back to normal once they run.
        restore = None
        if opts.device_priority > 0:
            restore = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.device_priority))
        try:
            self._start(case, opts, tmp, stiffness)
        finally:
            if restore is not None:
                os.sched_setscheduler(0, restore[0], restore[1])
        # No garbage collection in this process while the devices run (until stop): with
        # the records of an earlier case in memory, a full collection held every emulator
        # thread for 40 to 100 ms every 10 s (both buses' frames stopped, the driver ticked
        # on), the sensors fell silent and the staleness rule stopped the legs. Hardware
        # does not pause. Disabled only once they started: a failed start leaves it on.
        gc.collect()
        gc.disable()

    def _start(self, case: Case, opts, tmp: str, stiffness: float) -> None:
        from bitnaza_drivers.mock.can_emulator import LegCanEmulator
        from bitnaza_drivers.mock.mti300_emulator import ImuState, Mti300Emulator
        from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus
        from bitnaza_msgs_py import robot
        self.groups = [(1, 2, 3, 4, 5, 6)] if case.buses == 1 else [(1, 2, 3), (4, 5, 6)]
        self.recorders, self.emulators, self.ptys = [], [], []
        for legs in self.groups:
            pty = whole_line_pty() if opts.whole_lines else SlcanPtyBus()
            rec = RecordingBus(pty)
            holder = {}

            def spring(leg, _t, holder=holder):
                drive = holder['emu'].drives[leg]
                return robot.STATIC_LEG_FORCE_N + stiffness * (drive.extension_m - 0.08)
            # 2 N of noise (a load cell's, at 10 kN range): every sample traceable by value.
            emu = LegCanEmulator(rec, legs=legs, force_source=spring, force_noise_n=2.0)
            holder['emu'] = emu
            emu.start()
            self.recorders.append(rec)
            self.emulators.append(emu)
            self.ptys.append(pty)
        self.imu = Mti300Emulator(os.path.join(tmp, 'ttyMTi300'), state=ImuState()).start()

    def driver_settings(self, rate_hz: float, priority: int,
                        early_rpdo: str = '') -> Dict[str, object]:
        """Return the CAN driver's parameters that point it at these emulators."""
        settings: Dict[str, object] = {
            'interface': 'slcan', 'buses.channels': [p.slave_name for p in self.ptys],
            'buses.legs': [','.join(map(str, g)) for g in self.groups],
            'cycle_rate_hz': float(rate_hz), 'cycle_thread_priority': int(priority)}
        if early_rpdo:
            settings['early_rpdo'] = early_rpdo == 'on'
        return settings

    def stop(self) -> None:
        """Stop every emulator and close the ptys."""
        self.imu.stop()
        for emu in self.emulators:
            emu.stop()
        for pty in self.ptys:
            pty.shutdown()
        gc.enable()


def run_nodes(case: Case, opts, domain: int, tmp: str) -> dict:
    """Run one process per node against the emulators in this process."""
    emus = Emulators(case, opts, tmp)
    groups, recorders, imu = emus.groups, emus.recorders, emus.imu
    env = child_env(domain, opts.fastdds_xml)
    record = os.path.join(tmp, 'driver.json')
    prof = (lambda name: os.path.join(opts.profile, f'{case.name}-{name}.prof')) \
        if opts.profile else (lambda name: '')
    driver_args = ['--ros-args', '--params-file', os.path.join(CONFIG, 'leg_can_driver.yaml')]
    for name, value in emus.driver_settings(case.rate_hz, opts.priority,
                                            opts.early_rpdo).items():
        # A JSON list is a YAML list: what `-p name:=[...]` parses.
        driver_args += ['-p', f'{name}:={json.dumps(value) if isinstance(value, list) else value}']
    commands = {
        'leg_can_driver': probe_command('bitnaza_drivers.legs.leg_can_node:main', record,
                                        prof('leg_can_driver'), opts.executor) + driver_args}
    plain = not opts.profile and not opts.executor

    def node(name, pkg, entry, args, tag=''):
        if plain:
            return executable(pkg, name) + args
        return probe_command(entry, profile=prof(tag or name), executor=opts.executor) + args
    commands['mti300_driver'] = node(
        'mti300_driver', 'bitnaza_drivers', 'bitnaza_drivers.imu.mti300_node:main',
        ['--ros-args', '--params-file', os.path.join(CONFIG, 'mti300_driver.yaml'),
         '-p', f'port:={imu.link_path}'])
    commands['posture_planner'] = node(
        'posture_planner', 'bitnaza_posture', 'bitnaza_posture.posture_planner_node:main',
        ['--ros-args', '--params-file', os.path.join(CONFIG, 'posture_planner.yaml')])
    for leg in range(1, 7):
        commands[f'funnel_controller leg_{leg}'] = node(
            'funnel_controller', 'bitnaza_posture', 'bitnaza_posture.funnel_controller_node:main',
            ['--ros-args', '-r', f'__ns:=/leg_{leg}', '--params-file',
             os.path.join(CONFIG, 'funnel_controller.yaml'), '-p', f'leg:={leg}'],
            f'funnel_controller-leg_{leg}')
    procs: Dict[str, subprocess.Popen] = {}
    logs = []
    try:
        for name, cmd in commands.items():
            log = open(os.path.join(tmp, name.replace(' ', '_') + '.log'), 'w')
            logs.append(log)
            procs[name] = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                           cwd=TOP)
        pids = {n: p.pid for n, p in procs.items()}
        pids['emulators (this process)'] = os.getpid()
        sampler = CpuSampler(pids, main_threads=['leg_can_driver'])
        enabled = enable_legs(domain, 90.0)
        t_enabled = time.monotonic()
        time.sleep(opts.warmup_s + opts.duration_s + 0.5)
        window = (t_enabled + opts.warmup_s, t_enabled + opts.warmup_s + opts.duration_s)
        sampler.stop()
    finally:
        stop_processes(procs)
        for log in logs:
            log.close()
        emus.stop()
    with open(record) as handle:
        data = json.load(handle)
    buses = [r.records() for r in recorders]
    keep(opts, case, {'driver': data['driver'], 'buses': buses, 'window': window,
                      'groups': groups}, tmp)
    result = analyse(data['driver'], buses, groups, case.rate_hz, 1e6, window)
    result.update(enabled=enabled, cpu=sampler.share(window))
    return result


def run_bringup(case: Case, opts, domain: int, tmp: str) -> dict:
    """Run bringup (mock_wire) in one process under the recorder."""
    env = child_env(domain, opts.fastdds_xml)
    record = os.path.join(tmp, 'bringup.json')
    total_s = opts.warmup_s + opts.duration_s + 25.0
    extra = ['--wrap-emulator', '--driver-rate', str(case.rate_hz),
             '--driver-priority', str(opts.priority), '--driver-early-rpdo', opts.early_rpdo]
    cmd = probe_command('bitnaza_posture.system.bringup:main', record,
                        os.path.join(opts.profile, f'{case.name}-bringup.prof')
                        if opts.profile else '', '', extra)
    cmd += ['--ros-args', '--params-file', os.path.join(CONFIG, 'bringup.yaml'),
            '-p', 'hardware:=mock_wire', '-p', f'duration_s:={total_s}',
            '-p', 'progress_period_s:=0.0']
    if opts.executor:
        cmd += ['-p', f'executor:={opts.executor}']
    with open(os.path.join(tmp, 'bringup.log'), 'w') as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=TOP)
        sampler = CpuSampler({'bringup': proc.pid}, main_threads=['bringup'])
        try:
            proc.wait(total_s + 60.0)
        except subprocess.TimeoutExpired:
            stop_processes({'bringup': proc})
        sampler.stop()
    with open(record) as handle:
        data = json.load(handle)
    return analyse_one_process(case, opts, data['driver'], data['buses'][:1],
                               [(1, 2, 3, 4, 5, 6)], sampler, tmp)


def analyse_one_process(case: Case, opts, driver: Dict[str, list], buses: List[Dict[str, list]],
                        groups: List[Tuple[int, ...]], sampler, tmp: str) -> dict:
    """
    Analyse a run of one process whose legs bringup enabled itself.

    The window starts ``opts.warmup_s`` after the first RPDO with operation enabled (after
    the first tick when none was).
    """
    enabled_t = [t for _tag, _leg, cw, _target, t, _sent in buses[0]['rpdos']
                 if cw & 0x0F == CW_ENABLE_OPERATION]
    enabled = bool(enabled_t)
    t0 = (enabled_t[0] if enabled else driver['ticks'][0][0]) + opts.warmup_s
    window = (t0, t0 + opts.duration_s)
    keep(opts, case, {'driver': driver, 'buses': buses, 'window': window, 'groups': groups},
         tmp)
    result = analyse(driver, buses, groups, case.rate_hz, 1e6, window)
    result.update(enabled=enabled, cpu=sampler.share(window))
    return result


def run_robot(case: Case, opts, domain: int, tmp: str) -> dict:
    """
    Run bringup as on the robot (``hardware:=robot``) against the emulators in this process.

    The process is what a robot runs: the two drivers, the planner and six controllers on one
    executor, with no mock robot in it; the devices are the emulators here, over slcan on a
    pty per bus and the IMU's pty, given to the drivers through bringup's ``params_files``.
    """
    emus = Emulators(case, opts, tmp)
    try:
        site = os.path.join(tmp, 'site.yaml')
        with open(site, 'w', encoding='utf-8') as handle:
            # YAML's flow style is JSON: the parameter file of the two drivers.
            json.dump({'leg_can_driver': {'ros__parameters': emus.driver_settings(
                case.rate_hz, opts.priority, opts.early_rpdo)},
                'mti300_driver': {'ros__parameters': {'port': emus.imu.link_path}}}, handle)
        env = child_env(domain, opts.fastdds_xml)
        record = os.path.join(tmp, 'bringup.json')
        total_s = opts.warmup_s + opts.duration_s + 25.0
        cmd = probe_command('bitnaza_posture.system.bringup:main', record,
                            os.path.join(opts.profile, f'{case.name}-bringup.prof')
                            if opts.profile else '')
        cmd += ['--ros-args', '--params-file', os.path.join(CONFIG, 'bringup.yaml'),
                '-p', 'hardware:=robot', '-p', 'auto_enable_on_robot:=true',
                '-p', f"params_files:=['{site}']", '-p', f'duration_s:={total_s}',
                '-p', 'progress_period_s:=0.0']
        if opts.executor:
            cmd += ['-p', f'executor:={opts.executor}']
        with open(os.path.join(tmp, 'bringup.log'), 'w') as log:
            proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                    cwd=TOP)
            sampler = CpuSampler({'bringup': proc.pid, 'emulators (this process)':
                                  os.getpid()}, main_threads=['bringup'])
            try:
                proc.wait(total_s + 60.0)
            except subprocess.TimeoutExpired:
                stop_processes({'bringup': proc})
            sampler.stop()
    finally:
        emus.stop()
    with open(record) as handle:
        data = json.load(handle)
    return analyse_one_process(case, opts, data['driver'],
                               [r.records() for r in emus.recorders], emus.groups, sampler, tmp)


def fmt(values: Sequence[float]) -> str:
    """Return ``a / b / c`` with two decimals."""
    return ' / '.join(f'{v:.2f}' for v in values)


def main(argv=None) -> int:
    """Run the cases and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--duration-s', type=float,
                        default=float(os.environ.get('BENCH_WIRE_S', '20')))
    parser.add_argument('--warmup-s', type=float, default=3.0)
    parser.add_argument('--cases', nargs='+', default=[c.name for c in CASES],
                        choices=[c.name for c in CASES])
    parser.add_argument('--fastdds-xml', default=os.environ.get('BENCH_FASTDDS_XML', ''),
                        help='Fast DDS XML profile for every process '
                        '(FASTRTPS_DEFAULT_PROFILES_FILE)')
    parser.add_argument('--executor', default='', choices=['', 'events', 'single'],
                        help="override every node's executor (default: the nodes' own)")
    parser.add_argument('--priority', type=int, default=0,
                        help="the driver's cycle_thread_priority (SCHED_FIFO; 0: normal)")
    parser.add_argument('--device-priority', type=int, default=0,
                        help="the emulators' threads' SCHED_FIFO priority (0: normal)")
    parser.add_argument('--early-rpdo', default='', choices=['', 'on', 'off'],
                        help="the driver's early_rpdo (default: its own, on)")
    parser.add_argument('--profile', default='',
                        help='cProfile every process (CPU time) into this dir')
    parser.add_argument('--domain', type=int, default=int(os.environ.get(
        'BENCH_WIRE_DOMAIN_ID', '55')))
    parser.add_argument('--cut-lines', dest='whole_lines', action='store_false',
                        help='the plain SlcanPtyBus (cuts lines when the pty is full)')
    parser.add_argument('--keep', default='', help='write the raw records into this dir')
    parser.add_argument('--json', default='', help='also write the results here')
    opts = parser.parse_args(argv)
    if opts.profile:
        os.makedirs(opts.profile, exist_ok=True)
    print(f'wire-to-wire: {opts.duration_s:.0f} s per case after {opts.warmup_s:.0f} s warm-up'
          f'{", Fast DDS profile " + opts.fastdds_xml if opts.fastdds_xml else ""}'
          f'{", executor " + opts.executor if opts.executor else ""}'
          f'{f", cycle_thread_priority {opts.priority}" if opts.priority else ""}'
          f'{f", early_rpdo {opts.early_rpdo}" if opts.early_rpdo else ""}'
          f'{", PROFILED (cProfile: latencies are not representative)" if opts.profile else ""}',
          flush=True)
    header = ('| case | buses | cycles (Hz) | legs enabled | same-cycle (devices in time; '
              'device late) | wire-to-wire p50 / p99 / max [ms] | all six p50 / p99 / max | '
              'loop force->intake p50 / p99 / max | slack p1 / p50 | '
              'input late / late / reused / lost | CPU per process (% of a core) |')
    rows, results, failed = [], {}, []
    by_name = {c.name: c for c in CASES}
    for i, name in enumerate(opts.cases):
        case = by_name[name]
        with tempfile.TemporaryDirectory(prefix='bench_wire_') as tmp:
            runner = {'nodes': run_nodes, 'bringup': run_bringup,
                      'robot': run_robot}[case.deployment]
            try:
                r = runner(case, opts, opts.domain + i % 5, tmp)
            except (OSError, ValueError, KeyError, IndexError, subprocess.SubprocessError) as exc:
                # No records (a process failed to start or died): say so, run the others.
                failed.append(name)
                keep(opts, case, {}, tmp)
                rows.append(f'| {name} | FAILED: {type(exc).__name__}: {exc} |')
                print(f'{name}: FAILED ({exc}); --keep DIR keeps the logs', flush=True)
                continue
        results[name] = r
        cpu = r['cpu']
        total = sum(v for n, v in cpu.items() if not n.endswith('main thread')
                    and not n.startswith('emulators'))
        per = ', '.join(f'{n} {100 * v:.0f}' for n, v in cpu.items())
        rows.append(f'| {name}{"" if r["enabled"] else " (NOT ENABLED)"} | {case.buses} | '
                    f'{r["cycles"]} ({r["rate_hz"]:.0f}) | {100 * r["enabled_share"]:.0f} % | '
                    f'{100 * r["same_cycle"]:.2f} % '
                    f'({100 * r["same_cycle_devices_in_time"]:.2f} %; {r["device_late"]}) | '
                    f'{fmt(r["wire_ms"])} | {fmt(r["wire_all6_ms"])} | {fmt(r["loop_ms"])} | '
                    f'{fmt(r["slack_ms"])} | '
                    f'{r["input_late"]} / {r["late"]} / {r["reused"]} / {r["lost"]} | '
                    f'graph {100 * total:.0f}: {per} |')
        print(f'{name}: done (frame sent -> /legs/force published p50 / p99 / max '
              f'{fmt(r["frame_to_publish_ms"])} ms, RPDOs written ahead of the tick '
              f'{100 * r["ahead_share"]:.1f} %, tick p50 / p99 {fmt(r["tick_ms"])} ms, '
              f'tick interval p99 / max '
              f'{r["period_p99_ms"]:.2f} / {r["period_max_ms"]:.2f} ms, SYNCs lost '
              f'{r["syncs_lost"]}, RPDO values checked {r["value_checked"]}, mismatched '
              f'{r["value_mismatch"]})', flush=True)
    print(header)
    print('|' + '---|' * 12)
    for row in rows:
        print(row)
    if opts.json:
        with open(opts.json, 'w') as handle:
            json.dump(results, handle, indent=1)
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
