"""ParameterSet through the real parameter services (what ros2 param set calls)."""
import pytest
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter

from bitnaza_msgs_py.node_tools import make_executor, ParameterSet
from bitnaza_msgs_py.testing import wait_for

pytestmark = pytest.mark.ros


class _Tunable(Node):
    def __init__(self, **kwargs):
        super().__init__('tunable', **kwargs)
        self.applied = []
        self.params = ParameterSet(self, on_change=self.applied.append)
        self.params.declare_float('gain', 1.0, 'a gain', '1', 0.0, 10.0, open_low=True)
        self.params.declare_float('limit', 5.0, 'a limit', 'N', 0.0, 100.0)
        self.params.declare_string('mode', 'a', 'a mode', choices=['a', 'b'])
        self.params.add_check(lambda v: 'gain must not exceed limit'
                              if v['gain'] > v['limit'] else None)
        self.params.finish()


def _set(executor, client, node, name, value):
    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    future = client.call_async(request)
    assert wait_for(executor, future.done, 10.0), 'parameter service did not answer'
    return future.result().results[0]


def test_parameter_service_validation(ros_context):
    node = _Tunable(context=ros_context)
    probe = rclpy.create_node('probe', context=ros_context)
    executor = make_executor('single', context=ros_context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        client = probe.create_client(SetParameters, '/tunable/set_parameters')
        assert client.wait_for_service(timeout_sec=10.0)
        assert node.applied == [{'gain': 1.0, 'limit': 5.0, 'mode': 'a'}]
        result = _set(executor, client, node, 'gain', 0.0)
        assert not result.successful and 'gain' in result.reason and '> 0.0' in result.reason
        result = _set(executor, client, node, 'gain', 7.0)
        assert not result.successful and 'exceed' in result.reason
        result = _set(executor, client, node, 'mode', 'c')
        assert not result.successful and 'not one of' in result.reason
        result = _set(executor, client, node, 'gain', 4.0)
        assert result.successful, result.reason
        assert node.params.values['gain'] == 4.0
        assert node.applied[-1]['gain'] == 4.0
        assert node.get_parameter('gain').value == 4.0
        result = _set(executor, client, node, 'limit', 3)     # an int for a double
        assert not result.successful or node.params.values['limit'] == 3.0
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()


def test_invalid_startup_value_raises(ros_context):
    with pytest.raises(Exception, match='gain'):
        _Tunable(context=ros_context,
                 parameter_overrides=[Parameter('gain', value=50.0)])
