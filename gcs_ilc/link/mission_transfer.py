"""MAVLink mission protocol: upload and download of mission items, verification."""

from __future__ import annotations

import math
import time

import numpy as np

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link.mav import (
    MISSION_PATIENCE_S,
    MISSION_TRIES,
    mavlink,
)

#: PX4 drops a mission transfer it heard nothing of for this long and answers the next item
#: with MISSION_ACK ERROR (mavlink_mission.h MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT)
PX4_MISSION_PROTOCOL_TIMEOUT_S = 5.0
#: New transfers (from MISSION_COUNT) in a row that the vehicle did not answer, before giving up
TRANSFER_RESTARTS = 3


def _mission_result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


def item_tuple(m, system_id: int, component_id: int) -> tuple:
    """A downloaded MISSION_ITEM_INT (pymavlink or MAVSDK's) as the argument tuple of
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

    def upload_mission(self, items, target_component: int | None = None) -> dict:
        """MISSION_COUNT, answer each MISSION_REQUEST_INT, until MISSION_ACK. Returns stats.
        ``target_component``: another component than the autopilot's (a companion's).

        A vehicle drops a transfer it has heard nothing of for a while (PX4: 5 s, then a
        MISSION_ACK ERROR to the next item; ArduPilot: 8 s, MISSION_ACK OPERATION_CANCELLED;
        docs/autopilots.md, "Mission transfer on a bad link"): an outage mid-upload is ridden
        through by starting the transfer again from MISSION_COUNT once the vehicle is back, at
        most TRANSFER_RESTARTS times in a row that the vehicle did not answer. ArduPilot answers a
        duplicated item with MISSION_ACK INVALID_SEQUENCE and goes on: not a refusal."""
        st = self._state
        comp = st.component_id if target_component is None else target_component
        n = len(items)
        t_start = time.monotonic()
        resent = restarts = stale_restarts = 0
        count_msg = ("mission_count", st.system_id, comp, n, mavlink.MAV_MISSION_TYPE_MISSION, 0)
        with self._subscribe("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK") as q:

            def restart(why: str):
                nonlocal restarts, stale_restarts, last_sent, tries_at, quiet_since
                nonlocal item_sent_at, restarted_at
                if stale_restarts >= TRANSFER_RESTARTS:
                    raise LinkError(
                        f"mission upload: {why}, and {stale_restarts} new transfers in a row got "
                        "no answer"
                    )
                restarts += 1
                stale_restarts += 1
                item_sent_at = {}  # the vehicle asks from item 0 again: answer at once
                last_sent = count_msg
                self._send(*last_sent)
                tries_at = [time.monotonic()]
                quiet_since = restarted_at = time.monotonic()

            last_sent = count_msg
            self._send(*last_sent)
            tries_at = [time.monotonic()]  # sends of what is now awaiting an answer
            quiet_since = time.monotonic()  # the vehicle's last answer in this transfer
            restarted_at = -math.inf
            requested: set[int] = set()
            item_sent_at: dict[int, float] = {}
            absorbed = 0
            while True:
                msg = self._get(q, self._mission_retry_s())
                if msg is None:
                    # as for commands: only tries sent while the vehicle was heard count, and
                    # as many as the measured loss needs; an outage waits for the link timeout
                    heard = self._tries_heard(tries_at)
                    what = f"item {max(requested) + 1}" if requested else "MISSION_COUNT"
                    gone = self._link_gone()
                    if gone:
                        raise LinkError(f"mission upload: no answer after {what}: {gone}")
                    if (
                        heard >= self._tries_to_give_up(MISSION_TRIES)
                        and time.monotonic() - quiet_since >= MISSION_PATIENCE_S
                    ):
                        # heard but not answered: the vehicle dropped the transfer
                        restart(
                            f"vehicle silent after {what} ({len(tries_at)} tries, {heard} of "
                            "them while its heartbeats were arriving)"
                        )
                        continue
                    self._send(*last_sent)
                    tries_at.append(time.monotonic())
                    resent += 1
                    continue
                if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
                    continue
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == mavlink.MAV_MISSION_ACCEPTED and len(requested) == n:
                        break
                    if msg.type in (
                        mavlink.MAV_MISSION_ACCEPTED,  # an ACK for an older transfer
                        mavlink.MAV_MISSION_INVALID_SEQUENCE,  # a duplicated item (ArduPilot)
                    ):
                        continue
                    now = time.monotonic()
                    silent_s = now - quiet_since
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
                now = quiet_since = time.monotonic()
                if now - item_sent_at.get(seq, -math.inf) < self._mission_timeout():
                    # the answer to a request we re-sent into a slow link: the item is already
                    # on its way. Sending it again would double every later request and item
                    # (the vehicle answers each duplicate with a request), a storm that grows
                    # with every timeout.
                    absorbed += 1
                    continue
                stale_restarts = 0  # the vehicle is in the transfer and asking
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
        }

    def download_mission(self, target_component: int | None = None) -> list:
        """MISSION_REQUEST_LIST, then each MISSION_REQUEST_INT; returns the items as tuples in
        the order of :meth:`_items`."""
        st = self._state
        comp = st.component_id if target_component is None else target_component
        with self._subscribe("MISSION_COUNT", "MISSION_ITEM_INT") as q:

            def ask(request, accept):
                """Sent again every mission timeout; given up as an upload message is: after
                as many unanswered tries sent while the vehicle was heard as the measured loss
                needs (and MISSION_PATIENCE_S), or once the link is gone (an outage waits)."""
                start, sends = time.monotonic(), []
                while True:
                    sends.append(time.monotonic())
                    self._send(*request)
                    deadline = time.monotonic() + self._mission_retry_s()
                    while (m := self._get(q, deadline - time.monotonic())) is not None:
                        if accept(m):
                            return m
                    gone = self._link_gone()
                    if gone:
                        raise LinkError(f"mission download: no answer to {request[0]}: {gone}")
                    heard = self._tries_heard(sends)
                    if (
                        heard >= self._tries_to_give_up(MISSION_TRIES)
                        and time.monotonic() - start >= MISSION_PATIENCE_S
                    ):
                        raise LinkError(
                            f"mission download: no answer to {request[0]} after {len(sends)} "
                            f"tries ({heard} of them while its heartbeats were arriving)"
                        )

            mt = mavlink.MAV_MISSION_TYPE_MISSION
            count = ask(
                ("mission_request_list", st.system_id, comp, mt),
                lambda m: m.get_type() == "MISSION_COUNT" and getattr(m, "mission_type", 0) == mt,
            ).count
            items = []
            for seq in range(count):
                m = ask(
                    ("mission_request_int", st.system_id, comp, seq, mt),
                    lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s,
                )
                items.append(item_tuple(m, st.system_id, comp))
            self._send("mission_ack", st.system_id, comp, mavlink.MAV_MISSION_ACCEPTED, mt, 0)
        return items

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
        if self.verify == "never" or (self.verify == "changed" and want == self._verified_items):
            stats["verify_s"] = 0.0
            return
        t = time.monotonic()
        got = [self._as_stored(i) for i in self.download_mission()]
        stats["verify_s"] = time.monotonic() - t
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
