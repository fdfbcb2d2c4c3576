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
ATT, LPOS, ESS = 30, 32, 245
# The trials' sample times. The player stops a trial whose setpoint leaves half a sample late
# (reason 8), a rule that is right; on this shared 2-core VM the whole machine, SCHED_FIFO
# processes included, is not run for 50-100 ms several times a minute at load above 3
# (RELIABILITY.md), so at 0.1 s such a pause stopped the trial and the test failed at random.
# What these tests check (routing, the schedule kept through an outage, the autopilot-loss
# stop) holds at any sample time; at these a pause of 50-100 ms is a fifth of a sample or less
# and the checks below are in samples, as the player's own rule is.
TS_S, N = 0.5, 12  # the outage test: a 6 s trial, the 1.5 s outage in its first half
LOSS_TS_S = 1.0  # the autopilot-loss test: half a sample is the 0.5 s autopilot timeout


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


def _wait_for_hold(c, what: str):
    """The autopilot's heartbeat in Hold (AUTO.LOITER), as it is after a trial ends or stops."""
    return wait_for(
        c,
        lambda m: (
            m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == LOITER
        ),
        HANG_GUARD_S,
        what,
    )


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

    # A trial stopped as late (reason 8: a pause of the machine of half a sample, TS_S above)
    # is flown again, at most 3 times, as the ground station does; its stop may also go to the
    # closed socket during the outage (no end seen). Any other stop fails the test.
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
        _wait_for_hold(c, "Hold after a stopped trial")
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
    (owd,) = {m.value for m in named(msgs, "ilc_owd")}  # the trial's, sent with the record
    t0, ts_ms = sent[0], round(1000 * TS_S)
    for k in range(N):  # never early, never half a sample late (the player stops then)
        assert 0 <= sent[k] - (t0 + ts_ms * k) < ts_ms / 2, (k, sent[k] - (t0 + ts_ms * k))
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
    early = assert_vehicle_flew(mock.trace_path, trial_headings(), sent, ts_ms, owd)
    request.node.user_properties += [("arrival_minus_stamp_min_ms", early), ("ilc_owd_ms", owd)]


# The trace's arrivals are the mock's clock truncated to whole microseconds (t_us / 1000)
TRACE_RESOLUTION_MS = 0.001


def assert_vehicle_flew(trace_path, headings, sent, ts_ms, one_way_ms):
    """The vehicle's target heading followed the samples: in the mock's trace (its events in
    the order it handled them), the setpoints it accepted from sample 0's on are the trial's
    samples, each once and in order, each arriving no earlier than its send stamp less the
    stamp's own error bound, and less than half a sample after it (so the vehicle flew each
    sample for most of its interval); and at every plant instant until the trial's end the
    target is the last sample that arrived. Returns the smallest arrival - stamp (ms).

    The error bound, from what both processes do on one machine's monotonic clock: the
    companion stamps with offset = tc1 - (ts1 + rtt/2) from the fastest TIMESYNC answer of its
    window, and the mock answers tc1 = its clock read after the request left the socket (the
    read after the socket, sitl_mock/server.py ``Server._receive``) and before the answer was
    sent, so the offset is at most rtt/2 ahead and a stamp (floored to the ms) at most rtt/2
    after the true send time; the setpoint's arrival is the mock's clock read after it left
    the socket, after that send. So arrival - stamp >= -rtt/2, which the companion reports as
    ``ilc_owd`` (``one_way_ms``), less the trace's microsecond truncation. (25 ms was allowed
    while the mock handled what it read at the clock reading from before the read.)"""
    n = len(headings)
    early_ms = one_way_ms + 2 * TRACE_RESOLUTION_MS  # and ilc_owd's float32 rounding (1e-7)
    with open(trace_path) as f:
        rows = [(int(r[0]), int(r[1]), float(r[2]), float(r[3])) for r in csv.reader(f)]

    def same(a, b):
        return abs(wrap180(a - b)) < 1e-3

    first = next(
        i
        for i, (_, k, target, arrival) in enumerate(rows)
        if k == -2 and same(target, headings[0]) and arrival >= sent[0] - early_ms
    )
    arrivals, current, checked = [], None, 0
    for t_ms, k, target, arrival in rows[first:]:
        if k == -2:  # an accepted setpoint, its arrival (ms)
            if len(arrivals) == n:
                break  # the ground station's, after the trial
            j = len(arrivals)
            assert same(target, headings[j]), (j, target, headings[j])
            assert -early_ms <= arrival - sent[j] < ts_ms / 2, (j, arrival - sent[j], early_ms)
            arrivals.append(arrival)
            current = target
        elif k == -1:  # a plant instant: P(z) sampled its input, the target
            if len(arrivals) == n and t_ms >= arrivals[-1] + ts_ms:
                break  # the last sample's interval is over
            assert target == current, (len(arrivals) - 1, target, current)
            checked += 1
    assert len(arrivals) == n, arrivals
    assert checked >= (n - 1) * ts_ms / 100  # the mock's P(z) runs at 0.1 s
    return min(a - s for a, s in zip(arrivals, [sent[j] for j in range(n)], strict=True))


def test_start_refused_on_the_ground_and_autopilot_loss_stops_the_trial(mock_factory):
    mock = mock_factory("--autopilot", "px4")
    comp = CompanionProcess(mock.port, "--autopilot-timeout-s", "0.5")
    c = Client(comp.port)
    try:
        assert c.hello() is not None
        assert c.command(511, ESS, 100000).result == 0
        # at LOSS_TS_S a pause of the machine never stops the trial as late (reason 8) before
        # the autopilot's silence does: once the mock is stopped, a trial cannot be flown again
        items = encode_trial(trial_headings(), LOSS_TS_S, 3)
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


def test_a_start_sent_again_after_the_trial_ended_is_not_flown_again(mock_factory):
    """The ground station sends MAV_CMD_USER_1 again (confirmation 1) when neither the ACK nor
    ilc_start reached it in 0.3 s; such a retransmission can arrive after a short trial ended.
    It is acknowledged ACCEPTED and the vehicle stays in Hold: the mock's trace shows one switch
    to OFFBOARD per trial flown, none after the retransmission (the old companion flew the
    trial a second time). The 2.5 s watched after it cover two of the autopilot's 1 Hz
    heartbeats; the companion acts on a command within its turn."""
    mock = mock_factory(
        "--autopilot", "px4", "--yaw-rate-limit-deg-s", "0", "--rt-priority", "20", "--trace-drops"
    )
    comp = CompanionProcess(mock.port)
    c = Client(comp.port)
    flown = 0
    try:
        hovering(c)
        items = encode_trial([10.0, 16.0], TS_S, 22)  # 1 s
        assert upload_mission(c, as_args(items), timeout_s=0.3, target=COMPANION) == 0
        for attempt in range(3):  # a trial stopped as late is flown again, as the ground does
            c.mav.command_long_send(*COMPANION, 31010, 0, 22, 0, 0, 0, 0, 0, 0)
            ack = c.recv("COMMAND_ACK", cond=lambda m: m.command == 31010)
            assert ack is not None and ack.result == 0, (attempt, ack)
            flown += 1
            end = wait_for(c, lambda m: is_named(m, "ilc_done", "ilc_stop"), HANG_GUARD_S, "end")
            _wait_for_hold(c, "Hold after the trial")
            if end.name == "ilc_done":
                break
            assert end.value == 8.0, comp.stderr_text()  # late, nothing else
        assert end.name == "ilc_done", comp.stderr_text()
        c.mav.command_long_send(*COMPANION, 31010, 1, 22, 0, 0, 0, 0, 0, 0)  # the retry
        ack = c.recv("COMMAND_ACK", cond=lambda m: m.command == 31010)
        assert ack is not None and ack.result == 0
        after = c.drain(2.5)
        assert not [m for m in after if is_named(m, "ilc_start", "ilc_k")]
        modes = {
            m.custom_mode
            for m in after
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
        }
        assert modes == {LOITER}, modes
    finally:
        c.close()
        comp.cleanup()
    mock.stop()
    offboard = [r for r in mock.trace() if r[1] == -4 and r[2] == float(OFFBOARD)]
    assert len(offboard) == flown, (offboard, flown)


def test_the_trace_check_refuses_an_arrival_earlier_than_the_stamp_error_allows(tmp_path):
    """No processes: a trace whose sample 1 arrived 1 ms before its stamp, with a stamp error
    bound (ilc_owd) of 0.2 ms, is refused (it passed the 25 ms allowance before)."""
    headings, ts_ms, sent = [10.0, 12.0, 14.0], 500, {0: 1000, 1: 1500, 2: 2000}
    rows = []
    for k, arrival in enumerate((1000.3, 1499.0, 2000.2)):
        rows.append(f"{int(arrival)},-2,{headings[k]!r},{arrival!r},{arrival!r}\n")
        for t in range(int(arrival) // 100 * 100 + 100, int(arrival) + 500, 100):
            rows.append(f"{t},-1,{headings[k]!r},0.0,0.0\n")
    path = tmp_path / "trace.csv"
    path.write_text("".join(rows))
    with pytest.raises(AssertionError, match=r"\(1, -1\.0"):
        assert_vehicle_flew(path, headings, sent, ts_ms, 0.2)
    assert assert_vehicle_flew(path, headings, sent, ts_ms, 1.0) == pytest.approx(-1.0)
