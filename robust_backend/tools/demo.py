"""`make demo`: the whole pipeline live on the embedded synthetic grid world.

synthetic world + injected false loop closures -> rosbag2 MCAP bag (dataset_to_bag) ->
backend_node (real rclpy, subprocess on a private ROS domain, loopback only) fed by play_bag
--as-fast-as-possible, once per robust mode -> its path and accepted / rejected loop closures
recorded -> a results table and a PNG of the optimized paths against ground truth with the
accepted (green) / rejected (red) loop closures drawn. Last stage: simulate_robot's robot (raw
odom at 20 Hz, loop closures by stamp, 10 % false) drives backend_node's odom input for a short
run faster than real time: RMSE and demo_robot.png (map vs odom vs ground truth). `--offline` runs the same stream through
the same Backend in-process instead (no ROS).
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ..datasets import synthetic
from ..core.edges import EdgeKind, Pose
from ..evaluation.metrics import precision_recall, position_rmse
from ..evaluation.plots import plot_paths
from ..evaluation.sweep import PAPER_PARAMS
from ..robust import MODES

DEFAULT_MODES = [m for m in ("gauss", "sc", "mm", "dcs", "rrr", "consensus") if m in MODES]
Panel = Tuple[str, Dict[int, Pose], List[Tuple[int, int, bool]]]

COLUMNS = [("mode", "{}"), ("poses", "{}"), ("loop_closures", "{}"), ("rmse_m", "{:.3f}"), ("precision", "{:.4f}"),
           ("recall", "{:.4f}"), ("accepted", "{}"), ("rejected", "{}"), ("undecided", "{}"), ("updates", "{}"),
           ("latency_p99_s", "{:.3f}"), ("time_s", "{:.1f}")]


def format_table(rows: Sequence[Dict[str, Any]]) -> str:
    """The results as an aligned text table (missing values as '-')."""
    def cell(row: Dict[str, Any], name: str, fmt: str) -> str:
        value = row.get(name)
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return "-"
        return fmt.format(value)

    cols = [(c, f) for c, f in COLUMNS if any(r.get(c) is not None for r in rows)]
    cells = [[cell(r, c, f) for c, f in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, (c, _) in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for (c, _), w in zip(cols, widths))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def make_bag(args: argparse.Namespace, out_dir: Path) -> Path:
    """The world as a bag, written by dataset_to_bag (the same tool a user runs)."""
    from . import dataset_to_bag

    bag = out_dir / f"{args.world}_{args.policy}{args.outliers}_seed{args.seed}"
    if bag.exists():
        shutil.rmtree(bag)
    code = dataset_to_bag.main([args.world, str(bag), "--outliers", str(args.outliers), "--policy", args.policy,
                                "--seed", str(args.seed), "--quiet"])
    if code != 0:
        raise SystemExit(f"demo: dataset_to_bag failed with exit status {code}")
    return bag


def score(mode: str, poses: Dict[int, Pose], decisions: Dict[int, bool], n_lc: int, false: set,
          ground_truth, align: bool) -> Dict[str, Any]:
    """RMSE and the paper's precision / recall (positive = rejected) of one run's final outputs."""
    rejected = {i for i, accepted in decisions.items() if not accepted}
    scores = precision_recall(rejected, false)
    return {"mode": mode, "poses": len(poses), "loop_closures": n_lc,
            "rmse_m": position_rmse(poses, ground_truth, align=align) if ground_truth else math.nan,
            "precision": scores.precision, "recall": scores.recall, "accepted": len(decisions) - len(rejected),
            "rejected": len(rejected), "undecided": n_lc - len(decisions),
            "false_accepted": len(false - rejected), "true_rejected": len(rejected - false)}


def mode_params(world: str, mode: str) -> Dict[str, Any]:
    """The paper's Table II for a synthetic world (RRR's odometry rate 0), as the sweeps use."""
    return dict(PAPER_PARAMS.get((world, mode), {}))


def run_live_modes(args: argparse.Namespace, out_dir: Path) -> Tuple[List[Dict[str, Any]], List[Panel], Any]:
    """Every mode through backend_node, fed the bag by play_bag."""
    from ..datasets.bag_source import read_bag
    from . import live_run as L

    if L.executable("backend_node") is None or L.executable("play_bag") is None:
        raise SystemExit("demo: backend_node / play_bag are not installed (pip install --no-deps -e .)")
    bag = make_bag(args, out_dir)
    source = read_bag(bag)
    stream = source.stream
    closures = [(e.source, e.target) for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    false = stream.false_loop_closure_ordinals
    keys = L.decision_keys(stream)
    print(f"{args.world}: {len(L.keyframe_order(stream))} keyframes, {len(closures)} loop closures "
          f"({len(false)} false, policy {args.policy}, seed {args.seed}); bag {bag}", flush=True)
    rows, panels = [], []
    logs = out_dir / "logs"
    for mode in args.modes:
        print(f"  {mode}: backend_node <- play_bag --as-fast-as-possible ...", end=" ", flush=True)
        run = L.run_live(stream, mode, logs, params=mode_params(args.world, mode), bag=bag, timeout=args.timeout)
        rec = run.recording
        if not run.finished or not rec.paths:
            print(f"did not finish (see {logs}/node_{mode}.log)")
            rows.append({"mode": mode, "loop_closures": len(closures)})
            continue
        poses = L.final_poses(rec, run.order, source.dim)
        decisions = L.final_decisions(rec, keys, source.dim)
        row = score(mode, poses, decisions, len(closures), false, source.ground_truth,
                    align=not source.ground_truth_in_graph_frame)
        d = rec.diagnostics or {}
        latency = {k[len("update_"):]: v for k, v in L.update_latency(d).items()}  # latency_p50_s ...
        row.update(updates=int(d.get("updates", 0)), time_s=run.elapsed, **latency)
        rows.append(row)
        print(f"RMSE {row['rmse_m']:.3f} m, {row['rejected']} rejected, {run.elapsed:.1f} s", flush=True)
        drawn = [(i, j, decisions[n]) for n, (i, j) in enumerate(closures) if n in decisions]
        panels.append((f"{mode} (live): RMSE {row['rmse_m']:.2f} m, {row['rejected']} rejected", poses, drawn))
    return rows, panels, source.ground_truth


def run_offline_modes(args: argparse.Namespace) -> Tuple[List[Dict[str, Any]], List[Panel], Any]:
    """Every mode through the Backend in-process (the node's code path without ROS)."""
    from ..datasets.outliers import inject
    from ..datasets.stream import robot_stream
    from ..evaluation.run import run_stream
    from ..core.graph import BackendSettings

    world = inject(synthetic.generate(args.world, seed=0), args.outliers, policy=args.policy, seed=args.seed)
    stream = robot_stream(world)
    print(f"{args.world}: {world.num_poses} poses, {len(world.loop_closures)} loop closures "
          f"({args.outliers} false, policy {args.policy}, seed {args.seed}); offline", flush=True)
    false = stream.false_loop_closure_ordinals
    closures = [(e.source, e.target) for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    rows, panels = [], []
    for mode in args.modes:
        out = run_stream(stream, mode, BackendSettings(dim=world.dim), mode_params(args.world, mode))
        decisions = out.accepted  # by stream ordinal, as the live path and `false` count them
        row = score(mode, out.poses, decisions, len(closures), false, world.ground_truth, False)
        row.update(updates=out.result.updates, latency_max_s=out.result.max_update_s, time_s=out.result.time_s)
        rows.append(row)
        drawn = [(i, j, decisions[n]) for n, (i, j) in enumerate(closures)]
        panels.append((f"{mode}: RMSE {row['rmse_m']:.2f} m, {row['rejected']} rejected", out.poses, drawn))
        print(f"  {mode}: RMSE {row['rmse_m']:.3f} m, {out.result.time_s:.1f} s", flush=True)
    return rows, panels, world.ground_truth


def run_robot_stage(args: argparse.Namespace, out_dir: Path) -> Dict[str, Any]:
    """The last stage: backend_node fed by simulate_robot's robot (raw odom at 20 Hz, loop closures by
    stamp with false ones), a short run faster than real time; RMSE and a plot of map vs odom vs truth."""
    from ..core.edges import pose_xy
    from ..datasets import robot_sim
    from ..evaluation.plots import plot_tracks
    from . import robot_run
    from .simulate_robot import make_world

    world = make_world("synthetic_grid", args.robot_poses, args.robot_false_rate, "random", args.seed)
    sim = robot_sim.RobotSim(world, rate=20.0)
    info = robot_sim.summary(sim)
    print(f"\nrobot: {info['poses']} poses over {info['seconds']:.0f} s at {args.robot_speedup:g}x, odom 20 Hz, "
          f"{info['loop_closures']} loop closures by stamp ({info['false_loop_closures']} false), mode "
          f"{args.robot_mode} ...", end=" ", flush=True)
    run = robot_run.run(sim, args.robot_mode, out_dir / "logs" / "robot", speedup=args.robot_speedup,
                        timeout=args.timeout)
    if not run.finished:
        print(f"did not finish (see {out_dir}/logs/robot)")
        return {"finished": False}
    row = robot_run.scores(run, sim, args.robot_mode)
    print(f"path RMSE {row['path_rmse_m']:.3f} m (as keyframe edges {row['edges_rmse_m']:.3f} m), pose stream "
          f"{row['pose_rmse_m']:.3f} m, map_to_odom * odom - pose {row['map_to_odom_error']:.1e}")
    from msg_adapters.edges import msg_to_pose, msg_to_stamp

    rec = run.recording
    keyframe_times = [msg_to_stamp(m.header.stamp) for m in rec.keyframes]
    tracks = [("ground truth", [pose_xy(sim.truth_at(t)) for t in keyframe_times]),
              ("odom (dead reckoning)", [pose_xy(msg_to_pose(m.pose.pose, 2)) for m in rec.keyframes]),
              (f"map ({args.robot_mode}, RMSE {row['path_rmse_m']:.2f} m)",
               [pose_xy(p) for p in robot_run.poses_of(run).values()])]
    row["plot"] = plot_tracks(tracks, str(out_dir / "demo_robot.png"), title="simulate_robot -> backend_node (odom input)")
    (out_dir / "demo_robot.json").write_text(json.dumps(row, indent=1) + "\n")
    print(f"plot: {row['plot']}")
    return row


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="synthetic_grid", choices=sorted(synthetic.SYNTHETIC_NAMES))
    ap.add_argument("--outliers", type=int, default=100)
    ap.add_argument("--policy", default="random")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--modes", nargs="+", default=DEFAULT_MODES, choices=sorted(MODES))
    ap.add_argument("--output", default="demo_output")
    ap.add_argument("--timeout", type=float, default=120.0, help="s to wait for the node to finish, per mode")
    ap.add_argument("--offline", action="store_true", help="in-process Backend instead of the live node")
    ap.add_argument("--robot-poses", type=int, default=300, help="last stage: poses of the simulated robot's world")
    ap.add_argument("--robot-speedup", type=float, default=20.0, help="last stage: times faster than real time")
    ap.add_argument("--robot-false-rate", type=float, default=0.1, help="last stage: false loop closures per true one")
    ap.add_argument("--robot-mode", default="sc", choices=sorted(MODES))
    ap.add_argument("--no-robot", action="store_true", help="skip the last stage (simulate_robot -> backend_node)")
    ap.add_argument("--robot-only", action="store_true", help="only the last stage")
    args = ap.parse_args(argv)
    out_dir = Path(args.output).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)

    if args.robot_only:
        return 0 if run_robot_stage(args, out_dir).get("finished", True) else 1
    rows, panels, ground_truth = run_offline_modes(args) if args.offline else run_live_modes(args, out_dir)
    how = "offline" if args.offline else "live"
    print(f"\n{args.world} + {args.outliers} {args.policy} outliers (seed {args.seed}), {how}; "
          "precision/recall: positive = rejected, from the accepted/rejected decisions")
    print(format_table(rows))
    (out_dir / f"demo_results_{how}.json").write_text(json.dumps(rows, indent=1) + "\n")
    png = plot_paths(panels, ground_truth, str(out_dir / "demo_paths.png"),
                     title=f"{args.world} + {args.outliers} {args.policy} outliers ({how})") if panels else None
    print(f"\nresults: {out_dir / f'demo_results_{how}.json'}" + (f"\nplot: {png}" if png else ""))
    failed = [r["mode"] for r in rows if "rmse_m" not in r]
    robot_ok = True
    if not args.offline and not args.no_robot:
        robot_ok = run_robot_stage(args, out_dir).get("finished", True)
    return 1 if failed or not robot_ok else 0


if __name__ == "__main__":
    sys.exit(main())
