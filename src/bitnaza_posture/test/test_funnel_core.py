"""The funnel controller core: the law, the errata, the Theorem 1 / 2 numbers (no ROS)."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from bitnaza_msgs_py import contract, robot
from bitnaza_msgs_py.messages import build_funnel_state, parse_funnel_state
from bitnaza_posture.funnel import (check_terrain, event_threshold_error_n, feasibility,
                                    funnel_boundary, funnel_ratio, FunnelController,
                                    FunnelParameters, FunnelStep, lipschitz_psi,
                                    make_parameters, omega, PAPER_FUNNEL_SETS, saturate, sign,
                                    terrain_disturbance)

P = FunnelParameters()          # [750, 7.20, 250], rho5 0.2, varrho 0.4, U-hat 2


def _converged(params=P, t_s=10.0):
    """Return a controller whose last event was 10 s ago (psi = xi)."""
    ctrl = FunnelController(params)
    ctrl.reset(0.0, 1000.0, 1000.0)
    return ctrl, t_s


# -- saturation, sign, boundary ----------------------------------------------------------
def test_saturate_any_input():
    assert saturate(math.inf, 2.0) == 2.0
    assert saturate(-math.inf, 2.0) == -2.0
    assert saturate(math.nan, 2.0) == 0.0
    assert saturate(1.5, 2.0) == 1.5
    assert saturate(-7.0, 2.0) == -2.0
    assert sign(0.0) == 0.0 and sign(-0.0) == 0.0 and sign(math.nan) == 0.0
    assert sign(3.0) == 1.0 and sign(-1e-12) == -1.0


def test_funnel_ratio_zero_and_negative_denominator_saturate_toward_the_error():
    assert funnel_ratio(250.0, 250.0) == math.inf          # zero denominator
    assert funnel_ratio(-300.0, 250.0) == -math.inf        # negative denominator
    assert funnel_ratio(0.0, 0.0) == 0.0
    assert saturate(funnel_ratio(250.0, 250.0), 2.0) == 2.0
    assert saturate(funnel_ratio(-300.0, 250.0), 2.0) == -2.0
    assert funnel_ratio(100.0, 300.0) == pytest.approx(0.5)


def test_funnel_boundary():
    assert funnel_boundary(0.0, P) == 1000.0
    assert funnel_boundary(-1.0, P) == 1000.0
    assert funnel_boundary(1.0, P) == pytest.approx(750.0 * math.exp(-7.2) + 250.0)
    assert funnel_boundary(math.inf, P) == 250.0


# -- the sign (erratum 1) ----------------------------------------------------------------
def test_positive_error_raises_the_force():
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 900.0, 800.0)
    step = ctrl.step(0.0, 900.0, 800.0)          # e = +100 N: the force must go up
    assert step.error_n == 100.0
    assert step.u == pytest.approx(100.0 / 900.0)
    assert step.velocity_command_m_per_s == pytest.approx(100.0 / 900.0 * 5000.0 / 36000.0)
    printed = FunnelController(P, law_sign=-1.0)
    printed.reset(0.0, 900.0, 800.0)
    assert printed.step(0.0, 900.0, 800.0).u == pytest.approx(-100.0 / 900.0)


# -- odd symmetry (erratum 3) ------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(1e-4, 0.2), st.floats(0.0, 1200.0)), min_size=1,
                max_size=40))
def test_odd_symmetry_and_identical_event_times(ticks):
    plus, minus = FunnelController(P), FunnelController(P)
    plus.reset(0.0, 0.0, 0.0)
    minus.reset(0.0, 0.0, 0.0)
    t = 0.0
    for dt, e in ticks:
        t += dt
        a = plus.step(t, e, 0.0)
        b = minus.step(t, -e, 0.0)
        assert b.u == -a.u
        assert b.event == a.event and b.event_time_s == a.event_time_s
        assert b.violation == a.violation and b.u_bar == a.u_bar
        assert abs(a.u) <= P.u_max


def test_negative_error_does_not_trigger_every_tick():
    """The printed min{U_k, U-hat} is negative for e < 0 and would fire every tick."""
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 0.0, 0.0)
    events = [ctrl.step(0.001 * i, -20.0, 0.0).event for i in range(1, 200)]
    assert not any(events)
    assert ctrl.step(0.2, -20.0, 0.0).u_bar == pytest.approx(0.8)


# -- breach guard (erratum 4) ------------------------------------------------------------
def test_breach_inside_psi0_forces_an_event_and_uses_psi0():
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 0.0, 0.0)
    psi = funnel_boundary(0.5, P)                 # 270.5 N
    step = ctrl.step(0.5, 400.0, 0.0)             # psi(0.5) <= |e| < psi(0)
    assert 400.0 >= psi
    assert step.event and step.breach and not step.violation
    assert step.funnel_n == 1000.0 and step.event_time_s == 0.5
    assert step.u == pytest.approx(400.0 / 600.0) and step.u > 0.0
    assert ctrl.counters.breaches == 1 and ctrl.counters.events == 1


def test_violation_outside_psi0_applies_full_input_every_tick():
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 0.0, 0.0)
    for i, t in enumerate((0.01, 0.02, 0.03)):
        step = ctrl.step(t, -1500.0, 0.0)
        assert step.violation and step.breach and step.event
        assert step.u == -P.u_max
        assert step.u_k == -P.u_max and step.u_bar == P.u_max
        assert step.event_time_s == t
        assert all(math.isfinite(v) for v in step.as_record().values())
    assert ctrl.counters.violations == 3
    step = ctrl.step(0.04, -1000.0, 0.0)          # |e| = psi(0) exactly: still a violation
    assert step.violation and step.u == -P.u_max


def test_violation_tick_at_tau_zero_is_not_an_event():
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 0.0, 0.0)                     # t_k = 0
    step = ctrl.step(0.0, 1500.0, 0.0)            # tau = 0, |e| >= psi(0): a violation
    assert step.violation and step.breach and not step.event
    assert step.event_time_s == 0.0 and step.u == P.u_max
    assert ctrl.counters.events == 0 and ctrl.counters.violations == 1
    again = ctrl.step(0.0, 1500.0, 0.0)           # same stamp again: t_k does not move
    assert not again.event and ctrl.counters.events == 0
    later = ctrl.step(0.004, 1500.0, 0.0)         # a new stamp: t_k moves, an event
    assert later.event and later.violation and later.event_time_s == 0.004
    assert ctrl.counters.events == 1 and ctrl.counters.violations == 3


def test_at_most_one_event_per_tick():
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 0.0, 0.0)
    first = ctrl.step(1.0, 120.0, 0.0)            # converged funnel, 120 N > threshold
    assert first.event and not first.breach
    again = ctrl.step(1.0, 120.0, 0.0)            # same stamp: tau = 0, U_k = U_s
    assert not again.event
    assert again.u_k == again.u_s


# -- non-finite inputs (erratum 9) -------------------------------------------------------
@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize('position', [0, 1, 2])
def test_non_finite_input_holds_zero_output(bad, position):
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 700.0, 690.0)
    args = [0.01, 700.0, 690.0]
    args[position] = bad
    step = ctrl.step(*args)
    assert not step.input_valid
    assert step.u == 0.0 and step.velocity_command_m_per_s == 0.0
    assert all(math.isfinite(v) for v in step.as_record().values())
    assert ctrl.counters.invalid_inputs == 1
    assert ctrl.step(0.02, 700.0, 690.0).input_valid


# -- reset (erratum 8) and parameters ----------------------------------------------------
def test_reset_semantics():
    ctrl = FunnelController(P)
    assert ctrl.event_time_s is None
    assert ctrl.reset(3.0, 712.86, 700.0) is True
    assert ctrl.event_time_s == 3.0
    assert ctrl.initial_error_n == pytest.approx(12.86)
    step = ctrl.step(3.0, 712.86, 700.0)
    assert step.funnel_n == 1000.0 and not step.event
    ctrl.step(3.5, 800.0, 700.0)
    assert ctrl.reset(4.0, 0.0, 1500.0) is False  # |e(0)| >= psi(0): the paper's x0 = 0 case
    assert ctrl.event_time_s == 4.0 and ctrl.counters.resets == 2
    assert ctrl.reset(math.nan, 0.0, 0.0) is False and ctrl.event_time_s == 4.0


def test_step_before_reset_resets_at_the_first_sample():
    ctrl = FunnelController(P)
    step = ctrl.step(5.0, 750.0, 700.0)
    assert ctrl.event_time_s == 5.0 and step.funnel_n == 1000.0 and not step.event


def test_set_parameters_keeps_event_time_and_rejects_invalid():
    ctrl = FunnelController(P)
    ctrl.reset(2.0, 0.0, 0.0)
    ctrl.step(2.1, 10.0, 0.0)
    ctrl.set_parameters(make_parameters(750.0, 5.0, 250.0))
    step = ctrl.step(2.3, 10.0, 0.0)
    assert step.event_time_s == 2.0
    assert step.funnel_n == pytest.approx(750.0 * math.exp(-5.0 * 0.3) + 250.0)
    with pytest.raises(ValueError, match='rho5'):
        ctrl.set_parameters(FunnelParameters(rho5=1.0))
    assert ctrl.params.b_per_s == 5.0


def test_validate_reasons():
    assert FunnelParameters().validate() == []
    reasons = FunnelParameters(a_n=0.0, b_per_s=-1.0, xi_n=math.nan, u_max=0.0, rho5=0.0,
                               varrho=1.0).validate()
    assert len(reasons) == 6
    assert any('a_n' in r for r in reasons) and any('varrho' in r for r in reasons)


# -- event threshold (erratum 7) ---------------------------------------------------------
def _threshold_closed_form(a, xi, c=0.16):
    """|e| where x a / ((xi - x)(a + xi - x)) = rho5 varrho U-hat (U-bar on its floor)."""
    psi0 = a + xi
    bq = c * (xi + psi0) + a
    return (bq - math.sqrt(bq * bq - 4.0 * c * c * xi * psi0)) / (2.0 * c)


def test_event_threshold_numbers():
    assert event_threshold_error_n(P) == pytest.approx(42.41, abs=0.01)
    assert event_threshold_error_n(P) == pytest.approx(_threshold_closed_form(750.0, 250.0))
    p3 = make_parameters(600.0, 7.2, 400.0)
    assert event_threshold_error_n(p3) == pytest.approx(78.87, abs=0.01)
    assert 0.16 < event_threshold_error_n(P) / 250.0 < 0.18
    assert 0.19 < event_threshold_error_n(p3) / 400.0 < 0.21
    assert event_threshold_error_n(P, 0.0) == 1000.0
    assert event_threshold_error_n(P, 0.05) > event_threshold_error_n(P)


@pytest.mark.parametrize('sgn', [1.0, -1.0])
def test_controller_fires_at_the_event_threshold(sgn):
    threshold = event_threshold_error_n(P)
    below, t = _converged()
    assert not below.step(t, sgn * (threshold - 0.05), 0.0).event
    above, t = _converged()
    step = above.step(t, sgn * (threshold + 0.05), 0.0)
    assert step.event and not step.breach and step.funnel_n == 1000.0


# -- Theorem 1 / 2 numbers (errata 2 and 6) ----------------------------------------------
def test_lipschitz_and_omega():
    assert lipschitz_psi(P) == pytest.approx(5400.0)
    assert omega(P) == pytest.approx(7400.0)
    assert omega(FunnelParameters(disturbance_rate_bound_n_per_s=500.0)) == 7900.0
    assert lipschitz_psi(make_parameters(750.0, 1.25, 250.0)) == 937.5


@pytest.mark.parametrize('funnel, varpi, delta_s, rho5_bound', [
    ((750.0, 7.20, 250.0), 1e6 / 14800.0, 1.45072e-4, 0.26),
    ((750.0, 1.25, 250.0), 125.0, 2500.0 / 820312.5, 0.70625),
    ((600.0, 7.20, 400.0), 1.6e6 / 12640.0, 6.7945e-4, 0.368),
])
def test_feasibility_numbers_of_the_paper_sets(funnel, varpi, delta_s, rho5_bound):
    report = feasibility(make_parameters(*funnel))
    assert report.feasible and report.reasons == []
    assert report.varpi_n == pytest.approx(varpi)
    assert report.delta_s == pytest.approx(delta_s, rel=1e-4)
    assert report.rho5_bound == pytest.approx(rho5_bound)
    assert report.max_force_rate_n_per_s == 10000.0
    assert report.varrho_u_max == pytest.approx(0.8)
    assert 'feasible' in report.summary()


def test_delta_by_hand():
    # delta = rho5 varrho U varpi^2 / (a b (a + xi - varpi)), seconds.
    varpi = 5000.0 * 0.8 * 250.0 / (2.0 * 7400.0)
    hand = 0.2 * 0.4 * 2.0 * varpi ** 2 / (750.0 * 7.2 * (1000.0 - varpi))
    assert feasibility(P).delta_s == pytest.approx(hand)
    report = feasibility(P, initial_error_n=-950.0)     # varpi limited by psi0 - |e(0)|
    assert report.varpi_n == pytest.approx(50.0)
    assert report.delta_s == pytest.approx(0.16 * 2500.0 / (5400.0 * 950.0))


@pytest.mark.parametrize('params, word', [
    (FunnelParameters(rho5=0.3), 'rho5'),
    (FunnelParameters(u_max=1.0, varrho=0.4), 'Omega'),
    (FunnelParameters(varrho=0.6), 'varrho*Umax'),
    (FunnelParameters(force_rate_bound_n_per_s=5000.0), 'Omega'),
    (FunnelParameters(a_n=-1.0), 'a_n'),
])
def test_infeasible_sets_give_reasons(params, word):
    report = feasibility(params)
    assert not report.feasible
    assert any(word in r for r in report.reasons), report.reasons


def test_initial_error_outside_psi0_is_infeasible():
    report = feasibility(P, initial_error_n=712.86 + 300.0)
    assert not report.feasible and any('e(0)' in r for r in report.reasons)


def test_all_paper_sets_feasible_with_default_plant():
    assert all(feasibility(make_parameters(*s)).feasible for s in PAPER_FUNNEL_SETS)


# -- the record ----------------------------------------------------------------------------
def test_step_record_matches_contract():
    names = {f for f in FunnelStep.__dataclass_fields__}
    assert set(contract.FUNNEL_STATE_NAMES) <= names
    ctrl = FunnelController(P)
    record = ctrl.step(1.0, 800.0, 700.0).as_record()
    assert list(record) == list(contract.FUNNEL_STATE_NAMES)
    parsed = parse_funnel_state(build_funnel_state(record))
    assert parsed['error_n'] == 100.0 and parsed['funnel_n'] == 1000.0
    assert parsed['event'] == 0.0 and parsed['violation'] == 0.0


# -- guarded parameters and outputs (issue 7) -------------------------------------------
TINY_HUGE = (1e-300, 5e-324, -1e-300, 0.0, 1e300, 1.7e308, math.nan, math.inf, -math.inf)


@pytest.mark.parametrize('changes', [
    dict(a_n=1e-300, b_per_s=1e-300), dict(a_n=1e-300), dict(b_per_s=1e-300),
    dict(a_n=5e-324, xi_n=5e-324), dict(a_n=1e-300, xi_n=1e-300),
    dict(u_max=1e-300, kp_n_per_s=1e-300), dict(u_max=5e-324), dict(kp_n_per_s=5e-324),
    dict(stiffness_n_per_m=1e-308), dict(stiffness_n_per_m=1e300),
    dict(kp_n_per_s=1.7e308, u_max=1e300), dict(rho5=1e-300, varrho=1e-300),
    dict(force_rate_bound_n_per_s=1.7e308), dict(disturbance_rate_bound_n_per_s=math.inf),
])
def test_tiny_and_huge_sets_are_rejected_with_reasons_never_an_exception(changes):
    params = FunnelParameters(**changes)
    reasons = params.validate()
    assert reasons and all(isinstance(r, str) for r in reasons)
    assert any(name in r for r in reasons for name in changes), reasons
    report = feasibility(params)
    assert not report.feasible and report.reasons
    with pytest.raises(ValueError):
        FunnelController(params)


def test_hard_ranges_bound_stiffness_and_kp():
    assert FunnelParameters(stiffness_n_per_m=999.0).validate()
    assert FunnelParameters(stiffness_n_per_m=1e7 * 1.001).validate()
    assert not FunnelParameters(stiffness_n_per_m=1e3).validate()
    assert FunnelParameters(kp_n_per_s=9.9).validate()
    assert FunnelParameters(kp_n_per_s=2e6).validate()
    assert any('kp_n_per_s' in r for r in FunnelParameters(kp_n_per_s=2e6).validate())


def test_command_is_clamped_to_the_cylinder_top_speed():
    # kp U-hat / K = 1e6 * 2 / 1e3 = 2000 m/s unclamped.
    params = FunnelParameters(kp_n_per_s=1e6, stiffness_n_per_m=1e3)
    assert not params.validate()
    ctrl = FunnelController(params)
    ctrl.reset(0.0, 700.0, 700.0)
    up = ctrl.step(0.004, 1500.0, 700.0)
    assert up.velocity_command_m_per_s == robot.CYLINDER_TOP_SPEED_M_PER_S
    down = ctrl.step(0.008, 100.0, 700.0)
    assert down.velocity_command_m_per_s == -robot.CYLINDER_TOP_SPEED_M_PER_S
    # The default set stays below the clamp, so its results are unchanged (0.278 m/s).
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 700.0, 700.0)
    assert ctrl.step(0.004, 2000.0, 700.0).velocity_command_m_per_s == pytest.approx(
        2.0 * 5000.0 / 36000.0)


def test_non_finite_intermediate_gives_zero_velocity_and_a_flag_never_a_clamped_nan():
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 700.0, 700.0)
    ctrl._velocity_per_u = math.inf      # what kp/K = inf would do (validate prevents it)
    step = ctrl.step(0.004, 800.0, 700.0)
    assert step.numeric_fault and step.velocity_command_m_per_s == 0.0 and step.u == 0.0
    assert ctrl.counters.numeric_faults == 1
    ctrl._velocity_per_u = math.nan
    step = ctrl.step(0.008, 600.0, 700.0)      # u < 0: a NaN must not become -v_max
    assert step.numeric_fault and step.velocity_command_m_per_s == 0.0
    # Finite inputs whose difference overflows are an invalid input, not an inf error.
    ctrl = FunnelController(P)
    step = ctrl.step(1.0, 1.7e308, -1.7e308)
    assert not step.input_valid and step.velocity_command_m_per_s == 0.0


def test_a_stamp_that_goes_backwards_resets_the_funnel_instead_of_freezing_it():
    ctrl = FunnelController(P)
    ctrl.reset(0.0, 700.0, 700.0)
    ctrl.step(0.5, 700.0, 700.0)
    bad = ctrl.step(1000.0, 1700.0, 700.0)       # one sample stamped 1000 s ahead: an event
    assert bad.event and ctrl.event_time_s == 1000.0
    back = ctrl.step(1.0, 750.0, 700.0)
    assert back.time_reset and ctrl.counters.time_reversals == 1
    assert back.event_time_s == 1.0 and back.funnel_n == P.psi0_n
    later = ctrl.step(1.2, 750.0, 700.0)
    assert not later.time_reset
    assert later.funnel_n == pytest.approx(750.0 * math.exp(-7.2 * 0.2) + 250.0)
    assert later.funnel_n < 0.5 * P.psi0_n       # decays again: not frozen at psi(0)


def _log_uniform(low, high):
    return st.floats(math.log(low), math.log(high)).map(math.exp)


PARAMETER_STRATEGY = st.builds(
    FunnelParameters,
    a_n=_log_uniform(1.0, 1e5), b_per_s=_log_uniform(1e-3, 1e3), xi_n=_log_uniform(1.0, 1e5),
    rho5=st.floats(1e-3, 0.999), varrho=st.floats(1e-3, 0.999),
    u_max=_log_uniform(1e-3, 1e3), kp_n_per_s=_log_uniform(10.0, 1e6),
    stiffness_n_per_m=_log_uniform(1e3, 1e7),
    force_rate_bound_n_per_s=st.floats(0.0, 1e6),
    disturbance_rate_bound_n_per_s=st.floats(0.0, 1e6))
ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(TINY_HUGE))


@settings(max_examples=300, deadline=None)
@given(params=PARAMETER_STRATEGY,
       samples=st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e308, 1e308),
                                  st.floats(-1e308, 1e308)), min_size=1, max_size=30))
def test_any_accepted_set_gives_finite_bounded_outputs(params, samples):
    if params.validate():
        return              # float rounding at a bound; the validator decides
    report = feasibility(params)          # never raises, for feasible and infeasible sets
    assert isinstance(report.feasible, bool)
    ctrl = FunnelController(params)
    for t_s, desired, measured in samples:
        step = ctrl.step(t_s, desired, measured)
        v = step.velocity_command_m_per_s
        assert math.isfinite(v) and abs(v) <= robot.CYLINDER_TOP_SPEED_M_PER_S
        assert math.isfinite(step.u) and abs(step.u) <= params.u_max
        assert math.isfinite(step.funnel_n) and step.funnel_n <= params.psi0_n


@settings(max_examples=300, deadline=None)
@given(values=st.fixed_dictionaries({
    name: ANY_FLOAT for name in ('a_n', 'b_per_s', 'xi_n', 'rho5', 'varrho', 'u_max',
                                 'kp_n_per_s', 'stiffness_n_per_m')}))
def test_validation_and_feasibility_never_raise(values):
    params = FunnelParameters(**values)
    reasons = params.validate()
    report = feasibility(params, initial_error_n=values['a_n'])
    if reasons:
        assert not report.feasible
    else:
        FunnelController(params)        # an accepted set builds a controller


# -- the terrain's disturbance budget (Theorem 1's sup|d|) --------------------------------
def _ramp(height_m, step_m=0.001, ramp_m=0.3, plateau_m=0.5, start_m=1.5):
    n = int(round(2.0 / step_m))
    xs = [1.0 + i * step_m for i in range(n)]
    corners = (start_m, start_m + ramp_m, start_m + ramp_m + plateau_m,
               start_m + 2 * ramp_m + plateau_m)

    def h(x):
        if x <= corners[0] or x >= corners[3]:
            return 0.0
        if x < corners[1]:
            return height_m * (x - corners[0]) / ramp_m
        if x <= corners[2]:
            return height_m
        return height_m * (corners[3] - x) / ramp_m
    return xs, [h(x) for x in xs]


def test_terrain_disturbance_of_the_110_mm_ramp():
    xs, hs = _ramp(0.110)
    d = terrain_disturbance(xs, hs, 0.3)
    # K v |dh/dx| = 36000 * 0.3 * 0.110 / 0.3 and B v |change of dh/dx| = 1000 * 0.3 * 0.367
    assert d.max_grade == pytest.approx(0.110 / 0.3, rel=1e-6)
    assert d.rate_n_per_s == pytest.approx(3960.0, rel=1e-6)
    assert d.jump_n == pytest.approx(110.0, rel=1e-6)
    fast = terrain_disturbance(xs, hs, 0.6)
    assert fast.rate_n_per_s == pytest.approx(2 * d.rate_n_per_s)
    assert fast.jump_n == pytest.approx(2 * d.jump_n)
    flat = terrain_disturbance(xs, [0.0] * len(xs), 0.3)
    assert flat.rate_n_per_s == 0.0 and flat.jump_n == 0.0


def test_terrain_disturbance_finds_a_kink_between_coarse_samples():
    xs, hs = _ramp(0.110, step_m=0.0137)          # the corners fall between samples
    d = terrain_disturbance(xs, hs, 0.3)
    assert d.rate_n_per_s == pytest.approx(3960.0, rel=1e-6)
    assert d.jump_n == pytest.approx(110.0, rel=1e-6)


@pytest.mark.parametrize('xs, hs, speed', [
    ([0.0, 1.0], [0.0, 0.0], 0.3),                 # too few samples
    ([0.0, 1.0, 1.0], [0.0, 0.0, 0.0], 0.3),       # x not increasing
    ([0.0, 1.0, 2.0], [0.0, math.nan, 0.0], 0.3),  # non-finite height
    ([0.0, 1.0, 2.0], [0.0, 0.0, 0.0], -0.1),      # negative speed
])
def test_terrain_disturbance_rejects_bad_profiles(xs, hs, speed):
    with pytest.raises(ValueError):
        terrain_disturbance(xs, hs, speed)


def test_theorem_1_with_the_terrain_per_funnel_set():
    steep = terrain_disturbance(*_ramp(0.110), 0.3)
    gentle = terrain_disturbance(*_ramp(0.050), 0.3)
    best = make_parameters(*PAPER_FUNNEL_SETS[0])
    slow = make_parameters(*PAPER_FUNNEL_SETS[1])
    # [750, 7.20, 250] on the 110 mm ramp: Omega = 2000 + 3960 + 5400 > kp*Umax = 10000.
    check = check_terrain(best, steep)
    assert not check.inside and not check.report.feasible
    assert check.report.omega_n_per_s == pytest.approx(11360.0)
    assert any('must exceed Omega' in r for r in check.reasons)
    # [750, 1.25, 250]: the rates fit (Omega = 6897.5 N/s) but the 110 N kink step does not
    # fit inside varpi = kp (1 - rho5) xi / (2 Omega) = 72.5 N.
    check = check_terrain(slow, steep)
    assert check.report.feasible and not check.jump_inside and not check.inside
    assert check.report.varpi_n == pytest.approx(5000 * 0.8 * 250 / (2 * 6897.5))
    # On the 50 mm ramp (1800 N/s, 50 N steps) the slow funnel is inside, the best is not.
    assert check_terrain(slow, gentle).inside
    assert not check_terrain(best, gentle).inside
    # The parameters' own sup|d| is replaced, not added to.
    assert check_terrain(FunnelParameters(**{**best.__dict__,
                                             'disturbance_rate_bound_n_per_s': 1e5}),
                         gentle).report.omega_n_per_s == pytest.approx(2000 + 1800 + 5400)
