"""RRR on the paper's real and Ring sets (Bovisa-04/06, 41 Bicocca variants, Ring, RingCity): errors (JSON).

Every trial is one `evaluate` run (``--mode rrr --json FILE`` plus the dataset's RRR parameters,
below), so each writes the same JSON record `evaluate --json` does (into ``--records DIR`` when
given). Prints one JSON object with the per-trial numbers and the summaries the paper reports:

    {"params": {...}, "trials": {"bovisa04": {...}, ...},
     "summary": {"bovisa04_rmse_m": .., "bovisa04_ate_mean_m": .., ..., "bicocca_mean_rmse_m": ..,
                 "bicocca_median_rmse_m": .., "bicocca_mean_ate_mean_m": .., ..., "ring_accepted": ..,
                 "ringcity_true_rejected": ..}}

``ate_mean_m`` is the mean of the aligned errors, the statistic the paper's real-set numbers are
(Rawseeds get_ATE; metrics.ate_statistics); ``rmse_m`` their RMS.

    python benchmarks/rrr_datasets.py [--sets bovisa bicocca ring ringcity] [--records DIR]
                                      [--bicocca 0.000 0.500 ...] [--param rrr.KEY=VALUE ...]

RRR's parameters are the paper's (Table II): odometry rate 5 Hz and place-recognition rate 1 Hz for
the real datasets (cluster window 10 s * 5 / 1 = 50 keyframes), odometry rate 0 for Ring and
RingCity (every loop closure its own cluster); chi2 quantile 0.95. ``--param`` adds to all trials.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from typing import Dict, List

from robust_backend.datasets.catalogue import BICOCCA_VARIANTS
from robust_backend.evaluation.sweep import PAPER_PARAMS
from robust_backend.tools import evaluate

def trial(dataset: str, extra: List[str], records: str) -> Dict:
    """One evaluate run of RRR with the paper's Table II (sweep.PAPER_PARAMS: odometry rate 0 on
    the synthetic sets, the mode's defaults 5 / 1 elsewhere) plus ``extra``."""
    name = dataset.replace("/", "_")
    path = os.path.join(records, f"rrr_{name}.json")
    argv = ["--dataset", dataset, "--mode", "rrr", "--quiet", "--json", path]
    table_ii = [f"{k}={v}" for k, v in PAPER_PARAMS.get((dataset, "rrr"), {}).items()]
    for p in table_ii + extra:
        argv += ["--param", p]
    stdout = sys.stdout
    sys.stdout = sys.stderr  # evaluate prints its table; keep stdout for the JSON
    try:
        evaluate.main(argv)
    finally:
        sys.stdout = stdout
    with open(path) as fh:
        return json.load(fh)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=["bovisa", "bicocca", "ring", "ringcity"],
                   choices=["bovisa", "bicocca", "ring", "ringcity"])
    p.add_argument("--bicocca", nargs="+", default=list(BICOCCA_VARIANTS), help="Bicocca variants")
    p.add_argument("--records", help="directory for the per-trial evaluate --json records")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    records = args.records or tempfile.mkdtemp(prefix="rrr_datasets_")
    os.makedirs(records, exist_ok=True)

    todo = []
    if "bovisa" in args.sets:
        todo += ["bovisa04", "bovisa06"]
    if "bicocca" in args.sets:
        todo += [f"bicocca/{v}" for v in args.bicocca]
    if "ring" in args.sets:
        todo.append("ring")
    if "ringcity" in args.sets:
        todo.append("ringcity")

    trials: Dict[str, Dict] = {}
    for dataset in todo:
        r = trial(dataset, args.param, records)
        trials[dataset] = {k: r.get(k) for k in ("rmse_m", "ate_mean_m", "accepted", "rejected", "loop_closures", "true_rejected",
                                             "time_s", "max_update_s", "updates", "params")}
        print(f"{dataset}: RMSE {r['rmse_m']:.3f} m, accepted {r['accepted']}/{r['loop_closures']}, "
              f"{r['time_s']:.1f} s", file=sys.stderr, flush=True)

    summary: Dict[str, float] = {}
    for run in ("bovisa04", "bovisa06"):
        if run in trials:
            summary[f"{run}_rmse_m"] = round(trials[run]["rmse_m"], 3)
            summary[f"{run}_ate_mean_m"] = round(trials[run]["ate_mean_m"], 3)
    bicocca = [t for d, t in trials.items() if d.startswith("bicocca/")]
    if bicocca:
        summary["bicocca_trials"] = len(bicocca)
        for stat in ("rmse_m", "ate_mean_m"):  # the paper's numbers are the mean error (metrics.ate_statistics)
            values = [t[stat] for t in bicocca]
            summary[f"bicocca_mean_{stat}"] = round(statistics.mean(values), 3)
            summary[f"bicocca_median_{stat}"] = round(statistics.median(values), 3)
            summary[f"bicocca_max_{stat}"] = round(max(values), 3)
    if "ring" in trials:
        summary["ring_accepted"] = trials["ring"]["accepted"]
        summary["ring_rmse_m"] = round(trials["ring"]["rmse_m"], 3)
    if "ringcity" in trials:  # no injected outliers: every rejection is of a true loop closure
        summary["ringcity_true_rejected"] = trials["ringcity"]["true_rejected"]
        summary["ringcity_rmse_m"] = round(trials["ringcity"]["rmse_m"], 3)
    print(json.dumps({"params": {"table_ii": {d: q for (d, m), q in PAPER_PARAMS.items() if m == "rrr"},
                                 "extra": args.param}, "records": records,
                      "trials": trials, "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
