"""The study of issue 10: its machinery on tiny budgets (--quick), and its pieces (no ROS)."""
import csv
import json
import math

import pytest

from bitnaza_drivers.mock.courses import load_course
from bitnaza_msgs_py import robot
from bitnaza_posture.planner import euler_rates
from bitnaza_posture.system import study
from bitnaza_posture.system.closed_loop import run_robot_fast


@pytest.fixture(scope='module')
def quick(tmp_path_factory):
    """The --quick study (2 seeds, 2 points per sweep, 5 s courses) with 2 processes."""
    out = tmp_path_factory.mktemp('study')
    assert study.main(['--quick', '--out', str(out), '--workers', '2']) == 0
    with open(out / 'summary.json', encoding='utf-8') as handle:
        return out, json.load(handle)


def test_quick_study_writes_every_output(quick):
    out, summary = quick
    for part in ('seeds', 'theorem1', 'map_error', 'event_parameters', 'map_error_x_rho5',
                 'gains', 'model_errors', 'tuning', 'claims'):
        assert part in summary, part
    for name in ('seeds', 'theorem1', 'map_error', 'event_parameters', 'gains',
                 'model_errors', 'tuning'):
        with open(out / f'{name}.csv', encoding='utf-8') as handle:
            rows = list(csv.reader(handle))
        assert len(rows) >= 3 and all(len(r) == len(rows[0]) for r in rows), name
    for name in ('map_error_ic_minus_fc', 'rho5_varrho', 'map_error_x_rho5', 'gains',
                 'map_error_bands', 'rho5_bands', 'model_errors'):
        assert (out / f'{name}.png').stat().st_size > 5000, name
    text = (out / 'study.md').read_text(encoding='utf-8')
    assert text.count('|---|') >= 7 and "## The paper's claims" in text
    cfg = study.QUICK
    seeds = summary['seeds']
    assert set(seeds) == {str(t) for t in range(1, 10)}
    for entry in seeds.values():
        s = entry['stats']
        assert s['n'] == len(cfg.seeds) == len(entry['values'])
        assert s['min'] <= s['mean'] <= s['max'] and s['sd'] >= 0.0
    cells = summary['map_error']['cells']
    assert len(cells) == len(cfg.map_offsets_m) * len(cfg.map_scales)
    assert len(summary['event_parameters']['cells']) == len(cfg.rho5) * len(cfg.varrho)
    assert summary['tuning']['budget_runs'] == {'funnel': 16, 'impedance': 16}
    assert len(summary['claims']) == 4
    assert all(c['verdict'] and c['evidence'] for c in summary['claims'])


def test_quick_study_numbers_are_the_fast_paths_for_a_fixed_seed(quick):
    _, summary = quick
    # The pool's numbers are the fast path's, run for run (deterministic for a seed).
    direct = run_robot_fast('parallel', 'funnel', study.PAPER_BEST, seed=1, duration_s=5.0)
    assert summary['seeds']['6']['values'][0] == direct.summary()['angle_range_deg']
    ic = run_robot_fast('parallel', 'impedance', seed=2, duration_s=5.0)
    assert summary['seeds']['4']['values'][1] == ic.summary()['angle_range_deg']
    # The map error reaches the baseline: a 10 cm late map is worse than an exact one.
    cells = summary['map_error']['cells']
    assert cells['0.1,1']['stats']['mean'] > cells['0,1']['stats']['mean'] + 0.3
    # The funnel controller is blind: its figure is the same for every map cell.
    fc = summary['map_error']['funnel']['mean']
    assert cells['0,1']['ic_minus_fc'] == pytest.approx(cells['0,1']['stats']['mean'] - fc)
    # Theorem 1 with the terrain: the paper's best set is outside on the 110 mm ramp, inside
    # when the disturbance is ignored (what the configuration claimed).
    t6 = summary['theorem1']['6']
    assert t6['inside_without_terrain'] and not t6['inside']
    assert t6['rate_n_per_s'] == pytest.approx(3960.0, rel=1e-3)
    assert t6['jump_n'] == pytest.approx(110.0, rel=1e-3)


def test_stats_over_seeds():
    s = study.stats([1.0, 2.0, 3.0, 6.0])
    assert s == {'n': 4, 'mean': 3.0, 'sd': pytest.approx(math.sqrt(14.0 / 3.0)),
                 'min': 1.0, 'max': 6.0}
    assert study.stats([2.5])['sd'] == 0.0
    assert study.fmt(s) == '3.00 ± 2.16 [1.00, 6.00]'


def test_crossover_offset_interpolates_and_reports_none():
    offsets = (0.0, 0.05, 0.10)
    assert study.crossover_offset(offsets, (0.5, 1.0, 1.5), 0.75) == pytest.approx(0.025)
    assert study.crossover_offset(offsets, (0.5, 1.0, 1.5), 1.0) == pytest.approx(0.05)
    assert study.crossover_offset(offsets, (1.2, 1.3, 1.5), 1.0) is None
    assert study.crossover_offset(offsets, (0.2, 0.3, 0.5), 1.0) is None


def test_body_raise_is_planned_from_the_same_map():
    course = load_course('parallel')
    # Exact map: the course file's 40 mm (110 mm - 80 mm working extension + 10 mm).
    assert study.planned_raise_m(course, 1.0) == pytest.approx(0.040)
    assert study.planned_raise_m(course, 1.1) == pytest.approx(0.051)
    assert study.planned_raise_m(course, 0.5) == 0.0
    mapped = study.course_with_map('parallel', 1, 0.075, 0.9)
    spec = mapped.foot_spec
    assert (spec.map_x_error_m, spec.map_height_scale) == (0.075, 0.9)
    assert spec.body_raise_m == pytest.approx(0.029)
    # None keeps the course file's map and raise (the paper-comparison runs).
    kept = study.course_with_map('parallel', 1, None, None).foot_spec
    assert (kept.map_x_error_m, kept.map_height_scale, kept.body_raise_m) == \
        (0.05, 1.10, 0.040)


def test_course_disturbance_per_leg_of_the_parallel_slopes():
    budgets = study.course_disturbance(load_course('parallel'))
    points = robot.LegGeometry().body_points_m
    for (x_i, y_i, _), d in zip(points, budgets):
        # Right legs (y < 0) cross the 110 mm slope, left legs the 50 mm slope.
        height = 0.110 if y_i < 0 else 0.050
        assert d.rate_n_per_s == pytest.approx(36000.0 * 0.3 * height / 0.3, rel=1e-3)
        assert d.jump_n == pytest.approx(1000.0 * 0.3 * height / 0.3, rel=1e-3)


def test_theorem1_verdict_names_the_failing_condition():
    budgets = study.course_disturbance(load_course('parallel'))
    v = study.theorem1(study.PAPER_BEST, budgets)
    assert not v['inside'] and v['inside_without_terrain']
    assert v['omega_n_per_s'] == pytest.approx(2000.0 + 3960.0 + 750.0 * 7.2, rel=1e-3)
    assert any('must exceed Omega' in r for r in v['reasons_worst_leg'])
    flat = study.course_disturbance(load_course('flat'))
    assert study.theorem1(study.PAPER_BEST, flat)['inside']
    # rho5 past its bound is outside even on flat ground.
    assert not study.theorem1(study.PAPER_BEST, flat, rho5=0.9)['inside']


def _summary(test_means, force_values, map_exact=None, funnel=None):
    seeds = {}
    for test, mean in test_means.items():
        values = force_values.get(test, [mean - 0.01, mean, mean + 0.01])
        seeds[str(test)] = {'values': values, 'stats': study.stats(values)}
    out = {'seeds': seeds}
    if map_exact is not None:
        out['map_error'] = {'funnel': study.stats([funnel] * 3),
                            'cells': {'0,1': {'stats': study.stats([map_exact] * 3)}},
                            'crossover_offset_m': {'1': 0.02}}
    return out


def test_claims_are_judged_from_the_numbers():
    force = {1: [200.0, 210.0, 220.0], 2: [400.0, 420.0, 440.0], 3: [300.0, 310.0, 320.0]}
    means = {1: 210.0, 2: 420.0, 3: 310.0, 4: 2.0, 5: 1.2, 6: 0.9, 7: 1.5, 8: 1.1, 9: 0.8}
    claims = study.judge_claims(_summary(means, force))
    assert [c['verdict'].split(' (')[0] for c in claims] == [
        'holds', 'holds', 'holds', 'holds']
    # With an exact map the baseline wins: the first claim holds only under a map error.
    claims = study.judge_claims(_summary(means, force, map_exact=0.4, funnel=0.85))
    assert claims[0]['verdict'].startswith('holds only when')
    assert '2.0 cm' in claims[0]['evidence']
    # Broken on purpose: the funnel above the baseline, the sets tied, b without effect,
    # Test 3 below Test 1.
    tied = {**means, 4: 0.5, 7: 0.5, 6: 1.2, 9: 1.1}
    force = {1: [300.0, 310.0, 320.0], 2: [300.0, 310.0, 320.0], 3: [200.0, 210.0, 220.0]}
    claims = study.judge_claims(_summary({**tied, 1: 310.0, 2: 310.0, 3: 210.0}, force))
    assert claims[0]['verdict'] == 'does not hold'
    assert claims[1]['verdict'].startswith('does not hold: the two sets tie')
    assert claims[2]['verdict'].startswith('does not hold')
    assert claims[3]['verdict'] == 'does not hold: Test 3 is smaller'


def test_progress_prints_done_total_and_time_left():
    lines = []
    progress = study.Progress(4, period_s=0.0, out=lines.append)
    progress.label = 'part'
    for _ in range(4):
        progress.tick()
    assert lines[0].startswith('[study] 1/4 runs (part)') and 'left' in lines[0]
    assert lines[-1].startswith('[study] 4/4 runs') and 'about 0 s left' in lines[-1]
    progress.tick()                         # more runs than planned: the total follows
    assert progress.total == 5


def test_planned_runs_counts_every_part():
    cfg = study.QUICK
    # 9 tests x 2 seeds; 4 map cells, 4 event cells, 2 gain cells, 3 + 2 model rows, each
    # x 2 courses x 2 seeds; tuning 2 x 8 points x 2 courses x 1 seed + evaluation 8.
    assert study.planned_runs(cfg) == 18 + 16 + 16 + 8 + 20 + 32 + 8


def test_euler_rates_from_body_rates():
    assert euler_rates(0.0, 0.0, (0.1, -0.2, 0.3)) == (0.1, -0.2)
    roll, pitch = math.radians(20.0), math.radians(10.0)
    p, q, r = 0.05, 0.02, 0.1
    roll_rate, pitch_rate = euler_rates(roll, pitch, (p, q, r))
    # Back through W: body rates from the Euler rates (zero yaw rate needs r accounted).
    yaw_rate = (q * math.sin(roll) + r * math.cos(roll)) / math.cos(pitch)
    assert p == pytest.approx(roll_rate - math.sin(pitch) * yaw_rate)
    assert q == pytest.approx(math.cos(roll) * pitch_rate
                              + math.sin(roll) * math.cos(pitch) * yaw_rate)
    with pytest.raises(ValueError, match='90 deg'):
        euler_rates(0.0, math.pi / 2.0, (0.0, 0.0, 0.0))
