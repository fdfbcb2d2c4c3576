"""Offboard stream: setpoints, lockstep stepping, resting at a heading, stream trials."""

from __future__ import annotations

import functools
import math
import time
from collections import deque

import numpy as np

from gcs_ilc.errors import LinkError, PilotTookOver, VehicleRefused
from gcs_ilc.link import wire
from gcs_ilc.link.base import TrialRecord
from gcs_ilc.link.mav import (
    _RETRYABLE,
    ECHO_TOL_DEG,
    FALLBACK_PROGRESS_STEPS,
    HEARTBEAT_PERIOD_S,
    OFFBOARD_DENIALS_MAX,
    mavlink,
)
from gcs_ilc.link.real_stream import (
    STEP_TAG_YAW_RATE,
    _Repeat,
    rest_timed_out,
    rest_timeout_text,
    rest_wall_deadline,
)
from gcs_ilc.link.telemetry import _Steps, build_record

# x, y, z ignored (bits 0-2) on top of 0x9F8: the yaw alone
TYPE_MASK_YAW_ONLY = 0x9FF

#: How long a step's missing reports are waited for while none has ever been lost on this link:
#: on a clean link a late report is a starved reader (a busy core), not a loss, and judging the
#: step without it would end a rest a step later than the same flight on an idle machine. Once
#: a report was lost, the wait is one step timeout (a lossy link must not pay this per loss).
CLEAN_LINK_REPORT_WAIT_S = 0.5
#: A clock probe whose ATTITUDE has not come back after this long is taken as lost.
PROBE_ANSWER_EXPIRY_S = 2.0
#: A rest's lost report is asked for again in as many copies at once as make all of them
#: going unanswered (request or answer lost) no likelier than this, on the measured link ...
REQUEST_COPIES_MISS_ODDS = 0.05
#: ... and no more copies than this (at 40 % loss one copy in 1.6 is answered)
REQUEST_COPIES_MAX = 4


@functools.lru_cache(maxsize=256)
def _request_copies(try_failure_p: float) -> int:
    """Copies of one request for a past report to send at once when each goes unanswered
    with chance ``try_failure_p`` (out and back): each unanswered try of a rest's lost report
    waited a retry interval (4 round trips, at least 0.1 s) before the next, one step at a
    time, most of the ideal vehicle's rest at 20 % loss (a third of its steps lose a report,
    a third of the tries go unanswered). Computed once per loss figure."""
    if not 0.0 < try_failure_p < 1.0:
        return 1
    n = math.ceil(math.log(REQUEST_COPIES_MISS_ODDS) / math.log(try_failure_p))
    return max(1, min(REQUEST_COPIES_MAX, n))


class OffboardStream:
    """Part of :class:`gcs_ilc.link.pymavlink_link.PymavlinkLink` (state lives there)."""

    _step_report_lost = False  # set once a lockstep step's report never came
    _probes_pending: deque | None = None  # clock probes not yet answered (send times)

    def _send_setpoint(self, heading_deg: float, for_step_ms: int = 0):
        """The ideal vehicle's setpoint: yaw only, the position ignored (``type_mask`` 0x9FF;
        it has no position). Real autopilots get the hover point (:mod:`real_stream`).
        ``for_step_ms`` (lockstep only, else 0): the vehicle time before the step it is for,
        in ``time_boot_ms`` (:meth:`_window_lockstep_step`)."""
        st = self._state
        values = (
            for_step_ms,
            st.system_id,
            st.component_id,
            mavlink.MAV_FRAME_LOCAL_NED,
            TYPE_MASK_YAW_ONLY,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            wire.heading_to_yaw_rad(heading_deg),
            STEP_TAG_YAW_RATE if for_step_ms else 0.0,
        )
        framed = getattr(self, "_send_setpoint_frame", None)  # real_stream's, on pymavlink
        if framed is None or not framed(values):
            self._send("set_position_target_local_ned", *values)
        self._last_setpoint_at = time.monotonic()

    def _lockstep_step(
        self,
        q,
        steps: _Steps,
        heading_deg: float,
        stats: dict,
        give_up_s: float,
        tagged: bool = False,
    ) -> tuple[int | None, bool]:
        """Send one setpoint and wait until the vehicle stepped on it (ATTITUDE or the echo of a
        step newer than the last). When neither comes back in time, first ask for the current
        ATTITUDE (REQUEST_MESSAGE, which does not step the vehicle): newer than the last step,
        the step happened and only its reports were lost; not newer, the setpoint was lost and
        is sent again. So a setpoint is retransmitted only when it did not arrive. Returns (step
        time, retransmitted) or (None, ...) when the vehicle gave no step within ``give_up_s``.

        ``tagged`` (the rest, once it saw a step of its own: the last step's time is the
        vehicle's clock): the setpoint names its step (the vehicle time before it, the last
        step's, :meth:`_window_lockstep_step`), so a copy of a step made is dropped by the
        mock and a copy is sent with every probe without waiting for its answer: on a slow
        link a lost setpoint then costs one probe timeout, not that and the probe's round
        trip, and the vehicle's setpoint timeout (1 s of wall time) is not reached."""
        last = self._last_step_ms if self._last_step_ms is not None else -1
        tag = int(last) if tagged and last > 0 and self._ideal_lockstep_window() > 1 else 0
        give_up = time.monotonic() + give_up_s
        retransmitted = False
        probed = False
        # probes not yet answered, oldest first: answers come back in the order asked, so an
        # ATTITUDE no newer than the last step answers the oldest. Only the answer to a probe
        # sent after this setpoint shows it lost; one sent before it (an earlier step's, its
        # answer late behind a starved reader) says nothing of this setpoint
        if self._probes_pending is None:
            self._probes_pending = deque()
        pending = self._probes_pending
        sent = time.monotonic()
        self._send_setpoint(heading_deg, tag)
        wait_s = self._setpoint_step_timeout()
        deadline = sent + wait_s
        while True:
            msg = self._get(q, min(deadline, give_up) - time.monotonic())
            now = time.monotonic()
            if msg is None:
                if now >= give_up:
                    return None, retransmitted
                probed = self._probe_clock()
                if tag:  # a copy of a step made is dropped: no need to wait for the answer
                    self._send_setpoint(heading_deg, tag)
                    stats["tagged_copies"] = stats.get("tagged_copies", 0) + 1
                if not probed:  # no way to ask: send again (may step twice; detected later)
                    self._send_setpoint(heading_deg, tag)
                    retransmitted = True
                    stats["retransmits"] = stats.get("retransmits", 0) + 1
                else:
                    while pending and now - pending[0] > PROBE_ANSWER_EXPIRY_S:
                        pending.popleft()
                    pending.append(now)
                    stats["probes"] = stats.get("probes", 0) + 1
                deadline = now + wait_s
                continue
            t = steps.feed(msg)
            if t is None:
                continue
            if t > last:
                if not retransmitted and not probed:
                    self._step_rtt_s.append(now - sent)
                while pending and pending[0] < sent:
                    # asked before this setpoint: answered ahead of this step's reports, or lost
                    pending.popleft()
                self._last_step_ms = t
                self._await_step_reports(q, steps, t)
                return t, retransmitted
            if msg.get_type() != "ATTITUDE" or not pending:
                continue
            answered = pending.popleft()
            if probed and answered >= sent:
                # a probe of this step answered: the vehicle's clock has not moved, the
                # setpoint was lost
                probed = False
                self._send_setpoint(heading_deg, tag)
                retransmitted = True
                stats["retransmits"] = stats.get("retransmits", 0) + 1
                deadline = now + wait_s

    def _setpoint_step_timeout(self) -> float:
        """How long one setpoint's step is waited for before the clock is probed: the step
        timeout (4 round trips), but short enough that the probe's answer and the setpoint sent
        again reach the vehicle before its setpoint timeout (the ideal vehicle's, as PX4's
        COM_OF_LOSS_T, 1 s of wall time even in lockstep): the vehicle got the setpoint before
        about a round trip before this one was sent, so ``wait + 2 rtt`` must stay under it
        (half of what is left). At 200 ms of latency the 4 round trips alone took it past the
        timeout after every lost setpoint ("kept falling back to AUTO.LOITER"). A probe sent
        early only costs the probe: the vehicle handles it after the setpoint, so its answer
        never shows a clock that the setpoint did not move."""
        wait_s = self._step_timeout()
        limit_s = getattr(self.profile, "setpoint_timeout_s", None)
        rtt = self._rtt_p90()
        if limit_s is None or rtt is None:
            return wait_s
        return max(self.MIN_STEP_TIMEOUT_S, min(wait_s, 0.5 * (limit_s - 2.0 * rtt)))

    def _ideal_lockstep_window(self) -> int:
        """Setpoints in flight in a lockstep trial on the ideal vehicle (as for px4/ardupilot,
        :meth:`RealStream._lockstep_window`); 1 for a backend with its own setpoint sender."""
        if type(self)._send_setpoint is not OffboardStream._send_setpoint:
            return 1
        return self._lockstep_window()

    def _window_lockstep_step(
        self, q, steps: _Steps, win: dict, commands, k: int, give_up_s, copies: bool = False
    ):
        """Lockstep with several setpoints in flight on the ideal vehicle (a sitl-mock
        extension, docs/autopilots.md "Lockstep"): setpoint ``j`` names in ``time_boot_ms``
        the vehicle time before its step, ``t0 + (j - 1) * Ts`` (step ``j`` reports at ``t0 + j
        * Ts``; setpoint 0, which gave ``t0``, went alone). Tops the window up, then waits for
        step ``k``'s report; when none comes in time the clock is probed (a PING closes the
        answer, :meth:`RealStream._send_probe`) and, when the answer shows the clock before
        step ``k``, setpoints ``k`` and the unconfirmed ones after it are sent again (the mock
        drops a copy of a step made: never a doubled step). Returns the step's time (off the
        grid when the vehicle made a step no setpoint was sent for), None after
        ``give_up_s``.

        ``copies`` (the rest, whose setpoints are all alike): after 1.5 round trips
        (:meth:`RealStream._window_probe_timeout`) instead of 4 without the step, a copy of
        setpoint ``k`` is sent (a copy of a step made is dropped; the vehicle steps in order,
        so the later ones, kept early, wait for it) with a plain REQUEST_MESSAGE ATTITUDE,
        whose answer, stamped at the vehicle's clock, shows a step whose reports were all
        lost: nothing waits for a probe's answer to tell a lost setpoint (at 20 % loss the 4
        messages of a paired probe come back one time in 3, and each lost setpoint held up the
        window for several). One copy, not the whole window's: on a loaded machine the step
        is often late, not lost, and copies of every setpoint in flight made the vehicle
        decode a window of them each time."""
        ts = self.sample_time_s * 1000.0
        t0 = win["t0"]
        n = len(commands)
        sent_at = win.setdefault("sent_at", {})  # copies: setpoint -> its only send
        if copies and time.monotonic() - win.get("left_at", math.inf) > self._step_timeout():
            # this process was away since the last step (the rest of its reports waited for,
            # a lost report asked for again): the setpoints in flight waited for it, and timed
            # as round trips they made the next probe timeout 1.5x that wait, then each hold
            # longer (at 20 % loss a window of 32 measured 0.12 s, then 0.3 s: rests of 1 s
            # took 2-4 s, one cell in two)
            win["held_at"] = time.monotonic()
        # the rest on a link that loses a try in 4 or more (a message in 8 each way): each
        # setpoint sent twice at once (the vehicle drops the copy of a step made or kept), so
        # a lost one seldom holds up the window for a probe timeout and a copy
        twice = copies and _request_copies(self._try_failure_p()) >= 3
        while win["sent"] < n and win["sent"] < k + win["size"]:
            j = win["sent"]
            self._send_setpoint(commands[j], round(t0 + (j - 1) * ts))
            if twice:
                self._send_setpoint(commands[j], round(t0 + (j - 1) * ts))
            sent_at[j] = (time.monotonic(), j == k)  # its send; none ahead of it in flight
            win["sent"] = j + 1
        want = round(t0 + k * ts)
        tol = min(1.5, ts / 4)

        def done() -> bool:
            return win["latest"] >= want - tol or want in steps.heading or want in steps.target

        def feed(msg) -> None:
            t = steps.feed(msg)
            if t is not None and t > win["latest"]:
                win["latest"] = t

        def send_again() -> None:
            for j in range(k, win["sent"]):
                self._send_setpoint(commands[j], round(t0 + (j - 1) * ts))
            stats = win["stats"]
            stats["retransmits"] = stats.get("retransmits", 0) + win["sent"] - k

        def probed() -> None:
            win["stats"]["probes"] = win["stats"].get("probes", 0) + 1
            if copies:  # step k's: the vehicle steps in order, the later ones wait for it
                self._send_setpoint(commands[k], round(t0 + (k - 1) * ts))
                sent_at.pop(k, None)  # sent twice: its step times no round trip
                win["held_at"] = time.monotonic()  # and those sent before waited for it
                win["stats"]["tagged_copies"] = win["stats"].get("tagged_copies", 0) + 1

        def skip_probe() -> bool:
            seen = steps.times()  # reports read elsewhere (waits for a step's reports)
            if seen and seen[-1] > win["latest"]:
                win["latest"] = seen[-1]
                if copies:
                    # late past its probe timeout all the same: the setpoints sent before
                    # now waited for it, and timed as round trips they made the next timeout
                    # 1.5x this hold, then each hold longer (at 20 % loss a window of 32
                    # measured 0.12 s, then 0.3 s: a rest of 0.9 s took 4 s)
                    win["held_at"] = time.monotonic()
                return True
            return False

        timeout_s, send_probe = self._step_timeout, None
        if copies:
            rtts = win.setdefault("rtt_s", deque(maxlen=16))

            def timeout_s() -> float:
                # the window's own round trips (a setpoint sent once to its step's report;
                # the shortest: those behind a lost one waited for it too): the link's were
                # measured one setpoint at a time, maybe before it got slower
                return max(self._window_probe_timeout(), 1.5 * min(rtts, default=0.0))

            def send_probe() -> None:
                # kept with the other probes, so that a one-setpoint-at-a-time step after the
                # rest takes this probe's late answer for this probe's, not its own
                self._probe_clock()
                if self._probes_pending is None:
                    self._probes_pending = deque()
                self._probes_pending.append(time.monotonic())

        deadline = time.monotonic() + timeout_s()
        if not self._await_lockstep_step(
            q,
            done,
            feed,
            want - tol,
            give_up_s,
            send_again,
            timeout_s,
            deadline,
            probed,
            skip_probe,
            send_probe,
        ):
            return None
        latest = win["latest"]
        if latest > t0 + (win["sent"] - 1) * ts + tol:
            return latest  # a step no setpoint of ours was for (off this grid)
        if copies and k in sent_at and sent_at[k][0] > win.get("held_at", -math.inf):
            # a setpoint sent once, not held up behind a lost one: a round trip, the
            # vehicle's steps on the setpoints ahead of it included
            rtt_s = time.monotonic() - sent_at[k][0]
            win["rtt_s"].append(rtt_s)
            if sent_at[k][1]:
                # none ahead: a round trip of the link, as the one-setpoint rest measured at
                # every step (command retries, mission transfers, step budgets use them)
                self._step_rtt_s.append(rtt_s)
        for j in [j for j in sent_at if j <= k]:
            del sent_at[j]
        self._last_step_ms = want
        win["left_at"] = time.monotonic()
        self._await_step_reports(q, steps, want)
        return want

    def _await_step_reports(self, q, steps: _Steps, t: int) -> None:
        """The rest of step ``t``'s reports: its ATTITUDE and POSITION_TARGET_LOCAL_NED (and
        NAMED_VALUE_INT hdg_e7 where the vehicle sends those) leave the vehicle together, so
        wait for the ones not here yet: up to one step timeout (within the vehicle's setpoint
        timeout, :meth:`_setpoint_step_timeout`) once this link has lost a report, else up to
        CLEAN_LINK_REPORT_WAIT_S. Then what is judged after a step (the
        rest's settling, a trial's echo checks) is the whole step, whenever the reports were
        read; a report really lost is asked for again after the trial.

        A report of a later step ends the wait at once: the vehicle sends a step's reports
        before the next step's and the link keeps their order (the mock's ``--jitter-ms``
        too), so what of step ``t`` has not come by then was lost. With setpoints in flight
        (the window) the next step's reports are already on their way, and a lost report
        costs nothing; one setpoint at a time, there is no later step to wait for."""
        if steps.latest_ms > t:
            if not self._complete_step(steps, t):
                self._step_report_lost = True
            return
        if self._step_report_lost:
            # a lossy link: no longer than the vehicle's setpoint timeout allows, since the
            # next setpoint waits for this (at 200 ms the 4 round trips after each lost report
            # took it past the ideal vehicle's 1 s: "kept falling back to AUTO.LOITER")
            wait_s = self._setpoint_step_timeout()
        else:
            wait_s = max(self._step_timeout(), CLEAN_LINK_REPORT_WAIT_S)
        until = time.monotonic() + wait_s
        while not self._complete_step(steps, t):
            msg = self._get(q, until - time.monotonic())
            if msg is None:
                self._step_report_lost = True
                return
            later = steps.feed(msg)
            if later is not None and later > t and not self._complete_step(steps, t):
                self._step_report_lost = True  # a later step's report: the rest was lost
                return

    @staticmethod
    def _complete_step(steps: _Steps, t: int) -> bool:
        """Every report of step ``t`` is in."""
        return (
            t in steps.heading
            and t in steps.target
            and (not steps.heading_e7 or t in steps.heading_e7)
        )

    # ------------------------------------------------------------------ rest
    def rest_at(
        self, heading_deg: float, tolerance_deg: float, samples: int, timeout_s: float
    ) -> float:
        """Arm if needed, prime two setpoints, DO_SET_MODE OFFBOARD, and keep streaming
        ``heading_deg`` until ``samples`` consecutive steps that used it as their target (by the
        echo) each changed the heading by less than ``tolerance_deg``. A real autopilot rests
        at the hover point instead (:meth:`RealStream._rest_real`)."""
        if self.profile is not None and self.profile.real:
            return self._rest_real(heading_deg, tolerance_deg, samples, timeout_s)
        self._require_link("rest_at")
        deadline = rest_wall_deadline(self.lockstep, timeout_s)
        ts = self.sample_time_s
        if not self._armed():
            self._arm()
        steps = _Steps()
        judged: set[int] = set()
        made: list[int] = []  # lockstep: the steps the vehicle made on the rest's setpoints
        last_h: float | None = None
        settled = 0
        sent = 0
        asked_offboard = -math.inf
        denials = fallbacks = 0
        own_step = False  # a step of this rest seen (its setpoints can name their step)
        win = None  # lockstep: the rest's setpoints in flight (_rest_window_lockstep_step)
        next_send = time.monotonic()
        with self._subscribe("ATTITUDE", "POSITION_TARGET_LOCAL_NED") as q:
            while True:
                now = time.monotonic()
                # lockstep: the vehicle time from the rest's first step to its last (the link's
                # _last_step_ms is the end of the last rest: after a trial, or an upload
                # trial played by the vehicle, it is older than this rest by their length)
                if now > deadline or rest_timed_out(
                    self.lockstep, made[0] if made else None, made[-1] if made else None, timeout_s
                ):
                    raise LinkError(
                        rest_timeout_text(heading_deg, timeout_s, self.lockstep, now > deadline)
                        + f" (last heading "
                        f"{last_h if last_h is not None else float('nan'):.4f} deg)"
                    )
                gone = self._link_gone()
                if gone:
                    raise LinkError(f"rest_at: {gone}")
                if self.lockstep:
                    give_up = min(self._lockstep_step_budget_s(), max(0.05, deadline - now))
                    steady = (
                        own_step
                        and asked_offboard > -math.inf
                        and self._fresh_mode() == wire.CUSTOM_MODE_OFFBOARD
                    )
                    win, t = self._rest_window_lockstep_step(
                        q,
                        steps,
                        heading_deg,
                        win,
                        steady,
                        samples - settled,
                        max(judged) if judged else None,
                        give_up,
                        own_step,
                    )
                    if t is None and self._silent_between(now, time.monotonic()):
                        settled = 0  # an outage: keep stepping until the vehicle is back
                        continue
                    if t is None and time.monotonic() > deadline:
                        continue  # the rest's own timeout ran out, not the step's: said above
                    if t is None:
                        raise LinkError(
                            f"rest_at: the vehicle made no step on our setpoints for "
                            f"{give_up:.1f} s (lockstep): setpoints refused or lost"
                        )
                    sent += 1
                    own_step = True  # the last step's time is now the vehicle's clock
                    if not made or t > made[-1]:
                        made.append(t)
                    self._drain(q, steps)
                else:
                    if now >= next_send:
                        self._send_setpoint(heading_deg)
                        sent += 1
                        next_send += ts
                        if next_send < now:
                            next_send = now + ts
                    self._drain_until(q, steps, next_send)
                if asked_offboard > -math.inf:
                    mode = self._mode_after(asked_offboard)
                    if mode is not None and mode != wire.CUSTOM_MODE_OFFBOARD:
                        if mode != wire.CUSTOM_MODE_LOITER:
                            # a pilot (or someone) switched modes: never fight them for it
                            raise PilotTookOver(
                                f"rest_at: vehicle switched to "
                                f"{wire.px4_mode_name(mode)} while resting"
                            )
                        # AUTO.LOITER is the offboard-loss failsafe (setpoints lost on the
                        # link): prime again and ask for OFFBOARD again, a few times in a row;
                        # a fallback after the vehicle rested on our setpoints a while is a
                        # lossy link doing its worst, not a refusal (the rest timeout bounds it)
                        if sent >= FALLBACK_PROGRESS_STEPS:
                            fallbacks = 0
                        fallbacks += 1
                        if fallbacks > OFFBOARD_DENIALS_MAX:
                            raise LinkError(
                                "rest_at: the vehicle kept falling back to AUTO.LOITER "
                                "(offboard setpoints lost)"
                            )
                        asked_offboard = -math.inf
                        sent = 0
                        settled = 0
                        continue
                if sent >= 2 and (
                    time.monotonic() - asked_offboard > 1.0
                    and (
                        asked_offboard == -math.inf
                        or self._fresh_mode() != wire.CUSTOM_MODE_OFFBOARD
                    )
                ):
                    try:
                        self._set_mode(wire.CUSTOM_MODE_OFFBOARD, "set mode OFFBOARD")
                    except VehicleRefused as exc:
                        # PX4 refuses OFFBOARD until setpoints arrive; on a lossy link both
                        # primers can be lost. Prime again and ask again, a few times.
                        denials += 1
                        if denials >= OFFBOARD_DENIALS_MAX or exc.result not in _RETRYABLE:
                            raise
                        sent = 0
                        continue
                    asked_offboard = time.monotonic()
                    denials = 0  # denials in a row end the rest, not one now and then
                    settled = 0
                    continue
                times = steps.times()
                latest = times[-1] if times else None
                if self.lockstep:
                    due = [t for t in made if t not in judged]
                else:
                    due = [
                        t
                        for t in times
                        if t not in judged
                        and (t != latest or (t in steps.heading and t in steps.target))
                    ]
                for t in due:
                    if self.lockstep:
                        self._rest_reports_again(q, steps, t)
                    judged.add(t)
                    h, echo = steps.heading.get(t), steps.target.get(t)
                    if echo is not None and abs(wire.wrap_deg(echo - heading_deg)) > ECHO_TOL_DEG:
                        settled = 0  # not (yet) following our setpoints
                        continue
                    if h is None or echo is None:
                        continue  # a lost report: neither counts nor breaks the run
                    if last_h is not None and abs(wire.wrap_deg(h - last_h)) < tolerance_deg:
                        settled += 1
                    else:
                        settled = 0
                    last_h = h
                    self._last_step_rx = steps.rx.get(t)
                if settled >= samples and asked_offboard > -math.inf:
                    self._last_step_ms = latest
                    self._rest_heading_deg = float(heading_deg)
                    return last_h

    def _rest_reports_again(self, q, steps: _Steps, t: int) -> None:
        """Lockstep: the reports of the rest's step ``t`` its waits did not bring (lost, or
        later than the wait), asked for again (REQUEST_MESSAGE, p2 = ``t``: sitl-mock's
        extension on its test clock, which sends the step's report as it was and does not step
        the vehicle). So every step is judged by its own reports, never by what the link
        happened to lose: judged without them ("a lost report neither counts nor breaks the
        run"), a step counted or not depending on whether a clock probe's answer (stamped at
        the same time, sent when the wall clock said so) brought its heading instead, and one
        flight of a pair rested a step longer (the ideal vehicle at 5 % loss, with stalls
        injected by ``benchmarks/lossy_determinism.py --stall``)."""

        def wanted():
            want = []
            if t not in steps.heading:
                want.append((mavlink.MAVLINK_MSG_ID_ATTITUDE, t))
            if t not in steps.target:
                want.append((mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, t))
            return want

        if not wanted():
            return
        self._step_counts["rest_reports_requested_again"] += 1
        self._history_asked.add(t)  # its answer is a past report, not a reboot
        # asked until it came, as many times as the measured loss needs (no vehicle without
        # the extension flies this rest: sitl-mock's ideal vehicle is the only one); each try
        # sent in several copies at once, so that one try, not a retry interval, is what a
        # lost report usually costs (the vehicle answers every copy, and is not stepped)
        copies = _request_copies(self._try_failure_p())
        for attempt in range(self._tries_to_give_up()):
            for msg_id, _ in wanted():
                for c in range(copies):
                    confirmation = min(255, attempt * copies + c)
                    self._send_command(
                        mavlink.MAV_CMD_REQUEST_MESSAGE, confirmation, msg_id, float(t)
                    )
            until = time.monotonic() + self._retry_s()
            while wanted() and (msg := self._get(q, until - time.monotonic())) is not None:
                steps.feed(msg)
            if not wanted() or self._link_gone():
                return

    def _rest_window_lockstep_step(
        self, q, steps, heading_deg, win, steady, room, judged_ms, give_up_s, own_step
    ):
        """Lockstep, one step of the ideal vehicle's rest; returns (win, the step's time or
        None when none came within ``give_up_s``).

        While the vehicle follows our setpoints (``steady``: in OFFBOARD after one of the
        rest's own steps) several are kept in flight, each naming its step
        (:meth:`_window_lockstep_step`, the trials' window), instead of one per round trip
        with a step timeout for each lost setpoint or report (most of this rest's wall time at
        20 % loss); as :meth:`RealStream._rest_window_step` does on px4/ardupilot, never one
        past the earliest step the rest can end at. With ``room`` = samples still to settle
        after the last judged step (``judged_ms``: every step up to it counted, broke the run
        or had a report lost), the one-at-a-time rest makes every step up to ``room`` past it
        too, all on the same heading (a step settles at most one more sample; a lost report
        none). That bound never moves back, so when the rest ends no setpoint is in flight past
        its last step: the vehicle made the same steps on the same setpoints and the samples
        after it are those of the one-at-a-time rest. Setpoints still in flight when the
        vehicle stops following are confirmed first, then the rest goes one at a time again
        (mode changes at the same step as before). 1 in flight: one setpoint at a time."""
        if win is not None and not steady and win["sent"] <= win["k"]:
            win = None  # nothing in flight: one setpoint at a time from here
        size = self._ideal_lockstep_window() if steady or win is not None else 1
        if win is None and (size <= 1 or not steady or self._last_step_ms is None):
            t, _ = self._lockstep_step(q, steps, heading_deg, {}, give_up_s, own_step)
            return None, t
        ts = self.sample_time_s * 1000.0
        if win is None:
            # setpoint j is for the step reported at t0 + j * Ts; 0 is the step just made
            last = self._last_step_ms
            win = {"t0": last, "sent": 1, "k": 1, "size": 1, "latest": last, "stats": {}}
        k = win["k"]
        if steady:
            done = k - 2  # the last step made may still count (its report late)
            if judged_ms is not None:
                done = max(done, round((judged_ms - win["t0"]) / ts))
            # setpoints up to done + room; at least step k's (the one-at-a-time rest sends it)
            win["size"] = max(1, min(size, done + room + 1 - k))
        else:
            win["size"] = 1  # only those in flight
        t = self._window_lockstep_step(q, steps, win, _Repeat(heading_deg), k, give_up_s, True)
        if t is None:
            return win, None  # kept: its setpoints in flight are still the rest's
        if abs(t - (win["t0"] + k * ts)) > min(1.5, ts / 4):
            return None, t  # a step none of ours was for: one at a time from its clock
        win["k"] = k + 1
        if not steady and win["sent"] <= win["k"]:
            win = None
        return win, t

    def _before_lockstep_stream(self, q) -> None:
        """Hook: what a backend must do just before the first setpoint of a lockstep stream
        trial (nothing here: only our setpoints step the vehicle)."""

    # stream -----------------------------------------------------------
    def _fly_stream(self, commands, stats, progress) -> TrialRecord:
        if self.profile is not None and self.profile.real:
            return self._fly_stream_real(commands, stats, progress)
        ts_ms = self.sample_time_s * 1000.0
        if self._rest_heading_deg is None:
            return build_record(
                _Steps(),
                None,
                commands,
                ts_ms,
                ["not at rest: call rest_at before a stream trial"],
                stats,
                False,
            )
        if self._offboard_may_have_lapsed():
            # Since rest_at the vehicle may have dropped OFFBOARD on its setpoint timeout: take
            # it again with one more setpoint at the rest heading (one more rest step).
            stats["reasserted_offboard"] = True
            try:
                with self._subscribe("ATTITUDE", "POSITION_TARGET_LOCAL_NED") as q:
                    if self.lockstep:
                        self._lockstep_step(q, _Steps(), self._rest_heading_deg, stats, 1.0)
                    else:
                        self._send_setpoint(self._rest_heading_deg)
                self._set_mode(wire.CUSTOM_MODE_OFFBOARD, "set mode OFFBOARD")
            except VehicleRefused:
                raise
            except LinkError as exc:
                return build_record(
                    _Steps(),
                    None,
                    commands,
                    ts_ms,
                    [self._link_problem() or str(exc)],
                    stats,
                    False,
                )
        if self.lockstep:
            return self._fly_stream_lockstep(commands, stats, progress)
        return self._fly_stream_realtime(commands, stats, progress)

    def _offboard_may_have_lapsed(self) -> bool:
        """Whether the ideal vehicle may have left OFFBOARD since the rest: its mode from a
        heartbeat newer than our last mode change says so, or (real time only) more than 0.5 s
        passed since the last setpoint, the setpoint timeout's margin. Lockstep: never by the
        wall clock. The vehicle's setpoint timeout counts its own steps (sitl-mock, as PX4's
        COM_OF_LOSS_T in lockstep SITL), and no step is made between the rest and the trial,
        so a pause there (a loaded machine, a slow disk) cannot have timed it out; counting
        that pause made one flight of a pair take one more rest step than the other (the
        ideal vehicle's lossy determinism case, at load 22-24 and with stalls injected by
        ``benchmarks/lossy_determinism.py --stall``)."""
        if self._fresh_mode() != wire.CUSTOM_MODE_OFFBOARD:
            return True
        return not self.lockstep and time.monotonic() - self._last_setpoint_at > 0.5

    def _judge_mode_change(self, reasons, stats, since_reply: float) -> bool:
        """After the vehicle stopped following: classify by its mode. True if classified."""
        deadline = time.monotonic() + HEARTBEAT_PERIOD_S * 1.5
        asked = time.monotonic()
        while time.monotonic() < deadline:
            mode = self._mode_after(asked)
            if mode is not None:
                if mode == wire.CUSTOM_MODE_OFFBOARD:
                    return False
                if mode == wire.CUSTOM_MODE_LOITER and since_reply > 0.8:
                    reasons.append(
                        "link lost: vehicle fell back to AUTO.LOITER (offboard setpoints timed out)"
                    )
                    return True
                stats["pilot_took_over"] = True
                reasons.append(
                    f"pilot took over: vehicle switched to "
                    f"{wire.px4_mode_name(mode)} during the trial"
                )
                return True
            time.sleep(0.01)
        return False

    def _fly_stream_lockstep(self, commands, stats, progress) -> TrialRecord:
        n = len(commands)
        ts_ms = self.sample_time_s * 1000.0
        steps = _Steps()
        reasons: list[str] = []
        t0 = None
        stats["retransmits"] = 0
        last_reply = time.monotonic()
        valid_until = None
        gaps: list[float] = []  # wall time waited for each step
        checked = 0  # echoes of samples below this index were compared with their commands
        want = wire.wrap_deg_array(commands)
        win = None  # setpoints in flight after setpoint 0 (_window_lockstep_step)
        kinds = ("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "NAMED_VALUE_INT", "COMMAND_ACK", "PING")
        with self._subscribe(*kinds) as q:
            self._before_lockstep_stream(q)
            self._drain(q, steps)
            started = time.monotonic()
            for k, c in enumerate(commands):
                budget_s = self._lockstep_step_budget_s()
                if win is not None:
                    t = self._window_lockstep_step(q, steps, win, commands, k, budget_s)
                else:
                    t, _ = self._lockstep_step(q, steps, c, stats, budget_s)
                if t is None:
                    if not self._judge_mode_change(reasons, stats, time.monotonic() - last_reply):
                        reasons.append(
                            self._link_problem()
                            or f"link lost: no vehicle step for setpoint {k} "
                            f"within {budget_s:.1f} s"
                        )
                    break
                gap = time.monotonic() - last_reply
                gaps.append(gap)
                last_reply = time.monotonic()
                if t0 is None:
                    t0 = t
                    size = self._ideal_lockstep_window()
                    stats["lockstep_window"] = size
                    if size > 1:
                        win = {"t0": t0, "sent": 1, "size": size, "latest": t, "stats": stats}
                if abs(t - (t0 + k * ts_ms)) > min(1.5, ts_ms / 4):
                    reasons.append(
                        f"vehicle stepped twice on setpoint {k} (retransmitted "
                        "after both replies were lost)"
                    )
                    valid_until = k + 1
                    break
                # Every echo received so far (the echo of a step may come after its ATTITUDE).
                while checked <= k:
                    echo = steps.target.get(round(t0 + checked * ts_ms))
                    if echo is None and checked < k:
                        checked += 1  # lost; build_record judges what arrives later
                        continue
                    if echo is None:
                        break
                    if abs(wire.wrap_deg(echo - want[checked])) > ECHO_TOL_DEG:
                        valid_until = checked
                        break
                    checked += 1
                if valid_until is not None:
                    # the vehicle is not following: stop commanding at once, then classify
                    # (a long wait for that step means a link gap: offboard timed out)
                    since = max(max(gaps[valid_until:]), self._reply_silence(started))
                    if not self._judge_mode_change(reasons, stats, since):
                        echo = steps.target.get(round(t0 + valid_until * ts_ms))
                        reasons.append(
                            f"vehicle used target {echo:.4f} deg at sample "
                            f"{valid_until}, commanded {want[valid_until]:.4f} deg "
                            "(a step on another setpoint)"
                        )
                    break
                if self._fresh_mode() != wire.CUSTOM_MODE_OFFBOARD:
                    if self._judge_mode_change(reasons, stats, self._reply_silence(started)):
                        break
                if progress is not None and (k % 50 == 0 or k == n - 1):
                    progress(k + 1, n)
            self._drain(q, steps, linger_s=0.01)
            if self.recover_missing and not stats["pilot_took_over"]:
                done = n if valid_until is None else valid_until
                if not reasons or valid_until is not None:
                    self._recover_missing(q, steps, t0, ts_ms, min(done, len(gaps)), stats)
        stats["vehicle_t0_ms"] = t0
        return build_record(
            steps,
            t0,
            commands,
            ts_ms,
            reasons,
            stats,
            check_echo=True,
            max_missing=self.max_missing_samples,
            valid_until=valid_until,
        )

    def _fly_stream_realtime(self, commands, stats, progress) -> TrialRecord:
        n = len(commands)
        ts = self.sample_time_s
        ts_ms = ts * 1000.0
        steps = _Steps()
        reasons: list[str] = []
        lateness = []
        t0 = None
        with self._subscribe("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "NAMED_VALUE_INT") as q:
            # Phase: send half a sample after a vehicle step, so each setpoint lands mid-step.
            now = time.monotonic()
            start = now + ts
            if self._last_step_rx is not None:
                start = self._last_step_rx + ts / 2
                while start < now + 0.2 * ts:
                    start += ts
            first_send = None
            for k, c in enumerate(commands):
                due = start + k * ts  # drift-free schedule, not sleep(ts)
                self._drain_until(q, steps, due)
                sent = time.monotonic()
                self._send_setpoint(c)
                lateness.append(sent - due)
                if first_send is None:
                    first_send = sent
                mode = self._fresh_mode()
                if mode != wire.CUSTOM_MODE_OFFBOARD:
                    if self._judge_mode_change(reasons, stats, self._reply_silence(first_send)):
                        break
                problem = self._link_problem()
                if problem:
                    reasons.append(problem)
                    break
                if progress is not None:  # every sample: the live heading
                    progress(k + 1, n)
            self._drain_until(q, steps, time.monotonic() + 2 * ts + 0.05)
            if first_send is not None:
                t0 = self._best_shift(steps, commands, ts_ms, first_send)
            if self.recover_missing and not stats["pilot_took_over"]:
                self._recover_missing(q, steps, t0, ts_ms, n, stats)
        late = np.array(lateness)
        if late.size:
            stats["send_late_ms_median"] = float(np.median(late) * 1e3)
            stats["send_late_ms_max"] = float(late.max() * 1e3)
        stats["vehicle_t0_ms"] = t0
        if steps.times():
            last_t = max(steps.times())
            self._last_step_ms = last_t
            self._last_step_rx = steps.rx.get(last_t)
        return build_record(
            steps,
            t0,
            commands,
            ts_ms,
            reasons,
            stats,
            check_echo=True,
            max_missing=self.max_missing_samples,
        )

    @staticmethod
    def _best_shift(steps: _Steps, commands, ts_ms, first_send) -> float | None:
        """The step that took setpoint 0: among steps received after the first send, the one
        from which the echoed targets match the commands best (earliest on a tie)."""
        want = wire.wrap_deg_array(commands)
        cands = sorted(t for t in steps.target if steps.rx.get(t, -math.inf) >= first_send)
        best, best_score = None, -1
        for t0 in cands[:5]:
            score = 0
            for k in range(len(want)):
                y = steps.target.get(round(t0 + k * ts_ms))
                if y is not None and abs(wire.wrap_deg(y - want[k])) <= ECHO_TOL_DEG:
                    score += 1
            if score > best_score:
                best, best_score = t0, score
        return best
