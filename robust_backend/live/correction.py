"""The map correction: T_map_odom from the newest optimized keyframe and its odometry pose.

T_map_odom = T_map_K * T_odom_K^-1 for the newest keyframe K the keyframer made that has an
estimate, so that T_map_odom * T_odom_base(now) is K's optimized pose composed with the odometry
since K (the ``pose`` output). Before the first update the map is the frame of the first
keyframe (the Backend anchors it at the origin): T_map_odom = T_odom_0^-1. Pure Python, no rclpy.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import gtsam

from ..core.edges import Pose
from ..robust.base import pose_key
from .keyframer import Keyframe


def initial_map_to_odom(first: Keyframe) -> Pose:
    return first.pose.inverse()


def map_to_odom(order: Sequence[int], estimate: gtsam.Values, keyframes: Dict[int, Keyframe],
                dim: int) -> Optional[Tuple[int, Pose]]:
    """(K, T_map_odom) from the newest keyframe of ``order`` that the keyframer made and the
    estimate has; None when there is none."""
    if not keyframes:
        return None
    read = estimate.atPose2 if dim == 2 else estimate.atPose3
    for k in reversed(order):
        kf = keyframes.get(k)
        if kf is not None and estimate.exists(pose_key(k)):
            return k, read(pose_key(k)).compose(kf.pose.inverse())
    return None
