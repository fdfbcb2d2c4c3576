"""The ``ardupilot`` personality: ArduCopter as docs/autopilots.md describes it (GUIDED,
NAV_TAKEOFF, no position-target timeout, SRx streams slowed during transfers, seq 0 = home)."""

from __future__ import annotations

import math

from .autopilot import (
    ACC_IGNORE,
    ATTITUDE,
    EXTENDED_SYS_STATE,
    FORCE_SET,
    GLOBAL_FRAMES,
    GLOBAL_POSITION_INT,
    HOME_POSITION,
    INT8,
    INT16,
    LOCAL_POSITION_NED,
    MSG,
    POS_IGNORE,
    POSITION_TARGET_LOCAL_NED,
    REAL32,
    RELATIVE_FRAMES,
    SYS_STATUS,
    VEL_IGNORE,
    YAW_IGNORE,
    YAW_RATE_IGNORE,
    Autopilot,
    f32,
)
from .dynamics import unwrap_near

AP_MODES = {  # ArduCopter/mode.h Mode::Number (the ones the mock flies)
    "STABILIZE": 0,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "LAND": 9,
    "BRAKE": 17,
}
AP_MODE_NAMES = {v: k for k, v in AP_MODES.items()}
AP_NOT_ARMABLE = ("AUTO", "RTL", "LAND")


class ArduPilot(Autopilot):
    """ArduCopter: GUIDED, NAV_TAKEOFF, no position-target timeout, seq 0 = home."""

    name = "ardupilot"
    autopilot_id = MSG.MAV_AUTOPILOT_ARDUPILOTMEGA
    home = (-353632620, 1491652370, 584.0)  # ArduPilot SITL's default (CMAC, Canberra)
    nack = MSG.MAV_RESULT_FAILED
    mode_names = AP_MODE_NAMES
    land_mode = AP_MODES["LAND"]
    rtl_mode = AP_MODES["RTL"]
    mission_mode = AP_MODES["AUTO"]
    STREAM_PARAMS = {
        "SR0_EXTRA1": (ATTITUDE,),
        "SR0_POSITION": (GLOBAL_POSITION_INT, LOCAL_POSITION_NED),
        "SR0_EXT_STAT": (SYS_STATUS,),
    }
    DATA_STREAMS = {  # REQUEST_DATA_STREAM stream ids (MAV_DATA_STREAM)
        MSG.MAV_DATA_STREAM_EXTENDED_STATUS: "SR0_EXT_STAT",
        MSG.MAV_DATA_STREAM_POSITION: "SR0_POSITION",
        MSG.MAV_DATA_STREAM_EXTRA1: "SR0_EXTRA1",
    }

    def __init__(self, *args, **kwargs):
        self.guided_update_us = 0
        self.guided_takeoff = False
        super().__init__(*args, **kwargs)
        self.script = None
        if self.cfg.lua_script:  # the onboard player's test bed (docs/onboard-players.md)
            from .ap_scripting import PersonalityScript

            self.script = PersonalityScript(self.cfg.lua_script, self)

    def _on_ping(self, msg, now: float) -> None:
        """ArduCopter answers no PING, broadcast or addressed to it: neither
        GCS_MAVLINK_Copter::handle_message nor GCS_MAVLINK::handle_message has a PING case
        (docs/autopilots.md). Only in lockstep, the mock's own test clock, is it answered as
        PX4 answers it, so that a lockstep clock probe can be closed: a mock extension."""
        if self.cfg.lockstep:
            super()._on_ping(msg, now)

    def _script_due_us(self):
        if self.script is None or self.script.script.next_run_ms is None:
            return math.inf
        return max(self.script.script.next_run_ms * 1000, self.t_us)

    def _run_script(self):
        self.script.tick()

    def default_params(self):
        limit = self.cfg.yaw_rate_limit_deg_s
        return {
            "SYSID_THISMAV": (self.cfg.system_id, INT16),
            "FRAME_CLASS": (1, INT8),
            "ATC_SLEW_YAW": (6000.0 if limit is None else limit * 100.0, REAL32),
            "GUID_TIMEOUT": (3.0, REAL32),
            "DISARM_DELAY": (10, INT16),
            "SR0_EXTRA1": (1, INT16),
            "SR0_POSITION": (1, INT16),
            "SR0_EXT_STAT": (1, INT16),
            **{f"SCR_USER{i}": (0.0, REAL32) for i in range(1, 7)},  # AP_Scripting.cpp
        }

    def default_streams_us(self):
        out = {}
        for pname, mids in self.STREAM_PARAMS.items():
            hz = self.params[pname][0]
            for mid in mids:
                out[mid] = int(1e6 / hz) if hz > 0 else None
        out.update({EXTENDED_SYS_STATE: None, HOME_POSITION: None, POSITION_TARGET_LOCAL_NED: None})
        return out

    def boot_mode(self):
        return AP_MODES["STABILIZE"]

    def yaw_limit_deg_s(self):
        return self.param("ATC_SLEW_YAW") / 100.0

    def guided_mode(self):
        return self.mode == AP_MODES["GUIDED"]

    def velocity_active(self):
        return self.t_us - self.guided_update_us <= self.param("GUID_TIMEOUT") * 1e6

    def param_changed(self, name):
        if name == "ATC_SLEW_YAW":
            self.path.rate_limit_deg_s = self.param(name) / 100.0
        if name in self.STREAM_PARAMS:
            hz = self.param(name)
            for mid in self.STREAM_PARAMS[name]:
                s = self.streams[mid]
                s.default_us = s.interval_us = int(1e6 / hz) if hz > 0 else None
            self.streams_changed()

    def _on_request_data_stream(self, msg, now):
        names = (
            list(self.DATA_STREAMS.values())
            if msg.req_stream_id == MSG.MAV_DATA_STREAM_ALL
            else [self.DATA_STREAMS[msg.req_stream_id]]
            if msg.req_stream_id in self.DATA_STREAMS
            else []
        )
        for name in names:
            self.params[name][0] = float(msg.req_message_rate if msg.start_stop else 0)
            self.param_changed(name)

    def base_mode(self):
        base = (
            MSG.MAV_MODE_FLAG_STABILIZE_ENABLED
            | MSG.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            | MSG.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        )
        if self.flying and self.mode_name() in ("GUIDED", "LOITER", "AUTO", "RTL", "BRAKE", "LAND"):
            base |= MSG.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= MSG.MAV_MODE_FLAG_SAFETY_ARMED
        return base

    def system_status(self):
        return MSG.MAV_STATE_STANDBY if not self.flying else MSG.MAV_STATE_ACTIVE

    # --- telemetry: millis() at send, buckets slowed 4x during transfers
    def _state_for(self, mid):
        # millis() and the attitude of the loop's last tick: a message sent between ticks (an
        # answer to REQUEST_MESSAGE) carries that tick's time and state, as SITL's stopped clock
        return (
            self._last_tick_us // 1000,
            self.path.heading_deg + self._tick_noise_deg,
            math.radians(self.path.rate_deg_s),
            tuple(self.loop.position),
            tuple(self.loop.velocity),
        )

    def _due(self, mid, s):
        interval = s.interval_us
        if self._upload is not None:
            interval *= 4  # waypoint_receiving
        if self.t_us <= self._param_until_us:
            interval *= 4  # _queued_parameter
        if self.t_us - s.last_sent_us < interval:
            return False
        s.last_sent_us = self.t_us
        return True

    def _earliest_due_us(self, s):
        return s.last_sent_us + s.interval_us  # the 4x slow-downs only make it later

    def _position_target_values(self):
        if not (self.guided_mode() and self.sp_position is not None):
            return None
        p = self.sp_position
        return (
            self.t_us // 1000,
            MSG.MAV_FRAME_LOCAL_NED,
            VEL_IGNORE | ACC_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE,
            p[0],
            p[1],
            p[2],
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )

    def _autopilot_version(self):
        caps = (
            MSG.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | MSG.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MSG.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | MSG.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | MSG.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
            | MSG.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | MSG.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        return self.mav.autopilot_version_encode(
            caps, 0x040507FF, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4150_4D4F_434B_0001
        )

    # --- modes and commands
    def set_mode(self, mode, reason=""):
        if mode != self.mode:
            self._enter_hold()
            self.guided_takeoff = False
            self.takeoff_z = None
            self._land_or_return(mode)
            if mode == AP_MODES["GUIDED"]:  # init: velaccel_control_start, zero velocity: stop
                self.sp_position = None
                self.sp_velocity = None
                self.sp_yaw_deg = None
        super().set_mode(mode, reason)

    def set_mode_request(self, custom_mode):
        if custom_mode not in AP_MODE_NAMES:
            return MSG.MAV_RESULT_FAILED
        self.set_mode(custom_mode)
        return MSG.MAV_RESULT_ACCEPTED

    def custom_mode_of(self, p):
        return int(p[1])

    def arming_refusal(self):
        if self.mode_name() in AP_NOT_ARMABLE:
            return "Arm: Mode not armable"
        return None

    def _cmd_takeoff(self, p, frame, msg):
        if frame is not None and frame != MSG.MAV_FRAME_GLOBAL_RELATIVE_ALT:
            return MSG.MAV_RESULT_DENIED, []
        alt = p[6]
        if not math.isfinite(alt):
            raise ValueError("takeoff altitude NaN")
        if (
            not self.armed
            or self.flying
            or self.mode_name() not in ("GUIDED", "LOITER", "ALT_HOLD")
            or alt <= -self.loop.position[2]
        ):
            return MSG.MAV_RESULT_FAILED, []
        self.hold_position = list(self.loop.position)
        self.hold_yaw_deg = self.path.heading_deg
        self.takeoff_z = -alt
        self.guided_takeoff = self.guided_mode()
        self.sp_position = None
        self.sp_velocity = None
        self._start_flying()
        return MSG.MAV_RESULT_ACCEPTED, []

    def commands(self):
        c = super().commands()
        c[MSG.MAV_CMD_CONDITION_YAW] = self._cmd_condition_yaw
        c[MSG.MAV_CMD_NAV_LOITER_UNLIM] = lambda p, f, m: (
            self.set_mode_request(AP_MODES["LOITER"]),
            [],
        )
        return c

    def _cmd_condition_yaw(self, p, frame, msg):
        if not (0.0 <= p[0] <= 360.0 and p[3] in (0.0, 1.0)):
            return MSG.MAV_RESULT_FAILED, []
        base = self.path.target_deg if p[3] == 1.0 else 0.0
        target = base + p[0] * (-1.0 if p[3] == 1.0 and p[2] < 0 else 1.0)
        if self.guided_mode():
            self.sp_yaw_deg = unwrap_near(target, self.path.target_deg)
            self.guided_update_us = self.t_us
        else:
            self.hold_yaw_deg = unwrap_near(target, self.path.target_deg)
        return MSG.MAV_RESULT_ACCEPTED, []

    # --- setpoints (GCS_MAVLink_Copter.cpp handle_message_set_position_target_local_ned)
    def accept_setpoint(self, msg):
        if not self.guided_mode():
            self.stats["setpoints_not_guided"] += 1
            return
        frame = msg.coordinate_frame
        if frame not in (MSG.MAV_FRAME_LOCAL_NED, MSG.MAV_FRAME_LOCAL_OFFSET_NED):
            self._guided_init()  # BODY frames: not simulated; others: invalid input, stop
            return
        m = msg.type_mask
        pos_ignore, vel_ignore = bool(m & POS_IGNORE), bool(m & VEL_IGNORE)
        acc_ignore = bool(m & ACC_IGNORE)
        if m & FORCE_SET and not acc_ignore:
            self._guided_init()
            return
        pos = None
        if not pos_ignore:
            pos = [msg.x, msg.y, msg.z]
            if frame == MSG.MAV_FRAME_LOCAL_OFFSET_NED:
                pos = [pos[i] + self.loop.position[i] for i in range(3)]
        vel = None
        if not vel_ignore:
            vel = [msg.vx, msg.vy, msg.vz]
            if not all(math.isfinite(v) and abs(v) <= 1000 for v in vel):
                self._guided_init()
                return
        if pos is not None and not all(math.isfinite(c) for c in pos):
            self._guided_init()
            return
        if pos is None and vel is None:  # accel-only or nothing: not simulated / invalid
            self._guided_init()
            return
        yaw = None if m & YAW_IGNORE else msg.yaw
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        if pos is None:
            pos = list(self.loop.position)
        if yaw is None:
            self.sp_yaw_deg = None  # set_yaw_state: default yaw mode (hold)
            self.hold_yaw_deg = self.path.target_deg if self.flying else self.path.heading_deg
        self._store_setpoint(pos, vel, yaw)
        self.guided_update_us = self.t_us
        self.guided_takeoff = False
        if self.takeoff_z is not None:  # a new destination ends the takeoff submode
            self.takeoff_z = None

    def _guided_init(self) -> None:
        self.stats["setpoints_invalid"] += 1
        self.sp_position = list(self.loop.position)
        self.sp_velocity = None

    def _yaw_target_deg(self):
        if self.guided_mode() and self.sp_yaw_deg is not None:
            if self.t_us - self.guided_update_us > self.param("GUID_TIMEOUT") * 1e6:
                # AutoYaw ANGLE_RATE -> HOLD after GUID_TIMEOUT without updates
                self.sp_yaw_deg = None
                self.hold_yaw_deg = self.path.heading_deg
                self.stats["guided_yaw_timeouts"] += 1
                return self.hold_yaw_deg
            return self.sp_yaw_deg
        return self.hold_yaw_deg

    def landed(self):
        if self.mode_name() in ("LAND", "RTL"):  # mode_land.cpp: disarm on landing (not verified)
            self._disarm("landed")

    _tick_noise_deg = 0.0  # the heading noise of the loop's last tick

    def _timers_quiet_through(self, t_us):
        # flying: no disarm delay; the takeover only grows true. With noise, each tick draws
        # here before the estimator's draw: those interleave, so such ticks run one by one
        if self.noise.std_deg != 0.0:
            return False
        return not self._takeover_due(t_us)

    def _quiet_tick_effects(self):
        self._tick_noise_deg = self.noise.sample()  # 0.0: no noise (_timers_quiet_through)

    def _timers(self):
        # One noise draw per tick of the vehicle's clock, whatever is sent: every message of a
        # tick, and an answer to REQUEST_MESSAGE between ticks, reports that tick's. (A draw per
        # message made the noise depend on what the ground station asked when, e.g. a lockstep
        # clock probe after a reply came late on a busy machine.)
        self._tick_noise_deg = self.noise.sample()
        t = self.t_us
        delay = self.param("DISARM_DELAY")
        if self.armed and not self.flying and delay > 0 and self.landed_since_us is not None:
            if t - self.landed_since_us >= delay * 1e6:
                self._disarm("disarm_delay")
        self._pilot_takes_over_if_due(t, AP_MODES["LOITER"])

    # --- missions (AP_Mission): seq 0 is home
    LOCATION_CMDS = (16, 17, 19, 21, 22)
    OTHER_CMDS = (20, 112, 115, 177, 178, 217)  # 217 DO_SEND_SCRIPT_MESSAGE (param1: uint16)

    def mission_count(self):
        return max(len(self.mission), 1)

    def parse_item(self, msg):
        cmd, frame = msg.command, msg.frame
        if cmd in self.LOCATION_CMDS:
            if frame not in GLOBAL_FRAMES:
                return MSG.MAV_MISSION_UNSUPPORTED_FRAME, None
            p1 = msg.param3 if cmd == 17 else msg.param1
            return MSG.MAV_MISSION_ACCEPTED, {
                "location": True,
                "command": cmd,
                "lat": msg.x,
                "lon": msg.y,
                "alt_cm": int(f32(msg.z) * f32(100.0)),
                "relative": frame in RELATIVE_FRAMES,
                "p1": max(0, min(65535, int(p1))) if math.isfinite(p1) else 0,
                "autocontinue": msg.autocontinue,
            }
        if cmd in self.OTHER_CMDS:
            return MSG.MAV_MISSION_ACCEPTED, {
                "location": False,
                "command": cmd,
                "p": [f32(msg.param1), f32(msg.param2), f32(msg.param3), f32(msg.param4)],
                "autocontinue": msg.autocontinue,
            }
        return MSG.MAV_MISSION_UNSUPPORTED, None

    def format_item(self, seq):
        out = {
            "command": 16,
            "current": 0,
            "autocontinue": 1,
            "param1": 0.0,
            "param2": 0.0,
            "param3": 0.0,
            "param4": 0.0,
            "x": 0,
            "y": 0,
            "z": 0.0,
            "frame": MSG.MAV_FRAME_GLOBAL,
        }
        if seq == 0:  # AP_Mission::read_cmd_from_storage: index 0 is home
            out.update(x=self.home[0], y=self.home[1], z=f32(self.home[2]))
            return out
        it = self.mission[seq]
        out["command"] = it["command"]
        out["autocontinue"] = it["autocontinue"]
        if it["location"]:
            out.update(
                x=it["lat"],
                y=it["lon"],
                z=f32(it["alt_cm"] * f32(0.01)),
                frame=MSG.MAV_FRAME_GLOBAL_RELATIVE_ALT if it["relative"] else MSG.MAV_FRAME_GLOBAL,
            )
            out["param3" if it["command"] == 17 else "param1"] = float(it["p1"])
        else:
            out.update(frame=MSG.MAV_FRAME_MISSION)
            out["param1"], out["param2"], out["param3"], out["param4"] = it["p"]
        return out
