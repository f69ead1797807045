"""
The leg-safety supervisor shared by the CAN driver and the mock hardware node.

Plain Python, no ROS import. Every control cycle the owner feeds the latest inputs
(enable/stop/recover requests, velocity commands, force-sample validity, drive faults, lost
heartbeats, rod positions) and calls :meth:`LegSafetySupervisor.evaluate`, which returns the
velocity each cylinder may get this cycle and whether everything must stop.

Rules:

* the cylinders only move after ``set_enabled(True)`` and while every force sensor is fresh
  (a valid sample within ``force_timeout_s``) and valid;
* force plausibility (when the owner passes the value, ``force_sample(..., force_n=F)``): a
  value outside ``[force_min_n, force_max_n]`` (the sensor's rated range) is invalid
  (rule ``force out of rated range``); a value that has not moved beyond
  ``force_stuck_noise_n`` for ``force_stuck_time_s`` is invalid (rule ``force stuck``); both
  name themselves in the stop reason, e.g. ``leg_3: force invalid (force stuck ...)``;
* a command older than ``command_timeout_s`` (once one was received), a stale or invalid
  force, a drive fault or a lost heartbeat *trips* the supervisor: all legs get target
  velocity 0 at once, then ``quick_stop`` after ``quick_stop_delay_s`` (at least one cycle of
  zero target first), until enabled again;
* drive faults and lost heartbeats are latched until :meth:`recover`; recover leaves the legs
  disabled; enabling is refused while a fault is latched or a force sensor is not fresh;
* :meth:`quick_stop` stops everything (quick stop at once) until enabled again;
* soft stroke limits: a leg at or past a limit gets 0 for a velocity that would drive it
  further; a leg whose rod position is unknown gets 0;
* every velocity is clamped to ``[-max_velocity_m_per_s, max_velocity_m_per_s]``;
* a leg that never received a command (since the last enable) gets 0.

Legs are numbered 1..6 as in :mod:`bitnaza_msgs_py.contract`; times are seconds on one
monotonic clock chosen by the owner.
"""
import enum
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from bitnaza_msgs_py.contract import LEG_COUNT, LEG_NUMBERS as LEGS
from bitnaza_msgs_py.robot import (CYLINDER_TOP_SPEED_M_PER_S, FORCE_SENSOR_RANGE_N,
                                   STROKE_M)

# The soft stroke limits sit this far inside the cylinders' stroke: a rod stopped at a soft
# limit (one cycle of travel at top speed, 1.2 mm at 250 Hz) never reaches the end stop.
STROKE_MARGIN_M = 0.002
#: The reason a force reader gives for a sensor with no frame within its timeout.
SILENT = 'silent'


class SafetyInputError(ValueError):
    """An input to the supervisor is malformed (unknown leg, non-finite value)."""


class SupervisorState(enum.Enum):
    """Whether the cylinders may move."""

    DISABLED = 'disabled'    # not enabled (at start, after disable or recover)
    ENABLED = 'enabled'      # enabled and not tripped: commands pass (limited)
    STOPPING = 'stopping'    # a trip or quick stop is latched until enabled or recovered


@dataclass(frozen=True)
class SafetyConfig:
    """
    Limits of the supervisor.

    The defaults are the robot's; the stop-rule parameters of
    :mod:`bitnaza_drivers.legs.operator_interface` take theirs from here.

    :param command_timeout_s: a received command older than this trips the supervisor
    :param force_timeout_s: a force sensor without a valid sample for this long is stale
    :param stroke_min_m: soft lower stroke limit (rod extension) [m]
    :param stroke_max_m: soft upper stroke limit [m]
    :param max_velocity_m_per_s: velocity clamp [m/s]
    :param quick_stop_delay_s: time between the zero-velocity stop and the quick stop
    :param force_min_n: lowest plausible force (the sensor's rated range) [N]
    :param force_max_n: highest plausible force [N]
    :param force_stuck_noise_n: a force must move by more than this ...
    :param force_stuck_time_s: ... within this time, or the sensor is stuck
    """

    command_timeout_s: float = 0.1
    force_timeout_s: float = 0.05
    stroke_min_m: float = STROKE_M[0] + STROKE_MARGIN_M
    stroke_max_m: float = STROKE_M[1] - STROKE_MARGIN_M
    max_velocity_m_per_s: float = CYLINDER_TOP_SPEED_M_PER_S
    quick_stop_delay_s: float = 0.02
    force_min_n: float = FORCE_SENSOR_RANGE_N[0]
    force_max_n: float = FORCE_SENSOR_RANGE_N[1]
    force_stuck_noise_n: float = 0.005
    force_stuck_time_s: float = 0.5

    def __post_init__(self) -> None:
        """Reject inconsistent limits."""
        for name in ('command_timeout_s', 'force_timeout_s', 'max_velocity_m_per_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise SafetyInputError(f'{name} must be finite and > 0, got {value!r}')
        if not (math.isfinite(self.quick_stop_delay_s) and self.quick_stop_delay_s >= 0.0):
            raise SafetyInputError(f'quick_stop_delay_s must be >= 0, '
                                   f'got {self.quick_stop_delay_s!r}')
        if not (math.isfinite(self.stroke_min_m) and math.isfinite(self.stroke_max_m)
                and self.stroke_min_m < self.stroke_max_m):
            raise SafetyInputError(f'stroke limits must be finite with min < max, got '
                                   f'{self.stroke_min_m!r}, {self.stroke_max_m!r}')
        if not (math.isfinite(self.force_min_n) and math.isfinite(self.force_max_n)
                and self.force_min_n < self.force_max_n):
            raise SafetyInputError(f'force range must be finite with min < max, got '
                                   f'{self.force_min_n!r}, {self.force_max_n!r}')
        if not (math.isfinite(self.force_stuck_noise_n) and self.force_stuck_noise_n >= 0.0
                and math.isfinite(self.force_stuck_time_s) and self.force_stuck_time_s > 0.0):
            raise SafetyInputError(f'force_stuck_noise_n must be >= 0 and force_stuck_time_s '
                                   f'> 0, got {self.force_stuck_noise_n!r}, '
                                   f'{self.force_stuck_time_s!r}')


@dataclass(frozen=True)
class SafetyDecision:
    """
    What the cylinders may do this cycle.

    :param velocities_m_per_s: target rod velocity of leg_1..leg_6 [m/s]
    :param stop_all: True when no leg may move (all velocities are 0)
    :param quick_stop: True when the drives must be put in quick stop now
    :param reasons: why motion is stopped or limited (empty when all is well)
    :param enabled: True while the supervisor is enabled and not tripped
    """

    velocities_m_per_s: Tuple[float, ...]
    stop_all: bool
    quick_stop: bool
    reasons: List[str] = field(default_factory=list)
    enabled: bool = False


_ZERO = (0.0,) * LEG_COUNT


def _check_leg(leg: int) -> int:
    if isinstance(leg, bool) or not isinstance(leg, int) or leg not in LEGS:
        raise SafetyInputError(f'leg must be an int in 1..{LEG_COUNT}, got {leg!r}')
    return leg


def _check_finite(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError) as exc:
        raise SafetyInputError(f'{name} must be a number, got {value!r}') from exc
    if not math.isfinite(value):
        raise SafetyInputError(f'{name} must be finite, got {value!r}')
    return value


class LegSafetySupervisor:
    """Decides every cycle whether and how fast the six cylinders may move."""

    def __init__(self, config: Optional[SafetyConfig] = None) -> None:
        """
        Create a disabled supervisor.

        :param config: the limits (defaults of :class:`SafetyConfig` if None)
        """
        self.config = config or SafetyConfig()
        self._enabled = False
        self._stop_reasons: List[str] = []      # latched trip / quick stop
        self._stop_time_s: Optional[float] = None
        self._stop_cycles = 0
        self._quick_stop_now = False
        self._faults: Dict[int, List[str]] = {leg: [] for leg in LEGS}
        self._commands: Dict[int, Tuple[float, float]] = {}     # leg -> (velocity, time)
        self._force_valid: Dict[int, bool] = {leg: False for leg in LEGS}
        self._force_time_s: Dict[int, Optional[float]] = {leg: None for leg in LEGS}
        self._force_rule: Dict[int, str] = {leg: '' for leg in LEGS}
        # leg -> (value, time) of the last sample that moved beyond the noise floor
        self._force_moved: Dict[int, Optional[Tuple[float, float]]] = {
            leg: None for leg in LEGS}
        self._rod_m: Dict[int, Optional[float]] = {leg: None for leg in LEGS}

    # -- inputs --------------------------------------------------------------------------
    def set_enabled(self, enabled: bool, now_s: float) -> Tuple[bool, str]:
        """
        Enable or disable motion.

        Enabling clears a latched trip or quick stop, and forgets stale commands; it is
        refused while a drive fault or lost heartbeat is latched or a force sensor is not
        fresh and valid.

        :returns: (accepted, message) for the service answer
        """
        now_s = _check_finite('now_s', now_s)
        if not enabled:
            self._enabled = False
            return True, 'disabled'
        problems = self._fault_reasons() + self._force_problems(now_s)
        if problems:
            return False, 'enable refused: ' + '; '.join(problems)
        for leg, (_, t) in list(self._commands.items()):
            if now_s - t > self.config.command_timeout_s:
                del self._commands[leg]
        self._enabled = True
        self._clear_stop()
        return True, 'enabled'

    def quick_stop(self, now_s: float) -> None:
        """Quick-stop every cylinder now; motion resumes only after enabling again."""
        now_s = _check_finite('now_s', now_s)
        self._enabled = False
        self._latch_stop(['quick stop requested'], now_s, immediate=True)

    def recover(self, now_s: float) -> None:
        """Reset latched faults and stops; the legs stay disabled until enabled."""
        _check_finite('now_s', now_s)
        for leg in LEGS:
            self._faults[leg] = []
        self._enabled = False
        self._clear_stop()

    def command(self, leg: int, velocity_m_per_s: float, now_s: float) -> None:
        """
        Store the latest velocity command of ``leg``, received at ``now_s``.

        :raises SafetyInputError: unknown leg or non-finite value
        """
        leg = _check_leg(leg)
        velocity = _check_finite('velocity_m_per_s', velocity_m_per_s)
        self._commands[leg] = (velocity, _check_finite('now_s', now_s))

    def force_sample(self, leg: int, valid: bool, now_s: float,
                     force_n: Optional[float] = None, reason: str = '') -> None:
        """
        Record a force sample of ``leg`` (valid or not) taken at ``now_s``.

        :param force_n: the value [N]; when given, the range and stuck rules apply to it
        :param reason: why the reader judged an invalid sample invalid (named in the stop
            reason); ``SILENT`` means no frame within the reader's timeout, which is
            reported as stale data, like the supervisor's own ``force_timeout_s`` rule
        """
        leg = _check_leg(leg)
        now_s = _check_finite('now_s', now_s)
        rule = ''
        if valid and force_n is not None:
            rule = self._force_rule_of(leg, force_n, now_s)
        elif not valid:
            rule = str(reason)
        self._force_rule[leg] = rule
        valid = bool(valid) and not rule
        self._force_valid[leg] = valid
        if valid:
            self._force_time_s[leg] = now_s

    def _force_rule_of(self, leg: int, force_n: float, now_s: float) -> str:
        try:
            force = float(force_n)
        except (TypeError, ValueError):
            return f'force not a number ({force_n!r})'
        cfg = self.config
        if not math.isfinite(force):
            return f'non-finite force ({force!r})'
        if not cfg.force_min_n <= force <= cfg.force_max_n:
            self._force_moved[leg] = None
            return (f'force out of rated range: {force:.6g} N outside '
                    f'[{cfg.force_min_n:g}, {cfg.force_max_n:g}] N')
        moved = self._force_moved[leg]
        if moved is None or abs(force - moved[0]) > cfg.force_stuck_noise_n \
                or now_s < moved[1]:
            self._force_moved[leg] = (force, now_s)
            return ''
        if now_s - moved[1] > cfg.force_stuck_time_s:
            return (f'force stuck: {force:.6g} N, not moved by more than '
                    f'{cfg.force_stuck_noise_n:g} N for {now_s - moved[1]:.3f} s')
        return ''

    def drive_fault(self, leg: int, reason: str) -> None:
        """Latch a fault of ``leg``'s drive (until :meth:`recover`)."""
        leg = _check_leg(leg)
        text = f'{_name(leg)}: drive fault ({reason})'
        if text not in self._faults[leg]:
            self._faults[leg].append(text)

    def heartbeat_lost(self, leg: int) -> None:
        """Latch the loss of ``leg``'s drive heartbeat (until :meth:`recover`)."""
        leg = _check_leg(leg)
        text = f'{_name(leg)}: heartbeat lost'
        if text not in self._faults[leg]:
            self._faults[leg].append(text)

    def rod_position(self, leg: int, extension_m: float) -> None:
        """Record the measured rod extension of ``leg`` [m]."""
        leg = _check_leg(leg)
        self._rod_m[leg] = _check_finite('extension_m', extension_m)

    # -- state ---------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        """Return True while enabled and not tripped."""
        return self._enabled and not self._stop_reasons

    @property
    def state(self) -> SupervisorState:
        """Return whether the cylinders may move (a latched stop wins over disabled)."""
        if self._stop_reasons:
            return SupervisorState.STOPPING
        return SupervisorState.ENABLED if self._enabled else SupervisorState.DISABLED

    @property
    def stopping(self) -> bool:
        """Return True while a trip or quick stop is latched (until enabled or recovered)."""
        return bool(self._stop_reasons)

    def faults(self) -> List[str]:
        """Return the latched drive faults and lost heartbeats."""
        return self._fault_reasons()

    # -- output --------------------------------------------------------------------------
    def evaluate(self, now_s: float) -> SafetyDecision:
        """Return what the cylinders may do at ``now_s``."""
        now_s = _check_finite('now_s', now_s)
        if self._enabled and not self._stop_reasons:
            trips = self._fault_reasons() + self._force_problems(now_s) \
                + self._command_problems(now_s)
            if trips:
                self._enabled = False
                self._latch_stop(trips, now_s, immediate=False)
        if self._stop_reasons:
            stop_time_s = self._stop_time_s    # set with the first stop reason
            quick = self._quick_stop_now or (
                self._stop_cycles >= 1 and stop_time_s is not None
                and now_s - stop_time_s >= self.config.quick_stop_delay_s)
            self._quick_stop_now = self._quick_stop_now or quick
            self._stop_cycles += 1
            latched = list(self._stop_reasons)
            latched += [r for r in self._fault_reasons() if r not in latched]
            return SafetyDecision(_ZERO, True, quick, latched)
        if not self._enabled:
            return SafetyDecision(_ZERO, True, False, ['not enabled'] + self._fault_reasons())
        velocities, reasons = self._limited_velocities(now_s)
        return SafetyDecision(velocities, False, False, reasons, enabled=True)

    def preview(self, now_s: float) -> Optional[Tuple[float, ...]]:
        """
        Return the velocities :meth:`evaluate` would return at ``now_s``, changing nothing.

        None when evaluate would stop the legs: not enabled, a stop latched, or a rule that
        would trip now (a fault, a stale or invalid force, a stale command). Nothing is
        latched or counted: the next :meth:`evaluate` judges every rule as if this call had
        not been made. The CAN master writes a command's RPDO ahead of the tick with it.
        """
        now_s = _check_finite('now_s', now_s)
        if not self._enabled or self._stop_reasons or self._fault_reasons() \
                or self._force_problems(now_s) or self._command_problems(now_s):
            return None
        return self._limited_velocities(now_s)[0]

    def _limited_velocities(self, now_s: float) -> Tuple[Tuple[float, ...], List[str]]:
        """Return the commands under the velocity clamp and the soft stroke limits."""
        velocities = []
        reasons: List[str] = []
        limit = self.config.max_velocity_m_per_s
        for leg in LEGS:
            velocity = self._commands.get(leg, (0.0, now_s))[0]
            if abs(velocity) > limit:
                reasons.append(f'{_name(leg)}: velocity {velocity:.4f} m/s clamped')
                velocity = math.copysign(limit, velocity)
            rod = self._rod_m[leg]
            if rod is None:
                if velocity != 0.0:
                    reasons.append(f'{_name(leg)}: rod position unknown')
                velocity = 0.0
            elif velocity > 0.0 and rod >= self.config.stroke_max_m:
                reasons.append(f'{_name(leg)}: at upper soft stroke limit')
                velocity = 0.0
            elif velocity < 0.0 and rod <= self.config.stroke_min_m:
                reasons.append(f'{_name(leg)}: at lower soft stroke limit')
                velocity = 0.0
            velocities.append(velocity)
        return tuple(velocities), reasons

    # -- internals -----------------------------------------------------------------------
    def _fault_reasons(self) -> List[str]:
        return [text for leg in LEGS for text in self._faults[leg]]

    def _force_problems(self, now_s: float) -> List[str]:
        problems = []
        for leg in LEGS:
            t = self._force_time_s[leg]
            if not self._force_valid[leg]:
                rule = self._force_rule[leg]
                if rule == SILENT:
                    problems.append(f'{_name(leg)}: force stale (sensor silent)')
                elif rule:
                    problems.append(f'{_name(leg)}: force invalid ({rule})')
                else:
                    problems.append(f'{_name(leg)}: force invalid'
                                    if t is not None else f'{_name(leg)}: no force sample')
            elif t is None or now_s - t > self.config.force_timeout_s:
                problems.append(f'{_name(leg)}: force stale')
        return problems

    def _command_problems(self, now_s: float) -> List[str]:
        return [f'{_name(leg)}: command stale ({now_s - t:.3f} s old)'
                for leg, (_, t) in sorted(self._commands.items())
                if now_s - t > self.config.command_timeout_s]

    def _latch_stop(self, reasons: List[str], now_s: float, immediate: bool) -> None:
        if not self._stop_reasons:
            self._stop_time_s = now_s
            self._stop_cycles = 0
        for reason in reasons:
            if reason not in self._stop_reasons:
                self._stop_reasons.append(reason)
        self._quick_stop_now = self._quick_stop_now or immediate

    def _clear_stop(self) -> None:
        self._stop_reasons = []
        self._stop_time_s = None
        self._stop_cycles = 0
        self._quick_stop_now = False


def _name(leg: int) -> str:
    return f'leg_{leg}'
