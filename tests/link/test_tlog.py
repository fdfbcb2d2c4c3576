"""The .tlog writer: what it writes is what pymavlink and mavlogdump read back."""

import os
import subprocess
import sys

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs_ilc.link.tlog import TlogWriter, read_tlog  # noqa: E402


class _Sink:
    def __init__(self):
        self.packets = []

    def write(self, buf):
        self.packets.append(bytes(buf))


def _packets(signed: bool):
    sink = _Sink()
    mav = mavlink2.MAVLink(sink, srcSystem=1, srcComponent=1)
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = 1
    mav.heartbeat_send(2, 12, 157, 0x00060000, 4)
    for k in range(20):
        mav.attitude_send(100 * k, 0.0, 0.0, -3.0 + 0.3 * k, 0.0, 0.0, 0.0)
        mav.named_value_int_send(100 * k, b"ilc_seq", k)
    mav.mission_item_int_send(1, 1, 3, 2, 115, 0, 1, 350.0, 0, 0, 0, -100000000, 0, 0, 0)
    return sink.packets


def _read_back(path):
    conn = mavutil.mavlink_connection(str(path))
    out = []
    while (m := conn.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            out.append((m.get_type(), m.to_dict(), bytes(m.get_msgbuf())))
    conn.close()
    return out


def test_round_trip_both_directions_signed_and_unsigned(tmp_path):
    """mavutil reads back exactly the packets written, in order, with their fields."""
    path = tmp_path / "t.tlog"
    packets = _packets(signed=False) + _packets(signed=True)
    w = TlogWriter(path)
    for i, p in enumerate(packets):
        w.write(p, outgoing=bool(i % 2), time_s=1.7e9 + i * 0.01)
    w.close()
    w.write(packets[0], outgoing=False)  # ignored after close
    records = list(read_tlog(path))
    assert [bytes(p) for _, p in records] == packets
    assert [u & 3 for u, _ in records] == [3 * (i % 2) for i in range(len(packets))]
    back = _read_back(path)
    assert [b for *_, b in back] == packets
    ref = mavlink2.MAVLink(_Sink())
    ref.robust_parsing = True
    expected = []
    for p in packets:
        m = ref.parse_char(p)
        expected.append((m.get_type(), m.to_dict()))
    assert [(t, d) for t, d, _ in back] == expected


def test_mavlogdump_reads_it(tmp_path):
    path = tmp_path / "t.tlog"
    w = TlogWriter(path)
    for p in _packets(signed=False):
        w.write(p, outgoing=False)
    w.flush()
    w.close()
    dump = os.path.join(os.path.dirname(sys.executable), "mavlogdump.py")
    cmd = [sys.executable, dump, "--types", "ATTITUDE", "--format", "csv", str(path)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=True).stdout
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert lines[0].startswith("timestamp,")
    assert len(lines) == 1 + 20
