"""
Random parameter sets through a node's real parameter services (a test tool).

``fuzz_parameters`` sets tiny, huge, boundary, out-of-range, non-finite and wrongly typed
values through ``<node>/set_parameters`` and ``set_parameters_atomically``, exactly what
``ros2 param set`` calls, and checks after each answer that the node is alive and that the
caller's ``check()`` holds (for example: every command published so far is finite and
bounded). Exceptions that escape the executor (a parameter callback that raises) are
caught and reported, not raised, so one run reports every case that breaks the node.
Deterministic for a given seed. :func:`parameter_sets` gives the same values as a
hypothesis strategy, and :class:`ParameterClient` sets one drawn set, for property tests
(hypothesis is a test dependency; it is imported only there).
"""
import math
import random
import re
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Sequence

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.node import Node
from rclpy.parameter import Parameter

TINY_AND_HUGE = (1e-300, 5e-324, -1e-300, -5e-324, 1e300, -1e300, 1.7e308, -1.7e308, 0.0,
                 -0.0, -1.0, 1.0)
NON_FINITE = (math.nan, math.inf, -math.inf)
_CHOICES = re.compile(r'one of \[([^\]]*)\]')
_fuzzer_count = 0


@dataclass
class ParameterFuzzReport:
    """What a fuzz run saw: counts, exceptions and the caller's failed checks."""

    cases: int = 0
    accepted: int = 0
    rejected: int = 0
    unanswered: int = 0
    exceptions: List[str] = field(default_factory=list)
    failures: List[str] = field(default_factory=list)
    accepted_sets: List[str] = field(default_factory=list)

    def __str__(self) -> str:
        """Return a one-line summary."""
        return (f'{self.cases} cases: {self.accepted} accepted, {self.rejected} rejected, '
                f'{self.unanswered} unanswered, {len(self.exceptions)} exceptions, '
                f'{len(self.failures)} failed checks')


def _double_values(rng: random.Random, d: ParameterDescriptor, current: float) -> float:
    if d.floating_point_range:
        low, high = d.floating_point_range[0].from_value, d.floating_point_range[0].to_value
        span = high - low
        pick = rng.choice(('in', 'in', 'in', 'low', 'high', 'below', 'above', 'special',
                           'special', 'nonfinite', 'near'))
        if pick == 'in':
            if low > 0 and high / low > 1e3 and rng.random() < 0.5:
                return math.exp(rng.uniform(math.log(low), math.log(high)))
            return rng.uniform(low, high)
        if pick == 'low':
            return low
        if pick == 'high':
            return high
        if pick == 'below':
            return low - max(abs(span) * 1e-6, 1e-12)
        if pick == 'above':
            return high + max(abs(span) * 1e-6, 1e-12)
        if pick == 'near':
            return current * (1.0 + rng.choice((-1e-9, 1e-9, -0.5, 0.5, 10.0)))
    if rng.random() < 0.25:
        return rng.choice(NON_FINITE)
    return rng.choice(TINY_AND_HUGE)


def _integer_values(rng: random.Random, d: ParameterDescriptor, current: int) -> int:
    if d.integer_range and rng.random() < 0.7:
        low, high = d.integer_range[0].from_value, d.integer_range[0].to_value
        return rng.choice((low, high, low - 1, high + 1, rng.randint(low, high),
                           rng.randint(low, high)))
    return rng.choice((0, -1, 1, 2 ** 31, -(2 ** 31), 2 ** 62, current))


def random_value(rng: random.Random, descriptor: ParameterDescriptor, current):
    """Return a value to try for a parameter of this descriptor (sometimes of a wrong type)."""
    kind = descriptor.type
    if rng.random() < 0.05:
        return rng.choice(('nonsense', True, 7, 1.5, [1.0, 2.0]))
    if kind == ParameterType.PARAMETER_DOUBLE:
        return _double_values(rng, descriptor, float(current))
    if kind == ParameterType.PARAMETER_INTEGER:
        return _integer_values(rng, descriptor, int(current))
    if kind == ParameterType.PARAMETER_BOOL:
        return rng.random() < 0.5
    if kind == ParameterType.PARAMETER_STRING:
        match = _CHOICES.search(descriptor.description or '')
        choices = [c.strip().strip('\'"') for c in match.group(1).split(',')] if match else []
        options = choices + [current, '', 'nonsense', 'x' * 300]
        return rng.choice(options)
    if kind == ParameterType.PARAMETER_DOUBLE_ARRAY:
        values = [float(v) for v in current]
        pick = rng.choice(('same', 'one', 'one', 'short', 'long', 'empty'))
        if pick == 'one' and values:
            i = rng.randrange(len(values))
            values[i] = rng.choice(TINY_AND_HUGE + NON_FINITE + (values[i] * 2.0,))
        elif pick == 'short':
            values = values[:-1]
        elif pick == 'long':
            values = values + [0.0]
        elif pick == 'empty':
            values = []
        return values
    return current


def _spin(executor, report: ParameterFuzzReport, seconds: float,
          until: Optional[Callable[[], bool]] = None) -> bool:
    deadline = time.monotonic() + seconds
    while True:
        if until is not None and until():
            return True
        if time.monotonic() >= deadline:
            return until is None
        try:
            executor.spin_once(timeout_sec=0.005)
        except Exception:  # the point of the tool: count what escapes the executor
            report.exceptions.append(traceback.format_exc(limit=6))


def fuzz_parameters(executor, target_node: Node, cases: int = 200, seed: int = 1,
                    names: Optional[Sequence[str]] = None,
                    check: Optional[Callable[[], Optional[str]]] = None,
                    settle_s: float = 0.02, answer_timeout_s: float = 5.0,
                    skip: Sequence[str] = ('use_sim_time',)) -> ParameterFuzzReport:
    """
    Set random parameter values on ``target_node`` through its services; return the report.

    :param executor: an executor that spins ``target_node`` (and whatever it talks to)
    :param target_node: the node under test
    :param cases: number of set requests
    :param seed: random seed (the run is deterministic for a seed)
    :param names: the parameters to fuzz (None: every parameter the node declared)
    :param check: called after each answer; returns a failure description or None
    :param settle_s: spin this long after each answer before ``check()``
    :param answer_timeout_s: a request not answered in this time counts as unanswered
    :param skip: parameters left alone (``use_sim_time`` stops a node's timers)
    """
    global _fuzzer_count
    _fuzzer_count += 1
    rng = random.Random(seed)
    report = ParameterFuzzReport()
    fqn = target_node.get_fully_qualified_name()
    all_names = list(names) if names is not None else sorted(
        n for n in target_node._parameters.keys() if n not in skip)
    descriptors = dict(zip(all_names, target_node.describe_parameters(all_names)))
    client_node = Node(f'param_fuzzer_{_fuzzer_count}', context=target_node.context)
    executor.add_node(client_node)
    set_client = client_node.create_client(SetParameters, f'{fqn}/set_parameters')
    atomic_client = client_node.create_client(SetParametersAtomically,
                                              f'{fqn}/set_parameters_atomically')
    get_client = client_node.create_client(GetParameters, f'{fqn}/get_parameters')
    try:
        if not _spin(executor, report, 10.0, until=lambda: set_client.service_is_ready()
                     and atomic_client.service_is_ready() and get_client.service_is_ready()):
            report.unanswered += 1
            report.failures.append(f'{fqn}: parameter services never appeared')
            return report
        for case in range(cases):
            chosen = rng.sample(all_names, k=min(len(all_names), rng.randint(1, 3)))
            params = []
            for name in chosen:
                current = target_node.get_parameter(name).value
                value = random_value(rng, descriptors[name], current)
                params.append(Parameter(name, value=value).to_parameter_msg())
            atomic = len(params) > 1 and rng.random() < 0.5
            if atomic:
                future = atomic_client.call_async(
                    SetParametersAtomically.Request(parameters=params))
            else:
                future = set_client.call_async(SetParameters.Request(parameters=params))
            report.cases += 1
            if not _spin(executor, report, answer_timeout_s, until=future.done) \
                    or future.result() is None:
                report.unanswered += 1
                report.failures.append(f'case {case}: no answer to {_describe(params)}')
                continue
            results = [future.result().result] if atomic else future.result().results
            ok = [r.successful for r in results]
            report.accepted += sum(ok)
            report.rejected += len(ok) - sum(ok)
            if any(ok):
                report.accepted_sets.append(_describe(params))
            _spin(executor, report, settle_s)
            if check is not None:
                failure = check()
                if failure:
                    report.failures.append(f'case {case} after {_describe(params)}: {failure}')
        # The node still answers at the end.
        future = get_client.call_async(GetParameters.Request(names=all_names[:1]))
        if not _spin(executor, report, answer_timeout_s, until=future.done):
            report.unanswered += 1
            report.failures.append('the node no longer answers get_parameters')
    finally:
        executor.remove_node(client_node)
        client_node.destroy_node()
    return report


class ParameterClient:
    """
    Sets parameters of one node through its services and spins until the answer.

    Exceptions that escape the executor while waiting are collected in ``exceptions``.
    """

    def __init__(self, executor, target_node: Node, answer_timeout_s: float = 5.0) -> None:
        global _fuzzer_count
        _fuzzer_count += 1
        self._executor = executor
        self._timeout_s = answer_timeout_s
        self._report = ParameterFuzzReport()
        fqn = target_node.get_fully_qualified_name()
        self.node = Node(f'param_client_{_fuzzer_count}', context=target_node.context)
        executor.add_node(self.node)
        self._set = self.node.create_client(SetParameters, f'{fqn}/set_parameters')
        self._get = self.node.create_client(GetParameters, f'{fqn}/get_parameters')
        if not _spin(executor, self._report, 10.0, until=lambda: self._set.service_is_ready()
                     and self._get.service_is_ready()):
            self.close()
            raise TimeoutError(f'{fqn}: parameter services never appeared')

    @property
    def exceptions(self) -> List[str]:
        """Return the exceptions that escaped the executor so far."""
        return self._report.exceptions

    def set(self, pairs, settle_s: float = 0.02) -> Optional[List[bool]]:
        """Set ``[(name, value), ...]``; return each one's success (None: no answer)."""
        params = [Parameter(name, value=value).to_parameter_msg() for name, value in pairs]
        future = self._set.call_async(SetParameters.Request(parameters=params))
        if not _spin(self._executor, self._report, self._timeout_s, until=future.done) \
                or future.result() is None:
            return None
        _spin(self._executor, self._report, settle_s)
        return [r.successful for r in future.result().results]

    def alive(self, name: str) -> bool:
        """Return whether the node answers a get_parameters call for ``name``."""
        future = self._get.call_async(GetParameters.Request(names=[name]))
        return _spin(self._executor, self._report, self._timeout_s, until=future.done) \
            and future.result() is not None

    def close(self) -> None:
        """Remove and destroy the client node."""
        self._executor.remove_node(self.node)
        self.node.destroy_node()


def value_strategy(descriptor: ParameterDescriptor, current):
    """Return a hypothesis strategy of values to try for a parameter of this descriptor."""
    from hypothesis import strategies as st
    extremes = st.sampled_from(TINY_AND_HUGE + NON_FINITE)
    wrong_type = st.sampled_from(('nonsense', True, 7, 1.5, [1.0, 2.0]))
    kind = descriptor.type
    if kind == ParameterType.PARAMETER_DOUBLE:
        options = [extremes, st.floats(allow_nan=True, allow_infinity=True)]
        if descriptor.floating_point_range:
            r = descriptor.floating_point_range[0]
            options += [st.floats(r.from_value, r.to_value), st.floats(r.from_value, r.to_value),
                        st.sampled_from((r.from_value, r.to_value))]
        return st.one_of(*options, wrong_type)
    if kind == ParameterType.PARAMETER_INTEGER:
        options = [st.integers(-(2 ** 63), 2 ** 63 - 1)]
        if descriptor.integer_range:
            r = descriptor.integer_range[0]
            options += [st.integers(r.from_value - 2, r.to_value + 2)] * 2
        return st.one_of(*options, wrong_type)
    if kind == ParameterType.PARAMETER_BOOL:
        return st.one_of(st.booleans(), wrong_type)
    if kind == ParameterType.PARAMETER_STRING:
        match = _CHOICES.search(descriptor.description or '')
        choices = [c.strip().strip('\'"') for c in match.group(1).split(',')] if match else []
        return st.one_of(st.sampled_from(choices + [current, '', 'nonsense']), st.text(max_size=8))
    if kind == ParameterType.PARAMETER_DOUBLE_ARRAY:
        n = len(current)
        return st.lists(st.one_of(st.floats(-1e4, 1e4), extremes), min_size=max(0, n - 1),
                        max_size=n + 1)
    return st.just(current)


def parameter_sets(target_node: Node, names: Optional[Sequence[str]] = None,
                   skip: Sequence[str] = ('use_sim_time', 'start_type_description_service'),
                   max_size: int = 3):
    """Return a hypothesis strategy of ``[(name, value), ...]`` for ``target_node``."""
    from hypothesis import strategies as st
    all_names = list(names) if names is not None else sorted(
        n for n in target_node._parameters.keys() if n not in skip)
    descriptors = dict(zip(all_names, target_node.describe_parameters(all_names)))
    pair = st.sampled_from(all_names).flatmap(lambda n: value_strategy(
        descriptors[n], target_node.get_parameter(n).value).map(lambda v, n=n: (n, v)))
    return st.lists(pair, min_size=1, max_size=max_size, unique_by=lambda p: p[0])


def _describe(params) -> str:
    return ', '.join(f'{p.name}={Parameter.from_parameter_msg(p).value!r}' for p in params)
