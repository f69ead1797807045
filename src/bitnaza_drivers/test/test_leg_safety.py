"""Unit tests of the leg-safety supervisor: one test (at least) per rule."""
import dataclasses
import math

import pytest

from bitnaza_drivers.legs.leg_safety import (LEGS, SILENT, LegSafetySupervisor,
                                             SafetyConfig, SafetyInputError, SupervisorState)

CFG = SafetyConfig(command_timeout_s=0.1, force_timeout_s=0.05, stroke_min_m=0.01,
                   stroke_max_m=0.15, max_velocity_m_per_s=0.05, quick_stop_delay_s=0.0)


def _feed(sup: LegSafetySupervisor, now_s: float, velocity: float = 0.01,
          rod_m: float = 0.08, skip_force=()) -> None:
    for leg in LEGS:
        if leg not in skip_force:
            sup.force_sample(leg, True, now_s)
        sup.rod_position(leg, rod_m)
        sup.command(leg, velocity, now_s)


def _enabled(now_s: float = 0.0) -> LegSafetySupervisor:
    sup = LegSafetySupervisor(CFG)
    _feed(sup, now_s)
    ok, msg = sup.set_enabled(True, now_s)
    assert ok, msg
    return sup


def test_disabled_at_start_never_moves():
    sup = LegSafetySupervisor(CFG)
    _feed(sup, 0.0)
    d = sup.evaluate(0.0)
    assert d.stop_all and not d.quick_stop and d.velocities_m_per_s == (0.0,) * 6
    assert 'not enabled' in d.reasons


def test_enabled_moves_with_commands():
    sup = _enabled()
    d = sup.evaluate(0.004)
    assert not d.stop_all and d.enabled
    assert d.velocities_m_per_s == (0.01,) * 6


def test_enable_refused_without_fresh_force():
    sup = LegSafetySupervisor(CFG)
    ok, msg = sup.set_enabled(True, 0.0)
    assert not ok and 'no force sample' in msg
    _feed(sup, 0.0)
    ok, msg = sup.set_enabled(True, 1.0)      # samples one second old
    assert not ok and 'stale' in msg


def test_leg_without_command_gets_zero():
    sup = LegSafetySupervisor(CFG)
    for leg in LEGS:
        sup.force_sample(leg, True, 0.0)
        sup.rod_position(leg, 0.08)
    assert sup.set_enabled(True, 0.0)[0]
    sup.command(2, 0.02, 0.0)
    d = sup.evaluate(0.001)
    assert d.velocities_m_per_s == (0.0, 0.02, 0.0, 0.0, 0.0, 0.0) and not d.stop_all


def test_stale_command_stops_all_then_quick_stop():
    sup = _enabled()
    for leg in LEGS:
        sup.force_sample(leg, True, 0.2)
    for leg in LEGS[1:]:
        sup.command(leg, 0.01, 0.2)
    d = sup.evaluate(0.2)                  # leg_1's command is 0.2 s old
    assert d.stop_all and d.velocities_m_per_s == (0.0,) * 6
    assert not d.quick_stop, 'first a zero-velocity cycle'
    assert any('leg_1: command stale' in r for r in d.reasons)
    d = sup.evaluate(0.204)
    assert d.stop_all and d.quick_stop
    # Fresh inputs do not resume motion: the trip is latched until enabled again.
    _feed(sup, 0.21)
    assert sup.evaluate(0.21).stop_all
    assert sup.set_enabled(True, 0.21)[0]
    d = sup.evaluate(0.212)
    assert not d.stop_all and d.velocities_m_per_s == (0.01,) * 6


def test_quick_stop_delay():
    sup = LegSafetySupervisor(SafetyConfig(quick_stop_delay_s=0.05))
    _feed(sup, 0.0)
    assert sup.set_enabled(True, 0.0)[0]
    sup.drive_fault(3, 'EMCY 0x8250')
    assert not sup.evaluate(0.0).quick_stop
    assert not sup.evaluate(0.02).quick_stop
    assert sup.evaluate(0.06).quick_stop


def test_stale_force_stops_all():
    sup = _enabled()
    _feed(sup, 0.04, skip_force=(4,))
    assert not sup.evaluate(0.04).stop_all
    d = sup.evaluate(0.06)                 # leg_4's last sample at 0.0
    assert d.stop_all and any('leg_4: force stale' in r for r in d.reasons)


def test_invalid_force_stops_all():
    sup = _enabled()
    sup.force_sample(5, False, 0.001)
    d = sup.evaluate(0.002)
    assert d.stop_all and d.velocities_m_per_s == (0.0,) * 6
    assert any('leg_5: force invalid' in r for r in d.reasons)


def test_an_invalid_sample_names_the_readers_reason():
    sup = _enabled()
    sup.force_sample(2, False, 0.001, reason='counter frozen')
    d = sup.evaluate(0.002)
    assert d.stop_all and 'leg_2: force invalid (counter frozen)' in d.reasons


def test_a_silent_sensor_is_stale_not_invalid():
    # The reader's own timeout (no frame) is the same fault as the supervisor's
    # force_timeout_s rule: both say "stale", so a stop under load reads as missing data.
    sup = _enabled()
    sup.force_sample(6, False, 0.001, reason=SILENT)
    d = sup.evaluate(0.002)
    assert d.stop_all and d.velocities_m_per_s == (0.0,) * 6
    assert 'leg_6: force stale (sensor silent)' in d.reasons
    assert not any('invalid' in r for r in d.reasons), d.reasons


def test_drive_fault_latched_until_recover():
    sup = _enabled()
    sup.drive_fault(2, 'EMCY 0x2310 overcurrent')
    d = sup.evaluate(0.001)
    assert d.stop_all and any('leg_2: drive fault' in r for r in d.reasons)
    _feed(sup, 0.002)
    ok, msg = sup.set_enabled(True, 0.002)
    assert not ok and 'drive fault' in msg
    sup.recover(0.003)
    d = sup.evaluate(0.003)
    assert d.stop_all and not d.quick_stop and 'not enabled' in d.reasons, \
        'recover leaves the legs disabled'
    assert sup.set_enabled(True, 0.003)[0]
    assert not sup.evaluate(0.004).stop_all


def test_heartbeat_lost_stops_all():
    sup = _enabled()
    sup.heartbeat_lost(6)
    d = sup.evaluate(0.001)
    assert d.stop_all and any('leg_6: heartbeat lost' in r for r in d.reasons)
    assert sup.faults() == ['leg_6: heartbeat lost']


def test_quick_stop_until_reenabled():
    sup = _enabled()
    sup.quick_stop(0.001)
    d = sup.evaluate(0.001)
    assert d.stop_all and d.quick_stop and 'quick stop requested' in d.reasons
    _feed(sup, 0.002)
    assert sup.evaluate(0.002).quick_stop
    assert sup.set_enabled(True, 0.002)[0]
    assert not sup.evaluate(0.003).stop_all


def test_disable_stops_without_quick_stop():
    sup = _enabled()
    sup.set_enabled(False, 0.001)
    d = sup.evaluate(0.001)
    assert d.stop_all and not d.quick_stop and not d.enabled


@pytest.mark.parametrize('rod_m, velocity, expected', [
    (0.15, 0.01, 0.0), (0.16, 0.01, 0.0), (0.15, -0.01, -0.01),
    (0.01, -0.01, 0.0), (0.0, -0.01, 0.0), (0.01, 0.01, 0.01), (0.08, 0.01, 0.01)])
def test_soft_stroke_limits(rod_m, velocity, expected):
    sup = _enabled()
    _feed(sup, 0.001, velocity=velocity, rod_m=rod_m)
    d = sup.evaluate(0.002)
    assert not d.stop_all
    assert d.velocities_m_per_s == (expected,) * 6


def test_unknown_rod_position_refuses_motion():
    sup = LegSafetySupervisor(CFG)
    for leg in LEGS:
        sup.force_sample(leg, True, 0.0)
        sup.command(leg, 0.01, 0.0)
    assert sup.set_enabled(True, 0.0)[0]
    d = sup.evaluate(0.001)
    assert d.velocities_m_per_s == (0.0,) * 6
    assert any('rod position unknown' in r for r in d.reasons)


def test_velocity_clamped():
    sup = _enabled()
    sup.command(1, 1.0, 0.001)
    sup.command(2, -1.0, 0.001)
    d = sup.evaluate(0.002)
    assert d.velocities_m_per_s[:2] == (0.05, -0.05)
    assert any('clamped' in r for r in d.reasons)


def test_stale_commands_forgotten_at_enable():
    sup = _enabled()
    sup.set_enabled(False, 0.01)
    for leg in LEGS:
        sup.force_sample(leg, True, 1.0)
    assert sup.set_enabled(True, 1.0)[0]
    d = sup.evaluate(1.001)
    assert not d.stop_all and d.velocities_m_per_s == (0.0,) * 6


@pytest.mark.parametrize('call', [
    lambda s: s.command(0, 0.0, 0.0), lambda s: s.command(7, 0.0, 0.0),
    lambda s: s.command(1, math.nan, 0.0), lambda s: s.command(1, 'x', 0.0),
    lambda s: s.rod_position(1, math.inf), lambda s: s.force_sample(True, True, 0.0),
    lambda s: s.evaluate(math.nan)])
def test_bad_input_raises_typed_error(call):
    sup = _enabled()
    with pytest.raises(SafetyInputError):
        call(sup)
    assert not sup.evaluate(0.001).stop_all, 'a rejected input changes nothing'


def test_config_validation():
    with pytest.raises(SafetyInputError):
        SafetyConfig(stroke_min_m=0.1, stroke_max_m=0.05)
    with pytest.raises(SafetyInputError):
        SafetyConfig(command_timeout_s=0.0)


# -- force plausibility: rated range and stuck sensors (both faces) ----------------------
def _feed_forces(sup, now_s, forces):
    for leg, force in zip(LEGS, forces):
        sup.force_sample(leg, True, now_s, force_n=force)
        sup.rod_position(leg, 0.08)
        sup.command(leg, 0.01, now_s)


def test_force_outside_rated_range_stops_all_and_names_the_rule():
    sup = LegSafetySupervisor(CFG)
    _feed_forces(sup, 0.0, [700.0 + leg for leg in LEGS])
    assert sup.set_enabled(True, 0.0)[0]
    forces = [700.0 + leg for leg in LEGS]
    forces[2] = 20000.0                       # +20 kN on leg_3 (issue 7, item 7)
    _feed_forces(sup, 0.004, forces)
    d = sup.evaluate(0.004)
    assert d.stop_all and d.velocities_m_per_s == (0.0,) * 6
    assert any(r.startswith('leg_3: force invalid (force out of rated range: 20000 N outside '
                            '[-10000, 10000] N)') for r in d.reasons), d.reasons
    assert sup.evaluate(0.008).quick_stop
    ok, message = sup.set_enabled(True, 0.01)
    assert not ok and 'force out of rated range' in message
    # Exactly at the bound is still plausible.
    sup2 = LegSafetySupervisor(CFG)
    _feed_forces(sup2, 0.0, [10000.0, -10000.0, 0.0, 1.0, 2.0, 3.0])
    assert sup2.set_enabled(True, 0.0)[0]


def test_force_range_may_be_narrowed():
    cfg = SafetyConfig(force_min_n=-100.0, force_max_n=2000.0)
    sup = LegSafetySupervisor(cfg)
    _feed_forces(sup, 0.0, [2500.0] + [700.0] * 5)
    ok, message = sup.set_enabled(True, 0.0)
    assert not ok and 'leg_1: force invalid (force out of rated range: 2500 N' in message


def test_stuck_force_sensor_stops_all():
    cfg = SafetyConfig(force_stuck_noise_n=0.005, force_stuck_time_s=0.5)
    sup = LegSafetySupervisor(cfg)
    t = 0.0
    _feed_forces(sup, t, [700.0] * 6)
    assert sup.set_enabled(True, t)[0]
    enabled_until = None
    while t < 1.0:
        t += 0.004
        # Legs 2..6 move by 0.01 N (one DBC step) every sample; leg_1 repeats 712.5 N.
        _feed_forces(sup, t, [712.5] + [700.0 + 0.01 * (int(t / 0.004) % 2)] * 5)
        d = sup.evaluate(t)
        if d.stop_all and enabled_until is None:
            enabled_until = t
    assert enabled_until is not None and 0.5 <= enabled_until <= 0.51, enabled_until
    assert any(r.startswith('leg_1: force invalid (force stuck: 712.5 N, not moved by more than '
                            '0.005 N for 0.5') for r in d.reasons), d.reasons
    assert not any(r.startswith('leg_2') for r in d.reasons)


def test_noisy_sensors_never_look_stuck():
    import random
    rng = random.Random(1)
    sup = LegSafetySupervisor(SafetyConfig())        # defaults, as the mock runs
    t = 0.0
    _feed_forces(sup, t, [712.86] * 6)
    assert sup.set_enabled(True, t)[0]
    for _ in range(2500):                             # 10 s at 250 Hz, mock noise 5 N
        t += 0.004
        _feed_forces(sup, t, [round(712.86 + rng.gauss(0.0, 5.0), 2) for _ in LEGS])
        assert not sup.evaluate(t).stop_all
    # Without a value (validity only, the old call) the rules do not apply.
    sup.force_sample(1, True, t)
    assert not sup.evaluate(t).stop_all


def test_force_config_validation():
    with pytest.raises(SafetyInputError):
        SafetyConfig(force_min_n=10.0, force_max_n=10.0)
    with pytest.raises(SafetyInputError):
        SafetyConfig(force_stuck_time_s=0.0)
    with pytest.raises(SafetyInputError):
        SafetyConfig(force_stuck_noise_n=math.nan)


def test_state_disabled_enabled_stopping_and_back():
    sup = LegSafetySupervisor(CFG)
    assert sup.state is SupervisorState.DISABLED
    _feed(sup, 0.0)
    assert sup.set_enabled(True, 0.0)[0]
    assert sup.state is SupervisorState.ENABLED and sup.enabled
    sup.drive_fault(2, 'EMCY 0x2310')
    assert sup.evaluate(0.004).stop_all
    assert sup.state is SupervisorState.STOPPING and not sup.enabled
    assert not sup.set_enabled(True, 0.008)[0]            # the fault is latched
    assert sup.state is SupervisorState.STOPPING
    sup.recover(0.01)
    assert sup.state is SupervisorState.DISABLED
    sup.quick_stop(0.02)
    assert sup.state is SupervisorState.STOPPING


def test_default_config_is_the_robots_limits():
    from bitnaza_msgs_py import robot
    cfg = SafetyConfig()
    assert cfg.max_velocity_m_per_s == robot.CYLINDER_TOP_SPEED_M_PER_S
    assert (cfg.force_min_n, cfg.force_max_n) == robot.FORCE_SENSOR_RANGE_N
    assert robot.STROKE_M[0] < cfg.stroke_min_m < cfg.stroke_max_m < robot.STROKE_M[1]


# -- preview: what the CAN master writes ahead of the tick ------------------------------

@pytest.mark.parametrize('rod_m, velocity', [(0.08, 0.01), (0.08, 0.2), (0.08, -0.2),
                                             (0.15, 0.01), (0.01, -0.01), (0.15, -0.01)])
def test_preview_gives_the_velocities_evaluate_gives(rod_m, velocity):
    sup = _enabled()
    _feed(sup, 0.004, velocity=velocity, rod_m=rod_m)
    preview = sup.preview(0.006)
    assert preview == sup.evaluate(0.006).velocities_m_per_s
    assert all(abs(v) <= CFG.max_velocity_m_per_s for v in preview)


def _tripped_by(rule):
    sup = _enabled()
    _feed(sup, 0.004)
    if rule == 'stale force':
        return sup, 0.004 + CFG.force_timeout_s + 0.001
    if rule == 'stale command':
        for leg in LEGS:
            sup.force_sample(leg, True, 0.2)
        return sup, 0.2
    if rule == 'invalid force':
        sup.force_sample(3, False, 0.005, reason='counter frozen')
    elif rule == 'drive fault':
        sup.drive_fault(2, 'EMCY 0x2310')
    elif rule == 'heartbeat lost':
        sup.heartbeat_lost(6)
    return sup, 0.006


@pytest.mark.parametrize('rule', ['stale force', 'stale command', 'invalid force',
                                  'drive fault', 'heartbeat lost'])
def test_preview_refuses_what_would_trip_and_latches_nothing(rule):
    sup, now_s = _tripped_by(rule)
    assert sup.preview(now_s) is None, rule
    assert sup.preview(now_s) is None
    # Nothing latched by the previews: the tick's evaluate trips now, with a zero cycle first.
    assert sup.state is SupervisorState.ENABLED
    decision = sup.evaluate(now_s)
    assert decision.stop_all and not decision.quick_stop, rule
    assert sup.state is SupervisorState.STOPPING


def test_preview_refuses_a_disabled_or_stopping_supervisor_and_counts_no_stop_cycle():
    sup = LegSafetySupervisor(CFG)
    _feed(sup, 0.0)
    assert sup.preview(0.001) is None                  # never enabled
    sup = _enabled()
    sup.set_enabled(False, 0.001)
    assert sup.preview(0.002) is None                  # disabled
    sup = LegSafetySupervisor(dataclasses.replace(CFG, quick_stop_delay_s=0.5))
    _feed(sup, 0.0)
    assert sup.set_enabled(True, 0.0)[0]
    sup.drive_fault(1, 'EMCY 0x2310')
    assert sup.evaluate(0.004).stop_all                 # tripped: zero first
    for i in range(100):
        assert sup.preview(0.005 + i * 1e-4) is None
    # The quick stop still waits for its delay: previews are not cycles.
    assert not sup.evaluate(0.3).quick_stop
    assert sup.evaluate(0.51).quick_stop
