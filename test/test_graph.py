"""The incremental graph: validation of bad edges, deterministic grouping, loop closures in
either direction, and that `gauss` reaches the batch optimum on a small square world."""
import math

import gtsam
import numpy as np
import pytest

from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.core.graph import Backend, BackendSettings, EdgeRejected
from robust_backend.robust import make_mode

INFO2 = np.diag([100.0, 100.0, 400.0])


def square_world(laps=3, side=10, noise=0.02, seed=0, backwards=False):
    """A robot driving laps around a square: odometry plus a loop closure at every revisit."""
    rng = np.random.default_rng(seed)
    truth = [gtsam.Pose2()]
    step = gtsam.Pose2(1.0, 0.0, 0.0)
    turn = gtsam.Pose2(1.0, 0.0, math.pi / 2)
    n = laps * 4 * side
    for k in range(1, n + 1):
        truth.append(truth[-1].compose(turn if k % side == 0 else step))
    edges = []
    for k in range(n):
        z = truth[k].between(truth[k + 1])
        z = z.compose(gtsam.Pose2(*rng.normal(0, [noise, noise, noise / 2])))
        edges.append(Edge(k, k + 1, z, INFO2, EdgeKind.ODOMETRY))
        newer = k + 1
        older = newer - 4 * side
        if older >= 0:
            a, b = (newer, older) if backwards else (older, newer)
            edges.append(Edge(a, b, truth[a].between(truth[b]), INFO2, EdgeKind.LOOP_CLOSURE))
    return edges, {i: p for i, p in enumerate(truth)}


def backend(update_every=5, mode="gauss"):
    return Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=update_every))


def rmse(poses, truth):
    return math.sqrt(np.mean([(poses[k].x() - truth[k].x()) ** 2 + (poses[k].y() - truth[k].y()) ** 2 for k in poses]))


def batch_optimum(edges):
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(gtsam.symbol("x", 0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)))
    values = gtsam.Values()
    values.insert(gtsam.symbol("x", 0), gtsam.Pose2())
    for e in edges:
        graph.add(gtsam.BetweenFactorPose2(gtsam.symbol("x", e.source), gtsam.symbol("x", e.target), e.measurement,
                                           gtsam.noiseModel.Gaussian.Information(e.information)))
        if e.kind is EdgeKind.ODOMETRY:
            values.insert(gtsam.symbol("x", e.target), values.atPose2(gtsam.symbol("x", e.source)).compose(e.measurement))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return {k: result.atPose2(gtsam.symbol("x", k)) for k in range(len([e for e in edges if e.kind is EdgeKind.ODOMETRY]) + 1)}


@pytest.mark.parametrize("backwards", [False, True])
def test_gauss_reaches_batch_optimum_in_either_direction(backwards):
    edges, truth = square_world(backwards=backwards)
    b = backend()
    b.run(edges)
    poses = b.poses()
    assert len(poses) == len(truth)
    best = batch_optimum(edges)
    assert abs(rmse(poses, truth) - rmse(best, truth)) < 1e-3
    assert all(d.accepted for d in b.decisions.values())
    assert len(b.decisions) == 81


class Overshooting(Backend):
    """A Backend whose first final pass is made from a scrambled estimate (every heading off by up
    to 0.6 rad): a Gauss-Newton step that lands worse than where it started, as undamped
    Gauss-Newton does far from the optimum."""

    shots = 1
    _in_passes = False

    def _converge(self, interrupted=None):
        self._in_passes = True
        try:
            return super()._converge(interrupted)
        finally:
            self._in_passes = False

    def _rebuild(self, factors, estimate, lc_factor_indices, cholesky_only=False):
        if self._in_passes and self.shots:
            self.shots -= 1
            rng = np.random.default_rng(3)
            scrambled = gtsam.Values(estimate)
            for k in self.keyframe_ordinal:
                key = gtsam.symbol("x", k)
                if k and scrambled.exists(key):
                    scrambled.update(key, scrambled.atPose2(key).compose(gtsam.Pose2(0, 0, rng.uniform(-0.6, 0.6))))
            estimate = scrambled
        return super()._rebuild(factors, estimate, lc_factor_indices, cholesky_only)


def test_a_final_pass_that_raises_the_objective_is_redone_by_levenberg_marquardt(caplog):
    """Issue 20.6: a final pass whose objective is higher than before it is undone and replaced by
    Levenberg-Marquardt from where it started (then the passes go on): the batch optimum all the
    same, where the plain passes would have kept the worse step and crept back from it."""
    edges, truth = square_world()
    plain = backend()
    plain.run(edges)
    b = Overshooting(make_mode("gauss", 2), BackendSettings(dim=2, update_every=5))
    with caplog.at_level("INFO", logger="robust_backend.core.graph"):
        b.run(edges)
    assert b.shots == 0 and any("raised the objective" in r.getMessage() for r in caplog.records)
    assert not b.faults
    assert b.objective() == pytest.approx(plain.objective(), rel=1e-6)
    poses, best = b.poses(), plain.poses()
    assert max(math.hypot(poses[k].x() - best[k].x(), poses[k].y() - best[k].y()) for k in best) < 1e-3


def test_grouping_is_deterministic_whatever_the_driving():
    """Stepping after every edge (live) or only at the end (flush) folds the same groups."""
    edges, _ = square_world()
    live = backend()
    live.run(edges)
    offline = backend()
    for e in edges:
        offline.submit(e)
    offline.flush()
    assert live.updates == offline.updates == math.ceil(120 / 5)
    for k, p in live.poses().items():
        assert offline.poses()[k].equals(p, 1e-9)


def test_a_group_waits_for_its_loop_closures():
    edges, _ = square_world()
    b = backend(update_every=5)
    for e in edges[:10]:  # odometry up to keyframe 10 -> groups 0 and 1 queued, none complete yet beyond 0
        b.submit(e)
    assert b.complete_groups() == 1
    assert b.step() is not None and b.step() is None


def odo(i, j, x=1.0):
    return Edge(i, j, gtsam.Pose2(x, 0, 0), INFO2, EdgeKind.ODOMETRY)


def lc(i, j, info=INFO2, pose=None):
    return Edge(i, j, pose or gtsam.Pose2(0, 0, 0), info, EdgeKind.LOOP_CLOSURE)


@pytest.mark.parametrize("edge, reason", [
    (lc(3, 0, pose=gtsam.Pose2(float("nan"), 0, 0)), "not_finite"),
    (lc(3, 0, info=np.diag([1.0, -1.0, 1.0])), "not_positive_definite"),
    (lc(3, 0, info=np.array([[1.0, 2, 0], [0, 1, 0], [0, 0, 1]])), "not_positive_definite"),
    (lc(3, 3), "self_loop"),
    (lc(3, 9), "future_keyframe"),
    (lc(3, -1), "unknown_keyframe"),
    (odo(7, 8), "future_keyframe"),
    (odo(-5, -4), "unknown_keyframe"),
    (odo(0, 1), "duplicate"),
    (Edge(3, 0, gtsam.Pose3(), np.eye(6), EdgeKind.LOOP_CLOSURE), "wrong_dimension"),
    (lc(3, 0, info=np.eye(6)), "wrong_dimension"),
])
def test_bad_edges_are_refused_counted_and_leave_the_graph_alone(edge, reason):
    good = [odo(0, 1), odo(1, 2), odo(2, 3), lc(3, 0, pose=gtsam.Pose2(-3, 0, 0))]
    clean = backend(update_every=1)
    clean.run(good)
    b = backend(update_every=1)
    b.run(good[:3])
    with pytest.raises(EdgeRejected) as err:
        b.submit(edge)
    assert err.value.reason == reason
    assert b.rejected[reason] == 1
    b.run(good[3:])
    assert len(b.decisions) == 1
    for k, p in clean.poses().items():
        assert b.poses()[k].equals(p, 1e-9)


def test_out_of_order_stamp_is_refused():
    b = backend(update_every=1)
    b.submit(Edge(0, 1, gtsam.Pose2(1, 0, 0), INFO2, EdgeKind.ODOMETRY, stamp=2.0))
    with pytest.raises(EdgeRejected) as err:
        b.submit(Edge(1, 2, gtsam.Pose2(1, 0, 0), INFO2, EdgeKind.ODOMETRY, stamp=1.0))
    assert err.value.reason == "out_of_order_stamp"


def test_odometry_must_extend_the_chain_from_its_head():
    """Odometry is trusted (no mode judges it): a second odometry edge between two keyframes, or one
    branching off an older keyframe, is refused as not_chain and the chain goes on from its head.
    (A dead end stamped far ahead is held by the live layer first: test_live.py.)"""
    b = backend(update_every=1)
    for k in range(4):
        b.submit(Edge(k, k + 1, gtsam.Pose2(1, 0, 0), INFO2, EdgeKind.ODOMETRY, stamp=float(k + 1)))
    for bad in (Edge(1, 2, gtsam.Pose2(1, 0.5, 0.2), INFO2, EdgeKind.ODOMETRY, stamp=2.0),
                Edge(2, 900, gtsam.Pose2(1, 0, 0), INFO2, EdgeKind.ODOMETRY, stamp=3.0)):
        with pytest.raises(EdgeRejected) as err:
            b.submit(bad)
        assert err.value.reason == "not_chain"
    for k in range(4, 6):
        b.submit(Edge(k, k + 1, gtsam.Pose2(1, 0, 0), INFO2, EdgeKind.ODOMETRY, stamp=float(k + 1)))
    b.flush()
    assert b.rejected == {"not_chain": 2} and sorted(b.poses()) == list(range(7))
    assert b.poses()[6].x() == pytest.approx(6.0, abs=1e-6)


def test_unknown_mode_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown robust mode 'nope'"):
        make_mode("nope", 2)
