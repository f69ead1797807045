"""In-process links (bitnaza_msgs_py.in_process) with real rclpy nodes and Fast DDS."""
import pytest
import rclpy
from std_msgs.msg import Float64

from bitnaza_msgs_py.in_process import create_linked_publisher, link_in_process
from bitnaza_msgs_py.node_tools import make_executor
from bitnaza_msgs_py.testing import wait_for, wait_for_matched

pytestmark = pytest.mark.ros

QOS = 10


def _nodes(context, *names):
    return [rclpy.create_node(name, context=context) for name in names]


def _destroy(*nodes):
    for node in nodes:
        node.destroy_node()


def test_a_linked_topic_is_delivered_in_the_publish_call_once_in_node_order(ros_context):
    source, first = _nodes(ros_context, 'source', 'first')
    second = rclpy.create_node('second', namespace='/loop', context=ros_context)
    try:
        pub = create_linked_publisher(source, Float64, '/loop/value', QOS)
        got = []
        first.create_subscription(Float64, '/loop/value',
                                  lambda m: got.append(('first', m.data)), QOS)
        second.create_subscription(Float64, 'value',      # relative: /loop/value as well
                                   lambda m: got.append(('second', m.data)), QOS)
        links = link_in_process([source, second, first], ['/loop/value'])
        assert links.linked == {'/loop/value': ['/loop/second', '/first']} and not links.kept
        assert pub.local_subscriber_count == 2
        # The DDS subscriptions are gone: nothing is left for an executor to deliver twice.
        assert not [s for n in (first, second) for s in n.subscriptions
                    if s.topic_name == '/loop/value']
        pub.publish(Float64(data=1.5))
        assert got == [('second', 1.5), ('first', 1.5)]        # before publish returned
        executor = make_executor('single', context=ros_context)
        for node in (source, first, second):
            executor.add_node(node)
        wait_for(executor, lambda: False, 0.3)
        assert got == [('second', 1.5), ('first', 1.5)]        # and never again over DDS
        executor.shutdown()
    finally:
        _destroy(source, first, second)


def test_a_topic_stays_on_dds_with_the_reason(ros_context):
    linked_src, plain_src, sink = _nodes(ros_context, 'linked_src', 'plain_src', 'sink')
    try:
        create_linked_publisher(linked_src, Float64, '/mixed', QOS)
        plain_src.create_publisher(Float64, '/mixed', QOS)
        create_linked_publisher(linked_src, Float64, '/lonely', QOS)
        create_linked_publisher(linked_src, Float64, '/raw', QOS)
        create_linked_publisher(linked_src, Float64, '/with_info', QOS)
        for topic in ('/mixed', '/nobody', '/with_info'):
            sink.create_subscription(Float64, topic, lambda m: None, QOS)
        sink.create_subscription(Float64, '/raw', lambda m: None, QOS, raw=True)
        sink.create_subscription(Float64, '/with_info', lambda m, info: None, QOS)
        links = link_in_process([linked_src, plain_src, sink],
                                ['/mixed', '/lonely', '/nobody', '/raw', '/with_info'])
        assert not links.linked
        assert links.kept == {
            '/mixed': 'published without an in-process link by /plain_src',
            '/lonely': 'no subscriber in this process',
            '/nobody': 'no publisher in this process',
            '/raw': 'a subscriber takes raw bytes or message info',
            '/with_info': 'a subscriber takes raw bytes or message info'}
        # Kept topics keep every DDS subscription.
        assert sorted(s.topic_name for s in sink.subscriptions) == \
            ['/mixed', '/nobody', '/raw', '/with_info', '/with_info']
        assert '/mixed kept on DDS (published without an in-process link by /plain_src)' \
            in links.summary()
    finally:
        _destroy(linked_src, plain_src, sink)


def test_a_linked_callback_that_raises_leaves_the_publish_call(ros_context):
    # Over DDS the exception would leave the executor's spin; in-process it leaves the
    # publisher's call, which runs inside a callback of the same spin: the same end.
    source, sink = _nodes(ros_context, 'source', 'sink')
    try:
        pub = create_linked_publisher(source, Float64, '/loop/value', QOS)

        def broken(_msg):
            raise RuntimeError('controller bug')
        sink.create_subscription(Float64, '/loop/value', broken, QOS)
        link_in_process([source, sink], ['/loop/value'])
        with pytest.raises(RuntimeError, match='controller bug'):
            pub.publish(Float64(data=0.0))
    finally:
        _destroy(source, sink)


def test_dds_gets_the_topic_once_a_reader_matches_and_no_write_before(ros_context):
    from rclpy.qos import DurabilityPolicy, QoSProfile
    source, outside = _nodes(ros_context, 'source', 'outside')
    try:
        pub = create_linked_publisher(source, Float64, '/loop/value', QOS)
        latched = create_linked_publisher(
            source, Float64, '/loop/latched',
            QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        local = []
        source.create_subscription(Float64, '/loop/value', lambda m: local.append(m.data), QOS)
        link_in_process([source], ['/loop/value'])
        for value in (1.0, 2.0):
            pub.publish(Float64(data=value))
            latched.publish(Float64(data=value))
        # The in-process subscriber has every message; DDS had no reader: nothing written.
        assert local == [1.0, 2.0] and pub.dds_skipped == 2
        assert latched.dds_skipped == 0           # kept for late joiners: always written
        # "outside" stands for another process: it is not given to link_in_process.
        remote = []
        sub = outside.create_subscription(Float64, '/loop/value',
                                          lambda m: remote.append(m.data), QOS)
        late = []
        outside.create_subscription(
            Float64, '/loop/latched', lambda m: late.append(m.data),
            QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        executor = make_executor('single', context=ros_context)
        executor.add_node(source)
        executor.add_node(outside)
        assert wait_for_matched(executor, [pub, sub])
        pub.publish(Float64(data=3.0))
        assert wait_for(executor, lambda: remote == [3.0] and late == [2.0], 5.0), \
            (remote, late)
        assert pub.dds_skipped == 2 and local == [1.0, 2.0, 3.0]
        executor.shutdown()
    finally:
        _destroy(source, outside)


def test_joint_states_in_their_wire_form_are_linked_and_reach_dds_as_messages(ros_context):
    from sensor_msgs.msg import JointState

    from bitnaza_msgs_py.in_process import create_joint_state_subscription
    from bitnaza_msgs_py.joint_state_cdr import JointSample
    from bitnaza_msgs_py.messages import leg_forces_sample, parse_leg_forces
    source, sink, outside = _nodes(ros_context, 'source', 'sink', 'outside')
    try:
        pub = create_linked_publisher(source, JointState, '/legs/force', QOS)
        local, errors = [], []
        create_joint_state_subscription(sink, '/legs/force', local.append, QOS, errors.append)
        # In its wire form (raw) but linked: the link hands the sample over as it is.
        links = link_in_process([source, sink], ['/legs/force'])
        assert links.linked == {'/legs/force': ['/sink']}, links.summary()
        sample = leg_forces_sample(2.5, [701.0, 702.0, 703.0, 704.0, 705.0, 706.0])
        pub.publish(sample)
        assert local == [sample] and local[0] is sample
        # Another process gets a JointState over DDS: the sample went out in its wire form.
        remote = []
        sub = outside.create_subscription(JointState, '/legs/force', remote.append, QOS)
        raw_remote = []
        raw_sub = create_joint_state_subscription(outside, '/legs/force', raw_remote.append,
                                                  QOS, errors.append)
        executor = make_executor('single', context=ros_context)
        for node in (source, sink, outside):
            executor.add_node(node)
        assert wait_for_matched(executor, [pub, sub, raw_sub])
        pub.publish(sample)
        assert wait_for(executor, lambda: remote and raw_remote, 5.0)
        assert isinstance(remote[0], JointState)
        assert parse_leg_forces(remote[0]) == (701.0, 702.0, 703.0, 704.0, 705.0, 706.0)
        assert remote[0].header.stamp.sec == 2 and remote[0].header.stamp.nanosec == 5 * 10 ** 8
        assert isinstance(raw_remote[0], JointSample)
        assert parse_leg_forces(raw_remote[0]) == parse_leg_forces(remote[0])
        # Bytes that are not a JointState reach the error handler, not the callback.
        garbage = outside.create_publisher(JointState, '/legs/force', QOS)
        assert wait_for_matched(executor, [garbage])
        garbage.publish(b'\x00\x01\x00\x00\xff\xff')
        assert wait_for(executor, lambda: errors, 5.0)
        assert 'too short' in str(errors[0]) and len(raw_remote) == 1
        assert len(local) == 2                    # the linked one heard only the source
        executor.shutdown()
    finally:
        _destroy(source, sink, outside)
