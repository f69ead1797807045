#!/usr/bin/env python3
"""
Random parameter sets through every node's real parameter services, on the running graph.

Bringup's graph runs in this process on the mock robot (funnel controllers, then the
impedance baseline, then the wire face with the real ``mti300_driver`` and
``leg_can_driver`` over their emulators), so every node computes real commands while its
parameters are fuzzed. A probe subscribes to every command topic and ``/legs/force_desired``
and counts every value that is non-finite, faster than the cylinders' top speed, or a desired
force outside the load cells' range. Prints cases, exceptions and out-of-range values per
node; both must be 0. ``run(cases, seed)`` is what ``scripts/fuzz.py`` and the tests call.
"""
import argparse
import math
import os
import re
import sys
import time
from typing import Dict, List

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'      # DDS stays on loopback
os.environ.setdefault('ROS_DOMAIN_ID', '68')

import rclpy  # noqa: E402  (after the DDS environment)
from rclpy.context import Context  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from bitnaza_msgs_py import contract  # noqa: E402
from bitnaza_msgs_py.param_fuzz import fuzz_parameters  # noqa: E402
from bitnaza_msgs_py.qos import qos_for  # noqa: E402
from bitnaza_msgs_py.robot import CYLINDER_TOP_SPEED_M_PER_S, FORCE_SENSOR_RANGE_N  # noqa: E402

GRAPHS = (('mock', 'funnel'), ('mock', 'impedance'), ('mock_wire', 'funnel'))
VELOCITY_TOLERANCE_M_PER_S = 1e-9


class CommandWatch:
    """Counts every published command and desired force, and the implausible ones."""

    def __init__(self, node) -> None:
        self.commands = 0
        self.desired = 0
        self.bad: List[str] = []
        for leg in contract.LEG_NUMBERS:
            node.create_subscription(JointState, contract.cylinder_command_topic(leg),
                                     lambda msg, leg=leg: self._command(leg, msg),
                                     qos_for(contract.CYLINDER_COMMAND))
        node.create_subscription(JointState, contract.LEGS_FORCE_DESIRED.name, self._desired,
                                 qos_for(contract.LEGS_FORCE_DESIRED))

    def _command(self, leg: int, msg: JointState) -> None:
        self.commands += 1
        for v in msg.velocity:
            if not math.isfinite(v) or abs(v) > CYLINDER_TOP_SPEED_M_PER_S \
                    + VELOCITY_TOLERANCE_M_PER_S:
                self.bad.append(f'leg_{leg} command {v!r} m/s')

    def _desired(self, msg: JointState) -> None:
        self.desired += 1
        for f in msg.effort:
            if not math.isfinite(f) or not FORCE_SENSOR_RANGE_N[0] <= f <= FORCE_SENSOR_RANGE_N[1]:
                self.bad.append(f'desired force {f!r} N')

    def check(self):
        """Return the first new implausible value, or None."""
        if self.bad:
            first = self.bad[0]
            self.bad.clear()
            return first
        return None


def run(cases: int = 100, seed: int = 1, graphs=GRAPHS, verbose: bool = False) -> Dict:
    """Fuzz every node of each graph with ``cases`` sets; return the totals and per node."""
    from bitnaza_posture.system.bringup import BringupSession
    totals = dict(cases=0, exceptions=0, out_of_range=0, unanswered=0, accepted=0,
                  commands=0, nodes={})
    for g, (hardware, controller) in enumerate(graphs):
        context = Context()
        rclpy.init(context=context, domain_id=int(os.environ['ROS_DOMAIN_ID']))
        session = None
        try:
            session = BringupSession(context, [
                Parameter('hardware', value=hardware), Parameter('controller', value=controller),
                Parameter('course', value='rough'), Parameter('progress_period_s', value=0.0)])
            watch = CommandWatch(session.bringup)
            session.spin_for(20.0, until=lambda: session.bringup.enabled)
            for k, node in enumerate(session.nodes):
                name = node.get_fully_qualified_name()
                if re.match(r'/leg_[2-9]/', name):
                    continue        # leg_1's controller stands for the six (same code)
                before = watch.commands
                t0 = time.monotonic()
                report = fuzz_parameters(session.executor, node, cases=cases,
                                         seed=seed * 1000 + g * 100 + k, check=watch.check,
                                         settle_s=0.01)
                out_of_range = sum('m/s' in f or ' N' in f for f in report.failures)
                key = f'{name} ({hardware}, {controller})'
                totals['nodes'][key] = dict(
                    cases=report.cases, accepted=report.accepted, rejected=report.rejected,
                    exceptions=len(report.exceptions), out_of_range=out_of_range,
                    unanswered=report.unanswered, commands=watch.commands - before,
                    seconds=time.monotonic() - t0)
                totals['cases'] += report.cases
                totals['exceptions'] += len(report.exceptions)
                totals['out_of_range'] += out_of_range
                totals['unanswered'] += report.unanswered
                totals['accepted'] += report.accepted
                totals['commands'] += watch.commands - before
                if verbose:
                    for text in report.exceptions[:3] + report.failures[:3]:
                        print(f'  {key}: {text}', flush=True)
        finally:
            if session is not None:
                session.close()
            rclpy.try_shutdown(context=context)
    return totals


def main(argv=None) -> int:
    """Command line: ``python scripts/fuzz_params.py --cases 200 --seed 1``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--cases', type=int, default=200, help='sets per node')
    parser.add_argument('--seed', type=int, default=1)
    args = parser.parse_args(argv)
    totals = run(args.cases, args.seed, verbose=True)
    for key, row in totals['nodes'].items():
        print(f"{key:58s} {row['cases']:5d} cases {row['accepted']:5d} accepted "
              f"{row['exceptions']:3d} exceptions {row['out_of_range']:3d} out of range "
              f"{row['unanswered']:3d} unanswered {row['commands']:6d} commands seen", flush=True)
    print(f"parameters: {totals['cases']} cases, {totals['exceptions']} exceptions, "
          f"{totals['out_of_range']} out of range, {totals['unanswered']} unanswered")
    return 0 if totals['exceptions'] == totals['out_of_range'] == totals['unanswered'] == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
