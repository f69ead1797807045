"""
The mock robot's wire face: the simulator behind the device emulators, real drivers in the loop.

:class:`MockWireNode` (node ``mock_hardware``, the parameters of the topic face,
:data:`~bitnaza_drivers.mock.mock_hardware_node.TABLE`, and its ``config/mock_hardware.yaml``)
runs the shared ROS-free core :class:`~bitnaza_drivers.mock.mock_robot.MockRobot` (simulator,
fault injection, simulated clock) without a supervisor: the real drivers supervise. It
translates between the core and two emulators: an
:class:`~bitnaza_drivers.mock.mti300_emulator.Mti300Emulator` (a pty speaking Xbus, fed from
the core's IMU model at the rate the driver configures) and a
:class:`~bitnaza_drivers.mock.can_emulator.LegCanEmulator` (six CiA 402 drives and six force
sensors on a python-can ``virtual`` bus, fed with the core's measured forces). A timer at
``force_rate_hz`` ticks the core with the drives' target velocities (what the real
``leg_can_driver`` commanded over CAN) and tells the drives the rod state back; the injected
faults reach the emulators through :class:`EmulatorFaults`. The node publishes only
``/legs/foot_trajectory`` (terrain knowledge no driver has) and ``/diagnostics``:
``/imu/data``, ``/legs/force``, ``/legs/cylinder_state`` and the ``/legs/*`` services are the
drivers'.

With ``sim_time: true`` the node publishes ``/clock`` and the core steps a fixed step per
tick, as on the topic face; the drivers stamp on that clock (``use_sim_time``) but keep
their timeouts on monotonic time (against real hardware they must), and the emulators run on
wall time: under load simulated time slows, the CAN and Xbus timing does not.

:func:`build_mock_wire_graph` returns the three nodes: the mock, ``mti300_driver`` on the
emulator's pty symlink and ``leg_can_driver`` on the emulator's virtual channel, each with its
own parameter file and the overrides the wire needs.
"""
import os
import shutil
import sys
import tempfile
import time
import traceback
import uuid
from collections import deque
from typing import cast, Dict, List, Optional, Sequence

import can
import numpy as np
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.legs.cia402 import State
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_drivers.mock.mock_hardware_node import (ClockFace, declare_mock_parameters, MOCK,
                                                     steady_clock, TABLE)
from bitnaza_drivers.mock.mock_robot import build_simulator, MockRobot, MockRobotSettings
from bitnaza_drivers.mock.mti300_emulator import ImuState, Mti300Emulator
from bitnaza_drivers.mock.physics import RobotSimulator
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.config import node_cli_args
from bitnaza_msgs_py.messages import (build_diagnostic_status, build_foot_trajectory,
                                      diagnostic_level)
from bitnaza_msgs_py.node_tools import (destroy_nodes, DiagnosticsPublisher, init_process,
                                        make_executor, ParameterSet, spin_until_shutdown)
from bitnaza_msgs_py.qos import qos_for

_IMU_STATUS_OK = mtdata2.STATUS_SELFTEST_OK | mtdata2.STATUS_ORIENTATION_VALID
EMULATOR_LOG_LENGTH = 256      # frames the emulators keep for tests: bounded in a long run


class EmulatorFaults:
    """The wire face's devices for the core's fault injection: the two emulators."""

    def __init__(self, can_emulator: LegCanEmulator, imu_emulator: Mti300Emulator) -> None:
        """Tell ``can_emulator`` and ``imu_emulator`` when a fault starts and ends."""
        self._can = can_emulator
        self._imu = imu_emulator

    def force_sensor_silent(self, leg: int, on: bool) -> None:
        """Silence the sensor: it sends no frame."""
        self._can.silence_sensor(leg, on)

    def force_sensor_stuck(self, leg: int, on: bool) -> None:
        """Freeze the sensor's rolling counter (the core repeats its value)."""
        self._can.freeze_counter(leg, on)

    def drive_fault(self, leg: int, on: bool) -> None:
        """Send EMCY 0x2310 and FAULT; cleared, the driver still has to recover the drive."""
        if on:
            self._can.inject_drive_fault(leg)
        else:
            self._can.clear_drive_fault(leg)

    def heartbeat_lost(self, leg: int, on: bool) -> None:
        """Stop the drive's heartbeat."""
        self._can.inject_heartbeat_loss(leg, on)

    def imu_unplugged(self, on: bool) -> None:
        """Remove the pty (the driver sees EIO and reconnects with back-off)."""
        if on:
            self._imu.unplug()
        else:
            self._imu.replug()


class MockWireNode(Node):
    """The mock robot behind the MTi-300 and leg CAN emulators (the drivers' wire face)."""

    def __init__(self, simulator: Optional[RobotSimulator] = None,
                 can_channel: Optional[str] = None, imu_link_path: Optional[str] = None,
                 counts_per_metre: float = 1e6, **kwargs) -> None:
        """
        Create the node, the core and the two running emulators.

        :param simulator: a ready simulator (tests); None builds one from the parameters
        :param can_channel: python-can ``virtual`` channel of the legs' bus (None: a fresh
            unique name); the node opens and owns its own Bus object on it
        :param imu_link_path: pty symlink of the IMU (None: in a temporary directory the
            node removes when destroyed)
        :param counts_per_metre: drive units per metre (must match the CAN driver's; see
            :meth:`match_driver`)
        :param kwargs: forwarded to :class:`rclpy.node.Node`
        """
        super().__init__('mock_hardware', **kwargs)
        self._tmpdir: Optional[str] = None
        self.params = ParameterSet(self, on_change=self._apply)
        values = declare_mock_parameters(self.params)
        settings = cast(MockRobotSettings, TABLE.build(values)[MOCK])
        sim = simulator if simulator is not None else build_simulator(settings)
        self.last_imu: Optional[ImuState] = None
        self._cmd = np.zeros(contract.LEG_COUNT)

        # The IMU: a pty whose stored configuration is already the driver's rate.
        if imu_link_path is None:
            self._tmpdir = tempfile.mkdtemp(prefix='mock_wire_')
            imu_link_path = os.path.join(self._tmpdir, 'ttyMTi300')
        rate = int(round(settings.physics.imu.rate_hz))
        stored = mtdata2.driver_output_configuration(rate) if not mtdata2.rate_error(rate) \
            else mtdata2.driver_output_configuration(20)
        self.imu_emulator = Mti300Emulator(imu_link_path, source=self._imu_source,
                                           configuration=stored)
        # The legs: drives as fast as the simulated cylinders, rods where the physics has them.
        self.can_channel = can_channel or f'mock_wire_{uuid.uuid4().hex[:8]}'
        self._can_bus: Optional[can.BusABC] = can.Bus(
            interface='virtual', channel=self.can_channel, receive_own_messages=False)
        self.can_emulator = LegCanEmulator(
            self._can_bus, counts_per_metre=counts_per_metre, external_kinematics=True,
            max_velocity_m_per_s=sim.params.max_rod_velocity_m_per_s,
            extension_m=float(sim.rod_extension_m()[0]))
        # The emulators log what they receive for tests; in a run of hours only the latest.
        self.can_emulator.received = deque(maxlen=EMULATOR_LOG_LENGTH)
        self.imu_emulator.received = deque(maxlen=EMULATOR_LOG_LENGTH)
        self.robot = MockRobot(settings, simulator=sim,
                               devices=EmulatorFaults(self.can_emulator, self.imu_emulator))
        self._publish_rod_state()
        self._feed_forces(sim.force_sample())

        self._clock_face = ClockFace(self, self.robot)
        self._foot_pub = self.create_publisher(JointState, contract.LEGS_FOOT_TRAJECTORY.name,
                                               qos_for(contract.LEGS_FOOT_TRAJECTORY))
        self._diag = DiagnosticsPublisher(self)
        self._enable_client = self.create_client(SetBool, contract.LEGS_ENABLE.name)
        self._enable_future = None
        wall = steady_clock()        # never waits for the /clock this node publishes
        self._wall_timers = [
            self.create_timer(self.robot.period_s, self._tick, clock=wall),
            self.create_timer(1.0 / settings.foot_trajectory_rate_hz,
                              self._publish_foot_trajectory, clock=wall),
            self.create_timer(values['diagnostics_period_s'], self._publish_diag, clock=wall)]
        # Every attribute exists: inject the start-up faults, into the emulators too, before
        # they send their first frame.
        self.params.finish()
        self.imu_emulator.start()
        self.can_emulator.start()
        self.get_logger().info(
            f'mock robot (wire face) on course {sim.course.name!r}: IMU on '
            f'{self.imu_port}, legs on virtual CAN channel {self.can_channel!r}, physics at '
            f'{settings.force_rate_hz} Hz'
            f'{" on the simulated clock (/clock)" if self.robot.clock else ""}')

    # -- the core's state, read by tests and tools ------------------------------------------
    @property
    def simulator(self) -> RobotSimulator:
        """Return the core's simulator."""
        return self.robot.simulator

    @property
    def sim_clock(self):
        """Return the simulated clock (None unless ``sim_time``)."""
        return self.robot.clock

    @property
    def stats(self) -> Dict[str, int]:
        """Return the core's counters (ticks, overruns, imu_samples)."""
        return self.robot.stats

    # -- wiring ---------------------------------------------------------------------------
    @property
    def imu_port(self) -> str:
        """Return the pty symlink the MTi-300 driver opens."""
        return self.imu_emulator.link_path

    def match_driver(self, counts_per_metre: float) -> None:
        """Use the CAN driver's drive units per metre in the emulated drives."""
        for drive in self.can_emulator.drives.values():
            drive.counts_per_metre = float(counts_per_metre)

    def _imu_source(self) -> ImuState:
        # Called by the emulator thread at the rate the driver configured: one IMU-model
        # sample per MTData2 frame, taken from the latest physics state.
        reading = self.robot.imu_sample()
        state = ImuState(reading.roll_rad, reading.pitch_rad, reading.yaw_rad,
                         tuple(reading.angular_velocity_rad_per_s),
                         tuple(reading.linear_acceleration_m_per_s2), _IMU_STATUS_OK)
        self.last_imu = state
        return state

    def _apply(self, values: Dict[str, object]) -> None:
        """Inject the ``fault.*`` parameters (the core tells the emulators the edges)."""
        self.robot.set_faults(cast(MockRobotSettings, TABLE.build(values)[MOCK]).faults)

    # -- the cycle ------------------------------------------------------------------------
    def _tick(self) -> None:
        # As on the topic face (the drivers' timeouts and the emulators run on wall time).
        emu, robot = self.can_emulator, self.robot
        cmd = self._cmd
        for i, leg in enumerate(contract.LEG_NUMBERS):
            cmd[i] = emu.target_velocity_m_per_s(leg)
        tick = robot.tick(time.monotonic(), cmd)
        self._clock_face.publish(tick.clock_ns)
        self._publish_rod_state()
        self._feed_forces(tick.forces_n)
        if robot.auto_enable_pending:
            self._try_auto_enable()
        # The drives are enabled when all six are in CiA 402 'operation enabled'.
        if not robot.driving_scheduled:
            event = robot.legs_enabled(all(emu.drive_state(leg) == State.OPERATION_ENABLED
                                           for leg in contract.LEG_NUMBERS))
            if event:
                self.get_logger().info(event)

    def _publish_rod_state(self) -> None:
        sim, emu = self.robot.simulator, self.can_emulator
        for leg, ext, vel in zip(contract.LEG_NUMBERS, sim.rod_extension_m().tolist(),
                                 sim.rod_velocity_m_per_s().tolist()):
            emu.set_rod_state(leg, ext, vel)

    def _feed_forces(self, forces: np.ndarray) -> None:
        for leg, force in zip(contract.LEG_NUMBERS, forces.tolist()):
            if force == force:          # NaN: a silent sensor, the emulator sends nothing
                self.can_emulator.set_force(leg, force)

    def _try_auto_enable(self) -> None:
        future = self._enable_future
        if future is not None and future.done():
            result = future.result()
            self._enable_future = None
            if result is not None and result.success:
                self.robot.auto_enabled()
                self.get_logger().info('legs enabled automatically')
                return
        if self._enable_future is None and self._enable_client.service_is_ready():
            self._enable_future = self._enable_client.call_async(SetBool.Request(data=True))

    def _publish_foot_trajectory(self) -> None:
        extension, rate = self.robot.foot_trajectory()
        self._foot_pub.publish(build_foot_trajectory(self._clock_face.stamp(), extension.tolist(),
                                                     rate.tolist()))

    def diagnostics(self) -> list:
        """Return the node's DiagnosticStatus list."""
        robot, emu, imu = self.robot, self.can_emulator, self.imu_emulator
        values = robot.state_values()
        faults = str(values['faults'])
        level = diagnostic_level(False, degraded=bool(faults) or not imu.plugged)
        values.update({
            'face': 'wire', 'imu_port': self.imu_port, 'imu_plugged': imu.plugged,
            'imu_frames_sent': imu.frames_sent, 'imu_bytes_dropped': imu.bytes_dropped,
            'can_channel': self.can_channel, 'can_syncs': emu.sync_count,
            'drive_states': ','.join(emu.drive_state(leg).name
                                     for leg in contract.LEG_NUMBERS)})
        return [build_diagnostic_status('mock_hardware', level, faults or 'wire face running',
                                        values, hardware_id='mock_wire')]

    def _publish_diag(self) -> None:
        self._diag.publish(self.diagnostics())

    def destroy_node(self) -> None:
        """Stop the emulator threads, close the pty and the bus, remove the temp dir."""
        for timer in self._wall_timers:
            timer.cancel()
        self.can_emulator.stop()
        self.imu_emulator.stop()
        if self._can_bus is not None:
            self._can_bus.shutdown()
            self._can_bus = None
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
        super().destroy_node()


def build_mock_wire_graph(context=None, mock_overrides: Sequence[Parameter] = (),
                          params_files: Sequence[str] = ()) -> List[Node]:
    """
    Create the wire face: the mock robot, the MTi-300 driver and the leg CAN driver.

    The mock (with its emulators running) comes first so the CAN driver's NMT start reaches
    every emulated device. Each node reads its own file from ``config/``; the drivers get
    the emulator's pty symlink as ``port`` and the ``virtual`` interface on the emulator's
    channel with one bus for all six legs.

    :param context: the rclpy Context of the nodes (None: the default one)
    :param mock_overrides: parameters (rclpy Parameter) applied to the mock
    :param params_files: parameter files every node loads after its own (later ones win;
        a file's sections apply to the nodes they name); the overrides above still win
    :returns: ``[mock, mti300_driver, leg_can_driver]``; destroy every one of them
    """
    def cli_args(name: str) -> List[str]:
        return node_cli_args('bitnaza_drivers', name, params_files)
    mock = MockWireNode(context=context, cli_args=cli_args('mock_hardware.yaml'),
                        parameter_overrides=list(mock_overrides))
    nodes: List[Node] = [mock]
    try:
        from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
        from bitnaza_drivers.imu.mti300_node import Mti300DriverNode
        imu_rate = int(round(mock.params.values['imu_rate_hz']))
        # The drivers stamp on the mock's simulated clock when it publishes one.
        clock = [Parameter('use_sim_time', value=True)] if mock.sim_clock is not None else []
        nodes.append(Mti300DriverNode(
            context=context, cli_args=cli_args('mti300_driver.yaml'),
            parameter_overrides=[Parameter('port', value=mock.imu_port),
                                 Parameter('rate_hz', value=imu_rate)] + clock))
        # The driver opens (and owns) its own Bus object on the emulator's channel.
        driver = LegCanDriverNode(
            context=context, cli_args=cli_args('leg_can_driver.yaml'),
            parameter_overrides=[
                Parameter('interface', value='virtual'),
                Parameter('channel', value=mock.can_channel),
                Parameter('buses.channels', Parameter.Type.STRING_ARRAY, ['']),
                Parameter('buses.legs', Parameter.Type.STRING_ARRAY, [''])] + clock)
        nodes.append(driver)
        mock.match_driver(driver.get_parameter('counts_per_metre').value)
    except BaseException:
        for node in reversed(nodes):
            node.destroy_node()
        raise
    return nodes


def main(args=None) -> int:
    """
    Run the wire face alone (``ros2 run bitnaza_drivers mock_wire``) until a stop signal.

    As :func:`~bitnaza_msgs_py.node_tools.run_node` does for one node: invalid start-up
    parameters end with the reason and exit code 2; an exception escaping a callback is
    printed with its traceback and ends with exit code 1, after every node is destroyed.
    """
    stop = init_process(args=args)
    nodes: List[Node] = []
    code = 0
    try:
        try:
            nodes = build_mock_wire_graph()
        except (ValueError, ParameterException) as exc:
            print(f'[mock_wire] {exc}', file=sys.stderr, flush=True)
            return 2
        executor = make_executor('auto')
        for node in nodes:
            executor.add_node(node)
        spin_until_shutdown(executor, stop=stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # a callback's error: stop the emulators and drivers, then exit 1
        print(f'[mock_wire] stopping after an error:\n{traceback.format_exc()}',
              file=sys.stderr, flush=True)
        code = 1
    finally:
        destroy_nodes(nodes)
        rclpy.try_shutdown()
        stop.restore()
    return code


if __name__ == '__main__':
    sys.exit(main())
