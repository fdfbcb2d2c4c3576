"""The ``px4`` personality: PX4 multicopter as docs/autopilots.md describes it (OFFBOARD,
AUTO.*, the offboard-loss failsafe, bytewise parameters, missions as PX4 re-encodes them)."""

from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import common as mavlink

from .autopilot import (
    ACC_IGNORE,
    ATTITUDE,
    ESTIMATED,
    EXTENDED_SYS_STATE,
    FORCE_SET,
    GLOBAL_FRAMES,
    GLOBAL_POSITION_INT,
    HOME_POSITION,
    INT32,
    INT_TYPES,
    LOCAL_POSITION_NED,
    MSG,
    POSITION_TARGET_LOCAL_NED,
    PX4_STREAM_SLACK_US,
    REAL32,
    RELATIVE_FRAMES,
    SYS_STATUS,
    VEL_IGNORE,
    YAW_IGNORE,
    YAW_RATE_IGNORE,
    Autopilot,
    f32,
    wrap_2pi,
)
from .dynamics import wrap_deg


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode: main_mode in bits 16-23, sub_mode in bits 24-31 (px4_custom_mode.h)."""
    return main << 16 | sub << 24


PX4_MODES = {
    "MANUAL": px4_mode(1),
    "ALTCTL": px4_mode(2),
    "POSCTL": px4_mode(3),
    "AUTO.READY": px4_mode(4, 1),
    "AUTO.TAKEOFF": px4_mode(4, 2),
    "AUTO.LOITER": px4_mode(4, 3),
    "AUTO.MISSION": px4_mode(4, 4),
    "AUTO.RTL": px4_mode(4, 5),
    "AUTO.LAND": px4_mode(4, 6),
    "ACRO": px4_mode(5),
    "OFFBOARD": px4_mode(6),
    "STABILIZED": px4_mode(7),
}
PX4_MODE_NAMES = {v: k for k, v in PX4_MODES.items()}
# why a setpoint was dropped: the reason column of a --trace-drops row (k = -3)
DROP_NOT_OFFBOARD, DROP_FRAME, DROP_FORCE, DROP_INVALID = 1, 2, 3, 4
DROP_NAMES = {1: "not_offboard", 2: "frame", 3: "force", 4: "invalid"}
PX4_NEEDS_RC = ("MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED")


class ProtocolVersionMessage(mavlink.MAVLink_message):
    """PROTOCOL_VERSION (300), which pymavlink's common dialect lacks: 3 x uint16, 2 x uint8[8],
    CRC extra 217 (the C library's mavlink_msg_protocol_version.h)."""

    id = 300
    msgname = "PROTOCOL_VERSION"
    crc_extra = 217
    fieldnames = ["version", "min_version", "max_version"]
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int):
        super().__init__(self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.version, self.min_version, self.max_version = version, min_version, max_version

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        payload = struct.pack(
            "<HHH8s8s", self.version, self.min_version, self.max_version, bytes(8), bytes(8)
        )
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class Px4(Autopilot):
    """PX4 (multicopter): OFFBOARD, AUTO.*, offboard-loss failsafe, bytewise parameters."""

    name = "px4"
    autopilot_id = MSG.MAV_AUTOPILOT_PX4
    nack = MSG.MAV_RESULT_TEMPORARILY_REJECTED
    unknown_stream_result = MSG.MAV_RESULT_FAILED
    mode_names = PX4_MODE_NAMES
    land_mode = PX4_MODES["AUTO.LAND"]
    rtl_mode = PX4_MODES["AUTO.RTL"]
    mission_mode = PX4_MODES["AUTO.MISSION"]
    trace_drops = False  # --trace-drops (the server sets it): drops and mode changes traced
    # PX4 SITL: the simulator's sensor step is 4 ms and IMU_INTEG_RATE is 250 Hz
    # (ROMFS/px4fmu_common/init.d-posix/px4-rc.simulator; the firmware default is 200 Hz,
    # src/modules/sensors/vehicle_imu/imu_parameters.yaml); EKF2 publishes vehicle_attitude for
    # every IMU sample (EKF2.cpp Run: PublishAttitude after each setIMUData).
    tick_us = 4000
    estimator_every = 1

    def default_params(self):
        limit = self.cfg.yaw_rate_limit_deg_s
        return {
            "MAV_SYS_ID": (self.cfg.system_id, INT32),
            "MAV_TYPE": (2, INT32),
            "COM_OF_LOSS_T": (self.cfg.offboard_timeout_s, REAL32),
            "COM_OBL_RC_ACT": (0, INT32),
            "COM_DISARM_PRFLT": (10.0, REAL32),
            "COM_DISARM_LAND": (2.0, REAL32),
            "MC_YAWRATE_MAX": (200.0 if limit is None else limit, REAL32),
            "MIS_TAKEOFF_ALT": (2.5, REAL32),
        }

    def default_streams_us(self):
        hz = {  # mavlink_main.cpp streams_mode_normal
            ATTITUDE: 15.0,
            GLOBAL_POSITION_INT: 5.0,
            LOCAL_POSITION_NED: 1.0,
            EXTENDED_SYS_STATE: 1.0,
            POSITION_TARGET_LOCAL_NED: 1.5,
            SYS_STATUS: 1.0,
            HOME_POSITION: 0.5,
        }
        return {mid: int(1e6 / r) for mid, r in hz.items()}

    def boot_mode(self):
        return PX4_MODES["AUTO.LOITER"]

    def yaw_limit_deg_s(self):
        return self.param("MC_YAWRATE_MAX")

    def guided_mode(self):
        return self.mode == PX4_MODES["OFFBOARD"]

    def param_changed(self, name):
        if name == "MC_YAWRATE_MAX":
            self.path.rate_limit_deg_s = self.param(name)

    def encode_param(self, value, ptype):
        if ptype in INT_TYPES:  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def decode_param(self, value, ptype):
        if ptype in INT_TYPES:
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return float(value)

    # --- telemetry: estimator stamps, PX4's MavlinkStream::update pacing
    def _state_for(self, mid):
        t, hdg, rate, p, v = self._est
        return t // 1000, hdg, rate, p, v

    def _due(self, mid, s):
        dt = self.t_us - s.last_sent_us
        if dt <= s.interval_us - PX4_STREAM_SLACK_US:
            return False
        if mid in ESTIMATED:
            if s.last_sample == self._sample:
                return False  # _att_sub.update(): nothing new since the last one
            s.last_sample = self._sample
        s.last_sent_us = s.last_sent_us + s.interval_us if 1.5 * s.interval_us > dt else self.t_us
        return True

    def _earliest_due_us(self, s):
        return s.last_sent_us + s.interval_us - PX4_STREAM_SLACK_US + 1

    def _due_next(self, mid, s):
        # _due, then _earliest_due_us, in one call (tests/core_mock/test_streams.py)
        interval = s.interval_us
        last = s.last_sent_us
        t = self.t_us
        dt = t - last
        if dt <= interval - PX4_STREAM_SLACK_US:
            return False, last + interval - PX4_STREAM_SLACK_US + 1
        if mid in ESTIMATED:
            if s.last_sample == self._sample:
                return False, last + interval - PX4_STREAM_SLACK_US + 1
            s.last_sample = self._sample
        last = s.last_sent_us = last + interval if 1.5 * interval > dt else t
        return True, last + interval - PX4_STREAM_SLACK_US + 1

    def _position_target_values(self):
        if self.flying and self.guided_mode() and self.sp_position is not None:
            p = self.sp_position
            yaw = math.radians(wrap_deg(self._yaw_target_deg()))
            return (
                self._est[0] // 1000,
                MSG.MAV_FRAME_LOCAL_NED,
                VEL_IGNORE | ACC_IGNORE | YAW_RATE_IGNORE,
                p[0],
                p[1],
                p[2],
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                yaw,
                0.0,
            )
        return None

    def _autopilot_version(self):
        caps = (
            MSG.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | MSG.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MSG.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | MSG.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | MSG.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        return self.mav.autopilot_version_encode(
            caps, 0x010F00FF, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5034_4D4F_434B_0001
        )

    # --- modes and commands
    def offboard_signal(self) -> bool:
        return self.sp_time_us is not None and (
            self.t_us - self.sp_time_us <= self.param("COM_OF_LOSS_T") * 1e6
        )

    def set_mode(self, mode, reason=""):
        if mode != self.mode and self.trace is not None and self.trace_drops:
            # --trace-drops: a row k = -4 per mode change (new mode, time ms, old mode), so that
            # a drop row can be placed before or after the switch it follows (rows are in the
            # order the vehicle handled them)
            self.trace(self.t_us // 1000, -4, float(mode), self.t_us / 1000.0, float(self.mode))
        if mode != self.mode:
            self._enter_hold()
            if mode == PX4_MODES["OFFBOARD"]:  # holds until the next setpoint arrives
                self.sp_position = self.sp_velocity = self.sp_yaw_deg = None
            if mode != PX4_MODES["AUTO.TAKEOFF"]:
                self.takeoff_z = None
            self._land_or_return(mode)
            if mode == PX4_MODES["AUTO.TAKEOFF"]:
                self._begin_takeoff()
        super().set_mode(mode, reason)

    def _mode_refusal(self, mode: int) -> str | None:
        name = PX4_MODE_NAMES.get(mode)
        if name is None or name == "AUTO.READY":
            return "unsupported"
        if name in PX4_NEEDS_RC:
            return f"Switching to {name} is currently not available"
        if name == "OFFBOARD" and not self.offboard_signal():
            return "Switching to Offboard is currently not available"
        if name == "AUTO.MISSION" and not self.mission:
            return "Switching to Mission is currently not available"
        return None

    def set_mode_request(self, custom_mode):
        refusal = self._mode_refusal(custom_mode)
        if refusal == "unsupported":
            return MSG.MAV_RESULT_UNSUPPORTED
        if refusal is not None:
            self.text(MSG.MAV_SEVERITY_CRITICAL, refusal)
            return self.nack
        self.set_mode(custom_mode)
        return MSG.MAV_RESULT_ACCEPTED

    def custom_mode_of(self, p):
        main, sub = int(p[1]), int(p[2]) if int(p[1]) == 4 else 0
        return px4_mode(main, sub)

    def arming_refusal(self):
        name = self.mode_name()
        if (
            name in PX4_NEEDS_RC
            or (name == "OFFBOARD" and not self.offboard_signal())
            or (name == "AUTO.MISSION" and not self.mission)
        ):
            return "Arming denied: Resolve system health failures first"
        return None

    def armed_now(self):
        self.text(MSG.MAV_SEVERITY_INFO, "Armed by external command")
        if self.mode == PX4_MODES["AUTO.TAKEOFF"]:
            self._begin_takeoff()

    def _takeoff_altitude_m(self) -> float:
        alt = getattr(self, "_takeoff_amsl", None)
        if alt is not None and math.isfinite(alt):
            return alt - self.home[2]
        return self.param("MIS_TAKEOFF_ALT")

    def _begin_takeoff(self) -> None:
        if not self.armed:
            return
        z = min(-self._takeoff_altitude_m(), self.loop.position[2])
        self.hold_position = list(self.loop.position)
        self.hold_yaw_deg = self.path.target_deg if self.flying else self.path.heading_deg
        self.takeoff_z = z
        self._start_flying()

    def takeoff_complete(self):
        self.set_mode(PX4_MODES["AUTO.LOITER"])

    def _cmd_takeoff(self, p, frame, msg):
        self._takeoff_amsl = p[6]
        if self.mode == PX4_MODES["AUTO.TAKEOFF"]:
            self._begin_takeoff()
        else:
            self.set_mode(PX4_MODES["AUTO.TAKEOFF"])
        return MSG.MAV_RESULT_ACCEPTED, []

    def commands(self):
        c = super().commands()
        c[MSG.MAV_CMD_REQUEST_PROTOCOL_VERSION] = lambda p, f, m: (
            MSG.MAV_RESULT_ACCEPTED,
            [self._protocol_version()],
        )
        return c

    @staticmethod
    def _protocol_version():
        # Mavlink::send_protocol_version: version = protocol (2) * 100, min 100, max 203
        return ProtocolVersionMessage(200, 100, 203)

    def _message(self, mid):
        if mid == ProtocolVersionMessage.id:
            return self._protocol_version()
        return super()._message(mid)

    # --- setpoints (mavlink_receiver.cpp handle_message_set_position_target_local_ned)
    def _dropped(self, msg, reason: int) -> None:
        """--trace-drops: a row k = -3 for a setpoint not acted on (PX4 itself says nothing
        outside OFFBOARD): its yaw (deg, nan when ignored), its arrival (ms), ``reason``
        (DROP_NOT_OFFBOARD, DROP_FRAME, DROP_FORCE, DROP_INVALID)."""
        self.stats[f"setpoints_dropped_{DROP_NAMES[reason]}"] += 1
        if self.trace is not None and self.trace_drops:
            yaw = math.nan if msg.type_mask & YAW_IGNORE else math.degrees(msg.yaw)
            self.trace(self.t_us // 1000, -3, yaw, self.t_us / 1000.0, float(reason))

    def accept_setpoint(self, msg):
        if msg.coordinate_frame != MSG.MAV_FRAME_LOCAL_NED:
            self._dropped(msg, DROP_FRAME)
            self.stats["setpoints_refused_frame"] += 1
            self.text(
                MSG.MAV_SEVERITY_CRITICAL,
                "SET_POSITION_TARGET_LOCAL_NED coordinate frame "
                f"{msg.coordinate_frame} unsupported",
            )
            return
        m = msg.type_mask
        nan, finite = math.nan, math.isfinite
        # each field NaN where type_mask ignores it (bits 0-8), then which groups have a value
        pos = [nan if m & 1 else msg.x, nan if m & 2 else msg.y, nan if m & 4 else msg.z]
        vel = [nan if m & 8 else msg.vx, nan if m & 16 else msg.vy, nan if m & 32 else msg.vz]
        acc = [nan if m & 64 else msg.afx, nan if m & 128 else msg.afy, nan if m & 256 else msg.afz]
        has = [
            finite(pos[0]) or finite(pos[1]) or finite(pos[2]),
            finite(vel[0]) or finite(vel[1]) or finite(vel[2]),
            finite(acc[0]) or finite(acc[1]) or finite(acc[2]),
        ]
        if has[2] and m & FORCE_SET:
            self._dropped(msg, DROP_FORCE)
            self.text(
                MSG.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED force not supported"
            )
            return
        if not any(has):
            self._dropped(msg, DROP_INVALID)
            self.stats["setpoints_invalid"] += 1
            self.text(MSG.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED invalid")
            return
        yaw = None if m & YAW_IGNORE else msg.yaw
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        self.sp_time_us = self.t_us  # offboard_control_mode: proof of life in any mode
        if self.mode != PX4_MODES["OFFBOARD"]:
            self._dropped(msg, DROP_NOT_OFFBOARD)
            return  # the trajectory setpoint is only published in OFFBOARD
        cur = self.loop.position if self.sp_position is None else self.sp_position
        x, y, z = pos
        new_pos = [
            x if finite(x) else cur[0],
            y if finite(y) else cur[1],
            z if finite(z) else cur[2],
        ]
        if has[1]:
            vx, vy, vz = vel
            new_vel = [
                vx if finite(vx) else 0.0,
                vy if finite(vy) else 0.0,
                vz if finite(vz) else 0.0,
            ]
        else:
            new_vel = None
        if not has[0]:
            new_pos = list(cur)
        self._store_setpoint(new_pos, new_vel, yaw)
        if (
            self.armed
            and not self.flying
            and (
                (math.isfinite(pos[2]) and pos[2] < self.loop.position[2])
                or (math.isfinite(vel[2]) and vel[2] < 0)
                or (math.isfinite(acc[2]) and acc[2] < 0)
            )
        ):
            self.hold_position = list(self.loop.position)
            self._start_flying()

    # --- timers: auto-disarm and the offboard-loss failsafe (vehicle time)
    def _timers(self):
        t = self.t_us
        if self.armed and not self.flying:
            if not self.took_off_since_arming:
                limit = self.param("COM_DISARM_PRFLT")
                if limit > 0 and t - self.armed_at_us >= limit * 1e6:
                    self._disarm("preflight_timeout")
            else:
                limit = self.param("COM_DISARM_LAND")
                if (
                    limit > 0
                    and self.landed_since_us is not None
                    and (t - self.landed_since_us >= limit * 1e6)
                ):
                    self._disarm("landed")
        if self.armed and self.mode == PX4_MODES["OFFBOARD"] and not self.offboard_signal():
            # failsafe/framework.cpp: no action while disarmed
            self.stats["offboard_losses"] += 1
            action = int(self.param("COM_OBL_RC_ACT"))
            # 0 Position, 1 Altitude, 2 Manual need RC: the mock has none, so the failsafe falls
            # through to Hold; 3 Return, 4 Land, 5 Hold
            mode = {3: "AUTO.RTL", 4: "AUTO.LAND"}.get(action, "AUTO.LOITER")
            self.set_mode(PX4_MODES[mode], "offboard loss")
        self._pilot_takes_over_if_due(t, PX4_MODES["POSCTL"])

    def _timers_quiet_through(self, t_us):
        # flying: no auto-disarm; the offboard-loss check and the takeover only grow true
        if self.armed and self.mode == PX4_MODES["OFFBOARD"]:
            limit_us = self.params["COM_OF_LOSS_T"][0] * 1e6  # self.param's value
            if self.sp_time_us is None or not (t_us - self.sp_time_us <= limit_us):
                return False
        return not self._takeover_due(t_us)

    # --- missions (mavlink_mission.cpp parse_mavlink_mission_item / format_mavlink_mission_item)
    GLOBAL_CMDS = (16, 17, 19, 21, 22)
    MISSION_FRAME_CMDS = (20, 93, 112, 114, 177, 178, 179, 183, 189)

    def parse_item(self, msg):
        frame, cmd = msg.frame, msg.command
        if frame in GLOBAL_FRAMES:
            if cmd not in self.GLOBAL_CMDS:
                return MSG.MAV_MISSION_UNSUPPORTED, None
            yaw = f32(wrap_2pi(f32(math.radians(msg.param4))))
            it = {
                "global": True,
                "command": cmd,
                "lat": msg.x,
                "lon": msg.y,
                "alt": f32(msg.z),
                "relative": frame in RELATIVE_FRAMES,
                "autocontinue": msg.autocontinue,
                "p": [0.0, 0.0, 0.0, 0.0],
            }
            if cmd == 16:
                it["p"] = [f32(msg.param1), f32(msg.param2), 0.0, yaw]
            elif cmd == 17:
                it["p"] = [0.0, 0.0, f32(msg.param3), yaw]
            elif cmd == 19:
                it["p"] = [f32(msg.param1), 0.0, f32(msg.param3), 1.0 if msg.param4 > 0 else 0.0]
                it["raw_yaw"] = False
            elif cmd == 21:
                it["p"] = [0.0, f32(msg.param2), 0.0, yaw]
            elif cmd == 22:
                it["p"] = [0.0, 0.0, 0.0, yaw]
            it["yaw_in_p4"] = cmd in (16, 17, 21, 22)
            return MSG.MAV_MISSION_ACCEPTED, it
        if frame == MSG.MAV_FRAME_MISSION:
            if cmd not in self.MISSION_FRAME_CMDS:
                return MSG.MAV_MISSION_UNSUPPORTED, None
            return MSG.MAV_MISSION_ACCEPTED, {
                "global": False,
                "command": cmd,
                "autocontinue": msg.autocontinue,
                "p": [f32(msg.param1), f32(msg.param2), f32(msg.param3), f32(msg.param4)],
                "x": msg.x,
                "y": msg.y,
                "z": f32(msg.z),
            }
        return MSG.MAV_MISSION_UNSUPPORTED_FRAME, None

    def format_item(self, seq):
        it = self.mission[seq]
        p = list(it["p"])
        if it["global"]:
            if it.get("yaw_in_p4"):
                p[3] = f32(math.degrees(p[3]))
            frame = (
                MSG.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
                if it["relative"]
                else MSG.MAV_FRAME_GLOBAL_INT
            )
            x, y, z = it["lat"], it["lon"], it["alt"]
        else:
            frame, x, y, z = MSG.MAV_FRAME_MISSION, it["x"], it["y"], it["z"]
        return {
            "frame": frame,
            "command": it["command"],
            "current": int(seq == self.mission_current),
            "autocontinue": it["autocontinue"],
            "param1": p[0],
            "param2": p[1],
            "param3": p[2],
            "param4": p[3],
            "x": x,
            "y": y,
            "z": z,
        }
