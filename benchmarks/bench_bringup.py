#!/usr/bin/env python3
"""
Benchmark: the simulation's real-time factor and the bringup's CPU use (figures, no asserts).

1. Fast path: the nine experiments (``bitnaza_posture.system.experiments.run_fast``) stepped
   without DDS; prints simulated seconds per wall second (target: >= 20x, all nine under a minute).
2. Real-time path: ``bringup`` on the mock robot (mock physics, planner, six funnel
   controllers in one process) for a fixed time; prints the process CPU as a share of one
   core and the force-loop rate reached.
DDS stays on loopback with its own domain (66).
"""
import argparse
import os
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = '66'


def bench_fast_path() -> None:
    """Print the fast path's real-time factor over the nine experiments."""
    from bitnaza_posture.system.experiments import run_fast
    wall0 = time.perf_counter()
    runs = run_fast()
    wall = time.perf_counter() - wall0
    simulated = sum(float(r.time_s[-1]) for r in runs.values())
    print(f'fast path: nine experiments, {simulated:.0f} s simulated in {wall:.1f} s wall '
          f'= {simulated / wall:.1f}x real time')
    for test, run in runs.items():
        print(f'  test {test}: {run.name:8s} {run.controller:9s} {run.course:9s} '
              f'{run.summary()["real_time_factor"]:5.1f}x')


def bench_bringup(duration_s: float, executor: str) -> None:
    """Print the bringup's CPU share and force-loop rate over ``duration_s``."""
    import rclpy
    from rclpy.parameter import Parameter

    from bitnaza_posture.system.bringup import BringupSession
    rclpy.init()
    session = BringupSession(parameter_overrides=[
        Parameter('course', value='parallel'), Parameter('duration_s', value=duration_s),
        Parameter('progress_period_s', value=0.0), Parameter('executor', value=executor)])
    session.spin_for(duration_s)
    s = session.summary()
    session.close()
    rclpy.try_shutdown()
    rate = s['force_samples'] / s['wall_time_s']
    print(f'bringup ({executor} executor): {len(session.nodes) + 1} nodes, '
          f'{s["cpu_fraction_of_one_core"] * 100:.0f} % of one core '
          f'over {s["wall_time_s"]:.0f} s, '
          f'/legs/force at {rate:.0f} Hz (target 250)')


def main() -> None:
    """Run both benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--duration-s', type=float, default=10.0)
    parser.add_argument('--executors', default='events,single')
    args = parser.parse_args()
    bench_fast_path()
    for executor in args.executors.split(','):
        bench_bringup(args.duration_s, executor)


if __name__ == '__main__':
    main()
