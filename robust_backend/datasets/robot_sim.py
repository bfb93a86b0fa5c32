"""A synthetic world driven as a robot: odometry poses at a fixed rate and loop closures by stamp.

The world's pose i is reached at time ``t0 + i * step``. Between two poses the robot moves at
constant velocity: the odometry pose at a sample is the world's dead reckoning (its noisy
odometry chained, the drift) interpolated on the group, the ground truth likewise. Each sample
carries the odometry covariance a source would accumulate in its frame (the first-order
propagation of every step's covariance, rotated into the odometry frame), so a keyframer
recovers each step's covariance from the growth. A place-recognition stand-in emits each loop
closure of the world (true ones and the injected false ones, ``datasets.outliers``) once the
robot reaches its newer pose, naming both ends by their times. No ROS here: the
``simulate_robot`` tool publishes what this makes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Iterator, List, Tuple

import numpy as np

from ..core.edges import Edge, EdgeKind, Pose, gtsam_to_ros_order, interpolate, rotate_covariance, rotation_matrix
from .base import Dataset

T0 = 1000.0  # s; the simulated clock starts here (a stamp 0 would read as "unset")
UNUSED_VARIANCE = 1.0e6  # the 2D covariance's z / rot x / rot y slots
START_VARIANCE = 1.0e-9  # the first sample's covariance (positive definite, as a source reports)


@dataclass(frozen=True)
class Sample:
    """One odometry message's content, with the ground truth at the same time."""

    stamp: float
    pose: Pose  # in the odometry frame
    covariance: np.ndarray  # 6x6, ROS order, in the odometry frame
    truth: Pose  # in the map frame (the world's own frame; pose 0 = identity = odometry start)


@dataclass(frozen=True)
class StampedLoop:
    """A loop closure as the stand-in publishes it: at ``publish_at``, T_a_b between two times."""

    publish_at: float
    time_a: float
    time_b: float
    measurement: Pose
    information: np.ndarray
    false: bool


def _ros_covariance(information: np.ndarray, dim: int) -> np.ndarray:
    """6x6 ROS-order covariance of a core information matrix (2D unused slots at UNUSED_VARIANCE)."""
    cov = np.linalg.inv(np.asarray(information, dtype=float))
    if dim == 3:
        return gtsam_to_ros_order(cov)
    out = np.diag([0.0, 0.0, UNUSED_VARIANCE, UNUSED_VARIANCE, UNUSED_VARIANCE, 0.0])
    out[np.ix_((0, 1, 5), (0, 1, 5))] = cov
    return out


class RobotSim:
    """The world's timeline: poses at ``t0 + i * step``, odometry sampled at ``rate`` Hz."""

    def __init__(self, world: Dataset, step: float = 1.0, rate: float = 20.0, t0: float = T0) -> None:
        if world.ground_truth is None:
            raise ValueError(f"{world.name} has no ground truth")
        self.world, self.step, self.rate, self.t0 = world, float(step), float(rate), float(t0)
        self.n = world.num_poses
        odometry = sorted((e for e in world.edges if e.kind is EdgeKind.ODOMETRY), key=lambda e: e.source)
        self.odom: List[Pose] = [world.initial[i] for i in range(self.n)]
        self.truth: List[Pose] = [world.ground_truth[i] for i in range(self.n)]
        start = np.diag([START_VARIANCE] * 6)
        if world.dim == 2:
            start[2, 2] = start[3, 3] = start[4, 4] = UNUSED_VARIANCE
        self.covariance: List[np.ndarray] = [start]
        for e in odometry:  # C_{i+1} = C_i + R_i Sigma_i R_i^T (first-order propagation in the odometry frame)
            grown = self.covariance[-1] + rotate_covariance(_ros_covariance(e.information, world.dim),
                                                                    rotation_matrix(self.odom[e.source]))
            if world.dim == 2:
                for slot in (2, 3, 4):
                    grown[slot, slot] = UNUSED_VARIANCE
            self.covariance.append(grown)

    def time_of(self, pose_index: int) -> float:
        return self.t0 + pose_index * self.step

    @property
    def end(self) -> float:
        return self.time_of(self.n - 1)

    def samples(self) -> Iterator[Sample]:
        """Odometry samples from pose 0 to the last pose, every 1 / rate s (each pose's time included)."""
        per_step = max(1, int(round(self.step * self.rate)))
        for i in range(self.n - 1):
            for m in range(per_step):
                f = m / per_step
                yield self._sample(i, f, self.time_of(i) + m * self.step / per_step)
        yield self._sample(self.n - 1, 0.0, self.end)

    def _sample(self, i: int, f: float, stamp: float) -> Sample:
        if f == 0.0:
            return Sample(stamp, self.odom[i], self.covariance[i], self.truth[i])
        cov = (1.0 - f) * self.covariance[i] + f * self.covariance[i + 1]
        return Sample(stamp, interpolate(self.odom[i], self.odom[i + 1], f), cov,
                      interpolate(self.truth[i], self.truth[i + 1], f))

    def loop_closures(self) -> List[StampedLoop]:
        """The world's loop closures by stamp, in the order the robot meets them (false ones marked)."""
        false = set(self.world.false_loop_closures)
        loops = []
        for position, e in enumerate(self.world.edges):
            if e.kind is not EdgeKind.LOOP_CLOSURE:
                continue
            newer = max(e.source, e.target)
            loops.append(StampedLoop(self.time_of(newer), self.time_of(e.source), self.time_of(e.target),
                                     e.measurement, e.information, position in false))
        loops.sort(key=lambda lc: lc.publish_at)
        return loops

    def truth_at(self, stamp: float) -> Pose:
        """Ground truth at any time of the run (interpolated)."""
        x = min(max((stamp - self.t0) / self.step, 0.0), self.n - 1.0)
        i = min(int(math.floor(x)), self.n - 2)
        return interpolate(self.truth[i], self.truth[i + 1], x - i)


def keyframe_edges(world: Dataset, sim: RobotSim) -> List[Edge]:
    """The same world as keyframe edges (the odometry_edges / loop_closures contract), stamped by the
    simulated clock: what the live odom run is compared with."""
    out = []
    for e in world.edges:
        out.append(Edge(e.source, e.target, e.measurement, e.information, e.kind,
                        sim.time_of(max(e.source, e.target))))
    return out


def timeline(sim: RobotSim) -> List[Tuple[float, str, object]]:
    """Everything the robot publishes, in time order: (time, "odom" | "loop", Sample | StampedLoop);
    a loop closure right after the odometry sample of its time."""
    events: List[Tuple[float, int, str, object]] = [(s.stamp, 0, "odom", s) for s in sim.samples()]
    events += [(lc.publish_at, 1, "loop", lc) for lc in sim.loop_closures()]
    events.sort(key=lambda e: (e[0], e[1]))
    return [(t, kind, item) for t, _, kind, item in events]


def summary(sim: RobotSim) -> Dict[str, float]:
    loops = sim.loop_closures()
    return {"poses": sim.n, "seconds": sim.end - sim.t0, "loop_closures": len(loops),
            "false_loop_closures": sum(lc.false for lc in loops)}
