"""A seeded slice of scripts/fuzz_xbus.py: mutated Xbus frames through the driver node."""
import importlib.util
import os

import pytest

from bitnaza_drivers.imu import mti300_plausibility
from bitnaza_drivers.imu import xbus_framing as framing

pytestmark = pytest.mark.ros

SCRIPT = os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..', '..', 'scripts',
                                      'fuzz_xbus.py'))


@pytest.fixture(scope='module')
def fuzz():
    spec = importlib.util.spec_from_file_location('fuzz_xbus', SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_seeded_slice_publishes_nothing_out_of_range(fuzz, ros_context):
    report = fuzz.run(5000, seed=11, context=ros_context)
    assert report['cases'] == 5000
    assert report['exceptions'] == 0, report['examples']
    assert report['out_of_range'] == 0, report['examples']
    assert report['spikes'] == 0, report['examples']
    assert report['bad_stamps'] == 0, report['examples']
    # The run did what it claims: much was published, much was refused, every rule fired.
    assert report['published'] > 2500
    assert report['received'] >= 0.9 * report['published']       # the DDS probe saw them
    assert report['checksum_failures'] > 500 and report['decode_errors'] > 50
    assert report['handshakes_completed'] >= 5       # rate_hz changed live every 1000 cases
    rejected = report['rejected']
    for rule in ('non_finite', 'acceleration_range', 'rate_range', 'quaternion_norm',
                 'rotation_matrix', 'duplicate', 'spike'):
        assert rejected[rule] > 0, (rule, rejected)


def test_the_fuzz_finds_implausible_values_without_the_checks(fuzz, ros_context,
                                                              monkeypatch):
    """With the plausibility checks bypassed, the same run must report bad values."""
    def accept_everything(self, packet, time_s):
        try:
            q = packet.orientation_enu()
        except framing.PayloadError:
            q = None
        values = mti300_plausibility.ImuValues(
            q if packet.orientation_valid else None, packet.rate_of_turn_rad_per_s,
            packet.acceleration_m_per_s2, packet.packet_counter, time_s)
        return mti300_plausibility.Verdict(True, values=values)
    monkeypatch.setattr(mti300_plausibility.ImuPlausibility, 'check', accept_everything)
    report = fuzz.run(3000, seed=11, context=ros_context, probe=False)
    assert report['exceptions'] == 0
    assert report['out_of_range'] > 10
    assert report['spikes'] > 10
