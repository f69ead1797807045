#!/usr/bin/env python3
r"""
CPU per frame of the driver's slcan link: python-can's ``slcan`` against ``legs.slcan_bus``.

Over a pty, an :class:`~bitnaza_drivers.mock.slcan_pty.SlcanPtyBus` (the adapter end) writes
one cycle's worth of frames every 4 ms (12 frames, each followed by a ``z\r``
acknowledgement: what the driver's link carries at 250 Hz on one bus); the bus under test
receives them in this thread, whose CPU time per frame is printed. Then the bus under test
sends frames as the cycle does (the adapter end reads and acknowledges them) and the CPU per
send is printed. Figures only, nothing asserted (docs/leg_can_driver.md, "slcan adapters").
``python benchmarks/bench_slcan.py [--frames 6000] [--sends 3000]``.
"""
import argparse
import os
import sys
import threading
import time
from typing import Callable, Dict

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'src',
                                'bitnaza_drivers'))

import can  # noqa: E402

from bitnaza_drivers.legs.slcan_bus import SlcanBus  # noqa: E402
from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus  # noqa: E402

FRAMES_PER_CYCLE = 12
PERIOD_S = 0.004

OPENERS: Dict[str, Callable[[str], can.BusABC]] = {
    'python-can slcan': lambda name: can.Bus(interface='slcan', channel=name,
                                             bitrate=1_000_000, sleep_after_open=0.0),
    'legs.slcan_bus': lambda name: SlcanBus(name, bitrate=1_000_000),
}


def receive_cost(open_bus: Callable[[str], can.BusABC], frames: int) -> str:
    """Return the receiver's CPU per frame with frames arriving at 250 Hz x 12."""
    adapter = SlcanPtyBus()
    bus = open_bus(adapter.slave_name)
    while adapter.recv(0.05) is not None:       # the open sequence's commands
        pass
    frame = can.Message(arbitration_id=0x191, data=bytes(range(6)), is_extended_id=False)

    def feed() -> None:
        start = time.monotonic()
        for i in range(frames):
            while True:
                try:
                    adapter.send(frame)
                    adapter._write(b'z\r')      # the adapter's acknowledgement of a send
                    break
                except can.CanError:
                    time.sleep(0.0005)          # the pty is full: wait for the reader
            if i % FRAMES_PER_CYCLE == FRAMES_PER_CYCLE - 1:
                cycle = (i + 1) // FRAMES_PER_CYCLE
                time.sleep(max(0.0, start + cycle * PERIOD_S - time.monotonic()))

    feeder = threading.Thread(target=feed, daemon=True)
    got = errors = 0
    cpu0, wall0 = time.thread_time(), time.monotonic()
    feeder.start()
    while got < frames and time.monotonic() - wall0 < 60.0:
        try:
            if bus.recv(0.01) is not None:
                got += 1
        except (can.CanError, ValueError):
            errors += 1
    cpu, wall = time.thread_time() - cpu0, time.monotonic() - wall0
    feeder.join(timeout=5.0)
    bus.shutdown()
    adapter.shutdown()
    return (f'receive: {got}/{frames} frames in {wall:.2f} s, {errors} errors, '
            f'{1e6 * cpu / max(got, 1):.1f} us CPU per frame, {100 * cpu / wall:.1f} % of a core')


def send_cost(open_bus: Callable[[str], can.BusABC], sends: int) -> str:
    """Return the sender's CPU per frame (the adapter end reads and acknowledges)."""
    adapter = SlcanPtyBus()
    bus = open_bus(adapter.slave_name)
    stop = threading.Event()
    received = [0]

    def drain() -> None:
        while not stop.is_set():
            try:
                if adapter.recv(0.01) is not None:
                    received[0] += 1
            except can.CanError:
                pass

    drainer = threading.Thread(target=drain, daemon=True)
    drainer.start()
    msg = can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False)
    cpu0, wall0 = time.thread_time(), time.monotonic()
    errors = 0
    for i in range(sends):
        try:
            bus.send(msg, timeout=0.01)
        except can.CanError:
            errors += 1
        if i % FRAMES_PER_CYCLE == FRAMES_PER_CYCLE - 1:
            bus.recv(0.0)                      # the reader takes the acknowledgements
    cpu, wall = time.thread_time() - cpu0, time.monotonic() - wall0
    deadline = time.monotonic() + 5.0
    while received[0] < sends - errors and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    drainer.join(timeout=2.0)
    bus.shutdown()
    adapter.shutdown()
    return (f'send:    {sends} frames, {errors} errors, {received[0]} received by the adapter, '
            f'{1e6 * cpu / sends:.1f} us CPU and {1e6 * wall / sends:.1f} us wall per frame')


def main(argv=None) -> int:
    """Print both buses' receive and send cost."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--frames', type=int, default=6000)
    parser.add_argument('--sends', type=int, default=3000)
    opts = parser.parse_args(argv)
    print(f'slcan over a pty, {FRAMES_PER_CYCLE} frames per {1e3 * PERIOD_S:.0f} ms '
          f'(python-can {can.__version__})')
    for name, open_bus in OPENERS.items():
        print(f'{name}:')
        print('  ' + receive_cost(open_bus, opts.frames))
        print('  ' + send_cost(open_bus, opts.sends))
    return 0


if __name__ == '__main__':
    sys.exit(main())
