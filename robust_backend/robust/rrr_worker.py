"""A second process for RRR's intra-cluster tests, so that a batch of them uses both cores.

The worker (a :mod:`robust_backend.core.child`) holds its own :class:`~.rrr_chain.OdometryChain`, fed
the same odometry and loop-closure edges in the same order as the mode's (they pickle exactly),
so it reaches the same verdicts bit for bit; a batch is one message out and one back.

Any trouble (the child cannot start, dies, answers with an error or not in WORKER_TIMEOUT) is a
:class:`WorkerFailed`; the mode then runs everything in its own process (RRRMode._intra_batch).
"""
from __future__ import annotations

import logging
import sys
import weakref
from multiprocessing.connection import Connection
from typing import Any, List, Mapping, Optional, Sequence, Tuple

from ..core import child
from ..core.edges import Edge
from .rrr_chain import IntraOutcome, OdometryChain

log = logging.getLogger(__name__)

#: Seconds the mode waits for a batch's answer after its own share (City10000's largest intra
#: test takes ~1 s); then the worker is given up and its share is run in the mode's process.
WORKER_TIMEOUT = 120.0


class WorkerFailed(child.ChildFailed):
    """The worker cannot run the batch; the caller runs it itself."""


class IntraWorker:
    """The parent's handle: feeds the worker's chain and sends it batches of intra tests."""

    def __init__(self, dim: int, config: Mapping[str, Any]) -> None:
        try:
            self._conn, self._process = child.spawn(__name__)
        except child.ChildFailed as err:
            raise WorkerFailed(str(err)) from err
        self.odometry_sent = 0  # odometry edges the worker's chain has, in the mode's order
        self.loop_closures_sent: set = set()  # loop closure indices it has
        self._finalizer = weakref.finalize(self, child.stop, self._conn, self._process)
        self._send(("start", dim, dict(config)))

    def run(self, odometry: Sequence[Edge], loop_closures: Sequence[Tuple[int, Edge]],
            tests: Sequence[Sequence[int]]) -> None:
        """Send new odometry and loop closures (in the mode's order) and a batch of tests (each a
        cluster's members); the answer is read by :meth:`outcomes`."""
        self._send(("batch", list(odometry), list(loop_closures), [list(m) for m in tests]))
        self.odometry_sent += len(odometry)
        self.loop_closures_sent.update(i for i, _ in loop_closures)

    def outcomes(self, timeout: float = WORKER_TIMEOUT) -> List[IntraOutcome]:
        """The answer to the last batch, in its order."""
        try:
            reply = child.receive(self._conn, timeout)
        except child.ChildFailed as err:
            raise WorkerFailed(f"intra-test worker: {err}") from err
        if reply[0] != "done":
            raise WorkerFailed(f"the intra-test worker failed: {reply[1]}")
        return [IntraOutcome(good, composed) for good, composed in reply[1]]

    def close(self) -> None:
        self._finalizer()

    def _send(self, message: tuple) -> None:
        try:
            child.send(self._conn, message)
        except child.ChildFailed as err:
            raise WorkerFailed(f"intra-test worker: {err}") from err


def serve(conn: Connection) -> None:
    """The worker's loop: start, then batches until EOF (or ``stop``)."""
    chain: Optional[OdometryChain] = None
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        kind = message[0]
        if kind == "start":
            chain = OdometryChain(message[1], message[2])
            continue
        if kind != "batch" or chain is None:
            conn.send(("error", f"unexpected message {kind!r}"))
            return
        _, odometry, loop_closures, tests = message
        try:
            for edge in odometry:
                chain.add_odometry(edge)
            for index, edge in loop_closures:
                chain.add_loop_closure(index, edge)
            answer: list = []
            for members in tests:
                outcome = chain.intra(members)
                answer.append((outcome.good, outcome.composed))
        except Exception as err:  # the chain may be half fed now: answer and stop
            conn.send(("error", f"{type(err).__name__}: {err}"))
            return
        conn.send(("done", answer))


def main(fd: int) -> None:
    """The child's entry point (robust_backend.core.child.spawn): warnings to stderr, then :func:`serve`."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    serve(Connection(fd))
