"""The final passes of a flush (graph.Backend), as functions of a factor graph and an estimate, so
that the restart from odometry can run them in a second process (final_restart.py) exactly as the
Backend runs them: the same fresh iSAM2 per pass, the same checks, the same stopping rule."""
from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import gtsam
import numpy as np

# An update whose estimate is not finite or leaves this box (m, or any variable's value) is a
# solver fault: rolled back.
MAX_ESTIMATE = 1e9


class SolverFault(RuntimeError):
    """An iSAM2 update that failed or produced an unusable estimate (rolled back, solver_error)."""


def new_isam(relinearize_threshold: float, relinearize_skip: int) -> gtsam.ISAM2:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    return gtsam.ISAM2(params)


def fresh_isam(graph: gtsam.NonlinearFactorGraph, estimate: gtsam.Values, relinearize_threshold: float,
               relinearize_skip: int):
    """A new iSAM2 over ``graph`` started at ``estimate`` (its keys the graph does not use left
    out): one batch relinearisation. (isam, its linearisation point, the update's result, the
    new estimate)."""
    values = gtsam.Values(estimate)
    used = set(graph.keyVector())
    for key in list(values.keys()):
        if key not in used:
            values.erase(key)
    isam = new_isam(relinearize_threshold, relinearize_skip)
    # keep a Python wrapper of the linearisation point alive (see Backend.reset)
    theta_ref = isam.getLinearizationPoint()
    result = isam.update(graph, values)
    return isam, theta_ref, result, isam.calculateEstimate()


def pose_positions(estimate: gtsam.Values, dim: int) -> np.ndarray:
    """Every pose's position (x, y[, z]), one row per pose in key order (one vectorised read)."""
    if dim == 2:
        return gtsam.utilities.extractPose2(estimate)[:, :2]
    return gtsam.utilities.extractPose3(estimate)[:, 9:]


def estimate_is_sane(estimate: gtsam.Values, new_values: gtsam.Values, dim: int) -> bool:
    """Every pose, and every other variable in ``new_values`` (a switch...), finite and within
    MAX_ESTIMATE (one vectorised read of the poses; the non-pose variables by key)."""
    try:
        poses = gtsam.utilities.extractPose2(estimate) if dim == 2 else gtsam.utilities.extractPose3(estimate)
        numbers = [poses.ravel()]
        for key in new_values.keys():
            if gtsam.Symbol(key).chr() != ord("x"):
                numbers.append(_value_numbers(estimate, key))
        flat = np.concatenate(numbers)
    except Exception:
        return False
    return bool(np.all(np.isfinite(flat))) and (flat.size == 0 or float(np.abs(flat).max()) <= MAX_ESTIMATE)


def converge(relinearize: Callable[[], bool], positions: Callable[[], np.ndarray], objective: Callable[[], float],
             max_passes: int, tolerance: float, error_tolerance: float,
             interrupted: Optional[Callable[[], bool]] = None) -> Tuple[int, bool]:
    """Passes of ``relinearize`` (False: it failed, stop) until no pose moves more than
    ``tolerance`` or the objective changes by less than ``error_tolerance`` of itself, at most
    ``max_passes``; the passes run, and whether ``interrupted`` (asked before each) cut them."""
    done = 0
    before = positions()
    value = objective()
    for _ in range(max_passes):
        if interrupted is not None and interrupted():
            return done, True
        if not relinearize():
            break
        done += 1
        after = positions()
        moved = largest_move(before, after)
        before = after
        previous, value = value, objective()
        if moved <= tolerance:
            break
        if abs(previous - value) <= error_tolerance * max(abs(previous), 1.0):
            break
    return done, False


def largest_move(before: np.ndarray, after: np.ndarray) -> float:
    """The largest distance a pose moved between two estimates of the same poses (rows of
    :func:`pose_positions`); infinite when they do not hold the same poses."""
    if before.shape != after.shape:
        return math.inf
    if not before.size:
        return 0.0
    return float(np.max(np.linalg.norm(after - before, axis=1)))


def error_text(err: BaseException) -> str:
    """One line of an exception (GTSAM's messages run over several)."""
    text = " ".join(str(err).split())
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(err).__name__}: {text}"


def _value_numbers(values: gtsam.Values, key: int) -> np.ndarray:
    """The numbers of one non-pose variable (a double or a vector; other types are not checked)."""
    for read in (values.atDouble, values.atVector):
        try:
            return np.atleast_1d(np.asarray(read(key), dtype=float)).ravel()
        except Exception:
            continue
    return np.zeros(0)
