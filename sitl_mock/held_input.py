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
