"""parse_datagram gives what pymavlink's parse_buffer gives, or declines with nothing changed;
encode_v2 gives the frame pymavlink's send writes."""

import random
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.link.mav import mavlink
from gcs_ilc.link.mavparse import encode_v2, parse_datagram

CLASSES = sorted(mavlink.mavlink_map.items())


def frame(msgid, payload: bytes, seq=7, src=(1, 1), incompat=0, compat=0, crc_delta=0):
    """A MAVLink 2 frame as a sender builds it (payload as given, CRC over it)."""
    cls = mavlink.mavlink_map.get(msgid)
    header = struct.pack(
        "<BBBBBBBHB", 253, len(payload), incompat, compat, seq, *src, msgid & 0xFFFF, msgid >> 16
    )
    extra = cls.crc_extra if cls is not None else 0
    crc = mavlink.x25crc(header[1:] + payload + bytes((extra,))).crc ^ crc_delta
    return header + payload + struct.pack("<H", crc)


def random_payload(rng, cls) -> bytes:
    """Random bytes, cut to a random length (trailing zeros cut, as senders do) at most its
    wire length; floats come out as anything, NaN and infinities included."""
    n = rng.randint(1, min(cls.unpacker.size, 255))
    payload = bytearray(rng.getrandbits(8) for _ in range(n))
    if rng.random() < 0.3:
        k = rng.randrange(n)
        payload[k:] = bytes(n - k)  # zero tails
    return bytes(payload)


def state(mav):
    return (
        mav.total_bytes_received,
        mav.total_packets_received,
        mav.total_receive_errors,
        mav.expected_length,
        bytes(mav.buf),
        mav.buf_index,
        mav.signing.sig_count,
    )


def described(msg):
    """Everything a message carries, NaNs comparable."""
    out = {}
    for k, v in vars(msg).items():
        if k == "_header":
            v = tuple(sorted(vars(v).items()))
        out[k] = repr(v)
    return type(msg).__name__, sorted(out.items())


def parsers():
    return mavlink.MAVLink(None), mavlink.MAVLink(None)


def robust(mav):
    mav.robust_parsing = True
    return mav


def check_same(data: bytes, expect_fast: bool | None = None):
    ref, fast = (robust(m) for m in parsers())
    want = ref.parse_buffer(data) or []
    got = parse_datagram(fast, data)
    if expect_fast is not None:
        assert (got is not None) == expect_fast
    if got is None:
        assert state(fast) == state(robust(mavlink.MAVLink(None)))  # nothing changed
        got = fast.parse_buffer(data) or []
    assert [described(m) for m in got] == [described(m) for m in want]
    assert state(fast) == state(ref)
    return want


def test_every_message_random_payloads():
    """Every message of the link's dialect (pymavlink's "all"), 20 random payloads each, alone
    in a datagram: the same message objects, fields and parser state as parse_buffer."""
    rng = random.Random(14)
    for msgid, cls in CLASSES:
        for _ in range(20):
            data = frame(msgid, random_payload(rng, cls), seq=rng.randrange(256))
            check_same(data)


def test_several_frames_in_a_datagram():
    """A lockstep step's reports: several frames of several types in one datagram."""
    rng = random.Random(15)
    kinds = ["ATTITUDE", "HEARTBEAT", "TIMESYNC", "PING", "POSITION_TARGET_LOCAL_NED"]
    kinds += ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HOME_POSITION", "STATUSTEXT"]
    ids = {cls.msgname: msgid for msgid, cls in CLASSES}
    for _ in range(200):
        picks = [ids[rng.choice(kinds)] for _ in range(rng.randint(1, 6))]
        data = b"".join(
            frame(i, random_payload(rng, mavlink.mavlink_map[i]), seq=s)
            for s, i in enumerate(picks)
        )
        assert len(check_same(data, expect_fast=True)) == len(picks)


def test_what_it_leaves_to_pymavlink():
    """Bad CRC, a cut frame, garbage, signed, unknown id, MAVLink 1, bad incompat flags: no
    fast path, and parse_buffer's answer (BAD_DATA and the rest) is what the caller gets."""
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    good = frame(att, bytes(range(28)))
    cases = [
        frame(att, bytes(range(28)), crc_delta=1),
        good[:-3],
        b"\x01\x02" + good,
        good + b"\x00",
        frame(att, bytes(range(28)) + bytes(13), incompat=1),
        frame(att, bytes(range(28)), incompat=2),
        frame(0xFFFF00, bytes(5)),
        mavlink.MAVLink_heartbeat_message(1, 2, 3, 4, 5, 3).pack(mavlink.MAVLink(None), True),
    ]
    for data in cases:
        check_same(good + data, expect_fast=False)
    check_same(good, expect_fast=True)


def test_declines_a_parser_it_cannot_stand_in_for():
    """Bytes buffered from before, a signing key, a callback: parse_buffer's business."""
    data = frame(mavlink.MAVLINK_MSG_ID_ATTITUDE, bytes(range(28)))
    mav = robust(mavlink.MAVLink(None))
    mav.parse_char(data[:5])
    assert parse_datagram(mav, data) is None
    mav = robust(mavlink.MAVLink(None))
    mav.signing.secret_key = bytes(32)
    assert parse_datagram(mav, data) is None
    mav = robust(mavlink.MAVLink(None))
    mav.set_callback(lambda m: None)
    assert parse_datagram(mav, data) is None


class _Sink:
    def __init__(self):
        self.frames = []

    def write(self, buf):
        self.frames.append(bytes(buf))


def _decoded_values(cls, payload: bytes):
    """Field values (the constructor's order) a random payload decodes to."""
    a, _ = parsers()
    robust(a)
    (msg,) = a.parse_buffer(frame(cls.id, payload))
    return tuple(getattr(msg, name) for name in cls.fieldnames)


def test_encode_gives_the_bytes_pymavlink_sends_for_every_message_it_takes():
    """encode_v2 against ``MAVLink.send`` of the message built from the same values, for every
    message of the link's dialect it takes (random values, NaN and infinities included), through
    a sequence-number wrap; None, with nothing changed, for the others."""
    rng = random.Random(5)
    sink = _Sink()
    ref = mavlink.MAVLink(sink, srcSystem=255, srcComponent=190)
    ours = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    taken = 0
    for _ in range(3):  # over 256 frames whichever dialect the link loaded: the seq wraps
        for _, cls in CLASSES:
            values = _decoded_values(cls, random_payload(rng, cls))
            seq = ours.seq
            buf = encode_v2(ours, cls, values)
            assert ours.seq == seq  # the caller moves it on once the frame is written
            if buf is None:
                continue
            ref.send(cls(*values))
            assert buf == sink.frames.pop(), cls.msgname
            ours.seq = (ours.seq + 1) % 256
            assert ours.seq == ref.seq
            taken += 1
    assert taken > 256


_f32 = st.floats(width=32)


@settings(max_examples=150, deadline=None)
@given(
    t_ms=st.integers(0, 2**32 - 1),
    ids=st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
    mask=st.integers(0, 2**16 - 1),
    xs=st.tuples(*[_f32] * 11),
    src=st.tuples(st.integers(0, 255), st.integers(0, 255)),
    seq=st.integers(0, 255),
)
def test_the_lockstep_setpoint_encodes_as_pymavlink_sends_it(t_ms, ids, mask, xs, src, seq):
    """SET_POSITION_TARGET_LOCAL_NED (what a lockstep step sends) over its fields' ranges, at
    any sequence number and source ids: encode_v2's frame is the one
    ``set_position_target_local_ned_send`` writes."""
    sink = _Sink()
    ref = mavlink.MAVLink(sink, srcSystem=src[0], srcComponent=src[1])
    ours = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    ref.seq = ours.seq = seq
    values = (t_ms, ids[0], ids[1], ids[2], mask, *xs)
    ref.set_position_target_local_ned_send(*values)
    cls = mavlink.MAVLink_set_position_target_local_ned_message
    assert encode_v2(ours, cls, values) == sink.frames.pop()


def test_encode_declines_a_signing_sender():
    mav = mavlink.MAVLink(None)
    mav.signing.sign_outgoing = True
    cls = mavlink.MAVLink_set_position_target_local_ned_message
    assert encode_v2(mav, cls, (0,) * len(cls.fieldnames)) is None
