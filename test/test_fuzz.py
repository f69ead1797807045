"""
The seeded slice of ``make fuzz`` that CI runs: random parameter sets through every node.

(The Xbus and CAN slices are tests of their own in bitnaza_drivers.) Every node of the
running graph on the mock robot, with funnel controllers, with the impedance baseline and
on the wire face with the real drivers, takes random tiny, huge, out-of-range, non-finite
and wrongly typed values over its parameter services; no node may raise, stop answering or
publish a non-finite command, a rod velocity above the cylinders' top speed or a desired
force outside the load cells' range.
"""
import os
import sys

import pytest

pytestmark = pytest.mark.ros

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                'scripts'))


def test_random_parameter_sets_never_crash_a_node_or_publish_out_of_range(ros_domain):
    import fuzz_params
    totals = fuzz_params.run(cases=8, seed=7)
    assert len(totals['nodes']) == 3 * 3 + 2, sorted(totals['nodes'])
    assert totals['cases'] == 8 * len(totals['nodes'])
    assert totals['exceptions'] == 0, totals
    assert totals['out_of_range'] == 0, totals
    assert totals['unanswered'] == 0, totals
    assert totals['accepted'] > 10, totals           # not a run where everything was refused
    assert all(row['commands'] > 0 for row in totals['nodes'].values()), totals
