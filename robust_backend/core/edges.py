"""Edges between keyframes and the SE(2)/SE(3) helpers the rest of the core shares.

Conventions (one place, so every module agrees):
* an edge ``source -> target`` measures T_source_target, the pose of the target keyframe in the
  frame of the source keyframe;
* ``information`` is the inverse covariance in GTSAM's tangent order of the measurement type:
  Pose2 -> (x, y, theta); Pose3 -> (rot x, rot y, rot z, x, y, z). Adapters from ROS or g2o
  (translation first) reorder with :func:`ros_to_gtsam_order` / :func:`gtsam_to_ros_order`.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Union

import gtsam
import numpy as np

Pose = Union[gtsam.Pose2, gtsam.Pose3]


class EdgeKind(enum.Enum):
    ODOMETRY = "odometry"
    LOOP_CLOSURE = "loop_closure"


@dataclass(frozen=True)
class Edge:
    """One relative-pose measurement between two keyframes (integer ids)."""

    source: int
    target: int
    measurement: Pose
    information: np.ndarray = field(repr=False)
    kind: EdgeKind
    stamp: float = 0.0  # seconds; time of the newer keyframe

    @property
    def dim(self) -> int:
        return 2 if isinstance(self.measurement, gtsam.Pose2) else 3

    @property
    def newer(self) -> int:
        return max(self.source, self.target)

    @property
    def older(self) -> int:
        return min(self.source, self.target)


def tangent_dim(dim: int) -> int:
    """Degrees of freedom of one pose: 3 in SE(2), 6 in SE(3)."""
    return 3 if dim == 2 else 6


def identity(dim: int) -> Pose:
    return gtsam.Pose2() if dim == 2 else gtsam.Pose3()


def wrap_angle(angle: float) -> float:
    """Wrap to (-pi, pi]; dataset angles are not normalised."""
    wrapped = math.atan2(math.sin(angle), math.cos(angle))
    return math.pi if wrapped == -math.pi else wrapped


def pose_position(pose: Pose) -> np.ndarray:
    """Position: (x, y) of a Pose2, (x, y, z) of a Pose3."""
    if isinstance(pose, gtsam.Pose2):
        return np.array([pose.x(), pose.y()])
    return np.asarray(pose.translation(), dtype=float).copy()


def pose_xy(pose: Pose) -> np.ndarray:
    """Planar position (x, y) of a Pose2 or Pose3 (what the plots draw)."""
    return pose_position(pose)[:2]


def pose_vector(pose: Pose) -> np.ndarray:
    """A flat vector for hashing/printing: Pose2 (x, y, theta); Pose3 (x, y, z, qw, qx, qy, qz)."""
    if isinstance(pose, gtsam.Pose2):
        return np.array([pose.x(), pose.y(), pose.theta()])
    q = pose.rotation().toQuaternion()
    return np.concatenate([np.asarray(pose.translation()), [q.w(), q.x(), q.y(), q.z()]])


def ros_to_gtsam_order(matrix: np.ndarray) -> np.ndarray:
    """6x6 over (x, y, z, rx, ry, rz) -> GTSAM Pose3 order (rx, ry, rz, x, y, z)."""
    perm = [3, 4, 5, 0, 1, 2]
    return np.asarray(matrix)[np.ix_(perm, perm)]


def gtsam_to_ros_order(matrix: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ros_to_gtsam_order` (the permutation is its own inverse)."""
    return ros_to_gtsam_order(matrix)


def is_positive_definite(matrix: np.ndarray) -> bool:
    """Symmetric, finite and positive definite (Cholesky succeeds)."""
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or not np.all(np.isfinite(m)):
        return False
    size = np.abs(m)
    # np.allclose(m, m.T, rtol=1e-9, atol=...) spelled out: the same test at a tenth of the cost
    # (every edge of a stream passes here)
    if not np.all(np.abs(m - m.T) <= 1e-9 * max(1.0, float(size.max())) + 1e-9 * size.T):
        return False
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return False
    return True


def pose_is_finite(pose: Pose) -> bool:
    return bool(np.all(np.isfinite(pose.matrix())))


def interpolate(a: Pose, b: Pose, t: float) -> Pose:
    """The pose a fraction ``t`` of the way from ``a`` to ``b`` (on the group: constant velocity)."""
    cls = type(a)
    return a.compose(cls.Expmap(cls.Logmap(a.between(b)) * t))


def rotation_matrix(pose: Pose) -> np.ndarray:
    """3x3 rotation of a Pose3, or of a Pose2 as a rotation about z."""
    if isinstance(pose, gtsam.Pose2):
        c, s = math.cos(pose.theta()), math.sin(pose.theta())
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(pose.rotation().matrix(), dtype=float)


def rotate_covariance(covariance: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """R C R^T for a 6x6 ROS-order covariance (translation and rotation blocks both turned by R)."""
    m = np.zeros((6, 6))
    m[:3, :3] = m[3:, 3:] = rotation
    out = m @ np.asarray(covariance, dtype=float) @ m.T
    return 0.5 * (out + out.T)
