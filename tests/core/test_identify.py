"""Identification of P from trials (gcs_ilc.core.identify), without sockets.

The data are what scenario 2 flies: trial 0 the reference alone, trial 1 the first learning
trial u_1 = r + Q{L{e_0}} with L and Q designed on the paper's P̂ (eq. (21)); the vehicle is
eq. (20) with fresh measurement noise, in deviation coordinates (rest at r[0]).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.core.design import butterworth_q, inverse_l
from gcs_ilc.core.filters import TransferFunction
from gcs_ilc.core.identify import (
    TrialData,
    arx_fit,
    fit_percent,
    freqresp_band,
    identify,
    oe_fit,
)
from gcs_ilc.errors import IdentificationError

from .conftest import TS, paper_plant, reference_1

P_HAT_21 = TransferFunction([0.0, 0.01241], [0.7175, -1.292, 0.587])
BAND_W = 2.0 * np.pi * np.linspace(0.005, 1.0, 200) * TS  # the missions' band, 0-1 Hz


def _truth_theta(P):
    num, den = np.asarray(P.num) / P.den[0], np.asarray(P.den) / P.den[0]
    return np.concatenate([den[1:], num[1:]])


def scenario2_trials(noise_std_deg: float, seed: int = 0, n_trials: int = 2):
    """Trials 0..n-1 of traditional ILC designed on eq. (21), flown on eq. (20)."""
    P, r = paper_plant(), reference_1()
    Q, L = butterworth_q(0.6, 2, TS), inverse_l(P_HAT_21)
    rng = np.random.default_rng([seed, 12])
    s = np.zeros(r.size)
    out = []
    for _ in range(n_trials):
        u = r + s - r[0]
        y = P.apply(u) + rng.normal(0.0, noise_std_deg, r.size)
        out.append(TrialData(u, y))
        e = (r - r[0]) - y
        s = Q.apply(s + L.apply(e))
    return out


@pytest.mark.parametrize(
    "noise_std_deg, coef_rel_tol, freq_rel_tol", [(0.02, 2e-3, 3e-3), (0.1, 1e-2, 1e-2)]
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_output_error_recovers_eq20_from_two_noisy_trials(
    noise_std_deg, coef_rel_tol, freq_rel_tol, seed
):
    """Orders (2, 1, 1) chosen by the held-out trial; every coefficient of eq. (20)
    (normalised to den[0] = 1) within coef_rel_tol; |Ĝ - G| / |G| within freq_rel_tol over
    0-1 Hz; the truth inside the 3-sigma band of the fit's own uncertainty."""
    P = paper_plant()
    ident = identify(scenario2_trials(noise_std_deg, seed))
    m = ident.model
    assert m.orders == (2, 1, 1)
    assert m.is_stable
    truth = _truth_theta(P)
    np.testing.assert_allclose(m.theta, truth, rtol=coef_rel_tol)
    assert np.all(np.abs(m.theta - truth) < 3.0 * m.theta_std)
    G, sd = freqresp_band(m, BAND_W)
    G_true = P.freqresp(BAND_W)
    assert np.max(np.abs(G - G_true) / np.abs(G_true)) < freq_rel_tol
    assert np.all(np.abs(G - G_true) < 3.0 * sd)
    # the residual std estimates the noise, and the held-out fit is what that noise allows
    assert m.noise_std_deg == pytest.approx(noise_std_deg, rel=0.15)
    assert ident.held_out_fit_percent > 99.0


def test_least_squares_alone_is_biased_at_this_noise():
    """The equation-error fit (ARX) that starts the estimator is off by percent at 0.1 deg
    noise: at least 10 times the output-error fit's error on every coefficient."""
    data = scenario2_trials(0.1)
    truth = _truth_theta(paper_plant())
    num, den = arx_fit(data, (2, 1, 1))
    arx_err = np.abs(np.concatenate([den[1:], num[1:]]) - truth)
    oe_err = np.abs(oe_fit(data, (2, 1, 1)).theta - truth)
    assert np.all(arx_err > 10.0 * oe_err)
    assert np.max(arx_err / np.abs(truth)) > 0.05


def test_noise_free_data_give_the_plant_to_many_digits():
    m = identify(scenario2_trials(0.0)).model
    np.testing.assert_allclose(m.theta, _truth_theta(paper_plant()), rtol=1e-8)


def test_a_wrong_order_is_rejected_by_the_held_out_fit():
    """A first-order model (1, 1, 1) and a model with no delay (2, 1, 0) fit the held-out
    trial clearly worse than (2, 1, 1), so order selection does not take them; asked for
    explicitly, (1, 1, 1) fits, and its held-out fit says how much worse it is."""
    data = scenario2_trials(0.1)
    ident = identify(data)
    by_order = {s.orders: s for s in ident.scores}
    right = by_order[(2, 1, 1)]
    assert ident.model.orders == (2, 1, 1)
    for wrong in [(1, 1, 1), (2, 1, 0)]:
        assert by_order[wrong].held_out_rms_deg > (1.0 + ident.tolerance) * right.held_out_rms_deg
        assert by_order[wrong].held_out_fit_percent < right.held_out_fit_percent
    forced = identify(data, orders=(1, 1, 1))
    assert forced.model.orders == (1, 1, 1) and forced.chosen_by == "given"
    assert forced.held_out_fit_percent < right.held_out_fit_percent - 1.0


def test_overparametrised_orders_gain_nothing_and_lose():
    """Larger orders that contain the true one reach the same held-out residual (within the
    selection tolerance), and the smallest is chosen."""
    ident = identify(scenario2_trials(0.02, seed=3))
    by_order = {s.orders: s for s in ident.scores}
    right = by_order[(2, 1, 1)].held_out_rms_deg
    assert by_order[(3, 2, 1)].held_out_rms_deg > right / (1.0 + ident.tolerance)
    assert ident.model.orders == (2, 1, 1)


def test_missing_samples_are_left_out_not_zeroed():
    """10 % of the reported samples lost (NaN): the fit is still within the tolerance of the
    complete data's, and uses only the reported samples."""
    data = scenario2_trials(0.02)
    rng = np.random.default_rng(5)
    holed = []
    for d in data:
        y = d.y_deg.copy()
        y[rng.random(y.size) < 0.1] = np.nan
        holed.append(TrialData(d.u_deg, y))
    n_reported = sum(int(np.count_nonzero(np.isfinite(d.y_deg))) for d in holed)
    m = identify(holed, orders=(2, 1, 1)).model
    assert m.n_samples == n_reported
    np.testing.assert_allclose(m.theta, _truth_theta(paper_plant()), rtol=3e-3)


def test_a_single_trial_holds_out_its_last_third():
    (d,) = scenario2_trials(0.02, n_trials=1)
    ident = identify([d])
    assert "only trial" in ident.held_out
    assert ident.model.orders == (2, 1, 1)
    np.testing.assert_allclose(ident.model.theta, _truth_theta(paper_plant()), rtol=5e-3)


def test_fit_percent_is_nrmse():
    (d,) = scenario2_trials(0.0, n_trials=1)
    m = oe_fit([d], (2, 1, 1))
    assert fit_percent(m, [d]) == pytest.approx(100.0, abs=1e-6)
    shifted = TrialData(d.u_deg, d.y_deg + 1.0)
    expected = 100.0 * (1.0 - np.sqrt(d.y_deg.size) / np.linalg.norm(d.y_deg - d.y_deg.mean()))
    assert fit_percent(m, [shifted]) == pytest.approx(expected, rel=1e-9)


def test_uncertainty_band_shrinks_with_the_noise():
    lo = freqresp_band(identify(scenario2_trials(0.02)).model, BAND_W)[1]
    hi = freqresp_band(identify(scenario2_trials(0.1)).model, BAND_W)[1]
    assert np.median(hi / lo) == pytest.approx(5.0, rel=0.2)


def test_bad_input_is_an_identification_error():
    with pytest.raises(IdentificationError, match="same length"):
        TrialData(np.zeros(5), np.zeros(4))
    with pytest.raises(IdentificationError, match="usable samples"):
        oe_fit([TrialData(np.ones(3), np.ones(3))], (2, 2, 1))
    with pytest.raises(IdentificationError, match="no reported samples"):
        identify([TrialData(np.ones(10), np.full(10, np.nan))])
    with pytest.raises(IdentificationError, match="nb must be"):
        oe_fit(scenario2_trials(0.0, n_trials=1), (2, 0, 1))


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    radius=st.floats(0.3, 0.9),
    angle=st.floats(0.0, 1.2),
    b=st.lists(st.floats(0.05, 1.0), min_size=1, max_size=2),
    nk=st.integers(0, 2),
)
def test_noise_free_data_of_any_stable_second_order_model_are_fitted_exactly(radius, angle, b, nk):
    """Property: the zero-state response of a stable (2, nb, nk) model to a rich input is
    reproduced by the output-error fit of those orders to 1e-6 in every coefficient."""
    p = radius * np.exp(1j * angle)
    den = np.real(np.poly([p, np.conj(p)]))
    num = np.concatenate([np.zeros(nk), b])
    rng = np.random.default_rng(0)
    u = np.repeat(rng.choice([-1.0, 1.0], size=60), 5)
    y = TransferFunction(num, den).apply(u)
    m = oe_fit([TrialData(u, y)], (2, len(b), nk))
    np.testing.assert_allclose(m.theta, np.concatenate([den[1:], b]), atol=1e-6)
    assert m.is_stable


def rate_limited_trial(limit_deg_per_sample: float, noise_std_deg: float = 0.02, seed: int = 0):
    """Trial 0 of scenario 2 on eq. (20) whose output is then rate-limited (as sitl-mock's
    px4 personality applies MC_YAWRATE_MAX after P(z)), with fresh noise."""
    P, r = paper_plant(), reference_1()
    u = r - r[0]
    y_lin = P.apply(u)
    y = np.zeros_like(y_lin)
    for t in range(1, y.size):
        y[t] = y[t - 1] + np.clip(y_lin[t] - y[t - 1], -limit_deg_per_sample, limit_deg_per_sample)
    rng = np.random.default_rng([seed, 13])
    return TrialData(u, y + rng.normal(0.0, noise_std_deg, y.size))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_data_pass_the_residual_tests_and_keep_the_white_band(seed):
    """Eq. (20) with white noise: residuals white and independent of the command, the band
    not widened, and the linear range is everywhere the data went."""
    ident = identify(scenario2_trials(0.02, seed))
    assert ident.tests.passed and ident.band_inflation == 1.0
    lin = ident.linear
    assert lin.holds_everywhere and lin.departure is None
    # the reference's steepest ramp is 1 deg per sample (10 deg/s); the response gets near it
    assert 0.8 < lin.rate_ok_deg_per_sample < 1.2


def test_noise_free_data_are_not_called_nonlinear():
    ident = identify(scenario2_trials(0.0))
    assert ident.tests.passed and ident.tests.rounding and ident.linear.holds_everywhere


@pytest.mark.parametrize("limit, seed", [(0.8, 0), (0.4, 0), (0.4, 1)])
def test_a_rate_limit_is_found_where_the_linear_model_stops(limit, seed):
    """A rate limit the reference reaches: the residual tests reject, the band is widened,
    and the linear range ends where the vehicle turns at the limit (within 10 %); with the
    limit at 0.8 deg per sample the prefix before it gives eq. (20) back within 1 % over the
    band."""
    d = rate_limited_trial(limit, seed=seed)
    ident = identify([d], exclude_saturated=False)  # the fit over all the data
    assert not ident.tests.passed
    assert ident.band_inflation > 4.0
    lin = ident.linear
    assert not lin.holds_everywhere and lin.prefix_samples is not None
    assert lin.departure is not None
    assert lin.vehicle_rate_at_departure_deg_per_sample == pytest.approx(limit, rel=0.1)
    # the fit held while the response was slower than the limit, plus a little: it departs
    # once the lag behind the linear response exceeds 4 noise std
    assert lin.rate_ok_deg_per_sample < 1.15 * limit
    if limit == 0.8:
        G = lin.model.freqresp(BAND_W)
        G_true = paper_plant().freqresp(BAND_W)
        assert np.max(np.abs(G - G_true) / np.abs(G_true)) < 0.01


def test_the_band_widens_with_the_nonlinearity():
    """The white-noise band of the linear fit to rate-limited data understates its error; the
    reported band is wider by the inflation factor exactly."""
    d = rate_limited_trial(0.4)
    ident = identify([d], exclude_saturated=False)
    white = oe_fit([d], ident.model.orders)
    wide = freqresp_band(ident.model, BAND_W)[1]
    narrow = freqresp_band(white, BAND_W)[1]
    np.testing.assert_allclose(wide / narrow, np.sqrt(ident.band_inflation), rtol=1e-3)


@pytest.mark.parametrize("limit, seed", [(0.8, 0), (0.8, 1)])
def test_saturated_samples_are_left_out_of_the_fit(limit, seed):
    """Rate-limited data: the fit leaves out every sample from where the linear response
    first outruns the rate the linear model held at, says how many, and recovers eq. (20)
    over the band within 1 % (the fit over all the data misses it by more), with white
    residuals and the band not widened."""
    d = rate_limited_trial(limit, seed=seed)
    ident = identify([d])
    every = identify([d], exclude_saturated=False)
    assert ident.excluded_samples > 0
    assert ident.model.n_samples + ident.excluded_samples == d.u_deg.size
    assert ident.saturation_rate_deg_per_sample <= 1.15 * limit
    assert ident.tests.passed and ident.band_inflation == 1.0
    G_true = paper_plant().freqresp(BAND_W)

    def worst(m):
        return np.max(np.abs(m.freqresp(BAND_W) - G_true) / np.abs(G_true))

    assert worst(ident.model) < 0.01 < worst(every.model)


def test_linear_data_lose_no_sample():
    ident = identify(scenario2_trials(0.02, 0))
    assert ident.excluded_samples == 0 and ident.saturation_rate_deg_per_sample is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_limit_the_vehicle_only_just_reaches_still_leaves_saturation_out(seed):
    """The 0.6 deg/sample ramp against a 0.6 deg/sample limit: the model's rate grazes the
    noisy vehicle rate inside the verified linear prefix (55 samples); the cut is after that
    prefix, at the departure, so the refit runs on the linear samples alone (it used to keep
    37-40 samples, too few to refit, and left nothing out) and misses eq. (20) over the band
    by far less than the fit over all the data (0.22-0.39 against 2.16)."""
    d = rate_limited_trial(0.6, seed=seed)
    ident = identify([d])
    lin = ident.linear
    assert ident.excluded_samples > 0 and ident.model.n_samples == lin.departure[1]
    assert ident.model.n_samples >= lin.prefix_samples
    assert ident.tests.passed
    G_true = paper_plant().freqresp(BAND_W)

    def worst(m):
        return np.max(np.abs(m.freqresp(BAND_W) - G_true) / np.abs(G_true))

    every = identify([d], exclude_saturated=False)
    assert worst(ident.model) < 0.5 < 2.0 < worst(every.model)
