"""The mock's own framing (``server.frame_v2``) gives the bytes pymavlink's ``MAVLink.send``
writes, for every message of the common dialect and PX4's PROTOCOL_VERSION, with trailing
zero bytes cut, through a sequence-number wrap and for other system / component ids; and
``server.frame_v2_fields`` (a message given as its class and values) gives them too."""

import random

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.px4 import ProtocolVersionMessage
from sitl_mock.server import frame_v2, frame_v2_fields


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


def _values(cls, rng, zeros: bool) -> tuple:
    msg = _message(cls, rng, zeros)
    return tuple(getattr(msg, name) for name in cls.fieldnames)


def test_framing_from_values_gives_pymavlinks_bytes_for_every_message_it_takes():
    """``frame_v2_fields`` (the mock's reports, no message object) against ``MAVLink.send``
    of the message built from the same values; None for the classes it leaves to frame_v2."""
    rng = random.Random(11)
    sink = _Sink()
    ref = mavlink.MAVLink(sink, srcSystem=1, srcComponent=1)
    ours = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    taken = 0
    for round_ in range(3):  # the sequence number wraps
        for cls in sorted(mavlink.mavlink_map.values(), key=lambda c: c.id):
            for zeros in (True, False):
                values = _values(cls, rng, zeros)
                seq = ours.seq
                frame = frame_v2_fields(ours, cls, values)
                if frame is None:
                    assert ours.seq == seq
                    continue
                ref.send(cls(*values))
                assert frame == sink.frames.pop(), (cls.msgname, zeros, round_)
                assert ours.seq == ref.seq
                taken += 1
    assert taken > 256


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=100, deadline=None)
@given(
    t_ms=st.integers(0, 2**32 - 1),
    att=st.tuples(_f32, _f32, _f32, _f32, _f32, _f32),
    pos=st.tuples(_f32, _f32, _f32, _f32, _f32, _f32),
    ints=st.tuples(
        st.integers(-(2**31), 2**31 - 1),
        st.integers(-(2**31), 2**31 - 1),
        st.integers(-(2**31), 2**31 - 1),
        st.integers(-(2**31), 2**31 - 1),
        st.integers(-(2**15), 2**15 - 1),
        st.integers(-(2**15), 2**15 - 1),
        st.integers(-(2**15), 2**15 - 1),
        st.integers(0, 2**16 - 1),
    ),
    landed=st.integers(0, 255),
    seq=st.integers(0, 255),
    src=st.tuples(st.integers(0, 255), st.integers(0, 255)),
)
def test_the_reports_the_mock_sends_most_frame_as_pymavlink_does(
    t_ms, att, pos, ints, landed, seq, src
):
    """The px4 / ardupilot streams that go out as values (``Autopilot._report``) over their
    fields' whole ranges, NaN and infinities included, at any sequence number and ids."""
    sink = _Sink()
    ref = mavlink.MAVLink(sink, srcSystem=src[0], srcComponent=src[1])
    ours = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    ref.seq = ours.seq = seq
    for cls, values in (
        (mavlink.MAVLink_attitude_message, (t_ms, *att)),
        (mavlink.MAVLink_local_position_ned_message, (t_ms, *pos)),
        (mavlink.MAVLink_global_position_int_message, (t_ms, *ints)),
        (mavlink.MAVLink_extended_sys_state_message, (landed % 5, landed)),
    ):
        ref.send(cls(*values))
        assert frame_v2_fields(ours, cls, values) == sink.frames.pop(), cls.msgname
        assert ours.seq == ref.seq
