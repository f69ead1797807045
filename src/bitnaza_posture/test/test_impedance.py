"""Impedance baseline core: filter poles, DC gain, step response, stability, sign."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bitnaza_msgs_py import robot
from bitnaza_posture.impedance import (ImpedanceConfig, ImpedanceFilter,
                                       ImpedanceLegController)


def test_poles_and_dc_gain_match_erratum_12():
    f = ImpedanceFilter(114.0, 62.5, 109.0)
    poles = sorted(f.poles(), key=lambda p: p.imag)
    assert poles[0] == pytest.approx(complex(-0.274, -0.939), abs=1e-3)
    assert poles[1] == pytest.approx(complex(-0.274, 0.939), abs=1e-3)
    assert f.dc_gain() == pytest.approx(1.0 / 109.0)
    assert f.damping_ratio() == pytest.approx(0.28, abs=0.005)
    assert f.natural_frequency_rad_per_s() / (2 * math.pi) == pytest.approx(0.156, abs=1e-3)


def test_step_response_settles_to_delta_f_over_k():
    f = ImpedanceFilter()
    dt = 0.004
    values = [f.step(dt, 100.0) for _ in range(int(40.0 / dt))]
    assert values[-1] == pytest.approx(100.0 / 109.0, rel=1e-3)
    # Underdamped (zeta = 0.28): overshoot exp(-pi zeta / sqrt(1 - zeta^2)) = 40 %.
    assert max(values) == pytest.approx(100.0 / 109.0 * 1.40, rel=0.02)


def test_exact_against_continuous_solution():
    f = ImpedanceFilter()
    wn, zeta = f.natural_frequency_rad_per_s(), f.damping_ratio()
    wd = wn * math.sqrt(1 - zeta ** 2)
    for _ in range(100):
        f.step(0.01, 50.0)
    t = 1.0
    exact = 50.0 / 109.0 * (1 - math.exp(-zeta * wn * t) * (
        math.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * math.sin(wd * t)))
    assert f.displacement == pytest.approx(exact, rel=1e-6)


@pytest.mark.parametrize('dt', [0.001, 0.002, 0.004, 0.01, 0.02, 0.05])
def test_stable_and_same_steady_state_for_every_step(dt):
    f = ImpedanceFilter()
    t = 0.0
    peak = 0.0
    while t < 60.0:
        value = f.step(dt, -200.0)
        peak = max(peak, abs(value))
        t += dt
    assert f.displacement == pytest.approx(-200.0 / 109.0, rel=1e-4)
    assert peak < 2.0 * 200.0 / 109.0
    f.reset()
    assert f.displacement == 0.0 and f.rate == 0.0
    assert f.step(0.0, 100.0) == 0.0


def test_filter_rejects_bad_input():
    with pytest.raises(ValueError):
        ImpedanceFilter(114.0, 0.0, 109.0)
    f = ImpedanceFilter()
    with pytest.raises(ValueError):
        f.step(0.01, math.nan)
    with pytest.raises(ValueError):
        f.step(-0.01, 1.0)


def test_more_force_than_reference_retracts_the_leg():
    ctrl = ImpedanceLegController()
    for _ in range(int(30.0 / 0.004)):
        out = ctrl.step(0.004, 812.86, 712.86, 0.080, 0.0, 0.080)
    assert out.valid and out.delta_force_n == pytest.approx(100.0)
    # 100 N / 109 = 0.917 output units = 0.917 mm of retraction.
    assert out.displacement_m == pytest.approx(-0.1 / 109.0, rel=1e-3)
    assert out.target_m == pytest.approx(0.080 - 0.1 / 109.0, abs=1e-6)
    assert out.velocity_m_per_s < 0.0
    ctrl.reset()
    for _ in range(int(30.0 / 0.004)):
        out = ctrl.step(0.004, 612.86, 712.86, 0.080, 0.0, 0.080)
    assert out.displacement_m > 0.0 and out.velocity_m_per_s > 0.0


def test_position_loop_follows_preset_and_clamps():
    ctrl = ImpedanceLegController(ImpedanceConfig(position_gain_per_s=10.0,
                                                  max_velocity_m_per_s=0.1))
    out = ctrl.step(0.004, 712.86, 712.86, 0.085, 0.02, 0.080)
    assert out.velocity_m_per_s == pytest.approx(0.02 + 10.0 * 0.005, abs=1e-6)
    out = ctrl.step(0.004, 712.86, 712.86, 0.150, 0.0, 0.010)
    assert out.velocity_m_per_s == pytest.approx(0.1) and out.saturated
    out = ctrl.step(0.004, 712.86, 712.86, 0.500, 0.0, 0.160)     # beyond the stroke
    assert out.target_m == pytest.approx(0.160) and out.velocity_m_per_s == 0.0


def test_rod_loop_closed_converges_to_target():
    ctrl = ImpedanceLegController()
    x, dt = 0.080, 0.004
    for _ in range(int(40.0 / dt)):
        out = ctrl.step(dt, 912.86, 712.86, 0.080, 0.0, x)
        x += out.velocity_m_per_s * dt
    assert x == pytest.approx(0.080 - 0.2 / 109.0, abs=1e-5)


def test_nan_input_gives_zero_velocity_and_keeps_state():
    ctrl = ImpedanceLegController()
    for _ in range(100):
        ctrl.step(0.004, 812.86, 712.86, 0.08, 0.0, 0.08)
    before = ctrl.displacement_m()
    out = ctrl.step(0.004, math.nan, 712.86, 0.08, 0.0, 0.08)
    assert not out.valid and out.velocity_m_per_s == 0.0
    assert ctrl.displacement_m() == before
    assert np.isfinite(out.velocity_m_per_s)


def test_configure_keeps_displacement():
    ctrl = ImpedanceLegController()
    for _ in range(1000):
        ctrl.step(0.004, 812.86, 712.86, 0.08, 0.0, 0.08)
    before = ctrl.displacement_m()
    ctrl.configure(ImpedanceConfig(m=50.0))
    assert ctrl.displacement_m() == pytest.approx(before)
    assert ctrl.filter.m == 50.0
    with pytest.raises(ValueError):
        ctrl.configure(ImpedanceConfig(output_unit_m=0.0))


# -- guards (issue 7) ----------------------------------------------------------------------
@pytest.mark.parametrize('changes, name', [
    (dict(m=1e-300), 'm'), (dict(k=1.7e308), 'k'), (dict(c=5e-324), 'c'),
    (dict(output_unit_m=5e-324), 'output_unit_m'), (dict(max_velocity_m_per_s=1.0),
                                                    'max_velocity_m_per_s'),
    (dict(position_gain_per_s=math.nan), 'position_gain_per_s'),
])
def test_meaningless_settings_are_rejected_with_reasons(changes, name):
    config = ImpedanceConfig(**changes)
    reasons = config.validate()
    assert reasons and any(name in r for r in reasons)
    with pytest.raises(ValueError, match=name):
        ImpedanceLegController(config)


def test_absurd_dt_gives_zero_velocity_and_a_flag_not_a_crash():
    ctrl = ImpedanceLegController()
    out = ctrl.step(1e300, 900.0, 700.0, 0.08, 0.0, 0.08)
    assert out.numeric_fault and not out.valid and out.velocity_m_per_s == 0.0
    out = ctrl.step(0.004, 1.7e308, -1.7e308, 0.08, 0.0, 0.08)     # delta overflows
    assert out.numeric_fault and out.velocity_m_per_s == 0.0
    out = ctrl.step(0.004, 800.0, 700.0, 0.08, 0.0, 0.08)            # and recovers
    assert out.valid and math.isfinite(out.velocity_m_per_s)


def test_velocity_never_exceeds_the_cylinder_top_speed():
    ctrl = ImpedanceLegController(ImpedanceConfig(position_gain_per_s=200.0,
                                                  max_velocity_m_per_s=0.3))
    out = ctrl.step(0.004, 700.0, 700.0, 0.16, 1e300, 0.0)
    assert out.velocity_m_per_s == robot.CYLINDER_TOP_SPEED_M_PER_S
    out = ctrl.step(0.004, 700.0, 700.0, 0.0, -1e300, 0.16)
    assert out.velocity_m_per_s == -robot.CYLINDER_TOP_SPEED_M_PER_S


def _log_uniform(low, high):
    return st.floats(math.log(low), math.log(high)).map(math.exp)


@settings(max_examples=200, deadline=None)
@given(m=_log_uniform(0.01, 1e5), c=_log_uniform(0.01, 1e5), k=_log_uniform(0.01, 1e5),
       unit=_log_uniform(1e-6, 1.0), gain=st.floats(0.0, 200.0), vmax=st.floats(1e-3, 0.3),
       samples=st.lists(st.tuples(st.floats(0.0, 0.5), st.floats(-1e4, 1e4),
                                  st.floats(100.0, 3000.0), st.floats(-0.05, 0.21),
                                  st.floats(-1.0, 1.0), st.floats(-0.05, 0.21)),
                        min_size=1, max_size=30))
def test_any_accepted_set_gives_finite_bounded_velocities(m, c, k, unit, gain, vmax, samples):
    config = ImpedanceConfig(m=m, c=c, k=k, output_unit_m=unit, position_gain_per_s=gain,
                             max_velocity_m_per_s=vmax)
    if config.validate():
        return
    ctrl = ImpedanceLegController(config)
    for sample in samples:
        out = ctrl.step(*sample)
        assert math.isfinite(out.velocity_m_per_s) and abs(out.velocity_m_per_s) <= vmax
