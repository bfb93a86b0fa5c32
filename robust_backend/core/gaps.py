"""An odometry gap: odometry continues from a keyframe that nothing joins to the chain's head.

What the robot did in between is unknown: a lost message (it moved about one step) or a jump
(carried, restarted: SE-Sync's ais2klinik file jumps 253 m between keyframes 7289 and 7290). The
gap is bridged by an odometry edge that says nothing (identity, ``UNKNOWN_SIGMA``): it creates the
keyframe and keeps the odometry one chain, so the modes' odometry tests (cycles, chains) run across
it and see an unknown step there; loop closures across the gap place what follows it. Optionally
(``gap_sigma`` > 0) the guess that the robot moved about one step goes in as well, as a *loop
closure* the mode decides.

Measured (docs/reliability.md, "Odometry gaps"): one odometry edge of 1 m (the bridge until session
21) held ais2klinik's second half 253 m from where its 306 loop closures across the gap put it;
consensus rejected them and its map ended 960 m from the optimum (x4e5 of its objective; with the
step unknown x218, its lone closings elsewhere). consensus decides the loop closures across an
unknown step, the guess among them, as one group (robust.consensus); gauss takes the guess
everywhere, which is why it is off by default: where the next loop closure is far (a ring closed
only at its end) it is what shapes the map between, and where the robot was carried it holds the
map against its loop closures.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Optional, Tuple

import numpy as np

from .edges import Edge, EdgeKind, identity, tangent_dim

if TYPE_CHECKING:
    from .graph import Backend

#: m and rad: the odometry edge across a gap, so weak that it only keeps the system solvable.
UNKNOWN_SIGMA = 1e3
#: m and rad: the default lost-message guess; 0: none (the step across a gap is unknown).
GAP_SIGMA = 0.0


def gap_edges(head: int, keyframe: int, stamp: float, dim: int,
              gap_sigma: float = GAP_SIGMA) -> Tuple[Edge, Optional[Edge]]:
    """The edges bridging a gap from the chain's ``head`` to ``keyframe``: (odometry, the guess as a
    loop closure, or None when ``gap_sigma`` is 0)."""
    dof = tangent_dim(dim)
    odometry = Edge(head, keyframe, identity(dim), np.eye(dof) / UNKNOWN_SIGMA ** 2, EdgeKind.ODOMETRY, stamp)
    guess = (Edge(head, keyframe, identity(dim), np.eye(dof) / gap_sigma ** 2, EdgeKind.LOOP_CLOSURE, stamp)
             if gap_sigma > 0 else None)
    return odometry, guess


def bridge_gap(backend: "Backend", edge: Edge, gap_sigma: float = GAP_SIGMA) -> Optional[Tuple[Edge, Optional[Edge]]]:
    """Submit the edges (:func:`gap_edges`) joining ``backend``'s chain head to the source of
    odometry ``edge``, which is not a keyframe; they are returned. None (nothing submitted) when a
    gap is not plausible: no chain yet, or ``edge`` stamped before the head."""
    head = backend.newest_keyframe
    if (edge.kind is not EdgeKind.ODOMETRY or head is None or edge.source in backend.keyframe_ordinal
            or edge.stamp < backend.keyframe_stamp.get(head, 0.0)):
        return None
    odometry, guess = gap_edges(head, edge.source, edge.stamp, backend.dim, gap_sigma)
    backend.submit(odometry)
    if guess is not None:
        backend.submit(guess)
    return odometry, guess
