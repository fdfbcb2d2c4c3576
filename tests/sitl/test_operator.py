"""What an operator sees while a campaign flies: the live event stream of a real-time trial,
and SIGTERM handled like Ctrl-C."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs_ilc.runs import RunFolder
from tests.missions import IDEAL_DEFAULT
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = IDEAL_DEFAULT  # the default mission on the ideal vehicle, upload transport
# A 2 s trial (21 samples) that starts at rest: a few seconds of real time in all.
SHORT_TRIAL = [
    "--set",
    "reference.waypoints=[[0, 0], [1, 10], [2, 10]]",
    "--set",
    "vehicle.rest_samples=5",
    "--set",
    "ilc.trials=2",
]


def _events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_the_event_stream_of_a_real_time_campaign(tmp_path):
    """sitl-mock in real time (no lockstep): the events say connecting, arming, resting,
    flying with samples counting up to N, one trial event per trial with its errors, an ETA
    once a trial has ended, and the end; every line is one JSON object."""
    events = tmp_path / "events.jsonl"
    out = tmp_path / "run"
    with start_mock("--mission", str(DEFAULT)) as mock:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "gcs_ilc.cli",
                "fly",
                str(DEFAULT),
                "--connect",
                mock.url_for_pymavlink,
                "--out",
                str(out),
                "--events",
                str(events),
                *SHORT_TRIAL,
            ],
            capture_output=True,
            text=True,
            timeout=600,  # a hang guard: a loaded machine slows the start, not the trial
        )
    assert proc.returncode == 0, proc.stderr
    ev = _events(events)
    assert all({"time_utc", "elapsed_s", "event"} <= set(e) for e in ev)
    phases = [e["phase"] for e in ev if e["event"] == "phase"]
    assert phases == ["connecting", "start", "arming", "flying", "resting", "flying"]
    assert ev[-1]["event"] == "end" and ev[-1]["status"] == "done" and ev[-1]["exit_code"] == 0
    reference = [min(10.0, 1.0 * k) for k in range(21)]  # the waypoints at 0.1 s
    for k in (0, 1):
        samples = [e for e in ev if e["event"] == "samples" and e["trial"] == k]
        done = [e["done"] for e in samples]
        assert done == sorted(done) and done[-1] == 21 and samples[-1]["total"] == 21
        assert all(e["target"] == 2 for e in samples)
        # the live heading the vehicle reported while flying, and its error at that sample
        assert len(samples) >= 3  # a 2 s trial at one event every 0.25 s at most
        for e in samples:
            r = reference[e["done"] - 1]
            assert -5.0 < e["heading_deg"] < 20.0  # a 0 -> 10 deg step, overshoot and all
            assert e["error_deg"] == pytest.approx(r - e["heading_deg"], abs=1e-5)
    trials = [e for e in ev if e["event"] == "trial"]
    assert [t["trial"] for t in trials] == [0, 1] and all(t["valid"] for t in trials)
    run = RunFolder.open(out).trials()
    for t, rec in zip(trials, run, strict=True):
        assert t["error_norm"] == rec.error_norm
        assert t["rms_error_deg"] == pytest.approx(rec.error_norm / 21**0.5, rel=1e-12)
        assert t["max_error_deg"] == max(abs(rec.error_deg))
    assert trials[0]["eta_s"] is not None and trials[0]["eta_s"] > 0  # one trial to go
    assert trials[1]["eta_s"] == 0
    elapsed = [e["elapsed_s"] for e in ev]
    assert elapsed == sorted(elapsed)
    # the trial really flew in real time: its samples took about its 2 s duration
    first = [e for e in ev if e["event"] == "phase" and e["phase"] == "flying"][0]
    end0 = trials[0]
    assert end0["elapsed_s"] - first["elapsed_s"] >= 1.5
    assert "status: " in proc.stderr  # plain status lines where stderr is no terminal


def test_sigterm_is_handled_like_ctrl_c(tmp_path):
    """SIGTERM (systemd, docker, CI) during a campaign: the vehicle is sent to hold, a message
    says so, run.json says interrupted (not running), exit 1; resume completes the run."""
    from pymavlink import mavutil

    from gcs_ilc.cli import main

    with start_mock("--lockstep", "--mission", str(DEFAULT)) as mock:
        out = tmp_path / "term"
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "gcs_ilc.cli",
                "fly",
                str(DEFAULT),
                "--connect",
                mock.url_for_pymavlink,
                "--out",
                str(out),
                "--quiet",
                "--set",
                "vehicle.lockstep=true",
                # rests of 20 samples, not the mission's 200: nothing here compares trials
                "--set",
                "vehicle.rest_samples=20",
                "--trials",  # stopped during trial 1, resume flies 1 and 2
                "3",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 600  # a hang guard, not a speed limit
        while not (out / "state.npz").exists() or RunFolder.open(out).committed_trials() < 1:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        stdout, err = proc.communicate(timeout=120)
        assert proc.returncode == 1, err
        assert "Traceback" not in err
        assert "terminated (SIGTERM): the vehicle was sent to hold" in stdout
        conn = mavutil.mavlink_connection(mock.url_for_pymavlink, source_system=250)
        try:
            conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        finally:
            conn.close()
        assert hb is not None and hb.custom_mode == 0x03040000  # PX4 AUTO.LOITER
        run = RunFolder.open(out)
        assert run.meta["status"] == "interrupted"
        assert main(["resume", str(out), "--connect", mock.url_for_pymavlink, "--quiet"]) == 0
    assert RunFolder.open(out).meta["status"] == "done"


def test_sigterm_while_connecting_leaves_nothing(tmp_path):
    """Before the vehicle answered there is no run folder; SIGTERM then is a clean exit 1."""
    out = tmp_path / "never"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gcs_ilc.cli",
            "fly",
            str(DEFAULT),
            "--connect",
            "udpout:127.0.0.1:9",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stderr.readline()  # the plain status line: connecting
    assert "connecting" in line
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in err
    assert "gcs-ilc: terminated" in err
    assert not out.exists()


def test_fly_replay_flies_the_learned_command_without_learning(tmp_path, capsys):
    """`fly --replay RUN` flies RUN's learned command (the embedded sitl-mock here) and never
    learns: every trial has that command, no law update, and the error stays where RUN's
    learning left it."""
    import numpy as np

    from gcs_ilc.cli import main

    learned = tmp_path / "learned"
    assert main(["simulate", str(DEFAULT), "--out", str(learned), "--quiet"]) == 0
    source = RunFolder.open(learned)
    u = source.mission.reference + source.load_state()[0].s
    out = tmp_path / "replay"
    assert main(["fly", "--replay", str(learned), "--trials", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "done: 2 replayed trials of the learned command" in text
    run = RunFolder.open(out)
    assert run.meta["replay_of"] == str(learned)
    trials = run.trials()
    assert len(trials) == 2 and all(t.valid and not t.law_updated for t in trials)
    for t in trials:
        np.testing.assert_array_equal(t.command_deg, u)
        assert t.error_norm < 1e-3  # design 2's learned command: the float32 floor
    state = run.load_state()[0]
    np.testing.assert_array_equal(state.s, u - source.mission.reference)  # nothing learned
