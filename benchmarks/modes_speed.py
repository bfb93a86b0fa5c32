"""Each robust mode's total time as a ratio to `gauss` on the same data, in the same run (JSON).

For every dataset: load it from the catalogue, inject ``--outliers`` false loop closures
(``--policy``, ``--seed``), stream it as a robot would and run each mode through the same Backend
and settings; ``gauss`` always runs (it is the denominator). With ``--repeat N`` the modes run N
times, interleaved (gauss, sc, mm, ..., gauss, sc, mm, ...) so that a change in machine load hits
them alike, and each mode's fastest time is used. ``--bare-isam2`` (2D sets) also times the
plainest GTSAM iSAM2 loop doing the same updates (the same grouping, the same extra iterations
after loop closures, one calculateEstimate per update): ``gauss_over_bare`` is the back-end's
overhead (validation, queueing, bookkeeping, decisions, the final passes). Prints one JSON object:

    {"settings": {...}, "results": {"manhattan": {"gauss": {"time_s": .., "ratio_to_gauss": 1.0,
      "rmse_m": .., "precision": .., "recall": .., ...}, "sc": {...},
      "bare_isam2": {"time_s": .., "ratio_to_gauss": .., "gauss_over_bare": ..}}, ...}}

    python benchmarks/modes_speed.py [--datasets manhattan city10000] [--modes gauss sc mm dcs rrr]
                                     [--outliers 1000] [--policy random] [--seed 1] [--repeat 1]
                                     [--bare-isam2]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import gtsam

from robust_backend.core.edges import EdgeKind
from robust_backend.datasets.catalogue import load
from robust_backend.datasets.outliers import inject
from robust_backend.evaluation.run import run_stream
from robust_backend.evaluation.sources import dataset_input
from robust_backend.core.graph import BackendSettings
from robust_backend.robust import MODES
from robust_backend.robust.base import gaussian_noise, pose_key


def bare_isam2(edges, settings: BackendSettings) -> float:
    """Seconds the plainest SE(2) iSAM2 loop takes for the back-end's iSAM2 work on ``edges``."""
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", nargs="+", default=["manhattan", "city10000"])
    p.add_argument("--modes", nargs="+", default=["gauss", "sc", "mm", "dcs", "rrr"])
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--policy", default="random")
    p.add_argument("--group-size", type=int, default=10)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--data", help="datasets directory (default: the catalogue's)")
    p.add_argument("--update-every", type=int, default=BackendSettings.update_every)
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="mode parameter, e.g. mm.scale=1e-7")
    p.add_argument("--bare-isam2", action="store_true", help="also time a bare GTSAM iSAM2 loop (2D sets)")
    args = p.parse_args(argv)

    modes = ["gauss"] + [m for m in args.modes if m != "gauss"]
    for m in modes:
        if m not in MODES:
            p.error(f"unknown mode {m!r}; known: {', '.join(sorted(MODES))}")
    from robust_backend.tools.evaluate import parse_params

    params = parse_params(args.param)
    results = {}
    for name in args.datasets:
        dataset = load(name, args.data)
        if args.outliers:
            dataset = inject(dataset, args.outliers, args.policy, group_size=args.group_size, seed=args.seed)
        # the stream as `evaluate` scores it (through the message encoding), so the RMSEs agree
        trial = dataset_input(dataset, args.outliers, args.policy, args.seed, args.group_size)
        settings = BackendSettings(dim=dataset.dim, update_every=args.update_every)
        best, bare = {}, None
        for _ in range(args.repeat):
            for mode in modes:
                out = run_stream(trial.stream, mode, settings, params, trial.ground_truth, align=trial.align)
                r = out.result
                print(f"{name} {mode}: {r.time_s:.1f} s, RMSE {r.rmse_m:.3f} m", file=sys.stderr, flush=True)
                if mode not in best or r.time_s < best[mode].time_s:
                    best[mode] = r
            if args.bare_isam2 and dataset.dim == 2:
                seconds = bare_isam2(trial.stream.edges, settings)
                print(f"{name} bare iSAM2: {seconds:.1f} s", file=sys.stderr, flush=True)
                bare = seconds if bare is None else min(bare, seconds)
        gauss_time = best["gauss"].time_s
        results[name] = {
            mode: {"time_s": round(r.time_s, 3), "ratio_to_gauss": round(r.time_s / gauss_time, 3),
                   "rmse_m": round(r.rmse_m, 4), "precision": round(r.precision, 4), "recall": round(r.recall, 4),
                   "accepted": r.accepted, "rejected": r.rejected, "false_accepted": r.false_accepted,
                   "true_rejected": r.true_rejected, "updates": r.updates, "max_update_s": round(r.max_update_s, 3)}
            for mode, r in best.items()}
        if args.bare_isam2:
            results[name]["bare_isam2"] = ({"skipped": "SE(2) sets only"} if bare is None else
                                           {"time_s": round(bare, 3), "ratio_to_gauss": round(bare / gauss_time, 3),
                                            "gauss_over_bare": round(gauss_time / bare, 3)})
    print(json.dumps({"settings": {**dataclasses.asdict(BackendSettings(update_every=args.update_every)),
                                   "outliers": args.outliers, "policy": args.policy, "seed": args.seed,
                                   "repeat": args.repeat, "params": params},
                      "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
