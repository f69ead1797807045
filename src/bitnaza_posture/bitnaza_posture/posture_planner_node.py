"""
ROS 2 node ``posture_planner``: /imu/data and /posture/reference in, /legs/force_desired out.

A thin wrapper around :class:`bitnaza_posture.planner.PosturePlanner`. One F* message is
published per /legs/force sample (the force-loop rate, stamped with that sample's stamp); a
timer at ``rate_hz`` publishes instead when no force sample arrived for
``force_stream_timeout_s``. Planner times are receipt times on the node's clock.
"""
import math
from typing import Dict, Optional

from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from bitnaza_msgs_py import contract, messages, robot
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet, run_node
from bitnaza_msgs_py.qos import qos_for
from bitnaza_posture.planner import LAWS, PlannerConfig, PosturePlanner, \
    vertical_acceleration_m_per_s2

MAX_REFERENCE_RAD = 0.3


class PosturePlannerNode(Node):
    """Plans the six desired leg forces from the IMU posture."""

    def __init__(self, **kwargs):
        super().__init__('posture_planner', **kwargs)
        self._planner: Optional[PosturePlanner] = None
        self._last_force_t: Optional[float] = None
        self._last_level = ''
        self._applied: Dict[str, object] = {'reference': None, 'periods': None}
        self.published_count = 0
        self.params = ParameterSet(self, on_change=self._apply)
        p = self.params
        p.declare_string('law', 'virtual_model', 'posture law: virtual_model (erratum 10) '
                         'or paper (eq. (6), K_P = 0, drifts)', choices=list(LAWS))
        for axis in ('roll', 'pitch'):
            p.declare_float(f'gains.kp_{axis}', 400.0, f'{axis} stiffness K_P (omega_n^2)',
                            '1/s^2', 0.0, 2500.0)
            p.declare_float(f'gains.kd_{axis}', 32.0, f'{axis} damping K_D (2 zeta omega_n)',
                            '1/s', 0.0, 200.0)
        p.declare_float('gains.kd_heave', 2.0, 'heave damping on the leaky vertical velocity',
                        '1/s', 0.0, 50.0)
        p.declare_float('heave.leak_time_s', 1.0, 'time constant of the leaky integral of '
                        'the vertical acceleration', 's', 0.01, 100.0)
        p.declare_float('reference.roll_rad', 0.0, 'reference roll', 'rad',
                        -MAX_REFERENCE_RAD, MAX_REFERENCE_RAD)
        p.declare_float('reference.pitch_rad', 0.0, 'reference pitch', 'rad',
                        -MAX_REFERENCE_RAD, MAX_REFERENCE_RAD)
        p.declare_float('mass_kg', robot.BODY_MASS_KG, 'body mass (box inertia from it)', 'kg',
                        1.0, 2000.0, open_low=True)
        p.declare_float('force_min_n', 100.0, 'lowest desired leg force (a wheel cannot '
                        'pull)', 'N', 0.0, 5000.0, open_low=True)
        p.declare_float('force_max_n', 3000.0, 'highest desired leg force', 'N', 1.0, 20000.0)
        p.declare_float('force_rate_limit_n_per_s', 2000.0, 'largest |dF*/dt| per leg (the '
                        'funnel feasibility bound)', 'N/s', 1.0, 100000.0)
        p.declare_float('filter_time_constant_s', 0.0, 'first-order filter of F* before the '
                        'rate limit, 0 = off', 's', 0.0, 5.0)
        p.declare_float('imu_timeout_s', 0.25, 'IMU age beyond which the static share is '
                        'held', 's', 0.01, 10.0)
        p.declare_float('rate_hz', 100.0, 'fallback publication rate without a force stream',
                        'Hz', 1.0, 1000.0)
        p.declare_float('force_stream_timeout_s', 0.1, 'force-stream silence before the '
                        'timer publishes', 's', 0.001, 10.0)
        p.declare_float('diagnostics_period_s', 1.0, 'period of /diagnostics', 's', 0.05,
                        60.0)
        p.declare_float('rod_centering.gain_per_s2', 4.0, 'heave stiffness that steers the '
                        'mean rod extension back to the working extension (0 = off)',
                        '1/s^2', 0.0, 100.0)
        p.declare_float('rod_centering.damping_per_s', 2.8, 'damping on the mean rod velocity',
                        '1/s', 0.0, 100.0)
        p.declare_float('rod_centering.working_extension_m', robot.WORKING_EXTENSION_M,
                        'rod extension to centre on', 'm', 0.0, 1.0)
        p.declare_float('rod_centering.timeout_s', 0.25, 'rod state age beyond which the '
                        'centring is off', 's', 0.01, 10.0)
        p.add_check(self._cross_check)
        self._rod_sub = self.create_subscription(JointState, contract.LEGS_CYLINDER_STATE.name,
                                                 self._on_cylinder_state,
                                                 qos_for(contract.LEGS_CYLINDER_STATE))
        self._imu_sub = self.create_subscription(Imu, contract.IMU_DATA.name, self._on_imu,
                                                 qos_for(contract.IMU_DATA))
        self._force_sub = self.create_subscription(JointState, contract.LEGS_FORCE.name,
                                                   self._on_force,
                                                   qos_for(contract.LEGS_FORCE))
        self._ref_sub = self.create_subscription(Vector3Stamped,
                                                 contract.POSTURE_REFERENCE.name,
                                                 self._on_reference,
                                                 qos_for(contract.POSTURE_REFERENCE))
        self._pub = self.create_publisher(JointState, contract.LEGS_FORCE_DESIRED.name,
                                          qos_for(contract.LEGS_FORCE_DESIRED))
        self._diagnostics = DiagnosticsPublisher(self)
        self._timer = None
        self._diag_timer = None
        p.finish()

    # -- parameters ----------------------------------------------------------------------
    @staticmethod
    def _config(values: Dict[str, object]) -> PlannerConfig:
        return PlannerConfig(
            law=values['law'], kp_roll=values['gains.kp_roll'],
            kd_roll=values['gains.kd_roll'], kp_pitch=values['gains.kp_pitch'],
            kd_pitch=values['gains.kd_pitch'], kd_heave=values['gains.kd_heave'],
            heave_leak_time_s=values['heave.leak_time_s'], mass_kg=values['mass_kg'],
            force_min_n=values['force_min_n'], force_max_n=values['force_max_n'],
            force_rate_limit_n_per_s=values['force_rate_limit_n_per_s'],
            filter_time_constant_s=values['filter_time_constant_s'],
            imu_timeout_s=values['imu_timeout_s'],
            rod_centering_gain_per_s2=values['rod_centering.gain_per_s2'],
            rod_centering_damping_per_s=values['rod_centering.damping_per_s'],
            working_extension_m=values['rod_centering.working_extension_m'],
            rod_timeout_s=values['rod_centering.timeout_s'])

    def _cross_check(self, values: Dict[str, object]) -> Optional[str]:
        try:
            self._config(values).validate()
        except ValueError as exc:
            return str(exc)
        return None

    def _apply(self, values: Dict[str, object]) -> None:
        config = self._config(values)
        if self._planner is None:
            self._planner = PosturePlanner(config)
        else:
            self._planner.configure(config)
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

    def _on_cylinder_state(self, msg: JointState) -> None:
        try:
            extension = messages.joint_values(msg, 'position')
            velocity = messages.joint_values(msg, 'velocity')
            self._planner.update_rods(self._now_s(), extension, velocity)
        except ValueError as exc:     # ContractError is a ValueError
            self.get_logger().warning(f'cylinder state ignored: {exc}',
                                      throttle_duration_sec=5.0)

    def _on_imu(self, msg: Imu) -> None:
        try:
            sample = messages.parse_imu(msg)
            if not sample.orientation_valid:
                raise messages.ContractError('Imu orientation marked absent')
            rates = sample.angular_velocity_rad_per_s
            roll_rate, pitch_rate = self._euler_rates(sample.roll_rad, sample.pitch_rad, rates)
            accel = None
            if msg.linear_acceleration_covariance[0] >= 0.0:
                accel = vertical_acceleration_m_per_s2(sample.roll_rad, sample.pitch_rad,
                                                       sample.linear_acceleration_m_per_s2)
            self._planner.update_imu(self._now_s(), sample.roll_rad, sample.pitch_rad,
                                     roll_rate, pitch_rate, accel)
        except ValueError as exc:      # ContractError is a ValueError
            self.get_logger().warning(f'ignoring /imu/data sample: {exc}',
                                      throttle_duration_sec=1.0)
            return
        self._update_level()

    @staticmethod
    def _euler_rates(roll: float, pitch: float, body_rates) -> tuple:
        """Return (roll', pitch') from body rates p, q, r (the inverse of W)."""
        p, q, r = body_rates
        cr, sr, cp, tp = math.cos(roll), math.sin(roll), math.cos(pitch), math.tan(pitch)
        if abs(cp) < 1e-6:
            raise ValueError('pitch at +-90 deg')
        return p + (q * sr + r * cr) * tp, q * cr - r * sr

    def _on_force(self, msg: JointState) -> None:
        try:
            messages.parse_leg_forces(msg)    # names and lengths; NaN efforts are allowed
        except messages.ContractError as exc:
            self.get_logger().warning(f'ignoring /legs/force sample: {exc}',
                                      throttle_duration_sec=1.0)
            return
        self._last_force_t = self._now_s()
        self._publish(msg.header.stamp)

    def _on_timer(self) -> None:
        now = self._now_s()
        timeout = self.params.values['force_stream_timeout_s']
        if self._last_force_t is None or now - self._last_force_t > timeout:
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
        forces = self._planner.desired_forces(now)
        self._pub.publish(messages.build_leg_forces(stamp, forces))
        self.published_count += 1
        self._update_level()

    def _level(self) -> tuple:
        status = self._planner.status(self._now_s())
        if not status.imu_received:
            return 'WARN', 'waiting for /imu/data: holding the static share m*g/6', status
        if not status.imu_fresh:
            return 'ERROR', 'IMU stale: holding the static share m*g/6', status
        if status.residual_norm > 1.0 or status.saturated_legs:
            return 'WARN', 'demanded wrench not reachable within the force limits', status
        return 'OK', f'planning ({status.law})', status

    def _update_level(self) -> None:
        level = self._level()[0]
        if level != self._last_level:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        level, message, status = self._level()
        if level != self._last_level and level in ('ERROR', 'WARN'):
            self.get_logger().warning(message)
        self._last_level = level
        values = {'law': status.law, 'imu_fresh': status.imu_fresh,
                  'residual_norm': f'{status.residual_norm:.3f}',
                  'saturated_legs': status.saturated_legs,
                  'rate_limited': status.rate_limited,
                  'reference_roll_rad': f'{self._planner.reference[0]:.4f}',
                  'reference_pitch_rad': f'{self._planner.reference[1]:.4f}',
                  'force_sum_n': f'{float(status.output_n.sum()):.1f}'}
        self._diagnostics.publish([messages.build_diagnostic_status(
            f'{self.get_name()}', level, message, values)])


def main(args=None) -> int:
    """Run the posture planner."""
    # run_node spins the EventsExecutor with spin_once: its spin() in the PyPI rclpy 7.1.6
    # never answers the parameter services (ros2 param set) and ignores Ctrl-C.
    return run_node(PosturePlannerNode, args=args, executor_kind='auto')


if __name__ == '__main__':
    main()
