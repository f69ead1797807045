"""
Single-leg funnel demo: the closed loop for the paper's three funnel sets, as a PNG.

Each subplot shows the force error e = F* - y seen by the controller inside +-psi(t - t_k),
with the events marked and funnel violations shaded. The desired force is the static load
plus a 1 Hz sine, with a 1200 N step (larger than psi(0) = 1000 N) between 1 s and 2 s and a
500 N/s slope disturbance from 2.5 s to 2.9 s. ``python -m bitnaza_posture.system.leg_demo --out
demo_output/leg_demo.png``.
"""
import argparse
import os
import sys
from typing import Dict, List, Optional

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

from bitnaza_posture.funnel import (  # noqa: E402
    feasibility, make_parameters, PAPER_FUNNEL_SETS)
from bitnaza_posture.system.simulated_leg import (  # noqa: E402
    pulse_disturbance, run_single_leg, step_profile)

DEMO_RATE_HZ = 250.0
DEMO_DURATION_S = 4.0
DEMO_NOISE_STD_N = 10.0
DEMO_DISTURBANCE_N_PER_S = 500.0


def run_demo_sets(rate_hz: float = DEMO_RATE_HZ, duration_s: float = DEMO_DURATION_S,
                  noise_std_n: float = DEMO_NOISE_STD_N, seed: int = 1) -> List[Dict]:
    """Run the closed loop for each paper funnel set; return (set, result, report) dicts."""
    runs = []
    for a_n, b_per_s, xi_n in PAPER_FUNNEL_SETS:
        params = make_parameters(a_n, b_per_s, xi_n,
                                 disturbance_rate_bound_n_per_s=DEMO_DISTURBANCE_N_PER_S)
        result = run_single_leg(params, rate_hz, duration_s, step_profile(),
                                pulse_disturbance(DEMO_DISTURBANCE_N_PER_S),
                                noise_std_n=noise_std_n, seed=seed)
        runs.append({'set': (a_n, b_per_s, xi_n), 'result': result,
                     'feasibility': feasibility(params)})
    return runs


def write_leg_demo_figure(path: str, rate_hz: float = DEMO_RATE_HZ) -> Dict[str, object]:
    """
    Write the PNG of the single-leg closed loop for the three funnel sets.

    :param path: the PNG file to write (folders are created)
    :param rate_hz: the control rate of the simulation [Hz]
    :returns: a summary: ``path`` and, per set (key ``'[a, b, xi]'``), the run's numbers
        (events, breaches, violations, error range) and the feasibility report
    """
    runs = run_demo_sets(rate_hz)
    fig, axes = plt.subplots(len(runs), 1, figsize=(10, 3.2 * len(runs)), sharex=True)
    summary: Dict[str, object] = {'path': path, 'rate_hz': rate_hz}
    for ax, run in zip(axes, runs):
        r = run['result']
        a_n, b_per_s, xi_n = run['set']
        ax.fill_between(r.time_s, -r.funnel_n, r.funnel_n, color='tab:blue', alpha=0.12,
                        step='post', label='funnel +-psi(t - t_k)')
        ax.plot(r.time_s, r.funnel_n, color='tab:blue', lw=0.8, drawstyle='steps-post')
        ax.plot(r.time_s, -r.funnel_n, color='tab:blue', lw=0.8, drawstyle='steps-post')
        ax.plot(r.time_s, r.error_n, color='k', lw=0.9, label='e = F* - y')
        ev = r.event & ~r.breach
        ax.plot(r.time_s[ev], r.error_n[ev], 'v', color='tab:orange', ms=4,
                label='event (trigger)')
        br = r.breach
        ax.plot(r.time_s[br], r.error_n[br], 'x', color='tab:red', ms=4,
                label='forced event (breach)')
        if r.violation.any():
            ax.fill_between(r.time_s, -1.3 * r.params.psi0_n, 1.3 * r.params.psi0_n,
                            where=r.violation, color='tab:red', alpha=0.15,
                            label='violation |e| >= psi(0)')
        ax.set_ylim(-1.3 * r.params.psi0_n, 1.3 * r.params.psi0_n)
        ax.set_ylabel('force error [N]')
        stats = r.summary()
        ax.set_title(f'[a, b, xi] = [{a_n:g}, {b_per_s:g}, {xi_n:g}]: {stats["events"]} events, '
                     f'{stats["violations"]} violation ticks, delta = '
                     f'{run["feasibility"].delta_s * 1e3:.3f} ms', fontsize=10)
        ax.grid(True, alpha=0.3)
        key = f'[{a_n:g}, {b_per_s:g}, {xi_n:g}]'
        summary[key] = {**stats, 'feasibility': run['feasibility'].as_dict()}
    axes[0].legend(loc='upper right', fontsize=7, ncol=3)
    axes[-1].set_xlabel('time [s]')
    fig.suptitle(f'Funnel force control of one leg, simulated at {rate_hz:g} Hz '
                 f'(dy/dt = kp u + d, noise {DEMO_NOISE_STD_N:g} N, 1200 N step at 1 s and 2 s)',
                 fontsize=11)
    fig.tight_layout()
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def main(argv: Optional[List[str]] = None) -> int:
    """Write the demo figure and print its summary."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--out', default=os.path.join('demo_output', 'leg_demo.png'))
    parser.add_argument('--rate-hz', type=float, default=DEMO_RATE_HZ)
    args = parser.parse_args(argv)
    summary = write_leg_demo_figure(args.out, args.rate_hz)
    print(f'wrote {summary["path"]}')
    for key, value in summary.items():
        if isinstance(value, dict):
            print(f'{key}: events {value["events"]}, breaches {value["breaches"]}, '
                  f'violations {value["violations"]}, error {value["error_min_n"]:.1f} .. '
                  f'{value["error_max_n"]:.1f} N')
    return 0


if __name__ == '__main__':
    sys.exit(main())
