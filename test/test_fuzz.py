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


def test_hypothesis_parameter_sets_through_the_services_keep_every_command_bounded(ros_domain):
    """
    Property: whatever set a node accepts, the graph publishes only finite, bounded values.

    hypothesis draws sets from each parameter's descriptor (in range, at and beyond the
    bounds, tiny, huge, non-finite, wrongly typed) and sets them through the real
    ``set_parameters`` service of the posture planner, a funnel controller and the mock
    robot, on the running graph; after each answer the node must still answer and every
    command and desired force published so far must be finite and within the limits.
    """
    import fuzz_params
    import rclpy
    from hypothesis import given, HealthCheck, settings
    from hypothesis import strategies as st
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from bitnaza_msgs_py.param_fuzz import parameter_sets, ParameterClient
    from bitnaza_posture.system.bringup import BringupSession

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain)
    session = BringupSession(context, [Parameter('course', value='rough'),
                                       Parameter('progress_period_s', value=0.0)])
    try:
        watch = fuzz_params.CommandWatch(session.bringup)
        assert session.spin_for(20.0, until=lambda: session.bringup.enabled)
        targets = [session.node('posture_planner'),
                   session.node('funnel_controller', '/leg_1'),
                   session.node('mock_hardware')]
        clients = [ParameterClient(session.executor, node) for node in targets]
        accepted = [0]

        @settings(max_examples=25, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(data=st.data())
        def property_holds(data):
            k = data.draw(st.integers(0, len(targets) - 1))
            pairs = data.draw(parameter_sets(targets[k]))
            answer = clients[k].set(pairs, settle_s=0.03)
            assert answer is not None, f'no answer to {pairs}'
            accepted[0] += sum(answer)
            assert clients[k].exceptions == [], clients[k].exceptions[:1]
            failure = watch.check()
            assert failure is None, f'{failure} after {pairs}'
            assert clients[k].alive(pairs[0][0])

        property_holds()
        assert watch.commands > 100
        assert accepted[0] > 0
        for client in clients:
            client.close()
    finally:
        session.close()
        rclpy.try_shutdown(context=context)
