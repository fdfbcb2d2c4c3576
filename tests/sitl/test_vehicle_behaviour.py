"""What a ground station relies on besides the heading: modes, commands, services, clocks and
the scripted faults."""

import math
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from .client import Client, upload_mission

pytestmark = pytest.mark.sitl

LOITER, OFFBOARD_MODE, POSCTL, MISSION = 0x03040000, 0x00060000, 0x00030000, 0x04040000


def setpoint(c, yaw_deg=0.0, type_mask=0x9F8):
    c.mav.set_position_target_local_ned_send(
        0, 1, 1, 1, type_mask, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.radians(yaw_deg), 0
    )


def test_heartbeat_modes_arming_and_offboard_rule(mock_factory):
    mock = mock_factory("--lockstep", "--offboard-timeout-s", "0.3")
    with Client(mock.port) as c:
        hb = c.hello()
        assert (hb.type, hb.autopilot, hb.custom_mode) == (2, 12, LOITER)
        assert hb.base_mode & 1 and not hb.base_mode & 128 and hb.system_status == 3
        assert c.command(176, 1, 6, 0).result == mavlink.MAV_RESULT_DENIED  # no setpoint yet
        assert c.command(176, 1, 4, 4).result == mavlink.MAV_RESULT_DENIED  # no mission
        assert c.command(176, 1, 7, 0).result == mavlink.MAV_RESULT_UNSUPPORTED
        assert c.command(400, 1).result == mavlink.MAV_RESULT_ACCEPTED
        hb = c.recv("HEARTBEAT", cond=lambda m: m.base_mode & 128)
        assert hb.system_status == 4
        # the HEARTBEAT REQUEST_MESSAGE asks for is the one of now, as PX4 sends it
        # (docs/autopilots.md): armed and active, not a fixed STANDBY
        c.drain()
        assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 0).result == mavlink.MAV_RESULT_ACCEPTED
        hb = c.recv("HEARTBEAT")
        assert hb.base_mode & 128 and hb.system_status == 4 and hb.custom_mode == LOITER
        setpoint(c, 10.0)
        assert c.command(176, 129, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
        assert c.recv("HEARTBEAT", cond=lambda m: m.custom_mode == OFFBOARD_MODE) is not None
        # setpoints stop: in lockstep the vehicle clock stops with them, and the offboard
        # timeout counts vehicle time, so OFFBOARD holds through wall seconds of silence
        time.sleep(0.6)
        c.drain()
        assert c.recv("HEARTBEAT").custom_mode == OFFBOARD_MODE
        assert c.command(176, 1, 3, 0).result == mavlink.MAV_RESULT_ACCEPTED
        assert c.recv("HEARTBEAT", cond=lambda m: m.custom_mode == POSCTL) is not None
        # ignore-yaw bit: the step happens, the setpoint does not change
        c.command(176, 1, 4, 3)
        setpoint(c, 50.0, type_mask=0x9F8 | 1024)
        pt = c.recv("POSITION_TARGET_LOCAL_NED")
        assert pt is not None and abs(math.degrees(pt.yaw)) < 1e-5
    stats = mock.stop()
    assert stats.get("offboard_timeouts", 0) == 0 and stats["arms"] == 1


def test_a_refused_command_sent_again_is_judged_afresh(mock_factory):
    """Only accepted commands are de-duplicated: OFFBOARD denied for want of setpoints, then
    the same command (same params, within the 1 s window) once a setpoint arrived, runs and is
    accepted (replaying the stored DENIED kept a ground station out of OFFBOARD for good)."""
    mock = mock_factory("--lockstep")
    with Client(mock.port) as c:
        c.hello()
        assert c.command(400, 1).result == mavlink.MAV_RESULT_ACCEPTED
        assert c.command(176, 129, 6, 0).result == mavlink.MAV_RESULT_DENIED
        setpoint(c, 10.0)
        assert c.command(176, 129, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
        assert c.recv("HEARTBEAT", cond=lambda m: m.custom_mode == OFFBOARD_MODE) is not None
    stats = mock.stop()
    assert stats.get("commands_deduplicated", 0) == 0


def test_commands_dedup_unsupported_and_requests(mock):
    with Client(mock.port) as c:
        c.hello()
        for _ in range(3):  # MAVSDK-style retransmits: same command, same params, confirmation 0
            c.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        acks = [c.recv("COMMAND_ACK") for _ in range(3)]
        assert all(a is not None and a.result == 0 and a.command == 400 for a in acks)
        assert (acks[0].target_system, acks[0].target_component) == (255, 190)
        assert c.command(31337).result == mavlink.MAV_RESULT_UNSUPPORTED
        assert c.command(520, 1).result == 0 and c.recv("AUTOPILOT_VERSION").capabilities & 4
        assert c.command(410).result == 0 and c.recv("HOME_POSITION") is not None
        assert c.command(512, 242).result == 0 and c.recv("HOME_POSITION") is not None
        assert c.command(512, 9999).result == mavlink.MAV_RESULT_UNSUPPORTED
        assert c.command(512, 30, 10**6).result == mavlink.MAV_RESULT_DENIED  # no such step
        assert c.command(511, 33, 20_000).result == 0  # GLOBAL_POSITION_INT at 50 Hz
        t = time.monotonic()
        gpis = [c.recv("GLOBAL_POSITION_INT") for _ in range(20)]
        assert all(gpis) and time.monotonic() - t < 1.5
        c.mav.command_int_send(1, 1, 0, 300, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        assert (
            c.recv("COMMAND_ACK", cond=lambda m: m.command == 300).result
            == mavlink.MAV_RESULT_DENIED
        )
        c.mav.timesync_send(0, 123456)
        ts = c.recv("TIMESYNC")
        assert ts.ts1 == 123456 and ts.tc1 > 0
        c.mav.param_request_list_send(1, 1)
        params = [c.recv("PARAM_VALUE") for _ in range(3)]
        assert all(params) and params[0].param_count == 3
    stats = mock.stop()
    assert stats["arms"] == 1 and stats["commands_deduplicated"] == 2


def test_realtime_clock_and_latency(mock_factory):
    mock = mock_factory("--speedup", "4", "--latency-ms", "60")
    with Client(mock.port) as c:
        c.hello()
        t = time.monotonic()
        c.mav.ping_send(5, 0, 0, 0)
        assert c.recv("PING", cond=lambda m: m.time_usec == 5) is not None
        assert time.monotonic() - t >= 0.055
        # vehicle seconds per wall second over about 1 s, between two fresh ATTITUDE reports:
        # a report read late (this process or the mock descheduled on a loaded machine) moves
        # one measure, never all of them, so one of 5 must be in (3, 5); a clock at another
        # rate fails them all
        rates = []
        for _ in range(5):
            c.drain()
            first = c.recv("ATTITUDE")
            t = time.monotonic()
            time.sleep(1.0)
            c.drain()
            last = c.recv("ATTITUDE")
            rates.append((last.time_boot_ms - first.time_boot_ms) / 1000.0 / (time.monotonic() - t))
            if 3.0 < rates[-1] < 5.0:
                break
        assert 3.0 < rates[-1] < 5.0, rates
    mock.stop()


def test_takeover_and_outage(mock_factory):
    # an outage of 3 wall seconds: its silence is checked within its first 0.5 s, so only a
    # process held off a core for 2.5 s could see it end before the check
    mock = mock_factory("--lockstep", "--takeover-at-s", "1.0", "--outage", "2.0,3.0")
    with Client(mock.port) as c:
        c.hello()
        setpoint(c, 5.0)
        c.recv("ATTITUDE")
        assert c.command(176, 1, 6, 0).result == 0
        for _ in range(9):
            setpoint(c, 5.0)
            c.recv("ATTITUDE")
        hb = c.recv("HEARTBEAT", cond=lambda m: m.custom_mode != OFFBOARD_MODE)
        assert hb.custom_mode == POSCTL  # the pilot took over at vehicle time 1.0 s
        for _ in range(10):
            setpoint(c, 5.0)
            att = c.recv("ATTITUDE")
        assert att.time_boot_ms == 2000
        # the vehicle clock reached 2.0 s: now nothing gets through either way for 3 s
        time.sleep(0.05)
        c.drain()
        setpoint(c, 5.0)
        assert c.recv(None, timeout=0.4) is None
        time.sleep(0.3)
        assert c.hello() is not None  # and back afterwards
    stats = mock.stop()
    assert stats["takeovers"] == 1 and stats["outages"] == 1
    assert stats["rx_dropped_outage"] >= 1 and stats["tx_dropped_outage"] >= 1


def test_lost_step_telemetry_can_be_requested_again(mock_factory):
    """Extension for lossy links (docs/sitl-mock.md): REQUEST_MESSAGE(id, time_boot_ms) re-sends
    a past step's ATTITUDE / POSITION_TARGET_LOCAL_NED / ilc_seq exactly. Under --loss 0.25 a
    client recovers every sample of a playback."""
    mock = mock_factory("--lockstep", "--loss", "0.25", "--seed", "2", "--noise-std", "0.1")
    n = 40
    items = [(k, 2, 115, 0, 1, 0.0, 0.0, 0.0, 0.0, (k % 30) * 10**7, 0, 0.0) for k in range(n)]
    with Client(mock.port) as c:
        assert c.hello(timeout=10) is not None
        assert upload_mission(c, items, timeout_s=0.03) == mavlink.MAV_MISSION_ACCEPTED
        for _ in range(20):
            ack = c.command(300, timeout=0.2)
            if ack is not None:
                break
        assert ack.result == 0
        time.sleep(0.3)
        got = {}
        seq = {}
        for m in c.drain():
            if m.get_type() == "ATTITUDE":
                got[m.time_boot_ms] = m.yaw
            elif m.get_type() == "NAMED_VALUE_INT":
                seq[m.value] = m.time_boot_ms
        assert len(seq) < n  # the link did lose some
        t0 = min(t - 100 * k for k, t in seq.items())
        wanted = [t0 + 100 * k for k in range(n)]
        for t in wanted:
            for _ in range(30):
                if t in got:
                    break
                c.mav.command_long_send(1, 1, 512, 0, 30, t, 0, 0, 0, 0, 0)
                m = c.recv("ATTITUDE", timeout=0.05, cond=lambda m, t=t: m.time_boot_ms == t)
                if m is not None:
                    got[t] = m.yaw
    mock.stop()
    assert all(t in got for t in wanted)
    trace = {row[0]: row for row in mock.trace()}
    for t in wanted:  # exactly what the step reported
        assert abs(math.degrees(got[t]) - ((trace[t][4] + 180) % 360 - 180)) < 2e-5


def test_helper_reports_a_mock_that_does_not_start():
    from .mockproc import start_mock

    with pytest.raises(RuntimeError, match="--loss"):
        start_mock("--loss", "2")


def test_sigterm_prints_and_writes_the_counters(mock_factory):
    mock = mock_factory("--lockstep")
    with Client(mock.port) as c:
        c.hello()
    stats = mock.stop()
    assert mock.proc.returncode == 0
    assert stats["rx_messages"] >= 1 and "wall_time_s" in stats
    assert "sitl-mock: stats {" in mock.stderr_text()


def test_realtime_playback_one_item_per_sample(mock_factory):
    """Real time at --speedup 10: a 30-item playback takes ~0.3 wall s, one item per 100 ms of
    vehicle clock; DO_SET_MODE AUTO.MISSION while armed starts it too."""
    mock = mock_factory("--speedup", "10")
    items = [(k, 2, 115, 0, 1, 0.0, 0.0, 0.0, 0.0, -k * 10**7, 0, 0.0) for k in range(30)]
    with Client(mock.port) as c:
        c.hello()
        assert upload_mission(c, items) == mavlink.MAV_MISSION_ACCEPTED
        assert c.command(400, 1).result == 0
        t = time.monotonic()
        assert c.command(176, 129, 4, 4).result == 0
        seq = {}
        while True:
            m = c.recv(("NAMED_VALUE_INT", "MISSION_ITEM_REACHED"), timeout=2.0)
            assert m is not None
            if m.get_type() == "MISSION_ITEM_REACHED":
                break
            seq[m.value] = m.time_boot_ms
        wall = time.monotonic() - t
    mock.stop()
    assert sorted(seq) == list(range(30))
    assert all(seq[k] - seq[0] == 100 * k for k in seq)
    assert 0.25 < wall < 0.8
    rows = [r for r in mock.trace() if r[1] >= 0]
    assert [round(r[2], 9) for r in rows] == [-float(k) for k in range(30)]
