"""RRR's own copy of the odometry (by keyframe ordinal) and of the loop closures' factors, and the
intra-cluster test over it (module doc of :mod:`.rrr`).

Apart from :class:`~.rrr.RRRMode` so that a worker process (:mod:`.rrr_worker`) can hold a copy fed
the same edges and run intra tests on the second core: the test needs nothing but this chain and
the cluster's links, and the same edges in the same order give the same numbers in both processes.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import gtsam
import numpy as np

from ..core.edges import Edge, Pose, tangent_dim
from .base import between_factor, gaussian_noise, pose_key, prior_factor
from .chi2 import chi2_quantile

log = logging.getLogger(__name__)

#: A composed odometry edge that turns more than this (rad) in the intra solve, or whose chi2
#: passes the bound of one edge, sends the test to the full chain (OdometryChain.intra_solve).
COMPOSED_MAX_TURN = 0.2

#: The intra solve keeps a pose every this many keyframes of a span besides the ones the links
#: touch, so that no composed edge is longer: a long chain that must bend (City10000: heading
#: corrections of 1-2.5 rad over spans of thousands of keyframes) bends little over each piece,
#: within its linearisation (City10000 + 1000 random, first 4000 keyframes: 187 of 243 intra
#: tests kept composed, each decided as the full solve decides; with one edge between touched
#: poses, 31 of the first 123).
COMPOSED_SEGMENT = 10


@dataclass
class IntraOutcome:
    """One cluster's intra test: the links that passed (None: the whole cluster failed), and how
    many of its solves were kept composed (for the mode's stats)."""

    good: Optional[List[int]]
    composed: int = 0


class OdometryChain:
    """The odometry RRR has seen, indexed by the ordinal (creation order) of the keyframe each edge
    creates, with what the tests need precomputed, and the factors of the loop closures."""

    def __init__(self, dim: int, config: Mapping[str, Any]) -> None:
        self.dim = dim
        self.dof = tangent_dim(dim)
        self.config = dict(config)
        self.quantile: float = config["rrr.chi2_quantile"]
        self.link_bound = chi2_quantile(self.quantile, self.dof - 1)
        self._edge_bound = chi2_quantile(self.quantile, self.dof)  # one composed odometry edge
        self.ordinal: Dict[int, int] = {}
        self.keyframes: List[int] = []
        self.keys: List[int] = []  # pose key per ordinal
        self.dr_values = gtsam.Values()  # dead reckoning of every keyframe (intra start values)
        self._chains: Dict[int, Tuple[int, gtsam.NonlinearFactorGraph]] = {}  # lo -> (hi, odometry lo..hi)
        self.odometry: List[Optional[gtsam.NonlinearFactor]] = []
        self.dead_reckoning: List[Pose] = []
        # prefix sums for composing odometry (see composed): sum of Ad(DR_k) Sigma_k Ad(DR_k)^T
        # over the odometry creating ordinals 1..k, and the count of odometry not from ordinal k - 1
        self._spread: List[np.ndarray] = []
        self._breaks: List[int] = []
        self.ends: Dict[int, Tuple[int, int]] = {}  # lc -> (older, newer) ordinals
        self.lc_factor: Dict[int, gtsam.NonlinearFactor] = {}

    # ------------------------------------------------------------------------ the chain
    def add_odometry(self, edge: Edge) -> None:
        if not self.keyframes:
            self._new_keyframe(edge.source, None, gtsam.Pose2() if self.dim == 2 else gtsam.Pose3())
        if edge.target in self.ordinal or edge.source not in self.ordinal:
            log.debug("rrr: odometry %s->%s does not create a keyframe; not used in tests", edge.source, edge.target)
            return
        factor = between_factor(edge, gaussian_noise(edge.information), pose_key(edge.source), pose_key(edge.target))
        source = self.ordinal[edge.source]
        pose = self.dead_reckoning[source].compose(edge.measurement)
        ad = pose.AdjointMap()
        self._spread.append(self._spread[-1] + ad @ np.linalg.inv(edge.information) @ ad.T)
        self._breaks.append(self._breaks[-1] + (source != len(self.keyframes) - 1))
        self._new_keyframe(edge.target, factor, pose)

    def _new_keyframe(self, keyframe: int, factor: Optional[gtsam.NonlinearFactor], pose: Pose) -> None:
        if not self.keyframes:
            self._spread.append(np.zeros((self.dof, self.dof)))
            self._breaks.append(0)
        self.ordinal[keyframe] = len(self.keyframes)
        self.keyframes.append(keyframe)
        key = pose_key(keyframe)
        self.keys.append(key)
        self.dr_values.insert(key, pose)
        self.odometry.append(factor)
        self.dead_reckoning.append(pose)

    def newest(self) -> int:
        return len(self.keyframes) - 1

    def odometry_count(self) -> int:
        return max(0, len(self.keyframes) - 1)

    def add_loop_closure(self, index: int, edge: Edge) -> Tuple[int, int]:
        """Take a loop closure whose keyframes are both in the chain: its (older, newer) ordinals."""
        a, b = self.ordinal[edge.source], self.ordinal[edge.target]
        self.ends[index] = (min(a, b), max(a, b))
        self.lc_factor[index] = between_factor(edge, gaussian_noise(edge.information), pose_key(edge.source),
                                               pose_key(edge.target))
        return self.ends[index]

    # ------------------------------------------------------------------------ intra test
    def intra(self, members: Sequence[int]) -> IntraOutcome:
        """Odometry + these links alone, from odometry: the links that pass, or None for all
        (``rrr.intra_drops``: first drop the worst link and test again, that many times)."""
        members = list(members)
        how = self.config["rrr.intra_odometry"]
        result, error, used = self.intra_solve(members, how)
        composed = used == "composed"
        good = self.intra_verdict(members, result, error)
        drops = self.config["rrr.intra_drops"]
        while not good and result is not None and len(members) > 1 and drops > 0:
            drops -= 1
            members.remove(max(members, key=lambda i: self.lc_factor[i].error(result)))
            result, error, used = self.intra_solve(members, how)
            composed += used == "composed"
            good = self.intra_verdict(members, result, error)
        return IntraOutcome(good or None, int(composed))

    def edges_bound(self, edges: int) -> float:
        """RRR's bound for the summed chi2 of ``edges`` edges (loop closures, or a whole solved
        graph): ``d * edges - 1`` degrees of freedom."""
        return chi2_quantile(self.quantile, max(1, self.dof * edges - 1))

    def intra_verdict(self, members: Sequence[int], result: Optional[gtsam.Values], error: float) -> Optional[List[int]]:
        """The intra test's decision on a cluster's solve: None when the whole cluster fails (no
        solution, or its total chi2 over the bound), else its links within the per-link bound."""
        if result is None:
            return None
        if 2.0 * error > self.edges_bound(self.odometry_count() + len(members)):  # RRR: every odometry edge + the cluster
            return None
        return [i for i in members if 2.0 * self.lc_factor[i].error(result) < self.link_bound]

    def intra_solve(self, members: Sequence[int], how: str) -> Tuple[Optional[gtsam.Values], float, str]:
        """Solve the intra test's problem (odometry over the cluster's span + its links, from dead
        reckoning): the result, the graph's error there, and how it was solved.

        ``how`` = ``full``: every pose of the span and every odometry edge, as RRR solves it.
        ``composed``: only the poses the links touch, the span's ends and one every
        ``COMPOSED_SEGMENT`` keyframes; the odometry between two of them is one edge, composed
        along the chain with its covariance propagated to first order (:meth:`composed`): the
        full problem with the other poses marginalised out,
        exact for the problem linearised at dead reckoning, where the test starts. The solve
        shrinks from the span (City10000: thousands of poses) to a tenth of it. The solution is
        kept only when every composed edge stayed within its own noise (chi2 under one edge's
        bound) and turned less than ``COMPOSED_MAX_TURN``; otherwise the chain had to bend beyond
        what its linearisation covers and the full problem is solved instead (Bicocca 0.500 with
        100 outliers: 16 of 105 clusters decided otherwise when the composed solve was always kept)."""
        iterations = self.config["rrr.intra_iterations"]
        lo, hi = self.span(members)
        if how == "composed" and self._breaks[hi] == self._breaks[lo]:  # one straight chain
            graph, values, composed = self.composed_problem(members, lo, hi)
            result, error = self.solve(graph, values, iterations)
            if result is not None and not any(self.bent(f, result) for f in composed):
                return result, error, "composed"
        graph = self.chain(lo, hi, self.dead_reckoning[lo])
        self.add_links(graph, members)
        result, error = self.solve(graph, self.subset(self.dr_values, [(lo, hi)]), iterations)
        return result, error, "full"

    def composed_problem(self, members: Sequence[int], lo: int, hi: int):
        """The intra problem over the poses the links touch and the segment poses (see
        intra_solve): graph, start
        values, and the composed odometry edges in it."""
        ends = {k for i in members for k in self.ends[i]}
        touched = sorted(ends.union(range(lo, hi, COMPOSED_SEGMENT), (hi,)))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(self.anchor(lo, self.dead_reckoning[lo]))
        values = gtsam.Values()
        values.insert(self.keys[lo], self.dead_reckoning[lo])
        composed = []
        for a, b in zip(touched, touched[1:]):
            if b == a + 1:
                graph.add(self.odometry[b])
            else:
                composed.append(self.composed(a, b))
                graph.add(composed[-1])
            values.insert(self.keys[b], self.dead_reckoning[b])
        self.add_links(graph, members)
        return graph, values, composed

    def add_links(self, graph: gtsam.NonlinearFactorGraph, members: Sequence[int]) -> None:
        """The loop closures' factors into a test's graph."""
        for i in members:
            graph.add(self.lc_factor[i])

    def bent(self, factor: gtsam.NonlinearFactor, result: gtsam.Values) -> bool:
        """Whether a composed edge bent too far in ``result`` for its linearisation (intra_solve):
        beyond the chi2 bound of one edge (the correction is not within the chain's own noise) or
        by more than COMPOSED_MAX_TURN radians."""
        if 2.0 * factor.error(result) > self._edge_bound:
            return True
        a, b = factor.keys()
        if self.dim == 2:
            change = factor.measured().between(result.atPose2(a).between(result.atPose2(b)))
            return abs(change.theta()) > COMPOSED_MAX_TURN
        change = factor.measured().between(result.atPose3(a).between(result.atPose3(b)))
        return float(np.linalg.norm(gtsam.Rot3.Logmap(change.rotation()))) > COMPOSED_MAX_TURN

    def composed(self, a: int, b: int) -> gtsam.NonlinearFactor:
        """The odometry from ordinal a to b (a straight chain) as one edge: dead reckoning's relative
        pose, and the covariance of composing the chain, to first order. With the noise on the right
        (GTSAM's between factors), Sigma_ab = sum_k Ad(T_kb^-1) Sigma_k Ad(T_kb^-1)^T over the edges
        k = a+1..b, and Ad(T_kb^-1) = Ad(DR_b)^-1 Ad(DR_k): a difference of the prefix sums kept in
        ``_spread``, turned into b's frame, so O(1) per edge whatever the chain's length."""
        to_b = self.dead_reckoning[b].inverse().AdjointMap()
        covariance = to_b @ (self._spread[b] - self._spread[a]) @ to_b.T
        covariance = 0.5 * (covariance + covariance.T)
        measurement = self.dead_reckoning[a].between(self.dead_reckoning[b])
        noise = gtsam.noiseModel.Gaussian.Covariance(covariance)
        if self.dim == 2:
            return gtsam.BetweenFactorPose2(self.keys[a], self.keys[b], measurement, noise)
        return gtsam.BetweenFactorPose3(self.keys[a], self.keys[b], measurement, noise)

    def span(self, members: Sequence[int]) -> Tuple[int, int]:
        return min(self.ends[i][0] for i in members), max(self.ends[i][1] for i in members)

    def chain(self, lo: int, hi: int, anchor: Pose, cache: bool = False) -> gtsam.NonlinearFactorGraph:
        """The odometry between ordinals lo and hi, the pose at lo held at ``anchor`` (the gauge;
        chi2 does not depend on it). ``cache``: keep the odometry part for the next call from the
        same lo (a joint piece is solved again and again, and grows; factors are shared, not copied)."""
        built, odometry = self._chains.get(lo, (lo, None)) if cache else (lo, None)
        if odometry is None or built != hi:
            previous = odometry if odometry is not None and built < hi else None
            odometry = gtsam.NonlinearFactorGraph()
            if previous is not None:  # the same span grown (new poses): extend a copy
                odometry.push_back(previous)
            else:
                built = lo
            for k in range(built + 1, hi + 1):
                odometry.add(self.odometry[k])
            if cache:
                self._chains.pop(lo, None)
                if len(self._chains) >= 8:
                    self._chains.pop(next(iter(self._chains)))
                self._chains[lo] = (hi, odometry)
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(odometry)
        graph.add(self.anchor(lo, anchor))
        return graph

    def anchor(self, ordinal: int, pose: Pose) -> gtsam.NonlinearFactor:
        """A tight prior holding a test's first pose (the gauge; chi2 does not depend on it)."""
        key = self.keys[ordinal]
        noise = gtsam.noiseModel.Isotropic.Sigma(self.dof, 1e-6)
        return prior_factor(key, pose, noise)

    def subset(self, source: gtsam.Values, ranges: Sequence[Tuple[int, int]]) -> gtsam.Values:
        """The poses of ordinals lo..hi (each range) that ``source`` holds: a copy with the other keys
        erased when that is most of it (one C++ copy instead of a Python insert per pose)."""
        wanted = sum(hi - lo + 1 for lo, hi in ranges)
        if 8 * wanted >= source.size():
            values = gtsam.Values(source)
            outside, start = [], 0  # the keyframes between and around the ranges
            for lo, hi in sorted(ranges):
                outside.extend(self.keys[start:lo])
                start = hi + 1
            outside.extend(self.keys[start:])
            for key in outside:
                if values.exists(key):
                    values.erase(key)
            if values.size() != wanted:  # the source lacks some or has other keys: by set
                keep = {key for lo, hi in ranges for key in self.keys[lo:hi + 1]}
                for key in values.keys():
                    if key not in keep:
                        values.erase(key)
            return values
        values = gtsam.Values()
        read = source.atPose2 if self.dim == 2 else source.atPose3
        for lo, hi in ranges:
            for key in self.keys[lo:hi + 1]:
                if source.exists(key):
                    values.insert(key, read(key))
        return values

    def initial(self, ranges: Sequence[Tuple[int, int]], estimate: gtsam.Values) -> Tuple[gtsam.Values, List[Pose]]:
        """Start values of the pieces (ordinal ranges lo..hi) from the live estimate (poses it does
        not have yet follow odometry from the previous one); and each piece's start pose at lo."""
        values = self.subset(estimate, ranges)
        read = values.atPose2 if self.dim == 2 else values.atPose3
        if values.size() < sum(hi - lo + 1 for lo, hi in ranges):
            for lo, hi in ranges:
                for k in range(lo, hi + 1):
                    key = self.keys[k]
                    if values.exists(key):
                        continue
                    if k > lo:
                        pose = read(self.keys[k - 1]).compose(self.dead_reckoning[k - 1].between(self.dead_reckoning[k]))
                    else:
                        pose = self.dead_reckoning[k]
                    values.insert(key, pose)
        return values, [read(self.keys[lo]) for lo, _ in ranges]

    def solve(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               iterations: int) -> Tuple[Optional[gtsam.Values], float]:
        """Gauss-Newton from ``values`` (not modified); the result and the graph's error there."""
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(iterations)
        params.setRelativeErrorTol(1e-4)
        try:
            optimizer = gtsam.GaussNewtonOptimizer(graph, values, params)
            result = optimizer.optimize()
            return result, optimizer.error()
        except RuntimeError as err:  # indeterminant system and the like: the test fails
            log.warning("rrr: solve failed: %s", err)
            return None, math.inf
