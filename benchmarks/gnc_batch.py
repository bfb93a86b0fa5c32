"""GTSAM's Graduated Non-Convexity in batch on a set with injected outliers: RMSE, loop closures kept (JSON).

Yang et al., RA-L 2020: a lead for a mode, not one of ours.

The whole graph (odometry as known inliers, every loop closure) solved once by
``gtsam.GncLMOptimizer`` from the odometry guess, with Geman-McClure (``gm``) or truncated least
squares (``tls``). A loop closure counts as kept when its final GNC weight is over 0.5. Scored as
`evaluate` scores the synthetic sets (position RMSE in the graph's frame, first pose at the
origin); the outliers are `evaluate`'s (``sources.with_outliers``, same seed, same draw).
GTSAM's default relative cost tolerance (1e-5) can stop GNC at its first step: at the first, huge
mu every Geman-McClure weight is near 1, so the cost barely moves (RingCity + 1000 random: cost
318099 -> 318096, every outlier kept, 102 m). ``--cost-tol`` (default 1e-12) leaves the stop to
mu's schedule (42 steps there). Prints one JSON object:

    {"trials": [{"dataset", "policy", "outliers", "seed", "loss", "rmse_m", "true_kept",
                 "true_total", "false_kept", "true_weight_min", "false_weight_max", "anchor_sigma",
                 "cost_tol", "time_s"}]}

    python benchmarks/gnc_batch.py [--datasets ring ringcity] [--policy random] [--outliers 1000]
                                   [--seeds 1] [--loss gm] [--anchor-sigma 1e-4] [--cost-tol 1e-12]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Dict, List, Tuple

import gtsam

from robust_backend.datasets.base import Dataset
from robust_backend.datasets.catalogue import load
from robust_backend.datasets.readers import chain_odometry
from robust_backend.core.edges import EdgeKind
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.evaluation.sources import with_outliers
from robust_backend.robust.base import between_factor, gaussian_noise, pose_key, prior_factor

LOSSES = {"gm": gtsam.GncLossType.GM, "tls": gtsam.GncLossType.TLS}


def graph_of(dataset: Dataset, anchor_sigma: float) -> Tuple[gtsam.NonlinearFactorGraph, gtsam.Values, List[int], List[Tuple[int, bool]]]:
    """The batch problem: the graph, the odometry guess, the known inliers' slots (anchor and
    odometry) and each loop closure's (slot, is_false)."""
    false = set(dataset.false_loop_closures)
    guess = chain_odometry(dataset.odometry)  # from odometry at the origin, as the back-end (not the file's vertices)
    first = min(guess)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(prior_factor(pose_key(first), guess[first], gtsam.noiseModel.Isotropic.Sigma(
        3 if dataset.dim == 2 else 6, anchor_sigma)))
    known, loops = [0], []
    for n, e in enumerate(dataset.edges):
        graph.add(between_factor(e, gaussian_noise(e.information), pose_key(e.source), pose_key(e.target)))
        if e.kind is EdgeKind.ODOMETRY:
            known.append(graph.size() - 1)
        else:
            loops.append((graph.size() - 1, n in false))
    values = gtsam.Values()
    for k, pose in guess.items():
        values.insert(pose_key(k), pose)
    return graph, values, known, loops


def trial(name: str, policy: str, outliers: int, seed: int, loss: str, anchor_sigma: float = 1e-4,
          cost_tol: float = 1e-12) -> Dict:
    dataset = with_outliers(load(name), outliers, policy, group_size=10, perfect=False, seed=seed)
    graph, values, known, loops = graph_of(dataset, anchor_sigma)
    params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
    params.setLossType(LOSSES[loss])
    params.setKnownInliers(known)
    params.setRelativeCostTol(cost_tol)
    start = time.perf_counter()
    optimizer = gtsam.GncLMOptimizer(graph, values, params)
    result = optimizer.optimize()
    seconds = time.perf_counter() - start
    weights = optimizer.getWeights()
    true_w = [weights[slot] for slot, is_false in loops if not is_false]
    false_w = [weights[slot] for slot, is_false in loops if is_false]
    pose = result.atPose2 if dataset.dim == 2 else result.atPose3
    estimate = {k: pose(pose_key(k)) for k in dataset.ground_truth if result.exists(pose_key(k))}
    return {"dataset": name, "policy": policy, "outliers": outliers, "seed": seed, "loss": loss,
            "rmse_m": round(float(position_rmse(estimate, dataset.ground_truth)), 3),
            "true_kept": int(sum(w > 0.5 for w in true_w)), "true_total": len(true_w),
            "false_kept": int(sum(w > 0.5 for w in false_w)),
            "true_weight_min": round(float(min(true_w)), 4) if true_w else None,
            "false_weight_max": round(float(max(false_w)), 4) if false_w else None,
            "anchor_sigma": anchor_sigma, "cost_tol": cost_tol, "time_s": round(seconds, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", nargs="+", default=["ring", "ringcity"])
    p.add_argument("--policy", default="random")
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--loss", choices=sorted(LOSSES), default="gm")
    p.add_argument("--anchor-sigma", type=float, default=1e-4, help="the first pose's prior sigma (the back-end's)")
    p.add_argument("--cost-tol", type=float, default=1e-12, help="GNC's relative cost tolerance (GTSAM's: 1e-5)")
    args = p.parse_args(argv)
    trials = []
    for name in args.datasets:
        for seed in args.seeds:
            t = trial(name, args.policy, args.outliers, seed, args.loss, args.anchor_sigma, args.cost_tol)
            trials.append(t)
            print(f"[{len(trials)}] {name}/{args.policy}/seed {seed}: {t['rmse_m']} m, true kept {t['true_kept']}"
                  f"/{t['true_total']}, false kept {t['false_kept']}, {t['time_s']} s", file=sys.stderr, flush=True)
    print(json.dumps({"trials": trials}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
