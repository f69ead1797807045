"""
Launch-free integration tests: the full graph on the mock robot.

Bringup starts the mock robot, the posture planner and six funnel (or impedance)
controllers in one process on one executor, exactly as ``make demo`` does; each crossing
runs in a bringup process of its own, as on the robot: on the topic face, and once on the
wire face (the real ``mti300_driver`` and ``leg_can_driver`` over the device emulators), and
once on the simulated clock (``sim_time``: the mock publishes ``/clock``, every node follows
it) with both cores kept busy by two other processes.
Stated bounds, on the IMU's 20 Hz roll and pitch: standing level within +-0.3 deg; crossing
the slope courses with the funnel controllers, every angle within +-1.5 deg and each range
under 2.0 deg (the paper's hardware: 0.69-1.06 deg). The topic-face crossings run on the
simulated clock (about real time on an idle machine: 20-25 s each), the wire face on wall time.
"""
import json
import os
import subprocess
import sys

import pytest
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import joint_values, parse_funnel_state
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.system.bringup import BringupSession

pytestmark = pytest.mark.ros

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
ANGLE_LIMIT_DEG = 1.5
RANGE_LIMIT_DEG = 2.0
LEVEL_LIMIT_DEG = 0.3
SIM_CROSSING_S = 20.0     # run time of the sim-time crossing (3 s stand, 15 s course, rest)


def _context(domain_id):
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(domain_id)
    context = Context()
    rclpy.init(context=context)
    return context


def _overrides(**values):
    return [Parameter(k.replace('__', '.'), value=v) for k, v in values.items()]


def _source_tree_prefix_path(env):
    """
    Return AMENT_PREFIX_PATH without this workspace's install/.

    The code comes from src/, so do the parameter files: config_file then falls back to
    config/ (a stale install/ would pair new code with old files).
    """
    install = os.path.join(TOP, 'install')
    return os.pathsep.join(
        [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
         if p and not os.path.abspath(p).startswith(install)] or [TOP])   # TOP: no index


def _bringup_process(domain_id, report_path, **params):
    """Run bringup as its own process, as on the robot; return its posture report."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(domain_id))
    sources = [os.path.join(TOP, 'src', pkg) for pkg in
               ('bitnaza_msgs_py', 'bitnaza_posture', 'bitnaza_drivers')]
    env['PYTHONPATH'] = os.pathsep.join(sources + [env.get('PYTHONPATH', '')])
    env['AMENT_PREFIX_PATH'] = _source_tree_prefix_path(env)
    args = [sys.executable, '-m', 'bitnaza_posture.system.bringup', '--ros-args', '--params-file',
            os.path.join(TOP, 'config', 'bringup.yaml'), '-p', f'report_json:={report_path}']
    for key, value in params.items():
        args += ['-p', f'{key}:={value}']
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=240)
    assert os.path.exists(report_path), f'bringup wrote no report: {done.stdout[-3000:]}' \
        f'{done.stderr[-3000:]}'
    with open(report_path, encoding='utf-8') as handle:
        return json.load(handle)


@pytest.fixture(scope='module')
def course_runs(tmp_path_factory):
    """Run the crossings once: funnel on both courses and on the wire face, impedance."""
    folder = tmp_path_factory.mktemp('bringup')
    runs = {}
    for domain, (key, controller, course, hardware) in enumerate((
            ('funnel-parallel', 'funnel', 'parallel', 'mock'),
            ('funnel-separated', 'funnel', 'separated', 'mock'),
            ('impedance-parallel', 'impedance', 'parallel', 'mock'),
            ('wire-parallel', 'funnel', 'parallel', 'mock_wire'))):
        # The topic face runs on the mock's simulated clock: a busy machine slows simulated
        # time instead of starving the controllers, so the bounds hold under load. The wire
        # face stays on wall time: the drivers' timeouts are monotonic, as on the robot.
        sim_time = 'true' if hardware == 'mock' else 'false'
        params = dict(controller=controller, course=course, hardware=hardware,
                      progress_period_s=0.0, seed=3, sim_time=sim_time)
        runs[key] = _bringup_process(20 + domain, str(folder / f'{key}.json'), **params)
        if hardware == 'mock_wire' and _starved(runs[key]):
            # The wire face runs the real drivers on wall time, its process at a whole core
            # on this 2-core machine: a stall over 0.1 s is a real stale-data stop (the rule
            # works). Run it once more and judge that run; a second starved run fails.
            runs[key] = _bringup_process(24, str(folder / f'{key}-again.json'), **params)
    return runs


def _starved(report):
    """Return whether a run's only stops are stale-data stops of a process at a full core."""
    stops = list(report.get('watchdog_stops', {}).values()) + \
        list(report.get('hardware_stops', {}).values())
    stale = ('stale', 'stamp_old', 'silent', 'desired_age')
    return bool(stops) and report.get('cpu_fraction_of_one_core', 0.0) > 0.9 \
        and all(any(word in stop for word in stale) for stop in stops) \
        and not any(report.get('violations', []))


def _why(s):
    """Return the report's fields that explain a failed crossing."""
    keys = ('roll_min_deg', 'roll_max_deg', 'pitch_min_deg', 'pitch_max_deg', 'violations',
            'events', 'funnel_ticks', 'enable_delay_s', 'watchdog_stops', 'hardware_stops',
            'hardware_overruns',
            'force_samples', 'imu_samples', 'cpu_fraction_of_one_core')
    return json.dumps({k: s.get(k) for k in keys}, default=str)


@pytest.mark.parametrize('key', ['funnel-parallel', 'funnel-separated', 'wire-parallel'])
def test_crossing_keeps_roll_and_pitch_inside_the_bound(course_runs, key):
    s = course_runs[key]
    assert s['legs_enabled']
    assert s['imu_samples'] > 250, 'IMU stream did not run at 20 Hz for the crossing'
    for axis in ('roll', 'pitch'):
        assert abs(s[f'{axis}_min_deg']) < ANGLE_LIMIT_DEG, _why(s)
        assert abs(s[f'{axis}_max_deg']) < ANGLE_LIMIT_DEG, _why(s)
        assert s[f'{axis}_range_deg'] < RANGE_LIMIT_DEG, _why(s)
    # The slopes really excited the posture loop: the funnels fired events on every leg.
    assert all(n > 0 for n in s['events']), s['events']


@pytest.mark.parametrize('key', ['funnel-parallel', 'funnel-separated', 'wire-parallel'])
def test_no_funnel_violation_and_control_kept_running(course_runs, key):
    s = course_runs[key]
    assert sum(s['violations']) == 0, _why(s)
    # No latched stop (the drivers' or the mock's safety stop), and each controller
    # computed a command for at least 95 % of the force samples. This VM is no real-time
    # machine: a rare process stall of ~150 ms trips the 0.1 s watchdogs (zero command,
    # ERROR diagnostic) and the controllers resume; that must not latch or cost the posture.
    assert not s['hardware_stops'], _why(s)
    for ticks in s['funnel_ticks']:
        assert ticks >= 0.95 * s['force_samples'], _why(s)
    for lo, hi in zip(s['force_error_min_n'], s['force_error_max_n']):
        assert lo is not None and -1000.0 < lo <= hi < 1000.0    # inside psi(0) = a + xi


def test_funnel_beats_impedance_on_the_angle_range(course_runs):
    funnel = course_runs['funnel-parallel']
    impedance = course_runs['impedance-parallel']
    assert impedance['legs_enabled'] and impedance['imu_samples'] > 250
    assert funnel['angle_range_deg'] < impedance['angle_range_deg'], \
        (_why(funnel), _why(impedance))


class _Probe:
    """
    Records commands, cylinder states and leg 2's funnel state in the session.

    Times are the mock's clock (simulated with ``sim_time``) at reception.
    """

    def __init__(self, session):
        self.node = rclpy.create_node('integration_probe', context=session.context)
        session.executor.add_node(self.node)
        clock = session.node('mock_hardware').get_clock()
        self.now_s = lambda: clock.now().nanoseconds * 1e-9
        self.commands = {leg: [] for leg in contract.LEG_NUMBERS}
        self.rods = []
        self.funnel_2 = []
        for leg in contract.LEG_NUMBERS:
            self.node.create_subscription(
                JointState, contract.cylinder_command_topic(leg),
                lambda msg, leg=leg: self.commands[leg].append(
                    (self.now_s(), msg.velocity[0])), qos_for(contract.CYLINDER_COMMAND))
        self.node.create_subscription(
            JointState, contract.LEGS_CYLINDER_STATE.name,
            lambda msg: self.rods.append((self.now_s(), joint_values(msg, 'position'),
                                          joint_values(msg, 'velocity'))),
            qos_for(contract.LEGS_CYLINDER_STATE))
        self.node.create_subscription(
            Float64MultiArray, contract.funnel_state_topic(2),
            lambda msg: self.funnel_2.append((self.now_s(), parse_funnel_state(msg))),
            qos_for(contract.FUNNEL_STATE))

    def set_parameter(self, session, node_name, name, value):
        client = self.node.create_client(SetParameters, f'{node_name}/set_parameters')
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()]))
        assert session.spin_for(10.0, until=future.done)
        return future.result().results[0]

    def spin(self, session, seconds):
        """Spin ``seconds`` of the mock's (simulated) clock; a starved run takes longer."""
        end_s = self.now_s() + seconds
        session.spin_for(20.0 * seconds + 30.0, until=lambda: self.now_s() >= end_s)


def test_standing_tuning_and_a_dying_force_sensor(ros_domain, monkeypatch):
    """
    Level standing, a live ``ros2 param set``, then a force sensor dies.

    One session on flat ground (the robot stands still for the whole test), on the mock's
    simulated clock: every time window below is simulated time.
    """
    monkeypatch.setenv('AMENT_PREFIX_PATH', _source_tree_prefix_path(os.environ))
    context = _context(ros_domain)
    session = BringupSession(context, _overrides(course='flat', speed_m_per_s=0.0,
                                                 duration_s=60.0, progress_period_s=0.0,
                                                 sim_time=True))
    try:
        probe = _Probe(session)
        bringup = session.bringup
        assert session.spin_for(20.0, until=lambda: bringup.enabled), 'legs never enabled'
        probe.spin(session, 4.0)
        # 1. The robot stands level.
        s = session.summary()
        assert s['imu_samples'] >= 40
        assert abs(s['roll_min_deg']) < LEVEL_LIMIT_DEG and abs(s['roll_max_deg']) < \
            LEVEL_LIMIT_DEG, s
        assert abs(s['pitch_min_deg']) < LEVEL_LIMIT_DEG and abs(s['pitch_max_deg']) < \
            LEVEL_LIMIT_DEG, s
        assert sum(s['violations']) == 0
        # 2. `ros2 param set /leg_2/funnel_controller funnel.xi 350` takes effect next tick.
        result = probe.set_parameter(session, '/leg_2/funnel_controller', 'funnel.xi', 350.0)
        assert result.successful, result.reason
        changed_at = probe.now_s()
        result = probe.set_parameter(session, '/leg_2/funnel_controller', 'funnel.xi', -5.0)
        assert not result.successful and 'funnel.xi' in result.reason
        probe.spin(session, 2.0)
        after = [rec for t, rec in probe.funnel_2 if t > changed_at + 0.05]
        assert len(after) > 200, 'leg 2 funnel state not streaming'
        assert min(rec['funnel_n'] for rec in after) >= 350.0 - 1e-6
        assert after[-1]['funnel_n'] == pytest.approx(350.0, abs=5.0)
        # 3. Leg 3's force sensor dies: every leg stops within the watchdog time and
        #    nothing moves after it.
        result = probe.set_parameter(session, '/mock_hardware', 'fault.force_silent_leg', 3)
        assert result.successful, result.reason
        died_at = probe.now_s()
        probe.spin(session, 3.0)
        watchdog_s = 0.1 + 0.05        # command/force timeouts of config/*.yaml
        late = [c for c in probe.commands[3] if c[0] > died_at + watchdog_s + 0.1]
        assert late and all(v == 0.0 for _, v in late), late[:5]
        moving = [(t, vel) for t, _, vel in probe.rods if t > died_at + watchdog_s + 0.1]
        assert len(moving) > 100
        assert all(max(abs(v) for v in vel) < 1e-6 for _, vel in moving), moving[:3]
        first = next(pos for t, pos, _ in probe.rods if t > died_at + watchdog_s + 0.1)
        last = probe.rods[-1][1]
        assert max(abs(a - b) for a, b in zip(first, last)) < 1e-6
        stops = session.summary()['watchdog_stops']
        assert 'funnel_controller: leg_3' in stops, stops
    finally:
        session.close()
        rclpy.try_shutdown(context=context)


@pytest.fixture
def busy_cores():
    """Keep both cores busy with two other processes (killed afterwards)."""
    hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass'])
            for _ in range(2)]
    try:
        yield hogs
    finally:
        for hog in hogs:
            hog.kill()
        for hog in hogs:
            hog.wait(timeout=10.0)


def test_crossing_on_sim_time_with_both_cores_busy(busy_cores, ros_domain, tmp_path):
    """
    The funnel crossing of the parallel slopes passes on the simulated clock under load.

    Two busy-loop processes take both cores; bringup runs with ``sim_time``: the mock
    publishes ``/clock`` and steps a fixed 4 ms per tick, every node follows it, so a
    starved process slows simulated time instead of tripping the watchdogs. The crossing must
    meet the same bounds as the unloaded crossings: no violation, no latched stop, control
    for >= 95 % of the force samples, every angle within the bound.
    """
    s = _bringup_process(ros_domain, str(tmp_path / 'sim-time-busy.json'),
                         controller='funnel', course='parallel', hardware='mock',
                         progress_period_s=0.0, seed=3, sim_time='true',
                         duration_s=SIM_CROSSING_S)
    assert all(hog.poll() is None for hog in busy_cores), 'the load did not run throughout'
    assert s['legs_enabled'], _why(s)
    # The stamps are simulated time: 20 Hz of it over the whole crossing (the slopes are
    # behind the rear legs after ~15 s of simulated time).
    assert s['imu_samples'] > 0.9 * 20.0 * (SIM_CROSSING_S - 2.0), _why(s)
    for axis in ('roll', 'pitch'):
        assert abs(s[f'{axis}_min_deg']) < ANGLE_LIMIT_DEG, _why(s)
        assert abs(s[f'{axis}_max_deg']) < ANGLE_LIMIT_DEG, _why(s)
        assert s[f'{axis}_range_deg'] < RANGE_LIMIT_DEG, _why(s)
    assert all(n > 0 for n in s['events']), s['events']
    assert sum(s['violations']) == 0, _why(s)
    assert not s['hardware_stops'], _why(s)
    assert not s['watchdog_stops'], _why(s)
    for ticks in s['funnel_ticks']:
        assert ticks >= 0.95 * s['force_samples'], _why(s)
    for lo, hi in zip(s['force_error_min_n'], s['force_error_max_n']):
        assert lo is not None and -1000.0 < lo <= hi < 1000.0
