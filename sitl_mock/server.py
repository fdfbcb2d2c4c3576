"""The mock's MAVLink loop: transport, clocks, fault injection and signing around a Vehicle.

One thread, one ``select`` loop. Clocks (``docs/vehicle-protocol.md``, "Clocks"):

- real time: a plant step every ``sample_time_s / speedup`` wall seconds;
- lockstep: a step for each SET_POSITION_TARGET_LOCAL_NED received (inside the vehicle's
  handler), and during a mission playback steps back to back, paced at most
  ``playback_rate_hz`` with the socket polled between steps;
- heartbeat, streams and mission retries always on the wall clock; the offboard timeout on the
  wall clock in real time, on the vehicle clock in lockstep (``Vehicle.setpoint_stale``);
- ``--outage`` on the wall clock (in lockstep the vehicle clock then stands still: the steps
  come from the ground, and they are lost), or with ``--outage-clock vehicle`` on the vehicle
  clock: in lockstep the mock steps the vehicle on by itself, one step per step of wall time,
  as a simulator that runs on while the radio is down.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import operator
import os
import random
import select
import signal
import socket
import struct
import sys
import time
from collections import Counter, deque

from pymavlink.dialects.v20 import common as mavlink

from .config import ConfigError, MockConfig
from .framing import FrameReader, SignatureChecker, crc16, signing_timestamp_now
from .loss import LossDraw
from .personalities import PERSONALITIES
from .vehicle import Vehicle

REALTIME_MIN_WAKE_S = 0.004  # px4/ardupilot in real time: run the inner loop in batches
MAX_DATAGRAM = 1200  # outgoing frames of one moment are packed into datagrams up to this size


class UdpTransport:
    """``udpin:HOST:PORT`` listens (answers whoever sent last); ``udpout:HOST:PORT`` sends there."""

    datagram = True

    def __init__(self, kind: str, host: str, port: int):
        self.kind = kind
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.setblocking(False)
        self.new_peer = False
        try:
            if kind == "udpin":
                self.sock.bind((host, port))
                self.peer = None
            else:
                self.sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
                self.peer = (host, port)
        except OSError:
            self.sock.close()
            raise
        self.host, self.port = self.sock.getsockname()[0], self.sock.getsockname()[1]
        self.url = f"{kind}:{host}:{self.port if kind == 'udpin' else port}"
        # one buffer for the transport's life: recvfrom(65535) allocated 64 KiB per call
        # (the failed one that ends each read too) and then shrank it to the datagram
        self._buf = bytearray(65535)
        self._view = memoryview(self._buf)

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv(self) -> list[bytes]:
        """Up to 256 datagrams waiting, each read into the one kept buffer
        (``recvfrom_into``) and copied out at its own length."""
        out = []
        buf, view = self._buf, self._view
        recv_into = self.sock.recvfrom_into
        for _ in range(256):
            try:
                n, addr = recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # ICMP from a peer that went away
                continue
            if self.kind == "udpin":
                if addr != self.peer:
                    self.new_peer = True
                self.peer = addr
            out.append(bytes(view[:n]))
        return out

    def send(self, data: bytes) -> bool:
        if self.peer is None:
            return False
        try:
            self.sock.sendto(data, self.peer)
            return True
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return False

    def close(self) -> None:
        self.sock.close()


class MavutilTransport:
    """Anything else pymavlink can open (``tcp:``, ``tcpin:``, serial): a byte stream."""

    datagram = False

    def __init__(self, url: str):
        # imported here: mavutil (and the MAVLink 1 dialect it loads) is 45-120 ms of the
        # mock's start-up, on the way to the first trial of `gcs-ilc fly`, and only tcp:,
        # tcpin: and serial links use it
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, autoreconnect=True)
        self.url = url
        self.port = (
            getattr(getattr(self.conn, "port", None), "getsockname", lambda: (0, 0))()[1]
            if url.startswith(("tcp", "udp"))
            else 0
        )

    def fileno(self) -> int:
        return self.conn.fd

    def recv(self) -> list[bytes]:
        try:
            data = self.conn.recv(65536)
        except OSError:
            return []
        return [bytes(data)] if data else []

    def send(self, data: bytes) -> bool:
        try:
            self.conn.write(data)
            return True
        except OSError:
            return False

    def close(self) -> None:
        self.conn.close()


def open_transport(url: str):
    parts = url.split(":")
    if parts[0] in ("udpin", "udpout", "udp") and len(parts) == 3:
        kind = "udpin" if parts[0] in ("udpin", "udp") else "udpout"
        try:
            port = int(parts[2])
        except ValueError:
            raise ConfigError(f"--connect: expected {parts[0]}:HOST:PORT, found {url!r}") from None
        if not 0 <= port <= 65535:
            raise ConfigError(f"--connect: expected a port from 0 to 65535, found {url!r}")
        try:
            return UdpTransport(kind, parts[1] or "0.0.0.0", port)
        except OSError as exc:  # the port is taken, the address is not this machine's
            raise ConfigError(f"{url}: cannot listen there ({exc.strerror or exc})") from None
    if parts[0] in ("udpin", "udpout", "udp"):
        raise ConfigError(f"--connect: expected {parts[0]}:HOST:PORT, found {url!r}")
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pymavlink prints its TCP retries
            return MavutilTransport(url)
    except Exception as exc:
        raise ConfigError(f"--connect: cannot open {url!r}: {exc}") from None


class _Sink:
    """What pymavlink's encoder writes to: a list of packed frames."""

    def __init__(self):
        self.frames: list[bytes] = []

    def write(self, buf):
        self.frames.append(bytes(buf))


_V2_HEADER = struct.Struct("<BBBBBBBHB")
_EXTRA = [bytes((i,)) for i in range(256)]  # each CRC extra as the byte the CRC ends with
_CRC = struct.Struct("<H")


def _payload_only(mav, crc_extra, payload, force_mavlink1=False):
    """Stands in for ``MAVLink_message._pack``: what a message class's ``pack`` gives it."""
    return payload, crc_extra


_direct: dict[type, tuple | None] = {}
_field_plans: dict[type, tuple | None] = {}
_TX_KEYS: dict[str, str] = {}  # message type -> its tx counter
_RX_KEYS: dict[str, str] = {}  # message type -> its rx counter


def _direct_packing(cls):
    """(getter of the fields in wire order, the packer, CRC extra) for a class of the common
    dialect whose generated ``pack`` passes its fields straight to ``unpacker.pack`` (no arrays,
    no strings), else None (other classes go through their own ``pack``)."""
    try:
        return _direct[cls]
    except KeyError:
        pass
    plan = None
    if (
        mavlink.mavlink_map.get(getattr(cls, "id", None)) is cls
        and all(n == 1 for n in cls.lengths)
        and not any(c in cls.unpacker.format for c in "sc")
    ):
        plan = (operator.attrgetter(*cls.ordered_fieldnames), cls.unpacker.pack, cls.crc_extra)
        if len(cls.ordered_fieldnames) == 1:
            plan = None  # attrgetter of one name gives no tuple: the class's own pack
    _direct[cls] = plan
    return plan


def frame_v2(mav, msg) -> bytes:
    """``msg`` as pymavlink's ``mav.send(msg)`` frames it, unsigned MAVLink 2, byte for byte
    (and ``mav.seq`` moved on as it moves it), without pymavlink's per-frame header object,
    byte arrays and CRC object: the payload as the message class's own ``pack`` builds it
    (``self.unpacker.pack(...)`` of its fields in wire order; a class with arrays through that
    ``pack`` itself), its trailing zero bytes cut as pymavlink cuts them, the header, then the
    CRC-16/MCRF4XX over header and payload with the class's CRC extra.
    Signing goes through pymavlink (``Server._send_msg``)."""
    direct = _direct_packing(type(msg))
    if direct is not None:
        getter, pack, crc_extra = direct
        payload = pack(*getter(msg))
    else:
        msg._pack = _payload_only  # an instance attribute: the class's pack calls it
        try:
            payload, crc_extra = msg.pack(mav)
        finally:
            del msg._pack
    return _frame(mav, msg._header.msgId, payload, crc_extra)


def _fields_plan(cls):
    """(getter of the wire order from the constructor's order, None where the two are one;
    packer, CRC extra, message id, tx counter) for a class that :func:`frame_v2` packs
    straight from its fields, else None."""
    try:
        return _field_plans[cls]
    except KeyError:
        pass
    plan = None
    if _direct_packing(cls) is not None:
        wire = [cls.fieldnames.index(name) for name in cls.ordered_fieldnames]
        key = f"tx_msg_{cls.msgname}"
        getter = None if wire == sorted(wire) else operator.itemgetter(*wire)  # None: as given
        plan = (getter, cls.unpacker.pack, cls.crc_extra, cls.id, key)
    _field_plans[cls] = plan
    return plan


def frame_v2_fields(mav, cls, values) -> bytes | None:
    """``frame_v2(mav, cls(*values))`` without the message object (``values`` in the order of
    ``cls``'s constructor, as pymavlink's ``*_encode`` passes them), byte for byte and ``mav.seq``
    moved on alike; None (nothing done) for a class with arrays or strings.
    tests/core_mock/test_frame_v2.py compares it with pymavlink's own framing."""
    plan = _fields_plan(cls)
    if plan is None:
        return None
    wire, pack, crc_extra, mid, _ = plan
    return _frame(mav, mid, pack(*(values if wire is None else wire(values))), crc_extra)


def _frame(mav, mid: int, payload: bytes, crc_extra: int) -> bytes:
    """An unsigned MAVLink 2 frame of ``payload`` as pymavlink frames it (``mav.seq`` moved
    on): the payload's trailing zero bytes cut, the header, the CRC with ``crc_extra``."""
    plen = len(payload.rstrip(b"\x00")) or 1  # pymavlink keeps at least one byte
    seq = mav.seq
    frame = (
        _V2_HEADER.pack(
            253, plen, 0, 0, seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF, mid >> 16
        )
        + payload[:plen]
    )
    mav.seq = (seq + 1) % 256
    return frame + _CRC.pack(crc16(frame[1:] + _EXTRA[crc_extra]))


class Server:
    """Runs one vehicle on one transport until stopped."""

    def __init__(self, config: MockConfig, transport=None, out=sys.stdout):
        self.cfg = config
        self.out = out
        self.transport = transport if transport is not None else open_transport(config.connect)
        self.stats: Counter = Counter()
        self._sink = _Sink()
        self.tx_mav = mavlink.MAVLink(
            self._sink, srcSystem=config.system_id, srcComponent=config.component_id
        )
        signing = None
        if config.signing_key is not None:
            self.tx_mav.signing.secret_key = config.signing_key
            self.tx_mav.signing.sign_outgoing = True
            self.tx_mav.signing.link_id = 0
            self.tx_mav.signing.timestamp = signing_timestamp_now()
            signing = SignatureChecker(config.signing_key, config.allow_unsigned_heartbeat)
        self.reader = FrameReader(self.stats, signing)
        self._loss_rx = LossDraw(config.loss, config.seed, "rx")  # what each packet is
        self._loss_tx = LossDraw(config.loss, config.seed, "tx")
        self._rng_jitter = random.Random(f"tx-{config.seed}")  # --jitter-ms (its old seed)
        self._latency_q: deque[tuple[float, bytes]] = deque()
        self._pending: list[bytes] = []
        self._queue_plans: dict[type, tuple] = {}  # _send_fields: classes queued from values
        self._outage_until: float | None = None
        self._outage_done = config.outage is None
        self._run_on_until_s: float | None = None  # --outage-clock vehicle: its end, vehicle s
        self._next_run_on = 0.0  # wall time of its next step
        self._reboot_done = config.reboot_at_s is None
        self._last_due = 0.0  # --jitter-ms keeps packets in order
        self._trace_lines: list[str] = []
        self._tracing = False  # run() with a trace file: the vehicle's trace rows are kept
        self.trace_drops = False  # --trace-drops: the setpoints it drops go in the trace too
        self.running = False
        self._stop_asked = False  # stop() came, maybe before run(): run() returns at once
        self._wake_r: int | None = None  # install_signal_handlers: the signal pipe
        self.t0 = time.monotonic()
        self.vehicle = self._boot(self.t0)

    def _boot(self, now: float):
        """A vehicle fresh from power-on (also after --reboot-at-s)."""
        cfg = self.cfg
        trace = self._trace if self._tracing else None  # no file: no rows formatted
        if cfg.autopilot == "ideal":
            vehicle = Vehicle(cfg, self._send_msg, now, trace=trace)
        else:
            vehicle = PERSONALITIES[cfg.autopilot](cfg, self._send_msg, now, trace=trace)
        vehicle.stats = self.stats  # one counter for the whole mock
        vehicle.trace_drops = self.trace_drops
        vehicle.send_fields = self._send_fields
        return vehicle

    def _maybe_reboot(self, now: float) -> None:
        """--reboot-at-s: silent and deaf for reboot_s (an outage), then a new vehicle whose
        time_boot_ms starts again from 0. Once per process."""
        if self._reboot_done or self.vehicle.sim_time_s < self.cfg.reboot_at_s - 1e-9:
            return
        self._reboot_done = True
        self.stats["reboots"] += 1
        self._latency_q.clear()
        self._pending.clear()
        if self._run_on_until_s is not None:  # a vehicle-clock outage ends with its vehicle
            self._run_on_until_s = None
            self._outage_until = now
        self._outage_until = max(self._outage_until or now, now + self.cfg.reboot_s)
        self.vehicle = self._boot(now + self.cfg.reboot_s)

    # ------------------------------------------------------------------ outgoing
    def _trace(self, t_ms, k, target, heading, reported):
        self._trace_lines.append(f"{t_ms},{k},{target!r},{heading!r},{reported!r}\n")

    def _vehicle_us(self) -> int:
        """The vehicle clock now, in microseconds (what --loss keys a packet by)."""
        vehicle = getattr(self, "vehicle", None)  # None while the first one boots
        return 0 if vehicle is None else round(vehicle.sim_time_s * 1e6)

    def _in_outage(self, now: float) -> bool:
        return self._outage_until is not None and now < self._outage_until

    def _send_msg(self, msg) -> None:
        """Vehicle -> wire: pack (and sign), drop by --loss or outage, queue for --latency-ms."""
        if self.tx_mav.signing.sign_outgoing:
            self.tx_mav.send(msg)
            buf = self._sink.frames.pop()
        else:
            buf = frame_v2(self.tx_mav, msg)
        stats = self.stats
        stats["tx_messages"] += 1
        kind = msg.get_type()
        key = _TX_KEYS.get(kind)
        if key is None:
            key = _TX_KEYS[kind] = f"tx_msg_{kind}"
        stats[key] += 1
        cfg = self.cfg
        if (
            self._outage_until is None
            and not cfg.loss > 0
            and not (cfg.latency_ms > 0 or cfg.jitter_ms > 0)
        ):
            self._pending.append(buf)  # no outage, loss or latency: what the checks below do
            return
        now = time.monotonic()
        if self._in_outage(now):
            self.stats["tx_dropped_outage"] += 1
            return
        if cfg.loss > 0 and self._loss_tx.drops(msg, self._vehicle_us(), stats["reboots"]):
            stats["tx_dropped_loss"] += 1
            return
        if self.cfg.latency_ms > 0 or self.cfg.jitter_ms > 0:
            delay_s = (self.cfg.latency_ms + self._rng_jitter.uniform(0, self.cfg.jitter_ms)) / 1e3
            self._last_due = max(self._last_due, now + delay_s)
            self._latency_q.append((self._last_due, buf))
        else:
            self._pending.append(buf)

    def _send_fields(self, cls, values) -> None:
        """Vehicle -> wire for a report given as its class and field values (the constructor's
        order): what ``_send_msg(cls(*values))`` does, without the message object when the
        frame only needs queueing (no signing, outage, loss or latency configured:
        ``_queue_plans`` has the classes framed from their values then)."""
        plan = self._queue_plans.get(cls)
        if plan is None or self._outage_until is not None:
            cfg = self.cfg
            plan = _fields_plan(cls)
            if (
                plan is None
                or self._outage_until is not None
                or cfg.loss > 0
                or cfg.latency_ms > 0
                or cfg.jitter_ms > 0
                or self.tx_mav.signing.sign_outgoing
            ):
                self._send_msg(cls(*values))
                return
            self._queue_plans[cls] = plan
        wire, pack, crc_extra, mid, key = plan
        payload = pack(*values) if wire is None else pack(*wire(values))
        # _frame(self.tx_mav, mid, payload, crc_extra), inline: the reports' one hot path
        plen = len(payload.rstrip(b"\x00")) or 1
        mav = self.tx_mav
        seq = mav.seq
        frame = (
            _V2_HEADER.pack(
                253, plen, 0, 0, seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF, mid >> 16
            )
            + payload[:plen]
        )
        mav.seq = (seq + 1) % 256
        self._pending.append(frame + _CRC.pack(crc16(frame[1:] + _EXTRA[crc_extra])))
        stats = self.stats
        stats["tx_messages"] += 1
        stats[key] += 1

    def _flush(self, now: float) -> None:
        while self._latency_q and self._latency_q[0][0] <= now:
            self._pending.append(self._latency_q.popleft()[1])
        if not self._pending:
            return
        if self.transport.datagram:
            if sum(map(len, self._pending)) <= MAX_DATAGRAM:  # all in one (the loop's result)
                self._write(b"".join(self._pending))
                self._pending.clear()
                return
            chunk = b""
            for buf in self._pending:
                if chunk and len(chunk) + len(buf) > MAX_DATAGRAM:
                    self._write(chunk)
                    chunk = b""
                chunk += buf
            if chunk:
                self._write(chunk)
        else:
            self._write(b"".join(self._pending))
        self._pending.clear()

    def _write(self, data: bytes) -> None:
        if self.transport.send(data):
            self.stats["tx_datagrams"] += 1
        else:
            self.stats["tx_no_peer_or_busy"] += 1

    # ------------------------------------------------------------------ incoming
    def _receive(self, now: float) -> None:
        datagrams = self.transport.recv()
        cfg = self.cfg
        if datagrams and cfg.autopilot != "ideal" and not cfg.lockstep:
            # real time: what was read is handled no earlier than it left the socket. The
            # loop's clock was read before the catch-up; a pause since (a VM stall, a busy
            # core) had setpoints act, and TIMESYNC answered, before they were sent. PX4
            # stamps what it reads with the time it reads it (docs/autopilots.md).
            now = time.monotonic()
            self.vehicle.advance_to(int((now - self.t0) * cfg.speedup * 1e6))
        if getattr(self.transport, "new_peer", False):
            self.transport.new_peer = False
            self.stats["peers_seen"] += 1
            self.vehicle.announce()  # a heartbeat at once, so a new client connects quickly
        stats = self.stats
        for data in datagrams:
            stats["rx_datagrams"] += 1
            stats["rx_bytes"] += len(data)
            if self._outage_until is not None and now < self._outage_until:  # _in_outage
                self.stats["rx_dropped_outage"] += 1
                continue
            for msg in self.reader.feed(data, self.transport.datagram):
                if self.cfg.loss > 0 and self._loss_rx.drops(
                    msg, self._vehicle_us(), self.stats["reboots"]
                ):
                    self.stats["rx_dropped_loss"] += 1
                    continue
                kind = msg.get_type()
                key = _RX_KEYS.get(kind)
                if key is None:
                    key = _RX_KEYS[kind] = f"rx_msg_{kind}"
                self.stats[key] += 1
                try:
                    self.vehicle.handle(msg, now)
                except Exception as exc:  # a handler must never take the vehicle down
                    self.stats["rx_handler_errors"] += 1
                    self.stats[f"rx_handler_error_{type(exc).__name__}"] += 1

    # ------------------------------------------------------------------ loop
    def announce(self) -> None:
        print(f"sitl-mock: listening on {self.transport.url}", file=self.out, flush=True)

    def _realtime_step(self, v, now: float, next_step: float, period: float) -> float:
        """The ideal vehicle's step due at ``next_step`` (real time); the next one's time."""
        v.step()
        next_step += period
        if now - next_step > 1.0:  # fell far behind (suspended?): do not catch up
            self.stats["realtime_resyncs"] += 1
            next_step = now + period
        return next_step

    def run(self, trace_file=None) -> None:
        cfg, v = self.cfg, self.vehicle
        self._tracing = trace_file is not None
        v.trace = self._trace if self._tracing else None
        v.trace_drops = self.trace_drops
        # not True after a stop() that came first: a SIGTERM right after the banner (before
        # this line) was lost, and the mock ran until the next one
        self.running = True
        if self._stop_asked:  # stop() sets _stop_asked first: every ordering ends the loop
            self.running = False
        period = cfg.sample_time_s / cfg.speedup
        next_step = time.monotonic() + period
        next_play = 0.0
        play_period = 1.0 / cfg.playback_rate_hz if cfg.playback_rate_hz > 0 else 0.0
        real = cfg.autopilot != "ideal"
        while self.running:
            now = time.monotonic()
            if real and not cfg.lockstep:
                # the vehicle clock first: a frame received now acts from now on. Received
                # before the clock caught up (a late wake-up on a busy machine), a setpoint
                # would act at plant instants that passed before it arrived.
                self.vehicle.advance_to(int((now - self.t0) * cfg.speedup * 1e6))
            elif not cfg.lockstep and now >= next_step:
                # the ideal vehicle in real time, likewise: a step that fell due before this
                # (late) wake-up is made on the setpoints read before it. Read first, the next
                # step's setpoint, sent mid-step, replaced this one's: "vehicle used target ..
                # at sample 12" on a loaded machine
                next_step = self._realtime_step(self.vehicle, now, next_step, period)
            self._receive(now)
            now = time.monotonic()
            self._maybe_reboot(now)
            v = self.vehicle
            v.tick(now)
            if not self._outage_done and v.sim_time_s >= cfg.outage[0] - 1e-9:
                self._outage_done = True
                self.stats["outages"] += 1
                if cfg.lockstep and cfg.outage_clock == "vehicle":
                    self._outage_until = math.inf  # until the vehicle clock has run on
                    self._run_on_until_s = v.sim_time_s + cfg.outage[1]
                    self._next_run_on = now + self._step_s()
                else:
                    self._outage_until = now + cfg.outage[1]
            if self._run_on_until_s is not None:
                self._run_on(v, now)
            if real:
                if not cfg.lockstep:  # the vehicle clock follows the wall clock
                    v.advance_to(int((now - self.t0) * cfg.speedup * 1e6))
            elif cfg.lockstep:
                if v.playing and now >= next_play:
                    v.step()
                    next_play = max(next_play + play_period, now - 0.01)
            elif now >= next_step:
                next_step = self._realtime_step(v, now, next_step, period)
            self._flush(now)
            if self._trace_lines:  # written with --trace-file, else dropped: never kept
                if trace_file is not None:
                    trace_file.writelines(self._trace_lines)
                self._trace_lines.clear()
            deadline = v.next_wall_deadline()
            if real:
                if not cfg.lockstep:
                    wake = self.t0 + v.next_event_us() * 1e-6 / cfg.speedup
                    deadline = min(deadline, max(wake, now + REALTIME_MIN_WAKE_S))
            elif not cfg.lockstep:
                deadline = min(deadline, next_step)
            elif v.playing:
                deadline = min(deadline, next_play)
            if self._latency_q:
                deadline = min(deadline, self._latency_q[0][0])
            if self._outage_until is not None and now < self._outage_until:
                deadline = min(deadline, self._outage_until)
            if self._run_on_until_s is not None:
                deadline = min(deadline, self._next_run_on)
            timeout = max(0.0, min(deadline - time.monotonic(), 0.5))
            try:
                fds = [self.transport.fileno()]  # tcpin: the fd changes
                if self._wake_r is not None:
                    fds.append(self._wake_r)
                select.select(fds, [], [], timeout)
            except InterruptedError:
                pass
        self._flush(math.inf)

    def _step_s(self) -> float:
        """One lockstep step in vehicle seconds (px4/ardupilot: ``--step-ms``)."""
        if self.cfg.autopilot != "ideal" and self.cfg.step_ms is not None:
            return self.cfg.step_ms / 1000.0
        return self.cfg.sample_time_s

    def _run_on(self, v, now: float) -> None:
        """``--outage-clock vehicle`` in lockstep: no ground, the vehicle flies on. One step per
        step of wall time (a playback steps itself) until the vehicle clock reached the end;
        ``tick`` runs between the steps, so the offboard timeout acts at the same step on any
        machine."""
        if v.sim_time_s >= self._run_on_until_s - 1e-9:
            self._run_on_until_s = None
            self._outage_until = now  # the link is back
            return
        if not v.playing and now >= self._next_run_on:
            v.step()
            self.stats["outage_steps"] += 1
            self._next_run_on = max(self._next_run_on + self._step_s(), now - 0.01)

    def stop(self, *_args) -> None:
        self._stop_asked = True
        self.running = False

    def install_signal_handlers(self) -> None:
        # the signal's byte goes down a pipe the run loop's select watches: a handler alone
        # does not end the select (PEP 475 retries it), so a stop waited out its timeout, up
        # to 0.5 s (0.2-0.9 s measured per stop)
        self._wake_r, wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(wake_w, False)
        signal.set_wakeup_fd(wake_w)
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)

    def stats_dict(self) -> dict:
        d = dict(sorted(self.stats.items()))
        d["vehicle_time_s"] = self.vehicle.sim_time_s
        d["wall_time_s"] = time.monotonic() - self.t0
        d["mission_items"] = len(self.vehicle.mission)
        return d

    def write_stats(self) -> None:
        text = json.dumps(self.stats_dict(), sort_keys=True)
        print(f"sitl-mock: stats {text}", file=sys.stderr, flush=True)
        if self.cfg.stats_file:
            with open(self.cfg.stats_file, "w") as f:
                f.write(text + "\n")
