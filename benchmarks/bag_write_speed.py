"""How long `dataset_to_bag` takes on a large set: City10000 + 1000 random outliers (JSON out).

    .venv/bin/python benchmarks/bag_write_speed.py [--dataset city10000] [--outliers 1000]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="city10000")
    p.add_argument("--outliers", type=int, default=1000)
    p.add_argument("--policy", default="random")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--data")
    args = p.parse_args()

    from robust_backend.datasets.catalogue import DatasetNotFound
    from robust_backend.datasets.stream import robot_stream
    from robust_backend.tools import dataset_to_bag as tool

    ns = tool.build_parser().parse_args([args.dataset, "unused", "--outliers", str(args.outliers), "--policy", args.policy,
                                         "--seed", str(args.seed), "--quiet"] + (["--data", args.data] if args.data else []))
    t0 = time.perf_counter()
    try:
        dataset = tool.load(ns)
    except (tool.BagError, DatasetNotFound) as err:
        print(json.dumps({"dataset": args.dataset, "skipped": str(err)}))
        return 0
    stream = robot_stream(dataset, ns.rate)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bag")
        counts = tool.write_bag(out, dataset, stream, tool.dataset_info(ns, dataset, stream), quiet=True)
        t2 = time.perf_counter()
        size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
    print(json.dumps({
        "dataset": dataset.name, "outliers": args.outliers, "policy": args.policy, "seed": args.seed,
        "edges": len(stream.edges), "messages": sum(counts.values()), "bytes": size,
        "load_s": round(t1 - t0, 3), "write_s": round(t2 - t1, 3), "total_s": round(t2 - t0, 3),
        "edges_per_s": round(len(stream.edges) / (t2 - t1), 1),
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
