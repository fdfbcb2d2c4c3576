"""The pymavlink backend: any mavutil connection, upload and stream transports, signing, tlog.

:class:`PymavlinkLink` is assembled from one part per MAVLink service, each in its own file:

* ``connection.py``: the mavutil link, the reader and heartbeat threads, the vehicle's identity
  (and its autopilot profile, ``profiles.py``), mode and liveness; backend exceptions become
  :class:`LinkError` there only (``_io``);
* ``commands.py``: COMMAND_LONG with retries and ACKs, modes in the profile's encoding, arming;
* ``mission_transfer.py``: the mission protocol both ways, with verification;
* ``upload.py``: the upload transport (the ideal vehicle's onboard player);
* ``players.py``: the upload transport on PX4 / ArduPilot (the companion and Lua players);
* ``offboard.py``: the ideal vehicle's setpoint stream, lockstep stepping, resting;
* ``telemetry.py``: the ideal vehicle's per-step reports on the trial's grid, echo checks;
* ``clock.py``, ``flight_ops.py``, ``real_stream.py``: a real autopilot's clock (TIMESYNC),
  start / takeoff / landing with checked telemetry rates, and hover-point stream trials aligned
  by interpolation (``alignment.py``).

Threads: one reader (parses everything the vehicle sends, tracks its heartbeat and mode, hands
messages to whoever subscribed) and one heartbeat sender (1 Hz, wall clock). Everything that
commands the vehicle runs in the caller's thread; all sends go through one lock, so sequence
numbers and signing timestamps stay in order. Wire details: ``docs/vehicle-protocol.md``.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import select
import socket
import threading
import time
from collections import deque

import numpy as np

from gcs_ilc.errors import PilotTookOver
from gcs_ilc.link import profiles, wire
from gcs_ilc.link.base import ProgressCallback, TrialRecord, VehicleInfo, VehicleLink
from gcs_ilc.link.clock import VehicleClock
from gcs_ilc.link.commands import CommandService, SortedDeque
from gcs_ilc.link.connection import (  # noqa: F401
    ConnectionService,
    _VehicleState,
    _verify_first_check_signature,
)
from gcs_ilc.link.flight_ops import FlightOps
from gcs_ilc.link.mav import (
    GIVE_UP_S,
    HEARTBEAT_PERIOD_S,
    mavutil,
)
from gcs_ilc.link.mavparse import parse_datagram
from gcs_ilc.link.mission_transfer import MissionTransferService, item_tuple  # noqa: F401
from gcs_ilc.link.offboard import OffboardStream
from gcs_ilc.link.players import PlayerTransport
from gcs_ilc.link.real_stream import RealStream
from gcs_ilc.link.telemetry import TelemetryService, _Steps, build_record  # noqa: F401
from gcs_ilc.link.tlog import TlogWriter
from gcs_ilc.link.upload import UploadTransport

VEHICLE_LISTEN_S = 1.5 * HEARTBEAT_PERIOD_S  # after the first autopilot heartbeat: any other?


class PymavlinkLink(
    ConnectionService,
    CommandService,
    MissionTransferService,
    UploadTransport,
    PlayerTransport,
    OffboardStream,
    RealStream,
    FlightOps,
    VehicleClock,
    TelemetryService,
    VehicleLink,
):
    """A PX4, ArduCopter or sitl-mock ideal vehicle over any mavutil connection string; what
    differs between them is its :attr:`profile` (chosen at connect)."""

    def __init__(
        self,
        url: str,
        transport: str = "upload",
        signing_key: bytes | None = None,
        lockstep: bool | None = False,
        sample_time_s: float = 0.1,
        source_system: int = 255,
        source_component: int = 190,
        verify: str = "changed",
        link_timeout_s: float = GIVE_UP_S,
        player: str = "auto",
        system_id: int | None = None,
    ):
        if transport not in ("upload", "stream"):
            raise ValueError(f"transport: expected 'upload' or 'stream', got {transport!r}")
        if verify not in ("changed", "always", "never"):
            raise ValueError(f"verify: expected 'changed', 'always' or 'never', got {verify!r}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing key: expected 32 bytes, got {len(signing_key)}")
        self.url = url
        self.transport = transport
        self.player = player
        self.lockstep = bool(lockstep)
        self._clock_from_vehicle = lockstep is None  # measured at connect (clock_rate.py)
        self.clock_rate = None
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
        self._reader_wake: tuple[int, int] | None = None  # the UDP reader's pipe (close)
        self._reader_wake_lock = threading.Lock()
        self._latest_yaw_rad: float | None = None  # the last ATTITUDE.yaw (reader thread)
        self._refused_signatures = 0  # frames our signing check refused (reader thread)
        self._id_clash: tuple[int, int] | None = None  # a GCS heartbeat with our ids, heard
        self.id_clash_listen_s = 0.0  # connect listens this long after opening (flight.py)
        self.system_id = None if system_id is None else int(system_id)  # the vehicle's, or any
        self._autopilots_heard: dict[int, int] = {}  # system id -> component (reader thread)
        self.vehicle_listen_s = VEHICLE_LISTEN_S  # no system_id: hear the link this long
        self.receive_buffer_bytes = 0  # SO_RCVBUF the kernel granted (connect)
        self._tlog: TlogWriter | None = None
        self._verified_items: list | None = None
        self._last_step_ms: int | None = None
        self._last_step_rx: float | None = None
        # the last round trips (bounded: a soak), kept sorted for their p90 (_rtt_p90)
        self._step_rtt_s: deque = SortedDeque(maxlen=200)
        self._boot_ms_max = -1  # the largest time_boot_ms our vehicle reported
        self._rebooted: str | None = None  # why we think it rebooted (its clock went back)
        self._history_asked: set[int] = set()  # time_boot_ms of past reports asked for again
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
        self.profile: profiles.AutopilotProfile | None = None  # set by connect()
        self.hover = None  # a real autopilot: the hover point of the campaign (prepare)
        self.pilot_has_control = False  # a pilot took over: never command the vehicle again
        self.capabilities: int | None = None  # AUTOPILOT_VERSION.capabilities (connect)

    def __repr__(self):  # never shows the key
        signed = "signed" if self._signing_key else "unsigned"
        return f"PymavlinkLink({self.url!r}, transport={self.transport!r}, {signed})"

    # ------------------------------------------------------------------ reader thread
    def _reader(self):
        """The reader thread on a UDP link (``mavutil.mavudp``): each datagram read once and
        all its frames parsed together (``parse_buffer``), its messages then handled by
        :meth:`ConnectionService._received_datagram` as the generic reader handles each
        (``post_message`` first, as ``recv_match`` does, then :meth:`_received`), their .tlog
        records written together. pymavlink's ``recv_match`` returns one message per call, and
        each call reads the socket again (a failed ``recvfrom`` and its exception for every
        frame after the first of a datagram): the sitl-mock sends a lockstep step's reports
        in one datagram of several frames. The same messages, in the same order, with the
        same bookkeeping; other connections (TCP, serial) keep ``recv_match``. A datagram of
        whole unsigned MAVLink 2 frames is parsed by ``mavparse.parse_datagram`` (the same
        messages as ``parse_buffer`` in one pass), anything else by ``parse_buffer``.

        The datagram is read into one buffer kept for the thread's life (``recvfrom_into``), both
        parsers copying what they keep. ``recvfrom(65535)`` allocated 64 KiB per call (the
        failed ones too) and shrank it to the datagram, and here the last datagram was still
        alive while the next call allocated: malloc's heap grew by 1.1 to 1.7 MB of free space
        per 100 soak trials (BENCHMARKS.md, Soak, 2026-12-18 03:49)."""
        conn = self._conn
        sock = getattr(conn, "port", None)
        if not isinstance(conn, mavutil.mavudp) or not isinstance(sock, socket.socket):
            return super()._reader()
        buf = bytearray(mavutil.UDP_MAX_PACKET_LEN)  # mavudp.recv's size
        view = memoryview(buf)
        stop = self._stop
        wake = os.pipe()  # close() writes to it: the select returns at once
        with self._reader_wake_lock:
            self._reader_wake = wake
        try:
            while not stop.is_set():
                try:
                    n, addr = sock.recvfrom_into(buf)
                except (BlockingIOError, InterruptedError):
                    select.select([sock, wake[0]], [], [], 0.05)
                    continue
                except ConnectionRefusedError:  # as mavudp.recv: an ICMP, nothing to read
                    continue
                if conn.udp_server:  # what mavudp.recv keeps of the sender
                    conn.clients.add(addr)
                    conn.clients_last_alive[addr] = time.time()
                elif conn.broadcast:
                    conn.last_address = addr
                data = view[:n]
                if conn.first_byte:
                    conn.auto_mavlink_version(data)
                msgs = parse_datagram(conn.mav, data)
                if msgs is not None:
                    self._received_datagram(conn, msgs, plain=True)
                else:
                    self._received_datagram(conn, conn.mav.parse_buffer(data) or (), plain=False)
        except Exception as exc:  # reported through is_alive / _check_alive
            if not stop.is_set():
                self._reader_error = exc
        finally:
            with self._reader_wake_lock:  # not while close() writes to it
                if self._reader_wake is wake:
                    self._reader_wake = None
                for fd in wake:
                    os.close(fd)

    def close(self) -> None:
        """:meth:`ConnectionService.close`, the UDP reader woken first: it waited out its
        select's 50 ms before it saw the stop (at every close, the end of each campaign)."""
        self._stop.set()
        with self._reader_wake_lock:
            if self._reader_wake is not None:
                with contextlib.suppress(OSError):  # full: a byte is there already
                    os.write(self._reader_wake[1], b"\0")
        super().close()

    # ------------------------------------------------------------------ trials
    def _with_heading(self, progress):
        """``progress(done, total)`` as the transports call it, plus the latest heading the
        vehicle reported (ATTITUDE.yaw, wrapped degrees; None before any)."""

        def report(done, total):
            yaw = self._latest_yaw_rad
            progress(done, total, None if yaw is None else wire.yaw_rad_to_heading_deg(yaw))

        return report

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
        if progress is not None:
            progress = self._with_heading(progress)
        try:
            if self.transport == "upload" and self.profile.real:
                record = self._fly_player(commands, stats, progress)
            elif self.transport == "upload":
                record = self._fly_upload(commands, stats, progress)
            else:
                record = self._fly_stream(commands, stats, progress)
        finally:
            if self._tlog is not None:
                self._tlog.flush()
        record.stats["wall_s"] = time.monotonic() - start
        for key, count in (self._signing_counts() or {}).items():
            record.stats[f"signing_{key}"] = count
        if record.stats.get("pilot_took_over"):
            self.pilot_has_control = True
        self.last_record = record
        return record

    def _signing_counts(self) -> dict | None:
        """With signing on, the frames received since connect by how the check judged them
        (cumulative; pymavlink's counters): kept in each trial's ``link`` stats so a run folder
        shows what was refused. pymavlink counts a badly signed frame in both ``badsig_count``
        and ``reject_count``, so the unsigned ones are their difference."""
        if self._signing_key is None:
            return None
        signing = getattr(getattr(self._conn, "mav", None), "signing", None)
        if signing is None:
            return None
        return {
            "good_signature": int(signing.goodsig_count),
            "bad_signature_or_replayed": int(signing.badsig_count),
            "unsigned_refused": int(signing.reject_count - signing.badsig_count),
        }

    def rest_at(self, heading_deg, tolerance_deg, samples, timeout_s) -> float:
        try:
            return super().rest_at(heading_deg, tolerance_deg, samples, timeout_s)
        except PilotTookOver:
            self.pilot_has_control = True
            raise

    # ------------------------------------------------------------------ hold / close / tlog
    def hold(self) -> None:
        """Leave the vehicle holding, unless a pilot took it over: then nothing is sent (gcs-ilc
        never takes control back)."""
        if self.pilot_has_control:
            return
        try:
            if self._conn is not None and self.info is not None:
                p = self.profile
                self._set_mode(p.hold_mode, f"set mode {p.mode_name(p.hold_mode)}")
        except Exception:  # never raises, by contract
            pass

    # ------------------------------------------------------------------ campaign start / end
    def prepare(self, start: str, takeoff_altitude_m, sample_time_s: float) -> str | None:
        """A real autopilot: rates, start rule, takeoff, hover point (:class:`FlightOps`). The
        ideal vehicle needs none of it (None)."""
        if self.profile is None or not self.profile.real:
            return None
        self._require_link("prepare")
        return FlightOps.prepare(self, start, takeoff_altitude_m, sample_time_s)

    def land(self) -> str | None:
        if self.profile is None or not self.profile.real:
            return None
        self._require_link("land")
        return FlightOps.land(self)
