"""`sitl-mock --autopilot ardupilot` over UDP, driven with plain pymavlink: identity, GUIDED,
arming refusals, NAV_TAKEOFF, position setpoints, the old (0, 0, 0) setpoint, no failsafe on a
lost stream, telemetry stamps, rates slowed during a mission upload, seq 0 = home.
Facts and sources: docs/autopilots.md."""

import math

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from .client import Client, download_mission, upload_mission

pytestmark = pytest.mark.sitl

STABILIZE, GUIDED, RTL = 0, 4, 6
ATT, LPOS, ESS = 30, 32, 245
HOVER = (0.0, 0.0, -5.0)


def setpoint(c, pos=HOVER, yaw_rad=0.0, mask=0x9F8):
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, mask, *pos, 0, 0, 0, 0, 0, 0, yaw_rad, 0)


def timesync(c, n):
    for _ in range(n):
        c.mav.timesync_send(0, 1)


def command_texts(c, cmd, *params):
    c.mav.command_long_send(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
    msgs = c.sync()
    ack = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == cmd]
    return ack[-1].result, [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def airborne(c, alt_m=5.0):
    for mid, us in ((ATT, 20000), (LPOS, 20000), (ESS, 100000)):
        assert c.command(511, mid, us).result == 0
    assert c.command(176, 1, GUIDED).result == 0
    assert c.command(400, 1).result == 0
    assert c.command(22, 0, 0, 0, 0, 0, 0, alt_m).result == 0
    timesync(c, 80)
    return c.sync()


@pytest.fixture
def ardupilot(mock_factory):
    mock = mock_factory("--autopilot", "ardupilot", "--lockstep")
    c = Client(mock.port)
    assert c.hello() is not None
    yield mock, c
    c.close()


def test_identity_arming_and_takeoff_rules(ardupilot):
    mock, c = ardupilot
    hb = c.recv("HEARTBEAT")
    assert (hb.autopilot, hb.type, hb.custom_mode) == (3, 2, STABILIZE)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert c.command(176, 1, RTL).result == 0
    result, said = command_texts(c, 400, 1)
    assert result == mavlink.MAV_RESULT_FAILED and "Arm: Mode not armable" in said
    assert c.command(176, 1, GUIDED).result == 0
    assert c.recv("HEARTBEAT", cond=lambda m: m.custom_mode == GUIDED) is not None
    assert c.command(22, 0, 0, 0, 0, 0, 0, 5).result == mavlink.MAV_RESULT_FAILED  # disarmed
    assert c.command(400, 1).result == 0
    for _ in range(30):  # GUIDED on the ground: a setpoint above does not take off
        setpoint(c)
    assert c.command(512, ESS).result == 0
    assert c.recv("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_guided_takeoff_hover_hold_while_yawing(ardupilot):
    mock, c = ardupilot
    msgs = airborne(c)
    states = [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert mavlink.MAV_LANDED_STATE_TAKEOFF in states and states[-1] == 2  # IN_AIR
    for k in range(150):
        setpoint(c, HOVER, math.radians(15.0 * math.sin(k * 0.1)))
    msgs = c.sync()
    lpos = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(lpos) > 600
    assert max(math.dist((m.x, m.y, m.z), HOVER) for m in lpos) < 0.5
    att = [m for m in msgs if m.get_type() == "ATTITUDE"]
    # millis() at send, on a 400 Hz loop tick of the simulated clock (lockstep)
    assert all(m.time_boot_ms * 1000 % 2500 < 1000 for m in att)
    assert max(abs(math.degrees(m.yaw)) for m in att) > 8.0


def test_old_setpoint_flies_the_vehicle_to_the_origin(ardupilot):
    mock, c = ardupilot
    airborne(c)
    away = (6.0, -4.0, -5.0)
    for _ in range(150):
        setpoint(c, away)
    for _ in range(100):
        setpoint(c, (0.0, 0.0, 0.0), math.radians(30.0))
    lpos = [m for m in c.sync() if m.get_type() == "LOCAL_POSITION_NED"]
    assert max(math.dist((m.x, m.y, m.z), away) for m in lpos) > 6.0
    last = lpos[-1]
    assert math.dist((last.x, last.y, last.z), (0, 0, 0)) < 1.0


def test_no_failsafe_when_the_stream_stops(ardupilot):
    mock, c = ardupilot
    airborne(c)
    for _ in range(10):
        setpoint(c, HOVER, math.radians(40.0))
    timesync(c, 60)  # 6 s, past GUID_TIMEOUT: position held, still GUIDED
    msgs = c.sync()
    lpos = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert max(math.dist((m.x, m.y, m.z), HOVER) for m in lpos) < 0.5
    assert c.command(512, 0).result == 0
    assert c.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1).custom_mode == GUIDED
    assert mock.stop()["guided_yaw_timeouts"] == 1


def test_rates_obeyed_and_slowed_four_times_during_a_mission_upload(ardupilot):
    mock, c = ardupilot
    assert c.command(511, ATT, 50000).result == 0  # 20 Hz
    timesync(c, 20)
    att = [m for m in c.sync() if m.get_type() == "ATTITUDE"]
    assert 38 <= len(att) <= 41
    c.mav.mission_count_send(1, 1, 5, 0)  # an upload in progress: waypoint_receiving
    assert c.recv("MISSION_REQUEST_INT").seq == 0
    timesync(c, 20)
    att = [m for m in c.sync() if m.get_type() == "ATTITUDE"]
    assert 9 <= len(att) <= 11


def test_300_waypoints_round_trip_with_home_at_seq_0(mock_factory):
    mock = mock_factory("--autopilot", "ardupilot")
    conn = mavutil.mavlink_connection(
        mock.url_for_pymavlink, source_system=255, source_component=190, dialect="common"
    )
    try:
        for _ in range(40):
            conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.25) is not None:
                break
        items = [(0, 0, 16, 1, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0)] + [
            (
                k,
                3,
                16,
                0,
                1,
                float(k % 5),
                0.0,
                0.0,
                0.0,
                -353632620 + 41 * k,
                1491652370 + 17 * k,
                float(10 + k % 20),
            )
            for k in range(1, 300)
        ]
        assert upload_mission(conn, items, timeout_s=0.2) == mavlink.MAV_MISSION_ACCEPTED
        back = download_mission(conn, timeout_s=0.2)
        assert len(back) == 300
        home = back[0]
        assert (home.command, home.frame, home.x, home.y) == (16, 0, -353632620, 1491652370)
        fields = (
            "seq",
            "frame",
            "command",
            "autocontinue",
            "param1",
            "param2",
            "param3",
            "param4",
            "x",
            "y",
            "z",
        )
        assert [tuple(getattr(m, f) for f in fields) for m in back[1:]] == [
            it[:3] + it[4:] for it in items[1:]
        ]
    finally:
        conn.close()


def test_mavsdk_accepts_ardupilot(mock_factory):
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    from .test_mavsdk import wait_for

    mock = mock_factory("--autopilot", "ardupilot", "--speedup", "5", "--initial-heading-deg", "10")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(mock.url_for_mavsdk)
        system = sdk.first_autopilot(5.0)
        assert system is not None and system.autopilot_type() == mavsdk.Autopilot.ARDUPILOT
        tel = Telemetry(system)
        assert wait_for(lambda: tel.flight_mode() == FlightMode.STABILIZED)
        assert wait_for(lambda: abs(tel.heading().heading_deg - 10.0) < 0.01)  # SR0_POSITION
        assert not tel.armed()
    finally:
        sdk.destroy()
