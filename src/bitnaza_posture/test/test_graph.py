"""
The whole-robot graph described once, and one posture report for both paths.

``system.graph`` (ROS-free): what bringup builds for each hardware and controller, the checks
the fast path shares; ``system.posture_report``: the fast path's summary and bringup's
streaming monitor give the same figures for the same samples.
"""
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from bitnaza_msgs_py import contract
from bitnaza_posture.funnel import FunnelParameters, PAPER_FUNNEL_SETS
from bitnaza_posture.system.closed_loop import run_robot_fast
from bitnaza_posture.system.graph import describe, GraphSpec
from bitnaza_posture.system.posture_report import format_report, posture_report, PostureMonitor

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..', '..'))


def test_mock_funnel_graph_is_the_mock_the_planner_and_six_funnel_controllers():
    spec = GraphSpec(funnel_a_n=600.0, funnel_b_per_s=7.2, funnel_xi_n=400.0, seed=7,
                     course='separated', speed_m_per_s=0.25)
    rows = describe(spec)
    assert [r.role for r in rows] == ['hardware', 'planner'] + ['controller'] * 6
    mock = dict(rows[0].overrides)
    assert rows[0].node.endswith(':MockHardwareNode')
    assert mock == {'course': 'separated', 'drive_after_enable': True, 'start_delay_s': 3.0,
                    'speed_m_per_s': 0.25, 'seed': 7}
    for leg, row in zip(contract.LEG_NUMBERS, rows[2:]):
        assert row.node.endswith(':FunnelControllerNode')
        assert row.namespace == contract.leg_namespace(leg)
        assert row.params_file == 'funnel_controller.yaml'
        assert dict(row.overrides) == {'leg': leg, 'funnel.a': 600.0, 'funnel.b': 7.2,
                                       'funnel.xi': 400.0}
    assert rows[1].overrides == ()


def test_sim_time_reaches_every_node_and_the_robot_has_no_mock():
    rows = describe(GraphSpec(controller='impedance', sim_time=True))
    assert dict(rows[0].overrides)['sim_time'] is True
    assert all(dict(r.overrides).get('use_sim_time') is True for r in rows[1:])
    assert all(r.node.endswith(':ImpedanceControllerNode') for r in rows[2:])
    assert all('funnel.a' not in dict(r.overrides) for r in rows[2:])
    robot = describe(GraphSpec(hardware='robot'))
    assert [r.node.rsplit(':', 1)[1] for r in robot[:2]] == ['Mti300DriverNode',
                                                             'LegCanDriverNode']
    assert not any('.mock' in r.node for r in robot)
    assert all(r.overrides == () for r in robot[:2])


@pytest.mark.parametrize('spec, reason', [
    (GraphSpec(controller='pid'), 'controller must be funnel or impedance'),
    (GraphSpec(hardware='sim'), 'hardware must be one of'),
    (GraphSpec(hardware='robot', sim_time=True), 'sim_time needs mock hardware'),
])
def test_a_graph_that_cannot_run_is_refused_with_its_reason(spec, reason):
    assert reason in spec.problem()
    with pytest.raises(ValueError, match=reason):
        describe(spec)


def test_the_fast_path_checks_the_same_description():
    with pytest.raises(ValueError, match='controller must be funnel or impedance'):
        run_robot_fast('flat', 'pid', duration_s=0.1)


def test_defaults_are_the_papers_best_funnel_and_bringups_table_takes_them():
    from bitnaza_posture.system.bringup import TABLE
    spec = GraphSpec()
    assert spec.funnel == PAPER_FUNNEL_SETS[0]
    params = spec.funnel_parameters(rho5=0.1)
    assert (params.a_n, params.b_per_s, params.xi_n, params.rho5) == (750.0, 7.2, 250.0, 0.1)
    assert params.varrho == FunnelParameters().varrho
    assert TABLE.build(TABLE.defaults())['graph'] == spec
    built = TABLE.build(dict(TABLE.defaults(), **{'funnel.b': 1.25, 'seed': 3}))['graph']
    assert built.funnel == (750.0, 1.25, 250.0) and built.seed == 3


def test_graph_description_needs_neither_rclpy_nor_the_mock():
    code = ('import sys; import bitnaza_posture.system.graph as g; g.describe(g.GraphSpec()); '
            "print(sorted(m for m in sys.modules if m.startswith(('rclpy', "
            "'bitnaza_drivers'))))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.join(TOP, 'src', p) for p in ('bitnaza_posture', 'bitnaza_msgs_py')]
        + [os.environ.get('PYTHONPATH', '')]))
    done = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == '[]'


# -- one posture report ------------------------------------------------------------------
def test_fast_summary_and_streaming_monitor_agree_on_the_same_samples():
    run = run_robot_fast('parallel', 'funnel', duration_s=2.0)
    fast = run.summary()
    monitor = PostureMonitor(skip_s=(0.0,))
    for t, roll, pitch in zip(run.imu_time_s, run.imu_roll_rad, run.imu_pitch_rad):
        monitor.add_imu(float(t), float(roll), float(pitch))
    names = contract.FUNNEL_STATE_NAMES
    for k, t in enumerate(run.time_s):
        for leg in contract.LEG_NUMBERS:
            record = dict(zip(names, run.funnel_records[k, leg - 1]))
            record['error_n'] = float(run.force_error_n[k, leg - 1])
            monitor.add_funnel_state(leg, record, count_errors=t >= 0.5)
    streamed = monitor.summary(skip_s=0.0)
    for key in ('roll_min_deg', 'roll_max_deg', 'roll_range_deg', 'pitch_min_deg',
                'pitch_max_deg', 'pitch_range_deg', 'angle_range_deg'):
        assert streamed[key] == pytest.approx(fast[key], abs=1e-12), key
    assert streamed['angle'] == fast['angle']
    assert streamed['force_error_min_n'] == pytest.approx(fast['force_error_min_n'])
    assert streamed['force_error_max_n'] == pytest.approx(fast['force_error_max_n'])
    assert streamed['violations'] == fast['violations']
    assert streamed['imu_samples'] == fast['imu_samples'] == len(run.imu_time_s)
    # Both print through the one formatter.
    for summary in (fast, streamed):
        text = format_report(summary, 'run')
        assert f"(range {fast['roll_range_deg']:.3f} deg)" in text
        assert 'watchdog stops: none' in text


def test_report_picks_the_larger_angle_and_leaves_out_missing_angles():
    r = posture_report(-0.2, 0.3, -0.1, 0.7, [-10.0] * 6, [20.0] * 6, [1] * 6, [0] * 6,
                       watchdog_stops={'leg_1': 'stale'})
    assert r['angle'] == 'pitch' and r['angle_range_deg'] == pytest.approx(0.8)
    assert r['roll_range_deg'] == pytest.approx(0.5)
    assert r['watchdog_stops'] == {'leg_1': 'stale'}
    assert 'watchdog stops: leg_1: stale' in format_report(r, 't')
    empty = posture_report(math.nan, math.nan, math.nan, math.nan, [None] * 6, [None] * 6,
                           [0] * 6, [0] * 6)
    assert 'roll_range_deg' not in empty and 'angle' not in empty
    text = format_report(empty, 't')
    assert 'no IMU samples received' in text and '(no funnel state)' in text
    assert np.all([v is None for v in empty['force_error_min_n']])


def _file_values(table, name):
    import yaml
    with open(os.path.join(TOP, 'config', name), encoding='utf-8') as handle:
        (block,) = yaml.safe_load(handle).values()
    return dict(table.defaults(), **block['ros__parameters'])


def test_the_fast_path_runs_the_configuration_the_real_time_graph_loads():
    # run_robot_fast uses the cores' defaults; the nodes load config/*.yaml plus bringup's
    # overrides (describe()): both must give the same dataclasses.
    from dataclasses import asdict

    from bitnaza_posture import (funnel_controller_node, impedance_controller_node,
                                 posture_planner_node)
    from bitnaza_posture.impedance import ImpedanceConfig
    from bitnaza_posture.planner import PlannerConfig
    spec = GraphSpec()
    planner = posture_planner_node.TABLE
    assert planner.build(_file_values(planner, 'posture_planner.yaml'))['planner'] == \
        PlannerConfig()
    funnel = funnel_controller_node.TABLE
    row = next(r for r in describe(spec) if r.role == 'controller')
    values = dict(_file_values(funnel, 'funnel_controller.yaml'), **dict(row.overrides))
    assert asdict(funnel.build(values)['funnel']) == asdict(spec.funnel_parameters())
    impedance = impedance_controller_node.TABLE
    values = _file_values(impedance, 'impedance_controller.yaml')
    assert impedance.build(values)['impedance'] == ImpedanceConfig()
    import inspect
    fast_reference = inspect.signature(run_robot_fast).parameters['force_reference'].default
    assert values['force_reference'] == fast_reference == 'static'
