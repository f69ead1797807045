"""
The mock robot's ROS-free core: ticks, stop rules, fault injection, the simulated clock.

No rclpy: a fake wall clock drives the core, so every window (command timeout, stuck time,
a stall) is exact. Both faces run on this core; their own tests check the transports.
"""
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from bitnaza_drivers.legs.leg_safety import SafetyConfig
from bitnaza_drivers.mock.courses import load_course
from bitnaza_drivers.mock.mock_robot import (build_simulator, fault_conflict, FaultInjection,
                                             HOLD_S, LegsState, MAX_TICK_STEPS, MockRobot,
                                             MockRobotSettings, tick_step_s)
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_msgs_py.contract import LEG_NUMBERS

WORKING_M = 0.080           # the rods' start extension


class FakeWall:
    """A monotonic clock the test advances."""

    def __init__(self, start_s=100.0):
        self.t = start_s

    def __call__(self):
        return self.t


def supervised(**settings):
    """Return a topic-face core (with the stop rules) on a fake wall clock."""
    wall = FakeWall()
    robot = MockRobot(MockRobotSettings(**settings), safety=SafetyConfig(), monotonic=wall)
    return robot, wall


def run(robot, wall, ticks, velocity=None):
    """Run ``ticks`` on time, commanding every leg at ``velocity`` before each; last Tick."""
    tick = None
    for _ in range(ticks):
        wall.t += robot.period_s
        if velocity is not None:
            for leg in LEG_NUMBERS:
                robot.command(leg, velocity)
        tick = robot.tick(wall.t)
    return tick


def enabled(robot, wall, velocity=0.01):
    """Tick until the sensors are fresh, enable, and run enabled for 0.2 s."""
    run(robot, wall, 3)
    ok, message = robot.set_enabled(True)
    assert ok, message
    run(robot, wall, 50, velocity)
    assert robot.last_decision.enabled, robot.last_decision.reasons
    return robot


def test_the_core_imports_no_ros():
    code = ('import sys, bitnaza_drivers.mock.mock_robot; '
            'print(sorted(m for m in sys.modules if m.split(".")[0] in '
            '("rclpy", "rosgraph_msgs", "sensor_msgs", "diagnostic_msgs", "std_msgs")))')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == '[]'


def test_nothing_moves_until_enabled_then_commands_move_the_rods_until_they_go_stale():
    robot, wall = supervised()
    run(robot, wall, 50, velocity=0.05)
    assert robot.simulator.rod_extension_m() == pytest.approx([WORKING_M] * 6)
    assert robot.last_decision.stop_all and robot.last_decision.reasons[0] == 'not enabled'
    assert robot.set_enabled(True) == (True, 'enabled')
    run(robot, wall, 125, velocity=0.05)                    # 0.5 s at 0.05 m/s
    moved = robot.simulator.rod_extension_m() - WORKING_M
    assert moved == pytest.approx([0.025] * 6, abs=2e-3)
    assert robot.stats['commands'] == 6 * 175
    run(robot, wall, 60)                # 0.24 s without a command: stale after 0.1 s
    decision = robot.last_decision
    assert decision.stop_all and not decision.enabled
    assert any('command stale' in r for r in decision.reasons), decision.reasons
    held = robot.simulator.rod_extension_m()
    run(robot, wall, 50)
    assert robot.simulator.rod_extension_m() == pytest.approx(held, abs=1e-4)


def test_the_step_is_the_wall_time_since_the_last_tick_cut_at_a_stall():
    assert tick_step_s(10.0, None, 0.004, 0.004) == (0.004, False)
    assert tick_step_s(10.004, 10.0, 0.004, 0.004) == pytest.approx((0.004, False))
    step, late = tick_step_s(10.012, 10.0, 0.004, 0.008)     # real_time_factor 2
    assert step == pytest.approx(0.024) and late
    robot, wall = supervised()
    run(robot, wall, 10)
    t0, late0 = robot.simulator.time_s, robot.stats['overruns']
    wall.t += 1.0                                          # a one-second stall
    tick = robot.tick(wall.t)
    assert tick.step_s == pytest.approx(MAX_TICK_STEPS * robot.period_s)
    assert robot.simulator.time_s - t0 == pytest.approx(MAX_TICK_STEPS * robot.period_s)
    assert robot.stats['overruns'] == late0 + 1
    assert tick.clock_ns is None and not tick.imu_due     # wall time: the face's timers


def test_sim_time_a_stall_costs_no_simulated_time_and_trips_nothing():
    robot, wall = supervised(sim_time=True)
    enabled(robot, wall)
    clock0, t0 = robot.clock.now_ns, robot.simulator.time_s
    wall.t += 0.6                                         # six command timeouts of wall time
    for leg in LEG_NUMBERS:
        robot.command(leg, 0.01)
    tick = robot.tick(wall.t)
    assert tick.clock_ns == clock0 + 4_000_000 == robot.clock.now_ns
    assert robot.simulator.time_s - t0 == pytest.approx(0.004, abs=1e-12)
    assert robot.last_decision.enabled, robot.last_decision.reasons
    assert robot.stats['overruns'] == 1                   # the stall is still counted
    assert robot.now_s() == pytest.approx(robot.clock.now_ns * 1e-9)


def test_wall_time_the_same_stall_trips_the_command_timeout():
    robot, wall = supervised()
    enabled(robot, wall)
    wall.t += 0.6
    robot.tick(wall.t)
    decision = robot.last_decision
    assert decision.stop_all and any('command stale' in r for r in decision.reasons)


def test_sim_time_samples_are_due_on_the_simulated_clock():
    robot, wall = supervised(sim_time=True)
    ticks = [run(robot, wall, 1) for _ in range(500)]      # two simulated seconds
    imu = np.diff([i for i, t in enumerate(ticks) if t.imu_due])
    foot = np.diff([i for i, t in enumerate(ticks) if t.foot_due])
    assert set(imu.tolist()) == {12, 13} and imu.mean() == pytest.approx(12.5, abs=0.03)
    # 50 Hz of the 250 Hz clock; the first is due at the clock's start, one tick early.
    assert foot[0] == 4 and set(foot[1:].tolist()) == {5}
    clocks = np.diff([t.clock_ns for t in ticks])
    assert (clocks == 4_000_000).all()


def test_a_silent_force_sensor_samples_nan_and_stops_every_leg():
    robot, wall = supervised()
    enabled(robot, wall)
    robot.set_faults(FaultInjection(force_silent_leg=3))
    tick = run(robot, wall, 20, velocity=0.01)             # 80 ms > force_timeout_s
    assert math.isnan(tick.forces_n[2]) and np.isfinite(np.delete(tick.forces_n, 2)).all()
    decision = robot.last_decision
    assert decision.stop_all and any(r.startswith('leg_3') for r in decision.reasons)
    ok, message = robot.set_enabled(True)
    assert not ok and 'leg_3' in message
    robot.set_faults(FaultInjection())
    run(robot, wall, 2)
    assert robot.set_enabled(True)[0]


def test_a_stuck_force_sensor_repeats_its_value_and_stops_after_the_stuck_time():
    robot, wall = supervised()
    enabled(robot, wall)
    robot.set_faults(FaultInjection(force_stuck_leg=4))
    values = {run(robot, wall, 1, velocity=0.01).forces_n[3] for _ in range(60)}
    assert len(values) == 1                               # the value really repeats
    assert robot.last_decision.enabled                    # 0.24 s < force_stuck_time_s
    run(robot, wall, 90, velocity=0.01)                   # 0.6 s in all
    decision = robot.last_decision
    assert decision.stop_all
    assert any(r.startswith('leg_4') and 'force stuck' in r for r in decision.reasons), \
        decision.reasons


def test_a_drive_fault_freezes_its_cylinder_and_latches_until_recovered():
    robot, wall = supervised()
    enabled(robot, wall, velocity=0.02)
    robot.set_faults(FaultInjection(drive_fault_leg=2))
    assert robot.simulator.drive_faults().tolist() == [False, True, False, False, False, False]
    run(robot, wall, 10, velocity=0.02)
    decision = robot.last_decision
    assert decision.stop_all and decision.quick_stop
    assert any('drive fault' in r for r in decision.reasons)
    robot.set_faults(FaultInjection())
    assert not robot.simulator.drive_faults().any()
    assert not robot.set_enabled(True)[0]                 # latched
    robot.recover()
    run(robot, wall, 2)
    assert robot.set_enabled(True)[0]


def test_a_lost_heartbeat_holds_while_injected_even_after_recover():
    robot, wall = supervised()
    enabled(robot, wall)
    robot.set_faults(FaultInjection(heartbeat_lost_leg=5))
    run(robot, wall, 2)
    robot.recover()                                       # clears the latch ...
    run(robot, wall, 1)                                   # ... the next tick hears it again
    ok, message = robot.set_enabled(True)
    assert not ok and 'leg_5: heartbeat lost' in message
    robot.set_faults(FaultInjection())
    robot.recover()
    run(robot, wall, 2)
    assert robot.set_enabled(True)[0]


def test_an_unplugged_imu_is_told_to_the_face():
    robot, _ = supervised()
    assert robot.imu_plugged
    robot.set_faults(FaultInjection(imu_silent=True))
    assert not robot.imu_plugged
    assert robot.faults.describe() == 'fault.imu_silent=True'


class Recorder:
    """FaultDevices that record what they are told."""

    def __init__(self):
        self.calls = []

    def force_sensor_silent(self, leg, on):
        self.calls.append(('silent', leg, on))

    def force_sensor_stuck(self, leg, on):
        self.calls.append(('stuck', leg, on))

    def drive_fault(self, leg, on):
        self.calls.append(('drive', leg, on))

    def heartbeat_lost(self, leg, on):
        self.calls.append(('heartbeat', leg, on))

    def imu_unplugged(self, on):
        self.calls.append(('imu', on))


def test_the_devices_hear_each_fault_start_and_end_once():
    devices = Recorder()
    robot = MockRobot(MockRobotSettings(), devices=devices)
    sim = robot.simulator
    robot.set_faults(FaultInjection(force_silent_leg=3, drive_fault_leg=1))
    assert devices.calls == [('silent', 3, True), ('drive', 1, True)]
    assert sim.force_model.silent.tolist() == [False, False, True, False, False, False]
    assert sim.drive_faults()[0]
    devices.calls.clear()
    robot.set_faults(FaultInjection(force_silent_leg=4, drive_fault_leg=1, imu_silent=True,
                                    force_stuck_leg=2, heartbeat_lost_leg=6))
    assert devices.calls == [('silent', 3, False), ('silent', 4, True), ('stuck', 2, True),
                             ('heartbeat', 6, True), ('imu', True)]
    assert sim.force_model.silent.tolist() == [False, False, False, True, False, False]
    assert sim.force_model.stuck.tolist() == [False, True, False, False, False, False]
    devices.calls.clear()
    robot.set_faults(robot.faults)                       # unchanged: nothing to tell
    assert devices.calls == []
    robot.set_faults(FaultInjection())
    assert devices.calls == [('silent', 4, False), ('stuck', 2, False), ('drive', 1, False),
                             ('heartbeat', 6, False), ('imu', False)]
    assert not sim.force_model.silent.any() and not sim.drive_faults().any()


def test_the_settings_faults_are_injected_at_once():
    devices = Recorder()
    robot = MockRobot(MockRobotSettings(faults=FaultInjection(heartbeat_lost_leg=4)),
                      devices=devices)
    assert devices.calls == [('heartbeat', 4, True)]
    assert robot.faults == FaultInjection(heartbeat_lost_leg=4)


def test_fault_injection_rejects_legs_out_of_range_and_a_sensor_both_silent_and_stuck():
    with pytest.raises(ValueError, match='drive_fault_leg'):
        FaultInjection(drive_fault_leg=7)
    with pytest.raises(ValueError, match='force_silent_leg'):
        FaultInjection(force_silent_leg=-1)
    with pytest.raises(ValueError, match='must differ'):
        FaultInjection(force_silent_leg=2, force_stuck_leg=2)
    assert fault_conflict(0, 0) is None and fault_conflict(2, 3) is None
    assert FaultInjection(force_stuck_leg=2, drive_fault_leg=5).describe() == \
        'fault.drive_fault_leg=5,fault.force_stuck_leg=2'


def test_without_a_supervisor_the_core_steps_the_drive_velocities():
    wall = FakeWall()
    robot = MockRobot(MockRobotSettings(drive_after_enable=True,
                                        physics=SimulationParameters(start_delay_s=0.5)),
                      monotonic=wall)
    with pytest.raises(ValueError, match='velocities'):
        robot.tick(wall.t)
    with pytest.raises(RuntimeError, match='no supervisor'):
        robot.command(1, 0.01)
    for _ in range(250):                                  # 1 s: held, not driving
        wall.t += robot.period_s
        robot.tick(wall.t, [0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert robot.simulator.x_m == pytest.approx(0.0)
    assert robot.simulator.rod_extension_m()[0] - WORKING_M == pytest.approx(0.02, abs=2e-3)
    assert robot.legs_enabled(False) is None
    assert robot.legs_enabled(True) == 'legs enabled: driving in 0.5 s'
    assert robot.legs_enabled(True) is None              # once
    for _ in range(250):
        wall.t += robot.period_s
        robot.tick(wall.t, [0.0] * 6)
    assert robot.simulator.x_m == pytest.approx(0.3 * 0.5, abs=0.01)


def test_auto_enable_enables_once_every_sensor_is_fresh():
    robot, wall = supervised(auto_enable=True)
    assert robot.legs_status().message.startswith('starting')
    events = [e for _ in range(5) for e in run(robot, wall, 1).events]
    assert events == ['legs enabled automatically']
    assert not robot.auto_enable_pending and robot.supervisor.enabled


def test_the_legs_status_waits_runs_and_stops():
    robot, wall = supervised()
    states = []

    def status():
        s = robot.legs_status()
        states.append(s.state)
        return s.state, s.fault, s.degraded, s.message

    assert status() == (LegsState.STARTING, False, True, 'starting: no tick yet')
    run(robot, wall, 3)
    assert status() == (LegsState.WAITING, False, True, 'waiting for /legs/enable')
    robot.set_enabled(True)
    run(robot, wall, 2)
    assert status() == (LegsState.ENABLED, False, False,
                        'enabled: waiting for the first command')
    run(robot, wall, 20, velocity=0.01)
    assert status() == (LegsState.ENABLED, False, False, 'moving')
    run(robot, wall, 30)                                  # the commands stop
    state, fault, degraded, message = status()
    assert (state, fault) == (LegsState.STOPPED, True) and 'command stale' in message
    robot.recover()
    robot.set_enabled(True)
    robot.set_enabled(False)
    run(robot, wall, 1)
    assert status() == (LegsState.DISABLED, False, True, 'disabled')


def test_build_simulator_holds_for_the_enable_and_names_a_bad_course():
    held = build_simulator(MockRobotSettings(course='parallel', drive_after_enable=True))
    assert held.params.start_delay_s == HOLD_S and held.course.name == 'parallel'
    assert build_simulator(MockRobotSettings()).params.start_delay_s == 0.0
    with pytest.raises(ValueError, match='course'):
        build_simulator(MockRobotSettings(course='no_such_course'))
    given = RobotSimulator(course=load_course('flat'), seed=4)
    assert MockRobot(simulator=given).simulator is given


def test_settings_reject_rates_that_are_not_positive():
    for name in ('force_rate_hz', 'foot_trajectory_rate_hz', 'real_time_factor'):
        with pytest.raises(ValueError, match=name):
            MockRobotSettings(**{name: 0.0})
    assert MockRobotSettings(force_rate_hz=500.0, real_time_factor=2.0).step_s == 0.004


def test_the_tare_sees_the_raw_forces_of_disabled_legs_only():
    robot, wall = supervised()
    forces = [run(robot, wall, 1).forces_n.copy() for _ in range(250)]
    result = robot.tare.request()
    assert result.accepted, result.message
    assert result.offsets_n == pytest.approx(np.mean(forces, axis=0).tolist(), abs=1e-9)
    enabled(robot, wall)
    result = robot.tare.request()
    assert not result.accepted and result.refusal.value == 'legs enabled'
    assert MockRobot(MockRobotSettings()).tare is None     # the wire face's driver tares
