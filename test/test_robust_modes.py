"""SC, MM and DCS on a small synthetic graph with true and gross false loop closures, in SE(2) and
SE(3), plus their parameters and the pieces they are built from."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from square_world import square_laps
from robust_backend.datasets.base import Dataset, classify
from robust_backend.datasets.stream import robot_stream
from robust_backend.core.edges import Edge, EdgeKind
from robust_backend.evaluation.metrics import position_rmse
from robust_backend.core.graph import Backend, BackendSettings
from robust_backend.robust import MODES, State, make_mode
from robust_backend.robust import dcs as dcs_module
from robust_backend.robust import mm as mm_module
from robust_backend.robust import sc as sc_module
from robust_backend.robust.base import LoopClosure, aux_key, gaussian_noise, pose_key
from robust_backend.robust.residuals import Residuals, se2_log_errors

SIDE = 10  # poses per side of the square
LAP = 4 * SIDE  # 40 poses per lap
REVISIT = 12  # poses of the second lap, each closed to the first lap
FALSE = [(45, 22), (48, 31), (50, 15), (51, 27)]  # far-apart pairs measured as "identity"
ODO_SIGMA = (0.005, 0.005, 0.002)
LC_SIGMA = (0.005, 0.005, 0.002)
INFO = np.diag([1 / 0.05 ** 2, 1 / 0.05 ** 2, 1 / 0.02 ** 2])  # the noise, over-estimated 10 times


def _truth(n: int):
    return square_laps(n, SIDE)


def _noisy(rng, rel: gtsam.Pose2, sigma) -> gtsam.Pose2:
    return rel.compose(gtsam.Pose2(*(rng.normal(0.0, 1.0, 3) * np.asarray(sigma))))


def square_dataset(dim: int = 2, seed: int = 0) -> Dataset:
    """A square loop of 40 poses driven 1.3 times: 12 true loop closures (k+40 -> k), 4 false."""
    rng = np.random.default_rng(seed)
    n = LAP + REVISIT
    truth = _truth(n)
    edges = []
    for k in range(n - 1):
        edges.append((k, k + 1, _noisy(rng, truth[k].between(truth[k + 1]), ODO_SIGMA)))
    for k in range(REVISIT):
        a, b = LAP + k, k
        edges.append((a, b, _noisy(rng, truth[a].between(truth[b]), LC_SIGMA)))
    false_positions = []
    for a, b in FALSE:
        false_positions.append(len(edges))
        edges.append((a, b, gtsam.Pose2(0.1, -0.1, 0.05)))
    out, gt = [], {}
    for s, t, z in edges:
        info = INFO.copy()
        if dim == 3:
            z = gtsam.Pose3(gtsam.Rot3.Rz(z.theta()), np.array([z.x(), z.y(), 0.0]))
            info = np.diag([INFO[2, 2], INFO[2, 2], INFO[2, 2], INFO[0, 0], INFO[0, 0], INFO[0, 0]])
        out.append(Edge(s, t, z, info, classify(s, t)))
    for k, p in enumerate(truth):
        gt[k] = p if dim == 2 else gtsam.Pose3(gtsam.Rot3.Rz(p.theta()), np.array([p.x(), p.y(), 0.0]))
    return Dataset("square", dim, out, ground_truth=gt, false_loop_closures=false_positions)


def run(mode: str, dim: int = 2, params=None, update_every: int = 4, with_false: bool = True):
    ds = square_dataset(dim)
    if not with_false:
        keep = set(range(len(ds.edges))) - set(ds.false_loop_closures)
        ds = Dataset(ds.name, dim, [e for i, e in enumerate(ds.edges) if i in keep], ground_truth=ds.ground_truth)
    stream = robot_stream(ds)
    backend = Backend(make_mode(mode, dim, params), BackendSettings(dim=dim, update_every=update_every))
    backend.run(stream.edges)
    false = stream.false_loop_closure_ordinals
    return backend, false, position_rmse(backend.poses(), ds.ground_truth)


@pytest.fixture(scope="module")
def gauss_rmse():
    return run("gauss")[2], run("gauss", with_false=False)[2]


def test_registered():
    for name in ("sc", "mm", "dcs"):
        assert name in MODES
        assert make_mode(name, 2).name == name


def test_the_false_loop_closures_hurt_gauss(gauss_rmse):
    polluted, clean = gauss_rmse
    assert clean < 0.2
    assert polluted > 5 * clean  # otherwise the tests below would prove nothing


def test_sc_switches_off_false_and_keeps_true(gauss_rmse):
    backend, false, rmse = run("sc")
    assert len(false) == len(FALSE)
    for index, decision in backend.decisions.items():
        s = backend.estimate().atDouble(aux_key(index))
        assert decision.weight == pytest.approx(min(max(s, 0.0), 1.0))
        if index in false:
            assert decision.weight < 0.1 and decision.state is State.REJECTED
        else:
            assert decision.weight > 0.9 and decision.state is State.ACCEPTED
    assert rmse < 1.5 * gauss_rmse[1] + 0.02


def test_sc_sigmoid_switches_off_false():
    backend, false, _ = run("sc", params={"sc.switch_function": "sigmoid"})
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false)


def test_mm_selects_null_for_false_and_inlier_for_true(gauss_rmse):
    backend, false, rmse = run("mm")
    mode = backend.mode
    for index, decision in backend.decisions.items():
        if index in false:
            assert mode.component[index] == mm_module.NULL
            assert decision.state is State.REJECTED and decision.weight == 0.0
        else:
            assert mode.component[index] == mm_module.INLIER
            assert decision.state is State.ACCEPTED and decision.weight == 1.0
    assert rmse < 1.5 * gauss_rmse[1] + 0.02


def test_dcs_weights(gauss_rmse):
    backend, false, rmse = run("dcs")
    for index, decision in backend.decisions.items():
        if index in false:
            assert decision.weight < 0.05 and not decision.accepted
        else:
            assert decision.weight > 0.9 and decision.accepted
    assert rmse < 1.5 * gauss_rmse[1] + 0.02


@pytest.mark.parametrize("mode", ["sc", "mm", "dcs"])
def test_se3_variant_rejects_the_false_ones(mode):
    backend, false, rmse = run(mode, dim=3)
    assert len(backend.decisions) == REVISIT + len(FALSE)
    for index, decision in backend.decisions.items():
        assert decision.accepted == (index not in false), (index, decision)
    assert rmse < 0.3


def _full_gauss_newton_step(backend):
    """One Gauss-Newton step over the backend's whole graph (a fresh iSAM2 relinearising every
    factor) from its estimate: the poses it reaches and the graph error before / after."""
    factors = backend.isam.getFactorsUnsafe()
    graph = gtsam.NonlinearFactorGraph()
    for slot in range(factors.size()):
        if factors.exists(slot):
            graph.add(factors.at(slot))
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.0)
    isam = gtsam.ISAM2(params)
    isam.update(graph, backend.estimate())
    after = isam.calculateEstimate()
    return backend._read_poses(after), graph.error(backend.estimate()), graph.error(after)


@pytest.mark.parametrize("mode", ["sc", "mm", "dcs"])
def test_flush_leaves_a_converged_estimate(mode):
    """After flush the estimate is a fixed point of Gauss-Newton on the final graph (the final
    relinearisations): a further full step moves no pose by more than 1 mm. iSAM2 alone leaves
    every variable that moved less than the relinearisation threshold at its old linearisation
    point; with a threshold as coarse as 0.5 and no final relinearisation, SC is measurably off."""
    poses = {}
    for final in (BackendSettings.final_relinearizations, 0):
        ds = square_dataset(2)
        backend = Backend(make_mode(mode, 2), BackendSettings(dim=2, update_every=4, relinearize_threshold=0.5,
                                                              final_relinearizations=final))
        backend.run(robot_stream(ds).edges)
        stepped, before, after = _full_gauss_newton_step(backend)
        est = backend.poses()
        moved = max(np.hypot(p.x() - stepped[k].x(), p.y() - stepped[k].y()) for k, p in est.items())
        poses[final] = (moved, before, after)
        if final:
            assert moved < 1e-3, (mode, moved)
            assert 1 <= backend.final_passes < final  # stopped at final_tolerance, not at the cap
            assert before - after <= 1e-3 * max(before, 1.0)
            isam = backend.isam
            assert backend.flush() == [] and backend.isam is isam  # nothing changed: no new pass
    if mode == "sc":
        assert poses[0][0] > 10 * max(poses[BackendSettings.final_relinearizations][0], 1e-4), poses  # the test can tell the difference


def test_final_passes_stop_when_the_objective_settles():
    """gauss takes the 4 false loop closures in: its passes creep (the largest move shrinks a few per
    cent a pass) with the objective settled long before; with the move test switched off
    (final_tolerance 0) the objective test alone stops them, and without it they run on."""
    passes, objectives = {}, {}
    for error_tolerance in (BackendSettings.final_error_tolerance, 0.0):
        backend = Backend(make_mode("gauss", 2), BackendSettings(dim=2, update_every=4, final_tolerance=0.0,
                                                                 final_error_tolerance=error_tolerance))
        backend.run(robot_stream(square_dataset(2)).edges)
        passes[error_tolerance], objectives[error_tolerance] = backend.final_passes, backend.objective()
    assert 1 <= passes[BackendSettings.final_error_tolerance] < passes[0.0], passes
    settled = objectives[BackendSettings.final_error_tolerance]
    assert abs(settled - objectives[0.0]) <= 1e-4 * settled  # stopping early lost nothing


def test_final_relinearization_keeps_the_graph_usable():
    """After a final relinearisation (a rebuilt iSAM2, factor slots renumbered) the stream goes on:
    MM keeps swapping components by slot, and the result equals an uninterrupted run's decisions."""
    ds = square_dataset(2)
    edges = robot_stream(ds).edges
    half = len(edges) // 2
    split = Backend(make_mode("mm", 2), BackendSettings(dim=2, update_every=4))
    split.run(edges[:half])  # flushes: final relinearisation mid-stream
    for e in edges[half:]:
        split.submit(e)
        while split.step() is not None:
            pass
    split.flush()
    whole = Backend(make_mode("mm", 2), BackendSettings(dim=2, update_every=4))
    whole.run(edges)
    assert {i: d.state for i, d in split.decisions.items()} == {i: d.state for i, d in whole.decisions.items()}
    assert position_rmse(split.poses(), ds.ground_truth) < 0.3
    live = {s for slots in split._lc_factor_indices.values() for s in slots}
    factors = split.isam.getFactorsUnsafe()
    assert live and all(factors.exists(s) for s in live)


# ------------------------------------------------------------------ MM selection mechanics
def _lc(index, source, target, z, info=INFO):
    return LoopClosure(index, Edge(source, target, z, info, EdgeKind.LOOP_CLOSURE))


def _values(**poses):
    v = gtsam.Values()
    for k, p in poses.items():
        v.insert(pose_key(int(k[1:])), p)
    return v


def test_mm_bound_is_the_likelihood_comparison_with_normalisation():
    for weight, scale, dof in [(0.01, 1e-12, 3), (0.01, 1e-7, 3), (0.5, 1e-3, 6), (1.0, 0.1, 3)]:
        bound = mm_module.inlier_chi2_bound(weight, scale, dof)
        log_det = float(np.log(np.linalg.det(np.linalg.inv(INFO))))
        for chi2 in (0.5 * bound, 0.999 * bound, 1.001 * bound, 2 * bound):
            inlier, null = mm_module.negative_log_likelihoods(chi2, weight, scale, dof, log_det)
            assert (chi2 <= bound) == (inlier <= null)
    # the paper's defaults in SE(2): chi2 <= -2 log 0.01 - 3 log 1e-12
    assert mm_module.inlier_chi2_bound(0.01, 1e-12, 3) == pytest.approx(9.2103 + 82.8931, rel=1e-4)


def test_mm_refresh_flips_with_the_estimate():
    mode = make_mode("mm", 2)
    lc = _lc(0, 5, 1, gtsam.Pose2(0.0, 0.0, 0.0))
    factors, _ = mode.factors(lc, gaussian_noise(INFO))
    # a new loop closure enters with the null component (information scale * Omega)
    assert mode.component[0] == mm_module.NULL
    assert np.allclose(factors[0].noiseModel().sigmas() ** -2, 1e-12 * np.diag(INFO))
    near = _values(x1=gtsam.Pose2(), x5=gtsam.Pose2(0.01, 0.0, 0.0))  # chi2 = 0.04
    far = _values(x1=gtsam.Pose2(), x5=gtsam.Pose2(3.0, 0.0, 0.0))  # chi2 = 3600
    assert mode.refresh(near, [0]) == [0]
    assert mode.component[0] == mm_module.INLIER
    assert np.allclose(mode.factors(lc, gaussian_noise(INFO))[0][0].noiseModel().sigmas() ** -2, np.diag(INFO))
    assert mode.refresh(near, [0]) == []  # nothing stale
    assert mode.decide(lc, near, True).accepted
    assert mode.refresh(far, [0]) == [0]
    assert mode.component[0] == mm_module.NULL
    d = mode.decide(lc, far, True)
    assert d.state is State.REJECTED and d.weight == 0.0
    assert mode.decide(lc, far, False).state is State.PENDING


def test_dcs_weight_is_gtsam_scale():
    mode = make_mode("dcs", 2, {"dcs.phi": 2.0})
    est = gtsam.noiseModel.mEstimator.DCS.Create(2.0)
    lc = _lc(0, 5, 1, gtsam.Pose2())
    mode.factors(lc, gtsam.noiseModel.Diagonal.Precisions(np.diagonal(INFO).copy()))
    for dx in (0.0, 0.05, 0.1, 0.3, 1.0):
        v = _values(x1=gtsam.Pose2(), x5=gtsam.Pose2(dx, 0.0, 0.0))
        chi2 = dx ** 2 * INFO[0, 0]
        d = mode.decide(lc, v, True)
        assert d.weight == pytest.approx(min(1.0, 2 * 2.0 / (2.0 + chi2)))
        assert d.weight ** 2 == pytest.approx(est.weight(math.sqrt(chi2)))  # GTSAM: weight = s^2
        assert d.accepted == (d.weight >= 0.5)


def test_residuals_match_gtsam_between_error():
    rng = np.random.default_rng(3)
    for dim in (2, 3):
        res = Residuals(dim)
        v = gtsam.Values()
        lcs = []
        for k in range(30):
            if dim == 2:
                v.insert(pose_key(k), gtsam.Pose2(*rng.normal(0, 3, 2), rng.uniform(-4, 4)))
                z = gtsam.Pose2(*rng.normal(0, 1, 2), rng.uniform(-4, 4))
            else:
                v.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 3, 3)))
                z = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 1, 3))
            d = 3 if dim == 2 else 6
            m = rng.normal(size=(d, d))
            lcs.append(_lc(k, k, (k * 7 + 3) % 30, z, m @ m.T + np.eye(d)))
        for lc in lcs:
            res.add(lc)
        chi2 = res.chi2(v)
        for lc in lcs:
            e = lc.edge
            read = v.atPose2 if dim == 2 else v.atPose3
            r = e.measurement.localCoordinates(read(pose_key(e.source)).between(read(pose_key(e.target))))
            assert chi2[res.row_of[lc.index]] == pytest.approx(r @ e.information @ r, rel=1e-9)
    # the small-angle branch of Pose2 Logmap
    xi = np.array([[1.0, 2.0, 0.3]])
    z = np.array([[0.5, 0.1, 0.0]])
    xj = np.array([[1.0 + 0.5 * math.cos(0.3) - 0.1 * math.sin(0.3), 2.0 + 0.5 * math.sin(0.3) + 0.1 * math.cos(0.3), 0.3]])
    assert np.allclose(se2_log_errors(xi, xj, z), 0.0, atol=1e-12)


# ------------------------------------------------------------------------------ parameters
def test_defaults_are_exposed_with_prefixes():
    assert sc_module.DEFAULTS == {"sc.xi": 1.0, "sc.threshold": 0.5, "sc.switch_function": "linear"}
    assert mm_module.DEFAULTS == {"mm.weight": 0.01, "mm.scale": 1e-12}
    assert dcs_module.DEFAULTS == {"dcs.phi": 1.0, "dcs.threshold": 0.5}


@pytest.mark.parametrize("mode,params,message", [
    ("sc", {"sc.Xi": 1.0}, "unknown parameter 'sc.Xi'"),
    ("sc", {"sc.xi": 0.0}, "sc.xi"),
    ("sc", {"sc.xi": -1.0}, "sc.xi"),
    ("sc", {"sc.xi": "abc"}, "sc.xi"),
    ("sc", {"sc.xi": True}, "sc.xi"),
    ("sc", {"sc.xi": float("nan")}, "sc.xi"),
    ("sc", {"sc.threshold": 1.5}, "sc.threshold"),
    ("sc", {"sc.switch_function": "cubic"}, "sc.switch_function"),
    ("mm", {"mm.scale": 0.0}, "mm.scale"),
    ("mm", {"mm.scale": 2.0}, "mm.scale"),
    ("mm", {"mm.weight": 0.0}, "mm.weight"),
    ("mm", {"mm.weight": 1.5}, "mm.weight"),
    ("mm", {"mm.components": 3}, "unknown parameter"),
    ("dcs", {"dcs.phi": 0.0}, "dcs.phi"),
    ("dcs", {"dcs.phi": -2}, "dcs.phi"),
    ("dcs", {"dcs.threshold": -0.1}, "dcs.threshold"),
])
def test_bad_parameters_are_clear_errors(mode, params, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        make_mode(mode, 2, params)


def test_good_parameters_are_read_and_others_ignored():
    sc = make_mode("sc", 2, {"sc.xi": "0.5", "sc.switch_function": "Sigmoid", "mm.scale": 99, "rrr.window": 1})
    assert sc.xi == 0.5 and sc.switch_function == "sigmoid"
    mm = make_mode("mm", 3, {"mm.scale": "1e-7", "mm.weight": 1, "sc.xi": -1})
    assert mm.scale == 1e-7 and mm.weight == 1.0 and mm.dof == 6
    dcs = make_mode("dcs", 2, {"dcs.phi": 5, "dcs.threshold": 0.2})
    assert dcs.phi == 5.0 and dcs.threshold == 0.2


def _ringcity_or_skip():
    from robust_backend.datasets.catalogue import DatasetNotFound
    from robust_backend.evaluation.sources import load_dataset

    try:
        return load_dataset("ringcity")
    except DatasetNotFound as err:
        pytest.skip(f"ringcity not available: {err}")


def test_final_restart_keeps_the_lower_objective_and_reaches_the_batch_optimum():
    """RingCity, SC: the incremental order of arrival settles in another local minimum (1.846 m)
    than a batch solve from odometry (the paper's 1.82 m); final_restart solves again from the
    odometry guess and keeps the solution of lower objective."""
    ds = _ringcity_or_skip()
    stream = robot_stream(ds)
    out = {}
    for restart in (False, True):
        backend = Backend(make_mode("sc", 2), BackendSettings(dim=2, final_restart=restart))
        backend.run(stream.edges)
        out[restart] = (backend.objective(), position_rmse(backend.poses(), ds.ground_truth))
        if restart:
            kept, from_odometry = backend.restart_objective
            assert kept == pytest.approx(out[False][0], rel=1e-9)  # the same incremental solution first
            assert from_odometry < kept  # RingCity: odometry's basin is the lower one
            assert backend.objective() == pytest.approx(from_odometry)
    assert out[True][0] < out[False][0] - 0.05, out
    assert out[True][1] <= 1.82 < out[False][1], out


def test_mm_objective_is_the_max_mixture_negative_log_likelihood():
    """Backend.objective() for MM = the factors' error + each loop closure's selected component's
    constant: checked against the mixture written out by hand (min over the two components)."""
    ds = square_dataset(2)
    backend = Backend(make_mode("mm", 2), BackendSettings(dim=2, update_every=4))
    backend.run(robot_stream(ds).edges)
    mm = backend.mode
    est = backend.estimate()
    odometry = 0.0
    for e in backend.odometry:
        r = e.measurement.localCoordinates(est.atPose2(pose_key(e.source)).between(est.atPose2(pose_key(e.target))))
        odometry += 0.5 * float(r @ e.information @ r)
    mixture = 0.0
    nulls = 0
    for index, lc in backend.loop_closures.items():
        e = lc.edge
        r = e.measurement.localCoordinates(est.atPose2(pose_key(e.source)).between(est.atPose2(pose_key(e.target))))
        chi2 = float(r @ e.information @ r)
        inlier = 0.5 * chi2
        null = -math.log(mm.weight) - 0.5 * 3 * math.log(mm.scale) + 0.5 * mm.scale * chi2
        mixture += min(inlier, null)
        nulls += null < inlier
    assert nulls >= len(FALSE)  # the false loop closures sit in the null component
    prior = backend.objective() - odometry - mixture  # the anchor's prior, ~0 at the origin
    assert abs(prior) < 1e-6, (backend.objective(), odometry, mixture)
