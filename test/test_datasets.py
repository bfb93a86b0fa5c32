"""Readers and catalogue against the counts in shared/datasets/SOURCES.md, plus format details.

Tests that need the real data skip (with the directories looked in) when it is missing; the
format tests write tiny files into tmp_path and always run.
"""
from __future__ import annotations

import functools
import math
import time
import json
from pathlib import Path

import gtsam
import numpy as np
import pytest

from robust_backend.datasets import DatasetNotFound, available, load, load_file
from robust_backend.datasets import bovisa_association, catalogue, readers
from robust_backend.core.edges import EdgeKind, is_positive_definite, ros_to_gtsam_order

# SOURCES.md "counts (counted here)": vertices (or distinct ids when there are no vertex lines),
# odometry = distinct {i, i+1} pairs with an edge, loop closures = all other edges.
SOURCES_COUNTS = {
    "manhattan/vertigo/originalDataset/Olson/manhattanOlson3500.g2o": (3500, 3499, 2099),
    "manhattan/vertigo/originalDataset/g2o/manhattanOlson3500.g2o": (3500, 3499, 2099),
    "manhattan/vertigo/groundTruth/manhattanOlson3500_edges_groundTruth.dat": (3500, 3499, 2099),
    "manhattan/isam/manhattanOlson3500.txt": (3500, 3499, 2099),
    "manhattan/isam/groundtruth/manhattanOlson3500_groundtruth.txt": (3500, 3499, 2099),
    "manhattan/sesync/manhattan.g2o": (3500, 3499, 1954),
    "city10000/vertigo/originalDataset/city10000.g2o": (10000, 9999, 10688),
    "city10000/isam/city10000.txt": (10000, 9999, 10688),
    "city10000/isam/groundtruth/city10000_groundtruth.txt": (10000, 9999, 10688),
    "ring/vertigo/originalDataset/ring.g2o": (434, 433, 26),
    "ring/vertigo/groundTruth/ring.g2o": (434, 433, 26),
    "ring/vertigo/groundTruth/edges.txt": (434, 433, 0),
    "ringCity/vertigo/originalDataset/ringCity.g2o": (2361, 2360, 901),
    "ringCity/vertigo/groundTruth/ringCity.g2o": (2361, 2360, 901),
    "ringCity/vertigo/groundTruth/edges.txt": (2361, 2360, 0),
    "bicocca/rrr/Bicocca25b_GT_GPS.g2o": (6580, 6579, 0),
    "bovisa/rrr/Bovisa04_odometry_bow_tr.g2o": (11393, 11392, 197),
    "bovisa/rrr/Bovisa04_GT_GPS.g2o": (1140, 1139, 0),
    "bovisa/rrr/Bovisa06_odometry_bow_tr.g2o": (10744, 10743, 219),
    "bovisa/rrr/Bovisa06_GT_GPS.g2o": (1075, 1074, 0),
    "newcollege/rrr/NewCollege_odometry_bow_tr.g2o": (12816, 12815, 650),
    "intel/vertigo/intel.g2o": (943, 942, 895),
    "intel/sesync/intel.g2o": (1728, 1727, 785),
    "csail/sesync/CSAIL.g2o": (1045, 1044, 128),
    "mit_killian/sesync/MIT.g2o": (808, 807, 20),
    "garage/sesync/parking-garage.g2o": (1661, 1660, 4615),
    "sphere2500/vertigo/sphere2500.g2o": (2500, 2499, 2450),
    "sphere2500/isam/sphere2500.txt": (2500, 2499, 2450),
    "sphere2500/isam/groundtruth/sphere2500_groundtruth.txt": (2500, 2499, 2450),
    "sphere400/isam/sphere400.txt": (400, 399, 380),
    "torus/isam/torus10000.txt": (10000, 9999, 12281),
    "torus/sesync/torus3D.g2o": (5000, 4999, 4049),
    "ais2klinik/sesync/ais2klinik.g2o": (15115, 15113, 1614),
    "cubicle/sesync/cubicle.g2o": (5750, 5347, 11522),
    "sphere_bignoise/sesync/sphere_bignoise_vertex3.g2o": (2200, 2199, 6448),
    "grid3D_small/sesync/smallGrid3D.g2o": (125, 124, 173),
    "grid3D_small/sesync/tinyGrid3D.g2o": (9, 8, 3),
}
BICOCCA_LC = {
    "0.000": 446, "0.025": 442, "0.050": 447, "0.075": 423, "0.100": 401, "0.125": 376,
    "0.150": 350, "0.175": 339, "0.200": 304, "0.225": 296, "0.250": 270, "0.275": 247,
    "0.300": 220, "0.325": 200, "0.350": 182, "0.375": 171, "0.400": 157, "0.425": 144,
    "0.450": 137, "0.475": 123, "0.500": 122, "0.525": 101, "0.550": 99, "0.575": 90,
    "0.600": 86, "0.625": 85, "0.650": 76, "0.675": 74, "0.700": 72, "0.725": 69,
    "0.750": 62, "0.775": 48, "0.800": 48, "0.825": 44, "0.850": 41, "0.875": 40,
    "0.900": 37, "0.925": 35, "0.950": 32, "0.975": 25, "1.000": 23,
}
SOURCES_COUNTS.update({f"bicocca/rrr/B25b_{t}.g2o": (8358, 8357, n) for t, n in BICOCCA_LC.items()})

# cubicle has 3901 repeated i -> i+1 edges and 400 backward i+1 -> i edges; classify() calls
# every i -> i+1 edge odometry, SOURCES counts only one edge per consecutive pair.
KIND_COUNTS_DIFFER = {"cubicle/sesync/cubicle.g2o": (8848, 8021)}

RRR_GRAPHS = [f"bicocca/rrr/B25b_{t}.g2o" for t in BICOCCA_LC] + [
    "bovisa/rrr/Bovisa04_odometry_bow_tr.g2o", "bovisa/rrr/Bovisa06_odometry_bow_tr.g2o",
    "newcollege/rrr/NewCollege_odometry_bow_tr.g2o",
]


@pytest.fixture(scope="module")
def data_dir() -> Path:
    try:
        return catalogue.resolve_data_dir(None)
    except DatasetNotFound as exc:
        pytest.skip(f"dataset directory missing: {exc}")


@functools.lru_cache(maxsize=None)
def _read(path: str):
    """Graph files through read_graph; untagged GT edge lists through read_edge_list."""
    if readers.scan_tags(path).keys() == {"<numeric>"}:
        return None, readers.read_edge_list(path)
    ds = readers.read_graph(path)
    return ds, ds.edges


@functools.lru_cache(maxsize=None)
def _load(name: str):
    """The catalogue dataset; the test is skipped (saying which files were looked for where)
    when the data directory lacks it."""
    try:
        return load(name)
    except DatasetNotFound as exc:
        if isinstance(exc, catalogue.UnknownDataset):
            raise
        pytest.skip(f"needs {exc}")


def _is_ground_truth(rel: str) -> bool:
    """SOURCES.md's ground-truth files (every other file there is a graph)."""
    return "groundtruth" in rel.lower() or "_GT_" in rel


def _sources_counts(edges):
    pairs, loops = set(), 0
    for e in edges:
        pair = (e.older, e.newer)
        if e.newer == e.older + 1 and pair not in pairs:
            pairs.add(pair)
        else:
            loops += 1
    ids = {e.source for e in edges} | {e.target for e in edges}
    return len(ids), len(pairs), loops


# --------------------------------------------------------------------------------------------
# counts for every file


def test_every_graph_file_is_covered(data_dir: Path) -> None:
    on_disk = {str(p.relative_to(data_dir)) for p in data_dir.rglob("*")
               if p.suffix in (".g2o", ".txt", ".dat") and "timestamps" not in p.parts
               and not p.name.startswith(("poses", "city10000_groundtruth_poses"))
               and not p.name.endswith("nodes_groundTruth.dat")}
    assert on_disk == set(SOURCES_COUNTS)


@pytest.mark.parametrize("rel", sorted(SOURCES_COUNTS))
def test_counts_match_sources(data_dir: Path, rel: str) -> None:
    path = data_dir / rel
    if not path.is_file():
        pytest.skip(f"{path} missing")
    ds, edges = _read(str(path))
    vertices, odometry, loops = SOURCES_COUNTS[rel]
    assert _sources_counts(edges) == (vertices, odometry, loops)
    if ds is not None:
        assert len(ds.initial) == vertices and ds.num_poses == vertices
        kinds = (len(ds.odometry), len(ds.loop_closures))
        assert kinds == KIND_COUNTS_DIFFER.get(rel, (odometry, loops))
        assert all(e.kind is readers.classify(e.source, e.target) for e in ds.edges)
        assert all(e.stamp == 0.0 for e in ds.edges)
        assert all(np.allclose(e.information, e.information.T) for e in ds.edges[:50])


def test_duplicate_loop_closures_kept_in_file_order(data_dir: Path) -> None:
    path = data_dir / "manhattan/vertigo/originalDataset/g2o/manhattanOlson3500.g2o"
    ds, _ = _read(str(path))
    raw = [tuple(map(int, line.split()[1:3])) for line in open(path) if line.startswith("EDGE")]
    assert [(e.source, e.target) for e in ds.edges] == raw
    lc_pairs = {(e.older, e.newer) for e in ds.loop_closures}
    assert len(ds.loop_closures) == 2099 and len(lc_pairs) == 1954


# --------------------------------------------------------------------------------------------
# ground truth


@pytest.mark.parametrize("name,size", [
    ("manhattan", 3500), ("manhattan_g2o", 3500), ("city10000", 10000), ("ring", 434),
    ("ringcity", 2361), ("bicocca/0.000", 6486), ("bicocca/B25b_1.000", 6486),
    ("sphere2500", 2500), ("bovisa04", 1139), ("bovisa06", 1074),
])
def test_ground_truth_sizes(data_dir: Path, name: str, size: int) -> None:
    ds = _load(name)
    assert len(ds.ground_truth) == size
    ids = {e.source for e in ds.edges} | {e.target for e in ds.edges}
    assert set(ds.ground_truth) <= ids
    real = name.startswith(("bicocca", "bovisa"))
    assert ds.ground_truth_in_graph_frame is (not real)


def test_ground_truth_consistent_with_measurements(data_dir: Path) -> None:
    """Same frame and ids: GT relative poses match the (noisy) loop closures at noise level."""
    cases = [("manhattan", 0.1), ("city10000", 0.1), ("ringcity", 0.2), ("sphere2500", 0.3)]
    for name, tol in cases:
        ds, gt = _load(name), _load(name).ground_truth
        res = [np.linalg.norm(e.measurement.localCoordinates(gt[e.source].between(gt[e.target])))
               for e in ds.loop_closures]
        assert np.median(res) < tol, name
        first = min(gt)
        assert np.abs(gt[first].localCoordinates(ds.initial[first])).max() < 1e-9, name


def test_bicocca_stamps_and_timing(data_dir: Path) -> None:
    t0 = time.perf_counter()
    ds = load("bicocca/0.500")
    assert time.perf_counter() - t0 < 5.0
    assert len(ds.stamps) == 8358 and ds.dim == 2
    stamps = np.array([ds.stamps[k] for k in range(8358)])
    assert np.all(np.diff(stamps) > 0)
    t0 = time.perf_counter()
    load("city10000")
    assert time.perf_counter() - t0 < 5.0


def test_bovisa_association_reproduces(data_dir: Path) -> None:
    for name, (slope, intercept) in bovisa_association.ASSOCIATION.items():
        graph_file, gt_file = bovisa_association.FILES[name]
        graph = readers.read_g2o(data_dir / graph_file)
        gt = readers.read_g2o_vertices(data_dir / gt_file)
        fit = bovisa_association.fit_linear(bovisa_association.local_offsets(graph, gt))
        assert abs(fit[0] - slope) < 1e-4 and abs(fit[1] - intercept) < 0.05
        linear = bovisa_association.heading_rms(graph, gt, slope, intercept)
        assert linear < bovisa_association.heading_rms(graph, gt, 10.0, 8.0)


def test_sphere2500_ground_truth_frame(data_dir: Path) -> None:
    ds = _load("sphere2500")
    gt = ds.ground_truth
    assert sorted(gt) == list(range(2500))
    assert gt[0].equals(gtsam.Pose3(), 1e-12) and ds.initial[0].equals(gtsam.Pose3(), 1e-12)
    gt_edges = readers.read_edge_list(data_dir / catalogue.entry("sphere2500").files[0][1])
    assert {(e.source, e.target) for e in gt_edges} == {(e.source, e.target) for e in ds.edges}


# --------------------------------------------------------------------------------------------
# directions and initial guesses


def test_rrr_and_ring_loop_closures_are_newer_first(data_dir: Path) -> None:
    for rel in RRR_GRAPHS + ["ring/vertigo/originalDataset/ring.g2o",
                             "ringCity/vertigo/originalDataset/ringCity.g2o"]:
        ds, _ = _read(str(data_dir / rel))
        assert ds.loop_closures, rel
        backward = [e for e in ds.loop_closures if e.source < e.target]
        self_loops = [e for e in ds.loop_closures if e.source == e.target]
        assert not backward, rel
        # NewCollege's first 9 loop closures are self-loops 1 -> 1 (kept, as in the file)
        assert len(self_loops) == (9 if "NewCollege" in rel else 0), rel
    # ... and stay in file order, including the last line (RRR files have no final newline)
    path = data_dir / "bicocca/rrr/B25b_0.000.g2o"
    raw = [tuple(map(int, line.split()[1:3])) for line in open(path) if line.startswith("EDGE")]
    assert [(e.source, e.target) for e in _read(str(path))[0].edges] == raw


def test_manhattan_olson_initial_is_chained_odometry(data_dir: Path) -> None:
    ds = _load("manhattan")
    chained = readers.chain_odometry(ds.edges)
    assert len(chained) == 3500
    err = max(np.abs(ds.initial[k].localCoordinates(chained[k])).max() for k in chained)
    assert err < 1e-3  # print precision of the file (measured 7e-5)
    other = _load("manhattan_g2o")  # the other ordering has a different initial guess
    assert max(np.hypot(other.initial[k].x() - chained[k].x(),
                        other.initial[k].y() - chained[k].y()) for k in chained) > 1.0


def test_isam_real_files_information(data_dir: Path) -> None:
    m = readers.read_isam(data_dir / "manhattan/isam/manhattanOlson3500.txt")
    assert np.allclose(m.edges[0].information, 2000.0 * np.eye(3))  # 44.72135955^2
    c = readers.read_isam(data_dir / "city10000/isam/city10000.txt")
    assert np.allclose(c.edges[0].information, np.diag([2500.0, 2500.0, 10000.0]))


# --------------------------------------------------------------------------------------------
# catalogue


def test_every_graph_of_sources_is_catalogued() -> None:
    """Every graph file SOURCES.md counts is loadable by name (no data needed: the catalogue
    against the table above)."""
    graphs = {rel for rel in SOURCES_COUNTS if not _is_ground_truth(rel)}
    catalogued = {catalogue.entry(n).graph for n in available()}
    assert graphs == catalogued
    assert catalogue.canonical_name("mit_killian") == "mit"
    assert catalogue.canonical_name("CSAIL/sesync") == "csail"


@pytest.mark.parametrize("name,rel,pairs", [
    ("csail", "csail/sesync/CSAIL.g2o", 127), ("mit", "mit_killian/sesync/MIT.g2o", 20),
])
def test_real_sets_without_ground_truth_load_by_name(name: str, rel: str, pairs: int) -> None:
    """SE-Sync's CSAIL and MIT Killian Court: real 2D data, no ground truth (as Intel)."""
    ds = _load(name)
    vertices, odometry, loops = SOURCES_COUNTS[rel]
    assert ds.dim == 2 and ds.num_poses == len(ds.initial) == vertices
    assert (len(ds.odometry), len(ds.loop_closures)) == (odometry, loops)
    assert len({(e.older, e.newer) for e in ds.loop_closures}) == pairs
    assert not ds.ground_truth and ds.ground_truth_in_graph_frame is False


def test_catalogue_names(data_dir: Path) -> None:
    names = available()
    assert {"manhattan", "manhattan_g2o", "city10000", "ring", "ringcity", "bovisa04",
            "bovisa06", "sphere2500", "intel", "intel/sesync", "csail", "mit", "garage", "sphere400",
            "torus", "ais2klinik", "cubicle", "newcollege", "grid3D_small",
            "sphere_bignoise"} <= set(names)
    assert sum(n.startswith("bicocca/") for n in names) == 41
    assert set(available(present_only=True)) == set(names)
    assert catalogue.canonical_name("bicocca/B25b_0.000") == "bicocca/0.000"
    assert catalogue.canonical_name("RingCity") == "ringcity"
    ds = load("intel/sesync")
    assert ds.num_poses == 1728
    with pytest.raises(catalogue.UnknownDataset, match="unknown dataset name"):
        load("no_such_set")


def test_missing_dataset_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(DatasetNotFound) as err:
        load("manhattan", data_dir=tmp_path)
    msg = str(err.value)
    assert isinstance(err.value, FileNotFoundError)
    assert str(tmp_path / "manhattan/vertigo/originalDataset/Olson/manhattanOlson3500.g2o") in msg
    assert "manhattanOlson3500_nodes_groundTruth.dat" in msg
    missing_dir = tmp_path / "nowhere"
    monkeypatch.setenv(catalogue.ENV_VAR, str(missing_dir))
    with pytest.raises(DatasetNotFound, match="nowhere") as err:
        load("city10000")
    assert catalogue.ENV_VAR in str(err.value)
    monkeypatch.delenv(catalogue.ENV_VAR)
    with pytest.raises(DatasetNotFound, match="graph file not found"):
        load_file(tmp_path / "absent.g2o")


def test_env_var_selects_data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "ring/vertigo/originalDataset").mkdir(parents=True)
    (tmp_path / "ring/vertigo/groundTruth").mkdir(parents=True)
    (tmp_path / "ring/vertigo/originalDataset/ring.g2o").write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1")
    (tmp_path / "ring/vertigo/groundTruth/poses.txt").write_text("0 0 0 0\n1 1 0 0\n")
    monkeypatch.setenv(catalogue.ENV_VAR, str(tmp_path))
    assert catalogue.resolve_data_dir(None) == tmp_path.resolve()
    ds = load("ring")
    assert len(ds.edges) == 1 and len(ds.ground_truth) == 2


def test_load_file_with_ground_truth(data_dir: Path) -> None:
    ds = load_file(data_dir / "ring/vertigo/originalDataset/ring.g2o",
                   ground_truth=data_dir / "ring/vertigo/groundTruth/poses.txt")
    assert len(ds.ground_truth) == 434
    gt_graph = readers.read_ground_truth(data_dir / "ring/vertigo/groundTruth/ring.g2o")
    assert all(ds.ground_truth[k].equals(gt_graph[k], 1e-5) for k in gt_graph)


# --------------------------------------------------------------------------------------------
# format details on tiny files


def test_toro_round_trip(tmp_path: Path) -> None:
    # information over (x, y, theta): [[11, 1, 2], [1, 22, 3], [2, 3, 33]]
    toro = tmp_path / "tiny.graph"
    toro.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 2 7.0\n"
                    "EDGE2 0 1 1 2 7.0 11 1 22 33 2 3\n"   # xx xy yy tt xt yt
                    "EDGE2 1 0 -1 0 -0.5 5 0 6 7 0 0\n")
    expected = np.array([[11.0, 1, 2], [1, 22, 3], [2, 3, 33]])
    ds = readers.read_graph(toro)
    assert readers.detect_format(toro) == "toro"
    assert np.array_equal(ds.edges[0].information, expected)
    assert ds.edges[0].measurement.theta() == pytest.approx(7.0 - 2 * math.pi)  # wrapped
    assert ds.initial[1].theta() == pytest.approx(7.0 - 2 * math.pi)
    assert [e.kind for e in ds.edges] == [EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE]
    # the same edge in g2o order (xx xy xt yy yt tt) gives the same matrix
    g2o = tmp_path / "tiny.g2o"
    g2o.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 2 7.0 11 1 2 22 3 33\n")
    assert np.allclose(readers.read_graph(g2o).edges[0].information, expected)
    # write and read back
    again = tmp_path / "again.graph"
    readers.write_toro(ds, again)
    back = readers.read_toro(again)
    for a, b in zip(ds.edges, back.edges):
        assert (a.source, a.target) == (b.source, b.target)
        assert a.measurement.equals(b.measurement, 1e-12)
        assert np.array_equal(a.information, b.information)
    assert "EDGE2 0 1" in again.read_text() and " 11.0 1.0 22.0 33.0 2.0 3.0" in again.read_text()


def test_isam_square_root_information(tmp_path: Path) -> None:
    r2 = np.array([[3.0, 1.0, 0.5], [0.0, 2.0, 0.25], [0.0, 0.0, 4.0]])
    r6 = np.triu(np.arange(1.0, 37.0).reshape(6, 6)) + 10 * np.eye(6)
    up2 = " ".join(str(v) for v in r2[np.triu_indices(3)])
    up6 = " ".join(str(v) for v in r6[np.triu_indices(6)])
    path = tmp_path / "tiny.txt"
    path.write_text(f"EDGE2 0 1 1.0 0.0 0.0 {up2}\nODOMETRY 1 2 1.0 0.0 0.3 {up2}\n")
    assert readers.detect_format(path) == "isam"
    ds = readers.read_graph(path)
    omega = r2.T @ r2
    assert np.allclose(ds.edges[0].information, omega)  # theta = 0: Omega = R^T R exactly
    j = np.eye(3)
    j[:2, :2] = [[math.cos(0.3), -math.sin(0.3)], [math.sin(0.3), math.cos(0.3)]]
    assert np.allclose(ds.edges[1].information, j.T @ omega @ j)  # iSAM error frame -> GTSAM
    assert ds.initial[2].x() == pytest.approx(2.0)
    # 3D: identity rotation -> only the (x,y,z,r,p,y) -> (r,p,y,x,y,z) permutation
    path3 = tmp_path / "tiny3.txt"
    path3.write_text(f"EDGE3 0 1 1 2 3 0 0 0 {up6}\nEDGE3 1 2 0 0 0 0.1 0.2 0.3 {up6}\n")
    ds3 = readers.read_graph(path3)
    assert np.allclose(ds3.edges[0].information, ros_to_gtsam_order(r6.T @ r6))
    rot = ds3.edges[1].measurement.rotation()
    assert rot.equals(gtsam.Rot3.Ypr(0.3, 0.2, 0.1), 1e-12)
    assert (rot.roll(), rot.pitch(), rot.yaw()) == pytest.approx((0.1, 0.2, 0.3))
    assert is_positive_definite(ds3.edges[1].information)


def test_g2o_3d_information_order(tmp_path: Path) -> None:
    upper = np.arange(1.0, 22.0)
    m = np.zeros((6, 6))
    m[np.triu_indices(6)] = upper
    m = m + np.triu(m, 1).T + 100 * np.eye(6)  # g2o order (x, y, z, qx, qy, qz)
    vals = " ".join(str(v) for v in m[np.triu_indices(6)])
    path = tmp_path / "tiny3.g2o"
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                    f"EDGE_SE3:QUAT 0 1 1 2 3 0 0 0.2 0.98 {vals}\n"
                    f"EDGE_SE3:QUAT 0 1 1 2 3 0 0 0.2 0.98 {vals}\n")
    ds = readers.read_graph(path)
    assert len(ds.edges) == 2  # duplicates kept
    assert np.allclose(ds.edges[0].information, ros_to_gtsam_order(m))
    r = ds.edges[0].measurement.rotation().matrix()
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)  # quaternion normalised


def test_unsupported_g2o_tags_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "switch.g2o"
    path.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SWITCH 2 1\n"
                    "EDGE_SE2_SWITCHABLE 0 1 2 1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(ValueError, match="unsupported"):
        readers.read_graph(path)


def test_edges_without_vertices_get_chained_initial(tmp_path: Path) -> None:
    path = tmp_path / "novertex.g2o"
    path.write_text("EDGE_SE2 0 1 1 0 1.5707963 1 0 0 1 0 1\nEDGE_SE2 1 2 1 0 0 1 0 0 1 0 1\n"
                    "EDGE_SE2 2 0 0 0 0 1 0 0 1 0 1\n")
    ds = readers.read_graph(path)
    assert ds.initial[2].x() == pytest.approx(1.0) and ds.initial[2].y() == pytest.approx(1.0)


def _evaluate_with_a_gap(tmp_path: Path, capsys, loops) -> tuple:
    """`evaluate --mode gauss` on six keyframes 1 m apart whose odometry misses 2 -> 3, with the
    exact loop closures ``loops`` (older, newer) in file order: its JSON row and stderr."""
    from robust_backend.tools import evaluate

    info = "100 0 0 100 0 100"
    lines = [f"VERTEX_SE2 {i} {float(i)} 0 0" for i in range(6)]
    lines += [f"EDGE_SE2 {i} {i + 1} 1 0 0 {info}" for i in (0, 1, 3, 4)]  # no 2 -> 3
    lines += [f"EDGE_SE2 {a} {b} {b - a} 0 0 {info}" for a, b in loops]
    graph = tmp_path / "gap.g2o"
    graph.write_text("\n".join(lines) + "\n")
    out_json = tmp_path / "out.jsonl"
    assert evaluate.main(["--dataset", str(graph), "--mode", "gauss", "--json", str(out_json)]) == 0
    return json.loads(out_json.read_text()), capsys.readouterr().err


def test_evaluate_says_it_bridged_a_gap_in_the_odometry(tmp_path: Path, capsys) -> None:
    """A graph file whose odometry has a gap (as SE-Sync's ais2klinik, 7289 -> 7290 missing): bridged
    as the live node bridges it (core.gaps: a step the map does not know), so the keyframes after it
    are in the graph, placed by the loop closure across it; evaluate says so (until session 21 they
    were refused: "3 edges refused (future_keyframe 3)")."""
    row, err = _evaluate_with_a_gap(tmp_path, capsys, [(0, 5), (0, 2)])
    assert "evaluate: gap/gauss: 1 odometry gap(s) bridged by a step the map does not know (2->3)" in err, err
    assert "refused" not in err, err
    assert row["poses"] == 6


def test_a_loop_closure_onto_the_first_keyframe_after_a_gap_waits_for_the_bridge(tmp_path: Path, capsys) -> None:
    """Delivered at its newer keyframe, a loop closure onto the keyframe right after an odometry gap
    (1 -> 3 where 2 -> 3 is missing) comes before the odometry 3 -> 4 whose bridge makes keyframe 3;
    the live node holds it until the keyframe exists, and so does the offline run (SE-Sync's cubicle
    refused 1178 such as future_keyframe until session 29)."""
    row, err = _evaluate_with_a_gap(tmp_path, capsys, [(1, 3), (0, 5)])
    assert "refused" not in err, err
    assert row["poses"] == 6 and row["accepted"] == 2, row
