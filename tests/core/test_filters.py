"""gcs_ilc.core.filters: application on a finite trial, lifted matrices, frequency responses,
edge rules of the zero-phase pieces, and the accuracy of applying composites piece by piece."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal

from gcs_ilc.core.design import table1_compensator
from gcs_ilc.core.filters import (
    EDGE_RULES,
    Filter,
    Series,
    Sum,
    TransferFunction,
    ZeroPhase,
    gain,
    identity,
)
from gcs_ilc.errors import FilterError

from .conftest import rel

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- strategies ---------------------------------------------------------------------------
@st.composite
def stable_den(draw, max_order=2, monic=False):
    """A denominator in z^-1 with every pole inside |z| <= 0.9 (order 0..max_order)."""
    order = draw(st.integers(0, max_order))
    poles = []
    while len(poles) < order:
        radius = draw(st.floats(0.0, 0.9))
        if order - len(poles) >= 2 and draw(st.booleans()):
            angle = draw(st.floats(0.05, np.pi - 0.05))
            poles += [radius * np.exp(1j * angle), radius * np.exp(-1j * angle)]
        else:
            poles.append(radius * draw(st.sampled_from([-1.0, 1.0])))
    den = np.real(np.poly(poles)) if poles else np.array([1.0])
    scale = 1.0 if monic else draw(st.floats(0.3, 3.0))
    return tuple(float(v) for v in scale * den)


coef = st.floats(-2.0, 2.0).filter(lambda v: abs(v) > 1e-3)


@st.composite
def tf(draw, max_lead=2, monic=False, max_den=2):
    num = draw(st.lists(coef, min_size=1, max_size=3))
    return TransferFunction(
        num, draw(stable_den(max_den, monic)), lead=draw(st.integers(0, max_lead))
    )


@st.composite
def causal_tf(draw, monic=False):
    return draw(tf(max_lead=0, monic=monic))


@st.composite
def composite(draw, depth=2):
    """Random expression: TF, series, sum, 1 - X, power, zero-phase (any edge rule)."""
    if depth == 0:
        return draw(tf())
    kind = draw(st.sampled_from(["tf", "series", "sum", "one_minus", "power", "zp"]))
    if kind == "tf":
        return draw(tf())
    if kind == "series":
        return draw(composite(depth - 1)) * draw(composite(depth - 1))
    if kind == "sum":
        return draw(st.floats(-2, 2)) * draw(composite(depth - 1)) + draw(composite(depth - 1))
    if kind == "one_minus":
        return 1.0 - draw(composite(depth - 1))
    if kind == "power":
        return draw(composite(depth - 1)) ** draw(st.integers(0, 3))
    inner = draw(causal_tf())
    if draw(st.booleans()):
        inner = inner * draw(causal_tf())
    return ZeroPhase(inner, edge=draw(st.sampled_from(EDGE_RULES)))


def _x(seed, n, m=None):
    rng = np.random.default_rng(seed)
    return rng.standard_normal(n if m is None else (n, m))


# --- application --------------------------------------------------------------------------
@SETTINGS
@given(f=causal_tf(), n=st.integers(1, 60), seed=st.integers(0, 2**32 - 1))
def test_causal_apply_equals_lfilter_from_zero_state(f, n, seed):
    """apply(x) == scipy.signal.lfilter(num, den, x) (zero initial state)."""
    x = _x(seed, n)
    np.testing.assert_allclose(f.apply(x), signal.lfilter(f.num, f.den, x), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "num, den",
    [
        ((1.0, 0.3), (2.0, -0.5, 0.1, 0.02)),
        ((0.5, 0.2, 0.1), (1.0, -1.2, 0.5, -0.1, 0.01)),
        ((1.0, -0.5, 0.25, 0.1, 0.05), (1.0, -0.5, 0.1)),
    ],
)
def test_high_order_apply_equals_lfilter(num, den):
    """Above order 2 the recursion runs as second-order sections: same operator as lfilter."""
    x = _x(1, 80)
    np.testing.assert_allclose(
        TransferFunction(num, den).apply(x), signal.lfilter(num, den, x), rtol=1e-10, atol=1e-12
    )


def test_high_order_apply_with_delay_equals_lfilter():
    """3rd-order models with a delay (z^-1, z^-2, z^-3 over A(z^-1)) apply as lfilter does,
    without a warning (tf2sos alone would strip the delay), also as a zero-phase inner filter."""
    den = (1.0, -0.5, 0.1, 0.02)
    x = _x(2, 80)
    for num in ((0.0, 1.0), (0.0, 0.0, 1.0, 0.3), (0.0, 0.0, 0.0, 2.0)):
        y = TransferFunction(num, den).apply(x)
        np.testing.assert_allclose(y, signal.lfilter(num, den, x), rtol=1e-10, atol=1e-12)
        zp = ZeroPhase(TransferFunction(num, den), edge="zero").apply(x)
        fwd = signal.lfilter(num, den, x)
        np.testing.assert_allclose(zp, signal.lfilter(num, den, fwd[::-1])[::-1], atol=1e-10)


@SETTINGS
@given(f=tf(max_lead=4), n=st.integers(1, 50), seed=st.integers(0, 2**32 - 1))
def test_lead_equals_lfilter_on_held_extension_shifted(f, n, seed):
    """z^d F applied to x == lfilter(F) on x extended by d copies of x[-1], dropping the first d."""
    x = _x(seed, n)
    d = f.lead
    ext = np.concatenate([x, np.full(d, x[-1])])
    np.testing.assert_allclose(
        f.apply(x), signal.lfilter(f.num, f.den, ext)[d:], rtol=1e-12, atol=1e-12
    )


def test_pure_lead_is_a_held_shift():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(TransferFunction([1.0], lead=2).apply(x), [3.0, 4.0, 4.0, 4.0])


@SETTINGS
@given(f=composite(), n=st.integers(20, 50), seed=st.integers(0, 2**32 - 1))
def test_lifted_times_x_equals_apply(f, n, seed):
    """F.lifted(N) @ x == F.apply(x) for composites of series, sums, 1 - X, powers and
    zero-phase pieces under every edge rule (each operator is linear on the trial), and
    applying to M trials at once (N, M) equals applying column by column."""
    x = _x(seed, n)
    y = f.apply(x)
    scale = max(1.0, float(np.max(np.abs(y))))
    np.testing.assert_allclose(f.lifted(n) @ x, y, rtol=0, atol=1e-9 * scale)
    xs = _x(seed + 1, n, 3)
    cols = np.column_stack([f.apply(xs[:, i]) for i in range(3)])
    np.testing.assert_allclose(f.apply(xs), cols, rtol=0, atol=1e-9 * max(1.0, np.abs(cols).max()))


@pytest.mark.parametrize("edge", EDGE_RULES)
def test_lifted_equals_apply_for_each_edge_rule(edge, Q_causal):
    """The same identity, deterministic, for the paper's Q under each edge rule."""
    Q = ZeroPhase(Q_causal, edge=edge)
    x = _x(3, 120)
    np.testing.assert_allclose(Q.lifted(120) @ x, Q.apply(x), rtol=0, atol=1e-12)


@SETTINGS
@given(f=causal_tf(), g=causal_tf(), n=st.integers(2, 40))
def test_lifted_of_causal_filter_is_lower_triangular_toeplitz(f, g, n):
    """For causal F (and causal composites): lifted(N) == toeplitz(h, [h0, 0, ...]) with h
    the impulse response, i.e. lower triangular with constant diagonals."""
    for op in (f, f * g + 2.0 * g, 1.0 - f * g):
        assert op.is_causal
        m = op.lifted(n)
        h = m[:, 0]
        expected = scipy.linalg.toeplitz(h, np.r_[h[0], np.zeros(n - 1)])
        np.testing.assert_allclose(m, expected, rtol=0, atol=1e-12 * max(1.0, np.abs(h).max()))
        delta = np.zeros(n)
        delta[0] = 1.0
        np.testing.assert_allclose(h, op.apply(delta), atol=1e-12 * max(1.0, np.abs(h).max()))


def test_lead_and_zero_phase_are_not_causal(Q_zp, L):
    assert L.is_causal is False
    assert Q_zp.is_causal is False
    assert (L * gain(2.0)).is_causal is False
    m = L.lifted(10)
    assert np.abs(np.triu(m, 1)).max() > 0


# --- frequency response -------------------------------------------------------------------
W = np.linspace(0.0, np.pi, 257)


@SETTINGS
@given(f=tf(max_lead=3))
def test_freqresp_is_lead_times_rational(f):
    """freqresp(w) == e^{jwd} * B(e^{-jw}) / A(e^{-jw}) (scipy.signal.freqz as the reference)."""
    _, h = signal.freqz(f.num, f.den, worN=W)
    np.testing.assert_allclose(f.freqresp(W), np.exp(1j * W * f.lead) * h, rtol=1e-10, atol=1e-12)


@SETTINGS
@given(f=tf(), g=tf(), c=st.floats(-3, 3), p=st.integers(0, 3))
def test_freqresp_of_series_sum_one_minus_power(f, g, c, p):
    """(F G)(w) = F(w) G(w); (cF + G)(w) = c F(w) + G(w); (1 - F)(w) = 1 - F(w); F^p = F(w)^p."""
    fw, gw = f.freqresp(W), g.freqresp(W)
    np.testing.assert_allclose((f * g).freqresp(W), fw * gw, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose((c * f + g).freqresp(W), c * fw + gw, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose((1.0 - f).freqresp(W), 1.0 - fw, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose((f**p).freqresp(W), fw**p, rtol=1e-10, atol=1e-12)


@SETTINGS
@given(f=causal_tf(), g=causal_tf(), edge=st.sampled_from(EDGE_RULES))
def test_freqresp_of_zero_phase_is_squared_magnitude(f, g, edge):
    """ZeroPhase(F)(w) == |F(w)|^2, real and >= 0."""
    zp = ZeroPhase(f * g, edge=edge)
    resp = zp.freqresp(W)
    np.testing.assert_allclose(resp, np.abs(f.freqresp(W) * g.freqresp(W)) ** 2, rtol=1e-12)
    assert np.all(resp.imag == 0) and np.all(resp.real >= 0)


@SETTINGS
@given(f=composite(depth=1), w=st.floats(0.05, 3.0))
def test_freqresp_matches_applied_steady_state(f, w):
    """Far from both edges of a long trial, apply(cos(w t)) == Re(F(w) e^{jwt}): the frequency
    response is that of the operator the filters actually apply (poles |z| <= 0.9, so the
    edge transients are below 1e-20 in the middle)."""
    n = 1400
    t = np.arange(n)
    y = f.apply(np.cos(w * t))
    mid = slice(600, 800)
    expected = np.real(f.freqresp(w) * np.exp(1j * w * t[mid]))
    scale = max(1.0, float(np.abs(f.freqresp(w))))
    np.testing.assert_allclose(y[mid], expected, rtol=0, atol=1e-8 * scale)


# --- zero-phase edge rules ----------------------------------------------------------------
def test_hold_edge_constant_in_same_constant_out(Q_zp):
    """edge='hold' starts each pass in the steady state of its first input sample: a constant
    trial through a unit-DC-gain Q comes out as the same constant, at every sample."""
    x = np.full(251, 7.5)
    np.testing.assert_allclose(Q_zp.apply(x), x, rtol=1e-12)


@SETTINGS
@given(f=causal_tf(), c=st.floats(-10, 10), n=st.integers(5, 60))
def test_hold_edge_constant_gives_dc_gain_squared(f, c, n):
    """Hold rule, any stable F: constant c in -> constant |F(1)|^2 c out (each pass starts in
    its steady state)."""
    out = ZeroPhase(f, edge="hold").apply(np.full(n, c))
    dc = float(np.abs(f.freqresp(0.0)) ** 2)
    np.testing.assert_allclose(out, dc * c, rtol=1e-9, atol=1e-9)


def test_zero_edge_does_not_hold_a_constant(Q_causal):
    """The 'zero' rule starts from rest: a constant trial sags at both edges (unlike hold)."""
    out = ZeroPhase(Q_causal, edge="zero").apply(np.ones(251))
    assert out[0] < 0.9 and out[-1] < 0.9
    assert abs(out[125] - 1.0) < 1e-6


def test_zero_phase_of_non_monic_transfer_function():
    """ZeroPhase(b/a) with a[0] != 1 is the same operator as with b/a[0], a/a[0]
    (regression: the section was not normalised and scipy rejected it)."""
    x = _x(4, 90)
    for edge in EDGE_RULES:
        a = ZeroPhase(TransferFunction([1.0, 0.4], [2.0, -0.8, 0.1]), edge=edge).apply(x)
        b = ZeroPhase(TransferFunction([0.5, 0.2], [1.0, -0.4, 0.05]), edge=edge).apply(x)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_zero_edge_is_forward_pass_then_reversed_pass(P):
    """edge='zero' is exactly R F R F (F from rest, R the time reversal), here for the paper's
    non-monic P of eq. (20)."""
    n = 60
    zp = ZeroPhase(P, edge="zero").lifted(n)
    f = P.lifted(n)
    r = np.eye(n)[::-1]
    np.testing.assert_allclose(zp, r @ f @ r @ f, atol=1e-14)


# --- errors -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs",
    [
        {"num": [1.0], "den": [0.0, 1.0]},
        {"num": [1.0], "den": [1.0], "lead": -1},
        {"num": [1.0], "den": [1.0], "lead": 1.5},
        {"num": [], "den": [1.0]},
        {"num": [np.nan], "den": [1.0]},
        {"num": [1.0], "den": [1.0, np.inf]},
    ],
)
def test_bad_transfer_functions_raise_filter_error(kwargs):
    with pytest.raises(FilterError):
        TransferFunction(**kwargs)


@pytest.mark.parametrize(
    "inner",
    [
        TransferFunction([1.0], [1.0, -1.5]),
        TransferFunction([1.0], [1.0, -1.0]),
        TransferFunction([1.0], [1.0, 0.2]) * TransferFunction([1.0], [1.0, -1.0, 0.9025 * 1.2]),
    ],
)
def test_unstable_zero_phase_inner_raises(inner):
    with pytest.raises(FilterError, match="stable"):
        ZeroPhase(inner)


def test_zero_phase_rejects_non_causal_inner_and_bad_edge(L, Q_causal):
    with pytest.raises(FilterError):
        ZeroPhase(L)
    with pytest.raises(FilterError):
        ZeroPhase(Q_causal + Q_causal)
    with pytest.raises(FilterError, match="edge"):
        ZeroPhase(Q_causal, edge="reflect")


def test_bad_powers_and_trials():
    f = TransferFunction([1.0], [1.0, -0.5])
    for n in (-1, 1.5, True):
        with pytest.raises(ValueError):
            f**n
    assert isinstance(f**0, Filter)
    np.testing.assert_array_equal((f**0).apply([1.0, 2.0]), [1.0, 2.0])
    with pytest.raises(ValueError):
        f.apply(np.zeros(0))
    with pytest.raises(ValueError):
        f.apply(np.zeros((2, 2, 2)))


def test_algebra_flattens_and_scalars_coerce():
    f = TransferFunction([1.0], [1.0, -0.5])
    s = f * f * (f * f)
    assert isinstance(s, Series) and len(s.factors) == 4
    t = 2.0 * f - 3 + (-f)
    assert isinstance(t, Sum) and len(t.terms) == 3
    x = _x(5, 30)
    np.testing.assert_allclose(t.apply(x), f.apply(x) - 3.0 * x, atol=1e-12)
    np.testing.assert_array_equal(identity().apply(x), x)


# --- applying a composite accurately ------------------------------------------------------
def _rational(f: TransferFunction):
    return np.asarray(f.num), np.asarray(f.den), f.lead


def _mul(*fs):
    num, den, lead = np.array([1.0]), np.array([1.0]), 0
    for b, a, d in fs:
        num, den, lead = np.convolve(num, b), np.convolve(den, a), lead + d
    return num, den, lead


def _add(terms):
    """sum c_i * F_i as one rational z^lead B/A (common denominator, common lead)."""
    lead = max(f[2] for _, f in terms)
    den = np.array([1.0])
    for _, f in terms:
        den = np.convolve(den, f[1])
    num = np.zeros(1)
    for i, (c, f) in enumerate(terms):
        b = np.concatenate([np.zeros(lead - f[2]), f[0]])
        for j, (_, g) in enumerate(terms):
            if j != i:
                b = np.convolve(b, g[1])
        m = max(num.size, b.size)
        num = np.pad(num, (0, m - num.size)) + c * np.pad(b, (0, m - b.size))
    return num, den, lead


def _expanded_design4(P, Q, L):
    """Δ of design 4, QL + (1 - Q)(2QL - P L^2 Q^2), as one high-order (num, den, lead)."""
    q, l, p = _rational(Q), _rational(L), _rational(P)
    one = (np.array([1.0]), np.array([1.0]), 0)
    one_minus_q = _add([(1.0, one), (-1.0, q)])
    inner = _add([(2.0, _mul(q, l)), (-1.0, _mul(p, l, l, q, q))])
    return _add([(1.0, _mul(q, l)), (1.0, _mul(one_minus_q, inner))])


def _lfilter_expanded(rational, x):
    num, den, lead = rational
    ext = np.concatenate([x, np.full(lead, x[-1])])
    return signal.lfilter(num, den, ext)[lead:]


@pytest.mark.parametrize("which_l", ["L", "L_causal"])
def test_design4_applied_piece_by_piece_matches_lifted_product(which_l, request, P, Q_causal, e0):
    """Δ of design 4 (2nd-order causal Butterworth Q) applied factor by factor equals the product
    of the factors' lifted matrices to < 1e-9 relative; expanding Δ into one num/den pair and
    running lfilter is worse by orders of magnitude (with L's lead, the single held extension of
    the expanded form also differs from the held edges of the factors)."""
    L = request.getfixturevalue(which_l)
    (q_tf,) = Q_causal.factors
    n = e0.size
    eye = np.eye(n)
    qm, lm, pm = q_tf.lifted(n), L.lifted(n), P.lifted(n)
    lifted_product = qm @ lm + (eye - qm) @ (2.0 * qm @ lm - pm @ lm @ lm @ qm @ qm)
    reference = lifted_product @ e0

    ours = rel(table1_compensator(4, P, Q_causal, L).apply(e0), reference)
    expanded = _expanded_design4(P, q_tf, L)
    assert expanded[1].size > 10  # really one high-order recursion
    theirs = rel(_lfilter_expanded(expanded, e0), reference)
    print(f"design-4 application error, L={which_l}: pieces {ours:.2e}, expanded {theirs:.2e}")
    assert ours < 1e-9
    assert theirs > 1e4 * ours
    assert theirs > 1e-8
