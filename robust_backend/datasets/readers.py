"""Readers for every pose-graph and ground-truth format under ``shared/datasets`` (FORMATS.md).

Every graph reader returns a :class:`Dataset` whose edges are in file order, keep the file's
direction (RRR / Ring loop closures are newer-first, ``source > target``; they are *not*
flipped), carry ``kind = classify(source, target)`` and ``stamp = 0.0``, and whose information
matrices are in GTSAM tangent order (Pose2: x, y, theta; Pose3: rx, ry, rz, x, y, z).
Ground-truth readers return ``{pose id: gtsam.Pose2 | gtsam.Pose3}``.

Why ``gtsam.readG2o`` for g2o files, and what we add around it (checked with gtsam 4.3 on
every g2o file here): it keeps every edge, in file order, including repeated edges on the same
pose pair (Manhattan 5598 = 5598 lines, cubicle 16869, City10000 20687), reads files without a
final newline (RRR), normalises quaternions, and reorders the 3D information from g2o's
translation-first to GTSAM's rotation-first order (a full 6x6 permutation, cross blocks
included). It is not enough on its own because it (a) silently skips tags it does not know
(e.g. Vertigo's ``EDGE_SE2_SWITCHABLE``), which would drop edges without a word, and (b)
invents values for ids that have no ``VERTEX`` line. So :func:`read_g2o` first scans the tags
and the vertex ids, refuses files with other edge tags, checks the factor count against the
line count, and takes ``initial`` only from real ``VERTEX`` lines (missing ones are filled by
:func:`compose_initial`). TORO and iSAM text need their own parsers: gtsam reads ``EDGE2``
with g2o's information order, which is wrong for both.

Edges are passed through as the files have them, oddities included: cubicle repeats 3901
``i -> i+1`` edges (all ODOMETRY by ``classify``) and has 400 backward ``i+1 -> i`` edges
(LOOP_CLOSURE), which the robot stream makes one chain of (``stream.chain_edges``); NewCollege
has 9 self-loops ``1 -> 1`` (LOOP_CLOSURE, source == target) that a factor graph should skip.
"""
from __future__ import annotations

import gzip
import io
import math
import os
import shutil
import tempfile
from collections import Counter
from typing import Dict, List, Optional, Sequence, Tuple, Union

import gtsam
import numpy as np

from ..core.edges import Edge, Pose, wrap_angle
from .base import Dataset, classify

PathLike = Union[str, os.PathLike]
GroundTruth = Dict[int, Pose]

G2O_2D_TAGS = {"VERTEX_SE2", "EDGE_SE2"}
G2O_3D_TAGS = {"VERTEX_SE3:QUAT", "EDGE_SE3:QUAT"}
TORO_TAGS = {"VERTEX2", "EDGE2"}
ISAM_TAGS = {"EDGE2", "ODOMETRY", "EDGE3"}


# --------------------------------------------------------------------------------------------
# small helpers


def _open_text(path: PathLike) -> io.TextIOBase:
    """Open plain or ``.gz`` text (SOURCES.md allows gzip-compressed copies)."""
    path = str(path)
    if path.endswith(".gz"):
        return io.TextIOWrapper(gzip.open(path, "rb"))
    return open(path, "r")


def _records(path: PathLike) -> List[List[str]]:
    """Non-empty, non-comment lines split on whitespace (trailing blanks / no final newline ok)."""
    with _open_text(path) as fh:
        out = []
        for line in fh:
            parts = line.split()
            if parts and not parts[0].startswith("#"):
                out.append(parts)
        return out


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _pose2(x: float, y: float, theta: float) -> gtsam.Pose2:
    return gtsam.Pose2(float(x), float(y), wrap_angle(float(theta)))


def _rot2(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _upper_to_symmetric(values: Sequence[float], n: int) -> np.ndarray:
    """Row-major upper triangle (n(n+1)/2 numbers) -> full symmetric n x n matrix."""
    m = np.zeros((n, n))
    m[np.triu_indices(n)] = np.asarray(values, dtype=float)
    return m + np.triu(m, 1).T


def _upper_to_triangular(values: Sequence[float], n: int) -> np.ndarray:
    """Row-major upper triangle -> upper-triangular matrix (iSAM's square-root information R)."""
    m = np.zeros((n, n))
    m[np.triu_indices(n)] = np.asarray(values, dtype=float)
    return m


def _finish(name: str, dim: int, edges: List[Edge], initial: Optional[Dict[int, Pose]]) -> Dataset:
    return Dataset(name=name, dim=dim, edges=edges, initial=initial)


def _default_name(path: PathLike) -> str:
    base = os.path.basename(str(path))
    for suffix in (".gz", ".g2o", ".txt", ".graph", ".dat"):
        if base.endswith(suffix):
            base = base[: -len(suffix)]
    return base


# --------------------------------------------------------------------------------------------
# initial guesses and chaining


def compose_initial(
    edges: Sequence[Edge], known: Optional[Dict[int, Pose]] = None
) -> Dict[int, Pose]:
    """Initial guess built incrementally from the measurements, as a robot would.

    Edges are visited in file order; an edge with one known end places the other end
    (``target = source * z`` or ``source = target * z^-1``); passes repeat until nothing changes.
    The first pose of every unreached component is put at the identity. For all files here
    (odometry first or time-ordered) this is exactly chained odometry.
    """
    poses: Dict[int, Pose] = dict(known or {})
    if not edges:
        return poses
    dim = edges[0].dim
    ident = gtsam.Pose2() if dim == 2 else gtsam.Pose3()
    pending = list(edges)
    while pending:
        if not poses:
            poses[min(min(e.source, e.target) for e in pending)] = ident
        rest = []
        for e in pending:
            s_known, t_known = e.source in poses, e.target in poses
            if s_known and not t_known:
                poses[e.target] = poses[e.source].compose(e.measurement)
            elif t_known and not s_known:
                poses[e.source] = poses[e.target].compose(e.measurement.inverse())
            elif not s_known and not t_known:
                rest.append(e)
        if len(rest) == len(pending):  # disconnected: seed the next component
            poses[min(min(e.source, e.target) for e in rest)] = ident
        pending = rest
    return poses


def chain_odometry(edges: Sequence[Edge], start: Optional[Pose] = None) -> Dict[int, Pose]:
    """Poses from the first ``i -> i+1`` edge of every consecutive pair, from the lowest id.

    Used for ground truth given as noise-free edge lists (iSAM / Vertigo). Stops at the first
    gap in the chain (none of the GT files has one).
    """
    step: Dict[int, Pose] = {}
    for e in edges:
        if e.target == e.source + 1 and e.source not in step:
            step[e.source] = e.measurement
    if not step:
        return {}
    first = min(step)
    if start is None:
        start = gtsam.Pose2() if isinstance(step[first], gtsam.Pose2) else gtsam.Pose3()
    poses: Dict[int, Pose] = {first: start}
    k = first
    while k in step:
        poses[k + 1] = poses[k].compose(step[k])
        k += 1
    return poses


# --------------------------------------------------------------------------------------------
# format detection


def scan_tags(path: PathLike) -> Counter:
    """Count of the first token of every line; untagged numeric lines count as ``<numeric>``."""
    tags: Counter = Counter()
    with _open_text(path) as fh:
        for line in fh:
            parts = line.split(None, 1)
            if not parts:
                continue
            tag = parts[0]
            tags["<numeric>" if _is_number(tag) else tag] += 1
    return tags


def detect_format(path: PathLike) -> str:
    """``g2o2d`` | ``g2o3d`` | ``toro`` | ``isam`` from the tags of the file.

    ``EDGE2`` is both TORO and iSAM (with different information meanings, FORMATS.md §5/§6):
    a file with ``VERTEX2`` lines is TORO, one without vertex lines is iSAM (iSAM files never
    have vertices). Pass ``fmt=`` to :func:`read_graph` to override.
    """
    tags = scan_tags(path)
    if tags.keys() & G2O_2D_TAGS and tags.keys() & G2O_3D_TAGS:
        raise ValueError(f"{path}: mixes 2D and 3D g2o tags")
    if tags.keys() & G2O_2D_TAGS:
        return "g2o2d"
    if tags.keys() & G2O_3D_TAGS:
        return "g2o3d"
    if "VERTEX2" in tags:
        return "toro"
    if tags.keys() & ISAM_TAGS:
        return "isam"
    raise ValueError(f"{path}: no g2o / TORO / iSAM pose-graph tags found ({dict(tags)})")


# --------------------------------------------------------------------------------------------
# g2o


def read_g2o(path: PathLike, name: Optional[str] = None) -> Dataset:
    """g2o 2D (``VERTEX_SE2``/``EDGE_SE2``) or 3D (``VERTEX_SE3:QUAT``/``EDGE_SE3:QUAT``).

    Edges come from ``gtsam.readG2o`` (see the module docstring for why that is safe and what
    is checked around it); 3D information is already permuted to GTSAM order by gtsam.
    """
    path = str(path)
    name = name or _default_name(path)
    tags = Counter()
    vertex_ids: List[int] = []
    with _open_text(path) as fh:
        for line in fh:
            parts = line.split(None, 2)
            if not parts:
                continue
            tags[parts[0]] += 1
            if parts[0].startswith("VERTEX"):
                vertex_ids.append(int(parts[1]))
    is3d = bool(tags.keys() & G2O_3D_TAGS)
    if is3d and tags.keys() & G2O_2D_TAGS:
        raise ValueError(f"{path}: mixes 2D and 3D g2o tags")
    edge_tag, vertex_tag = (("EDGE_SE3:QUAT", "VERTEX_SE3:QUAT") if is3d
                            else ("EDGE_SE2", "VERTEX_SE2"))
    other = sorted(t for t in tags if (t.startswith("EDGE") and t != edge_tag)
                   or (t.startswith("VERTEX") and t != vertex_tag))
    if other:
        raise ValueError(
            f"{path}: unsupported g2o tags {other} (only {vertex_tag}/{edge_tag}); "
            "gtsam.readG2o would silently drop them")

    if path.endswith(".gz"):  # readG2o wants a plain file
        with tempfile.NamedTemporaryFile("wb", suffix=".g2o", delete=False) as tmp, \
                gzip.open(path, "rb") as src:
            shutil.copyfileobj(src, tmp)
        try:
            graph, values = gtsam.readG2o(tmp.name, is3d)
        finally:
            os.unlink(tmp.name)
    else:
        graph, values = gtsam.readG2o(path, is3d)
    if graph.size() != tags[edge_tag]:
        raise RuntimeError(f"{path}: gtsam.readG2o returned {graph.size()} factors for "
                           f"{tags[edge_tag]} {edge_tag} lines")

    edges: List[Edge] = []
    for k in range(graph.size()):
        factor = graph.at(k)
        keys = factor.keys()
        source, target = int(keys[0]), int(keys[1])
        z = factor.measured()
        if not is3d:
            z = gtsam.Pose2(z.x(), z.y(), wrap_angle(z.theta()))
        r = factor.noiseModel().R()
        info = r.T @ r
        info = 0.5 * (info + info.T)
        edges.append(Edge(source, target, z, info, classify(source, target), 0.0))

    get = values.atPose3 if is3d else values.atPose2
    initial: Dict[int, Pose] = {}
    for vid in vertex_ids:
        p = get(vid)
        initial[vid] = p if is3d else gtsam.Pose2(p.x(), p.y(), wrap_angle(p.theta()))
    if not initial or any(e.source not in initial or e.target not in initial for e in edges):
        initial = compose_initial(edges, known=initial)
    return _finish(name, 3 if is3d else 2, edges, initial)


def read_g2o_vertices(path: PathLike) -> GroundTruth:
    """Only the ``VERTEX_*`` poses of a g2o file (used for g2o ground-truth files)."""
    poses: GroundTruth = {}
    for rec in _records(path):
        if rec[0] == "VERTEX_SE2":
            poses[int(rec[1])] = _pose2(*map(float, rec[2:5]))
        elif rec[0] == "VERTEX_SE3:QUAT":
            x, y, z, qx, qy, qz, qw = map(float, rec[2:9])
            q = np.array([qw, qx, qy, qz])
            q /= np.linalg.norm(q)
            poses[int(rec[1])] = gtsam.Pose3(gtsam.Rot3.Quaternion(*q), gtsam.Point3(x, y, z))
    return poses


# --------------------------------------------------------------------------------------------
# TORO


def toro_information(values: Sequence[float]) -> np.ndarray:
    """TORO's ``Ixx Ixy Iyy Itt Ixt Iyt`` -> 3x3 information over (x, y, theta)."""
    xx, xy, yy, tt, xt, yt = map(float, values)
    return np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])


def read_toro(path: PathLike, name: Optional[str] = None) -> Dataset:
    """TORO 2D (``VERTEX2``/``EDGE2``), information order xx, xy, yy, tt, xt, yt."""
    name = name or _default_name(path)
    edges: List[Edge] = []
    initial: Dict[int, Pose] = {}
    for rec in _records(path):
        tag = rec[0]
        if tag in ("VERTEX2", "VERTEX"):
            initial[int(rec[1])] = _pose2(*map(float, rec[2:5]))
        elif tag in ("EDGE2", "EDGE"):
            s, t = int(rec[1]), int(rec[2])
            z = _pose2(*map(float, rec[3:6]))
            edges.append(Edge(s, t, z, toro_information(rec[6:12]), classify(s, t), 0.0))
    if not initial or any(e.source not in initial or e.target not in initial for e in edges):
        initial = compose_initial(edges, known=initial)
    return _finish(name, 2, edges, initial)


def write_toro(dataset: Dataset, path: PathLike) -> None:
    """Write a 2D dataset as TORO text (inverse of :func:`read_toro`), for round trips/tests."""
    if dataset.dim != 2:
        raise ValueError("TORO output is 2D only")
    with open(path, "w") as fh:
        for vid, p in sorted((dataset.initial or {}).items()):
            fh.write(f"VERTEX2 {vid} {p.x()!r} {p.y()!r} {p.theta()!r}\n")
        for e in dataset.edges:
            z, m = e.measurement, e.information
            info = (m[0, 0], m[0, 1], m[1, 1], m[2, 2], m[0, 2], m[1, 2])
            fh.write(f"EDGE2 {e.source} {e.target} {z.x()!r} {z.y()!r} {z.theta()!r} "
                     + " ".join(repr(float(v)) for v in info) + "\n")


# --------------------------------------------------------------------------------------------
# iSAM


def isam_information_2d(sqrt_upper: Sequence[float], theta: float) -> np.ndarray:
    """iSAM ``s11 s12 s13 s22 s23 s33`` (upper-triangular R, Omega = R^T R) -> GTSAM information.

    iSAM's Pose2 error is ``vector(p1.ominus(p2)) - vector(z)``: the translation part is in the
    frame of the source pose, whereas GTSAM's (and g2o's) is in the frame of the measurement.
    To first order e_isam = J xi with J = blockdiag(Rot(theta_z), 1), so the information GTSAM
    needs is J^T Omega J. For the isotropic translation blocks of all iSAM files here this
    equals Omega itself.
    """
    r = _upper_to_triangular(sqrt_upper, 3)
    omega = r.T @ r
    j = np.eye(3)
    j[:2, :2] = _rot2(theta)
    out = j.T @ omega @ j
    return 0.5 * (out + out.T)


def _euler_rate_inverse(roll: float, pitch: float) -> np.ndarray:
    """d(roll, pitch, yaw) = E^-1 xi for R(rpy) Exp(xi), with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    e = np.array([[1.0, 0.0, -sp], [0.0, cr, sr * cp], [0.0, -sr, cr * cp]])
    return np.linalg.inv(e)


def isam_information_3d(sqrt_upper: Optional[Sequence[float]], z: gtsam.Pose3) -> np.ndarray:
    """iSAM EDGE3 square-root information over (x, y, z, roll, pitch, yaw) -> GTSAM order.

    Omega_file = R^T R. iSAM's error is (t_pred - t_z, rpy_pred - rpy_z) with the translation in
    the source frame; GTSAM's is xi = Log(z^-1 pred) ordered (rot, trans). To first order
    e_isam = J xi with J = [[0, R_z], [E^-1, 0]] (E maps Euler rates to body rates at z), so the
    GTSAM information is J^T Omega_file J (a pure reorder when z is the identity).
    """
    if sqrt_upper is None:
        omega = np.eye(6)  # iSAM's own default for EDGE3 without a matrix
    else:
        r = _upper_to_triangular(sqrt_upper, 6)
        omega = r.T @ r
    rot = z.rotation()
    j = np.zeros((6, 6))
    j[0:3, 3:6] = rot.matrix()
    j[3:6, 0:3] = _euler_rate_inverse(rot.roll(), rot.pitch())
    out = j.T @ omega @ j
    return 0.5 * (out + out.T)


def isam_pose3(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> gtsam.Pose3:
    """iSAM's EDGE3 measurement: R = Rz(yaw) Ry(pitch) Rx(roll) (FORMATS.md §6, checked)."""
    return gtsam.Pose3(gtsam.Rot3.Ypr(wrap_angle(yaw), wrap_angle(pitch), wrap_angle(roll)),
                       gtsam.Point3(x, y, z))


def read_isam(path: PathLike, name: Optional[str] = None) -> Dataset:
    """iSAM 1 text: ``EDGE2``/``ODOMETRY`` (2D) and ``EDGE3`` (3D); square-root information.

    No vertex lines: ``initial`` is built incrementally from the measurements
    (:func:`compose_initial`). Edges keep the file's direction (iSAM's own loader flips 3D
    edges so that the smaller id comes first; we do not).
    """
    name = name or _default_name(path)
    edges: List[Edge] = []
    dims = set()
    for rec in _records(path):
        tag = rec[0]
        if tag in ("EDGE2", "ODOMETRY"):
            dims.add(2)
            s, t = int(rec[1]), int(rec[2])
            x, y, th = map(float, rec[3:6])
            z = _pose2(x, y, th)
            if len(rec) < 12:
                raise ValueError(f"{path}: {tag} line with {len(rec)} fields: {' '.join(rec)}")
            info = isam_information_2d(rec[6:12], z.theta())
            edges.append(Edge(s, t, z, info, classify(s, t), 0.0))
        elif tag == "EDGE3":
            dims.add(3)
            s, t = int(rec[1]), int(rec[2])
            z = isam_pose3(*map(float, rec[3:9]))
            sqrt_upper = rec[9:30] if len(rec) >= 30 else None
            edges.append(Edge(s, t, z, isam_information_3d(sqrt_upper, z), classify(s, t), 0.0))
        elif tag[0].isalpha():
            raise ValueError(f"{path}: unsupported iSAM record {tag!r}")
    if len(dims) != 1:
        raise ValueError(f"{path}: expected one of 2D/3D iSAM records, found dims {sorted(dims)}")
    return _finish(name, dims.pop(), edges, compose_initial(edges))


# --------------------------------------------------------------------------------------------
# any graph file


def read_graph(path: PathLike, name: Optional[str] = None, fmt: Optional[str] = None) -> Dataset:
    """Read a g2o / TORO / iSAM graph; the format comes from its tags unless ``fmt`` is given."""
    fmt = fmt or detect_format(path)
    if fmt in ("g2o", "g2o2d", "g2o3d"):
        return read_g2o(path, name)
    if fmt == "toro":
        return read_toro(path, name)
    if fmt == "isam":
        return read_isam(path, name)
    raise ValueError(f"unknown format {fmt!r}")


# --------------------------------------------------------------------------------------------
# ground truth


def read_node_list(path: PathLike) -> GroundTruth:
    """Vertigo node list: one ``x y theta`` per line, line k (0-based) = pose k (Manhattan)."""
    data = np.loadtxt(str(path), ndmin=2)
    return {k: _pose2(*row[:3]) for k, row in enumerate(data)}


def read_pose_file(path: PathLike) -> GroundTruth:
    """``id x y theta`` per line (Ring/RingCity ``poses.txt``, City10000 derived poses)."""
    data = np.loadtxt(str(path), ndmin=2)
    return {int(row[0]): _pose2(*row[1:4]) for row in data}


def read_edge_list(path: PathLike) -> List[Edge]:
    """Edges of a noise-free edge list, tagged (iSAM/g2o/TORO) or untagged Vertigo lines.

    Untagged lines are ``id1 id2 dx dy dtheta`` followed by either a g2o upper-triangle
    information (6 numbers, Ring/RingCity ``edges.txt``) or a full 3x3 covariance (9 numbers,
    Manhattan ``*_edges_groundTruth.dat``), told apart by the count.
    """
    recs = _records(path)
    if recs and not _is_number(recs[0][0]):
        return read_graph(path).edges
    edges: List[Edge] = []
    for rec in recs:
        s, t = int(float(rec[0])), int(float(rec[1]))
        z = _pose2(*map(float, rec[2:5]))
        rest = list(map(float, rec[5:]))
        if len(rest) == 9:
            info = np.linalg.inv(np.array(rest).reshape(3, 3))
        elif len(rest) == 6:
            info = _upper_to_symmetric(rest, 3)
        else:
            info = np.eye(3)
        edges.append(Edge(s, t, z, info, classify(s, t), 0.0))
    return edges


def read_edge_list_ground_truth(path: PathLike) -> GroundTruth:
    """Ground-truth poses by chaining the odometry of a noise-free edge list (from identity)."""
    return chain_odometry(read_edge_list(path))


def read_ground_truth(path: PathLike) -> GroundTruth:
    """Any ground-truth file here, told apart by its content.

    g2o with vertices -> its vertices; tagged edge lists without vertices (iSAM) -> chained
    odometry; untagged 3 columns -> node list; 4 columns -> ``id x y theta``; longer untagged
    lines -> Vertigo edge list, chained.
    """
    tags = scan_tags(path)
    if tags.keys() & {"VERTEX_SE2", "VERTEX_SE3:QUAT"}:
        return read_g2o_vertices(path)
    if "VERTEX2" in tags:
        return {vid: p for vid, p in read_toro(path).initial.items()}
    if tags.keys() - {"<numeric>"}:
        return read_edge_list_ground_truth(path)
    recs = _records(path)
    width = len(recs[0]) if recs else 0
    if width == 3:
        return read_node_list(path)
    if width == 4:
        return read_pose_file(path)
    return read_edge_list_ground_truth(path)


def read_timestamps(path: PathLike) -> np.ndarray:
    """One UNIX time (s) per line; line k = pose k (``B25b_timestamps.txt``)."""
    return np.loadtxt(str(path), ndmin=1, dtype=float)


def read_stamped_poses(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """``timestamp, x, y, theta`` rows (Bicocca GT CSV) -> (times (n,), xytheta (n, 3))."""
    data = np.loadtxt(str(path), delimiter=",", ndmin=2)
    return data[:, 0].copy(), data[:, 1:4].copy()


def associate_by_timestamp(
    gt_times: np.ndarray, graph_times: np.ndarray, max_dt: float = 0.25
) -> Dict[int, int]:
    """{graph pose index: GT row} matching each GT row to the graph pose nearest in time.

    FORMATS.md §9: for each GT row take the nearest graph pose. Several GT rows can hit the
    same pose (GT gaps, uneven rates); that pose keeps the row closest in time. Rows farther
    than ``max_dt`` from every pose are dropped (none are for Bicocca: max 0.11 s).
    """
    graph_times = np.asarray(graph_times, dtype=float)
    gt_times = np.asarray(gt_times, dtype=float)
    order = np.argsort(graph_times, kind="stable")
    sorted_t = graph_times[order]
    pos = np.clip(np.searchsorted(sorted_t, gt_times), 1, len(sorted_t) - 1)
    left, right = sorted_t[pos - 1], sorted_t[pos]
    pick = np.where(np.abs(gt_times - left) <= np.abs(right - gt_times), pos - 1, pos)
    nearest = order[pick]
    dt = np.abs(graph_times[nearest] - gt_times)
    best: Dict[int, Tuple[float, int]] = {}
    for row, (pose, d) in enumerate(zip(nearest.tolist(), dt.tolist())):
        if d > max_dt:
            continue
        if pose not in best or d < best[pose][0]:
            best[pose] = (d, row)
    return {pose: row for pose, (_, row) in sorted(best.items())}


def read_bicocca_ground_truth(
    gt_csv: PathLike, graph_stamps: PathLike, max_dt: float = 0.25
) -> Tuple[GroundTruth, Dict[int, float]]:
    """Bicocca GPS ground truth matched to graph poses by nearest timestamp (FORMATS.md §9).

    Returns (ground truth {pose id: Pose2}, stamps {pose id: time}); with the RRR files 6486
    distinct poses get a match.
    """
    graph_t = read_timestamps(graph_stamps)
    gt_t, gt_xyt = read_stamped_poses(gt_csv)
    match = associate_by_timestamp(gt_t, graph_t, max_dt)
    gt = {pose: _pose2(*gt_xyt[row]) for pose, row in match.items()}
    stamps = {k: float(t) for k, t in enumerate(graph_t)}
    return gt, stamps


def index_ground_truth(
    gt_poses: GroundTruth, num_graph_poses: int, slope: float, intercept: float
) -> GroundTruth:
    """GT vertex k -> graph pose ``round(slope * k + intercept)`` (Bovisa, no timestamps).

    The linear index model and its measured parameters are in ``bovisa_association.py``; GT
    vertices that land outside ``[0, num_graph_poses)`` are dropped.
    """
    out: GroundTruth = {}
    for k, pose in sorted(gt_poses.items()):
        pid = int(round(slope * k + intercept))
        if 0 <= pid < num_graph_poses and pid not in out:
            out[pid] = pose
    return out


__all__ = [
    "read_g2o", "read_g2o_vertices", "read_toro", "write_toro", "read_isam", "read_graph",
    "detect_format", "scan_tags", "compose_initial", "chain_odometry", "toro_information",
    "isam_information_2d", "isam_information_3d", "isam_pose3", "read_node_list",
    "read_pose_file", "read_edge_list", "read_edge_list_ground_truth", "read_ground_truth",
    "read_timestamps", "read_stamped_poses", "associate_by_timestamp",
    "read_bicocca_ground_truth", "index_ground_truth",
]
