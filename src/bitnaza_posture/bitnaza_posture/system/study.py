"""
The study of issue 10: the paper's question under uncertainty, on the fast path.

Run with ``make study`` (``python -m bitnaza_posture.system.study --out results/study``).
Every figure is over seeds (sensor noise; the rough ground of Tests 1-3 too): mean, standard
deviation, min and max. Parts:

* ``seeds``: Tests 1-9 at the paper's points over the evaluation seeds;
* ``theorem1``: per test, the terrain's disturbance budget (``funnel.terrain_disturbance``)
  and whether the run lies inside the corrected Theorem 1 (``funnel.check_terrain``);
* ``map``: the impedance baseline's terrain-map error (along-track offset x height scale,
  the body raise planned from the same map) against the blind funnel controller, with the
  crossover where both are equal;
* ``events``: rho5 x varrho of the funnel controller, the Theorem 1 region marked;
* ``gains``: the posture gains omega_n x zeta;
* ``model``: model errors (planner mass, spring stiffness against the controller's assumed
  stiffness, force-sensor bias and noise, actuator lag);
* ``tuning``: both controllers tuned by the same grid (same budget, same objective: the
  angle range averaged over the two slope courses) on training seeds, evaluated on the
  evaluation seeds;
* ``claims``: the paper's four claims, each holds / holds only when / does not hold.

Every run is one task for a process pool (all cores); progress lines give points done,
total and the time left. ``--quick`` runs a few points on 2 seeds and short courses (the
test of the machinery). The real-time path (bringup over ROS topics) is optional
(``--realtime-seeds N``), slow and heavy on two cores.

Outputs in the folder: ``study.md`` (every table and the claims), one CSV per table,
PNG heat maps and band plots, and ``summary.json`` with every number.
"""
import argparse
import csv
import json
import math
import multiprocessing
import os
import pickle
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from bitnaza_drivers.mock.courses import Course, load_course
from bitnaza_drivers.mock.physics import SimulationParameters
from bitnaza_msgs_py import robot
from bitnaza_posture.funnel import (check_terrain, make_parameters, PAPER_FUNNEL_SETS,
                                    terrain_disturbance, TerrainDisturbance)
from bitnaza_posture.impedance import ImpedanceConfig, PAPER_IMPEDANCE
from bitnaza_posture.planner import PlannerConfig
from bitnaza_posture.system.closed_loop import run_robot_fast

SLOPE_COURSES = ('parallel', 'separated')
PAPER_BEST = PAPER_FUNNEL_SETS[0]
# The clearance the planned body raise leaves between the rods and their lower stroke end
# over the highest mapped feature (the course files' 40 mm raise over 110 mm leaves 10 mm).
RAISE_CLEARANCE_M = 0.010
METRIC = 'angle_range_deg'


@dataclass(frozen=True)
class StudyConfig:
    """The study's points, seeds and budgets (``FULL`` and ``QUICK``)."""

    seeds: Tuple[int, ...]
    training_seeds: Tuple[int, ...]
    map_offsets_m: Tuple[float, ...]
    map_scales: Tuple[float, ...]
    rho5: Tuple[float, ...]
    varrho: Tuple[float, ...]
    omega_n: Tuple[float, ...]
    zeta: Tuple[float, ...]
    tuning_factors: Tuple[float, ...]
    duration_s: Optional[float] = None      # None: the whole course
    model_errors: Tuple[str, ...] = ()


MODEL_ERRORS: Dict[str, Dict[str, Dict[str, float]]] = {
    # name: {'planner': PlannerConfig changes, 'sim': SimulationParameters changes}
    'nominal': {},
    'planner mass -10 %': {'planner': {'mass_kg': 0.9 * robot.BODY_MASS_KG}},
    'planner mass +10 %': {'planner': {'mass_kg': 1.1 * robot.BODY_MASS_KG}},
    'spring stiffness -30 %': {'sim': {'spring_stiffness_n_per_m':
                                       0.7 * robot.SPRING_STIFFNESS_N_PER_M}},
    'spring stiffness +30 %': {'sim': {'spring_stiffness_n_per_m':
                                       1.3 * robot.SPRING_STIFFNESS_N_PER_M}},
    'force bias 20 N rms': {'sim': {'force_bias_stddev_n': 20.0}},
    'force noise 20 N rms': {'sim': {'force_noise_stddev_n': 20.0}},
    'bias 20 N + noise 20 N': {'sim': {'force_bias_stddev_n': 20.0,
                                       'force_noise_stddev_n': 20.0}},
    'actuator lag 50 ms': {'sim': {'cylinder_time_constant_s': 0.05}},
    'actuator lag 100 ms': {'sim': {'cylinder_time_constant_s': 0.10}},
}
# Errors that exist only on the funnel controller's side (the baseline has no planner).
FUNNEL_ONLY_ERRORS = ('planner mass -10 %', 'planner mass +10 %')

FULL = StudyConfig(
    seeds=(1, 2, 3, 4, 5), training_seeds=(101, 102),
    map_offsets_m=(0.0, 0.025, 0.05, 0.075, 0.10), map_scales=(0.9, 1.0, 1.1),
    rho5=(0.05, 0.2, 0.5, 0.9), varrho=(0.1, 0.4, 0.7, 0.95),
    omega_n=(5.0, 10.0, 20.0, 40.0), zeta=(0.5, 0.8, 1.1),
    tuning_factors=(0.5, 1.0, 2.0), model_errors=tuple(MODEL_ERRORS))
QUICK = StudyConfig(
    seeds=(1, 2), training_seeds=(101,), map_offsets_m=(0.0, 0.10), map_scales=(1.0, 1.1),
    rho5=(0.2, 0.7), varrho=(0.4, 0.7), omega_n=(10.0, 20.0), zeta=(0.8,),
    tuning_factors=(1.0, 2.0), duration_s=5.0,
    model_errors=('nominal', 'planner mass +10 %', 'spring stiffness -30 %'))


# ---------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One fast-path run, picklable (a task of the pool)."""

    controller: str                       # funnel | impedance
    course: str
    seed: int
    funnel: Tuple[float, float, float] = PAPER_BEST
    funnel_options: Tuple[Tuple[str, float], ...] = ()
    planner: Tuple[Tuple[str, float], ...] = ()
    impedance: Tuple[float, float, float] = PAPER_IMPEDANCE
    sim: Tuple[Tuple[str, float], ...] = ()
    map_offset_m: Optional[float] = None  # None: the course file's map
    map_scale: Optional[float] = None
    duration_s: Optional[float] = None
    force_reference: str = 'static'


def planner_config(omega_n: float = 20.0, zeta: float = 0.8, **changes) -> PlannerConfig:
    """Return the planner settings for posture gains omega_n [rad/s], zeta (both axes)."""
    kp, kd = omega_n ** 2, 2.0 * zeta * omega_n
    return replace(PlannerConfig(), kp_roll=kp, kd_roll=kd, kp_pitch=kp, kd_pitch=kd,
                   **changes)


def planned_raise_m(course: Course, height_scale: float,
                    clearance_m: float = RAISE_CLEARANCE_M) -> float:
    """
    Return the body raise planned from a terrain map that scales heights by ``height_scale``.

    The rods must be able to retract over the highest mapped feature and keep
    ``clearance_m`` above their lower stroke end: raise = s h_max - (e_w - e_min) + clearance
    (at least 0). With the exact 110 mm map this is the course files' 40 mm.
    """
    needed = height_scale * course.max_height_m() \
        - (robot.WORKING_EXTENSION_M - robot.STROKE_M[0]) + clearance_m
    return max(0.0, needed)


def course_with_map(name: str, seed: int, offset_m: Optional[float],
                    scale: Optional[float]) -> Course:
    """Return the course with its map error replaced and the body raise planned from it."""
    course = load_course(name, seed=seed)
    if offset_m is None and scale is None:
        return course
    spec = course.foot_spec
    offset = spec.map_x_error_m if offset_m is None else float(offset_m)
    s = spec.map_height_scale if scale is None else float(scale)
    course.foot_spec = replace(spec, map_x_error_m=offset, map_height_scale=s,
                               body_raise_m=planned_raise_m(course, s))
    return course


def run_case(case: Case) -> Dict[str, float]:
    """Run one case; return its figures (angle ranges [deg], events, violations, ...)."""
    planner_changes = dict(case.planner)
    omega_n = planner_changes.pop('omega_n', 20.0)
    zeta = planner_changes.pop('zeta', 0.8)
    m, c, k = case.impedance
    course = course_with_map(case.course, case.seed, case.map_offset_m, case.map_scale)
    run = run_robot_fast(course, case.controller, case.funnel, seed=case.seed,
                         duration_s=case.duration_s,
                         planner_config=planner_config(omega_n, zeta, **planner_changes),
                         impedance_config=replace(ImpedanceConfig(), m=m, c=c, k=k),
                         sim_params=SimulationParameters().with_(**dict(case.sim)),
                         force_reference=case.force_reference,
                         funnel_options=dict(case.funnel_options))
    s = run.summary()
    rods = run.rod_extension_m
    low, high = robot.STROKE_M
    at_end = (rods <= low + 1e-4) | (rods >= high - 1e-4)
    err = run.force_error_n[run.time_s >= 1.0]
    return {'angle_range_deg': s['angle_range_deg'], 'roll_range_deg': s['roll_range_deg'],
            'pitch_range_deg': s['pitch_range_deg'], 'events': float(sum(s['events'])),
            'violations': float(sum(s['violations'])),
            'leg1_force_error_range_n': float(np.ptp(err[:, 0])),
            'max_force_error_n': float(np.max(np.abs(err))),
            'stroke_end_fraction': float(np.mean(at_end))}


# ---------------------------------------------------------------------------------------
# The pool and its progress
# ---------------------------------------------------------------------------------------
class Progress:
    """
    Runs done / total of the whole study and the time left, printed every ``period_s``.

    ``total`` is the planned number of runs (:func:`planned_runs`); runs shared by two parts
    are run once, so the study may end a little before the total.
    """

    def __init__(self, total: int, period_s: float = 5.0,
                 out: Callable[[str], None] = print) -> None:
        self.total = max(1, int(total))
        self.label = ''
        self.done = 0
        self.period_s = period_s
        self._out = out
        self._t0 = time.perf_counter()
        self._last = -math.inf

    def tick(self, last_of_part: bool = False) -> None:
        """Count one finished run; print a line when due (and at the end of a part)."""
        self.done += 1
        self.total = max(self.total, self.done)
        now = time.perf_counter()
        if now - self._last < self.period_s and not last_of_part:
            return
        self._last = now
        elapsed = now - self._t0
        left = elapsed / self.done * (self.total - self.done)
        self._out(f'[study] {self.done}/{self.total} runs ({self.label}), {elapsed:.0f} s, '
                  f'about {left:.0f} s left')


def run_cases(cases: Sequence[Case], workers: int, progress: Optional[Progress] = None
              ) -> List[Dict[str, float]]:
    """Run every case (in a process pool when ``workers`` > 1); results in case order."""
    progress = progress or Progress(len(cases))
    results: List[Optional[Dict[str, float]]] = [None] * len(cases)
    if workers <= 1:
        for i, case in enumerate(cases):
            results[i] = run_case(case)
            progress.tick(i == len(cases) - 1)
    else:
        with multiprocessing.get_context('fork').Pool(workers) as pool:
            for n, (i, result) in enumerate(pool.imap_unordered(_indexed,
                                                                list(enumerate(cases)))):
                results[i] = result
                progress.tick(n == len(cases) - 1)
    return [r for r in results if r is not None]


def _indexed(item: Tuple[int, Case]) -> Tuple[int, Dict[str, float]]:
    return item[0], run_case(item[1])


# ---------------------------------------------------------------------------------------
# Statistics over seeds
# ---------------------------------------------------------------------------------------
def stats(values: Iterable[float]) -> Dict[str, float]:
    """Return n, mean, sd (sample, ddof 1; 0 for one value), min, max."""
    v = np.asarray(list(values), dtype=float)
    return {'n': int(v.size), 'mean': float(v.mean()),
            'sd': float(v.std(ddof=1)) if v.size > 1 else 0.0,
            'min': float(v.min()), 'max': float(v.max())}


def fmt(s: Dict[str, float], digits: int = 2) -> str:
    """Return ``mean +- sd [min, max]``."""
    return (f'{s["mean"]:.{digits}f} ± {s["sd"]:.{digits}f} '
            f'[{s["min"]:.{digits}f}, {s["max"]:.{digits}f}]')


def course_mean(results: Dict[Tuple, Dict[str, float]], key: Tuple, seeds: Sequence[int],
                metric: str = METRIC) -> List[float]:
    """Return per seed the metric averaged over the two slope courses."""
    return [float(np.mean([results[key + (course, seed)][metric]
                           for course in SLOPE_COURSES])) for seed in seeds]


# ---------------------------------------------------------------------------------------
# The terrain's disturbance budget of a course
# ---------------------------------------------------------------------------------------
def course_disturbance(course: Course, speed_m_per_s: float = 0.3,
                       params: Optional[SimulationParameters] = None,
                       step_m: float = 0.001) -> List[TerrainDisturbance]:
    """
    Return each leg's terrain disturbance budget on a course (1 mm sampling of its path).

    :param course: the course (its real terrain, not the map)
    :param speed_m_per_s: the robot's speed
    :param params: the spring K and B (default: the mock robot's)
    """
    p = params or SimulationParameters()
    points = np.asarray(p.geometry.body_points_m, dtype=float)
    out = []
    for x_i, y_i in points[:, :2]:
        xs = np.arange(course.start_x_m + x_i, course.end_x_m + x_i, step_m)
        heights = course.height_m(xs, np.full(xs.shape, y_i))
        out.append(terrain_disturbance(xs, heights, speed_m_per_s,
                                       p.spring_stiffness_n_per_m,
                                       p.spring_damping_n_s_per_m))
    return out


def theorem1(funnel: Sequence[float], disturbances: Sequence[TerrainDisturbance],
             **options) -> Dict[str, object]:
    """Return the Theorem 1 verdict of a funnel set on every leg of a course."""
    params = make_parameters(*funnel, **options)
    checks = [check_terrain(params, d) for d in disturbances]
    worst = max(range(len(checks)), key=lambda i: disturbances[i].rate_n_per_s)
    return {'inside': all(c.inside for c in checks),
            'legs_inside': [bool(c.inside) for c in checks],
            'rate_n_per_s': max(d.rate_n_per_s for d in disturbances),
            'jump_n': max(d.jump_n for d in disturbances),
            'omega_n_per_s': checks[worst].report.omega_n_per_s,
            'rho5_bound': checks[worst].report.rho5_bound,
            'varpi_n': checks[worst].report.varpi_n,
            'reasons_worst_leg': list(checks[worst].reasons),
            'inside_without_terrain': check_terrain(
                params, TerrainDisturbance(0.0, 0.0, 0.0, 0.0)).inside}


# ---------------------------------------------------------------------------------------
# Parts of the study
# ---------------------------------------------------------------------------------------
@dataclass
class Table:
    """A table: a title, a header, rows of cells, CSV rows of numbers."""

    name: str
    title: str
    header: List[str]
    rows: List[List[str]] = field(default_factory=list)
    csv_header: List[str] = field(default_factory=list)
    csv_rows: List[List[object]] = field(default_factory=list)
    note: str = ''

    def markdown(self) -> str:
        """Return the table in Markdown."""
        lines = [f'### {self.title}', '']
        if self.note:
            lines += [self.note, '']
        lines.append('| ' + ' | '.join(self.header) + ' |')
        lines.append('|' + '---|' * len(self.header))
        lines += ['| ' + ' | '.join(r) + ' |' for r in self.rows]
        return '\n'.join(lines) + '\n'


def _stats_csv(prefix: List[object], s: Dict[str, float]) -> List[object]:
    return prefix + [s['n'], s['mean'], s['sd'], s['min'], s['max']]


STATS_CSV = ['n', 'mean', 'sd', 'min', 'max']
FORCE_TESTS = {1: PAPER_FUNNEL_SETS[0], 2: PAPER_FUNNEL_SETS[1], 3: PAPER_FUNNEL_SETS[2]}
POSTURE_TESTS = {4: ('impedance', 'parallel', PAPER_BEST),
                 5: ('funnel', 'parallel', PAPER_FUNNEL_SETS[2]),
                 6: ('funnel', 'parallel', PAPER_FUNNEL_SETS[0]),
                 7: ('impedance', 'separated', PAPER_BEST),
                 8: ('funnel', 'separated', PAPER_FUNNEL_SETS[2]),
                 9: ('funnel', 'separated', PAPER_FUNNEL_SETS[0])}


class Study:
    """The study's parts over one configuration; results in ``self.summary``."""

    def __init__(self, config: StudyConfig, workers: int, cache_path: str = '') -> None:
        self.config = config
        self.workers = workers
        self.summary: Dict[str, object] = {'config': asdict(config), 'workers': workers}
        self.tables: List[Table] = []
        self.figures: List[str] = []
        self._cache: Dict[Case, Dict[str, float]] = {}
        self.cache_path = cache_path
        if cache_path and os.path.exists(cache_path):
            # Runs of an earlier study (same code): only the tables are made again.
            with open(cache_path, 'rb') as handle:
                self._cache.update(pickle.load(handle))
        self.progress = Progress(planned_runs(config))

    def _run(self, cases: Sequence[Case], label: str) -> Dict[Case, Dict[str, float]]:
        todo = [c for c in dict.fromkeys(cases) if c not in self._cache]
        self.progress.label = label
        for case, result in zip(todo, run_cases(todo, self.workers, self.progress)
                                if todo else []):
            self._cache[case] = result
        if todo and self.cache_path:
            with open(self.cache_path, 'wb') as handle:
                pickle.dump(self._cache, handle)
        return {c: self._cache[c] for c in cases}

    def _case(self, controller: str, course: str, seed: int, **kwargs) -> Case:
        return Case(controller, course, seed, duration_s=self.config.duration_s, **kwargs)

    # -- Tests 1-9 over seeds ------------------------------------------------------------
    def seeds(self) -> None:
        """Run Tests 1-9 at the paper's points over the evaluation seeds."""
        cfg = self.config
        cases = {}
        for test, funnel in FORCE_TESTS.items():
            for seed in cfg.seeds:
                cases[(test, seed)] = self._case('funnel', 'rough', seed, funnel=funnel)
        for test, (controller, course, funnel) in POSTURE_TESTS.items():
            for seed in cfg.seeds:
                cases[(test, seed)] = self._case(controller, course, seed, funnel=funnel)
        res = self._run(list(cases.values()), 'Tests 1-9 over seeds')
        out: Dict[str, object] = {}
        table = Table('seeds', f'Tests 1-9 over {len(cfg.seeds)} seeds (mean ± sd [min, max])',
                      ['test', 'controller', 'course', 'figure', 'over seeds'],
                      csv_header=['test', 'figure'] + STATS_CSV)
        for test in list(FORCE_TESTS) + list(POSTURE_TESTS):
            if test in FORCE_TESTS:
                a, b, xi = FORCE_TESTS[test]
                metric, what, course, name = ('leg1_force_error_range_n', 'E-force range, leg 1 '
                                              '(N)', 'rough', f'FC [{a:g}, {b:g}, {xi:g}]')
                digits = 1
            else:
                controller, course, funnel = POSTURE_TESTS[test]
                metric, what, digits = METRIC, 'angle range (deg)', 2
                name = ('IC [114.0, 62.5, 109.0] + PFT' if controller == 'impedance' else
                        f'FC [{funnel[0]:g}, {funnel[1]:g}, {funnel[2]:g}]')
            values = [res[cases[(test, seed)]][metric] for seed in cfg.seeds]
            s = stats(values)
            events = stats(res[cases[(test, seed)]]['events'] for seed in cfg.seeds)
            violations = sum(res[cases[(test, seed)]]['violations'] for seed in cfg.seeds)
            out[str(test)] = {'metric': metric, 'stats': s, 'values': values,
                              'events': events, 'violations': violations}
            table.rows.append([str(test), name, course, what, fmt(s, digits)])
            table.csv_rows.append(_stats_csv([test, metric], s))
        self.summary['seeds'] = out
        self.tables.append(table)

    # -- Theorem 1 with the terrain ------------------------------------------------------
    def theorem1(self) -> None:
        """Per test: the terrain's disturbance budget and the corrected Theorem 1."""
        out: Dict[str, object] = {}
        table = Table('theorem1', 'Theorem 1 with the terrain (per test, worst leg)',
                      ['test', 'funnel', 'course', 'sup\\|d\\| (N/s)', 'kink step (N)',
                       'Omega (N/s)', 'rho5 bound', 'varpi (N)', 'with d = 0', 'with terrain',
                       'violations seen'],
                      csv_header=['test', 'course', 'rate_n_per_s', 'jump_n', 'omega_n_per_s',
                                  'rho5_bound', 'varpi_n', 'inside_without_terrain',
                                  'inside', 'violations'],
                      note='kp·Û = 10 000 N/s; sup\\|Ḟ*\\| = 2000 N/s (the rate limit of the '
                           'planner); rough ground: seed 1 of the evaluation seeds, the worst '
                           'over the seeds in summary.json.')
        seeds_summary = self.summary.get('seeds', {})
        for test in (1, 2, 3, 5, 6, 8, 9):
            funnel = FORCE_TESTS[test] if test in FORCE_TESTS else POSTURE_TESTS[test][2]
            course = 'rough' if test in FORCE_TESTS else POSTURE_TESTS[test][1]
            seeds = self.config.seeds if course == 'rough' else self.config.seeds[:1]
            verdicts = [theorem1(funnel, course_disturbance(load_course(course, seed=seed)))
                        for seed in seeds]
            verdict = max(verdicts, key=lambda v: v['rate_n_per_s'])
            seen = seeds_summary.get(str(test), {}).get('violations', math.nan)
            verdict['violations_seen'] = seen
            out[str(test)] = verdict
            table.rows.append([
                str(test), f'[{funnel[0]:g}, {funnel[1]:g}, {funnel[2]:g}]', course,
                f'{verdict["rate_n_per_s"]:.0f}', f'{verdict["jump_n"]:.0f}',
                f'{verdict["omega_n_per_s"]:.0f}', f'{verdict["rho5_bound"]:.3f}',
                f'{verdict["varpi_n"]:.1f}',
                'inside' if verdict['inside_without_terrain'] else 'outside',
                'inside' if verdict['inside'] else 'outside', f'{seen:g}'])
            table.csv_rows.append([test, course, verdict['rate_n_per_s'], verdict['jump_n'],
                                   verdict['omega_n_per_s'], verdict['rho5_bound'],
                                   verdict['varpi_n'], verdict['inside_without_terrain'],
                                   verdict['inside'], seen])
        self.summary['theorem1'] = out
        self.tables.append(table)

    # -- map error -----------------------------------------------------------------------
    def map_error(self) -> None:
        """Sweep the map error of the baseline (offset x scale) against the blind funnel."""
        cfg = self.config
        ic = {(dx, s, course, seed): self._case('impedance', course, seed, map_offset_m=dx,
                                                map_scale=s)
              for dx in cfg.map_offsets_m for s in cfg.map_scales
              for course in SLOPE_COURSES for seed in cfg.seeds}
        fc = {(course, seed): self._case('funnel', course, seed)
              for course in SLOPE_COURSES for seed in cfg.seeds}
        res = self._run(list(ic.values()) + list(fc.values()), 'map error sweep')
        fc_per_seed = [float(np.mean([res[fc[(course, seed)]][METRIC]
                                      for course in SLOPE_COURSES])) for seed in cfg.seeds]
        fc_stats = stats(fc_per_seed)
        grid = np.zeros((len(cfg.map_scales), len(cfg.map_offsets_m)))
        cells: Dict[str, object] = {}
        table = Table('map_error', 'Map error of the preset foot trajectory: IC angle range, '
                      'mean of both slope courses (deg)',
                      ['height scale \\ offset'] + [f'{dx * 100:g} cm'
                                                    for dx in cfg.map_offsets_m],
                      csv_header=['offset_m', 'scale'] + STATS_CSV + ['ic_minus_fc_mean',
                                                                      'stroke_end_fraction'],
                      note=f'The blind funnel controller [750, 7.20, 250]: {fmt(fc_stats)}. '
                           'The body raise is planned from the same map.')
        for j, s in enumerate(cfg.map_scales):
            row = [f'{s:g}']
            for i, dx in enumerate(cfg.map_offsets_m):
                per_seed = [float(np.mean([res[ic[(dx, s, course, seed)]][METRIC]
                                           for course in SLOPE_COURSES])) for seed in cfg.seeds]
                st = stats(per_seed)
                stroke = float(np.mean([res[ic[(dx, s, course, seed)]]['stroke_end_fraction']
                                        for course in SLOPE_COURSES for seed in cfg.seeds]))
                grid[j, i] = st['mean']
                cells[f'{dx:g},{s:g}'] = {'offset_m': dx, 'scale': s, 'stats': st,
                                          'ic_minus_fc': st['mean'] - fc_stats['mean'],
                                          'stroke_end_fraction': stroke}
                row.append(fmt(st))
                table.csv_rows.append(_stats_csv([dx, s], st) + [st['mean'] - fc_stats['mean'],
                                                                 stroke])
            table.rows.append(row)
        crossover = {f'{s:g}': crossover_offset(cfg.map_offsets_m, grid[j], fc_stats['mean'])
                     for j, s in enumerate(cfg.map_scales)}
        table.note += ' Crossover offsets per height scale (IC = FC): ' + ', '.join(
            f'{s}: {"none in range" if v is None else f"{v * 100:.1f} cm"}'
            for s, v in crossover.items()) + '.'
        self.summary['map_error'] = {'funnel': fc_stats, 'funnel_per_seed': fc_per_seed,
                                     'cells': cells, 'crossover_offset_m': crossover,
                                     'grid_mean_deg': grid.tolist()}
        self.tables.append(table)
        bands = {f'IC, height scale {sc:g}': _band(
            cfg.map_offsets_m, [cells[f'{dx:g},{sc:g}']['stats'] for dx in cfg.map_offsets_m],
            scale_x=100.0) for sc in cfg.map_scales}
        bands['FC [750, 7.20, 250] (blind)'] = _band(cfg.map_offsets_m,
                                                     [fc_stats] * len(cfg.map_offsets_m),
                                                     scale_x=100.0)
        self._band_plot('map_error_bands', bands, 'map offset (cm)', 'angle range (deg)',
                        'Map error of the baseline (band: min-max over seeds)')
        self._heat_map('map_error_ic_minus_fc', grid - fc_stats['mean'],
                       [f'{dx * 100:g}' for dx in cfg.map_offsets_m],
                       [f'{s:g}' for s in cfg.map_scales], 'map offset (cm)',
                       'map height scale', 'IC - FC angle range (deg); < 0: IC better')

    # -- rho5 x varrho -------------------------------------------------------------------
    def event_parameters(self) -> None:
        """Sweep the event parameters rho5 x varrho, the Theorem 1 region marked."""
        cfg = self.config
        cases = {(r, v, course, seed): self._case(
            'funnel', course, seed, funnel_options=(('rho5', r), ('varrho', v)))
            for r in cfg.rho5 for v in cfg.varrho for course in SLOPE_COURSES
            for seed in cfg.seeds}
        res = self._run(list(cases.values()), 'rho5 x varrho sweep')
        disturbances = {course: course_disturbance(load_course(course))
                        for course in SLOPE_COURSES}
        grid = np.zeros((len(cfg.rho5), len(cfg.varrho)))
        region = np.zeros(grid.shape, dtype=int)     # 0 outside, 1 with d = 0, 2 terrain
        cells = {}
        table = Table('event_parameters', 'Event parameters rho5 x varrho of FC [750, 7.20, '
                      '250]: angle range, mean of both slope courses (deg)',
                      ['rho5 \\ varrho'] + [f'{v:g}' for v in cfg.varrho],
                      csv_header=['rho5', 'varrho'] + STATS_CSV + [
                          'events_mean', 'violations', 'theorem1_without_terrain',
                          'theorem1_with_terrain'],
                      note='Marks: ° inside the corrected Theorem 1 with d = 0 (what the '
                           'configuration claims), * inside with the budget of the terrain on '
                           'both courses; no mark: outside.')
        for i, r in enumerate(cfg.rho5):
            row = [f'{r:g}']
            for j, v in enumerate(cfg.varrho):
                per_seed = course_mean({k: res[c] for k, c in cases.items()}, (r, v), cfg.seeds)
                st = stats(per_seed)
                events = float(np.mean([res[cases[(r, v, c, s)]]['events']
                                        for c in SLOPE_COURSES for s in cfg.seeds]))
                violations = float(sum(res[cases[(r, v, c, s)]]['violations']
                                       for c in SLOPE_COURSES for s in cfg.seeds))
                options = {'rho5': r, 'varrho': v}
                bare = theorem1(PAPER_BEST, disturbances['parallel'], **options)[
                    'inside_without_terrain']
                terrain = all(theorem1(PAPER_BEST, disturbances[c], **options)['inside']
                              for c in SLOPE_COURSES)
                grid[i, j] = st['mean']
                region[i, j] = 2 if terrain else (1 if bare else 0)
                cells[f'{r:g},{v:g}'] = {'stats': st, 'events_mean': events,
                                         'violations': violations,
                                         'theorem1_without_terrain': bare,
                                         'theorem1_with_terrain': terrain}
                mark = '*' if terrain else ('°' if bare else '')
                row.append(fmt(st) + mark)
                table.csv_rows.append(_stats_csv([r, v], st) + [events, violations, bare,
                                                                terrain])
            table.rows.append(row)
        self.summary['event_parameters'] = {'cells': cells, 'grid_mean_deg': grid.tolist(),
                                            'theorem1_region': region.tolist()}
        self.tables.append(table)
        self._band_plot('rho5_bands', {f'varrho {v:g}': _band(
            cfg.rho5, [cells[f'{r:g},{v:g}']['stats'] for r in cfg.rho5]) for v in cfg.varrho},
            'rho5', 'angle range (deg)', 'FC [750, 7.20, 250]: event parameters (band: min-max '
            'over seeds)')
        self._heat_map('rho5_varrho', grid, [f'{v:g}' for v in cfg.varrho],
                       [f'{r:g}' for r in cfg.rho5], 'varrho', 'rho5',
                       'FC angle range (deg); ° Theorem 1 with d = 0, * with the terrain',
                       marks=region)
        # The combined map: IC with map error against FC with rho5 (varrho of the default).
        me = self.summary.get('map_error')
        if me:
            scale = max(cfg.map_scales)
            j_v = int(np.argmin([abs(v - 0.4) for v in cfg.varrho]))
            ic_row = [me['cells'][f'{dx:g},{scale:g}']['stats']['mean']
                      for dx in cfg.map_offsets_m]
            heat = np.array([[ic - grid[i, j_v] for ic in ic_row]
                             for i in range(len(cfg.rho5))])
            self.summary['map_error_x_rho5'] = {'scale': scale, 'varrho': cfg.varrho[j_v],
                                                'ic_minus_fc_deg': heat.tolist()}
            self._heat_map('map_error_x_rho5', heat,
                           [f'{dx * 100:g}' for dx in cfg.map_offsets_m],
                           [f'{r:g}' for r in cfg.rho5], 'map offset (cm), height scale '
                           f'{scale:g}', 'rho5', 'IC - FC angle range (deg); > 0: FC better')

    # -- posture gains -------------------------------------------------------------------
    def gains(self) -> None:
        """Sweep the posture gains omega_n x zeta (the planner of the funnel controller)."""
        cfg = self.config
        cases = {(w, z, course, seed): self._case(
            'funnel', course, seed, planner=(('omega_n', w), ('zeta', z)))
            for w in cfg.omega_n for z in cfg.zeta for course in SLOPE_COURSES
            for seed in cfg.seeds}
        res = self._run(list(cases.values()), 'omega_n x zeta sweep')
        flat = {k: res[c] for k, c in cases.items()}
        table = Table('gains', 'Posture gains of FC [750, 7.20, 250]: angle range, mean of '
                      'both slope courses (deg)',
                      ['omega_n (rad/s) \\ zeta'] + [f'{z:g}' for z in cfg.zeta],
                      csv_header=['omega_n', 'zeta'] + STATS_CSV,
                      note='The baseline (static force reference) does not use the planner.')
        bands: Dict[str, Dict[str, List[float]]] = {}
        cells = {}
        for w in cfg.omega_n:
            row = [f'{w:g}']
            for z in cfg.zeta:
                st = stats(course_mean(flat, (w, z), cfg.seeds))
                cells[f'{w:g},{z:g}'] = st
                row.append(fmt(st))
                table.csv_rows.append(_stats_csv([w, z], st))
                band = bands.setdefault(f'zeta {z:g}', {'x': [], 'mean': [], 'min': [],
                                                        'max': [], 'sd': []})
                band['x'].append(w)
                for key in ('mean', 'min', 'max', 'sd'):
                    band[key].append(st[key])
            table.rows.append(row)
        self.summary['gains'] = cells
        self.tables.append(table)
        self._band_plot('gains', bands, 'omega_n (rad/s)', 'angle range (deg)',
                        'FC [750, 7.20, 250]: posture gains (band: min-max over seeds)')

    # -- model errors --------------------------------------------------------------------
    def model_errors(self) -> None:
        """Model errors on both sides; the planner's mass only on the funnel side."""
        cfg = self.config
        cases = {}
        for name in cfg.model_errors:
            spec = MODEL_ERRORS[name]
            planner = tuple(sorted(spec.get('planner', {}).items()))
            sim = tuple(sorted(spec.get('sim', {}).items()))
            for controller in ('funnel', 'impedance'):
                if controller == 'impedance' and name in FUNNEL_ONLY_ERRORS:
                    continue
                for course in SLOPE_COURSES:
                    for seed in cfg.seeds:
                        cases[(name, controller, course, seed)] = self._case(
                            controller, course, seed, planner=planner, sim=sim)
        res = self._run(list(cases.values()), 'model errors')
        flat = {k: res[c] for k, c in cases.items()}
        table = Table('model_errors', 'Model errors: angle range, mean of both slope courses '
                      '(deg)', ['model error', 'FC [750, 7.20, 250]', 'IC + PFT (map error)',
                                'FC violations'],
                      csv_header=['error', 'controller'] + STATS_CSV + ['violations'],
                      note='Spring stiffness is that of the plant; the funnel controller keeps '
                           'its assumed K = 36 kN/m. Bias: a constant per-sensor offset drawn '
                           'with that standard deviation.')
        out = {}
        for name in cfg.model_errors:
            fc = stats(course_mean(flat, (name, 'funnel'), cfg.seeds))
            violations = sum(flat[(name, 'funnel', c, s)]['violations']
                             for c in SLOPE_COURSES for s in cfg.seeds)
            ic = None if name in FUNNEL_ONLY_ERRORS else stats(
                course_mean(flat, (name, 'impedance'), cfg.seeds))
            out[name] = {'funnel': fc, 'impedance': ic, 'funnel_violations': violations}
            table.rows.append([name, fmt(fc), fmt(ic) if ic else 'n/a (no planner)',
                               f'{violations:g}'])
            table.csv_rows.append(_stats_csv([name, 'funnel'], fc) + [violations])
            if ic:
                table.csv_rows.append(_stats_csv([name, 'impedance'], ic) + [0])
        self.summary['model_errors'] = out
        self.tables.append(table)
        self.summary.setdefault('_figures', []).append(
            {'kind': 'bars', 'name': 'model_errors', 'labels': list(cfg.model_errors),
             'series': {'FC [750, 7.20, 250]': [out[n]['funnel'] for n in cfg.model_errors],
                        'IC + PFT': [out[n]['impedance'] for n in cfg.model_errors]},
             'xlabel': '', 'ylabel': 'angle range (deg)',
             'title': 'Model errors (bars: mean, whiskers: min-max over seeds)'})

    # -- equal tuning effort -------------------------------------------------------------
    def tuning(self) -> None:
        """Both controllers tuned on the same grid budget and objective, then evaluated."""
        cfg = self.config
        factors = cfg.tuning_factors
        grids = {
            'funnel': [tuple(p * f for p, f in zip(PAPER_BEST, fs))
                       for fs in _product(factors, 3)],
            'impedance': [tuple(p * f for p, f in zip(PAPER_IMPEDANCE, fs))
                          for fs in _product(factors, 3)],
        }

        def case(controller, point, course, seed):
            if controller == 'funnel':
                return self._case('funnel', course, seed, funnel=point)
            return self._case('impedance', course, seed, impedance=point)
        train = {(controller, point, course, seed): case(controller, point, course, seed)
                 for controller, points in grids.items() for point in points
                 for course in SLOPE_COURSES for seed in cfg.training_seeds}
        res = self._run(list(train.values()), 'tuning (training seeds)')
        flat = {k: res[c] for k, c in train.items()}
        best = {}
        for controller, points in grids.items():
            scores = {point: float(np.mean(course_mean(flat, (controller, point),
                                                       cfg.training_seeds)))
                      for point in points}
            best[controller] = min(points, key=lambda p: scores[p])
            best[controller + '_training_objective'] = scores[best[controller]]
            best[controller + '_budget'] = len(points) * len(SLOPE_COURSES) * len(
                cfg.training_seeds)
        paper = {'funnel': PAPER_BEST, 'impedance': PAPER_IMPEDANCE}
        evaluate = {(controller, which, course, seed): case(controller, point, course, seed)
                    for controller in grids
                    for which, point in (('tuned', best[controller]),
                                         ('paper', paper[controller]))
                    for course in SLOPE_COURSES for seed in cfg.seeds}
        res = self._run(list(evaluate.values()), 'tuning (evaluation seeds)')
        flat = {k: res[c] for k, c in evaluate.items()}
        table = Table('tuning', 'Equal tuning effort: the same grid (each of three parameters '
                      f'x {", ".join(f"{f:g}" for f in factors)} around the paper\'s point, '
                      f'{len(grids["funnel"])} points), the same objective (angle range, mean '
                      'of both slope courses), training seeds '
                      f'{list(cfg.training_seeds)}, evaluation seeds {list(cfg.seeds)}',
                      ['controller', 'parameters', 'training objective (deg)',
                       'evaluation (deg)'],
                      csv_header=['controller', 'which', 'p1', 'p2', 'p3'] + STATS_CSV)
        out = {}
        for controller in grids:
            for which in ('paper', 'tuned'):
                point = best[controller] if which == 'tuned' else paper[controller]
                st = stats(course_mean(flat, (controller, which), cfg.seeds))
                out[f'{controller}_{which}'] = {'parameters': list(point), 'evaluation': st}
                name = 'FC [a, b, xi]' if controller == 'funnel' else 'IC [m, c, k] + PFT'
                table.rows.append([f'{name}, {which}',
                                   '[' + ', '.join(f'{v:.4g}' for v in point) + ']',
                                   f'{best[controller + "_training_objective"]:.2f}'
                                   if which == 'tuned' else '', fmt(st)])
                table.csv_rows.append(_stats_csv([controller, which] + list(point), st))
        out['budget_runs'] = {c: best[c + '_budget'] for c in grids}
        self.summary['tuning'] = out
        self.tables.append(table)

    # -- the paper's claims --------------------------------------------------------------
    def claims(self) -> List[Dict[str, str]]:
        """Return the paper's four claims, each with a verdict and its evidence."""
        return judge_claims(self.summary)

    # -- figures -------------------------------------------------------------------------
    def _heat_map(self, name, values, xlabels, ylabels, xlabel, ylabel, title,
                  marks=None) -> None:
        self.summary.setdefault('_figures', []).append(
            {'kind': 'heat', 'name': name, 'values': np.asarray(values).tolist(),
             'xlabels': xlabels, 'ylabels': ylabels, 'xlabel': xlabel, 'ylabel': ylabel,
             'title': title, 'marks': None if marks is None else np.asarray(marks).tolist()})

    def _band_plot(self, name, bands, xlabel, ylabel, title) -> None:
        self.summary.setdefault('_figures', []).append(
            {'kind': 'band', 'name': name, 'bands': bands, 'xlabel': xlabel,
             'ylabel': ylabel, 'title': title})


def planned_runs(config: StudyConfig) -> int:
    """Return the number of runs the whole study plans (before sharing runs between parts)."""
    seeds, courses = len(config.seeds), len(SLOPE_COURSES)
    model = sum(1 if name in FUNNEL_ONLY_ERRORS else 2 for name in config.model_errors)
    grid = len(config.tuning_factors) ** 3
    return (9 * seeds
            + len(config.map_offsets_m) * len(config.map_scales) * courses * seeds
            + len(config.rho5) * len(config.varrho) * courses * seeds
            + len(config.omega_n) * len(config.zeta) * courses * seeds
            + model * courses * seeds
            + 2 * grid * courses * len(config.training_seeds) + 2 * courses * seeds)


def _band(x: Sequence[float], per_point: Sequence[Dict[str, float]],
          scale_x: float = 1.0) -> Dict[str, List[float]]:
    return {'x': [v * scale_x for v in x], 'mean': [p['mean'] for p in per_point],
            'min': [p['min'] for p in per_point], 'max': [p['max'] for p in per_point],
            'sd': [p['sd'] for p in per_point]}


def _product(values: Sequence[float], n: int) -> List[Tuple[float, ...]]:
    out: List[Tuple[float, ...]] = [()]
    for _ in range(n):
        out = [prefix + (v,) for prefix in out for v in values]
    return out


def crossover_offset(offsets: Sequence[float], ic_mean: Sequence[float],
                     fc_mean: float) -> Optional[float]:
    """
    Return the smallest map offset where the baseline's mean equals the funnel's.

    Linear interpolation between the two sweep points where IC - FC changes sign; None when
    it keeps its sign over the whole range.
    """
    diff = [float(v) - fc_mean for v in ic_mean]
    for i in range(len(diff) - 1):
        if diff[i] == 0.0:
            return float(offsets[i])
        if diff[i] * diff[i + 1] < 0.0:
            frac = diff[i] / (diff[i] - diff[i + 1])
            return float(offsets[i] + frac * (offsets[i + 1] - offsets[i]))
    if diff and diff[-1] == 0.0:
        return float(offsets[-1])
    return None


def _below(a: Dict[str, float], b: Dict[str, float]) -> str:
    """Return how clearly mean a lies below mean b (two standard errors of the difference)."""
    spread = math.sqrt(a['sd'] ** 2 / max(a['n'], 1) + b['sd'] ** 2 / max(b['n'], 1))
    if a['mean'] + 2.0 * spread < b['mean']:
        return 'below'
    if a['mean'] - 2.0 * spread > b['mean']:
        return 'above'
    return 'tie'


def _paired(a: Sequence[float], b: Sequence[float]) -> str:
    """
    Return whether a lies below b, seed by seed (the same seeds: the same noise and ground).

    'below' when the mean of a - b plus two standard errors of that mean is < 0, 'above'
    when minus two is > 0, else 'tie'.
    """
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    se = float(d.std(ddof=1)) / math.sqrt(d.size) if d.size > 1 else 0.0
    if d.mean() + 2.0 * se < 0.0:
        return 'below'
    if d.mean() - 2.0 * se > 0.0:
        return 'above'
    return 'tie'


def judge_claims(summary: Dict[str, object]) -> List[Dict[str, str]]:
    """
    Judge the paper's four claims from the study's numbers.

    Tests are compared seed by seed (:func:`_paired`: a difference counts when it exceeds
    two standard errors of the mean paired difference); the exact-map comparison, whose
    cells keep only their statistics, uses two standard errors of the difference of means.
    """
    seeds = summary['seeds']
    s = {int(k): v['stats'] for k, v in seeds.items()}
    values = {int(k): v['values'] for k, v in seeds.items()}
    claims = []
    # 1. funnel below impedance.
    parallel = [_paired(values[t], values[4]) for t in (5, 6)]
    separated = [_paired(values[t], values[7]) for t in (8, 9)]
    me = summary.get('map_error', {})
    crossover = me.get('crossover_offset_m', {})
    exact = me.get('cells', {}).get('0,1', {}).get('stats')
    tuned = summary.get('tuning', {})
    evidence = [f'paper point, the map of the course files (5 cm late, 10 % high): FC {fmt(s[6])} '
                f'vs IC {fmt(s[4])} (parallel), FC {fmt(s[9])} vs IC {fmt(s[7])} (separated)']
    if exact and me.get('funnel'):
        evidence.append(f'exact map: IC {fmt(exact)} vs FC {fmt(me["funnel"])} (both courses)')
    if crossover:
        evidence.append('crossover offset per height scale: ' + ', '.join(
            f'{k}: {"none" if v is None else f"{v * 100:.1f} cm"}' for k, v in crossover.items()))
    if tuned:
        evidence.append(f'after equal tuning: FC {fmt(tuned["funnel_tuned"]["evaluation"])} vs '
                        f'IC {fmt(tuned["impedance_tuned"]["evaluation"])}')
    # Model errors under which the funnel controller loses its lead over the baseline.
    errors = summary.get('model_errors', {})
    nominal_ic = errors.get('nominal', {}).get('impedance')
    lost = [name for name, e in errors.items()
            if (e.get('impedance') or nominal_ic)
            and e['funnel']['mean'] >= (e.get('impedance') or nominal_ic)['mean']]
    if lost:
        evidence.append('the funnel controller loses under: ' + ', '.join(
            f'{name} (FC {fmt(errors[name]["funnel"])})' for name in lost))
    all_below = all(v == 'below' for v in parallel + separated)
    exact_ic_wins = bool(exact and me.get('funnel')
                         and _below(exact, me['funnel']) == 'below')
    if all_below and exact_ic_wins:
        verdict = ('holds only when the terrain map of the baseline is wrong by more than the '
                   'crossover; with an exact map the baseline wins')
    elif all_below:
        verdict = 'holds'
    else:
        verdict = 'does not hold'
    if all_below and lost:
        verdict += '; and only when the model of the planner holds (not under ' + ', '.join(
            lost) + ')'
    claims.append({'claim': 'funnel control keeps the body more level than the impedance '
                            'baseline (Tests 4-9)', 'verdict': verdict,
                   'evidence': '; '.join(evidence)})
    # 2. [750, 7.20, 250] best.
    pair = [_paired(values[6], values[5]), _paired(values[9], values[8])]
    best_tuned = tuned.get('funnel_tuned', {}).get('parameters')
    evidence = [f'parallel: [750, 7.20, 250] {fmt(s[6])} vs [600, 7.20, 400] {fmt(s[5])} '
                f'({pair[0]})', f'separated: {fmt(s[9])} vs {fmt(s[8])} ({pair[1]})']
    if best_tuned:
        evidence.append('best funnel set of the tuning grid: [' + ', '.join(
            f'{v:.4g}' for v in best_tuned) + ']')
    if all(p == 'below' for p in pair):
        verdict = 'holds'
    elif all(p == 'tie' for p in pair):
        verdict = 'does not hold: the two sets tie within the spread over seeds'
    else:
        names = dict(zip(SLOPE_COURSES, pair))
        words = {'below': 'better', 'tie': 'a tie', 'above': 'worse'}
        where = ', '.join(f'{words[v]} on the {c} course' for c, v in names.items())
        verdict = ('does not hold' if 'below' not in pair else 'holds only on one course') + \
            ': [750, 7.20, 250] is ' + where
    claims.append({'claim': '[750, 7.20, 250] is the best funnel set', 'verdict': verdict,
                   'evidence': '; '.join(evidence)})
    # 3. a smaller b widens the force error (Test 2 above Test 1).
    v1, v2 = values[1], values[2]
    rel = _paired(v1, v2)
    every = all(b > a for a, b in zip(v1, v2))
    verdict = ('holds' if rel == 'below' and every else
               'holds on average, not in every seed' if rel == 'below' else 'does not hold')
    claims.append({'claim': 'a smaller b widens the force error (Test 2 above Test 1)',
                   'verdict': verdict + f' (ratio {s[2]["mean"] / s[1]["mean"]:.2f}; the '
                                        'paper: 2.39)',
                   'evidence': f'E-force range of leg 1: Test 1 {fmt(s[1], 1)} N, Test 2 '
                               f'{fmt(s[2], 1)} N; Test 2 larger in '
                               f'{sum(b > a for a, b in zip(v1, v2))} of {len(v1)} seeds'})
    # 4. Test 1 below Test 3.
    v3 = values[3]
    rel = _paired(v1, v3)
    verdict = {'below': 'holds', 'tie': 'does not hold: the two tie within the spread',
               'above': 'does not hold: Test 3 is smaller'}[rel]
    claims.append({'claim': 'Test 1 has a smaller E-force range than Test 3',
                   'verdict': verdict,
                   'evidence': f'Test 1 {fmt(s[1], 1)} N vs Test 3 {fmt(s[3], 1)} N; Test 1 '
                               f'smaller in {sum(a < b for a, b in zip(v1, v3))} of '
                               f'{len(v1)} seeds'})
    return claims


# ---------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------
def write_figures(figures: Sequence[Dict[str, object]], folder: str) -> List[str]:
    """Write the heat maps and band plots as PNG; return their paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    paths = []
    for spec in figures:
        fig, ax = plt.subplots(figsize=(7, 5))
        if spec['kind'] == 'heat':
            values = np.asarray(spec['values'], dtype=float)
            limit = float(np.nanmax(np.abs(values))) or 1.0
            diverging = 'IC - FC' in spec['title']
            image = ax.imshow(values, origin='lower', aspect='auto',
                              cmap='RdBu_r' if diverging else 'viridis',
                              vmin=-limit if diverging else None,
                              vmax=limit if diverging else None)
            fig.colorbar(image, ax=ax)
            ax.set_xticks(range(len(spec['xlabels'])), spec['xlabels'])
            ax.set_yticks(range(len(spec['ylabels'])), spec['ylabels'])
            marks = spec.get('marks')
            for i in range(values.shape[0]):
                for j in range(values.shape[1]):
                    mark = '' if marks is None else {0: '', 1: '°', 2: '*'}[marks[i][j]]
                    ax.text(j, i, f'{values[i, j]:.2f}{mark}', ha='center', va='center',
                            fontsize=8, color='k')
        elif spec['kind'] == 'bars':
            labels = spec['labels']
            width = 0.8 / len(spec['series'])
            for n, (label, series) in enumerate(spec['series'].items()):
                xs = [i + (n - 0.5 * (len(spec['series']) - 1)) * width
                      for i, v in enumerate(series) if v]
                kept = [v for v in series if v]
                means = np.array([v['mean'] for v in kept])
                ax.bar(xs, means, width, label=label,
                       yerr=[means - [v['min'] for v in kept],
                             np.array([v['max'] for v in kept]) - means], capsize=3)
            ax.set_xticks(range(len(labels)), labels, rotation=35, ha='right', fontsize=8)
            ax.legend()
            ax.grid(alpha=0.3, axis='y')
        else:
            for label, band in spec['bands'].items():
                x = np.asarray(band['x'])
                ax.plot(x, band['mean'], marker='o', label=label)
                ax.fill_between(x, band['min'], band['max'], alpha=0.2)
            ax.legend()
            ax.grid(alpha=0.3)
        ax.set_xlabel(spec['xlabel'])
        ax.set_ylabel(spec['ylabel'])
        ax.set_title(spec['title'], fontsize=9)
        fig.tight_layout()
        path = os.path.join(folder, f'{spec["name"]}.png')
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def write_outputs(study: Study, claims: List[Dict[str, str]], folder: str,
                  realtime: Optional[Dict[str, object]] = None) -> Dict[str, object]:
    """Write study.md, the CSV tables, the figures and summary.json; return the summary."""
    os.makedirs(folder, exist_ok=True)
    figures = study.summary.pop('_figures', [])
    paths = write_figures(figures, folder)
    csvs = []
    for table in study.tables:
        path = os.path.join(folder, f'{table.name}.csv')
        with open(path, 'w', newline='', encoding='utf-8') as handle:
            writer = csv.writer(handle)
            writer.writerow(table.csv_header)
            writer.writerows(table.csv_rows)
        csvs.append(path)
    lines = ['# The study (issue 10)', '',
             f'Seeds {list(study.config.seeds)} (evaluation), '
             f'{list(study.config.training_seeds)} (training); figures are mean ± sd '
             '[min, max] over the seeds.', '', "## The paper's claims", '']
    for c in claims:
        lines += [f'* **{c["claim"]}: {c["verdict"]}.** {c["evidence"]}.']
    lines += ['', '## Tables', '']
    lines += [t.markdown() for t in study.tables]
    if realtime:
        clock = ('the mock robot as the clock (sim_time)' if realtime.get('sim_time') else
                 'wall clock')
        lines += ['### Real-time path', '',
                  f'Tests 4-9 through bringup, every node over ROS topics, {clock}, seeds '
                  f'{realtime["seeds"]}.', '', '| test | angle range over seeds (deg) |',
                  '|---|---|']
        lines += [f'| {t} | {fmt(v)} |' for t, v in realtime['stats'].items()]
        lines.append('')
    lines += ['## Figures', ''] + [f'* `{os.path.basename(p)}`' for p in paths]
    with open(os.path.join(folder, 'study.md'), 'w', encoding='utf-8') as handle:
        handle.write('\n'.join(lines) + '\n')
    summary = dict(study.summary)
    summary['claims'] = claims
    summary['figures'] = paths
    summary['tables_csv'] = csvs
    if realtime:
        summary['realtime'] = realtime
    with open(os.path.join(folder, 'summary.json'), 'w', encoding='utf-8') as handle:
        json.dump(summary, handle, indent=2, default=_json_default)
    return summary


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def run_realtime_seeds(seeds: Sequence[int], domain_id: int,
                       sim_time: bool = False) -> Dict[str, object]:
    """Run Tests 4-9 on the real-time path (bringup over ROS topics) for each seed."""
    from bitnaza_posture.system.experiments import run_realtime
    per_test: Dict[str, List[float]] = {}
    for seed in seeds:
        out = run_realtime(seed=seed, domain_id=domain_id, sim_time=sim_time)
        for test, s in out.items():
            per_test.setdefault(str(test), []).append(float(s.get(METRIC, math.nan)))
    return {'seeds': list(seeds), 'sim_time': sim_time, 'values': per_test,
            'stats': {t: stats(v) for t, v in per_test.items()}}


PARTS = ('seeds', 'theorem1', 'map_error', 'event_parameters', 'gains', 'model_errors',
         'tuning')


def run_study(config: StudyConfig, workers: int, parts: Sequence[str] = PARTS,
              cache_path: str = '') -> Tuple[Study, List[Dict[str, str]]]:
    """Run the study's parts; return the study and the claims."""
    study = Study(config, workers, cache_path)
    for part in PARTS:
        if part in parts:
            getattr(study, part)()
    claims = study.claims() if 'seeds' in parts else []
    return study, claims


def main(argv=None) -> int:
    """Run the study and write the results folder."""
    parser = argparse.ArgumentParser(description='The study of issue 10 (fast path).')
    parser.add_argument('--out', default=os.path.join('results', 'study'))
    parser.add_argument('--quick', action='store_true',
                        help='a few points, 2 seeds, short courses (the CI test)')
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1)
    parser.add_argument('--realtime-seeds', type=int, default=0,
                        help='also run Tests 4-9 on the real-time path for this many seeds')
    parser.add_argument('--domain', type=int, default=int(os.environ.get('ROS_DOMAIN_ID',
                                                                         '62')))
    parser.add_argument('--realtime-sim-time', action='store_true',
                        help='real-time path with the mock as the clock (a loaded machine)')
    parser.add_argument('--cache', default='',
                        help='keep the runs in this pickle file and reuse them (tables only)')
    args, _ = parser.parse_known_args(argv)
    config = QUICK if args.quick else FULL
    wall0 = time.perf_counter()
    study, claims = run_study(config, max(1, args.workers), cache_path=args.cache)
    realtime = run_realtime_seeds(config.seeds[:args.realtime_seeds], args.domain,
                                  args.realtime_sim_time) if args.realtime_seeds > 0 else None
    study.summary['wall_s'] = time.perf_counter() - wall0
    write_outputs(study, claims, args.out, realtime)
    for c in claims:
        print(f'[study] {c["claim"]}: {c["verdict"]}')
    print(f'[study] {study.summary["wall_s"]:.0f} s with {args.workers} processes; results in '
          f'{args.out}/ (study.md, summary.json, *.csv, *.png)', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
