r"""
The buffered slcan bus over a real pty: frames at 250 Hz, corrupt input, a closing port.

The test holds the adapter's end of the pty (raw bytes, so that it can send what a broken
link delivers: bad hex, cut lines, garbage); :class:`SlcanBus` opens the other end as it
opens a USB adapter's ``/dev/ttyACM0``.
"""
import math
import os
import random
import re
import select
import threading
import time
import tty

import can
import pytest
from can_fixtures import no_leaked_buses  # noqa: F401 - fixture

from bitnaza_drivers.legs.force_sensor import default_dbc_path, ForceSensorBank
from bitnaza_drivers.legs.leg_can_bus import BusLink, LegCanMaster, MasterConfig
from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig
from bitnaza_drivers.legs.slcan_bus import MAX_LINE, SlcanBus
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus
from bitnaza_msgs_py.contract import LEG_NUMBERS
from bitnaza_msgs_py.messages import Level, LEVELS
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.testing import wait_for

SETUP = b'\r\r\rC\rS8\rO\r'
LINE = re.compile(rb'(t[0-9A-F]{3}[0-8](?:[0-9A-F]{2})*|T[0-9A-F]{8}[0-8](?:[0-9A-F]{2})*|z|)')


class Adapter:
    """The adapter's end of a pty: raw bytes in and out."""

    def __init__(self) -> None:
        self.fd, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.name = os.ttyname(self._slave)
        os.set_blocking(self.fd, False)

    def write(self, data: bytes, timeout_s: float = 5.0) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + timeout_s
        while view:
            assert time.monotonic() < deadline, 'nobody reads the pty'
            select.select([], [self.fd], [], 0.1)
            try:
                view = view[os.write(self.fd, view):]
            except BlockingIOError:
                pass

    def read(self, count: int, timeout_s: float = 2.0) -> bytes:
        got = b''
        deadline = time.monotonic() + timeout_s
        while len(got) < count and time.monotonic() < deadline:
            if select.select([self.fd], [], [], 0.05)[0]:
                got += os.read(self.fd, 65536)
        return got

    def drain(self, timeout_s: float = 0.2) -> bytes:
        got = b''
        while select.select([self.fd], [], [], timeout_s)[0]:
            got += os.read(self.fd, 65536)
        return got

    def close(self) -> None:
        for fd in (self.fd, self._slave):
            if fd >= 0:
                os.close(fd)
        self.fd = self._slave = -1


@pytest.fixture
def adapter():
    """A pty whose adapter end the test holds."""
    end = Adapter()
    yield end
    end.close()


@pytest.fixture
def bus(adapter, no_leaked_buses):  # noqa: F811
    """An SlcanBus on the driver's end of the pty (1 Mbit/s)."""
    opened = SlcanBus(adapter.name, bitrate=1_000_000)
    assert adapter.read(len(SETUP)) == SETUP, 'clear, bit rate, open'
    yield opened
    opened.shutdown()


def frame_line(ident: int, data: bytes) -> bytes:
    """Return the slcan line of a standard frame."""
    return b't%03X%d%s\r' % (ident, len(data), data.hex().upper().encode())


def receive(bus: SlcanBus, count: int, timeout_s: float = 10.0):
    """Return up to ``count`` frames received within ``timeout_s``."""
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < count and time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None:
            out.append(msg)
    return out


def frames(msgs):
    """Return (id, data) of received frames."""
    return [(m.arbitration_id, bytes(m.data)) for m in msgs]


def test_frames_at_250_hz_times_12_parse_right(adapter, bus):
    cycles = 500                     # 2 s at 250 Hz, 12 frames (6 drives + 6 sensors) each
    sent = [(0x181 + (k % 6) + 0x10 * (k // 6), bytes([c & 0xFF, c >> 8, k, 0x5A, 0xA5, 7]))
            for c in range(cycles) for k in range(12)]

    def feed() -> None:
        start = time.monotonic()
        for c in range(cycles):
            # Each frame followed by the acknowledgement of one of the driver's sends.
            chunk = b''.join(frame_line(i, d) + b'z\r' for i, d in sent[12 * c:12 * c + 12])
            adapter.write(chunk)
            time.sleep(max(0.0, start + 0.004 * (c + 1) - time.monotonic()))

    feeder = threading.Thread(target=feed, daemon=True)
    cpu0 = time.thread_time()
    feeder.start()
    got = receive(bus, len(sent), 30.0)
    cpu = time.thread_time() - cpu0
    feeder.join(5.0)
    assert frames(got) == sent
    assert all(not m.is_extended_id and not m.is_remote_frame and m.dlc == 6 for m in got)
    assert bus.stats.frames_received == len(sent) and bus.stats.acks == len(sent)
    assert bus.stats.lines_dropped == 0 and bus.stats.bytes_dropped == 0
    print(f'receiver CPU {1e6 * cpu / len(sent):.1f} us per frame')


def test_extended_and_remote_frames_keep_their_flags(adapter, bus):
    adapter.write(b'T123456782BEEF\rr1910\rR000007FF8\rt7FF0\r')
    got = receive(bus, 4)
    assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data))
            for m in got] == [(0x12345678, True, False, 2, b'\xbe\xef'),
                              (0x191, False, True, 0, b''),
                              (0x7FF, True, True, 8, b''),
                              (0x7FF, False, False, 0, b'')]


@pytest.mark.parametrize('bad', [
    b't19G2ABCD',            # not hex in the id
    b't1922ABCG',            # not hex in the data
    b't1923ABCD',            # DLC 3, two bytes
    b't1921ABCD',            # DLC 1, two bytes
    b't1929' + b'00' * 9,    # DLC 9
    b't8001FF',              # 11-bit id above 0x7FF
    b'T2000000010',          # 29-bit id above 0x1FFFFFFF
    b't19',                  # too short
    b'r1910AB',              # remote frame with data
    b'q12345',               # no slcan reply
    b't191 2ABCD',           # a space
])
def test_corrupt_line_dropped_counted_next_frames_parse(adapter, bus, bad):
    adapter.write(frame_line(0x191, b'\x01') + bad + b'\r' + frame_line(0x192, b'\x02\x03')
                  + b'z\r' + frame_line(0x193, b''))
    assert frames(receive(bus, 3)) == [(0x191, b'\x01'), (0x192, b'\x02\x03'), (0x193, b'')]
    assert bus.stats.lines_dropped == 1 and bus.stats.frames_received == 3
    assert bus.stats.acks == 1
    assert bus.stats.bytes_dropped == len(bad)
    assert repr(bad) == bus.stats.last_dropped


def test_cut_lines_dropped_counted_next_frames_parse(adapter, bus):
    whole = frame_line(0x191, bytes(range(8)))
    # Bytes lost in the middle of a line (its terminator with them): the rest runs into the
    # next frame, or into an acknowledgement.
    adapter.write(whole[:9] + frame_line(0x192, b'\x0A\x0B') + whole[:14] + b'z\r'
                  + whole[:3] + whole[8:] + frame_line(0x193, b'\x0C') + b'\r')
    assert frames(receive(bus, 2)) == [(0x192, b'\x0a\x0b'), (0x193, b'\x0c')]
    assert bus.stats.lines_dropped == 3
    assert bus.stats.bytes_dropped == 9 + 14 + 3 + len(whole) - 9
    assert bus.stats.acks == 1 and bus.stats.ok_replies >= 1


def test_a_line_across_two_reads_parses(adapter, bus):
    line = frame_line(0x191, b'\x11\x22\x33')
    adapter.write(line[:7])
    assert bus.recv(0.1) is None
    adapter.write(line[7:])
    assert frames(receive(bus, 1)) == [(0x191, b'\x11\x22\x33')]
    assert bus.stats.lines_dropped == 0


def test_garbage_bytes_dropped_counted_next_frames_parse(adapter, bus):
    rng = random.Random(7)
    sent = []
    for i in range(200):
        garbage = bytes(rng.choice(b'\x00\x01\x7f\x80\xfe\xff!#%&GHKLMNPQUVWXYgkmnpqsuvwxy ')
                        for _ in range(rng.randint(1, 40)))
        frame = (0x181 + i % 6, bytes([i, 0xEE]))
        sent.append(frame)
        end = b'\r' if i % 2 else b''        # garbage ended by a line end, or run into a frame
        adapter.write(garbage + end + frame_line(*frame))
    assert frames(receive(bus, len(sent))) == sent
    assert bus.stats.lines_dropped == 200 and bus.stats.frames_received == len(sent)
    # The same with every byte value (a binary burst): the frames after the burst parse.
    burst = bytes(rng.randrange(256) for _ in range(3000))
    adapter.write(burst + b'\r' + frame_line(0x191, b'\x42') + frame_line(0x192, b'\x43'))
    assert frames(receive(bus, 2, 5.0))[-2:] == [(0x191, b'\x42'), (0x192, b'\x43')]
    assert bus.stats.lines_dropped > 200


def test_endless_line_is_bounded_and_dropped(adapter, bus):
    for _ in range(16):                                   # no line end at all
        adapter.write(b'0123456789ABCDEF' * 64)
        assert bus.recv(0.02) is None
    adapter.write(b'\r' + frame_line(0x191, b'\x01'))
    assert frames(receive(bus, 1)) == [(0x191, b'\x01')]
    assert bus.stats.bytes_dropped == 16 * 1024
    assert bus.stats.lines_dropped >= 16 * 1024 // 4096     # at most one read's worth kept


def test_error_reply_counted(adapter, bus):
    adapter.write(b'\x07' + frame_line(0x191, b'\x01') + b'\x07\r')
    assert frames(receive(bus, 1)) == [(0x191, b'\x01')]
    assert bus.stats.error_replies == 2 and bus.stats.lines_dropped == 0


def test_send_writes_lines(adapter, bus):
    bus.send(can.Message(arbitration_id=0x201, data=b'\x0f\x00\x10\x27', is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x80, data=b'', is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x1ABCDEF0, data=b'\x01', is_extended_id=True))
    bus.send(can.Message(arbitration_id=0x701, dlc=1, is_remote_frame=True,
                         is_extended_id=False))
    expected = b't20140F001027\rt0800\rT1ABCDEF0101\rr7011\r'
    assert adapter.read(len(expected)) == expected
    assert bus.stats.frames_sent == 4


def test_full_port_never_cuts_a_line(adapter, bus):
    # Nobody reads the adapter's end: the pty fills, a write is taken in part.
    sent = []
    for i in range(20000):
        msg = can.Message(arbitration_id=0x201 + i % 6, data=bytes([i & 0xFF, i >> 8, 1]),
                          is_extended_id=False)
        try:
            bus.send(msg, timeout=0.0)
        except can.CanOperationError:
            break
        sent.append(SlcanBus.encode(msg))
    else:
        pytest.fail('the pty never filled')
    assert bus.stats.partial_writes == 1, 'the last line was taken in part'
    got = adapter.drain()
    # The rest of a line taken in part goes out before the next one.
    bus.send(can.Message(arbitration_id=0x7E5, data=b'\x01', is_extended_id=False), 1.0)
    sent.append(b't7E5101\r')
    got += adapter.read(1, 1.0) + adapter.drain(0.1)
    assert got == b''.join(sent)


def test_port_closing_takes_the_link_down(adapter, bus):
    link = BusLink(bus, LEG_NUMBERS, 'slcan-test')
    try:
        config = MasterConfig()
        adapter.write(b'garbage\rt19G\r' + frame_line(0x191, b'\x01'))
        deadline = time.monotonic() + 5.0
        while not link.rx and time.monotonic() < deadline:
            time.sleep(0.01)
        assert frames(link.take(10)) == [(0x191, b'\x01')]
        assert link.check(time.monotonic(), config) is None and link.up, \
            'corrupt lines never take the bus down'
        adapter.close()                                   # the adapter unplugged
        event = None
        while event is None and time.monotonic() < deadline:
            time.sleep(0.01)
            event = link.check(time.monotonic(), config)
        assert event is not None and event.startswith('bus slcan-test down: receive failed')
        assert not link.up
    finally:
        link.close(shutdown=False)


def test_open_failure_starts_the_link_down(no_leaked_buses):  # noqa: F811
    with pytest.raises(can.CanInitializationError, match='/nonexistent/ttyACM9'):
        SlcanBus('/nonexistent/ttyACM9', bitrate=1_000_000)
    link = BusLink(None, LEG_NUMBERS, 'gone',
                   factory=lambda: SlcanBus('/nonexistent/ttyACM9', bitrate=1_000_000))
    assert not link.up and link.stats.last_error.startswith('open failed: slcan: cannot open')
    with pytest.raises(ValueError, match='bit rate 123'):
        SlcanBus('/nonexistent/ttyACM9', bitrate=123)


def test_against_the_emulators_adapter_end(no_leaked_buses):  # noqa: F811
    ebus = SlcanPtyBus()
    mbus = SlcanBus(ebus.slave_name, bitrate=1_000_000)
    try:
        mbus.send(can.Message(arbitration_id=0x201, data=b'\x0f\x00', is_extended_id=False))
        got = ebus.recv(2.0)
        assert (got.arbitration_id, bytes(got.data)) == (0x201, b'\x0f\x00')
        ebus.send(can.Message(arbitration_id=0x191, data=b'\x05', is_extended_id=False))
        assert frames(receive(mbus, 1)) == [(0x191, b'\x05')]
        assert mbus.stats.acks == 1 and mbus.stats.ok_replies >= 5
        assert mbus.stats.error_replies == 0 and mbus.stats.lines_dropped == 0
    finally:
        mbus.shutdown()
        ebus.shutdown()


def test_emulator_pty_short_write_keeps_the_rest(no_leaked_buses):  # noqa: F811
    # The adapter end writes into a pty nobody reads: a line is taken in part, its rest is
    # kept and written first; whole lines beyond the pending bound are dropped, never cut.
    ebus = SlcanPtyBus()
    try:
        sent = []
        for i in range(20000):
            msg = can.Message(arbitration_id=0x181 + i % 6, data=bytes([i & 0xFF, i >> 8, 3]),
                              is_extended_id=False)
            try:
                ebus.send(msg)
            except can.CanOperationError:
                break
            sent.append(SlcanBus.encode(msg))
        else:
            pytest.fail('the pty never filled')
        assert ebus.pending_bytes > 0 and ebus.lines_dropped == 1
        fd = os.open(ebus.slave_name, os.O_RDWR | os.O_NOCTTY)
        got = b''
        try:
            deadline = time.monotonic() + 10.0
            while len(got) < sum(map(len, sent)) and time.monotonic() < deadline:
                ebus.recv(0.01)                 # the emulator's loop writes the rest
                while select.select([fd], [], [], 0.0)[0]:
                    got += os.read(fd, 65536)
        finally:
            os.close(fd)
        assert got == b''.join(sent) and ebus.pending_bytes == 0
        assert all(LINE.fullmatch(line) for line in got.split(b'\r'))
    finally:
        ebus.shutdown()


def test_max_line_is_above_the_longest_frame():
    longest = SlcanBus.encode(can.Message(arbitration_id=0x1FFFFFFF, data=bytes(8),
                                          is_extended_id=True))
    assert len(longest) - 1 == 26 < MAX_LINE


def test_corrupt_input_never_stops_the_legs(no_leaked_buses):  # noqa: F811
    # The master over the slcan bus against the emulator, at 250 Hz, moving: corrupt lines,
    # cut lines and garbage between the emulator's frames are dropped and counted, the bus
    # stays up, every force stays valid and nothing stops the legs.
    ebus = SlcanPtyBus()
    emu = LegCanEmulator(ebus, consumer='off')
    for leg in LEG_NUMBERS:
        emu.set_force(leg, 500.0 + leg)
    emu.start()
    link = BusLink(None, LEG_NUMBERS, 'slcan0',
                   factory=lambda: SlcanBus(ebus.slave_name, bitrate=1_000_000))
    # Generous timeouts: the emulator's thread shares two busy cores with other suites, and
    # what is tested is the link, not the stale-data rules.
    master = LegCanMaster([link], ForceSensorBank(default_dbc_path(), timeout_s=1.0),
                          LegSafetySupervisor(SafetyConfig(
                              command_timeout_s=1.0, force_timeout_s=1.0,
                              quick_stop_delay_s=0.0)), owns_buses=True)
    faults = [b't1918000102', b'\x00\xff#!GH%\r', b't19G6000000000000\r', b'\x80\x81\x82',
              b't1929' + b'00' * 9 + b'\r']
    try:
        master.start(time.monotonic())

        def run(seconds, velocity=None, until=None, inject=False):
            end, n, result = time.monotonic() + seconds, 0, None
            last.clear()
            while time.monotonic() < end:
                now = time.monotonic()
                if velocity is not None:
                    for leg in LEG_NUMBERS:
                        master.command(leg, velocity, now)
                if inject and n % 5 == 0:
                    ebus.write_raw(faults[(n // 5) % len(faults)])
                    injected.append(n)
                result = master.cycle(now)
                last[:] = [result]
                n += 1
                if until is not None and until(result):
                    return result
                assert not inject or not result.decision.quick_stop, \
                    f'cycle {n}: {result.force_reasons}\n{state()}'
                time.sleep(0.004)
            return result if until is None else None

        injected, last = [], []

        def state():
            return '\n'.join(map(str, (
                last[-1].decision.reasons if last else None, link.stats,
                getattr(link.bus, 'stats', None),
                f'emulator pty: dropped {ebus.lines_dropped}, pending {ebus.pending_bytes}',
                [(leg, emu.drive_state(leg).value, d.machine.state.value, d.machine.error)
                 for leg, d in master.drives.items()])))
        assert run(10.0, until=lambda r: all(math.isfinite(f) for f in r.forces_n) and all(
            d.configured for d in master.drives.values())) is not None
        ok, message = master.enable(True, time.monotonic())
        assert ok, message
        assert run(5.0, 0.02, until=lambda r: r.targets_counts == (20000,) * 6) is not None, \
            state()
        start = [emu.rod_extension_m(leg) for leg in LEG_NUMBERS]
        result = run(3.0, 0.02, inject=True)
        assert len(injected) > 50
        assert result.forces_n == pytest.approx([500.0 + leg for leg in LEG_NUMBERS], abs=0.5)
        assert result.targets_counts == (20000,) * 6 and not result.decision.quick_stop
        assert all(emu.rod_extension_m(leg) > s + 0.01 for leg, s in zip(LEG_NUMBERS, start))
        assert link.up and link.stats.reopens == 0
        assert link.bus.stats.lines_dropped == len(injected), link.bus.stats
    finally:
        master.close()
        emu.stop()
        ebus.shutdown()


def test_driver_node_reports_the_drops_on_diagnostics(ros_context, no_leaked_buses):  # noqa
    ebus = SlcanPtyBus()
    emu = LegCanEmulator(ebus, consumer='off')
    emu.start()
    bus = SlcanBus(ebus.slave_name, bitrate=1_000_000)
    node = LegCanDriverNode(bus, context=ros_context)
    executor = make_executor('single', context=ros_context)
    executor.add_node(node)

    def bus_status():
        status = next((s for s in node.diagnostics()
                       if s.name.startswith('leg_can_driver: bus')), None)
        return status, {} if status is None else {kv.key: kv.value for kv in status.values}

    try:
        # autostart (the default) configures and activates on the first spins.
        assert wait_for(executor, lambda: int(bus_status()[1].get('frames_received', 0)) > 100,
                        10.0)
        for fault in (b't19G\r', b'\x00\xff\r', b't1918000102'):
            ebus.write_raw(fault)
        assert wait_for(executor, lambda: bus_status()[1]['slcan_lines_dropped'] == '3',
                        5.0), bus_status()[1]
        status, values = bus_status()
        assert status.level == LEVELS[Level.OK] and values['state'] == 'up'
        assert values['reopens'] == '0' and values['slcan_bytes_dropped'] == str(4 + 2 + 11)
        assert values['slcan_last_dropped'] == repr(b't1918000102')
    finally:
        executor.shutdown()
        node.destroy_node()
        emu.stop()
        bus.shutdown()
        ebus.shutdown()
