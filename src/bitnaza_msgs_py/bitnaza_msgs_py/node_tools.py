"""
Small rclpy helpers that every BITNAZA node shares.

Parameter declaration with descriptors, validated live parameter changes, a diagnostics
publisher and the Jazzy ``main()``.

Usage in a node::

    self.params = ParameterSet(self, on_change=self._apply)
    self.params.declare_float('funnel.a', 750.0, 'funnel amplitude a', 'N', 1e-3, 1e5)
    self.params.add_check(self._cross_check)   # returns a reason string or None
    self.params.finish()                       # registers the callback, applies once

Validation (range, type, cross-parameter checks) runs in the
``add_on_set_parameters_callback``; a rejected set returns
``SetParametersResult(successful=False, reason=...)``, exactly what ``ros2 param set``
prints. Accepted changes are applied by ``on_change(values)`` after they are stored,
i.e. on the next tick of the node.
"""
import gc
import math
import sys
from typing import Callable, Dict, List, Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.qos import qos_for


class ParameterSet:
    """Declares a node's parameters with descriptors and validates changes."""

    def __init__(self, node: Node, on_change: Optional[Callable[[Dict[str, object]], None]]
                 = None):
        self._node = node
        self._on_change = on_change
        self._specs: Dict[str, dict] = {}
        self._checks: List[Callable[[Dict[str, object]], Optional[str]]] = []
        self.values: Dict[str, object] = {}
        node.add_on_set_parameters_callback(self._validate)
        node.add_post_set_parameters_callback(self._post_set)
        self._ready = False

    # -- declaration ---------------------------------------------------------------------
    def declare_float(self, name: str, default: float, description: str, unit: str,
                      low: float, high: float, read_only: bool = False,
                      open_low: bool = False, open_high: bool = False) -> float:
        """Declare a double parameter in [low, high] (open ends with ``open_*``)."""
        bounds = f'({low}' if open_low else f'[{low}'
        bounds += f', {high})' if open_high else f', {high}]'
        descriptor = ParameterDescriptor(
            name=name, type=ParameterType.PARAMETER_DOUBLE, read_only=read_only,
            description=f'{description} [{unit}], range {bounds}',
            floating_point_range=[FloatingPointRange(from_value=float(low),
                                                     to_value=float(high), step=0.0)])
        self._specs[name] = dict(kind='float', low=low, high=high, open_low=open_low,
                                 open_high=open_high)
        value = self._node.declare_parameter(name, float(default), descriptor).value
        self.values[name] = value
        return value

    def declare_int(self, name: str, default: int, description: str, low: int, high: int,
                    read_only: bool = False) -> int:
        """Declare an integer parameter in [low, high]."""
        descriptor = ParameterDescriptor(
            name=name, type=ParameterType.PARAMETER_INTEGER, read_only=read_only,
            description=f'{description}, range [{low}, {high}]',
            integer_range=[IntegerRange(from_value=int(low), to_value=int(high), step=1)])
        self._specs[name] = dict(kind='int', low=low, high=high)
        value = self._node.declare_parameter(name, int(default), descriptor).value
        self.values[name] = value
        return value

    def declare_bool(self, name: str, default: bool, description: str,
                     read_only: bool = False) -> bool:
        """Declare a boolean parameter."""
        descriptor = ParameterDescriptor(name=name, type=ParameterType.PARAMETER_BOOL,
                                         description=description, read_only=read_only)
        self._specs[name] = dict(kind='bool')
        value = self._node.declare_parameter(name, bool(default), descriptor).value
        self.values[name] = value
        return value

    def declare_string(self, name: str, default: str, description: str,
                       choices: Optional[List[str]] = None, read_only: bool = False) -> str:
        """Declare a string parameter, optionally restricted to ``choices``."""
        text = description + (f', one of {choices}' if choices else '')
        descriptor = ParameterDescriptor(name=name, type=ParameterType.PARAMETER_STRING,
                                         description=text, read_only=read_only)
        self._specs[name] = dict(kind='str', choices=choices)
        value = self._node.declare_parameter(name, str(default), descriptor).value
        self.values[name] = value
        return value

    def declare_float_list(self, name: str, default: List[float], description: str,
                           unit: str, length: Optional[int] = None,
                           read_only: bool = False) -> List[float]:
        """Declare a double-array parameter (finite values, optional fixed length)."""
        descriptor = ParameterDescriptor(
            name=name, type=ParameterType.PARAMETER_DOUBLE_ARRAY, read_only=read_only,
            description=f'{description} [{unit}]' + (f', {length} values' if length else ''))
        self._specs[name] = dict(kind='float_list', length=length)
        value = list(self._node.declare_parameter(name, [float(v) for v in default],
                                                  descriptor).value)
        self.values[name] = value
        return value

    def add_check(self, check: Callable[[Dict[str, object]], Optional[str]]) -> None:
        """Add a cross-parameter check: given the would-be values, return a reason or None."""
        self._checks.append(check)

    def finish(self) -> None:
        """End declaration: reject the start-up values if invalid, then apply them once."""
        reason = self._check_all(dict(self.values))
        if reason:
            raise ValueError(f'invalid parameters at start-up: {reason}')
        self._ready = True
        if self._on_change:
            self._on_change(dict(self.values))

    # -- validation ----------------------------------------------------------------------
    def _check_one(self, name: str, value) -> Optional[str]:
        spec = self._specs[name]
        kind = spec['kind']
        if kind == 'float':
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return f'{name} must be a number, got {value!r}'
            value = float(value)
            if not math.isfinite(value):
                return f'{name} must be finite, got {value!r}'
            low, high = spec['low'], spec['high']
            if value < low or (spec['open_low'] and value == low):
                return f'{name} = {value} is below its range (must be ' \
                       f'{">" if spec["open_low"] else ">="} {low})'
            if value > high or (spec['open_high'] and value == high):
                return f'{name} = {value} is above its range (must be ' \
                       f'{"<" if spec["open_high"] else "<="} {high})'
        elif kind == 'int':
            if isinstance(value, bool) or not isinstance(value, int):
                return f'{name} must be an integer, got {value!r}'
            if not spec['low'] <= value <= spec['high']:
                return f'{name} = {value} is outside [{spec["low"]}, {spec["high"]}]'
        elif kind == 'bool':
            if not isinstance(value, bool):
                return f'{name} must be true or false, got {value!r}'
        elif kind == 'str':
            if not isinstance(value, str):
                return f'{name} must be a string, got {value!r}'
            if spec['choices'] and value not in spec['choices']:
                return f'{name} = {value!r} is not one of {spec["choices"]}'
        elif kind == 'float_list':
            values = list(value)
            if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                return f'{name} must hold finite numbers, got {values!r}'
            if spec['length'] and len(values) != spec['length']:
                return f'{name} needs {spec["length"]} values, got {len(values)}'
        return None

    def _check_all(self, values: Dict[str, object], cross: bool = True) -> Optional[str]:
        for name, value in values.items():
            if name in self._specs:
                reason = self._check_one(name, value)
                if reason:
                    return reason
        if not cross:
            return None
        for check in self._checks:
            reason = check(values)
            if reason:
                return reason
        return None

    def _validate(self, parameters) -> SetParametersResult:
        proposed = dict(self.values)
        for p in parameters:
            if p.name not in self._specs:
                continue     # not ours (use_sim_time, ...): leave it to rclpy
            value = p.value
            if self._specs[p.name]['kind'] == 'float' and isinstance(value, int) \
                    and not isinstance(value, bool):
                value = float(value)
            proposed[p.name] = value
        # While declaring, only per-parameter checks: cross checks need every value.
        reason = self._check_all(proposed, cross=self._ready)
        if reason:
            self._node.get_logger().warning(f'parameter change rejected: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _post_set(self, parameters) -> None:
        changed = False
        for p in parameters:
            if p.name in self._specs:
                self.values[p.name] = p.value if self._specs[p.name]['kind'] != 'float' \
                    else float(p.value)
                changed = True
        if changed and self._ready and self._on_change:
            self._on_change(dict(self.values))


class DiagnosticsPublisher:
    """Publishes one node's DiagnosticArray on /diagnostics."""

    def __init__(self, node: Node, topic: str = contract.DIAGNOSTICS.name):
        self._node = node
        self._pub = node.create_publisher(DiagnosticArray, topic,
                                          qos_for(contract.DIAGNOSTICS))

    def publish(self, statuses) -> None:
        """Publish a list of DiagnosticStatus with the node's clock as stamp."""
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = list(statuses)
        self._pub.publish(msg)


def make_executor(kind: str = 'auto', context=None):
    """
    Return the executor the suite uses.

    ``context`` is the rclpy Context (None: the default one). ``events`` (and ``auto``, the
    suite's choice) is rclpy.experimental.EventsExecutor, several times cheaper here than
    ``single``, the SingleThreadedExecutor, for a 250 Hz loop. Spin either with
    :func:`spin_until_shutdown`, never with ``EventsExecutor.spin()`` (see there).
    """
    if kind in ('auto', 'events'):
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        return rclpy.executors.SingleThreadedExecutor(context=context)
    raise ValueError(f'unknown executor {kind!r} (auto, events or single)')


def spin_until_shutdown(executor, context=None, step_s: float = 0.1) -> None:
    """
    Spin ``executor`` until its context shuts down (Ctrl-C, ``rclpy.shutdown``).

    ``EventsExecutor.spin()`` of the Jazzy rclpy on PyPI (7.1.6) never answers the
    parameter services that ``ros2 param set`` calls, ignores Ctrl-C and burns a core
    idle (measured here; ros2/rclpy#1613 fixed async service callbacks in 7.1.11);
    ``spin_once`` in a loop has none of these problems, with either executor.
    """
    context = context or rclpy.get_default_context()
    while context.ok():
        executor.spin_once(timeout_sec=step_s)


def run_node(node_factory: Callable[..., Node], args=None, executor_kind: str = 'auto') -> int:
    """
    Run one node the Jazzy way; return the process exit code.

    ``rclpy.init``; build the node; spin; on Ctrl-C or external shutdown end quietly;
    always destroy the node and ``try_shutdown``. A node whose start-up parameters are
    invalid (ValueError, ParameterException) exits with code 2 and the reason, not a traceback.
    """
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = node_factory()
        executor = make_executor(executor_kind)
        executor.add_node(node)
        # Keep the start-up objects out of the collector's way (no long pauses mid-run).
        gc.collect()
        gc.freeze()
        spin_until_shutdown(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException) as exc:
        print(f'[{getattr(node, "get_name", lambda: "node")()}] {exc}', file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
