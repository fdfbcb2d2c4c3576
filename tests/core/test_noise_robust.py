"""The noise-robust parts of Algorithm 1's surroundings: eq. (6)'s "<=" within the measurement
resolution, the averaged convergence rule, samples no command can change, Δ from averaged
errors, the noise estimate, the finite-trial noise gain."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from gcs_ilc.core.design import butterworth_q, noise_gain
from gcs_ilc.core.learning import (
    LearningLaw,
    averaged_converged,
    initial_state,
    learn,
    noise_std_estimate,
    paper_converged,
)

from .conftest import TS

norms = st.floats(1e-3, 1e3)


@settings(max_examples=200, deadline=None)
@given(
    prev=norms, rel=st.floats(-1e-3, 1e-3), res=st.floats(0.0, 1e-2), sigma=st.floats(1e-7, 1e-2)
)
def test_eq6_within_resolution(prev, rel, res, sigma):
    """paper_converged(now, prev, σ, res) is eq. (6) with "<=" read as "<= prev + res": it
    agrees with eq. (6) as written whenever |now - prev| > res, and with res = 0 it is eq. (6)."""
    now = prev * (1 + rel)
    written = now <= prev and abs(now - prev) / prev < sigma
    assert paper_converged(now, prev, sigma, 0.0) == written
    if not prev < now <= prev + res:  # (as the code computes prev + res: no rounding edge)
        assert paper_converged(now, prev, sigma, res) == written
    else:
        assert paper_converged(now, prev, sigma, res) == (abs(now - prev) / prev < sigma)


def test_eq6_is_not_decided_by_rounding():
    """Two measurements of one converged trial that differ by float32 rounding (1e-8 relative)
    give the same decision either way round."""
    a, b, res = 4.71484, 4.71484 * (1 + 1e-8), 1e-4
    assert paper_converged(a, b, 1e-5, res) == paper_converged(b, a, 1e-5, res) is True


@settings(max_examples=200, deadline=None)
@given(
    level=st.floats(0.1, 100.0),
    k=st.integers(1, 5),
    drop=st.floats(0.0, 0.5),
    norm_std=st.floats(0.0, 1.0),
)
def test_averaged_rule(level, k, drop, norm_std):
    """With K trials per window: needs 2K norms under the law; converged exactly when the mean
    of the last K improves on the mean of the K before by less than tol + 3 sqrt(2/K) σ_norm."""
    before = [level] * k
    after = [level * (1 - drop)] * k
    assert not averaged_converged(before + after[:-1], k, 0.02, norm_std)
    improvement = level * drop
    threshold = 0.02 * level + 3.0 * np.sqrt(2.0 / k) * norm_std
    # on the boundary itself rounding decides (level 5, drop 0.02: 5 - 4.9 < 0.1 in floats)
    assume(abs(improvement - threshold) > 1e-9 * level)
    expected = improvement < threshold
    assert averaged_converged(before + after, k, 0.02, norm_std) == expected


def test_noise_estimate_recovers_the_noise_std():
    rng = np.random.default_rng(3)
    e = np.linspace(0, 1, 5000)
    errors = (e + rng.normal(0, 0.1, e.size), e + rng.normal(0, 0.1, e.size))
    law = LearningLaw(None, None, None)
    assert noise_std_estimate(law, errors) == pytest.approx(0.1, rel=0.03)
    assert noise_std_estimate(LearningLaw(None, None, None, noise_std_deg=0.5), errors) == 0.5
    assert noise_std_estimate(law, errors[:1]) == 0.0


def test_samples_no_command_can_change_are_not_learned(P, Q_zp, L, e0):
    """skip_samples = 1 (the model's one-step delay): e[0] has no effect on the next signal."""
    law = LearningLaw(Q_zp, L, L, skip_samples=1)
    a = learn(law, initial_state(e0.size), e0).state.s
    spiked = e0.copy()
    spiked[0] += 5.0
    b = learn(law, initial_state(e0.size), spiked).state.s
    np.testing.assert_array_equal(a, b)
    c = learn(LearningLaw(Q_zp, L, L), initial_state(e0.size), spiked).state.s
    assert np.max(np.abs(c - a)) > 1.0  # without the rule, L's gain ~140 on e[0] shows


def test_delta_is_built_from_the_mean_of_k_trials(P, Q_zp, L, e0):
    """average_trials = 3: at convergence (plateau, third flat trial) E gains the mean of the
    last 3 errors under the law, and the term is Δ of that mean."""
    law = LearningLaw(Q_zp, L, L, convergence="plateau", average_trials=3)
    state = initial_state(e0.size)
    errs = [e0 * (1 + 0.001 * i) for i in range(3)]
    for e in errs:
        u = learn(law, state, e)
        state = u.state
    assert u.law_updated and any("mean error of 3 trials" in n for n in u.notes)
    np.testing.assert_allclose(state.final_errors[-1], np.mean(errs, axis=0), rtol=1e-14)
    g = state.term_gains[-1]
    np.testing.assert_allclose(state.compensation, g * L.apply(np.mean(errs, axis=0)))


@pytest.mark.parametrize(("edge", "lo", "hi"), [("zero", 0.30, 0.34), ("hold", 0.8, 1.1)])
def test_noise_gain_of_the_edge_rules(edge, lo, hi, P, L, N):
    """Scenario 1 with e[0] not learned: the zero rule gives LTI theory's ~0.32, hold (which
    starts Q's passes from one amplified sample) about three times more."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge=edge)
    assert lo < noise_gain(P, Q, L, N, skip=1) < hi


def test_noise_gain_matrix_free_estimate_matches_dense(P, L):
    """Above 1500 samples the noise gain comes from 8 fixed random probes (GMRES): within 10 %
    of the exact Frobenius value computed densely."""
    Q = butterworth_q(0.6, 2, TS, zero_phase=True, edge="zero")
    exact = noise_gain(P, Q, L, 1500, skip=1)
    assert noise_gain(P, Q, L, 1501, skip=1) == pytest.approx(exact, rel=0.1)


def test_the_judgement_knows_the_noise_after_the_law_changed(P, Q_zp, L, e0):
    """When a term is added, the noise estimate from the trials before it travels with the
    state, so the first trial under the term is judged with a noise margin: a term that leaves
    the error where it was (up to noise) is not backtracked (10 seeds; without the margin about
    half of them would be)."""
    law = LearningLaw(Q_zp, L, 1e-9 * L, convergence="plateau")  # a term that changes nothing
    flat = 0.05 * e0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        state = initial_state(e0.size)
        for _ in range(3):
            u = learn(law, state, flat + rng.normal(0, 0.05, e0.size))
            state = u.state
        # at least the measurement's σ (the norms' own spread over 2 differences, at the
        # tests' one-sided level, may say more)
        assert u.law_updated and state.noise_std_est > 0.04
        u = learn(law, state, flat + rng.normal(0, 0.05, e0.size))
        assert not any("guard" in n for n in u.notes)
