"""A dataset as a robot would send it: edges in delivery order, each stamped at its newer keyframe.

Both the offline evaluation and `dataset_to_bag` use this, so a bag replayed into the node and
an offline run see the same edges in the same order.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, List

from ..core.edges import Edge, EdgeKind
from .base import Dataset, delivery_order

DEFAULT_RATE_HZ = 10.0


@dataclass
class Stream:
    """Edges in delivery order; ``false`` marks injected loop closures (by stream position)."""

    edges: List[Edge]
    false: List[bool]
    keyframe_stamps: Dict[int, float]

    @property
    def false_loop_closure_ordinals(self) -> set:
        """Arrival ordinals (0, 1, ... over loop closures only) of the injected ones, which is
        how the graph numbers loop closures."""
        out, n = set(), 0
        for edge, is_false in zip(self.edges, self.false):
            if edge.kind is EdgeKind.LOOP_CLOSURE:
                if is_false:
                    out.add(n)
                n += 1
        return out


def keyframe_stamps(dataset: Dataset, rate_hz: float = DEFAULT_RATE_HZ) -> Dict[int, float]:
    """Recorded times where the dataset has them (Bicocca), else keyframe k at k / rate."""
    ids = sorted({e.source for e in dataset.edges} | {e.target for e in dataset.edges})
    if dataset.stamps:
        return {k: float(dataset.stamps[k]) for k in ids}
    return {k: k / rate_hz for k in ids}


def robot_stream(dataset: Dataset, rate_hz: float = DEFAULT_RATE_HZ) -> Stream:
    """Order the edges as a live robot delivers them and stamp each at its newer keyframe."""
    stamps = keyframe_stamps(dataset, rate_hz)
    false_positions = set(dataset.false_loop_closures)
    edges, false = [], []
    for index in delivery_order(dataset.edges):
        edge = dataset.edges[index]
        edges.append(dataclasses.replace(edge, stamp=stamps[edge.newer]))
        false.append(index in false_positions)
    return Stream(edges, false, stamps)
