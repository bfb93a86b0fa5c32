"""The odom input without ROS: keyframes by distance / angle / period, the odometry edge and its
covariance (growth or odometry_sigmas), refusals, loop closures by stamp resolved and corrected;
the simulated robot's samples give back the world's own odometry edges. 2D and 3D."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from msg_adapters import AdapterError
from msg_adapters.odom import NamedLoop, OdomSample, odometry_to_sample, parse_name, stamp_name
from robust_backend.core.edges import EdgeKind
from robust_backend.datasets import robot_sim, synthetic
from robust_backend.live.keyframer import KeyframeSettings, Keyframer, OdomRefused, sigmas_covariance
from robust_backend.live.stamped_loops import StampResolver

COV = np.diag([1e-4] * 6)


def _pose(dim: int, x: float, y: float, yaw: float):
    if dim == 2:
        return gtsam.Pose2(x, y, yaw)
    return gtsam.Pose3(gtsam.Rot3.Yaw(yaw), np.array([x, y, 0.1 * x]))


def _sample(dim, t, x, y=0.0, yaw=0.0, cov=COV, frame="odom"):
    return OdomSample(t, frame, _pose(dim, x, y, yaw), np.asarray(cov, dtype=float))


@pytest.mark.parametrize("dim", [2, 3])
def test_keyframes_by_distance_angle_and_period(dim):
    kf = Keyframer(dim, KeyframeSettings(distance=1.0, angle=0.5, period=3.0))
    made = []
    # 0.25 m per sample along x: a keyframe every 4 samples; then a turn in place; then standing still
    track = [(0.1 * i, 0.25 * i, 0.0) for i in range(9)] + [(1.0, 2.0, 0.3), (1.1, 2.0, 0.6)] + [
        (1.1 + 0.5 * i, 2.0, 0.6) for i in range(1, 8)]
    for t, x, yaw in track:
        made.append(kf.offer(_sample(dim, t, x, yaw=yaw))[0])
    ids = [(k.id, round(k.stamp, 3)) for k in made if k is not None]
    # t 0 (first), 0.4 (1 m), 0.8 (2 m), 1.1 (turned 0.6 rad), 4.1 (3 s later, not moving)
    assert ids == [(0, 0.0), (1, 0.4), (2, 0.8), (3, 1.1), (4, 4.1)]


@pytest.mark.parametrize("dim", [2, 3])
def test_the_edge_is_the_relative_odometry_weighed_by_the_covariance_growth(dim):
    kf = Keyframer(dim, KeyframeSettings(distance=1.0))
    kf.offer(_sample(dim, 1.0, 0.0, yaw=math.pi / 2))
    # growth of 4e-4 on x of the odometry frame = on y of keyframe 0 (turned 90 degrees), 1e-4 elsewhere
    grown = COV + np.diag([4e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    _, edge = kf.offer(_sample(dim, 2.0, 0.0, y=1.5, yaw=math.pi / 2, cov=grown))
    assert edge.kind is EdgeKind.ODOMETRY and (edge.source, edge.target, edge.stamp) == (0, 1, 2.0)
    # 1.5 m along odometry y = 1.5 m ahead of keyframe 0
    assert edge.measurement.translation()[0] == pytest.approx(1.5) and abs(edge.measurement.translation()[1]) < 1e-12
    cov = np.linalg.inv(edge.information)
    x, y = (0, 1) if dim == 2 else (3, 4)  # GTSAM order: 2D (x, y, theta), 3D (rot, trans)
    assert cov[y, y] == pytest.approx(4e-4) and cov[x, x] == pytest.approx(1e-4) and kf.from_growth == 1


@pytest.mark.parametrize("dim", [2, 3])
def test_a_covariance_that_does_not_grow_gives_the_odometry_sigmas(dim):
    sigmas = (0.1, 0.2, 0.3, 0.01, 0.02, 0.03)
    kf = Keyframer(dim, KeyframeSettings(distance=1.0, odometry_sigmas=sigmas))
    kf.offer(_sample(dim, 1.0, 0.0))
    _, edge = kf.offer(_sample(dim, 2.0, 1.0))  # the same covariance: a constant one
    expected = sigmas_covariance(sigmas)
    cov = np.linalg.inv(edge.information)
    if dim == 2:
        assert np.allclose(np.diag(cov), np.diag(expected)[[0, 1, 5]])
    else:
        assert np.allclose(np.diag(cov), np.diag(expected)[[3, 4, 5, 0, 1, 2]])
    assert kf.from_sigmas == 1


def test_time_backwards_and_another_frame_are_refused_and_change_nothing():
    kf = Keyframer(2)
    kf.offer(_sample(2, 5.0, 0.0))
    for sample, reason in [(_sample(2, 4.0, 3.0), "odom_time_backwards"), (_sample(2, 5.0, 3.0), "odom_time_backwards"),
                           (_sample(2, 6.0, 3.0, frame="map"), "odom_wrong_frame")]:
        with pytest.raises(OdomRefused) as err:
            kf.offer(sample)
        assert err.value.reason == reason
    assert len(kf.keyframes) == 1 and kf.last.stamp == 5.0
    assert kf.offer(_sample(2, 6.0, 3.0))[0] is not None  # the stream goes on


def _odom_msg(cov):
    from types import SimpleNamespace as NS

    pose = NS(position=NS(x=0.0, y=0.0, z=0.0), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0))
    return NS(header=NS(frame_id="odom", stamp=NS(sec=1, nanosec=0)), child_frame_id="base_link",
              pose=NS(pose=pose, covariance=list(np.asarray(cov, dtype=float).reshape(36))))


@pytest.mark.parametrize("dim", [2, 3])
def test_bad_covariances_are_refused_by_reason(dim):
    nan = COV.copy()
    nan[5, 5] = math.nan
    non_pd = COV.copy()
    non_pd[0, 0] = -1.0
    for cov, reason in [(np.zeros((6, 6)), "odom_zero_covariance"), (nan, "odom_not_finite"),
                        (non_pd, "odom_not_positive_definite")]:
        with pytest.raises(AdapterError) as err:
            odometry_to_sample(_odom_msg(cov), dim)
        assert err.value.reason == reason
    assert odometry_to_sample(_odom_msg(COV), dim).frame == "odom"


def test_stamp_names_round_trip():
    assert stamp_name(1712.05) == "@1712.050000000" and parse_name("@1712.050000000", "f") == 1712.05
    assert parse_name("@3.5", "f") == 3.5 and parse_name("17", "f") == 17
    with pytest.raises(AdapterError) as err:
        parse_name("@3.5s", "f")
    assert err.value.reason == "bad_stamp_name"


def _loop(a, b, z, stamp=None):
    return NamedLoop(a, b, z, np.eye(3), stamp if stamp is not None else max(a, b), (str(a), str(b)))


def test_a_stamp_maps_to_the_nearest_keyframe_corrected_by_the_odometry_between():
    kf = Keyframer(2, KeyframeSettings(distance=1.0))
    for i in range(41):  # 0.1 m per 0.1 s along x: keyframes every 1 s
        kf.offer(_sample(2, 10.0 + 0.1 * i, 0.1 * i))
    resolver = StampResolver(kf, wait=1.0)
    # the robot at 10.32 s (x = 0.32) saw itself at 12.0 s (x = 2.0): T_a_b = 1.68 m
    edges, refusals = resolver.offer(_loop(10.32, 12.0, gtsam.Pose2(1.68, 0.0, 0.0)), now=0.0)
    assert not refusals and len(edges) == 1
    e = edges[0]
    assert (e.source, e.target, e.kind) == (0, 2, EdgeKind.LOOP_CLOSURE) and e.stamp == pytest.approx(12.0)
    assert e.measurement.x() == pytest.approx(2.0) and abs(e.measurement.y()) < 1e-12  # corrected to keyframe 0
    assert resolver.corrected == 1


def test_too_old_is_refused_at_once_too_new_waits_then_is_refused():
    kf = Keyframer(2, KeyframeSettings(distance=1.0))
    for i in range(9):  # to 10.8 s, 0.8 m: one keyframe (10.0 s)
        kf.offer(_sample(2, 10.0 + 0.1 * i, 0.1 * i))
    resolver = StampResolver(kf, wait=2.0)
    z = gtsam.Pose2()
    _, refusals = resolver.offer(_loop(9.0, 10.5, z), now=0.0)
    assert [r.reason for r in refusals] == ["stamp_too_old"]
    edges, refusals = resolver.offer(_loop(10.0, 30.0, z), now=0.0)  # odometry not there yet
    assert not edges and not refusals and resolver.waiting() == 1
    edges, refusals = resolver.offer(_loop(10.0, 10.75, z), now=0.5)  # covered, after the newest keyframe
    assert resolver.waiting() == 2 and not edges  # a nearer keyframe may still come
    resolver.odometry_arrived(1.0)  # odometry alive: both wait on, whatever the wall clock says
    assert resolver.retry(now=2.6) == ([], []) and resolver.waiting() == 2
    edges, refusals = resolver.retry(now=3.0)  # odometry silent for 2 s
    assert len(edges) == 1 and (edges[0].source, edges[0].target) == (0, 0)  # covered: the newest keyframe
    assert [r.reason for r in refusals] == ["stamp_too_new"] and "waited 3.0 s" in refusals[0].message
    assert resolver.waiting() == 0


def test_a_stamp_after_the_newest_keyframe_waits_by_the_odometry_clock_not_the_wall_clock():
    """Odometry callbacks lagging the loop closures by many seconds must not make a loop closure take
    the newest keyframe where a nearer one is about to come (9 of 85 did in odom_accuracy)."""
    kf = Keyframer(2, KeyframeSettings(distance=1.0))
    for i in range(6):  # keyframe 0 at 10.0 s; odometry to 10.5 s
        kf.offer(_sample(2, 10.0 + 0.1 * i, 0.1 * i))
    resolver = StampResolver(kf, wait=10.0)
    z = gtsam.Pose2(1.0, 0.0, 0.0)
    assert resolver.offer(_loop(10.0, 10.7, gtsam.Pose2(0.7, 0.0, 0.0)), now=0.0) == ([], [])
    for i in range(6, 10):  # to 10.9 s: 0.2 s after it, 0.7 s after keyframe 0: a nearer one may come
        kf.offer(_sample(2, 10.0 + 0.1 * i, 0.1 * i))
        resolver.odometry_arrived(50.0)
        assert resolver.retry(now=50.0) == ([], [])  # 5x wait on the wall clock: still waits
    kf.offer(_sample(2, 11.0, 1.0))  # keyframe 1 at 11.0 s, 0.3 s from the stamp: the nearest
    edges, refusals = resolver.retry(now=50.0)
    assert not refusals and [(e.source, e.target) for e in edges] == [(0, 1)]
    assert edges[0].measurement.x() == pytest.approx(1.0)  # T_0_1 = T_0_a z T_1_b^-1 = 0.7 + 0.3
    # a robot standing still after keyframe 1 (no keyframe comes): once the odometry has gone on longer
    # after the stamp than keyframe 1 lies before it, keyframe 1 is the nearest there will be
    resolver.offer(_loop(10.0, 11.2, z), now=60.0)
    for k, stamp in enumerate((11.2, 11.3, 11.39, 11.4)):
        kf.offer(_sample(2, stamp, 1.0))
        edges, _ = resolver.retry(now=60.0)
        assert len(edges) == (1 if stamp >= 11.4 else 0), stamp
    assert (edges[0].source, edges[0].target) == (0, 1) and edges[0].measurement.x() == pytest.approx(1.0)


def test_a_stamp_far_ahead_of_live_odometry_is_refused_after_the_hard_bound():
    kf = Keyframer(2)
    kf.offer(_sample(2, 10.0, 0.0))
    resolver = StampResolver(kf, wait=1.0)
    resolver.offer(_loop(10.0, 1e5, gtsam.Pose2()), now=0.0)
    for now in (1.0, 5.0, 9.9):
        resolver.odometry_arrived(now)
        assert resolver.retry(now) == ([], [])
    resolver.odometry_arrived(10.0)
    assert [r.reason for r in resolver.retry(10.0)[1]] == ["stamp_too_new"]


def test_a_waiting_stamp_resolves_when_the_odometry_reaches_it():
    kf = Keyframer(2, KeyframeSettings(distance=1.0))
    kf.offer(_sample(2, 10.0, 0.0))
    resolver = StampResolver(kf, wait=5.0)
    assert resolver.offer(_loop(10.0, 11.0, gtsam.Pose2(1.0, 0, 0)), now=0.0) == ([], [])
    for i in range(1, 11):
        kf.offer(_sample(2, 10.0 + 0.1 * i, 0.1 * i))
    edges, refusals = resolver.retry(now=1.0)
    assert not refusals and [(e.source, e.target) for e in edges] == [(0, 1)]


@pytest.mark.parametrize("world", ["synthetic_grid", "synthetic_ring"])
def test_the_simulated_robot_keyframed_on_its_step_gives_the_world_edges(world):
    """Keyframes every step (period): each odometry edge is the world's, measurement and information."""
    data = synthetic.grid_world(num_poses=120) if world == "synthetic_grid" else synthetic.generate(world)
    sim = robot_sim.RobotSim(data, step=1.0, rate=20.0)
    kf = Keyframer(2, KeyframeSettings(distance=1e6, angle=1e6, period=1.0))
    edges = [e for s in sim.samples() for e in [kf.offer(OdomSample(s.stamp, "odom", s.pose, s.covariance))[1]] if e]
    world_odometry = [e for e in data.edges if e.kind is EdgeKind.ODOMETRY]
    assert len(edges) == len(world_odometry) and kf.from_sigmas == 0
    for mine, theirs in zip(edges, world_odometry):
        assert (mine.source, mine.target) == (theirs.source, theirs.target)
        assert np.allclose(mine.measurement.matrix(), theirs.measurement.matrix(), atol=1e-9)
        assert np.allclose(mine.information, theirs.information, rtol=1e-6)


def test_beyond_max_waiting_the_oldest_waiting_is_refused():
    kf = Keyframer(2)
    kf.offer(_sample(2, 10.0, 0.0))
    resolver = StampResolver(kf, wait=5.0, max_waiting=2)
    for k in range(3):
        edges, refusals = resolver.offer(_loop(10.0, 20.0 + k, gtsam.Pose2()), now=0.0)
    assert [r.reason for r in refusals] == ["stamp_wait_overflow"]
    assert "10.0 -> 20.0:" in refusals[0].message and resolver.waiting() == 2  # the oldest went
