"""Datasets by name: which file is the graph, which is its ground truth, and how they match.

``load("manhattan")`` etc. The data directory is, in this order: the ``data_dir`` argument, the
``ROBUST_BACKEND_DATA`` environment variable, ``<repository root>/../shared/datasets`` (the
repository root is the directory holding ``setup.py``), ``<cwd>/../shared/datasets``.
Names are case-insensitive; alternates of a folder are ``<folder>/<variant>`` (``intel/sesync``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple, Union

import gtsam

from ..core.edges import Pose
from .base import Dataset
from .readers import (
    GroundTruth,
    index_ground_truth,
    read_bicocca_ground_truth,
    read_edge_list_ground_truth,
    read_g2o_vertices,
    read_graph,
    read_ground_truth,
    read_node_list,
    read_pose_file,
)

ENV_VAR = "ROBUST_BACKEND_DATA"


class DatasetNotFound(FileNotFoundError):
    """A dataset (or the data directory) is not where we looked; the message lists the paths."""


class UnknownDataset(DatasetNotFound):
    """The name is not in the catalogue (the message lists the known names)."""


# --------------------------------------------------------------------------------------------
# data directory


def _repository_root() -> Optional[Path]:
    """The directory holding setup.py above this file (None when installed elsewhere)."""
    here = Path(__file__).resolve().parent
    for d in (here, *here.parents):
        if (d / "setup.py").is_file():
            return d
    return None


def candidate_data_dirs(
    data_dir: Optional[Union[str, os.PathLike]] = None,
) -> List[Tuple[Path, str]]:
    """(directory, where the choice came from), in the order :func:`resolve_data_dir` tries them."""
    if data_dir is not None:
        return [(Path(data_dir), "data_dir argument")]
    env = os.environ.get(ENV_VAR)
    if env:
        return [(Path(env), f"${ENV_VAR}")]
    out: List[Tuple[Path, str]] = []
    root = _repository_root()
    if root is not None:
        out.append((root.parent / "shared" / "datasets", "repository default"))
    out.append((Path.cwd() / ".." / "shared" / "datasets", "./../shared/datasets"))
    return out


def resolve_data_dir(data_dir: Optional[Union[str, os.PathLike]] = None) -> Path:
    """First existing candidate directory; an explicit argument or env var is never overridden."""
    tried = candidate_data_dirs(data_dir)
    for path, _ in tried:
        if path.is_dir():
            return path.resolve()
    looked = "; ".join(f"{p} ({why})" for p, why in tried)
    raise DatasetNotFound(
        f"dataset directory not found; looked in: {looked}. "
        f"Pass data_dir=... or set {ENV_VAR}.")


# --------------------------------------------------------------------------------------------
# catalogue entries

GtLoader = Callable[[Dict[str, Path], Dataset], Tuple[GroundTruth, Optional[Dict[int, float]]]]


@dataclass(frozen=True)
class Entry:
    """One loadable name: graph file, extra files (ground truth etc.), how to build the GT."""

    graph: str
    files: Tuple[Tuple[str, str], ...] = ()  # (role, path relative to the data dir)
    ground_truth: Optional[GtLoader] = None
    ground_truth_in_graph_frame: bool = True
    note: str = ""


def _gt(reader: Callable[[Path], GroundTruth]) -> GtLoader:
    return lambda files, _ds: (reader(files["gt"]), None)


def _bicocca_gt(files: Dict[str, Path], _ds: Dataset):
    return read_bicocca_ground_truth(files["gt"], files["stamps"])


def _bovisa_gt(name: str) -> GtLoader:
    def load(files: Dict[str, Path], ds: Dataset):
        from . import bovisa_association  # lazy: keeps `python -m ...bovisa_association` clean

        slope, intercept = bovisa_association.ASSOCIATION[name]
        gt = read_g2o_vertices(files["gt"])
        return index_ground_truth(gt, ds.num_poses, slope, intercept), None
    return load


BICOCCA_VARIANTS: Tuple[str, ...] = tuple(f"{i * 0.025:.3f}" for i in range(41))

_MANHATTAN_GT = ("gt", "manhattan/vertigo/groundTruth/manhattanOlson3500_nodes_groundTruth.dat")
_CITY_GT = ("gt", "city10000/derived/city10000_groundtruth_poses.txt")
_SPHERE_GT = ("gt", "sphere2500/isam/groundtruth/sphere2500_groundtruth.txt")


@lru_cache(maxsize=1)
def _catalogue() -> Dict[str, Entry]:
    """Canonical name -> entry (insertion order is the order :func:`available` lists)."""
    from . import bovisa_association

    c: Dict[str, Entry] = {}
    c["manhattan"] = Entry("manhattan/vertigo/originalDataset/Olson/manhattanOlson3500.g2o",
                           (_MANHATTAN_GT,), _gt(read_node_list), True,
                           "Vertigo Olson ordering (initial = chained odometry)")
    c["manhattan_g2o"] = Entry("manhattan/vertigo/originalDataset/g2o/manhattanOlson3500.g2o",
                               (_MANHATTAN_GT,), _gt(read_node_list), True,
                               "Vertigo g2o ordering (different initial guess)")
    c["manhattan/isam"] = Entry("manhattan/isam/manhattanOlson3500.txt",
                                (_MANHATTAN_GT,), _gt(read_node_list), True, "iSAM time order")
    c["manhattan/sesync"] = Entry("manhattan/sesync/manhattan.g2o",
                                  note="Carlone's M3500 (1954 LC), no vertices")
    c["city10000"] = Entry("city10000/vertigo/originalDataset/city10000.g2o",
                           (_CITY_GT,), _gt(read_pose_file), True)
    c["city10000/isam"] = Entry("city10000/isam/city10000.txt",
                                (_CITY_GT,), _gt(read_pose_file), True)
    c["ring"] = Entry("ring/vertigo/originalDataset/ring.g2o",
                      (("gt", "ring/vertigo/groundTruth/poses.txt"),), _gt(read_pose_file), True)
    c["ringcity"] = Entry("ringCity/vertigo/originalDataset/ringCity.g2o",
                          (("gt", "ringCity/vertigo/groundTruth/poses.txt"),),
                          _gt(read_pose_file), True)
    for v in BICOCCA_VARIANTS:
        c[f"bicocca/{v}"] = Entry(
            f"bicocca/rrr/B25b_{v}.g2o",
            (("gt", "bicocca/rrr/timestamps/Bicocca_2009-02-25b-GT-extended.csv"),
             ("stamps", "bicocca/rrr/timestamps/B25b_timestamps.txt")),
            _bicocca_gt, False, "GPS GT matched by nearest timestamp")
    for run in ("bovisa04", "bovisa06"):
        graph, gt = bovisa_association.FILES[run]
        c[run] = Entry(graph, (("gt", gt),), _bovisa_gt(run), False,
                       "GPS GT by the measured linear index map (bovisa_association.py)")
    c["sphere2500"] = Entry("sphere2500/vertigo/sphere2500.g2o", (_SPHERE_GT,),
                            _gt(read_edge_list_ground_truth), True,
                            "GT = chained noise-free iSAM odometry")
    c["sphere2500/isam"] = Entry("sphere2500/isam/sphere2500.txt", (_SPHERE_GT,),
                                 _gt(read_edge_list_ground_truth), True)
    c["intel"] = Entry("intel/vertigo/intel.g2o", ground_truth_in_graph_frame=False,
                       note="Vertigo preprocessing (943 poses)")
    c["intel/sesync"] = Entry("intel/sesync/intel.g2o", ground_truth_in_graph_frame=False,
                              note="SE-Sync preprocessing (1728 poses)")
    c["csail"] = Entry("csail/sesync/CSAIL.g2o", ground_truth_in_graph_frame=False,
                       note="SE-Sync CSAIL (1045 poses), no vertices (initial = chained odometry)")
    c["mit"] = Entry("mit_killian/sesync/MIT.g2o", ground_truth_in_graph_frame=False,
                     note="SE-Sync MIT Killian Court (808 poses); large rotational drift: undamped "
                          "Gauss-Newton from odometry (batch or iSAM2) meets an indeterminate system")
    c["garage"] = Entry("garage/sesync/parking-garage.g2o", ground_truth_in_graph_frame=False)
    c["sphere400"] = Entry("sphere400/isam/sphere400.txt")
    c["torus"] = Entry("torus/isam/torus10000.txt", note="iSAM Torus10000")
    c["torus/sesync"] = Entry("torus/sesync/torus3D.g2o", note="SE-Sync torus3D (5000 poses)")
    c["ais2klinik"] = Entry("ais2klinik/sesync/ais2klinik.g2o", ground_truth_in_graph_frame=False)
    c["cubicle"] = Entry("cubicle/sesync/cubicle.g2o", ground_truth_in_graph_frame=False)
    c["newcollege"] = Entry("newcollege/rrr/NewCollege_odometry_bow_tr.g2o",
                            ground_truth_in_graph_frame=False)
    c["grid3d_small"] = Entry("grid3D_small/sesync/smallGrid3D.g2o")
    c["grid3d_small/tiny"] = Entry("grid3D_small/sesync/tinyGrid3D.g2o")
    c["sphere_bignoise"] = Entry("sphere_bignoise/sesync/sphere_bignoise_vertex3.g2o")
    return c


# display spelling of canonical names (keys are lower case)
_DISPLAY = {"grid3d_small": "grid3D_small", "grid3d_small/tiny": "grid3D_small/tiny"}

_ALIASES = {
    "manhattan/olson": "manhattan", "manhattan/vertigo": "manhattan",
    "manhattan/g2o": "manhattan_g2o", "city10000/vertigo": "city10000",
    "ringcity/vertigo": "ringcity", "ring/vertigo": "ring",
    "sphere2500/vertigo": "sphere2500", "intel/vertigo": "intel",
    "csail/sesync": "csail", "mit_killian": "mit", "mit_killian/sesync": "mit",
    "torus/isam": "torus", "torus/torus10000": "torus", "torus/torus3d": "torus/sesync",
    "grid3d_small/small": "grid3d_small", "grid3d_small/smallgrid3d": "grid3d_small",
    "grid3d_small/tinygrid3d": "grid3d_small/tiny",
}


def canonical_name(name: str) -> str:
    """Canonical catalogue key for ``name`` (aliases, case, ``bicocca/B25b_0.5`` ...)."""
    key = name.strip().lower().replace("\\", "/")
    key = _ALIASES.get(key, key)
    if key.startswith("bicocca/"):
        variant = key[len("bicocca/"):]
        if variant.startswith("b25b_"):
            variant = variant[len("b25b_"):]
        if variant.endswith(".g2o"):
            variant = variant[:-4]
        try:
            key = f"bicocca/{float(variant):.3f}"
        except ValueError:
            pass
    if key not in _catalogue():
        raise UnknownDataset(f"unknown dataset name {name!r}; known: {', '.join(available())}")
    return key


def available(
    data_dir: Optional[Union[str, os.PathLike]] = None, present_only: bool = False,
) -> List[str]:
    """Every name :func:`load` understands; with ``present_only`` only those whose files exist."""
    names = list(_catalogue())
    if present_only:
        try:
            root = resolve_data_dir(data_dir)
        except DatasetNotFound:
            return []
        names = [n for n in names if not _missing(root, _catalogue()[n])]
    return [_DISPLAY.get(n, n) for n in names]


def is_present(name: str, data_dir: Optional[Union[str, os.PathLike]] = None) -> bool:
    """Whether every file of catalogue dataset ``name`` is in the data directory (False for a
    name the catalogue does not know or when no data directory is found)."""
    try:
        return not _missing(resolve_data_dir(data_dir), entry(name))
    except (DatasetNotFound, UnknownDataset):
        return False


def _locate(root: Path, rel: str) -> Path:
    """The file, or its ``.gz`` copy (SOURCES.md allows compressed copies)."""
    p = root / rel
    if not p.is_file() and Path(str(p) + ".gz").is_file():
        return Path(str(p) + ".gz")
    return p


def _missing(root: Path, entry: Entry) -> List[Path]:
    paths = [_locate(root, entry.graph)] + [_locate(root, rel) for _, rel in entry.files]
    return [p for p in paths if not p.is_file()]


def entry(name: str) -> Entry:
    """The catalogue entry for ``name`` (file paths relative to the data directory)."""
    return _catalogue()[canonical_name(name)]


def load(name: str, data_dir: Optional[Union[str, os.PathLike]] = None) -> Dataset:
    """Load a dataset by name, with ground truth (if any) for the graph's pose ids."""
    key = canonical_name(name)
    e = _catalogue()[key]
    tried = candidate_data_dirs(data_dir)
    try:
        root = resolve_data_dir(data_dir)
    except DatasetNotFound as exc:
        raise DatasetNotFound(f"dataset {name!r}: {exc}") from None
    missing = _missing(root, e)
    if missing:
        origin = next((why for p, why in tried if p.resolve() == root), "")
        raise DatasetNotFound(
            f"dataset {name!r} not found: missing {', '.join(str(p) for p in missing)} "
            f"(data directory {root}, from {origin}; candidates looked in: "
            f"{'; '.join(str(p) for p, _ in tried)})")
    ds = read_graph(_locate(root, e.graph), name=_DISPLAY.get(key, key))
    if e.ground_truth is not None:
        files = {role: _locate(root, rel) for role, rel in e.files}
        gt, stamps = e.ground_truth(files, ds)
        ds.ground_truth = _restrict(gt, ds)
        ds.stamps = stamps
    ds.ground_truth_in_graph_frame = e.ground_truth_in_graph_frame
    return ds


def _restrict(gt: GroundTruth, ds: Dataset) -> GroundTruth:
    """Only GT for pose ids of the graph, and of the graph's dimension."""
    ids = set(ds.initial or {})
    for ed in ds.edges:
        ids.add(ed.source)
        ids.add(ed.target)
    out = {k: p for k, p in gt.items() if k in ids}
    if out:
        first = next(iter(out.values()))
        if (ds.dim == 2) != isinstance(first, gtsam.Pose2):
            raise ValueError(f"{ds.name}: ground truth dimension does not match the graph")
    return out


def load_file(
    path: Union[str, os.PathLike],
    ground_truth: Optional[Union[str, os.PathLike, Dict[int, Pose]]] = None,
    name: Optional[str] = None,
    fmt: Optional[str] = None,
    ground_truth_in_graph_frame: bool = True,
) -> Dataset:
    """Any g2o / TORO / iSAM file (format from its tags unless ``fmt``), optional GT file/dict."""
    if not Path(path).is_file():
        raise DatasetNotFound(f"graph file not found: {Path(path).resolve()}")
    ds = read_graph(path, name=name, fmt=fmt)
    if ground_truth is not None:
        if isinstance(ground_truth, dict):
            gt = dict(ground_truth)
        else:
            if not Path(ground_truth).is_file():
                raise DatasetNotFound(
                    f"ground-truth file not found: {Path(ground_truth).resolve()}")
            gt = read_ground_truth(ground_truth)
        ds.ground_truth = _restrict(gt, ds)
        ds.ground_truth_in_graph_frame = ground_truth_in_graph_frame
    return ds


__all__ = [
    "DatasetNotFound", "UnknownDataset", "Entry", "ENV_VAR", "BICOCCA_VARIANTS", "available", "is_present",
    "candidate_data_dirs", "canonical_name", "entry", "load", "load_file", "resolve_data_dir",
]
