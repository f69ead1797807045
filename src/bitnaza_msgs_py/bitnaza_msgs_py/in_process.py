"""
The force loop's topics inside one process, delivered by a direct call instead of DDS.

Bringup runs the driver, the planner and the six controllers in one process on one executor
thread. Over DDS every message of the loop is serialised, taken off Fast DDS, deserialised
into a new object and queued on that thread: at 250 Hz about 19 messages per cycle, half of
the process's CPU and the cause of the late cycles (docs/latency.md). rclpy has no
intra-process transport (rclcpp has one), so this is one, for the few topics that need it:

* a node publishes a loop topic through a :class:`LinkedPublisher`
  (:func:`create_linked_publisher`): an ordinary rclpy publisher, so every other process still
  receives the topic over DDS, that also hands each message to the in-process subscribers
  connected to it, synchronously, in the publisher's own call;
* :func:`link_in_process` (called once, after the nodes are built and before they are added
  to an executor) connects, for each given topic whose publishers in the process are all
  linked, every subscription of the process to it: the subscription's own callback is
  connected and the DDS subscription destroyed, so the node receives each message once,
  through the same callback, with the same checks.

What changes for a linked subscriber: it hears only the process's own publishers of that
topic (a publisher in another process is not heard; for a command topic that is the safe
side), and the message arrives before the publisher's call returns, in the order the nodes
were given (the planner before the controllers: a controller steps with the desired force
computed from the same sample). What does not change: every callback runs on the executor's
one thread, as before; an exception in a linked callback leaves the publisher's call and the
executor's spin the way it would have left the spin, and the process ends in stopped legs as
every process does. A message is shared by reference: linked callbacks must not change the
messages they receive (none of the suite's do; a publisher may reuse its message once
``publish`` returns, as the controllers do).
"""
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, List, Sequence

from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy
from rclpy.subscription import Subscription
from sensor_msgs.msg import JointState

from bitnaza_msgs_py.joint_state_cdr import CdrError, JointSample, JointStateCallback


class LinkedPublisher(Publisher):
    """
    A publisher that also calls its in-process subscribers' callbacks with each message.

    It serialises and writes a message to DDS only while a DDS subscription is matched (in
    another process, or one not linked here): a volatile topic's message with no reader is
    dropped by DDS anyway, and the write costs 5 to 25 us of the loop's thread per message.
    A publisher whose durability keeps messages for late joiners (transient local) always
    writes. ``dds_skipped`` counts the messages not written.

    A :class:`~bitnaza_msgs_py.joint_state_cdr.JointSample` (the loop's JointState topics)
    goes to DDS in its wire form, encoded here without a message object, and to the
    in-process callbacks as it is.
    """

    def __init__(self, *args, **kwargs) -> None:
        """Create the publisher (``Node.create_publisher(..., publisher_class=...)``)."""
        super().__init__(*args, **kwargs)
        self._local: List[Callable[[object], None]] = []
        self._keeps_for_late_joiners = \
            self.qos_profile.durability != DurabilityPolicy.VOLATILE
        self.dds_skipped = 0

    @property
    def local_subscriber_count(self) -> int:
        """Return how many in-process callbacks receive this publisher's messages."""
        return len(self._local)

    def connect(self, callback: Callable[[object], None]) -> None:
        """Call ``callback(msg)`` with every message published from now on."""
        self._local.append(callback)

    def publish(self, msg) -> None:
        """Publish ``msg`` over DDS (if read there), then hand it to every in-process one."""
        if self._keeps_for_late_joiners or self.get_subscription_count():
            super().publish(msg.to_cdr() if isinstance(msg, JointSample) else msg)
        else:
            self.dds_skipped += 1
        for deliver in self._local:
            deliver(msg)


def create_linked_publisher(node: Node, msg_type, topic: str, qos) -> LinkedPublisher:
    """Create a :class:`LinkedPublisher` on ``node`` (arguments as ``create_publisher``)."""
    return node.create_publisher(msg_type, topic, qos, publisher_class=LinkedPublisher)


def create_joint_state_subscription(node: Node, topic: str,
                                    callback: Callable[[object], None], qos,
                                    on_error: Callable[[CdrError], None]) -> Subscription:
    """
    Subscribe to a JointState topic in its wire form (``raw=True``), decoded here.

    ``callback`` receives a :class:`~bitnaza_msgs_py.joint_state_cdr.JointSample` decoded
    from DDS, or the message or sample a linked publisher of the process hands over
    (:func:`link_in_process` links such a subscription); bytes that are not a JointState go
    to ``on_error`` and never raise into the executor. Half of what a message costs the
    receiving process is rclpy building the message object (docs/latency.md).
    """
    return node.create_subscription(JointState, topic, JointStateCallback(callback, on_error),
                                    qos, raw=True)


@dataclass
class InProcessLinks:
    """
    What :func:`link_in_process` did.

    :ivar linked: topic -> the subscribers (``namespace/name`` of their nodes) now called
        in-process, in delivery order
    :ivar kept: topic -> why it stays on DDS in this process
    """

    linked: Dict[str, List[str]] = field(default_factory=dict)
    kept: Dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        """Return one line: the topics linked and the ones kept on DDS, with the reason."""
        parts = [f'{topic} -> {len(subs)} in-process' for topic, subs in self.linked.items()]
        parts += [f'{topic} kept on DDS ({why})' for topic, why in self.kept.items()]
        return '; '.join(parts) if parts else 'no topic linked'


def link_in_process(nodes: Sequence[Node], topics: Iterable[str]) -> InProcessLinks:
    """
    Deliver ``topics`` between ``nodes`` by direct call; return what was linked and why not.

    Call it once, after the nodes are built and before any of them is added to an executor
    (a subscription is destroyed here). A topic is linked when the nodes publish it, every
    one of their publishers of it is a :class:`LinkedPublisher`, at least one of the nodes
    subscribes to it and every such subscription takes a plain message (not raw bytes, not
    with message info; Fast DDS already refuses two types on one topic in one process) or
    is one of :func:`create_joint_state_subscription`, which take either;
    otherwise it stays on DDS and the reason is reported. The order of ``nodes`` (then of
    each node's subscriptions) is the delivery order.

    :param nodes: the nodes of one process
    :param topics: fully qualified topic names (``/legs/force``, ``/leg_1/cylinder_command``)
    """
    links = InProcessLinks()
    for topic in topics:
        publishers = [(node, pub) for node in nodes for pub in node.publishers
                      if pub.topic_name == topic]
        subscriptions = [(node, sub) for node in nodes for sub in node.subscriptions
                         if sub.topic_name == topic]
        plain = [_name(node) for node, pub in publishers if not isinstance(pub, LinkedPublisher)]
        if not publishers:
            links.kept[topic] = 'no publisher in this process'
        elif plain:
            links.kept[topic] = f'published without an in-process link by {", ".join(plain)}'
        elif not subscriptions:
            links.kept[topic] = 'no subscriber in this process'
        elif any(not _takes_objects(sub) for _, sub in subscriptions):
            # rclpy keeps the callback's kind private; a raw or message-info callback
            # expects what only DDS gives it.
            links.kept[topic] = 'a subscriber takes raw bytes or message info'
        if topic in links.kept:
            continue
        for node, sub in subscriptions:
            for _, pub in publishers:
                pub.connect(sub.callback)
            node.destroy_subscription(sub)
        links.linked[topic] = [_name(node) for node, _ in subscriptions]
    return links


def _takes_objects(sub: Subscription) -> bool:
    """Return whether a subscription's callback takes a message object (not raw, no info)."""
    if sub._callback_type is not Subscription.CallbackType.MessageOnly:
        return False
    return not sub.raw or isinstance(sub.callback, JointStateCallback)


def _name(node: Node) -> str:
    return node.get_fully_qualified_name()
