"""DBC decoding of the force frames and sensor validity (status bits, counter, silence)."""
import math
import os

import pytest
from hypothesis import given, settings, strategies as st

from bitnaza_drivers.legs import cia402
from bitnaza_drivers.legs.force_sensor import default_dbc_path, ForceSensorBank, ForceSensorError


@pytest.fixture
def bank():
    return ForceSensorBank(default_dbc_path(), timeout_s=0.05)


def test_golden_force_frame(bank):
    assert bank.frame_id(3) == 0x193
    data = bytes.fromhex('761601000005')     # 712.86 N, status 0, counter 5
    assert bank.encode(3, 712.86, 5) == data
    assert bank.handle(0x193, data, 1.0) == 3
    r = bank.reading(3, 1.01)
    assert r.valid and r.force_n == pytest.approx(712.86) and r.reason == ''
    neg = bank.encode(1, -12.5, 1)
    assert neg == bytes.fromhex('1efbffff0001')
    bank.handle(0x191, neg, 1.0)
    assert bank.reading(1, 1.0).force_n == pytest.approx(-12.5)


@pytest.mark.parametrize('status_byte, reason', [
    (0x01, 'status_over_range'), (0x02, 'status_under_range'), (0x04, 'status_adc_fault')])
def test_status_bits_invalidate(bank, status_byte, reason):
    data = bytes.fromhex('76160100') + bytes((status_byte, 0x01))
    bank.handle(0x192, data, 0.0)
    r = bank.reading(2, 0.0)
    assert not r.valid and math.isnan(r.force_n) and r.reason == reason


def test_frozen_counter_invalidates(bank):
    bank.handle(0x194, bank.encode(4, 10.0, 7), 0.0)
    assert bank.reading(4, 0.0).valid
    bank.handle(0x194, bank.encode(4, 10.0, 7), 0.004)
    r = bank.reading(4, 0.004)
    assert not r.valid and r.reason == 'counter frozen'
    bank.handle(0x194, bank.encode(4, 10.0, 8), 0.008)
    assert bank.reading(4, 0.008).valid
    bank.handle(0x194, bank.encode(4, 10.0, 15), 0.012)
    bank.handle(0x194, bank.encode(4, 10.0, 0), 0.016)     # wraps
    assert bank.reading(4, 0.016).valid


def test_silence_invalidates(bank):
    assert bank.reading(5, 0.0).reason == 'no sample yet'
    bank.handle(0x195, bank.encode(5, 1.0, 1), 0.0)
    assert bank.reading(5, 0.05).valid
    r = bank.reading(5, 0.051)
    assert not r.valid and r.reason == 'silent'


def test_sensor_emcy_invalidates_until_reset(bank):
    bank.handle(0x196, bank.encode(6, 1.0, 1), 0.0)
    assert bank.handle(*cia402.emcy(0x16, 0x5000), 0.001) == 6
    assert not bank.reading(6, 0.002).valid
    bank.handle(0x196, bank.encode(6, 1.0, 2), 0.003)
    assert not bank.reading(6, 0.003).valid
    bank.handle(*cia402.emcy(0x16, 0x0000), 0.004)
    bank.handle(0x196, bank.encode(6, 1.0, 3), 0.005)
    assert bank.reading(6, 0.005).valid


def test_wrong_length_is_invalid_not_raised(bank):
    assert bank.handle(0x191, b'\x01\x02', 0.0) == 1
    r = bank.reading(1, 0.0)
    assert not r.valid and 'decode error' in r.reason


def test_other_frames_ignored(bank):
    assert bank.handle(0x181, bytes(8), 0.0) is None


def test_bad_dbc(tmp_path):
    with pytest.raises(ForceSensorError):
        ForceSensorBank(str(tmp_path / 'missing.dbc'))
    path = tmp_path / 'two.dbc'
    text = open(default_dbc_path()).read().replace('leg_6_force', 'other')
    path.write_text(text)
    with pytest.raises(ForceSensorError, match='leg_6_force'):
        ForceSensorBank(str(path))
    assert os.path.isfile(default_dbc_path())


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([0x191, 0x192, 0x196, 0x091, 0x181]), st.binary(max_size=8))
def test_random_frames_never_raise(arbitration_id, data):
    bank = ForceSensorBank(default_dbc_path())
    bank.handle(arbitration_id, data, 0.0)
    for leg in range(1, 7):
        r = bank.reading(leg, 0.0)
        assert r.valid or math.isnan(r.force_n)


def test_force_outside_rated_range_is_invalid():
    bank = ForceSensorBank(default_dbc_path())
    bank.handle(0x192, bank.encode(2, 20000.0, 1), 0.0)
    r = bank.reading(2, 0.0)
    assert not r.valid and math.isnan(r.force_n) and r.reason == 'out of rated range (20000 N)'
    bank.handle(0x192, bank.encode(2, -10000.5, 2), 0.001)
    assert not bank.reading(2, 0.001).valid
    bank.handle(0x192, bank.encode(2, 9999.0, 3), 0.002)
    assert bank.reading(2, 0.002).valid and bank.reading(2, 0.002).force_n == 9999.0
    narrowed = ForceSensorBank(default_dbc_path(), range_n=(0.0, 5000.0))
    narrowed.handle(0x192, narrowed.encode(2, -1.0, 1), 0.0)
    assert 'out of rated range' in narrowed.reading(2, 0.0).reason
