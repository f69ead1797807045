"""Tests of the mock robot's physics (ROS-free)."""
import math

import numpy as np
import pytest

from bitnaza_drivers.mock.courses import Course, load_course, Slope
from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_drivers.mock.sensor_models import ImuNoiseParameters
from bitnaza_msgs_py import robot

DT_S = 0.004      # the 250 Hz force loop
ZERO = np.zeros(6)
LEFT_LEGS = [0, 4, 5]     # leg_1, leg_5, leg_6 (y > 0)
RIGHT_LEGS = [1, 2, 3]


def run(sim: RobotSimulator, duration_s: float, commands=ZERO, dt_s: float = DT_S) -> None:
    """Step ``sim`` for ``duration_s`` with constant commands."""
    for _ in range(int(round(duration_s / dt_s))):
        sim.step(dt_s, commands)


def test_static_equilibrium_every_leg_carries_a_sixth():
    sim = RobotSimulator()
    assert sim.leg_forces_n() == pytest.approx([robot.STATIC_LEG_FORCE_N] * 6, rel=1e-9)
    heave = sim.heave_m
    assert heave == pytest.approx(sim.nominal_heave_m())
    run(sim, 2.0)
    assert sim.leg_forces_n() == pytest.approx([712.86] * 6, abs=1e-6)
    assert sim.heave_m == pytest.approx(heave, abs=1e-9)
    assert sim.roll_rad == pytest.approx(0.0, abs=1e-12)
    assert sim.pitch_rad == pytest.approx(0.0, abs=1e-12)
    assert np.abs(sim.rates).max() < 1e-9
    assert sim.rod_extension_m() == pytest.approx([0.080] * 6)
    assert sim.spring_compression_m() == pytest.approx(
        [436.0 * 9.81 / 6 / 36000.0] * 6)      # ~19.8 mm static sag
    assert sim.in_contact().all()


def test_static_heave_follows_the_geometry():
    sim = RobotSimulator()
    # COG = ground + wheel radius + leg length at zero extension + 80 mm - sag - P_z
    expected = 0.15 + 0.35 + 0.080 - 712.86 / 36000.0 + 0.35
    assert sim.heave_m == pytest.approx(expected, abs=1e-6)


def test_energy_never_increases_after_a_drop_with_dampers():
    sim = RobotSimulator()
    sim.set_state(heave_m=sim.heave_m + 0.03, roll_rad=0.01, pitch_rad=-0.01)
    energy = [sim.energy_j()]
    lifted = False
    for _ in range(1250):
        sim.step(DT_S, ZERO)
        energy.append(sim.energy_j())
        lifted |= not sim.in_contact().all()
    assert lifted, 'a 30 mm drop must start with the wheels off the ground'
    assert np.diff(energy).max() <= 1e-6
    # Damped back to rest at static equilibrium.
    rest_j = RobotSimulator().energy_j()
    assert energy[0] - rest_j > 80.0        # m g 0.03 minus the static spring energy
    assert energy[-1] == pytest.approx(rest_j, abs=0.5)
    assert np.abs(sim.rates).max() < 1e-3
    assert sim.leg_forces_n() == pytest.approx([712.86] * 6, abs=2.0)


def test_energy_is_conserved_without_dampers():
    sim = RobotSimulator(SimulationParameters(spring_damping_n_s_per_m=0.0,
                                              max_substep_s=0.0005))
    sim.set_state(heave_m=sim.heave_m + 0.01, roll_rad=0.005)
    start = sim.energy_j()
    excess = start - RobotSimulator().energy_j()
    energy = []
    for _ in range(500):
        sim.step(DT_S, ZERO)
        energy.append(sim.energy_j())
    assert excess > 10.0       # 6 * K * (10 mm)^2 / 2 = 10.8 J, plus the roll
    assert np.ptp(energy) < 0.02 * excess
    assert abs(energy[-1] - start) < 0.02 * excess


@pytest.mark.parametrize('course_name', ['parallel', 'separated'])
def test_halving_the_step_changes_the_angle_range_by_under_one_percent(course_name):
    ranges = []
    for dt_s in (0.004, 0.002):
        sim = RobotSimulator(SimulationParameters(max_substep_s=dt_s),
                             load_course(course_name))
        roll, pitch = [], []
        while sim.time_s < sim.course_duration_s():
            sim.step(dt_s, ZERO)
            roll.append(sim.roll_rad)
            pitch.append(sim.pitch_rad)
        ranges.append((np.ptp(roll), np.ptp(pitch)))
    (roll_a, pitch_a), (roll_b, pitch_b) = ranges
    assert roll_a > math.radians(1.0) and pitch_a > math.radians(1.0)   # really excited
    assert abs(roll_a - roll_b) < 0.01 * roll_b
    assert abs(pitch_a - pitch_b) < 0.01 * pitch_b


def test_retracted_rod_lifts_its_wheel_and_the_force_goes_to_zero():
    sim = RobotSimulator()
    commands = np.zeros(6)
    commands[2] = -0.3          # leg_3 retracts fully
    forces = []
    for _ in range(500):
        sim.step(DT_S, commands)
        forces.append(sim.leg_forces_n())
    forces = np.array(forces)
    assert forces.min() >= 0.0
    assert sim.rod_extension_m()[2] == pytest.approx(0.0)
    assert not sim.in_contact()[2]
    assert forces[-100:, 2].max() == 0.0
    assert sim.spring_compression_m()[2] < 0.0
    # The other five carry the whole weight.
    assert forces[-1].sum() == pytest.approx(436.0 * 9.81, rel=1e-3)


def test_wheel_leaves_the_ground_when_the_body_is_lifted():
    sim = RobotSimulator()
    sim.set_state(heave_m=sim.heave_m + 0.05, rates=(0.5, 0.0, 0.0))
    assert not sim.in_contact().any()
    assert (sim.leg_forces_n() == 0.0).all()
    sim.step(DT_S, ZERO)
    assert sim.rates[0] == pytest.approx(0.5 - 9.81 * DT_S, rel=1e-9)  # free flight


def test_raising_the_left_wheels_rolls_left_side_up_rep103():
    # REP-103: x forward, y left, z up; positive roll lifts the left side.
    course = Course('left_step', [Slope(0.05, 1.5, 0.3, 3.0, 0.1, 1.5)])
    sim = RobotSimulator(course=course)
    while sim.x_m < 3.0:         # every left wheel on the plateau (x 1.8 .. 3.8)
        sim.step(DT_S, ZERO)
    run(sim, 1.0)
    assert (sim.ground_height_m()[LEFT_LEGS] == 0.05).all()
    assert (sim.ground_height_m()[RIGHT_LEGS] == 0.0).all()
    assert sim.roll_rad > math.radians(1.0)
    # Equal springs, moment balance: roll = sum(y_i h_i) / sum(y_i^2) = 0.08 / 1.92.
    assert sim.roll_rad == pytest.approx(0.05 * (0.4 + 0.4 + 0.8) / 1.92, rel=0.01)


def test_raising_the_front_wheels_pitches_nose_up_negative():
    course = Course('front', [Slope(0.05, 0.8, 0.3, 0.5)])      # all of y
    sim = RobotSimulator(course=course)
    while sim.x_m < 0.8 + 0.3 + 0.2 - 0.693:     # front legs on the plateau, rear not yet
        sim.step(DT_S, ZERO)
    assert sim.ground_height_m()[[0, 1]] == pytest.approx([0.05, 0.05])
    assert sim.pitch_rad < -math.radians(0.5)


def test_rod_lag_speed_and_stroke_limits():
    params = SimulationParameters(cylinder_time_constant_s=0.02)
    sim = RobotSimulator(params)
    commands = np.full(6, 0.01)
    sim.step(0.02, commands)
    expected = 0.01 * (1 - math.exp(-1))
    assert sim.rod_velocity_m_per_s() == pytest.approx([expected] * 6, rel=1e-9)
    sim.step(0.2, np.full(6, 5.0))       # far above the 0.3 m/s limit
    assert sim.rod_velocity_m_per_s().max() <= 0.3 + 1e-12
    run(sim, 1.0, np.full(6, 0.3))
    assert sim.rod_extension_m() == pytest.approx([0.160] * 6)
    assert sim.rod_velocity_m_per_s() == pytest.approx([0.0] * 6)


def test_commands_move_the_rods_and_change_the_force():
    sim = RobotSimulator()
    commands = np.zeros(6)
    commands[0] = 0.01
    run(sim, 0.5, commands)
    ext = sim.rod_extension_m()
    # first-order lag: e(t) = e0 + v (t - T (1 - exp(-t / T)))
    assert ext[0] == pytest.approx(0.080 + 0.01 * (0.5 - 0.02 * (1 - math.exp(-25))),
                                   abs=1e-9)
    assert sim.leg_forces_n()[0] > 712.86 + 50.0


def test_bad_commands_do_not_crash():
    sim = RobotSimulator()
    sim.step(DT_S, [math.nan, math.inf, -math.inf, 0.0, 0.0, 0.0])
    assert sim.rejected_commands == 3
    assert np.isfinite(sim.rod_velocity_m_per_s()).all()
    with pytest.raises(ValueError):
        sim.step(0.0, ZERO)
    with pytest.raises(ValueError):
        sim.step(math.nan, ZERO)


def test_drive_fault_freezes_a_cylinder():
    sim = RobotSimulator()
    run(sim, 0.1, np.full(6, 0.05))
    sim.set_drive_fault(4, True)
    frozen = sim.rod_extension_m()[3]
    run(sim, 0.5, np.full(6, 0.05))
    assert sim.rod_extension_m()[3] == frozen
    assert sim.rod_velocity_m_per_s()[3] == 0.0
    assert sim.drive_faults().tolist() == [False, False, False, True, False, False]
    sim.set_drive_fault(4, False)
    run(sim, 0.1, np.full(6, 0.05))
    assert sim.rod_extension_m()[3] > frozen


def test_force_sensor_noise_faults_and_seed():
    sim_a = RobotSimulator(seed=7)
    sim_b = RobotSimulator(seed=7)
    samples = np.array([sim_a.force_sample() for _ in range(2000)])
    assert np.array_equal(samples[:10], np.array([sim_b.force_sample() for _ in range(10)]))
    noise = samples - 712.86
    assert noise.std() == pytest.approx(5.0, rel=0.05)
    assert abs(noise.mean()) < 0.5
    sim_a.set_force_sensor_fault(2, 'silent')
    sim_a.set_force_sensor_fault(3, 'stuck')
    first = sim_a.force_sample()
    second = sim_a.force_sample()
    assert math.isnan(first[1]) and math.isnan(second[1])
    assert second[2] == first[2]
    assert second[0] != first[0]
    with pytest.raises(ValueError):
        sim_a.set_force_sensor_fault(7, 'silent')
    assert RobotSimulator(seed=8).force_sample()[0] != RobotSimulator(seed=7).force_sample()[0]


def test_imu_truth_at_rest_and_noise_level():
    perfect = RobotSimulator(SimulationParameters(imu=ImuNoiseParameters.noiseless()))
    sample = perfect.imu_sample()
    assert (sample.roll_rad, sample.pitch_rad, sample.yaw_rad) == (0.0, 0.0, 0.0)
    assert sample.linear_acceleration_m_per_s2 == pytest.approx((0.0, 0.0, 9.81), abs=1e-9)
    assert sample.angular_velocity_rad_per_s == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    rolls, gyros = [], []
    for seed in range(40):
        sim = RobotSimulator(seed=seed)
        for _ in range(20):
            sim.step(0.05, ZERO)
            reading = sim.imu_sample()
            rolls.append(reading.roll_rad)
            gyros.append(reading.angular_velocity_rad_per_s[0])
    assert 0.05 < math.degrees(np.std(rolls)) < 0.25       # MTi-300: ~0.2 deg
    assert 0.01 < math.degrees(np.std(gyros)) < 0.08       # 0.01 deg/s/sqrt(Hz) at 20 Hz


def test_tilted_body_reads_gravity_in_the_imu_frame():
    sim = RobotSimulator(SimulationParameters(imu=ImuNoiseParameters.noiseless()))
    sim.set_state(roll_rad=0.1)
    # The vertical specific force of the state, m (z'' + g) = cos(roll) sum F (whatever the
    # transient of the tilted start makes the forces), seen in the tilted imu_link.
    a = math.cos(0.1) * float(np.sum(sim.leg_forces_n())) / sim.params.mass_kg
    assert a > 1.0
    fx, fy, fz = sim.specific_force_m_per_s2()
    assert (fx, fy, fz) == pytest.approx((0.0, a * math.sin(0.1), a * math.cos(0.1)))


def test_start_delay_holds_the_robot_still():
    sim = RobotSimulator(SimulationParameters(start_delay_s=1.0), load_course('parallel'))
    run(sim, 1.0)
    assert sim.x_m == pytest.approx(0.0, abs=1e-9)
    run(sim, 1.0)
    assert sim.x_m == pytest.approx(0.3, abs=1e-6)
    assert sim.course_x_at(2.0) == pytest.approx(0.3)
    assert sim.course_duration_s() == pytest.approx(1.0 + 4.5 / 0.3)


def test_simulation_is_deterministic():
    def trace(seed):
        sim = RobotSimulator(course=load_course('rough'), seed=seed)
        rng = np.random.default_rng(3)
        out = []
        for _ in range(500):
            sim.step(DT_S, rng.uniform(-0.01, 0.01, 6))
            out.append(sim.force_sample().copy())
        return np.array(out)
    assert np.array_equal(trace(5), trace(5))
