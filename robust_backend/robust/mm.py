"""`mm`: Max-Mixtures (Olson & Agarwal, RSS 2012), as Agarwal's g2o implementation.

Each loop closure is a two-component max-mixture with the same mean z: the inlier N(z, Sigma),
weight 1, and a null component with information ``scale * Omega`` (``mm.scale``), weight
``mm.weight``. The component of maximum likelihood at the current estimate is used, with the
normalisation constants (as ``EdgeSE2Mixture::getNegLogProb``): the inlier iff
``chi2 (1 - scale) <= -2 log w - d log(scale)`` (d = 3 in SE(2), 6 in SE(3); ties go to the inlier;
defaults, SE(2): chi2 <= 92.1). Weight 1 when the inlier is selected, 0 otherwise; accepted iff
the inlier is selected.

Each loop closure is a *native* ``BetweenFactor`` with the selected component's noise model (no
Python in the solver). After every iSAM2 update, and each final relinearisation, the Backend calls
:meth:`refresh`, which re-selects at the new estimate; the factors whose component flipped are
swapped, as g2o's max-mixture edge re-selects in every ``computeError``. A new loop closure enters
with the null component and is first selected at the first estimate holding both its keyframes.

The derivation of the rule and the refresh in detail: docs/modes.md, "mm: the model in code".
"""
from __future__ import annotations

import math
from typing import Any, Collection, Dict, List, Mapping, Sequence

import gtsam
import numpy as np

from . import params as P
from .base import Decision, LoopClosure, RobustMode, State, between_factor, gaussian_noise, pose_key
from .residuals import Residuals

DEFAULTS: Dict[str, Any] = {"mm.weight": 0.01, "mm.scale": 1e-12}
#: The parameter table's descriptions (docs/parameters.md; parameters.py reads them).
DESCRIPTIONS: Dict[str, str] = {
    "mm.weight": "MM weight of the null (outlier) component (paper: 0.01)",
    "mm.scale": "MM information scale of the null component (paper: 1e-12)",
}

_VALIDATORS = {
    "mm.weight": lambda k, v: P.number(k, v, low=0.0, high=1.0, low_open=True),
    "mm.scale": lambda k, v: P.number(k, v, low=0.0, high=1.0, low_open=True),
}

INLIER, NULL = 0, 1
_ACCEPT = Decision(State.ACCEPTED, 1.0)
_REJECT = Decision(State.REJECTED, 0.0)
_PENDING = Decision(State.PENDING, 0.0)


def inlier_chi2_bound(weight: float, scale: float, dof: int) -> float:
    """The chi^2 up to which the inlier component has the larger likelihood (inf when scale = 1)."""
    if scale >= 1.0:
        return math.inf
    return (-2.0 * math.log(weight) - dof * math.log(scale)) / (1.0 - scale)


def negative_log_likelihoods(chi2: float, weight: float, scale: float, dof: int, log_det_sigma: float = 0.0):
    """(-log w_k + 0.5 log det Sigma_k + 0.5 e^T Omega_k e) of the inlier and the null component."""
    inlier = 0.5 * log_det_sigma + 0.5 * chi2
    null = -math.log(weight) + 0.5 * (log_det_sigma - dof * math.log(scale)) + 0.5 * scale * chi2
    return inlier, null


class MaxMixtureMode(RobustMode):
    name = "mm"
    decisions_follow_estimate = True

    def __init__(self, dim: int, params: Mapping[str, Any] | None = None) -> None:
        super().__init__(dim, params)
        cfg = P.read("mm", params, DEFAULTS, _VALIDATORS)
        self.weight = cfg["mm.weight"]
        self.scale = cfg["mm.scale"]
        self.dof = 3 if dim == 2 else 6
        self.bound = inlier_chi2_bound(self.weight, self.scale, self.dof)
        self.residuals = Residuals(dim)
        self.component: Dict[int, int] = {}  # loop-closure index -> selected component in the graph

    def select_component(self, chi2: float) -> int:
        """The maximum-likelihood component for a loop closure with inlier error ``chi2``."""
        return INLIER if chi2 <= self.bound else NULL

    def _inlier_mask(self, chi2: np.ndarray) -> np.ndarray:
        return chi2 <= self.bound

    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        self.residuals.add(lc)
        component = self.component.setdefault(lc.index, NULL)
        e = lc.edge
        if component == NULL:
            noise = gaussian_noise(self.scale * np.asarray(e.information, dtype=float))
        return [between_factor(e, noise, pose_key(e.source), pose_key(e.target))], gtsam.Values()

    def refresh(self, estimate: gtsam.Values, in_graph: Sequence[int]) -> List[int]:
        if not in_graph:
            return []
        inlier = self._inlier_mask(self.residuals.chi2(estimate))
        rows = self.residuals.row_of
        flipped = []
        for index in in_graph:
            row = rows.get(index)
            if row is None:
                continue
            want = INLIER if inlier[row] else NULL
            if self.component.get(index) != want:
                self.component[index] = want
                flipped.append(index)
        return flipped

    def objective_offset(self, in_graph: Collection[int]) -> float:
        """Each null component's -log w - 0.5 d log(scale) (see the module docstring; the inlier's
        terms are the common zero): the factors' error is only the 0.5 scale chi2."""
        nulls = sum(1 for index in in_graph if self.component.get(index) == NULL)
        return nulls * (-math.log(self.weight) - 0.5 * self.dof * math.log(self.scale))

    def state(self) -> Dict[int, int]:
        return dict(self.component)

    def set_state(self, state: Dict[int, int]) -> None:
        self.component = dict(state)

    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        row = self.residuals.row_of.get(lc.index)
        if not in_graph or row is None:
            return _PENDING
        return _ACCEPT if self.residuals.chi2(estimate)[row] <= self.bound else _REJECT
