"""
ROS 2 node ``posture_planner``: /imu/data and /posture/reference in, /legs/force_desired out.

A thin wrapper around :class:`bitnaza_posture.planner.PosturePlanner`. One F* message is
published per /legs/force sample (the force-loop rate, stamped with that sample's stamp); a
timer at ``rate_hz`` publishes instead when no force sample arrived for
``force_stream_timeout_s``. Planner times are receipt times on the node's clock.

Every /imu/data sample passes :class:`bitnaza_posture.imu_check.ImuPlausibility` first:
acceleration or rates outside the MTi-300's ranges and single-sample spikes are rejected
(counted per rule); a quasi-static disagreement between the orientation and the
accelerometer's gravity direction is an ERROR and marks the IMU implausible. What happens
while the IMU is lost (stale), implausible or (with ``stop_legs``) not there yet is the
``imu_fault_policy``: ``hold_static`` (default) holds the static share m*g/6 with an ERROR;
``stop_legs`` publishes no /legs/force_desired at all, so that every force controller's
desired-force watchdog holds zero velocity within its ``watchdog_timeout_s``.
"""
import enum
import math
import sys
from typing import Dict, Optional, Tuple

from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from bitnaza_msgs_py import contract, messages, robot
from bitnaza_msgs_py.in_process import create_joint_state_subscription, create_linked_publisher
from bitnaza_msgs_py.messages import diagnostic_level, Level
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.parameter_table import Param, ParameterTable
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.imu_check import ImuCheckConfig, ImuPlausibility, RULES as IMU_RULES
from bitnaza_posture.planner import euler_rates, LAWS, PlannerConfig, PlannerStatus, \
    PosturePlanner, vertical_acceleration_m_per_s2

MAX_REFERENCE_RAD = 0.3
# Hard limit of the IMU timeout: it cannot be loosened live beyond this.
IMU_TIMEOUT_RANGE_S = (0.01, 0.5)


class ImuFaultPolicy(str, enum.Enum):
    """What the planner does while the IMU is lost, implausible or not there yet."""

    HOLD_STATIC = 'hold_static'     # the static share m*g/6, with an ERROR
    STOP_LEGS = 'stop_legs'         # no /legs/force_desired: the controllers hold zero


class ImuState(str, enum.Enum):
    """The IMU as the planner sees it."""

    WAITING = 'waiting'             # no sample yet
    OK = 'ok'
    STALE = 'stale'                 # older than imu_timeout_s
    IMPLAUSIBLE = 'implausible'     # orientation and accelerometer disagree

    @property
    def usable(self) -> bool:
        """Return whether the planner may act on the IMU."""
        return self is ImuState.OK


def imu_state(status: PlannerStatus) -> ImuState:
    """Return the IMU state of a planner status."""
    if status.imu_fault is not None:
        return ImuState.IMPLAUSIBLE
    if not status.imu_received:
        return ImuState.WAITING
    return ImuState.OK if status.imu_fresh else ImuState.STALE


_I = 'imu_check.'
# The node's parameters: the planner's from PlannerConfig, the IMU check's from
# ImuCheckConfig, and the node's own (reference, fault policy, rates).
TABLE = ParameterTable({'planner': PlannerConfig(), 'imu_check': ImuCheckConfig()}, [
    Param('law', 'posture law: virtual_model (erratum 10) or paper (eq. (6), K_P = 0, '
          'drifts)', field='planner.law', choices=LAWS),
    Param('gains.kp_roll', 'roll stiffness K_P (omega_n^2)', '1/s^2', 0.0, 2500.0,
          field='planner.kp_roll'),
    Param('gains.kd_roll', 'roll damping K_D (2 zeta omega_n)', '1/s', 0.0, 200.0,
          field='planner.kd_roll'),
    Param('gains.kp_pitch', 'pitch stiffness K_P (omega_n^2)', '1/s^2', 0.0, 2500.0,
          field='planner.kp_pitch'),
    Param('gains.kd_pitch', 'pitch damping K_D (2 zeta omega_n)', '1/s', 0.0, 200.0,
          field='planner.kd_pitch'),
    Param('gains.kd_heave', 'heave damping on the leaky vertical velocity', '1/s', 0.0, 50.0,
          field='planner.kd_heave'),
    Param('heave.leak_time_s', 'time constant of the leaky integral of the vertical '
          'acceleration', 's', 0.01, 100.0, field='planner.heave_leak_time_s'),
    Param('reference.roll_rad', 'reference roll', 'rad', -MAX_REFERENCE_RAD,
          MAX_REFERENCE_RAD, default=0.0),
    Param('reference.pitch_rad', 'reference pitch', 'rad', -MAX_REFERENCE_RAD,
          MAX_REFERENCE_RAD, default=0.0),
    Param('mass_kg', 'body mass (box inertia from it)', 'kg', 1.0, 2000.0, open_low=True,
          field='planner.mass_kg'),
    Param('force_min_n', 'lowest desired leg force (a wheel cannot pull)', 'N', 0.0, 5000.0,
          open_low=True, field='planner.force_min_n'),
    Param('force_max_n', 'highest desired leg force (at most the load cells rated range)',
          'N', 1.0, robot.FORCE_SENSOR_RANGE_N[1], field='planner.force_max_n'),
    Param('force_rate_limit_n_per_s', 'largest |dF*/dt| per leg (the funnel feasibility '
          'bound)', 'N/s', 1.0, 100000.0, field='planner.force_rate_limit_n_per_s'),
    Param('filter_time_constant_s', 'first-order filter of F* before the rate limit, 0 = off',
          's', 0.0, 5.0, field='planner.filter_time_constant_s'),
    Param('imu_timeout_s', 'IMU age beyond which the IMU is lost and imu_fault_policy '
          f'applies (safety limit: hard maximum {IMU_TIMEOUT_RANGE_S[1]} s)', 's',
          *IMU_TIMEOUT_RANGE_S, field='planner.imu_timeout_s'),
    Param('imu_fault_policy', 'what the planner does while the IMU is lost or implausible: '
          'hold_static (static share m*g/6, ERROR) or stop_legs (no /legs/force_desired: the '
          'controllers hold zero velocity; also before the first IMU sample)',
          default=ImuFaultPolicy.HOLD_STATIC.value,
          choices=tuple(p.value for p in ImuFaultPolicy)),
    Param(_I + 'spike_acceleration_m_per_s2', 'largest acceleration jump between two IMU '
          'samples (else a spike)', 'm/s^2', 1.0, 2.0 * robot.IMU_ACCELERATION_RANGE_M_PER_S2,
          field='imu_check.spike_acceleration_m_per_s2'),
    Param(_I + 'spike_rate_rad_per_s', 'largest rate jump between two IMU samples', 'rad/s',
          0.1, 2.0 * robot.IMU_ANGULAR_RATE_RANGE_RAD_PER_S,
          field='imu_check.spike_rate_rad_per_s'),
    Param(_I + 'spike_angle_rad', 'largest roll or pitch jump between two IMU samples', 'rad',
          0.01, 1.0, field='imu_check.spike_angle_rad'),
    Param(_I + 'quasi_static_accel_m_per_s2', 'quasi-static when ||a| - g| is below this',
          'm/s^2', 0.01, 5.0, field='imu_check.quasi_static_accel_m_per_s2'),
    Param(_I + 'quasi_static_rate_rad_per_s', 'quasi-static when every |rate| is below this',
          'rad/s', 0.001, 2.0, field='imu_check.quasi_static_rate_rad_per_s'),
    Param(_I + 'gravity_angle_max_rad', 'largest angle between the orientation and the '
          'accelerometer gravity direction while quasi-static (beyond: ERROR, IMU '
          'implausible)', 'rad', 0.005, 0.5, field='imu_check.gravity_angle_max_rad'),
    Param(_I + 'gravity_samples', 'consecutive quasi-static samples that set or clear the '
          'gravity_mismatch fault', '', 1, 1000, field='imu_check.gravity_samples'),
    Param('rate_hz', 'fallback publication rate without a force stream', 'Hz', 1.0, 1000.0,
          default=100.0),
    Param('force_stream_timeout_s', 'force-stream silence before the timer publishes', 's',
          0.001, 10.0, default=0.1),
    Param('diagnostics_period_s', 'period of /diagnostics', 's', 0.05, 60.0, default=1.0),
    Param('rod_centering.gain_per_s2', 'heave stiffness that steers the mean rod extension '
          'back to the working extension (0 = off)', '1/s^2', 0.0, 100.0,
          field='planner.rod_centering_gain_per_s2'),
    Param('rod_centering.damping_per_s', 'damping on the mean rod velocity', '1/s', 0.0,
          100.0, field='planner.rod_centering_damping_per_s'),
    Param('rod_centering.working_extension_m', 'rod extension to centre on', 'm', 0.0, 1.0,
          field='planner.working_extension_m'),
    Param('rod_centering.timeout_s', 'rod state age beyond which the centring is off', 's',
          0.01, 10.0, field='planner.rod_timeout_s'),
])


class PosturePlannerNode(Node):
    """Plans the six desired leg forces from the IMU posture."""

    def __init__(self, **kwargs):
        super().__init__('posture_planner', **kwargs)
        self._planner = PosturePlanner(PlannerConfig())
        self._imu_check = ImuPlausibility(ImuCheckConfig())
        self._policy = ImuFaultPolicy.HOLD_STATIC
        self._force_stream_timeout_s = 0.0
        self._last_force_t: Optional[float] = None
        self._last_level: Optional[Level] = None
        self._applied: Dict[str, object] = {'reference': None, 'periods': None}
        self._timer = None
        self._diag_timer = None
        self.published_count = 0
        self.withheld_count = 0
        self.imu_rejected: Dict[str, int] = {rule: 0 for rule in IMU_RULES}
        self.params = ParameterSet(self, on_change=self._apply)
        self.params.declare_table(TABLE)
        self.params.add_check(self._cross_check)
        # The loop's topics in their wire form: no message object per sample (in_process).
        self._rod_sub = create_joint_state_subscription(
            self, contract.LEGS_CYLINDER_STATE.name, self._on_cylinder_state,
            qos_for(contract.LEGS_CYLINDER_STATE),
            lambda exc: self._ignore('cylinder state', exc, 5.0))
        self._imu_sub = self.create_subscription(Imu, contract.IMU_DATA.name, self._on_imu,
                                                 qos_for(contract.IMU_DATA))
        self._force_sub = create_joint_state_subscription(
            self, contract.LEGS_FORCE.name, self._on_force, qos_for(contract.LEGS_FORCE),
            lambda exc: self._ignore('/legs/force sample', exc, 1.0))
        self._ref_sub = self.create_subscription(Vector3Stamped,
                                                 contract.POSTURE_REFERENCE.name,
                                                 self._on_reference,
                                                 qos_for(contract.POSTURE_REFERENCE))
        self._pub = create_linked_publisher(self, JointState, contract.LEGS_FORCE_DESIRED.name,
                                            qos_for(contract.LEGS_FORCE_DESIRED))
        self._diagnostics = DiagnosticsPublisher(self)
        self.params.finish()

    # -- public state --------------------------------------------------------------------
    @property
    def planner(self) -> PosturePlanner:
        """Return the core PosturePlanner (for tests and tools)."""
        return self._planner

    @property
    def imu_fault_policy(self) -> ImuFaultPolicy:
        """Return the IMU fault policy in use."""
        return self._policy

    @property
    def imu_state(self) -> ImuState:
        """Return the IMU state now."""
        return imu_state(self._planner.status(self._now_s()))

    # -- parameters ----------------------------------------------------------------------
    def _cross_check(self, values: Dict[str, object]) -> Optional[str]:
        """Return why a would-be parameter set is rejected (None: accepted); never raises."""
        try:
            built = TABLE.build(values)
            built['planner'].validate()
            built['imu_check'].validate()
        except (TypeError, ValueError, ArithmeticError) as exc:
            return str(exc)
        return None

    def _apply(self, values: Dict[str, object]) -> None:
        built = TABLE.build(values)
        self._planner.configure(built['planner'])
        self._imu_check.configure(built['imu_check'])
        self._policy = ImuFaultPolicy(values['imu_fault_policy'])
        self._force_stream_timeout_s = values['force_stream_timeout_s']
        # The latest of parameter and topic wins: re-apply only a changed parameter.
        reference = (values['reference.roll_rad'], values['reference.pitch_rad'])
        if reference != self._applied['reference']:
            self._planner.set_reference(*reference)
        periods = (1.0 / values['rate_hz'], values['diagnostics_period_s'])
        if periods != self._applied['periods']:
            for timer in (self._timer, self._diag_timer):
                if timer is not None:
                    self.destroy_timer(timer)
            self._timer = self.create_timer(periods[0], self._on_timer)
            self._diag_timer = self.create_timer(periods[1], self._publish_diagnostics)
        self._applied = {'reference': reference, 'periods': periods}

    # -- callbacks -----------------------------------------------------------------------
    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _ignore(self, what: str, exc: Exception, throttle_s: float) -> None:
        self.get_logger().warning(f'ignoring {what}: {exc}', throttle_duration_sec=throttle_s)

    def _on_cylinder_state(self, msg: JointState) -> None:
        try:
            extension = messages.joint_values(msg, 'position')
            velocity = messages.joint_values(msg, 'velocity')
            self._planner.update_rods(self._now_s(), extension, velocity)
        except ValueError as exc:     # ContractError is a ValueError
            self._ignore('cylinder state', exc, 5.0)

    def _on_imu(self, msg: Imu) -> None:
        try:
            sample = messages.parse_imu(msg)
            if not sample.orientation_valid:
                raise messages.ContractError('Imu orientation marked absent')
            rates = sample.angular_velocity_rad_per_s
            has_accel = msg.linear_acceleration_covariance[0] >= 0.0
            verdict = self._imu_check.check(
                sample.roll_rad, sample.pitch_rad, rates,
                sample.linear_acceleration_m_per_s2 if has_accel else None)
            if not verdict.accepted:
                self.imu_rejected[verdict.rule] += 1
                if verdict.rule == 'gravity_mismatch':
                    self._planner.set_imu_fault(f'gravity_mismatch: {verdict.detail}')
                    self._update_level()
                self.get_logger().warning(f'/imu/data sample rejected ({verdict.rule}): '
                                          f'{verdict.detail}', throttle_duration_sec=1.0)
                return
            roll_rate, pitch_rate = self._euler_rates(sample.roll_rad, sample.pitch_rad, rates)
            accel = None
            if has_accel:
                accel = vertical_acceleration_m_per_s2(sample.roll_rad, sample.pitch_rad,
                                                       sample.linear_acceleration_m_per_s2)
            self._planner.update_imu(self._now_s(), sample.roll_rad, sample.pitch_rad,
                                     roll_rate, pitch_rate, accel)
            self._planner.set_imu_fault(None)
        except ValueError as exc:      # ContractError is a ValueError
            self.get_logger().warning(f'ignoring /imu/data sample: {exc}',
                                      throttle_duration_sec=1.0)
            return
        self._update_level()

    @staticmethod
    def _euler_rates(roll: float, pitch: float, body_rates) -> tuple:
        """Return (roll', pitch') from body rates p, q, r (the inverse of W)."""
        return euler_rates(roll, pitch, body_rates)

    def _on_force(self, msg: JointState) -> None:
        try:
            messages.parse_leg_forces(msg)    # names and lengths; NaN efforts are allowed
        except messages.ContractError as exc:
            self._ignore('/legs/force sample', exc, 1.0)
            return
        self._last_force_t = self._now_s()
        self._publish(msg.header.stamp)

    def _on_timer(self) -> None:
        now = self._now_s()
        if self._last_force_t is None or now - self._last_force_t > self._force_stream_timeout_s:
            self._publish(self.get_clock().now().to_msg())

    def _on_reference(self, msg: Vector3Stamped) -> None:
        roll, pitch = msg.vector.x, msg.vector.y
        if not (math.isfinite(roll) and math.isfinite(pitch)) or \
                abs(roll) > MAX_REFERENCE_RAD or abs(pitch) > MAX_REFERENCE_RAD:
            self.get_logger().warning(
                f'ignoring /posture/reference ({roll}, {pitch}): needs finite |angle| <= '
                f'{MAX_REFERENCE_RAD} rad', throttle_duration_sec=1.0)
            return
        if msg.vector.z != 0.0:
            self.get_logger().warning('/posture/reference z (heave offset) is not used: no '
                                      'height is measured', throttle_duration_sec=10.0)
        self._planner.set_reference(roll, pitch)

    # -- output --------------------------------------------------------------------------
    def _publish(self, stamp) -> None:
        now = self._now_s()
        forces = self._planner.desired_forces(now)     # keeps the rate limit's state
        if self._policy is ImuFaultPolicy.STOP_LEGS \
                and not imu_state(self._planner.status(now)).usable:
            # No F* at all: every controller's desired-force watchdog holds zero velocity.
            self.withheld_count += 1
            self._update_level()
            return
        config = self._planner.config
        low, high = config.force_min_n, config.force_max_n
        if not all(math.isfinite(f) and low <= f <= high for f in forces):
            self.withheld_count += 1        # the core guarantees this; never publish it
            return
        self._pub.publish(messages.leg_forces_sample(stamp, forces))
        self.published_count += 1
        self._update_level()

    def _level(self) -> Tuple[Level, str, PlannerStatus]:
        status = self._planner.status(self._now_s())
        state = imu_state(status)
        action = ('legs stopped (no /legs/force_desired published)'
                  if self._policy is ImuFaultPolicy.STOP_LEGS
                  else 'holding the static share m*g/6')
        unreachable = status.residual_norm > 1.0 or bool(status.saturated_legs)
        level = diagnostic_level(fault=state in (ImuState.IMPLAUSIBLE, ImuState.STALE),
                                 degraded=state is ImuState.WAITING or unreachable)
        if state is ImuState.IMPLAUSIBLE:
            message = f'IMU implausible ({status.imu_fault}): {action}'
        elif state is ImuState.WAITING:
            message = f'waiting for /imu/data: {action}'
        elif state is ImuState.STALE:
            message = f'IMU stale: {action}'
        elif unreachable:
            message = 'demanded wrench not reachable within the force limits'
        else:
            message = f'planning ({status.law})'
        return level, message, status

    def _update_level(self) -> None:
        level = self._level()[0]
        if level != self._last_level:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        level, message, status = self._level()
        if level != self._last_level:
            if level is Level.ERROR:
                self.get_logger().error(message)
            elif level is Level.WARN and not status.imu_received:
                self.get_logger().info(message)       # start-up: quiet, not an error
            elif level is Level.WARN:
                self.get_logger().warning(message)
        self._last_level = level
        values = {'law': status.law, 'imu_fresh': status.imu_fresh,
                  'imu_state': imu_state(status).value,
                  'residual_norm': f'{status.residual_norm:.3f}',
                  'saturated_legs': status.saturated_legs,
                  'rate_limited': status.rate_limited,
                  'reference_roll_rad': f'{self._planner.reference[0]:.4f}',
                  'reference_pitch_rad': f'{self._planner.reference[1]:.4f}',
                  'force_sum_n': f'{float(status.output_n.sum()):.1f}',
                  'imu_fault_policy': self._policy.value,
                  'imu_fault': status.imu_fault or '',
                  'numeric_faults': status.numeric_faults,
                  'published': self.published_count, 'withheld': self.withheld_count}
        values.update({f'rejected.{rule}': n for rule, n in self.imu_rejected.items()})
        self._diagnostics.publish([messages.build_diagnostic_status(
            f'{self.get_name()}', level, message, values)])


def main(args=None) -> int:
    """Run the posture planner."""
    return run_node(PosturePlannerNode, args=args, executor_kind='auto')


if __name__ == '__main__':
    sys.exit(main())
