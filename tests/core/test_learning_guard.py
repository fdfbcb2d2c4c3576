"""The guard and the plateau decision on averaged norms: the one-sided margin, the judgement of
the K trials under a new term by their mean, a rising plateau that adds no term, and a converged
error within the noise of the last final error that freezes the law."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.core.learning import (
    NORM_STD_PER_NOISE_STD,
    LearningLaw,
    LearningState,
    decision_trials,
    effective_noise_std,
    learn,
    noise_std_estimate,
    norm_margin,
    not_worse,
)

counts = st.integers(1, 20)
sigmas = st.floats(0.0, 10.0)
resolutions = st.floats(0.0, 1e-3)


@settings(max_examples=200, deadline=None)
@given(sigma=sigmas, res=resolutions, n_now=counts, n_ref=counts, z=st.floats(0.5, 5.0))
def test_margin_is_the_one_sided_test_on_a_difference_of_means(sigma, res, n_now, n_ref, z):
    """margin = z 1.25 σ sqrt(1/n_now + 1/n_ref) + resolution: never below the resolution, the
    resolution alone without noise, smaller with more trials on either side, symmetric."""
    law = LearningLaw(None, None, None, norm_resolution=res, judge_margin_sigmas=z)
    m = norm_margin(law, sigma, n_now, n_ref)
    expected = z * NORM_STD_PER_NOISE_STD * sigma * np.sqrt(1 / n_now + 1 / n_ref) + res
    assert m == pytest.approx(expected, rel=1e-12, abs=1e-300)
    assert m >= res
    assert norm_margin(law, 0.0, n_now, n_ref) == res
    assert norm_margin(law, sigma, n_now + 1, n_ref) <= m
    assert norm_margin(law, sigma, n_ref, n_now) == pytest.approx(m, rel=1e-12)


@settings(max_examples=200, deadline=None)
@given(ref=st.floats(1e-6, 1e3), rel=st.floats(-1.0, 1.0), sigma=sigmas, res=resolutions)
def test_not_worse_is_now_within_ref_plus_margin(ref, rel, sigma, res):
    law = LearningLaw(None, None, None, norm_resolution=res)
    now = ref * (1 + rel)
    m = norm_margin(law, sigma, 2, 3)
    assert not_worse(law, now, 2, ref, 3, sigma) == (now <= ref + m + 1e-9 * ref)
    assert not_worse(law, ref, 2, ref, 3, sigma)  # equal is never worse


@settings(max_examples=50, deadline=None)
@given(
    scales=st.lists(st.floats(0.1, 10.0), min_size=2, max_size=5),
    seed=st.integers(0, 1000),
)
def test_effective_noise_is_at_least_the_pooled_noise_and_the_norm_spread(scales, seed):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=40)
    errors = tuple(s * base for s in scales)
    law = LearningLaw(None, None, None)
    sigma = effective_noise_std(law, errors)
    assert sigma >= noise_std_estimate(law, errors) - 1e-15
    norms = np.array([np.linalg.norm(e) for e in errors])
    spread = np.sqrt(np.sum(np.diff(norms) ** 2) / (2 * (norms.size - 1)))
    assert sigma >= spread / NORM_STD_PER_NOISE_STD - 1e-12


def test_the_pooled_noise_estimate_uses_every_difference():
    """Three errors under one law: σ from both differences, not the last one alone."""
    rng = np.random.default_rng(5)
    e = np.linspace(0, 1, 4000)
    errors = tuple(e + rng.normal(0, 0.1, e.size) for _ in range(3))
    law = LearningLaw(None, None, None)
    assert noise_std_estimate(law, errors) == pytest.approx(0.1, rel=0.03)
    d = [errors[1] - errors[0], errors[2] - errors[1]]
    expected = np.sqrt(sum(float(x @ x) for x in d) / (2 * 2 * e.size))
    assert noise_std_estimate(law, errors) == pytest.approx(expected, rel=1e-12)


def test_decision_trials_per_rule():
    law = LearningLaw(None, None, None, plateau_trials=2, average_trials=4)
    assert decision_trials(law) == 1  # eq. (6): one trial against the one before
    assert decision_trials(LearningLaw(None, None, None, convergence="plateau")) == 3
    law = LearningLaw(None, None, None, convergence="averaged", average_trials=4)
    assert decision_trials(law) == 4


def _after_term(e0, L, level, sigma):
    """The state right after a Δ term was added at a plateau of three trials at ``level``."""
    e_c = level / np.linalg.norm(e0) * e0
    return LearningState(
        s=np.zeros(e0.size),
        final_errors=(e_c,),
        compensation=1e-9 * L.apply(e_c),
        norms=(level,) * 3,
        converged=(False, False, True),
        law_terms=(0, 0, 0),
        term_gains=(1.0,),
        judge_norm=level,
        noise_std_est=sigma,
    )


def test_the_guard_judges_the_mean_of_the_k_trials_under_a_term(Q_zp, L, e0):
    """Plateau rule (K = 3), σ = 0.01 known: three trials each 0.032 above the converged norm.
    The first (margin 3 x 1.25 x 0.01 x sqrt(1 + 1/3) = 0.0433) and the mean of two (0.0342)
    pass; the mean of three (0.0306) does not: the term is shrunk at the third trial, and the
    note says the mean and the margin."""
    sigma, level = 0.01, 1.0
    law = LearningLaw(Q_zp, L, 1e-9 * L, convergence="plateau", noise_std_deg=sigma)
    state = _after_term(e0, L, level, sigma)
    e = (level + 0.032) / np.linalg.norm(e0) * e0
    notes = []
    for _ in range(3):
        u = learn(law, state, e)
        notes.append(u.notes)
        state = u.state
    assert notes[0] == () and notes[1] == ()
    (note,) = notes[2]
    assert note.startswith("guard: mean |e| of the 3 trials under term 1 = 1.032 above the")
    assert "+ margin 0.0306 (3 sigma, one-sided)" in note and "shrank term 1 to gain 0.5" in note
    assert state.term_gains == (0.5,)


def test_one_trial_beyond_the_margin_is_acted_on_at_once(Q_zp, L, e0):
    """A first trial under the term already beyond its (wider) one-trial margin is backtracked
    without waiting for the other K - 1 (the 26-deg case of the sharp waypoints)."""
    law = LearningLaw(Q_zp, L, 1e-9 * L, convergence="plateau", noise_std_deg=0.01)
    state = _after_term(e0, L, 1.0, 0.01)
    u = learn(law, state, 1.05 / np.linalg.norm(e0) * e0)
    assert u.notes and u.notes[0].startswith("guard: |e| = 1.05 above the converged 1")
    assert u.state.term_gains == (0.5,)


def test_the_judgement_ends_after_k_trials_that_pass(Q_zp, L, e0):
    law = LearningLaw(Q_zp, L, 1e-9 * L, convergence="plateau", noise_std_deg=0.01)
    state = _after_term(e0, L, 1.0, 0.01)
    e = 1.02 / np.linalg.norm(e0) * e0
    judged = []
    for _ in range(4):
        state = learn(law, state, e).state
        judged.append(np.isfinite(state.judge_norm))
    assert judged == [True, True, False, False]


def test_a_rising_plateau_adds_no_term(Q_zp, L, e0):
    """Noise-free: two trials at 1.0, then one at 1.5. The plateau rule as written holds (an
    increase is no improvement), but the newest norm is above the mean of the two before by far
    more than the margin: no term from it, and the line says why."""
    law = LearningLaw(Q_zp, L, L, convergence="plateau")
    state = LearningState(
        s=np.zeros(e0.size),
        compensation=np.zeros(e0.size),
        norms=(1.0, 1.0),
        converged=(False, False),
        law_terms=(0, 0),
        recent_errors=(e0 / np.linalg.norm(e0),) * 2,
    )
    u = learn(law, state, 1.5 / np.linalg.norm(e0) * e0)
    assert not u.converged and not u.law_updated and u.state.n_terms == 0
    (note,) = u.notes
    assert note.startswith("plateau: |e| = 1.5 above the 1 of the 2 trials before + margin")
    assert note.endswith("not flat, no term")


def test_a_converged_error_within_the_noise_of_the_last_one_freezes_the_law(Q_zp, L, e0):
    """A second plateau whose mean is within the margin of the last final error (not below it
    by more than the noise) adds no term and withdraws none: the law is frozen."""
    law = LearningLaw(Q_zp, L, L, convergence="plateau", noise_std_deg=0.05)
    e_last = 1.0 / np.linalg.norm(e0) * e0
    e_now = 0.98 / np.linalg.norm(e0) * e0
    state = LearningState(
        s=np.zeros(e0.size),
        final_errors=(e_last,),
        compensation=L.apply(e_last),
        norms=(0.98, 0.98),
        converged=(False, False),
        law_terms=(1, 1),
        term_gains=(1.0,),
        recent_errors=(e_now, e_now),
    )
    u = learn(law, state, e_now)
    assert u.converged and not u.law_updated and not u.withdrawn
    assert u.state.frozen and u.state.n_terms == 1
    assert "not below the last final error 1 by the margin" in u.notes[0]
