"""The mock vehicle's behaviour: modes, arming, commands, the mission store and telemetry.

No sockets here. The server feeds decoded pymavlink messages to :meth:`Vehicle.handle` with the
wall-clock time, calls :meth:`Vehicle.tick` for timed duties (heartbeat, rates, timeouts; the
offboard timeout counts vehicle time in lockstep) and :meth:`Vehicle.step` for plant steps;
every outgoing message goes through the ``send`` callable given at construction. Wire
contract: ``docs/vehicle-protocol.md``; this module's choices: ``docs/sitl-mock.md``.
"""

from __future__ import annotations

import math
import struct
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from .autopilot import names_its_step, step_in_order
from .config import MockConfig
from .dynamics import HeadingDynamics, MeasurementNoise, unwrap_near, wrap_deg, wrap_rad
from .mavlink_peer import MavlinkPeer, MissionUpload

# PX4 custom modes: main << 16 | sub << 24.
POSCTL = 3 << 16
AUTO_LOITER = 4 << 16 | 3 << 24
AUTO_MISSION = 4 << 16 | 4 << 24
OFFBOARD = 6 << 16
MODE_NAMES = {
    POSCTL: "POSCTL",
    AUTO_LOITER: "AUTO.LOITER",
    AUTO_MISSION: "AUTO.MISSION",
    OFFBOARD: "OFFBOARD",
}

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM = 473977420, 85455940, 488000  # PX4 SITL's Zurich home
YAW_IGNORE = 1024
DEDUP_WINDOW_S = 1.0
_ATTITUDE = mavlink.MAVLink_attitude_message
_POSITION_TARGET = mavlink.MAVLink_position_target_local_ned_message
# Commands that change state are de-duplicated; requests are simply answered again.
STATEFUL_COMMANDS = (
    mavlink.MAV_CMD_DO_SET_MODE,
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
    mavlink.MAV_CMD_MISSION_START,
)
ITEM_X_SCALE = 1e-7  # MISSION_ITEM_INT.x is heading in 1e-7 deg
HISTORY_STEPS = 100_000  # past steps whose telemetry can be requested again (lossy links)
HISTORIC_IDS = (
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT,
)

# Default streams on the wall clock, message id -> interval s (None: off until requested).
DEFAULT_INTERVALS_S = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: None,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: None,  # ATTITUDE goes out at every plant step anyway
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: None,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: None,
}

PARAMS = {  # a few read-only parameters so that parameter-hungry clients finish their download
    "MAV_SYS_ID": (1.0, mavlink.MAV_PARAM_TYPE_INT32),
    "MAV_TYPE": (2.0, mavlink.MAV_PARAM_TYPE_INT32),
    "COM_OF_LOSS_T": (1.0, mavlink.MAV_PARAM_TYPE_REAL32),
}


@dataclass(frozen=True)
class MissionItem:
    """A stored MISSION_ITEM_INT, kept verbatim so a download returns what was uploaded."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @property
    def heading_deg(self) -> float:
        return wrap_deg(self.x * ITEM_X_SCALE)


class Vehicle(MavlinkPeer):
    """One PX4-like vehicle around a :class:`HeadingDynamics`."""

    #: (message class, values in its constructor's order) -> on the wire as ``send`` would
    #: send ``cls(*values)``: set by the server (``Server._send_fields``); None: through send
    send_fields: Callable[[type, tuple], None] | None = None

    def _send_values(self, cls, values: tuple) -> None:
        """A per-step report given as its class and values (``send_fields``, else ``send``)."""
        send_fields = self.send_fields
        if send_fields is None:
            self.send(cls(*values))
        else:
            send_fields(cls, values)

    def __init__(
        self,
        config: MockConfig,
        send: Callable[[object], None],
        now: float,
        trace: Callable[[int, int, float, float, float], None] | None = None,
    ):
        super().__init__(config, send, now, trace)
        self.dyn = HeadingDynamics(config.plant, config.initial_heading_deg)
        self.noise = MeasurementNoise(config.noise_std_deg, config.seed, config.noise_frozen)
        self.mode = AUTO_LOITER
        self.armed = False
        self.hold_target_deg = self.dyn.h0_deg
        self.setpoint_deg: float | None = None
        self.setpoint_wall = -math.inf
        self._setpoint_step: int | None = None  # plant steps made when the last setpoint came
        self._unwrap_ref = self.dyn.h0_deg
        self.playback_index: int | None = None
        self._reported_deg = self.dyn.h0_deg
        self._last_heading_deg = self.dyn.h0_deg
        self._takeover_done = False
        # last state-changing command per sender: (key, wall time, state epoch after it, replies)
        self._last_command: dict[tuple[int, int], tuple[bytes, float, int, list]] = {}
        self.epoch = 0  # bumped by every change of mode, arming, playback or mission
        self._intervals = dict(DEFAULT_INTERVALS_S)
        self._history: OrderedDict[int, tuple] = OrderedDict()  # time_boot_ms -> step record
        self._next_due = {mid: now for mid in self._intervals}
        self.sample_time_ms = config.sample_time_s * 1000.0
        self._handlers = {
            "HEARTBEAT": self._ignore,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item_int,
            "MISSION_ITEM": self._on_mission_item_float,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request_int,
            "MISSION_REQUEST": self._on_mission_request_float,
            "MISSION_ACK": self._on_mission_ack,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_SET_CURRENT": self._on_mission_set_current,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
        }
        self._commands = {
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_MISSION_START: self._cmd_mission_start,
        }

    # ------------------------------------------------------------------ clocks
    @property
    def time_boot_ms(self) -> int:
        """The vehicle clock: plant steps times the sample time (the simulated time)."""
        return int(round(self.dyn.steps * self.sample_time_ms))

    @property
    def sim_time_s(self) -> float:
        return self.dyn.steps * self.cfg.sample_time_s

    @property
    def playing(self) -> bool:
        return self.playback_index is not None

    def setpoint_stale(self, now: float) -> bool:
        """No setpoint for longer than ``offboard_timeout_s``: on the vehicle clock in lockstep,
        as PX4's COM_OF_LOSS_T (``hrt_absolute_time``) and ArduPilot's GUID_TIMEOUT
        (``AP_HAL::millis``) count the simulator's time in lockstep SITL (docs/autopilots.md,
        "Setpoint timeouts"); on the wall clock in real time. In lockstep the clock stands still
        while no step comes, so a ground station slowed or paused keeps OFFBOARD."""
        if not self.cfg.lockstep:
            return now - self.setpoint_wall > self.cfg.offboard_timeout_s
        if self._setpoint_step is None:
            return True
        age_ms = (self.dyn.steps - self._setpoint_step) * self.sample_time_ms
        return age_ms > self.cfg.offboard_timeout_s * 1000.0 + 1e-6

    def tick(self, now: float) -> None:
        """Timed duties: heartbeat, streams and mission-protocol retries on the wall clock; the
        offboard timeout (:meth:`setpoint_stale`)."""
        self._heartbeat_on_time(now)
        for mid, interval in self._intervals.items():
            if interval is not None and now >= self._next_due[mid]:
                self._send_message_id(mid)
                self._next_due[mid] = max(self._next_due[mid] + interval, now + interval / 2)
        if self.mode == OFFBOARD and self.setpoint_stale(now):
            self.stats["offboard_timeouts"] += 1
            self._set_mode(AUTO_LOITER)
        self._retry_mission_request(now)

    def next_wall_deadline(self) -> float:
        """The earliest wall time at which :meth:`tick` has something to do."""
        t = super().next_wall_deadline()
        for mid, interval in self._intervals.items():
            if interval is not None:
                t = min(t, self._next_due[mid])
        if self.mode == OFFBOARD and not self.cfg.lockstep:  # lockstep: due only at a step
            t = min(t, self.setpoint_wall + self.cfg.offboard_timeout_s + 1e-3)
        return t

    def target_for_next_step(self) -> float:
        if self.mode == AUTO_MISSION and self.playing:
            item = self.mission[self.playback_index]
            return unwrap_near(item.heading_deg, self._unwrap_ref)
        if self.mode == OFFBOARD and self.setpoint_deg is not None:
            return self.setpoint_deg
        return self.hold_target_deg

    def step(self) -> None:
        """One plant sample on the vehicle clock, and the per-step telemetry."""
        k = self.playback_index if self.playing and self.mode == AUTO_MISSION else None
        target = self.target_for_next_step()
        prev = self.dyn.heading_deg
        heading = self.dyn.step(target)
        self._unwrap_ref = target
        self.hold_target_deg = target
        self.stats["steps"] += 1
        self._reported_deg = heading + self.noise.sample(k)
        t_ms = self.time_boot_ms
        yawspeed = math.radians(heading - prev) / self.cfg.sample_time_s
        yaw = wrap_rad(math.radians(self._reported_deg))
        self._send_values(_ATTITUDE, (t_ms, 0.0, 0.0, yaw, 0.0, 0.0, yawspeed))
        self._send_values(_POSITION_TARGET, self._position_target_values(t_ms, target))
        if self.cfg.heading_e7:  # opt-in: the reported heading at 1e-7 deg, beyond float32
            self.send(
                self.mav.named_value_int_encode(
                    t_ms, b"hdg_e7", int(round(wrap_deg(self._reported_deg) * 1e7))
                )
            )
        self._history[t_ms] = (yaw, yawspeed, target, k)
        if len(self._history) > HISTORY_STEPS:
            self._history.popitem(last=False)
        if self.trace is not None:
            self.trace(t_ms, -1 if k is None else k, target, heading, self._reported_deg)
        if k is not None:
            self.send(
                self.mav.mission_current_encode(k, len(self.mission), mavlink.MISSION_STATE_ACTIVE)
            )
            self.send(self.mav.named_value_int_encode(t_ms, b"ilc_seq", k))
            if k + 1 >= len(self.mission):
                self.send(self.mav.mission_item_reached_encode(k))
                self.playback_index = None
                self.stats["playbacks_completed"] += 1
                self._set_mode(AUTO_LOITER)
            else:
                self.playback_index = k + 1
                self.mission_current = k + 1
        if (
            self.cfg.takeover_at_s is not None
            and not self._takeover_done
            and self.sim_time_s >= self.cfg.takeover_at_s - 1e-9
        ):
            self._takeover_done = True
            self.stats["takeovers"] += 1
            self.hold_target_deg = self.dyn.heading_deg
            self._set_mode(POSCTL)

    # ------------------------------------------------------------------ dispatch
    def _ignore(self, msg, now):
        pass

    # ------------------------------------------------------------------ telemetry
    def _send_heartbeat(self) -> None:
        self.send(self._heartbeat())

    def _heartbeat(self):
        """The HEARTBEAT of now: the 1 Hz one and the one REQUEST_MESSAGE asks for alike."""
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, self.mode, status
        )

    def _position_target(self, t_ms: int, target_deg: float):
        return _POSITION_TARGET(*self._position_target_values(t_ms, target_deg))

    def _position_target_values(self, t_ms: int, target_deg: float) -> tuple:
        """POSITION_TARGET_LOCAL_NED's values (its constructor's order) for ``target_deg``."""
        return (
            t_ms,
            mavlink.MAV_FRAME_LOCAL_NED,
            0x9F8,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            wrap_rad(math.radians(target_deg)),
            0.0,
        )

    def _home(self):
        return self.mav.home_position_encode(
            HOME_LAT_E7,
            HOME_LON_E7,
            HOME_ALT_MM,
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self.time_boot_ms * 1000,
        )

    def _message(self, mid: int):
        """The message with id ``mid`` as it is now, or None if the vehicle does not provide it."""
        t_ms = self.time_boot_ms
        if mid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            hdg = int(round(self._reported_deg % 360.0 * 100.0)) % 36000
            return self.mav.global_position_int_encode(
                t_ms, HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM, 0, 0, 0, 0, hdg
            )
        if mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            return self._sys_status()
        if mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home()
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return self.mav.attitude_encode(
                t_ms, 0.0, 0.0, wrap_rad(math.radians(self._reported_deg)), 0.0, 0.0, 0.0
            )
        if mid == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            return self._position_target(t_ms, self.hold_target_deg)
        if mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = (
                mavlink.MAV_LANDED_STATE_IN_AIR
                if self.armed
                else mavlink.MAV_LANDED_STATE_ON_GROUND
            )
            return self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.mav.autopilot_version_encode(
                CAPABILITIES,
                0x010E0000 | 0xFF,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                0x5157_4D4F_434B_0001,
            )
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if mid == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.mav.mission_current_encode(self.mission_current, len(self.mission))
        return None

    def _send_message_id(self, mid: int) -> bool:
        msg = self._message(mid)
        if msg is None:
            return False
        self.send(msg)
        return True

    # ------------------------------------------------------------------ modes
    def _set_mode(self, mode: int) -> None:
        if mode != self.mode:
            self.epoch += 1
            self.stats["mode_changes"] += 1
            if self.mode == AUTO_MISSION and self.playing:
                self.playback_index = None
                self.stats["playbacks_interrupted"] += 1
            if (
                mode in (AUTO_LOITER, POSCTL)
                and self.mode == OFFBOARD
                and self.setpoint_deg is not None
            ):
                self.hold_target_deg = self.dyn.target_deg
            self.mode = mode
            self._heartbeat_due = True  # announce soon (after the COMMAND_ACK), as PX4 does

    def _start_playback(self) -> None:
        self.epoch += 1
        self.playback_index = 0
        self.mission_current = 0
        self.stats["playbacks_started"] += 1
        self.mode = AUTO_MISSION
        self._heartbeat_due = True

    # ------------------------------------------------------------------ commands
    def _on_command(self, msg, now: float) -> None:
        self.stats["commands"] += 1
        peer = self._peer(msg)
        params = self._command_params(msg)
        key = struct.pack("<H7d", msg.command, *params)
        last = self._last_command.get(peer)
        if (
            last is not None
            and last[0] == key
            and now - last[1] <= DEDUP_WINDOW_S
            and last[2] == self.epoch
        ):
            # A retransmit (MAVSDK leaves confirmation at 0): same command and parameters as
            # this sender's previous state-changing one, within the window, and no change of
            # state since. The same command after a change of state (the next trial's
            # MISSION_START, however soon in lockstep) runs again.
            self.stats["commands_deduplicated"] += 1
            for out in last[3]:
                self.send(out)
            return
        handler = self._commands.get(msg.command)
        if handler is None:
            self.stats["commands_unsupported"] += 1
            result = mavlink.MAV_RESULT_UNSUPPORTED
            replies = [self._ack(msg, result)]
        else:
            try:
                result, extra = handler(params, msg, now)
            except (ValueError, OverflowError):  # NaN or absurd parameters
                self.stats["invalid_values"] += 1
                result, extra = mavlink.MAV_RESULT_DENIED, []
            replies = [self._ack(msg, result)] + extra
        if msg.command in STATEFUL_COMMANDS and result == mavlink.MAV_RESULT_ACCEPTED:
            # Only what ran is remembered: a refused command changed nothing, and the same
            # command sent again (OFFBOARD once setpoints flow) must be judged afresh.
            self._last_command[peer] = (key, now, self.epoch, replies)
        for out in replies:
            self.send(out)

    def _ack(self, msg, result: int):
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.stats[f"command_{msg.command}_result_{result}"] += 1
        return self.mav.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _cmd_request_message(self, p, msg, now):
        if not math.isfinite(p[0]):
            return mavlink.MAV_RESULT_DENIED, []
        mid = int(p[0])
        if mid in HISTORIC_IDS and math.isfinite(p[1]) and p[1] > 0:
            return self._historic_message(mid, p[1])
        out = self._message(mid)
        if out is None:
            return mavlink.MAV_RESULT_UNSUPPORTED, []
        return mavlink.MAV_RESULT_ACCEPTED, [out]

    def _historic_message(self, mid: int, time_boot_ms: float):
        """Extension for lossy links: REQUEST_MESSAGE(id, p2 = time_boot_ms of a past step)
        sends that step's ATTITUDE / POSITION_TARGET_LOCAL_NED / NAMED_VALUE_INT ilc_seq again,
        exactly as it was (the time is snapped to the step grid: float32 params)."""
        t_ms = int(round(round(time_boot_ms / self.sample_time_ms) * self.sample_time_ms))
        rec = self._history.get(t_ms)
        if rec is None:
            return mavlink.MAV_RESULT_DENIED, []
        yaw, yawspeed, target, k = rec
        self.stats["historic_requests"] += 1
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            out = self.mav.attitude_encode(t_ms, 0.0, 0.0, yaw, 0.0, 0.0, yawspeed)
        elif mid == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            out = self._position_target(t_ms, target)
        elif k is None:
            return mavlink.MAV_RESULT_DENIED, []  # not a playback step: no ilc_seq
        else:
            out = self.mav.named_value_int_encode(t_ms, b"ilc_seq", k)
        return mavlink.MAV_RESULT_ACCEPTED, [out]

    def _cmd_request_capabilities(self, p, msg, now):
        version = self._message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        return mavlink.MAV_RESULT_ACCEPTED, [version]

    def _cmd_get_home(self, p, msg, now):
        return mavlink.MAV_RESULT_ACCEPTED, [self._home()]

    def _cmd_set_message_interval(self, p, msg, now):
        mid, interval_us = p[0], p[1]
        if not (math.isfinite(mid) and math.isfinite(interval_us)):
            return mavlink.MAV_RESULT_DENIED, []
        mid = int(mid)
        if mid not in self._intervals:
            return mavlink.MAV_RESULT_UNSUPPORTED, []
        if interval_us < 0:
            self._intervals[mid] = None
        elif interval_us == 0:
            self._intervals[mid] = DEFAULT_INTERVALS_S[mid]
        else:
            self._intervals[mid] = max(interval_us * 1e-6, 0.001)
        self._next_due[mid] = now
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_do_set_mode(self, p, msg, now):
        base, main, sub = p[0], p[1], p[2]
        if not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED, []
        main, sub = int(main), int(sub)
        if main == 3:
            self.hold_target_deg = self.dyn.heading_deg
            self._set_mode(POSCTL)
        elif main == 4 and sub == 3:
            self._set_mode(AUTO_LOITER)
        elif main == 4 and sub == 4:
            if not self.mission:
                return mavlink.MAV_RESULT_DENIED, []
            if self.armed:
                if not (self.mode == AUTO_MISSION and self.playing):
                    self._start_playback()
            else:
                self._set_mode(AUTO_MISSION)
        elif main == 6:
            if self.setpoint_stale(now):
                return mavlink.MAV_RESULT_DENIED, []
            self._set_mode(OFFBOARD)
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED, []
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_arm_disarm(self, p, msg, now):
        if not math.isfinite(p[0]):
            raise ValueError("arm: NaN")
        arm = p[0] >= 0.5
        if arm != self.armed:
            self.armed = arm
            self.epoch += 1
            self.stats["arms" if arm else "disarms"] += 1
            if arm and self.mode == AUTO_MISSION and self.mission and not self.playing:
                self._start_playback()
            self._heartbeat_due = True
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_mission_start(self, p, msg, now):
        if not self.mission:
            return mavlink.MAV_RESULT_DENIED, []
        self._start_playback()
        return mavlink.MAV_RESULT_ACCEPTED, []

    # ------------------------------------------------------------------ setpoints
    def _on_setpoint(self, msg, now: float) -> None:
        self.stats["setpoints"] += 1
        if (
            self.cfg.lockstep
            and names_its_step(msg)
            and not (self.mode == AUTO_MISSION and self.playing)
        ):
            self._on_step_setpoint(msg, now)
            return
        self._early_setpoints.clear()  # kept for a step order this step is not part of: stale
        self._take_setpoint(msg, now)

    def _on_step_setpoint(self, msg, now: float) -> None:
        """Lockstep, a setpoint naming its step in ``time_boot_ms``: the vehicle time before
        the step it is for (mock extension, docs/autopilots.md "Lockstep", as
        ``Autopilot._on_step_setpoint``): stepped strictly in order, early ones kept until their
        step, copies of steps made dropped."""
        step_in_order(
            self._early_setpoints,
            msg,
            lambda: self.time_boot_ms,
            lambda m: self._take_setpoint(m, now),
            self.stats,
        )

    def _take_setpoint(self, msg, now: float) -> None:
        if not msg.type_mask & YAW_IGNORE:
            if not math.isfinite(msg.yaw):
                self.stats["invalid_values"] += 1
                return
            self.setpoint_deg = unwrap_near(math.degrees(msg.yaw), self._unwrap_ref)
            self._unwrap_ref = self.setpoint_deg
        self.setpoint_wall = now
        self._setpoint_step = self.dyn.steps
        if self.cfg.lockstep and not (self.mode == AUTO_MISSION and self.playing):
            self.step()

    # ------------------------------------------------------------------ mission protocol
    def _on_mission_count(self, msg, now):
        peer = self._peer(msg)
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if self.playing:
            self._mission_ack(peer, mavlink.MAV_MISSION_DENIED)
            return
        self.stats["mission_uploads_started"] += 1
        if msg.count == 0:
            self.mission = []
            self._upload = None
            self._mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)
            return
        self._upload = MissionUpload(peer, msg.count, [], 0, now)
        self._request_item(self._upload, now)

    def _on_mission_item_int(self, msg, now):
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self.stats["mission_items_ignored"] += 1
            return
        super()._on_mission_item_int(msg, now)

    def parse_item(self, msg):
        if msg.command != mavlink.MAV_CMD_CONDITION_YAW:
            return mavlink.MAV_MISSION_UNSUPPORTED, None
        if msg.frame != mavlink.MAV_FRAME_MISSION:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME, None
        item = MissionItem(
            msg.seq,
            msg.frame,
            msg.command,
            msg.current,
            msg.autocontinue,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.x,
            msg.y,
            msg.z,
        )
        return mavlink.MAV_MISSION_ACCEPTED, item

    def mission_stored(self):
        self.epoch += 1

    def format_item(self, seq):
        return vars(self.mission[seq])  # MISSION_ITEM_INT.seq n is stored at index n

    def _on_mission_item_float(self, msg, now):
        self.stats["mission_item_float_refused"] += 1
        self._mission_ack(self._peer(msg), mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)

    def _on_mission_request_float(self, msg, now):
        self.stats["mission_request_float_refused"] += 1
        self._mission_ack(self._peer(msg), mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)

    def _on_mission_ack(self, msg, now):
        self.stats["mission_acks_received"] += 1

    def _on_mission_clear_all(self, msg, now):
        if self.playing:
            self._set_mode(AUTO_LOITER)
        super()._on_mission_clear_all(msg, now)

    def _on_mission_set_current(self, msg, now):
        super()._on_mission_set_current(msg, now)
        if self.playing and msg.seq < len(self.mission):
            self.playback_index = msg.seq

    # ------------------------------------------------------------------ small services
    def _on_timesync(self, msg, now):
        if msg.tc1 == 0:
            self.send(self.mav.timesync_encode(int(now * 1e9), msg.ts1))

    def _param_value(self, index: int):
        name = list(PARAMS)[index]
        value, ptype = PARAMS[name]
        if name == "MAV_SYS_ID":
            value = float(self.cfg.system_id)
        elif name == "COM_OF_LOSS_T":
            value = float(self.cfg.offboard_timeout_s)
        return self.mav.param_value_encode(name.encode(), value, ptype, len(PARAMS), index)

    def _on_param_request_list(self, msg, now):
        for i in range(len(PARAMS)):
            self.send(self._param_value(i))

    def param_names(self):
        return list(PARAMS)

    def _on_param_set(self, msg, now):
        names = list(PARAMS)
        pid = self._param_name(msg)
        if pid in names:  # read-only: echo the current value so the client stops retrying
            self.send(self._param_value(names.index(pid)))
