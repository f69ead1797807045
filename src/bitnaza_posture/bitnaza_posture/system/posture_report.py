"""
The posture report, one for both paths: angle ranges, force errors, events, stops.

Roll and pitch ranges, force errors, events, violations and stops.

:func:`posture_report` builds the report from its figures; the fast path
(``closed_loop.PostureRun.summary``, from whole time series) and bringup
(:class:`PostureMonitor`, streaming from the graph's topics) both call it, and
:func:`format_report` prints either. The paper's tables give one angle per run: the larger
of the roll and pitch ranges (``angle``). ROS-free.
"""
import math
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from bitnaza_msgs_py import contract


def posture_report(roll_min_deg: float, roll_max_deg: float, pitch_min_deg: float,
                   pitch_max_deg: float, force_error_min_n: Sequence[Optional[float]],
                   force_error_max_n: Sequence[Optional[float]], events: Sequence[int],
                   violations: Sequence[int],
                   watchdog_stops: Optional[Dict[str, str]] = None,
                   hardware_stops: Optional[Dict[str, str]] = None) -> Dict[str, object]:
    """
    Return the posture report of one run.

    :param roll_min_deg: .. ``pitch_max_deg``: the angle extremes [deg] (NaN: no samples,
        then the angle figures are left out)
    :param force_error_min_n: per leg, the smallest force error e = F* - y [N] (None: none)
    :param force_error_max_n: per leg, the largest force error [N]
    :param events: per leg, the event count
    :param violations: per leg, the funnel violations
    :param watchdog_stops: controllers' stops, first message of each (empty: none)
    :param hardware_stops: drivers' or the mock's ERRORs, first message of each
    """
    out: Dict[str, object] = {}
    if not math.isnan(roll_min_deg):
        roll_range, pitch_range = roll_max_deg - roll_min_deg, pitch_max_deg - pitch_min_deg
        out.update(roll_min_deg=roll_min_deg, roll_max_deg=roll_max_deg,
                   roll_range_deg=roll_range, pitch_min_deg=pitch_min_deg,
                   pitch_max_deg=pitch_max_deg, pitch_range_deg=pitch_range)
        # One angle figure per run as in the paper's tables: the larger of roll and pitch.
        which = 'roll' if roll_range >= pitch_range else 'pitch'
        out.update(angle=which, angle_min_deg=out[f'{which}_min_deg'],
                   angle_max_deg=out[f'{which}_max_deg'],
                   angle_range_deg=out[f'{which}_range_deg'])
    out.update(force_error_min_n=[None if v is None else float(v) for v in force_error_min_n],
               force_error_max_n=[None if v is None else float(v) for v in force_error_max_n],
               events=[int(v) for v in events], violations=[int(v) for v in violations],
               watchdog_stops=dict(watchdog_stops or {}),
               hardware_stops=dict(hardware_stops or {}))
    return out


class RunningStats:
    """Streaming statistics of one signal: count, min, max, mean and variance (Welford)."""

    __slots__ = ('count', 'min', 'max', 'mean', '_m2')

    def __init__(self) -> None:
        self.count = 0
        self.min = math.inf
        self.max = -math.inf
        self.mean = 0.0
        self._m2 = 0.0

    def add(self, value: float) -> None:
        """Add one finite sample."""
        self.count += 1
        if value < self.min:
            self.min = value
        if value > self.max:
            self.max = value
        delta = value - self.mean
        self.mean += delta / self.count
        self._m2 += delta * (value - self.mean)

    @property
    def range(self) -> float:
        """Return max - min (nan without samples)."""
        return self.max - self.min if self.count else math.nan

    @property
    def std(self) -> float:
        """Return the population standard deviation (nan without samples)."""
        return math.sqrt(self._m2 / self.count) if self.count else math.nan


class DecimatedRecord:
    """
    A bounded record of a whole run for figures: at most ``capacity`` rows, evenly decimated.

    Rows are kept every ``stride``-th sample; when the record fills up every second row is
    dropped and the stride doubles, so the record always spans the run from its start with
    between ``capacity / 2`` and ``capacity`` rows. A column named in ``sticky`` keeps the
    maximum of the samples a kept row stands for (an event between two kept rows is not lost).
    Memory is allocated once (numpy), nothing grows with the run's length.
    """

    def __init__(self, columns: int, capacity: int = 4096, sticky: Optional[int] = None):
        if capacity < 2 or capacity % 2:
            raise ValueError(f'capacity must be even and >= 2, got {capacity}')
        self._rows = np.zeros((capacity, columns))
        self._capacity = capacity
        self._sticky = sticky
        self._length = 0
        self._stride = 1
        self._seen = 0
        self._pending = 0.0

    def __len__(self) -> int:
        """Return the number of rows kept."""
        return self._length

    @property
    def stride(self) -> int:
        """Return how many samples one kept row stands for."""
        return self._stride

    def append(self, *row: float) -> None:
        """Offer one sample; it is kept when it falls on the stride."""
        sticky = self._sticky
        if sticky is not None:
            self._pending = max(self._pending, row[sticky])
        self._seen += 1
        if (self._seen - 1) % self._stride:
            return
        if self._length == self._capacity:
            rows = self._rows
            if sticky is not None:
                np.maximum(rows[0::2, sticky], rows[1::2, sticky], out=rows[0::2, sticky])
            half = self._capacity // 2
            rows[:half] = rows[0::2]
            self._length = half
            self._stride *= 2
            # The sample seen now lies on the old stride; keep it only on the new one.
            if (self._seen - 1) % self._stride:
                return
        self._rows[self._length] = row
        if sticky is not None:
            self._rows[self._length, sticky] = self._pending
            self._pending = 0.0
        self._length += 1

    def array(self) -> np.ndarray:
        """Return the kept rows (a copy), one row per kept sample."""
        return self._rows[:self._length].copy()


class PostureMonitor:
    """
    Collects the posture report from the graph's topics (ROS-free bookkeeping).

    Every buffer is bounded, so bringup can run for hours: the report's figures are streaming
    statistics (min, max, mean and variance of roll and pitch; force-error min and max; counts)
    and the figures' samples a :class:`DecimatedRecord` per stream.
    """

    def __init__(self, skip_s: Sequence[float] = (0.0, 1.0), record_rows: int = 4096) -> None:
        """
        Create an empty monitor.

        :param skip_s: the windows the angle statistics are kept for, each starting this
            long after the first IMU sample [s]; :meth:`summary` accepts these
        :param record_rows: rows of each bounded record for figures
        """
        self.imu_t0_s: Optional[float] = None
        self.last_roll_rad: Optional[float] = None
        self.last_pitch_rad: Optional[float] = None
        self._angle_stats: Dict[float, Tuple[RunningStats, RunningStats]] = {
            float(s): (RunningStats(), RunningStats()) for s in skip_s}
        self.error_min_n = [math.inf] * contract.LEG_COUNT
        self.error_max_n = [-math.inf] * contract.LEG_COUNT
        self.events = [0] * contract.LEG_COUNT
        self.violations = [0] * contract.LEG_COUNT
        self.funnel_ticks = [0] * contract.LEG_COUNT
        # (time_s, roll_rad, pitch_rad) and per leg (time_s, error_n, funnel_n, event)
        self.imu_record = DecimatedRecord(3, record_rows)
        self.funnel_records = [DecimatedRecord(4, record_rows, sticky=3)
                               for _ in contract.LEG_NUMBERS]
        self.watchdog_stops: Dict[str, str] = {}
        self.hardware_stops: Dict[str, str] = {}     # drivers' or mock's ERROR, first one
        self.hardware_overruns = 0
        self.force_samples = 0
        self.nonzero_commands_after_stop = 0
        self.commands = 0
        self.first_force_wall_s: Optional[float] = None

    def add_imu(self, t_s: float, roll_rad: float, pitch_rad: float) -> None:
        """Record one IMU sample."""
        if self.imu_t0_s is None:
            self.imu_t0_s = t_s
        self.last_roll_rad, self.last_pitch_rad = roll_rad, pitch_rad
        roll_deg, pitch_deg = math.degrees(roll_rad), math.degrees(pitch_rad)
        for skip, (roll, pitch) in self._angle_stats.items():
            if t_s >= self.imu_t0_s + skip:
                roll.add(roll_deg)
                pitch.add(pitch_deg)
        self.imu_record.append(t_s, roll_rad, pitch_rad)

    def add_funnel_state(self, leg: int, record: Dict[str, float], count_errors: bool) -> None:
        """Record one funnel-state message of ``leg``."""
        i = leg - 1
        self.funnel_ticks[i] += 1
        self.events[i] = max(self.events[i], int(record['event_count']))
        if record['violation'] > 0.5:
            self.violations[i] += 1
        e = record['error_n']
        self.funnel_records[i].append(record['time_s'], e, record['funnel_n'],
                                      1.0 if record['event'] > 0.5 else 0.0)
        if count_errors and math.isfinite(e):
            self.error_min_n[i] = min(self.error_min_n[i], e)
            self.error_max_n[i] = max(self.error_max_n[i], e)

    def worst_error_n(self) -> Optional[float]:
        """Return the largest |force error| counted so far [N] (None before any)."""
        return max((max(abs(lo), abs(hi)) for lo, hi in zip(self.error_min_n, self.error_max_n)
                    if math.isfinite(lo)), default=None)

    def summary(self, skip_s: float = 0.0) -> Dict[str, object]:
        """Return the posture report; angles from IMU samples later than ``skip_s``."""
        try:
            roll, pitch = self._angle_stats[float(skip_s)]
        except KeyError:
            raise ValueError(f'skip_s {skip_s} is not one of the kept windows '
                             f'{sorted(self._angle_stats)}') from None
        nan = math.nan
        out: Dict[str, object] = {'imu_samples': roll.count,
                                  'force_samples': self.force_samples}
        out.update(posture_report(
            roll.min if roll.count else nan, roll.max if roll.count else nan,
            pitch.min if roll.count else nan, pitch.max if roll.count else nan,
            [None if math.isinf(v) else v for v in self.error_min_n],
            [None if math.isinf(v) else v for v in self.error_max_n],
            self.events, self.violations, self.watchdog_stops, self.hardware_stops))
        if roll.count:
            out.update(roll_mean_deg=roll.mean, roll_std_deg=roll.std,
                       pitch_mean_deg=pitch.mean, pitch_std_deg=pitch.std)
        out.update(funnel_ticks=list(self.funnel_ticks),
                   hardware_overruns=self.hardware_overruns)
        return out


def format_report(summary: Mapping[str, Any], title: str) -> str:
    """Return the posture report as text."""
    lines = [f'== {title}']
    if 'roll_range_deg' in summary:
        lines.append(f"roll  {summary['roll_min_deg']:+.3f} .. {summary['roll_max_deg']:+.3f} "
                     f"deg  (range {summary['roll_range_deg']:.3f} deg)")
        lines.append(f"pitch {summary['pitch_min_deg']:+.3f} .. "
                     f"{summary['pitch_max_deg']:+.3f} deg  "
                     f"(range {summary['pitch_range_deg']:.3f} deg)")
    else:
        lines.append('no IMU samples received')
    lines.append('leg  E-force min .. max [N]   range [N]  events  violations')
    for i in range(contract.LEG_COUNT):
        lo, hi = summary['force_error_min_n'][i], summary['force_error_max_n'][i]
        if lo is None:
            lines.append(f'  {i + 1}  (no funnel state)')
            continue
        lines.append(f'  {i + 1}  {lo:+8.1f} .. {hi:+8.1f}   {hi - lo:8.1f}  '
                     f"{summary['events'][i]:6d}  {summary['violations'][i]:10d}")
    stops = summary.get('watchdog_stops') or {}
    lines.append('watchdog stops: ' + (', '.join(f'{k}: {v}' for k, v in stops.items())
                                       if stops else 'none'))
    hardware = summary.get('hardware_stops') or {}
    lines.append('hardware stops: ' + (', '.join(f'{k}: {v}' for k, v in hardware.items())
                                       if hardware else 'none'))
    return '\n'.join(lines)
