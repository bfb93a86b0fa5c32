"""Solver faults (issue 8): an indeterminate system, a factor whose error is NaN, a GTSAM exception
and an ill-conditioned update are each caught in Backend._apply, rolled back to the last good graph,
the offending loop closure isolated (rejected, counted as solver_error, reported) and the graph
goes on: later edges still go in and the estimate matches a run without the bad edge.

Real GTSAM throughout; the NaN / raising / jumping factors are real ``gtsam.CustomFactor`` s added
by a small robust mode (a subclass of ``gauss``) that the test builds for the purpose.
"""
from __future__ import annotations

import math
from typing import List

import gtsam
import numpy as np
import pytest

from robust_backend.edges import Edge, EdgeKind
from robust_backend.graph import MAX_ESTIMATE, Backend, BackendSettings
from robust_backend.live import LiveGraph, LiveSettings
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


def assert_went_on(b: Backend, clean: Backend, bad_index: int, atol: float = 1e-6) -> None:
    """The bad loop closure is isolated, every other decision and the estimate are as without it."""
    assert b.rejected["solver_error"] == 1, dict(b.rejected)
    assert b.decisions[bad_index].state is State.REJECTED and not b.in_graph(bad_index)
    assert len(b.poses()) == len(clean.poses())
    assert np.all(np.isfinite(positions(b)))
    others = [d.state for i, d in sorted(b.decisions.items()) if i != bad_index]
    assert others == [d.state for _, d in sorted(clean.decisions.items())]
    assert np.allclose(positions(b), positions(clean), atol=atol), np.abs(positions(b) - positions(clean)).max()
    assert b.faults and any("rolled back" in f for f in b.faults) and any("isolated" in f for f in b.faults)


def bad_index_of(b: Backend, bad: Edge) -> int:
    return next(i for i, lc in b.loop_closures.items() if lc.edge is bad)


# ------------------------------------------------------------------ indeterminate system
@pytest.mark.parametrize("mode", ["gauss", "sc"])
def test_indeterminate_loop_closure_is_rolled_back_and_isolated(mode):
    bad = Edge(0, 12, gtsam.Pose2(5.0, 5.0, 0.0), NEAR_SINGULAR, EdgeKind.LOOP_CLOSURE, 13.0)
    # without the fault handling this update raises gtsam's IndeterminantLinearSystemException
    probe = Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=5))
    for e in stream()[:14]:
        probe.submit(e)
    probe.flush()
    probe.submit(bad)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        probe._apply_unsafe(gtsam.NonlinearFactorGraph(), gtsam.Values(),
                            probe.mode.select([probe.loop_closures[max(probe.loop_closures)]], None), [])

    b = run(stream(bad), mode)
    assert_went_on(b, run(stream(), mode), bad_index_of(b, bad), atol=1e-4)
    assert any("Indeterminate" in f for f in b.faults)


def test_every_mode_survives_an_indeterminate_loop_closure():
    bad = Edge(0, 12, gtsam.Pose2(5.0, 5.0, 0.0), NEAR_SINGULAR, EdgeKind.LOOP_CLOSURE, 13.0)
    for mode in sorted(MODES):
        b = run(stream(bad), mode)
        assert len(b.poses()) == 41 and np.all(np.isfinite(positions(b))), mode
        assert b.pending() == 0
        index = bad_index_of(b, bad)
        assert b.decisions[index].state is State.REJECTED, (mode, b.decisions[index])


def test_failing_odometry_is_folded_with_unit_information():
    """Odometry of information 1e8 on a lone keyframe makes iSAM2's system indeterminate: the group
    is rolled back and refolded with unit information, and the next groups go on."""
    edges = stream()
    b = Backend(make_mode("gauss", 2), BackendSettings(dim=2, update_every=5))
    b.run(edges[:14])
    newest = b.newest_keyframe
    odo = Edge(newest, 1000, gtsam.Pose2(1.0, 0.0, 0.0), np.eye(3) * 1e8, EdgeKind.ODOMETRY, 100.0)
    b.submit(odo)
    reports = b.flush()
    assert b.rejected["solver_error"] == 1
    assert 1000 in b.poses() and np.all(np.isfinite(positions(b)))
    assert any("unit information" in (r.error or "") for r in reports)
    b.submit(Edge(1000, 1001, gtsam.Pose2(1.0, 0.0, 0.0), INFO, EdgeKind.ODOMETRY, 101.0))
    b.flush()
    assert b.poses()[1000].between(b.poses()[1001]).x() == pytest.approx(1.0, abs=1e-3)
    assert b.rejected["solver_error"] == 1  # the next group went in without a fault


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
    """NaN error (iSAM2 raises), an exception from inside GTSAM's update (the callback raises), and
    an ill-conditioned update (finite, no exception, but the estimate leaves MAX_ESTIMATE)."""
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
    bad = Edge(0, 12, gtsam.Pose2(5.0, 5.0, 0.0), NEAR_SINGULAR, EdgeKind.LOOP_CLOSURE, 13.0)
    clock = [0.0]
    live = LiveGraph(Backend(make_mode("gauss", 2), BackendSettings(dim=2, update_every=5)),
                     LiveSettings(reorder_window=0.0, flush_timeout=1.0), clock=lambda: clock[0])
    errors = []
    for e in stream(bad):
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
