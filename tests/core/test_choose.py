"""``compensator: auto`` (gcs_ilc.core.choose): what it predicts, what it excludes, what it
picks, on the paper's plant (eq. (20)) with the exact inverse L and the zero-phase Q."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_ilc.core.choose import CANDIDATES, choose_compensator, perturbed_plants
from gcs_ilc.core.design import TABLE1, compensator, iteration_matrix
from gcs_ilc.core.filters import TransferFunction

COV = np.diag([4e-8, 4e-8, 1e-10])  # a1, a2, b1: about what 0.02 deg noise leaves


@pytest.fixture(scope="module")
def r(r1):
    """The first 15 s of reference #1 (the lifted analysis is O(N^3): kept short)."""
    return r1[:151]


def test_candidates_hold_table1_and_are_bounded():
    assert set(TABLE1.values()) <= set(CANDIDATES)
    assert all(1 <= k <= 2 and 0 <= m <= 1 and 0 <= n <= 2 for k, m, n in CANDIDATES)


@pytest.fixture(scope="module")
def choice(P, Q_zp, L, r):
    return choose_compensator(P, Q_zp, L, r, orders=(2, 1, 1), covariance=COV)


def test_exact_model_and_inverse_choose_design_2(choice):
    """With L = P^-1, design 2 (Δ = L) takes the error to rounding after one update (eq. (19)
    with Ω = 0): nothing simpler or more complex does better."""
    assert choice.kmn == (1, 0, 1)
    chosen = next(c for c in choice.candidates if c.kmn == (1, 0, 1))
    assert chosen.predicted_norm < 1e-9 * choice.e0_norm


def test_predictions_are_the_finite_trial_fixed_points(choice, P, Q_zp, L, r):
    """||e_c|| of design 3 equals e_0 -> e_a -> e_b -> e_c computed directly in lifted form."""
    n = r.size
    dev = r - r[0]
    e0 = dev - P.apply(dev)
    D = compensator(P, Q_zp, L, 1, 1, 1)
    A = np.eye(n) - iteration_matrix(P, Q_zp, L, n)
    drive = (Q_zp * L).apply(e0)
    comp, e = np.zeros(n), e0 - P.apply(np.linalg.solve(A, drive))
    assert np.linalg.norm(e) == pytest.approx(choice.ea_norm, rel=1e-9)
    for _ in range(2):
        comp = comp + D.apply(e)
        e = e0 - P.apply(np.linalg.solve(A, drive + comp))
    c = next(c for c in choice.candidates if c.kmn == (1, 1, 1))
    assert c.predicted_norm == pytest.approx(np.linalg.norm(e), rel=1e-8)


def test_uncertainty_only_makes_the_score_worse(choice):
    for c in choice.candidates:
        assert c.worst_norm >= c.predicted_norm * (1 - 1e-12)
    assert choice.n_plants == 7  # the model and ±2σ along each of three axes


def test_expanding_updates_are_excluded_and_explained(choice):
    """k = 2 with n = 2 squares a large L^2 gain: its update map expands the error."""
    bad = [c for c in choice.candidates if not c.eligible]
    assert bad and all(c.spectral_radius > 1 for c in bad)
    assert (2, 0, 2) in {c.kmn for c in bad}
    text = "\n".join(choice.explain())
    assert "excluded: rho(T)" in text and "<- chosen" in text


def test_perturbed_plants_are_two_sigma_along_the_axes(P):
    plants = perturbed_plants(P, (2, 1, 1), COV)
    den0 = np.asarray(P.den) / P.den[0]
    steps = sorted(
        float(np.max(np.abs(np.asarray(p.den) - den0))) for p in plants[1:] if p.den != P.den
    )
    assert len(plants) == 7
    assert steps[-1] == pytest.approx(2 * np.sqrt(4e-8), rel=1e-9)


def test_a_mismatched_model_still_picks_among_contracting_designs(Q_zp, r):
    """Designed on eq. (21) (the paper's P̂) and predicted on it alone."""
    P_hat = TransferFunction([0.0, 0.01241], [0.7175, -1.292, 0.587])
    from gcs_ilc.core.design import inverse_l

    c = choose_compensator(P_hat, Q_zp, inverse_l(P_hat), r)
    assert c.n_plants == 1
    assert next(x for x in c.candidates if x.kmn == c.kmn).eligible


def test_trials_too_long_for_the_lifted_analysis_are_refused(P, Q_zp, L):
    from gcs_ilc.core.choose import MAX_SAMPLES
    from gcs_ilc.errors import FilterError

    with pytest.raises(FilterError, match="give the compensator explicitly"):
        choose_compensator(P, Q_zp, L, np.zeros(MAX_SAMPLES + 1))
