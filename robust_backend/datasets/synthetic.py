"""Synthetic pose graphs the project owns, so that a fresh machine has data with ground truth.

Two worlds, both seeded and deterministic (``numpy.random.default_rng(seed)``):

* :func:`ring_world` imitates Vertigo's *Ring*: an octagon about 150 m across (four axis-parallel
  sides of 50 one-metre steps, four diagonal sides of 50 steps of sqrt(2) m, in-place 45 degree
  turns at the corners), then the first poses are driven again and every revisit is closed by an
  exact identity loop closure written newer-first (``408 -> 0``, ``409 -> 1``, ...), after all
  odometry, as in the Vertigo file. Odometry noise gives tens of metres of drift at the end.
* :func:`grid_world` imitates Olson's *Manhattan* (M3500): a walk on a city grid of one-metre
  steps with 90 degree turns at intersections, and a loop closure whenever the robot comes back
  within about a metre of an earlier pose; loop-closure measurements are the true relative pose
  plus the same noise as odometry. It is the embedded default of ``make demo``, so it is kept
  small enough for an incremental iSAM2 solve of a few seconds.

:func:`helix_world` is a small 3D one (two turns of a climbing helix) for the 3D paths.

Ground truth is in the graph's own frame (pose 0 = identity); ``initial`` is chained noisy
odometry. Edge stamps are left at 0.0 (the stream assigns times). Edge information is in GTSAM
order (x, y, theta).
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable, Dict, List, Sequence, Tuple

import gtsam
import numpy as np

from ..core.edges import Edge, EdgeKind, Pose
from .base import Dataset, classify

#: information of the real Ring file (g2o numbers, already x, y, theta order)
RING_ODOMETRY_INFORMATION = (400.0, 400.0, 131.312254)
RING_LOOP_INFORMATION = (100.0, 100.0, 131.312254)
#: Manhattan's g2o information (= sqrt(2000), the iSAM square-root number read as information)
GRID_INFORMATION = (44.72135955, 44.72135955, 44.72135955)
#: Manhattan's actual noise: standard deviation sqrt(0.0005) per axis
GRID_SIGMA = math.sqrt(0.0005)


def _noisy(
    rng: np.random.Generator, true_rel: gtsam.Pose2, sigmas: Sequence[float], heading_bias: float = 0.0
) -> gtsam.Pose2:
    """True relative pose perturbed on the right (the error model of BetweenFactorPose2)."""
    n = rng.normal(0.0, 1.0, 3) * np.asarray(sigmas, dtype=float)
    return true_rel.compose(gtsam.Pose2(float(n[0]), float(n[1]), float(n[2]) + heading_bias))


def _chain(num_poses: int, odometry: List[Edge]) -> Dict[int, Pose]:
    """Dead reckoning from pose 0 = identity (the ``initial`` of every synthetic world, 2D or 3D)."""
    poses: Dict[int, Pose] = {0: type(odometry[0].measurement)()}
    for e in odometry:
        poses[e.target] = poses[e.source].compose(e.measurement)
    assert len(poses) == num_poses
    return poses


def _odometry_edges(
    rng: np.random.Generator,
    truth: List[gtsam.Pose2],
    sigmas: Sequence[float],
    information: np.ndarray,
    heading_bias: float = 0.0,
) -> List[Edge]:
    edges = []
    for i in range(len(truth) - 1):
        z = _noisy(rng, truth[i].between(truth[i + 1]), sigmas, heading_bias)
        edges.append(Edge(i, i + 1, z, information.copy(), EdgeKind.ODOMETRY))
    return edges


def ring_world(
    seed: int = 0,
    side_steps: int = 50,
    revisits: int = 26,
    odometry_sigmas: Tuple[float, float, float] = (0.05, 0.005, 0.005),
    heading_bias: float = 0.0015,
    loop_sigmas: Tuple[float, float, float] = (0.0, 0.0, 0.0),
    odometry_information: Sequence[float] = RING_ODOMETRY_INFORMATION,
    loop_information: Sequence[float] = RING_LOOP_INFORMATION,
) -> Dataset:
    """A Ring-like world: octagon, drift, and ``revisits`` identity loop closures at the end.

    With the defaults it has the geometry of Vertigo's Ring: 8 x 51 + ``revisits`` poses
    (434), 26 loop closures ``(408 + k) -> k``. Odometry noise per step: x 0.05 m and y 0.005 m
    (as in the real file), theta 0.005 rad plus a constant ``heading_bias`` (a miscalibrated gyro,
    0.0015 rad/step = 37 degrees over the loop). The bias is there so that *every* seed drifts:
    with the real file's purely random heading noise (0.012 rad) some seeds close the loop by
    luck (final error 2 m) and the end-only loop closures then cannot beat dead reckoning.
    Over seeds 0-99 the defaults give a final dead-reckoning error of 20-70 m (Ring: 29 m),
    odometry-only RMSE ~30 m (Ring: 15 m) and a batch optimum of ~1.7 m (Ring: 4.4 m).
    ``loop_sigmas`` = 0 keeps the loop closures exact identities like the original; the
    information matrices are the file's.
    """
    if side_steps < 1 or revisits < 1 or revisits > side_steps + 1:
        raise ValueError("need side_steps >= 1 and 1 <= revisits <= side_steps + 1")
    rng = np.random.default_rng(seed)
    truth: List[gtsam.Pose2] = []
    x, y = 0.0, 0.0
    for side in range(8):
        # each side starts with its (in-place, 45 degree) turn pose, except the first;
        # axis sides step 1 m, diagonal ones (1, 1) per step, as in Vertigo's Ring
        heading = side * math.pi / 4
        dx, dy = round(math.cos(heading)), round(math.sin(heading))
        truth.append(gtsam.Pose2(x, y, heading))
        for _ in range(side_steps):
            x, y = x + dx, y + dy
            truth.append(gtsam.Pose2(x, y, heading))
    # back at the origin: turn to heading 0 and drive the first ``revisits`` poses again
    start_of_revisit = len(truth)
    for k in range(revisits):
        truth.append(gtsam.Pose2(float(k), 0.0, 0.0))

    odo_info = np.diag(np.asarray(odometry_information, dtype=float))
    loop_info = np.diag(np.asarray(loop_information, dtype=float))
    edges = _odometry_edges(rng, truth, odometry_sigmas, odo_info, heading_bias)
    # newer first, after all odometry, as in the Vertigo ring files
    for k in range(revisits):
        src, dst = start_of_revisit + k, k
        z = _noisy(rng, truth[src].between(truth[dst]), loop_sigmas)
        edges.append(Edge(src, dst, z, loop_info.copy(), classify(src, dst)))
    return Dataset(
        name="synthetic_ring",
        dim=2,
        edges=edges,
        initial=_chain(len(truth), edges[: len(truth) - 1]),
        ground_truth={i: p for i, p in enumerate(truth)},
        ground_truth_in_graph_frame=True,
    )


def grid_world(
    seed: int = 0,
    num_poses: int = 1500,
    block: int = 4,
    blocks: Tuple[int, int] = (6, 5),
    closure_radius: float = 1.0,
    min_gap: int = 10,
    closure_probability: float = 0.5,
    max_closures_per_pose: int = 1,
    turn_probability: float = 0.45,
    sigma: float = GRID_SIGMA,
    information: Sequence[float] = GRID_INFORMATION,
) -> Dataset:
    """A Manhattan-like world: a walk on a grid of ``block``-metre blocks with 90 degree turns.

    The robot moves one metre per pose along its heading. At an intersection it turns left or
    right with ``turn_probability`` (else goes straight); a turn step moves one metre sideways
    and rotates by 90 degrees, like Manhattan's ``(0, +-1, +-pi/2)`` odometry. It stays inside
    ``blocks`` (x, y) blocks, so places are revisited. For every new pose, earlier poses at least
    ``min_gap`` steps back within ``closure_radius`` are candidates; with ``closure_probability``
    up to ``max_closures_per_pose`` of them (chosen at random) get a loop closure, written
    forward (older -> newer, as in the Vertigo Manhattan files), measured as the true relative
    pose with the odometry noise. Defaults: 1500 poses in a 24 m x 20 m grid, 610-690 loop
    closures (seeds 0-19), odometry-only RMSE 4-13 m, batch optimum 0.1-0.7 m; a per-keyframe
    iSAM2 loop over it takes about 1.5 s.
    Information is Manhattan's 44.72 on the diagonal; the noise is Manhattan's actual sqrt(0.0005).
    """
    if num_poses < 2 or block < 1 or min(blocks) < 1 or min_gap < 2:
        raise ValueError("need num_poses >= 2, block >= 1, min_gap >= 2 and at least one block each way")
    rng = np.random.default_rng(seed)
    width, height = blocks[0] * block, blocks[1] * block
    directions = [(1, 0), (0, 1), (-1, 0), (0, -1)]  # heading index * 90 degrees

    def inside(cx: int, cy: int) -> bool:
        return 0 <= cx <= width and 0 <= cy <= height

    # integer grid coordinates relative to the start, start placed at a corner intersection
    cx, cy, h = 0, 0, 0
    cells: List[Tuple[int, int, int]] = [(cx, cy, h)]
    while len(cells) < num_poses:
        if cx % block == 0 and cy % block == 0:  # intersection: straight, left or right
            feasible = [d for d in (h, (h + 1) % 4, (h - 1) % 4)
                        if inside(cx + directions[d][0], cy + directions[d][1])]
            turns = [d for d in feasible if d != h]
            if h in feasible and (not turns or rng.random() >= turn_probability):
                pass
            elif turns:
                h = turns[int(rng.integers(len(turns)))]
            else:  # cannot happen inside a rectangle of >= 1 block; kept for safety
                h = (h + 2) % 4
        cx, cy = cx + directions[h][0], cy + directions[h][1]
        cells.append((cx, cy, h))

    truth = [gtsam.Pose2(float(x), float(y), hh * math.pi / 2) for x, y, hh in cells]
    sigmas = (sigma, sigma, sigma)
    info = np.diag(np.asarray(information, dtype=float))
    edges = _odometry_edges(rng, truth, sigmas, info)
    xy = np.array([[x, y] for x, y, _ in cells], dtype=float)
    closures: List[Edge] = []
    for k in range(min_gap, num_poses):
        d = np.hypot(*(xy[: k - min_gap + 1] - xy[k]).T)
        candidates = np.flatnonzero(d <= closure_radius + 1e-9)
        if candidates.size == 0 or rng.random() >= closure_probability:
            continue
        chosen = rng.choice(candidates, size=min(max_closures_per_pose, candidates.size), replace=False)
        for j in sorted(int(c) for c in chosen):
            z = _noisy(rng, truth[j].between(truth[k]), sigmas)
            closures.append(Edge(j, k, z, info.copy(), classify(j, k)))
    # time order (closures right after the pose they attach to) would also do; Vertigo's
    # Olson Manhattan lists odometry first, and so do we
    edges.extend(closures)
    return Dataset(
        name="synthetic_grid",
        dim=2,
        edges=edges,
        initial=_chain(num_poses, edges[: num_poses - 1]),
        ground_truth={i: p for i, p in enumerate(truth)},
        ground_truth_in_graph_frame=True,
    )



def honest_grid_world(seed: int = 0, scatter: str = "none", share: float = 0.2, offset_sd: float = 3.0) -> Dataset:
    """:func:`grid_world` whose stated covariances are its noise (honest, where the benchmark sets
    state about 40 times it), with ``share`` of its loop closures scattered beyond that noise, as a
    real front-end's are: ``"heavy"`` 5x noisier, ``"biased"`` off by ``offset_sd`` sd along x of
    their frame (``"none"``: all as measured). For what a kernel costs a user whose covariances are
    right (benchmarks/soften.py, test_consensus's soften test)."""
    if scatter not in ("none", "heavy", "biased"):
        raise ValueError(f"scatter is none, heavy or biased, got {scatter!r}")
    information = 1.0 / GRID_SIGMA ** 2
    world = grid_world(seed=seed, information=(information,) * 3)
    rng = np.random.default_rng(seed + 7)
    edges = []
    for e in world.edges:
        if e.kind is EdgeKind.LOOP_CLOSURE and scatter != "none" and rng.random() < share:
            if scatter == "heavy":
                truth = world.ground_truth[e.source].between(world.ground_truth[e.target])
                e = replace(e, measurement=_noisy(rng, truth, [5 * GRID_SIGMA] * 3))
            else:
                e = replace(e, measurement=e.measurement.compose(gtsam.Pose2(offset_sd * GRID_SIGMA, 0.0, 0.0)))
        edges.append(e)
    return replace(world, edges=edges)

def helix_world(num_poses: int = 60, seed: int = 3) -> Dataset:
    """A small 3D world: two turns of a climbing helix (1 m steps, 5 cm up each), noisy odometry,
    and a loop closure from every third pose of the second turn to the pose below it (the same
    noise). For what a 3D graph needs that a flat one does not (the odom input's keyframes, a
    node that must run at ``dim`` 3)."""
    rng = np.random.default_rng(seed)
    per_turn = num_poses // 2
    radius = per_turn / (2 * math.pi)
    truth = [gtsam.Pose3(gtsam.Rot3.Yaw(2 * math.pi * i / per_turn),
                         np.array([radius * math.sin(2 * math.pi * i / per_turn),
                                   radius * (1 - math.cos(2 * math.pi * i / per_turn)), 0.05 * i]))
             for i in range(num_poses)]
    sigma = np.array([0.01, 0.01, 0.01, 0.03, 0.03, 0.03])  # GTSAM order: rot, trans
    info = np.diag(1.0 / sigma ** 2)

    def measured(i: int, j: int) -> gtsam.Pose3:
        return truth[i].between(truth[j]).compose(gtsam.Pose3.Expmap(rng.normal(0.0, 1.0, 6) * sigma))

    edges = [Edge(i, i + 1, measured(i, i + 1), info, EdgeKind.ODOMETRY) for i in range(num_poses - 1)]
    initial = _chain(num_poses, edges)
    edges += [Edge(j - per_turn, j, measured(j - per_turn, j), info, EdgeKind.LOOP_CLOSURE)
              for j in range(per_turn, num_poses, 3)]
    return Dataset("helix", 3, edges, initial, dict(enumerate(truth)), True)


_GENERATORS: Dict[str, Callable[[int], Dataset]] = {
    "synthetic_ring": lambda seed: ring_world(seed=seed),
    "synthetic_grid": lambda seed: grid_world(seed=seed),
}
SYNTHETIC_NAMES: Tuple[str, ...] = tuple(_GENERATORS)


def generate(name: str, seed: int = 0) -> Dataset:
    """The synthetic world called ``name`` (one of :data:`SYNTHETIC_NAMES`) with default sizes."""
    try:
        return _GENERATORS[name](seed)
    except KeyError:
        raise ValueError(f"unknown synthetic dataset {name!r}; known: {', '.join(SYNTHETIC_NAMES)}") from None
