"""Restart without loss (issue 8): persist_path / persist_period / initial_graph.

Offline: the persisted document replays into exactly the graph that wrote it, and writes are
atomic (a reader never sees half a file). Live: backend_node is SIGKILLed in the middle of a
stream, restarted with initial_graph, sent the rest of the stream from a point before the last
persisted edge (so part of it again), and must end with every edge accounted for (the resent
ones refused as duplicates, nothing else refused, nothing lost) and the path of an uninterrupted
run within 1 % RMSE.
"""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from robust_backend.tools import live_run as H

from robust_backend.live import persist
from robust_backend.datasets import synthetic
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import EdgeKind
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.evaluation.run import run_stream
from robust_backend.core.graph import Backend, BackendSettings
from robust_backend.live.live import LiveGraph, LiveSettings
from robust_backend.robust import State, make_mode

FAST = {"flush_timeout": 0.5, "diagnostics_period": 0.25, "publish_period": 0.5}


@pytest.fixture(scope="module")
def grid():
    dataset = synthetic.generate("synthetic_grid")
    return dataset, robot_stream(dataset)


def _key(edge):
    return (edge.kind.value, edge.source, edge.target)


def _feed(live: LiveGraph, edges) -> None:
    """Offer edges and fold complete groups at once (what the node does when the stream is fast)."""
    for e in edges:
        live.offer(e, 0.0)
        while live.backend.complete_groups():
            live.fold(float("inf"))


def _live(mode: str = "gauss") -> LiveGraph:
    return LiveGraph(Backend(make_mode(mode, 2), BackendSettings(dim=2)), LiveSettings())


# ------------------------------------------------------------------ offline
@pytest.mark.parametrize("mode", ["gauss", "dcs"])
def test_persisted_document_replays_into_the_same_graph(grid, tmp_path, mode):
    _, stream = grid
    half = len(stream.edges) // 2
    original = _live(mode)
    _feed(original, stream.edges[:half])
    path = tmp_path / "state.json"
    persist.write(str(path), persist.document(original.backend, mode, {"bad_frame_id": 2}))
    assert (tmp_path / "state.g2o").read_text().startswith("VERTEX_SE2 ")
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]

    doc = persist.read(str(path))
    assert len(doc["edges"]) == half and doc["node_counters"] == {"bad_frame_id": 2}
    restored = _live(mode)
    stats = persist.restore(restored, doc)
    assert stats == {"edges": half, "refused": 0, "keyframes": len(original.backend.poses())}
    assert restored.order == original.order and restored.backend.pending() == original.backend.pending()
    a, b = original.backend.poses(), restored.backend.poses()
    assert a.keys() == b.keys()
    assert max(float(np.abs(a[k].localCoordinates(b[k])).max()) for k in a) == 0.0  # bit for bit
    assert {i: d.state for i, d in original.backend.decisions.items()} == \
           {i: d.state for i, d in restored.backend.decisions.items()}

    # going on: the rest of the stream, plus the last 20 edges again (refused as duplicates)
    _feed(original, stream.edges[half:])
    _feed(restored, stream.edges[half - 20:])
    original.backend.flush()
    restored.backend.flush()
    assert restored.backend.rejected == {"duplicate": 20}
    a, b = original.backend.poses(), restored.backend.poses()
    assert max(float(np.abs(a[k].localCoordinates(b[k])).max()) for k in a) == 0.0


def test_writes_are_atomic(grid, tmp_path):
    """A reader polling the file while it is rewritten 40 times always parses a whole document."""
    _, stream = grid
    live = _live()
    path = tmp_path / "state.json"
    seen, bad = [], []
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            try:
                with open(path) as fh:
                    seen.append(len(json.load(fh)["edges"]))
            except FileNotFoundError:
                pass
            except ValueError as err:
                bad.append(err)

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        step = len(stream.edges) // 40
        for n in range(40):
            _feed(live, stream.edges[n * step:(n + 1) * step])
            persist.write(str(path), persist.document(live.backend, "gauss"))
    finally:
        stop.set()
        thread.join()
    assert not bad, bad[:3]
    assert len(seen) > 10 and seen == sorted(seen)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_bad_initial_graph_is_a_clear_startup_error(tmp_path, backend_node):
    import subprocess

    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    config = ["--params-file", str(H.CONFIG)] if H.CONFIG else []
    proc = subprocess.run([backend_node, "--ros-args", *config, "-p", f"initial_graph:={bad}"],
                          env=H.ros_env(H.private_domain()), capture_output=True, text=True, timeout=60)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "initial_graph" in out and "Traceback" not in out, out


# ------------------------------------------------------------------ live
def _wait_for_file(path: Path, min_edges: int, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            doc = persist.read(str(path))
            if len(doc["edges"]) >= min_edges:
                return doc
        time.sleep(0.05)
    raise AssertionError(f"{path} never held {min_edges} edges")


def test_sigkill_mid_stream_and_restart_loses_nothing(grid, tmp_path, backend_node):
    dataset, stream = grid
    mode = "gauss"
    messages = H.stream_messages(stream)
    order = H.keyframe_order(stream)
    n_lc = sum(1 for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE)
    state = tmp_path / "state" / "graph.json"
    # reorder_window 3 s: a complete group waits that long for loop closures still in flight, so a
    # topic stall on a loaded machine does not fold a group early (held loop closures wait hold_timeout)
    params = {"mode": mode, **FAST, "reorder_window": 3.0, "persist_path": str(state), "persist_period": 0.2}

    # run 1: 35 % of the stream, and once at least 30 % is persisted the next 35 % and SIGKILL at once
    # (the node takes a burst in well under a second since db1fcde: sent all together, everything
    # was persisted before the kill)
    domain = H.private_domain()
    node = H.NodeProcess(domain, params, tmp_path / "node1.log")
    ros = H.Ros(domain)
    try:
        ros.publishers(len(messages))
        ros.wait_for_node()
        half, cut = int(0.35 * len(messages)), int(0.7 * len(messages))
        ros.publish(messages[:half])
        _wait_for_file(state, int(0.3 * len(messages)), 60.0)
        ros.publish(messages[half:cut])
        rc1 = node.stop(signal.SIGKILL)
    finally:
        ros.close()
        node.stop(signal.SIGKILL)
    assert rc1 == -signal.SIGKILL, node.log()[-2000:]
    killed = persist.read(str(state))
    known = {tuple(r[:3]) for r in killed["edges"]}
    keys = [("l" if is_lc else "o", int(m.header.frame_id), int(m.child_frame_id)) for is_lc, m in messages]
    first_missing = next(i for i, k in enumerate(keys) if k not in known)
    assert first_missing < cut, "the node persisted everything sent before the kill: not mid-stream"
    resend_from = max(0, first_missing - 50)  # the sender does not know exactly what survived: overlap
    duplicates = sum(1 for k in keys[resend_from:] if k in known)
    assert duplicates >= 50

    # run 2 (a fresh domain: no stale discovery of the killed node): initial_graph, then the rest
    domain = H.private_domain()
    node = H.NodeProcess(domain, {**params, "initial_graph": str(state)}, tmp_path / "node2.log")
    ros = H.Ros(domain)
    try:
        ros.publishers(len(messages))
        ros.wait_for_node(timeout=60.0)
        ros.publish(messages[resend_from:])
        finished = ros.wait_until(H.done(len(order), n_lc), 120.0)
        rec = ros.snapshot()
    finally:
        ros.close()
        rc2 = node.stop()
    log = node.log()
    assert finished, f"restarted node did not finish: {rec.diagnostics}\n{log[-3000:]}"
    assert rc2 == 0 and "Traceback" not in log, log[-2000:]
    assert f"restored {len(killed['edges'])} edges" in log

    # every edge accounted for: all keyframes and loop closures in, the resent ones refused as duplicates
    d = rec.diagnostics
    refused = {k.split(".", 1)[1]: int(v) for k, v in d.items() if k.startswith("rejected_edges.")}
    assert refused == {"duplicate": duplicates}, refused
    assert int(d["keyframes"]) == len(order) and int(d["loop_closures"]) == n_lc
    final = persist.read(str(state))  # written on shutdown
    assert len(final["edges"]) == len(messages)
    assert {tuple(r[:3]) for r in final["edges"]} == set(keys)

    # the path of an uninterrupted run (the offline run of the same stream groups as the live node)
    reference = run_stream(stream, mode, BackendSettings())
    poses = H.final_poses(rec, order)
    restarted_rmse = position_rmse(poses, dataset.ground_truth)
    reference_rmse = position_rmse(reference.poses, dataset.ground_truth)
    max_diff = max(float(np.hypot(*(np.asarray(poses[k].translation()) - np.asarray(p.translation()))))
                   for k, p in reference.poses.items())
    print(f"\nrestart: {len(killed['edges'])} of {len(messages)} edges persisted at the kill, resent "
          f"{len(messages) - resend_from} ({duplicates} duplicates refused); RMSE {restarted_rmse:.4f} m vs "
          f"uninterrupted {reference_rmse:.4f} m, max |dp| {max_diff:.2e} m")
    assert restarted_rmse == pytest.approx(reference_rmse, rel=0.01)
    accepted = sum(1 for d_ in reference.backend.decisions.values() if d_.state is State.ACCEPTED)
    assert int(d["loop_closures_accepted"]) == accepted
