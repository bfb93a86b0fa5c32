"""Live intake: edges from two topics into one Backend, folded into groups exactly as offline.

The node receives odometry and loop closures on two topics, and an executor serves ready
subscriptions round-robin, so the interleaving of the two streams is not the delivery order.
Within each topic the order is kept (one reliable writer). The Backend already groups by
keyframe count; what a live run must add so that its groups hold the same edges as an offline
run of the same stream:

* a loop closure naming a keyframe that odometry has not created yet is *held* and submitted as
  soon as the keyframe exists. It expires, and is refused as ``future_keyframe``, once odometry
  has continued from a keyframe stamped after it (the keyframe should exist by then), or once
  the odometry topic has been silent for ``hold_timeout`` since the edge arrived (time spent in
  updates not counted). Not while odometry is still arriving, and not at an idle flush: the
  executor serves the two topics alternately, so on a loaded machine the odometry topic, which
  has more messages, can trail the loop closures by many seconds of stamps (and a lost DDS
  sample stalls one topic until the writer's next heartbeat); a valid loop closure must not be
  lost to that. The odometry watermark is the stamp of a keyframe odometry continued *from*, so
  one odometry edge stamped far ahead (a dead end the chain never continues from) cannot expire
  every held loop closure;
* a complete group is folded only when it is *settled*: a loop closure stamped after the group's
  last keyframe has arrived (the loop-closure topic is in stamp order, so nothing of the group
  is still in flight), or ``reorder_window`` has passed since the group became complete, not
  counting the time spent in updates (the executor may have been starved of the GIL then), so a
  long window is waited once, not once per group behind a backlog;
* after ``flush_timeout`` without any edge everything queued is folded (end of a stream).

Pure Python and single-threaded: the node calls it from one worker thread, tests with a fake clock.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple

from .edges import Edge, EdgeKind
from .graph import Backend, EdgeRejected, UpdateReport


@dataclass
class LiveSettings:
    reorder_window: float = 0.2  # s
    flush_timeout: float = 1.0  # s
    hold_timeout: float = 10.0  # s, not counting time spent in updates


class Held(NamedTuple):
    """A loop closure waiting for its keyframe: when it arrived, and the update time spent by then."""

    edge: Edge
    arrival: float
    busy: float


@dataclass
class Refusal:
    """An edge the graph refused: one log line and one counter each."""

    reason: str
    message: str
    edge: Optional[Edge] = None


@dataclass
class FoldResult:
    """What one call of :meth:`LiveGraph.fold` did."""

    action: Optional[str] = None  # "step", "flush", "expire" or None
    reports: List[UpdateReport] = field(default_factory=list)
    refusals: List[Refusal] = field(default_factory=list)
    error: Optional[str] = None  # an exception raised by the update (counted as solver_error)


class LiveGraph:
    """A Backend plus the hold buffer and the fold policy of a live stream."""

    def __init__(self, backend: Backend, settings: Optional[LiveSettings] = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.backend = backend
        self.settings = settings or LiveSettings()
        self._clock = clock
        self.reset()

    def reset(self) -> None:
        """Forget the stream (the Backend is reset by its owner)."""
        self.order: List[int] = []  # keyframe ids in creation order
        self._max_id: Optional[int] = None
        self._group_started: Dict[int, Tuple[float, float]] = {}  # group -> (arrival of its first keyframe, _busy then)
        self._held: List[Held] = []
        self._next_group = 0
        self._lc_watermark = float("-inf")  # newest stamp of a loop closure received (queued or held)
        self._odom_watermark = float("-inf")  # newest stamp of a keyframe odometry continued from
        self._last_arrival = float("-inf")
        self._last_update_end = float("-inf")
        self._busy = 0.0  # s spent in updates so far
        self._odom_arrival = (float("-inf"), 0.0)  # (arrival of the newest odometry edge, _busy then)

    # ------------------------------------------------------------ intake
    def offer(self, edge: Edge, now: float) -> List[Refusal]:
        """Submit (or hold) one received edge; the refusals it caused, to be logged once each."""
        self._last_arrival = max(self._last_arrival, now)
        if edge.kind is EdgeKind.ODOMETRY:
            self._odom_arrival = max(self._odom_arrival, (now, self._busy))
            return self._offer_odometry(edge, now)
        if self._is_future(edge):
            self._held.append(Held(edge, now, self._busy))
            self._lc_watermark = max(self._lc_watermark, edge.stamp)
            return []
        refusal = self._submit(edge)
        if refusal is None:
            self._lc_watermark = max(self._lc_watermark, edge.stamp)
        return [refusal] if refusal else []

    def _offer_odometry(self, edge: Edge, now: float) -> List[Refusal]:
        refusal = self._submit(edge)
        if refusal is not None:
            return [refusal]
        self._odom_watermark = max(self._odom_watermark, self.backend.keyframe_stamp.get(edge.source, edge.stamp))
        ordinal = self.backend.keyframe_ordinal
        created = sorted((ordinal[k], k) for k in {edge.source, edge.target} if ordinal.get(k, -1) >= len(self.order))
        for _, keyframe in created:
            self._created(keyframe, now)
        refusals = self._release()
        refusals += self._expire(lambda h: h.edge.stamp < self._odom_watermark, now,
                                 f"odometry went on from a keyframe stamped {self._odom_watermark:.3f} s")
        return refusals

    def _created(self, keyframe: int, now: float) -> None:
        self.order.append(keyframe)
        self._max_id = keyframe if self._max_id is None else max(self._max_id, keyframe)
        group = self.group_of_ordinal(len(self.order) - 1)
        self._group_started.setdefault(group, (now, self._busy))

    def _is_future(self, edge: Edge) -> bool:
        """Names a keyframe that does not exist yet but may: hold it rather than refuse it."""
        known = self.backend.keyframe_ordinal
        missing = [k for k in (edge.source, edge.target) if k not in known]
        return bool(missing) and (self._max_id is None or max(missing) > self._max_id)

    def _submit(self, edge: Edge) -> Optional[Refusal]:
        try:
            self.backend.submit(edge)
        except EdgeRejected as err:
            return Refusal(err.reason, str(err), edge)
        return None

    def _take_held(self, wanted: Callable[[Held], bool]) -> List[Held]:
        """Remove and return the held edges ``wanted`` picks (arrival order kept; asked once each)."""
        taken: List[Held] = []
        kept: List[Held] = []
        for held in self._held:
            (taken if wanted(held) else kept).append(held)
        self._held = kept
        return taken

    def _release(self) -> List[Refusal]:
        """Submit held loop closures whose keyframes now exist, in arrival order."""
        known = self.backend.keyframe_ordinal
        ready = self._take_held(lambda h: h.edge.source in known and h.edge.target in known)
        return [r for r in (self._submit(h.edge) for h in ready) if r is not None]

    def _expire(self, stale: Callable[[Held], bool], now: float, why: str) -> List[Refusal]:
        """Give up on held loop closures: submitting them now gets their refusal, which says
        how long the edge was held and why it stopped waiting (the log line a user reads)."""
        refusals = []
        for held in self._take_held(stale):
            refusal = self._submit(held.edge)
            if refusal is not None:
                refusal.message += f" (held {now - held.arrival:.1f} s; {why})"
                refusals.append(refusal)
        return refusals

    # ------------------------------------------------------------ policy
    def group_of_ordinal(self, ordinal: int) -> int:
        """The Backend's grouping: keyframes (g*U, (g+1)*U] form group g (ordinal 0 in group 0)."""
        return max(0, (ordinal - 1) // self.backend.settings.update_every)

    def _quiet_since(self, t: float) -> float:
        """Start of the quiet period that began at ``t`` or at the end of the last update."""
        return max(t, self._last_update_end)

    def _settled(self, now: float) -> bool:
        last = (self._next_group + 1) * self.backend.settings.update_every
        if last < len(self.order):
            t_end = self.backend.keyframe_stamp.get(self.order[last], 0.0)
            if self._lc_watermark > t_end:
                return True
        return self._open_time(now) >= self.settings.reorder_window

    def _waited(self, since: float, busy_then: float, now: float) -> float:
        """Time from ``since`` to ``now`` without the time spent in updates in between."""
        return (now - since) - (self._busy - busy_then)

    def _open_time(self, now: float) -> float:
        """How long the next group has been complete (update time not counted)."""
        return self._waited(*self._group_started.get(self._next_group + 1, (now, self._busy)), now)

    def _hold_expires(self, held: Held) -> float:
        """When odometry has been silent for ``hold_timeout`` since ``held`` arrived (update time
        not counted): a trailing odometry topic that still delivers keeps the edge waiting."""
        since, busy_then = max((held.arrival, held.busy), self._odom_arrival)
        return since + self.settings.hold_timeout + (self._busy - busy_then)

    def _held_expired(self, now: float) -> bool:
        """The first held edge is the oldest, so it expires first."""
        return bool(self._held) and now >= self._hold_expires(self._held[0])

    def _idle(self, now: float) -> bool:
        return now - self._quiet_since(self._last_arrival) >= self.settings.flush_timeout

    def due(self, now: float) -> Optional[str]:
        """What :meth:`fold` would do now."""
        if self._held_expired(now):
            return "expire"
        if self.backend.complete_groups() and self._settled(now):
            return "step"
        if self._flush_wanted() and self._idle(now):
            return "flush"
        return None

    def _flush_wanted(self) -> bool:
        """Edges queued, or a flush an arriving edge cut short (finish rounds or final passes: Backend.flush)."""
        return bool(self.backend.pending()) or self.backend.unconverged()

    def next_deadline(self, now: float) -> Optional[float]:
        """When :meth:`due` may change with no new input (the worker sleeps until then)."""
        times = []
        w = self.settings.reorder_window
        if self._held:
            times.append(self._hold_expires(self._held[0]))
        if self.backend.complete_groups():
            times.append(now + max(0.0, w - self._open_time(now)))
        if self._flush_wanted():
            times.append(self._quiet_since(self._last_arrival) + self.settings.flush_timeout)
        return min(times) if times else None

    def fold(self, now: float, interrupted: Optional[Callable[[], bool]] = None) -> FoldResult:
        """Do at most one thing: expire held edges, fold one group, or flush everything queued
        (``interrupted``: new edges are waiting; it cuts the flush short, Backend.flush)."""
        action = self.due(now)
        result = FoldResult(action)
        if action is None:
            return result
        if action == "expire":
            result.refusals = self._expire(lambda h: now >= self._hold_expires(h), now,
                                           f"no odometry for hold_timeout {self.settings.hold_timeout:g} s")
            return result
        began = self._clock()
        try:
            if action == "step":
                report = self.backend.step()
                result.reports = [report] if report is not None else []
            else:
                result.reports = self.backend.flush(interrupted)
        except Exception as err:  # the node must keep running; counted as solver_error
            result.error = f"{type(err).__name__}: {err}"
            self._next_group += 1
        finally:
            self._last_update_end = self._clock()
            self._busy += max(0.0, self._last_update_end - began)
        if result.reports:
            self._next_group = max(self._next_group, max(r.group for r in result.reports) + 1)
        return result

    # ----------------------------------------------------------- answers
    def queue_length(self) -> int:
        """Edges received but not in iSAM2 yet (queued in the Backend or held here)."""
        return self.backend.pending() + len(self._held)

    def held(self) -> int:
        return len(self._held)
