"""The ground side's view of a companion record: what is still missing, as request windows."""

from __future__ import annotations

import numpy as np

from gcs_ilc.link.base import record_from
from gcs_ilc.link.players import _PlayerRecord


def whole(n=20, t0=5000, ts=100):
    rec = _PlayerRecord(7)
    rec.started, rec.t0_ms, rec.stop_reason, rec.one_way_ms = True, t0, 0, 0.4
    rec.command_ms = {k: t0 + ts * k + 3 for k in range(n)}
    rec.attitude = {t: 0.0 for t in range(t0 - 30, t0 + ts * n + 30, 10)}
    return rec


def test_a_whole_record_has_nothing_missing():
    rec = whole()
    assert rec.missing_windows(20, 100.0, 1000.0) == []
    assert rec.first_missing(20, "companion", 100.0) is None


def test_missing_samples_and_attitude_gaps_become_windows_split_to_the_limit():
    rec = whole()
    del rec.command_ms[4]
    for t in range(5000 + 1000, 5000 + 1600, 10):  # 0.6 s of ATTITUDE lost in an outage
        del rec.attitude[t]
    win = rec.missing_windows(20, 100.0, 1000.0)
    assert win == [(400.0, 500.0), (991.0, 1600.0)]
    assert rec.missing_windows(20, 100.0, 300.0) == [
        (400.0, 500.0),
        (991, 1291),
        (1291, 1591),
        (1591, 1600.0),
    ]


def test_short_attitude_gaps_between_grid_points_are_not_missing():
    rec = whole()
    for t in (5010, 5020, 5030, 5040, 5050, 5060, 5070, 5080, 5090):  # 100 ms gap, no grid point
        del rec.attitude[t]
    assert rec.missing_windows(20, 100.0, 1000.0) == []


def test_an_unknown_start_or_end_asks_for_the_markers():
    rec = whole()
    rec.t0_ms = None
    del rec.command_ms[0]
    assert rec.missing_windows(20, 100.0, 1000.0) == [(0.0, 1.0)]
    rec = whole()
    rec.stop_reason = None
    assert rec.missing_windows(20, 100.0, 1000.0) == [(0.0, 1.0)]
    rec = whole()
    rec.one_way_ms = None  # ilc_owd lost: it comes with any reply's ilc_start
    assert rec.missing_windows(20, 100.0, 1000.0) == [(0.0, 1.0)]


def test_the_tail_of_the_record_is_a_window():
    rec = whole()
    for t in [t for t in rec.attitude if t > 5000 + 1500]:
        del rec.attitude[t]
    assert rec.missing_windows(20, 100.0, 1000.0) == [(1500.0, 2200.0)]


def test_a_record_stopped_early_says_where_unless_another_reason_does():
    h, t = np.zeros(5), np.zeros(5, dtype=np.int64)
    stats = {"a": 1}
    r = record_from(h, t, [], stats, 3, 5, markers_seen=4)
    assert not r.valid and r.reason == "trial stopped at sample 3 of 5"
    assert list(r.stats.items()) == [("a", 1), ("pilot_took_over", False), ("markers_seen", 4)]
    r = record_from(h, t, ["lost", "late"], {"pilot_took_over": True}, 3, 5)
    assert r.reason == "lost; late" and r.stats == {"pilot_took_over": True}
    r = record_from(h, t, [], {}, 5, 5, target_echo_deg=h)
    assert r.valid and r.reason == "" and r.target_echo_deg is h
