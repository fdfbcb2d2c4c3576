"""`sitl-mock --autopilot px4` over UDP, driven with plain pymavlink: identity, modes, arming,
takeoff, position setpoints by type_mask, the old (0, 0, 0) setpoint, telemetry stamps and
rates, the offboard-loss failsafe, missions. Facts and sources: docs/autopilots.md."""

import math

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from scipy.signal import lfilter

from sitl_mock.dynamics import DEFAULT_DEN, DEFAULT_NUM

from .client import Client, download_mission, upload_mission

pytestmark = pytest.mark.sitl

LOITER, OFFBOARD = 0x03040000, 0x00060000
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
HOVER = (0.0, 0.0, -5.0)
ATT, LPOS, ESS = 30, 32, 245


def setpoint(c, pos=HOVER, yaw_rad=0.0, mask=0x9F8):
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, mask, *pos, 0, 0, 0, 0, 0, 0, yaw_rad, 0)


def timesync(c, n):
    for _ in range(n):
        c.mav.timesync_send(0, 1)


def texts(msgs):
    return [
        "".join(m.text for m in msgs if m.get_type() == "STATUSTEXT" and m.id == i)
        for i in {m.id for m in msgs if m.get_type() == "STATUSTEXT"}
    ]


def command_texts(c, cmd, *params):
    """Send a command; (its COMMAND_ACK result, the STATUSTEXTs that came with it)."""
    c.mav.command_long_send(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
    msgs = c.sync()
    ack = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == cmd]
    return ack[-1].result, texts(msgs)


def airborne(c, pos=HOVER, steps=120):
    """Streams, OFFBOARD, arm, fly to ``pos``; returns everything received meanwhile."""
    for mid, us in ((ATT, 20000), (LPOS, 20000), (ESS, 100000)):
        assert c.command(511, mid, us).result == 0
    for _ in range(3):
        setpoint(c, pos)
    assert c.command(176, 1, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(400, 1).result == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(steps):
        setpoint(c, pos)
    return c.sync()


@pytest.fixture
def px4(mock_factory):
    mock = mock_factory("--autopilot", "px4", "--lockstep")
    c = Client(mock.port)
    assert c.hello() is not None
    yield mock, c
    c.close()


def test_identity_modes_and_refusals(px4):
    mock, c = px4
    hb = c.recv("HEARTBEAT")
    assert (hb.autopilot, hb.type, hb.custom_mode, hb.system_status) == (12, 2, LOITER, 3)
    assert c.command(512, 148).result == 0
    assert c.recv("AUTOPILOT_VERSION").capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    result, said = command_texts(c, 176, 1, 6, 0)
    assert result == TEMPORARILY_REJECTED  # no offboard signal yet
    assert "Switching to Offboard is currently not available" in said
    assert c.command(176, 1, 3, 0).result == TEMPORARILY_REJECTED  # POSCTL: needs RC
    setpoint(c)
    assert c.command(176, 1, 6, 0).result == 0
    assert c.recv("HEARTBEAT", cond=lambda m: m.custom_mode == OFFBOARD) is not None
    timesync(c, 12)  # the signal is gone: disarmed, so no failsafe, but no arming either
    result, said = command_texts(c, 400, 1)
    assert result == TEMPORARILY_REJECTED
    assert "Arming denied: Resolve system health failures first" in said


def test_offboard_takeoff_hover_hold_while_yawing_and_heading_is_pz(px4):
    mock, c = px4
    msgs = airborne(c)
    ess = [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert ess[-1] == mavlink.MAV_LANDED_STATE_IN_AIR
    last = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert abs(last.z - HOVER[2]) < 0.1
    u = 20.0 * np.sin(np.arange(150) * 0.1 * 2 * np.pi * 0.2)
    for yaw in u:
        setpoint(c, HOVER, math.radians(yaw))
    msgs = c.sync()
    lpos = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(lpos) > 600  # 50 Hz over 15 s
    worst = max(math.dist((m.x, m.y, m.z), HOVER) for m in lpos)
    assert worst < 0.5, worst
    att = [m for m in msgs if m.get_type() == "ATTITUDE"]
    # lockstep is a simulator-stepped clock: stamps on PX4 SITL's 4 ms sensor step
    assert att and all(m.time_boot_ms % 4 == 0 for m in att)
    assert max(abs(math.degrees(m.yaw)) for m in att) > 8.0  # it does yaw
    mock.stop()
    trace = mock.trace()
    targets = np.array([row[2] for row in trace])
    np.testing.assert_allclose(targets[-150:], u, atol=1e-4)  # one plant sample per setpoint
    start = len(trace) - 150
    y = np.array([row[3] for row in trace])
    expected = lfilter(DEFAULT_NUM, DEFAULT_DEN, targets[start:])  # from rest at 0 deg
    np.testing.assert_allclose(y[start:], expected, rtol=0, atol=1e-6)


def test_old_setpoint_flies_the_vehicle_to_the_origin(px4):
    """type_mask 0x9F8 with x = y = z = 0 is a position setpoint: the vehicle leaves its hover
    point for the EKF origin at ground height. The mock would have caught the old bug."""
    mock, c = px4
    away = (6.0, -4.0, -5.0)
    airborne(c, away, steps=200)
    for _ in range(100):
        setpoint(c, (0.0, 0.0, 0.0), math.radians(30.0))
    lpos = [m for m in c.sync() if m.get_type() == "LOCAL_POSITION_NED"]
    first, last = lpos[0], lpos[-1]
    assert math.dist((first.x, first.y, first.z), away) < 0.5
    assert math.dist((last.x, last.y, last.z), (0, 0, 0)) < 1.0  # flown to the origin


def test_nav_takeoff_climbs_to_mis_takeoff_alt_then_holds(px4):
    mock, c = px4
    assert c.command(511, ESS, 100000).result == 0
    assert c.command(400, 1).result == 0
    assert c.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == 0
    timesync(c, 80)
    states = [m.landed_state for m in c.sync() if m.get_type() == "EXTENDED_SYS_STATE"]
    assert states[0] == mavlink.MAV_LANDED_STATE_TAKEOFF and states[-1] == 2  # then IN_AIR
    assert c.command(512, LPOS).result == 0
    assert abs(c.recv("LOCAL_POSITION_NED").z + 2.5) < 0.15  # MIS_TAKEOFF_ALT
    timesync(c, 1)
    assert c.command(512, 0).result == 0
    assert c.recv("HEARTBEAT").custom_mode == LOITER  # takeoff done: Hold
    assert c.command(512, ESS).result == 0
    assert c.recv("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_IN_AIR


def test_offboard_loss_failsafe_after_com_of_loss_t(px4):
    mock, c = px4
    airborne(c)
    timesync(c, 9)  # 0.9 s of vehicle time without a setpoint
    assert c.command(512, 0).result == 0
    assert c.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1).custom_mode == OFFBOARD
    timesync(c, 3)
    assert c.command(512, 0).result == 0
    assert c.recv("HEARTBEAT").custom_mode == LOITER  # COM_OBL_RC_ACT 0 without RC: Hold
    timesync(c, 30)
    lpos = [m for m in c.sync() if m.get_type() == "LOCAL_POSITION_NED"]
    assert max(math.dist((m.x, m.y, m.z), HOVER) for m in lpos) < 0.5  # holds where it was
    assert mock.stop()["offboard_losses"] == 1


def test_default_rates_and_set_message_interval(px4):
    mock, c = px4
    timesync(c, 20)  # 2 s of vehicle time at the default 15 Hz
    att = [m for m in c.sync() if m.get_type() == "ATTITUDE"]
    assert 28 <= len(att) <= 32
    assert all(m.time_boot_ms % 4 == 0 for m in att)  # the SITL sensor step (lockstep)
    assert c.command(511, ATT, 10000).result == 0
    timesync(c, 20)
    att = [m for m in c.sync() if m.get_type() == "ATTITUDE"]
    assert 195 <= len(att) <= 201  # 100 Hz, asked for (the estimator runs at 250 Hz)
    assert c.command(511, ATT, -1).result == 0
    timesync(c, 10)
    assert not [m for m in c.sync() if m.get_type() == "ATTITUDE"]
    assert c.command(511, 31337, 10000).result == mavlink.MAV_RESULT_FAILED


def test_auto_disarm_before_takeoff(px4):
    mock, c = px4
    assert c.command(400, 1).result == 0
    timesync(c, 99)
    assert c.command(512, 0).result == 0
    assert c.recv("HEARTBEAT").base_mode & 128
    timesync(c, 3)  # COM_DISARM_PRFLT 10 s
    assert c.command(512, 0).result == 0
    assert not c.recv("HEARTBEAT").base_mode & 128


def waypoints(n):
    return [
        (
            k,
            6,
            16,
            int(k == 0),
            1,
            0.0,
            1.0,
            0.0,
            0.0,
            473977420 + 37 * k,
            85455940 - 23 * k,
            float(10 + k % 20),
        )
        for k in range(n)
    ]


def test_300_waypoints_round_trip_with_pymavlink_and_condition_yaw_refused(mock_factory):
    mock = mock_factory("--autopilot", "px4")
    conn = mavutil.mavlink_connection(
        mock.url_for_pymavlink, source_system=255, source_component=190, dialect="common"
    )
    try:
        for _ in range(40):
            conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.25) is not None:
                break
        items = waypoints(300)
        assert upload_mission(conn, items, timeout_s=0.2) == mavlink.MAV_MISSION_ACCEPTED
        back = download_mission(conn, timeout_s=0.2)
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
        assert [tuple(getattr(m, f) for f in fields) for m in back] == [
            it[:3] + it[4:] for it in items
        ]
        yaw_item = [(0, 2, 115, 1, 1, 30.0, 0.0, 0.0, 0.0, 0, 0, 0.0)]
        assert upload_mission(conn, yaw_item, timeout_s=0.2) == mavlink.MAV_MISSION_UNSUPPORTED
    finally:
        conn.close()


def test_mavsdk_accepts_px4_telemetry_offboard_and_mission_raw(mock_factory):
    """The real MAVSDK: connects as to PX4, reads telemetry, flies offboard (MAVSDK's
    PositionNedYaw is a position setpoint), and round-trips 300 waypoints with MissionRaw."""
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission_raw import MissionItem, MissionRaw
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    from .test_mavsdk import wait_for

    mock = mock_factory("--autopilot", "px4", "--speedup", "5")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(mock.url_for_mavsdk)
        system = sdk.first_autopilot(5.0)
        assert system is not None and system.autopilot_type() == mavsdk.Autopilot.PX4
        tel = Telemetry(system)
        assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD)
        items = [
            MissionItem(
                k,
                6,
                16,
                int(k == 0),
                1,
                0.0,
                1.0,
                0.0,
                0.0,
                473977420 + 37 * k,
                85455940 - 23 * k,
                float(10 + k % 20),
                0,
            )
            for k in range(300)
        ]
        mr = MissionRaw(system)
        mr.upload_mission(items)
        back = mr.download_mission()
        key = ("seq", "frame", "command", "param1", "param2", "param3", "param4", "x", "y", "z")
        assert [tuple(getattr(b, f) for f in key) for b in back] == [
            tuple(getattr(a, f) for f in key) for a in items
        ]
        off = Offboard(system)
        off.set_position_ned(PositionNedYaw(0.0, 0.0, -4.0, 30.0))
        off.start()
        Action(system).arm()
        assert wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD)
        assert wait_for(lambda: tel.position_velocity_ned().position.down_m < -3.5, 10.0)
        assert wait_for(lambda: tel.attitude_euler().yaw_deg > 25.0, 10.0)
        off.stop()
        assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD)
    finally:
        sdk.destroy()


def test_yaw_rate_limit_on_top_of_pz(px4):
    """MC_YAWRATE_MAX set to 10 deg/s: a 60 deg yaw step turns at no more than that."""
    mock, c = px4
    c.mav.param_set_send(1, 1, b"MC_YAWRATE_MAX", 10.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.recv("PARAM_VALUE", cond=lambda m: m.param_id == "MC_YAWRATE_MAX").param_value == 10
    airborne(c)
    for _ in range(80):
        setpoint(c, HOVER, math.radians(60.0))
    att = [m for m in c.sync() if m.get_type() == "ATTITUDE"]
    rates = [
        math.degrees(b.yaw - a.yaw) / ((b.time_boot_ms - a.time_boot_ms) / 1000.0)
        for a, b in zip(att, att[1:], strict=False)
    ]
    assert max(rates) <= 10.0 * 1.05  # ms truncation of the stamps
    assert max(rates) > 9.0 and math.degrees(att[-1].yaw) > 55.0  # it did turn, at the limit
