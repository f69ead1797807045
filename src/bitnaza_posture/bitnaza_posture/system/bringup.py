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
import enum
import gc
import json
import math
import sys
import time
import traceback
from typing import Dict, List, Optional, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.config import config_file  # noqa: F401 (scripts/demo.py imports it here)
from bitnaza_msgs_py.in_process import InProcessLinks, link_in_process
from bitnaza_msgs_py.messages import (ContractError, joint_values, parse_funnel_state,
                                      parse_imu)
from bitnaza_msgs_py.node_tools import (init_process, make_executor, ParameterSet,
                                        StopSignals)
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.system.graph import build_nodes, CONTROLLERS, GraphSpec, HARDWARE
from bitnaza_posture.system.posture_report import (  # noqa: F401 (bringup's public names)
    DecimatedRecord, format_report, PostureMonitor, RunningStats)

ENABLE_TIMEOUT_S = 30.0
EXECUTORS = ('auto', 'events', 'single')
# Bringup's parameters: the graph's from system.graph.GraphSpec, the rest bringup's own;
# the node declares them from this table and ``bringup --help`` prints it.
TABLE = ParameterTable({'graph': GraphSpec()}, [
    Param('hardware', 'what stands for the robot', field='graph.hardware', choices=HARDWARE,
          read_only=True),
    Param('controller', 'leg force controller', field='graph.controller',
          choices=CONTROLLERS, read_only=True),
    Param('course', 'mock robot course (flat, parallel, separated, rough or a YAML path)',
          field='graph.course', read_only=True),
    Param('funnel.a', 'funnel a of all six legs', 'N', 0.0, 1e5, open_low=True,
          field='graph.funnel_a_n', read_only=True),
    Param('funnel.b', 'funnel b of all six legs', '1/s', 0.0, 1e3, open_low=True,
          field='graph.funnel_b_per_s', read_only=True),
    Param('funnel.xi', 'funnel xi of all six legs', 'N', 0.0, 1e5, open_low=True,
          field='graph.funnel_xi_n', read_only=True),
    Param('duration_s', 'run time; 0: the mock course duration plus settle time, or until '
          'Ctrl-C on the robot', 's', 0.0, 3600.0, default=0.0, read_only=True),
    Param('start_delay_s', 'mock robot stands this long before driving', 's', 0.0, 60.0,
          field='graph.start_delay_s', read_only=True),
    Param('speed_m_per_s', 'mock robot forward speed', 'm/s', 0.0, 3.0,
          field='graph.speed_m_per_s', read_only=True),
    Param('seed', 'mock robot noise seed', '', 0, 2 ** 31 - 1, field='graph.seed',
          read_only=True),
    Param('enable_legs', 'call /legs/enable once every force sensor reports (mock hardware; '
          'with hardware robot only if auto_enable_on_robot is also set)', default=True),
    Param('auto_enable_on_robot', 'with hardware robot: let enable_legs enable the real legs '
          'by itself, once per start of bringup (false: the legs move only after an operator '
          'calls /legs/enable)', default=False, read_only=True),
    Param('sim_time', 'mock hardware only: the mock is the clock of the graph (publishes '
          '/clock, one fixed physics step per tick) and every node runs with use_sim_time, '
          'so a starved process slows simulated time instead of starving the controllers; '
          'duration_s then counts simulated time', field='graph.sim_time', read_only=True),
    Param('params_files', 'parameter files every node of the graph loads after its own '
          "config file, later ones winning (the robot's buses and ports, the tare offsets, "
          "leg_identify's controller file); a file's sections apply to the nodes they name; "
          "bringup's own funnel.* and the leg numbers still win", field='graph.params_files',
          kind='str_list', read_only=True),
    Param('progress_period_s', 'progress line period (0: none)', 's', 0.0, 60.0,
          default=1.0),
    Param('executor', 'rclpy executor (auto: the EventsExecutor)', default='auto',
          choices=EXECUTORS, read_only=True),
    Param('in_process_loop', 'deliver the force loop (/legs/force, /legs/force_desired, '
          '/leg_<i>/cylinder_command) between the nodes of this process by direct call '
          'instead of DDS (still published for other processes; docs/latency.md)',
          default=True, read_only=True),
    Param('report_json', 'write the posture report here (empty: no file)', default=''),
])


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
    for row in TABLE:
        p = row.param
        unit = f' [{p.unit}]' if p.unit else ''
        extra = f', one of {list(p.choices)}' if p.choices else ''
        ro = ', read-only' if p.read_only else ''
        lines.append(f'  {p.name} ({row.kind}, {row.default!r}){unit}: {p.description}'
                     f'{extra}{ro}')
    return '\n'.join(lines)


def wants_help(args: Sequence[str]) -> bool:
    """Return whether the command line (before ``--ros-args``) asks for ``-h``/``--help``."""
    own = list(args[1:])
    if '--ros-args' in own:
        own = own[:own.index('--ros-args')]
    return '-h' in own or '--help' in own


class EnableState(str, enum.Enum):
    """Bringup's own enable of the legs (it enables at most once per process)."""

    WAITING = 'waiting'           # not asked yet (or not bringup's to ask: see auto_enables)
    REQUESTED = 'requested'       # /legs/enable called, no answer yet
    ENABLED = 'enabled'
    GIVEN_UP = 'given_up'         # on the robot: refused for ENABLE_TIMEOUT_S, never again


class BringupNode(Node):
    """The bringup's own node: parameters, legs enable, progress and the posture report."""

    def __init__(self, **kwargs) -> None:
        super().__init__('bringup', **kwargs)
        p = ParameterSet(self)
        self.params = p
        p.declare_table(TABLE)
        p.add_check(lambda values: TABLE.build(values)['graph'].problem())
        p.finish()
        # Every parameter the graph depends on is read-only: the graph is fixed from here.
        self.graph: GraphSpec = TABLE.build(p.values)['graph']
        self.monitor = PostureMonitor()
        self.funnel_states_in_process: List[int] = []   # see observe_funnel_states
        self.enable_state = EnableState.WAITING
        self._start_wall_s = time.monotonic()
        self.enabled_wall_s: Optional[float] = None
        self._last_force = None
        self._enable_attempts = 0
        self._first_attempt_wall_s: Optional[float] = None
        self._enable_client = self.create_client(SetBool, contract.LEGS_ENABLE.name)
        self.create_subscription(Imu, contract.IMU_DATA.name, self._on_imu,
                                 qos_for(contract.IMU_DATA))
        self.create_subscription(JointState, contract.LEGS_FORCE.name, self._on_force,
                                 qos_for(contract.LEGS_FORCE))
        self.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                 self._on_diagnostics, qos_for(contract.DIAGNOSTICS))
        if not self.graph.mock:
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
    def enabled(self) -> bool:
        """Return whether bringup has enabled the legs."""
        return self.enable_state is EnableState.ENABLED

    @property
    def enable_given_up(self) -> bool:
        """Return whether bringup stopped asking (on the robot, after ENABLE_TIMEOUT_S)."""
        return self.enable_state is EnableState.GIVEN_UP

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
        if self.enable_state is not EnableState.WAITING or not self.auto_enables \
                or not all(math.isfinite(f) for f in forces):
            return
        now = time.monotonic()
        if self._first_attempt_wall_s is None:
            self._first_attempt_wall_s = now
        elif not self.graph.mock and now - self._first_attempt_wall_s > ENABLE_TIMEOUT_S:
            # On the robot a refused enable is not retried for ever: a drive that becomes
            # ready much later must not start moving without an operator.
            self.enable_state = EnableState.GIVEN_UP
            self.get_logger().warning(
                f'legs not enabled after {ENABLE_TIMEOUT_S:.0f} s of attempts: bringup stops '
                'trying; enable them by hand')
            return
        if self._enable_client.service_is_ready():
            self._enable_attempts += 1
            self.enable_state = EnableState.REQUESTED
            future = self._enable_client.call_async(SetBool.Request(data=True))
            future.add_done_callback(self._on_enabled)

    def _on_enabled(self, future) -> None:
        result = future.result()
        if result is not None and result.success:
            self.enable_state = EnableState.ENABLED
            self.enabled_wall_s = time.monotonic()
            self.get_logger().info(f'legs enabled: {result.message}')
        else:
            if result is not None and self._enable_attempts == 1:
                self.get_logger().warning(f'legs enable refused: {result.message}; retrying')
            self.enable_state = EnableState.WAITING     # try again on the next force sample

    def observe_funnel_states(self, nodes: Sequence[Node]) -> List[int]:
        """
        Feed the report every leg's funnel state; return the legs observed in-process.

        A controller of this process (``add_state_listener``) hands each record over
        directly: six 250 Hz subscriptions in the loop's own process cost it a tenth of a
        core and a share of its cycles (docs/latency.md). The other legs' states come
        through ``/leg_<i>/funnel_state``.
        """
        direct = []
        for node in nodes:
            add = getattr(node, 'add_state_listener', None)      # a funnel controller
            if add is not None:
                add(lambda record, leg=node.leg: self.monitor.add_funnel_state(
                    leg, record, self._settled()))
                direct.append(node.leg)
        for leg in contract.LEG_NUMBERS:
            if leg not in direct:
                self.create_subscription(
                    Float64MultiArray, contract.funnel_state_topic(leg),
                    lambda msg, leg=leg: self._on_funnel_state(leg, msg),
                    qos_for(contract.FUNNEL_STATE))
        self.funnel_states_in_process = sorted(direct)
        return self.funnel_states_in_process

    def _on_funnel_state(self, leg: int, msg: Float64MultiArray) -> None:
        try:
            record = parse_funnel_state(msg)
        except ContractError:
            return
        self.monitor.add_funnel_state(leg, record, self._settled())

    def _settled(self) -> bool:
        # Force errors and stops count once the legs are enabled and a second has passed
        # (start-up: reliable topics still matching, controllers taking their first F*).
        return self.enabled_wall_s is not None and time.monotonic() - self.enabled_wall_s > 1.0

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
    """Create the hardware, planner and controller nodes of bringup's graph."""
    return build_nodes(bringup.graph, context)


def run_duration_s(bringup: BringupNode) -> float:
    """Return how long bringup runs (inf: until Ctrl-C)."""
    v = bringup.value
    if v['duration_s'] > 0.0:
        return v['duration_s']
    graph = bringup.graph
    if not graph.mock:
        return math.inf
    from bitnaza_drivers.mock.courses import load_course
    course = load_course(graph.course, seed=graph.seed)
    # From the legs' enable (the mock waits for it): the stand-still delay, the crossing and
    # a second to come to rest.
    return 1.0 + course.duration_s(graph.speed_m_per_s, graph.start_delay_s)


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
        self.bringup.observe_funnel_states(self.nodes)
        # Before the executor takes the nodes: linking destroys the DDS subscriptions it
        # replaces. Bringup's own node last: the loop first, the report after it.
        self.in_process = InProcessLinks()
        if self.bringup.value['in_process_loop']:
            self.in_process = link_in_process([*self.nodes, self.bringup],
                                              contract.force_loop_topics())
            self.bringup.get_logger().info(f'in-process loop: {self.in_process.summary()}')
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
            # With sim_time duration_s is simulated time: a starved run lasts longer in wall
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
        """
        Stop the executor and destroy every node (each one, even if another fails).

        In reverse order of creation: the controllers and the planner first, the drivers
        (which stop the drives in ``destroy_node``) before what stands for the robot, so
        that on the wire face the emulated drives still receive the drivers' stop.
        """
        self.executor.shutdown()
        destroyed, failed = [], []
        for node in [*reversed(self.nodes), self.bringup]:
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
