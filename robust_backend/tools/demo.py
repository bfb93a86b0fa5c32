"""`make demo`: the main job end to end on the embedded synthetic grid world.

Generates the world, injects false loop closures, runs every robust mode through the
incremental back-end, prints a results table and writes a PNG of the optimized paths against
ground truth with the accepted / rejected loop closures drawn.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import List

from ..datasets import synthetic
from ..datasets.outliers import inject
from ..datasets.stream import robot_stream
from ..evaluation.plots import plot_paths
from ..evaluation.run import run_stream
from ..graph import BackendSettings
from ..robust import MODES
from .evaluate import _progress, print_table


def main(argv: List[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="demo", description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="synthetic_grid", choices=sorted(synthetic.SYNTHETIC_NAMES))
    ap.add_argument("--outliers", type=int, default=100)
    ap.add_argument("--policy", default="random")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--modes", nargs="+", default=[m for m in ("gauss", "sc", "mm", "dcs", "rrr") if m in MODES])
    ap.add_argument("--output", default="demo_output")
    args = ap.parse_args(argv)
    os.makedirs(args.output, exist_ok=True)

    world = inject(synthetic.generate(args.world, seed=0), args.outliers, policy=args.policy, seed=args.seed)
    stream = robot_stream(world)
    print(f"{args.world}: {world.num_poses} poses, {len(world.loop_closures)} loop closures "
          f"({args.outliers} false, policy {args.policy}, seed {args.seed})")
    results, panels = [], []
    for mode in args.modes:
        out = run_stream(stream, mode, BackendSettings(dim=world.dim), ground_truth=world.ground_truth,
                         label={"dataset": args.world, "outliers": args.outliers, "policy": args.policy, "seed": args.seed},
                         progress=_progress(mode, quiet=False))
        results.append(out.result.to_dict())
        closures = [(lc.edge.source, lc.edge.target, out.backend.decisions[i].accepted)
                    for i, lc in out.backend.loop_closures.items()]
        panels.append((f"{mode}: RMSE {out.result.rmse_m:.2f} m", out.poses, closures))
    print()
    print_table(results)
    png = plot_paths(panels, world.ground_truth, os.path.join(args.output, "demo_paths.png"),
                     title=f"{args.world} + {args.outliers} {args.policy} outliers")
    print(f"\nplot: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
