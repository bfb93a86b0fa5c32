"""The node's intake callback without DDS: a burst callback drains both edge readers and queues
the edges merged by (stamp, odometry first), each topic's own order kept, bad messages refused."""
from __future__ import annotations

import logging
import types
from collections import Counter
from typing import List

import gtsam
import numpy as np
import pytest

pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from msg_adapters.edges import edge_to_odometry  # noqa: E402
from msg_adapters import AdapterError  # noqa: E402
from msg_adapters import types as message_types  # noqa: E402
from msg_adapters.types import cdr_decoder, rclpy_types  # noqa: E402
from robust_backend.core.edges import Edge, EdgeKind  # noqa: E402
from robust_backend.live import node as N  # noqa: E402
from robust_backend.live.keyframer import Keyframer  # noqa: E402


class FakeReader:
    """What _receive_burst uses of a raw rclpy Subscription: handle (a context manager) with
    take_message, giving each message serialized (CDR), as rclpy does for raw=True."""

    def __init__(self, messages: List) -> None:
        self.messages = list(messages)
        self.msg_type, self.raw, self.handle = object, True, self

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def take_message(self, msg_type, raw):
        return (_raw(self.messages.pop(0)), None) if self.messages else None


def _raw(msg) -> bytes:
    return msg if isinstance(msg, bytes) else serialize_message(msg)


def _msg(source: int, target: int, stamp: float, kind: EdgeKind):
    edge = Edge(source, target, gtsam.Pose2(1.0, 0.0, 0.0), np.eye(3), kind, stamp)
    return edge_to_odometry(edge, rclpy_types())


def _fake_node(odometry: List, loops: List):
    fake = types.SimpleNamespace(dim=2, counters=Counter(), inbox=N.Inbox(), keyframer=Keyframer(2), _edge_odometry=False,
                                 _edge_subscriptions={EdgeKind.ODOMETRY: FakeReader(odometry),
                                                      EdgeKind.LOOP_CLOSURE: FakeReader(loops)})
    fake.get_logger = lambda: logging.getLogger("test_node_intake")
    fake._count = lambda reason: fake.counters.update([reason])
    fake._decode_odometry = cdr_decoder("nav_msgs/msg/Odometry", lambda raw: deserialize_message(raw, Odometry))
    fake._convert = types.MethodType(N.BackendNode._convert, fake)
    fake._one_odometry_input = types.MethodType(N.BackendNode._one_odometry_input, fake)
    fake._waiting = types.MethodType(N.BackendNode._waiting, fake)
    return fake


def _queued(fake):
    return [(e.kind is EdgeKind.LOOP_CLOSURE, e.source, e.target) for _, e in fake.inbox.take(0.0)]


def test_a_burst_drains_both_readers_merged_by_stamp_odometry_first():
    odometry = [_msg(k, k + 1, 0.1 * (k + 1), EdgeKind.ODOMETRY) for k in range(1, 6)]
    loops = [_msg(0, 2, 0.2, EdgeKind.LOOP_CLOSURE), _msg(1, 4, 0.4, EdgeKind.LOOP_CLOSURE),
             _msg(0, 4, 0.4, EdgeKind.LOOP_CLOSURE)]
    fake = _fake_node(odometry, loops)
    first = _msg(0, 1, 0.1, EdgeKind.ODOMETRY)  # the one the executor took
    N.BackendNode._receive_burst(fake, _raw(first), EdgeKind.ODOMETRY)
    items = fake.inbox.take(0.0)
    odometry_arrivals = [t for t, e in items if e.kind is EdgeKind.ODOMETRY]
    assert odometry_arrivals == sorted(set(odometry_arrivals))  # each its own arrival (LiveGraph compares them)
    fake.inbox.unget(items)
    assert _queued(fake) == [(False, 0, 1), (False, 1, 2), (True, 0, 2), (False, 2, 3), (False, 3, 4),
                             (True, 1, 4), (True, 0, 4), (False, 4, 5), (False, 5, 6)]


def test_each_topic_keeps_its_order_and_a_bad_message_is_refused():
    odometry = [_msg(1, 2, 0.5, EdgeKind.ODOMETRY), _msg(2, 3, 0.3, EdgeKind.ODOMETRY)]  # stamps out of order
    bad = _msg(0, 3, 0.4, EdgeKind.LOOP_CLOSURE)
    bad.header.frame_id = "not an id"
    truncated = _raw(_msg(0, 2, 0.2, EdgeKind.LOOP_CLOSURE))[:40]  # not an Odometry's bytes
    loops = [bad, truncated, _msg(0, 3, 0.3, EdgeKind.LOOP_CLOSURE)]
    fake = _fake_node(odometry, loops)
    N.BackendNode._receive_burst(fake, _raw(_msg(0, 1, 0.1, EdgeKind.ODOMETRY)), EdgeKind.ODOMETRY)
    assert _queued(fake) == [(False, 0, 1), (True, 0, 3), (False, 1, 2), (False, 2, 3)]
    assert fake.counters == Counter({"bad_frame_id": 1, "bad_message": 1})


def test_a_burst_takes_at_most_drain_batch_from_each_reader(monkeypatch):
    monkeypatch.setattr(N, "DRAIN_BATCH", 3)
    odometry = [_msg(k, k + 1, float(k + 1), EdgeKind.ODOMETRY) for k in range(1, 10)]
    loops = [_msg(0, k, float(k), EdgeKind.LOOP_CLOSURE) for k in range(2, 8)]
    fake = _fake_node(odometry, loops)
    N.BackendNode._receive_burst(fake, _raw(_msg(0, 1, 1.0, EdgeKind.LOOP_CLOSURE)), EdgeKind.LOOP_CLOSURE)
    queued = _queued(fake)
    assert sum(1 for lc, *_ in queued if not lc) == 3 and sum(1 for lc, *_ in queued if lc) == 4
    assert len(fake._edge_subscriptions[EdgeKind.ODOMETRY].messages) == 6



def test_edges_are_queued_while_the_burst_is_still_taken():
    """The merge is lazy: the worker may fold the first edges of a burst while the rest is taken."""
    odometry = [_msg(k, k + 1, float(k + 1), EdgeKind.ODOMETRY) for k in range(1, 50)]
    loops = [_msg(0, k, float(k), EdgeKind.LOOP_CLOSURE) for k in range(5, 50, 5)]
    fake = _fake_node(odometry, loops)
    reader = fake._edge_subscriptions[EdgeKind.ODOMETRY]
    seen = []
    take = reader.take_message
    reader.take_message = lambda t, r: (seen.append(len(fake.inbox)), take(t, r))[1]
    N.BackendNode._receive_burst(fake, _raw(_msg(0, 1, 1.0, EdgeKind.ODOMETRY)), EdgeKind.ODOMETRY)
    assert len(fake.inbox) == 50 + len(loops) and seen[-1] >= 40  # queued as they were taken


def _odometry_decoder(rosbags: bool, monkeypatch):
    """The node's raw Odometry decoder, with rosbags, or as on a Jazzy install without it."""
    if not rosbags:
        def missing():
            raise ImportError("No module named 'rosbags'")
        monkeypatch.setattr(message_types, "default_rosbags_types", missing)
    return cdr_decoder("nav_msgs/msg/Odometry", lambda raw: deserialize_message(raw, Odometry))


@pytest.mark.parametrize("rosbags", [True, False])
def test_pose_passes_the_twist_of_a_raw_odom_message_through(rosbags, monkeypatch):
    """``odom`` is raw too: its message may be rosbags' (or rclpy's); ``pose`` (rclpy) carries its
    twist, copied field by field."""
    from msg_adapters.odom import pose_message

    decode = _odometry_decoder(rosbags, monkeypatch)
    sent = _msg(0, 1, 3.5, EdgeKind.ODOMETRY)
    sent.twist.twist.linear.x, sent.twist.twist.angular.z = 0.75, -0.25
    sent.twist.covariance = [float(k) for k in range(36)]
    odom = decode(serialize_message(sent))
    out = pose_message(rclpy_types(), "map", "base_link", 3.5, gtsam.Pose2(1.0, 2.0, 0.5), odom.twist)
    assert isinstance(out, Odometry)
    assert (out.twist.twist.linear.x, out.twist.twist.angular.z) == (0.75, -0.25)
    assert list(out.twist.covariance) == [float(k) for k in range(36)]


@pytest.mark.parametrize("rosbags", [True, False])
def test_raw_edges_decode_alike_with_or_without_rosbags(rosbags, monkeypatch):
    """The edge readers are raw: rosbags decodes them, or rclpy's deserialize_message on a Jazzy
    install without rosbags; both read the same fields, and bytes that are no Odometry are a
    bad_message, not an exception out of the callback."""
    decode = _odometry_decoder(rosbags, monkeypatch)
    msg = _msg(3, 7, 12.25, EdgeKind.LOOP_CLOSURE)
    back = decode(serialize_message(msg))
    assert (back.header.frame_id, back.child_frame_id) == ("3", "7")
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (12, 250000000)
    assert np.array_equal(np.asarray(back.pose.covariance), np.asarray(msg.pose.covariance))
    assert back.pose.pose.orientation.w == msg.pose.pose.orientation.w
    with pytest.raises(AdapterError, match="not a nav_msgs/msg/Odometry") as err:
        decode(serialize_message(msg)[:40])
    assert err.value.reason == "bad_message"


class RecordingLogger:
    """What _ModeLogs uses of an rclpy logger: error / warning / info, recorded."""

    def __init__(self) -> None:
        self.lines: List[tuple] = []

    def error(self, text: str) -> None:
        self.lines.append(("error", text))

    def warning(self, text: str) -> None:
        self.lines.append(("warning", text))

    def info(self, text: str) -> None:
        self.lines.append(("info", text))


def test_the_backend_and_modes_log_through_the_node_once_and_faults_only_from_their_reports():
    """The Backend's and the modes' Python log records reach the node's logger; a solver fault's own
    record does not (the node logs it from the UpdateReport: it was on stderr twice)."""
    out = RecordingLogger()
    routed = [logging.getLogger(name) for name, _ in N.ROUTED_LOGGERS]
    before = [(logger.level, list(logger.handlers)) for logger in routed]
    N.route_python_logs(out)
    try:
        core = logging.getLogger("robust_backend.core.graph")
        core.error("solver fault: %s [solver_error]", "update failed")
        core.warning("batch step of %d factors: %s", 12, "fell back")
        core.info("final restart from odometry: kept")  # below the Backend's level
        logging.getLogger("robust_backend.robust.consensus").info("covariances look too small")
    finally:
        for logger, (level, handlers) in zip(routed, before):
            logger.setLevel(level)
            logger.handlers[:] = handlers
    assert out.lines == [("warning", "batch step of 12 factors: fell back"), ("info", "covariances look too small")]
