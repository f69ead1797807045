"""
The MTi-300 driver's settings and session states, ROS-free.

:class:`DriverSettings` holds the defaults of the ``mti300_driver`` parameters that are not
plausibility limits (those are :class:`~bitnaza_drivers.imu.mti300_plausibility.
PlausibilityLimits`); the node's parameter table takes its defaults from both. The checks
here are the node's cross-parameter checks, testable without ROS.
"""
import enum
from dataclasses import dataclass
from typing import Optional

from bitnaza_drivers.imu.mtdata2 import (driver_output_configuration, link_load,
                                         PRECISION_NAMES, rate_error)
from bitnaza_msgs_py import contract

# Above this share of the link the device overflows (error 0x29) or the stream lags.
MAX_LINK_LOAD = 0.9


class Session(str, enum.Enum):
    """The driver's connection to the device."""

    DISCONNECTED = 'disconnected'     # no port open: waiting for the back-off to end
    CONFIGURING = 'configuring'       # the handshake runs
    MEASURING = 'measuring'           # MTData2 is read and published


@dataclass(frozen=True)
class DriverSettings:
    """How the driver talks to the device and what it publishes (the parameter defaults)."""

    port: str = '/dev/ttyUSB0'
    baudrate: int = 115200
    rate_hz: int = 20
    precision: str = 'float32'
    frame_id: str = contract.IMU_FRAME_ID
    configure_device: bool = True
    use_sample_time_fine: bool = True
    orientation_stddev_rad: float = 0.0035
    angular_velocity_stddev_rad_per_s: float = 0.002
    linear_acceleration_stddev_m_per_s2: float = 0.01
    read_timeout_s: float = 0.5
    configure_timeout_s: float = 2.0
    reconnect_backoff_min_s: float = 0.2
    reconnect_backoff_max_s: float = 5.0

    @property
    def precision_code(self) -> int:
        """Return the XDI precision bits of ``precision``."""
        return PRECISION_NAMES[self.precision]


def link_error(rate_hz: int, precision: str, baudrate: int,
               configure_device: bool = True) -> Optional[str]:
    """Return why the configured stream would overflow the link, or None when it fits."""
    if rate_error(rate_hz) or not configure_device:
        return None
    load = link_load(driver_output_configuration(rate_hz, PRECISION_NAMES[precision]),
                     baudrate)
    if load > MAX_LINK_LOAD:
        return (f'rate_hz = {rate_hz} with {precision} needs {100 * load:.0f} % of a '
                f'{baudrate} baud link (data overflow); lower rate_hz or raise the device '
                'baud rate')
    return None


def frame_id_error(frame_id: str) -> Optional[str]:
    """Return why ``frame_id`` is not a REP-103 frame name, or None when it is."""
    if frame_id and not frame_id.startswith('/') and not any(c.isspace() for c in frame_id):
        return None
    return (f'frame_id = {frame_id!r} must be a non-empty name without a leading slash or '
            'spaces (REP-103)')
