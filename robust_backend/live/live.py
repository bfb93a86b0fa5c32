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
* after ``flush_timeout`` without any edge everything queued is folded (end of a stream);
* odometry from a keyframe that does not exist yet (a lost or late message before it) is held too,
  and submitted once its source exists. When it has waited ``hold_timeout`` (update time not
  counted): if the chain went on meanwhile it was a dead end and is refused; if the chain stalled
  behind it (held odometry continuing from it, nothing after the head) the missing message is taken
  as lost: one ``odometry_gap`` warning, a bridge from the chain's head to it (core.gaps: odometry
  that says nothing; with ``gap_sigma`` also the guess that the robot moved one step, as a loop
  closure the mode decides), and the map continues;
* at most ``max_held`` edges are held; beyond it the oldest is refused as ``hold_overflow``.

Pure Python and single-threaded: the node calls it from one worker thread, tests with a fake clock.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, NamedTuple, Optional, Tuple

from ..core.edges import Edge, EdgeKind
from ..core.gaps import GAP_SIGMA, bridge_gap
from ..core.graph import Backend, EdgeRejected, UpdateReport


@dataclass
class LiveSettings:
    reorder_window: float = 0.2  # s
    flush_timeout: float = 1.0  # s
    hold_timeout: float = 10.0  # s, not counting time spent in updates
    max_held: int = 100000  # edges held at most (loop closures and odometry); beyond: hold_overflow
    gap_sigma: float = GAP_SIGMA  # m and rad; the lost-message guess across an odometry gap (core.gaps)
    odometry_stamp_jump: float = 60.0  # s; odometry stamped further after its source waits (a dead end?)


class Held(NamedTuple):
    """An edge waiting for its keyframe (a loop closure, or odometry from a keyframe not created
    yet): when it arrived, and the update time spent by then."""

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
    warnings: List[str] = field(default_factory=list)  # e.g. an odometry gap bridged (one log line each)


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
        # odometry whose source keyframe does not exist yet, by source (dict order: oldest first)
        self._held_odometry: Dict[int, List[Held]] = {}
        self._held_odometry_count = 0
        self._chain_moved = (float("-inf"), 0.0)  # (arrival, _busy then) of the last odometry that extended the chain
        self.gaps: List[Tuple[int, int]] = []  # (head, keyframe) pairs bridged after a lost odometry message
        self._gap_notes: List[str] = []  # their warnings, until fold() hands them out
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
            return self._overflow()
        refusal = self._submit(edge)
        if refusal is None:
            self._lc_watermark = max(self._lc_watermark, edge.stamp)
        return [refusal] if refusal else []

    def _offer_odometry(self, edge: Edge, now: float) -> List[Refusal]:
        known = self.backend.keyframe_ordinal
        late = edge.source not in known and edge.target not in known and (self._max_id is None
                                                                          or edge.source > self._max_id)
        if known and (late or self._jumps(edge)):
            # its source may still come (a message before it late or lost), or a dead end stamped far ahead
            self._held_odometry.setdefault(edge.source, []).append(Held(edge, now, self._busy))
            self._held_odometry_count += 1
            return self._overflow()
        refusal = self._submit(edge)
        if refusal is not None:
            return [refusal]
        return self._extended(edge, now)

    def _jumps(self, edge: Edge) -> bool:
        """Odometry from the head stamped more than ``odometry_stamp_jump`` s after it: held (as a
        dead end may be) until the chain goes on without it (then refused) or hold_timeout passes."""
        head = self.backend.newest_keyframe
        return (edge.source == head and edge.target not in self.backend.keyframe_ordinal
                and edge.stamp - self.backend.keyframe_stamp.get(head, edge.stamp) > self.settings.odometry_stamp_jump)

    def _extended(self, edge: Edge, now: float) -> List[Refusal]:
        """The chain grew by ``edge``: its new keyframes, then the held odometry that continues from it."""
        return self._grown(edge, now) + self._extended_from_head(now)

    def _extended_from_head(self, now: float) -> List[Refusal]:
        """Submit the held odometry from the chain's head, then from each new head (the first of
        each keyframe; a second one from the same keyframe is a branch and refused)."""
        refusals: List[Refusal] = []
        while True:
            waiting = self._held_odometry.pop(self.backend.newest_keyframe, [])
            self._held_odometry_count -= len(waiting)
            if not waiting:
                return refusals
            first = self._submit(waiting[0].edge)
            refusals += [r for r in [first] + [self._submit(h.edge) for h in waiting[1:]] if r is not None]
            if first is not None:
                return refusals
            refusals += self._grown(waiting[0].edge, now)

    def _grown(self, edge: Edge, now: float) -> List[Refusal]:
        """``edge`` went in: the keyframes it created, held loop closures released or expired."""
        self._chain_moved = max(self._chain_moved, (now, self._busy))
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
        """Remove and return the held loop closures ``wanted`` picks (arrival order kept; asked once each)."""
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

    def _overflow(self) -> List[Refusal]:
        """Refuse the oldest held edges beyond ``max_held`` (counted as hold_overflow)."""
        refusals = []
        while self.held() > self.settings.max_held:
            odometry = self._oldest_held_odometry()
            if self._held and (odometry is None or self._held[0].arrival <= odometry.arrival):
                edge = self._held.pop(0).edge
            else:
                edge = self._pop_oldest_odometry().edge
            self.backend.rejected["hold_overflow"] += 1
            refusals.append(Refusal("hold_overflow", f"more than max_held {self.settings.max_held} edges held "
                                                     f"(waiting for their keyframes); the oldest is dropped", edge))
        return refusals

    def _oldest_held_odometry(self) -> Optional[Held]:
        return next(iter(self._held_odometry.values()))[0] if self._held_odometry else None

    def _pop_oldest_odometry(self) -> Held:
        source = next(iter(self._held_odometry))
        waiting = self._held_odometry[source]
        held = waiting.pop(0)
        if not waiting:
            del self._held_odometry[source]
        self._held_odometry_count -= 1
        return held

    def _odometry_expired(self, now: float) -> bool:
        oldest = self._oldest_held_odometry()
        return oldest is not None and self._waited(oldest.arrival, oldest.busy, now) >= self.settings.hold_timeout

    def _expire_odometry(self, now: float) -> List[Refusal]:
        """The oldest held odometry waited ``hold_timeout``. If the chain went on since it came, it is a
        dead end: refused. Else the chain is stalled: odometry from its head that waited for being
        stamped far ahead goes in; failing that, a lost message is the likeliest cause: bridge the gap."""
        oldest = self._oldest_held_odometry()
        head = self.backend.newest_keyframe
        if self._chain_moved < (oldest.arrival, oldest.busy):
            if head in self._held_odometry:
                return self._extended_from_head(now)
            bridge = self._bridge(oldest.edge) if oldest.edge.source not in self.backend.keyframe_ordinal else None
            if bridge is not None:
                return self._extended(bridge, now)
        refusal = self._submit(self._pop_oldest_odometry().edge)
        if refusal is None:
            return self._extended(oldest.edge, now)
        refusal.message += f" (held {now - oldest.arrival:.1f} s; the chain went on without it)"
        return [refusal]

    def _bridge(self, edge: Edge) -> Optional[Edge]:
        """Join the chain's head to ``edge``'s source across the gap (core.gaps: an odometry edge that
        says nothing, and with ``gap_sigma`` the lost-message guess as a loop closure the mode
        decides); the odometry edge, or None when a gap is not plausible (no chain yet, stamped before
        the head)."""
        head = self.backend.newest_keyframe
        try:
            bridge = bridge_gap(self.backend, edge, self.settings.gap_sigma)
        except EdgeRejected:
            return None
        if bridge is None:
            return None
        self.gaps.append((head, edge.source))
        guess = (f"; the guess that it moved one step (gap_sigma {self.settings.gap_sigma:g}) is a loop closure "
                 f"for the mode" if bridge[1] is not None else "")
        self._gap_notes.append(f"odometry gap: nothing joins keyframe {head} (the chain's head) to keyframe "
                               f"{edge.source}, which odometry continues from (a lost message, or the robot "
                               f"moved unseen). Bridged by a step the map does not know, placed by loop closures "
                               f"across it{guess} [odometry_gap]")
        return bridge[0]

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
        if self._held_expired(now) or self._odometry_expired(now):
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
        oldest = self._oldest_held_odometry()
        if oldest is not None:
            times.append(now + self.settings.hold_timeout - self._waited(oldest.arrival, oldest.busy, now))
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
            while self._odometry_expired(now):
                result.refusals += self._expire_odometry(now)
            result.refusals += self._expire(lambda h: now >= self._hold_expires(h), now,
                                            f"no odometry for hold_timeout {self.settings.hold_timeout:g} s")
            result.warnings, self._gap_notes = self._gap_notes, []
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
        return self.backend.pending() + self.held()

    def held(self) -> int:
        """Edges held for a keyframe that does not exist yet (loop closures and odometry)."""
        return len(self._held) + self._held_odometry_count

    def held_odometry(self) -> int:
        return self._held_odometry_count
