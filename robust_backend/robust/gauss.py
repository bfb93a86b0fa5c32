"""`gauss`: plain least squares. Every loop closure is trusted; the baseline the others beat."""
from __future__ import annotations

from typing import List

import gtsam

from .base import Decision, LoopClosure, RobustMode, State, between_factor, pose_key


class GaussMode(RobustMode):
    name = "gauss"

    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        e = lc.edge
        return [between_factor(e, noise, pose_key(e.source), pose_key(e.target))], gtsam.Values()

    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        return Decision(State.ACCEPTED, 1.0) if in_graph else Decision(State.PENDING, 0.0)
