"""The `consensus` mode: its pieces against GTSAM (the cycle test, the relative marginal), and its
promise on the embedded worlds (no ../shared needed): a false loop closure never enters iSAM2,
and the estimate is that of the outlier-free stream."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from test_robust_modes import FALSE, REVISIT, run as run_square
from robust_backend.core.graph import Backend, BackendSettings
from robust_backend.datasets import synthetic
from robust_backend.datasets.outliers import inject
from robust_backend.datasets.stream import robot_stream
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.robust import State, make_mode
from robust_backend.robust.consensus import LONE_ODDS, PLAUSIBLE
from robust_backend.robust.pairwise import Link, consistent_set, cycle_chi2, oriented
from robust_backend.robust.rrr_chain import OdometryChain


def _run_world(name: str, outliers: int = 0, policy: str = "random", seed: int = 1, mode: str = "consensus"):
    """The world (with outliers) through a Backend; every loop closure index a selection ever added."""
    world = synthetic.generate(name)
    if outliers:
        world = inject(world, outliers, policy, seed=seed)
    stream = robot_stream(world)
    backend = Backend(make_mode(mode, 2, {}), BackendSettings(dim=2))
    added = set()
    for hook in ("select", "finish"):
        original = getattr(backend.mode, hook)

        def recorded(*args, _original=original):
            selection = _original(*args)
            added.update(selection.add)
            return selection
        setattr(backend.mode, hook, recorded)
    backend.run(stream.edges)
    return backend, stream, position_rmse(backend.poses(), world.ground_truth), added


def _false_indices(backend, stream):
    """Backend loop-closure indices of the stream's false loop closures (both count in arrival order)."""
    order = sorted(backend.loop_closures)
    return {order[k] for k in stream.false_loop_closure_ordinals}


@pytest.fixture(scope="module")
def clean_rmse():
    return {name: _run_world(name, mode="gauss")[2] for name in ("synthetic_ring", "synthetic_grid")}


@pytest.mark.parametrize("policy", ["random", "local", "group", "localgroup"])
@pytest.mark.parametrize("name", ["synthetic_ring", "synthetic_grid"])
def test_no_false_loop_closure_enters_the_graph(name, policy, clean_rmse):
    backend, stream, rmse, added = _run_world(name, 100, policy)
    false = _false_indices(backend, stream)
    assert len(false) == 100
    entered = added & false
    if policy == "random":  # isolated and metres off: the map refutes each
        assert not entered, f"false loop closures put into iSAM2: {sorted(entered)[:10]}"
    if policy in ("random", "group"):
        # a group of ten parallel false ones can pass where the map is loose (provisional), and must
        # then be revoked by the revisit it contradicts: none is left in the graph
        assert not (false & set(i for i in backend.loop_closures if backend.in_graph(i)))
    # a local false one between keyframes that are in fact a few metres apart can be within the
    # noise the graph shows of the true relative pose: taken (synthetic_grid: 1 of 100 local,
    # 4 of 100 local-group; docs/consensus.md), it costs some accuracy, never the map
    bound = 1.25 if (name, policy) in {("synthetic_grid", "local"), ("synthetic_grid", "localgroup")} else 1.05
    assert rmse <= bound * clean_rmse[name], (rmse, clean_rmse[name])
    assert len(backend.poses()) == len(synthetic.generate(name).ground_truth)
    if policy in ("random", "group"):
        for index in false:
            assert backend.decisions[index].state is State.REJECTED


@pytest.mark.parametrize("dim", [2, 3])
def test_square_world_keeps_the_true_and_rejects_the_false(dim):
    backend, false, rmse = run_square("consensus", dim=dim)
    assert len(backend.decisions) == REVISIT + len(FALSE)
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false), (index, decision)
    assert rmse < 0.3


def test_relative_covariance_is_the_graphs_marginal():
    """The innovation test's covariance of a relative pose (iSAM2's joint marginal moved into the
    target's frame) equals the one gtsam.Marginals gives on the same graph, propagated exactly."""
    backend, _, _, _ = _run_world("synthetic_grid")
    mode = backend.mode
    graph = gtsam.NonlinearFactorGraph()
    factors = backend.isam.getFactorsUnsafe()
    for slot in range(factors.size()):
        if factors.exists(slot):
            graph.add(factors.at(slot))
    estimate = backend.isam.calculateEstimate()
    marginals = gtsam.Marginals(graph, estimate)
    view = backend._view()
    for a, b in [(10, 400), (200, 1300), (5, 6)]:
        link = Link(a, b, gtsam.Pose2(), np.eye(3))
        ours = mode._relative_covariance(link, view)
        ka, kb = mode.chain.keys[a], mode.chain.keys[b]
        keys = gtsam.KeyVector()
        keys.append(ka)
        keys.append(kb)
        joint = marginals.jointMarginalCovariance(keys)
        xa, xb = estimate.atPose2(ka), estimate.atPose2(kb)
        # numeric: the relative pose's tangent as a function of both poses' tangents
        jac = np.zeros((3, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = 1e-6
            pa, pb = xa.retract(d[:3]), xb.retract(d[3:])
            jac[:, i] = gtsam.Pose2.Logmap(xa.between(xb).between(pa.between(pb))) / 1e-6
        full = np.block([[joint.at(ka, ka), joint.at(ka, kb)], [joint.at(kb, ka), joint.at(kb, kb)]])
        expected = jac @ full @ jac.T
        assert np.allclose(ours, expected, rtol=1e-3, atol=1e-9), (a, b, ours, expected)


def _straight_chain(n: int, sigma: float) -> OdometryChain:
    from robust_backend.core.edges import Edge, EdgeKind

    chain = OdometryChain(2, {"rrr.chi2_quantile": 0.999})
    info = np.diag([1 / sigma ** 2] * 3)
    for k in range(n - 1):
        chain.add_odometry(Edge(k, k + 1, gtsam.Pose2(1.0, 0.0, 0.0), info, EdgeKind.ODOMETRY))
    return chain


def test_cycle_test_tells_a_revisit_from_a_false_pair():
    """Two loop closures of one revisit (the second segment driven over the first, 30 m on) close
    a cycle with the odometry; a loop closure claiming the same place 3 m off does not."""
    chain = _straight_chain(60, 0.01)
    cov = np.diag([0.01 ** 2] * 3)
    first = Link(10, 40, gtsam.Pose2(30.0, 0.0, 0.0), cov)
    second = Link(12, 42, gtsam.Pose2(30.0, 0.0, 0.0), cov)
    wrong = Link(14, 44, gtsam.Pose2(27.0, 0.0, 0.0), cov)
    assert cycle_chi2(chain, first, second)[0] < 1.0
    assert cycle_chi2(chain, first, wrong)[0] > 1000.0
    # the same link read backwards (newer -> older) is the same cycle once oriented
    backwards = Link(42, 12, gtsam.Pose2(-30.0, 0.0, 0.0), cov)
    assert oriented(backwards).source == 12
    assert cycle_chi2(chain, first, oriented(backwards))[0] == pytest.approx(cycle_chi2(chain, first, second)[0], abs=1e-6)


def test_consistent_set_finds_the_run_beside_a_parallel_group():
    """Six links that agree with one another, four others that agree among themselves and with two
    of the six: the six are the largest consistent set."""
    run = list(range(6))
    group = [10, 11, 12, 13]
    agree_pairs = {frozenset(p) for p in [(a, b) for a in run for b in run if a < b]}
    agree_pairs |= {frozenset(p) for p in [(a, b) for a in group for b in group if a < b]}
    agree_pairs |= {frozenset((10, 0)), frozenset((10, 1)), frozenset((11, 0)), frozenset((11, 1))}
    found = consistent_set(run + group, lambda i, j: frozenset((i, j)) in agree_pairs)
    assert found == run


@pytest.mark.parametrize("params, message", [
    ({"consensus.windw": 3}, "unknown parameter 'consensus.windw'"),
    ({"consensus.quantile": 1.0}, "consensus.quantile: must be < 1.0"),
    ({"consensus.min_support": 0}, "consensus.min_support: must be >= 1"),
    ({"consensus.agree_scale": "x"}, "expected a number"),
    ({"consensus.noise_scale": 0}, "consensus.noise_scale: must be > 0"),
])
def test_bad_parameters_are_clear_errors(params, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        make_mode("consensus", 2, params)


def _dataset_or_skip(name: str):
    """A benchmark set of ../shared/datasets; the test skips, saying so, where it is not there (a
    user's clone)."""
    from robust_backend.datasets import catalogue

    try:
        return catalogue.load(name)
    except catalogue.DatasetNotFound as exc:
        if isinstance(exc, catalogue.UnknownDataset):
            raise
        pytest.skip(f"needs {exc}")


def _noisy_run(name: str, outliers: int, seed: int, dim: int):
    """consensus on a benchmark set with Vertigo's noisy random outliers, as
    benchmarks/consensus_no_truth.py draws them: the run, the false ordinals and those taken."""
    from robust_backend.evaluation.run import run_stream
    from robust_backend.evaluation.sources import dataset_input, with_outliers

    world = _dataset_or_skip(name)
    trial = dataset_input(with_outliers(world, outliers, "random", 10, False, seed), outliers, "random", seed, 10)
    out = run_stream(trial.stream, "consensus", BackendSettings(dim=dim), {})
    return out, set(trial.stream.false_loop_closure_ordinals), {k for k, a in out.accepted.items() if a}


def test_short_loops_everywhere_do_not_wait_for_ever():
    """Sphere400: every loop closure spans 20 keyframes (a "short loop", which waits for the graph's
    noise); outlier-free, consensus must still take all 380 (a wait without bound took 43)."""
    from robust_backend.evaluation.run import run_stream

    world = _dataset_or_skip("sphere400")
    out = run_stream(robot_stream(world), "consensus", BackendSettings(dim=3), {})
    assert out.result.loop_closures == 380
    assert out.result.accepted == 380


def test_a_run_travelled_back_at_another_keyframe_rate_is_one_run():
    """MIT Killian + 4 random outliers (noisy, seed 2): its last revisit, travelled back, closes
    613 -> 753, 605 -> 762, 595 -> 776, 564 -> 791, each alone in its group; the first pass laid
    keyframes twice as densely there, so the sum of the ends drifts by 16 over the last step. With
    the drift allowed the newer ends' gap beside ``consensus.window`` the four are one run and go in
    (the stream's odds, 16 accepted to 8 rejected, are short of the lone odds): all 20 true, none
    false (before: 16 true, x4e7 of the optimum's objective)."""
    out, false, taken = _noisy_run("mit", 4, 2, 2)
    assert len(false) == 4 and not taken & false
    assert len(taken) == 20, sorted(set(out.accepted) - taken - false)
    assert out.backend.mode.stats.runs == 4


def _overconfident_grid(outliers: int):
    """synthetic_grid with every covariance stated 4000 times too small (a front-end sure of itself:
    the revisits disagree by ~100 times their stated covariance), plus random false ones."""
    from dataclasses import replace

    world = synthetic.generate("synthetic_grid")
    world = replace(world, edges=[replace(e, information=np.asarray(e.information) * 4000.0) for e in world.edges])
    return inject(world, outliers, "random", seed=1) if outliers else world


def _consensus_run(world, params, flush_every: int = 0):
    """consensus over the world's robot stream; with ``flush_every`` a flush after every that many
    edges too (a live node's idle flushes). The backend and the counts: true, true taken, false taken."""
    stream = robot_stream(world)
    backend = Backend(make_mode("consensus", 2, params), BackendSettings(dim=2))
    if flush_every:
        for n, edge in enumerate(stream.edges):
            backend.submit(edge)
            while backend.step() is not None:
                pass
            if n % flush_every == flush_every - 1:
                backend.flush()
        backend.flush()
    else:
        backend.run(stream.edges)
    order = sorted(backend.loop_closures)
    false = {order[k] for k in stream.false_loop_closure_ordinals}
    accepted = {i for i in order if backend.decisions[i].state is State.ACCEPTED}
    return backend, len(order) - len(false), len(accepted - false), len(accepted & false)


def test_covariances_stated_too_small_are_reported_and_noise_scale_takes_them(caplog):
    """At the stated covariances every revisit looks inconsistent and nearly nothing goes in; the
    mode says by how much (once, in the log and Stats.revisit_noise), and with that as
    consensus.noise_scale it takes every true one and still none of the false."""
    world = _overconfident_grid(100)
    with caplog.at_level("WARNING", logger="robust_backend.robust.consensus"):
        backend, true, taken, false = _consensus_run(world, {})
    assert true == 674 and taken < 0.05 * true and false == 0
    noise = backend.mode.stats.revisit_noise
    assert 30.0 < noise < 300.0, noise
    warnings = [r.getMessage() for r in caplog.records if "consensus.noise_scale" in r.getMessage()]
    assert len(warnings) == 1, warnings
    backend, true, taken, false = _consensus_run(world, {"consensus.noise_scale": noise})
    assert taken == true and false == 0
    # softened beyond the 0.85 quantile at that noise, not at the stated one (which all are beyond)
    assert backend.mode.stats.softened <= 0.3 * true, backend.mode.stats.softened
    clean = Backend(make_mode("gauss", 2, {}), BackendSettings(dim=2))
    clean.run(robot_stream(_overconfident_grid(0)).edges)
    truth = world.ground_truth
    assert position_rmse(backend.poses(), truth) <= 1.01 * position_rmse(clean.poses(), truth)


def _lone_world():
    """synthetic_grid thinned to one loop closure per 40 keyframes: each alone in a long loop, where
    no group carries it and the map is too loose to vouch for it alone (MIT Killian's kind)."""
    from dataclasses import replace

    world = synthetic.grid_world(seed=0)
    kept, last = [], -10**9
    for e in sorted(world.loop_closures, key=lambda e: max(e.source, e.target)):
        if max(e.source, e.target) - last >= 40:
            kept.append(e)
            last = max(e.source, e.target)
    return replace(world, edges=world.odometry + kept)


@pytest.mark.parametrize("outliers", [0, 30])
def test_lone_loop_closures_in_long_loops(outliers):
    """Outlier-free, the lone pool's clique takes nearly all of the 36 (before it: 4, 8.5 m);
    with 30 random outliers (as many as the true ones) none of them stays in the graph."""
    from robust_backend.evaluation.run import run_stream

    world = _lone_world()
    assert len(world.loop_closures) == 36
    if outliers:
        world = inject(world, outliers, "random", seed=1)
    stream = robot_stream(world)
    out = run_stream(stream, "consensus", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
    false = set(stream.false_loop_closure_ordinals)
    taken = {k for k, a in out.accepted.items() if a}
    assert not taken & false, sorted(taken & false)
    if not outliers:
        clean = run_stream(stream, "gauss", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
        assert len(taken) >= 32, len(taken)
        assert out.result.rmse_m <= 1.05 * clean.result.rmse_m, (out.result.rmse_m, clean.result.rmse_m)


def test_a_short_loop_beside_a_revisit_is_not_of_its_group():
    """A group is one revisit's run: its members keep their span (newer - older). A local loop
    closure whose ends are near the run's (Sphere2500 + 1000 local seed 1: 359 -> 365 beside the
    run 349 -> 399) starts a group of its own instead of joining the run's consistent set."""
    from robust_backend.robust.consensus import Group

    run = Group(0, [], [349, 349], [399, 399])
    run.take(349, 399, 0)
    run.take(350, 400, 1)
    assert run.near(352, 401, 10)  # the run goes on
    assert not run.near(359, 365, 10)  # both ends within the window, span 6 against 50
    assert run.spans == [50, 50]


def _mode_on_a_chain(keyframes: int = 80):
    """consensus on a straight chain of ``keyframes`` keyframes (1 m steps, 0.5 m / 0.01 rad each)."""
    from robust_backend.core.edges import Edge, EdgeKind

    mode = make_mode("consensus", 2, {})
    info = np.diag([1 / 0.5 ** 2, 1 / 0.5 ** 2, 1 / 0.01 ** 2])
    for k in range(keyframes - 1):
        mode.chain.add_odometry(Edge(k, k + 1, gtsam.Pose2(1.0, 0.0, 0.0), info, EdgeKind.ODOMETRY))
    return mode


def _member(mode, index: int, a: int, b: int, offset: float, group) -> None:
    """A pending loop closure a -> b of ``group``, ``offset`` m off the chain sideways."""
    mode._links[index] = Link(a, b, gtsam.Pose2(b - a, offset, 0.0), np.diag([0.01 ** 2] * 3))
    mode._state[index] = State.PENDING
    mode._pending[index] = None
    group.take(a, b, index)
    mode._group_of[index] = group


def _rejected_alone(mode, index: int, a: int, b: int, offset: float = 0.0) -> None:
    """A rejected loop closure a -> b alone in a group of its own, ``offset`` m off the chain sideways."""
    from robust_backend.robust.consensus import Group

    group = Group(len(mode._groups), [], [a, a], [b, b])
    mode._groups.append(group)
    _member(mode, index, a, b, offset, group)
    mode._reject(index)


def _conflict_over(accepted_offset: float, newcomer_offset: float):
    """One accepted loop closure 10 -> 60 and three newcomers 11 -> 61 .. 13 -> 63 of one group:
    what a conflict of the newcomers does, and whether the accepted one stays."""
    from robust_backend.robust.consensus import Group

    mode = _mode_on_a_chain()
    accepted, newcomers = Group(0, [], [10, 10], [60, 60]), Group(1, [], [11, 11], [61, 61])
    mode._groups += [accepted, newcomers]
    _member(mode, 0, 10, 60, accepted_offset, accepted)
    mode._accept(0)
    for i in (1, 2, 3):
        _member(mode, i, 10 + i, 60 + i, newcomer_offset, newcomers)
    return mode._conflict([1, 2, 3]), mode._state[0]


def test_a_conflict_does_not_revoke_what_the_rest_of_the_map_vouches_for():
    """Three false loop closures 3 m off (between neighbouring places) fail against the map with
    the accepted one and pass against the odometry alone; the odometry vouches for the accepted
    one too, so it stays (Sphere2500 + 1000 group seed 3: a true one revoked, 3.295 m). An
    accepted one 20 m off, which the odometry refutes, is revoked by three true ones."""
    taken, state = _conflict_over(accepted_offset=0.0, newcomer_offset=3.0)
    assert taken == [] and state is State.ACCEPTED
    taken, state = _conflict_over(accepted_offset=20.0, newcomer_offset=0.0)
    assert taken == [1, 2, 3] and state is State.REJECTED


def test_a_groups_set_is_searched_again_when_its_members_stop_waiting(monkeypatch):
    """A group's consistent set is found among its pending members that do not wait for the noise;
    when more stop waiting (the variance factor became known) it is searched again, though no
    member came. Before, the set found while most waited was kept: Sphere400 + 1000 random (every
    loop short) lost 55 true loop closures that way (x94 of its optimum; 0 lost after)."""
    from robust_backend.robust.consensus import Group

    mode = _mode_on_a_chain()
    group = Group(0, [], [10, 10], [40, 40])
    mode._groups.append(group)
    mode._open.append(group)
    for i in range(5):
        _member(mode, i, 10 + i, 40 + i, 0.0, group)
    _member(mode, 5, 15, 45, 20.0, group)  # 20 m off: consistent with none
    tested = []
    monkeypatch.setattr(mode, "_map_test", lambda members, view: tested.append(list(members)) or [])
    monkeypatch.setattr(mode, "_waits", lambda final: lambda index: index in (2, 3, 4))
    mode._sets(None, final=False)
    assert tested == []  # 0, 1 and the false one: a set of two, below min_support
    monkeypatch.setattr(mode, "_waits", lambda final: lambda index: False)
    mode._sets(None, final=False)
    assert tested == [[0, 1, 2, 3, 4]]


@pytest.mark.parametrize("all_pass, crowded", [(True, False), (False, False), (True, True)])
def test_a_revisit_short_only_of_support_is_tested_again_at_run_support(monkeypatch, all_pass, crowded):
    """A group's set whose every member passed against a loose map, short only of
    ``consensus.run_support`` (4), is tested again as soon as it has that many: Bicocca's revisits
    of 4 - 5 waited for twice their first set of 3 and never got there (2.8 m on Bicocca 0.250 -
    0.325, 1.05 after). A set the test failed is tested again when twice as large, as before; and
    where the stream has shown mostly outliers (here 10 rejected, none accepted) a loose set needs
    ``consensus.loose_support`` (6) as before (Ring + 1000 group seed 2 took a false group at 4)."""
    from robust_backend.robust.consensus import Group

    mode = _mode_on_a_chain()
    if crowded:
        mode._rejected.update((1000 + k, None) for k in range(10))
    group = Group(0, [], [10, 10], [40, 40])
    mode._groups.append(group)
    mode._open.append(group)
    for i in range(3):
        _member(mode, i, 10 + i, 40 + i, 0.0, group)
    tested = []

    def innovation(members, view, scale=None, need=0):  # the map loose; every member passes, or one
        tested.append(list(members))
        return (list(members) if all_pass else list(members[:1])), True

    monkeypatch.setattr(mode, "_innovation", innovation)
    monkeypatch.setattr(mode, "_waits", lambda final: lambda index: False)
    monkeypatch.setattr(mode, "_conflict", lambda members: [])
    assert mode._sets(None, final=False) == [] and tested == [[0, 1, 2]]
    _member(mode, 3, 13, 43, 0.0, group)
    taken = mode._sets(None, final=False)
    if all_pass and not crowded:
        assert tested[-1] == [0, 1, 2, 3] and taken == [0, 1, 2, 3] and group.provisional
    elif all_pass:
        assert tested == [[0, 1, 2]] and taken == []  # it waits for 6
        for i in (4, 5):
            _member(mode, i, 10 + i, 40 + i, 0.0, group)
        assert mode._sets(None, final=False) == [0, 1, 2, 3, 4, 5]
    else:
        assert tested == [[0, 1, 2]] and taken == []  # waits for 6


def test_a_closed_group_is_revisited_against_the_final_map(monkeypatch):
    """At the end of the stream a closed group's rejected members that hold a consistent set take
    the innovation test again and go in where the final map is tight, not where it is loose; an
    open group, or one already revisited at this accepted set, is not tested (ais2klinik: groups
    of 5 that expired against a loose map, before the loops around them were closed)."""
    from robust_backend.robust.consensus import Group

    mode = _mode_on_a_chain()
    closed, still_open = Group(0, [], [10, 10], [40, 40]), Group(1, [], [50, 50], [75, 75])
    mode._groups += [closed, still_open]
    mode._open.append(still_open)
    for i in range(4):
        _member(mode, i, 10 + i, 40 + i, 0.0, closed)
    _member(mode, 4, 14, 44, 20.0, closed)  # 20 m off: consistent with none
    for i in range(5, 9):
        _member(mode, i, 45 + i, 70 + i, 0.0, still_open)
    for i in range(9):
        mode._reject(i)
    tested = []
    loose = [True]
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (tested.append(list(members))
                                                                               or (list(members), loose[0])))
    monkeypatch.setattr(mode, "_scale_known", lambda: True)
    assert mode._revisit(None) == []  # the final map is loose there: it stays out
    assert tested == [[0, 1, 2, 3]]
    assert mode._revisit(None) == [] and len(tested) == 1  # the same accepted set: not again
    mode._version += 1  # the accepted set changed; the map is tight now
    loose[0] = False
    assert mode._revisit(None) == [0, 1, 2, 3]
    assert [mode._state[i] for i in range(5)] == [State.ACCEPTED] * 4 + [State.REJECTED]
    assert all(mode._state[i] is State.REJECTED for i in range(5, 9))  # the open group's own tests decide it


@pytest.mark.parametrize("members, good_odds, span, taken", [(6, True, 30, True), (5, True, 30, False),
                                                           (6, False, 30, False), (6, True, 15, False)])
def test_a_large_revisit_set_near_the_bound_goes_in_at_the_streams_lone_odds(monkeypatch, members, good_odds, span,
                                                                              taken):
    """A closed group's consistent rejected set that fails the final map's innovation test, but
    passes at NEAR_MISS times the bound, goes in at the end only with twice ``min_support`` members,
    at the stream's lone odds and over a long loop (more than 2 windows; ais2klinik's nine 3071 ->
    6204 .. at 2.5 - 2.7 times the bound, a long loop's odometry drifting more than white noise at
    the graph's factor would; the false groups' sets of the matrix fail at 15 times and more, where
    the odds are bad; Sphere2500 + 100 localgroup seed 1, short loops, took 6 false so)."""
    from robust_backend.robust.consensus import NEAR_MISS, Group

    mode = _mode_on_a_chain()
    group = Group(0, [], [10, 10], [10 + span, 10 + span])
    mode._groups.append(group)
    for i in range(members):
        _member(mode, i, 10 + i, 10 + span + i, 0.0, group)
        mode._reject(i)
    mode._accepted = 100 if good_odds else 10  # lone odds: 6 accepted per rejected
    scales = []

    def innovation(members, view, scale=None, need=0):  # tight; passes only at the near-miss bound
        scales.append(scale)
        return (list(members) if scale is not None and scale >= NEAR_MISS * mode._scale else []), False

    monkeypatch.setattr(mode, "_innovation", innovation)
    monkeypatch.setattr(mode, "_scale_known", lambda: True)
    assert mode._revisit(None) == (list(range(members)) if taken else [])
    assert mode.stats.near_misses == (members if taken else 0)
    assert scales == ([None, NEAR_MISS * mode._scale] if good_odds and members >= 6 and span > mode.reach else [None])


def _closing_world(side: int = 150, run_to: int = 60, closing: int = 1):
    """Square laps of ``side`` unit steps (Manhattan's noise and information): a run of loop closures
    across 35 steps early on (keyframes 40 - 59, or to ``run_to``), then dead reckoning to the end,
    where ``closing`` loop closures close the square onto its start (n -> 0, n - 1 -> 1, ..): alone,
    against a map that stays loose there (Bicocca's 6338 -> 1 of the whole run onto its start)."""
    from square_world import square_laps

    from robust_backend.core.edges import Edge
    from robust_backend.datasets.base import Dataset, classify

    rng = np.random.default_rng(0)
    n = 4 * side
    truth = square_laps(n + 1, side)
    info, sigmas = np.diag(synthetic.GRID_INFORMATION), [synthetic.GRID_SIGMA] * 3
    edges = synthetic._odometry_edges(rng, truth, sigmas, info)
    for newer, older in [(i, i - 35) for i in range(40, run_to)] + [(n - k, k) for k in range(closing)]:
        z = synthetic._noisy(rng, truth[older].between(truth[newer]), sigmas)
        edges.append(Edge(older, newer, z, info.copy(), classify(older, newer)))
    return Dataset("closing", 2, edges, initial=synthetic._chain(n + 1, edges[:n]),
                   ground_truth=dict(enumerate(truth)))


@pytest.mark.parametrize("outliers", [0, 30])
def test_a_lone_loop_closure_closing_a_loose_map_goes_in_where_the_stream_shows_few_outliers(outliers):
    """At the end of the stream a lone loop closure that passes the still loose map goes in when the
    stream has shown LONE_ODDS accepted per rejected loop closure: outlier-free, the square's closing
    one is taken (before: rejected, 37.9 m); with 30 random outliers beside the 20 true ones the
    pool waits for its clique as before, and no false one goes in."""
    from robust_backend.core.edges import EdgeKind
    from robust_backend.evaluation.run import run_stream

    world = _closing_world()
    if outliers:
        world = inject(world, outliers, "random", seed=1)
    stream = robot_stream(world)
    loops = [e for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    closing = next(k for k, e in enumerate(loops) if {e.source, e.target} == {0, 600})
    out = run_stream(stream, "consensus", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
    taken = {k for k, a in out.accepted.items() if a}
    assert not taken & set(stream.false_loop_closure_ordinals)
    if outliers:
        assert closing not in taken
    else:
        clean = run_stream(stream, "gauss", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
        assert closing in taken and len(taken) == len(loops)
        assert out.result.rmse_m <= 1.05 * clean.result.rmse_m, (out.result.rmse_m, clean.result.rmse_m)


@pytest.mark.parametrize("closing, outliers", [(2, 0), (2, 5), (1, 0)])
def test_two_loop_closures_closing_a_loose_loop_in_a_dense_map_go_in_at_the_end(closing, outliers):
    """At the end of the stream two mutually consistent loop closures of one group (one short of
    ``consensus.min_support``) that both pass the still loose map go in where the stream has shown
    LONE_ODDS accepted per rejected loop closure, though the map is dense (a run across 35 steps
    of 60 loop closures: the lone pool does not gather there): the square closed onto its start
    (before: both rejected, 20.2 m; now gauss's outlier-free estimate), with 5 random outliers
    too, none of which goes in. A lone one there stays out (outliers alone are what such a map
    rejects)."""
    from robust_backend.core.edges import EdgeKind
    from robust_backend.evaluation.run import run_stream

    world = _closing_world(run_to=100, closing=closing)
    clean = run_stream(robot_stream(world), "gauss", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
    if outliers:
        world = inject(world, outliers, "random", seed=1)
    stream = robot_stream(world)
    false = set(stream.false_loop_closure_ordinals)
    loops = [e for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    closers = {k for k, e in enumerate(loops) if k not in false and e.target - e.source > 500}
    out = run_stream(stream, "consensus", BackendSettings(dim=2), {}, ground_truth=world.ground_truth)
    taken = {k for k, a in out.accepted.items() if a}
    assert len(closers) == closing and not taken & false
    if closing == 1:
        assert not closers & taken and out.result.rmse_m > 3 * clean.result.rmse_m
        return
    assert closers <= taken and out.backend.mode.stats.pairs == 2
    assert out.result.rmse_m <= 1.01 * clean.result.rmse_m, (out.result.rmse_m, clean.result.rmse_m)


def test_accepted_loop_closures_beyond_their_noise_are_softened_at_the_end():
    """At the end of the stream each accepted loop closure whose chi2 exceeds the 0.85 quantile of
    chi2(dof) is put back with a Huber kernel: the same decisions, those factors (only those)
    robust in iSAM2, and the map nearer the truth than with every accepted one Gaussian (0.122 ->
    0.108 m; with the bound at dof, until session 37, 0.086, but 2.0x on a world of heavy scatter,
    docs/consensus.md)."""
    world = synthetic.honest_grid_world(seed=3, scatter="biased", offset_sd=5.0)  # 20 % of the loop closures off by 5 sd
    stream = robot_stream(world)
    runs = {}
    for soften in (False, True):
        backend = Backend(make_mode("consensus", 2, {"consensus.soften": soften}), BackendSettings(dim=2))
        backend.run(stream.edges)
        runs[soften] = backend
    off, on = runs[False], runs[True]
    assert {i: d.state for i, d in on.decisions.items()} == {i: d.state for i, d in off.decisions.items()}
    soft = on.mode._soft
    assert off.mode.stats.softened == 0 and on.mode.stats.softened == len(soft) > 20
    factors = on.isam.getFactorsUnsafe()
    assert all(len(slots) == 1 for slots in on._lc_factor_indices.values())  # replaced, not added beside
    robust = {index for index, slots in on._lc_factor_indices.items()
              if isinstance(factors.at(slots[0]).noiseModel(), gtsam.noiseModel.Robust)}
    assert robust == soft
    in_graph = sum(1 for k in range(factors.size()) if factors.exists(k))
    assert in_graph == len(on.odometry) + 1 + len(on._lc_factor_indices)  # the prior, odometry, one per loop closure
    truth = world.ground_truth
    assert position_rmse(on.poses(), truth) < 0.97 * position_rmse(off.poses(), truth)


def test_softening_costs_an_honest_front_end_little():
    """A world whose stated covariances are its noise, with 20 % of its loop closures 5x noisier
    (heavy scatter, seed 4): softening where chi2 exceeds the 0.85 quantile costs its RMSE under
    10 % (0.0705 -> 0.0719 m); at the bound of dof, until session 37, it cost 2.05x (0.1444 m): a
    kernel on loop closures a true one shows is what costs a front-end whose covariances are right."""
    world = synthetic.honest_grid_world(seed=4, scatter="heavy")
    edges = robot_stream(world).edges
    rmse = {}
    for soften in (False, True):
        backend = Backend(make_mode("consensus", 2, {"consensus.soften": soften}), BackendSettings(dim=2))
        backend.run(edges)
        rmse[soften] = position_rmse(backend.poses(), world.ground_truth)
    assert rmse[True] < 1.10 * rmse[False], rmse


def test_the_variance_factor_reads_the_graph_chi2_gtsam_would_compute():
    """In 2D the mode sums the graph's chi2 from its own residual rows (vectorised, not GTSAM's
    error over every factor at every step): the same number GTSAM gives for the graph iSAM2 holds,
    with the softened loop closures' Huber loss, and a wrong row (one odometry step's information
    doubled) shows."""
    world = synthetic.honest_grid_world(seed=3, scatter="biased", offset_sd=5.0)
    backend = Backend(make_mode("consensus", 2), BackendSettings(dim=2))
    backend.run(robot_stream(world).edges)
    mode, view = backend.mode, backend._view()
    assert mode.stats.softened > 20
    gtsam_chi2 = 2.0 * view.factors().error(view.estimate)
    assert mode._graph_chi2(view) == pytest.approx(gtsam_chi2, rel=1e-9)
    row = mode._odometry_residuals.row_of[len(view.odometry) // 2]
    mode._odometry_residuals._info.view()[row] *= 2.0
    mode._odometry_residuals._cache_estimate = None
    assert mode._graph_chi2(view) > gtsam_chi2 * (1 + 1e-6)


def _glitched_grid(offset: float = 0.8, seed: int = 2):
    """synthetic_grid with one keyframe's odometry off: the steps into and out of the keyframe that
    five revisits close onto (68: loop closures to 83, 180, 203, 285, 685) both claim it ``offset``
    metres along x of its frame, the rest of the odometry as measured. The loop closures are true;
    the map puts the keyframe elsewhere (Intel's 698)."""
    from dataclasses import replace

    from robust_backend.core.edges import EdgeKind

    world = synthetic.grid_world(seed=seed)
    keyframe = 68
    assert sum(1 for e in world.edges if e.kind is EdgeKind.LOOP_CLOSURE and e.source == keyframe) == 5
    shift = gtsam.Pose2(offset, 0.0, 0.0)

    def glitch(e):
        if e.kind is EdgeKind.ODOMETRY and e.target == keyframe:
            return replace(e, measurement=e.measurement.compose(shift))
        if e.kind is EdgeKind.ODOMETRY and e.source == keyframe:
            return replace(e, measurement=shift.inverse().compose(e.measurement))
        return e
    return replace(world, edges=[glitch(e) for e in world.edges]), keyframe



def _stream_of(world):
    """The world as the robot sends it: the stream, its loop closures in order, the false ones' ordinals."""
    from robust_backend.core.edges import EdgeKind

    stream = robot_stream(world)
    return stream, [e for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE], set(stream.false_loop_closure_ordinals)


def _consensus_beside(clean, stream):
    """consensus over ``stream``: its run, the stream ordinals of the loop closures it accepted, and
    how far (m) its estimate lies from ``clean``'s (gauss on the outlier-free stream) at most."""
    from robust_backend.evaluation.run import run_stream

    out = run_stream(stream, "consensus", BackendSettings(dim=2), {})
    taken = {k for k, a in out.accepted.items() if a}
    moved = max(float(np.hypot(out.poses[k].x() - p.x(), out.poses[k].y() - p.y())) for k, p in clean.poses.items())
    return out, taken, moved

@pytest.mark.parametrize("outliers", [0, 100])
def test_revisits_agreeing_on_a_keyframe_the_map_puts_elsewhere_go_in_at_the_end(outliers):
    """At the end of the stream rejected loop closures from different revisits that put one keyframe
    at the same place go in together: a keyframe whose own odometry is off 0.8 m gets its five loop
    closures (before: four rejected, the map 0.36 m from the outlier-free optimum there), and the
    estimate is that of gauss on the outlier-free stream; with 100 random outliers no false one."""
    from robust_backend.evaluation.run import run_stream

    world, keyframe = _glitched_grid()
    clean = run_stream(robot_stream(world), "gauss", BackendSettings(dim=2), {})
    if outliers:
        world = inject(world, outliers, "random", seed=1)
    stream, loops, false = _stream_of(world)
    at_keyframe = {k for k, e in enumerate(loops) if keyframe in (e.source, e.target) and k not in false}
    out, taken, moved = _consensus_beside(clean, stream)
    assert not taken & false
    assert at_keyframe <= taken, sorted(at_keyframe - taken)
    assert out.backend.mode.stats.shared >= 3
    assert moved < 0.01, moved


def test_an_end_round_re_test_that_fails_at_a_looser_earlier_marginal_asks_no_marginal(monkeypatch):
    """The end's rounds re-test rejected loop closures after each accepted set; one that fails even
    with twice the marginal its keyframes had when last asked is decided without a new one (accepted
    loop closures only shrink it). Decisions and estimate are those of asking every time (the
    slack so large that nothing is spared), with fewer marginals (cubicle + 1000 random: the end's
    rounds did not finish, 1 - 3 s a marginal)."""
    from robust_backend.evaluation.run import run_stream
    from robust_backend.robust import consensus

    world, _ = _glitched_grid()
    stream, _, false = _stream_of(inject(world, 100, "random", seed=1))
    clean = run_stream(robot_stream(world), "gauss", BackendSettings(dim=2), {})
    spared, taken, moved = _consensus_beside(clean, stream)
    monkeypatch.setattr(consensus, "RETEST_SLACK", 1e12)
    asked, taken_asking, moved_asking = _consensus_beside(clean, stream)
    assert spared.backend.mode.stats.spared > 0 and asked.backend.mode.stats.spared == 0
    assert spared.backend.mode.stats.marginals < asked.backend.mode.stats.marginals
    assert taken == taken_asking and not taken & false
    assert abs(moved - moved_asking) < 1e-9, (moved, moved_asking)


def test_softening_forgets_the_marginals_a_re_test_would_be_spared_by():
    """A re-test is spared (decided without a marginal) when it fails at twice the marginal last
    asked, which holds only while accepted loop closures can only shrink it. Softening puts a Huber
    kernel on a loop closure (a weight of 0.02 is 50 times its covariance) and loosens the map by
    any amount: the next re-test asks a fresh marginal (cubicle's 3700 -> 3702 passed only the
    softened map; spared by the marginal before it, the map was x2.967 of the optimum's objective)."""
    from robust_backend.evaluation.run import run_stream

    world = synthetic.honest_grid_world(seed=1, scatter="heavy")  # 20 % of the loop closures 5x noisier
    out = run_stream(robot_stream(world), "consensus", BackendSettings(dim=2), {})
    mode, view = out.backend.mode, out.backend._view()
    assert mode.stats.spared > 0 and mode._soft
    failing = [i for i in mode._rejected if not mode._innovation([i], view)[0]]
    assert failing
    spared, marginals = mode.stats.spared, mode.stats.marginals
    mode._innovation([failing[0]], view, need=1)
    assert (mode.stats.spared, mode.stats.marginals) == (spared + 1, marginals)  # cached: no marginal
    beyond = next(iter(mode._soft))
    mode._soft.discard(beyond)  # as before its kernel: _soften puts it beyond its dof again
    assert beyond in mode._soften(view).add
    mode._innovation([failing[0]], view, need=1)
    assert (mode.stats.spared, mode.stats.marginals) == (spared + 1, marginals + 1)  # asked again


def test_revisits_agreeing_on_a_keyframe_go_in_though_outliers_crowd_their_groups():
    """As above, with three false loop closures beside each of the keyframe's five (ends one to three
    keyframes on, metres off): they join the revisits' groups, which then hold more rejected than
    accepted (before: only 1 of the 5 went in, the map 0.36 m off); counting only the members near
    the estimate, all five go in and the estimate is gauss's on the outlier-free stream (Intel +
    200 % seed 5: x1.241 -> x1.008)."""
    from dataclasses import replace

    from robust_backend.core.edges import Edge, EdgeKind
    from robust_backend.datasets.base import classify
    from robust_backend.evaluation.run import run_stream

    world, keyframe = _glitched_grid()
    clean = run_stream(robot_stream(world), "gauss", BackendSettings(dim=2), {})
    revisits = [e for e in world.edges if e.kind is EdgeKind.LOOP_CLOSURE and keyframe in (e.source, e.target)]
    crowd = {(e.source + j, e.target + j) for e in revisits for j in (1, 2, 3)}
    info = revisits[0].information
    world = replace(world, edges=world.edges + [Edge(a, b, gtsam.Pose2(3.0, -2.0, 0.5), info.copy(), classify(a, b))
                                                 for a, b in sorted(crowd)])  # the places lie within 1 m
    stream = robot_stream(world)
    loops = [e for e in stream.edges if e.kind is EdgeKind.LOOP_CLOSURE]
    false = {k for k, e in enumerate(loops) if (e.source, e.target) in crowd}
    assert len(false) == 15
    at_keyframe = {k for k, e in enumerate(loops) if keyframe in (e.source, e.target)}
    _, taken, moved = _consensus_beside(clean, stream)
    assert not taken & false
    assert at_keyframe <= taken, sorted(at_keyframe - taken)
    assert moved < 0.01, moved

def _sparse_run_world(backwards: bool, side: int = 150, every: int = 15):
    """Square laps of ``side`` unit steps (Manhattan's noise and information): a second lap closing
    densely onto the first along side 1, then a third lap, driven the same way (``backwards`` False)
    or back the other way, closing onto the second with a loop closure only every ``every``
    keyframes (steps 200 - 560 of it): each alone in its group, closing a loop of 400 - 1120 steps
    where the map is loose (ais2klinik's 7765 -> 13777, 7755 -> 13787 ..)."""
    from square_world import square_laps

    from robust_backend.core.edges import Edge
    from robust_backend.datasets.base import Dataset, classify

    rng = np.random.default_rng(0)
    lap = 4 * side
    truth = square_laps((2 if backwards else 3) * lap + 1, side)
    if backwards:  # turned round at the end of lap 2: each pose where lap 2's was, facing the other way
        truth += [gtsam.Pose2(p.x(), p.y(), p.theta() + np.pi) for p in truth[2 * lap - 1:lap - 1:-1]]
    info, sigmas = np.diag(synthetic.GRID_INFORMATION), [synthetic.GRID_SIGMA] * 3
    edges = synthetic._odometry_edges(rng, truth, sigmas, info)
    sparse = [(2 * lap - m if backwards else lap + m, 2 * lap + m) for m in range(200, 561, every)]
    for older, newer in [(j, lap + j) for j in range(side)] + sparse:
        z = synthetic._noisy(rng, truth[older].between(truth[newer]), sigmas)
        edges.append(Edge(older, newer, z, info.copy(), classify(older, newer)))
    n = len(truth) - 1
    return Dataset("sparse_run", 2, edges, initial=synthetic._chain(n + 1, edges[:n]),
                   ground_truth=dict(enumerate(truth))), len(sparse)


@pytest.mark.parametrize("outliers", [0, 30])
@pytest.mark.parametrize("backwards", [False, True])
def test_a_revisit_whose_loop_closures_come_sparse_goes_in_as_a_run_at_the_end(backwards, outliers):
    """At the end of the stream rejected loop closures each alone in its group that follow one
    another at one span (a stretch travelled again) or one sum (travelled back) go in as one
    revisit's set: a revisit closing a loose loop with a loop closure every 15 keyframes (before:
    each expired alone, none of 25 taken, the map 103 / 166 m from gauss's) is taken whole, and the
    estimate is that of gauss on the outlier-free stream; with 30 random outliers no false one."""
    from robust_backend.evaluation.run import run_stream

    world, count = _sparse_run_world(backwards)
    clean = run_stream(robot_stream(world), "gauss", BackendSettings(dim=2), {})
    if outliers:
        world = inject(world, outliers, "random", seed=1)
    stream, loops, false = _stream_of(world)
    sparse = {k for k, e in enumerate(loops) if k not in false and max(e.source, e.target) > 1200}
    assert len(sparse) == count
    out, taken, moved = _consensus_beside(clean, stream)
    assert not taken & false
    assert sparse <= taken, sorted(sparse - taken)
    assert out.backend.mode.stats.runs >= 3
    assert moved < 0.01, moved


def test_lone_rejected_loop_closures_chain_into_runs_by_span_or_by_sum():
    """The end's runs (:meth:`ConsensusMode._lone_runs`): rejected revisits each alone in its group
    chain while both ends stay within RUN_GAP of the last one's at one span (travelled the same
    way) or one sum (travelled back); one of another span and sum, short loops (where local
    outliers are) and the members of a group that had its set test are in no run."""
    from robust_backend.robust.consensus import RUN_GAP, Group

    mode = _mode_on_a_chain(301)
    ends = {0: (10, 100), 1: (25, 115), 2: (40, 131),  # one span, 15 keyframes apart
            3: (200, 250), 4: (186, 265), 5: (170, 279),  # one sum, travelled back
            6: (60, 290),  # alone
            7: (150, 160), 8: (156, 165)}  # short loops
    for index, (a, b) in ends.items():
        group = Group(len(mode._groups), [], [a, a], [b, b])
        mode._groups.append(group)
        _member(mode, index, a, b, 0.0, group)
    big = Group(len(mode._groups), [], [40, 40], [135, 135])
    mode._groups.append(big)
    for index in (9, 10, 11):
        _member(mode, index, 41 + index, 136 + index, 0.0, big)
    for index in range(12):
        mode._reject(index)
    assert 15 < RUN_GAP
    runs = sorted(sorted(run) for run in mode._lone_runs())
    assert runs == [[0, 1, 2], [3, 4, 5], [6]], runs


@pytest.mark.parametrize("accepted", [0, 4])
def test_a_loose_run_goes_in_only_while_the_stream_shows_few_rejected_per_accepted(monkeypatch, accepted):
    """A sparse run that passes a loose map goes in while the stream has shown at most RUN_ODDS
    rejected loop closures per accepted one, never where outliers crowd it (MIT + 1000 random: six
    random outliers spanning 349 - 359 keyframes passed each other's long cycles and went in as a
    run; at its odds a loose set needs ``loose_support``, 6, and they were six)."""
    from robust_backend.robust.base import GraphView
    from robust_backend.robust.consensus import RUN_ODDS, Group

    mode = _mode_on_a_chain(301)
    for index in range(12):  # one span (100), 15 keyframes apart, mutually consistent
        group = Group(len(mode._groups), [], [10 + 15 * index] * 2, [110 + 15 * index] * 2)
        mode._groups.append(group)
        _member(mode, index, 10 + 15 * index, 110 + 15 * index, 0.0, group)
        mode._reject(index)
    mode._accepted = accepted  # as if so many had gone in before
    assert (len(mode._rejected) + 1 <= RUN_ODDS * (accepted + 1)) == (accepted == 4)
    assert len(mode._consistent(list(range(12)))) == 12 >= mode.config["consensus.loose_support"]
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (list(members), True))  # a loose map
    view = GraphView(odometry=[], estimate=gtsam.Values(), loop_closures={}, newest_keyframe=299)
    taken = mode._runs_final(view)
    if accepted:
        assert sorted(taken) == list(range(12)) and mode._group_of[0].provisional
    else:
        assert taken == [] and all(mode._state[i] is State.REJECTED for i in range(12))


@pytest.mark.parametrize("accepted", [4, 24])
def test_a_loose_run_of_three_goes_in_only_at_the_streams_lone_odds(monkeypatch, accepted):
    """A sparse run of min_support (3) that passes a loose map goes in at the stream's lone odds
    (LONE_ODDS accepted per rejected, where a loose pair of one group goes in too), not at the
    run odds alone, where a loose run needs ``run_support`` (4): ais2klinik's 10166 -> 10574,
    10131 -> 10606, 10102 -> 10634, travelled back, stayed out (objective x15.2 -> x10.7 with them)."""
    from robust_backend.robust.base import GraphView
    from robust_backend.robust.consensus import LONE_ODDS, RUN_ODDS

    mode = _mode_on_a_chain(301)
    for index in range(3):  # one sum (450), travelled back, 15 keyframes apart
        _rejected_alone(mode, index, 200 - 15 * index, 250 + 15 * index)
    mode._accepted = accepted  # as if so many had gone in before
    assert len(mode._rejected) + 1 <= RUN_ODDS * (accepted + 1)  # both at the run odds
    assert (accepted >= LONE_ODDS * (len(mode._rejected) + 1)) == (accepted == 24)
    assert mode.config["consensus.run_support"] == 4
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (list(members), True))  # a loose map
    view = GraphView(odometry=[], estimate=gtsam.Values(), loop_closures={}, newest_keyframe=299)
    taken = mode._runs_final(view)
    if accepted == 24:
        assert sorted(taken) == [0, 1, 2] and mode._group_of[0].provisional
    else:
        assert taken == [] and all(mode._state[i] is State.REJECTED for i in range(3))


@pytest.mark.parametrize("crowded", [False, True])
def test_a_loose_run_of_three_goes_in_where_rejected_ones_are_sparse(monkeypatch, crowded):
    """Short of the lone odds, a sparse run of three that passes a loose map goes in where the
    rejected loop closures are sparse over the keyframe pairs (SPARSE_BOX a box of 2 RUN_GAP + 1
    keyframes at each end): ais2klinik + 1000 random (0.13 a box) kept its run 10166 -> 10574 ..
    and its pair 4652 -> 5357 .. out, x51.6 of its optimum's objective (outlier-free x2.24). With
    28 more rejected ones spread over the same 2001 keyframes (0.23 a box) it stays out."""
    from robust_backend.robust.base import GraphView
    from robust_backend.robust.consensus import RUN_GAP, SPARSE_BOX

    mode = _mode_on_a_chain(2001)
    for index in range(3):  # one sum (450), travelled back, 15 keyframes apart
        _rejected_alone(mode, index, 200 - 15 * index, 250 + 15 * index)
    for index in range(3, 31 if crowded else 3):  # lone ones 61 keyframes apart: no run
        _rejected_alone(mode, index, 61 * index, 61 * index + 400, 5.0)
    mode._accepted = 10  # short of the lone odds, within the run odds
    assert not mode._good_odds() and mode._run_odds()
    box = len(mode._rejected) * (2 * RUN_GAP + 1) ** 2 / (2001 ** 2 / 2)
    assert (box > SPARSE_BOX) == crowded and mode._few_outliers() == (not crowded)
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (list(members), True))  # a loose map
    view = GraphView(odometry=[], estimate=gtsam.Values(), loop_closures={}, newest_keyframe=1999)
    taken = mode._runs_final(view)
    if crowded:
        assert taken == [] and all(mode._state[i] is State.REJECTED for i in range(3))
    else:
        assert sorted(taken) == [0, 1, 2] and mode._group_of[0].provisional


def test_a_short_loop_precise_where_its_odometry_is_loose_takes_the_innovation_test(monkeypatch):
    """A loop closure 2 keyframes apart stating information 1e8 across a chain whose odometry knows
    that direction to 0.5 m a step, 3 cm off the estimate (chi2 9e4 alone, far beyond PLAUSIBLE
    agree bounds), lies within them once the odometry's covariance between its ends is added: it
    takes the innovation test and goes in (cubicle's 14 rejected ones, 1 - 3 keyframes apart: x176
    of its objective). Not tested: one as precise 2 m off, and as precise over 10 or 30 keyframes
    (beyond SHORT_SPAN: over 17 - 19 steps outliers passed a loose stretch)."""
    from robust_backend.core.edges import Edge, EdgeKind
    from robust_backend.robust.base import GraphView, LoopClosure
    from robust_backend.robust.consensus import SHORT_SPAN

    mode = _mode_on_a_chain()
    estimate = gtsam.Values()
    for k in range(80):
        estimate.insert(mode.chain.keys[k], gtsam.Pose2(float(k), 0.0, 0.0))
    mode._scale = 0.01  # the graph's variance factor: PLAUSIBLE agree bounds are chi2 6.5
    info = np.diag([1e4, 1e8, 1e4])
    for index, (a, b, offset) in enumerate(((10, 12, 0.03), (20, 22, 2.0), (30, 40, 0.03), (40, 70, 0.03))):
        mode._add(LoopClosure(index, Edge(a, b, gtsam.Pose2(float(b - a), offset, 0.0), info, EdgeKind.LOOP_CLOSURE)))
    assert 2 <= SHORT_SPAN < 10
    view = GraphView(odometry=[], estimate=estimate, loop_closures={}, newest_keyframe=79)
    chi2 = mode.residuals.chi2_rows(estimate, [mode.residuals.row_of[0]])[0]
    assert chi2 > 1e4 * PLAUSIBLE * mode.agree_bound * mode._scale
    tested = []
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (tested.append(list(members))
                                                                               or (list(members), False)))
    assert mode._alone([0, 1, 2, 3], view) == [0]
    assert tested == [[0]] and mode._state[0] is State.ACCEPTED


def test_softening_at_the_end_lets_the_end_steps_look_again(monkeypatch):
    """Softening an accepted loop closure changes the map as accepting one does, so the end steps
    that found a rejected one wanting look at it again (cubicle: 5701 -> 5703 and 5710 -> 5712 failed
    the map before softening and passed it after, x6.8 -> x1.005 of its objective); without a
    softening, nor a new accepted set, they do not."""
    from robust_backend.core.edges import Edge, EdgeKind
    from robust_backend.robust.base import GraphView, LoopClosure

    mode = _mode_on_a_chain()
    estimate = gtsam.Values()
    for k in range(80):
        estimate.insert(mode.chain.keys[k], gtsam.Pose2(float(k), 0.0, 0.0))
    info = np.diag([1 / 0.01 ** 2] * 3)
    mode._add(LoopClosure(0, Edge(10, 60, gtsam.Pose2(50.0, 0.1, 0.0), info, EdgeKind.LOOP_CLOSURE)))
    mode._reject(0)
    mode._add(LoopClosure(1, Edge(20, 70, gtsam.Pose2(50.0, 0.2, 0.0), info, EdgeKind.LOOP_CLOSURE)))
    mode._accept(1)
    mode._in_graph.add(1)  # in the graph, 0.2 m off the estimate: chi2 400, beyond its 3 degrees of freedom
    mode._accepted = int(LONE_ODDS * (len(mode._rejected) + 1))
    view = GraphView(odometry=[], estimate=estimate, loop_closures={}, newest_keyframe=79)
    tested, loose = [], [True]
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (tested.append(list(members))
                                                                               or (list(members), loose[0])))
    assert mode._singles_final(view) == [] and tested == [[0]]  # the map before softening is loose there
    assert mode._singles_final(view) == [] and tested == [[0]]  # the same map: not again
    softened = mode._soften(view)
    assert softened.add == [1] and softened.remove == [1]
    loose[0] = False
    assert mode._singles_final(view) == [0] and tested == [[0], [0]]
    assert mode._state[0] is State.ACCEPTED


def test_a_rejected_loop_closure_its_accepted_twin_agrees_with_goes_in_at_the_end():
    """At the end a rejected loop closure between the same two keyframes as an accepted one goes in
    where the two measurements agree, however far the map is from it (cubicle's 7447 across an
    odometry gap: 0.085 from its accepted twin, 6346 from the final map; x3.37 of the optimum
    without it); one its twin contradicts, or one between other keyframes, stays rejected."""
    from robust_backend.core.edges import Edge, EdgeKind
    from robust_backend.robust.base import GraphView, LoopClosure

    mode = _mode_on_a_chain()
    estimate = gtsam.Values()
    for k in range(80):
        estimate.insert(mode.chain.keys[k], gtsam.Pose2(float(k), 0.0, 0.0))
    loose = np.diag([1 / 0.5 ** 2, 1 / 0.5 ** 2, 1 / 0.01 ** 2])   # the twin: 0.5 m along x and y
    precise = np.diag([1e8, 1e8, 1e8])                                # 0.1 mm
    loops = [(10, 60, 0.3, loose), (60, 10, 0.3, precise), (10, 60, -2.0, precise), (11, 60, 0.3, precise)]
    for index, (a, b, offset, info) in enumerate(loops):
        # 0.3 m sideways off the estimate, as its twin says; 60 -> 10 the same step travelled back
        step = gtsam.Pose2(50.0, offset, 0.0) if a < b else gtsam.Pose2(50.0, offset, 0.0).inverse()
        mode._add(LoopClosure(index, Edge(a, b, step, info, EdgeKind.LOOP_CLOSURE)))
        mode._reject(index)
    mode._accept(0)
    mode._in_graph.add(0)
    view = GraphView(odometry=[], estimate=estimate, loop_closures={}, newest_keyframe=79)
    assert mode.residuals.chi2_rows(estimate, [mode.residuals.row_of[1]])[0] > 1e6  # the map rejects it
    assert mode._twins_final(view) == [1]
    assert mode._state[1] is State.ACCEPTED and mode.stats.twins == 1
    assert mode._state[2] is State.REJECTED and mode._state[3] is State.REJECTED  # 2.3 m off its twin (chi2 21); other keyframes
    assert mode._twins_final(view) == []  # the same accepted set: not again


@pytest.mark.parametrize("crowded", [False, True])
def test_alone_again_where_rejected_ones_are_sparse_looks_along_the_map_and_near_the_bound(monkeypatch, crowded):
    """Where the rejected loop closures are sparse over the keyframe pairs (SPARSE_BOX), alone
    again also tests one beyond PLAUSIBLE agree bounds that lies within the bound along the map's
    least uncertain path (an upper bound of the marginal), and one over a long loop at NEAR_MISS
    times the bound (ais2klinik outlier-free: 3691 -> 5734, 330 -> 6671, 7656 -> 13884 beyond the
    gate, 7716 -> 13822 .. at 1.6 - 3.1 times the bound; x2.237 -> x1.000 of its optimum's
    objective). With 30 more rejected ones far off the map (0.23 a box) neither is tested."""
    from robust_backend.core.edges import Edge, EdgeKind
    from robust_backend.robust.base import GraphView, LoopClosure
    from robust_backend.robust.consensus import NEAR_MISS

    mode = _mode_on_a_chain(2001)
    estimate = gtsam.Values()
    for k in range(2001):
        estimate.insert(mode.chain.keys[k], gtsam.Pose2(float(k), 0.0, 0.0))
    info = np.diag([1 / 0.01 ** 2] * 3)
    loops = [(10, 1500, 1.0), (600, 610, 1.0)]  # chi2 1e4, beyond PLAUSIBLE agree bounds: a long loop, a short one
    loops += [(50 * i, 50 * i + 300, 1000.0) for i in range(3, 33)] if crowded else []
    for index, (a, b, offset) in enumerate(loops):
        mode._add(LoopClosure(index, Edge(a, b, gtsam.Pose2(float(b - a), offset, 0.0), info, EdgeKind.LOOP_CLOSURE)))
        mode._reject(index)
    mode._accepted = int(LONE_ODDS * (len(mode._rejected) + 1))  # the lone odds either way
    assert mode._sparse() == (not crowded)
    view = GraphView(odometry=[], estimate=estimate, loop_closures={}, newest_keyframe=2000)
    tested = []
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (tested.append((list(members), scale))
                                                                               or (list(members), False)))
    taken = mode._singles_final(view)
    if crowded:
        assert taken == [] and tested == []
    else:
        assert taken == [0, 1] and tested == [([0], NEAR_MISS * mode._scale), ([1], None)]


def test_a_rejected_loop_closure_is_tested_alone_again_against_the_final_map(monkeypatch):
    """At the end of the stream a rejected loop closure the estimate nearly agrees with (within
    PLAUSIBLE agree bounds) takes the singles' innovation test again, once per accepted set, and
    goes in where the final map is tight; one far beyond is not tested (ais2klinik: 28 that
    expired alone against a loose map went in, 60 -> 32 true rejected); none is tested while the
    stream has shown fewer than LONE_ODDS accepted loop closures per rejected one (MIT + 1000
    random: five short random outliers went in so)."""
    from robust_backend.core.edges import Edge, EdgeKind
    from robust_backend.robust.base import GraphView, LoopClosure

    mode = _mode_on_a_chain()
    estimate = gtsam.Values()
    for k in range(80):
        estimate.insert(mode.chain.keys[k], gtsam.Pose2(float(k), 0.0, 0.0))
    info = np.diag([1 / 0.01 ** 2] * 3)
    for index, offset in ((0, 0.1), (1, 1.0)):  # chi2 100: beyond agree (45), within PLAUSIBLE; chi2 1e4
        mode._add(LoopClosure(index, Edge(10, 60, gtsam.Pose2(50.0, offset, 0.0), info, EdgeKind.LOOP_CLOSURE)))
        mode._reject(index)
    view = GraphView(odometry=[], estimate=estimate, loop_closures={}, newest_keyframe=79)
    tested, loose = [], [True]
    monkeypatch.setattr(mode, "_innovation", lambda members, view, scale=None, need=0: (tested.append(list(members))
                                                                               or (list(members), loose[0])))
    assert mode._singles_final(view) == [] and tested == []  # outliers crowd the stream: not tested
    mode._accepted = int(LONE_ODDS * (len(mode._rejected) + 1))  # the stream's odds now favour a true one
    mode._version += 1
    assert mode._singles_final(view) == [] and tested == [[0]]  # the final map is loose there
    assert mode._singles_final(view) == [] and len(tested) == 1  # the same accepted set: not again
    mode._version += 1
    loose[0] = False
    assert mode._singles_final(view) == [0]
    assert mode._state[0] is State.ACCEPTED and mode._state[1] is State.REJECTED
    assert mode.stats.final_singles == 1


def _crowded_small_world():
    """150 keyframes walking a 4 m x 4 m grid (0.1 m and 0.1 rad odometry noise per step, as stated),
    261 true loop closures, and 1000 random false ones (Vertigo's noisy draw): a small world where
    every pairwise cycle passes and the map stays loose, the kind of SE-Sync's grid3D_small + 1000."""
    world = synthetic.grid_world(seed=1, num_poses=150, block=2, blocks=(2, 2), closure_probability=1.0,
                                 max_closures_per_pose=2, sigma=0.1, information=(100.0, 100.0, 100.0))
    return world, inject(world, 1000, "random", group_size=10, perfect=False, seed=1)


def test_a_set_that_contradicts_itself_in_a_small_world_is_replaced_by_the_best_first_search(caplog):
    """Decided one at a time, outliers go in (86 measured) and the accepted set's chi2 is far above
    its redundancy; at the end the best-first search from the odometry finds a set whose map holds
    more candidates within the bound and leaves less unexplained, and the mode takes it: few false
    left (10 measured), RMSE near the outlier-free one (0.186 m against 0.168; 0.356 m without the
    search)."""
    clean, world = _crowded_small_world()
    with caplog.at_level("INFO", logger="robust_backend.robust.consensus"):
        backend, true, taken, false = _consensus_run(world, {})
    stats = backend.mode.stats
    assert (stats.searched, stats.search_taken) == (1, 1)
    assert any("taken instead" in r.getMessage() for r in caplog.records)
    assert true == 261 and taken >= 0.97 * true and false <= 15, (taken, false)
    gauss = Backend(make_mode("gauss", 2, {}), BackendSettings(dim=2))
    gauss.run(robot_stream(clean).edges)
    truth = clean.ground_truth
    assert position_rmse(backend.poses(), truth) <= 1.25 * position_rmse(gauss.poses(), truth)
    without, _, _, false_without = _consensus_run(world, {"consensus.search": False})
    assert without.mode.stats.searched == 0 and false_without > 3 * false


def test_no_search_where_the_accepted_set_agrees_with_itself():
    """synthetic_grid + 100 random (1500 keyframes, above the search's size) and a small world
    outlier-free (its accepted set's chi2 within its redundancy): the search never runs."""
    backend, *_ = _consensus_run(inject(synthetic.generate("synthetic_grid"), 100, "random", seed=1), {})
    assert backend.mode.stats.searched == 0
    clean, _ = _crowded_small_world()
    backend, true, taken, false = _consensus_run(clean, {})
    assert backend.mode.stats.searched == 0 and taken == true == 261


def test_grid3d_small_with_a_thousand_random_outliers_comes_to_its_optimum():
    """SE-Sync's grid3D_small + 1000 random (noisy, seed 1; 8 per keyframe): consensus took 255 of
    them (x36.7 of the optimum's objective) before the search; with it none, all 173 true, and every
    keyframe within 5 cm of gauss's outlier-free estimate (seeds 2 and 3 the same:
    docs/consensus.md)."""
    from robust_backend.evaluation.run import run_stream
    from robust_backend.evaluation.sources import dataset_input

    out, false, taken = _noisy_run("grid3d_small", 1000, 1, 3)
    clean = run_stream(dataset_input(_dataset_or_skip("grid3d_small"), 0, "random", 0, 10).stream, "gauss",
                       BackendSettings(dim=3), {})
    assert not taken & false and len(taken) == 173
    assert out.backend.mode.stats.search_taken == 1
    for k, pose in out.poses.items():  # the optimum's map, not only its decisions
        assert np.linalg.norm(pose.translation() - clean.poses[k].translation()) < 0.05


def test_the_search_does_not_replace_a_set_its_own_map_holds_fewer_of():
    """MIT Killian + 20 random (noisy, seed 2): 5 outliers in, the accepted set's chi2 6.2 times its
    redundancy, so the search runs; it grows 7 loop closures, cheaper by the truncated cost (MIT's
    odometry, stated 15x too precise, makes closing a loop dear) but holding 7 candidates within
    the bound where the accepted set's map holds 25: the accepted set stays (taken, it was x5.8e7
    of the optimum's objective, dead reckoning)."""
    out, _, taken = _noisy_run("mit", 20, 2, 2)
    stats = out.backend.mode.stats
    assert (stats.searched, stats.search_taken) == (1, 0)
    assert len(taken) >= 20


def test_after_a_search_was_taken_every_later_flush_with_new_candidates_searches_again():
    """A live node's idle flushes (here one every 200 edges) each end the stream for the mode: a
    search taken at one of them runs again at each later one whatever the factor (the steps between
    let a few outliers in, below it), so the last flush ends where one flush at the end does."""
    _, world = _crowded_small_world()
    backend, true, taken, false = _consensus_run(world, {}, flush_every=200)
    stats = backend.mode.stats
    assert stats.search_taken >= 3 and stats.searched == stats.search_taken
    assert true == 261 and taken >= 0.97 * true and false <= 15, (taken, false)
