#!/usr/bin/env python3
"""
Soak run (``make soak``): the graph on the mock robot for a long time, memory and timing.

Two modes, run one after the other (``--mode both``, the default):

* ``single``: ``bringup``, the whole graph in one process, as ``make demo`` runs it;
* ``split``: one process per node, started the way the README's ``ros2 run`` lines do
  (``install/<pkg>/lib/<pkg>/<exe> --ros-args --params-file config/<node>.yaml ...``): the
  mock robot, the posture planner and six funnel controllers; the soak calls
  ``/legs/enable`` as the operator does.

The mock drives a soak course generated for the run's length: the parallel slopes, the
separated slopes, then rough ground to the end (one long rough strip costs the physics no
more per tick than the ``rough`` course; a course of many repeated slopes would).

A probe node in this process subscribes to ``/legs/force``, the six
``/leg_<i>/cylinder_command`` and ``/diagnostics``. After a warm-up (from the legs' enable)
it prints, per process: RSS at start and at end, its growth and slope, late cycles (the
mock's 250 Hz ticks that came late, from its diagnostics), the force-sample-to-command
latency (the probe's receive time of a command minus its receive time of the force sample
it answers, so it holds on the wall and on the simulated clock alike: worst, p99 and the
commands later than one period) and every stop (an ERROR on ``/diagnostics`` after the
enable, the legs disabled, a process that ended). Then it ends every process with SIGINT
(bringup ends by itself at its ``duration_s``, a few seconds after the measurement) and
prints its exit code. Targets (issue 7): RSS growth < 5 MB in 30 minutes, late cycles < 1 %.

``python scripts/soak.py --duration-s 1800`` (``SOAK_S`` in ``make soak``; CI: 120);
``--from-source`` runs the nodes as ``python -m <module>`` from ``src/`` instead of
``install/``; ``--busy N`` keeps N busy-loop processes running (``scripts/load_run.py``);
``--sim-time`` makes the mock the graph's clock. Exit code 0 when every target is met.
"""
import argparse
import bisect
import collections
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from typing import Dict, List, Optional

TOP = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
SOURCES = [os.path.join(TOP, 'src', pkg) for pkg in
           ('bitnaza_msgs_py', 'bitnaza_posture', 'bitnaza_drivers')]
PERIOD_S = 0.004                 # the 250 Hz force loop
SPEED_M_PER_S = 0.3
START_DELAY_S = 3.0
OWN_END_MARGIN_S = 10.0         # bringup runs this much longer than the measurement
LATENCY_BINS_S = [k * 1e-4 for k in range(1, 2001)]     # 0.1 ms bins up to 200 ms

# (name, package, executable, module, parameter file, extra --ros-args)
SPLIT_NODES = [('mock_hardware', 'bitnaza_drivers', 'mock_hardware',
                'bitnaza_drivers.mock.mock_hardware_node', 'mock_hardware.yaml', [])]
SPLIT_NODES.append(('posture_planner', 'bitnaza_posture', 'posture_planner',
                    'bitnaza_posture.posture_planner_node', 'posture_planner.yaml', []))
SPLIT_NODES += [(f'leg_{i}/funnel_controller', 'bitnaza_posture', 'funnel_controller',
                 'bitnaza_posture.funnel_controller_node', 'funnel_controller.yaml',
                 ['-r', f'__ns:=/leg_{i}', '-p', f'leg:={i}']) for i in range(1, 7)]


# -- the course ----------------------------------------------------------------------------
def soak_course(length_m: float) -> dict:
    """Return the soak course (a ``course:`` mapping): both slope courses, then rough ground."""
    left = dict(y_min_m=0.1, y_max_m=1.5)
    right = dict(y_min_m=-1.5, y_max_m=-0.1)
    slope = dict(type='slope', ramp_length_m=0.3, plateau_length_m=0.5)
    features = [dict(slope, height_m=0.050, start_x_m=1.5, **left),     # parallel
                dict(slope, height_m=0.110, start_x_m=1.5, **right),
                dict(slope, height_m=0.050, start_x_m=4.5, **left),     # separated
                dict(slope, height_m=0.110, start_x_m=6.5, **right)]
    if length_m > 12.0:
        features.append(dict(type='rough', seed=1, rms_height_m=0.015,
                             correlation_length_m=0.25, x_min_m=9.0,
                             x_max_m=float(length_m), y_min_m=-1.5, y_max_m=1.5,
                             resolution_m=0.05, fade_length_m=0.5))
    return dict(name='soak', description='parallel slopes, separated slopes, then rough '
                'ground to the end of the run', start_x_m=0.0,
                end_x_m=float(length_m) + 3.0, features=features,
                foot_trajectory=dict(body_raise_m=0.040, raise_start_x_m=0.2,
                                     raise_length_m=0.5))


def write_course(path: str, run_s: float) -> str:
    """Write the soak course long enough for ``run_s`` seconds of driving; return the path."""
    import yaml
    length = SPEED_M_PER_S * (run_s + 60.0) + 12.0
    with open(path, 'w', encoding='utf-8') as handle:
        yaml.safe_dump({'course': soak_course(length)}, handle, sort_keys=False)
    return path


# -- processes -----------------------------------------------------------------------------
def child_env(domain: int, from_source: bool) -> Dict[str, str]:
    """Return the environment of the started processes (loopback DDS, own domain)."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    if from_source:
        env['PYTHONPATH'] = os.pathsep.join(SOURCES + [env.get('PYTHONPATH', '')])
        # The workspace's config/, not an older install's (ament_index needs some path).
        env['AMENT_PREFIX_PATH'] = os.pathsep.join(
            [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
             if p and not p.startswith(os.path.join(TOP, 'install'))] or [sys.prefix])
    return env


def executable(package: str, exe: str, module: str, from_source: bool) -> List[str]:
    """Return the command that starts ``exe`` (install/ as ``ros2 run`` does, or source)."""
    if from_source:
        return [sys.executable, '-m', module]
    path = os.path.join(TOP, 'install', package, 'lib', package, exe)
    if not os.path.exists(path):
        raise SystemExit(f'[soak] {path} is missing: run make setup, or use --from-source')
    return [path]


def config(name: str) -> str:
    """Return the workspace's config file ``name`` (the README's --params-file)."""
    return os.path.join(TOP, 'config', name)


class Child:
    """One started process, its log file and its RSS samples."""

    def __init__(self, name: str, argv: List[str], env: Dict[str, str], log_dir: str):
        self.name = name
        self.argv = argv
        safe = name.replace('/', '_')
        self.log_path = os.path.join(log_dir, f'{safe}.log')
        self._log = open(self.log_path, 'w', encoding='utf-8')
        self.proc = subprocess.Popen(argv, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        self.rss: List[tuple] = []          # (t_s, rss_mb) after the warm-up
        self.exit_code: Optional[int] = None
        self.ended_early = False

    def rss_mb(self) -> Optional[float]:
        """Return the resident set size [MB] (None when the process is gone)."""
        try:
            with open(f'/proc/{self.proc.pid}/status', encoding='utf-8') as handle:
                for line in handle:
                    if line.startswith('VmRSS:'):
                        return int(line.split()[1]) / 1024.0
        except OSError:
            return None
        return None

    def sample(self, t_s: float) -> None:
        """Record one RSS sample."""
        value = self.rss_mb()
        if value is not None:
            self.rss.append((t_s, value))

    def alive(self) -> bool:
        """Return whether the process still runs."""
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 30.0, own_end_s: float = 0.0) -> Optional[int]:
        """
        End the process; return its exit code.

        :param timeout_s: after SIGINT, wait this long, then kill
        :param own_end_s: first wait this long for the process to end by itself
        """
        if own_end_s > 0.0:
            try:
                self.proc.wait(timeout=own_end_s)
            except subprocess.TimeoutExpired:
                pass
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
        try:
            self.exit_code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            self.exit_code = None
        self._log.close()
        return self.exit_code

    def log_tail(self, lines: int = 15) -> str:
        """Return the last lines of the process's output."""
        try:
            with open(self.log_path, encoding='utf-8', errors='replace') as handle:
                return ''.join(collections.deque(handle, maxlen=lines))
        except OSError:
            return ''

    def figures(self) -> dict:
        """Return RSS start, end, growth and the least-squares slope [MB/h]."""
        if not self.rss:
            return dict(rss_start_mb=None, rss_end_mb=None, rss_growth_mb=None,
                        rss_slope_mb_per_h=None)
        t = [s[0] for s in self.rss]
        r = [s[1] for s in self.rss]
        slope = 0.0
        if len(t) > 2 and t[-1] > t[0]:
            tm, rm = sum(t) / len(t), sum(r) / len(r)
            den = sum((x - tm) ** 2 for x in t)
            slope = sum((x - tm) * (y - rm) for x, y in zip(t, r)) / den * 3600.0
        return dict(rss_start_mb=r[0], rss_end_mb=r[-1], rss_growth_mb=r[-1] - r[0],
                    rss_peak_mb=max(r), rss_slope_mb_per_h=slope)


def start_busy(count: int) -> List[subprocess.Popen]:
    """Start ``count`` busy-loop processes (each keeps one core busy)."""
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass'])
            for _ in range(count)]


# -- the probe -----------------------------------------------------------------------------
class LatencyStats:
    """Force-sample-to-command latency in fixed 0.1 ms bins (bounded memory)."""

    def __init__(self) -> None:
        self.bins = [0] * (len(LATENCY_BINS_S) + 1)
        self.count = 0
        self.worst_s = 0.0
        self.late = 0

    def add(self, latency_s: float) -> None:
        """Count one command."""
        self.count += 1
        self.bins[bisect.bisect_left(LATENCY_BINS_S, latency_s)] += 1
        self.worst_s = max(self.worst_s, latency_s)
        self.late += int(latency_s > PERIOD_S)

    def quantile_s(self, q: float) -> Optional[float]:
        """Return the upper edge of the bin holding quantile ``q`` (None without data)."""
        if not self.count:
            return None
        target = q * self.count
        total = 0
        for k, n in enumerate(self.bins):
            total += n
            if total >= target:
                return LATENCY_BINS_S[k] if k < len(LATENCY_BINS_S) else self.worst_s
        return self.worst_s

    def figures(self) -> dict:
        """Return the figures of the report."""
        p99 = self.quantile_s(0.99)
        return dict(commands=self.count, latency_worst_ms=self.worst_s * 1e3,
                    latency_p99_ms=None if p99 is None else p99 * 1e3,
                    commands_later_than_period=self.late)


def make_probe(context):
    """Create the probe node (imported late: rclpy only once the environment is set)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_srvs.srv import SetBool

    from bitnaza_msgs_py import contract
    from bitnaza_msgs_py.qos import qos_for

    class Probe(Node):
        """Watches the graph: force samples, commands, diagnostics."""

        def __init__(self) -> None:
            super().__init__('soak_probe', context=context)
            self.counting = False
            self.force_samples = 0
            self.seen: 'collections.OrderedDict[tuple, float]' = collections.OrderedDict()
            self.latency = {leg: LatencyStats() for leg in contract.LEG_NUMBERS}
            self.mock: Dict[str, str] = {}
            self.mock_base: Optional[Dict[str, str]] = None
            self.enabled_seen = False
            self.stops: Dict[str, str] = {}
            self.enable_client = self.create_client(SetBool, contract.LEGS_ENABLE.name)
            self.create_subscription(JointState, contract.LEGS_FORCE.name, self._on_force,
                                     qos_for(contract.LEGS_FORCE))
            for leg in contract.LEG_NUMBERS:
                self.create_subscription(
                    JointState, contract.cylinder_command_topic(leg),
                    lambda msg, leg=leg: self._on_command(leg, msg),
                    qos_for(contract.CYLINDER_COMMAND))
            self.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                     self._on_diag, qos_for(contract.DIAGNOSTICS))

        @staticmethod
        def _key(msg) -> tuple:
            return (msg.header.stamp.sec, msg.header.stamp.nanosec)

        def _on_force(self, msg) -> None:
            self.force_samples += 1
            self.seen[self._key(msg)] = time.monotonic()
            while len(self.seen) > 256:
                self.seen.popitem(last=False)

        def _on_command(self, leg: int, msg) -> None:
            t = self.seen.get(self._key(msg))
            if t is not None and self.counting:
                self.latency[leg].add(time.monotonic() - t)

        def _on_diag(self, msg) -> None:
            for status in msg.status:
                level = status.level if isinstance(status.level, int) else \
                    int.from_bytes(status.level, 'little')
                if status.name == 'mock_hardware':
                    self.mock = {item.key: item.value for item in status.values}
                    if self.mock.get('enabled') == 'True':
                        self.enabled_seen = True
                    elif self.enabled_seen and self.counting:
                        self.stops.setdefault('mock_hardware', 'legs disabled: '
                                              + status.message)
                if level >= 2 and self.counting:
                    self.stops.setdefault(status.name, status.message)

        def late_cycles(self) -> dict:
            """Return the mock's ticks and late ticks since counting started."""
            if not self.mock or self.mock_base is None:
                return dict(ticks=None, late_cycles=None, late_percent=None)
            ticks = int(self.mock.get('ticks', 0)) - int(self.mock_base.get('ticks', 0))
            late = int(self.mock.get('overruns', 0)) - int(self.mock_base.get('overruns', 0))
            return dict(ticks=ticks, late_cycles=late,
                        late_percent=100.0 * late / ticks if ticks > 0 else None)

    return Probe()


# -- one run -------------------------------------------------------------------------------
def spin(executor, probe, seconds: float, until=None) -> bool:
    """Spin the probe for ``seconds`` or until ``until()``; return whether it became true."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if until is not None and until():
            return True
        executor.spin_once(timeout_sec=0.05)
    return bool(until()) if until is not None else False


def start_children(mode: str, args, course_path: str, log_dir: str) -> List[Child]:
    """Start the processes of ``mode``."""
    env = child_env(args.domain, args.from_source)
    clock = ['-p', 'use_sim_time:=true'] if args.sim_time else []
    if mode == 'single':
        # Bringup ends by itself just after the measurement (its duration counts from the
        # enable), so the soak's result does not depend on the signal path (tested apart).
        run_s = min(3600.0, args.warmup_s + args.duration_s + OWN_END_MARGIN_S)
        argv = executable('bitnaza_posture', 'bringup', 'bitnaza_posture.system.bringup',
                          args.from_source)
        argv += ['--ros-args', '--params-file', config('bringup.yaml'),
                 '-p', f'course:={course_path}', '-p', f'duration_s:={run_s}',
                 '-p', f'start_delay_s:={START_DELAY_S}', '-p', 'progress_period_s:=30.0',
                 '-p', f'sim_time:={"true" if args.sim_time else "false"}']
        return [Child('bringup', argv, env, log_dir)]
    children = []
    for name, package, exe, module, params, extra in SPLIT_NODES:
        argv = executable(package, exe, module, args.from_source)
        argv += ['--ros-args', *extra, '--params-file', config(params)]
        if name == 'mock_hardware':
            argv += ['-p', f'course:={course_path}', '-p', 'drive_after_enable:=true',
                     '-p', f'start_delay_s:={START_DELAY_S}', '-p', 'seed:=1']
            if args.sim_time:
                argv += ['-p', 'sim_time:=true']
        else:
            argv += clock
        children.append(Child(name, argv, env, log_dir))
    return children


def enable_legs(executor, probe, timeout_s: float) -> bool:
    """Call /legs/enable as the operator does, until it succeeds or ``timeout_s`` passes."""
    from std_srvs.srv import SetBool
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not probe.enable_client.wait_for_service(timeout_sec=0.5):
            spin(executor, probe, 0.2)
            continue
        # Enable once the controllers are up: every command topic has a publisher.
        if not spin(executor, probe, 2.0, until=lambda: all(
                probe.count_publishers(f'/leg_{i}/cylinder_command') for i in range(1, 7))):
            continue
        future = probe.enable_client.call_async(SetBool.Request(data=True))
        spin(executor, probe, 5.0, until=future.done)
        if future.done() and future.result() is not None and future.result().success:
            return True
        spin(executor, probe, 1.0)
    return False


def run_mode(mode: str, args, log_dir: str) -> dict:
    """Run one soak mode; return its report."""
    import rclpy
    from rclpy.context import Context

    from bitnaza_msgs_py.node_tools import make_executor
    course_path = write_course(os.path.join(log_dir, 'soak_course.yaml'),
                               args.warmup_s + args.duration_s)
    os.environ['ROS_DOMAIN_ID'] = str(args.domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    context = Context()
    rclpy.init(context=context)
    probe = make_probe(context)
    executor = make_executor('auto', context=context)
    executor.add_node(probe)
    children = start_children(mode, args, course_path, log_dir)
    measured = False
    report = dict(mode=mode, duration_s=args.duration_s, warmup_s=args.warmup_s,
                  sim_time=args.sim_time, busy=args.busy, processes=[], stops={},
                  problems=[])
    try:
        if mode == 'split':
            enabled = enable_legs(executor, probe, args.start_timeout_s)
        else:
            enabled = True
        enabled = enabled and spin(executor, probe, args.start_timeout_s,
                                   until=lambda: probe.enabled_seen)
        if not enabled:
            report['problems'].append('legs never enabled')
            return report
        spin(executor, probe, args.warmup_s,
             until=lambda: not all(c.alive() for c in children))
        probe.mock_base = dict(probe.mock)
        probe.counting = True
        t0 = time.monotonic()
        for child in children:
            child.sample(0.0)
        next_sample = args.sample_s
        while time.monotonic() - t0 < args.duration_s:
            spin(executor, probe, min(args.sample_s, max(0.0, t0 + args.duration_s
                                                         - time.monotonic())))
            now = time.monotonic() - t0
            if now >= next_sample or now >= args.duration_s:
                for child in children:
                    child.sample(now)
                next_sample += args.sample_s
            for child in children:
                if not child.alive() and not child.ended_early:
                    child.ended_early = True
                    probe.stops.setdefault(child.name,
                                           f'process ended (code {child.proc.returncode})')
            if all(c.ended_early for c in children):
                break
        spin(executor, probe, 1.5)       # the last diagnostics (1 Hz)
        for child in children:
            child.sample(time.monotonic() - t0)
        measured = True
    finally:
        for child in children:
            child.stop(own_end_s=(max(60.0, 0.5 * args.duration_s) if child.name == 'bringup'
                                  and measured else 0.0))
        report['stops'] = dict(probe.stops)
        late = probe.late_cycles()
        latency = {leg: stats.figures() for leg, stats in probe.latency.items()}
        for child in children:
            row = dict(name=child.name, pid=child.proc.pid, exit_code=child.exit_code,
                       **child.figures())
            if child.name in ('bringup', 'mock_hardware'):
                row.update(late)
            if child.name == 'bringup':
                row.update(_merge_latency(probe.latency.values()))
            elif child.name.startswith('leg_'):
                row.update(latency[int(child.name[4])])
            if child.exit_code != 0:
                row['log_tail'] = child.log_tail()
            report['processes'].append(row)
        report['force_samples'] = probe.force_samples
        executor.shutdown()
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
    return report


def _merge_latency(stats) -> dict:
    merged = LatencyStats()
    for s in stats:
        merged.count += s.count
        merged.worst_s = max(merged.worst_s, s.worst_s)
        merged.late += s.late
        merged.bins = [a + b for a, b in zip(merged.bins, s.bins)]
    return merged.figures()


# -- the report ----------------------------------------------------------------------------
def verdict(report: dict, args) -> List[str]:
    """Return the targets a run missed (empty: all met)."""
    missed = list(report['problems'])
    for row in report['processes']:
        growth = row.get('rss_growth_mb')
        if growth is None:
            missed.append(f"{row['name']}: no RSS samples")
        elif growth >= args.max_rss_growth_mb:
            missed.append(f"{row['name']}: RSS grew {growth:.1f} MB "
                          f'(target < {args.max_rss_growth_mb:g} MB)')
        late = row.get('late_percent')
        if late is not None and late >= args.max_late_percent:
            missed.append(f"{row['name']}: {late:.2f} % late cycles "
                          f'(target < {args.max_late_percent:g} %)')
        if row.get('exit_code') != 0:
            missed.append(f"{row['name']}: exit code {row.get('exit_code')}")
    for name, message in report['stops'].items():
        missed.append(f'stop: {name}: {message}')
    return missed


def _fmt(value, spec: str, unit: str = '') -> str:
    return '-' if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f'{value:{spec}}{unit}'


def format_report(report: dict, missed: List[str]) -> str:
    """Return the report of one mode as text."""
    what = 'bringup, one process' if report['mode'] == 'single' else \
        "one process per node, as the README's ros2 run lines"
    lines = [f"== soak {report['mode']} ({what}): {report['duration_s']:.0f} s after a "
             f"{report['warmup_s']:.0f} s warm-up, clock {'sim' if report['sim_time'] else 'wall'}"
             + (f", {report['busy']} busy-loop processes" if report['busy'] else ''),
             f"{'process':26s} {'RSS start':>10s} {'RSS end':>9s} {'growth':>8s} "
             f"{'slope':>11s} {'late cycles':>22s} {'worst':>8s} {'p99':>7s} "
             f"{'> 4 ms':>7s} exit"]
    for row in report['processes']:
        late = '-'
        if row.get('ticks') is not None:
            late = f"{row['late_cycles']} / {row['ticks']} ({_fmt(row['late_percent'], '.2f')} %)"
        lines.append(
            f"{row['name']:26s} {_fmt(row['rss_start_mb'], '8.1f', ' MB'):>10s} "
            f"{_fmt(row['rss_end_mb'], '6.1f', ' MB'):>9s} "
            f"{_fmt(row['rss_growth_mb'], '+5.1f', ' MB'):>8s} "
            f"{_fmt(row['rss_slope_mb_per_h'], '+6.1f', ' MB/h'):>11s} {late:>22s} "
            f"{_fmt(row.get('latency_worst_ms'), '.1f', ' ms'):>8s} "
            f"{_fmt(row.get('latency_p99_ms'), '.1f', ' ms'):>7s} "
            f"{_fmt(row.get('commands_later_than_period'), 'd'):>7s} {row['exit_code']}")
    stops = report['stops']
    lines.append('stops: ' + (', '.join(f'{k}: {v}' for k, v in stops.items())
                              if stops else 'none'))
    lines.append('targets: ' + ('met' if not missed else 'MISSED: ' + '; '.join(missed)))
    for row in report['processes']:
        if row.get('log_tail'):
            lines.append(f"-- {row['name']} (exit {row['exit_code']}), last lines:\n"
                         + row['log_tail'].rstrip())
    return '\n'.join(lines)


def parse_args(argv=None):
    """Return the command-line options."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--duration-s', type=float,
                        default=float(os.environ.get('SOAK_S', 1800.0)),
                        help='measured time per mode after the warm-up (default SOAK_S or '
                        '1800)')
    parser.add_argument('--warmup-s', type=float, default=20.0,
                        help='time from the enable to the first RSS sample')
    parser.add_argument('--sample-s', type=float, default=5.0, help='RSS sample period')
    parser.add_argument('--mode', choices=['both', 'single', 'split'], default='both')
    parser.add_argument('--domain', type=int,
                        default=int(os.environ.get('SOAK_DOMAIN_ID', 68)),
                        help='ROS_DOMAIN_ID of the run (default SOAK_DOMAIN_ID or 68)')
    parser.add_argument('--from-source', action='store_true',
                        help='run the nodes from src/ (python -m) instead of install/')
    parser.add_argument('--sim-time', action='store_true',
                        help='the mock publishes /clock; every node uses sim time')
    parser.add_argument('--busy', type=int, default=0,
                        help='busy-loop processes running meanwhile (load)')
    parser.add_argument('--max-rss-growth-mb', type=float, default=5.0)
    parser.add_argument('--max-late-percent', type=float, default=1.0)
    parser.add_argument('--start-timeout-s', type=float, default=90.0)
    parser.add_argument('--json', default='', help='write the reports here')
    parser.add_argument('--title', default='soak')
    return parser.parse_args(argv)


def main(argv=None) -> int:
    """Run the soak; return 0 when every target is met."""
    args = parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(args.domain)
    for path in SOURCES:
        if path not in sys.path:
            sys.path.insert(0, path)
    modes = ['single', 'split'] if args.mode == 'both' else [args.mode]
    reports, all_missed = [], []
    busy = start_busy(args.busy)
    try:
        for mode in modes:
            with tempfile.TemporaryDirectory(prefix=f'soak_{mode}_') as log_dir:
                print(f'[{args.title}] {mode}: starting (domain {args.domain}, '
                      f"{'source' if args.from_source else 'install'}); "
                      f'{args.warmup_s:.0f} s warm-up + {args.duration_s:.0f} s', flush=True)
                report = run_mode(mode, args, log_dir)
            missed = verdict(report, args)
            report['missed'] = missed
            print(format_report(report, missed), flush=True)
            reports.append(report)
            all_missed += missed
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as handle:
            json.dump(reports, handle, indent=2)
    return 0 if not all_missed else 1


if __name__ == '__main__':
    sys.exit(main())
