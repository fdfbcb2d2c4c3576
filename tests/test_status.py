"""The live status (gcs_ilc.status) on a fake clock: the line, the events, the ETA."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from gcs_ilc import status as status_mod
from gcs_ilc.runs import TrialResult
from gcs_ilc.status import Status


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(status_mod, "_clock", c)
    return c


def _result(trial, e, valid=True):
    e = np.asarray(e, dtype=float)
    return TrialResult(
        trial=trial,
        iteration=trial,
        valid=valid,
        reason="" if valid else "link lost",
        error_norm=float(np.linalg.norm(e)),
        law_terms=0,
        converged=False,
        law_updated=False,
        time_s=np.arange(e.size) * 0.1,
        reference_deg=np.zeros(e.size),
        command_deg=np.zeros(e.size),
        response_deg=-e,
        error_deg=e,
        vehicle_time_ms=np.arange(e.size) * 100,
    )


def _events(buf):
    return [json.loads(line) for line in buf.getvalue().splitlines()]


def test_eta_is_the_mean_trial_time_times_the_trials_left(clock):
    ev = io.StringIO()
    s = Status(stream=io.StringIO(), events=ev, tty=False)
    s.phase("start", target=4, learned=0, trial=0)
    assert s.eta_s() is None  # nothing flown yet
    s.phase("resting", trial=0)
    clock.now += 30.0
    s.trial_done(_result(0, [3.0, 4.0]))
    assert s.eta_s() == 90.0  # 3 trials left at 30 s
    s.phase("resting", trial=1)
    clock.now += 10.0
    assert s.eta_s() == 80.0  # 10 s into the next one
    clock.now += 40.0  # longer than the mean: never below the trials after this one
    assert s.eta_s() == 60.0
    s.trial_done(_result(1, [1.0], valid=False))  # invalid: nothing learned, still 3 to go
    assert s.learned == 1 and s.eta_s() == pytest.approx(3 * 40.0)
    trial = [e for e in _events(ev) if e["event"] == "trial"]
    assert trial[0]["rms_error_deg"] == pytest.approx(np.sqrt(12.5))
    assert trial[0]["max_error_deg"] == 4.0 and trial[0]["eta_s"] == 90.0
    assert trial[1]["valid"] is False and trial[1]["reason"] == "link lost"


def test_sample_events_are_thinned_but_first_and_last_always_go_out(clock):
    ev = io.StringIO()
    s = Status(stream=io.StringIO(), events=ev, tty=False, sample_event_interval_s=0.25)
    s.phase("start", target=1, learned=0, trial=0)
    s.phase("flying", trial=0, samples=100)
    for k in range(1, 101):
        clock.now += 0.01  # 100 samples in 1 s
        s.samples(0, k, 100)
    done = [e["done"] for e in _events(ev) if e["event"] == "samples"]
    assert done[0] == 1 and done[-1] == 100
    assert 4 <= len(done) <= 6  # every 0.25 s of the 1 s, plus first and last


def test_a_terminal_gets_one_line_rewritten_with_a_bar(clock):
    out = io.StringIO()
    s = Status(stream=out, tty=True)
    s.phase("start", target=2, learned=0, trial=0)
    s.phase("resting", trial=0)
    clock.now += 0.2
    s.samples(0, 50, 100)
    s.samples(0, 51, 100)  # 0 s later: not redrawn (at most every 0.1 s)
    text = out.getvalue()
    assert "\n" not in text and text.count("\r") >= 2
    last = text.split("\r")[-1]
    assert last.startswith("[#####---------------] trial 0 (0/2 learned)  flying sample 50/100")
    s.trial_done(_result(0, [1.0]))
    assert out.getvalue().endswith("\r")  # the line is cleared before the trial line prints
    s.phase("resting", trial=1)
    s.phase("flying", trial=1, samples=100)  # a new trial starts from sample 0, not 50
    assert out.getvalue().split("\r")[-1].startswith("[##########----------] trial 1 (1/2")
    assert "flying sample 0/100" in out.getvalue().split("\r")[-1]


def test_plain_lines_where_there_is_no_terminal(clock):
    out = io.StringIO()
    s = Status(stream=out, tty=False)
    s.phase("connecting", url="udpin:0.0.0.0:14550")
    s.phase("start", target=2, learned=0, trial=0)
    s.phase("resting", trial=0)  # the first rest arms: always shown
    clock.now += 0.1
    s.phase("flying", trial=0, samples=10)  # 0.1 s later: not worth a line
    clock.now += 2.0
    s.trial_done(_result(0, [1.0]))
    s.phase("resting", trial=1)
    lines = out.getvalue().splitlines()
    assert lines[0] == "status: connecting  url=udpin:0.0.0.0:14550"
    assert lines[1] == "status: trial 0 (0/2 learned)  arming  ETA ?"
    assert lines[2].startswith("status: trial 1 (1/2 learned)  resting  last error rms 1 deg")
    assert len(lines) == 3


def test_a_closed_stderr_does_not_stop_the_campaign(clock):
    class Gone(io.StringIO):
        def write(self, text):
            raise BrokenPipeError()

    s = Status(stream=Gone(), tty=True)
    s.phase("start", target=1, learned=0, trial=0)
    s.phase("resting", trial=0)
    assert s.show is False


def test_the_live_heading_and_error_while_flying(clock):
    """Over MAVLink each sample carries the latest reported heading and its error: on the
    terminal line, on the plain lines (one every plain_interval_s) and in the sample events."""
    tty, plain, ev = io.StringIO(), io.StringIO(), io.StringIO()
    a = Status(stream=tty, tty=True)
    b = Status(stream=plain, events=ev, tty=False, plain_interval_s=5.0)
    for s in (a, b):
        s.phase("start", target=1, learned=0, trial=0)
        s.phase("flying", trial=0, samples=100)
    for k in range(1, 101):
        clock.now += 0.1  # 10 s of a 10 Hz trial
        for s in (a, b):
            s.samples(0, k, 100, heading_deg=10.0 + k / 10, error_deg=-0.001 * k)
    assert (
        tty.getvalue()
        .split("\r")[-1]
        .endswith("flying sample 100/100  heading 20.00 deg, error -0.100 deg  ETA ?")
    )
    flying = [ln for ln in plain.getvalue().splitlines() if "flying sample" in ln]
    assert 2 <= len(flying) <= 3  # one every 5 s of the 10 s
    assert "heading" not in flying[0]  # the phase line: no sample flown yet
    assert all(" deg, error -0.0" in ln and "  heading 1" in ln for ln in flying[1:])
    samples = [e for e in _events(ev) if e["event"] == "samples"]
    assert samples[-1]["heading_deg"] == 20.0 and samples[-1]["error_deg"] == -0.1
    assert all(e["heading_deg"] == pytest.approx(10.0 + e["done"] / 10) for e in samples)
    # simulate has no live heading: null in the events, nothing on the line
    c = Status(stream=io.StringIO(), events=(ev2 := io.StringIO()), tty=False)
    c.phase("flying", trial=0, samples=5)
    c.samples(0, 5, 5)
    last = _events(ev2)[-1]
    assert last["heading_deg"] is None and last["error_deg"] is None
    assert "heading" not in c.text()
