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
import queue
import threading
import time
from collections import deque

import numpy as np

from gcs_ilc.link import profiles
from gcs_ilc.link.base import ProgressCallback, TrialRecord, VehicleInfo, VehicleLink
from gcs_ilc.link.clock import VehicleClock
from gcs_ilc.link.commands import CommandService
from gcs_ilc.link.connection import (  # noqa: F401
    ConnectionService,
    _VehicleState,
    _verify_first_check_signature,
)
from gcs_ilc.link.flight_ops import FlightOps
from gcs_ilc.link.mav import (
    GIVE_UP_S,
)
from gcs_ilc.link.mission_transfer import MissionTransferService, item_tuple  # noqa: F401
from gcs_ilc.link.offboard import OffboardStream
from gcs_ilc.link.real_stream import RealStream
from gcs_ilc.link.telemetry import TelemetryService, _Steps, build_record  # noqa: F401
from gcs_ilc.link.tlog import TlogWriter
from gcs_ilc.link.upload import UploadTransport


class PymavlinkLink(
    ConnectionService,
    CommandService,
    MissionTransferService,
    UploadTransport,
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
        self.profile: profiles.AutopilotProfile | None = None  # set by connect()
        self.hover = None  # a real autopilot: the hover point of the campaign (prepare)

    def __repr__(self):  # never shows the key
        signed = "signed" if self._signing_key else "unsigned"
        return f"PymavlinkLink({self.url!r}, transport={self.transport!r}, {signed})"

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

    # ------------------------------------------------------------------ hold / close / tlog
    def hold(self) -> None:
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
