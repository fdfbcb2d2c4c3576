"""gcs_ilc.core.design: Q, L, Δ (eq. (12) against Table 1, eq. (16)) and the guideline checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs_ilc.core.design import (
    TABLE1,
    band_checks,
    butterworth_q,
    compensator,
    finite_trial_check,
    gamma_freqresp,
    inverse_l,
    is_minimum_phase,
    omega,
    table1_compensator,
)
from gcs_ilc.core.filters import TransferFunction
from gcs_ilc.errors import FilterError

from .conftest import TS

W = np.linspace(1e-4, np.pi, 801)
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
P_HAT = TransferFunction([0.0, 0.01241], [0.7175, -1.292, 0.587])  # eq. (21)


def _q(zero_phase):
    return butterworth_q(0.6, 2, TS, zero_phase=zero_phase)


def _max_rel(a, b):
    return float(np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b))))


# --- eq. (12) against Table 1 -------------------------------------------------------------
@pytest.mark.parametrize("zero_phase", [False, True])
@pytest.mark.parametrize("design", [1, 2, 3, 4])
def test_eq12_equals_table1_in_frequency_response(design, zero_phase, P, L):
    Q = _q(zero_phase)
    k, m, n = TABLE1[design]
    a = compensator(P, Q, L, k, m, n).freqresp(W)
    b = table1_compensator(design, P, Q, L).freqresp(W)
    assert _max_rel(a, b) < 1e-9


@pytest.mark.parametrize("design", [1, 2, 3, 4])
def test_eq12_equals_table1_lifted_all_causal(design, P, Q_causal, L_causal, N):
    """Causal Q and causal L: lower-triangular Toeplitz operators commute, so the lifted forms
    agree to rounding."""
    k, m, n = TABLE1[design]
    a = compensator(P, Q_causal, L_causal, k, m, n).lifted(N)
    b = table1_compensator(design, P, Q_causal, L_causal).lifted(N)
    assert _max_rel(a, b) < 1e-9


@pytest.mark.parametrize("zero_phase", [False, True])
@pytest.mark.parametrize("design", [3, 4])
def test_eq12_vs_table1_lifted_non_causal_differ_only_at_edges(design, zero_phase, P, L, N):
    """With the one-step-lead L (held input) or a zero-phase Q the finite-trial operators do not
    commute: eq. (12) and Table 1 give different matrices, but only through the trial's edges;
    the interior block (60 samples from each edge) agrees to 1e-9. Designs 1-2 are the same
    expression (design 2: QL + (1 - Q)L == L exactly)."""
    Q = _q(zero_phase)
    k, m, n = TABLE1[design]
    a = compensator(P, Q, L, k, m, n).lifted(N)
    b = table1_compensator(design, P, Q, L).lifted(N)
    scale = np.abs(b).max()
    assert np.abs(a - b).max() / scale > 1e-3
    assert np.abs(a - b)[60:-60, 60:-60].max() / scale < 1e-9


@pytest.mark.parametrize("zero_phase", [False, True])
def test_design2_equals_l_lifted_even_when_non_causal(zero_phase, P, L, N):
    a = compensator(P, _q(zero_phase), L, 1, 0, 1).lifted(N)
    assert _max_rel(a, L.lifted(N)) < 1e-12


def test_table1_rejects_unknown_design_and_bad_kmn(P, Q_zp, L):
    with pytest.raises(FilterError):
        table1_compensator(5, P, Q_zp, L)
    for kmn in [(0, 0, 1), (1, -1, 1), (1, 0, -1), (1.5, 0, 1), (True, 0, 1)]:
        with pytest.raises(FilterError):
            compensator(P, Q_zp, L, *kmn)
        with pytest.raises(FilterError):
            omega(P, Q_zp, L, *kmn)


# --- eq. (16) -----------------------------------------------------------------------------
kmn = st.tuples(st.integers(1, 3), st.integers(0, 2), st.integers(0, 3))


@SETTINGS
@given(kmn=kmn, zero_phase=st.booleans(), model=st.sampled_from(["P", "P_hat"]))
def test_eq16_in_frequency_response(kmn, zero_phase, model, P, L):
    """P Δ == P Q L + (1 - Q)(1 - Ω) with Ω = (1 - P^k L^k Q^m)^n, for L = inverse of the model
    (exact or built on P-hat of eq. (21))."""
    Q = _q(zero_phase)
    Lm = L if model == "P" else inverse_l(P_HAT)
    lhs = (P * compensator(P, Q, Lm, *kmn)).freqresp(W)
    rhs = (P * Q * Lm + (1.0 - Q) * (1.0 - omega(P, Q, Lm, *kmn))).freqresp(W)
    assert _max_rel(lhs, rhs) < 1e-9


@settings(max_examples=12, deadline=None)
@given(kmn=kmn)
def test_eq16_lifted_all_causal(kmn, P, Q_causal, L_causal):
    """Same identity on a finite trial with causal Q and causal L (they commute):
    max|lhs - rhs| <= 1e-12 * max(1, max|lifted(L^k Q^m)|^n). The bound is relative to the
    largest intermediate term, since L = A/b1 has gain ~290, and L^k's large gains cost digits
    that no ordering of the pieces can recover (k = 3, n = 3: terms ~1e20, result ~3)."""
    k, m, n_ = kmn
    n = 120
    lhs = (P * compensator(P, Q_causal, L_causal, *kmn)).lifted(n)
    rhs = P * Q_causal * L_causal + (1.0 - Q_causal) * (1.0 - omega(P, Q_causal, L_causal, *kmn))
    rhs = rhs.lifted(n)
    big = max(1.0, float(np.abs(((L_causal**k) * (Q_causal**m)).lifted(n)).max()) ** n_)
    assert np.abs(lhs - rhs).max() <= 1e-12 * big


@pytest.mark.parametrize("design", [1, 2, 3, 4])
def test_eq16_lifted_table1_designs(design, P, Q_causal, L_causal, N):
    """For Table 1's designs (small gains) eq. (16) holds in lifted form to 1e-9 relative."""
    kmn_ = TABLE1[design]
    lhs = (P * table1_compensator(design, P, Q_causal, L_causal)).lifted(N)
    rhs = P * Q_causal * L_causal + (1.0 - Q_causal) * (1.0 - omega(P, Q_causal, L_causal, *kmn_))
    assert _max_rel(lhs, rhs.lifted(N)) < 1e-9


# --- L ------------------------------------------------------------------------------------
MIN_PHASE_MODELS = [
    TransferFunction([0.0, 0.01241], [0.9829, -1.775, 0.8041]),
    P_HAT,
    TransferFunction([0.0, 0.0, 0.2, 0.1], [1.0, -0.6]),  # delay 2, zero at -0.5
    TransferFunction([0.5, 0.2], [1.0, -1.2, 0.5]),  # no delay
]


@pytest.mark.parametrize("model", MIN_PHASE_MODELS)
@pytest.mark.parametrize("g", [1.0, 0.6])
def test_exact_inverse_frequency_response(model, g):
    """Minimum phase: P L == g at every frequency, with lead == the model's delay."""
    assert is_minimum_phase(model)
    L = inverse_l(model, gain_factor=g)
    delay = int(np.argmax(np.asarray(model.num) != 0))
    assert L.lead == delay
    np.testing.assert_allclose((model * L).freqresp(W), g, rtol=1e-10, atol=1e-12)


def test_exact_inverse_on_a_finite_trial(P, L, N, e0):
    """With a one-step delay P and lead-1 L (input held past the end):
    - P(L(x)) == x except through x[0]: lifted(P L) == I outside column 0, since L(x)[-1] is
      not seen (x[-1] := 0 before the trial); so P(L(x)) == x exactly when x[0] == 0;
    - L(P(x)) == x except the last sample (the held value stands in for y[N])."""
    eye = np.eye(N)
    pl = (P * L).lifted(N)
    lp = (L * P).lifted(N)
    assert np.abs(pl - eye)[:, 1:].max() < 1e-12
    assert np.abs(pl - eye)[:, 0].max() > 0.1
    assert np.abs(lp - eye)[:-1].max() < 1e-12
    assert np.abs(lp - eye)[-1].max() > 0.1
    assert e0[0] == 0.0
    np.testing.assert_allclose(P.apply(L.apply(e0)), e0, atol=1e-12 * np.abs(e0).max())


NMP = TransferFunction([0.0, 0.01, 0.015], [0.9829, -1.775, 0.8041])  # zero at z = -1.5


def test_zpetc_has_zero_phase_error_and_gain_at_most_one():
    assert not is_minimum_phase(NMP)
    L = inverse_l(NMP)
    assert L.lead == 2
    pl = (NMP * L).freqresp(W)
    assert np.max(np.abs(np.angle(pl))) < 1e-9
    assert np.max(np.abs(pl)) <= 1.0 + 1e-12
    np.testing.assert_allclose((NMP * L).freqresp(0.0), 1.0, rtol=1e-12)
    assert np.abs(pl[-1]) < 0.05  # the gain error sits at high frequency
    assert np.all(np.diff(np.abs(pl)) <= 1e-12)


def test_exact_inverse_of_non_minimum_phase_raises():
    with pytest.raises(FilterError, match="zpetc"):
        inverse_l(NMP, method="exact")
    with pytest.raises(FilterError):
        inverse_l(NMP, method="stable-inversion")
    with pytest.raises(FilterError):
        inverse_l(TransferFunction([0.0, 0.0], [1.0]))
    with pytest.raises(FilterError, match="z = 1"):
        inverse_l(TransferFunction([0.0, 1.0, -1.0], [1.0, -0.5]), method="zpetc")


# --- Q ------------------------------------------------------------------------------------
@pytest.mark.parametrize("order", [1, 2, 4])
def test_butterworth_cutoff_gains(order):
    w_c = 2 * np.pi * 0.6 * TS
    causal = butterworth_q(0.6, order, TS, zero_phase=False)
    zp = butterworth_q(0.6, order, TS, zero_phase=True)
    assert causal.is_causal and not zp.is_causal
    np.testing.assert_allclose(20 * np.log10(abs(causal.freqresp(w_c))), -3.0103, atol=1e-3)
    np.testing.assert_allclose(20 * np.log10(abs(zp.freqresp(w_c))), -6.0206, atol=1e-3)
    np.testing.assert_allclose(abs(causal.freqresp(0.0)), 1.0, rtol=1e-12)
    np.testing.assert_allclose(causal.freqresp_hz(0.6, TS), causal.freqresp(w_c))
    assert np.all(np.diff(np.abs(causal.freqresp(W))) <= 1e-12)


@pytest.mark.parametrize("cutoff", [5.0, 6.0, 0.0, -1.0])
def test_butterworth_cutoff_outside_band_raises(cutoff):
    with pytest.raises(FilterError, match="cutoff"):
        butterworth_q(cutoff, 2, TS)


def test_butterworth_bad_order_raises():
    for order in (0, 1.5):
        with pytest.raises(FilterError, match="order"):
            butterworth_q(0.6, order, TS)


# --- guideline checks and the finite-trial truth ------------------------------------------
def test_scenario1_hold_checks_pass_and_trial_map_contracts(P, L, N):
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge="hold")
    checks = {c.name: c for c in band_checks(P, Q, L, TS, 1.0, kmn=(1, 0, 1))}
    assert checks["Lambda"].ok and checks["Lambda"].peak < 1e-9  # exact inverse: Λ = 0
    assert checks["Gamma"].ok and checks["Gamma"].peak < 1.0
    assert checks["Omega"].ok and checks["Omega"].peak < 1e-9  # design 2: Ω = 1 - PL = 0
    ft = finite_trial_check(P, Q, L, N)
    assert ft.converges and ft.spectral_radius < 0.2


def test_odd_padding_diverges_on_the_trial_although_band_check_passes(P, L, N):
    """The pitfall: filtfilt's odd padding plus the lead-1 inverse: ||Λ||∞ < 1 over 1 Hz
    but the actual N x N trial-to-trial map has spectral radius > 1."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge="odd")
    (lam,) = [c for c in band_checks(P, Q, L, TS, 1.0) if c.name == "Lambda"]
    assert lam.ok
    ft = finite_trial_check(P, Q, L, N)
    assert ft.spectral_radius > 1.0 and not ft.converges


def test_gamma_band_check_matches_closed_form(P, Q_causal, L_causal):
    w = 2 * np.pi * np.linspace(1e-3, 1.0, 2000) * TS
    (g,) = [c for c in band_checks(P, Q_causal, L_causal, TS, 1.0) if c.name == "Gamma"]
    q = Q_causal.freqresp(w)
    expected = np.abs((1 - q) / (1 - q * (1 - np.exp(-1j * w))))  # P L = z^-1
    np.testing.assert_allclose(g.peak, expected.max(), rtol=1e-3)
    np.testing.assert_allclose(
        gamma_freqresp(P, Q_causal, L_causal, w),
        (1 - q) / (1 - q * (1 - np.exp(-1j * w))),
        rtol=1e-10,
    )
    assert g.peak > 1.0 and not g.ok  # the notes' "||Γ|| reaches ~1.65 in band"
