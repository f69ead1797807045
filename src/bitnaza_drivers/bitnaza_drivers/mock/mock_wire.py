"""
The mock robot's wire face: the simulator behind the device emulators, real drivers in the loop.

:class:`MockWireNode` (node ``mock_hardware``, parameters shared with the topic face through
``config/mock_hardware.yaml``) owns the :class:`~bitnaza_drivers.mock.physics.RobotSimulator`, an
:class:`~bitnaza_drivers.mock.mti300_emulator.Mti300Emulator` (a pty speaking Xbus, fed from the
simulator's IMU model at the rate the driver configures) and a
:class:`~bitnaza_drivers.mock.can_emulator.LegCanEmulator` (six CiA 402 drives and six force
sensors on a python-can ``virtual`` bus, fed with the simulator's measured forces). A timer at
``force_rate_hz`` steps the physics with the drives' target velocities (what the real
``leg_can_driver`` commanded over CAN) and tells the drives the rod state back. The node
publishes only ``/legs/foot_trajectory`` (terrain knowledge no driver has) and
``/diagnostics``: ``/imu/data``, ``/legs/force``, ``/legs/cylinder_state`` and the
``/legs/*`` services are the drivers'.

With ``sim_time: true`` the node publishes ``/clock`` and steps the physics by a fixed step per
tick, as the topic face does; the drivers stamp on that clock (``use_sim_time``) but keep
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
import threading
import time
import uuid
from collections import deque
from typing import Dict, List, Optional, Sequence

import can
import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.legs.cia402 import State
from bitnaza_drivers.mock.can_emulator import LegCanEmulator
from bitnaza_drivers.mock.mock_hardware_node import (begin_tick, CLOCK_QOS, CLOCK_TOPIC,
                                                     clock_message, declare_mock_parameters,
                                                     follow_own_clock, MockHardwareNode,
                                                     SimClock, start_when_enabled,
                                                     steady_clock, warn_if_clockless)
from bitnaza_drivers.mock.mti300_emulator import ImuState, Mti300Emulator
from bitnaza_drivers.mock.physics import RobotSimulator
from bitnaza_msgs_py import contract
from bitnaza_msgs_py.config import config_file
from bitnaza_msgs_py.messages import build_diagnostic_status, build_foot_trajectory
from bitnaza_msgs_py.node_tools import DiagnosticsPublisher, ParameterSet
from bitnaza_msgs_py.qos import qos_for

FAULT_KEYS = ('fault.force_silent_leg', 'fault.force_stuck_leg', 'fault.imu_silent',
              'fault.drive_fault_leg', 'fault.heartbeat_lost_leg')
_IMU_STATUS_OK = mtdata2.STATUS_SELFTEST_OK | mtdata2.STATUS_ORIENTATION_VALID
EMULATOR_LOG_LENGTH = 256      # frames the emulators keep for tests: bounded in a long run


class MockWireNode(Node):
    """The mock robot behind the MTi-300 and leg CAN emulators (the drivers' wire face)."""

    def __init__(self, simulator: Optional[RobotSimulator] = None,
                 can_channel: Optional[str] = None, imu_link_path: Optional[str] = None,
                 counts_per_metre: float = 1e6, **kwargs) -> None:
        """
        Create the node, the simulator and the two running emulators.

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
        self._lock = threading.Lock()      # the simulator: executor vs. IMU emulator thread
        self._tmpdir: Optional[str] = None
        self.can_emulator: Optional[LegCanEmulator] = None
        self.imu_emulator: Optional[Mti300Emulator] = None
        self._can_bus: Optional[can.BusABC] = None
        self._applied: Dict[str, object] = {k: 0 for k in FAULT_KEYS}
        self._applied['fault.imu_silent'] = False
        p = ParameterSet(self, on_change=self._apply)
        self.params = p
        declare_mock_parameters(p)
        p.finish()
        v = p.values
        self.simulator = simulator if simulator is not None \
            else MockHardwareNode._build_simulator(v)
        sim = self.simulator
        self.stats: Dict[str, int] = dict(ticks=0, overruns=0, imu_samples=0)
        self.last_imu: Optional[ImuState] = None
        self.driving_scheduled = False
        self._cmd = np.zeros(contract.LEG_COUNT)
        self._forces = np.zeros(contract.LEG_COUNT)
        self._period_s = 1.0 / v['force_rate_hz']
        self._sim_dt_s = v['real_time_factor'] / v['force_rate_hz']
        self.sim_clock: Optional[SimClock] = SimClock(self._sim_dt_s) if v['sim_time'] \
            else None
        self._clock_pub = None
        if self.sim_clock is not None:
            self._sim_dt_s = self.sim_clock.step_s
            follow_own_clock(self)
            self._clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
            self._clock_pub.publish(clock_message(self.sim_clock.now_ns))
        else:
            warn_if_clockless(self)

        # The IMU: a pty whose stored configuration is already the driver's rate.
        if imu_link_path is None:
            self._tmpdir = tempfile.mkdtemp(prefix='mock_wire_')
            imu_link_path = os.path.join(self._tmpdir, 'ttyMTi300')
        rate = int(round(v['imu_rate_hz']))
        stored = mtdata2.driver_output_configuration(rate) if not mtdata2.rate_error(rate) \
            else mtdata2.driver_output_configuration(20)
        self.imu_emulator = Mti300Emulator(imu_link_path, source=self._imu_source,
                                           configuration=stored)
        # The legs: drives as fast as the simulated cylinders, rods where the physics has them.
        self.can_channel = can_channel or f'mock_wire_{uuid.uuid4().hex[:8]}'
        self._can_bus = can.Bus(interface='virtual', channel=self.can_channel,
                                receive_own_messages=False)
        extension = sim.rod_extension_m()
        self.can_emulator = LegCanEmulator(
            self._can_bus, counts_per_metre=counts_per_metre, external_kinematics=True,
            max_velocity_m_per_s=sim.params.max_rod_velocity_m_per_s,
            extension_m=float(extension[0]))
        # The emulators log what they receive for tests; in a run of hours only the latest.
        self.can_emulator.received = deque(maxlen=EMULATOR_LOG_LENGTH)
        self.imu_emulator.received = deque(maxlen=EMULATOR_LOG_LENGTH)
        self._publish_rod_state()
        self._feed_forces(sim.force_sample(out=self._forces))
        self._apply(v)
        self.imu_emulator.start()
        self.can_emulator.start()

        self._foot_pub = self.create_publisher(JointState, contract.LEGS_FOOT_TRAJECTORY.name,
                                               qos_for(contract.LEGS_FOOT_TRAJECTORY))
        self._diag = DiagnosticsPublisher(self)
        self._enable_client = self.create_client(SetBool, contract.LEGS_ENABLE.name)
        self._enable_future = None
        self._auto_enable_pending = bool(v['auto_enable'])
        self._wall_start_s = time.monotonic()
        self._last_tick_s: Optional[float] = None
        wall = steady_clock()        # never waits for the /clock this node publishes
        self._timer = self.create_timer(self._period_s, self._tick, clock=wall)
        self._foot_timer = self.create_timer(1.0 / v['foot_trajectory_rate_hz'],
                                             self._publish_foot_trajectory, clock=wall)
        self._diag_timer = self.create_timer(v['diagnostics_period_s'], self._publish_diag,
                                             clock=wall)
        self.get_logger().info(
            f'mock robot (wire face) on course {sim.course.name!r}: IMU on '
            f'{self.imu_port}, legs on virtual CAN channel {self.can_channel!r}, physics at '
            f'{v["force_rate_hz"]} Hz'
            f'{" on the simulated clock (/clock)" if self.sim_clock else ""}')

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
        with self._lock:
            reading = self.simulator.imu_sample()
        state = ImuState(reading.roll_rad, reading.pitch_rad, reading.yaw_rad,
                         tuple(reading.angular_velocity_rad_per_s),
                         tuple(reading.linear_acceleration_m_per_s2), _IMU_STATUS_OK)
        self.last_imu = state
        self.stats['imu_samples'] += 1
        return state

    def _apply(self, values: Dict[str, object]) -> None:
        """Map the ``fault.*`` parameters onto the simulator and the emulators (edges only)."""
        emu, imu = self.can_emulator, self.imu_emulator
        if emu is None or imu is None:
            return
        old, new = self._applied, {k: values[k] for k in FAULT_KEYS}
        sim = self.simulator
        with self._lock:
            sim.force_model.clear_faults()
            if new['fault.force_silent_leg']:
                sim.set_force_sensor_fault(int(new['fault.force_silent_leg']), 'silent')
            if new['fault.force_stuck_leg']:
                sim.set_force_sensor_fault(int(new['fault.force_stuck_leg']), 'stuck')
        key = 'fault.force_silent_leg'
        if new[key] != old[key]:
            if old[key]:
                emu.silence_sensor(int(old[key]), False)
            if new[key]:
                emu.silence_sensor(int(new[key]), True)
        key = 'fault.force_stuck_leg'
        if new[key] != old[key]:
            if old[key]:
                emu.freeze_counter(int(old[key]), False)
            if new[key]:
                emu.freeze_counter(int(new[key]), True)
        key = 'fault.drive_fault_leg'
        if new[key] != old[key]:
            if old[key]:
                emu.clear_drive_fault(int(old[key]))     # the driver still has to recover
                sim.set_drive_fault(int(old[key]), False)
            if new[key]:
                emu.inject_drive_fault(int(new[key]))
                sim.set_drive_fault(int(new[key]), True)
        key = 'fault.heartbeat_lost_leg'
        if new[key] != old[key]:
            if old[key]:
                emu.inject_heartbeat_loss(int(old[key]), False)
            if new[key]:
                emu.inject_heartbeat_loss(int(new[key]), True)
        key = 'fault.imu_silent'
        if bool(new[key]) != bool(old[key]):
            if new[key]:
                imu.unplug()
            else:
                imu.replug()
        self._applied = new

    # -- the cycle ------------------------------------------------------------------------
    def _tick(self) -> None:
        # As in the topic face (the drivers' timeouts and the emulators run on wall time).
        dt = begin_tick(self, time.monotonic())
        emu = self.can_emulator
        cmd = self._cmd
        for i, leg in enumerate(contract.LEG_NUMBERS):
            cmd[i] = emu.target_velocity_m_per_s(leg)
        with self._lock:
            self.simulator.step(dt, cmd)
            forces = self.simulator.force_sample(out=self._forces)
        self._publish_rod_state()
        self._feed_forces(forces)
        if self._auto_enable_pending:
            self._try_auto_enable()
        # The drives are enabled when all six are in CiA 402 'operation enabled'.
        if not self.driving_scheduled:
            start_when_enabled(self, all(emu.drive_state(leg) == State.OPERATION_ENABLED
                                         for leg in contract.LEG_NUMBERS))
        self.stats['ticks'] += 1

    def _publish_rod_state(self) -> None:
        sim, emu = self.simulator, self.can_emulator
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
                self._auto_enable_pending = False
                self.get_logger().info('legs enabled automatically')
                return
        if self._enable_future is None and self._enable_client.service_is_ready():
            self._enable_future = self._enable_client.call_async(SetBool.Request(data=True))

    def _publish_foot_trajectory(self) -> None:
        with self._lock:
            extension, rate = self.simulator.foot_trajectory()
        stamp = Time(nanoseconds=self.sim_clock.now_ns).to_msg() if self.sim_clock \
            else self.get_clock().now().to_msg()
        self._foot_pub.publish(build_foot_trajectory(stamp, extension.tolist(),
                                                     rate.tolist()))

    def diagnostics(self) -> list:
        """Return the node's DiagnosticStatus list."""
        sim, emu, imu = self.simulator, self.can_emulator, self.imu_emulator
        s = self.stats
        v = self.params.values
        faults = ','.join(f'{k}={v[k]}' for k in FAULT_KEYS if v[k])
        states = ','.join(emu.drive_state(leg).name for leg in contract.LEG_NUMBERS)
        wall_s = max(1e-9, time.monotonic() - self._wall_start_s)
        level = 'WARN' if faults or not imu.plugged else 'OK'
        return [build_diagnostic_status('mock_hardware', level, faults or 'wire face running', {
            'face': 'wire', 'course': sim.course.name, 'sim_time_s': f'{sim.time_s:.3f}',
            'clock': 'sim (/clock)' if self.sim_clock is not None else 'wall',
            'x_m': f'{sim.x_m:.3f}', 'roll_rad': f'{sim.roll_rad:.5f}',
            'pitch_rad': f'{sim.pitch_rad:.5f}', 'heave_m': f'{sim.heave_m:.4f}',
            'in_contact': ','.join(str(int(c)) for c in sim.in_contact()),
            'sim_per_wall': f'{sim.time_s / wall_s:.3f}', 'ticks': s['ticks'],
            'overruns': s['overruns'], 'imu_samples': s['imu_samples'],
            'imu_port': self.imu_port, 'imu_plugged': imu.plugged,
            'imu_frames_sent': imu.frames_sent, 'imu_bytes_dropped': imu.bytes_dropped,
            'can_channel': self.can_channel, 'can_syncs': emu.sync_count,
            'drive_states': states, 'rejected_commands': sim.rejected_commands,
            'faults': faults}, hardware_id='mock_wire')]

    def _publish_diag(self) -> None:
        self._diag.publish(self.diagnostics())

    def destroy_node(self) -> None:
        """Stop the emulator threads, close the pty and the bus, remove the temp dir."""
        for timer in (getattr(self, '_timer', None), getattr(self, '_foot_timer', None),
                      getattr(self, '_diag_timer', None)):
            if timer is not None:
                timer.cancel()
        if self.can_emulator is not None:
            self.can_emulator.stop()
        if self.imu_emulator is not None:
            self.imu_emulator.stop()
        if self._can_bus is not None:
            self._can_bus.shutdown()
            self._can_bus = None
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
        super().destroy_node()


def _params_file(name: str) -> List[str]:
    return ['--ros-args', '--params-file', config_file('bitnaza_drivers', name)]


def build_mock_wire_graph(context=None, mock_overrides: Sequence[Parameter] = ()
                          ) -> List[Node]:
    """
    Create the wire face: the mock robot, the MTi-300 driver and the leg CAN driver.

    The mock (with its emulators running) comes first so the CAN driver's NMT start reaches
    every emulated device. Each node reads its own file from ``config/``; the drivers get
    the emulator's pty symlink as ``port`` and the ``virtual`` interface on the emulator's
    channel with one bus for all six legs.

    :param context: the rclpy Context of the nodes (None: the default one)
    :param mock_overrides: parameters (rclpy Parameter) applied to the mock
    :returns: ``[mock, mti300_driver, leg_can_driver]``; destroy every one of them
    """
    mock = MockWireNode(context=context, cli_args=_params_file('mock_hardware.yaml'),
                        parameter_overrides=list(mock_overrides))
    nodes: List[Node] = [mock]
    try:
        from bitnaza_drivers.legs.leg_can_node import LegCanDriverNode
        from bitnaza_drivers.imu.mti300_node import Mti300DriverNode
        imu_rate = int(round(mock.params.values['imu_rate_hz']))
        # The drivers stamp on the mock's simulated clock when it publishes one.
        clock = [Parameter('use_sim_time', value=True)] if mock.sim_clock is not None else []
        nodes.append(Mti300DriverNode(
            context=context, cli_args=_params_file('mti300_driver.yaml'),
            parameter_overrides=[Parameter('port', value=mock.imu_port),
                                 Parameter('rate_hz', value=imu_rate)] + clock))
        # The driver opens (and owns) its own Bus object on the emulator's channel.
        driver = LegCanDriverNode(
            context=context, cli_args=_params_file('leg_can_driver.yaml'),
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
    """Run the wire face alone (``python -m bitnaza_drivers.mock.mock_wire``) until Ctrl-C."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from bitnaza_msgs_py.node_tools import make_executor, spin_until_shutdown
    rclpy.init(args=args)
    nodes: List[Node] = []
    code = 0
    try:
        nodes = build_mock_wire_graph()
        executor = make_executor('auto')
        for node in nodes:
            executor.add_node(node)
        spin_until_shutdown(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:
        print(f'[mock_wire] {exc}', flush=True)
        code = 2
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
