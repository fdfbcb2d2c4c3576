"""The shipped Lua player, unchanged, in a real Lua interpreter against the emulated bindings."""

from __future__ import annotations

from importlib.resources import files

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.onboard.protocol import encode_trial, wrap180
from sitl_mock.ap_scripting import (
    MODE_GUIDED,
    LuaScript,
    ScriptError,
    ScriptVehicle,
    f32,
)

pytest.importorskip("lupa")

SCRIPT = files("gcs_ilc.onboard") / "ilc_player.lua"
TS_MS = 100
LOITER = 5


def headings(n=31):
    k = np.arange(n)
    return list(170.0 + 25.0 * np.sin(2 * np.pi * k / 20.0))  # crosses +-180


def loaded(lua="5.3", n=31, trial_id=7, **state):
    vehicle = ScriptVehicle(time_ms=5000, **state)
    vehicle.upload(encode_trial(headings(n), TS_MS / 1000.0, trial_id))
    script = LuaScript(SCRIPT, vehicle, lua=lua)
    script.advance_to(6000)
    return vehicle, script


def named(vehicle, name):
    return [(t, v) for t, n, v in vehicle.named_floats if n == name]


def start(vehicle, script, value, at_ms):
    script.advance_to(at_ms)
    vehicle.params["SCR_USER1"] = float(value)


@pytest.mark.parametrize("lua", ["5.3", "5.4"])
def test_flies_the_uploaded_headings_on_the_vehicle_clock(lua):
    vehicle, script = loaded(lua)
    assert named(vehicle, "ilc_ver")[0][1] == 1.0
    start(vehicle, script, 7, 6050)
    script.advance_to(20_000)
    ((t0, trial),) = named(vehicle, "ilc_start")
    assert trial == 7.0
    times = [t for t, _, _ in vehicle.targets]
    assert times == [t0 + TS_MS * k for k in range(31)]  # drift-free, absolute deadlines
    yaws = [y for _, _, y in vehicle.targets]
    assert yaws == [f32(wrap180(h)) for h in headings()]
    assert {p for _, p, _ in vehicle.targets} == {(0.0, 0.0, -10.0)}  # the hover point
    assert [v for _, v in named(vehicle, "ilc_k")] == list(range(31))
    assert [t for t, _ in named(vehicle, "ilc_k")] == times  # stamped at send time
    assert named(vehicle, "ilc_done") == [(times[-1], 7.0)]
    assert not named(vehicle, "ilc_stop") and not named(vehicle, "ilc_rej")


def test_starts_within_one_poll_and_loads_long_trials_under_the_instruction_limit():
    vehicle, script = loaded(n=600)  # 200 data items: read over several runs
    start(vehicle, script, 7, 6050)
    script.advance_to(6200)
    ((t0, _),) = named(vehicle, "ilc_start")
    assert 6050 <= t0 <= 6050 + 100
    script.advance_to(6000 + 600 * TS_MS + 1000)
    assert len(vehicle.targets) == 600 and named(vehicle, "ilc_done")


@pytest.mark.parametrize(
    "state, reason",
    [
        ({"mode": LOITER}, 1.0),
        ({"armed": False}, 2.0),
        ({"flying": False}, 3.0),
        ({"position_ned_m": None}, 4.0),
    ],
)
def test_refuses_outside_guided_unarmed_landed(state, reason):
    vehicle, script = loaded(**state)
    start(vehicle, script, 7, 6050)
    script.advance_to(12_000)
    assert named(vehicle, "ilc_rej") == [(named(vehicle, "ilc_rej")[0][0], reason)]
    assert vehicle.targets == [] and vehicle.refused_targets == 0
    assert any("refused" in text for _, _, text in vehicle.texts)


def test_refuses_a_start_for_another_trial_or_without_upload():
    vehicle, script = loaded(trial_id=7)
    start(vehicle, script, 8, 6050)
    script.advance_to(7000)
    assert [v for _, v in named(vehicle, "ilc_rej")] == [6.0]
    vehicle.mission = vehicle.mission[:1]
    start(vehicle, script, 9, 7050)
    script.advance_to(8000)
    assert [v for _, v in named(vehicle, "ilc_rej")] == [6.0, 5.0]
    assert vehicle.targets == []


def test_mode_change_mid_trial_stops_and_never_commands_outside_guided():
    vehicle, script = loaded()
    start(vehicle, script, 7, 6050)
    script.advance_to(7000)
    flown = len(vehicle.targets)
    assert 8 <= flown <= 10
    vehicle.mode = LOITER
    script.advance_to(20_000)
    assert len(vehicle.targets) == flown and vehicle.refused_targets == 0
    assert [v for _, v in named(vehicle, "ilc_stop")] == [1.0]
    assert not named(vehicle, "ilc_done")


def test_abort_by_the_start_parameter_holds_the_hover_point_with_the_current_heading():
    vehicle, script = loaded()
    start(vehicle, script, 7, 6050)
    script.advance_to(6500)
    vehicle.yaw_deg = 123.0
    vehicle.params["SCR_USER1"] = 0.0
    script.advance_to(20_000)
    assert [v for _, v in named(vehicle, "ilc_stop")] == [9.0]
    last_t, last_pos, last_yaw = vehicle.targets[-1]
    assert last_pos == (0.0, 0.0, -10.0) and last_yaw == pytest.approx(123.0, abs=1e-4)
    assert len(vehicle.targets) < 31


def test_a_missed_deadline_stops_the_trial():
    vehicle, script = loaded()
    start(vehicle, script, 7, 6050)
    script.advance_to(6500)
    # the scheduler could not run the script for 250 ms (another script, a busy CPU)
    script.next_run_ms += 250
    script.advance_to(20_000)
    assert [v for _, v in named(vehicle, "ilc_stop")] == [8.0]


@pytest.mark.parametrize("lua", ["5.3", "5.4"])
@pytest.mark.parametrize(
    "ts_ms, late_ms, stops",
    [(100, 49, False), (100, 50, True), (75, 37, False), (75, 38, True)],
)
def test_a_sample_half_a_sample_late_stops_the_trial_on_the_vehicle_clock(
    lua, ts_ms, late_ms, stops
):
    """The companion's rule (LATE_LIMIT_SAMPLES = 0.5): a setpoint that would go out half a
    sample late or more stops the trial (reason 8) and holds; less is flown, stamped late."""
    vehicle = ScriptVehicle(time_ms=5000)
    vehicle.upload(encode_trial(headings(), ts_ms / 1000.0, 7))
    script = LuaScript(SCRIPT, vehicle, lua=lua)
    start(vehicle, script, 7, 6050)
    script.advance_to(6600)
    ((t0, _),) = named(vehicle, "ilc_start")
    k = len(vehicle.targets)  # the next sample, due at t0 + k * Ts > 6600
    assert script.next_run_ms == t0 + k * ts_ms
    vehicle.yaw_deg = -42.0
    script.next_run_ms += late_ms  # the scheduler ran the script late (a busy CPU, a script)
    script.advance_to(6000 + 40 * ts_ms)
    times = [t for t, _, _ in vehicle.targets]
    if not stops:
        assert not named(vehicle, "ilc_stop") and named(vehicle, "ilc_done")
        assert times[k] == t0 + k * ts_ms + late_ms  # sent late, stamped when sent
        assert times[:k] + times[k + 1 :] == [t0 + j * ts_ms for j in range(31) if j != k]
        return
    assert named(vehicle, "ilc_stop") == [(t0 + k * ts_ms + late_ms, 8.0)]
    assert [v for _, v in named(vehicle, "ilc_k")] == list(range(k))  # sample k never went out
    hold_t, hold_pos, hold_yaw = vehicle.targets[-1]  # the hover point, the current heading
    assert len(vehicle.targets) == k + 1 and hold_t == t0 + k * ts_ms + late_ms
    assert hold_pos == (0.0, 0.0, -10.0) and hold_yaw == pytest.approx(-42.0, abs=1e-4)
    assert any(f"stopped at sample {k}: missed" in text for _, _, text in vehicle.texts)
    assert not named(vehicle, "ilc_done")
    vehicle.named_floats.clear()
    vehicle.params["SCR_USER2"] = 1.0  # the record says so too
    script.advance_to(6000 + 50 * ts_ms)
    got = {n: v for _, n, v in vehicle.named_floats}
    assert got["ilc_n"] == float(k) and got["ilc_why"] == 8.0


def test_the_emulation_removes_a_script_that_breaks_the_firmware_rules(tmp_path):
    bad = tmp_path / "bad.lua"
    bad.write_text("local function u() return u, -5 end\nreturn u, 10\n")
    script = LuaScript(bad, ScriptVehicle())
    with pytest.raises(ScriptError, match="negative delay"):
        script.advance_to(100)
    busy = tmp_path / "busy.lua"
    busy.write_text("local function u() while true do end end\nreturn u, 10\n")
    script = LuaScript(busy, ScriptVehicle())
    with pytest.raises(ScriptError, match="exceeded time limit"):
        script.advance_to(100)
    wrong = tmp_path / "wrong.lua"
    wrong.write_text("vehicle:set_target_pos_NED(Vector3f(), true, 0)\nreturn nil\n")
    with pytest.raises(ScriptError, match="expected 7 arguments"):
        LuaScript(wrong, ScriptVehicle())
    guided_only = ScriptVehicle(mode=LOITER)
    ok = tmp_path / "ok.lua"
    ok.write_text(
        "local r = vehicle:set_target_pos_NED(Vector3f(), true, 0, false, 0, false, false)\n"
        "gcs:send_named_float('r', r and 1 or 0)\nreturn function() end, 1000\n"
    )
    LuaScript(ok, guided_only)
    assert guided_only.named_floats == [(0, "r", 0.0)] and guided_only.refused_targets == 1
    assert MODE_GUIDED == 4


def test_refuses_a_sample_time_the_guided_yaw_target_would_not_survive():
    vehicle = ScriptVehicle(time_ms=5000)
    vehicle.upload(encode_trial(headings(4), 3.0, 7))  # GUID_TIMEOUT is 3 s
    script = LuaScript(SCRIPT, vehicle)
    start(vehicle, script, 7, 6050)
    script.advance_to(7000)
    assert [v for _, v in named(vehicle, "ilc_rej")] == [5.0] and vehicle.targets == []
    vehicle.params["GUID_TIMEOUT"] = 5.0
    start(vehicle, script, 0, 7050)
    start(vehicle, script, 7, 7250)
    script.advance_to(8000)
    assert named(vehicle, "ilc_start") and len(vehicle.targets) == 1


def test_every_run_stays_under_half_the_firmware_instruction_budget(monkeypatch):
    # the emulation's bindings are Lua wrappers the firmware's C bindings do not count, so this
    # over-counts: the real runs have more margin still
    import sitl_mock.ap_scripting as emulation

    monkeypatch.setattr(emulation, "VM_I_COUNT", 5_000)
    vehicle, script = loaded(n=600)
    start(vehicle, script, 7, 6050)
    script.advance_to(6000 + 600 * TS_MS + 1000)
    assert named(vehicle, "ilc_done") and len(vehicle.targets) == 600


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 80),
    ts_ms=st.integers(5, 2999),
    start_ms=st.integers(5001, 9000),
    values=st.lists(st.floats(-720, 720), min_size=80, max_size=80),
)
def test_any_trial_is_commanded_exactly_on_its_schedule(n, ts_ms, start_ms, values):
    """Property: every sample k is commanded once, at t0 + k*Ts, with its float32 heading."""
    vehicle = ScriptVehicle(time_ms=5000)
    vehicle.upload(encode_trial(values[:n], ts_ms / 1000.0, 5))
    script = LuaScript(SCRIPT, vehicle)
    start(vehicle, script, 5, start_ms)
    script.advance_to(start_ms + 200 + n * ts_ms)
    ((t0, _),) = named(vehicle, "ilc_start")
    assert [t for t, _, _ in vehicle.targets] == [t0 + k * ts_ms for k in range(n)]
    assert [y for _, _, y in vehicle.targets] == [f32(wrap180(h)) for h in values[:n]]
    assert start_ms <= t0 <= start_ms + 100  # the next idle poll


def test_reports_its_yaw_and_sends_the_record_again_on_scr_user2():
    vehicle, script = loaded()
    start(vehicle, script, 7, 6050)
    script.advance_to(20_000)
    ((t0, _),) = named(vehicle, "ilc_start")
    live = named(vehicle, "ilc_y")
    assert [t for t, _ in live] == [t0 + TS_MS * k for k in range(31)]  # with each ilc_k
    vehicle.named_floats.clear()
    vehicle.params["SCR_USER2"] = float(65536 * 1 + 5 + 1)  # from sample 5
    script.advance_to(21_000)
    got = {n: v for _, n, v in vehicle.named_floats}
    assert got["ilc_rs"] == 7.0 and got["ilc_rse"] == 7.0
    assert got["ilc_t0h"] * 65536 + got["ilc_t0l"] == t0
    assert got["ilc_n"] == 31.0 and got["ilc_why"] == 0.0
    assert "c4" not in got and "y4" not in got
    for k in range(5, 31):
        assert got[f"c{k}"] == TS_MS * k and got[f"y{k}"] == live[k][1]
    assert vehicle.targets[-1][0] < 20_000  # re-sending commands nothing


def test_an_ask_during_a_reply_starts_a_new_reply_from_its_first_sample():
    """The ground station asks again when its wait for a reply ran out, perhaps while the
    script is still sending the last one (2 samples per 20 ms): the new ask is answered at the
    script's next run with a new reply from the sample it names (before, it was lost and the
    ground station waited out another reply's time before asking a third time)."""
    vehicle, script = loaded()
    start(vehicle, script, 7, 6050)
    script.advance_to(20_000)
    vehicle.named_floats.clear()
    vehicle.params["SCR_USER2"] = float(65536 * 1 + 0 + 1)  # all of it
    script.advance_to(20_150)  # the reply is under way, not done
    sent = [n for _, n, _ in vehicle.named_floats]
    assert sent.count("ilc_rs") == 1 and "ilc_rse" not in sent and "c30" not in sent
    cut = len(vehicle.named_floats)
    vehicle.params["SCR_USER2"] = float(65536 * 2 + 20 + 1)  # from sample 20
    script.advance_to(21_000)
    again = [(t, n) for t, n, _ in vehicle.named_floats[cut:] if n != "ilc_ver"]
    names = [n for _, n in again]
    assert names[0] == "ilc_rs" and names[-1] == "ilc_rse" and names.count("ilc_rs") == 1
    samples = [n for n in names if n[0] in "cy" and n[1:].isdigit()]
    assert samples[:2] == ["c20", "y20"] and samples[-2:] == ["c30", "y30"]
    assert again[0][0] - 20_150 <= 100  # at the script's next poll of the parameters


def test_no_record_is_sent_again_before_a_trial():
    vehicle, script = loaded()
    vehicle.params["SCR_USER2"] = 1.0
    script.advance_to(7000)
    assert not named(vehicle, "ilc_rs")
