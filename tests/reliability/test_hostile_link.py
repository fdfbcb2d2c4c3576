"""A hostile link between gcs-ilc and its vehicle: a UDP proxy in the middle adds garbage
bytes, a flood of another system's traffic (heartbeats, attitude, acks, out-of-order mission
requests) and, with signing, unsigned, forged and replayed copies of the vehicle's packets.
gcs-ilc flies its own vehicle as if nothing happened, never addresses another system, refuses
and counts what is not genuinely signed, and its key reaches no file it writes."""

from __future__ import annotations

import os
import random
import threading

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs_ilc.link import open_link, wire  # noqa: E402
from sitl_mock.framing import signing_timestamp_now  # noqa: E402
from tests.link.conftest import KEY_HEX, expected_heading  # noqa: E402
from tests.reliability.udp_proxy import Frames, UdpProxy, mavlink_parser  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402

pytestmark = pytest.mark.sitl


class HostileProxy(UdpProxy):
    """gcs-ilc <-> proxy <-> sitl-mock; injects toward gcs-ilc."""

    def __init__(self, mock_port: int, seed: int = 5, replay: bool = False):
        super().__init__(mock_port)
        self.rng = random.Random(seed)
        self.uplink: list[bytes] = []  # everything gcs-ilc sent
        self.replay = replay
        self.captured: list[bytes] = []  # genuine downlink datagrams, replayed later
        self.injected = 0
        self.frames = Frames()
        self.other = mavlink2.MAVLink(self.frames, srcSystem=2, srcComponent=1)  # another vehicle
        self.forger = mavlink2.MAVLink(self.frames, srcSystem=1, srcComponent=1)  # "our" vehicle
        self.forger.signing.secret_key = bytes(32)  # the wrong key
        self.forger.signing.sign_outgoing = True
        self.forger.signing.timestamp = 10**13  # far future: must not lock the real one out
        self.unsigned = mavlink2.MAVLink(self.frames, srcSystem=1, srcComponent=1)
        self.watch_command: int | None = None  # COMMAND_ACKs of this command set command_acked
        self.command_acked = threading.Event()
        self.start()

    def on_up(self, data):
        self.uplink.append(data)
        return data

    def on_down(self, data):
        if self.watch_command is not None:
            for m in self.messages(data, "down"):
                if m.get_type() == "COMMAND_ACK" and m.command == self.watch_command:
                    self.command_acked.set()
        if self.replay and self.rng.random() < 0.05:
            self.captured.append(data)
        return data

    def on_idle(self):
        if self.gcs is None:
            return
        r, o = self.rng, self.other
        frames = [
            bytes(r.getrandbits(8) for _ in range(r.randint(1, 80))),  # garbage
            b"\xfd" + bytes(r.getrandbits(8) for _ in range(30)),  # a bad MAVLink 2 frame
        ]
        o.heartbeat_send(2, 12, 0, r.randint(0, 2**32 - 1), 4)
        o.attitude_send(r.randint(0, 2**31), 0, 0, r.uniform(-3, 3), 0, 0, 0)
        o.command_ack_send(176, 0, 0, 0, 255, 190)
        o.mission_request_int_send(255, 190, r.randint(0, 500), 0)
        o.position_target_local_ned_send(
            r.randint(0, 2**31), 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, r.uniform(-3, 3), 0
        )
        if self.replay:
            self.forger.heartbeat_send(2, 12, 0, 0, 4)  # forged: wrong key
            self.forger.attitude_send(r.randint(0, 2**31), 0, 0, 1.0, 0, 0, 0)
            self.unsigned.attitude_send(r.randint(0, 2**31), 0, 0, 1.0, 0, 0, 0)
            if self.captured:
                frames.append(r.choice(self.captured))  # replayed genuine packet
        for f in frames + self.frames.take():
            self.to_gcs(f)
            self.injected += 1


def _targets(uplink: list[bytes]) -> set[int]:
    """target_system of every message gcs-ilc sent (0: broadcast)."""
    rx = mavlink_parser()
    out = set()
    for d in uplink:
        for m in rx.parse_buffer(d) or []:
            if hasattr(m, "target_system"):
                out.add(m.target_system)
    return out


def _fly(url, key=None, tlog=None):
    """One trial of system 1, named (vehicle.system_id): the proxy's system 2 is another
    vehicle on the link, and with none named gcs-ilc would refuse to choose."""
    h0 = 10.0
    u = h0 + 20 * np.sin(np.arange(60) * 2 * np.pi / 40)
    link = open_link(url, transport="upload", lockstep=True, signing_key=key, system_id=1)
    try:
        info = link.connect(timeout_s=20)
        link.rest_at(h0, 1e-6, 5, 20.0)
        link.set_tlog(tlog)
        rec = link.fly_trial(u, 0.1)
        link.set_tlog(None)
        link.signing_seen = link._conn.mav.signing  # its counters, kept past close()
        return info, rec, link, expected_heading(u, h0)
    finally:
        link.close()


def test_garbage_floods_and_other_systems_are_ignored():
    with start_mock(
        "--lockstep", "--initial-heading-deg", "10", trace=False, ready_timeout_s=60
    ) as mock:
        proxy = HostileProxy(mock.port)
        try:
            # a lost report (the GCS socket's 4 MiB receive buffer makes an overflow unlikely)
            # makes a trial invalid and it is flown again, as a campaign does
            # (vehicle.trial_retries); what must never happen is a wrong or foreign sample
            for _attempt in range(3):
                info, rec, link, want = _fly(f"udpout:127.0.0.1:{proxy.port}")
                if rec.valid:
                    break
                assert "missing" in rec.reason, rec.reason
        finally:
            proxy.close()
    assert proxy.injected > 500
    assert (info.system_id, info.autopilot) == (1, "ideal")
    assert rec.valid, rec.reason
    np.testing.assert_allclose(rec.heading_deg, want, rtol=0, atol=1e-5)
    assert _targets(proxy.uplink) <= {0, 1}, "gcs-ilc addressed another system"
    assert len(link._subscribers) == 0  # nothing left queued for another system's traffic


def test_signing_refuses_and_counts_unsigned_forged_and_replayed(tmp_path):
    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY_HEX)
    key = wire.load_signing_key(str(key_file))
    tlog = tmp_path / "trial.tlog"
    with start_mock(
        "--lockstep",
        "--initial-heading-deg",
        "10",
        "--signing-key-file",
        str(key_file),
        trace=False,
        ready_timeout_s=60,
    ) as mock:
        proxy = HostileProxy(mock.port, replay=True)
        try:
            info, rec, link, want = _fly(f"udpout:127.0.0.1:{proxy.port}", key=key, tlog=tlog)
            # uplink: the same three kinds toward the vehicle
            forger = mavlink2.MAVLink(Frames(), srcSystem=255, srcComponent=190)
            forger.signing.secret_key = bytes(32)
            forger.signing.sign_outgoing = True
            forger.signing.timestamp = 10**13
            forger.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)  # disarm, forged
            plain = mavlink2.MAVLink(Frames(), srcSystem=255, srcComponent=190)
            plain.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)  # disarm, unsigned
            for b in forger.file.buf + plain.file.buf + proxy.uplink[-5:]:  # + replays
                proxy.to_vehicle(b)
            # then a genuine request on a stream of its own: the vehicle reads its one socket
            # in order, so its answer means every datagram above was judged and counted
            # before the mock is stopped (stopped at once, they could still sit unread)
            proxy.watch_command = mavlink2.MAV_CMD_REQUEST_MESSAGE
            genuine = mavlink2.MAVLink(Frames(), srcSystem=255, srcComponent=190)
            genuine.signing.secret_key = key
            genuine.signing.sign_outgoing = True
            genuine.signing.link_id = 9
            genuine.signing.timestamp = signing_timestamp_now()
            genuine.command_long_send(
                1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
            proxy.to_vehicle(genuine.file.buf[0])
            assert proxy.command_acked.wait(20), "the vehicle never answered a genuine request"
        finally:
            proxy.close()
        stats = mock.stop()
    assert rec.valid, rec.reason
    np.testing.assert_allclose(rec.heading_deg, want, rtol=0, atol=1e-5)
    signing = link.signing_seen
    assert signing.badsig_count > 0, "forged and replayed packets were not refused"
    # reject_count: every refused packet, the unsigned ones too (badsig_count: bad signatures)
    assert signing.reject_count > signing.badsig_count, "unsigned packets were not counted"
    counts = {k: v for k, v in rec.stats.items() if k.startswith("signing_")}
    # what the run folder keeps (the trial's link stats)
    assert counts["signing_bad_signature_or_replayed"] > 0, counts
    assert counts["signing_unsigned_refused"] > 0, counts
    assert counts["signing_good_signature"] > len(want), counts
    assert stats["forged_refused"] > 0 and stats.get("unsigned_refused", 0) > 0, stats
    assert stats.get("replay_refused", 0) > 0 or stats.get("forged_refused", 0) > 1, stats
    assert _targets(proxy.uplink) <= {0, 1}
    blob = tlog.read_bytes()
    assert key not in blob and KEY_HEX.encode() not in blob
    assert KEY_HEX not in repr(link) and key.hex() not in repr(link)
