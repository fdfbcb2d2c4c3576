"""The residual-bootstrap band of an identified P̂ (gcs_ilc.core.identify.bootstrap) and
``compensator: auto``'s robustness on it (gcs_ilc.core.choose), without sockets.

Data as in test_identify.py: trial 0 of scenario 2 (the reference alone) on eq. (20) with
fresh white measurement noise, in deviation coordinates.
"""

from __future__ import annotations

import numpy as np
import pytest

from gcs_ilc.core.blas import one_blas_thread
from gcs_ilc.core.choose import choose_compensator, edge_plants
from gcs_ilc.core.filters import TransferFunction
from gcs_ilc.core.identify import (
    BAND_LEVEL,
    TrialData,
    bootstrap,
    bootstrap_band,
    data_seed,
    freqresp_band,
    identify,
    oe_fit,
)

from .conftest import paper_plant
from .test_identify import BAND_W, rate_limited_trial, scenario2_trials

COVERAGE_SEEDS = range(8)
REPLICATES = 50


@pytest.mark.parametrize("noise_std_deg", [0.02, 0.1])
def test_the_true_response_is_inside_the_band_at_its_coverage(noise_std_deg):
    """Eq. (20) fitted from one noisy trial, 50 bootstrap refits, 8 fixed seeds: the truth is
    inside the 90 % radius at >= 60 % of the (seed, frequency) pairs over 0-1 Hz. Why 60 %:
    three parameters set the whole curve, so a seed's frequencies are in or out together;
    counted per seed, a band that covers 90 % of the time (85 %, as measured over 40 seeds
    in docs/identification.md) puts 4 or fewer of 8 seeds inside with probability 0.5 %
    (2 %). Nor is the band bought by width: for Gaussian errors the 90 % radius is 1.52-1.645
    times the linearised rms sqrt(E|ΔG|^2)/|G| (a circular to a flat error ellipse); the
    widest radius over the band is within a factor two of that (50 refits put the 90 %
    quantile only roughly)."""
    G_true = paper_plant().freqresp(BAND_W)
    inside, ratios = [], []
    with one_blas_thread():
        for seed in COVERAGE_SEEDS:
            data = scenario2_trials(noise_std_deg, seed, n_trials=1)
            m = oe_fit(data, (2, 1, 1))
            band = bootstrap_band(m, bootstrap(m, data, REPLICATES), BAND_W)
            inside.append(band.inside_radius(G_true))
            G, sd = freqresp_band(m, BAND_W)
            ratios.append(np.max(band.radius) / np.max(sd / np.abs(G)))
    assert band.level == BAND_LEVEL == 0.9
    assert np.mean(inside) >= 0.6
    assert 0.76 < np.min(ratios) and np.max(ratios) < 3.3


def test_the_band_is_a_deterministic_function_of_the_data():
    data = scenario2_trials(0.02, 3, n_trials=1)
    m = oe_fit(data, (2, 1, 1))
    a, b = bootstrap(m, data, 20), bootstrap(m, data, 20)
    assert a.seed == b.seed == data_seed(data, (2, 1, 1))
    np.testing.assert_array_equal(a.thetas, b.thetas)
    # identify() carries its bootstrap, the same for the same data
    one, two = (identify(data, orders=(2, 1, 1), replicates=20) for _ in range(2))
    np.testing.assert_array_equal(one.bootstrap.thetas, two.bootstrap.thetas)
    assert one.bootstrap.seed == a.seed
    other = scenario2_trials(0.02, 4, n_trials=1)
    assert data_seed(other, (2, 1, 1)) != a.seed
    # one sample changed changes the seed
    y = data[0].y_deg.copy()
    y[100] += 1e-9
    assert data_seed([TrialData(data[0].u_deg, y)], (2, 1, 1)) != a.seed


def test_missing_samples_stay_out_of_the_resampled_data():
    """A NaN (a sample the vehicle did not report) is missing in every resampled data set:
    the bootstrap runs and its models stay close to the fit's."""
    (d,) = scenario2_trials(0.02, 0, n_trials=1)
    y = d.y_deg.copy()
    y[40:60] = np.nan
    data = [TrialData(d.u_deg, y)]
    m = oe_fit(data, (2, 1, 1))
    boot = bootstrap(m, data, 20)
    assert boot.failed == 0 and boot.thetas.shape == (20, 3)
    assert np.max(np.abs(boot.thetas - m.theta)) < 20 * np.max(m.theta_std)


def test_the_band_widens_where_the_linear_model_stops():
    """A rate limit of 0.4 deg per sample (4 deg/s) on eq. (20), fitted over all the data: the
    residual is a structured model error, correlated over many samples; the blocks grow to
    its correlation length and the band is more than ten times as wide as on the linear
    data of the same noise."""
    linear = scenario2_trials(0.02, 0, n_trials=1)
    limited = [rate_limited_trial(0.4)]
    widths, blocks = [], []
    for data in (linear, limited):
        ident = identify(data, exclude_saturated=False, replicates=REPLICATES)
        band = bootstrap_band(ident.model, ident.bootstrap, BAND_W)
        widths.append(np.max(band.radius))
        blocks.append(ident.bootstrap.block_samples)
    assert widths[1] > 10 * widths[0]
    assert blocks[1] > blocks[0] == int(np.ceil(251 ** (1 / 3)))


# --- compensator: auto judged on the band ------------------------------------------------
@pytest.fixture(scope="module")
def r(r1):
    return r1[:151]


def _gain(P, g):
    return TransferFunction(list(g * np.asarray(P.num)), list(P.den))


def test_auto_drops_a_candidate_the_band_says_is_not_robust(P, Q_zp, L, r):
    """Designed on eq. (20) with its exact inverse, (2, 0, 1) does not expand the error on the
    model (rho(T) = 1: only the sample behind the delay is left) but does on the model with
    half again its gain (rho(T) = 1.12), a plant on a band of radius 50 %: kept on the
    nominal model, dropped with the band, and the explanation says which and why."""
    alone = choose_compensator(P, Q_zp, L, r)
    assert next(c for c in alone.candidates if c.kmn == (2, 0, 1)).eligible
    banded = choose_compensator(
        P, Q_zp, L, r, plants=[_gain(P, 0.5), _gain(P, 1.5)], plants_from="±50 % gain"
    )
    c = next(c for c in banded.candidates if c.kmn == (2, 0, 1))
    assert c.spectral_radius <= 1 + 1e-6
    assert not c.eligible and not c.robust and c.edge_spectral_radius > 1.05
    assert "not robust" in c.note
    chosen = next(c for c in banded.candidates if c.kmn == banded.kmn)
    assert chosen.eligible and chosen.robust and chosen.edge_spectral_radius <= 1 + 1e-6
    text = "\n".join(banded.explain())
    assert "dropped for robustness" in text and "(2, 0, 1)" in text and "±50 % gain" in text
    # the score is the worst over the plants: never better than on the model
    for c in banded.candidates:
        assert c.worst_norm >= c.predicted_norm * (1 - 1e-12)
    assert banded.n_plants == 3


def test_auto_is_deterministic_on_a_bootstrap(P, Q_zp, L, r):
    r = r[:81]
    data = scenario2_trials(0.1, 0, n_trials=1)
    m = oe_fit(data, (2, 1, 1))
    boot = bootstrap(m, data, 40)
    model = TransferFunction(list(m.num), list(m.den))
    runs = [
        choose_compensator(model, Q_zp, L, r, plants=edge_plants(model, boot.orders, boot.thetas))
        for _ in range(2)
    ]
    assert repr(runs[0]) == repr(runs[1])  # (NaN != NaN: compared as text)


def test_edge_plants_are_bootstrap_models_inside_the_level_region(P):
    """From a Gaussian cloud of parameters: at most 2p models, each one of the cloud, none
    beyond the 90 % quantile of the Mahalanobis distance, and the extremes of each axis."""
    rng = np.random.default_rng(5)
    den = np.asarray(P.den) / P.den[0]
    theta = np.array([den[1], den[2], P.num[1] / P.den[0]])
    scale = np.array([1e-3, 1e-3, 1e-4])
    thetas = theta + rng.normal(size=(200, 3)) * scale
    plants = edge_plants(P, (2, 1, 1), thetas, 0.9)
    assert 3 <= len(plants) <= 6
    z = (thetas - theta) / scale
    limit = np.quantile(np.linalg.norm(z, axis=1), 0.9)
    for p in plants:
        th = np.array([p.den[1], p.den[2], p.num[1]])
        i = int(np.argmin(np.linalg.norm(thetas - th, axis=1)))
        np.testing.assert_allclose(thetas[i], th, rtol=0, atol=1e-15)
        assert np.linalg.norm(z[i]) <= limit * 1.3  # the sample covariance, not the true one
