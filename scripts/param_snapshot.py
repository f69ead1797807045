"""
Print every node's declared parameters (name, type, value, read-only, range) as JSON.

``python scripts/param_snapshot.py [--params-files] > snapshot.json``: the nodes of
test/test_config_files.py built with their defaults (or, with ``--params-files``, with
config/*.yaml loaded). Two snapshots taken before and after a refactor of the parameter
declarations must be equal: names, types, defaults, ranges and descriptions' units kept.
"""
import argparse
import importlib
import json
import os
import sys

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
sys.path.insert(0, os.path.join(TOP, 'test'))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--params-files', action='store_true')
    args = parser.parse_args()
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', '99')
    import rclpy
    from rclpy.parameter import Parameter
    from test_config_files import NODES
    context = rclpy.Context()
    rclpy.init(context=context)
    out = {}
    try:
        for filename, (module_name, class_name, namespace, overrides) in sorted(NODES.items()):
            node_class = getattr(importlib.import_module(module_name), class_name)
            cli = ['--ros-args', '--params-file', os.path.join(TOP, 'config', filename)] \
                if args.params_files else None
            node = node_class(context=context, namespace=namespace, cli_args=cli,
                              parameter_overrides=[Parameter(k, value=v)
                                                   for k, v in overrides.items()])
            try:
                entries = {}
                for name in sorted(node._parameters):
                    value = node.get_parameter(name).value
                    descriptor = node.describe_parameter(name)
                    ranges = [(r.from_value, r.to_value) for r in
                              list(descriptor.floating_point_range) +
                              list(descriptor.integer_range)]
                    entries[name] = dict(
                        type=int(descriptor.type), read_only=bool(descriptor.read_only),
                        value=list(value) if hasattr(value, '__len__') and
                        not isinstance(value, str) else value, range=ranges)
                out[f'{class_name}'] = entries
            finally:
                node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    json.dump(out, sys.stdout, indent=1, sort_keys=True, default=str)
    print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
