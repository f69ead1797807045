"""
A simulated leg force loop and a closed-loop runner for the funnel controller (ROS-free).

The plant is the errata's single-leg model: y' = kp u + d(t) (the spring-damper leg gives
y' = K x2 + B x2' = kp u exactly), with d a force-rate disturbance [N/s] (a wheel meeting a
slope). The sensor adds white Gaussian noise. The controller samples at ``rate_hz`` and
holds its input between samples (zero-order hold); the plant is integrated with
``substeps`` sub-steps per sample so a time-varying disturbance is resolved.
"""
import math
from dataclasses import dataclass
from typing import Callable, Dict, Optional

import numpy as np

from bitnaza_msgs_py import robot
from bitnaza_posture.funnel import FunnelController, FunnelParameters

Profile = Callable[[float], float]


def _zero(_t_s: float) -> float:
    return 0.0


class SimulatedLeg:
    """One leg's force dynamics y' = kp u + d(t), with a noisy force sensor."""

    def __init__(self, kp_n_per_s: float = robot.PLANT_KP_N_PER_S,
                 initial_force_n: float = robot.STATIC_LEG_FORCE_N,
                 noise_std_n: float = 0.0, disturbance_rate: Profile = _zero,
                 seed: int = 0):
        """
        Create the leg.

        :param kp_n_per_s: force rate per unit input [N/s]
        :param initial_force_n: the force at t = 0 [N]
        :param noise_std_n: standard deviation of the sensor noise [N]
        :param disturbance_rate: d(t), the force-rate disturbance [N/s]
        :param seed: seed of the noise generator
        """
        self.kp_n_per_s = float(kp_n_per_s)
        self.force_n = float(initial_force_n)
        self.time_s = 0.0
        self.noise_std_n = float(noise_std_n)
        self._disturbance = disturbance_rate
        self._rng = np.random.default_rng(seed)

    def measure(self) -> float:
        """Return the sensor reading [N] (true force plus noise)."""
        if self.noise_std_n > 0.0:
            return self.force_n + float(self._rng.normal(0.0, self.noise_std_n))
        return self.force_n

    def advance(self, u: float, duration_s: float, substeps: int = 10) -> None:
        """Integrate the force over ``duration_s`` with the input ``u`` held."""
        h = duration_s / substeps
        for _ in range(substeps):
            # Midpoint rule for d(t); kp u is constant over the hold.
            d = self._disturbance(self.time_s + 0.5 * h)
            self.force_n += (self.kp_n_per_s * u + d) * h
            self.time_s += h


@dataclass
class ClosedLoopResult:
    """Arrays of a closed-loop run, one entry per controller tick."""

    rate_hz: float
    time_s: np.ndarray
    force_desired_n: np.ndarray
    force_true_n: np.ndarray
    force_measured_n: np.ndarray
    error_n: np.ndarray            # e = F* - y_measured, what the controller saw
    true_error_n: np.ndarray       # F* - y_true
    funnel_n: np.ndarray           # psi(t - t_k) used at the tick
    u: np.ndarray
    velocity_m_per_s: np.ndarray
    event: np.ndarray
    breach: np.ndarray
    violation: np.ndarray
    event_time_s: np.ndarray
    params: FunnelParameters

    @property
    def event_count(self) -> int:
        """Return the number of events."""
        return int(self.event.sum())

    def summary(self) -> Dict[str, float]:
        """Return the headline numbers of the run."""
        return {
            'rate_hz': float(self.rate_hz),
            'ticks': int(self.time_s.size),
            'events': self.event_count,
            'breaches': int(self.breach.sum()),
            'violations': int(self.violation.sum()),
            'error_min_n': float(self.error_n.min()),
            'error_max_n': float(self.error_n.max()),
            'error_range_n': float(self.error_n.max() - self.error_n.min()),
            'max_abs_error_n': float(np.abs(self.error_n).max()),
        }


def run_single_leg(params: FunnelParameters, rate_hz: float, duration_s: float,
                   force_desired: Profile, disturbance_rate: Profile = _zero,
                   noise_std_n: float = 0.0, seed: int = 0,
                   initial_force_n: Optional[float] = None, law_sign: float = 1.0,
                   plant_kp_n_per_s: Optional[float] = None,
                   substeps: int = 10) -> ClosedLoopResult:
    """
    Run one leg's funnel controller against a :class:`SimulatedLeg` (no planner, no body).

    The whole robot (planner, six legs, the body on a course) is
    ``closed_loop.run_robot_fast``.

    :param params: controller parameters (the plant uses ``params.kp_n_per_s`` unless
        ``plant_kp_n_per_s`` is given, to study a model mismatch)
    :param rate_hz: force sampling (= control) rate [Hz]
    :param duration_s: length of the run [s]
    :param force_desired: F*(t) [N]
    :param disturbance_rate: d(t) [N/s]
    :param noise_std_n: sensor noise [N]
    :param seed: noise seed
    :param initial_force_n: y(0) [N] (default: F*(0), the leg standing at its load)
    :param law_sign: +1 the corrected law, -1 the paper's printed sign
    :param substeps: plant integration sub-steps per tick
    :returns: the arrays of the run
    """
    if not rate_hz > 0.0 or not duration_s > 0.0:
        raise ValueError('rate_hz and duration_s must be > 0')
    dt = 1.0 / rate_hz
    n = int(math.floor(duration_s * rate_hz)) + 1
    y0 = force_desired(0.0) if initial_force_n is None else initial_force_n
    kp = params.kp_n_per_s if plant_kp_n_per_s is None else plant_kp_n_per_s
    leg = SimulatedLeg(kp, y0, noise_std_n, disturbance_rate, seed)
    controller = FunnelController(params, law_sign=law_sign)
    cols = {name: np.zeros(n) for name in (
        'time_s', 'force_desired_n', 'force_true_n', 'force_measured_n', 'error_n',
        'true_error_n', 'funnel_n', 'u', 'velocity_m_per_s', 'event_time_s')}
    flags = {name: np.zeros(n, dtype=bool) for name in ('event', 'breach', 'violation')}
    for i in range(n):
        t = i * dt
        fd = force_desired(t)
        y_true = leg.force_n
        y = leg.measure()
        if i == 0:
            controller.reset(t, fd, y)
        step = controller.step(t, fd, y)
        cols['time_s'][i] = t
        cols['force_desired_n'][i] = fd
        cols['force_true_n'][i] = y_true
        cols['force_measured_n'][i] = y
        cols['error_n'][i] = step.error_n
        cols['true_error_n'][i] = fd - y_true
        cols['funnel_n'][i] = step.funnel_n
        cols['u'][i] = step.u
        cols['velocity_m_per_s'][i] = step.velocity_command_m_per_s
        cols['event_time_s'][i] = step.event_time_s
        flags['event'][i] = step.event
        flags['breach'][i] = step.breach
        flags['violation'][i] = step.violation
        leg.advance(step.u, dt, substeps)
    return ClosedLoopResult(rate_hz=rate_hz, params=params, **cols, **flags)


def step_profile(base_n: float = robot.STATIC_LEG_FORCE_N, step_n: float = 1200.0,
                 step_time_s: float = 1.0, step_end_s: float = 2.0,
                 sine_amplitude_n: float = 150.0, sine_frequency_hz: float = 1.0) -> Profile:
    """
    Return a desired-force profile: the static load, a sine and a step.

    The sine's largest rate is 2 pi f A (942 N/s with the defaults, inside the 2000 N/s
    bound); the step of ``step_n`` between ``step_time_s`` and ``step_end_s`` is larger than
    psi(0) = 1000 N of the paper's funnels, so it breaches the funnel on purpose.
    """
    def profile(t_s: float) -> float:
        force = base_n + sine_amplitude_n * math.sin(2.0 * math.pi * sine_frequency_hz * t_s)
        if step_time_s <= t_s < step_end_s:
            force += step_n
        return force
    return profile


def pulse_disturbance(rate_n_per_s: float = 500.0, start_s: float = 2.5,
                      duration_s: float = 0.4) -> Profile:
    """Return d(t): a constant force rate during a window (a wheel climbing a slope)."""
    def disturbance(t_s: float) -> float:
        return rate_n_per_s if start_s <= t_s < start_s + duration_s else 0.0
    return disturbance
