"""Untrusted bytes in: framing, CRC and MAVLink 2 signature checks (sitl_mock.framing), and the
vehicle surviving garbage when fed directly (no sockets)."""

import math
import random
from collections import Counter

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.config import MockConfig
from sitl_mock.framing import FrameReader, SignatureChecker, signing_timestamp_now
from sitl_mock.vehicle import Vehicle

KEY = bytes(range(32))


class _Sink:
    def __init__(self):
        self.frames = []

    def write(self, b):
        self.frames.append(bytes(b))


def encoder(key=None, sysid=255, compid=190, timestamp=None, link_id=0):
    sink = _Sink()
    mav = mavlink.MAVLink(sink, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp
    return mav, sink


def ping(mav, sink, seq=0):
    mav.ping_send(123, seq, 0, 0)
    return sink.frames.pop()


def test_good_frames_several_per_datagram_and_garbage_between():
    mav, sink = encoder()
    frames = [ping(mav, sink, i) for i in range(3)]
    stats = Counter()
    out = FrameReader(stats).feed(b"\x00junk" + frames[0] + frames[1] + b"\xfd\x01" + frames[2])
    assert [m.seq for m in out] == [0, 1, 2]
    assert stats["rx_garbage_bytes"] >= 5 and stats["rx_bad_header"] + stats["rx_bad_crc"] >= 1


def test_truncated_wrong_crc_unknown_id_counted():
    mav, sink = encoder()
    f = bytearray(ping(mav, sink))
    stats = Counter()
    r = FrameReader(stats)
    assert r.feed(bytes(f[:-3])) == []
    bad = bytearray(f)
    bad[-1] ^= 0xFF
    assert r.feed(bytes(bad)) == []
    unk = bytearray(f)
    unk[7:10] = (0xEE, 0xEE, 0x0E)
    assert r.feed(bytes(unk)) == []
    assert stats["rx_truncated"] == 1 and stats["rx_bad_crc"] == 1
    assert stats["rx_unknown_msgid"] == 1


def test_stream_mode_keeps_a_split_frame():
    mav, sink = encoder()
    f = ping(mav, sink)
    r = FrameReader()
    assert r.feed(f[:5], datagram=False) == []
    assert len(r.feed(f[5:], datagram=False)) == 1


def test_signing_unsigned_forged_replayed_refused():
    stats = Counter()
    r = FrameReader(stats, SignatureChecker(KEY))
    good_mav, good_sink = encoder(KEY)
    f1 = ping(good_mav, good_sink)
    assert len(r.feed(f1)) == 1
    assert r.feed(f1) == [] and stats["replay_refused"] == 1
    plain_mav, plain_sink = encoder()
    assert r.feed(ping(plain_mav, plain_sink)) == [] and stats["unsigned_refused"] == 1
    evil_mav, evil_sink = encoder(bytes(32))
    assert r.feed(ping(evil_mav, evil_sink)) == [] and stats["forged_refused"] == 1
    old_mav, old_sink = encoder(KEY, sysid=7, timestamp=signing_timestamp_now() - 120 * 100_000)
    assert r.feed(ping(old_mav, old_sink)) == []  # a new stream two minutes in the past
    assert stats["replay_refused"] == 2


def test_forged_future_timestamp_does_not_lock_out_the_real_sender():
    """The attack on pymavlink's check_signature: a forged packet on the real sender's
    (link, sys, comp) stream with a timestamp far in the future. Verify-first ignores it."""
    stats = Counter()
    r = FrameReader(stats, SignatureChecker(KEY))
    real_mav, real_sink = encoder(KEY)
    assert len(r.feed(ping(real_mav, real_sink))) == 1
    evil_mav, evil_sink = encoder(bytes(32), timestamp=signing_timestamp_now() + 10**12)
    assert r.feed(ping(evil_mav, evil_sink)) == [] and stats["forged_refused"] == 1
    assert len(r.feed(ping(real_mav, real_sink, 1))) == 1  # still accepted

    # ... and pymavlink's own check is indeed vulnerable to it:
    victim = mavlink.MAVLink(None)
    victim.signing.secret_key = KEY
    victim.decode(bytearray(ping(real_mav, real_sink, 2)))
    try:
        victim.decode(bytearray(ping(evil_mav, evil_sink)))
    except mavlink.MAVError:
        pass
    try:
        victim.decode(bytearray(ping(real_mav, real_sink, 3)))
        locked_out = False
    except mavlink.MAVError:
        locked_out = True
    assert locked_out, "pymavlink fixed its check_signature; the note in framing.py can go"


def test_unsigned_heartbeat_allowed_only_when_configured():
    plain_mav, plain_sink = encoder()
    plain_mav.heartbeat_send(6, 8, 0, 0, 0)
    hb = plain_sink.frames.pop()
    assert FrameReader(signing=SignatureChecker(KEY)).feed(hb) == []
    assert len(FrameReader(signing=SignatureChecker(KEY, True)).feed(hb)) == 1
    assert FrameReader(signing=SignatureChecker(KEY, True)).feed(ping(plain_mav, plain_sink)) == []


def mutated_frames(n, seed):
    """Random bytes, truncations, bit flips of valid frames, absurd values (NaN yaw,
    out-of-range seq), unknown ids."""
    rng = random.Random(seed)
    mav, sink = encoder()
    mav.set_position_target_local_ned_send(
        0, 1, 1, 1, 0x9F8, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.nan, 0
    )
    mav.mission_item_int_send(1, 1, 60000, 2, 115, 0, 1, 0, 0, 0, 0, 0, 0, 0)
    mav.mission_request_int_send(1, 1, 65535)
    mav.command_long_send(1, 1, 176, 0, math.nan, math.inf, 0, 0, 0, 0, 0)
    mav.command_long_send(1, 1, 400, 0, math.nan, 0, 0, 0, 0, 0, 0)
    mav.mission_count_send(1, 1, 65535)
    mav.mission_set_current_send(1, 1, 9999)
    mav.command_long_send(1, 1, 511, 0, 1e30, -5, 0, 0, 0, 0, 0)
    mav.param_request_read_send(1, 1, b"\xff\xfe", -3)
    seeds = list(sink.frames)
    for _ in range(n):
        kind = rng.random()
        base = bytearray(rng.choice(seeds))
        if kind < 0.25:
            yield bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64)))
        elif kind < 0.45:
            yield bytes(base[: rng.randint(0, len(base) - 1)])
        elif kind < 0.8:
            for _ in range(rng.randint(1, 3)):
                base[rng.randrange(len(base))] ^= 1 << rng.randrange(8)
            yield bytes(base)
        else:
            yield bytes(base)  # valid frame with absurd values


def test_fuzz_direct_vehicle_keeps_flying():
    """>= 100 000 frames straight into the parse/handle entry point; the vehicle counts and
    ignores them, never raises, and still answers a command afterwards."""
    out = []
    cfg = MockConfig(lockstep=True)
    stats = Counter()
    v = Vehicle(cfg, out.append, 0.0)
    v.stats = stats
    reader = FrameReader(stats)
    handled = 0
    for i, frame in enumerate(mutated_frames(120_000, seed=11)):
        for msg in reader.feed(frame):
            v.handle(msg, i * 1e-4)
            handled += 1
        if i % 1000 == 0:
            v.tick(i * 1e-4)
    assert handled > 20_000
    assert stats["rx_bad_crc"] > 1000 and stats["rx_truncated"] > 1000
    assert stats["invalid_values"] > 0 and stats["out_of_range_seq"] > 0
    assert math.isfinite(v.dyn.heading_deg)
    out.clear()
    mav, sink = encoder()
    mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    for msg in reader.feed(sink.frames.pop()):
        v.handle(msg, 100.0)
    assert [m.get_type() for m in out] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
