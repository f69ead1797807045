"""
The whole robot's fast deterministic path: planner and leg controllers against the physics.

:func:`run_robot_fast` steps the planner and six leg controllers against the mock physics.

The same classes the nodes wrap (``PosturePlanner``, ``FunnelController``,
``ImpedanceLegController``) run against ``RobotSimulator`` in one loop at the force-loop
rate, without DDS. The IMU is sampled at its own rate (20 Hz) like the real MTi-300, and the
posture report uses those samples, as the paper's tables do. Plain Python and numpy.
"""
import math
import operator
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from bitnaza_drivers.mock.courses import Course, load_course
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_msgs_py import contract, robot
from bitnaza_msgs_py.contract import LEG_COUNT
from bitnaza_posture.funnel import FunnelController, FunnelParameters, PAPER_FUNNEL_SETS
from bitnaza_posture.impedance import ImpedanceConfig, ImpedanceLegController
from bitnaza_posture.planner import euler_rates, PlannerConfig, PosturePlanner
from bitnaza_posture.system.graph import GraphSpec
from bitnaza_posture.system.posture_report import posture_report

PAPER_BEST_FUNNEL: Tuple[float, float, float] = PAPER_FUNNEL_SETS[0]


@dataclass
class PostureRun:
    """Time series and summary of one posture run (angles in rad, forces in N)."""

    name: str
    controller: str
    course: str
    funnel: Optional[Tuple[float, float, float]]
    rate_hz: float
    imu_time_s: np.ndarray
    imu_roll_rad: np.ndarray
    imu_pitch_rad: np.ndarray
    time_s: np.ndarray
    true_roll_rad: np.ndarray
    true_pitch_rad: np.ndarray
    force_desired_n: np.ndarray          # (n, 6)
    force_measured_n: np.ndarray         # (n, 6)
    funnel_n: np.ndarray                 # (n, 6), NaN for the impedance baseline
    velocity_m_per_s: np.ndarray         # (n, 6)
    rod_extension_m: np.ndarray          # (n, 6)
    events: np.ndarray                   # (6,) event counts
    event_times_s: List[np.ndarray] = field(default_factory=list)
    violations: np.ndarray = field(default_factory=lambda: np.zeros(LEG_COUNT, dtype=int))
    funnel_records: Optional[np.ndarray] = None   # (n, 6, FUNNEL_STATE_NAMES), funnel only
    wall_time_s: float = 0.0

    @property
    def force_error_n(self) -> np.ndarray:
        """Return e = F* - y per tick and leg [N]."""
        return self.force_desired_n - self.force_measured_n

    def summary(self) -> Dict[str, object]:
        """Return the posture report (``posture_report``) with the run's name and timing."""
        roll = np.degrees(self.imu_roll_rad)
        pitch = np.degrees(self.imu_pitch_rad)
        err = self.force_error_n
        settled = self.time_s >= 0.5      # skip the first 0.5 s (start-up transient)
        err_s = err[settled]
        out: Dict[str, object] = {
            'name': self.name, 'controller': self.controller, 'course': self.course,
            'funnel': list(self.funnel) if self.funnel else None,
            'duration_s': float(self.time_s[-1] - self.time_s[0]) if len(self.time_s) else 0.0,
            'imu_samples': int(len(self.imu_time_s)),
        }
        out.update(posture_report(
            float(roll.min()), float(roll.max()), float(pitch.min()), float(pitch.max()),
            err_s.min(axis=0), err_s.max(axis=0), self.events, self.violations))
        out['real_time_factor'] = (float(self.time_s[-1]) / self.wall_time_s
                                   if self.wall_time_s > 0 else math.inf)
        return out


def funnel_parameters(funnel: Sequence[float], **kwargs) -> FunnelParameters:
    """Return the controller parameters of a funnel set [a, b, xi] (the rest default)."""
    a_n, b_per_s, xi_n = (float(v) for v in funnel)
    return GraphSpec(funnel_a_n=a_n, funnel_b_per_s=b_per_s,
                     funnel_xi_n=xi_n).funnel_parameters(**kwargs)


def run_robot_fast(course: Union[str, Course] = 'parallel', controller: str = 'funnel',
                   funnel: Sequence[float] = PAPER_BEST_FUNNEL, rate_hz: float = 250.0,
                   imu_rate_hz: float = 20.0, seed: int = 1,
                   duration_s: Optional[float] = None, speed_m_per_s: float = 0.3,
                   planner_config: Optional[PlannerConfig] = None,
                   impedance_config: Optional[ImpedanceConfig] = None,
                   sim_params: Optional[SimulationParameters] = None,
                   force_reference: str = 'static', name: str = '',
                   funnel_options: Optional[Dict[str, float]] = None) -> PostureRun:
    """
    Cross a course with the whole robot (planner, six leg controllers); return the time series.

    The graph is the real-time one's description (``system.graph.GraphSpec``: the same
    controller choice, course, seed, speed and funnel set, checked the same way), stepped
    in one loop without DDS. For one leg against a force profile see
    ``simulated_leg.run_single_leg``.

    :param course: course name (config/courses), path, or a ``Course`` (e.g. with its map
        error changed)
    :param controller: ``funnel`` (planner + six funnel controllers) or ``impedance``
        (the paper's baseline with the preset foot trajectory)
    :param funnel: the funnel set [a, b, xi] for ``funnel``
    :param rate_hz: force-loop rate (force samples, commands, planner output)
    :param force_reference: impedance input reference, ``static`` (m g / 6, the paper's
        baseline: no posture feedback) or ``planner`` (a named variant)
    :param funnel_options: FunnelParameters fields other than [a, b, xi] (rho5, varrho,
        the assumed stiffness, ...) for every leg
    """
    import time as _time
    a_n, b_per_s, xi_n = (float(v) for v in funnel)
    graph = GraphSpec(controller=controller,
                      course=course.name if isinstance(course, Course) else course,
                      funnel_a_n=a_n, funnel_b_per_s=b_per_s, funnel_xi_n=xi_n, seed=seed,
                      speed_m_per_s=speed_m_per_s)
    graph.validate()
    params = sim_params or SimulationParameters()
    params = params.with_(speed_m_per_s=speed_m_per_s)
    terrain = course if isinstance(course, Course) else load_course(course, seed=seed)
    sim = RobotSimulator(params, terrain, seed=seed)
    planner = PosturePlanner(planner_config or PlannerConfig())
    dt = 1.0 / rate_hz
    imu_period = 1.0 / imu_rate_hz
    end_s = duration_s if duration_s is not None else sim.course_duration_s()
    n = int(round(end_s * rate_hz))
    fparams = graph.funnel_parameters(**(funnel_options or {})) \
        if controller == 'funnel' else None
    funnels = [FunnelController(fparams) for _ in range(LEG_COUNT)] if fparams else []
    impedances = [ImpedanceLegController(impedance_config or ImpedanceConfig())
                  for _ in range(LEG_COUNT)] if controller == 'impedance' else []

    rec = {k: np.full((n, LEG_COUNT), np.nan) for k in
           ('fd', 'fm', 'psi', 'v', 'rod')}
    times = np.zeros(n)
    true_roll = np.zeros(n)
    true_pitch = np.zeros(n)
    imu_t: List[float] = []
    imu_roll: List[float] = []
    imu_pitch: List[float] = []
    events = np.zeros(LEG_COUNT, dtype=int)
    violations = np.zeros(LEG_COUNT, dtype=int)
    event_times: List[List[float]] = [[] for _ in range(LEG_COUNT)]
    commands = np.zeros(LEG_COUNT)
    fields = contract.FUNNEL_STATE_NAMES
    records = np.full((n, LEG_COUNT, len(fields)), np.nan) if funnels else None
    record_of = operator.attrgetter(*fields)
    next_imu = 0.0
    started = False
    wall0 = _time.perf_counter()
    for k in range(n):
        t = sim.time_s
        forces = sim.force_sample()
        if t + 1e-9 >= next_imu:
            # The planner refreshes its target on IMU samples: the rod state is needed then.
            planner.update_rods(t, sim.rod_extension_m(), sim.rod_velocity_m_per_s())
            reading = sim.imu_sample()
            # The gyro gives body rates; the planner's law wants Euler-angle rates.
            roll_rate, pitch_rate = euler_rates(reading.roll_rad, reading.pitch_rad,
                                                reading.angular_velocity_rad_per_s)
            planner.update_imu(t, reading.roll_rad, reading.pitch_rad, roll_rate, pitch_rate)
            imu_t.append(t)
            imu_roll.append(reading.roll_rad)
            imu_pitch.append(reading.pitch_rad)
            next_imu += imu_period
        desired = planner.desired_forces(t)
        if controller == 'funnel':
            if not started:
                for i, ctrl in enumerate(funnels):
                    ctrl.reset(t, desired[i], forces[i])
                started = True
            for i, ctrl in enumerate(funnels):
                step = ctrl.step(t, float(desired[i]), float(forces[i]))
                commands[i] = step.velocity_command_m_per_s
                rec['psi'][k, i] = step.funnel_n
                records[k, i] = record_of(step)
                if step.event:
                    events[i] += 1
                    event_times[i].append(t)
                if step.violation:
                    violations[i] += 1
        else:
            preset, preset_rate = sim.foot_trajectory(t)
            rods = sim.rod_extension_m()
            reference = desired if force_reference == 'planner' else \
                np.full(LEG_COUNT, robot.STATIC_LEG_FORCE_N)
            for i, ctrl in enumerate(impedances):
                out = ctrl.step(dt, float(forces[i]), float(reference[i]), float(preset[i]),
                                float(preset_rate[i]), float(rods[i]))
                commands[i] = out.velocity_m_per_s
        times[k] = t
        true_roll[k] = sim.roll_rad
        true_pitch[k] = sim.pitch_rad
        rec['fd'][k] = desired
        rec['fm'][k] = forces
        rec['v'][k] = commands
        rec['rod'][k] = sim.rod_extension_m()
        sim.step(dt, commands)
    wall = _time.perf_counter() - wall0
    return PostureRun(
        name=name or f'{controller}-{terrain.name}', controller=controller,
        course=terrain.name,
        funnel=tuple(float(v) for v in funnel) if controller == 'funnel' else None,
        rate_hz=rate_hz, imu_time_s=np.array(imu_t), imu_roll_rad=np.array(imu_roll),
        imu_pitch_rad=np.array(imu_pitch), time_s=times, true_roll_rad=true_roll,
        true_pitch_rad=true_pitch, force_desired_n=rec['fd'], force_measured_n=rec['fm'],
        funnel_n=rec['psi'], velocity_m_per_s=rec['v'], rod_extension_m=rec['rod'],
        events=events, event_times_s=[np.array(e) for e in event_times],
        violations=violations, wall_time_s=wall, funnel_records=records)
