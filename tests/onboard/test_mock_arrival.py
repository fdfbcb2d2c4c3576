"""The px4 mock in real time handles a frame no earlier than it was read from the socket.

Its loop reads the clock, brings the vehicle up to it, then reads the socket. A frame that
came in between (during the catch-up's work, or while the process was not run) used to be
handled at the older time: a setpoint acted, and was traced as arrived, before the player had
sent it, and a TIMESYNC request was answered with a time before it was read. Seen in
tests/onboard/test_fly_equals_simulate.py with the mock stopped ~140 ms: samples 50 and 51
both traced as arrived 4977.5 ms after t0, sample 51 sent at 5100 ms, so its arrival was
not found. PX4 stamps what its MAVLink receiver reads with the time it reads it
(hrt_absolute_time in MavlinkTimesync::handle_message, docs/autopilots.md)."""

from __future__ import annotations

import io

from pymavlink.dialects.v20 import common as mavlink

import sitl_mock.server as server_mod
from sitl_mock.config import MockConfig

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


class FakeTransport:
    url = "fake"
    kind = "udpin"
    new_peer = False
    datagram = True

    def __init__(self):
        self.inbox: list[bytes] = []
        self.sent: list[bytes] = []

    def recv(self):
        out, self.inbox = self.inbox, []
        return out

    def send(self, data):
        self.sent.append(bytes(data))
        return True

    def fileno(self):
        return -1


def test_a_request_read_after_a_pause_is_answered_with_the_time_it_was_read(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(server_mod.time, "monotonic", lambda: clock[0])
    t = FakeTransport()
    srv = server_mod.Server(
        MockConfig(autopilot="px4", lockstep=False), transport=t, out=io.StringIO()
    )
    # the loop's top: the clock read at 101.0 s and the vehicle brought up to it ...
    clock[0] = 101.0
    srv.vehicle.advance_to(int((clock[0] - srv.t0) * 1e6))
    top = clock[0]
    # ... then 0.14 s pass (this process not run) and a TIMESYNC request is read
    clock[0] = 101.14
    t.inbox.append(GCS.timesync_encode(0, 123).pack(GCS))
    srv._receive(top)
    srv._flush(float("inf"))
    answers = [
        m
        for raw in t.sent
        for m in (mavlink.MAVLink(None).parse_buffer(raw) or [])
        if m.get_type() == "TIMESYNC"
    ]
    assert [a.ts1 for a in answers] == [123]
    assert answers[0].tc1 >= round((101.14 - srv.t0) * 1e9)
