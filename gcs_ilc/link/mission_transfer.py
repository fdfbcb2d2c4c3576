"""MAVLink mission protocol: upload and download of mission items, verification."""

from __future__ import annotations

import functools
import math
import time
from collections import deque

import numpy as np

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link.mav import (
    GIVE_UP_S,
    HEARTBEAT_PERIOD_S,
    MISSION_PATIENCE_S,
    MISSION_TRIES,
    mavlink,
)

#: PX4 drops a mission transfer it heard nothing of for this long and answers the next item
#: with MISSION_ACK ERROR (mavlink_mission.h MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT)
PX4_MISSION_PROTOCOL_TIMEOUT_S = 5.0
#: New transfers (from MISSION_COUNT) in a row that the vehicle did not answer, before giving up
TRANSFER_RESTARTS = 3
#: Mission exchanges (a message out, the vehicle's answer back) whose answer times are kept
EXCHANGES_KEPT = 256
#: Exchanges measured before their answer times size the retry of a lossy link
EXCHANGES_TO_SIZE = 10
#: On a lossy link an unanswered mission message is sent again once its answer is later than
#: the median answer by this many times the spread from the median to the 90th percentile ...
ANSWER_SPREADS = 3.0
#: ... and never sooner than this after the last send. A vehicle answers in well under a
#: millisecond on 127.0.0.1 (p90 0.6-1.4 ms at load 2-5); a retry sent before a late answer
#: costs one duplicate each way, which the transfer absorbs, and its answer time is measured
#: (``MissionExchanges.duplicate``), so the retry grows with the answers of a loaded machine
MIN_TRANSFER_RETRY_S = 0.003
#: Unanswered tries in a row that the measured loss explains at odds above this are each sent
#: one plain retry after the last; only the tries past them (an outage) double the wait
DOUBLING_ODDS = 1e-3
#: Exchanges that needed a resend, of the last ones, from which the link counts as lossy
LOSSY_EXCHANGES = 0.05
#: An answer this much later than the slowest one measured is not waited for on a clean link
CLEAN_ANSWER_MARGIN = 1.5
#: The shortest interval at which a vehicle asks again on its own for an item it asked for
#: during an upload and did not get (PX4 250 ms; ArduPilot 1 s; docs/autopilots.md)
VEHICLE_REQUEST_RETRY_S = 0.25


class _Stalled(Exception):
    """A download the vehicle heard and did not answer for ``_stall_s``: start it again."""


class ProgressWatchdog:
    """Seconds the vehicle was heard (a heartbeat within two periods) since a transfer last
    made progress: the vehicle asked for an item it had not asked for in this transfer, or
    sent a count or item not received before. Time in an outage does not count (that waits
    for ``vehicle.link_timeout_s``); ``tick`` at every wake-up of the transfer loop."""

    def __init__(self, now: float):
        self.heard_s = 0.0
        self._last = now

    def progress(self, now: float) -> None:
        self.heard_s = 0.0
        self._last = now

    def tick(self, now: float, heard: bool) -> float:
        if heard:
            self.heard_s += max(0.0, now - self._last)
        self._last = now
        return self.heard_s


def _new_request(msg, component: int, n: int, asked: set) -> bool:
    """``msg`` is the vehicle's request for an item of this upload it had not asked for."""
    return (
        msg.get_type() != "MISSION_ACK"
        and getattr(msg, "mission_type", 0) == mavlink.MAV_MISSION_TYPE_MISSION
        and msg.get_srcComponent() == component
        and 0 <= msg.seq < n
        and msg.seq not in asked
    )


def _same_answer(a, b) -> bool:
    """Two download answers (MISSION_COUNT or MISSION_ITEM_INT) are the same one."""
    return a.get_type() == b.get_type() and getattr(a, "seq", None) == getattr(b, "seq", None)


class MissionExchanges:
    """This link's mission exchanges: how long the vehicle's answers took (measured where the
    message went once, so the answer is to that send) and which exchanges needed a resend.

    A message sent again before its answer came (the answer was late, not lost) also gets
    answered twice; the second answer, a duplicate, shows that the first answered the first
    send, and that answer time is kept too. Otherwise only the answers to a first try would
    be measured, and on a link slower than the retry interval there would be none.

    ``timed_retry_s`` (an upload: the vehicle asks again for an item on its own, PX4 every
    250 ms, ArduPilot every 1 s, after a request of its that got no item): an answer may be
    that re-request and not an answer to our send. It is kept only where it cannot be: a
    first try's answer less than half of it later than the fastest answer measured (a re-request
    comes at least one vehicle retry after the lost request, itself no faster than an
    answer), and a duplicate only when it came as long after the first answer as our last
    send after the first, within a quarter of it, and our two sends were less than a quarter
    of it apart or the first answer came too soon after our last send to answer it (sooner
    than half the fastest answer measured, or none measured yet): otherwise the first answer
    may be the answer to our last send and the duplicate a re-request. Kept, such
    re-requests made the answers' 90th percentile the vehicle's retry, and the retry sized
    from it outgrew the time the vehicle keeps a transfer."""

    def __init__(self):
        self.answer_s: deque = deque(maxlen=EXCHANGES_KEPT)
        self.resent: deque = deque(maxlen=EXCHANGES_KEPT)
        # (answer key, its time from the first send, when it came, timed_retry_s, sends' span)
        self._unconfirmed: tuple | None = None
        self.version = 0  # counts the changes to answer_s and resent (a cache's key)
        self._sorted: tuple[int, list] = (-1, [])

    def answered(
        self, key, sends: list[float], now: float, timed_retry_s: float | None = None
    ) -> None:
        """The answer ``key`` (e.g. the next item's request) came at ``now`` to the message
        sent at ``sends``; ``timed_retry_s``: see the class."""
        self.version += 1
        self.resent.append(len(sends) > 1)
        self._unconfirmed = None
        if len(sends) == 1:
            answer_s = now - sends[0]
            if (
                timed_retry_s is None
                or not self.answer_s
                or answer_s < min(self.answer_s) + 0.5 * timed_retry_s
            ):
                self.answer_s.append(answer_s)
        elif (
            timed_retry_s is None
            or sends[-1] - sends[0] < 0.25 * timed_retry_s
            or not self.answer_s
            or now - sends[-1] < 0.5 * min(self.answer_s)
        ):
            self._unconfirmed = (key, now - sends[0], now, timed_retry_s, sends[-1] - sends[0])

    def duplicate(self, key, now: float | None = None) -> None:
        """A second answer ``key`` (at ``now``): the exchange's message was sent again too
        early."""
        u = self._unconfirmed
        if u is None or u[0] != key:
            return
        self._unconfirmed = None
        if u[3] is None or (now is not None and abs(now - u[2] - u[4]) < 0.25 * u[3]):
            self.version += 1
            self.answer_s.append(u[1])

    def sorted_answers(self) -> list:
        """``answer_s`` in order, sorted once per change (not at every wake-up of a transfer)."""
        if self._sorted[0] != self.version or len(self._sorted[1]) != len(self.answer_s):
            self._sorted = (self.version, sorted(self.answer_s))
        return self._sorted[1]

    def resent_share(self) -> float:
        if len(self.resent) < EXCHANGES_TO_SIZE:
            return 0.0
        return sum(self.resent) / len(self.resent)


def _mission_result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


def item_tuple(m, system_id: int, component_id: int) -> tuple:
    """A downloaded MISSION_ITEM_INT (either backend's message) as the argument tuple of
    ``mission_item_int_send`` after the target ids, for field-by-field verification."""
    return (
        system_id,
        component_id,
        m.seq,
        m.frame,
        m.command,
        m.current,
        m.autocontinue,
        m.param1,
        m.param2,
        m.param3,
        m.param4,
        m.x,
        m.y,
        m.z,
        m.mission_type,
    )


class MissionTransferService:
    """Part of :class:`gcs_ilc.link.pymavlink_link.PymavlinkLink` (state lives there)."""

    @functools.cached_property
    def _exchanges(self) -> MissionExchanges:
        """This link's mission exchanges, made at first use (as ``CommandService._quality``)."""
        return MissionExchanges()

    def _transfer_retry_s(self, unanswered: int = 0) -> float:
        """How long after its last send an unanswered mission message is sent again, from the
        answer times this link's mission exchanges measured.

        Before any: the mission retry (``_mission_retry_s``: 3 or 8 lockstep round trips,
        at most MAVLink's 0.5 s), but no sooner than 1.5 measured round trips. On a lossy link
        (heartbeats or exchanges measured missing) the median answer plus ANSWER_SPREADS times
        its spread to the 90th percentile: a vehicle answers a mission message in well under
        a millisecond on 127.0.0.1, while a lockstep step's round trip (the vehicle steps and
        reports) is tens of ms on a loaded machine, and a third of the exchanges fail at 20 %
        loss, each waiting the retry out (most of the upload transport's trial time). On a
        clean link the mission retry, but no sooner than CLEAN_ANSWER_MARGIN times the slower
        answers measured: at 200 ms of latency an answer takes 0.4-0.5 s, and the 0.5 s retry
        sent many items twice. A message sent again too early costs a duplicate, which the
        upload absorbs. ``unanswered``: tries in a row without an answer; those the measured
        loss explains (``_loss_explains``) each wait the same retry, and each one past them
        doubles the wait (an outage), up to the larger of the two rules. Doubling from the
        first unanswered try made a lossy transfer wait out 20, 40, 80 ms for what was one more
        loss: at 20 % loss a third of the exchanges fail, one in eight twice in a row.

        Sized once per change of what it is sized from (the exchanges, the step round trips, a
        new heartbeat), not at every wake-up of the transfer loop."""
        key = (
            self._exchanges.version,
            len(self._exchanges.answer_s),
            len(self._step_rtt_s),
            self._step_rtt_s[-1] if self._step_rtt_s else None,
            self._state.last_heartbeat,
        )
        cached = self.__dict__.get("_transfer_retry_cache")
        if cached is None or cached[0] != key:
            cached = (key, *self._size_transfer_retry())
            self._transfer_retry_cache = cached
        _, retry_s, cap_s, free = cached
        if cap_s <= retry_s:
            return retry_s
        return min(retry_s * 2.0 ** min(max(0, unanswered - free), 16), cap_s)

    def _size_transfer_retry(self) -> tuple[float, float, int]:
        """(the retry, the most it doubles to, the unanswered tries before it doubles): see
        ``_transfer_retry_s``."""
        base = self._mission_retry_s()
        rtt = self._rtt_p90()
        answers = self._exchanges.sorted_answers()
        if not answers:
            retry_s = base if rtt is None else max(base, 1.5 * rtt)
            return retry_s, retry_s, 0
        p50 = answers[len(answers) // 2]
        p90 = answers[int(0.9 * (len(answers) - 1))]
        slow_s = CLEAN_ANSWER_MARGIN * (p90 if len(answers) >= 10 else answers[-1])
        clean_s = max(base, slow_s)
        resent_share = self._exchanges.resent_share()
        lossy = (
            self._heartbeat_loss() >= self.LOSSY_HEARTBEAT_LOSS or resent_share >= LOSSY_EXCHANGES
        )
        if not lossy or len(answers) < EXCHANGES_TO_SIZE:
            return clean_s, clean_s, 0
        retry_s = max(MIN_TRANSFER_RETRY_S, p50 + ANSWER_SPREADS * (p90 - p50))
        return retry_s, max(retry_s, clean_s), self._loss_explains(resent_share)

    def _loss_explains(self, resent_share: float) -> int:
        """Unanswered tries in a row that the measured loss explains with odds above
        DOUBLING_ODDS: the share of exchanges that needed a resend, and no less than the
        heartbeat loss implies for a message out and its answer back."""
        q = max(resent_share, 1.0 - (1.0 - self._heartbeat_loss()) ** 2)
        if not 0.0 < q < 1.0:
            return 0
        return max(0, math.ceil(math.log(DOUBLING_ODDS) / math.log(q)) - 1)

    def _absorb_s(self) -> float:
        """A request for an item answered less than this long ago crossed that item on the
        link (it is a duplicate, not a loss): the mission timeout, or twice the retry interval
        when that is longer (a duplicate comes one retry interval after the first answer)."""
        return max(self._mission_timeout(), 2.0 * self._transfer_retry_s())

    def _stall_s(self) -> float:
        """How long the vehicle may be heard without the transfer making progress (a new item
        asked for or received) before the vehicle counts as having dropped it: as many tries
        as the measured loss needs (``_tries_to_give_up``: P(all lost) < 1e-6), each waiting
        the retry of an unanswered message (``_transfer_retry_s``, doubled up to its cap, from
        the answer times measured), and no less than MISSION_PATIENCE_S; no more than what lets
        TRANSFER_RESTARTS + 1 transfers that the vehicle hears and never answers end within
        ``vehicle.link_timeout_s``. The vehicle drops a transfer after 3-8 s without our
        messages, so past that more waiting only sends items into a transfer that is gone."""
        tries = self._tries_to_give_up(MISSION_TRIES)
        wait_s = max(MISSION_PATIENCE_S, tries * self._transfer_retry_s(tries))
        ceiling_s = float(getattr(self, "link_timeout_s", GIVE_UP_S)) / (TRANSFER_RESTARTS + 1)
        return min(wait_s, max(MISSION_PATIENCE_S, ceiling_s))

    def _heard_now(self) -> bool:
        """A vehicle heartbeat arrived within two periods: the link is up."""
        return self._heartbeat_age() <= 2.0 * HEARTBEAT_PERIOD_S

    def upload_mission(self, items, target_component: int | None = None) -> dict:
        """MISSION_COUNT, answer each MISSION_REQUEST_INT, until MISSION_ACK. Returns stats.
        ``target_component``: another component than the autopilot's (a companion's).

        A vehicle drops a transfer it has heard nothing of for a while (PX4: 5 s, silently,
        then a MISSION_ACK ERROR to the next item; ArduPilot: 8 s, MISSION_ACK
        OPERATION_CANCELLED; docs/autopilots.md, "Mission transfer on a bad link"): an outage
        mid-upload is ridden through by starting the transfer again
        from MISSION_COUNT once the vehicle is back, at most TRANSFER_RESTARTS times in a row
        that the vehicle did not answer. The transfer is judged by its progress, an item asked
        for that the vehicle had not asked for in this transfer: heard for ``_stall_s`` without
        any (:class:`ProgressWatchdog`), it starts again. ArduPilot answers a duplicated item
        with MISSION_ACK INVALID_SEQUENCE and goes on: not a refusal.

        A MISSION_ACK ERROR is the dropped transfer when no new item was asked for in the
        last 5 s (PX4's timeout): a vehicle that hears nothing still asks for its item again
        (PX4 every 250 ms, ArduPilot every 1 s), so a one-way outage of the uplink goes on
        sending requests down until the vehicle gives up. ERROR to the last item sent again
        means the vehicle took it and its ACCEPTED was lost (ArduPilot; PX4 answers ACCEPTED
        again): the upload ends with ``upload_ack_inferred``, and ``_upload_verified``
        downloads the mission whatever ``verify`` says."""
        st = self._state
        comp = st.component_id if target_component is None else target_component
        n = len(items)
        t_start = time.monotonic()
        resent = restarts = stale_restarts = 0
        retry_wait_s = 0.0  # waiting for answers that did not come (then sending again)
        count_msg = ("mission_count", st.system_id, comp, n, mavlink.MAV_MISSION_TYPE_MISSION, 0)
        with self._subscribe("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK") as q:

            def restart(why: str):
                nonlocal restarts, stale_restarts, last_sent, tries_at, progress_at
                nonlocal item_sent_at, restarted_at, asked
                if stale_restarts >= TRANSFER_RESTARTS:
                    raise LinkError(
                        f"mission upload: {why}, and {stale_restarts} new transfers in a row got "
                        "no answer"
                    )
                restarts += 1
                stale_restarts += 1
                item_sent_at = {}  # the vehicle asks from item 0 again: answer at once
                asked = set()
                last_sent = count_msg
                self._send(*last_sent)
                tries_at = [time.monotonic()]
                progress_at = restarted_at = time.monotonic()
                watchdog.progress(restarted_at)  # the new transfer gets its own bound

            last_sent = count_msg
            self._send(*last_sent)
            tries_at = [time.monotonic()]  # sends of what is now awaiting an answer
            # the last sign that the vehicle heard this transfer: a new item asked for (a
            # request for one asked before is also what a vehicle that hears nothing sends)
            progress_at = time.monotonic()
            restarted_at = -math.inf
            requested: set[int] = set()
            asked: set[int] = set()  # the items the vehicle asked for in this transfer
            watchdog = ProgressWatchdog(time.monotonic())
            item_sent_at: dict[int, float] = {}
            absorbed = 0
            ack_inferred = False
            exchanges = self._exchanges
            while True:
                retry_at = tries_at[-1] + self._transfer_retry_s(len(tries_at) - 1)
                waited_from = time.monotonic()
                msg = self._get(q, retry_at - waited_from)
                if msg is None:
                    retry_wait_s += time.monotonic() - waited_from
                stalled_s = watchdog.tick(time.monotonic(), self._heard_now())
                what = f"item {max(asked) + 1}" if asked else "MISSION_COUNT"
                if (
                    stalled_s >= MISSION_PATIENCE_S
                    and not (msg is not None and _new_request(msg, comp, n, asked))
                    and stalled_s >= self._stall_s()
                ):
                    # heard, and no new item asked for: the vehicle dropped the transfer (its
                    # OPERATION_CANCELLED lost, or PX4, which sends none)
                    restart(
                        f"no new item asked for in {stalled_s:.1f} s while the vehicle was "
                        f"heard, after {what} ({len(tries_at)} tries)"
                    )
                    continue
                if msg is None:
                    # as for commands: an outage (the vehicle not heard) waits for the link
                    # timeout; the watchdog above counts only the time the vehicle was heard
                    gone = self._link_gone()
                    if gone:
                        raise LinkError(f"mission upload: no answer after {what}: {gone}")
                    self._send(*last_sent)
                    tries_at.append(time.monotonic())
                    resent += 1
                    continue
                if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
                    continue
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == mavlink.MAV_MISSION_ACCEPTED and len(requested) == n:
                        exchanges.answered(n, tries_at, time.monotonic())
                        break
                    if msg.type in (
                        mavlink.MAV_MISSION_ACCEPTED,  # an ACK for an older transfer
                        mavlink.MAV_MISSION_INVALID_SEQUENCE,  # a duplicated item (ArduPilot)
                    ):
                        continue
                    now = time.monotonic()
                    silent_s = now - progress_at
                    if msg.type == mavlink.MAV_MISSION_OPERATION_CANCELLED or (
                        msg.type == mavlink.MAV_MISSION_ERROR
                        and silent_s >= PX4_MISSION_PROTOCOL_TIMEOUT_S
                    ):
                        restart(
                            f"the vehicle dropped the transfer after {silent_s:.1f} s without "
                            f"our messages ({_mission_result_name(msg.type)})"
                        )
                        continue
                    if (
                        msg.type == mavlink.MAV_MISSION_ERROR
                        and len(asked) == n
                        and last_sent[0] == "mission_item_int"
                        and last_sent[3] == n - 1
                        and len(tries_at) > 1
                    ):
                        # the last item sent again, and the vehicle no longer receives: it
                        # took the first one and its ACCEPTED was lost (ArduPilot answers an
                        # item after an upload with ERROR; it drops one only after 8 s). The
                        # verifying download is what shows the mission it holds.
                        exchanges.answered(n, tries_at, now)
                        ack_inferred = True
                        break
                    if (
                        msg.type == mavlink.MAV_MISSION_ERROR
                        and now - restarted_at < PX4_MISSION_PROTOCOL_TIMEOUT_S
                    ):
                        # PX4's answer to a MISSION_COUNT in a transfer it still runs ("busy"):
                        # it goes on asking for its next item, which is answered below
                        continue
                    raise VehicleRefused("mission upload", _mission_result_name(msg.type))
                if msg.get_srcComponent() != comp:
                    continue
                seq = msg.seq
                if not 0 <= seq < n:
                    continue
                now = time.monotonic()
                if seq not in asked:  # progress: a repeated or stale request is none
                    asked.add(seq)
                    progress_at = now
                    watchdog.progress(now)
                    stale_restarts = 0  # the vehicle is in the transfer and asking
                if now - item_sent_at.get(seq, -math.inf) < self._absorb_s():
                    # the answer to a request we re-sent into a slow link: the item is already
                    # on its way. Sending it again would double every later request and item
                    # (the vehicle answers each duplicate with a request), a storm that grows
                    # with every timeout.
                    absorbed += 1
                    exchanges.duplicate(seq, now)
                    continue
                if seq == (0 if last_sent is count_msg else last_sent[3] + 1):
                    # the answer to what was sent last, or the vehicle's own re-request
                    exchanges.answered(seq, tries_at, now, VEHICLE_REQUEST_RETRY_S)
                if seq in requested:
                    resent += 1
                requested.add(seq)
                item_sent_at[seq] = now
                last_sent = ("mission_item_int", *items[seq])
                self._send(*last_sent)
                tries_at = [now]
        return {
            "upload_s": time.monotonic() - t_start,
            "upload_resent": resent,
            "upload_requests_absorbed": absorbed,
            "upload_restarts": restarts,
            "upload_retry_s": self._transfer_retry_s(),  # what the next transfer starts with
            "upload_retry_wait_s": retry_wait_s,
            "upload_ack_inferred": ack_inferred,
        }

    def download_mission(self, target_component: int | None = None) -> list:
        """MISSION_REQUEST_LIST, then each MISSION_REQUEST_INT; returns the items as tuples in
        the order of :meth:`_items` (:meth:`_download_mission` also returns its stats)."""
        return self._download_mission(target_component)[0]

    def _download_mission(self, target_component: int | None = None) -> tuple[list, dict]:
        """:meth:`download_mission`'s items, and its stats as a trial records them
        (``verify_retry_wait_s``: waiting for answers that did not come, then asking again;
        ``verify_restarts``: downloads started again), on both backends.

        Judged by progress as the upload is: a count or item received. Heard for ``_stall_s``
        without one, the download starts again from MISSION_REQUEST_LIST (PX4 drops a download
        it heard nothing of for 5 s and then ignores its requests: docs/autopilots.md), at most
        TRANSFER_RESTARTS times in a row without an answer; an outage waits for the link
        timeout."""
        st = self._state
        comp = st.component_id if target_component is None else target_component
        with self._subscribe("MISSION_COUNT", "MISSION_ITEM_INT") as q:
            exchanges = self._exchanges
            answered: list = []  # the answer to the request before this one
            watchdog = ProgressWatchdog(time.monotonic())
            stale_restarts = 0
            waits = {"verify_retry_wait_s": 0.0, "verify_restarts": 0}  # as the upload's stats

            def ask(request, accept):
                """Sent again after ``_transfer_retry_s`` until answered; _Stalled once the
                vehicle was heard for ``_stall_s`` without an answer, LinkError once the link
                is gone (an outage waits)."""
                nonlocal stale_restarts
                sends = []
                while True:
                    sends.append(time.monotonic())
                    self._send(*request)
                    deadline = sends[-1] + self._transfer_retry_s(len(sends) - 1)
                    tried_at = time.monotonic()
                    while (m := self._get(q, deadline - time.monotonic())) is not None:
                        if accept(m):
                            now = time.monotonic()
                            exchanges.answered(request, sends, now)
                            answered[:] = [request, m]
                            watchdog.progress(now)
                            stale_restarts = 0
                            return m
                        if answered and _same_answer(m, answered[1]):
                            exchanges.duplicate(answered[0])  # the last request went twice
                    waits["verify_retry_wait_s"] += time.monotonic() - tried_at
                    gone = self._link_gone()
                    if gone:
                        raise LinkError(f"mission download: no answer to {request[0]}: {gone}")
                    stalled_s = watchdog.tick(time.monotonic(), self._heard_now())
                    if stalled_s >= MISSION_PATIENCE_S and stalled_s >= self._stall_s():
                        raise _Stalled(
                            f"no answer to {request[0]} in {stalled_s:.1f} s while the vehicle "
                            f"was heard ({len(sends)} tries)"
                        )

            mt = mavlink.MAV_MISSION_TYPE_MISSION
            while True:
                try:
                    count = ask(
                        ("mission_request_list", st.system_id, comp, mt),
                        lambda m: (
                            m.get_type() == "MISSION_COUNT" and getattr(m, "mission_type", 0) == mt
                        ),
                    ).count
                    items = []
                    for seq in range(count):
                        m = ask(
                            ("mission_request_int", st.system_id, comp, seq, mt),
                            lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s,
                        )
                        items.append(item_tuple(m, st.system_id, comp))
                    break
                except _Stalled as e:
                    if stale_restarts >= TRANSFER_RESTARTS:
                        raise LinkError(
                            f"mission download: {e}, and {stale_restarts} new downloads in a row "
                            "got no answer"
                        ) from None
                    stale_restarts += 1
                    waits["verify_restarts"] += 1
                    answered.clear()
                    watchdog.progress(time.monotonic())
            self._send("mission_ack", st.system_id, comp, mavlink.MAV_MISSION_ACCEPTED, mt, 0)
        return items, waits

    @staticmethod
    def _as_stored(item):
        """An item as the vehicle stores it: the float fields through float32, and without
        ``current`` (on download it tells the vehicle's current item, not what was sent)."""
        f32 = lambda v: float(np.float32(v))  # noqa: E731
        i = list(item)
        for j in (7, 8, 9, 10, 13):
            i[j] = f32(i[j])
        i[5] = None
        return tuple(i)

    def _upload_verified(self, items, stats):
        stats.update(self.upload_mission(items))
        want = [self._as_stored(i) for i in items]
        if stats.get("upload_ack_inferred"):
            pass  # no ACCEPTED came: only the download shows what the vehicle holds
        elif self.verify == "never" or (self.verify == "changed" and want == self._verified_items):
            stats["verify_s"] = 0.0
            return
        t = time.monotonic()
        held, download_stats = self._download_mission()
        stats["verify_s"] = time.monotonic() - t
        stats.update(download_stats)
        got = [self._as_stored(i) for i in held]
        if got != want:
            self._verified_items = None
            if len(got) != len(want):
                raise LinkError(
                    f"mission verify: vehicle holds {len(got)} items, uploaded {len(want)}"
                )
            k = next(j for j in range(len(want)) if got[j] != want[j])
            raise LinkError(
                f"mission verify: item {k} differs: uploaded {want[k][2:]}, "
                f"vehicle holds {got[k][2:]}"
            )
        self._verified_items = want
