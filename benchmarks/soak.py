"""Soak (issue 8): City10000 with 1000 random outliers streamed through the live backend_node as
fast as it takes them. Prints one JSON object:

* accounting: edges sent == edges in the graph (the node's persisted document, written on its
  shutdown) + edges refused (its counters, by reason): none lost;
* memory: the node's VmRSS (/proc/<pid>/status) at start (up, nothing sent), middle (half the
  keyframes folded), end (everything folded), and the peak, sampled every second;
* leak check: a fresh node started from the persisted graph (``initial_graph``) holds the same
  graph without having streamed it; its VmRSS beside the soak node's end RSS says how much of
  the end RSS is the graph (iSAM2's Bayes tree grows with the fill-in of the loop closures) and
  how much the streaming left behind (``--no-restore-check`` skips it);
* latency: the compute time of each iSAM2 update (the node's debug line per update), first
  thousand updates vs last thousand (mean / p50 / p99 / max), and the wall-clock throughput.

    nice -n 10 .venv/bin/python benchmarks/soak.py [--mode dcs] [--outliers 1000] [--update-every 5]
                                                   [--seed 1] [--dataset city10000] [--workdir DIR]
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from robust_backend.tools import live_run as H

from robust_backend.live import persist
from robust_backend.evaluation.sources import load_dataset
from robust_backend.datasets.outliers import inject
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import EdgeKind
from robust_backend.evaluation.metrics import position_rmse

UPDATE_LINE = re.compile(r"update: group (\d+), (\d+) keyframes, \+(\d+)/-(\d+) loop closures, ([0-9.]+) s")


def rss_kib(pid: int) -> Optional[int]:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def stats(seconds: List[float]) -> Dict[str, float]:
    if not seconds:
        return {}
    a = np.asarray(seconds)
    return {"n": int(a.size), "mean_s": round(float(a.mean()), 5), "p50_s": round(float(np.percentile(a, 50)), 5),
            "p99_s": round(float(np.percentile(a, 99)), 5), "max_s": round(float(a.max()), 5)}


def restored_rss(state: Path, params: Dict[str, object], keyframes: int, timeout: float,
                 workdir: Path) -> Dict[str, object]:
    """VmRSS of a fresh node that loaded the soak's persisted graph (nothing streamed)."""
    domain = H.private_domain()
    node_params = {k: v for k, v in params.items() if k not in ("persist_path", "persist_period")}
    node = H.NodeProcess(domain, {**node_params, "initial_graph": str(state)}, workdir / "restored_node.log")
    ros = H.Ros(domain)
    start = time.monotonic()
    try:
        up = ros.wait_until(lambda rec: (rec.diagnostics or {}).get("keyframes") == str(keyframes)
                            and (rec.diagnostics or {}).get("queue_length") == "0", timeout, period=0.5)
        time.sleep(1.5)
        rss = rss_kib(node.proc.pid)
    finally:
        ros.close()
        rc = node.stop(timeout=120.0)
    return {"loaded": up, "rss_kib": rss, "load_s": round(time.monotonic() - start, 1), "returncode": rc}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="city10000")
    ap.add_argument("--mode", default="dcs")
    ap.add_argument("--outliers", type=int, default=1000)
    ap.add_argument("--policy", default="random")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--update-every", type=int, default=5, help="node update_every (5: ~2000 updates on City10000)")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--batch", type=int, default=200, help="messages per publish burst")
    ap.add_argument("--in-flight", type=int, default=1000,
                    help="odometry edges sent but not yet received by the node before the sender waits")
    ap.add_argument("--workdir")
    ap.add_argument("--no-restore-check", action="store_true", help="skip the restored-graph RSS comparison")
    args = ap.parse_args(argv)

    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="soak_"))
    workdir.mkdir(parents=True, exist_ok=True)
    dataset = load_dataset(args.dataset)  # a catalogue name, or a synthetic world for a quick check
    if args.outliers:
        dataset = inject(dataset, args.outliers, args.policy, seed=args.seed)
    stream = robot_stream(dataset)
    messages = H.stream_messages(stream)
    order = H.keyframe_order(stream)
    n_lc = sum(1 for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE)
    state = workdir / "soak_state.json"

    domain = H.private_domain()
    params = {"mode": args.mode, "update_every": args.update_every, "flush_timeout": 2.0,
              "diagnostics_period": 0.5, "publish_period": 5.0, "persist_path": str(state), "persist_period": 86400.0}
    log_path = workdir / "node.log"
    node = H.NodeProcess(domain, params, log_path, ros_args=["--log-level", "backend_node:=debug"], cwd=workdir)
    proc = node.proc
    ros = H.Ros(domain)
    samples: List[Dict[str, float]] = []
    stop = threading.Event()
    t0 = time.monotonic()

    def sampler():
        while not stop.is_set():
            d = ros.snapshot().diagnostics or {}
            samples.append({"t": round(time.monotonic() - t0, 2), "rss_kib": rss_kib(proc.pid),
                            "keyframes": int(d.get("keyframes", 0) or 0), "updates": int(d.get("updates", 0) or 0)})
            stop.wait(1.0)

    result: Dict[str, object] = {"settings": {**vars(args), "workdir": str(workdir), "node_params": params}}
    try:
        ros.publishers(len(messages))
        ros.wait_for_node(timeout=60.0)
        rss_start = rss_kib(proc.pid)
        thread = threading.Thread(target=sampler, daemon=True)
        thread.start()
        start = time.monotonic()
        publish_s = 0.0
        sent_odometry = 0
        for i in range(0, len(messages), args.batch):
            # as fast as the node takes them: at most ~`--in-flight` odometry edges sent but not yet
            # received (the node's keyframes_received), so no DDS queue overflows and nothing stalls
            batch = messages[i:i + args.batch]
            while sent_odometry - int((ros.snapshot().diagnostics or {}).get("keyframes_received", 0)) > args.in_flight:
                time.sleep(0.05)
            publish_s += ros.publish(batch)
            sent_odometry += sum(1 for is_lc, _ in batch if not is_lc)

        def done(rec) -> bool:
            d = rec.diagnostics or {}
            return d.get("queue_length") == "0" and d.get("keyframes") == str(len(order))

        finished = ros.wait_until(done, args.timeout, period=0.5)
        elapsed = time.monotonic() - start
        time.sleep(1.5)  # a last sample and the final diagnostics
        rss_end = rss_kib(proc.pid)
        rec = ros.snapshot()
    finally:
        stop.set()
        ros.close()
        node.stop(timeout=120.0)

    text = log_path.read_text()
    updates = [float(m.group(5)) for m in UPDATE_LINE.finditer(text)]
    d = rec.diagnostics or {}
    doc = persist.read(str(state)) if state.exists() else {"edges": [], "backend_counters": {}, "node_counters": {}}
    refused = {**doc.get("node_counters", {})}
    for k, v in doc.get("backend_counters", {}).items():
        refused[k] = refused.get(k, 0) + v
    in_graph = len(doc["edges"])
    half = len(order) // 2
    middle = next((s for s in samples if s["keyframes"] >= half), None)
    rss_peak = max((s["rss_kib"] or 0 for s in samples), default=None)
    result.update({
        "finished": finished, "returncode": proc.returncode, "traceback_in_log": "Traceback" in text,
        "edges_sent": len(messages), "edges_in_graph": in_graph, "edges_refused": refused,
        "edges_accounted": in_graph + sum(refused.values()), "lost": len(messages) - in_graph - sum(refused.values()),
        "odometry_sent": sum(1 for lc, _ in messages if not lc), "loop_closures_sent": n_lc,
        "diagnostics": {k: d.get(k) for k in ("keyframes", "loop_closures", "loop_closures_accepted",
                                               "loop_closures_rejected", "updates", "queue_length",
                                               "update_latency_p50_s", "update_latency_p99_s", "update_latency_max_s")},
        "rss_kib": {"start": rss_start, "middle": middle and middle["rss_kib"], "middle_at_s": middle and middle["t"],
                    "end": rss_end, "peak": rss_peak},
        "decision_messages_received": len(rec.decisions),
        "wall_s": round(elapsed, 1), "publish_s": round(publish_s, 2),
        "edges_per_s": round(len(messages) / elapsed, 1) if elapsed else None,
        "updates_logged": len(updates),
        "latency_first_1000": stats(updates[:1000]), "latency_last_1000": stats(updates[-1000:]),
    })
    if finished and rec.paths:
        poses = H.final_poses(rec, order)
        if dataset.ground_truth:
            result["rmse_m"] = round(position_rmse(poses, dataset.ground_truth, align=not dataset.ground_truth_in_graph_frame), 4)
    if finished and state.exists() and not args.no_restore_check:
        result["restored"] = restored_rss(state, params, len(order), args.timeout, workdir)
        if result["restored"].get("rss_kib") and rss_end:
            result["restored"]["end_rss_over_restored"] = round(rss_end / result["restored"]["rss_kib"], 3)
    (workdir / "samples.json").write_text(json.dumps(samples))
    print(json.dumps(result, indent=1))
    ok = finished and result["lost"] == 0 and proc.returncode == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
