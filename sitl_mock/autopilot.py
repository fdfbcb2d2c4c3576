"""What the ``px4`` and ``ardupilot`` personalities share (``px4.py``, ``ardupilot.py``): a
vehicle that behaves on the wire as that firmware does for everything gcs-ilc touches
(``docs/autopilots.md`` has every fact and its source).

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
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .config import MockConfig
from .dynamics import MeasurementNoise, unwrap_near, wrap_rad
from .flight import HeadingPath, PositionLoop
from .held_input import HeldInterval
from .mavlink_peer import MavlinkPeer, MissionUpload

TICK_US = 2500  # the inner loop: ArduCopter's 400 Hz main loop (PX4: its own, px4.py)
# Real time: the ticks are not on the sample grid (the vehicle booted at its own time). Lockstep
# is a simulator-stepped clock: as in PX4 SITL lockstep (the simulator sets PX4's clock,
# SimulatorMavlink.cpp handle_message_hil_sensor; SIH's loop adds its interval) and ArduPilot
# SITL (AP_HAL_SITL/Scheduler.cpp stop_clock, "set simulation timestamp"), every time stamp is a
# simulator step counted from boot, so the ticks start at 0.
TICK_PHASE_US = 1100
#: ATTITUDE reports kept for REQUEST_MESSAGE(ATTITUDE, p2 = time_boot_ms) in lockstep (the
#: mock's extension): at 20 Hz, 200 s of vehicle time, several trials
ATTITUDE_HISTORY = 4096
#: Lockstep setpoints for a later step (time_boot_ms ahead of the clock) kept until their step
#: (a mock extension, docs/autopilots.md "Lockstep"): more than a ground station keeps in flight
LOCKSTEP_EARLY_MAX = 256
#: with ``time_boot_ms`` set, the ``yaw_rate`` (ignored under YAW_RATE_IGNORE) of a setpoint that
#: names its step; MAVSDK stamps ``time_boot_ms`` with its own clock
STEP_TAG_YAW_RATE = 1.0e9


def names_its_step(msg) -> bool:
    """Whether a SET_POSITION_TARGET_LOCAL_NED names the lockstep step it is for."""
    return bool(msg.time_boot_ms and msg.type_mask & 0x800 and msg.yaw_rate == STEP_TAG_YAW_RATE)


def step_in_order(early: dict, msg, clock_ms, take, stats) -> None:
    """Lockstep, a setpoint naming its step in ``time_boot_ms`` (mock extension,
    docs/autopilots.md "Lockstep"), for the personalities and the ideal vehicle alike: taken
    (``take(msg)`` applies it and steps the clock) when it is for the step about to start
    (``clock_ms()``: the vehicle time now), then any kept in ``early`` for the steps after it;
    one for a later step is kept until then (at most LOCKSTEP_EARLY_MAX); one for a step
    already made (a retransmission) is dropped. ``stats`` counts each case."""
    due = int(msg.time_boot_ms)
    if due < clock_ms():
        stats["setpoints_for_past_steps"] += 1
        return
    if due > clock_ms():
        if due in early:
            stats["setpoints_early_duplicate"] += 1
        elif len(early) >= LOCKSTEP_EARLY_MAX:
            stats["setpoints_early_dropped"] += 1
            return
        stats["setpoints_early"] += 1
        early[due] = msg
        return
    while msg is not None:
        take(msg)
        msg = early.pop(clock_ms(), None)
    if early:
        for t in [t for t in early if t < clock_ms()]:  # stepped by something else
            del early[t]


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

_ATTITUDE_CLS = MSG.MAVLink_attitude_message
_LOCAL_POSITION_NED_CLS = MSG.MAVLink_local_position_ned_message
_GLOBAL_POSITION_INT_CLS = MSG.MAVLink_global_position_int_message
_EXTENDED_SYS_STATE_CLS = MSG.MAVLink_extended_sys_state_message
_POSITION_TARGET_LOCAL_NED_CLS = MSG.MAVLink_position_target_local_ned_message
#: the reports Autopilot._report gives as values (the streams sent most)
_REPORTS = frozenset(
    (
        ATTITUDE,
        LOCAL_POSITION_NED,
        GLOBAL_POSITION_INT,
        EXTENDED_SYS_STATE,
        POSITION_TARGET_LOCAL_NED,
    )
)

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


@dataclass
class _Interval:
    """Real time: the P(z) interval in progress since the last instant (_plant_instant)."""

    dyn: object  # the HeadingDynamics it belongs to (a new one starts no hold)
    held: HeldInterval | None  # the zero-order-hold system over it; None: no equivalent
    saved: tuple  # P(z)'s state at its start, and the yaw input then (first-order rule)
    yaw_deg: float  # the yaw input now
    switches: list  # (fraction of the interval, yaw_deg) of each switch of the input


@dataclass
class _Stream:
    default_us: int | None  # None: off by default
    interval_us: int | None
    last_sent_us: int = 0
    last_sample: int = -1  # PX4: the estimator sample last sent


def _linear_at(y_now: float, dy: float, k: int, sample_us: int) -> float:
    """P(z)'s heading ``k`` us into its interval, as ``HeadingPath.desired_at`` computes it
    with the fraction capped at 1 (``Autopilot._tick``)."""
    return y_now + (k if k < sample_us else sample_us) / sample_us * dy


def _headings_exact(h: float, y_lo: float, y_hi: float, step: float) -> bool:
    """Whether ticks that start at heading ``h`` and follow P(z)'s values, all within
    [y_lo, y_hi], reach each value exactly under the rate limit ``step`` (degrees a tick):
    every heading and value then lies in [lo, hi] with lo and hi of one sign and within a
    factor of two, so each difference ``desired - prev`` is exact (Sterbenz's lemma), and
    below ``step`` (``hi - lo`` is exact too), so ``prev + d`` is ``desired`` itself: no
    tick is limited and none rounds. False on NaN, infinities or near zero."""
    lo = h if h < y_lo else y_lo
    hi = h if h > y_hi else y_hi
    if not (lo == lo and hi == hi and h == h):
        return False
    if lo > 0.0:
        return hi <= 2.0 * lo and hi - lo < step
    if hi < 0.0:
        return lo >= 2.0 * hi and hi - lo < step
    return False


_F3 = struct.Struct("<3d")
_ZERO3 = _F3.pack(0.0, 0.0, 0.0)


class Autopilot(MavlinkPeer):
    """What the two personalities share; subclasses hold the tables and the differences."""

    untargeted = ("PING", "TIMESYNC")
    quiet_ticks = True  # lockstep and real time: run quiet ticks at once (_quiet_ticks)

    name = "autopilot"
    autopilot_id = MSG.MAV_AUTOPILOT_GENERIC
    home = (473977420, 85455940, 488.0)  # lat e7, lon e7, AMSL m
    tick_us = TICK_US  # the inner loop's period
    estimator_every = 4  # ticks per estimator output (PX4: vehicle_attitude)
    nack = MSG.MAV_RESULT_FAILED  # how a refused command is ACKed
    unknown_stream_result = MSG.MAV_RESULT_UNSUPPORTED  # SET_MESSAGE_INTERVAL, unknown id
    # the firmware's custom_mode numbers and names (subclasses)
    mode_names: dict[int, str] = {}
    land_mode: int  # NAV_LAND
    rtl_mode: int  # NAV_RETURN_TO_LAUNCH; returning() while in it
    mission_mode: int  # MISSION_START
    #: (message class, values in its constructor's order) -> on the wire as ``send`` would
    #: send ``cls(*values)``: set by the server (``Server._send_fields``); None: through send
    send_fields: Callable[[type, tuple], None] | None = None

    def __init__(
        self,
        config: MockConfig,
        send: Callable[[object], None],
        now: float,
        trace: Callable[[int, int, float, float, float], None] | None = None,
    ):
        super().__init__(config, send, now, trace)
        self.noise = MeasurementNoise(config.noise_std_deg, config.seed, False)
        self.t_us = 0
        self.sample_us = int(round(config.sample_time_s * 1e6))
        self.step_us = int(round((config.step_ms or config.sample_time_s * 1000.0) * 1000.0))
        self._next_plant_us = 0
        self._last_plant_us = 0
        self._next_tick_us = 0 if config.lockstep else TICK_PHASE_US
        self._streams_wake_us = 0  # no stream can be due before this vehicle time
        self._stream_plan: list | None = None  # the streams on, listed by _send_streams
        self._last_tick_us = 0  # the loop's time: what the firmware's clock read last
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
        self._interval: _Interval | None = None  # real time (_plant_instant)
        self.takeoff_z: float | None = None  # climbing to this z (NED) in a takeoff
        self.landing = False
        self._takeover_done = False
        self._text_id = 0
        self._param_until_us = -1
        self.streams: dict[int, _Stream] = {
            mid: _Stream(us, us) for mid, us in self.default_streams_us().items()
        }
        self._sample = 0  # PX4 estimator sample counter
        self._est = self._snapshot()
        # lockstep only: time_boot_ms -> the ATTITUDE's values then (_report)
        self._attitude_history: OrderedDict[int, tuple] = OrderedDict()
        self._reported_deg = self.path.heading_deg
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
        return self.mode_names.get(self.mode if mode is None else mode, "?")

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
            script_us = self._script_due_us()
            plant_us, tick_us = self._next_plant_us, self._next_tick_us
            te = plant_us if plant_us < tick_us else tick_us
            if script_us < te:
                te = script_us
            if te >= t_end_us:
                break
            self.t_us = te
            if te == script_us:
                self._run_script()  # before a plant instant at the same time: in force there
            elif te == tick_us:
                # a tick on a sample instant (lockstep) runs first: what the vehicle's own loop
                # commands at that instant is what P(z) samples there
                # quiet ticks: up to the one after the next plant instant (which they run at
                # its time, after the tick at or before it), or the script's run
                end = plant_us + self.sample_us + 1
                end = t_end_us if t_end_us < end else end
                end = script_us if script_us < end else end
                if not (self.quiet_ticks and end - te > self.tick_us and self._quiet_ticks(end)):
                    self._tick()
                    self._next_tick_us += self.tick_us
                    self._tick_index += 1
            else:
                self._plant_instant()
                self._next_plant_us += self.sample_us
        if self.t_us < t_end_us:
            self.t_us = t_end_us

    def step(self) -> None:
        """Lockstep: one step of ``--step-ms``."""
        self.stats["steps"] += 1
        self.advance_to(self.t_us + self.step_us)

    def next_event_us(self) -> int:
        """Vehicle time of the next thing that sends something (real-time wake-up)."""
        return min(self._next_plant_us, self._next_tick_us, self._script_due_us())

    def _script_due_us(self) -> float:
        """Vehicle time (us) of the next onboard-script run (ardupilot ``--lua-script``), else
        inf. The scripting thread sleeps until its next script is due, independent of the
        main loop (AP_Scripting lua_scripts.cpp ``run``)."""
        return math.inf

    def _run_script(self) -> None:
        """Run the onboard script due now (see ``_script_due_us``)."""

    # ------------------------------------------------------------------ the inner loop
    def _plant_instant(self) -> None:
        """A P(z) instant. Lockstep takes a setpoint at its step's start, on an instant: the
        plant is stepped as it was. In real time a setpoint arrives between two instants and the
        firmware consumes it at its controller's next cycle (the mock's next inner-loop tick,
        docs/autopilots.md); each such switch of the yaw input is held over its own part of the
        interval (``held_input.HeldInterval``: P(z) read as a zero-order-hold system), so the
        interval that had switches is stepped again from its start through every one of them,
        and between instants the heading is that system's output (``_tick``). A P(z) with no
        continuous equivalent gets the first-order rule instead: the interval stepped with the
        input's mean over it, the heading linear in between. A change of the yaw target that is
        no setpoint (a mode change, a timeout) is taken at the instant."""
        path = self.path
        if not self.flying:
            path.reset(path.heading_deg)  # yaw setpoints discarded on the ground
            self._interval = None
        elif self.cfg.lockstep:
            path.sample(unwrap_near(self._yaw_target_deg(), path.target_deg))
        else:
            target = unwrap_near(self._yaw_target_deg(), path.target_deg)
            dyn = path._dyn
            iv = self._interval
            if iv is not None and iv.dyn is dyn and iv.switches:
                held, saved, switches = iv.held, iv.saved, iv.switches
                z_end = held.end_state() if held is not None else None
                if z_end is not None:
                    dyn._z[:] = z_end
                else:  # first order: the previous instant stepped again with the mean input
                    z, heading_deg, target_deg, steps, u0 = saved
                    dyn._z[:] = z
                    dyn.heading_deg, dyn.target_deg, dyn.steps = heading_deg, target_deg, steps
                    fs = [0.0] + [f for f, _ in switches] + [1.0]
                    us = [u0] + [u for _, u in switches]
                    path.sample(sum((fs[i + 1] - fs[i]) * us[i] for i in range(len(us))))
                self.stats["plant_intervals_held_from_arrival"] += 1
                self.stats["plant_interval_switches"] += len(switches)
            saved = (list(dyn._z), dyn.heading_deg, dyn.target_deg, dyn.steps, target)
            held = HeldInterval.start(dyn._b, dyn._a, dyn._z, target - dyn.h0_deg)
            path.sample(target)
            self._interval = _Interval(dyn, held, saved, target, [])
        self._last_plant_us = self.t_us
        self.stats["plant_samples"] += 1
        if self.trace is not None:
            y = self.path.y_now
            self.trace(self.t_us // 1000, -1, self.path.target_deg, y, y)

    def _switch_yaw(self, t_us: int, yaw_deg: float) -> None:
        """Real time: the yaw input becomes ``yaw_deg`` at vehicle time ``t_us`` inside the
        interval in progress (on the next instant: sampled there, nothing to hold)."""
        iv = self._interval
        if iv is None or iv.dyn is not self.path._dyn:
            return
        f = (t_us - self._last_plant_us) / self.sample_us
        if not 0.0 < f < 1.0:
            return
        yaw = unwrap_near(yaw_deg, iv.yaw_deg)
        if yaw == iv.yaw_deg:
            return
        iv.yaw_deg = yaw
        iv.switches.append((f, yaw))
        if iv.held is not None:
            iv.held.switch(f, yaw - iv.dyn.h0_deg)

    def _heading_between_instants(self, frac: float) -> float | None:
        """Real time: P(z)'s continuous-equivalent output at ``frac`` of the interval (degrees),
        None where the heading is linear between instants (lockstep, no equivalent)."""
        iv = self._interval
        if iv is None or iv.held is None or iv.dyn is not self.path._dyn:
            return None
        return iv.dyn.h0_deg + iv.held.output(frac)

    def _tick(self) -> None:
        self._last_tick_us = self.t_us
        dt = self.tick_us * 1e-6
        if self.flying:
            frac = min((self.t_us - self._last_plant_us) / self.sample_us, 1.0)
            self.path.advance(frac, dt, self._heading_between_instants(frac))
            target, up, down = self._position_command(dt)
            self.loop.step(dt, target, up, down)
            self._check_flight_phase(target)
        else:
            self.path.rate_deg_s = 0.0
            self.loop.hold()
        self._timers()
        if self._tick_index % self.estimator_every == 0:
            self._sample += 1
            self._est = self._snapshot()
        if self.t_us >= self._streams_wake_us:
            self._send_streams()

    def _quiet_ticks(self, end_us: int) -> bool:
        """Run the ticks before ``end_us`` at once when nothing but the heading moves in them:
        hovering exactly on the commanded point (the position loop's settled branch keeps it
        there), no take-off, landing or return, no timer due (:meth:`_timers_quiet_through`)
        and no script run among them (the caller's ``end_us``). At most one plant instant lies
        among them (``end_us`` is past the next one by at most a sample): it runs after the
        tick at or before it, as :meth:`advance_to` would run it, and nothing it changes makes
        the ticks less quiet. Each tick's heading is what :meth:`HeadingPath.advance` computes
        (the same floating-point operations in the same order: the yaw-rate limit makes the
        heading depend on the one before), and only the headings read are computed when every
        tick of a chunk provably reaches P(z)'s value exactly (:func:`_headings_exact`); at a
        tick where a stream is due, everything the tick would have left (clock, counters, the
        estimator's last output with the noise drawn as often as the ticks would, heading and
        rate) is in place before :meth:`_send_streams` runs, as at the end of the last tick.
        The same bytes on the wire as tick by tick (tests/core_mock/test_quiet_ticks.py,
        test_fast_paths.py), with a few float operations per chunk of ticks instead of the
        whole loop per tick. False (nothing done) when the ticks are not quiet."""
        t = self._next_tick_us
        tick = self.tick_us
        n = (end_us - t + tick - 1) // tick  # ticks at t, t + tick, ... below end_us
        last_t = t + (n - 1) * tick
        if not (
            self.flying
            and self.takeoff_z is None
            and not self.landing
            and not self.returning()
            and self._timers_quiet_through(last_t)
        ):
            return False
        if self.guided_mode() and (self.sp_position is not None or self.sp_velocity is not None):
            if self.sp_position is None or self.sp_velocity is not None:
                return False  # velocity setpoints move the commanded point every tick
            target = self.sp_position
        else:
            target = self.hold_position
        loop = self.loop
        pos, vel = loop.position, loop.velocity
        if (
            not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2]))
            or _F3.pack(*pos) != _F3.pack(*target)
            or _F3.pack(*vel) != _ZERO3
        ):
            return False  # not (yet) exactly on the point: the loop integrates
        if pos[2] >= -TOUCHDOWN_M and target[2] > -TOUCHDOWN_M and vel[2] >= -0.05:
            return False  # _check_flight_phase would touch down
        path = self.path
        noise = self.noise
        dt = tick * 1e-6
        sample = self.sample_us
        limit = path.rate_limit_deg_s
        limited = limit > 0 and dt > 0
        step = limit * dt
        h = path.heading_deg
        every = self.estimator_every
        index = self._tick_index
        plant_at = self._next_plant_us  # run after the last tick at or before it, if any after
        still_pos, still_vel = tuple(pos), tuple(vel)  # the loop's, unchanged by these ticks
        y_now = None  # P(z)'s interval the ticks are in: read again after a plant instant
        done = 0
        while done < n:
            if y_now is None:
                y_now = path.y_now
                dy = path.y_next - y_now
                between = self._heading_between_instants
                if between(0.0) is None:
                    between = None
                k0 = t - self._last_plant_us
                y_end = y_now + dy  # P(z)'s value at the fraction 1: every one lies in between
                y_lo, y_hi = (y_now, y_end) if y_now <= y_end else (y_end, y_now)
            # this chunk: the ticks up to the first one at or past the streams' wake time (it
            # sends), or up to the last one at or before the plant instant (which follows it)
            wake = self._streams_wake_us
            m = n - done
            if wake <= t + (m - 1) * tick:
                m = (wake - t - 1) // tick + 2 if wake > t else 1  # ceil((wake - t) / tick) + 1
            if plant_at is not None and plant_at < t + (m - 1) * tick:
                m = (plant_at - t) // tick + 1
            # the estimator's ticks among them (index % every == 0): how many, the last one
            # (cut: how many ticks up to and including that last one)
            if every == 1:
                est_count = cut = m
            else:
                last_i = index + m - 1
                est_i = last_i - last_i % every
                first_i = index + (-index) % every
                est_count = 0 if est_i < index else (est_i - first_i) // every + 1
                cut = est_i - index + 1 if est_count else 0
            # each tick's heading as HeadingPath.advance computes it: P(z)'s value there (the
            # fraction of the interval capped at 1), then the rate limit, which makes each
            # heading depend on the one before; (heading, previous) kept at the estimator's
            # last tick and at the last tick, whose rates are (h - prev) / dt as advance's
            if (
                between is None
                and k0 >= 0  # fractions in [0, 1]: P(z)'s values within [y_lo, y_hi]
                and (not limited or _headings_exact(h, y_lo, y_hi, step))
            ):
                # every tick's heading is P(z)'s value there, exactly: only those read are
                if cut and cut != m:
                    est_h = _linear_at(y_now, dy, k0 + (cut - 1) * tick, sample)
                    est_prev = (
                        _linear_at(y_now, dy, k0 + (cut - 2) * tick, sample) if cut > 1 else h
                    )
                prev = _linear_at(y_now, dy, k0 + (m - 2) * tick, sample) if m > 1 else h
                h = _linear_at(y_now, dy, k0 + (m - 1) * tick, sample)
            else:
                k1 = k0 + m * tick
                if between is None:
                    want = [y_now + (k if k < sample else sample) / sample * dy
                            for k in range(k0, k1, tick)]  # fmt: skip
                else:
                    want = [between((k if k < sample else sample) / sample)
                            for k in range(k0, k1, tick)]  # fmt: skip
                prev = h
                if limited:
                    for i, desired in enumerate(want):
                        prev = h
                        d = desired - prev
                        d = d if d < step else step
                        h = prev + (d if d > -step else -step)
                        if i + 1 == cut:
                            est_h, est_prev = h, prev
                else:
                    if cut:
                        est_h = want[cut - 1]
                        est_prev = want[cut - 2] if cut > 1 else h
                    prev = want[-2] if m > 1 else h
                    h = want[-1]
            k0 += m * tick
            index += m
            done += m
            t += m * tick
            t_last = t - tick
            rate = (h - prev) / dt if dt > 0 else 0.0
            self._quiet_tick_effects()
            if est_count:
                self._sample += est_count
                if noise.std_deg != 0.0:
                    for _ in range(est_count - 1):
                        noise.sample()  # the draws of the estimator's earlier ticks
                if cut == m:  # at the last tick
                    self.t_us = t_last
                    path.heading_deg = h
                    path.rate_deg_s = rate
                else:
                    self.t_us = t - (m - cut + 1) * tick
                    path.heading_deg = est_h
                    path.rate_deg_s = (est_h - est_prev) / dt if dt > 0 else 0.0
                self._est = self._snapshot(still_pos, still_vel)
            self.t_us = self._last_tick_us = t_last
            path.heading_deg = h
            path.rate_deg_s = rate
            self._tick_index = index
            self._next_tick_us = t
            if t - tick >= wake:
                self._send_streams()
            if plant_at is not None and t > plant_at and done < n:
                # the plant instant, after the tick at or before it, as advance_to runs it
                self.t_us = plant_at
                self._plant_instant()
                self._next_plant_us += sample
                plant_at = None
                y_now = None
        self.stats["quiet_ticks"] += n
        return True

    def _timers_quiet_through(self, t_us: int) -> bool:
        """True when no timer of :meth:`_timers` acts at any tick up to ``t_us`` while flying
        (each is monotone in time). Personalities without this answer never skip a tick."""
        return False

    def _quiet_tick_effects(self) -> None:
        """What quiet ticks' :meth:`_timers` leave besides timers (nothing here)."""

    def _snapshot(self, pos: tuple | None = None, vel: tuple | None = None):
        """What the estimator publishes now: (t_us, heading_deg, yawrate_rad_s, pos, vel);
        ``pos`` and ``vel``, when given, are the position loop's as tuples (quiet ticks,
        where they stand still)."""
        noise = self.noise
        reported = self.path.heading_deg + (noise.sample() if noise.std_deg != 0.0 else 0.0)
        return (
            self.t_us,
            reported,
            math.radians(self.path.rate_deg_s),
            tuple(self.loop.position) if pos is None else pos,
            tuple(self.loop.velocity) if vel is None else vel,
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
        if self.returning() and not self.landing and math.hypot(pos[0], pos[1]) < REACHED_M:
            self.landing = True  # RTL: above home, then land
            self.hold_position = [0.0, 0.0, pos[2]]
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

    def returning(self) -> bool:
        """In the return-to-launch mode."""
        return self.mode == self.rtl_mode

    def takeoff_complete(self) -> None:
        pass

    def landed(self) -> None:
        pass

    def _timers(self) -> None:
        raise NotImplementedError

    def _takeover_due(self, t_us: float) -> bool:
        """``--takeover-at-s`` reached at vehicle time ``t_us`` and the pilot not yet in."""
        return (
            self.cfg.takeover_at_s is not None
            and not self._takeover_done
            and t_us >= self.cfg.takeover_at_s * 1e6
        )

    def _pilot_takes_over_if_due(self, t_us: float, mode: int) -> None:
        """``--takeover-at-s``: the pilot switches to ``mode`` (the firmware's manual one)."""
        if self._takeover_due(t_us):
            self._takeover_done = True
            self.stats["takeovers"] += 1
            self.set_mode(mode, "pilot")

    def _land_or_return(self, mode: int) -> None:
        """A switch to ``mode`` in the air: landing where it is, or returning at its height."""
        self.landing = mode == self.land_mode and self.flying
        if mode == self.rtl_mode and self.flying:
            self.hold_position = [0.0, 0.0, self.loop.position[2]]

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

    # ------------------------------------------------------------------ statustext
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

    _lon_scale: tuple | None = None  # (home, its parallel's radius in m): _latlon

    def _latlon(self, north_m: float, east_m: float) -> tuple[int, int]:
        home = self.home
        scale = self._lon_scale
        if scale is None or scale[0] is not home:  # the radius of home's parallel, once per home
            scale = self._lon_scale = (
                home,
                EARTH_RADIUS_M * math.cos(math.radians(home[0] * 1e-7)),
            )
        lat0, lon0 = home[0] * 1e-7, home[1] * 1e-7
        lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(east_m / scale[1])
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _state_for(self, mid: int):
        """(stamp_ms, heading_deg, yawrate, pos, vel) as the firmware reports it for ``mid``."""
        raise NotImplementedError

    def _report(self, mid: int):
        """(message class, its field values in the constructor's order) of the reports sent
        most (ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, EXTENDED_SYS_STATE,
        POSITION_TARGET_LOCAL_NED), else None (also for POSITION_TARGET_LOCAL_NED when the
        firmware sends none now): what :meth:`_message` builds for them, without the message
        object, so that :meth:`_send_streams` can hand the values to ``send_fields`` (the
        server frames them straight from the values)."""
        if mid == ATTITUDE:
            t, hdg, rate, _, _ = self._state_for(mid)
            values = (t, 0.0, 0.0, wrap_rad(math.radians(hdg)), 0.0, 0.0, rate)
            if self.cfg.lockstep:  # what a past ATTITUDE said, for _cmd_request_message
                hist = self._attitude_history
                hist.setdefault(t, values)
                if len(hist) > ATTITUDE_HISTORY:
                    hist.popitem(last=False)
            return _ATTITUDE_CLS, values
        if mid == LOCAL_POSITION_NED:
            t, _, _, p, v = self._state_for(mid)
            return _LOCAL_POSITION_NED_CLS, (t, p[0], p[1], p[2], v[0], v[1], v[2])
        if mid == GLOBAL_POSITION_INT:
            t, hdg, _, p, v = self._state_for(mid)
            lat, lon = self._latlon(p[0], p[1])
            return _GLOBAL_POSITION_INT_CLS, (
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
            return _EXTENDED_SYS_STATE_CLS, (MSG.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        if mid == POSITION_TARGET_LOCAL_NED:
            values = self._position_target_values()
            return None if values is None else (_POSITION_TARGET_LOCAL_NED_CLS, values)
        return None

    def _message(self, mid: int):
        if mid in _REPORTS:
            report = self._report(mid)
            return None if report is None else report[0](*report[1])
        if mid == SYS_STATUS:
            return self._sys_status()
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
        if mid == MSG.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if mid == MSG.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if mid == MSG.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.mav.mission_current_encode(self.mission_current, self.mission_count())
        return None

    def _position_target_values(self) -> tuple | None:
        """POSITION_TARGET_LOCAL_NED's values (the constructor's order) when the firmware
        sends it now, else None."""
        return None

    def _autopilot_version(self):
        raise NotImplementedError

    def _send_streams(self) -> None:
        """Send the streams due now, in their order. A stream's earliest due time is kept
        from when it was last looked at: before it ``_due`` is false and changes nothing
        (``_earliest_due_us`` is a lower bound), so it is not asked; any other change of a
        stream goes through :meth:`streams_changed`, which forgets them all. The streams that
        are on are listed once after such a change (``_stream_plan``: the earliest due time
        last computed, or None, then the stream, its counter and whether it is a report that
        goes out as values), in the streams' order."""
        plan = self._stream_plan
        if plan is None:
            plan = self._stream_plan = [
                [None, mid, s, f"stream_{mid}", mid in _REPORTS]
                for mid, s in self.streams.items()
                if s.interval_us is not None
            ]
        wake = math.inf
        t = self.t_us
        for entry in plan:
            e = entry[0]
            if e is None or t >= e:
                _, mid, s, key, report = entry
                due, e = self._due_next(mid, s)
                if due:
                    if report:  # as _message would build it (a subclass: _report)
                        report = self._report(mid)
                        if report is not None:
                            send_fields = self.send_fields
                            if send_fields is None:
                                self.send(report[0](*report[1]))
                            else:
                                send_fields(*report)
                            self.stats[key] += 1
                    else:
                        out = self._message(mid)
                        if out is not None:
                            self.send(out)
                            self.stats[key] += 1
                entry[0] = e
            if e < wake:
                wake = e
        self._streams_wake_us = wake

    def streams_changed(self) -> None:
        """An interval or a rate multiplier changed: look at every stream at the next tick."""
        self._streams_wake_us = 0
        self._stream_plan = None

    def _due_next(self, mid: int, s: _Stream) -> tuple[bool, int]:
        """``(self._due(mid, s), self._earliest_due_us(s))``: whether ``s`` is due now (and
        marked sent if so), then its next earliest due time (sending does not move it); a
        personality may give both in one call (px4.py)."""
        return self._due(mid, s), self._earliest_due_us(s)

    def _due(self, mid: int, s: _Stream) -> bool:
        raise NotImplementedError

    def _earliest_due_us(self, s: _Stream) -> int:
        """The first vehicle time at which ``_due`` could be true for ``s`` (a lower bound)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ commands
    def _on_command(self, msg, now: float) -> None:
        self.stats["commands"] += 1
        p = self._command_params(msg)
        frame = msg.frame if msg.get_type() == "COMMAND_INT" else None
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
        self.streams_changed()
        self.stats["message_intervals_set"] += 1
        return MSG.MAV_RESULT_ACCEPTED, []

    def _cmd_request_message(self, p, frame, msg):
        if not math.isfinite(p[0]):
            return MSG.MAV_RESULT_DENIED, []
        if self.cfg.lockstep and int(round(p[0])) == ATTITUDE and math.isfinite(p[1]) and p[1] > 0:
            # the mock's extension on its test clock (docs/autopilots.md, "Lockstep"): p2 =
            # time_boot_ms of an ATTITUDE sent before gets that report again, as it was; PX4
            # and ArduPilot ignore p2 for ATTITUDE and send their current one
            past = self._attitude_history.get(int(round(p[1])))
            if past is None:
                return MSG.MAV_RESULT_DENIED, []
            self.stats["attitude_asked_again"] += 1
            return MSG.MAV_RESULT_ACCEPTED, [_ATTITUDE_CLS(*past)]
        out = self._message(int(round(p[0])))
        if out is None:
            return MSG.MAV_RESULT_UNSUPPORTED, []
        return MSG.MAV_RESULT_ACCEPTED, [out]

    def _cmd_do_set_mode(self, p, frame, msg):
        if not int(p[0]) & MSG.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MSG.MAV_RESULT_UNSUPPORTED, []
        return self.set_mode_request(self.custom_mode_of(p)), []

    def custom_mode_of(self, p) -> int:
        """DO_SET_MODE's custom_mode from its params (p[0] has CUSTOM_MODE_ENABLED)."""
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
        return self.set_mode_request(self.land_mode), []

    def _cmd_rtl(self, p, frame, msg):
        return self.set_mode_request(self.rtl_mode), []

    def _cmd_mission_start(self, p, frame, msg):
        return self.set_mode_request(self.mission_mode), []

    def _on_set_mode(self, msg, now: float) -> None:
        if msg.target_system not in (0, self.cfg.system_id):
            return
        self.set_mode_request(msg.custom_mode)

    def set_mode_request(self, custom_mode: int) -> int:
        raise NotImplementedError

    # ------------------------------------------------------------------ setpoints
    def _on_setpoint(self, msg, now: float) -> None:
        self.stats["setpoints"] += 1
        if self.cfg.lockstep and names_its_step(msg):
            self._on_step_setpoint(msg)
            return
        self.accept_setpoint(msg)
        if self.cfg.lockstep:
            self._early_setpoints.clear()  # a step not in that order: what was kept is stale
            self.step()

    def _on_step_setpoint(self, msg) -> None:
        """Lockstep, a setpoint naming its step (mock extension, docs/autopilots.md
        "Lockstep"): ``time_boot_ms`` (which PX4 and ArduPilot ignore on this message) is the
        vehicle time at the start of the step it is for. The clock steps strictly in order: the
        setpoint for the step about to start is taken and stepped on, then any kept for the
        steps after it; one for a later step is kept until then; one for a step already made
        (a retransmission) is dropped. So a ground station may keep several in flight and send
        again any whose step did not happen, never stepping the vehicle twice on one."""
        step_in_order(self._early_setpoints, msg, self._clock_ms, self._take_step, self.stats)

    def _clock_ms(self) -> int:
        return self.t_us // 1000

    def _take_step(self, msg) -> None:
        """The setpoint for the step about to start: taken, then the step."""
        self.accept_setpoint(msg)
        self.step()

    def accept_setpoint(self, msg) -> None:
        raise NotImplementedError

    def _store_setpoint(self, pos, vel, yaw_rad) -> None:
        self.sp_position = pos
        self.sp_velocity = vel
        if yaw_rad is not None:
            self.sp_yaw_deg = unwrap_near(math.degrees(yaw_rad), self.path.target_deg)
        self.sp_time_us = self.t_us
        if not self.cfg.lockstep and self.flying:
            # in force from its arrival (the yaw the base rule gives: ArduPilot's GUID_TIMEOUT
            # is measured from this update, which its caller stamps after this call)
            yaw = Autopilot._yaw_target_deg(self)
            self._switch_yaw(self.t_us, yaw)
            if self.trace is not None:  # k = -2: an accepted setpoint, its arrival (ms, float)
                self.trace(self.t_us // 1000, -2, yaw, self.t_us / 1000.0, self.t_us / 1000.0)

    # ------------------------------------------------------------------ small services
    def _on_timesync(self, msg, now: float) -> None:
        if msg.tc1 != 0:
            return
        self.send(self.mav.timesync_encode(self.t_us * 1000, msg.ts1))
        if self.cfg.lockstep:
            self._early_setpoints.clear()  # a step not in that order: what was kept is stale
            self.step()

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

    def param_names(self) -> list[str]:
        return list(self.params)

    def _on_param_request_list(self, msg, now: float) -> None:
        self.stats["param_lists"] += 1
        self._param_until_us = self.t_us + len(self.params) * self.tick_us
        self.streams_changed()
        for i in range(len(self.params)):
            self.send(self._param_value(i))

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
    def max_mission_items(self) -> int:
        return 2000

    def _on_mission_count(self, msg, now: float) -> None:
        peer = self._peer(msg)
        if msg.mission_type != MSG.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(peer, MSG.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if self.count_during_upload(msg, now):  # PX4: "busy" once item 0 came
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
        self._upload = MissionUpload(peer, msg.count, [], 0, now)
        self._request_item(self._upload, now)
