"""Solver faults (issue 8): an indeterminate system, a factor whose error is NaN, a GTSAM exception
and an ill-conditioned update are each caught in Backend._apply, rolled back to the last good graph,
the offending loop closure isolated (rejected, counted as solver_error, reported) and the graph
goes on: later edges still go in and the estimate matches a run without the bad edge.

Issue 20: what GTSAM's Cholesky calls indeterminate but is well posed (its test on consecutive
diagonal entries of R: a near-singular loop closure, odometry of very unequal information) goes in
after all, solved in batch by QR: no loop closure lost, no odometry weakened. And whatever fails,
every keyframe created stays in the estimate (the map is never cut short).

Real GTSAM throughout; the NaN / raising / jumping factors are real ``gtsam.CustomFactor`` s added
by a small robust mode (a subclass of ``gauss``) that the test builds for the purpose; one test
makes Cholesky fail on purpose (an iSAM2 subclass).
"""
from __future__ import annotations

import math
from typing import List

import gtsam
import numpy as np
import pytest

from robust_backend.core import graph as graph_module
from robust_backend.core import passes
from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.core.graph import MAX_ESTIMATE, Backend, BackendSettings
from robust_backend.live.live import LiveGraph, LiveSettings
from robust_backend.robust import MODES, State, make_mode
from robust_backend.robust.base import aux_key, pose_key
from robust_backend.robust.base import Selection
from robust_backend.robust.gauss import GaussMode
from square_world import square_laps

INFO = np.diag([100.0, 100.0, 400.0])
# positive definite (passes validation) but so close to singular that iSAM2 finds the system
# indeterminate: x and y perfectly correlated at information 1e10
NEAR_SINGULAR = np.array([[1.0, 1.0 - 1e-15, 0.0], [1.0 - 1e-15, 1.0, 0.0], [0.0, 0.0, 1.0]]) * 1e10


def square(laps: int = 2, side: int = 5) -> tuple[List[Edge], List[Edge]]:
    """Odometry around a square and one loop closure per revisit (exact, so every mode keeps them)."""
    n = laps * 4 * side
    truth = square_laps(n + 1, side)
    odometry, loops = [], []
    for k in range(n):
        odometry.append(Edge(k, k + 1, truth[k].between(truth[k + 1]), INFO, EdgeKind.ODOMETRY, float(k + 1)))
        if k + 1 >= 4 * side:
            older = k + 1 - 4 * side
            loops.append(Edge(older, k + 1, truth[older].between(truth[k + 1]), INFO, EdgeKind.LOOP_CLOSURE, float(k + 1)))
    return odometry, loops


def stream(bad: Edge | None = None, at: int = 12) -> List[Edge]:
    """The square's edges in robot order, with ``bad`` inserted after odometry edge ``at``."""
    odometry, loops = square()
    out: List[Edge] = []
    by_target = {lc.target: lc for lc in loops}
    for k, e in enumerate(odometry):
        out.append(e)
        if e.target in by_target:
            out.append(by_target[e.target])
        if bad is not None and k == at:
            out.append(bad)
    return out


def run(edges: List[Edge], mode: str = "gauss", backend: Backend | None = None) -> Backend:
    b = backend or Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=5))
    b.run(edges)
    return b


def positions(b: Backend) -> np.ndarray:
    poses = b.poses()
    return np.array([[poses[k].x(), poses[k].y()] for k in sorted(poses)])


def bad_index_of(b: Backend, bad: Edge) -> int:
    return next(i for i, lc in b.loop_closures.items() if lc.edge is bad)


def converged_on_its_graph(b: Backend, share: float = 1e-5) -> bool:
    """Levenberg-Marquardt over the back-end's own factors, from its estimate, lowers the objective
    by less than ``share`` of it: the estimate is the batch optimum of the graph it holds, to the
    final passes' tolerance (final_error_tolerance 1e-6 per pass)."""
    factors = gtsam.NonlinearFactorGraph()
    by_slot = b._factors_by_slot()
    for slot in sorted(by_slot):
        factors.add(by_slot[slot])
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    polished = gtsam.LevenbergMarquardtOptimizer(factors, b.estimate(), params).optimize()
    here = factors.error(b.estimate())
    return here - factors.error(polished) <= share * max(here, 1.0)


# ------------------------------------------------------------------ indeterminate system
@pytest.mark.parametrize("mode", ["gauss", "sc"])
def test_a_loop_closure_cholesky_calls_indeterminate_goes_in_solved_by_qr(mode):
    """NEAR_SINGULAR is positive definite and the graph with it well posed, but GTSAM's Cholesky
    calls the update indeterminate (R's last two diagonal entries differ by more than 2^12): the
    update is rolled back and solved in batch by QR. The loop closure is not lost (issue 20; it was
    isolated before), the estimate is the batch optimum of the graph with it."""
    bad = Edge(0, 12, gtsam.Pose2(5.0, 5.0, 0.0), NEAR_SINGULAR, EdgeKind.LOOP_CLOSURE, 13.0)
    # an incremental update by Cholesky raises gtsam's IndeterminantLinearSystemException
    probe = Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=5))
    for e in stream()[:14]:
        probe.submit(e)
    probe.flush()
    probe.submit(bad)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        probe._apply_unsafe(gtsam.NonlinearFactorGraph(), gtsam.Values(),
                            probe.mode.select([probe.loop_closures[max(probe.loop_closures)]], None), [])

    b = Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=5))
    reports = b.run(stream(bad))
    index = bad_index_of(b, bad)
    assert b.rejected["solver_error"] == 0 and index not in b._isolated and b.in_graph(index)
    assert any("solved in batch" in f and "Indeterminate" in f for f in b.faults), b.faults
    faulted = [r for r in reports if r.error]
    assert faulted and all(r.recovered for r in faulted), faulted  # the node logs these as warnings
    assert len(b.poses()) == 41 and np.all(np.isfinite(positions(b)))
    assert converged_on_its_graph(b)


def test_every_mode_survives_an_indeterminate_loop_closure():
    bad = Edge(0, 12, gtsam.Pose2(5.0, 5.0, 0.0), NEAR_SINGULAR, EdgeKind.LOOP_CLOSURE, 13.0)
    for mode in sorted(MODES):
        b = run(stream(bad), mode)
        assert len(b.poses()) == 41 and np.all(np.isfinite(positions(b))), mode
        assert b.pending() == 0
        index = bad_index_of(b, bad)
        # decided by the mode (gauss keeps it, RRR's tests refuse it), not refused by the solver
        assert index not in b._isolated and b.decisions[index].state is not State.PENDING, mode
        assert b.rejected["solver_error"] == 0, (mode, b.faults)


def test_odometry_cholesky_calls_indeterminate_keeps_its_information():
    """Odometry of information diag(1e8, 1e8, 1) (a very precise translation, a vague rotation; CSAIL
    has such, eigenvalues 4e8 and 44): GTSAM's Cholesky calls the system indeterminate, in an
    incremental update and in a batch step alike. It goes in with its own information, solved by QR
    (before issue 20 it was refolded with unit information: another graph, another map)."""
    edges = []
    for e in stream():
        if e.kind is EdgeKind.ODOMETRY and 11 <= e.source < 14:
            e = Edge(e.source, e.target, e.measurement, np.diag([1e8, 1e8, 1.0]), e.kind, e.stamp)
        edges.append(e)
    b = run(edges)
    assert b.rejected["solver_error"] == 0, b.faults
    assert any("solved in batch" in f for f in b.faults), b.faults
    assert len(b.poses()) == 41 and converged_on_its_graph(b)
    assert b.isam.params().getFactorization() == "CHOLESKY"  # the final passes' batch steps went back to it


class BadOdometryBackend(Backend):
    """A Backend whose odometry creating keyframe ``bad`` carries a NaN factor with its own
    information, not with the unit information of the fallback: it fails however it is solved."""

    bad = 1000

    def _odometry_graph(self, odometry, fallback=False):
        graph, values, keyframes = super()._odometry_graph(odometry, fallback)
        if not fallback and any(e.target == self.bad for e in odometry):
            def error(this, v, jacobians):
                if jacobians is not None:
                    jacobians[0] = np.eye(3)
                return np.array([math.nan, 0.0, 0.0])

            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [pose_key(self.bad)], error))
        return graph, values, keyframes


def test_failing_odometry_is_folded_with_unit_information():
    """Odometry that fails with its own information (incrementally and in batch) is rolled back and
    refolded with unit information, and the next groups go on."""
    edges = stream()
    b = BadOdometryBackend(make_mode("gauss", 2), BackendSettings(dim=2, update_every=5))
    b.run(edges[:14])
    newest = b.newest_keyframe
    odo = Edge(newest, 1000, gtsam.Pose2(1.0, 0.0, 0.0), INFO, EdgeKind.ODOMETRY, 100.0)
    b.submit(odo)
    reports = b.flush()
    assert b.rejected["solver_error"] == 1
    assert 1000 in b.poses() and np.all(np.isfinite(positions(b)))
    assert any("unit information" in (r.error or "") and not r.recovered for r in reports)
    b.submit(Edge(1000, 1001, gtsam.Pose2(1.0, 0.0, 0.0), INFO, EdgeKind.ODOMETRY, 101.0))
    b.flush()
    assert b.poses()[1000].between(b.poses()[1001]).x() == pytest.approx(1.0, abs=1e-3)
    assert b.rejected["solver_error"] == 1  # the next group went in without a fault


# ------------------------------------------------------------------ no keyframe lost (issue 20)
POISONED = pose_key(12)


class CholeskyFailsAt12(gtsam.ISAM2):
    """An iSAM2 whose Cholesky updates raise GTSAM's indeterminate-system error whenever their new
    factors touch keyframe 12 (a QR iSAM2 does not): how CSAIL + 1000 outliers failed, incrementally,
    in the rollback's batch step and with unit-information odometry alike."""

    def __init__(self, params: gtsam.ISAM2Params) -> None:
        super().__init__(params)
        self._cholesky = params.getFactorization() == "CHOLESKY"

    def update(self, *args):
        if args and self._cholesky and POISONED in set(args[0].keyVector()):
            raise RuntimeError("Indeterminate linear system detected while working near variable x12 (this test)")
        return super().update(*args)


@pytest.mark.parametrize("mode", sorted(MODES))
def test_every_keyframe_created_stays_in_the_estimate(mode, monkeypatch):
    """Issue 20: the group creating keyframe 12 fails by Cholesky however it is folded. Before, its
    keyframes were left out of the graph and every later group failed for want of its source: the
    map stopped at keyframe 10 (CSAIL + 1000 outliers, SC: 121 poses of 1045, no error but the
    log). Now it is solved by QR and every keyframe is in poses(), after every update."""
    def new_isam(threshold, skip, factorization="CHOLESKY"):
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(threshold)
        params.relinearizeSkip = skip
        params.setFactorization(factorization)
        return CholeskyFailsAt12(params)

    monkeypatch.setattr(passes, "new_isam", new_isam)
    monkeypatch.setattr(graph_module, "new_isam", new_isam)
    b = Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=5))
    for e in stream():
        b.submit(e)
        while b.step() is not None:
            folded = {k for k, n in b.keyframe_ordinal.items() if n <= 5 * b._next_group}
            assert folded <= set(b.poses()), sorted(folded - set(b.poses()))
    b.flush()
    assert sorted(b.poses()) == sorted(b.keyframe_ordinal) and len(b.poses()) == 41
    assert np.all(np.isfinite(positions(b))) and b.pending() == 0
    assert any("Indeterminate" in f and "(this test)" in f for f in b.faults), b.faults
    assert b.rejected["solver_error"] == 0 and not b._isolated, b.faults
    clean = run(stream(), mode)
    assert np.allclose(positions(b), positions(clean), atol=1e-3), np.abs(positions(b) - positions(clean)).max()


# ------------------------------------------------------------------ faulty factors
class FaultyMode(GaussMode):
    """gauss, except that the loop closure numbered ``bad`` gets a CustomFactor that misbehaves."""

    name = "faulty"

    def __init__(self, kind: str, bad: int) -> None:
        super().__init__(2)
        self.kind, self.bad = kind, bad

    def factors(self, lc, noise):
        if lc.index != self.bad:
            return super().factors(lc, noise)
        kind = self.kind
        if kind == "jump":
            # the loop closure plus a well-posed factor on a new scalar (as SC's switch) whose
            # finite error flings that variable to -1e12: no exception, an unusable estimate
            key = aux_key(lc.index)
            values = gtsam.Values()
            values.insert(key, 0.0)

            def fling(this, v, jacobians):
                if jacobians is not None:
                    jacobians[0] = np.ones((1, 1))
                return np.array([1e12])

            plain, _ = super().factors(lc, noise)
            return plain + [gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [key], fling)], values
        key = pose_key(lc.edge.target)

        def error(this, values, jacobians):
            if kind == "raise":
                raise ValueError("factor callback failed")
            if jacobians is not None:
                jacobians[0] = np.eye(3)
            return np.array([math.nan, 0.0, 0.0])

        return [gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [key], error)], gtsam.Values()


@pytest.mark.parametrize("kind", ["nan", "raise", "jump"])
def test_faulty_factor_is_rolled_back_and_isolated(kind):
    """NaN error (iSAM2 raises: indeterminate, by QR and Levenberg-Marquardt too), an exception from
    inside GTSAM's update (the callback raises), and an ill-conditioned update (finite, no
    exception, but the estimate leaves MAX_ESTIMATE)."""
    edges = stream()
    clean = run(edges, backend=Backend(FaultyMode(kind, bad=-1), BackendSettings(dim=2, update_every=5)))
    b = run(edges, backend=Backend(FaultyMode(kind, bad=1), BackendSettings(dim=2, update_every=5)))
    # the faulty loop closure's factor is gone; the same edge as a plain factor is what `clean` had,
    # so compare with a run that never had loop closure 1 at all
    without = [e for e in edges if e is not b.loop_closures[1].edge]
    reference = run(without, backend=Backend(FaultyMode(kind, bad=-1), BackendSettings(dim=2, update_every=5)))
    assert b.rejected["solver_error"] == 1, dict(b.rejected)
    assert b.decisions[1].state is State.REJECTED and not b.in_graph(1)
    accepted = [i for i, d in b.decisions.items() if d.state is State.ACCEPTED]
    assert accepted == [i for i in clean.decisions if i != 1]
    assert np.allclose(positions(b), positions(reference), atol=1e-4)
    assert float(np.abs(positions(b)).max()) < MAX_ESTIMATE
    expected = {"nan": "Indeterminate", "raise": "factor callback failed", "jump": "ill-conditioned"}[kind]
    assert any(expected in f for f in b.faults), b.faults


def test_rollback_keeps_removals_working():
    """After a rollback the factor slots are renumbered: removing a loop closure afterwards (what RRR
    does) must remove exactly its factor."""
    edges = stream()
    b = Backend(FaultyMode("nan", bad=2), BackendSettings(dim=2, update_every=5))
    b.run(edges)
    assert b.rejected["solver_error"] == 1
    before = b.isam.getFactorsUnsafe().nrFactors()
    target = next(i for i in sorted(b.loop_closures) if b.in_graph(i))
    b._apply(gtsam.NonlinearFactorGraph(), gtsam.Values(), Selection(remove=[target]), [])
    assert b.isam.getFactorsUnsafe().nrFactors() == before - 1
    assert not b.in_graph(target) and np.all(np.isfinite(positions(b)))


def test_live_fold_reports_the_fault_and_goes_on():
    """Through LiveGraph (what the node runs): the fault comes back in the update report."""
    clock = [0.0]
    live = LiveGraph(Backend(FaultyMode("nan", bad=1), BackendSettings(dim=2, update_every=5)),
                     LiveSettings(reorder_window=0.0, flush_timeout=1.0), clock=lambda: clock[0])
    errors = []
    for e in stream():
        live.offer(e, clock[0])
        while (result := live.fold(clock[0])).action:
            assert result.error is None
            errors += [r.error for r in result.reports if r.error]
    clock[0] = 10.0
    result = live.fold(10.0)
    errors += [r.error for r in result.reports if r.error]
    assert result.action == "flush" and live.queue_length() == 0
    assert len(errors) == 1 and "isolated" in errors[0]
    assert live.backend.rejected["solver_error"] == 1 and len(live.backend.poses()) == 41


def test_an_idle_flush_mid_group_keeps_odometry_before_its_loop_closures():
    """Regression (found by the restart test): after a flush folded part of a group, the rest of that
    group's odometry must not be queued behind loop closures of a later group (that update then
    named keyframes not in iSAM2 yet and failed)."""
    edges = stream()
    b = Backend(make_mode("gauss", 2), BackendSettings(dim=2, update_every=5))
    first = [e for e in edges if e.kind is EdgeKind.ODOMETRY][:7]  # part of group 1
    b.run(first)  # run() ends with a flush: group 1 is folded with 2 of its 5 keyframes
    rest = [e for e in edges if e not in first]
    # an old loop closure first (it goes to the next group), then the odometry of group 1's remainder
    # and beyond, queued together (the live node folds only settled groups, so a queue builds up)
    old = Edge(0, 3, gtsam.Pose2(3.0, 0.0, 0.0), INFO, EdgeKind.LOOP_CLOSURE, 7.5)
    for e in [old] + rest[:12]:
        b.submit(e)
    b.run(rest[12:])
    assert b.rejected == {} and not b.faults, b.faults
    assert len(b.poses()) == 41 and all(d.state is State.ACCEPTED for d in b.decisions.values())
    # the data are exact: the estimate is the uninterrupted one (before the fix, keyframe 10 was
    # folded ahead of its odometry and anchored at the origin: metres off, silently)
    assert np.allclose(positions(b), positions(run(edges)), atol=1e-6)
