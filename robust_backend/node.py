"""`backend_node`: the rclpy node around the Backend (the only module that imports rclpy).

Threads (see docs/node.md):
* executor threads (a MultiThreadedExecutor): the two subscriptions and the diagnostics timer
  in one mutually exclusive group, the services in another. A subscription callback only
  converts the message (msg_adapters) and appends it to the inbox, so a burst never waits for
  an iSAM2 update and DDS is always drained;
* one worker thread owning the Backend: it drains the inbox into :class:`LiveGraph` (validation,
  hold buffer), folds settled groups into iSAM2 one at a time, and publishes what changed.
  ``_lock`` guards the Backend against the services (~/save, ~/reset), which run between updates.
"""
from __future__ import annotations

import collections
import os
import sys
import threading
import time
from collections import Counter
from typing import Any, Deque, Dict, List, Optional, Tuple

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters import AdapterError
from msg_adapters.edges import odometry_to_edge
from msg_adapters.outputs import Status, decision_message, diagnostics_message, marker_array, path_message
from msg_adapters.types import rclpy_types

from . import parameters as P
from . import persist, snapshot
from .edges import Edge, EdgeKind
from .graph import Backend
from .live import FoldResult, LiveGraph, LiveSettings, Refusal
from .robust import State

RUNTIME = ("map_frame", "publish_period", "flush_timeout", "reorder_window", "hold_timeout", "diagnostics_period",
           "output_dir", "markers.line_width", "persist_period")
MAX_SLEEP = 0.25  # s; the worker re-checks its deadlines at least this often
STATUS_PERIOD = 0.1  # s; how stale the diagnostics snapshot may get while edges only queue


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

    def __len__(self) -> int:
        return len(self._items)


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
        self._stopping = threading.Event()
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
            f"listening on {self.resolve_topic_name('odometry_edges')} and {self.resolve_topic_name('loop_closures')}")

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
        edges_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.VOLATILE)
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        decisions_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.VOLATILE)
        intake = MutuallyExclusiveCallbackGroup()
        services = MutuallyExclusiveCallbackGroup()
        self.create_subscription(Odometry, "odometry_edges", lambda m: self._receive(m, EdgeKind.ODOMETRY), edges_qos,
                                 callback_group=intake)
        self.create_subscription(Odometry, "loop_closures", lambda m: self._receive(m, EdgeKind.LOOP_CLOSURE),
                                 edges_qos, callback_group=intake)
        self.path_pub = self.create_publisher(Path, "path", latched)
        self.accepted_pub = self.create_publisher(Odometry, "loop_closures/accepted", decisions_qos)
        self.rejected_pub = self.create_publisher(Odometry, "loop_closures/rejected", decisions_qos)
        self.markers_pub = self.create_publisher(MarkerArray, "loop_closures/markers", latched)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        self.diagnostics_timer = self.create_timer(float(self.values["diagnostics_period"]), self.publish_diagnostics,
                                                   callback_group=intake)
        self.create_service(Trigger, "~/save", self._save, callback_group=services)
        self.create_service(Trigger, "~/reset", self._reset, callback_group=services)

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
    def _receive(self, msg: Odometry, kind: EdgeKind) -> None:
        """Subscription callback: convert and hand over; a bad message is one warning and a counter."""
        try:
            edge = odometry_to_edge(msg, self.dim, kind)
        except AdapterError as err:
            self._count(err.reason)
            self.get_logger().warning(
                f"refused {kind.value} edge {msg.header.frame_id!r} -> {msg.child_frame_id!r}: {err} [{err.reason}]")
            return
        except Exception as err:  # never raise out of a callback
            self._count("bad_message")
            self.get_logger().warning(f"refused {kind.value} message: {type(err).__name__}: {err} [bad_message]")
            return
        self.inbox.put(time.monotonic(), edge)

    def _count(self, reason: str) -> None:
        with self._stats_lock:
            self.counters[reason] += 1

    # ----------------------------------------------------------- worker
    def start(self) -> None:
        self.worker.start()

    def stop(self) -> None:
        self._stopping.set()
        self.inbox.wake()
        if self.worker.is_alive():
            self.worker.join(timeout=10.0)
        if self._persist_path:  # on shutdown: what arrived but was not taken yet, then the last write
            with self._lock:
                for arrival, edge in self.inbox.take(0.0):
                    self.live.offer(edge, arrival)
            self._maybe_persist(force=True)

    def _work(self) -> None:
        busy = False
        while not self._stopping.is_set():
            items = self.inbox.take(0.0 if busy else self._sleep_time())
            try:
                busy = self._cycle(items)
            except Exception as err:  # a bug must not stop the node
                busy = False
                self._count("internal_error")
                self.get_logger().error(f"worker: {type(err).__name__}: {err}")

    def _sleep_time(self) -> float:
        now = time.monotonic()
        with self._lock:
            deadlines = [d for d in (self.live.next_deadline(now),) if d is not None]
        if self._dirty:
            deadlines.append(self._last_publish + float(self.values["publish_period"]))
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
            result = self.live.fold(time.monotonic(), interrupted=lambda: len(self.inbox) > 0)
            refusals += result.refusals
            decisions = self._new_decisions(result)
            flushed = result.action == "flush"
            self._dirty = self._dirty or bool(result.reports) or bool(result.error)
            outputs = None
            if self._dirty and (flushed or now - self._last_publish >= float(self.values["publish_period"])):
                outputs = self._outputs()
                self._dirty = False
                self._last_publish = now
            if result.action or (items and now - self._status_time >= STATUS_PERIOD):
                self._refresh_status(result)
        for r in refusals:
            self.get_logger().warning(f"refused {_describe(r.edge)}: {r.message} [{r.reason}]")
        for warning in result.warnings:
            self.get_logger().warning(warning)
        for report in result.reports:  # faults the Backend rolled back itself (counted in backend.rejected)
            self.get_logger().debug(
                f"update: group {report.group}, {report.keyframes} keyframes, +{report.loop_closures_added}/"
                f"-{report.loop_closures_removed} loop closures, {report.seconds:.6f} s")
            if report.error:
                self.get_logger().error(f"solver fault, rolled back (the node goes on): {report.error} [solver_error]")
        if result.error:
            self._count("solver_error")
            self.get_logger().error(f"update failed (the node keeps running): {result.error} [solver_error]")
        for accepted, msg in decisions:
            (self.accepted_pub if accepted else self.rejected_pub).publish(msg)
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
            persist.write(self._persist_path, doc)
            self._persisted_key = key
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

    def _outputs(self) -> Tuple[Any, Any]:
        """Path and markers of the current estimate (called under the lock)."""
        poses = self.backend.poses()
        frame = str(self.values["map_frame"])
        path = path_message(self.types, self.live.order, poses, self.backend.keyframe_stamp, frame)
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

    def _refresh_status(self, result: Optional[FoldResult] = None) -> None:
        """The snapshot the diagnostics timer publishes (built under the lock, by the worker)."""
        if result is not None:
            self.update_seconds.extend(r.seconds for r in result.reports)
        states = Counter(d.state for d in self.backend.decisions.values())
        status = Status(
            mode=self.mode_name, dim=self.dim, keyframes=len(self.backend.poses()),
            loop_closures=len(self.backend.loop_closures), accepted=states[State.ACCEPTED],
            rejected=states[State.REJECTED], pending=states[State.PENDING], updates=self.backend.updates,
            queue_length=self.live.queue_length(), update_seconds=list(self.update_seconds),
            counters=dict(self.backend.rejected),
            extra={"keyframes_received": len(self.live.order), "held_edges": self.live.held(),
                   "held_odometry": self.live.held_odometry(), "odometry_gaps": len(self.live.gaps)})
        with self._stats_lock:
            self._status = status
        self._status_time = time.monotonic()

    # ------------------------------------------------------ diagnostics
    def publish_diagnostics(self) -> None:
        """Timer callback (and after a flush); never raises."""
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
        with self._lock:
            self.inbox.take(0.0)
            self.backend.reset()
            self.live.reset()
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


def main(argv: Optional[List[str]] = None) -> int:
    """Console script: `backend_node --ros-args --params-file config/backend.yaml -p mode:=sc`."""
    rclpy.init(args=argv if argv is not None else sys.argv)
    node: Optional[BackendNode] = None
    code = 0
    try:
        node = BackendNode()
        node.start()
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        executor.spin()
    except ConfigError as err:
        rclpy.logging.get_logger(P.NODE_NAME).fatal(f"bad configuration: {err}")
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001
        # rclpy's SIGINT handler shuts the context down; if that lands while the executor builds its
        # wait set, spin raises RCLError ("the given context is not valid") instead of
        # ExternalShutdownException (seen once in 2000+ s under load): a shutdown, not a fault
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
