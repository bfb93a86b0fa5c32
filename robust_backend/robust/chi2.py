"""chi2 bounds of RRR's tests (no scipy on a stock ROS machine): the regularised incomplete gamma
function, its inverse by bisection, Wilson-Hilferty for many degrees of freedom."""
from __future__ import annotations

import functools
import math


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x): series below a + 1, continued fraction above."""
    if x <= 0.0:
        return 0.0
    log_front = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        for _ in range(100000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return min(1.0, total * math.exp(log_front))
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 100000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return max(0.0, 1.0 - math.exp(log_front) * h)


def chi2_cdf(x: float, dof: float) -> float:
    return _gamma_p(0.5 * dof, 0.5 * x)


@functools.lru_cache(maxsize=64)
def normal_quantile(p: float) -> float:
    """z with Phi(z) = p, by bisection on erfc."""
    lo, hi = -40.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 0.5 * math.erfc(-mid / math.sqrt(2.0)) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


#: Above this many degrees of freedom the Wilson-Hilferty cube-root normal approximation is used
#: (relative error < 1e-5 there; the exact bisection costs milliseconds at such dof).
WILSON_HILFERTY_DOF = 1000


@functools.lru_cache(maxsize=100000)
def chi2_quantile(p: float, dof: int) -> float:
    """x with P(chi2_dof <= x) = p: bisection on the exact CDF (no scipy here), or
    Wilson-Hilferty for large dof."""
    if not 0.0 < p < 1.0 or dof <= 0:
        raise ValueError(f"chi2 quantile needs 0 < p < 1 and dof > 0, got p={p}, dof={dof}")
    if dof > WILSON_HILFERTY_DOF:
        h = 2.0 / (9.0 * dof)
        return dof * (1.0 - h + normal_quantile(p) * math.sqrt(h)) ** 3
    lo, hi = 0.0, dof + 10.0 * math.sqrt(2.0 * dof) + 10.0
    while chi2_cdf(hi, dof) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)
