"""
The paper's Tests 1-9 in simulation.

Run with ``make experiments`` or ``ros2 run bitnaza_posture experiments --out results``.

Tests 1-3: the force tracking of one wheel-leg (leg 1) with the three funnel sets, the robot
crossing seeded rough ground with the planner and six funnel controllers. Tests 4-9: the
impedance baseline with the preset foot trajectory, funnel [600, 7.20, 400] and funnel
[750, 7.20, 250], each on the parallel and the separated slopes.

Two paths: the fast deterministic one (``closed_loop.run_robot_fast``: the same controller and
planner classes stepped against the physics, no DDS), and the real-time one (``bringup`` on
the mock robot, the nodes over ROS topics) for Tests 4-9. Output in the results folder:
``tables.md`` (the paper's format, the paper's hardware numbers beside ours),
``summary.json``, PNG figures and one rosbag2 (MCAP) recording per fast-path run.
"""
import argparse
import json
import math
import os
import sys
import time
from typing import Dict, List, Sequence

import numpy as np

from bitnaza_msgs_py import contract
from bitnaza_posture.funnel import PAPER_FUNNEL_SETS
from bitnaza_posture.system.closed_loop import PostureRun, run_robot_fast

FUNNEL_SETS = dict(enumerate(PAPER_FUNNEL_SETS, start=1))
PAPER_FORCE = {1: (-281.2, 446.3, 727.5), 2: (-853.7, 882.6, 1736.3),
               3: (-543.3, 462.5, 1005.8)}
POSTURE_TESTS = {
    4: ('impedance', 'parallel', None), 5: ('funnel', 'parallel', FUNNEL_SETS[3]),
    6: ('funnel', 'parallel', FUNNEL_SETS[1]), 7: ('impedance', 'separated', None),
    8: ('funnel', 'separated', FUNNEL_SETS[3]), 9: ('funnel', 'separated', FUNNEL_SETS[1]),
}
PAPER_POSTURE = {4: (-0.48, 0.79, 1.27), 5: (-0.50, 0.56, 1.06), 6: (-0.30, 0.39, 0.69),
                 7: (-0.52, 0.77, 1.29), 8: (-0.37, 0.53, 0.90), 9: (-0.35, 0.39, 0.74)}
FORCE_TEST_LEG = 1
FORCE_TEST_COURSE = 'rough'
FORCE_TEST_SKIP_S = 1.0


def label(test: int) -> str:
    """Return a short name of a test, e.g. ``FC [750, 7.2, 250]``."""
    if test in FUNNEL_SETS:
        a, b, xi = FUNNEL_SETS[test]
        return f'FC [{a:g}, {b:g}, {xi:g}]'
    controller, _, funnel = POSTURE_TESTS[test]
    if controller == 'impedance':
        return 'IC [114.0, 62.5, 109.0] + PFT'
    return f'FC [{funnel[0]:g}, {funnel[1]:g}, {funnel[2]:g}]'


def force_test_numbers(run: PostureRun, leg: int = FORCE_TEST_LEG) -> Dict[str, float]:
    """Return E-force min, max, range [N] of one leg (after the start-up second)."""
    keep = run.time_s >= FORCE_TEST_SKIP_S
    err = run.force_error_n[keep, leg - 1]
    return {'min_n': float(err.min()), 'max_n': float(err.max()),
            'range_n': float(err.max() - err.min()), 'events': int(run.events[leg - 1]),
            'violations': int(run.violations[leg - 1])}


def run_fast(seed: int = 1) -> Dict[int, PostureRun]:
    """Run all nine tests on the fast path; return the runs by test number."""
    runs: Dict[int, PostureRun] = {}
    for test, funnel in FUNNEL_SETS.items():
        runs[test] = run_robot_fast(FORCE_TEST_COURSE, 'funnel', funnel, seed=seed,
                                    name=f'test{test}')
    for test, (controller, course, funnel) in POSTURE_TESTS.items():
        runs[test] = run_robot_fast(course, controller, funnel or FUNNEL_SETS[1], seed=seed,
                                    name=f'test{test}')
    return runs


def run_realtime(seed: int = 1, domain_id: int = 62,
                 sim_time: bool = False) -> Dict[int, Dict[str, object]]:
    """
    Run Tests 4-9 through bringup on the mock robot (nodes over ROS topics).

    :param sim_time: the mock robot is the graph's clock (bringup ``sim_time``): on a
        loaded machine simulated time slows down instead of the controllers starving
    """
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(domain_id)
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from bitnaza_posture.system.bringup import run
    out: Dict[int, Dict[str, object]] = {}
    for test, (controller, course, funnel) in POSTURE_TESTS.items():
        funnel = funnel or FUNNEL_SETS[1]
        context = Context()
        rclpy.init(context=context)
        try:
            out[test] = run(context=context, print_report=False, parameter_overrides=[
                Parameter('controller', value=controller), Parameter('course', value=course),
                Parameter('funnel.a', value=funnel[0]), Parameter('funnel.b', value=funnel[1]),
                Parameter('funnel.xi', value=funnel[2]), Parameter('seed', value=seed),
                Parameter('progress_period_s', value=0.0),
                Parameter('sim_time', value=sim_time)])
        finally:
            rclpy.try_shutdown(context=context)
        s = out[test]
        print(f'[experiments] real-time Test {test} ({label(test)}, {course}): angle range '
              f'{s.get("angle_range_deg", math.nan):.3f} deg', flush=True)
    return out


def ordering(ranges: Dict[int, float], tests: Sequence[int]) -> List[int]:
    """Return ``tests`` sorted by their angle range, smallest first."""
    return sorted(tests, key=lambda t: ranges[t])


def tables_markdown(runs: Dict[int, PostureRun],
                    realtime: Dict[int, Dict[str, object]], seed: int = 1) -> str:
    """Return the result tables in the paper's format, the paper's numbers beside ours."""
    lines = ["# The paper's Tests 1-9 in simulation", '',
             'Simulation: `bitnaza_posture.system.closed_loop` (fast path; planner and '
             'controllers stepped against the mock physics at 250 Hz, IMU at 20 Hz) and, for '
             'Tests 4-9, `bringup` on the mock robot over ROS topics (real-time path). Paper: '
             'hardware (BITNAZA prototype).', '',
             '## Tests 1-3: force tracking of one wheel-leg',
             '', f'Leg {FORCE_TEST_LEG}, robot crossing seeded rough ground '
             f'(`config/courses/{FORCE_TEST_COURSE}.yaml`) at 0.3 m/s; E-force = F* - y '
             f'after the first {FORCE_TEST_SKIP_S:g} s.', '',
             '| test | [a, b, xi] | E-force (N), paper | range (N), paper | '
             'E-force (N), ours | range (N), ours | events | violations |',
             '|---|---|---|---|---|---|---|---|']
    for test in FUNNEL_SETS:
        n = force_test_numbers(runs[test])
        p = PAPER_FORCE[test]
        a, b, xi = FUNNEL_SETS[test]
        lines.append(f'| {test} | [{a:g}, {b:.2f}, {xi:g}] | {p[0]:.1f} ~ {p[1]:.1f} | '
                     f'{p[2]:.1f} | {n["min_n"]:.1f} ~ {n["max_n"]:.1f} | {n["range_n"]:.1f} '
                     f'| {n["events"]} | {n["violations"]} |')
    lines += ['', '## Tests 4-9: posture on the slopes', '',
              'Angle = the larger-range one of roll and pitch, from the 20 Hz IMU samples '
              '(as the paper measures with the MTi-300).', '',
              '| test | controller | slopes | angle variation (deg), paper | range, paper | '
              'variation (deg), ours fast | range, fast | roll / pitch range, fast | '
              'range, real-time |', '|---|---|---|---|---|---|---|---|---|']
    for test, (controller, course, _) in POSTURE_TESTS.items():
        s = runs[test].summary()
        p = PAPER_POSTURE[test]
        rt = realtime.get(test, {})
        rt_range = f'{rt["angle_range_deg"]:.2f}' if 'angle_range_deg' in rt else 'not run'
        lines.append(f'| {test} | {label(test)} | {course} | {p[0]:.2f} ~ {p[1]:.2f} | '
                     f'{p[2]:.2f} | {s["angle_min_deg"]:.2f} ~ {s["angle_max_deg"]:.2f} | '
                     f'{s["angle_range_deg"]:.2f} | {s["roll_range_deg"]:.2f} / '
                     f'{s["pitch_range_deg"]:.2f} | {rt_range} |')
    lines += ['', 'The impedance baseline (IC) is one configuration on both paths, the '
              "paper's: force reference m g / 6 (`force_reference: static`, no posture "
              'feedback) and the preset foot trajectory from the terrain map.', '']
    lines += theorem1_lines(seed)
    return '\n'.join(lines) + '\n'


def theorem1_per_test(seed: int = 1) -> Dict[int, Dict[str, object]]:
    """Return per funnel test the terrain's disturbance budget and the Theorem 1 verdict."""
    from bitnaza_drivers.mock.courses import load_course
    from bitnaza_posture.system.study import course_disturbance, theorem1
    courses = {course: course_disturbance(load_course(course, seed=seed))
               for course in {FORCE_TEST_COURSE} | {c for _, c, _ in POSTURE_TESTS.values()}}
    out = {}
    for test, funnel in FUNNEL_SETS.items():
        out[test] = theorem1(funnel, courses[FORCE_TEST_COURSE])
    for test, (controller, course, funnel) in POSTURE_TESTS.items():
        if controller == 'funnel':
            out[test] = theorem1(funnel, courses[course])
    return out


def theorem1_lines(seed: int = 1) -> List[str]:
    """Return the Markdown of the per-test Theorem 1 check with the terrain."""
    lines = ['## Theorem 1 with the terrain', '',
             "sup|d| = K v sup|dh/dx| of the worst leg's path (`funnel.terrain_disturbance`), "
             'kink step B v |change of dh/dx|; inside = the corrected Theorem 1 holds with '
             'that budget and every kink step is below varpi (`funnel.check_terrain`).', '',
             '| test | sup\\|d\\| (N/s) | kink step (N) | Omega (N/s) | rho5 bound | '
             'varpi (N) | with d = 0 | with the terrain |', '|---|---|---|---|---|---|---|---|']
    for test, v in theorem1_per_test(seed).items():
        lines.append(f'| {test} | {v["rate_n_per_s"]:.0f} | {v["jump_n"]:.0f} | '
                     f'{v["omega_n_per_s"]:.0f} | {v["rho5_bound"]:.3f} | '
                     f'{v["varpi_n"]:.1f} | '
                     f'{"inside" if v["inside_without_terrain"] else "outside"} | '
                     f'{"inside" if v["inside"] else "outside"} |')
    return lines


def findings(runs: Dict[int, PostureRun], realtime: Dict[int, Dict[str, object]]
             ) -> Dict[str, object]:
    """Check the paper's findings in our simulation; return verdicts and orderings."""
    fast = {t: runs[t].summary()['angle_range_deg'] for t in POSTURE_TESTS}
    out: Dict[str, object] = {'fast_angle_range_deg': fast}
    for course, tests in (('parallel', (4, 5, 6)), ('separated', (7, 8, 9))):
        order = ordering(fast, tests)
        out[f'{course}_fast_order'] = order
        out[f'{course}_funnel_below_impedance'] = all(fast[t] < fast[tests[0]]
                                                      for t in tests[1:])
        out[f'{course}_best_is_750_7.2_250'] = order[0] == tests[2]
        if all(t in realtime and 'angle_range_deg' in realtime[t] for t in tests):
            rt = {t: realtime[t]['angle_range_deg'] for t in tests}
            out[f'{course}_realtime_order'] = ordering(rt, tests)
            rt_funnel_below = all(rt[t] < rt[tests[0]] for t in tests[1:])
            out[f'{course}_realtime_funnel_below_impedance'] = rt_funnel_below
            # The controllers' ordering: funnel (either set) against the impedance baseline.
            out[f'{course}_paths_agree_on_controller_ordering'] = \
                rt_funnel_below == out[f'{course}_funnel_below_impedance']
            # The two funnel sets are within a few hundredths of a degree of each other:
            # their order is reported, not required to agree.
            out[f'{course}_paths_agree_on_full_order'] = ordering(rt, tests) == order
    force = {t: force_test_numbers(runs[t])['range_n'] for t in FUNNEL_SETS}
    out['force_range_n'] = force
    out['force_test1_smallest_range'] = min(force, key=force.get) == 1
    out['force_range_grows_as_b_falls'] = force[2] > force[1]
    return out


def write_figures(runs: Dict[int, PostureRun], folder: str) -> List[str]:
    """Write the PNG figures; return their paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    paths = []
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    leg = FORCE_TEST_LEG - 1
    for ax, test in zip(axes, FUNNEL_SETS):
        r = runs[test]
        psi = r.funnel_n[:, leg]
        err = r.force_error_n[:, leg]
        ax.fill_between(r.time_s, -psi, psi, color='tab:blue', alpha=0.15,
                        label='+-psi(t - t_k)')
        ax.plot(r.time_s, err, 'k', lw=0.7, label='E-force = F* - y')
        ev = r.event_times_s[leg]
        if len(ev):
            idx = np.searchsorted(r.time_s, ev)
            idx = idx[idx < len(err)]
            ax.plot(r.time_s[idx], err[idx], 'v', color='tab:orange', ms=4, label='event')
        n = force_test_numbers(r)
        ax.set_title(f'Test {test}: {label(test)}: E-force {n["min_n"]:.0f} ~ '
                     f'{n["max_n"]:.0f} N (range {n["range_n"]:.0f} N), {n["events"]} events')
        ax.set_ylabel('N')
        ax.set_ylim(-1100, 1100)
        ax.legend(loc='upper right', fontsize=8)
    axes[-1].set_xlabel('time [s]')
    fig.tight_layout()
    path = os.path.join(folder, 'tests_1_3_force_error.png')
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    for course, tests in (('parallel', (4, 5, 6)), ('separated', (7, 8, 9))):
        fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
        for test in tests:
            r = runs[test]
            s = r.summary()
            axes[0].plot(r.imu_time_s, np.degrees(r.imu_roll_rad), lw=1.0,
                         label=f'Test {test} {label(test)} ({s["roll_range_deg"]:.2f} deg)')
            axes[1].plot(r.imu_time_s, np.degrees(r.imu_pitch_rad), lw=1.0,
                         label=f'Test {test} {label(test)} ({s["pitch_range_deg"]:.2f} deg)')
        axes[0].set_ylabel('roll [deg]')
        axes[1].set_ylabel('pitch [deg]')
        axes[1].set_xlabel('time [s]')
        axes[0].set_title(f'{course} slopes (50 mm and 110 mm): IMU roll and pitch, 20 Hz')
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        path = os.path.join(folder, f'tests_{tests[0]}_{tests[-1]}_{course}_posture.png')
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def write_bag(run: PostureRun, path: str) -> None:
    """
    Record one run as a rosbag2 (MCAP) with the contract's topics.

    ``/imu/rpy`` (20 Hz), ``/legs/force``, ``/legs/force_desired``, ``/legs/cylinder_state``
    (rod extension, commanded velocity), ``/leg_<i>/funnel_state`` for funnel runs, and
    ``/sim/true_rpy`` (the physics' posture).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    Time = types['builtin_interfaces/msg/Time']
    Header = types['std_msgs/msg/Header']
    Vector3 = types['geometry_msgs/msg/Vector3']
    Vector3Stamped = types['geometry_msgs/msg/Vector3Stamped']
    JointState = types['sensor_msgs/msg/JointState']
    Float64MultiArray = types['std_msgs/msg/Float64MultiArray']
    Layout = types['std_msgs/msg/MultiArrayLayout']
    Dim = types['std_msgs/msg/MultiArrayDimension']
    if os.path.exists(path):
        import shutil
        shutil.rmtree(path)

    def header(t_s, frame=''):
        sec = int(t_s)
        return Header(stamp=Time(sec=sec, nanosec=int((t_s - sec) * 1e9)), frame_id=frame)

    names = list(contract.LEG_NAMES)
    empty = np.zeros(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        def conn(topic, msgtype):
            return writer.add_connection(topic, msgtype, typestore=store)
        c_rpy = conn(contract.IMU_RPY.name, 'geometry_msgs/msg/Vector3Stamped')
        c_true = conn('/sim/true_rpy', 'geometry_msgs/msg/Vector3Stamped')
        c_force = conn(contract.LEGS_FORCE.name, 'sensor_msgs/msg/JointState')
        c_desired = conn(contract.LEGS_FORCE_DESIRED.name, 'sensor_msgs/msg/JointState')
        c_state = conn(contract.LEGS_CYLINDER_STATE.name, 'sensor_msgs/msg/JointState')
        c_funnel = [conn(contract.funnel_state_topic(leg), 'std_msgs/msg/Float64MultiArray')
                    for leg in contract.LEG_NUMBERS] if run.funnel_records is not None else []
        layout = Layout(dim=[Dim(label=','.join(contract.FUNNEL_STATE_NAMES),
                                 size=len(contract.FUNNEL_STATE_NAMES),
                                 stride=len(contract.FUNNEL_STATE_NAMES))], data_offset=0)

        def write(connection, t_s, msg, msgtype):
            writer.write(connection, int(t_s * 1e9), store.serialize_cdr(msg, msgtype))
        for t, r, p in zip(run.imu_time_s, run.imu_roll_rad, run.imu_pitch_rad):
            write(c_rpy, t, Vector3Stamped(header=header(t, 'imu_link'),
                                           vector=Vector3(x=r, y=p, z=0.0)),
                  'geometry_msgs/msg/Vector3Stamped')
        for k, t in enumerate(run.time_s):
            t = float(t)
            if k % 5 == 0:
                write(c_true, t, Vector3Stamped(header=header(t, 'base_link'), vector=Vector3(
                    x=float(run.true_roll_rad[k]), y=float(run.true_pitch_rad[k]), z=0.0)),
                    'geometry_msgs/msg/Vector3Stamped')
            for c, values in ((c_force, run.force_measured_n[k]),
                              (c_desired, run.force_desired_n[k])):
                write(c, t, JointState(header=header(t), name=names, position=empty,
                                       velocity=empty, effort=values.astype(float)),
                      'sensor_msgs/msg/JointState')
            write(c_state, t, JointState(header=header(t), name=names,
                                         position=run.rod_extension_m[k].astype(float),
                                         velocity=run.velocity_m_per_s[k].astype(float),
                                         effort=empty), 'sensor_msgs/msg/JointState')
            for i, c in enumerate(c_funnel):
                write(c, t, Float64MultiArray(layout=layout,
                                              data=run.funnel_records[k, i].astype(float)),
                      'std_msgs/msg/Float64MultiArray')


def main(argv=None) -> int:
    """Run the experiments and write the results folder."""
    parser = argparse.ArgumentParser(description="The paper's Tests 1-9 in simulation.")
    parser.add_argument('--out', default='results', help='results folder')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--no-realtime', action='store_true',
                        help='skip the real-time path (bringup over ROS topics)')
    parser.add_argument('--no-bags', action='store_true', help='skip the rosbag2 files')
    args, _ = parser.parse_known_args(argv)
    os.makedirs(args.out, exist_ok=True)
    wall0 = time.perf_counter()
    runs = run_fast(args.seed)
    fast_wall = time.perf_counter() - wall0
    simulated = sum(float(r.time_s[-1]) for r in runs.values())
    print(f'[experiments] fast path: 9 runs, {simulated:.0f} s simulated in {fast_wall:.1f} s '
          f'({simulated / fast_wall:.1f}x real time)', flush=True)
    realtime = {} if args.no_realtime else run_realtime(args.seed)
    tables = tables_markdown(runs, realtime, args.seed)
    verdict = findings(runs, realtime)
    figures = write_figures(runs, args.out)
    bags = []
    if not args.no_bags:
        for test, run in runs.items():
            path = os.path.join(args.out, 'bags', f'test{test}')
            os.makedirs(os.path.dirname(path), exist_ok=True)
            write_bag(run, path)
            bags.append(path)
    with open(os.path.join(args.out, 'tables.md'), 'w', encoding='utf-8') as handle:
        handle.write(tables)
        handle.write('\n## Findings\n\n```\n' + json.dumps(verdict, indent=2) + '\n```\n')
    summary = {'fast': {t: r.summary() for t, r in runs.items()},
               'force_tests': {t: force_test_numbers(runs[t]) for t in FUNNEL_SETS},
               'realtime': realtime, 'findings': verdict, 'figures': figures, 'bags': bags,
               'theorem1': theorem1_per_test(args.seed),
               'fast_path_wall_s': fast_wall, 'fast_path_real_time_factor':
               simulated / fast_wall}
    with open(os.path.join(args.out, 'summary.json'), 'w', encoding='utf-8') as handle:
        json.dump(summary, handle, indent=2, default=float)
    print(tables)
    print('findings:', json.dumps(verdict, indent=2))
    print(f'[experiments] wrote {args.out}/tables.md, summary.json, {len(figures)} figures, '
          f'{len(bags)} bags', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
