"""The float encoding of poses, information matrices and stamps in ROS messages, without messages.

`msg_adapters` builds messages from these numbers; the offline evaluation passes a dataset
through :func:`round_trip_stream`, so an offline run sees bit for bit the edges the node (or
`evaluate --bag`) decodes from a bag. That matters: iSAM2 amplifies ulp-level input changes
(5e-10 m of RMSE on an outlier-free ring, 0.5 m with 20 random outliers under gauss).

Encoding (DESIGN.md): a pose is (x, y, z, qx, qy, qz, qw), 2D with z = qx = qy = 0; a
covariance is 36 row-major floats over (x, y, z, rot x, rot y, rot z), the inverse of the
information (core order: 2D (x, y, theta), 3D (rot, trans)); in 2D the unused z / rot x / rot y
slots get variance :data:`UNUSED_VARIANCE` ("unknown"; the 6x6 stays positive definite) with no
correlation, and a reader looks only at the (x, y, rot z) block; a stamp is (sec, nanosec).

Round trips are made as exact as the encoding allows: a 2D yaw is written as the (qz, qw)
within 2 ulps of (sin, cos) of the half angle that :func:`quaternion_yaw` decodes to the same
angle (always found in practice); a diagonal information entry x as the float c within 3 ulps
of 1/x with 1/c == x when one exists (86% of floats), read back by element-wise reciprocals;
``sec + nanosec / 1e9`` gives back the float a stamp was made from. 3D rotations and full
matrices come back within a few ulps.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import Dict, Mapping, Sequence, Tuple

import gtsam
import numpy as np

from robust_backend.core.edges import (Edge, Pose, gtsam_to_ros_order, is_positive_definite, ros_to_gtsam_order,
                                      tangent_dim, wrap_angle)

UNUSED_VARIANCE = 1.0e6
PLANAR_SLOTS = (0, 1, 5)  # (x, y, rot z) in the ROS 6x6
QUATERNION_NORM_TOLERANCE = 1e-3

PoseValues = Tuple[float, float, float, float, float, float, float]  # x y z qx qy qz qw


class WireError(ValueError):
    """Numbers that cannot be a core value; ``reason`` is a short counter name."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# ------------------------------------------------------------------ stamps
def stamp_to_wire(seconds: float) -> Tuple[int, int]:
    """(sec, nanosec) of a non-negative time."""
    if not math.isfinite(seconds) or seconds < 0:
        raise WireError("bad_stamp", f"stamp {seconds!r} is not a finite non-negative time")
    sec = math.floor(seconds)
    nanosec = round((seconds - sec) * 1e9)  # the subtraction is exact, the product accurate
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


def stamp_from_wire(sec: int, nanosec: int) -> float:
    return int(sec) + int(nanosec) / 1e9


def stamp_to_ns(seconds: float) -> int:
    """Integer nanoseconds (a bag's log time)."""
    sec, nanosec = stamp_to_wire(seconds)
    return sec * 1_000_000_000 + nanosec


# ------------------------------------------------------------------ exact-ish floats
def _step(value: float, ulps: int) -> float:
    direction = math.inf if ulps > 0 else -math.inf
    for _ in range(abs(ulps)):
        value = math.nextafter(value, direction)
    return value


_NUDGES = sorted(itertools.product(range(-2, 3), repeat=2), key=lambda d: (abs(d[0]) + abs(d[1]), d))


def quaternion_yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    """Yaw in [-pi, pi]; for a rotation about z, 2 atan2(qz, qw) (inverse of yaw_quaternion)."""
    if qx == 0.0 and qy == 0.0:
        yaw = 2.0 * math.atan2(qz, qw)
    else:
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return yaw if -math.pi <= yaw <= math.pi else wrap_angle(yaw)


def yaw_quaternion(theta: float) -> Tuple[float, float]:
    """(qz, qw), qw >= 0, of a rotation by ``theta`` about z that decodes back to ``theta``."""
    qz, qw = math.sin(theta / 2.0), math.cos(theta / 2.0)
    for dz, dw in _NUDGES:
        z, w = _step(qz, dz), _step(qw, dw)
        if quaternion_yaw(0.0, 0.0, z, w) == theta:
            return z, w
    return qz, qw


def _reciprocal(x: float) -> float:
    """A float c close to 1/x with 1/c == x when one exists within 3 ulps."""
    c = 1.0 / x
    for k in (0, 1, -1, 2, -2, 3, -3):
        candidate = _step(c, k)
        if 1.0 / candidate == x:
            return candidate
    return c


def _inverse(m: np.ndarray, exact_diagonal: bool) -> np.ndarray:
    if not np.any(m - np.diag(np.diag(m))):
        d = np.diag(m)
        return np.diag([_reciprocal(float(x)) for x in d] if exact_diagonal else 1.0 / d)
    inv = np.linalg.inv(m)
    return 0.5 * (inv + inv.T)


# ------------------------------------------------------------------ poses
def pose_to_wire(pose: Pose) -> PoseValues:
    if isinstance(pose, gtsam.Pose2):
        qz, qw = yaw_quaternion(float(pose.theta()))
        return float(pose.x()), float(pose.y()), 0.0, 0.0, 0.0, qz, qw
    x, y, z = (float(v) for v in np.asarray(pose.translation()))
    q = pose.rotation().toQuaternion()
    return x, y, z, float(q.x()), float(q.y()), float(q.z()), float(q.w())


def pose_from_wire(values: Sequence[float], dim: int) -> Pose:
    """Pose2 (x, y, yaw; z, roll and pitch ignored) or Pose3."""
    x, y, z, qx, qy, qz, qw = (float(v) for v in values)
    if not all(math.isfinite(v) for v in (x, y, z, qx, qy, qz, qw)):
        raise WireError("not_finite", "pose has a NaN/inf value")
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise WireError("bad_quaternion", f"orientation has norm {norm:.6g}, not a unit quaternion")
    if dim == 2:
        return gtsam.Pose2(x, y, quaternion_yaw(qx, qy, qz, qw))
    if dim == 3:
        return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), np.array([x, y, z]))
    raise WireError("wrong_dimension", f"dim must be 2 or 3, not {dim!r}")


# ------------------------------------------------------------------ covariance
def information_to_covariance(information: np.ndarray, dim: int) -> np.ndarray:
    """The 36 row-major ROS covariance entries of a core information matrix."""
    info = np.asarray(information, dtype=float)
    if info.shape != (tangent_dim(dim),) * 2:
        raise WireError("wrong_dimension", f"information is {info.shape}, expected {dim}D")
    try:
        cov = _inverse(info, exact_diagonal=True)
    except np.linalg.LinAlgError:
        raise WireError("not_positive_definite", "information matrix is singular") from None
    if dim == 2:
        out = np.zeros((6, 6))
        out[np.ix_(PLANAR_SLOTS, PLANAR_SLOTS)] = cov
        for slot in (2, 3, 4):
            out[slot, slot] = UNUSED_VARIANCE
    else:
        out = gtsam_to_ros_order(cov)
    return np.ascontiguousarray(out, dtype=np.float64).reshape(36)


def covariance_to_information(covariance: Sequence[float], dim: int) -> np.ndarray:
    """Core information of a ROS covariance; 2D reads only the (x, y, rot z) block. Each distinct
    covariance is converted once (:func:`_information_of`); the caller gets its own copy."""
    cov = np.asarray(covariance, dtype=float)
    if cov.size != 36:
        raise WireError("wrong_dimension", f"covariance has {cov.size} entries, expected 36")
    return _information_of(np.ascontiguousarray(cov).tobytes(), dim).copy()


@functools.lru_cache(maxsize=1024)
def _information_of(covariance: bytes, dim: int) -> np.ndarray:
    """The checked inversion, cached by the covariance's bytes: a front-end sends the same few
    covariances (Bovisa-04: 198 distinct in 11589 edges), and at ~250 us each the conversion of a
    burst held the worker back (the node's receive threads share the GIL with it). Failures raise
    and are not cached."""
    cov = np.frombuffer(covariance, dtype=float).reshape(6, 6)
    if dim == 2:
        block = cov[np.ix_(PLANAR_SLOTS, PLANAR_SLOTS)]
    elif dim == 3:
        block = ros_to_gtsam_order(cov)
    else:
        raise WireError("wrong_dimension", f"dim must be 2 or 3, not {dim!r}")
    if not np.all(np.isfinite(block)):
        raise WireError("not_finite", "covariance has a NaN/inf value")
    if not is_positive_definite(block):
        raise WireError("not_positive_definite", "covariance is not symmetric positive definite")
    return _inverse(block, exact_diagonal=False)


# ------------------------------------------------------------------ round trips
def round_trip_pose(pose: Pose) -> Pose:
    """The pose a reader decodes from a message carrying ``pose``."""
    return pose_from_wire(pose_to_wire(pose), 2 if isinstance(pose, gtsam.Pose2) else 3)


def round_trip_edge(edge: Edge) -> Edge:
    """The edge a reader decodes from the Odometry message of ``edge``."""
    return dataclasses.replace(
        edge, measurement=round_trip_pose(edge.measurement),
        information=covariance_to_information(information_to_covariance(edge.information, edge.dim), edge.dim),
        stamp=stamp_from_wire(*stamp_to_wire(edge.stamp)))


def round_trip_poses(poses: Mapping[int, Pose]) -> Dict[int, Pose]:
    return {k: round_trip_pose(p) for k, p in poses.items()}
