"""RRR (robust_backend/robust/rrr.py) on real GTSAM: its chi2 bounds, its clusters, its two tests,
and its decisions on the live iSAM2 graph (accepted links added, revoked links removed)."""
from __future__ import annotations

import logging
import math

import gtsam
import numpy as np
import pytest

from square_world import square_laps
from robust_backend.datasets.base import Dataset, classify
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.core import final_restart
from robust_backend.core.graph import Backend, BackendSettings
from robust_backend.robust import State, make_mode
from robust_backend.robust import chi2, rrr, rrr_chain
from robust_backend.robust.base import LoopClosure

SIDE = 10  # poses per side of a square lap
ODO_NOISE = (0.005, 0.005, 0.002)
INFO = np.diag([1 / 0.01 ** 2, 1 / 0.01 ** 2, 1 / 0.004 ** 2])  # the noise, over-estimated twice


# ------------------------------------------------------------------------------ a small world
def _truth(n: int):
    return square_laps(n, SIDE)


def world(n: int, true_pairs, false_pairs, offset: gtsam.Pose2, seed: int = 0) -> Dataset:
    """Square laps of 40 poses; true loop closures measured with noise, false ones as the true
    relative pose composed with ``offset`` (a consistent group when they are neighbours)."""
    rng = np.random.default_rng(seed)
    truth = _truth(n)

    def noisy(rel):
        return rel.compose(gtsam.Pose2(*(rng.normal(0.0, 1.0, 3) * np.asarray(ODO_NOISE))))

    edges = [Edge(k, k + 1, noisy(truth[k].between(truth[k + 1])), INFO.copy(), classify(k, k + 1)) for k in range(n - 1)]
    edges += [Edge(a, b, noisy(truth[a].between(truth[b])), INFO.copy(), classify(a, b)) for a, b in true_pairs]
    false = list(range(len(edges), len(edges) + len(false_pairs)))
    edges += [Edge(a, b, truth[a].between(truth[b]).compose(offset), INFO.copy(), classify(a, b)) for a, b in false_pairs]
    return Dataset("rrr_world", 2, edges, ground_truth=dict(enumerate(truth)), false_loop_closures=false)


def run(ds: Dataset, params, update_every: int = 4):
    stream = robot_stream(ds)
    backend = Backend(make_mode("rrr", 2, params), BackendSettings(dim=2, update_every=update_every))
    reports = backend.run(stream.edges)
    return backend, stream.false_loop_closure_ordinals, reports


def lc_factor_keys(backend: Backend):
    """Key pairs of every loop-closure factor in iSAM2's graph (odometry: consecutive ids)."""
    graph = backend.isam.getFactorsUnsafe()
    out = []
    for i in range(graph.size()):
        if not graph.exists(i):
            continue
        keys = list(graph.at(i).keys())
        if len(keys) == 2:
            a, b = (gtsam.Symbol(k).index() for k in keys)
            if abs(a - b) != 1:
                out.append((a, b))
    return out


A = [(40 + i, i) for i in range(8)]  # second lap closes to the first
B = [(80 + i, i) for i in range(8)]  # third lap closes to the first
F = [(70 + i, 12 + i) for i in range(5)]  # a consistent group 1.2 m off the truth


# ------------------------------------------------------------------------------ chi2 bounds
@pytest.mark.parametrize("p, dof, expected", [
    (0.95, 1, 3.841459), (0.95, 2, 5.991465), (0.95, 3, 7.814728), (0.95, 5, 11.070498),
    (0.95, 10, 18.307038), (0.95, 100, 124.342113), (0.99, 5, 15.086272), (0.5, 1, 0.454936),
])
def test_chi2_quantile_matches_the_tables(p, dof, expected):
    assert chi2.chi2_quantile(p, dof) == pytest.approx(expected, abs=2e-6)


@pytest.mark.parametrize("p", [0.5, 0.9, 0.95, 0.999])
def test_chi2_quantile_two_dof_closed_form(p):
    assert chi2.chi2_quantile(p, 2) == pytest.approx(-2.0 * math.log(1.0 - p), rel=1e-9)


@pytest.mark.parametrize("dof", [999, 1001, 5000, 40000])
def test_chi2_quantile_large_dof_inverts_the_exact_cdf(dof):
    # above WILSON_HILFERTY_DOF the approximation is used; the exact CDF must still give back p
    assert chi2.chi2_cdf(chi2.chi2_quantile(0.95, dof), dof) == pytest.approx(0.95, abs=1e-4)
    assert chi2.chi2_quantile(0.95, dof) > dof


def test_chi2_quantile_refuses_nonsense():
    for p, dof in [(0.0, 3), (1.0, 3), (0.95, 0)]:
        with pytest.raises(ValueError):
            chi2.chi2_quantile(p, dof)


# ------------------------------------------------------------------------------ the window
def test_window_derived_from_the_two_rates_as_rrr_documents():
    # RRR doc: clustering threshold = 10 * odometry_rate / loop_closure_rate (5 Hz, 1 Hz -> 50)
    assert rrr.cluster_window(5.0, 1.0) == 50
    assert rrr.cluster_window(10.0, 2.0) == 50
    assert rrr.cluster_window(0.0, 1.0) == 0
    assert make_mode("rrr", 2).window == 50  # defaults: Table II's rates for the real datasets
    assert make_mode("rrr", 2, {"rrr.odometry_rate": 0}).window == 0
    assert make_mode("rrr", 2, {"rrr.odometry_rate": 2, "rrr.place_recognition_rate": 0.5}).window == 40
    assert make_mode("rrr", 2, {"rrr.cluster_window": 7, "rrr.odometry_rate": 0}).window == 7  # explicit wins


@pytest.mark.parametrize("params", [
    {"rrr.place_recognition_rate": 0}, {"rrr.odometry_rate": -1}, {"rrr.chi2_quantile": 1.0},
    {"rrr.cluster_window": 2.5}, {"rrr.max_solves_per_update": 0}, {"rrr.windw": 3},
    {"rrr.joint_test": "maybe"}, {"rrr.final_restart": "maybe"}, {"rrr.intra_drops": -1}, {"rrr.intra_worker": "maybe"},
])
def test_bad_parameters_are_refused(params):
    with pytest.raises(ValueError):
        make_mode("rrr", 2, params)


def test_rate_zero_makes_every_loop_closure_its_own_cluster():
    ds = world(90, A + B, [], gtsam.Pose2())
    backend, _, _ = run(ds, {"rrr.odometry_rate": 0})
    clusters = backend.mode.clusters
    assert len(clusters) == len(A) + len(B)
    assert all(len(c.members) == 1 for c in clusters)


def test_clusters_by_window():
    ds = world(90, A + B + [(60, 25)], [], gtsam.Pose2())
    backend, _, _ = run(ds, {"rrr.cluster_window": 3})
    mode = backend.mode
    members = sorted(sorted(c.members) for c in mode.clusters)
    # A (indices 0-7) and B (8-15) are each one cluster; (60, 25) is far from both in time
    assert members == [list(range(0, 8)), [8], list(range(9, 17))] or \
        members == [list(range(0, 8)), list(range(8, 16)), [16]]
    by_pair = {(lc.edge.source, lc.edge.target): i for i, lc in backend.loop_closures.items()}
    assert mode.cluster_of(by_pair[(40, 0)]) == mode.cluster_of(by_pair[(47, 7)])
    assert mode.cluster_of(by_pair[(40, 0)]) != mode.cluster_of(by_pair[(80, 0)])
    assert mode.cluster_of(by_pair[(60, 25)]) not in (mode.cluster_of(by_pair[(40, 0)]), mode.cluster_of(by_pair[(80, 0)]))


# ------------------------------------------------------------------------------ the tests
def test_grossly_false_cluster_fails_the_intra_test():
    # identity-like measurements between places ~10 m apart: odometry cannot bend that far
    ds = world(90, A + B, [(60 + i, 12 + i) for i in range(5)], gtsam.Pose2(-8.0, 3.0, 1.0))
    backend, false, _ = run(ds, {"rrr.cluster_window": 3})
    mode = backend.mode
    dead = [c for c in mode.clusters if c.state is rrr.ClusterState.DEAD]
    assert [sorted(c.members) for c in dead] == [sorted(false)]
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false)
        assert backend.in_graph(index) == (index not in false)


@pytest.mark.parametrize("drops", [0, 2])
def test_intra_drops_keeps_the_true_links_of_a_cluster_a_gross_outlier_joined(drops):
    # one grossly false link (45 -> 3, 10 m off) falls in the window of the true cluster A: RRR
    # (rrr.intra_drops 0) fails A's intra test on the total chi2 and rejects all nine links; with
    # drops the worst link is dropped and the other eight pass the test again
    ds = world(90, A + B, [(45, 3)], gtsam.Pose2(-8.0, 3.0, 1.0))
    backend, false, _ = run(ds, {"rrr.cluster_window": 3, "rrr.intra_drops": drops})
    mode = backend.mode
    [joined] = {mode.cluster_of(i) for i in false}
    assert len(mode.clusters[joined].members) == len(A) + 1
    for index, decision in backend.decisions.items():
        in_a = mode.cluster_of(index) == joined
        expected = index not in false and (drops > 0 or not in_a)
        assert decision.accepted == expected, (drops, index)


def test_false_cluster_that_passes_intra_is_rejected_by_the_inter_cluster_test():
    ds = world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))
    backend, false, _ = run(ds, {"rrr.cluster_window": 3})
    mode = backend.mode
    by_cluster = {c.id: c for c in mode.clusters}
    [fc] = {mode.cluster_of(i) for i in false}
    # it survived the intra test (it is self-consistent: most of its links pass) ...
    assert len(by_cluster[fc].good) >= len(F) - 1
    # ... but not the joint test with the true clusters, which are accepted
    assert by_cluster[fc].state is rrr.ClusterState.REJECTED
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false), index
        assert mode.state_of(index) is decision.state
    assert sorted(lc_factor_keys(backend)) == sorted(A + B)
    assert position_rmse(backend.poses(), ds.ground_truth) < 0.1


def test_the_same_cluster_is_accepted_when_nothing_contradicts_it():
    # the control for the test above: the offset is too small to be told from the truth
    ds = world(110, A + B, F, gtsam.Pose2(0.05, 0.02, 0.002))
    backend, _, _ = run(ds, {"rrr.cluster_window": 3})
    assert all(d.accepted for d in backend.decisions.values())
    assert len(lc_factor_keys(backend)) == len(A) + len(B) + len(F)


def test_revoked_cluster_is_removed_from_the_isam2_graph():
    # a single false link arrives first and is accepted (nothing contradicts it yet); then a
    # 20-link true cluster over the same stretch contradicts it: it is revoked and its factor
    # leaves iSAM2 (factor removal), the true cluster goes in
    false_link = [(44, 2)]
    true = [(50 + i, 10 + i) for i in range(20)]
    ds = world(75, true, false_link, gtsam.Pose2(0.9, 0.45, 0.0))
    backend, false, reports = run(ds, {"rrr.cluster_window": 3})
    mode = backend.mode
    [bad] = false
    assert mode.stats["revoked"] == 1
    assert sum(r.loop_closures_removed for r in reports) == 1
    assert backend.decisions[bad].state is State.REJECTED and not backend.in_graph(bad)
    assert mode.clusters[mode.cluster_of(bad)].state is rrr.ClusterState.REJECTED
    assert (44, 2) not in lc_factor_keys(backend)
    assert sorted(lc_factor_keys(backend)) == sorted(true)
    assert all(backend.decisions[i].accepted for i in backend.loop_closures if i != bad)
    assert position_rmse(backend.poses(), ds.ground_truth) < 0.1


@pytest.mark.parametrize("restart", [True, False, "false"])
def test_flush_solves_rrr_graph_again_from_odometry_unless_told_not_to(restart):
    """rrr.final_restart (default true): at the flush the final graph is also solved from the
    odometry guess, as the published batch RRR solves it, and the lower error is kept."""
    false_link = [(44, 2)]
    true = [(50 + i, 10 + i) for i in range(20)]
    ds = world(75, true, false_link, gtsam.Pose2(0.9, 0.45, 0.0))
    params = {"rrr.cluster_window": 3} if restart is True else {"rrr.cluster_window": 3, "rrr.final_restart": restart}
    backend, _, _ = run(ds, params)
    assert backend.mode.stats["revoked"] == 1  # the estimate was bent and straightened on the way
    if restart is True:
        kept, from_odometry = backend.restart_objective
        assert backend.objective() == pytest.approx(min(kept, from_odometry), rel=1e-9)
    else:
        assert backend.restart_objective is None
    assert position_rmse(backend.poses(), ds.ground_truth) < 0.1


def test_the_false_link_was_in_the_graph_before_it_was_revoked():
    false_link = [(44, 2)]
    true = [(50 + i, 10 + i) for i in range(20)]
    ds = world(75, true, false_link, gtsam.Pose2(0.9, 0.45, 0.0))
    stream = robot_stream(ds)
    backend = Backend(make_mode("rrr", 2, {"rrr.cluster_window": 3}), BackendSettings(dim=2, update_every=4))
    seen_in_graph = False
    for edge in stream.edges:
        backend.submit(edge)
        while backend.step() is not None:
            if 0 in backend.loop_closures and backend.in_graph(0):
                seen_in_graph = True
                assert (44, 2) in lc_factor_keys(backend)
                assert backend.decisions[0].state is State.ACCEPTED
    backend.flush()
    assert seen_in_graph
    assert not backend.in_graph(0) and (44, 2) not in lc_factor_keys(backend)


def test_state_and_cluster_per_loop_closure_while_streaming():
    ds = world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))
    stream = robot_stream(ds)
    backend = Backend(make_mode("rrr", 2, {"rrr.cluster_window": 3}), BackendSettings(dim=2, update_every=4))
    mode = backend.mode
    seen_pending_in_cluster = False
    for edge in stream.edges:
        backend.submit(edge)
        while backend.step() is not None:
            for index in backend.loop_closures:
                state, cluster = mode.state_of(index), mode.cluster_of(index)
                if cluster >= 0 and state is State.PENDING:
                    seen_pending_in_cluster = True
                    assert not backend.in_graph(index)
                if state is State.ACCEPTED:
                    assert backend.in_graph(index) and cluster >= 0
                assert backend.decisions[index].state is state or \
                    (state is State.ACCEPTED and backend.decisions[index].state is State.PENDING)
    backend.flush()
    assert seen_pending_in_cluster  # a cluster waits for its window before it is tested
    assert all(mode.cluster_of(i) >= 0 and mode.state_of(i) is not State.PENDING for i in backend.loop_closures)


def test_work_per_update_is_bounded():
    # rate 0: 16 singleton clusters arrive; at most 1 intra test and 1 joint solve per update
    ds = world(90, A + B, [], gtsam.Pose2())
    params = {"rrr.odometry_rate": 0, "rrr.max_clusters_per_update": 1, "rrr.max_solves_per_update": 1}
    stream = robot_stream(ds)
    backend = Backend(make_mode("rrr", 2, params), BackendSettings(dim=2, update_every=20))
    mode = backend.mode
    before = dict(mode.stats)
    for edge in stream.edges:
        backend.submit(edge)
        while backend.step() is not None:
            assert mode.stats["intra_tests"] - before["intra_tests"] <= 1
            assert mode.stats["joint_solves"] - before["joint_solves"] <= 1
            before = dict(mode.stats)
    assert mode.stats["intra_tests"] < len(A) + len(B)  # the backlog waited ...
    backend.flush()  # ... and the end of the stream decides it all
    assert mode.stats["intra_tests"] == len(A) + len(B)
    assert all(d.accepted for d in backend.decisions.values())


def test_rrr_in_se3():
    # the same world in 3D (6 dof per edge, so looser bounds: the group is 1.8 m off), rejected by
    # the inter-cluster test, the true clusters accepted
    ds2 = world(110, A + B, F, gtsam.Pose2(1.8, 0.9, 0.09))
    edges = []
    for e in ds2.edges:
        z = gtsam.Pose3(gtsam.Rot3.Rz(e.measurement.theta()), np.array([e.measurement.x(), e.measurement.y(), 0.0]))
        info = np.diag([INFO[2, 2]] * 3 + [INFO[0, 0]] * 3)
        edges.append(Edge(e.source, e.target, z, info, e.kind))
    gt = {k: gtsam.Pose3(gtsam.Rot3.Rz(p.theta()), np.array([p.x(), p.y(), 0.0])) for k, p in ds2.ground_truth.items()}
    ds = Dataset("rrr_world3", 3, edges, ground_truth=gt, false_loop_closures=ds2.false_loop_closures)
    stream = robot_stream(ds)
    backend = Backend(make_mode("rrr", 3, {"rrr.cluster_window": 3}), BackendSettings(dim=3, update_every=4))
    backend.run(stream.edges)
    false = stream.false_loop_closure_ordinals
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false), index
    [fc] = {backend.mode.cluster_of(i) for i in false}
    assert backend.mode.clusters[fc].state is rrr.ClusterState.REJECTED
    assert position_rmse(backend.poses(), ds.ground_truth) < 0.1


def test_components_split_at_bridges_and_never_share_a_pose():
    spans = [(0, 5), (5, 9), (12, 20), (14, 30), (40, 45)]
    # (0,5) and (5,9) touch at pose 5: one piece; (12,20)+(14,30) overlap; (40,45) is alone
    assert rrr.components(spans, range(5)) == [[0, 1], [2, 3], [4]]
    assert rrr.components(spans, [3]) == [[2, 3]]  # only the pieces holding a wanted span
    assert rrr.components(spans, []) == []


def test_candidates_whose_spans_touch_are_solved_together():
    # regression: two singleton candidates tested in one joint solve whose spans share pose 47
    # (47 -> 40 and 55 -> 47) made the joint solve insert x47 twice ("key already exists")
    ds = world(70, [(47, 40), (55, 47), (62, 55)], [], gtsam.Pose2())
    backend, _, _ = run(ds, {"rrr.odometry_rate": 0}, update_every=80)
    assert backend.faults == []
    assert all(d.accepted for d in backend.decisions.values())
    assert backend.mode.stats["joint_solves"] >= 1


@pytest.mark.parametrize("joint_test, accepted", [("sum", True), ("rrr", False)])
def test_rrr_joint_test_needs_a_compatible_link_per_candidate(joint_test, accepted):
    # one false link 0.4 m off, tested against 38 accurate accepted links: their slack lets the
    # plain sum test pass it; RRR's candidate rule (some link within the per-link bound) does not
    many = [(40 + i, i) for i in range(30)] + B
    ds = world(110, many, [(95, 52)], gtsam.Pose2(0.4, 0.2, 0.0))
    backend, false, _ = run(ds, {"rrr.cluster_window": 3, "rrr.joint_test": joint_test})
    [bad] = false
    assert backend.decisions[bad].accepted is accepted
    assert backend.in_graph(bad) is accepted
    assert all(backend.decisions[i].accepted for i in backend.loop_closures if i != bad)


def test_finish_rounds_are_bounded():
    # everything waits for the end of the stream (one update, then flush): the backlog (A, B and the
    # false group F, which passes intra and fails the joint test) is run by finish() in slices of at
    # most max_clusters_per_update intra tests and max_solves_per_update joint solves, one slice per
    # finish() call (Selection.more asks for the next); the first finish() ran it all in one call
    ds = world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))
    params = {"rrr.cluster_window": 3, "rrr.max_clusters_per_update": 1, "rrr.max_solves_per_update": 1}
    stream = robot_stream(ds)
    backend = Backend(make_mode("rrr", 2, params), BackendSettings(dim=2, update_every=1000))
    mode = backend.mode
    calls, slices = [], []
    finish, finish_slice = mode.finish, mode._finish_slice

    def counted(fn, log):
        def wrapper(*args):
            before = dict(mode.stats)
            out = fn(*args)
            log.append({k: mode.stats[k] - before[k] for k in before})
            return out
        return wrapper

    mode.finish = counted(finish, calls)
    mode._finish_slice = counted(finish_slice, slices)
    for edge in stream.edges:
        backend.submit(edge)
        assert backend.step() is None
    backend.flush()
    assert len(calls) >= 3 and slices
    assert all(s["intra_tests"] <= 1 and s["joint_solves"] <= 1 for s in slices)
    assert all(c["intra_tests"] <= 1 and c["joint_solves"] <= 1 for c in calls)  # one slice a call
    assert sum(c["joint_solves"] for c in calls) >= 2  # F failed the joint test, then A + B passed
    assert calls[-1] == {k: 0 for k in calls[-1]}  # the last call: nothing left, empty selection
    false = stream.false_loop_closure_ordinals
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false), index
    assert sorted(lc_factor_keys(backend)) == sorted(A + B)


# ---------------------------------------------------------- intra test with composed odometry
def _random_chain(dim: int, n: int, seed: int):
    """A winding odometry chain with correlated (non-diagonal) noise: (edges, covariances)."""
    rng = np.random.default_rng(seed)
    d = 3 if dim == 2 else 6
    edges, covariances = [], []
    for k in range(n):
        if dim == 2:
            z = gtsam.Pose2(1.0 + rng.normal(0, 0.1), rng.normal(0, 0.2), rng.normal(0, 0.3))
        else:
            z = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.3, 3)), rng.normal(0, 0.5, 3) + np.array([1.0, 0, 0]))
        root = rng.normal(0, 0.05, (d, d)) + np.diag(rng.uniform(0.01, 0.1, d))
        cov = root @ root.T
        covariances.append(cov)
        edges.append(Edge(k, k + 1, z, np.linalg.inv(cov), classify(k, k + 1)))
    return edges, covariances


@pytest.mark.parametrize("dim", [2, 3])
def test_composed_odometry_covariance_is_the_first_order_propagation_along_the_chain(dim):
    # numerical derivative of the composed relative pose with respect to each edge's noise (on the
    # right, as GTSAM's between factors take it), summed as J_k Sigma_k J_k^T: independent of the
    # prefix-sum formula in OdometryChain.composed
    edges, covariances = _random_chain(dim, 12, seed=dim)
    mode = make_mode("rrr", dim, {})
    for e in edges:
        mode.chain.add_odometry(e)
    a, b = 3, 11
    d = 3 if dim == 2 else 6
    pose_type = gtsam.Pose2 if dim == 2 else gtsam.Pose3

    def composed(perturbed: int, delta: np.ndarray):
        t = pose_type()
        for k in range(a, b):
            z = edges[k].measurement
            if k == perturbed:
                z = z.compose(pose_type.Expmap(delta))
            t = t.compose(z)
        return t

    nominal = composed(-1, np.zeros(d))
    expected = np.zeros((d, d))
    h = 1e-6
    for k in range(a, b):
        jac = np.zeros((d, d))
        for j in range(d):
            step = np.zeros(d)
            step[j] = h
            plus = pose_type.Logmap(nominal.between(composed(k, step)))
            minus = pose_type.Logmap(nominal.between(composed(k, -step)))
            jac[:, j] = (plus - minus) / (2 * h)
        expected += jac @ covariances[k] @ jac.T
    factor = mode.chain.composed(a, b)
    assert factor.measured().equals(nominal, 1e-9)
    information = factor.noiseModel().information()
    np.testing.assert_allclose(np.linalg.inv(information), expected, rtol=1e-5, atol=1e-9)


def test_intra_test_with_composed_odometry_matches_the_full_chain():
    # the same chi2 and the same decisions as solving every pose of the span (RRR's own problem);
    # the false group (0.06 rad off) bends its chain past COMPOSED_MAX_TURN: solved in full
    ds = world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))
    backend, false, _ = run(ds, {"rrr.cluster_window": 3})
    mode = backend.mode
    iterations = mode.config["rrr.intra_iterations"]
    for cluster in mode.clusters:
        members = cluster.members
        graph, values, _ = mode.chain.composed_problem(members, *mode.chain.span(members))
        composed, error_c = mode.chain.solve(graph, values, iterations)
        full, error_f, _ = mode.chain.intra_solve(members, "full")
        assert composed.size() < full.size()
        assert 2.0 * error_c == pytest.approx(2.0 * error_f, rel=2e-2)
        links_c = [2.0 * mode.chain.lc_factor[i].error(composed) for i in members]
        links_f = [2.0 * mode.chain.lc_factor[i].error(full) for i in members]
        np.testing.assert_allclose(links_c, links_f, rtol=2e-2, atol=1e-3)  # linearisation of the chain
        assert [c < mode.link_bound for c in links_c] == [c < mode.link_bound for c in links_f]
        _, _, used = mode.chain.intra_solve(members, "composed")
        assert used == ("full" if set(members) <= set(false) else "composed")


def _drifting_circle(n: int, seed: int):
    """A circle of ``n`` keyframes whose odometry drifts in heading (noise as its information
    says), and loop closures from the last keyframes back to the first, measured from the truth."""
    rng = np.random.default_rng(seed)
    sigma = np.array([0.05, 0.05, 0.02])
    info = np.diag(1.0 / sigma ** 2)
    step = gtsam.Pose2(1.0, 0.0, 2.0 * math.pi / n)
    truth = [gtsam.Pose2()]
    for _ in range(n - 1):
        truth.append(truth[-1].compose(step))
    bias = np.array([0.0, 0.0, 0.0012])  # 0.36 rad over 300 steps: 1 sigma of the chain's heading
    edges = [Edge(k, k + 1, step.compose(gtsam.Pose2(*(rng.normal(0.0, 1.0, 3) * sigma + bias))), info,
                  classify(k, k + 1)) for k in range(n - 1)]
    pairs = [(n - 1 - i, i) for i in range(3)]
    lcs = [Edge(a, b, truth[a].between(truth[b]), info, classify(a, b)) for a, b in pairs]
    return edges, lcs


def test_intra_test_keeps_a_pose_every_segment_so_a_long_drifting_chain_stays_composed(monkeypatch):
    # 300 keyframes drifting ~0.35 rad in heading: one composed edge over the whole span has to
    # turn past COMPOSED_MAX_TURN (solved in full), edges of COMPOSED_SEGMENT keyframes each turn
    # little and give the full solve's chi2 and decisions over a tenth of its poses
    edges, lcs = _drifting_circle(300, seed=3)
    mode = rrr.RRRMode(2, {"rrr.cluster_window": 0})
    for edge in edges:
        mode.chain.add_odometry(edge)
    for i, edge in enumerate(lcs):
        mode._assign(LoopClosure(i, edge))
    members = list(range(len(lcs)))
    drift = abs(mode.chain.dead_reckoning[299].between(mode.chain.dead_reckoning[0]).theta()
                - gtsam.Pose2(1.0, 0.0, 2.0 * math.pi / 300).theta())
    assert drift > 0.25  # the heading the chain has to take back
    full, error_f, _ = mode.chain.intra_solve(members, "full")
    composed, error_c, used = mode.chain.intra_solve(members, "composed")
    assert used == "composed" and composed.size() <= full.size() // 5
    assert 2.0 * error_c == pytest.approx(2.0 * error_f, rel=2e-2)
    links_c = [2.0 * mode.chain.lc_factor[i].error(composed) for i in members]
    links_f = [2.0 * mode.chain.lc_factor[i].error(full) for i in members]
    np.testing.assert_allclose(links_c, links_f, rtol=2e-2, atol=1e-3)
    monkeypatch.setattr(rrr_chain, "COMPOSED_SEGMENT", 10 ** 6)  # one edge between the touched poses
    assert mode.chain.intra_solve(members, "composed")[2] == "full"


def _three_false_singletons(offset, drop: str):
    """Three false singletons wait with 16 true loop closures for one joint test at the end of the
    stream (every loop closure its own cluster)."""
    ds = world(110, A + B, [(95, 52), (100, 61), (90, 25)], gtsam.Pose2(*offset))
    return run(ds, {"rrr.odometry_rate": 0, "rrr.joint_drop": drop}, update_every=1000)


def test_joint_drop_incompatible_drops_every_incompatible_candidate_of_a_failed_solve_at_once():
    # RRR (joint_drop worst) drops one cluster per failed solve; the option drops every candidate
    # without a link within the per-link bound at once: fewer solves, the same decisions here
    solves = {}
    for drop in ("worst", "incompatible"):
        backend, false, _ = _three_false_singletons((0.6, 0.3, 0.0), drop)
        solves[drop] = backend.mode.stats["joint_solves"]
        for index, decision in backend.decisions.items():
            assert decision.accepted == (index not in false), (drop, index)
        assert sorted(lc_factor_keys(backend)) == sorted(A + B)
    assert solves["incompatible"] < solves["worst"]


def test_joint_drop_incompatible_rejects_false_links_that_pass_once_the_worst_is_gone():
    # 0.4 m off: after RRR drops the worst, the other two false links pass the second solve (and
    # are accepted); dropping all three incompatible ones at the first failure keeps them out
    backend, false, _ = _three_false_singletons((0.4, 0.2, 0.0), "incompatible")
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false), index
    assert sorted(lc_factor_keys(backend)) == sorted(A + B)


def test_joint_every_runs_fewer_larger_joint_tests():
    # every loop closure its own cluster, an update every 4 keyframes: RRR joint-tests what closed
    # in each update; rrr.joint_every = 3 lets three updates' candidates wait and go in one test
    ds = world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))
    solves = {}
    for every in (1, 3):
        backend, false, _ = run(ds, {"rrr.odometry_rate": 0, "rrr.joint_every": every})
        solves[every] = backend.mode.stats["joint_solves"]
    assert solves[3] < solves[1]
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false), index
    assert sorted(lc_factor_keys(backend)) == sorted(A + B)


def _reference_module():
    """benchmarks/rrr_reference.py (a script, not a package module)."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "rrr_reference.py"
    spec = importlib.util.spec_from_file_location("rrr_reference", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("offset, rejected", [(gtsam.Pose2(1.2, 0.6, 0.06), True), (gtsam.Pose2(0.05, 0.02, 0.002), False)])
def test_the_batch_reference_decides_as_the_mode_on_the_small_world(offset, rejected):
    # docs/rrr.md compares the mode with the released batch algorithm (benchmarks/rrr_reference.py)
    # on the real sets; on the world of the two tests above both must decide the same
    ds = world(110, A + B, F, offset)
    reference = _reference_module().ReferenceRRR(ds, window=3)
    accepted = reference.run()
    assert len(reference.clusters) == 3
    assert accepted == (set(A + B) if rejected else set(A + B + F))
    backend, false, _ = run(ds, {"rrr.cluster_window": 3})
    lcs = [e for e in robot_stream(ds).edges if e.kind is EdgeKind.LOOP_CLOSURE]
    mode_accepted = {(lcs[i].source, lcs[i].target) for i, d in backend.decisions.items() if d.accepted}
    assert mode_accepted == accepted


# ------------------------------------------------------------------ the intra-test worker
def _then_kill(method):
    """``method``, then the child process of the object it ran on is killed (a child that dies)."""
    def wrapped(self, *args):
        method(self, *args)
        self._process.kill()
    return wrapped


def _outcome(backend: Backend):
    """Every decision and every keyframe's pose, exactly."""
    decisions = {i: (d.state, d.weight) for i, d in backend.decisions.items()}
    poses = {k: (p.x(), p.y(), p.theta()) for k, p in backend.poses().items()}
    return decisions, poses


@pytest.mark.parametrize("every", [1, 3])
def test_the_intra_worker_reaches_the_verdicts_of_the_mode_s_own_process(monkeypatch, every):
    # a second process runs half of each batch of intra tests (rrr_worker): fed the same edges in
    # the same order it solves the same problems, so the graph ends the same to the bit; with
    # joint_every = 3 the intra tests wait for the joint test and go as one batch
    monkeypatch.setattr(rrr, "WORKER_MIN_SPAN", 0)  # the small world's batches go to it too
    ds = world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))
    params = {"rrr.odometry_rate": 0, "rrr.joint_every": every}
    alone, _, _ = run(ds, {**params, "rrr.intra_worker": False})
    split, _, _ = run(ds, params)
    assert alone.mode.stats["intra_in_worker"] == 0
    assert split.mode.stats["intra_in_worker"] > 0
    assert split.mode.stats["intra_tests"] == alone.mode.stats["intra_tests"]
    assert _outcome(split) == _outcome(alone)
    assert split.mode._worker is None  # ended with the stream


def test_a_worker_that_dies_is_given_up_and_its_tests_run_in_the_mode(monkeypatch, caplog):
    monkeypatch.setattr(rrr, "WORKER_MIN_SPAN", 0)
    monkeypatch.setattr(rrr.IntraWorker, "run", _then_kill(rrr.IntraWorker.run))
    ds = world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))
    alone, _, _ = run(ds, {"rrr.odometry_rate": 0, "rrr.intra_worker": False})
    with caplog.at_level(logging.WARNING, logger="robust_backend.robust.rrr"):
        split, _, _ = run(ds, {"rrr.odometry_rate": 0})
    assert "the intra tests run in this process from now on" in caplog.text
    assert split.mode._worker is None
    assert _outcome(split) == _outcome(alone)


def test_a_worker_that_cannot_run_a_test_says_why():
    # a test of a loop closure the worker was never sent: its answer is an error, not a verdict
    worker = rrr.IntraWorker(2, rrr.RRRMode(2, {}).config)
    try:
        worker.run([], [], [[7]])
        with pytest.raises(rrr.WorkerFailed, match="KeyError"):
            worker.outcomes(timeout=60.0)
    finally:
        worker.close()


def test_a_flush_cut_between_finish_rounds_owes_the_rest_and_the_next_flush_ends_it():
    # live, new edges cut an idle flush short (Backend.flush(interrupted)): RRR's finish rounds
    # (City10000: 70-100 s in all) stop between two, the rest is still owed (unconverged), and the
    # next flush ends it with the decisions and poses of a flush that was never cut
    C = [(85 + i, 45 + i) for i in range(3)]  # a second cluster still open when the stream ends
    ds = world(90, A + B + C, F, gtsam.Pose2(1.2, 0.6, 0.06))
    params = {"rrr.cluster_window": 3, "rrr.max_clusters_per_update": 1, "rrr.max_solves_per_update": 1}

    def fed() -> Backend:
        backend = Backend(make_mode("rrr", 2, params), BackendSettings(dim=2, update_every=4))
        for edge in robot_stream(ds).edges:
            backend.submit(edge)
            while backend.step() is not None:
                pass
        return backend

    whole = fed()
    whole.flush()
    cut = fed()
    asked = []
    cut.flush(interrupted=lambda: asked.append(1) or True)
    assert asked == [1]  # one round ran; asked before the second
    assert cut.unconverged() and cut.final_passes == 0
    assert any(d.state is State.PENDING for d in cut.decisions.values())
    cut.flush()
    assert not cut.unconverged()
    assert not any(d.state is State.PENDING for d in cut.decisions.values())
    assert _outcome(cut) == _outcome(whole)


# ---------------------------------------------------------- the restart in a second process
def _restart_world():
    true = [(50 + i, 10 + i) for i in range(20)]
    return world(75, true, [(44, 2)], gtsam.Pose2(0.9, 0.45, 0.0))


def test_the_restart_solved_in_a_second_process_ends_where_the_backend_s_own_does(monkeypatch):
    # final_restart.py: the restart from odometry runs in a child beside the incremental passes and
    # the Backend rebuilds at the child's last linearisation point: the same final graph to the bit
    ds = _restart_world()
    monkeypatch.setattr(final_restart, "MIN_FACTORS", 10 ** 9)  # here: in the Backend
    here, _, _ = run(ds, {"rrr.cluster_window": 3})
    monkeypatch.setattr(final_restart, "MIN_FACTORS", 0)  # here: in a child, however small
    answers = []
    result = final_restart.RestartAside.result
    monkeypatch.setattr(final_restart.RestartAside, "result",
                        lambda self, *a, **k: answers.append(1) or result(self, *a, **k))
    aside, _, _ = run(ds, {"rrr.cluster_window": 3})
    assert answers == [1]
    assert here.restart_objective is not None and aside.restart_objective == here.restart_objective
    assert aside.final_passes == here.final_passes > 1
    assert _outcome(aside) == _outcome(here)


def test_a_restart_process_that_dies_is_solved_in_the_backend(monkeypatch, caplog):
    ds = _restart_world()
    monkeypatch.setattr(final_restart, "MIN_FACTORS", 10 ** 9)
    here, _, _ = run(ds, {"rrr.cluster_window": 3})
    monkeypatch.setattr(final_restart, "MIN_FACTORS", 0)
    monkeypatch.setattr(final_restart.RestartAside, "__init__", _then_kill(final_restart.RestartAside.__init__))
    with caplog.at_level(logging.WARNING, logger="robust_backend.core.graph"):
        aside, _, _ = run(ds, {"rrr.cluster_window": 3})
    assert "solved in this process instead" in caplog.text
    assert _outcome(aside) == _outcome(here)


def test_a_worker_ended_at_a_flush_is_started_again_and_fed_the_whole_chain(monkeypatch):
    # live: an idle flush ends the worker (Backend.flush -> RRRMode.finish); the next batch starts a
    # new one, which gets every odometry edge so far: the same verdicts as without a worker
    monkeypatch.setattr(rrr, "WORKER_MIN_SPAN", 0)
    edges = robot_stream(world(110, A + B, F, gtsam.Pose2(1.2, 0.6, 0.06))).edges
    backends, started = {}, []
    spawn = rrr.IntraWorker.__init__
    monkeypatch.setattr(rrr.IntraWorker, "__init__", lambda self, *a: started.append(1) or spawn(self, *a))
    for worker in (False, True):
        backend = Backend(make_mode("rrr", 2, {"rrr.odometry_rate": 0, "rrr.intra_worker": worker}),
                          BackendSettings(dim=2, update_every=4))
        for n, edge in enumerate(edges):
            backend.submit(edge)
            while backend.step() is not None:
                pass
            if n == len(edges) // 2:
                backend.flush()  # an idle pause mid-stream
        backend.flush()
        backends[worker] = backend
    assert len(started) >= 2 and backends[True].mode.stats["intra_in_worker"] > 0
    assert _outcome(backends[True]) == _outcome(backends[False])
