#!/usr/bin/env python3
"""
Load run (``make load``): the 250 Hz graph for 60 s while busy loops keep every core busy.

Starts one busy-loop process per core (``python -c 'while True: pass'``, killed after), then
runs the graph on the mock robot with :mod:`soak` (``bringup`` in one process by default,
``--mode split`` for one process per node) and prints its overruns (the mock's late ticks),
the force-sample-to-command latency and every stop. Two runs:

* ``sim``: the mock is the graph's clock (``/clock``, one fixed physics step per tick) and
  every node uses sim time; a starved process slows simulated time instead of starving the
  controllers, so no stop may latch: this run decides the exit code;
* ``wall`` (``--clock both``): the same on the wall clock, reported as measured (under full
  load a stale-data stop there is the honest figure of a starved machine, not a pass/fail).

``python scripts/load_run.py [--duration-s 60] [--busy N] [--clock sim|wall|both]``.
Exit code 0 when the sim-time run (or the only run) latched no stop and every process ended
with exit code 0.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import soak  # noqa: E402  (the script next to this one)


def main(argv=None) -> int:
    """Run the load test; return 0 when the deciding run latched no stop."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--duration-s', type=float, default=60.0)
    parser.add_argument('--warmup-s', type=float, default=10.0)
    parser.add_argument('--busy', type=int, default=os.cpu_count() or 2,
                        help='busy-loop processes (default: one per core)')
    parser.add_argument('--clock', choices=['sim', 'wall', 'both'], default='both')
    parser.add_argument('--mode', choices=['single', 'split'], default='single')
    parser.add_argument('--domain', type=int,
                        default=int(os.environ.get('LOAD_DOMAIN_ID', 69)))
    parser.add_argument('--from-source', action='store_true')
    parser.add_argument('--json', default='')
    args = parser.parse_args(argv)
    clocks = ['sim', 'wall'] if args.clock == 'both' else [args.clock]
    codes = {}
    for clock in clocks:
        options = ['--mode', args.mode, '--duration-s', str(args.duration_s),
                   '--warmup-s', str(args.warmup_s), '--busy', str(args.busy),
                   '--domain', str(args.domain), '--title', f'load {clock}',
                   # Under full load overruns are what is measured, not a target; memory
                   # is the soak's business.
                   '--max-late-percent', '100', '--max-rss-growth-mb', '50']
        if clock == 'sim':
            options.append('--sim-time')
        if args.from_source:
            options.append('--from-source')
        if args.json:
            root, ext = os.path.splitext(args.json)
            options += ['--json', f'{root}_{clock}{ext or ".json"}']
        codes[clock] = soak.main(options)
    deciding = 'sim' if 'sim' in codes else clocks[0]
    for clock, code in codes.items():
        role = 'decides' if clock == deciding else 'reported only'
        print(f'[load] {clock} clock: {"no stop" if code == 0 else "STOP or failure"} '
              f'({role})', flush=True)
    return codes[deciding]


if __name__ == '__main__':
    sys.exit(main())
