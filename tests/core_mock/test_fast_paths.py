"""The mock's shortcuts give what the code they stand for gives, bit for bit: each is compared
with that code (kept here as it was, or pymavlink's own) over its inputs' whole ranges."""

import math
import select
import socket
import struct

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.autopilot import _headings_exact, _linear_at, _Stream
from sitl_mock.config import MockConfig
from sitl_mock.dynamics import HeadingDynamics, Plant
from sitl_mock.px4 import (
    DROP_FORCE,
    DROP_INVALID,
    DROP_NOT_OFFBOARD,
    ESTIMATED,
    PX4_MODES,
    Px4,
)
from sitl_mock.server import MAX_DATAGRAM, Server, UdpTransport

_any = st.floats(allow_nan=True, allow_infinity=True)
_wire = st.floats(allow_nan=True, allow_infinity=True, width=32)  # a float32 field on the wire
_finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


# ---------------------------------------------------------------- quiet ticks' headings
def _advance_chain(h, y_now, dy, k0, m, tick, sample, step):
    """HeadingPath.advance tick by tick (the rate limit on): every heading."""
    out = []
    for j in range(m):
        frac = (k0 + j * tick) / sample
        frac = 1.0 if 1.0 < frac else frac
        desired = y_now + frac * dy
        prev = h
        d = desired - prev
        h = prev + max(-step, min(step, d))
        out.append((h, desired))
    return out


@settings(max_examples=400, deadline=None)
@given(
    h=_any,
    y_now=_any,
    dy=st.one_of(_any, st.floats(-1.0, 1.0)),
    near=st.floats(-400.0, 400.0),
    k0=st.integers(0, 100_000),
    m=st.integers(1, 40),
    tick=st.sampled_from([2500, 4000, 1000]),
    step=st.floats(1e-6, 50.0),
)
def test_every_tick_reaches_p_z_exactly_when_the_shortcut_says_so(
    h, y_now, dy, near, k0, m, tick, step
):
    """``_headings_exact`` true: the rate-limited chain of headings is P(z)'s values
    themselves, bit for bit (what lets quiet ticks compute only the headings read)."""
    sample = 100_000
    if math.isfinite(near) and abs(near) > 1:  # headings close to one another, often
        h, y_now = near + (h % 1.0 if math.isfinite(h) else h), near
    y_end = y_now + dy
    lo, hi = (y_now, y_end) if y_now <= y_end else (y_end, y_now)
    if not _headings_exact(h, lo, hi, step):
        return
    for j, (got, desired) in enumerate(_advance_chain(h, y_now, dy, k0, m, tick, sample, step)):
        assert _bits(got) == _bits(desired)
        assert _bits(desired) == _bits(_linear_at(y_now, dy, k0 + j * tick, sample))


def test_the_shortcut_declines_near_zero_and_past_the_limit():
    assert not _headings_exact(0.1, -0.1, 0.2, 1.0)  # either side of zero
    assert not _headings_exact(1.0, 1.0, 2.5, 10.0)  # beyond a factor of two
    assert not _headings_exact(30.0, 30.0, 31.0, 0.5)  # a tick could be limited
    assert not _headings_exact(math.nan, 30.0, 30.1, 1.0)
    assert _headings_exact(30.0, 30.0, 30.1, 1.0)
    assert _headings_exact(-30.0, -30.1, -30.0, 1.0)


# ---------------------------------------------------------------- P(z)'s step
def _old_step(d: HeadingDynamics, target_deg: float) -> float:
    """HeadingDynamics.step as it was (one loop, the state past the last read as 0.0)."""
    x = target_deg - d.h0_deg
    b, a, z = d._b, d._a, d._z
    y = b[0] * x + (z[0] if z else 0.0)
    for i in range(len(z)):
        nxt = z[i + 1] if i + 1 < len(z) else 0.0
        z[i] = b[i + 1] * x + nxt - a[i + 1] * y
    d.target_deg = float(target_deg)
    d.heading_deg = d.h0_deg + y
    d.steps += 1
    return d.heading_deg


@settings(max_examples=200, deadline=None)
@given(
    num=st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=4),
    den_tail=st.lists(st.floats(-0.3, 0.3), min_size=0, max_size=3),
    targets=st.lists(st.one_of(_finite, st.just(-0.0)), min_size=1, max_size=30),
    h0=_finite,
)
def test_p_z_steps_as_before(num, den_tail, targets, h0):
    plant = Plant(tuple(num), (1.0, *den_tail))
    new, old = HeadingDynamics(plant, h0), HeadingDynamics(plant, h0)
    for u in targets:
        assert _bits(new.step(u)) == _bits(_old_step(old, u))
        assert [_bits(z) for z in new._z] == [_bits(z) for z in old._z]


# ---------------------------------------------------------------- px4's setpoint fields
def _old_fields(msg):
    """What Px4.accept_setpoint read from a setpoint before (lists and generators)."""
    m = msg.type_mask
    vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
    fields = [math.nan if m & (1 << i) else vals[i] for i in range(9)]
    pos, vel, acc = fields[0:3], fields[3:6], fields[6:9]
    has = [any(math.isfinite(c) for c in g) for g in (pos, vel, acc)]
    return pos, vel, acc, has


class _OldPx4(Px4):
    """Px4 with accept_setpoint as it was (with the drops counted where it returned, as
    Px4._dropped does since --trace-drops)."""

    def accept_setpoint(self, msg):
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            return super().accept_setpoint(msg)
        pos, vel, acc, has = _old_fields(msg)
        m = msg.type_mask
        if has[2] and m & 0x200:
            self._dropped(msg, DROP_FORCE)
            self.text(
                mavlink.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED force not supported"
            )
            return
        if not any(has):
            self._dropped(msg, DROP_INVALID)
            self.stats["setpoints_invalid"] += 1
            self.text(mavlink.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED invalid")
            return
        yaw = None if m & 0x400 else msg.yaw
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        self.sp_time_us = self.t_us
        if self.mode != PX4_MODES["OFFBOARD"]:
            self._dropped(msg, DROP_NOT_OFFBOARD)
            return
        cur = self.loop.position if self.sp_position is None else self.sp_position
        new_pos = [pos[i] if math.isfinite(pos[i]) else cur[i] for i in range(3)]
        new_vel = [v if math.isfinite(v) else 0.0 for v in vel] if has[1] else None
        if not has[0]:
            new_pos = list(cur)
        self._store_setpoint(new_pos, new_vel, yaw)
        if (
            self.armed
            and not self.flying
            and (
                (math.isfinite(pos[2]) and pos[2] < self.loop.position[2])
                or (math.isfinite(vel[2]) and vel[2] < 0)
                or (math.isfinite(acc[2]) and acc[2] < 0)
            )
        ):
            self.hold_position = list(self.loop.position)
            self._start_flying()


def _state(ap):
    return repr(
        (ap.sp_position, ap.sp_velocity, ap.sp_yaw_deg, ap.sp_time_us, ap.flying)
        + (ap.hold_position, dict(ap.stats))
    )


@settings(max_examples=300, deadline=None)
@given(
    mask=st.integers(0, 0xFFFF),
    values=st.lists(_wire, min_size=10, max_size=10),
    offboard=st.booleans(),
    armed=st.booleans(),
    sp=st.one_of(st.none(), st.lists(_finite, min_size=3, max_size=3)),
)
def test_px4_takes_setpoint_fields_as_before(mask, values, offboard, armed, sp):
    cfg = MockConfig(autopilot="px4", lockstep=True)
    out = ([], [])
    aps = [cls(cfg, o.append, 0.0) for cls, o in zip((Px4, _OldPx4), out, strict=True)]
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *values[:9], values[9], 0.0
    )
    for ap in aps:
        ap.mode = PX4_MODES["OFFBOARD"] if offboard else ap.mode
        ap.armed = armed
        ap.sp_position = None if sp is None else list(sp)
        ap.accept_setpoint(msg)
    assert _state(aps[0]) == _state(aps[1])
    encs = [mavlink.MAVLink(None, srcSystem=1, srcComponent=1) for _ in out]
    assert [m.pack(encs[0]) for m in out[0]] == [m.pack(encs[1]) for m in out[1]]


# ---------------------------------------------------------------- px4's stream pacing
@settings(max_examples=500, deadline=None)
@given(
    mid=st.sampled_from([*ESTIMATED, mavlink.MAVLINK_MSG_ID_SYS_STATUS]),
    t_us=st.integers(0, 10**10),
    back_us=st.integers(-(10**6), 10**7),
    interval_us=st.integers(1000, 10**7),
    sample=st.integers(0, 5),
    last_sample=st.integers(-1, 5),
)
def test_px4_due_next_is_due_then_earliest(mid, t_us, back_us, interval_us, sample, last_sample):
    cfg = MockConfig(autopilot="px4", lockstep=True)
    ap = Px4(cfg, lambda m: None, 0.0)
    ap.t_us, ap._sample = t_us, sample
    a = _Stream(interval_us, interval_us, t_us - back_us, last_sample)
    b = _Stream(interval_us, interval_us, t_us - back_us, last_sample)
    assert ap._due_next(mid, a) == (ap._due(mid, b), ap._earliest_due_us(b))
    assert a == b


# ---------------------------------------------------------------- reports framed by the server
class _Sink:
    def __init__(self):
        self.frames = []

    def write(self, buf):
        self.frames.append(bytes(buf))


class _List:
    datagram = True
    url = "list"

    def __init__(self):
        self.sent = []

    def send(self, data):
        self.sent.append(bytes(data))
        return True

    def recv(self):
        return []

    def fileno(self):
        return -1

    def close(self):
        pass


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_i32 = st.integers(-(2**31), 2**31 - 1)
_i16 = st.integers(-(2**15), 2**15 - 1)


@settings(max_examples=200, deadline=None)
@given(
    t_ms=st.integers(0, 2**32 - 1),
    f=st.lists(_f32, min_size=14, max_size=14),
    ints=st.tuples(_i32, _i32, _i32, _i32, _i16, _i16, _i16, st.integers(0, 2**16 - 1)),
    small=st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 2**16 - 1)),
    seq=st.integers(0, 255),
    ids=st.tuples(st.integers(1, 255), st.integers(0, 255)),
)
def test_server_frames_reports_from_values_as_pymavlink_does(t_ms, f, ints, small, seq, ids):
    """Server._send_fields (its inline framing) against pymavlink's MAVLink.send of the
    message built from the same values, for every report the vehicles give as values."""
    cfg = MockConfig(autopilot="px4", lockstep=True, system_id=ids[0], component_id=ids[1])
    server = Server(cfg, transport=_List())
    sink = _Sink()
    ref = mavlink.MAVLink(sink, srcSystem=ids[0], srcComponent=ids[1])
    M = mavlink
    reports = (
        (M.MAVLink_attitude_message, (t_ms, *f[:6])),
        (M.MAVLink_local_position_ned_message, (t_ms, *f[6:12])),
        (M.MAVLink_global_position_int_message, (t_ms, *ints)),
        (M.MAVLink_extended_sys_state_message, (small[0] % 5, small[1])),
        (
            M.MAVLink_position_target_local_ned_message,
            (t_ms, small[1], small[2], *f[:11]),
        ),
    )
    for cls, values in reports:
        server._pending.clear()
        server.tx_mav.seq = ref.seq = seq
        server._send_fields(cls, values)
        ref.send(cls(*values))
        assert server._pending == [sink.frames.pop()], cls.msgname
        assert server.tx_mav.seq == ref.seq


def _old_chunks(pending):
    """Server._flush's packing as it was: whole frames, up to MAX_DATAGRAM a datagram."""
    out, chunk = [], b""
    for buf in pending:
        if chunk and len(chunk) + len(buf) > MAX_DATAGRAM:
            out.append(chunk)
            chunk = b""
        chunk += buf
    if chunk:
        out.append(chunk)
    return out


@settings(max_examples=200, deadline=None)
@given(sizes=st.lists(st.integers(1, 280), min_size=1, max_size=30))
def test_flush_packs_datagrams_as_before(sizes):
    server = Server(MockConfig(autopilot="px4", lockstep=True), transport=_List())
    server.transport.sent.clear()
    pending = [bytes([i % 251]) * n for i, n in enumerate(sizes)]
    server._pending[:] = pending
    server._flush(0.0)
    assert server.transport.sent == _old_chunks(pending)
    assert not server._pending


# ---------------------------------------------------------------- the UDP read
def test_udp_reads_whole_datagrams_into_one_kept_buffer():
    t = UdpTransport("udpin", "127.0.0.1", 0)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sizes = [1, 17, 280, 1200, 9000, 65507, 3]
        sent = [bytes((i * 7 + j) % 256 for j in range(n)) for i, n in enumerate(sizes)]
        for data in sent:
            client.sendto(data, ("127.0.0.1", t.port))
        got = []
        while len(got) < len(sent) and select.select([t.sock], [], [], 5.0)[0]:
            got += t.recv()
        assert got == sent
        assert all(type(d) is bytes for d in got)
        assert t.new_peer and t.peer[1] == client.getsockname()[1]
        first = got[0]
        client.sendto(b"\xff" * 50, ("127.0.0.1", t.port))
        select.select([t.sock], [], [], 5.0)
        more = t.recv()
        assert more == [b"\xff" * 50] and first == sent[0]  # earlier reads are copies
        assert t.recv() == []
    finally:
        client.close()
        t.close()
