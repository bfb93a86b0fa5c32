"""consensus beside sc, dcs, gauss on the outlier-free stream and plain GTSAM batch LM + DCS over the whole file: RMSE, precision / recall, time, peak RSS, p99 update latency (JSON).

Every trial runs in a fresh process (spawned: its peak RSS is its own), one after the other; the
speed ratios are against `gauss` on the outlier-free stream of the same set, measured in the same
run (issue 22 asks consensus <= 2x it, and below the batch solve). This machine's timings swing by
a third from one run to the next (City10000 + 1000, consensus, the same code: 69.5 s in one run,
58.3 s ten minutes later): ``--repeat N`` runs every trial N times, interleaved, and keeps each
one's fastest run. The batch baseline is what a user who re-solves the whole file once would run:
odometry as Gaussian factors, every loop closure (outliers included) with GTSAM's DCS kernel (Phi
1), Levenberg-Marquardt from the odometry guess. Prints one JSON object {"sets": [{"set",
"outliers", "policy", "seed", "repeat", "rows": [...]}]}.

    python benchmarks/consensus.py [--sets manhattan city10000] [--outliers 1000] [--policy random]
                                   [--seed 1] [--modes consensus sc dcs] [--no-batch] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import sys
import time
from typing import Any, Dict, List

import numpy as np


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _dataset(name: str, outliers: int, policy: str, seed: int):
    from robust_backend.datasets.catalogue import load
    from robust_backend.evaluation.sources import with_outliers

    return with_outliers(load(name), outliers, policy, group_size=10, perfect=False, seed=seed)


def _mode_trial(name: str, mode: str, outliers: int, policy: str, seed: int) -> Dict[str, Any]:
    """One incremental run (the `evaluate` code path) in this process."""
    from robust_backend.core.graph import BackendSettings
    from robust_backend.datasets.stream import robot_stream
    from robust_backend.evaluation.run import run_stream

    dataset = _dataset(name, outliers, policy, seed)
    out = run_stream(robot_stream(dataset), mode, BackendSettings(dim=dataset.dim), {},
                     ground_truth=dataset.ground_truth)
    r = out.result
    seconds = np.asarray(out.update_seconds or [0.0])
    return {"mode": mode, "outliers": outliers, "rmse_m": round(r.rmse_m, 4), "precision": round(r.precision, 4),
            "recall": round(r.recall, 4), "false_accepted": r.false_accepted, "true_rejected": r.true_rejected,
            "time_s": round(r.time_s, 2), "p99_update_s": round(float(np.percentile(seconds, 99)), 4),
            "max_update_s": round(float(seconds.max()), 4), "peak_rss_mib": round(_rss_mib(), 1)}


def _batch_trial(name: str, outliers: int, policy: str, seed: int) -> Dict[str, Any]:
    """GTSAM batch Levenberg-Marquardt with a DCS kernel on every loop closure, once."""
    import gtsam

    from robust_backend.core.edges import EdgeKind
    from robust_backend.datasets.readers import chain_odometry
    from robust_backend.evaluation.metrics import position_rmse
    from robust_backend.robust.base import between_factor, gaussian_noise, pose_key, prior_factor

    dataset = _dataset(name, outliers, policy, seed)
    start = time.perf_counter()
    guess = chain_odometry(dataset.odometry)
    first = min(guess)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(prior_factor(pose_key(first), guess[first], gtsam.noiseModel.Isotropic.Sigma(
        3 if dataset.dim == 2 else 6, 1e-4)))
    dcs = gtsam.noiseModel.mEstimator.DCS.Create(1.0)
    loops = []
    for n, e in enumerate(dataset.edges):
        noise = gaussian_noise(e.information)
        if e.kind is EdgeKind.LOOP_CLOSURE:
            noise = gtsam.noiseModel.Robust.Create(dcs, noise)
            loops.append((graph.size(), n))
        graph.add(between_factor(e, noise, pose_key(e.source), pose_key(e.target)))
    values = gtsam.Values()
    for k, pose in guess.items():
        values.insert(pose_key(k), pose)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    seconds = time.perf_counter() - start
    pose = result.atPose2 if dataset.dim == 2 else result.atPose3
    estimate = {k: pose(pose_key(k)) for k in dataset.ground_truth if result.exists(pose_key(k))}
    return {"mode": "batch_lm_dcs", "outliers": outliers, "rmse_m": round(float(position_rmse(estimate, dataset.ground_truth)), 4),
            "time_s": round(seconds, 2), "peak_rss_mib": round(_rss_mib(), 1)}


def _in_child(fn, *args) -> Dict[str, Any]:
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(fn, args)


def _fastest(runs: List[Dict[str, Any]]) -> Dict[str, Any]:
    """One trial's repeats as one row: the fastest run's (timeit's rule: the least disturbed by
    whatever else the machine ran), with every run's time beside it. The runs are deterministic,
    so their outcomes must agree; one that does not is an error, not noise."""
    best = min(runs, key=lambda r: r["time_s"])
    outcome = [{k: v for k, v in r.items() if k in ("rmse_m", "precision", "recall", "false_accepted", "true_rejected")}
               for r in runs]
    if any(o != outcome[0] for o in outcome):
        raise RuntimeError(f"{best['mode']}: repeated runs disagree: {outcome}")
    return dict(best, times_s=[r["time_s"] for r in runs])


def run_set(name: str, outliers: int, policy: str, seed: int, modes: List[str], batch: bool,
            repeat: int = 1) -> Dict[str, Any]:
    """Each trial ``repeat`` times, the trials interleaved (gauss, the modes, batch; again), so that a
    spell of load on the machine falls on all of them rather than on one."""
    trials = [("gauss", lambda: _in_child(_mode_trial, name, "gauss", 0, policy, seed))]
    trials += [(mode, lambda mode=mode: _in_child(_mode_trial, name, mode, outliers, policy, seed)) for mode in modes]
    if batch:
        trials.append(("batch LM + DCS", lambda: _in_child(_batch_trial, name, outliers, policy, seed)))
    runs: Dict[str, List[Dict[str, Any]]] = {label: [] for label, _ in trials}
    for round_ in range(repeat):
        for label, trial in trials:
            runs[label].append(trial())
            row = runs[label][-1]
            print(f"{name}: {label} {row['rmse_m']} m {row['time_s']} s (run {round_ + 1} of {repeat})",
                  file=sys.stderr, flush=True)
    rows = [_fastest(runs[label]) for label, _ in trials]
    base = rows[0]["time_s"] or 1e-9
    for row in rows:
        row["time_vs_gauss_clean"] = round(row["time_s"] / base, 2)
    return {"set": name, "outliers": outliers, "policy": policy, "seed": seed, "repeat": repeat, "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=["manhattan", "city10000"])
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--policy", default="random")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--modes", nargs="+", default=["consensus", "sc", "dcs"])
    p.add_argument("--no-batch", action="store_true", help="leave out the batch LM + DCS baseline")
    p.add_argument("--repeat", type=int, default=1,
                   help="run every trial this many times, interleaved; each row is its fastest run (times_s: all)")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error("--repeat must be at least 1")
    sets = [run_set(name, args.outliers, args.policy, args.seed, args.modes, not args.no_batch, args.repeat)
            for name in args.sets]
    print(json.dumps({"sets": sets}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
