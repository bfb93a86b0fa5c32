"""A mode's trajectory error on the real sets as RMSE and as the mean of the aligned errors.

The paper scores Bicocca and Bovisa with the Rawseeds toolkit's get_ATE (its Fig. 2); its text
calls the number RMSE. Both statistics after the same rigid alignment (metrics.ate_statistics),
per dataset, and their mean / median / max over the Bicocca variants run. Prints one JSON object:

    {"mode": "rrr", "results": {"bicocca/0.000": {"rmse_m": .., "mean_m": .., "median_m": ..,
      "accepted": .., "loop_closures": ..}, ...}, "bicocca": {"rmse_m": {"mean": .., "median": ..,
      "max": ..}, "mean_m": {...}, "variants": 41}}

    python benchmarks/ate_statistics.py [--mode rrr] [--datasets bovisa04 bovisa06 bicocca]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys

from robust_backend.datasets.catalogue import BICOCCA_VARIANTS
from robust_backend.evaluation.metrics import ate_statistics
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import dataset_input, load_dataset
from robust_backend.evaluation.sweep import PAPER_PARAMS
from robust_backend.graph import BackendSettings


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", default="rrr")
    p.add_argument("--datasets", nargs="+", default=["bovisa04", "bovisa06", "bicocca"],
                   help="catalogue names; 'bicocca' = all 41 variants")
    p.add_argument("--data", help="datasets directory (default: the catalogue's)")
    args = p.parse_args(argv)
    names = [n for d in args.datasets for n in ([f"bicocca/{v}" for v in BICOCCA_VARIANTS] if d == "bicocca" else [d])]
    results = {}
    for name in names:
        ds = load_dataset(name, args.data)
        trial = dataset_input(ds, 0, "", 0, 0)
        params = PAPER_PARAMS.get((name, args.mode), {})
        out = run_stream(trial.stream, args.mode, BackendSettings(dim=trial.dim), params)
        row = {k: round(v, 4) for k, v in ate_statistics(out.poses, trial.ground_truth).items()}
        row.update(accepted=out.result.accepted, loop_closures=out.result.loop_closures)
        results[name] = row
        print(f"{name} {args.mode}: RMSE {row['rmse_m']:.3f} m, mean error {row['mean_m']:.3f} m", file=sys.stderr, flush=True)
    doc = {"mode": args.mode, "results": results}
    bicocca = [r for n, r in results.items() if n.startswith("bicocca/")]
    if bicocca:
        doc["bicocca"] = {"variants": len(bicocca), **{
            stat: {"mean": round(statistics.mean(r[stat] for r in bicocca), 4),
                   "median": round(statistics.median(r[stat] for r in bicocca), 4),
                   "max": round(max(r[stat] for r in bicocca), 4)} for stat in ("rmse_m", "mean_m")}}
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
