"""A small MAVLink 2 test client for sitl-mock: one UDP socket, pymavlink's v2 encoder/decoder.

Independent of mavutil's global dialect/version switches, so tests that use it do not affect
others. ``Client.sent`` keeps the raw bytes of everything sent (for replay tests).
"""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

GCS_SYSID, GCS_COMPID = 255, 190
# How long an expected answer is waited for by default: a hang guard, not a speed limit (at a
# load of 20 on 2 cores a mock can answer seconds late). A test that asserts silence passes
# its own short timeout.
HANG_GUARD_S = 30.0


class Client:
    def __init__(
        self,
        port: int,
        sysid: int = GCS_SYSID,
        compid: int = GCS_COMPID,
        key: bytes | None = None,
        link_id: int = 0,
        timestamp: int | None = None,
        verify: bool = True,
    ):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.connect(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = (
                timestamp if timestamp is not None else int((time.time() - 1420070400) * 100_000)
            )
            if verify:
                self.rx.signing.secret_key = key
                self.rx.signing.timestamp = self.mav.signing.timestamp
        self.sent: list[bytes] = []
        self._queue: list = []
        self.received_raw: list[bytes] = []

    def write(self, buf) -> None:  # pymavlink's file interface
        self.sent.append(bytes(buf))
        self.sock.send(bytes(buf))

    def send_raw(self, data: bytes) -> None:
        self.sock.send(data)

    def _pump(self, wait_s: float) -> bool:
        self.sock.settimeout(max(wait_s, 1e-4))
        try:
            data = self.sock.recv(65535)
        except (TimeoutError, ConnectionRefusedError):
            return False
        self.received_raw.append(data)
        try:
            msgs = self.rx.parse_buffer(data) or []
        except mavlink.MAVError:
            msgs = []
        self._queue.extend(m for m in msgs if m.get_type() != "BAD_DATA")
        return True

    def recv(self, types=None, timeout: float = HANG_GUARD_S, cond=None):
        """The next message of one of ``types`` (str or tuple) satisfying ``cond``, or None."""
        if isinstance(types, str):
            types = (types,)
        deadline = time.monotonic() + timeout
        while True:
            for i, m in enumerate(self._queue):
                if (types is None or m.get_type() in types) and (cond is None or cond(m)):
                    del self._queue[: i + 1]
                    return m
            self._queue.clear()
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._pump(min(left, 0.05))

    def drain(self, for_s: float = 0.0) -> list:
        """Everything received until now (and for ``for_s`` more seconds), oldest first."""
        end = time.monotonic() + for_s
        while self._pump(1e-4) or time.monotonic() < end:
            pass
        out, self._queue = self._queue, []
        return out

    def sync(self, timeout: float = 20.0) -> list:
        """Everything the vehicle sent until it answered a PING sent now, oldest first.

        The vehicle handles messages in order, so this waits until it has handled everything
        sent before (a lockstep burst included) without guessing a time; the PING does not step
        the clock."""
        self._ping_seq = getattr(self, "_ping_seq", 0) + 1
        seq = self._ping_seq
        self.mav.ping_send(int(time.time() * 1e6), seq, 0, 0)
        out, deadline = [], time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._pump(0.05)
            queue, self._queue = self._queue, []
            for i, m in enumerate(queue):
                if m.get_type() == "PING" and m.seq == seq and m.target_system != 0:
                    self._queue = queue[i + 1 :]
                    return out
                out.append(m)
        raise TimeoutError("the vehicle did not answer PING")

    def hello(self, timeout: float = HANG_GUARD_S):
        """Heartbeat until the vehicle's heartbeat comes back."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = self.recv("HEARTBEAT", timeout=0.3)
            if hb is not None:
                return hb
        return None

    def command(self, command: int, *params: float, timeout: float = HANG_GUARD_S):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == command)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def upload_mission(
    conn, items, timeout_s: float = 0.1, give_up_s: float = 30.0, target=(1, 1)
) -> int:
    """Client side of the mission upload with retries; works on mavutil or :class:`Client`
    (``conn.mav`` + a ``recv_match``-like ``_recv``). ``items`` are MISSION_ITEM_INT argument
    tuples (seq, frame, command, current, autocontinue, p1, p2, p3, p4, x, y, z). Returns the
    MISSION_ACK type."""
    recv = _recv_fn(conn)
    conn.mav.mission_count_send(target[0], target[1], len(items), 0)
    last = ("count",)
    deadline = time.monotonic() + give_up_s
    while time.monotonic() < deadline:
        m = recv(("MISSION_REQUEST_INT", "MISSION_ACK"), timeout_s)
        if m is None:
            if last[0] == "count":
                conn.mav.mission_count_send(target[0], target[1], len(items), 0)
            else:
                conn.mav.mission_item_int_send(target[0], target[1], *items[last[1]], 0)
            continue
        if m.get_type() == "MISSION_ACK":
            return m.type
        if 0 <= m.seq < len(items):
            conn.mav.mission_item_int_send(target[0], target[1], *items[m.seq], 0)
            last = ("item", m.seq)
    raise TimeoutError("mission upload did not finish")


def download_mission(conn, timeout_s: float = 0.1, give_up_s: float = 30.0, target=(1, 1)):
    """Client side of the mission download with retries; returns the MISSION_ITEM_INTs."""
    recv = _recv_fn(conn)
    deadline = time.monotonic() + give_up_s
    count = None
    while count is None:
        if time.monotonic() > deadline:
            raise TimeoutError("no MISSION_COUNT")
        conn.mav.mission_request_list_send(target[0], target[1], 0)
        m = recv("MISSION_COUNT", timeout_s)
        count = None if m is None else m.count
    items = []
    while len(items) < count:
        if time.monotonic() > deadline:
            raise TimeoutError(f"download stuck at item {len(items)} of {count}")
        conn.mav.mission_request_int_send(target[0], target[1], len(items), 0)
        m = recv("MISSION_ITEM_INT", timeout_s)
        if m is not None and m.seq == len(items):
            items.append(m)
    conn.mav.mission_ack_send(target[0], target[1], 0, 0)
    return items


def _recv_fn(conn):
    if isinstance(conn, Client):
        return lambda types, t: conn.recv(types, t)
    return lambda types, t: conn.recv_match(
        type=list(types) if not isinstance(types, str) else types, blocking=True, timeout=t
    )
