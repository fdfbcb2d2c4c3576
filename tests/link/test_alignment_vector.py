"""align_reports takes all grid times at once: against the per-sample loop it replaced."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.link.alignment import Aligned, _sorted_reports, _wrap, align_reports


def align_reports_loop(
    t_ms, heading_deg, t0_ms, ts_ms, n, max_gap_ms, t0_uncertainty_ms=0.0, interpolate=True
):
    """align_reports's sampling as it was: one grid time at a time (the reports sorted and
    unwrapped as align_reports does, which the change left as it was)."""
    t = np.asarray(t_ms, dtype=float)
    h = np.asarray(heading_deg, dtype=float)
    grid = t0_ms + np.arange(n) * ts_ms
    out = np.full(n, np.nan)
    err = np.full(n, np.nan)
    if t.size == 0:
        return Aligned(out, err, grid, float("nan"))
    t, y, interval, curv = _sorted_reports(t, h)
    exact_tol = 1e-6
    for k, g in enumerate(grid):
        j = int(np.searchsorted(t, g))
        if j < t.size and abs(t[j] - g) <= exact_tol:
            slope = 0.0
            if t.size > 1:
                a = max(j - 1, 0)
                b = min(j + 1, t.size - 1)
                if t[b] - t[a] <= 2 * max_gap_ms:
                    slope = abs((y[b] - y[a]) / (t[b] - t[a]))
            out[k] = y[j]
            err[k] = t0_uncertainty_ms * slope
            continue
        if j == 0 or j >= t.size or not interpolate:
            continue
        i = j - 1
        span = t[j] - t[i]
        if span > max_gap_ms:
            continue
        f = (g - t[i]) / span
        out[k] = y[i] + f * (y[j] - y[i])
        slope = abs((y[j] - y[i]) / span)
        err[k] = span * span * curv[i] + t0_uncertainty_ms * slope
    return Aligned(np.where(np.isnan(out), np.nan, _wrap(out)), err, grid, interval, interpolate)


def _same(a: np.ndarray, b: np.ndarray) -> None:
    """Equal bit for bit (NaN where NaN, the sign of zeros too)."""
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(a)
    assert a[ok].tobytes() == b[ok].tobytes()


def _check(t, h, t0, ts, n, gap, unc, interpolate):
    new = align_reports(t, h, t0, ts, n, gap, unc, interpolate=interpolate)
    old = align_reports_loop(t, h, t0, ts, n, gap, unc, interpolate=interpolate)
    _same(new.heading_deg, old.heading_deg)
    _same(new.error_deg, old.error_deg)
    _same(new.grid_ms, old.grid_ms)
    assert new.interpolated == old.interpolated
    assert new.report_interval_ms == old.report_interval_ms or (
        np.isnan(new.report_interval_ms) and np.isnan(old.report_interval_ms)
    )


#: report stamps: whole milliseconds (time_boot_ms), some on the grid, some between, some lost
stamps = st.lists(st.integers(min_value=0, max_value=3000), max_size=80)
headings = st.floats(min_value=-540.0, max_value=540.0, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(
    t=stamps,
    data=st.data(),
    t0=st.one_of(
        st.integers(0, 500).map(float),
        st.floats(0.0, 500.0, allow_nan=False),
        st.integers(0, 500).map(lambda x: x + 5e-7),  # within the exact tolerance
        st.integers(0, 500).map(lambda x: x - 2e-6),  # just outside it
    ),
    ts=st.sampled_from([100.0, 50.0, 37.0, 100.0 / 3.0, 250.0]),
    n=st.integers(0, 40),
    gap=st.sampled_from([1.0, 40.0, 100.0, 150.0, 300.0, 1e9]),
    unc=st.sampled_from([0.0, 1.0, 2.5, -0.0]),
    interpolate=st.booleans(),
)
def test_every_sample_and_bound_as_the_per_sample_loop(t, data, t0, ts, n, gap, unc, interpolate):
    h = data.draw(st.lists(headings, min_size=len(t), max_size=len(t)))
    _check(np.array(t, dtype=float), np.array(h), t0, ts, n, gap, unc, interpolate)


@settings(max_examples=200, deadline=None)
@given(
    lost=st.lists(st.booleans(), min_size=60, max_size=60),
    rate=st.sampled_from([4.0, 20.0, 50.0, 52.0, 100.0]),
    gap=st.sampled_from([50.0, 100.0, 150.0]),
    interpolate=st.booleans(),
    turn=st.floats(-400.0, 400.0),
)
def test_a_lockstep_trials_reports_with_some_lost(lost, rate, gap, interpolate, turn):
    """Reports every ``rate`` ms from 1000 ms (on the 100 ms grid or not), some lost, the
    heading turning (across the wrap) and stopping: the trial's own shape."""
    t = 1000.0 + rate * np.arange(60)
    h = _wrap(turn * np.minimum(np.arange(60), 30) / 30.0)
    keep = ~np.array(lost)
    _check(t[keep], h[keep], 1000.0, 100.0, 25, gap, 1.0, interpolate)
