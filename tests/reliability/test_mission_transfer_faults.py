"""A mission upload through a link that drops out in the middle of the transfer.

A UDP proxy between gcs-ilc and the ideal sitl-mock lets the first items of an upload through,
then drops everything both ways for longer than the vehicle keeps a transfer it hears nothing
of (the mock: 0.5 s x 6 = 3 s; PX4 5 s, ArduPilot 8 s: docs/autopilots.md, "Mission transfer on
a bad link"). The vehicle drops the transfer; once it is heard again gcs-ilc starts the upload
again from MISSION_COUNT, and the mission the vehicle holds is the one sent, item by item."""

from __future__ import annotations

import os
import random
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs_ilc.link import open_link  # noqa: E402
from gcs_ilc.link.mission_transfer import (  # noqa: E402
    ANSWER_SPREADS,
    MIN_TRANSFER_RETRY_S,
    VEHICLE_REQUEST_RETRY_S,
)
from tests.reliability.udp_proxy import UdpProxy  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402

pytestmark = pytest.mark.sitl

ITEM_INT = mavlink2.MAVLINK_MSG_ID_MISSION_ITEM_INT


class OutageAfterItems(UdpProxy):
    """gcs-ilc <-> proxy <-> sitl-mock; once ``after_items`` MISSION_ITEM_INT went up, nothing
    gcs-ilc sends reaches the vehicle for ``outage_s`` (``dropped`` counts what was lost). The
    item that starts the outage is lost with it unless ``LAST_ITEM_PASSES``; the downlink is
    the subclass's."""

    LAST_ITEM_PASSES = False

    def __init__(self, mock_port: int, after_items: int, outage_s: float):
        super().__init__(mock_port)
        self.after_items, self.outage_s = after_items, outage_s
        self.items = 0
        self.dark_until: float | None = None
        self.dropped = 0

    def _dark(self) -> bool:
        return self.dark_until is not None and time.monotonic() < self.dark_until

    def on_up(self, data):
        if self._dark():
            self.dropped += 1
            return None
        for m in self.messages(data, "up"):
            if m.get_msgId() == ITEM_INT:
                self.items += 1
                if self.items == self.after_items and self.dark_until is None:
                    self.dark_until = time.monotonic() + self.outage_s
        return data if self.LAST_ITEM_PASSES or not self._dark() else None


class BlackoutProxy(OutageAfterItems):
    """An outage of both directions: the downlink is dark as long as the uplink."""

    def __init__(self, mock_port: int, after_items: int, blackout_s: float):
        super().__init__(mock_port, after_items, blackout_s)
        self.start()

    def on_down(self, data):
        if self._dark():
            self.dropped += 1
            return None
        return data


def test_an_outage_mid_upload_starts_the_transfer_again():
    vehicle, _, proxy, stats, held, sent = _upload_through(
        lambda port: BlackoutProxy(port, after_items=20, blackout_s=4.0), 60
    )
    assert proxy.dropped > 0 and proxy.items > 20  # the blackout came mid-transfer
    assert vehicle["mission_upload_timeouts"] == 1  # and the vehicle dropped that transfer
    assert stats["upload_restarts"] >= 1
    assert held == sent


MISSION_DOWN = {
    mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST,
    mavlink2.MAVLINK_MSG_ID_MISSION_ACK,
    mavlink2.MAVLINK_MSG_ID_MISSION_COUNT,
    ITEM_INT,
}


class SlowMissionProxy(UdpProxy):
    """The vehicle's mission answers reach gcs-ilc ``delay_s`` late (a slow radio: the rest of
    the traffic, heartbeats and command ACKs, passes at once, so nothing else measures it)."""

    def __init__(self, mock_port: int, delay_s: float):
        super().__init__(mock_port)
        self.delay_s = delay_s
        self.start()

    def on_down(self, data):
        if any(m.get_msgId() in MISSION_DOWN for m in self.messages(data, "down")):
            threading.Timer(self.delay_s, self._late, [data]).start()
            return None
        return data

    def _late(self, data):
        if not self.stop.is_set():
            try:
                self.to_gcs(data)
            except OSError:  # closed meanwhile
                pass


class LossyMissionProxy(UdpProxy):
    """Drops ``loss`` of the mission messages each way (seeded); the rest passes, so the
    vehicle's heartbeats do not show the loss."""

    def __init__(self, mock_port: int, loss: float, seed: int):
        super().__init__(mock_port)
        self.loss = loss
        self.rng = {"up": random.Random(seed), "down": random.Random(seed + 1)}
        self.dropped = 0
        self.start()

    def _drop(self, data, direction) -> bool:
        msgs = self.messages(data, direction)
        if any(m.get_msgId() in MISSION_DOWN for m in msgs):
            if self.rng[direction].random() < self.loss:
                self.dropped += 1
                return True
        return False

    def on_up(self, data):
        return None if self._drop(data, "up") else data

    def on_down(self, data):
        return None if self._drop(data, "down") else data


def _upload_through(
    make_proxy,
    n_items: int,
    step_rtt_s: float | None = None,
    uploads: int = 1,
    *,
    mock_args: tuple = (),
    link_timeout_s: float = 30.0,
    answer_s: float | None = None,
    autopilot: str = "ideal",
    make_items=None,
    before_upload=None,
):
    """Upload ``uploads`` missions of ``n_items`` through ``make_proxy(mock_port)`` to the
    lockstep mock of ``autopilot`` (``mock_args`` added to its command line), each downloaded
    back (over a stream link for px4 / ardupilot, whose upload transport needs a player; the
    mission transfer is the same): (the mock's
    stats, the link, the proxy, the last upload's stats, the mission the vehicle held and the
    one sent, both as the vehicle stores them). ``step_rtt_s`` / ``answer_s``: step round
    trips / mission answer times the link has measured before its first upload; ``make_items(k,
    n_items)``: the k-th mission's items (default: the upload transport's CONDITION_YAW items,
    which PX4 refuses); ``before_upload(link)``: called once connected."""
    with start_mock(
        "--lockstep", "--autopilot", autopilot, *mock_args, trace=False, ready_timeout_s=60
    ) as mock:
        proxy = make_proxy(mock.port)
        link = open_link(
            f"udpout:127.0.0.1:{proxy.port}",
            transport="upload" if autopilot == "ideal" else "stream",
            lockstep=True,
            system_id=1,
            link_timeout_s=link_timeout_s,
        )
        try:
            link.connect(timeout_s=20)
            if step_rtt_s is not None:
                # as a rest on a loaded machine measures it: the vehicle steps and reports
                link._step_rtt_s.extend([step_rtt_s] * 50)
            if answer_s is not None:
                link._exchanges.answer_s.extend([answer_s] * 60)
            if before_upload is not None:
                before_upload(link)
            for k in range(uploads):  # trial after trial, each a new mission
                if make_items is None:
                    items = link._items(k + 10 + 20 * np.sin(np.arange(n_items) * 2 * np.pi / 40))
                else:
                    items = make_items(k, n_items)
                stats = link.upload_mission(items)
                held = link.download_mission()
        finally:
            link.close()
            proxy.close()
        vehicle = mock.stop()
    stored = [link._as_stored(i) for i in held], [link._as_stored(i) for i in items]
    return vehicle, link, proxy, stats, *stored


def test_answers_slower_than_the_mission_timeout_are_waited_for():
    """The vehicle's mission answers 0.6 s late, longer than MAVLink's 0.5 s mission timeout
    (the retry before any answer is measured). An exchange sent twice is answered twice, and
    the second answer shows that the first answered the first send: the slow answer is
    measured, and from then on nothing is sent twice (the old code sent every item twice and
    answered each duplicate request again: 6+ re-sent of 6). How many go twice before that is
    the machine's: a duplicate is taken as one only when it came as long after the first answer
    as our two sends were apart, within a quarter of a vehicle retry (62 ms), and a loaded
    machine can shift it by more (at a 1-min load of 8-12 beside a busy core: 28 of 29 within
    25 ms, one off by 94 ms; that exchange went twice and the next one was measured)."""
    sends: list[tuple] = []  # (what was sent, whether a slow answer was measured by then)

    def record_sends(link):
        send = link._send

        def recording(name, *args):
            if name in ("mission_count", "mission_item_int"):
                measured = max(link._exchanges.answer_s, default=0.0) >= 0.6
                sends.append(((name, args[2] if name == "mission_item_int" else None), measured))
            send(name, *args)

        link._send = recording

    _, link, _, stats, held, want = _upload_through(
        lambda port: SlowMissionProxy(port, 0.6), 6, before_upload=record_sends
    )
    assert held == want
    measured_at = [i for i, (_, measured) in enumerate(sends) if measured]
    assert measured_at, sends  # a slow answer was measured within the 6 items
    after = [what for what, _ in sends[measured_at[0] :]]
    assert len(after) == len(set(after)), sends  # and from then on nothing was sent twice
    assert stats["upload_retry_s"] > 0.6


def test_a_lossy_transfer_retries_on_its_answer_times_not_the_step_round_trip():
    """20 % of the mission messages lost (seeded), heartbeats intact, and a lockstep step round
    trip of 200 ms measured (a loaded machine: the vehicle steps and reports). The vehicle
    answers a mission message in about a millisecond here, so the lost exchanges are sent
    again after the answers' own spread, not after the old 8 step round trips (0.5 s, the most):
    at 20 % loss a third of the exchanges fail and waited that out."""
    vehicle, link, proxy, stats, held, want = _upload_through(
        lambda port: LossyMissionProxy(port, 0.2, seed=3), 40, step_rtt_s=0.2, uploads=2
    )
    assert held == want
    assert proxy.dropped > 10 and stats["upload_resent"] > 5  # the loss hit the transfer
    assert link._exchanges.resent_share() >= 0.05  # and the transfer measured it
    # sized from the answers, not the step round trip (old: 0.5 s): the median answer plus
    # ANSWER_SPREADS spreads to the 90th percentile, whatever the load made the answers take
    answers = sorted(link._exchanges.answer_s)
    p50, p90 = answers[len(answers) // 2], answers[int(0.9 * (len(answers) - 1))]
    from_answers = max(MIN_TRANSFER_RETRY_S, p50 + ANSWER_SPREADS * (p90 - p50))
    assert link._transfer_retry_s() == pytest.approx(from_answers, rel=1e-12)
    assert link._mission_retry_s() == pytest.approx(0.5)  # what the step round trip gives
    # the vehicle's own re-requests (every 0.5 s here) are not measured as answers: measured,
    # they made the 90th percentile 0.5 s, the retry 1.5 s, longer than the 3 s the vehicle
    # keeps a transfer allows, and transfers were dropped and started again (an upload 89 s)
    assert p90 < VEHICLE_REQUEST_RETRY_S, answers[-30:]
    assert vehicle.get("mission_upload_timeouts", 0) == 0 and stats["upload_restarts"] == 0
    if p90 < 0.02:  # answers in milliseconds, as on a machine not overloaded
        assert stats["upload_retry_s"] < 0.1, stats


def test_the_retry_follows_the_answers_measured():
    """The sizing alone (no vehicle): before any exchange, the mission retry but no less than
    1.5 round trips; on a clean link no sooner than 1.5 times the slower answers; once 1 in 20
    exchanges needed a resend, the answers' median plus 3 spreads to their 90th percentile, the
    same for as many unanswered tries in a row as the measured loss explains (odds above 1e-3),
    doubled per try past them up to the clean rule."""
    link = open_link("udpout:127.0.0.1:9", transport="upload", lockstep=True, system_id=1)
    link._step_rtt_s.extend([0.4] * 20)  # 200 ms each way
    assert link._mission_retry_s() == 0.5  # MAVLink's mission timeout: shorter than an answer
    assert link._transfer_retry_s() == pytest.approx(0.6)
    ex = link._exchanges
    for k in range(30):
        ex.answered(k, [0.0], 0.45 + 0.001 * (k % 10))
    assert link._transfer_retry_s() == pytest.approx(1.5 * 0.458)
    link._step_rtt_s.clear()
    link._step_rtt_s.extend([0.05] * 20)  # a loaded machine's lockstep steps
    ex.answer_s.clear()
    ex.resent.clear()
    for k in range(30):
        ex.answered(k, [0.0], 0.001 + 0.0001 * (k % 10))
    assert link._transfer_retry_s() == pytest.approx(0.4)  # clean: 8 step round trips, as before
    for k in range(3):
        ex.answered(k, [0.0, 0.4], 0.5)  # three resends in 33 exchanges: a lossy link
    retry_s = link._transfer_retry_s()
    assert retry_s == pytest.approx(MIN_TRANSFER_RETRY_S)  # the floor: 1.5 + 3 x 0.4 ms is less
    # 3 of 33 exchanges resent: 2 failures in a row are 1 in 121, 3 are 1 in 1331
    assert link._transfer_retry_s(1) == link._transfer_retry_s(2) == retry_s
    assert link._transfer_retry_s(3) == pytest.approx(2 * retry_s)
    assert link._transfer_retry_s(10) == pytest.approx(0.4)  # an outage: back to the clean rule


# ------------------------------------------------------------------ one-way uplink outage
OUTAGE_S = 6.0


class UplinkOutageProxy(OutageAfterItems):
    """After ``after_items`` MISSION_ITEM_INT went up (that one too), nothing the ground sends
    reaches the vehicle for OUTAGE_S; the vehicle's traffic reaches the ground all along."""

    LAST_ITEM_PASSES = True

    def __init__(self, mock_port: int, after_items: int):
        super().__init__(mock_port, after_items, OUTAGE_S)
        self.errors_down = 0
        self.start()

    def on_down(self, data):
        for m in self.messages(data, "down"):
            if m.get_type() == "MISSION_ACK" and m.type == mavlink2.MAV_MISSION_ERROR:
                self.errors_down += 1
        return data


def waypoints(frame: int, param2: float):
    """``make_items`` for ``_upload_through``: NAV_WAYPOINT items as the autopilot stores them
    (PX4: GLOBAL_RELATIVE_ALT_INT and its acceptance radius; ArduPilot: GLOBAL_RELATIVE_ALT,
    no radius)."""

    def make(k: int, n: int) -> list[tuple]:
        return [
            (1, 1, j, frame, 16, int(j == 0), 1, 0.0, param2, 0.0, 0.0,
             473977420 + 37 * j + k, 85455940 - 23 * j, float(10 + j % 20), 0)
            for j in range(n)
        ]  # fmt: skip

    return make


ITEMS = {"px4": waypoints(6, 1.0), "ardupilot": waypoints(3, 0.0)}


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_one_way_uplink_outage_mid_upload(autopilot):
    """A one-way outage of the uplink (ground to vehicle) for 6 s in the middle of a mission upload,
    against the px4 and ardupilot personalities of a real sitl-mock process.

    The vehicle's item requests still reach the ground, so the ground hears the vehicle asking for
    the same item all along. PX4 asks again every 250 ms and drops the upload once it heard nothing
    for 5 s, silently (no MISSION_ACK); the item that reaches it after the outage is answered with
    MISSION_ACK ERROR ("IGN MISSION_ITEM: No transfer"). ArduPilot asks again every 1 s and drops an
    upload only after 8 s without an item, so it takes the next item and goes on
    (docs/autopilots.md, "Mission transfer on a bad link"). Either way the mission the vehicle holds
    in the end is the one sent, item by item.

    ff506ff took PX4's ERROR for a refusal (VehicleRefused: MAV_MISSION_ERROR): it judged the
    silence from the vehicle's last request, and the vehicle had asked until 1 s before."""
    vehicle, _, proxy, stats, held, sent = _upload_through(
        lambda port: UplinkOutageProxy(port, after_items=20),
        40,
        autopilot=autopilot,
        make_items=ITEMS[autopilot],
    )
    assert proxy.dropped > 0 and proxy.items > 20  # the outage came mid-transfer
    assert len(held) == len(sent)
    # ArduPilot keeps its home position as item 0, whatever was uploaded there
    first = 1 if autopilot == "ardupilot" else 0
    assert held[first:] == sent[first:]
    if autopilot == "px4":
        # PX4 dropped the upload after 5 s without a word, answered the next item with ERROR,
        # and the ground started the transfer again
        assert vehicle["mission_upload_timeouts"] == 1
        assert proxy.errors_down >= 1
        assert stats["upload_restarts"] == 1
    else:
        # ArduPilot keeps an upload 8 s: it asked again and took the next item after the outage
        assert vehicle.get("mission_upload_timeouts", 0) == 0
        assert vehicle["mission_request_retries"] >= 4
        assert stats["upload_restarts"] == 0


class LostFinalAckProxy(UdpProxy):
    """The vehicle's first MISSION_ACK ACCEPTED (the end of the upload) does not reach the
    ground; the vehicle's answers to what the ground sends after it are counted."""

    def __init__(self, mock_port: int):
        super().__init__(mock_port)
        self.acks_dropped = 0
        self.after = []  # MISSION_ACK results that reached the ground after the lost one
        self.start()

    def on_down(self, data):
        for m in self.messages(data, "down"):
            if m.get_type() == "MISSION_ACK":
                if self.acks_dropped == 0 and m.type == mavlink2.MAV_MISSION_ACCEPTED:
                    self.acks_dropped = 1
                    return None
                if self.acks_dropped:
                    self.after.append(m.type)
        return data


def test_ardupilot_answers_the_last_item_again_with_error_after_a_lost_final_ack():
    """ArduPilot took the last item and its ACCEPTED was lost: the ground sends the last item
    again, and ArduPilot, no longer receiving, answers MISSION_ACK ERROR (GCS_Common.cpp
    ``GCS_MAVLINK::handle_mission_item``, ``!prot->receiving``). That is the finished upload,
    not a refusal: the upload ends, and the download shows the mission the vehicle holds.
    ff506ff raised VehicleRefused (MAV_MISSION_ERROR) here."""
    vehicle, _, proxy, stats, held, sent = _upload_through(
        LostFinalAckProxy, 12, autopilot="ardupilot", make_items=ITEMS["ardupilot"]
    )
    assert proxy.acks_dropped == 1 and mavlink2.MAV_MISSION_ERROR in proxy.after
    assert vehicle["mission_uploads_completed"] == 1 and stats["upload_restarts"] == 0
    assert stats["upload_ack_inferred"] is True
    assert held[1:] == sent[1:]
