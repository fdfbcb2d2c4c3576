"""The PX4 companion player (``gcs-ilc onboard``): a MAVLink router plus a heading player.

It sits on a companion computer between the ground link and the autopilot link and

- routes every frame both ways unchanged (raw bytes, signatures included), except frames
  addressed to its own component (MAV_COMP_ID_ONBOARD_COMPUTER, 191), which it consumes;
- serves the mission protocol for its component: the ground station uploads a trial
  (gcs_ilc.onboard.protocol) and may download it back to verify it;
- on MAV_CMD_USER_1 (param1 = trial id) checks armed and in air in Hold or OFFBOARD, captures
  the hover position, enters OFFBOARD and streams SET_POSITION_TARGET_LOCAL_NED (hover point +
  the trial's yaw, type_mask 0x9F8) at t0 + k * Ts of its own monotonic clock (never re-based);
- reports NAMED_VALUE_FLOAT ilc_start / ilc_owd / ilc_k / ilc_done / ilc_stop / ilc_rej stamped
  with the autopilot's clock (estimated by TIMESYNC; ``ilc_owd``: half the round trip that
  offset came from, the setpoints' measured one-way delay to the autopilot, in ms), and keeps
  the last trial's send times, which the ground station can ask for again (MAV_CMD_USER_2)
  after a ground-link outage.

A ground-link loss does not touch a trial; an autopilot silent for ``autopilot_timeout_s``
stops it. The wire protocol is docs/onboard-players.md.
"""

from __future__ import annotations

import math
import os
import select
import sys
import time
from collections import deque
from dataclasses import dataclass, field

from gcs_ilc.onboard.protocol import (
    COMPANION_COMPONENT,
    PROTOCOL_VERSION,
    Trial,
    decode_trial,
    late_ms,
    mission_item_fields,
    too_late,
)

# PX4 custom_mode (src/modules/commander/px4_custom_mode.h): main << 16 | sub << 24
PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
# position + yaw: ignore velocity (8|16|32), acceleration (64|128|256), yaw rate (2048)
TYPE_MASK_POSITION_YAW = 0x9F8
MAV_CMD_USER_1, MAV_CMD_USER_2 = 31010, 31011
MAV_CMD_DO_SET_MODE, MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE = 176, 511, 512
LANDED_IN_AIR = 2
ARMED_FLAG = 128
MSG_LOCAL_POSITION_NED, MSG_EXTENDED_SYS_STATE, MSG_ATTITUDE = 32, 245, 30

R_MODE, R_DISARMED, R_LANDED, R_NO_POS = 1, 2, 3, 4
R_BAD_UPLOAD, R_ID, R_LATE, R_ABORT, R_AUTOPILOT_LOST = 5, 6, 8, 9, 10

FRESH_S = 1.0  # telemetry older than this does not count for a start check
# A setpoint that leaves half a sample or more after its deadline stops the trial (reason 8,
# protocol.LATE_LIMIT_SAMPLES): from then on the vehicle flew the previous heading for longer
# than this one within the sample's interval, which is not the commanded sequence. It is
# judged as the ground station judges the record (protocol.late_ms / too_late): in the whole
# milliseconds of the stamps sent, the setpoint's against the trial start's, so a trial the
# companion flew to its end is never refused as late on the ground (before, the companion
# judged its float clock and the ground the floored stamps: a setpoint 49.7 ms late could be
# stamped 50 ms late). Smaller lateness is sent, stamped with its real send time and charged
# by the ground station as timing uncertainty of the record (docs/onboard-players.md
# "Lateness"). PX4 itself keeps flying the last setpoint for COM_OF_LOSS_T (1.0 s) before its
# offboard-loss failsafe: this limit is about the trial's validity, not the vehicle's safety.
OFFBOARD_WAIT_S = 2.0
MISSION_RETRY_S, MISSION_RETRIES = 0.5, 5
TIMESYNC_EVERY_S = 1.0
# The offset in use comes from the fastest of the last answers (their round trip bounds its
# error): a window, not the fastest ever, because two computers' clocks drift apart (PX4
# estimates that skew in its own filter: src/lib/timesync/Timesync.cpp, _time_skew) and an
# offset kept from one lucky round trip would drift with them for as long as none is as fast.
TIMESYNC_WINDOW = 16
# an answer whose offset differs from the one in use by more than its own round trip and this
# is of a clock that jumped, not of drift (50 ppm is 0.8 ms over a window of 16 s)
TIMESYNC_JUMP_NS = 10_000_000


@dataclass
class _Autopilot:
    sysid: int | None = None
    last_rx: float = -math.inf
    custom_mode: int = 0
    armed: bool = False
    heartbeat_at: float = -math.inf
    landed_state: int = 0
    landed_at: float = -math.inf
    position: tuple[float, float, float] | None = None
    position_at: float = -math.inf
    yaw_rad: float | None = None
    yaw_at: float = -math.inf


@dataclass
class _Upload:
    expected: int
    items: list = field(default_factory=list)
    peer: tuple[int, int] = (0, 0)
    asked_at: float = 0.0
    retries: int = 0


class Companion:
    """The router and player; ``poll(now)`` does one turn (see run_companion)."""

    def __init__(self, autopilot, gcs, autopilot_timeout_s: float = 1.0, log=None):
        self.ap, self.gcs = autopilot, gcs
        self.timeout_s = autopilot_timeout_s
        self.log = log or (lambda text: None)
        self.vehicle = _Autopilot()
        self.items: list = []  # the stored trial, as received
        self.trial: Trial | None = None
        self.upload: _Upload | None = None
        self.state = "idle"  # idle | preroll | running
        self.hover: tuple[float, float, float] | None = None
        self.preroll_yaw = 0.0
        self.preroll_until = 0.0
        self.next_preroll = 0.0
        self.t0 = 0.0
        self.k = 0
        self.sent_ms: list[int] = []  # per-sample send times, autopilot clock
        self.late_max_s = 0.0  # the trial's latest setpoint against its deadline
        self.last_trial: tuple[int, int, list[int]] | None = None  # id, t0 ms, send times
        self.attitude: list[tuple[int, float]] = []  # the autopilot's ATTITUDE of the trial
        self.recent_attitude: deque = deque(maxlen=64)  # the latest ATTITUDE, before a start
        self.last_attitude: list[tuple[int, float]] = []
        self.last_end = (0, 0)  # samples flown, stop reason (0: done)
        self.record_until = -math.inf  # ATTITUDE kept a little past the last sample
        self.faults = None  # a test's ground-link faults (_GroundFaults)
        self.offset_ns: float | None = None  # autopilot time - local monotonic time
        self.timesync_samples: deque = deque(maxlen=TIMESYNC_WINDOW)  # (rtt, offset) ns
        self.offset_rtt_ns: float | None = None  # the round trip the offset in use came from
        self.one_way_ms = 0.0  # the running trial's: half of offset_rtt_ns, frozen at its start
        self.last_one_way_ms = 0.0  # the last trial's, sent again with its record
        self.next_timesync = 0.0
        # the ts1 of our TIMESYNC requests not yet answered: an answer carrying another ts1
        # answers somebody else's request (the ground station's, which we route and whose
        # answers pass us on their way back) and says nothing about our clock
        self.timesync_asked: deque = deque(maxlen=8)
        self.next_heartbeat = 0.0
        # the trial id of the last start accepted: a retransmission of it (confirmation > 0)
        # is acknowledged again and does not fly the trial again
        self.last_started: float | None = None
        self.start_at = -math.inf  # the running start's time: a heartbeat before it is stale
        self.counters = {"to_autopilot": 0, "to_gcs": 0, "consumed": 0}

    # ------------------------------------------------------------------ clocks
    def vehicle_ms(self, now: float) -> int:
        """The autopilot's time_boot_ms at local monotonic time ``now`` (0 before TIMESYNC)."""
        if self.offset_ns is None:
            return 0
        return max(0, self._stamp_ms(now))

    def _stamp_ms(self, now: float) -> int:
        """``now`` in the whole milliseconds the stamps are in (the local clock's before
        TIMESYNC): what lateness is judged in."""
        return int((now * 1e9 + (self.offset_ns or 0.0)) // 1_000_000)

    def next_deadline(self) -> float | None:
        if self.state == "running":  # sample k's deadline; after the last: the trial's end
            return self.t0 + self.k * self.trial.sample_time_ms / 1000.0
        if self.state == "preroll":
            return time.monotonic() + self.trial.sample_time_ms / 1000.0
        return None

    # ------------------------------------------------------------------ one turn
    def poll(self, now: float | None = None, clock=None) -> None:
        """Send a due sample, route what arrived, then the timed duties. ``now``: a fixed
        time for every step (tests); None: ``clock`` (default the monotonic clock), read
        afresh at each step."""
        if clock is None:
            clock = time.monotonic if now is None else (lambda: now)
        if self.state == "running":
            self._run(clock())  # a due sample goes out before any routing work
        for conn, side in ((self.ap, "ap"), (self.gcs, "gcs")):
            while True:
                msg = conn.recv_msg()
                if msg is None:
                    break
                if msg.get_type() == "BAD_DATA":
                    continue
                if side == "gcs" and self.faults is not None and self.faults.drop(clock()):
                    continue
                self._route(msg, side, clock())
        self._tick(clock)

    def _tick(self, clock) -> None:
        """The timed duties at ``clock()``, then the preroll or the due sample at a new
        reading of it."""
        now = clock()
        v = self.vehicle
        if v.sysid is not None and now - v.last_rx > self.timeout_s and self.state != "idle":
            self._stop(R_AUTOPILOT_LOST, now, hold=False)
        if now >= self.next_heartbeat and v.sysid is not None:
            self.next_heartbeat = now + 1.0
            for conn in (self.gcs, self.ap):
                conn.mav.heartbeat_send(18, 8, 0, 0, 4)  # ONBOARD_CONTROLLER, INVALID, ACTIVE
            if self.state == "idle":
                self._named(now, "ilc_ver", PROTOCOL_VERSION)
        if now >= self.next_timesync and v.sysid is not None:
            self.next_timesync = now + TIMESYNC_EVERY_S
            ts1 = int(now * 1e9)
            self.timesync_asked.append(ts1)
            self.ap.mav.timesync_send(0, ts1)
        self._mission_retry(now)
        # the clock read again below: the heartbeat, TIMESYNC and mission work above took
        # time, and a sample's stamp and lateness are those of its send, not of this turn's
        # start (a stamp before the send under-reports the lateness)
        if self.state == "preroll":
            self._preroll(clock())
            if self.state == "running":
                self._run(self.t0)  # sample 0 at t0 itself: its send starts the trial's clock
                return
        if self.state == "running":
            self._run(clock())

    # ------------------------------------------------------------------ routing
    def _route(self, msg, side: str, now: float) -> None:
        ours = self._addressed_to_us(msg)
        if side == "ap":
            self._watch_autopilot(msg, now)
            if not ours:
                self.gcs.write(msg.get_msgbuf())
                self.counters["to_gcs"] += 1
            else:
                self.counters["consumed"] += 1
            return
        if not ours:
            self.ap.write(msg.get_msgbuf())
            self.counters["to_autopilot"] += 1
            return
        self.counters["consumed"] += 1
        handler = {
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request_item,
            "MISSION_REQUEST": self._on_request_item,
            "COMMAND_LONG": self._on_command,
        }.get(msg.get_type())
        if handler is not None:
            handler(msg, now)

    def _addressed_to_us(self, msg) -> bool:
        comp = getattr(msg, "target_component", None)
        system = getattr(msg, "target_system", None)
        sysid = self.vehicle.sysid
        return comp == COMPANION_COMPONENT and sysid is not None and system == sysid

    def _watch_autopilot(self, msg, now: float) -> None:
        v = self.vehicle
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.autopilot != 8:
            if v.sysid is None:
                v.sysid = msg.get_srcSystem()
                for conn in (self.ap, self.gcs):
                    conn.mav.srcSystem, conn.mav.srcComponent = v.sysid, COMPANION_COMPONENT
                    # mavutil makes a new MAVLink object from these on the first frame it
                    # receives (auto_mavlink_version): set them too, or that one sends as 255
                    conn.source_system, conn.source_component = v.sysid, COMPANION_COMPONENT
                self.log(f"autopilot is system {v.sysid}")
                self._ask_rates()
            v.custom_mode, v.armed = msg.custom_mode, bool(msg.base_mode & ARMED_FLAG)
            v.heartbeat_at = now
            if self.state == "running" and (v.custom_mode != PX4_OFFBOARD or not v.armed):
                # judged as it is routed, each one: a turn can read several heartbeats, and a
                # Hold one followed by an OFFBOARD one would leave only OFFBOARD for _run to
                # see, while the setpoints sent in Hold were dropped (PX4 publishes the
                # trajectory setpoint only in OFFBOARD): the trial did not fly its sequence
                why = R_MODE if v.custom_mode != PX4_OFFBOARD else R_DISARMED
                self._stop(why, now, hold=why != R_MODE)  # as _run stops on them
        if v.sysid is None or msg.get_srcSystem() != v.sysid:
            return
        v.last_rx = now
        if kind == "EXTENDED_SYS_STATE":
            v.landed_state, v.landed_at = msg.landed_state, now
        elif kind == "LOCAL_POSITION_NED":
            v.position, v.position_at = (msg.x, msg.y, msg.z), now
        elif kind == "ATTITUDE":
            v.yaw_rad, v.yaw_at = msg.yaw, now
            stamped = (int(msg.time_boot_ms), float(msg.yaw))
            self.recent_attitude.append(stamped)
            if self.state != "idle" or now < self.record_until:
                self.attitude.append(stamped)
        elif kind == "TIMESYNC" and msg.tc1 != 0:
            self._on_timesync(msg, now)

    def _ask_rates(self) -> None:
        # the start checks need position and landed state; PX4 sends them only when asked
        for msg_id, interval_us in (
            (MSG_LOCAL_POSITION_NED, 50_000),
            (MSG_EXTENDED_SYS_STATE, 200_000),
        ):
            self.ap.mav.command_long_send(
                self.vehicle.sysid,
                1,
                MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                msg_id,
                interval_us,
                0,
                0,
                0,
                0,
                0,
            )

    def _on_timesync(self, msg, now: float) -> None:
        # our request carried ts1 = local ns; PX4 answers tc1 = its time (ns), ts1 echoed, to
        # the requester (target_component, in MAVLink versions that have it). The ground
        # station's requests pass through us and so do their answers: on one computer its ts1
        # is the same monotonic clock as ours and looks like a round trip of ours, but it went
        # ground -> us -> autopilot -> us, so its midpoint is not the autopilot's stamp time
        # (and from another computer's clock it is any number). Only our own requests count.
        target = getattr(msg, "target_component", None)
        if target not in (None, 0, COMPANION_COMPONENT):
            return
        sent_ns = msg.ts1
        if sent_ns not in self.timesync_asked:
            return  # an answer to somebody else's request, or a second answer to ours
        self.timesync_asked.remove(sent_ns)
        rtt = now * 1e9 - sent_ns
        if not 0 <= rtt < 1e9:
            return
        offset = msg.tc1 - (sent_ns + rtt / 2.0)
        if self.offset_ns is not None and abs(offset - self.offset_ns) > rtt + TIMESYNC_JUMP_NS:
            # the autopilot's clock jumped (a reboot restarts it): what the window holds is of
            # the old clock, and its fastest sample would keep the old offset for up to a
            # window of answers. PX4 resets its own filter on such a jump (Timesync::update)
            self.timesync_samples.clear()
        self.timesync_samples.append((rtt, offset))
        if self.state == "running":
            return  # one offset per trial: the stamps keep the schedule's spacing exactly
        self.offset_rtt_ns, self.offset_ns = min(self.timesync_samples)

    # ------------------------------------------------------------------ reports
    def _named(self, now: float, name: str, value: float, stamp_ms: int | None = None) -> None:
        ms = self.vehicle_ms(now) if stamp_ms is None else stamp_ms
        self.gcs.mav.named_value_float_send(ms, name.encode(), float(value))

    def _text(self, text: str) -> None:
        self.gcs.mav.statustext_send(6, ("ILC: " + text).encode()[:50])
        self.log(text)

    # ------------------------------------------------------------------ mission protocol
    def _on_mission_count(self, msg, now: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if getattr(msg, "mission_type", 0) != 0:
            self._mission_ack(peer, 13)  # MAV_MISSION_UNSUPPORTED
            return
        if self.state != "idle":
            self._mission_ack(peer, 14)  # MAV_MISSION_DENIED: a trial is flying
            return
        if msg.count == 0:
            self.items, self.trial = [], None
            self._mission_ack(peer, 0)
            return
        self.upload = _Upload(expected=msg.count, peer=peer)
        self._ask_item(now)

    def _ask_item(self, now: float) -> None:
        up = self.upload
        self.gcs.mav.mission_request_int_send(*up.peer, len(up.items), 0)
        up.asked_at = now

    def _mission_retry(self, now: float) -> None:
        up = self.upload
        if up is None or now - up.asked_at < MISSION_RETRY_S:
            return
        if up.retries >= MISSION_RETRIES:
            self._mission_ack(up.peer, 15)  # MAV_MISSION_OPERATION_CANCELLED
            self.upload = None
            return
        up.retries += 1
        self._ask_item(now)

    def _on_mission_item(self, msg, now: float) -> None:
        up = self.upload
        if up is None:
            if self.items and msg.seq == len(self.items) - 1:  # our final ACK was lost
                self._mission_ack((msg.get_srcSystem(), msg.get_srcComponent()), 0)
            return
        if msg.seq != len(up.items):
            self._ask_item(now)
            return
        up.items.append(
            {
                "command": msg.command,
                "param1": msg.param1,
                "param2": msg.param2,
                "param3": msg.param3,
                "param4": msg.param4,
                "x": msg.x,
                "y": msg.y,
                "z": msg.z,
            }
        )
        up.retries = 0
        if len(up.items) < up.expected:
            self._ask_item(now)
            return
        self.upload = None
        try:
            trial = decode_trial(up.items)
        except ValueError as exc:
            self._text(f"upload refused: {exc}")
            self._mission_ack(up.peer, 1)  # MAV_MISSION_ERROR
            return
        self.items, self.trial = up.items, trial
        self.last_started = None  # a new trial: no start of it is a retransmission yet
        self._mission_ack(up.peer, 0)
        self.log(f"trial {trial.trial_id} stored: {len(trial.headings_deg)} samples")

    def _mission_ack(self, peer, result: int) -> None:
        self.gcs.mav.mission_ack_send(*peer, result, 0)

    def _on_request_list(self, msg, now: float) -> None:
        self.gcs.mav.mission_count_send(
            msg.get_srcSystem(), msg.get_srcComponent(), len(self.items), 0
        )

    def _on_request_item(self, msg, now: float) -> None:
        if not 0 <= msg.seq < len(self.items):
            self._mission_ack((msg.get_srcSystem(), msg.get_srcComponent()), 11)  # INVALID_SEQ
            return
        it = self.items[msg.seq]
        self.gcs.mav.mission_item_int_send(
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            msg.seq,
            2,
            *mission_item_fields(it),
            0,
        )

    # ------------------------------------------------------------------ commands
    def _on_command(self, msg, now: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.command == MAV_CMD_USER_1:
            trial_id = msg.param1
            if trial_id <= 0:
                if self.state != "idle":
                    self._stop(R_ABORT, now, hold=True)
                self._ack(peer, msg.command, 0, 0)
                return
            if msg.confirmation > 0 and trial_id == self.last_started:
                # a retransmission (MAVLink's command protocol counts them in confirmation):
                # the ground station saw neither our ACK nor the trial's start in time. That
                # start was accepted: ACCEPTED again, and the trial is not flown a second time
                # (after a trial that ended, it would have been). A refused start is judged
                # again: a refusal changes nothing
                self._ack(peer, msg.command, 0, 0)
                return
            reason = self._start(trial_id, now)
            if reason is None:
                self.last_started = trial_id
            elif reason != R_ABORT:  # refused as things stand (R_ABORT: flying the start made)
                self.last_started = None  # so a retransmission of it is judged again too
            self._ack(peer, msg.command, 0 if reason is None else 2, reason or 0)
        elif msg.command == MAV_CMD_USER_2:
            if self.last_trial is None or self.last_trial[0] != msg.param1:
                self._ack(peer, msg.command, 2, R_ID)
                return
            self._ack(peer, msg.command, 0, 0)
            self._resend(now, msg.param2, msg.param3)
        else:
            self._ack(peer, msg.command, 3, 0)  # MAV_RESULT_UNSUPPORTED

    def _resend(self, now: float, from_ms: float, to_ms: float) -> None:
        """The last trial's record again, with its original stamps: the sample times and the
        autopilot's ATTITUDE stamped in [t0 + from_ms, t0 + to_ms) (from = to = 0: all of it),
        then its start, end and ``ilc_rse``. The ground station asks window by window, so a
        reply is a bounded burst (a whole trial at once can overflow a starved receiver's
        socket every time, losing the same tail on every request). Kept until the next trial
        starts: the ground station starts one only when it has the record or gave up on it."""
        trial_id, t0_ms, sent = self.last_trial
        if from_ms == 0 and to_ms == 0:
            lo, hi = -math.inf, math.inf
        else:
            lo, hi = t0_ms + from_ms, t0_ms + to_ms
        self._named(now, "ilc_start", trial_id, stamp_ms=t0_ms)
        self._named(now, "ilc_owd", self.last_one_way_ms, stamp_ms=t0_ms)
        for k, ms in enumerate(sent):
            if lo <= ms < hi:
                self._named(now, "ilc_k", k, stamp_ms=ms)
        for ms, yaw in self.last_attitude:  # the autopilot's ATTITUDE.yaw, as it sent it
            if lo <= ms < hi:
                self._named(now, "ilc_att", yaw, stamp_ms=ms)
        flown, why = self.last_end
        self._named(now, "ilc_n", flown)
        self._named(now, "ilc_why", why)
        self._named(now, "ilc_rse", trial_id)

    def _ack(self, peer, command: int, result: int, reason: int) -> None:
        self.gcs.mav.command_ack_send(command, result, 0, reason, *peer)

    def _flight_problem(self, now: float, need_mode: tuple[int, ...]) -> int | None:
        v = self.vehicle
        if now - v.last_rx > self.timeout_s or now - v.heartbeat_at > 2.5:
            return R_AUTOPILOT_LOST
        if v.custom_mode not in need_mode:
            return R_MODE
        if not v.armed:
            return R_DISARMED
        if now - v.landed_at > FRESH_S or v.landed_state != LANDED_IN_AIR:
            return R_LANDED
        return None

    def _start(self, trial_id: float, now: float) -> int | None:
        if self.state != "idle":
            return R_ABORT
        if self.trial is None:
            return self._refuse(R_BAD_UPLOAD, now)
        if self.trial.trial_id != trial_id:
            return self._refuse(R_ID, now)
        problem = self._flight_problem(now, (PX4_AUTO_LOITER, PX4_OFFBOARD))
        if problem is not None:
            return self._refuse(problem, now)
        v = self.vehicle
        if v.position is None or now - v.position_at > FRESH_S:
            return self._refuse(R_NO_POS, now)
        self.hover = v.position
        fresh_yaw = v.yaw_rad is not None and now - v.yaw_at <= FRESH_S
        self.preroll_yaw = v.yaw_rad if fresh_yaw else math.radians(self.trial.headings_deg[0])
        self.state, self.preroll_until = "preroll", now + OFFBOARD_WAIT_S
        # the record's ATTITUDE: from 3 samples before the start on, so that it brackets
        # sample 0 however short the preroll (PX4 may enter OFFBOARD within a millisecond)
        newest = self.recent_attitude[-1][0] if self.recent_attitude else 0
        self.attitude = [
            a for a in self.recent_attitude if a[0] >= newest - 3 * self.trial.sample_time_ms
        ]
        self.next_preroll, self.k, self.sent_ms = now + self.trial.sample_time_ms / 1000.0, 0, []
        self.start_at = now
        self._setpoint(self.preroll_yaw, now)
        # PX4 accepts OFFBOARD once setpoints arrive (COM_OF_LOSS_T): ask after the first, even
        # if the last heartbeat said OFFBOARD (it may be older than a Hold since), and ask for
        # a heartbeat showing the mode now
        self._ask_offboard()
        return None

    def _ask_offboard(self) -> None:
        v = self.vehicle
        self.ap.mav.command_long_send(v.sysid, 1, MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        self.ap.mav.command_long_send(v.sysid, 1, MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0)

    def _offboard_seen(self) -> bool:
        """OFFBOARD, by a heartbeat received after the start: PX4 sends HEARTBEAT at 1 Hz, and
        the last one before it can show a mode a Hold has left since (ours at the previous
        trial's end, or the ground station's before the upload); streamed into that Hold, the
        trial's setpoints would be dropped until the next heartbeat."""
        v = self.vehicle
        return v.custom_mode == PX4_OFFBOARD and v.heartbeat_at > self.start_at

    def _refuse(self, reason: int, now: float) -> int:
        self._named(now, "ilc_rej", reason)
        self._text(f"refused: reason {reason}")
        return reason

    def _setpoint(self, yaw_rad: float, now: float) -> None:
        v = self.vehicle
        self.ap.mav.set_position_target_local_ned_send(
            self.vehicle_ms(now),
            v.sysid,
            1,
            1,
            TYPE_MASK_POSITION_YAW,
            *self.hover,
            0,
            0,
            0,
            0,
            0,
            0,
            yaw_rad,
            0,
        )

    def _preroll(self, now: float) -> None:
        v = self.vehicle
        if self._offboard_seen():
            self.state, self.t0, self.k, self.late_max_s = "running", now, 0, 0.0
            if self.faults is not None:
                self.faults.trial_started(now)
            self._named(now, "ilc_start", self.trial.trial_id)
            self.one_way_ms = (self.offset_rtt_ns or 0.0) / 2e6
            self._named(now, "ilc_owd", self.one_way_ms)
            return
        if now > self.preroll_until or v.custom_mode not in (PX4_AUTO_LOITER, PX4_OFFBOARD):
            self._stop(R_MODE, now, hold=False)
            return
        if now >= self.next_preroll:  # keep the offboard signal alive, ask again for OFFBOARD
            self.next_preroll = now + self.trial.sample_time_ms / 1000.0
            self._setpoint(self.preroll_yaw, now)
            self._ask_offboard()

    def _run(self, now: float) -> None:
        problem = self._flight_problem(now, (PX4_OFFBOARD,))
        if problem is not None:
            self._stop(problem, now, hold=problem not in (R_MODE, R_AUTOPILOT_LOST))
            return
        ts = self.trial.sample_time_ms / 1000.0
        deadline = self.t0 + self.k * ts
        if now < deadline:
            return
        n = len(self.trial.headings_deg)
        if self.k >= n:  # the last sample has been flown for its whole interval
            self._finish(now)
            return
        late_s = now - deadline
        ts_ms = self.trial.sample_time_ms
        if too_late(late_ms(self._stamp_ms(now), self._stamp_ms(self.t0), self.k, ts_ms), ts_ms):
            self._stop(R_LATE, now, hold=True)
            return
        self._setpoint(math.radians(self.trial.headings_deg[self.k]), now)
        sent = self.vehicle_ms(now)
        self.sent_ms.append(sent)
        self.late_max_s = max(self.late_max_s, late_s)
        self._named(now, "ilc_k", self.k, stamp_ms=sent)
        self.k += 1

    def _finish(self, now: float) -> None:
        self.last_trial = (self.trial.trial_id, self.vehicle_ms(self.t0), list(self.sent_ms))
        self.last_attitude = self.attitude  # the same list: filled on for a while
        self.last_one_way_ms = self.one_way_ms
        self.record_until = now + 3 * self.trial.sample_time_ms / 1000.0
        self.last_end = (self.k, 0)
        self._named(now, "ilc_done", self.trial.trial_id)
        self._text(
            f"trial {self.trial.trial_id} done (latest setpoint {1000 * self.late_max_s:.1f} ms)"
        )
        self.state = "idle"
        self._hold()

    def _hold(self) -> None:
        """Hand the vehicle to PX4's Hold (AUTO.LOITER) and stop streaming."""
        self.ap.mav.command_long_send(
            self.vehicle.sysid, 1, MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0
        )

    def _stop(self, reason: int, now: float, hold: bool) -> None:
        if self.state == "running" and self.sent_ms:
            self.last_trial = (self.trial.trial_id, self.vehicle_ms(self.t0), list(self.sent_ms))
            self.last_attitude = self.attitude
            self.last_one_way_ms = self.one_way_ms
            self.last_end = (self.k, reason)
        self.state = "idle"
        if hold and self.vehicle.custom_mode == PX4_OFFBOARD:
            self._hold()
        self._named(now, "ilc_stop", reason)
        self._text(f"stopped at sample {self.k}: reason {reason}")


class _GroundFaults:
    """Test faults on the ground link (``--gcs-loss``, ``--gcs-outage``): each frame either way
    lost with probability ``loss``; everything lost for ``outage[1]`` s from ``outage[0]`` s
    after the first trial started."""

    def __init__(self, loss: float = 0.0, outage=None, seed: int = 1):
        import random

        self.loss, self.outage = float(loss), outage
        self.rng = random.Random(seed)
        self.window = None
        self.dropped = 0

    def trial_started(self, now: float) -> None:
        if self.outage is not None and self.window is None:
            self.window = (now + self.outage[0], now + self.outage[0] + self.outage[1])

    def drop(self, now: float) -> bool:
        w = self.window
        lost = (w is not None and w[0] <= now < w[1]) or self.rng.random() < self.loss
        self.dropped += lost
        return lost

    def wrap(self, conn) -> None:
        raw = conn.write

        def write(buf, _raw=raw):
            if not self.drop(time.monotonic()):
                _raw(buf)

        conn.write = write


def _bound_url(conn, url: str) -> str:
    if url.startswith("udpin:") and hasattr(conn, "port"):
        host, port = conn.port.getsockname()[:2]
        return f"udpin:{host}:{port}"
    return url


def real_time_priority(priority: int) -> str:
    """Ask the kernel to run this process at SCHED_FIFO ``priority`` (0: leave it); what
    happened, in words. A player at normal priority shares the CPU with every busy process: on
    the shared 2-core machine with both cores busy, 4 of 5 trials stopped on a setpoint half a
    sample late, none at SCHED_FIFO 10 (benchmarks/companion_lateness.py; docs/onboard-players.md
    "Scheduling")."""
    if priority <= 0:
        return "normal scheduling (--rt-priority 0)"
    if not hasattr(os, "sched_setscheduler"):
        return "normal scheduling (this system has no SCHED_FIFO)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return (
            f"normal scheduling: SCHED_FIFO {priority} refused ({exc.strerror}); a busy computer "
            "can then delay setpoints: run as root, grant CAP_SYS_NICE (setcap cap_sys_nice+ep "
            "on the python binary) or start it under chrt -f"
        )
    return f"SCHED_FIFO priority {priority}"


def run_companion(
    autopilot_url: str,
    gcs_url: str,
    autopilot_timeout_s=1.0,
    quiet=False,
    gcs_loss: float = 0.0,
    gcs_outage=None,
    rt_priority: int = 10,
) -> int:
    """Run until SIGTERM/SIGINT; exit status 0, or 2 on a URL pymavlink cannot open.
    ``gcs_loss`` / ``gcs_outage`` (start_s, duration_s): test faults on the ground link;
    ``rt_priority``: SCHED_FIFO priority asked for (real_time_priority)."""
    from pymavlink import mavutil

    os.environ.setdefault("MAVLINK20", "1")
    log = (
        (lambda text: None)
        if quiet
        else (lambda text: print(f"gcs-ilc onboard: {text}", file=sys.stderr, flush=True))
    )
    links = []
    for option, url in (("--autopilot", autopilot_url), ("--gcs", gcs_url)):
        try:
            links.append(
                mavutil.mavlink_connection(
                    url, source_system=255, source_component=COMPANION_COMPONENT
                )
            )
        except ModuleNotFoundError as exc:  # pymavlink opens serial ports with pyserial
            print(
                f"gcs-ilc onboard: {option}: expected a link pymavlink can open, got {url!r}"
                f" ({exc.name} is not installed: pip install pyserial)",
                file=sys.stderr,
            )
            for link in links:
                link.close()
            return 2
        except Exception as exc:  # pymavlink raises several kinds for a bad URL
            print(
                f"gcs-ilc onboard: {option}: expected a link pymavlink can open, got {url!r}"
                f" ({exc})",
                file=sys.stderr,
            )
            for link in links:
                link.close()
            return 2
    ap, gcs = links
    import signal

    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    print(
        f"gcs-ilc onboard: routing {_bound_url(ap, autopilot_url)} <-> {_bound_url(gcs, gcs_url)}",
        flush=True,
    )
    comp = Companion(ap, gcs, autopilot_timeout_s, log)
    log(real_time_priority(rt_priority))
    if gcs_loss or gcs_outage:
        comp.faults = _GroundFaults(gcs_loss, gcs_outage)
        comp.faults.wrap(gcs)
    # udpout links start talking so that a udpin peer learns where we are
    ap.mav.heartbeat_send(18, 8, 0, 0, 4)
    try:
        while not stopping:
            now = time.monotonic()
            deadline = comp.next_deadline()
            wait = 0.05 if deadline is None else min(0.05, max(0.0, deadline - now))
            fds = [c.fd for c in (ap, gcs) if getattr(c, "fd", None) is not None]
            if fds:
                select.select(fds, [], [], wait)
            else:
                time.sleep(wait)
            comp.poll()
    except KeyboardInterrupt:
        pass
    log(f"stopped; frames {comp.counters}")
    for link in links:
        link.close()
    return 0
