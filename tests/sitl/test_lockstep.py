"""Lockstep: the mock's noise-free response to a command sequence is P(z) applied to it.

Two comparisons for each transport (docs/vehicle-protocol.md): the mock's internal
double-precision heading (its --trace-file) against scipy's lfilter on the deviations, to
1e-9 deg; and what the wire carries (ATTITUDE.yaw, float32 radians) against the same, to one
float32 ulp at pi (2.4e-7 rad = 1.4e-5 deg), the resolution of the field.
"""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.signal import lfilter

from sitl_mock.dynamics import DEFAULT_DEN, DEFAULT_NUM, unwrap_near, wrap_deg

from .client import Client, upload_mission

pytestmark = pytest.mark.sitl

F32_ULP_AT_PI_DEG = math.degrees(float(np.spacing(np.float32(math.pi))))
OFFBOARD = (1, 6, 0)


def trajectory(h0, n=150):
    t = np.arange(n) * 0.1
    return h0 + 30.0 * np.sin(2 * np.pi * 0.15 * t) + 5.0 * (t > 3)


def unwrap_seq(wrapped_deg, start):
    out, ref = [], start
    for w in wrapped_deg:
        ref = unwrap_near(w, ref)
        out.append(ref)
    return np.array(out)


def wire_error_deg(yaw_rad, expected_deg):
    return abs(wrap_deg(math.degrees(yaw_rad) - expected_deg))


@pytest.mark.parametrize("h0", [20.0, 165.0])
def test_stream_lockstep_response_is_pz(mock_factory, h0):
    mock = mock_factory("--lockstep", "--initial-heading-deg", str(h0), "--heading-e7")
    u = trajectory(h0)
    if h0 > 100:
        assert u.max() > 180.0  # this one crosses +-180
    with Client(mock.port) as c:
        assert c.hello() is not None
        yaw0 = float(np.float32(math.radians(wrap_deg(h0))))
        for _ in range(3):  # hold at h0 (AUTO.LOITER holds its target; each setpoint is a step)
            c.mav.set_position_target_local_ned_send(
                0, 1, 1, 1, 0x9F8, 0, 0, 0, 0, 0, 0, 0, 0, 0, yaw0, 0
            )
            assert c.recv("ATTITUDE") is not None
        assert c.command(176, *OFFBOARD).result == mavlink.MAV_RESULT_ACCEPTED
        sent, got, e7 = [], [], []
        for cmd in u:
            yaw = float(np.float32(math.radians(wrap_deg(cmd))))
            sent.append(math.degrees(yaw))
            c.mav.set_position_target_local_ned_send(
                0, 1, 1, 1, 0x9F8, 0, 0, 0, 0, 0, 0, 0, 0, 0, yaw, 0
            )
            att = c.recv("ATTITUDE")
            assert att is not None
            got.append((att.time_boot_ms, att.yaw))
            hi = c.recv("NAMED_VALUE_INT", cond=lambda m: m.name == "hdg_e7")
            assert hi.time_boot_ms == att.time_boot_ms
            e7.append(hi.value * 1e-7)
    mock.stop()
    u_rx = unwrap_seq(sent, h0)  # what the vehicle received, made continuous
    np.testing.assert_allclose(u_rx, u, atol=1e-4)
    expected = h0 + lfilter(DEFAULT_NUM, DEFAULT_DEN, u_rx - h0)
    trace = mock.trace()[3:]
    assert [row[0] for row in trace] == [t for t, _ in got]  # one step per setpoint
    np.testing.assert_allclose([row[2] for row in trace], u_rx, rtol=0, atol=1e-12)
    np.testing.assert_allclose([row[3] for row in trace], expected, rtol=0, atol=1e-9)
    worst = max(wire_error_deg(yaw, e) for (_, yaw), e in zip(got, expected, strict=True))
    assert worst <= F32_ULP_AT_PI_DEG, worst
    assert [t for t, _ in got] == [100 * (k + 4) for k in range(len(u))]
    # opt-in --heading-e7: the same heading at 1e-7 deg on the wire (rounding: 5e-8)
    assert max(abs(wrap_deg(a - e)) for a, e in zip(e7, expected, strict=True)) <= 5.1e-8


def test_upload_playback_lockstep_response_is_pz(mock_factory):
    """The upload transport across +-180: items carry heading in 1e-7 deg (x), playback runs
    back to back, NAMED_VALUE_INT ilc_seq marks sample k, MISSION_ITEM_REACHED ends it."""
    h0 = -170.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", str(h0))
    u = trajectory(h0, 200) - 20.0  # goes below -180
    assert u.min() < -180.0
    xs = [int(round(wrap_deg(c) * 1e7)) for c in u]
    items = [
        (k, 2, 115, int(k == 0), 1, wrap_deg(c) % 360.0, 0.0, 0.0, 0.0, x, 0, 0.0)
        for k, (c, x) in enumerate(zip(u, xs, strict=True))
    ]
    with Client(mock.port) as c:
        assert c.hello() is not None
        assert upload_mission(c, items) == mavlink.MAV_MISSION_ACCEPTED
        assert c.command(400, 1).result == mavlink.MAV_RESULT_ACCEPTED
        assert c.command(300, 0, 0).result == mavlink.MAV_RESULT_ACCEPTED
        att, seq = {}, {}
        while True:
            m = c.recv(("ATTITUDE", "NAMED_VALUE_INT", "MISSION_ITEM_REACHED"), timeout=3.0)
            assert m is not None, "playback stalled"
            if m.get_type() == "ATTITUDE":
                att[m.time_boot_ms] = m.yaw
            elif m.get_type() == "NAMED_VALUE_INT":
                assert m.name == "ilc_seq"
                seq[m.value] = m.time_boot_ms
            else:
                assert m.seq == len(items) - 1
                break
        hb = c.recv("HEARTBEAT", timeout=2.0)
        assert hb.custom_mode == 0x03040000  # back in AUTO.LOITER
    mock.stop()
    assert sorted(seq) == list(range(len(items)))
    t0 = seq[0]
    assert all(seq[k] == t0 + 100 * k for k in seq)  # one item per sample of the vehicle clock
    u_rx = unwrap_seq([x * 1e-7 for x in xs], h0)
    expected = h0 + lfilter(DEFAULT_NUM, DEFAULT_DEN, u_rx - h0)
    trace = [row for row in mock.trace() if row[1] >= 0]
    assert [row[1] for row in trace] == list(range(len(items)))
    np.testing.assert_allclose([row[3] for row in trace], expected, rtol=0, atol=1e-9)
    worst = max(wire_error_deg(att[seq[k]], expected[k]) for k in seq)
    assert worst <= F32_ULP_AT_PI_DEG, worst
    assert mock.stats["playbacks_completed"] == 1


@pytest.mark.parametrize("frozen", [True, False])
def test_noise_frozen_repeats_per_playback_fresh_does_not(mock_factory, frozen):
    """Measurement noise is on the reported heading only; frozen noise is the same realisation
    in every playback (per sample index), fresh noise differs; both are seeded."""
    args = ["--lockstep", "--noise-std", "0.5", "--seed", "3"] + (
        ["--noise-frozen"] if frozen else []
    )
    mock = mock_factory(*args)
    items = [(k, 2, 115, 0, 1, 10.0, 0.0, 0.0, 0.0, 10**8, 0, 0.0) for k in range(40)]
    with Client(mock.port) as c:
        c.hello()
        assert upload_mission(c, items) == mavlink.MAV_MISSION_ACCEPTED
        for _ in range(2):
            assert c.command(300).result == mavlink.MAV_RESULT_ACCEPTED
            assert c.recv("MISSION_ITEM_REACHED", timeout=3.0) is not None
    mock.stop()
    rows = [r for r in mock.trace() if r[1] >= 0]
    assert len(rows) == 80
    noise = [[r[4] - r[3] for r in rows if r[1] == k] for k in range(40)]
    assert np.std([n[0] for n in noise]) > 0.2
    same = all(abs(a - b) < 1e-9 for a, b in noise)
    assert same == frozen
    # the state itself is noise-free: P(z) of the targets from rest
    headings = [r[3] for r in mock.trace()]
    targets = [r[2] for r in mock.trace()]
    np.testing.assert_allclose(headings, lfilter(DEFAULT_NUM, DEFAULT_DEN, targets), atol=1e-9)
