"""
Terrain courses of the mock robot.

The ground height under each wheel and the preset foot trajectory ("terrain knowledge")
the impedance baseline needs.

Plain Python and numpy; no ROS import. A course is a sum of features on flat ground at
height 0 (world frame: x along the robot's path, y to the left, z up, REP-103):

* :class:`Slope`: a trapezoid bump across a band of y, ramp up over ``ramp_length_m``,
  plateau of ``plateau_length_m`` at ``height_m``, ramp down over ``ramp_length_m``;
* :class:`RoughGround`: seeded random ground (Gaussian-filtered white noise on a grid,
  bilinear interpolation), faded in and out over ``fade_length_m``.

Courses are YAML files in ``config/courses/`` (``flat``, ``parallel``, ``separated``,
``rough``); :func:`load_course` takes a name or a path. The wheels are point followers of
the height profile: the profile is not filtered by the wheel radius.
"""
import math
import os
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

from bitnaza_msgs_py import robot
from bitnaza_msgs_py.config import config_file


class CourseError(ValueError):
    """A course description is malformed (unknown feature, missing or bad value)."""


COURSE_NAMES: Tuple[str, ...] = ('flat', 'parallel', 'separated', 'rough')


@dataclass(frozen=True)
class Slope:
    """
    A trapezoid slope across the band ``y_min_m <= y <= y_max_m``.

    Height 0 before ``start_x_m``, linear ramp to ``height_m`` over ``ramp_length_m``,
    plateau over ``plateau_length_m``, linear ramp back to 0 over ``ramp_length_m``.
    """

    height_m: float
    start_x_m: float
    ramp_length_m: float = 0.3
    plateau_length_m: float = 0.5
    y_min_m: float = -10.0
    y_max_m: float = 10.0

    def __post_init__(self) -> None:
        """Reject non-physical dimensions."""
        for name in ('height_m', 'start_x_m', 'ramp_length_m', 'plateau_length_m',
                     'y_min_m', 'y_max_m'):
            if not math.isfinite(getattr(self, name)):
                raise CourseError(f'slope {name} must be finite')
        if self.ramp_length_m <= 0.0 or self.plateau_length_m < 0.0:
            raise CourseError('slope needs ramp_length_m > 0 and plateau_length_m >= 0')
        if self.y_min_m >= self.y_max_m:
            raise CourseError('slope needs y_min_m < y_max_m')

    @property
    def end_x_m(self) -> float:
        """Return the x where the slope is back to 0."""
        return self.start_x_m + 2.0 * self.ramp_length_m + self.plateau_length_m

    def add_to(self, x: np.ndarray, y: np.ndarray, height: np.ndarray,
               slope_x: np.ndarray) -> None:
        """
        Add this feature's height [m] and its x-gradient [1] at (x, y) in place.

        :param x: world x of the points [m]
        :param y: world y of the points [m]
        :param height: accumulates the height [m]
        :param slope_x: accumulates dh/dx [1] (the mean of both sides at a kink)
        """
        inside = (y >= self.y_min_m) & (y <= self.y_max_m)
        height += np.interp(x, *self._height_table) * inside
        slope_x += np.interp(x, *self._slope_table) * inside

    @property
    def _height_table(self) -> Tuple[np.ndarray, np.ndarray]:
        cached = self.__dict__.get('_height_cache')
        if cached is None:
            x0, lr, lp = self.start_x_m, self.ramp_length_m, self.plateau_length_m
            cached = (np.array([x0, x0 + lr, x0 + lr + lp, x0 + 2.0 * lr + lp]),
                      np.array([0.0, self.height_m, self.height_m, 0.0]))
            object.__setattr__(self, '_height_cache', cached)
        return cached

    @property
    def _slope_table(self) -> Tuple[np.ndarray, np.ndarray]:
        cached = self.__dict__.get('_slope_cache')
        if cached is None:
            # Piecewise-constant gradient as a piecewise-linear table with 1 um steps.
            eps = 1e-6
            xs, _ = self._height_table
            grad = self.height_m / self.ramp_length_m
            table: Tuple[Tuple[float, ...], Tuple[float, ...]]
            if self.plateau_length_m < 4.0 * eps:
                table = ((xs[0] - eps, xs[0] + eps, xs[1] - eps, xs[3] - eps, xs[3] + eps),
                         (0.0, grad, grad, -grad, 0.0))
            else:
                table = ((xs[0] - eps, xs[0] + eps, xs[1] - eps, xs[1] + eps,
                          xs[2] - eps, xs[2] + eps, xs[3] - eps, xs[3] + eps),
                         (0.0, grad, grad, 0.0, 0.0, -grad, -grad, 0.0))
            cached = (np.array(table[0]), np.array(table[1]))
            object.__setattr__(self, '_slope_cache', cached)
        return cached

    def span_x_m(self) -> Tuple[float, float]:
        """Return the x interval where the height is non-zero."""
        return self.start_x_m, self.end_x_m


@dataclass(frozen=True)
class RoughGround:
    """
    Seeded random rough ground on a grid, zero outside [x_min_m, x_max_m].

    White noise on a grid of ``resolution_m``, Gaussian-filtered with standard deviation
    ``correlation_length_m`` (FFT, periodic), scaled to ``rms_height_m``, faded in and out
    with a raised cosine over ``fade_length_m`` at both x ends, read by bilinear
    interpolation. The same seed gives the same ground.
    """

    rms_height_m: float = 0.015
    correlation_length_m: float = 0.25
    x_min_m: float = 1.0
    x_max_m: float = 10.0
    y_min_m: float = -1.5
    y_max_m: float = 1.5
    resolution_m: float = 0.05
    fade_length_m: float = 0.5
    seed: int = 1
    grid: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        """Check the dimensions and build the height grid."""
        values = (self.rms_height_m, self.correlation_length_m, self.x_min_m, self.x_max_m,
                  self.y_min_m, self.y_max_m, self.resolution_m, self.fade_length_m)
        if not all(math.isfinite(v) for v in values):
            raise CourseError('rough ground dimensions must be finite')
        if self.rms_height_m < 0.0 or self.correlation_length_m <= 0.0 \
                or self.resolution_m <= 0.0 or self.fade_length_m < 0.0:
            raise CourseError('rough ground needs rms >= 0, correlation, resolution > 0')
        if self.x_max_m - self.x_min_m < 2.0 * self.resolution_m \
                or self.y_max_m - self.y_min_m < 2.0 * self.resolution_m:
            raise CourseError('rough ground area is smaller than two grid cells')
        object.__setattr__(self, 'grid', self._make_grid())

    def _make_grid(self) -> np.ndarray:
        nx = int(round((self.x_max_m - self.x_min_m) / self.resolution_m)) + 1
        ny = int(round((self.y_max_m - self.y_min_m) / self.resolution_m)) + 1
        rng = np.random.default_rng(self.seed)
        noise = rng.standard_normal((nx, ny))
        fx = np.fft.fftfreq(nx, d=self.resolution_m)
        fy = np.fft.fftfreq(ny, d=self.resolution_m)
        sigma = self.correlation_length_m
        gain = np.exp(-2.0 * (math.pi * sigma) ** 2 * (fx[:, None] ** 2 + fy[None, :] ** 2))
        smooth = np.real(np.fft.ifft2(np.fft.fft2(noise) * gain))
        smooth -= smooth.mean()
        rms = float(np.sqrt(np.mean(smooth ** 2)))
        if rms > 0.0:
            smooth *= self.rms_height_m / rms
        xs = self.x_min_m + self.resolution_m * np.arange(nx)
        fade = np.ones(nx)
        if self.fade_length_m > 0.0:
            ramp_in = np.clip((xs - self.x_min_m) / self.fade_length_m, 0.0, 1.0)
            ramp_out = np.clip((self.x_max_m - xs) / self.fade_length_m, 0.0, 1.0)
            fade = 0.5 - 0.5 * np.cos(math.pi * np.minimum(ramp_in, ramp_out))
        return smooth * fade[:, None]

    def add_to(self, x: np.ndarray, y: np.ndarray, height: np.ndarray,
               slope_x: np.ndarray) -> None:
        """Add this feature's height [m] and dh/dx [1] at (x, y) in place."""
        nx, ny = self.grid.shape
        gx = (x - self.x_min_m) / self.resolution_m
        gy = (y - self.y_min_m) / self.resolution_m
        inside = (gx >= 0.0) & (gx <= nx - 1) & (gy >= 0.0) & (gy <= ny - 1)
        gx = np.clip(gx, 0.0, nx - 1 - 1e-9)
        gy = np.clip(gy, 0.0, ny - 1 - 1e-9)
        ix = gx.astype(np.intp)
        iy = gy.astype(np.intp)
        fx = gx - ix
        fy = gy - iy
        g = self.grid
        h00, h10 = g[ix, iy], g[ix + 1, iy]
        h01, h11 = g[ix, iy + 1], g[ix + 1, iy + 1]
        low = h00 + (h10 - h00) * fx
        high = h01 + (h11 - h01) * fx
        height += np.where(inside, low + (high - low) * fy, 0.0)
        dx = ((h10 - h00) * (1.0 - fy) + (h11 - h01) * fy) / self.resolution_m
        slope_x += np.where(inside, dx, 0.0)

    def span_x_m(self) -> Tuple[float, float]:
        """Return the x interval where the height may be non-zero."""
        return self.x_min_m, self.x_max_m


@dataclass(frozen=True)
class FootTrajectorySpec:
    """
    How the preset foot trajectory raises the body before the obstacles.

    The body's nominal height is raised by ``body_raise_m`` (all rods extend) with a
    raised-cosine profile between COG x ``raise_start_x_m`` and ``raise_start_x_m +
    raise_length_m``, so that the rods have stroke left to retract over the slopes (the
    paper: "the body needs to be raised to pass through uneven roads").
    """

    body_raise_m: float = 0.0
    raise_start_x_m: float = 0.3
    raise_length_m: float = 0.6
    # The terrain map the preset trajectory is planned on (vision, in the paper) is not the
    # terrain: features placed ``map_x_error_m`` later along x and heights scaled by
    # ``map_height_scale``. 0 and 1 give the exact terrain (an idealised baseline).
    map_x_error_m: float = 0.0
    map_height_scale: float = 1.0

    def raise_at(self, x_m: float) -> Tuple[float, float]:
        """Return (raise [m], d raise / dx [1]) at COG x ``x_m``."""
        if self.body_raise_m == 0.0 or self.raise_length_m <= 0.0:
            return (self.body_raise_m if x_m >= self.raise_start_x_m else 0.0), 0.0
        u = (x_m - self.raise_start_x_m) / self.raise_length_m
        if u <= 0.0:
            return 0.0, 0.0
        if u >= 1.0:
            return self.body_raise_m, 0.0
        value = self.body_raise_m * (0.5 - 0.5 * math.cos(math.pi * u))
        rate = self.body_raise_m * 0.5 * math.pi * math.sin(math.pi * u) / self.raise_length_m
        return value, rate


class Course:
    """A terrain course: features, the x range the robot drives, the preset trajectory."""

    def __init__(self, name: str, features: Sequence = (), start_x_m: float = 0.0,
                 end_x_m: Optional[float] = None,
                 foot_trajectory: Optional[FootTrajectorySpec] = None,
                 description: str = '') -> None:
        """
        Create a course.

        :param name: course name
        :param features: Slope and RoughGround features (heights add up)
        :param start_x_m: COG x at the start [m]
        :param end_x_m: COG x where the run ends [m] (default: 1.5 m past the last feature)
        :param foot_trajectory: how the preset trajectory raises the body
        :param description: one line for people
        """
        self.name = name
        self.features: List = list(features)
        self.start_x_m = float(start_x_m)
        if end_x_m is None:
            last = max((f.span_x_m()[1] for f in self.features), default=self.start_x_m)
            end_x_m = max(self.start_x_m + 3.0, last + robot.HEXAGON_RADIUS_M + 1.5)
        self.end_x_m = float(end_x_m)
        if not (math.isfinite(self.start_x_m) and math.isfinite(self.end_x_m)
                and self.end_x_m > self.start_x_m):
            raise CourseError(f'course {name!r} needs finite start_x_m < end_x_m')
        self.foot_spec = foot_trajectory or FootTrajectorySpec()
        self.description = description

    # -- terrain -------------------------------------------------------------------------
    def height_and_slope(self, x_m, y_m) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return the ground height [m] and dh/dx [1] at world points (x, y).

        :param x_m: world x [m], scalar or array
        :param y_m: world y [m], same shape
        """
        x = np.asarray(x_m, dtype=float)
        y = np.broadcast_to(np.asarray(y_m, dtype=float), x.shape)
        height = np.zeros(x.shape)
        slope_x = np.zeros(x.shape)
        for feature in self.features:
            feature.add_to(x, y, height, slope_x)
        return height, slope_x

    def height_m(self, x_m, y_m) -> np.ndarray:
        """Return the ground height [m] at world points (x, y)."""
        return self.height_and_slope(x_m, y_m)[0]

    def fill(self, x_m: np.ndarray, y_m: np.ndarray, height_out: np.ndarray,
             slope_out: np.ndarray) -> None:
        """Write height [m] and dh/dx [1] at (x, y) into the given arrays (fast path)."""
        height_out.fill(0.0)
        slope_out.fill(0.0)
        for feature in self.features:
            feature.add_to(x_m, y_m, height_out, slope_out)

    def duration_s(self, speed_m_per_s: float, start_delay_s: float = 0.0) -> float:
        """Return the time to drive from start_x_m to end_x_m at ``speed_m_per_s``."""
        if not speed_m_per_s > 0.0:
            raise CourseError('speed must be > 0 to cross a course')
        return start_delay_s + (self.end_x_m - self.start_x_m) / speed_m_per_s

    # -- terrain knowledge ---------------------------------------------------------------
    def foot_trajectory(self, x_m: float, speed_m_per_s: float,
                        leg_xy_m: np.ndarray,
                        working_extension_m: float = robot.WORKING_EXTENSION_M,
                        stroke_m: Tuple[float, float] = robot.STROKE_M
                        ) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return the preset rod extension [m] and its rate [m/s] of every leg.

        The extension that keeps the body level at its nominal height (start height plus
        the planned raise) given the ground under each leg's nominal position:
        ``e_i = e_w + raise(x) - s h(x + x_i - dx, y_i)``, rate ``(raise'(x) - s dh/dx) v``
        (``dx = map_x_error_m``, ``s = map_height_scale``: the map's error),
        clipped to the stroke (rate 0 where clipped).

        :param x_m: COG x [m]
        :param speed_m_per_s: forward speed [m/s]
        :param leg_xy_m: (n, 2) nominal leg x, y relative to the COG [m]
        """
        leg_xy_m = np.asarray(leg_xy_m, dtype=float)
        spec = self.foot_spec
        height, slope_x = self.height_and_slope(x_m + leg_xy_m[:, 0] - spec.map_x_error_m,
                                                leg_xy_m[:, 1])
        height = height * spec.map_height_scale
        slope_x = slope_x * spec.map_height_scale
        lift, lift_rate = spec.raise_at(x_m)
        extension = working_extension_m + lift - height
        rate = (lift_rate - slope_x) * speed_m_per_s
        low, high = stroke_m
        clipped = (extension < low) | (extension > high)
        return np.clip(extension, low, high), np.where(clipped, 0.0, rate)

    def max_height_m(self) -> float:
        """Return the highest feature height (slopes) or 4 rms (rough ground)."""
        heights = [f.height_m if isinstance(f, Slope) else 4.0 * f.rms_height_m
                   for f in self.features]
        return max(heights, default=0.0)


# ---------------------------------------------------------------------------------------
# YAML files
# ---------------------------------------------------------------------------------------
def courses_dir() -> str:
    """Return the folder of the course files (installed share/ or the workspace's)."""
    return config_file('bitnaza_drivers', 'courses')


def course_path(name_or_path: str) -> str:
    """Return the file of a course name (``parallel``) or check a given path."""
    if not isinstance(name_or_path, str) or not name_or_path:
        raise CourseError(f'course must be a name or a path, got {name_or_path!r}')
    if os.sep in name_or_path or name_or_path.endswith(('.yaml', '.yml')):
        path = name_or_path
    else:
        path = os.path.join(courses_dir(), name_or_path + '.yaml')
    if not os.path.isfile(path):
        raise CourseError(f'no course file {path!r} (names: {", ".join(COURSE_NAMES)})')
    return path


def _number(block: dict, key: str, default=None) -> float:
    value = block.get(key, default)
    if value is None:
        raise CourseError(f'missing {key!r}')
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CourseError(f'{key} must be a number, got {value!r}')
    return float(value)


_SLOPE_KEYS = ('height_m', 'start_x_m', 'ramp_length_m', 'plateau_length_m', 'y_min_m',
               'y_max_m')
_ROUGH_KEYS = ('rms_height_m', 'correlation_length_m', 'x_min_m', 'x_max_m', 'y_min_m',
               'y_max_m', 'resolution_m', 'fade_length_m')


def course_from_dict(data: dict, seed: Optional[int] = None) -> Course:
    """
    Build a course from its YAML mapping (the ``course:`` block).

    :param seed: overrides the seed of every rough-ground feature when given
    :raises CourseError: for a malformed description
    """
    if not isinstance(data, dict):
        raise CourseError('a course file holds a mapping under "course:"')
    features: List[Union[Slope, RoughGround]] = []
    for i, block in enumerate(data.get('features') or []):
        if not isinstance(block, dict):
            raise CourseError(f'feature {i} is not a mapping')
        kind = block.get('type')
        unknown_keys = set(block) - {'type', 'seed'} - set(_SLOPE_KEYS) - set(_ROUGH_KEYS)
        if unknown_keys:
            raise CourseError(f'feature {i}: unknown keys {sorted(unknown_keys)}')
        try:
            if kind == 'slope':
                slope_defaults = Slope(height_m=0.0, start_x_m=0.0)
                features.append(Slope(**{k: _number(block, k,
                                                    getattr(slope_defaults, k, None))
                                         for k in _SLOPE_KEYS}))
            elif kind == 'rough':
                defaults = RoughGround()
                values = {k: _number(block, k, getattr(defaults, k)) for k in _ROUGH_KEYS}
                feature_seed = int(block.get('seed', defaults.seed)) if seed is None \
                    else int(seed)
                features.append(RoughGround(seed=feature_seed, **values))
            else:
                raise CourseError(f'unknown feature type {kind!r} (slope or rough)')
        except CourseError as exc:
            raise CourseError(f'feature {i}: {exc}') from exc
    spec_block = data.get('foot_trajectory') or {}
    if not isinstance(spec_block, dict):
        raise CourseError('foot_trajectory must be a mapping')
    spec = FootTrajectorySpec(
        body_raise_m=_number(spec_block, 'body_raise_m', 0.0),
        raise_start_x_m=_number(spec_block, 'raise_start_x_m', 0.3),
        raise_length_m=_number(spec_block, 'raise_length_m', 0.6),
        map_x_error_m=_number(spec_block, 'map_x_error_m', 0.0),
        map_height_scale=_number(spec_block, 'map_height_scale', 1.0))
    unknown_spec = set(spec_block) - {'body_raise_m', 'raise_start_x_m', 'raise_length_m',
                                      'map_x_error_m', 'map_height_scale'}
    if unknown_spec:
        raise CourseError(f'foot_trajectory: unknown keys {sorted(unknown_spec)}')
    end = data.get('end_x_m')
    return Course(name=str(data.get('name', 'unnamed')), features=features,
                  start_x_m=_number(data, 'start_x_m', 0.0),
                  end_x_m=None if end is None else _number(data, 'end_x_m'),
                  foot_trajectory=spec, description=str(data.get('description', '')))


def load_course(name_or_path: str, seed: Optional[int] = None) -> Course:
    """
    Load a course by name (``flat``, ``parallel``, ``separated``, ``rough``) or path.

    :param seed: overrides the rough-ground seed when given
    :raises CourseError: unknown name, unreadable file or malformed content
    """
    import yaml
    path = course_path(name_or_path)
    try:
        with open(path, encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError) as exc:
        raise CourseError(f'cannot read course {path!r}: {exc}') from exc
    if not isinstance(data, dict) or 'course' not in data:
        raise CourseError(f'{path!r} has no "course:" block')
    return course_from_dict(data['course'], seed=seed)


def flat_course(length_m: float = 10.0) -> Course:
    """Return flat ground (no file needed)."""
    return Course('flat', (), 0.0, length_m, description='flat ground')
