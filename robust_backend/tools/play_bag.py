"""`play_bag`: publish a rosbag2 bag's messages with rclpy, with the QoS they were recorded with.

    play_bag bags/manhattan_random100 --wait-for 1 --as-fast-as-possible --json sent.json

Raw CDR is published as is (rclpy's ``Publisher.publish(bytes)``), in bag order (log time,
then file order). Timing: by default the recorded log times, ``--rate`` times faster;
``--as-fast-as-possible`` does not sleep. QoS: the recorded reliability, durability and
liveliness; a keep-last depth raised to the topic's message count, so a reliable publisher never
overwrites a message its subscribers have not acknowledged, at any speed. At the end play_bag
waits until every subscriber has acknowledged every message (``--ack-timeout``).
``--wait-for N`` holds the first message until each volatile topic has N matched subscribers
(transient-local topics keep their messages for late joiners; ``--linger`` keeps them alive
after the last message). Exit status: 0 done, 1 bag error / timeout, 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ..datasets.bag_layout import INFINITE_DURATION

PROG = "play_bag"


class PlayError(Exception):
    """A user-facing failure (exit 1 with this message)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", metavar="BAG_DIR")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor against the recorded times (2 = twice as fast)")
    p.add_argument("--as-fast-as-possible", action="store_true", help="do not sleep between messages")
    p.add_argument("--wait-for", type=int, default=0, metavar="N",
                   help="before the first message, wait until every volatile topic has N matched subscribers")
    p.add_argument("--wait-timeout", type=float, default=30.0, metavar="S", help="give up waiting for subscribers after S s")
    p.add_argument("--ack-timeout", type=float, default=60.0, metavar="S",
                   help="give up waiting for acknowledgements after S s")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics (bag names)")
    p.add_argument("--remap", action="append", default=[], metavar="OLD:=NEW", help="publish bag topic OLD as NEW")
    p.add_argument("--linger", type=float, default=0.0, metavar="S",
                   help="stay up S s after the last message (for late transient-local subscribers)")
    p.add_argument("--node-name", default="play_bag")
    p.add_argument("--json", metavar="FILE", help="write the report as JSON ('-' for stdout)")
    p.add_argument("--quiet", action="store_true", help="no report table on stdout")
    return p


def _absolute(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def parse_remaps(items: Sequence[str]) -> Dict[str, str]:
    out = {}
    for item in items:
        old, sep, new = item.partition(":=")
        if not sep or not old or not new:
            raise PlayError(f"--remap wants OLD:=NEW, got {item!r}")
        out[_absolute(old)] = _absolute(new)
    return out


@dataclass
class TopicReport:
    topic: str  # as published (after remapping)
    bag_topic: str
    type: str
    qos: Dict[str, Any]
    sent: int = 0
    subscribers: int = 0
    acked: bool = True


@dataclass
class Report:
    bag: str
    messages: int = 0
    seconds: float = 0.0
    topics: Dict[str, TopicReport] = field(default_factory=dict)

    def to_dict(self) -> Dict[str, Any]:
        return {"bag": self.bag, "messages": self.messages, "seconds": self.seconds,
                "topics": {t.bag_topic: vars(t) for t in self.topics.values()}}


def rclpy_qos(qos: Any, messages: int = 0) -> Any:
    """rclpy QoSProfile of a rosbags Qos (infinite / unspecified durations left at default).

    A keep-last depth is raised to ``messages`` (the topic's count in the bag): a reliable writer
    then never drops a sample its subscribers have not acknowledged, at any speed. History and
    depth do not affect QoS compatibility (rosbag2's player replaces them as well)."""
    from rclpy.duration import Duration
    from rclpy.qos import (QoSDurabilityPolicy, QoSHistoryPolicy, QoSLivelinessPolicy, QoSProfile,
                           QoSReliabilityPolicy)

    def policy(enum: Any, value: Any) -> Any:
        name = value.name if value.name != "UNKNOWN" else "SYSTEM_DEFAULT"
        return enum[name]

    kwargs: Dict[str, Any] = dict(
        history=policy(QoSHistoryPolicy, qos.history), depth=max(1, int(qos.depth), int(messages)),
        reliability=policy(QoSReliabilityPolicy, qos.reliability), durability=policy(QoSDurabilityPolicy, qos.durability),
        liveliness=policy(QoSLivelinessPolicy, qos.liveliness),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions))
    for key in ("deadline", "lifespan", "liveliness_lease_duration"):
        t = getattr(qos, key)
        if (t.sec, t.nsec) not in ((0, 0), INFINITE_DURATION):
            kwargs[key] = Duration(seconds=t.sec, nanoseconds=t.nsec)
    return QoSProfile(**kwargs)


def _describe(profile: Any) -> Dict[str, Any]:
    return {"history": profile.history.name.lower(), "depth": profile.depth,
            "reliability": profile.reliability.name.lower(), "durability": profile.durability.name.lower()}


def _default_qos() -> Any:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, zero, zero,
               QosLiveliness.AUTOMATIC, zero, False)


def _wait_for_subscribers(publishers: List[Tuple[Any, TopicReport]], count: int, timeout: float) -> None:
    from rclpy.qos import QoSDurabilityPolicy

    waiting = [(p, r) for p, r in publishers if r.qos["durability"] != QoSDurabilityPolicy.TRANSIENT_LOCAL.name.lower()]
    deadline = time.monotonic() + timeout
    while True:
        short = [(r.topic, p.get_subscription_count()) for p, r in waiting if p.get_subscription_count() < count]
        if not short:
            return
        if time.monotonic() >= deadline:
            detail = ", ".join(f"{t} has {n}" for t, n in short)
            raise PlayError(f"timed out after {timeout:g} s waiting for {count} subscriber(s) per topic: {detail}")
        time.sleep(0.02)


def play(args: argparse.Namespace, ros_args: Optional[List[str]] = None) -> Report:
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    remaps = parse_remaps(args.remap)
    report = Report(args.bag)
    try:
        reader = Reader(args.bag)
        reader.open()
    except (ReaderError, OSError) as err:
        raise PlayError(f"cannot open bag {args.bag}: {err}") from None

    import rclpy
    from rclpy.duration import Duration

    from msg_adapters.types import import_message_class

    context = rclpy.Context()
    node = None
    try:
        rclpy.init(args=[PROG, *(["--ros-args", *ros_args] if ros_args else [])], context=context)
        node = rclpy.create_node(args.node_name, context=context)
        connections = list(reader.connections)
        if args.topics:
            wanted = {_absolute(t) for t in args.topics}
            missing = wanted - {c.topic for c in connections}
            if missing:
                raise PlayError(f"not in the bag: {', '.join(sorted(missing))}")
            connections = [c for c in connections if c.topic in wanted]
        counts: Dict[str, int] = {}
        for conn in connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + int(conn.msgcount)
        publishers: Dict[int, Any] = {}
        by_topic: Dict[str, Tuple[Any, TopicReport]] = {}
        for conn in connections:
            if conn.topic not in by_topic:  # several connections of one topic share a publisher
                offered = list(getattr(conn.ext, "offered_qos_profiles", []) or []) or [_default_qos()]
                profile = rclpy_qos(offered[0], counts[conn.topic])
                try:
                    msg_class = import_message_class(conn.msgtype)
                except (ImportError, ValueError) as err:
                    raise PlayError(f"no Python message type {conn.msgtype} for {conn.topic}: {err}") from None
                topic = remaps.get(conn.topic, conn.topic)
                pub = node.create_publisher(msg_class, topic, profile)
                rep = TopicReport(topic=topic, bag_topic=conn.topic, type=conn.msgtype, qos=_describe(profile))
                report.topics[conn.topic] = rep
                by_topic[conn.topic] = (pub, rep)
            publishers[conn.id] = by_topic[conn.topic]

        if args.wait_for > 0:
            _wait_for_subscribers(list(by_topic.values()), args.wait_for, args.wait_timeout)
        for pub, rep in by_topic.values():
            rep.subscribers = pub.get_subscription_count()

        start_wall = time.monotonic()
        first_log: Optional[int] = None
        for conn, log_time, raw in reader.messages(connections=connections):
            if not args.as_fast_as_possible:
                first_log = log_time if first_log is None else first_log
                delay = start_wall + (log_time - first_log) / 1e9 / args.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            pub, rep = publishers[conn.id]
            pub.publish(bytes(raw))
            rep.sent += 1
            report.messages += 1
        # a reliable writer re-sends until acknowledged; the last acks come with Fast DDS's
        # periodic heartbeat (3 s), so this takes up to that long
        ack_timeout = Duration(seconds=args.ack_timeout)
        for pub, rep in by_topic.values():
            rep.acked = bool(pub.wait_for_all_acked(ack_timeout))
        report.seconds = time.monotonic() - start_wall
        if args.linger > 0:
            time.sleep(args.linger)
    finally:
        reader.close()
        if node is not None:
            node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
    return report


def print_report(report: Report) -> None:
    rows = [(t.bag_topic, t.topic, t.type, str(t.sent), str(t.subscribers), "yes" if t.acked else "NO")
            for t in report.topics.values()]
    head = ("bag topic", "published as", "type", "sent", "subscribers", "acked")
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)))
    print(f"{PROG}: {report.messages} messages in {report.seconds:.2f} s")


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args: List[str] = []
    if "--ros-args" in argv:  # everything after it goes to rclpy (e.g. -r __ns:=/robot)
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i + 1:]
    args = build_parser().parse_args(argv)
    if not args.rate > 0:
        print(f"{PROG}: --rate must be positive", file=sys.stderr)
        return 1
    try:
        report = play(args, ros_args)
    except PlayError as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    if not args.quiet:
        print_report(report)
    if args.json:
        text = json.dumps(report.to_dict(), indent=2)
        if args.json == "-":
            print(text)
        else:
            with open(args.json, "w") as fh:
                fh.write(text + "\n")
    if not all(t.acked for t in report.topics.values()):
        print(f"{PROG}: some subscribers did not acknowledge every message", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
