"""Discrete LTI filters on finite trials.

A filter is an operator on one trial's samples. Elementary pieces are transfer functions in
powers of z^-1 with an optional integer lead, and forward-backward (zero-phase) versions of
them; composites (series, sums, ``1 - X``, integer powers) are kept as expression trees and
applied piece by piece, never expanded into one high-order polynomial pair: expanding Δ of
design 4 (eq. (12)) that way and running ``lfilter`` on it is off by about 5 %.

Conventions for a finite trial of N samples (the operator every filter applies, and the one
its :meth:`Filter.lifted` matrix represents exactly):

- causal pieces run from zero initial state;
- a lead of d samples uses the input held at its last sample for the d samples past the end;
- a zero-phase piece filters forward then backward; its ``edge`` rule says what it assumes
  outside the trial (see :class:`ZeroPhase`).

Frequencies are in rad/sample (``w``) unless a name says ``_hz``.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from gcs_ilc.core import small_signal as signal  # scipy's arithmetic, not its import
from gcs_ilc.errors import FilterError

__all__ = [
    "Filter",
    "TransferFunction",
    "ZeroPhase",
    "Series",
    "Sum",
    "identity",
    "gain",
    "EDGE_RULES",
]

EDGE_RULES = ("hold", "zero", "odd", "even")


def _as_trial(x) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim not in (1, 2):
        raise ValueError(f"x must be 1-D (N,) or 2-D (N, M), got shape {x.shape}")
    if x.shape[0] == 0:
        raise ValueError("x must have at least one sample, got 0")
    return x


class Filter:
    """An LTI operator on finite trials. Compose with ``*`` (series: ``A * B`` applies B
    first), ``+``, ``-``, unary ``-``, a number on either side, and ``** n`` (n >= 0)."""

    def apply(self, x) -> np.ndarray:
        """Apply to one trial ``x`` of shape (N,), or to M trials at once, shape (N, M).
        Returns a new array (never ``x`` or a view of it): callers may change it in place."""
        raise NotImplementedError

    def freqresp(self, w) -> np.ndarray:
        """Frequency response at ``w`` rad/sample (the non-finite-trial, textbook one)."""
        raise NotImplementedError

    @property
    def is_causal(self) -> bool:
        """True when every piece is causal from zero state (lower-triangular Toeplitz)."""
        raise NotImplementedError

    def lifted(self, n_samples: int) -> np.ndarray:
        """The N x N matrix of this operator on an N-sample trial: ``F.lifted(N) @ x ==
        F.apply(x)``. O(N^2) memory: for analysis, not for applying."""
        return self.apply(np.eye(n_samples))

    def adjoint(self, y) -> np.ndarray:
        """The transpose on an N-sample trial: ``F.adjoint(y) == F.lifted(N).T @ y``, without
        forming the matrix (what an iterative norm solver needs)."""
        raise NotImplementedError

    def freqresp_hz(self, f_hz, sample_time_s: float) -> np.ndarray:
        return self.freqresp(2.0 * np.pi * np.asarray(f_hz, dtype=float) * sample_time_s)

    # --- algebra -------------------------------------------------------------------------
    def __mul__(self, other):
        other = _coerce(other)
        if other is NotImplemented:
            return NotImplemented
        return Series((self, other))

    def __rmul__(self, other):
        other = _coerce(other)
        if other is NotImplemented:
            return NotImplemented
        return Series((other, self))

    def __add__(self, other):
        other = _coerce(other)
        if other is NotImplemented:
            return NotImplemented
        return Sum(((1.0, self), (1.0, other)))

    def __radd__(self, other):
        other = _coerce(other)
        if other is NotImplemented:
            return NotImplemented
        return Sum(((1.0, other), (1.0, self)))

    def __sub__(self, other):
        other = _coerce(other)
        if other is NotImplemented:
            return NotImplemented
        return Sum(((1.0, self), (-1.0, other)))

    def __rsub__(self, other):
        other = _coerce(other)
        if other is NotImplemented:
            return NotImplemented
        return Sum(((1.0, other), (-1.0, self)))

    def __neg__(self):
        return Sum(((-1.0, self),))

    def __pow__(self, n):
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
            raise ValueError(f"filter power must be an integer >= 0, got {n!r}")
        if n == 0:
            return identity()
        if n == 1:
            return self
        return Series((self,) * int(n))


def _coerce(value):
    if isinstance(value, Filter):
        return value
    if isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool):
        return gain(float(value))
    return NotImplemented


@dataclass(frozen=True, eq=False)
class TransferFunction(Filter):
    """H(z) = z^lead * (num[0] + num[1] z^-1 + ...) / (den[0] + den[1] z^-1 + ...).

    Output at sample t uses input up to t + lead; past the trial's end the input is held at its
    last sample. ``den[0]`` must be non-zero (a causal recursion).
    """

    num: tuple
    den: tuple = (1.0,)
    lead: int = 0

    def __post_init__(self):
        num = tuple(float(v) for v in np.atleast_1d(np.asarray(self.num, dtype=float)))
        den = tuple(float(v) for v in np.atleast_1d(np.asarray(self.den, dtype=float)))
        if not num or not den:
            raise FilterError(f"num and den need at least one coefficient, got {num}, {den}")
        if not all(map(math.isfinite, num + den)):
            raise FilterError(f"coefficients must be finite, got num={num} den={den}")
        if den[0] == 0.0:
            raise FilterError(f"den[0] must be non-zero (causal recursion), got den={den}")
        if isinstance(self.lead, bool) or int(self.lead) != self.lead or self.lead < 0:
            raise FilterError(f"lead must be an integer >= 0, got {self.lead!r}")
        object.__setattr__(self, "num", num)
        object.__setattr__(self, "den", den)
        object.__setattr__(self, "lead", int(self.lead))
        object.__setattr__(self, "_sos", _to_sos(num, den))
        # a polynomial (FIR) runs as len(num) vector multiply-adds, not lfilter's per-sample dot
        fir = np.asarray(num) / den[0] if len(den) == 1 else None
        object.__setattr__(self, "_fir", fir)

    @property
    def poles(self) -> np.ndarray:
        return np.roots(self.den) if len(self.den) > 1 else np.zeros(0)

    @property
    def is_stable(self) -> bool:
        return bool(np.all(np.abs(self.poles) < 1.0))

    @property
    def is_causal(self) -> bool:
        return self.lead == 0

    def _causal(self, x: np.ndarray) -> np.ndarray:
        if self._fir is not None:
            return _fir(self._fir, x)
        if self._sos is None:
            return signal.lfilter(self.num, self.den, x, axis=0)
        return signal.sosfilt(self._sos, x, axis=0)

    @property
    def is_identity(self) -> bool:
        return self.lead == 0 and self.num == (1.0,) and self.den == (1.0,)

    def apply(self, x) -> np.ndarray:
        x = _as_trial(x)
        if self.lead == 0:
            return self._causal(x)
        if self._fir is not None:
            return _fir(self._fir, x, self.lead)
        held = np.repeat(x[-1:], self.lead, axis=0)
        return self._causal(np.concatenate([x, held], axis=0))[self.lead :]

    def adjoint(self, y) -> np.ndarray:
        y = _as_trial(y)
        n, d = y.shape[0], self.lead
        z = np.concatenate([np.zeros((d,) + y.shape[1:]), y], axis=0) if d else y
        w = self._causal(z[::-1])[::-1]  # a causal Toeplitz matrix's transpose: flip, filter, flip
        out = w[:n].copy()
        if d:
            out[n - 1] = out[n - 1] + w[n:].sum(axis=0)  # the held input past the end
        return out

    def freqresp(self, w) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        zinv = np.exp(-1j * w)
        b = np.polyval(self.num[::-1], zinv)
        a = np.polyval(self.den[::-1], zinv)
        return np.exp(1j * w * self.lead) * b / a


def _fir(b: np.ndarray, x: np.ndarray, lead: int = 0) -> np.ndarray:
    """y[t] = sum_k b[k] x[t + lead - k] from zero initial state, x held at its last sample past
    the end (what ``lfilter(b, [1], x, axis=0)`` gives, to rounding, on x extended by ``lead``
    held samples, then cut by ``lead``), in len(b) whole-array multiply-adds into one output
    through one scratch array: the same products, summed in the same order (the oldest tap
    first, onto zeros) as on the extended input, so the same bits."""
    n = x.shape[0]
    y = np.zeros_like(x)
    tmp = np.empty_like(x)
    for k in range(len(b) - 1, -1, -1):  # the oldest tap first, as lfilter sums
        if b[k] == 0.0:
            continue
        shift = lead - k  # y[t] += b[k] x[t + shift]: x[t + shift] past the end is x[-1]
        if shift >= 0:
            inside = max(n - shift, 0)
            if inside:
                np.multiply(x[shift:], b[k], out=tmp[:inside])
                y[:inside] += tmp[:inside]
            if inside < n:
                y[inside:] += b[k] * x[-1]
        elif -shift < n:
            np.multiply(x[: n + shift], b[k], out=tmp[: n + shift])
            y[-shift:] += tmp[: n + shift]
    return y


def _to_sos(num, den):
    """Second-order sections for recursions above order 2 (accuracy); None means lfilter."""
    return _sections(num, den) if len(den) > 3 else None


def _sections(num, den) -> np.ndarray:
    """The (n, 6) SOS array of num/den in powers of z^-1. Leading zeros of num (a delay) are
    kept as pure-delay sections: ``tf2sos`` would strip them and lose the delay."""
    num = np.asarray(num, dtype=float)
    nonzero = np.flatnonzero(num)
    delay = int(nonzero[0]) if nonzero.size else 0
    b, a = _same_length(num[delay:], np.asarray(den, dtype=float))
    if len(b) <= 3:
        sos = np.concatenate([np.pad(b, (0, 3 - len(b))), np.pad(a, (0, 3 - len(a)))]) / a[0]
        sos = sos[None, :]
    else:
        sos = signal.tf2sos(b, a)
    delays = [[0.0, 0.0, 1.0, 1.0, 0.0, 0.0]] * (delay // 2) + [[0.0, 1.0, 0.0, 1.0, 0.0, 0.0]] * (
        delay % 2
    )
    return np.vstack([sos, *[np.array([row]) for row in delays]])


def identity() -> TransferFunction:
    return TransferFunction((1.0,), (1.0,))


def gain(k: float) -> TransferFunction:
    return TransferFunction((float(k),), (1.0,))


@dataclass(frozen=True, eq=False)
class ZeroPhase(Filter):
    """Forward-backward application of a causal filter F: frequency response |F|^2, no phase.

    ``edge`` is what the two passes assume outside the trial:

    - ``hold`` (default): no padding; each pass starts in the steady state of its first input
      sample, as if that sample had been held forever (scipy ``sosfiltfilt(padtype=None)``).
      This keeps the finite-trial ILC iteration contractive where the frequency-domain checks
      say it should be (spectral radius 0.09 on the paper's scenario 1, against 1.28 when the
      trial is also padded with its held edge values before filtering).
    - ``zero``: no extension; both passes start from zero state.
    - ``odd`` / ``even``: scipy's reflection padding (``sosfiltfilt`` default length).
      ``odd`` with a one-step-lead inverse L can make the finite-trial iteration diverge
      although ||Q(1 - PL)||∞ < 1; ``gcs-ilc check`` computes the finite-trial truth.
    """

    inner: Filter
    edge: str = "hold"

    def __post_init__(self):
        if self.edge not in EDGE_RULES:
            raise FilterError(f"edge must be one of {', '.join(EDGE_RULES)}, got {self.edge!r}")
        sos = _sections_of(self.inner)
        if sos is None:
            raise FilterError(
                "a zero-phase filter needs a causal transfer function or a series of them"
            )
        object.__setattr__(self, "_sos", sos)
        poles = np.concatenate([np.roots(row[3:]) for row in sos]) if len(sos) else np.zeros(0)
        if poles.size and float(np.max(np.abs(poles))) >= 1.0:
            raise FilterError("a zero-phase filter must be stable")
        # the steady state per unit input of each section, computed once (hold edge rule)
        object.__setattr__(self, "_zi", signal.sosfilt_zi(sos))

    @property
    def is_causal(self) -> bool:
        return False

    def apply(self, x) -> np.ndarray:
        x = _as_trial(x)
        sos = self._sos
        if self.edge in ("odd", "even"):
            return signal.sosfiltfilt(sos, x, axis=0, padtype=self.edge)
        if self.edge == "zero":
            y = signal.sosfilt(sos, x, axis=0)
            return signal.sosfilt(sos, y[::-1], axis=0)[::-1]
        # hold: sosfiltfilt(sos, x, axis=0, padtype=None), with its initial states precomputed
        zi = self._zi.reshape(self._zi.shape + (1,) * (x.ndim - 1))
        y, _ = signal.sosfilt(sos, x, axis=0, zi=zi * x[:1])
        y, _ = signal.sosfilt(sos, y[::-1], axis=0, zi=zi * y[-1:])
        return y[::-1]

    def adjoint(self, y) -> np.ndarray:
        y = _as_trial(y)
        if self.edge == "zero":  # R T R T is symmetric
            return self.apply(y)
        sos, n = self._sos, y.shape[0]
        pad = 0 if self.edge == "hold" else _default_padlen(sos)
        if pad and n <= pad:
            raise ValueError(f"a trial must have more than {pad} samples for edge {self.edge}")
        m = n + 2 * pad
        v = np.zeros((m,) + y.shape[1:])
        v[pad : pad + n] = y
        h = signal.sosfilt(sos, np.zeros(m), zi=signal.sosfilt_zi(sos))[0]  # free response of zi
        hb = h[::-1]
        # backward pass B(u) = R T R u + R h u[-1];  B^T v = T v + e_last (R h . v)
        u = signal.sosfilt(sos, v, axis=0)
        u[-1] = u[-1] + np.tensordot(hb, v, axes=(0, 0))
        # forward pass F(x) = T x + h x[0];  F^T u = R T R u + e_0 (h . u)
        w = signal.sosfilt(sos, u[::-1], axis=0)[::-1]
        w[0] = w[0] + np.tensordot(h, u, axes=(0, 0))
        if not pad:
            return w
        out = w[pad : pad + n].copy()
        left, right = w[:pad], w[pad + n :]  # left[i] came from x[pad - i], right[i] from x[n-2-i]
        sign = -1.0 if self.edge == "odd" else 1.0
        out[1 : pad + 1] += sign * left[::-1]
        out[n - 1 - pad : n - 1] += sign * right[::-1]
        if self.edge == "odd":
            out[0] = out[0] + 2.0 * left.sum(axis=0)
            out[n - 1] = out[n - 1] + 2.0 * right.sum(axis=0)
        return out

    def freqresp(self, w) -> np.ndarray:
        return np.abs(self.inner.freqresp(w)) ** 2 + 0j


def _default_padlen(sos: np.ndarray) -> int:
    """scipy ``sosfiltfilt``'s default reflection length for these sections."""
    ntaps = 2 * len(sos) + 1
    ntaps -= min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * ntaps


def _sections_of(f: Filter):
    """The (n, 6) SOS array of a causal TF or a series of them, or None."""
    if isinstance(f, TransferFunction):
        return None if f.lead != 0 else _sections(f.num, f.den)
    if isinstance(f, Series):
        parts = [_sections_of(g) for g in f.factors]
        if any(p is None for p in parts):
            return None
        return np.vstack(parts)
    return None


def _is_identity(f: Filter) -> bool:
    return isinstance(f, TransferFunction) and f.is_identity


def _same_length(b, a):
    n = max(len(b), len(a))
    return np.pad(np.asarray(b), (0, n - len(b))), np.pad(np.asarray(a), (0, n - len(a)))


@dataclass(frozen=True, eq=False)
class Series(Filter):
    """factors[0] * factors[1] * ...: the last factor is applied first."""

    factors: tuple

    def __post_init__(self):
        flat = []
        for f in self.factors:
            flat.extend(f.factors if isinstance(f, Series) else (f,))
        object.__setattr__(self, "factors", tuple(flat))

    @property
    def is_causal(self) -> bool:
        return all(f.is_causal for f in self.factors)

    def apply(self, x) -> np.ndarray:
        y = _as_trial(x)
        applied = False
        for f in reversed(self.factors):
            if not _is_identity(f):
                y, applied = f.apply(y), True
        return y if applied else y.copy()

    def adjoint(self, y) -> np.ndarray:
        y = _as_trial(y)
        for f in self.factors:
            y = f.adjoint(y)
        return y

    def freqresp(self, w) -> np.ndarray:
        out = np.ones_like(np.asarray(w, dtype=float), dtype=complex)
        for f in self.factors:
            out = out * f.freqresp(w)
        return out


@dataclass(frozen=True, eq=False)
class Sum(Filter):
    """sum_i c_i * F_i, given as ((c_1, F_1), (c_2, F_2), ...)."""

    terms: tuple

    def __post_init__(self):
        flat = []
        for c, f in self.terms:
            if isinstance(f, Sum):
                flat.extend((c * ci, fi) for ci, fi in f.terms)
            else:
                flat.append((float(c), f))
        object.__setattr__(self, "terms", tuple(flat))
        # each term as the factors it applies, first applied first (identities dropped, as
        # Series.apply skips them), and the leading runs of factors two or more terms share
        chains = []
        for _, f in flat:
            factors = f.factors if isinstance(f, Series) else (f,)
            chains.append(tuple(g for g in reversed(factors) if not _is_identity(g)))
        runs = Counter(_run_key(ch, j) for ch in chains for j in range(1, len(ch) + 1))
        object.__setattr__(self, "_chains", tuple(chains))
        object.__setattr__(self, "_shared", frozenset(k for k, v in runs.items() if v > 1))

    @property
    def is_causal(self) -> bool:
        return all(f.is_causal for _, f in self.terms)

    def _term(self, chain, x, memo):
        """F x for one term (its chain of factors), and whether the array is this term's own
        (not x, not kept in ``memo`` for another term): a leading run of factors another term
        shares is applied once per call (design 4 applies L Q to e in two of its terms)."""
        y, start = x, 0
        for j in range(len(chain), 0, -1):
            hit = memo.get(_run_key(chain, j))
            if hit is not None:
                y, start = hit, j
                break
        owned = False
        for j in range(start, len(chain)):
            y, owned = chain[j].apply(y), True
            key = _run_key(chain, j + 1)
            if key in self._shared:
                memo[key], owned = y, False
        return y, owned

    def apply(self, x) -> np.ndarray:
        x = _as_trial(x)
        memo = {}
        out = None
        # in order: the same sums as out = 0 + c_1 F_1 x + c_2 F_2 x + ..., in place where the
        # array is a term's own (c y == y c, 0 + y == y + 0: the same bits)
        for (c, _), chain in zip(self.terms, self._chains, strict=True):
            y, owned = self._term(chain, x, memo)
            if out is None and owned:
                if c == -1.0:
                    out = np.subtract(0.0, y, out=y)
                else:
                    if c != 1.0:
                        np.multiply(y, c, out=y)
                    out = np.add(y, 0.0, out=y)
                continue
            if out is None:
                out = np.zeros_like(x)
            if c == 1.0:
                out += y
            elif c == -1.0:
                out -= y
            elif owned:
                out += np.multiply(y, c, out=y)
            else:
                out += c * y
        return out if out is not None else np.zeros_like(x)

    def adjoint(self, y) -> np.ndarray:
        y = _as_trial(y)
        out = np.zeros_like(y)
        for c, f in self.terms:
            out = out + c * f.adjoint(y)
        return out

    def freqresp(self, w) -> np.ndarray:
        out = np.zeros_like(np.asarray(w, dtype=float), dtype=complex)
        for c, f in self.terms:
            out = out + c * f.freqresp(w)
        return out


def _run_key(chain, j: int) -> tuple:
    """Names the first j factors of a chain (filters are immutable: their ids are stable)."""
    return tuple(id(g) for g in chain[:j])


def apply_reference(f: Filter, x) -> np.ndarray:
    """``f.apply(x)`` by the plain scipy calls of each piece (``lfilter``, ``sosfilt``,
    ``sosfiltfilt``, sums with fresh arrays): slower, kept to test the fast path against and to
    benchmark it (they agree to rounding)."""
    x = _as_trial(x)
    if isinstance(f, TransferFunction):
        xe = np.concatenate([x, np.repeat(x[-1:], f.lead, axis=0)], axis=0) if f.lead else x
        if f._sos is None:
            y = signal.lfilter(f.num, f.den, xe, axis=0)
        else:
            y = signal.sosfilt(f._sos, xe, axis=0)
        return y[f.lead :]
    if isinstance(f, ZeroPhase):
        if f.edge == "zero":
            y = signal.sosfilt(f._sos, x, axis=0)
            return signal.sosfilt(f._sos, y[::-1], axis=0)[::-1]
        padtype = None if f.edge == "hold" else f.edge
        return signal.sosfiltfilt(f._sos, x, axis=0, padtype=padtype)
    if isinstance(f, Series):
        for g in reversed(f.factors):
            x = apply_reference(g, x)
        return x
    if isinstance(f, Sum):
        out = np.zeros_like(x)
        for c, g in f.terms:
            out = out + c * apply_reference(g, x)
        return out
    return f.apply(x)
