"""simulate_robot's robot against backend_node's odom input, per mode (JSON): RMSE of the final path and
of the `pose` stream against ground truth, beside the same world fed as keyframe edges (offline, the
Backend the edge topics reproduce to 1e-6), and max |map_to_odom * last odom - pose|.

    python benchmarks/odom_accuracy.py --poses 300 --false-rate 0.1 --keyframes default
    python benchmarks/odom_accuracy.py --keyframes aligned   # keyframes on the world's steps (period 1 s)
    python benchmarks/odom_accuracy.py --seeds 0 1 2 3 4 5   # a row per run, then one per mode over the seeds

With default keyframes the node's graph is another graph than the world's (its keyframes elsewhere, the
loop closures corrected by the odometry between), so one seed's ratio scatters (0.87 - 1.08 over seeds
0 - 5); the mean over seeds is the comparison.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

from robust_backend.datasets import robot_sim
from robust_backend.robust import MODES
from robust_backend.tools import robot_run as R
from robust_backend.tools.simulate_robot import make_world


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--false-rate", type=float, default=0.1)
    ap.add_argument("--policy", default="random")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--speedup", type=float, default=20.0)
    ap.add_argument("--keyframes", choices=["default", "aligned"], default="default",
                    help="default: keyframe.distance / angle defaults (loop closures corrected); aligned: on the steps")
    ap.add_argument("--modes", nargs="+", default=sorted(MODES))
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        sim = robot_sim.RobotSim(make_world("synthetic_grid", args.poses, args.false_rate, args.policy, seed))
        params = R.ALIGNED if args.keyframes == "aligned" else {}
        for mode in args.modes:
            with tempfile.TemporaryDirectory() as tmp:
                run = R.run(sim, mode, Path(tmp), params=params, speedup=args.speedup, timeout=300.0)
            row = R.scores(run, sim, mode) if run.finished else {"mode": mode, "finished": False}
            row.update(seed=seed, keyframes_setting=args.keyframes, false_rate=args.false_rate, policy=args.policy,
                       corrected=int((run.recording.diagnostics or {}).get("stamp_loops_corrected", 0)))
            rows.append(row)
            print(json.dumps(row), flush=True)
    if len(args.seeds) > 1:
        for mode in args.modes:
            done = [r for r in rows if r["mode"] == mode and r.get("finished", True)]
            if done:
                path = statistics.fmean(r["path_rmse_m"] for r in done)
                edges = statistics.fmean(r["edges_rmse_m"] for r in done)
                print(json.dumps({"mode": mode, "seeds": [r["seed"] for r in done], "mean_path_rmse_m": path,
                                  "mean_edges_rmse_m": edges, "ratio_of_means": path / edges,
                                  "ratios": [r["ratio"] for r in done]}), flush=True)
    return 0 if all(r.get("finished", True) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
