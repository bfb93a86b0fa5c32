"""RRR's released batch algorithm on the real sets: decisions and errors to compare `rrr` with (JSON).

The RRR authors' code (github.com/ylatif/rrr, include/RRR.hpp and g2o_Interface.hpp, 2014) runs
once over the whole graph; this is that algorithm, written here for GTSAM:

* clusters: the loop closures in (newer, older) order; one joins the first cluster whose newer
  and older ends both lie within ``window`` keyframes of that cluster's low or high end, else
  opens a new one (RRR's ``Clusterizer``: every cluster is searched, not only open ones);
* every solve: all odometry + the active loop closures, from the odometry guess, ``iterations``
  Gauss-Newton steps (g2o_Interface::optimize restores the initial estimate each time); chi2 =
  r^T Omega r; bounds are the 95 % chi2 quantile of ``dof`` = 3 x edges (``utils::chi2``);
* intra test per cluster: whole-graph chi2 under the bound of (odometry + cluster) edges, then
  its links over the one-edge bound dropped; a cluster left with none is out;
* then rounds until no hypothesis is left: solve all clusters not yet good nor rejected, take
  those with a link under the one-edge bound as hypotheses, joint-test them with the good set
  (whole-graph chi2 and the links' summed chi2 each under its bound), drop the hypothesis with
  the largest chi2 over its bound and test again; the reject set empties when the good set grows.

It is the reference the mode is compared with in docs/rrr.md ("The real sets: Bicocca and Bovisa"): which
decisions are RRR's own, and where the incremental form differs. Prints JSON:

    {"trials": {"bovisa06": {"accepted": .., "loop_closures": .., "clusters": .., "solves": ..,
                "rmse_m": .., "ate_mean_m": .., "time_s": ..}, ...},
     "summary": {"bicocca_mean_ate_mean_m": .., "bicocca_median_ate_mean_m": .., ...}}

    python benchmarks/rrr_reference.py [--sets bovisa bicocca] [--bicocca 0.000 0.500 ...]
    python benchmarks/rrr_reference.py --datasets manhattan --outliers 100 --policy random --seeds 1 2 3

The cluster window is the mode's (sweep.PAPER_PARAMS: odometry rate 0 on Manhattan, Ring, RingCity,
so every loop closure its own cluster; 10 s * 5 / 1 = 50 keyframes elsewhere); injected outliers
are the paper's (``--perfect`` identities, groups of 10 for the group policies). Synthetic sets are
scored as `evaluate` scores them (RMSE in their own frame, with precision / recall); like RRR's
code, the pairs are a set, so a pair measured twice (Manhattan: 145) is one loop closure.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Set, Tuple

import gtsam

from robust_backend.datasets.base import Dataset
from robust_backend.datasets.catalogue import BICOCCA_VARIANTS
from robust_backend.datasets.readers import chain_odometry
from robust_backend.core.edges import Edge, tangent_dim
from robust_backend.evaluation.metrics import ate_statistics, precision_recall, position_rmse
from robust_backend.evaluation.sources import load_dataset, with_outliers
from robust_backend.evaluation.sweep import PAPER_PARAMS
from robust_backend.robust import rrr
from robust_backend.robust.chi2 import chi2_quantile
from robust_backend.robust.base import between_factor, gaussian_noise, pose_key, prior_factor

Pair = Tuple[int, int]


@dataclass
class Cluster:
    """RRR's cluster: the range of its links' newer and older ends, and the links still in it."""

    newer_low: int
    newer_high: int
    older_low: int
    older_high: int
    links: Set[Pair] = field(default_factory=set)

    def takes(self, newer: int, older: int, window: int) -> bool:
        return ((abs(newer - self.newer_high) < window or abs(newer - self.newer_low) < window)
                and (abs(older - self.older_high) < window or abs(older - self.older_low) < window))

    def add(self, pair: Pair) -> None:
        newer, older = max(pair), min(pair)
        self.newer_low, self.newer_high = min(self.newer_low, newer), max(self.newer_high, newer)
        self.older_low, self.older_high = min(self.older_low, older), max(self.older_high, older)
        self.links.add(pair)


def clusterize(pairs: Sequence[Pair], window: int) -> List[Cluster]:
    """Each pair, in sorted order, into the first cluster that takes it (window 0: all singletons)."""
    clusters: List[Cluster] = []
    for pair in sorted(pairs):
        newer, older = max(pair), min(pair)
        home = next((c for c in clusters if c.takes(newer, older, window)), None)
        if home is None:
            home = Cluster(newer, newer, older, older)
            clusters.append(home)
        home.add(pair)
    return clusters


class ReferenceRRR:
    """The batch algorithm over one dataset (module doc)."""

    def __init__(self, dataset: Dataset, window: int = 50, iterations: int = 4) -> None:
        self.dof = tangent_dim(dataset.dim)
        self.iterations = iterations
        odometry = dataset.odometry
        self.loop_closures: Dict[Pair, Edge] = {(e.source, e.target): e for e in dataset.loop_closures}
        start = dataset.initial or chain_odometry(odometry)
        self.initial = gtsam.Values()
        for keyframe, pose in start.items():
            self.initial.insert(pose_key(keyframe), pose)
        first = min(start)
        self.base = gtsam.NonlinearFactorGraph()
        self.base.add(prior_factor(pose_key(first), start[first], gtsam.noiseModel.Isotropic.Sigma(self.dof, 1e-9)))
        for e in odometry:
            self.base.add(self._factor(e))
        self.odometry_edges = len(odometry)
        self.factors = {pair: self._factor(e) for pair, e in self.loop_closures.items()}
        self.clusters = clusterize(list(self.loop_closures), window)
        self.cluster_of = {pair: i for i, c in enumerate(self.clusters) for pair in c.links}
        self.link_bound = self.bound(1)
        self.solves = 0

    @staticmethod
    def _factor(e: Edge) -> gtsam.NonlinearFactor:
        return between_factor(e, gaussian_noise(e.information), pose_key(e.source), pose_key(e.target))

    def bound(self, edges: int) -> float:
        return chi2_quantile(0.95, self.dof * edges)

    def _graph(self, active: Set[Pair]) -> gtsam.NonlinearFactorGraph:
        """All odometry (and the anchor) + the ``active`` loop closures."""
        graph = gtsam.NonlinearFactorGraph(self.base)
        for pair in sorted(active):
            graph.add(self.factors[pair])
        return graph

    def solve(self, active: Set[Pair]) -> Tuple[Dict[Pair, float], float]:
        """Odometry + ``active`` from the odometry guess, ``iterations`` Gauss-Newton steps: each
        link's chi2 and the whole graph's."""
        self.solves += 1
        graph = self._graph(active)
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(self.iterations)
        params.setRelativeErrorTol(0.0)
        params.setAbsoluteErrorTol(0.0)
        result = gtsam.GaussNewtonOptimizer(graph, self.initial, params).optimize()
        return {pair: 2.0 * self.factors[pair].error(result) for pair in active}, 2.0 * graph.error(result)

    def links(self, ids: Set[int]) -> Set[Pair]:
        return set().union(*(self.clusters[i].links for i in ids))

    def intra_consistent(self) -> Set[int]:
        kept = set()
        for i, cluster in enumerate(self.clusters):
            chi2, total = self.solve(cluster.links)
            if total >= self.bound(self.odometry_edges + len(cluster.links)):
                continue
            cluster.links -= {pair for pair, value in chi2.items() if value > self.link_bound}
            if cluster.links:
                kept.add(i)
        return kept

    def inter(self, hypotheses: Set[int], good: Set[int], rejected: Set[int]) -> None:
        """Joint-test ``hypotheses`` with ``good``; drop the worst until it passes (RRR's recursion)."""
        while hypotheses:
            active = self.links(good | hypotheses)
            chi2, total = self.solve(active)
            if total < self.bound(self.odometry_edges + len(active)) and sum(chi2.values()) < self.bound(len(active)):
                good |= hypotheses
                return
            per_cluster: Dict[int, float] = {}
            for pair, value in chi2.items():
                per_cluster[self.cluster_of[pair]] = per_cluster.get(self.cluster_of[pair], 0.0) + value
            worst, largest = -1, 0.0
            for h in sorted(hypotheses):  # the last of equal ones, as RRR's ">="
                index = per_cluster.get(h, 0.0) / self.bound(len(self.clusters[h].links))
                if index >= largest:
                    worst, largest = h, index
            hypotheses.discard(worst)
            rejected.add(worst)

    def run(self) -> Set[Pair]:
        """The accepted loop closures."""
        consistent = self.intra_consistent()
        good: Set[int] = set()
        rejected: Set[int] = set()
        while True:
            open_ = {i for i in consistent if i not in good and i not in rejected}
            chi2, _ = self.solve(self.links(open_))
            hypotheses = {self.cluster_of[pair] for pair, value in chi2.items() if value < self.link_bound}
            if not hypotheses:
                return self.links(good)
            size, newly_rejected = len(good), set()
            self.inter(hypotheses, good, newly_rejected)
            if len(good) > size:
                rejected.clear()
            rejected |= newly_rejected

    def final_estimate(self, accepted: Set[Pair]) -> gtsam.Values:
        """Odometry + the accepted loop closures solved to convergence from the odometry guess."""
        return gtsam.LevenbergMarquardtOptimizer(self._graph(accepted), self.initial).optimize()


def window_of(name: str) -> int:
    """The cluster window the `rrr` mode uses on ``name`` with the paper's parameters."""
    config = {**rrr.DEFAULTS, **PAPER_PARAMS.get((name, "rrr"), {})}
    return rrr.cluster_window(config["rrr.odometry_rate"], config["rrr.place_recognition_rate"])


def trial(name: str, outliers: int = 0, policy: str = "random", seed: int = 1) -> Dict:
    dataset = with_outliers(load_dataset(name), outliers, policy, 10 if "group" in policy else 0, True, seed)
    start = time.perf_counter()
    reference = ReferenceRRR(dataset, window=window_of(name))
    accepted = reference.run()
    result = reference.final_estimate(accepted)
    elapsed = time.perf_counter() - start
    read = result.atPose2 if dataset.dim == 2 else result.atPose3
    estimate = {k: read(pose_key(k)) for k in dataset.ground_truth or {} if result.exists(pose_key(k))}
    out = {"accepted": len(accepted), "loop_closures": len(reference.loop_closures),
           "clusters": len(reference.clusters), "solves": reference.solves, "time_s": elapsed}
    if dataset.ground_truth_in_graph_frame:
        false = {(dataset.edges[i].source, dataset.edges[i].target) for i in dataset.false_loop_closures}
        scores = precision_recall(set(reference.loop_closures) - accepted, false)
        out.update(rmse_m=position_rmse(estimate, dataset.ground_truth), precision=scores.precision,
                   recall=scores.recall, false_accepted=len(accepted & false))
    else:
        ate = ate_statistics(estimate, dataset.ground_truth)
        out.update(rmse_m=ate["rmse_m"], ate_mean_m=ate["mean_m"])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=["bovisa", "bicocca"], choices=["bovisa", "bicocca"])
    p.add_argument("--bicocca", nargs="+", default=list(BICOCCA_VARIANTS), help="Bicocca variants")
    p.add_argument("--datasets", nargs="+", help="any catalogue names instead of --sets (e.g. manhattan)")
    p.add_argument("--outliers", type=int, default=0, help="with --datasets: injected outliers")
    p.add_argument("--policy", default="random", help="with --datasets: random | local | group | localgroup")
    p.add_argument("--seeds", type=int, nargs="+", default=[1], help="with --datasets --outliers")
    args = p.parse_args(argv)
    if args.datasets:
        seeds = args.seeds if args.outliers else [0]
        runs = [(name, seed) for name in args.datasets for seed in seeds]
    else:
        runs = [(name, 0) for name in (["bovisa04", "bovisa06"] if "bovisa" in args.sets else []) +
                ([f"bicocca/{v}" for v in args.bicocca] if "bicocca" in args.sets else [])]
    trials = {}
    for n, (name, seed) in enumerate(runs, 1):
        label = f"{name}/{args.policy}/{args.outliers}/{seed}" if args.outliers else name
        trials[label] = trial(name, args.outliers, args.policy, seed)
        error = trials[label].get("ate_mean_m", trials[label]["rmse_m"])
        print(f"[{n}/{len(runs)}] {label}: {trials[label]['accepted']} accepted, {error:.3f} m", file=sys.stderr, flush=True)
    summary = {f"{k}_ate_mean_m": trials[k]["ate_mean_m"] for k in ("bovisa04", "bovisa06") if k in trials}
    if args.datasets:
        summary.update(mean_rmse_m=statistics.mean(t["rmse_m"] for t in trials.values()))
    bicocca = [t["ate_mean_m"] for k, t in trials.items() if k.startswith("bicocca/")]
    if bicocca:
        summary.update(bicocca_mean_ate_mean_m=statistics.mean(bicocca), bicocca_median_ate_mean_m=statistics.median(bicocca),
                       bicocca_max_ate_mean_m=max(bicocca))
    print(json.dumps({"trials": trials, "summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
