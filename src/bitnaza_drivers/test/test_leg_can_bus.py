"""The ROS-free master cycle against the emulator: virtual bus, two buses, slcan over a pty."""
import math
import time

import can
import pytest
from can_fixtures import no_leaked_buses, unique_channel  # noqa: F401 - fixture

from bitnaza_drivers import cia402
from bitnaza_drivers.can_emulator import default_dbc_path, LegCanEmulator, SlcanPtyBus
from bitnaza_drivers.force_sensor import ForceSensorBank
from bitnaza_drivers.leg_can_bus import BusLink, frame_bits, LegCanError, LegCanMaster
from bitnaza_drivers.leg_safety import LegSafetySupervisor, SafetyConfig

LEGS = range(1, 7)
SAFETY = SafetyConfig(command_timeout_s=0.2, force_timeout_s=0.1, quick_stop_delay_s=0.0)


class Rig:
    """A master and emulators, cycled in the test's thread at about 250 Hz."""

    def __init__(self, groups, slcan=False):
        self.buses, self.emulators, links = [], [], []
        for legs in groups:
            if slcan:
                ebus = SlcanPtyBus()
                mbus = can.Bus(interface='slcan', channel=ebus.slave_name, sleep_after_open=0)
            else:
                channel = unique_channel()
                ebus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
                mbus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
            self.buses += [ebus, mbus]
            emu = LegCanEmulator(ebus, legs=legs)
            for leg in legs:
                emu.set_force(leg, 100.0 * leg)
            self.emulators.append(emu.start())
            links.append(BusLink(mbus, legs, f'bus{len(links)}'))
        self.master = LegCanMaster(links, ForceSensorBank(default_dbc_path()),
                                   LegSafetySupervisor(SAFETY))
        self.master.start(time.monotonic())
        self.result = None

    def ready(self, result=None):
        """Return True once every force is valid and every drive's guards are configured."""
        result = result or self.result
        return result is not None and all(math.isfinite(f) for f in result.forces_n) and all(
            d.configured for d in self.master.drives.values())

    def emu(self, leg):
        return next(e for e in self.emulators if leg in e.legs)

    def run(self, seconds, velocity=None, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.monotonic()
            if velocity is not None:
                for leg in LEGS:
                    self.master.command(leg, velocity, now)
            self.result = self.master.cycle(now)
            if until is not None and until(self.result):
                return True
            time.sleep(0.004)
        return until is None

    def close(self):
        self.master.close()
        for emu in self.emulators:
            emu.stop()
        for bus in reversed(self.buses):     # the slcan end before its pty
            bus.shutdown()


@pytest.fixture(params=[[LEGS], [(1, 2, 3), (4, 5, 6)]], ids=['one_bus', 'two_buses'])
def rig(request, no_leaked_buses):  # noqa: F811
    r = Rig(request.param)
    yield r
    r.close()


def test_enable_track_and_stop_on_fault(rig):
    assert rig.run(3.0, until=rig.ready)
    assert rig.result.forces_n == pytest.approx([100.0 * leg for leg in LEGS], abs=0.5)
    assert rig.result.extension_m == pytest.approx([0.08] * 6)
    ok, message = rig.master.enable(True, time.monotonic())
    assert ok, message
    start = rig.result.extension_m
    assert rig.run(3.0, 0.02, until=lambda r: all(
        x > s + 0.005 for x, s in zip(r.extension_m, start)))
    assert all(v == pytest.approx(0.02, abs=0.005) for v in rig.result.velocity_m_per_s)
    assert rig.result.targets_counts == (20000,) * 6
    assert all(rig.emu(leg).drive_state(leg) == cia402.State.OPERATION_ENABLED for leg in LEGS)
    rig.emu(5).inject_drive_fault(5, 0x2310)
    assert rig.run(2.0, 0.02, until=lambda r: r.decision.quick_stop)
    assert any('EMCY 0x2310' in reason for reason in rig.result.decision.reasons)
    rig.run(0.1, 0.02)
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS)
    ok, message = rig.master.enable(True, time.monotonic())
    assert not ok and 'fault' in message
    rig.emu(5).clear_drive_fault(5)
    rig.master.recover(time.monotonic())
    assert rig.run(2.0, until=lambda r: all(
        rig.emu(leg).drive_state(leg) == cia402.State.SWITCH_ON_DISABLED for leg in LEGS))
    ok, message = rig.master.enable(True, time.monotonic())
    assert ok, message
    assert rig.run(3.0, -0.02, until=lambda r: r.targets_counts == (-20000,) * 6)


def test_bus_load_counts_frames(rig):
    rig.run(0.5)
    total_bits = sum(link.stats.bits_sent + link.stats.bits_received
                     for link in rig.master.links)
    assert total_bits > 0
    assert frame_bits(8) == 135 and frame_bits(8, False) == 111 and frame_bits(0) == 55


def test_slcan_over_pty(no_leaked_buses):  # noqa: F811
    rig = Rig([LEGS], slcan=True)
    try:
        assert rig.run(5.0, until=rig.ready)
        ok, message = rig.master.enable(True, time.monotonic())
        assert ok, message
        start = rig.result.extension_m
        assert rig.run(5.0, 0.02, until=lambda r: all(
            x > s + 0.003 for x, s in zip(r.extension_m, start)))
        rig.emu(2).set_sensor_status(2, status_over_range=1)
        assert rig.run(2.0, 0.02, until=lambda r: r.decision.quick_stop)
        assert 'leg_2: force invalid' in rig.result.decision.reasons
        rig.run(0.2, 0.02)
        assert all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS)
        # The samples stay fresh: no backlog behind the slcan acknowledgements.
        assert rig.master.links[0].rx.__len__() < 50
    finally:
        rig.close()


def test_bad_bus_layout(no_leaked_buses):  # noqa: F811
    bus = can.Bus(interface='virtual', channel=unique_channel(), receive_own_messages=False)
    link = BusLink(bus, (1, 2, 3), 'a')
    try:
        with pytest.raises(LegCanError, match='no bus'):
            LegCanMaster([link], ForceSensorBank(default_dbc_path()), LegSafetySupervisor())
    finally:
        link.close(shutdown=True)


def test_a_bus_that_cannot_open_starts_down_and_reopens_with_backoff(no_leaked_buses):  # noqa
    from bitnaza_drivers.leg_can_bus import MasterConfig
    channel = unique_channel()
    attempts = []

    def factory():
        attempts.append(time.monotonic())
        if len(attempts) < 3:
            raise OSError(97, 'Address family not supported by protocol')
        return can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    link = BusLink(None, (1, 2, 3), 'can0', factory=factory)     # no exception at start-up
    try:
        assert not link.up and link.bus is None
        assert 'open failed' in link.stats.last_error
        config = MasterConfig(reopen_backoff_s=(0.05, 0.2))
        assert not link.send(0x080, b'', 0.01)                    # down: nothing is sent
        now = time.monotonic()
        assert link.check(now, config) is None                    # second attempt fails
        assert len(attempts) == 2 and not link.up
        assert link.check(now + 0.01, config) is None             # inside the back-off
        assert len(attempts) == 2
        event = link.check(now + 0.06, config)                     # back-off over: opens
        assert event == 'bus can0 reopened' and link.up and len(attempts) == 3
        assert link.send(0x080, b'', 0.01)
    finally:
        link.close(shutdown=True)
