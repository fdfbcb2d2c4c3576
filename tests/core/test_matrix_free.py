"""Matrix-free finite-trial analysis: filter adjoints, the Arnoldi spectral radius and 2-norm
against dense linear algebra, the mismatched map's cluster from its Toeplitz structure, eq. (12)
with inverse pairs cancelled, L that leaves zeros near the unit circle alone."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal

from gcs_ilc.core import design as dz
from gcs_ilc.core.design import (
    NEAR_CIRCLE_RATIO,
    butterworth_q,
    cluster_spectral_radius,
    compensator,
    end_mode_spectral_radius,
    exact_inverse_gain,
    finite_trial_check,
    finite_trial_check_dense,
    fixed_point_errors,
    inverse_l,
    invertible_zero,
    structured_norm_2,
    symbol_peak,
    table1_compensator,
)
from gcs_ilc.core.filters import EDGE_RULES, TransferFunction
from gcs_ilc.core.similarity import scaled_apply, symbol

from .conftest import TS

P_HAT = TransferFunction([0.0, 0.01241], [0.7175, -1.292, 0.587])  # eq. (21)
W = np.linspace(1e-4, np.pi, 801)
SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(
    edge=st.sampled_from(EDGE_RULES),
    zero_phase=st.booleans(),
    n=st.integers(30, 90),
    design=st.sampled_from([1, 2, 3, 4]),
)
def test_adjoint_is_the_transpose_of_the_lifted_matrix(edge, zero_phase, n, design, P, L):
    """For every filter F built from P, Q, L: F.adjoint(I) == F.lifted(N).T."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=zero_phase, edge=edge)
    for F in (Q, L, P, Q * (1.0 - L * P), table1_compensator(design, P, Q, L)):
        A = F.lifted(n)
        assert np.max(np.abs(F.adjoint(np.eye(n)) - A.T)) <= 1e-12 * max(1.0, np.abs(A).max())


@pytest.mark.parametrize("edge", EDGE_RULES)
@pytest.mark.parametrize("model", ["nominal", "mismatch"])
def test_matrix_free_check_equals_dense(edge, model, P, L):
    """Spectral radius and 2-norm of M = Q(1 - LP) on 300 samples: Arnoldi == LAPACK."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge=edge)
    Lm = L if model == "nominal" else inverse_l(P_HAT)
    a = finite_trial_check(P, Q, Lm, 300)
    b = finite_trial_check_dense(P, Q, Lm, 300)
    assert a.solver_converged
    assert a.norm_2 == pytest.approx(b.norm_2, rel=1e-10)
    if model == "nominal":  # the top eigenvalue stands apart: well conditioned
        assert a.spectral_radius == pytest.approx(b.spectral_radius, rel=1e-10)
    else:  # a cluster of a non-normal map: LAPACK on M is off; on D M D^-1 it is not
        assert a.spectral_radius == pytest.approx(_balanced_dense_radius(P, Q, Lm, 300), rel=1e-10)


def _balanced_dense_radius(P, Q, L, n, rs=(0.92, 0.93)) -> float:
    """ρ from LAPACK on D M D^-1, D = diag(r^t), at two r: equal eigenvalues, and (r near the
    eigenvectors' decay, 0.927 here) well conditioned; the test asserts the two agree."""
    M = Q * (1.0 - L * P)
    rho = [float(np.max(np.abs(np.linalg.eigvals(scaled_apply(M, np.eye(n), r))))) for r in rs]
    assert rho[0] == pytest.approx(rho[1], rel=1e-11)
    return rho[0]


def test_mismatch_radius_of_a_long_trial_equals_balanced_dense(P):
    """N = 750 (beyond the short trials the branch-point fit uses; N = 2000 and the `zero` edge
    rule in benchmarks/learning.py): equal to 1e-8."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True)
    L = inverse_l(P_HAT)
    rho = cluster_spectral_radius(P, Q, L, 750)
    assert rho == pytest.approx(_balanced_dense_radius(P, Q, L, 750), rel=1e-8)


@pytest.mark.parametrize("edge", ["hold", "zero"])
def test_long_trial_cluster_from_one_short_trial_equals_the_two_trial_fit(edge, P, monkeypatch):
    """From CLUSTER_ONE_TRIAL samples on, c3 comes from the 300-sample trial alone: at
    N = 10^5 that equals the fit through both short trials to 1e-12, and the value sits just
    under the branch point |λ*| = 0.27723515940 by Re(K λ*' / |λ*|) π^2 / N^2 (5.30 π^2 / N^2,
    K = f''(z*) z*^2 / 2)."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge=edge)
    L = inverse_l(P_HAT)
    n = 100_000
    f = finite_trial_check(P, Q, L, n)
    one = cluster_spectral_radius(P, Q, L, n)
    assert f.spectral_radius_method == "cluster end" and f.spectral_radius == one
    monkeypatch.setattr(dz, "CLUSTER_ONE_TRIAL", 10**9)
    two = cluster_spectral_radius(P, Q, L, n)
    assert one == pytest.approx(two, rel=1e-12)
    assert 0.27723515940385 - one == pytest.approx(5.30 * np.pi**2 / n**2, rel=0.01)


@pytest.mark.parametrize("edge", ["hold", "zero", "odd"])
def test_end_mode_radius_equals_dense_on_a_longer_trial(edge, P, monkeypatch):
    """The nominal map's top eigenvalue is an end mode (the symbol is 0): with the short
    trials at 100 and 200 samples, ρ of a 450-sample trial equals LAPACK's on it to 1e-12."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge=edge)
    M = Q * (1.0 - inverse_l(P) * P)
    monkeypatch.setattr(dz, "SMALL_TRIALS", (100, 200))
    rho = end_mode_spectral_radius(M, 450)
    assert rho == pytest.approx(np.max(np.abs(np.linalg.eigvals(M.lifted(450)))), rel=1e-12)


def test_end_mode_radius_of_a_long_trial_equals_arnoldi_on_it(P, L, Q_zp):
    """N = 5000: the end mode from the short trials is Arnoldi's on the whole trial (1e-12),
    and finite_trial_check says which it used."""
    M = Q_zp * (1.0 - L * P)
    rho = end_mode_spectral_radius(M, 5000)
    ref, ok = dz.spectral_radius(dz.iteration_operator(P, Q_zp, L, 5000))
    assert ok and rho == pytest.approx(ref, rel=1e-12)
    f = finite_trial_check(P, Q_zp, L, 5000)
    assert f.spectral_radius_method == "end mode" and f.spectral_radius == rho


def test_no_end_mode_under_a_cluster(P):
    """Under mismatch the top is the cluster (below ||f||_inf): not an end mode."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True)
    assert end_mode_spectral_radius(Q * (1.0 - inverse_l(P_HAT) * P), 5000) is None


def test_lapack_on_the_unbalanced_mismatch_map_is_not_a_reference(P):
    """Why the reference is D M D^-1: on M itself LAPACK moves ρ by more than 1e-4 between M
    and its transpose at N = 600 (their eigenvalues are equal)."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True)
    M = (Q * (1.0 - inverse_l(P_HAT) * P)).lifted(600)
    a, b = (float(np.max(np.abs(np.linalg.eigvals(x)))) for x in (M, M.T.copy()))
    assert abs(a - b) > 1e-4 * b


@SETTINGS
@given(
    edge=st.sampled_from(EDGE_RULES),
    zero_phase=st.booleans(),
    r=st.floats(0.8, 1.1),
    design=st.sampled_from([1, 2, 3, 4]),
)
def test_scaled_apply_is_the_diagonal_similarity(edge, zero_phase, r, design, P):
    """scaled_apply(F, I, r) == D F D^-1 with D = diag(r^t), for every filter built from P, Q, L
    (every edge rule, a lead, sums and series)."""
    n = 70
    Q = butterworth_q(0.6, 2, TS, zero_phase=zero_phase, edge=edge)
    L = inverse_l(P_HAT)
    D = r ** np.arange(n)
    for F in (Q, L, P, Q * (1.0 - L * P), table1_compensator(design, P, Q, L)):
        ref = D[:, None] * F.lifted(n) / D[None, :]
        got = scaled_apply(F, np.eye(n), r)
        assert np.max(np.abs(got - ref)) <= 1e-11 * max(1.0, np.abs(ref).max())


def test_symbol_is_the_frequency_response_and_has_its_derivatives(P, Q_zp):
    M = Q_zp * (1.0 - inverse_l(P_HAT) * P)
    w = np.linspace(0.05, 3.1, 40)
    assert np.max(np.abs(symbol(M, np.exp(1j * w))[0] - M.freqresp(w))) <= 1e-13
    z, h = 1.07 + 0.3j, 1e-6
    f0, f1, f2 = symbol(M, z)
    assert f1 == pytest.approx((symbol(M, z + h)[0] - symbol(M, z - h)[0]) / (2 * h), rel=1e-7)
    assert f2 == pytest.approx((symbol(M, z + h)[1] - symbol(M, z - h)[1]) / (2 * h), rel=1e-7)


def test_causal_map_spectral_radius_is_its_diagonal(P, Q_causal, L_causal):
    """All-causal filters: M is lower-triangular Toeplitz, every eigenvalue is M[0, 0]."""
    f = finite_trial_check(P, Q_causal, L_causal, 500)
    M = (Q_causal * (1.0 - L_causal * P)).lifted(500)
    assert f.spectral_radius == pytest.approx(abs(M[0, 0]), rel=1e-14)


def test_long_trial_check_runs_matrix_free(P, L, Q_zp):
    """N = 20 000 (3.2 GB as a dense matrix): the same ρ as the short trial's."""
    f = finite_trial_check(P, Q_zp, L, 20_000)
    assert f.spectral_radius == pytest.approx(finite_trial_check(P, Q_zp, L, 251).spectral_radius)
    assert f.converges and f.solver_converged


def test_fixed_point_matrix_free_equals_dense(P, L, Q_zp, e0):
    """The GMRES path (long trials) of the predicted errors equals the direct solve."""
    D = compensator(P, Q_zp, L, 1, 1, 1, pl_gain=1.0)
    long_e0 = np.concatenate([e0] * 8)  # 2008 samples: past 2000, the matrix-free path
    es = fixed_point_errors(P, P, Q_zp, L, D, long_e0, 1)
    ref = []
    n = long_e0.size
    A = np.eye(n) - (Q_zp * (1.0 - L * P)).lifted(n)
    s = np.linalg.solve(A, (Q_zp * L).apply(long_e0))
    ref.append(long_e0 - P.apply(s))
    s = np.linalg.solve(A, (Q_zp * L).apply(long_e0) + D.apply(ref[0]))
    ref.append(long_e0 - P.apply(s))
    for a, b in zip(es[1:], ref, strict=True):
        assert np.linalg.norm(a - b) <= 1e-8 * np.linalg.norm(long_e0)


# --- eq. (12) with P̂L = g -----------------------------------------------------------------
@pytest.mark.parametrize("kmn", [(1, 0, 1), (1, 1, 1), (1, 1, 2), (2, 1, 3), (3, 2, 2)])
@pytest.mark.parametrize("g", [1.0, 0.7])
def test_cancelled_eq12_is_eq12_in_frequency_response(kmn, g, P, Q_zp):
    """With L = g P^-1, the cancelled form equals eq. (12) as written (frequency response)."""
    L = inverse_l(P, gain_factor=g)
    assert exact_inverse_gain(P, L) == pytest.approx(g)
    a = compensator(P, Q_zp, L, *kmn, pl_gain=g).freqresp(W)
    b = compensator(P, Q_zp, L, *kmn).freqresp(W)
    assert np.max(np.abs(a - b)) <= 1e-8 * np.max(np.abs(b))


@pytest.mark.parametrize("design", [1, 2, 3, 4])
def test_cancelled_eq12_equals_table1_in_frequency_response(design, P, Q_zp, L):
    k, m, n = {1: (1, 0, 0), 2: (1, 0, 1), 3: (1, 1, 1), 4: (1, 1, 2)}[design]
    a = compensator(P, Q_zp, L, k, m, n, pl_gain=1.0).freqresp(W)
    b = table1_compensator(design, P, Q_zp, L).freqresp(W)
    assert np.max(np.abs(a - b)) <= 1e-10 * max(1.0, np.max(np.abs(b)))


def test_213_stays_bounded_on_a_finite_trial(P, Q_zp, L, e0):
    """(k, m, n) = (2, 1, 3) on the nominal scenario: the final errors decrease (eq. (19))."""
    D = compensator(P, Q_zp, L, 2, 1, 3, pl_gain=exact_inverse_gain(P, L))
    norms = [np.linalg.norm(e) for e in fixed_point_errors(P, P, Q_zp, L, D, e0, 2)]
    assert norms[1] == pytest.approx(4.71484, rel=1e-5)
    assert norms[1] > norms[2] > norms[3]
    assert norms[2] == pytest.approx(3.9546, rel=1e-3)
    assert norms[3] == pytest.approx(3.9096, rel=1e-3)


def test_exact_inverse_gain_only_for_the_exact_inverse(P):
    assert exact_inverse_gain(P, inverse_l(P, 0.5)) == pytest.approx(0.5)
    assert exact_inverse_gain(P, inverse_l(P_HAT)) is None
    assert exact_inverse_gain(P, butterworth_q(0.6, 2, TS)) is None


# --- L and zeros near the unit circle -----------------------------------------------------
def _fast_model():
    """A 2nd-order heading loop (1.5 rad/s, ζ = 0.7) sampled by ZOH at 1 kHz: a sampling zero
    at -0.9993."""
    num, den, _ = signal.cont2discrete(([2.25], [1.0, 2.1, 2.25]), 0.001, "zoh")
    return TransferFunction(np.ravel(num), den)


def test_sampling_zero_is_not_inverted():
    model = _fast_model()
    zeros = np.roots(np.trim_zeros(np.asarray(model.num), "f"))
    assert zeros[0] == pytest.approx(-0.9993, abs=1e-4)
    assert not invertible_zero(zeros[0])
    exact = inverse_l(model, method="exact")
    for method in ("auto", "zpetc"):
        L = inverse_l(model, method=method)
        nyq = abs(L.freqresp(np.array([np.pi]))[0])
        assert nyq < 1e-3 * abs(exact.freqresp(np.array([np.pi]))[0])
        pl = (model * L).freqresp(np.array([1e-3, 1e-2]))
        assert np.allclose(pl, 1.0, atol=1e-3)  # still the inverse at low frequency
        assert np.max(np.abs(np.angle(pl))) < 1e-6  # zero phase error


@pytest.mark.parametrize(
    ("z", "ok"),
    [(0.5, True), (0.95, True), (-0.5, True), (-0.8, True), (-0.9, False), (1.0, False)],
)
def test_invertible_zero_rule(z, ok):
    """Inverted when the inverse's peak gain is within NEAR_CIRCLE_RATIO of its DC gain."""
    assert invertible_zero(z) is ok
    if abs(z) < 1:
        assert (abs(1 - z) / (1 - abs(z)) <= NEAR_CIRCLE_RATIO) is ok


# --- the 2-norm from the structure (structured_norm_2) ------------------------------------
def _m(P, edge, model):
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge=edge)
    L = inverse_l(P if model == "nominal" else P_HAT)
    return Q * (1.0 - L * P)


def test_the_symbols_hinf_norm_is_no_bound_on_these_maps(P):
    """Why the 2-norm is computed, not bounded by ||f||_inf: with the exact inverse the
    symbol of M is 0, yet the trial's ends give ||M||_2 = 0.0943 (hold edge); under
    scenario 2's mismatch the hold edge lifts it from ||f||_inf = 0.3278 to 0.3527."""
    M = _m(P, "hold", "nominal")
    assert np.sqrt(symbol_peak(M)[1]) < 1e-12
    assert np.linalg.norm(M.lifted(300), 2) == pytest.approx(0.0943456803, rel=1e-9)
    Mm = _m(P, "hold", "mismatch")
    assert np.sqrt(symbol_peak(Mm)[1]) == pytest.approx(0.3277825905, rel=1e-9)
    assert np.linalg.norm(Mm.lifted(300), 2) == pytest.approx(0.3527480922, rel=1e-9)


@pytest.mark.parametrize(
    "edge, model", [("hold", "nominal"), ("odd", "nominal"), ("hold", "mismatch")]
)
def test_end_mode_norm_of_a_long_trial_equals_dense(edge, model, P):
    """A top singular vector at an end of the trial: N = 900 equals LAPACK to 1e-12."""
    M = _m(P, edge, model)
    value, upper, method = structured_norm_2(M, 900)
    assert method == "end mode" and upper == value
    assert value == pytest.approx(np.linalg.norm(M.lifted(900), 2), rel=1e-12)


def test_cluster_norm_is_a_tight_lower_value_under_its_upper(P):
    """The zero edge under mismatch: the top is the cluster's end below ||f||_inf; the value
    is a Ritz value (never above LAPACK's), within 2e-6 of it at N = 1000, and LAPACK's is
    below the upper value."""
    M = _m(P, "zero", "mismatch")
    value, upper, method = structured_norm_2(M, 1000)
    dense = np.linalg.norm(M.lifted(1000), 2)
    assert method == "cluster end"
    assert value <= dense * (1 + 1e-13) and dense <= upper
    assert (dense - value) / dense < 2e-6


def test_finite_trial_check_says_whether_the_learning_is_monotone(P):
    ok = finite_trial_check(P, butterworth_q(0.6, 2, TS, True, "hold"), inverse_l(P), 700)
    assert ok.monotone and ok.norm_2_method == "end mode"
    bad = finite_trial_check(P, butterworth_q(0.6, 2, TS, True, "odd"), inverse_l(P), 700)
    assert bad.norm_2 == pytest.approx(2.45006142308, rel=1e-11) and not bad.monotone


@settings(max_examples=6, deadline=None, derandomize=True)
@given(
    edge=st.sampled_from(EDGE_RULES),
    scale=st.floats(0.7, 1.3),
    n=st.integers(601, 720),
)
def test_structured_norm_is_never_above_dense_and_its_upper_never_below(edge, scale, n, P):
    """Property, for a model of eq. (20) with its gain off by ``scale``: the value is at most
    LAPACK's largest singular value (to rounding) and the upper value at least it; where the
    method is an end mode both equal it to 1e-11."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge=edge)
    L = inverse_l(TransferFunction(np.asarray(P.num) * scale, P.den))
    M = Q * (1.0 - L * P)
    value, upper, method = structured_norm_2(M, n)
    dense = float(np.linalg.norm(M.lifted(n), 2))
    if method == "Lanczos":
        assert value <= dense * (1 + 1e-10)
        return
    assert value <= dense * (1 + 1e-11) and dense <= upper * (1 + 1e-11)
    if method == "end mode":
        assert value == pytest.approx(dense, rel=1e-11)
