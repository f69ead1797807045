"""
Sensor models of the mock robot: the MTi-300 IMU and the six leg force sensors.

Plain Python and numpy; no ROS import; every random draw comes from a seeded
``numpy.random.Generator``, so a run is reproducible.

IMU numbers (Xsens MTi-300 AHRS datasheet values, rounded; the paper samples at 20 Hz):

* roll/pitch: the datasheet's dynamic accuracy is 0.3 deg (static 0.2 deg), a bound on the
  filter's error, which is slow (it follows gyro bias and acceleration disturbances), not
  white. Modelled as a constant bias (0.1 deg rms, drawn once per run) plus a first-order
  Gauss-Markov error (0.1 deg rms, time constant 5 s) plus white noise (0.02 deg rms):
  about 0.14 deg rms in total, inside the 0.2 deg spec;
* yaw: 1 deg heading accuracy (magnetometer-referenced): 0.5 deg bias plus 0.5 deg
  Gauss-Markov (60 s);
* gyroscope: noise density 0.01 deg/s/sqrt(Hz) (datasheet), i.e. 0.01 * sqrt(fs / 2) =
  0.032 deg/s rms per 20 Hz sample; residual bias 0.02 deg/s rms (the datasheet's in-run
  bias stability is 10 deg/h = 0.003 deg/s; the filter's bias estimate is not perfect);
* accelerometer: noise density 60 ug/sqrt(Hz) (datasheet, MTi-100 series), i.e.
  0.0019 m/s^2 rms per 20 Hz sample; residual bias 0.005 m/s^2 rms.

Force sensors: white noise of ``noise_stddev_n`` (5 N rms default, the order of a strain
gauge load cell of a few kN range behind a 250 Hz filter) plus an optional per-sensor bias.
Faults: a *silent* sensor delivers no samples (NaN here; the node publishes NaN effort and
the safety supervisor sees no fresh sample); a *stuck* sensor repeats its last value.
"""
import enum
import math
from dataclasses import dataclass
from typing import Optional, Tuple, Union

import numpy as np

from bitnaza_msgs_py.contract import LEG_COUNT
from bitnaza_msgs_py.robot import GRAVITY_M_PER_S2

DEG = math.pi / 180.0


class SensorFault(str, enum.Enum):
    """The fault of one simulated force sensor (a ``str``: ``'silent'`` still works)."""

    NONE = 'none'
    SILENT = 'silent'    # delivers no samples
    STUCK = 'stuck'      # repeats its last value


@dataclass(frozen=True)
class ImuNoiseParameters:
    """Noise and bias of the IMU model (defaults: MTi-300, see the module docstring)."""

    rate_hz: float = 20.0
    angle_white_stddev_rad: float = 0.02 * DEG
    angle_bias_stddev_rad: float = 0.1 * DEG
    angle_markov_stddev_rad: float = 0.1 * DEG
    angle_markov_time_constant_s: float = 5.0
    yaw_bias_stddev_rad: float = 0.5 * DEG
    yaw_markov_stddev_rad: float = 0.5 * DEG
    yaw_markov_time_constant_s: float = 60.0
    gyro_noise_density_rad_per_s_sqrt_hz: float = 0.01 * DEG
    gyro_bias_stddev_rad_per_s: float = 0.02 * DEG
    accel_noise_density_m_per_s2_sqrt_hz: float = 60e-6 * GRAVITY_M_PER_S2
    accel_bias_stddev_m_per_s2: float = 0.005

    def __post_init__(self) -> None:
        """Reject negative or non-finite values."""
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{name} must be finite and >= 0, got {value!r}')
        if self.rate_hz <= 0.0 or self.angle_markov_time_constant_s <= 0.0 \
                or self.yaw_markov_time_constant_s <= 0.0:
            raise ValueError('rate and Gauss-Markov time constants must be > 0')

    def orientation_stddev_rad(self) -> float:
        """Return the rms error of roll and pitch [rad] (bias, Gauss-Markov and white)."""
        return math.sqrt(self.angle_white_stddev_rad ** 2 + self.angle_bias_stddev_rad ** 2
                         + self.angle_markov_stddev_rad ** 2)

    def gyro_stddev_rad_per_s(self) -> float:
        """Return the gyroscope's white noise per sample [rad/s rms] at ``rate_hz``."""
        return self.gyro_noise_density_rad_per_s_sqrt_hz * math.sqrt(self.rate_hz / 2.0)

    def accel_stddev_m_per_s2(self) -> float:
        """Return the accelerometer's white noise per sample [m/s^2 rms] at ``rate_hz``."""
        return self.accel_noise_density_m_per_s2_sqrt_hz * math.sqrt(self.rate_hz / 2.0)

    @classmethod
    def noiseless(cls, rate_hz: float = 20.0) -> 'ImuNoiseParameters':
        """Return a perfect IMU (truth at ``rate_hz``)."""
        return cls(rate_hz, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0, 60.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ImuReading:
    """One IMU output sample (imu_link = base_link, at the COG)."""

    time_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    angular_velocity_rad_per_s: Tuple[float, float, float]
    linear_acceleration_m_per_s2: Tuple[float, float, float]


class ImuModel:
    """The MTi-300 model: truth plus bias, Gauss-Markov and white noise."""

    def __init__(self, params: Optional[ImuNoiseParameters] = None,
                 rng: Optional[np.random.Generator] = None) -> None:
        """
        Create the model; draws the run's constant biases from ``rng``.

        :param params: noise numbers (MTi-300 defaults)
        :param rng: the random generator (seed 0 if None)
        """
        self.params = params or ImuNoiseParameters()
        self._rng = rng if rng is not None else np.random.default_rng(0)
        p = self.params
        self._angle_bias = self._rng.standard_normal(3) * np.array(
            [p.angle_bias_stddev_rad, p.angle_bias_stddev_rad, p.yaw_bias_stddev_rad])
        self._markov_stddev = np.array([p.angle_markov_stddev_rad, p.angle_markov_stddev_rad,
                                        p.yaw_markov_stddev_rad])
        self._markov_tau = np.array([p.angle_markov_time_constant_s,
                                     p.angle_markov_time_constant_s,
                                     p.yaw_markov_time_constant_s])
        self._markov = self._rng.standard_normal(3) * self._markov_stddev
        self._gyro_bias = self._rng.standard_normal(3) * p.gyro_bias_stddev_rad_per_s
        self._accel_bias = self._rng.standard_normal(3) * p.accel_bias_stddev_m_per_s2
        half_band = math.sqrt(p.rate_hz / 2.0)
        self._gyro_white = p.gyro_noise_density_rad_per_s_sqrt_hz * half_band
        self._accel_white = p.accel_noise_density_m_per_s2_sqrt_hz * half_band
        self._last_time_s: Optional[float] = None

    def sample(self, time_s: float, rpy_rad: Tuple[float, float, float],
               angular_velocity_rad_per_s, specific_force_m_per_s2) -> ImuReading:
        """
        Return the IMU output for the true state at ``time_s``.

        :param time_s: sample time [s] (the Gauss-Markov errors advance by the elapsed time)
        :param rpy_rad: true roll, pitch, yaw [rad]
        :param angular_velocity_rad_per_s: true body rates in imu_link [rad/s]
        :param specific_force_m_per_s2: true specific force in imu_link (z = +g at rest)
        """
        dt = 0.0 if self._last_time_s is None else max(0.0, time_s - self._last_time_s)
        self._last_time_s = time_s
        if dt > 0.0:
            decay = np.exp(-dt / self._markov_tau)
            self._markov = self._markov * decay + self._markov_stddev * np.sqrt(
                1.0 - decay * decay) * self._rng.standard_normal(3)
        white = self._rng.standard_normal(9)
        p = self.params
        angles = np.asarray(rpy_rad, dtype=float) + self._angle_bias + self._markov
        angles[:2] += p.angle_white_stddev_rad * white[:2]
        angles[2] += p.angle_white_stddev_rad * white[2]
        yaw = math.atan2(math.sin(angles[2]), math.cos(angles[2]))
        rates = np.asarray(angular_velocity_rad_per_s, dtype=float) + self._gyro_bias \
            + self._gyro_white * white[3:6]
        accel = np.asarray(specific_force_m_per_s2, dtype=float) + self._accel_bias \
            + self._accel_white * white[6:9]
        return ImuReading(float(time_s), float(angles[0]), float(angles[1]), yaw,
                          (float(rates[0]), float(rates[1]), float(rates[2])),
                          (float(accel[0]), float(accel[1]), float(accel[2])))


class ForceSensorModel:
    """Six leg force sensors: noise, bias, and silent or stuck faults."""

    def __init__(self, noise_stddev_n: float = 5.0, bias_stddev_n: float = 0.0,
                 rng: Optional[np.random.Generator] = None) -> None:
        """
        Create the sensors; draws each sensor's constant bias from ``rng``.

        :param noise_stddev_n: white noise per sample [N rms]
        :param bias_stddev_n: spread of the constant per-sensor bias [N rms]
        :param rng: the random generator (seed 0 if None)
        """
        if not (math.isfinite(noise_stddev_n) and noise_stddev_n >= 0.0
                and math.isfinite(bias_stddev_n) and bias_stddev_n >= 0.0):
            raise ValueError('force noise and bias must be finite and >= 0')
        self.noise_stddev_n = float(noise_stddev_n)
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._bias = self._rng.standard_normal(LEG_COUNT) * bias_stddev_n
        self._noise = np.zeros(LEG_COUNT)
        self._last = np.full(LEG_COUNT, np.nan)
        self.silent = np.zeros(LEG_COUNT, dtype=bool)
        self.stuck = np.zeros(LEG_COUNT, dtype=bool)

    def set_fault(self, leg: int, mode: Union[SensorFault, str]) -> None:
        """
        Set the fault of ``leg`` (1..6): ``none``, ``silent`` or ``stuck``.

        :raises ValueError: unknown leg or mode
        """
        if isinstance(leg, bool) or not isinstance(leg, (int, np.integer)) \
                or not 1 <= leg <= LEG_COUNT:
            raise ValueError(f'leg must be in 1..{LEG_COUNT}, got {leg!r}')
        try:
            fault = SensorFault(mode)
        except ValueError:
            raise ValueError(f'force sensor fault must be none, silent or stuck, '
                             f'got {mode!r}') from None
        self.silent[leg - 1] = fault is SensorFault.SILENT
        self.stuck[leg - 1] = fault is SensorFault.STUCK

    def clear_faults(self) -> None:
        """Clear every sensor fault."""
        self.silent[:] = False
        self.stuck[:] = False

    def sample(self, true_forces_n: np.ndarray, out: Optional[np.ndarray] = None
               ) -> np.ndarray:
        """
        Return the six measured forces [N]; NaN for a silent sensor, the last for stuck.

        :param true_forces_n: the true leg forces [N]
        :param out: optional array of 6 to write into (no allocation)
        """
        if out is None:
            out = np.empty(LEG_COUNT)
        self._rng.standard_normal(out=self._noise)
        np.multiply(self._noise, self.noise_stddev_n, out=out)
        out += true_forces_n
        out += self._bias
        if self.stuck.any():
            # A stuck sensor that never produced a value repeats the first one it makes.
            keep = self.stuck & np.isfinite(self._last)
            out[keep] = self._last[keep]
        self._last[:] = out
        if self.silent.any():
            out[self.silent] = np.nan
        return out

    def valid(self) -> np.ndarray:
        """Return which sensors deliver samples (not silent)."""
        return ~self.silent


class RateGate:
    """Says when a periodic sample is due on a stepped clock (e.g. 20 Hz IMU at 250 Hz)."""

    def __init__(self, rate_hz: float, start_s: float = 0.0) -> None:
        """Create a gate firing at ``start_s`` and every ``1 / rate_hz`` after."""
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f'rate_hz must be finite and > 0, got {rate_hz!r}')
        self.period_s = 1.0 / rate_hz
        self._count = 0
        self._start_s = float(start_s)

    def due(self, now_s: float) -> bool:
        """Return True (once) when the next sample time is reached at ``now_s``."""
        if now_s + 1e-9 >= self._start_s + self._count * self.period_s:
            self._count = int(math.floor((now_s + 1e-9 - self._start_s) / self.period_s)) + 1
            return True
        return False
