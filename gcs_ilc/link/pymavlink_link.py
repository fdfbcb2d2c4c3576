"""The pymavlink backend: any mavutil connection, upload and stream transports, signing, tlog.

Threads: one reader (parses everything the vehicle sends, tracks its heartbeat and mode, hands
messages to whoever subscribed) and one heartbeat sender (1 Hz, wall clock). Everything that
commands the vehicle runs in the caller's thread; all sends go through one lock, so sequence
numbers and signing timestamps stay in order.

Alignment (``docs/vehicle-protocol.md``): every plant step on the vehicle reports ATTITUDE and
POSITION_TARGET_LOCAL_NED with the same ``time_boot_ms``. A trial's sample k is the vehicle step
at ``t0 + k * Ts`` where ``t0`` is the vehicle time of sample 0:

* upload: from the start markers, ``t0 = time_boot_ms(ilc_seq k) - k * Ts`` (all must agree);
* stream, lockstep: the step the first setpoint caused (the vehicle steps only on setpoints);
* stream, real time: the first step after the first send whose echoed targets match the
  commands best; the receive time only narrows the search, it never places a sample.

Lockstep: each setpoint steps the vehicle once, so a setpoint is re-sent only when it is known
to be lost: when neither report of its step came back in time, the link first asks for the
current ATTITUDE (REQUEST_MESSAGE, which does not step the vehicle) and re-sends only if the
vehicle's clock has not moved. A step doubled anyway shows in the vehicle time; samples from
the first one not flown as commanded (doubled step, echo differing) on are left NaN.

Lost step reports are asked for again after the trial by REQUEST_MESSAGE with p2 = the step's
``time_boot_ms`` (a sitl-mock extension; a vehicle without it sends its current message, whose
time matches no missing step). Where the vehicle sends NAMED_VALUE_INT ``hdg_e7`` (sitl-mock
``--heading-e7``) that step's heading is taken at 1e-7 deg instead of float32 ATTITUDE.yaw.

Backend exceptions (socket, serial, pymavlink) become :class:`LinkError` in :meth:`_io` only.
"""

from __future__ import annotations

import math
import os
import queue
import struct
import threading
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from gcs_ilc.errors import LinkError, PilotTookOver, VehicleRefused
from gcs_ilc.link import wire
from gcs_ilc.link.base import ProgressCallback, TrialRecord, VehicleInfo, VehicleLink
from gcs_ilc.link.tlog import TlogWriter

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402  (MAVLINK20 must be set before the import)

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier by someone else as v1
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("common")

mavlink = mavutil.mavlink

HEARTBEAT_PERIOD_S = 1.0
LINK_TIMEOUT_S = 3.0  # vehicle silence that spoils a trial ("link lost" in its record)
GIVE_UP_S = 30.0  # vehicle silence after which gcs-ilc stops (vehicle.link_timeout_s)
COMMAND_RETRY_S = 0.5
COMMAND_TRIES = 4  # AUTOPILOT_VERSION requests at connect
COMMAND_TRIES_HEARD = 8  # unanswered tries sent while the vehicle was heard, before giving up
REPLY_GAP_S = 0.5  # a pause in the vehicle's step reports worth remembering
HEARD_WITHIN_S = 1.25  # a try was "heard" when vehicle heartbeats came this close either side
MISSION_RETRY_S = 0.5
MISSION_TRIES = 5
MISSION_PATIENCE_S = MISSION_TRIES * MISSION_RETRY_S  # silence before giving up, however short
# the per-message timeout
ECHO_TOL_DEG = 1e-4  # echoed target (float32 rad) vs command


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


def _mission_result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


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


OFFBOARD_DENIALS_MAX = 5
_RETRYABLE = ("MAV_RESULT_DENIED", "MAV_RESULT_TEMPORARILY_REJECTED")


@dataclass
class _VehicleState:
    system_id: int = 0
    component_id: int = 0
    autopilot: int = -1
    custom_mode: int = -1
    base_mode: int = 0
    last_heartbeat: float = -math.inf  # monotonic wall clock
    heartbeats: int = 0
    heartbeat_times: deque = field(default_factory=lambda: deque(maxlen=64))  # monotonic


class _Steps:
    """What the vehicle reported per plant step, keyed by its ``time_boot_ms``."""

    def __init__(self):
        self.heading = {}  # time_ms -> wrapped deg (ATTITUDE.yaw)
        self.target = {}  # time_ms -> wrapped deg (POSITION_TARGET_LOCAL_NED.yaw)
        self.rx = {}  # time_ms -> monotonic receive time of the first message of that step
        self.markers = {}  # ilc_seq value -> time_ms
        self.heading_e7 = {}  # time_ms -> wrapped deg from NAMED_VALUE_INT "hdg_e7" (if sent)
        self.item_reached = -1

    def feed(self, msg) -> int | None:
        """Store one message; return the step time it belongs to (None if not a step report)."""
        kind = msg.get_type()
        if kind == "ATTITUDE":
            t = msg.time_boot_ms
            self.heading.setdefault(t, wire.yaw_rad_to_heading_deg(msg.yaw))
        elif kind == "POSITION_TARGET_LOCAL_NED":
            t = msg.time_boot_ms
            self.target.setdefault(t, wire.yaw_rad_to_heading_deg(msg.yaw))
        elif kind == "NAMED_VALUE_INT":
            name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
            name = name.rstrip("\x00")
            if name == "ilc_seq":
                self.markers.setdefault(int(msg.value), msg.time_boot_ms)
            elif name == "hdg_e7":
                self.heading_e7.setdefault(msg.time_boot_ms, wire.item_x_to_heading_deg(msg.value))
            return None
        elif kind == "MISSION_ITEM_REACHED":
            self.item_reached = max(self.item_reached, msg.seq)
            return None
        else:
            return None
        self.rx.setdefault(t, getattr(msg, "_rx_mono", time.monotonic()))
        return t

    def times(self) -> list[int]:
        return sorted(set(self.heading) | set(self.target))


def _grid_index(t_ms: float, t0_ms: float, ts_ms: float, n: int) -> int | None:
    k = round((t_ms - t0_ms) / ts_ms)
    if 0 <= k < n and abs(t_ms - (t0_ms + k * ts_ms)) <= min(1.5, ts_ms / 4):
        return k
    return None


def build_record(
    steps: _Steps,
    t0_ms: float | None,
    commands_deg: np.ndarray,
    ts_ms: float,
    reasons: list[str],
    stats: dict,
    check_echo: bool,
    max_missing: int = 0,
    valid_until: int | None = None,
) -> TrialRecord:
    """Place the steps on the trial grid from ``t0_ms`` and judge the record.

    Invalid when a reason was given already, when any sample is missing, or (``check_echo``)
    when an echoed target differs from the command of its sample. Samples from the first one
    the vehicle did not fly as commanded (``valid_until``, or the first differing echo) on are
    left NaN: what is there is always the response to the commands. ``max_missing`` isolated
    missing samples (NaN, never filled in) may be tolerated; the default tolerates none."""
    n = len(commands_deg)
    heading = np.full(n, np.nan)
    echo = np.full(n, np.nan)
    vtime = np.full(n, -1, dtype=np.int64)
    reasons = list(reasons)
    if t0_ms is not None:
        fine = 0
        for t in set(steps.heading) | set(steps.heading_e7):
            k = _grid_index(t, t0_ms, ts_ms, n)
            if k is not None:
                # the 1e-7 deg heading of the same step where the vehicle sends one
                h = steps.heading.get(t)
                e7 = steps.heading_e7.get(t)
                if e7 is not None and (h is None or abs(wire.wrap_deg(e7 - h)) < 1e-3):
                    h = e7
                    fine += 1
                heading[k] = h
                vtime[k] = t
        if fine:
            stats["samples_at_1e7_deg"] = fine
        for t, y in steps.target.items():
            k = _grid_index(t, t0_ms, ts_ms, n)
            if k is not None:
                echo[k] = y
    elif not reasons:
        reasons.append("no trial start seen on the vehicle")
    cut = n if valid_until is None else max(0, min(n, valid_until))
    if check_echo and t0_ms is not None:
        want = wire.wrap_deg_array(commands_deg)
        diff = np.abs(wire.wrap_deg_array(echo - want))
        bad = np.flatnonzero(diff[:cut] > ECHO_TOL_DEG)  # NaN (echo lost) compares False
        if bad.size:
            k = int(bad[0])
            reasons.append(
                f"vehicle used target {echo[k]:.4f} deg at sample {k}, commanded {want[k]:.4f} deg"
            )
            cut = k
    if cut < n:
        heading[cut:] = np.nan
        vtime[cut:] = -1
        stats["flown_as_commanded"] = cut
    missing = np.flatnonzero(np.isnan(heading[:cut]))
    stats["missing_samples"] = int(missing.size)
    if missing.size and t0_ms is not None:
        runs = np.split(missing, np.flatnonzero(np.diff(missing) != 1) + 1)
        longest = max(len(r) for r in runs)
        stats["longest_gap_samples"] = int(longest)
        if missing.size > max_missing or longest > 1:
            reasons.append(
                f"{missing.size} of {n} samples missing (first at sample "
                f"{missing[0]}, longest gap {longest})"
            )
    if cut < n and not reasons:
        reasons.append(f"trial stopped at sample {cut} of {n}")
    stats.setdefault("pilot_took_over", False)
    return TrialRecord(
        heading_deg=heading,
        vehicle_time_ms=vtime,
        valid=not reasons,
        reason="; ".join(reasons),
        target_echo_deg=echo,
        stats=stats,
    )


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


class PymavlinkLink(VehicleLink):
    """A PX4-style vehicle over any mavutil connection string."""

    def __init__(
        self,
        url: str,
        transport: str = "upload",
        signing_key: bytes | None = None,
        lockstep: bool = False,
        sample_time_s: float = 0.1,
        source_system: int = 255,
        source_component: int = 190,
        verify: str = "changed",
        link_timeout_s: float = GIVE_UP_S,
    ):
        if transport not in ("upload", "stream"):
            raise ValueError(f"transport: expected 'upload' or 'stream', got {transport!r}")
        if verify not in ("changed", "always", "never"):
            raise ValueError(f"verify: expected 'changed', 'always' or 'never', got {verify!r}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing key: expected 32 bytes, got {len(signing_key)}")
        self.url = url
        self.transport = transport
        self.lockstep = bool(lockstep)
        self.sample_time_s = float(sample_time_s)
        self.verify = verify
        self.link_timeout_s = float(link_timeout_s)
        self._signing_key = signing_key
        self._source = (source_system, source_component)
        self._conn = None
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._state = _VehicleState()
        self._subscribers: list[tuple[frozenset, queue.SimpleQueue]] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._reader_error: BaseException | None = None
        self._tlog: TlogWriter | None = None
        self._verified_items: list | None = None
        self._last_step_ms: int | None = None
        self._last_step_rx: float | None = None
        self._step_rtt_s: list[float] = []
        self._mode_set = -1
        self._mode_set_at = -math.inf
        self._last_setpoint_at = -math.inf
        self._last_reply_at = 0.0
        self._reply_gaps: deque = deque(maxlen=64)  # (from, to) silences of the step reports
        self._rest_heading_deg: float | None = None
        self.max_missing_samples = 0
        self.recover_missing = True  # ask again for lost step reports (sitl-mock extension)
        self.last_record: TrialRecord | None = None
        self.info: VehicleInfo | None = None
        self.stats: dict = {}

    def __repr__(self):  # never shows the key
        signed = "signed" if self._signing_key else "unsigned"
        return f"PymavlinkLink({self.url!r}, transport={self.transport!r}, {signed})"

    # ------------------------------------------------------------------ backend boundary
    @contextmanager
    def _io(self, what: str):
        """The one place where backend exceptions become LinkError."""
        try:
            yield
        except (LinkError, KeyboardInterrupt):
            raise
        except (OSError, ValueError, TypeError, struct.error, EOFError) as exc:
            raise LinkError(f"{what} on {self.url}: {type(exc).__name__}: {exc}") from exc
        except Exception as exc:  # serial.SerialException and friends
            raise LinkError(f"{what} on {self.url}: {type(exc).__name__}: {exc}") from exc

    def _open(self):
        with self._io("opening the connection"):
            conn = mavutil.mavlink_connection(
                self.url,
                source_system=self._source[0],
                source_component=self._source[1],
                autoreconnect=False,
            )
        if self._signing_key is not None:
            conn.setup_signing(self._signing_key, sign_outgoing=True, allow_unsigned_callback=None)
            import types

            conn.mav.check_signature = types.MethodType(_verify_first_check_signature, conn.mav)
        raw_write = conn.write

        def write(buf, _raw_write=raw_write):
            tlog = self._tlog
            if tlog is not None:
                tlog.write(buf, outgoing=True)
            return _raw_write(buf)

        conn.write = write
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
                if msg is None:
                    continue
                kind = msg.get_type()
                if kind == "BAD_DATA":
                    continue
                msg._rx_mono = time.monotonic()
                tlog = self._tlog
                if tlog is not None:
                    tlog.write(msg.get_msgbuf(), outgoing=False)
                self._dispatch(msg, kind)
        except Exception as exc:  # reported through is_alive / _check_alive
            if not self._stop.is_set():
                self._reader_error = exc

    def _dispatch(self, msg, kind):
        st = self._state
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT" and st.system_id and src == (st.system_id, st.component_id):
            with self._state_lock:
                st.custom_mode = msg.custom_mode
                st.base_mode = msg.base_mode
                st.last_heartbeat = msg._rx_mono
                st.heartbeat_times.append(msg._rx_mono)
                st.heartbeats += 1
        if st.system_id and src[0] != st.system_id:
            return
        if kind in ("ATTITUDE", "POSITION_TARGET_LOCAL_NED"):
            if msg._rx_mono - self._last_reply_at > REPLY_GAP_S:
                self._reply_gaps.append((self._last_reply_at, msg._rx_mono))
            self._last_reply_at = msg._rx_mono
        for kinds, q in list(self._subscribers):
            if kind in kinds:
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
        try:
            yield entry[1]
        finally:
            self._subscribers.remove(entry)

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

    def _link_gone(self) -> str | None:
        """Why gcs-ilc should give up on the vehicle (silent past ``link_timeout_s``), or None.
        Shorter gaps are outages the vehicle may come back from."""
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

    def _require_link(self, what: str):
        if self._conn is None or self.info is None:
            raise LinkError(f"{what}: not connected (call connect() first)")
        gone = self._link_gone()
        if gone:
            raise LinkError(f"{what}: {gone}")

    # ------------------------------------------------------------------ connect
    def connect(self, timeout_s: float = 10.0) -> VehicleInfo:
        """Wait for an autopilot HEARTBEAT, read AUTOPILOT_VERSION, check MISSION_INT (upload)."""
        if self._conn is None:
            self._open()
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
        src = (hb.get_srcSystem(), hb.get_srcComponent())
        with self._state_lock:
            self._state.system_id, self._state.component_id = src
            self._state.autopilot = hb.autopilot
            self._state.custom_mode = hb.custom_mode
            self._state.base_mode = hb.base_mode
            self._state.last_heartbeat = hb._rx_mono
        self._conn.target_system, self._conn.target_component = src
        if hb.autopilot != mavlink.MAV_AUTOPILOT_PX4:
            raise LinkError(
                f"vehicle {src[0]}/{src[1]} on {self.url}: expected a PX4 autopilot "
                f"(PX4 custom modes), got autopilot {hb.autopilot}"
            )
        version = self._request_autopilot_version()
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
        self.info = VehicleInfo(
            system_id=src[0], component_id=src[1], autopilot="px4", description=description
        )
        return self.info

    def _wait_vehicle_heartbeat(self, q, timeout_s):
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._get(q, deadline - time.monotonic())
            if msg is None:
                if self._reader_error is not None:
                    raise LinkError(f"no vehicle on {self.url}: {self._reader_error}")
                raise LinkError(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s")
            if msg.type != mavlink.MAV_TYPE_GCS and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                return msg

    def _request_autopilot_version(self):
        with self._subscribe("AUTOPILOT_VERSION", "COMMAND_ACK") as q:
            for attempt in range(COMMAND_TRIES):
                self._send_command(
                    mavlink.MAV_CMD_REQUEST_MESSAGE,
                    attempt,
                    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                )
                deadline = time.monotonic() + COMMAND_RETRY_S
                while (msg := self._get(q, deadline - time.monotonic())) is not None:
                    if msg.get_type() == "AUTOPILOT_VERSION":
                        return msg
                    if msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE and msg.result not in (
                        mavlink.MAV_RESULT_ACCEPTED,
                        mavlink.MAV_RESULT_IN_PROGRESS,
                    ):
                        return None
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
        COMMAND_RETRY_S for as long as the vehicle may still come back (``link_timeout_s`` of
        silence). It gives up, with the reason, when COMMAND_TRIES_HEARD tries went unanswered
        while the vehicle's heartbeats were arriving around them, or when the link is gone."""
        me = self._source[0]
        st = self._state
        first = time.monotonic()
        sends: list[float] = []
        with self._subscribe("COMMAND_ACK") as q:
            while True:
                sent = time.monotonic()
                self._send_command(command, min(len(sends), 255), *params)
                sends.append(sent)
                deadline = sent + COMMAND_RETRY_S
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
                            return
                        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
                            deadline = time.monotonic() + COMMAND_RETRY_S
                            continue
                        raise VehicleRefused(what, _result_name(msg.result))
                    if done is not None and done():
                        return
                    if time.monotonic() >= deadline:
                        break
                heard = sum(self._heard_around(t) for t in sends)
                took = time.monotonic() - first
                tries = f"{len(sends)} tries over {took:.1f} s"
                if heard >= COMMAND_TRIES_HEARD:
                    raise LinkError(
                        f"{what}: no COMMAND_ACK from vehicle {st.system_id}/{st.component_id} "
                        f"({tries}; {heard} of them sent while its heartbeats were arriving)"
                    )
                gone = self._link_gone()
                if gone:
                    raise LinkError(f"{what}: no COMMAND_ACK ({tries}): {gone}")

    def _set_mode(self, custom_mode: int, what: str):
        main, sub = wire.px4_mode_of(custom_mode)
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._armed():
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        self._command(what, mavlink.MAV_CMD_DO_SET_MODE, flags, main, sub)
        self._note_mode(custom_mode)

    def _note_mode(self, custom_mode: int):
        self._mode_set, self._mode_set_at = custom_mode, time.monotonic()

    def _arm(self):
        self._command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, done=self._armed)

    def _send_setpoint(self, heading_deg: float):
        st = self._state
        self._send(
            "set_position_target_local_ned",
            0,
            st.system_id,
            st.component_id,
            mavlink.MAV_FRAME_LOCAL_NED,
            0x9F8,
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
            0.0,
        )
        self._last_setpoint_at = time.monotonic()

    # ------------------------------------------------------------------ lockstep stepping
    def _rtt_p90(self) -> float | None:
        if not self._step_rtt_s:
            return None
        rtts = sorted(self._step_rtt_s[-200:])
        return rtts[int(0.9 * (len(rtts) - 1))]

    # A premature step timeout only costs a clock probe here (never a doubled step).
    MIN_STEP_TIMEOUT_S = 0.01

    def _step_timeout(self) -> float:
        rtt = self._rtt_p90()
        floor = self.MIN_STEP_TIMEOUT_S
        return max(floor, 0.05) if rtt is None else max(floor, 4.0 * rtt)

    def _mission_timeout(self) -> float:
        """Per-message timeout of the mission protocol: MAVLink's 0.5 s, shortened to 8 round
        trips (not below 30 ms) once round trips were measured on this link."""
        rtt = self._rtt_p90()
        return MISSION_RETRY_S if rtt is None else min(MISSION_RETRY_S, max(0.03, 8.0 * rtt))

    def _lockstep_step(
        self, q, steps: _Steps, heading_deg: float, stats: dict, give_up_s: float
    ) -> tuple[int | None, bool]:
        """Send one setpoint and wait until the vehicle stepped on it (ATTITUDE or the echo of a
        step newer than the last). When neither comes back in time, first ask for the current
        ATTITUDE (REQUEST_MESSAGE, which does not step the vehicle): newer than the last step,
        the step happened and only its reports were lost; not newer, the setpoint was lost and
        is sent again. So a setpoint is retransmitted only when it did not arrive. Returns (step
        time, retransmitted) or (None, ...) when the vehicle gave no step within ``give_up_s``."""
        last = self._last_step_ms if self._last_step_ms is not None else -1
        give_up = time.monotonic() + give_up_s
        retransmitted = False
        probed = False
        sent = time.monotonic()
        self._send_setpoint(heading_deg)
        deadline = sent + self._step_timeout()
        while True:
            msg = self._get(q, min(deadline, give_up) - time.monotonic())
            now = time.monotonic()
            if msg is None:
                if now >= give_up:
                    return None, retransmitted
                probed = self._probe_clock()
                if not probed:  # no way to ask: send again (may step twice; detected later)
                    self._send_setpoint(heading_deg)
                    retransmitted = True
                    stats["retransmits"] = stats.get("retransmits", 0) + 1
                else:
                    stats["probes"] = stats.get("probes", 0) + 1
                deadline = now + self._step_timeout()
                continue
            t = steps.feed(msg)
            if t is None:
                continue
            if t > last:
                if not retransmitted and not probed:
                    self._step_rtt_s.append(now - sent)
                self._last_step_ms = t
                return t, retransmitted
            if probed and msg.get_type() == "ATTITUDE":
                # the vehicle's clock has not moved: the setpoint was lost
                probed = False
                self._send_setpoint(heading_deg)
                retransmitted = True
                stats["retransmits"] = stats.get("retransmits", 0) + 1
                deadline = now + self._step_timeout()

    def _probe_clock(self) -> bool:
        """Ask for the vehicle's current ATTITUDE (does not step it); False if not possible."""
        self._send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_ATTITUDE)
        return True

    def _recover_missing(
        self, q, steps: _Steps, t0_ms, ts_ms: float, until: int, stats: dict
    ) -> None:
        """Ask again for the ATTITUDE / POSITION_TARGET_LOCAL_NED of trial steps that did not
        arrive: MAV_CMD_REQUEST_MESSAGE with p2 = the step's ``time_boot_ms``, pipelined, a few
        rounds. This is a sitl-mock extension for lossy links (``docs/sitl-mock.md``); a vehicle
        without it answers with its current message, whose time matches no missing step, so
        nothing lands on the grid that was not that step's report."""
        if t0_ms is None or until <= 0:
            return
        asked = got = 0
        for attempt in range(5):
            want = []
            for k in range(until):
                t = round(t0_ms + k * ts_ms)
                if t not in steps.heading and t not in steps.heading_e7:
                    want.append((mavlink.MAVLINK_MSG_ID_ATTITUDE, t))
                if t not in steps.target:
                    want.append((mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, t))
            if not want:
                break
            before = len(steps.heading) + len(steps.target)
            for msg_id, t in want:
                self._send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, attempt, msg_id, float(t))
            asked += len(want)
            rtt = self._rtt_p90() or 0.05
            self._drain(q, steps, linger_s=max(0.03, 8.0 * rtt))
            gained = len(steps.heading) + len(steps.target) - before
            got += gained
            if gained == 0 and attempt >= 1:
                break
        if asked:
            stats["reports_requested_again"] = asked
            stats["reports_recovered"] = got

    def _drain(self, q, steps: _Steps, linger_s: float = 0.0):
        end = time.monotonic() + linger_s
        while (msg := self._get(q, end - time.monotonic())) is not None:
            steps.feed(msg)

    # ------------------------------------------------------------------ rest
    def rest_at(
        self, heading_deg: float, tolerance_deg: float, samples: int, timeout_s: float
    ) -> float:
        """Arm if needed, prime two setpoints, DO_SET_MODE OFFBOARD, and keep streaming
        ``heading_deg`` until ``samples`` consecutive steps that used it as their target (by the
        echo) each changed the heading by less than ``tolerance_deg``."""
        self._require_link("rest_at")
        deadline = time.monotonic() + timeout_s
        ts = self.sample_time_s
        if not self._armed():
            self._arm()
        steps = _Steps()
        judged: set[int] = set()
        last_h: float | None = None
        settled = 0
        sent = 0
        asked_offboard = -math.inf
        denials = fallbacks = 0
        next_send = time.monotonic()
        with self._subscribe("ATTITUDE", "POSITION_TARGET_LOCAL_NED") as q:
            while True:
                now = time.monotonic()
                if now > deadline:
                    raise LinkError(
                        f"rest_at {heading_deg:.3f} deg: not settled within "
                        f"{timeout_s:g} s (last heading "
                        f"{last_h if last_h is not None else float('nan'):.4f} deg)"
                    )
                gone = self._link_gone()
                if gone:
                    raise LinkError(f"rest_at: {gone}")
                if self.lockstep:
                    give_up = min(LINK_TIMEOUT_S, max(0.05, deadline - now))
                    t, _ = self._lockstep_step(q, steps, heading_deg, {}, give_up)
                    if t is None and self._silent_between(now, time.monotonic()):
                        settled = 0  # an outage: keep stepping until the vehicle is back
                        continue
                    if t is None:
                        raise LinkError(
                            f"rest_at: the vehicle made no step on our setpoints for "
                            f"{give_up:.1f} s (lockstep): setpoints refused or lost"
                        )
                    sent += 1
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
                        # link): prime again and ask for OFFBOARD again, a few times.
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
                    settled = 0
                    continue
                times = steps.times()
                latest = times[-1] if times else None
                for t in times:
                    if t in judged or (
                        t == latest and not (t in steps.heading and t in steps.target)
                    ):
                        continue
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

    def _drain_until(self, q, steps, until: float):
        while (msg := self._get(q, until - time.monotonic())) is not None:
            steps.feed(msg)

    # ------------------------------------------------------------------ trials
    def fly_trial(
        self,
        commands_deg: np.ndarray,
        sample_time_s: float,
        progress: ProgressCallback | None = None,
    ) -> TrialRecord:
        commands = np.asarray(commands_deg, dtype=float)
        if commands.ndim != 1 or commands.size == 0 or not np.all(np.isfinite(commands)):
            raise ValueError(
                f"commands_deg: expected a non-empty 1-D finite array, got shape {commands.shape}"
            )
        self._require_link("fly_trial")
        self.sample_time_s = float(sample_time_s)
        stats: dict = {
            "transport": self.transport,
            "lockstep": self.lockstep,
            "pilot_took_over": False,
        }
        start = time.monotonic()
        try:
            if self.transport == "upload":
                record = self._fly_upload(commands, stats, progress)
            else:
                record = self._fly_stream(commands, stats, progress)
        finally:
            if self._tlog is not None:
                self._tlog.flush()
        record.stats["wall_s"] = time.monotonic() - start
        self.last_record = record
        return record

    def _mode_after(self, since: float) -> int | None:
        """The vehicle's mode from a heartbeat received after ``since`` (monotonic), else None."""
        with self._state_lock:
            if self._state.last_heartbeat > since:
                return self._state.custom_mode
        return None

    # upload -----------------------------------------------------------
    def _items(self, commands: np.ndarray):
        st = self._state
        return [
            (
                st.system_id,
                st.component_id,
                k,
                mavlink.MAV_FRAME_MISSION,
                mavlink.MAV_CMD_CONDITION_YAW,
                int(k == 0),
                1,
                wire.heading_to_param1_deg(c),
                0.0,
                0.0,
                0.0,
                wire.heading_to_item_x(c),
                0,
                0.0,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
            for k, c in enumerate(commands)
        ]

    def upload_mission(self, items) -> dict:
        """MISSION_COUNT, answer each MISSION_REQUEST_INT, until MISSION_ACK. Returns stats."""
        st = self._state
        n = len(items)
        t_start = time.monotonic()
        resent = 0
        with self._subscribe("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK") as q:
            last_sent = (
                "mission_count",
                st.system_id,
                st.component_id,
                n,
                mavlink.MAV_MISSION_TYPE_MISSION,
                0,
            )
            self._send(*last_sent)
            tries = 0
            quiet_since = time.monotonic()
            requested = set()
            while True:
                msg = self._get(q, self._mission_timeout())
                if msg is None:
                    tries += 1
                    if (
                        tries >= MISSION_TRIES
                        and time.monotonic() - quiet_since >= MISSION_PATIENCE_S
                    ):
                        what = f"item {max(requested) + 1}" if requested else "MISSION_COUNT"
                        raise LinkError(
                            f"mission upload: vehicle silent after {what} ({MISSION_TRIES} tries)"
                        )
                    self._send(*last_sent)
                    resent += 1
                    continue
                if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
                    continue
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == mavlink.MAV_MISSION_ACCEPTED and len(requested) == n:
                        break
                    if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                        continue  # an ACK for an older transfer
                    raise VehicleRefused("mission upload", _mission_result_name(msg.type))
                seq = msg.seq
                if not 0 <= seq < n:
                    continue
                tries = 0
                quiet_since = time.monotonic()
                if seq in requested:
                    resent += 1
                requested.add(seq)
                last_sent = ("mission_item_int", *items[seq])
                self._send(*last_sent)
        return {"upload_s": time.monotonic() - t_start, "upload_resent": resent}

    def download_mission(self) -> list:
        """MISSION_REQUEST_LIST, then each MISSION_REQUEST_INT; returns the items as tuples in
        the order of :meth:`_items`."""
        st = self._state
        with self._subscribe("MISSION_COUNT", "MISSION_ITEM_INT") as q:

            def ask(request, accept):
                start, tries = time.monotonic(), 0
                while tries < MISSION_TRIES or time.monotonic() - start < MISSION_PATIENCE_S:
                    tries += 1
                    self._send(*request)
                    deadline = time.monotonic() + self._mission_timeout()
                    while (m := self._get(q, deadline - time.monotonic())) is not None:
                        if accept(m):
                            return m
                raise LinkError(
                    f"mission download: no answer to {request[0]} after {MISSION_TRIES} tries"
                )

            mt = mavlink.MAV_MISSION_TYPE_MISSION
            count = ask(
                ("mission_request_list", st.system_id, st.component_id, mt),
                lambda m: m.get_type() == "MISSION_COUNT" and getattr(m, "mission_type", 0) == mt,
            ).count
            items = []
            for seq in range(count):
                m = ask(
                    ("mission_request_int", st.system_id, st.component_id, seq, mt),
                    lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s,
                )
                items.append(item_tuple(m, st.system_id, st.component_id))
            self._send(
                "mission_ack", st.system_id, st.component_id, mavlink.MAV_MISSION_ACCEPTED, mt, 0
            )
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

    def _fly_upload(self, commands, stats, progress) -> TrialRecord:
        n = len(commands)
        ts_ms = self.sample_time_s * 1000.0
        reasons: list[str] = []
        try:
            self._before_upload()
            self._upload_verified(self._items(commands), stats)
        except VehicleRefused:
            raise
        except LinkError as exc:
            problem = self._link_problem()
            reason = problem or f"mission upload failed: {exc}"
            return build_record(_Steps(), None, commands, ts_ms, [reason], stats, False)
        steps = _Steps()
        kinds = ("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "NAMED_VALUE_INT", "MISSION_ITEM_REACHED")
        if self.lockstep:
            wall_budget = 3.0 + n * 0.005
        else:
            wall_budget = 3.0 + n * self.sample_time_s
        with self._subscribe(*kinds) as q:
            try:
                self._start_mission(n, done=lambda: (self._drain(q, steps), bool(steps.markers))[1])
            except VehicleRefused:
                raise
            except LinkError as exc:
                return build_record(
                    steps, None, commands, ts_ms, [self._link_problem() or str(exc)], stats, False
                )
            started = time.monotonic()
            self._note_mode(wire.CUSTOM_MODE_MISSION)
            deadline = started + wall_budget
            ended_at = None
            last_progress = -1
            while True:
                now = time.monotonic()
                msg = self._get(q, 0.02)
                if msg is not None:
                    steps.feed(msg)
                t0 = self._upload_t0(steps, ts_ms)
                if t0 is not None:
                    last_t = t0 + (n - 1) * ts_ms
                    done_markers = max(steps.markers)
                    if progress is not None and done_markers != last_progress:
                        last_progress = done_markers
                        progress(min(done_markers + 1, n), n)
                    if (n - 1) in steps.markers and any(
                        abs(t - last_t) < 1.5 for t in steps.heading
                    ):
                        break
                if ended_at is None and (steps.item_reached >= n - 1 or (n - 1) in steps.markers):
                    ended_at = now
                if ended_at is not None and now - ended_at > 0.2 + 5 * self.sample_time_s:
                    break  # the end was seen, the last samples were lost
                mode = self._mode_after(started)
                if mode is not None and mode not in (
                    wire.CUSTOM_MODE_MISSION,
                    wire.CUSTOM_MODE_LOITER,
                ):
                    stats["pilot_took_over"] = True
                    reasons.append(
                        f"pilot took over: vehicle switched to "
                        f"{wire.px4_mode_name(mode)} during the trial"
                    )
                    break
                if mode == wire.CUSTOM_MODE_LOITER and ended_at is None:
                    ended_at = now  # playback over; collect stragglers, then judge coverage
                problem = self._link_problem()
                if problem:
                    reasons.append(problem)
                    break
                if now > deadline:
                    reasons.append(f"trial did not end within {wall_budget:.1f} s wall")
                    break
            self._drain(q, steps)
            if not stats["pilot_took_over"] and self.recover_missing:
                self._recover_missing(q, steps, self._upload_t0(steps, ts_ms), ts_ms, n, stats)
        if not stats["pilot_took_over"]:
            self._note_mode(wire.CUSTOM_MODE_LOITER)  # the vehicle holds after the last item
        t0 = self._upload_t0(steps, ts_ms)
        if t0 is None and not reasons:
            reasons.append("no start marker (ilc_seq) received")
        elif t0 is not None and self._markers_disagree(steps, t0, ts_ms):
            reasons.append("start markers (ilc_seq) disagree on the trial's start time")
        stats["markers_seen"] = len(steps.markers)
        stats["vehicle_t0_ms"] = t0
        if progress is not None:
            progress(n, n)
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

    def _start_mission(self, n: int, done) -> None:
        """MAV_CMD_MISSION_START from item 0 to n - 1; ``done()`` tells it started anyway."""
        self._command("start mission", mavlink.MAV_CMD_MISSION_START, 0, n - 1, done=done)

    def _before_lockstep_stream(self, q) -> None:
        """Hook: what a backend must do just before the first setpoint of a lockstep stream
        trial (nothing here: only our setpoints step the vehicle)."""

    def _before_upload(self) -> None:
        """Hook: what a backend must stop before a mission plays (nothing here)."""

    @staticmethod
    def _upload_t0(steps: _Steps, ts_ms: float) -> float | None:
        if not steps.markers:
            return None
        k = min(steps.markers)
        return steps.markers[k] - k * ts_ms

    @staticmethod
    def _markers_disagree(steps: _Steps, t0: float, ts_ms: float) -> bool:
        return any(
            abs(t - (t0 + k * ts_ms)) > min(1.5, ts_ms / 4) for k, t in steps.markers.items()
        )

    # stream -----------------------------------------------------------
    def _fly_stream(self, commands, stats, progress) -> TrialRecord:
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
        if (
            time.monotonic() - self._last_setpoint_at > 0.5
            or self._fresh_mode() != wire.CUSTOM_MODE_OFFBOARD
        ):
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
        with self._subscribe("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "NAMED_VALUE_INT") as q:
            self._before_lockstep_stream(q)
            self._drain(q, steps)
            started = time.monotonic()
            for k, c in enumerate(commands):
                t, _ = self._lockstep_step(q, steps, c, stats, LINK_TIMEOUT_S)
                if t is None:
                    if not self._judge_mode_change(reasons, stats, time.monotonic() - last_reply):
                        reasons.append(
                            self._link_problem()
                            or f"link lost: no vehicle step for setpoint {k} "
                            f"within {LINK_TIMEOUT_S:g} s"
                        )
                    break
                gap = time.monotonic() - last_reply
                gaps.append(gap)
                last_reply = time.monotonic()
                if t0 is None:
                    t0 = t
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
                if progress is not None and (k % 10 == 0 or k == n - 1):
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

    # ------------------------------------------------------------------ hold / close / tlog
    def hold(self) -> None:
        try:
            if self._conn is not None and self.info is not None:
                self._set_mode(wire.CUSTOM_MODE_LOITER, "set mode AUTO.LOITER")
        except Exception:  # never raises, by contract
            pass

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=1.0)
        self._threads.clear()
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
