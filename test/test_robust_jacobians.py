"""The hand-derived Jacobians of the Python factors (SC's switched loop closure) against central
differences, in SE(2) and SE(3), for the linear (clamped) and the sigmoid switch."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from robust_backend.robust.base import aux_key, gaussian_noise, pose_key
from robust_backend.robust.sc import psi_linear, psi_sigmoid, switched_error_function

KI, KJ, KS = pose_key(3), pose_key(17), aux_key(5)
DELTA = 1e-6


def poses(dim: int, seed: int):
    rng = np.random.default_rng(seed)
    if dim == 2:
        def make():
            x, y = rng.normal(0.0, 3.0, 2)
            return gtsam.Pose2(float(x), float(y), float(rng.uniform(-3.0, 3.0)))
    else:
        def make():
            return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0.0, 0.8, 3)), rng.normal(0.0, 3.0, 3))
    xi, xj = make(), make()
    # a measurement near the truth but not equal to it, so the error is neither zero nor huge
    d = 3 if dim == 2 else 6
    z = xi.between(xj).retract(rng.normal(0.0, 0.3, d))
    return xi, xj, z


def evaluate(fn, xi, xj, s, with_jacobians=True):
    values = gtsam.Values()
    if isinstance(xi, gtsam.Pose2):
        values.insert(KI, xi)
        values.insert(KJ, xj)
    else:
        values.insert(KI, xi)
        values.insert(KJ, xj)
    values.insert(KS, float(s))
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 if isinstance(xi, gtsam.Pose2) else 6), [KI, KJ, KS], fn)
    if not with_jacobians:
        return fn(factor, values, None)
    jac = [None, None, None]
    err = fn(factor, values, jac)
    return err, jac


def numerical(fn, xi, xj, s):
    h_i = numericalDerivative11(lambda x: evaluate(fn, x, xj, s, False), xi, DELTA)
    h_j = numericalDerivative11(lambda x: evaluate(fn, xi, x, s, False), xj, DELTA)
    h_s = numericalDerivative11(lambda x: evaluate(fn, xi, xj, float(np.asarray(x).ravel()[0]), False), float(s), DELTA)
    return h_i, h_j, h_s


def backward_switch_derivative(fn, xi, xj, s):
    """One-sided (from below) difference: the derivative of the linear switch at its upper end."""
    e0 = evaluate(fn, xi, xj, s, False)
    e1 = evaluate(fn, xi, xj, s - DELTA, False)
    return ((e0 - e1) / DELTA).reshape(-1, 1)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("s", [0.3, 0.999, 0.001, 0.5])
def test_linear_switch_interior_matches_central_differences(dim, seed, s):
    xi, xj, z = poses(dim, seed)
    fn = switched_error_function(z, dim, psi_linear)
    err, (a_i, a_j, a_s) = evaluate(fn, xi, xj, s)
    n_i, n_j, n_s = numerical(fn, xi, xj, s)
    np.testing.assert_allclose(a_i, n_i, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(a_j, n_j, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(a_s, n_s, atol=1e-6, rtol=1e-6)
    # the switch chain rule: de/ds is the *unscaled* between error (not s * r)
    np.testing.assert_allclose(a_s.ravel(), err / s, rtol=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", [0, 3])
def test_linear_switch_at_one(dim, seed):
    """s = 1 (the initial value) sits on the clamp's kink: poses by central differences, the
    switch by the one-sided difference from inside [0, 1] (the linear function's derivative)."""
    xi, xj, z = poses(dim, seed)
    fn = switched_error_function(z, dim, psi_linear)
    err, (a_i, a_j, a_s) = evaluate(fn, xi, xj, 1.0)
    n_i, n_j, _ = numerical(fn, xi, xj, 1.0)
    np.testing.assert_allclose(a_i, n_i, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(a_j, n_j, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(a_s, backward_switch_derivative(fn, xi, xj, 1.0), atol=1e-5, rtol=1e-5)
    # s = 1 is exactly GTSAM's native BetweenFactor error and Jacobians
    native = (gtsam.BetweenFactorPose2 if dim == 2 else gtsam.BetweenFactorPose3)(KI, KJ, z, gtsam.noiseModel.Unit.Create(3 if dim == 2 else 6))
    values = gtsam.Values()
    values.insert(KI, xi)
    values.insert(KJ, xj)
    np.testing.assert_allclose(err, native.unwhitenedError(values), atol=1e-12)
    a_native, _ = native.linearize(values).jacobian()
    d = 3 if dim == 2 else 6
    np.testing.assert_allclose(np.hstack([a_i, a_j]), a_native[:, : 2 * d], atol=1e-10)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("s", [1.2, 1.0 + 1e-4, -1e-4, -0.2])
def test_linear_switch_outside_box_is_clamped(dim, s):
    """Outside [0, 1] the factor evaluates at the clamped value: the pose Jacobians are the
    clamped ones (checked numerically), and de/ds keeps the linear function's derivative r
    (Vertigo's clamped switch variable; see sc.py) instead of the clamp's 0."""
    xi, xj, z = poses(dim, 4)
    fn = switched_error_function(z, dim, psi_linear)
    err, (a_i, a_j, a_s) = evaluate(fn, xi, xj, s)
    n_i, n_j, n_s = numerical(fn, xi, xj, s)
    clamped = min(max(s, 0.0), 1.0)
    r = evaluate(fn, xi, xj, 1.0, False)
    np.testing.assert_allclose(err, clamped * r, atol=1e-12)
    np.testing.assert_allclose(a_i, n_i, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(a_j, n_j, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(n_s, 0.0, atol=1e-8)  # the clamp itself is flat out there
    np.testing.assert_allclose(a_s.ravel(), r, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("s", [-3.0, 0.0, 0.3, 1.0, 4.0, 9.99])
def test_sigmoid_switch_matches_central_differences(dim, s):
    xi, xj, z = poses(dim, 5)
    fn = switched_error_function(z, dim, psi_sigmoid)
    err, (a_i, a_j, a_s) = evaluate(fn, xi, xj, s)
    n_i, n_j, n_s = numerical(fn, xi, xj, s)
    np.testing.assert_allclose(a_i, n_i, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(a_j, n_j, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(a_s, n_s, atol=1e-7, rtol=1e-6)
    p = 1.0 / (1.0 + np.exp(-s))
    np.testing.assert_allclose(a_s.ravel(), p * (1 - p) * err / p, rtol=1e-9)  # psi' r, psi' = psi(1-psi)


@pytest.mark.parametrize("dim", [2, 3])
def test_linearized_factor_is_whitened_by_the_loop_closure_noise(dim):
    """Inside the CustomFactor the loop closure's own (full) information whitens e = psi(s) r."""
    xi, xj, z = poses(dim, 6)
    d = 3 if dim == 2 else 6
    rng = np.random.default_rng(7)
    m = rng.normal(size=(d, d))
    info = m @ m.T + d * np.eye(d)
    noise = gaussian_noise(info)
    fn = switched_error_function(z, dim, psi_linear)
    values = gtsam.Values()
    values.insert(KI, xi)
    values.insert(KJ, xj)
    values.insert(KS, 0.4)
    factor = gtsam.CustomFactor(noise, [KI, KJ, KS], fn)
    a, b = factor.linearize(values).jacobian()
    err, (h_i, h_j, h_s) = evaluate(fn, xi, xj, 0.4)
    w = np.linalg.cholesky(info).T  # W^T W = info
    np.testing.assert_allclose(b, -w @ err, atol=1e-9)
    # JacobianFactor may rotate rows (QR of a full noise model): compare normal equations
    h = np.hstack([h_i, h_j, h_s])
    np.testing.assert_allclose(a.T @ a, h.T @ info @ h, rtol=1e-8, atol=1e-8)
    assert factor.error(values) == pytest.approx(0.5 * err @ info @ err, rel=1e-10)
