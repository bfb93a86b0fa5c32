"""RRR's intra-cluster test with the odometry composed vs in full: same chi2, same decisions?

Runs ``rrr`` over a dataset (outliers injected as ``evaluate`` does), then solves every cluster's
intra-cluster problem both ways (``rrr.intra_odometry`` = ``composed`` / ``full``) on the final
odometry and compares the total chi2, each link's chi2 and the test's outcome. Prints one JSON
object per dataset:

    python benchmarks/rrr_intra_composed.py [--datasets manhattan bicocca/0.500] [--outliers 100]
                                            [--policy random] [--seed 1] [--param rrr.KEY=VALUE]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from robust_backend.datasets.catalogue import load
from robust_backend.datasets.outliers import inject
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import dataset_input
from robust_backend.evaluation.sweep import PAPER_PARAMS
from robust_backend.core.graph import BackendSettings


def intra_outcome(mode, members, how: str):
    """(total chi2, per-link chi2, outcome, seconds, how it was solved) of one cluster's intra
    test asked to be solved ``how``."""
    start = time.perf_counter()
    result, error, used = mode.chain.intra_solve(members, how)
    seconds = time.perf_counter() - start
    if result is None:
        return None, [], "failed", seconds, used
    links = [2.0 * mode.chain.lc_factor[i].error(result) for i in members]
    good = mode.chain.intra_verdict(members, result, error)
    outcome = "cluster rejected" if good is None else "".join("1" if i in good else "0" for i in members)
    return 2.0 * error, links, outcome, seconds, used


def compare(name: str, args, params) -> dict:
    dataset = load(name, args.data)
    if args.outliers:
        dataset = inject(dataset, args.outliers, args.policy, seed=args.seed)
    trial = dataset_input(dataset, args.outliers, args.policy, args.seed, 10)
    p = {**PAPER_PARAMS.get((name, "rrr"), {}), **params}
    out = run_stream(trial.stream, "rrr", BackendSettings(dim=dataset.dim), p, trial.ground_truth, align=trial.align)
    mode = out.backend.mode
    worst_total, worst_abs, worst_link, differ, seconds = 0.0, 0.0, 0.0, [], {"composed": 0.0, "full": 0.0}
    kept_composed = 0
    for cluster in mode.clusters:
        a = intra_outcome(mode, cluster.members, "composed")
        b = intra_outcome(mode, cluster.members, "full")
        seconds["composed"] += a[3]
        seconds["full"] += b[3]
        kept_composed += a[4] == "composed"
        if a[2] != b[2]:
            differ.append({"cluster": cluster.id, "composed": [a[0], a[1]], "full": [b[0], b[1]]})
        if a[0] is not None and b[0] is not None:
            worst_total = max(worst_total, abs(a[0] - b[0]) / max(b[0], 1e-9))
            worst_abs = max(worst_abs, abs(a[0] - b[0]))
            worst_link = max([worst_link] + [abs(x - y) for x, y in zip(a[1], b[1])])
    return {"dataset": name, "clusters": len(mode.clusters), "solved_composed": kept_composed,
            "outcomes_differ": len(differ),
            "differing": differ[:10], "max_rel_total_chi2_diff": worst_total, "max_abs_total_chi2_diff": worst_abs,
            "max_abs_link_chi2_diff": worst_link, "intra_seconds": seconds,
            "rmse_m": out.result.rmse_m}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", nargs="+", default=["manhattan", "bicocca/0.500"])
    p.add_argument("--outliers", type=int, default=100)
    p.add_argument("--policy", default="random")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--data")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    from robust_backend.tools.evaluate import parse_params

    params = parse_params(args.param)
    for name in args.datasets:
        print(json.dumps(compare(name, args, params)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
