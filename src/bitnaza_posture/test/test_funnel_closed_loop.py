"""The funnel controller against the simulated leg y' = kp u + d, sampled at 20-1000 Hz."""
import math
import os

import numpy as np
import pytest
from hypothesis import given, HealthCheck, settings, strategies as st

from bitnaza_posture.funnel import (feasibility, funnel_boundary, make_parameters,
                                    PAPER_FUNNEL_SETS)
from bitnaza_posture.system.leg_demo import write_leg_demo_figure
from bitnaza_posture.system.simulated_leg import (pulse_disturbance, run_single_leg, SimulatedLeg,
                                                  step_profile)

STEP_N = 1200.0          # larger than psi(0) = 1000 N of every paper set
STEP_TIMES_S = (1.0, 2.0)
DISTURBANCE_N_PER_S = 500.0


def _sine(amplitude_n=150.0, frequency_hz=1.0, base_n=712.86):
    return lambda t: base_n + amplitude_n * math.sin(2.0 * math.pi * frequency_hz * t)


def _consecutive_events(result, mask=None):
    pairs = result.event[1:] & result.event[:-1]
    if mask is not None:
        pairs &= mask[1:] & mask[:-1]
    return int(pairs.sum())


def test_simulated_leg_integrates_kp_u_and_disturbance():
    leg = SimulatedLeg(kp_n_per_s=5000.0, initial_force_n=700.0,
                       disturbance_rate=lambda t: 1000.0)
    leg.advance(0.5, 0.1)
    assert leg.force_n == pytest.approx(700.0 + (2500.0 + 1000.0) * 0.1)
    noisy = SimulatedLeg(noise_std_n=10.0, seed=3)
    samples = np.array([noisy.measure() for _ in range(2000)])
    assert 8.0 < samples.std() < 12.0


@pytest.mark.parametrize('rate_hz', [20.0, 100.0, 1000.0])
def test_printed_sign_fails_where_the_corrected_sign_tracks(rate_hz):
    """Erratum 1: the same run with u = -sat(U_k) leaves the funnel; u = +sat(U_k) does not."""
    params = make_parameters(750.0, 7.2, 250.0)
    runs = {sign: run_single_leg(params, rate_hz, 2.0, _sine(), noise_std_n=5.0,
                                 law_sign=sign) for sign in (1.0, -1.0)}
    good, printed = runs[1.0], runs[-1.0]
    assert good.violation.sum() == 0 and good.breach.sum() == 0
    assert np.abs(good.error_n).max() < 250.0
    # The printed sign drives |e| to the boundary and beyond: breach on most ticks.
    assert printed.violation.sum() > 0.5 * printed.time_s.size
    assert np.abs(printed.error_n).max() >= 1000.0


@pytest.mark.parametrize('funnel', PAPER_FUNNEL_SETS)
@pytest.mark.parametrize('rate_hz', [20.0, 100.0, 1000.0])
def test_closed_loop_with_force_steps_larger_than_psi0(funnel, rate_hz):
    params = make_parameters(*funnel, disturbance_rate_bound_n_per_s=DISTURBANCE_N_PER_S)
    assert feasibility(params).feasible
    r = run_single_leg(params, rate_hz, 4.0, step_profile(step_n=STEP_N),
                       pulse_disturbance(DISTURBANCE_N_PER_S), noise_std_n=10.0, seed=7)
    psi0 = params.psi0_n
    dt = 1.0 / rate_hz
    # A step of 1200 N (+ sine + noise) leaves at most ~450 N to remove at
    # kp U - |dF*/dt| - |d| >= 8500 N/s: the violation lasts < 53 ms (+ one tick).
    recovery_s = (STEP_N + 150.0 + 50.0 - psi0) / (10000.0 - 942.0 - DISTURBANCE_N_PER_S)
    in_violation_window = np.zeros_like(r.event)
    for t_step in STEP_TIMES_S:
        in_violation_window |= (r.time_s >= t_step) & (r.time_s < t_step + recovery_s + dt)
    assert r.violation.any(), 'the step must breach psi(0)'
    assert not (r.violation & ~in_violation_window).any()
    # |e| < a + xi on every other tick (the only a-priori bound, erratum 5).
    assert np.all(np.abs(r.error_n[~r.violation]) < psi0)
    # Away from the step transients (300 ms), the funnel holds without the guard, events are
    # few and never on consecutive ticks.
    steady = np.ones_like(r.event)
    for t_step in STEP_TIMES_S:
        steady &= ~((r.time_s >= t_step) & (r.time_s < t_step + 0.3))
    assert not (r.breach & steady).any()
    assert np.all(np.abs(r.error_n[steady]) < r.funnel_n[steady])
    assert _consecutive_events(r, steady) == 0
    assert 0 < r.event.sum() < 0.1 * r.time_s.size + 10
    assert (r.event & steady).sum() <= 25
    # Between events psi(t - t_k) is the funnel formula and only shrinks.
    quiet = ~r.event
    expected = np.array([funnel_boundary(t - tk, params)
                         for t, tk in zip(r.time_s[quiet], r.event_time_s[quiet])])
    assert np.allclose(r.funnel_n[quiet], expected)
    same_funnel = (np.diff(r.event_time_s) == 0.0)
    assert np.all(np.diff(r.funnel_n)[same_funnel] <= 1e-9)
    # It tracks: the mean true error in the last second is small.
    assert np.abs(r.true_error_n[r.time_s > 3.0]).mean() < 80.0


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(funnel=st.sampled_from(PAPER_FUNNEL_SETS),
       rate_hz=st.sampled_from([20.0, 100.0, 250.0, 1000.0]),
       amplitude_n=st.floats(0.0, 300.0), frequency_hz=st.floats(0.1, 1.0),
       noise_std_n=st.floats(0.0, 20.0), initial_error_n=st.floats(-400.0, 400.0),
       seed=st.integers(0, 10_000))
def test_property_no_breach_for_bounded_force_rate(
        funnel, rate_hz, amplitude_n, frequency_hz, noise_std_n, initial_error_n, seed):
    """sup|dF*/dt| = 2 pi f A <= 1885 N/s < 2000 N/s: the corrected Theorem 1 applies."""
    params = make_parameters(*funnel)
    profile = _sine(amplitude_n, frequency_hz)
    r = run_single_leg(params, rate_hz, 1.5, profile, noise_std_n=noise_std_n, seed=seed,
                       initial_force_n=profile(0.0) - initial_error_n, substeps=2)
    assert not r.violation.any()
    assert not r.breach.any()
    assert np.all(np.abs(r.error_n) < params.psi0_n)
    assert np.all(np.abs(r.error_n) < r.funnel_n)
    if rate_hz >= 100.0:
        # At 20 Hz psi shrinks by 23 % in one tick and an event may fire on the next one
        # (test_events_on_consecutive_ticks_at_20_hz): Theorem 2's dwell time (0.5 ms) does
        # not forbid it. From 100 Hz on the tick is short enough that none fired.
        assert _consecutive_events(r) == 0
    assert r.event.sum() <= 30
    assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= params.u_max)


def test_events_on_consecutive_ticks_at_20_hz():
    # Found by the property test above: a 388 N start error, 20 N of noise, a 208 N sine at
    # 1 Hz, sampled at 20 Hz. psi(50 ms) = 773 N: the gain jumps by a fifth in one tick and the
    # trigger fires on ticks 1 and 2. Allowed: the corrected Theorem 2 bounds the time between
    # events below by delta = 0.53 ms only, far under one tick. The funnel still holds.
    params = make_parameters(750.0, 7.2, 250.0)
    profile = _sine(208.0, 1.0)
    r = run_single_leg(params, 20.0, 1.5, profile, noise_std_n=20.0, seed=113,
                       initial_force_n=profile(0.0) - 388.0, substeps=2)
    assert feasibility(params).delta_s < 1e-3 < 1.0 / 20.0
    assert _consecutive_events(r) == 1 and r.event[1] and r.event[2]
    assert not r.violation.any() and not r.breach.any()
    assert np.all(np.abs(r.error_n) < r.funnel_n)


def test_leg_demo_figure(tmp_path):
    path = os.path.join(tmp_path, 'sub', 'leg_demo.png')
    summary = write_leg_demo_figure(path)
    with open(path, 'rb') as handle:
        assert handle.read(8) == b'\x89PNG\r\n\x1a\n'
    assert os.path.getsize(path) > 20_000
    keys = [k for k, v in summary.items() if isinstance(v, dict)]
    assert keys == ['[750, 7.2, 250]', '[750, 1.25, 250]', '[600, 7.2, 400]']
    for key in keys:
        entry = summary[key]
        assert entry['violations'] > 0 and entry['events'] > 0
        assert entry['feasibility']['feasible']
        assert entry['max_abs_error_n'] < 1000.0 + STEP_N
