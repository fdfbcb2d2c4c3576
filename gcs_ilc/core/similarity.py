"""Diagonal similarity of finite-trial filters: D F D^-1 with D = diag(r^t), matrix-free.

The lifted map of an LTI filter on an N-sample trial is Toeplitz plus corrections at the
trial's ends. Under model mismatch the map M = Q(1 - LP) of Algorithm 1 is strongly non-normal:
its eigenvectors decay exponentially along the trial, so their eigenvalues are exponentially
ill-conditioned in N (LAPACK on the dense matrix at N = 600 moves ρ by 1e-2 when M is
transposed). The similarity D M D^-1 has the same eigenvalues; with r near the eigenvectors'
decay per sample it is nearly normal and its eigenvalues are well conditioned.

D F D^-1 is applied without forming D (r^N under- or overflows for long trials): every causal
piece b(z^-1)/a(z^-1) becomes b(r z^-1)/a(r z^-1), every backward (anti-causal) pass the same
with 1/r, and the edge rules' initial states and reflections are scaled to match.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from .filters import Filter, Series, Sum, TransferFunction, ZeroPhase, _as_trial, _default_padlen

__all__ = ["scaled_apply", "scale_bounds"]


def _powers(r: float, n: int) -> np.ndarray:
    return r ** np.arange(n, dtype=float)


def _scaled_sos(sos: np.ndarray, r: float) -> np.ndarray:
    out = np.array(sos, dtype=float)
    out[:, [1, 4]] *= r
    out[:, [2, 5]] *= r * r
    return out


def _scaled_zi(sos: np.ndarray, r: float) -> np.ndarray:
    """Initial state of the scaled sections whose free response is r^t times the original's
    (direct form II transposed: the second state of each section scales by r)."""
    zi = np.array(signal.sosfilt_zi(sos), dtype=float)
    zi[:, 1] *= r
    return zi


def _hold_pass(sos, sos_r, zi_r, x):
    """sosfilt from the steady state of x[0] (scaled sections, scaled state)."""
    zi = zi_r.reshape(zi_r.shape + (1,) * (x.ndim - 1)) * x[0]
    return signal.sosfilt(sos_r, x, axis=0, zi=zi)[0]


def _zero_phase(f: ZeroPhase, x: np.ndarray, r: float) -> np.ndarray:
    sos = f._sos
    fwd, bwd = _scaled_sos(sos, r), _scaled_sos(sos, 1.0 / r)
    if f.edge == "zero":
        y = signal.sosfilt(fwd, x, axis=0)
        return signal.sosfilt(bwd, y[::-1], axis=0)[::-1]
    n = x.shape[0]
    ext = x
    pad = 0
    if f.edge in ("odd", "even"):
        pad = _default_padlen(sos)
        if n <= pad:
            raise ValueError(f"a trial must have more than {pad} samples for edge {f.edge}")
        # the reflections in scaled coordinates X(t) = r^t u(t): index -k holds
        # r^(-2k) x[k] (even) or 2 r^(-k) x[0] - r^(-2k) x[k] (odd); index N-1+k likewise
        k = np.arange(1, pad + 1, dtype=float)
        shape = (pad,) + (1,) * (x.ndim - 1)
        left = (r ** (-2 * k))[::-1].reshape(shape) * x[pad:0:-1]
        right = (r ** (2 * k)).reshape(shape) * x[-2 : -(pad + 2) : -1]
        if f.edge == "odd":
            left = 2.0 * (r ** (-k))[::-1].reshape(shape) * x[:1] - left
            right = 2.0 * (r**k).reshape(shape) * x[-1:] - right
        ext = np.concatenate([left, x, right], axis=0)
    y = _hold_pass(sos, fwd, _scaled_zi(sos, r), ext)
    w = _hold_pass(sos, bwd, _scaled_zi(sos, 1.0 / r), y[::-1])[::-1]
    return w[pad : pad + n] if pad else w


def _transfer(f: TransferFunction, x: np.ndarray, r: float) -> np.ndarray:
    k = _powers(r, max(len(f.num), len(f.den)))
    g = TransferFunction(np.asarray(f.num) * k[: len(f.num)], np.asarray(f.den) * k[: len(f.den)])
    d = f.lead
    if d == 0:
        return g.apply(x)
    shape = (d,) + (1,) * (x.ndim - 1)
    held = (r ** np.arange(1, d + 1, dtype=float)).reshape(shape) * x[-1:]
    return r ** (-d) * g.apply(np.concatenate([x, held], axis=0))[d:]


def scaled_apply(f: Filter, x, r: float) -> np.ndarray:
    """D F D^-1 x, D = diag(r^t), t = 0..N-1 (x of shape (N,) or (N, M))."""
    x = _as_trial(x)
    if r == 1.0:
        return f.apply(x)
    if isinstance(f, TransferFunction):
        return _transfer(f, x, r)
    if isinstance(f, ZeroPhase):
        return _zero_phase(f, x, r)
    if isinstance(f, Series):
        y = x
        for g in reversed(f.factors):
            y = scaled_apply(g, y, r)
        return y
    if isinstance(f, Sum):
        out = np.zeros_like(x)
        for c, g in f.terms:
            out = out + c * scaled_apply(g, x, r)
        return out
    raise TypeError(f"no scaled form for {type(f).__name__}")


def _poles(f: Filter) -> tuple[float, float]:
    """(largest pole modulus of the causal passes, of the backward passes)."""
    if isinstance(f, TransferFunction):
        p = f.poles
        return (float(np.max(np.abs(p))) if p.size else 0.0), 0.0
    if isinstance(f, ZeroPhase):
        sos = f._sos
        p = np.concatenate([np.roots(row[3:]) for row in sos]) if len(sos) else np.zeros(0)
        m = float(np.max(np.abs(p))) if p.size else 0.0
        return m, m
    parts = f.factors if isinstance(f, Series) else [g for _, g in f.terms]
    fwd = [_poles(g) for g in parts]
    return max(a for a, _ in fwd), max(b for _, b in fwd)


def scale_bounds(f: Filter) -> tuple[float, float]:
    """The open interval of r for which every scaled piece stays stable: r > (backward poles)
    and r < 1 / (causal poles)."""
    causal, backward = _poles(f)
    lo = backward
    hi = np.inf if causal == 0.0 else 1.0 / causal
    return lo, hi


# --- the symbol: the Toeplitz part's transfer function, off the unit circle ---------------
def _tf_symbol(num, den, lead, z):
    """z^lead num(1/z) / den(1/z) and its first two derivatives in z."""

    def laurent(coefs, shift):
        v = d1 = d2 = 0.0
        for k, c in enumerate(coefs):
            p = shift - k
            v = v + c * z**p
            d1 = d1 + c * p * z ** (p - 1)
            d2 = d2 + c * p * (p - 1) * z ** (p - 2)
        return v, d1, d2

    n0, n1, n2 = laurent(num, lead)
    a0, a1, a2 = laurent(den, 0)
    q0 = n0 / a0
    q1 = (n1 - q0 * a1) / a0
    q2 = (n2 - 2.0 * q1 * a1 - q0 * a2) / a0
    return q0, q1, q2


def symbol(f: Filter, z) -> tuple:
    """(f(z), f'(z), f''(z)) of the filter's Toeplitz part: for a trial x_t = z^t far from the
    ends, F x = f(z) x. A zero-phase piece has f(z) = F(z) F(1/z) (|F|^2 on the circle)."""
    z = np.asarray(z, dtype=complex)
    if isinstance(f, TransferFunction):
        return _tf_symbol(f.num, f.den, f.lead, z)
    if isinstance(f, ZeroPhase):
        a0, a1, a2 = symbol(f.inner, z)
        w = 1.0 / z
        b0, b1, b2 = symbol(f.inner, w)
        g0, g1, g2 = b0, -b1 * w**2, b2 * w**4 + 2.0 * b1 * w**3
        return a0 * g0, a1 * g0 + a0 * g1, a2 * g0 + 2.0 * a1 * g1 + a0 * g2
    if isinstance(f, Series):
        out = (np.ones_like(z), np.zeros_like(z), np.zeros_like(z))
        for g in f.factors:
            b0, b1, b2 = symbol(g, z)
            a0, a1, a2 = out
            out = (a0 * b0, a1 * b0 + a0 * b1, a2 * b0 + 2.0 * a1 * b1 + a0 * b2)
        return out
    if isinstance(f, Sum):
        out = [np.zeros_like(z)] * 3
        for c, g in f.terms:
            out = [o + c * s for o, s in zip(out, symbol(g, z), strict=True)]
        return tuple(out)
    raise TypeError(f"no symbol for {type(f).__name__}")
