"""Update latency and throughput of the live backend_node, fed a bag as fast as possible.

Writes the dataset with injected outliers as a bag (dataset_to_bag), then for each mode starts
backend_node (subprocess, private ROS domain, loopback) and plays the bag into it with
`play_bag --as-fast-as-possible`: the node's queue fills at once, so it runs flat out; the
keyframes per second it sustains is (keyframes in the first `path` message holding all but the
last group) / (its arrival after the first edge sent), which leaves out the wait for the node's
windows at the end of the stream (`wall_s` includes it). Update
latency (compute time of each iSAM2 update: p50 / p99 / max) is what the node reports in
`diagnostics`. Prints one JSON object:

    {"settings": {...}, "results": {"gauss": {"update_latency_p50_s": .., "update_latency_p99_s": ..,
      "update_latency_max_s": .., "updates": .., "keyframes": .., "wall_s": .., "keyframes_per_s": ..,
      "rmse_m": .., "rejected": ..}, "dcs": {...}}}

    python benchmarks/node_latency.py [--dataset manhattan] [--outliers 1000] [--policy random]
                                      [--seed 1] [--modes gauss dcs sc] [--timeout 1800]
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path

from robust_backend.datasets.bag_source import read_bag
from robust_backend.core.edges import EdgeKind
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.core.graph import BackendSettings
from robust_backend.tools import dataset_to_bag
from robust_backend.tools import live_run as L


def measure(stream, source, bag: Path, mode: str, workdir: Path, timeout: float, params, update_every: int) -> dict:
    """One live run of ``mode``; the node's own latency numbers and the wall-clock throughput."""
    run = L.run_live(stream, mode, workdir, bag=bag, timeout=timeout, params=params)
    d = run.recording.diagnostics or {}
    out = {"finished": run.finished, "returncode": run.returncode, "wall_s": round(run.elapsed, 3),
           "keyframes": int(d.get("keyframes", 0)), "loop_closures": int(d.get("loop_closures", 0)),
           "updates": int(d.get("updates", 0)), "rejected": int(d.get("loop_closures_rejected", 0))}
    out.update(L.update_latency(d))
    # Sustained rate: the first path holding every keyframe but the last group (which waits for the
    # node's end-of-stream windows, not for work): its keyframes / its arrival after the first edge.
    almost = max(1, out["keyframes"] - update_every)
    first = next(((len(msg.poses), t - run.start) for t, msg in sorted(run.recording.paths, key=lambda x: x[0])
                  if len(msg.poses) >= almost), None)
    if first is not None and first[1] > 0:
        out["keyframes_per_s"] = round(first[0] / first[1], 2)
        out["keyframes_per_s_window"] = {"keyframes": first[0], "seconds": round(first[1], 3)}
    if run.finished and run.recording.paths:
        poses = L.final_poses(run.recording, run.order, source.dim)
        out["rmse_m"] = round(position_rmse(poses, source.ground_truth, align=not source.ground_truth_in_graph_frame), 4)
    else:
        out["log_tail"] = run.log[-2000:]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="manhattan")
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--policy", default="random")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--modes", nargs="+", default=["gauss", "dcs", "sc"])
    p.add_argument("--update-every", type=int, default=None, help="node parameter update_every (default: the node's)")
    p.add_argument("--timeout", type=float, default=1800.0, help="s per mode for the node to finish")
    p.add_argument("--workdir", help="keep the bag and the logs here (default: a temporary directory)")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="node_latency_") as tmp:
        work = Path(args.workdir or tmp)
        work.mkdir(parents=True, exist_ok=True)
        bag = work / f"{args.dataset}_{args.policy}{args.outliers}_seed{args.seed}"
        if not bag.exists():
            with contextlib.redirect_stdout(sys.stderr):  # its summary line; stdout is this script's JSON
                code = dataset_to_bag.main([args.dataset, str(bag), "--outliers", str(args.outliers), "--policy",
                                            args.policy, "--seed", str(args.seed), "--quiet"])
            if code != 0:
                print(json.dumps({"error": f"dataset_to_bag exited with {code}"}))
                return 1
        source = read_bag(bag)
        stream = source.stream
        params = {"update_every": args.update_every} if args.update_every else {}
        results = {}
        for mode in args.modes:
            results[mode] = measure(stream, source, bag, mode, work / "logs", args.timeout, params,
                                    args.update_every or BackendSettings.update_every)
            print(f"{mode}: {results[mode]}", file=sys.stderr, flush=True)
    settings = {"dataset": args.dataset, "outliers": args.outliers, "policy": args.policy, "seed": args.seed,
                "keyframes": len(L.keyframe_order(stream)),
                "loop_closures": sum(1 for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE),
                "feed": "play_bag --as-fast-as-possible", "node_params": {**L.FAST, **params}}
    print(json.dumps({"settings": settings, "results": results}, indent=1))
    return 0 if all(r["finished"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
