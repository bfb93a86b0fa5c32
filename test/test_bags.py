"""Bags: the edge encoding, dataset_to_bag, evaluate --bag and play_bag against real rclpy.

Decoding is checked with readers that share no code with the writer: `mcap` + `mcap_ros2`
(from the MCAP schema alone) and rclpy's own CDR (`rclpy.serialization`). The Manhattan test
skips when the data is absent; everything else runs on the synthetic worlds.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Dict, List

import gtsam
import numpy as np
import pytest
import yaml

from msg_adapters import AdapterError
from msg_adapters.edges import (edge_to_odometry, msg_to_pose, odometry_to_edge, path_to_poses, pose_to_msg,
                                poses_to_path)
from msg_adapters.types import rclpy_types, rosbags_types
from msg_adapters import wire
from robust_backend.datasets import bag_layout as L
from robust_backend.datasets.bag_source import read_bag
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.evaluation.sources import load_dataset, with_outliers
from robust_backend.tools import dataset_to_bag, evaluate
from robust_backend.tools import live_run as H

ROOT = Path(__file__).resolve().parents[1]
RB = rosbags_types()
RC = rclpy_types()


def _manhattan_or_skip():
    from robust_backend.datasets.catalogue import DatasetNotFound

    try:
        return load_dataset("manhattan")
    except DatasetNotFound as err:
        pytest.skip(f"manhattan not available: {err}")


def make_bag(tmp_path: Path, source: str, *extra: str, name: str = "bag") -> Path:
    out = tmp_path / name
    assert dataset_to_bag.main([source, str(out), "--quiet", *extra]) == 0
    return out


def mcap_file(bag: Path) -> Path:
    (path,) = bag.glob("*.mcap")
    return path


def decode_all_independently(bag: Path) -> Dict[str, list]:
    """Every message via mcap + mcap_ros2 (schema-driven, no rosbags)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: Dict[str, list] = {}
    with open(mcap_file(bag), "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, decoded, message.data))
    return out


# ------------------------------------------------------------------ msg_adapters
def _edge2(theta=0.7, info=None, stamp=12.3):
    info = np.diag([44.72135955, 44.72135955, 131.312254]) if info is None else info
    return Edge(3, 17, gtsam.Pose2(1.25, -0.5, theta), info, EdgeKind.LOOP_CLOSURE, stamp)


@pytest.mark.parametrize("types", [RB, RC], ids=["rosbags", "rclpy"])
def test_2d_edge_round_trip(types):
    rng = np.random.default_rng(3)
    for theta in rng.uniform(-math.pi, math.pi, 200):
        edge = _edge2(float(theta))
        msg = edge_to_odometry(edge, types)
        assert (msg.header.frame_id, msg.child_frame_id) == ("3", "17")
        assert msg.pose.pose.position.z == 0.0 and msg.pose.pose.orientation.x == 0.0
        back = odometry_to_edge(msg, 2, EdgeKind.LOOP_CLOSURE)
        assert (back.source, back.target, back.kind, back.stamp) == (3, 17, EdgeKind.LOOP_CLOSURE, 12.3)
        o = msg.pose.pose.orientation
        assert wire.quaternion_yaw(o.x, o.y, o.z, o.w) == edge.measurement.theta()  # the yaw is bit-exact
        assert np.allclose(back.measurement.matrix(), edge.measurement.matrix(), rtol=0, atol=2e-16)
        assert back.measurement.x() == 1.25 and back.measurement.y() == -0.5
        assert np.array_equal(back.information, edge.information)  # diagonal: bit-exact here


def test_2d_covariance_layout_and_unused_slots_ignored():
    full = np.array([[10.0, 1.0, 0.5], [1.0, 20.0, 0.2], [0.5, 0.2, 30.0]])
    msg = edge_to_odometry(_edge2(info=full), RB)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert np.allclose(cov[np.ix_([0, 1, 5], [0, 1, 5])], np.linalg.inv(full), rtol=1e-14, atol=0)
    assert [cov[i, i] for i in (2, 3, 4)] == [wire.UNUSED_VARIANCE] * 3
    assert not np.any(cov[np.ix_([0, 1, 5], [2, 3, 4])])
    # a foreign 2D front-end writing zeros (or anything) into the unused slots is fine
    cov[2, 2], cov[3, 4], cov[4, 3] = 0.0, -5.0, -5.0
    msg.pose.covariance = cov.reshape(36)
    back = odometry_to_edge(msg, 2, "loop_closure")
    assert np.allclose(back.information, full, rtol=1e-13)


def test_3d_edge_round_trip_and_ros_order():
    rot = gtsam.Rot3.Ypr(0.3, -0.2, 0.1)
    info = np.diag([400.0, 400.0, 99.0, 10.0, 10.0, 10.0])  # GTSAM order: rotation first
    info[0, 3] = info[3, 0] = 1.5
    edge = Edge(0, 1, gtsam.Pose3(rot, np.array([1.0, 2.0, 3.0])), info, EdgeKind.ODOMETRY, 0.1)
    msg = edge_to_odometry(edge, RC)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert np.allclose(np.linalg.inv(cov)[:3, :3], info[3:, 3:], rtol=1e-12)  # translation first in ROS
    back = odometry_to_edge(msg, 3, EdgeKind.ODOMETRY)
    assert np.allclose(back.measurement.matrix(), edge.measurement.matrix(), atol=1e-15)
    assert np.allclose(back.information, info, rtol=1e-13)


def test_adapter_errors_have_reasons():
    good = edge_to_odometry(_edge2(), RB)

    def broken(change):
        msg = edge_to_odometry(_edge2(), RB)
        change(msg)
        with pytest.raises(AdapterError) as info:
            odometry_to_edge(msg, 2, EdgeKind.LOOP_CLOSURE)
        return info.value.reason

    assert odometry_to_edge(good, 2, EdgeKind.LOOP_CLOSURE).target == 17
    assert broken(lambda m: setattr(m.header, "frame_id", "kf_3")) == "bad_frame_id"
    assert broken(lambda m: setattr(m, "child_frame_id", "")) == "bad_frame_id"
    assert broken(lambda m: setattr(m.pose.pose.position, "x", float("nan"))) == "not_finite"
    assert broken(lambda m: setattr(m.pose.pose.orientation, "w", 3.0)) == "bad_quaternion"

    def negative(m):
        m.pose.covariance[0] = -1.0

    def nan_cov(m):
        m.pose.covariance[35] = float("nan")

    assert broken(negative) == "not_positive_definite"
    assert broken(nan_cov) == "not_finite"


def test_path_round_trip_by_id():
    poses = {k: gtsam.Pose2(float(k), -float(k), 0.1 * k) for k in (5, 0, 2)}
    msg = poses_to_path(poses, RB, {0: 0.0, 2: 0.2, 5: 0.5}, frame_id="map")
    assert msg.header.frame_id == "map" and [p.header.frame_id for p in msg.poses] == ["0", "2", "5"]
    back = path_to_poses(msg, 2)
    assert sorted(back) == [0, 2, 5]
    assert all(np.allclose(back[k].matrix(), poses[k].matrix(), rtol=0, atol=2e-16) for k in poses)
    assert all(back[k].x() == poses[k].x() for k in poses)
    assert np.allclose(msg_to_pose(pose_to_msg(poses[5], RC), 2).matrix(), poses[5].matrix(), rtol=0, atol=2e-16)


# ------------------------------------------------------------------ dataset_to_bag
@pytest.fixture(scope="module")
def ring_bag(tmp_path_factory) -> Path:
    return make_bag(tmp_path_factory.mktemp("ring"), "synthetic_ring", "--outliers", "20", "--seed", "1")


def test_bag_metadata_is_jazzy_mcap_with_qos(ring_bag):
    meta = yaml.safe_load((ring_bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == [mcap_file(ring_bag).name]
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == {L.ODOMETRY_TOPIC, L.LOOP_CLOSURE_TOPIC, L.FALSE_LOOP_CLOSURE_TOPIC,
                           L.GROUND_TRUTH_PATH_TOPIC, L.DATASET_INFO_TOPIC}
    for name in (L.ODOMETRY_TOPIC, L.LOOP_CLOSURE_TOPIC):
        (qos,) = topics[name]["topic_metadata"]["offered_qos_profiles"]
        assert (qos["reliability"], qos["durability"], qos["history"]) == ("reliable", "volatile", "keep_last")
        assert qos["depth"] == L.EDGE_DEPTH
        assert topics[name]["topic_metadata"]["type"] == "nav_msgs/msg/Odometry"
        assert topics[name]["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    for name in (L.FALSE_LOOP_CLOSURE_TOPIC, L.GROUND_TRUTH_PATH_TOPIC, L.DATASET_INFO_TOPIC):
        (qos,) = topics[name]["topic_metadata"]["offered_qos_profiles"]
        assert (qos["reliability"], qos["durability"]) == ("reliable", "transient_local")
    assert topics[L.FALSE_LOOP_CLOSURE_TOPIC]["topic_metadata"]["offered_qos_profiles"][0]["depth"] == 20
    info = json.loads(meta["custom_data"][L.CUSTOM_DATA_KEY])
    assert info["dataset"] == "synthetic_ring" and info["outliers"] == 20 and info["seed"] == 1 and info["dim"] == 2


def test_bag_matches_robot_stream_and_decodes_independently(ring_bag):
    from nav_msgs.msg import Odometry, Path as PathMsg
    from rclpy.serialization import deserialize_message

    dataset = with_outliers(load_dataset("synthetic_ring"), 20, "random", 10, False, 1)
    stream = robot_stream(dataset)
    msgs = decode_all_independently(ring_bag)
    odo, lcs, false = msgs[L.ODOMETRY_TOPIC], msgs[L.LOOP_CLOSURE_TOPIC], msgs[L.FALSE_LOOP_CLOSURE_TOPIC]
    assert (len(odo), len(lcs), len(false)) == (433, 46, 20)
    info = json.loads(msgs[L.DATASET_INFO_TOPIC][0][1].data)
    assert info["format"] == L.INFO_FORMAT and info["ground_truth_in_graph_frame"] is True

    # bag order = delivery order; log time = header stamp = newer keyframe's time
    by_time = sorted(odo + lcs, key=lambda m: m[0])  # stable: ties keep file order
    expected = [e for e in stream.edges]
    assert len(by_time) == len(expected)
    odo_iter, lc_iter = iter(odo), iter(lcs)
    for edge in expected:
        log_time, decoded, raw = next(odo_iter if edge.kind is EdgeKind.ODOMETRY else lc_iter)
        assert log_time == wire.stamp_to_ns(edge.stamp)
        assert decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec == log_time
        assert (int(decoded.header.frame_id), int(decoded.child_frame_id)) == (edge.source, edge.target)
        p = decoded.pose.pose
        assert (p.position.x, p.position.y, p.position.z) == (edge.measurement.x(), edge.measurement.y(), 0.0)
        assert math.isclose(2 * math.atan2(p.orientation.z, p.orientation.w), edge.measurement.theta(), abs_tol=1e-15)
        cov = np.asarray(decoded.pose.covariance).reshape(6, 6)
        assert np.allclose(np.linalg.inv(cov[np.ix_([0, 1, 5], [0, 1, 5])]), edge.information, rtol=1e-14)
        # the real rclpy reads the raw CDR to the same fields
        msg = deserialize_message(raw, Odometry)
        assert (msg.header.frame_id, msg.child_frame_id) == (decoded.header.frame_id, decoded.child_frame_id)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (decoded.header.stamp.sec, decoded.header.stamp.nanosec)
        assert list(msg.pose.covariance) == list(decoded.pose.covariance)
        assert (msg.pose.pose.orientation.z, msg.pose.pose.orientation.w) == (p.orientation.z, p.orientation.w)
        # ... and decodes to exactly what the offline evaluation feeds iSAM2
        back, offline = odometry_to_edge(msg, 2, edge.kind), wire.round_trip_edge(edge)
        assert (back.source, back.target, back.kind, back.stamp) == (offline.source, offline.target, offline.kind, offline.stamp)
        assert np.array_equal(back.measurement.matrix(), offline.measurement.matrix())
        assert np.array_equal(back.information, offline.information)
    # the injected edges, byte for byte, on the ground-truth topic
    injected = [raw for (_, _, raw), is_false in zip(lcs, [f for e, f in zip(stream.edges, stream.false)
                                                           if e.kind is EdgeKind.LOOP_CLOSURE]) if is_false]
    assert [raw for _, _, raw in false] == injected
    (path_entry,) = msgs[L.GROUND_TRUTH_PATH_TOPIC]
    path_msg = deserialize_message(path_entry[2], PathMsg)
    assert path_msg.header.frame_id == "map" and len(path_msg.poses) == 434
    gt = path_to_poses(path_msg, 2)
    assert all(np.allclose(gt[k].matrix(), dataset.ground_truth[k].matrix(), atol=1e-15) for k in gt)
    assert path_msg.poses[7].header.frame_id == "7" and path_msg.poses[7].header.stamp.nanosec == 700_000_000


def test_manhattan_bag_counts(tmp_path):
    _manhattan_or_skip()
    bag = make_bag(tmp_path, "manhattan", "--outliers", "100", "--policy", "random", "--seed", "1")
    msgs = decode_all_independently(bag)
    counts = {t: len(v) for t, v in msgs.items()}
    assert counts == {L.ODOMETRY_TOPIC: 3499, L.LOOP_CLOSURE_TOPIC: 2199, L.FALSE_LOOP_CLOSURE_TOPIC: 100,
                      L.GROUND_TRUTH_PATH_TOPIC: 1, L.DATASET_INFO_TOPIC: 1}
    assert len(msgs[L.GROUND_TRUTH_PATH_TOPIC][0][1].poses) == 3500
    source = read_bag(bag)
    assert sum(source.stream.false) == 100 and len(source.ground_truth) == 3500 and source.dim == 2
    assert source.info["dataset"] == "manhattan" and source.info["policy"] == "random"
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message

    for topic in (L.ODOMETRY_TOPIC, L.LOOP_CLOSURE_TOPIC, L.FALSE_LOOP_CLOSURE_TOPIC):
        for _, decoded, raw in msgs[topic]:
            msg = deserialize_message(raw, Odometry)
            assert (msg.header.frame_id, msg.child_frame_id) == (decoded.header.frame_id, decoded.child_frame_id)
            assert (msg.pose.pose.position.x, msg.pose.pose.orientation.z) == \
                (decoded.pose.pose.position.x, decoded.pose.pose.orientation.z)
            assert list(msg.pose.covariance) == list(decoded.pose.covariance)


def test_existing_output_dir_is_refused(tmp_path, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert dataset_to_bag.main(["synthetic_ring", str(out), "--quiet"]) == 1
    assert "exists already" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_missing_dataset_is_a_clear_error(tmp_path, capsys):
    out = tmp_path / "never"
    assert dataset_to_bag.main(["no_such_dataset", str(out), "--quiet"]) == 1
    assert "no_such_dataset" in capsys.readouterr().err and not out.exists()
    assert dataset_to_bag.main(["no_such_dataset", str(out), "--quiet", "--skip-missing"]) == 0
    assert not out.exists()


# ------------------------------------------------------------------ evaluate --bag
def _evaluate(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / f"eval_{len(list(tmp_path.iterdir()))}.json"
    assert evaluate.main([*args, "--quiet", "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_evaluate_bag_equals_evaluate_dataset(ring_bag, tmp_path):
    a = _evaluate(tmp_path, "--dataset", "synthetic_ring", "--outliers", "20", "--seed", "1")
    b = _evaluate(tmp_path, "--bag", str(ring_bag))
    for key in ("dataset", "outliers", "policy", "seed", "poses", "loop_closures", "accepted", "rejected",
                "precision", "recall", "false_accepted", "true_rejected", "updates", "dim"):
        assert a[key] == b[key], key
    assert b["rmse_m"] == a["rmse_m"]  # bit for bit: both feed iSAM2 the decoded edges


@pytest.mark.long
def test_evaluate_manhattan_bag_equals_evaluate_dataset(tmp_path):
    """Issue 3: the manhattan + 100 random outliers (seed 1) bag scores exactly as the dataset does.
    In `consensus` (8 s a run; `gauss`, destroyed by the outliers, took 30 s for the same check)."""
    _manhattan_or_skip()
    bag = make_bag(tmp_path, "manhattan", "--outliers", "100", "--policy", "random", "--seed", "1", name="m100")
    a = _evaluate(tmp_path, "--dataset", "manhattan", "--outliers", "100", "--policy", "random", "--seed", "1",
                  "--mode", "consensus")
    b = _evaluate(tmp_path, "--bag", str(bag), "--mode", "consensus")
    for key in ("poses", "loop_closures", "accepted", "rejected", "precision", "recall", "false_accepted",
                "true_rejected", "updates"):
        assert a[key] == b[key], key
    assert (b["poses"], b["loop_closures"], b["false_accepted"]) == (3500, 2199, 0)
    assert b["rmse_m"] < 1.25  # the outlier-free optimum is 1.18 m
    assert abs(b["rmse_m"] - a["rmse_m"]) <= 1e-9


def test_evaluate_bag_rejects_outlier_options(ring_bag):
    with pytest.raises(SystemExit, match="already holds"):
        evaluate.main(["--bag", str(ring_bag), "--outliers", "5", "--quiet"])


# ------------------------------------------------------------------ play_bag
def _domain() -> int:
    return H.private_domain()  # locked: a parallel test (pytest -n 2) never shares it


def _env(domain: int) -> Dict[str, str]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    env.pop("ROS_STATIC_PEERS", None)
    return env


def _play(bag: Path, domain: int, *extra: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "robust_backend.tools.play_bag", str(bag), *extra]
    return subprocess.run(cmd, env=_env(domain), capture_output=True, text=True, timeout=timeout, cwd=str(ROOT))


def test_play_bag_delivers_every_message(ring_bag, tmp_path, monkeypatch):
    expected = {L.ODOMETRY_TOPIC: 433, "/replayed/loop_closures": 46, L.FALSE_LOOP_CLOSURE_TOPIC: 20,
                L.GROUND_TRUTH_PATH_TOPIC: 1, L.DATASET_INFO_TOPIC: 1}
    _play_and_count(ring_bag, expected, tmp_path, monkeypatch)


def test_play_bag_delivers_the_ring_dataset_with_outliers(tmp_path, monkeypatch):
    """The real Ring (433 odometry, 26 loop closures) + 100 random outliers, as fast as possible."""
    from robust_backend.datasets.catalogue import DatasetNotFound

    try:
        load_dataset("ring")
    except DatasetNotFound as err:
        pytest.skip(f"ring not available: {err}")
    bag = make_bag(tmp_path, "ring", "--outliers", "100", "--policy", "random", "--seed", "1", name="ring_bag")
    expected = {L.ODOMETRY_TOPIC: 433, "/replayed/loop_closures": 126, L.FALSE_LOOP_CLOSURE_TOPIC: 100,
                L.GROUND_TRUTH_PATH_TOPIC: 1, L.DATASET_INFO_TOPIC: 1}
    _play_and_count(bag, expected, tmp_path, monkeypatch)


def _play_and_count(bag: Path, expected: Dict[str, int], tmp_path: Path, monkeypatch) -> None:
    """play_bag BAG --as-fast-as-possible into a subscriber here: count in == count out, in bag order."""
    import rclpy
    from nav_msgs.msg import Odometry, Path as PathMsg
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    domain = _domain()
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("ROS_STATIC_PEERS", raising=False)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("bag_listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    got: Dict[str, List] = {}
    lock = threading.Lock()

    def listener(topic: str):
        def on_message(msg) -> None:
            with lock:
                got.setdefault(topic, []).append(msg)
        return on_message

    deep = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    for topic, cls, qos in ((L.ODOMETRY_TOPIC, Odometry, deep), ("/replayed/loop_closures", Odometry, deep),
                            (L.FALSE_LOOP_CLOSURE_TOPIC, Odometry, latched), (L.GROUND_TRUTH_PATH_TOPIC, PathMsg, latched),
                            (L.DATASET_INFO_TOPIC, String, latched)):
        node.create_subscription(cls, topic, listener(topic), qos)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        report_path = tmp_path / "sent.json"
        done = _play(bag, domain, "--as-fast-as-possible", "--wait-for", "1", "--wait-timeout", "30",
                     "--remap", "/loop_closures:=/replayed/loop_closures", "--json", str(report_path), "--linger", "0.5")
        assert done.returncode == 0, done.stderr
        report = json.loads(report_path.read_text())
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with lock:
                if {t: len(v) for t, v in got.items()} == expected:
                    break
            time.sleep(0.05)
        with lock:
            received = {t: len(v) for t, v in got.items()}
        assert received == expected
        sent = {t["topic"]: t["sent"] for t in report["topics"].values()}
        assert sent == expected and report["messages"] == sum(expected.values())
        assert all(t["acked"] for t in report["topics"].values())
        assert report["topics"][L.LOOP_CLOSURE_TOPIC]["qos"]["reliability"] == "reliable"
        # per topic, in bag order
        source = read_bag(bag)
        odo_ids = [(e.source, e.target) for e in source.stream.edges if e.kind is EdgeKind.ODOMETRY]
        assert [(int(m.header.frame_id), int(m.child_frame_id)) for m in got[L.ODOMETRY_TOPIC]] == odo_ids
    finally:
        executor.shutdown()
        spinner.join(timeout=5)
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_play_bag_times_out_without_subscribers(ring_bag):
    done = _play(ring_bag, _domain(), "--wait-for", "1", "--wait-timeout", "0.5", timeout=60)
    assert done.returncode == 1
    assert "timed out" in done.stderr and L.ODOMETRY_TOPIC in done.stderr


def test_play_bag_missing_bag(tmp_path):
    done = _play(tmp_path / "nothing", _domain(), timeout=60)
    assert done.returncode == 1 and "cannot open bag" in done.stderr
