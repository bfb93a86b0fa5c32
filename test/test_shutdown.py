"""Clean shutdown (issue 20, item 2): the real backend_node (real rclpy over loopback) stopped with
SIGINT or SIGTERM in each state it can be in must exit with status 0 within 2 s of the signal,
with no "[ERROR]" and no "Failed to publish" in its output, and leave no child process running.

States, each detected from the node's diagnostics, log, persisted file or CPU use (no blind sleep):

* idle: 300 keyframes folded and flushed, nothing to do (persist_path: the last write has every edge);
* mid-update: the synthetic grid (2173 edges) sent at once, the worker stepping through the backlog;
* mid-flush, final relinearisations: SC, 600 keyframes in one flush (``update_every`` larger than
  the stream) and the tolerances 0, so its 50 passes would run ~14 s; the node's debug line says
  the passes run;
* mid-flush, RRR's finish rounds (the same one-flush stream, every loop closure its own cluster:
  ~2.5 s of rounds after the line);
* inside one long update: RRR doing all of its work in the flush's one update (800 keyframes,
  ~3.5 s of GTSAM, nothing asked meanwhile), which the worker cannot leave in time: the node exits
  without it, the edges persisted.

About 50 s in all (7 node runs, ~5 s of start-up and intake each).
"""
from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import pytest

from robust_backend.tools import live_run as H

BUDGET = 2.0  # s from the signal to the exit
STATE_TIMEOUT = 60.0  # s to reach a state (a loaded machine)
COMMON = {"flush_timeout": 0.5, "diagnostics_period": 0.1, "publish_period": 0.2}
ONE_FLUSH = {"update_every": 100000}  # nothing folds while the stream arrives: one flush takes all of it
RRR_EACH = {"rrr.odometry_rate": 0.0}  # every loop closure its own cluster (as the demo runs the synthetic worlds)
RRR_LONG = {**RRR_EACH, "rrr.max_clusters_per_update": 100000, "rrr.max_solves_per_update": 100000,  # all in
            "rrr.intra_iterations": 20, "rrr.joint_iterations": 20,  # one update, with longer solves
            "rrr.intra_odometry": "full"}  # and the full chain in each intra solve (composed: 2.5-4x faster, ~1.2 s in all)
FLUSH_LINE = "flush: finish rounds / final relinearisations running"
CUT_LINE = "is cut short"
LEFT_LINE = "the worker is still inside an update after"


@pytest.fixture(scope="module")
def grid_world():
    """The synthetic grid (1500 keyframes, 2173 edges) as (stream, messages)."""
    from robust_backend.datasets import synthetic
    from robust_backend.datasets.stream import robot_stream

    stream = robot_stream(synthetic.generate("synthetic_grid"))
    return stream, H.stream_messages(stream)


def _first(grid_world, keyframes: Optional[int] = None) -> Dict:
    """The grid's edges among its first ``keyframes`` keyframes (all of it: None), in stream order."""
    stream, messages = grid_world
    keep = [i for i, e in enumerate(stream.edges) if keyframes is None or max(e.source, e.target) < keyframes]
    return {"messages": [messages[i] for i in keep], "edges": len(keep),
            "keyframes": keyframes or len(H.keyframe_order(stream)),
            "loop_closures": sum(1 for i in keep if messages[i][0])}


@pytest.fixture(scope="module")
def grid(grid_world) -> Dict:
    return _first(grid_world)


@pytest.fixture(scope="module")
def grid_600(grid_world) -> Dict:
    """600 keyframes, 817 edges, all in one flush (ONE_FLUSH): SC with the tolerances 0 runs ~14 s
    of final passes (~0.1 s each); RRR_EACH ~2.5 s of finish rounds (milliseconds each)."""
    return _first(grid_world, 600)


@pytest.fixture(scope="module")
def grid_1500(grid_world) -> Dict:
    """The whole grid (1500 keyframes), all in one flush: RRR_LONG does it in one update of several
    seconds (800 keyframes took 0.8-3.5 s, too close to the 1 s grace on a quiet machine)."""
    return _first(grid_world, 1500)


@pytest.fixture(scope="module")
def grid_300(grid_world) -> Dict:
    return _first(grid_world, 300)


# ------------------------------------------------------------------ /proc
def _stat(pid: int) -> Optional[List[str]]:
    """Fields of /proc/<pid>/stat after the command name (state first), None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()


def _alive(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] not in ("Z", "X")


def _children(pid: int) -> List[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            fields = _stat(int(entry))
            if fields is not None and int(fields[1]) == pid and fields[0] not in ("Z", "X"):
                out.append(int(entry))
    return out


def _cpu(pid: int) -> float:
    """CPU seconds of the process and its children (RRR's intra tests run half in a child)."""
    total = 0
    for p in [pid] + _children(pid):
        fields = _stat(p)
        if fields is not None:
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def _computing(pid: int, window: float = 0.3) -> bool:
    """The process (with its children) used a fifth of a core or more over ``window`` s (idle it
    uses ~1 %; at a load of 7 on 2 cores it still gets ~30 % when it computes)."""
    before = _cpu(pid)
    time.sleep(window)
    return _cpu(pid) - before >= 0.2 * window


# ------------------------------------------------------------------ one run
def _diag(ros) -> Dict[str, str]:
    return ros.snapshot().diagnostics or {}


def _stop_in_state(tmp_path: Path, name: str, mode: str, params: Dict, messages, ready: Callable,
                   sig: int, debug: bool = False) -> Dict:
    """Start the node, send ``messages``, wait until ``ready(ros, node)``, send ``sig``; the checks
    every state shares (status 0 within BUDGET, a clean log, no child left)."""
    domain = H.private_domain()
    ros_args = ["--log-level", "backend_node:=debug"] if debug else []
    node = H.NodeProcess(domain, {"mode": mode, **COMMON, **params}, tmp_path / f"node_{name}.log", ros_args=ros_args)
    ros = None
    try:
        ros = H.Ros(domain)
        ros.publishers(len(messages))
        ros.wait_for_node()
        ros.publish(messages)
        deadline = time.monotonic() + STATE_TIMEOUT
        while not ready(ros, node):
            assert node.proc.poll() is None, node.log()[-3000:]
            assert time.monotonic() < deadline, f"state {name} not reached; diagnostics {_diag(ros)}\n{node.log()[-3000:]}"
            time.sleep(0.02)
        state = dict(_diag(ros))
        children = _children(node.proc.pid)
        sent = time.monotonic()
        node.proc.send_signal(sig)
        try:
            node.proc.wait(timeout=15.0)
        except Exception:
            pass
        elapsed = time.monotonic() - sent
    finally:
        if ros is not None:
            ros.close()
        rc = node.stop(signal.SIGKILL)  # only if it is still running
    log = node.log()
    label = f"{name}/{signal.Signals(sig).name}"
    print(f"\n{label}: exit status {rc} {elapsed:.2f} s after the signal; state {state.get('updates')} updates, "
          f"queue {state.get('queue_length')}; {len(children)} child process(es)")
    assert rc == 0, log[-3000:]
    assert elapsed < BUDGET, f"{label}: exited {elapsed:.2f} s after the signal\n{log[-3000:]}"
    for bad in ("[ERROR]", "Failed to publish", "Traceback", "never retrieved"):
        assert bad not in log, f"{label}: {bad!r} in the log\n{log[-3000:]}"
    time.sleep(0.2)  # a killed child is reaped by init
    left = [pid for pid in children if _alive(pid)]
    assert not left, f"{label}: child processes {left} still running"
    return {"log": log, "elapsed": elapsed, "state": state, "children": children}


def _log_has(node, text: str) -> bool:
    return text in node.log()


def _flushing_all(world: Dict) -> Callable:
    """Ready when a flush runs over every edge of ``world`` (under load the loop closures can come
    after an idle flush of the odometry alone, which the next edge cuts before any signal)."""
    line = f"{FLUSH_LINE} over {world['edges']} edges"
    return lambda ros, node: _log_has(node, line)


SIGNALS = [signal.SIGINT, signal.SIGTERM]


# ------------------------------------------------------------------ states
@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_idle(backend_node, grid_300, tmp_path, sig):
    world = grid_300
    state_file = tmp_path / "state.json"
    flushed = H.done(world["keyframes"], world["loop_closures"])  # the final path: the idle flush is over
    run = _stop_in_state(tmp_path, "idle", "sc", {"persist_path": str(state_file)}, world["messages"],
                         lambda ros, node: flushed(ros.snapshot()), sig)
    assert "stopped in" in run["log"]
    doc = json.loads(state_file.read_text())  # the last write, on shutdown, holds every edge
    assert len(doc["edges"]) == world["edges"] and "unfinished" not in doc


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_mid_update(backend_node, grid, tmp_path, sig):
    def stepping(ros, node):  # updates done and a backlog left: the worker is folding group after group
        d = _diag(ros)
        return int(d.get("updates", 0)) >= 10 and int(d.get("queue_length", 0)) >= 100

    run = _stop_in_state(tmp_path, "mid_update", "sc", {"update_every": 10}, grid["messages"], stepping, sig)
    assert int(run["state"]["keyframes"]) < grid["keyframes"]


def test_mid_flush_final_relinearisations(backend_node, grid_600, tmp_path):
    params = {**ONE_FLUSH, "isam2.final_tolerance": 0.0, "isam2.final_error_tolerance": 0.0}  # all 50 passes
    run = _stop_in_state(tmp_path, "mid_flush_passes", "sc", params, grid_600["messages"],
                         _flushing_all(grid_600), signal.SIGINT, debug=True)
    assert CUT_LINE in run["log"], run["log"][-3000:]  # the flush stopped at its next question


def test_mid_flush_rrr_finish_rounds(backend_node, grid_600, tmp_path):
    state_file = tmp_path / "state.json"
    run = _stop_in_state(tmp_path, "mid_flush_rrr", "rrr", {**ONE_FLUSH, **RRR_EACH, "persist_path": str(state_file)},
                         grid_600["messages"], _flushing_all(grid_600), signal.SIGTERM,
                         debug=True)
    assert CUT_LINE in run["log"], run["log"][-3000:]
    doc = json.loads(state_file.read_text())
    assert len(doc["edges"]) == grid_600["edges"]


def test_inside_one_long_update(backend_node, grid_1500, tmp_path):
    """RRR folds every edge in one update with its work unbounded, ~3.5 s of GTSAM without a question
    in between: the worker cannot come back in time, the node persists the edges (what a restart
    replays) and exits without it."""
    world = grid_1500
    state_file = tmp_path / "state.json"

    def persisted() -> int:
        try:
            return len(json.loads(state_file.read_text())["edges"])
        except (OSError, ValueError, KeyError):
            return -1

    def folding(ros, node):  # every edge persisted (the worker writes in the idle second before its flush), then computing
        assert not _log_has(node, FLUSH_LINE), "the update ended before the state was seen\n" + node.log()[-3000:]
        return persisted() == world["edges"] and _computing(node.proc.pid)

    run = _stop_in_state(tmp_path, "long_update", "rrr",
                         {**ONE_FLUSH, **RRR_LONG, "persist_path": str(state_file), "persist_period": 0.5,
                          "flush_timeout": 1.5}, world["messages"], folding, signal.SIGTERM, debug=True)
    assert LEFT_LINE in run["log"] and FLUSH_LINE not in run["log"], run["log"][-3000:]
    doc = json.loads(state_file.read_text())  # the write at shutdown
    assert len(doc["edges"]) == world["edges"] and "unfinished" in doc
