"""
Bringup: the whole BITNAZA graph in one process, a launch-free stand-in for a launch file.

``ros2 run bitnaza_posture bringup --ros-args --params-file config/bringup.yaml`` starts, on
one executor, the hardware (``mock``: the mock robot's topic face; ``mock_wire``: the mock
robot behind the device emulators with the real ``mti300_driver`` and ``leg_can_driver`` in
the loop; ``robot``: the two drivers on the real devices), the posture planner and six
funnel controllers (or six impedance controllers). Each node keeps its own parameter file
from ``share/<pkg>/config`` and stays runnable alone with ``ros2 run``. Bringup enables the
legs once every force sensor reports, prints a progress line while running and the posture
report at the end (roll and pitch variation and range, force errors per leg, events,
violations, watchdog stops).
"""
import gc
import json
import math
import sys
import time
from typing import Dict, List, Optional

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
from bitnaza_msgs_py.node_tools import make_executor, ParameterSet
from bitnaza_msgs_py.qos import qos_for

HARDWARE = ('mock', 'mock_wire', 'robot')
ENABLE_TIMEOUT_S = 30.0
CONTROLLERS = ('funnel', 'impedance')


class PostureMonitor:
    """Collects the posture report from the graph's topics (ROS-free bookkeeping)."""

    def __init__(self) -> None:
        self.imu_time_s: List[float] = []
        self.roll_rad: List[float] = []
        self.pitch_rad: List[float] = []
        self.error_min_n = [math.inf] * contract.LEG_COUNT
        self.error_max_n = [-math.inf] * contract.LEG_COUNT
        self.events = [0] * contract.LEG_COUNT
        self.violations = [0] * contract.LEG_COUNT
        self.funnel_ticks = [0] * contract.LEG_COUNT
        # (time_s, error_n, funnel_n, event) per leg, for figures
        self.funnel_series: List[List[tuple]] = [[] for _ in contract.LEG_NUMBERS]
        self.watchdog_stops: Dict[str, str] = {}
        self.hardware_stops: Dict[str, str] = {}     # drivers' or mock's ERROR, first one
        self.hardware_overruns = 0
        self.force_samples = 0
        self.nonzero_commands_after_stop = 0
        self.commands = 0
        self.first_force_wall_s: Optional[float] = None

    def add_imu(self, t_s: float, roll_rad: float, pitch_rad: float) -> None:
        """Record one IMU sample."""
        self.imu_time_s.append(t_s)
        self.roll_rad.append(roll_rad)
        self.pitch_rad.append(pitch_rad)

    def add_funnel_state(self, leg: int, record: Dict[str, float], count_errors: bool) -> None:
        """Record one funnel-state message of ``leg``."""
        i = leg - 1
        self.funnel_ticks[i] += 1
        self.events[i] = max(self.events[i], int(record['event_count']))
        if record['violation'] > 0.5:
            self.violations[i] += 1
        e = record['error_n']
        self.funnel_series[i].append((record['time_s'], e, record['funnel_n'],
                                      record['event'] > 0.5))
        if count_errors and math.isfinite(e):
            self.error_min_n[i] = min(self.error_min_n[i], e)
            self.error_max_n[i] = max(self.error_max_n[i], e)

    def summary(self, skip_s: float = 0.0) -> Dict[str, object]:
        """Return the posture report; angles from IMU samples later than ``skip_s``."""
        pairs = [(r, p) for t, r, p in zip(self.imu_time_s, self.roll_rad, self.pitch_rad)
                 if t >= (self.imu_time_s[0] + skip_s if self.imu_time_s else 0.0)]
        out: Dict[str, object] = {'imu_samples': len(pairs), 'force_samples':
                                  self.force_samples}
        if pairs:
            roll = [math.degrees(r) for r, _ in pairs]
            pitch = [math.degrees(p) for _, p in pairs]
            out.update(roll_min_deg=min(roll), roll_max_deg=max(roll),
                       roll_range_deg=max(roll) - min(roll), pitch_min_deg=min(pitch),
                       pitch_max_deg=max(pitch), pitch_range_deg=max(pitch) - min(pitch))
            which = 'roll' if out['roll_range_deg'] >= out['pitch_range_deg'] else 'pitch'
            out.update(angle=which, angle_range_deg=out[f'{which}_range_deg'])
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
        p.declare_string('hardware', 'mock', 'what stands for the robot', list(HARDWARE),
                         read_only=True)
        p.declare_string('controller', 'funnel', 'leg force controller', list(CONTROLLERS),
                         read_only=True)
        p.declare_string('course', 'parallel', 'mock robot course (flat, parallel, '
                         'separated, rough or a YAML path)', read_only=True)
        p.declare_float('funnel.a', 750.0, 'funnel a of all six legs', 'N', 0.0, 1e5,
                        read_only=True, open_low=True)
        p.declare_float('funnel.b', 7.20, 'funnel b of all six legs', '1/s', 0.0, 1e3,
                        read_only=True, open_low=True)
        p.declare_float('funnel.xi', 250.0, 'funnel xi of all six legs', 'N', 0.0, 1e5,
                        read_only=True, open_low=True)
        p.declare_float('duration_s', 0.0, 'run time; 0: the mock course duration plus '
                        'settle time, or until Ctrl-C on the robot', 's', 0.0, 3600.0,
                        read_only=True)
        p.declare_float('start_delay_s', 3.0, 'mock robot stands this long before driving',
                        's', 0.0, 60.0, read_only=True)
        p.declare_float('speed_m_per_s', 0.3, 'mock robot forward speed', 'm/s', 0.0, 3.0,
                        read_only=True)
        p.declare_int('seed', 1, 'mock robot noise seed', 0, 2 ** 31 - 1, read_only=True)
        p.declare_bool('enable_legs', True, 'call /legs/enable once every force sensor '
                       'reports')
        p.declare_float('progress_period_s', 1.0, 'progress line period (0: none)', 's',
                        0.0, 60.0)
        p.declare_string('executor', 'auto', 'rclpy executor (auto: the EventsExecutor)',
                         ['auto', 'events', 'single'],
                         read_only=True)
        p.declare_string('report_json', '', 'write the posture report here (empty: no file)')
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
        period = p.values['progress_period_s']
        if period > 0.0:
            self.create_timer(period, self._progress)

    @property
    def value(self):
        """Return the parameter values."""
        return self.params.values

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
        if self.value['enable_legs'] and not self.enabled and self._enable_future is None \
                and all(math.isfinite(f) for f in forces):
            if self._enable_client.service_is_ready():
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
        t = time.monotonic() - self._start_wall_s
        angles = ''
        if m.roll_rad:
            angles = (f'roll {math.degrees(m.roll_rad[-1]):+6.2f} deg  '
                      f'pitch {math.degrees(m.pitch_rad[-1]):+6.2f} deg')
        worst = max((max(abs(lo), abs(hi)) for lo, hi in zip(m.error_min_n, m.error_max_n)
                     if math.isfinite(lo)), default=float('nan'))
        print(f'[bringup] t {t:6.1f} s  {"enabled " if self.enabled else "disabled"}  '
              f'{angles}  |e|max {worst:7.1f} N  events {sum(m.events):4d}  '
              f'violations {sum(m.violations)}  stops {len(m.watchdog_stops)}', flush=True)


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
    if v['hardware'] == 'mock':
        from bitnaza_drivers.mock_hardware_node import MockHardwareNode
        nodes.append(MockHardwareNode(context=context,
                                      cli_args=params_file('bitnaza_drivers',
                                                           'mock_hardware.yaml'),
                                      parameter_overrides=mock_overrides))
    elif v['hardware'] == 'mock_wire':
        from bitnaza_drivers.mock_wire import build_mock_wire_graph
        nodes += build_mock_wire_graph(context=context, mock_overrides=mock_overrides)
    else:
        from bitnaza_drivers.leg_can_node import LegCanDriverNode
        from bitnaza_drivers.mti300_node import Mti300DriverNode
        nodes.append(Mti300DriverNode(context=context, cli_args=params_file(
            'bitnaza_drivers', 'mti300_driver.yaml')))
        nodes.append(LegCanDriverNode(context=context, cli_args=params_file(
            'bitnaza_drivers', 'leg_can_driver.yaml')))
    nodes.append(PosturePlannerNode(context=context, cli_args=params_file(
        'bitnaza_posture', 'posture_planner.yaml')))
    for leg in contract.LEG_NUMBERS:
        if v['controller'] == 'funnel':
            nodes.append(FunnelControllerNode(
                context=context, namespace=contract.leg_namespace(leg),
                cli_args=params_file('bitnaza_posture', 'funnel_controller.yaml'),
                parameter_overrides=[Parameter('leg', value=leg),
                                     Parameter('funnel.a', value=v['funnel.a']),
                                     Parameter('funnel.b', value=v['funnel.b']),
                                     Parameter('funnel.xi', value=v['funnel.xi'])]))
        else:
            nodes.append(ImpedanceControllerNode(
                context=context, namespace=contract.leg_namespace(leg),
                cli_args=params_file('bitnaza_posture', 'impedance_controller.yaml'),
                parameter_overrides=[Parameter('leg', value=leg)]))
    return nodes


def run_duration_s(bringup: BringupNode) -> float:
    """Return how long bringup runs (inf: until Ctrl-C)."""
    v = bringup.value
    if v['duration_s'] > 0.0:
        return v['duration_s']
    if v['hardware'] == 'robot':
        return math.inf
    from bitnaza_drivers.courses import load_course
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
        self.bringup = BringupNode(context=context, cli_args=cli_args,
                                   parameter_overrides=parameter_overrides or [])
        self.nodes = build_graph(self.bringup, context)
        self.executor = make_executor(self.bringup.value['executor'], context=context)
        for node in [self.bringup, *self.nodes]:
            self.executor.add_node(node)
        self.duration_s = run_duration_s(self.bringup)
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
        if self.bringup.value['enable_legs'] and not math.isinf(self.duration_s):
            if not self.spin_for(ENABLE_TIMEOUT_S, until=lambda: self.bringup.enabled):
                print(f'[bringup] legs not enabled after {ENABLE_TIMEOUT_S:.0f} s: stopping',
                      flush=True)
                return
        self.spin_for(self.duration_s)

    def elapsed_s(self) -> float:
        """Return the wall time since the session started [s]."""
        return time.monotonic() - self.started_wall_s

    def context_ok(self) -> bool:
        """Return whether the rclpy context is still up."""
        return rclpy.ok(context=self.context)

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
                       hardware=v['hardware'], controller=v['controller'], course=v['course'],
                       funnel=[v['funnel.a'], v['funnel.b'], v['funnel.xi']])
        return summary

    def close(self) -> None:
        """Stop the executor and destroy every node."""
        self.executor.shutdown()
        for node in [*self.nodes, self.bringup]:
            node.destroy_node()


def run(args=None, parameter_overrides=None, context=None,
        print_report: bool = True) -> Dict[str, object]:
    """
    Run bringup to the end; return the posture report (also printed).

    :param args: command-line arguments (``--ros-args ...``)
    :param parameter_overrides: bringup parameters (list of rclpy Parameter)
    :param context: an initialised rclpy Context (None: init the default one here)
    """
    own_context = context is None
    if own_context:
        rclpy.init(args=args)
    session = BringupSession(context, parameter_overrides)
    duration = session.duration_s
    how_long = 'until Ctrl-C' if math.isinf(duration) else \
        f'{duration:.1f} s after the legs are enabled'
    print(f'[bringup] {session.title}: {len(session.nodes)} nodes, running {how_long}',
          flush=True)
    interrupted = False
    try:
        session.run_to_end()
        interrupted = not session.context_ok()
    except (KeyboardInterrupt, ExternalShutdownException):
        interrupted = True
    summary = session.summary()
    summary['interrupted'] = interrupted
    if print_report:
        print(format_report(summary, session.title), flush=True)
        print(f"[bringup] CPU {summary['cpu_fraction_of_one_core'] * 100:.0f} % of one core "
              f"over {summary['wall_time_s']:.1f} s", flush=True)
    path = session.bringup.value['report_json']
    if path:
        with open(path, 'w', encoding='utf-8') as handle:
            json.dump(summary, handle, indent=2)
    session.close()
    if own_context:
        rclpy.try_shutdown()
    return summary


def main(args=None) -> int:
    """Entry point of ``ros2 run bitnaza_posture bringup``."""
    try:
        summary = run(args=args if args is not None else sys.argv)
    except (ValueError, ImportError) as exc:
        print(f'[bringup] {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    return 0 if summary.get('legs_enabled') or summary.get('interrupted') else 1


if __name__ == '__main__':
    sys.exit(main())
