"""A mode on the sets without ground truth, with random outliers, against the set's own outlier-free optimum: objective ratio and RMSE to it (JSON).

Issue 22 item 4 ("Intel, garage and the other sets without ground truth, with 1000 random outliers:
within 5 % of their own outlier-free optimum"). Per set: `gauss` on the outlier-free stream through
the Backend (its estimate is the optimum: `convergence.py` checks it against batch LM), then the mode
on the stream with the outliers. The mode's estimate is scored on the outlier-free graph (the
odometry and the true loop closures, GTSAM's error): ``objective_ratio`` = that error / the
optimum's, ``within`` when at most 1.05; ``rmse_to_optimum_m`` the position RMSE between the two
estimates (same anchor, no alignment); on a set with ground truth also ``rmse_ratio`` (RMSE against it
over the outlier-free one's, as item 4's matrix scores). Prints one JSON object {"mode", "outliers", "results": [...]}.

    python benchmarks/consensus_no_truth.py [--sets intel garage csail mit ...] [--mode consensus]
                                            [--outliers 1000 | --rates 0.5 1 2] [--policy random] [--seeds 1]
                                            [--perfect]

``--rates`` gives the outliers as a share of the set's true loop closures (item 4's high rates:
`--sets manhattan intel --rates 0.5 1 2 --seeds 1 2 3 4 5`); the JSON then counts, per set and rate,
the share of seeds within 5 %. ``--perfect`` draws the outliers as exact identities, as the item-4
sweep (`evaluate --protocol consensus`, `consensus_trace.py`) does; by default they are Vertigo's
noisy ones (0.3 m, 10 degrees).
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from typing import Any, Dict, List

import gtsam

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convergence import batch_problem  # noqa: E402  (the same factors as the Backend's)

from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.evaluation.metrics import position_rmse  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.evaluation.sources import dataset_input, load_dataset, with_outliers  # noqa: E402
from robust_backend.robust.base import pose_key  # noqa: E402
from robust_backend.tools.evaluate import parse_params  # noqa: E402

#: The outlier-free sets of ../shared/datasets without ground truth (convergence.OUTLIER_FREE
#: less those with it and the second copies).
NO_TRUTH = ("intel", "csail", "mit", "garage", "sphere400", "torus", "ais2klinik", "cubicle", "grid3d_small",
            "sphere_bignoise")
#: A run passes at most this far above the optimum's objective.
WITHIN = 1.05


def _values(poses: Dict[int, Any]) -> gtsam.Values:
    values = gtsam.Values()
    for k, pose in poses.items():
        values.insert(pose_key(k), pose)
    return values


@functools.lru_cache(maxsize=1)  # main() goes set by set: every rate and seed of a set shares it
def _optimum(name: str, data: str | None):
    """The set, its ground truth in the graph's frame (or None), gauss's outlier-free run, the
    outlier-free graph and its objective at that run's estimate (the optimum)."""
    dataset = load_dataset(name, data)
    settings = BackendSettings(dim=dataset.dim)
    truth = dataset.ground_truth if dataset.ground_truth and dataset.ground_truth_in_graph_frame else None
    clean = run_stream(dataset_input(dataset, 0, "random", 0, 10).stream, "gauss", settings, {}, ground_truth=truth)
    graph, _ = batch_problem(clean.backend.arrivals, dataset.dim, settings.prior_sigma)
    return dataset, truth, clean, graph, float(graph.error(_values(clean.poses)))


def score(name: str, mode: str, outliers: int, policy: str, seed: int, data: str | None,
          rate: float | None = None, params: Dict[str, Any] | None = None, perfect: bool = False) -> Dict[str, Any]:
    """One set and seed: the optimum (gauss, outlier-free), the mode with outliers, both scored on the
    clean graph. With ``rate``, the outliers are that share of the set's true loop closures;
    ``perfect``: exact identities, as the item-4 sweep's (else Vertigo's noisy ones)."""
    dataset, truth, clean, graph, optimum = _optimum(name, data)
    if rate is not None:
        outliers = max(1, round(rate * len(dataset.loop_closures)))
    settings = BackendSettings(dim=dataset.dim)
    noisy = dataset_input(with_outliers(dataset, outliers, policy, 10, perfect, seed), outliers, policy, seed, 10)
    began = time.perf_counter()
    run = run_stream(noisy.stream, mode, settings, params or {}, ground_truth=truth)
    seconds = time.perf_counter() - began
    complete = set(run.poses) >= set(clean.poses)
    objective = float(graph.error(_values({k: run.poses[k] for k in clean.poses if k in run.poses}))) if complete else float("inf")
    ratio = objective / optimum if optimum > 0 else (1.0 if objective <= 1e-9 else float("inf"))
    false = set(noisy.stream.false_loop_closure_ordinals)
    taken = {k for k, a in run.accepted.items() if a}
    return {"set": dataset.name, "seed": seed, "outliers": outliers, "rate": rate, "poses": len(clean.poses), "optimum_objective": optimum,
            "perfect": perfect, "objective": objective, "objective_ratio": ratio, "within": bool(ratio <= WITHIN),
            "rmse_to_optimum_m": position_rmse(run.poses, clean.poses), "false_accepted": len(taken & false),
            "true_rejected": len(set(run.accepted) - taken - false), "time_s": seconds,
            "gauss_clean_time_s": clean.result.time_s, "params": params or {},
            # consensus: the variance factor its revisits' own cycles show (what noise_scale would be)
            "revisit_noise": getattr(getattr(run.backend.mode, "stats", None), "revisit_noise", None),
            # a set with ground truth (Manhattan): the RMSE against it over gauss's outlier-free one
            "rmse_ratio": run.result.rmse_m / clean.result.rmse_m if truth else None}


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=list(NO_TRUTH))
    p.add_argument("--mode", default="consensus")
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--rates", type=float, nargs="+", default=None,
                   help="outliers as shares of each set's true loop closures (instead of --outliers)")
    p.add_argument("--policy", default="random")
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--data", default=None, help="data directory (default: ../shared/datasets)")
    p.add_argument("--perfect", action="store_true",
                   help="outliers exact identities, as the item-4 sweep draws them (default: Vertigo's noisy ones)")
    p.add_argument("--param", action="append", default=[], help="the mode's parameter KEY=VALUE (e.g. consensus.noise_scale=74)")
    a = p.parse_args(argv)
    params = parse_params(a.param)
    results = []
    for name in a.sets:
        for rate in a.rates or [None]:
            for seed in a.seeds:
                r = score(name, a.mode, a.outliers, a.policy, seed, a.data, rate, params, a.perfect)
                print(f"{r['set']} {r['outliers']} outliers seed {seed}: objective x{r['objective_ratio']:.3f}, {r['rmse_to_optimum_m']:.3f} m "
                      f"from the optimum, {r['false_accepted']} false accepted, {r['time_s']:.1f} s", file=sys.stderr)
                results.append(r)
    within = sum(r["within"] for r in results)
    shares: Dict[str, float] = {}
    shares_rmse: Dict[str, float] = {}  # sets with ground truth: RMSE within 5 % of the outlier-free one's
    for r in results:
        cell = f"{r['set']} x{r['rate']}" if r["rate"] is not None else r["set"]
        runs = [q for q in results if q["set"] == r["set"] and q["rate"] == r["rate"]]
        shares[cell] = sum(q["within"] for q in runs) / len(runs)
        if r["rmse_ratio"] is not None:
            shares_rmse[cell] = sum(q["rmse_ratio"] <= WITHIN for q in runs) / len(runs)
    print(json.dumps({"mode": a.mode, "outliers": a.outliers if a.rates is None else None, "rates": a.rates,
                      "policy": a.policy, "within": within, "trials": len(results), "share_within": shares,
                      "share_within_rmse": shares_rmse, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
