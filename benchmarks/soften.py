"""Which kernel `consensus` softens its noisy accepted loop closures with (design step 12): prints JSON.

The mode's end-of-stream step, in batch (GTSAM Levenberg-Marquardt): from the Gaussian optimum of
the odometry and a set of loop closures, those whose chi2 exceeds a threshold get a kernel, three
rounds (the moved estimate puts more beyond), then the same factors from the odometry guess, the
lower objective kept (the Backend's final restart). Three uses:

    python benchmarks/soften.py worlds [--seeds 12]           # grid worlds with honest covariances
    python benchmarks/soften.py real bicocca/0.600 bovisa06   # consensus's accepted set on real sets
    python benchmarks/soften.py clusters bovisa06             # which runs huber_dof's softening moves

``worlds``: synthetic grids whose stated covariance is their noise (honest), with 20 % of the loop
closures 5x noisier (heavy) or off by 3 sd (biased), every loop closure in; the ratio of each
variant's RMSE to the Gaussian optimum's over the seeds (mean, median, max): a kernel that costs on
honest covariances costs every user whose front-end states them right. ``real``: the mean aligned
error of each variant on consensus's own accepted set (Bicocca's 41: ``real bicocca``).
Session 24 (docs/consensus.md, "Softened at the end"): Huber at k = sqrt(dof) kept; session 35 the
bounds scaled by the accepted set's own chi2 ("Bovisa-06's softening cost is one run").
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
MEDIAN_DOF = 2.366  # the chi2 distribution's median at 3 dof
Q95, Q99 = 7.815, 11.34
Threshold = Callable[[np.ndarray], float]  # the Gaussian optimum's loop-closure chi2s -> the bound
huber = lambda t: M.Huber.Create(t ** 0.5)  # noqa: E731
#: name -> (chi2 above which a loop closure is softened, its kernel at that bound). The *_mean and
#: *_median ones scale the bound by the accepted set's own chi2 per dof when above 1 (front-ends
#: that state their loop closures optimistic: a true one then shows chi2 ~ dof x that scale).
VARIANTS: Dict[str, Tuple[Threshold, Callable[[float], object]]] = {
    "huber_dof": (lambda c: DOF, huber),  # the kept one
    "huber_q95": (lambda c: Q95, huber),
    "huber_q99": (lambda c: Q99, huber),
    "dcs_dof": (lambda c: DOF, lambda t: M.DCS.Create(t)),
    "dcs_q99": (lambda c: Q99, lambda t: M.DCS.Create(t)),
    "cauchy_dof": (lambda c: DOF, lambda t: M.Cauchy.Create(t ** 0.5)),
    "huber_dof_mean": (lambda c: DOF * max(1.0, float(np.mean(c)) / DOF), huber),
    "huber_dof_median": (lambda c: DOF * max(1.0, float(np.median(c)) / MEDIAN_DOF), huber),
    "huber_q95_median": (lambda c: Q95 * max(1.0, float(np.median(c)) / MEDIAN_DOF), huber),
}
ROUNDS = 3


def _graph(odometry: Sequence[Edge], loops: Sequence[Edge], soft: Set[int], kernel: object) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(pose_key(odometry[0].source), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    for k, e in enumerate(list(odometry) + list(loops)):
        noise = gtsam.noiseModel.Gaussian.Information(np.asarray(e.information, dtype=float))
        if k - len(odometry) in soft:
            noise = gtsam.noiseModel.Robust.Create(kernel, noise)
        graph.add(gtsam.BetweenFactorPose2(pose_key(e.source), pose_key(e.target), e.measurement, noise))
    return graph


def _whitened(values: gtsam.Values, e: Edge) -> np.ndarray:
    """The loop closure's residual at ``values`` in units of its stated sd (L^T r, information = L L^T)."""
    predicted = values.atPose2(pose_key(e.source)).between(values.atPose2(pose_key(e.target)))
    r = gtsam.Pose2.Logmap(e.measurement.between(predicted))
    return np.linalg.cholesky(np.asarray(e.information, dtype=float)).T @ r


def _chi2(values: gtsam.Values, e: Edge) -> float:
    return float(np.sum(_whitened(values, e) ** 2))


def _solve(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values) -> gtsam.Values:
    return gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()


def _gaussian(odometry: Sequence[Edge], loops: Sequence[Edge]) -> Tuple[gtsam.Values, gtsam.Values]:
    """The odometry guess (composed along it) and the Gaussian optimum of odometry + ``loops``."""
    guess = batch_problem(list(odometry), 2, BackendSettings().prior_sigma)[1]
    return guess, _solve(_graph(odometry, loops, set(), None), guess)


def softened(odometry: Sequence[Edge], loops: Sequence[Edge]) -> Dict[str, gtsam.Values]:
    """The Gaussian optimum ("gauss") and each variant's (rounds from it; the odometry start kept
    when its objective is lower, as the Backend's final restart)."""
    guess, base = _gaussian(odometry, loops)
    chi2 = np.array([_chi2(base, e) for e in loops])
    out = {"gauss": base}
    for name, (bound, kernel) in VARIANTS.items():
        threshold = bound(chi2)
        out[name] = _soften_from(odometry, loops, base, guess, threshold, kernel(threshold))[0]
    return out


def _soften_from(odometry: Sequence[Edge], loops: Sequence[Edge], base: gtsam.Values, guess: gtsam.Values,
                 threshold: float, kernel: object, keep: Set[int] = frozenset()) -> Tuple[gtsam.Values, Set[int]]:
    """ROUNDS of softening from ``base`` (those in ``keep`` stay Gaussian), then the odometry start
    if its objective is lower; the estimate and the softened set."""
    values, soft = base, set()
    for _ in range(ROUNDS):
        soft |= {k for k, e in enumerate(loops) if _chi2(values, e) > threshold} - set(keep)
        graph = _graph(odometry, loops, soft, kernel)
        values = _solve(graph, values)
    restart = _solve(graph, guess)
    return (restart if graph.error(restart) < graph.error(values) else values), soft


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


def _accepted(name: str):
    """consensus (softening off) on a real set: its stream, odometry, accepted loop closures, keyframes."""
    trial = dataset_input(load_dataset(name), 0, "random", 0, 10)
    run = run_stream(trial.stream, "consensus", BackendSettings(dim=2), {"consensus.soften": False})
    odometry = [e for e in trial.stream.edges if e.kind is EdgeKind.ODOMETRY]
    loops = [e for e in trial.stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    chosen = [loops[k] for k, a in sorted(run.accepted.items()) if a]
    keyframes = [odometry[0].source] + [e.target for e in odometry]
    return trial, odometry, chosen, keyframes


def real(names: List[str]) -> Dict:
    rows = []
    for name in names:
        trial, odometry, chosen, keyframes = _accepted(name)
        solved = softened(odometry, chosen)
        rows.append({"set": name, "accepted": len(chosen), **{
            v: round(ate_statistics(poses_of(x, keyframes, 2), trial.ground_truth)["mean_m"], 3) for v, x in solved.items()}})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)  # progress: one set is ~1 min
    mean = {v: round(float(np.mean([r[v] for r in rows])), 3) for v in ["gauss"] + list(VARIANTS)}
    return {"sets": rows, "mean": mean}


def _clusters(loops: Sequence[Edge], reach: int = 60) -> List[List[int]]:
    """Loop closures, by their newer keyframe, grouped into runs: a member within ``reach`` keyframes
    of an earlier member at both ends."""
    clusters: List[List[int]] = []
    for k in sorted(range(len(loops)), key=lambda k: loops[k].newer):
        near = lambda m: abs(loops[m].older - loops[k].older) <= reach and abs(loops[m].newer - loops[k].newer) <= reach  # noqa: E731
        home = next((c for c in clusters if any(near(m) for m in c)), None)
        if home is None:
            clusters.append([k])
        else:
            home.append(k)
    return clusters


def clusters(name: str) -> Dict:
    """Where huber_dof's softening gains or costs on a real set: per run of consensus's accepted loop
    closures, the mean aligned error with that run alone left Gaussian, and its members' chi2 and
    mean whitened residual at the Gaussian optimum."""
    trial, odometry, chosen, keyframes = _accepted(name)
    ate = lambda v: ate_statistics(poses_of(v, keyframes, 2), trial.ground_truth)["mean_m"]  # noqa: E731
    guess, base = _gaussian(odometry, chosen)
    whitened = [_whitened(base, e) for e in chosen]  # at the Gaussian optimum
    kernel = huber(DOF)
    soft_all, soft = _soften_from(odometry, chosen, base, guess, DOF, kernel)
    rows = []
    for members in _clusters(chosen):
        if not soft & set(members):
            continue
        kept = _soften_from(odometry, chosen, base, guess, DOF, kernel, keep=set(members))[0]
        w = np.array([whitened[m] for m in members])
        chi2 = np.sum(w ** 2, axis=1)
        rows.append({"older": [min(chosen[m].older for m in members), max(chosen[m].older for m in members)],
                     "newer": [min(chosen[m].newer for m in members), max(chosen[m].newer for m in members)],
                     "members": len(members), "softened": len(soft & set(members)),
                     "max_chi2_gaussian": round(float(chi2.max()), 1), "mean_chi2_gaussian": round(float(chi2.mean()), 1),
                     # near 0 when the members disagree among themselves, not pull one way together
                     "mean_whitened_residual": [round(float(x), 2) for x in w.mean(axis=0)],
                     "ate_mean_m_left_gaussian": round(ate(kept), 3)})
    return {"set": name, "accepted": len(chosen), "gauss": round(ate(base), 3), "huber_dof": round(ate(soft_all), 3),
            "softened": len(soft), "runs": rows}


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    w = sub.add_parser("worlds", help="grid worlds with honest covariances")
    w.add_argument("--seeds", type=int, default=12)
    r = sub.add_parser("real", help="consensus's accepted set on real 2D sets with ground truth")
    r.add_argument("sets", nargs="+", help="e.g. bicocca/0.600 bovisa06; 'bicocca' = its 41 variants")
    c = sub.add_parser("clusters", help="per run of accepted loop closures, the error with it left Gaussian")
    c.add_argument("set", help="e.g. bovisa06")
    args = p.parse_args(argv)
    if args.what == "worlds":
        print(json.dumps(worlds(args.seeds), indent=1))
        return 0
    if args.what == "clusters":
        print(json.dumps(clusters(args.set), indent=1))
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
