#!/usr/bin/env python3
"""
The executor's own timing floor: a bare 250 Hz timer on rclpy's EventsExecutor.

What the whole graph is compared with in docs/latency.md: one node, one timer, nothing else
in the process (optionally a busy loop of ``--busy-us`` inside each callback, and a reader
thread woken ``--reader-hz`` times a second, as the CAN reader is), spun as the nodes spin
(``spin_once`` in a loop). Prints the tick interval's p50 / p99 / p99.9 / max and how many
intervals exceeded 1.25 periods.

``python benchmarks/executor_floor.py [--duration-s 20] [--rate-hz 250] [--busy-us 0]
[--reader-hz 0]`` (DDS on loopback, ``ROS_DOMAIN_ID`` 54 unless set).
"""
import argparse
import os
import select
import sys
import threading
import time


def main(argv=None) -> int:
    """Run the timer and print its interval figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--duration-s', type=float, default=20.0)
    parser.add_argument('--rate-hz', type=float, default=250.0)
    parser.add_argument('--busy-us', type=float, default=0.0,
                        help='busy work inside each timer callback [us]')
    parser.add_argument('--reader-hz', type=float, default=0.0,
                        help='wake a reader thread this often (a pipe, like a CAN reader)')
    opts = parser.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', '54')
    import rclpy
    from bitnaza_msgs_py.node_tools import make_executor
    rclpy.init()
    node = rclpy.create_node('executor_floor')
    ticks = []

    def on_timer():
        ticks.append(time.monotonic())
        end = time.perf_counter() + opts.busy_us * 1e-6
        while time.perf_counter() < end:
            pass
    node.create_timer(1.0 / opts.rate_hz, on_timer)
    stop = threading.Event()
    if opts.reader_hz > 0.0:
        read_fd, write_fd = os.pipe()

        def reader():
            while not stop.is_set():
                if select.select([read_fd], [], [], 0.1)[0]:
                    os.read(read_fd, 64)

        def writer():
            while not stop.is_set():
                time.sleep(1.0 / opts.reader_hz)
                os.write(write_fd, b'f' * 16)
        threading.Thread(target=reader, daemon=True).start()
        threading.Thread(target=writer, daemon=True).start()
    executor = make_executor('auto')
    executor.add_node(node)
    end = time.monotonic() + opts.duration_s + 1.0
    try:
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
    finally:
        stop.set()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    intervals = sorted(b - a for a, b in zip(ticks[50:], ticks[51:]))
    if not intervals:
        print('executor floor: FAILED, no ticks')
        return 1

    def q(p):
        return 1e3 * intervals[min(len(intervals) - 1, int(p / 100.0 * len(intervals)))]
    period = 1.0 / opts.rate_hz
    late = sum(1 for d in intervals if d > 1.25 * period)
    print(f'executor floor at {opts.rate_hz:.0f} Hz, busy {opts.busy_us:.0f} us per tick, '
          f'reader {opts.reader_hz:.0f} Hz: {len(intervals)} intervals, p50 {q(50):.2f} / '
          f'p99 {q(99):.2f} / p99.9 {q(99.9):.2f} / max {1e3 * intervals[-1]:.2f} ms, '
          f'{late} over 1.25 periods')
    return 0


if __name__ == '__main__':
    sys.exit(main())
