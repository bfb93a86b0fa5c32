"""Live backlog: a publisher of its own sends a whole dataset as fast as it can; the node must fold it
at the offline speed. Prints one JSON object per set and mode:

* ``offline_s``: `evaluate` of the same stream in this process (the same code path, no ROS);
* ``live_s``: first message sent -> final path holding every keyframe, every loop closure decided
  (the node's windows at the end of the stream included, so a ratio near 1 needs short windows);
* ``ratio`` = live_s / offline_s (issue 20 asks <= 1.5), and whether the live decisions and poses
  equal the offline ones.

    python benchmarks/backlog.py [--sets bovisa04 manhattan] [--mode rrr] [--outliers 100]
                                 [--depth 20000] [--drop N] [--windows node|fast] [--timeout 900]

``--drop N`` leaves out the N-th odometry message (a lost sample): the node must still give every
later keyframe (the gap bridged, one fault logged).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from robust_backend.datasets.outliers import inject
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import EdgeKind
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import load_dataset
from robust_backend.core.graph import BackendSettings
from robust_backend.tools import live_run as L


def stream_of(name: str, outliers: int, seed: int):
    dataset = load_dataset(name)
    if outliers:
        dataset = inject(dataset, outliers, "random", seed)
    return robot_stream(dataset)


def one(name: str, mode: str, outliers: int, seed: int, depth: int, timeout: float, drop: Optional[int],
        params: Dict[str, Any], workdir: Path, windows: str) -> Dict[str, Any]:
    stream = stream_of(name, outliers, seed)
    started = time.perf_counter()
    dim = stream.edges[0].dim
    offline = run_stream(stream, mode, BackendSettings(dim=dim), params)
    offline_s = time.perf_counter() - started
    messages = L.stream_messages(stream)
    if drop is not None:
        odometry = [i for i, (is_lc, _) in enumerate(messages) if not is_lc]
        del messages[odometry[drop]]
    # the node's own windows (flush_timeout 1 s, reorder_window 0.2 s) unless --windows fast (5 s each, the tests')
    node_windows = {} if windows == "fast" else {"flush_timeout": 1.0, "reorder_window": 0.2}
    run = L.run_live(stream, mode, workdir, messages=messages, params={**node_windows, **params},
                     timeout=timeout, depth=depth)
    poses = L.final_poses(run.recording, run.order, dim) if run.recording.paths else {}
    out: Dict[str, Any] = {"set": name, "mode": mode, "outliers": outliers, "keyframes": len(run.order),
                           "loop_closures": sum(1 for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE),
                           "offline_s": round(offline_s, 2), "live_s": round(run.elapsed, 2),
                           "ratio": round(run.elapsed / offline_s, 3) if offline_s else None,
                           "finished": run.finished, "path_poses": len(poses), "returncode": run.returncode}
    if run.finished and drop is None:
        live = L.final_decisions(run.recording, L.decision_keys(stream), dim)
        out["decisions_equal"] = live == offline.accepted
        out["decisions_differ"] = sorted(i for i in set(live) | set(offline.accepted)
                                         if live.get(i) != offline.accepted.get(i))[:20]
        common = [k for k in poses if k in offline.poses]
        diff = [np.linalg.norm(poses[k].translation() - offline.poses[k].translation()) for k in common]
        out["max_pose_difference_m"] = round(float(max(diff)), 6) if diff else None
    d = run.recording.diagnostics or {}
    out["rejected_edges"] = {k: v for k, v in d.items() if k.startswith("rejected_edges.") and v != "0"}
    if not run.finished:
        out["log_tail"] = run.log[-1500:]
    return out


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=["bovisa04", "manhattan"])
    p.add_argument("--mode", default="rrr")
    p.add_argument("--outliers", type=int, nargs="+", default=None,
                   help="outliers per set (default: 0 for bovisa04, 100 for the others)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--depth", type=int, default=20000, help="keep-last depth of the publisher")
    p.add_argument("--windows", choices=("node", "fast"), default="node",
                   help="the node's flush_timeout / reorder_window defaults, or the tests' 5 s ones")
    p.add_argument("--drop", type=int, default=None, help="leave out this odometry message (0-based)")
    p.add_argument("--timeout", type=float, default=900.0)
    p.add_argument("--param", action="append", default=[], help="node parameter NAME=VALUE")
    args = p.parse_args(argv)
    params = dict(kv.split("=", 1) for kv in args.param)
    results = []
    with tempfile.TemporaryDirectory(prefix="backlog_") as tmp:
        for i, name in enumerate(args.sets):
            outliers = args.outliers[i] if args.outliers else (0 if name.startswith("bovisa") else 100)
            r = one(name, args.mode, outliers, args.seed, args.depth, args.timeout, args.drop, params,
                    Path(tmp) / name, args.windows)
            print(json.dumps(r), file=sys.stderr, flush=True)
            results.append(r)
    print(json.dumps({"results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
