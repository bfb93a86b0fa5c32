"""A dataset as a robot would send it: edges in delivery order, each stamped at its newer keyframe.

Both the offline evaluation and `dataset_to_bag` use this, so a bag replayed into the node and
an offline run see the same edges in the same order.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, List

import numpy as np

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


def chain_edges(edges: List[Edge]) -> List[Edge]:
    """``edges`` (file order kept, one for one) as a robot sends them: one odometry edge per
    consecutive pair. A second ``i -> i+1`` edge is a loop closure (a second constraint between the
    two keyframes, as SOURCES.md counts them); a backward ``i+1 -> i`` edge where the file has no
    forward one is that step's odometry, inverted (its noise moved to the other end: information
    Ad(z)^-T I Ad(z)^-1). Only SE-Sync's cubicle has either (3901 repeats, 400 backward steps): read
    as the files have them, the chain stopped at keyframe 15 of its 5750."""
    forward = {e.source for e in edges if e.kind is EdgeKind.ODOMETRY}
    stepped: set = set()  # i whose step i -> i+1 has its odometry edge
    out: List[Edge] = []
    for e in edges:
        if e.kind is EdgeKind.ODOMETRY:
            kind = EdgeKind.LOOP_CLOSURE if e.source in stepped else EdgeKind.ODOMETRY
            stepped.add(e.source)
            out.append(e if kind is e.kind else dataclasses.replace(e, kind=kind))
        elif e.source == e.target + 1 and e.target not in forward and e.target not in stepped:
            stepped.add(e.target)
            inverse_ad = np.linalg.inv(e.measurement.AdjointMap())
            out.append(dataclasses.replace(e, source=e.target, target=e.source, measurement=e.measurement.inverse(),
                                           information=inverse_ad.T @ e.information @ inverse_ad,
                                           kind=EdgeKind.ODOMETRY))
        else:
            out.append(e)
    return out


def robot_stream(dataset: Dataset, rate_hz: float = DEFAULT_RATE_HZ) -> Stream:
    """Order the edges (:func:`chain_edges`) as a live robot delivers them and stamp each at its
    newer keyframe."""
    stamps = keyframe_stamps(dataset, rate_hz)
    false_positions = set(dataset.false_loop_closures)
    chained = chain_edges(dataset.edges)
    edges, false = [], []
    for index in delivery_order(chained):
        edge = chained[index]
        edges.append(dataclasses.replace(edge, stamp=stamps[edge.newer]))
        false.append(index in false_positions)
    return Stream(edges, false, stamps)
