"""Outlier injection follows OUTLIERS.md (Vertigo's generator), with ``count`` = number of edges."""
from __future__ import annotations

import math
from collections import Counter
from typing import List

import gtsam
import numpy as np
import pytest

from robust_backend.datasets.base import Dataset, classify
from robust_backend.datasets.outliers import POLICIES, inject, normalize_policy
from robust_backend.datasets.synthetic import grid_world, ring_world
from robust_backend.core.edges import Edge, EdgeKind, pose_vector


@pytest.fixture(scope="module")
def ring() -> Dataset:
    return ring_world(seed=0)


def chain_3d(num_poses: int = 200, with_loop: bool = True) -> Dataset:
    """A straight 3D chain (plus one loop closure with a distinctive information)."""
    odo_info = np.diag([100.0, 100.0, 100.0, 10.0, 10.0, 10.0])
    step = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0]))
    edges = [Edge(i, i + 1, step, odo_info, EdgeKind.ODOMETRY) for i in range(num_poses - 1)]
    if with_loop:
        lc_info = np.diag([400.0, 400.0, 99.0, 10.0, 10.0, 10.0])
        edges.append(Edge(0, 5, gtsam.Pose3(gtsam.Rot3(), np.array([5.0, 0, 0])), lc_info, EdgeKind.LOOP_CLOSURE))
    return Dataset(name="chain3d", dim=3, edges=edges)


def outliers(ds: Dataset) -> List[Edge]:
    return [ds.edges[i] for i in ds.false_loop_closures]


def signature(ds: Dataset) -> list:
    return [(e.source, e.target, tuple(np.round(pose_vector(e.measurement), 12))) for e in outliers(ds)]


def test_policies_and_aliases() -> None:
    assert POLICIES == ("random", "local", "group", "localgroup")
    for alias in ("local_group", "local-group", "LocalGroup", "localgroup"):
        assert normalize_policy(alias) == "localgroup"
    with pytest.raises(ValueError):
        normalize_policy("clustered")


@pytest.mark.parametrize("policy", ["random", "local", "group", "localgroup", "local_group"])
def test_count_is_edges_appended_after_all_originals(ring: Dataset, policy: str) -> None:
    out = inject(ring, 100, policy=policy, group_size=10, seed=3)
    n = len(ring.edges)
    assert len(out.edges) == n + 100
    assert out.false_loop_closures == list(range(n, n + 100))
    assert out.edges[:n] == ring.edges  # originals first, in order, unchanged
    assert len(out.loop_closures) == len(ring.loop_closures) + 100
    assert all(e.stamp == 0.0 for e in outliers(out))


@pytest.mark.parametrize("policy", POLICIES)
def test_no_outlier_looks_like_odometry_and_ids_in_range(ring: Dataset, policy: str) -> None:
    out = inject(ring, 500, policy=policy, group_size=10, seed=1)
    num_poses = ring.num_poses
    for e in outliers(out):
        assert e.kind is EdgeKind.LOOP_CLOSURE and classify(e.source, e.target) is EdgeKind.LOOP_CLOSURE
        assert e.target >= e.source + 2  # ordered v1 < v2, never neighbours
        assert 0 <= e.source and e.target <= num_poses - 1


def test_local_span_between_2_and_20_with_span_2_twice_as_likely() -> None:
    ds = grid_world(seed=0, num_poses=600)
    out = inject(ds, 4000, policy="local", seed=5)
    spans = Counter(e.target - e.source for e in outliers(out))
    assert min(spans) == 2 and max(spans) == 20
    others = np.mean([spans[s] for s in range(3, 21)])
    assert 1.6 < spans[2] / others < 2.5  # v2 = v1 + 1 is moved to v1 + 2


def test_random_spans_reach_across_the_graph(ring: Dataset) -> None:
    out = inject(ring, 200, policy="random", seed=0)
    spans = [e.target - e.source for e in outliers(out)]
    assert max(spans) > ring.num_poses // 2
    assert min(spans) >= 2


@pytest.mark.parametrize("policy", ["group", "localgroup"])
def test_groups_share_measurement_and_shift_by_one(ring: Dataset, policy: str) -> None:
    out = inject(ring, 120, policy=policy, group_size=12, seed=7)
    edges = outliers(out)
    assert len(edges) == 120
    measurements = []
    for g in range(10):
        group = edges[12 * g: 12 * (g + 1)]
        first = group[0]
        for k, e in enumerate(group):
            assert (e.source, e.target) == (first.source + k, first.target + k)
            assert e.measurement.equals(first.measurement, 0.0)
        if policy == "localgroup":
            assert 2 <= first.target - first.source <= 20
        assert group[-1].target <= ring.num_poses - 1
        measurements.append(pose_vector(first.measurement))
    assert len({tuple(m) for m in measurements}) == 10  # one draw per group


def test_group_count_must_be_a_multiple(ring: Dataset) -> None:
    with pytest.raises(ValueError):
        inject(ring, 105, policy="group", group_size=10)
    assert len(inject(ring, 105, policy="random", group_size=10).false_loop_closures) == 105


def test_bad_arguments(ring: Dataset) -> None:
    with pytest.raises(ValueError):
        inject(ring, -1)
    with pytest.raises(ValueError):
        inject(ring, 10, policy="nope")
    with pytest.raises(ValueError):
        inject(ring, 10, information=np.eye(6))  # 2D needs 3x3
    with pytest.raises(ValueError):
        inject(ring, 10, information=-np.eye(3))
    tiny = Dataset("tiny", 2, [Edge(0, 1, gtsam.Pose2(), np.eye(3), EdgeKind.ODOMETRY),
                               Edge(1, 2, gtsam.Pose2(), np.eye(3), EdgeKind.ODOMETRY)])
    # 3 poses, G = 1: M = 1, the only pair (0, 1) is moved to (0, 2)
    assert {(e.source, e.target) for e in outliers(inject(tiny, 5, information=np.eye(3)))} == {(0, 2)}
    with pytest.raises(ValueError):  # G = 2: M = 0, no admissible pair
        inject(tiny, 2, policy="group", group_size=2, information=np.eye(3))
    assert inject(ring, 0).edges == ring.edges


def test_seed_determinism(ring: Dataset) -> None:
    for policy in POLICIES:
        a = inject(ring, 100, policy=policy, seed=11)
        b = inject(ring, 100, policy=policy, seed=11)
        c = inject(ring, 100, policy=policy, seed=12)
        assert signature(a) == signature(b)
        assert signature(a) != signature(c)


def test_input_untouched(ring: Dataset) -> None:
    edges_before = list(ring.edges)
    flc_before = list(ring.false_loop_closures)
    out = inject(ring, 50, seed=2)
    assert ring.edges == edges_before and ring.false_loop_closures == flc_before
    assert out.edges is not ring.edges
    out.edges.append(out.edges[0])
    out.initial[0] = gtsam.Pose2(9, 9, 0)
    assert len(ring.edges) == len(edges_before)
    assert ring.initial[0].equals(gtsam.Pose2(), 0.0)


def test_injecting_twice_accumulates_markers(ring: Dataset) -> None:
    once = inject(ring, 30, seed=1)
    twice = inject(once, 20, policy="local", seed=2)
    n = len(ring.edges)
    assert twice.false_loop_closures == list(range(n, n + 50))


def test_information_defaults_to_first_loop_closure(ring: Dataset) -> None:
    first_lc = ring.loop_closures[0].information
    odo = ring.odometry[0].information
    assert not np.allclose(first_lc, odo)  # the test means something
    out = inject(ring, 20, seed=0)
    for e in outliers(out):
        np.testing.assert_array_equal(e.information, first_lc)
    given = np.diag([1.0, 2.0, 3.0])
    for e in outliers(inject(ring, 20, seed=0, information=given)):
        np.testing.assert_array_equal(e.information, given)
    for e in outliers(inject(ring, 5, seed=0, information=np.float64(42.7))):
        np.testing.assert_array_equal(e.information, 42.7 * np.eye(3))
    ds3 = chain_3d()
    for e in outliers(inject(ds3, 10, seed=0)):
        np.testing.assert_array_equal(e.information, ds3.edges[-1].information)


def test_no_loop_closure_and_no_information_is_an_error() -> None:
    with pytest.raises(ValueError):
        inject(chain_3d(with_loop=False), 10)
    assert len(inject(chain_3d(with_loop=False), 10, information=np.eye(6)).false_loop_closures) == 10


def test_perfect_gives_identity_with_the_same_pairs(ring: Dataset) -> None:
    for ds in (ring, chain_3d()):
        noisy = inject(ds, 40, policy="localgroup", group_size=4, seed=9)
        perfect = inject(ds, 40, policy="localgroup", group_size=4, seed=9, perfect=True)
        identity = gtsam.Pose2() if ds.dim == 2 else gtsam.Pose3()
        assert all(e.measurement.equals(identity, 0.0) for e in outliers(perfect))
        assert [(e.source, e.target) for e in outliers(noisy)] == [(e.source, e.target) for e in outliers(perfect)]
        assert not all(e.measurement.equals(identity, 1e-9) for e in outliers(noisy))


def test_2d_measurement_statistics(ring: Dataset) -> None:
    out = inject(ring, 3000, seed=4)
    v = np.array([pose_vector(e.measurement) for e in outliers(out)])
    assert np.allclose(v[:, :2].std(axis=0), 0.3, rtol=0.1)
    assert np.allclose(v[:, 2].std(), math.radians(10), rtol=0.1)
    assert np.all(np.abs(v.mean(axis=0)) < 0.03)


def test_3d_outliers_are_small_rotations_not_the_quaternion_bug() -> None:
    out = inject(chain_3d(), 2000, seed=6)
    edges = outliers(out)
    assert all(isinstance(e.measurement, gtsam.Pose3) for e in edges)
    angles = np.array([np.linalg.norm(gtsam.Rot3.Logmap(e.measurement.rotation())) for e in edges])
    assert np.mean(angles < math.radians(60)) > 0.995
    assert 0.2 < np.median(angles) < 0.4  # ~ 10 deg per axis -> ~ 0.27 rad; the bug gives ~ pi
    xyz = np.array([np.asarray(e.measurement.translation()) for e in edges])
    assert np.allclose(xyz.std(axis=0), 0.3, rtol=0.1)
    rpy = np.array([e.measurement.rotation().rpy() for e in edges])
    assert np.allclose(rpy.std(axis=0), math.radians(10), rtol=0.1)
