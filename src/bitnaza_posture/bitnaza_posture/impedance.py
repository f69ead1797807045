"""
Impedance-control baseline core (the paper's Section IV comparison, erratum 12; no ROS).

Per leg, u(s) = dF(s) / (m s^2 + c s + k) with [m, c, k] = [114.0, 62.5, 109.0]
(poles -0.274 +- 0.939j, DC gain 1/k). The input dF = F_measured - F_reference [N]; the
output is a leg displacement in the *output unit* (millimetres by default:
``output_unit_m = 0.001``), so the filter maps N to mm and 100 N of extra load settles at
100/109 = 0.92 mm. More measured force than the reference makes the leg yield (retract):
dx [m] = -output_unit_m * u. The rod follows x_target = x_preset + dx through a position
loop, v = x_preset' + k_pos (x_target - x_measured), clamped to a maximum speed.

The filter is the state-space model discretised exactly for a zero-order-hold input (matrix
exponential of the augmented system), so it is stable for every step dt > 0.

Guards: m, c, k, the output unit and the gains have hard ranges (``PARAMETER_LIMITS``);
``ImpedanceConfig.validate`` returns the reasons a set is invalid and never raises. A step
whose discretisation or state is not finite (a dt of 1e300, say) gives zero velocity with
``numeric_fault`` set and resets the filter, never a clamped NaN; the velocity never
exceeds the configured maximum nor the cylinders' top speed.
"""
import math
from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np

from bitnaza_msgs_py import robot

PAPER_IMPEDANCE = (114.0, 62.5, 109.0)   # [m, c, k]

# Hard ranges (low, high, low_open): beyond them k/m or c/m over- or underflow, or the
# numbers are not a leg (the node's descriptors use the same numbers).
PARAMETER_LIMITS: Dict[str, Tuple[float, float, bool]] = {
    'm': (0.01, 1e5, False),
    'c': (0.01, 1e5, False),
    'k': (0.01, 1e5, False),
    'output_unit_m': (1e-6, 1.0, False),
    'position_gain_per_s': (0.0, 200.0, False),
    'max_velocity_m_per_s': (0.0, robot.CYLINDER_TOP_SPEED_M_PER_S, True),
}


def _expm(a: np.ndarray) -> np.ndarray:
    """Return exp(a) for a small matrix (scaling and squaring with a Taylor series)."""
    norm = float(np.abs(a).sum(axis=1).max())
    if not math.isfinite(norm) or norm > 1e12:
        raise OverflowError(f'matrix norm {norm!r} too large for the exponential')
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    scaled = a / (2.0 ** squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for i in range(1, 16):
        term = term @ scaled / i
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


class ImpedanceFilter:
    """
    The mass-spring-damper filter u = dF / (m s^2 + c s + k), exact ZOH discretisation.

    :param m: virtual mass [N s^2 per output unit]
    :param c: virtual damping [N s per output unit]
    :param k: virtual stiffness [N per output unit]
    """

    def __init__(self, m: float = PAPER_IMPEDANCE[0], c: float = PAPER_IMPEDANCE[1],
                 k: float = PAPER_IMPEDANCE[2]):
        for name, value in (('m', m), ('c', c), ('k', k)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'impedance {name} must be finite and > 0, got {value!r}')
        self.m, self.c, self.k = float(m), float(c), float(k)
        self._a = np.array([[0.0, 1.0], [-self.k / self.m, -self.c / self.m]])
        self._b = np.array([0.0, 1.0 / self.m])
        self._cache: Tuple[float, np.ndarray, np.ndarray] = (-1.0, np.eye(2), np.zeros(2))
        self._x = np.zeros(2)

    def poles(self) -> np.ndarray:
        """Return the two poles [1/s] (roots of m s^2 + c s + k)."""
        return np.roots([self.m, self.c, self.k])

    def dc_gain(self) -> float:
        """Return the static gain 1/k [output unit per N]."""
        return 1.0 / self.k

    def natural_frequency_rad_per_s(self) -> float:
        """Return omega_n = sqrt(k/m)."""
        return math.sqrt(self.k / self.m)

    def damping_ratio(self) -> float:
        """Return zeta = c / (2 sqrt(k m))."""
        return self.c / (2.0 * math.sqrt(self.k * self.m))

    def reset(self, displacement: float = 0.0) -> None:
        """Reset the state (displacement in the output unit, zero rate)."""
        self._x = np.array([float(displacement), 0.0])

    @property
    def displacement(self) -> float:
        """Return the current output [output unit]."""
        return float(self._x[0])

    @property
    def rate(self) -> float:
        """Return the current output rate [output unit/s]."""
        return float(self._x[1])

    def _discrete(self, dt_s: float) -> Tuple[np.ndarray, np.ndarray]:
        if dt_s != self._cache[0]:
            aug = np.zeros((3, 3))
            aug[:2, :2] = self._a * dt_s
            aug[:2, 2] = self._b * dt_s
            e = _expm(aug)
            self._cache = (dt_s, e[:2, :2], e[:2, 2])
        return self._cache[1], self._cache[2]

    def step(self, dt_s: float, delta_force_n: float) -> float:
        """
        Advance by ``dt_s`` with the input held at ``delta_force_n``; return the displacement.

        :raises ValueError: for a negative or non-finite dt or a non-finite input
        """
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f'dt must be finite and >= 0, got {dt_s!r}')
        if not math.isfinite(delta_force_n):
            raise ValueError(f'non-finite force deviation {delta_force_n!r}')
        if dt_s > 0.0:
            phi, gamma = self._discrete(float(dt_s))
            self._x = phi @ self._x + gamma * float(delta_force_n)
        return float(self._x[0])


@dataclass(frozen=True)
class ImpedanceConfig:
    """Settings of :class:`ImpedanceLegController`."""

    m: float = PAPER_IMPEDANCE[0]
    c: float = PAPER_IMPEDANCE[1]
    k: float = PAPER_IMPEDANCE[2]
    output_unit_m: float = 0.001
    position_gain_per_s: float = 10.0
    max_velocity_m_per_s: float = 0.28
    stroke_m: Tuple[float, float] = robot.STROKE_M

    def validate(self) -> List[str]:
        """Return the reasons this set is invalid (empty: valid); never raises."""
        reasons = []
        for name, (low, high, low_open) in PARAMETER_LIMITS.items():
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and (value > low if low_open else value >= low) and value <= high):
                reasons.append(f'{name} must be finite and in {"(" if low_open else "["}'
                               f'{low:g}, {high:g}], got {value!r}')
        if not (len(self.stroke_m) == 2 and all(math.isfinite(v) for v in self.stroke_m)
                and self.stroke_m[0] < self.stroke_m[1]):
            reasons.append('stroke_m must be (low, high) with low < high')
        if not reasons:
            for what, value in (('k/m', self.k / self.m), ('c/m', self.c / self.m),
                                ('1/m', 1.0 / self.m)):
                if not (math.isfinite(value) and value > 0.0):
                    reasons.append(f'{what} = {value!r} must be finite and > 0')
        return reasons


@dataclass(frozen=True)
class ImpedanceOutput:
    """One step of the leg controller."""

    velocity_m_per_s: float
    displacement_m: float
    target_m: float
    delta_force_n: float
    saturated: bool
    valid: bool
    numeric_fault: bool = False


class ImpedanceLegController:
    """Impedance filter plus the rod position loop of one leg (ROS-free)."""

    def __init__(self, config: ImpedanceConfig = ImpedanceConfig()):
        self._check(config)
        self._config = config
        self.filter = ImpedanceFilter(config.m, config.c, config.k)

    @staticmethod
    def _check(config: ImpedanceConfig) -> None:
        reasons = config.validate()
        if reasons:
            raise ValueError('; '.join(reasons))

    @property
    def config(self) -> ImpedanceConfig:
        """Return the settings."""
        return self._config

    def configure(self, config: ImpedanceConfig) -> None:
        """Apply new settings; a changed m, c or k keeps the displacement, zero rate."""
        self._check(config)
        if (config.m, config.c, config.k) != (self._config.m, self._config.c, self._config.k):
            keep = self.filter.displacement
            self.filter = ImpedanceFilter(config.m, config.c, config.k)
            self.filter.reset(keep)
        self._config = config

    def reset(self) -> None:
        """Reset the filter to zero displacement."""
        self.filter.reset()

    def step(self, dt_s: float, force_measured_n: float, force_reference_n: float,
             preset_position_m: float, preset_velocity_m_per_s: float,
             rod_position_m: float) -> ImpedanceOutput:
        """
        Run one force sample; return the rod velocity command [m/s] (+ extends).

        A non-finite input gives zero velocity with ``valid = False`` and leaves the filter
        state unchanged.
        """
        c = self._config
        inputs = (dt_s, force_measured_n, force_reference_n, preset_position_m,
                  preset_velocity_m_per_s, rod_position_m)
        if not all(math.isfinite(v) for v in inputs) or dt_s < 0.0:
            return ImpedanceOutput(0.0, -c.output_unit_m * self.filter.displacement,
                                   math.nan, math.nan, False, False)
        delta = force_measured_n - force_reference_n
        try:
            u = self.filter.step(dt_s, delta)
        except (ArithmeticError, ValueError):      # e.g. the ZOH of an absurd dt overflows
            u = math.nan
        displacement_m = -c.output_unit_m * u      # more force than wanted: retract
        target = min(max(preset_position_m + displacement_m, c.stroke_m[0]), c.stroke_m[1])
        v = preset_velocity_m_per_s + c.position_gain_per_s * (target - rod_position_m)
        if not (math.isfinite(delta) and math.isfinite(displacement_m) and math.isfinite(v)):
            # Never clamp a NaN into a full-speed command: zero, flagged, filter restarted.
            self.filter.reset()
            return ImpedanceOutput(0.0, 0.0, math.nan, delta, False, False, True)
        limit = min(c.max_velocity_m_per_s, robot.CYLINDER_TOP_SPEED_M_PER_S)
        saturated = abs(v) > limit
        v = max(-limit, min(limit, v))
        return ImpedanceOutput(float(v), displacement_m, target, delta, saturated, True)

    def displacement_m(self) -> float:
        """Return the current leg displacement dx [m] (negative = retracted)."""
        return -self._config.output_unit_m * self.filter.displacement
