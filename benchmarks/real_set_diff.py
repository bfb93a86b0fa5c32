"""Where two modes' decisions differ on a real set, which loop closures decide its error: prints JSON.

Runs both modes on the set (2D, ground truth aligned), then solves the odometry plus each mode's
accepted loop closures in batch (GTSAM Levenberg-Marquardt, the stated covariances) and, for each
loop closure only one of them accepted, the same with that one toggled: its effect on the mean
aligned error of either set. Session 19 found Bicocca 0.500's whole gap (consensus 2.52 m, rrr
0.92) in one loop closure this way.

    python benchmarks/real_set_diff.py bicocca/0.500 [--modes consensus rrr]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Set

import gtsam

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convergence import batch_problem, poses_of  # noqa: E402  (the Backend's factors, in batch)

from robust_backend.core.edges import EdgeKind  # noqa: E402
from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.evaluation.metrics import ate_statistics  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.evaluation.sources import TrialInput, dataset_input, load_dataset  # noqa: E402


def batch_ate(trial: TrialInput, chosen: Set[int]) -> float:
    """Mean aligned error of the batch LM optimum of the odometry and the loop closures ``chosen``
    (stream loop-closure ordinals), with the Backend's factors (convergence.batch_problem)."""
    odometry = [e for e in trial.stream.edges if e.kind is EdgeKind.ODOMETRY]
    loops = [e for e in trial.stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    graph, start = batch_problem(odometry + [loops[k] for k in sorted(chosen)], 2, BackendSettings().prior_sigma)
    optimum = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
    keyframes = [odometry[0].source] + [e.target for e in odometry]
    return ate_statistics(poses_of(optimum, keyframes, 2), trial.ground_truth)["mean_m"]


def compare(name: str, modes: List[str]) -> Dict:
    trial = dataset_input(load_dataset(name), 0, "random", 0, 10)
    if trial.dim != 2 or not trial.ground_truth:
        raise SystemExit(f"{name}: a 2D set with ground truth is needed")
    loops = [e for e in trial.stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    accepted = {}
    out: Dict = {"set": name, "loop_closures": len(loops), "modes": {}}
    for mode in modes:
        run = run_stream(trial.stream, mode, BackendSettings(dim=2), ground_truth=trial.ground_truth, align=True)
        accepted[mode] = {k for k, a in run.accepted.items() if a}
        out["modes"][mode] = {"accepted": len(accepted[mode]), "ate_mean_m": round(run.result.ate_mean_m, 3),
                              "batch_ate_mean_m": round(batch_ate(trial, accepted[mode]), 3)}
    a, b = (accepted[m] for m in modes)
    out["differ"] = [{"ordinal": k, "ends": [loops[k].source, loops[k].target], "accepted_by": modes[0] if k in a else modes[1],
                      f"{modes[0]}_toggled": round(batch_ate(trial, a ^ {k}), 3),
                      f"{modes[1]}_toggled": round(batch_ate(trial, b ^ {k}), 3)} for k in sorted(a ^ b)]
    return out


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("set", help="a real 2D set with ground truth, e.g. bicocca/0.500, bovisa04")
    p.add_argument("--modes", nargs=2, default=["consensus", "rrr"])
    args = p.parse_args(argv)
    print(json.dumps(compare(args.set, args.modes), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
