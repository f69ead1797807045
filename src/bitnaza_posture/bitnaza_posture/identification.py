"""
Leg identification without ROS: the excitation, its safety rules, the fits, the funnel set.

One leg at a time moves with a PRBS of small rod-velocity steps (``amplitude_m_per_s``,
bit period ``bit_s``) kept inside a band around its starting extension, after a hold that
measures the force noise; then it returns to where it started. :class:`LegExcitation`
gives the command of each sample; :func:`abort_reason` is the safety rule of every sample
(a force or stroke limit, a stale or invalid sensor): any reason stops the run at once.

From the record (rod extension, rod velocity and force of all six legs, the command):

* **spring** (:func:`fit_spring`): the body moves when one leg extends (the other five share
  the load), so the moving leg alone sees only K (1 - h_jj) quasi-statically. With the legs
  along the body z axis, leg forces follow dF = K (dx - A q) + B (dv - A dq) with A = [1,
  y_i, -x_i] the body's heave, roll and pitch at the attachment points; the projection P
  onto the complement of A's columns removes the unknown body motion q exactly, so P dF =
  K P dx + B P dv is a linear least-squares fit of the spring K and damper B over all six
  legs. K_eff of leg j (force per rod extension with the body free) is K P_jj;
* **actuator** (:func:`fit_actuator`): measured rod velocity against the command, a first
  order lag tau after a dead time of n samples, v[k+1] = u[k-n] + (v[k] - u[k-n])
  exp(-dt_k / tau) on the samples' own time steps;
* **force sensor** (:func:`force_noise_rms`, :func:`fit_force_delay`): the rms of the
  detrended force during the hold, and the sample delay that best fits force to extension;
* **funnel** (:func:`plant_pair`, :func:`feasible_region`, :func:`closest_feasible_set`):
  ``plant.kp``/``plant.stiffness`` (kp = K v_per_u: the command per unit u, v = kp u / K,
  is kept), the corrected Theorem 1's bound on a*b for each (U-hat, rho5), and the feasible
  set closest to the paper's [750, 7.20, 250].
"""
import enum
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from bitnaza_msgs_py import robot
from bitnaza_msgs_py.contract import LEG_COUNT
from bitnaza_posture import funnel

PAPER_SET = funnel.PAPER_FUNNEL_SETS[0]     # [750, 7.20, 250]
# The command per unit u of the errata's set: v = kp u / K = 5000 / 36000 m/s.
DEFAULT_VELOCITY_PER_U = robot.PLANT_KP_N_PER_S / robot.SPRING_STIFFNESS_N_PER_M


# Below this rod range [m] the force change is a few noise rms: no stiffness to fit.
MIN_EXCURSION_M = 5e-4


class IdentificationError(ValueError):
    """The record cannot support a fit (too short, no excitation, singular)."""


# -- the excitation -------------------------------------------------------------------------
@dataclass(frozen=True)
class ExcitationConfig:
    """
    The motion of one leg.

    :param amplitude_m_per_s: rod velocity of each PRBS step [m/s]
    :param bit_s: PRBS bit period [s]
    :param duration_s: PRBS time per leg [s]
    :param settle_s: hold at zero velocity before the PRBS (force noise) [s]
    :param stroke_band_m: the rod stays within this of its starting extension [m]
    :param return_s: time allowed to drive back to the starting extension [s]
    :param seed: PRBS seed (non-zero)
    """

    amplitude_m_per_s: float = 0.01
    bit_s: float = 0.1
    duration_s: float = 3.0
    settle_s: float = 0.5
    stroke_band_m: float = 0.004
    return_s: float = 1.0
    seed: int = 0x5A

    def __post_init__(self) -> None:
        """Reject non-positive times and amplitudes."""
        for name in ('amplitude_m_per_s', 'bit_s', 'duration_s', 'settle_s', 'stroke_band_m',
                     'return_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')


class Phase(enum.Enum):
    """Where the excitation of one leg stands."""

    SETTLE = 'settle'
    PRBS = 'prbs'
    RETURN = 'return'
    DONE = 'done'


class LegExcitation:
    """
    The rod-velocity command of one leg, sample by sample: hold, PRBS in a band, return.

    The PRBS is a 7-bit maximal-length sequence; a step that would leave the band around
    the starting extension is replaced by a step back towards it.
    """

    def __init__(self, config: ExcitationConfig, start_extension_m: float) -> None:
        """Start the hold at time 0 with the rod at ``start_extension_m``."""
        self.config = config
        self.start_m = float(start_extension_m)
        self.phase = Phase.SETTLE
        self._lfsr = (config.seed & 0x7F) or 0x5A
        self._bit_index = -1
        self._level = 0.0

    def _next_bit(self) -> int:
        bit = ((self._lfsr >> 6) ^ (self._lfsr >> 5)) & 1
        self._lfsr = ((self._lfsr << 1) | bit) & 0x7F
        return bit

    def command(self, t_s: float, extension_m: float) -> float:
        """Return the rod velocity [m/s] at ``t_s`` since the start, the rod at ``extension_m``."""
        c = self.config
        offset = extension_m - self.start_m
        if t_s < c.settle_s:
            self.phase = Phase.SETTLE
            return 0.0
        t = t_s - c.settle_s
        if t < c.duration_s:
            self.phase = Phase.PRBS
            index = int(t // c.bit_s)
            if index != self._bit_index:
                self._bit_index = index
                level = c.amplitude_m_per_s if self._next_bit() else -c.amplitude_m_per_s
                # Predict the offset at the end of this bit; stay inside the band.
                if abs(offset + level * c.bit_s) > c.stroke_band_m:
                    level = -math.copysign(c.amplitude_m_per_s, offset)
                self._level = level
            if abs(offset) >= c.stroke_band_m and self._level * offset > 0:
                self._level = -self._level
            return self._level
        t -= c.duration_s
        if t < c.return_s and abs(offset) > 2e-4:
            self.phase = Phase.RETURN
            # Proportional return, never faster than the excitation's amplitude.
            return max(-c.amplitude_m_per_s, min(c.amplitude_m_per_s, -offset / 0.1))
        self.phase = Phase.DONE
        return 0.0

    @property
    def total_s(self) -> float:
        """Return the longest time the leg's excitation takes [s]."""
        c = self.config
        return c.settle_s + c.duration_s + c.return_s


# -- safety of every sample -----------------------------------------------------------------
@dataclass(frozen=True)
class SafetyLimits:
    """
    What stops the identification at once.

    :param force_min_n: any leg's force below this (a wheel lifting) [N]
    :param force_max_n: any leg's force above this [N]
    :param stroke_m: rod extension limits of every leg [m]
    :param band_margin_m: the moving leg may leave its band by this much [m]
    :param stale_timeout_s: a sample older than this is stale [s]
    """

    force_min_n: float = 200.0
    force_max_n: float = 2500.0
    stroke_m: Tuple[float, float] = (0.005, 0.155)
    band_margin_m: float = 0.002
    stale_timeout_s: float = 0.1


def abort_reason(forces_n: Sequence[float], extensions_m: Sequence[float],
                 limits: SafetyLimits, sample_age_s: float = 0.0,
                 leg: Optional[int] = None, start_m: Optional[float] = None,
                 band_m: Optional[float] = None) -> str:
    """
    Return why the identification must stop now ('' to go on).

    :param forces_n: the six leg forces [N] (NaN: invalid sensor)
    :param extensions_m: the six rod extensions [m]
    :param limits: the limits
    :param sample_age_s: age of the newest sample [s]
    :param leg: the moving leg (its band is checked) or None
    :param start_m: the moving leg's starting extension [m]
    :param band_m: its band [m]
    """
    if not sample_age_s <= limits.stale_timeout_s:
        return f'stale sensor data: the last sample is {sample_age_s:.3f} s old ' \
               f'(limit {limits.stale_timeout_s} s)'
    for i, (force, extension) in enumerate(zip(forces_n, extensions_m), start=1):
        if not math.isfinite(force):
            return f'leg {i}: force sensor invalid (NaN)'
        if not limits.force_min_n <= force <= limits.force_max_n:
            return f'leg {i}: force {force:.1f} N outside the limits ' \
                   f'{limits.force_min_n:.0f} .. {limits.force_max_n:.0f} N'
        if not math.isfinite(extension) or \
                not limits.stroke_m[0] <= extension <= limits.stroke_m[1]:
            return f'leg {i}: rod extension {extension * 1e3:.1f} mm outside the stroke ' \
                   f'limits {limits.stroke_m[0] * 1e3:.1f} .. {limits.stroke_m[1] * 1e3:.1f} mm'
    if leg is not None and start_m is not None and band_m is not None:
        offset = extensions_m[leg - 1] - start_m
        if abs(offset) > band_m + limits.band_margin_m:
            return f'leg {leg}: rod {offset * 1e3:+.1f} mm from its start, outside the band ' \
                   f'+-{(band_m + limits.band_margin_m) * 1e3:.1f} mm'
    return ''


# -- the record -----------------------------------------------------------------------------
@dataclass
class LegRecord:
    """
    The samples of one leg's excitation (all six legs recorded).

    :param leg: the moving leg
    :param t_s: sample times [s] (N)
    :param extension_m: rod extensions (N x 6) [m]
    :param velocity_m_per_s: rod velocities (N x 6) [m/s]
    :param force_n: leg forces (N x 6) [N]
    :param command_m_per_s: the moving leg's command sent in answer to each sample (N)
    :param phase: the excitation phase of each sample (N)
    """

    leg: int
    t_s: List[float] = field(default_factory=list)
    extension_m: List[Sequence[float]] = field(default_factory=list)
    velocity_m_per_s: List[Sequence[float]] = field(default_factory=list)
    force_n: List[Sequence[float]] = field(default_factory=list)
    command_m_per_s: List[float] = field(default_factory=list)
    phase: List[Phase] = field(default_factory=list)

    def add(self, t_s: float, extension_m: Sequence[float], velocity_m_per_s: Sequence[float],
            force_n: Sequence[float], command_m_per_s: float, phase: Phase) -> None:
        """Append one sample."""
        self.t_s.append(float(t_s))
        self.extension_m.append(tuple(float(v) for v in extension_m))
        self.velocity_m_per_s.append(tuple(float(v) for v in velocity_m_per_s))
        self.force_n.append(tuple(float(v) for v in force_n))
        self.command_m_per_s.append(float(command_m_per_s))
        self.phase.append(phase)

    def arrays(self) -> Dict[str, np.ndarray]:
        """Return the record as numpy arrays: t, x, v, f, u and the hold mask."""
        return dict(t=np.asarray(self.t_s), x=np.asarray(self.extension_m),
                    v=np.asarray(self.velocity_m_per_s), f=np.asarray(self.force_n),
                    u=np.asarray(self.command_m_per_s),
                    settle=np.asarray([p == Phase.SETTLE for p in self.phase]))

    def __len__(self) -> int:
        """Return the number of samples."""
        return len(self.t_s)


# -- fits -----------------------------------------------------------------------------------
def rigid_body_matrix(geometry: Optional[robot.LegGeometry] = None) -> np.ndarray:
    """Return A (6 x 3): heave, roll and pitch displacement at each attachment point."""
    points = np.asarray((geometry or robot.LegGeometry()).body_points_m, dtype=float)
    return np.column_stack([np.ones(LEG_COUNT), points[:, 1], -points[:, 0]])


def body_free_projection(geometry: Optional[robot.LegGeometry] = None) -> np.ndarray:
    """Return P = I - A (A^T A)^-1 A^T: leg displacements the body's motion cannot make."""
    a = rigid_body_matrix(geometry)
    return np.eye(LEG_COUNT) - a @ np.linalg.solve(a.T @ a, a.T)


@dataclass(frozen=True)
class SpringFit:
    """
    The legs' spring and damper, and each leg's stiffness with the body free.

    :param stiffness_n_per_m: K of every leg's spring [N/m]
    :param damping_n_s_per_m: B [N s/m]
    :param effective_stiffness_n_per_m: K P_jj per leg [N/m] (quasi-static, body free)
    :param direct_slope_n_per_m: the moving leg's own force over its extension [N/m]
    :param r_squared: share of the projected force variance the fit explains
    :param residual_rms_n: rms of the fit residual [N]
    :param delay_samples: force samples by which the fit was shifted (sensor delay)
    """

    stiffness_n_per_m: float
    damping_n_s_per_m: float
    effective_stiffness_n_per_m: Tuple[float, ...]
    direct_slope_n_per_m: float
    r_squared: float
    residual_rms_n: float
    delay_samples: int = 0


def _baseline(values: np.ndarray, settle: np.ndarray) -> np.ndarray:
    reference = values[settle] if settle.any() else values[:1]
    return values - reference.mean(axis=0)


def fit_spring(record: LegRecord, geometry: Optional[robot.LegGeometry] = None,
               delay_samples: int = 0) -> SpringFit:
    """
    Fit K and B from all six legs' force and rod motion (body motion projected out).

    :param record: one leg's record
    :param geometry: the attachment points (default: the robot's)
    :param delay_samples: the force lags the rods by this many samples
    :raises IdentificationError: too few samples or no rod motion
    """
    data = record.arrays()
    if len(record) < 20:
        raise IdentificationError(f'leg {record.leg}: {len(record)} samples, need 20')
    n = int(delay_samples)
    dx = _baseline(data['x'], data['settle'])
    dv = data['v']
    df = _baseline(data['f'], data['settle'])
    if n > 0:
        dx, dv, df = dx[:-n], dv[:-n], df[n:]
    p = body_free_projection(geometry)
    px, pv, pf = dx @ p.T, dv @ p.T, df @ p.T
    regressors = np.column_stack([px.ravel(), pv.ravel()])
    excursion = float(np.ptp(dx[:, record.leg - 1]))
    if not excursion >= MIN_EXCURSION_M:
        raise IdentificationError(f'leg {record.leg}: the rod did not move (range '
                                  f'{excursion * 1e3:.2f} mm, need {MIN_EXCURSION_M * 1e3} mm)')
    solution, *_ = np.linalg.lstsq(regressors, pf.ravel(), rcond=None)
    k, b = float(solution[0]), float(solution[1])
    residual = pf.ravel() - regressors @ solution
    total = float(np.sum((pf.ravel() - pf.mean()) ** 2))
    r2 = 1.0 - float(np.sum(residual ** 2)) / total if total > 0 else 0.0
    j = record.leg - 1
    moving = dx[:, j]
    slope = float(np.dot(moving, df[:, j]) / np.dot(moving, moving))
    return SpringFit(k, b, tuple(float(k * p[i, i]) for i in range(LEG_COUNT)), slope, r2,
                     float(np.sqrt(np.mean(residual ** 2))), n)


def fit_force_delay(record: LegRecord, geometry: Optional[robot.LegGeometry] = None,
                    max_samples: int = 10) -> SpringFit:
    """Return the spring fit at the force delay (0..max_samples) that explains most."""
    fits = []
    for n in range(0, max(0, int(max_samples)) + 1):
        try:
            fits.append(fit_spring(record, geometry, n))
        except IdentificationError:
            break
    if not fits:
        raise IdentificationError(f'leg {record.leg}: no spring fit')
    return max(fits, key=lambda f: f.r_squared)


@dataclass(frozen=True)
class ActuatorFit:
    """
    The rod's answer to its velocity command.

    :param time_constant_s: first-order lag tau [s]
    :param dead_time_s: delay before the lag (samples times the mean step) [s]
    :param dead_time_samples: the same in samples
    :param sample_period_s: mean time between samples [s]
    :param residual_rms_m_per_s: rms of the one-step prediction error [m/s]
    """

    time_constant_s: float
    dead_time_s: float
    dead_time_samples: int
    sample_period_s: float
    residual_rms_m_per_s: float


def _lag_residual(t: np.ndarray, u: np.ndarray, v: np.ndarray, n: int, tau: float) -> float:
    dt = np.diff(t)[n:]
    uu = u[:len(u) - 1 - n]
    vk = v[n:-1]
    prediction = uu + (vk - uu) * np.exp(-dt / tau)
    return float(np.sqrt(np.mean((v[n + 1:] - prediction) ** 2)))


def fit_actuator(record: LegRecord, max_dead_samples: int = 12) -> ActuatorFit:
    """
    Fit a dead time and a first-order lag from commanded to measured rod velocity.

    :param record: one leg's record (the PRBS and return samples are used)
    :param max_dead_samples: the longest dead time tried [samples]
    :raises IdentificationError: too few samples or no command
    """
    data = record.arrays()
    t, u = data['t'], data['u']
    v = data['v'][:, record.leg - 1]
    if len(t) < 30 or not np.any(u != 0.0):
        raise IdentificationError(f'leg {record.leg}: no commanded motion to fit the lag')
    period = float(np.mean(np.diff(t)))
    taus = np.geomspace(1e-3, 1.0, 241)
    best = (math.inf, 0, 1.0)
    for n in range(0, int(max_dead_samples) + 1):
        for tau in taus:
            residual = _lag_residual(t, u, v, n, float(tau))
            if residual < best[0]:
                best = (residual, n, float(tau))
    residual, n, tau = best
    # Refine tau around the grid point (golden-section search on the residual).
    low, high = tau / 1.03, tau * 1.03
    for _ in range(40):
        m1 = high - (high - low) / 1.618
        m2 = low + (high - low) / 1.618
        if _lag_residual(t, u, v, n, m1) < _lag_residual(t, u, v, n, m2):
            high = m2
        else:
            low = m1
    tau = 0.5 * (low + high)
    return ActuatorFit(tau, n * period, n, period, _lag_residual(t, u, v, n, tau))


def force_noise_rms(record: LegRecord) -> Tuple[float, ...]:
    """Return each leg's force noise [N rms] during the hold (a linear trend removed)."""
    data = record.arrays()
    settle = data['settle']
    if settle.sum() < 5:
        raise IdentificationError(f'leg {record.leg}: the hold has {int(settle.sum())} samples')
    t, f = data['t'][settle], data['f'][settle]
    out = []
    for i in range(LEG_COUNT):
        coeffs = np.polyfit(t - t[0], f[:, i], 1)
        out.append(float(np.std(f[:, i] - np.polyval(coeffs, t - t[0]))))
    return tuple(out)


# -- from the fits to the funnel controller -------------------------------------------------
@dataclass(frozen=True)
class PlantPair:
    """
    ``plant.kp`` and ``plant.stiffness`` for funnel_controller, and the gain it really sees.

    :param kp_n_per_s: plant.kp = K v_per_u [N/s per unit u]
    :param stiffness_n_per_m: plant.stiffness = the identified spring K [N/m]
    :param velocity_per_u_m_per_s: v = kp u / K per unit u [m/s]
    :param kp_body_free_n_per_s: the slowest leg's force rate per unit u when the body is
        free to move (K_eff v_per_u): what one leg moving alone gets; with every leg
        force-controlled the body is held and a leg sees the spring's K (kp); the report
        gives both
    """

    kp_n_per_s: float
    stiffness_n_per_m: float
    velocity_per_u_m_per_s: float
    kp_body_free_n_per_s: float


def plant_pair(spring: SpringFit, velocity_per_u_m_per_s: float = DEFAULT_VELOCITY_PER_U
               ) -> PlantPair:
    """Return the plant pair of an identified spring, keeping the command per unit u."""
    k = spring.stiffness_n_per_m
    if not (math.isfinite(k) and k > 0):
        raise IdentificationError(f'identified stiffness {k!r} N/m is not positive')
    k_eff = min(spring.effective_stiffness_n_per_m)
    return PlantPair(k * velocity_per_u_m_per_s, k, velocity_per_u_m_per_s,
                     k_eff * velocity_per_u_m_per_s)


@dataclass(frozen=True)
class Budget:
    """
    What the controller must cope with.

    :param force_rate_bound_n_per_s: sup|dF*/dt| the planner guarantees [N/s]
    :param disturbance_rate_n_per_s: sup|d| of the course at the speed [N/s]
    :param disturbance_jump_n: the largest force step at a ramp kink [N]
    :param noise_rms_n: the force sensors' noise [N rms]
    :param lag_s: the actuator's lag plus dead time [s]
    :param max_rod_speed_m_per_s: the drives' top speed: kp U-hat / K may not exceed it
    """

    force_rate_bound_n_per_s: float = funnel.DEFAULT_FORCE_RATE_BOUND_N_PER_S
    disturbance_rate_n_per_s: float = 0.0
    disturbance_jump_n: float = 0.0
    noise_rms_n: float = 5.0
    lag_s: float = 0.02
    max_rod_speed_m_per_s: float = robot.CYLINDER_TOP_SPEED_M_PER_S


# Practical rules next to Theorem 1 (the theorem assumes no noise and no lag): the converged
# funnel xi must stand well clear of the noise (events would fire on it), and the decay b
# must be slow against the actuator (a funnel shrinking faster than the rod answers is
# breached by the lag alone).
XI_NOISE_FACTOR = 6.0
B_LAG_PRODUCT = 0.2
# Margins of the chosen set (the plant is known to a few per cent, not exactly): a b at most
# 95 % of its bound, varpi at least 1.2 times the kink jump.
AB_MARGIN = 0.95
JUMP_MARGIN = 1.2


@dataclass(frozen=True)
class RegionRow:
    """The feasible region for one (U-hat, rho5): a*b below the bound, varrho below 1/U."""

    u_max: float
    rho5: float
    ab_max_n_per_s: float
    varrho_max: float
    rod_speed_m_per_s: float


def ab_bound(kp: float, u_max: float, rho5: float, budget: Budget) -> float:
    """
    Return the largest a*b [N/s] of the corrected Theorem 1 for kp, U-hat, rho5.

    rho5 < 1 - Omega/(kp U) with Omega = sup|dF*| + sup|d| + a b gives
    a b < kp U (1 - rho5) - sup|dF*| - sup|d| (which also implies kp U > Omega).
    """
    return kp * u_max * (1.0 - rho5) - budget.force_rate_bound_n_per_s \
        - budget.disturbance_rate_n_per_s


def feasible_region(plant: PlantPair, budget: Budget,
                    u_max_values: Sequence[float] = (1.0, 1.5, 2.0, 2.5, 3.0),
                    rho5_values: Sequence[float] = (0.1, 0.2, 0.3)) -> List[RegionRow]:
    """
    Return the region of Theorem 1 on a grid of (U-hat, rho5), with the plant's kp.

    Rows whose rod speed kp U-hat / K exceeds the drives' top speed are left out.
    """
    rows = []
    kp = plant.kp_n_per_s
    for u_max in u_max_values:
        speed = plant.kp_n_per_s * u_max / plant.stiffness_n_per_m
        if speed > budget.max_rod_speed_m_per_s:
            continue
        for rho5 in rho5_values:
            rows.append(RegionRow(u_max, rho5, ab_bound(kp, u_max, rho5, budget),
                                  1.0 / u_max, speed))
    return rows


@dataclass(frozen=True)
class FunnelChoice:
    """The funnel set chosen for the identified legs, with its Theorem 1 check."""

    params: funnel.FunnelParameters
    report: funnel.FeasibilityReport
    distance: float
    is_paper_set: bool
    reasons: Tuple[str, ...]


def _candidate_ok(a: float, b: float, xi: float, u_max: float, rho5: float, varrho: float,
                  kp: float, budget: Budget) -> bool:
    if not (a * b < AB_MARGIN * ab_bound(kp, u_max, rho5, budget) and varrho * u_max < 1.0
            and xi >= XI_NOISE_FACTOR * budget.noise_rms_n
            and b * budget.lag_s <= B_LAG_PRODUCT):
        return False
    # varpi of Theorem 2 (e(0) = 0) must exceed the force step at a ramp kink.
    omega = budget.force_rate_bound_n_per_s + budget.disturbance_rate_n_per_s + a * b
    varpi = min(xi / 2.0, kp * (1.0 - rho5) * xi / (2.0 * omega))
    return varpi > JUMP_MARGIN * budget.disturbance_jump_n


def closest_feasible_set(plant: PlantPair, budget: Budget,
                         target: Tuple[float, float, float] = PAPER_SET,
                         rho5: float = funnel.DEFAULT_RHO5,
                         varrho_u: float = funnel.DEFAULT_VARRHO * funnel.DEFAULT_U_MAX
                         ) -> FunnelChoice:
    """
    Return the funnel [a, b, xi] closest to ``target`` (relative distance) that is feasible.

    Feasible: the corrected Theorem 1 with the plant's kp and the budget (checked again
    with :func:`bitnaza_posture.funnel.feasibility`, as funnel_controller checks it),
    varpi above the kink jumps, xi at least six noise rms, b times the actuator lag at most
    0.2, with the margins ``AB_MARGIN`` and ``JUMP_MARGIN``. U-hat is the default 2 when
    that suffices, else the smallest of 2.5 and 3 the drives' speed allows; varrho keeps
    varrho U-hat at ``varrho_u``.

    :raises IdentificationError: no feasible set on the search grid
    """
    a0, b0, xi0 = target
    kp = plant.kp_n_per_s
    best: Optional[Tuple[float, float, float, float, float]] = None
    for u_max in (funnel.DEFAULT_U_MAX, 2.5, 3.0):
        if plant.kp_n_per_s * u_max / plant.stiffness_n_per_m > budget.max_rod_speed_m_per_s:
            continue
        varrho = varrho_u / u_max
        for a in np.linspace(0.2 * a0, 1.2 * a0, 21):
            for b in np.linspace(0.05 * b0, 1.2 * b0, 47):
                for xi in np.linspace(0.6 * xi0, 2.0 * xi0, 15):
                    if not _candidate_ok(a, b, xi, u_max, rho5, varrho, kp, budget):
                        continue
                    d = math.sqrt(((a - a0) / a0) ** 2 + ((b - b0) / b0) ** 2
                                  + ((xi - xi0) / xi0) ** 2)
                    if best is None or d < best[0] - 1e-12:
                        best = (d, float(a), float(b), float(xi), u_max)
        if best is not None:
            break       # the smallest U-hat that admits a set: the gentlest commands
    if best is None:
        raise IdentificationError('no funnel set satisfies the corrected Theorem 1 with the '
                                  'identified plant and budget on the search grid')
    d, a, b, xi, u_max = best
    if d < 1e-9:        # the grid's copy of the target: keep the target's exact values
        d, a, b, xi = 0.0, float(a0), float(b0), float(xi0)
    params = funnel.FunnelParameters(
        a_n=a, b_per_s=b, xi_n=xi, rho5=rho5, varrho=varrho_u / u_max, u_max=u_max,
        kp_n_per_s=kp, stiffness_n_per_m=plant.stiffness_n_per_m,
        force_rate_bound_n_per_s=budget.force_rate_bound_n_per_s,
        disturbance_rate_bound_n_per_s=budget.disturbance_rate_n_per_s)
    report = funnel.feasibility(params)
    reasons = list(report.reasons)
    if budget.disturbance_jump_n and not report.varpi_n > budget.disturbance_jump_n:
        reasons.append(f'the kink jump {budget.disturbance_jump_n:.1f} N is not below varpi '
                       f'= {report.varpi_n:.1f} N (Theorem 1 does not cover that step)')
    is_paper = abs(a - a0) < 1e-9 and abs(b - b0) < 1e-9 and abs(xi - xi0) < 1e-9
    return FunnelChoice(params, report, d, is_paper, tuple(reasons))


def funnel_yaml(choice: FunnelChoice) -> Dict[str, object]:
    """Return the funnel_controller parameter file (``/**`` block) of a choice."""
    p = choice.params
    values = {
        'funnel.a': round(p.a_n, 3), 'funnel.b': round(p.b_per_s, 4),
        'funnel.xi': round(p.xi_n, 3), 'event.rho5': p.rho5, 'event.varrho': round(p.varrho, 4),
        'u_max': p.u_max, 'plant.kp': round(p.kp_n_per_s, 1),
        'plant.stiffness': round(p.stiffness_n_per_m, 1),
        'force_rate_bound_n_per_s': p.force_rate_bound_n_per_s,
        'disturbance_rate_bound_n_per_s': round(p.disturbance_rate_bound_n_per_s, 1),
        'require_feasible': True}
    return {'/**': {'ros__parameters': values}}
