"""One run of backend_node fed by the simulated robot (odom + loop closures by stamp), and its
scores: final path and `pose` stream against ground truth, beside the same world fed as keyframe
edges offline; the map_to_odom check. Used by the odom tests, `make demo` and benchmarks/odom_latency.py.

rclpy is imported inside the functions that need it (through live_run).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..core.edges import EdgeKind, Pose, pose_position
from ..core.graph import BackendSettings
from ..datasets import robot_sim
from ..datasets.stream import Stream
from ..evaluation.metrics import position_rmse
from ..evaluation.run import run_stream
from . import live_run as H
from .simulate_robot import drive, odom_message

#: keyframes on the world's own steps: the node's edges are then the world's (the comparison run)
ALIGNED = {"keyframe.distance": 1.0e6, "keyframe.angle": 1.0e6, "keyframe.period": 1.0}


@dataclass
class RobotRun:
    recording: H.Recording
    log: str
    returncode: int
    finished: bool
    seconds: float  # wall time of the drive
    extra: Dict[str, Any] = field(default_factory=dict)


def world_stream(sim: robot_sim.RobotSim) -> Stream:
    """The world as keyframe edges in the order a robot meets them, on the simulated clock."""
    edges = robot_sim.keyframe_edges(sim.world, sim)
    false = set(sim.world.false_loop_closures)
    order = sorted(range(len(edges)), key=lambda i: (edges[i].stamp, edges[i].kind is EdgeKind.LOOP_CLOSURE))
    return Stream([edges[i] for i in order], [i in false for i in order],
                  {k: sim.time_of(k) for k in range(sim.n)})


def run(sim: robot_sim.RobotSim, mode: str, workdir: Path, params: Optional[Dict[str, Any]] = None,
        speedup: float = 0.0, timeout: float = 120.0, inserts: Sequence[Tuple[int, str, Any]] = (),
        n_keyframes: Optional[int] = None, n_lc: Optional[int] = None) -> RobotRun:
    """backend_node in ``mode`` fed by ``sim`` at ``speedup`` (0 = as fast as possible), ``inserts``
    ((position in the timeline, topic, message)) slipped in; waits for ``n_keyframes`` keyframes
    (default: the world's poses) and ``n_lc`` loop closures in the graph, then one more odom message
    (the robot standing still) to see the last correction applied; stops the node."""
    from msg_adapters.types import rclpy_types

    workdir.mkdir(parents=True, exist_ok=True)
    domain = H.private_domain()
    node = H.NodeProcess(domain, {"mode": mode, **H.FAST, **(params or {})}, workdir / f"node_{mode}.log")
    types = rclpy_types()
    ros, rec, finished, seconds = None, H.Recording(), False, 0.0
    extra: Dict[str, Any] = {}
    n_keyframes = expected_keyframes(sim, params) if n_keyframes is None else n_keyframes
    n_lc = len(sim.loop_closures()) if n_lc is None else n_lc
    try:
        ros = H.Ros(domain)
        pubs = dict(zip(("odom", "loop_closures", "odometry_edges"), ros.odom_publishers(depth=100000)))
        ros.wait_for_node()
        by_position = {}
        for position, topic, msg in inserts:
            by_position.setdefault(position, []).append((topic, msg))
        count = [0]
        sent: Dict[int, float] = {}  # odom stamp (ns) -> when it was published (the latency benchmark)

        def publish(topic: str, msg: Any) -> None:
            for t, m in by_position.get(count[0], []):
                pubs[t].publish(m)
            count[0] += 1
            if topic in pubs:  # (not ground_truth)
                if topic == "odom":
                    sent[_stamp(msg)] = time.monotonic()
                pubs[topic].publish(msg)

        start = time.monotonic()
        drive(sim, publish, types, speedup)
        seconds = time.monotonic() - start
        finished = ros.wait_until(_done(n_keyframes, n_lc), timeout)
        last = list(sim.samples())[-1]
        still = robot_sim.Sample(last.stamp + 0.5, last.pose, last.covariance, last.truth)
        pubs["odom"].publish(odom_message(types, still))
        ros.wait_until(lambda r: bool(r.poses) and _stamp(r.poses[-1][1]) == _ns(still.stamp), 10.0)
        extra["still"], extra["odom_sent"] = still, sent
        rec = ros.snapshot()
    finally:
        if ros is not None:
            ros.close()
        rc = node.stop()
    return RobotRun(rec, node.log(), rc, finished, seconds, extra)


def expected_keyframes(sim: robot_sim.RobotSim, params: Optional[Dict[str, Any]] = None) -> int:
    """How many keyframes the node's keyframer makes of ``sim`` with these parameters (run here)."""
    from msg_adapters.odom import OdomSample

    from ..live import parameters as P
    from ..live.keyframer import Keyframer

    values = {s.name: s.default for s in P.node_parameters()}
    values.update(params or {})
    kf = Keyframer(sim.world.dim, P.keyframe_settings(values))
    for s in sim.samples():
        kf.offer(OdomSample(s.stamp, "odom", s.pose, s.covariance))
    return len(kf.keyframes)


def _done(n_keyframes: int, n_lc: int):
    def check(rec: H.Recording) -> bool:
        d = rec.diagnostics or {}
        return (bool(rec.paths) and len(rec.paths[-1][1].poses) == n_keyframes and d.get("queue_length") == "0"
                and d.get("keyframes") == str(n_keyframes) and d.get("loop_closures") == str(n_lc))
    return check


def _ns(seconds: float) -> int:
    from msg_adapters.edges import stamp_to_ns

    return stamp_to_ns(seconds)


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def path_rmse(run: RobotRun, sim: robot_sim.RobotSim, dim: int = 2) -> float:
    """RMSE of the final path's keyframes against the ground truth at their times. The times come
    from the `keyframes` announcements: the path stamps keyframe 0 with the first odometry edge's
    time (the Backend's convention, made for edge input where keyframe 0's own time is not sent)."""
    from msg_adapters.edges import msg_to_stamp

    times = {int(m.child_frame_id): msg_to_stamp(m.header.stamp) for m in run.recording.keyframes}
    est = poses_of(run, dim)
    return position_rmse(est, {i: sim.truth_at(times[i]) for i in est if i in times})


def pose_rmse(run: RobotRun, sim: robot_sim.RobotSim, dim: int = 2) -> float:
    """RMSE of every `pose` message (causal: the estimate when it was published) against ground truth."""
    from msg_adapters.edges import msg_to_pose, msg_to_stamp

    errors = [np.sum((pose_position(msg_to_pose(m.pose.pose, dim)) - pose_position(
        sim.truth_at(msg_to_stamp(m.header.stamp)))) ** 2) for _, m in run.recording.poses]
    return math.sqrt(float(np.mean(errors))) if errors else math.nan


def correction_error(run: RobotRun, dim: int = 2) -> float:
    """max |map_to_odom * last odom - last pose| (translation m and rotation rad), the last
    map_to_odom message against the `pose` of the odom message sent after the run."""
    from msg_adapters.edges import msg_to_pose
    from msg_adapters.odom import transform_to_pose

    still = run.extra["still"]
    pose = msg_to_pose(run.recording.poses[-1][1].pose.pose, dim)
    composed = transform_to_pose(run.recording.map_to_odom[-1], dim).compose(still.pose)
    return float(np.max(np.abs(type(pose).Logmap(pose.between(composed)))))


def offline_rmse(sim: robot_sim.RobotSim, mode: str) -> float:
    """The same world fed as keyframe edges through the same Backend offline (what the live edge
    topics reproduce to 1e-6, test_node_live), RMSE against ground truth."""
    result = run_stream(world_stream(sim), mode, BackendSettings(dim=sim.world.dim))
    return position_rmse(result.poses, sim.world.ground_truth)


def scores(run: RobotRun, sim: robot_sim.RobotSim, mode: str) -> Dict[str, Any]:
    """The numbers one run is judged by."""
    d = run.recording.diagnostics or {}
    dim = sim.world.dim
    live = path_rmse(run, sim, dim)
    offline = offline_rmse(sim, mode)
    return {"mode": mode, "poses": sim.n, "keyframes": int(d.get("keyframes", 0)),
            "loop_closures": len(sim.loop_closures()), "path_rmse_m": live, "edges_rmse_m": offline,
            "ratio": live / offline if offline else math.nan, "pose_rmse_m": pose_rmse(run, sim, dim),
            "map_to_odom_error": correction_error(run, dim), "pose_messages": len(run.recording.poses),
            "drive_s": run.seconds}


def pose_latencies(run: RobotRun) -> List[float]:
    """s from each odom message published to its `pose` received (same process, same clock)."""
    sent = run.extra.get("odom_sent", {})
    return [arrival - sent[_stamp(m)] for arrival, m in run.recording.poses if _stamp(m) in sent]


def poses_of(run: RobotRun, dim: int = 2) -> Dict[int, Pose]:
    """Keyframe index -> pose of the final path."""
    from msg_adapters.edges import msg_to_pose

    return {i: msg_to_pose(p.pose, dim) for i, p in enumerate(run.recording.paths[-1][1].poses)}
