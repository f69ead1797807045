"""
The force-sensor tare, without ROS: each sensor's zero from the samples of a lifted robot.

The owner feeds every control cycle's raw forces (NaN when a sensor is stale or invalid) and
whether the legs are enabled (:meth:`ForceTare.feed`). A tare request
(:meth:`ForceTare.request`) never waits: it averages the last ``samples`` samples of each
sensor, taken while the legs were disabled, and is refused with a reason

* while the legs are enabled, or when they were enabled within the window
  (:attr:`TareRefusal.ENABLED`);
* when a sensor was stale or invalid within the window, so that it has fewer than
  ``samples`` fresh samples (:attr:`TareRefusal.STALE`);
* when a sensor's samples spread (max - min) more than ``max_spread_n``: the robot is
  moving, touches the ground unevenly, or the sensor is noisy (:attr:`TareRefusal.SPREAD`).

The accepted offsets are each sensor's mean reading at zero load; :meth:`ForceTare.corrected`
subtracts them. They apply only to what is published: the stop rules (rated range, stuck
sensor) keep judging the raw value, the sensor's own. :func:`write_offsets` stores them
as a parameter file that loads with ``--params-file``.
"""
import enum
import math
import os
import tempfile
from collections import deque
from dataclasses import dataclass
from typing import Deque, List, Optional, Sequence, Tuple

import yaml

from bitnaza_msgs_py.contract import LEG_COUNT, LEG_NUMBERS

OFFSETS_PARAMETER = 'force_offset_n'
OFFSETS_FILE = 'leg_force_offsets.yaml'


class TareError(ValueError):
    """A tare setting or an offsets file is malformed."""


class TareRefusal(enum.Enum):
    """Why a tare request was refused."""

    ENABLED = 'legs enabled'
    STALE = 'sensor stale'
    SPREAD = 'spread too large'


@dataclass(frozen=True)
class TareConfig:
    """
    Settings of the tare and the offsets in use.

    :param samples: samples per sensor a tare averages (the last ones before the request)
    :param max_spread_n: a sensor whose samples spread (max - min) more than this refuses
        the tare [N]
    :param output_path: the YAML file the accepted offsets are written to ('': the
        default, :func:`default_output_path`)
    :param offsets_n: each leg's zero [N], subtracted from its published force
    """

    samples: int = 250
    max_spread_n: float = 50.0
    output_path: str = ''
    offsets_n: Tuple[float, ...] = (0.0,) * LEG_COUNT

    def __post_init__(self) -> None:
        """Reject settings no tare can work with."""
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) \
                or self.samples < 1:
            raise TareError(f'samples must be an int >= 1, got {self.samples!r}')
        if not (math.isfinite(self.max_spread_n) and self.max_spread_n > 0.0):
            raise TareError(f'max_spread_n must be finite and > 0, got {self.max_spread_n!r}')
        if len(self.offsets_n) != LEG_COUNT or not all(
                math.isfinite(float(v)) for v in self.offsets_n):
            raise TareError(f'offsets_n needs {LEG_COUNT} finite values, got '
                            f'{list(self.offsets_n)!r}')


@dataclass(frozen=True)
class TareResult:
    """
    The answer to one tare request.

    :param refusal: why it was refused (None: accepted)
    :param message: the reason or the accepted offsets, for the service answer and the log
    :param offsets_n: the new offsets of leg_1..leg_6 (accepted only; else the old ones)
    :param spreads_n: each sensor's spread (max - min) over its samples (NaN: none)
    :param samples: each sensor's fresh samples in the window
    """

    refusal: Optional[TareRefusal]
    message: str
    offsets_n: Tuple[float, ...]
    spreads_n: Tuple[float, ...]
    samples: Tuple[int, ...]

    @property
    def accepted(self) -> bool:
        """Return True when the offsets may be applied."""
        return self.refusal is None


class ForceTare:
    """Keeps the last samples of each sensor; answers tare requests; applies the offsets."""

    def __init__(self, config: Optional[TareConfig] = None) -> None:
        """Create an empty tare (every request refused until a window is full)."""
        self._config = config or TareConfig()
        self._windows: List[Deque[float]] = [deque(maxlen=self._config.samples)
                                             for _ in LEG_NUMBERS]
        self._enabled = False
        self._ever_enabled = False
        self._disabled_samples = 0     # cycles fed since the legs were last enabled
        self.last_result: Optional[TareResult] = None

    @property
    def config(self) -> TareConfig:
        """Return the settings and the offsets in use."""
        return self._config

    @config.setter
    def config(self, config: TareConfig) -> None:
        """Use new settings; a new window length starts the windows again."""
        if config.samples != self._config.samples:
            self._windows = [deque(maxlen=config.samples) for _ in LEG_NUMBERS]
            self._disabled_samples = 0
        self._config = config

    @property
    def offsets_n(self) -> Tuple[float, ...]:
        """Return each leg's zero [N], subtracted before publishing."""
        return self._config.offsets_n

    def feed(self, forces_n: Sequence[float], enabled: bool) -> None:
        """
        Take one cycle's raw forces of leg_1..leg_6 (NaN: stale or invalid).

        A NaN empties that sensor's window (its samples must be consecutive); enabled legs
        empty every window (the robot may be moving).
        """
        if len(forces_n) != LEG_COUNT:
            raise TareError(f'feed needs {LEG_COUNT} forces, got {len(forces_n)}')
        self._enabled = bool(enabled)
        if self._enabled:
            self._see_enabled()
            return
        self._disabled_samples += 1
        for window, force in zip(self._windows, forces_n):
            value = float(force)
            if math.isfinite(value):
                window.append(value)
            else:
                window.clear()

    def _see_enabled(self) -> None:
        self._enabled = True
        self._ever_enabled = True
        self._disabled_samples = 0
        for window in self._windows:
            window.clear()

    def request(self, enabled: Optional[bool] = None) -> TareResult:
        """
        Return the tare of the last samples, or why it is refused (never waits).

        :param enabled: whether the legs are enabled now (None: as at the last
            :meth:`feed`); a service answered between two cycles knows better. Enabled
            legs seen here count as in :meth:`feed`: the windows start again.
        """
        if enabled:
            self._see_enabled()
        cfg = self._config
        counts = tuple(len(w) for w in self._windows)
        spreads = tuple(max(w) - min(w) if w else math.nan for w in self._windows)
        result = self._judge(cfg, counts, spreads,
                             self._enabled if enabled is None else bool(enabled))
        self.last_result = result
        return result

    def _judge(self, cfg: TareConfig, counts: Tuple[int, ...], spreads: Tuple[float, ...],
               enabled: bool) -> TareResult:
        old = cfg.offsets_n

        def refuse(refusal: TareRefusal, text: str) -> TareResult:
            return TareResult(refusal, f'tare refused ({refusal.value}): {text}', old,
                              spreads, counts)
        if enabled:
            return refuse(TareRefusal.ENABLED, 'disable the legs (/legs/enable false) and '
                          'lift the robot first')
        if self._ever_enabled and self._disabled_samples < cfg.samples:
            return refuse(TareRefusal.ENABLED, f'the legs were enabled '
                          f'{self._disabled_samples} cycles ago; {cfg.samples} samples with '
                          f'the legs disabled are needed')
        stale = [f'leg_{leg}: {n} of {cfg.samples} fresh samples'
                 for leg, n in zip(LEG_NUMBERS, counts) if n < cfg.samples]
        if stale:
            return refuse(TareRefusal.STALE, '; '.join(stale))
        wide = [f'leg_{leg}: {s:.3f} N' for leg, s in zip(LEG_NUMBERS, spreads)
                if s > cfg.max_spread_n]
        if wide:
            return refuse(TareRefusal.SPREAD, f'{"; ".join(wide)} > tare.max_spread_n = '
                          f'{cfg.max_spread_n:g} N (robot moving or a sensor noisy)')
        offsets = tuple(math.fsum(w) / len(w) for w in self._windows)
        text = ', '.join(f'leg_{leg} {o:.3f}' for leg, o in zip(LEG_NUMBERS, offsets))
        return TareResult(None, f'tare: offsets [N] {text} (spread at most '
                          f'{max(spreads):.3f} N over {cfg.samples} samples)', offsets,
                          spreads, counts)

    def corrected(self, forces_n: Sequence[float]) -> Tuple[float, ...]:
        """Return the forces minus the offsets (NaN stays NaN)."""
        return tuple(float(f) - o for f, o in zip(forces_n, self._config.offsets_n))


def default_output_path() -> str:
    """Return ``$ROS_HOME/leg_force_offsets.yaml`` (``~/.ros`` without ROS_HOME)."""
    home = os.environ.get('ROS_HOME') or os.path.join(os.path.expanduser('~'), '.ros')
    return os.path.join(home, OFFSETS_FILE)


def offsets_document(node_name: str, offsets_n: Sequence[float]) -> dict:
    """Return the parameter-file document that sets ``force_offset_n`` of ``node_name``."""
    if len(offsets_n) != LEG_COUNT:
        raise TareError(f'{LEG_COUNT} offsets needed, got {len(offsets_n)}')
    return {node_name: {'ros__parameters': {
        OFFSETS_PARAMETER: [round(float(v), 4) for v in offsets_n]}}}


def write_offsets(path: str, node_name: str, offsets_n: Sequence[float]) -> str:
    """
    Write the offsets as a parameter file for ``node_name``; return the absolute path.

    Written to a temporary file in the same folder, then renamed: a reader never sees
    half a file, and a failed write leaves the old file as it was.

    :raises OSError: the folder cannot be created or written
    """
    path = os.path.abspath(os.path.expanduser(path))
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    header = ('# Force-sensor zeros measured by /legs/tare (robot lifted, legs disabled).\n'
              f"# Load after the node's own file: --params-file {path}\n")
    text = header + yaml.safe_dump(offsets_document(node_name, offsets_n),
                                   default_flow_style=None, sort_keys=False)
    handle, temporary = tempfile.mkstemp(prefix='.tare-', suffix='.yaml', dir=folder)
    try:
        with os.fdopen(handle, 'w', encoding='utf-8') as stream:
            stream.write(text)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise
    return path


def read_offsets(path: str, node_name: str) -> Tuple[float, ...]:
    """
    Return ``force_offset_n`` of ``node_name`` from a parameter file.

    :raises TareError: the file lacks the node or the parameter, or holds a wrong count
    """
    with open(path, encoding='utf-8') as handle:
        document = yaml.safe_load(handle) or {}
    for key in (node_name, node_name.lstrip('/'), '/' + node_name.lstrip('/')):
        block = document.get(key)
        if block is not None:
            values = block.get('ros__parameters', {}).get(OFFSETS_PARAMETER)
            if values is None or len(values) != LEG_COUNT:
                raise TareError(f'{path}: {key} has no {LEG_COUNT} {OFFSETS_PARAMETER}')
            return tuple(float(v) for v in values)
    raise TareError(f'{path}: no block for {node_name}')
