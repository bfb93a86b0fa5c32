"""Squared Mahalanobis errors of many loop closures (or other between edges: consensus's odometry)
at one estimate, computed in one go.

MM re-selects its mixture components and DCS reports its scale for *every* loop closure after
*every* update; a Python loop over thousands of factors per update would cost as much as the
solver. In SE(2) the between error is evaluated vectorised with numpy, with exactly GTSAM's
convention (``r = z.localCoordinates(xi.between(xj)) = Pose2.Logmap(z^-1 xi^-1 xj)``, checked in
the tests against GTSAM); in SE(3) each loop closure keeps a native Gaussian BetweenFactorPose3
whose C++ ``error`` is called (``chi2 = 2 * error``).
"""
from __future__ import annotations

from typing import Dict, List

import gtsam
import numpy as np

from ..core.edges import Edge
from .base import LoopClosure, between_factor, gaussian_noise, pose_key

_POSE_CHR = ord("x")
_INDEX_MASK = (1 << 56) - 1


def pose_rows(estimate: gtsam.Values) -> np.ndarray:
    """Keyframe ids of the poses in ``estimate`` in key order (the rows of ``extractPose2``)."""
    keys = np.asarray(estimate.keys(), dtype=np.int64)
    keys = keys[(keys >> 56) == _POSE_CHR]
    return np.sort(keys & _INDEX_MASK)


_table: list = [None, None, None]  # (estimate, its poses, their keyframe ids): the last one asked


def pose_table(estimate: gtsam.Values) -> tuple:
    """``extractPose2`` of ``estimate`` and its keyframe ids (pose_rows), kept for the last estimate
    asked: consensus reads its loop closures' and its odometry's rows at the same estimate."""
    if _table[0] is not estimate:
        _table[:] = [estimate, gtsam.utilities.extractPose2(estimate), pose_rows(estimate)]
    return _table[1], _table[2]


def se2_log_errors(xi: np.ndarray, xj: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Rows (x, y, theta): ``Pose2.Logmap(z^-1 * xi^-1 * xj)`` for each row, as GTSAM computes it."""
    ca, sa = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
    bx, by = ca * dx + sa * dy, -sa * dx + ca * dy  # xi^-1 xj, translation
    bt = xj[:, 2] - xi[:, 2]
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    ux, uy = bx - z[:, 0], by - z[:, 1]
    ex, ey = cz * ux + sz * uy, -sz * ux + cz * uy  # z^-1 (xi^-1 xj), translation
    et = bt - z[:, 2]
    cw, sw = np.cos(et), np.sin(et)
    w = np.arctan2(sw, cw)
    # Pose2::Logmap: v = w / det * R_pi/2 (R^T t - t), det = (c - 1)^2 + s^2; v = t when w ~ 0
    qx, qy = cw * ex + sw * ey - ex, -sw * ex + cw * ey - ey
    det = (cw - 1.0) ** 2 + sw ** 2
    small = np.abs(w) < 1e-10
    scale = np.where(small, 0.0, w / np.where(small, 1.0, det))
    vx = np.where(small, ex, -scale * qy)
    vy = np.where(small, ey, scale * qx)
    return np.stack([vx, vy, w], axis=1)


class _Rows:
    """A numpy array that grows by doubling: appending a row is amortised O(1) and the array so far
    is a view (rebuilding it from lists after each update's new loop closures was 4 s of
    City10000 + 1000 random's consensus run)."""

    def __init__(self, shape: tuple, dtype: type = float) -> None:
        self._data = np.zeros((16,) + shape, dtype=dtype)
        self._n = 0

    def append(self, row) -> None:
        if self._n == len(self._data):
            self._data = np.concatenate([self._data, np.zeros_like(self._data)])
        self._data[self._n] = row
        self._n += 1

    def view(self) -> np.ndarray:
        return self._data[:self._n]


class Residuals:
    """The loop closures a mode has put in the graph, and their chi^2 at an estimate (cached)."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.row_of: Dict[int, int] = {}
        self._source = _Rows((), np.int64)
        self._target = _Rows((), np.int64)
        self._z = _Rows((3,))  # SE(2): x, y, theta of each measurement
        self._info = _Rows((3, 3))
        self._factors: List[gtsam.NonlinearFactor] = []  # SE(3): native Gaussian factors
        self._cache_estimate = None  # held, so its id cannot be reused while cached
        self._cache_chi2 = np.zeros(0)

    def __len__(self) -> int:
        return len(self._source.view())

    def add(self, lc: LoopClosure) -> int:
        """Register a loop closure (idempotent); returns its row."""
        return self.add_edge(lc.index, lc.edge)

    def add_edge(self, index: int, e: Edge) -> int:
        """Register any between edge under ``index`` (idempotent; consensus keeps its odometry so);
        returns its row."""
        row = self.row_of.get(index)
        if row is not None:
            return row
        row = len(self)
        self.row_of[index] = row
        self._source.append(e.source)
        self._target.append(e.target)
        if self.dim == 2:
            self._z.append(np.array([e.measurement.x(), e.measurement.y(), e.measurement.theta()]))
            self._info.append(np.asarray(e.information, dtype=float))
        else:
            self._factors.append(between_factor(e, gaussian_noise(e.information), pose_key(e.source), pose_key(e.target)))
        self._cache_estimate = None
        return row

    def chi2(self, estimate: gtsam.Values) -> np.ndarray:
        """chi^2 = r^T Omega r of every registered loop closure (by row) at ``estimate``."""
        if estimate is self._cache_estimate and len(self._cache_chi2) == len(self):
            return self._cache_chi2
        if not len(self):
            out = np.zeros(0)
        elif self.dim == 2:
            out = self._chi2_se2(estimate)
        else:
            out = np.array([2.0 * f.error(estimate) for f in self._factors])
        self._cache_estimate, self._cache_chi2 = estimate, out
        return out

    def chi2_rows(self, estimate: gtsam.Values, rows: List[int]) -> np.ndarray:
        """chi^2 of some rows only: in SE(2) a slice of :meth:`chi2`, in SE(3) just those factors."""
        if not rows:
            return np.zeros(0)
        if self.dim == 2:
            return self.chi2(estimate)[rows]
        return np.array([2.0 * self._factors[r].error(estimate) for r in rows])

    def _chi2_se2(self, estimate: gtsam.Values) -> np.ndarray:
        source, target, z, info = self._source.view(), self._target.view(), self._z.view(), self._info.view()
        poses, ids = pose_table(estimate)
        rows_i = np.searchsorted(ids, source)
        rows_j = np.searchsorted(ids, target)
        if len(ids) != len(poses) or np.any(rows_i >= len(ids)) or np.any(rows_j >= len(ids)) \
                or np.any(ids[rows_i] != source) or np.any(ids[rows_j] != target):
            raise KeyError("a loop closure's keyframe is not in the estimate")
        r = se2_log_errors(poses[rows_i], poses[rows_j], z)
        return np.einsum("ni,nij,nj->n", r, info, r)
