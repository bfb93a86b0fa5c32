"""The back-end's `gauss` time against a bare GTSAM iSAM2 loop doing the same updates.

Both run in this process, on the same stream, with the same grouping (``update_every``
keyframes per iSAM2 update), the same extra iterations after loop closures and one
calculateEstimate per update; the ratio is the wrapper's overhead (validation, queueing,
bookkeeping, decisions). Prints one JSON object.

    python benchmarks/isam2_overhead.py [--datasets manhattan city10000] [--repeat 1]
"""
from __future__ import annotations

import argparse
import json
import time

import gtsam

from robust_backend.datasets.catalogue import load
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import EdgeKind
from robust_backend.evaluation.run import run_stream
from robust_backend.core.graph import BackendSettings
from robust_backend.robust.base import gaussian_noise, pose_key


def bare_isam2(edges, settings: BackendSettings) -> float:
    """The plainest loop that does the same iSAM2 work as the back-end."""
    start = time.perf_counter()
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(settings.relinearize_threshold)
    params.relinearizeSkip = settings.relinearize_skip
    isam = gtsam.ISAM2(params)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(pose_key(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, settings.prior_sigma)))
    values.insert(pose_key(0), gtsam.Pose2())
    estimate = {0: gtsam.Pose2()}
    keyframes, has_lc = 0, False

    def fold():
        nonlocal graph, values, has_lc
        isam.update(graph, values)
        if has_lc:
            for _ in range(settings.extra_iterations):
                isam.update()
        result = isam.calculateEstimate()
        for k in list(estimate):
            estimate[k] = result.atPose2(pose_key(k))
        graph, values, has_lc = gtsam.NonlinearFactorGraph(), gtsam.Values(), False

    for e in edges:
        if e.kind is EdgeKind.ODOMETRY:
            if keyframes and keyframes % settings.update_every == 0:
                fold()
            estimate[e.target] = estimate[e.source].compose(e.measurement)
            values.insert(pose_key(e.target), estimate[e.target])
            keyframes += 1
        else:
            has_lc = True
        graph.add(gtsam.BetweenFactorPose2(pose_key(e.source), pose_key(e.target), e.measurement, gaussian_noise(e.information)))
    fold()
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", nargs="+", default=["manhattan", "city10000"])
    ap.add_argument("--update-every", type=int, default=BackendSettings.update_every)
    ap.add_argument("--repeat", type=int, default=1, help="best of N for each side")
    args = ap.parse_args()
    out = {"update_every": args.update_every, "datasets": {}}
    for name in args.datasets:
        stream = robot_stream(load(name))
        settings = BackendSettings(dim=2, update_every=args.update_every)
        bare = min(bare_isam2(stream.edges, settings) for _ in range(args.repeat))
        ours = min(run_stream(stream, "gauss", settings).result.time_s for _ in range(args.repeat))
        out["datasets"][name] = {"bare_isam2_s": round(bare, 3), "backend_gauss_s": round(ours, 3),
                                 "overhead_ratio": round(ours / bare, 3)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
