"""Which trial a player's report is of: the ground side (``players._PlayerRecord.feed``) fed what
the real players send (the shipped Lua script in the emulated bindings, the companion pure)
when reports of the previous trial still arrive after the next trial's start was sent."""

from __future__ import annotations

import math
from importlib.resources import files
from types import SimpleNamespace

import pytest

from gcs_ilc.link.players import _PlayerRecord
from gcs_ilc.onboard.companion import PX4_OFFBOARD
from gcs_ilc.onboard.protocol import encode_trial
from sitl_mock.ap_scripting import LuaScript, ScriptVehicle

from .test_companion import _flying, ground, is_named, upload, vehicle_state

SCRIPT = files("gcs_ilc.onboard") / "ilc_player.lua"
TS_MS, N = 100, 30


def as_msg(t_ms: int, name: str, value: float):
    """A NAMED_VALUE_FLOAT as the ground station's reader hands it to ``feed``."""
    return SimpleNamespace(
        get_type=lambda: "NAMED_VALUE_FLOAT", name=name, value=value, time_boot_ms=t_ms
    )


def _lua_with_trial_7():
    """The shipped script in the emulated bindings at 6000 ms, trial 7 uploaded, not started."""
    pytest.importorskip("lupa")
    vehicle = ScriptVehicle(time_ms=5000)
    vehicle.on_target = lambda t, pos, yaw_deg: setattr(vehicle, "yaw_deg", yaw_deg)
    script = LuaScript(SCRIPT, vehicle)
    vehicle.upload(encode_trial([30.0 + k for k in range(N)], TS_MS / 1000.0, 7))
    script.advance_to(6000)
    return vehicle, script


def test_a_lua_reply_still_streaming_when_the_next_trial_starts_is_not_attributed_to_it():
    """Real time: the ground station asked trial 7's record again from sample 0 (a lost report)
    and had what it missed after a few runs of the reply (2 samples per 20 ms), while the
    script went on sending the rest. It uploads trial 8 and sends its start; the script reads
    SCR_USER1 at its next run (20 ms later here), so that run's c<k>/y<k> of trial 7 arrive
    after the ground station listens for trial 8, followed by trial 8's own reports."""
    vehicle, script = _lua_with_trial_7()
    vehicle.params["SCR_USER1"] = 7.0
    script.advance_to(6000 + (N + 5) * TS_MS)  # trial 7 flown, ilc_done sent
    vehicle.params["SCR_USER2"] = float(65536 * 1 + 0 + 1)  # again, from sample 0
    script.advance_to(vehicle.time_ms + 300)  # the reply is under way
    assert any(n == "ilc_rs" for _, n, _ in vehicle.named_floats)
    vehicle.upload(encode_trial([-60.0 - k for k in range(N)], TS_MS / 1000.0, 8))

    rec = _PlayerRecord(8)  # the ground station listens for trial 8 from here on
    rec.listening, rec.not_before_ms = True, vehicle.time_ms
    listening_from = len(vehicle.named_floats)
    script.advance_to(vehicle.time_ms + 20)  # one more run of the reply before the start lands
    tail = [n for _, n, _ in vehicle.named_floats[listening_from:]]
    assert tail and all(n[0] in "cy" and n[1:].isdigit() for n in tail), tail  # trial 7's
    vehicle.params["SCR_USER1"] = 8.0
    script.advance_to(vehicle.time_ms + (N + 5) * TS_MS)
    for t, name, value in vehicle.named_floats[listening_from:]:
        rec.feed(as_msg(t, name, value), "lua")

    mine = [(t, n, v) for t, n, v in vehicle.named_floats if t >= rec.not_before_ms + 20]
    ((t0, _, _),) = [x for x in mine if x[1] == "ilc_start"]
    k_times = {int(v): t for t, n, v in mine if n == "ilc_k"}
    yaws = [v for _, n, v in mine if n == "ilc_y"]
    assert len(k_times) == len(yaws) == N and t0 == k_times[0]
    assert rec.command_ms == k_times
    assert rec.yaw_rad == dict(enumerate(yaws))  # trial 8's own readings, none of trial 7's
    assert rec.ended and rec.stop_reason == 0 and rec.first_missing(N, "lua", TS_MS) is None


def test_a_lua_reply_whose_ilc_rs_was_lost_still_fills_the_record():
    """The script stamps what it sends when it sends it and ends a reply when it reads the next
    start, before that trial's t0: a reply stamped after this trial's t0 is this trial's even
    when its opening ilc_rs was lost (before this rule, one lost frame voided the whole reply:
    under heavy loss the script's 20 requests ran out more often)."""
    vehicle, script = _lua_with_trial_7()
    rec = _PlayerRecord(7)
    rec.listening, rec.not_before_ms = True, vehicle.time_ms
    vehicle.params["SCR_USER1"] = 7.0
    script.advance_to(6000 + (N + 5) * TS_MS)  # trial 7 flown, ilc_done sent
    live = list(vehicle.named_floats)
    lost = {10, 11, 12}  # samples whose live ilc_k / ilc_y were lost
    k = None
    for t, name, value in live:
        k = int(value) if name == "ilc_k" else k  # each ilc_y follows its sample's ilc_k
        if not (name in ("ilc_k", "ilc_y") and k in lost):
            rec.feed(as_msg(t, name, value), "lua")
    assert rec.first_missing(N, "lua", TS_MS) == 10
    vehicle.params["SCR_USER2"] = float(65536 * 1 + 10 + 1)  # again, from sample 10
    script.advance_to(vehicle.time_ms + 1000)
    reply = [x for x in vehicle.named_floats[len(live) :] if x[1] != "ilc_ver"]
    assert [n for _, n, _ in reply][:1] == ["ilc_rs"] and reply[-1][1] == "ilc_rse"
    for t, name, value in reply[1:]:  # the reply's ilc_rs lost
        rec.feed(as_msg(t, name, value), "lua")
    assert rec.first_missing(N, "lua", TS_MS) is None
    t0 = rec.start_time()
    for k in lost:
        c = next(v for _, n, v in reply if n == f"c{k}")
        assert rec.command_ms[k] == t0 + int(c)


def _reports(gcs):
    return [m for m in gcs.sent() if m.get_type() == "NAMED_VALUE_FLOAT"]


def _companion_next_trial(opener_lost: bool):
    """Trial 4 (3 samples) flown and its record asked for again, the reply delayed on the
    ground link; then trial 5 (5 samples) uploaded and flown. The ground station listens for
    trial 5 from its start on and reads the delayed reply first (its ilc_start too, or not)."""
    comp, ap, gcs = _flying([10.0, 20.0, 30.0], trial_id=4)
    for now in (1.1501, 1.2501, 1.3502):
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    gcs.out_raw.clear()
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31011, 0, 4, 0, 0, 0, 0, 0, 0)))
    comp.poll(2.0)
    delayed = [m for m in _reports(gcs) if not (opener_lost and m.name == "ilc_start")]
    assert [m.value for m in delayed if m.name == "ilc_n"] == [3.0]
    gcs.out_raw.clear()
    ap.inbox += vehicle_state()  # back in Hold
    comp.poll(2.5)
    upload(comp, gcs, encode_trial([-40.0, -41.0, -42.0, -43.0, -44.0], 0.1, 5), 2.6)
    rec = _PlayerRecord(5)
    rec.listening = True
    rec.not_before_ms = comp.vehicle_ms(3.0) - 5  # what the ground station had read by then
    gcs.out_raw.clear()
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31010, 0, 5, 0, 0, 0, 0, 0, 0)))
    comp.poll(3.0)
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(3.05)  # t0
    for k in range(1, 7):
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(3.05 + 0.1 * k + 0.0001)
    live = _reports(gcs)
    assert [m.value for m in live if m.name == "ilc_done"] == [5.0]
    for m in delayed + live:
        rec.feed(m, "companion")
    return rec, live


@pytest.mark.parametrize("opener_lost", [False, True])
def test_a_delayed_companion_reply_of_the_previous_trial_is_not_attributed_to_the_next(
    opener_lost,
):
    """Before, trial 4's re-sent ilc_k (original stamps) took trial 5's samples 0..2 and its
    ilc_n = 3 cut trial 5's record to 3 samples (so a whole trial was judged stopped)."""
    rec, live = _companion_next_trial(opener_lost)
    own = {int(m.value): m.time_boot_ms for m in live if is_named(m, "ilc_k")}
    assert sorted(own) == list(range(5))
    assert rec.command_ms == own
    assert rec.flown is None and rec.expected(5) == 5 and rec.stop_reason == 0
    (start,) = [m for m in live if is_named(m, "ilc_start")]
    assert rec.start_time() == start.time_boot_ms
    assert math.isclose(rec.one_way_ms, [m.value for m in live if m.name == "ilc_owd"][0])


def test_a_lost_ilc_start_still_lets_the_live_reports_count():
    """The live ilc_k carry no id but are stamped after the start was sent: they count before
    any marker, so a lost ilc_start costs no request (as before)."""
    comp, ap, gcs = _flying([10.0, 20.0, 30.0], trial_id=4)
    rec = _PlayerRecord(4)
    rec.listening, rec.not_before_ms = True, comp.vehicle_ms(1.0) - 5
    for now in (1.1501, 1.2501, 1.3502):
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    for m in _reports(gcs):
        if m.name != "ilc_start":
            rec.feed(m, "companion")
    assert rec.started and sorted(rec.command_ms) == [0, 1, 2] and rec.stop_reason == 0


class _StartSent(Exception):
    pass


@pytest.mark.parametrize("kind", ["lua", "companion"])
@pytest.mark.parametrize("boot_ms_max, expected", [(8123, 8123), (-1, None)])
def test_the_start_is_sent_with_the_vehicle_time_already_seen_as_the_records_floor(
    kind, boot_ms_max, expected
):
    """The live reports' floor (``not_before_ms``) is the latest time_boot_ms the link had read
    from the vehicle when the start went out (none read yet: no floor), in place before the
    start is sent, so the first live report is judged against it."""
    from contextlib import contextmanager

    from gcs_ilc.link.players import PlayerTransport

    link = PlayerTransport()
    link.sample_time_s, link.player_kind, link.lockstep = 0.1, kind, False
    link.profile = SimpleNamespace(name="px4", hold_mode=4, mode_name=str)
    link._boot_ms_max = boot_ms_max
    link._next_trial_id = lambda: 5
    link._fresh_mode = lambda: link.profile.hold_mode
    link._player_items = lambda commands, trial_id: []
    link._upload_to_player = lambda items, stats: None
    seen = []

    def start(q, *args):
        seen.append((args[-1].listening, args[-1].not_before_ms))
        raise _StartSent

    link._set_player_param = start
    link._companion_command = start
    link._subscribe = contextmanager(lambda *kinds: (yield None))
    with pytest.raises(_StartSent):
        link._fly_player([0.0, 1.0, 2.0], {}, None)
    assert seen == [(True, expected)]
