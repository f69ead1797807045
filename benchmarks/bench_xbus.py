"""
Benchmark of the Xbus codec and of the MTi-300 driver node.

1. Parser throughput: frames/s and MB/s over a stream of the driver's MTData2 frames fed in
   4 KiB reads, and parse + decode (what the node does per frame).
2. The driver node's CPU at 400 Hz: the emulator and the driver run as processes of their
   own; this process subscribes to /imu/data, counts messages and reads the driver's CPU
   time from /proc over a window. Target: under 5 % of one core.

Run: ``source scripts/env.sh && python benchmarks/bench_xbus.py [--window-s 10]``.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = '64'
TOP = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SRC_PATHS = [os.path.join(TOP, 'src', p) for p in ('bitnaza_msgs_py', 'bitnaza_drivers')]
sys.path[:0] = SRC_PATHS

from bitnaza_drivers.imu import mtdata2  # noqa: E402
from bitnaza_drivers.imu import xbus_framing as framing  # noqa: E402
from bitnaza_msgs_py.geometry import rpy_to_quaternion  # noqa: E402


def bench_parser(frames: int = 100_000, chunk: int = 4096) -> dict:
    """Return parser and parser+decode throughput over ``frames`` driver frames."""
    one = []
    for k in range(100):
        q = rpy_to_quaternion(0.001 * k, -0.002 * k, 0.5)
        payload = mtdata2.encode_mtdata2(packet_counter=k, sample_time_fine=k * 25,
                                         quaternion=q, acceleration_m_per_s2=(0.1, 0.2, 9.81),
                                         rate_of_turn_rad_per_s=(0.01, 0.02, 0.03),
                                         status_word=3)
        one.append(framing.encode_frame(framing.MID_MTDATA2, payload))
    stream = b''.join(one) * (frames // 100)
    chunks = [stream[i:i + chunk] for i in range(0, len(stream), chunk)]
    parser = framing.XbusParser()
    t0 = time.perf_counter()
    count = sum(len(parser.feed(c)) for c in chunks)
    parse_s = time.perf_counter() - t0
    parser = framing.XbusParser()
    t0 = time.perf_counter()
    for c in chunks:
        for msg in parser.feed(c):
            mtdata2.decode_mtdata2(msg.payload).orientation_enu()
    decode_s = time.perf_counter() - t0
    return dict(frames=count, frame_bytes=len(one[0]), parse_frames_per_s=count / parse_s,
                parse_mb_per_s=len(stream) / parse_s / 1e6,
                decode_frames_per_s=count / decode_s, decode_mb_per_s=len(stream) / decode_s / 1e6)


def _cpu_s(pid: int) -> float:
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def bench_node(rate_hz: int = 400, window_s: float = 10.0, warmup_s: float = 4.0,
               subscribe_rpy: bool = False) -> dict:
    """Return the driver's CPU share and message rate at ``rate_hz`` from the emulator."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import Imu

    from bitnaza_msgs_py.qos import SENSOR_QOS

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(SRC_PATHS + [os.environ.get(
        'PYTHONPATH', '')]))
    link = os.path.join(tempfile.mkdtemp(prefix='bench_mti_'), 'tty')
    emulator = subprocess.Popen([sys.executable, '-m', 'bitnaza_drivers.mock.mti300_emulator',
                                 '--link', link, '--roll-deg', '3', '--sway-deg', '2'],
                                env=env, stdout=subprocess.PIPE, text=True)
    emulator.stdout.readline()
    driver = subprocess.Popen([sys.executable, '-m', 'bitnaza_drivers.imu.mti300_node',
                               '--ros-args', '-p', f'port:={link}', '-p', f'rate_hz:={rate_hz}',
                               '-p', 'baudrate:=921600',    # 400 Hz overflows 115200 baud
                               '--log-level', 'warn'], env=env)
    rclpy.init()
    node = rclpy.create_node('bench_probe')
    received = []
    node.create_subscription(Imu, '/imu/data', lambda m: received.append(1), SENSOR_QOS)
    if subscribe_rpy:
        node.create_subscription(Vector3Stamped, '/imu/rpy', lambda m: None, SENSOR_QOS)
    try:
        deadline = time.monotonic() + warmup_s
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        n0, cpu0, t0 = len(received), _cpu_s(driver.pid), time.monotonic()
        while time.monotonic() - t0 < window_s:
            rclpy.spin_once(node, timeout_sec=0.05)
        elapsed = time.monotonic() - t0
        cpu = _cpu_s(driver.pid) - cpu0
        emulator_cpu = _cpu_s(emulator.pid)
        return dict(rate_hz=rate_hz, received_hz=(len(received) - n0) / elapsed,
                    driver_cpu_percent=100.0 * cpu / elapsed,
                    emulator_cpu_s_total=emulator_cpu)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for proc in (driver, emulator):
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


def main() -> int:
    """Run both benchmarks and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--frames', type=int, default=100_000)
    parser.add_argument('--window-s', type=float, default=10.0)
    parser.add_argument('--rate-hz', type=int, default=400)
    opts = parser.parse_args()
    p = bench_parser(opts.frames)
    print(f'Xbus parse: {p["parse_frames_per_s"]:,.0f} frames/s, '
          f'{p["parse_mb_per_s"]:.1f} MB/s ({p["frame_bytes"]}-byte MTData2 frames)')
    print(f'Xbus parse + decode: {p["decode_frames_per_s"]:,.0f} frames/s, '
          f'{p["decode_mb_per_s"]:.1f} MB/s')
    for rpy in (False, True):
        n = bench_node(opts.rate_hz, opts.window_s, subscribe_rpy=rpy)
        print(f'driver at {n["rate_hz"]} Hz: received {n["received_hz"]:.1f} msg/s on '
              f'/imu/data{" (and /imu/rpy subscribed)" if rpy else ""}, driver CPU '
              f'{n["driver_cpu_percent"]:.1f} % of one core (target < 5 %)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
