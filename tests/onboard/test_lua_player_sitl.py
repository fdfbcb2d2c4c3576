"""The shipped Lua player inside `sitl-mock --autopilot ardupilot --lua-script` (lockstep, so
the vehicle clock only moves when the test steps it), driven over UDP with plain pymavlink:
upload as a mission after home, start by PARAM_SET SCR_USER1, reports and the heading target."""

from __future__ import annotations

import csv
import subprocess
import sys
from importlib.resources import files

import pytest

from gcs_ilc.onboard.protocol import encode_trial, wrap180
from tests.sitl.client import Client, download_mission, upload_mission

pytestmark = pytest.mark.sitl
pytest.importorskip("lupa")

SCRIPT = str(files("gcs_ilc.onboard") / "ilc_player.lua")
GUIDED, LOITER = 4, 5
ATT, LPOS, ESS = 30, 32, 245
N = 40


def headings():
    return [30.0 + 3.0 * k for k in range(N)]


def steps(c, n):
    for _ in range(n):
        c.mav.timesync_send(0, 1)  # lockstep: one --step-ms of vehicle time each
    return c.sync()


def named(msgs, name):
    return [m for m in msgs if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]


def set_param(c, name, value):
    c.mav.param_set_send(1, 1, name.encode(), value, 9)  # MAV_PARAM_TYPE_REAL32
    got = c.recv("PARAM_VALUE", timeout=3.0, cond=lambda m: m.param_id == name)
    assert got is not None and got.param_value == value


@pytest.fixture
def hovering(mock_factory):
    mock = mock_factory(
        "--autopilot", "ardupilot", "--lockstep", "--lua-script", SCRIPT,
        "--yaw-rate-limit-deg-s", "0",
    )  # fmt: skip
    c = Client(mock.port)
    assert c.hello() is not None
    for mid, us in ((ATT, 20000), (LPOS, 20000), (ESS, 100000)):
        assert c.command(511, mid, us).result == 0
    assert c.command(176, 1, GUIDED).result == 0
    assert c.command(400, 1).result == 0
    assert c.command(22, 0, 0, 0, 0, 0, 0, 5.0).result == 0
    msgs = steps(c, 80)
    assert [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"][-1] == 2
    yield mock, c
    c.close()


def upload(c, trial_id):
    items = [(0, 0, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)]  # seq 0: home (AP_Mission keeps its own)
    for seq, it in enumerate(encode_trial(headings(), 0.1, trial_id), start=1):
        p = (it["param1"], it["param2"], it["param3"], it["param4"])
        items.append((seq, 2, it["command"], 0, 1, *p, 0, 0, 0.0))
    assert upload_mission(c, items) == 0
    back = download_mission(c)
    assert [(m.command, m.param1, m.param2, m.param3, m.param4) for m in back[1:]] == [
        it[2:3] + it[5:9] for it in items[1:]
    ]


def test_the_script_flies_the_upload_on_the_vehicle_clock(hovering):
    mock, c = hovering
    msgs = steps(c, 15)
    assert named(msgs, "ilc_ver") and named(msgs, "ilc_ver")[-1].value == 1.0
    upload(c, 12)
    set_param(c, "SCR_USER1", 12.0)
    msgs = steps(c, N + 10)
    (start,) = named(msgs, "ilc_start")
    assert start.value == 12.0 and start.get_srcComponent() == 1
    sent = [m.time_boot_ms for m in named(msgs, "ilc_k")]
    assert [int(m.value) for m in named(msgs, "ilc_k")] == list(range(N))
    for k, t in enumerate(sent):  # the script runs at its due millisecond
        assert t == start.time_boot_ms + 100 * k
    assert named(msgs, "ilc_done") and not named(msgs, "ilc_stop")
    mock.stop()
    with open(mock.trace_path) as f:
        rows = [(int(r[0]), float(r[2])) for r in csv.reader(f)]
    checked = 0
    for t, target in rows:
        if sent[0] < t < sent[-1]:
            k = max(i for i in range(N) if sent[i] <= t)
            assert abs(wrap180(target - headings()[k])) < 1e-4, (t, k, target)
            checked += 1
    assert checked >= N - 2


def test_outside_guided_it_refuses_and_a_mode_change_stops_it(hovering):
    mock, c = hovering
    upload(c, 3)
    assert c.command(176, 1, LOITER).result == 0
    set_param(c, "SCR_USER1", 3.0)
    msgs = steps(c, 5)
    assert [m.value for m in named(msgs, "ilc_rej")] == [1.0]
    assert c.command(176, 1, GUIDED).result == 0
    set_param(c, "SCR_USER1", 3.0)  # unchanged for the script: no new start
    assert not named(steps(c, 5), "ilc_start")
    set_param(c, "SCR_USER1", 0.0)
    steps(c, 2)  # the script sees 0 (it polls every 100 ms) ...
    set_param(c, "SCR_USER1", 3.0)  # ... so 3 is a change again
    msgs = steps(c, 10)
    assert named(msgs, "ilc_start")
    assert c.command(176, 1, LOITER).result == 0
    msgs = steps(c, N)
    assert [m.value for m in named(msgs, "ilc_stop")] == [1.0]
    assert not named(msgs, "ilc_done")
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("ILC: stopped at sample") for t in texts)


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--autopilot", "px4", "--lua-script", SCRIPT], "expected with --autopilot ardupilot"),
        (["--autopilot", "ardupilot", "--lua-script", "/nonexistent.lua"], "expected a Lua file"),
    ],
)
def test_lua_script_option_refuses_bad_input_in_one_line(args, expected):
    out = subprocess.run(
        [sys.executable, "-m", "sitl_mock", "--port", "0", *args],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and expected in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
