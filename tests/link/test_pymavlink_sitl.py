"""The pymavlink backend against the real sitl-mock process (lockstep unless stated)."""

import time

import numpy as np
import pytest
from pymavlink import mavutil

from gcs_ilc.errors import LinkError
from gcs_ilc.link import open_link, wire
from gcs_ilc.link.tlog import read_tlog
from tests.link.conftest import KEY_HEX, expected_heading, unwrap_near
from tests.link.udp_reader import READER_KINDS, step_frames, udp_reader

pytestmark = pytest.mark.sitl

F32_DEG = 1e-5  # float32 ATTITUDE.yaw resolution in degrees, about


def sine(h0, n=100, amp=20.0):
    return h0 + amp * np.sin(np.arange(n) * 2 * np.pi / 40)


@pytest.fixture(params=["upload", "stream"])
def transport(request):
    return request.param


def fly(mock, transport, commands, h0, key=None, **kw):
    link = open_link(
        mock.url_for_pymavlink, transport=transport, lockstep=True, signing_key=key, **kw
    )
    try:
        link.connect(timeout_s=5)
        link.rest_at(h0, 1e-6, 5, 5.0)
        return link.fly_trial(commands, 0.1), link
    finally:
        link.close()


def test_trial_matches_the_plant(mock_factory, transport, tmp_path):
    """Rest at h0, then a 100-sample trial: heading = lfilter(P)(u - h0) + h0 to float32
    resolution, on contiguous vehicle times, with every echo equal to its command; the tlog
    holds the trial both ways and mavutil reads it."""
    h0 = 10.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0)
    u = sine(h0)
    link = open_link(mock.url_for_pymavlink, transport=transport, lockstep=True)
    try:
        info = link.connect(timeout_s=5)
        assert (info.system_id, info.component_id, info.autopilot) == (1, 1, "ideal")
        assert abs(link.rest_at(h0, 1e-6, 5, 5.0) - h0) < F32_DEG
        tlog = tmp_path / "trial.tlog"
        link.set_tlog(tlog)
        rec = link.fly_trial(u, 0.1)
        link.set_tlog(None)
    finally:
        link.close()
    assert rec.valid, rec.reason
    np.testing.assert_allclose(rec.heading_deg, expected_heading(u, h0), rtol=0, atol=F32_DEG)
    np.testing.assert_allclose(rec.target_echo_deg, wire.wrap_deg_array(u), rtol=0, atol=1e-4)
    assert np.all(np.diff(rec.vehicle_time_ms) == 100)
    assert rec.stats["pilot_took_over"] is False
    conn = mavutil.mavlink_connection(str(tlog))
    types = []
    while (m := conn.recv_match()) is not None:
        types.append(m.get_type())
    conn.close()
    assert types.count("ATTITUDE") >= 100
    sent = "MISSION_ITEM_INT" if transport == "upload" else "SET_POSITION_TARGET_LOCAL_NED"
    assert types.count(sent) >= 100
    assert {u & 3 for u, _ in read_tlog(tlog)} == {0, 3}


def test_trial_through_180_is_like_one_away_from_it(mock_factory, transport):
    """A sine about 170 deg crosses +-180 on the wire; unwrapped, the record is the plant's
    response, the same as the one about 80 deg shifted by 90 deg."""
    records = {}
    for h0 in (170.0, 80.0):
        mock = mock_factory("--lockstep", "--initial-heading-deg", h0)
        u = sine(h0, amp=30.0)
        rec, _ = fly(mock, transport, u, h0)
        assert rec.valid, rec.reason
        y = unwrap_near(rec.heading_deg, u)
        np.testing.assert_allclose(y, expected_heading(u, h0), rtol=0, atol=F32_DEG)
        records[h0] = y
    assert np.nanmax(records[170.0]) > 180.0  # it did cross
    np.testing.assert_allclose(records[170.0] - 90.0, records[80.0], rtol=0, atol=2 * F32_DEG)


def test_pilot_takeover_stops_the_trial(mock_factory, transport):
    """--takeover-at-s during the trial: the link stops commanding at once and returns an
    invalid record with stats['pilot_took_over'] (the campaign decides whether to stop)."""
    h0 = 0.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0, "--takeover-at-s", "5")
    link = open_link(mock.url_for_pymavlink, transport=transport, lockstep=True)
    try:
        link.connect(timeout_s=5)
        link.rest_at(h0, 1e-6, 5, 5.0)
        t = time.monotonic()
        rec = link.fly_trial(sine(h0), 0.1)
        assert time.monotonic() - t < 3.0
        assert link.last_record is rec
        assert not rec.valid and "pilot took over" in rec.reason and "POSCTL" in rec.reason
        assert rec.stats["pilot_took_over"] is True
    finally:
        link.close()


def test_lossy_link_gives_valid_or_marked_records(mock_factory, transport):
    """Under --loss 0.1 a trial is either valid and right, or invalid with a reason; every
    sample it does hold is right (never wrong data). Lost step reports are asked for again
    (the mock's REQUEST_MESSAGE-by-time extension), so most trials come out whole."""
    h0 = 0.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0, "--loss", "0.1", "--seed", "7")
    link = open_link(mock.url_for_pymavlink, transport=transport, lockstep=True)
    valid = 0
    try:
        link.connect(timeout_s=10)
        for i in range(2):
            u = sine(h0, n=60, amp=10.0 + i)
            # a wall-clock give-up time, not a speed check: at load 20 on 2 cores, 10 s
            # (40 settled steps through 10 % loss each way) ran out
            link.rest_at(h0, 1e-6, 40, 120.0)
            rec = link.fly_trial(u, 0.1)
            assert rec.valid or rec.reason
            held = ~np.isnan(rec.heading_deg)
            if rec.valid:
                valid += 1
                assert held.all()
            # the rest before each trial is as good as float32 reports can tell: 2e-5
            np.testing.assert_allclose(
                rec.heading_deg[held], expected_heading(u, h0)[held], rtol=0, atol=2e-5
            )
    finally:
        link.close()
    assert valid >= 1


def test_signing(mock_factory, key_file):
    """With the mock's key the link flies; without it the vehicle refuses our commands and the
    link says so at connect; the key never appears in the link's repr."""
    h0 = 0.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0, "--signing-key-file", key_file)
    key = wire.load_signing_key(key_file)
    u = sine(h0, n=50)
    rec, link = fly(mock, "upload", u, h0, key=key)
    assert rec.valid, rec.reason
    np.testing.assert_allclose(rec.heading_deg, expected_heading(u, h0), rtol=0, atol=F32_DEG)
    assert KEY_HEX not in repr(link) and key.hex() not in repr(link)
    unsigned = open_link(mock.url_for_pymavlink, transport="stream", lockstep=True)
    try:
        # the vehicle's signed heartbeats are readable, its answers to us never come
        with pytest.raises(LinkError, match="the vehicle signs with a key you do not have"):
            unsigned.connect(timeout_s=5)
    finally:
        unsigned.close()


def test_stream_in_real_time(mock_factory):
    """Real time (no lockstep): setpoints on a drift-free schedule, aligned by their echo.

    Ts = 0.2 s: each setpoint is sent mid-step, so it may be up to 100 ms late and still land in
    its step; how late sends are on this machine is measured by benchmarks/realtime.py, not
    asserted here (a loaded neighbour would make such a bound fail at random). A setpoint the
    machine delivered a step late anyway (seen once at load 20 on 2 cores) must make the record
    invalid, naming the sample; then the trial is flown again on a fresh mock (the contract's
    zero initial state; P(z)'s poles at 0.9 would take a long real-time rest to get back to it),
    up to 4 tries for a clean one."""
    h0 = 5.0
    u = h0 + np.concatenate([np.zeros(3), np.linspace(0, 10, 12)])
    for _ in range(4):
        mock = mock_factory("--initial-heading-deg", h0, "--sample-time-s", 0.2)
        link = open_link(mock.url_for_pymavlink, transport="stream", lockstep=False)
        try:
            link.connect(timeout_s=5)
            link.rest_at(h0, 1e-6, 3, 5.0)
            rec = link.fly_trial(u, 0.2)
        finally:
            link.close()
        if rec.valid:
            break
        assert "vehicle used target" in rec.reason, rec.reason
    assert rec.valid, rec.reason
    np.testing.assert_allclose(rec.heading_deg, expected_heading(u, h0), rtol=0, atol=F32_DEG)
    # never before its deadline: the sender waits for t_0 + k Ts, it does not sleep(Ts)
    assert 0.0 <= rec.stats["send_late_ms_median"] <= rec.stats["send_late_ms_max"]


def test_no_vehicle_is_a_link_error():
    link = open_link("udpout:127.0.0.1:9", transport="upload")
    try:
        with pytest.raises(LinkError, match="no vehicle heartbeat"):
            link.connect(timeout_s=0.3)
    finally:
        link.close()


def test_outage_gives_an_invalid_record_not_a_takeover(mock_factory, transport):
    """A 5 s outage mid-trial through which the vehicle flies on by itself (--outage-clock
    vehicle: 50 steps without the ground; in lockstep a wall-time outage stops the vehicle
    clock, and nothing times out): stream gets an invalid record saying the link was lost, not
    a pilot takeover (the vehicle's fall-back to AUTO.LOITER after 1 s of its own time without
    setpoints is a failsafe); upload plays on the vehicle anyway, so its record is whole once
    the lost reports are asked for again, or invalid. Either way what it holds is right, and
    the link flies the next trial normally."""
    h0 = 0.0
    mock = mock_factory(
        "--lockstep", "--initial-heading-deg", h0, "--outage", "4,5", "--outage-clock", "vehicle"
    )
    u = sine(h0)
    link = open_link(mock.url_for_pymavlink, transport=transport, lockstep=True)
    try:
        link.connect(timeout_s=5)
        link.rest_at(h0, 1e-6, 5, 5.0)
        rec = link.fly_trial(u, 0.1)
        assert rec.valid or rec.reason
        if transport == "stream":
            assert not rec.valid and "link lost" in rec.reason
        assert rec.stats["pilot_took_over"] is False
        held = ~np.isnan(rec.heading_deg)
        np.testing.assert_allclose(
            rec.heading_deg[held], expected_heading(u, h0)[held], rtol=0, atol=F32_DEG
        )
        link.rest_at(h0, 1e-6, 60, 30.0)  # vehicle seconds in lockstep: 60 samples need 6
        rec = link.fly_trial(u, 0.1)
        assert rec.valid, rec.reason
    finally:
        link.close()


def test_a_command_sent_into_an_outage_is_retried_until_the_vehicle_is_back(mock_factory):
    """Issue 8: the outage (3 s, longer than MAVSDK-style 4 tries over 2 s) starts after the
    first setpoint, so DO_SET_MODE OFFBOARD goes into it. The link keeps retrying while the
    vehicle may still come back (vehicle.link_timeout_s), then rests and flies normally."""
    h0 = 0.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0, "--outage", "0.1,3")
    link = open_link(mock.url_for_pymavlink, transport="stream", lockstep=True)
    try:
        link.connect(timeout_s=5)
        started = time.monotonic()
        link.rest_at(h0, 1e-6, 5, 20.0)
        assert time.monotonic() - started > 2.5  # it really rode through the outage
        rec = link.fly_trial(sine(h0), 0.1)
        assert rec.valid, rec.reason
    finally:
        link.close()
    stats = mock.stop()
    assert stats["outages"] == 1 and stats["rx_dropped_outage"] > 0


def test_a_vehicle_silent_past_the_link_timeout_is_given_up_with_the_reason(mock_factory):
    """Past link_timeout_s of silence the command gives up and says why."""
    h0 = 0.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0, "--outage", "0.1,30")
    link = open_link(mock.url_for_pymavlink, transport="stream", lockstep=True, link_timeout_s=2)
    try:
        link.connect(timeout_s=5)
        started = time.monotonic()
        with pytest.raises(
            LinkError, match=r"link lost: no heartbeat from the vehicle for \d+\.\d s"
        ):
            link.rest_at(h0, 1e-6, 5, 20.0)
        assert time.monotonic() - started < 6
    finally:
        link.close()


def test_heading_e7_gives_1e6_agreement(mock_factory, transport):
    """With the mock's --heading-e7 the record takes the 1e-7 deg heading of each step and
    matches the plant to 1e-6 deg (ATTITUDE alone: float32, ~1e-5)."""
    h0 = 10.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0, "--heading-e7")
    u = sine(h0)
    rec, _ = fly(mock, transport, u, h0)
    assert rec.valid, rec.reason
    assert rec.stats["samples_at_1e7_deg"] == len(u)
    np.testing.assert_allclose(rec.heading_deg, expected_heading(u, h0), rtol=0, atol=1e-6)


# --- the UDP reader thread, fed datagrams from a plain socket (no vehicle): udp_reader.py


def test_udp_reader_gives_parse_buffers_messages_in_order():
    """Datagrams of several whole frames, one frame split over two datagrams, and a datagram
    with a garbage byte first: the reader dispatches the messages pymavlink's ``parse_buffer``
    makes of the same datagrams, in the same order, with the same bytes."""
    frames = [f for k in range(6) for f in step_frames(k)]
    whole = b"".join(frames[:6])
    split = frames[6] + frames[7][:9], frames[7][9:] + frames[8]
    garbage_first = b"\x00" + b"".join(frames[9:12])
    datagrams = [whole, *split, garbage_first, frames[12], b"".join(frames[13:17])]
    ref = mavutil.mavlink.MAVLink(None)
    ref.robust_parsing = True
    want = [
        (m.get_type(), bytes(m.get_msgbuf()))
        for d in datagrams
        for m in ref.parse_buffer(d) or []
        if m.get_type() != "BAD_DATA"
    ]
    assert len(want) == 17
    with udp_reader(*READER_KINDS) as (send, q, _):
        for d in datagrams:
            send(d)
        got = [q.get(timeout=5.0) for _ in want]
        got = [(m.get_type(), bytes(m.get_msgbuf())) for m in got]
    assert got == want
