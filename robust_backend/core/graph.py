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
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple

import gtsam
import numpy as np

from . import child, final_restart
from .edges import Edge, EdgeKind, Pose, is_positive_definite, pose_is_finite, pose_vector, tangent_dim
from .final_restart import RestartAside
from .passes import (MAX_ESTIMATE, SolverFault, converge, damped_solve, error_text as _text, estimate_is_sane,
                     fresh_isam, new_isam, pose_positions, robust_fresh_isam, rose)
from ..robust.base import (Decision, GraphView, LoopClosure, RobustMode, Selection, State, between_factor,
                          gaussian_noise, pose_key, prior_factor)

log = logging.getLogger(__name__)

# Bound on the end-of-stream calls of a mode's finish() (each non-empty one is one iSAM2 update).
MAX_FINISH_ROUNDS = 10000

# After a fault left a QR iSAM2 (passes.robust_fresh_isam: GTSAM's Cholesky called the system
# indeterminate), this many updates run on it before a Cholesky rebuild is tried again (doubling
# each time that fails): QR is slower (1.7x outlier-free Manhattan, several times when outliers
# make the graph dense).
CHOLESKY_RETRY_UPDATES = 10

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
    "out_of_range",
    "bad_keyframe_id",
    "solver_error",
    "not_chain",
    "hold_overflow",
)

# Sanity bounds (issue 8). An edge beyond them is refused as out_of_range: iSAM2's system
# becomes indeterminate long before float overflow (measured: one 1e4 m odometry step, or a loop
# closure of information 1e16; the datasets' largest relative translation is 22 m, Bovisa).
MAX_TRANSLATION = 1e3  # m, of a relative pose
MAX_INFORMATION = 1e12  # largest eigenvalue of an edge's information
MAX_KEYFRAME_ID = 2 ** 56 - 1  # a GTSAM symbol's index has 56 bits


@dataclass
class _Transaction:
    """What an update needs to be undone: the graph size, factors it removed, the book-keeping."""

    size: int
    estimate: gtsam.Values
    lc_factor_indices: Dict[int, List[int]]
    in_graph: set
    removed: Dict[int, object] = field(default_factory=dict)  # slot -> factor removed by the update
    # a batch retry (Backend._transaction(batch=True)) builds new iSAM2s and leaves this one as it
    # was: its rollback puts it back (isam, its linearisation point)
    isam: Optional[Tuple[Any, Any]] = None


@dataclass
class BackendSettings:
    """Everything that shapes the graph; the node exposes each as a ROS parameter."""

    dim: int = 2
    update_every: int = 10  # keyframes per iSAM2 update (deterministic grouping)
    relinearize_threshold: float = 0.1
    relinearize_skip: int = 1
    extra_iterations: int = 2  # extra iSAM2 iterations after an update that changed loop closures
    # Full relinearisations at flush (end of a stream, live idle), when the graph changed since the
    # last ones: every factor is relinearised at the current estimate (one batch Gauss-Newton step,
    # as a fresh iSAM2 over the same factors), until no keyframe moves more than final_tolerance
    # (m) in a pass, at most final_relinearizations passes. iSAM2 leaves a variable at its old
    # linearisation point until its delta passes relinearize_threshold, and the many small moves
    # the robust modes make (SC's switches, the poses they release) never do: Manhattan + 1000
    # random outliers, SC 1.97 m incremental -> 1.17 m after one such step (the batch optimum
    # 1.16 m). Most streams settle in 3-5 passes; an estimate the outliers bent far (Manhattan
    # group 1000 seed 2, SC: 76 m incremental) takes ~17, wandering first (docs/isam2.md).
    final_relinearizations: int = 50
    final_tolerance: float = 1e-3
    # ... or when the objective changed by less than this share in a pass: a graph that outliers
    # wrecked (gauss, RRR with false loop closures accepted) creeps towards its optimum a few
    # per cent of the way per pass with the error long settled (Manhattan + 1000 random, gauss:
    # error 110711.4 from pass 17 on, 1 mm moves only after 38, RMSE the same from pass 1)
    final_error_tolerance: float = 1e-6
    # After those, solve the final graph again from the odometry guess, as the published batch
    # solvers start (poses composed along odometry, SC's switches at 1), and keep the solution of
    # lower objective. The incremental order of arrival can settle in another local minimum:
    # RingCity SC 1.846 m (objective 110.301) incremental, 1.82 m (110.228) from odometry.
    # Off by default: it costs a second converged solve at every flush (RRR asks for it itself,
    # rrr.final_restart: RobustMode.final_restart).
    final_restart: bool = False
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
    error: Optional[str] = None  # the solver faults of this update, "; "-joined
    recovered: bool = True  # each of them solved by the batch retry, nothing refused or weakened


class _NewFactors:
    """The part of an ISAM2Result that Backend._record_factor_indices reads (a batch update's)."""

    def __init__(self, slots: List[int]) -> None:
        self._slots = slots

    def getNewFactorsIndices(self) -> List[int]:  # noqa: N802 (GTSAM's name)
        return self._slots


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
        self.isam = self._new_isam()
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
        self.arrivals: List[Edge] = []  # every accepted edge in submission order (persist.py replays them)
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
        self._isolated: set = set()  # loop closures refused by the solver (solver_error), never re-decided
        self.faults: List[str] = []  # one line per solver fault (rolled back), newest last
        self._fault_recovered: List[bool] = []  # per fault: the batch retry solved the same update
        self._tx: Optional[_Transaction] = None
        self._batch = False  # updates are fresh iSAM2s over every factor (a failed update's retry)
        self._cholesky_backoff = CHOLESKY_RETRY_UPDATES
        self._cholesky_retry_at = 0  # self.updates from which a QR iSAM2 is rebuilt by Cholesky again
        self._cholesky_since = -CHOLESKY_RETRY_UPDATES - 1  # self.updates when a QR iSAM2 went back to Cholesky
        self._retry_by_qr = False  # the batch retry under way rebuilds by QR (_attempt)
        self._relinearized_at = 0  # self.updates at the last final relinearization
        self._mode_unfinished = False  # a flush's finish rounds were cut short (flush)
        self.final_passes = 0  # full relinearisations the last flush ran (diagnostics)
        self.restart_objective: Optional[Tuple[float, float]] = None  # (kept, from odometry) at the last restart

    def _new_isam(self) -> gtsam.ISAM2:
        return new_isam(self.settings.relinearize_threshold, self.settings.relinearize_skip)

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
        if not all(_is_id(k) for k in (edge.source, edge.target)):
            raise EdgeRejected("bad_keyframe_id", f"edge {edge.source!r}->{edge.target!r}: keyframe ids must be integers")
        pose_type = gtsam.Pose2 if self.dim == 2 else gtsam.Pose3
        if not isinstance(edge.measurement, pose_type) or np.shape(edge.information) != (dof, dof):
            raise EdgeRejected("wrong_dimension", f"edge {edge.source}->{edge.target} is {edge.dim}D, graph is {self.dim}D")
        try:
            finite = (pose_is_finite(edge.measurement) and bool(np.all(np.isfinite(np.asarray(edge.information, dtype=float))))
                      and math.isfinite(float(edge.stamp)))
        except (TypeError, ValueError):
            finite = False
        if not finite:
            raise EdgeRejected("not_finite", f"edge {edge.source}->{edge.target} has a NaN/inf (or non-numeric) value")
        if edge.stamp < 0:
            raise EdgeRejected("out_of_range", f"edge {edge.source}->{edge.target} is stamped {edge.stamp} s, before 0")
        if not is_positive_definite(edge.information):
            raise EdgeRejected("not_positive_definite", f"edge {edge.source}->{edge.target}: information is not symmetric positive definite")
        if not _in_range(edge):
            raise EdgeRejected("out_of_range", f"edge {edge.source}->{edge.target}: translation beyond {MAX_TRANSLATION:g} m "
                                               f"or information beyond {MAX_INFORMATION:g}")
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
        self.arrivals.append(edge)
        return index

    def is_future(self, keyframe: int) -> bool:
        """``keyframe`` is not in the graph and newer (by id) than every one that is."""
        return self.newest_keyframe is not None and keyframe not in self.keyframe_ordinal \
            and keyframe > max(self.keyframe_ordinal)

    def _unknown(self, keyframe: int) -> EdgeRejected:
        if self.is_future(keyframe):
            return EdgeRejected("future_keyframe", f"keyframe {keyframe} does not exist yet")
        return EdgeRejected("unknown_keyframe", f"keyframe {keyframe} is unknown")

    def _submit_odometry(self, edge: Edge) -> None:
        creates = ([edge.source] if not self.keyframe_ordinal else []) + (
            [edge.target] if edge.target not in self.keyframe_ordinal else [])
        if self.keyframe_ordinal and edge.source not in self.keyframe_ordinal:
            raise self._unknown(edge.source)
        self._check_chain(edge)
        for k in creates:
            if not 0 <= k <= MAX_KEYFRAME_ID:
                raise EdgeRejected("bad_keyframe_id", f"odometry {edge.source}->{edge.target}: a new keyframe id must "
                                                      f"be within [0, {MAX_KEYFRAME_ID}]")
        if not self.keyframe_ordinal:
            self._create_keyframe(edge.source, edge.stamp)
        if edge.source not in self.keyframe_ordinal:
            raise self._unknown(edge.source)
        # compared with its own source, not the newest keyframe: one odometry edge stamped far ahead
        # (a dead end) must not make every later edge of the chain out of order
        source_stamp = self.keyframe_stamp.get(edge.source, 0.0)
        if edge.target not in self.keyframe_ordinal and edge.stamp and source_stamp and edge.stamp < source_stamp:
            raise EdgeRejected("out_of_order_stamp", f"odometry {edge.source}->{edge.target} stamped {edge.stamp:.3f} s, "
                                                     f"before its source keyframe ({source_stamp:.3f} s)")
        if edge.target not in self.keyframe_ordinal:
            self._create_keyframe(edge.target, edge.stamp)
        # never a group already folded: after an idle flush folded part of a group (or for odometry
        # between old keyframes) the group of the target is behind, and queue order must stay group
        # order, else a later update would fold a loop closure before the odometry creating its keyframe
        group = max(self._group_of(edge.source), self._group_of(edge.target), self._next_group)
        self._queue.append((group, edge, None))
        return None

    def _check_chain(self, edge: Edge) -> None:
        """Odometry extends the chain: from its head (the newest keyframe) to a new keyframe. Odometry
        is trusted (no robust mode judges it), so anything else, a second constraint between two
        keyframes or a branch off an older one, would bend the map unchecked: refused as not_chain."""
        if not self.keyframe_ordinal:
            return
        if edge.target in self.keyframe_ordinal:
            raise EdgeRejected("not_chain", f"odometry {edge.source}->{edge.target}: both keyframes exist "
                                            f"(send another constraint between them as a loop closure)")
        if edge.source != self.newest_keyframe:
            raise EdgeRejected("not_chain", f"odometry {edge.source}->{edge.target} branches off keyframe "
                                            f"{edge.source}; the chain's head is keyframe {self.newest_keyframe}")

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

    def unconverged(self) -> bool:
        """The graph changed since the last final relinearisations ran to the end, or the mode's
        finish rounds were cut short (an interrupted flush leaves this set: the next idle flush
        runs them again)."""
        return self._mode_unfinished or (bool(self.settings.final_relinearizations)
                                         and self.updates != self._relinearized_at)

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

    def flush(self, interrupted: Optional[Callable[[], bool]] = None) -> List[UpdateReport]:
        """Fold everything queued (end of a stream, or the live node's idle timeout), let the mode
        finish, then converge the estimate (``final_relinearizations`` full relinearisations).

        ``interrupted`` (live: new edges are waiting) is asked between the rounds of the mode's
        finish and before every final relinearisation: when it says so the flush stops there (a finish
        round is one bounded slice, City10000 RRR up to ~3 s, where all of them take 70-100 s; a
        pass is one batch step, 0.5 s, where all of them take up to a minute), and the next flush
        runs the rest (RRR folds a cut round's candidates back into its queue at the next update)."""
        reports = []
        while self._queue:
            reports.append(self._update(self._queue[0][0]))
        finished, cut = self._finish_mode(interrupted)
        reports.extend(finished)
        if not cut:
            reports.extend(self._final_relinearization(interrupted))
        return reports

    def _final_relinearization(self, interrupted: Optional[Callable[[], bool]] = None) -> List[UpdateReport]:
        """Full relinearisations until converged (see BackendSettings), only when the graph changed
        since the last ones, and the restart from odometry when asked; a report (no new group)
        when decisions changed."""
        if self.updates == self._relinearized_at or not self.settings.final_relinearizations:
            return []
        start = time.perf_counter()
        faults = len(self.faults)
        restart = self.settings.final_restart or self.mode.final_restart
        aside = self._restart_aside() if restart else None
        try:
            done, cut = self._converge(interrupted)
            if not cut and restart:
                passes, cut = self._restart_from_odometry(interrupted, aside)
                done += passes
        finally:
            if aside is not None:
                aside.close()
        self.final_passes = done
        if not cut:  # converged: nothing to do until the graph changes
            self._relinearized_at = self.updates
        if not done:
            return []
        changed = self._update_decisions([])
        if not changed:
            return []
        return [UpdateReport(max(self._next_group - 1, 0), 0, 0, 0, time.perf_counter() - start, changed,
                             *self._faults_since(faults))]

    def _converge(self, interrupted: Optional[Callable[[], bool]] = None) -> Tuple[int, bool]:
        """Full relinearisations until no keyframe moves more than final_tolerance or the objective
        changes by less than final_error_tolerance of itself (at most final_relinearizations);
        the number of passes run, and whether ``interrupted`` cut them short."""
        s = self.settings
        return converge(self._relinearize_all, self._positions, self.objective, s.final_relinearizations,
                        s.final_tolerance, s.final_error_tolerance, interrupted)

    def _restart_aside(self) -> Optional[RestartAside]:
        """The restart from odometry started in a second process, to run beside the incremental
        estimate's own passes (final_restart.py: the same result to the bit); None when it stays
        here (a small graph, a mode that refreshes its factors, factors that do not pickle)."""
        factors = self._factors_by_slot()
        if len(factors) < final_restart.MIN_FACTORS or type(self.mode).refresh is not RobustMode.refresh:
            return None
        graph = gtsam.NonlinearFactorGraph()
        for slot in sorted(factors):  # the order _rebuild adds them in
            graph.add(factors[slot])
        s = self.settings
        try:
            return RestartAside(graph, self._odometry_guess(), self.dim, self.mode.objective_offset(self._in_graph),
                                (s.relinearize_threshold, s.relinearize_skip),
                                (s.final_relinearizations, s.final_tolerance, s.final_error_tolerance))
        except Exception as err:  # SC's Python factors do not pickle; no process to start
            log.debug("final restart from odometry in this process: %s", _text(err))
            return None

    def _restart_from_odometry(self, interrupted: Optional[Callable[[], bool]] = None,
                               aside: Optional[RestartAside] = None) -> Tuple[int, bool]:
        """Solve the same factors again from the odometry guess (as a batch solver starts: poses
        composed along odometry, a mode's own variables at their initial values), converge it like
        the incremental estimate, and keep whichever has the lower objective (``objective``).
        ``aside``: it was solved in a second process meanwhile, only its answer is taken here.
        The passes run (the rebuild counts as one), and whether ``interrupted`` cut them short."""
        kept = (self.isam, self._theta_ref, self._estimate, self._lc_factor_indices)
        kept_mode, kept_objective = self.mode.state(), self.objective()
        answer = None
        if aside is not None:
            try:
                answer = aside.result(interrupted)
                if answer is None:
                    return 0, True
            except SolverFault as err:
                self._fault(f"final restart from odometry failed, kept the incremental estimate: {err}")
                return 0, False
            except child.ChildFailed as err:
                log.warning("final restart from odometry: %s; solved in this process instead", err)
        try:
            factors = self._factors_by_slot()
            # the second process's answer: its last linearisation point, where the same rebuild gives its state
            start = answer[0] if answer is not None else self._odometry_guess()
            rebuilt = self._rebuild(factors, start, self._lc_factor_indices)
            if not self._estimate_is_sane(rebuilt[2], rebuilt[2]):
                raise SolverFault(f"the estimate is not finite or beyond {MAX_ESTIMATE:g} m")
        except Exception as err:
            self._fault(f"final restart from odometry failed, kept the incremental estimate: {_text(err)}")
            return 0, False
        self.isam, self._theta_ref, self._estimate, self._lc_factor_indices = rebuilt
        self._refresh_mode()
        self._poses = None
        if answer is not None:
            converged, cut = answer[1], False
            for fault in answer[2]:
                self._fault(fault)
        else:
            converged, cut = self._converge(interrupted)
        passes = 1 + converged
        self.restart_objective = (kept_objective, self.objective())
        keep_restart = self.restart_objective[1] < kept_objective
        log.info("final restart from odometry: objective %.3f incremental, %.3f from odometry: kept %s",
                 kept_objective, self.restart_objective[1], "odometry's" if keep_restart else "the incremental")
        if not keep_restart:
            self.isam, self._theta_ref, self._estimate, self._lc_factor_indices = kept
            self.mode.set_state(kept_mode)
            self._poses = None
        return passes, cut

    def objective(self) -> float:
        """What the graph minimises at the current estimate: the factors' error, plus the mode's
        constant terms the factors leave out (MM's component normalisation)."""
        return float(self.isam.getFactorsUnsafe().error(self._estimate)) + self.mode.objective_offset(self._in_graph)

    def _odometry_guess(self) -> gtsam.Values:
        """The current estimate's variables at a batch solver's start: every keyframe composed
        along the odometry from the first (the anchor's prior mean), every other variable at the
        initial value its mode gives a new loop closure (SC: switch 1)."""
        start = gtsam.Values(self._estimate)
        guess: Dict[int, Pose] = {}
        for edge in self.odometry:
            if not guess and self.keyframe_ordinal.get(edge.source) == 0:
                guess[edge.source] = self._identity()
            if edge.source in guess and edge.target not in guess:
                guess[edge.target] = guess[edge.source].compose(edge.measurement)
        for keyframe, pose in guess.items():
            key = pose_key(keyframe)
            if start.exists(key):
                start.update(key, pose)
        for index in self._in_graph:
            lc = self.loop_closures[index]
            _, extra = self.mode.factors(lc, gaussian_noise(lc.edge.information))
            for key in extra.keys():
                if start.exists(key):
                    start.erase(key)
            start.insert(extra)
        return start

    def _positions(self) -> np.ndarray:
        """Every pose's position, one row per pose: what the convergence test of the final passes watches."""
        return pose_positions(self._estimate, self.dim)

    def _factors_by_slot(self) -> Dict[int, Any]:
        """iSAM2's factors by slot (removed slots left out): what a rebuild starts from."""
        current = self.isam.getFactorsUnsafe()
        return {slot: current.at(slot) for slot in range(current.size()) if current.exists(slot)}

    def _relinearize_all(self) -> bool:
        """Relinearise every factor at the current estimate: a fresh iSAM2 over the same factors
        (factor slots renumbered), kept only when it succeeds with a sane estimate; then the mode's
        refresh (MM's components at the new estimate). A Gauss-Newton step that fails is replaced
        by a damped one (:meth:`_rebuild`); one that raises the objective (more than
        final_error_tolerance of it: undamped Gauss-Newton overshooting far from the optimum) is
        undone and solved by Levenberg-Marquardt from where it started (passes.damped_solve), the
        iSAM2 rebuilt there. Where Gauss-Newton converges this costs one objective per pass."""
        try:
            factors = self._factors_by_slot()
            if not factors:
                return False
            before = self.objective()
            kept = (self.isam, self._theta_ref, self._estimate, self._lc_factor_indices), self.mode.state()
            rebuilt = self._rebuild(factors, self._estimate, self._lc_factor_indices)
            if not self._estimate_is_sane(rebuilt[2], rebuilt[2]):
                raise SolverFault(f"the estimate is not finite or beyond {MAX_ESTIMATE:g} m")
        except Exception as err:  # keep the incremental solution
            self._fault(f"final relinearization failed, kept the incremental estimate: {_text(err)}")
            return False
        self.isam, self._theta_ref, self._estimate, self._lc_factor_indices = rebuilt
        self._refresh_mode()
        self._poses = None
        after = self.objective()
        if not rose(before, after, self.settings.final_error_tolerance):
            return True
        (self.isam, self._theta_ref, self._estimate, self._lc_factor_indices), state = kept
        self.mode.set_state(state)
        self._poses = None
        try:
            graph = gtsam.NonlinearFactorGraph()
            for slot in sorted(factors):
                graph.add(factors[slot])
            start = damped_solve(graph, self._estimate)
            rebuilt = self._rebuild(factors, start, self._lc_factor_indices)
            if not self._estimate_is_sane(rebuilt[2], rebuilt[2]):
                raise SolverFault(f"the estimate is not finite or beyond {MAX_ESTIMATE:g} m")
        except Exception as err:
            self._fault(f"final relinearization raised the objective ({before:.6g} -> {after:.6g}) and the damped "
                        f"step failed, kept the estimate before it: {_text(err)}")
            return False
        log.info("final relinearization raised the objective (%.6g -> %.6g): Levenberg-Marquardt instead", before, after)
        self.isam, self._theta_ref, self._estimate, self._lc_factor_indices = rebuilt
        self._refresh_mode()
        self._poses = None
        return True

    def _rebuild(self, factors: Dict[int, Any], estimate: gtsam.Values, lc_factor_indices: Dict[int, List[int]],
                 cholesky_only: bool = False, qr_first: bool = False):
        """A fresh iSAM2 over ``factors`` (old slot -> factor, in slot order) started at ``estimate``
        (one batch relinearisation; by QR or damped where Gauss-Newton by Cholesky fails:
        passes.robust_fresh_isam, a warning then): (isam, its linearisation point, estimate, ``lc_factor_indices`` renumbered
        to the new slots). Shared by the final relinearisations, the rollback and the batch retry
        of a failed update. ``cholesky_only``: a plain batch step by Cholesky, raising when it fails
        (:meth:`_back_to_cholesky`)."""
        graph = gtsam.NonlinearFactorGraph()
        for slot in sorted(factors):
            graph.add(factors[slot])
        if cholesky_only:
            isam, theta_ref, result, estimate = fresh_isam(graph, estimate, self.settings.relinearize_threshold,
                                                           self.settings.relinearize_skip)
            if not self._estimate_is_sane(estimate, estimate):
                raise SolverFault(f"the estimate is not finite or beyond {MAX_ESTIMATE:g} m")
        else:
            isam, theta_ref, result, estimate, fallback = robust_fresh_isam(
                graph, estimate, self.settings.relinearize_threshold, self.settings.relinearize_skip, self.dim, qr_first)
            if fallback:  # a recovered step (the same factors): a warning, not a fault
                log.warning("batch step of %d factors: %s", graph.size(), fallback)
            if _factorization(isam) == "QR":
                self._cholesky_retry_at = self.updates + self._cholesky_backoff
        moved = dict(zip(sorted(factors), (int(i) for i in result.getNewFactorsIndices())))
        renumbered = {lc: [moved[s] for s in slots if s in moved] for lc, slots in lc_factor_indices.items()}
        return isam, theta_ref, estimate, renumbered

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

    def _back_to_cholesky(self) -> None:
        """A QR iSAM2 left by a fault (:data:`CHOLESKY_RETRY_UPDATES`) rebuilt by Cholesky at the
        current estimate (one batch step) once its updates are due; when Cholesky still finds the
        system indeterminate, the QR iSAM2 stays twice as long."""
        if _factorization(self.isam) != "QR" or self.updates < self._cholesky_retry_at:
            return
        try:
            rebuilt = self._rebuild(self._factors_by_slot(), self._estimate, self._lc_factor_indices, cholesky_only=True)
        except Exception as err:
            self._cholesky_backoff *= 2
            self._cholesky_retry_at = self.updates + self._cholesky_backoff
            log.info("the iSAM2 stays QR for %d updates: %s", self._cholesky_backoff, _text(err))
            return
        self._cholesky_since = self.updates
        self.isam, self._theta_ref, self._estimate, self._lc_factor_indices = rebuilt
        self._refresh_mode()
        self._poses = None

    def _update(self, group: int) -> UpdateReport:
        start = time.perf_counter()
        self._back_to_cholesky()
        batch = [entry for entry in self._queue if entry[0] == group]
        self._queue = [entry for entry in self._queue if entry[0] != group]
        self._next_group = group + 1

        odometry = [edge for _, edge, lc in batch if lc is None]
        new_lcs = [lc for _, _, lc in batch if lc is not None]
        faults = len(self.faults)
        try:
            graph, values, keyframes = self._odometry_graph(odometry)
        except Exception as err:  # e.g. its source keyframe was left out by an earlier fault
            self._fault(f"group {group}: odometry cannot be built, left out: {_text(err)}")
            self.rejected["solver_error"] += 1
            graph, values, keyframes, odometry = gtsam.NonlinearFactorGraph(), gtsam.Values(), 0, []

        view = self._view()
        try:
            selection = self.mode.select(new_lcs, view)
        except Exception as err:  # a mode's own solve (RRR) failed: its new loop closures are refused
            self._fault(f"group {group}: {self.mode.name}.select failed: {_text(err)}")
            selection = Selection()
            self._isolate([lc.index for lc in new_lcs])
        changed = self._apply(graph, values, selection, [lc.index for lc in new_lcs], odometry)
        self.updates += 1
        self.odometry.extend(odometry)
        return UpdateReport(group, keyframes, len(selection.add), len(selection.remove),
                            time.perf_counter() - start, changed, *self._faults_since(faults))

    def _view(self) -> GraphView:
        return GraphView(self.odometry, self._estimate, self.loop_closures, self.newest_keyframe,
                         self.isam.getFactorsUnsafe, self.isam.jointMarginalCovariance)

    def _finish_mode(self, interrupted: Optional[Callable[[], bool]] = None) -> Tuple[List[UpdateReport], bool]:
        """End of a stream: apply what the mode still has to decide (RRR's open clusters), one
        selection per round, until it has nothing left (or MAX_FINISH_ROUNDS); the reports, and
        whether ``interrupted`` cut the rounds short."""
        reports = []
        self._mode_unfinished = False
        for rounds in range(MAX_FINISH_ROUNDS):
            if rounds and interrupted is not None and interrupted():  # asked between rounds only
                self._mode_unfinished = True
                return reports, True
            start = time.perf_counter()
            view = self._view()
            selection = self.mode.finish(view)
            if selection.empty():
                if selection.more:  # a bounded slice that changed nothing: the next one
                    continue
                break
            faults = len(self.faults)
            changed = self._apply(gtsam.NonlinearFactorGraph(), gtsam.Values(), selection, [])
            self.updates += 1
            reports.append(UpdateReport(self._next_group, 0, len(selection.add), len(selection.remove),
                                        time.perf_counter() - start, changed, *self._faults_since(faults)))
        return reports, False

    def _apply(self, graph, values, selection: Selection, touched: List[int], odometry: List[Edge] = ()) -> List[int]:
        """One iSAM2 update (see :meth:`_apply_unsafe`) that never raises.

        A failed update (any GTSAM exception: indeterminate system, NaN error; or an estimate that
        is not finite / leaves MAX_ESTIMATE) is rolled back to the last good graph and values and
        tried again in batch (:meth:`_attempt`: the same factors, nothing lost). When that fails
        too, the offending factors are isolated: the group goes in without its new loop closures,
        and these one at a time; a loop closure that still fails is refused (rejected,
        ``solver_error``). Odometry that fails on its own is folded with unit information (counted
        too): every keyframe created gets a value, the map is never cut short."""
        try:
            return self._attempt(graph, values, selection, touched,
                                 f"update of {graph.size()} factors + {len(selection.add)} loop closures")
        except Exception as err:
            self._fault(f"update of {graph.size()} factors + {len(selection.add)} loop closures failed, "
                        f"rolled back: {_text(err)}")
        rest = Selection(add=[], remove=list(selection.remove), decided=list(selection.decided))
        changed: List[int] = []
        try:
            changed = self._attempt(graph, values, rest, [], "update without its new loop closures")
        except Exception as err:
            if not odometry:
                self._fault(f"update failed without its new loop closures too, rolled back: {_text(err)}")
                self.rejected["solver_error"] += 1
            else:
                changed = self._fold_weak_odometry(odometry, rest, err)
        empty = gtsam.NonlinearFactorGraph()
        for index in selection.add:
            try:
                changed += self._attempt(empty, gtsam.Values(), Selection(add=[index]), [index], f"loop closure {index}")
            except Exception as err:
                edge = self.loop_closures[index].edge
                self._fault(f"loop closure {index} ({edge.source} -> {edge.target}) isolated: {_text(err)}")
                changed += self._isolate([index])
        return changed

    def _fold_weak_odometry(self, odometry: List[Edge], rest: Selection, err: Exception) -> List[int]:
        """The group's odometry, which failed with its own information, folded with unit
        information (a weak factor: the keyframes get their values, composed along it); a fault,
        counted as solver_error."""
        self.rejected["solver_error"] += 1
        span = f"odometry {odometry[0].source}..{odometry[-1].target}"
        fallback, fallback_values, _ = self._odometry_graph(odometry, fallback=True)
        try:
            changed = self._attempt(fallback, fallback_values, rest, [], f"{span} with unit information")
        except Exception as err2:
            # not met in practice: the graph before this update was just solved, and a batch step
            # falls back to Levenberg-Marquardt and QR
            self._fault(f"{span} failed even with unit information, left out: {_text(err2)}")
            return []
        self._fault(f"{span} failed ({_text(err)}); folded with unit information instead")
        return changed

    def _attempt(self, graph, values, selection: Selection, touched: List[int], what: str) -> List[int]:
        """:meth:`_transaction`, and when it fails (rolled back) the same update once more in batch:
        a fresh iSAM2 over every factor, by QR or damped where Cholesky fails there too
        (passes.robust_fresh_isam). GTSAM's Cholesky calls well-posed systems indeterminate, by a
        test on R's diagonal that depends on the elimination order (CSAIL's odometry of
        information eigenvalues 4e8 and 44 at keyframes 91-100: incrementally, and in a batch step
        by Cholesky too; SC's and DCS's graphs with outliers there, often). A fault line when the
        batch retry was needed; raises the incremental error when it failed too."""
        cholesky = _factorization(self.isam) == "CHOLESKY"
        try:
            return self._transaction(graph, values, selection, touched)
        except Exception as err:
            first = err
        # Cholesky's indeterminate test fails incrementally where a batch Cholesky step passes (an
        # odometry gap's unknown step: every later update of ais2klinik did): retry by QR and stay
        # there; each such failure soon after going back to Cholesky doubles the stay
        self._retry_by_qr = cholesky and "Indeterminate" in str(first)
        if self._retry_by_qr:
            soon = self.updates - self._cholesky_since <= self._cholesky_backoff
            self._cholesky_backoff = self._cholesky_backoff * 2 if soon else CHOLESKY_RETRY_UPDATES
        try:
            changed = self._transaction(graph, values, selection, touched, batch=True)
        except Exception as err:
            log.debug("%s: the batch retry failed too: %s", what, _text(err))
            raise first
        finally:
            self._retry_by_qr = False
        self._fault(f"{what} failed incrementally, rolled back and solved in batch: {_text(first)}", recovered=True)
        return changed

    def _transaction(self, graph, values, selection: Selection, touched: List[int], batch: bool = False) -> List[int]:
        """:meth:`_apply_unsafe`, rolled back (and re-raised) when it fails. ``batch``: its iSAM2
        updates are fresh iSAM2s over every factor (:meth:`_batch_update`)."""
        tx = _Transaction(self.isam.getFactorsUnsafe().size(), self._estimate, dict(self._lc_factor_indices),
                          set(self._in_graph), isam=(self.isam, self._theta_ref) if batch else None)
        self._tx = tx
        self._batch = batch
        try:
            return self._apply_unsafe(graph, values, selection, touched)
        except Exception:
            self._rollback(tx)
            raise
        finally:
            self._tx = None
            self._batch = False

    def _isam_update(self, graph, values, remove: List[int]):
        """iSAM2 update that remembers the factors it removes (for a rollback)."""
        if self._batch:
            return self._batch_update(graph, values, remove)
        if self._tx is not None and remove:
            factors = self.isam.getFactorsUnsafe()
            for slot in remove:
                if slot not in self._tx.removed and factors.exists(slot):
                    self._tx.removed[slot] = factors.at(slot)
        return self.isam.update(graph, values, remove)

    def _batch_update(self, graph, values, remove: List[int]) -> "_NewFactors":
        """An iSAM2 update as a fresh iSAM2 over the factors kept and ``graph``'s, started at the
        estimate and ``values`` (:meth:`_rebuild`); ``self.isam`` is replaced, not changed.
        ``_lc_factor_indices`` is renumbered; the slots of ``graph``'s factors are returned as an
        update's result gives them."""
        factors = self._factors_by_slot()
        for slot in remove:
            factors.pop(slot, None)
        base = self.isam.getFactorsUnsafe().size()
        for i in range(graph.size()):
            factors[base + i] = graph.at(i)
        start = gtsam.Values(self._estimate)
        start.insert(values)
        self.isam, self._theta_ref, self._estimate, renumbered = self._rebuild(
            factors, start, {**self._lc_factor_indices, -1: [base + i for i in range(graph.size())]},
            qr_first=self._retry_by_qr)
        new_slots = renumbered.pop(-1)
        self._lc_factor_indices = renumbered
        return _NewFactors(new_slots)

    def _rollback(self, tx: _Transaction) -> None:
        """A new iSAM2 from the factors in the graph before the failed update (those it removed put
        back, those it added dropped) and the last good estimate; factor slots are renumbered. The
        rebuild falls back to QR and Levenberg-Marquardt (:meth:`_rebuild`): when it was a plain
        Cholesky step it could raise itself and leave the failed iSAM2 in place, holding the
        group's factors but not its keyframes' values (CSAIL + 1000 outliers, DCS and MM: every
        later update failed, then the flush's objective() raised). After a batch retry the iSAM2
        before it is put back as it was."""
        if tx.isam is not None:
            self.isam, self._theta_ref = tx.isam
            self._estimate, self._lc_factor_indices = tx.estimate, dict(tx.lc_factor_indices)
            self._in_graph = set(tx.in_graph)
            self._poses = None
            return
        current = self.isam.getFactorsUnsafe()
        factors: Dict[int, Any] = {}
        for slot in range(tx.size):
            factor = tx.removed.get(slot)
            if factor is None and slot < current.size() and current.exists(slot):
                factor = current.at(slot)
            if factor is not None:
                factors[slot] = factor
        self.isam, self._theta_ref, self._estimate, self._lc_factor_indices = self._rebuild(
            factors, tx.estimate, tx.lc_factor_indices)
        self._in_graph = set(tx.in_graph)
        self._poses = None

    def _estimate_is_sane(self, estimate: gtsam.Values, new_values: gtsam.Values) -> bool:
        """Every pose, and every other variable this update created (a switch...), finite and
        within MAX_ESTIMATE."""
        return estimate_is_sane(estimate, new_values, self.dim)

    def _fault(self, message: str, recovered: bool = False) -> None:
        """One solver fault; ``recovered``: the batch retry solved the same update (a warning, not an error)."""
        (log.warning if recovered else log.error)("solver fault: %s [solver_error]", message)
        self.faults.append(message)
        self._fault_recovered.append(recovered)

    def _faults_since(self, n: int) -> Tuple[Optional[str], bool]:
        """UpdateReport's ``error`` and ``recovered`` for the faults after the first ``n``."""
        return "; ".join(self.faults[n:]) or None, all(self._fault_recovered[n:])

    def _isolate(self, indices: List[int]) -> List[int]:
        """Loop closures the solver cannot take: rejected for good and counted as solver_error."""
        for index in indices:
            self._isolated.add(index)
            self._in_graph.discard(index)
            self._lc_factor_indices.pop(index, None)
            self.decisions[index] = Decision(State.REJECTED, 0.0)
            self.rejected["solver_error"] += 1
        return list(indices)

    def _apply_unsafe(self, graph, values, selection: Selection, touched: List[int]) -> List[int]:
        """One iSAM2 update: the group's new factors plus the selection's loop closures in, the
        removed ones out; then re-decide what was touched. Returns the changed decisions.
        ``graph`` and ``values`` are not modified (a retry reuses them)."""
        base = graph
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(base)
        values = gtsam.Values(values)
        selection = Selection([i for i in selection.add if i not in self._isolated], list(selection.remove),
                              list(selection.decided))
        factor_owner: List[Optional[int]] = [None] * graph.size()
        for index in selection.add:
            lc = self.loop_closures[index]
            factors, extra = self.mode.factors(lc, gaussian_noise(lc.edge.information))
            for f in factors:
                graph.add(f)
                factor_owner.append(index)
            values.insert(extra)
        remove: List[int] = []
        for index in selection.remove:  # before the new slots are recorded: an index in both is replaced
            remove.extend(self._lc_factor_indices.pop(index, []))
            self._in_graph.discard(index)

        result = self._isam_update(graph, values, remove)
        self._record_factor_indices(result, factor_owner)
        self._in_graph.update(selection.add)
        if selection.add or selection.remove:
            for _ in range(self.settings.extra_iterations):
                self.isam.update()
        self._estimate = self.isam.calculateEstimate()
        self._refresh_mode()
        if not self._estimate_is_sane(self._estimate, values):
            raise SolverFault(f"the estimate is not finite or beyond {MAX_ESTIMATE:g} m (ill-conditioned update)")
        self._poses = None
        return self._update_decisions(touched + list(selection.add) + list(selection.remove) + list(selection.decided))

    def _odometry_graph(self, odometry: List[Edge], fallback: bool = False):
        """Factors and initial values of a group's odometry; (graph, values, keyframes created).
        ``fallback``: unit information instead of the edges' own (after a solver fault)."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        new_poses: Dict[int, Pose] = {}
        keyframes = 0
        for edge in odometry:
            if fallback:
                edge = Edge(edge.source, edge.target, edge.measurement, np.eye(tangent_dim(self.dim)), edge.kind, edge.stamp)
            keyframes += self._add_odometry(edge, graph, values, new_poses)
        return graph, values, keyframes

    def _add_odometry(self, edge: Edge, graph, values, new_poses: Dict[int, Pose]) -> int:
        """Odometry factor, and the new keyframe's initial guess composed from its source."""
        created = 0
        for keyframe in (edge.source, edge.target):
            if keyframe in new_poses or self._estimate.exists(pose_key(keyframe)):
                continue
            if keyframe == edge.source and self.keyframe_ordinal.get(keyframe) != 0:  # never silently re-anchor
                raise SolverFault(f"odometry {edge.source}->{edge.target}: keyframe {keyframe} is not in the graph yet")
            if keyframe == edge.source:  # only the very first keyframe: anchor it
                pose = self._identity()
                noise = gtsam.noiseModel.Isotropic.Sigma(tangent_dim(self.dim), self.settings.prior_sigma)
                graph.add(prior_factor(pose_key(keyframe), pose, noise))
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
            result = self._isam_update(graph, gtsam.Values(), remove)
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
            if index in self._isolated:
                continue
            decision = self.mode.decide(self.loop_closures[index], self._estimate, index in self._in_graph)
            old = self.decisions.get(index)
            if old is None or old.state is not decision.state or abs(old.weight - decision.weight) > 1e-3:
                changed.append(index)
            self.decisions[index] = decision
        return changed

    # -------------------------------------------------------------- answers
    def folded_keyframes(self) -> int:
        """How many keyframes are in iSAM2 (the first, and one per folded odometry edge), without
        reading every pose out of the estimate as :meth:`poses` does (the live status asks often)."""
        return len(self.odometry) + 1 if self.odometry else 0

    def poses(self) -> Dict[int, Pose]:
        """The current estimate of every keyframe folded into iSAM2."""
        if self._poses is None:
            self._poses = self._read_poses(self._estimate)
        return dict(self._poses)

    def estimate(self) -> gtsam.Values:
        return self._estimate

    def in_graph(self, index: int) -> bool:
        return index in self._in_graph


def _factorization(isam: gtsam.ISAM2) -> str:
    return isam.params().getFactorization()


def _is_id(k) -> bool:
    return isinstance(k, (int, np.integer)) and not isinstance(k, (bool, np.bool_))


def _in_range(edge: Edge) -> bool:
    """Translation and information within the sanity bounds (finite and PD already checked)."""
    m = edge.measurement.matrix()
    if float(np.abs(m[:-1, -1]).max()) > MAX_TRANSLATION:
        return False
    return float(np.linalg.eigvalsh(np.asarray(edge.information, dtype=float)).max()) <= MAX_INFORMATION
