"""The vehicle's clock over MAVLink: TIMESYNC requests, the clock offset, lockstep stepping.

TIMESYNC (MAVLink's time synchronisation): a request carries ``tc1 = 0`` and ``ts1`` = our time
in ns; the vehicle answers ``tc1`` = its own clock in ns and ``ts1`` echoed (ArduPilot
``GCS_MAVLINK::handle_timesync``: ``tc1 = AP_HAL::micros64() * 1000``; PX4
``MavlinkTimesync::handle_message``: ``tc1 = hrt_absolute_time() * 1000``).
In real time the offset between the clocks is ``tc1 - (ts1 + now) / 2``, good to half the round
trip. Against sitl-mock's px4 / ardupilot personalities in lockstep each request also advances
the vehicle's clock by one step and the answer carries the time before that step (the lockstep
contract in ``docs/vehicle-protocol.md``): the ground station advances time while it waits for
something by sending TIMESYNC requests, which a real autopilot simply answers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

# Lockstep: how long one step waits at least for the PING reply that closes its reports
# (VehicleClock._close_step), re-sending the PING each step timeout
LOCKSTEP_STEP_CLOSE_S = 1.0


@dataclass(frozen=True)
class ClockReading:
    """One TIMESYNC exchange: the vehicle's clock (ms) and our monotonic clock (s) around it."""

    vehicle_ms: float  # tc1 of the answer, in ms
    sent_mono_s: float
    received_mono_s: float

    @property
    def round_trip_s(self) -> float:
        return self.received_mono_s - self.sent_mono_s

    @property
    def offset_ms(self) -> float:
        """vehicle time minus our monotonic time (ms), taken at the middle of the round trip."""
        return self.vehicle_ms - 500.0 * (self.sent_mono_s + self.received_mono_s)


class VehicleClock:
    """TIMESYNC for a link that has ``_send``, ``_subscribe`` and ``_get`` (the pymavlink
    link's connection service)."""

    TIMESYNC_WAIT_S = 0.25
    PROBE_ROUND_MIN_S = 0.05

    def _timesync(
        self, q=None, tries: int | None = None, answer_from_probe: bool = True, feed=None
    ) -> ClockReading | None:
        """One TIMESYNC request and its answer (None if none came back in ``tries``; by
        default 4, or as many as the link's measured loss needs, commands.py).

        Lockstep (the request steps the vehicle): a request is sent again only when it did not
        arrive, never because its answer was slow (each copy is one more step: a loaded
        machine's answer after TIMESYNC_WAIT_S made the rest before a trial one step longer
        and the run differ at 1e-5). With no answer in time the clock is probed
        (:meth:`_lockstep_timesync_probe`); ``answer_from_probe`` False: a probe showing the
        step made with its answer lost gives None (the caller reads the clock itself).

        ``feed``: every other message read while waiting is given to it instead of dropped;
        in lockstep (the step known) the step is then closed (:meth:`_close_step`), so what
        has been fed on return is the step's reports and everything before, however slowly
        this process reads."""
        if tries is None:
            sized = getattr(self, "_tries_to_give_up", None)
            tries = max(4, sized()) if sized is not None else 4
        if q is None:
            kinds = ("TIMESYNC", "ATTITUDE", "COMMAND_ACK", "PING")  # and a clock probe's
            with self._subscribe(*kinds) as q2:
                return self._timesync(q2, tries, answer_from_probe)
        step_ms = getattr(self, "step_ms", None)
        stepping = bool(getattr(self, "lockstep", False) and step_ms)
        for _ in range(tries):
            before_ms = getattr(self, "_vehicle_next_ms", None) if stepping else None
            sent = time.monotonic()
            ts1 = time.monotonic_ns()
            self._send_timesync(ts1)
            if feed is not None and stepping:
                # no answer by the closing PING's reply: the request or its answer was lost
                # (the vehicle answers before the PING), or nothing came within the close's
                # patience; the probe below tells which
                reading, _ = self._close_step(q, feed, ts1, sent)
            else:
                deadline = sent + self.TIMESYNC_WAIT_S
                reading = self._timesync_answer(q, ts1, sent, deadline, feed)
            if reading is None and stepping and hasattr(self, "_send_probe"):
                kind, reading = self._lockstep_timesync_probe(q, ts1, sent, before_ms)
                if kind == "stepped":
                    if not answer_from_probe:
                        return None
                    self._step_counts_add("timesync_answers_from_probe")
                elif kind != "answer":
                    if kind == "not_arrived":
                        self._step_counts_add("timesync_requests_resent")
                    continue  # it did not arrive, or no telling: sent again, as before
            if reading is None:
                continue
            if stepping:
                # the answer carries the time before this request's step
                self._vehicle_next_ms = reading.vehicle_ms + step_ms
            return reading
        return None

    def _timesync_answer(self, q, ts1: int, sent: float, deadline: float, feed=None):
        """The answer to the request stamped ``ts1`` if it comes before ``deadline``; other
        messages read meanwhile go to ``feed`` (dropped without one)."""
        while (msg := self._get(q, deadline - time.monotonic())) is not None:
            if msg.get_type() != "TIMESYNC":
                if feed is not None:
                    feed(msg)
                continue
            if msg.ts1 != ts1 or (msg.tc1 == 0 and not getattr(self, "lockstep", False)):
                continue
            # tc1 == 0 marks a request, but in lockstep one carrying our own stamp from the
            # vehicle is the answer of a clock that reads 0 (a simulator before its first
            # step): waited out as a request, it cost 0.25 s of every lockstep start. No
            # clock in real time reads 0, so there it stays a request (a reflected copy of
            # ours, which _dispatch drops already unless it came from the vehicle's ids)
            return ClockReading(msg.tc1 / 1e6, sent, time.monotonic())
        return None

    def _close_step(self, q, feed, ts1: int | None = None, sent: float | None = None):
        """Lockstep: read a step's reports to their end, each given to ``feed``; returns
        (the answer to the TIMESYNC request stamped ``ts1`` if it was read, or None; whether
        the step was closed).

        sitl-mock handles what it receives in order: it answers a TIMESYNC request, steps (the
        step's reports follow the answer) and then answers a PING sent after the request (PING
        does not step it). So the PING's reply closes the step: what has been fed when this
        returns closed is the step's reports and everything before, however slowly this
        process reads (a drain just after the TIMESYNC answer read more or fewer reports by
        wall time, and the caller's "done yet?" took a load-dependent number of steps). A PING
        not answered within a step timeout is sent again, for up to LOCKSTEP_STEP_CLOSE_S
        from ``sent`` (and at least the loss-sized tries): a loaded machine's slow reader is
        waited for; after that (a link that lost everything) the step's late reports are read
        by the next step. TIMESYNC messages and PING replies are not fed."""
        sent = time.monotonic() if sent is None else sent
        reading: ClockReading | None = None
        first_seq: int | None = None
        sized = getattr(self, "_tries_to_give_up", None)
        tries = sized() if sized is not None else 4
        closed = False
        while not closed:
            seq = self._send_step_ping()
            first_seq = seq if first_seq is None else first_seq
            tries -= 1
            deadline = time.monotonic() + self._step_timeout()
            while (msg := self._get(q, deadline - time.monotonic())) is not None:
                kind = msg.get_type()
                if kind == "TIMESYNC":
                    if ts1 is not None and msg.tc1 != 0 and msg.ts1 == ts1:
                        reading = ClockReading(msg.tc1 / 1e6, sent, time.monotonic())
                elif kind == "PING":
                    # its reply names us and this step's seq (an earlier step's is older)
                    closed = msg.seq >= first_seq and msg.target_system == self._source[0]
                    if closed:
                        break
                else:
                    feed(msg)
            if tries <= 0 and time.monotonic() - sent >= LOCKSTEP_STEP_CLOSE_S:
                break
            if self._link_gone():
                break
        return reading, closed

    def _send_step_ping(self) -> int:
        """A PING whose ``seq`` names it (shared with the clock probes' numbering)."""
        self._probe_seq = getattr(self, "_probe_seq", 0) + 1
        self._send("ping", time.monotonic_ns() // 1000, self._probe_seq, 0, 0)
        return self._probe_seq

    def _step_counts_add(self, key: str) -> None:
        """One more ``key`` in the link's step counts (``RealStream._step_counts``, always
        there on the pymavlink and MAVSDK links); a clock without them counts nothing."""
        counts = getattr(self, "_step_counts", None)
        if counts is not None:
            counts[key] += 1

    def _lockstep_timesync_probe(self, q, ts1: int, sent: float, before_ms: float | None):
        """Lockstep, a TIMESYNC request not answered in TIMESYNC_WAIT_S: probe the clock
        (``_send_probe``: REQUEST_MESSAGE ATTITUDE + PING, which do not step it) until a
        probe's answer comes, reading the request's answer if it comes first (the vehicle
        handles the request before the probe, so a slow answer arrives before the probe's).
        Returns (kind, reading):

        * ("answer", reading): the answer came late;
        * ("stepped", reading): the probe's ATTITUDE is stamped at or after ``before_ms`` (the
          vehicle time before the request, known from the last step): the request made its
          step and its answer was lost. sitl-mock answers a TIMESYNC with the time before the
          step (``t_us`` then) and stamps an ATTITUDE with its last inner-loop tick (ArduPilot
          ``millis()`` of the loop, PX4 the estimator's), in ``[t, t + step)`` of the step
          that started at ``t``; so the step the stamp is in, ``m = floor((stamp - before) /
          step)``, gives the answer ``before + m * step`` (m = 0 but for steps nobody counted);
        * ("not_arrived", None): stamped before ``before_ms``: the request did not arrive;
        * ("unknown", None): no ``before_ms`` to judge by, or no probe answered in the
          loss-sized tries (sent again: under loss only, a step more)."""
        from collections import deque

        sized = getattr(self, "_probe_tries_to_give_up", None)
        rounds = sized() if sized is not None else 4
        wait = getattr(self, "_step_timeout", None)
        first_seq = None  # any probe of these rounds answers: each was sent after the request
        recent: deque = deque((), 3)  # positional: half the cost of maxlen=3
        # each round in as many copies at once as make all of them going unanswered no
        # likelier than the rest's asks for a lost report (offboard._request_copies): a probe
        # needs its 5 messages through, 1 in 3 at 20 % loss, and each unanswered round waited
        # PROBE_ROUND_MIN_S (a lockstep takeoff's 32 probes took 3.5 s of 3.7). Any copy's
        # answer is this request's: each copy was sent after it, and the vehicle handles them
        # in order, none stepping it
        copies = self._probe_copies()
        for _ in range(rounds):
            for _c in range(copies):
                seq = self._send_probe()
                first_seq = seq if first_seq is None else first_seq
            # a round waits a step timeout (4 round trips), at least PROBE_ROUND_MIN_S: at 40 %
            # loss one probe in 13 is answered, and rounds of TIMESYNC_WAIT_S made each lost
            # TIMESYNC cost seconds (the takeoff's waits ran out of wall time)
            deadline = time.monotonic() + max(self.PROBE_ROUND_MIN_S, wait() if wait else 0.25)
            while (msg := self._get(q, deadline - time.monotonic())) is not None:
                if msg.get_type() == "TIMESYNC":
                    if msg.tc1 != 0 and msg.ts1 == ts1:
                        return "answer", ClockReading(msg.tc1 / 1e6, sent, time.monotonic())
                    continue
                recent.append(msg)
                answer = self._probe_answer(recent, msg, first_seq)
                if answer is None:
                    continue
                if before_ms is None:
                    return "unknown", None
                stamp = float(answer.time_boot_ms)
                if stamp < before_ms:
                    return "not_arrived", None
                m = math.floor((stamp - before_ms) / self.step_ms)
                vehicle_ms = before_ms + m * self.step_ms
                return "stepped", ClockReading(vehicle_ms, sent, time.monotonic())
            gone = getattr(self, "_link_gone", None)
            if gone is not None and gone():
                break
        return "unknown", None

    def _probe_copies(self) -> int:
        """Copies of a clock probe to send at once on the measured link (1 before any loss
        was measured, or on a clock without a measure of it)."""
        failure_p = getattr(self, "_try_failure_p", None)
        messages = getattr(self, "PROBE_MESSAGES", 5)
        if failure_p is None:
            return 1
        from gcs_ilc.link.offboard import _request_copies

        # a try is 2 messages (out and back); a probe is ``messages`` of them
        miss = 1.0 - (1.0 - failure_p()) ** (messages / 2.0)
        return _request_copies(round(miss, 3))

    def _send_timesync(self, ts1_ns: int) -> None:
        self._send("timesync", 0, ts1_ns)

    def _clock_offset_ms(self, samples: int = 5) -> tuple[float, float] | None:
        """(offset, uncertainty) in ms from the TIMESYNC exchange with the shortest round trip
        of ``samples`` (real time only: in lockstep each request moves the vehicle clock)."""
        best = None
        with self._subscribe("TIMESYNC") as q:
            for _ in range(samples):
                r = self._timesync(q, tries=1)
                if r is not None and (best is None or r.round_trip_s < best.round_trip_s):
                    best = r
        if best is None:
            return None
        return best.offset_ms, 500.0 * best.round_trip_s + 1.0
