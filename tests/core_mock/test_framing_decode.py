"""The mock's decoder of unsigned MAVLink 2 frames builds what pymavlink's decode builds."""

import random
import struct

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.framing import FrameReader, decode_v2


def frame(cls, payload: bytes, seq: int) -> bytes:
    msgid = cls.id
    header = struct.pack(
        "<BBBBBBBHB", 253, len(payload), 0, seq % 3, seq, 255, 190, msgid & 0xFFFF, msgid >> 16
    )
    crc = mavlink.x25crc(header[1:] + payload + bytes((cls.crc_extra,))).crc
    return header + payload + struct.pack("<H", crc)


def described(msg):
    """Everything a message carries, NaNs comparable."""
    out = {k: repr(tuple(sorted(vars(v).items())) if k == "_header" else v)
           for k, v in vars(msg).items()}  # fmt: skip
    return type(msg).__name__, sorted(out.items())


def test_every_message_random_payloads():
    """Every common message, 20 random payloads each, cut short at random (senders cut
    trailing zeros): decode_v2 gives pymavlink's message, or None (arrays, strings)."""
    rng = random.Random(2)
    ref = mavlink.MAVLink(None)
    decoded = 0
    for cls in sorted(mavlink.mavlink_map.values(), key=lambda c: c.id):
        for k in range(20):
            n = rng.randint(1, min(cls.unpacker.size, 255))
            payload = bytearray(rng.getrandbits(8) for _ in range(n))
            if k % 3 == 0:
                cut = rng.randrange(n)
                payload[cut:] = bytes(n - cut)
            data = frame(cls, bytes(payload), rng.randrange(256))
            try:
                want = ref.decode(bytearray(data))
            except Exception:
                want = None
            try:
                got = decode_v2(cls, data, cls.id)
            except Exception:
                got = "raised"
            if got is None:
                continue
            decoded += 1
            assert want is not None and got != "raised"
            assert described(got) == described(want)
    assert decoded > 1000  # most messages have neither arrays nor strings


def test_feed_gives_pymavlink_messages():
    """FrameReader.feed over a datagram of a lockstep step's setpoints and clock probes."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msgs = [
        mavlink.MAVLink_set_position_target_local_ned_message(
            5, 1, 1, 1, 2552, 0.5, -0.25, -5.0, 0, 0, 0, 0, 0, 0, 1.25, 0
        ),
        mavlink.MAVLink_timesync_message(0, 123456789),
        mavlink.MAVLink_ping_message(17, 3, 0, 0),
        mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
        mavlink.MAVLink_statustext_message(6, b"hello", 0, 0),
    ]
    data = b"".join(m.pack(mav) for m in msgs)
    got = FrameReader().feed(data)
    ref = mavlink.MAVLink(None)
    ref.robust_parsing = True
    want = ref.parse_buffer(data)
    assert [described(m) for m in got] == [described(m) for m in want]
