"""A second process for RRR's intra-cluster tests, so that a batch of them uses both cores.

GTSAM's solves hold Python's GIL (two threads take twice as long as one), so the parallel part
has to be a process. The worker holds its own :class:`~.rrr_chain.OdometryChain`, fed the same
odometry and loop-closure edges in the same order as the mode's (they pickle exactly), so it
reaches the same verdicts bit for bit; a batch is one message out and one back. The child is a
plain ``python -c`` running :func:`main` on a socket handed down as a file descriptor (not
``multiprocessing``'s spawn, which re-imports the parent's ``__main__``: the node's executable,
pytest). EOF on that socket ends it: it exits with its parent.

Any trouble (the child cannot start, dies, answers with an error or not in WORKER_TIMEOUT) is a
:class:`WorkerFailed`; the mode then runs everything in its own process (RRRMode._intra_batch).
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import weakref
from multiprocessing.connection import Connection, Pipe
from typing import Any, List, Mapping, Optional, Sequence, Tuple

from ..edges import Edge
from .rrr_chain import IntraOutcome, OdometryChain

log = logging.getLogger(__name__)

#: Seconds the mode waits for a batch's answer after its own share (City10000's largest intra
#: test takes ~1 s); then the worker is given up and its share is run in the mode's process.
WORKER_TIMEOUT = 120.0

#: The child's program: the module's ``main`` on the inherited socket.
_CHILD = "import sys; from robust_backend.robust.rrr_worker import main; main(int(sys.argv[1]))"


class WorkerFailed(RuntimeError):
    """The worker cannot run the batch; the caller runs it itself."""


class IntraWorker:
    """The parent's handle: feeds the worker's chain and sends it batches of intra tests."""

    def __init__(self, dim: int, config: Mapping[str, Any]) -> None:
        mine, theirs = Pipe(duplex=True)
        package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH", "")) if p)
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-c", _CHILD, str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        except OSError as err:
            mine.close()
            raise WorkerFailed(f"cannot start the intra-test worker: {err}") from err
        finally:
            theirs.close()
        self._conn = mine
        self.odometry_sent = 0  # odometry edges the worker's chain has, in the mode's order
        self.loop_closures_sent: set = set()  # loop closure indices it has
        self._finalizer = weakref.finalize(self, _stop, self._conn, self._process)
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
            if not self._conn.poll(timeout):
                raise WorkerFailed(f"no answer from the intra-test worker in {timeout:g} s")
            reply = self._conn.recv()
        except (EOFError, OSError) as err:
            raise WorkerFailed(f"the intra-test worker is gone: {err!r}") from err
        if reply[0] != "done":
            raise WorkerFailed(f"the intra-test worker failed: {reply[1]}")
        return [IntraOutcome(good, composed) for good, composed in reply[1]]

    def close(self) -> None:
        self._finalizer()

    def _send(self, message: tuple) -> None:
        try:
            self._conn.send(message)
        except (OSError, ValueError) as err:
            raise WorkerFailed(f"the intra-test worker is gone: {err!r}") from err


def _stop(conn: Connection, process: subprocess.Popen) -> None:
    """Close the socket (the worker sees EOF and exits); kill it if it does not."""
    conn.close()
    try:
        process.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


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
    """The child's entry point (``_CHILD``): warnings to stderr, then :func:`serve` on ``fd``."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    serve(Connection(fd))
