"""What a `dataset_to_bag` bag holds: topic names, types and the QoS each topic is offered with.

Shared by the writer (`dataset_to_bag`), the reader (`datasets.bag_source`) and `play_bag`, so
the three agree. Importing it costs nothing; :func:`qos` imports rosbags' plain QoS tuples.
"""
from __future__ import annotations

from typing import Any

ODOMETRY_TOPIC = "/odometry_edges"
LOOP_CLOSURE_TOPIC = "/loop_closures"
GROUND_TRUTH_PATH_TOPIC = "/ground_truth/path"
FALSE_LOOP_CLOSURE_TOPIC = "/ground_truth/false_loop_closures"
DATASET_INFO_TOPIC = "/dataset_info"

ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
PATH_TYPE = "nav_msgs/msg/Path"
STRING_TYPE = "std_msgs/msg/String"

#: the same JSON as /dataset_info, in metadata.yaml's custom_data (readable without the MCAP)
CUSTOM_DATA_KEY = "robust_backend.dataset_info"
INFO_FORMAT = "robust_backend/dataset_info/1"

#: keep-last depth of the edge topics ("deep": a reliable writer never overwrites an unacked
#: sample while play_bag waits for acknowledgements every half depth)
EDGE_DEPTH = 1000
#: RMW_DURATION_INFINITE as (sec, nsec), how Jazzy's rosbag2 writes "no deadline/lifespan/lease"
INFINITE_DURATION = (9223372036, 854775807)


def qos(depth: int, transient_local: bool) -> Any:
    """rosbags Qos: reliable, keep-last ``depth``, volatile or transient local; deadline,
    lifespan and lease infinite, written as rmw's RMW_DURATION_INFINITE like a Jazzy recording."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    infinite = QosTime(*INFINITE_DURATION)
    return Qos(
        history=QosHistory.KEEP_LAST, depth=int(depth), reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=infinite, lifespan=infinite, liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=infinite, avoid_ros_namespace_conventions=False)
