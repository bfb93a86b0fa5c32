"""evaluation/metrics.py: the trajectory statistics after the rigid alignment of the real sets."""
from __future__ import annotations

import math

import gtsam
import pytest

from robust_backend.evaluation.metrics import ate_statistics, position_rmse


def test_ate_statistics_after_alignment_rmse_mean_and_median():
    """A square whose corners moved radially (out by 1 m on one diagonal, in by 3 m on the other:
    centroid and heading unchanged, so the alignment cannot take any of it away), then seen in
    another frame: the errors are 1, 1, 3, 3 m whatever that frame is."""
    truth = {0: gtsam.Pose2(10, 10, 0), 1: gtsam.Pose2(-10, 10, 0), 2: gtsam.Pose2(-10, -10, 0), 3: gtsam.Pose2(10, -10, 0)}
    moved = {}
    for k, p in truth.items():
        r = math.hypot(p.x(), p.y())
        scale = (r + (1.0 if k % 2 == 0 else -3.0)) / r
        moved[k] = gtsam.Pose2(p.x() * scale, p.y() * scale, 0)
    frame = gtsam.Pose2(5.0, -2.0, 0.7)
    estimate = {k: frame.compose(p) for k, p in moved.items()}
    stats = ate_statistics(estimate, truth)
    assert stats["rmse_m"] == pytest.approx(math.sqrt(5.0), abs=1e-6)
    assert stats["mean_m"] == pytest.approx(2.0, abs=1e-6)
    assert stats["median_m"] == pytest.approx(2.0, abs=1e-6)
    assert position_rmse(estimate, truth, align=True) == pytest.approx(math.sqrt(5.0), abs=1e-6)
    assert position_rmse(estimate, truth, align=False) > 5.0  # unaligned, the frame counts


def test_ate_statistics_without_shared_keyframes_are_nan():
    stats = ate_statistics({0: gtsam.Pose2()}, {1: gtsam.Pose2()})
    assert all(math.isnan(v) for v in stats.values())


def test_a_3d_position_error_counts_z():
    """Sphere2500's errors are mostly out of the xy plane: a 3D set is scored on x, y and z."""
    truth = {k: gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(k, 0, 0)) for k in range(4)}
    lifted = {k: gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(k, 0, 2.0 if k % 2 else 0.0)) for k in range(4)}
    assert position_rmse(lifted, truth) == pytest.approx(math.sqrt(2.0))
    aligned = ate_statistics(lifted, truth)["rmse_m"]  # no rigid motion removes an up-down zigzag
    assert 0.8 < aligned < math.sqrt(2.0)  # an xy-only error would be 0
