"""Pairwise consistency of two loop closures through the odometry (PCM, Mangelson et al. ICRA 2018).

Two loop closures c1 = (s1 -> t1, z1) and c2 = (s2 -> t2, z2) agree when the cycle they close with
the odometry is the identity within its uncertainty: the pose of t2 seen from s2 through
s2 -> s1 (odometry), z1, t1 -> t2 (odometry) is z2. Every pose carries its noise on the right
(GTSAM's between factors), so composing P = A B C gives, to first order,
Sigma_P = Ad((BC)^-1) Sigma_A Ad((BC)^-1)^T + Ad(C^-1) Sigma_B Ad(C^-1)^T + Sigma_C, and the
cycle's error e = Log(z2^-1 P) has covariance Sigma_P + Sigma_z2. The odometry between two
ordinals comes from :meth:`.rrr_chain.OdometryChain.composed` (prefix sums: O(1) per pair).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, List, Sequence, Tuple

import gtsam
import numpy as np

from ..core.edges import Pose
from .rrr_chain import OdometryChain


@dataclass(frozen=True)
class Link:
    """A loop closure as the test needs it: chain ordinals of its two ends, measurement, covariance."""

    source: int
    target: int
    measurement: Pose
    covariance: np.ndarray


def backwards(measurement: Pose, covariance: np.ndarray) -> Tuple[Pose, np.ndarray]:
    """A step travelled the other way: the inverse measurement, its (right-hand) noise moved to the
    other end."""
    ad = measurement.AdjointMap()
    return measurement.inverse(), ad @ covariance @ ad.T


def oriented(link: Link) -> Link:
    """The link from its older keyframe to its newer one (the inverse measurement, its noise moved
    to the other end), so that two links of one revisit pair end with end in a cycle."""
    if link.source <= link.target:
        return link
    return Link(link.target, link.source, *backwards(link.measurement, link.covariance))


def logmap(pose: Pose) -> np.ndarray:
    return gtsam.Pose2.Logmap(pose) if isinstance(pose, gtsam.Pose2) else gtsam.Pose3.Logmap(pose)


def compose(a: Tuple[Pose, np.ndarray], b: Tuple[Pose, np.ndarray]) -> Tuple[Pose, np.ndarray]:
    """(A B, its covariance) for two uncertain poses with right-hand noise."""
    pose_a, cov_a = a
    pose_b, cov_b = b
    to_b = pose_b.inverse().AdjointMap()
    return pose_a.compose(pose_b), to_b @ cov_a @ to_b.T + cov_b


def odometry(chain: OdometryChain, a: int, b: int) -> Tuple[Pose, np.ndarray]:
    """The odometry from ordinal a to ordinal b (either order) with its covariance."""
    if a == b:
        identity = chain.dead_reckoning[a].between(chain.dead_reckoning[a])
        return identity, np.zeros((chain.dof, chain.dof))
    lo, hi = min(a, b), max(a, b)
    factor = chain.composed(lo, hi)
    pose = factor.measured()
    covariance = factor.noiseModel().covariance()
    if a < b:
        return pose, covariance
    ad = pose.AdjointMap()  # T^-1 with T = T0 Exp(xi): T0^-1 Exp(-Ad(T0) xi)
    return pose.inverse(), ad @ covariance @ ad.T


def cycle_chi2(chain: OdometryChain, c1: Link, c2: Link) -> Tuple[float, float]:
    """Squared Mahalanobis error of the cycle c1, c2 close with the odometry, and the trace of its
    covariance (how much the test can tell: two links far apart close a cycle so uncertain that
    almost anything passes)."""
    path = compose(compose(odometry(chain, c2.source, c1.source), (c1.measurement, c1.covariance)),
                   odometry(chain, c1.target, c2.target))
    error = logmap(c2.measurement.between(path[0]))
    covariance = path[1] + c2.covariance
    return float(error @ np.linalg.solve(covariance, error)), float(np.trace(covariance))


def consistent_set(items: Sequence[int], agree: Callable[[int, int], bool]) -> List[int]:
    """The largest mutually consistent subset of ``items`` a greedy clique search finds: from each
    item in turn, its neighbours by degree, each kept when it agrees with all kept before it; the
    largest of these cliques (ties: the first). Exact maximum clique is exponential; groups are
    small (MAX_GROUP), so n greedy passes are cheap, and they find a revisit's run even when a
    parallel group of outliers agrees with some of its members."""
    n = len(items)
    ok = np.eye(n, dtype=bool)
    for a in range(n):
        for b in range(a + 1, n):
            ok[a, b] = ok[b, a] = agree(items[a], items[b])
    degree = ok.sum(axis=1)
    best: List[int] = []
    for start in sorted(range(n), key=lambda a: (-int(degree[a]), a)):
        if degree[start] <= len(best):
            break  # no clique through it can be larger
        kept = [start]
        member = ok[start].copy()
        for a in sorted(np.flatnonzero(member), key=lambda a: (-int(degree[a]), a)):
            if a != start and all(ok[a, k] for k in kept):
                kept.append(a)
        if len(kept) > len(best):
            best = kept
    return [items[a] for a in sorted(best)]
