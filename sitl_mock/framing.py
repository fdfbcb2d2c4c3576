"""Raw bytes -> checked MAVLink messages: framing, CRC, signature, then decoding.

This is the mock's one entry point for untrusted input (``FrameReader.feed``), so it is where
garbage is counted and dropped: stray bytes, truncated frames, wrong CRCs, unknown message ids,
and (with a key) unsigned, forged and replayed packets. Pure code, no sockets.

Signing: unlike pymavlink's ``MAVLink.check_signature`` (which stores the stream's timestamp
before it checks the HMAC, so one forged packet with a future timestamp locks the real sender
out), the HMAC is verified first and the timestamp is stored only for authentic packets.
"""

from __future__ import annotations

import hashlib
import hmac
import operator
import struct
import time
from collections import Counter

from pymavlink.dialects.v20 import common as mavlink

try:  # pymavlink's own fast path, when available
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover - pure Python fallback
    from pymavlink.generator.mavcrc import x25crc as _x25

    def _crc16(data: bytes) -> int:
        return _x25(data).crc


V1, V2 = 0xFE, 0xFD
SIGNATURE_LEN = 13
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01
NEW_STREAM_WINDOW = 60 * 100_000  # a new stream may start at most a minute behind (10 us units)
MAX_STREAMS = 4096


def signing_timestamp_now() -> int:
    """MAVLink 2 signing time: 10 us units since 2015-01-01."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


crc16 = _crc16  # CRC-16/MCRF4XX of bytes (MAVLink's X.25), from 0xFFFF


_EXTRA = [bytes((i,)) for i in range(256)]  # each CRC extra as the byte the CRC ends with


def frame_crc(frame: bytes | bytearray, header_len: int, payload_len: int, crc_extra: int) -> int:
    return _crc16(bytes(frame[1 : header_len + payload_len]) + _EXTRA[crc_extra])


_V2_HEADER = struct.Struct("<cBBBBBBHB")
_plans: dict[type, tuple] = {}


def _plan(cls) -> tuple:
    """How pymavlink's ``decode`` puts ``cls``'s unpacked payload in its constructor's order:
    a getter of the fields in order when every field is one number, else None."""
    plan = _plans.get(cls)
    if plan is None:
        lengths, orders = cls.lengths, cls.orders
        getter = None
        if sum(lengths) == len(lengths) and not any(c in cls.unpacker.format for c in "sc"):
            if len(orders) > 1:
                getter = operator.itemgetter(*orders)
            else:
                getter = lambda t, o=orders[0]: (t[o],)  # noqa: E731
        plan = _plans[cls] = (getter,)
    return plan


def decode_v2(cls, frame: bytes, msgid: int):
    """A checked, unsigned MAVLink 2 frame of ``cls`` (no arrays, no strings) as
    ``MAVLink.decode`` without a signing key builds its message: the payload zero-padded to the
    wire size, unpacked, the fields in the constructor's order; the same ``_msgbuf``,
    ``_payload``, ``_crc``, ``_header`` and ``_signed``. None for the other classes (arrays,
    strings: left to pymavlink). ``gcs_ilc/link/mavparse.py`` does the same on the ground;
    tests/core_mock/test_framing_decode.py compares it with pymavlink for every message."""
    (getter,) = _plans.get(cls) or _plan(cls)
    if getter is None:
        return None
    unpacker = cls.unpacker
    csize = unpacker.size
    msgbuf = bytearray(frame)
    mbuf = msgbuf[10:-2]
    if len(mbuf) < csize:
        mbuf.extend(bytes(csize - len(mbuf)))
    m = cls(*getter(unpacker.unpack_from(mbuf)))  # its first csize bytes
    _, mlen, incompat, compat, seq, src_system, src_component, _, _ = _V2_HEADER.unpack_from(msgbuf)
    m._signed = False
    m._msgbuf = msgbuf
    m._payload = msgbuf[6:-2]
    m._crc = msgbuf[-2] | msgbuf[-1] << 8
    m._header = mavlink.MAVLink_header(
        msgid, incompat, compat, mlen, seq, src_system, src_component
    )
    return m


class SignatureChecker:
    """MAVLink 2 signature policy for incoming frames: verify the HMAC, then the timestamp."""

    def __init__(self, key: bytes, allow_unsigned_heartbeat: bool = False):
        if len(key) != 32:
            raise ValueError(f"signing key: expected 32 bytes, got {len(key)}")
        self.key = bytes(key)
        self.allow_unsigned_heartbeat = allow_unsigned_heartbeat
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}
        self.timestamp = signing_timestamp_now()

    def check(self, frame: bytes, msgid: int, signed: bool, src: tuple[int, int]) -> str | None:
        """None if the frame is acceptable, else the reason it is refused."""
        if not signed:
            if self.allow_unsigned_heartbeat and msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                return None
            return "unsigned_refused"
        expected = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "forged_refused"
        link_id = frame[-13]
        tlow, thigh = struct.unpack("<IH", frame[-12:-6])
        ts = tlow | thigh << 32
        stream = (link_id, src[0], src[1])
        last = self.stream_timestamps.get(stream)
        if last is not None:
            if ts <= last:
                return "replay_refused"
        elif ts + NEW_STREAM_WINDOW < max(self.timestamp, signing_timestamp_now()):
            return "replay_refused"  # a new stream more than a minute in the past
        if last is None and len(self.stream_timestamps) >= MAX_STREAMS:
            self.stream_timestamps.clear()  # bounded memory under a flood of authentic streams
        self.stream_timestamps[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return None


class FrameReader:
    """Splits bytes into MAVLink frames, checks them and decodes the good ones.

    ``feed(data, datagram=True)`` treats ``data`` as one whole UDP datagram (a frame cut short
    at its end is counted as truncated and dropped); with ``datagram=False`` (TCP, serial) the
    tail is kept for the next call.
    """

    def __init__(self, stats: Counter | None = None, signing: SignatureChecker | None = None):
        self.stats = stats if stats is not None else Counter()
        self.signing = signing
        self._decoder = mavlink.MAVLink(None)
        self._decoder.robust_parsing = True
        self._buf = bytearray()

    def feed(self, data: bytes, datagram: bool = True) -> list:
        st = self.stats
        if datagram:
            buf = bytes(data)
        else:
            self._buf += data
            buf = bytes(self._buf)
        out = []
        i, n = 0, len(buf)
        while i < n:
            if buf[i] == V2 or buf[i] == V1:
                j = i
            else:
                j1, j2 = buf.find(V2, i), buf.find(V1, i)
                j = min(j for j in (j1, j2, n) if j >= 0)
            if j > i:
                st["rx_garbage_bytes"] += j - i
                i = j
            if i >= n:
                break
            v2 = buf[i] == V2
            hlen = 10 if v2 else 6
            if n - i < hlen:
                break  # header cut short
            plen = buf[i + 1]
            if v2:
                incompat = buf[i + 2]
                if incompat & ~mavlink.MAVLINK_IFLAG_SIGNED:
                    st["rx_bad_header"] += 1
                    i += 1
                    continue
                signed = bool(incompat & mavlink.MAVLINK_IFLAG_SIGNED)
                msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
                src = (buf[i + 5], buf[i + 6])
            else:
                signed = False
                msgid = buf[i + 5]
                src = (buf[i + 3], buf[i + 4])
            total = hlen + plen + 2 + (SIGNATURE_LEN if signed else 0)
            if n - i < total:
                break  # frame cut short
            frame = buf[i : i + total]
            cls = mavlink.mavlink_map.get(msgid)
            if cls is None:
                st["rx_unknown_msgid"] += 1
                i += 1  # cannot check its CRC: resynchronise rather than trust its length
                continue
            crc = frame[hlen + plen] | frame[hlen + plen + 1] << 8
            if crc != frame_crc(frame, hlen, plen, cls.crc_extra):
                st["rx_bad_crc"] += 1
                i += 1
                continue
            i += total
            if self.signing is not None:
                refused = self.signing.check(frame, msgid, signed, src)
                if refused is not None:
                    st[refused] += 1
                    continue
            try:
                msg = None
                if v2 and not signed:
                    msg = decode_v2(cls, frame, msgid)
                if msg is None:
                    msg = self._decoder.decode(bytearray(frame))
            except Exception:  # pymavlink raises MAVError and others on absurd payloads
                st["rx_decode_errors"] += 1
                continue
            st["rx_messages"] += 1
            out.append(msg)
        if i < n:
            if datagram:
                st["rx_truncated"] += 1
                st["rx_garbage_bytes"] += n - i
            else:
                if len(buf) - i > 4096:  # never hold more than a few frames of junk
                    st["rx_garbage_bytes"] += len(buf) - i
                    i = len(buf)
        if not datagram:
            self._buf = bytearray(buf[i:])
        return out
