"""
Helpers for launch-free node tests (rclpy), shared by every package's tests.

``ros_context()`` gives each test its own Context; ``wait_for`` spins an executor until a
predicate holds or a deadline passes and returns whether it held, so a test asserts after
waiting. Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID before rclpy starts
(``isolate_dds``): no discovery traffic leaves the machine.
"""
import contextlib
import os
import time
from typing import Callable, Iterator, List

import rclpy
from rclpy.context import Context


def isolate_dds(domain_id: int) -> None:
    """Keep DDS on loopback and on a domain of the caller's own."""
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(int(domain_id))


@contextlib.contextmanager
def ros_context(domain_id: int = None) -> Iterator[Context]:
    """Yield an initialised rclpy Context of its own, shut down afterwards."""
    if domain_id is not None:
        isolate_dds(domain_id)
    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def wait_for(executor, predicate: Callable[[], bool], timeout_s: float,
             step_s: float = 0.01) -> bool:
    """Spin ``executor`` until ``predicate()`` is true or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step_s)
    return bool(predicate())


def wait_for_matched(executor, endpoints: List, timeout_s: float = 5.0) -> bool:
    """Wait until every publisher/subscription in ``endpoints`` has a peer."""
    def matched() -> bool:
        for ep in endpoints:
            count = (ep.get_subscription_count() if hasattr(ep, 'get_subscription_count')
                     else ep.get_publisher_count())
            if count == 0:
                return False
        return True
    return wait_for(executor, matched, timeout_s)


@contextlib.contextmanager
def node_with_probe(node, context, executor: str = 'single'):
    """
    Yield ``(executor, probe)``: ``node`` and a probe node of its own on one executor.

    The probe holds the test's clients and subscriptions; the executor is shut down and both
    nodes destroyed afterwards, whatever the test did.
    """
    from bitnaza_msgs_py.node_tools import make_executor
    probe = rclpy.create_node('probe', context=context)
    spinner = make_executor(executor, context=context)
    spinner.add_node(node)
    spinner.add_node(probe)
    try:
        yield spinner, probe
    finally:
        spinner.shutdown()
        node.destroy_node()
        probe.destroy_node()


def call_service(executor, client, request, timeout_s: float = 15.0):
    """Call a service, spinning ``executor`` until it answers; assert that it did."""
    assert client.wait_for_service(timeout_sec=10.0), f'{client.srv_name} not available'
    future = client.call_async(request)
    assert wait_for(executor, future.done, timeout_s), f'{client.srv_name} did not answer'
    return future.result()


class LifecycleClient:
    """What ``ros2 lifecycle set`` / ``get`` call: ``/<node>/change_state`` and ``get_state``."""

    def __init__(self, probe, executor, node_name: str):
        from lifecycle_msgs.srv import ChangeState, GetState
        self._executor = executor
        self.change = probe.create_client(ChangeState, f'/{node_name}/change_state')
        self.get = probe.create_client(GetState, f'/{node_name}/get_state')

    def transition(self, transition_id: int) -> bool:
        """Request one transition; return whether it succeeded."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState
        request = ChangeState.Request(transition=Transition(id=transition_id))
        return call_service(self._executor, self.change, request).success

    def state(self) -> str:
        """Return the node's current state label ('unconfigured', 'active', ...)."""
        from lifecycle_msgs.srv import GetState
        return call_service(self._executor, self.get, GetState.Request()).current_state.label
