"""
Plausibility checks of the IMU samples the posture planner uses (ROS-free core).

Three rules, each named in the verdict so the node can count it and put it on
``/diagnostics``:

``acceleration_range`` / ``rate_range``
    any axis outside the Xsens MTi-300's measuring range (robot constants: +-20 g,
    +-450 deg/s) or a non-finite value: the sample is rejected.
``spike``
    a sample that jumps from the last accepted one by more than a set amount (acceleration,
    rate or roll/pitch) is held back; if the next sample confirms it (lies within the same
    amounts of it), the change is real and that sample is accepted; otherwise the held
    sample was a single-sample spike and stays rejected.
``gravity_mismatch``
    when the body is quasi-static (| |a| - g | and |omega| small), the gravity direction
    implied by the orientation, g_b = [-sin(pitch), sin(roll) cos(pitch),
    cos(roll) cos(pitch)], is compared with the accelerometer's a/|a|. An angle beyond
    ``gravity_angle_max_rad`` on ``gravity_samples`` consecutive quasi-static samples is a
    fault (the orientation is biased: levelling it would tilt the real body); it clears after
    as many agreeing quasi-static samples. While the fault stands every sample is rejected.

Plain Python (``math`` only); no ROS import.
"""
import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

from bitnaza_msgs_py.robot import (GRAVITY_M_PER_S2, IMU_ACCELERATION_RANGE_M_PER_S2,
                                   IMU_ANGULAR_RATE_RANGE_RAD_PER_S)

RULES = ('acceleration_range', 'rate_range', 'spike', 'gravity_mismatch')


@dataclass(frozen=True)
class ImuCheckConfig:
    """
    Limits of :class:`ImuPlausibility` (SI units).

    :param acceleration_range_m_per_s2: largest |a| per axis (MTi-300: 20 g)
    :param angular_rate_range_rad_per_s: largest |omega| per axis (MTi-300: 450 deg/s)
    :param spike_acceleration_m_per_s2: largest acceleration jump between two samples
    :param spike_rate_rad_per_s: largest rate jump between two samples
    :param spike_angle_rad: largest roll or pitch jump between two samples
    :param quasi_static_accel_m_per_s2: quasi-static when | |a| - g | is below this
    :param quasi_static_rate_rad_per_s: ... and |omega| is below this
    :param gravity_angle_max_rad: largest orientation/accelerometer gravity disagreement
    :param gravity_samples: consecutive quasi-static samples that set (or clear) the fault
    :param gravity_m_per_s2: g
    """

    acceleration_range_m_per_s2: float = IMU_ACCELERATION_RANGE_M_PER_S2
    angular_rate_range_rad_per_s: float = IMU_ANGULAR_RATE_RANGE_RAD_PER_S
    spike_acceleration_m_per_s2: float = 30.0
    spike_rate_rad_per_s: float = 3.0
    spike_angle_rad: float = 0.15
    quasi_static_accel_m_per_s2: float = 0.5
    quasi_static_rate_rad_per_s: float = 0.1
    gravity_angle_max_rad: float = math.radians(5.0)
    gravity_samples: int = 10
    gravity_m_per_s2: float = GRAVITY_M_PER_S2

    def validate(self) -> None:
        """Raise ValueError with a reason when a limit is not finite and positive."""
        for name in ('acceleration_range_m_per_s2', 'angular_rate_range_rad_per_s',
                     'spike_acceleration_m_per_s2', 'spike_rate_rad_per_s',
                     'spike_angle_rad', 'quasi_static_accel_m_per_s2',
                     'quasi_static_rate_rad_per_s', 'gravity_angle_max_rad',
                     'gravity_m_per_s2'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')
        if not (isinstance(self.gravity_samples, int) and self.gravity_samples >= 1):
            raise ValueError(f'gravity_samples must be an integer >= 1, got '
                             f'{self.gravity_samples!r}')


@dataclass(frozen=True)
class ImuVerdict:
    """
    The result of one check.

    :param accepted: whether the planner may use the sample
    :param rule: the rule that rejected it (one of ``RULES``), None when accepted
    :param detail: a human-readable reason ('' when accepted)
    :param gravity_angle_rad: the orientation/accelerometer disagreement of this sample
        (NaN when not quasi-static or without acceleration)
    """

    accepted: bool
    rule: Optional[str] = None
    detail: str = ''
    gravity_angle_rad: float = math.nan


def gravity_direction(roll_rad: float, pitch_rad: float) -> Tuple[float, float, float]:
    """Return the unit 'up' vector in the body frame that roll and pitch imply (REP-145)."""
    return (-math.sin(pitch_rad), math.sin(roll_rad) * math.cos(pitch_rad),
            math.cos(roll_rad) * math.cos(pitch_rad))


def gravity_angle_rad(roll_rad: float, pitch_rad: float,
                      accel_m_per_s2: Sequence[float]) -> float:
    """Return the angle between the orientation's gravity direction and a/|a| (NaN: a = 0)."""
    ax, ay, az = (float(v) for v in accel_m_per_s2)
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    if not (math.isfinite(norm) and norm > 0.0):
        return math.nan
    gx, gy, gz = gravity_direction(roll_rad, pitch_rad)
    cosine = (gx * ax + gy * ay + gz * az) / norm
    return math.acos(max(-1.0, min(1.0, cosine)))


class ImuPlausibility:
    """Checks one IMU stream sample by sample; keeps the state the spike and gravity rules need."""

    def __init__(self, config: ImuCheckConfig = ImuCheckConfig()):
        """
        Create the checker.

        :raises ValueError: invalid limits
        """
        config.validate()
        self._config = config
        self._last: Optional[Tuple[float, ...]] = None
        self._pending: Optional[Tuple[float, ...]] = None
        self._disagree = 0
        self._agree = 0
        self.gravity_fault = False
        self.counts = {rule: 0 for rule in RULES}

    @property
    def config(self) -> ImuCheckConfig:
        """Return the limits in use."""
        return self._config

    def configure(self, config: ImuCheckConfig) -> None:
        """Use new limits; the spike and gravity state are kept."""
        config.validate()
        self._config = config

    def reset(self) -> None:
        """Forget the last sample and the gravity fault (counts are kept)."""
        self._last = self._pending = None
        self._disagree = self._agree = 0
        self.gravity_fault = False

    def _reject(self, rule: str, detail: str, angle: float = math.nan) -> ImuVerdict:
        self.counts[rule] += 1
        return ImuVerdict(False, rule, detail, angle)

    def _jump(self, a: Tuple[float, ...], b: Tuple[float, ...]) -> Optional[str]:
        c = self._config
        limits = ((0, 3, c.spike_acceleration_m_per_s2, 'acceleration', 'm/s^2'),
                  (3, 6, c.spike_rate_rad_per_s, 'rate', 'rad/s'),
                  (6, 8, c.spike_angle_rad, 'roll/pitch', 'rad'))
        for start, end, limit, what, unit in limits:
            jump = max(abs(a[i] - b[i]) for i in range(start, end))
            if jump > limit:
                return f'{what} jumped by {jump:.3g} {unit} (> {limit:g})'
        return None

    def check(self, roll_rad: float, pitch_rad: float, rates_rad_per_s: Sequence[float],
              accel_m_per_s2: Optional[Sequence[float]]) -> ImuVerdict:
        """
        Check one sample; return whether the planner may use it and, if not, why.

        :param roll_rad: roll of the orientation
        :param pitch_rad: pitch of the orientation
        :param rates_rad_per_s: body rates (x, y, z)
        :param accel_m_per_s2: specific force (x, y, z; z = +g at rest), None when the
            message carries none (the acceleration rules are then skipped)
        """
        c = self._config
        rates = tuple(float(v) for v in rates_rad_per_s)
        accel = None if accel_m_per_s2 is None else tuple(float(v) for v in accel_m_per_s2)
        if not all(math.isfinite(v) and abs(v) <= c.angular_rate_range_rad_per_s
                   for v in rates):
            return self._reject('rate_range', f'angular rate {rates} outside the MTi-300 '
                                f'range +-{c.angular_rate_range_rad_per_s:.3f} rad/s')
        if accel is not None and not all(math.isfinite(v)
                                         and abs(v) <= c.acceleration_range_m_per_s2
                                         for v in accel):
            return self._reject('acceleration_range', f'acceleration {accel} outside the '
                                f'MTi-300 range +-{c.acceleration_range_m_per_s2:g} m/s^2')
        if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad)):
            return self._reject('spike', 'non-finite orientation')
        vector = (accel if accel is not None else (0.0, 0.0, c.gravity_m_per_s2)) + rates \
            + (float(roll_rad), float(pitch_rad))
        if self._last is not None:
            jump = self._jump(vector, self._last)
            if jump is not None:
                confirmed = self._pending is not None and self._jump(vector,
                                                                     self._pending) is None
                if not confirmed:
                    self._pending = vector
                    return self._reject('spike', f'single-sample spike: {jump}')
        self._pending = None
        self._last = vector
        angle = math.nan
        if accel is not None:
            norm = math.sqrt(sum(v * v for v in accel))
            quasi_static = (abs(norm - c.gravity_m_per_s2) < c.quasi_static_accel_m_per_s2
                            and max(abs(v) for v in rates) < c.quasi_static_rate_rad_per_s)
            if quasi_static:
                angle = gravity_angle_rad(roll_rad, pitch_rad, accel)
                if angle > c.gravity_angle_max_rad:
                    self._disagree += 1
                    self._agree = 0
                    if self._disagree >= c.gravity_samples:
                        self.gravity_fault = True
                else:
                    self._agree += 1
                    self._disagree = 0
                    if self._agree >= c.gravity_samples:
                        self.gravity_fault = False
        if self.gravity_fault:
            limit_deg = math.degrees(c.gravity_angle_max_rad)
            if math.isfinite(angle) and angle > c.gravity_angle_max_rad:
                detail = (f'orientation disagrees with the accelerometer gravity direction by '
                          f'{math.degrees(angle):.1f} deg (> {limit_deg:.1f} deg) while '
                          'quasi-static')
            else:
                detail = (f'orientation disagreed with the accelerometer gravity direction by '
                          f'more than {limit_deg:.1f} deg; the fault clears after '
                          f'{c.gravity_samples} agreeing quasi-static samples')
            return self._reject('gravity_mismatch', detail, angle)
        return ImuVerdict(True, None, '', angle)
