"""The mock's pure heading model (sitl_mock.dynamics) and its mission reader."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from sitl_mock.config import ConfigError, load_mission
from sitl_mock.dynamics import (
    DEFAULT_DEN,
    DEFAULT_NUM,
    HeadingDynamics,
    MeasurementNoise,
    Plant,
    PlantError,
    simulate,
    unwrap_near,
    wrap_deg,
)

headings = st.floats(-720.0, 720.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(h0=headings, u=st.lists(st.floats(-400.0, 400.0, allow_nan=False), min_size=1, max_size=200))
def test_response_is_lfilter_on_deviations(h0, u):
    """heading - h0 == lfilter(num, den, u - h0) to 1e-9 deg, from rest, for the paper's P."""
    u = np.asarray(u)
    y = simulate(Plant(), u, h0)
    expected = h0 + lfilter(DEFAULT_NUM, DEFAULT_DEN, u - h0)
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    num=st.lists(st.floats(-2, 2), min_size=1, max_size=4),
    poles=st.lists(st.floats(-0.9, 0.9), min_size=0, max_size=3),
    a0=st.floats(0.5, 2.0),
)
def test_any_stable_plant_matches_lfilter(num, poles, a0):
    """Direct form II transposed, normalised by den[0], is lfilter's recursion."""
    den = a0 * np.poly(poles) if poles else np.array([a0])
    u = np.sin(np.arange(80) * 0.3) * 50.0
    y = simulate(Plant(tuple(num), tuple(den)), u, 10.0)
    np.testing.assert_allclose(y, 10.0 + lfilter(num, den, u - 10.0), rtol=0, atol=1e-9)


def test_at_rest_under_its_initial_heading_it_stays_exactly_there():
    d = HeadingDynamics(Plant(), initial_heading_deg=123.456)
    for _ in range(500):
        assert d.step(123.456) == 123.456


@pytest.mark.parametrize("h0", [170.0, -175.0, 179.9])
def test_crossing_180_behaves_like_the_shifted_trajectory(h0):
    """Wrapped commands through +-180, unwrapped against the previous target, give the same
    deviations as the same trajectory far from +-180."""
    t = np.arange(200) * 0.1
    u = h0 + 25.0 * np.sin(2 * np.pi * 0.1 * t)
    d = HeadingDynamics(Plant(), initial_heading_deg=wrap_deg(h0))
    y = np.array([d.step(d.unwrap_target(wrap_deg(c))) for c in u])
    shifted = simulate(Plant(), u - h0, 0.0)
    np.testing.assert_allclose(y - wrap_deg(h0), shifted, rtol=0, atol=1e-9)
    assert max(wrap_deg(c) for c in u) > 175 and min(wrap_deg(c) for c in u) < -175


def test_wrap_and_unwrap():
    assert wrap_deg(180.0) == 180.0 and wrap_deg(-180.0) == 180.0 and wrap_deg(540.0) == 180.0
    assert wrap_deg(-190.0) == 170.0
    assert unwrap_near(-179.0, 179.0) == pytest.approx(181.0)
    assert unwrap_near(10.0, 725.0) == pytest.approx(730.0)


def test_plant_parse_and_errors():
    p = Plant.parse("0,0.01241;0.9829,-1.775,0.8041")
    assert p == Plant()
    assert p.dc_gain() == pytest.approx(0.01241 / 0.012)
    for bad in ("1,2", "a;1", "1;0,1", "1;"):
        with pytest.raises(PlantError):
            Plant.parse(bad)
    with pytest.raises(ValueError):
        HeadingDynamics().step(math.nan)


def test_noise_fresh_and_frozen_are_seeded():
    fresh1 = [MeasurementNoise(0.5, 3).sample() for _ in range(3)]
    a, b = MeasurementNoise(0.5, 3), MeasurementNoise(0.5, 3)
    assert [a.sample() for _ in range(5)] == [b.sample() for _ in range(5)]
    assert len(set(fresh1)) == 1  # new objects, same first draw: seeded
    n = MeasurementNoise(0.5, 3)
    first = [n.sample() for _ in range(50)]
    assert np.std(first) > 0.2 and first[:5] != [n.sample() for _ in range(5)]
    frozen = MeasurementNoise(0.5, 3, frozen=True)
    trial1 = [frozen.sample(k) for k in range(20)]
    frozen.sample()  # fresh draws outside a playback do not disturb the frozen realisation
    assert trial1 == [frozen.sample(k) for k in range(20)]
    assert MeasurementNoise(0.0, 3).sample(4) == 0.0
    assert MeasurementNoise(0.5, 4, frozen=True).sample(0) != trial1[0]


def test_mission_reader(tmp_path):
    m = tmp_path / "m.yaml"
    m.write_text(
        "sample_time_s: 0.05\nreference: {waypoints: [[0, 42.5], [5, 30]]}\n"
        "sitl: {plant: {num: [0, 0.5], den: [1, -0.5]}, noise_std_deg: 0.1,"
        " noise_frozen: true, seed: 7}\nilc: {whatever: 1}\n"
    )
    s = load_mission(m)
    assert (s.sample_time_s, s.first_heading_deg, s.plant.num, s.noise_frozen, s.seed) == (
        0.05,
        42.5,
        (0.0, 0.5),
        True,
        7,
    )
    m.write_text(
        "reference: {sine: {amplitude_deg: 20, frequency_hz: 0.1, duration_s: 4,"
        " offset_deg: -170, phase_deg: 90}}\n"
    )
    assert load_mission(m).first_heading_deg == pytest.approx(-150.0)
    (tmp_path / "r.csv").write_text("time_s,heading_deg\n0,12.5\n0.1,13\n")
    m.write_text("reference: {csv: r.csv}\nmodel: {num: [0, 1], den: [1, -0.2]}\n")
    s = load_mission(m)
    assert s.first_heading_deg == 12.5 and s.plant.den == (1.0, -0.2)
    m.write_text("sitl: {plant: {num: [0, 1]}}\n")
    with pytest.raises(ConfigError, match="sitl.plant"):
        load_mission(m)
    m.write_text("sitl: {noise_std_deg: -1}\n")
    with pytest.raises(ConfigError, match="noise_std_deg"):
        load_mission(m)
