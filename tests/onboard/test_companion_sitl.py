"""The PX4 companion player as its own process between `sitl-mock --autopilot px4` (real time)
and a plain pymavlink ground station: routing, upload with verification, a trial flown on the
companion's schedule, a ground-link outage mid-trial, autopilot loss."""

from __future__ import annotations

import csv
import math
import time

import pytest

from gcs_ilc.onboard.protocol import encode_trial, mission_item_fields, wrap180
from tests.sitl.client import HANG_GUARD_S, Client, download_mission, upload_mission

from .companion_proc import CompanionProcess

pytestmark = pytest.mark.sitl

LOITER, OFFBOARD = 0x03040000, 0x00060000
COMPANION = (1, 191)
TS_S, N = 0.1, 30
ATT, LPOS, ESS = 30, 32, 245


def trial_headings():
    # distinct values, a jump at sample 0 and a ramp: each sample is recognisable in the trace
    return [10.0 + 2.0 * k for k in range(N)]


def as_args(items):
    return [(seq, 0, *mission_item_fields(it)) for seq, it in enumerate(items)]


def is_named(m, *names):
    return m.get_type() == "NAMED_VALUE_FLOAT" and m.name in names


def named(msgs, name):
    return [m for m in msgs if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]


def wait_for(c, cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = c.recv(timeout=0.1, cond=cond)
        if m is not None:
            return m
    raise AssertionError(f"no {what} within {timeout_s} s")


def hovering(c):
    """Through the companion: rates, arm, NAV_TAKEOFF, until in air in Hold."""
    assert c.hello() is not None
    for mid, us in ((ATT, 20000), (ESS, 100000)):
        assert c.command(511, mid, us).result == 0
    assert c.command(400, 1).result == 0
    assert c.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == 0
    wait_for(
        c,
        lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 2,
        HANG_GUARD_S,
        "IN_AIR",
    )
    wait_for(
        c,
        lambda m: (
            m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == LOITER
        ),
        HANG_GUARD_S,
        "Hold after the takeoff",
    )


@pytest.fixture
def flying(mock_factory):
    # the autopilot at real-time priority as PX4 runs (its POSIX build's tasks are SCHED_FIFO),
    # and the companion at its default SCHED_FIFO 10: a busy machine delays neither
    mock = mock_factory("--autopilot", "px4", "--yaw-rate-limit-deg-s", "0", "--rt-priority", "20")
    comp = CompanionProcess(mock.port)
    c = Client(comp.port)
    try:
        hovering(c)
        yield mock, comp, c
    finally:
        c.close()
        comp.cleanup()


@pytest.mark.load_sensitive  # the VM's own pauses stop a trial as late (RELIABILITY.md)
def test_routes_uploads_flies_on_schedule_through_a_ground_outage(flying, request):
    mock, comp, c = flying
    items = encode_trial(trial_headings(), TS_S, 21)
    assert upload_mission(c, as_args(items), timeout_s=0.3, target=COMPANION) == 0
    back = download_mission(c, timeout_s=0.3, target=COMPANION)
    assert [(m.command, m.param1, m.param2, m.param3, m.param4) for m in back] == [
        (it["command"], it["param1"], it["param2"], it["param3"], it["param4"]) for it in items
    ]
    # a plain autopilot mission is untouched: the companion consumed only its own
    c.mav.mission_request_list_send(1, 1, 0)
    assert c.recv("MISSION_COUNT", cond=lambda m: m.get_srcComponent() == 1)

    # A pause of the whole virtual machine (50-100 ms at load above 3, RELIABILITY.md) stops a
    # trial as late (reason 8), a rule that is right: such a trial is flown again, at most 3
    # times; its stop may also go to the closed socket during the outage (no end seen)
    for attempt in range(3):
        c.mav.command_long_send(*COMPANION, 31010, 0, 21, 0, 0, 0, 0, 0, 0)
        ack = c.recv("COMMAND_ACK", cond=lambda m: m.command == 31010)
        assert ack is not None and ack.result == 0, (attempt, ack)
        start = wait_for(c, lambda m: is_named(m, "ilc_start"), HANG_GUARD_S, "ilc_start")
        assert start.value == 21.0 and start.get_srcComponent() == 191
        # ground link gone for 1.5 s mid-trial (socket closed, packets to it lost)
        c.close()
        time.sleep(1.5)
        c = Client(comp.port)
        # closed also when an assert below fails (the fixture closes the first client only):
        # left to the collector, its socket's ResourceWarning failed whichever test ran next
        request.addfinalizer(c.close)
        c.mav.heartbeat_send(6, 8, 0, 0, 0)
        try:
            done = wait_for(c, lambda m: is_named(m, "ilc_done", "ilc_stop"), HANG_GUARD_S, "end")
        except AssertionError:
            done = None
        if done is not None and done.name == "ilc_done":
            break
        assert done is None or done.value == 8.0, comp.stderr_text()  # late, nothing else
        wait_for(
            c,
            lambda m: (
                m.get_type() == "HEARTBEAT"
                and m.get_srcComponent() == 1
                and m.custom_mode == LOITER
            ),
            HANG_GUARD_S,
            "Hold after a stopped trial",
        )
    assert done is not None and done.name == "ilc_done", comp.stderr_text()
    # the record of the whole trial, asked for again after the outage
    c.mav.command_long_send(*COMPANION, 31011, 0, 21, 0, 0, 0, 0, 0, 0)
    ack = c.recv("COMMAND_ACK", cond=lambda m: m.command == 31011)
    assert ack is not None and ack.result == 0
    # read until the whole record is in (a loaded machine sends it slower than any fixed wait)
    msgs, deadline = [], time.monotonic() + HANG_GUARD_S
    while len({int(m.value) for m in named(msgs, "ilc_k")}) < N and time.monotonic() < deadline:
        msgs += c.drain(0.1)
    msgs += c.drain(0.2)  # and anything sent after it
    sent = {int(m.value): m.time_boot_ms for m in named(msgs, "ilc_k")}
    assert sorted(sent) == list(range(N))
    t0 = sent[0]
    for k in range(N):  # never early, never half a sample late (the player stops then)
        assert 0 <= sent[k] - (t0 + 100 * k) <= 50
    # back in Hold after the trial
    wait_for(
        c,
        lambda m: (
            m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == LOITER
        ),
        HANG_GUARD_S,
        "Hold after the trial",
    )
    c.close()
    comp.stop()
    mock.stop()
    # the vehicle's target heading followed the schedule: at each plant step the target is the
    # last sample sent (or, within 25 ms of a send, the one before: loopback latency plus the
    # TIMESYNC offset's error, which reached 10 ms on this shared 2-core machine under load)
    headings = trial_headings()
    checked = 0
    with open(mock.trace_path) as f:
        for row in csv.reader(f):
            t = int(row[0])
            if row[1] != "-1" or not sent[0] + 25 <= t < sent[N - 1] + 50:
                continue  # plant instants only (k = -2 rows: setpoint arrivals)
            k = max(i for i in range(N) if sent[i] <= t)
            allowed = {headings[k]} | ({headings[k - 1]} if t - sent[k] < 25 else set())
            assert any(abs(wrap180(float(row[2]) - h)) < 1e-3 for h in allowed), (t, k, row)
            checked += 1
    assert checked >= N - 2


@pytest.mark.load_sensitive  # the VM's own pauses stop a trial as late (RELIABILITY.md)
def test_start_refused_on_the_ground_and_autopilot_loss_stops_the_trial(mock_factory):
    mock = mock_factory("--autopilot", "px4")
    comp = CompanionProcess(mock.port, "--autopilot-timeout-s", "0.5")
    c = Client(comp.port)
    try:
        assert c.hello() is not None
        assert c.command(511, ESS, 100000).result == 0
        items = encode_trial(trial_headings(), TS_S, 3)
        assert upload_mission(c, as_args(items), timeout_s=0.3, target=COMPANION) == 0
        time.sleep(0.5)
        c.mav.command_long_send(*COMPANION, 31010, 0, 3, 0, 0, 0, 0, 0, 0)
        ack = c.recv("COMMAND_ACK", cond=lambda m: m.command == 31010)
        assert ack.result == 2 and ack.result_param2 in (2, 3)  # disarmed / not flying
        c.mav.command_long_send(*COMPANION, 31010, 0, 4, 0, 0, 0, 0, 0, 0)
        ack = c.recv("COMMAND_ACK", cond=lambda m: m.command == 31010)
        assert ack.result == 2 and ack.result_param2 == 6  # not the uploaded trial
        hovering(c)
        c.mav.command_long_send(*COMPANION, 31010, 0, 3, 0, 0, 0, 0, 0, 0)
        ack = c.recv("COMMAND_ACK", cond=lambda m: m.command == 31010)
        assert ack.result == 0
        wait_for(c, lambda m: is_named(m, "ilc_start"), HANG_GUARD_S, "ilc_start")
        mock.stop()  # the autopilot link dies mid-trial
        stop = wait_for(c, lambda m: is_named(m, "ilc_stop"), HANG_GUARD_S, "ilc_stop")
        assert stop.value == 10.0
    finally:
        c.close()
        comp.cleanup()
