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
from typing import TYPE_CHECKING

import numpy as np

from gcs_ilc.core import small_signal as signal  # scipy's butter, without importing scipy.signal
from gcs_ilc.errors import FilterError

from .blas import single_threaded
from .filters import Filter, Series, Sum, TransferFunction, ZeroPhase, gain, identity

if TYPE_CHECKING:  # scipy.sparse.linalg is imported where an operator is made (0.5 s of CPU)
    from scipy.sparse.linalg import LinearOperator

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


NEAR_CIRCLE_RATIO = 10.0
"""A zero z inside the unit circle is inverted only when its inverse amplifies no frequency by
more than this factor over its DC gain: max_w |1 - z e^-jw|^-1 / |1 - z|^-1 = |1 - z| / (1 - |z|).
A sampling zero at -0.9993 (Ts = 0.001 s) has 2856: its inverse rings at Nyquist."""


def invertible_zero(z: complex) -> bool:
    """True for a zero that an inverse L may cancel (strictly inside the unit circle and not
    near it in the sense of :data:`NEAR_CIRCLE_RATIO`)."""
    r = abs(z)
    return r < 1.0 and abs(1.0 - z) <= NEAR_CIRCLE_RATIO * (1.0 - r)


def inverse_l(model: TransferFunction, gain_factor: float = 1.0, method: str = "auto") -> Filter:
    """Learning filter L ≈ P^-1.

    ``exact``: L = z^d A / B' where P = z^-d B'/A (needs every zero of B' inside the unit circle).
    ``zpetc``: B' = B_s B_u, where B_u holds the zeros an inverse must not cancel (on or outside
    the unit circle, or so near it that their inverse rings, :func:`invertible_zero`);
    L = z^(d+nu) A B_u^rev / (B_s B_u(1)^2), whose phase error is zero and whose gain error is
    confined to the frequencies of those zeros.
    ``auto``: exact where every zero is invertible, zpetc otherwise.
    """
    if method not in ("auto", "exact", "zpetc"):
        raise FilterError(f"method must be auto, exact or zpetc, got {method!r}")
    delay, b = _split_delay(model.num)
    a = np.asarray(model.den, dtype=float)
    zeros = model_zeros(model)
    if method == "exact" and not is_minimum_phase(model):
        raise FilterError(
            "the model has zeros on or outside the unit circle "
            f"({np.round(zeros, 6).tolist()}): no stable exact inverse; use zpetc"
        )
    keep = np.array([invertible_zero(z) for z in zeros], dtype=bool)
    if method == "exact" or keep.all():
        return TransferFunction(gain_factor * a, b, lead=delay)
    stable = zeros[keep]
    unstable = zeros[~keep]
    b_s = b[0] * np.atleast_1d(np.real(np.poly(stable)))  # polynomial in z^-1 with these zeros
    b_u = np.atleast_1d(np.real(np.poly(unstable)))
    b_u_at_1 = float(np.sum(b_u))
    if abs(b_u_at_1) < 1e-12:
        raise FilterError("the model has a zero at z = 1: zero DC gain, no ZPETC inverse")
    num = gain_factor * np.convolve(a, b_u[::-1]) / b_u_at_1**2
    return TransferFunction(num, b_s, lead=delay + len(unstable))


def exact_inverse_gain(model: TransferFunction, L: Filter) -> float | None:
    """g when L = g P̂^-1 exactly (P̂ L = g as operators on the infinite line), else None."""
    if not isinstance(L, TransferFunction):
        return None
    delay, b = _split_delay(model.num)
    a = np.asarray(model.den, dtype=float)
    if L.lead != delay or len(L.num) != a.size or len(L.den) != b.size:
        return None
    g = L.num[0] / a[0]
    scale = L.den[0] / b[0]
    if not (
        np.allclose(np.asarray(L.num), g * a, rtol=1e-13, atol=0.0)
        and np.allclose(np.asarray(L.den), scale * b, rtol=1e-13, atol=0.0)
    ):
        return None
    return float(g / scale)


# --- Δ ------------------------------------------------------------------------------------
def compensator(
    P: Filter, Q: Filter, L: Filter, k: int, m: int, n: int, pl_gain: float | None = None
) -> Filter:
    """Eq. (12): Δ = QL + (1 - Q)(-Σ_{i=1}^{n} C(n, i) P^{k i - 1} (-L^k Q^m)^i).

    With ``pl_gain = g`` (L = g P̂^-1, so P̂L = g), a term in which two L's would run back to
    back (k >= 2, or m = 0 and i >= 2) is built with its inverse pairs cancelled:
    P^{ki-1} L^{ki} = g^{ki-1} L, so the term is g^{ki-1} L Q^{mi}. The same Δ in frequency
    response; on a finite trial, L applied to L's output multiplies its edge transients by
    |L| ~ 1e2 per extra factor ((2, 1, 3) on scenario 1: e_b = 6.5e5 as written, 3.95
    cancelled). A term whose L's are separated by Q (Table 1's designs) is kept as written:
    there P applied to L's output models the plant's one-step delay on the trial, which
    cancelling would drop (design 4 on scenario 1: e_c = 2.28 as written, 4.05 cancelled).
    """
    _check_kmn(k, m, n)
    QL = Q * L
    if n == 0:
        return QL
    terms = []
    for i in range(1, n + 1):
        coef = -comb(n, i) * (-1.0) ** i
        back_to_back = k >= 2 or (m == 0 and i >= 2)
        if pl_gain is not None and back_to_back:
            g = float(pl_gain) ** (k * i - 1)
            terms.append((coef * g, L * (Q ** (m * i))))
        else:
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
    """ρ(M) and ||M||_2 of the N-sample map M = Q(1 - LP).

    ρ < 1: the learning signal converges on this trial length. ||M||_2 < 1 in addition: it
    converges monotonically, ||s_{j+1} - s*|| <= ||M||_2 ||s_j - s*|| from any start.
    ``norm_2`` is the finite trial's largest singular value itself, not a bound on it (see
    :func:`structured_norm_2`); ``norm_2_method`` says how it was obtained."""

    n_samples: int
    spectral_radius: float
    norm_2: float
    solver_converged: bool = True  # the eigenvalue solver met its tolerance
    norm_2_method: str = "dense"
    norm_2_upper: float = float("nan")  # what ||M||_2 is judged by; NaN: not known
    spectral_radius_method: str = "dense"  # diagonal, cluster end, end mode, Arnoldi

    @property
    def monotone(self) -> bool:
        """||M||_2 < 1 (by ``norm_2_upper``): the learning signal converges monotonically."""
        return bool(self.norm_2_upper < 1.0)

    @property
    def converges(self) -> bool:
        return self.spectral_radius < 1.0


EIG_TOL = 1e-12
"""Relative accuracy asked of ARPACK for the spectral radius and the 2-norm."""


def iteration_operator(P: Filter, Q: Filter, L: Filter, n_samples: int) -> LinearOperator:
    """M = Q(1 - LP) on an N-sample trial as a matrix-free operator (matvec and its transpose
    both apply filters: O(N) per product)."""
    from scipy.sparse.linalg import LinearOperator

    n = int(n_samples)

    def mv(x):
        x = np.asarray(x, dtype=float)
        return Q.apply(x - L.apply(P.apply(x)))

    def rmv(y):
        y = np.asarray(y, dtype=float)
        z = Q.adjoint(y)
        return z - P.adjoint(L.adjoint(z))

    return LinearOperator((n, n), matvec=mv, rmatvec=rmv, matmat=mv, rmatmat=rmv, dtype=float)


def _start_vector(n: int) -> np.ndarray:
    v = np.random.default_rng(12345).standard_normal(n)  # fixed: reproducible results
    return v / np.linalg.norm(v)


def _reorthogonalised(w: np.ndarray, basis: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """``w`` with its components along the orthonormal rows of ``basis`` removed (classical
    Gram-Schmidt, twice for stability), the removed coefficients added to ``coeffs[:len(basis)]``
    (the Krylov recurrence's column: Arnoldi's H, Lanczos' T)."""
    k = basis.shape[0]
    for _twice in range(2):
        c = basis @ w
        w = w - c @ basis
        coeffs[:k] += c
    return w


def largest_eigenvalue_modulus(
    matvec, n: int, tol: float = EIG_TOL, max_dim: int = 60
) -> tuple[float, bool]:
    """max |λ| of the linear map ``matvec`` on R^n, and whether it met ``tol``.

    First Arnoldi without restart: it stops when the top Ritz pair (θ, x = V y, ||y|| = 1) has
    the residual ||A x - θ x|| = h_{m+1,m} |y_m| <= tol |θ| (or the Krylov space is invariant);
    one matvec and O(n m) of orthogonalisation (twice, for stability) per step. That is fast
    where the top eigenvalue stands apart (Q(1 - LP) with a good inverse). Where it does not (a
    dense cluster at the top of a non-normal, Toeplitz-like map under model mismatch), ARPACK's
    implicitly restarted Arnoldi with 12 wanted values takes over at relative tolerance 1e-10;
    if it too fails, the best Ritz value is returned with ``False``."""
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs

    if n <= 64:
        dense = np.column_stack([matvec(c) for c in np.eye(n)])
        return float(np.max(np.abs(np.linalg.eigvals(dense)))), True
    m = min(max_dim, n - 1)
    V = np.zeros((m + 1, n))
    H = np.zeros((m + 1, m))
    V[0] = _start_vector(n)
    theta = 0.0
    for j in range(m):
        w = _reorthogonalised(np.asarray(matvec(V[j]), dtype=float).ravel(), V[: j + 1], H[:, j])
        h = float(np.linalg.norm(w))
        H[j + 1, j] = h
        vals, vecs = np.linalg.eig(H[: j + 1, : j + 1])
        i = int(np.argmax(np.abs(vals)))
        theta = float(np.abs(vals[i]))
        y = vecs[:, i] / np.linalg.norm(vecs[:, i])
        if h == 0.0 or h * abs(y[-1]) <= tol * max(theta, np.finfo(float).tiny):
            return theta, True
        V[j + 1] = w / h
    op = LinearOperator((n, n), matvec=matvec, dtype=float)
    k = min(12, n - 2)
    try:
        vals = eigs(
            op,
            k=k,
            ncv=min(n - 1, 80),
            which="LM",
            tol=1e-10,
            v0=V[0],
            maxiter=100 * n,
            return_eigenvectors=False,
        )
        return float(np.max(np.abs(vals))), True
    except ArpackNoConvergence as exc:
        best = np.abs(exc.eigenvalues) if len(exc.eigenvalues) else np.array([theta])
        return float(max(np.max(best), theta)), False


def spectral_radius(op: LinearOperator, tol: float = EIG_TOL) -> tuple[float, bool]:
    """ρ(op) = max |λ|, matrix-free (:func:`largest_eigenvalue_modulus`)."""
    return largest_eigenvalue_modulus(op.matvec, op.shape[0], tol)


def operator_norm_2(op: LinearOperator, tol: float = EIG_TOL) -> float:
    """||op||_2 = sqrt(ρ(op^T op)), matrix-free (the same Arnoldi, which on the symmetric
    op^T op is Lanczos with full reorthogonalisation; its top is well separated or, being
    symmetric, well conditioned)."""
    lam, _ = largest_eigenvalue_modulus(lambda x: op.rmatvec(op.matvec(x)), op.shape[0], tol)
    return float(np.sqrt(lam))


SMALL_TRIALS = (300, 600)
"""Trial lengths at which the top of a cluster is computed densely (balanced) to fit its
approach to the branch point (:func:`cluster_spectral_radius`)."""


def _critical_points(M: Filter):
    """Critical points z_c (f'(z_c) = 0, Im z_c >= 0) of M's symbol f in the annulus where the
    similarity D M D^-1 with r = 1/|z_c| stays stable, with f(z_c) and f''(z_c); largest
    |f(z_c)| first. Newton from a grid of starts."""
    from .similarity import scale_bounds, symbol  # the checks only: not a fly's design

    lo, hi = scale_bounds(M)
    z_in, z_out = 1.0 / hi, (1.0 / lo if lo > 0 else 10.0)
    radii = np.linspace(z_in, min(z_out, 10.0), 8)[1:-1]
    z = (radii[:, None] * np.exp(1j * np.linspace(0.0, np.pi, 17))[None, :]).ravel()
    with np.errstate(all="ignore"):
        for _ in range(40):
            _f0, f1, f2 = symbol(M, z)
            step = f1 / f2
            z = z - step
            if np.all(~np.isfinite(step) | (np.abs(step) < 1e-13 * np.abs(z))):
                break
        f0, f1, f2 = symbol(M, z)
    ok = (
        np.isfinite(z)
        & (np.abs(z) > z_in * (1 + 1e-6))
        & (np.abs(z) < z_out * (1 - 1e-6))
        & (np.abs(f1) <= 1e-10 * np.maximum(np.abs(f2), 1.0))
        & (np.abs(f0) > 1e-9)
    )
    out = {}
    for zc, v, d2 in zip(z[ok], f0[ok], f2[ok], strict=True):
        zc = complex(zc.real, abs(zc.imag))
        out.setdefault((round(zc.real, 7), round(zc.imag, 7)), (zc, complex(v), complex(d2)))
    return sorted(out.values(), key=lambda c: -abs(c[1]))


def _nearest_eigenvalue(B: np.ndarray, guess: complex, spacing: float) -> complex:
    """The eigenvalue of B nearest ``guess``: inverse iteration at the fixed shift ``guess``
    (one complex LU, then triangular solves; it gains a factor |λ - guess| / |λ' - guess| per
    step, λ' the next nearest, about 1e-2 for a cluster's top predicted to O(1/N^3)), the
    estimate a Rayleigh quotient, done at a residual ||B x - θ x|| <= 1e-13 |θ|. Falls back to
    the whole spectrum where it does not settle or leaves ``spacing / 2`` around ``guess``."""
    from scipy.linalg import lu_factor, lu_solve

    n = B.shape[0]
    A = B.astype(complex)
    A[np.diag_indices(n)] -= guess
    try:
        lu = lu_factor(A, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return complex(guess)
    x = _start_vector(n).astype(complex)
    for _ in range(40):
        x = lu_solve(lu, x, check_finite=False)
        norm = np.linalg.norm(x)
        if not np.isfinite(norm) or norm == 0.0:
            break
        x = x / norm
        bx = B @ x
        theta = complex(np.vdot(x, bx))
        if abs(theta - guess) > 0.5 * spacing:  # not the predicted eigenvalue
            break
        if np.linalg.norm(bx - theta * x) <= 1e-13 * max(abs(theta), 1e-300):
            return theta
    vals = np.linalg.eigvals(B)  # did not settle: the whole spectrum after all
    return complex(vals[np.argmin(np.abs(vals - guess))])


CLUSTER_ONE_TRIAL = 50_000
"""From this trial length on, the cluster's top is λ* - K (π/N)^2 + c3/N^3 with c3 from the
first short trial alone (no dense 600-sample problem): the error is about |c3(300) - c3| / N^3,
c3 moving by about 130 from N = 300 to its limit on scenario 2's map, so 4e-12 relative at
5 10^4 and 4e-13 at 10^5 (the two fits compared, BENCHMARKS.md)."""


def cluster_spectral_radius(P, Q, L, n_samples: int) -> float | None:
    """ρ of M = Q(1 - LP) where its top eigenvalues form a cluster (model mismatch), from the
    Toeplitz structure; None where it does not apply.

    M is Toeplitz with symbol f = q(1 - lp) plus corrections at the trial's ends. Its
    eigenvectors are, away from the ends, sums of z^t over the roots of f(z) = λ; an arc of
    eigenvalues ends at a branch point λ* = f(z*), f'(z*) = 0, and near it the N-sample
    trial's eigenvalues are λ_k = λ* - K (πk/N)^2 + c3/N^3 + c4/N^4 ..., K = f''(z*) z*^2 / 2
    (z = z* e^(iθ), θ quantised by the ends). c3, c4 are fitted to the top eigenvalue at the
    :data:`SMALL_TRIALS` lengths (from :data:`CLUSTER_ONE_TRIAL` samples on, c3 alone from
    the first), computed densely on D M D^-1, D = diag(|z*|^-t), which is nearly normal (its
    eigenvalues well conditioned; those of M itself are not: LAPACK on M moves ρ by 1e-2 at
    N = 600 when M is transposed). Short trials are solved densely the same way. The branch
    point must be the top: an eigenvalue of the first short trial above the one at the arc's
    end (a mode at an end) returns None."""
    from .similarity import scaled_apply, symbol

    n = int(n_samples)
    M = Q * (1.0 - L * P)
    if n <= SMALL_TRIALS[-1]:
        sizes = (n,)
    elif n >= CLUSTER_ONE_TRIAL:
        sizes = SMALL_TRIALS[:1]
    else:
        sizes = SMALL_TRIALS
    circle = np.exp(1j * np.linspace(0.0, np.pi, 65))
    if np.max(np.abs(symbol(M, circle)[0])) <= 1e-12:
        return None  # the Toeplitz part vanishes (L the exact inverse): no cluster
    for zc, lam, d2 in _critical_points(M):
        r = 1.0 / abs(zc)
        K = 0.5 * d2 * zc * zc
        tops = []
        c3 = 0.0
        for i, ns in enumerate(sizes):
            B = scaled_apply(M, np.eye(ns), r)
            step = abs(K) * (np.pi / ns) ** 2  # the cluster's spacing near its top
            guess = lam - K * (np.pi / ns) ** 2
            # the arc's end first (cheap): is it where the trial's eigenvalues are?
            near = _nearest_eigenvalue(B, guess + c3 / ns**3, step)
            if abs(near - guess) > 0.3 * step:
                break  # this arc's end is not where the trial's eigenvalues are
            if i == 0:  # the whole spectrum once: is the cluster's end the top?
                vals = np.linalg.eigvals(B)
                if np.max(np.abs(vals)) > abs(near) * (1 + 1e-9) + 1e-12:
                    return None  # something above the cluster's top: not this structure
                c3 = (near - guess) * ns**3
            tops.append(near)
        else:
            if n <= SMALL_TRIALS[-1]:
                return abs(tops[0])
            if len(tops) == 1:  # λ(N) = λ* - K π^2 / N^2 + c3 / N^3
                return float(abs(lam - K * (np.pi / n) ** 2 + c3 / n**3))
            # λ(N) = λ* - K π^2 / N^2 + c3 / N^3 + c4 / N^4 through the two short trials
            a = np.array([[ns**-3.0, ns**-4.0] for ns in SMALL_TRIALS], dtype=complex)
            b = np.array(
                [t - lam + K * (np.pi / ns) ** 2 for t, ns in zip(tops, SMALL_TRIALS, strict=True)]
            )
            c3, c4 = np.linalg.solve(a, b)
            return float(abs(lam - K * (np.pi / n) ** 2 + c3 / n**3 + c4 / n**4))
    return None


END_MODE_RHO_TOL = 1e-12
"""Relative agreement of the short trials' spectral radii for an end mode."""


def end_mode_spectral_radius(M: Filter, n_samples: int) -> float | None:
    """ρ of an N-sample M whose top eigenvalue is an end mode, from two short trials; None
    where it is not.

    An eigenvalue above the symbol's H-infinity norm ||f||_inf cannot belong to the Toeplitz
    part's limiting spectrum (it lies in f's image of the unit circle and the points it
    winds around, all of modulus <= ||f||_inf): it comes from the corrections at an end of
    the trial, and its eigenvector decays exponentially into the trial, so that every trial
    long enough to hold it has the same eigenvalue to rounding. That is decided at the
    :data:`SMALL_TRIALS` lengths (Arnoldi on the filters, a few ms each): equal to
    :data:`END_MODE_RHO_TOL` and above ||f||_inf (1 + 1e-6), it is the N-sample value."""
    n = int(n_samples)
    if n <= 2 * SMALL_TRIALS[-1]:
        return None  # short enough for Arnoldi on the trial itself
    tops = []
    for ns in SMALL_TRIALS:
        top, ok = largest_eigenvalue_modulus(lambda x, ns=ns: M.apply(np.asarray(x, float)), ns)
        if not ok:
            return None
        tops.append(top)
    a, b = tops
    hinf = float(np.sqrt(symbol_peak(M)[1]))
    if abs(a - b) <= END_MODE_RHO_TOL * b and b > hinf * (1 + 1e-6):
        return float(b)
    return None


@single_threaded
def finite_trial_check(P, Q, L, n_samples: int) -> FiniteTrialCheck:
    """Spectral radius and 2-norm of the finite-trial map M = Q(1 - LP), matrix-free for any N
    (under a second at N = 10^5, BENCHMARKS.md). With ρ(M) >= 1 the learning diverges on this
    trial length whatever (5) says; the 2-norm is :func:`structured_norm_2`'s.

    ρ from the structure, in this order: every filter causal, the diagonal ("diagonal",
    exact); a cluster at the top, its end (:func:`cluster_spectral_radius`, "cluster end");
    an end mode above the symbol (:func:`end_mode_spectral_radius`, "end mode", equal for
    every longer trial); otherwise Arnoldi on the trial itself ("Arnoldi")."""
    op = iteration_operator(P, Q, L, n_samples)
    M = Q * (1.0 - L * P)
    if P.is_causal and Q.is_causal and L.is_causal:
        # lower-triangular Toeplitz: every eigenvalue is the diagonal M[0, 0]. (A Krylov method
        # would find pseudo-eigenvalues of this defective, highly non-normal matrix instead.)
        e = np.zeros(int(n_samples))
        e[0] = 1.0
        rho, converged, how = float(abs(op.matvec(e)[0])), True, "diagonal"
    else:
        rho, converged, how = cluster_spectral_radius(P, Q, L, n_samples), True, "cluster end"
        if rho is None:  # no cluster at the top (the nominal model: its end corrections only)
            rho, how = end_mode_spectral_radius(M, n_samples), "end mode"
        if rho is None:
            (rho, converged), how = spectral_radius(op), "Arnoldi"
    norm, upper, method = structured_norm_2(M, n_samples, op)
    return FiniteTrialCheck(n_samples, rho, norm, converged, method, upper, how)


# --- the 2-norm from the Toeplitz structure -----------------------------------------------
NORM_DENSE_SAMPLES = 600
"""Up to this trial length ||M||_2 is LAPACK's largest singular value of the lifted M."""
NORM_TRIALS = (300, 600)
"""The short trials whose dense singular values give ||M||_2 of a long one."""


def symbol_peak(F: Filter, points: int = 4096) -> tuple[float, float, float]:
    """(w*, |f(e^jw*)|^2, d^2/dw^2 |f|^2 at w*) for the largest |f| on the unit circle of F's
    Toeplitz part (:func:`symbol`): a grid, then Newton on d|f|^2/dw = 0. ||f||_inf = sqrt of
    the second value (the H-infinity norm of the symbol)."""
    from .similarity import symbol

    def derivs(w):
        z = np.exp(1j * np.asarray(w, dtype=float))
        f0, f1, f2 = symbol(F, z)
        fw = 1j * z * f1  # d f / d w on the circle
        fww = -(z**2) * f2 - z * f1
        a0 = np.abs(f0) ** 2
        a1 = 2.0 * np.real(fw * np.conj(f0))
        a2 = 2.0 * np.real(fww * np.conj(f0)) + 2.0 * np.abs(fw) ** 2
        return a0, a1, a2

    w = np.linspace(0.0, np.pi, points + 1)
    a0 = derivs(w)[0]
    i = int(np.argmax(a0))
    wc = float(w[i])
    if 0 < i < points:  # an interior peak: refine (at 0 or pi the symbol is even: a' = 0)
        for _ in range(30):
            _, a1, a2 = derivs(wc)
            if not a2 < 0:
                break
            step = float(a1 / a2)
            wc = min(max(wc - step, w[i - 1]), w[i + 1])
            if abs(step) < 1e-15:
                break
    a0, _, a2 = derivs(wc)
    return wc, float(a0), float(a2)


def _top_singular_value(F: Filter, n: int) -> float:
    """LAPACK-grade largest singular value of F's lifted N x N matrix (ARPACK on the dense
    Gram matrix to 1e-15; LAPACK's full SVD for short trials)."""
    from scipy.sparse.linalg import eigsh

    A = F.lifted(n)
    if n <= 200:
        return float(np.linalg.norm(A, 2))
    G = A.T @ A
    v0 = _start_vector(n)
    val = eigsh(G, k=1, which="LA", tol=1e-15, v0=v0, ncv=min(n - 1, 40), maxiter=100 * n)
    return float(np.sqrt(max(val[0][0], 0.0)))


def _lanczos_top(matvec, v0: np.ndarray, steps: int, tol: float = 1e-13, enough=None) -> float:
    """The largest Ritz value of the symmetric ``matvec`` on the Krylov space of ``v0``
    (Lanczos, full reorthogonalisation): never above the largest eigenvalue. Stops early at a
    converged residual or once the value reaches ``enough``."""
    n = v0.size
    m = min(steps, n)
    V = np.zeros((m, n))
    T = np.zeros((m, m))
    V[0] = v0 / np.linalg.norm(v0)
    top = 0.0
    for j in range(m):
        w = _reorthogonalised(np.asarray(matvec(V[j]), dtype=float).ravel(), V[: j + 1], T[:, j])
        Tj = T[: j + 1, : j + 1]
        vals, vecs = np.linalg.eigh(0.5 * (Tj + Tj.T))
        top = float(vals[-1])
        h = float(np.linalg.norm(w))
        if h * abs(vecs[-1, -1]) <= tol * max(abs(top), np.finfo(float).tiny) or j + 1 == m:
            break
        if enough is not None and top >= enough:
            break
        T[j + 1, j] = h
        V[j + 1] = w / h
    return top


CLUSTER_LANCZOS_STEPS = 30
CLUSTER_BRACKET = 1e-7
"""Lanczos on a cluster stops once its value is within this (relative) of ||f||_inf above it."""


def structured_norm_2(F: Filter, n_samples: int, op: LinearOperator | None = None):
    """(||F||_2, upper, method) on an N-sample trial for a filter whose lifted matrix is
    Toeplitz (symbol f) plus corrections at the trial's ends, such as M = Q(1 - LP).

    What it gives: ``||F||_2`` is the finite trial's largest singular value itself (or a value
    just below it), not a bound from the frequency response. The symbol's H-infinity norm
    ||f||_inf bounds ||F||_2 only for a lower-triangular Toeplitz matrix (every filter causal,
    zero initial state); a zero-phase Q's edge rule or L's lead add end corrections that lift
    ||F||_2 above it (M on the nominal model of eq. (20): ||f||_inf = 0 but ||M||_2 = 0.0943;
    scenario 2's mismatch with the hold edge: ||f||_inf = 0.3278, ||M||_2 = 0.3527). ``upper``
    is the value to judge monotone convergence by (||M||_2 < 1), NaN where none is known.

    * N <= NORM_DENSE_SAMPLES: LAPACK-grade on the lifted matrix ("dense"; upper = value).
    * Otherwise the dense top singular value s(n) at the NORM_TRIALS lengths decides:
      - s(n) above ||f||_inf and equal at both lengths to 1e-12 ("end mode"): the singular
        vector sits at an end of the trial and decays exponentially into it, so every longer
        trial has the same value, to about 1e-15 (upper = value).
      - s(n) at or below ||f||_inf ("cluster end"): the top is the end of the singular
        values' cluster, which approaches ||f||_inf from below as 1/N^2 (Böttcher &
        Silbermann, *Introduction to large truncated Toeplitz matrices*, 1999): the value is
        the largest Ritz value of Lanczos on F^T F from the cluster's own shape (sin(πt/N)
        times cos and sin of w* t, the symbol's peak), a true lower bound of ||F||_2, within
        2e-8 of LAPACK at N = 2000 and 3e-6 at N = 1200; upper = ||f||_inf (not a theorem for
        maps with end corrections: the short trials show the cluster below it).
    * Lanczos on F^T F from a random start (:func:`operator_norm_2`) where neither applies
      (a lower estimate; upper NaN).
    """
    n = int(n_samples)
    if n <= NORM_DENSE_SAMPLES:
        v = _top_singular_value(F, n)
        return v, v, "dense"
    a, b = (_top_singular_value(F, ns) for ns in NORM_TRIALS)
    wc, peak, _curv = symbol_peak(F)
    hinf = float(np.sqrt(peak))
    if b > hinf * (1 + 1e-9) and abs(a - b) <= 1e-12 * b:
        return b, b, "end mode"
    if op is None:
        op = _filter_operator(F, n)
    gram = lambda x: op.rmatvec(op.matvec(x))  # noqa: E731
    if b <= hinf * (1 + 1e-9):
        t = np.arange(n, dtype=float)
        env = np.sin(np.pi * (t + 1.0) / (n + 1.0))
        enough = (peak * (1.0 - CLUSTER_BRACKET) ** 2) if peak > 0 else None
        starts = [np.cos(wc * t)] + ([np.sin(wc * t)] if wc > 0 else [])
        top = 0.0
        for s in starts:
            top = max(top, _lanczos_top(gram, env * s, CLUSTER_LANCZOS_STEPS, enough=enough))
        return float(np.sqrt(max(top, 0.0))), hinf, "cluster end"
    return operator_norm_2(op), float("nan"), "Lanczos"


def _filter_operator(F: Filter, n: int) -> LinearOperator:
    from scipy.sparse.linalg import LinearOperator

    def mv(x):
        return F.apply(np.asarray(x, dtype=float))

    def rmv(y):
        return F.adjoint(np.asarray(y, dtype=float))

    return LinearOperator((n, n), matvec=mv, rmatvec=rmv, dtype=float)


def finite_trial_check_dense(P, Q, L, n_samples: int) -> FiniteTrialCheck:
    """The same from the N x N matrix (O(N^2) memory, O(N^3) time): the reference in tests."""
    m = iteration_matrix(P, Q, L, n_samples)
    rho = float(np.max(np.abs(np.linalg.eigvals(m))))
    norm = float(np.linalg.norm(m, 2))
    return FiniteTrialCheck(n_samples, rho, norm, norm_2_upper=norm)


@single_threaded
def fixed_point_errors(
    plant: Filter, P_hat: Filter, Q: Filter, L: Filter, Delta: Filter | None, e0, updates: int = 2
) -> list[np.ndarray]:
    """Final errors of Algorithm 1 without noise on ``plant`` (the nominal P̂ or the true P):
    e_0, then e_a, e_b, ... (eqs. (7), (19) on the finite trial, no commuting assumed).

    Each stage's fixed point of s = Q(s + L(e_0 - P s)) + C is s* = (I - M)^-1 (QL e_0 + C),
    M = Q(1 - LP), e* = e_0 - P s*; C gains Δ{e*} after each stage (eq. (11)). Solved directly
    for short trials, by GMRES on the matrix-free M otherwise."""
    from scipy.sparse.linalg import LinearOperator, gmres

    e0 = np.asarray(e0, dtype=float)
    n = e0.size
    if n <= 2000:
        A = np.eye(n) - iteration_matrix(plant, Q, L, n)

        def solve(b):
            return np.linalg.solve(A, b)
    else:
        op = iteration_operator(plant, Q, L, n)
        A_op = LinearOperator((n, n), matvec=lambda x: x - op.matvec(x), dtype=float)

        def solve(b):
            x, info = gmres(A_op, b, rtol=1e-11, atol=0.0, restart=100, maxiter=20)
            if info != 0:
                raise FilterError(f"the fixed point did not converge (GMRES info {info})")
            return x

    del P_hat  # Δ is designed on P̂ already; named for the reader
    drive = (Q * L).apply(e0)
    errors = [e0]
    compensation = np.zeros(n)
    for i in range(1 + (updates if Delta is not None else 0)):
        if i > 0:
            compensation = compensation + Delta.apply(errors[-1])
        errors.append(e0 - plant.apply(solve(drive + compensation)))
    return errors


@single_threaded
def noise_gain(P: Filter, Q: Filter, L: Filter, n_samples: int, skip: int = 0) -> float:
    """RMS gain from white measurement noise n to the learned response at the fixed point of
    eq. (2) on the finite trial: ||P (I - M)^-1 Q L S||_F / sqrt(N), M = Q(1 - LP), where S
    zeroes the first ``skip`` samples (those no command can change are not learned from).
    The learned noise P s* adds to the next trial's error: LTI theory for the paper's Q and L
    gives about 0.3; an edge rule that starts Q's pass from one amplified sample gives more."""
    from scipy.sparse.linalg import LinearOperator, gmres

    n = int(n_samples)
    QL = Q * L
    if n <= 1500:
        S = np.eye(n)
        S[:skip] = 0.0
        A = np.eye(n) - iteration_matrix(P, Q, L, n)
        G = P.apply(np.linalg.solve(A, QL.apply(S)))
        return float(np.linalg.norm(G) / np.sqrt(n))
    rng = np.random.default_rng(7)  # fixed probes: a reproducible estimate (Hutchinson)
    op = iteration_operator(P, Q, L, n)
    A_op = LinearOperator((n, n), matvec=lambda x: x - op.matvec(x), dtype=float)
    total = 0.0
    probes = 8
    for _ in range(probes):
        v = rng.standard_normal(n)
        v[:skip] = 0.0
        x, _info = gmres(A_op, QL.apply(v), rtol=1e-8, atol=0.0, restart=100, maxiter=20)
        total += float(np.sum(P.apply(x) ** 2))
    return float(np.sqrt(total / probes / n))


__all__ = [
    "cluster_spectral_radius",
    "end_mode_spectral_radius",
    "noise_gain",
    "TABLE1",
    "BandCheck",
    "FiniteTrialCheck",
    "band_checks",
    "butterworth_q",
    "compensator",
    "exact_inverse_gain",
    "finite_trial_check",
    "finite_trial_check_dense",
    "fixed_point_errors",
    "invertible_zero",
    "iteration_operator",
    "operator_norm_2",
    "structured_norm_2",
    "symbol_peak",
    "spectral_radius",
    "gamma_freqresp",
    "gamma_lifted",
    "gain",
    "identity",
    "inverse_l",
    "is_minimum_phase",
    "iteration_matrix",
    "lambda_op",
    "largest_eigenvalue_modulus",
    "model_zeros",
    "omega",
    "table1_compensator",
]
