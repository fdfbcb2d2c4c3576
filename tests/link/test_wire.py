"""Pure wire helpers: each test states the identity it checks."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs_ilc.errors import MissionError
from gcs_ilc.link import wire

headings = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)


def angle_diff_deg(a, b):
    return abs(wire.wrap_deg(a - b))


@given(headings)
def test_wrap_is_in_range_and_same_angle(h):
    """wrap(h) in (-180, 180] and wrap(h) = h modulo 360."""
    w = wire.wrap_deg(h)
    assert -180.0 < w <= 180.0
    assert math.isclose(math.remainder(w - h, 360.0), 0.0, abs_tol=1e-9)


@given(headings, st.integers(min_value=-5, max_value=5))
def test_unwrap_round_trip(h, turns):
    """Unwrapping wrap(h + 360 n) next to h gives h back: np.unwrap of a wrapped ramp is the
    ramp."""
    w = wire.wrap_deg(h + 360.0 * turns)
    back = h + wire.wrap_deg(w - h)
    assert math.isclose(back, h, abs_tol=1e-9)


def test_wrap_edges():
    assert wire.wrap_deg(180.0) == 180.0
    assert wire.wrap_deg(-180.0) == 180.0
    assert wire.wrap_deg(540.0) == 180.0
    assert wire.wrap_deg(-0.0) == 0.0
    np.testing.assert_array_equal(
        wire.wrap_deg_array([180.0, -180.0, 190.0, -190.0]), [180.0, 180.0, -170.0, 170.0]
    )


@given(headings)
def test_wrap_array_matches_scalar(h):
    """wrap_deg_array agrees with wrap_deg."""
    assert wire.wrap_deg_array([h])[0] == pytest.approx(wire.wrap_deg(h), abs=1e-12)


@given(headings)
def test_item_x_within_5e8_deg(h):
    """The item's x (int32, 1e-7 deg) decodes to the heading within 5e-8 deg, modulo 360,
    inside (-180, 180] and inside int32."""
    x = wire.heading_to_item_x(h)
    assert -(2**31) <= x < 2**31
    back = wire.item_x_to_heading_deg(x)
    assert -180.0 < back <= 180.0
    assert angle_diff_deg(back, h) <= 5e-8 + 1e-12


@given(headings)
def test_param1_in_0_360(h):
    """param1 in [0, 360) and the same angle as h."""
    p = wire.heading_to_param1_deg(h)
    assert 0.0 <= p < 360.0
    assert angle_diff_deg(p, h) < 1e-9


@given(headings)
def test_yaw_rad_float32(h):
    """The setpoint yaw is a float32 value of the wrapped heading in rad, and back in degrees
    it is within float32 resolution (1.5e-5 deg) of the heading."""
    y = wire.heading_to_yaw_rad(h)
    assert float(np.float32(y)) == y
    assert -math.pi - 1e-6 < y <= math.pi + 1e-6
    assert angle_diff_deg(wire.yaw_rad_to_heading_deg(y), h) < 1.5e-5


@given(st.integers(0, 255), st.integers(0, 255))
def test_custom_mode_round_trip(main, sub):
    """px4_mode_of(px4_custom_mode(main, sub)) == (main, sub)."""
    cm = wire.px4_custom_mode(main, sub)
    assert cm == (main << 16) | (sub << 24)
    assert wire.px4_mode_of(cm) == (main, sub)


def test_custom_mode_table():
    """The table in docs/vehicle-protocol.md."""
    assert wire.CUSTOM_MODE_POSCTL == 0x00030000
    assert wire.CUSTOM_MODE_LOITER == 0x03040000
    assert wire.CUSTOM_MODE_MISSION == 0x04040000
    assert wire.CUSTOM_MODE_OFFBOARD == 0x00060000
    assert wire.px4_mode_name(0x00060000) == "OFFBOARD"
    assert wire.px4_mode_name(wire.px4_custom_mode(2)) == "main 2 sub 0"
    with pytest.raises(ValueError, match="0..255"):
        wire.px4_custom_mode(256)


KEY_HEX = "00112233445566778899aabbccddeeff" * 2


def test_signing_key_file(tmp_path):
    p = tmp_path / "key"
    p.write_text(KEY_HEX + "\n")
    assert wire.load_signing_key(p) == bytes.fromhex(KEY_HEX)


@pytest.mark.parametrize(
    "text, expected",
    [
        (KEY_HEX[:-2], "got 62 characters"),
        (KEY_HEX[:-1] + "g", "not hexadecimal"),
        (KEY_HEX[:32] + "\n" + KEY_HEX[32:], "on one line"),
    ],
)
def test_signing_key_errors_never_show_the_key(tmp_path, text, expected):
    p = tmp_path / "key"
    p.write_text(text)
    with pytest.raises(MissionError, match=expected) as info:
        wire.load_signing_key(p)
    assert KEY_HEX[:16] not in str(info.value)
    assert str(p) in str(info.value)


def test_signing_key_from_env(monkeypatch):
    monkeypatch.setenv(wire.SIGNING_KEY_ENV, KEY_HEX)
    assert wire.load_signing_key() == bytes.fromhex(KEY_HEX)
    monkeypatch.delenv(wire.SIGNING_KEY_ENV)
    assert wire.load_signing_key() is None


def test_signing_key_missing_file(tmp_path):
    with pytest.raises(MissionError, match="cannot be read"):
        wire.load_signing_key(tmp_path / "nope")


@given(st.floats(allow_nan=False, allow_infinity=False, min_value=-1e12, max_value=1e12))
def test_heading_to_yaw_is_numpys_float32_of_the_wrapped_radians(h):
    """The setpoint's yaw is the float32 numpy makes of the wrapped heading in radians, bit for
    bit (the struct round trip that replaced ``np.float32`` rounds the same way)."""
    want = float(np.float32(math.radians(wire.wrap_deg(h))))
    got = wire.heading_to_yaw_rad(h)
    assert np.float64(got).tobytes() == np.float64(want).tobytes()
