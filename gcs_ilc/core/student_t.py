"""Student's t quantile for an integer number of degrees of freedom, without scipy.stats.

The noise-robust rule scales the norms' measured spread by t_{M-1} / z (core.learning,
``effective_noise_std``). ``scipy.stats`` answers that, but importing it costs about 0.75 s of
wall, a quarter of the default mission's whole ``gcs-ilc fly``, and it was imported between
trials 0 and 1. The quantile is computed here from the regularized incomplete beta function,

    P(T > t) = I_x(nu / 2, 1 / 2) / 2,  x = nu / (nu + t^2),  t >= 0,

its continued fraction evaluated by the modified Lentz method, and inverted by Newton's method
on log P(T > t). Against ``scipy.stats.t.isf``: relative error below 1e-12 up to nu = 100 and
below 1e-11 up to nu = 10^5 (tests/core/test_student_t.py); the rule needs nu up to a few tens.
"""

from __future__ import annotations

import math

_TINY = 1e-300
_MAX_TERMS = 10_000
_MAX_NEWTON_STEPS = 100
_LOG_SQRT_PI = 0.5 * math.log(math.pi)  # log Gamma(1/2)


def normal_sf(z: float) -> float:
    """P(Z > z) for a standard normal Z."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def _log_gamma_ratio_half(a: float) -> float:
    """log(Gamma(a + 1/2) / Gamma(a)); for large a from its asymptotic series (Stirling's,
    with the Bernoulli polynomials at 1/2 and 0), where lgamma's difference loses digits."""
    if a < 25.0:
        return math.lgamma(a + 0.5) - math.lgamma(a)
    inv = 1.0 / a
    inv2 = inv * inv
    tail = inv2 * (-1.0 / 640.0 + inv2 * 17.0 / 14336.0)
    series = inv * (-1.0 / 8.0 + inv2 * (1.0 / 192.0 + tail))
    return 0.5 * math.log(a) + series


def _continued_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (modified Lentz), for x < (a + 1) / (a + b + 2),
    where it converges in O(sqrt(max(a, b))) terms."""
    c = 1.0
    d = 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, _MAX_TERMS):
        for aa in (
            m * (b - m) * x / ((a - 1.0 + 2 * m) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 1.0 + 2 * m)),
        ):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > _TINY else _TINY)
            c = 1.0 + aa / c
            c = c if abs(c) > _TINY else _TINY
            h *= d * c
        if abs(d * c - 1.0) <= 1e-16:
            return h
    raise ArithmeticError(f"I_x({a}, {b}) at x = {x}: the continued fraction did not converge")


def t_sf(t: float, dof: int) -> float:
    """P(T > t) for Student's T with ``dof`` degrees of freedom, t >= 0."""
    a, b = dof / 2.0, 0.5
    x = dof / (dof + t * t)
    y = t * t / (dof + t * t)  # 1 - x, without the cancellation
    if y == 0.0:
        return 0.5
    log_front = _log_gamma_ratio_half(a) - _LOG_SQRT_PI
    log_front += -a * math.log1p(t * t / dof) + b * math.log(y)
    if x < (a + 1.0) / (a + b + 2.0):
        return 0.5 * math.exp(log_front) * _continued_fraction(a, b, x) / a
    return 0.5 - 0.5 * math.exp(log_front) * _continued_fraction(b, a, y) / b


def t_pdf(t: float, dof: int) -> float:
    """The density of Student's T with ``dof`` degrees of freedom."""
    log_norm = _log_gamma_ratio_half(dof / 2.0) - 0.5 * math.log(dof * math.pi)
    return math.exp(log_norm - (dof + 1) / 2.0 * math.log1p(t * t / dof))


def t_isf(p: float, dof: int) -> float:
    """t with P(T > t) = p, for Student's T with ``dof`` (an integer >= 1) degrees of
    freedom: ``scipy.stats.t.isf(p, dof)``."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p: expected 0 < p < 1, got {p!r}")
    if int(dof) != dof or dof < 1:
        raise ValueError(f"dof: expected an integer >= 1, got {dof!r}")
    dof = int(dof)
    if p > 0.5:
        return -t_isf(1.0 - p, dof)
    if p == 0.5:
        return 0.0
    if dof == 1:  # Cauchy
        return 1.0 / math.tan(math.pi * p)
    if dof == 2:  # P(T > t) = (1 - t / sqrt(2 + t^2)) / 2
        return (1.0 - 2.0 * p) / math.sqrt(2.0 * p * (1.0 - p))
    log_p = math.log(p)
    t = math.sqrt(-2.0 * log_p)  # above the normal quantile, at or below t's for p < 0.5
    for _ in range(_MAX_NEWTON_STEPS):
        sf = t_sf(t, dof)
        step = (math.log(sf) - log_p) * sf / t_pdf(t, dof)  # Newton on log P(T > t)
        t_next = t + step if t + step > 0.0 else t / 2.0
        if abs(t_next - t) <= 1e-12 * t_next:  # quadratic: one more step reaches rounding
            sf = t_sf(t_next, dof)
            return t_next + (math.log(sf) - log_p) * sf / t_pdf(t_next, dof)
        t = t_next
    raise ArithmeticError(f"t quantile at p = {p}, dof = {dof}: Newton's method did not converge")
