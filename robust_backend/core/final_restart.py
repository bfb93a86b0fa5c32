"""The final restart from odometry (Backend._restart_from_odometry) in a second process, solved
while the main process runs the incremental estimate's own final passes: the two are independent
until their objectives are compared, and each takes up to a minute on City10000 (RRR).

The child (a :mod:`robust_backend.core.child`) gets the graph's factors (in slot order) and the
odometry guess, runs the restart's passes with the same functions as the Backend (passes.py:
a fresh iSAM2 per pass, the same checks and stopping rule) and answers with the linearisation
point of its last pass; the Backend rebuilds its iSAM2 there, which is the child's final state to
the bit (the same factors, values and ordering give the same numbers). Only for graphs that
pickle (GTSAM's own factors: not SC's Python factors) and modes without a refresh (MM swaps
factors after every pass); otherwise the Backend runs the restart itself, after its own passes.
"""
from __future__ import annotations

import logging
import pickle
import sys
import time
import weakref
from multiprocessing.connection import Connection
from typing import Callable, List, Optional, Tuple

import gtsam

from . import child
from .passes import SolverFault, converge, damped_solve, error_text, pose_positions, robust_fresh_isam, rose

log = logging.getLogger(__name__)

#: How often the Backend asks ``interrupted`` while it waits for the child (s).
POLL_SECONDS = 0.05

#: Graphs with fewer factors restart in the Backend's own process: a child takes ~1 s to start
#: (importing GTSAM), more than such a restart (Manhattan: 5453 factors, ~0.05 s a pass).
MIN_FACTORS = 5000


class RestartAside:
    """The parent's handle on one restart solved in a child process."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, start: gtsam.Values, dim: int, offset: float,
                 relinearize: Tuple[float, int], passes: Tuple[int, float, float]) -> None:
        """``graph``: every factor in slot order; ``start``: the odometry guess; ``offset``: the
        mode's constant objective terms; ``relinearize``: (threshold, skip) of the iSAM2;
        ``passes``: (final_relinearizations, final_tolerance, final_error_tolerance).
        Raises :class:`child.ChildFailed` (or a pickling error) when it cannot be sent."""
        payload = pickle.dumps((graph, start, dim, offset, relinearize, passes))  # before a process is started
        self._conn, self._process = child.spawn(__name__)
        self._finalizer = weakref.finalize(self, child.stop, self._conn, self._process, True)
        try:
            self._conn.send_bytes(payload)
        except (OSError, ValueError) as err:
            self.close()
            raise child.ChildFailed(f"the restart's process is gone: {err!r}") from err

    def result(self, interrupted: Optional[Callable[[], bool]] = None,
               timeout: float = 3600.0) -> Optional[Tuple[gtsam.Values, int, List[str]]]:
        """(the linearisation point of the restart's last pass, the passes after its first
        rebuild, fault lines), or None when ``interrupted`` said so first. Raises SolverFault
        when the restart itself failed (as it would in the Backend), :class:`child.ChildFailed`
        when the child did (then the Backend solves it itself)."""
        waited = 0.0
        while not self._conn.poll(POLL_SECONDS):
            if interrupted is not None and interrupted():
                self.close()
                return None
            waited += POLL_SECONDS
            if waited > timeout:
                raise child.ChildFailed(f"no answer from the restart in {timeout:g} s")
        reply = child.receive(self._conn, 0.0)
        if reply[0] == "fault":
            raise SolverFault(reply[1])
        if reply[0] != "done":
            raise child.ChildFailed(f"the restart's process failed: {reply[1]}")
        return reply[1], reply[2], reply[3]

    def close(self) -> None:
        self._finalizer()


def solve(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values, dim: int, offset: float,
          relinearize: Tuple[float, int], passes: Tuple[int, float, float]) -> Tuple[gtsam.Values, int, List[str]]:
    """The restart's passes (Backend._restart_from_odometry, sequential form): rebuild at the
    guess, then converge, each pass as Backend._relinearize_all (damped where Gauss-Newton fails
    or raises the objective); (the last pass's linearisation point, passes after the first, faults)."""
    faults: List[str] = []

    def rebuild(point: gtsam.Values) -> gtsam.Values:  # Backend._rebuild (SolverFault when it cannot)
        _, _, _, estimate, fallback = robust_fresh_isam(graph, point, *relinearize, dim)
        if fallback:  # a recovered step: a warning, as in the Backend
            log.warning("batch step of %d factors: %s", graph.size(), fallback)
        return estimate

    state = {"point": start, "estimate": rebuild(start)}
    error_tolerance = passes[2]

    def relinearize_all() -> bool:
        before = float(graph.error(state["estimate"])) + offset
        try:
            rebuilt = rebuild(state["estimate"])
        except Exception as err:
            faults.append(f"final relinearization failed, kept the incremental estimate: {error_text(err)}")
            return False
        after = float(graph.error(rebuilt)) + offset
        if not rose(before, after, error_tolerance):
            state["point"], state["estimate"] = state["estimate"], rebuilt
            return True
        try:
            point = damped_solve(graph, state["estimate"])
            rebuilt = rebuild(point)
        except Exception as err:
            faults.append(f"final relinearization raised the objective ({before:.6g} -> {after:.6g}) and the damped "
                          f"step failed, kept the estimate before it: {error_text(err)}")
            return False
        state["point"], state["estimate"] = point, rebuilt
        return True

    done, _ = converge(relinearize_all, lambda: pose_positions(state["estimate"], dim),
                       lambda: float(graph.error(state["estimate"])) + offset, *passes)
    return state["point"], done, faults


def main(fd: int) -> None:
    """The child's entry point (robust_backend.core.child.spawn): one restart, then exit."""
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    conn = Connection(fd)
    try:
        problem = pickle.loads(conn.recv_bytes())
    except (EOFError, OSError):
        return
    started = time.perf_counter()
    try:
        point, done, faults = solve(*problem)
    except RuntimeError as err:  # GTSAM's (indeterminate system...) and SolverFault: the Backend's would fail too
        conn.send(("fault", error_text(err)))
        return
    except Exception as err:  # anything else is this process's trouble (e.g. another version of the code)
        conn.send(("error", error_text(err)))
        return
    log.debug("final restart: %d passes in %.1f s", done, time.perf_counter() - started)
    conn.send(("done", point, done, faults))
