"""
The analysis of benchmarks/bench_wire_latency.py on synthetic records with a known answer.

A perfect schedule (every frame, command and RPDO in its cycle) must give a same-cycle ratio
of 1 and the wire-to-wire latency the schedule implies; each way a cycle can go wrong (a
frame after the tick that should take it, a command after the tick that should send it, an
RPDO whose value is not the command's) must be counted as such, exactly once.
"""
import json
import os
import subprocess
import sys

import pytest

BENCHMARKS = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'benchmarks')
sys.path.insert(0, BENCHMARKS)

import bench_wire_latency as bench  # noqa: E402

PERIOD_S = 0.004
CYCLES = 200
LEGS = (1, 2, 3, 4, 5, 6)
SYNC_AFTER_S = 0.0003       # tick start -> SYNC at the drives
FRAME_AFTER_S = 0.0005      # tick start -> force frames sent by the sensors
PUBLISH_AFTER_S = 0.0002    # the last frame -> /legs/force published (the sense phase)
COMMAND_AFTER_S = 0.0012    # publish -> command in the driver's intake
RPDO_AFTER_S = 0.0001       # tick start -> RPDO at the drive
AHEAD_AFTER_S = 0.00015     # command in the intake -> its RPDO written ahead, at the drive


def schedule(late_frame=None, late_command=None, wrong_rpdo=None,
             publish_after_s=FRAME_AFTER_S + PUBLISH_AFTER_S, ahead=False, overdue=None):
    """
    Return (driver, bus) records of a run in which every step is on time except as asked.

    :param late_frame: (sync, leg): that frame reaches the driver only after the next tick
    :param late_command: (tick, leg): the command computed from that tick's publish arrives
        after the next tick started
    :param wrong_rpdo: (tick, leg): that RPDO carries another value than the command
    :param publish_after_s: tick start -> /legs/force published (the sense phase, after the
        frames of this tick's SYNC)
    :param ahead: the driver writes each command's RPDO as soon as it is in (``early_rpdo``)
        and the tick does not write it again (its decision is the same)
    :param overdue: tick n whose sense phase the executor ran late: tick n + 1 runs it first,
        inside its callback, and the commands come back before its cycle writes the RPDOs
    """
    ticks = [(1.0 + n * PERIOD_S, 1.0 + n * PERIOD_S + 0.0004) for n in range(CYCLES)]
    frames, rpdos, syncs, forces, commands = [], [], [], [], []

    def value(n, leg):
        return 70000 + 37 * n + 11 * leg          # 0.01 N, distinct per SYNC and leg

    def velocity(n, leg):
        return (n * 6 + leg) * 1e-5               # m/s, distinct per sample and leg

    for n, (start, _end) in enumerate(ticks):
        syncs.append(start + SYNC_AFTER_S)
        for leg in LEGS:
            sent = start + FRAME_AFTER_S
            if late_frame == (n, leg):
                sent = start + PERIOD_S + 0.0001      # after tick n + 1 started
            frames.append((n + 1, leg, value(n, leg), sent))
    for n in range(1, CYCLES):
        start = ticks[n][0]
        t_pub = start + publish_after_s
        if overdue == n:
            t_pub = ticks[n + 1][0] + 0.00002
        # What the driver publishes: the newest frame sent before it took them.
        taken = t_pub
        efforts = []
        for leg in LEGS:
            newest = max((f for f in frames if f[1] == leg and f[3] < taken),
                         key=lambda f: f[3])
            efforts.append(newest[2] / 100.0)
        stamp = 10_000_000_000 + n
        forces.append((stamp, t_pub, tuple(efforts)))
        for leg in LEGS:
            t_cmd = t_pub + (COMMAND_AFTER_S if overdue != n else 0.00003)
            if late_command == (n, leg):
                t_cmd = start + PERIOD_S + 0.0008
            commands.append((leg, stamp, velocity(n, leg), t_cmd))
    commands.sort(key=lambda c: c[3])
    written = set()
    if ahead:
        for leg, stamp, velocity, t_cmd in commands:
            k = next((k for k, tick in enumerate(ticks) if tick[0] > t_cmd), CYCLES)
            if (k, leg) not in written and k < CYCLES:
                written.add((k, leg))
                t = t_cmd + AHEAD_AFTER_S
                rpdos.append((k, leg, 0x0F, int(round(velocity * 1e6)), t + 1e-5, t))
    for k in range(2, CYCLES):
        start = ticks[k][0]
        for leg in LEGS:
            latest = max((c for c in commands if c[0] == leg
                          and c[3] < start + RPDO_AFTER_S), key=lambda c: c[3])
            target = int(round(latest[2] * 1e6))
            if wrong_rpdo == (k, leg):
                target += 50
            if (k, leg) in written:
                continue
            rpdos.append((k, leg, 0x0F, target, start + RPDO_AFTER_S + 1e-5, start + RPDO_AFTER_S))
    driver = {'ticks': ticks, 'forces': forces, 'commands': commands}
    bus = {'syncs': syncs, 'frames': frames, 'rpdos': rpdos}
    return driver, bus


def analyse(driver, bus):
    """Run the benchmark's analysis over the middle of the synthetic run."""
    window = (1.0 + 10 * PERIOD_S, 1.0 + (CYCLES - 20) * PERIOD_S)
    return bench.analyse(driver, [bus], [LEGS], 1.0 / PERIOD_S, 1e6, window)


def test_perfect_schedule_is_all_same_cycle_with_the_implied_latency():
    r = analyse(*schedule())
    assert r['cycles'] > 150
    assert r['same_cycle'] == 1.0 == r['same_cycle_devices_in_time']
    assert (r['input_late'], r['late'], r['reused'], r['lost']) == (0, 0, 0, 0)
    assert r['device_late'] == 0
    # The sense phase: frame at tick n + 0.5 ms, carried by the RPDO of tick n + 1 at
    # + 0.1 ms: one period from sample to actuation.
    expected_ms = (PERIOD_S - FRAME_AFTER_S + RPDO_AFTER_S) * 1e3
    for figure in r['wire_ms'] + r['wire_all6_ms']:
        assert figure == pytest.approx(expected_ms, abs=1e-6)
    assert r['loop_ms'][1] == pytest.approx(COMMAND_AFTER_S * 1e3, abs=1e-6)
    assert r['slack_ms'][0] == pytest.approx(
        (PERIOD_S - FRAME_AFTER_S - PUBLISH_AFTER_S - COMMAND_AFTER_S) * 1e3, abs=1e-6)
    assert r['frame_to_publish_ms'][1] == pytest.approx(PUBLISH_AFTER_S * 1e3, abs=1e-6)
    assert r['ahead_share'] == 0.0
    assert r['value_checked'] > 900 and r['value_mismatch'] == 0
    assert r['syncs_lost'] == 0


def test_a_sense_phase_run_late_by_the_next_tick_still_makes_its_cycle():
    r = analyse(*schedule(overdue=100))
    # Sample 100 published inside tick 101's callback, its commands in before that tick's
    # RPDOs: the cycle of SYNC 100 is in time (before 2026-12-24 the analysis gave the
    # publish to tick 101, an input miss, and the commands to tick 102, a late one).
    assert r['same_cycle'] == 1.0
    assert (r['input_late'], r['late'], r['reused'], r['lost']) == (0, 0, 0, 0)
    assert r['value_mismatch'] == 0


def test_an_rpdo_written_ahead_carries_its_command_from_its_own_send():
    r = analyse(*schedule(ahead=True))
    assert r['same_cycle'] == 1.0
    assert (r['input_late'], r['late'], r['reused'], r['lost']) == (0, 0, 0, 0)
    assert r['ahead_share'] == 1.0
    # Frame -> publish -> command -> RPDO written ahead: the loop's time, not the cycle's.
    expected_ms = (PUBLISH_AFTER_S + COMMAND_AFTER_S + AHEAD_AFTER_S) * 1e3
    for figure in r['wire_ms'] + r['wire_all6_ms']:
        assert figure == pytest.approx(expected_ms, abs=1e-6)
    assert r['value_checked'] > 900 and r['value_mismatch'] == 0


def test_a_late_command_is_carried_by_its_own_rpdo_written_ahead():
    r = analyse(*schedule(ahead=True, late_command=(100, 3)))
    # Leg 3's command of sample 100 came after tick 101 started: tick 101 sent the command
    # before it again (reused), and the next sample's command superseded it before tick
    # 102 (lost); written ahead, it was on the wire, but for the SYNC after its own.
    assert (r['input_late'], r['late'], r['reused'], r['lost']) == (0, 0, 1, 1)
    assert r['cycles'] - round(r['same_cycle'] * r['cycles']) == 1


def test_a_late_command_costs_its_cycle():
    r = analyse(*schedule(late_command=(100, 3)))
    assert r['cycles'] - round(r['same_cycle'] * r['cycles']) == 1
    # The devices answered in time: the miss is the graph's.
    assert r['device_late'] == 0 and r['same_cycle_devices_in_time'] == r['same_cycle'] < 1.0
    # Tick 101 sends leg 3's older command again (reused); by tick 102 the command of the
    # next sample has arrived, so the late one never goes out (lost).
    assert (r['input_late'], r['late'], r['reused'], r['lost']) == (0, 0, 1, 1)


def test_a_frame_after_the_sense_deadline_is_an_input_miss_of_the_device():
    r = analyse(*schedule(late_frame=(100, 2)))
    # The sense phase of tick 100 publishes leg 2's value of SYNC 99 again: a sample of the
    # cycle before (input late; the rule before 2026-12-15 let it pass, it was sent after
    # tick 99 started). The sensor answered after the driver's deadline: the device's miss.
    assert r['input_late'] == 1
    assert r['cycles'] - round(r['same_cycle'] * r['cycles']) == 1
    assert r['late'] == 0
    assert r['device_late'] == 1 and r['same_cycle_devices_in_time'] == 1.0


def test_an_rpdo_with_another_value_than_its_command_is_counted():
    r = analyse(*schedule(wrong_rpdo=(120, 5)))
    assert r['value_mismatch'] == 1


def test_a_driver_record_without_commands_fails_with_the_reason():
    driver, bus = schedule()
    driver['commands'] = []
    with pytest.raises(ValueError, match='no commands of leg_can_driver'):
        analyse(driver, bus)


@pytest.mark.ros
def test_the_robot_case_records_the_loop_end_to_end(ros_domain, tmp_path):
    # The benchmark hooks into the nodes by name (docs/latency.md, "What the benchmark
    # relies on"): a rename would leave it recording nothing. A short run of the robot's
    # process must trace samples from the sensors' frames to the RPDOs; no figure is judged.
    out = tmp_path / 'wire.json'
    done = subprocess.run(
        [sys.executable, os.path.join(BENCHMARKS, 'bench_wire_latency.py'), '--cases',
         'robot-250', '--duration-s', '3', '--warmup-s', '1', '--domain', str(ros_domain),
         '--json', str(out)], capture_output=True, text=True, timeout=300,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    result = json.loads(out.read_text())['robot-250']
    assert result['enabled'] and result['enabled_share'] > 0.0, result['enabled_share']
    assert result['cycles'] > 100, result['cycles']
    # Commands computed from traced samples went out, with the values the controllers sent.
    assert result['value_checked'] > 50 and result['value_mismatch'] < result['value_checked']
    p50, p99, worst = result['wire_ms']
    assert 0.0 < p50 <= p99 <= worst < 1000.0, result['wire_ms']
    assert 0.0 < result['same_cycle'] <= 1.0
