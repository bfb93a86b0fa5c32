"""Hostile input (issue 8), property-based with hypothesis: random and malicious edges through the
adapters (rclpy messages and rosbags' Jazzy dataclasses) and the graph, in every mode.

The property, for every input: it is refused with a reason (a known counter, counted exactly once)
or accepted; nothing else is raised; after every update the estimate is finite, holds every
folded keyframe, and the graph still takes good edges. ``benchmarks/hostile_inputs.py`` runs
the same strategies longer and prints the counts as JSON.
"""
from __future__ import annotations

import math
import os
import time
from collections import Counter
from typing import Any, Dict, List, Sequence

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from msg_adapters import AdapterError
from msg_adapters.edges import edge_to_odometry, odometry_to_edge, parse_id
from msg_adapters.types import default_rosbags_types
from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.core.graph import MAX_ESTIMATE, REJECT_REASONS, Backend, BackendSettings, EdgeRejected
from robust_backend.live.live import LiveGraph, LiveSettings
from robust_backend.robust import MODES, State, make_mode

ADAPTER_REASONS = {"bad_frame_id", "not_finite", "bad_quaternion", "not_positive_definite", "wrong_dimension",
                   "bad_stamp"}
INFO = np.diag([100.0, 100.0, 400.0])
BASE_KEYFRAMES = 12
# Modest by default; HOSTILE_EXAMPLES=1000 for a long run (benchmarks/hostile_inputs.py does that too).
EXAMPLES = int(os.environ.get("HOSTILE_EXAMPLES", "25"))
TALLY: Dict[str, Counter] = {}  # per mode / adapter: inputs tried, accepted, refusals by reason


class Corruption(AssertionError):
    """The estimate stopped being usable (not finite, keyframes missing, out of bounds)."""


# ------------------------------------------------------------------ strategies
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
huge = st.sampled_from([1e300, -1e300, 1e16, 1e12, 1e9, -1e9, 9e5, 1e4, 1e3 + 1.0, 999.0, 5e-324, -0.0])
coordinate = st.one_of(st.floats(-20.0, 20.0), any_float, huge)
angle = st.one_of(st.floats(-4 * math.pi, 4 * math.pi), any_float, huge)


def _sym(m):
    m = np.asarray(m, dtype=float)
    return 0.5 * (m + m.T)


near_singular = np.array([[1.0, 1.0 - 1e-15, 0.0], [1.0 - 1e-15, 1.0, 0.0], [0.0, 0.0, 1.0]])

information_2d = st.one_of(
    st.lists(st.floats(1e-3, 1e4), min_size=3, max_size=3).map(np.diag),  # good
    st.sampled_from([1e8, 1e10, 1e12, 1e13, 1e16, 1e300, 1e-300]).map(lambda s: np.eye(3) * s),  # huge / tiny
    st.sampled_from([1e4, 1e10, 1e11]).map(lambda s: near_singular * s),  # near-singular, PD
    st.just(np.diag([1.0, 1.0, 0.0])),  # singular
    st.just(np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])),  # rank 1
    st.just(np.diag([1.0, -1.0, 1.0])),  # indefinite
    st.just(np.array([[1.0, 2.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])),  # asymmetric
    st.lists(any_float, min_size=9, max_size=9).map(lambda v: np.reshape(v, (3, 3))),  # anything
    st.lists(st.floats(-10, 10), min_size=9, max_size=9).map(lambda v: _sym(np.reshape(v, (3, 3)))),
    st.sampled_from([np.eye(2), np.eye(6), np.ones(3), np.zeros((0, 0)), np.eye(3)[:2]]),  # wrong shape
)


@st.composite
def hostile_edge(draw, known: Sequence[Edge], newest: int, stamp: float) -> Edge:
    """One edge around a graph whose keyframes are 0..newest and whose edges are ``known``."""
    choice = draw(st.integers(0, 9))
    if choice == 0 and known:  # an exact duplicate of an edge already received
        return known[draw(st.integers(0, len(known) - 1))]
    ids = st.one_of(st.integers(-3, newest + 3), st.sampled_from([-1, -(2 ** 40), 2 ** 56, 2 ** 60, 2 ** 63 - 1]))
    kind = draw(st.sampled_from([EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE]))
    if choice in (1, 2):  # a plausible odometry extending the chain (maybe out of order in time)
        source, target = newest, newest + 1
        kind = EdgeKind.ODOMETRY
    elif choice == 3:  # a self-loop
        source = target = draw(ids)
    elif choice == 4 and newest > 0:  # a loop closure between existing keyframes (hostile numbers only)
        source, target = draw(st.integers(0, newest)), draw(st.integers(0, newest))
        kind = EdgeKind.LOOP_CLOSURE
    else:
        source, target = draw(ids), draw(ids)
    if draw(st.integers(0, 9)) == 0:  # wrong dimension: a Pose3 in the 2D graph
        measurement: Any = gtsam.Pose3(gtsam.Rot3.Yaw(draw(st.floats(-3, 3))), np.array([1.0, 0.0, 0.0]))
    else:
        measurement = gtsam.Pose2(draw(coordinate), draw(coordinate), draw(angle))
    information = draw(st.one_of(st.just(INFO), information_2d))
    t = draw(st.one_of(st.just(stamp + 1.0), st.floats(-5.0, stamp + 5.0), any_float, st.just(0.0)))
    return Edge(source, target, measurement, information, kind, t)


@st.composite
def hostile_session(draw):
    """A base graph (0..BASE_KEYFRAMES odometry edges, maybe none: then a loop closure arrives
    before any odometry) and a sequence of hostile edges, each drawn against the graph so far."""
    base_n = draw(st.sampled_from([0, 1, BASE_KEYFRAMES, BASE_KEYFRAMES]))
    edges: List[Edge] = [Edge(k, k + 1, gtsam.Pose2(1.0, 0.0, 0.3), INFO, EdgeKind.ODOMETRY, float(k + 1))
                         for k in range(base_n)]
    if base_n == 0:  # a loop closure before any odometry
        edges.append(Edge(3, 0, gtsam.Pose2(1.0, 0.0, 0.0), INFO, EdgeKind.LOOP_CLOSURE, 1.0))
    newest, stamp = base_n, float(base_n)
    for _ in range(draw(st.integers(1, 12))):
        e = draw(hostile_edge(edges, newest, stamp))
        edges.append(e)
        if e.kind is EdgeKind.ODOMETRY and e.source == newest and e.target == newest + 1:
            newest, stamp = newest + 1, max(stamp, e.stamp if math.isfinite(e.stamp) else stamp)
    # and a good tail: the graph must still take good edges after the hostile ones
    tail = [Edge(k, k + 1, gtsam.Pose2(1.0, 0.0, 0.3), INFO, EdgeKind.ODOMETRY, 1000.0 + k)
            for k in range(base_n, base_n + 3)]
    return edges, tail


# ------------------------------------------------------------------ checks
def check_estimate(backend: Backend) -> None:
    """Finite, within bounds, and every keyframe that was folded is in it."""
    poses = backend.poses()
    for k, p in poses.items():
        m = p.matrix()
        if not np.all(np.isfinite(m)) or float(np.abs(m).max()) > MAX_ESTIMATE:
            raise Corruption(f"keyframe {k}: {m}")
    expected = {k for e in backend.odometry for k in (e.source, e.target)}
    missing = expected - set(poses)
    if missing:
        raise Corruption(f"folded keyframes missing from the estimate: {sorted(missing)[:5]}; faults {backend.faults[-3:]}")


def feed_backend(backend: Backend, edges: Sequence[Edge], tally: Counter) -> Counter:
    """Submit each edge, step; refusals must carry a known reason and be counted once each."""
    refusals: Counter = Counter()
    for e in edges:
        before = sum(backend.rejected.values())
        tally["inputs"] += 1
        try:
            backend.submit(e)
            tally["accepted"] += 1
        except EdgeRejected as err:
            assert err.reason in REJECT_REASONS, err.reason
            refusals[err.reason] += 1
            tally[f"rejected.{err.reason}"] += 1
            assert sum(backend.rejected.values()) == before + 1
        while backend.step() is not None:
            check_estimate(backend)
    return refusals


def assert_session(mode: str, edges: Sequence[Edge]) -> None:
    tally = TALLY.setdefault(mode, Counter())
    backend = Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=3))
    refusals = feed_backend(backend, edges, tally)
    backend.flush()
    check_estimate(backend)
    counted = Counter({k: v for k, v in backend.rejected.items() if k != "solver_error"})
    assert counted == refusals, (counted, refusals)
    tally["solver_error"] += backend.rejected["solver_error"]
    # the graph goes on: good odometry from its newest keyframe is taken and folded
    if backend.newest_keyframe is not None and backend.newest_keyframe in backend.poses():
        n = backend.newest_keyframe
        after = max(backend.keyframe_stamp.values()) + 1.0
        good = Edge(n, n + 10 ** 6, gtsam.Pose2(1.0, 0.0, 0.0), INFO, EdgeKind.ODOMETRY, after)
        backend.submit(good)
        backend.flush()
        check_estimate(backend)
        assert good.target in backend.poses()


# ------------------------------------------------------------------ graph, every mode
@pytest.mark.parametrize("mode", sorted(MODES))
def test_hostile_edges_in_every_mode(mode):
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(hostile_session())
    def run(session):
        edges, tail = session
        try:
            assert_session(mode, list(edges) + list(tail))
        except Corruption:
            TALLY.setdefault(mode, Counter())["corrupted"] += 1
            raise
        except AssertionError:
            raise
        except Exception:
            TALLY.setdefault(mode, Counter())["crashed"] += 1
            raise

    run()
    tally = TALLY[mode]
    print(f"\n{mode}: {dict(tally)}")
    assert tally["inputs"] >= EXAMPLES and tally["crashed"] == 0 and tally["corrupted"] == 0
    assert any(k.startswith("rejected.") for k in tally) and tally["accepted"] > 0


def test_loop_closure_before_any_odometry_in_every_mode():
    lc = Edge(3, 0, gtsam.Pose2(1.0, 0.0, 0.0), INFO, EdgeKind.LOOP_CLOSURE, 1.0)
    for mode in sorted(MODES):
        backend = Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=3))
        with pytest.raises(EdgeRejected) as err:
            backend.submit(lc)
        assert err.value.reason == "unknown_keyframe" and backend.rejected == {"unknown_keyframe": 1}
        assert backend.flush() == [] and backend.poses() == {}
        # through the live intake it is held (its keyframes may still come), then refused once it
        # expires: hold_timeout (10 s) without odometry, not at the idle flush (1 s)
        live = LiveGraph(Backend(make_mode(mode, 2), BackendSettings(dim=2)), LiveSettings(0.2, 1.0), clock=lambda: 0.0)
        assert live.offer(lc, 0.0) == [] and live.held() == 1
        assert live.fold(5.0).refusals == [] and live.held() == 1
        result = live.fold(10.0)
        assert [r.reason for r in result.refusals] == ["unknown_keyframe"] and live.held() == 0
        assert live.backend.rejected == {"unknown_keyframe": 1} and live.backend.poses() == {}


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(hostile_session(), st.integers(0, 3))
def test_hostile_edges_through_the_live_intake(session, seed):
    """LiveGraph (what the node runs): every edge offered comes back as a refusal once, or goes in."""
    edges, tail = session
    clock = [0.0]
    live = LiveGraph(Backend(make_mode("gauss", 2), BackendSettings(dim=2, update_every=3)),
                     LiveSettings(0.1, 0.5), clock=lambda: clock[0])
    refusals = 0
    for n, e in enumerate(list(edges) + list(tail)):
        clock[0] += 0.05 * (1 + (n + seed) % 3)
        refusals += len(live.offer(e, clock[0]))
        result = live.fold(clock[0])
        assert result.error is None, result.error
        refusals += len(result.refusals)
        check_estimate(live.backend)
    for _ in range(1000):  # the stream goes quiet: time passes until everything is folded
        clock[0] += 1.0
        result = live.fold(clock[0])
        assert result.error is None, result.error
        refusals += len(result.refusals)
        if result.action is None and live.queue_length() == 0:
            break
    check_estimate(live.backend)
    assert live.queue_length() == 0
    counted = sum(v for k, v in live.backend.rejected.items() if k != "solver_error")
    assert counted == refusals
    accepted = len(live.backend.arrivals) - 2 * len(live.gaps)  # a bridged gap adds two edges nobody sent (core.gaps)
    assert accepted + refusals == len(edges) + len(tail)


# ------------------------------------------------------------------ adapters
def _rclpy_types():
    pytest.importorskip("nav_msgs.msg")
    from msg_adapters.types import rclpy_types

    return rclpy_types()


frame_id = st.one_of(
    st.integers(-2, 8).map(str),  # near the graph's keyframes 0..4, so that some edges are accepted
    st.integers(-2, 8).map(str),
    st.integers(-(2 ** 70), 2 ** 70).map(str),
    st.sampled_from(["", " 7", "7 ", "1.5", "0x10", "1e3", "+3", "--1", "seven", "٣", "7\n", "0" * 40, "-0"]),
    st.text(max_size=12),
)
stamp_parts = st.tuples(st.integers(-(2 ** 31), 2 ** 31 - 1), st.integers(0, 2 ** 32 - 1))


@st.composite
def odometry_fields(draw) -> Dict[str, Any]:
    q = draw(st.one_of(
        st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),  # rarely unit
        st.floats(-4 * math.pi, 4 * math.pi).map(lambda t: (0.0, 0.0, math.sin(t / 2), math.cos(t / 2))),  # yaw
        st.tuples(any_float, any_float, any_float, any_float)))
    cov = draw(st.one_of(
        st.lists(st.floats(1e-4, 10.0), min_size=6, max_size=6).map(lambda d: np.diag(d).ravel()),  # good
        st.lists(any_float, min_size=36, max_size=36).map(np.array),
        st.lists(st.floats(-1, 1), min_size=36, max_size=36).map(lambda v: _sym(np.reshape(v, (6, 6))).ravel()),
        st.just(np.zeros(36)), st.just(np.diag([1.0, 1.0, 1e6, 1e6, 1e6, -1.0]).ravel()),
        st.sampled_from([1e-300, 1e-16, 1e300]).map(lambda s: (np.eye(6) * s).ravel())))
    position = (draw(coordinate), draw(coordinate), draw(coordinate))
    stamp, dim = draw(stamp_parts), draw(st.sampled_from([2, 2, 3, 4]))
    if draw(st.booleans()):  # well-formed numbers half of the time (then mostly the ids are hostile)
        q, cov = (0.0, 0.0, math.sin(0.1), math.cos(0.1)), np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.0025]).ravel()
        position, stamp, dim = (1.0, 0.5, 0.0), (draw(st.integers(0, 10 ** 6)), draw(st.integers(0, 10 ** 9 - 1))), 2
    return {"source": draw(frame_id), "target": draw(frame_id), "stamp": stamp, "position": position, "q": q,
            "covariance": np.ascontiguousarray(cov, dtype=np.float64), "dim": dim}


def _message(types, f: Dict[str, Any]):
    v3 = lambda: types.new("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)  # noqa: E731
    x, y, z = f["position"]
    qx, qy, qz, qw = f["q"]
    pose = types.new("geometry_msgs/msg/Pose", position=types.new("geometry_msgs/msg/Point", x=x, y=y, z=z),
                     orientation=types.new("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw))
    sec, nanosec = f["stamp"]
    header = types.new("std_msgs/msg/Header", stamp=types.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec),
                       frame_id=f["source"])
    return types.new("nav_msgs/msg/Odometry", header=header, child_frame_id=f["target"],
                     pose=types.new("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=f["covariance"]),
                     twist=types.new("geometry_msgs/msg/TwistWithCovariance",
                                     twist=types.new("geometry_msgs/msg/Twist", linear=v3(), angular=v3()),
                                     covariance=np.zeros(36)))


def message_to_graph(types, f: Dict[str, Any], backend: Backend, tally: Counter) -> None:
    """Message -> adapter -> graph: refused by one of them with a reason, or accepted."""
    msg = _message(types, f)
    tally["inputs"] += 1
    for kind in (EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE):
        try:
            edge = odometry_to_edge(msg, f["dim"], kind)
        except AdapterError as err:
            assert err.reason in ADAPTER_REASONS, err.reason
            tally[f"adapter.{err.reason}"] += 1
            continue
        assert isinstance(edge.source, int) and isinstance(edge.target, int)
        if f["dim"] != 2:
            continue
        try:
            backend.submit(edge)
            tally["accepted"] += 1
            # an accepted edge encodes back into a message (the node announces decisions that way)
            again = odometry_to_edge(edge_to_odometry(edge, types), 2, kind)
            assert (again.source, again.target) == (edge.source, edge.target)
        except EdgeRejected as err:
            assert err.reason in REJECT_REASONS
            tally[f"rejected.{err.reason}"] += 1
        while backend.step() is not None:
            check_estimate(backend)


@pytest.mark.parametrize("flavour", ["rosbags", "rclpy"])
def test_hostile_messages_through_the_adapters(flavour):
    types = default_rosbags_types() if flavour == "rosbags" else _rclpy_types()
    tally = TALLY.setdefault(f"adapters.{flavour}", Counter())

    @settings(max_examples=EXAMPLES * 8, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(st.lists(odometry_fields(), min_size=1, max_size=6))
    def run(fields):
        backend = Backend(make_mode("gauss", 2), BackendSettings(dim=2, update_every=2))
        for k in range(4):
            backend.submit(Edge(k, k + 1, gtsam.Pose2(1.0, 0.0, 0.0), INFO, EdgeKind.ODOMETRY, float(k)))
        for f in fields:
            message_to_graph(types, f, backend, tally)
        backend.flush()
        check_estimate(backend)

    run()
    print(f"\nadapters/{flavour}: {dict(tally)}")
    assert tally["inputs"] >= EXAMPLES * 8
    assert any(k.startswith("adapter.") for k in tally) and tally["accepted"] > 0


def test_wrong_length_covariance_is_refused_by_the_adapter():
    """rosbags' dataclasses take any array (rclpy's setter refuses a wrong length by itself)."""
    types = default_rosbags_types()
    for size in (0, 9, 35, 37):
        f = {"source": "1", "target": "2", "stamp": (1, 0), "position": (1.0, 0.0, 0.0), "q": (0.0, 0.0, 0.0, 1.0),
             "covariance": np.eye(6).ravel()[:size] if size <= 36 else np.ones(size), "dim": 2}
        with pytest.raises(AdapterError) as err:
            odometry_to_edge(_message(types, f), 2, EdgeKind.ODOMETRY)
        assert err.value.reason == "wrong_dimension"


# ------------------------------------------------------------------ the live node
def _collect_fields(n: int) -> List[Dict[str, Any]]:
    """n hostile message field sets, drawn once (derandomized: the same every run)."""
    out: List[Dict[str, Any]] = []

    @settings(max_examples=n, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(odometry_fields())
    def draw(f):
        if f["dim"] == 2 and len(out) < n:
            out.append(f)

    draw()
    return out


def _ring_with_hostile_messages():
    """The clean synthetic ring as messages, and the same with the 200 hostile messages in its middle."""
    from msg_adapters.types import rclpy_types
    from robust_backend.datasets import synthetic
    from robust_backend.datasets.stream import robot_stream
    from robust_backend.tools import live_run as H

    types = rclpy_types()
    world = synthetic.generate("synthetic_ring")
    stream = robot_stream(world)
    clean = H.stream_messages(stream, types)
    hostile = [(n % 2 == 1, _message(types, f)) for n, f in enumerate(_collect_fields(200))]
    half = len(clean) // 2
    return world, stream, clean, hostile, clean[:half] + hostile + clean[half:]


def _live_graph_run(mode: str, messages) -> LiveGraph:
    """Messages -> adapters -> LiveGraph (what the node's worker runs), a fake clock, until all is folded."""
    clock = [0.0]
    live = LiveGraph(Backend(make_mode(mode, 2, {"rrr.odometry_rate": 0.0}), BackendSettings(dim=2)),
                     LiveSettings(0.2, 1.0), clock=lambda: clock[0])
    for is_lc, msg in messages:
        clock[0] += 0.001
        try:
            edge = odometry_to_edge(msg, 2, EdgeKind.LOOP_CLOSURE if is_lc else EdgeKind.ODOMETRY)
        except AdapterError:
            continue
        live.offer(edge, clock[0])
        while live.fold(clock[0]).action:
            pass
    for _ in range(100):
        clock[0] += 1.0
        if live.fold(clock[0]).action is None and live.queue_length() == 0:
            break
    return live


@pytest.mark.parametrize("mode", MODES)
def test_hostile_messages_leave_the_clean_map_in_every_mode(mode):
    """The clean ring with 200 hostile messages in its middle gives every keyframe of the clean ring
    and an estimate within 1 % RMSE of the clean ring alone: no hostile odometry edge goes in (odometry
    is not judged by any mode), and each robust mode keeps the valid-looking hostile loop closures from
    bending the map. gauss takes every well-formed loop closure by definition: it must equal the clean
    ring plus exactly the hostile loop closures it took. (The draws differ with the tests collected:
    hypothesis; run with the whole suite too.)"""
    from robust_backend.evaluation.metrics import position_rmse

    world, stream, clean, hostile, mixed = _ring_with_hostile_messages()
    reference = _live_graph_run(mode, clean).backend
    live = _live_graph_run(mode, mixed)
    poses = live.backend.poses()
    assert sorted(poses) == sorted(reference.poses()) == sorted(world.ground_truth)
    odometry = lambda b: [(e.source, e.target, e.stamp) for e in b.odometry]  # noqa: E731
    assert odometry(live.backend) == odometry(reference)
    clean_lcs = {(e.source, e.target, round(e.stamp, 6)) for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE}
    taken = [lc.edge for i, lc in live.backend.loop_closures.items()
             if live.backend.decisions[i].state is State.ACCEPTED
             and (lc.edge.source, lc.edge.target, round(lc.edge.stamp, 6)) not in clean_lcs]
    rmse = position_rmse(poses, world.ground_truth)
    if mode == "gauss":
        assert taken, "the hostile draws hold well-formed loop closures (else this test checks nothing)"
    if taken:  # gauss takes every one; MM one its model cannot tell (chi2 under its switch point, e.g. 41 < 92)
        # the clean ring with only those hostile messages, in the same place of the stream
        taken_keys = {(e.source, e.target, round(e.stamp, 6)) for e in taken}

        def names_a_pair(m) -> bool:  # ids as the adapter reads them ("-0", "05" name keyframes 0 and 5)
            try:  # and the stamp: a second message naming the same pair may have been refused (duplicate)
                stamp = round(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, 6)
                return (parse_id(m.header.frame_id), parse_id(m.child_frame_id), stamp) in taken_keys
            except AdapterError:
                return False

        only = [(is_lc, m) for is_lc, m in hostile if is_lc and names_a_pair(m)]
        half = len(clean) // 2
        alone = _live_graph_run(mode, clean[:half] + only + clean[half:]).backend
        if mode == "gauss":
            # the same graph: loop closures that wreck the ring leave several optima, and which one
            # an incremental solve reaches depends on how the updates were cut (held hostile messages
            # change that): the estimate must be as good an optimum of it as the clean run's
            def accepted(b):
                return sorted((lc.edge.source, lc.edge.target, round(lc.edge.stamp, 6)) for i, lc in b.loop_closures.items()
                              if b.decisions[i].state is State.ACCEPTED)
            assert accepted(live.backend) == accepted(alone)
            assert live.backend.objective() <= 1.01 * alone.objective(), (live.backend.objective(), alone.objective())
            return
        expected = position_rmse(alone.poses(), world.ground_truth)
    else:
        expected = position_rmse(reference.poses(), world.ground_truth)
    assert rmse == pytest.approx(expected, rel=0.01), (rmse, expected, [(e.source, e.target) for e in taken])


def test_hostile_messages_into_the_live_node(tmp_path, backend_node):
    """backend_node (subprocess, loopback) fed a ring with hostile messages in between: it stays up,
    every message sent is in the graph or refused once (persisted document + counters), one warning
    per refusal and no traceback, and the map is the clean ring's: every keyframe in the path, the
    estimate within 1 % RMSE of the clean ring alone, no hostile loop closure accepted."""
    from robust_backend.tools import live_run as H
    from robust_backend.live import persist
    from robust_backend.evaluation.metrics import position_rmse

    world, stream, clean, hostile, messages = _ring_with_hostile_messages()
    state = tmp_path / "state.json"
    domain = H.private_domain()
    node = H.NodeProcess(domain, {"mode": "dcs", "flush_timeout": 0.5, "diagnostics_period": 0.25,
                                  "persist_path": str(state), "persist_period": 3600.0}, tmp_path / "node.log")
    ros = H.Ros(domain)
    try:
        ros.publishers(len(messages))
        ros.wait_for_node()
        ros.publish(messages)

        def settled(rec) -> bool:
            d = rec.diagnostics or {}
            return d.get("queue_length") == "0" and int(d.get("keyframes", 0)) > 0

        # Every message must be accounted for (graph or refusal), and every clean odometry edge is in
        # the graph: a hostile odometry edge that is valid but stamped far ahead (a dead end) must not
        # make the rest of the chain out_of_order_stamp / unknown_keyframe.
        ok = ros.wait_until(settled, 240.0)  # generous: CI machines are loaded
        assert ok, (ros.snapshot().diagnostics, node.log()[-4000:])
        time.sleep(1.5)  # idle flush of anything still held
        assert ros.wait_until(settled, 10.0)
        rec = ros.snapshot()
    finally:
        ros.close()
        rc = node.stop()
    log = node.log()
    assert rc == 0 and "Traceback" not in log, log[-3000:]
    doc = persist.read(str(state))
    counters = dict(doc["node_counters"])
    for k, v in doc["backend_counters"].items():
        counters[k] = counters.get(k, 0) + v
    refused = sum(counters.values())
    assert len(doc["edges"]) + refused == len(messages), (len(doc["edges"]), counters, len(messages))
    assert refused >= len(hostile) // 2 and counters.get("solver_error", 0) == 0
    in_graph = {(e.source, e.target) for e in map(persist.edge_from_record, doc["edges"]) if e.kind is EdgeKind.ODOMETRY}
    lost = [(e.source, e.target) for e in stream.edges if e.kind is EdgeKind.ODOMETRY and (e.source, e.target) not in in_graph]
    assert lost == [], (lost[:5], counters)
    assert sum(1 for line in log.splitlines() if "WARN" in line and "refused" in line) == refused
    order = H.keyframe_order(stream)
    assert len(rec.paths[-1][1].poses) == len(order) == int(rec.diagnostics["keyframes"])
    assert rec.diagnostics.get("odometry_gaps") == "0"
    poses = H.final_poses(rec, order)
    reference = _live_graph_run("dcs", clean).backend.poses()
    assert position_rmse(poses, world.ground_truth) == pytest.approx(position_rmse(reference, world.ground_truth), rel=0.01)
    clean_lcs = {(e.source, e.target) for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE}
    last = {(m.header.frame_id, m.child_frame_id, m.header.stamp.sec, m.header.stamp.nanosec): ok
            for _, ok, m in sorted(rec.decisions, key=lambda d: d[0])}
    accepted = {(int(k[0]), int(k[1])) for k, ok in last.items() if ok}
    assert accepted <= clean_lcs, sorted(accepted - clean_lcs)
    TALLY["live_node"] = Counter(inputs=len(hostile), accepted=len(doc["edges"]) - len(clean), **{
        f"rejected.{k}": v for k, v in counters.items()})
    print(f"\nlive node: {len(hostile)} hostile messages among {len(clean)} good ones; refused {counters}")
