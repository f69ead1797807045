"""
Bringup: the whole BITNAZA graph in one process, a launch-free stand-in for a launch file.

``ros2 run bitnaza_posture bringup --ros-args --params-file config/bringup.yaml`` starts, on
one executor, the hardware (``mock``: the mock robot's topic face; ``mock_wire``: the mock
robot behind the device emulators with the real ``mti300_driver`` and ``leg_can_driver`` in
the loop; ``robot``: the two drivers on the real devices), the posture planner and six
funnel controllers (or six impedance controllers). Each node keeps its own parameter file
from ``share/<pkg>/config`` and stays runnable alone with ``ros2 run``. On the mock, bringup
enables the legs once every force sensor reports (``enable_legs``); with ``hardware: robot``
it never does unless ``auto_enable_on_robot`` (read-only, default false) is set on purpose:
the real legs move only after an operator's ``/legs/enable``. Bringup enables at most once
per process, never again after a stop, recover or bus return. It prints a progress line
while running and the posture report at the end (roll and pitch variation and range, force
errors per leg, events, violations, watchdog stops). Every buffer it keeps is bounded
(streaming statistics, decimated records for figures). ``bringup --help`` prints the usage.
"""
import gc
import json
import math
import sys
import time
import traceback
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.config import config_file
from bitnaza_msgs_py.messages import (ContractError, joint_values, parse_funnel_state,
                                      parse_imu)
from bitnaza_msgs_py.node_tools import (init_process, make_executor, ParameterSet,
                                        StopSignals)
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.funnel import DEFAULT_A_N, DEFAULT_B_PER_S, DEFAULT_XI_N

HARDWARE = ('mock', 'mock_wire', 'robot')
ENABLE_TIMEOUT_S = 30.0
CONTROLLERS = ('funnel', 'impedance')
RO = dict(read_only=True)
# Bringup's parameters: (name, kind, default, description, declaration options); the node
# declares them from this table and ``bringup --help`` prints it.
PARAMETERS = [
    ('hardware', 'string', 'mock', 'what stands for the robot',
     dict(choices=list(HARDWARE), **RO)),
    ('controller', 'string', 'funnel', 'leg force controller',
     dict(choices=list(CONTROLLERS), **RO)),
    ('course', 'string', 'parallel', 'mock robot course (flat, parallel, separated, rough '
     'or a YAML path)', RO),
    ('funnel.a', 'float', DEFAULT_A_N, 'funnel a of all six legs',
     dict(unit='N', low=0.0, high=1e5, open_low=True, **RO)),
    ('funnel.b', 'float', DEFAULT_B_PER_S, 'funnel b of all six legs',
     dict(unit='1/s', low=0.0, high=1e3, open_low=True, **RO)),
    ('funnel.xi', 'float', DEFAULT_XI_N, 'funnel xi of all six legs',
     dict(unit='N', low=0.0, high=1e5, open_low=True, **RO)),
    ('duration_s', 'float', 0.0, 'run time; 0: the mock course duration plus settle time, '
     'or until Ctrl-C on the robot', dict(unit='s', low=0.0, high=3600.0, **RO)),
    ('start_delay_s', 'float', 3.0, 'mock robot stands this long before driving',
     dict(unit='s', low=0.0, high=60.0, **RO)),
    ('speed_m_per_s', 'float', 0.3, 'mock robot forward speed',
     dict(unit='m/s', low=0.0, high=3.0, **RO)),
    ('seed', 'int', 1, 'mock robot noise seed', dict(low=0, high=2 ** 31 - 1, **RO)),
    ('enable_legs', 'bool', True, 'call /legs/enable once every force sensor reports (mock '
     'hardware; with hardware robot only if auto_enable_on_robot is also set)', {}),
    ('auto_enable_on_robot', 'bool', False, 'with hardware robot: let enable_legs enable '
     'the real legs by itself, once per start of bringup (false: the legs move only after '
     'an operator calls /legs/enable)', RO),
    ('sim_time', 'bool', False, 'mock hardware only: the mock is the clock of the graph '
     '(publishes /clock, one fixed physics step per tick) and every node runs with '
     'use_sim_time, so a starved process slows simulated time instead of starving the '
     'controllers; duration_s then counts simulated time', RO),
    ('progress_period_s', 'float', 1.0, 'progress line period (0: none)',
     dict(unit='s', low=0.0, high=60.0)),
    ('executor', 'string', 'auto', 'rclpy executor (auto: the EventsExecutor)',
     dict(choices=['auto', 'events', 'single'], **RO)),
    ('report_json', 'string', '', 'write the posture report here (empty: no file)', {}),
]


def usage() -> str:
    """Return ``bringup --help``: how to start it and every parameter with its default."""
    lines = [
        'usage: ros2 run bitnaza_posture bringup [-h] --ros-args '
        '[--params-file config/bringup.yaml] [-p name:=value ...]',
        '',
        'The whole BITNAZA graph in one process: hardware (mock, mock_wire or robot), the',
        'posture planner and six leg controllers; prints progress and the posture report.',
        'With hardware robot the legs stay disabled until an operator calls /legs/enable',
        '(unless auto_enable_on_robot is set on purpose). Ctrl-C (or SIGTERM, SIGHUP,',
        'SIGQUIT) stops the legs and ends the run.',
        '',
        'parameters (default):']
    for name, kind, default, description, options in PARAMETERS:
        unit = f" [{options['unit']}]" if 'unit' in options else ''
        extra = f", one of {options['choices']}" if 'choices' in options else ''
        ro = ', read-only' if options.get('read_only') else ''
        lines.append(f'  {name} ({kind}, {default!r}){unit}: {description}{extra}{ro}')
    return '\n'.join(lines)


def wants_help(args: Sequence[str]) -> bool:
    """Return whether the command line (before ``--ros-args``) asks for ``-h``/``--help``."""
    own = list(args[1:])
    if '--ros-args' in own:
        own = own[:own.index('--ros-args')]
    return '-h' in own or '--help' in own


class RunningStats:
    """Streaming statistics of one signal: count, min, max, mean and variance (Welford)."""

    __slots__ = ('count', 'min', 'max', 'mean', '_m2')

    def __init__(self) -> None:
        self.count = 0
        self.min = math.inf
        self.max = -math.inf
        self.mean = 0.0
        self._m2 = 0.0

    def add(self, value: float) -> None:
        """Add one finite sample."""
        self.count += 1
        if value < self.min:
            self.min = value
        if value > self.max:
            self.max = value
        delta = value - self.mean
        self.mean += delta / self.count
        self._m2 += delta * (value - self.mean)

    @property
    def range(self) -> float:
        """Return max - min (nan without samples)."""
        return self.max - self.min if self.count else math.nan

    @property
    def std(self) -> float:
        """Return the population standard deviation (nan without samples)."""
        return math.sqrt(self._m2 / self.count) if self.count else math.nan


class DecimatedRecord:
    """
    A bounded record of a whole run for figures: at most ``capacity`` rows, evenly decimated.

    Rows are kept every ``stride``-th sample; when the record fills up every second row is
    dropped and the stride doubles, so the record always spans the run from its start with
    between ``capacity / 2`` and ``capacity`` rows. A column named in ``sticky`` keeps the
    maximum of the samples a kept row stands for (an event between two kept rows is not lost).
    Memory is allocated once (numpy), nothing grows with the run's length.
    """

    def __init__(self, columns: int, capacity: int = 4096, sticky: Optional[int] = None):
        if capacity < 2 or capacity % 2:
            raise ValueError(f'capacity must be even and >= 2, got {capacity}')
        self._rows = np.zeros((capacity, columns))
        self._capacity = capacity
        self._sticky = sticky
        self._length = 0
        self._stride = 1
        self._seen = 0
        self._pending = 0.0

    def __len__(self) -> int:
        """Return the number of rows kept."""
        return self._length

    @property
    def stride(self) -> int:
        """Return how many samples one kept row stands for."""
        return self._stride

    def append(self, *row: float) -> None:
        """Offer one sample; it is kept when it falls on the stride."""
        sticky = self._sticky
        if sticky is not None:
            self._pending = max(self._pending, row[sticky])
        self._seen += 1
        if (self._seen - 1) % self._stride:
            return
        if self._length == self._capacity:
            rows = self._rows
            if sticky is not None:
                np.maximum(rows[0::2, sticky], rows[1::2, sticky], out=rows[0::2, sticky])
            half = self._capacity // 2
            rows[:half] = rows[0::2]
            self._length = half
            self._stride *= 2
            # The sample seen now lies on the old stride; keep it only on the new one.
            if (self._seen - 1) % self._stride:
                return
        self._rows[self._length] = row
        if sticky is not None:
            self._rows[self._length, sticky] = self._pending
            self._pending = 0.0
        self._length += 1

    def array(self) -> np.ndarray:
        """Return the kept rows (a copy), one row per kept sample."""
        return self._rows[:self._length].copy()


class PostureMonitor:
    """
    Collects the posture report from the graph's topics (ROS-free bookkeeping).

    Every buffer is bounded, so bringup can run for hours: the report's figures are streaming
    statistics (min, max, mean and variance of roll and pitch; force-error min and max; counts)
    and the figures' samples a :class:`DecimatedRecord` per stream.
    """

    def __init__(self, skip_s: Sequence[float] = (0.0, 1.0), record_rows: int = 4096) -> None:
        """
        Create an empty monitor.

        :param skip_s: the windows the angle statistics are kept for, each starting this
            long after the first IMU sample [s]; :meth:`summary` accepts these
        :param record_rows: rows of each bounded record for figures
        """
        self.imu_t0_s: Optional[float] = None
        self.last_roll_rad: Optional[float] = None
        self.last_pitch_rad: Optional[float] = None
        self._angle_stats: Dict[float, Tuple[RunningStats, RunningStats]] = {
            float(s): (RunningStats(), RunningStats()) for s in skip_s}
        self.error_min_n = [math.inf] * contract.LEG_COUNT
        self.error_max_n = [-math.inf] * contract.LEG_COUNT
        self.events = [0] * contract.LEG_COUNT
        self.violations = [0] * contract.LEG_COUNT
        self.funnel_ticks = [0] * contract.LEG_COUNT
        # (time_s, roll_rad, pitch_rad) and per leg (time_s, error_n, funnel_n, event)
        self.imu_record = DecimatedRecord(3, record_rows)
        self.funnel_records = [DecimatedRecord(4, record_rows, sticky=3)
                               for _ in contract.LEG_NUMBERS]
        self.watchdog_stops: Dict[str, str] = {}
        self.hardware_stops: Dict[str, str] = {}     # drivers' or mock's ERROR, first one
        self.hardware_overruns = 0
        self.force_samples = 0
        self.nonzero_commands_after_stop = 0
        self.commands = 0
        self.first_force_wall_s: Optional[float] = None

    def add_imu(self, t_s: float, roll_rad: float, pitch_rad: float) -> None:
        """Record one IMU sample."""
        if self.imu_t0_s is None:
            self.imu_t0_s = t_s
        self.last_roll_rad, self.last_pitch_rad = roll_rad, pitch_rad
        roll_deg, pitch_deg = math.degrees(roll_rad), math.degrees(pitch_rad)
        for skip, (roll, pitch) in self._angle_stats.items():
            if t_s >= self.imu_t0_s + skip:
                roll.add(roll_deg)
                pitch.add(pitch_deg)
        self.imu_record.append(t_s, roll_rad, pitch_rad)

    def add_funnel_state(self, leg: int, record: Dict[str, float], count_errors: bool) -> None:
        """Record one funnel-state message of ``leg``."""
        i = leg - 1
        self.funnel_ticks[i] += 1
        self.events[i] = max(self.events[i], int(record['event_count']))
        if record['violation'] > 0.5:
            self.violations[i] += 1
        e = record['error_n']
        self.funnel_records[i].append(record['time_s'], e, record['funnel_n'],
                                      1.0 if record['event'] > 0.5 else 0.0)
        if count_errors and math.isfinite(e):
            self.error_min_n[i] = min(self.error_min_n[i], e)
            self.error_max_n[i] = max(self.error_max_n[i], e)

    def worst_error_n(self) -> Optional[float]:
        """Return the largest |force error| counted so far [N] (None before any)."""
        return max((max(abs(lo), abs(hi)) for lo, hi in zip(self.error_min_n, self.error_max_n)
                    if math.isfinite(lo)), default=None)

    def summary(self, skip_s: float = 0.0) -> Dict[str, object]:
        """Return the posture report; angles from IMU samples later than ``skip_s``."""
        try:
            roll, pitch = self._angle_stats[float(skip_s)]
        except KeyError:
            raise ValueError(f'skip_s {skip_s} is not one of the kept windows '
                             f'{sorted(self._angle_stats)}') from None
        out: Dict[str, object] = {'imu_samples': roll.count, 'force_samples':
                                  self.force_samples}
        if roll.count:
            out.update(roll_min_deg=roll.min, roll_max_deg=roll.max,
                       roll_range_deg=roll.max - roll.min, pitch_min_deg=pitch.min,
                       pitch_max_deg=pitch.max, pitch_range_deg=pitch.max - pitch.min)
            which = 'roll' if out['roll_range_deg'] >= out['pitch_range_deg'] else 'pitch'
            out.update(angle=which, angle_range_deg=out[f'{which}_range_deg'],
                       roll_mean_deg=roll.mean, roll_std_deg=roll.std,
                       pitch_mean_deg=pitch.mean, pitch_std_deg=pitch.std)
        out.update(force_error_min_n=[None if math.isinf(v) else v for v in self.error_min_n],
                   force_error_max_n=[None if math.isinf(v) else v for v in self.error_max_n],
                   events=list(self.events), violations=list(self.violations),
                   funnel_ticks=list(self.funnel_ticks),
                   watchdog_stops=dict(self.watchdog_stops),
                   hardware_stops=dict(self.hardware_stops),
                   hardware_overruns=self.hardware_overruns)
        return out


def format_report(summary: Dict[str, object], title: str) -> str:
    """Return the posture report as text."""
    lines = [f'== {title}']
    if 'roll_range_deg' in summary:
        lines.append(f"roll  {summary['roll_min_deg']:+.3f} .. {summary['roll_max_deg']:+.3f} "
                     f"deg  (range {summary['roll_range_deg']:.3f} deg)")
        lines.append(f"pitch {summary['pitch_min_deg']:+.3f} .. "
                     f"{summary['pitch_max_deg']:+.3f} deg  "
                     f"(range {summary['pitch_range_deg']:.3f} deg)")
    else:
        lines.append('no IMU samples received')
    lines.append('leg  E-force min .. max [N]   range [N]  events  violations')
    for i in range(contract.LEG_COUNT):
        lo, hi = summary['force_error_min_n'][i], summary['force_error_max_n'][i]
        if lo is None:
            lines.append(f'  {i + 1}  (no funnel state)')
            continue
        lines.append(f'  {i + 1}  {lo:+8.1f} .. {hi:+8.1f}   {hi - lo:8.1f}  '
                     f"{summary['events'][i]:6d}  {summary['violations'][i]:10d}")
    stops = summary['watchdog_stops']
    lines.append('watchdog stops: ' + (', '.join(f'{k}: {v}' for k, v in stops.items())
                                       if stops else 'none'))
    hardware = summary.get('hardware_stops') or {}
    lines.append('hardware stops: ' + (', '.join(f'{k}: {v}' for k, v in hardware.items())
                                       if hardware else 'none'))
    return '\n'.join(lines)


class BringupNode(Node):
    """The bringup's own node: parameters, legs enable, progress and the posture report."""

    def __init__(self, **kwargs) -> None:
        super().__init__('bringup', **kwargs)
        p = ParameterSet(self)
        self.params = p
        declarers = {'float': p.declare_float, 'int': p.declare_int, 'bool': p.declare_bool,
                     'string': p.declare_string}
        for name, kind, default, description, options in PARAMETERS:
            declarers[kind](name, default, description, **options)
        p.add_check(lambda v: 'sim_time needs mock hardware (mock or mock_wire)'
                    if v['sim_time'] and v['hardware'] == 'robot' else None)
        p.finish()
        self.monitor = PostureMonitor()
        self.enabled = False
        self._enable_future = None
        self._start_wall_s = time.monotonic()
        self._enable_wall_s: Optional[float] = None
        self.enabled_wall_s: Optional[float] = None
        self._enable_client = self.create_client(SetBool, contract.LEGS_ENABLE.name)
        self.create_subscription(Imu, contract.IMU_DATA.name, self._on_imu,
                                 qos_for(contract.IMU_DATA))
        self.create_subscription(JointState, contract.LEGS_FORCE.name, self._on_force,
                                 qos_for(contract.LEGS_FORCE))
        self.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                 self._on_diagnostics, qos_for(contract.DIAGNOSTICS))
        for leg in contract.LEG_NUMBERS:
            self.create_subscription(
                Float64MultiArray, contract.funnel_state_topic(leg),
                lambda msg, leg=leg: self._on_funnel_state(leg, msg),
                qos_for(contract.FUNNEL_STATE))
        self._last_force = None
        self._enable_attempts = 0
        self._first_attempt_wall_s: Optional[float] = None
        self.enable_given_up = False
        if p.values['hardware'] == 'robot':
            self.get_logger().info(
                'legs stay disabled until an operator enables them: ros2 service call '
                f'{contract.LEGS_ENABLE.name} std_srvs/srv/SetBool "{{data: true}}"'
                if not p.values['auto_enable_on_robot'] else
                'auto_enable_on_robot is set: bringup enables the real legs once, as soon '
                'as every force sensor reports')
        period = p.values['progress_period_s']
        if period > 0.0:
            self.create_timer(period, self._progress)

    @property
    def value(self):
        """Return the parameter values."""
        return self.params.values

    @property
    def auto_enables(self) -> bool:
        """Return whether bringup itself calls /legs/enable (see :func:`auto_enable_allowed`)."""
        return auto_enable_allowed(self.value)

    def _on_imu(self, msg: Imu) -> None:
        try:
            sample = parse_imu(msg)
        except ContractError:
            return
        self.monitor.add_imu(sample.stamp_s, sample.roll_rad, sample.pitch_rad)

    def _on_force(self, msg: JointState) -> None:
        try:
            forces = joint_values(msg, 'effort')
        except ContractError:
            return
        self.monitor.force_samples += 1
        self._last_force = forces
        # Bringup enables the legs at most once per process: never again after a stop,
        # recover or bus return (the drivers keep the legs disabled until enabled again).
        if self.enabled or self.enable_given_up or self._enable_future is not None \
                or not self.auto_enables or not all(math.isfinite(f) for f in forces):
            return
        now = time.monotonic()
        if self._first_attempt_wall_s is None:
            self._first_attempt_wall_s = now
        elif self.value['hardware'] == 'robot' \
                and now - self._first_attempt_wall_s > ENABLE_TIMEOUT_S:
            # On the robot a refused enable is not retried for ever: a drive that becomes
            # ready much later must not start moving without an operator.
            self.enable_given_up = True
            self.get_logger().warning(
                f'legs not enabled after {ENABLE_TIMEOUT_S:.0f} s of attempts: bringup stops '
                'trying; enable them by hand')
            return
        if self._enable_client.service_is_ready():
            self._enable_attempts += 1
            self._enable_future = self._enable_client.call_async(SetBool.Request(data=True))
            self._enable_future.add_done_callback(self._on_enabled)

    def _on_enabled(self, future) -> None:
        result = future.result()
        if result is not None and result.success:
            self.enabled = True
            self._enable_wall_s = time.monotonic()
            self.enabled_wall_s = self._enable_wall_s
            self.get_logger().info(f'legs enabled: {result.message}')
        else:
            if result is not None and self._enable_attempts == 1:
                self.get_logger().warning(f'legs enable refused: {result.message}; retrying')
            self._enable_future = None     # try again on the next force sample

    def _on_funnel_state(self, leg: int, msg: Float64MultiArray) -> None:
        try:
            record = parse_funnel_state(msg)
        except ContractError:
            return
        self.monitor.add_funnel_state(leg, record, self._settled())

    def _settled(self) -> bool:
        # Force errors and stops count once the legs are enabled and a second has passed
        # (start-up: reliable topics still matching, controllers taking their first F*).
        return self._enable_wall_s is not None and time.monotonic() - self._enable_wall_s > 1.0

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        error = int.from_bytes(DiagnosticStatus.ERROR, 'little')
        for status in msg.status:
            level = status.level if isinstance(status.level, int) else \
                int.from_bytes(status.level, 'little')
            if status.name == 'mock_hardware':
                for item in status.values:
                    if item.key == 'overruns':
                        self.monitor.hardware_overruns = int(item.value)
            if level != error or not self._settled():
                continue
            if 'controller' in status.name:
                self.monitor.watchdog_stops.setdefault(status.name, status.message)
            elif 'planner' not in status.name:
                self.monitor.hardware_stops.setdefault(status.name, status.message)

    def _progress(self) -> None:
        m = self.monitor
        print(progress_line(time.monotonic() - self._start_wall_s, self.enabled,
                            m.last_roll_rad, m.last_pitch_rad, m.worst_error_n(),
                            sum(m.events), sum(m.violations), len(m.watchdog_stops)),
              flush=True)


def auto_enable_allowed(values: Dict[str, object]) -> bool:
    """
    Return whether bringup may call /legs/enable by itself.

    On the mock (``mock``, ``mock_wire``): ``enable_legs``. With ``hardware: robot`` only
    when the user also set the read-only ``auto_enable_on_robot`` on purpose: otherwise the
    real legs move only after an operator's ``/legs/enable``.
    """
    if not values['enable_legs']:
        return False
    return values['hardware'] != 'robot' or bool(values['auto_enable_on_robot'])


def progress_line(t_s: float, enabled: bool, roll_rad: Optional[float],
                  pitch_rad: Optional[float], worst_error_n: Optional[float], events: int,
                  violations: int, stops: int) -> str:
    """Return the progress line; a figure without data yet reads ``waiting``, never nan."""
    def finite(value: Optional[float]) -> bool:
        return value is not None and math.isfinite(value)

    if finite(roll_rad) and finite(pitch_rad):
        angles = (f'roll {math.degrees(roll_rad):+6.2f} deg  '
                  f'pitch {math.degrees(pitch_rad):+6.2f} deg')
    else:
        angles = 'roll/pitch waiting'
    worst = f'{worst_error_n:7.1f} N' if finite(worst_error_n) else 'waiting'
    return (f'[bringup] t {t_s:6.1f} s  {"enabled " if enabled else "disabled"}  '
            f'{angles}  |e|max {worst}  events {events:4d}  violations {violations}  '
            f'stops {stops}')


def build_graph(bringup: BringupNode, context=None) -> List[Node]:
    """Create the hardware, planner and controller nodes bringup's parameters ask for."""
    from bitnaza_posture.funnel_controller_node import FunnelControllerNode
    from bitnaza_posture.impedance_controller_node import ImpedanceControllerNode
    from bitnaza_posture.posture_planner_node import PosturePlannerNode
    v = bringup.value
    nodes: List[Node] = []

    def params_file(package, name):
        return ['--ros-args', '--params-file', config_file(package, name)]

    mock_overrides = [Parameter('course', value=v['course']),
                      Parameter('drive_after_enable', value=True),
                      Parameter('start_delay_s', value=v['start_delay_s']),
                      Parameter('speed_m_per_s', value=v['speed_m_per_s']),
                      Parameter('seed', value=v['seed'])]
    # With sim_time the mock publishes /clock and every other node follows it.
    clock = [Parameter('use_sim_time', value=True)] if v['sim_time'] else []
    if v['sim_time']:
        mock_overrides.append(Parameter('sim_time', value=True))
    if v['hardware'] == 'mock':
        from bitnaza_drivers.mock.mock_hardware_node import MockHardwareNode
        nodes.append(MockHardwareNode(context=context,
                                      cli_args=params_file('bitnaza_drivers',
                                                           'mock_hardware.yaml'),
                                      parameter_overrides=mock_overrides))
    elif v['hardware'] == 'mock_wire':
        from bitnaza_drivers.mock.mock_wire import build_mock_wire_graph
        nodes += build_mock_wire_graph(context=context, mock_overrides=mock_overrides)
    else:
        from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
        from bitnaza_drivers.imu.mti300_node import Mti300DriverNode
        nodes.append(Mti300DriverNode(context=context, cli_args=params_file(
            'bitnaza_drivers', 'mti300_driver.yaml')))
        nodes.append(LegCanDriverNode(context=context, cli_args=params_file(
            'bitnaza_drivers', 'leg_can_driver.yaml')))
    nodes.append(PosturePlannerNode(context=context, cli_args=params_file(
        'bitnaza_posture', 'posture_planner.yaml'), parameter_overrides=list(clock)))
    for leg in contract.LEG_NUMBERS:
        if v['controller'] == 'funnel':
            nodes.append(FunnelControllerNode(
                context=context, namespace=contract.leg_namespace(leg),
                cli_args=params_file('bitnaza_posture', 'funnel_controller.yaml'),
                parameter_overrides=[Parameter('leg', value=leg),
                                     Parameter('funnel.a', value=v['funnel.a']),
                                     Parameter('funnel.b', value=v['funnel.b']),
                                     Parameter('funnel.xi', value=v['funnel.xi'])]
                + clock))
        else:
            nodes.append(ImpedanceControllerNode(
                context=context, namespace=contract.leg_namespace(leg),
                cli_args=params_file('bitnaza_posture', 'impedance_controller.yaml'),
                parameter_overrides=[Parameter('leg', value=leg)] + clock))
    return nodes


def run_duration_s(bringup: BringupNode) -> float:
    """Return how long bringup runs (inf: until Ctrl-C)."""
    v = bringup.value
    if v['duration_s'] > 0.0:
        return v['duration_s']
    if v['hardware'] == 'robot':
        return math.inf
    from bitnaza_drivers.mock.courses import load_course
    course = load_course(v['course'], seed=v['seed'])
    # From the legs' enable (the mock waits for it): the stand-still delay, the crossing and
    # a second to come to rest.
    return 1.0 + course.duration_s(v['speed_m_per_s'], v['start_delay_s'])


class BringupSession:
    """
    The running graph: bringup's node, the nodes it started and one executor.

    ``run()`` uses it to run to the end; tests use it to act mid-run (set a parameter,
    inject a fault) between calls of :meth:`spin_for`.
    """

    def __init__(self, context=None, parameter_overrides=None, cli_args=None) -> None:
        self.context = context
        self.stop: Optional[StopSignals] = None      # run() sets the process's signals
        self.bringup = BringupNode(context=context, cli_args=cli_args,
                                   parameter_overrides=parameter_overrides or [])
        self.nodes = build_graph(self.bringup, context)
        self.executor = make_executor(self.bringup.value['executor'], context=context)
        for node in [self.bringup, *self.nodes]:
            self.executor.add_node(node)
        self.duration_s = run_duration_s(self.bringup)
        self.destroyed: List[str] = []
        # Real-time habit: the graph is built, move every object alive now out of the
        # collector's reach, so a full collection never walks them mid-run (a 100 ms pause
        # stalls the 250 Hz loop past its watchdogs).
        gc.collect()
        gc.freeze()
        self.started_wall_s = time.monotonic()
        self._cpu0 = time.process_time()
        v = self.bringup.value
        self.title = (f"{v['controller']} on {v['hardware']}, course {v['course']}"
                      + (f", funnel [{v['funnel.a']:g}, {v['funnel.b']:g}, {v['funnel.xi']:g}]"
                         if v['controller'] == 'funnel' else ''))

    def node(self, name: str, namespace: str = '/') -> Node:
        """Return a started node by name and namespace."""
        for node in [self.bringup, *self.nodes]:
            if node.get_name() == name and node.get_namespace() == namespace:
                return node
        raise KeyError(f'no node {namespace.rstrip("/")}/{name} in the graph')

    def spin_for(self, seconds: float, until=None) -> bool:
        """Spin for ``seconds`` or until ``until()`` is true; return whether it became true."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and self.context_ok():
            if until is not None and until():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return bool(until()) if until is not None else False

    def run_to_end(self) -> None:
        """Wait for the legs' enable (if bringup enables them), then run the duration."""
        if self.bringup.auto_enables and not math.isinf(self.duration_s):
            if not self.spin_for(ENABLE_TIMEOUT_S, until=lambda: self.bringup.enabled):
                print(f'[bringup] legs not enabled after {ENABLE_TIMEOUT_S:.0f} s: stopping',
                      flush=True)
                return
        if self.bringup.value['sim_time'] and not math.isinf(self.duration_s):
            # (helper D) duration_s is simulated time: a starved run lasts longer in wall
            # time but crosses the whole course. The mock's clock is the simulated one.
            clock = self.nodes[0].get_clock()
            end_ns = clock.now().nanoseconds + int(self.duration_s * 1e9)
            self.spin_for(20.0 * self.duration_s + 60.0,
                          until=lambda: clock.now().nanoseconds >= end_ns)
            return
        self.spin_for(self.duration_s)

    def elapsed_s(self) -> float:
        """Return the wall time since the session started [s]."""
        return time.monotonic() - self.started_wall_s

    def context_ok(self) -> bool:
        """Return whether the rclpy context is still up and no stop signal came."""
        return rclpy.ok(context=self.context) and not (self.stop is not None
                                                       and self.stop.requested)

    def summary(self) -> Dict[str, object]:
        """Return the posture report so far."""
        v = self.bringup.value
        wall = time.monotonic() - self.started_wall_s
        summary = self.bringup.monitor.summary(skip_s=1.0)
        summary.update(title=self.title, wall_time_s=wall,
                       cpu_fraction_of_one_core=(time.process_time() - self._cpu0)
                       / max(wall, 1e-9), legs_enabled=self.bringup.enabled,
                       enable_delay_s=(None if self.bringup.enabled_wall_s is None else
                                       self.bringup.enabled_wall_s - self.started_wall_s),
                       bringup_enables=self.bringup.auto_enables,
                       hardware=v['hardware'], controller=v['controller'], course=v['course'],
                       funnel=[v['funnel.a'], v['funnel.b'], v['funnel.xi']])
        return summary

    def close(self) -> None:
        """Stop the executor and destroy every node (each one, even if another fails)."""
        self.executor.shutdown()
        destroyed, failed = [], []
        for node in [*self.nodes, self.bringup]:
            name = node.get_fully_qualified_name()
            try:
                node.destroy_node()
                destroyed.append(name)
            except Exception as exc:     # every node gets its turn
                failed.append(f'{name} ({type(exc).__name__}: {exc})')
        self.destroyed = destroyed
        _print_error(f'[bringup] {len(destroyed)} nodes destroyed: {", ".join(destroyed)}'
                     + (f'; FAILED: {", ".join(failed)}' if failed else ''), sys.stdout)


def run(args=None, parameter_overrides=None, context=None,
        print_report: bool = True) -> Dict[str, object]:
    """
    Run bringup to the end; return the posture report (also printed).

    :param args: command-line arguments (``--ros-args ...``)
    :param parameter_overrides: bringup parameters (list of rclpy Parameter)
    :param context: an initialised rclpy Context (None: init the default one here)
    """
    own_context = context is None
    stop = None
    if own_context:
        # SIGINT, SIGTERM, SIGHUP and SIGQUIT only end the spin; the finally below destroys
        # every node (node_tools.StopSignals).
        stop = init_process(args=args)
    try:
        session = BringupSession(context, parameter_overrides)
    except BaseException:
        if stop is not None:
            stop.restore()
        raise
    session.stop = stop
    duration = session.duration_s
    how_long = 'until Ctrl-C' if math.isinf(duration) else \
        f'{duration:.1f} s' + (' after the legs are enabled' if session.bringup.auto_enables
                               else '')
    if not session.bringup.auto_enables:
        how_long += '; legs stay disabled until /legs/enable'
    print(f'[bringup] {session.title}: {len(session.nodes)} nodes, running {how_long}',
          flush=True)
    interrupted = False
    error = None
    try:
        try:
            session.run_to_end()
            interrupted = not session.context_ok()
        except (KeyboardInterrupt, ExternalShutdownException):
            interrupted = True
        except Exception:     # a callback's error: still destroy every node (drives stop)
            error = traceback.format_exc()
            _print_error(f'[bringup] stopping after an error:\n{error}')
        summary = session.summary()
        summary['interrupted'] = interrupted
        summary['error'] = error
        if print_report:
            print(format_report(summary, session.title), flush=True)
            print(f"[bringup] CPU {summary['cpu_fraction_of_one_core'] * 100:.0f} % of one "
                  f"core over {summary['wall_time_s']:.1f} s", flush=True)
    finally:
        # Always reached: with hardware robot the CAN driver's destroy_node sends the stop.
        session.close()
        if own_context:
            rclpy.try_shutdown()
        if stop is not None:
            stop.restore()
    summary['nodes_destroyed'] = list(session.destroyed)
    path = session.bringup.value['report_json']
    if path:
        with open(path, 'w', encoding='utf-8') as handle:
            json.dump(summary, handle, indent=2)
    return summary


def _print_error(text: str, stream=None) -> None:
    # After SIGHUP the terminal may be gone: a failed write must not skip the clean-up.
    try:
        print(text, file=stream or sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def main(args=None) -> int:
    """Entry point of ``ros2 run bitnaza_posture bringup``."""
    args = args if args is not None else sys.argv
    if wants_help(args):
        print(usage())
        return 0
    try:
        summary = run(args=args)
    except (ValueError, ImportError) as exc:
        print(f'[bringup] {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    # 1: bringup was to enable the legs and could not; on the robot enabling is the
    # operator's, so a run without an enable is normal there.
    ok = summary.get('legs_enabled') or summary.get('interrupted') \
        or not summary.get('bringup_enables')
    return 0 if ok and not summary.get('error') else 1


if __name__ == '__main__':
    sys.exit(main())
