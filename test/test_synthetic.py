"""The project's own synthetic worlds: deterministic, with ground truth, and solvable."""
from __future__ import annotations

import math
from typing import Dict

import gtsam
import numpy as np
import pytest

from robust_backend.datasets.base import Dataset, classify
from robust_backend.datasets.synthetic import GRID_SIGMA, SYNTHETIC_NAMES, generate, grid_world, honest_grid_world, ring_world
from robust_backend.core.edges import Pose, pose_vector, pose_xy


def rmse(estimate: Dict[int, Pose], truth: Dict[int, Pose]) -> float:
    return float(np.sqrt(np.mean([np.sum((pose_xy(estimate[i]) - pose_xy(truth[i])) ** 2) for i in truth])))


def batch_solve(ds: Dataset) -> Dict[int, Pose]:
    """Plain LM over all edges (no outliers), pose 0 fixed by a tight prior."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    for e in ds.edges:
        graph.add(gtsam.BetweenFactorPose2(e.source, e.target, e.measurement,
                                           gtsam.noiseModel.Gaussian.Information(e.information)))
    values = gtsam.Values()
    for i, p in ds.initial.items():
        values.insert(i, p)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return {i: result.atPose2(i) for i in ds.initial}


def residual(ds: Dataset, e) -> np.ndarray:
    """Tangent error of a measurement against ground truth (BetweenFactor's error)."""
    true_rel = ds.ground_truth[e.source].between(ds.ground_truth[e.target])
    return gtsam.Pose2.Logmap(e.measurement.between(true_rel))


def fingerprint(ds: Dataset) -> list:
    return [(e.source, e.target, e.kind, tuple(np.round(pose_vector(e.measurement), 12))) for e in ds.edges]


@pytest.fixture(scope="module", params=[0, 1, 2])
def ring(request) -> Dataset:
    return ring_world(seed=request.param)


@pytest.fixture(scope="module", params=[0, 1])
def grid(request) -> Dataset:
    return grid_world(seed=request.param)


def check_common(ds: Dataset) -> None:
    n = len(ds.ground_truth)
    assert ds.dim == 2 and ds.ground_truth_in_graph_frame
    assert ds.num_poses == n and set(ds.ground_truth) == set(range(n)) == set(ds.initial)
    assert ds.ground_truth[0].equals(gtsam.Pose2(), 0.0)
    assert ds.initial[0].equals(gtsam.Pose2(), 0.0)
    assert ds.false_loop_closures == []
    odometry = ds.odometry
    assert [(e.source, e.target) for e in odometry] == [(i, i + 1) for i in range(n - 1)]
    assert ds.edges[: n - 1] == odometry  # odometry first, loop closures after
    for e in ds.edges:
        assert e.kind is classify(e.source, e.target)
        assert e.information.shape == (3, 3) and np.all(np.linalg.eigvalsh(e.information) > 0)
    # initial = chained noisy odometry
    pose = gtsam.Pose2()
    for e in odometry:
        pose = pose.compose(e.measurement)
        assert pose.equals(ds.initial[e.target], 1e-9)


def test_ring_shape_and_loop_closures(ring: Dataset) -> None:
    check_common(ring)
    assert len(ring.ground_truth) == 434
    xy = np.array([pose_xy(p) for p in ring.ground_truth.values()])
    assert 140 <= np.ptp(xy[:, 0]) <= 160 and 140 <= np.ptp(xy[:, 1]) <= 160
    steps = [np.linalg.norm(pose_xy(ring.ground_truth[i]) - pose_xy(ring.ground_truth[i + 1])) for i in range(433)]
    assert set(np.round(steps, 6)) == {0.0, 1.0, round(math.sqrt(2), 6)}  # in-place turns, 1 m, sqrt(2) m
    lcs = ring.loop_closures
    assert [(e.source, e.target) for e in lcs] == [(408 + k, k) for k in range(26)]  # newer first
    for e in lcs:
        assert e.measurement.equals(gtsam.Pose2(), 0.0)  # exact identity revisits, as in Ring
        assert np.allclose(residual(ring, e), 0.0)
        np.testing.assert_allclose(np.diag(e.information), [100, 100, 131.312254])
    np.testing.assert_allclose(np.diag(ring.odometry[0].information), [400, 400, 131.312254])


def test_ring_odometry_within_noise_and_drift_large(ring: Dataset) -> None:
    errors = np.array([residual(ring, e) for e in ring.odometry])
    assert np.all(np.abs(errors[:, 0]) < 0.05 * 5) and np.all(np.abs(errors[:, 1]) < 0.005 * 5)
    assert np.all(np.abs(errors[:, 2]) < 0.0015 + 0.005 * 5)
    last = len(ring.ground_truth) - 1
    assert np.linalg.norm(pose_xy(ring.initial[last]) - pose_xy(ring.ground_truth[last])) > 10.0


def test_grid_shape_and_loop_closures(grid: Dataset) -> None:
    check_common(grid)
    assert 1000 <= len(grid.ground_truth) <= 1500
    assert 300 <= len(grid.loop_closures) <= 800
    for p in grid.ground_truth.values():  # on the unit grid, headings multiples of 90 degrees
        assert np.allclose(pose_xy(p), np.round(pose_xy(p)))
        assert abs(p.theta() / (math.pi / 2) - round(p.theta() / (math.pi / 2))) < 1e-9
    for i in range(len(grid.ground_truth) - 1):
        step = pose_xy(grid.ground_truth[i]).round() - pose_xy(grid.ground_truth[i + 1]).round()
        assert np.abs(step).sum() == 1
    sigma = math.sqrt(0.0005)
    for e in grid.edges:
        assert np.all(np.abs(residual(grid, e)) < 6 * sigma)
        np.testing.assert_allclose(np.diag(e.information), 44.72135955)
    for e in grid.loop_closures:
        assert e.source < e.target - 1
        gap = np.linalg.norm(pose_xy(grid.ground_truth[e.source]) - pose_xy(grid.ground_truth[e.target]))
        assert gap <= 1.0 + 1e-9


@pytest.mark.parametrize("make", [ring_world, grid_world])
def test_deterministic_per_seed(make) -> None:
    a, b, c = make(seed=5), make(seed=5), make(seed=6)
    assert fingerprint(a) == fingerprint(b)
    assert fingerprint(a) != fingerprint(c)
    assert all(a.ground_truth[i].equals(b.ground_truth[i], 0.0) for i in a.ground_truth)


def test_batch_optimum_far_below_odometry(ring: Dataset, grid: Dataset) -> None:
    for ds, factor in ((ring, 0.3), (grid, 0.2)):
        odometry_only = rmse(ds.initial, ds.ground_truth)
        optimum = rmse(batch_solve(ds), ds.ground_truth)
        assert optimum < factor * odometry_only, (ds.name, optimum, odometry_only)
    assert rmse(batch_solve(grid), grid.ground_truth) < 1.0


def test_generate_by_name() -> None:
    assert SYNTHETIC_NAMES == ("synthetic_ring", "synthetic_grid")
    for name in SYNTHETIC_NAMES:
        ds = generate(name, seed=3)
        assert ds.name == name
    assert fingerprint(generate("synthetic_grid", 3)) == fingerprint(grid_world(seed=3))
    with pytest.raises(ValueError):
        generate("manhattan")


def test_honest_grid_states_its_noise_and_scatters_only_the_share_asked():
    """honest_grid_world: every edge's information is 1 / noise variance; "biased" moves about a
    fifth of the loop closures by exactly 3 sd along x of their frame and nothing else; a wrong
    scatter name is a clear error."""
    plain, biased = honest_grid_world(seed=1), honest_grid_world(seed=1, scatter="biased")
    assert all(np.allclose(np.diag(e.information), 1.0 / GRID_SIGMA ** 2) for e in plain.edges)
    moved = [(a, b) for a, b in zip(plain.edges, biased.edges) if not a.measurement.equals(b.measurement, 0.0)]
    loops = sum(1 for e in plain.edges if e.source + 1 != e.target)
    assert 0.1 * loops < len(moved) < 0.3 * loops
    for a, b in moved:
        assert a.source + 1 != a.target  # a loop closure, never odometry
        step = a.measurement.between(b.measurement)
        assert step.x() == pytest.approx(3 * GRID_SIGMA) and abs(step.y()) < 1e-12 and abs(step.theta()) < 1e-12
    with pytest.raises(ValueError, match="scatter is none, heavy or biased"):
        honest_grid_world(scatter="wide")
