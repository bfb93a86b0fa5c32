"""msg_adapters.outputs with both message libraries: rclpy's classes and rosbags' Jazzy dataclasses."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from msg_adapters.edges import odometry_to_edge, path_to_poses
from msg_adapters.outputs import (ACCEPTED_RGB, MARKER_ID_ACCEPTED, MARKER_ID_REJECTED, MIN_ALPHA, REJECTED_RGB,
                                  Status, decision_message, diagnostics_message, diagnostics_values,
                                  latency_summary, marker_array, path_message, path_xy)
from msg_adapters.types import default_rosbags_types, rclpy_types
from robust_backend.core.edges import Edge, EdgeKind


def _serialize(types, msg, name):
    """Round trip through CDR: proves every field has the type its library wants."""
    if types.flavour == "rosbags":
        ts = types.typestore
        return ts.deserialize_cdr(ts.serialize_cdr(msg, name), name)
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


@pytest.fixture(params=["rclpy", "rosbags"])
def types(request):
    return rclpy_types() if request.param == "rclpy" else default_rosbags_types()


def _poses():
    return {10: gtsam.Pose2(0, 0, 0), 11: gtsam.Pose2(1, 0, 0.5), 12: gtsam.Pose2(2, 1, -3.0)}


def test_path_is_in_keyframe_order_with_stamps(types):
    poses = _poses()
    stamps = {10: 1.0, 11: 1.5, 12: 2.25}
    msg = _serialize(types, path_message(types, [10, 11, 12, 13], poses, stamps, "map"), "nav_msgs/msg/Path")
    assert msg.header.frame_id == "map"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (2, 250_000_000)
    assert len(msg.poses) == 3  # 13 has no estimate yet
    assert [p.header.frame_id for p in msg.poses] == ["map"] * 3
    assert [p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in msg.poses] == pytest.approx([1.0, 1.5, 2.25])
    np.testing.assert_allclose(path_xy(msg), [[0, 0], [1, 0], [2, 1]])
    back = path_to_poses(msg, 2)  # a foreign-style path: numbered by position
    assert back[2].theta() == pytest.approx(-3.0)


def test_path_3d(types):
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0]))
    msg = _serialize(types, path_message(types, [0], {0: pose}, {0: 0.0}, "world"), "nav_msgs/msg/Path")
    p = msg.poses[0].pose
    assert (p.position.x, p.position.y, p.position.z) == (1.0, 2.0, 3.0)
    q = pose.rotation().toQuaternion()
    assert (p.orientation.w, p.orientation.x) == pytest.approx((q.w(), q.x()))


def test_decision_is_the_loop_closure_edge(types):
    info = np.diag([100.0, 100.0, 400.0])
    edge = Edge(17, 3, gtsam.Pose2(0.5, -0.25, 0.1), info, EdgeKind.LOOP_CLOSURE, 1.7)
    msg = _serialize(types, decision_message(types, edge), "nav_msgs/msg/Odometry")
    assert (msg.header.frame_id, msg.child_frame_id) == ("17", "3")
    back = odometry_to_edge(msg, 2, EdgeKind.LOOP_CLOSURE)
    assert (back.source, back.target, back.stamp) == (17, 3, 1.7)
    assert back.measurement.equals(edge.measurement, 1e-12)
    np.testing.assert_allclose(back.information, info)


def test_markers_accepted_green_rejected_red_weight_as_alpha(types):
    a, b, c = gtsam.Pose2(0, 0, 0), gtsam.Pose2(1, 2, 0), gtsam.Pose2(3, 4, 0)
    segments = [(True, 1.0, a, b), (True, 0.4, b, c), (False, 0.0, a, c), (False, 0.9, c, b)]
    msg = _serialize(types, marker_array(types, segments, "map", 3.0, 0.1), "visualization_msgs/msg/MarkerArray")
    acc, rej = msg.markers
    assert (acc.id, rej.id) == (MARKER_ID_ACCEPTED, MARKER_ID_REJECTED)
    assert acc.type == rej.type == 5 and acc.action == 0  # LINE_LIST, ADD
    assert acc.header.frame_id == "map" and acc.scale.x == pytest.approx(0.1)
    assert len(acc.points) == 4 and len(rej.points) == 4 and len(acc.colors) == 4
    assert [(p.x, p.y) for p in acc.points] == [(0, 0), (1, 2), (1, 2), (3, 4)]
    assert [c.a for c in acc.colors] == pytest.approx([1.0, 1.0, 0.4, 0.4])
    assert [c.a for c in rej.colors] == pytest.approx([1.0, 1.0, max(MIN_ALPHA, 0.1), max(MIN_ALPHA, 0.1)])
    assert (acc.colors[0].r, acc.colors[0].g) == pytest.approx(ACCEPTED_RGB[:2])
    assert (rej.colors[0].r, rej.colors[0].g) == pytest.approx(REJECTED_RGB[:2])


def test_markers_empty(types):
    msg = _serialize(types, marker_array(types, [], "map", 0.0), "visualization_msgs/msg/MarkerArray")
    assert [len(m.points) for m in msg.markers] == [0, 0]


def test_diagnostics(types):
    status = Status(mode="sc", dim=2, keyframes=100, loop_closures=20, accepted=15, rejected=4, pending=1,
                    updates=10, queue_length=3, update_seconds=[0.01, 0.02, 0.5],
                    counters={"duplicate": 2, "not_finite": 1})
    msg = _serialize(types, diagnostics_message(types, status, 12.5, "/backend_node"),
                     "diagnostic_msgs/msg/DiagnosticArray")
    values = diagnostics_values(msg)
    assert values["mode"] == "sc" and values["keyframes"] == "100"
    assert values["loop_closures_accepted"] == "15" and values["loop_closures_rejected"] == "4"
    assert values["loop_closures_pending"] == "1" and values["queue_length"] == "3"
    assert values["rejected_edges.duplicate"] == "2" and values["rejected_edges.not_finite"] == "1"
    assert float(values["update_latency_max_s"]) == pytest.approx(0.5)
    assert float(values["update_latency_last_s"]) == pytest.approx(0.5)
    level = msg.status[0].level
    assert (level if isinstance(level, int) else level[0]) == 1  # WARN: edges were refused


def test_latency_summary():
    assert latency_summary([]) == {"last": 0.0, "p50": 0.0, "p99": 0.0, "max": 0.0}
    s = latency_summary([float(i) for i in range(1, 101)])
    assert s["last"] == 100 and s["max"] == 100 and s["p50"] == pytest.approx(50.5)
    assert math.isclose(s["p99"], 99.01)
