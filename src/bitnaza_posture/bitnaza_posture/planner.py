"""
Posture planner core: body dynamics to the six desired leg forces F_i* (no ROS).

The body is modelled in the generalised coordinates q = [z, roll, pitch] (heave [m], roll
and pitch [rad], REP-103 Euler angles with zero yaw rate). The legs act on the body through
the force Jacobian J (erratum 11): column i is [s_i; r_i x s_i] with s_i the unit vector
from the wheel point B_i to the body point P_i and r_i = P_i relative to the centre of
gravity (COG). F_i* > 0 is compression (the leg pushes the body up).

The roll/pitch law is the virtual-model (computed-torque) law of erratum 10::

    tau* = M(q)[q''* + K_D(q'* - q') + K_P(q* - q)] + C(q, q') q' + G(q)

with q' from the gyro. The paper's law (eq. (6)) is selectable as ``law='paper'``: it has
no position term (K_P = 0) and the acceleration error of eq. (6) is replaced by a damping
of the rate error (no double derivative of 20 Hz angles)::

    tau* = M(q)[q''* + K_D(q'* - q')] + C(q, q')(q'* - q') + G(q)

With perfect force tracking a roll or pitch offset never decays under that law: it drifts.

Heave: no height is measured, so the z row holds the weight m*g (divided by cos(roll)
cos(pitch), since the legs push along the body z axis) minus a damping term
m * kd_heave * v_z, where v_z is a leaky integral of the vertical acceleration.

The six forces are allocated by a bounded least-squares problem (J is never inverted: for
vertical legs it has rank 3), then rate-limited so F* changes at most
``force_rate_limit_n_per_s`` between calls (the bound the funnel controllers' feasibility
check assumes for sup|dF*/dt|).

Guards: every output is finite and inside [force_min_n, force_max_n]. A non-finite or
failing intermediate (the wrench, the allocation) never raises out of the planner: the
target falls back to the static share and ``numeric_faults`` counts it. The caller can mark
the IMU faulty (``set_imu_fault``, e.g. an implausible sample stream): the target is then the
static share until the fault is cleared.
"""
import math
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from bitnaza_msgs_py import robot

LAWS = ('virtual_model', 'paper')

# A vector argument: a sequence of floats or a 1-D numpy array.
Vector = Union[Sequence[float], np.ndarray]

# Allocation results with a residual norm below this are "reachable" [N, N m].
RESIDUAL_TOLERANCE = 1e-3


# ---------------------------------------------------------------------------------------
# Jacobian
# ---------------------------------------------------------------------------------------
def force_jacobian(body_points_m: np.ndarray, wheel_points_m: np.ndarray) -> np.ndarray:
    """
    Return the 6x6 force Jacobian J (wrench about the COG = J @ leg forces).

    :param body_points_m: (6, 3) body attachment points P_i relative to the COG [m]
    :param wheel_points_m: (6, 3) wheel points B_i relative to the COG [m]
    :returns: J with column i = [s_i; r_i x s_i], s_i = (P_i - B_i)/|P_i - B_i|, r_i = P_i
    :raises ValueError: wrong shapes or a leg of zero length
    """
    p = np.asarray(body_points_m, dtype=float)
    b = np.asarray(wheel_points_m, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != b.shape:
        raise ValueError(f'need two (n, 3) point arrays, got {p.shape} and {b.shape}')
    axis = p - b
    length = np.linalg.norm(axis, axis=1)
    if np.any(length < 1e-9) or not np.all(np.isfinite(length)):
        raise ValueError('every leg needs P_i != B_i (finite)')
    s = axis / length[:, None]
    return np.vstack([s.T, np.cross(p, s).T])


# ---------------------------------------------------------------------------------------
# Body model
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BodyModel:
    """
    Rigid-body model in q = [z, roll, pitch] (heave [m], angles [rad]).

    :param mass_kg: body mass
    :param inertia_kg_m2: 3x3 inertia about the COG in the body frame (diagonal used)
    :param gravity_m_per_s2: gravitational acceleration
    """

    mass_kg: float = robot.BODY_MASS_KG
    inertia_kg_m2: np.ndarray = field(default_factory=robot.box_inertia_kg_m2)
    gravity_m_per_s2: float = robot.GRAVITY_M_PER_S2

    @classmethod
    def box(cls, mass_kg: float = robot.BODY_MASS_KG,
            size_m: Tuple[float, float, float] = robot.BODY_SIZE_M) -> 'BodyModel':
        """Return the model of a solid box body, by default the paper's 1.6 x 1.6 x 1.2 m."""
        return cls(mass_kg, robot.box_inertia_kg_m2(mass_kg, size_m))

    def _principal(self) -> Tuple[float, float, float]:
        d = np.diag(np.asarray(self.inertia_kg_m2, dtype=float))
        return float(d[0]), float(d[1]), float(d[2])

    def mass_matrix(self, q: Vector) -> np.ndarray:
        """
        Return M(q) (3x3) for q = [z, roll, pitch].

        Rotational part W^T I W with body rates w = [roll', cos(roll) pitch',
        -sin(roll) pitch'] (zero yaw rate).
        """
        ixx, iyy, izz = self._principal()
        c, s = math.cos(q[1]), math.sin(q[1])
        return np.diag([self.mass_kg, ixx, iyy * c * c + izz * s * s])

    def coriolis_matrix(self, q: Vector, qd: Vector) -> np.ndarray:
        """Return C(q, q') (3x3, Christoffel form: M' - 2C is skew-symmetric)."""
        _, iyy, izz = self._principal()
        k = (izz - iyy) * math.sin(q[1]) * math.cos(q[1])
        roll_rate, pitch_rate = float(qd[1]), float(qd[2])
        return np.array([[0.0, 0.0, 0.0],
                         [0.0, 0.0, -k * pitch_rate],
                         [0.0, k * pitch_rate, k * roll_rate]])

    def gravity_vector(self, q: Vector) -> np.ndarray:
        """Return G(q): the weight m*g in z; no moment about the COG."""
        return np.array([self.mass_kg * self.gravity_m_per_s2, 0.0, 0.0])


def generalised_to_body_wrench(tau_q: Vector, roll_rad: float,
                               pitch_rad: float) -> np.ndarray:
    """
    Return the body-frame wrench [Fx, Fy, Fz, Mx, My, Mz] producing generalised force tau_q.

    The legs push along the body z axis, so a world-vertical force Q_z needs
    Fz = Q_z / (cos(roll) cos(pitch)); the moments follow from Q_rot = W^T M with Mz = 0.
    """
    cr, cp = math.cos(roll_rad), math.cos(pitch_rad)
    return np.array([0.0, 0.0, tau_q[0] / (cr * cp), tau_q[1], tau_q[2] / cr, 0.0])


def vertical_acceleration_m_per_s2(roll_rad: float, pitch_rad: float,
                                   accel_body_m_per_s2: Sequence[float],
                                   gravity_m_per_s2: float = robot.GRAVITY_M_PER_S2) -> float:
    """
    Return the world-vertical acceleration (gravity removed, + up) from an IMU's specific force.

    :param accel_body_m_per_s2: REP-145 linear acceleration in the body frame (z = +g at rest)
    """
    ax, ay, az = (float(v) for v in accel_body_m_per_s2)
    up = (-math.sin(pitch_rad) * ax + math.sin(roll_rad) * math.cos(pitch_rad) * ay
          + math.cos(roll_rad) * math.cos(pitch_rad) * az)
    return up - gravity_m_per_s2


def euler_rates(roll_rad: float, pitch_rad: float,
                body_rates_rad_per_s: Sequence[float]) -> Tuple[float, float]:
    """
    Return (roll rate, pitch rate) [rad/s] from a gyro's body rates p, q, r (the inverse of W).

    The planner's law is written in Euler-angle rates; a gyro measures body rates. The node
    and the fast path both convert with this function.

    :raises ValueError: pitch at +-90 deg (the conversion is singular)
    """
    p, q, r = (float(v) for v in body_rates_rad_per_s)
    cr, sr, cp = math.cos(roll_rad), math.sin(roll_rad), math.cos(pitch_rad)
    if abs(cp) < 1e-6:
        raise ValueError('pitch at +-90 deg')
    tp = math.tan(pitch_rad)
    return p + (q * sr + r * cr) * tp, q * cr - r * sr


# ---------------------------------------------------------------------------------------
# Allocation
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AllocationResult:
    """
    Allocated leg forces.

    :param forces_n: the six forces [N] within [f_min, f_max]
    :param residual: J @ forces - wrench (6,) [N, N m] (zero when reachable)
    :param saturated: per leg, True when the force sits on a bound
    """

    forces_n: np.ndarray
    residual: np.ndarray
    saturated: np.ndarray

    @property
    def residual_norm(self) -> float:
        """Return the Euclidean norm of the residual."""
        return float(np.linalg.norm(self.residual))

    @property
    def reachable(self) -> bool:
        """Return whether the wrench was reproduced (residual below tolerance)."""
        return self.residual_norm < RESIDUAL_TOLERANCE


def _bounded_lstsq(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                   x0: np.ndarray, max_iter: int = 100) -> np.ndarray:
    """
    Minimise |a x - b|^2 subject to lo <= x <= hi (primal active set; a full column rank).

    Each iteration solves the least-squares problem in the free variables with the others
    fixed on their bounds; a step that leaves the box is shortened and the blocking
    variable fixed; at a feasible minimiser the bound with the wrong-signed gradient is
    released. Strictly convex, so it ends in finitely many steps.
    """
    n = a.shape[1]
    x = np.clip(x0, lo, hi)
    fixed = np.zeros(n, dtype=bool)
    fixed[(x <= lo) | (x >= hi)] = True
    for _ in range(max_iter):
        free = ~fixed
        x_new = x.copy()
        if np.any(free):
            rhs = b - a[:, fixed] @ x[fixed]
            x_new[free] = np.linalg.lstsq(a[:, free], rhs, rcond=None)[0]
        step = x_new - x
        if np.all(x_new >= lo - 1e-12) and np.all(x_new <= hi + 1e-12):
            x = np.clip(x_new, lo, hi)
            grad = a.T @ (a @ x - b)
            at_lo = fixed & (x <= lo)
            at_hi = fixed & (x >= hi)
            # KKT: at a lower bound the gradient must be >= 0, at an upper bound <= 0.
            wrong = np.where(at_lo, -grad, 0.0) + np.where(at_hi, grad, 0.0)
            worst = int(np.argmax(wrong))
            if wrong[worst] <= 1e-9 * (1.0 + np.abs(grad).max()):
                return x
            fixed[worst] = False
            continue
        alpha, block = 1.0, -1
        for i in np.flatnonzero(free):
            if step[i] < 0.0 and x_new[i] < lo[i]:
                t = (lo[i] - x[i]) / step[i]
            elif step[i] > 0.0 and x_new[i] > hi[i]:
                t = (hi[i] - x[i]) / step[i]
            else:
                continue
            if t < alpha:
                alpha, block = t, int(i)
        x = np.clip(x + max(alpha, 0.0) * step, lo, hi)
        if block >= 0:
            x[block] = lo[block] if step[block] < 0.0 else hi[block]
            fixed[block] = True
    return x


def allocate_forces(wrench: Vector, jacobian: np.ndarray, f_min_n: float,
                    f_max_n: float, f_ref_n: Union[float, Vector],
                    weights: Optional[Vector] = None,
                    regularisation: float = 1e-6) -> AllocationResult:
    """
    Allocate the leg forces for a demanded wrench by bounded weighted least squares.

    Minimises |W (J F - wrench)|^2 + regularisation |F - f_ref|^2 with
    f_min <= F_i <= f_max. J is never inverted: directions it cannot produce (x, y, yaw for
    vertical legs) are left to the residual, and the small pull toward ``f_ref`` fixes the
    forces in its null space (the internal forces of the six legs).

    :param wrench: demanded [Fx, Fy, Fz, Mx, My, Mz] about the COG [N, N m]
    :param jacobian: (6, n) force Jacobian
    :param f_min_n: lower bound (> 0: a wheel cannot pull)
    :param f_max_n: upper bound
    :param f_ref_n: the preferred forces (scalar or (n,)), e.g. the static share m*g/6
    :param weights: per-row weights of the wrench residual (6,), default ones
    :param regularisation: weight of the pull toward f_ref (> 0)
    :returns: the forces, the residual J F - wrench and which legs saturate
    :raises ValueError: on bad bounds, shapes or non-finite inputs
    """
    j = np.asarray(jacobian, dtype=float)
    w = np.asarray(wrench, dtype=float).reshape(-1)
    n = j.shape[1]
    if j.shape[0] != w.size:
        raise ValueError(f'wrench has {w.size} rows, the Jacobian {j.shape[0]}')
    if not 0.0 < f_min_n < f_max_n:
        raise ValueError(f'need 0 < f_min < f_max, got {f_min_n}, {f_max_n}')
    if regularisation <= 0.0:
        raise ValueError('regularisation must be > 0')
    ref = np.broadcast_to(np.asarray(f_ref_n, dtype=float), (n,)).copy()
    row_w = np.ones(w.size) if weights is None else np.asarray(weights, dtype=float)
    if row_w.shape != (w.size,) or np.any(row_w < 0.0):
        raise ValueError('weights need one non-negative value per wrench row')
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(j)) and np.all(np.isfinite(ref))):
        raise ValueError('non-finite wrench, Jacobian or reference')
    lo, hi = np.full(n, float(f_min_n)), np.full(n, float(f_max_n))
    root = math.sqrt(regularisation)
    a = np.vstack([row_w[:, None] * j, root * np.eye(n)])
    b = np.concatenate([row_w * w, root * ref])
    forces = _bounded_lstsq(a, b, lo, hi, ref)
    span = 1e-9 * (f_max_n - f_min_n)
    saturated = (forces <= f_min_n + span) | (forces >= f_max_n - span)
    return AllocationResult(forces, j @ forces - w, saturated)


# ---------------------------------------------------------------------------------------
# Planner
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannerConfig:
    """
    Settings of :class:`PosturePlanner` (SI units; gains in 1/s^2 and 1/s).

    Default gains: omega_n = 20 rad/s, zeta = 0.8 (K_P = omega_n^2, K_D = 2 zeta omega_n),
    chosen from a sweep against the mock robot; see docs/posture_planner.md.
    """

    law: str = 'virtual_model'
    kp_roll: float = 400.0
    kd_roll: float = 32.0
    kp_pitch: float = 400.0
    kd_pitch: float = 32.0
    kd_heave: float = 2.0
    heave_leak_time_s: float = 1.0
    mass_kg: float = robot.BODY_MASS_KG
    body_size_m: Tuple[float, float, float] = robot.BODY_SIZE_M
    gravity_m_per_s2: float = robot.GRAVITY_M_PER_S2
    body_points_m: Optional[np.ndarray] = None      # None: robot.LegGeometry()
    wheel_points_m: Optional[np.ndarray] = None
    force_min_n: float = 100.0
    force_max_n: float = 3000.0
    force_rate_limit_n_per_s: float = 2000.0
    # Rod centring: the heave row steers the mean rod extension back to the working
    # extension (omega_c^2 and 2 zeta omega_c), so the rods keep stroke for the next
    # obstacle; force control alone leaves the body height (and so the rods) to drift.
    rod_centering_gain_per_s2: float = 4.0
    rod_centering_damping_per_s: float = 2.8
    working_extension_m: float = robot.WORKING_EXTENSION_M
    rod_timeout_s: float = 0.25
    filter_time_constant_s: float = 0.0              # 0: no first-order filter
    imu_timeout_s: float = 0.25
    wrench_weights: Tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    regularisation: float = 1e-6

    def validate(self) -> None:
        """Raise ValueError with a reason when the settings are inconsistent."""
        if self.law not in LAWS:
            raise ValueError(f'law must be one of {LAWS}, got {self.law!r}')
        for name in ('kp_roll', 'kd_roll', 'kp_pitch', 'kd_pitch', 'kd_heave',
                     'heave_leak_time_s', 'mass_kg', 'gravity_m_per_s2', 'force_min_n',
                     'force_max_n', 'force_rate_limit_n_per_s', 'rod_centering_gain_per_s2',
                     'rod_centering_damping_per_s', 'working_extension_m', 'rod_timeout_s',
                     'filter_time_constant_s', 'imu_timeout_s', 'regularisation'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f'{name} must be a finite number, got {value!r}')
        if not self.regularisation > 0.0:
            raise ValueError('regularisation must be > 0')
        if not 0.0 < self.force_min_n < self.force_max_n:
            raise ValueError('need 0 < force_min_n < force_max_n')
        share = self.mass_kg * self.gravity_m_per_s2 / 6.0
        if not self.force_min_n <= share <= self.force_max_n:
            raise ValueError(f'the static share {share:.1f} N must lie in '
                             f'[force_min_n, force_max_n]')
        for name in ('kp_roll', 'kd_roll', 'kp_pitch', 'kd_pitch', 'kd_heave',
                     'rod_centering_gain_per_s2', 'rod_centering_damping_per_s'):
            if getattr(self, name) < 0.0:
                raise ValueError(f'{name} must be >= 0')
        if self.force_rate_limit_n_per_s <= 0.0 or self.imu_timeout_s <= 0.0:
            raise ValueError('force_rate_limit_n_per_s and imu_timeout_s must be > 0')
        if self.mass_kg <= 0.0 or self.heave_leak_time_s <= 0.0:
            raise ValueError('mass_kg and heave_leak_time_s must be > 0')
        if self.filter_time_constant_s < 0.0:
            raise ValueError('filter_time_constant_s must be >= 0')
        if self.rod_timeout_s <= 0.0 or self.working_extension_m < 0.0:
            raise ValueError('rod_timeout_s must be > 0 and working_extension_m >= 0')


@dataclass(frozen=True)
class PlannerStatus:
    """What the planner did last (for diagnostics and logs)."""

    imu_fresh: bool
    imu_received: bool
    law: str
    target_n: np.ndarray
    output_n: np.ndarray
    wrench: np.ndarray
    residual_norm: float
    saturated_legs: int
    rate_limited: bool
    imu_fault: Optional[str] = None
    numeric_faults: int = 0


class PosturePlanner:
    """
    Posture planner: IMU samples in, six rate-limited desired leg forces out.

    Call :meth:`update_imu` for each IMU sample and :meth:`desired_forces` at the force-loop
    rate; times are seconds on one monotonic clock of the caller's choice.
    """

    def __init__(self, config: PlannerConfig = PlannerConfig()):
        self._config = config
        self._reference = np.zeros(2)
        self._reference_rate = np.zeros(2)
        self._reference_accel = np.zeros(2)
        self._imu_t: Optional[float] = None
        self._q = np.zeros(3)
        self._qd = np.zeros(3)
        self._heave_velocity = 0.0
        self._rod_t: Optional[float] = None
        self._rod_mean_m = 0.0
        self._rod_mean_rate_m_per_s = 0.0
        self._last_allocation: Optional[AllocationResult] = None
        self._wrench = np.zeros(6)
        self._output: Optional[np.ndarray] = None
        self._filtered: Optional[np.ndarray] = None
        self._out_t: Optional[float] = None
        self._rate_limited = False
        self._target: Optional[np.ndarray] = None
        self._imu_fault: Optional[str] = None
        self.numeric_faults = 0
        self.configure(config)

    # -- configuration -------------------------------------------------------------------
    @property
    def config(self) -> PlannerConfig:
        """Return the current settings."""
        return self._config

    @property
    def jacobian(self) -> np.ndarray:
        """Return the force Jacobian in use."""
        return self._jacobian.copy()

    @property
    def static_share_n(self) -> float:
        """Return m*g/6 [N]."""
        return self._config.mass_kg * self._config.gravity_m_per_s2 / 6.0

    def configure(self, config: PlannerConfig) -> None:
        """Apply new settings, keeping the state (no jump in the output)."""
        config.validate()
        geometry = robot.LegGeometry()
        body = geometry.body_points_m if config.body_points_m is None else config.body_points_m
        wheel = (geometry.wheel_points_m if config.wheel_points_m is None
                 else config.wheel_points_m)
        self._jacobian = force_jacobian(body, wheel)
        self._model = BodyModel(config.mass_kg,
                                robot.box_inertia_kg_m2(config.mass_kg, config.body_size_m),
                                config.gravity_m_per_s2)
        self._config = config
        self._refresh_target()

    def update_config(self, **changes) -> None:
        """Apply some settings by name (dataclasses.replace), keeping the state."""
        self.configure(replace(self._config, **changes))

    def set_reference(self, roll_rad: float, pitch_rad: float, roll_rate_rad_per_s: float = 0.0,
                      pitch_rate_rad_per_s: float = 0.0,
                      roll_accel_rad_per_s2: float = 0.0,
                      pitch_accel_rad_per_s2: float = 0.0) -> None:
        """
        Set the reference posture q* (and optionally its rates q'* and accelerations q''*).

        :raises ValueError: for a non-finite value
        """
        values = (roll_rad, pitch_rad, roll_rate_rad_per_s, pitch_rate_rad_per_s,
                  roll_accel_rad_per_s2, pitch_accel_rad_per_s2)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f'non-finite reference {values!r}')
        self._reference = np.array(values[0:2], dtype=float)
        self._reference_rate = np.array(values[2:4], dtype=float)
        self._reference_accel = np.array(values[4:6], dtype=float)
        self._refresh_target()

    @property
    def reference(self) -> Tuple[float, float]:
        """Return the reference roll and pitch [rad]."""
        return float(self._reference[0]), float(self._reference[1])

    # -- inputs --------------------------------------------------------------------------
    def update_imu(self, t_s: float, roll_rad: float, pitch_rad: float,
                   roll_rate_rad_per_s: float, pitch_rate_rad_per_s: float,
                   vertical_accel_m_per_s2: Optional[float] = None) -> None:
        """
        Take one IMU sample (angles, gyro rates, optional vertical acceleration).

        :param t_s: receipt time [s] on the planner's clock
        :param vertical_accel_m_per_s2: world-vertical acceleration, gravity removed, + up
        :raises ValueError: for a non-finite sample (the previous sample is kept)
        """
        values = (t_s, roll_rad, pitch_rad, roll_rate_rad_per_s, pitch_rate_rad_per_s)
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError(f'non-finite IMU sample {values!r}')
        if abs(roll_rad) >= math.pi / 2.0 or abs(pitch_rad) >= math.pi / 2.0:
            raise ValueError(f'roll/pitch out of the model range: {roll_rad}, {pitch_rad}')
        if vertical_accel_m_per_s2 is not None:
            accel = float(vertical_accel_m_per_s2)
            if not math.isfinite(accel):
                raise ValueError('non-finite vertical acceleration')
            dt = 0.0 if self._imu_t is None else max(0.0, min(t_s - self._imu_t, 1.0))
            # Leaky integral: a velocity estimate without the drift of a pure integral.
            self._heave_velocity = (self._heave_velocity
                                    * math.exp(-dt / self._config.heave_leak_time_s)
                                    + accel * dt)
        self._imu_t = float(t_s)
        self._q = np.array([0.0, roll_rad, pitch_rad], dtype=float)
        self._qd = np.array([self._heave_velocity, roll_rate_rad_per_s, pitch_rate_rad_per_s],
                            dtype=float)
        self._refresh_target()

    def update_rods(self, t_s: float, extension_m: Sequence[float],
                    velocity_m_per_s: Sequence[float]) -> None:
        """
        Take the rod extensions [m] and velocities [m/s] of the legs (for rod centring).

        :raises ValueError: for non-finite values (the previous sample is kept)
        """
        ext = np.asarray(extension_m, dtype=float)
        vel = np.asarray(velocity_m_per_s, dtype=float)
        if ext.size == 0 or ext.shape != vel.shape or not math.isfinite(float(t_s)) \
                or not (np.all(np.isfinite(ext)) and np.all(np.isfinite(vel))):
            raise ValueError('rod state must be finite, one extension and velocity per leg')
        self._rod_t = float(t_s)
        self._rod_mean_m = float(ext.mean())
        self._rod_mean_rate_m_per_s = float(vel.mean())

    def rods_fresh(self, t_s: float) -> bool:
        """Return whether a rod state newer than ``rod_timeout_s`` exists at ``t_s``."""
        return self._rod_t is not None and t_s - self._rod_t <= self._config.rod_timeout_s

    def rod_centering_accel_m_per_s2(self) -> float:
        """Return the heave acceleration that re-centres the rods (0 without rod data)."""
        c = self._config
        if self._rod_t is None or (self._imu_t is not None
                                   and self._imu_t - self._rod_t > c.rod_timeout_s):
            return 0.0
        return (c.rod_centering_gain_per_s2 * (c.working_extension_m - self._rod_mean_m)
                - c.rod_centering_damping_per_s * self._rod_mean_rate_m_per_s)

    # -- law -----------------------------------------------------------------------------
    def generalised_force(self) -> np.ndarray:
        """Return tau* = [Q_z, Q_roll, Q_pitch] of the selected law at the last sample."""
        c = self._config
        q, qd = self._q, self._qd
        m = self._model.mass_matrix(q)
        cor = self._model.coriolis_matrix(q, qd)
        g = self._model.gravity_vector(q)
        kp = np.array([c.kp_roll, c.kp_pitch])
        kd = np.array([c.kd_roll, c.kd_pitch])
        rate_error = self._reference_rate - qd[1:]
        if c.law == 'virtual_model':
            accel = self._reference_accel + kd * rate_error + kp * (self._reference - q[1:])
            rot = m[1:, 1:] @ accel + cor[1:, 1:] @ qd[1:]
        else:
            accel = self._reference_accel + kd * rate_error
            rot = m[1:, 1:] @ accel + cor[1:, 1:] @ rate_error
        heave = g[0] + m[0, 0] * (self.rod_centering_accel_m_per_s2() - c.kd_heave * qd[0])
        return np.array([heave, rot[0], rot[1]]) + np.array([0.0, g[1], g[2]])

    def _refresh_target(self) -> None:
        c = self._config
        if self._imu_t is None:
            self._target = None
            return
        try:
            wrench = generalised_to_body_wrench(self.generalised_force(), self._q[1],
                                                self._q[2])
            allocation = allocate_forces(
                wrench, self._jacobian, c.force_min_n, c.force_max_n, self.static_share_n,
                c.wrench_weights, c.regularisation)
            if not np.all(np.isfinite(allocation.forces_n)):
                raise ValueError('non-finite allocated forces')
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            # Never raise out of an input callback: fall back to the static share.
            self.numeric_faults += 1
            self._target = None
            return
        self._wrench = wrench
        self._last_allocation = allocation
        self._target = allocation.forces_n

    def set_imu_fault(self, reason: Optional[str]) -> None:
        """Mark the IMU implausible (target = static share) or, with None, valid again."""
        self._imu_fault = reason

    @property
    def imu_fault(self) -> Optional[str]:
        """Return why the IMU is marked implausible (None: it is not)."""
        return self._imu_fault

    def imu_fresh(self, t_s: float) -> bool:
        """Return whether an IMU sample newer than ``imu_timeout_s`` exists at ``t_s``."""
        return self._imu_t is not None and t_s - self._imu_t <= self._config.imu_timeout_s

    def target_forces(self, t_s: float) -> np.ndarray:
        """Return the allocated forces before smoothing (static share when the IMU is stale)."""
        if self._target is None or self._imu_fault is not None or not self.imu_fresh(t_s):
            return np.full(6, self.static_share_n)
        return self._target.copy()

    # -- output --------------------------------------------------------------------------
    def desired_forces(self, t_s: float) -> np.ndarray:
        """
        Return the six desired forces F* [N] at ``t_s``, rate-limited and optionally filtered.

        Each F_i* moves at most ``force_rate_limit_n_per_s * dt`` from the previous call
        (dt = time since that call, 0 for a time that goes backwards). Before the first
        call the output is the static share m*g/6. A stale IMU makes the target the static
        share (reached at the same bounded rate).
        """
        c = self._config
        target = self.target_forces(t_s)
        if self._output is None:
            self._output = np.full(6, self.static_share_n)
            self._filtered = self._output.copy()
            self._out_t = t_s
        out_t = t_s if self._out_t is None else self._out_t    # set with _output
        dt = max(0.0, t_s - out_t)
        self._out_t = max(out_t, t_s)
        if c.filter_time_constant_s > 0.0:
            self._filtered = self._filtered + (target - self._filtered) * (
                1.0 - math.exp(-dt / c.filter_time_constant_s))
        else:
            self._filtered = target
        if not np.all(np.isfinite(self._filtered)):
            self.numeric_faults += 1
            self._filtered = self._output.copy()
        limit = c.force_rate_limit_n_per_s * dt
        change = np.clip(self._filtered - self._output, -limit, limit)
        self._rate_limited = bool(np.any(np.abs(self._filtered - self._output) > limit + 1e-9))
        output = np.clip(self._output + change, c.force_min_n, c.force_max_n)
        if not np.all(np.isfinite(output)):
            self.numeric_faults += 1
            output = np.full(6, self.static_share_n)
        self._output = output
        return self._output.copy()

    def status(self, t_s: float) -> PlannerStatus:
        """Return the planner's state at ``t_s`` for diagnostics."""
        alloc = self._last_allocation
        output = self._output if self._output is not None else np.full(6, self.static_share_n)
        return PlannerStatus(
            imu_fresh=self.imu_fresh(t_s), imu_received=self._imu_t is not None,
            law=self._config.law, target_n=self.target_forces(t_s), output_n=output.copy(),
            wrench=self._wrench.copy(),
            residual_norm=alloc.residual_norm if alloc is not None else 0.0,
            saturated_legs=int(alloc.saturated.sum()) if alloc is not None else 0,
            rate_limited=self._rate_limited, imu_fault=self._imu_fault,
            numeric_faults=self.numeric_faults)
