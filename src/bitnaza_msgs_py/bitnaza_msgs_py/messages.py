"""
Typed helpers that build and parse the contract's messages.

Parsers raise :class:`ContractError` with a reason a node can log; they never return
partial data silently. Builders refuse non-finite command values, so a NaN can never reach a
command topic through them.
"""
import enum
import math
from dataclasses import dataclass
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.geometry import quaternion_to_rpy, rpy_to_quaternion
from bitnaza_msgs_py.joint_state_cdr import JointSample, SampleTime


class ContractError(ValueError):
    """A message does not follow the contract (names, lengths, values)."""


def time_from_seconds(seconds: float) -> Time:
    """Return a builtin_interfaces/Time for a time in seconds."""
    if not math.isfinite(seconds) or seconds < 0.0:
        raise ContractError(f'time stamp must be finite and >= 0, got {seconds!r}')
    sec = int(seconds)
    nanosec = int(round((seconds - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return Time(sec=sec, nanosec=nanosec)


def seconds_from_time(stamp: Time) -> float:
    """Return a builtin_interfaces/Time in seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def _stamp(stamp) -> Time:
    if isinstance(stamp, Time):
        return stamp
    if isinstance(stamp, SampleTime):       # the stamp of a decoded sample
        return Time(sec=stamp.sec, nanosec=stamp.nanosec)
    return time_from_seconds(float(stamp))


def _sample_stamp(stamp):
    """Return a stamp a JointSample holds: a Time or SampleTime as it is, else from seconds."""
    if isinstance(stamp, (Time, SampleTime)):
        return stamp
    return time_from_seconds(float(stamp))


# ---------------------------------------------------------------------------------------
# Per-leg JointState streams
# ---------------------------------------------------------------------------------------
def build_leg_joint_state(stamp, names: Sequence[str] = contract.LEG_NAMES,
                          position: Optional[Sequence[float]] = None,
                          velocity: Optional[Sequence[float]] = None,
                          effort: Optional[Sequence[float]] = None) -> JointState:
    """
    Build a JointState over legs.

    :param stamp: sample time, a Time or seconds
    :param names: joint names, default leg_1..leg_6
    :returns: the message (each given field has one value per name)
    :raises ContractError: on a length mismatch
    """
    sample = build_leg_sample(0.0, names, position, velocity, effort)   # the checks
    msg = JointState()
    msg.header.stamp = _stamp(stamp)
    msg.name = list(sample.name)
    msg.position, msg.velocity, msg.effort = sample.position, sample.velocity, sample.effort
    return msg


def build_leg_sample(stamp, names: Sequence[str] = contract.LEG_NAMES,
                     position: Optional[Sequence[float]] = None,
                     velocity: Optional[Sequence[float]] = None,
                     effort: Optional[Sequence[float]] = None) -> JointSample:
    """
    Build a :class:`JointSample` over legs: :func:`build_leg_joint_state` without a message.

    A :class:`~bitnaza_msgs_py.in_process.LinkedPublisher` writes it to DDS in its wire form
    and hands it as it is to the process's own subscribers (the force loop's hot path).

    :param stamp: sample time, a Time, a SampleTime or seconds
    :raises ContractError: on a length mismatch
    """
    names = tuple(names)
    fields: List[Sequence[float]] = []
    for field, values in (('position', position), ('velocity', velocity), ('effort', effort)):
        if values is None:
            fields.append(())
            continue
        values = [float(v) for v in values]
        if len(values) != len(names):
            raise ContractError(f'{field} has {len(values)} values for {len(names)} names')
        fields.append(values)
    return JointSample(_sample_stamp(stamp), names, *fields)


def joint_values(msg: JointState, field: str,
                 names: Sequence[str] = contract.LEG_NAMES) -> Tuple[float, ...]:
    """
    Return the values of ``field`` for ``names``, in that order.

    Values may be NaN (a sensor the publisher marks invalid); the caller decides.

    :raises ContractError: duplicate names, a length mismatch or a missing name
    """
    values = getattr(msg, field)
    if len(values) != len(msg.name):
        raise ContractError(f'{field} has {len(values)} values for {len(msg.name)} names')
    index: Dict[str, int] = {}
    for i, name in enumerate(msg.name):
        if name in index:
            raise ContractError(f'joint name {name!r} appears twice')
        index[name] = i
    missing = [n for n in names if n not in index]
    if missing:
        raise ContractError(f'missing joint names {missing}; got {list(msg.name)}')
    return tuple(float(values[index[n]]) for n in names)


def build_leg_forces(stamp, forces_n: Sequence[float]) -> JointState:
    """Build /legs/force or /legs/force_desired: effort = leg forces [N] of leg_1..leg_6."""
    if len(forces_n) != contract.LEG_COUNT:
        raise ContractError(f'need {contract.LEG_COUNT} forces, got {len(forces_n)}')
    return build_leg_joint_state(stamp, effort=forces_n)


def leg_forces_sample(stamp, forces_n: Sequence[float]) -> JointSample:
    """Return :func:`build_leg_forces` as a :class:`JointSample`."""
    if len(forces_n) != contract.LEG_COUNT:
        raise ContractError(f'need {contract.LEG_COUNT} forces, got {len(forces_n)}')
    return build_leg_sample(stamp, effort=forces_n)


def parse_leg_forces(msg: JointState) -> Tuple[float, ...]:
    """Return the six leg forces [N] (NaN = invalid sensor) of /legs/force or force_desired."""
    return joint_values(msg, 'effort')


def build_cylinder_state(stamp, extension_m: Sequence[float],
                         velocity_m_per_s: Sequence[float],
                         torque_nm: Optional[Sequence[float]] = None) -> JointState:
    """Build /legs/cylinder_state: rod extension [m] and velocity [m/s] of the six legs."""
    return build_leg_joint_state(stamp, position=extension_m, velocity=velocity_m_per_s,
                                 effort=torque_nm)


def cylinder_state_sample(stamp, extension_m: Sequence[float],
                          velocity_m_per_s: Sequence[float],
                          torque_nm: Optional[Sequence[float]] = None) -> JointSample:
    """Return :func:`build_cylinder_state` as a :class:`JointSample`."""
    return build_leg_sample(stamp, position=extension_m, velocity=velocity_m_per_s,
                            effort=torque_nm)


def build_foot_trajectory(stamp, extension_m: Sequence[float],
                          velocity_m_per_s: Optional[Sequence[float]] = None) -> JointState:
    """Build /legs/foot_trajectory: preset rod extension [m] (and its rate) of six legs."""
    return build_leg_joint_state(stamp, position=extension_m, velocity=velocity_m_per_s)


def build_cylinder_command(stamp, leg: int, velocity_m_per_s: float) -> JointState:
    """
    Build /leg_<i>/cylinder_command.

    :raises ContractError: for a non-finite velocity (never publish NaN on a command topic)
    """
    return build_leg_joint_state(stamp, names=[contract.leg_name(leg)],
                                 velocity=[_finite_command(velocity_m_per_s)])


def cylinder_command_sample(stamp, leg: int, velocity_m_per_s: float) -> JointSample:
    """
    Return :func:`build_cylinder_command` as a :class:`JointSample` (velocity a list).

    A controller keeps one and changes its stamp and ``velocity[0]`` before each publish.

    :raises ContractError: for a non-finite velocity
    """
    return JointSample(_sample_stamp(stamp), (contract.leg_name(leg),),
                       velocity=[_finite_command(velocity_m_per_s)])


def _finite_command(velocity_m_per_s: float) -> float:
    velocity_m_per_s = float(velocity_m_per_s)
    if not math.isfinite(velocity_m_per_s):
        raise ContractError(f'non-finite velocity command {velocity_m_per_s!r}')
    return velocity_m_per_s


def parse_cylinder_command(msg: JointState, leg: int) -> float:
    """
    Return the rod velocity command [m/s] of leg ``leg``.

    :raises ContractError: wrong name, length or a non-finite value
    """
    (velocity,) = joint_values(msg, 'velocity', names=[contract.leg_name(leg)])
    if not math.isfinite(velocity):
        raise ContractError(f'non-finite velocity command {velocity!r}')
    return velocity


# ---------------------------------------------------------------------------------------
# Funnel state
# ---------------------------------------------------------------------------------------
def build_funnel_state(values: Mapping[str, float]) -> Float64MultiArray:
    """Build /leg_<i>/funnel_state from a mapping with every FUNNEL_STATE_NAMES key."""
    missing = [n for n in contract.FUNNEL_STATE_NAMES if n not in values]
    if missing:
        raise ContractError(f'funnel state lacks {missing}')
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=','.join(contract.FUNNEL_STATE_NAMES),
                                          size=len(contract.FUNNEL_STATE_NAMES),
                                          stride=len(contract.FUNNEL_STATE_NAMES))]
    msg.data = [float(values[n]) for n in contract.FUNNEL_STATE_NAMES]
    return msg


def parse_funnel_state(msg: Float64MultiArray) -> Dict[str, float]:
    """Return the funnel state record as a dict."""
    if len(msg.data) != len(contract.FUNNEL_STATE_NAMES):
        raise ContractError(f'funnel state has {len(msg.data)} values, '
                            f'expected {len(contract.FUNNEL_STATE_NAMES)}')
    return dict(zip(contract.FUNNEL_STATE_NAMES, (float(v) for v in msg.data)))


# ---------------------------------------------------------------------------------------
# IMU
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImuSample:
    """A parsed /imu/data sample (angles in rad, rates in rad/s, acceleration in m/s^2)."""

    stamp_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    angular_velocity_rad_per_s: Tuple[float, float, float]
    linear_acceleration_m_per_s2: Tuple[float, float, float]
    orientation_valid: bool


def _diag(stddev: Optional[float]) -> list:
    if stddev is None:
        return [-1.0] + [0.0] * 8
    var = float(stddev) ** 2
    return [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var]


def build_imu(stamp, quaternion_wxyz: Optional[Sequence[float]],
              angular_velocity_rad_per_s: Optional[Sequence[float]],
              linear_acceleration_m_per_s2: Optional[Sequence[float]],
              frame_id: str = contract.IMU_FRAME_ID,
              orientation_stddev_rad: Optional[float] = 0.0035,
              angular_velocity_stddev_rad_per_s: Optional[float] = 0.002,
              linear_acceleration_stddev_m_per_s2: Optional[float] = 0.01) -> Imu:
    """
    Build a REP-145 sensor_msgs/Imu.

    A field passed as None is marked absent (covariance element 0 = -1, values zero).
    """
    msg = Imu()
    msg.header.stamp = _stamp(stamp)
    msg.header.frame_id = frame_id
    if quaternion_wxyz is None:
        msg.orientation_covariance = _diag(None)
        msg.orientation.w = 1.0
    else:
        w, x, y, z = (float(v) for v in quaternion_wxyz)
        msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z = w, x, y, z
        msg.orientation_covariance = _diag(orientation_stddev_rad)
    if angular_velocity_rad_per_s is None:
        msg.angular_velocity_covariance = _diag(None)
    else:
        av = [float(v) for v in angular_velocity_rad_per_s]
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = av
        msg.angular_velocity_covariance = _diag(angular_velocity_stddev_rad_per_s)
    if linear_acceleration_m_per_s2 is None:
        msg.linear_acceleration_covariance = _diag(None)
    else:
        la = [float(v) for v in linear_acceleration_m_per_s2]
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = la
        msg.linear_acceleration_covariance = _diag(linear_acceleration_stddev_m_per_s2)
    return msg


def build_imu_from_rpy(stamp, roll_rad: float, pitch_rad: float, yaw_rad: float,
                       angular_velocity_rad_per_s: Sequence[float],
                       linear_acceleration_m_per_s2: Sequence[float], **kwargs) -> Imu:
    """Build a REP-145 Imu from roll, pitch, yaw [rad]."""
    return build_imu(stamp, rpy_to_quaternion(roll_rad, pitch_rad, yaw_rad),
                     angular_velocity_rad_per_s, linear_acceleration_m_per_s2, **kwargs)


def parse_imu(msg: Imu) -> ImuSample:
    """
    Return roll, pitch, yaw, rates and acceleration of an Imu message.

    :raises ContractError: non-finite values or a zero quaternion
    """
    q = (msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z)
    av = (msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z)
    la = (msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z)
    if not all(math.isfinite(v) for v in (*q, *av, *la)):
        raise ContractError('non-finite value in Imu message')
    valid = bool(msg.orientation_covariance[0] >= 0.0)
    try:
        roll, pitch, yaw = quaternion_to_rpy(*q)
    except ValueError as exc:
        raise ContractError(str(exc)) from exc
    return ImuSample(seconds_from_time(msg.header.stamp), roll, pitch, yaw,
                     tuple(float(v) for v in av), tuple(float(v) for v in la), valid)


def build_rpy(stamp, roll_rad: float, pitch_rad: float, yaw_rad: float,
              frame_id: str = contract.IMU_FRAME_ID) -> Vector3Stamped:
    """Build the /imu/rpy message (x = roll, y = pitch, z = yaw, rad)."""
    msg = Vector3Stamped()
    msg.header.stamp = _stamp(stamp)
    msg.header.frame_id = frame_id
    msg.vector.x, msg.vector.y, msg.vector.z = float(roll_rad), float(pitch_rad), float(yaw_rad)
    return msg


# ---------------------------------------------------------------------------------------
# Diagnostics
# ---------------------------------------------------------------------------------------
class Level(str, enum.Enum):
    """A diagnostics level; a ``str`` so that ``'ERROR'`` and ``Level.ERROR`` compare equal."""

    OK = 'OK'
    WARN = 'WARN'
    ERROR = 'ERROR'
    STALE = 'STALE'


LEVELS = {Level.OK: DiagnosticStatus.OK, Level.WARN: DiagnosticStatus.WARN,
          Level.ERROR: DiagnosticStatus.ERROR, Level.STALE: DiagnosticStatus.STALE}


def diagnostic_level(fault: bool, degraded: bool = False) -> Level:
    """
    Return the suite's one diagnostics-level rule.

    ERROR when a fault stops or withholds this node's output (a stopped leg, a lost or
    implausible IMU, a device fault, a bus down, guards not configured); WARN when the node
    runs degraded or waits (no data yet, a zero command until fresh data, infeasible
    parameters, a wrench out of reach); OK otherwise.
    """
    if fault:
        return Level.ERROR
    return Level.WARN if degraded else Level.OK


def build_diagnostic_status(name: str, level: str, message: str,
                            values: Mapping[str, object] = (),
                            hardware_id: str = '') -> DiagnosticStatus:
    """Build one DiagnosticStatus; ``level`` is OK, WARN, ERROR or STALE."""
    status = DiagnosticStatus()
    status.level = LEVELS[level]
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    items: Iterable = values.items() if isinstance(values, Mapping) else values
    status.values = [KeyValue(key=str(k), value=str(v)) for k, v in items]
    return status
