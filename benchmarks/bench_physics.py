#!/usr/bin/env python3
"""
Real-time factor of the mock robot's physics at the force-loop rate.

Steps :class:`bitnaza_drivers.mock.physics.RobotSimulator` across each course at 250 Hz with a
trivial controller (a proportional force loop per leg on the noisy force samples, with a
20 Hz IMU sample), and prints simulated seconds per wall second. Target: >= 20x.

    python benchmarks/bench_physics.py [--rate-hz 250] [--courses flat parallel ...]
"""
import argparse
import os
import sys
import time

# No ROS here, but keep the rule of every benchmark: DDS on loopback, a domain of its own.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = '67'
TOP = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _pkg in ('bitnaza_msgs_py', 'bitnaza_drivers'):
    sys.path.insert(0, os.path.join(TOP, 'src', _pkg))

import numpy as np  # noqa: E402

from bitnaza_drivers.mock.courses import COURSE_NAMES, load_course  # noqa: E402
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters  # noqa: E402
from bitnaza_drivers.mock.sensor_models import RateGate  # noqa: E402

STATIC_N = 712.86
GAIN_M_PER_S_PER_N = 5000.0 / 36000.0 / 400.0      # u = e / 400 N, v = k_p u / K


def run(course_name: str, rate_hz: float, max_substep_s: float, seed: int = 0) -> dict:
    """Cross one course; return timing and the angle ranges."""
    sim = RobotSimulator(SimulationParameters(max_substep_s=max_substep_s),
                         load_course(course_name), seed=seed)
    dt_s = 1.0 / rate_hz
    imu = RateGate(20.0)
    commands = np.zeros(6)
    roll, pitch = [], []
    duration_s = sim.course_duration_s()
    start = time.perf_counter()
    while sim.time_s < duration_s:
        forces = sim.force_sample()
        np.multiply(np.nan_to_num(STATIC_N - forces), GAIN_M_PER_S_PER_N, out=commands)
        sim.step(dt_s, commands)
        if imu.due(sim.time_s):
            sample = sim.imu_sample()
            roll.append(sample.roll_rad)
            pitch.append(sample.pitch_rad)
    wall_s = time.perf_counter() - start
    return dict(course=course_name, sim_s=sim.time_s, wall_s=wall_s,
                factor=sim.time_s / wall_s, roll_deg=np.degrees(np.ptp(roll)),
                pitch_deg=np.degrees(np.ptp(pitch)))


def main() -> int:
    """Print the real-time factor of every course; exit 1 below the target."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--rate-hz', type=float, default=250.0)
    parser.add_argument('--max-substep-s', type=float, default=0.004)
    parser.add_argument('--courses', nargs='*', default=list(COURSE_NAMES))
    parser.add_argument('--target', type=float, default=20.0)
    args = parser.parse_args()
    worst = float('inf')
    print(f'{"course":10s} {"sim [s]":>8s} {"wall [s]":>8s} {"x real time":>11s} '
          f'{"roll [deg]":>10s} {"pitch [deg]":>11s}')
    for name in args.courses:
        r = run(name, args.rate_hz, args.max_substep_s)
        worst = min(worst, r['factor'])
        print(f'{r["course"]:10s} {r["sim_s"]:8.2f} {r["wall_s"]:8.3f} {r["factor"]:11.1f} '
              f'{r["roll_deg"]:10.3f} {r["pitch_deg"]:11.3f}')
    print(f'slowest: {worst:.1f}x real time (target {args.target:.0f}x)')
    return 0 if worst >= args.target else 1


if __name__ == '__main__':
    raise SystemExit(main())
