"""Odom message in -> `pose` out latency of backend_node fed by the simulated robot (JSON: p50 / p99 / max).

The robot (robust_backend.tools.simulate_robot's timeline) publishes odom at --rate Hz of simulated
time, --speedup x faster than real time, with its loop closures by stamp, from this process; the same
process records `pose`, so each latency is one clock: publish of an odom message -> arrival of the
`pose` with its stamp (DDS both ways over loopback, the keyframer and the pose built in the node's
intake callback, concurrent iSAM2 updates in the worker).

    python benchmarks/odom_latency.py --poses 300 --speedup 1 --mode gauss
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from robust_backend.datasets import robot_sim
from robust_backend.tools import robot_run as R
from robust_backend.tools.simulate_robot import make_world


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--mode", default="gauss")
    ap.add_argument("--false-rate", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sim = robot_sim.RobotSim(make_world("synthetic_grid", args.poses, args.false_rate, "random", args.seed),
                             rate=args.rate)
    with tempfile.TemporaryDirectory() as tmp:
        run = R.run(sim, args.mode, Path(tmp), speedup=args.speedup, timeout=300.0)
    lat = np.asarray(R.pose_latencies(run), dtype=float)
    out = {"mode": args.mode, "poses": args.poses, "rate_hz": args.rate, "speedup": args.speedup,
           "finished": run.finished, "odom_messages": len(run.extra.get("odom_sent", {})),
           "pose_messages": len(lat), "latency_p50_s": float(np.percentile(lat, 50)) if lat.size else None,
           "latency_p99_s": float(np.percentile(lat, 99)) if lat.size else None,
           "latency_max_s": float(lat.max()) if lat.size else None,
           "update_latency_p99_s": float((run.recording.diagnostics or {}).get("update_latency_p99_s", "nan"))}
    print(json.dumps(out, indent=2))
    return 0 if run.finished else 1


if __name__ == "__main__":
    sys.exit(main())
