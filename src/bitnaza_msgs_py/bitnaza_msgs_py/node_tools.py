"""
Small rclpy helpers that every BITNAZA node shares.

Parameter declaration with descriptors, validated live parameter changes, a diagnostics
publisher and the Jazzy ``main()``.

Usage in a node::

    self.params = ParameterSet(self, on_change=self._apply)
    self.params.declare_table(TABLE)           # bitnaza_msgs_py.parameter_table
    self.params.add_check(self._cross_check)   # returns a reason string or None
    self.params.finish()                       # registers the callback, applies once

Validation (range, type, cross-parameter checks) runs in the
``add_on_set_parameters_callback``; a rejected set returns
``SetParametersResult(successful=False, reason=...)``, exactly what ``ros2 param set``
prints. The node's ``_apply(values)`` maps the values onto the core with
``TABLE.build(values)``. Accepted changes are applied by ``on_change(values)`` after they
are stored, i.e. on the next tick of the node.

Every process ends the same way (:class:`StopSignals`, :func:`run_node`): SIGINT, SIGTERM,
SIGHUP and SIGQUIT only ask the spin loop to end; the loop returns, every node's
``destroy_node`` runs (a driver sends zero velocity and a quick stop there), and the process
exits 0. An exception escaping a callback ends the spin the same way, with exit code 1.
"""
import gc
import math
import signal
import sys
import threading
import traceback
from typing import Callable, Dict, Iterable, List, Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from bitnaza_msgs_py import contract
from bitnaza_msgs_py.parameter_table import ParameterTable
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

    def declare_string_list(self, name: str, default: List[str], description: str,
                            read_only: bool = False) -> List[str]:
        """
        Declare a string-array parameter.

        An empty default is declared by its type: rclpy would take ``[]`` for a byte array
        and then refuse every string list given for it (an override or ``ros2 param set``).
        """
        descriptor = ParameterDescriptor(
            name=name, type=ParameterType.PARAMETER_STRING_ARRAY, read_only=read_only,
            description=description)
        self._specs[name] = dict(kind='str_list')
        initial = [str(v) for v in default] if default else Parameter.Type.STRING_ARRAY
        declared = self._node.declare_parameter(name, initial, descriptor).value
        value = list(declared) if declared is not None else []
        self.values[name] = value
        return value

    def declare_table(self, table: ParameterTable) -> Dict[str, object]:
        """
        Declare every row of ``table`` (see :mod:`bitnaza_msgs_py.parameter_table`).

        Return the declared values (defaults overridden by ``--params-file`` or overrides);
        ``table.build(values)`` maps them onto the core's dataclasses.
        """
        declared = {}
        for row in table:
            p = row.param
            if row.kind == 'float':
                value = self.declare_float(p.name, row.default, p.description, p.unit, p.low,
                                           p.high, read_only=p.read_only,
                                           open_low=p.open_low, open_high=p.open_high)
            elif row.kind == 'int':
                value = self.declare_int(p.name, row.default, p.description, p.low, p.high,
                                         read_only=p.read_only)
            elif row.kind == 'bool':
                value = self.declare_bool(p.name, row.default, p.description,
                                          read_only=p.read_only)
            elif row.kind == 'str':
                value = self.declare_string(p.name, row.default, p.description,
                                            choices=list(p.choices) if p.choices else None,
                                            read_only=p.read_only)
            elif row.kind == 'str_list':
                value = self.declare_string_list(p.name, row.default, p.description,
                                                 read_only=p.read_only)
            else:
                value = self.declare_float_list(p.name, row.default, p.description, p.unit,
                                                length=p.length, read_only=p.read_only)
            declared[p.name] = value
        return declared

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
        elif kind == 'str_list':
            if not all(isinstance(v, str) for v in value):
                return f'{name} must hold strings, got {list(value)!r}'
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

    def _own_value(self, parameter):
        """Return a parameter's value as this set keeps it (floats, lists)."""
        kind = self._specs[parameter.name]['kind']
        value = parameter.value
        if kind == 'float' and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        if kind == 'str_list' and value is None:
            return []          # an empty list, declared by its type (declare_string_list)
        return value

    def _validate(self, parameters) -> SetParametersResult:
        proposed = dict(self.values)
        for p in parameters:
            if p.name not in self._specs:
                continue     # not ours (use_sim_time, ...): leave it to rclpy
            proposed[p.name] = self._own_value(p)
        # While declaring, only per-parameter checks: cross checks need every value.
        try:
            reason = self._check_all(proposed, cross=self._ready)
        except Exception as exc:  # a check that fails must reject, not crash
            reason = f'the values cannot be checked ({type(exc).__name__}: {exc})'
        if reason:
            self._node.get_logger().warning(f'parameter change rejected: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _post_set(self, parameters) -> None:
        changed = False
        for p in parameters:
            if p.name in self._specs:
                self.values[p.name] = self._own_value(p)
                changed = True
        if changed and self._ready and self._on_change:
            try:
                self._on_change(dict(self.values))
            except Exception as exc:  # never let a bad apply end the node
                self._node.get_logger().error(
                    f'accepted parameters could not be applied: {type(exc).__name__}: {exc}')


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


class StopSignals:
    """
    SIGINT, SIGTERM, SIGHUP and SIGQUIT as one request to stop the process.

    rclpy's own handlers shut the context down at once, possibly in the middle of a
    callback (a publish then raises, a traceback is printed) and SIGHUP or SIGQUIT (a
    closed SSH session) kill the process without any clean-up, so a driver would leave the
    drives moving. These handlers only record the request; the spin loop sees it within
    one spin step and returns, and the ``finally`` blocks destroy the nodes. A second
    signal while the process is still stopping raises KeyboardInterrupt, so that a callback
    stuck for good can be interrupted (the ``finally`` blocks still run).
    """

    SIGNALS = tuple(getattr(signal, name) for name in ('SIGINT', 'SIGTERM', 'SIGHUP', 'SIGQUIT')
                    if hasattr(signal, name))

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal_name: Optional[str] = None
        self._previous: Dict[int, object] = {}

    def install(self) -> 'StopSignals':
        """Install the handlers (main thread only); return self."""
        for signum in self.SIGNALS:
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def restore(self) -> None:
        """Put back the handlers that were there before :meth:`install`."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def request(self, name: str = 'request') -> None:
        """Ask the process to stop (what a signal does)."""
        if self.signal_name is None:
            self.signal_name = name
        self._event.set()

    @property
    def requested(self) -> bool:
        """Return whether a stop was asked for."""
        return self._event.is_set()

    def _handle(self, signum, frame) -> None:
        if self._event.is_set():
            raise KeyboardInterrupt(f'{signal.Signals(signum).name} while stopping')
        self.request(signal.Signals(signum).name)


def init_process(args=None, context=None) -> StopSignals:
    """
    ``rclpy.init`` for a process of the suite; return its installed :class:`StopSignals`.

    rclpy's signal handlers are left out (see :class:`StopSignals`).
    """
    signals = StopSignals().install()
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    return signals


def spin_until_shutdown(executor, context=None, step_s: float = 0.1,
                        stop: Optional[StopSignals] = None) -> None:
    """
    Spin ``executor`` until its context shuts down or ``stop`` is requested.

    ``EventsExecutor.spin()`` of the Jazzy rclpy on PyPI (7.1.6) never answers the
    parameter services that ``ros2 param set`` calls, ignores Ctrl-C and burns a core
    idle (measured here; ros2/rclpy#1613 fixed async service callbacks in 7.1.11);
    ``spin_once`` in a loop has none of these problems, with either executor. A stop
    request is seen within ``step_s``.
    """
    context = context or rclpy.get_default_context()
    while context.ok() and not (stop is not None and stop.requested):
        executor.spin_once(timeout_sec=step_s)


def destroy_nodes(nodes: Iterable[Node]) -> None:
    """
    Destroy every node, each even when another one's ``destroy_node`` raises.

    A driver's ``destroy_node`` stops the drives: one failing node must not skip it.
    """
    for node in nodes:
        try:
            node.destroy_node()
        except Exception:  # the next node must still be destroyed
            _print_stderr(f'[{_node_name(node)}] destroy_node failed:\n'
                          f'{traceback.format_exc()}')


def run_node(node_factory: Callable[..., Node], args=None, executor_kind: str = 'auto') -> int:
    """
    Run one node the Jazzy way; return the process exit code.

    ``rclpy.init`` with :class:`StopSignals`; build the node; spin; on a stop signal or an
    external shutdown end quietly (exit code 0); always destroy the node and
    ``try_shutdown``. A node whose start-up parameters are invalid (ValueError,
    ParameterException) exits with code 2 and the reason, not a traceback. An exception
    escaping a callback is printed and ends the process with exit code 1, after
    ``destroy_node`` (so a driver still stops its drives).
    """
    stop = init_process(args=args)
    node = None
    code = 0
    try:
        node = node_factory()
        executor = make_executor(executor_kind)
        executor.add_node(node)
        # Keep the start-up objects out of the collector's way (no long pauses mid-run).
        gc.collect()
        gc.freeze()
        spin_until_shutdown(executor, stop=stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException) as exc:
        if node is None:
            _print_stderr(f'[{_node_name(node)}] {exc}')
            code = 2
        else:
            _print_stderr(f'[{_node_name(node)}] stopping after an error:\n'
                          f'{traceback.format_exc()}')
            code = 1
    except Exception:  # any callback error: stop the hardware, then exit 1
        _print_stderr(f'[{_node_name(node)}] stopping after an error:\n'
                      f'{traceback.format_exc()}')
        code = 1
    finally:
        if node is not None:
            destroy_nodes([node])
        rclpy.try_shutdown()
        stop.restore()
    return code


def _node_name(node) -> str:
    try:
        return node.get_name()
    except Exception:  # no name yet, or the node is gone
        return 'node'


def _print_stderr(text: str) -> None:
    # After SIGHUP the terminal may be gone: a failed write must not skip the clean-up.
    try:
        print(text, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass
