"""Trajectory error and outlier-rejection scores, with the paper's definitions."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Mapping, Optional, Set

import gtsam
import numpy as np

from ..core.edges import Pose, pose_position


def position_rmse(estimate: Mapping[int, Pose], ground_truth: Mapping[int, Pose], align: bool = False) -> float:
    """Root mean square position error over the keyframes both have (x, y for Pose2; x, y, z
    for Pose3: a 3D set's errors are mostly out of any one plane, e.g. Sphere2500's).

    ``align=False``: in the graph's own frame (synthetic sets, as the paper scores them).
    ``align=True``: ATE after the optimal rigid alignment of the estimate onto the ground truth
    (real sets), computed with gtsam's Pose2.Align (Pose3.Align in 3D) on the positions.
    """
    if align:
        return ate_statistics(estimate, ground_truth)["rmse_m"]
    ids, est, gt = _shared_positions(estimate, ground_truth)
    if not ids:
        return math.nan
    return float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))))


def _shared_positions(estimate: Mapping[int, Pose], ground_truth: Mapping[int, Pose]):
    """(ids, estimate positions, ground-truth positions) over the keyframes both have, in id order."""
    ids = sorted(set(estimate) & set(ground_truth))
    width = len(pose_position(estimate[ids[0]])) if ids else 2
    est = np.array([pose_position(estimate[i]) for i in ids]).reshape(-1, width)
    gt = np.array([pose_position(ground_truth[i]) for i in ids]).reshape(-1, width)
    return ids, est, gt


def aligned_positions(estimate: Mapping[int, Pose], ground_truth: Mapping[int, Pose]):
    """(ids, estimate positions aligned onto the ground truth, ground-truth positions) over the
    shared keyframes: what :func:`position_rmse` scores with ``align=True``; plots take [:, :2]."""
    ids, est, gt = _shared_positions(estimate, ground_truth)
    if len(ids) >= 2:
        est = _align(est, gt, estimate, ground_truth, ids)
    return ids, est, gt


def ate_statistics(estimate: Mapping[int, Pose], ground_truth: Mapping[int, Pose]) -> Dict[str, float]:
    """RMSE, mean and median of the position errors after the optimal rigid alignment.

    Why the mean too: on the real sets the paper's Table III comes from the Rawseeds toolkit's
    get_ATE (its Fig. 2), and RRR's 41 Bicocca results here reproduce the paper's mean / median /
    max (1.64 / 1.10 / 2.96 m) as the mean error (1.643 / 1.108 / 2.964), not as RMSE (1.793 /
    1.182 / 3.359): ``ate_mean_m`` of `evaluate --json`, benchmarks/rrr_datasets.py."""
    ids, est, gt = aligned_positions(estimate, ground_truth)
    if not ids:
        return {"rmse_m": math.nan, "mean_m": math.nan, "median_m": math.nan}
    err = np.linalg.norm(est - gt, axis=1)
    return {"rmse_m": float(np.sqrt(np.mean(err ** 2))), "mean_m": float(np.mean(err)), "median_m": float(np.median(err))}


def _align(est: np.ndarray, gt: np.ndarray, estimate, ground_truth, ids) -> np.ndarray:
    first = estimate[ids[0]]
    if isinstance(first, gtsam.Pose3):
        a = np.array([np.asarray(ground_truth[i].translation()) for i in ids]).T
        b = np.array([np.asarray(estimate[i].translation()) for i in ids]).T
        gt_T_est = gtsam.Pose3.Align(a, b)
        if gt_T_est is None:
            return est
        return np.array([np.asarray(gt_T_est.transformFrom(b[:, k])) for k in range(b.shape[1])])
    gt_T_est = gtsam.Pose2.Align(gt.T.copy(), est.T.copy())
    if gt_T_est is None:
        return est
    return np.array([np.asarray(gt_T_est.transformFrom(p)) for p in est])


@dataclass(frozen=True)
class Scores:
    """Precision / recall of outlier rejection (positive = rejected), in [0, 1]."""

    precision: float
    recall: float
    threshold: Optional[float] = None  # the max-F weight threshold, for continuous weights

    @property
    def f_score(self) -> float:
        p, r = self.precision, self.recall
        return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def precision_recall(rejected: Set[int], false: Set[int]) -> Scores:
    """The paper's definition: recall 100 % = every false loop closure rejected; precision
    100 % = no true one rejected. With nothing to find, both are 1 by convention when nothing
    was rejected (a perfect score) and precision 0 otherwise."""
    true_positive = len(rejected & false)
    precision = true_positive / len(rejected) if rejected else 1.0
    recall = true_positive / len(false) if false else 1.0
    if not false and rejected:
        precision = 0.0
    return Scores(precision, recall)


def max_f_scores(weights: Mapping[int, float], false: Set[int]) -> Scores:
    """For continuous weights (SC's switches): the threshold of maximum F-score in this trial,
    as the paper did for SC. A loop closure counts as rejected when its weight < threshold."""
    if not weights:
        return Scores(1.0, 1.0)
    candidates = sorted(set(weights.values()))
    thresholds = [candidates[0] - 1e-9] + [
        (a + b) / 2 for a, b in zip(candidates, candidates[1:])] + [candidates[-1] + 1e-9]
    best: Optional[Scores] = None
    order = sorted(weights.items(), key=lambda kv: kv[1])
    ids = [k for k, _ in order]
    ws = np.array([w for _, w in order])
    is_false = np.array([k in false for k in ids])
    n_false = int(is_false.sum())
    cum_false = np.concatenate([[0], np.cumsum(is_false)])
    for t in thresholds:
        n_rej = int(np.searchsorted(ws, t, side="left"))
        tp = int(cum_false[n_rej])
        precision = tp / n_rej if n_rej else (1.0 if n_false == 0 else 1.0)
        recall = tp / n_false if n_false else 1.0
        if n_false == 0 and n_rej:
            precision = 0.0
        s = Scores(precision, recall, float(t))
        if best is None or s.f_score > best.f_score + 1e-12:
            best = s
    return best
