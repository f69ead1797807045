"""The ROS-free master cycle against the emulator: virtual bus, two buses, slcan over a pty."""
import dataclasses
import math
import threading
import time

import can
import pytest
from can_fixtures import no_leaked_buses, unique_channel  # noqa: F401 - fixture

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.force_sensor import default_dbc_path, ForceSensorBank
from bitnaza_drivers.legs.leg_can_bus import (BusLink, DriveInfo, frame_bits, GuardState,
                                              LegCanError, LegCanMaster, LinkState)
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor, SafetyConfig
from bitnaza_drivers.legs.slcan_bus import SlcanBus
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus
from bitnaza_msgs_py.contract import LEG_NUMBERS as LEGS

# Generous timeouts: the rig shares two cores with other suites; each rule has its own test.
SAFETY = SafetyConfig(command_timeout_s=1.0, force_timeout_s=1.0, quick_stop_delay_s=0.0)


class Rig:
    """A master and emulators, cycled in the test's thread at about 250 Hz."""

    def __init__(self, groups, slcan=False, config=None, emulator_kwargs=None):
        self.buses, self.emulators, links, self.channels = [], [], [], []
        for legs in groups:
            if slcan:
                ebus = SlcanPtyBus()
                mbus = SlcanBus(ebus.slave_name, bitrate=1_000_000)
            else:
                channel = unique_channel()
                ebus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
                mbus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
                self.channels.append(channel)
            self.buses += [ebus, mbus]
            # The rig cycles from the test's thread and pauses between steps: its drives
            # consume the master heartbeat only in the tests about that (consumer=...).
            emu = LegCanEmulator(ebus, legs=legs, **(emulator_kwargs or {'consumer': 'off'}))
            for leg in legs:
                emu.set_force(leg, 100.0 * leg)
            self.emulators.append(emu.start())
            links.append(BusLink(mbus, legs, f'bus{len(links)}'))
        self.master = LegCanMaster(links, ForceSensorBank(default_dbc_path()),
                                   LegSafetySupervisor(SAFETY), config)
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

    def enable_moving(self, velocity=0.02):
        """Wait until ready, enable, and wait until every drive follows ``velocity``."""
        assert self.run(5.0, until=self.ready)
        ok, message = self.master.enable(True, time.monotonic())
        assert ok, message
        counts = int(round(velocity * 1e6))
        assert self.run(3.0, velocity, until=lambda r: r.targets_counts == (counts,) * 6 and all(
            self.emu(leg).last_rpdo(leg)[1] == counts for leg in LEGS))

    def phased(self):
        """Wake an event from the reader threads (on_sensed) and settle the last SYNC."""
        woken = threading.Event()
        self.master.on_sensed = woken.set
        time.sleep(0.1)                  # the answers to the last SYNC are in
        self.master.sense(time.monotonic())
        woken.clear()
        return woken

    def sync_and_sense(self, woken, velocity=None, deadline_s=1.0):
        """Run one tick, then the sense phase when woken (or at ``deadline_s``)."""
        now = time.monotonic()
        if velocity is not None:
            for leg in LEGS:
                self.master.command(leg, velocity, now)
        woken.clear()
        self.result = self.master.cycle(now)
        woken.wait(deadline_s)
        return self.master.sense(time.monotonic())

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


@pytest.fixture(params=[[LEGS], [(1, 2, 3), (4, 5, 6)]], ids=['one_bus', 'two_buses'])
def guarded_rig(request, no_leaked_buses):  # noqa: F811
    """A rig whose drives consume the master heartbeat, as real drives once configured."""
    r = Rig(request.param, emulator_kwargs={'consumer': 'configured'})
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
    # The estimate from two TPDOs jitters with the machine's load: wait for a steady one.
    assert rig.run(3.0, 0.02, until=lambda r: all(
        v == pytest.approx(0.02, abs=0.005) for v in r.velocity_m_per_s)), \
        rig.result.velocity_m_per_s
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
        assert 'leg_2: force invalid (status_over_range)' in rig.result.decision.reasons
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
    from bitnaza_drivers.legs.leg_can_bus import MasterConfig
    channel = unique_channel()
    attempts = []

    def factory():
        attempts.append(time.monotonic())
        if len(attempts) < 3:
            raise OSError(97, 'Address family not supported by protocol')
        return can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
    link = BusLink(None, (1, 2, 3), 'can0', factory=factory)     # no exception at start-up
    try:
        assert not link.up and link.bus is None and link.state is LinkState.DOWN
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
        assert link.state is LinkState.UP
        assert link.send(0x080, b'', 0.01)
    finally:
        link.close(shutdown=True)


# -- the drives guard themselves -------------------------------------------------------------
def test_drives_configured_before_nmt_start(guarded_rig):
    rig = guarded_rig
    first = rig.master.cycle(time.monotonic())
    assert all(math.isnan(f) for f in first.forces_n)        # sensors still pre-operational
    assert rig.run(5.0, until=lambda r: all(math.isfinite(f) for f in r.forces_n))
    # Force samples flow only after NMT start, which follows the configuration.
    assert all(d.configured for d in rig.master.drives.values())
    for leg in LEGS:
        emu = rig.emu(leg)
        assert emu.od_value(leg, 0x1016, 1) == (0x7F << 16) | 300     # 3 x 100 ms
        assert emu.od_value(leg, 0x6007) == cia402.ABORT_QUICK_STOP
        assert emu.od_value(leg, 0x1017) == 100
        assert emu.drives[leg].consumer_time_s == 0.3


def test_extra_vendor_writes_and_consumer_time(no_leaked_buses):  # noqa: F811
    from bitnaza_drivers.legs.leg_can_bus import MasterConfig
    config = MasterConfig(heartbeat_consumer_time_s=0.2, master_node_id=0x70,
                          extra_sdo_writes=(cia402.parse_sdo_write('0x2010,0,2,20'),
                                            cia402.parse_sdo_write('0x2011,3,4,-1')))
    rig = Rig([LEGS], config=config)
    try:
        assert rig.run(5.0, until=rig.ready)
        emu = rig.emu(1)
        for leg in LEGS:
            assert emu.od_value(leg, 0x1016, 1) == (0x70 << 16) | 200
            assert emu.od_value(leg, 0x2010) == 20 and emu.od_value(leg, 0x2011, 3) == 0xFFFFFFFF
    finally:
        rig.close()


def test_a_drive_that_was_only_silent_is_configured_again_by_itself_and_stays_disabled(
        no_leaked_buses):  # noqa: F811
    from bitnaza_drivers.legs.leg_can_bus import MasterConfig
    rig = Rig([LEGS], config=MasterConfig(sdo_timeout_s=0.02, sdo_retries=1,
                                          sdo_silence_retry_s=0.5))
    drive = rig.emu(4).drives[4]
    drive.sdo_silent = True
    try:
        assert rig.run(5.0, until=lambda r: rig.master.drives[4].config.error is not None)
        assert 'no SDO answer' in rig.master.drives[4].config.error
        drive.sdo_silent = False                      # the stall is over; no recover called
        assert rig.run(5.0, until=lambda r: rig.master.drives[4].configured)
        assert rig.emu(4).od_value(4, 0x6007) == 3
        assert not rig.master.supervisor.enabled      # configured, still not enabled
        rig.run(0.2, 0.02)
        assert rig.emu(4).drive_state(4) != cia402.State.OPERATION_ENABLED
    finally:
        rig.close()


@pytest.mark.parametrize('fault', ['refused', 'silent', 'mismatch'])
def test_unconfigurable_drive_cannot_be_enabled(fault, no_leaked_buses):  # noqa: F811
    from bitnaza_drivers.legs.leg_can_bus import MasterConfig
    rig = Rig([LEGS], config=MasterConfig(sdo_timeout_s=0.02, sdo_retries=1))
    drive = rig.emu(4).drives[4]
    if fault == 'refused':
        rig.emu(4).refuse_sdo(4, 0x6007, 0)
    elif fault == 'silent':
        drive.sdo_silent = True
    else:
        drive.readback_offset = 1
    try:
        assert rig.run(5.0, until=lambda r: rig.master.drives[4].config.error is not None
                       and all(math.isfinite(f) for f in r.forces_n))
        assert all(rig.master.drives[leg].configured for leg in LEGS if leg != 4)
        assert [rig.master.drives[leg].guard_state for leg in LEGS] == \
            [GuardState.CONFIGURED] * 3 + [GuardState.FAILED] + [GuardState.CONFIGURED] * 2
        assert rig.master.drives[4].guard_detail.startswith('0x6007:0 (abort connection)')
        ok, message = rig.master.enable(True, time.monotonic())
        assert not ok
        expected = {'refused': 'leg_4: 0x6007:0 (abort connection): write refused (SDO abort '
                               '0x08000020',
                    'silent': 'leg_4: 0x6007:0 (abort connection): no SDO answer (write) '
                              'after 2 tries',
                    'mismatch': 'leg_4: 0x6007:0 (abort connection): read back 4 instead of 3'}
        assert message.startswith('enable refused: drive guards not configured ('), message
        assert expected[fault] in message, message
        rig.run(0.2, 0.02)
        assert all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS)
        assert rig.emu(4).drive_state(4) != cia402.State.OPERATION_ENABLED
        # Fixed and recovered: configured again, then it can be enabled.
        rig.emu(4).drives[4].sdo_refused.clear()
        drive.sdo_silent, drive.readback_offset = False, 0
        rig.master.recover(time.monotonic())
        assert rig.run(3.0, until=lambda r: rig.master.drives[4].configured)
        rig.run(0.1)
        ok, message = rig.master.enable(True, time.monotonic())
        assert ok, message
    finally:
        rig.close()


def test_reboot_reconfigures_the_drive(rig):
    rig.enable_moving()
    emu = rig.emu(3)
    emu.reboot(3)
    assert emu.od_value(3, 0x1016, 1) == 0
    assert rig.run(2.0, 0.02, until=lambda r: r.decision.quick_stop)
    assert any('leg_3: drive fault (drive rebooted)' in r for r in rig.result.decision.reasons)
    assert rig.run(3.0, 0.02, until=lambda r: rig.master.drives[3].configured
                   and emu.od_value(3, 0x1016, 1) == (0x7F << 16) | 300)
    assert emu.od_value(3, 0x6007) == cia402.ABORT_QUICK_STOP


def test_master_heartbeat_from_the_cycle_and_a_hung_master_stops_every_drive(guarded_rig):
    rig = guarded_rig
    rig.enable_moving()
    listener = can.Bus(interface='virtual', channel=rig.channels[0], receive_own_messages=False)
    try:
        t0 = time.monotonic()
        rig.run(0.5, 0.02)
        beats = []
        while (msg := listener.recv(0)) is not None:
            if msg.arbitration_id == 0x77F:
                beats.append(msg.timestamp)
        gaps = [b - a for a, b in zip(beats, beats[1:])]
        # 100 ms period, drift-free: the gap is the period plus at most a cycle (and a stall).
        assert len(beats) >= 4 and sorted(gaps)[len(gaps) // 2] < 0.11, gaps
    finally:
        listener.shutdown()
    # The master hangs (no cycle, no heartbeat): every drive stops by itself.
    hang_s = time.monotonic()
    deadline = hang_s + 2.0
    while time.monotonic() < deadline and any(
            rig.emu(leg).drive_state(leg) == cia402.State.OPERATION_ENABLED for leg in LEGS):
        time.sleep(0.002)
    stops = [rig.emu(leg).drives[leg].stop_s for leg in LEGS]
    assert all(s is not None for s in stops), stops
    hb = [rig.emu(leg).drives[leg].master_hb_s for leg in LEGS]
    # Consumer time (300 ms) after the last heartbeat, plus the emulator's check resolution;
    # the last heartbeat went out at most one period (100 ms) before the hang.
    assert all(s - h <= 0.3 + 0.004 + 0.01 for s, h in zip(stops, hb)), (stops, hb)
    assert max(stops) - hang_s <= 0.3 + 0.004 + 0.01, max(stops) - hang_s
    assert time.monotonic() - t0 > 0


def test_close_sends_zero_quick_stop_then_disable(rig):
    rig.enable_moving()
    t0 = time.monotonic()
    rig.master.close()
    assert time.monotonic() - t0 >= 0.1                            # the ramp had its time
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and not all(
            rig.emu(leg).drives[leg].disable_cw_s for leg in LEGS):
        time.sleep(0.01)
    for leg in LEGS:
        d = rig.emu(leg).drives[leg]
        assert d.quick_stop_cw_s is not None and d.disable_cw_s is not None, leg
        assert d.disable_cw_s > d.quick_stop_cw_s
        assert d.target_counts == 0 and d.state == cia402.State.SWITCH_ON_DISABLED


# -- CAN plausibility ---------------------------------------------------------------------
def test_extended_rtr_and_error_frames_never_reach_the_decoders(rig):
    rig.enable_moving()
    injector = can.Bus(interface='virtual', channel=rig.channels[0],
                       receive_own_messages=False)
    try:
        before = rig.result.extension_m
        for _ in range(5):
            # A 29-bit frame on TPDO1 of leg_1 with rod position 0, one on leg_2's boot-up id,
            # RTR frames on every sensor id, an error frame (not bus-off).
            injector.send(can.Message(arbitration_id=0x181, is_extended_id=True,
                                      data=cia402.tpdo1(1, 0x0637, 0, 0)[1]))
            injector.send(can.Message(arbitration_id=0x702, is_extended_id=True, data=b'\x00'))
            for leg in LEGS:
                injector.send(can.Message(arbitration_id=0x190 + leg, is_extended_id=False,
                                          is_remote_frame=True, dlc=6))
            injector.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)))
            rig.run(0.02, 0.02)
        assert rig.run(0.3, 0.02)
        stats = rig.master.links[0].stats
        assert (stats.extended_frames, stats.remote_frames, stats.error_frames) == (10, 30, 5)
        assert rig.result.decision.enabled and not rig.result.decision.stop_all, \
            rig.result.decision.reasons
        assert all(x >= b for x, b in zip(rig.result.extension_m, before))   # never 0
        assert rig.master.drives[2].nmt_state == cia402.HB_OPERATIONAL
    finally:
        injector.shutdown()


def test_sensor_outside_rated_range_stops_the_legs(rig):
    rig.enable_moving()
    rig.emu(2).set_force(2, 20000.0)
    assert rig.run(2.0, 0.02, until=lambda r: r.decision.quick_stop)
    assert any(r.startswith('leg_2: force invalid (out of rated range')
               for r in rig.result.decision.reasons), rig.result.decision.reasons
    assert math.isnan(rig.result.forces_n[1])
    assert rig.result.force_reasons[1].startswith('out of rated range (2000')
    rig.run(0.1, 0.02)
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS)


def test_guard_state_follows_the_configuration():
    writes = (cia402.SdoWrite(0x6007, 0, 2, 3, 'abort connection'),)
    assert DriveInfo(1, cia402.DriveStateMachine(1)).guard_state is GuardState.OFF
    drive = DriveInfo(1, cia402.DriveStateMachine(1),
                      config=cia402.SdoConfigurator(1, writes, timeout_s=0.01, retries=0))
    assert drive.guard_state is GuardState.NOT_CONFIGURED and not drive.configured
    drive.config.restart()
    assert drive.config.step(0.0) is not None
    assert drive.guard_state is GuardState.CONFIGURING
    assert drive.guard_detail == 'configuring 0x6007:0 (abort connection) (write)'
    drive.config.step(0.02)                                # unanswered, no retry left
    assert drive.guard_state is GuardState.FAILED and not drive.configured
    assert 'no SDO answer (write)' in drive.guard_detail


# -- the sense phase: the forces of this SYNC, commands into the next SYNC ----------------

def test_the_sense_phase_has_the_forces_answering_this_sync_once(rig):
    assert rig.run(5.0, until=rig.ready)
    woken = rig.phased()
    assert rig.master.sense(time.monotonic()) is None, 'one sense phase per SYNC'
    for leg in LEGS:
        rig.emu(leg).set_force(leg, 50.0 + leg)
    result = rig.master.cycle(time.monotonic())
    # The tick only had what arrived before its SYNC: the previous samples.
    assert result.forces_n == pytest.approx([100.0 * leg for leg in LEGS], abs=0.5)
    assert woken.wait(1.0), 'the last force frame of this SYNC must wake the sense phase'
    sensed = rig.master.sense(time.monotonic())
    assert sensed is not None and sensed.complete
    assert sensed.forces_n == pytest.approx([50.0 + leg for leg in LEGS], abs=0.5)
    assert all(reason == '' for reason in sensed.force_reasons)
    woken.clear()
    assert not woken.wait(0.05), 'woken twice for one SYNC'
    assert rig.master.sense(time.monotonic()) is None
    assert rig.master.sense_notify_errors == 0


def test_a_command_after_the_sense_phase_goes_out_in_the_next_sync(rig):
    rig.enable_moving(0.02)
    woken = rig.phased()
    sensed = rig.sync_and_sense(woken, 0.02)
    assert sensed is not None and sensed.complete
    assert rig.result.targets_counts == (20000,) * 6
    for leg in LEGS:
        rig.master.command(leg, 0.03, time.monotonic())
    time.sleep(0.02)
    # command() only stores (write_commands writes ahead): the drives apply the last RPDO.
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 20000 for leg in LEGS)
    rig.result = rig.master.cycle(time.monotonic())
    assert rig.result.targets_counts == (30000,) * 6
    end = time.monotonic() + 1.0
    while time.monotonic() < end and not all(
            rig.emu(leg).last_rpdo(leg)[1] == 30000 for leg in LEGS):
        time.sleep(0.002)
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 30000 for leg in LEGS), \
        'the command must be applied at the next SYNC'


def test_a_fault_between_the_phases_zeroes_the_next_rpdo(rig):
    rig.enable_moving(0.02)
    woken = rig.phased()
    assert rig.sync_and_sense(woken, 0.02).complete
    for leg in LEGS:
        rig.master.command(leg, 0.03, time.monotonic())
    rig.emu(4).inject_drive_fault(4, 0x2310)       # its EMCY arrives after the sense phase
    time.sleep(0.05)
    rig.result = rig.master.cycle(time.monotonic())
    assert rig.result.decision.stop_all
    assert any('EMCY 0x2310' in reason for reason in rig.result.decision.reasons)
    assert rig.result.targets_counts == (0,) * 6
    rig.run(0.1, 0.03)
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS if leg != 4)


def test_a_missing_force_frame_senses_at_the_deadline_and_the_staleness_rule_stops(rig):
    rig.master.supervisor.config = dataclasses.replace(SAFETY, force_timeout_s=0.1)
    rig.master.sensors.timeout_s = 0.1
    rig.enable_moving()
    woken = rig.phased()
    rig.emu(3).silence_sensor(3)
    deadline_s = rig.master.config.sense_deadline_fraction * 0.004
    sensed = []
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        start = time.monotonic()
        sensed.append(rig.sync_and_sense(woken, 0.02, deadline_s))
        if rig.result.decision.stop_all:
            break
        time.sleep(max(0.0, 0.004 - (time.monotonic() - start)))
    assert rig.result.decision.stop_all, 'a silent sensor must stop the legs'
    assert 'leg_3: force stale' in rig.result.decision.reasons or \
        'leg_3: force stale (sensor silent)' in rig.result.decision.reasons, \
        rig.result.decision.reasons
    # Every cycle still had its sense phase: at the deadline, never complete, leg_3's last
    # value until the timeout, then invalid; the other legs' forces every time.
    assert all(s is not None and not s.complete for s in sensed[1:])
    assert math.isnan(sensed[-1].forces_n[2]) and sensed[-1].force_reasons[2] == 'silent'
    assert all(math.isfinite(f) for s in sensed for i, f in enumerate(s.forces_n) if i != 2)
    assert len(sensed) >= 10        # 0.1 s of timeout at 250 Hz, whatever the load
    rig.run(0.1, 0.02)
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS)


# -- RPDOs written ahead of the tick (MasterConfig.early_rpdo) ----------------------------

def _rpdos_received(rig):
    return {leg: rig.emu(leg).drives[leg].rpdo_count for leg in LEGS}


def _wait(condition, timeout_s=1.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not condition():
        time.sleep(0.002)
    return condition()


def _settled_after_sense(rig, velocity=0.02):
    """Enable, move at ``velocity``; run a tick and its sense phase; let its RPDOs land."""
    rig.master.sensors.timeout_s = 1.0          # the tests pause between two ticks
    rig.enable_moving(velocity)
    woken = rig.phased()
    assert rig.sync_and_sense(woken, velocity).complete
    time.sleep(0.02)


def test_a_command_written_ahead_waits_for_the_sync_and_the_tick_keeps_it(rig):
    _settled_after_sense(rig)
    before = _rpdos_received(rig)
    for leg in LEGS:
        rig.master.command(leg, 0.03, time.monotonic())
    assert rig.master.write_commands(time.monotonic()) == 6
    assert _wait(lambda: _rpdos_received(rig) == {leg: n + 1 for leg, n in before.items()})
    # On the wire ahead of the tick, applied only at the SYNC (synchronous RPDO).
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 20000 for leg in LEGS)
    rig.result = rig.master.cycle(time.monotonic())
    assert rig.result.targets_counts == (30000,) * 6
    assert _wait(lambda: all(rig.emu(leg).last_rpdo(leg) == (0x0F, 30000) for leg in LEGS))
    # The tick's decision was the RPDO written ahead: not written again.
    assert _rpdos_received(rig) == {leg: n + 1 for leg, n in before.items()}
    assert (rig.master.rpdos_ahead, rig.master.rpdos_ahead_replaced) == (6, 0)
    # Without a new command the next tick writes every RPDO itself.
    rig.master.cycle(time.monotonic())
    assert _wait(lambda: _rpdos_received(rig) == {leg: n + 2 for leg, n in before.items()})


def test_the_tick_replaces_an_rpdo_written_ahead_when_a_rule_trips_before_the_sync(rig):
    _settled_after_sense(rig)
    for leg in LEGS:
        rig.master.command(leg, 0.03, time.monotonic())
    assert rig.master.write_commands(time.monotonic()) == 6
    rig.emu(4).inject_drive_fault(4, 0x2310)       # its EMCY arrives before the tick
    time.sleep(0.05)
    rig.result = rig.master.cycle(time.monotonic())
    assert rig.result.decision.stop_all and rig.result.targets_counts == (0,) * 6
    assert rig.master.rpdos_ahead_replaced == 6
    # What the drives applied at the SYNC is the tick's stop, never the command written ahead.
    assert _wait(lambda: all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS))
    assert all(rig.emu(leg).last_rpdo(leg)[1] == 0 for leg in LEGS)


def test_a_flood_of_commands_writes_one_rpdo_ahead_per_leg_and_sync(rig):
    _settled_after_sense(rig)
    before = _rpdos_received(rig)
    written = 0
    for i in range(200):
        for leg in LEGS:
            rig.master.command(leg, 0.02 + i * 1e-4, time.monotonic())
        written += rig.master.write_commands(time.monotonic())
    assert written == 6
    time.sleep(0.05)
    assert _rpdos_received(rig) == {leg: n + 1 for leg, n in before.items()}
    rig.result = rig.master.cycle(time.monotonic())
    # The tick writes the newest command (it differs from the one written ahead).
    newest = int(round((0.02 + 199e-4) * 1e6))
    assert rig.result.targets_counts == (newest,) * 6, rig.result.decision
    assert _wait(lambda: all(rig.emu(leg).last_rpdo(leg)[1] == newest for leg in LEGS))
    assert _rpdos_received(rig) == {leg: n + 2 for leg, n in before.items()}
    assert rig.master.rpdos_ahead_replaced == 6


def test_an_rpdo_written_ahead_obeys_the_velocity_clamp(rig):
    _settled_after_sense(rig)
    rig.master.command(2, 50.0, time.monotonic())           # far above the cylinders' top
    assert rig.master.write_commands(time.monotonic()) == 1
    limit = int(round(SAFETY.max_velocity_m_per_s * 1e6))
    rig.result = rig.master.cycle(time.monotonic())
    assert rig.result.targets_counts[1] == limit
    assert rig.master.rpdos_ahead_replaced == 0, "written ahead with the tick's own limits"
    assert _wait(lambda: rig.emu(2).last_rpdo(2) == (0x0F, limit))


def test_nothing_is_written_ahead_unless_the_tick_lets_the_legs_move(rig):
    assert rig.run(5.0, until=rig.ready)
    before = _rpdos_received(rig)

    def write_all(velocity=0.02):
        for leg in LEGS:
            rig.master.command(leg, velocity, time.monotonic())
        return rig.master.write_commands(time.monotonic())
    assert write_all() == 0, 'not enabled'
    ok, message = rig.master.enable(True, time.monotonic())
    assert ok, message
    assert write_all() == 0, 'enabled, but no tick has let the legs move yet'
    assert rig.run(3.0, 0.02, until=lambda r: all(
        rig.emu(leg).drive_state(leg) == cia402.State.OPERATION_ENABLED for leg in LEGS))
    rig.master.quick_stop(time.monotonic())
    assert write_all() == 0, 'a quick stop between two ticks'
    rig.result = rig.master.cycle(time.monotonic())
    assert rig.result.decision.quick_stop
    assert write_all() == 0, 'stopped'
    assert rig.master.rpdos_ahead == 0
    assert all(rig.emu(leg).drives[leg].rpdo_count > before[leg] for leg in LEGS)


def test_early_rpdo_off_writes_every_rpdo_at_the_tick(no_leaked_buses):  # noqa: F811
    from bitnaza_drivers.legs.leg_can_bus import MasterConfig
    rig = Rig([LEGS], config=MasterConfig(early_rpdo=False))
    try:
        _settled_after_sense(rig)
        before = _rpdos_received(rig)
        for leg in LEGS:
            rig.master.command(leg, 0.03, time.monotonic())
        assert rig.master.write_commands(time.monotonic()) == 0
        time.sleep(0.05)
        assert _rpdos_received(rig) == before
        rig.master.cycle(time.monotonic())
        assert _wait(lambda: all(rig.emu(leg).last_rpdo(leg)[1] == 30000 for leg in LEGS))
    finally:
        rig.close()
