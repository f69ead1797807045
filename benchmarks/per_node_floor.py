#!/usr/bin/env python3
"""
The floor of the force loop with one process per node: the loop's messages and nothing else.

Eight processes stand for the graph of the README's deployment (a driver, a planner, six
controllers; the IMU driver's 20 Hz left out) and exchange exactly the force loop's
messages per cycle, with empty callbacks: the driver publishes ``/legs/force`` (to the
planner and the six controllers) and ``/legs/cylinder_state`` (to the planner) every
period; the planner answers each force sample with ``/legs/force_desired`` (to the six
controllers); each controller answers each force sample with its command (to the driver).
Same QoS as the contract, same JointState messages, each process on rclpy's EventsExecutor
spun with ``spin_once`` as the nodes spin. Per mode it prints the CPU of every process and
the time from the force publish to the sixth command in the driver (the "loop force ->
intake" of ``bench_wire_latency``).

``--mode message``: every message built and taken as a Python JointState (the suite before
its JointState topics went to their wire form). ``--mode raw``: published as bytes and taken
with ``raw=True`` (what the suite does now, minus the 2 to 5 us of decoding). No control
work at all is done: a real graph costs this plus its own work.

``python benchmarks/per_node_floor.py [--duration-s 15] [--rate-hz 250] [--mode message raw]
[--priority 0]`` (DDS on loopback, ``ROS_DOMAIN_ID`` 55 unless set; ``--priority`` runs every
process at SCHED_FIFO, as the driver's ``cycle_thread_priority`` runs the driver).
"""
import argparse
import json
import os
import subprocess
import sys
import time

ROLES = ['planner'] + [f'controller_{leg}' for leg in range(1, 7)]
WARMUP_S = 3.0


def run_role(role: str, mode: str, rate_hz: float, duration_s: float,
             priority: int = 0) -> dict:
    """Run one process's part; return its CPU and (driver) the loop's latencies."""
    if priority:
        # Before rclpy starts its threads: Fast DDS's receive threads inherit it.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    import rclpy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from bitnaza_msgs_py import contract, messages
    from bitnaza_msgs_py.node_tools import make_executor
    from bitnaza_msgs_py.qos import qos_for
    raw = mode == 'raw'
    rclpy.init()
    node = rclpy.create_node(f'floor_{role}')
    executor = make_executor('events')
    executor.add_node(node)
    clock = node.get_clock()

    def publisher(topic, spec):
        return node.create_publisher(JointState, topic, qos_for(spec))

    def subscribe(topic, spec, callback):
        node.create_subscription(JointState, topic, callback, qos_for(spec), raw=raw)

    def sender(pub, build):
        # Bytes as the suite's encoder gives them, or a new message per publish as rclpy's
        # message path needs (the stamp changes every time).
        template = serialize_message(build(clock.now().to_msg()))
        if raw:
            return lambda: pub.publish(template)
        return lambda: pub.publish(build(clock.now().to_msg()))

    latencies = []
    if role == 'driver':
        force = sender(publisher(contract.LEGS_FORCE.name, contract.LEGS_FORCE),
                       lambda s: messages.build_leg_forces(s, [700.0] * 6))
        state = sender(publisher(contract.LEGS_CYLINDER_STATE.name,
                                 contract.LEGS_CYLINDER_STATE),
                       lambda s: messages.build_cylinder_state(s, [0.1] * 6, [0.0] * 6))
        cycle = {'start': 0.0, 'commands': 0}

        def on_command(_msg):
            cycle['commands'] += 1
            if cycle['commands'] == 6:
                latencies.append(time.perf_counter() - cycle['start'])

        for leg in contract.LEG_NUMBERS:
            subscribe(contract.cylinder_command_topic(leg), contract.CYLINDER_COMMAND,
                      on_command)

        def on_tick():
            cycle['start'], cycle['commands'] = time.perf_counter(), 0
            force()
            state()
        node.create_timer(1.0 / rate_hz, on_tick)
    elif role == 'planner':
        desired = sender(publisher(contract.LEGS_FORCE_DESIRED.name,
                                   contract.LEGS_FORCE_DESIRED),
                         lambda s: messages.build_leg_forces(s, [700.0] * 6))
        subscribe(contract.LEGS_FORCE.name, contract.LEGS_FORCE, lambda _m: desired())
        subscribe(contract.LEGS_CYLINDER_STATE.name, contract.LEGS_CYLINDER_STATE,
                  lambda _m: None)
    else:
        leg = int(role.rsplit('_', 1)[1])
        command = sender(publisher(contract.cylinder_command_topic(leg),
                                   contract.CYLINDER_COMMAND),
                         lambda s: messages.build_cylinder_command(s, leg, 0.0))
        subscribe(contract.LEGS_FORCE.name, contract.LEGS_FORCE, lambda _m: command())
        subscribe(contract.LEGS_FORCE_DESIRED.name, contract.LEGS_FORCE_DESIRED,
                  lambda _m: None)
    start = time.monotonic()
    measured = None
    while time.monotonic() - start < duration_s:
        executor.spin_once(timeout_sec=0.05)
        if measured is None and time.monotonic() - start > WARMUP_S:
            measured = (time.monotonic(), time.process_time())
            latencies.clear()
    wall_s = time.monotonic() - measured[0]
    out = {'role': role, 'cpu_percent': 100.0 * (time.process_time() - measured[1]) / wall_s}
    if role == 'driver':
        out['cycles'] = int(round(wall_s * rate_hz))
        out['latencies_s'] = latencies
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    return out


def percentile(values, q: float) -> float:
    """Return the q-quantile (0..1) of ``values`` (nearest rank)."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def run_mode(mode: str, rate_hz: float, duration_s: float, priority: int = 0) -> dict:
    """Start the seven answering processes, then the driver; return every process's figures."""
    argv = [sys.executable, os.path.abspath(__file__), '--mode', mode, '--rate-hz',
            str(rate_hz), '--priority', str(priority)]
    others = [subprocess.Popen(argv + ['--role', role, '--duration-s', str(duration_s + 2.0)],
                               stdout=subprocess.PIPE, text=True) for role in ROLES]
    time.sleep(1.5)                 # discovery: the driver's first sample finds everyone
    driver = subprocess.run(argv + ['--role', 'driver', '--duration-s', str(duration_s)],
                            stdout=subprocess.PIPE, text=True, check=True)
    results = [json.loads(driver.stdout.strip().splitlines()[-1])]
    for proc in others:
        out, _ = proc.communicate(timeout=60.0)
        if proc.returncode != 0:
            raise RuntimeError(f'a process of the floor failed with {proc.returncode}')
        results.append(json.loads(out.strip().splitlines()[-1]))
    return {'mode': mode, 'processes': results}


def report(result: dict) -> str:
    """Return one table row of a mode's figures."""
    driver = result['processes'][0]
    latencies = driver['latencies_s']
    cpu = {p['role']: p['cpu_percent'] for p in result['processes']}
    controllers = [cpu[r] for r in ROLES[1:]]
    complete = 100.0 * len(latencies) / max(1, driver['cycles'])
    return (f"| {result['mode']} | {sum(cpu.values()):.0f} | {cpu['driver']:.1f} | "
            f"{cpu['planner']:.1f} | {min(controllers):.1f} to {max(controllers):.1f} | "
            f'{1e3 * percentile(latencies, 0.5):.2f} / {1e3 * percentile(latencies, 0.99):.2f}'
            f' / {1e3 * max(latencies):.2f} | {complete:.1f} % |')


def main(argv=None) -> int:
    """Run each mode and print its row; with ``--role``, be one process of a run."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--duration-s', type=float, default=15.0)
    parser.add_argument('--rate-hz', type=float, default=250.0)
    parser.add_argument('--mode', nargs='+', choices=['message', 'raw'],
                        default=['message', 'raw'])
    parser.add_argument('--priority', type=int, default=0,
                        help='SCHED_FIFO priority of every process (0: normal)')
    parser.add_argument('--role', default='', help=argparse.SUPPRESS)
    opts = parser.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', '55')
    if opts.role:
        print(json.dumps(run_role(opts.role, opts.mode[0], opts.rate_hz, opts.duration_s,
                                  opts.priority)))
        return 0
    if opts.duration_s <= WARMUP_S:
        parser.error(f'--duration-s must be above the {WARMUP_S:.0f} s warm-up')
    print(f"per-node floor: 8 processes, the loop's messages at {opts.rate_hz:g} Hz, empty "
          f'callbacks, {opts.duration_s - WARMUP_S:g} s measured'
          + (f', SCHED_FIFO {opts.priority}' if opts.priority else ''))
    print('| mode | CPU of all [% of a core] | driver | planner | each controller | '
          'force publish -> sixth command p50 / p99 / max [ms] | cycles with all six |')
    print('|---|---|---|---|---|---|---|')
    for mode in opts.mode:
        print(report(run_mode(mode, opts.rate_hz, opts.duration_s, opts.priority)),
              flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
