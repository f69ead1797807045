"""The MTi-300 emulator answers like the device, over a real pty opened with pyserial."""
import os
import signal
import subprocess
import sys
import time

import pytest
import serial

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.imu import xbus_framing as framing
from bitnaza_drivers.imu import xbus_handshake as handshake
from bitnaza_drivers.mock.mti300_emulator import ImuState, Mti300Emulator
from bitnaza_msgs_py.geometry import quaternion_to_rpy


class Link:
    """The host side: pyserial on the emulator's symlink plus an Xbus parser."""

    def __init__(self, path):
        self.port = serial.Serial(path, 115200, timeout=0.05)
        self.parser = framing.XbusParser()
        self.queue = []

    def read_until(self, mid, timeout_s=3.0):
        deadline = time.monotonic() + timeout_s
        seen = []
        while time.monotonic() < deadline:
            if not self.queue:
                self.queue += self.parser.feed(self.port.read(256))
            while self.queue:
                msg = self.queue.pop(0)
                seen.append(msg)
                if msg.mid == mid:
                    return msg, seen
        raise AssertionError(f'no 0x{mid:02X} in {[hex(m.mid) for m in seen]}')

    def request(self, mid, payload=b'', reply=None):
        self.port.write(framing.encode_frame(mid, payload))
        return self.read_until(mid + 1 if reply is None else reply)[0]


@pytest.fixture
def emulator():
    emu = Mti300Emulator(state=ImuState(roll_rad=0.2, pitch_rad=0.1, yaw_rad=-1.0))
    emu.start()
    yield emu
    emu.stop()


def test_streams_at_power_up_then_answers_configuration(emulator):
    link = Link(emulator.link_path)
    msg, _ = link.read_until(framing.MID_MTDATA2)
    packet = mtdata2.decode_mtdata2(msg.payload)
    rpy = quaternion_to_rpy(*packet.orientation_enu())
    assert rpy == pytest.approx((0.2, 0.1, -1.0), abs=1e-5)
    assert packet.orientation_valid and packet.sample_time_fine is not None
    assert link.request(framing.MID_GOTO_CONFIG).payload == b''
    assert not emulator.measuring
    did = handshake.decode_device_id(link.request(framing.MID_REQ_DID).payload)
    assert did >> 16 == 0x0370
    assert link.request(framing.MID_REQ_FW_REV).payload == bytes((1, 8, 2))
    config = mtdata2.driver_output_configuration(40, mtdata2.FLOAT64, mtdata2.FRAME_NED)
    echo = link.request(framing.MID_SET_OUTPUT_CONFIGURATION,
                        mtdata2.encode_output_configuration(config))
    assert mtdata2.decode_output_configuration(echo.payload) == config
    error = link.request(0x77, reply=framing.MID_ERROR)
    assert error.payload == b'\x04'
    bad = link.request(framing.MID_SET_OUTPUT_CONFIGURATION,
                       mtdata2.encode_output_configuration([(0x2010, 30)]),
                       reply=framing.MID_ERROR)
    assert bad.payload == b'\x35'
    link.request(framing.MID_GOTO_MEASUREMENT)
    msgs = [link.read_until(framing.MID_MTDATA2)[0] for _ in range(6)]
    packets = [mtdata2.decode_mtdata2(m.payload) for m in msgs]
    assert packets[-1].orientation_frame == mtdata2.FRAME_NED
    assert quaternion_to_rpy(*packets[-1].orientation_enu()) == pytest.approx(
        (0.2, 0.1, -1.0), abs=1e-9)
    ticks = [p.sample_time_fine for p in packets]
    assert all(200 <= b - a <= 300 for a, b in zip(ticks, ticks[1:]))   # 40 Hz = 250 ticks
    counters = [p.packet_counter for p in packets]
    assert all(b - a == 1 for a, b in zip(counters, counters[1:]))
    link.port.close()


def test_config_messages_refused_while_measuring(emulator):
    link = Link(emulator.link_path)
    error = link.request(framing.MID_REQ_FW_REV, reply=framing.MID_ERROR)
    assert error.payload == b'\x04'
    link.port.close()


def test_unplug_replug_keeps_the_symlink_path(emulator):
    link = Link(emulator.link_path)
    link.read_until(framing.MID_MTDATA2)
    old_target = os.readlink(emulator.link_path)
    emulator.unplug()
    assert not os.path.lexists(emulator.link_path)
    with pytest.raises(serial.SerialException):
        for _ in range(50):
            link.port.read(100)
    link.port.close()
    emulator.replug()
    assert os.path.islink(emulator.link_path)
    link = Link(emulator.link_path)
    msg, seen = link.read_until(framing.MID_MTDATA2)
    assert os.readlink(emulator.link_path) != old_target or seen
    link.port.close()


def test_faults_reach_the_wire(emulator):
    link = Link(emulator.link_path)
    link.read_until(framing.MID_MTDATA2)
    emulator.corrupt_checksums(2)
    emulator.skip_packets(5)
    emulator.inject_garbage(50)
    counters = [mtdata2.decode_mtdata2(link.read_until(framing.MID_MTDATA2)[0].payload)
                .packet_counter for _ in range(8)]
    assert link.parser.checksum_failures >= 2
    assert link.parser.resyncs >= 50
    assert any((b - a) & 0xFFFF > 1 for a, b in zip(counters, counters[1:]))
    link.port.close()


def test_source_callable_and_tuple_form():
    calls = []

    def source():
        calls.append(1)
        return (0.0, 0.3, 0.0, (0.0, 0.0, 0.1), (0.0, 0.0, 9.81), 0x3)
    with Mti300Emulator(source=source) as emu:
        link = Link(emu.link_path)
        packet = mtdata2.decode_mtdata2(link.read_until(framing.MID_MTDATA2)[0].payload)
        assert quaternion_to_rpy(*packet.orientation_enu())[1] == pytest.approx(0.3, abs=1e-6)
        assert packet.rate_of_turn_rad_per_s == pytest.approx((0.0, 0.0, 0.1))
        link.port.close()
    assert calls


def test_standalone_process_prints_the_path(tmp_path):
    link = str(tmp_path / 'mti')
    proc = subprocess.Popen([sys.executable, '-m', 'bitnaza_drivers.mock.mti300_emulator',
                             '--link', link, '--roll-deg', '10', '--precision', 'fp1632'],
                            stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    try:
        assert proc.stdout.readline().strip() == link
        port = Link(link)
        packet = mtdata2.decode_mtdata2(port.read_until(framing.MID_MTDATA2)[0].payload)
        assert quaternion_to_rpy(*packet.orientation_enu())[0] == pytest.approx(
            0.17453, abs=1e-4)
        port.port.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGINT, signal.SIGHUP,
                                    signal.SIGQUIT], ids=lambda s: signal.Signals(s).name)
def test_standalone_process_ends_cleanly_on_signals(tmp_path, signum):
    link = str(tmp_path / 'mti')
    proc = subprocess.Popen([sys.executable, '-m', 'bitnaza_drivers.mock.mti300_emulator',
                             '--link', link], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    try:
        assert proc.stdout.readline().strip() == link
        assert os.path.islink(link)
        port = Link(link)
        port.read_until(framing.MID_MTDATA2)          # it streams: the pty is live
        proc.send_signal(signum)
        code = proc.wait(timeout=10)
        _, err = proc.communicate(timeout=5)
        port.port.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert code == 0, err
    assert 'Traceback' not in err, err
    assert not os.path.lexists(link), 'the pty symlink was left behind'


def test_own_temp_dir_is_removed_and_recreated_on_restart():
    emu = Mti300Emulator()
    folder = os.path.dirname(emu.link_path)
    emu.start()
    assert os.path.islink(emu.link_path)
    emu.stop()
    assert not os.path.exists(folder)
    emu.start()
    try:
        assert os.path.islink(emu.link_path)
    finally:
        emu.stop()
    assert not os.path.exists(folder)
