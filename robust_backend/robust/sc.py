"""`sc`: Switchable Constraints (Sünderhauf & Protzel, IROS 2012), as in Vertigo.

Every loop closure i -> j gets a switch variable ``s`` (key ``aux_key(lc.index)``, a GTSAM
``double``) and two factors: the switched loop closure ``e = psi(s) * r``, a ``gtsam.CustomFactor``
on (x_i, x_j, s) with the loop closure's own noise model (``r`` = GTSAM's BetweenFactor error), and
a native switch prior ``PriorFactorDouble`` (mean 1, std ``sc.xi``). ``sc.switch_function``:
``linear`` (the paper's, ``psi(s) = clamp(s, 0, 1)``: clamped where the value is used and, like
Vertigo, differentiated as the linear function) or ``sigmoid``.

Decision: weight = ``psi(clamp(s))`` in [0, 1]; accepted iff weight >= ``sc.threshold``. The
switches move with the estimate, so ``decisions_follow_estimate``. Only the switched factor is
Python; odometry and the switch priors are native.

Why the clamp sits where it does, the sigmoid's start value (measured) and the Jacobians (checked
in ``test/test_robust_jacobians.py``): docs/modes.md, "sc: the model in code".
"""
from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping

import gtsam
import numpy as np

from . import params as P
from .base import Decision, LoopClosure, RobustMode, State, aux_key, pose_key

DEFAULTS: Dict[str, Any] = {"sc.xi": 1.0, "sc.threshold": 0.5, "sc.switch_function": "linear"}
#: The parameter table's descriptions (docs/parameters.md; parameters.py reads them).
DESCRIPTIONS: Dict[str, str] = {
    "sc.xi": "SC switch prior sigma Xi (paper: 1)",
    "sc.threshold": "SC: a loop closure is accepted iff its switch weight >= this",
    "sc.switch_function": "SC switch function: linear (paper) | sigmoid",
}
SWITCH_FUNCTIONS = ("linear", "sigmoid")
SIGMOID_LIMIT = 10.0  # Vertigo's SwitchVariableSigmoid range

_VALIDATORS = {
    "sc.xi": lambda k, v: P.number(k, v, low=0.0, low_open=True),
    "sc.threshold": lambda k, v: P.number(k, v, low=0.0, high=1.0),
    "sc.switch_function": lambda k, v: P.choice(k, v, SWITCH_FUNCTIONS),
}


def psi_linear(s: float) -> tuple[float, float]:
    """Clamped linear switch: value clamp(s, 0, 1) and the linear function's derivative (1)."""
    return (0.0 if s < 0.0 else 1.0 if s > 1.0 else s), 1.0


def psi_sigmoid(s: float) -> tuple[float, float]:
    """Sigmoid switch at s clamped to [-10, 10]: value and derivative psi (1 - psi)."""
    c = -SIGMOID_LIMIT if s < -SIGMOID_LIMIT else SIGMOID_LIMIT if s > SIGMOID_LIMIT else s
    v = 1.0 / (1.0 + math.exp(-c))
    return v, v * (1.0 - v)


def switched_error_function(measurement, dim: int, psi):
    """The CustomFactor error function e = psi(s) * Local(z, between(x_i, x_j)) on keys (i, j, s)."""
    d = 3 if dim == 2 else 6
    at = gtsam.Values.atPose2 if dim == 2 else gtsam.Values.atPose3
    hb1 = np.zeros((d, d), order="F")
    hb2 = np.zeros((d, d), order="F")
    hl = np.zeros((d, d), order="F")
    z = measurement

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians):
        keys = this.keys()
        xi = at(values, keys[0])
        xj = at(values, keys[1])
        w, dw = psi(values.atDouble(keys[2]))
        if jacobians is None:
            return w * z.localCoordinates(xi.between(xj))
        b = xi.between(xj, hb1, hb2)
        r = z.localCoordinates(b, None, hl)
        jacobians[0] = w * (hl @ hb1)
        jacobians[1] = w * (hl @ hb2)
        jacobians[2] = (dw * r).reshape(d, 1)
        return w * r

    return error


class SwitchableConstraintsMode(RobustMode):
    name = "sc"
    decisions_follow_estimate = True

    def __init__(self, dim: int, params: Mapping[str, Any] | None = None) -> None:
        super().__init__(dim, params)
        cfg = P.read("sc", params, DEFAULTS, _VALIDATORS)
        self.xi = cfg["sc.xi"]
        self.threshold = cfg["sc.threshold"]
        self.switch_function = cfg["sc.switch_function"]
        self.psi = psi_linear if self.switch_function == "linear" else psi_sigmoid
        self.prior_mean = 1.0
        self._prior_noise = gtsam.noiseModel.Isotropic.Sigma(1, self.xi)

    def factors(self, lc: LoopClosure, noise: gtsam.noiseModel.Base) -> tuple[List[gtsam.NonlinearFactor], gtsam.Values]:
        e = lc.edge
        s = aux_key(lc.index)
        switched = gtsam.CustomFactor(noise, [pose_key(e.source), pose_key(e.target), s],
                                      switched_error_function(e.measurement, self.dim, self.psi))
        prior = gtsam.PriorFactorDouble(s, self.prior_mean, self._prior_noise)
        values = gtsam.Values()
        values.insert(s, self.prior_mean)
        return [switched, prior], values

    def weight(self, switch_value: float) -> float:
        return self.psi(switch_value)[0]

    def decide(self, lc: LoopClosure, estimate: gtsam.Values, in_graph: bool) -> Decision:
        key = aux_key(lc.index)
        if not in_graph or not estimate.exists(key):
            return Decision(State.PENDING, 0.0)
        w = self.psi(estimate.atDouble(key))[0]
        return Decision(State.ACCEPTED if w >= self.threshold else State.REJECTED, w)
