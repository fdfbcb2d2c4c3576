"""Alignment of vehicle-stamped reports onto a trial's grid (pure, no sockets)."""

import numpy as np
import pytest

from gcs_ilc.link.alignment import align_reports, unwrap_sequence_deg


def test_reports_on_the_grid_are_taken_as_they_are():
    t = np.arange(10) * 100.0 + 1000.0
    h = np.linspace(0, 9, 10)
    a = align_reports(t, h, 1000.0, 100.0, 10, max_gap_ms=250.0)
    np.testing.assert_array_equal(a.heading_deg, h)
    assert a.missing == 0
    assert a.max_error_deg == 0.0


def test_on_the_grid_a_lost_report_is_a_missing_sample_not_an_interpolation():
    """Lockstep: reports at every grid time and half-way; without interpolation the sample
    whose own report was lost is NaN, although its neighbours half a sample away bracket it."""
    t = np.arange(0.0, 1000.0, 50.0)
    h = 0.001 * t**1.5
    lost = t != 400.0
    a = align_reports(t[lost], h[lost], 0.0, 100.0, 10, max_gap_ms=150.0, interpolate=False)
    np.testing.assert_array_equal(np.isnan(a.heading_deg), np.arange(10) == 4)
    kept = np.arange(10) != 4
    np.testing.assert_allclose(a.heading_deg[kept], h[::2][kept], rtol=0, atol=1e-12)
    assert a.stats()["alignment"] == "reports at the sample instants"
    b = align_reports(t[lost], h[lost], 0.0, 100.0, 10, max_gap_ms=150.0)
    assert b.missing == 0  # the default interpolates it


def test_linear_interpolation_is_exact_on_a_ramp_and_its_bound_is_zero():
    """A straight line has y'' = 0: the chord is the curve, the bound says so."""
    t = np.arange(0.0, 2000.0, 37.0)  # 27 Hz, never on the 100 ms grid
    h = 0.01 * t
    a = align_reports(t, h, 50.0, 100.0, 15, max_gap_ms=100.0)
    np.testing.assert_allclose(a.heading_deg, 0.01 * (50.0 + 100.0 * np.arange(15)), atol=1e-12)
    assert a.max_error_deg == pytest.approx(0.0, abs=1e-12)


def test_the_error_bound_holds_on_a_curve():
    """The interpolation error of sin sampled at 30 Hz never exceeds the bound h^2/8 |y''|."""
    t = np.arange(0.0, 5000.0, 1000.0 / 30.0)
    w = 2 * np.pi * 0.5 / 1000.0  # 0.5 Hz in rad/ms
    h = 20.0 * np.sin(w * t)
    a = align_reports(t, h, 10.0, 100.0, 45, max_gap_ms=50.0)
    truth = 20.0 * np.sin(w * a.grid_ms)
    actual = np.abs(a.heading_deg - truth)
    assert np.all(actual <= a.error_deg + 1e-12)
    assert a.max_error_deg < 0.5  # and a useful bound: 2.5 % of the amplitude


def test_the_error_bound_holds_across_kinks_at_px4_like_stamps():
    """A heading linear between 100 ms grid instants with a slope change at each (what a vehicle
    following a sampled target does), reported at 100 Hz with stamps 2.5 ms off the grid and
    truncated to whole ms: the bound covers the truncation (t0 uncertainty 1 ms) and the kinks."""
    rng = np.random.default_rng(3)
    knots_t = np.arange(0.0, 3001.0, 100.0)
    knots_y = np.cumsum(rng.normal(0.0, 2.0, knots_t.size))
    true_t = np.arange(2.5, 3000.0, 10.0)
    stamps = np.floor(true_t)
    reported = np.interp(true_t, knots_t, knots_y)
    a = align_reports(stamps, reported, 0.0, 100.0, 30, max_gap_ms=25.0, t0_uncertainty_ms=1.0)
    truth = np.interp(a.grid_ms, knots_t, knots_y)
    ok = np.isfinite(a.heading_deg)
    assert ok[1:].all()  # sample 0 lies before the first report: NaN, not extrapolated
    assert np.all(np.abs(a.heading_deg[ok] - truth[ok]) <= a.error_deg[ok] + 1e-12)


def test_gaps_longer_than_allowed_are_nan_never_invented():
    t = np.array([0.0, 100.0, 200.0, 600.0, 700.0])
    h = np.array([0.0, 1.0, 2.0, 6.0, 7.0])
    a = align_reports(t, h, 0.0, 100.0, 8, max_gap_ms=150.0)
    assert np.isnan(a.heading_deg[[3, 4, 5]]).all()
    np.testing.assert_array_equal(a.heading_deg[[0, 1, 2, 6, 7]], [0, 1, 2, 6, 7])
    assert a.missing == 3


def test_never_extrapolated_past_the_reports():
    t = np.array([100.0, 200.0, 300.0])
    a = align_reports(t, [1.0, 2.0, 3.0], 0.0, 100.0, 6, max_gap_ms=150.0)
    assert np.isnan(a.heading_deg[0]) and np.isnan(a.heading_deg[4:]).all()


def test_interpolation_across_plus_minus_180_takes_the_short_way():
    t = np.array([0.0, 100.0])
    a = align_reports(t, [179.0, -179.0], 0.0, 50.0, 3, max_gap_ms=150.0)
    np.testing.assert_allclose(a.heading_deg, [179.0, 180.0, -179.0])


def test_t0_uncertainty_adds_slope_times_dt():
    t = np.arange(0.0, 1000.0, 25.0)
    a = align_reports(t, 0.002 * t, 0.0, 100.0, 9, max_gap_ms=50.0, t0_uncertainty_ms=0.5)
    np.testing.assert_allclose(a.error_deg, 0.002 * 0.5, rtol=1e-9)


def test_unwrap_sequence():
    np.testing.assert_allclose(unwrap_sequence_deg([170, -170, -150, 170]), [170, 190, 210, 170])


def test_bad_arguments_say_what_was_expected():
    with pytest.raises(ValueError, match="expected n >= 0"):
        align_reports([0.0], [0.0], 0.0, 0.0, 1, 1.0)
