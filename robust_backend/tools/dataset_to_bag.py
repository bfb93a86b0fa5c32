"""`dataset_to_bag`: write a dataset (optionally with injected outliers) as a rosbag2 MCAP bag.

    dataset_to_bag manhattan bags/manhattan_random100 --outliers 100 --policy random --seed 1

The bag (rosbag2 metadata version 9, Jazzy; MCAP storage) holds, in the order a robot would
send them (`datasets.stream.robot_stream`), log time = header stamp:
  /odometry_edges, /loop_closures      nav_msgs/Odometry, every edge (loop closures true or
                                       injected, each at its newer keyframe)
  /ground_truth/false_loop_closures    nav_msgs/Odometry, a copy of each injected edge
  /ground_truth/path                   nav_msgs/Path (frame `map`), when there is ground truth;
                                       each PoseStamped's frame_id is its keyframe id
  /dataset_info                        std_msgs/String, JSON: dataset, dim, outliers, ...
The ground-truth topics and /dataset_info are transient local and come first (at the first
keyframe's time). Stamps are the recorded ones (Bicocca), else keyframe k at k / --rate.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from typing import Any, Callable, Dict, List, Optional

from ..datasets import bag_layout as L
from ..datasets.base import Dataset
from ..datasets.stream import DEFAULT_RATE_HZ, Stream, robot_stream
from ..core.edges import EdgeKind

PROG = "dataset_to_bag"
PROGRESS_MIN_EDGES = 2000  # a progress bar (on a terminal) for sets that take a second or more


class BagError(Exception):
    """A user-facing failure (exit 1 with this message)."""


class MissingDataset(BagError):
    """The dataset is not in the data directory (exit 0 with --skip-missing)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="NAME|FILE",
                   help="catalogue name (manhattan, ring, ...), synthetic_grid / synthetic_ring, or a g2o/TORO/iSAM file")
    p.add_argument("output", metavar="OUTPUT_DIR", help="bag directory to create (must not exist)")
    p.add_argument("--outliers", type=int, default=0, help="number of false loop closures to inject")
    p.add_argument("--policy", default="random", help="random | local | group | localgroup")
    p.add_argument("--group-size", type=int, default=10)
    p.add_argument("--perfect", action="store_true", help="injected outliers are exact identities")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="keyframes per second when the dataset has no stamps")
    p.add_argument("--data", help="datasets directory (default: $ROBUST_BACKEND_DATA, else ../shared/datasets)")
    p.add_argument("--ground-truth", help="ground-truth poses for a FILE source")
    p.add_argument("--skip-missing", action="store_true",
                   help="a dataset that is not there is a note and exit status 0 (for `make bags`)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def load(args: argparse.Namespace) -> Dataset:
    """The dataset with its outliers, exactly as `evaluate --dataset` builds it."""
    from ..datasets.catalogue import DatasetNotFound
    from ..evaluation.sources import load_dataset, with_outliers

    try:
        dataset = load_dataset(args.source, args.data, args.ground_truth)
    except DatasetNotFound as err:
        raise MissingDataset(str(err)) from None
    except (OSError, ValueError) as err:
        raise BagError(f"cannot read {args.source!r}: {err}") from None
    try:
        return with_outliers(dataset, args.outliers, args.policy, args.group_size, args.perfect, args.seed)
    except ValueError as err:
        raise BagError(f"cannot inject outliers: {err}") from None


def dataset_info(args: argparse.Namespace, dataset: Dataset, stream: Stream) -> Dict[str, Any]:
    """What `evaluate --bag` needs to label and score a run like `evaluate --dataset` does."""
    n_lc = sum(1 for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE)
    return {
        "format": L.INFO_FORMAT,
        "dataset": dataset.name,
        "source": args.source,
        "dim": dataset.dim,
        "poses": dataset.num_poses,
        "odometry_edges": len(stream.edges) - n_lc,
        "loop_closures": n_lc,
        "outliers": args.outliers,
        "false_loop_closures": sum(stream.false),
        "policy": args.policy,
        "group_size": args.group_size,
        "perfect": args.perfect,
        "seed": args.seed,
        "rate_hz": args.rate,
        "recorded_stamps": bool(dataset.stamps),
        "ground_truth": bool(dataset.ground_truth),
        "ground_truth_in_graph_frame": dataset.ground_truth_in_graph_frame,
    }


def _progress(total: int, quiet: bool) -> Callable[[int], None]:
    state = {"last": -1}

    def show(done: int) -> None:
        if quiet or total < PROGRESS_MIN_EDGES or not sys.stderr.isatty():
            return
        pct = int(100 * done / max(total, 1))
        if pct != state["last"]:
            state["last"] = pct
            sys.stderr.write(f"\r{PROG} [{'#' * (pct // 4):<25}] {pct:3d}% ({done}/{total} edges)")
            if done >= total:
                sys.stderr.write("\n")
            sys.stderr.flush()

    return show


def write_bag(path: str, dataset: Dataset, stream: Stream, info: Dict[str, Any], quiet: bool = True) -> Dict[str, int]:
    """Write the bag; returns messages per topic. ``path`` must not exist."""
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    from msg_adapters.edges import edge_to_odometry, poses_to_path, stamp_to_ns
    from msg_adapters.types import default_rosbags_types

    types = default_rosbags_types()
    store = types.typestore
    stamps = [e.stamp for e in stream.edges]
    if any(b < a for a, b in zip(stamps, stamps[1:])):
        raise BagError("keyframe stamps decrease along the delivery order; a bag (sorted by time) cannot keep it")
    start = min(stream.keyframe_stamps.values(), default=0.0)
    start_ns = stamp_to_ns(start)
    false_edges = sum(stream.false)
    counts: Dict[str, int] = {}

    try:
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.set_custom_data(L.CUSTOM_DATA_KEY, json.dumps(info, sort_keys=True))
        writer.open()  # refuses an existing path
    except WriterError as err:
        raise BagError(str(err)) from None
    try:
        def connect(topic: str, msgtype: str, qos: Any):
            counts[topic] = 0
            return writer.add_connection(topic, msgtype, typestore=store, offered_qos_profiles=[qos])

        def put(conn: Any, ns: int, raw: Any) -> None:
            writer.write(conn, ns, raw)
            counts[conn.topic] += 1

        info_conn = connect(L.DATASET_INFO_TOPIC, L.STRING_TYPE, L.qos(1, transient_local=True))
        path_conn = (connect(L.GROUND_TRUTH_PATH_TOPIC, L.PATH_TYPE, L.qos(1, transient_local=True))
                     if dataset.ground_truth else None)
        false_conn = connect(L.FALSE_LOOP_CLOSURE_TOPIC, L.ODOMETRY_TYPE, L.qos(max(1, false_edges), transient_local=True))
        odo_conn = connect(L.ODOMETRY_TOPIC, L.ODOMETRY_TYPE, L.qos(L.EDGE_DEPTH, transient_local=False))
        lc_conn = connect(L.LOOP_CLOSURE_TOPIC, L.ODOMETRY_TYPE, L.qos(L.EDGE_DEPTH, transient_local=False))

        text = types.new(L.STRING_TYPE, data=json.dumps(info, sort_keys=True))
        put(info_conn, start_ns, store.serialize_cdr(text, L.STRING_TYPE))
        if path_conn is not None:
            gt_stamps = {k: stream.keyframe_stamps.get(k, k / info["rate_hz"]) for k in dataset.ground_truth}
            path_msg = poses_to_path(dataset.ground_truth, types, gt_stamps, frame_id="map", stamp=start)
            put(path_conn, start_ns, store.serialize_cdr(path_msg, L.PATH_TYPE))

        show = _progress(len(stream.edges), quiet)
        for n, (edge, is_false) in enumerate(zip(stream.edges, stream.false)):
            raw = store.serialize_cdr(edge_to_odometry(edge, types), L.ODOMETRY_TYPE)
            ns = stamp_to_ns(edge.stamp)
            put(odo_conn if edge.kind is EdgeKind.ODOMETRY else lc_conn, ns, raw)
            if is_false:
                put(false_conn, ns, raw)
            if n % 256 == 0:
                show(n)
        show(len(stream.edges))
    except BaseException:
        writer.abort()  # we created the directory: never leave a half-written bag behind
        shutil.rmtree(path, ignore_errors=True)
        raise
    writer.close()
    return counts


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if os.path.lexists(args.output):
        print(f"{PROG}: {args.output} exists already; not overwriting it (choose a new OUTPUT_DIR)", file=sys.stderr)
        return 1
    if not args.rate > 0:
        print(f"{PROG}: --rate must be positive", file=sys.stderr)
        return 1
    try:
        dataset = load(args)
        stream = robot_stream(dataset, args.rate)
        info = dataset_info(args, dataset, stream)
        counts = write_bag(args.output, dataset, stream, info, quiet=args.quiet)
    except MissingDataset as err:
        if args.skip_missing:
            print(f"{PROG}: skipped {args.source}: {err}", file=sys.stderr)
            return 0
        print(f"{PROG}: {err}", file=sys.stderr)
        return 1
    except BagError as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 1
    summary = ", ".join(f"{topic} {n}" for topic, n in counts.items())
    print(f"{PROG}: wrote {args.output} ({info['dataset']}, {info['dim']}D): {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
