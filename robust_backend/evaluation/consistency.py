"""Injected outliers that agree with the ground truth: the recall no back-end can beat.

A false loop closure is false by construction, but a local one (two poses a few steps apart, the
paper's exact-identity measurement) can land near the true relative pose, e.g. where the robot
turned on the spot. Such an edge is consistent with the map: accepting it costs nothing, and a
method that rejects it would also reject true loop closures. Counting them per trial gives the
highest recall any method can reach on that trial's draw (Table IV's "ceiling" column).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any, Mapping, Optional

import numpy as np

from ..datasets.base import Dataset
from ..core.edges import tangent_dim
from ..robust.chi2 import chi2_quantile

QUANTILE = 0.95


def outlier_chi2(dataset: Dataset) -> np.ndarray:
    """chi2 ``r^T Omega r`` of every injected edge at the ground truth, ``r = Log(T_gt^-1 z)``."""
    gt = dataset.ground_truth or {}
    out = []
    for i in dataset.false_loop_closures:
        e = dataset.edges[i]
        r = np.asarray(gt[e.source].between(gt[e.target]).localCoordinates(e.measurement))
        out.append(float(r @ np.asarray(e.information) @ r))
    return np.asarray(out)


def consistent_outliers(dataset: Dataset, quantile: float = QUANTILE) -> int:
    """How many injected edges are within the ``quantile`` chi2 bound of the ground truth."""
    return int((outlier_chi2(dataset) < chi2_quantile(quantile, tangent_dim(dataset.dim))).sum())


@lru_cache(maxsize=None)
def _base(name: str, data_dir: Optional[str]) -> Dataset:
    from .sources import load_dataset

    return load_dataset(name, data_dir)


@lru_cache(maxsize=None)
def _ceiling(name: str, outliers: int, policy: str, group_size: int, perfect: bool, seed: int,
             data_dir: Optional[str]) -> float:
    from .sources import with_outliers

    dataset = with_outliers(_base(name, data_dir), outliers, policy, group_size, perfect, seed)
    if not dataset.ground_truth or not dataset.false_loop_closures:
        return float("nan")
    return 1.0 - consistent_outliers(dataset) / len(dataset.false_loop_closures)


def recall_ceiling(record: Mapping[str, Any], data_dir: Optional[str] = None) -> float:
    """The best recall any method can reach on a sweep record's trial (NaN when unknown)."""
    from .sweep import GROUP_SIZE

    if int(record.get("outliers", 0)) <= 0:
        return float("nan")
    if record.get("consistent_outliers") is not None:  # counted when the trial ran (sweep.run_trial)
        return 1.0 - int(record["consistent_outliers"]) / int(record["outliers"])
    try:  # an older record: draw its outliers again
        return _ceiling(str(record["dataset"]), int(record["outliers"]), str(record.get("policy") or "random"),
                        int(record.get("group_size") or GROUP_SIZE), bool(record.get("perfect", True)),
                        int(record.get("seed", 0)), data_dir)
    except Exception:  # noqa: BLE001 - data absent here, or a record of another version: no ceiling
        return float("nan")
