"""The mavsdk backend against the real sitl-mock process (lockstep)."""

import numpy as np
import pytest
from pymavlink import mavutil

from gcs_ilc.errors import LinkError
from gcs_ilc.link import open_link, wire
from tests.link.conftest import expected_heading, unwrap_near

# In lockstep the stream's setpoints go out through MavlinkDirect as float32 radians, as the
# pymavlink link sends them (not MAVSDK's float32 degrees). Near 170 deg one float32 radian is
# 1.4e-5 deg: the rest setpoint leaves the vehicle up to half of that from h0 and ATTITUDE
# rounds by as much again, so a trial that starts from a rest there matches the zero-state
# response to 1.5e-5.
F32_DEG = 1.5e-5


@pytest.fixture(params=["upload", "stream"])
def transport(request):
    return request.param


def test_signing_is_refused_before_flying():
    with pytest.raises(LinkError, match="no MAVLink 2 signing; use --backend pymavlink"):
        open_link("udpout://127.0.0.1:9", backend="mavsdk", signing_key=bytes(32))


@pytest.mark.sitl
def test_trials_match_the_plant(mock_factory, transport, tmp_path):
    """Two trials in a row, the second through +-180: each the plant's response to its
    commands; the tlog holds the MAVSDK traffic both ways."""
    h0 = 170.0
    mock = mock_factory("--lockstep", "--initial-heading-deg", h0)
    link = open_link(mock.url_for_mavsdk, backend="mavsdk", transport=transport, lockstep=True)
    try:
        info = link.connect(timeout_s=5)
        assert (info.system_id, info.autopilot) == (1, "ideal")
        link.set_tlog(tmp_path / "t.tlog")
        for amp in (5.0, 30.0):
            # float32 ATTITUDE hides per-step changes under ~1.4e-5 deg: ask for a long run
            assert abs(wire.wrap_deg(link.rest_at(h0, 1e-7, 60, 30.0) - h0)) < 1e-4
            u = h0 + amp * np.sin(np.arange(100) * 2 * np.pi / 40)
            rec = link.fly_trial(u, 0.1)
            assert rec.valid, rec.reason
            y = unwrap_near(rec.heading_deg, u)
            np.testing.assert_allclose(y, expected_heading(u, h0), rtol=0, atol=F32_DEG)
            assert np.all(np.diff(rec.vehicle_time_ms) == 100)
        link.set_tlog(None)
    finally:
        link.close()
    conn = mavutil.mavlink_connection(str(tmp_path / "t.tlog"))
    types, masks = [], set()
    while (m := conn.recv_match()) is not None:
        types.append((m.get_type(), m.get_srcSystem()))
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            masks.add(m.type_mask)
    conn.close()
    # lockstep: every setpoint sent once through MavlinkDirect (yaw only, 0x9FF), none by
    # MAVSDK's Offboard (0x9F8, re-sent every 50 ms: a step the trial never commanded)
    assert masks <= {0x9FF}, masks
    assert types.count(("ATTITUDE", 1)) >= 200
    sent = "MISSION_ITEM_INT" if transport == "upload" else "SET_POSITION_TARGET_LOCAL_NED"
    assert types.count((sent, 245)) >= 200


@pytest.mark.sitl
def test_pilot_takeover(mock_factory, transport):
    mock = mock_factory("--lockstep", "--takeover-at-s", "5")
    link = open_link(mock.url_for_mavsdk, backend="mavsdk", transport=transport, lockstep=True)
    try:
        link.connect(timeout_s=5)
        link.rest_at(0.0, 1e-6, 5, 5.0)
        rec = link.fly_trial(20 * np.sin(np.arange(100) * 0.1), 0.1)
        assert rec is link.last_record
    finally:
        link.close()
    assert link.last_record.stats["pilot_took_over"] is True, link.last_record.reason
    assert not link.last_record.valid and "POSCTL" in link.last_record.reason


@pytest.mark.sitl
def test_no_vehicle_is_a_link_error():
    link = open_link("udpout://127.0.0.1:9", backend="mavsdk")
    try:
        with pytest.raises(LinkError, match="no vehicle heartbeat"):
            link.connect(timeout_s=0.3)
    finally:
        link.close()


@pytest.mark.sitl
def test_lossy_stream(mock_factory):
    """--loss 0.1, stream: lost replies are resolved by clock probes (no doubled steps) and
    lost reports asked for again, so the trial comes out whole and right (or invalid with a
    reason, never wrong)."""
    mock = mock_factory("--lockstep", "--loss", "0.1", "--seed", "7")
    link = open_link(mock.url_for_mavsdk, backend="mavsdk", transport="stream", lockstep=True)
    u = 10 * np.sin(np.arange(60) * 2 * np.pi / 40)
    try:
        link.connect(timeout_s=10)
        link.rest_at(0.0, 1e-6, 20, 10.0)
        rec = link.fly_trial(u, 0.1)
    finally:
        link.close()
    assert rec.valid or rec.reason
    held = ~np.isnan(rec.heading_deg)
    assert held.sum() > 0
    np.testing.assert_allclose(
        rec.heading_deg[held], expected_heading(u, 0.0)[held], rtol=0, atol=F32_DEG
    )
