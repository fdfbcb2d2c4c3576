"""What the ideal vehicle (``vehicle.py``) and the px4 / ardupilot personalities
(``autopilot.py``) do alike for a ground station: the 1 Hz heartbeat and the one a mode switch
asks for, message dispatch, the mission upload with its wall-clock retries, the mission
download, clear and the parameter reads. Each vehicle keeps its own flight, telemetry, commands
and mission items (``parse_item`` / ``format_item``).

No sockets here: every outgoing message goes through the ``send`` callable.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from .config import MockConfig


@dataclass
class MissionUpload:
    """A mission upload in progress: the item asked for next and when (wall clock), and when
    the vehicle last heard the ground station in it (the clock its timeout runs on)."""

    peer: tuple[int, int]
    count: int
    items: list
    next_seq: int
    last_request_wall: float
    retries: int = 0
    last_heard_wall: float | None = None

    def __post_init__(self):
        if self.last_heard_wall is None:
            self.last_heard_wall = self.last_request_wall


@dataclass(frozen=True)
class UploadRules:
    """How a vehicle's mission upload meets silence, repeated items and items after it ended
    (docs/autopilots.md, "Mission transfer on a bad link", where each rule is cited)."""

    #: the item request is sent again this long after the last one (None: --mission-timeout-s)
    request_every_s: float | None
    #: the upload is dropped after this long without hearing the ground station (None: after
    #: --mission-retries requests in a row went unanswered)
    drop_after_s: float | None
    #: what resets that clock: "any" message of the transfer (PX4 ``_time_last_recv``: the
    #: count again, or an item of any seq) or only an "item" taken (ArduPilot
    #: ``timelast_receive_ms``)
    heard_on: str
    #: the MISSION_ACK sent when the upload is dropped (None: none, back to idle silently)
    drop_ack: int | None
    #: an item other than the one asked for: "ask_again" (the request again at once),
    #: "ignore", or "invalid_sequence" (MISSION_ACK INVALID_SEQUENCE, no request)
    other_item: str
    #: an item when no upload runs: "ignore" (but the last item of a finished upload gets
    #: ACCEPTED again), "error" (MISSION_ACK ERROR), or "error_unless_next" (ERROR, but
    #: ACCEPTED for the item before the one the last upload expected next)
    late_item: str
    #: a MISSION_COUNT from the same ground station while its upload runs: "restart" the
    #: upload, or "busy_after_first" (PX4 handle_mission_count: before item 0 came, ask for it
    #: again; later MISSION_ACK ERROR, and the old upload goes on)
    count_during_upload: str = "restart"


UPLOAD_RULES = {
    "ideal": UploadRules(
        None, None, "item", mavlink.MAV_MISSION_OPERATION_CANCELLED, "ask_again", "ignore"
    ),
    # mavlink_mission.cpp MavlinkMissionManager::send, handle_mission_item_both;
    # mavlink_mission.h MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT, ..._PROTOCOL_TIMEOUT_DEFAULT
    "px4": UploadRules(0.25, 5.0, "any", None, "ignore", "error_unless_next", "busy_after_first"),
    # MissionItemProtocol.cpp update, handle_mission_item; MissionItemProtocol.h
    # upload_timeout_ms; GCS_Common.cpp GCS_MAVLINK::handle_mission_item (!prot->receiving)
    "ardupilot": UploadRules(
        1.0, 8.0, "item", mavlink.MAV_MISSION_OPERATION_CANCELLED, "invalid_sequence", "error"
    ),
}


class MavlinkPeer:
    """The ground-station side both mock vehicles share; subclasses send the heartbeat
    (:meth:`_send_heartbeat`), fill ``_handlers`` and parse and format mission items."""

    #: message types answered whatever their target_system / target_component say
    untargeted: tuple[str, ...] = ("PING",)

    def __init__(
        self,
        config: MockConfig,
        send: Callable[[object], None],
        now: float,
        trace: Callable[[int, int, float, float, float], None] | None = None,
    ):
        self.cfg = config
        self.send = send
        self.trace = trace
        self.mav = mavlink.MAVLink(
            None, srcSystem=config.system_id, srcComponent=config.component_id
        )
        self.stats: Counter = Counter()
        self.mission: list = []
        self.mission_current = 0
        self._upload: MissionUpload | None = None
        self.upload_rules = UPLOAD_RULES.get(config.autopilot, UPLOAD_RULES["ideal"])
        self._expected_after_upload: int | None = None  # PX4 _transfer_seq once idle again
        self._early_setpoints: dict[int, object] = {}  # lockstep: step ms -> setpoint for it
        self._next_heartbeat = now
        self._heartbeat_due = False
        self._handlers: dict = {}

    # ------------------------------------------------------------------ heartbeat
    def _send_heartbeat(self) -> None:
        raise NotImplementedError

    def announce(self) -> None:
        """Heartbeat now (a new client appeared)."""
        self._send_heartbeat()

    def _send_due_heartbeat(self) -> None:
        """The heartbeat a mode change or disarm asked for, now rather than at the next
        :meth:`tick`. Lockstep: the ground closes a step by a PING answered after the step's
        reports; the heartbeat of a switch made in the step is one of them. Sent at ``tick``,
        it went before the PING's answer when the PING came in a later read than the step's
        TIMESYNC and after it when both came in one, so a takeoff's wait for Hold took one
        step more or less depending on the ground's timing (5100 against 5000 ms)."""
        if self._heartbeat_due:
            self._heartbeat_due = False
            self._send_heartbeat()

    def _heartbeat_on_time(self, now: float) -> None:
        """The 1 Hz heartbeat when due, or the one a switch asked for; a switch's heartbeat
        does not shift the 1 Hz."""
        if now >= self._next_heartbeat or self._heartbeat_due:
            self._heartbeat_due = False
            self._send_heartbeat()
            if now >= self._next_heartbeat:
                self._next_heartbeat = max(self._next_heartbeat + 1.0, now + 0.5)

    def _request_every_s(self) -> float:
        r = self.upload_rules.request_every_s
        return self.cfg.mission_timeout_s if r is None else r

    def _retry_mission_request(self, now: float) -> None:
        """An upload whose item request went unanswered: ask again every ``_request_every_s``;
        drop it after ``mission_retries`` of them (the ideal vehicle) or once the ground
        station was not heard for ``drop_after_s`` (PX4, ArduPilot)."""
        up = self._upload
        if up is None:
            return
        rules = self.upload_rules
        if rules.drop_after_s is not None and now - up.last_heard_wall > rules.drop_after_s:
            self._drop_upload(up)
        elif now - up.last_request_wall > self._request_every_s():
            if rules.drop_after_s is None and up.retries >= self.cfg.mission_retries:
                self._drop_upload(up)
            else:
                up.retries += 1
                self.stats["mission_request_retries"] += 1
                self._request_item(up, now)

    def _drop_upload(self, up: MissionUpload) -> None:
        self.stats["mission_upload_timeouts"] += 1
        self._upload = None
        self._expected_after_upload = up.next_seq
        if self.upload_rules.drop_ack is not None:
            self._mission_ack(up.peer, self.upload_rules.drop_ack)

    def tick(self, now: float) -> None:
        """Wall-clock duties: heartbeat, mission-protocol retries."""
        self._heartbeat_on_time(now)
        self._retry_mission_request(now)

    def next_wall_deadline(self) -> float:
        """The earliest wall time at which :meth:`tick` has something to do."""
        t = -math.inf if self._heartbeat_due else self._next_heartbeat
        up = self._upload
        if up is not None:
            t = min(t, up.last_request_wall + self._request_every_s() + 1e-3)
            if self.upload_rules.drop_after_s is not None:
                t = min(t, up.last_heard_wall + self.upload_rules.drop_after_s + 1e-3)
        return t

    # ------------------------------------------------------------------ dispatch
    def handle(self, msg, now: float) -> None:
        """One decoded message from the ground station."""
        name = msg.get_type()
        handler = self._handlers.get(name)
        if handler is None:
            self.stats["rx_ignored_types"] += 1
            return
        if name not in self.untargeted and (
            getattr(msg, "target_system", 0) not in (0, self.cfg.system_id)
            or getattr(msg, "target_component", 0) not in (0, self.cfg.component_id)
        ):
            self.stats["rx_not_for_us"] += 1  # e.g. MAVSDK asking for a camera component
            return
        handler(msg, now)

    @staticmethod
    def _peer(msg) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    @staticmethod
    def _command_params(msg) -> tuple:
        """COMMAND_LONG's param1..7, or COMMAND_INT's with x, y as floats."""
        is_int = msg.get_type() == "COMMAND_INT"
        return (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            float(msg.x) if is_int else msg.param5,
            float(msg.y) if is_int else msg.param6,
            msg.z if is_int else msg.param7,
        )

    def _on_ping(self, msg, now: float) -> None:
        if msg.target_system == 0:
            if self.cfg.lockstep:
                self._send_due_heartbeat()  # the step's switch heartbeat before its closing PING
            self.send(
                self.mav.ping_encode(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )

    # ------------------------------------------------------------------ missions
    def mission_count(self) -> int:
        return len(self.mission)

    def clear_mission(self) -> None:
        self.mission = []
        self.mission_current = 0

    def parse_item(self, msg) -> tuple[int, object]:
        """(MAV_MISSION_RESULT, the item to store) of an uploaded MISSION_ITEM_INT."""
        raise NotImplementedError

    def format_item(self, seq: int) -> dict:
        """Item ``seq`` as MISSION_ITEM_INT's fields (frame, command, ..., x, y, z)."""
        raise NotImplementedError

    def mission_stored(self) -> None:
        """An upload completed (``mission`` is the new one)."""

    def _mission_ack(self, peer, result: int, mission_type: int = 0) -> None:
        self.send(self.mav.mission_ack_encode(peer[0], peer[1], result, mission_type))

    def _request_item(self, up: MissionUpload, now: float) -> None:
        up.last_request_wall = now
        self.send(self.mav.mission_request_int_encode(up.peer[0], up.peer[1], up.next_seq))

    def _on_mission_item_int(self, msg, now: float) -> None:
        up = self._upload
        peer = self._peer(msg)
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        rules = self.upload_rules
        if up is None or peer != up.peer:
            self._late_item(msg, peer)
            return
        if rules.heard_on == "any":
            up.last_heard_wall = now
        if msg.seq != up.next_seq:
            if msg.seq < up.next_seq:  # a retransmit of an item we already have
                self.stats["mission_items_duplicate"] += 1
            else:
                self.stats["out_of_range_seq"] += 1
            if rules.other_item == "invalid_sequence":
                self._mission_ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            elif rules.other_item == "ask_again" and msg.seq < up.next_seq:
                self._request_item(up, now)
            return
        up.last_heard_wall = now
        result, item = self.parse_item(msg)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            self.stats["mission_uploads_refused"] += 1
            self._mission_ack(peer, result)
            return
        up.items.append(item)
        up.next_seq += 1
        up.retries = 0
        if up.next_seq < up.count:
            self._request_item(up, now)
            return
        self.mission = up.items
        self.mission_stored()
        self.mission_current = 0
        self._upload = None
        self._expected_after_upload = up.count
        self.stats["mission_uploads_completed"] += 1
        self._mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)

    def count_during_upload(self, msg, now: float) -> bool:
        """A MISSION_COUNT from the peer whose upload runs, handled as the firmware does when
        its rule is not to start the upload again (True: handled, the upload goes on)."""
        up = self._upload
        if up is None or self._peer(msg) != up.peer:
            return False
        if self.upload_rules.count_during_upload != "busy_after_first":
            return False
        up.last_heard_wall = now
        if up.next_seq == 0:
            self._request_item(up, now)  # "looks like our MISSION_REQUEST was lost"
        else:
            self.stats["mission_counts_busy"] += 1
            self._mission_ack(up.peer, mavlink.MAV_MISSION_ERROR)
        return True

    def _late_item(self, msg, peer) -> None:
        """An item when no upload from ``peer`` runs: the upload ended (its final ACK lost?)
        or was dropped (the ground station was not heard for too long)."""
        late = self.upload_rules.late_item
        if late == "ignore":
            if self.mission and msg.seq == self.mission_count() - 1:  # our final ACK was lost
                self._mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)
            else:
                self.stats["mission_items_unexpected"] += 1
            return
        if late == "error_unless_next" and self._expected_after_upload == msg.seq + 1:
            self._mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)
            return
        self.stats["mission_items_unexpected"] += 1
        self._mission_ack(peer, mavlink.MAV_MISSION_ERROR)

    def _on_mission_request_list(self, msg, now: float) -> None:
        peer = self._peer(msg)
        n = self.mission_count() if msg.mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
        self.stats["mission_downloads_started"] += 1
        self.send(self.mav.mission_count_encode(peer[0], peer[1], n, msg.mission_type))

    def _on_mission_request_int(self, msg, now: float) -> None:
        peer = self._peer(msg)
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION or msg.seq >= self.mission_count():
            self.stats["out_of_range_seq"] += 1
            return
        f = self.format_item(msg.seq)
        self.stats["mission_items_sent"] += 1
        self.send(
            self.mav.mission_item_int_encode(
                peer[0],
                peer[1],
                msg.seq,
                f["frame"],
                f["command"],
                f["current"],
                f["autocontinue"],
                f["param1"],
                f["param2"],
                f["param3"],
                f["param4"],
                f["x"],
                f["y"],
                f["z"],
            )
        )

    def _on_mission_clear_all(self, msg, now: float) -> None:
        if msg.mission_type in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self.clear_mission()
        self._upload = None
        self._mission_ack(self._peer(msg), mavlink.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _on_mission_set_current(self, msg, now: float) -> None:
        if msg.seq >= self.mission_count():
            self.stats["out_of_range_seq"] += 1
            return
        self.mission_current = msg.seq
        self.send(self.mav.mission_current_encode(msg.seq, self.mission_count()))

    # ------------------------------------------------------------------ parameters
    def param_names(self) -> list[str]:
        raise NotImplementedError

    def _param_value(self, index: int):
        raise NotImplementedError

    @staticmethod
    def _param_name(msg) -> str:
        pid = msg.param_id
        return pid if isinstance(pid, str) else pid.decode(errors="replace")

    def _on_param_request_read(self, msg, now: float) -> None:
        names = self.param_names()
        pid = self._param_name(msg)
        if 0 <= msg.param_index < len(names):
            self.send(self._param_value(msg.param_index))
        elif pid in names:
            self.send(self._param_value(names.index(pid)))

    # ------------------------------------------------------------------ telemetry
    def _sys_status(self):
        sensors = 0x0020_002F  # gyro, accel, mag, abs pressure, GPS, AHRS
        return self.mav.sys_status_encode(
            sensors, sensors, sensors, 100, 12600, 100, 90, 0, 0, 0, 0, 0, 0
        )
