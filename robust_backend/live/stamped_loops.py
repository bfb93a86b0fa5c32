"""Loop closures that name the robot by time (``@SEC.NANOSEC``) -> loop closures between keyframes.

A time t is mapped to the keyframe nearest to it, K, and the measurement corrected by the
odometry between K and t: a loop closure measuring T_a_b between the robot at times a and b
becomes T_A_B = T_A_a * T_a_b * T_B_b^-1 with T_K_t = T_odom_K^-1 * T_odom(t), the odometry pose
at t interpolated between the two samples around it (the identity when t is K's own time). Its
covariance is kept as sent (the correction spans less than a keyframe step of odometry). Its
stamp becomes the newer keyframe's time, as for any edge.

When a time is not covered yet, the loop closure waits:
* newer than the newest odometry sample: until odometry reaches it, as long as odometry keeps
  arriving (a burst of odometry may trail the loop closures by many seconds of stamps); it is
  refused as ``stamp_too_new`` once no odometry arrived for ``wait`` s, and in any case after
  ``HARD_WAIT`` x ``wait`` s (a time far ahead of a live stream);
* newer than the newest keyframe (but covered): until the odometry shows which keyframe is
  nearest, by the odometry's own clock: a keyframe at or after it is made, or the odometry has
  gone on for longer after it than the newest keyframe lies before it (any later keyframe is
  farther), or the odometry went silent as above (then the newest). Not by the wall clock: a node
  whose odometry callbacks lag the loop closures by seconds (a burst, a busy GIL) would otherwise
  take the newest keyframe where a nearer one was about to come (session 23: 9 of 85 loop
  closures of ``benchmarks/odom_accuracy.py`` went one keyframe early, dcs 0.354 -> 0.439 m).
A time older than the first keyframe (or than the odometry history kept) can never be covered,
since odometry only goes forward: refused at once as ``stamp_too_old``. At most ``max_waiting``
wait; beyond, the oldest is refused as ``stamp_wait_overflow``. Pure Python, no rclpy.
"""
from __future__ import annotations

from typing import List, Optional, Tuple, Union

from msg_adapters.odom import NamedLoop

from ..core.edges import Edge, EdgeKind, Pose
from .keyframer import Keyframer
from .live import Refusal

Name = Union[int, float]
HARD_WAIT = 10.0  # a loop closure waits for odometry at most this many times ``wait``


class StampResolver:
    """Turns NamedLoops into loop-closure Edges with the keyframer's keyframes and odometry."""

    def __init__(self, keyframer: Keyframer, wait: float = 5.0, max_waiting: int = 10000) -> None:
        self.keyframer = keyframer
        self.wait = wait
        self.max_waiting = max_waiting
        self._waiting: List[Tuple[float, NamedLoop]] = []  # (arrival, loop), oldest first
        self.corrected = 0  # loop closures whose measurement an odometry correction changed
        self._odometry_arrival = float("-inf")  # when the newest odometry message arrived

    def odometry_arrived(self, now: float) -> None:
        """The keyframer took an odometry message (waiting loop closures time out on its silence)."""
        self._odometry_arrival = now

    def waiting(self) -> int:
        return len(self._waiting)

    def offer(self, loop: NamedLoop, now: float) -> Tuple[List[Edge], List[Refusal]]:
        """Resolve ``loop`` now, or keep it waiting; what became edges and what was refused."""
        self._waiting.append((now, loop))
        refusals = []
        while len(self._waiting) > self.max_waiting:
            _, old = self._waiting.pop(0)
            refusals.append(Refusal("stamp_wait_overflow", f"{_names(old)}: more than {self.max_waiting} loop "
                                                           f"closures wait for odometry; the oldest is dropped"))
        edges, more = self.retry(now)
        return edges, refusals + more

    def retry(self, now: float) -> Tuple[List[Edge], List[Refusal]]:
        """Try every waiting loop closure again (after new odometry, and on a timer for the expiry)."""
        edges: List[Edge] = []
        refusals: List[Refusal] = []
        kept = []
        for arrival, loop in self._waiting:
            waited = now - arrival
            silent = now - max(arrival, self._odometry_arrival) >= self.wait or waited >= HARD_WAIT * self.wait
            outcome = self._resolve(loop, silent)
            if outcome is None:
                kept.append((arrival, loop))
            elif isinstance(outcome, Refusal):
                outcome.message += f" (waited {now - arrival:.1f} s)"
                refusals.append(outcome)
            else:
                edges.append(outcome)
        self._waiting = kept
        return edges, refusals

    def _resolve(self, loop: NamedLoop, silent: bool) -> Union[None, Edge, Refusal]:
        ends = []
        for name in (loop.source, loop.target):
            end = self._end(name, silent)
            if end is None or isinstance(end, Refusal):
                if isinstance(end, Refusal):
                    end.message = f"{_names(loop)}: {end.message}"
                return end
            ends.append(end)
        (a, t_a), (b, t_b) = ends
        measurement = loop.measurement
        if t_a is not None or t_b is not None:
            measurement = _corrected(measurement, t_a, t_b)
            self.corrected += 1
        stamp = max(self.keyframer.by_id[k].stamp if k in self.keyframer.by_id else loop.stamp for k in (a, b))
        return Edge(a, b, measurement, loop.information, EdgeKind.LOOP_CLOSURE, stamp)

    def _end(self, name: Name, silent: bool) -> Union[None, Refusal, Tuple[int, Optional[Pose]]]:
        """(keyframe, T_keyframe_t or None when no correction is needed), None to wait, or a Refusal.
        ``silent``: odometry gave up on it (no message for ``wait`` s, or the hard bound)."""
        if isinstance(name, int):
            return name, None
        kf = self.keyframer
        first = kf.keyframes[0].stamp if kf.keyframes else None
        oldest = kf.oldest_stamp()
        if first is not None and (name < first or (oldest is not None and name < oldest)):
            return Refusal("stamp_too_old", f"time {name:.9f} s is older than the first keyframe ({first:.9f} s) or "
                                            f"the odometry kept (from {oldest:.9f} s)")
        last = kf.last
        covered = last is not None and name <= last.stamp
        if not covered:
            if not silent:
                return None
            newest = f"{last.stamp:.9f} s" if last is not None else "none yet"
            return Refusal("stamp_too_new", f"time {name:.9f} s is newer than the newest odometry ({newest})")
        head = kf.keyframes[-1].stamp
        if name > head and last.stamp - name < name - head and not silent:
            return None  # a keyframe nearer than the newest may still come
        keyframe = kf.keyframe_near(name)
        if keyframe.stamp == name:
            return keyframe.id, None
        return keyframe.id, keyframe.pose.between(kf.pose_at(name))


def _corrected(z: Pose, t_a: Optional[Pose], t_b: Optional[Pose]) -> Pose:
    """T_A_B = T_A_a * T_a_b * T_B_b^-1 (a missing correction is the identity)."""
    out = z if t_a is None else t_a.compose(z)
    return out if t_b is None else out.compose(t_b.inverse())


def _names(loop: NamedLoop) -> str:
    return f"loop closure {loop.names[0]} -> {loop.names[1]}"
