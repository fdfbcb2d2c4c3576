"""The stream transport on a real autopilot (PX4, ArduCopter): resting and trials.

Every setpoint is SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED, type_mask 0x9F8: x, y, z of
the hover point captured at the start of the campaign and the trial's heading as yaw (radians);
velocity, acceleration and yaw rate ignored (``profiles.TYPE_MASK_POSITION_YAW``). The vehicle
is put in the profile's follow mode (PX4 OFFBOARD after a primed stream; ArduCopter GUIDED
before the stream, which it ignores in other modes).

A real autopilot echoes no per-step target and stamps ATTITUDE on its own clock, so the
response is placed on the trial's grid by interpolation (:mod:`gcs_ilc.link.alignment`):

* lockstep (sitl-mock's test clock): a TIMESYNC request just before setpoint 0 is answered with
  the vehicle time before its step, so setpoint 0 takes effect at ``t0 = tc1 + step``; each
  setpoint is one step, confirmed by an ATTITUDE stamped at or after its step's start (or, when
  those are lost, by the answer to a REQUEST_MESSAGE for ATTITUDE, which does not step the
  clock); a TIMESYNC after the last setpoint proves that the vehicle made exactly one step per
  setpoint (else the trial is invalid).
* real time: setpoints on a drift-free schedule; ``t0`` = the first send on the vehicle's clock
  (TIMESYNC offset) plus half the round trip, uncertain by half the round trip.

Samples the vehicle did not report are NaN and make the trial invalid; the alignment error
bound, the hover deviation (from LOCAL_POSITION_NED) and the clock evidence go into the record's
``stats``. A mode change is read with the profile's failsafe rules.
"""

from __future__ import annotations

import functools
import math
import sys
import time
from collections import Counter, deque

import numpy as np

from gcs_ilc.errors import LinkError, PilotTookOver, VehicleRefused
from gcs_ilc.link import mavparse, profiles, wire
from gcs_ilc.link.alignment import align_reports
from gcs_ilc.link.base import TrialRecord, record_from
from gcs_ilc.link.commands import CommandService, kept
from gcs_ilc.link.connection import ConnectionService
from gcs_ilc.link.mav import HEARTBEAT_PERIOD_S

CMD_REQUEST_MESSAGE = 512
MSG_ATTITUDE = 30
STAMP_RESOLUTION_MS = 1.0  # time_boot_ms is truncated to whole milliseconds
FOLLOW_TRIES = 5
#: Lockstep only: ``yaw_rate`` of a setpoint that names its step in ``time_boot_ms`` (a
#: sitl-mock extension; the field is ignored under YAW_RATE_IGNORE, set in every setpoint sent
#: here, and no sender means 1e9 rad/s): MAVSDK stamps ``time_boot_ms`` with its own clock, so
#: the field alone cannot say it names a step
STEP_TAG_YAW_RATE = 1.0e9
_CONNECTION_SEND = ConnectionService._send  # the pymavlink link's (MAVSDK's has its own)

#: Lockstep: a rest's ``timeout_s`` counts vehicle time (its steps), and its wall-clock guard,
#: there only to end a rest that hangs without a step count moving, is this many times longer.
#: Counted in wall seconds, the timeout ended one flight of a pair at 20 % loss ("not settled
#: within 120 s" after 257 s) while the other settled after 128 s.
REST_WALL_GUARD_FACTOR = 10.0


def rest_timed_out(lockstep: bool, start_ms, now_ms, timeout_s: float) -> bool:
    """Lockstep: whether a rest that began at vehicle time ``start_ms`` has used up its
    ``timeout_s`` by ``now_ms`` (None before the rest's first step: not yet)."""
    if not lockstep or start_ms is None or now_ms is None:
        return False
    return now_ms - start_ms > timeout_s * 1000.0


def rest_wall_deadline(lockstep: bool, timeout_s: float) -> float:
    """The wall-clock end of a rest: ``timeout_s`` from now in real time; in lockstep only the
    guard (REST_WALL_GUARD_FACTOR times it), the timeout itself counting vehicle time."""
    return time.monotonic() + timeout_s * (REST_WALL_GUARD_FACTOR if lockstep else 1.0)


def rest_timeout_text(heading_deg: float, timeout_s: float, lockstep: bool, wall: bool) -> str:
    """What a rest that ran out of time says: of vehicle time, or (lockstep) its wall guard."""
    if lockstep and wall:
        return (
            f"rest_at {heading_deg:.3f} deg: not settled within "
            f"{timeout_s * REST_WALL_GUARD_FACTOR:g} s of wall time (the guard, "
            f"{REST_WALL_GUARD_FACTOR:g}x vehicle.rest_timeout_s)"
        )
    clock = " of vehicle time" if lockstep else ""
    return f"rest_at {heading_deg:.3f} deg: not settled within {timeout_s:g} s{clock}"


class _Repeat:
    """The rest's commands: ``heading_deg`` at every step (as many as a window asks for)."""

    def __init__(self, heading_deg: float):
        self.heading_deg = heading_deg

    def __len__(self) -> int:
        return 1 << 62

    def __getitem__(self, j: int) -> float:
        return self.heading_deg


def _top_up_due(sent: int, k: int, size: int) -> bool:
    """Lockstep window: whether to top it up at step ``k`` with ``sent`` setpoints out and
    reports still queued (with none queued it always is). When setpoint ``k`` is not out, or
    when half the window (``size // 2``) or fewer of its setpoints are in flight: the vehicle
    then steps the next half while this thread reads the reports of the one before (the two
    processes on two cores), instead of idling until the window is used up and read. Topped
    up only once the queue was empty, the window went fill-then-drain: one process ran at a
    time (BENCHMARKS.md section 2)."""
    return sent <= k or sent - k <= size // 2


class _Reports:
    """ATTITUDE and LOCAL_POSITION_NED as the vehicle stamped them."""

    def __init__(self):
        self.attitude: dict[int, float] = {}  # time_boot_ms -> wrapped heading deg
        self.position: list[tuple[int, float, float, float]] = []
        self.latest_t = -math.inf

    def feed(self, msg) -> None:
        kind = msg.get_type()
        if kind == "ATTITUDE":
            t = int(msg.time_boot_ms)
            attitude = self.attitude
            if t not in attitude:  # the first report stamped t is kept
                attitude[t] = wire.yaw_rad_to_heading_deg(msg.yaw)
            if t > self.latest_t:
                self.latest_t = t
        elif kind == "LOCAL_POSITION_NED":
            self.position.append((int(msg.time_boot_ms), msg.x, msg.y, msg.z))

    def latest_heading(self) -> float | None:
        if not self.attitude:
            return None
        return self.attitude[max(self.attitude)]

    def arrays(self):
        t = np.array(sorted(self.attitude), dtype=float)
        return t, np.array([self.attitude[int(x)] for x in t])


KINDS = ("ATTITUDE", "LOCAL_POSITION_NED", "TIMESYNC", "COMMAND_ACK", "PING")


class RealStream:
    """Part of the pymavlink link (connection, commands, clock and flight ops)."""

    _vehicle_next_ms: float | None = None  # lockstep: vehicle time at the start of the next step
    _probe_seq = 0  # lockstep: the seq of the last clock probe's PING (_send_probe)
    _probe_rtt_seq = 0  # the last probe whose round trip was measured
    _last_step_resent = 0  # lockstep: times the last step's setpoint was sent again
    DOUBLED_STEP_CAUSE = "sent again after its step reports and the clock probe were lost"
    #: Lockstep trial setpoints kept in flight at most (:meth:`_lockstep_window`); 1 sends one
    #: and waits for its step, as before the window (no step in ``time_boot_ms``)
    LOCKSTEP_WINDOW_MAX = 32
    #: The mock steps every setpoint that has arrived before it sends that pass's reports, so
    #: a window of W lets at most W steps be made per round trip of wake-ups (the mock's, the
    #: reader's, the flying thread's): with 4 the mock blocked 80-110 times a rest and trial,
    #: with 8 40-60, with 16 25-45 (BENCHMARKS.md section 2, "The trials' own time"). Topped
    #: up at half (:func:`_top_up_due`), 16 keeps 8 setpoints for the vehicle to step while the
    #: ground reads the last 8 steps' reports (a top-up of 8: 520 bytes, one datagram; the
    #: first fill of 16, 1040 bytes, goes in two under the 1000-byte cap)
    LOCKSTEP_WINDOW_MIN = 16
    #: Wall time sitl-mock takes per step when steps come back to back (px4 personality, its
    #: 25 inner-loop ticks and 4 reports: 0.12 ms of its CPU per step in the default mission's
    #: rests and trials, 2026-12-18; 1.1 ms when this was first set): a window covers one
    #: measured round trip at that rate. In a lockstep stream the only round trips measured
    #: after the campaign's first commands are clock probes (:meth:`_note_probe_round_trip`),
    #: sent only when a step is late, and a probe's answer comes after every setpoint in flight
    #: was stepped: two stalls of the machine caught by probes (15 and 25 ms measured at load
    #: 2, beside the 7 round trips of the start's commands, 0.6-0.7 ms) give a p90 past 3.7 ms
    #: (31 steps), and it does not come down: only late steps add samples, and with the
    #: window at 32 a probe waits 32 steps (3.8 ms) behind it, so the window stays at the cap
    #: for the rest of the campaign. Harmless: the window decides neither the steps nor the samples
    #: nor any check, the mock keeps up to 256 early setpoints, and 32 measured no slower than
    #: 8 (BENCHMARKS.md section 2); a link with real latency gets the cap it needs
    LOCKSTEP_STEP_WALL_S = 0.00012
    #: None: the window from the measured round trip; a number: that window (tests, benchmarks)
    lockstep_window: int | None = None
    #: lockstep rests: (steps whose report at their start came, steps made), over the link's
    #: rests (:meth:`_rest_step_heading`)
    _rest_grid_hits: tuple[int, int] = (0, 0)

    @functools.cached_property
    def _step_counts(self) -> Counter:
        """Lockstep step counts (setpoints sent again, clock probes, steps ahead, TIMESYNC
        answers read from a probe, ...): made at first use, and a fresh one at each trial's
        start (:meth:`_fly_stream_real`), whose stats get it, so a trial counts its own steps.
        What the take-off and the rests count goes to the one in use, never into a trial's
        stats. ``VehicleClock._step_counts_add`` counts into it too."""
        return Counter()

    # ------------------------------------------------------------------ one setpoint
    def _send_hover_setpoint(self, heading_deg: float, for_step_ms: int = 0) -> None:
        """The hover point and ``heading_deg``. ``for_step_ms`` (lockstep only, else 0): the
        vehicle time at the start of the step this setpoint is for, in ``time_boot_ms``, which
        PX4 and ArduPilot ignore on this message and sitl-mock's lockstep steps by
        (:meth:`_window_step`)."""
        h = self.hover
        if h is None:
            raise LinkError("no hover point: the campaign's start (prepare) did not run")
        values = (
            for_step_ms,
            *self._hover_head(h),
            self._yaw_of(heading_deg),
            STEP_TAG_YAW_RATE if for_step_ms else 0.0,
        )
        if not self._send_setpoint_frame(values):
            self._send("set_position_target_local_ned", *values)
        self._last_setpoint_at = time.monotonic()

    def _hover_head(self, h) -> tuple:
        """The hover setpoint's fields between its time and its yaw: target ids, frame, mask,
        the hover point, zero velocity and acceleration."""
        st = self._state
        return (
            st.system_id,
            st.component_id,
            profiles.MAV_FRAME_LOCAL_NED,
            profiles.TYPE_MASK_POSITION_YAW,
            h.north_m,
            h.east_m,
            h.down_m,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )

    _last_yaw: tuple = (object(), 0.0)  # (heading object, its wire.heading_to_yaw_rad)

    def _yaw_of(self, heading_deg) -> float:
        """``wire.heading_to_yaw_rad(heading_deg)``, kept for the last heading object: a rest
        sends the same one at every step (:class:`_Repeat`)."""
        last, yaw = self._last_yaw
        if heading_deg is not last:
            yaw = wire.heading_to_yaw_rad(heading_deg)
            self._last_yaw = (heading_deg, yaw)
        return yaw

    #: Bytes of setpoints sent in one datagram at most (:meth:`_send_setpoint_frames`): 1000,
    #: what PX4's MAVLink receiver reads from one UDP datagram on a NuttX build with
    #: networking (``MavlinkReceiver::Run``, ``buf[1000]``; POSIX/SITL builds read 8000)
    SETPOINT_DATAGRAM_BYTES = 1000

    def _send_setpoints(self, items) -> None:
        """Lockstep window: the setpoints ``items`` of ``(heading_deg, for_step_ms)``, in
        order, framed as :meth:`_send_hover_setpoint` frames each, sent in as few datagrams as
        fit ``SETPOINT_DATAGRAM_BYTES`` (one sendto for a window's top-up instead of one per
        setpoint), each frame its own .tlog record; one by one where the frames are not built
        here (:meth:`_send_setpoint_frame`'s cases)."""
        h = self.hover
        if len(items) > 1 and h is not None and self._send_setpoint_frames(items, h):
            self._last_setpoint_at = time.monotonic()
            return
        for heading_deg, for_step_ms in items:
            self._send_hover_setpoint(heading_deg, for_step_ms)

    def _setpoint_framer(self):
        """``(mav, message class)`` where setpoint frames are built here: a pymavlink
        connection sending unsigned MAVLink 2 without a send callback; None otherwise."""
        conn = getattr(self, "_conn", None)
        mav = getattr(conn, "mav", None)
        if (
            mav is None
            or type(self)._send is not _CONNECTION_SEND
            or mav.send_callback is not None
            or mav.signing.sign_outgoing
        ):
            return None
        return mav, sys.modules[type(mav).__module__].MAVLink_set_position_target_local_ned_message

    def _send_setpoint_frames(self, items, h) -> bool:
        framer = self._setpoint_framer()
        raw_write = getattr(self, "_raw_write", None)
        if framer is None or raw_write is None:
            return False
        mav, cls = framer
        head = self._hover_head(h)
        limit = self.SETPOINT_DATAGRAM_BYTES
        with self._send_lock:
            try:
                seq0, frames = mav.seq, []
                for heading_deg, for_step_ms in items:
                    values = (
                        for_step_ms,
                        *head,
                        self._yaw_of(heading_deg),
                        STEP_TAG_YAW_RATE if for_step_ms else 0.0,
                    )
                    buf = mavparse.encode_v2(mav, cls, values)
                    if buf is None:
                        mav.seq = seq0
                        return False
                    frames.append(buf)
                    mav.seq = (mav.seq + 1) % 256
                # each datagram's .tlog records and counters once it is sent, and the
                # sequence number moved past what was sent only: a failed send leaves the
                # link as one-by-one sends would have
                tlog = self._tlog
                mav.seq, sent = seq0, 0
                while sent < len(frames):
                    end, size = sent, 0
                    while end < len(frames) and (end == sent or size + len(frames[end]) <= limit):
                        size += len(frames[end])
                        end += 1
                    raw_write(b"".join(frames[sent:end]))
                    for buf in frames[sent:end]:
                        if tlog is not None:
                            tlog.write(buf, outgoing=True)
                        mav.total_packets_sent += 1
                        mav.total_bytes_sent += len(buf)
                    sent = end
                    mav.seq = (seq0 + sent) % 256
            except (LinkError, KeyboardInterrupt):
                raise
            except Exception as exc:
                raise self._io_error("sending set_position_target_local_ned", exc) from exc
        return True

    def _send_setpoint_frame(self, values) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED of ``values`` (its ``_send`` arguments) on a pymavlink
        connection sending unsigned MAVLink 2 without a send callback: the frame built by
        ``mavparse.encode_v2`` (the bytes pymavlink's ``set_position_target_local_ned_send``
        writes, without its message, header and CRC objects), written and counted as
        ``MAVLink.send`` does, under the send lock. False (nothing sent) otherwise: the caller
        sends through ``_send``."""
        framer = self._setpoint_framer()
        if framer is None:
            return False
        mav, cls = framer
        with self._send_lock:
            try:  # what self._io does, without a context manager per setpoint
                buf = mavparse.encode_v2(mav, cls, values)
                if buf is None:
                    return False
                mav.file.write(buf)
                mav.seq = (mav.seq + 1) % 256
                mav.total_packets_sent += 1
                mav.total_bytes_sent += len(buf)
            except (LinkError, KeyboardInterrupt):
                raise
            except Exception as exc:
                raise self._io_error("sending set_position_target_local_ned", exc) from exc
        return True

    def _drain_reports(self, q, reports: _Reports, linger_s: float = 0.0) -> None:
        end = time.monotonic() + linger_s
        while (msg := self._get(q, end - time.monotonic())) is not None:
            reports.feed(msg)

    def _sync_step_clock(self, q) -> float:
        """Lockstep: one TIMESYNC step; returns (and keeps) the vehicle time of the next step."""
        r = self._timesync(q)
        if r is None:
            raise LinkError("lockstep: no answer to TIMESYNC (link lost)")
        return self._vehicle_next_ms  # set by _timesync: the time after that step

    def _send_probe(self) -> int:
        """Ask for the vehicle's current ATTITUDE (REQUEST_MESSAGE, which does not step it),
        followed by a PING whose ``seq`` names this probe; returns that seq. The vehicle
        handles the two in order, so the PING's reply closes the probe's answer: the COMMAND_ACK
        and then the ATTITUDE just before it are this probe's, never an earlier one's. Only in
        that order (sitl-mock's, which acknowledges first; lockstep is its test clock): with
        the answer first (PX4 sends the message inside its handler) a lost answer would leave
        an older report just before the ACK, read as the answer."""
        self._probe_seq += 1
        self._send_command(CMD_REQUEST_MESSAGE, 0, MSG_ATTITUDE)
        self._send("ping", time.monotonic_ns() // 1000, self._probe_seq, 0, 0)
        return self._probe_seq

    def _note_probe_round_trip(self, reply) -> None:
        """A probe's PING reply echoes our send time (``time_usec``, monotonic): one measured
        round trip (once per probe). In a lockstep stream they are the only round trips
        measured after the campaign's commands, so a link that got slower since is seen."""
        if reply.seq <= self._probe_rtt_seq:
            return
        self._probe_rtt_seq = reply.seq
        rtt_s = time.monotonic() - reply.time_usec / 1e6
        if 0.0 <= rtt_s < 60.0:
            self._step_rtt_s.append(rtt_s)

    def _probe_answer(self, recent, msg, first_seq: int):
        """The ATTITUDE that answered a probe numbered ``first_seq`` or later, when ``msg`` is
        that probe's PING reply and the two messages read before it are its ACK and ATTITUDE;
        else None (not a probe's reply, an earlier probe's, or part of the answer lost)."""
        if msg.get_type() != "PING" or msg.target_system != self._source[0]:
            return None
        self._note_probe_round_trip(msg)
        if msg.seq < first_seq or len(recent) < 3:
            return None
        ack, answer = recent[-3], recent[-2]  # recent[-1] is msg
        if (
            ack.get_type() != "COMMAND_ACK"
            or ack.command != CMD_REQUEST_MESSAGE
            or answer.get_type() != "ATTITUDE"
        ):
            return None
        return answer

    def _step_setpoint(self, q, reports: _Reports, heading_deg: float, give_up_s: float) -> bool:
        """Lockstep: one setpoint, one step. True once the vehicle made the step (an ATTITUDE
        stamped at or after the step's start); when none comes in time the clock is probed
        (:meth:`_send_probe`) and the setpoint is sent again only when the answer to a probe
        sent after it shows the clock did not move. False when nothing came back within
        ``give_up_s``.

        A probe whose answer is incomplete (its ACK, its ATTITUDE or its PING reply lost) is
        probed again, never taken as "the clock stood still", and an answer is paired with its
        probe by the PING's seq: with counted ACKs, a lost ACK, a lost answer or a reader
        starved past a few step timeouts paired an earlier step's answer (stamped in the step
        before) with this step's probe, and the setpoint sent again made the vehicle step twice
        on it (at 20 % loss, and once loss-free on a loaded machine)."""
        if self._vehicle_next_ms is None:
            self._sync_step_clock(q)
        start_ms = self._vehicle_next_ms
        resent = 0

        def send_again() -> None:
            nonlocal resent
            self._step_counts["setpoints_resent"] += 1
            resent += 1
            self._send_hover_setpoint(heading_deg)

        self._send_hover_setpoint(heading_deg)
        if not self._await_step(q, reports, start_ms, give_up_s, send_again):
            return False
        if reports.latest_t >= start_ms + self.step_ms:
            # a report from a step after this one: the vehicle is ahead of the steps counted
            # here, so an earlier setpoint made two. Counted (a trial with one is invalid), and
            # the count follows the vehicle: left behind, a later lost setpoint would be taken
            # as stepped, and a doubled step plus a missed one is the right number of steps
            # with a record shifted between
            ahead = math.floor((reports.latest_t - start_ms) / self.step_ms)
            self._step_counts["steps_ahead_of_setpoints"] += ahead
            start_ms += ahead * self.step_ms
        self._vehicle_next_ms = start_ms + self.step_ms
        self._last_step_resent = resent
        return True

    def _await_step(
        self,
        q,
        reports: _Reports,
        start_ms: float,
        give_up_s: float,
        send_again,
        wait_s: float | None = None,
        sent_s: float | None = None,
    ):
        """Lockstep: wait until the vehicle made the step starting at ``start_ms`` (an ATTITUDE
        stamped at or after it; True), or ``give_up_s`` passed without it (False). When no step
        comes within a step timeout (``wait_s``, counted from ``sent_s``, the setpoint's send,
        when given) the clock is probed (:meth:`_send_probe`); an answer to a probe sent from
        now on that shows the clock before ``start_ms`` means the setpoint did not arrive:
        ``send_again()`` sends it (and what follows it) again."""
        timeout_s = self._step_timeout if wait_s is None else (lambda: wait_s)
        first_deadline = (time.monotonic() if sent_s is None else sent_s) + timeout_s()

        def probed() -> None:
            self._step_counts["clock_probes"] += 1

        return self._await_lockstep_step(
            q,
            lambda: reports.latest_t >= start_ms,
            reports.feed,
            start_ms,
            give_up_s,
            send_again,
            timeout_s,
            first_deadline,
            probed,
        )

    def _await_lockstep_step(
        self,
        q,
        done,
        feed,
        before_ms: float,
        give_up_s: float,
        send_again,
        timeout_s,
        deadline: float,
        probed,
        skip_probe=None,
        send_probe=None,
    ) -> bool:
        """Lockstep: the wait for a step, for every stream (real autopilots' and the ideal
        vehicle's, one setpoint or a window): read and ``feed`` messages until ``done()`` (True)
        or ``give_up_s`` passed (False). When nothing came by ``deadline`` the clock is probed
        (:meth:`_send_probe`, or ``send_probe()`` when given, then ``probed()``; not when
        ``skip_probe()`` says the step showed up by another way) and the deadline moved a
        ``timeout_s()`` on; an answer to a probe sent from now on stamped before ``before_ms``
        (the step's start) means the setpoint did not arrive: ``send_again()`` sends it (and
        what follows it) again."""
        give_up = time.monotonic() + give_up_s
        first_seq = self._probe_seq + 1  # probes sent from now on
        recent: deque = deque((), 3)  # positional: half the cost of maxlen=3
        while True:
            if done():
                return True
            now = time.monotonic()
            msg = self._get(q, min(deadline, give_up) - now)
            if msg is not None:
                if msg.get_type() != "PING":  # only a PING reply closes a probe's answer
                    feed(msg)
                    recent.append(msg)
                    continue
                now = time.monotonic()  # read only where it is used: not per report
                feed(msg)
                recent.append(msg)
                answer = self._probe_answer(recent, msg, first_seq)
                if answer is not None and answer.time_boot_ms < before_ms:
                    # the vehicle handled a probe sent after the setpoint and its clock has
                    # not reached the step's start: the setpoint was lost
                    send_again()
                    first_seq = self._probe_seq + 1
                    deadline = now + timeout_s()
                continue
            now = time.monotonic()
            if now >= give_up:
                return False
            if now >= deadline:
                if skip_probe is not None and skip_probe():
                    continue
                if send_probe is None:
                    # in copies on a lossy link (clock._probe_copies): any copy's answer
                    # tells, each was sent after the setpoint, and one in 3 probes comes
                    # back whole at 20 % loss, each miss a step timeout more
                    for _ in range(self._probe_copies()):
                        self._send_probe()
                else:
                    send_probe()
                probed()
                deadline = now + timeout_s()

    def _lockstep_window(self) -> int:
        """How many trial setpoints to keep in flight in lockstep: enough to cover one
        measured round trip (p90) at the mock's step rate, LOCKSTEP_WINDOW_MIN to _MAX. 1 (one
        setpoint, then its step) for a backend with its own setpoint sender (MAVSDK), which
        sends no step tag."""
        if type(self)._send_hover_setpoint is not RealStream._send_hover_setpoint:
            return 1
        if self.lockstep_window is not None:
            return max(1, int(self.lockstep_window))
        key = self._figures_key()  # asked at every step of a rest: kept until its inputs move
        if key is not None:
            key = (
                key,
                self.LOCKSTEP_STEP_WALL_S,
                self.LOCKSTEP_WINDOW_MIN,
                self.LOCKSTEP_WINDOW_MAX,
            )
        return kept(self, "_window_memo", key, self._lockstep_window_of_rtt)

    _window_memo: tuple = (None, None)  # (key, _lockstep_window) of the last call
    _step_figures_memo: tuple = (None, None)  # (key, _lockstep_step_figures) of the last call

    def _lockstep_step_figures(self) -> tuple[float, float, int]:
        """``(_lockstep_step_budget_s(), _window_probe_timeout(), _lockstep_window())``, what
        each lockstep step of a trial or rest asks for: kept under one key (``_figures_key``
        and the window's settings) until one of their inputs changes, while none of the three
        is replaced on the class or the instance; else each asked for."""
        cls = type(self)
        d = self.__dict__
        key = None
        if (
            cls._lockstep_step_budget_s is _BUDGET
            and cls._window_probe_timeout is _PROBE_TIMEOUT
            and cls._lockstep_window is _WINDOW
            and "_lockstep_step_budget_s" not in d
            and "_window_probe_timeout" not in d
            and "_lockstep_window" not in d
        ):
            key = self._figures_key()
        if key is not None:
            key = (
                key,
                self.lockstep_window,
                cls._send_hover_setpoint is RealStream._send_hover_setpoint,
                self.LOCKSTEP_STEP_WALL_S,
                self.LOCKSTEP_WINDOW_MIN,
                self.LOCKSTEP_WINDOW_MAX,
            )
        return kept(self, "_step_figures_memo", key, self._lockstep_step_figures_computed)

    def _lockstep_step_figures_computed(self) -> tuple[float, float, int]:
        return (
            self._lockstep_step_budget_s(),
            self._window_probe_timeout(),
            self._lockstep_window(),
        )

    _probe_timeout_memo: tuple = (None, None)  # (key, _window_probe_timeout) of the last call

    def _figures_key(self):
        """None: a stream without the command service's measure keeps no figure (the link's
        ``CommandService._figures_key``, before this class in its bases, says what they
        depend on)."""
        return None

    def _lockstep_window_of_rtt(self) -> int:
        rtt = self._rtt_p90()
        if rtt is None:
            return self.LOCKSTEP_WINDOW_MIN
        cover = 1 + math.ceil(rtt / self.LOCKSTEP_STEP_WALL_S)
        return int(min(self.LOCKSTEP_WINDOW_MAX, max(self.LOCKSTEP_WINDOW_MIN, cover)))

    def _window_probe_timeout(self) -> float:
        """How long after a windowed setpoint's send its step is waited for before the clock is
        probed: 1.5 measured round trips (p90), not the 4 of a lone setpoint (no more than
        those). Several setpoints are in flight, so a lost one holds up the whole window; a
        probe sent early only costs the probe (the vehicle handles it after the setpoint, so
        its answer never shows a clock that the setpoint did not move). At 200 ms of latency
        and 5 % loss the 4 round trips made a rest of 200 steps take 11 s instead of 3.
        Asked at every windowed step: kept until what it is computed from changes
        (``_figures_key``)."""
        key = self._figures_key()
        return kept(self, "_probe_timeout_memo", key, self._window_probe_timeout_of_rtt)

    def _window_probe_timeout_of_rtt(self) -> float:
        rtt = self._rtt_p90()
        wait_s = self._step_timeout()
        if rtt is None:
            return wait_s
        return max(self.MIN_STEP_TIMEOUT_S, min(wait_s, 1.5 * rtt))

    def _window_step(
        self, q, reports: _Reports, win: dict, commands, k: int, give_up_s: float, wait_s=None
    ):
        """Lockstep with several setpoints in flight (a sitl-mock extension, docs/autopilots.md
        "Lockstep"): each setpoint names its step in ``time_boot_ms`` (the vehicle time at the
        step's start, ``t0 + j * step``); the mock steps strictly in order, keeps early ones
        and drops one whose step was made. Tops the window up to ``win["size"]`` setpoints past
        the last confirmed step, then waits, as :meth:`_step_setpoint` does, for step ``k``: an
        ATTITUDE stamped at or after its start. When none comes in time the clock is probed;
        an answer to a probe sent after the last send showing the clock before step ``k``
        means setpoint ``k`` did not arrive (its step would have been made: the steps before it
        were), so it and the ones after it not yet confirmed are sent again: only setpoints
        whose step did not happen, and a copy that arrives anyway is dropped by the mock, so no
        step is ever made twice. True once step ``k`` was made, False after ``give_up_s``
        without it. ``wait_s``: ``_window_probe_timeout()`` when the caller has it."""
        step = self.step_ms
        t0 = win["t0"]

        def tag(j: int) -> int:
            return int(math.floor(t0 + j * step + 1e-6))

        n = len(commands)
        sent_at = win.setdefault("sent_at", {})  # setpoint index -> its latest send

        def top_up() -> None:
            j0, end = win["sent"], min(n, k + win["size"])
            if j0 >= end:
                return
            self._send_setpoints([(commands[j], tag(j)) for j in range(j0, end)])
            now = time.monotonic()
            for j in range(j0, end):
                sent_at[j] = now
            win["sent"] = end

        # Topped up when setpoint k is not out yet, no report waits to be read, or half the
        # window or less is in flight (_top_up_due), else left to a later step
        if _top_up_due(win["sent"], k, win["size"]) or q.empty():
            top_up()
        start_ms = t0 + k * step

        def send_again() -> None:
            now = time.monotonic()
            for j in range(k, win["sent"]):
                self._send_hover_setpoint(commands[j], tag(j))
                sent_at[j] = now
            self._step_counts["setpoints_resent"] += win["sent"] - k

        if wait_s is None:
            wait_s = self._window_probe_timeout()
        stepped = self._await_step(
            q, reports, start_ms, give_up_s, send_again, wait_s, sent_at.get(k)
        )
        # the sends of setpoints before k are never read again (only sent_at[k] is): dropped,
        # from the first index not dropped yet (every index added is k or later)
        for j in range(win.get("dropped", 0), k):
            sent_at.pop(j, None)
        win["dropped"] = max(k, win.get("dropped", 0))
        if not stepped:
            return False
        beyond = t0 + win["sent"] * step
        if reports.latest_t >= beyond:
            # a step no setpoint of ours was sent for yet: something else stepped it
            ahead = math.floor((reports.latest_t - beyond) / step) + 1
            self._step_counts["steps_ahead_of_setpoints"] += ahead
        self._vehicle_next_ms = start_ms + step
        self._last_step_resent = 0  # a tagged copy never steps the vehicle again
        return True

    def _check_step_count(self, q, reports: _Reports, t0: float, n: int, reasons) -> None:
        """Lockstep, after the last setpoint: that the vehicle made exactly one step per
        setpoint. One TIMESYNC: its answer carries the vehicle time before its own step, which
        must be ``t0 + n * step``. It is not asked again: a retry would step the vehicle again,
        and whether the lost try had stepped it (its answer lost) or not (the request lost)
        cannot be told, so a retry's answer read one step too many as a doubled setpoint (the
        20 % loss cells). Instead the clock is read without stepping it (REQUEST_MESSAGE
        ATTITUDE): its last report is in step ``n - 1`` (the TIMESYNC lost) or ``n`` (its
        answer lost); step ``n`` is also what a doubled last setpoint with the TIMESYNC lost
        would show, so it passes only when the last setpoint was not sent again (an earlier
        doubled one shows as a report from a step ahead, :meth:`_step_setpoint`)."""
        expect = t0 + n * self.step_ms
        end = self._timesync(q, tries=1, answer_from_probe=False)
        if end is not None:
            if abs(end.vehicle_ms - expect) > 0.5:
                steps = (end.vehicle_ms - t0) / self.step_ms
                reasons.append(
                    f"the vehicle made {steps:.0f} steps for {n} setpoints "
                    f"({self._extra_steps_cause()})"
                )
            else:
                self._vehicle_next_ms = end.vehicle_ms + self.step_ms
            return
        stamp = self._read_clock(q, reports)
        if stamp is None:
            reasons.append("link lost: no answer to TIMESYNC or REQUEST_MESSAGE after the trial")
            return
        m = math.floor((stamp - t0) / self.step_ms)  # the step the vehicle's clock is in
        resent = self._last_step_resent
        if m == n - 1 or (m == n and not resent):
            self._vehicle_next_ms = t0 + (m + 1) * self.step_ms
            self._step_counts["step_count_read_without_timesync"] += 1
            return
        reasons.append(
            f"the vehicle's clock is in step {m} after {n} setpoints and a TIMESYNC whose "
            f"answer was lost ({self._extra_steps_cause() if m > n - 1 else 'steps missing'})"
        )

    def _read_clock(self, q, reports: _Reports) -> float | None:
        """The vehicle time of the last report it made, without stepping it: the ATTITUDE that
        answers a probe (:meth:`_send_probe`), asked until the measured loss cannot explain
        the silence."""
        first_seq = self._probe_seq + 1  # any of these probes: all were sent after the trial
        recent: deque = deque((), 3)  # positional: half the cost of maxlen=3
        for _ in range(self._probe_tries_to_give_up()):
            self._send_probe()
            deadline = time.monotonic() + self._retry_s()
            while (msg := self._get(q, deadline - time.monotonic())) is not None:
                reports.feed(msg)
                recent.append(msg)
                answer = self._probe_answer(recent, msg, first_seq)
                if answer is not None:
                    return float(answer.time_boot_ms)
            if self._link_gone():
                return None
        return None

    def _extra_steps_cause(self) -> str:
        """Why a lockstep vehicle made more steps than the trial had setpoints."""
        if self._step_counts.get("setpoints_resent", 0):
            return f"a setpoint sent twice: {self.DOUBLED_STEP_CAUSE}"
        return "its clock ran on without setpoints: a gap in the stream"

    def _before_real_trial(self, q, reports: _Reports) -> None:
        """Hook: what a backend must do right before a trial's first setpoint (nothing here)."""

    # ------------------------------------------------------------------ follow mode
    def _judge(self, mode: int, since_setpoint_s: float) -> tuple[str, str]:
        return self.profile.judge_mode_change(mode, since_setpoint_s, self.failsafe_param_value)

    def _since_setpoint_s(self, reports: _Reports, last_setpoint_ms: float | None) -> float:
        wall = time.monotonic() - self._last_setpoint_at
        if self.lockstep and last_setpoint_ms is not None and reports.latest_t > -math.inf:
            return max(0.0, (reports.latest_t - last_setpoint_ms) / 1000.0)
        return wall

    def _rest_real(self, heading_deg, tolerance_deg, samples, timeout_s) -> float:
        """Hold the hover point with yaw ``heading_deg`` in the follow mode until the reported
        heading changed by less than ``tolerance_deg`` over ``samples`` consecutive steps."""
        p = self.profile
        self._require_link("rest_at")
        deadline = rest_wall_deadline(self.lockstep, timeout_s)
        start_ms = self._vehicle_next_ms  # lockstep: the vehicle time the rest began at
        ts = self.sample_time_s
        follow = p.follow_mode
        if p.takeoff.mode_before_arming == follow and self._fresh_mode() != follow:
            # ArduCopter uses setpoints only in GUIDED: be there before the stream
            self._set_mode(follow, f"set mode {p.mode_name(follow)}")
        reports = _Reports()
        last_h = None
        settled = primed = tries = 0
        asked = self._fresh_mode() == follow
        next_send = time.monotonic()
        win = None  # lockstep: the rest's setpoints in flight (_rest_window_step)
        windowed = None  # the step just made by the window: (heading judged, step start)
        with self._subscribe(*KINDS) as q:
            while True:
                now = time.monotonic()
                if start_ms is None:
                    start_ms = self._vehicle_next_ms
                if now > deadline or rest_timed_out(
                    self.lockstep, start_ms, self._vehicle_next_ms, timeout_s
                ):
                    raise LinkError(
                        rest_timeout_text(heading_deg, timeout_s, self.lockstep, now > deadline)
                    )
                problem = self._link_gone()  # vehicle.link_timeout_s of silence, or a reboot
                if problem:
                    raise LinkError(f"rest_at: {problem}")
                if self.lockstep:
                    budget_s, wait_s, size = self._lockstep_step_figures()
                    steady = asked and self._fresh_mode() == follow
                    win, windowed, stepped = self._rest_window_step(
                        q,
                        reports,
                        heading_deg,
                        win,
                        steady,
                        samples - settled,
                        budget_s,
                        size,
                        wait_s,
                    )
                    if not stepped:
                        if self._heartbeat_age() > 2 * HEARTBEAT_PERIOD_S:
                            settled = 0  # an outage: keep stepping until the vehicle is back
                            continue
                        gone = self._link_gone()  # a rebooted vehicle's clock is not ours
                        raise LinkError(
                            f"rest_at: {gone or 'the vehicle made no step on our setpoints'}"
                            f" within {budget_s:.1f} s"
                        )
                else:
                    if now >= next_send:
                        self._send_hover_setpoint(heading_deg)
                        next_send = max(next_send + ts, now)
                    self._drain_reports(q, reports, max(0.0, next_send - time.monotonic()))
                primed += 1
                mode = self._fresh_mode()
                if mode != follow:
                    if asked:
                        kind, text = self._judge(mode, self._since_setpoint_s(reports, None))
                        if kind == "pilot":
                            raise PilotTookOver(f"rest_at: {text}")
                        asked = False  # the failsafe took it: prime again, ask again
                        primed = 0
                    if primed >= 2:
                        tries += 1
                        try:
                            self._set_mode(follow, f"set mode {p.mode_name(follow)}")
                            asked = True
                        except VehicleRefused as exc:
                            if tries >= FOLLOW_TRIES or exc.result not in (
                                "MAV_RESULT_DENIED",
                                "MAV_RESULT_TEMPORARILY_REJECTED",
                            ):
                                raise
                            primed = 0
                    settled = 0
                    continue
                if self.lockstep:
                    h = self._rest_step_heading(q, reports, windowed)
                else:
                    h = reports.latest_heading()
                if h is None:
                    continue
                if last_h is not None and abs(wire.wrap_deg(h - last_h)) < tolerance_deg:
                    settled += 1
                else:
                    settled = 0
                last_h = h
                if settled >= samples:
                    self._rest_heading_deg = float(heading_deg)
                    return h

    def _rest_window_step(
        self,
        q,
        reports: _Reports,
        heading_deg,
        win,
        steady,
        room,
        give_up_s,
        size=None,
        wait_s=None,
    ):
        """Lockstep, one step of a rest; returns (win, heading, stepped). ``heading`` is None
        when the step went one setpoint at a time (the caller reads the latest report, as
        before), else the heading the window's step is judged by.

        While the vehicle follows our setpoints (``steady``) the rest keeps several of them in
        flight, each naming its step (:meth:`_window_step`, the trials' window), instead of
        paying a round trip per step; but never one past the earliest step the rest can end
        at: with ``room`` = samples still to settle, steps ``k .. k + room - 1`` are made by the
        one-setpoint-at-a-time rest too (each step settles at most one more sample), all on
        the same heading. That bound never moves back, so when the rest ends no setpoint is in
        flight past its last step, and the vehicle made the same steps on the same setpoints:
        the samples after it are those of the one-at-a-time rest. The window's step is judged
        by its earliest report (stamped from the step's start on; the link keeps their order),
        which is the report the one-at-a-time rest reads when it sees the step made.
        Setpoints still in flight when the vehicle stops following are confirmed first, then
        the rest goes one at a time again (mode changes at the same step as before). ``size``
        and ``wait_s``: ``_lockstep_window()`` and ``_window_probe_timeout()`` when the caller
        has them (:meth:`_lockstep_step_figures`)."""
        if win is not None and not steady and win["sent"] <= win["k"]:
            win = None  # nothing in flight: one setpoint at a time from here
        if not (steady or win is not None):
            size = 1
        elif size is None:
            size = self._lockstep_window()
        if win is None and (size <= 1 or not steady or self._vehicle_next_ms is None):
            return None, None, self._step_setpoint(q, reports, heading_deg, give_up_s)
        if win is None:
            win = {"t0": self._vehicle_next_ms, "sent": 0, "k": 0, "size": 1}
        k = win["k"]
        win["size"] = max(1, min(size, room)) if steady else 1
        stepped = self._window_step(q, reports, win, _Repeat(heading_deg), k, give_up_s, wait_s)
        if not stepped:
            return win, None, False  # kept: its setpoints in flight are still the rest's
        start_ms = win["t0"] + k * self.step_ms
        h = self._earliest_heading(reports, start_ms)
        win["k"] = k + 1
        if win["sent"] <= win["k"] and not steady:
            win = None  # nothing in flight: one setpoint at a time from here
        return win, h, True

    def _rest_step_heading(self, q, reports: _Reports, windowed: float | None) -> float | None:
        """Lockstep: the heading the rest judges the step just made by: its ATTITUDE stamped at
        the step's start, the report a rest of one setpoint at a time reads on a clean link,
        asked for again when it was lost (REQUEST_MESSAGE, p2 = its time_boot_ms: sitl-mock's
        extension on its test clock, which does not step it). Judged by whichever of its
        reports came instead (the step's later one, a clock probe's answer, the next step's),
        the rest's settling followed what the link lost, and sitl-mock's loss pattern moves
        with wall time (it draws per packet, its heartbeats come by wall time): through 20 %
        loss the rest ended at a load-dependent step. A vehicle whose reports are not on the
        step grid (most steps without a report at their start) is judged as before:
        ``windowed`` (the window's earliest report of the step) or the latest report."""
        start_ms = self._vehicle_next_ms - self.step_ms
        t = int(round(start_ms))
        fallback = reports.latest_heading() if windowed is None else windowed
        hits, steps = self._rest_grid_hits
        h = reports.attitude.get(t) if abs(start_ms - t) < 1e-6 else None
        self._rest_grid_hits = (hits + (h is not None), steps + 1)
        if h is not None:
            return h
        if 2 * hits <= steps:  # not (yet) seen on the grid: nothing to ask for
            return fallback

        def wanted():
            return [] if t in reports.attitude else [(MSG_ATTITUDE, t)]

        asked: dict = {}
        # in copies, as the ideal vehicle's rest asks (offboard._rest_reports_again): at 20 %
        # loss one ask in 3 went unanswered and waited a round's 30 ms before the next
        from gcs_ilc.link.offboard import _request_copies

        self._request_past_reports(
            q,
            wanted,
            reports.feed,
            lambda: len(reports.attitude),
            asked,
            copies=_request_copies(self._try_failure_p()),
        )
        self._step_counts["rest_reports_requested_again"] += 1
        return reports.attitude.get(t, fallback)

    def _earliest_heading(self, reports: _Reports, start_ms: float) -> float | None:
        """The heading of the earliest report stamped at or after ``start_ms`` (a step's start),
        that step's when one of its reports came."""
        t0 = math.ceil(start_ms - 1e-6)
        for t in range(t0, t0 + int(math.ceil(self.step_ms))):
            if t in reports.attitude:
                return reports.attitude[t]
        later = [t for t in reports.attitude if t >= t0]
        return reports.attitude[min(later)] if later else reports.latest_heading()

    # ------------------------------------------------------------------ a trial
    def _fly_stream_real(self, commands, stats, progress) -> TrialRecord:
        n = len(commands)
        reasons: list[str] = []
        reports = _Reports()
        follow = self.profile.follow_mode
        t0 = None
        t0_unc = STAMP_RESOLUTION_MS
        flown = 0
        last_setpoint_ms = None
        longest_gap_s = 0.0  # the longest time between two setpoints of this trial
        self._step_counts = Counter()
        with self._subscribe(*KINDS) as q:
            try:
                if self._fresh_mode() != follow:
                    raise LinkError(
                        f"vehicle in {self.profile.mode_name(self._fresh_mode())}, "
                        f"not {self.profile.mode_name(follow)}: call rest_at first"
                    )
                self._before_real_trial(q, reports)
                if self.lockstep:
                    t0 = self._sync_step_clock(q)
                    stats["t0_from"] = "TIMESYNC before setpoint 0 (lockstep)"
                    win = {"t0": t0, "sent": 0, "size": self._lockstep_window()}
                    stats["lockstep_window"] = win["size"]
                else:
                    off = self._clock_offset_ms()
                    if off is None:
                        raise LinkError("no answer to TIMESYNC: the vehicle clock is unknown")
                    offset_ms, t0_unc = off
                    one_way_ms = t0_unc - STAMP_RESOLUTION_MS  # half the round trip
                    stats["t0_from"] = "TIMESYNC offset + half round trip (real time)"
                start = time.monotonic() + self.sample_time_s
                for k, c in enumerate(commands):
                    if self.lockstep:
                        if last_setpoint_ms is not None:  # vehicle time since the previous one
                            longest_gap_s = max(
                                longest_gap_s, (self._vehicle_next_ms - last_setpoint_ms) / 1e3
                            )
                        last_setpoint_ms = self._vehicle_next_ms
                        budget_s, wait_s, _ = self._lockstep_step_figures()
                        if win["size"] > 1:
                            stepped = self._window_step(
                                q, reports, win, commands, k, budget_s, wait_s
                            )
                        else:
                            stepped = self._step_setpoint(q, reports, c, budget_s)
                        if not stepped:
                            reasons.append(
                                self._link_problem()
                                or f"link lost: no vehicle step for setpoint {k} "
                                f"within {budget_s:.1f} s"
                            )
                            break
                    else:
                        due = start + k * self.sample_time_s
                        self._drain_reports(q, reports, max(0.0, due - time.monotonic()))
                        sent = time.monotonic()
                        if k > 0:
                            longest_gap_s = max(longest_gap_s, sent - self._last_setpoint_at)
                        self._send_hover_setpoint(c)
                        if k == 0:
                            t0 = 1000.0 * sent + offset_ms + one_way_ms
                    flown = k + 1
                    mode = self._fresh_mode()
                    if mode != follow:
                        # the failsafe may have fired in an earlier gap than the latest one
                        # (the mode arrives with the next HEARTBEAT): the longest counts
                        since = max(
                            longest_gap_s, self._since_setpoint_s(reports, last_setpoint_ms)
                        )
                        kind, text = self._judge(mode, since)
                        if kind == "pilot":
                            stats["pilot_took_over"] = True
                        reasons.append(text)
                        break
                    # lockstep: each step was just confirmed by the vehicle, so a gap in its
                    # heartbeats (3 in a row lost: about 1 % a second at 20 % loss, which
                    # spoiled a trial in 10) is no lost link; only a reboot or
                    # vehicle.link_timeout_s of silence is. Real time: 3 s without one is.
                    problem = self._link_gone() if self.lockstep else self._link_problem()
                    if problem:
                        reasons.append(problem)
                        break
                    if progress is not None and (not self.lockstep or k % 50 == 0 or k == n - 1):
                        progress(k + 1, n)
                ahead = self._step_counts.get("steps_ahead_of_setpoints", 0)
                if self.lockstep and ahead and not reasons:
                    reasons.append(
                        f"the vehicle made {ahead} step(s) more than the setpoints sent "
                        f"({self._extra_steps_cause()})"
                    )
                if self.lockstep and not reasons:
                    self._check_step_count(q, reports, t0, n, reasons)
                    self._drain_reports(q, reports)
                    if self.recover_missing and not stats.get("pilot_took_over"):
                        self._recover_grid_reports(q, reports, t0, flown, stats)
                else:
                    self._drain_reports(q, reports, linger_s=2 * self.sample_time_s + 0.05)
            except LinkError as exc:
                reasons.append(self._link_problem() or str(exc))
        stats.update(self._step_counts)
        return self._judge_real_record(commands, reports, t0, t0_unc, flown, reasons, stats)

    def _on_grid(self, reports: _Reports, t0: float, n: int) -> bool:
        """Lockstep: whether this vehicle's reports fall on the sample instants (its loop ticks
        from 0 on the stepped clock and the report interval divides the step, docs/autopilots.md
        "Lockstep"): most instants the reports span have a report stamped exactly there. Then
        sample k is that report and nothing else; a lost one is asked for again, never
        interpolated from its neighbours half a sample away."""
        if not self.lockstep or not reports.attitude:
            return False
        ts_ms = self.sample_time_s * 1000.0
        grid = [round(t0 + k * ts_ms) for k in range(n)]
        lo, hi = min(reports.attitude), max(reports.attitude)
        spanned = [t for t in grid if lo <= t <= hi]
        hits = sum(t in reports.attitude for t in spanned)
        return bool(spanned) and 2 * hits > len(spanned)

    def _recover_grid_reports(self, q, reports: _Reports, t0, flown: int, stats) -> None:
        """Lockstep, reports on the sample instants: ask again for the ATTITUDE of each instant
        whose report was lost (REQUEST_MESSAGE ATTITUDE, p2 = its time_boot_ms: sitl-mock's
        extension on its test clock; PX4 and ArduPilot ignore p2 and send their current
        ATTITUDE, stamped at another time, so nothing is put on an instant it was not
        reported at)."""
        if t0 is None or flown <= 0 or not self._on_grid(reports, t0, flown):
            return
        ts_ms = self.sample_time_s * 1000.0

        def wanted():
            grid = (round(t0 + k * ts_ms) for k in range(flown))
            return [(MSG_ATTITUDE, t) for t in grid if t not in reports.attitude]

        self._request_past_reports(q, wanted, reports.feed, lambda: len(reports.attitude), stats)
        self._drain_reports(q, reports)

    def _judge_real_record(self, commands, reports, t0, t0_unc, flown, reasons, stats):
        n = len(commands)
        ts_ms = self.sample_time_s * 1000.0
        heading = np.full(n, np.nan)
        vtime = np.full(n, -1, dtype=np.int64)
        if t0 is not None:
            t, h = reports.arrays()
            interval = self.attitude_interval_ms or ts_ms / 2
            max_gap = min(ts_ms, 3.0 * interval)
            on_grid = self._on_grid(reports, t0, flown)
            a = align_reports(t, h, t0, ts_ms, n, max_gap, t0_unc, interpolate=not on_grid)
            stats.update(a.stats())
            stats["alignment_t0_uncertainty_ms"] = t0_unc
            stats["vehicle_t0_ms"] = t0
            heading = a.heading_deg.copy()
            ok = np.isfinite(heading)
            vtime[ok] = np.round(a.grid_ms[ok]).astype(np.int64)
            if flown < n:
                heading[flown:] = np.nan
                vtime[flown:] = -1
            missing = int(np.count_nonzero(np.isnan(heading[:flown])))
            if missing > self.max_missing_samples and not reasons:
                first = int(np.flatnonzero(np.isnan(heading[:flown]))[0])
                reasons.append(
                    f"{missing} of {n} samples not reported by the vehicle (first at sample "
                    f"{first}; "
                    + (
                        "lockstep: only the report at a sample instant is that sample)"
                        if on_grid
                        else f"gaps over {max_gap:.0f} ms are not interpolated)"
                    )
                )
            # how far the vehicle strayed from the hover point during the trial
            end_ms = t0 + n * ts_ms
            d = [
                self.hover.distance_m(x, y, z)
                for (tp, x, y, z) in reports.position
                if t0 - ts_ms <= tp <= end_ms
            ]
            if d:
                stats["hover_deviation_m_max"] = float(max(d))
        elif not reasons:
            reasons.append("no trial start on the vehicle clock")
        more = {"autopilot": self.profile.name}
        if self.hover is not None:
            more["hover_north_m"] = self.hover.north_m
            more["hover_east_m"] = self.hover.east_m
            more["hover_down_m"] = self.hover.down_m
        return record_from(heading, vtime, reasons, stats, flown, n, **more)


# the methods whose answers _lockstep_step_figures keeps
_BUDGET = CommandService._lockstep_step_budget_s
_PROBE_TIMEOUT = RealStream._window_probe_timeout
_WINDOW = RealStream._lockstep_window
