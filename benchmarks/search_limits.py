"""Is a set + outliers undecidable, or only hard to search? Batch looks at the whole file (JSON).

Issue 22 item 4's MIT + 1000 and grid3D_small + 1000 random (the sets without ground truth where
consensus stays far from the optimum). Each look solves the odometry (known inliers) and loop
closures in batch (GTSAM Levenberg-Marquardt, from the odometry guess), the outliers as
`consensus_no_truth.py` draws them (Vertigo's noisy ones, `--perfect` for exact identities):

* ``optimum``: every loop closure's chi2 (its stated covariance alone) at the outlier-free
  optimum (the lower of LM from the odometry and LM from `gauss`'s incremental estimate), against
  the 0.99 bound. If no outlier passes there, the true set is identifiable: one
  right map rejects every outlier, and what is missing is a way to reach it.
* ``gnc``: GTSAM's GNC over everything (``gtsam.GncLMOptimizer``, TLS or Geman-McClure, odometry as
  known inliers): loop closures kept (weight over 0.5) and the objective ratio.
* ``greedy``: best-first growth: add the one loop closure whose chi2 at the current estimate (its
  stated covariance alone) is smallest, solve again, repeat; where the first outlier comes in, and
  the objective ratio once every true one is in. ``--post-check``: one whose own chi2 after that
  solve is above the bound is taken out again and skipped.
* ``search``: the mode's own end step (consensus design step 17): that growth, a prune by the
  truncated least-squares cost, the growth again.
* ``consistent``: at the outlier-free optimum, each outlier's joining rise (the objective of the
  odometry and the true loop closures when it joins them, solved: the exact innovation test)
  against the bound. An outlier within passes every test a true one passes against the right map
  itself; the true set with those added: truncated cost, inliers, objective ratio (MIT + 1000:
  7 within, x1.59, session 37).

The objective ratio is the outlier-free graph's error at the estimate over its optimum, as
`consensus_no_truth.py` scores.

    python benchmarks/search_limits.py optimum|gnc|greedy|search|consistent [--sets mit grid3d_small] [--outliers 1000]
                                       [--seed 1] [--loss tls] [--post-check] [--perfect]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any, Dict, List, Tuple

import gtsam
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gnc_batch import LOSSES, graph_of  # noqa: E402  (the outlier-free file as one batch problem)

from robust_backend.core.edges import EdgeKind  # noqa: E402
from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.datasets.catalogue import load  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.evaluation.sources import dataset_input, with_outliers  # noqa: E402
from robust_backend.robust import best_first  # noqa: E402
from robust_backend.robust.base import pose_key  # noqa: E402
from robust_backend.robust.chi2 import chi2_quantile  # noqa: E402
from robust_backend.robust.consensus import SEARCH_CAP  # noqa: E402

#: A loop closure passes where its chi2 is below this quantile of chi2(dof).
PASS = 0.99


class Problem:
    """One set with its outliers as the mode's search sees it (:class:`best_first.Search`: the
    odometry graph, each loop closure's factor, the odometry guess), whether each is false, and the
    outlier-free graph with its optimum."""

    def __init__(self, name: str, outliers: int, seed: int, perfect: bool):
        clean = load(name)
        self.clean_graph, guess, _, _ = graph_of(clean, 1e-4)
        self.optimum = min((best_first.solve(self.clean_graph, start) for start in (guess, self._gauss(clean))),
                           key=self.clean_graph.error)
        self.optimum_error = float(self.clean_graph.error(self.optimum))
        noisy = with_outliers(clean, outliers, "random", 10, perfect, seed)
        self.bound = chi2_quantile(PASS, 3 if clean.dim == 2 else 6)
        odometry = [e for e in noisy.edges if e.kind is EdgeKind.ODOMETRY]
        loops = {n: e for n, e in enumerate(noisy.edges) if e.kind is EdgeKind.LOOP_CLOSURE}
        self.search = best_first.Search(odometry, loops, clean.dim, self.bound, math.inf)
        self.odometry, self.loops, self.guess = self.search.odometry, self.search.factors, self.search.guess
        false = set(noisy.false_loop_closures)
        self.false = np.array([n in false for n in self.search.indices])

    @staticmethod
    def _gauss(clean) -> gtsam.Values:
        """`gauss`'s estimate of the outlier-free stream (incremental, with the Backend's final
        passes): on MIT, batch LM from the odometry stops in a minimum 19x above it."""
        run = run_stream(dataset_input(clean, 0, "random", 0, 10).stream, "gauss", BackendSettings(dim=clean.dim), {})
        values = gtsam.Values()
        for k, pose in run.poses.items():
            values.insert(pose_key(k), pose)
        return values

    def chi2(self, estimate: gtsam.Values) -> np.ndarray:
        """Each loop closure's chi2 at ``estimate`` with its stated covariance alone."""
        return self.search.chi2(estimate)

    def ratio(self, estimate: gtsam.Values) -> float:
        return float(self.clean_graph.error(estimate)) / self.optimum_error

    def counts(self, taken: np.ndarray) -> Dict[str, int]:
        return {"true_in": int((taken & ~self.false).sum()), "true": int((~self.false).sum()),
                "false_in": int((taken & self.false).sum())}


def at_optimum(p: Problem, **_: Any) -> Dict[str, Any]:
    chi2 = p.chi2(p.optimum)
    return {**p.counts(chi2 < p.bound), "bound": p.bound,
            "false_chi2_min": float(chi2[p.false].min()), "true_chi2_max": float(chi2[~p.false].max())}


def gnc(p: Problem, loss: str = "tls", **_: Any) -> Dict[str, Any]:
    graph = gtsam.NonlinearFactorGraph(p.odometry)
    for f in p.loops:
        graph.add(f)
    params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
    params.setLossType(LOSSES[loss])
    params.setKnownInliers(list(range(p.odometry.size())))
    params.setRelativeCostTol(1e-12)  # gnc_batch.py: GTSAM's 1e-5 can stop at the first step
    optimizer = gtsam.GncLMOptimizer(graph, p.guess, params)
    estimate = optimizer.optimize()
    weights = np.array([optimizer.getWeights()[p.odometry.size() + i] for i in range(len(p.loops))])
    return {**p.counts(weights > 0.5), "loss": loss, "objective_ratio": p.ratio(estimate)}


def greedy(p: Problem, post_check: bool = False, **_: Any) -> Dict[str, Any]:
    """Best-first growth; with ``post_check`` a loop closure whose own chi2 after the solve is above
    the bound is taken out again and skipped, and the growth runs through every candidate."""
    graph, estimate = gtsam.NonlinearFactorGraph(p.odometry), p.guess
    taken, skipped = np.zeros(len(p.loops), bool), np.zeros(len(p.loops), bool)
    order: List[Tuple[float, bool]] = []  # (chi2 when taken, is false)
    ratio_all_true = None
    while not (taken | skipped).all() and (post_check or (taken & p.false).sum() < 50):
        chi2 = p.chi2(estimate)
        chi2[taken | skipped] = np.inf
        best = int(np.argmin(chi2))
        trial = gtsam.NonlinearFactorGraph(graph)
        trial.add(p.loops[best])
        solved = best_first.solve(trial, estimate)
        if post_check and 2.0 * p.loops[best].error(solved) > p.bound:
            skipped[best] = True
            continue
        graph, estimate, taken[best] = trial, solved, True
        order.append((float(chi2[best]), bool(p.false[best])))
        if ratio_all_true is None and taken[~p.false].all():
            ratio_all_true = {**p.counts(taken), "objective_ratio": p.ratio(estimate)}
    first = next((k for k, (_, is_false) in enumerate(order) if is_false), None)
    return {"post_check": post_check, "first_false_step": first,
            "true_before_first_false": first if first is not None else len(order),
            "first_false_chi2": order[first][0] if first is not None else None,
            "true_chi2_max": max((c for c, is_false in order if not is_false), default=None),
            "when_every_true_is_in": ratio_all_true,
            "at_the_end": {**p.counts(taken), "true_skipped": int((skipped & ~p.false).sum()),
                           "objective_ratio": p.ratio(estimate)}}


def search(p: Problem, **_: Any) -> Dict[str, Any]:
    """The mode's own search (consensus design step 17, :class:`best_first.Search` at its cap):
    grown, pruned, grown again."""
    p.search.cap = SEARCH_CAP * p.bound
    chosen, estimate = p.search.run()
    taken = np.array([n in chosen for n in p.search.indices])
    return {**p.counts(taken), "objective_ratio": p.ratio(estimate), "inliers": p.search.inliers(estimate),
            "truncated_cost": p.search.cost(estimate)}


def _objective(p: Problem, taken: np.ndarray, start: gtsam.Values) -> Tuple[gtsam.Values, float]:
    """The odometry and the ``taken`` loop closures solved from ``start``: the estimate and its
    chi2 (the odometry's and the taken ones', Gaussian)."""
    estimate = p.search.settle({p.search.indices[k] for k in np.flatnonzero(taken)}, start)
    return estimate, float(2.0 * p.odometry.error(estimate) + p.chi2(estimate)[taken].sum())


def consistent(p: Problem, **_: Any) -> Dict[str, Any]:
    """Which outliers the right map cannot reject: at the outlier-free optimum, each outlier's
    joining rise (how much the objective of the odometry and every true loop closure rises when it
    joins them, solved: the innovation test, exact) against the bound. Those within pass every
    test on the stated covariances a true one passes; the true set with them added: truncated
    cost, inliers, and the outlier-free graph's objective ratio at that estimate."""
    true = ~p.false
    estimate, objective = _objective(p, true, p.optimum)
    rise = np.full(len(p.loops), math.inf)
    for k in np.flatnonzero(p.false):
        joined = true.copy()
        joined[k] = True
        rise[k] = _objective(p, joined, estimate)[1] - objective
    within = p.false & (rise <= p.bound)
    with_them = _objective(p, true | within, estimate)[0]
    return {"bound": p.bound, "false_within": int(within.sum()),
            "false_rises_within": sorted(round(float(r), 2) for r in rise[within]),
            "false_rise_median": float(np.median(rise[p.false])),
            "true_set": {"truncated_cost": p.search.cost(estimate), "inliers": p.search.inliers(estimate)},
            "with_them": {"truncated_cost": p.search.cost(with_them), "inliers": p.search.inliers(with_them),
                          "objective_ratio": p.ratio(with_them)}}


LOOKS = {"optimum": at_optimum, "gnc": gnc, "greedy": greedy, "search": search, "consistent": consistent}


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("look", choices=sorted(LOOKS))
    p.add_argument("--sets", nargs="+", default=["mit", "grid3d_small"])
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--loss", choices=sorted(LOSSES), default="tls")
    p.add_argument("--post-check", action="store_true", help="greedy: skip a loop closure whose chi2 after its solve is above the bound")
    p.add_argument("--perfect", action="store_true", help="outliers as exact identities (default: Vertigo's noisy ones)")
    args = p.parse_args(argv)
    results = []
    for name in args.sets:
        began = time.perf_counter()
        problem = Problem(name, args.outliers, args.seed, args.perfect)
        row = LOOKS[args.look](problem, loss=args.loss, post_check=args.post_check)
        results.append({"set": name, "outliers": args.outliers, "seed": args.seed, "perfect": args.perfect,
                        **row, "time_s": round(time.perf_counter() - began, 1)})
        print(f"{name}: {row}", file=sys.stderr)
    print(json.dumps({"look": args.look, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
