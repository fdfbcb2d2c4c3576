"""MAVLink connection and heartbeat: the mavutil link, the reader and heartbeat threads, the
vehicle's identity and mode, subscriptions, and the one place backend errors become LinkError."""

from __future__ import annotations

import itertools
import math
import queue
import socket
import struct
import threading
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from gcs_ilc.errors import LinkError
from gcs_ilc.link import profiles
from gcs_ilc.link.base import VehicleInfo
from gcs_ilc.link.clock_rate import ClockRateProbe
from gcs_ilc.link.commands import VersionedDeque
from gcs_ilc.link.mav import (
    HEARD_WITHIN_S,
    HEARTBEAT_PERIOD_S,
    LINK_TIMEOUT_S,
    REPLY_GAP_S,
    mavlink,
    mavutil,
)
from gcs_ilc.link.telemetry import _Steps
from gcs_ilc.link.tlog import TlogWriter


def _verify_first_check_signature(self, msgbuf, src_system, src_component):
    """MAVLink 2 signature check that verifies the HMAC before it stores the stream's timestamp
    (pymavlink 2.4.50 stores first, so one forged packet with a future timestamp would lock the
    real sender out; the C library verifies first)."""
    signing = self.signing
    tlow, thigh = struct.unpack("<IH", msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    link_id = msgbuf[-13]
    import hashlib

    h = hashlib.sha256()
    h.update(signing.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    stream_key = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream_key)
    if last is not None:
        if timestamp <= last:
            return False
    elif timestamp + 6000 * 1000 < signing.timestamp:
        return False
    signing.stream_timestamps[stream_key] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def _refuse_unsigned(mav, msg_id) -> bool:
    """Signing on: no unsigned (or badly signed) packet is accepted, whatever its type."""
    return False


@dataclass
class _VehicleState:
    system_id: int = 0
    component_id: int = 0
    autopilot: int = -1
    custom_mode: int = -1
    base_mode: int = 0
    last_heartbeat: float = -math.inf  # monotonic wall clock
    heartbeats: int = 0
    # monotonic; its version keys the figures computed from it (CommandService._figures_key)
    heartbeat_times: deque = field(default_factory=lambda: VersionedDeque(maxlen=64))


IDEAL_UID = 0x5157_4D4F_434B_0001  # sitl-mock's ideal vehicle (AUTOPILOT_VERSION.uid)

# HEARTBEAT types that are never a vehicle's autopilot, whatever their `autopilot` field says
_NOT_A_VEHICLE = frozenset(
    getattr(mavlink, f"MAV_TYPE_{name}")
    for name in (
        "GCS", "ONBOARD_CONTROLLER", "GIMBAL", "ADSB", "CAMERA", "CHARGING_STATION", "FLARM",
        "SERVO", "ODID", "BATTERY", "PARACHUTE", "LOG", "OSD", "IMU", "GPS", "WINCH",
    )
    if hasattr(mavlink, f"MAV_TYPE_{name}")
)  # fmt: skip
RCVBUF_BYTES = 4 << 20  # the GCS socket's receive buffer: a flood must not overflow it while
# the reader thread waits for a core


def is_autopilot_heartbeat(msg) -> bool:
    """A HEARTBEAT from a vehicle's autopilot component: an autopilot named (not
    MAV_AUTOPILOT_INVALID) and a vehicle type (not a ground station, companion or peripheral).
    The component id is not required to be 1: PX4's MAV_COMP_ID may move it (docs/autopilots.md)."""
    return msg.type not in _NOT_A_VEHICLE and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID


def enlarge_receive_buffer(sock, size_bytes: int = RCVBUF_BYTES) -> int:
    """Ask for a ``size_bytes`` SO_RCVBUF on a UDP socket; the size the kernel granted (Linux
    doubles the request and caps it at twice net.core.rmem_max), 0 for other sockets."""
    if not isinstance(sock, socket.socket) or sock.type != socket.SOCK_DGRAM:
        return 0
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size_bytes)
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    except OSError:
        return 0


_SUBS_VERSIONS = itertools.count(1)  # one number per change of any link's subscriptions
_RADIO = (ord("3"), ord("D"))  # SiK radios' ids, whose messages pymavlink posts to all systems
#: the types ``mavfile.post_message`` does more for than keep the message and count its seq
_POSTED_WITH_STATE = frozenset(("HEARTBEAT", "HIGH_LATENCY2", "PARAM_VALUE", "GPS_RAW_INT"))
_MAVFILE_POST = mavutil.mavfile.post_message


def plain_post_ok(conn) -> bool:
    """Whether :func:`post_plain` may stand in for ``conn.post_message``: pymavlink's own,
    no message hooks, timestamps from the clock (not from a log)."""
    return (
        getattr(type(conn), "post_message", None) is _MAVFILE_POST
        and not conn.message_hooks
        and conn._timestamp is None
    )


def post_plain(conn, msg) -> bool:
    """What ``mavfile.post_message(msg)`` (pymavlink 2.4.50) does to ``conn`` and ``msg`` for
    an unsigned message of a known id without an instance field, of a type it keeps no other
    state for, not from a radio, on a connection where :func:`plain_post_ok`: the message
    marked posted and stamped, the uptime from its ``usec`` or ``time_boot_ms``, kept as its
    system's latest of its type, its sequence number counted (losses included), the
    connection's timestamp. False (nothing done) for any other message: the caller posts it
    with ``post_message``. ``tests/link/test_post_plain.py`` compares the two."""
    d = msg.__dict__
    kind = msg._type
    h = msg._header
    if (
        "_posted" in d
        or kind in _POSTED_WITH_STATE
        or msg._instance_field is not None
        or msg._signed
        or h.msgId < 0
    ):
        return False
    src_system = h.srcSystem
    src = (src_system, h.srcComponent)
    if src == _RADIO:
        return False
    msg._posted = True
    msg._timestamp = stamp = time.time()
    if "usec" in d:
        conn.uptime = msg.usec * 1.0e-6
    if "time_boot_ms" in d:
        conn.uptime = msg.time_boot_ms * 1.0e-3
    states = conn.sysid_state
    state = states.get(src_system)
    if state is None:
        state = states[src_system] = mavutil.mavfile_state()
    state.messages[kind] = msg
    last_seq = conn.last_seq.get(src, -1)
    seq = (last_seq + 1) % 256
    seq2 = h.seq
    if seq != seq2 and last_seq != -1:
        conn.mav_loss += (seq2 - seq) % 256
    conn.last_seq[src] = seq2
    conn.mav_count += 1
    conn.timestamp = stamp
    return True


class ConnectionService(ClockRateProbe):
    """Part of :class:`gcs_ilc.link.pymavlink_link.PymavlinkLink` (state lives there)."""

    _subs_version = 0  # moved on by every change of _subscribers (_subscribe)
    _kind_queues: tuple = (-1, {})  # (_subs_version, kind -> its subscribers' queues)

    # ------------------------------------------------------------------ backend boundary
    @contextmanager
    def _io(self, what: str):
        """The one place where backend exceptions become LinkError."""
        try:
            yield
        except (LinkError, KeyboardInterrupt):
            raise
        except Exception as exc:  # OSError, ValueError, struct.error, serial.SerialException...
            raise self._io_error(what, exc) from exc

    def _io_error(self, what: str, exc: Exception) -> LinkError:
        """The LinkError :meth:`_io` raises for a backend exception (for a caller on a hot
        path that catches it itself instead of entering the context manager)."""
        return LinkError(f"{what} on {self.url}: {type(exc).__name__}: {exc}")

    def _open(self):
        with self._io("opening the connection"):
            conn = mavutil.mavlink_connection(
                self.url,
                source_system=self._source[0],
                source_component=self._source[1],
                autoreconnect=False,
            )
        if self._signing_key is not None:
            # refusing through the callback makes pymavlink count unsigned packets too
            # (signing.reject_count; forged and replayed: badsig_count)
            conn.setup_signing(
                self._signing_key, sign_outgoing=True, allow_unsigned_callback=_refuse_unsigned
            )
            import types

            conn.mav.check_signature = types.MethodType(_verify_first_check_signature, conn.mav)
        raw_write = conn.write

        def write(buf, _raw_write=raw_write):
            tlog = self._tlog
            if tlog is not None:
                tlog.write(buf, outgoing=True)
            return _raw_write(buf)

        conn.write = write
        self._raw_write = raw_write  # the socket's write, without the .tlog record
        self.receive_buffer_bytes = enlarge_receive_buffer(getattr(conn, "port", None))
        self._conn = conn

    def _send(self, name: str, *args) -> None:
        if self._conn is None:
            raise LinkError("not connected: call connect() first")
        with self._send_lock, self._io(f"sending {name}"):
            getattr(self._conn.mav, name + "_send")(*args)

    # ------------------------------------------------------------------ threads
    def _reader(self):
        conn = self._conn
        try:
            while not self._stop.is_set():
                msg = conn.recv_match(blocking=True, timeout=0.05)
                if msg is not None:
                    self._received(msg)
        except Exception as exc:  # reported through is_alive / _check_alive
            if not self._stop.is_set():
                self._reader_error = exc

    def _received(self, msg) -> None:
        """One message the reader thread parsed: a refused signature counted, anything else
        stamped with its arrival, written to the .tlog and dispatched."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")):
                self._refused_signatures += 1  # unsigned, or signed with another key
            return
        msg._rx_mono = time.monotonic()
        tlog = self._tlog
        if tlog is not None:
            tlog.write(msg.get_msgbuf(), outgoing=False)
        self._dispatch(msg, kind)

    def _received_datagram(self, conn, msgs, plain: bool) -> None:
        """The messages of one datagram, in order, as :meth:`_received` handles each after
        ``conn.post_message`` (the UDP reader's path): each posted (``post_plain`` when
        ``plain``, i.e. they came from ``mavparse.parse_datagram``), stamped with its arrival,
        then all written to the .tlog in one write (the same records, each with the time it
        was read at), then dispatched in order. The records of one datagram are written
        before any of its messages reaches a subscriber, so what the flying thread sends on
        one of them is written after them (they all arrived before it could be sent). They
        go to the .tlog in use when they are written (``set_tlog`` may have moved to the next
        trial's meanwhile: a record is never written to a closed one), as each went to the one
        in use when it was handled."""
        post = conn.post_message
        plain = plain and plain_post_ok(conn)
        tlog = self._tlog
        clock = time.time if tlog is None else tlog.clock
        records = []
        kept = []
        monotonic = time.monotonic
        for msg in msgs:
            if not (plain and post_plain(conn, msg)):
                post(msg)
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    self._refused_signatures += 1  # unsigned, or signed with another key
                continue
            msg._rx_mono = monotonic()
            records.append((clock(), msg.get_msgbuf()))
            kept.append((msg, kind))
        tlog = self._tlog  # the one in use now
        if tlog is not None and records:
            tlog.write_received(records)
        dispatch = self._dispatch
        for msg, kind in kept:
            dispatch(msg, kind)

    def _subscribed(self, kind: str) -> tuple:
        """The queues of the subscriptions that take ``kind`` (reader thread), kept per kind
        until the subscriptions change (:meth:`_subscribe` moves ``_subs_version`` on after
        changing the list: a dispatch that read the version before sees the list as it was
        before, as when it copied the list)."""
        version = self._subs_version
        cached = self._kind_queues
        if cached[0] != version:
            cached = self._kind_queues = (version, {})
        queues = cached[1].get(kind)
        if queues is None:
            queues = tuple(q for kinds, q in list(self._subscribers) if kind in kinds)
            cached[1][kind] = queues
        return queues

    def _dispatch(self, msg, kind):
        st = self._state
        src = (msg.get_srcSystem(), msg.get_srcComponent())  # MAVSDK's messages have them too
        if kind == "HEARTBEAT":
            if is_autopilot_heartbeat(msg):
                self._autopilots_heard.setdefault(src[0], src[1])  # at most 255 system ids
            if src == self._source and msg.type == mavlink.MAV_TYPE_GCS:
                self._id_clash = self._id_clash or src  # another ground station with our ids
            if st.system_id and src == (st.system_id, st.component_id):
                with self._state_lock:
                    st.custom_mode = msg.custom_mode
                    st.base_mode = msg.base_mode
                    st.last_heartbeat = msg._rx_mono
                    st.heartbeat_times.append(msg._rx_mono)
                    st.heartbeats += 1
        if st.system_id and src[0] != st.system_id:
            return
        if kind == "ATTITUDE":
            self._latest_yaw_rad = msg.yaw  # the live status's heading (fly_trial's progress)
        t_boot = getattr(msg, "time_boot_ms", None)  # also GLOBAL_POSITION_INT between steps
        if t_boot is not None and st.system_id and src == (st.system_id, st.component_id):
            self._note_boot_time(t_boot)
        if kind in ("ATTITUDE", "POSITION_TARGET_LOCAL_NED"):
            if msg._rx_mono - self._last_reply_at > REPLY_GAP_S:
                self._reply_gaps.append((self._last_reply_at, msg._rx_mono))
            self._last_reply_at = msg._rx_mono
        for q in self._subscribed(kind):
            q.put(msg)

    def _heartbeat_loop(self):
        while not self._stop.is_set():
            try:
                self._send(
                    "heartbeat",
                    mavlink.MAV_TYPE_GCS,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                )
            except LinkError:
                pass
            self._stop.wait(HEARTBEAT_PERIOD_S)

    @contextmanager
    def _subscribe(self, *kinds: str):
        entry = (frozenset(kinds), queue.SimpleQueue())
        self._subscribers.append(entry)
        self._subs_version = next(_SUBS_VERSIONS)  # after the change (_subscribed)
        try:
            yield entry[1]
        finally:
            self._subscribers.remove(entry)
            self._subs_version = next(_SUBS_VERSIONS)

    @staticmethod
    def _get(q, timeout_s: float):
        try:
            return q.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    # ------------------------------------------------------------------ state helpers
    def _mode(self) -> int:
        with self._state_lock:
            return self._state.custom_mode

    def _fresh_mode(self) -> int:
        """The vehicle's mode from a heartbeat newer than our last mode change, else the mode
        we last put it in (a heartbeat older than the change says nothing about it)."""
        with self._state_lock:
            if self._state.last_heartbeat > self._mode_set_at:
                return self._state.custom_mode
        return self._mode_set

    def _armed(self) -> bool:
        with self._state_lock:
            return bool(self._state.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _heartbeat_age(self) -> float:
        with self._state_lock:
            return time.monotonic() - self._state.last_heartbeat

    def _link_problem(self, silence_s: float = LINK_TIMEOUT_S) -> str | None:
        """Why the link is down (no heartbeat for ``silence_s``), or None."""
        if self._reader_error is not None:
            return f"link lost: receive failed ({type(self._reader_error).__name__})"
        age = self._heartbeat_age()
        if age > silence_s:
            return f"link lost: no heartbeat from the vehicle for {age:.1f} s"
        return None

    # A vehicle's clock never runs backwards by more than reordering could explain.
    REBOOT_BACKSTEP_MS = 5000

    def _note_boot_time(self, t_ms: int) -> None:
        """``time_boot_ms`` of our vehicle going back by more than REBOOT_BACKSTEP_MS: it
        rebooted (or was replaced), so its arming, mode, mission and clock are not what
        gcs-ilc left; the campaign must stop rather than re-arm it."""
        if t_ms > self._boot_ms_max:
            self._boot_ms_max = t_ms
        elif (
            self._rebooted is None
            and t_ms < self._boot_ms_max - self.REBOOT_BACKSTEP_MS
            and t_ms not in self._history_asked  # a past report we asked for again
        ):
            self._rebooted = (
                f"the vehicle rebooted (its time_boot_ms went back from {self._boot_ms_max} to"
                f" {t_ms} ms): gcs-ilc never re-arms a vehicle it did not leave that way"
            )

    def _link_gone(self) -> str | None:
        """Why gcs-ilc should give up on the vehicle (silent past ``link_timeout_s``, or it
        rebooted), or None. Shorter gaps are outages the vehicle may come back from."""
        if self._rebooted is not None:
            return self._rebooted
        return self._link_problem(self.link_timeout_s)

    def _silent_between(self, t0: float, t1: float) -> bool:
        """The vehicle's heartbeat paused (more than two periods) somewhere in [t0, t1]."""
        with self._state_lock:
            times = [h for h in self._state.heartbeat_times if t0 <= h <= t1]
        edges = [t0, *times, t1]
        gaps = np.diff(edges)
        return bool(np.any(gaps > 2 * HEARTBEAT_PERIOD_S))

    def _heard_around(self, t: float) -> bool:
        """Vehicle heartbeats arrived within HEARD_WITHIN_S before and after time ``t``: the
        link was carrying traffic when something sent at ``t`` reached the vehicle."""
        with self._state_lock:
            times = list(self._state.heartbeat_times)
        before = any(t - HEARD_WITHIN_S <= h <= t for h in times)
        after = any(t < h <= t + HEARD_WITHIN_S for h in times)
        return before and after

    def _tries_heard(self, sends, judged: dict | None = None) -> int:
        """How many of the tries sent at ``sends`` went out while the vehicle was heard
        (:meth:`_heard_around`): the only unanswered tries that count towards giving up.

        ``judged`` (one dict per request, kept across calls) holds each try's verdict once the
        heartbeats around it have all been read. Without it a long request forgets its early
        tries: only the last 64 heartbeats are kept, so tries 2-3 s apart stop adding up near
        20-30, short of the 31 tries a 40 % loss needs, and the request went on for up to
        MAX_TRIES."""
        with self._state_lock:
            times = self._state.heartbeat_times
            latest = times[-1] if times else -math.inf
        heard = 0
        for t in sends:
            verdict = judged.get(t) if judged is not None else None
            if verdict is None:
                verdict = self._heard_around(t)
                if judged is not None and latest > t + HEARD_WITHIN_S:
                    judged[t] = verdict  # a heartbeat past its window came: no more can count
            heard += verdict
        return heard

    def _id_clash_problem(self) -> str | None:
        """Another ground station heard on the link with our system and component ids."""
        if not self._id_clash:
            return None
        sysid, compid = self._id_clash
        return (
            f"another ground station (HEARTBEAT type GCS) is on the link with our MAVLink ids "
            f"{sysid}/{compid}: the vehicle cannot tell its commands and ours apart; give "
            "gcs-ilc ids no other station uses (vehicle.gcs_system_id, "
            "vehicle.gcs_component_id)"
        )

    def _require_link(self, what: str):
        if self._conn is None or self.info is None:
            raise LinkError(f"{what}: not connected (call connect() first)")
        clash = self._id_clash_problem()
        if clash:
            raise LinkError(clash)
        gone = self._link_gone()
        if gone:
            raise LinkError(f"{what}: {gone}")

    # ------------------------------------------------------------------ connect
    def connect(self, timeout_s: float = 10.0) -> VehicleInfo:
        """Wait for an autopilot HEARTBEAT, read AUTOPILOT_VERSION, check MISSION_INT (upload)."""
        if self._conn is None:
            self._open()
            self._opened_at = time.monotonic()
            self._stop.clear()
            with self._subscribe("HEARTBEAT") as q:
                for target in (self._reader, self._heartbeat_loop):
                    t = threading.Thread(
                        target=target, name=f"gcs-ilc-{target.__name__}", daemon=True
                    )
                    t.start()
                    self._threads.append(t)
                hb = self._wait_vehicle_heartbeat(q, timeout_s)
        else:
            with self._subscribe("HEARTBEAT") as q:
                hb = self._wait_vehicle_heartbeat(q, timeout_s)
        try:
            return self._connect_to(hb)
        except LinkError:
            self._listen_for_other_vehicles(hb._rx_mono)  # two vehicles explain the failure
            raise

    def _connect_to(self, hb) -> VehicleInfo:
        """The rest of connect, with the vehicle's first HEARTBEAT ``hb``."""
        src = (hb.get_srcSystem(), hb.get_srcComponent())
        with self._state_lock:
            self._state.system_id, self._state.component_id = src
            self._state.autopilot = hb.autopilot
            self._state.custom_mode = hb.custom_mode
            self._state.base_mode = hb.base_mode
            self._state.last_heartbeat = hb._rx_mono
        self._conn.target_system, self._conn.target_component = src
        if hb.autopilot not in (
            profiles.MAV_AUTOPILOT_PX4,
            profiles.MAV_AUTOPILOT_ARDUPILOTMEGA,
        ):
            raise LinkError(
                f"vehicle {src[0]}/{src[1]} on {self.url}: expected a PX4 or ArduPilot "
                f"autopilot, got autopilot {hb.autopilot}"
            )
        version = self._request_autopilot_version()
        if version is None:
            signing = self._signing_problem()
            if signing:
                raise LinkError(f"vehicle {src[0]}/{src[1]} on {self.url}: {signing}")
        self.capabilities = None if version is None else int(version.capabilities)
        self.profile = self._choose_profile(hb.autopilot, version)
        description = ""
        if version is not None:
            sw = version.flight_sw_version
            description = (
                f"flight_sw {sw >> 24 & 0xFF}.{sw >> 16 & 0xFF}.{sw >> 8 & 0xFF}, "
                f"capabilities 0x{version.capabilities:x}"
            )
            has_int = bool(version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
        else:
            has_int = False
        self._check_transport(*src)
        self._find_clock()
        if self.transport == "upload" and not has_int:
            why = (
                "did not send AUTOPILOT_VERSION"
                if version is None
                else "does not report MAV_PROTOCOL_CAPABILITY_MISSION_INT"
            )
            raise LinkError(
                f"vehicle {src[0]}/{src[1]} {why}: the upload transport needs "
                "MISSION_ITEM_INT; use transport 'stream'"
            )
        self._listen_for_other_vehicles(hb._rx_mono)
        self._listen_for_id_clash()
        self.info = VehicleInfo(
            system_id=src[0],
            component_id=src[1],
            autopilot=self.profile.name,
            description=description,
        )
        return self.info

    def _listen_for_id_clash(self) -> None:
        """Refuse to start when another ground station uses our ids: listen until
        ``id_clash_listen_s`` after the link opened (a ground station sends a heartbeat at
        1 Hz), then LinkError if one was heard. The reader keeps listening afterwards
        (``_require_link``)."""
        until = getattr(self, "_opened_at", 0.0) + self.id_clash_listen_s
        while not self._id_clash and time.monotonic() < until:
            time.sleep(0.05)
        clash = self._id_clash_problem()
        if clash:
            raise LinkError(clash)

    def _listen_for_other_vehicles(self, first_heartbeat_at: float) -> None:
        """No ``system_id`` named: listen until ``vehicle_listen_s`` after the vehicle's first
        heartbeat (autopilots send one a second), then LinkError if autopilots of more than one
        system were heard: gcs-ilc does not choose which one to fly. Nothing but requests for
        information has been sent by then. With a ``system_id``, the others are ignored."""
        if self.system_id is not None:
            return
        until = first_heartbeat_at + self.vehicle_listen_s
        while len(self._autopilots_heard) < 2 and time.monotonic() < until:
            time.sleep(0.05)
        heard = sorted(self._autopilots_heard)
        if len(heard) > 1:
            ids = ", ".join(str(i) for i in heard[:-1]) + f" and {heard[-1]}"
            raise LinkError(
                f"autopilots of {len(heard)} systems on {self.url} (system ids {ids}): gcs-ilc "
                "does not choose which one to fly; set vehicle.system_id to the vehicle's"
            )

    @staticmethod
    def _choose_profile(autopilot: int, version) -> profiles.AutopilotProfile:
        """The vehicle's profile: from HEARTBEAT.autopilot; sitl-mock's ideal vehicle names
        itself by its AUTOPILOT_VERSION uid (``docs/vehicle-protocol.md``)."""
        ideal = version is not None and getattr(version, "uid", 0) == IDEAL_UID
        return profiles.choose_profile(autopilot, ideal=ideal)

    def _check_transport(self, system_id: int, component_id: int) -> None:
        """The upload transport needs an onboard player: choose it and check it answers before
        anything is flown (``players.py``)."""
        if self.transport == "upload":
            self._check_player(system_id, component_id)

    def _wait_vehicle_heartbeat(self, q, timeout_s):
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._get(q, deadline - time.monotonic())
            if msg is None:
                if self._reader_error is not None:
                    raise LinkError(f"no vehicle on {self.url}: {self._reader_error}")
                signing = self._signing_problem()
                if signing:
                    raise LinkError(f"no vehicle heartbeat accepted on {self.url}: {signing}")
                others = sorted(self._autopilots_heard)
                if self.system_id is not None and others:
                    raise LinkError(
                        f"no heartbeat from system {self.system_id} (vehicle.system_id) on "
                        f"{self.url} within {timeout_s:g} s; autopilots heard: system "
                        + ", ".join(str(i) for i in others)
                    )
                raise LinkError(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s")
            if is_autopilot_heartbeat(msg) and self.system_id in (None, msg.get_srcSystem()):
                return msg

    def _signing_problem(self) -> str | None:
        """Why the vehicle's messages and our signing setup do not meet, from what was received
        (pymavlink's counters of signed frames; None when nothing says so)."""
        signing = getattr(getattr(self._conn, "mav", None), "signing", None)
        if signing is None:
            return None
        if self._signing_key is None:
            if signing.sig_count:
                return (
                    "the vehicle signs with a key you do not have (its messages carry MAVLink 2 "
                    "signatures, and it ignores our unsigned commands); set "
                    "vehicle.signing_key_file or vehicle.signing_key_env to its key"
                )
            return None
        if signing.badsig_count and not signing.goodsig_count:
            return (
                f"the vehicle signs with a different key ({signing.badsig_count} signed "
                "messages failed the check with vehicle.signing_key_file / signing_key_env)"
            )
        if self._refused_signatures and not signing.sig_count:
            return (
                f"the vehicle does not sign its messages ({self._refused_signatures} unsigned "
                "messages refused), but a signing key is set: set up signing on the vehicle, "
                "or fly without a key"
            )
        return None

    def _note_mode(self, custom_mode: int):
        self._mode_set, self._mode_set_at = custom_mode, time.monotonic()

    def _drain(self, q, steps: _Steps, linger_s: float = 0.0):
        end = time.monotonic() + linger_s
        while (msg := self._get(q, end - time.monotonic())) is not None:
            steps.feed(msg)

    def _drain_until(self, q, steps, until: float):
        while (msg := self._get(q, until - time.monotonic())) is not None:
            steps.feed(msg)

    def _mode_after(self, since: float) -> int | None:
        """The vehicle's mode from a heartbeat received after ``since`` (monotonic), else None."""
        with self._state_lock:
            if self._state.last_heartbeat > since:
                return self._state.custom_mode
        return None

    def _reply_silence(self, since: float) -> float:
        """The longest pause in the vehicle's step reports after ``since`` (monotonic) and
        within the last three heartbeat periods, the current one included: the link gap that
        may have tripped the vehicle's offboard failsafe. (A mode change shows in a heartbeat
        up to ~2 s after it happened, some steps past the gap that caused it.)"""
        now = time.monotonic()
        since = max(since, now - 3 * HEARTBEAT_PERIOD_S)
        longest = now - max(self._last_reply_at, since)
        for a, b in list(self._reply_gaps):
            if b >= since:
                longest = max(longest, b - max(a, since))
        return longest

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=1.0)
        self._threads.clear()
        # the reader's queues per kind, as of the last message it dispatched: a subscription
        # that ended after that message keeps its queue (and what it holds) in them until the
        # next one, which after close never comes
        self.__dict__.pop("_kind_queues", None)
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                pass
        tlog, self._tlog = self._tlog, None
        if tlog is not None:
            try:
                tlog.close()
            except Exception:
                pass

    def set_tlog(self, path) -> None:
        old, self._tlog = self._tlog, (TlogWriter(path) if path is not None else None)
        if old is not None:
            old.close()
