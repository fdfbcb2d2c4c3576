"""The lockstep rest on a slow link (docs/autopilots.md "Lockstep"): a step's budget is sized
from the measured round trip and loss instead of a fixed 3 s, and while the vehicle follows our
setpoints the rest keeps several in flight (each naming its step) without ever sending one past
the earliest step the rest can end at, so it makes the same steps on the same setpoints as a
rest of one setpoint per round trip and the samples after it are byte-identical.

The sitl tests put a UDP proxy between gcs-ilc and sitl-mock that, once armed, holds every
downlink packet for 200 ms (in order, as the mock's ``--latency-ms``), after a take-off flown
without the delay (a 200 ms take-off pays a round trip per TIMESYNC step: about a minute)."""

from __future__ import annotations

import os
import threading
import time
from collections import deque

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from gcs_ilc.link.commands import CommandService  # noqa: E402
from gcs_ilc.link.mav import LINK_TIMEOUT_S  # noqa: E402
from gcs_ilc.link.real_stream import (  # noqa: E402
    REST_WALL_GUARD_FACTOR,
    STEP_TAG_YAW_RATE,
    RealStream,
    rest_timed_out,
    rest_timeout_text,
    rest_wall_deadline,
)
from tests.reliability.own_vehicle import start_mocks  # noqa: E402
from tests.reliability.udp_proxy import (  # noqa: E402
    UdpProxy,
    rested_link_through,
    rested_mock_args,
)

TS = 0.1
DELAY_S = 0.2
COMMANDS = 20.0 + 5.0 * np.sin(np.linspace(0.0, np.pi, 30))


# ---------------------------------------------------------------------- the rest's timeout
def test_a_lockstep_rest_times_out_on_vehicle_time_and_only_its_guard_on_wall_time():
    """``vehicle.rest_timeout_s`` counts the vehicle's steps in lockstep: a rest that took
    longer in wall seconds (a lossy link, a loaded machine) but not in steps goes on; the wall
    clock keeps only a guard REST_WALL_GUARD_FACTOR times longer. In real time the wall
    deadline is the timeout itself."""
    assert not rest_timed_out(True, 1000, 1000 + 120_000, 120.0)
    assert rest_timed_out(True, 1000, 1000 + 120_100, 120.0)
    assert not rest_timed_out(True, None, 500_000, 120.0)  # before the rest's first step
    assert not rest_timed_out(False, 0, 10**9, 120.0)  # real time: the wall deadline decides
    now = time.monotonic()
    assert rest_wall_deadline(False, 120.0) - now == pytest.approx(120.0, abs=1.0)
    guard = rest_wall_deadline(True, 120.0) - now
    assert guard == pytest.approx(REST_WALL_GUARD_FACTOR * 120.0, abs=1.0) and guard > 120.0
    assert rest_timeout_text(0.0, 120.0, True, False).endswith("within 120 s of vehicle time")
    assert "of wall time (the guard" in rest_timeout_text(0.0, 120.0, True, True)
    assert rest_timeout_text(0.0, 120.0, False, True).endswith("within 120 s")


# ---------------------------------------------------------------------- the budget (no sockets)
class _Link(CommandService):
    """The command service's measure of a link: round trips, heartbeats, the give-up time."""

    def __init__(self, rtt_s: float | None, heartbeat_loss: float = 0.0, timeout_s=30.0):
        self._step_rtt_s = deque([rtt_s] * 20 if rtt_s is not None else [], maxlen=200)
        self.link_timeout_s = timeout_s
        self._state_lock = threading.Lock()
        n = 100  # heartbeats over (100 / (1 - loss)) s
        span = n / (1.0 - heartbeat_loss)
        times = list(np.linspace(0.0, span - 1.0, n))

        class _State:
            heartbeat_times = times

        self._state = _State()
        # 200 requests, answered as often as the heartbeats' loss lets an exchange through
        self._quality.tries = 200
        self._quality.answered = round(200 * (1.0 - heartbeat_loss) ** 2)


def test_a_fast_link_keeps_the_fixed_budget():
    assert _Link(0.001)._lockstep_step_budget_s() == LINK_TIMEOUT_S
    # nothing measured yet: a little more patience (the measure's prior), no less than before
    assert LINK_TIMEOUT_S <= _Link(None)._lockstep_step_budget_s() < 2 * LINK_TIMEOUT_S


def test_a_slow_lossy_link_gets_the_tries_its_loss_needs():
    link = _Link(0.25, heartbeat_loss=0.05)
    budget = link._lockstep_step_budget_s()
    per_try = link._step_timeout() + 2 * 0.25  # a step timeout, a probe and the resend
    assert budget == pytest.approx(link._probe_tries_to_give_up() * per_try)
    assert LINK_TIMEOUT_S <= 2 * per_try < budget <= link.link_timeout_s  # 3 s: two tries


def test_the_budget_never_passes_the_link_timeout():
    assert _Link(1.0, heartbeat_loss=0.4, timeout_s=12.0)._lockstep_step_budget_s() == 12.0


def test_a_probe_needs_more_tries_than_a_request():
    """Five messages through (REQUEST_MESSAGE and PING out; ACK, ATTITUDE, PING back) against a
    request's two: at 40 % loss one probe in 13 is answered."""
    link = _Link(0.001, heartbeat_loss=0.4)
    assert link._probe_tries_to_give_up() > 2 * link._tries_to_give_up()
    q = 1.0 - 0.6**5
    assert link._probe_tries_to_give_up() >= np.log(1e-6) / np.log(q) - 1


# ---------------------------------------------------------------------- the windowed rest
class DelayProxy(UdpProxy):
    """Once ``delay_s`` is set, holds each downlink packet that long (in order), and counts the
    step-tagged setpoints gcs-ilc sends while ``counting`` (``ahead``: those naming a step
    after the latest one it was told of, by an ATTITUDE passed on to it)."""

    def __init__(self, mock_port: int):
        super().__init__(mock_port)
        self.delay_s = 0.0
        self.counting = False
        self.tagged = 0
        self.ahead = 0
        self.seen_ms = -1  # the latest ATTITUDE passed on to gcs-ilc
        self.start()

    def on_up(self, data: bytes) -> bytes:
        if self.counting:
            for m in self.messages(data, "up"):
                if (
                    m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                    and m.yaw_rate == STEP_TAG_YAW_RATE
                ):
                    self.tagged += 1
                    self.ahead += m.time_boot_ms > self.seen_ms
        return data

    def _down_loop(self):
        """Each packet held ``delay_s`` from its arrival (the base holds all at once)."""
        held: deque = deque()
        while not self.stop.is_set():
            try:
                data, _ = self.up.recvfrom(65536)
            except TimeoutError:
                data = None
            now = time.monotonic()
            if data is not None and self.gcs is not None:
                held.append((now + self.delay_s, data))
            while held and held[0][0] <= now:
                out = held.popleft()[1]
                if self.counting:
                    for m in self.messages(out, "down"):
                        if m.get_type() == "ATTITUDE":
                            self.seen_ms = max(self.seen_ms, m.time_boot_ms)
                self.sock.sendto(out, self.gcs)
            if held:
                time.sleep(max(0.0, min(0.005, held[0][0] - time.monotonic())))


def _fly(autopilot: str, delay_s: float, mock):
    """Take off and rest at 0 deg (no delay), then, with ``delay_s`` on the downlink, a rest at
    20 deg (30 samples within 0.05 deg) and a trial."""
    with rested_link_through(DelayProxy, autopilot, TS, mock) as (link, proxy):
        proxy.delay_s = delay_s
        proxy.counting = True
        start_ms = link._vehicle_next_ms
        rested = link.rest_at(20.0, 0.05, 30, 120.0)
        rest_steps = (link._vehicle_next_ms - start_ms) / link.step_ms
        proxy.counting = False
        tagged = proxy.tagged
        rec = link.fly_trial(COMMANDS, TS)
    return rested, rest_steps, tagged, rec


def _assert_same_windowed_rest(ref, slow) -> None:
    """``slow`` (a rest with its setpoints in windows) ended as ``ref`` (one setpoint per round
    trip, none ahead of its step) did: the same steps, the same heading, a valid trial after it
    with the same samples byte for byte. Each is ``(rested, rest_steps, ahead, record)``."""
    assert ref[2] == 0  # no setpoint in flight ahead of its step
    assert slow[2] > slow[1] / 2  # the rest's setpoints went in windows
    assert slow[1] == ref[1] > 30  # the same steps: none in flight past the rest's end
    assert slow[0] == ref[0]  # the same settled heading
    assert ref[3].valid, ref[3].reason
    assert slow[3].valid, slow[3].reason
    assert slow[3].heading_deg.tobytes() == ref[3].heading_deg.tobytes()


@pytest.mark.sitl
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_windowed_rest_at_200_ms_makes_the_steps_of_one_setpoint_at_a_time(
    monkeypatch, autopilot
):
    mocks = start_mocks(*[rested_mock_args(autopilot)] * 2, trace=False)
    try:
        monkeypatch.setattr(RealStream, "lockstep_window", 1)  # one setpoint per round trip
        ref = _fly(autopilot, 0.0, mocks[0])
        monkeypatch.setattr(RealStream, "lockstep_window", None)  # sized from the round trip
        slow = _fly(autopilot, DELAY_S, mocks[1])
    finally:
        for mock in mocks:
            mock.cleanup()
    _assert_same_windowed_rest(ref, slow)


def _fly_ideal(delay_s: float, mock):
    """The ideal vehicle (its own rest: settled by the echo of each step, offboard.py): a rest
    at 0 deg without delay, then with ``delay_s`` on the downlink a rest at 20 deg (30 samples
    within 0.05 deg) and a trial."""
    with rested_link_through(DelayProxy, "ideal", TS, mock) as (link, proxy):
        proxy.delay_s = delay_s
        proxy.counting = True
        start_ms = link._last_step_ms
        rested = link.rest_at(20.0, 0.05, 30, 120.0)
        rest_steps = (link._last_step_ms - start_ms) / (1000.0 * TS)
        proxy.counting = False
        ahead = proxy.ahead
        rec = link.fly_trial(COMMANDS, TS)
    return rested, rest_steps, ahead, rec


@pytest.mark.sitl
def test_a_windowed_rest_on_the_ideal_vehicle_makes_the_steps_of_one_setpoint_at_a_time(
    monkeypatch,
):
    """As on px4/ardupilot above: at 200 ms the ideal vehicle's rest keeps several setpoints in
    flight (it paid a round trip per step, 0.5 s each in the matrix's 200 ms upload cell, and
    ran out of its 120 s timeout), ends at the same step and gives the trial after it the same
    samples, byte for byte."""
    mocks = start_mocks(*[rested_mock_args("ideal")] * 2, trace=False)
    try:
        monkeypatch.setattr(RealStream, "lockstep_window", 1)  # one setpoint per round trip
        ref = _fly_ideal(0.0, mocks[0])
        monkeypatch.setattr(RealStream, "lockstep_window", None)  # sized from the round trip
        slow = _fly_ideal(DELAY_S, mocks[1])
    finally:
        for mock in mocks:
            mock.cleanup()
    _assert_same_windowed_rest(ref, slow)
    assert slow[3].vehicle_time_ms.tobytes() == ref[3].vehicle_time_ms.tobytes()
