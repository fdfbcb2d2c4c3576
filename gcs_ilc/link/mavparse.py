"""A datagram of unsigned MAVLink 2 frames -> the messages pymavlink's parser makes of it.

``parse_datagram(mav, data)`` gives what ``mav.parse_buffer(data)`` gives (the same message
classes, fields, ``_msgbuf``, ``_payload``, ``_crc``, ``_header``, ``_signed``, and the parser's
counters moved on the same way) for the datagrams a lockstep link brings: whole unsigned
MAVLink 2 frames of known ids with good CRCs, on a parser with nothing buffered, no signing key
and no callback. It does in one pass what pymavlink does per frame through ``parse_char``
(buffer copies, a header object, a CRC object, a per-field sort). Anything else (a partial,
bad, signed, MAVLink 1 or unknown frame, a payload pymavlink would refuse) returns None with
nothing changed, and the caller hands the datagram to ``parse_buffer`` as before.
``tests/link/test_mavparse.py`` compares both on random payloads of every message.

``encode_v2(mav, cls, values)`` goes the other way: the frame ``mav.send(cls(*values))`` would
write, without the message object, header object and CRC object (the lockstep setpoints).
"""

from __future__ import annotations

import operator
import struct
import sys

_EXTRA = [bytes((i,)) for i in range(256)]  # a CRC extra as the byte the CRC ends with

try:  # the CRC pymavlink itself uses when fastcrc is installed
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    def _crc16(data) -> int:
        return _mcrf4xx(bytes(data))

    def _frame_crc(buf: bytearray, start: int, end: int, extra: int) -> int:
        """The CRC of ``buf[start:end]`` and then the byte ``extra`` (MCRF4XX has no final
        XOR: the CRC of a + b is that of b started from a's), without joining the two."""
        return _mcrf4xx(_EXTRA[extra], _mcrf4xx(buf[start:end]))
except ImportError:  # pragma: no cover - pure Python fallback
    from pymavlink.generator.mavcrc import x25crc as _x25

    def _crc16(data) -> int:
        return _x25(data).crc

    def _frame_crc(buf: bytearray, start: int, end: int, extra: int) -> int:
        return _x25(buf[start:end] + _EXTRA[extra]).crc


V2 = 0xFD
HEADER_LEN = 10
_HEADER = struct.Struct("<cBBBBBBHB")
_plans: dict[type, tuple] = {}


def _plan(cls) -> tuple:
    """How pymavlink's ``decode`` puts ``cls``'s unpacked payload in its constructor's order:
    (getter, None) when every field is one number (the getter picks them in order), else
    (None, where each field starts and how many elements it has)."""
    plan = _plans.get(cls)
    if plan is None:
        lengths, orders = cls.lengths, cls.orders
        if sum(lengths) == len(lengths) and not any(c in cls.unpacker.format for c in "sc"):
            pick = operator.itemgetter(*orders) if len(orders) > 1 else None
            getter = pick if pick is not None else (lambda t, o=orders[0]: (t[o],))
            plan = (getter, None)
        else:
            plan = (None, tuple((sum(lengths[:o]), lengths[o]) for o in orders))
        _plans[cls] = plan
    return plan


def decode_frame(module, cls, frame: bytearray, header: tuple, msgid: int):
    """One checked, unsigned MAVLink 2 frame as ``MAVLink.decode`` builds its message (no
    signing key): the payload zero-padded to the class's wire size, unpacked, its fields put in
    the constructor's order (arrays as lists, strings cut at their first trailing zeros)."""
    unpacker = cls.unpacker
    csize = unpacker.size
    if len(frame) - HEADER_LEN - 2 >= csize:
        t = unpacker.unpack_from(frame, HEADER_LEN)  # = unpack(frame[HEADER_LEN:-2][:csize])
    else:
        mbuf = frame[HEADER_LEN:-2]
        mbuf.extend(bytes(csize - len(mbuf)))
        t = unpacker.unpack(mbuf)
    getter, spans = _plan(cls)
    if getter is not None:
        m = cls(*getter(t))
    else:
        fields = []
        for tip, n in spans:
            field = t[tip]
            if n == 1 or isinstance(field, bytes):
                fields.append(field.rstrip(b"\x00") if isinstance(field, bytes) else field)
            else:
                fields.append(list(t[tip : tip + n]))
        m = cls(*fields)
    m._signed = False
    m._msgbuf = frame
    m._payload = frame[6:-2]
    m._crc = frame[-2] | frame[-1] << 8
    _, mlen, incompat, compat, seq, src_system, src_component, _, _ = header
    m._header = module.MAVLink_header(msgid, incompat, compat, mlen, seq, src_system, src_component)
    return m


def parse_datagram(mav, data) -> list | None:
    """The messages of ``data`` as ``mav.parse_buffer(data)`` returns them, or None (nothing
    done) when the datagram is not all whole, good, unsigned MAVLink 2 frames of known ids or
    ``mav`` is not in the state where that holds (see the module's docstring)."""
    if (
        mav.buf_index != len(mav.buf)
        or mav.signing.secret_key is not None
        or mav.callback is not None
        or not getattr(mav, "robust_parsing", False)
    ):
        return None
    module = sys.modules[type(mav).__module__]
    mavlink_map = module.mavlink_map
    buf = bytearray(data)
    n = len(buf)
    i = 0
    out = []
    try:
        while i < n:
            if n - i < HEADER_LEN + 2 or buf[i] != V2 or buf[i + 2] != 0:
                return None  # not a whole unsigned MAVLink 2 frame: pymavlink's way
            header = _HEADER.unpack_from(buf, i)
            end = i + HEADER_LEN + header[1] + 2
            msgid = header[7] | header[8] << 16
            cls = mavlink_map.get(msgid)
            if end > n or cls is None:
                return None
            crc = buf[end - 2] | buf[end - 1] << 8
            if crc != _frame_crc(buf, i + 1, end - 2, cls.crc_extra):
                return None
            out.append(decode_frame(module, cls, buf[i:end], header, msgid))
            i = end
    except Exception:  # whatever pymavlink would refuse, it refuses itself
        return None
    mav.total_bytes_received += n
    mav.total_packets_received += len(out)
    if out:
        mav.expected_length = HEADER_LEN + 2  # where pymavlink leaves it after a V2 frame
    if mav.buf_index != 0:
        mav.buf = bytearray()
        mav.buf_index = 0
    return out


# ---------------------------------------------------------------------- the other way
_V2_OUT = struct.Struct("<BBBBBBBHB")
_CRC_OUT = struct.Struct("<H")
_encode_plans: dict[type, tuple | None] = {}


def _encode_plan(cls) -> tuple | None:
    """(getter of the wire order from the constructor's order, packer) for a class whose
    generated ``pack`` hands its fields straight to ``unpacker.pack`` (no arrays, no strings,
    more than one field), else None."""
    try:
        return _encode_plans[cls]
    except KeyError:
        pass
    plan = None
    if (
        all(n == 1 for n in cls.lengths)
        and not any(c in cls.unpacker.format for c in "sc")
        and len(cls.ordered_fieldnames) > 1
    ):
        wire = [cls.fieldnames.index(name) for name in cls.ordered_fieldnames]
        plan = (operator.itemgetter(*wire), cls.unpacker.pack, cls.id, cls.crc_extra)
    _encode_plans[cls] = plan
    return plan


_v2_senders: dict[type, bool] = {}  # MAVLink class -> its dialect module sends MAVLink 2


def encode_v2(mav, cls, values) -> bytes | None:
    """The frame ``mav.send(cls(*values))`` writes (``values`` in the constructor's order, as
    pymavlink's ``*_send`` passes them) when ``mav`` sends unsigned MAVLink 2: the payload
    packed as the class's ``pack`` packs it, trailing zero bytes cut (at least one kept), the
    header with ``mav.seq``, ``mav.srcSystem`` and ``mav.srcComponent``, the CRC with the
    class's CRC extra. ``mav`` is not changed (the caller moves ``mav.seq`` on once the frame
    is written, as ``MAVLink.send`` does). None for a signing ``mav``, a MAVLink 1 dialect or a
    class with arrays or strings. ``tests/link/test_mavparse.py`` compares it with pymavlink."""
    plan = _encode_plans[cls] if cls in _encode_plans else _encode_plan(cls)
    if plan is None or mav.signing.sign_outgoing:
        return None
    mav_type = type(mav)
    v2 = _v2_senders.get(mav_type)
    if v2 is None:
        v2 = _v2_senders[mav_type] = sys.modules[mav_type.__module__].WIRE_PROTOCOL_VERSION == "2.0"
    if not v2:
        return None
    wire, pack, mid, extra = plan
    payload = pack(*wire(values))
    plen = len(payload.rstrip(b"\x00")) or 1
    frame = (
        _V2_OUT.pack(
            V2, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF, mid >> 16
        )
        + payload[:plen]
    )
    return frame + _CRC_OUT.pack(_frame_crc(frame, 1, len(frame), extra))
