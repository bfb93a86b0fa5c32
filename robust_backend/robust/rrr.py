"""`rrr`: Realizing, Reversing, Recovering (Latif, Cadena & Neira, RSS 2012 / IJRR 2013), incremental.

RRR never touches the solver's cost function: it decides which loop closures go into the graph.
Loop closures are grouped into clusters as they arrive (a window of ``10 s * odometry_rate /
place_recognition_rate`` keyframes, RRR's ``clusteringThreshold``; rate 0: every loop closure its
own cluster); a cluster is tested once it is closed:

* **intra-cluster**: odometry + the cluster alone, solved from odometry (over composed odometry,
  :meth:`.rrr_chain.OdometryChain.intra_solve`); the cluster is rejected when its total chi2
  exceeds its bound, else its links over the per-link bound are dropped for good;
* **inter-cluster**: the surviving links jointly with the accepted clusters (``rrr.joint_test``:
  ``rrr``, the default, is RRR's pair of tests plus its candidate condition; ``sum``,
  ``candidates``, ``each``); when it fails the cluster with the worst consistency index is dropped
  and the rest tested again. That may revoke an accepted cluster ("reversing"); rejected clusters
  are tested again once the estimate has moved towards them ("recovering").

Options that are not RRR's: ``rrr.joint_drop`` and ``rrr.joint_every`` (fewer joint solves),
``rrr.intra_drops`` (a failed intra test drops its worst link and tests the rest again);
``rrr.intra_worker`` runs half of a batch of intra tests in :mod:`.rrr_worker` (same verdicts).
The work per update is bounded (``rrr.max_clusters_per_update`` intra tests,
``rrr.max_solves_per_update`` joint solves over only the part of the graph the candidates can
influence, :func:`components`, from the live estimate), so the stream never waits for a backlog.
Clusters still open at the end of a stream, and any backlog, are tested by :meth:`RRRMode.finish`
in finish rounds (what one unbounded pass over the backlog decides) cut into slices bounded the
same way; the graph calls it at flush while it returns ``Selection.more``. Chi2 conventions follow
the RRR code (github.com/ylatif/rrr, 2012): ``r^T Omega r``, ``d - 1`` degrees of freedom per
link, ``d * n - 1`` per set of n edges, a cluster's total over all odometry edges plus its links.

The tests in full, why each option exists and what they measured: docs/rrr.md.
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import gtsam

from ..core.edges import Edge
from . import params as P
from .base import Decision, GraphView, LoopClosure, RobustMode, Selection, State, between_factor, pose_key, selection_of
from .rrr_chain import IntraOutcome, OdometryChain
from .rrr_worker import IntraWorker, WorkerFailed

log = logging.getLogger(__name__)

#: The time span RRR's clustering threshold stands for (``t_g`` in the RRR code).
CLUSTER_SECONDS = 10.0

#: What the inter-cluster (joint) test bounds besides RRR's two sums (all links; whole graph).
JOINT_TESTS = ("rrr", "sum", "candidates", "each")

#: How the intra-cluster test holds the odometry between the poses its links touch.
INTRA_ODOMETRY = ("composed", "full")

#: What a failed joint test drops before the next solve (``rrr.joint_drop``, RRRMode._inter).
JOINT_DROPS = ("worst", "incompatible")

DEFAULTS: Dict[str, Any] = {
    "rrr.cluster_window": -1,  # keyframes; < 0: derived from the two rates below
    "rrr.odometry_rate": 5.0,  # Hz, Table II (real datasets; 0 for Manhattan, Ring, RingCity)
    "rrr.place_recognition_rate": 1.0,  # Hz, Table II
    "rrr.chi2_quantile": 0.95,
    "rrr.intra_iterations": 4,  # Gauss-Newton iterations of the intra-cluster solve
    "rrr.joint_iterations": 4,  # ... of the inter-cluster (joint) solve
    "rrr.joint_test": "rrr",  # rrr | sum | candidates | each: see RRRMode._joint
    "rrr.joint_drop": "worst",  # worst (paper) | incompatible: see RRRMode._inter
    "rrr.joint_every": 1,  # updates between joint tests (1: every update, as RRR): see RRRMode._work
    "rrr.intra_drops": 0,  # a failed intra test rejects the cluster (0, paper) or drops its worst link, this many times: see OdometryChain.intra
    "rrr.max_clusters_per_update": 10,  # clusters entering a test per update
    "rrr.max_solves_per_update": 4,  # joint solves per update
    "rrr.retest_ratio": 0.5,  # re-test a rejected cluster once its chi2 fell below this share
    "rrr.intra_odometry": "composed",  # composed | full: see OdometryChain.intra_solve
    "rrr.final_restart": True,  # the final graph also solved from odometry, as RRR's batch solve: see RRRMode
    "rrr.intra_worker": True,  # split batches of intra tests with a second process: see RRRMode._intra_batch
}

#: A batch of intra tests goes half to the worker only when their spans add up to this many
#: keyframes: below it the solves take less time than the messages (City10000's tests span
#: thousands of keyframes each).
WORKER_MIN_SPAN = 2000

#: The parameter table's descriptions (docs/parameters.md; parameters.py reads them).
DESCRIPTIONS: Dict[str, str] = {
    "rrr.cluster_window": "RRR cluster window in keyframes (< 0: 10 s * odometry_rate / place_recognition_rate)",
    "rrr.odometry_rate": "RRR: odometry rate in Hz (paper Table II; 0 = every loop closure its own cluster)",
    "rrr.place_recognition_rate": "RRR: place recognition rate in Hz (paper Table II)",
    "rrr.chi2_quantile": "RRR: quantile of the chi2 bounds of every test",
    "rrr.intra_iterations": "RRR: Gauss-Newton iterations of the intra-cluster solve",
    "rrr.joint_iterations": "RRR: Gauss-Newton iterations of the joint (inter-cluster) solve",
    "rrr.joint_test": "RRR joint test: rrr (paper) | sum | candidates | each (robust/rrr.py)",
    "rrr.joint_drop": "RRR: a failed joint test drops the worst cluster (paper) | every incompatible candidate at once",
    "rrr.joint_every": "RRR: updates between joint tests (1 = every update; more: fewer, larger joint tests)",
    "rrr.intra_drops": "RRR: a failed intra test rejects its cluster (0, paper) or drops the worst link and tests the rest again, at most this many times",
    "rrr.max_clusters_per_update": "RRR: clusters entering a test per update (bounds the work)",
    "rrr.max_solves_per_update": "RRR: joint solves per update (bounds the work)",
    "rrr.retest_ratio": "RRR: a rejected cluster is re-tested once its chi2 at the estimate fell below this share",
    "rrr.intra_odometry": "RRR intra test odometry: composed (first order, checked) | full (paper)",
    "rrr.final_restart": "RRR: at a flush also solve the final graph from the odometry guess, as RRR's batch "
                         "solve does, and keep the lower error (isam2.final_restart for this mode)",
    "rrr.intra_worker": "RRR: run half of a batch of intra tests in a second process (same verdicts; "
                        "with joint_every > 1 they wait for the joint test and run there as one batch)",
}


def _integer(key: str, value: Any, low: int) -> int:
    x = P.number(key, value)
    if x != int(x) or x < low:
        raise ValueError(f"parameter {key}: must be an integer >= {low}, got {value!r}")
    return int(x)


_VALIDATORS = {
    "rrr.cluster_window": lambda k, v: _integer(k, v, -1),
    "rrr.odometry_rate": lambda k, v: P.number(k, v, low=0.0),
    "rrr.place_recognition_rate": lambda k, v: P.number(k, v, low=0.0, low_open=True),
    "rrr.chi2_quantile": lambda k, v: P.number(k, v, low=0.0, high=1.0, low_open=True, high_open=True),
    "rrr.intra_iterations": lambda k, v: _integer(k, v, 1),
    "rrr.joint_iterations": lambda k, v: _integer(k, v, 1),
    "rrr.joint_test": lambda k, v: P.choice(k, v, JOINT_TESTS),
    "rrr.joint_drop": lambda k, v: P.choice(k, v, JOINT_DROPS),
    "rrr.joint_every": lambda k, v: _integer(k, v, 1),
    "rrr.intra_drops": lambda k, v: _integer(k, v, 0),
    "rrr.max_clusters_per_update": lambda k, v: _integer(k, v, 1),
    "rrr.max_solves_per_update": lambda k, v: _integer(k, v, 1),
    "rrr.retest_ratio": lambda k, v: P.number(k, v, low=0.0, high=1.0),
    "rrr.intra_odometry": lambda k, v: P.choice(k, v, INTRA_ODOMETRY),
    "rrr.final_restart": P.boolean,
    "rrr.intra_worker": P.boolean,
}


def cluster_window(odometry_rate: float, place_recognition_rate: float) -> int:
    """RRR's clustering threshold in keyframes: the keyframes of 10 s of odometry per place
    recognition period (``int(10 * odometryRate / placeRecognitionRate)`` in the RRR code)."""
    return int(CLUSTER_SECONDS * odometry_rate / place_recognition_rate)


# ----------------------------------------------------------------------------------- clusters
class ClusterState(enum.Enum):
    OPEN = "open"  # may still grow
    CLOSED = "closed"  # waiting for the intra-cluster test
    CANDIDATE = "candidate"  # passed intra, waiting for the joint test
    ACCEPTED = "accepted"
    REJECTED = "rejected"  # failed the joint test (or revoked): may be recovered
    DEAD = "dead"  # failed the intra-cluster test: final


@dataclass
class Cluster:
    """Loop closures between the same two stretches of trajectory (ordinals, not keyframe ids)."""

    id: int
    members: List[int]
    newer_lo: int
    newer_hi: int
    older_lo: int
    older_hi: int
    last_newer: int
    state: ClusterState = ClusterState.OPEN
    good: List[int] = field(default_factory=list)  # members that passed the per-link test
    tested_version: int = -1  # accepted-set version at its last joint test
    tested_chi2: float = math.inf  # its chi2 at the live estimate when last tested
    span: Tuple[int, int] = (0, 0)  # odometry span of ``good`` (set when it passes intra)
    links: Any = None  # gtsam graph of the ``good`` links (set when it passes intra)


def range_distance(value: int, lo: int, hi: int) -> int:
    """Keyframes from ``value`` to the range [lo, hi] (0 inside)."""
    return max(lo - value, 0, value - hi)


def components(intervals: Sequence[Tuple[int, int]], wanted: Iterable[int]) -> List[List[int]]:
    """Indices of ``intervals`` (odometry spans ``(lo, hi)`` of clusters) grouped into the pieces of
    the graph they make, keeping only the pieces that hold one of ``wanted``.

    An odometry edge that no loop spans is a bridge: the least-squares problem splits there, so a
    joint test needs only the pieces the candidates are in. Pieces never share a pose: two spans
    that only touch (one ends where the other starts) are one piece, since the joint solve holds
    each pose once (a shared pose is a cut vertex, so splitting there would also be exact).
    """
    order = sorted(range(len(intervals)), key=lambda i: intervals[i])
    pieces: List[List[int]] = []
    reach = -math.inf
    for i in order:
        lo, hi = intervals[i]
        if not pieces or lo > reach:
            pieces.append([i])
            reach = hi
        else:
            pieces[-1].append(i)
            reach = max(reach, hi)
    wanted = set(wanted)
    return [p for p in pieces if wanted.intersection(p)]


@dataclass
class JointResult:
    """One joint solve: each cluster's chi2 (sum over its links) and the tests' outcome."""

    errors: Dict[int, float]
    links: Dict[int, int]
    best_link: Dict[int, float]  # the smallest chi2 of one of its links
    piece: Dict[int, int]  # which piece of the graph each cluster was solved in
    total: float
    ok: bool


@dataclass
class FinishRound:
    """One end-of-stream round in progress (see the module doc): the estimate its joint solves
    start from, and the joint test's remaining candidates once formed."""

    estimate: gtsam.Values
    group: Optional[List[int]] = None


class RRRMode(RobustMode):
    name = "rrr"

    def __init__(self, dim: int, params: Mapping[str, Any] | None = None) -> None:
        super().__init__(dim, params)
        cfg = P.read("rrr", params, DEFAULTS, _VALIDATORS)
        self.config = cfg
        # RRR's graph is plain Gaussian, so of two solutions of it the lower error is the better one;
        # the published RRR solves its final graph in batch from odometry, while the live iSAM2
        # estimate, bent by every accept and revoke on the way, can sit in another basin:
        # City10000 + 1000 random, 8.60 m (error 27174) incremental, 2.23 m with the restart
        self.final_restart = cfg["rrr.final_restart"]
        window = cfg["rrr.cluster_window"]
        if window < 0:
            window = cluster_window(cfg["rrr.odometry_rate"], cfg["rrr.place_recognition_rate"])
        self.window: int = window
        # the odometry by keyframe ordinal and the loop closures' factors: what every test solves over
        self.chain = OdometryChain(dim, cfg)
        self.link_bound = self.chain.link_bound
        self._odometry_edges: List[Edge] = []  # what the chain was fed, in order (for the worker)
        self._worker: Optional[IntraWorker] = None  # started by the first batch worth it
        self._use_worker: bool = cfg["rrr.intra_worker"]
        # loop closures and clusters
        self._lcs: Dict[int, LoopClosure] = {}
        self._unclustered: List[LoopClosure] = []
        self._cluster_of: Dict[int, int] = {}
        self._state: Dict[int, State] = {}
        self.clusters: List[Cluster] = []
        self._open: List[int] = []
        self._closed: List[int] = []  # FIFO waiting for the intra test
        self._candidates: List[int] = []  # FIFO waiting for the joint test
        self._accepted: List[int] = []
        self._version = 0  # bumped whenever the accepted set changes
        self._in_graph: set = set()
        self._changed: set = set()  # loop closures whose state changed since the last selection
        self._round: Optional[FinishRound] = None  # the end-of-stream round in progress
        self._updates = 0  # select() calls (rrr.joint_every)
        self.stats: Dict[str, int] = {"intra_tests": 0, "intra_composed": 0, "intra_in_worker": 0,
                                      "joint_solves": 0, "revoked": 0, "recovered": 0}

    # ------------------------------------------------------------------ RobustMode interface
    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        e = lc.edge
        return [between_factor(e, noise, pose_key(e.source), pose_key(e.target))], gtsam.Values()

    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        state = self._state.get(lc.index, State.PENDING)
        if state is State.ACCEPTED and in_graph:
            return Decision(State.ACCEPTED, 1.0)
        if state is State.REJECTED:
            return Decision(State.REJECTED, 0.0)
        return Decision(State.PENDING, 0.0)

    def select(self, new: Sequence[LoopClosure], view: GraphView) -> Selection:
        """Cluster the new loop closures, close clusters whose window has passed, test (bounded)."""
        self._sync(view)
        self._unclustered.extend(new)
        self._cluster_pending()
        self._close(self.chain.newest())
        if self._round is not None:  # a finish round cut short (the graph's round limit): its
            if self._round.group:    # untested candidates wait, as over-budget ones do
                self._candidates = self._round.group + self._candidates
            self._round = None
        return self._work(view)

    def finish(self, view: GraphView) -> Selection:
        """End of the stream: close every open cluster and run the backlog in bounded slices (module
        doc), one slice per call; ``more`` asks the graph to call again, an empty selection without
        it means no work is left."""
        self._sync(view)
        self._cluster_pending()
        self._close(math.inf)
        if self._round is None:
            if not (self._closed or self._candidates or self._retest_due()):
                self._stop_worker()  # nothing left; a later batch starts a new one (and feeds it the chain)
                return Selection()
            self._round = FinishRound(gtsam.Values(view.estimate))
        selection = self._finish_slice()
        selection.more = True  # the next call finds out whether work is left
        return selection

    def _finish_slice(self) -> Selection:
        """One bounded slice of the finish round in progress: intra tests of closed clusters, then
        (once none is left) the round's joint test, ``rrr.max_solves_per_update`` solves at a time."""
        round_ = self._round
        accepted_before = set(self._accepted)
        self._intra_closed(self.config["rrr.max_clusters_per_update"])
        if not self._closed:
            if round_.group is None:
                group, self._candidates = self._candidates, []
                group.extend(self._recoverable(round_.estimate, math.inf))
                self._prepare(group, round_.estimate)
                round_.group = group
            if round_.group:
                round_.group = self._inter(round_.group, round_.estimate, self.config["rrr.max_solves_per_update"])
            if not round_.group:
                self._round = None
        return self._selection(accepted_before)

    def _retest_due(self) -> bool:
        """A rejected cluster has not been looked at since the accepted set last changed."""
        return any(c.state is ClusterState.REJECTED and c.tested_version != self._version for c in self.clusters)

    def cluster_of(self, lc_index: int) -> int:
        """Cluster id of a loop closure (-1 while it waits for its keyframes' odometry)."""
        return self._cluster_of.get(lc_index, -1)

    def state_of(self, lc_index: int) -> State:
        return self._state.get(lc_index, State.PENDING)

    # ----------------------------------------------------------------------------- odometry
    def _sync(self, view: GraphView) -> None:
        """Take the odometry the graph has folded in since the last call (creation order)."""
        for edge in view.odometry[len(self._odometry_edges):]:
            self.chain.add_odometry(edge)
            self._odometry_edges.append(edge)

    # --------------------------------------------------------------------------- clustering
    def _cluster_pending(self) -> None:
        """Cluster loop closures, in arrival order, once both their keyframes have odometry."""
        waiting = []
        for lc in self._unclustered:
            if lc.edge.source in self.chain.ordinal and lc.edge.target in self.chain.ordinal and not waiting:
                self._assign(lc)
            else:
                waiting.append(lc)
        self._unclustered = waiting

    def _assign(self, lc: LoopClosure) -> None:
        older, newer = self.chain.add_loop_closure(lc.index, lc.edge)
        self._lcs[lc.index] = lc
        self._state[lc.index] = State.PENDING
        cluster = self._joinable(older, newer)
        if cluster is None:
            cluster = Cluster(len(self.clusters), [], newer, newer, older, older, newer)
            self.clusters.append(cluster)
            if self.window > 0:
                self._open.append(cluster.id)
            else:  # rate 0: singletons, nothing can join
                cluster.state = ClusterState.CLOSED
                self._closed.append(cluster.id)
        cluster.members.append(lc.index)
        cluster.newer_lo, cluster.newer_hi = min(cluster.newer_lo, newer), max(cluster.newer_hi, newer)
        cluster.older_lo, cluster.older_hi = min(cluster.older_lo, older), max(cluster.older_hi, older)
        cluster.last_newer = max(cluster.last_newer, newer)
        self._cluster_of[lc.index] = cluster.id

    def _joinable(self, older: int, newer: int) -> Optional[Cluster]:
        """The most recent open cluster whose both ends are within the window of this one's."""
        if self.window <= 0:
            return None
        for cid in reversed(self._open):
            c = self.clusters[cid]
            if (range_distance(newer, c.newer_lo, c.newer_hi) <= self.window
                    and range_distance(older, c.older_lo, c.older_hi) <= self.window):
                return c
        return None

    def _close(self, newest: float) -> None:
        """Clusters the window has passed by with no new member are closed (FIFO by closing)."""
        still_open = []
        for cid in self._open:
            c = self.clusters[cid]
            if newest > c.last_newer + self.window:
                c.state = ClusterState.CLOSED
                self._closed.append(cid)
            else:
                still_open.append(cid)
        self._open = still_open

    # ---------------------------------------------------------------------------- the tests
    def _work(self, view: GraphView) -> Selection:
        """One update's bounded work (module doc): intra-test closed clusters, then (every
        ``rrr.joint_every``-th update) joint-test the candidates; returns what changed."""
        accepted_before = set(self._accepted)
        budget = self.config["rrr.max_clusters_per_update"]
        every = self.config["rrr.joint_every"]
        self._updates += 1
        turn = self._updates % every == 0
        if not self._defer_intra():
            self._intra_closed(budget)
        elif turn:  # the intra tests of the updates since the last joint test, as one batch
            self._intra_closed(budget * every)
        if not turn:  # not this update's turn: the candidates wait
            return self._selection(accepted_before)
        budget *= every
        group, self._candidates = self._candidates[:budget], self._candidates[budget:]
        if len(group) < budget:
            group.extend(self._recoverable(view.estimate, budget - len(group)))
        if group:
            self._prepare(group, view.estimate)
            leftover = self._inter(group, view.estimate, self.config["rrr.max_solves_per_update"])
            self._candidates = leftover + self._candidates
        return self._selection(accepted_before)

    def _defer_intra(self) -> bool:
        """With ``rrr.joint_every`` > 1 and the worker allowed, the intra tests wait for the next
        joint test (which is the first to need their verdicts) and run there as one batch, so that
        a batch is large enough to split over the two processes. The joint tests see the same
        candidates in the same order; only the intra verdicts are reported up to
        ``joint_every`` - 1 updates later."""
        return self._use_worker and self.config["rrr.joint_every"] > 1

    def _intra_closed(self, budget: int) -> None:
        """Intra-test up to ``budget`` closed clusters, oldest first (a batch: _intra_batch)."""
        batch = [self.clusters[self._closed.pop(0)] for _ in range(min(budget, len(self._closed)))]
        for cluster, outcome in zip(batch, self._intra_batch(batch)):
            self._intra_decided(cluster, outcome)

    def _intra_batch(self, batch: List[Cluster]) -> List[IntraOutcome]:
        """Each cluster's intra test (odometry + the cluster alone, from odometry: OdometryChain.intra),
        the batch split between this process and the worker (rrr_worker) when it is worth it:
        the same verdicts either way. A worker that fails is given up; its share runs here."""
        remote = self._worker_share(batch)
        if remote:
            try:
                worker = self._worker_for_batch()
                lcs = [(i, self._lcs[i].edge) for k in remote for i in batch[k].members
                       if i not in worker.loop_closures_sent]
                worker.run(self._odometry_edges[worker.odometry_sent:], lcs, [batch[k].members for k in remote])
            except WorkerFailed as err:
                self._give_up_worker(err)
                remote = []
        outcomes: List[Optional[IntraOutcome]] = [None] * len(batch)
        for k, cluster in enumerate(batch):
            if k not in remote:
                outcomes[k] = self.chain.intra(cluster.members)
        if remote:
            try:
                for k, outcome in zip(remote, self._worker.outcomes()):
                    outcomes[k] = outcome
                self.stats["intra_in_worker"] += len(remote)
            except WorkerFailed as err:
                self._give_up_worker(err)
        return [o if o is not None else self.chain.intra(c.members) for o, c in zip(outcomes, batch)]

    def _worker_share(self, batch: List[Cluster]) -> List[int]:
        """Which of the batch go to the worker (positions): none unless there are two or more and
        their spans add up to WORKER_MIN_SPAN keyframes (smaller batches take less time than the
        messages); else a greedy split of the spans (the solve's size) into two equal loads."""
        if not self._use_worker or len(batch) < 2:
            return []
        sizes = [(lambda lo_hi: lo_hi[1] - lo_hi[0] + 1)(self.chain.span(c.members)) for c in batch]
        if sum(sizes) < WORKER_MIN_SPAN:
            return []
        here = there = 0
        remote = []
        for k in sorted(range(len(batch)), key=lambda k: -sizes[k]):
            if there < here:
                remote.append(k)
                there += sizes[k]
            else:
                here += sizes[k]
        return sorted(remote)

    def _worker_for_batch(self) -> IntraWorker:
        if self._worker is None:
            self._worker = IntraWorker(self.dim, self.config)
        return self._worker

    def _give_up_worker(self, err: Exception) -> None:
        log.warning("rrr: %s; the intra tests run in this process from now on", err)
        self._stop_worker()
        self._use_worker = False

    def _stop_worker(self) -> None:
        """End the worker process (at the end of a stream it would only hold memory)."""
        if self._worker is not None:
            self._worker.close()
        self._worker = None

    def _intra_decided(self, cluster: Cluster, outcome: IntraOutcome) -> None:
        """Apply an intra verdict: reject the whole cluster, or keep its good links as a candidate."""
        self.stats["intra_tests"] += 1
        self.stats["intra_composed"] += outcome.composed
        if not outcome.good:
            self._kill(cluster)
            return
        good = outcome.good
        cluster.good = good
        for i in cluster.members:
            if i not in good:
                self._set(i, State.REJECTED)
        cluster.span = self.chain.span(cluster.good)
        cluster.links = gtsam.NonlinearFactorGraph()
        self.chain.add_links(cluster.links, good)
        cluster.state = ClusterState.CANDIDATE
        self._candidates.append(cluster.id)

    def _kill(self, cluster: Cluster) -> None:
        cluster.state = ClusterState.DEAD
        cluster.good = []
        for i in cluster.members:
            self._set(i, State.REJECTED)

    def _recoverable(self, estimate: gtsam.Values, limit: float) -> List[int]:
        """Rejected clusters worth a new joint test: the accepted set changed since their last one
        and the live estimate has come closer to them (their chi2 there fell by retest_ratio)."""
        out = []
        ratio = self.config["rrr.retest_ratio"]
        for c in self.clusters:
            if len(out) >= limit:
                break
            if c.state is not ClusterState.REJECTED or c.tested_version == self._version:
                continue
            chi2 = self._chi2_at(c.good, estimate)
            if chi2 is not None and chi2 < ratio * c.tested_chi2:
                out.append(c.id)
            else:
                c.tested_version = self._version  # not moved closer: wait for the next change
        return out

    def _prepare(self, group: List[int], estimate: gtsam.Values) -> None:
        """Before a joint test: each candidate's chi2 at the estimate (for its later re-tests)."""
        for cid in group:
            c = self.clusters[cid]
            chi2 = self._chi2_at(c.good, estimate)
            c.tested_chi2 = chi2 if chi2 is not None else math.inf

    def _inter(self, group: List[int], estimate: gtsam.Values, max_solves: float) -> List[int]:
        """Joint test of ``group`` (prepared) with the accepted clusters; drop the worst until it
        passes. Returns the candidates left untested when the solve budget ran out (they wait)."""
        candidates = list(group)
        solves = 0
        starts: Dict[tuple, tuple] = {}  # start values per set of pieces (the estimate is fixed here)
        while candidates:
            if solves >= max_solves:
                return candidates
            solves += 1
            result = self._joint(candidates, estimate, starts)
            if result.ok:
                for cid in candidates:
                    self._accept(self.clusters[cid])
                return []
            for cid in self._dropped(result, candidates):
                if cid in candidates:
                    candidates.remove(cid)
                    self._reject(self.clusters[cid])
                else:
                    self._revoke(self.clusters[cid], estimate)
        return []

    def _dropped(self, result: JointResult, candidates: List[int]) -> List[int]:
        """What a failed joint test drops before the next solve: the worst cluster (RRR, a
        candidate or an accepted one), or with ``rrr.joint_drop`` = ``incompatible`` every
        incompatible candidate at once."""
        incompatible = self._incompatible(result, candidates)
        if incompatible and self.config["rrr.joint_drop"] == "incompatible":
            return incompatible
        return [self._worst(result, candidates, incompatible)]

    def _incompatible(self, result: JointResult, candidates: List[int]) -> List[int]:
        """Candidates without a link within the per-link bound in the joint solve (RRR's candidate
        condition; ``rrr.joint_test`` = ``rrr`` only, the other tests have no such condition).

        RRR drops them one per solve, the worst first, since the worst can be what bent the others
        out of their bounds. ``rrr.joint_drop`` = ``incompatible`` drops them all at once: one solve
        instead of one per such candidate, at the risk of rejecting a good cluster that only looked
        incompatible beside an outlier (it is re-tested once the accepted set has changed and the
        estimate has come closer to it, as any rejected cluster)."""
        if self.config["rrr.joint_test"] != "rrr":
            return []
        return [c for c in candidates if result.best_link[c] >= self.link_bound]

    def _worst(self, result: JointResult, candidates: List[int], incompatible: List[int]) -> int:
        """The cluster with the worst consistency index (its chi2 over its own bound).

        As in RRR the worst candidate goes, except that an accepted cluster is revoked when it is
        the worst of all, breaks its own bound, and the candidates in its piece of the graph hold
        more links than it does: more evidence against it than for it."""
        index = {cid: result.errors[cid] / self.chain.edges_bound(result.links[cid]) for cid in result.errors}
        # RRR's candidates are the clusters with a link within the per-link bound: one without any
        # (``incompatible``, from _incompatible) is the first to go
        if incompatible:
            return max(incompatible, key=index.__getitem__)
        worst = max(index, key=index.__getitem__)
        if worst not in candidates and index[worst] > 1.0:
            piece = result.piece[worst]
            support = sum(result.links[c] for c in candidates if result.piece[c] == piece)
            if support > result.links[worst]:
                return worst
        return max(candidates, key=index.__getitem__)

    def _joint(self, candidates: List[int], estimate: gtsam.Values,
               starts: Optional[Dict[tuple, tuple]] = None) -> JointResult:
        """Solve odometry + accepted + candidates on the graph pieces the candidates touch, from
        the live estimate, and apply the joint tests there (``rrr.joint_test``, module doc).
        ``starts`` caches the start values per set of pieces while ``estimate`` stays the same."""
        self.stats["joint_solves"] += 1
        ids = self._accepted + candidates
        spans = [self.clusters[c].span for c in ids]
        wanted = range(len(self._accepted), len(ids))
        pieces = components(spans, wanted)
        ranges = tuple((min(spans[i][0] for i in piece), max(spans[i][1] for i in piece)) for piece in pieces)
        start = starts.get(ranges) if starts is not None else None
        if start is None:
            start = self.chain.initial(ranges, estimate)
            if starts is not None:
                starts[ranges] = start
        values, anchors = start
        graph = gtsam.NonlinearFactorGraph()
        involved: List[int] = []
        piece_of: Dict[int, int] = {}
        for n, (piece, (lo, hi)) in enumerate(zip(pieces, ranges)):
            graph.push_back(self.chain.chain(lo, hi, anchors[n], cache=True))
            for i in piece:
                cid = ids[i]
                involved.append(cid)
                piece_of[cid] = n
                graph.push_back(self.clusters[cid].links)  # its good links, in order
        result, error = self.chain.solve(graph, values, self.config["rrr.joint_iterations"])
        if result is None:
            return JointResult({c: math.inf for c in involved}, {c: len(self.clusters[c].good) for c in involved},
                               {c: math.inf for c in involved}, piece_of, math.inf, False)
        # a cluster's chi2 in one C++ sum (2 * sum e == sum 2 e exactly); per link only for the
        # candidates, the only ones whose best link is tested
        errors = {c: 2.0 * self.clusters[c].links.error(result) for c in involved}
        best_link = {c: math.inf for c in involved}
        for c in candidates:
            if c in errors:
                best_link[c] = min(2.0 * self.chain.lc_factor[lc].error(result) for lc in self.clusters[c].good)
        links = {c: len(self.clusters[c].good) for c in involved}
        total = 2.0 * error
        n_links = sum(links.values())
        all_links = n_links + sum(len(self.clusters[c].good) for c in self._accepted if c not in links)
        ok = (sum(errors.values()) < self.chain.edges_bound(n_links)
              and total < self.chain.edges_bound(self.chain.odometry_count() + all_links))
        test = self.config["rrr.joint_test"]
        if ok and test == "rrr":
            ok = all(best_link[c] < self.link_bound for c in candidates)
        elif ok and test == "candidates":
            ok = all(errors[c] < self.chain.edges_bound(links[c]) for c in candidates)
        elif ok and test == "each":
            ok = all(errors[c] < self.chain.edges_bound(links[c]) for c in involved)
        return JointResult(errors, links, best_link, piece_of, total, ok)

    # -------------------------------------------------------------------------- decisions
    def _accept(self, cluster: Cluster) -> None:
        if cluster.state is ClusterState.REJECTED:
            self.stats["recovered"] += 1
        cluster.state = ClusterState.ACCEPTED
        cluster.tested_version = self._version
        self._accepted.append(cluster.id)
        self._version += 1
        for i in cluster.good:
            self._set(i, State.ACCEPTED)

    def _reject(self, cluster: Cluster) -> None:
        cluster.state = ClusterState.REJECTED
        cluster.tested_version = self._version
        for i in cluster.good:
            self._set(i, State.REJECTED)

    def _revoke(self, cluster: Cluster, estimate: gtsam.Values) -> None:
        self.stats["revoked"] += 1
        self._accepted.remove(cluster.id)
        self._version += 1
        self._reject(cluster)
        chi2 = self._chi2_at(cluster.good, estimate)
        cluster.tested_chi2 = chi2 if chi2 is not None else math.inf

    def _set(self, lc: int, state: State) -> None:
        if self._state.get(lc) is not state:
            self._state[lc] = state
            self._changed.add(lc)

    def _selection(self, accepted_before: set) -> Selection:
        """Accepted links enter the graph, revoked ones leave it, the rest only change state."""
        add = [i for cid in self._accepted if cid not in accepted_before
               for i in self.clusters[cid].good if i not in self._in_graph]
        remove = sorted(i for i in self._changed if i in self._in_graph and self._state[i] is not State.ACCEPTED)
        return selection_of(add, remove, self._changed, self._in_graph)

    # ----------------------------------------------------------------------------- helpers
    def _chi2_at(self, members: Sequence[int], estimate: gtsam.Values) -> Optional[float]:
        """Summed chi2 of loop closures at ``estimate`` (None when a pose is not in it yet)."""
        total = 0.0
        for i in members:
            e = self._lcs[i].edge
            if not (estimate.exists(pose_key(e.source)) and estimate.exists(pose_key(e.target))):
                return None
            total += 2.0 * self.chain.lc_factor[i].error(estimate)
        return total
