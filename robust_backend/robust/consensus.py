"""`consensus`: a loop closure enters iSAM2 only once the map or its neighbours vouch for it.

Pending and rejected loop closures live outside the graph (no fill-in, memory or latency from
them). Each update, for the loop closures whose keyframes are folded:

1. **agree**: a loop closure whose chi2 against the current estimate, with its covariance scaled
   by ``consensus.agree_scale``, is within the ``consensus.quantile`` bound goes in at once: it
   says what the map already says (the many loop closures of a place revisited after the map
   closed there). Rejected ones are tested again when the accepted set has changed.
2. **group**: the others gather in groups whose two ends lie within ``consensus.window``
   keyframes of the group's (the run of loop closures one revisit produces). Inside a group
   the largest mutually consistent set (:mod:`.pairwise`, PCM's cycle test through the
   odometry) is a candidate once it has ``consensus.min_support`` members.
3. **map test**: the set against what the map says about the relative pose of its keyframes
   (:mod:`.map_path`: the composed measurements along the least uncertain path through the
   odometry and the accepted groups, with their covariance). Where that path is loose (the
   odometry of a long loop alone, covariance trace above ``consensus.loose_ratio`` times the
   loop closure's) a set needs ``consensus.loose_support`` members: outliers that agree by
   chance come in small sets, a revisit in a long run. A set that fails against a path through
   accepted groups with less support than itself, and passes once they are left out, wins:
   those groups are revoked (removed from iSAM2) and the set goes in (maximum consensus, decided
   incrementally).

A group below its support when its window has passed is rejected (re-tested by agree later).
Measurements and the designs tried: docs/consensus.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Set

import gtsam
import numpy as np

from ..core.edges import tangent_dim
from . import params as P
from .base import Decision, GraphView, LoopClosure, RobustMode, Selection, State, between_factor, pose_key
from .chi2 import chi2_quantile
from .map_path import MapPaths
from .pairwise import Link, compose, consistent_set, cycle_chi2, logmap, odometry
from .residuals import Residuals
from .rrr import range_distance
from .rrr_chain import OdometryChain

DEFAULTS: Dict[str, Any] = {
    "consensus.quantile": 0.999,
    "consensus.agree_scale": 4.0,
    "consensus.window": 10,
    "consensus.min_support": 3,
    "consensus.loose_ratio": 25.0,
    "consensus.loose_support": 6,
}
#: The parameter table's descriptions (docs/parameters.md; parameters.py reads them).
DESCRIPTIONS: Dict[str, str] = {
    "consensus.quantile": "consensus: chi2 quantile of every test (agree, pairwise, map)",
    "consensus.agree_scale": "consensus: a loop closure agreeing with the estimate within its covariance x this goes in",
    "consensus.window": "consensus: keyframes within which loop closures of one revisit are grouped",
    "consensus.min_support": "consensus: mutually consistent loop closures a set needs before the map test",
    "consensus.loose_ratio": "consensus: a map path whose covariance trace exceeds the loop closure's x this is loose",
    "consensus.loose_support": "consensus: members a set needs to pass against a loose map path",
}
_VALIDATORS = {
    "consensus.quantile": lambda k, v: P.number(k, v, low=0.5, high=1.0, high_open=True),
    "consensus.agree_scale": lambda k, v: P.number(k, v, low=0.0, low_open=True),
    "consensus.window": lambda k, v: int(P.number(k, v, low=0, high=1e6)),
    "consensus.min_support": lambda k, v: int(P.number(k, v, low=1, high=1000)),
    "consensus.loose_ratio": lambda k, v: P.number(k, v, low=0.0),
    "consensus.loose_support": lambda k, v: int(P.number(k, v, low=1, high=1000)),
}
#: A group's newest this many pending loop closures are searched for a consistent set (pairs grow
#: as its square; one revisit's run is shorter).
MAX_GROUP = 40
#: Conflicting groups the map test may leave out in turn before it gives up on a set.
MAX_CONFLICTS = 4


@dataclass
class Group:
    """Loop closures between the same two stretches of trajectory (chain ordinals)."""

    id: int
    members: List[int]
    older: List[int]  # [lo, hi]
    newer: List[int]
    tried: int = 0  # size of the last set tested (a failed group is tested again when twice as big)
    best: Optional[List[int]] = None  # its largest consistent pending set (None: to be found again)
    accepted: Set[int] = field(default_factory=set)

    def near(self, older: int, newer: int, window: int) -> bool:
        return range_distance(older, *self.older) <= window and range_distance(newer, *self.newer) <= window

    def take(self, older: int, newer: int, index: int) -> None:
        self.members.append(index)
        self.older = [min(self.older[0], older), max(self.older[1], older)]
        self.newer = [min(self.newer[0], newer), max(self.newer[1], newer)]
        self.best = None


@dataclass
class Stats:
    agreed: int = 0  # loop closures taken by the agree test
    sets_tested: int = 0
    sets_passed: int = 0
    by_sets: int = 0  # loop closures taken in a set
    revoked_groups: int = 0
    revoked: int = 0
    expired: int = 0


class ConsensusMode(RobustMode):
    name = "consensus"

    def __init__(self, dim: int, params: Mapping[str, Any] | None = None) -> None:
        super().__init__(dim, params)
        self.config = P.read("consensus", params, DEFAULTS, _VALIDATORS)
        self.dof = tangent_dim(dim)
        self.quantile = self.config["consensus.quantile"]
        self.single_bound = chi2_quantile(self.quantile, self.dof)
        self.agree_bound = self.config["consensus.agree_scale"] * self.single_bound
        self.chain = OdometryChain(dim, {"rrr.chi2_quantile": self.quantile})  # dead reckoning, composed odometry
        self.paths = MapPaths(self.chain)
        self.residuals = Residuals(dim)  # every registered loop closure
        self.stats = Stats()
        self._synced = 0
        self._links: Dict[int, Link] = {}
        self._state: Dict[int, State] = {}
        self._waiting: List[LoopClosure] = []  # a keyframe not folded yet
        self._pending: Dict[int, None] = {}  # registered, undecided (ordered)
        self._rejected: Dict[int, None] = {}
        self._open: List[Group] = []  # groups within their window
        self._groups: List[Group] = []
        self._group_of: Dict[int, Group] = {}
        self._pairs: Dict[tuple, bool] = {}
        self._in_graph: set = set()
        self._changed: set = set()
        self._version = 0  # accepted set changes: rejected ones are re-tested
        self._retested = 0

    # ------------------------------------------------------------------ interface
    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        e = lc.edge
        return [between_factor(e, noise, pose_key(e.source), pose_key(e.target))], gtsam.Values()

    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        state = self._state.get(lc.index, State.PENDING)
        if state is State.ACCEPTED:
            return Decision(State.ACCEPTED, 1.0) if in_graph else Decision(State.REJECTED, 0.0)
        return Decision(state, 0.0)

    def select(self, new: Sequence[LoopClosure], view: GraphView) -> Selection:
        self._sync(view)
        self._waiting.extend(new)
        return self._step(view.estimate, final=False)

    def finish(self, view: GraphView) -> Selection:
        """End of the stream: every window closes; what no set carries is rejected. Called again
        while it takes loop closures (each changes the estimate agree uses)."""
        self._sync(view)
        selection = self._step(view.estimate, final=True)
        selection.more = bool(selection.add)
        return selection

    # ------------------------------------------------------------------ one step
    def _step(self, estimate: gtsam.Values, final: bool) -> Selection:
        self._register(estimate)
        agreed = self._agree(estimate)
        taken = self._sets()
        self._expire(final and not (agreed or taken))
        return self._selection()

    def _sync(self, view: GraphView) -> None:
        """Take the odometry the graph folded since the last call."""
        for edge in view.odometry[self._synced:]:
            self.chain.add_odometry(edge)
            self._synced += 1

    def _register(self, estimate: gtsam.Values) -> None:
        """Loop closures whose keyframes are folded: into the residuals and a group."""
        waiting = []
        for lc in self._waiting:
            e = lc.edge
            if e.source in self.chain.ordinal and e.target in self.chain.ordinal \
                    and estimate.exists(pose_key(e.source)) and estimate.exists(pose_key(e.target)):
                self._add(lc)
            else:
                waiting.append(lc)
        self._waiting = waiting

    def _add(self, lc: LoopClosure) -> None:
        e = lc.edge
        a, b = self.chain.ordinal[e.source], self.chain.ordinal[e.target]
        self._links[lc.index] = Link(a, b, e.measurement, np.linalg.inv(np.asarray(e.information, dtype=float)))
        self.residuals.add(lc)
        self._state[lc.index] = State.PENDING
        self._pending[lc.index] = None
        older, newer = min(a, b), max(a, b)
        window = self.config["consensus.window"]
        group = next((g for g in reversed(self._open) if g.near(older, newer, window)), None)
        if group is None:
            group = Group(len(self._groups), [], [older, older], [newer, newer])
            self._groups.append(group)
            self._open.append(group)
        group.take(older, newer, lc.index)
        self._group_of[lc.index] = group

    # ------------------------------------------------------------------ agree
    def _agree(self, estimate: gtsam.Values) -> List[int]:
        """Pending (and, after the accepted set changed, rejected) loop closures the estimate agrees with."""
        candidates = list(self._pending)
        if self._retested != self._version and self._rejected:
            candidates += list(self._rejected)
            self._retested = self._version
        rows = [self.residuals.row_of[i] for i in candidates]
        chi2 = self.residuals.chi2_rows(estimate, rows)
        agreed = [i for i, x in zip(candidates, chi2) if x <= self.agree_bound]
        for index in agreed:
            self._accept(index)
        self.stats.agreed += len(agreed)
        return agreed

    def _expire(self, everything: bool) -> None:
        """Groups whose window the stream has passed (all: ``everything``): their pending are rejected."""
        newest = self.chain.newest()
        window = self.config["consensus.window"]
        still = []
        for g in self._open:
            if not everything and newest <= g.newer[1] + window:
                still.append(g)
                continue
            for index in g.members:
                if self._state.get(index) is State.PENDING:
                    self._reject(index)
                    self.stats.expired += 1
        self._open = still

    # ------------------------------------------------------------------ sets
    def _sets(self) -> List[int]:
        """Open groups with a consistent set of enough support: what the map test passes goes in."""
        support = self.config["consensus.min_support"]
        taken: List[int] = []
        for g in list(self._open):
            pending = [i for i in g.members if self._state.get(i) is State.PENDING][-MAX_GROUP:]
            if len(pending) < max(support, 2 * g.tried):
                continue
            if g.best is None or any(self._state.get(i) is not State.PENDING for i in g.best):
                g.best = self._consistent(pending)
            if len(g.best) < max(support, 2 * g.tried):
                continue
            g.tried = len(g.best)
            self.stats.sets_tested += 1
            passed = self._map_test(g.best)
            if passed:
                self.stats.sets_passed += 1
                self.stats.by_sets += len(passed)
                for index in passed:
                    self._accept(index)
                taken += passed
        return taken

    def _consistent(self, indices: List[int]) -> List[int]:
        """The largest mutually consistent subset (each pair's cycle test done once). A pair agrees
        when its cycle passes and is tight (covariance trace within ``consensus.loose_ratio``
        times the two loop closures'): a loose cycle passes whatever the links say."""
        def agree(i: int, j: int) -> bool:
            key = (i, j) if i < j else (j, i)
            hit = self._pairs.get(key)
            if hit is None:
                li, lj = self._links[i], self._links[j]
                chi2, spread = cycle_chi2(self.chain, li, lj)
                tight = spread <= self.config["consensus.loose_ratio"] * (np.trace(li.covariance) + np.trace(lj.covariance))
                hit = self._pairs[key] = chi2 <= self.single_bound and tight
            return hit
        return consistent_set(indices, agree)

    def _map_test(self, members: List[int]) -> List[int]:
        """The members that agree with the map's relative pose of their keyframes, when they are
        enough for how loose it is; conflicting groups with less support are left out in turn
        (and revoked when that lets the set pass). Empty: the set does not go in."""
        excluded: Set[int] = set()
        rep = self._links[members[len(members) // 2]]
        for _ in range(MAX_CONFLICTS + 1):
            pose, covariance, groups = self.paths.relative(rep.source, rep.target, excluded)
            passed = [i for i in members if self._against(self._links[i], rep, pose, covariance) <= self.single_bound]
            loose = np.trace(covariance) > self.config["consensus.loose_ratio"] * np.trace(rep.covariance)
            need = self.config["consensus.loose_support"] if loose else self.config["consensus.min_support"]
            if len(passed) >= need:
                for gid in excluded:
                    self._revoke(self._groups[gid])
                return passed
            weaker = [gid for gid in groups if gid not in excluded and len(self._groups[gid].accepted) < len(members)]
            if not weaker:
                return []
            excluded.add(min(weaker, key=lambda gid: len(self._groups[gid].accepted)))
        return []

    def _against(self, link: Link, rep: Link, pose, covariance: np.ndarray) -> float:
        """chi2 of ``link`` against the map's rep.source -> rep.target moved to its own keyframes by
        the odometry between them (a few keyframes inside one group)."""
        moved = compose(compose(odometry(self.chain, link.source, rep.source), (pose, covariance)),
                        odometry(self.chain, rep.target, link.target))
        error = logmap(link.measurement.between(moved[0]))
        return float(error @ np.linalg.solve(moved[1] + link.covariance, error))

    def _revoke(self, group: Group) -> None:
        """A group that lost a conflict: its loop closures leave the graph (rejected)."""
        self.stats.revoked_groups += 1
        self.stats.revoked += len(group.accepted)
        for index in list(group.accepted):
            self._reject(index)

    # ------------------------------------------------------------------ bookkeeping
    def _accept(self, index: int) -> None:
        self._set(index, State.ACCEPTED)
        self._pending.pop(index, None)
        self._rejected.pop(index, None)
        group = self._group_of[index]
        if not group.accepted:
            self.paths.add(group.id, self._links[index])
        group.accepted.add(index)
        self._version += 1

    def _reject(self, index: int) -> None:
        self._set(index, State.REJECTED)
        self._pending.pop(index, None)
        self._rejected[index] = None
        group = self._group_of[index]
        if index in group.accepted:
            group.accepted.discard(index)
            self.paths.remove(group.id)
            if group.accepted:
                self.paths.add(group.id, self._links[min(group.accepted)])
            self._version += 1

    def _set(self, index: int, state: State) -> None:
        if self._state.get(index) is not state:
            self._state[index] = state
            self._changed.add(index)

    def _selection(self) -> Selection:
        """Accepted loop closures enter the graph, revoked ones leave it, the rest only change state."""
        add = sorted(i for i in self._changed if self._state[i] is State.ACCEPTED and i not in self._in_graph)
        remove = sorted(i for i in self._changed if self._state[i] is not State.ACCEPTED and i in self._in_graph)
        self._in_graph.difference_update(remove)
        self._in_graph.update(add)
        moved = set(add) | set(remove)
        decided = sorted(i for i in self._changed if i not in moved)
        self._changed.clear()
        return Selection(add=add, remove=remove, decided=decided)
