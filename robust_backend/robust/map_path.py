"""What the map says about the relative pose of two keyframes: the composed measurements along its
least uncertain path through the odometry and the accepted loop closures, with their covariance.

The exact answer would be the joint marginal of the two poses (a factorisation of the whole graph
per question). One path gives an upper bound on its covariance and a measurement independent of
the state of the solver (a test against it cannot be fooled by an estimate that has not
converged, or that a wrong loop closure still bends), and it names the loop closures the answer
rests on, so a conflict can be traced to them. Each accepted group of loop closures (one
revisit) is one edge of the junction graph (its first member); the path is found by Dijkstra over
the junctions, each piece weighted by its covariance trace, and composed exactly (noise on the
right, :func:`.pairwise.compose`).
"""
from __future__ import annotations

import bisect
import heapq
from typing import Dict, List, Optional, Set, Tuple

import numpy as np

from ..core.edges import Pose
from .pairwise import Link, backwards, compose, odometry
from .rrr_chain import OdometryChain

Step = Tuple[int, int, Optional[int]]  # (from ordinal, to ordinal, group id or None: odometry)


class MapPaths:
    """The junction graph of the accepted groups (one link each)."""

    def __init__(self, chain: OdometryChain) -> None:
        self.chain = chain
        self._step_trace: List[float] = [0.0]  # prefix sums of the odometry's per-edge covariance trace
        self._links: Dict[int, Link] = {}  # group id -> its link
        self._weights: Dict[int, float] = {}  # group id -> its link's covariance trace
        self._junctions: List[int] = []
        self._adjacent: Dict[int, List[Tuple[int, float, int]]] = {}
        self._stale = False  # links changed since the junctions were built (built on the next query)

    def add(self, group: int, link: Link) -> None:
        self._links[group] = link
        self._weights[group] = float(np.trace(link.covariance))
        self._stale = True

    def remove(self, group: int) -> None:
        self._links.pop(group, None)
        self._weights.pop(group, None)
        self._stale = True

    def _rebuild(self) -> None:
        """The junctions and adjacency of the current links (City10000: rebuilt on each of 1570
        adds, 9.2 s of its run, before it waited for a query; each link's weight is kept from its
        add: the traces were half of the rest)."""
        self._stale = False
        self._junctions = sorted({end for l in self._links.values() for end in (l.source, l.target)})
        self._adjacent = {}
        for group, l in self._links.items():
            w = self._weights[group]
            self._adjacent.setdefault(l.source, []).append((l.target, w, group))
            self._adjacent.setdefault(l.target, []).append((l.source, w, group))

    def relative(self, a: int, b: int, excluded: Set[int] = frozenset()) -> Tuple[Pose, np.ndarray, List[int]]:
        """The map's a -> b: composed measurement, covariance (in b's frame), groups on the path."""
        steps = self.path(a, b, excluded)
        pose, covariance = odometry(self.chain, a, a)
        groups = []
        for u, v, group in steps:
            if group is None:
                piece = odometry(self.chain, u, v)
            else:
                groups.append(group)
                link = self._links[group]
                if link.source == u:
                    piece = (link.measurement, link.covariance)
                else:  # travelled backwards: the inverse, its noise moved to its own end
                    piece = backwards(link.measurement, link.covariance)
            pose, covariance = compose((pose, covariance), piece)
        return pose, covariance, groups

    def path(self, a: int, b: int, excluded: Set[int] = frozenset()) -> List[Step]:
        """The least uncertain path from ordinal a to b (Dijkstra over the junctions and a, b)."""
        if self._stale:
            self._rebuild()
        best: Dict[int, float] = {a: 0.0}
        back: Dict[int, Step] = {}
        heap = [(0.0, a)]
        done = set()
        while heap:
            d, u = heapq.heappop(heap)
            if u in done:
                continue
            done.add(u)
            if u == b:
                break
            for v, w, group in self._neighbours(u, b, excluded):
                nd = d + w
                if nd < best.get(v, float("inf")):
                    best[v] = nd
                    back[v] = (u, v, group)
                    heapq.heappush(heap, (nd, v))
        steps: List[Step] = []
        node = b
        while node != a:
            step = back[node]
            steps.append(step)
            node = step[0]
        return steps[::-1]

    def _neighbours(self, u: int, b: int, excluded: Set[int]):
        """Odometry to the nearest junctions either side (and straight to b), accepted groups."""
        out = [(b, self._odometry_weight(u, b), None)] if u != b else []
        i = bisect.bisect_left(self._junctions, u)
        for j in (i - 1, i, i + 1):
            if 0 <= j < len(self._junctions) and self._junctions[j] != u:
                v = self._junctions[j]
                out.append((v, self._odometry_weight(u, v), None))
        out.extend(edge for edge in self._adjacent.get(u, ()) if edge[2] not in excluded)
        return out

    def _odometry_weight(self, a: int, b: int) -> float:
        spread = self.chain._spread  # prefix sums of Ad(DR) Sigma Ad(DR)^T (OdometryChain.composed)
        while len(self._step_trace) < len(spread):
            k = len(self._step_trace)
            to_k = self.chain.dead_reckoning[k].inverse().AdjointMap()
            step = to_k @ (spread[k] - spread[k - 1]) @ to_k.T
            self._step_trace.append(self._step_trace[-1] + float(np.trace(step)))
        return abs(self._step_trace[b] - self._step_trace[a])
