"""gcs_ilc.core.small_signal computes scipy.signal's butter, sosfilt_zi, sosfilt and lfilter for
small inputs without importing scipy.signal: its results must be scipy's, bit for bit."""

from __future__ import annotations

import platform

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from gcs_ilc.core import small_signal as ss

# scipy's compiled loops on x86-64 wheels do no fused multiply-add: the same bits. Elsewhere
# (aarch64 has FMA in its base set) a compiler may fuse, and the last bit may differ.
EXACT = platform.machine() in ("x86_64", "AMD64")


@pytest.fixture(autouse=True)
def _small_path(monkeypatch):
    """scipy.signal is imported here (the reference): make small_signal compute anyway."""
    monkeypatch.setattr(ss, "_loaded", lambda: False)
    monkeypatch.setattr(ss, "_scipy", _no_scipy)


def _no_scipy():
    raise AssertionError("small_signal handed a small input to scipy.signal")


def same(a, b) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    if EXACT:
        assert a.tobytes() == b.tobytes(), np.max(np.abs(a - b))
    else:
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300)


orders = st.integers(1, 10)
rates = st.floats(0.5, 1000.0)
fractions = st.floats(1e-4, 0.4999)  # of the sample rate: below Nyquist
lengths = st.integers(1, 400)
columns = st.sampled_from([0, 1, 3])  # 0: a 1-D trial
seeds = st.integers(0, 2**32 - 1)


def trial(seed: int, n: int, k: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n,) if k == 0 else (n, k)) * 10.0 ** rng.uniform(-6, 6)
    return x


@settings(max_examples=300, deadline=None)
@given(orders, rates, fractions)
def test_butter_is_scipys(order, fs, fraction):
    same(
        ss.butter(order, fraction * fs, fs=fs, output="sos"),
        signal.butter(order, fraction * fs, fs=fs, output="sos"),
    )


@settings(max_examples=300, deadline=None)
@given(orders, rates, fractions)
def test_sosfilt_zi_is_scipys(order, fs, fraction):
    sos = signal.butter(order, fraction * fs, fs=fs, output="sos")
    same(ss.sosfilt_zi(sos), signal.sosfilt_zi(sos))


@settings(max_examples=300, deadline=None)
@given(orders, fractions, lengths, columns, seeds)
def test_sosfilt_is_scipys(order, fraction, n, k, seed):
    sos = signal.butter(order, fraction, fs=1.0, output="sos")
    x = trial(seed, n, k)
    same(ss.sosfilt(sos, x, axis=0), signal.sosfilt(sos, x, axis=0))
    # from a state (the hold edge rule), on a reversed view, with the final state
    zi = signal.sosfilt_zi(sos)
    zi = zi.reshape(zi.shape + (1,) * (x.ndim - 1)) * x[-1:]
    y, zf = ss.sosfilt(sos, x[::-1], axis=0, zi=zi)
    y0, zf0 = signal.sosfilt(sos, x[::-1], axis=0, zi=zi)
    same(y, y0)
    same(zf, zf0)


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 6), st.integers(2, 3), lengths, columns, seeds)
def test_lfilter_is_scipys(nb, na, n, k, seed):
    rng = np.random.default_rng(seed)
    b = tuple(rng.normal(size=nb).tolist())
    a = rng.normal(size=na)
    a[0] = rng.uniform(0.2, 3.0) * rng.choice([-1.0, 1.0])  # not normalised: scipy divides
    a = tuple(a.tolist())
    x = trial(seed, n, k)
    same(ss.lfilter(b, a, x, axis=0), signal.lfilter(b, a, x, axis=0))


def test_paper_filters_are_scipys():
    """The paper's plant (eq. (20), lfilter) and Q (Butterworth, 2nd order, 0.5 Hz at 0.1 s)."""
    from tests.core.conftest import DEN_P, paper_plant, reference_1

    x = reference_1()
    p = paper_plant()
    same(ss.lfilter(p.num, DEN_P, x, axis=0), signal.lfilter(p.num, DEN_P, x, axis=0))
    sos = ss.butter(2, 0.5, fs=10.0, output="sos")
    same(sos, signal.butter(2, 0.5, fs=10.0, output="sos"))
    same(ss.sosfilt(sos, x, axis=0), signal.sosfilt(sos, x, axis=0))


def test_other_inputs_go_to_scipy(monkeypatch):
    """What small_signal does not compute is scipy's call, with scipy's answer or error."""
    calls = []

    class Recorder:
        def __getattr__(self, name):
            def call(*a, **k):
                calls.append(name)
                return getattr(signal, name)(*a, **k)

            return call

    monkeypatch.setattr(ss, "_scipy", Recorder)
    sos = signal.butter(2, 0.1, output="sos")
    x = np.ones(10)
    ss.sosfilt(sos, x.astype(np.float32), axis=0)  # another dtype
    ss.sosfilt(sos, np.ones((3, 10)), axis=1)  # another axis
    ss.sosfilt(sos, np.ones(ss.SMALL_STEPS + 1), axis=0)  # large
    ss.lfilter([1.0], [2.0], x, axis=0)  # no recursion
    ss.lfilter([1.0], [1.0, -0.5], x, axis=0, zi=[0.0])  # an initial state
    ss.butter(2, 0.1, output="sos")  # no fs
    ss.butter(2, 0.1, fs=1.0, output="ba")
    with pytest.raises(ValueError):
        ss.butter(2, 0.6, fs=1.0, output="sos")  # above Nyquist: scipy's error
    empty = np.zeros((5, 0))  # no columns: scipy's shapes, (5, 0) and zf (1, 2, 0)
    same(ss.sosfilt(sos, empty, axis=0), signal.sosfilt(sos, empty, axis=0))
    y, zf = ss.sosfilt(sos, empty, axis=0, zi=np.zeros((1, 2, 0)))
    assert (y.shape, zf.shape) == ((5, 0), (1, 2, 0))
    same(
        ss.lfilter([1.0], [1.0, -0.5], empty, axis=0),
        signal.lfilter([1.0], [1.0, -0.5], empty, axis=0),
    )
    assert calls == ["sosfilt"] * 3 + ["lfilter"] * 2 + ["butter"] * 3 + ["sosfilt"] * 2 + [
        "lfilter"
    ]
    monkeypatch.setattr(ss, "_loaded", lambda: True)  # once scipy.signal is in: always it
    ss.sosfilt(sos, x, axis=0)
    assert calls[-1] == "sosfilt"


def test_the_budget_spent_hands_every_call_to_scipy(monkeypatch):
    monkeypatch.undo()  # the real _loaded and _scipy
    monkeypatch.setattr(ss, "sys", type("S", (), {"modules": {}})())  # scipy.signal not in
    monkeypatch.setattr(ss, "_steps_done", 0)
    sos = signal.butter(2, 0.1, output="sos")
    x = np.ones(100)
    assert not ss._loaded()
    ss.sosfilt(sos, x, axis=0)
    assert ss._steps_done == 100
    ss.lfilter([1.0], [1.0, -0.5], x, axis=0)
    assert ss._steps_done == 300  # 100 samples, a and b padded to 2 coefficients
    monkeypatch.setattr(ss, "_steps_done", ss.BUDGET_STEPS + 1)
    assert ss._loaded()
    calls = []
    monkeypatch.setattr(ss, "_scipy", lambda: calls.append(1) or signal)
    same(ss.sosfilt(sos, x, axis=0), signal.sosfilt(sos, x, axis=0))
    assert calls == [1]
