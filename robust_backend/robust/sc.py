"""`sc`: Switchable Constraints (Sünderhauf & Protzel, IROS 2012), as in Vertigo.

Every loop closure i -> j gets a switch variable ``s`` (key ``aux_key(lc.index)``, a GTSAM
``double``: ``Values.insert(key, float)`` / ``atDouble``, tangent dimension 1) and two factors:

* the switched loop closure, a ``gtsam.CustomFactor`` on (x_i, x_j, s) with the loop closure's
  own Gaussian noise model: ``e = psi(s) * r``, ``r = z.localCoordinates(x_i.between(x_j))``
  (GTSAM's BetweenFactor error, i.e. ``Logmap(z^-1 x_i^-1 x_j)``); whitening is linear, so the
  whitened error is ``psi(s)`` times the whitened between error;
* the switch prior, a native ``PriorFactorDouble`` (mean 1, std ``sc.xi``).

Switch functions (``sc.switch_function``):

* ``linear`` (default, the paper's): ``psi(s) = clamp(s, 0, 1)``, switch initial value and prior
  mean 1. **Holding the switch to [0, 1].** Vertigo clamps the *stored* value after every step
  (g2o ``oplusImpl`` / GTSAM ``retract``) and always reports the linear function's derivative (1).
  A Python value type with a clamping retract is impossible here, and iSAM2's linearisation
  point cannot be edited, so the clamp is applied where the value is *used*: the factor evaluates
  at ``clamp(s, 0, 1)`` and, like Vertigo, differentiates the linear function
  (``de/ds = r``, "straight-through"). So a switch that a Gauss-Newton step overshoots below 0
  switches its loop closure fully off (no pull on the poses) yet keeps a gradient that lets the
  prior bring it back; one overshot above 1 never amplifies its loop closure beyond its own
  information. With the exact derivative of the clamp (0 outside [0, 1]) a switch overshot below
  0 would see only its prior and jump straight back to 1 on the next step (an oscillation); the
  unclamped linear function lets a false loop closure that overshoots to s < 0 act with weight
  s^2 > 0 again. The raw value can therefore leave [0, 1] transiently; the reported weight is
  ``clamp(s, 0, 1)``, and every fixed point of the iteration lies inside (0, 1] (at fixed poses the
  optimum is ``s = 1 / (1 + Xi^2 chi^2)``).
* ``sigmoid``: ``psi(s) = 1 / (1 + exp(-s))``, s held to [-10, 10] like Vertigo's
  ``SwitchVariableSigmoid`` (clamped the same way as the linear switch, with
  ``dpsi/ds = psi (1 - psi)`` at the clamped value); initial value and prior mean 1, as the
  linear switch (so a loop closure with no error has weight psi(1) = 0.73). Vertigo starts its
  sigmoid switch at 10, where psi' = 4.5e-5: measured here, such a switch never leaves 10 under
  iSAM2 (the poses absorb the outliers, RMSE as gauss on the synthetic square of
  ``test_robust_modes.py``); mean 3 still keeps two of four gross outliers, mean 2 or 1 rejects all.

Jacobians (derived, and checked against central differences in ``test/test_robust_jacobians.py``)::

    b = between(x_i, x_j)      db/dx_i = Hb1 = -Ad(b^-1),  db/dx_j = Hb2 = I     (GTSAM)
    r = Local(z, b)            dr/db   = Hl  = Jr^-1(r)                          (GTSAM)
    e = psi(s) r               de/dx_i = psi(s) Hl Hb1,  de/dx_j = psi(s) Hl Hb2,  de/ds = psi'(s) r

(Vertigo's GTSAM factor sets ``H3 = error`` *after* scaling the error by s, i.e. ``s r`` instead
of ``r``: that is the chain-rule mistake avoided here.)

Decision: weight = ``psi(clamp(s))`` in [0, 1]; accepted iff weight >= ``sc.threshold``. The
switches move with the estimate, so ``decisions_follow_estimate``. Only the switched factor is
Python; odometry and the switch priors are native.
"""
from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping

import gtsam
import numpy as np

from . import params as P
from .base import Decision, LoopClosure, RobustMode, State, aux_key, pose_key

DEFAULTS: Dict[str, Any] = {"sc.xi": 1.0, "sc.threshold": 0.5, "sc.switch_function": "linear"}
#: The README's parameter table (parameters.py reads it).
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
