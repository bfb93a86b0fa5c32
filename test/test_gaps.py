"""The odometry chain of a stream, whole: an odometry gap offline (core.gaps via run_stream), as the
live node bridges it (the robot carried 15 m unseen: keyframes 151-169 of the grid world never
sent; the loop closures across the gap place what follows; evaluate's summary line names the gap),
and a step stated twice or backwards (datasets.stream.chain_edges)."""
from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from robust_backend.core.edges import EdgeKind
from robust_backend.core.graph import BackendSettings
from robust_backend.datasets import synthetic
from robust_backend.datasets.outliers import inject
from robust_backend.datasets.stream import robot_stream
from robust_backend.evaluation.run import refusals, run_stream

HEAD, NEXT = 150, 170  # keyframes 151 .. 169 unseen: 15.2 m and -90 degrees between 150 and 170


def _carried_grid(first_across: int = 0):
    """The grid world without keyframes 151-169; no loop closure across the gap before keyframe
    ``first_across`` (the map after it floats until then)."""
    world = synthetic.generate("synthetic_grid")
    unseen = set(range(HEAD + 1, NEXT))

    def kept(e) -> bool:
        across = e.kind is EdgeKind.LOOP_CLOSURE and min(e.source, e.target) <= HEAD < max(e.source, e.target)
        return e.source not in unseen and e.target not in unseen and not (across and max(e.source, e.target) < first_across)
    truth = {k: p for k, p in world.ground_truth.items() if k not in unseen}
    return world, dataclasses.replace(world, edges=[e for e in world.edges if kept(e)], ground_truth=truth)


@pytest.fixture(scope="module")
def whole_world_rmse():
    world, _ = _carried_grid()
    return run_stream(robot_stream(world), "gauss", BackendSettings(dim=2), {}, ground_truth=world.ground_truth).result.rmse_m


@pytest.mark.parametrize("mode", ["consensus", "gauss"])
def test_a_robot_carried_unseen_is_placed_by_the_loop_closures_across_the_gap(mode, whole_world_rmse):
    _, carried = _carried_grid()
    world = inject(carried, 100, "random", seed=1) if mode == "consensus" else carried
    stream = robot_stream(world)
    out = run_stream(stream, mode, BackendSettings(dim=2), {}, ground_truth=carried.ground_truth)
    assert out.gaps == [(HEAD, NEXT)] and out.result.poses == len(carried.ground_truth)
    assert out.result.false_accepted == 0
    assert out.result.rmse_m < 1.05 * whole_world_rmse, (out.result.rmse_m, whole_world_rmse)
    line = refusals(out, stream)
    assert line.startswith(f"1 odometry gap(s) bridged by a step the map does not know ({HEAD}->{NEXT})"), line
    assert not [lc for lc in out.backend.loop_closures.values() if (lc.edge.source, lc.edge.target) == (HEAD, NEXT)]


@pytest.mark.parametrize("mode, decided", [("gauss", "ACCEPTED"), ("consensus", "REJECTED")])
def test_the_lost_message_guess_is_a_loop_closure_the_mode_decides(mode, decided, whole_world_rmse):
    """gap_sigma > 0: the guess that the robot moved one step goes in as a loop closure (identity,
    that sigma), decided by the mode and not scored as one of the stream's: gauss takes everything,
    consensus rejects it where the loop closures across the gap say the robot was carried (taken
    by its agree test, it rejected them instead: 23.0 m)."""
    _, carried = _carried_grid()
    stream = robot_stream(carried)
    out = run_stream(stream, mode, BackendSettings(dim=2), {}, ground_truth=carried.ground_truth, gap_sigma=1.0)
    guess = [i for i, lc in out.backend.loop_closures.items() if (lc.edge.source, lc.edge.target) == (HEAD, NEXT)]
    assert len(guess) == 1 and out.backend.decisions[guess[0]].state.name == decided
    assert out.backend.loop_closures[guess[0]].edge.information[0, 0] == pytest.approx(1.0)
    lcs = sum(e.kind is EdgeKind.LOOP_CLOSURE for e in stream.edges)
    assert out.result.loop_closures == lcs  # scored over the stream's own
    if mode == "consensus":
        assert out.result.rmse_m < 1.05 * whole_world_rmse, out.result.rmse_m


def _backward(edge):
    """``edge`` stated the other way round (as cubicle states 400 of its steps): the inverse
    measurement, the information moved to the other end."""
    inverse_ad = np.linalg.inv(edge.measurement.AdjointMap())  # e_backward = -Ad(z) e_forward
    return dataclasses.replace(edge, source=edge.target, target=edge.source, measurement=edge.measurement.inverse(),
                               information=inverse_ad.T @ edge.information @ inverse_ad, kind=EdgeKind.LOOP_CLOSURE)


def test_a_backward_step_is_the_same_factor_as_the_forward_one():
    """The information of a step stated backwards is the forward one's moved to the other end: the
    two between factors have the same error wherever the poses are near the measurement."""
    forward = [e for e in synthetic.generate("synthetic_ring").edges if e.kind is EdgeKind.ODOMETRY][10]
    backward = _backward(forward)
    rng = np.random.default_rng(3)
    a = gtsam.Pose2(1.0, 2.0, 0.3)
    for _ in range(5):
        b = a.compose(forward.measurement).compose(gtsam.Pose2(*rng.normal(0, 0.02, 3)))
        values = gtsam.Values()
        values.insert(0, a)
        values.insert(1, b)
        f = gtsam.BetweenFactorPose2(0, 1, forward.measurement, gtsam.noiseModel.Gaussian.Information(forward.information))
        r = gtsam.BetweenFactorPose2(1, 0, backward.measurement, gtsam.noiseModel.Gaussian.Information(backward.information))
        assert r.error(values) == pytest.approx(f.error(values), rel=0.02)


def test_a_repeated_or_backward_step_keeps_the_chain_whole():
    """A second edge on a step is a loop closure, a step stated only backwards is its odometry
    (inverted; cubicle has both: read as its file has them, the chain stopped at keyframe 15)."""
    world = synthetic.generate("synthetic_ring")
    steps = {e.source: i for i, e in enumerate(world.edges) if e.kind is EdgeKind.ODOMETRY}
    edges = list(world.edges)
    edges[steps[10]] = _backward(edges[steps[10]])
    repeat = dataclasses.replace(edges[steps[20]], measurement=edges[steps[20]].measurement.compose(gtsam.Pose2(0.1, 0, 0)))
    edges.insert(steps[20] + 1, repeat)
    odd = dataclasses.replace(world, edges=edges)
    stream = robot_stream(odd)
    odometry = [e for e in stream.edges if e.kind is EdgeKind.ODOMETRY]
    assert [(e.source, e.target) for e in odometry] == [(k, k + 1) for k in range(len(odometry))]
    step = odometry[10]
    assert step.measurement.equals(world.edges[steps[10]].measurement, 1e-9)
    assert np.allclose(step.information, world.edges[steps[10]].information, rtol=1e-9)
    assert sum((e.source, e.target) == (20, 21) and e.kind is EdgeKind.LOOP_CLOSURE for e in stream.edges) == 1
    out = run_stream(stream, "gauss", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
    assert not out.backend.rejected and out.gaps == [] and out.result.poses == len(world.ground_truth)


def test_loop_closures_scattered_across_a_gap_are_one_group():
    """No loop closure across the gap until keyframe 800 (the map after it floats for 630
    keyframes), then 37 scattered ones, each alone among its neighbours, + 100 random outliers:
    consensus groups everything across the unknown step (they all measure it) and takes the
    consistent set; as gauss's map of the outlier-free world (each alone: all 37 rejected, 23 m)."""
    _, floating = _carried_grid(first_across=800)
    clean = run_stream(robot_stream(floating), "gauss", BackendSettings(dim=2), {}, ground_truth=floating.ground_truth)
    out = run_stream(robot_stream(inject(floating, 100, "random", seed=1)), "consensus", BackendSettings(dim=2), {},
                     ground_truth=floating.ground_truth)
    assert out.gaps == [(HEAD, NEXT)] and out.result.false_accepted == 0
    assert out.result.rmse_m < 1.05 * clean.result.rmse_m, (out.result.rmse_m, clean.result.rmse_m)


@pytest.mark.parametrize("gap_sigma", [0.0, 1.0])
def test_a_lost_message_where_the_map_is_loose_takes_no_outlier(gap_sigma):
    """The synthetic ring (one loop, closed at its end) with one odometry message lost + 100 random
    outliers: across the gap the map cannot tell (its paths are metres loose), so consensus takes
    none of them there (along loose paths one passed, 29.6 m against 27.7); the one-step guess,
    where it is on, cannot be told either and is rejected."""
    world = synthetic.generate("synthetic_ring")
    lost = dataclasses.replace(world, edges=[e for e in world.edges if not (e.kind is EdgeKind.ODOMETRY and e.source == 60)])
    clean = run_stream(robot_stream(lost), "consensus", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
    stream = robot_stream(inject(lost, 100, "random", seed=1))
    out = run_stream(stream, "consensus", BackendSettings(dim=2), {}, ground_truth=world.ground_truth, gap_sigma=gap_sigma)
    assert out.gaps == [(60, 61)] and out.result.false_accepted == 0
    assert out.result.rmse_m < 1.05 * clean.result.rmse_m, (out.result.rmse_m, clean.result.rmse_m)
    guess = [i for i, lc in out.backend.loop_closures.items() if (lc.edge.source, lc.edge.target) == (60, 61)]
    assert [out.backend.decisions[i].state.name for i in guess] == (["REJECTED"] if gap_sigma else [])


def test_a_step_weak_in_one_direction_is_not_a_gap():
    """Only a step unknown in every direction opens a gap group: cubicle's odometry has 392 steps
    with one eigenvalue near 1e-9 that are ordinary odometry (an eigenvalue rule took them all)."""
    world = synthetic.generate("synthetic_ring")
    steps = {e.source: i for i, e in enumerate(world.edges) if e.kind is EdgeKind.ODOMETRY}
    edges = list(world.edges)
    information = np.array(edges[steps[60]].information, dtype=float)
    information[2, 2] = 1e-9  # heading unknown on this step, position known
    edges[steps[60]] = dataclasses.replace(edges[steps[60]], information=information)
    out = run_stream(robot_stream(dataclasses.replace(world, edges=edges)), "consensus", BackendSettings(dim=2), {},
                     ground_truth=world.ground_truth)
    assert out.gaps == [] and out.backend.mode._gap_groups == {}
    _, carried = _carried_grid()
    out = run_stream(robot_stream(carried), "consensus", BackendSettings(dim=2), {}, ground_truth=carried.ground_truth)
    assert list(out.backend.mode._gap_groups) == [out.backend.keyframe_ordinal[NEXT]]
