"""The mock's own framing (``server.frame_v2``) gives the bytes pymavlink's ``MAVLink.send``
writes, for every message of the common dialect and PX4's PROTOCOL_VERSION, with trailing
zero bytes cut, through a sequence-number wrap and for other system / component ids."""

import random

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.px4 import ProtocolVersionMessage
from sitl_mock.server import frame_v2


class _Sink:
    def __init__(self):
        self.frames = []

    def write(self, buf):
        self.frames.append(bytes(buf))


def _message(cls, rng, zeros: bool):
    """An instance of ``cls`` with every field filled (zeros, or values of each field's type)."""
    values = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        i = cls.ordered_fieldnames.index(name)
        length = cls.array_lengths[i]
        if kind == "char":
            values.append(b"" if zeros else bytes(rng.randrange(97, 123) for _ in range(3)))
            continue
        if kind in ("float", "double"):
            draw = lambda: 0.0 if zeros else rng.uniform(-1e3, 1e3)  # noqa: E731
        else:
            bits = int("".join(c for c in kind if c.isdigit()) or 8)
            lo, hi = (0, 2**bits - 1) if kind.startswith("uint") else (-(2 ** (bits - 1)), 0)
            draw = lambda lo=lo, hi=hi: 0 if zeros else rng.randint(lo, max(hi, 1))  # noqa: E731
        values.append([draw() for _ in range(length)] if length else draw())
    return cls(*values)


def test_every_common_message_frames_as_pymavlink_does():
    rng = random.Random(7)
    sink = _Sink()
    ref = mavlink.MAVLink(sink, srcSystem=1, srcComponent=1)
    ours = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    classes = sorted(mavlink.mavlink_map.values(), key=lambda c: c.id)
    checked = 0
    for round_ in range(3):  # over 256 frames: the sequence number wraps
        for cls in classes:
            for zeros in (True, False):
                msg = _message(cls, rng, zeros)
                ref.send(msg)
                assert frame_v2(ours, msg) == sink.frames.pop(), (cls.msgname, zeros, round_)
                assert ours.seq == ref.seq
                checked += 1
    msg = ProtocolVersionMessage(200, 100, 203)
    ref.send(msg)
    assert frame_v2(ours, msg) == sink.frames.pop()
    assert checked > 256


def test_other_ids_and_a_message_framed_twice():
    sink = _Sink()
    ref = mavlink.MAVLink(sink, srcSystem=42, srcComponent=7)
    ours = mavlink.MAVLink(None, srcSystem=42, srcComponent=7)
    msg = ours.attitude_encode(123456, 0.0, 0.0, 1.25, 0.0, 0.0, 0.0)
    for _ in range(2):  # a past ATTITUDE sent again (REQUEST_MESSAGE p2) frames the same way
        ref.send(msg)
        assert frame_v2(ours, msg) == sink.frames.pop()
    assert "_pack" not in msg.__dict__  # the class's own method again afterwards
