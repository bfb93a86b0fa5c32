"""Run `backend_node` live, as `ros2 run` would: the installed console script as a subprocess on a
private ROS domain (loopback only), fed by `play_bag` or an in-process publisher, with a recorder
node collecting its outputs. Used by `make demo`, the live tests and benchmarks/node_latency.py.

rclpy is imported inside the functions that need it, so importing this module never needs ROS.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent


def _config() -> Optional[Path]:
    """config/backend.yaml of the checkout, else the installed share/robust_backend copy."""
    for candidate in (ROOT / "config" / "backend.yaml", Path(sys.prefix) / "share" / "robust_backend" / "config" / "backend.yaml"):
        if candidate.exists():
            return candidate
    return None


CONFIG = _config()
_domains = itertools.count()


_held_domains: List[Any] = []  # lock files of the domains this process took (held until it exits)


def private_domain() -> int:
    """A ROS_DOMAIN_ID no other process on this machine took through this function (0..232 are
    valid): each is claimed with an exclusive lock on a file in the temporary directory, held until
    the process exits, so two concurrent runs never hear each other's edges (a soak beside a test
    run once received Manhattan's 3500 odometry edges twice). Falls back to a pid-derived id."""
    import fcntl

    first = (os.getpid() * 7 + next(_domains)) % 200
    folder = Path(tempfile.gettempdir()) / "robust_backend_domains"
    try:
        folder.mkdir(exist_ok=True)
        for offset in range(200):
            domain = 20 + (first + offset) % 200
            fh = open(folder / f"{domain}.lock", "w")
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                continue
            _held_domains.append(fh)
            return domain
    except OSError:
        pass
    return 20 + first


def ros_env(domain: int) -> Dict[str, str]:
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               RCUTILS_LOGGING_BUFFERED_STREAM="0", PYTHONUNBUFFERED="1")
    env.pop("ROS_STATIC_PEERS", None)
    return env


def executable(name: str) -> Optional[str]:
    """A console script of this venv (where `pip install -e` puts them), else from PATH."""
    candidate = VENV_BIN / name
    return str(candidate) if candidate.exists() else shutil.which(name)


class NodeProcess:
    """backend_node in a subprocess; its stdout+stderr go to a log file."""

    def __init__(self, domain: int, params: Dict[str, Any], log_path: Path,
                 params_file: Optional[Path] = CONFIG, ros_args: Sequence[str] = (),
                 cwd: Optional[Path] = None) -> None:
        exe = executable("backend_node")
        if exe is None:
            raise RuntimeError("backend_node is not installed: pip install -e . --no-deps")
        args = [exe, "--ros-args"] + (["--params-file", str(params_file)] if params_file else [])
        for key, value in params.items():
            args += ["-p", f"{key}:={_param_text(value)}"]
        args += list(ros_args)  # e.g. ["--log-level", "backend_node:=debug"]
        self.log_path = log_path
        self._log = open(log_path, "w")
        self.proc = subprocess.Popen(args, env=ros_env(domain), stdout=self._log, stderr=subprocess.STDOUT,
                                     cwd=str(cwd or tempfile.gettempdir()))

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if ("." in repr(value) or "e" in repr(value)) else repr(value) + ".0"
    return str(value)


@dataclass
class Recording:
    paths: List[Tuple[float, Any]] = field(default_factory=list)  # (arrival, nav_msgs/Path)
    decisions: List[Tuple[float, bool, Any]] = field(default_factory=list)  # (arrival, accepted, Odometry)
    diagnostics: Optional[Dict[str, str]] = None
    diagnostics_count: int = 0
    markers: Optional[Any] = None
    keyframes: List[Any] = field(default_factory=list)  # nav_msgs/Odometry announcements (odom input)
    poses: List[Tuple[float, Any]] = field(default_factory=list)  # (arrival, nav_msgs/Odometry `pose`)
    map_to_odom: List[Any] = field(default_factory=list)  # geometry_msgs/TransformStamped
    tf: List[Any] = field(default_factory=list)  # tf2_msgs/TFMessage on /tf (when tf2_msgs is importable)


class Ros:
    """An rclpy context on one domain with a recorder node spinning in a background thread."""

    def __init__(self, domain: int) -> None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry, Path as PathMsg
        from visualization_msgs.msg import MarkerArray

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("live_test_recorder", context=self.context)
        self.rec = Recording()
        self._lock = threading.Lock()
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100000, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
        n = self.node
        n.create_subscription(PathMsg, "path", self._on_path, latched)
        n.create_subscription(Odometry, "loop_closures/accepted", lambda m: self._on_decision(m, True), deep)
        n.create_subscription(Odometry, "loop_closures/rejected", lambda m: self._on_decision(m, False), deep)
        n.create_subscription(DiagnosticArray, "diagnostics", self._on_diagnostics, 10)
        n.create_subscription(MarkerArray, "loop_closures/markers", self._on_markers, latched)
        n.create_subscription(Odometry, "keyframes", lambda m: self._append("keyframes", m), deep)
        n.create_subscription(Odometry, "pose", lambda m: self._append("poses", (time.monotonic(), m)), deep)
        n.create_subscription(TransformStamped, "map_to_odom", lambda m: self._append("map_to_odom", m), deep)
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:  # not on PyPI: `make tf2-msgs` builds it into the venv
            pass
        else:
            n.create_subscription(TFMessage, "/tf", lambda m: self._append("tf", m), deep)
        self.odometry_pub = None
        self.odom_pub = None
        self.loop_pub = None
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:
            pass

    def _on_path(self, msg) -> None:
        with self._lock:
            self.rec.paths.append((time.monotonic(), msg))

    def _on_decision(self, msg, accepted: bool) -> None:
        with self._lock:
            self.rec.decisions.append((time.monotonic(), accepted, msg))

    def _on_diagnostics(self, msg) -> None:
        from msg_adapters.outputs import diagnostics_values

        values = diagnostics_values(msg)
        if values is not None:
            with self._lock:
                self.rec.diagnostics = values
                self.rec.diagnostics_count += 1

    def _append(self, name: str, item: Any) -> None:
        with self._lock:
            getattr(self.rec, name).append(item)

    def _on_markers(self, msg) -> None:
        with self._lock:
            self.rec.markers = msg

    # ------------------------------------------------------------- feed
    def publishers(self, depth: int):
        from nav_msgs.msg import Odometry
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(10, depth), reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.odometry_pub = self.node.create_publisher(Odometry, "odometry_edges", qos)
        self.loop_pub = self.node.create_publisher(Odometry, "loop_closures", qos)
        return self.odometry_pub, self.loop_pub

    def odom_publishers(self, depth: int = 1000):
        """Publishers of a robot: ``odom`` (raw odometry) and ``loop_closures`` (by stamp), reliable;
        also ``odometry_edges`` (a test's wrong input beside ``odom``)."""
        from nav_msgs.msg import Odometry
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.odom_pub = self.node.create_publisher(Odometry, "odom", qos)
        self.loop_pub = self.node.create_publisher(Odometry, "loop_closures", qos)
        self.odometry_pub = self.node.create_publisher(Odometry, "odometry_edges", qos)
        return self.odom_pub, self.loop_pub, self.odometry_pub

    def wait_for_node(self, timeout: float = 20.0) -> None:
        """Until the node's subscriptions and publishers are matched with ours (both directions)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            subs = [p.get_subscription_count() for p in (self.odometry_pub, self.odom_pub, self.loop_pub) if p is not None]
            pubs = self.node.count_publishers("path") + self.node.count_publishers("loop_closures/accepted")
            if all(s >= 1 for s in subs) and pubs >= 2 and self.rec.diagnostics is not None:
                time.sleep(0.3)  # let the reverse direction of discovery settle
                return
            time.sleep(0.05)
        raise TimeoutError("backend_node did not come up")

    def publish(self, messages: Sequence[Tuple[bool, Any]]) -> float:
        """Publish (is_loop_closure, msg) in order as fast as possible; returns the seconds it took."""
        start = time.monotonic()
        for is_lc, msg in messages:
            (self.loop_pub if is_lc else self.odometry_pub).publish(msg)
        return time.monotonic() - start

    def snapshot(self) -> Recording:
        with self._lock:
            return Recording(list(self.rec.paths), list(self.rec.decisions), dict(self.rec.diagnostics or {}),
                             self.rec.diagnostics_count, self.rec.markers, list(self.rec.keyframes),
                             list(self.rec.poses), list(self.rec.map_to_odom), list(self.rec.tf))

    def wait_until(self, predicate, timeout: float, period: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self.snapshot()):
                return True
            time.sleep(period)
        return predicate(self.snapshot())

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=2.0)


# ----------------------------------------------------------------- streams
def stream_messages(stream, types=None) -> List[Tuple[bool, Any]]:
    """The stream's edges as (is_loop_closure, nav_msgs/Odometry) in delivery order (rclpy classes)."""
    from msg_adapters.edges import edge_to_odometry
    from msg_adapters.types import rclpy_types
    from robust_backend.core.edges import EdgeKind

    types = types or rclpy_types()
    return [(e.kind is EdgeKind.LOOP_CLOSURE, edge_to_odometry(e, types)) for e in stream.edges]


def keyframe_order(stream) -> List[int]:
    """Keyframe ids in creation order (what the node's path is ordered by)."""
    from robust_backend.core.edges import EdgeKind

    order: List[int] = []
    seen = set()
    for e in stream.edges:
        if e.kind is EdgeKind.ODOMETRY:
            for k in (e.source, e.target):
                if k not in seen:
                    seen.add(k)
                    order.append(k)
    return order


def edge_key(source: int, target: int, stamp: float, pose) -> Tuple:
    """How a decision message is matched to its loop closure."""
    return (int(source), int(target), round(float(stamp), 6), round(float(pose.x()), 6), round(float(pose.y()), 6))


def decision_keys(stream) -> Dict[Tuple, int]:
    """Loop-closure index (arrival ordinal, as the Backend numbers them) by edge key."""
    from robust_backend.core.edges import EdgeKind

    out: Dict[Tuple, int] = {}
    n = 0
    for e in stream.edges:
        if e.kind is EdgeKind.LOOP_CLOSURE:
            out.setdefault(edge_key(e.source, e.target, e.stamp, e.measurement), n)
            n += 1
    return out


def final_decisions(recording: Recording, keys: Dict[Tuple, int], dim: int = 2) -> Dict[int, bool]:
    """Loop-closure index -> accepted, from the last message received for each."""
    from msg_adapters.edges import odometry_to_edge

    out: Dict[int, bool] = {}
    for _, accepted, msg in sorted(recording.decisions, key=lambda x: x[0]):
        e = odometry_to_edge(msg, dim, "loop_closure")
        index = keys.get(edge_key(e.source, e.target, e.stamp, e.measurement))
        if index is not None:
            out[index] = accepted
    return out


def path_poses(path_msg, order: Sequence[int], dim: int = 2) -> Dict[int, Any]:
    """Keyframe id -> pose of the node's path (position n = n-th keyframe created)."""
    from msg_adapters.edges import msg_to_pose

    return {k: msg_to_pose(p.pose, dim) for k, p in zip(order, path_msg.poses)}


def final_poses(recording: Recording, order: Sequence[int], dim: int = 2) -> Dict[int, Any]:
    """Keyframe id -> pose of the last path the node published (empty before the first)."""
    return path_poses(recording.paths[-1][1], order, dim) if recording.paths else {}


#: The node's update-latency diagnostics (compute time of one iSAM2 update, s).
LATENCY_QUANTILES = ("p50", "p99", "max")


def update_latency(diagnostics: Optional[Dict[str, str]]) -> Dict[str, float]:
    """``update_latency_{p50,p99,max}_s`` of the node's last diagnostics, as numbers (nan if absent)."""
    d = diagnostics or {}
    return {f"update_latency_{q}_s": float(d.get(f"update_latency_{q}_s", "nan")) for q in LATENCY_QUANTILES}


def play_bag(domain: int, bag: Path, log_path: Path) -> subprocess.Popen:
    """`play_bag BAG --as-fast-as-possible` (edge topics only) on ``domain``, once the node listens."""
    exe = executable("play_bag")
    if exe is None:
        raise RuntimeError("play_bag is not installed: pip install -e . --no-deps")
    log = open(log_path, "w")
    return subprocess.Popen([exe, str(bag), "--as-fast-as-possible", "--wait-for", "1", "--quiet",
                             "--topics", "/odometry_edges", "/loop_closures"],
                            env=ros_env(domain), stdout=log, stderr=subprocess.STDOUT, cwd=tempfile.gettempdir())


# ----------------------------------------------------------------- one run
# Node parameters of these runs. Diagnostics come often, so the end of a run is seen soon. The two
# windows are longer than the node's defaults (0.2 s / 1 s): under load, Fast DDS can lose a sample
# of a burst on loopback and a reliable reader then delivers nothing of that topic until the writer's
# next heartbeat (3 s by default) repairs it. A window shorter than such a stall folds a group
# without its loop closures, or refuses held ones, and the run no longer equals the offline one.
FAST = {"flush_timeout": 5.0, "reorder_window": 5.0, "diagnostics_period": 0.25, "publish_period": 0.5}


def done(n_keyframes: int, n_lc: int):
    """Predicate: the node has folded everything (final path, empty queue, every loop closure)."""
    def check(rec: Recording) -> bool:
        d = rec.diagnostics or {}
        return (bool(rec.paths) and len(rec.paths[-1][1].poses) == n_keyframes and d.get("queue_length") == "0"
                and d.get("keyframes") == str(n_keyframes) and d.get("loop_closures") == str(n_lc))
    return check


@dataclass
class LiveRun:
    """What one live run produced."""

    recording: Recording
    log: str  # the node's stdout + stderr
    returncode: int
    elapsed: float  # s from the first edge sent to the final path received
    order: List[int]  # keyframe ids in creation order
    finished: bool
    extra: Any = None  # what ``before_stop`` returned
    player_log: str = ""
    start: float = 0.0  # time.monotonic() when the first edge was sent (the recording's clock)


def _decided(rec: Recording) -> set:
    """The distinct loop closures with a decision message (a changed decision is sent again)."""
    return {(m.header.frame_id, m.child_frame_id, m.header.stamp.sec, m.header.stamp.nanosec, m.pose.pose.position.x)
            for _, _, m in rec.decisions}


def run_live(stream, mode: str, workdir: Path, messages: Optional[Sequence[Tuple[bool, Any]]] = None,
             params: Optional[Dict[str, Any]] = None, timeout: float = 90.0, n_lc: Optional[int] = None,
             before_stop=None, bag: Optional[Path] = None, domain: Optional[int] = None,
             depth: Optional[int] = None) -> LiveRun:
    """Start backend_node in ``mode``, feed it (``bag`` with play_bag, else ``messages`` or ``stream``
    published from here, keep-last ``depth``, default all of them), wait until it has folded every
    edge of ``stream``, stop it (SIGINT). The node's ``dim`` is the stream's unless ``params`` sets
    it (a 2D node reads x, y and yaw alone: grid3D_small's live runs were a flattened graph)."""
    from ..core.edges import EdgeKind

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    domain = private_domain() if domain is None else domain
    if bag is None:
        messages = messages if messages is not None else stream_messages(stream)
    order = keyframe_order(stream)
    n_lc = n_lc if n_lc is not None else sum(1 for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE)
    dim = stream.edges[0].dim if stream.edges else 2
    node = NodeProcess(domain, {"mode": mode, "dim": dim, **FAST, **(params or {})}, workdir / f"node_{mode}.log")
    ros = None
    extra, player, finished, elapsed, start = None, None, False, 0.0, 0.0
    rec = Recording()
    player_log = workdir / f"play_bag_{mode}.log"
    try:
        ros = Ros(domain)
        if bag is None:
            ros.publishers(depth or len(messages))
        ros.wait_for_node()
        start = time.monotonic()
        if bag is None:
            ros.publish(messages)
        else:
            player = play_bag(domain, bag, player_log)
        finished = ros.wait_until(done(len(order), n_lc), timeout)
        elapsed = time.monotonic() - start
        if finished:  # decisions travel on other topics than the path: give them a moment
            ros.wait_until(lambda r: len(_decided(r)) >= n_lc, 20.0)
        if before_stop is not None:
            extra = before_stop(ros)
        rec = ros.snapshot()
    finally:
        if ros is not None:
            ros.close()
        rc = node.stop()
        if player is not None:
            try:
                player.wait(30)
            except subprocess.TimeoutExpired:
                player.kill()
                player.wait()
    text = player_log.read_text() if player is not None and player_log.exists() else ""
    if player is not None and player.returncode != 0:
        text += f"\nplay_bag exited with {player.returncode}"
    return LiveRun(rec, node.log(), rc, elapsed, order, finished, extra, text, start)
