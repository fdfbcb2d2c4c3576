"""gcs_ilc.core.learning: Algorithm 1's fixed points (eqs. (7)-(8), (19)), the update formula of
learn(), the convergence rules (eq. (6), plateau), the guard, bounds, and input checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.core.design import TABLE1, finite_trial_check, gamma_lifted, omega, table1_compensator
from gcs_ilc.core.learning import (
    LearningLaw,
    initial_state,
    learn,
    limit_learning_signal,
    paper_converged,
    plateau_converged,
)

from .conftest import rel


def _fixed_point(P, Q, L, e0, comp, s=None, tol=1e-15, max_iter=3000):
    """Iterate s <- Q(s + L(e0 - P s)) + comp until ||Δs|| <= tol ||s||; return (s, e)."""
    s = np.zeros_like(e0) if s is None else s
    for _ in range(max_iter):
        s_next = Q.apply(s + L.apply(e0 - P.apply(s))) + comp
        if np.linalg.norm(s_next - s) <= tol * np.linalg.norm(s_next):
            return s_next, e0 - P.apply(s_next)
        s = s_next
    raise AssertionError("no fixed point")


@pytest.fixture(scope="module")
def causal_case(P, Q_causal, L_causal, N, e0):
    ft = finite_trial_check(P, Q_causal, L_causal, N)
    assert ft.converges  # ρ = q0 ≈ 0.028 (lower-triangular map)
    G = gamma_lifted(P, Q_causal, L_causal, N)
    s_a, e_a = _fixed_point(P, Q_causal, L_causal, e0, np.zeros(N))
    return G, s_a, e_a


def test_traditional_fixed_point_is_gamma_e0(causal_case, e0):
    """Eqs. (7)-(8): e_a == Γ e_0, Γ = [1 - Q(1 - PL)]^-1 (1 - Q), all filters causal."""
    G, _, e_a = causal_case
    assert rel(e_a, G @ e0) < 1e-9
    assert np.linalg.norm(e_a) < 0.5 * np.linalg.norm(e0)


@pytest.mark.parametrize("design", [1, 2, 3, 4])
def test_compensated_fixed_points_are_omega_gamma(design, causal_case, P, Q_causal, L_causal, e0):
    """Eq. (19): e_b == Ω Γ e_a after adding Δ{e_a}; e_c == Ω Γ e_b after adding Δ{e_b}."""
    G, s_a, e_a = causal_case
    D = table1_compensator(design, P, Q_causal, L_causal)
    OG = omega(P, Q_causal, L_causal, *TABLE1[design]).lifted(e0.size) @ G
    s_b, e_b = _fixed_point(P, Q_causal, L_causal, e0, D.apply(e_a), s_a)
    _, e_c = _fixed_point(P, Q_causal, L_causal, e0, D.apply(e_a) + D.apply(e_b), s_b)
    assert rel(e_b, OG @ e_a) < 1e-9
    assert rel(e_c, OG @ e_b) < 1e-9


def _run(law, P, e0, trials, noise=None):
    state = initial_state(e0.size)
    updates = []
    for j in range(trials):
        e = e0 - P.apply(state.s)
        if noise is not None:
            e = e + noise(j)
        u = learn(law, state, e)
        updates.append((state, e, u))
        state = u.state
    return state, updates


@pytest.mark.parametrize("design", [2, 3, 4])
def test_learn_reaches_the_same_fixed_points(design, causal_case, P, Q_causal, L_causal, e0):
    """learn() with σ = 1e-13 (eq. (6) fires only at the fixed point), guard off: its set E is
    (e_a, e_b, e_c) with e_a = Γ e_0, e_b = ΩΓ e_a, e_c = ΩΓ e_b; every state it produces
    follows s_{j+1} = Q(s_j + L e_j) + Σ_{e∈E} Δ{e}."""
    G, _, _ = causal_case
    D = table1_compensator(design, P, Q_causal, L_causal)
    OG = omega(P, Q_causal, L_causal, *TABLE1[design]).lifted(e0.size) @ G
    law = LearningLaw(Q_causal, L_causal, D, sigma=1e-13, guard=False)
    state, updates = _run(law, P, e0, 90)
    E = state.final_errors
    assert len(E) == 3
    assert rel(E[0], G @ e0) < 1e-9
    assert rel(E[1], OG @ E[0]) < 1e-9
    assert rel(E[2], OG @ E[1]) < 1e-9
    fired = [j for j, c in enumerate(state.converged) if c]
    assert len(fired) >= 3 and fired[0] > 5
    for before, e, u in updates:
        after = u.state
        np.testing.assert_allclose(
            after.compensation,
            sum((D.apply(x) for x in after.final_errors), np.zeros(e0.size)),
            atol=1e-9,
        )
        expected = Q_causal.apply(before.s + L_causal.apply(e)) + after.compensation
        np.testing.assert_allclose(after.s, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
        assert u.error_norm == pytest.approx(np.linalg.norm(e))
        assert after.law_terms[-1] == before.n_terms
        assert u.law_updated == (after.n_terms == before.n_terms + 1)
    assert state.iteration == 90 and len(state.norms) == 90


def test_exact_inverse_design2_error_vanishes_after_update(P, Q_zp, L, e0):
    """Exact one-step-lead inverse, design 2 (Δ = L), nominal plant, zero-phase hold Q: one
    trial after the first law update the error is ~0 (e_a[0] = 0, so P L e_a = e_a)."""
    law = LearningLaw(Q_zp, L, table1_compensator(2, P, Q_zp, L), sigma=1e-13)
    state = initial_state(e0.size)
    for _ in range(60):
        u = learn(law, state, e0 - P.apply(state.s))
        state = u.state
        if u.law_updated:
            break
    assert u.law_updated and state.n_terms == 1
    e_next = e0 - P.apply(state.s)
    assert np.linalg.norm(state.final_errors[0]) > 1.0
    assert np.linalg.norm(e_next) < 1e-9 * np.linalg.norm(e0)


# --- convergence rules --------------------------------------------------------------------
@pytest.mark.parametrize(
    "now, prev, sigma, expected",
    [
        (5.0, 5.0, 1e-5, True),  # equal norms
        (5.0 * (1 - 1e-6), 5.0, 1e-5, True),  # tiny decrease
        (4.0, 5.0, 1e-5, False),  # still learning
        (5.0 * (1 + 1e-12), 5.0, 1e-5, False),  # any increase
        (6.0, 5.0, 1.0, False),
        (0.0, 0.0, 1e-5, True),  # zero norms
        (0.0, 1.0, 1e-5, False),
        (1.0, 0.0, 1e-5, False),
        (0.99, 1.0, 0.01, False),  # strict <
        (0.995, 1.0, 0.01, True),
    ],
)
def test_paper_converged_eq6(now, prev, sigma, expected):
    assert paper_converged(now, prev, sigma) is expected


@pytest.mark.parametrize(
    "norms, expected",
    [
        ([10.0, 9.99, 9.985], True),
        ([10.0, 9.99, 10.5], True),  # an increase counts as no improvement
        ([10.0, 9.0, 8.99], False),  # the first step improved 10 %
        ([10.0, 9.99], False),  # too few trials
        ([20.0, 10.0, 9.99, 9.98], True),  # only the last `trials` steps matter
        ([0.0, 0.0, 0.0], True),
        ([1.0, 0.98, 0.9604], False),  # exactly 2 % is still an improvement
    ],
)
def test_plateau_rule_on_hand_sequences(norms, expected):
    assert plateau_converged(norms, tolerance=0.02, trials=2) is expected


def test_plateau_fires_with_fresh_noise_where_eq6_never_does(P, Q_zp, L, e0):
    """Fresh measurement noise every trial (seeded, 0.1 deg): in 10 runs of 14 trials eq. (6)
    with σ = 1e-5 never fires (the norm jitters far more than σ), the plateau rule always does,
    and only after the learning has settled (never on the first trials)."""
    paper_fired = plateau_fired = 0
    for run in range(10):
        for rule in ("paper", "plateau"):
            rng = np.random.default_rng(run)
            law = LearningLaw(Q_zp, L, L, sigma=1e-5, convergence=rule)
            state, _ = _run(
                law, P, e0, 14, noise=lambda j, rng=rng: 0.1 * rng.standard_normal(e0.size)
            )
            fired = [j for j, c in enumerate(state.converged) if c]
            if rule == "paper":
                paper_fired += bool(fired)
            else:
                plateau_fired += bool(fired)
                if fired:
                    assert fired[0] >= 2
    assert paper_fired == 0
    assert plateau_fired == 10


def test_plateau_counts_only_trials_under_the_current_law(Q_zp, L):
    """After a law update the plateau needs `trials` fresh steps under the new law."""
    law = LearningLaw(Q_zp, L, None, convergence="plateau", plateau_trials=2)
    state = initial_state(4)
    flags = []
    for norm in (10.0, 9.999, 9.998, 9.997):
        e = np.full(4, norm / 2.0)
        flags.append(learn(law, state, e).converged)
        state = learn(law, state, e).state
    assert flags == [False, False, True, True]


# --- guard --------------------------------------------------------------------------------
def test_guard_backtracks_a_worsening_term(P, Q_causal, L, e0):
    """Causal 2nd-order Q + exact one-step-lead inverse, design 4, reference #1: without the
    guard the second Δ term makes the converged error worse (e_c > e_b) and the campaign ends
    far worse. With it, the first trial under each new term is judged: the worsening second
    and third terms are shrunk (gain 1/2, 1/4, ...) and flown again until they improve, so no
    trial after a judged one is above the converged error it was judged against, and the
    campaign ends below e_b."""
    D = table1_compensator(4, P, Q_causal, L)
    guarded, ups = _run(LearningLaw(Q_causal, L, D, sigma=1e-5), P, e0, 14)
    free, _ = _run(LearningLaw(Q_causal, L, D, sigma=1e-5, guard=False), P, e0, 14)
    final_guarded = np.linalg.norm(e0 - P.apply(guarded.s))
    final_free = np.linalg.norm(e0 - P.apply(free.s))
    free_finals = [np.linalg.norm(x) for x in free.final_errors]
    assert free.n_terms >= 3 and free_finals[2] > free_finals[1]  # the worsening is real
    shrinks = [u for _, _, u in ups if any("shrank term" in n for n in u.notes)]
    assert shrinks and all(not u.law_updated for u in shrinks)
    assert min(guarded.term_gains) < 1.0
    assert final_guarded < free_finals[1]
    assert final_free > 3.0 * final_guarded


def test_guard_withdraws_a_term_that_no_gain_rescues(P, Q_zp, L, e0):
    """Δ = -L makes the error worse at every gain: halved down to 1/16, then withdrawn and the
    law frozen; the trial after the withdrawal flies the converged law again."""
    law = LearningLaw(Q_zp, L, -1.0 * L, convergence="plateau")
    state, ups = _run(law, P, e0, 14)
    notes = [n for _, _, u in ups for n in u.notes]
    assert sum("shrank term 1" in n for n in notes) == 4  # 1/2, 1/4, 1/8, 1/16
    assert any("withdrew term 1 and froze the law" in n for n in notes)
    assert state.frozen and state.withdrawn == 1 and state.n_terms == 0
    converged_norm = next(u.error_norm for _, _, u in ups if u.law_updated)
    after = [u.error_norm for _, _, u in ups][-3:]
    assert max(after) <= converged_norm * (1 + 1e-6)


def test_convergence_guard_withdraws_a_term_whose_final_error_is_worse(P, Q_zp, L, e0):
    """The second guard (eq. (19)): a converged error not below the last element of E
    withdraws that element's term and freezes the law."""
    from gcs_ilc.core.learning import LearningState

    law = LearningLaw(Q_zp, L, L, convergence="plateau")
    e_small = 1e-3 * e0
    state = LearningState(
        s=np.zeros(e0.size),
        final_errors=(e_small,),
        compensation=L.apply(e_small),
        norms=(5.0, 5.0),
        converged=(False, False),
        law_terms=(1, 1),
        term_gains=(1.0,),
    )
    u = learn(law, state, 5.0 / np.linalg.norm(e0) * e0)
    assert u.converged and u.withdrawn and u.state.frozen and u.state.n_terms == 0
    assert np.allclose(u.state.compensation, 0.0, atol=1e-12)


# --- bounds -------------------------------------------------------------------------------
signals = st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=60).map(np.array)
limits = st.floats(0.01, 500.0) | st.just(np.inf)


@settings(max_examples=100, deadline=None)
@given(s=signals, max_abs=limits, max_step=limits)
def test_limit_learning_signal(s, max_abs, max_step):
    """out = limit(s): |out| <= max_abs, |out[t] - out[t-1]| <= max_step with out[-1] := 0;
    limit(out) == out (idempotent); s already within bounds comes back unchanged; the count
    is the number of changed samples; s itself is not modified."""
    s_copy = s.copy()
    out, changed = limit_learning_signal(s, max_abs, max_step)
    np.testing.assert_array_equal(s, s_copy)
    assert np.all(np.abs(out) <= max_abs)
    assert np.all(np.abs(np.diff(np.r_[0.0, out])) <= max_step * (1 + 1e-12))
    assert changed == int(np.count_nonzero(out != s))
    again, changed_again = limit_learning_signal(out, max_abs, max_step)
    np.testing.assert_array_equal(again, out)
    assert changed_again == 0
    inside = np.clip(s, -max_abs, max_abs)
    prev = np.r_[0.0, inside[:-1]]
    # "within bounds" as the float arithmetic sees it: prev - step <= s[t] <= prev + step
    if np.all((inside <= prev + max_step) & (inside >= prev - max_step)):
        np.testing.assert_array_equal(limit_learning_signal(inside, max_abs, max_step)[0], inside)


def test_learn_applies_the_bounds_and_counts_them(P, Q_zp, L, e0):
    law = LearningLaw(Q_zp, L, None, max_learning_signal_deg=2.0, max_learning_step_deg=0.5)
    u = learn(law, initial_state(e0.size), e0)
    assert np.abs(u.state.s).max() <= 2.0
    assert np.abs(np.diff(np.r_[0.0, u.state.s])).max() <= 0.5 + 1e-12
    assert u.state.clamped_samples > 0 and any("clamped" in n for n in u.notes)


def test_a_new_term_is_shrunk_not_cut(P, Q_zp, L, e0):
    """A Δ term that would break the bounds is added at the largest gain that fits: the next
    signal minus the term-free one is g Δ{e} exactly, not a sample-wise cut of it."""
    from gcs_ilc.core.learning import LearningState

    e_conv = 0.05 * e0
    n_conv = float(np.linalg.norm(e_conv))
    law = LearningLaw(Q_zp, L, L, convergence="plateau", max_learning_step_deg=3.0)
    state = LearningState(
        s=np.zeros(e0.size),
        compensation=np.zeros(e0.size),
        norms=(n_conv, n_conv),  # a flat plateau (a rising one adds no term)
        converged=(False, False),
        law_terms=(0, 0),
    )
    u = learn(law, state, np.linalg.norm(e_conv) / np.linalg.norm(e0) * e0)
    assert u.law_updated
    g = u.state.term_gains[0]
    assert law.min_term_gain <= g < 1.0
    base = learn(
        LearningLaw(Q_zp, L, None, max_learning_step_deg=3.0), state, u.state.final_errors[0]
    )
    np.testing.assert_allclose(
        u.state.s - base.state.s, g * L.apply(u.state.final_errors[0]), atol=1e-9
    )
    assert np.abs(np.diff(np.r_[0.0, u.state.s])).max() <= 3.0 * (1 + 1e-9)
    assert any("shrunk to gain" in n for n in u.notes)


# --- inputs -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(250),
        np.zeros(252),
        np.zeros((251, 1)),
        np.r_[np.zeros(250), np.nan],
        np.r_[np.inf, np.zeros(250)],
    ],
)
def test_learn_rejects_wrong_shapes_and_non_finite(bad, Q_zp, L, N):
    law = LearningLaw(Q_zp, L, None)
    with pytest.raises(ValueError):
        learn(law, initial_state(N), bad)


def test_law_rejects_unknown_convergence_rule(Q_zp, L):
    with pytest.raises(ValueError, match="convergence"):
        LearningLaw(Q_zp, L, None, convergence="sometimes")


def test_learn_is_pure(P, Q_zp, L, e0):
    state = initial_state(e0.size)
    e = e0.copy()
    law = LearningLaw(Q_zp, L, L)
    a = learn(law, state, e)
    b = learn(law, state, e)
    np.testing.assert_array_equal(state.s, 0.0)
    np.testing.assert_array_equal(e, e0)
    np.testing.assert_array_equal(a.state.s, b.state.s)
    assert state.norms == () and a.state.norms == (pytest.approx(np.linalg.norm(e0)),)


# --- a new term's noise (never worse than traditional ILC under fresh noise) ---------------
def _biased_trials(bias_energy, noise_std, m=3, n=20000, seed=3):
    """m errors b + ν_i with ||b||² = bias_energy and white ν_i of std noise_std."""
    rng = np.random.default_rng(seed)
    b = rng.standard_normal(n)
    b *= np.sqrt(bias_energy) / np.linalg.norm(b)
    return [b + noise_std * rng.standard_normal(n) for _ in range(m)]


@pytest.mark.parametrize(
    ("bias_energy", "k", "expected"),
    [
        (20000.0, 1, 0.5),  # ||b||² = E||ν||²: g* = 1/2
        (40000.0, 1, 0.5),  # g* = 2/3 -> 1/2 (log2 rounding)
        (40000.0, 2, 1.0),  # the mean of 2 trials halves the term's noise: g* = 4/5 -> 1
        (2000.0, 1, 0.125),  # g* = 1/11 -> 2^-3
        (0.0, 1, None),  # no bias: the term would be noise only (below 1/16: not added)
        (2.0e9, 1, 1.0),  # bias far above the noise
    ],
)
def test_noise_term_gain_is_the_least_expected_error_gain(bias_energy, k, expected, Q_zp, L):
    """E||e_new||² = ||b - g b||² + E||ν||² + g² E||ν||² / k (T = identity: an exact inverse
    cancels what it is built from) is least at g* = ||b||² / (||b||² + E||ν||² / k), estimated
    from three trials' mean and spread and rounded in log2."""
    from gcs_ilc.core.learning import noise_term_gain

    law = LearningLaw(Q_zp, L, L)
    g, note = noise_term_gain(law, _biased_trials(bias_energy, 1.0), k)
    if expected is None:
        assert g < law.min_term_gain and "term not added" in note
    else:
        assert g == expected
    assert (note == "") is (g == 1.0)


def test_noise_term_gain_keeps_a_noise_free_term_whole(Q_zp, L, e0):
    """Trials that differ by float32 rounding only (a noise-free vehicle): gain exactly 1."""
    from gcs_ilc.core.learning import noise_term_gain

    trials = [e0.astype(np.float32).astype(float), e0, e0 + 1e-7]
    assert noise_term_gain(LearningLaw(Q_zp, L, L), trials, 1) == (1.0, "")


def test_plateau_design2_under_fresh_noise_ends_no_worse_than_traditional(
    P, Q_zp, L, e0, monkeypatch
):
    """A reference the learning tracks to well below the noise (e_0 / 1000: the bias Q leaves
    is 0.002 deg against 0.1 deg noise), fresh noise, the plateau rule, design 2 (Δ = L).
    As before (a term always added whole), it is written from one trial and carries that trial's
    noise into every later command: the campaign ends at 8.3 against traditional ILC's 4.1
    (1.25x over the last 8 trials, rms, once the second plateau, within the noise of the first
    final error, freezes the law; 1.6x before that rule; 10 of seeds 1-20 ended above
    traditional ILC). Judged
    for its noise, the term is not added and the campaign is traditional ILC's, trial for
    trial (2 of the 20 seeds still end above it, by chance estimates; not this one)."""
    from gcs_ilc.core import learning

    e_ref = 1e-3 * e0
    rng_seed = 7

    def noise(j):
        return 0.1 * np.random.default_rng([rng_seed, j]).standard_normal(e0.size)

    trad, _ = _run(LearningLaw(Q_zp, L, None, convergence="plateau"), P, e_ref, 20, noise)
    law = LearningLaw(Q_zp, L, L, convergence="plateau")
    d2, ups = _run(law, P, e_ref, 20, noise)
    monkeypatch.setattr(learning, "noise_term_gain", lambda *a: (1.0, ""))
    unjudged, _ = _run(law, P, e_ref, 20, noise)
    tail = slice(-8, None)
    rms = {
        k: np.sqrt(np.mean(np.square(s.norms[tail])))
        for k, s in (("trad", trad), ("d2", d2), ("unjudged", unjudged))
    }
    assert unjudged.n_terms >= 1 and rms["unjudged"] > 1.2 * rms["trad"]
    assert unjudged.norms[-1] > 2.0 * trad.norms[-1]
    assert d2.n_terms == 0 and d2.frozen
    assert any("term not added" in n for _, _, u in ups for n in u.notes)
    assert d2.norms == trad.norms


def test_a_spread_within_the_measurement_resolution_is_not_noise(Q_zp, L):
    """Errors at the float32 rounding level (the default mission's second and third terms):
    their spread is as large as their bias, which as noise would halve the term; within
    3 x the norm resolution it is rounding, and the term stays whole."""
    from dataclasses import replace

    from gcs_ilc.core.learning import noise_term_gain

    trials = _biased_trials(2e-10 * 20000, 1e-5, n=20000)  # ||b||² = E||ν||² = 2e-6
    law = LearningLaw(Q_zp, L, L)
    assert noise_term_gain(law, trials, 1)[0] == 0.5
    spread = np.sqrt(2e-6)  # rms of ||e_i - mean|| for three such trials ~ ||ν||
    assert noise_term_gain(replace(law, norm_resolution=spread), trials, 1) == (1.0, "")
    assert noise_term_gain(replace(law, norm_resolution=spread / 10), trials, 1)[0] == 0.5
