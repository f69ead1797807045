"""
ROS 2 driver of the Xsens MTi-300 IMU over RS422 (Xbus), managed node ``mti300_driver``.

Thin over the ROS-free Xbus modules (:mod:`~bitnaza_drivers.imu.xbus_framing`,
:mod:`~bitnaza_drivers.imu.mtdata2`, :mod:`~bitnaza_drivers.imu.xbus_handshake`,
:mod:`~bitnaza_drivers.imu.sample_time`). A lifecycle node: ``configure`` opens the port and
starts the configuration handshake (it fails when the port cannot be opened; the handshake's
outcome is on ``/diagnostics``); ``activate`` starts publishing ``imu/data`` (REP-145) and
``imu/rpy``; ``deactivate`` stops publishing (the port is still drained and checked);
``cleanup`` and ``shutdown`` close the port. With ``autostart`` (the default) the node walks
itself to *active*, retrying ``configure`` until the port opens, so ``ros2 run`` works
unmanaged.

``configure`` does not wait for the handshake: a driver sharing the executor (bringup runs
``leg_can_driver`` beside it) must send its heartbeat every 0.1 s, and the drives stop when
it is silent for 0.3 s, which any bounded wait long enough for a slow or silent device would
exceed. While configured, one timer drains the non-blocking serial port, steps the handshake
(also after a reconnection or a live rate change), publishes while active, and reconnects
with back-off when the cable goes; a second timer publishes ``/diagnostics`` in every state.
Nothing blocks the executor: reads use ``timeout=0`` and the handshake is a state machine
stepped by the poll timer. The parameters are :data:`TABLE`.
"""
import sys
import time
from typing import Callable, Dict, Optional, Tuple

from geometry_msgs.msg import Vector3Stamped
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
import serial
from sensor_msgs.msg import Imu

from bitnaza_drivers.imu.mtdata2 import (decode_mtdata2, driver_output_configuration,
                                         OutputConfiguration, PRECISION_NAMES, rate_error)
from bitnaza_drivers.imu.mti300_plausibility import (ImuPlausibility, PlausibilityLimits,
                                                     RULES)
from bitnaza_drivers.imu.mti300_settings import (DriverSettings, frame_id_error, link_error,
                                                 Session)
from bitnaza_drivers.imu.sample_time import StampEstimator, wire_time_s
from bitnaza_drivers.imu.xbus_framing import (DeviceError, error_name, Message, MID_ERROR,
                                              MID_MTDATA2, MID_WAKEUP, XbusError, XbusParser)
from bitnaza_drivers.imu.xbus_handshake import ConfigurationMismatchError, Handshake
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.geometry import quaternion_to_rpy
from bitnaza_msgs_py.in_process import create_linked_publisher
from bitnaza_msgs_py.lifecycle_tools import DeviceDriverNode, ManagedState, transition_result
from bitnaza_msgs_py.messages import (build_diagnostic_status, build_imu, build_rpy,
                                      ContractError, diagnostic_level, time_from_seconds)
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for

PortFactory = Callable[[str, int], object]
_PORT_ERRORS = (serial.SerialException, OSError, ValueError)
_IMU_TOPIC = contract.IMU_DATA.name.lstrip('/')     # relative: imu/data
_RPY_TOPIC = contract.IMU_RPY.name.lstrip('/')      # relative: imu/rpy
_RESEND_S = 0.1             # a request unanswered this long is sent again
_NOT_IMPLAUSIBLE = ('start', 'no_valid_field')      # rejections that are not a fault
# Autostart retries ``configure`` (opening the port: it never blocks) this often.
# Lifecycle states in which the port is open (or being reopened) and drained.
_CONFIGURED = (ManagedState.INACTIVE, ManagedState.ACTIVE)

# Plausibility limits are safety limits: read-only (they cannot be loosened live).
TABLE = ParameterTable({'driver': DriverSettings(), 'plausibility': PlausibilityLimits()}, [
    Param('port', 'serial device of the IMU (RS422 adapter)', field='driver.port',
          read_only=True),
    Param('baudrate', 'serial baud rate (8N1), as set in the device', 'Bd', 9600, 921600,
          field='driver.baudrate', read_only=True),
    Param('rate_hz', 'output rate [Hz], a divisor of 400 Hz', 'Hz', 1, 400,
          field='driver.rate_hz'),
    Param('precision', 'number format of the configured output', field='driver.precision',
          choices=tuple(sorted(PRECISION_NAMES))),
    Param('frame_id', 'frame_id of imu/data and imu/rpy', field='driver.frame_id'),
    Param('configure_device', 'send GoToConfig, output configuration, GoToMeasurement on '
          'connect', field='driver.configure_device', read_only=True),
    Param('use_sample_time_fine', 'de-jitter host stamps with the device SampleTimeFine',
          field='driver.use_sample_time_fine'),
    Param('orientation_stddev_rad', 'orientation standard deviation', 'rad', 0.0, 10.0,
          field='driver.orientation_stddev_rad'),
    Param('angular_velocity_stddev_rad_per_s', 'rate of turn standard deviation', 'rad/s',
          0.0, 10.0, field='driver.angular_velocity_stddev_rad_per_s'),
    Param('linear_acceleration_stddev_m_per_s2', 'acceleration standard deviation', 'm/s^2',
          0.0, 100.0, field='driver.linear_acceleration_stddev_m_per_s2'),
    Param('read_timeout_s', 'no frame for this long while measuring = timeout and reconnect',
          's', 0.05, 60.0, field='driver.read_timeout_s'),
    Param('configure_timeout_s', 'time for each configuration step', 's', 0.1, 30.0,
          field='driver.configure_timeout_s'),
    Param('reconnect_backoff_min_s', 'first reconnection delay', 's', 0.0, 60.0,
          field='driver.reconnect_backoff_min_s'),
    Param('reconnect_backoff_max_s', 'reconnection delay limit (the delay doubles per '
          'failure)', 's', 0.0, 600.0, field='driver.reconnect_backoff_max_s'),
    Param('poll_period_s', 'serial drain period (adds up to this latency, not to the stamps)',
          's', 0.0005, 0.1, default=0.01, read_only=True),
    Param('diagnostics_period_s', 'diagnostics period', 's', 0.1, 60.0, default=1.0,
          read_only=True),
    Param('autostart', 'configure (retried until the port opens) and activate by itself at '
          'start-up; false leaves the node unconfigured for an orchestrator',
          default=True, read_only=True),
    Param('plausibility.spike_acceleration_m_per_s2', 'largest jump of any acceleration axis '
          'from the median of the last samples; beyond it a sample is a spike until the next '
          'one confirms it', 'm/s^2', 0.5, 400.0,
          field='plausibility.spike_acceleration_m_per_s2', read_only=True),
    Param('plausibility.spike_rate_rad_per_s', 'largest jump of any rate-of-turn axis from the '
          'median of the last samples', 'rad/s', 0.05, 15.7,
          field='plausibility.spike_rate_rad_per_s', read_only=True),
    Param('plausibility.spike_orientation_rad', 'orientation jump allowed on top of 1.5 x the '
          'rate of turn x the time between samples', 'rad', 0.001, 3.1416,
          field='plausibility.spike_orientation_rad', read_only=True),
    Param('plausibility.quaternion_norm_tolerance', 'largest deviation of the quaternion norm '
          'from 1 (also the orthonormality of a rotation matrix)', '1', 1e-6, 0.5,
          field='plausibility.quaternion_norm_tolerance', read_only=True),
    Param('plausibility.history', 'accepted samples whose median distance the jump test uses',
          '', 3, 15, field='plausibility.history', read_only=True),
])


def open_serial_port(path: str, baudrate: int) -> serial.Serial:
    """Open ``path`` 8N1 with a non-blocking read (the driver's default port factory)."""
    return serial.Serial(path, baudrate, timeout=0, write_timeout=0.5)


class Mti300DriverNode(DeviceDriverNode):
    """
    The MTi-300 driver, a managed (lifecycle) node.

    :param port: an already open serial port (pyserial-like: read, write, in_waiting,
        close) for the first session; None opens the ``port`` parameter
    :param port_factory: ``factory(path, baudrate)`` returning an open port, used for every
        (re)connection; default :func:`open_serial_port`
    :param kwargs: forwarded to ``LifecycleNode`` (context, parameter_overrides,
        namespace...)
    """

    RELEASED = 'port closed'

    def __init__(self, port=None, port_factory: Optional[PortFactory] = None, **kwargs):
        super().__init__('mti300_driver', **kwargs)
        self._given_port = port
        self._factory = port_factory or open_serial_port
        self._port = None
        self._settings = DriverSettings()
        self._session = Session.DISCONNECTED
        self._handshake: Optional[Handshake] = None
        self._parser = XbusParser()
        self._estimator = StampEstimator(self._settings.baudrate,
                                         self._settings.use_sample_time_fine)
        self._plausibility = ImuPlausibility(PlausibilityLimits())
        self._reconfigure = False
        now = time.monotonic()
        self._next_connect_s = now
        self._backoff_s = 0.0
        self._last_frame_s = now
        self._last_counter: Optional[int] = None
        self._rate_window = (now, 0)
        self.measured_rate_hz = 0.0
        self.device_id: Optional[int] = None
        self.firmware: Optional[str] = None
        self.orientation_valid = False
        self.last_error = ''
        self.counters: Dict[str, int] = dict(
            imu_published=0, packet_gaps=0, packets_lost=0, reconnects=0, read_timeouts=0,
            device_errors=0, decode_errors=0, configuration_failures=0, invalid_orientation=0)
        self.last_device_error = ''
        self._ever_streamed = False          # an accepted sample since the process started
        self._device_fault = False           # the last handshake failed on a device fault
        self._last_accepted_s = 0.0          # monotonic time of the last published sample
        self._streaming = False              # an accepted sample since this connection
        self._period_start: Tuple[int, Dict[str, int]] = (0, {})   # frames, rejections
        # Filled-in Imu templates by (orientation, rates, acceleration) present, and the
        # reused imu/rpy message: rebuilt when frame_id or a stddev changes.
        self._templates: Dict[Tuple[bool, bool, bool], Imu] = {}
        self._rpy_msg = build_rpy(0.0, 0.0, 0.0, 0.0, self._settings.frame_id)
        # imu/rpy is for people and plots: skip the second publish while nobody listens
        # (checked once per diagnostics period, not per sample).
        self._rpy_wanted = True

        p = self.params = ParameterSet(self, on_change=self._apply)
        p.declare_table(TABLE)
        p.add_check(lambda v: rate_error(v['rate_hz']))
        p.add_check(lambda v: 'reconnect_backoff_min_s must not exceed reconnect_backoff_max_s'
                    if v['reconnect_backoff_min_s'] > v['reconnect_backoff_max_s'] else None)
        p.add_check(lambda v: link_error(v['rate_hz'], v['precision'], v['baudrate'],
                                         v['configure_device']))
        p.add_check(lambda v: frame_id_error(v['frame_id']))
        p.finish()

        # Linked: a caller in the process can take every published sample (connect), e.g.
        # scripts/fuzz_xbus.py's checker; and no DDS write while nobody reads /imu/data.
        self._imu_pub = create_linked_publisher(self, Imu, _IMU_TOPIC,
                                                qos_for(contract.IMU_DATA))
        self._rpy_pub = self.create_publisher(Vector3Stamped, _RPY_TOPIC,
                                              qos_for(contract.IMU_RPY))
        self._diagnostics = DiagnosticsPublisher(self)
        # The port is drained on the steady clock: with use_sim_time a slow simulated clock
        # must not slow the reads (the stamps still follow the node clock).
        self._poll_timer = self.create_timer(p.values['poll_period_s'], self._poll,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._poll_timer.cancel()              # configure starts it, cleanup stops it
        self._diag_timer = self.create_timer(p.values['diagnostics_period_s'],
                                             self.publish_diagnostics)
        self.start_managing(p.values['autostart'])

    # -- parameters ------------------------------------------------------------------------
    def _apply(self, values: Dict[str, object]) -> None:
        built = TABLE.build(values)
        settings: DriverSettings = built['driver']
        limits: PlausibilityLimits = built['plausibility']
        self._settings = settings
        self._templates.clear()                # frame_id or stddevs may have changed
        self._rpy_msg = build_rpy(0.0, 0.0, 0.0, 0.0, settings.frame_id)
        if self._estimator.baudrate != settings.baudrate:      # read-only: at start-up
            self._estimator = StampEstimator(settings.baudrate, settings.use_sample_time_fine)
        self._estimator.use_sample_time_fine = settings.use_sample_time_fine
        if self._plausibility.limits != limits:                # read-only: at start-up
            self._plausibility = ImuPlausibility(limits)
        # A live rate_hz or precision change reconfigures the device (on the next poll).
        if self._handshake is not None and \
                self._handshake.output_configuration != self.output_configuration():
            self._reconfigure = True

    def output_configuration(self) -> OutputConfiguration:
        """Return the output configuration the driver asks the device for."""
        return driver_output_configuration(self._settings.rate_hz,
                                           self._settings.precision_code)

    # -- the session -----------------------------------------------------------------------
    @property
    def session(self) -> Session:
        """Return the session state (disconnected, configuring or measuring)."""
        return self._session

    @property
    def settings(self) -> DriverSettings:
        """Return the settings in force (the parameters, less the plausibility limits)."""
        return self._settings

    @property
    def plausibility_limits(self) -> PlausibilityLimits:
        """Return the plausibility limits in force (read-only parameters)."""
        return self._plausibility.limits

    @property
    def plausibility_counters(self) -> Dict[str, int]:
        """Return a copy of the plausibility counters: each rule's rejections, accepted..."""
        return dict(self._plausibility.counters)

    # -- the lifecycle ---------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Open the port and start the handshake (its outcome goes to /diagnostics)."""
        reason = self._open(time.monotonic())
        if reason is None and self._port is None:
            reason = self.last_error                # the first write failed: _lost said why
        if reason is not None:
            self._close_port(log=False)
            self._session = Session.DISCONNECTED
            self.last_error = reason
            return self._configure_failed(reason)
        self._configure_error = ''
        self._backoff_s = 0.0
        self._managed = ManagedState.INACTIVE
        self._poll_timer.reset()
        self.get_logger().info(
            f'configured: {self._settings.port} open' + (
                ', configuring the device' if self._settings.configure_device
                else ' (configure_device false: reading what the device streams)'))
        return transition_result(True)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start publishing imu/data and imu/rpy."""
        self._managed = ManagedState.ACTIVE
        self.get_logger().info('active: publishing imu/data and imu/rpy')
        return transition_result(True)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop publishing; the port stays open, drained and checked."""
        self._managed = ManagedState.INACTIVE
        self.get_logger().info('inactive: not publishing')
        return transition_result(True)

    def _release(self, managed: ManagedState) -> None:
        self._poll_timer.cancel()
        self._close_port(log=True)
        self._managed = managed
        self._session = Session.DISCONNECTED
        self._handshake = None
        self._reconfigure = False
        self._streaming = False
        self.orientation_valid = False
        self._configure_error = ''
        self._device_fault = False

    def _close_port(self, log: bool) -> None:
        port, self._port = self._port, None
        if port is None:
            return
        try:
            port.close()
        except _PORT_ERRORS:
            return
        if log:
            self.get_logger().info(f'closed {self._settings.port}')

    # -- the session -----------------------------------------------------------------------
    def poll(self) -> None:
        """Drain the port once and step the session (the poll timer's work; configured only)."""
        self._poll()

    def _poll(self) -> None:
        if self._managed not in _CONFIGURED:
            return
        now = time.monotonic()
        if self._port is None:
            if now >= self._next_connect_s:
                self._connect(now)
            return
        self._drain(now)

    def _drain(self, now: float) -> None:
        try:
            data = self._port.read(max(1, self._port.in_waiting))
        except _PORT_ERRORS as exc:
            self._lost(f'read failed: {exc}', now)
            return
        try:
            if data:
                receive_s = self.get_clock().now().nanoseconds * 1e-9
                for msg in self._parser.feed(data):
                    self._on_message(msg, receive_s, now)
                    if self._port is None:
                        return
            if self._reconfigure and self._session is Session.MEASURING \
                    and self._settings.configure_device:
                self._start_handshake(now)
            if self._session is Session.CONFIGURING:
                self._send(self._handshake.poll(now), now)
            elif now - self._last_frame_s > self._settings.read_timeout_s:
                self.counters['read_timeouts'] += 1
                self._lost(f'no data for {self._settings.read_timeout_s} s', now)
        except XbusError as exc:
            self.counters['configuration_failures'] += 1
            # A device that answers with an error or applies another configuration is a
            # fault (ERROR); a device that does not answer yet is waited for (WARN).
            self._device_fault = isinstance(exc, (DeviceError, ConfigurationMismatchError))
            if self._device_fault:
                self.get_logger().error(f'device fault while configuring: {exc}',
                                        throttle_duration_sec=5.0)
            self._lost(f'configuration failed: {exc}', now)

    def _open(self, now: float) -> Optional[str]:
        """Open the port and start a session; return why it cannot be opened."""
        v = self._settings
        self._device_fault = False
        try:
            if self._given_port is not None:
                port, self._given_port = self._given_port, None
            else:
                port = self._factory(v.port, v.baudrate)
        except _PORT_ERRORS as exc:
            return f'cannot open {v.port}: {exc}'
        self._port = port
        self._parser.reset()
        self._estimator.reset()
        self._plausibility.reset()
        self._streaming = False
        self._last_counter = None
        self._last_frame_s = now
        if v.configure_device:
            self._start_handshake(now)
        else:
            self._session = Session.MEASURING
        return None

    def _connect(self, now: float) -> None:
        """Reopen the port after a loss (configured states only)."""
        reason = self._open(now)
        if reason is not None:
            self._schedule_retry(reason, now)
            return
        self.counters['reconnects'] += 1
        self.get_logger().info(f'reconnected to {self._settings.port}')

    def _start_handshake(self, now: float) -> None:
        self._reconfigure = False
        self._handshake = Handshake(self.output_configuration(), resend_s=_RESEND_S,
                                    step_timeout_s=self._settings.configure_timeout_s)
        self._session = Session.CONFIGURING
        self._send(self._handshake.start(now), now)

    def _send(self, data: bytes, now: float) -> None:
        if not data or self._port is None:
            return
        try:
            self._port.write(data)
        except _PORT_ERRORS as exc:
            self._lost(f'write failed: {exc}', now)

    def _schedule_retry(self, reason: str, now: float) -> None:
        v = self._settings
        self._backoff_s = min(v.reconnect_backoff_max_s,
                              max(v.reconnect_backoff_min_s, 2.0 * self._backoff_s))
        self._next_connect_s = now + self._backoff_s
        self.last_error = reason
        self.get_logger().warning(f'{reason}; retrying in {self._backoff_s:.2f} s',
                                  throttle_duration_sec=5.0)

    def _lost(self, reason: str, now: float) -> None:
        self._close_port(log=False)
        self._session = Session.DISCONNECTED
        self.orientation_valid = False
        if self._streaming:
            # Only a stream that was flowing is an ERROR; waiting for a device is not.
            self.get_logger().error(f'IMU stream stopped: {reason}')
        self._streaming = False
        if self._managed in _CONFIGURED:
            self._schedule_retry(reason, now)     # reconnect by itself
        else:
            self.last_error = reason              # configure fails with this reason

    def _on_message(self, msg: Message, receive_s: float, now: float) -> None:
        if msg.mid == MID_ERROR:
            code = msg.payload[0] if msg.payload else 0
            self.counters['device_errors'] += 1
            self.last_device_error = f'0x{code:02X} {error_name(code)}'
            self.get_logger().warning(f'device error {self.last_device_error}',
                                      throttle_duration_sec=5.0)
        if self._session is Session.CONFIGURING:
            self._send(self._handshake.handle(msg, now), now)
            if self._handshake.done:
                self._configured(now)
            return
        if msg.mid == MID_MTDATA2:
            self._last_frame_s = now
            self._publish(msg, receive_s, now)
        elif msg.mid == MID_WAKEUP:
            self._plausibility.reset()        # a restarted filter: confirm its first sample
            if self._settings.configure_device:
                self.get_logger().warning('device restarted (WakeUp): reconfiguring')
                self._start_handshake(now)

    def _configured(self, now: float) -> None:
        hs = self._handshake
        self._session = Session.MEASURING
        self._device_fault = False
        self._last_frame_s = now
        self._backoff_s = 0.0
        self._last_counter = None
        if hs.device_id is not None:
            self.device_id = hs.device_id
        if hs.firmware is not None:
            self.firmware = hs.firmware
        self.get_logger().info(
            f'MTi device 0x{self.device_id or 0:08X}, firmware {self.firmware}, '
            f'streaming at {self._settings.rate_hz} Hz')

    # -- data ------------------------------------------------------------------------------
    def _publish(self, msg: Message, receive_s: float, now: float) -> None:
        try:
            packet = decode_mtdata2(msg.payload)
        except XbusError as exc:
            self.counters['decode_errors'] += 1
            self.get_logger().warning(f'bad MTData2: {exc}', throttle_duration_sec=5.0)
            return
        # The last byte we read arrived at receive_s; this frame ended earlier on the wire.
        trailing = self._parser.bytes_in - msg.end
        end_s = receive_s - wire_time_s(trailing, self._settings.baudrate)
        if packet.quaternion is not None or packet.rotation_matrix is not None \
                or packet.euler_deg is not None:
            if not packet.orientation_valid:
                self.counters['invalid_orientation'] += 1
        # Plausibility ages from the monotonic time of the read: not from the payload (it
        # may be the corrupted part), nor from the wire-time correction (a long corrupt
        # candidate held in the parser would make a frame look old and loosen the limit).
        verdict = self._plausibility.check(packet, now)
        if not verdict.accepted:
            self._rejected(verdict.rule, verdict.detail)
            return
        values = verdict.values
        # Gaps are counted on accepted packets: a rejected packet is lost to the user, and
        # its counter may be the corrupted part.
        self._count_gap(packet.packet_counter)
        stamp_s = self._estimator.stamp(end_s, msg.size, packet.sample_time_fine)
        try:
            stamp = time_from_seconds(stamp_s)
        except ContractError as exc:
            self.counters['decode_errors'] += 1
            self.get_logger().warning(f'cannot stamp sample: {exc}', throttle_duration_sec=5.0)
            return
        quaternion = values.orientation
        rates = values.rate_of_turn_rad_per_s
        accel = values.acceleration_m_per_s2
        valid = quaternion is not None
        self.orientation_valid = valid
        if not self._streaming:
            self.get_logger().info('first plausible IMU sample')
        self._streaming = self._ever_streamed = True
        self._last_accepted_s = time.monotonic()
        # Inactive, the samples are checked (the plausibility history stays current for the
        # first one published after activate) but not published.
        if self._managed is not ManagedState.ACTIVE:
            return
        # Filled-in templates built by build_imu: constructing an Imu (covariance arrays)
        # per sample is most of the per-frame cost at 400 Hz.
        imu = self._imu_template(valid, rates is not None, accel is not None)
        imu.header.stamp = stamp
        if valid:
            o = imu.orientation
            o.w, o.x, o.y, o.z = quaternion
        if rates is not None:
            w = imu.angular_velocity
            w.x, w.y, w.z = rates
        if accel is not None:
            a = imu.linear_acceleration
            a.x, a.y, a.z = accel
        self._imu_pub.publish(imu)
        self.counters['imu_published'] += 1
        if valid and self._rpy_wanted:
            rpy = self._rpy_msg
            rpy.header.stamp = stamp
            r = rpy.vector
            r.x, r.y, r.z = quaternion_to_rpy(*quaternion)
            self._rpy_pub.publish(rpy)

    def _rejected(self, rule: Optional[str], detail: str) -> None:
        if rule == 'start':
            return                 # the first sample waits for the next to confirm it
        if rule == 'no_valid_field':
            self.get_logger().info('packet without a valid orientation, rate or acceleration '
                                   'not published', throttle_duration_sec=10.0)
            return
        self.get_logger().warning(f'implausible IMU sample rejected ({rule}): {detail}',
                                  throttle_duration_sec=2.0)

    def _imu_template(self, orientation: bool, rates: bool, accel: bool) -> Imu:
        key = (orientation, rates, accel)
        imu = self._templates.get(key)
        if imu is None:
            v = self._settings
            imu = build_imu(0.0, (1.0, 0.0, 0.0, 0.0) if orientation else None,
                            (0.0, 0.0, 0.0) if rates else None,
                            (0.0, 0.0, 0.0) if accel else None, frame_id=v.frame_id,
                            orientation_stddev_rad=v.orientation_stddev_rad,
                            angular_velocity_stddev_rad_per_s=v.angular_velocity_stddev_rad_per_s,
                            linear_acceleration_stddev_m_per_s2=(
                                v.linear_acceleration_stddev_m_per_s2))
            self._templates[key] = imu
        return imu

    def _count_gap(self, counter: Optional[int]) -> None:
        if counter is None:
            return
        if self._last_counter is not None:
            missing = (counter - self._last_counter - 1) & 0xFFFF
            if missing:
                self.counters['packet_gaps'] += 1
                self.counters['packets_lost'] += missing
        self._last_counter = counter

    # -- diagnostics -----------------------------------------------------------------------
    def diagnostics_values(self) -> Dict[str, object]:
        """Return the key/values this node publishes in /diagnostics."""
        v = self._settings
        now = time.monotonic()
        start, count = self._rate_window
        if now > start:
            self.measured_rate_hz = (self.counters['imu_published'] - count) / (now - start)
        self._rate_window = (now, self.counters['imu_published'])
        values: Dict[str, object] = dict(
            lifecycle=self._managed.value, session=self._session.value, port=v.port,
            baudrate=v.baudrate,
            device_id='' if self.device_id is None else f'0x{self.device_id:08X}',
            firmware=self.firmware or '', rate_hz=v.rate_hz,
            measured_rate_hz=f'{self.measured_rate_hz:.1f}',
            orientation_valid=self.orientation_valid, frames=self._parser.frames,
            checksum_failures=self._parser.checksum_failures, resyncs=self._parser.resyncs)
        values.update(self.counters)
        checks = self._plausibility.counters
        values.update({f'rejected_{rule}': checks[rule] for rule in RULES})
        values.update(rejected=self.rejections(), confirmed_steps=checks['confirmed_steps'],
                      last_rejection=self._plausibility.last_rejection)
        values.update(last_device_error=self.last_device_error, last_error=self.last_error)
        return values

    def rejections(self) -> int:
        """Return the samples rejected as implausible so far (every rule but ``start``)."""
        checks = self._plausibility.counters
        return sum(checks[rule] for rule in RULES if rule not in _NOT_IMPLAUSIBLE)

    def _status(self, new: Dict[str, int], accepted: int, new_frames: bool
                ) -> Tuple[bool, bool, str]:
        """Return (fault, degraded, message) of this period for ``diagnostic_level``."""
        rules = ', '.join(f'{rule} ({n})' for rule, n in sorted(new.items()))
        v = self._settings
        silent_s = max(v.read_timeout_s, 3.0 / v.rate_hz)
        if self._managed is ManagedState.FINALIZED:
            return False, True, 'finalized (shut down): port closed, not publishing'
        if self._managed is ManagedState.UNCONFIGURED:
            return self._unconfigured_status()
        if self._session is Session.DISCONNECTED:
            # A fault only for a stream that was flowing or a device that refused; before
            # that we wait for the device.
            if self._ever_streamed:
                return True, False, f'IMU stream lost: {self.last_error}'
            if self._device_fault:
                return True, False, f'device fault: {self.last_error}'
            return False, True, f'waiting for the device: {self.last_error}'
        if self._session is Session.CONFIGURING:
            return False, True, 'configuring the device'
        if new and not accepted and new_frames:
            return True, False, f'every sample implausible: {rules}'
        if self._streaming and time.monotonic() - self._last_accepted_s > silent_s:
            return True, False, f'no plausible IMU sample for {silent_s:.2f} s'
        if not self._streaming:
            return False, True, 'waiting for the first sample'
        if new:
            return False, True, f'implausible samples rejected: {rules}'
        if not self.orientation_valid:
            return False, True, 'orientation not valid (status bit 1 clear)'
        if self._managed is ManagedState.INACTIVE:
            return False, True, 'inactive: the device streams, nothing published'
        return False, False, 'streaming'

    def _unconfigured_status(self) -> Tuple[bool, bool, str]:
        """Return (fault, degraded, message) while unconfigured (the port is closed)."""
        if self.autostarting:
            if self._configure_error:
                return False, True, f'waiting for the device: {self._configure_error}'
            return False, True, 'waiting for the device: starting'
        if self._configure_error:
            return False, True, f'unconfigured: configure failed: {self._configure_error}'
        return False, True, 'unconfigured: waiting for configure (lifecycle services)'

    def publish_diagnostics(self) -> None:
        """Publish one DiagnosticStatus on /diagnostics."""
        self._rpy_wanted = self._rpy_pub.get_subscription_count() > 0
        values = self.diagnostics_values()
        checks = self._plausibility.counters
        frames0, rejected0 = self._period_start
        frames = self._parser.frames
        new = {rule: checks[rule] - rejected0.get(rule, 0) for rule in RULES
               if rule not in _NOT_IMPLAUSIBLE}
        new = {rule: n for rule, n in new.items() if n > 0}
        accepted = checks['accepted'] - rejected0.get('accepted', 0)
        self._period_start = (frames, dict(checks))
        fault, degraded, message = self._status(new, accepted, frames > frames0)
        hardware = str(values['device_id'] or self._settings.port)
        self._diagnostics.publish([build_diagnostic_status(
            f'{self.get_name()}: MTi-300 IMU', diagnostic_level(fault, degraded), message,
            values, hardware_id=hardware)])

    def destroy_node(self) -> None:
        """Close the port, then destroy the node."""
        self._close_port(log=True)
        super().destroy_node()


def main(args=None) -> int:
    """Run the mti300_driver node."""
    return run_node(Mti300DriverNode, args=args)


if __name__ == '__main__':
    sys.exit(main())
