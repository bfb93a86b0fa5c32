"""Edges <-> nav_msgs/Odometry and keyframe poses <-> nav_msgs/Path (the DESIGN.md encoding).

Odometry: ``header.frame_id`` / ``child_frame_id`` = decimal source / target keyframe ids;
``header.stamp`` = time of the newer keyframe; ``pose.pose`` = T_source_target (2D: z = 0, a
rotation about z); ``pose.covariance`` = inverse of the information over (x, y, z, rot x,
rot y, rot z), 2D unused slots at variance 1e6 and ignored on reading; ``twist`` all zeros.
The float details (and why they are as exact as they are) live in :mod:`msg_adapters.wire`.

Path: ``header.frame_id`` = the map frame; one PoseStamped per keyframe in id order, its
``header.stamp`` the keyframe time and its ``header.frame_id`` the decimal keyframe id, so
poses are matched by id, not by list position.
"""
from __future__ import annotations

import re
from typing import Any, Callable, Dict, List, Mapping, Optional, TypeVar, Union

import numpy as np

from robust_backend.core.edges import Edge, EdgeKind, Pose

from . import AdapterError, wire
from .types import MessageTypes

ODOMETRY = "nav_msgs/msg/Odometry"
PATH = "nav_msgs/msg/Path"
UNUSED_VARIANCE = wire.UNUSED_VARIANCE
_ID = re.compile(r"-?[0-9]+")

__all__ = [
    "AdapterError", "UNUSED_VARIANCE", "parse_id", "stamp_to_msg", "msg_to_stamp", "stamp_to_ns",
    "pose_to_msg", "msg_to_pose", "edge_to_odometry", "odometry_to_edge", "poses_to_path", "path_to_poses",
    "path_stamps",
]

T = TypeVar("T")


def _checked(fn: Callable[..., T], *args: Any) -> T:
    """Run a wire conversion, turning its WireError into an AdapterError (same reason)."""
    try:
        return fn(*args)
    except wire.WireError as err:
        raise AdapterError(err.reason, str(err)) from None


# ------------------------------------------------------------------ ids and stamps
def parse_id(text: str, field: str = "frame_id") -> int:
    """A keyframe id: a decimal integer string (the core keeps integer ids)."""
    if not isinstance(text, str) or not _ID.fullmatch(text):
        raise AdapterError("bad_frame_id", f"{field} {text!r} is not a decimal keyframe id")
    return int(text)


def stamp_to_ns(seconds: float) -> int:
    return _checked(wire.stamp_to_ns, seconds)


def stamp_to_msg(seconds: float, types: MessageTypes) -> Any:
    sec, nanosec = _checked(wire.stamp_to_wire, seconds)
    return types.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)


def msg_to_stamp(stamp: Any) -> float:
    return wire.stamp_from_wire(stamp.sec, stamp.nanosec)


def _header(types: MessageTypes, seconds: float, frame_id: str) -> Any:
    return types.new("std_msgs/msg/Header", stamp=stamp_to_msg(seconds, types), frame_id=frame_id)


# ------------------------------------------------------------------ poses
def pose_to_msg(pose: Pose, types: MessageTypes) -> Any:
    """geometry_msgs/Pose of a Pose2 (z = 0, rotation about z) or a Pose3."""
    x, y, z, qx, qy, qz, qw = wire.pose_to_wire(pose)
    return types.new(
        "geometry_msgs/msg/Pose",
        position=types.new("geometry_msgs/msg/Point", x=x, y=y, z=z),
        orientation=types.new("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw))


def msg_to_pose(msg: Any, dim: int) -> Pose:
    """Pose2 (x, y, yaw) or Pose3 of a geometry_msgs/Pose."""
    p, o = msg.position, msg.orientation
    return _checked(wire.pose_from_wire, (p.x, p.y, p.z, o.x, o.y, o.z, o.w), dim)


# ------------------------------------------------------------------ edges
def _vector3(types: MessageTypes) -> Any:
    return types.new("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)


def edge_to_odometry(edge: Edge, types: MessageTypes) -> Any:
    """nav_msgs/Odometry of an edge."""
    twist = types.new("geometry_msgs/msg/TwistWithCovariance",
                      twist=types.new("geometry_msgs/msg/Twist", linear=_vector3(types), angular=_vector3(types)),
                      covariance=np.zeros(36, dtype=np.float64))
    covariance = _checked(wire.information_to_covariance, edge.information, edge.dim)
    return types.new(
        ODOMETRY,
        header=_header(types, edge.stamp, str(edge.source)),
        child_frame_id=str(edge.target),
        pose=types.new("geometry_msgs/msg/PoseWithCovariance", pose=pose_to_msg(edge.measurement, types),
                       covariance=covariance),
        twist=twist)


def odometry_to_edge(msg: Any, dim: int, kind: Union[EdgeKind, str]) -> Edge:
    """The Edge an Odometry message encodes; AdapterError (with a reason) when it cannot be one.

    Reasons: bad_frame_id, not_finite, bad_quaternion, not_positive_definite, wrong_dimension.
    """
    source = parse_id(msg.header.frame_id, "header.frame_id")
    target = parse_id(msg.child_frame_id, "child_frame_id")
    return Edge(source=source, target=target, measurement=msg_to_pose(msg.pose.pose, dim),
                information=_checked(wire.covariance_to_information, msg.pose.covariance, dim),
                kind=EdgeKind(kind), stamp=msg_to_stamp(msg.header.stamp))


# ------------------------------------------------------------------ paths
def poses_to_path(poses: Mapping[int, Pose], types: MessageTypes, stamps: Optional[Mapping[int, float]] = None,
                  frame_id: str = "map", stamp: Optional[float] = None) -> Any:
    """nav_msgs/Path, one PoseStamped per keyframe in id order; the header stamp is the newest
    pose's time unless ``stamp`` is given."""
    stamps = stamps or {}
    ids = sorted(poses)
    entries: List[Any] = [
        types.new("geometry_msgs/msg/PoseStamped", header=_header(types, float(stamps.get(k, 0.0)), str(k)),
                  pose=pose_to_msg(poses[k], types))
        for k in ids]
    if stamp is None:
        stamp = max((float(stamps.get(k, 0.0)) for k in ids), default=0.0)
    return types.new(PATH, header=_header(types, stamp, frame_id), poses=entries)


def _path_ids(msg: Any) -> List[int]:
    """Ids from each PoseStamped's frame_id; a foreign Path whose poses all carry the map frame
    (or none) is numbered by position instead."""
    frames = [p.header.frame_id for p in msg.poses]
    if all(f in ("", msg.header.frame_id) for f in frames):
        return list(range(len(frames)))
    return [parse_id(f, "poses[].header.frame_id") for f in frames]


def path_to_poses(msg: Any, dim: int) -> Dict[int, Pose]:
    return {k: msg_to_pose(p.pose, dim) for k, p in zip(_path_ids(msg), msg.poses)}


def path_stamps(msg: Any) -> Dict[int, float]:
    return {k: msg_to_stamp(p.header.stamp) for k, p in zip(_path_ids(msg), msg.poses)}
