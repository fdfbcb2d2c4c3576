"""Designs of Q, L and Δ, and the paper's guideline checks.

Q: Butterworth low-pass (causal, or zero-phase forward-backward).
L: inverse of the nominal model: exact (with the lead the model's delay needs) where the model is
minimum phase, ZPETC (zero-phase-error tracking, Tomizuka 1987) where it has zeros on or outside
the unit circle.
Δ: the compensatory filter of eq. (12) for any k >= 1, m >= 0, n >= 0, and Table 1's designs.
Checks: ||Λ||∞ < 1 (5), ||Γ|| < 1 (9), ||Ω|| <= 1 (17) over a band, and the finite-trial truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import numpy as np
from scipy import signal

from gcs_ilc.errors import FilterError

from .filters import Filter, Series, Sum, TransferFunction, ZeroPhase, gain, identity

TABLE1 = {1: (1, 0, 0), 2: (1, 0, 1), 3: (1, 1, 1), 4: (1, 1, 2)}
"""Table 1's designs as (k, m, n)."""


# --- Q ------------------------------------------------------------------------------------
def butterworth_q(
    cutoff_hz: float, order: int, sample_time_s: float, zero_phase: bool = True, edge: str = "hold"
) -> Filter:
    """Butterworth low-pass of ``order`` at ``cutoff_hz`` (-3 dB of one pass; a zero-phase
    Q is -6 dB there, with |Q| = |Q_causal|^2), as second-order sections."""
    nyquist_hz = 0.5 / sample_time_s
    if not 0.0 < cutoff_hz < nyquist_hz:
        raise FilterError(f"cutoff_hz must be in (0, {nyquist_hz:g}) Hz, got {cutoff_hz!r}")
    if int(order) != order or order < 1:
        raise FilterError(f"order must be an integer >= 1, got {order!r}")
    sos = signal.butter(int(order), cutoff_hz, fs=1.0 / sample_time_s, output="sos")
    causal = Series(tuple(TransferFunction(row[:3], row[3:]) for row in sos))
    return ZeroPhase(causal, edge=edge) if zero_phase else causal


# --- L ------------------------------------------------------------------------------------
def _split_delay(num):
    num = np.trim_zeros(np.asarray(num, dtype=float), "b")
    if num.size == 0 or not np.any(num):
        raise FilterError("the model's numerator is all zeros: it has no inverse")
    delay = int(np.argmax(num != 0.0))
    return delay, num[delay:]


def model_zeros(model: TransferFunction) -> np.ndarray:
    """Zeros of the model in z (delay removed)."""
    _, b = _split_delay(model.num)
    return np.roots(b) if b.size > 1 else np.zeros(0)


def is_minimum_phase(model: TransferFunction) -> bool:
    return bool(np.all(np.abs(model_zeros(model)) < 1.0))


def inverse_l(model: TransferFunction, gain_factor: float = 1.0, method: str = "auto") -> Filter:
    """Learning filter L ≈ P^-1.

    ``exact``: L = z^d A / B' where P = z^-d B'/A (needs every zero of B' inside the unit circle).
    ``zpetc``: B' = B_s B_u (stable / unstable zeros); L = z^(d+nu) A B_u^rev / (B_s B_u(1)^2),
    whose phase error is zero and whose gain error is confined to high frequencies.
    ``auto``: exact where the model is minimum phase, zpetc otherwise.
    """
    if method not in ("auto", "exact", "zpetc"):
        raise FilterError(f"method must be auto, exact or zpetc, got {method!r}")
    delay, b = _split_delay(model.num)
    a = np.asarray(model.den, dtype=float)
    minimum_phase = is_minimum_phase(model)
    if method == "exact" and not minimum_phase:
        raise FilterError(
            "the model has zeros on or outside the unit circle "
            f"({np.round(model_zeros(model), 6).tolist()}): no stable exact inverse; use zpetc"
        )
    if method == "exact" or (method == "auto" and minimum_phase):
        return TransferFunction(gain_factor * a, b, lead=delay)
    zeros = model_zeros(model)
    stable = zeros[np.abs(zeros) < 1.0]
    unstable = zeros[np.abs(zeros) >= 1.0]
    b_s = b[0] * np.atleast_1d(np.real(np.poly(stable)))  # polynomial in z^-1 with these zeros
    b_u = np.atleast_1d(np.real(np.poly(unstable)))
    b_u_at_1 = float(np.sum(b_u))
    if b_u_at_1 == 0.0:
        raise FilterError("the model has a zero at z = 1: zero DC gain, no ZPETC inverse")
    num = gain_factor * np.convolve(a, b_u[::-1]) / b_u_at_1**2
    return TransferFunction(num, b_s, lead=delay + len(unstable))


# --- Δ ------------------------------------------------------------------------------------
def compensator(P: Filter, Q: Filter, L: Filter, k: int, m: int, n: int) -> Filter:
    """Eq. (12): Δ = QL + (1 - Q)(-Σ_{i=1}^{n} C(n, i) P^{k i - 1} (-L^k Q^m)^i)."""
    _check_kmn(k, m, n)
    QL = Q * L
    if n == 0:
        return QL
    terms = []
    for i in range(1, n + 1):
        coef = -comb(n, i) * (-1.0) ** i
        terms.append((coef, (P ** (k * i - 1)) * ((L**k) * (Q**m)) ** i))
    return QL + (1.0 - Q) * Sum(tuple(terms))


def omega(P: Filter, Q: Filter, L: Filter, k: int, m: int, n: int) -> Filter:
    """Eq. (13): Ω = (1 - P^k L^k Q^m)^n."""
    _check_kmn(k, m, n)
    return (1.0 - (P**k) * (L**k) * (Q**m)) ** n


def table1_compensator(design: int, P: Filter, Q: Filter, L: Filter) -> Filter:
    """Table 1's closed forms (used to test eq. (12))."""
    if design == 1:
        return Q * L
    if design == 2:
        return L
    if design == 3:
        return Q * L * (2.0 - Q)
    if design == 4:
        return Q * L + (1.0 - Q) * (2.0 * Q * L - P * L * L * Q * Q)
    raise FilterError(f"design must be 1, 2, 3 or 4, got {design!r}")


def _check_kmn(k, m, n):
    for name, v, lo in (("k", k, 1), ("m", m, 0), ("n", n, 0)):
        if isinstance(v, bool) or int(v) != v or v < lo:
            raise FilterError(f"{name} must be an integer >= {lo}, got {v!r}")


# --- operators of the analysis ------------------------------------------------------------
def lambda_op(P: Filter, Q: Filter, L: Filter) -> Filter:
    """Λ = Q(1 - PL), eq. (5)."""
    return Q * (1.0 - P * L)


def gamma_freqresp(P: Filter, Q: Filter, L: Filter, w) -> np.ndarray:
    """Γ = [1 - Q(1 - PL)]^-1 (1 - Q), eq. (8), in frequency response."""
    q = Q.freqresp(w)
    pl = P.freqresp(w) * L.freqresp(w)
    return (1.0 - q) / (1.0 - q * (1.0 - pl))


def gamma_lifted(P: Filter, Q: Filter, L: Filter, n_samples: int) -> np.ndarray:
    """Γ on an N-sample trial, from the fixed point of eq. (3) with the trial's operators."""
    eye = np.eye(n_samples)
    lam = lambda_op(P, Q, L).lifted(n_samples)
    return np.linalg.solve(eye - lam, eye - Q.lifted(n_samples))


def iteration_matrix(P: Filter, Q: Filter, L: Filter, n_samples: int) -> np.ndarray:
    """The actual trial-to-trial map of the learning signal on an N-sample trial:
    s_{j+1} = Q(s_j + L(e_0 - P s_j)) + const, i.e. M = Q(1 - LP) (eqs. (2), (10))."""
    return (Q * (1.0 - L * P)).lifted(n_samples)


@dataclass(frozen=True)
class BandCheck:
    name: str  # "Lambda", "Gamma", "Omega"
    equation: str  # "(5)", "(9)", "(17)"
    peak: float  # max |.| over the band
    peak_hz: float
    bound: float
    strict: bool  # < (True) or <= (False)

    @property
    def margin(self) -> float:
        return self.bound - self.peak

    @property
    def ok(self) -> bool:
        return self.peak < self.bound if self.strict else self.peak <= self.bound + 1e-12


def band_checks(
    P, Q, L, sample_time_s: float, band_hz: float, kmn=None, points: int = 2000
) -> list[BandCheck]:
    """Guideline checks (5), (9) and, with a compensator, (17) over (0, band_hz]."""
    f = np.linspace(band_hz / points, band_hz, points)
    w = 2.0 * np.pi * f * sample_time_s
    out = []

    def add(name, eq, resp, strict):
        mag = np.abs(resp)
        i = int(np.argmax(mag))
        out.append(BandCheck(name, eq, float(mag[i]), float(f[i]), 1.0, strict))

    add("Lambda", "(5)", lambda_op(P, Q, L).freqresp(w), True)
    add("Gamma", "(9)", gamma_freqresp(P, Q, L, w), True)
    if kmn is not None:
        add("Omega", "(17)", omega(P, Q, L, *kmn).freqresp(w), False)
    return out


@dataclass(frozen=True)
class FiniteTrialCheck:
    n_samples: int
    spectral_radius: float
    norm_2: float

    @property
    def converges(self) -> bool:
        return self.spectral_radius < 1.0


def finite_trial_check(P, Q, L, n_samples: int) -> FiniteTrialCheck:
    """Spectral radius and 2-norm of the finite-trial map M = Q(1 - LP). With ρ(M) >= 1 the
    learning diverges on this trial length whatever (5) says."""
    m = iteration_matrix(P, Q, L, n_samples)
    rho = float(np.max(np.abs(np.linalg.eigvals(m))))
    return FiniteTrialCheck(n_samples, rho, float(np.linalg.norm(m, 2)))


__all__ = [
    "TABLE1",
    "BandCheck",
    "FiniteTrialCheck",
    "band_checks",
    "butterworth_q",
    "compensator",
    "finite_trial_check",
    "gamma_freqresp",
    "gamma_lifted",
    "gain",
    "identity",
    "inverse_l",
    "is_minimum_phase",
    "iteration_matrix",
    "lambda_op",
    "model_zeros",
    "omega",
    "table1_compensator",
]
