"""Which kernel `consensus` softens its noisy accepted loop closures with (design step 12): prints JSON.

The mode's end-of-stream step, in batch (GTSAM Levenberg-Marquardt): from the Gaussian optimum of
the odometry and a set of loop closures, those whose chi2 exceeds a threshold get a kernel, three
rounds (the moved estimate puts more beyond), then the same factors from the odometry guess, the
lower objective kept (the Backend's final restart). Two uses:

    python benchmarks/soften.py worlds [--seeds 12]           # grid worlds with honest covariances
    python benchmarks/soften.py real bicocca/0.600 bovisa06   # consensus's accepted set on real sets

``worlds``: synthetic grids whose stated covariance is their noise (honest), with 20 % of the loop
closures 5x noisier (heavy) or off by 3 sd (biased), every loop closure in; the ratio of each
variant's RMSE to the Gaussian optimum's over the seeds (mean, median, max): a kernel that costs on
honest covariances costs every user whose front-end states them right. ``real``: the mean aligned
error of each variant on consensus's own accepted set (Bicocca's 41: ``real bicocca``).
Session 24 (docs/consensus.md, "Softened at the end"): Huber at k = sqrt(dof) kept.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Callable, Dict, List, Sequence, Set, Tuple

import gtsam
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convergence import batch_problem, poses_of  # noqa: E402

from robust_backend.core.edges import Edge, EdgeKind  # noqa: E402
from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.datasets import synthetic  # noqa: E402
from robust_backend.datasets.catalogue import BICOCCA_VARIANTS  # noqa: E402
from robust_backend.evaluation.metrics import ate_statistics, position_rmse  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.evaluation.sources import dataset_input, load_dataset  # noqa: E402
from robust_backend.robust.base import pose_key  # noqa: E402

M = gtsam.noiseModel.mEstimator
DOF = 3.0  # SE(2)
#: name -> (chi2 above which a loop closure is softened, its kernel)
VARIANTS: Dict[str, Tuple[float, Callable[[], object]]] = {
    "huber_dof": (DOF, lambda: M.Huber.Create(DOF ** 0.5)),  # the kept one
    "huber_q95": (7.815, lambda: M.Huber.Create(7.815 ** 0.5)),
    "huber_q99": (11.34, lambda: M.Huber.Create(11.34 ** 0.5)),
    "dcs_dof": (DOF, lambda: M.DCS.Create(DOF)),
    "dcs_q99": (11.34, lambda: M.DCS.Create(11.34)),
    "cauchy_dof": (DOF, lambda: M.Cauchy.Create(DOF ** 0.5)),
}
ROUNDS = 3


def _graph(odometry: Sequence[Edge], loops: Sequence[Edge], soft: Set[int], kernel) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(pose_key(odometry[0].source), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    for k, e in enumerate(list(odometry) + list(loops)):
        noise = gtsam.noiseModel.Gaussian.Information(np.asarray(e.information, dtype=float))
        if k - len(odometry) in soft:
            noise = gtsam.noiseModel.Robust.Create(kernel(), noise)
        graph.add(gtsam.BetweenFactorPose2(pose_key(e.source), pose_key(e.target), e.measurement, noise))
    return graph


def _chi2(values: gtsam.Values, e: Edge) -> float:
    predicted = values.atPose2(pose_key(e.source)).between(values.atPose2(pose_key(e.target)))
    r = gtsam.Pose2.Logmap(e.measurement.between(predicted))
    return float(r @ np.asarray(e.information, dtype=float) @ r)


def softened(odometry: Sequence[Edge], loops: Sequence[Edge]) -> Dict[str, gtsam.Values]:
    """The Gaussian optimum ("gauss") and each variant's (rounds from it; the odometry start kept
    when its objective is lower, as the Backend's final restart)."""
    guess = batch_problem(list(odometry), 2, BackendSettings().prior_sigma)[1]  # composed along odometry
    solve = lambda g, start: gtsam.LevenbergMarquardtOptimizer(g, start).optimize()  # noqa: E731
    base = solve(_graph(odometry, loops, set(), None), guess)
    out = {"gauss": base}
    for name, (threshold, kernel) in VARIANTS.items():
        values, soft = base, set()
        for _ in range(ROUNDS):
            soft |= {k for k, e in enumerate(loops) if _chi2(values, e) > threshold}
            graph = _graph(odometry, loops, soft, kernel)
            values = solve(graph, values)
        restart = solve(graph, guess)
        out[name] = restart if graph.error(restart) < graph.error(values) else values
    return out


def worlds(seeds: int) -> Dict:
    out: Dict = {}
    for kind in ("honest", "heavy", "biased"):
        ratios: Dict[str, List[float]] = {name: [] for name in VARIANTS}
        for seed in range(seeds):
            world = synthetic.honest_grid_world(seed, "none" if kind == "honest" else kind)
            odometry = [e for e in world.edges if e.kind is EdgeKind.ODOMETRY]
            loops = [e for e in world.edges if e.kind is EdgeKind.LOOP_CLOSURE]
            solved = softened(odometry, loops)
            rmse = {name: position_rmse(poses_of(v, world.ground_truth, 2), world.ground_truth) for name, v in solved.items()}
            for name in VARIANTS:
                ratios[name].append(rmse[name] / rmse["gauss"])
        out[kind] = {name: {"mean": round(float(np.mean(r)), 3), "median": round(float(np.median(r)), 3),
                            "max": round(float(np.max(r)), 3)} for name, r in ratios.items()}
    return {"seeds": seeds, "rmse_over_gaussian": out}


def real(names: List[str]) -> Dict:
    rows = []
    for name in names:
        trial = dataset_input(load_dataset(name), 0, "random", 0, 10)
        run = run_stream(trial.stream, "consensus", BackendSettings(dim=2), {"consensus.soften": False})
        odometry = [e for e in trial.stream.edges if e.kind is EdgeKind.ODOMETRY]
        loops = [e for e in trial.stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
        chosen = [loops[k] for k, a in sorted(run.accepted.items()) if a]
        keyframes = [odometry[0].source] + [e.target for e in odometry]
        solved = softened(odometry, chosen)
        rows.append({"set": name, "accepted": len(chosen), **{
            v: round(ate_statistics(poses_of(x, keyframes, 2), trial.ground_truth)["mean_m"], 3) for v, x in solved.items()}})
    mean = {v: round(float(np.mean([r[v] for r in rows])), 3) for v in ["gauss"] + list(VARIANTS)}
    return {"sets": rows, "mean": mean}


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    w = sub.add_parser("worlds", help="grid worlds with honest covariances")
    w.add_argument("--seeds", type=int, default=12)
    r = sub.add_parser("real", help="consensus's accepted set on real 2D sets with ground truth")
    r.add_argument("sets", nargs="+", help="e.g. bicocca/0.600 bovisa06; 'bicocca' = its 41 variants")
    args = p.parse_args(argv)
    if args.what == "worlds":
        print(json.dumps(worlds(args.seeds), indent=1))
        return 0
    names: List[str] = []
    for name in args.sets:
        if name == "bicocca":
            names += [f"bicocca/{v}" for v in BICOCCA_VARIANTS]
        else:
            names.append(name)
    print(json.dumps(real(names), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
