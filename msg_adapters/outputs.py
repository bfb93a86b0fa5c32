"""Back-end state -> output messages (path, decisions, markers, diagnostics).

Attribute access only and every message built through a :class:`~msg_adapters.types.MessageTypes`,
so the node (rclpy classes) and the tests / bag tools (rosbags' Jazzy dataclasses) share one
encoding. Nothing here imports rclpy.

How a subscriber maps ``path`` poses to keyframes: ``path.poses[n]`` is the n-th keyframe in
creation order (the order odometry created them; for the datasets, keyframe ``n``), stamped
with that keyframe's time. Every pose's ``header.frame_id`` is the map frame, as for any
nav_msgs/Path; only keyframes already folded into iSAM2 appear.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .edges import edge_to_odometry, pose_to_msg, stamp_to_msg
from .types import MessageTypes

# visualization_msgs/Marker and diagnostic_msgs/DiagnosticStatus constants (the .msg files').
LINE_LIST = 5
ADD = 0
DIAG_OK = 0
DIAG_WARN = 1

ACCEPTED_RGB = (0.1, 0.8, 0.1)
REJECTED_RGB = (0.9, 0.1, 0.1)
MIN_ALPHA = 0.15  # so that a weight-0 line is still visible
MARKER_NS = "loop_closures"
MARKER_ID_ACCEPTED = 0
MARKER_ID_REJECTED = 1
DIAGNOSTIC_NAME = "robust_backend: graph"


# ------------------------------------------------------------------ basics
def header_msg(types: MessageTypes, seconds: float, frame_id: str) -> Any:
    return types.new("std_msgs/msg/Header", stamp=stamp_to_msg(max(0.0, float(seconds)), types), frame_id=frame_id)


def point_msg(types: MessageTypes, xyz: Sequence[float]) -> Any:
    return types.new("geometry_msgs/msg/Point", x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def color_msg(types: MessageTypes, rgb: Sequence[float], alpha: float) -> Any:
    return types.new("std_msgs/msg/ColorRGBA", r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(alpha))


def position(pose: Any) -> Tuple[float, float, float]:
    """(x, y, z) of a gtsam Pose2 (z = 0) or Pose3."""
    if hasattr(pose, "theta"):
        return float(pose.x()), float(pose.y()), 0.0
    t = np.asarray(pose.translation(), dtype=float)
    return float(t[0]), float(t[1]), float(t[2])


# ------------------------------------------------------------------- path
def path_message(types: MessageTypes, order: Sequence[int], poses: Mapping[int, Any],
                 stamps: Mapping[int, float], frame_id: str) -> Any:
    """nav_msgs/Path: one pose per keyframe of ``order`` that has an estimate, in that order.

    The path's own stamp is the newest keyframe's time (0 for an empty path).
    """
    stamped = []
    newest = 0.0
    for keyframe in order:
        pose = poses.get(keyframe)
        if pose is None:
            continue
        t = float(stamps.get(keyframe, 0.0))
        newest = max(newest, t)
        stamped.append(types.new("geometry_msgs/msg/PoseStamped", header=header_msg(types, t, frame_id),
                                 pose=pose_to_msg(pose, types)))
    return types.new("nav_msgs/msg/Path", header=header_msg(types, newest, frame_id), poses=stamped)


def path_xy(msg: Any) -> np.ndarray:
    """(N, 2) positions of a nav_msgs/Path, in its order (tests, benchmarks)."""
    return np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], dtype=float).reshape(-1, 2)


# -------------------------------------------------------------- decisions
def decision_message(types: MessageTypes, edge: Any) -> Any:
    """A loop closure's decision is announced with the loop closure itself, encoded as the input."""
    return edge_to_odometry(edge, types)


def marker_array(types: MessageTypes, segments: Iterable[Tuple[bool, float, Any, Any]],
                 frame_id: str, stamp: float, width: float = 0.05) -> Any:
    """visualization_msgs/MarkerArray with two LINE_LISTs: accepted (green) and rejected (red).

    ``segments`` yields (accepted, weight, pose_a, pose_b) per decided loop closure, the poses
    being the two keyframes' optimized estimates. Per-point colours carry the confidence as
    alpha: the weight for accepted lines, 1 - weight for rejected ones (at least MIN_ALPHA).
    """
    points: Dict[bool, List[Any]] = {True: [], False: []}
    colors: Dict[bool, List[Any]] = {True: [], False: []}
    for accepted, weight, pose_a, pose_b in segments:
        w = min(1.0, max(0.0, float(weight)))
        alpha = max(MIN_ALPHA, w if accepted else 1.0 - w)
        rgb = ACCEPTED_RGB if accepted else REJECTED_RGB
        for pose in (pose_a, pose_b):
            points[accepted].append(point_msg(types, position(pose)))
            colors[accepted].append(color_msg(types, rgb, alpha))
    markers = [_line_list(types, MARKER_ID_ACCEPTED, points[True], colors[True], ACCEPTED_RGB, frame_id, stamp, width),
               _line_list(types, MARKER_ID_REJECTED, points[False], colors[False], REJECTED_RGB, frame_id, stamp, width)]
    return types.new("visualization_msgs/msg/MarkerArray", markers=markers)


def _line_list(types: MessageTypes, marker_id: int, points: List[Any], colors: List[Any], rgb: Sequence[float],
               frame_id: str, stamp: float, width: float) -> Any:
    """One LINE_LIST marker; every field is passed (rosbags' dataclasses have no defaults)."""
    empty = _empty_bytes(types)
    identity = types.new("geometry_msgs/msg/Pose",
                         position=types.new("geometry_msgs/msg/Point", x=0.0, y=0.0, z=0.0),
                         orientation=types.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0))
    return types.new(
        "visualization_msgs/msg/Marker",
        header=header_msg(types, stamp, frame_id), ns=MARKER_NS, id=marker_id, type=LINE_LIST, action=ADD,
        pose=identity, scale=types.new("geometry_msgs/msg/Vector3", x=float(width), y=0.0, z=0.0),
        color=color_msg(types, rgb, 1.0),
        lifetime=types.new("builtin_interfaces/msg/Duration", sec=0, nanosec=0), frame_locked=False,
        points=points, colors=colors, texture_resource="",
        texture=types.new("sensor_msgs/msg/CompressedImage", header=header_msg(types, 0.0, ""), format="", data=empty),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=types.new("visualization_msgs/msg/MeshFile", filename="", data=_empty_bytes(types)),
        mesh_use_embedded_materials=False)


def _empty_bytes(types: MessageTypes) -> Any:
    """An empty uint8[]: rosbags wants a numpy array, rclpy takes bytes."""
    return np.zeros(0, dtype=np.uint8) if types.flavour == "rosbags" else b""


# ------------------------------------------------------------ diagnostics
@dataclass
class Status:
    """What the diagnostics report, as plain values (filled by the node from the Backend)."""

    mode: str
    dim: int
    keyframes: int
    loop_closures: int
    accepted: int
    rejected: int
    pending: int
    updates: int
    queue_length: int  # edges received but not yet folded into iSAM2 (queued + held)
    update_seconds: Sequence[float] = ()  # compute time of each update so far
    counters: Mapping[str, int] = field(default_factory=dict)  # refused edges, by reason
    extra: Mapping[str, Any] = field(default_factory=dict)


def latency_summary(seconds: Sequence[float]) -> Dict[str, float]:
    """last / p50 / p99 / max of the update durations (0 when there was none)."""
    if len(seconds) == 0:
        return {"last": 0.0, "p50": 0.0, "p99": 0.0, "max": 0.0}
    a = np.asarray(seconds, dtype=float)
    return {"last": float(a[-1]), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def status_values(status: Status) -> List[Tuple[str, str]]:
    """The key/value pairs of the diagnostics, in a fixed order."""
    pairs: List[Tuple[str, Any]] = [
        ("mode", status.mode), ("dim", status.dim), ("keyframes", status.keyframes),
        ("loop_closures", status.loop_closures), ("loop_closures_accepted", status.accepted),
        ("loop_closures_rejected", status.rejected), ("loop_closures_pending", status.pending),
        ("updates", status.updates), ("queue_length", status.queue_length)]
    for name, value in latency_summary(status.update_seconds).items():
        pairs.append((f"update_latency_{name}_s", f"{value:.6f}"))
    for reason in sorted(status.counters):
        pairs.append((f"rejected_edges.{reason}", int(status.counters[reason])))
    pairs.extend(status.extra.items())
    return [(k, str(v)) for k, v in pairs]


def diagnostics_message(types: MessageTypes, status: Status, stamp: float, hardware_id: str = "") -> Any:
    """diagnostic_msgs/DiagnosticArray with one status: WARN while any edge was refused."""
    refused = sum(int(v) for v in status.counters.values())
    level = DIAG_WARN if refused else DIAG_OK
    message = f"{status.mode}: {status.keyframes} keyframes, {status.loop_closures} loop closures"
    if refused:
        message += f", {refused} edges refused"
    values = [types.new("diagnostic_msgs/msg/KeyValue", key=k, value=v) for k, v in status_values(status)]
    # get(...)(...) rather than new(): `name` is a field of DiagnosticStatus and new()'s first argument
    entry = types.get("diagnostic_msgs/msg/DiagnosticStatus")(level=_byte(types, level), name=DIAGNOSTIC_NAME,
                                                              message=message, hardware_id=hardware_id, values=values)
    return types.new("diagnostic_msgs/msg/DiagnosticArray", header=header_msg(types, stamp, ""), status=[entry])


def _byte(types: MessageTypes, value: int) -> Any:
    """A ROS `byte`: rclpy wants bytes of length 1, rosbags an int."""
    return bytes([value]) if types.flavour == "rclpy" else int(value)


def diagnostics_values(msg: Any, name: str = DIAGNOSTIC_NAME) -> Optional[Dict[str, str]]:
    """The key/value pairs of our status in a DiagnosticArray (None when it is not there)."""
    for entry in msg.status:
        if entry.name == name:
            return {kv.key: kv.value for kv in entry.values}
    return None
