"""The seeded slice of the CAN fuzz (scripts/fuzz_can.py) that CI runs: 2000 malformed frames."""
import os
import sys

from can_fixtures import no_leaked_buses  # noqa: F401 - fixture

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', '..', '..',
                                'scripts'))


def test_malformed_frames_never_raise_nor_publish_out_of_range(no_leaked_buses):  # noqa: F811
    import fuzz_can
    result = fuzz_can.run(cases=2000, seed=1)
    assert result['cases'] == 2000
    assert result['exceptions'] == 0, result['first_exceptions']
    assert result['out_of_range'] == 0, result['first_out_of_range']
    assert all(n > 100 for n in result['kinds'].values()), result['kinds']
    # The drops were counted and the legs really moved between the cases.
    assert result['extended_frames'] > 50 and result['remote_frames'] > 50
    assert result['error_frames'] > 50
    assert result['enables'] > 30 and result['cycles_enabled'] > 200, result
    # The RPDOs written ahead between the ticks went through the same cases.
    assert result['rpdos_ahead'] > 200, result
