"""
The identification core against the mock physics (no ROS): the fits follow the plant.

The record is made as leg_identify makes it: one command per sample, answered one sample
later (the CAN cycle's delay), on the physics' own time step.
"""
import math

import numpy as np
import pytest

from bitnaza_drivers.mock.physics import RobotSimulator, SimulationParameters
from bitnaza_posture import funnel
from bitnaza_posture import identification as ident
from bitnaza_msgs_py import robot

DT = 0.004


def _record(leg=2, stiffness=robot.SPRING_STIFFNESS_N_PER_M, tau=0.02, noise=5.0,
            config=ident.ExcitationConfig(duration_s=2.5), dead_samples=1):
    sim = RobotSimulator(SimulationParameters(spring_stiffness_n_per_m=stiffness,
                                              cylinder_time_constant_s=tau,
                                              force_noise_stddev_n=noise), seed=3)
    for _ in range(50):                     # settle the static sag
        sim.step(DT, [0.0] * 6)
    excitation = ident.LegExcitation(config, float(sim.rod_extension_m()[leg - 1]))
    record = ident.LegRecord(leg)
    pending = [0.0] * dead_samples
    t = 0.0
    while t < excitation.total_s:
        x = sim.rod_extension_m()
        command = excitation.command(t, float(x[leg - 1]))
        record.add(t, x, sim.rod_velocity_m_per_s(), sim.force_sample(), command,
                   excitation.phase)
        if excitation.phase == ident.Phase.DONE:
            break
        pending.append(command)
        applied = pending.pop(0)
        velocities = [0.0] * 6
        velocities[leg - 1] = applied
        sim.step(DT, velocities)
        t += DT
    return record


@pytest.fixture(scope='module')
def nominal():
    return _record()


def test_the_excitation_stays_in_its_band_and_returns(nominal):
    data = nominal.arrays()
    x = data['x'][:, 1]
    start = x[0]
    assert np.max(np.abs(x - start)) <= 0.004 + 0.0005
    assert np.max(np.abs(data['u'])) == pytest.approx(0.01)
    assert abs(x[-1] - start) < 0.0005, 'the leg returns to where it started'
    assert data['u'][-1] == 0.0
    others = np.delete(data['x'], 1, axis=1)
    assert np.ptp(others, axis=0).max() < 1e-9, 'one leg at a time'
    levels = np.sign(data['u'][~data['settle']])
    assert (levels > 0).sum() > 50 and (levels < 0).sum() > 50, 'both directions excited'


def test_the_projection_removes_rigid_body_motion():
    p = ident.body_free_projection()
    a = ident.rigid_body_matrix()
    assert np.allclose(p @ a, 0.0)
    assert np.allclose(np.diag(p), 0.5), 'the hexagon: every leg carries half with body free'


@pytest.mark.parametrize('stiffness, tau', [(36000.0, 0.02), (36000.0 * 1.4, 0.02),
                                            (36000.0, 0.06)])
def test_the_fits_follow_the_plant(stiffness, tau):
    record = _record(stiffness=stiffness, tau=tau)
    spring = ident.fit_force_delay(record)
    assert spring.stiffness_n_per_m == pytest.approx(stiffness, rel=0.05)
    assert spring.damping_n_s_per_m == pytest.approx(robot.SPRING_DAMPING_N_S_PER_M, rel=0.5)
    assert spring.delay_samples == 0
    # The moving leg alone sees about half of K: the other five share the load.
    assert spring.direct_slope_n_per_m == pytest.approx(0.5 * stiffness, rel=0.15)
    lag = ident.fit_actuator(record)
    assert lag.time_constant_s == pytest.approx(tau, rel=0.2)
    assert lag.dead_time_samples == 1
    noise = ident.force_noise_rms(record)
    assert all(3.5 < n < 6.5 for n in noise), noise


def test_a_delayed_force_sensor_is_found():
    record = _record(noise=1.0)
    delayed = ident.LegRecord(record.leg)
    forces = [record.force_n[0]] * 3 + record.force_n[:-3]
    for i in range(len(record)):
        delayed.add(record.t_s[i], record.extension_m[i], record.velocity_m_per_s[i],
                    forces[i], record.command_m_per_s[i], record.phase[i])
    assert ident.fit_force_delay(delayed).delay_samples == 3


def test_no_motion_is_refused():
    record = _record(config=ident.ExcitationConfig(duration_s=0.01, settle_s=0.2))
    with pytest.raises(ident.IdentificationError, match='did not move'):
        ident.fit_spring(record)


def test_abort_reasons_name_the_limit():
    limits = ident.SafetyLimits(force_min_n=200.0, force_max_n=1000.0)
    forces = [713.0] * 6
    ext = [0.08] * 6
    assert ident.abort_reason(forces, ext, limits) == ''
    assert ident.abort_reason([713.0] * 5 + [1200.0], ext, limits) == \
        'leg 6: force 1200.0 N outside the limits 200 .. 1000 N'
    assert ident.abort_reason([150.0] + [713.0] * 5, ext, limits).startswith('leg 1: force')
    assert ident.abort_reason([math.nan] + [713.0] * 5, ext, limits) == \
        'leg 1: force sensor invalid (NaN)'
    assert 'stale sensor data' in ident.abort_reason(forces, ext, limits, sample_age_s=0.3)
    assert 'outside the stroke' in ident.abort_reason(forces, [0.158] + [0.08] * 5, limits)
    assert 'outside the band' in ident.abort_reason(forces, [0.08, 0.087] + [0.08] * 4,
                                                    limits, leg=2, start_m=0.08, band_m=0.004)


def test_the_paper_set_is_kept_when_the_plant_allows_it():
    spring = ident.SpringFit(36000.0, 1000.0, (18000.0,) * 6, 18000.0, 0.99, 5.0)
    plant = ident.plant_pair(spring)
    assert plant.kp_n_per_s == pytest.approx(5000.0)
    assert plant.kp_body_free_n_per_s == pytest.approx(2500.0)
    # No disturbance: a b < 5000 * 2 * 0.8 - 2000 = 6000 (95 %: 5700) holds for the paper's 5400.
    budget = ident.Budget(noise_rms_n=5.0, lag_s=0.024)
    choice = ident.closest_feasible_set(plant, budget)
    assert choice.is_paper_set and choice.distance == 0.0 and choice.report.feasible
    # The parallel slopes at 0.3 m/s (sup|d| = 3960 N/s, 110 N kinks): a b < 2040 N/s and
    # varpi > 110 N; the paper's set is outside, the closest feasible one is returned.
    sloped = ident.Budget(disturbance_rate_n_per_s=3960.0, disturbance_jump_n=110.0,
                          noise_rms_n=5.0, lag_s=0.024)
    choice = ident.closest_feasible_set(plant, sloped)
    p = choice.params
    assert choice.report.feasible and not choice.reasons and not choice.is_paper_set
    assert ident.ab_bound(5000.0, 2.0, 0.2, sloped) == 2040.0
    assert p.a_n * p.b_per_s < 0.95 * ident.ab_bound(5000.0, p.u_max, p.rho5, sloped)
    assert choice.report.varpi_n > 1.2 * 110.0
    assert p.kp_n_per_s == 5000.0 and p.stiffness_n_per_m == 36000.0, 'the identified pair'


def test_the_choice_is_feasible_for_the_funnel_node_and_rejects_noise():
    spring = ident.SpringFit(50400.0, 1000.0, (25200.0,) * 6, 25200.0, 0.99, 5.0)
    plant = ident.plant_pair(spring)
    choice = ident.closest_feasible_set(plant, ident.Budget(noise_rms_n=5.0, lag_s=0.02))
    yaml_values = ident.funnel_yaml(choice)['/**']['ros__parameters']
    params = funnel.FunnelParameters(
        a_n=yaml_values['funnel.a'], b_per_s=yaml_values['funnel.b'],
        xi_n=yaml_values['funnel.xi'], rho5=yaml_values['event.rho5'],
        varrho=yaml_values['event.varrho'], u_max=yaml_values['u_max'],
        kp_n_per_s=yaml_values['plant.kp'], stiffness_n_per_m=yaml_values['plant.stiffness'])
    assert funnel.feasibility(params).feasible
    assert yaml_values['plant.stiffness'] == 50400.0 and yaml_values['plant.kp'] == 7000.0
    noisy = ident.closest_feasible_set(plant, ident.Budget(noise_rms_n=80.0, lag_s=0.02))
    assert noisy.params.xi_n >= 6 * 80.0, 'xi clear of the noise'
    slow = ident.closest_feasible_set(plant, ident.Budget(noise_rms_n=5.0, lag_s=0.1))
    assert slow.params.b_per_s * 0.1 <= 0.2 + 1e-9, 'b slow against a slow actuator'
    with pytest.raises(ident.IdentificationError, match='no funnel set'):
        ident.closest_feasible_set(plant, ident.Budget(disturbance_rate_n_per_s=1e6))


def test_the_region_bound_matches_theorem_1():
    spring = ident.SpringFit(36000.0, 1000.0, (36000.0,) * 6, 36000.0, 0.99, 5.0)
    plant = ident.plant_pair(spring)
    budget = ident.Budget(disturbance_rate_n_per_s=500.0)
    rows = ident.feasible_region(plant, budget)
    assert {r.u_max for r in rows} == {1.0, 1.5, 2.0}, 'U = 2.5 needs 0.35 m/s > 0.3'
    for row in rows:
        # At the bound's edge Theorem 1 must just fail, just inside it must hold.
        for ab, expected in ((row.ab_max_n_per_s * 0.99, True), (row.ab_max_n_per_s * 1.01,
                                                                 False)):
            if ab <= 0:
                continue
            params = funnel.FunnelParameters(
                a_n=ab / 5.0, b_per_s=5.0, xi_n=250.0, rho5=row.rho5,
                varrho=0.5 * row.varrho_max, u_max=row.u_max, kp_n_per_s=5000.0,
                stiffness_n_per_m=36000.0, disturbance_rate_bound_n_per_s=500.0)
            assert funnel.feasibility(params).feasible is expected, (row, ab)
