"""The personalities' flight model (sitl_mock/flight.py): pure, no sockets, no clocks."""

import numpy as np
import pytest
from scipy.signal import lfilter

from sitl_mock.dynamics import DEFAULT_DEN, DEFAULT_NUM, Plant
from sitl_mock.flight import MAX_SPEED_UP_M_S, HeadingPath, PositionLoop


def test_heading_path_is_pz_at_the_grid_instants_and_linear_between():
    """At grid instant k the heading is P(z) applied to the targets (deviations about h0);
    halfway to the next instant it is the mean of the two samples."""
    h0 = 12.0
    u = h0 + 25.0 * np.sin(np.arange(60) * 0.2)
    path = HeadingPath(Plant(), h0, 0.1)
    at_grid, half = [], []
    for target in u:
        path.sample(float(target))
        at_grid.append(path.advance(0.0, 0.0025))
        half.append(path.advance(0.5, 0.0025))
    expected = h0 + lfilter(DEFAULT_NUM, DEFAULT_DEN, u - h0)
    np.testing.assert_allclose(at_grid, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(half[:-1], (expected[:-1] + expected[1:]) / 2, rtol=0, atol=1e-9)


def test_rate_limit_bounds_the_heading_rate_and_zero_means_off():
    limited = HeadingPath(Plant((0.0, 1.0), (1.0,)), 0.0, 0.1, rate_limit_deg_s=30.0)
    free = HeadingPath(Plant((0.0, 1.0), (1.0,)), 0.0, 0.1, rate_limit_deg_s=0.0)
    dt = 0.0025
    prev = 0.0
    for _ in range(40):  # a 90 deg step: P(z) = z^-1 would jump there in one sample
        for path in (limited, free):
            path.sample(90.0)
        for i in range(40):
            h = limited.advance(i / 40, dt)
            free.advance(i / 40, dt)
            assert abs(h - prev) <= 30.0 * dt + 1e-12
            prev = h
    assert limited.heading_deg == pytest.approx(90.0)  # 4 s at 30 deg/s covers the 90 deg
    assert free.heading_deg == pytest.approx(90.0)
    free.sample(0.0)
    assert free.advance(0.99, dt) == pytest.approx(90.0 - 0.99 * 90.0)  # unlimited: on the line


def test_position_loop_reaches_the_point_within_speed_limits_and_never_sinks():
    loop = PositionLoop()
    dt = 0.0025
    top = 0.0
    for _ in range(int(8 / dt)):
        loop.step(dt, [3.0, -4.0, -10.0])
        top = max(top, -loop.velocity[2])
        assert loop.position[2] <= 0.0
    assert np.allclose(loop.position, [3.0, -4.0, -10.0], atol=1e-2)
    assert top <= MAX_SPEED_UP_M_S + 1e-12
    for _ in range(int(20 / dt)):  # commanded below the ground: it stops on it
        loop.step(dt, [0.0, 0.0, 5.0])
        assert loop.position[2] <= 0.0
    assert loop.position[2] == 0.0
