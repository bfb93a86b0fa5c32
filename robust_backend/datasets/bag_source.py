"""A `dataset_to_bag` bag read back as the Stream a robot delivers, plus ground truth and info.

`evaluate --bag` uses this, so scoring a bag and scoring the dataset it came from run the same
edges in the same order: messages are taken in bag order (log time, then file order, which is
the order `play_bag` publishes them), odometry from /odometry_edges, loop closures from
/loop_closures, and a loop closure is false when an identical message (same CDR bytes) is on
/ground_truth/false_loop_closures. Imports rosbags (only this module of the core does).
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

from ..core.edges import EdgeKind, Pose
from . import bag_layout as L
from .stream import Stream


class BagFormatError(ValueError):
    """The directory is not a bag, or its messages do not decode as edges."""


@dataclass
class BagSource:
    stream: Stream
    ground_truth: Optional[Dict[int, Pose]]
    info: Dict[str, Any]
    counts: Dict[str, int] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return str(self.info.get("dataset", "bag"))

    @property
    def dim(self) -> int:
        return int(self.info["dim"])

    @property
    def ground_truth_in_graph_frame(self) -> bool:
        return bool(self.info.get("ground_truth_in_graph_frame", True))


def _guess_dim(odometry: List[Any]) -> int:
    """3 if any odometry leaves the plane (z, roll or pitch), else 2 (bags without /dataset_info)."""
    for msg in odometry:
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        if p.z != 0.0 or o.x != 0.0 or o.y != 0.0:
            return 3
    return 2


def read_bag(path: Union[str, Path], dim: Optional[int] = None) -> BagSource:
    """Read ``path`` (a rosbag2 directory); ``dim`` overrides the one recorded in /dataset_info."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    from msg_adapters import AdapterError
    from msg_adapters.edges import odometry_to_edge, path_stamps, path_to_poses
    from msg_adapters.types import default_rosbags_types

    store = default_rosbags_types().typestore
    wanted = {L.ODOMETRY_TOPIC, L.LOOP_CLOSURE_TOPIC, L.FALSE_LOOP_CLOSURE_TOPIC, L.GROUND_TRUTH_PATH_TOPIC,
              L.DATASET_INFO_TOPIC}
    edge_msgs: List[tuple] = []  # (kind, message, raw bytes) in bag order
    false_raw: Counter = Counter()
    path_msg, info, counts = None, {}, Counter()
    try:
        with Reader(path) as reader:
            metadata = getattr(reader.storage, "metadata", None)  # rosbags has no public accessor
            custom = (getattr(metadata, "custom", None) or {}).get(L.CUSTOM_DATA_KEY)
            if custom:
                info = json.loads(custom)
            conns = [c for c in reader.connections if c.topic in wanted]
            if not any(c.topic == L.ODOMETRY_TOPIC for c in conns):
                raise BagFormatError(f"{path}: no {L.ODOMETRY_TOPIC} topic")
            for conn, _, raw in reader.messages(connections=conns):
                raw = bytes(raw)
                counts[conn.topic] += 1
                msg = store.deserialize_cdr(raw, conn.msgtype)
                if conn.topic == L.ODOMETRY_TOPIC:
                    edge_msgs.append((EdgeKind.ODOMETRY, msg, raw))
                elif conn.topic == L.LOOP_CLOSURE_TOPIC:
                    edge_msgs.append((EdgeKind.LOOP_CLOSURE, msg, raw))
                elif conn.topic == L.FALSE_LOOP_CLOSURE_TOPIC:
                    false_raw[raw] += 1
                elif conn.topic == L.GROUND_TRUTH_PATH_TOPIC:
                    path_msg = msg
                else:  # /dataset_info wins over custom_data: it is what a live listener sees
                    info = json.loads(msg.data)
    except ReaderError as err:
        raise BagFormatError(f"{path}: {err}") from None

    if dim is not None:
        info["dim"] = dim
    elif "dim" not in info:
        info["dim"] = _guess_dim([m for k, m, _ in edge_msgs if k is EdgeKind.ODOMETRY])
    dim = int(info["dim"])
    edges, false = [], []
    for n, (kind, msg, raw) in enumerate(edge_msgs):
        try:
            edges.append(odometry_to_edge(msg, dim, kind))
        except AdapterError as err:
            raise BagFormatError(f"{path}: edge message {n} ({kind.value}): {err}") from None
        is_false = kind is EdgeKind.LOOP_CLOSURE and false_raw[raw] > 0
        if is_false:
            false_raw[raw] -= 1
        false.append(is_false)
    if sum(false_raw.values()):
        raise BagFormatError(f"{path}: {sum(false_raw.values())} false loop closures are not on {L.LOOP_CLOSURE_TOPIC}")

    ground_truth = path_to_poses(path_msg, dim) if path_msg is not None else None
    stamps: Dict[int, float] = dict(path_stamps(path_msg)) if path_msg is not None else {}
    for e in edges:  # the newer keyframe's time is the edge's; an older one's, its first edge's
        stamps[e.newer] = e.stamp
        stamps.setdefault(e.older, e.stamp)
    info.setdefault("dataset", Path(path).name)
    info.setdefault("ground_truth_in_graph_frame", True)
    return BagSource(Stream(edges, false, stamps), ground_truth, info, dict(counts))
