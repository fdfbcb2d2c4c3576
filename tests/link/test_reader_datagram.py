"""The UDP reader's handling of a datagram (``ConnectionService._received_datagram``: the
messages posted, stamped, their .tlog records written together, then dispatched) against what
it did one message at a time (``conn.post_message(msg)`` then ``_received(msg)``): the same
.tlog bytes, the same messages to the same subscribers in the same order, the same link and
pymavlink connection state; and ``post_plain`` against ``mavfile.post_message``."""

import itertools
import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs_ilc.link.connection import plain_post_ok, post_plain  # noqa: E402
from gcs_ilc.link.mavparse import parse_datagram  # noqa: E402
from gcs_ilc.link.pymavlink_link import PymavlinkLink  # noqa: E402
from gcs_ilc.link.tlog import TlogWriter, read_tlog  # noqa: E402
from tests.link.udp_reader import READER_KINDS, step_frames  # noqa: E402


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _counter_clock(start: float):
    n = itertools.count()
    return lambda: start + 0.000137 * next(n)


def _link(tmp_path, name):
    link = PymavlinkLink(f"udpin:127.0.0.1:{_free_port()}")
    link._open()
    link._tlog = TlogWriter(tmp_path / f"{name}.tlog", clock=_counter_clock(1.7e9))
    link._state.system_id, link._state.component_id = 1, 1
    return link


def _frames(src=(1, 1), seq=0):
    enc = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    enc.seq = seq
    return enc


def _datagrams():
    """Lockstep steps (several frames a datagram), heartbeats of our vehicle and of another
    system, a ground station's, a battery (an instance field), a PARAM_VALUE, a gap in the
    sequence numbers, a MAVLink 1 frame and a cut one (both through ``parse_buffer``)."""
    out = []
    for k in range(30):
        frames = step_frames(k)
        if k % 7 == 3:
            frames = frames[:2]  # a lost frame: the sequence numbers jump
        out.append(b"".join(frames))
        if k % 10 == 0:
            e = _frames(seq=200 + k)
            hb = e.heartbeat_encode(2, 12, 157, 0x00060000 + k, 4)
            bat = e.battery_status_encode(0, 1, 1, 2500, [3900] * 10, 100, 1000, 900, 80)
            out.append(bytes(hb.pack(e)) + bytes(bat.pack(e)))
            other = _frames(src=(7, 1), seq=k)
            out.append(bytes(other.heartbeat_encode(2, 12, 0, 0, 4).pack(other)))
        if k == 12:
            g = _frames(src=(255, 190), seq=3)
            out.append(bytes(g.heartbeat_encode(6, 8, 0, 0, 4).pack(g)))
            pv = _frames(seq=9)
            out.append(bytes(pv.param_value_encode(b"COM_OF_LOSS_T", 1.0, 9, 100, 3).pack(pv)))
        if k == 20:
            v1 = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            m = mavlink2.MAVLink_attitude_message(2000, 0, 0, 0.1, 0, 0, 0)
            out.append(bytes(m.pack(v1, force_mavlink1=True)))
            out.append(b"".join(step_frames(k))[:-5])  # cut
    return out


def _feed(link, datagrams, per_message: bool):
    conn = link._conn
    for data in datagrams:
        msgs = parse_datagram(conn.mav, bytearray(data))
        plain = msgs is not None
        if msgs is None:
            msgs = conn.mav.parse_buffer(bytearray(data)) or ()
        if per_message:  # the reader before: each message posted, then handled
            for msg in msgs:
                conn.post_message(msg)
                link._received(msg)
        else:
            link._received_datagram(conn, msgs, plain)


def _conn_state(conn):
    def msgs(d):
        return {
            k: (v.get_type(), bytes(v.get_msgbuf()), v._timestamp)
            for k, v in d.items()
            if k not in ("MAV", "HOME")
        } | {"HOME": bytes(d["HOME"].get_msgbuf())}

    return (
        {s: msgs(v.messages) for s, v in conn.sysid_state.items()},
        dict(conn.last_seq),
        conn.mav_loss,
        conn.mav_count,
        conn.uptime,
        conn.timestamp,
        {s: (v.flightmode, v.armed, v.mav_type) for s, v in conn.sysid_state.items()},
        {k: dict(v.params) for k, v in conn.param_state.items()},
        conn.mav.total_packets_received,
    )


def test_a_datagram_at_once_is_what_one_message_at_a_time_was(tmp_path, monkeypatch):
    old, new = _link(tmp_path, "old"), _link(tmp_path, "new")
    try:
        with (
            old._subscribe(*READER_KINDS, "HEARTBEAT") as q_old,
            new._subscribe(*READER_KINDS, "HEARTBEAT") as q_new,
            old._subscribe("ATTITUDE") as a_old,
            new._subscribe("ATTITUDE") as a_new,
        ):
            datagrams = _datagrams()
            for link, per_message in ((old, True), (new, False)):
                # pymavlink's post_message stamps by time.time: the same stamps in both
                monkeypatch.setattr(time, "time", _counter_clock(1.8e9))
                _feed(link, datagrams, per_message)
            monkeypatch.undo()
            got = [_drain(q) for q in (q_old, q_new, a_old, a_new)]
        assert got[0] == got[1] and len(got[0]) > 60
        assert got[2] == got[3] and len(got[2]) == 31
        assert _conn_state(old._conn) == _conn_state(new._conn)
        assert old._conn.mav_loss > 0  # the gaps were counted
        for attr in ("custom_mode", "base_mode", "heartbeats"):
            assert getattr(old._state, attr) == getattr(new._state, attr)
        assert old._state.heartbeats == 3
        assert old._autopilots_heard == new._autopilots_heard == {1: 1, 7: 1}
        assert old._id_clash == new._id_clash == (255, 190)
        assert old._tlog.records == new._tlog.records > 90
        old._tlog.close()
        new._tlog.close()
        assert (tmp_path / "old.tlog").read_bytes() == (tmp_path / "new.tlog").read_bytes()
    finally:
        for link in (old, new):
            link._tlog = None
            link.close()


def _drain(q):
    out = []
    while not q.empty():
        m = q.get_nowait()
        out.append((m.get_type(), bytes(m.get_msgbuf()), m._rx_mono > 0))
    return out


def test_subscribers_are_seen_as_they_change(tmp_path):
    """The queues kept per message type follow every subscription made and ended."""
    link = _link(tmp_path, "subs")
    try:
        frames = b"".join(step_frames(1))
        with link._subscribe("ATTITUDE") as a:
            _feed(link, [frames], per_message=False)
            with link._subscribe("ATTITUDE", "GLOBAL_POSITION_INT") as b:
                _feed(link, [b"".join(step_frames(2))], per_message=False)
                assert [m.time_boot_ms for m in _msgs(b)] == [200, 200]
            _feed(link, [b"".join(step_frames(3))], per_message=False)
            assert [m.time_boot_ms for m in _msgs(a)] == [100, 200, 300]
            assert _msgs(b) == []
        _feed(link, [b"".join(step_frames(4))], per_message=False)
        assert _msgs(a) == []
        assert link._subscribers == []
    finally:
        link.close()


def _msgs(q):
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


_message = st.one_of(
    st.builds(
        lambda t, y: mavlink2.MAVLink_attitude_message(t, 0.0, 0.0, y, 0.0, 0.0, 0.0),
        st.integers(0, 2**32 - 1),
        st.floats(-3.0, 3.0),
    ),
    st.builds(lambda t: mavlink2.MAVLink_system_time_message(t, 5), st.integers(0, 2**64 - 1)),
    st.builds(lambda: mavlink2.MAVLink_heartbeat_message(2, 12, 157, 0, 4, 3)),
    st.builds(
        lambda i: mavlink2.MAVLink_battery_status_message(i, 1, 1, 2500, [3900] * 10, 1, 1, 1, 8),
        st.integers(0, 3),
    ),
    st.builds(lambda: mavlink2.MAVLink_gps_raw_int_message(0, 3, 1, 2, 3, 4, 5, 6, 7, 8)),
)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(_message, st.sampled_from([(1, 1), (2, 1), (51, 68)]), st.integers(0, 255)),
        max_size=40,
    )
)
def test_post_plain_is_post_message(sent):
    """Random messages (types ``post_plain`` declines among them), systems (a radio's too)
    and sequence numbers: the connection's state as ``post_message`` leaves it."""
    real_time = time.time
    conns = [mavutil.mavfile(None, "test") for _ in range(2)]
    declined = []
    try:
        for j, conn in enumerate(conns):
            assert plain_post_ok(conn)
            time.time = _counter_clock(1.9e9)  # pymavlink's stamps, the same in both
            for msg, src, seq in sent:
                m = _decode(msg, src, seq)
                if j == 0:
                    conn.post_message(m)
                elif not post_plain(conn, m):
                    declined.append((m.get_type(), src))
                    conn.post_message(m)
    finally:
        time.time = real_time
    assert _conn_state(conns[0]) == _conn_state(conns[1])
    # declined: what post_message keeps more state for (an instance field: BATTERY_STATUS's
    # id), and a radio's messages; plain messages of other systems are posted by post_plain
    want = [(m.get_type(), src) for m, src, _ in sent]
    want = [
        (k, src)
        for k, src in want
        if k in ("HEARTBEAT", "BATTERY_STATUS", "GPS_RAW_INT") or src == (51, 68)
    ]
    assert declined == want


def _decode(msg, src, seq):
    enc = _frames(src=src, seq=seq)
    buf = bytes(msg.pack(enc))
    dec = mavlink2.MAVLink(None)
    dec.robust_parsing = True
    (m,) = dec.parse_buffer(buf)
    return m


def test_a_tlog_changed_while_a_datagram_is_handled_gets_its_records(tmp_path):
    """The next trial's .tlog set while a datagram's messages are being posted (the flying
    thread's ``set_tlog``, which closes the one before): the records go to the new one, none
    is lost."""
    link = _link(tmp_path, "first")
    conn = link._conn
    try:
        frames = b"".join(step_frames(5))
        msgs = parse_datagram(conn.mav, bytearray(frames))
        posted = []

        def post(msg):  # pymavlink's, and the trial's switch after the first message
            posted.append(msg)
            type(conn).post_message(conn, msg)
            if len(posted) == 1:
                link.set_tlog(tmp_path / "second.tlog")

        conn.post_message = post
        link._received_datagram(conn, msgs, plain=False)
        assert len(posted) == 3
        link._tlog.close()
        assert (tmp_path / "first.tlog").read_bytes() == b""
        records = list(read_tlog(tmp_path / "second.tlog"))
        assert [bytes(p) for _, p in records] == step_frames(5)
    finally:
        link.close()
