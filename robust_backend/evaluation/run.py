"""One offline trial: a stream of edges through the same Backend the node uses, then scores."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple, Union

from ..core.edges import Edge, EdgeKind, Pose
from ..core.gaps import GAP_SIGMA, bridge_gap
from ..core.graph import Backend, BackendSettings
from ..robust import RobustMode, State, make_mode
from ..datasets.stream import Stream
from .metrics import ate_statistics, max_f_scores, precision_recall, position_rmse

# Modes whose weights are continuous: precision/recall at the max-F threshold, as the paper.
CONTINUOUS_WEIGHT_MODES = {"sc"}


@dataclass
class TrialResult:
    """One trial, as written by `evaluate --json` (one object per trial)."""

    dataset: str
    mode: str
    outliers: int
    policy: str
    seed: int
    poses: int
    loop_closures: int
    rmse_m: float
    precision: float
    recall: float
    accepted: int
    rejected: int
    time_s: float
    false_accepted: int = 0
    true_rejected: int = 0
    updates: int = 0
    max_update_s: float = 0.0
    final_passes: int = 0  # full relinearisations at the end (BackendSettings.final_relinearizations)
    ate_mean_m: Optional[float] = None  # real sets (aligned): mean of the aligned xy errors, the paper's get_ATE
    dim: int = 2
    group_size: int = 0
    params: Dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


@dataclass
class TrialOutput:
    """A result plus the things a plot needs."""

    result: TrialResult
    poses: Dict[int, Pose]
    backend: Backend
    accepted: Dict[int, bool]  # per stream loop-closure ordinal (one the backend refused: False)
    update_seconds: List[float] = field(default_factory=list)  # each iSAM2 update's time, in order
    index_of: Dict[int, int] = field(default_factory=dict)  # stream loop-closure ordinal -> backend index
    gaps: List[Tuple[int, int]] = field(default_factory=list)  # odometry gaps bridged (chain head, keyframe)


def refusals(out: TrialOutput, stream: Stream) -> Optional[str]:
    """One line on the edges of ``stream`` the backend refused, by reason, and how many of the
    stream's keyframes the graph holds, and on the odometry gaps bridged; None when it took every
    edge as sent. A dataset whose odometry has a gap (SE-Sync's ais2klinik: no edge 7289 -> 7290)
    is bridged as the live node bridges it (core.gaps); the table alone would not show it."""
    parts = []
    if out.gaps:
        parts.append(f"{len(out.gaps)} odometry gap(s) bridged by a step the map does not know ("
                     + ", ".join(f"{a}->{b}" for a, b in out.gaps[:5]) + (", ..." if len(out.gaps) > 5 else "") + ")")
    if out.backend.rejected:
        reasons = ", ".join(f"{reason} {count}" for reason, count in out.backend.rejected.most_common())
        keyframes = {k for e in stream.edges for k in (e.source, e.target)}
        parts.append(f"{sum(out.backend.rejected.values())} edges refused ({reasons}); the graph holds "
                     f"{len(out.poses)} of the stream's {len(keyframes)} keyframes")
    return "; ".join(parts) or None


def run_stream(stream: Stream, mode: Union[str, RobustMode], settings: BackendSettings,
               params: Mapping[str, Any] | None = None,
               ground_truth: Optional[Mapping[int, Pose]] = None, align: bool = False,
               label: Optional[Dict[str, Any]] = None,
               progress: Optional[Callable[[int, int], None]] = None, gap_sigma: float = GAP_SIGMA) -> TrialOutput:
    """Feed ``stream`` through a Backend in ``mode`` (a name, or a mode built by the caller, e.g. one
    a benchmark instruments) and score the final estimate. An odometry gap is bridged as the live
    node bridges it (core.gaps, ``gap_sigma``)."""
    robust = mode if isinstance(mode, RobustMode) else make_mode(mode, settings.dim, params)
    name = robust.name
    backend = Backend(robust, settings)
    start = time.perf_counter()
    reports = []
    total = len(stream.edges)
    index_of: Dict[int, int] = {}  # stream loop-closure ordinal -> the backend's loop-closure index
    ordinal = 0
    gaps: List[Tuple[int, int]] = []
    held: List[Tuple[int, Edge]] = []  # (stream loop-closure ordinal, edge) naming a keyframe not made yet
    for n, edge in enumerate(stream.edges):
        if edge.kind is EdgeKind.LOOP_CLOSURE:
            if _names_future(backend, edge):
                held.append((ordinal, edge))
            else:
                index = _submit(backend, edge, gap_sigma, gaps)
                if index is not None:
                    index_of[ordinal] = index
            ordinal += 1
        else:
            _submit(backend, edge, gap_sigma, gaps)
            held = _release(backend, held, index_of, gap_sigma, gaps, final=False)
        while (report := backend.step()) is not None:
            reports.append(report)
            if progress:
                progress(n + 1, total)
    _release(backend, held, index_of, gap_sigma, gaps, final=True)
    reports.extend(backend.flush())
    elapsed = time.perf_counter() - start
    if progress:
        progress(total, total)

    poses = backend.poses()
    false = stream.false_loop_closure_ordinals
    # scored per stream loop closure: one the backend refused (e.g. a duplicate) counts as rejected
    weights = {k: 0.0 for k in range(ordinal)}
    accepted = set()
    for k, index in index_of.items():
        decision = backend.decisions[index]
        weights[k] = decision.weight
        if decision.state is State.ACCEPTED:
            accepted.add(k)
    rejected = set(weights) - accepted
    if name in CONTINUOUS_WEIGHT_MODES:
        scores = max_f_scores(weights, false)
    else:
        scores = precision_recall(rejected, false)
    ate_mean = None
    if ground_truth and align:  # one alignment for both statistics
        ate = ate_statistics(poses, ground_truth)
        rmse, ate_mean = ate["rmse_m"], ate["mean_m"]
    else:
        rmse = position_rmse(poses, ground_truth) if ground_truth else float("nan")
    label = dict(label or {})
    result = TrialResult(
        dataset=label.pop("dataset", "stream"), mode=name, outliers=label.pop("outliers", len(false)),
        policy=label.pop("policy", ""), seed=label.pop("seed", 0), poses=len(poses),
        loop_closures=len(weights), rmse_m=rmse, precision=scores.precision, recall=scores.recall,
        accepted=len(accepted), rejected=len(rejected), time_s=elapsed,
        false_accepted=len(accepted & false), true_rejected=len(rejected - false),
        updates=len(reports), max_update_s=max((r.seconds for r in reports), default=0.0),
        final_passes=backend.final_passes, ate_mean_m=ate_mean,
        dim=settings.dim, group_size=label.pop("group_size", 0), params=dict(params or {}))
    return TrialOutput(result, poses, backend, {k: k in accepted for k in weights}, [r.seconds for r in reports],
                       index_of, gaps)


def _names_future(backend: Backend, edge: Edge) -> bool:
    """Whether a loop closure names a keyframe the backend has not made yet (newer than all it has)."""
    return backend.is_future(edge.source) or backend.is_future(edge.target)


def _release(backend: Backend, held: List[Tuple[int, Edge]], index_of: Dict[int, int], gap_sigma: float,
             gaps: List[Tuple[int, int]], final: bool) -> List[Tuple[int, Edge]]:
    """Submit the held loop closures whose keyframes exist now, and every one at the end (``final``:
    refused as future_keyframe, counted); the rest, still waiting. A loop closure stamped at the
    first keyframe after an odometry gap arrives before the odometry whose bridge makes that keyframe
    (SE-Sync's cubicle: 1178 of its loop closures); the live node holds it until the keyframe exists
    (live.LiveGraph), so the offline run does too."""
    waiting = []
    for ordinal, edge in held:
        if final or not _names_future(backend, edge):
            index = _submit(backend, edge, gap_sigma, gaps)
            if index is not None:
                index_of[ordinal] = index
        else:
            waiting.append((ordinal, edge))
    return waiting


def _submit(backend: Backend, edge: Edge, gap_sigma: float, gaps: List[Tuple[int, int]]) -> Optional[int]:
    """Submit one stream edge; its loop-closure index (None: refused, counted by the backend; a bad
    edge in a dataset must not stop a trial). Odometry from a keyframe newer than every one made is a
    gap: the stream is in delivery order, so no later edge will join it; bridged first (core.gaps),
    as the live node does once it has waited for the missing message."""
    if edge.kind is EdgeKind.ODOMETRY and backend.is_future(edge.source):
        head = backend.newest_keyframe
        try:
            if bridge_gap(backend, edge, gap_sigma) is not None:
                gaps.append((head, edge.source))
        except Exception:  # the bridge refused (counted): the edge is refused below
            pass
    try:
        return backend.submit(edge)
    except Exception:
        return None
