"""
The Xbus configuration handshake, ROS-free: a state machine the caller steps.

GoToConfig, ReqDID, ReqFWRev, SetOutputConfiguration, GoToMeasurement: :class:`Handshake`
returns the bytes to write and consumes the messages read, with no I/O and no sleeping,
so a node can step it from a timer. Also the decoders of the device id and firmware
revision replies, and the handshake's errors.
"""
import enum
import struct
from typing import Dict, Optional, Sequence, Tuple

from bitnaza_drivers.imu.mtdata2 import (decode_output_configuration,
                                         encode_output_configuration, OutputConfiguration)
from bitnaza_drivers.imu.xbus_framing import (DeviceError, encode_frame, Message, MID_DEVICE_ID,
                                              MID_ERROR, MID_FIRMWARE_REV, MID_GOTO_CONFIG,
                                              MID_GOTO_CONFIG_ACK, MID_GOTO_MEASUREMENT,
                                              MID_GOTO_MEASUREMENT_ACK,
                                              MID_OUTPUT_CONFIGURATION, MID_REQ_DID,
                                              MID_REQ_FW_REV, MID_SET_OUTPUT_CONFIGURATION,
                                              PayloadError, XbusError)

# SetBaudrate payload codes (the driver does not change the baud rate yet).
BAUD_CODES: Dict[int, int] = {115200: 0x02, 230400: 0x01, 460800: 0x00, 921600: 0x0A}


class HandshakeError(XbusError):
    """The configuration handshake failed (timeout, refused or mismatched configuration)."""


class ConfigurationMismatchError(HandshakeError):
    """The device applied another output configuration than the one requested (a fault)."""


def decode_firmware_revision(payload: bytes) -> str:
    """Return 'major.minor.rev' (3 or 11 byte forms)."""
    if len(payload) < 3:
        raise PayloadError(f'firmware revision of {len(payload)} bytes')
    text = f'{payload[0]}.{payload[1]}.{payload[2]}'
    if len(payload) >= 11:
        build, svn = struct.unpack('>II', payload[3:11])
        text += f' build {build} rev {svn}'
    return text


def decode_device_id(payload: bytes) -> int:
    """Return the device id (4 bytes; 8-byte ids use their low word)."""
    if len(payload) not in (4, 8):
        raise PayloadError(f'device id of {len(payload)} bytes')
    return struct.unpack('>I', payload[-4:])[0]


class Step(str, enum.Enum):
    """A step of the handshake, in order."""

    GOTO_CONFIG = 'goto_config'
    REQ_DID = 'req_did'
    REQ_FW_REV = 'req_fw_rev'
    SET_OUTPUT = 'set_output'
    GOTO_MEASUREMENT = 'goto_measurement'


class Handshake:
    """
    GoToConfig, ReqDID, ReqFWRev, SetOutputConfiguration, GoToMeasurement.

    The caller writes what :meth:`start`, :meth:`handle` and :meth:`poll` return. GoToConfig
    is resent every ``resend_s`` while the device streams (its ack may sit behind queued
    MTData2 frames); the other requests are resent too, and any step not acknowledged
    within ``step_timeout_s`` fails the handshake. The output-configuration ack must echo
    exactly what was requested.
    """

    STEPS = tuple(Step)
    # step -> (request MID, the MID of its reply or ack)
    _REQUESTS: Dict[Step, Tuple[int, int]] = {
        Step.GOTO_CONFIG: (MID_GOTO_CONFIG, MID_GOTO_CONFIG_ACK),
        Step.REQ_DID: (MID_REQ_DID, MID_DEVICE_ID),
        Step.REQ_FW_REV: (MID_REQ_FW_REV, MID_FIRMWARE_REV),
        Step.SET_OUTPUT: (MID_SET_OUTPUT_CONFIGURATION, MID_OUTPUT_CONFIGURATION),
        Step.GOTO_MEASUREMENT: (MID_GOTO_MEASUREMENT, MID_GOTO_MEASUREMENT_ACK),
    }

    def __init__(self, output_configuration: Sequence[Tuple[int, int]],
                 resend_s: float = 0.1, step_timeout_s: float = 2.0):
        self.output_configuration: OutputConfiguration = [
            (xdi, rate) for xdi, rate in output_configuration]
        self.resend_s = float(resend_s)
        self.step_timeout_s = float(step_timeout_s)
        self.step: Optional[Step] = None
        self.done = False
        self.device_id: Optional[int] = None
        self.firmware: Optional[str] = None
        self.applied_configuration: Optional[OutputConfiguration] = None
        self.frames_sent = 0
        self._step_start = 0.0
        self._last_send = 0.0

    def start(self, now_s: float) -> bytes:
        """Begin the handshake; return the first frame to write."""
        self.done = False
        return self._enter(Step.GOTO_CONFIG, now_s)

    def _request(self, step: Step) -> bytes:
        mid = self._REQUESTS[step][0]
        payload = encode_output_configuration(self.output_configuration) \
            if step is Step.SET_OUTPUT else b''
        self.frames_sent += 1
        return encode_frame(mid, payload)

    def _enter(self, step: Optional[Step], now_s: float) -> bytes:
        self.step = step
        if step is None:
            self.done = True
            return b''
        self._step_start = self._last_send = now_s
        return self._request(step)

    def _next(self, now_s: float) -> bytes:
        index = self.STEPS.index(self.step) + 1
        return self._enter(self.STEPS[index] if index < len(self.STEPS) else None, now_s)

    def handle(self, msg: Message, now_s: float) -> bytes:
        """
        Process one received message; return bytes to write (possibly empty).

        :raises DeviceError: the device answered a configuration request with an error
        :raises ConfigurationMismatchError: the configuration ack differs from the request
        :raises PayloadError: a malformed reply
        """
        if self.step is None:
            return b''
        if msg.mid == MID_ERROR:
            code = msg.payload[0] if msg.payload else 0
            if self.step is Step.GOTO_CONFIG:
                return b''     # a stale complaint about something sent before this session
            if self.step is Step.REQ_FW_REV and code == 0x04:
                self.firmware = 'unknown'
                return self._next(now_s)
            raise DeviceError(code)
        if msg.mid != self._REQUESTS[self.step][1]:
            return b''         # queued MTData2, WakeUp, Configuration, eMTS...: skip
        if self.step is Step.REQ_DID:
            self.device_id = decode_device_id(msg.payload)
        elif self.step is Step.REQ_FW_REV:
            self.firmware = decode_firmware_revision(msg.payload)
        elif self.step is Step.SET_OUTPUT:
            applied: OutputConfiguration = [
                (xdi, rate) for xdi, rate in decode_output_configuration(msg.payload)]
            self.applied_configuration = applied
            if applied != self.output_configuration:
                raise ConfigurationMismatchError(
                    f'device applied output configuration {_format_config(applied)} '
                    f'instead of {_format_config(self.output_configuration)}')
        return self._next(now_s)

    def poll(self, now_s: float) -> bytes:
        """
        Return a resend when due (empty otherwise).

        :raises HandshakeError: when the current step timed out
        """
        if self.step is None:
            return b''
        if now_s - self._step_start > self.step_timeout_s:
            raise HandshakeError(f'no answer to {self.step.value} within {self.step_timeout_s} s')
        if now_s - self._last_send >= self.resend_s:
            self._last_send = now_s
            return self._request(self.step)
        return b''


def _format_config(config: Sequence[Tuple[int, int]]) -> str:
    return '[' + ', '.join(f'{xdi:04X}@{rate}' for xdi, rate in config) + ']'
