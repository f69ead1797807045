"""
Sample time stamps of Xbus frames from host receive times, ROS-free.

:func:`wire_time_s` is a frame's time on the wire; :class:`StampEstimator` turns the host
time a frame's last byte arrived into the time it was sampled, de-jittered with the device's
SampleTimeFine clock.
"""
from typing import Optional

from bitnaza_drivers.imu.mtdata2 import SAMPLE_TIME_FINE_HZ, SAMPLE_TIME_FINE_WRAP
from bitnaza_drivers.imu.xbus_framing import BITS_PER_BYTE_8N1


def wire_time_s(frame_bytes: int, baudrate: int) -> float:
    """Return the time ``frame_bytes`` take on an 8N1 link at ``baudrate``."""
    return frame_bytes * BITS_PER_BYTE_8N1 / float(baudrate)


class StampEstimator:
    """
    Sample time stamps from host receive times, de-jittered with SampleTimeFine.

    The raw stamp is the host time the frame's last byte arrived minus its wire time.
    Host latency only ever adds delay, so with SampleTimeFine the estimator tracks the
    smallest offset between host time and device time (a minimum filter that jumps down at
    once and creeps up by ``drift_gain`` per sample to follow clock drift). A backwards or
    implausible jump of SampleTimeFine (a device reset) or a raw stamp more than
    ``reset_s`` away restarts it.
    """

    def __init__(self, baudrate: int, use_sample_time_fine: bool = True,
                 drift_gain: float = 0.01, reset_s: float = 0.1):
        self.baudrate = int(baudrate)
        self.use_sample_time_fine = bool(use_sample_time_fine)
        self.drift_gain = float(drift_gain)
        self.reset_s = float(reset_s)
        self.resets = 0
        self._last_ticks: Optional[int] = None
        self._device_s = 0.0
        self._offset_s: Optional[float] = None

    def reset(self) -> None:
        """Forget the device clock (after a reconnect)."""
        self._last_ticks = None
        self._offset_s = None

    def stamp(self, receive_time_s: float, frame_bytes: int,
              sample_time_fine: Optional[int] = None) -> float:
        """
        Return the sample time [s, host clock] of one frame.

        :param receive_time_s: host time the frame's last byte arrived
        :param frame_bytes: the frame's size on the wire
        :param sample_time_fine: the packet's SampleTimeFine ticks, if any
        """
        raw = receive_time_s - wire_time_s(frame_bytes, self.baudrate)
        if not self.use_sample_time_fine or sample_time_fine is None:
            return raw
        ticks = int(sample_time_fine) % SAMPLE_TIME_FINE_WRAP
        if self._last_ticks is None:
            self._device_s = 0.0
        else:
            delta = (ticks - self._last_ticks) % SAMPLE_TIME_FINE_WRAP
            if delta > SAMPLE_TIME_FINE_WRAP // 2:
                self._offset_s = None       # went backwards: the device restarted
                self._device_s = 0.0
                self.resets += 1
            else:
                self._device_s += delta / SAMPLE_TIME_FINE_HZ
        self._last_ticks = ticks
        offset = raw - self._device_s
        if self._offset_s is None or abs(offset - self._offset_s) > self.reset_s:
            if self._offset_s is not None:
                self.resets += 1
            self._offset_s = offset
        elif offset < self._offset_s:
            self._offset_s = offset
        else:
            self._offset_s += self.drift_gain * (offset - self._offset_s)
        return self._device_s + self._offset_s
