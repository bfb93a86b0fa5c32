"""The in-memory form of a dataset, and the order in which a live robot would deliver it."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional

from ..core.edges import Edge, EdgeKind, Pose


@dataclass
class Dataset:
    """A pose graph as read from disk (or generated), with optional ground truth.

    ``edges`` holds odometry and loop closures in file order; ``kind`` follows the convention of
    every file here: an edge with ``target == source + 1`` is odometry, every other edge a loop
    closure. ``false_loop_closures`` lists the positions (in ``edges``) of injected outliers.
    """

    name: str
    dim: int
    edges: List[Edge]
    initial: Optional[Dict[int, Pose]] = None
    ground_truth: Optional[Dict[int, Pose]] = None
    # True when ground truth is in the graph's own frame (synthetic sets, as the paper scores
    # them); False for real sets, which are scored as ATE after a rigid alignment.
    ground_truth_in_graph_frame: bool = True
    stamps: Optional[Dict[int, float]] = None  # recorded keyframe times (Bicocca)
    false_loop_closures: List[int] = field(default_factory=list)

    @property
    def num_poses(self) -> int:
        ids = set()
        for e in self.edges:
            ids.add(e.source)
            ids.add(e.target)
        return len(ids)

    @property
    def odometry(self) -> List[Edge]:
        return [e for e in self.edges if e.kind is EdgeKind.ODOMETRY]

    @property
    def loop_closures(self) -> List[Edge]:
        return [e for e in self.edges if e.kind is EdgeKind.LOOP_CLOSURE]


def classify(source: int, target: int) -> EdgeKind:
    """The id convention of all the files here (and of Vertigo's generator)."""
    return EdgeKind.ODOMETRY if target == source + 1 else EdgeKind.LOOP_CLOSURE


def delivery_order(edges: List[Edge]) -> List[int]:
    """Indices of ``edges`` in the order a robot sends them.

    The odometry edge that creates keyframe k comes first, then every loop closure whose newer
    keyframe is k (in file order, so injected outliers, appended last, come after the genuine
    ones of the same keyframe). Sorting is stable, so ties keep file order.
    """

    def key(index: int):
        e = edges[index]
        rank = 0 if e.kind is EdgeKind.ODOMETRY else 1
        return (e.newer, rank)

    return sorted(range(len(edges)), key=key)
