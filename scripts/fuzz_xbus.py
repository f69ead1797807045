#!/usr/bin/env python3
"""
Fuzz the MTi-300 driver node with mutated Xbus frames (issue 7, fuzzing at scale).

Every case is one or more Xbus frames built from a slowly moving true pose (every
precision and frame, optional extra items) and then, most of the time, mutated: bit flips,
random bytes, truncation, wrong lengths, wrong checksums, corrupted payloads with a
recomputed (valid) checksum, corrupted items, special values (NaN, inf, huge), random
MIDs, garbage, inserted or deleted bytes, duplicates and concatenations. The bytes go
through the real node's intake (``Mti300DriverNode.poll`` reading a fake serial port,
in-process), so parser, decoder, plausibility checks, stamps and publishing are all
exercised. Every message the node publishes is checked twice: in-process at the publisher
(all of them), and on a probe subscription over DDS (loopback). A published value is out
of range when it is non-finite, outside the MTi-300's measuring ranges or an orientation
that is not a unit quaternion; it is a spike when it is farther from the true value than
the driver's jump limits allow.

    python scripts/fuzz_xbus.py --cases 100000 --seed 1

Set ROS_DOMAIN_ID (``--domain``); DDS stays on loopback.
"""
import argparse
import math
import os
import random
import struct
import sys
import time
from typing import Dict, List, Optional

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
for _pkg in ('bitnaza_msgs_py', 'bitnaza_drivers'):
    _path = os.path.join(TOP, 'src', _pkg)
    if _path not in sys.path:
        sys.path.insert(0, _path)

from bitnaza_drivers.imu import mtdata2  # noqa: E402
from bitnaza_drivers.imu import xbus_framing as framing  # noqa: E402
from bitnaza_msgs_py.geometry import (quaternion_to_matrix, quaternion_to_rpy,  # noqa: E402
                                      rpy_to_quaternion)
from bitnaza_msgs_py.robot import (IMU_ACCELERATION_RANGE_M_PER_S2,  # noqa: E402
                                   IMU_ANGULAR_RATE_RANGE_RAD_PER_S)

GRAVITY = 9.80665
# request MID -> (reply MID, payload; None echoes the request's payload)
_DEVICE_REPLIES = {
    framing.MID_GOTO_CONFIG: (framing.MID_GOTO_CONFIG_ACK, b''),
    framing.MID_REQ_DID: (framing.MID_DEVICE_ID, bytes.fromhex('03701234')),
    framing.MID_REQ_FW_REV: (framing.MID_FIRMWARE_REV, bytes((1, 8, 2))),
    framing.MID_SET_OUTPUT_CONFIGURATION: (framing.MID_OUTPUT_CONFIGURATION, None),
    framing.MID_GOTO_MEASUREMENT: (framing.MID_GOTO_MEASUREMENT_ACK, b''),
}
SPECIALS = (math.nan, math.inf, -math.inf, 1e30, -1e30, 1e6, 3.4e38, 250.0, -8.0, 0.0)


class FuzzPort:
    """
    A pyserial-like port that hands the node whatever the fuzzer queued.

    :param device: answer the configuration requests the node writes like an MTi-300
        (acks, device id, firmware, output-configuration echo), queued behind the fuzz bytes
    """

    def __init__(self, device: bool = False):
        self._data = bytearray()
        self.closed = False
        self.written = 0
        self.device = device
        self.measurement_acks = 0
        self._parser = framing.XbusParser()

    def queue(self, data: bytes) -> None:
        """Queue bytes for the node's next read."""
        self._data += data

    @property
    def in_waiting(self) -> int:
        """Return the number of queued bytes."""
        return len(self._data)

    def read(self, size: int = 1) -> bytes:
        """Return up to ``size`` queued bytes."""
        out = bytes(self._data[:size])
        del self._data[:size]
        return out

    def write(self, data: bytes) -> int:
        """Take what the node writes; answer configuration requests like the device."""
        self.written += len(data)
        if self.device:
            for msg in self._parser.feed(data):
                reply = _DEVICE_REPLIES.get(msg.mid)
                self.measurement_acks += msg.mid == framing.MID_GOTO_MEASUREMENT
                if reply is not None:
                    self._data += framing.encode_frame(
                        reply[0], msg.payload if reply[1] is None else reply[1])
        return len(data)

    def close(self) -> None:
        """Close (the fuzzer reopens it through the port factory)."""
        self.closed = True


class Truth:
    """The slowly moving true state of case ``i``."""

    def __init__(self, i: int):
        t = i * 0.001
        self.roll = 0.3 * math.sin(0.7 * t)
        self.pitch = 0.2 * math.cos(0.5 * t)
        self.yaw = 2.5 * math.sin(0.1 * t)
        self.rates = (0.21 * math.cos(0.7 * t), -0.1 * math.sin(0.5 * t),
                      0.25 * math.cos(0.1 * t))
        self.accel = (0.5 * math.sin(3 * t), 0.3 * math.cos(2 * t), GRAVITY + math.sin(t))
        self.quaternion = rpy_to_quaternion(self.roll, self.pitch, self.yaw)


def _frame(rng: random.Random, i: int, truth: Truth) -> bytes:
    precision = rng.choice((mtdata2.FLOAT32, mtdata2.FP1220, mtdata2.FP1632, mtdata2.FLOAT64))
    frame = rng.choice((mtdata2.FRAME_ENU, mtdata2.FRAME_NED, mtdata2.FRAME_NWU))
    q = mtdata2.from_enu(truth.quaternion, frame)
    kind = rng.random()
    args: Dict[str, object] = dict(packet_counter=i & 0xFFFF, sample_time_fine=i * 250,
                                   precision=precision, frame=frame,
                                   acceleration_m_per_s2=truth.accel,
                                   rate_of_turn_rad_per_s=truth.rates, status_word=0x3)
    if kind < 0.8:
        args['quaternion'] = q
    elif kind < 0.9:
        args['rotation_matrix'] = quaternion_to_matrix(q)
    else:
        args['euler_deg'] = quaternion_to_rpy(*q, degrees=True)
    if rng.random() < 0.1:
        args['free_acceleration_m_per_s2'] = (0.1, -0.1, 0.2)
        args['magnetic_field'] = (0.3, 0.1, -0.9)
        args['temperature_c'] = 31.5
    if rng.random() < 0.03:
        args['extra_items'] = [(0x5042, bytes(rng.randrange(256) for _ in range(24)))]
    return framing.encode_frame(framing.MID_MTDATA2, mtdata2.encode_mtdata2(**args))


def _fix_checksum(frame: bytearray) -> bytearray:
    frame[-1] = framing.checksum(bytes(frame[1:-1]))
    return frame


def _payload_start(frame: bytes) -> int:
    return 6 if len(frame) > 3 and frame[3] == framing.EXTENDED_LENGTH else 4


def _mutate(rng: random.Random, frame: bytes, previous: bytes) -> bytes:
    f = bytearray(frame)
    n = len(f)
    choice = rng.randrange(16)
    if choice == 0:                                   # bit flips anywhere
        for _ in range(rng.randint(1, 3)):
            f[rng.randrange(n)] ^= 1 << rng.randrange(8)
    elif choice == 1:                                 # random bytes anywhere
        for _ in range(rng.randint(1, 4)):
            f[rng.randrange(n)] = rng.randrange(256)
    elif choice == 2:                                 # truncation
        f = f[:rng.randrange(n)]
    elif choice == 3:                                 # wrong length byte
        f[3] = rng.choice((0, 1, f[3] + 1, max(0, f[3] - 1), 0xFE, 0xFF, rng.randrange(256)))
    elif choice == 4:                                 # wrong checksum
        f[-1] ^= rng.randrange(1, 256)
    elif choice in (5, 6, 7):                         # corrupted payload, valid checksum
        start = _payload_start(f)
        for _ in range(rng.randint(1, 3)):
            pos = rng.randrange(start, n - 1)
            if rng.random() < 0.5:
                f[pos] ^= 1 << rng.randrange(8)
            else:
                f[pos] = rng.randrange(256)
        _fix_checksum(f)
    elif choice == 8:                                 # corrupted item header, valid checksum
        payload = bytes(f[_payload_start(f):-1])
        items = list(mtdata2.iter_items(payload))
        k = rng.randrange(len(items))
        out = bytearray()
        for j, (xdi, data) in enumerate(items):
            if j == k:
                what = rng.randrange(3)
                if what == 0:
                    xdi = rng.randrange(0x10000)
                elif what == 1:
                    xdi ^= rng.choice((0x1, 0x2, 0x3, 0x4, 0x8, 0xC))
                else:
                    data = data[:rng.randrange(len(data) + 1)]
            out += struct.pack('>HB', xdi, len(data)) + data
        f = bytearray(framing.encode_frame(framing.MID_MTDATA2, bytes(out)))
    elif choice == 9:                                 # a special value, valid checksum
        payload = bytes(f[_payload_start(f):-1])
        out = bytearray()
        for xdi, data in mtdata2.iter_items(payload):
            kind = xdi & mtdata2.XDI_TYPE_MASK
            if kind in (mtdata2.XDI_ACCELERATION, mtdata2.XDI_RATE_OF_TURN,
                        mtdata2.XDI_QUATERNION, mtdata2.XDI_ROTATION_MATRIX,
                        mtdata2.XDI_EULER_ANGLES) and rng.random() < 0.5:
                precision = xdi & mtdata2.XDI_PRECISION_MASK
                width = mtdata2.PRECISION_BYTES[precision]
                count = len(data) // width
                values = list(mtdata2.decode_reals(data, precision, count))
                values[rng.randrange(count)] = rng.choice(SPECIALS)
                if precision in (mtdata2.FLOAT32, mtdata2.FLOAT64):
                    fmt = '>%d%s' % (count, 'f' if precision == mtdata2.FLOAT32 else 'd')
                    try:
                        data = struct.pack(fmt, *values)
                    except (OverflowError, struct.error):
                        pass
                else:
                    try:
                        data = mtdata2.encode_reals(values, precision)
                    except framing.PayloadError:
                        pass
            out += struct.pack('>HB', xdi, len(data)) + data
        f = bytearray(framing.encode_frame(framing.MID_MTDATA2, bytes(out)))
    elif choice == 10:                                # random MID, random payload
        payload = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 80)))
        f = bytearray(framing.encode_frame(rng.randrange(256), payload))
    elif choice == 11:                                # garbage, maybe with FA FF inside
        garbage = bytearray(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
        if rng.random() < 0.5:
            garbage[rng.randrange(len(garbage))] = framing.PREAMBLE
        f = garbage + f
    elif choice == 12:                                # inserted or deleted bytes
        pos = rng.randrange(n)
        if rng.random() < 0.5:
            f[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 3)))
        else:
            del f[pos:pos + rng.randint(1, 3)]
    elif choice == 13:                                # the previous frame again
        f = bytearray(previous) + f
    elif choice == 14:                                # concatenated, second one corrupted
        g = bytearray(f)
        start = _payload_start(g)
        g[rng.randrange(start, len(g) - 1)] = rng.randrange(256)
        f = f + _fix_checksum(g)
    else:                                             # extended-length frame, random payload
        payload = bytes(rng.randrange(256) for _ in range(rng.randrange(255, 600)))
        f = bytearray(framing.encode_frame(rng.choice((framing.MID_MTDATA2, 0x91)), payload))
        if rng.random() < 0.5:
            f[4] = rng.randrange(256)
    return bytes(f)


class Checker:
    """Checks published Imu messages against the ranges and the truth."""

    def __init__(self, node):
        limits = node.plausibility_limits
        self.acc_limit = limits.spike_acceleration_m_per_s2
        self.rate_limit = limits.spike_rate_rad_per_s
        self.orientation_limit = limits.spike_orientation_rad
        self.tolerance = limits.quaternion_norm_tolerance
        self.history = limits.history
        self.truth: Optional[Truth] = None
        self.published_s: List[float] = []
        self.count = 0
        self.out_of_range = 0
        self.spikes = 0
        self.bad_stamps = 0
        self.examples: List[str] = []

    def _fail(self, kind: str, text: str) -> None:
        if kind == 'range':
            self.out_of_range += 1
        elif kind == 'spike':
            self.spikes += 1
        else:
            self.bad_stamps += 1
        if len(self.examples) < 10:
            self.examples.append(f'{kind}: {text}')

    def check(self, msg, compare: bool = True) -> None:
        """Check one published Imu (``compare``: also against the current truth)."""
        self.count += 1
        q = (msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z)
        w = (msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z)
        a = (msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z)
        if not all(math.isfinite(v) for v in q + w + a):
            self._fail('range', f'non-finite {q} {w} {a}')
            return
        if max(abs(v) for v in a) > IMU_ACCELERATION_RANGE_M_PER_S2:
            self._fail('range', f'acceleration {a}')
        if max(abs(v) for v in w) > IMU_ANGULAR_RATE_RANGE_RAD_PER_S:
            self._fail('range', f'rate {w}')
        orientation = msg.orientation_covariance[0] >= 0.0
        if orientation and abs(math.sqrt(sum(v * v for v in q)) - 1.0) > self.tolerance:
            self._fail('range', f'quaternion {q}')
        truth = self.truth
        if not compare or truth is None:
            return                     # the probe: received late on a busy machine
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        if abs(stamp - time.time()) > 5.0:
            self._fail('stamp', f'stamp {stamp:.3f} at {time.time():.3f}')
        if msg.linear_acceleration_covariance[0] >= 0.0 and max(
                abs(x - y) for x, y in zip(a, truth.accel)) > self.acc_limit:
            self._fail('spike', f'acceleration {a} vs {truth.accel}')
        if msg.angular_velocity_covariance[0] >= 0.0 and max(
                abs(x - y) for x, y in zip(w, truth.rates)) > self.rate_limit:
            self._fail('spike', f'rate {w} vs {truth.rates}')
        now = time.monotonic()
        self.published_s.append(now)
        del self.published_s[:-(self.history + 2)]
        if orientation:
            dot = abs(sum(x * y for x, y in zip(q, truth.quaternion)))
            angle = 2.0 * math.acos(min(1.0, dot))
            # The driver's own limit: its history spans at most the last few publishes, the
            # sample's rate passed the rate test (so within 3 limits of the true norm).
            span = min(1.0, now - self.published_s[0])
            true_rate = math.sqrt(sum(v * v for v in truth.rates))
            limit = self.orientation_limit + (true_rate + 3.0 * self.rate_limit) * span
            if angle > limit + 0.01:
                self._fail('spike', f'orientation {angle:.4f} rad from the truth '
                                    f'(limit {limit:.4f} rad)')


def run(cases: int, seed: int, context=None, probe: bool = True,
        reconfigure_every: int = 1000) -> dict:
    """
    Feed ``cases`` fuzz cases through a driver node; return the counts.

    :param cases: number of cases (each one or more frames)
    :param seed: random seed (the run is deterministic for a seed)
    :param context: an initialised rclpy Context (None: a new one, shut down at the end)
    :param probe: also receive and check the messages over DDS with a probe subscription
    :param reconfigure_every: change ``rate_hz`` live every this many cases, so the
        configuration handshake runs while the fuzz bytes arrive (0: the node only reads,
        ``configure_device`` false)
    :returns: dict with ``cases``, ``exceptions`` (count), ``out_of_range``, ``spikes``,
        ``bad_stamps``, ``published``, ``received``, ``rejected`` (per rule),
        ``examples`` and ``seconds``
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    from bitnaza_drivers.imu.mti300_node import Mti300DriverNode
    from bitnaza_msgs_py import contract
    from bitnaza_msgs_py.in_process import LinkedPublisher
    from bitnaza_msgs_py.node_tools import make_executor

    own_context = context is None
    if own_context:
        context = Context()
        rclpy.init(context=context)
    rng = random.Random(seed)
    port = FuzzPort(device=reconfigure_every > 0)
    exceptions: List[str] = []
    started = time.monotonic()
    node = Mti300DriverNode(
        port=port, port_factory=lambda path, baud: port, context=context,
        parameter_overrides=[Parameter('port', value='/fuzz/ttyMTi300'),
                             Parameter('configure_device', value=reconfigure_every > 0),
                             Parameter('read_timeout_s', value=60.0),
                             Parameter('reconnect_backoff_min_s', value=0.0),
                             Parameter('reconnect_backoff_max_s', value=0.0),
                             Parameter('autostart', value=False)])
    # A managed node: the fuzz calls poll() without spinning, so it drives the lifecycle
    # itself (the fake port answers the handshake at once).
    node.trigger_configure()
    node.trigger_activate()
    # The fuzz makes the node warn a lot, and log ERROR for random device errors. Logger
    # levels are per process and name: put it back afterwards.
    log_level = node.get_logger().get_effective_level()
    node.get_logger().set_level(50)
    checker = Checker(node)
    remote = Checker(node)
    # Every message is checked against the truth of its case as it is published (DDS may
    # drop some on the way to the probe): the node's /imu/data publisher is linked, so the
    # checker connects to it like an in-process subscriber.
    (imu_pub,) = [pub for pub in node.publishers if pub.topic_name == contract.IMU_DATA.name
                  and isinstance(pub, LinkedPublisher)]
    imu_pub.connect(checker.check)
    executor = make_executor('events', context=context)
    executor.add_node(node)
    probe_node = None
    if probe:
        probe_node = rclpy.create_node('fuzz_probe', context=context)
        qos = QoSProfile(depth=10000, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.BEST_EFFORT)

        def on_imu(msg) -> None:
            try:
                remote.check(msg, compare=False)
            except Exception as exc:     # a checker bug must show, not stop the run
                exceptions.append(f'probe: {exc!r}')
        probe_node.create_subscription(Imu, '/imu/data', on_imu, qos)
        executor.add_node(probe_node)
        deadline = time.monotonic() + 10.0
        while node.count_subscribers('/imu/data') == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    previous = b''
    try:
        for i in range(cases):
            truth = Truth(i)
            checker.truth = truth
            frame = _frame(rng, i, truth)
            data = frame if rng.random() < 0.4 else _mutate(rng, frame, previous)
            previous = frame
            if reconfigure_every and i % reconfigure_every == reconfigure_every - 1:
                rate = 40 if node.params.values['rate_hz'] == 20 else 20
                results = node.set_parameters([Parameter('rate_hz', value=rate)])
                if not results[0].successful:
                    exceptions.append(f'case {i}: rate_hz {rate} refused: {results[0].reason}')
            port.queue(data)
            try:
                node.poll()
            except Exception as exc:     # what the fuzz looks for
                exceptions.append(f'case {i}: {exc!r}')
                if len(exceptions) > 100:
                    break
            if probe and i % 50 == 49:
                for _ in range(200):
                    before = remote.count
                    executor.spin_once(timeout_sec=0.0)
                    if remote.count == before:
                        break
        if probe:
            deadline = time.monotonic() + 2.0
            while remote.count < checker.count and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
        checks = node.plausibility_counters
        parser = node.diagnostics_values()
        report = dict(
            cases=cases, exceptions=len(exceptions),
            out_of_range=checker.out_of_range + remote.out_of_range,
            spikes=checker.spikes, bad_stamps=checker.bad_stamps + remote.bad_stamps,
            published=checker.count, received=remote.count,
            frames=parser['frames'], checksum_failures=parser['checksum_failures'],
            decode_errors=node.counters['decode_errors'],
            rejected={rule: n for rule, n in checks.items() if rule != 'accepted'},
            reconnects=node.counters['reconnects'],
            configuration_failures=node.counters['configuration_failures'],
            handshakes_completed=port.measurement_acks,
            examples=exceptions[:10] + checker.examples + remote.examples,
            seconds=round(time.monotonic() - started, 1))
    finally:
        node.get_logger().set_level(log_level)
        executor.shutdown()
        node.destroy_node()
        if probe_node is not None:
            probe_node.destroy_node()
        if own_context:
            rclpy.try_shutdown(context=context)
    return report


def main(argv=None) -> int:
    """Run the fuzzer from the command line; exit 1 on any exception or bad value."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--cases', type=int, default=100000)
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--domain', type=int, default=int(os.environ.get('ROS_DOMAIN_ID',
                                                                         '56')),
                        help='ROS_DOMAIN_ID of the run (DDS on loopback)')
    parser.add_argument('--no-probe', action='store_true',
                        help='check at the publisher only (no DDS subscription)')
    opts = parser.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(opts.domain)
    report = run(opts.cases, opts.seed, probe=not opts.no_probe)
    for key, value in report.items():
        print(f'{key}: {value}')
    bad = report['exceptions'] or report['out_of_range'] or report['spikes'] \
        or report['bad_stamps']
    return 1 if bad else 0


if __name__ == '__main__':
    raise SystemExit(main())
