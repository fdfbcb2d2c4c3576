"""One lateness rule on both sides: the companion stops a trial on a setpoint exactly when the
ground station would refuse the record it sends (``protocol.late_ms`` / ``too_late``)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from gcs_ilc.link.players import PlayerTransport, _PlayerRecord
from gcs_ilc.onboard.companion import PX4_OFFBOARD
from gcs_ilc.onboard.protocol import encode_trial, too_late

from .test_companion import ground, make, upload, vehicle_state

HEADINGS = [10.0, 20.0, 30.0]


def ground_verdict(rec: _PlayerRecord) -> str:
    """The ground station's reason for the record (its lateness check comes first)."""
    link = PlayerTransport()
    link.sample_time_s, link.player_kind = 0.1, "companion"
    link.profile = SimpleNamespace(name="px4")
    link._rtt_p90 = lambda: None
    return link._player_record(HEADINGS, rec, [], {}).reason


def fly(offset_ns: float, send_1_at: float):
    """A companion on an autopilot clock ``offset_ns`` ahead; OFFBOARD seen at 1.05 (t0),
    sample 1 (due at 1.15) sent at ``send_1_at``: what it did and the record it sent."""
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(0.0)
    comp.offset_ns = offset_ns
    upload(comp, gcs, encode_trial(HEADINGS, 0.1, 4), 0.0)
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31010, 0, 4, 0, 0, 0, 0, 0, 0)))
    comp.poll(1.0)
    for now in (1.05, send_1_at, 1.2501, 1.3502):
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    rec = _PlayerRecord(4)
    rec.listening = True
    reports = [m for m in gcs.sent() if m.get_type() == "NAMED_VALUE_FLOAT"]
    for m in reports:
        rec.feed(m, "companion")
    ends = [(m.name, m.value) for m in reports if m.name in ("ilc_done", "ilc_stop")]
    return ends, rec


# t0 at 6050.4 ms of the autopilot clock, stamped 6050; sample 1 due at 6150.4 (stamp 6150)
OFFSET_NS = 5e9 + 0.4e6


@pytest.mark.parametrize(
    "send_1_at, stamp_late_ms",
    [
        (1.1994, 49),  # at 6199.8 ms: 49.4 ms after its due time, stamped 6199: 49 ms
        (1.1997, 50),  # at 6200.1 ms: 49.7 ms after it, stamped 6200: 50 ms (before: flown)
    ],
)
def test_a_setpoint_at_the_half_sample_boundary_is_judged_alike_on_both_sides(
    send_1_at, stamp_late_ms
):
    ends, rec = fly(OFFSET_NS, send_1_at)
    stopped_late = ends == [("ilc_stop", 8.0)]
    assert stopped_late or ends == [("ilc_done", 4.0)], ends
    # what the ground station makes of a record with the stamps this setpoint would carry
    whole = _PlayerRecord(4)
    whole.started, whole.t0_ms, whole.stop_reason, whole.one_way_ms = True, 6050, 0, 0.0
    whole.command_ms = {0: 6050, 1: 6150 + stamp_late_ms, 2: 6250}
    refused = "ms late (limit" in ground_verdict(whole)
    assert refused == too_late(stamp_late_ms, 100) == (stamp_late_ms >= 50)
    assert stopped_late == refused  # the companion stops exactly where the ground refuses
    if not stopped_late:  # the record it sent is not refused as late either
        assert rec.command_ms[1] == 6150 + stamp_late_ms
        assert "late" not in ground_verdict(rec)


@pytest.mark.parametrize("ts_ms, limit_ms", [(100, 50), (33, 17), (25, 13)])
def test_the_refusal_names_the_limit_the_rule_applies(ts_ms, limit_ms):
    """The limit printed is the first whole ms ``too_late`` refuses: 17 at Ts = 33 ms (not
    0.5 x 33 = 16.5 rounded to 16), 13 at Ts = 25 (not 12.5 rounded to even)."""
    assert too_late(limit_ms, ts_ms) and not too_late(limit_ms - 1, ts_ms)
    link = PlayerTransport()
    link.sample_time_s, link.player_kind = ts_ms / 1000.0, "companion"
    link.profile = SimpleNamespace(name="px4")
    link._rtt_p90 = lambda: None
    rec = _PlayerRecord(4)
    rec.started, rec.t0_ms, rec.stop_reason, rec.one_way_ms = True, 6000, 0, 0.0
    rec.command_ms = {0: 6000, 1: 6000 + ts_ms + limit_ms, 2: 6000 + 2 * ts_ms}
    reason = link._player_record(HEADINGS, rec, [], {}).reason
    assert f"{limit_ms} ms late (limit 0.5 sample = {limit_ms} ms)" in reason, reason
