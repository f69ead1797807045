"""
Leg force sensors: DBC decoding (cantools) and sample validity, without ROS.

The DBC describes one message per leg, named ``leg_<i>_force``, with these signals:

* ``force`` -- the axial leg force [N], compression positive (any scale/type the DBC says);
* ``status_*`` -- any number of status bits/fields; a non-zero value makes the sample invalid;
* ``counter`` -- optional rolling counter; a repeated value (frozen data) makes it invalid.

A sensor is also invalid when silent for ``timeout_s``, after a decode error, when the value
is outside ``range_n`` (the sensor's rated range, ``robot.FORCE_SENSOR_RANGE_N`` unless
narrowed), or after an EMCY from its node (``emcy_base + node``) until the EMCY reset code
(0) arrives. A user with
other sensors only edits the DBC (identifiers, scaling, status signals).
"""
import math
import os
from dataclasses import dataclass
from typing import Dict, Iterable, Optional, Tuple

import cantools

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.leg_safety import SILENT
from bitnaza_msgs_py.config import config_file
from bitnaza_msgs_py.contract import LEG_NUMBERS
from bitnaza_msgs_py.robot import FORCE_SENSOR_RANGE_N


class ForceSensorError(ValueError):
    """The DBC file cannot be loaded or lacks a leg's message or ``force`` signal."""


@dataclass(frozen=True)
class ForceReading:
    """
    The latest force of one leg.

    :param force_n: force [N] (NaN when invalid)
    :param valid: True when fresh, in range, status clear and the counter moving
    :param reason: why invalid ('' when valid)
    :param stamp_s: receive time of the last frame (None if none yet)
    """

    force_n: float
    valid: bool
    reason: str
    stamp_s: Optional[float]


class _Channel:
    def __init__(self, leg: int, message, counter: bool) -> None:
        self.leg = leg
        self.message = message
        self.has_counter = counter
        self.status_signals = [s.name for s in message.signals if s.name.startswith('status_')]
        self.force_n = math.nan
        self.reason = 'no sample yet'
        self.stamp_s: Optional[float] = None
        self.last_counter: Optional[int] = None
        self.emcy: Optional[str] = None
        self.frames = 0
        self.invalid_frames = 0


class ForceSensorBank:
    """Decodes the force frames of the six legs and tracks each sensor's validity."""

    def __init__(self, dbc_path: str, legs: Iterable[int] = LEG_NUMBERS,
                 timeout_s: float = 0.05, sensor_node_base: int = 0x10,
                 range_n: Tuple[float, float] = FORCE_SENSOR_RANGE_N) -> None:
        """
        Load the DBC and find each leg's message.

        :param dbc_path: path to the DBC file
        :param legs: leg numbers to decode
        :param timeout_s: a sensor silent this long is invalid
        :param sensor_node_base: leg i's sensor is CANopen node ``sensor_node_base + i``
            (for its EMCY frames)
        :param range_n: (min, max) plausible force [N]; a value outside is invalid
        :raises ForceSensorError: unreadable file, missing message or signal
        """
        try:
            db = cantools.database.load_file(dbc_path, strict=True)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
            raise ForceSensorError(f'cannot load DBC {dbc_path!r}: {exc}') from exc
        self.dbc_path = os.path.abspath(dbc_path)
        self.timeout_s = float(timeout_s)
        self.range_n = (float(range_n[0]), float(range_n[1]))
        self._by_id: Dict[int, _Channel] = {}
        self._by_leg: Dict[int, _Channel] = {}
        self._emcy_ids: Dict[int, int] = {}
        for leg in legs:
            name = f'leg_{leg}_force'
            try:
                # cantools' stubs type load_file as CAN or diagnostics database; a .dbc
                # file always loads as a CAN database.
                message = db.get_message_by_name(name)  # type: ignore[union-attr]
            except KeyError as exc:
                raise ForceSensorError(f'DBC {dbc_path!r} has no message {name!r}') from exc
            names = {s.name for s in message.signals}
            if 'force' not in names:
                raise ForceSensorError(f'message {name!r} has no signal "force"')
            channel = _Channel(leg, message, 'counter' in names)
            self._by_id[message.frame_id] = channel
            self._by_leg[leg] = channel
            self._emcy_ids[cia402.EMCY_BASE + sensor_node_base + leg] = leg

    @property
    def frame_ids(self) -> Dict[int, int]:
        """Return frame id -> leg of the force messages."""
        return {fid: ch.leg for fid, ch in self._by_id.items()}

    def handle(self, arbitration_id: int, data: bytes, now_s: float) -> Optional[int]:
        """
        Take one received frame; return the leg it belongs to, or None if not a sensor's.

        Never raises on malformed data: the sample is marked invalid instead.
        """
        channel = self._by_id.get(arbitration_id)
        if channel is None:
            leg = self._emcy_ids.get(arbitration_id)
            if leg is not None:
                self._on_emcy(self._by_leg[leg], data)
            return leg
        channel.frames += 1
        channel.stamp_s = now_s
        try:
            values = channel.message.decode(bytes(data), decode_choices=False)
            force = float(values['force'])
        except Exception as exc:  # noqa: B902 - cantools raises several types
            channel.force_n = math.nan
            channel.reason = f'decode error: {exc}'
            channel.invalid_frames += 1
            return channel.leg
        reason = ''
        for name in channel.status_signals:
            if values.get(name, 0):
                reason = name
                break
        if channel.has_counter:
            counter = int(values['counter'])
            if not reason and counter == channel.last_counter:
                reason = 'counter frozen'
            channel.last_counter = counter
        if not reason and not math.isfinite(force):
            reason = 'non-finite force'
        if not reason and not self.range_n[0] <= force <= self.range_n[1]:
            reason = f'out of rated range ({force:.6g} N)'
        if not reason and channel.emcy:
            reason = channel.emcy
        channel.reason = reason
        channel.force_n = force if not reason else math.nan
        if reason:
            channel.invalid_frames += 1
        return channel.leg

    def _on_emcy(self, channel: _Channel, data: bytes) -> None:
        try:
            message = cia402.decode_emcy(data)
        except cia402.CanOpenError:
            return
        channel.emcy = None if message.is_reset else message.text
        if channel.emcy:
            channel.reason = channel.emcy
            channel.force_n = math.nan

    def reading(self, leg: int, now_s: float) -> ForceReading:
        """Return leg ``leg``'s latest force, invalid if older than the timeout."""
        channel = self._by_leg[leg]
        if channel.stamp_s is None:
            return ForceReading(math.nan, False, 'no sample yet', None)
        if now_s - channel.stamp_s > self.timeout_s:
            return ForceReading(math.nan, False, SILENT, channel.stamp_s)
        return ForceReading(channel.force_n, not channel.reason, channel.reason,
                            channel.stamp_s)

    def counts(self, leg: int) -> Dict[str, int]:
        """Return frame counters of leg ``leg`` (frames, invalid_frames)."""
        channel = self._by_leg[leg]
        return {'frames': channel.frames, 'invalid_frames': channel.invalid_frames}

    def encode(self, leg: int, force_n: float, counter: int = 0, **status: int) -> bytes:
        """Encode leg ``leg``'s frame (for emulators and tests); unknown keys are refused."""
        channel = self._by_leg[leg]
        values: Dict[str, float] = {s.name: 0 for s in channel.message.signals}
        values['force'] = force_n
        if channel.has_counter:
            values['counter'] = counter & 0xF
        for name, value in status.items():
            if name not in values:
                raise ForceSensorError(f'no signal {name!r} in {channel.message.name}')
            values[name] = value
        return channel.message.encode(values, scaling=True, strict=True)

    def frame_id(self, leg: int) -> int:
        """Return the arbitration id of leg ``leg``'s force frame."""
        return self._by_leg[leg].message.frame_id


def default_dbc_path() -> str:
    """Return the installed share/bitnaza_drivers/config/legs.dbc, else the source copy."""
    path = config_file('bitnaza_drivers', 'legs.dbc')
    if not os.path.isfile(path):
        raise FileNotFoundError('legs.dbc not found (install bitnaza_drivers or pass a path)')
    return path
