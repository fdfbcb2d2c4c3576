"""A mission transfer the vehicle dropped without a word, while its heartbeats go on.

The field case (issue 15, the 20 % loss upload cell): the ground sent item 8 again every 3 s for
more than 12 minutes to a vehicle that had dropped the transfer. The retry had grown to 3 s from
the answer times a loaded machine measured, and the restart waited for as many unanswered tries
sent while the vehicle was heard as the loss needs (14-20 at 20 %), judged against the last 64
heartbeats the link keeps: 64 heartbeats hold about 20 tries 3 s apart, so the count could
never be reached. Now the transfer is judged by its progress (a new item asked for or received)
over the time the vehicle was heard, and starts again after ``_stall_s``.

Here the ideal sitl-mock drops a transfer after 0.6 s without our items (``--mission-timeout-s
0.2 --mission-retries 2``, standing for PX4's 5 s), a proxy hides the mission traffic from an
item on until the vehicle dropped the transfer, and hides its MISSION_ACK OPERATION_CANCELLED
(PX4 sends none), so only the silence tells. The link's answer times are those of the field
case (2 s, so a 3 s retry). Nothing is random and no time is asserted: a proxy that saw more
items go into the dropped transfer than the watchdog allows cuts the link, and the old code
ended there with "link lost"."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs_ilc.link import open_link  # noqa: E402
from tests.reliability.test_mission_transfer_faults import _upload_through  # noqa: E402
from tests.reliability.udp_proxy import UdpProxy  # noqa: E402

pytestmark = pytest.mark.sitl

ITEM_INT = mavlink2.MAVLINK_MSG_ID_MISSION_ITEM_INT
ACK = mavlink2.MAVLINK_MSG_ID_MISSION_ACK
MISSION = {
    mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST,
    mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
    mavlink2.MAVLINK_MSG_ID_MISSION_COUNT,
    ACK,
    ITEM_INT,
}
#: Items the ground may send into the dropped transfer before the proxy cuts the link: the
#: watchdog restarts after 2.5 s heard (link timeout 10 s / 4 transfers), before the first
#: 3 s retry; the old code needed 13+ tries (40 s)
STRAY_LIMIT = 4


class _DroppedTransferProxy(UdpProxy):
    """What both proxies below share: the transfer is dropped after ``after_items`` items;
    messages the ground sends into it afterwards are ``stray``, and past STRAY_LIMIT of them
    the link is ``cut`` (nothing passes any more: the vehicle is gone)."""

    def __init__(self, mock_port: int, after_items: int):
        super().__init__(mock_port)
        self.after_items = after_items
        self.stray = 0
        self.cut = False

    def _stray_sent(self) -> None:
        self.stray += 1
        if self.stray > STRAY_LIMIT:
            self.cut = True


class SilentDropProxy(_DroppedTransferProxy):
    """After ``after_items`` MISSION_ITEM_INT went up, no mission message passes either way
    until the vehicle's OPERATION_CANCELLED came down (dropped too); then all passes again.
    Items that reach the vehicle after that, until a MISSION_COUNT goes up, are ``stray``."""

    def __init__(self, mock_port: int, after_items: int):
        super().__init__(mock_port, after_items)
        self.items = 0
        self.state = "open"  # -> "dark" (mission traffic hidden) -> "dropped" -> "open"
        self.start()

    def on_up(self, data):
        if self.cut:
            return None
        msgs = self.messages(data, "up")
        ids = {m.get_msgId() for m in msgs}
        if self.state == "dark" and ids & MISSION:
            return None
        if ITEM_INT in ids:
            self.items += 1
            if self.state == "open" and self.items == self.after_items:
                self.state = "dark"
                return None
            if self.state == "dropped":
                self._stray_sent()
                if self.cut:
                    return None
        if mavlink2.MAVLINK_MSG_ID_MISSION_COUNT in ids and self.state == "dropped":
            self.state = "restarted"
        return data

    def on_down(self, data):
        if self.cut:
            return None
        msgs = self.messages(data, "down")
        if self.state == "dark":
            if any(
                m.get_msgId() == ACK and m.type == mavlink2.MAV_MISSION_OPERATION_CANCELLED
                for m in msgs
            ):
                self.state = "dropped"
                return None
            if any(m.get_msgId() in MISSION for m in msgs):
                return None
        return data


class IgnoredDownloadProxy(_DroppedTransferProxy):
    """After ``after_items`` MISSION_ITEM_INT came down, the vehicle's items are dropped until a
    MISSION_REQUEST_LIST goes up: PX4 drops a download it heard nothing of for 5 s and then
    ignores its requests (docs/autopilots.md). Requests sent meanwhile are ``stray``."""

    def __init__(self, mock_port: int, after_items: int):
        super().__init__(mock_port, after_items)
        self.down_items = 0
        self.ignoring = False
        self.start()

    def on_up(self, data):
        if self.cut:
            return None
        ids = {m.get_msgId() for m in self.messages(data, "up")}
        if self.ignoring:
            if mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST in ids:
                self.ignoring = False
            elif mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_INT in ids:
                self._stray_sent()
                return None
        return data

    def on_down(self, data):
        if self.cut:
            return None
        if any(m.get_msgId() == ITEM_INT for m in self.messages(data, "down")):
            self.down_items += 1
            if self.down_items == self.after_items and self.stray == 0:
                self.ignoring = True
            if self.ignoring:
                return None
        return data


def _transfer_through(make_proxy, n_items: int = 30):
    """Upload ``n_items`` through ``make_proxy(mock_port)`` to the ideal lockstep mock whose
    transfer times out after 0.6 s, then download them: (mock stats, upload stats, proxy, the
    mission held and the one sent, as the vehicle stores them). The link's answer times are the
    field case's, 2 s, so a 3 s retry (1.5 times the slower)."""
    vehicle, _, proxy, stats, held, sent = _upload_through(
        make_proxy,
        n_items,
        mock_args=("--mission-timeout-s", "0.2", "--mission-retries", "2"),
        link_timeout_s=10.0,
        answer_s=2.0,
    )
    return vehicle, stats, proxy, held, sent


def test_an_upload_the_vehicle_dropped_silently_starts_again_from_the_count():
    vehicle, stats, proxy, held, sent = _transfer_through(
        lambda port: SilentDropProxy(port, after_items=9)
    )
    assert vehicle["mission_upload_timeouts"] == 1  # the vehicle dropped the transfer
    assert proxy.state == "restarted" and not proxy.cut, proxy.stray
    assert stats["upload_restarts"] == 1
    assert held == sent


def test_a_download_the_vehicle_ignores_starts_again_from_the_request_list():
    vehicle, stats, proxy, held, sent = _transfer_through(
        lambda port: IgnoredDownloadProxy(port, after_items=9)
    )
    assert not proxy.ignoring and not proxy.cut, proxy.stray
    assert vehicle["mission_downloads_started"] == 2  # the first, and the one started again
    assert held == sent


def test_the_stall_bound_follows_the_loss_and_answers_within_the_link_timeout():
    """The sizing alone (no vehicle): as many tries as the measured loss needs, each the retry
    of an unanswered message, at least MISSION_PATIENCE_S, at most a quarter of the link
    timeout; and only time the vehicle was heard counts towards it."""
    from gcs_ilc.link.mav import MISSION_PATIENCE_S
    from gcs_ilc.link.mission_transfer import TRANSFER_RESTARTS, ProgressWatchdog

    link = open_link(
        "udpout:127.0.0.1:9", transport="upload", lockstep=True, system_id=1, link_timeout_s=120
    )
    for _ in range(99):
        link._quality.note(1, True)  # commands answered at their first try: a clean link
    assert link._tries_to_give_up(5) == 5
    assert link._stall_s() == pytest.approx(MISSION_PATIENCE_S)  # 5 tries of the 0.5 s retry
    link._exchanges.answer_s.extend([2.0] * 60)  # the field case: a 3 s retry
    assert link._transfer_retry_s() == pytest.approx(3.0)
    assert link._stall_s() == pytest.approx(5 * 3.0)
    for _ in range(50):
        link._quality.note(2, False)  # then as many tries went unanswered
    tries = link._tries_to_give_up(5)
    assert tries > 5
    assert link._stall_s() == pytest.approx(120 / (TRANSFER_RESTARTS + 1))  # the ceiling
    link.link_timeout_s = 8.0
    assert link._stall_s() == pytest.approx(MISSION_PATIENCE_S)  # never under the patience

    dog = ProgressWatchdog(0.0)
    assert dog.tick(1.0, heard=True) == pytest.approx(1.0)
    assert dog.tick(5.0, heard=False) == pytest.approx(1.0)  # an outage does not count
    assert dog.tick(5.5, heard=True) == pytest.approx(1.5)
    dog.progress(6.0)
    assert dog.tick(6.5, heard=True) == pytest.approx(0.5)


def test_heard_tries_judged_on_the_kept_heartbeats_stop_counting_at_a_3_s_retry():
    """Why the stall is counted in heard time, not heard tries: a try counts as heard when a
    kept heartbeat (the last 64) came within 1.25 s either side of it, so tries 3 s apart stop
    adding up once they span more than the heartbeats kept. At 20 % heartbeat loss (seeded)
    the count stays near 20 however long the upload goes on: under the 14-20 tries a 20 % loss
    needs (give up at P(all lost) < 1e-6), which is how the field case sent item 8 for good."""
    import random

    link = open_link("udpout:127.0.0.1:9", transport="upload", lockstep=True, system_id=1)
    rng = random.Random(1)
    beats = [float(t) for t in range(1300) if rng.random() >= 0.2]  # 1 Hz, 20 % lost
    tries = [3.0 * k for k in range(1, 400)]
    counts = []
    for t_s in (300, 600, 1200):
        link._state.heartbeat_times.clear()
        link._state.heartbeat_times.extend(b for b in beats if b <= t_s)
        counts.append(link._tries_heard([t for t in tries if t <= t_s]))
    assert max(counts) <= 27  # 64 heartbeats span at most 80 s here: 27 tries 3 s apart
    assert counts[-1] <= counts[0] + 2  # no growth from 5 to 20 minutes


def test_heard_tries_judged_once_each_keep_counting_past_the_kept_heartbeats():
    """A command's tries are judged once each, when a heartbeat past their window has come
    (``_tries_heard`` with the request's ``judged``): on the same seeded link as above, where
    the count without it stays near 20, a request judged at every retry counts every heard try
    of 20 minutes, so a command at 40 % loss gives up after the 31 tries it needs instead of
    going on to MAX_TRIES; each try's verdict is the one its own heartbeats give."""
    import random

    link = open_link("udpout:127.0.0.1:9", transport="upload", lockstep=True, system_id=1)
    rng = random.Random(1)
    beats = [float(t) for t in range(1300) if rng.random() >= 0.2]  # 1 Hz, 20 % lost
    tries = [3.0 * k for k in range(1, 400)]
    judged: dict = {}
    alone = {}  # each try judged on the heartbeats around it only
    counts = []
    for k, t_s in enumerate(tries):
        link._state.heartbeat_times.clear()
        link._state.heartbeat_times.extend(b for b in beats if b <= t_s + 2.0)
        counts.append(link._tries_heard(tries[: k + 1], judged))
        alone[t_s] = link._heard_around(t_s)
    assert all(a <= b for a, b in zip(counts, counts[1:], strict=False))
    assert counts[99] > 60 and counts[-1] > 250  # of 100 and 399 tries, each heard p >= 0.64
    assert counts[-1] == sum(alone.values()) == sum(judged.values())
    assert judged == {t: alone[t] for t in judged}
