"""The px4 / ardupilot personalities driven directly (no sockets): setpoint semantics by
type_mask, mission storage as each firmware re-encodes it, parameter encodings, timers.
Facts and sources: docs/autopilots.md."""

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.ardupilot import AP_MODES
from sitl_mock.autopilot import ON_GROUND
from sitl_mock.config import MockConfig
from sitl_mock.personalities import PERSONALITIES
from sitl_mock.px4 import PX4_MODES

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


class Harness:
    def __init__(self, name, **cfg):
        self.out = []
        self.cfg = MockConfig(autopilot=name, lockstep=True, **cfg)
        self.ap = PERSONALITIES[name](self.cfg, self.out.append, 0.0)

    def send(self, msg):
        decoded = GCS.decode(bytearray(msg.pack(GCS)))
        self.ap.handle(decoded, 0.0)

    def command(self, cmd, *p):
        p = list(p) + [0.0] * (7 - len(p))
        self.out.clear()
        self.send(GCS.command_long_encode(1, 1, cmd, 0, *p))
        return next(m for m in self.out if m.get_type() == "COMMAND_ACK").result

    def texts(self):
        """STATUSTEXTs, chunks (same id) joined."""
        out, chunks = [], {}
        for m in self.out:
            if m.get_type() != "STATUSTEXT":
                continue
            if m.id == 0:
                out.append(m.text)
            else:
                chunks.setdefault(m.id, []).append(m.text)
        return out + ["".join(c) for c in chunks.values()]

    def setpoint(self, mask=0x9F8, x=0.0, y=0.0, z=0.0, yaw=0.0, frame=1):
        self.send(
            GCS.set_position_target_local_ned_encode(
                0, 1, 1, frame, mask, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0
            )
        )

    def timesync(self, n=1):
        for _ in range(n):
            self.send(GCS.timesync_encode(0, 1))


def px4_hovering(z=-5.0):
    h = Harness("px4")
    for _ in range(3):
        h.setpoint(z=z)
    assert h.command(176, 1, 6, 0) == 0
    assert h.command(400, 1) == 0
    for _ in range(100):
        h.setpoint(z=z)
    assert h.ap.flying and abs(h.ap.loop.position[2] - z) < 0.05
    return h


def test_px4_old_setpoint_is_a_position_at_the_origin_and_yaw_only_is_invalid():
    h = px4_hovering()
    h.setpoint(mask=0x9F8 | 0x7 | 0x400, yaw=1.0)  # nothing but (ignored) yaw: invalid
    assert "SET_POSITION_TARGET_LOCAL_NED invalid" in h.texts()
    h.setpoint(mask=0x9F8, x=0.0, y=0.0, z=0.0, yaw=0.3)  # the old ground-station setpoint
    assert h.ap.sp_position == [0.0, 0.0, 0.0]
    for _ in range(150):
        h.setpoint(mask=0x9F8, yaw=0.3)
    assert not h.ap.flying and h.ap.landed_state() == ON_GROUND  # flew down to the ground
    h.setpoint(mask=0x9F8, z=-5.0, frame=mavlink.MAV_FRAME_BODY_OFFSET_NED)
    assert any("coordinate frame 9 unsupported" in t for t in h.texts())


def test_px4_setpoints_outside_offboard_are_proof_of_life_only():
    h = Harness("px4")
    h.setpoint(z=-5.0)
    assert h.ap.sp_position is None and h.ap.offboard_signal()
    h.timesync(11)  # 1.1 s without a setpoint
    assert not h.ap.offboard_signal()
    assert h.command(176, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not available" in h.texts()


def test_px4_yaw_discarded_until_airborne():
    h = Harness("px4", initial_heading_deg=10.0)
    h.setpoint(z=0.0, yaw=1.0)
    assert h.command(176, 1, 6, 0) == 0 and h.command(400, 1) == 0
    for _ in range(30):  # armed, OFFBOARD, z not above the vehicle: no takeoff, no yaw
        h.setpoint(z=0.0, yaw=1.0)
    assert not h.ap.flying and h.ap.path.heading_deg == 10.0


def test_px4_preflight_auto_disarm_and_offboard_loss_failsafe():
    h = Harness("px4")
    assert h.command(400, 1) == 0
    h.timesync(99)
    assert h.ap.armed
    h.timesync(2)  # COM_DISARM_PRFLT = 10 s
    assert not h.ap.armed
    h = px4_hovering()
    h.timesync(9)
    assert h.ap.mode == PX4_MODES["OFFBOARD"]
    h.timesync(2)
    assert h.ap.mode == PX4_MODES["AUTO.LOITER"]  # COM_OBL_RC_ACT 0 needs RC: falls to Hold


def test_px4_arming_refused_in_offboard_without_a_signal():
    h = Harness("px4")
    h.setpoint(z=-5.0)
    assert h.command(176, 1, 6, 0) == 0
    h.timesync(12)  # disarmed: the failsafe does nothing, the mode stays
    assert h.ap.mode == PX4_MODES["OFFBOARD"]
    assert h.command(400, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Arming denied: Resolve system health failures first" in h.texts()


def mission_item(seq, cmd, frame, p=(0.0, 0.0, 0.0, 0.0), x=0, y=0, z=0.0):
    return GCS.mission_item_int_encode(1, 1, seq, frame, cmd, int(seq == 0), 1, *p, x, y, z)


def upload(h, items):
    h.out.clear()
    h.send(GCS.mission_count_encode(1, 1, len(items)))
    for it in items:
        h.send(it)
    return [m for m in h.out if m.get_type() == "MISSION_ACK"][-1].type


def download(h, seq):
    h.out.clear()
    h.send(GCS.mission_request_int_encode(1, 1, seq))
    return next(m for m in h.out if m.get_type() == "MISSION_ITEM_INT")


def test_px4_mission_refuses_condition_yaw_and_reencodes_waypoints():
    h = Harness("px4")
    yaw_item = mission_item(0, 115, mavlink.MAV_FRAME_MISSION, (30.0, 0, 0, 0))
    assert upload(h, [yaw_item]) == mavlink.MAV_MISSION_UNSUPPORTED
    wp = mission_item(0, 16, 6, (2.0, 1.5, 7.0, -90.0), 473977420, 85455940, 10.0)
    assert upload(h, [wp]) == mavlink.MAV_MISSION_ACCEPTED
    back = download(h, 0)
    assert (back.command, back.frame, back.x, back.y, back.z) == (16, 6, 473977420, 85455940, 10.0)
    assert (back.param1, back.param2, back.param3) == (2.0, 1.5, 0.0)  # param3 is not kept
    assert back.param4 == pytest.approx(270.0, abs=1e-4)  # yaw through wrap_2pi


def test_ardupilot_seq0_is_home_and_frames_come_back_non_int():
    h = Harness("ardupilot")
    h.send(GCS.mission_request_list_encode(1, 1))
    assert next(m for m in h.out if m.get_type() == "MISSION_COUNT").count == 1
    items = [mission_item(0, 16, 0, z=0.0)] + [
        mission_item(k, 16, 6, (3.0, 0, 0, 0), 10 * k, -10 * k, 20.0) for k in range(1, 4)
    ]
    assert upload(h, items) == mavlink.MAV_MISSION_ACCEPTED
    home = download(h, 0)
    assert (home.x, home.y, home.frame) == (h.ap.home[0], h.ap.home[1], 0)
    back = download(h, 2)
    assert (back.frame, back.x, back.y, back.z, back.param1) == (3, 20, -20, 20.0, 3.0)
    yaw = mission_item(1, 115, mavlink.MAV_FRAME_MISSION, (30.0, 10.0, 1.0, 0.0))
    assert upload(h, [items[0], yaw]) == mavlink.MAV_MISSION_ACCEPTED  # CONDITION_YAW is fine


def test_ardupilot_type_mask_groups_and_guided_only():
    h = Harness("ardupilot")
    h.setpoint(x=3.0)
    assert h.ap.sp_position is None  # not GUIDED: dropped
    assert h.command(176, 1, AP_MODES["GUIDED"]) == 0
    h.setpoint(mask=0x9F8 | 0x1, x=3.0, y=4.0, z=-2.0)  # one position bit: the group is ignored
    assert h.ap.stats["setpoints_invalid"] == 1 and h.ap.sp_position == [0.0, 0.0, 0.0]
    h.setpoint(mask=0x9F8, x=3.0, y=4.0, z=-2.0)
    assert h.ap.sp_position == [3.0, 4.0, -2.0]
    h.timesync(20)
    assert not h.ap.flying  # GUIDED on the ground: setpoints never take off


def test_ardupilot_takeoff_rules_and_arming_refusal():
    h = Harness("ardupilot")
    assert h.command(176, 1, AP_MODES["RTL"]) == 0
    assert h.command(400, 1) == mavlink.MAV_RESULT_FAILED
    assert "Arm: Mode not armable" in h.texts()
    assert h.command(176, 1, AP_MODES["GUIDED"]) == 0
    assert h.command(22, 0, 0, 0, 0, 0, 0, 5.0) == mavlink.MAV_RESULT_FAILED  # disarmed
    assert h.command(400, 1) == 0
    assert h.command(22, 0, 0, 0, 0, 0, 0, 5.0) == 0
    h.timesync(80)
    assert h.ap.flying and h.ap.loop.position[2] == pytest.approx(-5.0, abs=0.1)
    assert h.command(22, 0, 0, 0, 0, 0, 0, 8.0) == mavlink.MAV_RESULT_FAILED  # already flying


def test_parameter_encodings():
    px4 = Harness("px4")
    px4.out.clear()
    px4.send(GCS.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    pv = next(m for m in px4.out if m.get_type() == "PARAM_VALUE")
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0  # bytewise int32
    five = struct.unpack("<f", struct.pack("<i", 5))[0]
    px4.send(GCS.param_set_encode(1, 1, b"COM_OBL_RC_ACT", five, mavlink.MAV_PARAM_TYPE_INT32))
    assert px4.ap.param("COM_OBL_RC_ACT") == 5.0
    ap = Harness("ardupilot")
    ap.send(GCS.param_set_encode(1, 1, b"SR0_EXTRA1", 10.0, mavlink.MAV_PARAM_TYPE_INT16))
    assert ap.ap.streams[mavlink.MAVLINK_MSG_ID_ATTITUDE].interval_us == 100_000
    ap.send(GCS.param_set_encode(1, 1, b"ATC_SLEW_YAW", 1500.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert ap.ap.path.rate_limit_deg_s == 15.0
    assert math.isclose(Harness("px4", yaw_rate_limit_deg_s=0.0).ap.path.rate_limit_deg_s, 0.0)


def test_px4_protocol_version_frame():
    """PROTOCOL_VERSION (300) as PX4 sends it: version 200, min 100, max 203; a well-formed
    MAVLink 2 frame (pymavlink's dialect cannot decode it, so the frame is checked by hand)."""
    from pymavlink.generator.mavcrc import x25crc

    h = Harness("px4")
    assert h.command(519) == mavlink.MAV_RESULT_ACCEPTED
    msg = next(m for m in h.out if m.get_type() == "PROTOCOL_VERSION")
    frame = msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1))
    assert frame[0] == 0xFD and frame[7:10] == bytes((44, 1, 0))  # msgid 300, little endian
    plen = frame[1]
    payload = frame[10 : 10 + plen] + bytes(22 - plen)  # MAVLink 2 trims trailing zeros
    assert struct.unpack("<HHH", payload[:6]) == (200, 100, 203)
    crc = x25crc(frame[1 : 10 + plen])
    crc.accumulate(bytes((217,)))
    assert struct.unpack("<H", frame[10 + plen : 12 + plen])[0] == crc.crc
    assert Harness("ardupilot").command(519) == mavlink.MAV_RESULT_UNSUPPORTED


@pytest.mark.parametrize("name,rtl", [("px4", (1, 4, 5)), ("ardupilot", (1, AP_MODES["RTL"]))])
def test_rtl_returns_above_home_lands_and_disarms(name, rtl):
    h = px4_hovering() if name == "px4" else Harness("ardupilot")
    if name == "ardupilot":
        assert h.command(176, 1, AP_MODES["GUIDED"]) == 0 and h.command(400, 1) == 0
        assert h.command(22, 0, 0, 0, 0, 0, 0, 5.0) == 0
        h.timesync(60)
    h.setpoint(x=8.0, z=-5.0)
    for _ in range(80):
        h.setpoint(x=8.0, z=-5.0)
    assert h.ap.loop.position[0] == pytest.approx(8.0, abs=0.1)
    assert h.command(176, *rtl) == 0
    h.timesync(250)  # fly back at up to 5 m/s, descend at 0.7 m/s, touch down, disarm
    assert not h.ap.flying and not h.ap.armed
    assert math.hypot(h.ap.loop.position[0], h.ap.loop.position[1]) < 0.2


def test_lockstep_step_ms_and_timesync_answers():
    """--step-ms 20 with a 0.1 s plant: five stepping messages per P(z) sample; each TIMESYNC is
    answered with the vehicle time before its step (ns)."""
    h = Harness("px4", step_ms=20.0)
    h.timesync(10)
    answers = [m.tc1 for m in h.out if m.get_type() == "TIMESYNC"]
    assert answers == [k * 20_000_000 for k in range(10)]
    assert h.ap.t_us == 200_000 and h.ap.stats["plant_samples"] == 2  # at 0 and 100 ms


@pytest.mark.parametrize("lockstep", [True, False])
def test_px4_attitude_stamps_lattice_in_lockstep_off_grid_in_real_time(lockstep):
    """PX4 SITL publishes an attitude per 4 ms sensor step (IMU_INTEG_RATE 250). In lockstep
    the clock is the simulator's, counted from boot, so stamps sit on that lattice; in real
    time the vehicle booted at its own moment and no stamp falls on the 100 ms sample grid."""
    out = []
    cfg = MockConfig(autopilot="px4", lockstep=lockstep)
    ap = PERSONALITIES["px4"](cfg, out.append, 0.0)
    ap.streams[mavlink.MAVLINK_MSG_ID_ATTITUDE].interval_us = 4000  # every estimator output
    ap.advance_to(2_000_000)
    stamps = [m.time_boot_ms for m in out if m.get_type() == "ATTITUDE"]
    assert 480 <= len(stamps) <= 500  # 250 Hz
    if lockstep:
        assert all(t % 4 == 0 for t in stamps) and 1000 in stamps
    else:
        assert not any(t % 100 == 0 for t in stamps)


@pytest.mark.parametrize("lockstep", [False, True])
def test_ardupilot_answers_ping_only_in_lockstep_px4_always(lockstep):
    """ArduCopter has no PING handler (docs/autopilots.md); the ardupilot personality answers
    one only in lockstep, its test clock's extension. PX4 answers a broadcast PING."""
    for name, answers in (("ardupilot", lockstep), ("px4", True)):
        h = Harness(name)
        h.cfg = MockConfig(autopilot=name, lockstep=lockstep)
        h.ap = PERSONALITIES[name](h.cfg, h.out.append, 0.0)
        h.out.clear()
        h.send(GCS.ping_encode(1234, 7, 0, 0))
        pings = [m for m in h.out if m.get_type() == "PING"]
        if answers:
            assert [(p.time_usec, p.seq, p.target_system) for p in pings] == [(1234, 7, 255)]
        else:
            assert pings == [], name


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_lockstep_ping_is_answered_after_the_heartbeat_of_a_mode_switch(name):
    """The ground closes a lockstep step by a PING answered after the step's reports. A mode
    switch's heartbeat is one of them: it comes before the PING's answer even when the PING
    arrives with the switch in one read, before the loop's next tick (sent at the tick, it came
    after the answer then and before it otherwise: a takeoff's wait for Hold ended one step
    later depending on the ground's timing)."""
    h = Harness(name)
    guided = (1, 6, 0) if name == "px4" else (1, AP_MODES["GUIDED"])
    if name == "px4":
        for _ in range(3):
            h.setpoint(z=-5.0)
    h.ap.tick(0.0)  # the first periodic heartbeat: the next is a second of wall time away
    h.out.clear()
    h.send(GCS.command_long_encode(1, 1, 176, 0, *guided, *[0.0] * (7 - len(guided))))
    h.send(GCS.ping_encode(1234, 7, 0, 0))  # no tick in between: one read of both
    kinds = [m.get_type() for m in h.out if m.get_type() in ("HEARTBEAT", "PING")]
    assert kinds == ["HEARTBEAT", "PING"], kinds
    beat = next(m for m in h.out if m.get_type() == "HEARTBEAT")
    assert beat.custom_mode == h.ap.mode
    h.out.clear()
    h.ap.tick(0.5)  # sent once: the tick has no second heartbeat for the same switch
    assert [m for m in h.out if m.get_type() == "HEARTBEAT"] == []
