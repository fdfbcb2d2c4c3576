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
