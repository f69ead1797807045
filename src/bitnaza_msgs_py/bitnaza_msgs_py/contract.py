"""
The BITNAZA interface contract: topic names, types, units, frames and QoS kinds.

Plain Python with no ROS import and no side effects: drivers, controllers, the mock robot,
tests and the docs generator all read their names from here. ``docs/interfaces.md`` is
generated from this module (``python -m bitnaza_msgs_py.gen_docs``) and a test checks that
the committed page matches it.
"""
from dataclasses import dataclass
from typing import Dict, List, Tuple

LEG_COUNT = 6
LEG_NUMBERS: Tuple[int, ...] = tuple(range(1, LEG_COUNT + 1))
LEG_NAMES: Tuple[str, ...] = tuple(f'leg_{i}' for i in LEG_NUMBERS)

IMU_FRAME_ID = 'imu_link'
BODY_FRAME_ID = 'base_link'

# QoS kinds (the rclpy profiles live in bitnaza_msgs_py.qos).
QOS_SENSOR = 'sensor'        # best effort, keep last 5, volatile (qos_profile_sensor_data)
QOS_RELIABLE = 'reliable'    # reliable, keep last 10, volatile
QOS_LATCHED = 'latched'      # reliable, keep last 1, transient local
QOS_DIAGNOSTICS = 'diagnostics'  # reliable, keep last 10 (what diagnostic_aggregator expects)


@dataclass(frozen=True)
class Topic:
    """One topic of the contract."""

    name: str
    type: str
    qos: str
    publishers: str
    subscribers: str
    content: str


def leg_name(leg: int) -> str:
    """Return the joint name of leg ``leg`` (1..6)."""
    if leg not in LEG_NUMBERS:
        raise ValueError(f'leg must be in 1..{LEG_COUNT}, got {leg!r}')
    return f'leg_{leg}'


def leg_namespace(leg: int) -> str:
    """Return the namespace of leg ``leg``'s controller, e.g. ``/leg_3``."""
    return '/' + leg_name(leg)


IMU_DATA = Topic(
    '/imu/data', 'sensor_msgs/msg/Imu', QOS_SENSOR,
    'mti300_driver or mock_hardware', 'posture_planner',
    'REP-145: orientation quaternion of imu_link relative to ENU, angular velocity [rad/s] '
    'and linear acceleration [m/s^2] with gravity (z = +g at rest) in imu_link; covariance '
    'element 0 = -1 where a field is not provided.')
IMU_RPY = Topic(
    '/imu/rpy', 'geometry_msgs/msg/Vector3Stamped', QOS_SENSOR,
    'mti300_driver or mock_hardware', 'people and plots',
    'roll, pitch, yaw [rad] (x, y, z), R = Rz(yaw) Ry(pitch) Rx(roll).')
LEGS_FORCE = Topic(
    '/legs/force', 'sensor_msgs/msg/JointState', QOS_SENSOR,
    'leg_can_driver or mock_hardware', 'funnel_controller, posture_planner',
    'name = leg_1..leg_6, effort = measured axial leg force [N], compression positive; '
    "NaN effort = that leg's sensor is invalid; stamp = sample time.")
LEGS_CYLINDER_STATE = Topic(
    '/legs/cylinder_state', 'sensor_msgs/msg/JointState', QOS_SENSOR,
    'leg_can_driver or mock_hardware', 'impedance_controller, monitors',
    'name = leg_1..leg_6, position = rod extension [m], velocity = rod velocity [m/s] '
    '(+ extends), effort = drive torque [N m] where known.')
LEGS_FORCE_DESIRED = Topic(
    '/legs/force_desired', 'sensor_msgs/msg/JointState', QOS_RELIABLE,
    'posture_planner', 'funnel_controller',
    'name = leg_1..leg_6, effort = desired leg force F_i* [N], compression positive.')
LEGS_FOOT_TRAJECTORY = Topic(
    '/legs/foot_trajectory', 'sensor_msgs/msg/JointState', QOS_RELIABLE,
    'mock_hardware (terrain knowledge) or a vision planner', 'impedance_controller',
    'name = leg_1..leg_6, position = preset rod extension [m], velocity = its rate [m/s].')
CYLINDER_COMMAND = Topic(
    '/leg_<i>/cylinder_command', 'sensor_msgs/msg/JointState', QOS_RELIABLE,
    'funnel_controller or impedance_controller of leg i', 'leg_can_driver or mock_hardware',
    'name = [leg_<i>], velocity = [rod velocity command, m/s], + extends; stamp = time of '
    'the force sample it answers.')
FUNNEL_STATE = Topic(
    '/leg_<i>/funnel_state', 'std_msgs/msg/Float64MultiArray', QOS_SENSOR,
    'funnel_controller of leg i', 'plots, experiments',
    'data = the FUNNEL_STATE_FIELDS below in that order; layout.dim[0].label names them '
    '(comma-separated) so a bag is self-describing.')
LEGS_ENABLE = Topic(
    '/legs/enable', 'std_srvs/srv/SetBool', QOS_RELIABLE,
    'service of leg_can_driver or mock_hardware', 'operators, bringup',
    'true: cylinders may move (while every force sensor is fresh and valid); false: stop.')
LEGS_STOP = Topic(
    '/legs/stop', 'std_srvs/srv/Trigger', QOS_RELIABLE,
    'service of leg_can_driver or mock_hardware', 'operators',
    'quick-stop every cylinder now; enable again to move.')
LEGS_RECOVER = Topic(
    '/legs/recover', 'std_srvs/srv/Trigger', QOS_RELIABLE,
    'service of leg_can_driver or mock_hardware', 'operators',
    'reset drive faults (CiA 402 bit-7 edge); the legs stay disabled until enabled.')
LEGS_TARE = Topic(
    '/legs/tare', 'std_srvs/srv/Trigger', QOS_RELIABLE,
    'service of leg_can_driver or mock_hardware', 'operators (commissioning)',
    'zero the force sensors (robot lifted, legs disabled): force_offset_n = the mean of the '
    'last tare.samples samples; refused with the reason while enabled, a sensor stale or '
    'the spread above tare.max_spread_n; written to tare.output_path.')
DRIVER_LIFECYCLE = Topic(
    '/mti300_driver/change_state, /leg_can_driver/change_state (and get_state, '
    'get_available_transitions)', 'lifecycle_msgs/srv/ChangeState, GetState',
    QOS_RELIABLE, 'the two drivers (rclpy lifecycle nodes)',
    'an orchestrator, `ros2 lifecycle set`',
    'configure opens the devices, activate starts publishing and accepting commands (the legs '
    'still need /legs/enable), deactivate stops (legs: zero velocity, quick stop), cleanup '
    'releases the devices; with autostart (default) a driver walks to active by itself.')
POSTURE_REFERENCE = Topic(
    '/posture/reference', 'geometry_msgs/msg/Vector3Stamped', QOS_RELIABLE,
    'operators or a navigation stack', 'posture_planner',
    'reference roll (x) and pitch (y) [rad] of the body; z = reference heave offset [m].')
DIAGNOSTICS = Topic(
    '/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', QOS_DIAGNOSTICS,
    'every node', 'diagnostic_aggregator, monitors',
    'health, rates, faults; one DiagnosticStatus per node (per leg for the CAN driver).')

TOPICS: Tuple[Topic, ...] = (
    IMU_DATA, IMU_RPY, LEGS_FORCE, LEGS_CYLINDER_STATE, LEGS_FORCE_DESIRED,
    LEGS_FOOT_TRAJECTORY, CYLINDER_COMMAND, FUNNEL_STATE, POSTURE_REFERENCE, DIAGNOSTICS)
SERVICES: Tuple[Topic, ...] = (
    LEGS_ENABLE, LEGS_STOP, LEGS_RECOVER, LEGS_TARE, DRIVER_LIFECYCLE)

# Node-relative names of the per-leg topics: a controller started with -r __ns:=/leg_3
# publishes /leg_3/cylinder_command.
CYLINDER_COMMAND_RELATIVE = 'cylinder_command'
FUNNEL_STATE_RELATIVE = 'funnel_state'


def cylinder_command_topic(leg: int) -> str:
    """Return the absolute command topic of leg ``leg``."""
    return f'{leg_namespace(leg)}/{CYLINDER_COMMAND_RELATIVE}'


def funnel_state_topic(leg: int) -> str:
    """Return the absolute funnel-state topic of leg ``leg``."""
    return f'{leg_namespace(leg)}/{FUNNEL_STATE_RELATIVE}'


def force_loop_topics() -> Tuple[str, ...]:
    """
    Return the force loop's topics, sample to command, and the planner's rod state.

    Bringup delivers them between its own nodes by direct call (``in_process``).
    """
    return (LEGS_FORCE.name, LEGS_FORCE_DESIRED.name,
            *(cylinder_command_topic(leg) for leg in LEG_NUMBERS), LEGS_CYLINDER_STATE.name)


# The funnel state record, (field, unit, meaning), in the order of Float64MultiArray.data.
FUNNEL_STATE_FIELDS: Tuple[Tuple[str, str, str], ...] = (
    ('time_s', 's', 'stamp of the force sample this tick answers'),
    ('force_desired_n', 'N', 'F* used this tick'),
    ('force_measured_n', 'N', 'y, the measured leg force'),
    ('error_n', 'N', 'e = F* - y'),
    ('funnel_n', 'N', 'psi(t - t_k), the funnel boundary this tick'),
    ('u', '1', 'control input u = sat(U_k) (u > 0 raises the force)'),
    ('u_k', '1', 'U_k = e / (psi(t - t_k) - |e|)'),
    ('u_s', '1', 'U_s = e / (psi(0) - |e|)'),
    ('u_bar', '1', 'the event threshold gain U-bar'),
    ('event_time_s', 's', 't_k, time of the last funnel reset'),
    ('event_count', '1', 'events since start'),
    ('violation', '1', '1 when |e| >= psi(0) this tick (funnel breached), else 0'),
    ('velocity_command_m_per_s', 'm/s', 'the rod velocity commanded this tick'),
    ('event', '1', '1 when this tick reset the funnel, else 0'),
)
FUNNEL_STATE_NAMES: Tuple[str, ...] = tuple(f for f, _, _ in FUNNEL_STATE_FIELDS)


def funnel_state_index() -> Dict[str, int]:
    """Return field name -> index in the funnel state record."""
    return {name: i for i, name in enumerate(FUNNEL_STATE_NAMES)}


def topics_table() -> List[Tuple[str, ...]]:
    """Return the rows of the topic table (name, type, qos, pub, sub, content)."""
    return [(t.name, t.type, t.qos, t.publishers, t.subscribers, t.content) for t in TOPICS]
