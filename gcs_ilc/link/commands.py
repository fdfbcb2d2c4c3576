"""MAVLink command service: COMMAND_LONG with retries and ACKs, modes, arming, requests."""

from __future__ import annotations

import bisect
import functools
import itertools
import math
import time
from collections import deque

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link.mav import (
    COMMAND_RETRY_S,
    COMMAND_TRIES,
    COMMAND_TRIES_HEARD,
    HEARTBEAT_PERIOD_S,
    LINK_TIMEOUT_S,
    MISSION_RETRY_S,
    mavlink,
)

#: Give up on an unanswered request only when a link as lossy as the one measured would have
#: failed every try this rarely: a lost answer must not end a campaign.
GIVE_UP_ODDS = 1e-6
MAX_TRIES = 200
RETRY_MIN_S, RETRY_MAX_S = 0.1, 2.0


_VERSIONS = itertools.count(1)  # one number per change of any VersionedDeque


class VersionedDeque(deque):
    """A deque with a ``version``: a number unique in the process, given at its making and
    again after every change made through any of its methods (also one that raised part
    way), so that a figure computed from its contents can be kept until the version moves.
    Another thread that reads the version first and the contents after gets a figure no
    older than the version it keys it on (the number moves after the change)."""

    def __init__(self, iterable=(), maxlen=None):
        super().__init__(iterable, maxlen)
        self.version = next(_VERSIONS)

    def append(self, x) -> None:
        try:
            super().append(x)
        finally:
            self.version = next(_VERSIONS)

    def __iadd__(self, other):
        self.extend(other)  # deque's own += would extend without this class's extend
        return self

    def __reduce__(self):
        # copy, deepcopy and pickle make a new deque of the items (deque's own reduce copied
        # the instance dict too: the version, and a SortedDeque's sorted list, items twice)
        return (type(self), (list(self), self.maxlen))


def _changes(name):
    base = getattr(deque, name)

    def method(self, *args):
        try:
            return base(self, *args)
        finally:
            self.version = next(_VERSIONS)

    method.__name__ = name
    return method


for _name in (
    "appendleft", "clear", "extend", "extendleft", "insert", "pop", "popleft", "remove",
    "rotate", "reverse", "__delitem__", "__setitem__", "__imul__",
):  # fmt: skip
    setattr(VersionedDeque, _name, _changes(_name))
del _name


class SortedDeque(VersionedDeque):
    """A bounded deque of numbers (measured round trips) that also keeps them sorted, so that
    a percentile is read without sorting them every time it is asked for. ``append`` moves
    the sorted copy on in place (the value pushed out of a full deque removed, the new one
    inserted after the values equal to it, where ``sorted`` puts it: the oldest of equal
    values comes first in both); every other change has it made again by ``sorted`` at the
    next read (every read while a NaN is in it). :meth:`sorted_view` is therefore always
    ``sorted(self)``, element for element. Its ``version`` (:class:`VersionedDeque`) keys
    the figures computed from it (``CommandService._figures_key``)."""

    def __init__(self, iterable=(), maxlen=None):
        super().__init__(iterable, maxlen)
        self._sorted: list | None = None

    def append(self, x) -> None:
        try:
            self._append(x)
        finally:
            self.version = next(_VERSIONS)

    def _append(self, x) -> None:
        maxlen = self.maxlen
        full = maxlen is not None and len(self) == maxlen
        if maxlen == 0:
            return
        old = self[0] if full else None
        deque.append(self, x)
        s = self._sorted
        if s is None:
            return
        if x != x or (full and old != old):  # NaN: no order to keep in place
            self._sorted = None
            return
        if full:
            del s[bisect.bisect_left(s, old)]
        bisect.insort_right(s, x)

    def sorted_view(self) -> list:
        """``sorted(self)``, kept between calls: read it, never change it."""
        s = self._sorted
        if s is None:
            s = sorted(self)
            if all(v == v for v in s):  # with a NaN in it, sorted again at each read
                self._sorted = s
        return s

    def p90(self):
        """The 90th percentile as ``_rtt_p90`` takes it (index ``int(0.9 * (n - 1))`` of the
        sorted values), None when empty."""
        s = self.sorted_view()
        return s[int(0.9 * (len(s) - 1))] if s else None


def _resorts(name):
    base = getattr(VersionedDeque, name)

    def method(self, *args):
        self._sorted = None
        try:
            return base(self, *args)
        finally:
            self._sorted = None  # a read during the change (from an iterable) sorted part of it

    method.__name__ = name
    return method


for _name in (
    "appendleft", "clear", "extend", "extendleft", "insert", "pop", "popleft", "remove",
    "__delitem__", "__setitem__", "__imul__",
):  # fmt: skip
    setattr(SortedDeque, _name, _resorts(_name))
del _name


@functools.lru_cache(maxsize=256)
def _tries_for(q: float, at_least: int) -> int:
    """Tries after which P(all lost) < GIVE_UP_ODDS when each is lost with chance ``q``."""
    n = math.ceil(math.log(GIVE_UP_ODDS) / math.log(q)) if q > 0 else 1
    return max(at_least, min(MAX_TRIES, n))


@functools.lru_cache(maxsize=256)
def _probe_tries_for(q2: float, messages: int) -> int:
    """``_tries_for`` of a probe of ``messages`` messages on a link whose out-and-back try is
    lost with chance ``q2``."""
    per_msg = 1.0 - math.sqrt(max(0.0, 1.0 - q2))
    q = 1.0 - (1.0 - per_msg) ** messages
    n = math.ceil(math.log(GIVE_UP_ODDS) / math.log(q)) if 0 < q < 1 else 1
    return max(COMMAND_TRIES_HEARD, min(MAX_TRIES, n))


def _step_timeout_for(rtt: float | None, floor: float) -> float:
    """``CommandService._step_timeout`` for a round-trip p90 ``rtt`` (None: none measured)."""
    return max(floor, 0.05) if rtt is None else max(floor, 4.0 * rtt)


@functools.lru_cache(maxsize=256)
def _step_budget_for(rtt, q2: float, floor: float, messages: int, link_timeout_s) -> float:
    """``CommandService._lockstep_step_budget_s`` as a function of what it depends on: the
    round-trip p90, the measured chance a try goes unanswered, the step timeout's floor, a
    probe's messages and the link's timeout; computed once per new figure."""
    per_try_s = _step_timeout_for(rtt, floor) + 2.0 * (rtt or 0.0)
    budget_s = max(LINK_TIMEOUT_S, _probe_tries_for(q2, messages) * per_try_s)
    ceiling_s = max(LINK_TIMEOUT_S, float(link_timeout_s))
    return min(budget_s, ceiling_s)


def kept(owner, memo: str, key, compute):
    """``compute()``, kept on ``owner`` as its attribute ``memo`` = (key, value) until ``key``
    differs from the one it was computed under; computed every time when ``key`` is None
    (what the value depends on cannot be told: ``CommandService._figures_key``)."""
    if key is None:
        return compute()
    last = getattr(owner, memo)
    if last[0] == key:
        return last[1]
    value = compute()
    setattr(owner, memo, (key, value))
    return value


class LinkQuality:
    """Tries and answers of this link's requests: the measured chance that a try (out and back)
    goes unanswered, with a Laplace prior so that two lucky tries do not claim a perfect link.
    Slotted: no method can be replaced on an instance, so the two counts are all that the
    figures kept from it depend on (``CommandService._figures_key``)."""

    __slots__ = ("tries", "answered")

    def __init__(self):
        self.tries = 0
        self.answered = 0

    def note(self, tries: int, answered: bool) -> None:
        self.tries += tries
        self.answered += int(answered)

    def unanswered_p(self) -> float:
        return (self.tries - self.answered + 1) / (self.tries + 2)


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


class CommandService:
    """Part of :class:`gcs_ilc.link.pymavlink_link.PymavlinkLink` (state lives there)."""

    # ------------------------------------------------------------------ the link's measure
    @functools.cached_property
    def _quality(self) -> LinkQuality:
        """This link's measure, made at first use (the service is a mixin: no __init__)."""
        return LinkQuality()

    def _heartbeat_loss(self) -> float:
        """The vehicle's heartbeats missing over the last ones heard (1 Hz): the downlink's loss."""
        with self._state_lock:  # what the loss depends on: how many, the first, the last
            times = self._state.heartbeat_times
            n = len(times)
            if n < 5:
                return 0.0
            span = times[-1] - times[0]
        expected = span / HEARTBEAT_PERIOD_S + 1
        return min(0.95, max(0.0, 1.0 - n / expected))

    def _try_failure_p(self) -> float:
        """Chance that one try goes unanswered: what this link's requests measured, and no less
        than the heartbeat loss implies for a message out and its answer back."""
        p_hb = self._heartbeat_loss()
        return min(0.98, max(self._quality.unanswered_p(), 1.0 - (1.0 - p_hb) ** 2))

    def _tries_to_give_up(self, at_least: int = COMMAND_TRIES_HEARD) -> int:
        """Unanswered tries (sent while the vehicle was heard) after which a request has failed
        for a reason other than loss: P(all lost) < GIVE_UP_ODDS on the measured link."""
        return _tries_for(self._try_failure_p(), at_least)  # computed once per loss figure

    #: Messages a clock probe needs through the link: REQUEST_MESSAGE and PING out, the
    #: COMMAND_ACK, the ATTITUDE and the PING reply back (real_stream ``_send_probe``)
    PROBE_MESSAGES = 5

    def _probe_tries_to_give_up(self) -> int:
        """Clock probes unanswered after which the silence is no loss the link measured: each
        needs PROBE_MESSAGES messages through, so at 40 % loss one in 13 is answered (the
        request's 8-31 tries gave up on a link that was still there)."""
        # two messages: out and back; computed once per loss figure
        return _probe_tries_for(self._try_failure_p(), self.PROBE_MESSAGES)

    def _retry_s(self) -> float:
        """Interval between tries: 4 measured round trips (p90), within [0.1, 2] s; MAVLink's
        0.5 s before anything was measured."""
        rtt = self._rtt_p90()
        return COMMAND_RETRY_S if rtt is None else min(RETRY_MAX_S, max(RETRY_MIN_S, 4.0 * rtt))

    def _request_autopilot_version(self):
        """AUTOPILOT_VERSION (it names sitl-mock's ideal vehicle): asked until answered or
        refused, as long as the link's loss can explain the silence (a vehicle misread as
        PX4 on a lossy link would be flown the wrong way)."""
        sends: list[float] = []
        judged: dict = {}  # each try's verdict, once final (_tries_heard)
        with self._subscribe("AUTOPILOT_VERSION", "COMMAND_ACK") as q:
            for attempt in range(MAX_TRIES):
                sends.append(time.monotonic())
                self._send_command(
                    mavlink.MAV_CMD_REQUEST_MESSAGE,
                    min(attempt, 255),
                    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                )
                deadline = time.monotonic() + self._retry_s()
                while (msg := self._get(q, deadline - time.monotonic())) is not None:
                    if msg.get_type() == "AUTOPILOT_VERSION":
                        self._quality.note(len(sends), True)
                        return msg
                    if msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE and msg.result not in (
                        mavlink.MAV_RESULT_ACCEPTED,
                        mavlink.MAV_RESULT_IN_PROGRESS,
                    ):
                        self._quality.note(len(sends), True)
                        return None
                heard = self._tries_heard(sends, judged)
                if len(sends) >= COMMAND_TRIES and heard >= self._tries_to_give_up(COMMAND_TRIES):
                    break
                if self._link_gone():
                    break
        self._quality.note(len(sends), False)
        return None

    # ------------------------------------------------------------------ commands
    def _send_command(self, command, confirmation, *params):
        p = list(params) + [0.0] * (7 - len(params))
        st = self._state
        self._send("command_long", st.system_id, st.component_id, command, confirmation, *p)

    def _command(self, what: str, command: int, *params, done=None) -> None:
        """COMMAND_LONG with retries; VehicleRefused on a failure result. ``done()`` is evidence
        that the command took effect although its ACK was lost (then no retransmit).

        A try sent into an outage proves nothing, so the command is retried every
        ``_retry_s()`` (4 measured round trips) for as long as the vehicle may still come back
        (``link_timeout_s`` of silence). It gives up, with the reason, when more tries went
        unanswered while the vehicle's heartbeats were arriving around them than the measured
        loss explains (``_tries_to_give_up``: at least COMMAND_TRIES_HEARD), or when the link
        is gone."""
        me = self._source[0]
        st = self._state
        first = time.monotonic()
        sends: list[float] = []
        judged: dict = {}  # each try's verdict, once final (_tries_heard)
        with self._subscribe("COMMAND_ACK") as q:
            while True:
                sent = time.monotonic()
                self._send_command(command, min(len(sends), 255), *params)
                sends.append(sent)
                retry_s = self._retry_s()
                deadline = sent + retry_s
                while True:
                    msg = self._get(q, min(0.05, deadline - time.monotonic()))
                    if msg is not None:
                        if (
                            msg.command != command
                            or msg.get_srcComponent() != st.component_id
                            or getattr(msg, "target_system", 0) not in (0, me)
                        ):
                            continue
                        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                            if len(sends) == 1:
                                self._step_rtt_s.append(time.monotonic() - sent)
                            self._quality.note(len(sends), True)
                            return
                        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
                            deadline = time.monotonic() + retry_s
                            continue
                        self._quality.note(len(sends), True)
                        raise VehicleRefused(what, _result_name(msg.result))
                    if done is not None and done():
                        self._quality.note(len(sends), True)
                        return
                    if time.monotonic() >= deadline:
                        break
                heard = self._tries_heard(sends, judged)
                took = time.monotonic() - first
                tries = f"{len(sends)} tries over {took:.1f} s"
                if heard >= self._tries_to_give_up():
                    self._quality.note(len(sends), False)
                    raise LinkError(
                        f"{what}: no COMMAND_ACK from vehicle {st.system_id}/{st.component_id} "
                        f"({tries}; {heard} of them sent while its heartbeats were arriving)"
                    )
                gone = self._link_gone()
                if gone:
                    self._quality.note(len(sends), False)
                    raise LinkError(f"{what}: no COMMAND_ACK ({tries}): {gone}")

    def _set_mode(self, custom_mode: int, what: str):
        """MAV_CMD_DO_SET_MODE in the vehicle's encoding (PX4: main, sub; ArduPilot: number)."""
        p1, p2, p3 = self.profile.set_mode_params(custom_mode, self._armed())
        self._command(what, mavlink.MAV_CMD_DO_SET_MODE, p1, p2, p3)
        self._note_mode(custom_mode)

    def _requested_mode(self, what: str) -> int:
        """Lockstep: the vehicle's custom mode at its last step, from a HEARTBEAT asked for
        (MAV_CMD_REQUEST_MESSAGE, id 0: PX4 and ArduPilot both send one at once,
        docs/autopilots.md "HEARTBEAT on request"), asked again every ``_retry_s()`` until one
        comes, as long as the measured loss explains the silence (LinkError naming ``what``
        after that). Nothing steps the vehicle while it is asked, so the answer is the same in
        every run however long the wall clock took; the 1 Hz heartbeat comes by wall time, so
        how many steps went by before it showed a switch (and whether the switch's own was
        lost) moved with the machine's load. Each request follows a PING (the step's fence,
        :meth:`VehicleClock._send_step_ping`): the vehicle handles the two in order, so only a
        HEARTBEAT read after the PING's reply was sent after it, never one of an earlier step
        still queued behind a slow reader or the answer to an earlier request."""
        st = self._state
        sends: list[float] = []
        judged: dict = {}  # each try's verdict, once final (_tries_heard)
        first_seq = None
        fenced = False  # a reply to one of this call's PINGs read
        with self._subscribe("HEARTBEAT", "PING") as q:
            for attempt in range(MAX_TRIES):
                sent = time.monotonic()
                sends.append(sent)
                seq = self._send_step_ping()
                first_seq = seq if first_seq is None else first_seq
                self._send_command(
                    mavlink.MAV_CMD_REQUEST_MESSAGE,
                    min(attempt, 255),
                    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                )
                deadline = sent + self._retry_s()
                while (msg := self._get(q, deadline - time.monotonic())) is not None:
                    if msg.get_type() == "PING":
                        if msg.target_system == self._source[0] and msg.seq >= first_seq:
                            fenced = True
                    elif fenced and (msg.get_srcSystem(), msg.get_srcComponent()) == (
                        st.system_id,
                        st.component_id,
                    ):
                        self._quality.note(len(sends), True)
                        return int(msg.custom_mode)
                heard = self._tries_heard(sends, judged)
                if len(sends) >= COMMAND_TRIES and heard >= self._tries_to_give_up(COMMAND_TRIES):
                    break
                gone = self._link_gone()
                if gone:
                    raise LinkError(f"{what}: {gone}")
        self._quality.note(len(sends), False)
        raise LinkError(f"{what}: no HEARTBEAT from the vehicle after {len(sends)} requests")

    def _arm(self):
        self._command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, done=self._armed)

    # ------------------------------------------------------------------ lockstep stepping
    def _rtt_p90(self) -> float | None:
        """The 90th percentile of the measured round trips (None before any): kept sorted
        between calls by a :class:`SortedDeque` (the pymavlink link's), sorted here otherwise."""
        rtts = self._step_rtt_s
        if type(rtts) is SortedDeque:
            return rtts.p90()
        if not rtts:
            return None
        rtts = sorted(rtts)
        return rtts[int(0.9 * (len(rtts) - 1))]

    # A premature step timeout only costs a clock probe here (never a doubled step).
    MIN_STEP_TIMEOUT_S = 0.01

    def _step_timeout(self) -> float:
        return _step_timeout_for(self._rtt_p90(), self.MIN_STEP_TIMEOUT_S)

    _budget_memo: tuple = (None, None)  # (_figures_key, _lockstep_step_budget_s) of the last call

    def _figures_key(self):
        """Everything the per-step figures (the step budget, the window's probe timeout and
        size) are computed from, as a key that differs whenever any of it changed: the round
        trips' and the heartbeat times' versions (:class:`VersionedDeque`, so any change made
        to them, whoever made it), the requests' tries and answers, the step timeout's floor,
        a probe's messages and the link's timeout. None when that cannot be told (a method
        they are computed with replaced on the class or the instance, checked at every call,
        the round trips or heartbeat times in another container, another measure): the
        figure is computed then.
        None of them depends on the clock: the heartbeat loss is the times' count, first and
        last, not a window ending now. Only the five methods named above are followed (tests
        replace them); the formulas behind them (``_step_budget_s``, ``_step_budget_for``,
        ``_probe_tries_for``, ``LinkQuality.unanswered_p``, ``SortedDeque.p90``, the stream's
        ``_window_probe_timeout_of_rtt`` and ``_lockstep_window_of_rtt``) replaced after a
        figure was kept are not seen."""
        cls = type(self)
        d = self.__dict__
        if (
            cls._rtt_p90 is not _RTT_P90
            or cls._heartbeat_loss is not _HEARTBEAT_LOSS
            or cls._try_failure_p is not _TRY_FAILURE_P
            or cls._step_timeout is not _STEP_TIMEOUT
            or cls._probe_tries_to_give_up is not _PROBE_TRIES
            or "_rtt_p90" in d
            or "_heartbeat_loss" in d
            or "_try_failure_p" in d
            or "_step_timeout" in d
            or "_probe_tries_to_give_up" in d
        ):
            return None
        rtts = self._step_rtt_s
        beats = self._state.heartbeat_times
        q = self._quality
        if type(rtts) is not SortedDeque or type(beats) is not VersionedDeque:
            return None
        if type(q) is not LinkQuality:
            return None
        return (
            rtts.version,
            beats.version,
            q.tries,
            q.answered,
            self.MIN_STEP_TIMEOUT_S,
            self.PROBE_MESSAGES,
            getattr(self, "link_timeout_s", LINK_TIMEOUT_S),
        )

    def _lockstep_step_budget_s(self) -> float:
        """How long one lockstep step may go unconfirmed before it is given up: as many tries
        as the measured loss needs (``_probe_tries_to_give_up``), each a step timeout plus a clock
        probe's round trip and the resend's, so that only a link worse than the one measured
        runs out of it; no less than LINK_TIMEOUT_S (the fixed budget it replaces, enough on a
        fast link), no more than ``vehicle.link_timeout_s`` (the silence gcs-ilc gives up
        after). At 200 ms of latency one lost setpoint costs 4 round trips, a probe and a
        resend: a second loss went past the fixed 3 s.

        Asked before every lockstep step: kept until what it is computed from changes
        (:meth:`_figures_key`), and computed once per round-trip p90 and loss figure
        (``_step_budget_for``), unless a subclass computes the step timeout or the probe's
        tries its own way."""
        return kept(self, "_budget_memo", self._figures_key(), self._step_budget_s)

    def _step_budget_s(self) -> float:
        """:meth:`_lockstep_step_budget_s` computed."""
        cls = type(self)
        if (
            cls._step_timeout is CommandService._step_timeout
            and cls._probe_tries_to_give_up is CommandService._probe_tries_to_give_up
        ):
            return _step_budget_for(
                self._rtt_p90(),
                self._try_failure_p(),
                self.MIN_STEP_TIMEOUT_S,
                self.PROBE_MESSAGES,
                getattr(self, "link_timeout_s", LINK_TIMEOUT_S),
            )
        rtt = self._rtt_p90() or 0.0
        per_try_s = self._step_timeout() + 2.0 * rtt
        budget_s = max(LINK_TIMEOUT_S, self._probe_tries_to_give_up() * per_try_s)
        ceiling_s = max(LINK_TIMEOUT_S, float(getattr(self, "link_timeout_s", LINK_TIMEOUT_S)))
        return min(budget_s, ceiling_s)

    def _mission_timeout(self) -> float:
        """Per-message timeout of the mission protocol: MAVLink's 0.5 s, shortened to 8 round
        trips (not below 30 ms) once round trips were measured on this link."""
        rtt = self._rtt_p90()
        return MISSION_RETRY_S if rtt is None else min(MISSION_RETRY_S, max(0.03, 8.0 * rtt))

    #: Heartbeat loss from which a link counts as lossy for the mission retry timeout
    LOSSY_HEARTBEAT_LOSS = 0.05
    #: Round trips an unanswered mission message waits on a lossy link (_mission_retry_s)
    LOSSY_RETRY_RTTS = 3.0

    def _mission_retry_s(self) -> float:
        """How long a mission message waits for its answer before it is sent again: the
        mission timeout (8 round trips) on a clean link, where a late answer is a slow reader,
        not a loss; on a lossy one (its heartbeats measured missing) 3 round trips. There a
        third of the exchanges fail at 20 % loss, and each waited 8 round trips for an answer
        that was not coming: about half the upload's and the verify's time. A retry sent too
        early only costs a duplicate, which the vehicle answers again and the upload absorbs
        (within the mission timeout, as before)."""
        t = self._mission_timeout()
        rtt = self._rtt_p90()
        if rtt is None or self._heartbeat_loss() < self.LOSSY_HEARTBEAT_LOSS:
            return t
        return min(t, max(0.02, self.LOSSY_RETRY_RTTS * rtt))

    def _probe_clock(self) -> bool:
        """Ask for the vehicle's current ATTITUDE (does not step it); False if not possible."""
        self._send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_ATTITUDE)
        return True


# the methods the kept figures are computed with (CommandService._figures_key)
_RTT_P90 = CommandService._rtt_p90
_HEARTBEAT_LOSS = CommandService._heartbeat_loss
_TRY_FAILURE_P = CommandService._try_failure_p
_STEP_TIMEOUT = CommandService._step_timeout
_PROBE_TRIES = CommandService._probe_tries_to_give_up
