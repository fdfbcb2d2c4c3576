"""P(z) with its input switched inside a sample: the state a zero-order hold gives.

P(z) in direct form II transposed (``dynamics.HeadingDynamics``) is the state-space system
``z' = A z + B x``, ``y = z[0] + b0 x``. Read as the zero-order-hold discretisation of a
continuous system, one sample is ``Phi = [[A, B], [0, 1]] = expm(M Ts)``; a fraction ``f`` of
it is ``Phi**f = expm(M f Ts)``, taken from the eigen decomposition of Phi (principal branch).
The input held at ``x0`` for the first ``f`` of the interval and at ``x1`` after it moves the
state to ``Phi**(1-f) [Phi**f [z; x0] with x := x1]``. Where no such continuous system exists
(a pole at 0 or on the negative real axis, a repeated pole, a badly conditioned basis) the
answer is None and the caller keeps its first-order rule.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=8)
def _eigen(b: tuple[float, ...], a: tuple[float, ...]):
    m = len(b) - 1  # state size
    if m < 1:
        return None
    phi = np.zeros((m + 1, m + 1))
    for i in range(m):
        phi[i, 0] = -a[i + 1]
        if i + 1 < m:
            phi[i, i + 1] = 1.0
        phi[i, m] = b[i + 1] - a[i + 1] * b[0]
    phi[m, m] = 1.0
    lam, vec = np.linalg.eig(phi)
    on_cut = (np.abs(lam.imag) < 1e-12) & (lam.real <= 0.0)
    if np.any(on_cut) or np.linalg.cond(vec) > 1e8:
        return None
    return lam, vec, np.linalg.inv(vec)


def held_interval_state(b, a, z, x_before: float, x_after: float, before: float):
    """The DF2T state one sample on when the input was ``x_before`` for the fraction
    ``before`` (0 < before < 1) of it and ``x_after`` for the rest; None without a
    continuous equivalent. ``b``, ``a``: normalised, equal length; ``z``: the state."""
    eig = _eigen(tuple(float(c) for c in b), tuple(float(c) for c in a))
    if eig is None:
        return None
    lam, vec, inv = eig
    s = np.array([*z, x_before], dtype=complex)
    s = (vec * lam**before) @ (inv @ s)
    s[-1] = x_after
    s = (vec * lam ** (1.0 - before)) @ (inv @ s)
    if np.max(np.abs(s.imag)) > 1e-9 * max(1.0, float(np.max(np.abs(s.real)))):
        return None
    return [float(v) for v in s.real[:-1]]


class HeldInterval:
    """One P(z) sample interval whose input switches at any fractions of it, each input held
    over its own part (a zero-order hold per switch, so several switches in one interval are
    all held). ``z``: the DF2T state at the interval's start, ``x``: the input sampled there
    (deviations from h0). :meth:`switch` at increasing fractions; :meth:`output` is the
    continuous equivalent's output at a fraction past the last switch; :meth:`end_state` the
    state at the next instant (None if the continuous path left the real axis)."""

    __slots__ = ("_lam", "_vec", "_inv", "_w", "at", "x", "b0", "switches")

    def __init__(self, eig, z, x: float, b0: float):
        self._lam, self._vec, self._inv = eig
        self._w = self._inv @ np.array([*z, x], dtype=complex)  # eigen coordinates
        self.at = 0.0  # fraction of the last switch (or the start)
        self.x = float(x)
        self.b0 = float(b0)
        self.switches = 0

    @classmethod
    def start(cls, b, a, z, x: float):
        """The interval from an instant with state ``z`` and input ``x``; None when P(z) has
        no continuous equivalent (see the module docstring)."""
        eig = _eigen(tuple(float(c) for c in b), tuple(float(c) for c in a))
        return None if eig is None else cls(eig, z, x, float(b[0]))

    def _state(self, f: float) -> np.ndarray:
        return self._vec @ (self._lam ** (f - self.at) * self._w)

    def switch(self, f: float, x: float) -> None:
        """The input becomes ``x`` at fraction ``f`` (``self.at <= f < 1``)."""
        s = self._state(f)
        s[-1] = x
        self._w = self._inv @ s
        self.at, self.x = f, float(x)
        self.switches += 1

    def output(self, f: float) -> float:
        """The output (deviation) at fraction ``f >= self.at``: ``z(t)[0] + b0 x(t)`` (a zero-
        order-hold discretisation keeps C and D)."""
        y = (self._vec[0] * self._lam ** (f - self.at)) @ self._w
        return float(y.real) + self.b0 * self.x

    def end_state(self):
        s = self._state(1.0)
        if np.max(np.abs(s.imag)) > 1e-9 * max(1.0, float(np.max(np.abs(s.real)))):
            return None
        return [float(v) for v in s.real[:-1]]
