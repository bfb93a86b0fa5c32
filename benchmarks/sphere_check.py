"""Sphere2500 (3D) + random outliers: each robust mode's RMSE against `gauss` outlier-free (JSON).

Issue #5 asks for `sc`, `mm` and `dcs` within 10 % of `gauss` on the outlier-free Sphere2500
(the same run). Every trial is one `evaluate` run (its JSON record); besides the modes with
outliers this runs `sc` on the outlier-free set too, and solves SC's own optimum there in batch:
with the linear switch, a switch at its optimum for fixed poses is ``s = 1 / (1 + Xi^2 chi2)``, and
the loop closure's cost becomes ``chi2 / (2 (1 + Xi^2 chi2))``, which is GTSAM's Geman-McClure
kernel with ``c = 1 / Xi`` on the whitened residual. Solving that (native factors, Levenberg-
Marquardt, from odometry and from the gauss optimum) tells whether a gap is SC's model or our
incremental solver. Prints one JSON object:

    {"gauss_outlier_free_rmse_m": .., "trials": [{mode, seed, rmse_m, ratio, ...}],
     "sc_outlier_free": {...}, "sc_model_batch": {"from_odometry_rmse_m": .., ...}}

    python benchmarks/sphere_check.py [--outliers 100] [--seeds 1 2 3] [--modes sc mm dcs]
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Dict, List

import gtsam

from robust_backend.datasets.catalogue import load
from robust_backend.core.edges import EdgeKind
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.robust.sc import DEFAULTS as SC_DEFAULTS
from robust_backend.tools import evaluate

DATASET = "sphere2500"


def trial(argv: List[str]) -> List[Dict]:
    """The records of one `evaluate` run on the set (one per mode)."""
    return evaluate.records(["--dataset", DATASET] + argv)


def sc_model_batch(xi: float) -> Dict[str, float]:
    """SC's optimum on the outlier-free set, solved in batch as Geman-McClure (c = 1 / xi) loop
    closures: RMSE and objective from the odometry guess and from the plain least-squares optimum."""
    ds = load(DATASET)
    prior = gtsam.PriorFactorPose3(0, ds.initial[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))

    def graph(robust: bool) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        g.add(prior)
        for e in ds.edges:
            noise = gtsam.noiseModel.Gaussian.Information(e.information)
            if robust and e.kind is EdgeKind.LOOP_CLOSURE:
                noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.GemanMcClure.Create(1.0 / xi), noise)
            g.add(gtsam.BetweenFactorPose3(e.source, e.target, e.measurement, noise))
        return g

    odometry = gtsam.Values()
    for k, pose in ds.initial.items():
        odometry.insert(k, pose)
    solve = lambda g, start: gtsam.LevenbergMarquardtOptimizer(g, start, gtsam.LevenbergMarquardtParams()).optimize()
    score = lambda values: position_rmse({k: values.atPose3(k) for k in ds.ground_truth}, ds.ground_truth)
    plain = solve(graph(False), odometry)
    robust = graph(True)
    from_odometry, from_plain = solve(robust, odometry), solve(robust, plain)
    return {"xi": xi, "least_squares_rmse_m": round(score(plain), 4),
            "from_odometry_rmse_m": round(score(from_odometry), 4), "from_odometry_objective": round(robust.error(from_odometry), 3),
            "from_least_squares_rmse_m": round(score(from_plain), 4), "from_least_squares_objective": round(robust.error(from_plain), 3)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--outliers", type=int, default=100)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--modes", nargs="+", default=["sc", "mm", "dcs"])
    args = p.parse_args(argv)
    clean = trial(["--mode", "gauss", "--mode", "sc"])
    reference = clean[0]["rmse_m"]
    trials = []
    for seed in args.seeds:
        modes = [a for m in args.modes for a in ("--mode", m)]
        for r in trial(modes + ["--outliers", str(args.outliers), "--policy", "random", "--seed", str(seed)]):
            trials.append({"mode": r["mode"], "seed": seed, "outliers": args.outliers, "rmse_m": round(r["rmse_m"], 4),
                           "ratio": round(r["rmse_m"] / reference, 3), "within_10_percent": r["rmse_m"] <= 1.1 * reference,
                           "false_accepted": r["false_accepted"], "true_rejected": r["true_rejected"],
                           "time_s": round(r["time_s"], 1), "max_update_s": round(r["max_update_s"], 2)})
    sc_clean = clean[1]
    print(json.dumps({"dataset": DATASET, "gauss_outlier_free_rmse_m": round(reference, 4), "trials": trials,
                      "sc_outlier_free": {"rmse_m": round(sc_clean["rmse_m"], 4), "ratio": round(sc_clean["rmse_m"] / reference, 3),
                                          "true_rejected": sc_clean["true_rejected"]},
                      "sc_model_batch": sc_model_batch(float(SC_DEFAULTS["sc.xi"]))}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
