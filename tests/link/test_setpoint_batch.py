"""A lockstep window's top-up in one datagram (``RealStream._send_setpoints``) against the
setpoints sent one by one (``_send_hover_setpoint``): the same frames in the same order, with
the same sequence numbers, counters and .tlog records (one per frame), in datagrams of at most
``SETPOINT_DATAGRAM_BYTES``; and sitl-mock's reader takes every frame of such a datagram."""

import os
import socket
from collections import Counter

os.environ.setdefault("MAVLINK20", "1")

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from gcs_ilc.link.flight_ops import HoverPoint  # noqa: E402
from gcs_ilc.link.pymavlink_link import PymavlinkLink  # noqa: E402
from gcs_ilc.link.tlog import TlogWriter, read_tlog  # noqa: E402
from sitl_mock.framing import FrameReader  # noqa: E402


def _pair(tmp_path, name, seq):
    """A link sending to a socket of ours (the vehicle's end), and that socket."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(2.0)
    link = PymavlinkLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}")
    link._open()
    link._tlog = TlogWriter(tmp_path / f"{name}.tlog")
    link._state.system_id, link._state.component_id = 1, 1
    link.hover = HoverPoint(1.5, -2.25, -3.0)
    link._conn.mav.seq = seq
    return link, vehicle


def _datagrams(vehicle, nbytes):
    out, got = [], 0
    while got < nbytes:
        data = vehicle.recv(65535)
        out.append(data)
        got += len(data)
    return out


_heading = st.floats(-720.0, 720.0, allow_nan=False) | st.sampled_from([0.0, -0.0, 180.0])


@settings(max_examples=40, deadline=None)
@given(
    items=st.lists(st.tuples(_heading, st.integers(1, 2**32 - 1)), min_size=1, max_size=40),
    seq=st.integers(0, 255),
    same_heading=st.booleans(),
)
def test_a_top_up_sends_the_frames_sent_one_by_one(tmp_path_factory, items, seq, same_heading):
    tmp = tmp_path_factory.mktemp("batch")
    if same_heading:  # a rest: the same heading object at every step
        h = items[0][0]
        items = [(h, t) for _, t in items]
    one, v_one = _pair(tmp, "one", seq)
    many, v_many = _pair(tmp, "many", seq)
    try:
        for heading, tag in items:
            one._send_hover_setpoint(heading, tag)
        many._send_setpoints(items)
        mine = one._conn.mav
        theirs = many._conn.mav
        assert (theirs.seq, theirs.total_packets_sent, theirs.total_bytes_sent) == (
            mine.seq,
            mine.total_packets_sent,
            mine.total_bytes_sent,
        )
        singles = _datagrams(v_one, mine.total_bytes_sent)
        batched = _datagrams(v_many, theirs.total_bytes_sent)
        assert len(singles) == len(items)
        assert b"".join(batched) == b"".join(singles)
        limit = many.SETPOINT_DATAGRAM_BYTES
        assert all(len(d) <= limit for d in batched)
        sizes, size = [], limit
        for d in singles:  # greedy: a frame goes in the datagram so far while it fits
            if size + len(d) > limit:
                sizes.append(0)
                size = 0
            sizes[-1] += len(d)
            size += len(d)
        assert [len(d) for d in batched] == sizes
        one._tlog.close()
        many._tlog.close()
        assert [p for _, p in read_tlog(many._tlog.path)] == singles
        assert all(u & 3 == 3 for u, _ in read_tlog(many._tlog.path))  # outgoing
        reader = FrameReader(Counter(), None)
        got = [m for d in batched for m in reader.feed(d, True)]
        alone = [m for d in singles for m in FrameReader(Counter(), None).feed(d, True)]
        assert [(m.time_boot_ms, m.yaw) for m in got] == [(m.time_boot_ms, m.yaw) for m in alone]
        assert len(got) == len(items)
    finally:
        for link, s in ((one, v_one), (many, v_many)):
            link._tlog.close()
            link._conn.close()
            s.close()


def test_a_signing_link_sends_one_by_one(tmp_path):
    link, vehicle = _pair(tmp_path, "signed", 0)
    try:
        link._conn.mav.signing.sign_outgoing = True
        link._conn.mav.signing.secret_key = bytes(32)
        link._conn.mav.signing.link_id = 0
        link._conn.mav.signing.timestamp = 1
        link._send_setpoints([(10.0, 100), (20.0, 200), (30.0, 300)])
        assert len(_datagrams(vehicle, link._conn.mav.total_bytes_sent)) == 3
    finally:
        link._tlog.close()
        link._conn.close()
        vehicle.close()
