"""RRR's time with the intra-test worker (``rrr.intra_worker``) as a ratio to without it, same run (JSON).

The worker runs half of each batch of intra-cluster tests in a second process; the decisions must
not change, so the run also checks that both end with the same decisions and RMSE. A dataset's
first ``--keyframes`` keyframes (every edge between them; the outliers injected into the whole
set first, so the same draw as ``evaluate`` for the part kept), the runs interleaved (off, on,
off, on, ...) so that a change in machine load hits both alike; each side's fastest time counts.
Prints one JSON object:

    {"dataset": .., "keyframes": .., "params": {..}, "off": {"time_s": .., "intra_s": .., "rmse_m": ..},
     "on": {..}, "ratio_on_to_off": .., "same_decisions": true}

``intra_s`` is the wall time of the intra-test batches (the part the worker shares).

    python benchmarks/rrr_worker_speed.py [--dataset city10000] [--keyframes 4000] [--outliers 1000]
        [--repeat 2] [--param rrr.joint_drop=incompatible --param rrr.joint_every=10]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

from robust_backend.datasets.catalogue import load
from robust_backend.datasets.outliers import inject
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import dataset_input
from robust_backend.core.graph import BackendSettings
from robust_backend.robust import rrr


def time_intra_batches(seconds: dict) -> None:
    """Count the wall time of RRR's intra-test batches (RRRMode._intra_batch) into ``seconds``."""
    batch = rrr.RRRMode._intra_batch

    def timed(self, clusters):
        start = time.perf_counter()
        try:
            return batch(self, clusters)
        finally:
            seconds["intra_s"] += time.perf_counter() - start

    rrr.RRRMode._intra_batch = timed


def first_keyframes(dataset, keyframes: int):
    """The dataset cut to its first ``keyframes`` keyframe ids (edges between them only)."""
    kept = [i for i, e in enumerate(dataset.edges) if max(e.source, e.target) < keyframes]
    false = set(dataset.false_loop_closures)
    truth = {k: p for k, p in (dataset.ground_truth or {}).items() if k < keyframes}
    return dataclasses.replace(dataset, edges=[dataset.edges[i] for i in kept], ground_truth=truth or None,
                               false_loop_closures=[n for n, i in enumerate(kept) if i in false],
                               initial=None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="city10000")
    p.add_argument("--keyframes", type=int, default=4000)
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--policy", default="random")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--data", help="datasets directory (default: the catalogue's)")
    p.add_argument("--param", action="append", default=None, metavar="KEY=VALUE",
                   help="rrr parameter (default: rrr.joint_drop=incompatible rrr.joint_every=10)")
    args = p.parse_args(argv)
    from robust_backend.tools.evaluate import parse_params

    params = parse_params(args.param if args.param is not None
                          else ["rrr.joint_drop=incompatible", "rrr.joint_every=10"])
    dataset = load(args.dataset, args.data)
    if args.outliers:
        dataset = inject(dataset, args.outliers, args.policy, seed=args.seed)
    dataset = first_keyframes(dataset, args.keyframes)
    trial = dataset_input(dataset, len(dataset.false_loop_closures), args.policy, args.seed, 0)
    settings = BackendSettings(dim=dataset.dim)
    best, decisions, intra = {}, {}, {}
    seconds = {"intra_s": 0.0}
    time_intra_batches(seconds)
    for _ in range(args.repeat):
        for side, worker in (("off", False), ("on", True)):
            seconds["intra_s"] = 0.0
            out = run_stream(trial.stream, "rrr", settings, {**params, "rrr.intra_worker": worker},
                             trial.ground_truth, align=trial.align)
            r = out.result
            print(f"worker {side}: {r.time_s:.1f} s ({seconds['intra_s']:.1f} s in intra tests), "
                  f"RMSE {r.rmse_m:.3f} m", file=sys.stderr, flush=True)
            decisions.setdefault(side, {i: d.state for i, d in out.backend.decisions.items()})
            if side not in best or r.time_s < best[side].time_s:
                best[side], intra[side] = r, seconds["intra_s"]
    print(json.dumps({
        "dataset": args.dataset, "keyframes": args.keyframes, "outliers": len(dataset.false_loop_closures),
        "policy": args.policy, "seed": args.seed, "repeat": args.repeat, "params": params,
        **{side: {"time_s": round(r.time_s, 2), "intra_s": round(intra[side], 2), "rmse_m": round(r.rmse_m, 4),
                  "accepted": r.accepted,
                  "false_accepted": r.false_accepted, "max_update_s": round(r.max_update_s, 3)}
           for side, r in best.items()},
        "ratio_on_to_off": round(best["on"].time_s / best["off"].time_s, 3),
        "same_decisions": decisions["on"] == decisions["off"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
