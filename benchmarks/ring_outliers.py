"""Ring and RingCity + 1000 random outliers: each mode's RMSE beside the original implementations' (JSON).

The row of DESIGN.md's reference table where every published method fails.

DESIGN.md lists what the original implementations (Vertigo's SC and MM, RRR's 2012 code, run in
batch) reach on 1000 random outliers from an independent generator; a faithful mode should land
near them. Every trial is one `evaluate` run (the paper's RRR parameters from
``sweep.PAPER_PARAMS``: every loop closure its own cluster), with Vertigo's default random outlier
measurements. ``--param`` adds to the trials of the mode it names (e.g. ``rrr.cluster_window=10``).
Prints one JSON object:

    {"reference": {...}, "trials": [{dataset, mode, seed, rmse_m, accepted, false_accepted, ...}],
     "mean_rmse_m": {"ring/sc": .., ...}}

    python benchmarks/ring_outliers.py [--datasets ring ringcity] [--modes sc mm dcs rrr]
                                       [--seeds 1] [--outliers 1000] [--param KEY=VALUE ...]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from typing import Dict, List

from robust_backend.evaluation.sweep import PAPER_PARAMS
from robust_backend.tools import evaluate

#: DESIGN.md, "Ring / RingCity + 1000 random" (m), the original implementations in batch.
REFERENCE: Dict[str, Dict[str, float]] = {"ring": {"sc": 15.0, "mm": 15.1, "rrr": 15.1},
                                          "ringcity": {"sc": 10.1, "mm": 41.3, "rrr": 42.4}}


def trial(dataset: str, mode: str, outliers: int, seed: int, extra: List[str]) -> Dict:
    """The record of one `evaluate` run of ``mode``."""
    argv = ["--dataset", dataset, "--mode", mode, "--outliers", str(outliers), "--policy", "random", "--seed", str(seed)]
    table_ii = [f"{k}={v}" for k, v in PAPER_PARAMS.get((dataset, mode), {}).items()]
    for p in table_ii + [e for e in extra if e.startswith(mode + ".")]:
        argv += ["--param", p]
    return evaluate.records(argv)[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", nargs="+", default=["ring", "ringcity"], choices=sorted(REFERENCE))
    p.add_argument("--modes", nargs="+", default=["sc", "mm", "dcs", "rrr"])
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--param", action="append", default=[], help="MODE.KEY=VALUE for that mode's trials")
    args = p.parse_args(argv)
    trials: List[Dict] = []
    for dataset in args.datasets:
        for mode in args.modes:
            for seed in args.seeds:
                r = trial(dataset, mode, args.outliers, seed, args.param)
                trials.append({"dataset": dataset, "mode": mode, "seed": seed, "rmse_m": round(r["rmse_m"], 3),
                               "accepted": r["accepted"], "false_accepted": r["false_accepted"],
                               "true_rejected": r["true_rejected"], "time_s": round(r["time_s"], 1)})
                print(f"[{len(trials)}] {dataset}/{mode}/seed {seed}: {r['rmse_m']:.3f} m, "
                      f"{r['false_accepted']} false accepted", file=sys.stderr, flush=True)
    means = {}
    for t in trials:
        means.setdefault(f"{t['dataset']}/{t['mode']}", []).append(t["rmse_m"])
    print(json.dumps({"outliers": args.outliers, "params": args.param, "reference": REFERENCE, "trials": trials,
                      "mean_rmse_m": {k: round(statistics.mean(v), 3) for k, v in means.items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
