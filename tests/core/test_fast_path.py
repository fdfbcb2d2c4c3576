"""The fast application of filters and of the bounds equals the plain reference path: filters
to ~1e-12 of the signal's size (rounding), the rate limit exactly (the same comparisons)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_ilc.core import design as dz
from gcs_ilc.core.filters import EDGE_RULES, TransferFunction, apply_reference, gain, identity
from gcs_ilc.core.learning import limit_learning_signal

P = TransferFunction([0.0, 0.01241], [0.9829, -1.775, 0.8041])  # eq. (20)
P_NMP = TransferFunction([0.0, 0.5, 0.6], [1.0, -0.5])  # a zero at -1.2: ZPETC inverse


def filters():
    L = dz.inverse_l(P)
    g = dz.exact_inverse_gain(P, L)
    out = {"P": P, "L": L, "L zpetc": dz.inverse_l(P_NMP), "identity": identity(), "2": gain(2.0)}
    for edge in EDGE_RULES:
        Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge=edge)
        out[f"Q {edge}"] = Q
        for design, kmn in dz.TABLE1.items():
            out[f"Δ{design} {edge}"] = dz.compensator(P, Q, L, *kmn, pl_gain=g)
        out[f"Δ4 as written {edge}"] = dz.compensator(P, Q, L, *dz.TABLE1[4])
        out[f"1 - Q {edge}"] = 1.0 - Q
    Q4 = dz.butterworth_q(1.0, 4, 0.1, zero_phase=False)
    out["Q causal order 4"] = Q4
    out["Δ(2,1,3) causal Q"] = dz.compensator(P, Q4, L, 2, 1, 3, pl_gain=g)
    return out


@pytest.mark.parametrize("name", sorted(filters()))
@pytest.mark.parametrize("n_samples", [1, 2, 3, 40, 251, 5000])
def test_fast_apply_equals_reference(name, n_samples):
    f = filters()[name]
    if name.endswith(("odd", "even")) and n_samples <= 40:
        n_samples += 40  # reflection padding needs more samples than its length
    rng = np.random.default_rng(n_samples)
    x = np.cumsum(rng.normal(size=n_samples))
    ref = apply_reference(f, x)
    fast = f.apply(x)
    assert fast.shape == ref.shape
    assert np.max(np.abs(fast - ref)) <= 1e-12 * max(1.0, np.max(np.abs(ref)))
    xs = np.column_stack([x, rng.normal(size=n_samples)])  # M trials at once
    ref2 = apply_reference(f, xs)
    assert np.max(np.abs(f.apply(xs) - ref2)) <= 1e-12 * max(1.0, np.max(np.abs(ref2)))


def test_fast_apply_does_not_alias_its_input():
    x = np.arange(5.0)
    for f in (identity(), identity() * identity(), 1.0 - identity() + identity()):
        y = f.apply(x)
        y[0] = 99.0
        assert x[0] == 0.0


def _limit_loop(s, max_abs, max_step):
    out = np.clip(s, -max_abs, max_abs)
    prev = 0.0
    for t in range(out.size):
        out[t] = min(max(out[t], prev - max_step), prev + max_step)
        prev = out[t]
    return out, int(np.count_nonzero(out != s))


@pytest.mark.parametrize("seed", range(6))
def test_rate_limit_equals_the_loop(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 20_000))
    s = np.cumsum(rng.normal(size=n)) * rng.uniform(0.1, 5.0)
    s[rng.integers(0, n, size=5)] += rng.normal(size=5) * 20.0  # jumps the rate limit cuts
    for max_abs, max_step in ((np.inf, 3.0), (10.0, 1.0), (50.0, 0.05), (5.0, np.inf)):
        got, changed = limit_learning_signal(s, max_abs, max_step)
        want, want_changed = _limit_loop(s, max_abs, max_step)
        assert np.array_equal(got, want)
        assert changed == want_changed
    assert limit_learning_signal(s, 10.0, 1.0)[1] > 0  # the cases do clamp


def test_rate_limit_equals_the_loop_at_chunk_edges():
    from gcs_ilc.core.learning import _RATE_CHUNK

    n = 3 * _RATE_CHUNK + 5
    s = np.linspace(0.0, 1.0, n)
    for t in (0, 1, _RATE_CHUNK - 1, _RATE_CHUNK, _RATE_CHUNK + 1, 2 * _RATE_CHUNK, n - 1):
        s[t] += 7.0  # a jump the rate limit cuts, at and beside the chunks' edges
    got, changed = limit_learning_signal(s, 10.0, 0.5)
    want, want_changed = _limit_loop(s, 10.0, 0.5)
    assert got.tobytes() == want.tobytes() and changed == want_changed > 0


@pytest.mark.parametrize("n", [1, 2, 3, 7, 251, 4000])
def test_fir_lead_equals_the_held_extension_bit_for_bit(n):
    """A lead FIR (L's exact inverse) runs into its N-sample output directly; it must give the
    bits of the causal FIR on the input extended by its held last sample, then cut."""
    from gcs_ilc.core.filters import _fir

    rng = np.random.default_rng(n)
    x = np.cumsum(rng.normal(size=n))
    x[::3] = -0.0  # signed zeros: the sums start from +0 as before
    xs = np.column_stack([x, rng.normal(size=n)])
    for f in (
        dz.inverse_l(P),
        TransferFunction([1.0, -2.0, 0.5, 0.25], lead=3),
        TransferFunction([0.0, 1.5], lead=5),
    ):
        for v in (x, xs):
            ext = np.concatenate([v, np.repeat(v[-1:], f.lead, axis=0)], axis=0)
            want = _fir(f._fir, ext)[f.lead :]
            assert f.apply(v).tobytes() == np.ascontiguousarray(want).tobytes()


def _sum_term_by_term(f, x):
    """Sum.apply as it was: every term applied on its own, summed in order onto zeros."""
    out = np.zeros_like(x)
    for c, g in f.terms:
        y = x if (isinstance(g, TransferFunction) and g.is_identity) else g.apply(x)
        out += y if c == 1.0 else (-y if c == -1.0 else c * y)
    return out


@pytest.mark.parametrize("edge", EDGE_RULES)
def test_shared_factors_applied_once_give_the_same_bits(edge):
    """Design 4's Δ = QL + (1 - Q)(2 LQ - P LQ LQ) applies L Q once for both inner terms and
    sums in place: the same bits as each term on its own (and nothing kept between calls)."""
    Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge=edge)
    L = dz.inverse_l(P)
    D = dz.compensator(P, Q, L, *dz.TABLE1[4], pl_gain=dz.exact_inverse_gain(P, L))
    inner = D.terms[1][1].factors[1]  # the Sum 2 LQ - P LQ LQ
    assert inner._shared  # L Q is found shared
    rng = np.random.default_rng(4)
    x = np.cumsum(rng.normal(size=300))
    x[::5] = -0.0
    for v in (x, np.column_stack([x, rng.normal(size=300)])):
        keep = v.copy()
        want = _sum_term_by_term(inner, v)
        assert inner.apply(v).tobytes() == want.tobytes()
        first = D.apply(v)
        assert D.apply(v).tobytes() == first.tobytes()
        assert v.tobytes() == keep.tobytes()
        outer = _sum_term_by_term(D.terms[1][1].factors[0], _sum_term_by_term(inner, v))
        both = np.zeros_like(v)
        both += D.terms[0][1].apply(v)
        both += outer
        assert first.tobytes() == both.tobytes()


def test_norm_is_numpy_s_up_to_the_chunk_and_within_rounding_past_it():
    """Up to DOT_CHUNK samples the norm is np.linalg.norm's bits. Longer, the sum of the chunks'
    products: any order of summing n products is within n u sum(x^2) of the exact sum (u = 2^-53,
    the standard bound), so it and numpy's (whose split follows the BLAS thread count) are both
    within that of math.fsum's; seen: one ulp apart at 10^5."""
    import math

    from gcs_ilc.core.learning import DOT_CHUNK, _dot, _norm

    rng = np.random.default_rng(7)
    for n in (1, 17, DOT_CHUNK - 1, DOT_CHUNK):
        x = rng.normal(size=n)
        assert _norm(x) == float(np.linalg.norm(x))
        assert _dot(x, x[::-1].copy()) == float(np.dot(x, x[::-1]))
    for n in (DOT_CHUNK + 1, 3 * DOT_CHUNK + 7, 100_000):
        x = rng.normal(size=n) * 3.0
        exact = math.fsum(x * x)
        bound = 2 * n * 2.0**-53 * exact
        assert abs(_dot(x, x) - exact) <= bound
        assert abs(_norm(x) ** 2 - exact) <= bound + 4 * 2.0**-53 * exact
        assert abs(float(np.dot(x, x)) - exact) <= bound


def test_a_new_term_s_signal_is_the_bounded_sum_at_its_gain():
    """The update that adds a term reuses the bounded signal its gain was found with: the same
    bits as bounding s_free + g Δ{e} again, also when the bounds shrink the term."""
    from dataclasses import replace

    from gcs_ilc.core import learning as lr

    Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge="hold")
    L = dz.inverse_l(P)
    D = dz.compensator(P, Q, L, *dz.TABLE1[4], pl_gain=dz.exact_inverse_gain(P, L))
    n = 400
    t = np.arange(n) / n
    e = 3.0 * np.sin(2 * np.pi * 3 * t) + 0.5 * np.cos(2 * np.pi * 17 * t)
    norm = float(np.linalg.norm(e))
    for max_abs in (150.0, 30.0, 12.0):
        law = lr.LearningLaw(
            Q=Q,
            L=L,
            Delta=D,
            convergence="plateau",
            max_learning_signal_deg=max_abs,
            max_learning_step_deg=150.0,
        )
        st = replace(
            lr.initial_state(n),
            s=0.1 * np.cos(2 * np.pi * 5 * t),
            norms=(norm, norm),
            converged=(False, False),
            law_terms=(0, 0),
        )
        up = lr.learn(law, st, e)
        if not up.law_updated:
            continue
        g = up.state.term_gains[-1]
        s_free = Q.apply(st.s + L.apply(e)) + st.compensation
        want, _ = lr.limit_learning_signal(s_free + g * D.apply(e), max_abs, 150.0)
        assert up.state.s.tobytes() == want.tobytes()
        assert up.state.compensation.tobytes() == (st.compensation + g * D.apply(e)).tobytes()
