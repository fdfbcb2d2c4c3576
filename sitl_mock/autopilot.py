"""The ``px4`` and ``ardupilot`` personalities: a vehicle that behaves on the wire as that
firmware does for everything gcs-ilc touches (``docs/autopilots.md`` has every fact and its
source).

No sockets here. Like :class:`sitl_mock.vehicle.Vehicle` the server feeds decoded messages to
:meth:`Autopilot.handle` and calls :meth:`Autopilot.tick` with the wall time; unlike it, a
personality has its own vehicle clock (integer microseconds since boot) moved by
:meth:`Autopilot.advance_to`: in real time by the server, in lockstep by the stepping messages
themselves (each SET_POSITION_TARGET_LOCAL_NED and each TIMESYNC request advances it one step).
Within a step the inner loop runs as it would in real time: a 400 Hz tick (physics, the
firmware's send loop, failsafe and disarm timers) and P(z) samples on the ``sample_time_s``
grid.
"""

from __future__ import annotations

import math
import struct
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .config import MockConfig
from .dynamics import MeasurementNoise, unwrap_near, wrap_deg, wrap_rad
from .flight import HeadingPath, PositionLoop

TICK_US = 2500  # the inner loop: ArduCopter's 400 Hz main loop; PX4's estimator runs every 4th
TICK_PHASE_US = 1100  # ticks are not on the sample grid (the vehicle booted at its own time)
ESTIMATOR_EVERY = 4  # PX4: a 100 Hz estimator output (vehicle_attitude, local/global position)
PX4_STREAM_SLACK_US = 300  # MavlinkStream::update sends a little before the interval expires
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2: force
EARTH_RADIUS_M = 6378137.0
TAKEOFF_SPEED_M_S = 1.5
LAND_SPEED_M_S = 0.7
TOUCHDOWN_M = 0.05
REACHED_M = 0.1

MSG = mavlink
ATTITUDE = MSG.MAVLINK_MSG_ID_ATTITUDE
GLOBAL_POSITION_INT = MSG.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
LOCAL_POSITION_NED = MSG.MAVLINK_MSG_ID_LOCAL_POSITION_NED
EXTENDED_SYS_STATE = MSG.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
SYS_STATUS = MSG.MAVLINK_MSG_ID_SYS_STATUS
HOME_POSITION = MSG.MAVLINK_MSG_ID_HOME_POSITION
POSITION_TARGET_LOCAL_NED = MSG.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
ESTIMATED = (ATTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED)  # PX4: sent on a new sample

POS_IGNORE = 0x7
VEL_IGNORE = 0x38
ACC_IGNORE = 0x1C0
FORCE_SET = 0x200
YAW_IGNORE = 0x400
YAW_RATE_IGNORE = 0x800

ON_GROUND = MSG.MAV_LANDED_STATE_ON_GROUND
IN_AIR = MSG.MAV_LANDED_STATE_IN_AIR
TAKEOFF = MSG.MAV_LANDED_STATE_TAKEOFF
LANDING = MSG.MAV_LANDED_STATE_LANDING

GLOBAL_FRAMES = (
    MSG.MAV_FRAME_GLOBAL,
    MSG.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MSG.MAV_FRAME_GLOBAL_INT,
    MSG.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
)
RELATIVE_FRAMES = (MSG.MAV_FRAME_GLOBAL_RELATIVE_ALT, MSG.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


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
PX4_NEEDS_RC = ("MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED")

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

INT_TYPES = (
    MSG.MAV_PARAM_TYPE_INT8,
    MSG.MAV_PARAM_TYPE_UINT8,
    MSG.MAV_PARAM_TYPE_INT16,
    MSG.MAV_PARAM_TYPE_UINT16,
    MSG.MAV_PARAM_TYPE_INT32,
    MSG.MAV_PARAM_TYPE_UINT32,
)
REAL32, INT32, INT16, INT8 = (
    MSG.MAV_PARAM_TYPE_REAL32,
    MSG.MAV_PARAM_TYPE_INT32,
    MSG.MAV_PARAM_TYPE_INT16,
    MSG.MAV_PARAM_TYPE_INT8,
)

F32 = np.float32


def f32(x: float) -> float:
    return float(F32(x))


def wrap_2pi(x: float) -> float:
    w = math.fmod(x, 2.0 * math.pi)
    return w + 2.0 * math.pi if w < 0 else w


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


@dataclass
class _Upload:
    peer: tuple[int, int]
    count: int
    items: list
    next_seq: int
    last_request_wall: float
    retries: int = 0


@dataclass
class _Stream:
    default_us: int | None  # None: off by default
    interval_us: int | None
    last_sent_us: int = 0
    last_sample: int = -1  # PX4: the estimator sample last sent


class Autopilot:
    """What the two personalities share; subclasses hold the tables and the differences."""

    name = "autopilot"
    autopilot_id = MSG.MAV_AUTOPILOT_GENERIC
    home = (473977420, 85455940, 488.0)  # lat e7, lon e7, AMSL m
    nack = MSG.MAV_RESULT_FAILED  # how a refused command is ACKed
    unknown_stream_result = MSG.MAV_RESULT_UNSUPPORTED  # SET_MESSAGE_INTERVAL, unknown id

    def __init__(
        self,
        config: MockConfig,
        send: Callable[[object], None],
        now: float,
        trace: Callable[[int, int, float, float, float], None] | None = None,
    ):
        self.cfg = config
        self.send = send
        self.trace = trace
        self.mav = mavlink.MAVLink(
            None, srcSystem=config.system_id, srcComponent=config.component_id
        )
        self.stats: Counter = Counter()
        self.noise = MeasurementNoise(config.noise_std_deg, config.seed, False)
        self.t_us = 0
        self.sample_us = int(round(config.sample_time_s * 1e6))
        self.step_us = int(round((config.step_ms or config.sample_time_s * 1000.0) * 1000.0))
        self._next_plant_us = 0
        self._last_plant_us = 0
        self._next_tick_us = TICK_PHASE_US
        self._tick_index = 0
        self.params: OrderedDict[str, list] = OrderedDict(
            (k, [float(v), t]) for k, (v, t) in self.default_params().items()
        )
        self.path = HeadingPath(
            config.plant, config.initial_heading_deg, config.sample_time_s, self.yaw_limit_deg_s()
        )
        self.loop = PositionLoop()
        self.armed = False
        self.flying = False
        self.took_off_since_arming = False
        self.landed_since_us: int | None = 0
        self.armed_at_us = 0
        self.mode = self.boot_mode()
        self.hold_position = list(self.loop.position)
        self.hold_yaw_deg = self.path.heading_deg
        self.sp_position: list | None = None  # the commanded point (NED m), None: hold
        self.sp_velocity: list | None = None
        self.sp_yaw_deg: float | None = None
        self.sp_time_us: int | None = None  # vehicle time of the last accepted setpoint
        self.takeoff_z: float | None = None  # climbing to this z (NED) in a takeoff
        self.landing = False
        self._takeover_done = False
        self._text_id = 0
        self.mission: list[dict] = []
        self.mission_current = 0
        self._upload: _Upload | None = None
        self._param_until_us = -1
        self.streams: dict[int, _Stream] = {
            mid: _Stream(us, us) for mid, us in self.default_streams_us().items()
        }
        self._sample = 0  # PX4 estimator sample counter
        self._est = self._snapshot()
        self._reported_deg = self.path.heading_deg
        self._next_heartbeat = now
        self._heartbeat_due = False
        self._handlers = {
            "HEARTBEAT": lambda m, now: None,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "SET_MODE": self._on_set_mode,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item_int,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request_int,
            "MISSION_ACK": lambda m, now: None,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_SET_CURRENT": self._on_mission_set_current,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
        }

    # ------------------------------------------------------------------ tables (subclasses)
    def default_params(self) -> dict[str, tuple[float, int]]:
        raise NotImplementedError

    def default_streams_us(self) -> dict[int, int | None]:
        raise NotImplementedError

    def boot_mode(self) -> int:
        raise NotImplementedError

    def yaw_limit_deg_s(self) -> float:
        raise NotImplementedError

    def mode_name(self, mode: int | None = None) -> str:
        raise NotImplementedError

    # ------------------------------------------------------------------ clocks
    @property
    def sim_time_s(self) -> float:
        return self.t_us * 1e-6

    @property
    def time_boot_ms(self) -> int:
        return self.t_us // 1000

    @property
    def playing(self) -> bool:
        return False

    def param(self, name: str) -> float:
        return self.params[name][0]

    def advance_to(self, t_end_us: int) -> None:
        """Run the inner loop over [now, t_end_us): P(z) grid instants and 400 Hz ticks."""
        while True:
            te = min(self._next_plant_us, self._next_tick_us)
            if te >= t_end_us:
                break
            self.t_us = te
            if te == self._next_plant_us:
                self._plant_instant()
                self._next_plant_us += self.sample_us
            else:
                self._tick()
                self._next_tick_us += TICK_US
                self._tick_index += 1
        self.t_us = max(self.t_us, t_end_us)

    def step(self) -> None:
        """Lockstep: one step of ``--step-ms``."""
        self.stats["steps"] += 1
        self.advance_to(self.t_us + self.step_us)

    def next_event_us(self) -> int:
        """Vehicle time of the next thing that sends something (real-time wake-up)."""
        return min(self._next_plant_us, self._next_tick_us)

    def tick(self, now: float) -> None:
        """Wall-clock duties: heartbeat, mission-protocol retries."""
        if now >= self._next_heartbeat or self._heartbeat_due:
            self._heartbeat_due = False
            self._send_heartbeat()
            if now >= self._next_heartbeat:
                self._next_heartbeat = max(self._next_heartbeat + 1.0, now + 0.5)
        up = self._upload
        if up is not None and now - up.last_request_wall > self.cfg.mission_timeout_s:
            if up.retries >= self.cfg.mission_retries:
                self.stats["mission_upload_timeouts"] += 1
                self._upload = None
                self._mission_ack(up.peer, MSG.MAV_MISSION_OPERATION_CANCELLED)
            else:
                up.retries += 1
                self.stats["mission_request_retries"] += 1
                self._request_item(up, now)

    def next_wall_deadline(self) -> float:
        t = -math.inf if self._heartbeat_due else self._next_heartbeat
        if self._upload is not None:
            t = min(t, self._upload.last_request_wall + self.cfg.mission_timeout_s + 1e-3)
        return t

    # ------------------------------------------------------------------ the inner loop
    def _plant_instant(self) -> None:
        if not self.flying:
            self.path.reset(self.path.heading_deg)  # yaw setpoints discarded on the ground
        else:
            self.path.sample(unwrap_near(self._yaw_target_deg(), self.path.target_deg))
        self._last_plant_us = self.t_us
        self.stats["plant_samples"] += 1
        if self.trace is not None:
            y = self.path.y_now
            self.trace(self.t_us // 1000, -1, self.path.target_deg, y, y)

    def _tick(self) -> None:
        dt = TICK_US * 1e-6
        if self.flying:
            frac = (self.t_us - self._last_plant_us) / self.sample_us
            self.path.advance(min(frac, 1.0), dt)
            target, up, down = self._position_command(dt)
            self.loop.step(dt, target, up, down)
            self._check_flight_phase(target)
        else:
            self.path.rate_deg_s = 0.0
            self.loop.hold()
        self._timers()
        if self._tick_index % ESTIMATOR_EVERY == 0:
            self._sample += 1
            self._est = self._snapshot()
        self._send_streams()

    def _snapshot(self):
        """What the estimator publishes now: (t_us, heading_deg, yawrate_rad_s, pos, vel)."""
        reported = self.path.heading_deg + self.noise.sample()
        return (
            self.t_us,
            reported,
            math.radians(self.path.rate_deg_s),
            tuple(self.loop.position),
            tuple(self.loop.velocity),
        )

    def _yaw_target_deg(self) -> float:
        if self.guided_mode() and self.sp_yaw_deg is not None:
            return self.sp_yaw_deg
        return self.hold_yaw_deg

    def _position_command(self, dt: float):
        """The point the position loop flies to now, and the climb / descent speed limits."""
        up, down = 2.5, 1.5
        if self.takeoff_z is not None:
            p = self.hold_position
            return [p[0], p[1], self.takeoff_z], TAKEOFF_SPEED_M_S, down
        if self.landing:
            x, y, _ = self.land_point()
            return [x, y, 1.0], up, LAND_SPEED_M_S
        if self.guided_mode() and (self.sp_position is not None or self.sp_velocity is not None):
            p = list(self.sp_position if self.sp_position is not None else self.loop.position)
            if self.sp_velocity is not None and self.velocity_active():
                for i in range(3):
                    p[i] += self.sp_velocity[i] * dt
                self.sp_position = p
            return p, up, down
        return list(self.hold_position), up, down

    def land_point(self):
        return self.hold_position

    def _check_flight_phase(self, target) -> None:
        pos = self.loop.position
        if self.takeoff_z is not None and abs(pos[2] - self.takeoff_z) < REACHED_M:
            point = [self.hold_position[0], self.hold_position[1], self.takeoff_z]
            self.takeoff_z = None
            self.takeoff_complete()
            self.hold_position = point  # hold the takeoff point
        if (
            self.takeoff_z is None
            and pos[2] >= -TOUCHDOWN_M
            and target[2] > -TOUCHDOWN_M
            and self.loop.velocity[2] >= -0.05
        ):
            self._touchdown()

    def _touchdown(self) -> None:
        self.flying = False
        self.landing = False
        self.landed_since_us = self.t_us
        self.loop.hold()
        self.path.reset(self.path.heading_deg)
        self.stats["touchdowns"] += 1
        self.landed()

    def _start_flying(self) -> None:
        if not self.flying:
            self.flying = True
            self.took_off_since_arming = True
            self.landed_since_us = None
            self.path.reset(self.path.heading_deg)
            self.stats["takeoffs"] += 1

    def landed_state(self) -> int:
        if not self.flying:
            return ON_GROUND
        if self.landing:
            return LANDING
        if self.takeoff_z is not None:
            return TAKEOFF
        return IN_AIR

    # ------------------------------------------------------------------ mode hooks
    def guided_mode(self) -> bool:
        raise NotImplementedError

    def velocity_active(self) -> bool:
        return True

    def takeoff_complete(self) -> None:
        pass

    def landed(self) -> None:
        pass

    def _timers(self) -> None:
        raise NotImplementedError

    def _enter_hold(self) -> None:
        self.hold_position = list(self.loop.position)
        self.hold_yaw_deg = self.path.target_deg if self.flying else self.path.heading_deg

    def set_mode(self, mode: int, reason: str = "") -> None:
        if mode != self.mode:
            self.stats["mode_changes"] += 1
            self.mode = mode
            self._heartbeat_due = True

    def _disarm(self, reason: str) -> None:
        if self.armed:
            self.armed = False
            self.takeoff_z = None
            self.stats[f"disarms_{reason}"] += 1
            self._heartbeat_due = True

    # ------------------------------------------------------------------ dispatch
    def handle(self, msg, now: float) -> None:
        name = msg.get_type()
        handler = self._handlers.get(name)
        if handler is None:
            self.stats["rx_ignored_types"] += 1
            return
        if name not in ("PING", "TIMESYNC") and (
            getattr(msg, "target_system", 0) not in (0, self.cfg.system_id)
            or getattr(msg, "target_component", 0) not in (0, self.cfg.component_id)
        ):
            self.stats["rx_not_for_us"] += 1
            return
        handler(msg, now)

    @staticmethod
    def _peer(msg) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    def announce(self) -> None:
        self._send_heartbeat()

    def text(self, severity: int, text: str) -> None:
        """STATUSTEXT; longer than 50 bytes: chunks sharing an id (MAVLink 2 STATUSTEXT.id)."""
        self.stats["statustexts"] += 1
        raw = text.encode()
        if len(raw) <= 50:
            self.send(self.mav.statustext_encode(severity, raw))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # a full last chunk is followed by an empty one (no terminator)
        for seq, chunk in enumerate(chunks):
            self.send(self.mav.statustext_encode(severity, chunk, self._text_id, seq))

    # ------------------------------------------------------------------ telemetry
    def base_mode(self) -> int:
        base = MSG.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= MSG.MAV_MODE_FLAG_SAFETY_ARMED
        return base

    def system_status(self) -> int:
        return MSG.MAV_STATE_ACTIVE if self.armed else MSG.MAV_STATE_STANDBY

    def _heartbeat(self):
        return self.mav.heartbeat_encode(
            MSG.MAV_TYPE_QUADROTOR,
            self.autopilot_id,
            self.base_mode(),
            self.mode,
            self.system_status(),
        )

    def _send_heartbeat(self) -> None:
        self.send(self._heartbeat())

    def stamp_ms(self, mid: int) -> int:
        raise NotImplementedError

    def _latlon(self, north_m: float, east_m: float) -> tuple[int, int]:
        lat0, lon0 = self.home[0] * 1e-7, self.home[1] * 1e-7
        lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _state_for(self, mid: int):
        """(stamp_ms, heading_deg, yawrate, pos, vel) as the firmware reports it for ``mid``."""
        raise NotImplementedError

    def _message(self, mid: int):
        if mid == ATTITUDE:
            t, hdg, rate, _, _ = self._state_for(mid)
            return self.mav.attitude_encode(
                t, 0.0, 0.0, wrap_rad(math.radians(hdg)), 0.0, 0.0, rate
            )
        if mid == LOCAL_POSITION_NED:
            t, _, _, p, v = self._state_for(mid)
            return self.mav.local_position_ned_encode(t, p[0], p[1], p[2], v[0], v[1], v[2])
        if mid == GLOBAL_POSITION_INT:
            t, hdg, _, p, v = self._state_for(mid)
            lat, lon = self._latlon(p[0], p[1])
            return self.mav.global_position_int_encode(
                t,
                lat,
                lon,
                int(round((self.home[2] - p[2]) * 1000)),
                int(round(-p[2] * 1000)),
                int(round(v[0] * 100)),
                int(round(v[1] * 100)),
                int(round(v[2] * 100)),
                int(round(hdg % 360.0 * 100.0)) % 36000,
            )
        if mid == EXTENDED_SYS_STATE:
            return self.mav.extended_sys_state_encode(
                MSG.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
            )
        if mid == SYS_STATUS:
            sensors = 0x0020_002F
            return self.mav.sys_status_encode(
                sensors, sensors, sensors, 100, 12600, 100, 90, 0, 0, 0, 0, 0, 0
            )
        if mid == HOME_POSITION:
            return self.mav.home_position_encode(
                self.home[0],
                self.home[1],
                int(round(self.home[2] * 1000)),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                self.t_us,
            )
        if mid == POSITION_TARGET_LOCAL_NED:
            return self._position_target_message()
        if mid == MSG.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if mid == MSG.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if mid == MSG.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.mav.mission_current_encode(self.mission_current, self.mission_count())
        return None

    def _position_target_message(self):
        return None

    def _autopilot_version(self):
        raise NotImplementedError

    def _send_streams(self) -> None:
        for mid, s in self.streams.items():
            if s.interval_us is None or not self._due(mid, s):
                continue
            out = self._message(mid)
            if out is not None:
                self.send(out)
                self.stats[f"stream_{mid}"] += 1

    def _due(self, mid: int, s: _Stream) -> bool:
        raise NotImplementedError

    # ------------------------------------------------------------------ commands
    def _on_command(self, msg, now: float) -> None:
        self.stats["commands"] += 1
        is_int = msg.get_type() == "COMMAND_INT"
        p = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            float(msg.x) if is_int else msg.param5,
            float(msg.y) if is_int else msg.param6,
            msg.z if is_int else msg.param7,
        )
        frame = msg.frame if is_int else None
        handler = self.commands().get(msg.command)
        extra: list = []
        if handler is None:
            self.stats["commands_unsupported"] += 1
            result = MSG.MAV_RESULT_UNSUPPORTED
        else:
            try:
                result, extra = handler(p, frame, msg)
            except (ValueError, OverflowError):
                self.stats["invalid_values"] += 1
                result = MSG.MAV_RESULT_DENIED
        if result != MSG.MAV_RESULT_ACCEPTED:
            self.stats[f"command_{msg.command}_result_{result}"] += 1
        self.send(
            self.mav.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        for out in extra:
            self.send(out)

    def commands(self) -> dict:
        return {
            MSG.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            MSG.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            MSG.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p, f, m: (
                MSG.MAV_RESULT_ACCEPTED,
                [self._autopilot_version()],
            ),
            MSG.MAV_CMD_GET_HOME_POSITION: lambda p, f, m: (
                MSG.MAV_RESULT_ACCEPTED,
                [self._message(HOME_POSITION)],
            ),
            MSG.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            MSG.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            MSG.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            MSG.MAV_CMD_NAV_LAND: self._cmd_land,
            MSG.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            MSG.MAV_CMD_MISSION_START: self._cmd_mission_start,
        }

    def _cmd_set_message_interval(self, p, frame, msg):
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return MSG.MAV_RESULT_DENIED, []
        mid = int(round(p[0]))
        s = self.streams.get(mid)
        if s is None:
            return self.unknown_stream_result, []
        if p[1] < 0:
            s.interval_us = None
        elif p[1] == 0:
            s.interval_us = s.default_us
        else:
            s.interval_us = max(int(p[1]), 1000)
        s.last_sent_us = self.t_us - (s.interval_us or 0)
        self.stats["message_intervals_set"] += 1
        return MSG.MAV_RESULT_ACCEPTED, []

    def _cmd_request_message(self, p, frame, msg):
        if not math.isfinite(p[0]):
            return MSG.MAV_RESULT_DENIED, []
        out = self._message(int(round(p[0])))
        if out is None:
            return MSG.MAV_RESULT_UNSUPPORTED, []
        return MSG.MAV_RESULT_ACCEPTED, [out]

    def _cmd_do_set_mode(self, p, frame, msg):
        raise NotImplementedError

    def _cmd_arm_disarm(self, p, frame, msg):
        if not math.isfinite(p[0]):
            raise ValueError("arm: NaN")
        forced = int(round(p[1])) == FORCE_MAGIC if math.isfinite(p[1]) else False
        if p[0] >= 0.5:
            if self.armed:
                return MSG.MAV_RESULT_ACCEPTED, []
            refusal = None if forced else self.arming_refusal()
            if refusal is not None:
                self.text(MSG.MAV_SEVERITY_CRITICAL, refusal)
                return self.nack, []
            self.armed = True
            self.armed_at_us = self.t_us
            self.took_off_since_arming = False
            self.landed_since_us = self.t_us
            self.stats["arms"] += 1
            self._heartbeat_due = True
            self.armed_now()
            return MSG.MAV_RESULT_ACCEPTED, []
        if not self.armed:
            return MSG.MAV_RESULT_ACCEPTED, []
        if self.flying and not forced:  # mock choice: no disarm in the air unless forced
            return self.nack, []
        self._disarm("command")
        if self.flying:
            self.flying = False  # forced in the air: it falls; the mock puts it on the ground
            self.loop.position[2] = 0.0
            self.loop.hold()
        return MSG.MAV_RESULT_ACCEPTED, []

    def arming_refusal(self) -> str | None:
        raise NotImplementedError

    def armed_now(self) -> None:
        pass

    def _cmd_takeoff(self, p, frame, msg):
        raise NotImplementedError

    def _cmd_land(self, p, frame, msg):
        raise NotImplementedError

    def _cmd_rtl(self, p, frame, msg):
        raise NotImplementedError

    def _cmd_mission_start(self, p, frame, msg):
        raise NotImplementedError

    def _on_set_mode(self, msg, now: float) -> None:
        if msg.target_system not in (0, self.cfg.system_id):
            return
        self.set_mode_request(msg.custom_mode)

    def set_mode_request(self, custom_mode: int) -> int:
        raise NotImplementedError

    # ------------------------------------------------------------------ setpoints
    def _on_setpoint(self, msg, now: float) -> None:
        self.stats["setpoints"] += 1
        self.accept_setpoint(msg)
        if self.cfg.lockstep:
            self.step()

    def accept_setpoint(self, msg) -> None:
        raise NotImplementedError

    def _store_setpoint(self, pos, vel, yaw_rad) -> None:
        self.sp_position = pos
        self.sp_velocity = vel
        if yaw_rad is not None:
            self.sp_yaw_deg = unwrap_near(math.degrees(yaw_rad), self.path.target_deg)
        self.sp_time_us = self.t_us

    # ------------------------------------------------------------------ small services
    def _on_timesync(self, msg, now: float) -> None:
        if msg.tc1 != 0:
            return
        self.send(self.mav.timesync_encode(self.t_us * 1000, msg.ts1))
        if self.cfg.lockstep:
            self.step()

    def _on_ping(self, msg, now: float) -> None:
        if msg.target_system == 0:
            self.send(
                self.mav.ping_encode(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )

    def _on_request_data_stream(self, msg, now: float) -> None:
        pass

    # ------------------------------------------------------------------ parameters
    def _param_value(self, index: int):
        name = list(self.params)[index]
        value, ptype = self.params[name]
        return self.mav.param_value_encode(
            name.encode(), self.encode_param(value, ptype), ptype, len(self.params), index
        )

    def encode_param(self, value: float, ptype: int) -> float:
        return float(value)

    def decode_param(self, value: float, ptype: int) -> float:
        return float(value)

    @staticmethod
    def _param_name(msg) -> str:
        pid = msg.param_id
        return pid if isinstance(pid, str) else pid.decode(errors="replace")

    def _on_param_request_list(self, msg, now: float) -> None:
        self.stats["param_lists"] += 1
        self._param_until_us = self.t_us + len(self.params) * TICK_US
        for i in range(len(self.params)):
            self.send(self._param_value(i))

    def _on_param_request_read(self, msg, now: float) -> None:
        names = list(self.params)
        pid = self._param_name(msg)
        if 0 <= msg.param_index < len(names):
            self.send(self._param_value(msg.param_index))
        elif pid in names:
            self.send(self._param_value(names.index(pid)))

    def _on_param_set(self, msg, now: float) -> None:
        names = list(self.params)
        pid = self._param_name(msg)
        if pid not in names:
            self.stats["param_set_unknown"] += 1
            return
        ptype = self.params[pid][1]
        value = self.decode_param(msg.param_value, ptype)
        if math.isfinite(value):
            self.params[pid][0] = float(int(value)) if ptype in INT_TYPES else f32(value)
            self.stats["params_set"] += 1
            self.param_changed(pid)
        self.send(self._param_value(names.index(pid)))

    def param_changed(self, name: str) -> None:
        pass

    # ------------------------------------------------------------------ missions
    def mission_count(self) -> int:
        return len(self.mission)

    def max_mission_items(self) -> int:
        return 2000

    def _mission_ack(self, peer, result: int, mission_type: int = 0) -> None:
        self.send(self.mav.mission_ack_encode(peer[0], peer[1], result, mission_type))

    def _request_item(self, up: _Upload, now: float) -> None:
        up.last_request_wall = now
        self.send(self.mav.mission_request_int_encode(up.peer[0], up.peer[1], up.next_seq))

    def _on_mission_count(self, msg, now: float) -> None:
        peer = self._peer(msg)
        if msg.mission_type != MSG.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(peer, MSG.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        self.stats["mission_uploads_started"] += 1
        if msg.count > self.max_mission_items():
            self._mission_ack(peer, MSG.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self.clear_mission()
            self._upload = None
            self._mission_ack(peer, MSG.MAV_MISSION_ACCEPTED)
            return
        self._upload = _Upload(peer, msg.count, [], 0, now)
        self._request_item(self._upload, now)

    def _on_mission_item_int(self, msg, now: float) -> None:
        up = self._upload
        peer = self._peer(msg)
        if msg.mission_type != MSG.MAV_MISSION_TYPE_MISSION:
            return
        if up is None or peer != up.peer:
            if self.mission and msg.seq == self.mission_count() - 1:  # our final ACK was lost
                self._mission_ack(peer, MSG.MAV_MISSION_ACCEPTED)
            else:
                self.stats["mission_items_unexpected"] += 1
            return
        if msg.seq >= up.count or msg.seq > up.next_seq:
            self.stats["out_of_range_seq"] += 1
            return
        if msg.seq < up.next_seq:
            self.stats["mission_items_duplicate"] += 1
            self._request_item(up, now)
            return
        result, item = self.parse_item(msg)
        if result != MSG.MAV_MISSION_ACCEPTED:
            self._upload = None
            self.stats["mission_uploads_refused"] += 1
            self._mission_ack(peer, result)
            return
        up.items.append(item)
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            self._request_item(up, now)
            return
        self.mission = up.items
        self.mission_current = 0
        self._upload = None
        self.stats["mission_uploads_completed"] += 1
        self._mission_ack(peer, MSG.MAV_MISSION_ACCEPTED)

    def _on_mission_request_list(self, msg, now: float) -> None:
        peer = self._peer(msg)
        n = self.mission_count() if msg.mission_type == MSG.MAV_MISSION_TYPE_MISSION else 0
        self.stats["mission_downloads_started"] += 1
        self.send(self.mav.mission_count_encode(peer[0], peer[1], n, msg.mission_type))

    def _on_mission_request_int(self, msg, now: float) -> None:
        peer = self._peer(msg)
        if msg.mission_type != MSG.MAV_MISSION_TYPE_MISSION or msg.seq >= self.mission_count():
            self.stats["out_of_range_seq"] += 1
            return
        f = self.format_item(msg.seq)
        self.stats["mission_items_sent"] += 1
        self.send(
            self.mav.mission_item_int_encode(
                peer[0],
                peer[1],
                msg.seq,
                f["frame"],
                f["command"],
                f["current"],
                f["autocontinue"],
                f["param1"],
                f["param2"],
                f["param3"],
                f["param4"],
                f["x"],
                f["y"],
                f["z"],
            )
        )

    def _on_mission_clear_all(self, msg, now: float) -> None:
        if msg.mission_type in (MSG.MAV_MISSION_TYPE_MISSION, MSG.MAV_MISSION_TYPE_ALL):
            self.clear_mission()
        self._upload = None
        self._mission_ack(self._peer(msg), MSG.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _on_mission_set_current(self, msg, now: float) -> None:
        if msg.seq >= self.mission_count():
            self.stats["out_of_range_seq"] += 1
            return
        self.mission_current = msg.seq
        self.send(self.mav.mission_current_encode(msg.seq, self.mission_count()))

    def clear_mission(self) -> None:
        self.mission = []
        self.mission_current = 0

    def parse_item(self, msg) -> tuple[int, dict | None]:
        raise NotImplementedError

    def format_item(self, seq: int) -> dict:
        raise NotImplementedError


# ====================================================================================== PX4
class Px4(Autopilot):
    """PX4 (multicopter): OFFBOARD, AUTO.*, offboard-loss failsafe, bytewise parameters."""

    name = "px4"
    autopilot_id = MSG.MAV_AUTOPILOT_PX4
    nack = MSG.MAV_RESULT_TEMPORARILY_REJECTED
    unknown_stream_result = MSG.MAV_RESULT_FAILED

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

    def mode_name(self, mode=None):
        return PX4_MODE_NAMES.get(self.mode if mode is None else mode, "?")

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

    def _position_target_message(self):
        if self.flying and self.guided_mode() and self.sp_position is not None:
            p = self.sp_position
            yaw = math.radians(wrap_deg(self._yaw_target_deg()))
            return self.mav.position_target_local_ned_encode(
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
        if mode != self.mode:
            self._enter_hold()
            if mode == PX4_MODES["OFFBOARD"]:  # holds until the next setpoint arrives
                self.sp_position = self.sp_velocity = self.sp_yaw_deg = None
            self.landing = mode == PX4_MODES["AUTO.LAND"] and self.flying
            if mode != PX4_MODES["AUTO.TAKEOFF"]:
                self.takeoff_z = None
            if mode == PX4_MODES["AUTO.RTL"] and self.flying:
                self.hold_position = [0.0, 0.0, self.loop.position[2]]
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

    def _cmd_do_set_mode(self, p, frame, msg):
        if not int(p[0]) & MSG.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MSG.MAV_RESULT_UNSUPPORTED, []
        main, sub = int(p[1]), int(p[2]) if int(p[1]) == 4 else 0
        return self.set_mode_request(px4_mode(main, sub)), []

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

    def _cmd_land(self, p, frame, msg):
        return self.set_mode_request(PX4_MODES["AUTO.LAND"]), []

    def _cmd_rtl(self, p, frame, msg):
        return self.set_mode_request(PX4_MODES["AUTO.RTL"]), []

    def _cmd_mission_start(self, p, frame, msg):
        return self.set_mode_request(PX4_MODES["AUTO.MISSION"]), []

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
    def accept_setpoint(self, msg):
        if msg.coordinate_frame != MSG.MAV_FRAME_LOCAL_NED:
            self.stats["setpoints_refused_frame"] += 1
            self.text(
                MSG.MAV_SEVERITY_CRITICAL,
                "SET_POSITION_TARGET_LOCAL_NED coordinate frame "
                f"{msg.coordinate_frame} unsupported",
            )
            return
        m = msg.type_mask
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        fields = [math.nan if m & (1 << i) else vals[i] for i in range(9)]
        pos, vel, acc = fields[0:3], fields[3:6], fields[6:9]
        has = [any(math.isfinite(c) for c in g) for g in (pos, vel, acc)]
        if has[2] and m & FORCE_SET:
            self.text(
                MSG.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED force not supported"
            )
            return
        if not any(has):
            self.stats["setpoints_invalid"] += 1
            self.text(MSG.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED invalid")
            return
        yaw = None if m & YAW_IGNORE else msg.yaw
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        self.sp_time_us = self.t_us  # offboard_control_mode: proof of life in any mode
        if self.mode != PX4_MODES["OFFBOARD"]:
            return  # the trajectory setpoint is only published in OFFBOARD
        cur = self.loop.position if self.sp_position is None else self.sp_position
        new_pos = [pos[i] if math.isfinite(pos[i]) else cur[i] for i in range(3)]
        new_vel = [v if math.isfinite(v) else 0.0 for v in vel] if has[1] else None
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
        if (
            self.cfg.takeover_at_s is not None
            and not self._takeover_done
            and t >= self.cfg.takeover_at_s * 1e6
        ):
            self._takeover_done = True
            self.stats["takeovers"] += 1
            self.set_mode(PX4_MODES["POSCTL"], "pilot")

    def land_point(self):
        return self.hold_position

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


# ================================================================================ ArduPilot
class ArduPilot(Autopilot):
    """ArduCopter: GUIDED, NAV_TAKEOFF, no position-target timeout, seq 0 = home."""

    name = "ardupilot"
    autopilot_id = MSG.MAV_AUTOPILOT_ARDUPILOTMEGA
    home = (-353632620, 1491652370, 584.0)  # ArduPilot SITL's default (CMAC, Canberra)
    nack = MSG.MAV_RESULT_FAILED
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

    def mode_name(self, mode=None):
        return AP_MODE_NAMES.get(self.mode if mode is None else mode, "?")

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
        return (
            self.t_us // 1000,
            self.path.heading_deg + self.noise.sample(),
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

    def _position_target_message(self):
        if not (self.guided_mode() and self.sp_position is not None):
            return None
        p = self.sp_position
        return self.mav.position_target_local_ned_encode(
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
            self.landing = mode == AP_MODES["LAND"] and self.flying
            if mode == AP_MODES["RTL"] and self.flying:
                self.hold_position = [0.0, 0.0, self.loop.position[2]]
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

    def _cmd_do_set_mode(self, p, frame, msg):
        if not int(p[0]) & MSG.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MSG.MAV_RESULT_UNSUPPORTED, []
        return self.set_mode_request(int(p[1])), []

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

    def _cmd_land(self, p, frame, msg):
        return self.set_mode_request(AP_MODES["LAND"]), []

    def _cmd_rtl(self, p, frame, msg):
        return self.set_mode_request(AP_MODES["RTL"]), []

    def _cmd_mission_start(self, p, frame, msg):
        return self.set_mode_request(AP_MODES["AUTO"]), []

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

    def landed_state(self):
        if not self.flying:
            return ON_GROUND
        if self.landing:
            return LANDING
        if self.takeoff_z is not None:
            return TAKEOFF
        return IN_AIR

    def landed(self):
        if self.mode_name() in ("LAND", "RTL"):  # mode_land.cpp: disarm on landing (not verified)
            self._disarm("landed")

    def _timers(self):
        t = self.t_us
        delay = self.param("DISARM_DELAY")
        if self.armed and not self.flying and delay > 0 and self.landed_since_us is not None:
            if t - self.landed_since_us >= delay * 1e6:
                self._disarm("disarm_delay")
        if (
            self.cfg.takeover_at_s is not None
            and not self._takeover_done
            and t >= self.cfg.takeover_at_s * 1e6
        ):
            self._takeover_done = True
            self.stats["takeovers"] += 1
            self.set_mode(AP_MODES["LOITER"], "pilot")

    # --- missions (AP_Mission): seq 0 is home
    LOCATION_CMDS = (16, 17, 19, 21, 22)
    OTHER_CMDS = (20, 112, 115, 177, 178)

    def mission_count(self):
        return max(len(self.mission), 1)

    def clear_mission(self):
        self.mission = []
        self.mission_current = 0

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


PERSONALITIES = {"px4": Px4, "ardupilot": ArduPilot}
