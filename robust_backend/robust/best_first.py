"""Best-first growth over loop closures, in batch: a search for where consensus's tests cannot decide.

Where every pairwise cycle passes and the map is loose (a small world crowded with outliers:
SE-Sync's grid3D_small + 1000 random, 8 per pose), the tests the mode runs on one candidate at a
time take outliers, and each one taken bends the map toward the next. Yet the right map rejects
them all (docs/consensus.md, "decidable at the optimum"). This search grows a set from the
odometry: each step the loop closure with the smallest chi2 at the current estimate (its stated
covariance alone: how far it is now, not how loose the map is) goes in, the graph is solved
again, and one whose own chi2 after that solve is still above the bound comes out again. How many
candidates a map holds within the bound (:meth:`Search.inliers`) and what it leaves unexplained
(:meth:`Search.cost`, truncated least squares) tell the mode whether the grown set is better than
its own.
"""
from __future__ import annotations

from typing import Mapping, Sequence, Set, Tuple

import gtsam
import numpy as np

from ..core.edges import Edge, tangent_dim
from ..datasets.readers import chain_odometry
from .base import between_factor, gaussian_noise, pose_key, prior_factor

#: The first keyframe's prior sigma (the Backend's anchor).
ANCHOR_SIGMA = 1e-4


def _factor(edge: Edge) -> gtsam.NonlinearFactor:
    return between_factor(edge, gaussian_noise(edge.information), pose_key(edge.source), pose_key(edge.target))


def _chi2(factors: Sequence[gtsam.NonlinearFactor], estimate: gtsam.Values) -> np.ndarray:
    return np.array([2.0 * f.error(estimate) for f in factors])


def solve(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values) -> gtsam.Values:
    """GTSAM's Levenberg-Marquardt from ``start`` (every batch solve of the search)."""
    return gtsam.LevenbergMarquardtOptimizer(graph, start, gtsam.LevenbergMarquardtParams()).optimize()


def odometry_problem(odometry: Sequence[Edge], dim: int) -> Tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The odometry's factors with the first keyframe anchored at the origin, and the dead
    reckoning along them (the guess a batch solver starts from; ``chain_odometry``)."""
    guess = chain_odometry(odometry)
    first = min(guess)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(prior_factor(pose_key(first), guess[first], gtsam.noiseModel.Isotropic.Sigma(tangent_dim(dim), ANCHOR_SIGMA)))
    for e in odometry:
        if e.source in guess and e.target in guess:  # the chain up to a gap no step bridges
            graph.add(_factor(e))
    values = gtsam.Values()
    for k, pose in guess.items():
        values.insert(pose_key(k), pose)
    return graph, values


class Search:
    """The odometry's graph and every candidate's factor, for one search (:meth:`run`)."""

    def __init__(self, odometry: Sequence[Edge], candidates: Mapping[int, Edge], dim: int, bound: float, cap: float):
        self.odometry, guess = odometry_problem(odometry, dim)
        self.indices = [i for i, e in candidates.items()
                        if guess.exists(pose_key(e.source)) and guess.exists(pose_key(e.target))]
        self.factors = [_factor(candidates[i]) for i in self.indices]
        self.bound, self.cap = bound, cap
        self.guess = solve(self.odometry, guess)

    def run(self) -> Tuple[Set[int], gtsam.Values]:
        """Grow from the odometry, prune, grow again: the set (candidate indices) and its estimate.
        One prune is enough where the growth let a few outliers in early (grid3D_small + 1000
        seed 3: 142 true and 3 false, 31 true skipped; pruned 137 and 0; grown again 173 and 0)."""
        taken, estimate = self._grow(np.zeros(len(self.factors), bool), self.guess)
        taken, estimate = self.prune(taken, estimate)
        taken, estimate = self._grow(taken, estimate)
        return {self.indices[k] for k in np.flatnonzero(taken)}, estimate

    def settle(self, indices: Set[int], start: gtsam.Values) -> gtsam.Values:
        """The odometry and these candidates solved from ``start`` (a set compared at its own
        optimum, as the grown one is)."""
        chosen = set(indices)
        return solve(self._graph(np.array([i in chosen for i in self.indices])), start)

    def chi2(self, estimate: gtsam.Values) -> np.ndarray:
        """Each candidate's chi2 at ``estimate``, its stated covariance alone (``indices`` order)."""
        return _chi2(self.factors, estimate)

    def inliers(self, estimate: gtsam.Values) -> int:
        """How many candidates are within the bound at ``estimate``."""
        return int((self.chi2(estimate) <= self.bound).sum())

    def cost(self, estimate: gtsam.Values) -> float:
        """The odometry's chi2 plus each candidate's chi2 truncated at the bound (stated
        covariances): what a set of loop closures leaves unexplained, each outlier at the bound."""
        return float(2.0 * self.odometry.error(estimate) + np.minimum(self.chi2(estimate), self.bound).sum())

    def _graph(self, taken: np.ndarray) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph(self.odometry)
        for k in np.flatnonzero(taken):
            graph.add(self.factors[k])
        return graph

    def _grow(self, taken: np.ndarray, estimate: gtsam.Values) -> Tuple[np.ndarray, gtsam.Values]:
        """Best-first: the candidate nearest the estimate goes in and the graph is solved again; one
        whose own chi2 after that solve is above the bound comes out (tried once per growth); the
        growth stops when the nearest one left is above ``cap`` (an outlier between random poses is
        metres off there: each try costs a solve)."""
        taken = taken.copy()
        graph, untried = self._graph(taken), ~taken
        while untried.any():
            chi2 = np.where(untried, self.chi2(estimate), np.inf)
            best = int(np.argmin(chi2))
            if chi2[best] > self.cap:
                break
            untried[best] = False
            trial = gtsam.NonlinearFactorGraph(graph)
            trial.add(self.factors[best])
            solved = solve(trial, estimate)
            if 2.0 * self.factors[best].error(solved) <= self.bound:
                graph, estimate, taken[best] = trial, solved, True
        return taken, estimate

    def prune(self, taken: np.ndarray, estimate: gtsam.Values) -> Tuple[np.ndarray, gtsam.Values]:
        """Each taken one, the farthest from the estimate first, leaves where the cost falls
        without it (an outlier the early map let in bends the map away from true ones)."""
        cost = self.cost(estimate)
        chi2 = self.chi2(estimate)
        for k in sorted(np.flatnonzero(taken), key=lambda k: -chi2[k]):
            without = taken.copy()
            without[k] = False
            solved = solve(self._graph(without), estimate)
            if (c := self.cost(solved)) < cost:
                taken, estimate, cost = without, solved, c
        return taken, estimate
