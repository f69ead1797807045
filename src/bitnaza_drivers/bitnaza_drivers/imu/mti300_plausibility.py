"""
Plausibility of decoded MTi-300 samples, ROS-free.

The 8-bit Xbus checksum lets about one random corruption in 256 through, and a corrupted
packet then carries wrong values. :class:`ImuPlausibility` decides, per MTData2 packet,
whether its values may be published; a rejected packet is not published at all (any field
that is implausible makes every field of that frame suspect). The rules, in order:

1. ``non_finite``: any decoded real is NaN or infinite.
2. ``acceleration_range``, ``rate_range``, ``free_acceleration_range``,
   ``magnetic_field_range``, ``temperature_range``: a value outside the MTi-300's measuring
   range (accelerometer +-20 g, gyroscope +-450 deg/s; free acceleration +-(20 g + g);
   magnetometer +-8 G, i.e. about 16 units of a field normalised to about 0.5 G, bound
   at 40 units; temperature outside the sensor's -40..85 deg C with margin).
3. ``quaternion_norm``: the quaternion's norm is more than ``quaternion_norm_tolerance``
   away from 1 (the device sends unit quaternions); ``rotation_matrix``: the matrix is not
   orthonormal within that tolerance; ``euler_range``: roll or yaw outside +-180 deg or
   pitch outside +-90 deg.
4. ``no_valid_field``: neither a valid orientation, nor rates, nor acceleration (for
   example a GNSS-only packet): there is nothing to publish.
5. ``duplicate``: the packet counter did not advance (the same frame twice).
6. ``spike`` / ``start``: the jump test below.

Jump test: for each channel (acceleration, rate of turn, orientation) the distance of the
sample to each of the last ``history`` accepted samples is taken, and the median of those
distances must stay within the channel's jump limit (a single wrong sample in the history
cannot move a median). Acceleration and rates use the largest per-axis difference and a
fixed limit; orientation uses the rotation angle and a limit that grows with the time
between the samples, ``spike_orientation_rad + 1.5 * max(|w|) * age`` (|w| the larger
rate-of-turn norm of the two samples, the gyro range when neither has one; age capped at
``max_age_s``), so that a fast real rotation at a low output rate is not mistaken for a
spike while the gyro confirms it. A sample that
fails is held back (not published) as the candidate of a step; when the next packet (its
counter 1..3 ahead) agrees with the candidate within the same limits, the step is real:
that packet is published and the history restarts from the two. A real step is therefore
delayed by exactly one sample, and a single wrong sample is never published. The first
sample after a (re)start, or the first with a channel the history does not have yet, is
confirmed the same way (rule ``start``).
"""
from collections import deque
from dataclasses import dataclass
import math
from typing import Deque, Dict, List, Optional, Sequence, Tuple

from bitnaza_drivers.imu.mtdata2 import MtData2
from bitnaza_drivers.imu.xbus_framing import PayloadError
from bitnaza_msgs_py.robot import (IMU_ACCELERATION_RANGE_M_PER_S2,
                                   IMU_ANGULAR_RATE_RANGE_RAD_PER_S)

STANDARD_GRAVITY_M_PER_S2 = 9.80665
FREE_ACCELERATION_RANGE_M_PER_S2 = IMU_ACCELERATION_RANGE_M_PER_S2 + STANDARD_GRAVITY_M_PER_S2
MAGNETIC_FIELD_RANGE = 40.0                  # normalised units (1 = the calibration field)
TEMPERATURE_RANGE_C = (-60.0, 125.0)
EULER_MARGIN_DEG = 1e-3
ORIENTATION_RATE_MARGIN = 1.5                # the rate may vary between two samples

RULES = ('non_finite', 'acceleration_range', 'rate_range', 'free_acceleration_range',
         'magnetic_field_range', 'temperature_range', 'quaternion_norm', 'rotation_matrix',
         'euler_range', 'no_valid_field', 'duplicate', 'spike', 'start')

Vector = Tuple[float, float, float]
Quaternion = Tuple[float, float, float, float]


@dataclass(frozen=True)
class PlausibilityLimits:
    """The limits of :class:`ImuPlausibility` (defaults: the MTi-300 on BITNAZA)."""

    acceleration_range_m_per_s2: float = IMU_ACCELERATION_RANGE_M_PER_S2
    rate_range_rad_per_s: float = IMU_ANGULAR_RATE_RANGE_RAD_PER_S
    quaternion_norm_tolerance: float = 0.01
    spike_acceleration_m_per_s2: float = 15.0
    spike_rate_rad_per_s: float = 1.5
    spike_orientation_rad: float = 0.05
    history: int = 3
    max_age_s: float = 10.0


@dataclass(frozen=True)
class ImuValues:
    """What may be published of one packet; None where a field is absent or not valid."""

    orientation: Optional[Quaternion]
    rate_of_turn_rad_per_s: Optional[Vector]
    acceleration_m_per_s2: Optional[Vector]
    packet_counter: Optional[int] = None
    time_s: float = 0.0
    rate_norm_rad_per_s: Optional[float] = None


@dataclass(frozen=True)
class Verdict:
    """The decision on one packet: accepted, or the rule that rejected it and why."""

    accepted: bool
    rule: Optional[str] = None
    detail: str = ''
    values: Optional[ImuValues] = None


def _max_abs(values: Sequence[float]) -> float:
    return max(abs(v) for v in values)


def _vector_distance(a: Sequence[float], b: Sequence[float]) -> float:
    # Unrolled: this runs several times per sample, at up to 400 Hz.
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]), abs(a[2] - b[2]))


def _angle(a: Sequence[float], b: Sequence[float]) -> float:
    dot = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(min(1.0, dot))


def _median(values: List[float]) -> float:
    values = sorted(values)
    n = len(values)
    mid = n // 2
    return values[mid] if n % 2 else 0.5 * (values[mid - 1] + values[mid])


class ImuPlausibility:
    """
    Decide which MTi-300 packets may be published (see the module docstring for the rules).

    ``counters`` counts each rule's rejections plus ``accepted`` and ``confirmed_steps``;
    ``last_rejection`` names the last rule with its detail.
    """

    def __init__(self, limits: PlausibilityLimits = PlausibilityLimits()):
        self.limits = limits
        self.counters: Dict[str, int] = {rule: 0 for rule in RULES}
        self.counters.update(accepted=0, confirmed_steps=0)
        self.last_rejection = ''
        self._history: Deque[ImuValues] = deque(maxlen=max(1, int(limits.history)))
        self._candidate: Optional[ImuValues] = None
        self._last_counter: Optional[int] = None

    def reset(self) -> None:
        """Forget the history (after a reconnect or a device restart); counters are kept."""
        self._history.clear()
        self._candidate = None
        self._last_counter = None

    # -- the checks ------------------------------------------------------------------------
    def check(self, packet: MtData2, time_s: float) -> Verdict:
        """
        Decide on one decoded packet.

        :param packet: the decoded MTData2 packet
        :param time_s: its host receive time [s], monotonic (not from the payload, which
            may be the corrupted part); frames of one read may share it
        :returns: the verdict; when accepted, ``values`` holds what to publish
        """
        rule, detail, values = self._static_checks(packet, time_s)
        if rule is None:
            assert values is not None
            rule, detail = self._jump_check(values)
        if rule is None:
            self.counters['accepted'] += 1
            return Verdict(True, values=values)
        self.counters[rule] += 1
        self.last_rejection = f'{rule}: {detail}'
        return Verdict(False, rule, detail)

    def _static_checks(self, p: MtData2, time_s: float
                       ) -> Tuple[Optional[str], str, Optional[ImuValues]]:
        lim = self.limits
        reals: List[float] = []
        for field in (p.quaternion, p.euler_deg, p.acceleration_m_per_s2,
                      p.free_acceleration_m_per_s2, p.rate_of_turn_rad_per_s,
                      p.magnetic_field):
            if field is not None:
                reals.extend(field)
        if p.rotation_matrix is not None:
            reals.extend(v for row in p.rotation_matrix for v in row)
        if p.temperature_c is not None:
            reals.append(p.temperature_c)
        if not all(math.isfinite(v) for v in reals):
            return 'non_finite', 'a decoded value is NaN or infinite', None
        for name, field, bound in (
                ('acceleration_range', p.acceleration_m_per_s2,
                 lim.acceleration_range_m_per_s2),
                ('rate_range', p.rate_of_turn_rad_per_s, lim.rate_range_rad_per_s),
                ('free_acceleration_range', p.free_acceleration_m_per_s2,
                 FREE_ACCELERATION_RANGE_M_PER_S2),
                ('magnetic_field_range', p.magnetic_field, MAGNETIC_FIELD_RANGE)):
            if field is not None and _max_abs(field) > bound:
                return name, f'{_max_abs(field):.6g} outside +-{bound:.6g}', None
        if p.temperature_c is not None and not (
                TEMPERATURE_RANGE_C[0] <= p.temperature_c <= TEMPERATURE_RANGE_C[1]):
            return 'temperature_range', f'{p.temperature_c:.6g} deg C', None
        tol = lim.quaternion_norm_tolerance
        if p.quaternion is not None:
            norm = math.sqrt(sum(v * v for v in p.quaternion))
            if abs(norm - 1.0) > tol:
                return 'quaternion_norm', f'norm {norm:.6g} (tolerance {tol:g})', None
        if p.rotation_matrix is not None:
            m = p.rotation_matrix
            worst = max(abs(sum(m[k][i] * m[k][j] for k in range(3)) - (i == j))
                        for i in range(3) for j in range(3))
            det = (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                   - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                   + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
            if worst > tol or det < 0.0:
                return 'rotation_matrix', f'not a rotation (error {worst:.3g}, det ' \
                                          f'{det:.3g})', None
        if p.euler_deg is not None:
            roll, pitch, yaw = p.euler_deg
            edge = EULER_MARGIN_DEG
            if max(abs(roll), abs(yaw)) > 180.0 + edge or abs(pitch) > 90.0 + edge:
                return 'euler_range', f'{p.euler_deg!r} deg', None
        try:
            q = p.orientation_enu()
        except PayloadError as exc:
            return 'quaternion_norm', str(exc), None
        orientation = q if q is not None and p.orientation_valid else None
        if orientation is None and p.rate_of_turn_rad_per_s is None \
                and p.acceleration_m_per_s2 is None:
            return 'no_valid_field', 'no valid orientation, rate or acceleration', None
        counter = p.packet_counter
        if counter is not None:
            if counter == self._last_counter:
                return 'duplicate', f'packet counter {counter} again', None
            self._last_counter = counter
        w = p.rate_of_turn_rad_per_s
        values = ImuValues(orientation, w, p.acceleration_m_per_s2, counter, float(time_s),
                           None if w is None else math.sqrt(w[0] * w[0] + w[1] * w[1]
                                                            + w[2] * w[2]))
        return None, '', values

    # -- the jump test ---------------------------------------------------------------------
    def _distance(self, a: ImuValues, b: ImuValues
                  ) -> List[Tuple[str, Optional[float], float]]:
        """Return (channel, distance or None when b lacks it, limit) for a's channels."""
        lim = self.limits
        out: List[Tuple[str, Optional[float], float]] = []
        if a.acceleration_m_per_s2 is not None:
            out.append(('acceleration', None if b.acceleration_m_per_s2 is None else
                        _vector_distance(a.acceleration_m_per_s2, b.acceleration_m_per_s2),
                        lim.spike_acceleration_m_per_s2))
        if a.rate_of_turn_rad_per_s is not None:
            out.append(('rate', None if b.rate_of_turn_rad_per_s is None else
                        _vector_distance(a.rate_of_turn_rad_per_s, b.rate_of_turn_rad_per_s),
                        lim.spike_rate_rad_per_s))
        if a.orientation is not None:
            age = min(lim.max_age_s, max(0.0, a.time_s - b.time_s))
            rates = [r for r in (a.rate_norm_rad_per_s, b.rate_norm_rad_per_s)
                     if r is not None]
            # A packet without rates is bounded by the history's rate, not the gyro range.
            rate = max(rates) if rates else lim.rate_range_rad_per_s
            limit = lim.spike_orientation_rad + ORIENTATION_RATE_MARGIN * rate * age
            out.append(('orientation', None if b.orientation is None else
                        _angle(a.orientation, b.orientation), limit))
        return out

    def _agrees(self, values: ImuValues, other: ImuValues) -> bool:
        distances = self._distance(values, other)
        return all(d is not None and d <= limit for _, d, limit in distances)

    def _jump_check(self, values: ImuValues) -> Tuple[Optional[str], str]:
        rule: Optional[str] = None
        detail = ''
        if not self._history:
            rule, detail = 'start', 'first sample, waiting for the next one to confirm it'
        else:
            per_channel: Dict[str, Tuple[List[float], float]] = {}
            for old in self._history:
                for channel, d, limit in self._distance(values, old):
                    entry = per_channel.setdefault(channel, ([], limit))
                    if d is not None:
                        entry[0].append(d / limit)
            for channel, (ratios, _) in per_channel.items():
                if not ratios:
                    rule, detail = 'start', f'first {channel} sample, waiting to confirm it'
                    continue
                ratio = _median(ratios)
                if ratio > 1.0:
                    rule, detail = 'spike', (f'{channel} jumps {ratio:.3g} times its limit '
                                             f'from the last {len(self._history)} samples')
                    break
        if rule is None:
            self._history.append(values)
            self._candidate = None
            return None, ''
        candidate = self._candidate
        if candidate is not None and self._consecutive(candidate, values) \
                and self._agrees(values, candidate):
            self._history.clear()
            self._history.extend((candidate, values))
            self._candidate = None
            self.counters['confirmed_steps'] += 1
            return None, ''
        self._candidate = values
        return rule, detail

    @staticmethod
    def _consecutive(first: ImuValues, second: ImuValues) -> bool:
        if first.packet_counter is None or second.packet_counter is None:
            return True
        return 1 <= (second.packet_counter - first.packet_counter) & 0xFFFF <= 3
