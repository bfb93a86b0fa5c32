"""The odom input end to end: backend_node (real rclpy, loopback, private domain) fed by the
simulated robot (raw odometry + loop closures by stamp), with every bad odom message and every bad
loop closure by stamp slipped in. Each is refused once with its reason (a WARN line, a counter) and
the node goes on: every keyframe announced and in the path, as accurate as the same world fed as
keyframe edges, and map_to_odom * last odom == pose."""
from __future__ import annotations

import copy
import math

import gtsam
import numpy as np
import pytest

from robust_backend.tools import live_run as H

pytest.importorskip("rclpy")
if H.executable("backend_node") is None:
    pytest.skip("backend_node not installed (pip install -e . --no-deps)", allow_module_level=True)

from msg_adapters.edges import msg_to_pose, msg_to_stamp, stamp_to_ns  # noqa: E402
from msg_adapters.odom import stamp_name  # noqa: E402
from msg_adapters.types import rclpy_types  # noqa: E402
from robust_backend.datasets import robot_sim, synthetic  # noqa: E402
from robust_backend.tools import robot_run as R  # noqa: E402
from robust_backend.tools.simulate_robot import loop_message, make_world, odom_message  # noqa: E402

POSES = 100


def _bad_inputs(sim: robot_sim.RobotSim, types, position: int):
    """(reason, topic, message) of each bad input, to go in before the timeline's ``position``."""
    timeline = robot_sim.timeline(sim)
    t, kind, sample = timeline[position]
    assert kind == "odom"
    good = odom_message(types, robot_sim.Sample(t - 0.02, sample.pose, sample.covariance, sample.truth))

    def odom(**changes):
        m = copy.deepcopy(good)
        if "covariance" in changes:
            m.pose.covariance = np.asarray(changes["covariance"], dtype=float).reshape(36)
        if "stamp" in changes:
            m.header.stamp.sec, m.header.stamp.nanosec = int(changes["stamp"]), 0
        if "frame" in changes:
            m.header.frame_id = changes["frame"]
        return m

    cov = np.array(sample.covariance)
    nan, non_pd = cov.copy(), cov.copy()
    nan[0, 0] = math.nan
    non_pd[0, 0] = -1.0
    loop = sim.loop_closures()[0]

    def stamped(a: str, b: str):
        m = loop_message(types, loop, 2)
        m.header.frame_id, m.child_frame_id = a, b
        return m

    return [
        ("odom_zero_covariance", "odom", odom(covariance=np.zeros(36))),
        ("odom_not_finite", "odom", odom(covariance=nan)),
        ("odom_not_positive_definite", "odom", odom(covariance=non_pd)),
        ("odom_time_backwards", "odom", odom(stamp=sim.t0)),
        ("odom_wrong_frame", "odom", odom(frame="map")),
        ("stamp_too_old", "loop_closures", stamped(stamp_name(sim.t0 - 100.0), stamp_name(t - 1.0))),
        ("stamp_too_new", "loop_closures", stamped(stamp_name(sim.t0 + 1.0), stamp_name(t + 1.0e5))),
        ("bad_stamp_name", "loop_closures", stamped("@12.5 s", stamp_name(t - 1.0))),
        ("mixed_odometry", "odometry_edges", stamped("3", "4")),  # an odometry edge beside the odom input
    ]


def test_bad_odom_and_stamp_loop_closures_are_refused_and_the_map_goes_on(tmp_path):
    sim = robot_sim.RobotSim(make_world("synthetic_grid", POSES, 0.0, "random", 0), rate=20.0)
    types = rclpy_types()
    position = len(robot_sim.timeline(sim)) // 3
    bad = _bad_inputs(sim, types, position)
    run = R.run(sim, "gauss", tmp_path, params={**R.ALIGNED, "keyframe.stamp_wait": 1.0},
                inserts=[(position, topic, msg) for _, topic, msg in bad])
    assert run.finished, f"{run.recording.diagnostics}\n{run.log[-3000:]}"
    assert run.returncode == 0 and "Traceback" not in run.log and "ERROR" not in run.log, run.log[-3000:]
    d = run.recording.diagnostics
    for reason, _, _ in bad:
        lines = [ln for ln in run.log.splitlines() if f"[{reason}]" in ln]
        assert len(lines) == 1 and "WARN" in lines[0], (reason, lines)
        assert d.get(f"rejected_edges.{reason}") == "1", (reason, d)
    assert "(waited " in next(ln for ln in run.log.splitlines() if "[stamp_too_new]" in ln)  # after odometry went silent

    # every keyframe announced once, in order, at the world's pose times, with its odometry pose
    announced = run.recording.keyframes
    assert [m.child_frame_id for m in announced] == [str(i) for i in range(POSES)]
    assert all(m.header.frame_id == "odom" for m in announced)
    for i, m in enumerate(announced):
        assert msg_to_stamp(m.header.stamp) == sim.time_of(i)
        assert np.allclose(msg_to_pose(m.pose.pose, 2).matrix(), sim.odom[i].matrix(), atol=1e-9)
    assert d["odom_edges_from_growth"] == str(POSES - 1) and d["stamp_loops_corrected"] == "0"
    path = run.recording.paths[-1][1]  # each path pose at its keyframe's time, keyframe 0's own included
    assert [msg_to_stamp(p.header.stamp) for p in path.poses] == [sim.time_of(i) for i in range(POSES)]

    s = R.scores(run, sim, "gauss")
    print(f"\nodom input, gauss: path RMSE {s['path_rmse_m']:.4f} m, as keyframe edges {s['edges_rmse_m']:.4f} m, "
          f"pose stream {s['pose_rmse_m']:.3f} m, map_to_odom error {s['map_to_odom_error']:.1e}")
    # the node's edges are the world's: the same graph, the same estimate (the issue asks 5 %)
    assert s["keyframes"] == POSES and s["ratio"] == pytest.approx(1.0, abs=1e-3)
    assert s["map_to_odom_error"] < 1e-6
    assert s["pose_messages"] == len(list(sim.samples())) + 1  # one `pose` per accepted odom message


def test_default_keyframes_correct_the_stamped_loop_closures(tmp_path):
    """The node's own keyframe spacing (distance / angle) does not fall on the world's poses: every
    loop closure by stamp is mapped to its nearest keyframe and corrected by the odometry between;
    with 10 % false loop closures (dcs) the map is no worse than the world fed as keyframe edges."""
    sim = robot_sim.RobotSim(make_world("synthetic_grid", POSES, 0.1, "random", 0), rate=20.0)
    run = R.run(sim, "dcs", tmp_path)
    assert run.finished and run.returncode == 0, run.log[-3000:]
    assert "ERROR" not in run.log and "[WARN]" not in run.log, run.log[-3000:]
    d = run.recording.diagnostics
    assert int(d["keyframes"]) == R.expected_keyframes(sim) != POSES
    assert d["stamp_loops_corrected"] == str(len(sim.loop_closures())) == d["loop_closures"]
    s = R.scores(run, sim, "dcs")
    print(f"\nodom input, dcs, default keyframes: path RMSE {s['path_rmse_m']:.4f} m, as keyframe edges "
          f"{s['edges_rmse_m']:.4f} m, map_to_odom error {s['map_to_odom_error']:.1e}")
    assert s["path_rmse_m"] <= 1.05 * s["edges_rmse_m"]
    assert s["map_to_odom_error"] < 1e-6


def test_3d_odom_input(tmp_path):
    """dim 3: keyframes from Pose3 odometry (distance / angle), loop closures by stamp corrected,
    the path as accurate as the world fed as keyframe edges, map_to_odom * odom == pose."""
    sim = robot_sim.RobotSim(synthetic.helix_world(), rate=10.0)
    run = R.run(sim, "gauss", tmp_path, params={"dim": 3})
    assert run.finished and run.returncode == 0, run.log[-3000:]
    assert "ERROR" not in run.log and "[WARN]" not in run.log, run.log[-3000:]
    d = run.recording.diagnostics
    assert d["dim"] == "3" and int(d["keyframes"]) == R.expected_keyframes(sim, {"dim": 3})
    assert d["loop_closures"] == str(len(sim.loop_closures())) and int(d["stamp_loops_corrected"]) > 0
    assert d["odom_edges_from_growth"] == str(int(d["keyframes"]) - 1)
    s = R.scores(run, sim, "gauss")
    print(f"\nodom input, 3D helix, gauss: {s['keyframes']} keyframes, path RMSE {s['path_rmse_m']:.4f} m, as keyframe "
          f"edges {s['edges_rmse_m']:.4f} m, map_to_odom error {s['map_to_odom_error']:.1e}")
    assert s["path_rmse_m"] <= 1.05 * s["edges_rmse_m"]
    assert s["map_to_odom_error"] < 1e-6


def test_map_to_odom_is_broadcast_on_tf(tmp_path):
    """With tf2_msgs importable (a Jazzy install, or `make tf2-msgs` in the venv) the node
    broadcasts map -> odom on /tf with every `pose`, stamped as its odom message: /tf's transform
    composed with that odom message's pose is the `pose` the node published for it."""
    pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs is not on PyPI: `make tf2-msgs` builds it into the venv")
    from msg_adapters.odom import transform_to_pose

    sim = robot_sim.RobotSim(make_world("synthetic_grid", 60, 0.1, "random", 0), rate=20.0)
    run = R.run(sim, "consensus", tmp_path)
    assert run.finished and run.returncode == 0, run.log[-3000:]
    assert "tf2_msgs is not importable" not in run.log and "ERROR" not in run.log, run.log[-3000:]
    def ns(header) -> int:  # a message's stamp as the integer nanoseconds the samples' times map to
        return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec

    sent = {stamp_to_ns(s.stamp): s.pose for s in [*sim.samples(), run.extra["still"]]}
    poses = {ns(m.header): msg_to_pose(m.pose.pose, 2) for _, m in run.recording.poses}
    tf = run.recording.tf
    assert len(tf) == len(poses) == len(run.recording.poses) > 0
    worst = 0.0
    for msg in tf:
        (transform,) = msg.transforms
        assert (transform.header.frame_id, transform.child_frame_id) == ("map", "odom")
        stamp = ns(transform.header)
        composed = transform_to_pose(transform, 2).compose(sent[stamp])
        worst = max(worst, float(np.max(np.abs(gtsam.Pose2.Logmap(poses[stamp].between(composed))))))
    print(f"\n/tf: {len(tf)} map -> odom broadcasts, one per pose; max |tf * odom - pose| {worst:.1e}")
    assert worst < 1e-9
    # the correction moved: /tf follows map_to_odom, not one fixed transform
    first, last = (transform_to_pose(m.transforms[0], 2) for m in (tf[0], tf[-1]))
    assert np.max(np.abs(gtsam.Pose2.Logmap(first.between(last)))) > 1e-3
