"""Lockstep stream trials on the px4 and ardupilot personalities through 20 % loss each way:
the trial learned from equals the loss-free flight's, sample for sample. A lost report at a
sample instant is asked for again (never interpolated), a lost probe answer is asked for again
(never read as a lost setpoint) and the step count is read without a retried TIMESYNC; a
window of setpoints in flight through the loss records what one at a time does without it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.link.real_stream import RealStream
from gcs_ilc.runs import RunFolder
from tests.reliability.own_vehicle import no_listen_window, start_mocks
from tests.reliability.udp_proxy import UdpProxy, rested_link_through, rested_mock_args

pytestmark = pytest.mark.sitl

SHORT = Path(__file__).resolve().parents[2] / "tests" / "data" / "short.yaml"
START = ["--set", "vehicle.start=takeoff", "--set", "vehicle.takeoff_altitude_m=3"]


def _mock_args(autopilot: str, *extra: str) -> tuple[str, ...]:
    return ("--lockstep", "--mission", str(SHORT), "--autopilot", autopilot, *extra)


def _fly(out: Path, mock) -> list:
    """One stream trial in lockstep on ``mock`` (started with ``_mock_args``), after a takeoff
    to 3 m and the mission's 200-sample rest; the run's trials."""
    with mock, no_listen_window():
        rc = main(
            ["fly", str(SHORT), "--connect", mock.url_for_pymavlink, "--out", str(out)]
            + ["--quiet", "--trials", "1", "--set", "vehicle.lockstep=true"]
            + ["--set", "vehicle.transport=stream", "--set", "vehicle.trial_retries=6", *START]
        )
    trials = RunFolder.open(out).trials()
    assert rc == 0, [(t.trial, t.reason) for t in trials]
    return trials


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_lossy_lockstep_stream_learns_what_the_loss_free_one_does(tmp_path, monkeypatch, autopilot):
    """The loss-free flight sends one setpoint at a time (RealStream.lockstep_window 1); the
    20 % loss flight keeps the window the product sizes from the round trip (at least
    LOCKSTEP_WINDOW_MIN setpoints in flight, each naming its step): the trial through the loss
    and the window is the loss-free one-at-a-time trial, byte for byte. (Two claims on one pair
    of flights: the window's was test_lockstep_window.py's, on a pair of its own.)"""
    mocks = start_mocks(
        _mock_args(autopilot), _mock_args(autopilot, "--loss", "0.2", "--seed", "3")
    )
    try:
        monkeypatch.setattr(RealStream, "lockstep_window", 1)
        clean = [t for t in _fly(tmp_path / "clean", mocks[0]) if t.valid]
        monkeypatch.setattr(RealStream, "lockstep_window", None)  # sized from the round trip
        flown = _fly(tmp_path / "lossy", mocks[1])
    finally:
        for mock in mocks:
            mock.cleanup()
    lossy = [t for t in flown if t.valid]
    assert len(clean) == len(lossy) == 1  # trial 0: the response to r, after a 200-step rest
    a, b = clean[0], lossy[0]
    np.testing.assert_array_equal(b.response_deg, a.response_deg)
    assert b.error_norm == a.error_norm
    assert a.extra["link"]["lockstep_window"] == 1
    assert b.extra["link"]["lockstep_window"] >= RealStream.LOCKSTEP_WINDOW_MIN
    assert b.extra["link"]["alignment"] == "reports at the sample instants"
    asked = sum(t.extra["link"].get("reports_requested_again", 0) for t in flown)
    assert asked > 0, "20 % loss lost no report at a sample instant"
    assert sum(t.extra["link"].get("setpoints_resent", 0) for t in flown) > 0
    assert not any("steps" in (t.reason or "") for t in flown)  # no step made twice


# ---------------------------------------------------------------------- the rest through loss
class StepStartDropProxy(UdpProxy):
    """Once ``dropping``, drops the ATTITUDE stamped at the start of every ``every``-th step
    (the report a rest of one setpoint at a time judges the step by on a clean link), once (a
    copy asked for again passes), and keeps the step's other report. Which of a step's reports
    a lossy link loses is what load changes: sitl-mock draws its loss per packet, and its
    heartbeats (packets too) come by wall time."""

    def __init__(self, mock_port: int, every: int = 3, step_ms: int = 100):
        super().__init__(mock_port)
        self.every, self.step_ms = every, step_ms
        self.dropping = False
        self.dropped: set[int] = set()
        self.start()

    def _drop(self, m) -> bool:
        if not self.dropping or m.get_type() != "ATTITUDE":
            return False
        t = int(m.time_boot_ms)
        if t in self.dropped or t % self.step_ms or (t // self.step_ms) % self.every:
            return False
        self.dropped.add(t)
        return True

    def on_down(self, data):
        msgs = self.messages(data, "down")
        kept = [m for m in msgs if not self._drop(m)]
        if len(kept) == len(msgs):
            return data
        return b"".join(bytes(m.get_msgbuf()) for m in kept) or None


REST_COMMANDS = 20.0 + 2.0 * np.sin(np.linspace(0.0, np.pi, 15))


def _rest_through(autopilot: str, dropping: bool, mock):
    """Take off and rest at 0 deg, then rest at 20 deg (30 samples within 0.05 deg: the heading
    still settles when it ends) with step-start reports dropped or not, and fly a short trial."""
    with rested_link_through(StepStartDropProxy, autopilot, 0.1, mock) as (link, proxy):
        proxy.dropping = dropping
        start_ms = link._vehicle_next_ms
        rested = link.rest_at(20.0, 0.05, 30, 120.0)
        rest_steps = (link._vehicle_next_ms - start_ms) / link.step_ms
        proxy.dropping = False
        rec = link.fly_trial(REST_COMMANDS, 0.1)
        return rested, rest_steps, len(proxy.dropped), rec


@pytest.mark.parametrize(("autopilot", "window"), [("px4", 1), ("ardupilot", 8)])
def test_a_rest_ends_at_the_same_step_whichever_reports_are_lost(monkeypatch, autopilot, window):
    """A rest judges each step by the report at the step's start, asked for again when it was
    lost, never by whichever report of the step came: the rest through the drops ends at the
    step of the one without them, on the same heading, and the trial after it is the same."""
    mocks = start_mocks(*[rested_mock_args(autopilot)] * 2, trace=False)
    try:
        monkeypatch.setattr(RealStream, "lockstep_window", 1)
        ref = _rest_through(autopilot, False, mocks[0])
        monkeypatch.setattr(RealStream, "lockstep_window", window)
        lossy = _rest_through(autopilot, True, mocks[1])
    finally:
        for mock in mocks:
            mock.cleanup()
    assert lossy[2] > 3  # step-start reports were dropped during the rest
    assert lossy[1] == ref[1]  # the same steps
    assert lossy[0] == ref[0]  # the same heading judged last
    assert ref[3].valid and lossy[3].valid, (ref[3].reason, lossy[3].reason)
    assert lossy[3].heading_deg.tobytes() == ref[3].heading_deg.tobytes()
