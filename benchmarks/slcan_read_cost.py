#!/usr/bin/env python3
r"""
CPU that python-can's ``slcan`` receive path costs per frame (docs/latency.md).

An ``SlcanPtyBus`` (the adapter end) writes one cycle's worth of frames every 4 ms (12
frames, each followed by a ``z\r`` acknowledgement, as the driver's slcan link carries at
250 Hz on one bus); python-can's ``slcan`` bus on the other end receives them in this
thread, whose CPU time per frame is printed. python-can 4.6 reads the serial port one byte
per ``read(1)`` call, so the cost is per byte, not per frame.
``python benchmarks/slcan_read_cost.py [--frames 6000]``.
"""
import argparse
import sys
import threading
import time

import can

from bitnaza_drivers.mock.slcan_pty import SlcanPtyBus

FRAMES_PER_CYCLE = 12
PERIOD_S = 0.004


def main(argv=None) -> int:
    """Feed the frames, receive them, print the receiver's CPU."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--frames', type=int, default=6000)
    opts = parser.parse_args(argv)
    adapter = SlcanPtyBus()
    bus = can.Bus(interface='slcan', channel=adapter.slave_name, bitrate=1_000_000,
                  sleep_after_open=0.0)
    frame = can.Message(arbitration_id=0x191, data=bytes(range(6)), is_extended_id=False)
    ack = can.Message(arbitration_id=0, data=b'', is_extended_id=False)

    def feed() -> None:
        for i in range(opts.frames):
            for msg in (frame, ack):
                while True:
                    try:
                        if msg is frame:
                            adapter.send(msg)
                        else:
                            adapter._write(b'z\r')      # the adapter's acknowledgement
                        break
                    except can.CanError:
                        time.sleep(0.0005)            # the pty is full: wait for the reader
            if i % FRAMES_PER_CYCLE == FRAMES_PER_CYCLE - 1:
                time.sleep(PERIOD_S)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    got = 0
    cpu0, wall0 = time.thread_time(), time.monotonic()
    while got < opts.frames and time.monotonic() - wall0 < 60.0:
        if bus.recv(0.01) is not None:
            got += 1
    cpu, wall = time.thread_time() - cpu0, time.monotonic() - wall0
    feeder.join(timeout=5.0)
    bus.shutdown()
    adapter.shutdown()
    print(f'python-can {can.__version__} slcan receive: {got} frames in {wall:.2f} s, '
          f'receiver CPU {cpu:.3f} s = {1e6 * cpu / max(got, 1):.0f} us per frame, '
          f'{100 * cpu / wall:.0f} % of a core at {FRAMES_PER_CYCLE} frames per '
          f'{1e3 * PERIOD_S:.0f} ms')
    return 0


if __name__ == '__main__':
    sys.exit(main())
