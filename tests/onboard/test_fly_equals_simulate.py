"""Both onboard players in real time fly what simulate predicts, trial by trial, to within the
error that trial measured: its own setpoint arrivals (sitl-mock's trace) propagated through the
plant, plus its own alignment bound and the float32 wire (tests/onboard/fidelity.py derives the
bound; nothing in it is tuned). A late setpoint under load is in the bound, because the bound
is computed from when the setpoints really arrived. PX4 + the companion (three processes) and
ArduPilot + the Lua player (the script inside sitl-mock), both real time on loopback."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gcs_ilc.link.simulated import as_float32_rad_deg
from gcs_ilc.mission import load_mission
from gcs_ilc.runs import RunFolder
from sitl_mock.config import load_mission as mock_settings
from sitl_mock.px4 import PX4_MODES
from tests.sitl.mockproc import start_mock

from .companion_proc import CompanionProcess
from .fidelity import WIRE_DEG, arrivals_gap, timing_error_response, trial_arrivals
from .test_upload_players import SCRIPT, _fly, _mission, _predicted

pytestmark = pytest.mark.sitl
OFFBOARD = float(PX4_MODES["OFFBOARD"])


def trial_gaps(mission_path, trial, trace, mode_rows=False):
    """(max |fly - simulate - dy|, the bound, max |dy|, max |fly - simulate|) of one trial.
    ``mode_rows``: the trace has the px4 mock's mode and drop rows (--trace-drops)."""
    mission = load_mission(mission_path)
    ts_ms = 1000.0 * mission.sample_time_s
    link = trial.extra["link"]
    sim = _predicted(mission_path, trial)
    fly = trial.response_deg
    n = len(sim)
    # the input simulate was given: the commands after the float32-radians wire
    c = np.asarray(trial.command_deg, dtype=float)
    commands = c + ((as_float32_rad_deg(c) - c + 180.0) % 360.0 - 180.0)
    r0 = float(trial.reference_deg[0])
    dy, truncation = timing_error_response(
        mock_settings(mission_path).plant,
        trace,
        float(link["vehicle_t0_ms"]),
        ts_ms,
        commands,
        r0,
        n,
    )
    # the player commanded this trial: every sample's heading (float32 degrees in the upload,
    # then float32 on the wire: within 2e-5 deg), in order
    t0 = float(link["vehicle_t0_ms"])
    # from the vehicle's switch to OFFBOARD for this trial (--trace-drops: rows k = -4, in the
    # order the vehicle handled them) to the trial's end, it stayed in OFFBOARD and dropped
    # none of the setpoints (rows k = -3); the preroll's, before that switch, are dropped by
    # design (the companion starts at the heartbeat showing the switch: after it)
    if mode_rows:
        end = t0 + n * ts_ms
        entries = [
            i for i, r in enumerate(trace) if r[1] == -4 and r[2] == OFFBOARD and r[3] <= t0 + 1.0
        ]
        assert entries, (trial.trial, "no switch to OFFBOARD before t0")
        after = [r for r in trace[entries[-1] + 1 :] if r[3] < end]
        left = [(r[3] - t0, r[2]) for r in after if r[1] == -4]
        dropped = [(r[3] - t0, r[2], r[4]) for r in after if r[1] == -3]
        assert not left and not dropped, (trial.trial, "left OFFBOARD", left, "dropped", dropped)
    assert trial_arrivals(trace, t0, ts_ms, commands) is not None, (
        trial.trial,
        link.get("player_command_late_ms_max"),
        arrivals_gap(trace, t0, ts_ms, commands),
    )
    d = (fly - sim + 180.0) % 360.0 - 180.0
    # the response and simulate's each carry one float32 rounding of ATTITUDE.yaw
    bound = link["alignment_error_deg_max"] + 2.0 * WIRE_DEG + truncation
    return float(np.max(np.abs(d - dy))), bound, float(np.max(np.abs(dy))), float(np.max(np.abs(d)))


# Real time on a shared machine: the whole computer (both players' processes, SCHED_FIFO or
# not) is sometimes not run for up to ~100 ms. A SCHED_FIFO 10 process sleeping 10 ms overslept
# by 50-100 ms 4-14 times in 20 s at load 3.2-3.8 (beside one or two busy processes), and never
# by more than 0.2 ms at load 1.5-2.4. A stall over a sample deadline stops that trial (reason
# 8: the vehicle flew the previous heading too long) and the ground station flies it again; up
# to 6 in a row were seen, on this code and on the code before the mock's CPU fast paths alike.
# The claim below is about the trials that were flown valid, so the run may take as many late
# attempts as it needs; each invalid one must be invalid for lateness and nothing else.
LATE_RETRIES = 20
# the player's stop, or the ground station's own check of the record (gcs_ilc/link/players.py)
LATE = ("reason 8 (missed a sample deadline)", " ms late (limit ")


def assert_trials_fit(mission, run, trace, mode_rows=False):
    every = RunFolder.open(run).trials()
    late = [any(w in t.reason for w in LATE) for t in every if not t.valid]
    assert all(late), [t.reason for t in every]
    trials = [t for t in every if t.valid]
    assert len(trials) == 2
    for t in trials:
        assert t.extra["link"]["samples_not_reported"] == 0
        residual, bound, timing, gap = trial_gaps(mission, t, trace, mode_rows)
        assert residual <= bound, (t.trial, residual, bound, timing, gap)


def test_px4_companion_trials_equal_simulate_within_their_own_timing_error(tmp_path):
    mission = _mission(
        tmp_path, 2, f", rest_samples: 30, lockstep: false, trial_retries: {LATE_RETRIES}"
    )
    with start_mock(
        "--autopilot", "px4", "--mission", str(mission), "--rt-priority", "20", "--trace-drops"
    ) as mock:  # fmt: skip
        comp = CompanionProcess(mock.port)
        try:
            rc = _fly(mission, f"udpout:127.0.0.1:{comp.port}", tmp_path / "fly")
        finally:
            comp.cleanup()
        stats = mock.stop()
    assert rc == 0, mock.stderr_text()
    trace = mock.trace()
    (tmp_path / "trace.json").write_text(json.dumps(trace))  # kept for a failure's reading
    assert any(row[1] == -2 for row in trace)  # the arrivals are recorded
    assert stats.get("plant_intervals_held_from_arrival", 0) > 0
    assert_trials_fit(mission, tmp_path / "fly", trace, mode_rows=True)


def test_ardupilot_lua_trials_equal_simulate_within_their_own_timing_error(tmp_path):
    pytest.importorskip("lupa")
    mission = _mission(
        tmp_path, 2, f", rest_samples: 30, lockstep: false, trial_retries: {LATE_RETRIES}"
    )
    with start_mock(
        "--autopilot", "ardupilot", "--mission", str(mission), "--lua-script", SCRIPT,
        "--rt-priority", "20",
    ) as mock:  # fmt: skip
        rc = _fly(mission, mock.url_for_pymavlink, tmp_path / "fly")
        mock.stop()
    assert rc == 0, mock.stderr_text()
    trace = mock.trace()
    assert any(row[1] == -2 for row in trace)
    assert_trials_fit(mission, tmp_path / "fly", trace)
