"""The driver node against the MTi-300 emulator on a real pty, launch-free."""
import math
import os
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
import pytest
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu
import yaml

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.imu.mti300_node import Mti300DriverNode, TABLE
from bitnaza_drivers.imu.mti300_plausibility import PlausibilityLimits
from bitnaza_drivers.imu.mti300_settings import DriverSettings, Session
from bitnaza_drivers.mock.mti300_emulator import ImuState, Mti300Emulator
from bitnaza_msgs_py.messages import parse_imu, seconds_from_time
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.param_fuzz import fuzz_parameters
from bitnaza_msgs_py.qos import DIAGNOSTICS_QOS, SENSOR_QOS
from bitnaza_msgs_py.robot import (IMU_ACCELERATION_RANGE_M_PER_S2,
                                   IMU_ANGULAR_RATE_RANGE_RAD_PER_S)
from bitnaza_msgs_py.testing import wait_for

pytestmark = pytest.mark.ros


class Rig:
    """Emulator + driver + probe node on one executor."""

    def __init__(self, context, emulator, **params):
        self.emulator = emulator.start()
        overrides = [Parameter('port', value=emulator.link_path),
                     Parameter('reconnect_backoff_min_s', value=0.1),
                     Parameter('reconnect_backoff_max_s', value=0.5)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = Mti300DriverNode(context=context, parameter_overrides=overrides)
        self.probe = rclpy.create_node('probe', context=context)
        self.imu, self.rpy, self.diag = [], [], []
        self.probe.create_subscription(
            Imu, '/imu/data', lambda m: self.imu.append((time.monotonic(), m)), SENSOR_QOS)
        self.probe.create_subscription(Vector3Stamped, '/imu/rpy', self.rpy.append,
                                       SENSOR_QOS)
        self.probe.create_subscription(DiagnosticArray, '/diagnostics', self.diag.append,
                                       DIAGNOSTICS_QOS)
        self.executor = make_executor('events', context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)

    def wait(self, predicate, timeout_s=10.0):
        return wait_for(self.executor, predicate, timeout_s)

    def spin_for(self, duration_s):
        wait_for(self.executor, lambda: False, duration_s)

    def last_status(self) -> DiagnosticStatus:
        return self.diag[-1].status[0]

    def last_values(self):
        return {kv.key: kv.value for kv in self.last_status().values}

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()
        self.emulator.stop()


@pytest.fixture
def rig_factory(ros_context):
    rigs = []

    def make(emulator=None, **params):
        rig = Rig(ros_context, emulator or Mti300Emulator(), **params)
        rigs.append(rig)
        return rig
    yield make
    for rig in rigs:
        rig.close()


def test_configures_and_publishes_orientation_at_20_hz(rig_factory):
    rig = rig_factory(Mti300Emulator(state=ImuState(
        roll_rad=0.1, pitch_rad=-0.2, yaw_rad=0.5, rate_of_turn_rad_per_s=(0.01, 0.02, 0.03),
        acceleration_m_per_s2=(0.1, -0.2, 9.8))))
    assert rig.wait(lambda: len(rig.imu) >= 3), 'no imu/data'
    assert rig.node.session is Session.MEASURING
    # The emulator was streaming at 100 Hz; the driver reconfigured it to 20 Hz.
    assert rig.emulator.rate_hz == 20
    # In this order; a loaded machine may make the driver resend a request (0.1 s).
    received = rig.emulator.received
    steps = [m for k, m in enumerate(received) if k == 0 or received[k - 1] != m]
    assert steps[:5] == [0x30, 0x00, 0x12, 0xC0, 0x10], received
    start = len(rig.imu)
    t0 = time.monotonic()
    rig.spin_for(2.0)
    rate_hz = (len(rig.imu) - start) / (time.monotonic() - t0)
    assert 15.0 <= rate_hz <= 25.0
    msg = rig.imu[-1][1]
    sample = parse_imu(msg)
    assert sample.orientation_valid
    assert (sample.roll_rad, sample.pitch_rad, sample.yaw_rad) == pytest.approx(
        (0.1, -0.2, 0.5), abs=1e-5)
    assert sample.angular_velocity_rad_per_s == pytest.approx((0.01, 0.02, 0.03), abs=1e-6)
    assert sample.linear_acceleration_m_per_s2 == pytest.approx((0.1, -0.2, 9.8), abs=1e-5)
    assert msg.header.frame_id == 'imu_link'
    assert msg.orientation_covariance[0] == pytest.approx(0.0035 ** 2)
    assert msg.angular_velocity_covariance[4] == pytest.approx(0.002 ** 2)
    assert msg.linear_acceleration_covariance[8] == pytest.approx(0.01 ** 2)
    assert abs(seconds_from_time(msg.header.stamp) - time.time()) < 2.0
    assert rig.wait(lambda: rig.rpy and rig.diag)
    assert (rig.rpy[-1].vector.x, rig.rpy[-1].vector.y) == pytest.approx((0.1, -0.2), abs=1e-5)
    assert rig.wait(lambda: rig.last_values().get('session') == 'measuring')
    values = rig.last_values()
    assert values['device_id'] == '0x03701234' and values['firmware'] == '1.8.2'
    assert rig.last_status().level == DiagnosticStatus.OK
    assert values['packet_gaps'] == '0' and values['checksum_failures'] == '0'


def test_invalid_orientation_is_marked_absent(rig_factory):
    rig = rig_factory(Mti300Emulator(state=ImuState(roll_rad=0.3, status_word=0x1)))
    assert rig.wait(lambda: len(rig.imu) >= 3)
    msg = rig.imu[-1][1]
    assert msg.orientation_covariance[0] == -1.0
    assert msg.angular_velocity_covariance[0] >= 0.0
    assert rig.rpy == []
    assert rig.wait(lambda: rig.diag and rig.last_status().level == DiagnosticStatus.WARN)
    assert 'orientation' in rig.last_status().message
    rig.emulator.set_state(status_word=0x3)
    assert rig.wait(lambda: rig.imu[-1][1].orientation_covariance[0] > 0.0, 5.0)
    assert parse_imu(rig.imu[-1][1]).roll_rad == pytest.approx(0.3, abs=1e-5)


def test_unplug_and_replug_recovers(rig_factory):
    rig = rig_factory()
    assert rig.wait(lambda: len(rig.imu) >= 3)
    rig.emulator.unplug()
    assert rig.wait(lambda: rig.node.session is Session.DISCONNECTED, 5.0)
    assert rig.wait(lambda: rig.diag and rig.last_status().level == DiagnosticStatus.ERROR,
                    5.0)
    rig.spin_for(0.5)                       # a few failed re-opens with back-off
    count = len(rig.imu)
    rig.emulator.replug()
    assert rig.wait(lambda: len(rig.imu) >= count + 5, 10.0), 'messages did not resume'
    assert rig.wait(lambda: int(rig.last_values().get('reconnects', 0)) >= 1
                    and rig.last_status().level == DiagnosticStatus.OK, 5.0)
    assert rig.emulator.rate_hz == 20        # reconfigured after the replug


def test_garbage_corrupt_checksums_and_gaps_are_counted(rig_factory):
    rig = rig_factory(Mti300Emulator(state=ImuState(pitch_rad=0.25)), rate_hz=50)
    assert rig.wait(lambda: len(rig.imu) >= 3)
    rig.emulator.inject_garbage(300)
    rig.emulator.inject_garbage(bytes.fromhex('FA FF 36 05 FA FA'))
    rig.emulator.corrupt_checksums(4)
    rig.spin_for(0.3)
    rig.emulator.skip_packets(7)
    rig.spin_for(0.3)
    count = len(rig.imu)
    assert rig.wait(lambda: len(rig.imu) >= count + 10)

    def counted():
        v = rig.last_values() if rig.diag else {}
        return (int(v.get('checksum_failures', 0)) >= 4 and int(v.get('resyncs', 0)) >= 300
                and int(v.get('packet_gaps', 0)) >= 1 and int(v.get('packets_lost', 0)) >= 7)
    assert rig.wait(counted, 5.0), rig.last_values()
    assert rig.node.session is Session.MEASURING
    assert parse_imu(rig.imu[-1][1]).pitch_rad == pytest.approx(0.25, abs=1e-5)


@pytest.mark.parametrize('precision, frame', [(mtdata2.FP1632, mtdata2.FRAME_NED),
                                              (mtdata2.FP1220, mtdata2.FRAME_NWU)])
def test_other_precisions_and_frames_from_the_device(rig_factory, precision, frame):
    # The emulator ignores the requested format (as a misconfigured device would).
    rig = rig_factory(Mti300Emulator(state=ImuState(roll_rad=-0.4, pitch_rad=0.15,
                                                    yaw_rad=2.0),
                                     precision=precision, frame=frame))
    assert rig.wait(lambda: len(rig.imu) >= 3)
    sample = parse_imu(rig.imu[-1][1])
    assert (sample.roll_rad, sample.pitch_rad, sample.yaw_rad) == pytest.approx(
        (-0.4, 0.15, 2.0), abs=1e-5)


def test_rate_parameter_validation_and_live_change(rig_factory):
    rig = rig_factory()
    assert rig.wait(lambda: len(rig.imu) >= 2)
    (result,) = rig.node.set_parameters([Parameter('rate_hz', value=30)])
    assert not result.successful and 'divisor of 400' in result.reason
    (result,) = rig.node.set_parameters([Parameter('rate_hz', value=50)])
    assert result.successful
    assert rig.wait(lambda: rig.emulator.rate_hz == 50
                    and rig.node.session is Session.MEASURING)
    for frame_id in ('', '/imu_link', 'imu link'):
        (result,) = rig.node.set_parameters([Parameter('frame_id', value=frame_id)])
        assert not result.successful and 'frame_id' in result.reason
    for name in ('plausibility.spike_acceleration_m_per_s2', 'plausibility.history'):
        value = 1000.0 if name.endswith('s2') else 15
        (result,) = rig.node.set_parameters([Parameter(name, value=value)])
        assert not result.successful               # read-only: cannot be loosened live
    start = len(rig.imu)
    t0 = time.monotonic()
    rig.spin_for(1.0)
    assert 35.0 <= (len(rig.imu) - start) / (time.monotonic() - t0) <= 65.0


def test_a_live_frame_id_change_applies_to_the_next_sample_without_reconfiguring(rig_factory):
    rig = rig_factory(Mti300Emulator(state=ImuState(roll_rad=0.2)), rate_hz=50)
    assert rig.wait(lambda: len(rig.imu) >= 3 and rig.rpy)
    requests = len(rig.emulator.received)
    results = rig.node.set_parameters([Parameter('frame_id', value='imu_top'),
                                       Parameter('orientation_stddev_rad', value=0.01)])
    assert all(r.successful for r in results)
    count = len(rig.imu)
    assert rig.wait(lambda: len(rig.imu) >= count + 5 and rig.rpy[-1].header.frame_id
                    == 'imu_top', 5.0)
    msg = rig.imu[-1][1]
    assert msg.header.frame_id == 'imu_top'
    assert msg.orientation_covariance[0] == pytest.approx(0.01 ** 2)
    assert rig.node.settings.frame_id == 'imu_top'
    assert rig.emulator.received[requests:] == [], 'a frame_id change reconfigured the device'
    assert rig.node.session is Session.MEASURING


def test_without_configuration_it_reads_the_stored_output(rig_factory):
    rig = rig_factory(Mti300Emulator(state=ImuState(roll_rad=0.05)), configure_device=False)
    assert rig.wait(lambda: len(rig.imu) >= 10)
    assert rig.emulator.received == []
    assert rig.emulator.rate_hz == 100
    assert parse_imu(rig.imu[-1][1]).roll_rad == pytest.approx(0.05, abs=1e-5)


def test_read_timeout_reconnects(rig_factory):
    emulator = Mti300Emulator()
    rig = rig_factory(emulator, read_timeout_s=0.3)
    assert rig.wait(lambda: len(rig.imu) >= 2)
    emulator.start_in_measurement = False
    emulator.measuring = False                # the device goes quiet, the pty stays
    assert rig.wait(lambda: rig.node.counters['read_timeouts'] >= 1, 5.0)
    assert rig.wait(lambda: rig.node.counters['reconnects'] >= 1, 5.0)
    count = len(rig.imu)
    assert rig.wait(lambda: len(rig.imu) > count, 5.0)    # reconfigured: streams again


def test_bad_start_up_rate_is_refused(ros_context):
    with pytest.raises(ValueError, match='divisor'):
        Mti300DriverNode(context=ros_context,
                         parameter_overrides=[Parameter('rate_hz', value=7)])


def test_rate_too_high_for_the_baud_rate_is_refused(ros_context):
    with pytest.raises(ValueError, match='baud'):
        Mti300DriverNode(context=ros_context, port_factory=_no_port,
                         parameter_overrides=[Parameter('rate_hz', value=400)])
    node = Mti300DriverNode(context=ros_context, port_factory=_no_port, parameter_overrides=[
        Parameter('rate_hz', value=400), Parameter('baudrate', value=921600)])
    node.destroy_node()


# The keys a user edits per robot or adapter; any other key in the file must differ from its
# default (the file holds nothing that merely repeats the parameter table).
USER_KEYS = {'port', 'baudrate', 'rate_hz', 'frame_id'}


def _file_parameters(config_dir):
    with open(os.path.join(config_dir, 'mti300_driver.yaml')) as f:
        tree = yaml.safe_load(f)['mti300_driver']['ros__parameters']
    params = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            params.update({f'{key}.{k}': v for k, v in value.items()})
        else:
            params[key] = value
    return params


def test_config_file_keys_are_declared(ros_context, config_dir):
    params = _file_parameters(config_dir)
    assert USER_KEYS <= set(params)
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = Mti300DriverNode(context=ros_context, parameter_overrides=overrides,
                            port_factory=_no_port)
    try:
        for key, value in params.items():
            assert node.has_parameter(key), key
            got = node.get_parameter(key).value
            assert got == value or (isinstance(value, float) and math.isclose(got, value))
        assert node.settings.rate_hz == params['rate_hz']
        assert node.settings.frame_id == params['frame_id']
    finally:
        node.destroy_node()


def test_config_file_holds_only_user_keys_or_changed_defaults(config_dir):
    defaults = TABLE.defaults()
    repeated = [k for k, v in _file_parameters(config_dir).items()
                if k not in USER_KEYS and defaults[k] == v]
    assert repeated == [], f'keys that only repeat their default: {repeated}'


def test_parameter_table_defaults_come_from_the_core_dataclasses():
    defaults = TABLE.defaults()
    assert defaults['rate_hz'] == DriverSettings().rate_hz
    assert defaults['frame_id'] == DriverSettings().frame_id == 'imu_link'
    limits = PlausibilityLimits()
    assert defaults['plausibility.history'] == limits.history
    assert defaults['plausibility.spike_rate_rad_per_s'] == limits.spike_rate_rad_per_s
    built = TABLE.build(dict(defaults, rate_hz=50, **{'plausibility.history': 5}))
    assert built['driver'] == DriverSettings(rate_hz=50)
    assert built['plausibility'] == PlausibilityLimits(history=5)


def test_the_docs_page_holds_the_parameter_table():
    path = os.path.join(os.path.dirname(__file__), '..', '..', '..', 'docs', 'mti300_driver.md')
    with open(path, encoding='utf-8') as handle:
        text = handle.read()
    # The block format of the posture pages (src/bitnaza_posture/test/test_parameter_docs.py).
    begin = ('<!-- parameter table: TABLE.markdown() of bitnaza_drivers.imu.mti300_node; '
             'test_parameter_docs checks it -->\n\n')
    end = '\n\n<!-- end of the parameter table -->'
    assert begin in text and end in text
    pasted = text[text.index(begin) + len(begin):text.index(end)]
    assert pasted == TABLE.markdown(), 'docs/mti300_driver.md: paste TABLE.markdown() again'


def _no_port(path, baudrate):
    raise OSError('no port in this test')


def _published_ok(rig):
    """Every published Imu is finite and within the MTi-300's measuring ranges."""
    for _, msg in rig.imu:
        a = (msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z)
        w = (msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z)
        assert all(math.isfinite(v) for v in a + w)
        assert max(abs(v) for v in a) <= IMU_ACCELERATION_RANGE_M_PER_S2, a
        assert max(abs(v) for v in w) <= IMU_ANGULAR_RATE_RANGE_RAD_PER_S, w


def test_out_of_range_acceleration_is_never_published_and_named(rig_factory):
    rig = rig_factory(rate_hz=50)
    assert rig.wait(lambda: len(rig.imu) >= 3)
    rig.emulator.set_state(acceleration_m_per_s2=(0.0, 0.0, 1e6))   # issue 7 item 8
    assert rig.wait(lambda: rig.node.plausibility_counters['acceleration_range'] >= 10, 5.0)
    assert rig.wait(lambda: rig.diag and rig.last_status().level == DiagnosticStatus.ERROR
                    and 'acceleration_range' in rig.last_status().message, 5.0), \
        rig.last_status()
    values = rig.last_values()
    assert int(values['rejected_acceleration_range']) >= 10
    assert values['last_rejection'].startswith('acceleration_range')
    _published_ok(rig)
    rig.emulator.set_state(acceleration_m_per_s2=(0.0, 0.0, 9.80665))
    count = len(rig.imu)
    assert rig.wait(lambda: len(rig.imu) >= count + 5, 5.0)
    assert rig.wait(lambda: rig.last_status().level == DiagnosticStatus.OK, 5.0)
    _published_ok(rig)


def test_single_spike_is_rejected_and_a_real_step_passes(rig_factory):
    plan = {'n': 0, 'spike_at': None, 'az': 9.80665}

    def source():
        plan['n'] += 1
        az = 40.0 if plan['n'] == plan['spike_at'] else plan['az']
        return ImuState(rate_of_turn_rad_per_s=(0.0, 0.0, 0.0),
                        acceleration_m_per_s2=(0.0, 0.0, az))
    rig = rig_factory(Mti300Emulator(source=source), rate_hz=50)
    assert rig.wait(lambda: len(rig.imu) >= 5)
    plan['spike_at'] = plan['n'] + 3
    assert rig.wait(lambda: rig.node.plausibility_counters['spike'] >= 1, 5.0)
    rig.spin_for(0.3)
    assert all(m.linear_acceleration.z < 10.0 for _, m in rig.imu), 'the spike was published'
    plan['az'] = 30.0                                       # a real, sustained step
    assert rig.wait(lambda: rig.imu[-1][1].linear_acceleration.z == pytest.approx(30.0), 5.0)
    assert rig.node.plausibility_counters['confirmed_steps'] >= 2      # start + the step
    assert rig.node.plausibility_counters['spike'] >= 2               # held one sample
    _published_ok(rig)


def test_packets_without_a_valid_field_are_not_published(rig_factory):
    # A device streaming only counters, time and status (like a GNSS-only packet).
    config = [(mtdata2.XDI_PACKET_COUNTER, 20), (mtdata2.XDI_SAMPLE_TIME_FINE, 20),
              (mtdata2.XDI_STATUS_WORD, 20)]
    rig = rig_factory(Mti300Emulator(configuration=config), configure_device=False)
    assert rig.wait(lambda: rig.node.plausibility_counters['no_valid_field'] >= 5, 5.0)
    assert rig.wait(lambda: rig.diag and rig.last_values().get('session') == 'measuring', 5.0)
    assert rig.imu == []
    assert rig.node.counters['imu_published'] == 0
    assert rig.last_status().level == DiagnosticStatus.WARN
    assert rig.last_status().message == 'waiting for the first sample'
    assert int(rig.last_values()['rejected_no_valid_field']) >= 5


def test_waiting_for_the_device_at_start_up_is_warn_not_error(ros_context):
    node = Mti300DriverNode(context=ros_context, port_factory=_no_port)
    probe = rclpy.create_node('probe', context=ros_context)
    diag = []
    probe.create_subscription(DiagnosticArray, '/diagnostics', diag.append, DIAGNOSTICS_QOS)
    executor = make_executor('events', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        assert wait_for(executor, lambda: len(diag) >= 2, 10.0)
        status = diag[-1].status[0]
        assert status.level == DiagnosticStatus.WARN
        assert status.message.startswith('waiting for the device')
        assert 'no port in this test' in status.message
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()


def _open_fds(pid):
    fds = []
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            fds.append(os.readlink(f'/proc/{pid}/fd/{fd}'))
        except OSError:
            pass
    return fds


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM, signal.SIGHUP,
                                    signal.SIGQUIT], ids=lambda s: signal.Signals(s).name)
def test_driver_process_ends_cleanly_on_each_signal(ros_domain, signum):
    emulator = Mti300Emulator().start()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), ROS_DOMAIN_ID=str(ros_domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'bitnaza_drivers.imu.mti300_node', '--ros-args',
         '-p', f'port:={emulator.link_path}', '-p', 'rate_hz:=50'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        tty = os.readlink(emulator.link_path)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (
                emulator.rate_hz == 50 and emulator.measuring and proc.poll() is None):
            time.sleep(0.05)
        assert emulator.rate_hz == 50 and emulator.measuring, 'the driver never configured'
        assert tty in _open_fds(proc.pid), 'the driver does not hold the port'
        time.sleep(0.5)                              # streaming for a while
        proc.send_signal(signum)
        code = proc.wait(timeout=20)
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        emulator.stop()
    assert code == 0, out
    assert 'Traceback' not in out and 'FATAL' not in out, out
    assert f'closed {emulator.link_path}' in out, out      # destroy_node released the port


def test_random_parameter_sets_never_crash_or_publish_bad_values(rig_factory):
    rig = rig_factory(rate_hz=50)
    assert rig.wait(lambda: len(rig.imu) >= 3)

    def check():
        for _, msg in rig.imu:
            values = (msg.linear_acceleration.x, msg.linear_acceleration.y,
                      msg.linear_acceleration.z, msg.angular_velocity.x,
                      msg.angular_velocity.y, msg.angular_velocity.z,
                      *msg.orientation_covariance, *msg.angular_velocity_covariance,
                      *msg.linear_acceleration_covariance)
            if not all(math.isfinite(v) for v in values):
                return f'non-finite value published: {values}'
            if max(abs(v) for v in values[:3]) > IMU_ACCELERATION_RANGE_M_PER_S2 \
                    or max(abs(v) for v in values[3:6]) > IMU_ANGULAR_RATE_RANGE_RAD_PER_S:
                return f'value out of range published: {values[:6]}'
        rig.imu.clear()
        return None
    report = fuzz_parameters(rig.executor, rig.node, cases=200, seed=3, check=check)
    assert report.exceptions == [], report.exceptions
    assert report.failures == [], report.failures
    assert report.unanswered == 0
    assert report.accepted > 20 and report.rejected > 20, str(report)
    # Every safety limit stayed where it was (read-only), and the node still streams.
    for name, value in (('plausibility.spike_acceleration_m_per_s2', 15.0),
                        ('plausibility.history', 3), ('poll_period_s', 0.01)):
        assert rig.node.get_parameter(name).value == value
    rig.node.set_parameters([Parameter('read_timeout_s', value=0.5),
                             Parameter('reconnect_backoff_min_s', value=0.1),
                             Parameter('reconnect_backoff_max_s', value=0.5)])
    (result,) = rig.node.set_parameters([Parameter('rate_hz', value=50)])
    assert result.successful
    rig.imu.clear()
    assert rig.wait(lambda: len(rig.imu) >= 10, 15.0), 'the driver stopped streaming'
    assert check() is None


def test_device_fault_at_start_up_is_an_error_but_a_silent_port_is_not(rig_factory):
    refusing = Mti300Emulator()
    refusing.refuse_output_configuration = 0x28      # a device error on every configuration
    rig = rig_factory(refusing)
    assert rig.wait(lambda: rig.node.counters['configuration_failures'] >= 1, 10.0)
    assert rig.wait(lambda: rig.diag and rig.node.session is Session.DISCONNECTED
                    and rig.last_status().level == DiagnosticStatus.ERROR, 5.0)
    assert 'device fault' in rig.last_status().message
    assert '0x28' in rig.last_status().message
    assert rig.imu == []


def test_a_flowing_stream_that_turns_empty_is_an_error(rig_factory):
    rig = rig_factory(rate_hz=50, read_timeout_s=0.3)
    assert rig.wait(lambda: len(rig.imu) >= 3)
    assert rig.wait(lambda: rig.diag and rig.last_status().level == DiagnosticStatus.OK, 5.0)
    # The device now sends packets without a valid field (one attribute rebinding: atomic).
    rig.emulator.configuration = [(mtdata2.XDI_PACKET_COUNTER, 50),
                                  (mtdata2.XDI_STATUS_WORD, 50)]
    assert rig.wait(lambda: rig.last_status().level == DiagnosticStatus.ERROR
                    and 'no plausible IMU sample' in rig.last_status().message, 5.0), \
        rig.last_status()
    assert rig.node.session is Session.MEASURING          # frames still flow: no reconnect
    count = len(rig.imu)
    rig.spin_for(0.3)
    assert len(rig.imu) == count
