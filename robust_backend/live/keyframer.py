"""Raw odometry poses -> keyframes and the odometry edges between them (the node's ``odom`` input).

A keyframe is made from the first accepted message, then whenever the robot has moved
``distance`` m or turned ``angle`` rad since the last keyframe, or ``period`` s have passed
(0 = off). The edge between consecutive keyframes i -> j measures T_i_j = T_odom_i^-1 T_odom_j.
Its covariance is the growth of the messages' pose covariance between the two keyframes,
C_j - C_i, rotated into keyframe i's axes (first order: exact for a chain of independent
steps whose covariance the source accumulates in the odometry frame), when that growth is
positive definite; otherwise (a source that reports a constant covariance, or none that grows)
the fixed ``odometry_sigmas``. Samples are kept (at most ``history``) to look up the odometry
pose at any recent time, which loop closures by stamp need.

A message is refused (OdomRefused, with a reason) when its frame is not the first message's
(``odom_wrong_frame``) or its time is not after the last accepted one (``odom_time_backwards``);
decoding errors (zero / NaN / non-PD covariance) are msg_adapters.odom's. Pure Python, no rclpy.
"""
from __future__ import annotations

import bisect
import collections
import math
from dataclasses import dataclass
from typing import Deque, Dict, List, Optional, Sequence, Tuple

import gtsam
import numpy as np

from msg_adapters import wire
from msg_adapters.odom import OdomSample

from ..core.edges import Edge, EdgeKind, Pose, interpolate, rotate_covariance, rotation_matrix

#: default sigmas of an odometry edge when the messages' covariance does not grow (x, y, z, rot x, rot y, rot z)
DEFAULT_SIGMAS = (0.05, 0.05, 0.05, 0.02, 0.02, 0.02)


class OdomRefused(ValueError):
    """An odometry message the keyframer does not take; ``reason`` is the counter name."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class KeyframeSettings:
    """The ``keyframe.*`` parameters."""

    distance: float = 1.0  # m
    angle: float = 0.5  # rad
    period: float = 0.0  # s, 0 = off
    odometry_sigmas: Sequence[float] = DEFAULT_SIGMAS
    history: int = 100000  # odometry samples kept for stamp look-ups


@dataclass(frozen=True)
class Keyframe:
    """A keyframe the keyframer made: its id, time and odometry pose (and that message's covariance)."""

    id: int
    stamp: float
    pose: Pose
    covariance: np.ndarray


def rotation_angle(pose: Pose) -> float:
    """The angle of a relative pose's rotation, rad (|yaw| in 2D)."""
    if isinstance(pose, gtsam.Pose2):
        return abs(float(pose.theta()))
    return float(np.linalg.norm(gtsam.Rot3.Logmap(pose.rotation())))


def covariance_growth(older: Keyframe, newer: Keyframe) -> np.ndarray:
    """C_newer - C_older in the axes of ``older`` (ROS order, 6x6)."""
    return rotate_covariance(newer.covariance - older.covariance, rotation_matrix(older.pose).T)


def sigmas_covariance(sigmas: Sequence[float]) -> np.ndarray:
    return np.diag(np.square(np.asarray(sigmas, dtype=float)))


class Keyframer:
    """Takes OdomSamples in time order; makes keyframes and the odometry edges between them."""

    def __init__(self, dim: int, settings: Optional[KeyframeSettings] = None) -> None:
        self.dim = dim
        self.settings = settings or KeyframeSettings()
        self.frame: Optional[str] = None
        self.keyframes: List[Keyframe] = []
        self.by_id: Dict[int, Keyframe] = {}
        self._keyframe_stamps: List[float] = []
        self._samples: Deque[OdomSample] = collections.deque(maxlen=max(2, int(self.settings.history)))
        self._stamps: Deque[float] = collections.deque(maxlen=self._samples.maxlen)
        self.from_growth = 0  # edges weighed by the messages' covariance growth
        self.from_sigmas = 0  # edges weighed by odometry_sigmas

    @property
    def last(self) -> Optional[OdomSample]:
        return self._samples[-1] if self._samples else None

    def offer(self, sample: OdomSample) -> Tuple[Optional[Keyframe], Optional[Edge]]:
        """Take one sample: (the keyframe it made or None, the odometry edge to it or None)."""
        if self.frame is None:
            self.frame = sample.frame
        elif sample.frame != self.frame:
            raise OdomRefused("odom_wrong_frame", f"frame_id {sample.frame!r} is not {self.frame!r}, the first "
                                                  f"odometry message's")
        last = self.last
        if last is not None and not sample.stamp > last.stamp:
            raise OdomRefused("odom_time_backwards", f"stamp {sample.stamp:.9f} s is not after the last odometry "
                                                     f"message's {last.stamp:.9f} s")
        self._samples.append(sample)
        self._stamps.append(sample.stamp)
        if not self.keyframes:
            return self._make(sample), None
        head = self.keyframes[-1]
        if not self._due(head, sample):
            return None, None
        keyframe = self._make(sample)
        return keyframe, self._edge(head, keyframe)

    def _due(self, head: Keyframe, sample: OdomSample) -> bool:
        s = self.settings
        moved = head.pose.between(sample.pose)
        distance = float(np.linalg.norm(np.asarray(moved.translation()))) if self.dim == 3 else math.hypot(
            moved.x(), moved.y())
        return (distance >= s.distance or rotation_angle(moved) >= s.angle
                or (s.period > 0 and sample.stamp - head.stamp >= s.period - 1e-9))

    def _make(self, sample: OdomSample) -> Keyframe:
        keyframe = Keyframe(len(self.keyframes), sample.stamp, sample.pose, sample.covariance)
        self.keyframes.append(keyframe)
        self.by_id[keyframe.id] = keyframe
        self._keyframe_stamps.append(keyframe.stamp)
        return keyframe

    def _edge(self, older: Keyframe, newer: Keyframe) -> Edge:
        try:
            information = wire.covariance_to_information(covariance_growth(older, newer).reshape(36), self.dim)
            self.from_growth += 1
        except wire.WireError:
            information = wire.covariance_to_information(
                sigmas_covariance(self.settings.odometry_sigmas).reshape(36), self.dim)
            self.from_sigmas += 1
        return Edge(older.id, newer.id, older.pose.between(newer.pose), information, EdgeKind.ODOMETRY, newer.stamp)

    # ------------------------------------------------------------ look-ups by time
    def oldest_stamp(self) -> Optional[float]:
        """The oldest time a look-up can answer (the oldest sample kept)."""
        return self._stamps[0] if self._stamps else None

    def pose_at(self, stamp: float) -> Optional[Pose]:
        """The odometry pose at ``stamp``, interpolated between the two samples around it (None
        outside the samples kept)."""
        if not self._stamps or not self._stamps[0] <= stamp <= self._stamps[-1]:
            return None
        i = bisect.bisect_left(self._stamps, stamp)
        after = self._samples[i]
        if after.stamp == stamp or i == 0:
            return after.pose
        before = self._samples[i - 1]
        return interpolate(before.pose, after.pose, (stamp - before.stamp) / (after.stamp - before.stamp))

    def keyframe_near(self, stamp: float) -> Optional[Keyframe]:
        """The keyframe nearest in time to ``stamp`` (None before the first)."""
        if not self.keyframes:
            return None
        i = bisect.bisect_left(self._keyframe_stamps, stamp)
        if i == len(self.keyframes):
            return self.keyframes[-1]
        if i == 0:
            return self.keyframes[0]
        before, after = self.keyframes[i - 1], self.keyframes[i]
        return before if stamp - before.stamp <= after.stamp - stamp else after
