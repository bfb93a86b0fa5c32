"""LiveGraph: two topics delivered in any interleaving give exactly the offline groups and result."""
from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from robust_backend.datasets import synthetic
from robust_backend.datasets.outliers import inject
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.evaluation.run import run_stream
from robust_backend.core.graph import Backend, BackendSettings
from robust_backend.live.live import LiveGraph, LiveSettings
from robust_backend.robust import make_mode


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _live(mode: str = "gauss", settings: BackendSettings | None = None, window: float = 0.2, flush: float = 1.0):
    settings = settings or BackendSettings()
    clock = FakeClock()
    backend = Backend(make_mode(mode, settings.dim), settings)
    return LiveGraph(backend, LiveSettings(window, flush), clock), clock


def _drain(live: LiveGraph, clock: FakeClock, log: list) -> None:
    while (result := live.fold(clock.t)).action is not None:
        log.extend(result.refusals)
        assert result.error is None


def _deliver(live: LiveGraph, clock: FakeClock, messages, dt: float = 1e-4) -> list:
    refusals: list = []
    for edge in messages:
        clock.t += dt
        refusals += live.offer(edge, clock.t)
        _drain(live, clock, refusals)
    clock.t += live.settings.flush_timeout + 1.0
    _drain(live, clock, refusals)
    return refusals


def _interleave(edges, rng, lc_bias: float):
    """A random merge of the two topics that keeps each topic's own order."""
    odo = [e for e in edges if e.kind is EdgeKind.ODOMETRY]
    lcs = [e for e in edges if e.kind is EdgeKind.LOOP_CLOSURE]
    out, i, j = [], 0, 0
    while i < len(odo) or j < len(lcs):
        take_lc = j < len(lcs) and (i >= len(odo) or rng.random() < lc_bias)
        if take_lc:
            out.append(lcs[j]); j += 1
        else:
            out.append(odo[i]); i += 1
    return out


@pytest.fixture(scope="module")
def world():
    ds = inject(synthetic.generate("synthetic_ring"), 30, policy="random", seed=3)
    stream = robot_stream(ds)
    offline = run_stream(stream, "gauss", BackendSettings())
    return stream, offline


@pytest.mark.parametrize("lc_bias", [0.2, 0.5, 0.8])  # loop closures behind / even / ahead of odometry
def test_any_interleaving_gives_the_offline_result(world, lc_bias):
    stream, offline = world
    live, clock = _live()
    refusals = _deliver(live, clock, _interleave(stream.edges, np.random.default_rng(7), lc_bias))
    assert refusals == []
    poses = live.backend.poses()
    assert len(poses) == len(offline.poses)
    assert live.backend.updates == offline.backend.updates
    for k, pose in offline.poses.items():
        assert poses[k].equals(pose, 1e-9), k
    assert {i: d.state for i, d in live.backend.decisions.items()} == \
        {i: d.state for i, d in offline.backend.decisions.items()}


def _odometry(n: int, stamp0: float = 0.0):
    info = np.diag([100.0, 100.0, 100.0])
    return [Edge(k, k + 1, gtsam.Pose2(1, 0, 0), info, EdgeKind.ODOMETRY, stamp0 + k + 1) for k in range(n)]


def test_early_loop_closure_is_held_until_its_keyframe_exists():
    live, clock = _live(settings=BackendSettings(update_every=2))
    odo = _odometry(6)
    lc = Edge(5, 0, gtsam.Pose2(-5, 0, 0), np.eye(3) * 10, EdgeKind.LOOP_CLOSURE, 5.0)
    assert live.offer(lc, 0.0) == [] and live.held() == 1
    for e in odo[:5]:
        assert live.offer(e, 0.01) == []
    assert live.held() == 0 and live.backend.loop_closures[0].edge is lc


def test_a_loop_closure_naming_a_keyframe_that_never_comes_expires_once():
    live, clock = _live(settings=BackendSettings(update_every=2))
    odo = _odometry(6)
    for e in odo[:3]:
        live.offer(e, 0.0)
    bogus = Edge(99999, 1, gtsam.Pose2(), np.eye(3), EdgeKind.LOOP_CLOSURE, 2.5)
    assert live.offer(bogus, 0.0) == []
    # odometry continuing from a keyframe stamped after it (3.0 s): the keyframe should exist by now
    refusals = live.offer(odo[3], 0.01)
    assert [r.reason for r in refusals] == ["future_keyframe"]
    assert live.backend.rejected["future_keyframe"] == 1 and live.held() == 0


def test_a_dead_end_odometry_stamped_far_ahead_does_not_expire_held_loop_closures():
    live, clock = _live(settings=BackendSettings(update_every=10))
    odo = _odometry(6)
    for e in odo[:3]:
        live.offer(e, 0.0)
    early = Edge(5, 0, gtsam.Pose2(-5, 0, 0), np.eye(3) * 10, EdgeKind.LOOP_CLOSURE, 5.0)
    assert live.offer(early, 0.0) == []
    assert live.offer(Edge(3, 900, gtsam.Pose2(1, 0, 0), np.eye(3) * 10, EdgeKind.ODOMETRY, 3600.0), 0.01) == []
    for e in odo[3:5]:
        assert live.offer(e, 0.02) == []
    # the dead end waits (it may be a robot that paused an hour); the chain went on from 3 without it,
    # so after hold_timeout it is refused as a branch, never in the graph
    assert live.held() == 1 and live.backend.loop_closures[0].edge is early
    result = live.fold(10.5)
    assert result.action == "expire" and [r.reason for r in result.refusals] == ["not_chain"]
    assert live.held() == 0 and 900 not in live.backend.keyframe_ordinal


def test_odometry_stamped_far_ahead_goes_in_when_nothing_contradicts_it():
    """A robot that stood still for an hour: its next odometry edge waits hold_timeout, then extends the chain."""
    live, clock = _live(settings=BackendSettings(update_every=10))
    for e in _odometry(3):
        live.offer(e, 0.0)
    assert live.offer(Edge(3, 4, gtsam.Pose2(1, 0, 0), np.eye(3) * 10, EdgeKind.ODOMETRY, 3600.0), 0.0) == []
    assert live.held() == 1 and 4 not in live.backend.keyframe_ordinal
    result = live.fold(10.5)
    assert result.action == "expire" and result.refusals == [] and live.held() == 0
    assert live.order[-1] == 4 and live.backend.keyframe_stamp[4] == 3600.0


def test_held_loop_closure_survives_an_odometry_stall_and_expires_after_hold_timeout():
    """Under load the odometry topic can stall for seconds while loop closures keep coming:
    a held loop closure waits hold_timeout (10 s), not reorder_window, and update time does not count."""
    live, clock = _live(settings=BackendSettings(update_every=10), window=0.2)
    for e in _odometry(3):
        live.offer(e, 0.0)
    live.offer(Edge(50, 1, gtsam.Pose2(), np.eye(3), EdgeKind.LOOP_CLOSURE, 100.0), 0.0)
    for t in (0.3, 2.0, 5.0, 9.0):  # other loop closures keep the stream from going idle
        live.offer(Edge(3, 1, gtsam.Pose2(2, 0.01 * t, 0), np.eye(3) * 10, EdgeKind.LOOP_CLOSURE, t), t)
        assert live.due(t + 0.01) != "expire" and live.held() == 1
    assert live.next_deadline(9.5) == pytest.approx(10.0)
    result = live.fold(10.0)
    assert result.action == "expire" and [r.reason for r in result.refusals] == ["future_keyframe"]


def test_held_loop_closure_waits_for_a_trailing_odometry_topic_past_hold_timeout():
    """The executor serves both topics alternately, so under load odometry (more messages) trails
    the loop closures: while odometry still arrives, a held loop closure neither expires after
    hold_timeout nor at an idle flush; it is folded when its keyframe comes (the failure CI saw:
    hundreds of valid loop closures refused 11 s after they came while odometry caught up)."""
    live, clock = _live(settings=BackendSettings(update_every=5), flush=1.0)
    odo = _odometry(40)
    for e in odo[:3]:
        live.offer(e, 0.0)
    early = Edge(30, 2, gtsam.Pose2(-28, 0, 0), np.eye(3) * 10, EdgeKind.LOOP_CLOSURE, 30.0)
    assert live.offer(early, 0.0) == [] and live.held() == 1
    log: list = []
    for i, e in enumerate(odo[3:29]):  # odometry trickles in, one edge per 0.9 s: 23 s in all
        clock.t = 0.9 * (i + 1)
        assert live.offer(e, clock.t) == []
        _drain(live, clock, log)
    assert log == [] and live.held() == 1
    clock.t += 0.95  # quiet for almost flush_timeout, then the keyframe comes
    assert live.offer(odo[29], clock.t) == [] and live.held() == 0
    assert live.backend.loop_closures[0].edge is early


def test_idle_flush_folds_what_is_queued_and_keeps_held_loop_closures():
    """Both topics silent for flush_timeout (a DDS stall at the end of a stream): the queued edges
    are folded, the held loop closure keeps waiting for hold_timeout of odometry silence."""
    live, clock = _live(settings=BackendSettings(update_every=10), flush=1.0)
    for e in _odometry(3):
        live.offer(e, 0.0)
    live.offer(Edge(8, 1, gtsam.Pose2(), np.eye(3), EdgeKind.LOOP_CLOSURE, 8.0), 0.0)
    result = live.fold(1.0)
    assert result.action == "flush" and result.refusals == [] and live.held() == 1
    assert live.due(5.0) is None and live.next_deadline(5.0) == pytest.approx(10.0)
    result = live.fold(10.0)
    assert result.action == "expire" and [r.reason for r in result.refusals] == ["future_keyframe"]
    assert "no odometry for hold_timeout 10 s" in result.refusals[0].message and live.queue_length() == 0


def test_complete_group_waits_for_loop_closures_in_flight():
    live, clock = _live(settings=BackendSettings(update_every=2), window=0.2)
    odo = _odometry(4)
    for e in odo[:3]:  # keyframes 0..3: group 0 = {0, 1, 2}, keyframe 3 starts group 1
        live.offer(e, 0.0)
    assert live.backend.complete_groups() == 1
    assert live.due(0.05) is None  # no loop closure stamped after keyframe 2 yet: wait
    late = Edge(2, 0, gtsam.Pose2(2, 0, 0), np.eye(3) * 10, EdgeKind.LOOP_CLOSURE, 2.0)
    live.offer(late, 0.06)
    assert live.due(0.07) is None  # stamped at keyframe 2 itself: more may follow
    live.offer(Edge(3, 1, gtsam.Pose2(2, 0, 0), np.eye(3) * 10, EdgeKind.LOOP_CLOSURE, 3.0), 0.08)
    assert live.due(0.09) == "step"  # a later loop closure arrived: group 0 is settled
    report = live.fold(0.09).reports[0]
    assert report.group == 0 and report.loop_closures_added == 1


def test_complete_group_folds_after_the_window_without_loop_closures():
    live, clock = _live(settings=BackendSettings(update_every=2), window=0.2, flush=5.0)
    for e in _odometry(3):
        live.offer(e, 1.0)
    assert live.due(1.1) is None
    assert live.next_deadline(1.1) == pytest.approx(1.2)
    assert live.due(1.2001) == "step"


def test_idle_stream_is_flushed():
    live, clock = _live(settings=BackendSettings(update_every=10), flush=1.0)
    for e in _odometry(3):
        live.offer(e, 0.0)
    assert live.due(0.5) is None
    assert live.due(1.0) == "flush"
    clock.t = 1.0
    result = live.fold(1.0)
    assert len(live.backend.poses()) == 4 and live.queue_length() == 0 and result.action == "flush"


def test_solver_error_is_caught():
    live, clock = _live(settings=BackendSettings(update_every=10), flush=1.0)
    for e in _odometry(3):
        live.offer(e, 0.0)

    def boom(interrupted=None):
        raise RuntimeError("indeterminant system")

    live.backend.flush = boom
    result = live.fold(2.0)
    assert result.action == "flush" and "indeterminant" in result.error


def test_refusals_come_back_once_each():
    live, clock = _live(settings=BackendSettings(update_every=10))
    odo = _odometry(4)
    for e in odo:
        live.offer(e, 0.0)
    bad = [
        dataclasses.replace(odo[0], kind=EdgeKind.LOOP_CLOSURE, source=2, target=2),  # self loop
        Edge(-7, 1, gtsam.Pose2(), np.eye(3), EdgeKind.LOOP_CLOSURE, 4.0),  # unknown keyframe
        Edge(1, 2, gtsam.Pose3(), np.eye(6), EdgeKind.LOOP_CLOSURE, 4.0),  # 3D edge in a 2D graph
    ]
    reasons = [r.reason for e in bad for r in live.offer(e, 0.0)]
    assert reasons == ["self_loop", "unknown_keyframe", "wrong_dimension"]


def test_the_window_is_waited_once_not_once_per_group_behind_a_backlog():
    live, clock = _live(settings=BackendSettings(update_every=2), window=5.0, flush=50.0)
    for e in _odometry(7):  # keyframes 0..7: groups 0, 1, 2 complete, keyframe 7 starts group 3
        live.offer(e, 0.0)
    assert live.backend.complete_groups() == 3
    assert live.due(4.9) is None
    clock.t = 5.0
    assert live.fold(5.0).action == "step"
    assert live.due(5.0) == "step"  # group 1 has been complete just as long: no second window
    assert live.next_deadline(5.0) == pytest.approx(5.0)


def test_an_edge_arriving_cuts_the_final_passes_and_the_next_idle_flush_runs_them():
    """The idle flush's final relinearisations (up to a minute on City10000) give way to new
    edges: ``interrupted`` is asked before each pass; cut short, the passes run at the next idle."""
    ds = inject(synthetic.generate("synthetic_ring"), 10, policy="random", seed=3)

    def folded():
        live, clock = _live("sc", BackendSettings(update_every=10), flush=1.0)
        for e in robot_stream(ds).edges:
            live.offer(e, 0.0)
            while live.fold(0.0).action == "step":
                pass
        return live, clock

    live, clock = folded()
    asked = []
    clock.t = 1.0
    result = live.fold(1.0, interrupted=lambda: asked.append(1) or len(asked) > 1)  # one pass, then an edge
    backend = live.backend
    assert result.action == "flush" and backend.pending() == 0
    assert backend.final_passes == 1 and backend.unconverged()
    assert live.due(1.5) is None and live.due(2.0) == "flush"  # nothing queued, yet the passes are owed
    clock.t = 2.0
    assert live.fold(2.0).action == "flush"
    assert backend.final_passes >= 1 and not backend.unconverged()
    assert live.due(10.0) is None
    # the cut passes, resumed, end where one uncut flush ends
    uncut, _ = folded()
    assert uncut.fold(1.0).action == "flush" and not uncut.backend.unconverged()
    assert backend.objective() == pytest.approx(uncut.backend.objective(), rel=1e-9)
    expected = uncut.backend.poses()
    assert max(np.linalg.norm(p.translation() - expected[k].translation()) for k, p in backend.poses().items()) < 1e-9


def test_late_odometry_is_held_until_its_source_exists():
    """Odometry whose source keyframe has not arrived (the edge before it late) waits for it."""
    live, clock = _live(settings=BackendSettings(update_every=3))
    odo = _odometry(8)
    for e in odo[:3]:
        live.offer(e, 0.0)
    for e in odo[4:]:  # 3->4 comes last
        assert live.offer(e, 0.1) == []
    assert live.held() == 4 and live.held_odometry() == 4 and live.order == [0, 1, 2, 3]
    assert live.offer(odo[3], 0.2) == []
    assert live.held() == 0 and live.order == list(range(9)) and live.gaps == []


@pytest.mark.parametrize("gap_sigma", [0.0, 1.0])
def test_a_lost_odometry_message_is_bridged_and_every_later_keyframe_kept(gap_sigma):
    """A gap that never fills (a sample lost by DDS): after hold_timeout one warning, a bridge from
    the chain's head that says nothing (with gap_sigma, also the guess that the robot moved one
    step, as a loop closure the mode decides), and the map goes on: every later keyframe and loop
    closure is in."""
    settings = BackendSettings(update_every=3)
    clock = FakeClock()
    live = LiveGraph(Backend(make_mode("gauss", 2), settings), LiveSettings(gap_sigma=gap_sigma), clock)
    odo = _odometry(12)
    for e in odo[:5]:
        live.offer(e, 0.0)
    lc = Edge(11, 2, gtsam.Pose2(-9, 0, 0), np.eye(3) * 10, EdgeKind.LOOP_CLOSURE, 11.0)
    for e in odo[6:]:  # 5->6 is lost
        assert live.offer(e, 0.5) == []
    assert live.offer(lc, 0.5) == []
    log: list = []
    clock.t = 5.0
    _drain(live, clock, log)
    assert live.gaps == [] and live.held() == 7  # still waiting: 5->6 may be late
    clock.t = 10.6
    result = live.fold(clock.t)
    assert result.action == "expire" and result.refusals == [] and live.gaps == [(5, 6)]
    assert len(result.warnings) == 1 and "odometry_gap" in result.warnings[0]
    for clock.t in (20.0, 30.0):  # fold the groups, then the idle flush
        _drain(live, clock, log)
    assert log == [] and live.held() == 0 and live.queue_length() == 0
    poses = live.backend.poses()
    assert sorted(poses) == list(range(13)) and all(np.isfinite(p.x()) for p in poses.values())
    edges = [(lc.edge.source, lc.edge.target) for _, lc in sorted(live.backend.loop_closures.items())]
    assert edges == ([(5, 6)] if gap_sigma else []) + [(11, 2)], edges
    assert all(d.state.name == "ACCEPTED" for d in live.backend.decisions.values())
    step = poses[5].between(poses[6])  # the loop closure 11 -> 2 fixes the unknown step: 1 m, as sent;
    if gap_sigma:  # the guess (0 m, sd 1) pulls it back
        assert 0.5 < step.x() < 0.95 and abs(step.y()) < 0.05, step
    else:
        assert abs(step.x() - 1.0) < 0.05 and abs(step.y()) < 0.05, step


def test_a_dead_end_odometry_from_an_unknown_keyframe_is_refused_once_the_chain_goes_on():
    live, clock = _live(settings=BackendSettings(update_every=3))
    odo = _odometry(8)
    for e in odo[:3]:
        live.offer(e, 0.0)
    assert live.offer(Edge(500, 501, gtsam.Pose2(1, 0, 0), np.eye(3), EdgeKind.ODOMETRY, 4.0), 0.0) == []
    for e in odo[3:]:
        live.offer(e, 1.0)
    clock.t = 10.5
    result = live.fold(clock.t)
    assert [r.reason for r in result.refusals] == ["future_keyframe"] and live.gaps == []
    assert 501 not in live.backend.keyframe_ordinal and live.held() == 0


def test_held_edges_are_bounded():
    live, clock = _live(settings=BackendSettings(update_every=3))
    live.settings.max_held = 3
    for e in _odometry(2):
        live.offer(e, 0.0)
    refusals = []
    for k in range(5):
        refusals += live.offer(Edge(10 + k, 0, gtsam.Pose2(), np.eye(3), EdgeKind.LOOP_CLOSURE, 10.0 + k), 0.1 * k)
    assert [r.reason for r in refusals] == ["hold_overflow"] * 2 and live.held() == 3
    assert [r.edge.source for r in refusals] == [10, 11] and live.backend.rejected["hold_overflow"] == 2


def test_odometry_between_existing_keyframes_or_off_an_old_one_is_refused_as_not_chain():
    """Odometry is not judged by a robust mode, so it must extend the chain from its head."""
    live, clock = _live(settings=BackendSettings(update_every=3))
    for e in _odometry(5):
        live.offer(e, 0.0)
    twice = Edge(1, 2, gtsam.Pose2(1, 0.5, 0.2), np.eye(3) * 100, EdgeKind.ODOMETRY, 2.0)
    branch = Edge(2, 9, gtsam.Pose2(1, 0.5, 0.2), np.eye(3) * 100, EdgeKind.ODOMETRY, 3.0)
    refusals = live.offer(twice, 0.1) + live.offer(branch, 0.1)
    assert [r.reason for r in refusals] == ["not_chain", "not_chain"]
    assert 9 not in live.backend.keyframe_ordinal
