"""
The legs' operator services, one implementation for the CAN driver and the mock robot.

``/legs/enable`` (std_srvs/SetBool), ``/legs/stop`` and ``/legs/recover`` (std_srvs/Trigger)
answer and log the same way on the robot and on the mock, so that nothing above the driver
can tell them apart.
"""
import time
from typing import Callable, Dict, Tuple

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from bitnaza_drivers.leg_safety import SafetyConfig, SafetyInputError
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.messages import ContractError, parse_cylinder_command
from bitnaza_msgs_py.node_tools import ParameterSet
from bitnaza_msgs_py.qos import qos_for
from bitnaza_msgs_py.robot import STROKE_M

RECOVER_MESSAGE = 'faults reset; legs stay disabled until /legs/enable'
SAFETY_KEYS = ('command_timeout_s', 'force_timeout_s', 'stroke_min_m', 'stroke_max_m',
               'max_velocity_m_per_s', 'quick_stop_delay_s')


def declare_safety_parameters(p: ParameterSet) -> None:
    """Declare the stop-rule parameters (the same names, ranges and defaults everywhere)."""
    p.declare_float('command_timeout_s', 0.1, 'a command older than this stops all legs',
                    's', 0.001, 10.0)
    p.declare_float('force_timeout_s', 0.05, 'a force sensor silent this long is invalid',
                    's', 0.001, 10.0)
    p.declare_float('stroke_min_m', STROKE_M[0] + 0.002, 'soft lower stroke limit', 'm',
                    STROKE_M[0], STROKE_M[1])
    p.declare_float('stroke_max_m', STROKE_M[1] - 0.002, 'soft upper stroke limit', 'm',
                    STROKE_M[0], STROKE_M[1])
    p.declare_float('max_velocity_m_per_s', 0.3, 'rod velocity clamp', 'm/s', 0.0, 1.0,
                    open_low=True)
    p.declare_float('quick_stop_delay_s', 0.02, 'zero target this long, then quick stop',
                    's', 0.0, 1.0)


def safety_config(values: Dict[str, object]) -> SafetyConfig:
    """Return the supervisor's settings from the stop-rule parameter values."""
    return SafetyConfig(**{k: float(values[k]) for k in SAFETY_KEYS})


def create_leg_services(node: Node, enable: Callable[[bool, float], Tuple[bool, str]],
                        quick_stop: Callable[[float], None],
                        recover: Callable[[float], None]) -> None:
    """
    Create the three services on ``node``.

    :param enable: ``enable(on, now_s) -> (accepted, message)``
    :param quick_stop: ``quick_stop(now_s)``: stop every cylinder now
    :param recover: ``recover(now_s)``: reset faults; the legs stay disabled
    """
    def on_enable(request: SetBool.Request, response: SetBool.Response):
        ok, message = enable(bool(request.data), time.monotonic())
        response.success, response.message = ok, message
        node.get_logger().info(f'/legs/enable {request.data}: {message}')
        return response

    def on_stop(request: Trigger.Request, response: Trigger.Response):
        quick_stop(time.monotonic())
        response.success, response.message = True, 'quick stop'
        node.get_logger().warning('/legs/stop: quick stop of every cylinder')
        return response

    def on_recover(request: Trigger.Request, response: Trigger.Response):
        recover(time.monotonic())
        response.success, response.message = True, RECOVER_MESSAGE
        return response

    node.create_service(SetBool, contract.LEGS_ENABLE.name, on_enable)
    node.create_service(Trigger, contract.LEGS_STOP.name, on_stop)
    node.create_service(Trigger, contract.LEGS_RECOVER.name, on_recover)


def create_command_subscriptions(node: Node, command: Callable[[int, float, float], None],
                                 on_rejected: Callable[[], None]) -> None:
    """
    Subscribe ``/leg_<i>/cylinder_command`` of the six legs on ``node``.

    :param command: ``command(leg, velocity_m_per_s, now_s)``, the supervisor's intake
    :param on_rejected: called for each message refused (wrong name, NaN, out of range);
        the refusal is also logged (throttled)
    """
    def on_command(leg: int, msg: JointState) -> None:
        try:
            command(leg, parse_cylinder_command(msg, leg), time.monotonic())
        except (ContractError, SafetyInputError) as exc:
            on_rejected()
            node.get_logger().warning(f'leg_{leg}: command rejected: {exc}',
                                      throttle_duration_sec=1.0)

    for leg in contract.LEG_NUMBERS:
        node.create_subscription(JointState, contract.cylinder_command_topic(leg),
                                 lambda msg, leg=leg: on_command(leg, msg),
                                 qos_for(contract.CYLINDER_COMMAND))
