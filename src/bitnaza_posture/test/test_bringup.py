"""
Bringup: no motion without an operator, bounded memory, an honest start, ``--help``, signals.

The enable policy is tested on bringup's own node against a fake ``/legs/enable`` service and
a fake force stream (no hardware needed); memory with tracemalloc on a PostureMonitor fed a
million samples; the summary against the unbounded monitor it replaced; ``--help`` and the
signals on bringup started as a process of its own, as on the robot.
"""
import math
import os
import random
import signal
import subprocess
import sys
import time
import tracemalloc

import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import build_cylinder_command, build_leg_forces
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.testing import wait_for
from bitnaza_posture.system import bringup
from bitnaza_posture.system.bringup import (auto_enable_allowed, BringupNode, EnableState,
                                            progress_line, TABLE, usage, wants_help)
from bitnaza_posture.system.posture_report import (DecimatedRecord, PostureMonitor,
                                                   RunningStats)

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..', '..'))


# -- the enable policy ---------------------------------------------------------------------
def test_auto_enable_policy_table():
    values = dict(enable_legs=True, hardware='mock', auto_enable_on_robot=False)
    assert auto_enable_allowed(values)
    assert auto_enable_allowed(dict(values, hardware='mock_wire'))
    assert not auto_enable_allowed(dict(values, hardware='robot'))
    assert auto_enable_allowed(dict(values, hardware='robot', auto_enable_on_robot=True))
    assert not auto_enable_allowed(dict(values, enable_legs=False, hardware='robot',
                                        auto_enable_on_robot=True))
    assert not auto_enable_allowed(dict(values, enable_legs=False))


class FakeLegs(Node):
    """Stands for the drivers: publishes /legs/force and answers /legs/enable."""

    def __init__(self, accept: bool = True, **kwargs) -> None:
        super().__init__('fake_legs', **kwargs)
        self.accept = accept
        self.requests = []
        self.create_service(SetBool, contract.LEGS_ENABLE.name, self._on_enable)
        self.pub = self.create_publisher(JointState, contract.LEGS_FORCE.name,
                                         qos_for(contract.LEGS_FORCE))
        self.create_timer(0.01, self._publish)

    def _on_enable(self, request, response):
        self.requests.append(request.data)
        response.success = self.accept
        response.message = 'enabled' if self.accept else 'refused (test)'
        return response

    def _publish(self) -> None:
        self.pub.publish(build_leg_forces(self.get_clock().now().to_msg(), [712.9] * 6))


def _rig(context, accept=True, **params):
    """Return (executor, bringup node, fake legs) on one executor."""
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = BringupNode(context=context, parameter_overrides=overrides)
    legs = FakeLegs(accept=accept, context=context)
    executor = make_executor('single', context=context)
    executor.add_node(node)
    executor.add_node(legs)
    return executor, node, legs


def _close(executor, *nodes):
    executor.shutdown()
    for node in nodes:
        node.destroy_node()


def test_robot_legs_are_never_enabled_by_bringup(ros_context):
    executor, node, legs = _rig(ros_context, hardware='robot', enable_legs=True,
                                progress_period_s=0.0)
    try:
        # Force samples flow and the enable service is there: bringup still never calls it.
        assert wait_for(executor, lambda: node.monitor.force_samples >= 100, 15.0)
        wait_for(executor, lambda: bool(legs.requests), 2.0)
        assert legs.requests == []
        assert not node.enabled and not node.auto_enables
    finally:
        _close(executor, node, legs)


def test_mock_legs_are_enabled_by_bringup(ros_context):
    # The same rig on the mock: the call comes (the robot test above can fail).
    executor, node, legs = _rig(ros_context, hardware='mock', progress_period_s=0.0)
    try:
        assert wait_for(executor, lambda: node.enabled, 15.0)
        assert legs.requests == [True] and node.enable_state is EnableState.ENABLED
    finally:
        _close(executor, node, legs)


def test_auto_enable_on_robot_enables_once_and_never_again(ros_context):
    executor, node, legs = _rig(ros_context, hardware='robot', auto_enable_on_robot=True,
                                progress_period_s=0.0)
    try:
        assert wait_for(executor, lambda: node.enabled, 15.0)
        # A stop, recover or bus return on the driver's side: the forces keep flowing but
        # bringup never asks again.
        samples = node.monitor.force_samples
        assert wait_for(executor, lambda: node.monitor.force_samples >= samples + 100, 15.0)
        assert legs.requests == [True] and node.enable_state is EnableState.ENABLED
    finally:
        _close(executor, node, legs)


def test_auto_enable_on_robot_is_read_only(ros_context):
    executor, node, legs = _rig(ros_context, hardware='robot', progress_period_s=0.0)
    try:
        result = node.set_parameters([Parameter('auto_enable_on_robot', value=True)])[0]
        assert not result.successful
        assert node.get_parameter('auto_enable_on_robot').value is False
        assert node.describe_parameter('auto_enable_on_robot').read_only
        # enable_legs stays settable live, but alone it does not enable the robot.
        assert node.set_parameters([Parameter('enable_legs', value=True)])[0].successful
        wait_for(executor, lambda: bool(legs.requests), 2.0)
        assert legs.requests == []
    finally:
        _close(executor, node, legs)


def test_refused_enable_on_robot_gives_up(ros_context, monkeypatch):
    monkeypatch.setattr(bringup, 'ENABLE_TIMEOUT_S', 1.0)
    executor, node, legs = _rig(ros_context, accept=False, hardware='robot',
                                auto_enable_on_robot=True, progress_period_s=0.0)
    try:
        assert wait_for(executor, lambda: node.enable_given_up, 15.0)
        assert node.enable_state is EnableState.GIVEN_UP and not node.enabled
        attempts = len(legs.requests)
        assert attempts >= 1
        # Drives that become ready later are not enabled by bringup.
        legs.accept = True
        samples = node.monitor.force_samples
        assert wait_for(executor, lambda: node.monitor.force_samples >= samples + 100, 15.0)
        assert len(legs.requests) == attempts and not node.enabled
    finally:
        _close(executor, node, legs)


def test_usage_lists_every_declared_parameter(ros_context):
    node = BringupNode(context=ros_context)
    try:
        declared = set(node.list_parameters([], 0).names) - {
            'use_sim_time', 'start_type_description_service'}
        assert declared == set(TABLE.names)
        text = usage()
        for name in declared:
            assert f'  {name} (' in text
        assert 'auto_enable_on_robot' in text and 'read-only' in text
    finally:
        node.destroy_node()


def test_wants_help():
    assert wants_help(['bringup', '--help'])
    assert wants_help(['bringup', '-h'])
    assert wants_help(['bringup', '-h', '--ros-args', '-p', 'seed:=2'])
    assert not wants_help(['bringup'])
    # After --ros-args everything is ROS's (a value may well be '-h').
    assert not wants_help(['bringup', '--ros-args', '-p', 'report_json:=-h'])


# -- the progress line ----------------------------------------------------------------------
def test_progress_line_waits_instead_of_nan():
    line = progress_line(0.5, False, None, None, None, 0, 0, 0)
    assert 'nan' not in line.lower() and 'waiting' in line
    line = progress_line(0.5, False, math.nan, 0.0, math.nan, 0, 0, 0)
    assert 'nan' not in line.lower() and line.count('waiting') == 2
    line = progress_line(3.0, True, math.radians(1.5), math.radians(-0.25), 42.0, 7, 1, 2)
    assert 'roll  +1.50 deg' in line and 'pitch  -0.25 deg' in line
    assert '42.0 N' in line and 'events    7' in line and 'stops 2' in line
    assert 'waiting' not in line


def test_progress_of_a_fresh_monitor_has_no_nan():
    m = PostureMonitor()
    line = progress_line(0.0, False, m.last_roll_rad, m.last_pitch_rad, m.worst_error_n(),
                         sum(m.events), sum(m.violations), len(m.watchdog_stops))
    assert 'nan' not in line.lower()
    m.add_funnel_state(2, _record(0.0, -30.0, 500.0), count_errors=True)
    assert m.worst_error_n() == 30.0


# -- bounded memory -------------------------------------------------------------------------
def _record(t, e, psi, event=0.0, count=0, violation=0.0):
    return dict(time_s=t, error_n=e, funnel_n=psi, event=event, event_count=count,
                violation=violation)


class ReferenceMonitor:
    """The unbounded PostureMonitor bringup had before (every sample kept): the oracle."""

    def __init__(self):
        self.imu_time_s, self.roll_rad, self.pitch_rad = [], [], []
        self.error_min_n = [math.inf] * 6
        self.error_max_n = [-math.inf] * 6
        self.events = [0] * 6
        self.violations = [0] * 6
        self.funnel_ticks = [0] * 6

    def add_imu(self, t_s, roll_rad, pitch_rad):
        self.imu_time_s.append(t_s)
        self.roll_rad.append(roll_rad)
        self.pitch_rad.append(pitch_rad)

    def add_funnel_state(self, leg, record, count_errors):
        i = leg - 1
        self.funnel_ticks[i] += 1
        self.events[i] = max(self.events[i], int(record['event_count']))
        if record['violation'] > 0.5:
            self.violations[i] += 1
        e = record['error_n']
        if count_errors and math.isfinite(e):
            self.error_min_n[i] = min(self.error_min_n[i], e)
            self.error_max_n[i] = max(self.error_max_n[i], e)

    def summary(self, skip_s=0.0):
        pairs = [(r, p) for t, r, p in zip(self.imu_time_s, self.roll_rad, self.pitch_rad)
                 if t >= (self.imu_time_s[0] + skip_s if self.imu_time_s else 0.0)]
        out = {'imu_samples': len(pairs)}
        if pairs:
            roll = [math.degrees(r) for r, _ in pairs]
            pitch = [math.degrees(p) for _, p in pairs]
            out.update(roll_min_deg=min(roll), roll_max_deg=max(roll),
                       roll_range_deg=max(roll) - min(roll), pitch_min_deg=min(pitch),
                       pitch_max_deg=max(pitch), pitch_range_deg=max(pitch) - min(pitch))
            which = 'roll' if out['roll_range_deg'] >= out['pitch_range_deg'] else 'pitch'
            out.update(angle=which, angle_range_deg=out[f'{which}_range_deg'],
                       roll_std_deg=_std(roll), pitch_std_deg=_std(pitch))
        out.update(force_error_min_n=[None if math.isinf(v) else v for v in self.error_min_n],
                   force_error_max_n=[None if math.isinf(v) else v for v in self.error_max_n],
                   events=list(self.events), violations=list(self.violations),
                   funnel_ticks=list(self.funnel_ticks))
        return out


def _std(values):
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))


def _feed(monitors, seconds, seed=3):
    """Feed the same random 20 Hz IMU and 6 x 250 Hz funnel stream to every monitor."""
    rng = random.Random(seed)
    count = [0] * 6
    for k in range(int(seconds * 250)):
        t = 100.0 + k * 0.004
        if k % 12 == 0:
            roll, pitch = rng.gauss(0.0, 0.01), rng.gauss(0.002, 0.02)
            for m in monitors:
                m.add_imu(t, roll, pitch)
        for leg in range(1, 7):
            e = math.nan if rng.random() < 0.01 else rng.gauss(0.0, 80.0)
            event = 1.0 if rng.random() < 0.02 else 0.0
            count[leg - 1] += int(event)
            violation = 1.0 if rng.random() < 0.001 else 0.0
            rec = _record(t, e, 300.0, event, count[leg - 1], violation)
            for m in monitors:
                m.add_funnel_state(leg, rec, count_errors=k > 300)


@pytest.mark.parametrize('skip_s', [0.0, 1.0])
def test_summary_equals_the_unbounded_monitor(skip_s):
    new, old = PostureMonitor(), ReferenceMonitor()
    _feed([new, old], seconds=30.0)
    a, b = new.summary(skip_s=skip_s), old.summary(skip_s=skip_s)
    for key in ('imu_samples', 'roll_min_deg', 'roll_max_deg', 'roll_range_deg',
                'pitch_min_deg', 'pitch_max_deg', 'pitch_range_deg', 'angle',
                'angle_range_deg', 'force_error_min_n', 'force_error_max_n', 'events',
                'violations', 'funnel_ticks'):
        assert a[key] == b[key], key
    assert a['roll_std_deg'] == pytest.approx(b['roll_std_deg'], rel=1e-9)
    assert a['pitch_std_deg'] == pytest.approx(b['pitch_std_deg'], rel=1e-9)
    assert sum(a['violations']) > 0 and sum(a['events']) > 0      # the stream exercised both


def test_summary_of_an_empty_monitor_and_unknown_window():
    s = PostureMonitor().summary(skip_s=1.0)
    assert s['imu_samples'] == 0 and 'roll_range_deg' not in s
    assert s['force_error_min_n'] == [None] * 6
    with pytest.raises(ValueError, match='skip_s'):
        PostureMonitor().summary(skip_s=2.5)


def test_monitor_memory_stays_flat_over_a_million_samples():
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        m = PostureMonitor()
        rec = _record(0.0, 1.0, 300.0)
        for k in range(10 ** 6):
            t = k * 0.004 / 6
            rec['time_s'] = t
            rec['error_n'] = (k % 997) - 498.0
            rec['event'] = 1.0 if k % 49 == 0 else 0.0
            rec['event_count'] = k // 49
            m.add_funnel_state(k % 6 + 1, rec, count_errors=True)
            if k % 75 == 0:
                m.add_imu(t, 0.001 * (k % 13), -0.002 * (k % 7))
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # The unbounded monitor kept ~150 B per sample (150 MB here); the records are
    # allocated once: 7 x 4096 rows of 3-4 doubles (< 1 MB).
    assert current - base < 2_000_000, current - base
    assert peak - base < 3_000_000, peak - base
    assert sum(m.funnel_ticks) == 10 ** 6
    for record in m.funnel_records:
        assert len(record) <= 4096
        rows = record.array()
        # The record still spans the whole run, and events survive decimation.
        assert rows[0, 0] < 0.004 and rows[-1, 0] > 0.95 * (10 ** 6 * 0.004 / 6)
        assert rows[:, 3].sum() > 0


def test_decimated_record_spans_and_keeps_events():
    rec = DecimatedRecord(2, capacity=8, sticky=1)
    for k in range(100):
        rec.append(float(k), 1.0 if k == 37 else 0.0)
    rows = rec.array()
    assert 4 <= len(rows) <= 8
    assert rows[0, 0] == 0.0 and rows[-1, 0] >= 100 - 2 * rec.stride
    assert list(rows[:, 0]) == [k * rec.stride for k in range(len(rows))]   # evenly spaced
    assert rows[:, 1].sum() == 1.0                  # the one event between kept rows is kept
    with pytest.raises(ValueError):
        DecimatedRecord(2, capacity=7)


def test_running_stats():
    s = RunningStats()
    assert math.isnan(s.range) and math.isnan(s.std)
    for v in (2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0):
        s.add(v)
    assert (s.count, s.min, s.max, s.range) == (8, 2.0, 9.0, 7.0)
    assert s.mean == pytest.approx(5.0) and s.std == pytest.approx(2.0)


# -- the process: --help and signals --------------------------------------------------------
def _env(domain):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    sources = [os.path.join(TOP, 'src', pkg) for pkg in
               ('bitnaza_msgs_py', 'bitnaza_posture', 'bitnaza_drivers')]
    env['PYTHONPATH'] = os.pathsep.join(sources + [env.get('PYTHONPATH', '')])
    # From the source tree entirely: the workspace's config/ too, not an older install's.
    # (ament_index needs a non-empty search path.)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
         if p and not p.startswith(os.path.join(TOP, 'install'))] or [sys.prefix])
    return env


@pytest.mark.parametrize('flag', ['--help', '-h'])
def test_help_prints_usage_and_starts_nothing(flag, ros_domain):
    start = time.monotonic()
    done = subprocess.run([sys.executable, '-m', 'bitnaza_posture.system.bringup', flag],
                          env=_env(ros_domain), capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - start
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith('usage: ros2 run bitnaza_posture bringup')
    for name in TABLE.names:
        assert f'  {name} (' in done.stdout
    # No node was built: neither the start line, nor a log line, nor the report.
    assert '[bringup] ' not in done.stdout and '[INFO]' not in done.stderr + done.stdout
    assert done.stderr == ''
    assert elapsed < 20.0, elapsed        # an import of rclpy, nothing more


SIGNALS = ['SIGINT', 'SIGTERM', 'SIGHUP', 'SIGQUIT']
NODE_COUNT = 9      # mock, planner, six controllers, bringup


# bringup's run() is on node_tools.init_process (StopSignals): every stop signal ends the spin.
@pytest.mark.parametrize('name', SIGNALS)
def test_bringup_ends_cleanly_on_signal(name, ros_domain, tmp_path):
    report = tmp_path / 'report.json'
    args = [sys.executable, '-m', 'bitnaza_posture.system.bringup', '--ros-args', '--params-file',
            os.path.join(TOP, 'config', 'bringup.yaml'), '-p', 'duration_s:=600.0',
            '-p', f'report_json:={report}', '-p', 'progress_period_s:=0.5']
    proc = subprocess.Popen(args, env=_env(ros_domain), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        # Wait until the legs move (the signal lands mid-run, in the 250 Hz loop).
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith('[bringup] t') and ' enabled ' in line:
                break
        assert any(' enabled ' in x for x in lines), ''.join(lines[-40:])
        time.sleep(1.0)
        proc.send_signal(getattr(signal, name))
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    text = ''.join(lines) + out
    assert proc.returncode == 0, text[-4000:]
    assert 'Traceback' not in text and 'FATAL' not in text, text[-4000:]
    assert f'[bringup] {NODE_COUNT} nodes destroyed' in text, text[-4000:]
    assert 'FAILED' not in text.split('nodes destroyed')[-1]
    assert report.exists()     # the report is still written on the way out


def test_demo_figure_from_the_bounded_records(tmp_path, ros_domain):
    import importlib.util
    spec = importlib.util.spec_from_file_location('demo', os.path.join(TOP, 'scripts',
                                                                       'demo.py'))
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    m = PostureMonitor(record_rows=64)
    _feed([m], seconds=10.0)
    assert len(m.funnel_records[0]) <= 64 and m.funnel_records[0].stride > 1
    path = tmp_path / 'posture.png'
    demo.write_posture_figure(m, 'test', str(path))
    assert path.stat().st_size > 10_000


def test_callback_error_still_destroys_every_node(ros_context, monkeypatch, capfd):
    # An exception escaping a callback (issue 7: a parameter callback's ZeroDivisionError)
    # must not skip destroy_node: with hardware robot that is where the CAN driver stops.
    from bitnaza_drivers.mock.mock_hardware_node import MockHardwareNode
    original = MockHardwareNode._tick
    calls = []

    def failing_tick(self):
        calls.append(1)
        if len(calls) == 500:
            raise ZeroDivisionError('injected in the mock tick')
        original(self)

    monkeypatch.setattr(MockHardwareNode, '_tick', failing_tick)
    monkeypatch.setenv('AMENT_PREFIX_PATH', sys.prefix)     # config/ of the source tree
    summary = bringup.run(context=ros_context, print_report=False, parameter_overrides=[
        Parameter('duration_s', value=60.0), Parameter('progress_period_s', value=0.0)])
    assert len(calls) == 500                     # it stopped at the error, not at the end
    assert 'ZeroDivisionError: injected in the mock tick' in summary['error']
    assert len(summary['nodes_destroyed']) == 9
    assert '/mock_hardware' in summary['nodes_destroyed']
    assert 'stopping after an error' in capfd.readouterr().err


def test_sim_time_is_refused_on_the_robot(ros_context):
    with pytest.raises(ValueError, match='sim_time needs mock hardware'):
        BringupNode(context=ros_context, parameter_overrides=[
            Parameter('hardware', value='robot'), Parameter('sim_time', value=True)])
    node = BringupNode(context=ros_context, parameter_overrides=[
        Parameter('hardware', value='mock'), Parameter('sim_time', value=True)])
    assert node.value['sim_time'] is True
    node.destroy_node()


SITE_FILE = """\
/**/funnel_controller:
  ros__parameters:
    watchdog_timeout_s: 0.077
    funnel.a: 1.0
    leg: 5
posture_planner:
  ros__parameters:
    gains.kp_roll: 12.5
leg_can_driver:
  ros__parameters:
    force_offset_n: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
"""


def test_params_files_reach_every_node_and_the_graph_still_wins(ros_context, tmp_path):
    # The tare offsets (the driver's), leg_identify's controller file (every controller's)
    # and a planner setting, through bringup's params_files on the wire face, whose drivers
    # the mock face builds itself.
    site = tmp_path / 'site.yaml'
    site.write_text(SITE_FILE)
    session = bringup.BringupSession(ros_context, [
        Parameter('hardware', value='mock_wire'), Parameter('progress_period_s', value=0.0),
        Parameter('params_files', value=[str(site)])])
    try:
        for leg in contract.LEG_NUMBERS:
            controller = session.node('funnel_controller', contract.leg_namespace(leg))
            assert controller.get_parameter('watchdog_timeout_s').value == 0.077
            # The graph's own values win: the leg numbers and bringup's funnel set.
            assert controller.get_parameter('leg').value == leg
            assert controller.get_parameter('funnel.a').value == \
                session.bringup.value['funnel.a'] != 1.0
        assert session.node('posture_planner').get_parameter('gains.kp_roll').value == 12.5
        driver = session.node('leg_can_driver')
        assert list(driver.get_parameter('force_offset_n').value) == \
            [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    finally:
        session.close()


def test_a_missing_params_file_is_refused_with_its_name(ros_context, tmp_path):
    missing = str(tmp_path / 'nowhere.yaml')
    with pytest.raises(ValueError, match='params_files: no such file .*nowhere.yaml'):
        BringupNode(context=ros_context,
                    parameter_overrides=[Parameter('params_files', value=[missing])])


@pytest.mark.parametrize('controller', ['funnel', 'impedance'])
def test_the_report_takes_the_funnel_states_in_process(ros_context, controller):
    # The six 250 Hz funnel_state subscriptions cost the loop's process a tenth of a core:
    # bringup's own controllers hand their records over directly; the topic stays.
    session = bringup.BringupSession(ros_context, [
        Parameter('controller', value=controller), Parameter('progress_period_s', value=0.0),
        Parameter('course', value='flat'), Parameter('speed_m_per_s', value=0.0),
        Parameter('duration_s', value=60.0)])
    try:
        monitor = session.bringup.monitor
        assert session.spin_for(30.0, until=lambda: session.bringup.enabled)
        session.spin_for(1.0)
        subscribed = [session.bringup.count_subscribers(contract.funnel_state_topic(leg))
                      for leg in contract.LEG_NUMBERS]
        if controller == 'funnel':
            assert session.bringup.funnel_states_in_process == [1, 2, 3, 4, 5, 6]
            assert all(n >= 100 for n in monitor.funnel_ticks), monitor.funnel_ticks
            assert subscribed == [0] * 6
        else:
            # Impedance controllers have no funnel state: bringup listens on the topics.
            assert session.bringup.funnel_states_in_process == []
            assert monitor.funnel_ticks == [0] * 6
            assert subscribed == [1] * 6
    finally:
        session.close()


# -- the force loop in-process (docs/latency.md) -----------------------------------------
def _wire_session(ros_context, *extra):
    return bringup.BringupSession(ros_context, [
        Parameter('hardware', value='mock_wire'), Parameter('progress_period_s', value=0.0),
        Parameter('course', value='flat'), Parameter('speed_m_per_s', value=0.0),
        Parameter('duration_s', value=60.0), *extra])


def _publisher(node, topic):
    (pub,) = [p for p in node.publishers if p.topic_name == topic]
    return pub


def _spy_commands(driver):
    # The supervisor's intake is where every accepted command ends (the node's checks done).
    calls = []
    original = driver.supervisor.command

    def command(leg, velocity, now_s):
        calls.append((leg, velocity))
        return original(leg, velocity, now_s)
    driver.supervisor.command = command
    return calls


def test_the_force_loop_runs_inside_the_drivers_publish(ros_context):
    session = _wire_session(ros_context)
    try:
        links = session.in_process.linked
        assert sorted(links) == sorted(contract.force_loop_topics()), session.in_process.kept
        controllers = [f'{contract.leg_namespace(leg)}/funnel_controller'
                       for leg in contract.LEG_NUMBERS]
        # The planner before the controllers, bringup's report last.
        assert links[contract.LEGS_FORCE.name] == ['/posture_planner', *controllers,
                                                   '/bringup']
        assert links[contract.LEGS_FORCE_DESIRED.name] == controllers
        for leg in contract.LEG_NUMBERS:
            assert links[contract.cylinder_command_topic(leg)] == ['/leg_can_driver']
        assert links[contract.LEGS_CYLINDER_STATE.name] == ['/posture_planner']
        assert session.spin_for(30.0, until=lambda: session.bringup.enabled)
        session.spin_for(1.0)
        driver = session.node('leg_can_driver')
        # The commands computed in the publish are written ahead of the tick (early_rpdo),
        # and the tick keeps them: its decision is the same.
        ahead, replaced = driver.master.rpdos_ahead, driver.master.rpdos_ahead_replaced
        assert ahead >= 60 and replaced <= ahead // 10, (ahead, replaced)
        calls = _spy_commands(driver)
        planner = session.node('posture_planner')
        published = planner.published_count
        stamp = driver.get_clock().now().to_msg()
        _publisher(driver, contract.LEGS_FORCE.name).publish(
            build_leg_forces(stamp, driver.tare.corrected(driver.last_result.forces_n)))
        # Sample -> planner -> six controllers -> six commands in the driver's intake, all
        # before publish() returned: no executor turn, no DDS hop.
        assert sorted(leg for leg, _ in calls) == list(contract.LEG_NUMBERS)
        assert planner.published_count == published + 1
        assert session.bringup.monitor.force_samples > 0
    finally:
        session.close()


def test_without_the_in_process_loop_the_commands_come_over_dds(ros_context):
    session = _wire_session(ros_context, Parameter('in_process_loop', value=False))
    try:
        assert session.in_process.linked == {}
        assert session.spin_for(30.0, until=lambda: session.bringup.enabled)
        driver = session.node('leg_can_driver')
        calls = _spy_commands(driver)
        stamp = driver.get_clock().now().to_msg()
        _publisher(driver, contract.LEGS_FORCE.name).publish(
            build_leg_forces(stamp, driver.tare.corrected(driver.last_result.forces_n)))
        assert calls == []                       # not yet: they need the executor
        assert session.spin_for(5.0, until=lambda: len(calls) >= 6)
    finally:
        session.close()


OUTSIDER_VELOCITY = 0.0123456


def test_a_linked_command_gets_every_check_and_outsiders_are_not_heard(ros_context):
    session = _wire_session(ros_context)
    try:
        assert session.spin_for(30.0, until=lambda: session.bringup.enabled)
        driver = session.node('leg_can_driver')
        controller = session.node('funnel_controller', contract.leg_namespace(2))
        bad = build_cylinder_command(driver.get_clock().now().to_msg(), 2, 0.0)
        bad.velocity = [math.nan]
        before = driver.intake.total()
        _publisher(controller, contract.cylinder_command_topic(2)).publish(bad)
        assert driver.intake.total() == before + 1
        assert driver.intake.rejected[2] == {'contract': 1}
        # A second publisher on a linked command topic, from another node: the driver
        # listens to its own process's controller only.
        calls = _spy_commands(driver)
        outsider = session.bringup.create_publisher(
            JointState, contract.cylinder_command_topic(3), qos_for(contract.CYLINDER_COMMAND))
        for _ in range(20):
            outsider.publish(build_cylinder_command(driver.get_clock().now().to_msg(), 3,
                                                    OUTSIDER_VELOCITY))
            session.spin_for(0.02)
        assert driver.intake.rejected[3] == {}
        # Leg 3's commands in the meantime all came from its controller, at the loop's rate.
        leg_3 = [velocity for leg, velocity in calls if leg == 3]
        assert len(leg_3) >= 5 and OUTSIDER_VELOCITY not in leg_3
        controller_3 = session.node('funnel_controller', contract.leg_namespace(3))
        assert controller_3.commands_published > 0
    finally:
        session.close()


def test_an_error_in_a_linked_controller_ends_the_run_in_stopped_drives(
        ros_context, monkeypatch):
    # In-process, a controller's force callback runs inside the leg driver's sense phase:
    # its exception must still end the spin, and closing the graph must still stop every
    # drive (quick stop, then disable voltage) while the devices still listen.
    from bitnaza_posture.funnel_controller_node import FunnelControllerNode
    original = FunnelControllerNode._on_force
    calls = []

    def failing(self, msg):
        calls.append(1)
        if len(calls) == 1500:
            raise ZeroDivisionError('injected in a linked controller')
        original(self, msg)

    monkeypatch.setattr(FunnelControllerNode, '_on_force', failing)
    session = _wire_session(ros_context)
    emulator = session.node('mock_hardware').can_emulator
    try:
        assert session.spin_for(30.0, until=lambda: session.bringup.enabled)
        with pytest.raises(ZeroDivisionError, match='injected in a linked controller'):
            session.spin_for(30.0)
        assert len(calls) == 1500
    finally:
        session.close()
    assert '/leg_can_driver' in session.destroyed
    for leg in contract.LEG_NUMBERS:
        drive = emulator.drives[leg]
        assert drive.quick_stop_cw_s is not None and drive.disable_cw_s is not None, leg
        assert drive.disable_cw_s >= drive.quick_stop_cw_s
        assert emulator.last_rpdo(leg)[1] == 0
