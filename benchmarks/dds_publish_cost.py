#!/usr/bin/env python3
"""
Cost of one ``publish`` of a ``/legs/force``-like JointState at 250 Hz (docs/latency.md).

One publisher and ``--readers`` subscriptions, either in other processes (one each, as one
process per node) or in the publisher's own process on its executor (as bringup), with the
Fast DDS profile given by ``--fastdds-xml`` (FASTRTPS_DEFAULT_PROFILES_FILE). Prints the
duration of the ``publish`` call (p50, p99), the publisher process's CPU and the readers'
(from /proc), and the publish -> receive latency the readers saw (p50, p99).
``python benchmarks/dds_publish_cost.py [--readers 7] [--same-process] [--fastdds-xml F]``;
DDS on loopback, domain 59 (``--domain``).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

READER = r"""
import json, sys, time
import rclpy
from rclpy.experimental import EventsExecutor
from sensor_msgs.msg import JointState
rclpy.init()
node = rclpy.create_node(f'reader_{sys.argv[1]}')
lat = []
def on(msg):
    lat.append(time.monotonic() - msg.position[0])
node.create_subscription(JointState, 'bench_force', on, 10)
ex = EventsExecutor()
ex.add_node(node)
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    ex.spin_once(timeout_sec=0.05)
with open(sys.argv[3], 'w') as f:
    json.dump(lat, f)
"""


def cpu_s(pid: int) -> float:
    """Return user + system CPU of ``pid`` [s]."""
    with open(f'/proc/{pid}/stat') as handle:
        fields = handle.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def pct(values, q):
    """Return the q-th percentile (nearest rank)."""
    ordered = sorted(values)
    if not ordered:
        return float('nan')
    return ordered[min(len(ordered) - 1, int(q / 100.0 * len(ordered)))]


def main(argv=None) -> int:
    """Publish for ``--duration-s`` and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--readers', type=int, default=7)
    parser.add_argument('--same-process', action='store_true')
    parser.add_argument('--fastdds-xml', default='')
    parser.add_argument('--rate-hz', type=float, default=250.0)
    parser.add_argument('--duration-s', type=float, default=8.0)
    parser.add_argument('--domain', type=int, default=59)
    opts = parser.parse_args(argv)
    os.environ['ROS_DOMAIN_ID'] = str(opts.domain)
    if opts.fastdds_xml:
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = os.path.abspath(opts.fastdds_xml)
    import rclpy
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node('bench_publisher')
    pub = node.create_publisher(JointState, 'bench_force', 10)
    executor = EventsExecutor()
    executor.add_node(node)
    readers, files, lat_local = [], [], []
    tmp = tempfile.mkdtemp(prefix='dds_cost_')
    run_s = opts.duration_s + 6.0
    if opts.same_process:
        for i in range(opts.readers):
            reader = rclpy.create_node(f'reader_{i}')
            reader.create_subscription(
                JointState, 'bench_force',
                lambda msg: lat_local.append(time.monotonic() - msg.position[0]), 10)
            executor.add_node(reader)
    else:
        for i in range(opts.readers):
            path = os.path.join(tmp, f'r{i}.json')
            files.append(path)
            readers.append(subprocess.Popen([sys.executable, '-c', READER, str(i), str(run_s),
                                             path]))
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() < opts.readers and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    msg = JointState(name=[f'leg_{i}' for i in range(1, 7)], position=[0.0] * 6,
                     effort=[712.86] * 6)
    durations = []
    period = 1.0 / opts.rate_hz
    for phase in ('warm-up', 'measure'):
        end = time.monotonic() + (1.0 if phase == 'warm-up' else opts.duration_s)
        if phase == 'measure':
            lat_local.clear()
            cpu0 = {p.pid: cpu_s(p.pid) for p in readers}
            own0, wall0 = time.process_time(), time.monotonic()
        next_s = time.monotonic()
        while time.monotonic() < end:
            msg.position[0] = time.monotonic()
            start = time.perf_counter()
            pub.publish(msg)
            if phase == 'measure':
                durations.append(time.perf_counter() - start)
            next_s += period
            while True:
                remaining = next_s - time.monotonic()
                if remaining <= 0:
                    break
                executor.spin_once(timeout_sec=remaining)
    wall = time.monotonic() - wall0
    own = (time.process_time() - own0) / wall
    others = sum(cpu_s(p.pid) - cpu0[p.pid] for p in readers) / wall if readers else 0.0
    for proc in readers:
        proc.wait(timeout=run_s + 30)
    latencies = list(lat_local)
    for path in files:
        with open(path) as handle:
            latencies += json.load(handle)[-int(opts.duration_s * opts.rate_hz):]
    print(f'{"same process" if opts.same_process else "other processes"}, {opts.readers} '
          f'readers, {os.path.basename(opts.fastdds_xml) or "default profile"}: publish p50 / '
          f'p99 {1e6 * pct(durations, 50):.0f} / {1e6 * pct(durations, 99):.0f} us, '
          f'publisher process {100 * own:.0f} % of a core, readers {100 * others:.0f} %, '
          f'latency p50 / p99 {1e3 * pct(latencies, 50):.2f} / {1e3 * pct(latencies, 99):.2f} ms '
          f'({len(latencies)} received)', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
