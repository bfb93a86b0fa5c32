"""The incremental pose graph: validates edges, queues them, folds them into iSAM2 in groups.

Edges arrive in the order a live robot sends them (odometry creating keyframe k, then the loop
closures whose newer keyframe is k). They are grouped by keyframe count, ``update_every``
keyframes per iSAM2 update, so an offline replay and the live node group the same way: group g
holds the keyframes with ordinals (g*U, (g+1)*U] and the loop closures that arrived with them,
and it is folded in once an edge of a later group has arrived (or, live, once the stream has
been idle for a while: :meth:`Backend.flush`).
"""
from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import gtsam
import numpy as np

from .edges import Edge, EdgeKind, Pose, is_positive_definite, pose_is_finite, pose_vector, tangent_dim
from .robust.base import (Decision, GraphView, LoopClosure, RobustMode, Selection, State, between_factor,
                          gaussian_noise, pose_key)

log = logging.getLogger(__name__)

# Bound on the end-of-stream rounds of a mode's finish() (each round is one iSAM2 update).
MAX_FINISH_ROUNDS = 10000

# Reasons an edge is refused; each is a counter in the diagnostics.
REJECT_REASONS = (
    "not_finite",
    "not_positive_definite",
    "wrong_dimension",
    "self_loop",
    "unknown_keyframe",
    "future_keyframe",
    "duplicate",
    "out_of_order_stamp",
    "solver_error",
)


@dataclass
class BackendSettings:
    """Everything that shapes the graph; the node exposes each as a ROS parameter."""

    dim: int = 2
    update_every: int = 10  # keyframes per iSAM2 update (deterministic grouping)
    relinearize_threshold: float = 0.1
    relinearize_skip: int = 1
    extra_iterations: int = 2  # extra iSAM2 iterations after an update that changed loop closures
    prior_sigma: float = 1e-4  # the first keyframe is anchored at the origin
    max_refresh_rounds: int = 5  # for modes that swap factors after an update (MM)


@dataclass
class UpdateReport:
    """What one update did: for progress, diagnostics and the node's outputs."""

    group: int
    keyframes: int
    loop_closures_added: int
    loop_closures_removed: int
    seconds: float
    changed: List[int] = field(default_factory=list)  # loop closures whose decision changed
    error: Optional[str] = None


class EdgeRejected(Exception):
    """An edge the graph refuses; ``reason`` is one of REJECT_REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class Backend:
    """iSAM2 graph + one robust mode. Feed it with :meth:`submit`, drive it with :meth:`step`."""

    def __init__(self, mode: RobustMode, settings: BackendSettings | None = None) -> None:
        self.settings = settings or BackendSettings()
        self.mode = mode
        if mode.dim != self.settings.dim:
            raise ValueError(f"mode built for dim {mode.dim}, graph is dim {self.settings.dim}")
        self.rejected: Counter = Counter()
        self.reset()

    # ----------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget everything (the node's ~/reset)."""
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.settings.relinearize_threshold)
        params.relinearizeSkip = self.settings.relinearize_skip
        self.isam = gtsam.ISAM2(params)
        # Keep a Python wrapper of iSAM2's own linearisation point alive: pybind11 passes the
        # `const Values&` of a Python factor's (gtsam.CustomFactor, SC) callback by *copy* unless
        # that C++ object already has a Python wrapper, i.e. it would copy the whole estimate on
        # every relinearisation (milliseconds each on Manhattan; SC ran 7x slower than gauss).
        self._theta_ref = self.isam.getLinearizationPoint()
        self.keyframe_ordinal: Dict[int, int] = {}  # keyframe id -> creation order (0 = first)
        self.keyframe_stamp: Dict[int, float] = {}
        self.newest_keyframe: Optional[int] = None
        self.odometry: List[Edge] = []
        self.loop_closures: Dict[int, LoopClosure] = {}
        self._seen: set = set()
        # (group, edge, loop closure or None), in arrival order
        self._queue: List[Tuple[int, Edge, Optional[LoopClosure]]] = []
        self._next_group = 0
        self._estimate = gtsam.Values()
        self._poses: Optional[Dict[int, Pose]] = {}  # None = stale, read from the estimate on demand
        self._lc_factor_indices: Dict[int, List[int]] = {}
        self._in_graph: set = set()
        self.decisions: Dict[int, Decision] = {}
        self.updates = 0
        self.rejected.clear()

    @property
    def dim(self) -> int:
        return self.settings.dim

    # --------------------------------------------------------------- intake
    def submit(self, edge: Edge) -> int | None:
        """Validate and queue one edge. Returns the loop-closure index for a loop closure.

        Raises EdgeRejected (and counts it) for bad input; the graph is then unchanged.
        """
        try:
            return self._submit(edge)
        except EdgeRejected as err:
            self.rejected[err.reason] += 1
            raise

    def _submit(self, edge: Edge) -> int | None:
        dof = tangent_dim(self.dim)
        if edge.dim != self.dim or np.shape(edge.information) != (dof, dof):
            raise EdgeRejected("wrong_dimension", f"edge {edge.source}->{edge.target} is {edge.dim}D, graph is {self.dim}D")
        if not pose_is_finite(edge.measurement) or not np.all(np.isfinite(edge.information)):
            raise EdgeRejected("not_finite", f"edge {edge.source}->{edge.target} has a NaN/inf value")
        if not is_positive_definite(edge.information):
            raise EdgeRejected("not_positive_definite", f"edge {edge.source}->{edge.target}: information is not symmetric positive definite")
        if edge.source == edge.target:
            raise EdgeRejected("self_loop", f"edge {edge.source}->{edge.target} is a self-loop")
        signature = (edge.kind, edge.source, edge.target, tuple(np.round(pose_vector(edge.measurement), 9)))
        if signature in self._seen:
            raise EdgeRejected("duplicate", f"edge {edge.source}->{edge.target} was already received")
        if edge.kind is EdgeKind.ODOMETRY:
            index = self._submit_odometry(edge)
        else:
            index = self._submit_loop_closure(edge)
        self._seen.add(signature)
        return index

    def _unknown(self, keyframe: int) -> EdgeRejected:
        if self.newest_keyframe is not None and keyframe > max(self.keyframe_ordinal):
            return EdgeRejected("future_keyframe", f"keyframe {keyframe} does not exist yet")
        return EdgeRejected("unknown_keyframe", f"keyframe {keyframe} is unknown")

    def _submit_odometry(self, edge: Edge) -> None:
        if not self.keyframe_ordinal:
            self._create_keyframe(edge.source, edge.stamp)
        if edge.source not in self.keyframe_ordinal:
            raise self._unknown(edge.source)
        newest_stamp = self.keyframe_stamp.get(self.newest_keyframe, 0.0)
        if edge.target not in self.keyframe_ordinal and edge.stamp and newest_stamp and edge.stamp < newest_stamp:
            raise EdgeRejected("out_of_order_stamp", f"odometry {edge.source}->{edge.target} stamped {edge.stamp:.3f} s, before the newest keyframe ({newest_stamp:.3f} s)")
        if edge.target not in self.keyframe_ordinal:
            self._create_keyframe(edge.target, edge.stamp)
        group = self._group_of(edge.target)
        self._queue.append((group, edge, None))
        return None

    def _submit_loop_closure(self, edge: Edge) -> int:
        for k in (edge.source, edge.target):
            if k not in self.keyframe_ordinal:
                raise self._unknown(k)
        index = len(self.loop_closures)
        lc = LoopClosure(index, edge)
        self.loop_closures[index] = lc
        self.decisions[index] = Decision(State.PENDING, 0.0)
        newer = max(edge.source, edge.target, key=self.keyframe_ordinal.__getitem__)
        group = max(self._group_of(newer), self._next_group)
        self._queue.append((group, edge, lc))
        return index

    def _create_keyframe(self, keyframe: int, stamp: float) -> None:
        self.keyframe_ordinal[keyframe] = len(self.keyframe_ordinal)
        self.keyframe_stamp[keyframe] = stamp
        self.newest_keyframe = keyframe

    def _group_of(self, keyframe: int) -> int:
        ordinal = self.keyframe_ordinal[keyframe]
        return max(0, (ordinal - 1) // self.settings.update_every)

    # --------------------------------------------------------------- update
    def pending(self) -> int:
        """Edges queued but not yet in iSAM2."""
        return len(self._queue)

    def complete_groups(self) -> int:
        """Queued groups that are known to be complete (a later group has started)."""
        if not self._queue:
            return 0
        return self._queue[-1][0] - self._queue[0][0]

    def step(self) -> Optional[UpdateReport]:
        """Fold the oldest complete group into iSAM2; None when no group is complete."""
        if not self.complete_groups():
            return None
        return self._update(self._queue[0][0])

    def flush(self) -> List[UpdateReport]:
        """Fold everything queued (end of a stream, or the live node's idle timeout)."""
        reports = []
        while self._queue:
            reports.append(self._update(self._queue[0][0]))
        reports.extend(self._finish_mode())
        return reports

    def run(self, edges) -> List[UpdateReport]:
        """Offline: submit every edge in order, update as groups complete, then flush."""
        reports = []
        for edge in edges:
            try:
                self.submit(edge)
            except EdgeRejected as err:
                log.warning("rejected edge: %s", err)
            while (report := self.step()) is not None:
                reports.append(report)
        reports.extend(self.flush())
        return reports

    def _update(self, group: int) -> UpdateReport:
        start = time.perf_counter()
        batch = [entry for entry in self._queue if entry[0] == group]
        self._queue = [entry for entry in self._queue if entry[0] != group]
        self._next_group = group + 1

        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        new_poses: Dict[int, Pose] = {}
        keyframes = 0
        new_lcs: List[LoopClosure] = []
        for _, edge, lc in batch:
            if lc is None:
                keyframes += self._add_odometry(edge, graph, values, new_poses)
            else:
                new_lcs.append(lc)

        view = GraphView(self.odometry, self._estimate, self.loop_closures, self.newest_keyframe)
        selection = self.mode.select(new_lcs, view)
        changed = self._apply(graph, values, selection, [lc.index for lc in new_lcs])
        self.updates += 1
        self.odometry.extend(edge for _, edge, lc in batch if lc is None)
        return UpdateReport(group, keyframes, len(selection.add), len(selection.remove),
                            time.perf_counter() - start, changed)

    def _finish_mode(self) -> List[UpdateReport]:
        """End of a stream: apply what the mode still has to decide (RRR's open clusters), one
        selection per round, until it has nothing left (or MAX_FINISH_ROUNDS)."""
        reports = []
        for _ in range(MAX_FINISH_ROUNDS):
            start = time.perf_counter()
            view = GraphView(self.odometry, self._estimate, self.loop_closures, self.newest_keyframe)
            selection = self.mode.finish(view)
            if selection.empty():
                break
            changed = self._apply(gtsam.NonlinearFactorGraph(), gtsam.Values(), selection, [])
            self.updates += 1
            reports.append(UpdateReport(self._next_group, 0, len(selection.add), len(selection.remove),
                                        time.perf_counter() - start, changed))
        return reports

    def _apply(self, graph, values, selection: Selection, touched: List[int]) -> List[int]:
        """One iSAM2 update: the group's new factors plus the selection's loop closures in, the
        removed ones out; then re-decide what was touched. Returns the changed decisions."""
        factor_owner: List[Optional[int]] = [None] * graph.size()
        for index in selection.add:
            lc = self.loop_closures[index]
            factors, extra = self.mode.factors(lc, gaussian_noise(lc.edge.information))
            for f in factors:
                graph.add(f)
                factor_owner.append(index)
            values.insert(extra)
        remove: List[int] = []
        for index in selection.remove:
            remove.extend(self._lc_factor_indices.pop(index, []))
            self._in_graph.discard(index)

        result = self.isam.update(graph, values, remove)
        self._record_factor_indices(result, factor_owner)
        self._in_graph.update(selection.add)
        if selection.add or selection.remove:
            for _ in range(self.settings.extra_iterations):
                self.isam.update()
        self._estimate = self.isam.calculateEstimate()
        self._refresh_mode()
        self._poses = None
        return self._update_decisions(touched + list(selection.add) + list(selection.remove) + list(selection.decided))

    def _add_odometry(self, edge: Edge, graph, values, new_poses: Dict[int, Pose]) -> int:
        """Odometry factor, and the new keyframe's initial guess composed from its source."""
        created = 0
        for keyframe in (edge.source, edge.target):
            if keyframe in new_poses or self._estimate.exists(pose_key(keyframe)):
                continue
            if keyframe == edge.source:  # only the very first keyframe: anchor it
                pose = self._identity()
                noise = gtsam.noiseModel.Isotropic.Sigma(tangent_dim(self.dim), self.settings.prior_sigma)
                graph.add(gtsam.PriorFactorPose2(pose_key(keyframe), pose, noise) if self.dim == 2
                          else gtsam.PriorFactorPose3(pose_key(keyframe), pose, noise))
            else:
                source_pose = new_poses.get(edge.source) or self._read_pose(edge.source)
                pose = source_pose.compose(edge.measurement)
            new_poses[keyframe] = pose
            values.insert(pose_key(keyframe), pose)
            created += 1
        graph.add(between_factor(edge, gaussian_noise(edge.information), pose_key(edge.source), pose_key(edge.target)))
        return created

    def _identity(self) -> Pose:
        return gtsam.Pose2() if self.dim == 2 else gtsam.Pose3()

    def _record_factor_indices(self, result, factor_owner: List[Optional[int]]) -> None:
        for owner, slot in zip(factor_owner, result.getNewFactorsIndices()):
            if owner is not None:
                self._lc_factor_indices.setdefault(owner, []).append(int(slot))

    def _refresh_mode(self) -> None:
        """Let a mode swap factors whose form depends on the estimate (MM's component choice)."""
        for _ in range(self.settings.max_refresh_rounds):
            stale = [i for i in self.mode.refresh(self._estimate, sorted(self._in_graph)) if i in self._in_graph]
            if not stale:
                return
            graph = gtsam.NonlinearFactorGraph()
            owners: List[Optional[int]] = []
            remove: List[int] = []
            for index in stale:
                remove.extend(self._lc_factor_indices.pop(index, []))
                lc = self.loop_closures[index]
                factors, _ = self.mode.factors(lc, gaussian_noise(lc.edge.information))
                for f in factors:
                    graph.add(f)
                    owners.append(index)
            result = self.isam.update(graph, gtsam.Values(), remove)
            self._record_factor_indices(result, owners)
            self._estimate = self.isam.calculateEstimate()

    def _read_pose(self, keyframe: int) -> Pose:
        key = pose_key(keyframe)
        return self._estimate.atPose2(key) if self.dim == 2 else self._estimate.atPose3(key)

    def _read_poses(self, estimate: gtsam.Values) -> Dict[int, Pose]:
        read = estimate.atPose2 if self.dim == 2 else estimate.atPose3
        return {k: read(pose_key(k)) for k in self.keyframe_ordinal if estimate.exists(pose_key(k))}

    def _update_decisions(self, touched: List[int]) -> List[int]:
        """Re-decide the loop closures this update touched, or all of them when the mode's
        decisions follow the estimate (switch values, mixture components)."""
        indices = self.loop_closures.keys() if self.mode.decisions_follow_estimate else touched
        changed = []
        for index in indices:
            decision = self.mode.decide(self.loop_closures[index], self._estimate, index in self._in_graph)
            old = self.decisions.get(index)
            if old is None or old.state is not decision.state or abs(old.weight - decision.weight) > 1e-3:
                changed.append(index)
            self.decisions[index] = decision
        return changed

    # -------------------------------------------------------------- answers
    def poses(self) -> Dict[int, Pose]:
        """The current estimate of every keyframe folded into iSAM2."""
        if self._poses is None:
            self._poses = self._read_poses(self._estimate)
        return dict(self._poses)

    def estimate(self) -> gtsam.Values:
        return self._estimate

    def in_graph(self, index: int) -> bool:
        return index in self._in_graph
