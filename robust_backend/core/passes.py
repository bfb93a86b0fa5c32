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


def new_isam(relinearize_threshold: float, relinearize_skip: int, factorization: str = "CHOLESKY") -> gtsam.ISAM2:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    params.setFactorization(factorization)
    return gtsam.ISAM2(params)


def fresh_isam(graph: gtsam.NonlinearFactorGraph, estimate: gtsam.Values, relinearize_threshold: float,
               relinearize_skip: int, factorization: str = "CHOLESKY"):
    """A new iSAM2 over ``graph`` started at ``estimate`` (its keys the graph does not use left
    out): one batch relinearisation. (isam, its linearisation point, the update's result, the
    new estimate)."""
    values = _used_values(graph, estimate)
    isam = new_isam(relinearize_threshold, relinearize_skip, factorization)
    # keep a Python wrapper of the linearisation point alive (see Backend.reset)
    theta_ref = isam.getLinearizationPoint()
    result = isam.update(graph, values)
    return isam, theta_ref, result, isam.calculateEstimate()


def _used_values(graph: gtsam.NonlinearFactorGraph, estimate: gtsam.Values) -> gtsam.Values:
    """``estimate`` without the keys ``graph`` does not use."""
    values = gtsam.Values(estimate)
    used = set(graph.keyVector())
    for key in list(values.keys()):
        if key not in used:
            values.erase(key)
    return values


#: Iterations of the damped (Levenberg-Marquardt) solve that replaces a failed Gauss-Newton step.
DAMPED_ITERATIONS = 100


def damped_solve(graph: gtsam.NonlinearFactorGraph, estimate: gtsam.Values) -> gtsam.Values:
    """Levenberg-Marquardt over ``graph`` from ``estimate``: where an undamped Gauss-Newton step meets
    an indeterminate system (GTSAM's LM raises its damping until the system can be solved) or
    overshoots (LM only takes a step that lowers the error). Converged to the final passes'
    tolerances' order; the estimate it ends at (never worse than ``estimate``)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(DAMPED_ITERATIONS)
    params.setRelativeErrorTol(1e-9)
    params.setAbsoluteErrorTol(1e-9)
    return gtsam.LevenbergMarquardtOptimizer(graph, _used_values(graph, estimate), params).optimize()


def robust_fresh_isam(graph: gtsam.NonlinearFactorGraph, estimate: gtsam.Values, relinearize_threshold: float,
                      relinearize_skip: int, dim: int, qr_first: bool = False):
    """:func:`fresh_isam` (a batch Gauss-Newton step by Cholesky), and where that fails:

    * it raises (GTSAM calls the system indeterminate): the same step by QR. GTSAM's Cholesky also
      calls a well-posed system indeterminate when two consecutive diagonal entries of a clique's
      R differ by more than 2^12 (cholesky.cpp, underconstrainedExponentDifference): CSAIL's
      odometry of information eigenvalues 4e8 and 44 (keyframes 91-100) does, in an incremental
      update as in a batch step; QR has no such test (it is slower: 1.7x outlier-free Manhattan,
      several times on a graph dense with loop closures; the Backend goes back to Cholesky soon);
    * that fails too, or the step's estimate is not sane (undamped Gauss-Newton overshooting):
      a damped solve (:func:`damped_solve`) from ``estimate`` and a fresh iSAM2 there, by Cholesky,
      else by QR.

    ``qr_first``: the step by QR at once (the Backend's batch retry of an incremental update that
    Cholesky called indeterminate: a Cholesky rebuild would pass and the next update fail again).

    (isam, its linearisation point, the update's result, the new estimate, None or a line saying
    which fallback was needed). Raises SolverFault when none gives a sane estimate."""
    failures = []

    def attempt(start: gtsam.Values, factorization: str, label: str):
        """(the fresh iSAM2's tuple or None, whether its estimate was not sane)."""
        try:
            out = fresh_isam(graph, start, relinearize_threshold, relinearize_skip, factorization)
        except RuntimeError as err:
            failures.append(f"{label} failed ({error_text(err)})")
            return None, False
        if estimate_is_sane(out[3], out[3], dim):
            return out + (f"{'; '.join(failures)}; solved by {label}" if failures else None,), False
        failures.append(f"{label}: the estimate is not finite or beyond {MAX_ESTIMATE:g} m")
        return None, True

    if qr_first:  # Cholesky just called this graph indeterminate in an incremental update
        out, overshot = attempt(estimate, "QR", "Gauss-Newton (QR)")
    else:
        out, overshot = attempt(estimate, "CHOLESKY", "Gauss-Newton (Cholesky)")
        if out is None and not overshot:
            out, _ = attempt(estimate, "QR", "Gauss-Newton (QR)")
    if out is not None:
        return out
    try:
        start = damped_solve(graph, estimate)
    except RuntimeError as err:
        raise SolverFault(f"{'; '.join(failures)}; Levenberg-Marquardt failed ({error_text(err)})") from err
    for factorization in ("CHOLESKY", "QR"):
        out, _ = attempt(start, factorization, f"Levenberg-Marquardt, iSAM2 rebuilt there ({factorization})")
        if out is not None:
            return out
    raise SolverFault("; ".join(failures))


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


def rose(before: float, after: float, error_tolerance: float) -> bool:
    """Whether a pass raised the objective by more than ``error_tolerance`` of it (the share the
    convergence test calls no change): Gauss-Newton overshot, a damped step is due."""
    return after - before > error_tolerance * max(abs(before), 1.0)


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
