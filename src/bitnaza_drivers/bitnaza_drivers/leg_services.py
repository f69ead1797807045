"""
The legs' operator services, one implementation for the CAN driver and the mock robot.

``/legs/enable`` (std_srvs/SetBool), ``/legs/stop`` and ``/legs/recover`` (std_srvs/Trigger)
answer and log the same way on the robot and on the mock, so that nothing above the driver
can tell them apart.
"""
import time
from typing import Callable, Tuple

from rclpy.node import Node
from std_srvs.srv import SetBool, Trigger

from bitnaza_msgs_py import contract

RECOVER_MESSAGE = 'faults reset; legs stay disabled until /legs/enable'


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
