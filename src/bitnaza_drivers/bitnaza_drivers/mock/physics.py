"""
The mock robot's physics: BITNAZA's body on six velocity-commanded wheel-legs.

Plain Python and numpy; no ROS import. See ``docs/mock_robot.md`` for the equations.

State: heave z (COG height above the ground datum), roll phi, pitch theta and their rates;
forward motion x(t) = x0 + v * max(0, t - start_delay) is kinematic, yaw is 0. Per leg i:
rod extension e_i and rod velocity r_i (first-order lag on the velocity command, speed and
stroke limits). The body attachment P_i (body frame) is at world height z + (R P_i)_z with
R = Ry(theta) Rx(phi); the wheel follows the ground h_i under (x + (R P_i)_x, (R P_i)_y).
The legs are along the body z axis; with c = cos(phi) cos(theta) the distance from P_i to
the ground along the leg is D_i / c, D_i = z + (R P_i)_z - h_i. Spring compression

    S_i = L0 + R_w + e_i - D_i / c       (L0: P_i to wheel centre at e = 0, R_w: wheel radius)

and the leg force (massless wheel, unilateral contact)

    F_i = max(0, K S_i + B dS_i/dt)  if S_i > 0,   F_i = 0 otherwise.

Body: m z'' = c sum F_i - m g;  Ixx phi'' = sum y_i F_i;  Iyy theta'' = -sum x_i F_i
(torques of forces along body z at P_i = (x_i, y_i, z_i); small-angle Euler equations,
gyroscopic terms neglected). Integration: semi-implicit (symplectic) Euler with sub-steps of
at most ``max_substep_s``, the rod lag discretised exactly (zero-order hold).
"""
import math
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from bitnaza_drivers.mock.courses import Course, flat_course
from bitnaza_drivers.mock.sensor_models import (ForceSensorModel, ImuModel, ImuNoiseParameters,
                                                ImuReading, SensorFault)
from bitnaza_msgs_py import robot
from bitnaza_msgs_py.contract import LEG_COUNT


@dataclass(frozen=True)
class SimulationParameters:
    """
    Everything the physics needs (defaults: BITNAZA, errata spring/damper values).

    :param inertia_kg_m2: (Ixx, Iyy) about the COG; None = the 1.6 x 1.6 x 1.2 m box
    :param speed_m_per_s: forward speed (kinematic)
    :param start_delay_s: the robot stands still this long before driving
    :param cylinder_time_constant_s: first-order lag of the rod velocity on its command
    :param max_rod_velocity_m_per_s: the drives' speed limit
    :param max_substep_s: largest integration sub-step
    :param force_noise_stddev_n: force sensor white noise [N rms]
    :param force_bias_stddev_n: spread of the force sensors' constant bias [N rms]
    :param imu: IMU noise numbers (MTi-300 defaults)
    """

    mass_kg: float = robot.BODY_MASS_KG
    body_size_m: Tuple[float, float, float] = robot.BODY_SIZE_M
    inertia_kg_m2: Optional[Tuple[float, float]] = None
    gravity_m_per_s2: float = robot.GRAVITY_M_PER_S2
    geometry: robot.LegGeometry = field(default_factory=robot.LegGeometry)
    wheel_radius_m: float = robot.WHEEL_RADIUS_M
    leg_length_at_zero_extension_m: float = robot.LEG_LENGTH_AT_ZERO_EXTENSION_M
    working_extension_m: float = robot.WORKING_EXTENSION_M
    stroke_m: Tuple[float, float] = robot.STROKE_M
    spring_stiffness_n_per_m: float = robot.SPRING_STIFFNESS_N_PER_M
    spring_damping_n_s_per_m: float = robot.SPRING_DAMPING_N_S_PER_M
    speed_m_per_s: float = 0.3
    start_delay_s: float = 0.0
    cylinder_time_constant_s: float = 0.02
    max_rod_velocity_m_per_s: float = 0.3
    max_substep_s: float = 0.004
    force_noise_stddev_n: float = 5.0
    force_bias_stddev_n: float = 0.0
    imu: ImuNoiseParameters = field(default_factory=ImuNoiseParameters)

    def __post_init__(self) -> None:
        """Reject non-physical values."""
        positive = ('mass_kg', 'gravity_m_per_s2', 'wheel_radius_m',
                    'leg_length_at_zero_extension_m', 'spring_stiffness_n_per_m',
                    'cylinder_time_constant_s', 'max_rod_velocity_m_per_s', 'max_substep_s')
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')
        for name in ('spring_damping_n_s_per_m', 'speed_m_per_s', 'start_delay_s',
                     'force_noise_stddev_n', 'force_bias_stddev_n'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{name} must be finite and >= 0, got {value!r}')
        low, high = self.stroke_m
        if not (0.0 <= low < high and low <= self.working_extension_m <= high):
            raise ValueError('need 0 <= stroke min <= working extension <= stroke max')
        if self.inertia_kg_m2 is not None and not all(
                math.isfinite(v) and v > 0.0 for v in self.inertia_kg_m2):
            raise ValueError('inertia_kg_m2 must hold two values > 0')

    def inertia(self) -> Tuple[float, float]:
        """Return (Ixx, Iyy) [kg m^2]."""
        if self.inertia_kg_m2 is not None:
            return float(self.inertia_kg_m2[0]), float(self.inertia_kg_m2[1])
        tensor = robot.box_inertia_kg_m2(self.mass_kg, self.body_size_m)
        return float(tensor[0, 0]), float(tensor[1, 1])

    def static_compression_m(self) -> float:
        """Return the spring compression of each leg at rest on flat ground [m]."""
        return self.mass_kg * self.gravity_m_per_s2 / (LEG_COUNT * self.spring_stiffness_n_per_m)

    def with_(self, **changes) -> 'SimulationParameters':
        """Return a copy with ``changes`` applied."""
        return replace(self, **changes)


class RobotSimulator:
    """
    The mock BITNAZA: step it with six rod velocity commands, read forces and posture.

    Typical use at the force-loop rate::

        sim = RobotSimulator(SimulationParameters(), load_course('parallel'), seed=1)
        while sim.time_s < sim.course_duration_s():
            forces = sim.force_sample()            # noisy, NaN for a silent sensor
            sim.step(0.004, controller(forces))    # 250 Hz
    """

    def __init__(self, params: Optional[SimulationParameters] = None,
                 course: Optional[Course] = None, seed: int = 0) -> None:
        """
        Create the robot standing level at static equilibrium, rods at working extension.

        :param params: physical parameters (defaults if None)
        :param course: terrain (flat if None)
        :param seed: seeds the sensor noise (reproducible runs)
        """
        self.params = params or SimulationParameters()
        self.course = course or flat_course()
        self.seed = int(seed)
        p = self.params
        points = np.asarray(p.geometry.body_points_m, dtype=float)
        if points.shape != (LEG_COUNT, 3):
            raise ValueError(f'geometry needs {LEG_COUNT} x 3 body points')
        self._points = points.copy()
        self._ixx, self._iyy = p.inertia()
        # Rows: sum F, roll torque, pitch torque (torque of F e_z at P_i in the body frame).
        self._wrench_map = np.vstack([np.ones(LEG_COUNT), points[:, 1], -points[:, 0]])
        self._free_length_m = p.leg_length_at_zero_extension_m + p.wheel_radius_m
        self._k = p.spring_stiffness_n_per_m
        self._b = p.spring_damping_n_s_per_m
        # Scratch arrays: the fast path allocates nothing per sub-step but numpy temporaries.
        self._coef = np.zeros((3, 4))
        self._rot = np.zeros((LEG_COUNT, 4))          # columns: rx, ry, rz, d rz / dt
        self._xw = np.zeros(LEG_COUNT)
        self._ground = np.zeros(LEG_COUNT)
        self._ground_slope = np.zeros(LEG_COUNT)
        self._dist = np.zeros(LEG_COUNT)
        self._comp = np.zeros(LEG_COUNT)
        self._comp_rate = np.zeros(LEG_COUNT)
        self._force = np.zeros(LEG_COUNT)
        self._tmp = np.zeros(LEG_COUNT)
        self._contact = np.zeros(LEG_COUNT, dtype=bool)
        self._wrench = np.zeros(3)
        self._cmd = np.zeros(LEG_COUNT)
        self._frozen = np.zeros(LEG_COUNT, dtype=bool)
        self._sample = np.zeros(LEG_COUNT)
        self.rejected_commands = 0
        self._alpha_cache: Tuple[float, float] = (-1.0, 0.0)
        seq = np.random.SeedSequence(self.seed)
        imu_seed, force_seed = seq.spawn(2)
        self.imu_model = ImuModel(p.imu, np.random.default_rng(imu_seed))
        self.force_model = ForceSensorModel(p.force_noise_stddev_n, p.force_bias_stddev_n,
                                            np.random.default_rng(force_seed))
        self.reset()

    # -- set-up --------------------------------------------------------------------------
    def reset(self) -> None:
        """Put the robot back at the course start, level, at static equilibrium."""
        p = self.params
        self._t = 0.0
        self._x = self.course.start_x_m
        self._phi = self._theta = 0.0
        self._phid = self._thetad = self._zd = 0.0
        self._zdd = 0.0
        self._ext = np.full(LEG_COUNT, p.working_extension_m)
        self._vel = np.zeros(LEG_COUNT)
        self._cmd[:] = 0.0
        ground = self.course.height_m(self._x + self._points[:, 0], self._points[:, 1])
        # S_i = static compression with e = e_w: z = h + L0 + R_w + e_w - S0 - z_i (mean).
        heave = ground + self._free_length_m + p.working_extension_m \
            - p.static_compression_m() - self._points[:, 2]
        self._z = float(np.mean(heave))
        self._fresh = False
        self._evaluate()

    def nominal_heave_m(self) -> float:
        """Return the static heave on flat ground at working extension [m]."""
        p = self.params
        return float(self._free_length_m + p.working_extension_m - p.static_compression_m()
                     - np.mean(self._points[:, 2]))

    def set_state(self, heave_m: Optional[float] = None, roll_rad: Optional[float] = None,
                  pitch_rad: Optional[float] = None,
                  rates: Optional[Sequence[float]] = None,
                  rod_extension_m: Optional[Sequence[float]] = None) -> None:
        """
        Overwrite parts of the state (tests: drops, initial tilts).

        :param rates: (dz/dt [m/s], dphi/dt [rad/s], dtheta/dt [rad/s])
        """
        if heave_m is not None:
            self._z = float(heave_m)
        if roll_rad is not None:
            self._phi = float(roll_rad)
        if pitch_rad is not None:
            self._theta = float(pitch_rad)
        if rates is not None:
            self._zd, self._phid, self._thetad = (float(v) for v in rates)
        if rod_extension_m is not None:
            low, high = self.params.stroke_m
            self._ext[:] = np.clip(np.asarray(rod_extension_m, dtype=float), low, high)
        self._fresh = False
        self._evaluate()

    # -- faults --------------------------------------------------------------------------
    def set_drive_fault(self, leg: int, faulted: bool = True) -> None:
        """Freeze (or release) the cylinder of ``leg`` (1..6): it stops and ignores commands."""
        self._frozen[_index(leg)] = bool(faulted)
        if faulted:
            self._vel[_index(leg)] = 0.0

    def drive_faults(self) -> np.ndarray:
        """Return which cylinders are frozen by a drive fault (bool[6])."""
        return self._frozen.copy()

    def set_force_sensor_fault(self, leg: int, mode: Union[SensorFault, str]) -> None:
        """Set ``leg``'s force sensor fault: ``none``, ``silent`` or ``stuck`` (SensorFault)."""
        self.force_model.set_fault(leg, mode)

    # -- stepping ------------------------------------------------------------------------
    def step(self, dt_s: float, rod_velocity_commands_m_per_s=None) -> None:
        """
        Advance the physics by ``dt_s`` holding the six rod velocity commands [m/s].

        Non-finite commands are replaced by 0 and counted in ``rejected_commands``; commands
        beyond the drives' speed limit are clamped. A frozen (faulted) cylinder ignores its
        command.

        :param dt_s: time step [s] (> 0; split into sub-steps of at most max_substep_s)
        :param rod_velocity_commands_m_per_s: six velocities (+ extends); None = all 0
        :raises ValueError: for a non-positive or non-finite dt_s
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f'dt_s must be finite and > 0, got {dt_s!r}')
        cmd = self._cmd
        if rod_velocity_commands_m_per_s is None:
            cmd[:] = 0.0
        else:
            cmd[:] = rod_velocity_commands_m_per_s
            if not np.isfinite(cmd).all():
                bad = ~np.isfinite(cmd)
                self.rejected_commands += int(bad.sum())
                cmd[bad] = 0.0
        limit = self.params.max_rod_velocity_m_per_s
        np.clip(cmd, -limit, limit, out=cmd)
        if self._frozen.any():
            cmd[self._frozen] = 0.0
        n = max(1, int(math.ceil(dt_s / self.params.max_substep_s - 1e-9)))
        h = dt_s / n
        if self._alpha_cache[0] != h:
            self._alpha_cache = (h, 1.0 - math.exp(-h / self.params.cylinder_time_constant_s))
        alpha = self._alpha_cache[1]
        lag_gain = self.params.cylinder_time_constant_s * alpha    # exact ZOH position
        low, high = self.params.stroke_m
        m = self.params.mass_kg
        g = self.params.gravity_m_per_s2
        ext, vel = self._ext, self._vel
        for _ in range(n):
            if not self._fresh:
                self._evaluate()
            fz, tau_x, tau_y = self._wrench.tolist()
            c = math.cos(self._phi) * math.cos(self._theta)
            # Semi-implicit Euler: velocities from the forces, then positions.
            self._zd += (fz * c / m - g) * h
            self._phid += tau_x / self._ixx * h
            self._thetad += tau_y / self._iyy * h
            self._z += self._zd * h
            self._phi += self._phid * h
            self._theta += self._thetad * h
            # Rod: exact zero-order hold of the first-order lag, then the stroke limits.
            ext += cmd * h
            np.subtract(vel, cmd, out=self._tmp)
            self._tmp *= lag_gain
            ext += self._tmp
            vel += alpha * (cmd - vel)
            if ext.min() < low or ext.max() > high:
                below = ext < low
                above = ext > high
                ext[below] = low
                ext[above] = high
                vel[(below & (vel < 0.0)) | (above & (vel > 0.0))] = 0.0
            self._t += h
            if self._t > self.params.start_delay_s:
                self._x += self.params.speed_m_per_s * min(h, self._t
                                                           - self.params.start_delay_s)
            self._fresh = False
        self._evaluate()

    def _evaluate(self) -> None:
        """Compute leg forces and the wrench at the current state (fills scratch arrays)."""
        sphi, cphi = math.sin(self._phi), math.cos(self._phi)
        sth, cth = math.sin(self._theta), math.cos(self._theta)
        phid, thd = self._phid, self._thetad
        coef = self._coef
        # (R P)_x, (R P)_y, (R P)_z and d(R P)_z/dt, R = Ry(theta) Rx(phi).
        coef[0, 0], coef[1, 0], coef[2, 0] = cth, sth * sphi, sth * cphi
        coef[0, 1], coef[1, 1], coef[2, 1] = 0.0, cphi, -sphi
        coef[0, 2], coef[1, 2], coef[2, 2] = -sth, cth * sphi, cth * cphi
        coef[0, 3] = -cth * thd
        coef[1, 3] = -sth * thd * sphi + cth * cphi * phid
        coef[2, 3] = -sth * thd * cphi - cth * sphi * phid
        rot = np.dot(self._points, coef, out=self._rot)
        np.add(rot[:, 0], self._x, out=self._xw)
        self.course.fill(self._xw, rot[:, 1], self._ground, self._ground_slope)
        c = cth * cphi
        cdot = -sphi * cth * phid - cphi * sth * thd
        speed = self.params.speed_m_per_s if self._t >= self.params.start_delay_s else 0.0
        dist, comp, rate, tmp = self._dist, self._comp, self._comp_rate, self._tmp
        # D = z + rz - h;  S = L0 + Rw + e - D / c
        np.add(rot[:, 2], self._z, out=dist)
        dist -= self._ground
        np.multiply(dist, -1.0 / c, out=comp)
        comp += self._ext
        comp += self._free_length_m
        # dS/dt = r - (dz + drz - dh) / c + D dc / c^2,  dh = dh/dx * v
        np.multiply(self._ground_slope, speed, out=tmp)
        np.subtract(tmp, rot[:, 3], out=rate)
        rate -= self._zd
        rate *= 1.0 / c
        rate += self._vel
        np.multiply(dist, cdot / (c * c), out=tmp)
        rate += tmp
        force = self._force
        np.multiply(comp, self._k, out=force)
        np.multiply(rate, self._b, out=tmp)
        force += tmp
        np.greater(comp, 0.0, out=self._contact)
        np.maximum(force, 0.0, out=force)
        force *= self._contact
        np.dot(self._wrench_map, force, out=self._wrench)
        self._zdd = float(self._wrench[0]) * c / self.params.mass_kg \
            - self.params.gravity_m_per_s2
        self._fresh = True

    # -- state ---------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Return the simulated time [s]."""
        return self._t

    @property
    def x_m(self) -> float:
        """Return the COG's x along the course [m]."""
        return self._x

    @property
    def roll_rad(self) -> float:
        """Return the true roll [rad] (REP-103: positive = left side up)."""
        return self._phi

    @property
    def pitch_rad(self) -> float:
        """Return the true pitch [rad] (positive = nose down)."""
        return self._theta

    @property
    def heave_m(self) -> float:
        """Return the COG height above the ground datum [m]."""
        return self._z

    @property
    def rates(self) -> Tuple[float, float, float]:
        """Return (dz/dt [m/s], droll/dt [rad/s], dpitch/dt [rad/s])."""
        return self._zd, self._phid, self._thetad

    def leg_forces_n(self) -> np.ndarray:
        """Return the true leg forces [N] (compression positive, 0 off the ground)."""
        return self._force.copy()

    def spring_compression_m(self) -> np.ndarray:
        """Return the spring compression S_i [m] (negative: wheel off the ground)."""
        return self._comp.copy()

    def rod_extension_m(self) -> np.ndarray:
        """Return the rod extensions [m]."""
        return self._ext.copy()

    def rod_velocity_m_per_s(self) -> np.ndarray:
        """Return the rod velocities [m/s] (+ extends)."""
        return self._vel.copy()

    def in_contact(self) -> np.ndarray:
        """Return which wheels touch the ground (bool[6])."""
        return self._contact.copy()

    def ground_height_m(self) -> np.ndarray:
        """Return the ground height under each wheel [m]."""
        return self._ground.copy()

    def body_rates_rad_per_s(self) -> Tuple[float, float, float]:
        """Return the true angular velocity in the body frame [rad/s] (yaw rate 0)."""
        sphi, cphi = math.sin(self._phi), math.cos(self._phi)
        return self._phid, cphi * self._thetad, -sphi * self._thetad

    def specific_force_m_per_s2(self) -> Tuple[float, float, float]:
        """Return what an accelerometer at the COG reads [m/s^2] (z = +g at rest)."""
        a = self._zdd + self.params.gravity_m_per_s2
        sphi, cphi = math.sin(self._phi), math.cos(self._phi)
        sth, cth = math.sin(self._theta), math.cos(self._theta)
        return -sth * a, cth * sphi * a, cth * cphi * a

    def energy_j(self) -> float:
        """Return kinetic + gravitational + spring energy [J] (rods held: a Lyapunov check)."""
        p = self.params
        kinetic = 0.5 * (p.mass_kg * self._zd ** 2 + self._ixx * self._phid ** 2
                         + self._iyy * self._thetad ** 2)
        springs = 0.5 * self._k * float(np.sum(np.square(np.maximum(self._comp, 0.0))))
        return kinetic + p.mass_kg * p.gravity_m_per_s2 * self._z + springs

    # -- course and sensors --------------------------------------------------------------
    def course_x_at(self, t_s: float) -> float:
        """Return the COG x at time ``t_s`` [m] (kinematic forward motion)."""
        p = self.params
        return self.course.start_x_m + p.speed_m_per_s * max(0.0, t_s - p.start_delay_s)

    def schedule_start(self, delay_s: float) -> None:
        """Start driving ``delay_s`` [s] from now (replaces the configured start delay)."""
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f'delay_s must be finite and >= 0, got {delay_s!r}')
        self.params = replace(self.params, start_delay_s=self._t + delay_s)

    def course_duration_s(self) -> float:
        """Return the time to the end of the course [s] (inf when the speed is 0)."""
        if self.params.speed_m_per_s <= 0.0:
            return math.inf
        return self.course.duration_s(self.params.speed_m_per_s, self.params.start_delay_s)

    def foot_trajectory(self, t_s: Optional[float] = None) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return the preset rod extensions [m] and rates [m/s] at ``t_s`` (default: now).

        The terrain knowledge of the impedance baseline: the extensions that keep the body
        level at its nominal height (plus the course's planned raise) over the ground
        under each leg's nominal position.
        """
        t_s = self._t if t_s is None else float(t_s)
        p = self.params
        moving = t_s >= p.start_delay_s
        return self.course.foot_trajectory(
            self.course_x_at(t_s), p.speed_m_per_s if moving else 0.0, self._points[:, :2],
            p.working_extension_m, p.stroke_m)

    def imu_sample(self) -> ImuReading:
        """Return an IMU sample of the current state (call it at the IMU rate, 20 Hz)."""
        return self.imu_model.sample(self._t, (self._phi, self._theta, 0.0),
                                     self.body_rates_rad_per_s(),
                                     self.specific_force_m_per_s2())

    def force_sample(self, out: Optional[np.ndarray] = None) -> np.ndarray:
        """Return the six measured leg forces [N] (noise; NaN = silent sensor)."""
        if out is None:
            return self.force_model.sample(self._force, self._sample).copy()
        return self.force_model.sample(self._force, out)


def _index(leg: int) -> int:
    if isinstance(leg, bool) or not isinstance(leg, (int, np.integer)) \
            or not 1 <= leg <= LEG_COUNT:
        raise ValueError(f'leg must be in 1..{LEG_COUNT}, got {leg!r}')
    return int(leg) - 1
