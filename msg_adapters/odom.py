"""Raw odometry and keyframe announcements <-> nav_msgs/Odometry, and loop-closure names by stamp.

Odometry in (the ``odom`` topic): an absolute pose of the robot (``child_frame_id``, e.g.
``base_link``) in the odometry frame (``header.frame_id``, e.g. ``odom``) at ``header.stamp``,
with its 6x6 row-major covariance over (x, y, z, rot x, rot y, rot z) in that frame; 2D reads
only x, y, rot z. ``twist`` is not read.

Keyframes out (the ``keyframes`` topic): ``header.frame_id`` = the odometry frame,
``child_frame_id`` = the decimal keyframe id (what ``odometry_edges``, ``path`` and the
decisions call it), ``header.stamp`` = the time of the odometry message that made it,
``pose.pose`` = its odometry pose, ``pose.covariance`` = that message's covariance.

Loop closures by stamp: a name ``@SEC.NANOSEC`` (e.g. ``@1712.050000000``; 1 to 9 fraction digits)
in ``header.frame_id`` / ``child_frame_id`` of a ``loop_closures`` message means "the robot at
that time" instead of a keyframe id (see :func:`stamp_name`, :func:`parse_name`).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Tuple, Union

import numpy as np

from robust_backend.core.edges import Pose

from . import AdapterError, wire
from .edges import _checked, msg_to_pose, msg_to_stamp, parse_id, pose_to_msg, stamp_to_msg
from .types import MessageTypes

STAMP_NAME = re.compile(r"@([0-9]+)(?:\.([0-9]{1,9}))?")


@dataclass(frozen=True)
class OdomSample:
    """One decoded odometry message: the robot's pose in ``frame`` at ``stamp``."""

    stamp: float
    frame: str
    pose: Pose
    covariance: np.ndarray  # 6x6, ROS order (x, y, z, rot x, rot y, rot z), in ``frame``


def odometry_to_sample(msg: Any, dim: int) -> OdomSample:
    """The OdomSample of a nav_msgs/Odometry; AdapterError with an ``odom_*`` reason when the
    message cannot be one: odom_not_finite, odom_bad_quaternion, odom_zero_covariance,
    odom_not_positive_definite."""
    try:
        pose = msg_to_pose(msg.pose.pose, dim)
    except AdapterError as err:
        raise AdapterError(f"odom_{err.reason}", str(err)) from None
    cov = np.asarray(msg.pose.covariance, dtype=float)
    if cov.size != 36:
        raise AdapterError("odom_wrong_dimension", f"covariance has {cov.size} entries, expected 36")
    cov = cov.reshape(6, 6)
    block = cov[np.ix_(wire.PLANAR_SLOTS, wire.PLANAR_SLOTS)] if dim == 2 else cov
    if np.all(np.isfinite(block)) and not np.any(block):
        raise AdapterError("odom_zero_covariance", "pose covariance is all zeros (unknown): cannot weigh the odometry")
    try:
        wire.covariance_to_information(cov.reshape(36), dim)
    except wire.WireError as err:
        raise AdapterError(f"odom_{err.reason}", str(err)) from None
    return OdomSample(msg_to_stamp(msg.header.stamp), str(msg.header.frame_id), pose, cov)


def odometry_message(types: MessageTypes, frame: str, child: str, stamp: float, pose: Pose, covariance: np.ndarray,
                     twist: Any = None) -> Any:
    """A nav_msgs/Odometry: ``pose`` of ``child`` in ``frame`` at ``stamp`` (twist zero unless given)."""
    if twist is None:
        zero = types.new("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        twist = types.new("geometry_msgs/msg/TwistWithCovariance",
                          twist=types.new("geometry_msgs/msg/Twist", linear=zero, angular=zero),
                          covariance=np.zeros(36, dtype=np.float64))
    return types.new(
        "nav_msgs/msg/Odometry",
        header=types.new("std_msgs/msg/Header", stamp=stamp_to_msg(stamp, types), frame_id=frame),
        child_frame_id=child,
        pose=types.new("geometry_msgs/msg/PoseWithCovariance", pose=pose_to_msg(pose, types),
                       covariance=np.ascontiguousarray(covariance, dtype=np.float64).reshape(36)),
        twist=twist)


def keyframe_message(types: MessageTypes, keyframe: int, stamp: float, pose: Pose, covariance: np.ndarray,
                     odom_frame: str) -> Any:
    """The nav_msgs/Odometry announcing a keyframe (encoding in the module docstring)."""
    return odometry_message(types, odom_frame, str(keyframe), stamp, pose, covariance)


# ------------------------------------------------------------------ names by stamp
def stamp_name(seconds: float) -> str:
    """``@SEC.NANOSEC`` of a time (what a front-end writes to name the robot at that time)."""
    sec, nanosec = _checked(wire.stamp_to_wire, seconds)
    return f"@{sec}.{nanosec:09d}"


def is_stamp_name(text: Any) -> bool:
    return isinstance(text, str) and text.startswith("@")


def parse_name(text: str, field: str) -> Union[int, float]:
    """A keyframe id (int) or, for ``@SEC.NANOSEC``, a time (float, seconds)."""
    if not is_stamp_name(text):
        return parse_id(text, field)
    match = STAMP_NAME.fullmatch(text)
    if match is None:
        raise AdapterError("bad_stamp_name", f"{field} {text!r} is not @SEC.NANOSEC")
    fraction = (match.group(2) or "").ljust(9, "0")
    return wire.stamp_from_wire(int(match.group(1)), int(fraction))


@dataclass(frozen=True)
class NamedLoop:
    """A loop-closure message whose ends are keyframe ids (int) or times (float, ``@SEC.NANOSEC``)."""

    source: Union[int, float]
    target: Union[int, float]
    measurement: Pose
    information: np.ndarray
    stamp: float
    names: Tuple[str, str]  # the two names as written (for log lines)

    @property
    def by_stamp(self) -> bool:
        return isinstance(self.source, float) or isinstance(self.target, float)


def odometry_to_named_loop(msg: Any, dim: int) -> NamedLoop:
    """The NamedLoop of a loop_closures message; AdapterError (reason) when it cannot be one."""
    source = parse_name(msg.header.frame_id, "header.frame_id")
    target = parse_name(msg.child_frame_id, "child_frame_id")
    return NamedLoop(source, target, msg_to_pose(msg.pose.pose, dim),
                     _checked(wire.covariance_to_information, msg.pose.covariance, dim), msg_to_stamp(msg.header.stamp),
                     (str(msg.header.frame_id), str(msg.child_frame_id)))


# ------------------------------------------------------------------ the map correction out
def transform_message(types: MessageTypes, parent: str, child: str, stamp: float, pose: Pose) -> Any:
    """geometry_msgs/TransformStamped of T_parent_child (``map_to_odom``, and each /tf entry)."""
    p = pose_to_msg(pose, types)
    return types.new(
        "geometry_msgs/msg/TransformStamped",
        header=types.new("std_msgs/msg/Header", stamp=stamp_to_msg(stamp, types), frame_id=parent),
        child_frame_id=child,
        transform=types.new("geometry_msgs/msg/Transform",
                            translation=types.new("geometry_msgs/msg/Vector3", x=p.position.x, y=p.position.y,
                                                  z=p.position.z),
                            rotation=p.orientation))


def transform_to_pose(msg: Any, dim: int) -> Pose:
    """The pose T_parent_child of a geometry_msgs/TransformStamped (tests, tools)."""
    t, q = msg.transform.translation, msg.transform.rotation
    return _checked(wire.pose_from_wire, (t.x, t.y, t.z, q.x, q.y, q.z, q.w), dim)


def pose_message(types: MessageTypes, frame: str, child: str, stamp: float, pose: Pose, twist: Any = None) -> Any:
    """The ``pose`` output: nav_msgs/Odometry of the robot in the map frame, the odometry
    message's twist passed through (copied into ``types``: the odom message may be decoded by
    another library), the pose covariance not estimated (zeros)."""
    return odometry_message(types, frame, child, stamp, pose, np.zeros(36),
                            None if twist is None else _twist_copy(types, twist))


def _twist_copy(types: MessageTypes, twist: Any) -> Any:
    """A geometry_msgs/TwistWithCovariance of ``types`` with the fields of ``twist`` (any library's)."""
    def vector(v: Any) -> Any:
        return types.new("geometry_msgs/msg/Vector3", x=float(v.x), y=float(v.y), z=float(v.z))
    return types.new("geometry_msgs/msg/TwistWithCovariance",
                     twist=types.new("geometry_msgs/msg/Twist", linear=vector(twist.twist.linear),
                                     angular=vector(twist.twist.angular)),
                     covariance=np.asarray(twist.covariance, dtype=np.float64).reshape(36))
