"""The accepted set tested as a whole at the end (RRR's cluster test), in batch, on real sets: prints JSON.

A design tried for `consensus` on Bovisa (session 25, docs/consensus.md "The accepted set as a
whole"), not kept. Runs consensus on the set, clusters its accepted loop closures (consecutive
ones whose ends are both within ``--gap`` keyframes of the last one's), solves the odometry and
them in batch (GTSAM Levenberg-Marquardt, the stated covariances), and drops the cluster whose
chi2 at that optimum is furthest beyond the ``--quantile`` bound of its degrees of freedom, again
until none is beyond. ``--guard`` keeps a cluster instead: ``loose`` where the map without it knows
its first loop closure's relative position only to more than ``--loose`` metres, ``innovation``
where its members' median chi2 against the map without it (their innovation) is within the bound.
Each row: the mean aligned error at the start and at the end, and every dropped or kept cluster.

    python benchmarks/accepted_set_test.py bovisa04 bovisa06 bicocca/0.225 [--quantile 0.999]
           [--guard none|loose|innovation] [--loose 1.0] [--gap 10]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Sequence, Tuple

import gtsam
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convergence import batch_problem, poses_of  # noqa: E402  (the Backend's factors, in batch)

from robust_backend.core.edges import Edge, EdgeKind  # noqa: E402
from robust_backend.core.graph import BackendSettings  # noqa: E402
from robust_backend.evaluation.metrics import ate_statistics  # noqa: E402
from robust_backend.evaluation.run import run_stream  # noqa: E402
from robust_backend.evaluation.sources import dataset_input, load_dataset  # noqa: E402
from robust_backend.robust.base import pose_key  # noqa: E402
from robust_backend.robust.chi2 import chi2_quantile  # noqa: E402


class Problem:
    """A real set's odometry and loop closures, solved in batch for a chosen subset."""

    def __init__(self, name: str) -> None:
        self.trial = dataset_input(load_dataset(name), 0, "random", 0, 10)
        edges = self.trial.stream.edges
        self.odometry = [e for e in edges if e.kind is EdgeKind.ODOMETRY]
        self.loops = [e for e in edges if e.kind is EdgeKind.LOOP_CLOSURE]
        self.keyframes = [self.odometry[0].source] + [e.target for e in self.odometry]

    def solve(self, chosen: Sequence[int]) -> Tuple[gtsam.NonlinearFactorGraph, gtsam.Values, Dict[int, float], float]:
        """Batch optimum of the odometry and ``chosen``: graph, values, each one's chi2, mean aligned error."""
        graph, start = batch_problem(self.odometry + [self.loops[k] for k in chosen], 2, BackendSettings().prior_sigma)
        values = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
        first = graph.size() - len(chosen)
        chi2 = {k: 2.0 * graph.at(first + i).error(values) for i, k in enumerate(chosen)}
        ate = ate_statistics(poses_of(values, self.keyframes, 2), self.trial.ground_truth)["mean_m"]
        return graph, values, chi2, ate


def clusters(loops: Sequence[Edge], chosen: Sequence[int], gap: int) -> List[List[int]]:
    """Consecutive loop closures whose ends are both within ``gap`` keyframes of the previous one's."""
    out: List[List[int]] = []
    for k in chosen:
        e = loops[k]
        if out:
            last = loops[out[-1][-1]]
            if abs(e.source - last.source) <= gap and abs(e.target - last.target) <= gap:
                out[-1].append(k)
                continue
        out.append([k])
    return out


def map_without(problem: Problem, rest: Sequence[int], members: Sequence[int]) -> Tuple[float, float]:
    """The map of ``rest`` at ``members``: the translation sd (m) of the first one's relative pose,
    and the members' median innovation chi2 (residual against that map, its covariance added)."""
    graph, values, _, _ = problem.solve(rest)
    marginals = gtsam.Marginals(graph, values)
    sds, chi2 = [], []
    for k in members:
        e = problem.loops[k]
        a, b = pose_key(e.source), pose_key(e.target)
        joint = marginals.jointMarginalCovariance(gtsam.KeyVector([a, b]))
        relative = values.atPose2(a).between(values.atPose2(b))
        to_b = np.hstack([-relative.inverse().AdjointMap(), np.eye(3)])
        block = np.block([[joint.at(a, a), joint.at(a, b)], [joint.at(b, a), joint.at(b, b)]])
        covariance = to_b @ block @ to_b.T
        sds.append(float(np.sqrt(covariance[0, 0] + covariance[1, 1])))
        error = gtsam.Pose2.Logmap(e.measurement.between(relative))
        chi2.append(float(error @ np.linalg.solve(np.linalg.inv(np.asarray(e.information)) + covariance, error)))
    return sds[0], float(np.median(chi2))


def run(name: str, quantile: float, guard: str, loose: float, gap: int) -> Dict:
    problem = Problem(name)
    out = run_stream(problem.trial.stream, "consensus", BackendSettings(dim=2))
    chosen = sorted(k for k, a in out.accepted.items() if a)
    path, events, kept = [], [], set()
    while chosen:
        _, _, chi2, ate = problem.solve(chosen)
        path.append([len(chosen), round(ate, 3)])
        beyond = [(sum(chi2[k] for k in c) - chi2_quantile(quantile, 3 * len(c)), c)
                  for c in clusters(problem.loops, chosen, gap) if c[0] not in kept]
        beyond = [b for b in beyond if b[0] > 0]
        if not beyond:
            break
        excess, worst = max(beyond, key=lambda b: b[0])
        rest = [k for k in chosen if k not in worst]
        event = {"cluster": [problem.loops[worst[0]].source, problem.loops[worst[0]].target], "members": len(worst),
                 "chi2_beyond": round(excess, 1)}
        keep = False
        if guard != "none":
            sd, innovation = map_without(problem, rest, worst)
            event.update(map_sd_m=round(sd, 2), innovation_median=round(innovation, 1))
            keep = sd > loose if guard == "loose" else innovation <= chi2_quantile(quantile, 3)
        event["dropped"] = not keep
        events.append(event)
        if keep:
            kept.add(worst[0])
        else:
            chosen = rest
    return {"set": name, "quantile": quantile, "guard": guard, "start": path[0], "end": path[-1],
            "path": path, "clusters": events}


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sets", nargs="+")
    p.add_argument("--quantile", type=float, default=0.999)
    p.add_argument("--guard", choices=("none", "loose", "innovation"), default="none")
    p.add_argument("--loose", type=float, default=1.0, help="metres (--guard loose)")
    p.add_argument("--gap", type=int, default=10)
    a = p.parse_args(argv)
    rows = []
    for name in a.sets:
        rows.append(run(name, a.quantile, a.guard, a.loose, a.gap))
        print(f"{name}: {rows[-1]['start']} -> {rows[-1]['end']}", file=sys.stderr, flush=True)
    print(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
