"""The ground station's alignment bound for a player's trial is a bound that can fail.

A synthetic trial, no sockets: a heading that lags its command (first order, 300 ms), the
command switched on the vehicle at ``g_k + delay`` instead of on the grid ``g_k = t0 + k Ts``,
reported as the companion's ATTITUDE every 4 ms or as the Lua player's own yaw readings, and
turned into a record by the ground side (``PlayerTransport._player_record``). simulate's
response is the same lag with the commands switched on the grid. A trial whose delay is within
the measured terms (latest send, reported one-way trip, one controller cycle) has
``max |fly - simulate|`` within its ``alignment_error_deg_max``; the same trial with a trip
20 ms longer than the player measured is outside it.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from gcs_ilc.link.players import CONTROLLER_CYCLE_MS, PlayerTransport, _PlayerRecord

TS_MS, N, TAU_MS, T0_MS, R0_DEG = 100.0, 40, 300.0, 20_000, 10.0
COMMANDS_DEG = R0_DEG + 30.0 * np.sin(2.0 * np.pi * np.arange(N) / 20.0)


def lag_deg(t_ms, switch_ms) -> np.ndarray:
    """The heading at ``t_ms``: from rest at R0_DEG, command k in force from ``switch_ms[k]``."""
    t = np.asarray(t_ms, dtype=float)[:, None]
    steps = np.diff(np.concatenate([[R0_DEG], COMMANDS_DEG]))
    since = t - np.asarray(switch_ms, dtype=float)[None, :]
    return R0_DEG + np.sum(np.where(since >= 0, steps * (1.0 - np.exp(-since / TAU_MS)), 0), 1)


def flown(player: str, autopilot: str, late_ms: float, trip_ms: float, reported_ms: float):
    """(max |fly - simulate| deg, alignment_error_deg_max, the record's stats) of a trial whose
    commands left ``late_ms`` after their grid times and reached the controller ``trip_ms``
    after that plus one controller cycle; the player reported a trip of ``reported_ms``."""
    grid = T0_MS + TS_MS * np.arange(N)
    switch = grid + late_ms + trip_ms + CONTROLLER_CYCLE_MS[autopilot]
    rec = _PlayerRecord(7)
    rec.started, rec.t0_ms, rec.stop_reason = True, T0_MS, 0
    rec.command_ms = {k: int(round(g + late_ms)) for k, g in enumerate(grid)}
    if player == "companion":
        rec.one_way_ms = reported_ms
        stamps = np.arange(T0_MS - 300, T0_MS + TS_MS * N + 300, 4)
        rec.attitude = dict(zip(stamps.tolist(), np.radians(lag_deg(stamps, switch)), strict=True))
    else:  # the Lua player's readings at its command times (delay here: the trip is 0)
        times = np.array(sorted(rec.command_ms.values()))
        rec.yaw_rad = dict(enumerate(np.radians(lag_deg(times, switch))))
    link = PlayerTransport()
    link.sample_time_s, link.player_kind = TS_MS / 1000.0, player
    link.profile = SimpleNamespace(name=autopilot)
    link._rtt_p90 = lambda: None
    record = link._player_record(COMMANDS_DEG, rec, [], {})
    assert record.valid, record.reason
    sim = lag_deg(grid, grid)
    fly = record.heading_deg
    gap = np.abs((fly - sim + 180.0) % 360.0 - 180.0)
    return float(np.max(gap)), record.stats["alignment_error_deg_max"], record.stats


def test_companion_trial_within_its_measured_delay_is_within_the_bound():
    gap, bound, stats = flown("companion", "px4", late_ms=2.0, trip_ms=0.8, reported_ms=0.8)
    assert gap > 0.1  # the delay is visible in the response ...
    assert gap <= bound, (gap, bound)  # ... and covered by the bound
    timing = {k: v for k, v in stats.items() if k.startswith("alignment_timing_")}
    assert timing == {
        "alignment_timing_stamp_ms": 1.0,
        "alignment_timing_late_max_ms": 2.0,
        "alignment_timing_one_way_ms": 0.8,
        "alignment_timing_controller_cycle_ms": 10.0,
    }
    assert stats["player_one_way_ms_source"] == "companion TIMESYNC rtt/2"
    assert math.isclose(stats["alignment_t0_uncertainty_ms"], 13.8)


def test_companion_trial_with_a_longer_trip_than_measured_is_outside_the_bound():
    gap, bound, _ = flown("companion", "px4", late_ms=2.0, trip_ms=20.8, reported_ms=0.8)
    assert gap > 1.5 * bound, (gap, bound)


def test_lua_trial_within_one_loop_is_within_the_bound_and_a_later_one_is_not():
    gap, bound, stats = flown("lua", "ardupilot", late_ms=0.0, trip_ms=0.0, reported_ms=0.0)
    assert stats["alignment_timing_controller_cycle_ms"] == 2.5
    assert stats["player_one_way_ms_source"] == "in process"
    assert gap <= bound, (gap, bound)
    gap, bound, _ = flown("lua", "ardupilot", late_ms=0.0, trip_ms=20.0, reported_ms=0.0)
    assert gap > 1.5 * bound, (gap, bound)


def test_a_companion_record_without_its_one_way_report_falls_back_to_one_sample():
    gap, bound, stats = flown("companion", "px4", late_ms=0.0, trip_ms=0.5, reported_ms=None)
    assert stats["player_one_way_ms_source"] == "one sample (no ilc_owd, no round trip)"
    assert stats["alignment_timing_one_way_ms"] == TS_MS
    assert gap <= bound
