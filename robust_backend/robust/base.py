"""The interface every robust mode implements, and the keys the modes and the graph share.

A robust mode answers three questions about loop closures (odometry is never its business):
* which factors (and new variables, e.g. a switch) a loop closure adds to the graph;
* which loop closures go into the graph now, and which leave it (only RRR ever removes any);
* what it decides per loop closure: accepted / rejected / pending and a weight in [0, 1].
"""
from __future__ import annotations

import abc
import enum
from dataclasses import dataclass, field
from typing import Any, Callable, Collection, Dict, List, Mapping, Optional, Sequence

import gtsam
import numpy as np

from ..core.edges import Edge, Pose


def pose_key(keyframe: int) -> int:
    """GTSAM key of a keyframe's pose."""
    return gtsam.symbol("x", keyframe)


def aux_key(loop_closure: int) -> int:
    """GTSAM key of a per-loop-closure auxiliary variable (e.g. SC's switch)."""
    return gtsam.symbol("s", loop_closure)


class State(enum.Enum):
    PENDING = "pending"
    ACCEPTED = "accepted"
    REJECTED = "rejected"


@dataclass(frozen=True)
class Decision:
    state: State
    weight: float  # in [0, 1]; 1 = fully trusted

    @property
    def accepted(self) -> bool:
        return self.state is State.ACCEPTED


@dataclass(frozen=True)
class LoopClosure:
    """A loop closure as the graph hands it to a mode: its arrival index and its edge."""

    index: int
    edge: Edge


@dataclass
class Selection:
    """What goes into / leaves the graph in one update (by loop-closure index). An index in both
    ``add`` and ``remove`` has its factors replaced by the mode's :meth:`RobustMode.factors` of now
    (consensus's soften: the same loop closure, its factor with a kernel)."""

    add: List[int] = field(default_factory=list)
    remove: List[int] = field(default_factory=list)
    # decisions that changed without entering or leaving the graph (RRR rejecting a loop
    # closure it held back); the graph re-decides them so the change is reported
    decided: List[int] = field(default_factory=list)
    # from finish(): the mode has more end-of-stream work, call again even if this one is empty
    more: bool = False

    def empty(self) -> bool:
        return not (self.add or self.remove or self.decided)


@dataclass
class GraphView:
    """Read-only facts a mode may need when it selects (RRR): the odometry and current estimate;
    (consensus) the graph's factors and iSAM2's joint marginal covariance of some keys."""

    odometry: Sequence[Edge]
    estimate: gtsam.Values
    loop_closures: Mapping[int, LoopClosure]
    newest_keyframe: int
    factors: Optional[Callable[[], gtsam.NonlinearFactorGraph]] = None
    joint_marginal: Optional[Callable[[List[int]], Any]] = None


class RobustMode(abc.ABC):
    """Base class: default behaviour is 'every loop closure goes in at once, none ever leaves'."""

    name: str = "base"
    # True when a decision can change without the loop closure being touched (SC's switch
    # moves with the estimate); the graph then re-decides every loop closure after an update.
    decisions_follow_estimate: bool = False
    # True when the graph should also solve the final graph from the odometry guess at a flush
    # and keep the lower objective (as BackendSettings.final_restart does for every mode).
    final_restart: bool = False

    def __init__(self, dim: int, params: Mapping[str, Any] | None = None) -> None:
        self.dim = dim
        self.params: Dict[str, Any] = dict(params or {})

    @abc.abstractmethod
    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        """Factors for one loop closure and the initial values of any new variables they use."""

    def select(self, new: Sequence[LoopClosure], view: GraphView) -> Selection:
        """Which loop closures enter or leave the graph in this update."""
        return Selection(add=[lc.index for lc in new])

    @abc.abstractmethod
    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        """The decision on one loop closure under the current estimate."""

    def finish(self, view: GraphView) -> Selection:
        """End of the stream (flush): a last selection for loop closures the mode still holds
        (RRR's clusters that are still open). The graph applies it and asks again until it is
        empty. Default: nothing held."""
        return Selection()

    def objective_offset(self, in_graph: Collection[int]) -> float:
        """Constant terms of the mode's negative log-likelihood that its factors' error leaves
        out, for comparing two solutions of the same graph (BackendSettings.final_restart)."""
        return 0.0

    def state(self) -> Any:
        """What :meth:`refresh` changes, so a solution the graph discards can be restored."""
        return None

    def set_state(self, state: Any) -> None:
        """Undo to a :meth:`state`."""

    def refresh(self, estimate: gtsam.Values, in_graph: Sequence[int]) -> List[int]:
        """Loop closures whose factors are stale under the new estimate and must be rebuilt.

        iSAM2 re-linearises a factor only when its variables move past the threshold, so a
        mode whose factor form depends on the estimate (MM's component choice) reports them
        here after each update; the graph removes and re-adds them (calling :meth:`factors`)
        until none is stale. Default: none.
        """
        return []


def selection_of(add: List[int], remove: List[int], changed: set, in_graph: set) -> Selection:
    """The Selection for loop closures entering (``add``) and leaving (``remove``) the graph;
    the other ``changed`` ones are only re-decided. Updates the mode's ``in_graph`` and clears
    ``changed`` (RRR and consensus keep both)."""
    in_graph.difference_update(remove)
    in_graph.update(add)
    moved = set(add) | set(remove)
    decided = sorted(i for i in changed if i not in moved)
    changed.clear()
    return Selection(add=add, remove=remove, decided=decided)


def between_factor(edge: Edge, noise: gtsam.noiseModel.Base, source_key: int, target_key: int) -> gtsam.NonlinearFactor:
    """The native GTSAM between factor of an edge (odometry and plain loop closures)."""
    if edge.dim == 2:
        return gtsam.BetweenFactorPose2(source_key, target_key, edge.measurement, noise)
    return gtsam.BetweenFactorPose3(source_key, target_key, edge.measurement, noise)


def prior_factor(key: int, pose: Pose, noise: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
    """The native GTSAM prior of a pose (the graph's anchor, the gauge of a test's solve)."""
    if isinstance(pose, gtsam.Pose2):
        return gtsam.PriorFactorPose2(key, pose, noise)
    return gtsam.PriorFactorPose3(key, pose, noise)


def gaussian_noise(information: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian noise model from an information matrix (diagonal when it is diagonal: faster)."""
    info = np.asarray(information, dtype=float)
    if np.count_nonzero(info - np.diag(np.diagonal(info))) == 0:
        return gtsam.noiseModel.Diagonal.Precisions(np.diagonal(info).copy())
    return gtsam.noiseModel.Gaussian.Information(info)
