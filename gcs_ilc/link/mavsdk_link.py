"""The MAVSDK backend: the real ``mavsdk`` package (4.x, ctypes over libcmavsdk).

What MAVSDK does here: discovery and heartbeats (``Mavsdk``/``System``), arming (``Action``),
offboard with ``set_position_ned(PositionNedYaw(0, 0, 0, yaw_deg))`` (``Offboard``),
``MissionRaw.start_mission``, and the messages both ways (``MavlinkDirect``). The trial logic
(resting, pacing, alignment, validity) and the mission protocol are the pymavlink backend's,
on top of these primitives, so both backends judge trials alike.

Choices and limits, stated once:

* Alignment uses the raw ATTITUDE, POSITION_TARGET_LOCAL_NED and NAMED_VALUE_INT "ilc_seq"
  from ``MavlinkDirect`` with their ``time_boot_ms``. ``Telemetry.attitude_euler`` carries the
  same time (``timestamp_us = time_boot_ms * 1000``) but its ``yaw_deg`` is a float32 in
  degrees, a second rounding of the float32 radians (up to 1.5e-5 deg near +-180), so the raw
  yaw is taken instead.
* In real time ``PositionNedYaw.yaw_deg`` is a float32 in degrees, converted to radians inside
  MAVSDK: the setpoint the vehicle receives differs from the command by up to about 1.5e-5 deg
  near +-180 (the pymavlink stream, and this one in lockstep, send float32 radians: 7e-6 deg).
  The echo shows what was used.
* MAVSDK's ``Offboard`` re-sends the last setpoint every 50 ms after the latest
  ``set_position_ned``. In lockstep each setpoint advances the vehicle a step, so a re-send would
  be a step the trial never commanded, whenever the ground station took 50 ms (a loaded
  machine). In lockstep, on every personality (sitl-mock's ideal vehicle and px4), the
  stream and the rest therefore go out through ``MavlinkDirect``, each setpoint once (the ideal
  vehicle's yaw-only form, or the hover point and yaw: float32 radians, as the pymavlink link
  sends them), and modes are asked for with MAV_CMD_DO_SET_MODE: ``Offboard`` is never
  started, and the vehicle steps on the trial's setpoints alone whatever the machine's timing.
  In real time ``Offboard`` streams (its re-sends are PX4's proof of life); before an upload
  trial it is stopped (``Offboard.stop()``, which also ends the re-sending).
* The clock probe (REQUEST_MESSAGE ATTITUDE) and the requests for lost step reports are
  COMMAND_LONGs sent through ``MavlinkDirect`` (MAVSDK has no call for them); their ACKs are
  not waited for.
* The mission upload and its verifying download are gcs-ilc's mission protocol
  (``mission_transfer.py``: retries sized from the link, a transfer started again when the
  vehicle dropped it) through ``MavlinkDirect``, not ``MissionRaw``'s. MissionRaw's upload never
  sends an item again (it waits for the vehicle to ask again) and gives up once an item was
  asked for again, or its 0.5 s timeout passed, 5 times in a row (MAVSDK's
  ``MavlinkMissionTransferClient``, ``retries = 5``); its download asks again only after that
  timeout. At 10 % loss a 600-item upload gave up (MAVSDK TIMEOUT) in each of 3 seeds, and the
  one recorded before took 70 s, its download 75 s (BENCHMARKS.md, "Upload").
* No MAVLink 2 signing in MAVSDK: a signing key is refused before anything is sent.
* UDP URLs (``udpin://``, ``udpout://``) run over MAVSDK's ``raw://`` connection with the
  socket here, so the .tlog holds the exact packets both ways; other URLs are given to MAVSDK
  as they are and then ``set_tlog`` records nothing (a warning is logged).
"""

from __future__ import annotations

import ctypes
import functools
import inspect
import json
import logging
import math
import socket
import threading
import time
from contextlib import contextmanager
from urllib.parse import urlsplit

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link import profiles, wire
from gcs_ilc.link.base import VehicleInfo
from gcs_ilc.link.connection import enlarge_receive_buffer, is_autopilot_heartbeat
from gcs_ilc.link.mav import GIVE_UP_S, LINK_TIMEOUT_S
from gcs_ilc.link.pymavlink_link import PymavlinkLink
from gcs_ilc.link.real_stream import RealStream
from gcs_ilc.link.tlog import split_packets

log = logging.getLogger(__name__)

NO_SIGNING = "mavsdk backend has no MAVLink 2 signing; use --backend pymavlink"
_MESSAGES = (
    "HEARTBEAT",
    "ATTITUDE",
    "POSITION_TARGET_LOCAL_NED",
    "NAMED_VALUE_INT",
    "MISSION_ITEM_REACHED",
    "COMMAND_ACK",
    # a real PX4: its identity, the clock, start / takeoff / landing, parameters
    "AUTOPILOT_VERSION",
    "TIMESYNC",
    "PING",  # the reply that closes a lockstep clock probe (real_stream._send_probe)
    "LOCAL_POSITION_NED",
    "EXTENDED_SYS_STATE",
    "GLOBAL_POSITION_INT",
    "HOME_POSITION",
    "STATUSTEXT",
    "PARAM_VALUE",
    # the mission protocol (gcs-ilc's transfer: mission_transfer.py)
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_ACK",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
)
NO_ARDUPILOT = (
    "the mavsdk backend flies PX4 only: MAVSDK's offboard and action calls for ArduPilot were "
    "not verified against ArduCopter's GUIDED mode here; use --backend pymavlink"
)
_REFUSALS = (
    "DENIED",
    "UNSUPPORTED",
    "INT_MESSAGES_NOT_SUPPORTED",
    "NO_SETPOINT_SET",
    "TOO_MANY_MISSION_ITEMS",
    "INVALID_ARGUMENT",
)


@functools.cache
def _message_class(name: str):
    from gcs_ilc.link.mav import mavlink

    return getattr(mavlink, f"MAVLink_{name}_message")


@functools.cache
def _send_parameters(name: str) -> tuple[str, ...]:
    """The parameters of pymavlink's ``NAME_send`` after ``self``."""
    from gcs_ilc.link.mav import mavlink

    return tuple(inspect.signature(getattr(mavlink.MAVLink, f"{name}_send")).parameters)[1:]


def _message_args(name: str, args: tuple) -> tuple:
    """``args`` of ``NAME_send`` without its ``force_mavlink1``: the message's fields."""
    params = _send_parameters(name)
    if len(args) == len(params) and params[-1] == "force_mavlink1":
        return args[:-1]
    return args


class _Msg:
    """A MavlinkDirect message with the accessors the trial logic reads (as pymavlink's)."""

    def __init__(self, name, system_id, component_id, fields):
        self._name = name
        self._src = (system_id, component_id)
        self.__dict__.update(fields)
        self._rx_mono = time.monotonic()

    def get_type(self):
        return self._name

    def get_srcSystem(self):  # noqa: N802 - pymavlink's spelling
        return self._src[0]

    def get_srcComponent(self):  # noqa: N802
        return self._src[1]


def _route_mavsdk_log(level, message, file, line):
    log.debug("mavsdk %s: %s", getattr(level, "name", level), message)
    return True  # suppress MAVSDK's own printing


def _raw_feeder(m):
    """``m.pass_received_raw_bytes`` without its per-datagram ctypes type: mavsdk 4.1's
    wrapper builds ``ctypes.c_uint8 * len(data)`` for every datagram, and ctypes keeps array
    types only weakly, so each length's type (a class: about 15 objects, 2-3 kB of malloc) is
    made again after every collection and left as cyclic garbage; a soak's heap grew on that
    churn (BENCHMARKS.md, Soak). Here one 64 KiB buffer, filled in place, goes to the same C
    call. Without the attributes this relies on (another mavsdk), the wrapper's own call."""
    fn = getattr(getattr(m, "_lib", None), "mavsdk_pass_received_raw_bytes", None)
    if fn is None or not hasattr(m, "_handle"):
        return m.pass_received_raw_bytes
    buf = (ctypes.c_uint8 * 65536)()  # a UDP datagram's largest payload

    def feed(data: bytes) -> None:
        handle = m._handle  # None once destroyed, as the wrapper reads it
        if handle:
            n = len(data)
            ctypes.memmove(buf, data, n)
            fn(handle, buf, n)

    return feed


class _RawUdp:
    """The UDP socket behind a ``raw://`` MAVSDK connection; taps both directions."""

    MAX_PEERS = 16  # udpin: the senders answered (the least recently heard is dropped)

    def __init__(self, url: str, on_packet_in, on_packet_out):
        parts = urlsplit(url)
        host, port = parts.hostname or "0.0.0.0", parts.port
        if port is None:
            raise LinkError(f"{url}: expected udpin://HOST:PORT or udpout://HOST:PORT")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.05)
        self.receive_buffer_bytes = enlarge_receive_buffer(self.sock)
        self.peers: dict = {}  # address -> last heard (monotonic); udpout: the one address
        if parts.scheme == "udpin":
            self.sock.bind((host, port))
        else:
            self.peers[(socket.gethostbyname(host), port)] = math.inf
        self._in, self._out = on_packet_in, on_packet_out
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = None

    def start(self, deliver):
        def run():
            # one buffer for the thread's life: recvfrom(65536) allocated 64 KiB per call, and
            # with the last datagram still alive grew malloc's free heap (BENCHMARKS.md "Soak")
            buf = bytearray(65536)
            view = memoryview(buf)
            while not self._stop.is_set():
                try:
                    n, addr = self.sock.recvfrom_into(buf)
                    data = bytes(view[:n])
                except TimeoutError:
                    continue
                except OSError as exc:
                    if not self._stop.is_set():
                        self.error = exc
                    return
                if self.peers.get(addr) != math.inf:
                    # udpin: answer every sender heard lately, as mavutil does (two systems
                    # behind one port each get what is addressed to them)
                    self.peers[addr] = time.monotonic()
                    if len(self.peers) > self.MAX_PEERS:
                        del self.peers[min(self.peers, key=self.peers.get)]
                for p in split_packets(data):
                    self._in(p)
                deliver(data)

        self._thread = threading.Thread(target=run, name="gcs-ilc-mavsdk-udp", daemon=True)
        self._thread.start()

    def send(self, data: bytes):
        if self._stop.is_set():
            return
        self._out(data)
        for peer in list(self.peers):
            try:
                self.sock.sendto(data, peer)
            except OSError as exc:
                self.error = exc

    def close(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.sock.close()


class MavsdkLink(PymavlinkLink):
    _players_supported = False  # the onboard players' protocol is spoken by the pymavlink link
    """A PX4 vehicle through MAVSDK; URLs in MAVSDK's form (``udpout://127.0.0.1:14540``)."""

    # MavlinkDirect hands every message over as JSON: at 100 Hz ATTITUDE it fell behind
    ATTITUDE_INTERVAL_MAX_S = 0.02

    def __init__(
        self,
        url: str,
        transport: str = "upload",
        signing_key: bytes | None = None,
        lockstep: bool | None = False,
        sample_time_s: float = 0.1,
        verify: str = "changed",
        link_timeout_s: float = GIVE_UP_S,
        source_system: int = 245,
        source_component: int = 190,
        system_id: int | None = None,
    ):
        if signing_key is not None:
            raise LinkError(NO_SIGNING)
        super().__init__(
            url,
            transport=transport,
            signing_key=None,
            lockstep=lockstep,
            sample_time_s=sample_time_s,
            verify=verify,
            link_timeout_s=link_timeout_s,
            system_id=system_id,
        )
        # MAVSDK's own ids by default (a ground station's: 245/190); the vehicle answers to them
        self._source = (int(source_system), int(source_component))
        self._mavsdk = None
        self._system = None
        self._raw: _RawUdp | None = None
        self._plugins: dict = {}
        self._signed_in = 0  # signed packets received (the raw UDP tap)

    def __repr__(self):
        return f"MavsdkLink({self.url!r}, transport={self.transport!r})"

    # ------------------------------------------------------------------ backend boundary
    @contextmanager
    def _io(self, what: str):
        """The one place where MAVSDK's errors become VehicleRefused or LinkError."""
        from mavsdk import MavsdkError

        try:
            yield
        except (LinkError, KeyboardInterrupt):
            raise
        except MavsdkError as exc:
            result = getattr(exc, "result", None)
            name = getattr(result, "name", str(result))
            if name in _REFUSALS or "DENIED" in name:
                raise VehicleRefused(what, name) from exc
            raise LinkError(f"{what} on {self.url}: MAVSDK {name}") from exc
        except (OSError, ValueError, RuntimeError) as exc:
            raise LinkError(f"{what} on {self.url}: {type(exc).__name__}: {exc}") from exc

    # ------------------------------------------------------------------ connect / close
    def connect(self, timeout_s: float = 10.0) -> VehicleInfo:
        """Open MAVSDK on the URL, wait for the autopilot, set up the plugins."""
        if self._system is None:
            self._opened_at = time.monotonic()
            self._open_mavsdk(timeout_s)
            self._first_heartbeat_at = time.monotonic()
        try:
            return self._connect_mavsdk(timeout_s)
        except LinkError:
            self._listen_for_other_vehicles(self._first_heartbeat_at)  # two explain it
            raise

    def _connect_mavsdk(self, timeout_s: float) -> VehicleInfo:
        with self._state_lock:
            fresh = time.monotonic() - self._state.last_heartbeat < 3.0
        if not fresh:
            with self._subscribe("HEARTBEAT") as q:
                if self._get(q, timeout_s) is None:
                    raise LinkError(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s")
        with self._io("reading the autopilot type"):
            from mavsdk import Autopilot

            autopilot = self._system.autopilot_type()
            sysid = self._system.get_system_id()
        if autopilot == Autopilot.ARDUPILOT:
            raise LinkError(f"vehicle {sysid} on {self.url} is ArduPilot: {NO_ARDUPILOT}")
        if autopilot != Autopilot.PX4:
            raise LinkError(
                f"vehicle {sysid} on {self.url}: expected a PX4 autopilot "
                f"(PX4 custom modes), got {getattr(autopilot, 'name', autopilot)}"
            )
        with self._state_lock:
            self._state.system_id, self._state.component_id = sysid, 1
        version = self._request_autopilot_version()
        if version is None and self._signed_in:
            raise LinkError(
                f"vehicle {sysid} on {self.url}: the vehicle signs with a key you do not have "
                f"(its messages carry MAVLink 2 signatures, and it ignores our unsigned "
                f"commands): {NO_SIGNING}"
            )
        self.capabilities = None if version is None else int(version.capabilities)
        self.profile = self._choose_profile(profiles.MAV_AUTOPILOT_PX4, version)
        self._check_transport(sysid, 1)
        self._find_clock()
        self._listen_for_other_vehicles(self._first_heartbeat_at)
        self._listen_for_id_clash()
        self.info = VehicleInfo(
            system_id=sysid, component_id=1, autopilot=self.profile.name, description="via MAVSDK"
        )
        return self.info

    def _open_mavsdk(self, timeout_s):
        from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk, log_subscribe
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.mission_raw import MissionRaw
        from mavsdk.plugins.offboard import Offboard

        log_subscribe(_route_mavsdk_log)
        scheme = urlsplit(self.url).scheme
        with self._io("opening MAVSDK"):
            config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            config.system_id, config.component_id = self._source
            m = Mavsdk(config)
            self._mavsdk = m
            self._conn = m  # "connected" for the shared checks
            if scheme in ("udpin", "udpout"):
                self._raw = _RawUdp(self.url, self._tap(False), self._tap(True))
                result = m.add_any_connection("raw://")
                m.subscribe_raw_bytes_to_be_sent(self._raw.send)
                self._raw.start(_raw_feeder(m))
            else:
                result = m.add_any_connection(self.url)
        if result != ConnectionResult.SUCCESS:
            self.close()
            raise LinkError(f"MAVSDK could not open {self.url}: {result.name}")
        with self._io("waiting for the autopilot"):
            system = self._wait_autopilot(m, timeout_s)
        if system is None:
            others = sorted(self._autopilot_ids(m))
            self.close()
            if self.system_id is not None and others:
                raise LinkError(
                    f"no heartbeat from system {self.system_id} (vehicle.system_id) on "
                    f"{self.url} within {timeout_s:g} s; autopilots heard: system "
                    + ", ".join(str(i) for i in others)
                )
            raise LinkError(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s")
        self._system = system
        with self._io("creating the MAVSDK plugins"):
            direct = MavlinkDirect(system)
            self._plugins = {
                "direct": direct,
                "action": Action(system),
                "offboard": Offboard(system),
                "mission": MissionRaw(system),
            }
            for name in _MESSAGES:
                direct.subscribe_message(name, self._on_message)

    def _wait_autopilot(self, m, timeout_s: float):
        """MAVSDK's first autopilot, or with ``system_id`` the autopilot of that system (MAVSDK
        lists every system it heard: ``Mavsdk.get_systems``); None after ``timeout_s``."""
        if self.system_id is None:
            return m.first_autopilot(timeout_s)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for system in m.get_systems():
                if system.get_system_id() == self.system_id and system.has_autopilot():
                    return system
            time.sleep(0.1)  # each look wraps every system anew (freed with the Mavsdk)
        return None

    @staticmethod
    def _autopilot_ids(m) -> set[int]:
        try:
            return {s.get_system_id() for s in m.get_systems() if s.has_autopilot()}
        except Exception:
            return set()

    def _listen_for_other_vehicles(self, first_heartbeat_at: float) -> None:
        """As the pymavlink link's; MavlinkDirect hands over our system's messages only, so
        the other systems come from the raw socket's tap and from MAVSDK's list of systems."""
        if self.system_id is None and self._mavsdk is not None:
            until = first_heartbeat_at + self.vehicle_listen_s
            while len(self._autopilots_heard) < 2 and time.monotonic() < until:
                time.sleep(0.05)
            for sysid in self._autopilot_ids(self._mavsdk):
                self._autopilots_heard.setdefault(sysid, 1)
        super()._listen_for_other_vehicles(first_heartbeat_at)

    def _tap(self, outgoing: bool):
        def write(packet):
            if not outgoing:
                self._look_at_header(packet)
            tlog = self._tlog
            if tlog is not None:
                tlog.write(packet, outgoing=outgoing)

        return write

    def _look_at_header(self, packet: bytes) -> None:
        """What MavlinkDirect does not hand over: whether the vehicle signs (MAVLink 2 incompat
        flag 0x01), and a ground station's HEARTBEAT with our own ids (MAVSDK drops those)."""
        if len(packet) < 12 or packet[0] not in (0xFD, 0xFE):
            return
        if packet[0] == 0xFD:
            signed = packet[2] & 0x01
            src, msgid, payload = (packet[5], packet[6]), int.from_bytes(packet[7:10], "little"), 10
        else:
            signed, src, msgid, payload = 0, (packet[3], packet[4]), packet[5], 6
        self._signed_in += signed
        if msgid == 0:  # HEARTBEAT: type, autopilot after custom_mode (MAVLink 2 trims zeros)
            body = packet[payload : payload + packet[1]] + bytes(9)
            hb = _Msg("HEARTBEAT", *src, {"type": body[4], "autopilot": body[5]})
            if is_autopilot_heartbeat(hb):
                self._autopilots_heard.setdefault(*src)
        if msgid == 0 and src == self._source and len(packet) > payload + 4:
            if packet[payload + 4] == 6:  # HEARTBEAT.type (after custom_mode): MAV_TYPE_GCS
                self._id_clash = self._id_clash or src

    def _on_message(self, message, _user_data=None):
        try:
            fields = json.loads(message.fields_json)
        except ValueError:
            return
        if None in fields.values():  # a NaN field (a mission item's "unchanged" param)
            fields = {k: math.nan if v is None else v for k, v in fields.items()}
        msg = _Msg(message.message_name, message.system_id, message.component_id, fields)
        with self._state_lock:
            if not self._state.system_id and message.component_id == 1:
                self._state.system_id, self._state.component_id = message.system_id, 1
        self._dispatch(msg, msg.get_type())

    def _link_problem(self, silence_s: float = LINK_TIMEOUT_S) -> str | None:
        if self._raw is not None and self._raw.error is not None:
            return f"link lost: socket error ({type(self._raw.error).__name__})"
        return super()._link_problem(silence_s)

    def close(self) -> None:
        # The socket thread first: it feeds MAVSDK, which must not be fed once destroyed.
        raw, self._raw = self._raw, None
        if raw is not None:
            try:
                raw.close()
            except Exception:
                pass
        m, self._mavsdk = self._mavsdk, None
        self._system = None
        self._plugins = {}
        if m is not None:
            try:
                m.destroy()
            except Exception:
                pass
        self._conn = None
        self.__dict__.pop("_kind_queues", None)  # as ConnectionService.close: no ended queue kept
        tlog, self._tlog = self._tlog, None
        if tlog is not None:
            try:
                tlog.close()
            except Exception:
                pass

    def set_tlog(self, path) -> None:
        if path is not None and self._raw is None and self._mavsdk is not None:
            log.warning("mavsdk backend on %s: no raw access, the tlog stays empty", self.url)
        super().set_tlog(path)

    # ------------------------------------------------------------------ primitives
    def _send(self, name: str, *args) -> None:
        """A message MAVSDK has no call for (TIMESYNC, PARAM_REQUEST_READ, the mission
        protocol), through MavlinkDirect: pymavlink encodes the fields, MavlinkDirect sends
        them. ``args`` as pymavlink's ``NAME_send`` takes them (its trailing
        ``force_mavlink1`` is dropped: MavlinkDirect sends MAVLink 2)."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        msg = _message_class(name)(*_message_args(name, args))
        fields = {}
        for f in msg.fieldnames:
            v = getattr(msg, f)
            if isinstance(v, bytes):
                v = v.decode(errors="replace").rstrip("\x00")
            elif isinstance(v, float) and math.isnan(v):
                v = None  # MavlinkDirect's JSON has no NaN: null goes on the wire as NaN
            fields[f] = v
        st = self._state
        # MavlinkDirect writes its target ids into the message's target fields, so they are
        # the fields' own where the message has them: a PING request's zeros (to the vehicle's
        # ids it would be a reply, which no autopilot answers), a mission message's component;
        # else the vehicle's
        message = MavlinkMessage(
            message_name=msg.msgname,
            system_id=self._source[0],
            component_id=self._source[1],
            target_system_id=int(fields.get("target_system", st.system_id)),
            target_component_id=int(fields.get("target_component", st.component_id)),
            fields_json=json.dumps(fields),
        )
        with self._io(msg.msgname):
            self._plugins["direct"].send_message(message)

    def _direct_stream(self) -> bool:
        """Lockstep (any personality): each setpoint goes out once, through MavlinkDirect, and
        modes are asked for by MAV_CMD_DO_SET_MODE. MAVSDK's Offboard re-sends the last setpoint
        50 ms after the latest ``set_position_ned``, and in lockstep every setpoint is a step: a
        re-send would be a step the trial never commanded (the previous heading held one sample
        longer), whenever the ground station took 50 ms."""
        return bool(self.lockstep)

    def _send_hover_setpoint(self, heading_deg: float) -> None:
        """The hover point and the heading through MAVSDK's offboard API (PositionNedYaw: the
        same SET_POSITION_TARGET_LOCAL_NED, type_mask 0x9F8, yaw as float32 degrees); in
        lockstep the same message through MavlinkDirect (:meth:`_direct_stream`)."""
        from mavsdk.plugins.offboard import PositionNedYaw

        if self._direct_stream():
            RealStream._send_hover_setpoint(self, heading_deg)
            return
        h = self.hover
        if h is None:
            raise LinkError("no hover point: the campaign's start (prepare) did not run")
        with self._io("offboard setpoint"):
            self._plugins["offboard"].set_position_ned(
                PositionNedYaw(h.north_m, h.east_m, h.down_m, wire.wrap_deg(heading_deg))
            )
        self._last_setpoint_at = time.monotonic()

    def _send_setpoint(self, heading_deg: float, for_step_ms: int = 0):
        """The ideal vehicle's setpoint: in lockstep the pymavlink link's (yaw only, float32
        radians) through MavlinkDirect (:meth:`_direct_stream`), ``for_step_ms`` as there; in
        real time through MAVSDK's offboard API (PositionNedYaw: type_mask 0x9F8, yaw as float32
        degrees), which has no step to name."""
        from mavsdk.plugins.offboard import PositionNedYaw

        if self._direct_stream():
            super()._send_setpoint(heading_deg, for_step_ms)
            return
        if for_step_ms:
            raise LinkError("a setpoint names its step only in lockstep")
        with self._io("offboard setpoint"):
            self._plugins["offboard"].set_position_ned(
                PositionNedYaw(0.0, 0.0, 0.0, wire.wrap_deg(heading_deg))
            )
        self._last_setpoint_at = time.monotonic()

    def _send_command(self, command, confirmation, *params):
        """COMMAND_LONG through MavlinkDirect, for what MAVSDK has no call for (the clock probe,
        the requests for lost step reports, message intervals, the takeoff); the ACK, where it
        is waited for, comes back through the subscriptions (``_command``)."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        # MavlinkDirect's JSON has no NaN: null goes on the wire as NaN (checked in a .tlog)
        p = [None if math.isnan(float(v)) else float(v) for v in params]
        p += [0.0] * (7 - len(params))
        st = self._state
        fields = {
            "target_system": st.system_id,
            "target_component": st.component_id,
            "command": int(command),
            "confirmation": int(confirmation) & 0xFF,
            **{f"param{i + 1}": v for i, v in enumerate(p)},
        }
        message = MavlinkMessage(
            message_name="COMMAND_LONG",
            system_id=self._source[0],
            component_id=self._source[1],
            target_system_id=st.system_id,
            target_component_id=st.component_id,
            fields_json=json.dumps(fields),
        )
        with self._io("COMMAND_LONG"):
            self._plugins["direct"].send_message(message)

    def _arm(self):
        with self._io("arm"):
            self._plugins["action"].arm()

    def _set_mode(self, custom_mode: int, what: str):
        if self._direct_stream():  # Offboard never started: nothing of MAVSDK's re-sends
            super()._set_mode(custom_mode, what)
            return
        if custom_mode not in (wire.CUSTOM_MODE_OFFBOARD, wire.CUSTOM_MODE_LOITER):
            # no MAVSDK call to switch to it and stay in offboard's good books: stop offboard
            # first (if it runs), then the mode by MAV_CMD_DO_SET_MODE through MavlinkDirect
            with self._io(what):
                if self._plugins["offboard"].is_active():
                    self._plugins["offboard"].stop()
            super()._set_mode(custom_mode, what)
            return
        with self._io(what):
            if custom_mode == wire.CUSTOM_MODE_OFFBOARD:
                self._plugins["offboard"].start()
            else:
                offboard = self._plugins["offboard"]
                if offboard.is_active():
                    offboard.stop()  # stops the 50 ms re-sending too; asks for Hold
                else:
                    self._plugins["action"].hold()
        self._note_mode(custom_mode)

    def _before_upload(self) -> None:
        with self._io("stop offboard"):
            offboard = self._plugins["offboard"]
            if offboard.is_active():
                offboard.stop()
                self._note_mode(wire.CUSTOM_MODE_LOITER)

    def _start_mission(self, n: int, done) -> None:
        with self._io("start mission"):
            self._plugins["mission"].start_mission()

    def hold(self) -> None:
        if self.pilot_has_control:
            return  # never take control back from a pilot
        try:
            if self._system is not None:
                self._set_mode(wire.CUSTOM_MODE_LOITER, "hold")
        except Exception:  # never raises, by contract
            pass
