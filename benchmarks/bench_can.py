#!/usr/bin/env python3
"""
Benchmark of the legs' CAN master cycle against the emulator (python-can ``virtual`` bus).

For 250 and 500 Hz, one bus (6 legs) and two buses (3 + 3 legs): cycle time of
``LegCanMaster.cycle`` (p50, p99, max), CPU of the control thread and of the whole process
(emulator threads included), and the load each bus would carry at 1 Mbit/s, computed from
the frames actually sent and received (bits per frame with worst-case stuffing, and
without stuffing). python-can's virtual bus has no bit timing: the load is computed, not
observed. Run: ``python benchmarks/bench_can.py [--duration-s 3]``.
"""
import argparse
import os
import statistics
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = '65'
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'src',
                                'bitnaza_drivers'))

import can  # noqa: E402

from bitnaza_drivers.legs.force_sensor import default_dbc_path, ForceSensorBank  # noqa: E402
from bitnaza_drivers.legs.leg_can_bus import (BusLink, frame_bits, LegCanMaster,  # noqa: E402
                                              MasterConfig)
from bitnaza_drivers.legs.leg_safety import LegSafetySupervisor  # noqa: E402
from bitnaza_drivers.mock.can_emulator import LegCanEmulator  # noqa: E402


def run(rate_hz: float, groups, duration_s: float) -> dict:
    """Run one configuration; return its figures."""
    buses, emulators, links = [], [], []
    for i, legs in enumerate(groups):
        channel = f'bench-{rate_hz}-{len(groups)}-{i}'
        ebus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
        mbus = can.Bus(interface='virtual', channel=channel, receive_own_messages=False)
        buses += [mbus, ebus]
        emu = LegCanEmulator(ebus, legs=legs)
        for leg in legs:
            emu.set_force(leg, 700.0)
        emulators.append(emu.start())
        links.append(BusLink(mbus, legs, f'bus{i}'))
    master = LegCanMaster(links, ForceSensorBank(default_dbc_path()), LegSafetySupervisor(),
                          MasterConfig())
    period = 1.0 / rate_hz
    start = time.monotonic()
    master.start(start)
    while time.monotonic() - start < 0.5:                  # boot, NMT, first samples
        master.cycle(time.monotonic())
        time.sleep(period)
    ok, msg = master.enable(True, time.monotonic())
    counts0 = [(ln.stats.frames_sent, ln.stats.frames_received, ln.stats.bits_sent
                + ln.stats.bits_received) for ln in links]
    frames0 = [dict(sent=ln.stats.frames_sent, received=ln.stats.frames_received)
               for ln in links]
    times, overruns = [], 0
    cpu0, thread0, t0 = time.process_time(), time.thread_time(), time.monotonic()
    next_s = t0
    while time.monotonic() - t0 < duration_s:
        now = time.monotonic()
        for leg in range(1, 7):
            master.command(leg, 0.0, now)
        c0 = time.perf_counter()
        master.cycle(now)
        times.append(time.perf_counter() - c0)
        next_s += period
        delay = next_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            overruns += 1
            next_s = time.monotonic()
    elapsed = time.monotonic() - t0
    cpu, thread_cpu = time.process_time() - cpu0, time.thread_time() - thread0
    per_bus = []
    for ln, (s0, r0, b0), f0 in zip(links, counts0, frames0):
        frames = (ln.stats.frames_sent - s0) + (ln.stats.frames_received - r0)
        bits = ln.stats.bits_sent + ln.stats.bits_received - b0
        per_bus.append(dict(frames_per_cycle=frames / len(times),
                            load_worst=bits / elapsed / 1e6,
                            load_nostuff=frames / elapsed * frame_bits(8, False) / 1e6
                            if frames else 0.0))
    master.close()
    for emu in emulators:
        emu.stop()
    for bus in buses:
        bus.shutdown()
    times.sort()
    return dict(rate_hz=rate_hz, buses=len(groups), enabled=ok, cycles=len(times),
                achieved_hz=len(times) / elapsed, overruns=overruns,
                p50_ms=1e3 * statistics.median(times), p99_ms=1e3 * times[int(0.99 * len(times))],
                max_ms=1e3 * times[-1], thread_cpu=thread_cpu / elapsed, cpu=cpu / elapsed,
                per_bus=per_bus)


def main() -> int:
    """Run every configuration and print a Markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--duration-s', type=float, default=3.0)
    opts = parser.parse_args()
    rows = []
    for rate in (250.0, 500.0):
        for groups in ([tuple(range(1, 7))], [(1, 2, 3), (4, 5, 6)]):
            rows.append(run(rate, groups, opts.duration_s))
    print('| rate | buses | achieved | cycle p50 / p99 / max [ms] | overruns | CPU control '
          'thread | CPU process (incl. emulator) | frames/cycle per bus | load per bus @1 '
          'Mbit/s (frames x 111 bits - actual sizes, worst-case stuffing) |')
    print('|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        frames = ' / '.join(f'{b["frames_per_cycle"]:.1f}' for b in r['per_bus'])
        loads = ' / '.join(f'{100 * b["load_nostuff"]:.0f}-{100 * b["load_worst"]:.0f} %'
                           for b in r['per_bus'])
        print(f'| {r["rate_hz"]:.0f} Hz | {r["buses"]} | {r["achieved_hz"]:.0f} Hz | '
              f'{r["p50_ms"]:.3f} / {r["p99_ms"]:.3f} / {r["max_ms"]:.3f} | {r["overruns"]} | '
              f'{100 * r["thread_cpu"]:.0f} % | {100 * r["cpu"]:.0f} % | {frames} | {loads} |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
