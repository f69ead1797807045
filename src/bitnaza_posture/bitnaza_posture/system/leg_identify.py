"""
The ``leg_identify`` executable: measure the legs, derive a feasible funnel parameter file.

Thin over :mod:`bitnaza_posture.identification`. With the legs enabled (``/legs/enable``)
and the robot standing on flat ground, and no controller running, the node moves one leg at
a time with a small PRBS of rod-velocity steps on ``/leg_<i>/cylinder_command`` (zero for
every other leg, every sample), answering each ``/legs/force`` + ``/legs/cylinder_state``
sample. Any force or stroke limit, a stale or invalid sensor, the legs being disabled, or
Ctrl-C stops it at once: from then on it commands zero velocity to every leg until it
exits (and the driver's command timeout holds them there after that).

Before moving it refuses, with the reason, when the drivers' ``/diagnostics`` do not say the
legs are enabled, when a leg carries less than ``ground_force_min_n`` (not on the ground),
or when another node publishes on a cylinder command topic.

At the end it writes to ``output_dir``: ``identification.md`` (the estimates per leg, the
Theorem 1 region, the chosen funnel set, figures of the fits over the data),
``funnel_controller_identified.yaml`` (loads with ``--params-file`` into every
funnel_controller) and ``identification.json``. Exit code 0 when identified, 1 when refused
or aborted, 2 on invalid parameters.
"""
import enum
import json
import math
import os
import sys
import time
from dataclasses import asdict
from typing import Dict, List, Optional

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import JointState

from bitnaza_drivers.mock.courses import CourseError, load_course
from bitnaza_msgs_py import contract, robot
from bitnaza_msgs_py.messages import (build_cylinder_command, joint_values,
                                      parse_leg_forces, seconds_from_time)
from bitnaza_msgs_py.node_tools import (destroy_nodes, init_process, make_executor,
                                        ParameterSet)
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture import funnel
from bitnaza_posture import identification as ident

ENABLED_SOURCES = ('leg_can_driver', 'mock_hardware')
# The graph's name for an endpoint whose node it has not (or no longer) discovered.
UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'


class RunState(enum.Enum):
    """Where the identification stands."""

    WAITING = 'waiting'
    RUNNING = 'running'
    STOPPING = 'stopping'       # zero velocity to every leg, then exit
    FINISHED = 'finished'


class Outcome(enum.Enum):
    """How the run ended."""

    NONE = 'none'
    IDENTIFIED = 'identified'
    REFUSED = 'refused'
    ABORTED = 'aborted'


def parse_legs(text: str) -> List[int]:
    """Parse '1,2,3' into legs; raise ValueError on unknown or repeated legs."""
    legs = [int(x) for x in str(text).split(',') if x.strip()]
    if not legs or len(set(legs)) != len(legs) or any(
            leg not in contract.LEG_NUMBERS for leg in legs):
        raise ValueError(f'legs {text!r}: a comma-separated list of distinct legs 1..6')
    return legs


class LegIdentifyNode(Node):
    """Moves one leg at a time, records, fits, writes the report and the parameter file."""

    def __init__(self, **kwargs) -> None:
        """Create the node; it starts by itself once the preconditions hold."""
        super().__init__('leg_identify', **kwargs)
        self.state = RunState.WAITING
        self.outcome = Outcome.NONE
        self.reason = ''
        self.records: Dict[int, ident.LegRecord] = {}
        self.results: Dict[str, object] = {}
        self.report_path = ''
        self.yaml_path = ''
        self.leg: Optional[int] = None
        self.enabled: Optional[bool] = None
        self._driver_status = ''
        self._excitation: Optional[ident.LegExcitation] = None
        self._queue: List[int] = []
        self._leg_t0: Optional[float] = None
        self._force: Optional[tuple] = None
        self._force_stamp: Optional[float] = None
        self._state_msg: Optional[JointState] = None
        self._state_stamp: Optional[float] = None
        self._last_tick_stamp: Optional[float] = None
        self._unpaired = 0
        self._last_sample_mono: Optional[float] = None
        self._started_mono = time.monotonic()
        self._watchdog_mono: Optional[float] = None
        self._stop_mono: Optional[float] = None
        self.stopped_at_stamp_s: Optional[float] = None
        p = ParameterSet(self)
        d = ident.ExcitationConfig()
        s = ident.SafetyLimits()
        p.declare_string('legs', '1,2,3,4,5,6', 'legs to identify, one at a time',
                         read_only=True)
        p.declare_float('amplitude_m_per_s', d.amplitude_m_per_s, 'rod velocity of each '
                        'PRBS step', 'm/s', 0.001, 0.05, read_only=True)
        p.declare_float('bit_s', d.bit_s, 'PRBS bit period', 's', 0.02, 1.0, read_only=True)
        p.declare_float('duration_s', d.duration_s, 'PRBS time per leg', 's', 0.5, 60.0,
                        read_only=True)
        p.declare_float('settle_s', d.settle_s, 'hold before the PRBS (force noise)', 's',
                        0.2, 10.0, read_only=True)
        p.declare_float('stroke_band_m', d.stroke_band_m, 'largest rod excursion from its '
                        'start', 'm', 0.0005, 0.02, read_only=True)
        p.declare_float('return_s', d.return_s, 'time to drive back to the start', 's', 0.2,
                        10.0, read_only=True)
        p.declare_int('seed', d.seed, 'PRBS seed', 1, 127, read_only=True)
        p.declare_float('force_min_n', s.force_min_n, 'abort below this force on any leg',
                        'N', 0.0, 5000.0, read_only=True)
        p.declare_float('force_max_n', s.force_max_n, 'abort above this force on any leg',
                        'N', 100.0, 10000.0, read_only=True)
        p.declare_float('stroke_min_m', s.stroke_m[0], 'abort below this rod extension', 'm',
                        0.0, robot.STROKE_M[1], read_only=True)
        p.declare_float('stroke_max_m', s.stroke_m[1], 'abort above this rod extension', 'm',
                        0.0, robot.STROKE_M[1], read_only=True)
        p.declare_float('stale_timeout_s', s.stale_timeout_s, 'abort when no sample came '
                        'for this long', 's', 0.01, 0.5, read_only=True)
        p.declare_float('ground_force_min_n', 200.0, 'every leg must carry this before '
                        'moving (the robot stands on the ground)', 'N', 0.0, 5000.0,
                        read_only=True)
        p.declare_float('start_timeout_s', 5.0, 'refuse when the preconditions do not hold '
                        'within this time', 's', 0.5, 60.0, read_only=True)
        p.declare_string('course', 'parallel', 'course of the disturbance budget (a name or '
                         'a YAML path)', read_only=True)
        p.declare_float('speed_m_per_s', 0.3, 'speed of the disturbance budget', 'm/s', 0.0,
                        3.0, read_only=True)
        p.declare_float('force_rate_bound_n_per_s', funnel.DEFAULT_FORCE_RATE_BOUND_N_PER_S,
                        'sup|dF*/dt| the planner guarantees (its force_rate_limit)', 'N/s',
                        0.0, 1e6, read_only=True)
        p.declare_string('output_dir', 'identification', 'where the report and the '
                         'parameter file are written', read_only=True)
        p.add_check(self._check)
        p.finish()
        v = p.values
        self.params = p
        self.legs = parse_legs(str(v['legs']))
        self._queue = list(self.legs)
        self.excitation_config = ident.ExcitationConfig(
            amplitude_m_per_s=v['amplitude_m_per_s'], bit_s=v['bit_s'],
            duration_s=v['duration_s'], settle_s=v['settle_s'],
            stroke_band_m=v['stroke_band_m'], return_s=v['return_s'], seed=v['seed'])
        self.limits = ident.SafetyLimits(
            force_min_n=v['force_min_n'], force_max_n=v['force_max_n'],
            stroke_m=(v['stroke_min_m'], v['stroke_max_m']),
            stale_timeout_s=v['stale_timeout_s'])
        self._command_pubs = {leg: self.create_publisher(
            JointState, contract.cylinder_command_topic(leg), qos_for(contract.CYLINDER_COMMAND))
            for leg in contract.LEG_NUMBERS}
        self.create_subscription(JointState, contract.LEGS_FORCE.name, self._on_force,
                                 qos_for(contract.LEGS_FORCE))
        self.create_subscription(JointState, contract.LEGS_CYLINDER_STATE.name,
                                 self._on_cylinder_state, qos_for(contract.LEGS_CYLINDER_STATE))
        self.create_subscription(DiagnosticArray, contract.DIAGNOSTICS.name,
                                 self._on_diagnostics, qos_for(contract.DIAGNOSTICS))
        self._timer = self.create_timer(0.02, self._watchdog)
        self.get_logger().info(
            f'leg identification of legs {self.legs}: PRBS +-{v["amplitude_m_per_s"]} m/s, '
            f'band +-{v["stroke_band_m"] * 1e3:.1f} mm, {v["duration_s"]} s per leg; waiting '
            f'for enabled legs and sensor data')

    @staticmethod
    def _check(values: Dict[str, object]) -> Optional[str]:
        try:
            parse_legs(str(values['legs']))
        except ValueError as exc:
            return str(exc)
        if not values['force_min_n'] < values['force_max_n']:  # type: ignore[operator]
            return 'force_min_n must be < force_max_n'
        if not values['stroke_min_m'] < values['stroke_max_m']:  # type: ignore[operator]
            return 'stroke_min_m must be < stroke_max_m'
        return None

    # -- public faces for tests and operators ---------------------------------------------
    @property
    def finished(self) -> bool:
        """Return True once the run has ended and zero velocity has been held."""
        return self.state == RunState.FINISHED

    # -- inputs ---------------------------------------------------------------------------
    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if not status.name.startswith(ENABLED_SOURCES):
                continue
            for kv in status.values:
                if kv.key == 'enabled':
                    self.enabled = kv.value.strip().lower() == 'true'
                    self._driver_status = f'{status.name}: {status.message}'
        if self.state == RunState.RUNNING and self.enabled is False:
            self._abort(f'the legs were disabled ({self._driver_status})')

    def _on_force(self, msg: JointState) -> None:
        try:
            self._force = parse_leg_forces(msg)
        except ValueError:
            self._force = (math.nan,) * contract.LEG_COUNT
        self._force_stamp = seconds_from_time(msg.header.stamp)
        if self._state_stamp == self._force_stamp:
            self._tick()
        else:
            # A source that stamps its two topics differently: answer the force alone
            # after two unpaired samples.
            self._unpaired += 1
            if self._unpaired >= 2 and self._state_msg is not None:
                self._tick()

    def _on_cylinder_state(self, msg: JointState) -> None:
        self._state_msg = msg
        self._state_stamp = seconds_from_time(msg.header.stamp)
        if self._force_stamp == self._state_stamp:
            self._unpaired = 0
            self._tick()

    # -- the cycle ------------------------------------------------------------------------
    def _publish(self, stamp_s: Optional[float], leg: Optional[int], velocity: float) -> None:
        # A command answers a sample and carries its stamp; zero commands sent without a new
        # sample (stopping) carry the clock's time, so the driver's stamp check accepts them.
        stamp = self.get_clock().now().to_msg() if stamp_s is None else \
            rclpy.time.Time(nanoseconds=int(stamp_s * 1e9)).to_msg()
        for other, pub in self._command_pubs.items():
            pub.publish(build_cylinder_command(stamp, other, velocity if other == leg else 0.0))

    def _tick(self) -> None:
        stamp = self._force_stamp
        if stamp is None or self._force is None or self._state_msg is None \
                or stamp == self._last_tick_stamp:
            return
        self._last_tick_stamp = stamp
        self._last_sample_mono = time.monotonic()
        try:
            extension = joint_values(self._state_msg, 'position')
            velocity = joint_values(self._state_msg, 'velocity')
        except ValueError:
            extension = velocity = (math.nan,) * contract.LEG_COUNT
        forces = self._force
        if self.state == RunState.WAITING:
            self._try_start(stamp, forces, extension)
        if self.state != RunState.RUNNING:
            self._publish(stamp, None, 0.0)
            return
        if self._excitation is None or self.leg is None:
            return
        reason = ident.abort_reason(forces, extension, self.limits, 0.0, self.leg,
                                    self._excitation.start_m, self.excitation_config.stroke_band_m)
        if reason:
            self._abort(reason)
            self._publish(stamp, None, 0.0)
            return
        if self._leg_t0 is None:
            self._leg_t0 = stamp
        command = self._excitation.command(stamp - self._leg_t0, extension[self.leg - 1])
        self.records[self.leg].add(stamp - self._leg_t0, extension, velocity, forces, command,
                                   self._excitation.phase)
        self._publish(stamp, self.leg, command)
        if self._excitation.phase == ident.Phase.DONE:
            self._next_leg(extension)

    def _try_start(self, stamp: float, forces, extension) -> None:
        elapsed = time.monotonic() - self._started_mono
        timeout = self.params.values['start_timeout_s']
        others: Dict[int, List[str]] = {}
        for leg, pub in self._command_pubs.items():
            names = sorted({f'{info.node_namespace.rstrip("/")}/{info.node_name}'
                            for info in self.get_publishers_info_by_topic(pub.topic_name)
                            if info.node_name not in (self.get_name(), UNKNOWN_NODE)})
            if names:
                others[leg] = names
        if others:
            self._refuse(f'another node commands legs {sorted(others)}: '
                         f'{", ".join(sorted({n for v in others.values() for n in v}))} '
                         f'(stop the funnel or impedance controllers first)')
            return
        if self.enabled is not True:
            # The operator may still be enabling them: wait, then refuse.
            if elapsed > timeout and self.enabled is False:
                self._refuse(f'the legs are not enabled (call /legs/enable with true first; '
                             f'waited {timeout} s)')
            elif elapsed > timeout:
                self._refuse(f'no /diagnostics from {" or ".join(ENABLED_SOURCES)} saying '
                             f'whether the legs are enabled within {timeout} s')
            return
        ground = self.params.values['ground_force_min_n']
        light = [i for i, f in enumerate(forces, start=1) if not f >= ground]
        if light:
            self._refuse(f'the robot is not on the ground: legs {light} carry less than '
                         f'{ground:.0f} N ({", ".join(f"{f:.0f}" for f in forces)} N)')
            return
        reason = ident.abort_reason(forces, extension, self.limits)
        if reason:
            self._refuse(reason)
            return
        self.state = RunState.RUNNING
        self._next_leg(extension)

    def _next_leg(self, extension) -> None:
        if not self._queue:
            self._finish(Outcome.IDENTIFIED, '')
            return
        self.leg = self._queue.pop(0)
        self.records[self.leg] = ident.LegRecord(self.leg)
        self._excitation = ident.LegExcitation(self.excitation_config, extension[self.leg - 1])
        self._leg_t0 = None
        self.get_logger().info(f'leg {self.leg}: hold, PRBS, return '
                               f'({self._excitation.total_s:.1f} s at most)')

    def _watchdog(self) -> None:
        now = time.monotonic()
        # After a stall of this process its own queue holds the samples that came meanwhile:
        # judge staleness only when the watchdog itself ran on time.
        on_time = self._watchdog_mono is None or \
            now - self._watchdog_mono < 0.5 * self.limits.stale_timeout_s
        self._watchdog_mono = now
        if self.state == RunState.RUNNING and self._last_sample_mono is not None and on_time:
            age = now - self._last_sample_mono
            if age > self.limits.stale_timeout_s:
                self._abort(f'stale sensor data: no sample for {age:.3f} s (limit '
                            f'{self.limits.stale_timeout_s} s)')
        if self.state == RunState.WAITING and self._force is None and \
                now - self._started_mono > self.params.values['start_timeout_s']:
            self._refuse('no /legs/force and /legs/cylinder_state samples (is the driver '
                         'running?)')
        if self.state == RunState.STOPPING:
            # Zero velocity from the timer too: the samples may be what stopped.
            self._publish(None, None, 0.0)
            if self._stop_mono is not None and now - self._stop_mono > 0.3:
                self.state = RunState.FINISHED

    # -- ends -----------------------------------------------------------------------------
    def stop_now(self, reason: str) -> None:
        """Abort from outside (Ctrl-C): zero velocity to every leg at once."""
        if self.state in (RunState.WAITING, RunState.RUNNING):
            self._abort(reason)
        self._publish(None, None, 0.0)

    def _refuse(self, reason: str) -> None:
        self.get_logger().error(f'refused: {reason}')
        self._end(Outcome.REFUSED, reason)

    def _abort(self, reason: str) -> None:
        if self.state not in (RunState.WAITING, RunState.RUNNING):
            return
        self.get_logger().error(f'aborted (legs at zero velocity): {reason}')
        self._end(Outcome.ABORTED, reason)

    def _finish(self, outcome: Outcome, reason: str) -> None:
        self._end(outcome, reason)

    def _end(self, outcome: Outcome, reason: str) -> None:
        self.outcome, self.reason = outcome, reason
        self.state = RunState.STOPPING
        self._stop_mono = time.monotonic()
        self.stopped_at_stamp_s = self._last_tick_stamp
        if self._last_tick_stamp is not None:
            self._publish(None, None, 0.0)
        if outcome == Outcome.IDENTIFIED:
            try:
                self._analyse()
            except (ident.IdentificationError, CourseError, ValueError, OSError) as exc:
                self.outcome, self.reason = Outcome.ABORTED, f'analysis failed: {exc}'
                self.get_logger().error(self.reason)
        if self.records or outcome != Outcome.REFUSED:
            self._write_json()

    def _analyse(self) -> None:
        v = self.params.values
        results = analyse(self.records, str(v['course']), float(v['speed_m_per_s']),
                          float(v['force_rate_bound_n_per_s']))
        self.results = results
        out = str(v['output_dir'])
        os.makedirs(out, exist_ok=True)
        self.yaml_path = os.path.join(out, 'funnel_controller_identified.yaml')
        with open(self.yaml_path, 'w') as f:
            f.write('# funnel_controller parameters from leg_identify (docs/commissioning.md)'
                    '\n')
            yaml.safe_dump(results['yaml'], f, sort_keys=False)
        self.report_path = os.path.join(out, 'identification.md')
        write_report(results, self.records, out)
        choice = results['choice']
        self.get_logger().info(
            f'identified K = {results["stiffness_n_per_m"]:.0f} N/m, lag '
            f'{results["lag_s"] * 1e3:.1f} ms; funnel [{choice["a_n"]:.0f}, '
            f'{choice["b_per_s"]:.2f}, {choice["xi_n"]:.0f}]; wrote {self.report_path} and '
            f'{self.yaml_path}')

    def _write_json(self) -> None:
        out = str(self.params.values['output_dir'])
        os.makedirs(out, exist_ok=True)
        summary = {'outcome': self.outcome.value, 'reason': self.reason,
                   'legs': self.legs,
                   'results': {k: val for k, val in self.results.items() if k != 'yaml'}}
        with open(os.path.join(out, 'identification.json'), 'w') as f:
            json.dump(summary, f, indent=1, default=str)


# -- analysis and report (plain Python, called once at the end) ------------------------------
def analyse(records: Dict[int, ident.LegRecord], course: str, speed_m_per_s: float,
            force_rate_bound_n_per_s: float) -> Dict[str, object]:
    """Fit every leg, combine, derive the budget and the funnel set; return plain values."""
    per_leg = {}
    springs, lags, noises = [], [], []
    for leg, record in sorted(records.items()):
        spring = ident.fit_force_delay(record)
        lag = ident.fit_actuator(record)
        noise = ident.force_noise_rms(record)
        springs.append(spring)
        lags.append(lag)
        noises.append(noise)
        per_leg[leg] = {'spring': asdict(spring), 'actuator': asdict(lag),
                        'noise_rms_n': noise}
    stiffness = float(np.median([s.stiffness_n_per_m for s in springs]))
    damping = float(np.median([s.damping_n_s_per_m for s in springs]))
    k_eff = tuple(float(np.median([s.effective_stiffness_n_per_m[i] for s in springs]))
                  for i in range(contract.LEG_COUNT))
    spring = ident.SpringFit(stiffness, damping, k_eff,
                             float(np.median([s.direct_slope_n_per_m for s in springs])),
                             float(min(s.r_squared for s in springs)),
                             float(max(s.residual_rms_n for s in springs)),
                             int(max(s.delay_samples for s in springs)))
    lag_s = float(max(a.time_constant_s + a.dead_time_s for a in lags))
    noise_rms = float(max(max(n) for n in noises))
    plant = ident.plant_pair(spring)
    rate, jump = course_disturbance(course, speed_m_per_s, stiffness, damping)
    budget = ident.Budget(force_rate_bound_n_per_s=force_rate_bound_n_per_s,
                          disturbance_rate_n_per_s=rate, disturbance_jump_n=jump,
                          noise_rms_n=noise_rms, lag_s=lag_s)
    region = ident.feasible_region(plant, budget)
    choice = ident.closest_feasible_set(plant, budget)
    p = choice.params
    return {
        'per_leg': per_leg, 'stiffness_n_per_m': stiffness, 'damping_n_s_per_m': damping,
        'effective_stiffness_n_per_m': k_eff,
        'time_constant_s': float(np.median([a.time_constant_s for a in lags])),
        'dead_time_s': float(np.median([a.dead_time_s for a in lags])), 'lag_s': lag_s,
        'noise_rms_n': noise_rms, 'force_delay_samples': spring.delay_samples,
        'plant': asdict(plant), 'budget': asdict(budget), 'course': course,
        'speed_m_per_s': speed_m_per_s, 'region': [asdict(r) for r in region],
        'choice': {'a_n': p.a_n, 'b_per_s': p.b_per_s, 'xi_n': p.xi_n, 'rho5': p.rho5,
                   'varrho': p.varrho, 'u_max': p.u_max, 'is_paper_set': choice.is_paper_set,
                   'distance': choice.distance, 'feasible': choice.report.feasible,
                   'summary': choice.report.summary(), 'reasons': list(choice.reasons)},
        'yaml': ident.funnel_yaml(choice)}


def course_disturbance(course: str, speed_m_per_s: float, stiffness_n_per_m: float,
                       damping_n_s_per_m: float):
    """Return (sup|d| [N/s], the largest kink jump [N]) of the course for every wheel path."""
    track = load_course(course)
    points = np.asarray(robot.LegGeometry().body_points_m)
    rate = jump = 0.0
    for x_i, y_i in points[:, :2]:
        xs = np.arange(track.start_x_m + x_i, track.end_x_m + x_i, 0.001)
        heights = track.height_m(xs, np.full(xs.shape, y_i))
        d = funnel.terrain_disturbance(xs, heights, speed_m_per_s, stiffness_n_per_m,
                                       damping_n_s_per_m)
        rate, jump = max(rate, d.rate_n_per_s), max(jump, d.jump_n)
    return rate, jump


def write_report(results: Dict[str, object], records: Dict[int, ident.LegRecord],
                 out: str) -> str:
    """Write identification.md and its figures into ``out``; return the report's path."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    figures = []
    projection = ident.body_free_projection()
    for leg, record in sorted(records.items()):
        data = record.arrays()
        fit = results['per_leg'][leg]  # type: ignore[index]
        spring, lag = fit['spring'], fit['actuator']
        fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
        t = data['t']
        settle = data['settle']
        dx = data['x'] - (data['x'][settle].mean(axis=0) if settle.any() else data['x'][0])
        df = data['f'] - (data['f'][settle].mean(axis=0) if settle.any() else data['f'][0])
        model = spring['stiffness_n_per_m'] * (dx @ projection.T) \
            + spring['damping_n_s_per_m'] * (data['v'] @ projection.T)
        j = leg - 1
        axes[0].plot(t, data['u'], label='command')
        axes[0].plot(t, data['v'][:, j], label='rod velocity')
        axes[0].set_ylabel('m/s')
        axes[0].legend(loc='upper right')
        axes[0].set_title(f'leg {leg}: lag {lag["time_constant_s"] * 1e3:.1f} ms, dead time '
                          f'{lag["dead_time_s"] * 1e3:.1f} ms')
        axes[1].plot(t, (df @ projection.T)[:, j], '.', markersize=2, label='force (body-free)')
        axes[1].plot(t, model[:, j], label=f'K = {spring["stiffness_n_per_m"]:.0f} N/m fit')
        axes[1].set_ylabel('N')
        axes[1].legend(loc='upper right')
        axes[2].plot(t, dx[:, j] * 1e3, label='rod extension change')
        axes[2].set_ylabel('mm')
        axes[2].set_xlabel('s')
        axes[2].legend(loc='upper right')
        fig.tight_layout()
        name = f'identification_leg_{leg}.png'
        fig.savefig(os.path.join(out, name), dpi=90)
        plt.close(fig)
        figures.append((leg, name))
    choice = results['choice']
    plant = results['plant']
    budget = results['budget']
    lines = [
        '# Leg identification', '',
        f'Legs {", ".join(str(leg) for leg in sorted(records))}, one at a time; '
        f'course {results["course"]!r} at {results["speed_m_per_s"]} m/s for the '
        'disturbance budget.', '',
        '| quantity | value |', '|---|---|',
        f'| spring K (body motion projected out) | {results["stiffness_n_per_m"]:.0f} N/m |',
        f'| damper B | {results["damping_n_s_per_m"]:.0f} N s/m |',
        '| K_eff per leg (body free, quasi-static) | '
        + ', '.join(f'{k:.0f}' for k in results['effective_stiffness_n_per_m'])  # type: ignore
        + ' N/m |',
        f'| actuator lag tau | {results["time_constant_s"] * 1e3:.1f} ms |',
        f'| actuator dead time | {results["dead_time_s"] * 1e3:.1f} ms |',
        f'| force noise (largest leg) | {results["noise_rms_n"]:.2f} N rms |',
        f'| force delay | {results["force_delay_samples"]} samples |',
        f'| plant.kp / plant.stiffness | {plant["kp_n_per_s"]:.0f} N/s / '  # type: ignore
        f'{plant["stiffness_n_per_m"]:.0f} N/m (v = {plant["velocity_per_u_m_per_s"]:.4f} '
        'm/s per unit u) |',
        f'| gain of one leg moving alone, body free (for comparison) | '
        f'{plant["kp_body_free_n_per_s"]:.0f} N/s |',
        f'| disturbance sup\\|d\\| / kink jump | {budget["disturbance_rate_n_per_s"]:.0f} N/s / '
        f'{budget["disturbance_jump_n"]:.1f} N |', '',
        '## Per leg', '', '| leg | K [N/m] | B [N s/m] | R^2 | own slope [N/m] | tau [ms] | '
        'dead time [ms] | noise [N rms] |', '|---|---|---|---|---|---|---|---|']
    for leg, fit in sorted(results['per_leg'].items()):  # type: ignore[union-attr]
        s, a = fit['spring'], fit['actuator']
        lines.append(f'| {leg} | {s["stiffness_n_per_m"]:.0f} | {s["damping_n_s_per_m"]:.0f} | '
                     f'{s["r_squared"]:.3f} | {s["direct_slope_n_per_m"]:.0f} | '
                     f'{a["time_constant_s"] * 1e3:.1f} | {a["dead_time_s"] * 1e3:.1f} | '
                     f'{fit["noise_rms_n"][leg - 1]:.2f} |')
    lines += ['', '## Where the corrected Theorem 1 holds', '',
              'a b < kp U-hat (1 - rho5) - sup|dF*/dt| - sup|d| and varrho U-hat < 1 (kp = '
              'plant.kp); the chosen set also keeps a b within 95 % of the bound, xi >= 6 '
              'noise rms, b (lag + dead time) <= 0.2 and varpi >= 1.2 kink jumps.', '',
              '| U-hat | rho5 | a b below [N/s] | varrho below | rod speed [m/s] |',
              '|---|---|---|---|---|']
    for row in results['region']:  # type: ignore[union-attr]
        lines.append(f'| {row["u_max"]} | {row["rho5"]} | {row["ab_max_n_per_s"]:.0f} | '
                     f'{row["varrho_max"]:.3f} | {row["rod_speed_m_per_s"]:.3f} |')
    lines += ['', '## The funnel set', '',
              f'[a, b, xi] = [{choice["a_n"]:.0f}, {choice["b_per_s"]:.2f}, '  # type: ignore
              f'{choice["xi_n"]:.0f}], rho5 = {choice["rho5"]}, varrho = '
              f'{choice["varrho"]:.3f}, U-hat = {choice["u_max"]}: '
              + ('the paper set.' if choice['is_paper_set']  # type: ignore[index]
                 else f'closest to the paper set [750, 7.20, 250] (relative distance '
                 f'{choice["distance"]:.3f}).'), '',
              f'Corrected Theorem 1 (funnel.feasibility): {choice["summary"]}', '',
              'Parameter file: `funnel_controller_identified.yaml`.', '', '## Fits', '']
    lines += [f'![leg {leg}]({name})' for leg, name in figures]
    path = os.path.join(out, 'identification.md')
    with open(path, 'w') as f:
        f.write('\n'.join(lines) + '\n')
    return path


def main(args=None) -> int:
    """Run the identification once; return 0 (identified), 1 (refused/aborted), 2 (params)."""
    signals = init_process(args=args)
    node = None
    code = 1
    stopped = False
    try:
        try:
            node = LegIdentifyNode()
        except ValueError as exc:
            print(f'[leg_identify] {exc}', file=sys.stderr)
            return 2
        executor = make_executor()
        executor.add_node(node)
        while rclpy.ok() and not node.finished:
            if signals.requested and not stopped:
                node.stop_now(f'{signals.signal_name}: stopped by the operator')
                stopped = True
            executor.spin_once(timeout_sec=0.05)
        code = 0 if node.outcome == Outcome.IDENTIFIED else 1
        if node.reason:
            print(f'[leg_identify] {node.outcome.value}: {node.reason}', file=sys.stderr)
    except KeyboardInterrupt:
        if node is not None:
            node.stop_now('interrupted')
    finally:
        if node is not None:
            destroy_nodes([node])
        rclpy.try_shutdown()
        signals.restore()
    return code


if __name__ == '__main__':
    sys.exit(main())
