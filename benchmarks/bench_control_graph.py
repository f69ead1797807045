"""
Benchmark of the funnel force loop: the core step cost and the ROS graph of six legs.

Part 1 times ``FunnelController.step`` (microseconds per sample). Part 2 runs, in ONE
process on ONE executor, six ``FunnelControllerNode`` (/leg_1 .. /leg_6), a force-sample
publisher (a timer at the rate under test publishing /legs/force stamped with the clock),
a desired-force publisher (50 Hz) and a command probe subscribing the six
/leg_i/cylinder_command topics. Latency = probe receive time - the force sample's stamp
(the command carries it), over every command; "all six" is per sample the latest of the
six. CPU = process CPU time / wall time of the whole graph (controllers, publisher and
probe together). SingleThreadedExecutor and EventsExecutor at 100, 250, 500 Hz.

``python benchmarks/bench_control_graph.py [--duration-s 5]`` (DDS on loopback, domain 63).
"""
import argparse
import os
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = os.environ.get('BENCH_ROS_DOMAIN_ID', '63')

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
for _pkg in ('bitnaza_msgs_py', 'bitnaza_posture'):
    _path = os.path.join(TOP, 'src', _pkg)
    if _path not in sys.path:
        sys.path.insert(0, _path)

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from bitnaza_msgs_py import contract, robot  # noqa: E402
from bitnaza_msgs_py.messages import build_leg_forces  # noqa: E402
from bitnaza_msgs_py.node_tools import make_executor  # noqa: E402
from bitnaza_msgs_py.qos import qos_for  # noqa: E402
from bitnaza_posture.funnel import FunnelController, FunnelParameters  # noqa: E402
from bitnaza_posture.funnel_controller_node import FunnelControllerNode  # noqa: E402


def bench_core(samples: int = 200_000) -> float:
    """Return the mean cost of one controller step [us]."""
    ctrl = FunnelController(FunnelParameters())
    ctrl.reset(0.0, 712.86, 712.86)
    errors = np.random.default_rng(0).normal(0.0, 60.0, samples).tolist()
    step = ctrl.step
    start = time.perf_counter()
    for i, e in enumerate(errors):
        step(i * 0.004, 712.86 + e, 712.86)
    return (time.perf_counter() - start) / samples * 1e6


def bench_graph(executor_kind: str, rate_hz: float, duration_s: float,
                warmup_s: float = 1.0) -> dict:
    """Run the six-leg graph; return latency percentiles [ms] and CPU share."""
    context = Context()
    rclpy.init(context=context)
    nodes = []
    try:
        for leg in contract.LEG_NUMBERS:
            nodes.append(FunnelControllerNode(
                context=context, namespace=contract.leg_namespace(leg),
                parameter_overrides=[Parameter('leg', value=leg),
                                     Parameter('watchdog_timeout_s', value=0.5)]))
        source = rclpy.create_node('bench_source', context=context)
        probe = rclpy.create_node('bench_probe', context=context)
        nodes += [source, probe]
        force_pub = source.create_publisher(JointState, contract.LEGS_FORCE.name,
                                            qos_for(contract.LEGS_FORCE))
        desired_pub = source.create_publisher(JointState, contract.LEGS_FORCE_DESIRED.name,
                                              qos_for(contract.LEGS_FORCE_DESIRED))
        clock = source.get_clock()
        rng = np.random.default_rng(1)
        state = {'recording': False, 'latency_ns': [], 'per_sample': {}, 'published': 0}

        def publish_force():
            now = clock.now()
            forces = (robot.STATIC_LEG_FORCE_N + rng.normal(0.0, 30.0, 6)).tolist()
            force_pub.publish(build_leg_forces(now.to_msg(), forces))
            if state['recording']:
                state['published'] += 1

        def publish_desired():
            desired_pub.publish(build_leg_forces(clock.now().to_msg(),
                                                 [robot.STATIC_LEG_FORCE_N] * 6))

        def on_command(msg):
            if not state['recording']:
                return
            now_ns = clock.now().nanoseconds
            stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            latency = now_ns - stamp_ns
            state['latency_ns'].append(latency)
            per = state['per_sample']
            per[stamp_ns] = max(per.get(stamp_ns, 0), latency)

        for leg in contract.LEG_NUMBERS:
            probe.create_subscription(JointState, contract.cylinder_command_topic(leg),
                                      on_command, qos_for(contract.CYLINDER_COMMAND))
        source.create_timer(1.0 / rate_hz, publish_force)
        source.create_timer(1.0 / 50.0, publish_desired)
        executor = make_executor(executor_kind, context=context)
        for node in nodes:
            executor.add_node(node)
        end = time.monotonic() + warmup_s
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        state['recording'] = True
        cpu0, wall0 = time.process_time(), time.monotonic()
        end = wall0 + duration_s
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        state['recording'] = False
        executor.shutdown()
        lat = np.array(state['latency_ns'], dtype=float) * 1e-6
        all_six = np.array(list(state['per_sample'].values()), dtype=float) * 1e-6
        return {
            'executor': executor_kind, 'rate_hz': rate_hz,
            'achieved_hz': state['published'] / wall,
            'commands': int(lat.size),
            'p50_ms': float(np.percentile(lat, 50)) if lat.size else float('nan'),
            'p99_ms': float(np.percentile(lat, 99)) if lat.size else float('nan'),
            'all6_p99_ms': float(np.percentile(all_six, 99)) if all_six.size else float('nan'),
            'cpu_share': cpu / wall,
        }
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def main(argv=None) -> int:
    """Run both parts and print the table."""
    parser = argparse.ArgumentParser(description='six-leg funnel control graph benchmark')
    parser.add_argument('--duration-s', type=float, default=5.0)
    parser.add_argument('--rates', type=float, nargs='+', default=[100.0, 250.0, 500.0])
    parser.add_argument('--executors', nargs='+', default=['single', 'events'])
    args = parser.parse_args(argv)
    print(f'core FunnelController.step: {bench_core():.2f} us per sample')
    print('graph: 6 controllers + force publisher + desired publisher + probe, one process, '
          'one executor')
    header = (f'{"executor":>8} {"rate Hz":>8} {"got Hz":>7} {"cmds":>6} {"p50 ms":>7} '
              f'{"p99 ms":>7} {"all6 p99":>8} {"CPU":>6}')
    print(header)
    print('-' * len(header))
    for rate in args.rates:
        for kind in args.executors:
            r = bench_graph(kind, rate, args.duration_s)
            print(f'{r["executor"]:>8} {r["rate_hz"]:>8.0f} {r["achieved_hz"]:>7.1f} '
                  f'{r["commands"]:>6d} {r["p50_ms"]:>7.3f} {r["p99_ms"]:>7.3f} '
                  f'{r["all6_p99_ms"]:>8.3f} {r["cpu_share"] * 100:>5.1f}%', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
