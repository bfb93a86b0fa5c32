"""Which Bovisa graph pose each GPS ground-truth vertex belongs to (measured here, not documented).

The RRR release gives Bovisa GT (``Bovisa0{4,6}_GT_GPS.g2o``: 1140 / 1075 poses) with no
timestamps or index map; the graphs have 11393 / 10744 poses. FORMATS.md §9 suggests
``GT k <-> pose ~10k+8``. Checked from the data (``python -m
robust_backend.datasets.bovisa_association`` re-prints all numbers below as JSON):

* **Stride.** Correlating GT step lengths with odometry displacement over s poses (best
  integer offset per s), s = 10 wins by far: Bovisa04 0.76, Bovisa06 0.98, while every other
  s in 5..20 stays <= 0.15 / <= 0.22. With a fixed stride 10 the best integer offset is 8 by
  length / 9 by heading (04: length corr. 0.762, heading-increment corr. 0.967) and 7 (06:
  0.984 / 0.972), which is where "10k+8" comes from.
* **But the offset drifts.** Fitting the offset locally (windows of 50 GT steps every 25,
  matching GT heading increments against the odometry heading change over 10 poses on a
  0.1-pose grid) gives an offset that falls steadily along the run: Bovisa04 from ~10 at the
  start to ~7.6 at the end, Bovisa06 from ~10 to ~4.3. It is linear in k (residual std 0.25 /
  0.07 poses), i.e. one GT period is slightly less than 10 graph poses (a clock-rate offset):

      Bovisa04: pose = round(9.99753 k + 10.11)
      Bovisa06: pose = round(9.99428 k + 10.15)

  so "10k+8" is only the average offset, wrong by up to ~2 poses (04) / ~6 poses (06).
* **Effect.** RMS error of GT heading increments vs odometry over the mapped poses: Bovisa06
  0.014 rad with the linear map vs 0.070 (10k+7) / 0.079 (10k+8); Bovisa04 0.059 vs 0.072
  (10k+9) / 0.074 (10k+8). Local trajectory error (windows of 30 GT vertices rigidly aligned to
  the chained odometry, median of window RMSEs): Bovisa06 0.109 m vs 0.184 / 0.187 m;
  Bovisa04 0.341 m vs 0.336 / 0.332 m (a tie: 04's odometry is noisier). Global ATE after a
  robust (Cauchy / DCS) batch optimisation of the whole graph is 3-7 m and changes by < 0.5 m
  across offsets 0..16, so it cannot tell the candidates apart (not kept here).

The last GT vertex of each run maps one GT step past the last graph pose and is dropped
(1139 / 1074 GT poses are matched). The catalogue uses :data:`ASSOCIATION`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .base import Dataset, EdgeKind
from .readers import GroundTruth, read_g2o, read_g2o_vertices

FILES: Dict[str, Tuple[str, str]] = {
    "bovisa04": ("bovisa/rrr/Bovisa04_odometry_bow_tr.g2o", "bovisa/rrr/Bovisa04_GT_GPS.g2o"),
    "bovisa06": ("bovisa/rrr/Bovisa06_odometry_bow_tr.g2o", "bovisa/rrr/Bovisa06_GT_GPS.g2o"),
}

#: GT vertex k <-> graph pose round(slope * k + intercept), measured as described above.
ASSOCIATION: Dict[str, Tuple[float, float]] = {
    "bovisa04": (9.99753, 10.11),
    "bovisa06": (9.99428, 10.15),
}


def graph_pose_id(name: str, k: int) -> int:
    """Graph pose id of GT vertex ``k`` for ``bovisa04`` / ``bovisa06``."""
    slope, intercept = ASSOCIATION[name]
    return int(round(slope * k + intercept))


# --------------------------------------------------------------------------------------------
# the measurements


def _trajectory(graph: Dataset) -> Tuple[np.ndarray, np.ndarray]:
    """(xy of every pose, unwrapped heading from summed odometry increments) by pose id."""
    n = len(graph.initial)
    xy = np.array([[graph.initial[k].x(), graph.initial[k].y()] for k in range(n)])
    dtheta = np.zeros(n)
    for e in graph.edges:
        if e.kind is EdgeKind.ODOMETRY:
            dtheta[e.target] = e.measurement.theta()
    return xy, np.cumsum(dtheta)


def _gt_arrays(gt: GroundTruth) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(GT xy, GT step lengths, wrapped GT heading increments)."""
    m = len(gt)
    g = np.array([[gt[k].x(), gt[k].y(), gt[k].theta()] for k in range(m)])
    steps = np.linalg.norm(np.diff(g[:, :2], axis=0), axis=1)
    dth = np.angle(np.exp(1j * np.diff(g[:, 2])))
    return g[:, :2], steps, dth


def _interp(values: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Linear interpolation of per-pose values at fractional pose indices."""
    i0 = np.clip(np.floor(idx).astype(int), 0, len(values) - 1)
    i1 = np.minimum(i0 + 1, len(values) - 1)
    f = (idx - i0).reshape((-1,) + (1,) * (values.ndim - 1))
    return values[i0] * (1 - f) + values[i1] * f


def _increments(xy: np.ndarray, heading: np.ndarray, start: np.ndarray, stride: float):
    """Odometry displacement length and heading change from pose ``start`` to ``start+stride``."""
    end = start + stride
    length = np.linalg.norm(_interp(xy, end) - _interp(xy, start), axis=1)
    return length, _interp(heading, end) - _interp(heading, start)


def _valid(start: np.ndarray, stride: float, n: int) -> np.ndarray:
    return (start >= 0) & (start + stride <= n - 1)


def offset_scan(graph: Dataset, gt: GroundTruth, stride: int = 10,
                offsets: Sequence[int] = range(-20, 31)) -> List[Dict[str, float]]:
    """FORMATS.md-style check: correlation of GT steps with odometry over ``stride`` poses."""
    xy, heading = _trajectory(graph)
    _, steps, dth = _gt_arrays(gt)
    ks = np.arange(len(steps))
    out = []
    for off in offsets:
        start = (stride * ks + off).astype(float)
        ok = _valid(start, stride, len(xy))
        length, turn = _increments(xy, heading, start[ok], stride)
        out.append({"offset": int(off),
                    "corr_length": float(np.corrcoef(steps[ok], length)[0, 1]),
                    "corr_heading": float(np.corrcoef(dth[ok], turn)[0, 1])})
    return out


def stride_scan(graph: Dataset, gt: GroundTruth,
                strides: Sequence[int] = range(5, 21)) -> Dict[int, float]:
    """Best step-length correlation over integer offsets 0..2*stride, for each stride."""
    return {int(s): max(r["corr_length"] for r in offset_scan(graph, gt, s, range(0, 2 * s + 1)))
            for s in strides}


def local_offsets(graph: Dataset, gt: GroundTruth, window: int = 50, step: int = 25,
                  grid: Optional[np.ndarray] = None, min_turn: float = 1e-3) -> np.ndarray:
    """Rows (centre k, best offset b) with pose = 10k + b fitted per GT window.

    The fit minimises the squared difference between GT heading increments and odometry
    heading change over 10 poses (turns are what pins the alignment down); windows with almost
    no turning (mean squared GT increment < ``min_turn``) are skipped as uninformative.
    """
    grid = np.arange(-5.0, 25.0, 0.1) if grid is None else grid
    xy, heading = _trajectory(graph)
    _, _, dth = _gt_arrays(gt)
    rows = []
    for k0 in range(0, len(dth) - window + 1, step):
        ks = np.arange(k0, k0 + window)
        if np.mean(dth[ks] ** 2) < min_turn:
            continue
        best = None
        for b in grid:
            start = 10.0 * ks + b
            ok = _valid(start, 10, len(xy))
            if ok.sum() < 0.8 * window:
                continue
            _, turn = _increments(xy, heading, start[ok], 10)
            cost = float(np.mean((dth[ks[ok]] - turn) ** 2))
            if best is None or cost < best[0]:
                best = (cost, float(b))
        if best is not None:
            rows.append((k0 + window / 2.0, best[1]))
    return np.array(rows)


def fit_linear(rows: np.ndarray) -> Tuple[float, float, float]:
    """Least-squares line through the local offsets: (slope of pose vs k, intercept, resid std)."""
    a = np.vstack([rows[:, 0], np.ones(len(rows))]).T
    coef, *_ = np.linalg.lstsq(a, rows[:, 1], rcond=None)
    resid = rows[:, 1] - a @ coef
    return 10.0 + float(coef[0]), float(coef[1]), float(np.std(resid))


def heading_rms(graph: Dataset, gt: GroundTruth, slope: float, intercept: float) -> float:
    """RMS difference (rad) between GT heading increments and odometry over the mapped poses."""
    xy, heading = _trajectory(graph)
    _, _, dth = _gt_arrays(gt)
    ks = np.arange(len(dth))
    start, end = np.rint(slope * ks + intercept), np.rint(slope * (ks + 1) + intercept)
    ok = (start >= 0) & (end <= len(xy) - 1)
    turn = heading[end[ok].astype(int)] - heading[start[ok].astype(int)]
    return float(np.sqrt(np.mean((dth[ok] - turn) ** 2)))


def _rigid_fit_rmse(a: np.ndarray, b: np.ndarray) -> float:
    """RMSE after the best rigid SE(2) map of point set ``a`` onto ``b`` (Kabsch/Umeyama)."""
    ma, mb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ma).T @ (b - mb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    r = (rot @ (a - ma).T).T + mb - b
    return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))


def local_rmse(graph: Dataset, gt: GroundTruth, slope: float, intercept: float,
               window: int = 30) -> Dict[str, float]:
    """Mean / median / max of per-window RMSE (m), GT windows rigidly aligned to odometry."""
    xy, _ = _trajectory(graph)
    g, _, _ = _gt_arrays(gt)
    ids = np.rint(slope * np.arange(len(g)) + intercept).astype(int)
    errs = []
    for k0 in range(0, len(g) - window, window):
        ks = np.arange(k0, k0 + window)
        ok = (ids[ks] >= 0) & (ids[ks] < len(xy))
        errs.append(_rigid_fit_rmse(g[ks[ok]], xy[ids[ks[ok]]]))
    e = np.array(errs)
    return {"mean": float(e.mean()), "median": float(np.median(e)), "max": float(e.max())}


def evidence(name: str, data_dir: str) -> Dict[str, object]:
    """All the numbers behind :data:`ASSOCIATION` for one run."""
    graph_file, gt_file = FILES[name]
    graph = read_g2o(os.path.join(data_dir, graph_file))
    gt = read_g2o_vertices(os.path.join(data_dir, gt_file))
    scan = offset_scan(graph, gt, 10, range(-5, 26))
    best_len = max(scan, key=lambda r: r["corr_length"])
    best_head = max(scan, key=lambda r: r["corr_heading"])
    rows = local_offsets(graph, gt)
    slope, intercept, resid = fit_linear(rows)
    used = ASSOCIATION[name]
    candidates = {
        "linear_used": used,
        "linear_refit": (slope, intercept),
        "10k+8": (10.0, 8.0),
        f"10k+{best_head['offset']}": (10.0, float(best_head["offset"])),
    }
    n = len(graph.initial)
    return {
        "graph_poses": n,
        "gt_poses": len(gt),
        "ratio": n / len(gt),
        "stride_scan_best_corr_length": stride_scan(graph, gt),
        "stride10_offset_scan": scan,
        "stride10_best_offset_by_length": best_len,
        "stride10_best_offset_by_heading": best_head,
        "local_offsets_k_b": [[round(float(k), 1), round(float(b), 2)] for k, b in rows],
        "linear_fit": {"slope": slope, "intercept": intercept, "residual_std_poses": resid},
        "used": {"slope": used[0], "intercept": used[1],
                 "max_id_difference_to_refit": int(max(
                     abs(round(used[0] * k + used[1]) - round(slope * k + intercept))
                     for k in range(len(gt)))),
                 "matched_gt_poses": sum(0 <= round(used[0] * k + used[1]) < n
                                         for k in range(len(gt)))},
        "comparison": {
            key: {"heading_rms_rad": heading_rms(graph, gt, a, b),
                  "local_rmse_m": local_rmse(graph, gt, a, b),
                  "pose_of_first_gt": int(round(b)),
                  "pose_of_last_gt": int(round(a * (len(gt) - 1) + b))}
            for key, (a, b) in candidates.items()
        },
    }


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Print the association evidence for both Bovisa runs as JSON."""
    from .catalogue import resolve_data_dir

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=None)
    args = parser.parse_args(argv)
    data_dir = str(resolve_data_dir(args.data_dir))
    out = {name: evidence(name, data_dir) for name in FILES}
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
