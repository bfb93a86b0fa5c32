"""How many injected false loop closures agree with the ground truth (no back-end can reject them; JSON).

A local outlier joins two poses a few steps apart; its measurement (the paper's exact identity,
Vertigo's ``-p``, by default; or a small random transform with ``--no-perfect``) now and then lands
near the true relative pose, e.g. where the robot turned on the spot or came back. Such an edge is "false" by construction but
consistent with the map, so accepting it costs nothing and every robust mode accepts it: it
caps the recall any method can reach. For each trial (policy x outlier count x seed) this counts
the injected edges whose chi2 against the ground truth, ``r^T Omega r`` with
``r = Log(T_gt^-1 z)``, is below the 95 % bound of the edge's degrees of freedom, and below
Max-Mixtures' switching point (the chi2 where the null component wins, with ``mm.scale`` 1e-12 and
``mm.weight`` 0.01). Prints one JSON object:

    python benchmarks/outlier_consistency.py [--dataset manhattan] [--outliers 100 1000] [--no-perfect]
                                             [--policies random local group localgroup] [--seeds 1 2 3]
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Dict, List

from robust_backend.datasets.catalogue import load
from robust_backend.datasets.outliers import inject
from robust_backend.core.edges import tangent_dim
from robust_backend.evaluation.consistency import outlier_chi2
from robust_backend.robust.mm import DEFAULTS as MM_DEFAULTS, inlier_chi2_bound
from robust_backend.robust.chi2 import chi2_quantile


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="manhattan")
    p.add_argument("--outliers", type=int, nargs="+", default=[100, 1000])
    p.add_argument("--policies", nargs="+", default=["random", "local", "group", "localgroup"])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--no-perfect", action="store_true",
                   help="random outlier measurements (Vertigo's default) instead of the paper's exact identities")
    args = p.parse_args(argv)
    base = load(args.dataset)
    if not base.ground_truth:
        print(f"{args.dataset} has no ground truth", file=sys.stderr)
        return 2
    dof = tangent_dim(base.dim)
    bound = chi2_quantile(0.95, dof)
    mm_bound = inlier_chi2_bound(MM_DEFAULTS["mm.weight"], MM_DEFAULTS["mm.scale"], dof)  # what MM itself uses
    trials: List[Dict[str, object]] = []
    for policy in args.policies:
        for count in args.outliers:
            for seed in args.seeds:
                chi2 = outlier_chi2(inject(base, count, policy, perfect=not args.no_perfect, seed=seed))
                within = int((chi2 < bound).sum())
                trials.append({"policy": policy, "outliers": count, "seed": seed, "within_95": within,
                               "within_mm_switch": int((chi2 < mm_bound).sum()),
                               "best_recall": round(1.0 - within / count, 4) if count else None})
    print(json.dumps({"dataset": args.dataset, "perfect": not args.no_perfect, "dof": dof, "chi2_95": round(bound, 3),
                      "mm_switch_chi2": round(mm_bound, 3), "trials": trials}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
