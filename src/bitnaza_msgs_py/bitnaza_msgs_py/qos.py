"""QoS profiles of the contract, chosen once here (rclpy)."""
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

from bitnaza_msgs_py import contract

SENSOR_QOS = qos_profile_sensor_data
RELIABLE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = RELIABLE_QOS

_BY_KIND = {
    contract.QOS_SENSOR: SENSOR_QOS,
    contract.QOS_RELIABLE: RELIABLE_QOS,
    contract.QOS_LATCHED: LATCHED_QOS,
    contract.QOS_DIAGNOSTICS: DIAGNOSTICS_QOS,
}


def qos_for(topic: contract.Topic) -> QoSProfile:
    """Return the QoS profile of a contract topic."""
    return _BY_KIND[topic.qos]
