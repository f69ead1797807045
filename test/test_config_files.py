"""
Every parameter file in config/ loads into its node, and every key in it is declared.

ROS silently ignores undeclared keys in a parameter file (a typo then changes nothing), and a
type mismatch only shows at declaration: this test loads each file with ``--params-file``
exactly as ``ros2 run ... --params-file`` does, then checks each key is declared and holds
the file's value.
"""
import glob
import importlib
import os

import pytest
import yaml

pytestmark = pytest.mark.ros

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))

# file -> (module, class, namespace, extra constructor kwargs factory)
NODES = {
    'funnel_controller.yaml': ('bitnaza_posture.funnel_controller_node', 'FunnelControllerNode',
                               '/leg_4', {'leg': 4}),
    'impedance_controller.yaml': ('bitnaza_posture.impedance_controller_node',
                                  'ImpedanceControllerNode', '/leg_5', {'leg': 5}),
    'posture_planner.yaml': ('bitnaza_posture.posture_planner_node', 'PosturePlannerNode',
                             '/', {}),
    'mock_hardware.yaml': ('bitnaza_drivers.mock.mock_hardware_node', 'MockHardwareNode', '/', {}),
    'mti300_driver.yaml': ('bitnaza_drivers.imu.mti300_node', 'Mti300DriverNode', '/',
                           {'port': '/nonexistent/config_test_tty'}),
    'leg_can_driver.yaml': ('bitnaza_drivers.legs.leg_can_node', 'LegCanDriverNode', '/',
                            {'interface': 'virtual', 'channel': 'config_test'}),
    'bringup.yaml': ('bitnaza_posture.system.bringup', 'BringupNode', '/', {}),
}


def _flatten(prefix, tree, out):
    for key, value in tree.items():
        name = f'{prefix}.{key}' if prefix else str(key)
        if isinstance(value, dict):
            _flatten(name, value, out)
        else:
            out[name] = value
    return out


def _file_parameters(path):
    with open(path, encoding='utf-8') as handle:
        document = yaml.safe_load(handle)
    params = {}
    for block in document.values():
        _flatten('', block.get('ros__parameters', {}), params)
    return params


def test_every_parameter_file_has_a_node():
    files = {os.path.basename(p) for p in glob.glob(os.path.join(TOP, 'config', '*.yaml'))}
    assert files == set(NODES), f'files without a node entry here: {files - set(NODES)}'


@pytest.mark.parametrize('filename', sorted(NODES))
def test_parameter_file_keys_are_declared(filename, ros_context):
    from rclpy.parameter import Parameter
    path = os.path.join(TOP, 'config', filename)
    module_name, class_name, namespace, overrides = NODES[filename]
    node_class = getattr(importlib.import_module(module_name), class_name)
    expected = _file_parameters(path)
    assert expected, f'{filename} sets no parameters'
    node = node_class(context=ros_context, namespace=namespace,
                      cli_args=['--ros-args', '--params-file', path],
                      parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    try:
        undeclared = [k for k in expected if not node.has_parameter(k)]
        assert not undeclared, f'{filename}: keys the node does not declare: {undeclared}'
        for key, value in expected.items():
            if key in overrides:
                continue
            actual = node.get_parameter(key).value
            if isinstance(value, list):
                actual = list(actual)
            assert actual == value, f'{filename}: {key} = {actual!r}, file says {value!r}'
    finally:
        node.destroy_node()
