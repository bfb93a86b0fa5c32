"""`backend_node`: the rclpy node around the Backend (the only module that imports rclpy).

Threads (see docs/node.md):
* executor threads (a MultiThreadedExecutor): the two subscriptions and the diagnostics timer
  in one mutually exclusive group, the services in another. A subscription callback only
  converts what waits in both edge readers (msg_adapters) and appends it to the inbox, merged by
  stamp, so a burst never waits for an iSAM2 update and DDS is always drained. The ``odom``
  subscription and the stamp-retry timer are in the same group: the Keyframer and the
  StampResolver (docs/front_end.md) are touched by one callback at a time; the odom callback
  queues the odometry edges it makes and publishes ``pose`` (and /tf) itself;
* one worker thread owning the Backend: it drains the inbox into :class:`LiveGraph` (validation,
  hold buffer), folds settled groups into iSAM2 one at a time, and publishes what changed
  (``map_to_odom`` after every update).
  ``_lock`` guards the Backend against the services (~/save, ~/reset), which run between updates.
"""
from __future__ import annotations

import collections
import ctypes
import heapq
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from typing import Any, Deque, Dict, Iterator, List, Mapping, Optional, Tuple

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry, Path
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters import AdapterError
from msg_adapters.edges import odometry_to_edge
from msg_adapters.odom import (is_stamp_name, keyframe_message, odometry_to_named_loop, odometry_to_sample,
                               pose_message, transform_message)
from msg_adapters.outputs import Status, decision_message, diagnostics_message, marker_array, path_message
from msg_adapters.types import cdr_decoder, rclpy_types

from ..core import child
from ..core.edges import Edge, EdgeKind
from ..core.graph import Backend
from ..robust import State
from . import parameters as P
from . import correction, persist, snapshot
from .keyframer import Keyframer, OdomRefused
from .live import FoldResult, LiveGraph, LiveSettings, Refusal
from .stamped_loops import StampResolver

RUNTIME = ("map_frame", "publish_period", "flush_timeout", "reorder_window", "hold_timeout", "diagnostics_period",
           "output_dir", "markers.line_width", "persist_period")
STAMP_RETRY_PERIOD = 0.1  # s; how often loop closures by stamp that wait are tried again (their expiry)
MAX_SLEEP = 0.25  # s; the worker re-checks its deadlines at least this often
STATUS_PERIOD = 0.1  # s; how stale the diagnostics snapshot may get while edges queue or a backlog folds
PUBLISH_COST_RATIO = 10.0  # the outputs wait at least this many times what they took to build
BACKLOG_COST_RATIO = 40.0  # the same while a backlog folds (another complete group already waits)
DRAIN_BATCH = 1000  # edges a subscription callback takes from each edge reader at most
DECISIONS_DEPTH = 10000  # keep-last depth of the decision topics when the inputs keep all (qos_depth 0)
SPIN_TIMEOUT = 0.1  # s; the main thread's longest wait in the executor, i.e. how late it sees a signal
WORKER_GRACE = 1.0  # s after SIGINT / SIGTERM for the worker to come back before main() leaves it behind
# (its last write, the destruction and the exit take ~0.1 s more: all of it within 2 s of the signal)


class ConfigError(Exception):
    """A parameter value the node cannot start with."""


class Inbox:
    """Edges handed from the executor to the worker: append is O(1) and never waits long."""

    def __init__(self) -> None:
        self._items: Deque[Tuple[float, Edge]] = collections.deque()
        self._ready = threading.Condition()

    def put(self, arrival: float, edge: Edge) -> None:
        with self._ready:
            self._items.append((arrival, edge))
            self._ready.notify()

    def take(self, timeout: float) -> List[Tuple[float, Edge]]:
        """Everything queued, waiting up to ``timeout`` s for the first item."""
        with self._ready:
            if not self._items and timeout > 0:
                self._ready.wait(timeout)
            items = list(self._items)
            self._items.clear()
        return items

    def wake(self) -> None:
        with self._ready:
            self._ready.notify_all()

    def unget(self, items: List[Tuple[float, Edge]]) -> None:
        """Put taken items back in front, in their order (the worker, stopped before handling them)."""
        with self._ready:
            self._items.extendleft(reversed(items))

    def __len__(self) -> int:
        return len(self._items)


#: The Backend's own line for a solver fault (core.graph._fault); the node reports faults itself.
FAULT_PREFIX = "solver fault: "


class _ModeLogs(logging.Handler):
    """The robust modes' and the Backend's log records (e.g. consensus's "covariances look too
    small", rrr's worker fallback, a batch step's fallback) as the node's rclpy log lines, so they
    reach /rosout once: the core knows no rclpy. Solver faults are left out: the node logs each
    from its UpdateReport (without this they went to stderr twice, Python's and the node's)."""

    def __init__(self, logger: Any) -> None:
        super().__init__(logging.INFO)
        self._logger = logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if text.startswith(FAULT_PREFIX):
                return  # the node logs each fault from its UpdateReport (with whether nothing was lost)
            if record.levelno >= logging.ERROR:
                self._logger.error(text)
            elif record.levelno >= logging.WARNING:
                self._logger.warning(text)
            else:
                self._logger.info(text)
        except Exception:  # noqa: BLE001  (logging must never raise into a mode)
            self.handleError(record)


#: The Python loggers the node routes into its own (the modes' from INFO, the Backend's from WARNING).
ROUTED_LOGGERS = (("robust_backend.robust", logging.INFO), ("robust_backend.core", logging.WARNING))


def route_python_logs(node_logger: Any) -> None:
    """Send the ROUTED_LOGGERS' records to ``node_logger`` (an rclpy logger), replacing the handler
    of a node made before in this process."""
    for name, level in ROUTED_LOGGERS:
        logger = logging.getLogger(name)
        for handler in [h for h in logger.handlers if isinstance(h, _ModeLogs)]:
            logger.removeHandler(handler)
        logger.addHandler(_ModeLogs(node_logger))
        logger.setLevel(level)


def _descriptor(spec: P.ParamSpec) -> ParameterDescriptor:
    text = spec.description + (f" (one of: {', '.join(spec.choices)})" if spec.choices else "")
    d = ParameterDescriptor(name=spec.name, description=text, read_only=spec.read_only)
    if spec.low is not None and spec.is_integer:
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif spec.low is not None and spec.is_float:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
    return d


class BackendNode(Node):
    """Subscribes edges, runs the robust Backend, publishes path, decisions, markers, diagnostics."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(P.NODE_NAME, **kwargs)
        route_python_logs(self.get_logger())
        self.specs = P.node_parameters()
        self.values = self._declare_parameters()
        try:
            mode = P.build_mode(self.values)
            settings = P.backend_settings(self.values)
            self.backend = Backend(mode, settings)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        self.mode_name = str(self.values["mode"])
        self.dim = int(self.values["dim"])
        self.live = LiveGraph(self.backend, LiveSettings(float(self.values["reorder_window"]),
                                                         float(self.values["flush_timeout"]),
                                                         float(self.values["hold_timeout"]),
                                                         int(self.values["max_held"]), float(self.values["gap_sigma"]),
                                                         float(self.values["odometry_stamp_jump"])))
        self.types = rclpy_types()
        # the odom input (touched by the intake callbacks only, one at a time: one callback group)
        self.keyframer = Keyframer(self.dim, P.keyframe_settings(self.values))
        self.resolver = StampResolver(self.keyframer, float(self.values["keyframe.stamp_wait"]),
                                      int(self.values["keyframe.max_waiting"]))
        self._map_to_odom: Optional[Any] = None  # T_map_odom (the worker sets it after an update)
        self._odom_lock = threading.Lock()  # the keyframer and resolver against ~/reset (another group)
        self._edge_odometry = False  # odometry_edges has fed the graph: the odom input is refused (and back)
        self._lock = threading.Lock()  # the Backend and LiveGraph
        self._stats_lock = threading.Lock()  # counters and the status snapshot
        self.inbox = Inbox()
        self.counters: Counter = Counter()  # adapter refusals and solver errors (Backend counts its own)
        self.update_seconds: Deque[float] = collections.deque(maxlen=100000)
        self._announced: Dict[int, State] = {}
        self._status: Optional[Status] = None
        self._status_time = float("-inf")
        self._dirty = False
        self._last_publish = float("-inf")
        self._publish_cost = 0.0  # s the last path + markers took to build
        self._stopping = threading.Event()
        self._flush_noted = self._flush_cut = False  # the running flush was logged / cut by the stop
        self._diagnostics_gate = threading.Lock()
        self._diagnostics_stopped = False
        self._last_doc: Optional[Dict[str, Any]] = None  # the last persisted document (g2o left out)
        self._last_doc_arrivals: Tuple[Optional[List[Edge]], int] = (None, 0)  # Backend.arrivals then, its length
        self._persist_path = os.path.expanduser(str(self.values.get("persist_path", "")))
        self._persisted_key: Optional[Tuple[int, ...]] = None
        self._last_persist = time.monotonic()
        self._restore(os.path.expanduser(str(self.values.get("initial_graph", ""))))
        self._create_interfaces()
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.add_on_set_parameters_callback(self._check_parameters)
        self._refresh_status()
        self.worker = threading.Thread(target=self._work, name="backend_worker", daemon=True)
        self.get_logger().info(
            f"mode {self.mode_name}, dim {self.dim}, update every {settings.update_every} keyframes; "
            f"listening on {self.resolve_topic_name('odometry_edges')} and {self.resolve_topic_name('loop_closures')} "
            f"(or raw odometry on {self.resolve_topic_name('odom')})")

    # ------------------------------------------------------------ setup
    def _declare_parameters(self) -> Dict[str, Any]:
        values: Dict[str, Any] = {}
        for spec in self.specs:
            try:
                values[spec.name] = self.declare_parameter(spec.name, spec.default, _descriptor(spec)).value
            except Exception as err:  # wrong type or out of range, from rclpy
                raise ConfigError(f"parameter {spec.name}: {err}") from None
        try:
            P.check(self.specs, values)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        return values

    def _create_interfaces(self) -> None:
        depth = int(self.values["qos_depth"])
        # keep-all by default: a reliable reader then never overwrites an edge it has not taken (the
        # writer waits instead), so a burst loses nothing (keep-last qos_depth when > 0)
        edges_qos = QoSProfile(history=HistoryPolicy.KEEP_ALL if depth == 0 else HistoryPolicy.KEEP_LAST,
                               depth=max(depth, 1), reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.VOLATILE)
        depth = depth or DECISIONS_DEPTH
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        decisions_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.VOLATILE)
        intake = MutuallyExclusiveCallbackGroup()
        services = MutuallyExclusiveCallbackGroup()
        self._edge_subscriptions: Dict[EdgeKind, Any] = {}
        self._decode_odometry = cdr_decoder("nav_msgs/msg/Odometry", lambda raw: deserialize_message(raw, Odometry))
        for topic, kind in (("odometry_edges", EdgeKind.ODOMETRY), ("loop_closures", EdgeKind.LOOP_CLOSURE)):
            self._edge_subscriptions[kind] = self.create_subscription(  # raw: decoded in _convert (cdr_decoder)
                Odometry, topic, lambda m, kind=kind: self._receive_burst(m, kind), edges_qos, callback_group=intake,
                raw=True)
        self.path_pub = self.create_publisher(Path, "path", latched)
        self.accepted_pub = self.create_publisher(Odometry, "loop_closures/accepted", decisions_qos)
        self.rejected_pub = self.create_publisher(Odometry, "loop_closures/rejected", decisions_qos)
        self.markers_pub = self.create_publisher(MarkerArray, "loop_closures/markers", latched)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        self.diagnostics_timer = self.create_timer(float(self.values["diagnostics_period"]), self.publish_diagnostics,
                                                   callback_group=intake)
        self._create_odom_interfaces(intake, edges_qos, depth, latched)
        self.create_service(Trigger, "~/save", self._save, callback_group=services)
        self.create_service(Trigger, "~/reset", self._reset, callback_group=services)

    def _create_odom_interfaces(self, intake: Any, odom_qos: QoSProfile, depth: int, latched: QoSProfile) -> None:
        """The robot path (docs/front_end.md): ``odom`` in (the edges' QoS: a burst loses nothing;
        raw, decoded as the edges are); ``keyframes``, ``map_to_odom``, ``pose`` (and /tf) out."""
        self.create_subscription(Odometry, "odom", self._receive_odom, odom_qos, callback_group=intake, raw=True)
        self.keyframes_pub = self.create_publisher(
            Odometry, "keyframes", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                              reliability=ReliabilityPolicy.RELIABLE,
                                              durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.map_to_odom_pub = self.create_publisher(TransformStamped, "map_to_odom", latched)
        self.pose_pub = self.create_publisher(Odometry, "pose", 100)
        self.tf_pub = None
        if bool(self.values["publish_tf"]):
            try:
                from tf2_msgs.msg import TFMessage
            except ImportError:
                self.get_logger().info("tf2_msgs is not importable: no /tf broadcast (map_to_odom and pose are "
                                       "published; README, 'Raw odometry')")
            else:
                self.tf_pub = self.create_publisher(TFMessage, "/tf", 100)
        self.create_timer(STAMP_RETRY_PERIOD, self._retry_stamped, callback_group=intake)

    # ------------------------------------------------------- parameters
    def _check_parameters(self, params) -> SetParametersResult:
        """Runtime sets: ranges and read-only are rclpy's (descriptors); choices and the rest here."""
        try:
            P.check(self.specs, {p.name: p.value for p in params})
        except ValueError as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        for p in params:
            if p.name not in RUNTIME:
                continue
            self.values[p.name] = p.value
            if p.name == "reorder_window":
                self.live.settings.reorder_window = float(p.value)
            elif p.name == "flush_timeout":
                self.live.settings.flush_timeout = float(p.value)
            elif p.name == "hold_timeout":
                self.live.settings.hold_timeout = float(p.value)
            elif p.name == "diagnostics_period":
                self.diagnostics_timer.timer_period_ns = int(float(p.value) * 1e9)
        self.inbox.wake()

    # ----------------------------------------------------------- intake
    def _receive_burst(self, msg: bytes, kind: EdgeKind) -> None:
        """Subscription callback of either edge topic: this message, then what is already waiting in
        *both* readers (up to DRAIN_BATCH each, taken directly: the executor's round trip per
        message, a wait set each, is most of the cost of a backlog), queued merged by (stamp,
        odometry before loop closure). Why both, and merged: draining only its own reader let
        odometry run ~1000 messages ahead of the sparse loop closures, and with a short
        reorder_window the graph folded groups before their loop closures came (Bovisa-04: 5 of 197
        decisions unlike offline). heapq.merge only ever takes the head of a topic's stream, so each
        topic's own order is kept whatever its stamps, and it takes lazily: each edge is queued as
        soon as it is known to come next, so the worker folds while a burst is still being taken."""
        first = self._convert(msg, kind)
        streams = [self._waiting(k, sub, first if k is kind else None)
                   for k, sub in self._edge_subscriptions.items()]
        for arrival, edge in heapq.merge(*streams, key=lambda item: (item[1].stamp,
                                                                     item[1].kind is EdgeKind.LOOP_CLOSURE)):
            self.inbox.put(arrival, edge)

    def _waiting(self, kind: EdgeKind, sub: Any, first: Optional[Tuple[float, Edge]]) -> Iterator[Tuple[float, Edge]]:
        """``first``, then up to DRAIN_BATCH edges taken from ``sub``'s reader as they are asked for."""
        if first is not None:
            yield first
        for _ in range(DRAIN_BATCH):
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except Exception:  # the subscription is going away (shutdown): the executor owns the rest
                return
            if taken is None:
                return
            item = self._convert(taken[0], kind)
            if item is not None:
                yield item

    def _convert(self, raw: bytes, kind: EdgeKind) -> Optional[Tuple[float, Edge]]:
        """(arrival, edge) of a serialized message; None for a bad one: one warning and a counter
        (never raises). Each edge has its own arrival time: LiveGraph tells a dead end from a
        stalled chain by comparing odometry arrivals, so a burst must not share one. A loop closure
        naming a time (``@SEC.NANOSEC``) goes to the StampResolver instead; what it resolves is
        queued directly."""
        try:
            msg = self._decode_odometry(raw)
        except AdapterError as err:
            self._count(err.reason)
            self.get_logger().warning(f"refused {kind.value} message: {err} [{err.reason}]")
            return None
        if kind is EdgeKind.LOOP_CLOSURE and (is_stamp_name(msg.header.frame_id) or is_stamp_name(msg.child_frame_id)):
            self._offer_named(msg)
            return None
        try:
            edge = odometry_to_edge(msg, self.dim, kind)
            if kind is EdgeKind.ODOMETRY:
                self._one_odometry_input(from_odom=False)
        except AdapterError as err:
            self._count(err.reason)
            self.get_logger().warning(
                f"refused {kind.value} edge {msg.header.frame_id!r} -> {msg.child_frame_id!r}: {err} [{err.reason}]")
            return None
        except Exception as err:  # never raise out of a callback
            self._count("bad_message")
            self.get_logger().warning(f"refused {kind.value} message: {type(err).__name__}: {err} [bad_message]")
            return None
        return time.monotonic(), edge

    # ------------------------------------------------------ odom input
    def _receive_odom(self, raw: bytes) -> None:
        """``odom`` callback (serialized, decoded by cdr_decoder as the edges are): keyframes and
        odometry edges (Keyframer), waiting loop closures by stamp tried again, then ``pose`` (and
        /tf) with the current map correction. Never raises."""
        try:
            msg = self._decode_odometry(raw)
        except AdapterError as err:
            self._count(err.reason)
            self.get_logger().warning(f"refused odom message: {err} [{err.reason}]")
            return
        try:
            with self._odom_lock:
                self._take_odom(msg)
        except Exception as err:  # never raise out of a callback
            self._count("bad_message")
            self.get_logger().warning(f"refused odom message: {type(err).__name__}: {err} [bad_message]")

    def _one_odometry_input(self, from_odom: bool) -> None:
        """AdapterError (mixed_odometry) when the other odometry input already feeds the graph: both
        number keyframes from 0, so mixing them would tie unrelated keyframes together."""
        if from_odom and self._edge_odometry:
            raise AdapterError("mixed_odometry", "odometry_edges already feeds the graph; use one odometry input")
        if not from_odom:
            if self.keyframer.keyframes:
                raise AdapterError("mixed_odometry", "the odom input already makes the keyframes; use one odometry "
                                                     "input")
            self._edge_odometry = True

    def _take_odom(self, msg: Odometry) -> None:
        try:
            self._one_odometry_input(from_odom=True)
            sample = odometry_to_sample(msg, self.dim)
            keyframe, edge = self.keyframer.offer(sample)
        except (AdapterError, OdomRefused) as err:
            self._count(err.reason)
            self.get_logger().warning(f"refused odom message (stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d},"
                                      f" frame {msg.header.frame_id!r}): {err} [{err.reason}]")
            return
        now = time.monotonic()
        self.resolver.odometry_arrived(now)
        if keyframe is not None:
            if self._map_to_odom is None:
                self._map_to_odom = correction.initial_map_to_odom(keyframe)
            self.keyframes_pub.publish(keyframe_message(self.types, keyframe.id, keyframe.stamp, keyframe.pose,
                                                        keyframe.covariance, sample.frame))
            if edge is not None:
                self.inbox.put(now, edge)
        self._queue_resolved(*self.resolver.retry(now))
        self._publish_pose(msg, sample.stamp, sample.pose, sample.frame)

    def _publish_pose(self, msg: Odometry, stamp: float, odom_pose: Any, odom_frame: str) -> None:
        """``pose`` = T_map_odom * T_odom_base, and map -> odom on /tf, stamped as the odom message."""
        map_to_odom = self._map_to_odom
        if map_to_odom is None:
            return
        frame = str(self.values["map_frame"])
        self.pose_pub.publish(pose_message(self.types, frame, msg.child_frame_id, stamp, map_to_odom.compose(odom_pose),
                                           msg.twist))
        if self.tf_pub is not None:
            transform = transform_message(self.types, frame, odom_frame, stamp, map_to_odom)
            self.tf_pub.publish(self.types.new("tf2_msgs/msg/TFMessage", transforms=[transform]))

    def _offer_named(self, msg: Odometry) -> None:
        """A loop closure by stamp: decoded, resolved now or left waiting (StampResolver)."""
        try:
            loop = odometry_to_named_loop(msg, self.dim)
        except AdapterError as err:
            self._count(err.reason)
            self.get_logger().warning(f"refused loop_closure {msg.header.frame_id!r} -> {msg.child_frame_id!r}: "
                                      f"{err} [{err.reason}]")
            return
        with self._odom_lock:
            self._queue_resolved(*self.resolver.offer(loop, time.monotonic()))

    def _retry_stamped(self) -> None:
        """Timer: loop closures by stamp that wait are tried again (and expire)."""
        with self._odom_lock:
            if self.resolver.waiting():
                self._queue_resolved(*self.resolver.retry(time.monotonic()))

    def _queue_resolved(self, edges: List[Edge], refusals: List[Refusal]) -> None:
        for edge in edges:
            self.inbox.put(time.monotonic(), edge)
        for r in refusals:
            self._count(r.reason)
            self.get_logger().warning(f"refused {r.message} [{r.reason}]")

    def _count(self, reason: str) -> None:
        with self._stats_lock:
            self.counters[reason] += 1

    # ----------------------------------------------------------- worker
    def start(self) -> None:
        if self._persist_path:  # the base of persist_unfinished until the first write (the Backend is quiet now)
            self._remember(persist.document(self.backend, self.mode_name, dict(self.counters), include_g2o=False),
                           self.backend.arrivals)
        self.worker.start()

    def stop(self, deadline: Optional[float] = None) -> bool:
        """Stop the worker (and with it the periodic persistence) and the diagnostics timer; main()
        calls it while the rclpy context is still valid, so nothing publishes into a dead context.
        A flush in progress is cut at its next question (_flush_interrupted), an update runs to its
        end. True when the worker came back by ``deadline`` (time.monotonic(); None: 10 s from now):
        then what arrived but was not taken yet is offered and the graph written a last time
        (persist_path). False: it is still inside an update (see persist_unfinished)."""
        self._stopping.set()
        with self._diagnostics_gate:  # the diagnostics timer, stopped (timer.cancel() would make a callback
            self._diagnostics_stopped = True  # already handed to an executor thread raise "timer is canceled")
        self.inbox.wake()
        if self.worker.is_alive():
            wait = 10.0 if deadline is None else max(0.05, deadline - time.monotonic())
            self.worker.join(timeout=wait)
            if self.worker.is_alive():
                return False
        if self._persist_path:  # on shutdown: what arrived but was not taken yet, then the last write
            with self._lock:
                for arrival, edge in self.inbox.take(0.0):
                    self.live.offer(edge, arrival)
            self._maybe_persist(force=True)
        return True

    def persist_unfinished(self) -> Optional[int]:
        """Shutdown with the worker still inside an update (it holds ``_lock`` and the Backend is
        half changed): write what is safe to read anyway, the edges the graph accepted. They are
        what a restart replays (persist.restore; the rest of the document is for people and g2o
        tools), and ``Backend.arrivals`` only ever grows by appends (the worker's intake), so
        ``list()``, one step under the GIL, copies a consistent prefix of it. Counters are plain
        dict copies. Decisions, keyframe counts and the ``.g2o`` beside stay those of the last
        complete write (the Backend's estimate cannot be read mid-update); edges still in the inbox
        are not validated and left out. The number of edges written (None: persist_path off, or
        the write failed)."""
        if not self._persist_path or self._last_doc is None:
            return None
        start = time.monotonic()
        try:
            current = self.backend.arrivals
            edges = list(current)
            arrivals, written = self._last_doc_arrivals
            base = self._last_doc
            if arrivals is current and len(edges) >= written:  # convert only what came since the last write
                records = base["edges"][:written] + [persist.edge_record(e) for e in edges[written:]]
            else:
                records = [persist.edge_record(e) for e in edges]
            counters = dict(self.counters)
            doc = {**base, "written": time.time(), "edges": records, "queued_edges": None,
                   "backend_counters": {k: int(v) for k, v in dict(self.backend.rejected).items()},
                   "node_counters": {k: int(v) for k, v in counters.items()}, "g2o": "",
                   "unfinished": f"written at shutdown during an update: edges and counters are current, decisions "
                                 f"and the .g2o beside are those of the write before ({written} edges)"}
            persist.write(self._persist_path, doc)  # atomic: a restart sees this file or the one before
        except Exception as err:  # the last complete write stays
            self.get_logger().warning(f"cannot persist the graph to {self._persist_path} at shutdown: "
                                      f"{type(err).__name__}: {err}")
            return None
        self.get_logger().debug(f"persisted {len(records)} edges in {time.monotonic() - start:.3f} s (unfinished)")
        return len(records)

    def _remember(self, doc: Dict[str, Any], arrivals: List[Edge]) -> None:
        """The document just written (its g2o text dropped) and the arrivals list it was made from."""
        self._last_doc = {**doc, "g2o": ""}
        self._last_doc_arrivals = (arrivals, len(doc["edges"]))

    def _flush_interrupted(self) -> bool:
        """Backend.flush's question between the mode's finish rounds and before every final pass:
        cut here? Yes when edges are waiting, and when the node stops (a flush takes minutes on
        a big graph, RRR's finish rounds on Bovisa-04; after a restart from persist_path the next
        idle flush runs all of it again)."""
        if self._stopping.is_set():
            if not self._flush_cut:
                self._flush_cut = True
                self.get_logger().info("stopping: the flush in progress (finish rounds / final relinearisations) "
                                       "is cut short")
            return True
        if not self._flush_noted:  # once per flush (tests wait for it to stop a node mid-flush)
            self._flush_noted = True
            self.get_logger().debug(f"flush: finish rounds / final relinearisations running over {len(self.backend.arrivals)} "
                                    f"edges (a new edge or a stop cuts them)")
        return len(self.inbox) > 0

    def _work(self) -> None:
        busy = False
        while not self._stopping.is_set():
            items = self.inbox.take(0.0 if busy else self._sleep_time())
            if self._stopping.is_set():  # no new update now: stop() offers them (persist_path) without folding
                self.inbox.unget(items)
                break
            self._flush_noted = False
            try:
                busy = self._cycle(items)
            except Exception as err:  # a bug must not stop the node
                busy = False
                self._count("internal_error")
                self.get_logger().error(f"worker: {type(err).__name__}: {err}")

    def _publish_period(self, behind: bool = False) -> float:
        """publish_period, or longer when building the outputs is slow (a path of 10000 poses takes
        ~0.25 s of Python): they take at most 1 / PUBLISH_COST_RATIO of the worker's time, and
        1 / BACKLOG_COST_RATIO while it is ``behind`` (folding a backlog), so a backlog folds at
        nearly the offline speed; the idle flush always publishes."""
        ratio = BACKLOG_COST_RATIO if behind else PUBLISH_COST_RATIO
        return max(float(self.values["publish_period"]), ratio * self._publish_cost)

    def _sleep_time(self) -> float:
        now = time.monotonic()
        with self._lock:
            deadlines = [d for d in (self.live.next_deadline(now),) if d is not None]
        if self._dirty:
            deadlines.append(self._last_publish + self._publish_period())
        if not deadlines:
            return MAX_SLEEP
        return min(MAX_SLEEP, max(0.0, min(deadlines) - now))

    def _cycle(self, items: List[Tuple[float, Edge]]) -> bool:
        """Submit what arrived, fold at most one group, publish; True when it did an update."""
        refusals: List[Refusal] = []
        now = time.monotonic()
        with self._lock:
            for arrival, edge in items:
                refusals += self.live.offer(edge, arrival)
            result = self.live.fold(time.monotonic(), interrupted=self._flush_interrupted)
            refusals += result.refusals
            behind = self.backend.complete_groups() > 0  # a backlog: the next group waits already
            self.update_seconds.extend(r.seconds for r in result.reports)
            corrected = self._correct() if result.reports else None
            # stopping: no messages (after a flush they take ~0.5 s for 700 decisions and 0.25 s for
            # a 1500-pose path to build, more than the 2 s shutdown budget has; the last write keeps them)
            decisions = self._new_decisions(result) if not self._stopping.is_set() else []
            flushed = result.action == "flush"
            self._dirty = self._dirty or bool(result.reports) or bool(result.error)
            outputs = None
            if self._dirty and not self._stopping.is_set() and (
                    flushed or now - self._last_publish >= self._publish_period(behind)):
                began = time.monotonic()
                outputs = self._outputs()
                self._dirty = False
                self._last_publish = now
                self._publish_cost = time.monotonic() - began
            # the status (~1 ms): after every action, but at most every STATUS_PERIOD while behind
            fresh = now - self._status_time < STATUS_PERIOD
            if (result.action and not (behind and fresh and result.action == "step")) or (items and not fresh):
                self._refresh_status()
        for r in refusals:
            self.get_logger().warning(f"refused {_describe(r.edge)}: {r.message} [{r.reason}]")
        for warning in result.warnings:
            self.get_logger().warning(warning)
        for report in result.reports:  # faults the Backend rolled back itself (counted in backend.rejected)
            self.get_logger().debug(
                f"update: group {report.group}, {report.keyframes} keyframes, +{report.loop_closures_added}/"
                f"-{report.loop_closures_removed} loop closures, {report.seconds:.6f} s")
            if report.error and report.recovered:
                self.get_logger().warning(f"solver fault, solved in batch (nothing lost): {report.error} [solver_error]")
            elif report.error:
                self.get_logger().error(f"solver fault, rolled back (the node goes on): {report.error} [solver_error]")
        if result.error:
            self._count("solver_error")
            self.get_logger().error(f"update failed (the node keeps running): {result.error} [solver_error]")
        for accepted, msg in decisions:
            (self.accepted_pub if accepted else self.rejected_pub).publish(msg)
        if corrected is not None and not self._stopping.is_set():
            self.map_to_odom_pub.publish(corrected)
        if outputs is not None:
            self.path_pub.publish(outputs[0])
            self.markers_pub.publish(outputs[1])
        if flushed:
            self.publish_diagnostics()
        self._maybe_persist()
        return bool(result.reports) or result.action in ("step", "expire")

    # ------------------------------------------------------ persistence
    def _restore(self, path: str) -> None:
        """initial_graph: replay a persisted graph before anything is subscribed (ConfigError if bad)."""
        if not path:
            return
        if not os.path.exists(path):
            self.get_logger().warning(f"initial_graph {path} does not exist yet: starting with an empty graph")
            return
        start = time.monotonic()
        try:
            doc = persist.read(path)
            stats = persist.restore(self.live, doc)
        except Exception as err:
            raise ConfigError(f"initial_graph {path}: {type(err).__name__}: {err}") from None
        if doc.get("mode") != self.mode_name or doc.get("update_every") != self.backend.settings.update_every:
            self.get_logger().warning(f"initial_graph {path} was written by mode {doc.get('mode')}, update_every "
                                      f"{doc.get('update_every')}; replayed into mode {self.mode_name}")
        self.counters.update({k: int(v) for k, v in doc.get("node_counters", {}).items()})
        self._persisted_key = self._persist_key()
        self._dirty = True
        self.get_logger().info(
            f"restored {stats['edges']} edges from {path} ({stats['keyframes']} keyframes folded, "
            f"{self.backend.pending()} edges queued, {stats['refused']} refused) in {time.monotonic() - start:.2f} s")

    def _persist_key(self) -> Tuple[int, ...]:
        return (self.backend.updates, len(self.backend.arrivals), self.backend.pending(),
                sum(self.backend.rejected.values()), sum(self.counters.values()))

    def _maybe_persist(self, force: bool = False) -> None:
        """Write the graph to persist_path every persist_period (when it changed), or now (shutdown)."""
        if not self._persist_path:
            return
        now = time.monotonic()
        if not force and now - self._last_persist < float(self.values["persist_period"]):
            return
        self._last_persist = now
        try:
            with self._lock:
                key = self._persist_key()
                if key == self._persisted_key:
                    return
                with self._stats_lock:
                    counters = dict(self.counters)
                doc = persist.document(self.backend, self.mode_name, counters)
                arrivals = self.backend.arrivals
            persist.write(self._persist_path, doc)
            self._persisted_key = key
            self._remember(doc, arrivals)
        except Exception as err:  # a full disk must not stop the node
            self._count("persist_error")
            self.get_logger().error(f"cannot persist the graph to {self._persist_path}: {type(err).__name__}: {err}")

    def _new_decisions(self, result: FoldResult) -> List[Tuple[bool, Any]]:
        """One message per loop closure whose accepted/rejected state is new or changed."""
        if result.action == "flush":
            touched = list(self.backend.decisions)
        else:
            touched = sorted({i for r in result.reports for i in r.changed})
        out = []
        for index in touched:
            decision = self.backend.decisions.get(index)
            if decision is None or decision.state is State.PENDING or self._announced.get(index) is decision.state:
                continue
            self._announced[index] = decision.state
            out.append((decision.state is State.ACCEPTED,
                        decision_message(self.types, self.backend.loop_closures[index].edge)))
        return out

    def _correct(self) -> Optional[Any]:
        """After an update (under the lock): the new T_map_odom, as the map_to_odom message (None
        without odom input)."""
        found = correction.map_to_odom(self.live.order, self.backend.estimate(), self.keyframer.by_id, self.dim)
        if found is None:
            return None
        self._map_to_odom = found[1]
        last = self.keyframer.last
        stamp = last.stamp if last is not None else self.keyframer.by_id[found[0]].stamp
        return transform_message(self.types, str(self.values["map_frame"]), self.keyframer.frame or "odom", stamp,
                                 found[1])

    def _outputs(self) -> Tuple[Any, Any]:
        """Path and markers of the current estimate (called under the lock)."""
        poses = self.backend.poses()
        frame = str(self.values["map_frame"])
        path = path_message(self.types, self.live.order, poses, self._keyframe_stamps(), frame)
        segments = []
        for index, decision in self.backend.decisions.items():
            if decision.state is State.PENDING:
                continue
            edge = self.backend.loop_closures[index].edge
            a, b = poses.get(edge.source), poses.get(edge.target)
            if a is not None and b is not None:
                segments.append((decision.state is State.ACCEPTED, decision.weight, a, b))
        stamp = max((self.backend.keyframe_stamp.get(k, 0.0) for k in poses), default=0.0)
        markers = marker_array(self.types, segments, frame, stamp, float(self.values["markers.line_width"]))
        return path, markers

    def _keyframe_stamps(self) -> Mapping[int, float]:
        """Each keyframe's time. The Backend stamps a keyframe with the edge that makes it, so keyframe 0
        (made by no edge) has the first odometry edge's; with odom input the keyframer knows its own."""
        keyframes = self.keyframer.keyframes
        if not keyframes:
            return self.backend.keyframe_stamp
        return collections.ChainMap({keyframes[0].id: keyframes[0].stamp}, self.backend.keyframe_stamp)

    def _refresh_status(self) -> None:
        """The snapshot the diagnostics timer publishes (built under the lock, by the worker)."""
        states = Counter(d.state for d in self.backend.decisions.values())
        status = Status(
            mode=self.mode_name, dim=self.dim, keyframes=self.backend.folded_keyframes(),
            loop_closures=len(self.backend.loop_closures), accepted=states[State.ACCEPTED],
            rejected=states[State.REJECTED], pending=states[State.PENDING], updates=self.backend.updates,
            queue_length=self.live.queue_length(), update_seconds=list(self.update_seconds),
            counters=dict(self.backend.rejected),
            extra={"keyframes_received": len(self.live.order), "held_edges": self.live.held(),
                   "held_odometry": self.live.held_odometry(), "odometry_gaps": len(self.live.gaps),
                   "odom_keyframes": len(self.keyframer.keyframes), "odom_edges_from_growth": self.keyframer.from_growth,
                   "odom_edges_from_sigmas": self.keyframer.from_sigmas, "stamp_loops_waiting": self.resolver.waiting(),
                   "stamp_loops_corrected": self.resolver.corrected})
        with self._stats_lock:
            self._status = status
        self._status_time = time.monotonic()

    # ------------------------------------------------------ diagnostics
    def publish_diagnostics(self) -> None:
        """Timer callback (and after a flush); never raises. Nothing once stop() began: a timer
        callback already handed to an executor thread must not publish while the node is destroyed
        (the lock: stop() waits for one in progress)."""
        with self._diagnostics_gate:
            if self._diagnostics_stopped:
                return
            try:
                self._publish_diagnostics()
            except Exception as err:
                self._count("internal_error")
                self.get_logger().error(f"diagnostics: {type(err).__name__}: {err}")

    def _publish_diagnostics(self) -> None:
        with self._stats_lock:
            status = self._status
            counters = Counter(self.counters)
        if status is None:
            return
        counters.update(status.counters)
        merged = Status(**{**status.__dict__, "counters": dict(counters),
                           "queue_length": status.queue_length + len(self.inbox)})
        stamp = self.get_clock().now().nanoseconds / 1e9
        self.diagnostics_pub.publish(diagnostics_message(self.types, merged, stamp, self.get_fully_qualified_name()))

    # --------------------------------------------------------- services
    def _save(self, request, response):
        return self._guarded("save", self._save_unsafe, response)

    def _guarded(self, name: str, handler, response):
        """A service never raises into the executor: a failure is the response (and one log line)."""
        try:
            return handler(response)
        except Exception as err:
            response.success, response.message = False, f"{name} failed: {type(err).__name__}: {err}"
            self.get_logger().error(response.message)
            return response

    def _save_unsafe(self, response):
        directory = str(self.values["output_dir"]) or snapshot.default_output_dir()
        try:
            with self._lock:
                g2o_path, json_path = snapshot.save(self.backend, self.mode_name, os.path.expanduser(directory))
        except OSError as err:
            response.success, response.message = False, f"cannot write into {directory}: {err}"
            return response
        response.success, response.message = True, f"{g2o_path} {json_path}"
        self.get_logger().info(f"saved the graph to {g2o_path} and the decisions to {json_path}")
        return response

    def _reset(self, request, response):
        return self._guarded("reset", self._reset_unsafe, response)

    def _reset_unsafe(self, response):
        with self._odom_lock, self._lock:
            self.inbox.take(0.0)
            self.backend.reset()
            self.live.reset()
            self.keyframer = Keyframer(self.dim, self.keyframer.settings)  # ids start at 0 again
            self.resolver = StampResolver(self.keyframer, self.resolver.wait, self.resolver.max_waiting)
            self._map_to_odom = None
            self._edge_odometry = False
            self._announced.clear()
            self.update_seconds.clear()
            with self._stats_lock:
                self.counters.clear()
            self._refresh_status()
            outputs = self._outputs()
        self.path_pub.publish(outputs[0])
        self.markers_pub.publish(outputs[1])
        self.publish_diagnostics()
        response.success, response.message = True, "graph cleared"
        self.get_logger().info("graph cleared (~/reset)")
        return response


def _describe(edge: Optional[Edge]) -> str:
    if edge is None:
        return "edge"
    return f"{edge.kind.value} edge {edge.source} -> {edge.target} (stamp {edge.stamp:.3f} s)"


class _Signals:
    """SIGINT / SIGTERM for main(), in place of rclpy's handlers.

    rclpy's handlers shut the context down the moment the signal lands, while the worker may still
    publish (a path after an update, a decision, a log line to /rosout): "publisher's context is
    invalid" errors; and a flush never heard of the stop (RRR's finish rounds on Bovisa-04 ran on
    for minutes, the process waiting for them). Here a signal only notes its
    time; main() then stops the worker and the timers first and shuts the context down last. The
    handler runs in the main thread between bytecodes, so it never breaks into the executor or
    into a half-done cleanup as a KeyboardInterrupt would. Until :meth:`arm` (start-up: nothing
    to stop yet) the first signal raises KeyboardInterrupt, as Python's default does."""

    LATE = 0.6  # s; the longest the handler is taken to have run after the signal (see ``time``)

    def __init__(self) -> None:
        self.name: Optional[str] = None  # the first signal received
        # When it may have arrived at the earliest, time.monotonic(): the handler runs when the main
        # thread next executes bytecode, after its wait in the executor (SPIN_TIMEOUT) and after
        # the GIL came back (a busy worker, a loaded machine); the budget counts from the last
        # time the main loop looked (``checked``), at most LATE before the handler.
        self.time: Optional[float] = None
        self.checked = time.monotonic()
        self._armed = False
        self._previous: Dict[int, Any] = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (main() called from a test): rclpy's handlers
                break
        self.installed = len(self._previous) == 2

    def _handle(self, signum: int, frame: Any) -> None:
        if self.time is not None:
            return  # a second Ctrl-C while stopping: the stop is bounded already
        now = time.monotonic()
        self.time, self.name = max(self.checked, now - self.LATE), signal.Signals(signum).name
        if not self._armed:
            raise KeyboardInterrupt

    def arm(self) -> None:
        self._armed = True

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def default_transport(environ=os.environ) -> None:
    """Fast DDS over UDP only, unless the user configured Fast DDS (FASTDDS_BUILTIN_TRANSPORTS or an
    XML profile). Its default adds shared memory, whose segment a burst of edges overflows: the lost
    samples then wait for the writer's heartbeat, and Bovisa-04's 11589 edges took minutes to arrive
    instead of seconds (benchmarks/backlog.py). The node's readers announce only UDP, so any writer
    sends to them over UDP. Must run before rclpy.init."""
    if not any(k in environ for k in ("FASTDDS_BUILTIN_TRANSPORTS", "FASTRTPS_DEFAULT_PROFILES_FILE",
                                      "FASTDDS_DEFAULT_PROFILES_FILE")):
        environ["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"


def main(argv: Optional[List[str]] = None) -> int:
    """Console script: `backend_node --ros-args --params-file config/backend.yaml -p mode:=sc`."""
    default_transport()
    signals = _Signals()
    node: Optional[BackendNode] = None
    executor: Optional[MultiThreadedExecutor] = None
    code = 0
    try:
        rclpy.init(args=argv if argv is not None else sys.argv,
                   signal_handler_options=SignalHandlerOptions.NO if signals.installed else None)
        node = BackendNode()
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        node.start()
        signals.arm()
        while signals.time is None and rclpy.ok():  # spin_once with a timeout: the loop sees the signal
            signals.checked = time.monotonic()
            executor.spin_once(timeout_sec=SPIN_TIMEOUT)
    except ConfigError as err:
        rclpy.logging.get_logger(P.NODE_NAME).fatal(f"bad configuration: {err}")
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001
        # with rclpy's own handlers off only a context shut down elsewhere gets here (RCLError
        # "the given context is not valid" from the wait set): a shutdown, not a fault
        if rclpy.ok():
            raise
    finally:
        signals.arm()  # from here on a signal never raises into the clean-up
        if node is not None:
            _shut_down(node, executor, signals, code)
        rclpy.try_shutdown()
        signals.restore()
    if argv is None:
        # The console script ends here, without the interpreter's teardown: 0.3-0.5 s (more under
        # load) of freeing GTSAM, numpy and rclpy objects, which would push the exit past 2 s of
        # the signal. Nothing durable is left to it: the last write is fsynced, node and context
        # are destroyed (the DDS participant leaves now), child processes are killed, and the
        # output is flushed here. A caller that passes argv (a test) gets the return instead.
        rclpy.get_default_context().destroy()
        _exit_now(code)
    return code


def _exit_now(code: int) -> None:
    """os._exit after flushing Python's and C's output buffers (rcutils logs through C stdio)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # closed or broken pipe: nothing more to say
            pass
    try:
        ctypes.CDLL(None).fflush(None)
    except Exception:
        pass
    os._exit(code)


def _shut_down(node: BackendNode, executor: Optional[MultiThreadedExecutor], signals: _Signals, code: int) -> None:
    """Worker and timers first, the ROS entities next, the context last (main()), all within
    about 2 s of the signal: the worker gets WORKER_GRACE to come back (a flush is cut at its
    next question, ~0.5 s a pass or round on Manhattan), then the last write, then destruction."""
    began = signals.time if signals.time is not None else time.monotonic()
    why = signals.name or "shutdown"
    log = node.get_logger()
    if not node.stop(deadline=began + WORKER_GRACE):
        if signals.time is None:  # an error on its way out of main(): let it, traceback and all
            log.warning("the worker is still inside an update; the process ends when it does")
            return
        # The worker is inside one update or selection: seconds of GTSAM with nothing asked in
        # between (RRR's joint solves, one big iSAM2 update), which nothing can interrupt. We
        # leave it behind and end the process without waiting, which is safe: the process's
        # only durable state is the persist_path file, and every write of it is atomic (a temp
        # file fsynced, then os.replace), so whatever the worker was doing, that file is the last
        # complete write or the one persist_unfinished makes now from data the worker does not
        # change mid-update; everything else the worker holds is in memory and rebuilt by a
        # restart that replays the persisted edges; its child processes are killed first (they
        # would only see EOF at the end of their batch or restart, up to a minute); DDS peers see
        # the node leave as after a crash (its lease expires), and nothing else is shared. What is
        # lost: that update's result and the edges received but not yet in the graph. What this
        # cannot bound: one GTSAM call holding the GIL longer than the budget (no Python thread
        # runs meanwhile; up to 0.5 s measured on Manhattan, 2.3 s for one batch LM solve of
        # City10000): the exit then comes as soon as that call returns.
        written = node.persist_unfinished()
        killed = child.kill_all()
        saved = f"{written} edges persisted to {node._persist_path}" if written is not None else "nothing persisted"
        log.warning(f"{why}: the worker is still inside an update after {time.monotonic() - began:.2f} s; exiting "
                    f"without it ({saved}, {killed} child process(es) killed)")
        _exit_now(code)
    if executor is not None:  # no callback is dispatched any more (nothing spins); let running ones end
        executor.shutdown(timeout_sec=0.0)
        tracker = getattr(executor, "_work_tracker", None)  # rclpy's shutdown does not wait for it (Jazzy)
        if tracker is not None:
            tracker.wait(max(0.1, began + WORKER_GRACE + 0.3 - time.monotonic()))
    child.kill_all()  # idle ones (RRR's intra-test worker): nothing will ask them anything
    log.info(f"{why}: stopped in {time.monotonic() - began:.2f} s")
    node.destroy_node()


if __name__ == "__main__":
    sys.exit(main())
