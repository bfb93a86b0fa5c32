"""How far a 2D set's stated covariances are from its noise, odometry and loop closures apart: prints JSON.

Runs a mode on the set, solves the odometry plus the loop closures it accepted in batch (GTSAM
Levenberg-Marquardt), and estimates one variance factor per kind of edge (Helmert's variance
components): the kind's chi2 at the optimum over its redundancy, sum of (3 - tr(A S A^T)) over its
factors (A the whitened Jacobian, S the joint marginal of the factor's two poses). 1 means the stated
covariances are the noise; `consensus` scales all its tests by one factor of the whole graph
(docs/consensus.md, step 7), which this splits.

    python benchmarks/variance_components.py SET [SET ...] [--mode gauss]

Session 19: Manhattan 0.023 / 0.024 (odometry / loop closures, gauss outlier-free), Intel 0.27 / 0.17,
MIT Killian 14.8 / 2.8, Bicocca 0.500 1.05 / 1.02, Bovisa-04 (rrr's set) 1.06 / 2.07.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List

import gtsam
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convergence import batch_problem  # noqa: E402  (the Backend's factors, in batch)

from robust_backend.core.edges import EdgeKind  # noqa: E402
from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.evaluation.sources import dataset_input, load_dataset  # noqa: E402
from robust_backend.robust.base import pose_key  # noqa: E402


def components(name: str, mode: str) -> Dict:
    trial = dataset_input(load_dataset(name), 0, "random", 0, 10)
    if trial.dim != 2:
        raise SystemExit(f"{name}: 2D sets only")
    run = run_stream(trial.stream, mode, BackendSettings(dim=2))
    loops = [e for e in trial.stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    odometry = [e for e in trial.stream.edges if e.kind is EdgeKind.ODOMETRY]
    kinds = {"odometry": odometry, "loop_closures": [loops[k] for k, a in sorted(run.accepted.items()) if a]}
    edges = kinds["odometry"] + kinds["loop_closures"]
    graph, values = batch_problem(edges, 2, BackendSettings().prior_sigma)  # factor 0: the prior
    n = len(odometry)
    factors = {"odometry": [(graph.at(1 + i), e) for i, e in enumerate(edges[:n])],
               "loop_closures": [(graph.at(1 + n + i), e) for i, e in enumerate(edges[n:])]}
    optimum = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    marginals = gtsam.Marginals(graph, optimum)
    out: Dict = {"set": name, "mode": mode, "accepted": len(kinds["loop_closures"]), "components": {}}
    for kind, pairs in factors.items():
        chi2 = redundancy = 0.0
        for f, e in pairs:
            chi2 += 2.0 * f.error(optimum)
            keys = gtsam.KeyVector([pose_key(e.source), pose_key(e.target)])
            joint = marginals.jointMarginalCovariance(keys)
            s = np.block([[joint.at(keys[0], keys[0]), joint.at(keys[0], keys[1])],
                          [joint.at(keys[1], keys[0]), joint.at(keys[1], keys[1])]])
            a = f.linearize(optimum).jacobian()[0]  # whitened, [A_source A_target]
            redundancy += 3.0 - float(np.trace(a @ s @ a.T))
        out["components"][kind] = {"factors": len(pairs), "chi2": round(chi2, 1), "redundancy": round(redundancy, 1),
                                   "variance_factor": round(chi2 / redundancy, 3) if redundancy > 0 else None}
    return out


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sets", nargs="+")
    p.add_argument("--mode", default="gauss", help="the mode whose accepted loop closures are in the graph")
    args = p.parse_args(argv)
    print(json.dumps([components(name, args.mode) for name in args.sets], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
