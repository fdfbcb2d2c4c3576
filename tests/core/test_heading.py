"""unwrap_against: the continuous heading back from what the wire carries."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.core.heading import unwrap_against
from gcs_ilc.link.wire import wrap_deg_array


@settings(max_examples=200, deadline=None)
@given(
    start=st.floats(-2000, 2000),
    steps=st.lists(st.floats(-179, 179), min_size=1, max_size=60),
    offset=st.floats(-179, 179),
)
def test_unwrap_inverts_wrap(start, steps, offset):
    """For any continuous heading whose samples move < 180 deg apart and whose first sample is
    within 180 deg of the reference there, unwrap(wrap(y), r) == y (to rounding)."""
    y = start + np.concatenate([[0.0], np.cumsum(steps)])
    r = y.copy()
    r[0] = y[0] + offset
    np.testing.assert_allclose(unwrap_against(wrap_deg_array(y), r), y, rtol=0, atol=1e-9)


def test_gaps_are_bridged_and_stay_nan():
    y = np.array([170.0, 179.0, np.nan, -170.0, -160.0])  # crosses +180 inside the gap
    r = np.array([170.0, 180.0, 190.0, 190.0, 200.0])
    out = unwrap_against(y, r)
    assert np.isnan(out[2])
    np.testing.assert_allclose(out[[0, 1, 3, 4]], [170.0, 179.0, 190.0, 200.0])


def test_tracking_error_beyond_180_is_kept():
    """The reference only picks the turn count of the first sample; the record's own
    continuity does the rest, so a response that lags the reference by 200 deg is not folded."""
    r = np.linspace(0, 400, 41)
    y = np.linspace(0, 200, 41)
    np.testing.assert_allclose(unwrap_against(wrap_deg_array(y), r), y, atol=1e-9)


def test_all_missing():
    assert np.all(np.isnan(unwrap_against(np.full(3, np.nan), np.zeros(3))))
