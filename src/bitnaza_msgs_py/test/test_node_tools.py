"""ParameterSet through the real parameter services (what ros2 param set calls)."""
import pytest
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter

from bitnaza_msgs_py.node_tools import make_executor, ParameterSet
from bitnaza_msgs_py.testing import node_with_probe, wait_for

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
    with node_with_probe(node, ros_context) as (executor, probe):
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


def test_invalid_startup_value_raises(ros_context):
    with pytest.raises(Exception, match='gain'):
        _Tunable(context=ros_context,
                 parameter_overrides=[Parameter('gain', value=50.0)])


class _Fragile(Node):
    """A node whose cross check divides by a product that underflows to zero."""

    def __init__(self, **kwargs):
        super().__init__('fragile', **kwargs)
        self.params = ParameterSet(self)
        self.params.declare_float('a', 1.0, 'a', '1', 0.0, 10.0, open_low=True)
        self.params.declare_float('b', 1.0, 'b', '1', 0.0, 10.0, open_low=True)
        self.params.add_check(lambda v: None if 1.0 / (v['a'] * v['b']) < 1e300 else 'big')
        self.params.finish()


class _RawCallbackRaises(Node):
    """A node with a raw parameter callback that raises: what the fuzzer must catch."""

    def __init__(self, **kwargs):
        super().__init__('raw_raises', **kwargs)
        self.declare_parameter('x', 1.0)
        self.add_on_set_parameters_callback(self._validate)

    def _validate(self, parameters):
        from rcl_interfaces.msg import SetParametersResult
        for p in parameters:
            if p.name == 'x' and 1.0 / p.value > 0.0:
                pass
        return SetParametersResult(successful=True)


def test_a_check_that_raises_rejects_instead_of_crashing(ros_context):
    node = _Fragile(context=ros_context)
    with node_with_probe(node, ros_context) as (executor, probe):
        client = probe.create_client(SetParameters, '/fragile/set_parameters')
        assert client.wait_for_service(timeout_sec=10.0)
        assert _set(executor, client, node, 'a', 1e-300).successful
        result = _set(executor, client, node, 'b', 1e-300)     # a*b underflows to 0
        assert not result.successful
        assert 'ZeroDivisionError' in result.reason and 'cannot be checked' in result.reason
        assert node.params.values['b'] == 1.0
        assert _set(executor, client, node, 'b', 2.0).successful   # still alive and answering


def test_fuzz_parameters_survives_a_validated_node_and_counts(ros_context):
    from bitnaza_msgs_py.param_fuzz import fuzz_parameters
    node = _Tunable(context=ros_context)
    executor = make_executor('single', context=ros_context)
    executor.add_node(node)
    try:
        report = fuzz_parameters(executor, node, cases=120, seed=3,
                                 check=lambda: None if 0.0 < node.params.values['gain']
                                 <= node.params.values['limit'] else 'gain out of bounds')
        assert report.exceptions == [] and report.failures == [], str(report)
        assert report.unanswered == 0 and report.cases == 120
        assert report.accepted > 5 and report.rejected > 20, str(report)
    finally:
        executor.shutdown()
        node.destroy_node()


def test_fuzz_parameters_reports_a_callback_that_raises(ros_context):
    from bitnaza_msgs_py.param_fuzz import fuzz_parameters
    node = _RawCallbackRaises(context=ros_context)
    executor = make_executor('single', context=ros_context)
    executor.add_node(node)
    try:
        report = fuzz_parameters(executor, node, cases=80, seed=5, answer_timeout_s=1.0)
        assert any('ZeroDivisionError' in e for e in report.exceptions), str(report)
    finally:
        executor.shutdown()
        node.destroy_node()


class _TableNode(Node):
    def __init__(self, **kwargs):
        from dataclasses import dataclass

        from bitnaza_msgs_py.parameter_table import Param, ParameterTable

        @dataclass(frozen=True)
        class Core:
            gain: float = 2.0
            mode: str = 'a'

        super().__init__('table_node', **kwargs)
        self.table = ParameterTable({'core': Core()}, [
            Param('core.gain', 'a gain', '1', 0.0, 10.0, field='core.gain'),
            Param('core.mode', 'a mode', field='core.mode', choices=('a', 'b')),
            Param('rate_hz', 'a rate', 'Hz', 1.0, 100.0, default=10.0, read_only=True),
        ])
        self.cores = []
        self.params = ParameterSet(self, on_change=lambda v: self.cores.append(
            self.table.build(v)['core']))
        self.params.declare_table(self.table)
        self.params.finish()


def test_declare_table_declares_every_row_and_maps_values_back(ros_context):
    node = _TableNode(context=ros_context, parameter_overrides=[
        Parameter('core.gain', value=3.0)])
    with node_with_probe(node, ros_context) as (executor, probe):
        assert node.cores[-1].gain == 3.0 and node.cores[-1].mode == 'a'
        descriptor = node.describe_parameter('core.gain')
        assert descriptor.floating_point_range[0].to_value == 10.0
        assert '[1]' in descriptor.description
        assert node.describe_parameter('rate_hz').read_only
        client = probe.create_client(SetParameters, '/table_node/set_parameters')
        assert client.wait_for_service(timeout_sec=10.0)
        result = _set(executor, client, node, 'core.gain', 11.0)
        assert not result.successful and 'range' in result.reason
        result = _set(executor, client, node, 'core.mode', 'b')
        assert result.successful, result.reason
        assert wait_for(executor, lambda: node.cores[-1].mode == 'b', 10.0)
        assert node.cores[-1].gain == 3.0
