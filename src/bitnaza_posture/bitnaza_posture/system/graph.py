"""
The graph of a whole-robot run, described once for both paths.

:class:`GraphSpec` says what runs: the robot's stand-in (``mock``, ``mock_wire`` or the
``robot``), the leg controllers (``funnel`` or ``impedance``), the mock's course, speed and
noise seed, and the funnel set of all six legs. Bringup's parameters map onto it (its
parameter table takes its defaults from here) and the fast path
(``closed_loop.run_robot_fast``) builds one from its arguments: both check it with
:meth:`GraphSpec.validate` and take the funnel controllers' parameters from
:meth:`GraphSpec.funnel_parameters`.

:func:`describe` lists the real-time graph's nodes (ROS-free :class:`NodeSpec` rows: which
node, its namespace, its parameter file, its overrides); :func:`build_nodes` creates them.
Each node keeps its own parameter file from ``share/<pkg>/config`` and stays runnable alone
with ``ros2 run``.
"""
import os
from dataclasses import dataclass
from typing import List, Optional, Tuple

from bitnaza_msgs_py import contract
from bitnaza_posture.funnel import (DEFAULT_A_N, DEFAULT_B_PER_S, DEFAULT_XI_N,
                                    FunnelParameters, make_parameters)

HARDWARE = ('mock', 'mock_wire', 'robot')
CONTROLLERS = ('funnel', 'impedance')


@dataclass(frozen=True)
class GraphSpec:
    """
    What a whole-robot run consists of.

    :param hardware: what stands for the robot: ``mock`` (the mock robot's topic face),
        ``mock_wire`` (the mock behind the device emulators, the real drivers in the loop)
        or ``robot`` (the drivers on the real devices)
    :param controller: the leg force controllers, ``funnel`` or ``impedance``
    :param course: the mock's course (flat, parallel, separated, rough or a YAML path)
    :param funnel_a_n: funnel a of all six legs [N]
    :param funnel_b_per_s: funnel b [1/s]
    :param funnel_xi_n: funnel xi [N]
    :param start_delay_s: the mock robot stands this long after the legs' enable (bringup;
        the fast path starts driving at once)
    :param speed_m_per_s: the mock robot's forward speed
    :param seed: the mock's noise seed (and the rough course's)
    :param sim_time: the mock is the graph's clock (/clock, use_sim_time); mock only
    :param params_files: parameter files every node of the graph loads after its own config
        file, later ones winning: the robot's bus and port settings, the tare offsets
        (``/legs/tare``), ``leg_identify``'s controller file. A file's sections apply to the
        nodes they name (``leg_can_driver``, ``/**/funnel_controller``, ``/**``); the
        graph's own values (the funnel set, the leg numbers, the mock's course) still win
    """

    hardware: str = 'mock'
    controller: str = 'funnel'
    course: str = 'parallel'
    funnel_a_n: float = DEFAULT_A_N
    funnel_b_per_s: float = DEFAULT_B_PER_S
    funnel_xi_n: float = DEFAULT_XI_N
    start_delay_s: float = 3.0
    speed_m_per_s: float = 0.3
    seed: int = 1
    sim_time: bool = False
    params_files: Tuple[str, ...] = ()

    @property
    def funnel(self) -> Tuple[float, float, float]:
        """Return the funnel set [a, b, xi]."""
        return (self.funnel_a_n, self.funnel_b_per_s, self.funnel_xi_n)

    @property
    def mock(self) -> bool:
        """Return whether the mock robot stands for the robot."""
        return self.hardware != 'robot'

    def problem(self) -> Optional[str]:
        """Return why this graph cannot run (None: it can)."""
        if self.hardware not in HARDWARE:
            return f'hardware must be one of {HARDWARE}, got {self.hardware!r}'
        if self.controller not in CONTROLLERS:
            return f'controller must be funnel or impedance, got {self.controller!r}'
        if self.sim_time and not self.mock:
            return 'sim_time needs mock hardware (mock or mock_wire)'
        for path in self.params_files:
            if not os.path.isfile(path):
                return f'params_files: no such file {path!r}'
        return None

    def validate(self) -> None:
        """Raise ValueError with the reason when this graph cannot run."""
        reason = self.problem()
        if reason:
            raise ValueError(reason)

    def funnel_parameters(self, **options: float) -> FunnelParameters:
        """Return every leg's funnel parameters: this set, the rest default or ``options``."""
        return make_parameters(float(self.funnel_a_n), float(self.funnel_b_per_s),
                               float(self.funnel_xi_n), **options)


@dataclass(frozen=True)
class NodeSpec:
    """
    One node of the real-time graph.

    :param role: ``hardware``, ``planner`` or ``controller``
    :param node: the node class as ``module:Class``
    :param package: the package whose ``share/<package>/config`` holds the parameter file
    :param params_file: the node's parameter file
    :param namespace: the node's namespace
    :param overrides: parameter overrides (name, value), applied after the file
    """

    role: str
    node: str
    package: str
    params_file: str
    namespace: str = '/'
    overrides: Tuple[Tuple[str, object], ...] = ()


MOCK_HARDWARE = 'bitnaza_drivers.mock.mock_hardware_node:MockHardwareNode'
PLANNER = 'bitnaza_posture.posture_planner_node:PosturePlannerNode'
CONTROLLER_NODES = {
    'funnel': ('bitnaza_posture.funnel_controller_node:FunnelControllerNode',
               'funnel_controller.yaml'),
    'impedance': ('bitnaza_posture.impedance_controller_node:ImpedanceControllerNode',
                  'impedance_controller.yaml'),
}


def mock_overrides(spec: GraphSpec) -> Tuple[Tuple[str, object], ...]:
    """Return the mock robot's parameter overrides of a graph."""
    overrides: Tuple[Tuple[str, object], ...] = (
        ('course', spec.course), ('drive_after_enable', True),
        ('start_delay_s', spec.start_delay_s), ('speed_m_per_s', spec.speed_m_per_s),
        ('seed', spec.seed))
    # With sim_time the mock publishes /clock and every other node follows it.
    return overrides + ((('sim_time', True),) if spec.sim_time else ())


def describe(spec: GraphSpec) -> List[NodeSpec]:
    """
    Return the nodes of the real-time graph, hardware first (``mock_wire``: see there).

    ``mock_wire`` is one row standing for the mock behind the emulators and the two real
    drivers (``bitnaza_drivers.mock.mock_wire.build_mock_wire_graph`` builds them).
    """
    spec.validate()
    clock: Tuple[Tuple[str, object], ...] = (('use_sim_time', True),) if spec.sim_time else ()
    nodes: List[NodeSpec] = []
    if spec.hardware == 'mock':
        nodes.append(NodeSpec('hardware', MOCK_HARDWARE, 'bitnaza_drivers',
                              'mock_hardware.yaml', overrides=mock_overrides(spec)))
    elif spec.hardware == 'mock_wire':
        nodes.append(NodeSpec('hardware', 'bitnaza_drivers.mock.mock_wire:'
                              'build_mock_wire_graph', 'bitnaza_drivers', 'mock_hardware.yaml',
                              overrides=mock_overrides(spec)))
    else:
        nodes.append(NodeSpec('hardware', 'bitnaza_drivers.imu.mti300_node:Mti300DriverNode',
                              'bitnaza_drivers', 'mti300_driver.yaml'))
        nodes.append(NodeSpec('hardware', 'bitnaza_drivers.legs.leg_can_node:'
                              'LegCanDriverNode', 'bitnaza_drivers', 'leg_can_driver.yaml'))
    nodes.append(NodeSpec('planner', PLANNER, 'bitnaza_posture', 'posture_planner.yaml',
                          overrides=clock))
    node, params_file = CONTROLLER_NODES[spec.controller]
    for leg in contract.LEG_NUMBERS:
        overrides: Tuple[Tuple[str, object], ...] = (('leg', leg),)
        if spec.controller == 'funnel':
            overrides += (('funnel.a', spec.funnel_a_n), ('funnel.b', spec.funnel_b_per_s),
                          ('funnel.xi', spec.funnel_xi_n))
        nodes.append(NodeSpec('controller', node, 'bitnaza_posture', params_file,
                              contract.leg_namespace(leg), overrides + clock))
    return nodes


def _node_class(path: str):
    # The classes by name, so that describe() stays free of rclpy and of the mock; the
    # names are the ones test_layers allows system/ to import.
    module_name, _, name = path.partition(':')
    if module_name == 'bitnaza_drivers.mock.mock_hardware_node':
        from bitnaza_drivers.mock.mock_hardware_node import MockHardwareNode
        return MockHardwareNode
    if module_name == 'bitnaza_drivers.mock.mock_wire':
        from bitnaza_drivers.mock.mock_wire import build_mock_wire_graph
        return build_mock_wire_graph
    if module_name == 'bitnaza_drivers.imu.mti300_node':
        from bitnaza_drivers.imu.mti300_node import Mti300DriverNode
        return Mti300DriverNode
    if module_name == 'bitnaza_drivers.legs.leg_can_node':
        from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
        return LegCanDriverNode
    if module_name == 'bitnaza_posture.posture_planner_node':
        from bitnaza_posture.posture_planner_node import PosturePlannerNode
        return PosturePlannerNode
    if module_name == 'bitnaza_posture.funnel_controller_node':
        from bitnaza_posture.funnel_controller_node import FunnelControllerNode
        return FunnelControllerNode
    if module_name == 'bitnaza_posture.impedance_controller_node':
        from bitnaza_posture.impedance_controller_node import ImpedanceControllerNode
        return ImpedanceControllerNode
    raise ValueError(f'no node {path!r} in the graph builder')


def build_nodes(spec: GraphSpec, context=None) -> list:
    """Create the nodes of :func:`describe` (rclpy Nodes) in the given rclpy context."""
    from rclpy.parameter import Parameter

    from bitnaza_msgs_py.config import node_cli_args
    nodes = []
    for row in describe(spec):
        factory = _node_class(row.node)
        overrides = [Parameter(name, value=value) for name, value in row.overrides]
        if row.node.endswith(':build_mock_wire_graph'):
            nodes += factory(context=context, mock_overrides=overrides,
                             params_files=spec.params_files)
            continue
        nodes.append(factory(context=context, namespace=row.namespace,
                             cli_args=node_cli_args(row.package, row.params_file,
                                                    spec.params_files),
                             parameter_overrides=overrides))
    return nodes
