"""RRR with and without ``rrr.joint_screen``: how much faster, and does any decision change?

Runs ``rrr`` over each dataset (outliers injected as ``evaluate`` does) twice in the same process,
once as the paper (screen off) and once with the screen, and prints one JSON object per dataset:
the time of each run and their ratio, RMSE, precision / recall, the joint solves and intra tests
each needed, how many clusters the screen rejected, and the loop closures decided otherwise.

    python benchmarks/rrr_joint_screen.py [--datasets city10000 manhattan] [--outliers 1000]
                                          [--policy random] [--seed 1] [--screen 10]
                                          [--param rrr.KEY=VALUE]
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Dict

from robust_backend.datasets.catalogue import load
from robust_backend.datasets.outliers import inject
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import dataset_input
from robust_backend.evaluation.sweep import PAPER_PARAMS
from robust_backend.graph import BackendSettings


def one_run(trial, dim: int, params: Dict[str, Any]) -> Dict[str, Any]:
    out = run_stream(trial.stream, "rrr", BackendSettings(dim=dim), params, trial.ground_truth, align=trial.align)
    r, mode = out.result, out.backend.mode
    return {"time_s": r.time_s, "rmse_m": r.rmse_m, "precision": r.precision, "recall": r.recall,
            "false_accepted": r.false_accepted, "true_rejected": r.true_rejected, **mode.stats,
            "_accepted": {i for i, d in out.backend.decisions.items() if d.accepted}}


def compare(name: str, args, params: Dict[str, Any]) -> Dict[str, Any]:
    dataset = load(name, args.data)
    if args.outliers:
        dataset = inject(dataset, args.outliers, args.policy, seed=args.seed)
    trial = dataset_input(dataset, args.outliers, args.policy, args.seed, 10)
    base = {**PAPER_PARAMS.get((name, "rrr"), {}), **params}
    paper = one_run(trial, dataset.dim, {**base, "rrr.joint_screen": 0.0})
    screened = one_run(trial, dataset.dim, {**base, "rrr.joint_screen": args.screen})
    differ = sorted(paper.pop("_accepted") ^ screened.pop("_accepted"))
    return {"dataset": name, "outliers": args.outliers, "policy": args.policy, "seed": args.seed,
            "screen": args.screen, "paper": paper, "screened": screened,
            "time_ratio": screened["time_s"] / paper["time_s"] if paper["time_s"] else None,
            "decisions_differ": len(differ), "differing": differ[:20]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", nargs="+", default=["manhattan"])
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--policy", default="random")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--screen", type=float, default=10.0, help="rrr.joint_screen of the screened run")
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
