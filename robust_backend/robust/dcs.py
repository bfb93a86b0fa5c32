"""`dcs`: Dynamic Covariance Scaling (Agarwal, Tipaldi, Spinello, Stachniss, Burgard, ICRA 2013).

Each loop closure is a native ``BetweenFactor`` with GTSAM's robust noise model
``Robust.Create(mEstimator.DCS.Create(phi), gaussian)`` (``dcs.phi``, default 1): no Python in
the solver. DCS is SC with the switch eliminated in closed form: the loop closure's error is
scaled by ``s = min(1, 2 Phi / (Phi + chi2))``, chi2 its squared Mahalanobis error.

GTSAM's ``DCS::weight(d)`` takes the whitened error norm ``d = sqrt(chi2)`` and returns the IRLS
weight that multiplies the *information*: ``(2 Phi / (Phi + d^2))^2`` when ``d^2 > Phi``, else 1,
i.e. ``s^2``. The weight reported here is the scale itself, ``s = sqrt(DCS.weight(sqrt(chi2)))``,
evaluated at the current estimate (the factor's own weight is refreshed only when iSAM2
relinearises it); accepted iff ``s >= dcs.threshold``.
"""
from __future__ import annotations

from typing import Any, Dict, List, Mapping

import gtsam
import numpy as np

from . import params as P
from .base import Decision, LoopClosure, RobustMode, State, between_factor, pose_key
from .residuals import Residuals

DEFAULTS: Dict[str, Any] = {"dcs.phi": 1.0, "dcs.threshold": 0.5}
#: The parameter table's descriptions (docs/parameters.md; parameters.py reads them).
DESCRIPTIONS: Dict[str, str] = {
    "dcs.phi": "DCS kernel parameter Phi",
    "dcs.threshold": "DCS: a loop closure is accepted iff its scale >= this",
}

_VALIDATORS = {
    "dcs.phi": lambda k, v: P.number(k, v, low=0.0, low_open=True),
    "dcs.threshold": lambda k, v: P.number(k, v, low=0.0, high=1.0),
}


def dcs_scale(chi2, phi: float):
    """s = min(1, 2 phi / (phi + chi2)), elementwise for arrays."""
    return np.minimum(1.0, 2.0 * phi / (phi + np.asarray(chi2, dtype=float)))


class DynamicCovarianceScalingMode(RobustMode):
    name = "dcs"
    decisions_follow_estimate = True

    def __init__(self, dim: int, params: Mapping[str, Any] | None = None) -> None:
        super().__init__(dim, params)
        cfg = P.read("dcs", params, DEFAULTS, _VALIDATORS)
        self.phi = cfg["dcs.phi"]
        self.threshold = cfg["dcs.threshold"]
        self.estimator = gtsam.noiseModel.mEstimator.DCS.Create(self.phi)
        self.residuals = Residuals(dim)
        self._scale_cache = (None, np.zeros(0))

    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        self.residuals.add(lc)
        e = lc.edge
        robust = gtsam.noiseModel.Robust.Create(self.estimator, noise)
        return [between_factor(e, robust, pose_key(e.source), pose_key(e.target))], gtsam.Values()

    def scales(self, estimate: gtsam.Values) -> np.ndarray:
        cached, scales = self._scale_cache
        if cached is estimate and len(scales) == len(self.residuals):
            return scales
        scales = dcs_scale(self.residuals.chi2(estimate), self.phi)
        self._scale_cache = (estimate, scales)
        return scales

    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        row = self.residuals.row_of.get(lc.index)
        if not in_graph or row is None:
            return Decision(State.PENDING, 0.0)
        s = float(self.scales(estimate)[row])
        return Decision(State.ACCEPTED if s >= self.threshold else State.REJECTED, s)
