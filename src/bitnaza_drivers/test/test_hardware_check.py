"""
hardware_check on the emulators: the CAN emulator over slcan on a pty, the MTi-300 on a pty.

Every case asserts the exit status and the exact problem lines, so a check that stops
noticing a missing or implausible device fails here.
"""
import os
import time

import pytest
import yaml
from can_fixtures import no_leaked_buses  # noqa: F401 - fixture

from bitnaza_drivers.commissioning import hardware_check as hc
from bitnaza_drivers.commissioning.hardware_check_cli import main, split_ros_args
from bitnaza_drivers.legs import cia402
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_drivers.mock.mti300_emulator import DEFAULT_CONFIGURATION, ImuState, Mti300Emulator
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus

LEGS = (1, 2, 3, 4, 5, 6)
FORCE_N = 713.0
# The emulator and the check share this process (and, in CI, two cores with other suites):
# a 100 Hz cycle and a 0.3 s SDO timeout keep the emulator's slcan link from falling behind.
CYCLE_HZ = 100.0
SDO_TIMEOUT_S = 0.3


@pytest.fixture
def can_emulator(no_leaked_buses):  # noqa: F811
    pty = SlcanPtyBus()
    emu = LegCanEmulator(pty, legs=LEGS)
    for leg in LEGS:
        emu.set_force(leg, FORCE_N + leg)
    emu.start()
    yield emu, pty.slave_name
    emu.stop()
    pty.shutdown()


@pytest.fixture
def imu_emulator(tmp_path):
    emu = Mti300Emulator(str(tmp_path / 'ttyMTi300'))
    emu.start()
    yield emu
    emu.stop()


def _can_config(channel, listen_s=0.5, **kwargs):
    return hc.CanCheckConfig((hc.BusSettings('slcan', channel, 1_000_000, LEGS),),
                             listen_s=listen_s, cycle_rate_hz=CYCLE_HZ,
                             sdo_timeout_s=SDO_TIMEOUT_S, **kwargs)


def _lines(report, what):
    return [p for p in report.problems() if what in p]


def test_all_present_through_the_executable(can_emulator, imu_emulator, tmp_path, capsys):
    _, channel = can_emulator
    params = tmp_path / 'devices.yaml'
    # The drivers' own files would be passed as they are; one file with both blocks here.
    params.write_text(yaml.safe_dump({
        'leg_can_driver': {'ros__parameters': {
            'interface': 'slcan', 'channel': channel, 'bitrate': 1000000,
            'cycle_rate_hz': CYCLE_HZ, 'sdo_timeout_s': SDO_TIMEOUT_S,
            'buses': {'channels': [channel], 'legs': ['1,2,3,4,5,6']}}},
        'mti300_driver': {'ros__parameters': {'port': imu_emulator.link_path,
                                              'baudrate': 115200}}}))
    status = main(['--ros-args', '--params-file', str(params), '-p', 'listen_s:=1.0'])
    out = capsys.readouterr().out
    assert status == 0, out
    assert out.rstrip().endswith('all devices present and plausible')
    for leg in LEGS:
        serial = f'{0x00C0FFEE + leg:08X}'
        assert f'00000B17/04020001/00010003/{serial}' in out, 'identity 0x1018 of every drive'
    assert out.count('BITNAZA emulated CiA 402 cylinder') == 6, 'device name 0x1008 (segmented)'
    assert out.count('switch on disabled (0x0040)') == 6 and out.count('80.00 mm') == 6
    assert out.count('0x00 no error') == 6
    assert '03701234' in out and 'MTi-300-2A8G4' in out and '1.8.2' in out
    assert 'E020@100' in out, 'the stored output configuration, read without writing it'
    assert imu_emulator.configuration == [tuple(c) for c in DEFAULT_CONFIGURATION], \
        'the check never writes the output configuration'


def test_the_robots_two_buses_from_the_drivers_own_file(config_dir, tmp_path, capsys,
                                                        no_leaked_buses):  # noqa: F811
    """config/leg_can_driver.yaml as it is (two buses, legs 1-3 and 4-6), the ports overridden."""
    ptys, emulators = [], []
    try:
        for legs in ((1, 2, 3), (4, 5, 6)):
            pty = SlcanPtyBus()
            emu = LegCanEmulator(pty, legs=legs)
            for leg in legs:
                emu.set_force(leg, FORCE_N)
            ptys.append(pty)
            emulators.append(emu.start())
        emulators[1].inject_heartbeat_loss(6)
        emulators[1].drives[6].sdo_silent = True
        channels = f'[{ptys[0].slave_name}, {ptys[1].slave_name}]'
        status = main(['--ros-args', '--params-file',
                       os.path.join(config_dir, 'leg_can_driver.yaml'),
                       '-p', 'interface:=slcan', '-p', f'buses.channels:={channels}',
                       '-p', f'cycle_rate_hz:={CYCLE_HZ}', '-p', f'sdo_timeout_s:={SDO_TIMEOUT_S}',
                       '-p', 'check_imu:=false', '-p', 'listen_s:=0.5'])
    finally:
        for emu in emulators:
            emu.stop()
        for pty in ptys:
            pty.shutdown()
    out = capsys.readouterr().out
    assert status == 1, out
    lines = out.rstrip().splitlines()
    assert lines[-2:] == [
        '1 problem(s):',
        f'  drive of leg 6 (node 6, slcan:{ptys[1].slave_name}): not heard (no heartbeat, no '
        'SDO answer, no TPDO1)']
    assert out.count('BITNAZA emulated CiA 402 cylinder') == 5
    assert f'slcan:{ptys[0].slave_name}' in out and '1,2,3' in out and '4,5,6' in out


def test_all_present_values_are_measured(can_emulator, imu_emulator):
    emu, channel = can_emulator
    report = hc.run_check(_can_config(channel, listen_s=1.0),
                          hc.ImuCheckConfig(imu_emulator.link_path))
    assert report.ok, report.problems()
    for sensor in report.sensors:
        assert sensor.mean_n == pytest.approx(FORCE_N + sensor.leg, abs=0.05)
        # The emulator's load cells have 0.05 N of noise: the rms over the window shows it.
        assert 0.02 < sensor.rms_noise_n < 0.1
        assert sensor.frames >= 0.8 * sensor.syncs and sensor.syncs > 0.5 * CYCLE_HZ
    assert [d.nmt_state for d in report.drives] == [cia402.HB_PRE_OPERATIONAL] * 6
    assert report.imu.rate_hz == pytest.approx(100.0, rel=0.2)
    assert report.imu.filter_valid_share == 1.0
    deadline = time.monotonic() + 2.0       # the emulator's thread handles the NMT frames
    while time.monotonic() < deadline and any(
            emu.drives[leg].nmt != cia402.HB_PRE_OPERATIONAL for leg in LEGS):
        time.sleep(0.01)
    assert all(emu.drives[leg].nmt == cia402.HB_PRE_OPERATIONAL for leg in LEGS), \
        'nodes found pre-operational are left pre-operational'
    assert all(emu.drive_state(leg) == cia402.State.SWITCH_ON_DISABLED for leg in LEGS), \
        'the check never moves a drive out of switch on disabled'


def test_a_drive_missing(can_emulator):
    emu, channel = can_emulator
    emu.inject_heartbeat_loss(5)          # no heartbeat, no TPDO1
    emu.drives[5].sdo_silent = True       # and no SDO answer: the drive is not there
    report = hc.run_check(_can_config(channel), None)
    assert not report.ok
    assert report.problems() == [
        'drive of leg 5 (node 5, slcan:' + channel + '): not heard (no heartbeat, no SDO '
        'answer, no TPDO1)']
    assert 'MISSING' in report.table()


def test_a_drive_in_fault(can_emulator):
    emu, channel = can_emulator
    emu.inject_drive_fault(3)
    report = hc.run_check(_can_config(channel), None)
    assert _lines(report, 'leg 3') == [
        f'drive of leg 3 (node 3, slcan:{channel}): error register 0x01 (generic)',
        f'drive of leg 3 (node 3, slcan:{channel}): statusword fault (0x0018)']
    assert len(report.problems()) == 2


def test_a_force_sensor_silent(can_emulator):
    emu, channel = can_emulator
    emu.silence_sensor(2)
    report = hc.run_check(_can_config(channel), None)
    assert report.problems() == [
        f'force sensor of leg 2 (slcan:{channel}): silent (no frame in 0.5 s of SYNC at '
        '100 Hz)']


def test_a_force_sensor_stuck_at_one_value(can_emulator):
    emu, channel = can_emulator
    emu.stick_sensor(4, 700.0)            # counter moving, value frozen: a dead bridge
    report = hc.run_check(_can_config(channel), None)
    lines = report.problems()
    assert len(lines) == 1 and lines[0].startswith(
        f'force sensor of leg 4 (slcan:{channel}): stuck at 700.00 N (noise rms 0.0000 N')


def test_a_force_sensor_with_a_frozen_counter(can_emulator):
    emu, channel = can_emulator
    emu.freeze_counter(6)
    report = hc.run_check(_can_config(channel), None)
    lines = report.problems()
    assert len(lines) == 1 and 'leg 6' in lines[0] and 'counter frozen' in lines[0]


def test_a_force_out_of_range(can_emulator):
    emu, channel = can_emulator
    emu.set_force(1, 9000.0)
    report = hc.run_check(_can_config(channel, force_range_n=(-5000.0, 5000.0)), None)
    lines = report.problems()
    assert len(lines) == 1 and 'leg 1' in lines[0]
    assert 'out of rated range' in lines[0]


def test_a_bus_that_cannot_be_opened():
    config = hc.CanCheckConfig((hc.BusSettings('slcan', '/nonexistent/ttyACM9', 1_000_000,
                                               (1, 2, 3)),), listen_s=0.2)
    report = hc.run_check(config, None)
    lines = report.problems()
    assert lines[0].startswith('bus slcan:/nonexistent/ttyACM9: cannot open')
    assert len(lines) == 1 + 3 + 3, 'each drive and sensor of the bus named once'
    assert 'drive of leg 2 (node 2, slcan:/nonexistent/ttyACM9): not heard (its bus is down)' \
        in lines


def test_the_imu_absent_no_port(tmp_path):
    path = str(tmp_path / 'no_such_tty')
    report = hc.run_check(None, hc.ImuCheckConfig(path, listen_s=0.3))
    assert len(report.problems()) == 1
    assert report.problems()[0].startswith(f'MTi-300 on {path}: absent: cannot open the port')


def test_the_imu_absent_port_silent():
    master, slave = os.openpty()          # a port with nothing behind it
    try:
        path = os.ttyname(slave)
        report = hc.run_check(None, hc.ImuCheckConfig(path, listen_s=0.3,
                                                      answer_timeout_s=0.5))
    finally:
        os.close(master)
        os.close(slave)
    assert report.problems() == [f'MTi-300 on {path}: absent: no answer to GoToConfig within '
                                 '0.5 s at 115200 baud']


def test_the_imu_filter_not_valid(tmp_path):
    emu = Mti300Emulator(str(tmp_path / 'tty'), state=ImuState(status_word=0x1))
    emu.start()
    try:
        report = hc.run_check(None, hc.ImuCheckConfig(emu.link_path, listen_s=0.5))
    finally:
        emu.stop()
    assert report.problems() == [f'MTi-300 on {emu.link_path}: orientation filter not valid '
                                 '(status word 0x00000001, bit 1 clear in 100 % of packets)']


def test_settings_errors_exit_2(capsys):
    assert main(['--ros-args', '-p', 'buses.channels:=[a, b]', '-p', 'buses.legs:=["1,2"]',
                 '-p', 'check_imu:=false']) == 2
    assert 'buses.legs has 1 entries for 2 buses.channels' in capsys.readouterr().err
    assert main(['--ros-args', '-p', 'buses.channels:=[a, b]',
                 '-p', 'buses.legs:=["1,2,3", "3,4,5,6"]', '-p', 'check_imu:=false']) == 2
    assert 'a leg is on two buses' in capsys.readouterr().err


def test_ros_args_split():
    plain, files, overrides = split_ros_args(
        ['--verbose', '--ros-args', '--params-file', 'a.yaml', '-p', 'port:=/dev/x', '-r',
         '__ns:=/y', '--params-file', 'b.yaml', '--', 'tail'])
    assert plain == ['--verbose', 'tail'] and files == ['a.yaml', 'b.yaml']
    assert overrides == [('port', '/dev/x')]


# What iproute2 prints for a SocketCAN interface (format of ip -details -statistics).
IP_LINK_UP = """3: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 qdisc pfifo_fast state UP qlen 10
    link/can  promiscuity 0 minmtu 0 maxmtu 0
    can <ONE-SHOT> state ERROR-ACTIVE (berr-counter tx 0 rx 3) restart-ms 100
          bitrate 1000000 sample-point 0.750
          tq 12 prop-seg 29 phase-seg1 30 phase-seg2 20 sjw 1
    RX: bytes  packets  errors  dropped overrun mcast
    128        16       0       0       0       0
"""
IP_LINK_PASSIVE_500K = """4: can1: <NOARP,ECHO> mtu 16 qdisc noop state DOWN mode DEFAULT qlen 10
    link/can  promiscuity 0
    can state ERROR-PASSIVE (berr-counter tx 128 rx 0) restart-ms 0
          bitrate 500000 sample-point 0.875
"""


def test_the_socketcan_link_as_the_kernel_reports_it():
    up = hc.parse_ip_link(IP_LINK_UP)
    assert up == hc.LinkInfo(True, 'error-active', 1_000_000, 0, 3)
    bad = hc.parse_ip_link(IP_LINK_PASSIVE_500K)
    assert bad == hc.LinkInfo(False, 'error-passive', 500_000, 128, 0)
    result = hc.BusResult(hc.BusSettings('socketcan', 'can1', 1_000_000, (4, 5, 6)))
    hc.judge_link(result, bad)
    assert result.problems == [
        'interface down (sudo ip link set can1 type can bitrate 1000000; sudo ip link set can1 '
        'up)',
        'controller error-passive (error counters tx 128 rx 0)',
        'bit rate 500000 bit/s, the configuration says 1000000']
    fine = hc.BusResult(hc.BusSettings('socketcan', 'can0', 1_000_000, (1, 2, 3)))
    hc.judge_link(fine, up)
    assert fine.problems == [] and fine.state == 'error-active'


def test_a_socketcan_bus_is_judged_by_its_link(can_emulator):
    """The check asks the kernel about socketcan buses (here: slcan frames, a fake link)."""
    _, channel = can_emulator
    config = hc.CanCheckConfig((hc.BusSettings('socketcan', channel, 1_000_000, LEGS),),
                               listen_s=0.3, cycle_rate_hz=CYCLE_HZ,
                               sdo_timeout_s=SDO_TIMEOUT_S)
    asked = []

    def slcan_for_socketcan(settings):
        return hc.open_bus(hc.BusSettings('slcan', settings.channel, settings.bitrate,
                                          settings.legs))

    def link(name):
        asked.append(name)
        return hc.parse_ip_link(IP_LINK_PASSIVE_500K)

    buses, drives, _ = hc.check_can(config, bus_factory=slcan_for_socketcan, link_reader=link)
    assert asked == [channel]
    assert buses[0].state == 'error-passive'
    assert 'bit rate 500000 bit/s, the configuration says 1000000' in buses[0].problems
    assert all(d.heard for d in drives)
    table = hc.HardwareReport(buses, drives, [], None, imu_expected=False).table()
    assert 'tx 128 rx 0' in table and '500000' in table
