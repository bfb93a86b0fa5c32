"""False loop closures, injected the way Vertigo's ``generateDataset.py`` does it.

See ``datasets/OUTLIERS.md``. What is the same: the four policies (random, local, group, local
group), the choice of the two poses (M = N - 1 - G, local second pose at most 20 after the
first, ordered, redrawn when equal, moved from v1 + 1 to v1 + 2 so no outlier looks like
odometry), the measurement (a near-identity transform, or an exact identity with ``perfect``),
groups sharing one measurement with both ends shifted by +1, the default information (that of
the first loop closure of the input), and outliers appended after every original edge.

What differs, on purpose:

* ``count`` is the number of false loop-closure **edges**, not of draws: group policies make
  ``count // group_size`` groups (so "1000 outliers, groups of 10" = Vertigo's ``-n 100 -g 10``).
* The random stream is ``numpy.random.default_rng(seed)``: deterministic, not byte-identical to
  the Python 2 script.
* 3D: the rotation is built from roll, pitch, yaw ~ N(0, 10 deg) as a real small rotation.
  Vertigo writes its quaternion in (w, x, y, z) order where g2o reads (x, y, z, w), so its 3D
  outliers are really ~180 degree rotations about x; that bug is not reproduced.
"""
from __future__ import annotations

import dataclasses
import math
from typing import List, Optional, Tuple

import gtsam
import numpy as np

from ..core.edges import Edge, EdgeKind, Pose, is_positive_definite, tangent_dim
from .base import Dataset, classify

POLICIES: Tuple[str, ...] = ("random", "local", "group", "localgroup")
_ALIASES = {"local_group": "localgroup", "local-group": "localgroup"}

LOCAL_WINDOW = 20  # a local outlier's second pose is at most this many poses after the first
TRANSLATION_SIGMA = 0.3  # metres, per axis
ROTATION_SIGMA = math.radians(10.0)  # per angle


def normalize_policy(policy: str) -> str:
    """Canonical policy name; accepts the aliases ``local_group`` and ``local-group``."""
    name = policy.strip().lower()
    name = _ALIASES.get(name, name)
    if name not in POLICIES:
        raise ValueError(f"unknown outlier policy {policy!r}; known: {', '.join(POLICIES)}")
    return name


def _default_information(dataset: Dataset) -> np.ndarray:
    """Vertigo's default: the information of the first loop closure in the input."""
    for e in dataset.edges:
        if e.kind is EdgeKind.LOOP_CLOSURE:
            return np.array(e.information, dtype=float)
    raise ValueError(
        f"dataset {dataset.name!r} has no loop closure to copy the outlier information from; "
        "pass information= explicitly"
    )


def _check_information(information: np.ndarray, dim: int) -> np.ndarray:
    """A scalar means ``v * I`` (Vertigo's ``--information=v``); a matrix must fit and be PD."""
    n = tangent_dim(dim)
    info = np.array(information, dtype=float)
    if info.ndim == 0:
        info = float(info) * np.eye(n)
    if info.shape != (n, n) or not is_positive_definite(info):
        raise ValueError(f"outlier information must be a positive definite {n}x{n} matrix (GTSAM order)")
    return info


def _pose_ids(dataset: Dataset) -> int:
    """N, the number of poses; like Vertigo, ids must be 0 ... N-1."""
    ids = {e.source for e in dataset.edges} | {e.target for e in dataset.edges}
    if dataset.initial:
        ids |= set(dataset.initial)
    n = len(ids)
    if ids != set(range(n)):
        raise ValueError("outlier injection needs contiguous pose ids 0 ... N-1")
    return n


def _draw_pair(rng: np.random.Generator, last_start: int, local: bool) -> Tuple[int, int]:
    """Two poses of one draw, ordered, never equal, never neighbours (OUTLIERS.md §3)."""
    while True:
        v1 = int(rng.integers(0, last_start + 1))
        if local:
            v2 = int(rng.integers(v1, min(last_start, v1 + LOCAL_WINDOW) + 1))
        else:
            v2 = int(rng.integers(0, last_start + 1))
        if v1 == v2:
            continue
        v1, v2 = min(v1, v2), max(v1, v2)
        if v2 == v1 + 1:
            v2 = v1 + 2
        return v1, v2


def _draw_measurement(rng: np.random.Generator, dim: int, perfect: bool) -> Pose:
    """A place-recognition false positive: "the two poses are (almost) at the same place"."""
    if dim == 2:
        dx, dy = rng.normal(0.0, TRANSLATION_SIGMA, 2)
        dtheta = rng.normal(0.0, ROTATION_SIGMA)
        return gtsam.Pose2() if perfect else gtsam.Pose2(float(dx), float(dy), float(dtheta))
    xyz = rng.normal(0.0, TRANSLATION_SIGMA, 3)
    roll, pitch, yaw = rng.normal(0.0, ROTATION_SIGMA, 3)
    if perfect:
        return gtsam.Pose3()
    # R = Rz(yaw) Ry(pitch) Rx(roll): a genuinely small rotation (see the module docstring)
    rotation = gtsam.Rot3.Ypr(float(yaw), float(pitch), float(roll))
    return gtsam.Pose3(rotation, np.asarray(xyz, dtype=float))


def inject(
    dataset: Dataset,
    count: int,
    policy: str = "random",
    group_size: int = 10,
    perfect: bool = False,
    seed: int = 0,
    information: Optional[np.ndarray] = None,
) -> Dataset:
    """A new Dataset with ``count`` false loop closures appended after all original edges.

    ``count`` counts edges; ``group`` / ``localgroup`` make ``count // group_size`` groups of
    ``group_size`` parallel edges sharing one measurement (``count`` must be a multiple).
    ``group_size`` is ignored by ``random`` / ``local``. ``information`` (GTSAM tangent order,
    or a scalar for a diagonal) defaults to that of the input's first loop closure. The result's
    ``false_loop_closures`` lists the positions of the new edges in ``edges`` (after any
    already marked). The input is not modified; outlier stamps are 0.0.
    """
    name = normalize_policy(policy)
    if count < 0:
        raise ValueError("count must be >= 0")
    grouped = name in ("group", "localgroup")
    local = name in ("local", "localgroup")
    size = int(group_size) if grouped else 1
    if size < 1:
        raise ValueError("group_size must be >= 1")
    if count % size:
        raise ValueError(f"count {count} is not a multiple of group_size {size}")

    if information is None:
        info = _default_information(dataset)  # copied as is, like Vertigo
        if info.shape != (tangent_dim(dataset.dim),) * 2:
            raise ValueError("the first loop closure's information does not match the dataset's dim")
    else:
        info = _check_information(information, dataset.dim)
    n = _pose_ids(dataset)
    last_start = n - 1 - size  # M: keeps a whole group inside the graph
    if count and last_start < 1:
        raise ValueError(f"{n} poses are too few for outliers with group size {size}")

    rng = np.random.default_rng(seed)
    new_edges: List[Edge] = []
    for _ in range(count // size):
        v1, v2 = _draw_pair(rng, last_start, local)
        measurement = _draw_measurement(rng, dataset.dim, perfect)
        for k in range(size):
            source, target = v1 + k, v2 + k
            kind = classify(source, target)
            assert kind is EdgeKind.LOOP_CLOSURE
            new_edges.append(Edge(source, target, measurement, info.copy(), kind, 0.0))

    first = len(dataset.edges)
    return dataclasses.replace(
        dataset,
        edges=list(dataset.edges) + new_edges,
        initial=dict(dataset.initial) if dataset.initial is not None else None,
        ground_truth=dict(dataset.ground_truth) if dataset.ground_truth is not None else None,
        stamps=dict(dataset.stamps) if dataset.stamps is not None else None,
        false_loop_closures=list(dataset.false_loop_closures) + list(range(first, first + len(new_edges))),
    )
