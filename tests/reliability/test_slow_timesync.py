"""Lockstep against sitl-mock's px4 and ardupilot personalities, where each TIMESYNC request
steps the vehicle: an answer slower than the link's TIMESYNC wait (0.25 s, a loaded machine) must
not make the ground station send the request again (a second step, the trial starting 100 ms
later and the run differing at 1e-5), and a lost answer is read from a clock probe.

A UDP proxy in the middle holds the vehicle's packets (in order) for 0.4 s from chosen TIMESYNC
answers on, or drops one. From the rest's end on the vehicle must step exactly once per request
and per setpoint (setpoint 0 one step after the rest's end, the opening TIMESYNC's; the clock
one step past the closing TIMESYNC's answer), no request is sent again, and the samples equal
those of the run through the same proxy without the hold. (Times are compared from the rest's
end on; that the takeoff before it takes the same steps however fast the ground reads is
test_takeoff_determinism.py's.)
"""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from tests.reliability.udp_proxy import UdpProxy, rested_link_through  # noqa: E402

pytestmark = pytest.mark.sitl

TS = 0.1
COMMANDS = 10.0 * np.sin(np.linspace(0.0, np.pi, 20))
HOLD_S = 0.4  # > TIMESYNC_WAIT_S


class SlowAnswerProxy(UdpProxy):
    """Counts TIMESYNC requests; once ``armed``, the next TIMESYNC answer (or ``drop`` of
    them: not passed on) starts a hold of all downlink packets for HOLD_S."""

    def __init__(self, mock_port: int, answers: int = 0, drop: bool = False):
        super().__init__(mock_port)
        self.answers = answers  # how many TIMESYNC answers to slow (or drop) once armed
        self.drop = drop
        self.armed = False
        self.requests = 0
        self.slowed = 0
        self.start()

    def on_up(self, data):
        for m in self.messages(data, "up"):
            if m.get_type() == "TIMESYNC" and m.tc1 == 0 and self.armed:
                self.requests += 1
        return data

    def on_down(self, data):
        answer = any(m.get_type() == "TIMESYNC" and m.tc1 != 0 for m in self.messages(data, "down"))
        if answer and self.armed and self.slowed < self.answers:
            self.slowed += 1
            self.hold_down(HOLD_S)
            if self.drop:
                return None
        return data


def _fly(autopilot: str, answers: int, drop: bool = False):
    """Take off, rest, arm the proxy, then one rest step more and a trial (its TIMESYNC before
    setpoint 0 and the one after the last setpoint are the ones slowed)."""

    def make_proxy(mock_port: int) -> SlowAnswerProxy:
        return SlowAnswerProxy(mock_port, answers, drop)

    with rested_link_through(make_proxy, autopilot, TS) as (link, proxy):
        rest_end_ms = link._vehicle_next_ms
        step_ms = link.step_ms
        proxy.armed = True
        rec = link.fly_trial(COMMANDS, TS)
        end_ms = link._vehicle_next_ms
        rec.stats["test_rest_end_ms"] = rest_end_ms
        rec.stats["test_step_ms"] = step_ms
    return rec, end_ms, proxy


PERSONALITIES = ("px4", "ardupilot")
_UNDELAYED: dict = {}


def _undelayed(autopilot: str):
    if autopilot not in _UNDELAYED:
        _UNDELAYED[autopilot] = _fly(autopilot, 0)
    return _UNDELAYED[autopilot]


def _same_as(undelayed, run):
    rec0, _, proxy0 = undelayed
    rec, end, proxy = run
    assert rec0.valid, rec0.reason
    assert rec.valid, rec.reason
    assert rec.heading_deg.tobytes() == rec0.heading_deg.tobytes()
    for r, e in ((rec0, undelayed[1]), (rec, end)):
        # the trial's opening TIMESYNC made one step from where the rest ended, each setpoint
        # one, the closing TIMESYNC one
        t0, step = r.stats["vehicle_t0_ms"], r.stats["test_step_ms"]
        assert t0 == r.stats["test_rest_end_ms"] + step  # setpoint 0 after the TIMESYNC's step
        assert e == t0 + (len(COMMANDS) + 1) * step
    assert proxy.requests == proxy0.requests == 2  # no TIMESYNC request sent again
    return rec


@pytest.mark.parametrize("autopilot", PERSONALITIES)
def test_slow_timesync_answers_are_waited_for_not_sent_again(autopilot):
    undelayed = _undelayed(autopilot)
    run = _fly(autopilot, 2)
    assert run[2].slowed == 2  # the trial's opening and closing TIMESYNC
    rec = _same_as(undelayed, run)
    assert "timesync_requests_resent" not in rec.stats


@pytest.mark.parametrize("autopilot", PERSONALITIES)
def test_a_lost_timesync_answer_is_read_from_a_clock_probe(autopilot):
    undelayed = _undelayed(autopilot)
    run = _fly(autopilot, 1, drop=True)
    assert run[2].slowed == 1  # the trial's opening TIMESYNC: its answer dropped
    rec = _same_as(undelayed, run)
    assert rec.stats.get("timesync_answers_from_probe") == 1
