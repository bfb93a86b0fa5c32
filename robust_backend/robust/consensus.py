"""`consensus`: a loop closure enters iSAM2 only once the map or its neighbours vouch for it.

Pending and rejected loop closures live outside the graph (no fill-in, memory or latency from
them). Each update, for the loop closures whose keyframes are folded:

1. **agree**: a loop closure whose chi2 against the current estimate, with its covariance scaled
   by ``consensus.agree_scale`` (plus a revisit's dead reckoning since its run's last accepted
   loop closure), is within the ``consensus.quantile`` bound goes in at once: it says what the
   map already says. Rejected ones are tested again when the accepted set has changed.
2. **singles**: one near the estimate goes in alone by the innovation test (its chi2 with
   iSAM2's joint marginal of its keyframes added) where that marginal is tight; one within
   SHORT_SPAN keyframes is near also once its odometry's covariance is added (an upper bound of
   that marginal).
3. **sets**: the others gather in groups whose two ends lie within ``consensus.window``
   keyframes of the group's (the run of loop closures one revisit produces); the largest
   mutually consistent set of a group (:mod:`.pairwise`, PCM's cycle test through the odometry)
   with ``consensus.min_support`` members takes the innovation test; where the marginal is
   loose it needs ``consensus.run_support`` members (``loose_support`` where the stream shows
   mostly outliers) and is provisional.
4. **conflicts**: a set the map rejects is tried against the least uncertain path through the
   odometry and the accepted groups (:mod:`.map_path`) with provisional or weak groups left out;
   if it then passes with more members than each, they are revoked (``removeFactorIndices``),
   unless the rest of the map vouches for one of them (a tight path without it agrees).
5. **lone**: loop closures alone in a long loop where the map is loose (no group carries them)
   gather in a pool when their group closes; the pool's consistent set goes in when it is most
   of the pool and more than chance would make.
6. **revisit**: at the end of the stream, closed groups whose rejected members hold a consistent
   set take the innovation test again against the final map, and go in where it is tight (a large
   set over a long loop at NEAR_MISS times the bound, where the stream shows few outliers); then a
   lone one (of the pool, or of a group whose consistent set stayed below ``min_support``) that
   passes where that map is still loose goes in, provisional, when the stream has shown
   ``LONE_ODDS`` accepted per rejected.
7. **gaps**: loop closures across an unknown odometry step (an odometry gap's bridge, core.gaps)
   that no accepted one crosses yet form one group, open until a set of it goes in (the one-step
   guess is decided only by it); their cycles go along the map's paths on either side.
8. **soften**: when nothing is left to decide at the end of the stream, each accepted loop closure
   whose chi2 at the estimate exceeds the ``consensus.soften_quantile`` (0.85) of chi2(dof) is put
   back with GTSAM's Huber kernel at k = that bound's square root (``consensus.soften``): a noisy
   true one bends the map less; the decisions stay. Bound and kernel are at the variance factor
   where ``consensus.noise_scale`` lets it above 1.
9. **one keyframe**: at the end, rejected loop closures of different groups that put one keyframe at
   the same place (pairwise cycles through the map's path between their other ends) go in
   together, ``consensus.min_support`` of them: that keyframe's own odometry is off.
10. **alone again**: at the end, a rejected loop closure near the estimate takes the singles' test
   again against the final map (a revisit expired alone against a map later loops tightened);
   where rejected ones are sparse, also one near along the map's least uncertain path, and one
   over a long loop at NEAR_MISS times the bound; and one between the same two keyframes as an
   accepted one whose measurement it agrees with (its twin vouches for it).
11. **sparse runs**: at the end, rejected revisits each alone in its group that follow one another
   at one span or one sum (travelled back), ends within RUN_GAP keyframes, go in as one revisit's
   set (a revisit whose loop closures come every 15 - 50 keyframes never shares a group).
12. **search**: when nothing is left to decide at the end and the accepted set contradicts itself
   (the graph's chi2 over its redundancy above SEARCH_FACTOR at the stated noise) in a graph of
   at most SEARCH_POSES keyframes, a best-first growth from the odometry (:mod:`.best_first`:
   the nearest candidate in, solved again, out if still beyond) replaces the accepted set where
   its map holds more candidates within the bound and leaves less unexplained over all of them
   (``consensus.search``): where every cycle
   passes and the map is loose (a small world crowded with outliers) the one-at-a-time tests
   take outliers, and the right map rejects them all.

The end steps that take what no group's support vouches for (6.'s large set, a pair of one group,
10., a run of three in 11.) do so where the stream shows few outliers: ``LONE_ODDS`` accepted per
rejected, or rejected ones sparse over the keyframe pairs (SPARSE_BOX a box of 2 RUN_GAP + 1).

Every bound is scaled by the variance factor the accepted graph shows (datasets state
covariances far above their noise), never above ``consensus.noise_scale`` (1: the stated noise; the
mode measures and logs how far its revisits' cycles say it is off). Until that factor rests on the graph, short loops (within 2
windows, where local outliers are) wait: at the stated noise a local outlier fits. A group below
its support when its window has passed is rejected (re-tested by agree later).
Measurements and the designs tried: docs/consensus.md.
"""
from __future__ import annotations

import bisect
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Set, Tuple

import gtsam
import numpy as np

from ..core.edges import tangent_dim
from . import best_first
from . import params as P
from .base import Decision, GraphView, LoopClosure, RobustMode, Selection, State, between_factor, pose_key, selection_of
from .chi2 import chi2_quantile
from .map_path import MapPaths
from .pairwise import Link, backwards, compose, oriented, consistent_set, cycle_chi2, logmap, odometry
from .residuals import Residuals
from .rrr import range_distance
from .rrr_chain import OdometryChain

log = logging.getLogger(__name__)

DEFAULTS: Dict[str, Any] = {
    "consensus.quantile": 0.999,
    "consensus.agree_scale": 4.0,
    "consensus.window": 10,
    "consensus.min_support": 3,
    "consensus.loose_steps": 5.0,
    "consensus.loose_support": 6,
    "consensus.run_support": 4,
    "consensus.scale_prior_dof": 5.0,
    "consensus.noise_scale": 1.0,
    "consensus.soften": True,
    "consensus.soften_quantile": 0.85,
    "consensus.search": True,
}
#: The parameter table's descriptions (docs/parameters.md; parameters.py reads them).
DESCRIPTIONS: Dict[str, str] = {
    "consensus.quantile": "consensus: chi2 quantile of every test (agree, pairwise, map)",
    "consensus.agree_scale": "consensus: a loop closure agreeing with the estimate within its covariance x this goes in",
    "consensus.window": "consensus: keyframes within which loop closures of one revisit are grouped",
    "consensus.min_support": "consensus: mutually consistent loop closures a set needs before the map test",
    "consensus.loose_steps": "consensus: the map is loose where it knows a relative position only to more than this many odometry steps",
    "consensus.loose_support": "consensus: members the lone pool's consistent set needs (twice that: a set revoking others along a loose path)",
    "consensus.run_support": "consensus: members one revisit's consistent set needs to pass against a loose map path (loose_support while the stream shows over 3 rejected loop closures per accepted one)",
    "consensus.scale_prior_dof": "consensus: degrees of freedom at 1 in the variance factor the tests scale their bounds by",
    "consensus.noise_scale": "consensus: the front-ends' covariances are this many times too small (variance; 1: as stated); the variance factor's ceiling",
    "consensus.soften": "consensus: at the end of the stream an accepted loop closure whose chi2 exceeds the soften_quantile of chi2(dof) gets a Huber kernel (k = its square root)",
    "consensus.soften_quantile": "consensus: the chi2 quantile above which soften puts a Huber kernel on an accepted loop closure (0.85: 5.32 at 3 dof, 9.45 at 6; times the variance factor where noise_scale lets it above 1)",
    "consensus.search": "consensus: at the end of the stream, where the accepted set contradicts itself in a graph of at most 1000 keyframes, a best-first search from the odometry may replace it",
}
_VALIDATORS = {
    "consensus.quantile": lambda k, v: P.number(k, v, low=0.5, high=1.0, high_open=True),
    "consensus.agree_scale": lambda k, v: P.number(k, v, low=0.0, low_open=True),
    "consensus.window": lambda k, v: int(P.number(k, v, low=0, high=1e6)),
    "consensus.min_support": lambda k, v: int(P.number(k, v, low=1, high=1000)),
    "consensus.loose_steps": lambda k, v: P.number(k, v, low=0.0),
    "consensus.loose_support": lambda k, v: int(P.number(k, v, low=1, high=1000)),
    "consensus.run_support": lambda k, v: int(P.number(k, v, low=1, high=1000)),
    "consensus.scale_prior_dof": lambda k, v: P.number(k, v, low=0.0, low_open=True),
    "consensus.noise_scale": lambda k, v: P.number(k, v, low=0.0, low_open=True, high=1e6),
    "consensus.soften": P.boolean,
    "consensus.soften_quantile": lambda k, v: P.number(k, v, low=0.5, high=1.0, high_open=True),
    "consensus.search": P.boolean,
}
#: A group spans at most this many windows at each end (a longer revisit becomes several groups;
#: the later ones agree with the estimate once the first is in).
GROUP_EXTENT = 5
#: A group's newest this many pending loop closures are searched for a consistent set (pairs grow
#: as its square; one revisit's run is shorter).
MAX_GROUP = 40
#: An odometry step whose sd exceeds this (m and rad) in every direction is unknown: the bridge of an
#: odometry gap (core.gaps.UNKNOWN_SIGMA, 1000 m); loop closures across it form one group (_add).
UNKNOWN_STEP_SD = 100.0
#: A revisit's loose set needs only ``consensus.run_support`` members, and a loose sparse run may go in
#: at all, while the stream has shown at most this many rejected loop closures per accepted one
#: (_run_odds).
RUN_ODDS = 3.0
#: At the end of the stream a lone loop closure that passes a still loose map goes in, and rejected ones
#: are tested alone again, only when the stream has shown at least this many accepted loop closures
#: per rejected one (_good_odds).
LONE_ODDS = 6.0
#: The variance factor counts as known once the accepted loop closures' redundancy reaches this
#: many degrees of freedom (10 loop closures in 2D, 5 in 3D); until then short loops wait.
KNOWN_REDUNDANCY = 30
#: A sparse run (_runs_final) goes on while each loop closure's ends lie within this many keyframes of
#: the last one's (ais2klinik's come every 14 - 56).
RUN_GAP = 60
#: A short loop waits for the noise at most this many windows after its newer keyframe.
WAIT_WINDOWS = 10
#: The variance factor's lower bound (a graph of few, exact loop closures shows almost none). At 0.1
#: (until session 17) garage, whose optimum shows 5e-5, took 13 random outliers by agree (22 m from
#: its optimum); lower, Sphere2500 + 1000 local seed 1 took local outliers in a revisit's set (until
#: groups kept to one span, Group.near).
SCALE_FLOOR = 0.01
#: A pending loop closure whose chi2 against the estimate is within this many agree bounds is
#: tested alone by the innovation test (a marginal each: outliers metres off are left out first).
PLAUSIBLE = 10.0
#: A loop closure at most this many keyframes apart may take the singles' innovation test when it is
#: near the estimate only once its odometry's covariance is added (:meth:`ConsensusMode._plausible_short`):
#: cubicle's precise ones are 1 - 3 apart; over 17 - 19 steps outliers passed a loose stretch.
SHORT_SPAN = 3
#: Conflicting groups the map test may leave out in turn before it gives up on a set.
MAX_CONFLICTS = 4
#: A revisit's set, where the stream shows few outliers, with NEAR_SUPPORT times ``consensus.min_support``
#: members goes in when that many pass the innovation test at NEAR_MISS times its bound (_revisit)
NEAR_SUPPORT = 2
NEAR_MISS = 4.0
#: The end steps' prior holds where the stream has shown few outliers (_few_outliers): the lone odds,
#: or at most this many rejected loop closures on average in a box of 2 RUN_GAP + 1 keyframes at each
#: end (ais2klinik + 1000 random 0.13; City10000 + 1000 0.29, Manhattan + 1000 2.4, MIT + 1000 45)
SPARSE_BOX = 0.2
#: An end step's re-test asks iSAM2 for a marginal only where its loop closures could pass with
#: this many times the marginal the same keyframes had when last asked (_fails_again)
RETEST_SLACK = 2.0
#: Lone loop closures gather only while the graph has fewer accepted loop closures than one per
#: this many keyframes (where runs of them close the map, one far from its estimate is an outlier,
#: and each would cost a marginal: Manhattan + 1000 random 944 marginals, 6.3 -> 16.8 s).
LONE_DENSITY = 20
#: The lone pool (loop closures alone in a loose map, :meth:`ConsensusMode._lone`) keeps at most
#: this many, the newest (its clique search grows as the cube).
MAX_POOL = 150
#: The revisits' own noise (:meth:`ConsensusMode._measure_noise`) is measured on the first this many
#: closed groups spanning a long loop, each on its newest NOISE_MEMBERS loop closures.
NOISE_GROUPS = 25
NOISE_MEMBERS = 10
#: The revisits' noise above this many times ``consensus.noise_scale`` (over at least 5 groups) is
#: logged once, while fewer than NOISE_TAKEN of the loop closures so far went in: the covariances
#: look too small (or the revisits are false). A thousand random outliers in a small world make
#: groups of their own that show hundreds (CSAIL / Sphere400 + 1000: 39 / 155 by the lower
#: quartile) while the true ones go in; where the covariances are too small nothing does.
NOISE_WARNING = 10.0
NOISE_TAKEN = 0.01
#: _search: the accepted set's chi2 over its redundancy (stated noise) above which it contradicts
#: itself (grid3D_small + 1000 random: 13 - 16; the sets whose accepted set is right, 0.02 - 1.02;
#: MIT + 1000, 4 of 6 false, 3.5; MIT + 10 / 20 random seed 2, 1 / 5 false, 8339 / 6.2: searched,
#: not taken), in a graph of at most SEARCH_POSES keyframes (a batch solve per
#: candidate), with at least SEARCH_MIN_ACCEPTED accepted; the growth stops where the nearest
#: candidate's chi2 is SEARCH_CAP bounds.
SEARCH_FACTOR = 4.0
SEARCH_POSES = 1000
SEARCH_MIN_ACCEPTED = 10
SEARCH_CAP = 20.0


@dataclass
class Group:
    """Loop closures between the same two stretches of trajectory (chain ordinals)."""

    id: int
    members: List[int]
    older: List[int]  # [lo, hi]
    newer: List[int]
    retry_at: int = 0  # a failed group's set is tested again once this large (_sets, _map_test)
    best: Optional[List[int]] = None  # its largest consistent pending set (None: to be found again)
    accepted: Set[int] = field(default_factory=set)
    provisional: bool = False  # accepted on a loose test: a larger conflicting set may revoke it
    spans: List[int] = field(default_factory=list)  # [lo, hi] of its members' newer - older (set by take)
    searched: List[int] = field(default_factory=list)  # the pending members ``best`` was found among
    revisited: int = -1  # the accepted set's version it was last revisited at (_revisit)
    gap: Optional[int] = None  # the ordinal of the unknown odometry step its members cross (_add)

    def near(self, older: int, newer: int, window: int) -> bool:
        """Both ends within ``window`` keyframes of the group's, its span (newer - older) within
        ``window`` of the group's spans, and the group no longer than GROUP_EXTENT windows at either
        end (local outliers, each near the last, would otherwise make one group of the whole
        trajectory, and its far members' cycles are too loose to tell anything). A run of one
        revisit keeps its span; a short loop beside it (a local outlier) is not of it: Sphere2500 +
        1000 local seed 1 took two in a revisit's set, and the variance factor jumped to 1."""
        if range_distance(older, *self.older) > window or range_distance(newer, *self.newer) > window:
            return False
        if range_distance(newer - older, *self.spans) > window:
            return False  # a short loop beside a revisit is not of its run
        extent = GROUP_EXTENT * max(window, 1)
        return (max(self.older[1], older) - min(self.older[0], older) <= extent
                and max(self.newer[1], newer) - min(self.newer[0], newer) <= extent)

    def take(self, older: int, newer: int, index: int) -> None:
        self.members.append(index)
        self.older = [min(self.older[0], older), max(self.older[1], older)]
        self.newer = [min(self.newer[0], newer), max(self.newer[1], newer)]
        span = newer - older
        self.spans = [min(self.spans[0], span), max(self.spans[1], span)] if self.spans else [span, span]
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
    marginals: int = 0  # iSAM2 joint marginals asked for the innovation test
    spared: int = 0  # end-step re-tests decided without a marginal: they fail even at a looser earlier one (_innovation)
    singles: int = 0  # loop closures taken alone by the innovation test
    audited: int = 0  # provisional groups revoked by the audit after a set went in
    lone: int = 0  # loop closures taken as a clique of the lone pool
    revisited: int = 0  # closed groups tested again at the end of the stream
    by_revisit: int = 0  # loop closures taken by those tests
    near_misses: int = 0  # of which taken at NEAR_MISS times the bound (_revisit)
    softened: int = 0  # accepted loop closures given the Huber kernel at the end (_soften)
    shared: int = 0  # loop closures taken at the end as a consistent set at one keyframe (_shared_final)
    final_singles: int = 0  # rejected loop closures taken alone at the end against a tight final map (_singles_final)
    runs: int = 0  # loop closures taken at the end as a sparse run of lone ones (_runs_final)
    pairs: int = 0  # loop closures taken at the end two by two, a closed group one short of support (_pairs_final)
    twins: int = 0  # rejected loop closures taken at the end beside an accepted one between the same keyframes (_twins_final)
    revisit_noise: float = 0.0  # variance factor the revisits' own cycles show, lower quartile (0: not measured yet)
    searched: int = 0  # best-first searches run at the end (_search)
    search_taken: int = 0  # of which the set replaced the accepted one
    by_search: int = 0  # loop closures those sets took that the mode had not


class ConsensusMode(RobustMode):
    name = "consensus"
    final_restart = True  # a revoked group can leave iSAM2 in a bent optimum: also solve from odometry

    def __init__(self, dim: int, params: Mapping[str, Any] | None = None) -> None:
        super().__init__(dim, params)
        self.config = P.read("consensus", params, DEFAULTS, _VALIDATORS)
        self.dof = tangent_dim(dim)
        self.quantile = self.config["consensus.quantile"]
        self.single_bound = chi2_quantile(self.quantile, self.dof)
        #: _soften: the chi2 above which an accepted loop closure gets a kernel at the stated noise;
        #: the bound at the variance factor and its kernel are fixed at the first softening
        self.soften_bound = chi2_quantile(self.config["consensus.soften_quantile"], self.dof)
        self._soft_bound: Optional[float] = None
        self._huber: Optional[gtsam.noiseModel.mEstimator.Huber] = None
        self.agree_bound = self.config["consensus.agree_scale"] * self.single_bound
        #: a loop closure spanning more keyframes than this is a revisit; within it, a short loop
        self.reach = 2 * self.config["consensus.window"]
        self.chain = OdometryChain(dim, {"rrr.chi2_quantile": self.quantile})  # dead reckoning, composed odometry
        self.paths = MapPaths(self.chain)
        self.residuals = Residuals(dim)  # every registered loop closure
        # the odometry by its position in view.odometry, for the variance factor (2D: _graph_chi2)
        self._odometry_residuals = Residuals(dim) if dim == 2 else None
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
        self._pairs: Dict[tuple, float] = {}  # cycle chi2 of a pair (at the stated covariances)
        self._audited = -1  # the accepted set's version the provisional groups were audited at
        self._noise_scale = self.config["consensus.noise_scale"]
        self._scale = self._noise_scale  # the variance factor the accepted graph shows (_refresh_scale)
        self._group_noise: List[float] = []  # each measured group's variance factor (_measure_noise)
        self._warned = False
        self._in_graph: set = set()
        self._accepted = 0  # loop closures whose state is ACCEPTED (kept by _set; _in_graph follows at the next sync)
        self._changed: set = set()
        self._version = 0  # accepted set changes: rejected ones are re-tested
        self._retested = 0
        self._single_tested: Set[int] = set()
        self._touched: List[int] = []  # sorted ordinals touched by accepted revisits (_set)
        self._touch_count: Dict[int, int] = {}  # accepted revisits touching each of them
        self._steps: tuple = (0, 1.0)  # (keyframes, median odometry step length)
        self._step_lengths: List[float] = []  # translation of odometry step k -> k + 1, in order
        self._pool: Dict[int, None] = {}  # lone loop closures that passed a loose map (ordered)
        # rejected members of closed groups whose consistent set stayed below min_support (_lone_final's too)
        self._short: Dict[int, None] = {}
        self._soft: Set[int] = set()  # accepted loop closures whose factor has the Huber kernel (_soften)
        self._pool_searched: tuple = ()  # the pool a clique was last searched in
        self._looked: Dict[str, Tuple[int, int]] = {}  # end step -> (accepted set version, rejected count) it last looked at (_first_look)
        self._lone_tried: Dict[int, int] = {}  # pool member -> the accepted set's version it was last tested at
        self._unknown_steps: List[int] = []  # ordinals reached by an unknown odometry step (a gap's bridge)
        self._gap_groups: Dict[int, Group] = {}  # such an ordinal -> the group of the loop closures across it
        self._last_relative: Dict[Tuple[int, int], np.ndarray] = {}  # (source, target) -> its last marginal (_innovation)
        self._searched: Tuple[int, int] = (-1, -1)  # what _search last looked at (_searchable)
        self._adopted: Tuple[int, int] = (-1, -1)  # the same, where its set replaced the accepted one

    # ------------------------------------------------------------------ interface
    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        e = lc.edge
        if lc.index in self._soft:
            noise = gtsam.noiseModel.Robust.Create(self._huber, noise)
        return [between_factor(e, noise, pose_key(e.source), pose_key(e.target))], gtsam.Values()

    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        state = self._state.get(lc.index, State.PENDING)
        if state is State.ACCEPTED:
            return Decision(State.ACCEPTED, 1.0) if in_graph else Decision(State.REJECTED, 0.0)
        return Decision(state, 0.0)

    def select(self, new: Sequence[LoopClosure], view: GraphView) -> Selection:
        self._sync(view)
        self._waiting.extend(new)
        return self._step(view, final=False)

    def finish(self, view: GraphView) -> Selection:
        """End of the stream: every window closes; what no set carries is rejected. Called again
        while it takes loop closures (each changes the estimate agree uses)."""
        self._sync(view)
        expired_before = len(self._rejected)
        # a search's set decided every candidate there is: the end steps do not take them up again
        selection = self._step(view, final=True) if self._adopted != self._searchable(view) else Selection()
        if selection.empty():
            selection = self._search(view)
        if selection.empty() and self.config["consensus.soften"]:
            selection = self._soften(view)
        # another round also when this one's expiry rejected loop closures still pending: the end
        # steps (9. - 16.) ran before it and have not seen them
        selection.more = bool(selection.add) or len(self._rejected) > expired_before
        return selection

    def _search(self, view: GraphView) -> Selection:
        """Nothing left to decide, and the accepted set contradicts itself (the graph's chi2 over its
        redundancy above SEARCH_FACTOR at the stated noise: its loop closures and the odometry
        cannot all be right) in a graph small enough for a batch solve per candidate: the
        best-first growth of :mod:`.best_first` from the odometry; its set replaces the accepted
        one where its map holds more candidates within the bound and leaves less unexplained
        (truncated least squares over every candidate; the cost alone preferred 7 loop closures to
        MIT + 20 random seed 2's 25, where MIT's odometry, stated 15x too precise, makes closing a
        loop dear: x9.7 -> x5.8e7 of the optimum). Once per set of candidates and odometry; where its set is
        taken, the end steps leave the candidates as it decided them (agree took 8 of the outliers
        back on grid3D_small before its map had settled), and every later finish with new
        candidates searches again whatever the factor (a live node's idle flushes: the steps between
        them let a few outliers in, below the factor, grid3D_small x1.36 with a flush every 50 edges)."""
        if (not self.config["consensus.search"] or self._searched == self._searchable(view)
                or len(self._in_graph) < SEARCH_MIN_ACCEPTED
                or len(view.odometry) > SEARCH_POSES or view.factors is None):
            return Selection()
        self._searched = self._searchable(view)
        try:
            factor = self._graph_chi2(view) / (self.dof * len(self._in_graph))
        except (RuntimeError, KeyError):
            return Selection()
        if factor <= SEARCH_FACTOR and not self.stats.search_taken:
            return Selection()
        candidates = {i: view.loop_closures[i].edge for i in self._links if i in view.loop_closures}
        bound = self.single_bound
        try:
            search = best_first.Search(view.odometry, candidates, self.dim, bound, SEARCH_CAP * bound)
            grown, estimate = search.run()
            settled = search.settle(self._in_graph, view.estimate)
            mine, theirs = search.cost(settled), search.cost(estimate)
            held, holds = search.inliers(settled), search.inliers(estimate)
        except RuntimeError as err:  # a batch solve GTSAM refuses: the accepted set stays
            log.warning("consensus: the best-first search failed, the accepted set stays: %s", err)
            return Selection()
        self.stats.searched += 1
        better = theirs < mine and holds > held
        log.info("consensus: the accepted set's chi2 is %.1f times its redundancy; a best-first search took %d of %d "
                 "loop closures, %d within the bound at its estimate against %d at the accepted set's (truncated "
                 "cost %.1f against %.1f)%s", factor, len(grown), len(candidates), holds, held, theirs, mine,
                 ": taken instead" if better else "")
        if not better:
            return Selection()
        self.stats.search_taken += 1
        self.stats.by_search += len(grown - self._in_graph)
        self._adopted = self._searchable(view)
        for index in sorted(self._in_graph - grown):
            self._reject(index)
        for index in sorted(grown):
            self._accept(index)
        self._last_relative.clear()
        return self._selection()

    def _searchable(self, view: GraphView) -> Tuple[int, int]:
        """What a search looks at: the loop closures registered and the odometry steps (a live
        node's idle flush can come between a keyframe's loop closures and the odometry after)."""
        return len(self._links), len(view.odometry)

    def _soften(self, view: GraphView) -> Selection:
        """Nothing left to decide: each accepted loop closure whose chi2 at the estimate exceeds
        ``soften_bound`` (the 0.85 quantile of chi2(dof), 5.32 at 3 dof) is put back with GTSAM's
        Huber kernel at k = its square root, so that a noisy true one bends the map less: real
        front-ends' loop closures scatter beyond their stated covariance (Bicocca's 41 mean 1.654 ->
        1.631 m with the bound at dof, session 24). The bound at dof softened a true run of
        Bovisa-06 that the map needs (3.34 -> 4.04 m) and true ones a front-end with honest
        covariances shows every other time (2.05x on a grid of heavy scatter); at 0.85 Bovisa-06
        3.92, Bicocca 1.638, Bovisa-04 2.90 (2.83), that grid 1.02x (session 37, docs/consensus.md).
        Huber is convex: none is switched off (DCS at Phi = dof did that on a grid with honest
        covariances, docs/consensus.md). Those within keep their Gaussian factor (the
        benchmark sets state covariances far above their noise: there only an accepted outlier is
        beyond); each round the ones the moved estimate puts beyond, until none. A live node's
        idle flush softens too; the variance factor then reads their Huber loss. Where the
        variance factor is above 1 (``consensus.noise_scale``: the user says the covariances are
        that many times too small) bound and kernel are at that noise, as every other test's bound
        (sphere_bignoise at noise_scale 75: x1.499 of its optimum with the stated bound, every
        loop closure beyond it; x1.051 unsoftened); fixed at the first softening, so every
        softened factor has the one kernel."""
        todo = sorted(i for i in self._in_graph if i not in self._soft)
        if not todo:
            return Selection()
        if self._soft_bound is None:
            self._soft_bound = self.soften_bound * max(1.0, self._scale)
            self._huber = gtsam.noiseModel.mEstimator.Huber.Create(math.sqrt(self._soft_bound))
        chi2 = self.residuals.chi2_rows(view.estimate, [self.residuals.row_of[i] for i in todo])
        soft = [i for i, c in zip(todo, chi2) if c > self._soft_bound]
        self._soft.update(soft)
        if soft:  # a kernel loosens the map: the marginals last asked no longer bound the next ones
            self._last_relative.clear()
        self.stats.softened += len(soft)
        return Selection(add=list(soft), remove=list(soft))  # the same loop closure, its factor with the kernel

    # ------------------------------------------------------------------ one step
    def _step(self, view: GraphView, final: bool) -> Selection:
        self._refresh_scale(view)
        self._register(view.estimate)
        agreed = self._agree(view.estimate, final)
        taken = self._singles(view, final) + self._sets(view, final)
        if final and not (agreed or taken):
            taken = (self._revisit(view) or self._singles_final(view) or self._runs_final(view)
                     or self._lone_final(view) or self._pairs_final(view) or self._shared_final(view)
                     or self._twins_final(view))
        if self._audited != self._version:
            self._audit()
            self._audited = self._version
        expired = self._expire(final and not (agreed or taken))
        self._lone(view, expired)
        return self._selection()

    def _refresh_scale(self, view: GraphView) -> None:
        """The variance factor of the graph (odometry and accepted loop closures): its chi2 over
        its redundancy, with ``consensus.scale_prior_dof`` degrees of freedom at
        ``consensus.noise_scale`` (few loop closures say little), within [SCALE_FLOOR, noise_scale].
        Every test compares its chi2 with the bound times this: datasets state covariances far
        larger than their noise (the outlier-free Manhattan optimum has chi2 / redundancy 0.023,
        City10000 0.016), and at the stated ones a false loop closure between places metres apart
        passes. Never above ``noise_scale``: a false loop closure that went in raises the graph's
        chi2, and a factor that followed would let the next ones in (a factor above 1 from the
        data alone was tried: docs/consensus.md)."""
        if view.factors is None:
            return
        try:
            chi2 = self._graph_chi2(view)
        except (RuntimeError, KeyError):  # a key not in the estimate
            return
        prior = self.config["consensus.scale_prior_dof"]
        redundancy = self.dof * len(self._in_graph)
        ceiling = self._noise_scale
        self._scale = min(ceiling, max(SCALE_FLOOR, (chi2 + prior * ceiling) / (redundancy + prior)))

    def _graph_chi2(self, view: GraphView) -> float:
        """The graph's chi2 at the estimate, twice GTSAM's error of its factors: the odometry and
        the accepted loop closures, Huber's loss where softened (the first keyframe's prior, ~0, is
        left out). In 2D from the residual rows, vectorised: GTSAM's error over City10000's 21000
        factors at every step was 8 s of the mode's 23 s there (cProfile, + 1000 random). The rows
        hold the odometry's stated information, where the graph may hold a solver fault's unit
        fallback (core.graph): the variance factor is that of the stated noise. In 3D GTSAM's."""
        if self._odometry_residuals is None:
            return 2.0 * view.factors().error(view.estimate)
        chi2 = float(np.sum(self._odometry_residuals.chi2(view.estimate)))
        taken = sorted(self._in_graph)
        loops = self.residuals.chi2_rows(view.estimate, [self.residuals.row_of[i] for i in taken])
        for n, index in enumerate(taken):
            if index in self._soft:  # the kernel's own loss (a few hundred at most, at the end)
                loops[n] = 2.0 * self._huber.loss(math.sqrt(loops[n]))
        return chi2 + float(np.sum(loops))

    @property
    def _bound(self) -> float:
        """The single bound at the current variance factor: what every chi2 test here compares with."""
        return self.single_bound * self._scale

    def _scale_known(self) -> bool:
        """The variance factor rests on the graph (the accepted loop closures' redundancy reached
        KNOWN_REDUNDANCY; with the prior at 30 dof instead of 5 it stayed near 1 that long and the
        first local outliers went in: Manhattan + 1000 local seed 3 3.39 m, Sphere2500 seed 3 1.48)."""
        return self.dof * len(self._in_graph) >= KNOWN_REDUNDANCY

    def _waits(self, final: bool) -> Callable[[int], bool]:
        """Whether a loop closure waits for the graph's noise: until the variance factor is known
        (and the stream has not ended), short loops (within 2 windows, where local outliers are)
        are not decided, alone or in a set, for at most WAIT_WINDOWS windows (their groups stay
        open meanwhile): at the stated noise a local outlier fits (Sphere2500 + 1000 local seed 1:
        11 went in, 4.41 m; local groups seed 3: 10, 2.36 m). Bounded: where every loop is short
        (Sphere400's span 20) the noise would never be known (43 of 380 taken). A loop closure across
        an open gap's one-step guess does not wait: its group decides it."""
        if final or self._scale_known():
            return lambda index: False
        reach = self.reach
        limit = self.chain.newest() - WAIT_WINDOWS * self.config["consensus.window"]
        return lambda index: (self._links[index].target - self._links[index].source <= reach
                              and self._links[index].target > limit and not self._gap_guess(index))

    def _sync(self, view: GraphView) -> None:
        """Take the odometry the graph folded since the last call; note the unknown steps."""
        for edge in view.odometry[self._synced:]:
            self.chain.add_odometry(edge)
            if self._odometry_residuals is not None:
                self._odometry_residuals.add_edge(self._synced, edge)
            self._synced += 1
            # unknown in every direction (its information's trace): cubicle's odometry has 392 steps
            # with one direction near null (eigenvalue 1e-9), which are not gaps
            step = self.chain.ordinal.get(edge.target)
            if step is not None and step == self.chain.newest() and \
                    float(np.trace(np.asarray(edge.information, dtype=float))) * UNKNOWN_STEP_SD ** 2 < 1.0:
                self._unknown_steps.append(step)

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
        self._links[lc.index] = oriented(Link(a, b, e.measurement, np.linalg.inv(np.asarray(e.information, dtype=float))))
        self.residuals.add(lc)
        self._state[lc.index] = State.PENDING
        self._pending[lc.index] = None
        older, newer = min(a, b), max(a, b)
        window = self.config["consensus.window"]
        group = self._gap_group(older, newer)
        if group is None:
            group = next((g for g in reversed(self._open) if g.gap is None and g.near(older, newer, window)), None)
        if group is None:
            group = Group(len(self._groups), [], [older, older], [newer, newer])
            self._groups.append(group)
            self._open.append(group)
        group.take(older, newer, lc.index)
        self._group_of[lc.index] = group

    def _gap_guess(self, index: int) -> bool:
        """Whether a loop closure is the one-step guess across an open gap (core.gaps, gap_sigma: it
        spans exactly the unknown step, and no set of its group went in yet): only the gap group
        decides it, not agree or singles; the estimate across an unknown step is the guess itself,
        so agree took it at once and then rejected what contradicted it (ais2klinik x1.4e6). The
        other loop closures across the gap may still go in alone: making the group decide all of
        them (session 21, bf68623) left cubicle's, whose pairwise cycles its 1e12 informations fail,
        pending to the end (5951 true rejected, 1.3 m from the optimum, against 1261 and 0.016 m)."""
        group = self._group_of.get(index)
        if group is None or group.gap is None or group.accepted:
            return False
        link = self._links[index]
        return link.source == group.gap - 1 and link.target == group.gap

    def _gap_group(self, older: int, newer: int) -> Optional[Group]:
        """The group of the loop closures across an unknown odometry step between ``older`` and
        ``newer`` that no accepted loop closure crosses yet (None: none). They all measure the same
        unknown, where the robot went in the gap, so any two of them close a cycle along the map
        on either side (_gap_pair_chi2); one by one each would meet a map that knows nothing there (a
        robot carried 15 m: its 37 loop closures across the gap, scattered, each alone in its group,
        were all rejected)."""
        for step in self._unknown_steps:
            if not older < step <= newer:
                continue
            group = self._gap_groups.get(step)
            if group is not None and group.accepted:
                continue  # the map knows the step now: grouped as any other
            if group is None:
                group = Group(len(self._groups), [], [older, older], [newer, newer], gap=step)
                self._gap_groups[step] = group
                self._groups.append(group)
                self._open.append(group)
            return group
        return None

    # ------------------------------------------------------------------ agree
    def _agree(self, estimate: gtsam.Values, final: bool) -> List[int]:
        """Pending (and, after the accepted set changed, rejected) loop closures the estimate agrees
        with: chi2 within the bound at ``consensus.agree_scale`` times their covariance; for one
        spanning more than 2 ``consensus.window`` keyframes (a revisit), plus the odometry's
        covariance from the newest keyframe such an accepted one touched, when that is at most 2
        windows before its newer one (the head of a revisit's run is dead reckoning since the
        run's last loop closure went in, an update ago; short loops, where local outliers are,
        never get it)."""
        candidates = list(self._pending)
        if self._retested != self._version and self._rejected:
            candidates += list(self._rejected)
            self._retested = self._version
        rows = [self.residuals.row_of[i] for i in candidates]
        chi2 = self.residuals.chi2_rows(estimate, rows)
        touched = self._touched_ordinals()
        read = self._reader(estimate)
        scale = self.config["consensus.agree_scale"]
        reach = self.reach
        waits = self._waits(final)
        agreed = []
        for index, x in zip(candidates, chi2):
            link = self._links[index]
            if waits(index) or self._gap_guess(index):
                continue
            if x <= self.agree_bound * self._scale:
                agreed.append(index)
                continue
            if x > PLAUSIBLE * self.agree_bound * self._scale:
                continue
            k = bisect.bisect_right(touched, link.target) - 1
            if link.target - link.source <= reach or k < 0 or not 0 < link.target - touched[k] <= reach:
                continue
            head = odometry(self.chain, touched[k], link.target)[1]
            error = self._error(link, read)
            if float(error @ np.linalg.solve(scale * link.covariance + head, error)) <= self._bound:
                agreed.append(index)
        for index in agreed:
            self._accept(index)
        self.stats.agreed += len(agreed)
        return agreed

    def _touched_ordinals(self) -> List[int]:
        """Sorted keyframe ordinals the accepted revisits (spanning more than 2 windows) touch, kept
        as they are accepted and rejected (:meth:`_set`; rebuilding it from every state at each
        change was 4 s of City10000 + 1000 random's run)."""
        return list(self._touched)

    def _expire(self, everything: bool) -> List[Group]:
        """Groups whose window the stream has passed (all: ``everything``): their pending are
        rejected. Returns the groups that closed."""
        newest = self.chain.newest()
        window = self.config["consensus.window"]
        still, closed = [], []
        waits = self._waits(everything)
        for g in self._open:
            if not everything and (newest <= g.newer[1] + window or (g.gap is not None and not g.accepted)
                                   or any(self._state.get(i) is State.PENDING and waits(i) for i in g.members)):
                still.append(g)
                continue
            closed.append(g)
            self._measure_noise(g)
            for index in g.members:
                if self._state.get(index) is State.PENDING:
                    self._reject(index)
                    self.stats.expired += 1
        self._open = still
        return closed

    def _measure_noise(self, group: Group) -> None:
        """The variance factor a closed group's own cycles show: the median of its members' pairwise
        cycle chi2 over the chi2 median (a revisit's loop closures check each other through the
        odometry at both ends). Measured on the first NOISE_GROUPS groups spanning a long loop (short
        ones are where local outliers are) with ``consensus.min_support`` members; their lower
        quartile (the most self-consistent quarter: groups of random outliers, which a thousand of
        them make in a small world, show hundreds; Intel / CSAIL / Sphere400 + 1000 random 162 /
        110 / 313 by the median) is ``Stats.revisit_noise``, logged once when it is NOISE_WARNING
        times ``consensus.noise_scale`` and almost nothing went in (NOISE_TAKEN).
        It matches the optimum's factor on true revisits (Manhattan 0.022 vs 0.023, Intel 0.20,
        sphere_bignoise 73.6 vs 77) but false groups show the same magnitudes (Ring + 1000 random:
        groups of random outliers 1.3 - 600), so it only reports: a user sets noise_scale."""
        members = group.members[-NOISE_MEMBERS:]
        if len(self._group_noise) >= NOISE_GROUPS or len(members) < self.config["consensus.min_support"]:
            return
        if self._links[members[0]].target - self._links[members[0]].source <= self.reach:
            return
        self._group_noise.append(self.group_factor(members))
        self.stats.revisit_noise = float(np.percentile(self._group_noise, 25))
        if not self._warned and len(self._group_noise) >= 5 and self.stats.revisit_noise > NOISE_WARNING * self._noise_scale \
                and len(self._in_graph) < NOISE_TAKEN * len(self._links):
            self._warned = True
            log.warning("consensus: the revisits' loop closures disagree with each other through the odometry "
                        "by %.3g times their stated covariance (lower quartile of %d groups): the covariances look too "
                        "small (parameter consensus.noise_scale), or these revisits are false",
                        self.stats.revisit_noise / self._noise_scale, len(self._group_noise))

    # ------------------------------------------------------------------ lone loop closures
    def _lone(self, view: GraphView, closed: List[Group]) -> List[int]:
        """Loop closures alone where the map is loose (a long loop one loop closure closes, as each
        of MIT Killian's 20): no group carries them and the map cannot vouch for one. A closed group
        of fewer than ``consensus.min_support`` puts its members that pass the innovation test into
        a pool (members of a larger one had their set test: Ring + 1000 group seed 3 gathered a
        false group's rest, 84 m); the pool's largest mutually consistent set (PCM's cycle test,
        as in a group) goes in, provisional, when it is most of the pool and larger than the
        largest a random graph of the pool's size and pairwise pass rate would hold. Where
        outliers crowd the pool, odometry too loose to tell lets them agree in cliques of their
        own (Ring: random outliers of one span agree, the ring's shape being the same everywhere;
        95.7 m with the chance test alone), and lone loop closures wait for a map that vouches
        for them. One that passes where
        the map is tight (and its noise known) goes in at once, as in singles (at the variance
        factor's old floor of 0.1 that let 4 random outliers into garage; at 0.01 none)."""
        if LONE_DENSITY * len(self._in_graph) > self.chain.newest():
            closed = []  # a map closed by runs: what is far from its estimate is an outlier
        support = self.config["consensus.min_support"]
        for g in closed:
            rejected = [i for i in g.members if self._state.get(i) is State.REJECTED]
            if not rejected:
                continue
            if len(g.members) >= support:  # a larger group had its set test
                if not g.accepted and len(self._consistent(rejected[-MAX_GROUP:])) < support:
                    self._short.update(dict.fromkeys(rejected[-MAX_GROUP:]))  # for _lone_final
                continue
            # at the stated noise until the graph shows its own: the pool only gathers, the clique decides
            passed, loose = self._innovation(rejected, view, None if self._scale_known() else 1.0)
            if not loose and self._scale_known():  # singles' test, for one too far from the estimate at first
                for index in passed:
                    self._accept(index)
                self.stats.singles += len(passed)
                continue
            for index in passed:
                self._pool[index] = None
        for index in [i for i in self._pool if self._state.get(i) is not State.REJECTED]:
            del self._pool[index]
        pool = list(self._pool)[-MAX_POOL:]
        if len(pool) < self.config["consensus.loose_support"] or tuple(pool) == self._pool_searched:
            return []
        self._pool_searched = tuple(pool)
        clique = self._consistent(pool)
        if 2 * len(clique) <= len(pool) or len(clique) < self._chance_clique(pool, set(clique)):
            return []
        for index in clique:
            self._group_of[index].provisional = True
            self._accept(index)
            del self._pool[index]
        self.stats.lone += len(clique)
        return clique

    def _chance_clique(self, pool: List[int], clique: Set[int]) -> float:
        """The clique a set that large would hold by chance: 2 log n / log(1/p) + 1 for n members
        whose pairs (those not both in ``clique``) pass the cycle test at the rate p (the clique
        number of a random graph), at least ``consensus.loose_support``."""
        bound = self._bound
        tested = passed = 0
        for a, i in enumerate(pool):
            for j in pool[a + 1:]:
                if i in clique and j in clique:
                    continue
                tested += 1
                passed += self._pairs[(i, j) if i < j else (j, i)] <= bound
        support = self.config["consensus.loose_support"]  # the pool is where the map is loose
        if passed == 0:
            return support
        if passed == tested:
            return math.inf
        rate = passed / tested
        return max(support, 2.0 * math.log(len(pool)) / math.log(1.0 / rate) + 1.0)

    # ------------------------------------------------------------------ sets
    def _sets(self, view: GraphView, final: bool) -> List[int]:
        """Open groups with a consistent set of enough support: what the map test passes goes in."""
        support = self.config["consensus.min_support"]
        waits = self._waits(final)
        taken: List[int] = []
        for g in list(self._open):
            pending = [i for i in g.members if self._state.get(i) is State.PENDING and not waits(i)][-MAX_GROUP:]
            need = max(support, g.retry_at)
            if len(pending) < need:
                continue
            if g.best is None or g.searched != pending:
                g.best, g.searched = self._consistent(pending, g.gap is not None), pending
            if len(g.best) < need:
                continue
            g.retry_at = 2 * len(g.best)  # should it fail (_map_test may lower it)
            self.stats.sets_tested += 1
            passed = self._map_test(g.best, view)
            if passed:
                self.stats.sets_passed += 1
                self.stats.by_sets += len(passed)
                for index in passed:
                    self._accept(index)
                taken += passed
        return taken

    def _revisit(self, view: GraphView) -> List[int]:
        """End of the stream: each closed group whose rejected loop closures hold a consistent set
        of ``consensus.min_support`` takes the innovation test again, against the final map, once
        per accepted set; it goes in only where that map is tight. A group that expired against a
        loose map, before the loops around it were closed, is decided by the map that closed them
        (ais2klinik outlier-free: 23 more true loop closures, objective x126.6 -> x96.7; the
        group outliers of Ring, RingCity and Manhattan + 1000 all fail it again). Where the stream
        shows few outliers a set of NEAR_SUPPORT times ``min_support`` that fails goes in when
        that many pass at NEAR_MISS times the bound, over a long loop (more than 2 windows): the marginal takes
        the odometry's error for white at the graph's factor, and over a long loop a bias drifts
        more (ais2klinik's 3071 -> 6204 ..: nine consistent ones at 2.5 - 2.7 times the bound; the
        false groups' sets of Ring, RingCity, Manhattan, Sphere2500, City10000 + 1000 group at 15 -
        1e5 times; over short loops Sphere2500 + 100 localgroup seed 1 took 6 false). One group a
        round: the next is tested against the map with it."""
        support = self.config["consensus.min_support"]
        for g in self._groups:
            if g in self._open or g.revisited == self._version:
                continue
            g.revisited = self._version
            rejected = [i for i in g.members if self._state.get(i) is State.REJECTED and i not in self._pool][-MAX_GROUP:]
            if len(rejected) < support:
                continue
            best = self._consistent(rejected)
            if len(best) < support:
                continue
            self.stats.revisited += 1
            passed, loose = self._innovation(best, view, need=support)
            if loose or not self._scale_known():
                continue
            if len(passed) < support and self._few_outliers() and len(best) >= NEAR_SUPPORT * support \
                    and self._long(best[0]):
                passed = self._innovation(best, view, NEAR_MISS * self._scale, need=NEAR_SUPPORT * support)[0]
                if len(passed) < NEAR_SUPPORT * support:
                    continue
                self.stats.near_misses += len(passed)
            if len(passed) < support:
                continue
            for index in passed:
                self._accept(index)
            self.stats.by_revisit += len(passed)
            return passed  # one group per round: the next sees the map with it
        return []

    def _good_odds(self) -> bool:
        """Whether the stream has shown at least LONE_ODDS accepted loop closures per rejected one:
        the prior the end steps that take a loop closure no group vouches for (alone again, lone at
        the end) need. Where random outliers crowd the stream, one of them alone passes as easily
        as a true one (MIT + 1000 random seed 1, perfect identities: five short ones went in alone
        again, all false)."""
        return self._accepted >= LONE_ODDS * (len(self._rejected) + 1)

    def _few_outliers(self) -> bool:
        """Whether the stream has shown few outliers, the prior of the end steps that take a set
        no group's support vouches for (a near miss, a pair, a run of three, one alone again): the
        lone odds (_good_odds), or rejected loop closures so sparse over the keyframe pairs that a
        box of 2 RUN_GAP + 1 keyframes at each end holds SPARSE_BOX of them on average. Random
        outliers that sparse rarely meet in one revisit's window, nor fall between two keyframes
        the map puts at one place (ais2klinik + 1000 random: 0.13 a box, none of the 1000 within
        PLAUSIBLE agree bounds of the final estimate; MIT + 1000 45, Manhattan + 1000 2.4)."""
        return self._good_odds() or self._sparse()

    def _sparse(self) -> bool:
        """Whether the rejected loop closures hold at most SPARSE_BOX on average in a box of 2
        RUN_GAP + 1 keyframes at each end (_few_outliers): alone again looks further there (_alone)."""
        keyframes = self.chain.newest() + 1
        return len(self._rejected) * (2 * RUN_GAP + 1) ** 2 <= SPARSE_BOX * keyframes ** 2 / 2

    def _first_look(self, step: str) -> bool:
        """Whether an end step (singles, runs, pairs, shared) looks at this accepted set and these
        rejected loop closures for the first time: each looks once, what it found wanting stays so
        until the map changes or more are rejected (the end's first round expires what was still
        pending after the steps ran). Softening changes the map too: cubicle's 5701 -> 5703 and
        5710 -> 5712 (across odometry gaps, information 3e8 - 1e9 along one axis, chi2 2e3 - 8e3 at
        the estimate) were left rejected by the map before it and pass the softened one (innovation
        5.1 / 1.9 against a bound of 6.0)."""
        seen = (self._version, len(self._rejected), len(self._soft))
        if self._looked.get(step) == seen:
            return False
        self._looked[step] = seen
        return True

    def _singles_final(self, view: GraphView) -> List[int]:
        """End of the stream, no group left to revisit: rejected loop closures the final estimate
        nearly agrees with (within PLAUSIBLE agree bounds) take the singles' innovation test again,
        once per accepted set, and go in where the final map is tight. Singles tests a pending one
        once, against the map of then; one alone in its group expired against a map that later
        loops tightened (ais2klinik's 4977 -> 5143: chi2 15.4 against an agree bound of 2.3, passing
        the final map's marginal; 28 such outlier-free)."""
        if not self._few_outliers() or not self._first_look("singles"):
            return []
        todo = [i for i in self._rejected if not self._gap_guess(i)]
        if not todo:
            return []
        taken = self._alone(todo, view, need=1)
        self.stats.final_singles += len(taken)
        return taken

    def _runs_final(self, view: GraphView) -> List[int]:
        """End of the stream: rejected revisits each alone in its group (fewer than
        ``consensus.min_support`` members: no set test ever saw them) that follow one another as a
        run, each end within RUN_GAP keyframes of the last one's, at one span (newer - older, a
        stretch travelled again the same way) or one sum (newer + older, travelled backwards),
        within ``consensus.window`` plus the newer ends' gap (:meth:`_lone_runs`); the run's
        consistent set goes in as one revisit's would
        (:meth:`_map_test`'s support: ``run_support`` where the map is loose, provisional), each
        member tested with its own marginal (a run's loops differ: 400 - 1120 steps in the test's
        world). A loose run goes in only while the stream has shown at most RUN_ODDS rejected loop
        closures per accepted one: where random outliers crowd it, lone ones at one span pass each
        other's long cycles (MIT + 1000 random: six spanning 349 - 359 keyframes went in as a run).
        Where the stream shows few outliers (_few_outliers, where a pair of one group goes in:
        _pairs_final) a loose run needs only ``min_support`` (ais2klinik's 10166 -> 10574, 10131 ->
        10606, 10102 -> 10634).
        A revisit whose loop closures come every 14 - 56 keyframes (ais2klinik: 7765 -> 13777,
        7755 -> 13787, 7734 -> 13805 ..) never shares a group, whose ends lie within one window.
        One run a round, the runs built once per accepted set."""
        if not self._first_look("runs"):
            return []
        support = self.config["consensus.min_support"]
        for run in self._lone_runs():
            run = run[-MAX_GROUP:]
            if len(run) < support:
                continue
            best = self._consistent(run)
            if len(best) < support:
                continue
            tests = {i: self._innovation([i], view, need=1) for i in best}  # a marginal each: a run is long
            passed = [i for i in best if tests[i][0]]
            tight = not any(tests[i][1] for i in passed) and self._scale_known()
            if not (tight or self._run_odds()):  # a loose run only where outliers do not crowd the stream
                continue
            if len(passed) < (support if tight or self._few_outliers() else self.config["consensus.run_support"]):
                continue
            first = self._links[passed[0]]
            group = Group(len(self._groups), [], [first.source] * 2, [first.target] * 2, provisional=not tight)
            self._groups.append(group)
            for index in passed:  # the run becomes one group (its audit, its conflicts)
                self._group_of[index].members.remove(index)
                group.take(self._links[index].source, self._links[index].target, index)
                self._group_of[index] = group
            for index in passed:
                self._accept(index)
            self.stats.runs += len(passed)
            return passed
        return []

    def _lone_runs(self) -> List[List[int]]:
        """The rejected revisits (spanning more than 2 windows: short loops are where local outliers
        are) alone in their groups, chained into runs (:meth:`_runs_final`) in the order of their
        newer ends, each joining the first run it continues: at one span or one sum, whichever the
        run's first two show (the nearer), drifting by at most ``consensus.window`` plus the newer
        ends' gap, as where the two passes laid keyframes at different rates (MIT's 595 -> 776,
        564 -> 791: 15 keyframes on, 31 back; the sum drifts by 16)."""
        support = self.config["consensus.min_support"]
        window = self.config["consensus.window"]
        lone = sorted((i for i in self._rejected
                       if self._group_of[i].gap is None and len(self._group_of[i].members) < support
                       and not self._group_of[i].accepted and self._long(i)),
                      key=lambda i: (self._links[i].target, self._links[i].source))
        runs: List[List[int]] = []
        ways: List[Optional[int]] = []  # +1: one span, -1: one sum, None: one member so far
        for index in lone:
            link = self._links[index]
            for k, run in enumerate(runs):
                last = self._links[run[-1]]
                if not 0 <= link.target - last.target <= RUN_GAP or abs(link.source - last.source) > RUN_GAP:
                    continue
                slack = window + (link.target - last.target)  # the two passes' keyframe rates may differ
                drift = {1: abs((link.target - link.source) - (last.target - last.source)),  # one span
                         -1: abs((link.target + link.source) - (last.target + last.source))}  # one sum
                way = ways[k] or min(drift, key=drift.get)
                if drift[way] <= slack:
                    run.append(index)
                    ways[k] = way
                    break
            else:
                runs.append([index])
                ways.append(None)
        return runs

    def _lone_final(self, view: GraphView) -> List[int]:
        """End of the stream, nothing else to take: a lone loop closure that passes the innovation
        test against the final map where that map is still loose (the loop it closes, closed by
        nothing else, as Bicocca's 6338 -> 1 of the whole run onto its start) goes in,
        provisional, when the stream has shown at least LONE_ODDS accepted loop closures per
        rejected one. The map cannot tell such a loop closure from an outlier; the stream's odds
        can: where outliers are rare, one that fits the loose map is more likely true (Bicocca
        0.350 - 0.550: 2.5 - 2.8 m -> 0.92 - 1.08, as rrr); where they crowd (Ring, MIT + random)
        the pool waits for its clique as before. One a round (the next sees the map with it), each
        member tested once per accepted set. Lone: of the pool, or of a group whose consistent set
        stayed below ``consensus.min_support`` (Bicocca 0.775 - 0.825's 6252 -> 7919 ..: three
        whose pairwise cycles fail the bound by one pair, 2.69 -> 2.51 m, as rrr); both gather
        only where the map is sparse (LONE_DENSITY)."""
        if not self._good_odds():
            return []
        for index in list(self._pool) + [i for i in self._short if i not in self._pool]:
            if self._state.get(index) is not State.REJECTED or self._lone_tried.get(index) == self._version:
                continue
            self._lone_tried[index] = self._version
            passed, loose = self._innovation([index], view, need=1)
            if passed and loose:
                self._group_of[index].provisional = True
                self._accept(index)
                self._pool.pop(index, None)
                self.stats.lone += 1
                return [index]
        return []

    def _pairs_final(self, view: GraphView) -> List[int]:
        """End of the stream, nothing else to take, where the stream shows few outliers: two mutually
        consistent rejected loop closures of one closed group none of whose members went in (one
        short of ``consensus.min_support``) that both pass the innovation test against the final
        map go in, provisional where that map is loose (or its noise unknown). Where the map is
        dense, a loop closure alone far from the estimate is taken for an outlier (the lone pool
        does not gather) and the revisit test needs three; two that agree with each other through a
        few steps of odometry are rarely random (ais2klinik's 4652 -> 5357 / 4654 -> 5358, chi2 2870
        against the estimate of a map loose there, the full graph's objective x48 -> x16 with
        them). One pair a round."""
        if not self._few_outliers() or not self._first_look("pairs"):
            return []
        support = self.config["consensus.min_support"]
        for g in self._groups:
            if g in self._open or g.accepted or g.gap is not None:
                continue
            rejected = [i for i in g.members if self._state.get(i) is State.REJECTED][-MAX_GROUP:]
            if len(rejected) < 2:
                continue
            best = self._consistent(rejected)
            if len(best) != 2 or len(best) >= support:  # a set of min_support: the revisit's test (9.)
                continue
            passed, loose = self._innovation(best, view, need=2)
            if len(passed) < 2:
                continue
            g.provisional = g.provisional or loose or not self._scale_known()  # as _map_test's
            for index in passed:
                self._accept(index)
            self.stats.pairs += len(passed)
            return passed
        return []

    def _shared_final(self, view: GraphView) -> List[int]:
        """End of the stream, nothing else to take: rejected loop closures that share one keyframe,
        each left out of a revisit that went in (most of its group near the estimate accepted),
        nearly agreeing with the estimate (within PLAUSIBLE agree bounds), whose places for that
        keyframe agree with each other (each pair's cycle through the map's path between their
        other ends) go in together when ``consensus.min_support`` of them from at least two groups
        do. Several revisits that
        put one keyframe at the same place, where the map puts it a little elsewhere, say its own
        odometry is off (Intel's 75 / 194 / 559 -> 698: each chi2 40 - 49 against the map, 0.08 m
        and 0.09 rad off, alike to 0.01): the map cannot vouch for them, their agreement can. Random
        outliers at one keyframe claim the places of their other ends, which lie apart; in groups
        mostly rejected they are not looked at (grid3D_small + 1000, whose 125 keyframes make two
        groups of hundreds, 30 % accepted: 255 -> 772 false without that). Near the estimate: a
        group's members within PLAUSIBLE agree bounds, accepted or not (counting all, random
        outliers that joined a revisit's group diluted it: Intel + 200 % seed 5, 3 of 7 accepted,
        x1.241). Once per accepted set; one keyframe a round (the next sees the map with it)."""
        if not self._first_look("shared"):
            return []
        support = self.config["consensus.min_support"]
        rejected = [i for i in self._rejected if not self._gap_guess(i)]
        if len(rejected) < support:
            return []
        undecided = rejected + list(self._pending)  # in the end's first round some still wait
        chi2 = self.residuals.chi2_rows(view.estimate, [self.residuals.row_of[i] for i in undecided])
        plausible = PLAUSIBLE * self.agree_bound * self._scale
        near = {index for index, x in zip(undecided, chi2) if x <= plausible}
        at: Dict[int, List[int]] = {}
        for index in rejected:
            group = self._group_of[index]
            if index in near and len(group.accepted) > sum(1 for i in group.members if i in near):
                link = self._links[index]
                at.setdefault(link.source, []).append(index)
                at.setdefault(link.target, []).append(index)
        for keyframe in sorted(k for k, members in at.items() if len(members) >= support):
            members = at[keyframe]
            if len({self._group_of[i].id for i in members}) < 2:
                continue  # one revisit's run: its group's set test decided it
            bound = self._bound
            best = consistent_set(members, lambda i, j: self._shared_pair_chi2(keyframe, i, j) <= bound)
            if len(best) < support or len({self._group_of[i].id for i in best}) < 2:
                continue
            for index in best:
                self._accept(index)
            self.stats.shared += len(best)
            return best
        return []

    def _twins_final(self, view: GraphView) -> List[int]:
        """End of the stream, nothing else to take: a rejected loop closure between the same two
        keyframes as an accepted one goes in where the two measurements agree (their difference's
        chi2, both covariances, within the bound): its twin vouches for it, whatever the map says.
        A loop closure precise along axes its twin is loose on fails the map by far more than it
        fails its twin: cubicle's 7447 (3701 -> 3703, across an odometry gap, information 4e5 -
        7e8) is 0.085 from its accepted twin 7446 (information <= 4e6) and 6346 from a final map
        2 - 7 cm / rad off along its twin's loose axes; left out, the objective is x3.37 of the
        optimum (session 38). Not gated by the outlier odds: one that agrees with an accepted
        measurement of the same step says nothing new. Once per accepted set."""
        if not self._first_look("twins"):
            return []
        accepted: Dict[Tuple[int, int], List[int]] = {}
        for index in sorted(self._in_graph):
            link = self._links[index]
            accepted.setdefault((link.source, link.target), []).append(index)
        bound = self._bound
        taken = []
        for index in sorted(self._rejected):
            link = self._links[index]
            if any(self._pair_chi2(index, twin) <= bound for twin in accepted.get((link.source, link.target), [])):
                self._accept(index)
                taken.append(index)
        self.stats.twins += len(taken)
        return taken

    def _toward(self, index: int, keyframe: int) -> Link:
        """A loop closure as the step from its other end to ``keyframe``."""
        link = self._links[index]
        if link.target == keyframe:
            return link
        return Link(link.target, keyframe, *backwards(link.measurement, link.covariance))

    def _shared_pair_chi2(self, keyframe: int, i: int, j: int) -> float:
        """The cycle chi2 of two loop closures that end at one keyframe: the map's path between their
        other ends, then one of them, against the other (the path at the shared end is empty)."""
        return self._path_pair_chi2(self._toward(i, keyframe), self._toward(j, keyframe))

    def _consistent(self, indices: List[int], gap: bool = False) -> List[int]:
        """The largest mutually consistent subset (each pair's cycle test done once; the links of a
        group are near each other at both ends, so their cycles are short). ``gap``: loop closures
        across an unknown step, whose ends lie anywhere on either side: their cycles go along the
        map's least uncertain paths (through odometry alone, hundreds of steps, random outliers
        passed: 2 of 100 went in on the grid world of test_gaps)."""
        pair = self._gap_pair_chi2 if gap else self._pair_chi2
        return consistent_set(indices, lambda i, j: pair(i, j) <= self._bound)

    def _gap_pair_chi2(self, i: int, j: int) -> float:
        """The cycle chi2 of two loop closures across a gap, each side along the map's path."""
        return self._path_pair_chi2(self._links[i], self._links[j])

    def _path_pair_chi2(self, c1: Link, c2: Link) -> float:
        """The cycle chi2 of two links closed by the map's paths between their sources and between
        their targets; inf where either path is loose (the map cannot tell: a random outlier passed
        along 7-8 m paths of the synthetic ring + 100 with a message lost, and the gap group took
        it, 29.6 m)."""
        start, start_cov, _ = self.paths.relative(c2.source, c1.source)
        end, end_cov, _ = self.paths.relative(c1.target, c2.target)
        if self._loose(start_cov) or self._loose(end_cov):
            return math.inf
        path = compose(compose((start, start_cov), (c1.measurement, c1.covariance)), (end, end_cov))
        error = logmap(c2.measurement.between(path[0]))
        return float(error @ np.linalg.solve(path[1] + c2.covariance, error))

    def group_factor(self, members: Sequence[int]) -> float:
        """The variance factor loop closures' mutual cycles show: the median of their pairwise cycle
        chi2 over the chi2 median (:meth:`_measure_noise`; benchmarks/revisit_noise.py)."""
        chi2 = [self._pair_chi2(i, j) for a, i in enumerate(members) for j in members[a + 1:]]
        return float(np.median(chi2)) / chi2_quantile(0.5, self.dof)

    def _pair_chi2(self, i: int, j: int) -> float:
        """The cycle chi2 of two loop closures (at the stated covariances), computed once."""
        key = (i, j) if i < j else (j, i)
        hit = self._pairs.get(key)
        if hit is None:
            hit = self._pairs[key] = cycle_chi2(self.chain, self._links[i], self._links[j])[0]
        return hit

    def _map_test(self, members: List[int], view: GraphView) -> List[int]:
        """The set (of one group) through the innovation test, with ``consensus.run_support``
        members needed where the map is loose; failing, it may still win a conflict
        (:meth:`_conflict`). Empty: the set does not go in. A set that failed only for support
        (every member passed, the map loose) is tested again once it has ``run_support``, not
        twice its size: Bicocca's revisits of 4 - 5 loop closures waited for 6 (the lone pool's
        ``loose_support``, which they needed until session 22), then 8 - 10, and never got there
        (2.8 m instead of 1.05 on Bicocca 0.250 - 0.325). One revisit's members are tested
        against each other through a few steps of odometry, a tight test; the lone pool's
        through long loops, so it keeps 6 (at 4, 30 random outliers beside 36 lone loop
        closures formed cliques: test_lone_loop_closures_in_long_loops)."""
        passed, loose = self._innovation(members, view)
        tight = not loose and self._scale_known()  # before the graph shows its noise, the stated one is all there is
        support = self.config["consensus.min_support"] if tight else self._run_support()
        if len(passed) >= support:
            for index in passed:
                self._group_of[index].provisional = self._group_of[index].provisional or not tight
            return passed
        if len(passed) == len(members):
            self._group_of[members[0]].retry_at = support
        return self._conflict(members)

    def _run_support(self) -> int:
        """Members one revisit's consistent set needs against a loose map: ``consensus.run_support``,
        or the lone pool's ``consensus.loose_support`` while the stream has shown more than
        RUN_ODDS rejected loop closures per accepted one (Ring + 1000 group seed 2: four of a false
        group of ten passed the loose ring where all 421 decided so far were rejected, 85 m;
        Bicocca's true runs of 4 - 5 came at odds up to 2.4)."""
        return self.config["consensus.run_support"] if self._run_odds() else self.config["consensus.loose_support"]

    def _run_odds(self) -> bool:
        """Whether the stream has shown at most RUN_ODDS rejected loop closures per accepted one."""
        return len(self._rejected) + 1 <= RUN_ODDS * (self._accepted + 1)

    def _innovation(self, members: List[int], view: GraphView,
                    scale: Optional[float] = None, need: int = 0) -> Tuple[List[int], bool]:
        """The members that agree with the estimate within their covariance plus iSAM2's marginal
        covariance of the relative pose of their keyframes (the chi2 a loop closure would add to
        the graph, to first order), and whether that marginal is loose: its translation standard
        deviation, at the graph's variance factor, above ``consensus.loose_steps`` odometry steps
        (the map cannot tell a false loop closure between places that far apart from a true one).
        ``scale``: the bound's variance factor instead of the graph's. ``need``: the members the
        caller needs (an end step's re-test); fewer pass even with RETEST_SLACK times the marginal
        this pair of keyframes had when last asked, and none is asked (:meth:`_fails_again`)."""
        rep = self._links[members[len(members) // 2]]
        read = self._reader(view.estimate)
        bound = self.single_bound * (scale or self._scale)
        if need and self._fails_again(members, rep, read, bound, need):
            self.stats.spared += 1
            return [], self._loose(self._last_relative[(rep.source, rep.target)])
        relative = self._relative_covariance(rep, view)
        if relative is None:  # no marginal (a solver fault): the least uncertain path's, an upper bound
            relative = self.paths.relative(rep.source, rep.target)[1]
        else:
            self._last_relative[(rep.source, rep.target)] = relative
        return self._passing(members, relative, read, bound), self._loose(relative)

    def _passing(self, members: List[int], relative: np.ndarray, read: Callable[[int], Any],
                 bound: float) -> List[int]:
        """The members whose error against the estimate, with their covariance plus ``relative``
        (the relative pose's), is within ``bound``."""
        passed = []
        for index in members:
            link = self._links[index]
            error = self._error(link, read)
            if float(error @ np.linalg.solve(link.covariance + relative, error)) <= bound:
                passed.append(index)
        return passed

    def _fails_again(self, members: List[int], rep: Link, read: Callable[[int], Any], bound: float,
                     need: int) -> bool:
        """Whether fewer than ``need`` members pass the innovation test even with RETEST_SLACK times
        the marginal last asked for this pair of keyframes: accepted loop closures only shrink it,
        so the test at the current map fails too. Softening and revocations loosen it by any
        amount (a Huber weight of 0.02 is 50 times the covariance) and forget every cached one
        (cubicle's 7423, 3700 -> 3702, passed only the softened map: x2.967 of the optimum's
        objective while left out). The end's rounds re-test every closed group after each one that
        goes in; on cubicle + 1000 random each marginal takes 1 - 3 s, and 11 rounds of them took
        509 s."""
        last = self._last_relative.get((rep.source, rep.target))
        return last is not None and len(self._passing(members, RETEST_SLACK * last, read, bound)) < need

    def _long(self, index: int) -> bool:
        """Whether a loop closure spans more than 2 windows (``reach``): a long loop, away from
        where local outliers are."""
        link = self._links[index]
        return link.target - link.source > self.reach

    def _loose(self, covariance: np.ndarray) -> bool:
        """A relative pose's translation standard deviation, at the graph's variance factor, above
        ``consensus.loose_steps`` odometry steps."""
        rows = slice(0, 2) if self.dim == 2 else slice(3, 6)
        spread = math.sqrt(self._scale * max(0.0, float(np.linalg.eigvalsh(covariance[rows, rows])[-1])))
        return spread > self.config["consensus.loose_steps"] * self._step_length()

    def _singles(self, view: GraphView, final: bool) -> List[int]:
        """Pending loop closures the estimate nearly agrees with (chi2 within PLAUSIBLE times the
        agree bound), each through the innovation test once, taken where the map is tight: a
        loop closure alone closing a long loop (Manhattan 327 -> 2907) that random, local and
        group outliers, metres off, never come near."""
        waits = self._waits(final)
        todo = [i for i in self._pending if i not in self._single_tested and not waits(i) and not self._gap_guess(i)]
        if not todo:
            return []
        self._single_tested.update(todo)
        taken = self._alone(todo, view)
        self.stats.singles += len(taken)
        return taken

    def _alone(self, candidates: List[int], view: GraphView, need: int = 0) -> List[int]:
        """The candidates near the estimate (chi2 within PLAUSIBLE agree bounds) that pass the
        innovation test, each alone, where the map is tight: accepted. ``need``: 1 for the end's
        re-test (:meth:`_innovation`). There, where the rejected ones are sparse (_sparse), one
        within the bound along the map's least uncertain path is near too (:meth:`_within_path`),
        and one over a long loop passes at NEAR_MISS times the bound, as a revisit's large set does
        (ais2klinik outlier-free: 3691 -> 5734, 330 -> 6671, 7656 -> 13884 beyond the gate; 7716 ->
        13822, 3237 -> 6028, 5683 -> 6026 at 1.6 - 3.1 times the bound; x2.237 -> x1.000)."""
        chi2 = self.residuals.chi2_rows(view.estimate, [self.residuals.row_of[i] for i in candidates])
        sparse = bool(need) and self._sparse()
        taken = []
        for index, x in zip(candidates, chi2):
            if x > PLAUSIBLE * self.agree_bound * self._scale and not self._plausible_short(index, view.estimate) \
                    and not (sparse and self._within_path(index, view.estimate)):
                continue
            scale = NEAR_MISS * self._scale if sparse and self._long(index) else None
            passed, loose = self._innovation([index], view, scale, need=need)
            if passed and not loose:
                self._accept(index)
                taken.append(index)
        return taken

    def _reader(self, estimate: gtsam.Values) -> Callable[[int], Any]:
        """The estimate's pose by key (atPose2 / atPose3): what _error and the tests read."""
        return estimate.atPose2 if self.dim == 2 else estimate.atPose3

    def _error(self, link: Link, read: Callable[[int], Any]) -> np.ndarray:
        """A link's measurement against the estimate (``read``: its atPose2 / atPose3), in the
        tangent space of the measurement: what agree, the innovation test and _plausible_short weigh."""
        predicted = read(self.chain.keys[link.source]).between(read(self.chain.keys[link.target]))
        return logmap(link.measurement.between(predicted))

    def _plausible_short(self, index: int, estimate: gtsam.Values) -> bool:
        """Whether a loop closure within SHORT_SPAN keyframes lies within PLAUSIBLE agree bounds of
        the estimate once the odometry's covariance between its ends is added to its own. That
        covariance bounds the map's marginal there from above, so one beyond is beyond the
        innovation test too; one within takes it. Where a loop closure states information of 1e6 -
        1e8 along a direction its odometry leaves loose, a few cm off the estimate is chi2 1e3 - 1e5
        alone (cubicle's 14 rejected ones, 1 - 3 keyframes apart, which its optimum fits: x176 of
        its objective without them); a local outlier between places metres apart stays far. Over
        longer spans the innovation test alone let outliers through that fit a loose stretch: a
        local one 1 m off over 17 steps of Manhattan (+ 1000 local seed 1) and a random one over 19
        of Sphere400 (+ 1000 random, noisy, seed 1), whose loop closures state far more than its
        odometry there."""
        link = self._links[index]
        if link.target - link.source > SHORT_SPAN:
            return False
        between = odometry(self.chain, link.source, link.target)[1]
        read = self._reader(estimate)
        return bool(self._passing([index], between, read, PLAUSIBLE * self.agree_bound * self._scale))

    def _within_path(self, index: int, estimate: gtsam.Values) -> bool:
        """Whether a loop closure passes the innovation test's bound with the covariance of the map's
        least uncertain path between its ends (:mod:`.map_path`) in place of the marginal. That path
        is one of the ways the map knows the relative pose, so its covariance bounds the marginal
        from above: one beyond is beyond the innovation test too."""
        link = self._links[index]
        path = self.paths.relative(link.source, link.target)[1]
        read = self._reader(estimate)
        return bool(self._passing([index], path, read, self._bound))

    def _step_length(self) -> float:
        """Median translation of one odometry edge over the newest 1000 (the unit of
        consensus.loose_steps); each edge's length measured once (recomputing the window per
        query was 0.55 s of Manhattan + 1000 random's 8.6 s)."""
        n = len(self.chain.dead_reckoning)
        if self._steps[0] != n:
            dr = self.chain.dead_reckoning
            for k in range(max(1, len(self._step_lengths) + 1), n):
                self._step_lengths.append(float(np.linalg.norm(dr[k - 1].between(dr[k]).translation())))
            window = self._step_lengths[max(0, n - 1 - 1000):]
            self._steps = (n, float(np.median(window)) if window else 1.0)
        return max(self._steps[1], 1e-6)

    def _relative_covariance(self, link: Link, view: GraphView) -> Optional[np.ndarray]:
        """iSAM2's marginal covariance of the relative pose link.source -> link.target (in the
        target's frame); None when it fails."""
        if view.joint_marginal is None:
            return None
        ka, kb = self.chain.keys[link.source], self.chain.keys[link.target]
        try:
            joint = view.joint_marginal([ka, kb])
        except RuntimeError:
            return None
        self.stats.marginals += 1
        read = self._reader(view.estimate)
        to_target = -read(ka).between(read(kb)).inverse().AdjointMap()  # d(xa^-1 xb) / d xa
        aa, ab, bb = joint.at(ka, ka), joint.at(ka, kb), joint.at(kb, kb)
        return to_target @ aa @ to_target.T + to_target @ ab + ab.T @ to_target.T + bb

    def _conflict(self, members: List[int]) -> List[int]:
        """A set the map rejects, tried against the least uncertain path with the excludable groups
        on it (:meth:`_excludable`) left out in turn, weakest first; when it then passes with more
        members than each left out group has, those are revoked."""
        excluded: List[int] = []
        rep = self._links[members[len(members) // 2]]
        for _ in range(MAX_CONFLICTS + 1):
            pose, covariance, groups = self.paths.relative(rep.source, rep.target, set(excluded))
            passed = [i for i in members
                      if self._against(self._links[i], rep, pose, covariance) <= self._bound]
            loose = self._loose(covariance)
            # revoking takes more than accepting: against a loose path, twice the loose support
            need = 2 * self.config["consensus.loose_support"] if loose else self.config["consensus.min_support"]
            if excluded and len(passed) >= need:
                if any(len(self._groups[gid].accepted) >= len(passed) or self._vouched(self._groups[gid], excluded)
                       for gid in excluded):
                    return []
                for gid in excluded:
                    self._revoke(self._groups[gid])
                for index in passed:
                    self._group_of[index].provisional = self._group_of[index].provisional or loose
                return passed
            rest = [gid for gid in groups if gid not in excluded and self._excludable(self._groups[gid])]
            if not rest:
                return []
            excluded.append(min(rest, key=lambda gid: len(self._groups[gid].accepted)))
        return []

    def _vouched(self, group: Group, excluded: List[int]) -> bool:
        """Whether the map without the conflict's left-out groups vouches for ``group``: most of
        its accepted loop closures pass against a tight path between its ends. Then the map cannot
        tell it from the set that would revoke it, and it stays (Sphere2500 + 1000 group seed 3: a
        true loop closure the estimate agreed with was revoked by three members of a false group,
        perfect identities between neighbouring rings, that passed against the loose-ish path
        around it; 3.295 m)."""
        members = sorted(group.accepted)
        rep = self._links[members[len(members) // 2]]
        pose, covariance, _ = self.paths.relative(rep.source, rep.target, set(excluded))
        if self._loose(covariance):
            return False
        passed = sum(self._against(self._links[i], rep, pose, covariance) <= self._bound
                     for i in members)
        return 2 * passed > len(members)

    def _audit(self) -> None:
        """After the accepted set changed: each provisional group, weakest first, against the map without it;
        if most of it fails along a path only through groups with more loop closures, it is revoked.
        A false group taken where the map was loose otherwise stays beside the true revisit that
        came later (that one passed the loose map with it in) and both bend the map (Ring + 1000
        group seed 3: 114 m)."""
        for group in sorted((g for g in self._groups if g.provisional and g.accepted), key=lambda g: len(g.accepted)):
            members = sorted(group.accepted)
            rep = self._links[members[len(members) // 2]]
            pose, covariance, via = self.paths.relative(rep.source, rep.target, {group.id})
            if not via or any(len(self._groups[gid].accepted) <= len(members) for gid in via):
                continue
            failed = sum(self._against(self._links[i], rep, pose, covariance) > self._bound
                         for i in members)
            if 2 * failed > len(members):
                self.stats.audited += 1
                self._revoke(group)

    def _against(self, link: Link, rep: Link, pose, covariance: np.ndarray) -> float:
        """chi2 of ``link`` against the map's rep.source -> rep.target moved to its own keyframes by
        the odometry between them (a few keyframes inside one group)."""
        moved = compose(compose(odometry(self.chain, link.source, rep.source), (pose, covariance)),
                        odometry(self.chain, rep.target, link.target))
        error = logmap(link.measurement.between(moved[0]))
        return float(error @ np.linalg.solve(moved[1] + link.covariance, error))

    def _excludable(self, group: Group) -> bool:
        """A group a conflict may leave out: provisional, or fewer than ``consensus.min_support``
        accepted (one an outlier group's member, agreeing with the map it bent, started alone)."""
        return group.provisional or len(group.accepted) < self.config["consensus.min_support"]

    def _revoke(self, group: Group) -> None:
        """A group that lost a conflict: its loop closures leave the graph (rejected)."""
        self.stats.revoked_groups += 1
        group.provisional = False
        self.stats.revoked += len(group.accepted)
        for index in list(group.accepted):
            self._reject(index)
        self._last_relative.clear()  # fewer loop closures: the marginals last asked no longer bound the next ones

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
        before = self._state.get(index)
        if before is not state:
            self._state[index] = state
            self._accepted += (state is State.ACCEPTED) - (before is State.ACCEPTED)
            self._changed.add(index)
            link = self._links[index]
            if (state is State.ACCEPTED or before is State.ACCEPTED) and link.target - link.source > self.reach:
                for end in (link.source, link.target):
                    self._touch(end, 1 if state is State.ACCEPTED else -1)

    def _touch(self, ordinal: int, change: int) -> None:
        """One more (+1) or one fewer (-1) accepted revisit touching ``ordinal``."""
        count = self._touch_count.get(ordinal, 0) + change
        if count and not self._touch_count.get(ordinal):
            bisect.insort(self._touched, ordinal)
        elif not count:
            self._touched.pop(bisect.bisect_left(self._touched, ordinal))
        if count:
            self._touch_count[ordinal] = count
        else:
            del self._touch_count[ordinal]

    def _selection(self) -> Selection:
        """Accepted loop closures enter the graph, revoked ones leave it, the rest only change state."""
        add = sorted(i for i in self._changed if self._state[i] is State.ACCEPTED and i not in self._in_graph)
        remove = sorted(i for i in self._changed if self._state[i] is not State.ACCEPTED and i in self._in_graph)
        return selection_of(add, remove, self._changed, self._in_graph)
