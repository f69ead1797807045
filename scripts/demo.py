#!/usr/bin/env python3
"""
The README's main job (``make demo``): the whole graph on the mock robot.

Bringup on the mock robot over the parallel-slopes course with the paper's best funnel set
[750, 7.20, 250] (``config/bringup.yaml``), then the posture report, and figures in
``demo_output/``: ``posture.png`` (IMU roll and pitch, each leg's force error inside
+-psi(t - t_k) with its events) and ``leg_demo.png`` (one leg's closed loop for the three
funnel sets of Tests 1-3).
"""
import math
import os
import sys

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'      # DDS stays on loopback
os.environ.setdefault('ROS_DOMAIN_ID', '61')
os.environ.setdefault('MPLBACKEND', 'Agg')

import rclpy  # noqa: E402  (after the DDS environment)

from bitnaza_posture.system.bringup import BringupSession, config_file, format_report  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'demo_output')


def write_posture_figure(monitor, title: str, path: str) -> None:
    """Plot IMU roll/pitch and the six force errors inside their funnels."""
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True,
                             gridspec_kw={'height_ratios': [1.2, 1, 1, 1]})
    imu = monitor.imu_record.array()          # (time_s, roll_rad, pitch_rad), decimated
    t0 = monitor.imu_t0_s if monitor.imu_t0_s is not None else 0.0
    t = imu[:, 0] - t0
    axes[0].plot(t, np.degrees(imu[:, 1]), label='roll')
    axes[0].plot(t, np.degrees(imu[:, 2]), label='pitch')
    axes[0].set_ylabel('deg')
    axes[0].set_title(f'{title}: IMU roll and pitch (20 Hz)')
    axes[0].legend()
    axes[0].grid(alpha=0.3)
    for k, legs in enumerate(((1, 2), (3, 4), (5, 6))):
        ax = axes[k + 1]
        for leg in legs:
            arr = monitor.funnel_records[leg - 1].array()   # (t, e, psi, event), decimated
            if not len(arr):
                continue
            ts = arr[:, 0] - t0
            line, = ax.plot(ts, arr[:, 1], lw=0.7, label=f'leg {leg}: e = F* - y')
            ax.plot(ts, arr[:, 2], lw=0.6, color=line.get_color(), alpha=0.5,
                    label=f'leg {leg}: +-psi(t - t_k)')
            ax.plot(ts, -arr[:, 2], lw=0.6, color=line.get_color(), alpha=0.5)
            ev = arr[:, 3] > 0.5
            ax.plot(ts[ev], arr[ev, 1], 'v', ms=3, color=line.get_color())
        ax.set_ylabel('N')
        ax.set_ylim(-1100, 1100)
        ax.legend(fontsize=7, loc='upper right', ncol=2)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel('time [s] (triangles: funnel events)')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> int:
    """Run the demo; return 0 when the legs were enabled and no funnel was violated."""
    os.makedirs(OUT, exist_ok=True)
    rclpy.init()
    session = BringupSession(cli_args=['--ros-args', '--params-file',
                                       config_file('bitnaza_posture', 'bringup.yaml')])
    print(f'[demo] {session.title}: {len(session.nodes)} nodes in one process; '
          f'{session.duration_s:.0f} s on the mock robot', flush=True)
    try:
        session.run_to_end()
    except KeyboardInterrupt:
        print('[demo] interrupted', flush=True)
    summary = session.summary()
    monitor = session.bringup.monitor
    session.close()
    rclpy.try_shutdown()
    print(format_report(summary, session.title))
    print(f"[demo] whole graph: {summary['cpu_fraction_of_one_core'] * 100:.0f} % of one core")
    posture_png = os.path.normpath(os.path.join(OUT, 'posture.png'))
    write_posture_figure(monitor, session.title, posture_png)
    from bitnaza_posture.system.leg_demo import write_leg_demo_figure
    leg_png = os.path.normpath(os.path.join(OUT, 'leg_demo.png'))
    write_leg_demo_figure(leg_png)
    print(f'[demo] figures: {posture_png}, {leg_png}')
    ok = summary.get('legs_enabled') and sum(summary['violations']) == 0 \
        and math.isfinite(summary.get('roll_range_deg', math.nan))
    if not ok:
        print('[demo] FAILED: legs never enabled, no IMU data, or a funnel violation',
              file=sys.stderr)
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
