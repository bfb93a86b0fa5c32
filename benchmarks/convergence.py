"""`gauss` on every outlier-free set against batch LM on the same graph: RMSE, objectives, times (JSON).

For each set (a catalogue name or a g2o / TORO / iSAM file): the stream `evaluate` feeds the
back-end (through the message encoding), run through a Backend in `gauss` with the default
settings; and the same factors solved in batch by GTSAM's Levenberg-Marquardt from the odometry
guess (poses composed along odometry from the first, which the back-end anchors at the origin with
a prior of sigma BackendSettings.prior_sigma: the batch graph has that prior too, so both are in
the same frame and the RMSE needs no alignment). "The same factors": the edges the back-end took
(``refused``: the edges it did not, by reason: an exact duplicate (Intel, CSAIL), and every edge
past a gap in the odometry chain (ais2klinik, cubicle: ``poses`` < ``file_poses``)). The objective is the graph's error (GTSAM's
0.5 * sum of squared whitened residuals) at each estimate. LM from odometry can stop in a local
minimum the incremental order of arrival avoids (MIT Killian: 385.12, where `gauss` ends at
20.60); so LM is also started at `gauss`'s estimate (``lm_from_gauss``): when that keeps the
lower objective, the batch "optimum" is the local minimum, not `gauss` (``lm_local_minimum``;
``converged``: within 1 cm of LM from odometry, or of LM from `gauss` when that is the lower
minimum). Prints one JSON object:

    {"settings": {...}, "results": [{"name": .., "poses": .., "rmse_m": .., "within_1cm": .., "converged": ..,
      "gauss": {"objective": .., "time_s": .., "faults": ..}, "lm": {"objective": .., "time_s": ..,
      "iterations": ..}, "lm_from_gauss": {"objective": .., "rmse_m": ..}}, ...]}

    python benchmarks/convergence.py [--datasets manhattan city10000 path/to/MIT.g2o ...] [--data DIR]
                                     [--optimum-out DIR]

``--optimum-out DIR`` writes each batch optimum as ``DIR/<name>.g2o`` (vertices only), a ground
truth for ``evaluate --dataset FILE --ground-truth DIR/<name>.g2o``: a robust mode's RMSE against
the outlier-free optimum when the set has no ground truth (CSAIL + 1000 outliers, issue 20).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from typing import Dict, List

import gtsam

from robust_backend.core.edges import EdgeKind, tangent_dim
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import dataset_input, load_dataset
from robust_backend.core.graph import BackendSettings
from robust_backend.robust.base import between_factor, gaussian_noise, pose_key, prior_factor

#: Every outlier-free set in the shared datasets, by catalogue name (the iSAM copies of Manhattan,
#: City10000 and Sphere2500 hold the same measurements in another order: another stream). Left
#: out: Bicocca, Bovisa, New College (their place recognition's false loop closures).
OUTLIER_FREE = ("manhattan", "manhattan_g2o", "manhattan/isam", "manhattan/sesync", "city10000", "city10000/isam",
                "ring", "ringcity", "intel", "intel/sesync", "csail", "mit", "garage", "sphere2500", "sphere2500/isam",
                "sphere400", "torus", "torus/sesync", "ais2klinik", "cubicle", "grid3d_small", "grid3d_small/tiny",
                "sphere_bignoise")

#: Below this RMSE (m) between `gauss` and the batch solve, `gauss` converged.
TOLERANCE = 0.01


def _lm_params() -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(1e-10)
    p.setMaxIterations(1000)
    return p


def batch_problem(edges, dim: int, prior_sigma: float):
    """The back-end's factors for ``edges`` (every loop closure in, as `gauss`) and the odometry guess."""
    graph = gtsam.NonlinearFactorGraph()
    identity = gtsam.Pose2() if dim == 2 else gtsam.Pose3()
    odometry = [e for e in edges if e.kind is EdgeKind.ODOMETRY]
    first = odometry[0].source
    graph.add(prior_factor(pose_key(first), identity, gtsam.noiseModel.Isotropic.Sigma(tangent_dim(dim), prior_sigma)))
    for e in edges:
        graph.add(between_factor(e, gaussian_noise(e.information), pose_key(e.source), pose_key(e.target)))
    guess = {first: identity}
    for e in odometry:
        if e.source in guess and e.target not in guess:
            guess[e.target] = guess[e.source].compose(e.measurement)
    start = gtsam.Values()
    for k, pose in guess.items():
        start.insert(pose_key(k), pose)
    return graph, start


def poses_of(values: gtsam.Values, keyframes, dim: int) -> Dict[int, object]:
    read = values.atPose2 if dim == 2 else values.atPose3
    return {k: read(pose_key(k)) for k in keyframes if values.exists(pose_key(k))}


def check(name: str, data: str | None = None, optimum_out: str | None = None) -> Dict:
    """One set: `gauss` through the Backend, LM in batch from odometry and from `gauss`'s estimate."""
    dataset = load_dataset(name, data)
    trial = dataset_input(dataset, 0, "random", 0, 10)
    settings = BackendSettings(dim=dataset.dim)
    out = run_stream(trial.stream, "gauss", settings, {})
    backend = out.backend
    graph, start = batch_problem(backend.arrivals, dataset.dim, settings.prior_sigma)
    began = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, start, _lm_params())
    optimum = optimizer.optimize()
    lm_time = time.perf_counter() - began
    keyframes = sorted({k for e in backend.arrivals for k in (e.source, e.target)})
    reference = poses_of(optimum, keyframes, dataset.dim)
    if optimum_out:
        write_vertices(os.path.join(optimum_out, f"{dataset.name.replace('/', '_')}.g2o"), reference)
    estimate = gtsam.Values()
    for k, pose in out.poses.items():
        estimate.insert(pose_key(k), pose)
    polished = gtsam.LevenbergMarquardtOptimizer(graph, estimate, _lm_params()).optimize() if out.poses else estimate
    rmse = position_rmse(out.poses, reference)
    lm_objective, polished_objective = float(graph.error(optimum)), float(graph.error(polished))
    polished_rmse = position_rmse(out.poses, poses_of(polished, keyframes, dataset.dim))
    # LM from odometry stopped in a local minimum that `gauss` avoided (MIT): `gauss` is at the lower one
    local_minimum = polished_objective < lm_objective - 1e-6 * max(lm_objective, 1.0)
    return {
        "name": dataset.name, "file_poses": dataset.num_poses, "refused": dict(backend.rejected),
        "poses": len(keyframes), "gauss_poses": len(out.poses), "rmse_m": rmse,
        "within_1cm": bool(len(out.poses) == len(keyframes) and rmse <= TOLERANCE),
        "lm_local_minimum": bool(local_minimum),
        "converged": bool(len(out.poses) == len(keyframes) and (rmse <= TOLERANCE or (
            local_minimum and polished_rmse <= TOLERANCE))),
        "gauss": {"objective": backend.objective(), "time_s": out.result.time_s, "final_passes": backend.final_passes,
                  "faults": len(backend.faults)},
        "lm": {"objective": lm_objective, "time_s": lm_time, "iterations": int(optimizer.iterations())},
        "lm_from_gauss": {"objective": polished_objective, "rmse_m": polished_rmse},
    }


def write_vertices(path: str, poses: Dict[int, object]) -> None:
    """``poses`` as g2o vertices (what readers.read_ground_truth reads as a ground truth)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as fh:
        for k in sorted(poses):
            p = poses[k]
            if isinstance(p, gtsam.Pose2):
                fh.write(f"VERTEX_SE2 {k} {p.x():.17g} {p.y():.17g} {p.theta():.17g}\n")
            else:
                t, q = p.translation(), p.rotation().toQuaternion()
                fh.write(f"VERTEX_SE3:QUAT {k} {t[0]:.17g} {t[1]:.17g} {t[2]:.17g} "
                         f"{q.x():.17g} {q.y():.17g} {q.z():.17g} {q.w():.17g}\n")


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", nargs="+", default=list(OUTLIER_FREE),
                   help="catalogue names or files (a relative path is tried in the data directory too)")
    p.add_argument("--data", help="datasets directory (default: the catalogue's)")
    p.add_argument("--optimum-out", metavar="DIR", help="write each batch optimum as DIR/<name>.g2o (vertices)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    results = []
    for name in args.datasets:
        path = _in_data_dir(name, args.data)
        results.append(check(path, args.data, args.optimum_out))
        print(json.dumps(results[-1]), file=sys.stderr)
    settings = BackendSettings()
    print(json.dumps({"settings": {"update_every": settings.update_every,
                                   "final_relinearizations": settings.final_relinearizations,
                                   "final_tolerance": settings.final_tolerance,
                                   "tolerance_m": TOLERANCE},
                      "results": results}, indent=1))
    return 0


def _in_data_dir(name: str, data: str | None) -> str:
    """A catalogue name as it is; a file path as it is, or under the data directory."""
    from robust_backend.datasets.catalogue import resolve_data_dir

    if os.path.sep not in name or os.path.isfile(name) or not name.endswith((".g2o", ".txt")):
        return name
    return str(resolve_data_dir(data) / name)


if __name__ == "__main__":
    sys.exit(main())
