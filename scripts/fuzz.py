#!/usr/bin/env python3
"""
``make fuzz``: mutated Xbus frames, malformed CAN frames and random parameter sets.

Runs ``fuzz_xbus`` (Xbus frames through the ``mti300_driver`` node), ``fuzz_can``
(malformed frames through ``LegCanMaster`` with live emulated drives) and ``fuzz_params``
(random sets through every node's parameter services on the running graph), prints the
cases, the exceptions and the values published out of range of each, and exits 1 unless
both are 0 everywhere. ``--quick`` is the seeded slice CI runs (test/test_fuzz.py).
"""
import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

FULL = dict(xbus=100_000, can=10_000, params=200)
QUICK = dict(xbus=5_000, can=2_000, params=8)


def run_all(counts, seed: int):
    """Run the three fuzzers; return [(name, result dict, seconds)]."""
    import fuzz_can
    import fuzz_params
    import fuzz_xbus
    rows = []
    for name, module in (('xbus', fuzz_xbus), ('can', fuzz_can), ('params', fuzz_params)):
        t0 = time.monotonic()
        result = module.run(counts[name], seed)
        rows.append((name, result, time.monotonic() - t0))
        print(f"{name:7s} {result['cases']:8d} cases  {result['exceptions']:3d} exceptions  "
              f"{result['out_of_range']:3d} out of range  ({time.monotonic() - t0:.0f} s)",
              flush=True)
    return rows


def main(argv=None) -> int:
    """Command line: ``python scripts/fuzz.py [--quick] [--seed N]``."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='the seeded slice CI runs')
    parser.add_argument('--seed', type=int, default=1)
    args = parser.parse_args(argv)
    rows = run_all(QUICK if args.quick else FULL, args.seed)
    bad = sum(r['exceptions'] + r['out_of_range'] for _, r, _ in rows)
    print(f'fuzz: {sum(r["cases"] for _, r, _ in rows)} cases, '
          f'{sum(r["exceptions"] for _, r, _ in rows)} exceptions, '
          f'{sum(r["out_of_range"] for _, r, _ in rows)} out of range')
    return 0 if bad == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
