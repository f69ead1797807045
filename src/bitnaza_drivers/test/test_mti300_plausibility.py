"""Plausibility of MTi-300 samples (ROS-free): every rule broken on purpose."""
import math
import random

import pytest

from bitnaza_drivers.imu import mtdata2
from bitnaza_drivers.imu import xbus_framing as framing
from bitnaza_drivers.imu.mti300_plausibility import ImuPlausibility, PlausibilityLimits, RULES
from bitnaza_msgs_py.geometry import rpy_to_quaternion
from bitnaza_msgs_py.robot import (IMU_ACCELERATION_RANGE_M_PER_S2,
                                   IMU_ANGULAR_RATE_RANGE_RAD_PER_S)

G = 9.80665
PERIOD_S = 0.05


def packet(i, roll=0.0, rates=(0.0, 0.0, 0.0), accel=(0.0, 0.0, G), **fields):
    """Return a decoded packet as the driver configures them (counter i)."""
    args = dict(packet_counter=i & 0xFFFF, sample_time_fine=i * 500,
                quaternion=rpy_to_quaternion(roll, 0.0, 0.0), acceleration_m_per_s2=accel,
                rate_of_turn_rad_per_s=rates, status_word=0x3)
    args.update(fields)
    args = {k: v for k, v in args.items() if v is not None}
    return mtdata2.decode_mtdata2(mtdata2.encode_mtdata2(**args))


class Stream:
    """A checker fed with packets PERIOD_S apart."""

    def __init__(self, **limits):
        self.check = ImuPlausibility(PlausibilityLimits(**limits))
        self.i = 0

    def feed(self, **kwargs):
        self.i += 1
        return self.check.check(packet(self.i, **kwargs), self.i * PERIOD_S)

    def warm(self, n=6, **kwargs):
        verdicts = [self.feed(**kwargs) for _ in range(n)]
        assert [v.accepted for v in verdicts] == [False] + [True] * (n - 1)
        assert verdicts[0].rule == 'start'
        return verdicts


def test_first_sample_waits_for_confirmation_then_values_pass_through():
    s = Stream()
    first = s.feed(roll=0.1, rates=(0.01, 0.02, 0.03), accel=(0.1, -0.2, 9.8))
    assert not first.accepted and first.rule == 'start' and first.values is None
    second = s.feed(roll=0.1, rates=(0.01, 0.02, 0.03), accel=(0.1, -0.2, 9.8))
    assert second.accepted
    v = second.values
    assert v.orientation == pytest.approx(rpy_to_quaternion(0.1, 0.0, 0.0), abs=1e-6)
    assert v.rate_of_turn_rad_per_s == pytest.approx((0.01, 0.02, 0.03), abs=1e-6)
    assert v.acceleration_m_per_s2 == pytest.approx((0.1, -0.2, 9.8), abs=1e-6)
    assert s.check.counters['confirmed_steps'] == 1


@pytest.mark.parametrize('fields, rule', [
    (dict(accel=(0.0, 0.0, 1e6)), 'acceleration_range'),
    (dict(accel=(-IMU_ACCELERATION_RANGE_M_PER_S2 - 1.0, 0.0, G)), 'acceleration_range'),
    (dict(rates=(0.0, IMU_ANGULAR_RATE_RANGE_RAD_PER_S + 0.1, 0.0)), 'rate_range'),
    (dict(free_acceleration_m_per_s2=(0.0, 0.0, 215.0)), 'free_acceleration_range'),
    (dict(magnetic_field=(41.0, 0.0, 0.0)), 'magnetic_field_range'),
    (dict(temperature_c=300.0), 'temperature_range'),
    (dict(accel=(0.0, math.nan, G)), 'non_finite'),
    (dict(rates=(math.inf, 0.0, 0.0)), 'non_finite'),
    (dict(quaternion=(1.05, 0.0, 0.0, 0.0)), 'quaternion_norm'),
    (dict(quaternion=(0.0, 0.0, 0.0, 0.0)), 'quaternion_norm'),
    (dict(quaternion=None, rotation_matrix=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                            (0.0, 0.0, -1.0))), 'rotation_matrix'),
    (dict(quaternion=None, rotation_matrix=((1.2, 0.0, 0.0), (0.0, 1.0, 0.0),
                                            (0.0, 0.0, 1.0))), 'rotation_matrix'),
    (dict(quaternion=None, euler_deg=(0.0, 95.0, 0.0)), 'euler_range'),
    (dict(quaternion=None, euler_deg=(181.0, 0.0, 0.0)), 'euler_range'),
])
def test_each_rule_rejects_and_is_counted(fields, rule):
    s = Stream()
    s.warm()
    verdict = s.feed(**fields)
    assert not verdict.accepted and verdict.rule == rule and verdict.values is None
    assert s.check.counters[rule] == 1
    assert s.check.last_rejection.startswith(rule)
    assert s.feed().accepted                  # the stream goes on


def test_values_at_the_measuring_ranges_pass():
    s = Stream(spike_acceleration_m_per_s2=400.0, spike_rate_rad_per_s=15.7)
    s.warm(accel=(0.0, 0.0, IMU_ACCELERATION_RANGE_M_PER_S2),
           rates=(0.0, 0.0, -IMU_ANGULAR_RATE_RANGE_RAD_PER_S * 0.999999))
    assert s.feed(quaternion=(1.005, 0.0, 0.0, 0.0)).accepted      # within the tolerance
    assert s.check.counters['acceleration_range'] == 0


def test_packet_without_a_valid_field_is_not_published():
    s = Stream()
    s.warm()
    # GNSS-only packet of a real MTi capture: counter, time, status, unknown items.
    gnss = packet(100, quaternion=None, accel=None, rates=None,
                  extra_items=[(0x7010, bytes(94)), (0x7030, bytes(59))])
    verdict = s.check.check(gnss, 100 * PERIOD_S)
    assert not verdict.accepted and verdict.rule == 'no_valid_field'
    # Orientation alone, but status bit 1 clear: nothing valid either.
    invalid = packet(101, accel=None, rates=None, status_word=0x1)
    assert s.check.check(invalid, 101 * PERIOD_S).rule == 'no_valid_field'
    # Orientation invalid but rates valid: published without orientation.
    partial = s.check.check(packet(102, status_word=0x1), 102 * PERIOD_S)
    assert partial.accepted and partial.values.orientation is None
    assert partial.values.rate_of_turn_rad_per_s is not None


def test_the_same_frame_twice_is_a_duplicate():
    s = Stream()
    s.warm()
    p = packet(s.i)
    verdict = s.check.check(p, s.i * PERIOD_S + 0.001)
    assert verdict.rule == 'duplicate'


@pytest.mark.parametrize('fields', [dict(accel=(0.0, 0.0, 40.0)),
                                    dict(accel=(0.0, 0.0, -G)),
                                    dict(rates=(2.0, 0.0, 0.0)),
                                    dict(roll=0.3)])
def test_single_sample_spike_is_never_published(fields):
    s = Stream()
    s.warm()
    verdict = s.feed(**fields)
    assert not verdict.accepted and verdict.rule == 'spike'
    assert s.check.counters['spike'] == 1
    after = [s.feed() for _ in range(5)]
    assert all(v.accepted for v in after)
    assert s.check.counters['confirmed_steps'] == 1      # only the start


@pytest.mark.parametrize('fields', [dict(accel=(0.0, 0.0, 40.0)),
                                    dict(rates=(2.0, 0.0, 0.0)),
                                    dict(roll=0.3)])
def test_a_real_step_passes_one_sample_late(fields):
    s = Stream()
    s.warm()
    held = s.feed(**fields)
    assert not held.accepted and held.rule == 'spike'
    confirmed = s.feed(**fields)
    assert confirmed.accepted
    for key, value in fields.items():
        if key == 'accel':
            assert confirmed.values.acceleration_m_per_s2 == pytest.approx(value, abs=1e-5)
        elif key == 'rates':
            assert confirmed.values.rate_of_turn_rad_per_s == pytest.approx(value, abs=1e-5)
    assert all(s.feed(**fields).accepted for _ in range(5))
    assert s.check.counters['confirmed_steps'] == 2


def test_two_different_spikes_in_a_row_are_both_rejected():
    s = Stream()
    s.warm()
    assert s.feed(accel=(0.0, 0.0, 40.0)).rule == 'spike'
    assert s.feed(accel=(0.0, 0.0, -30.0)).rule == 'spike'
    assert s.feed().accepted


def test_confirmation_needs_the_next_packet():
    s = Stream()
    s.warm()
    assert s.feed(accel=(0.0, 0.0, 40.0)).rule == 'spike'
    s.i += 10                                   # ten packets lost: not a confirmation
    assert s.feed(accel=(0.0, 0.0, 40.0)).rule == 'spike'
    assert s.feed(accel=(0.0, 0.0, 40.0)).accepted


def test_fast_rotation_at_a_low_rate_is_not_a_spike():
    # 1 Hz output, the body turns at 0.5 rad/s: 0.5 rad per sample, seen by the gyro.
    check = ImuPlausibility()
    verdicts = [check.check(packet(i, roll=-1.0 + 0.5 * i, rates=(0.5, 0.0, 0.0)), float(i))
                for i in range(5)]
    assert [v.accepted for v in verdicts] == [False, True, True, True, True]
    # A jump back by 3 rad within a second, the gyro saying 0.5 rad/s, is a spike.
    assert check.check(packet(5, roll=-2.0, rates=(0.5, 0.0, 0.0)), 5.0).rule == 'spike'


def test_reset_forgets_the_history():
    s = Stream()
    s.warm()
    s.check.reset()
    assert s.feed(accel=(0.0, 0.0, 40.0)).rule == 'start'
    assert s.feed(accel=(0.0, 0.0, 40.0)).accepted


def test_median_ignores_one_bad_sample_in_the_history():
    s = Stream(spike_acceleration_m_per_s2=15.0)
    s.warm()
    assert s.feed(accel=(0.0, 0.0, G + 14.0)).accepted      # within the limit: accepted
    assert s.feed(accel=(0.0, 0.0, G - 14.0)).accepted      # 28 from the last, 14 from the rest
    assert s.feed(accel=(0.0, 0.0, G + 20.0)).rule == 'spike'   # 20 from the median


def test_random_frame_corruption_never_yields_an_implausible_sample():
    """Corrupt 20 000 frames at random (seeded) and fix their checksums: none passes wrong."""
    rng = random.Random(7)
    check = ImuPlausibility()
    limits = check.limits
    accepted = rejected = 0
    for i in range(20000):
        roll = 0.3 * math.sin(i * 0.01)
        accel = (0.2 * math.sin(i * 0.03), 0.0, G)
        rates = (0.03 * math.cos(i * 0.01), 0.0, 0.0)
        payload = bytearray(mtdata2.encode_mtdata2(
            packet_counter=i & 0xFFFF, quaternion=rpy_to_quaternion(roll, 0.0, 0.0),
            acceleration_m_per_s2=accel, rate_of_turn_rad_per_s=rates, status_word=0x3,
            precision=rng.choice((mtdata2.FLOAT32, mtdata2.FP1220, mtdata2.FP1632,
                                  mtdata2.FLOAT64))))
        if rng.random() < 0.5:
            for _ in range(rng.randint(1, 3)):
                payload[rng.randrange(len(payload))] = rng.randrange(256)
        try:
            p = mtdata2.decode_mtdata2(bytes(payload))
        except framing.PayloadError:
            continue
        verdict = check.check(p, i * 0.0025)
        if not verdict.accepted:
            rejected += 1
            continue
        accepted += 1
        v = verdict.values
        for got, true, limit in ((v.acceleration_m_per_s2, accel,
                                  limits.spike_acceleration_m_per_s2),
                                 (v.rate_of_turn_rad_per_s, rates, limits.spike_rate_rad_per_s)):
            if got is not None:
                assert all(math.isfinite(x) for x in got)
                assert max(abs(a - b) for a, b in zip(got, true)) <= limit
        if v.orientation is not None:
            q = rpy_to_quaternion(roll, 0.0, 0.0)
            dot = min(1.0, abs(sum(a * b for a, b in zip(v.orientation, q))))
            # The driver's limit over its history (4 samples), the rate within its limit.
            limit = limits.spike_orientation_rad + 1.5 * (
                0.03 + 2.0 * limits.spike_rate_rad_per_s) * 4 * 0.0025
            assert 2.0 * math.acos(dot) <= limit + 0.01
    assert accepted > 9000 and rejected > 3000
    assert sum(check.counters[r] for r in RULES if r not in ('start', 'duplicate')) > 3000
    for rule in ('non_finite', 'acceleration_range', 'quaternion_norm', 'spike'):
        assert check.counters[rule] > 0, rule
