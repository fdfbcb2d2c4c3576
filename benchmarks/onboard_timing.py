"""Timing of the onboard players (BENCHMARKS.md, "Onboard players").
Rerun: python benchmarks/onboard_timing.py [--samples N] [--sample-time-ms MS ...]

For each player, the per-sample command time on the vehicle clock and its deviation from the
schedule t0 + k * Ts (t0 = the start marker):
- lua-emulated: the shipped ilc_player.lua in a real Lua 5.3 against sitl_mock.ap_scripting
  (ArduPilot's scheduler semantics, script runs cost no vehicle time): the script's own error;
- lua in sitl-mock ardupilot: the same script inside `sitl-mock --autopilot ardupilot
  --lua-script` in real time (runs on the mock's 400 Hz loop), reports read over UDP
  (NAMED_VALUE_FLOAT ilc_k.time_boot_ms = the autopilot's millis() at the command);
- companion: `gcs-ilc onboard` as its own process between `sitl-mock --autopilot px4` (real
  time) and a pymavlink ground station on loopback; the stamps are the companion's send times
  mapped to the autopilot clock by TIMESYNC (NAMED_VALUE_FLOAT ilc_k.time_boot_ms).
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_ilc.onboard.protocol import encode_trial  # noqa: E402
from sitl_mock.ap_scripting import LuaScript, ScriptVehicle  # noqa: E402
from tests.onboard.companion_proc import CompanionProcess  # noqa: E402
from tests.sitl.client import Client, upload_mission  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402

SCRIPT = ROOT / "gcs_ilc" / "onboard" / "ilc_player.lua"
LOITER = 0x03040000


def headings(n):
    k = np.arange(n)
    return list(20.0 * np.sin(2 * np.pi * k / 50.0))


def stats(dev_ms):
    d = np.asarray(dev_ms, dtype=float)
    return {
        "n": len(d),
        "p50": float(np.percentile(d, 50)),
        "p99": float(np.percentile(d, 99)),
        "max": float(d.max()),
        "min": float(d.min()),
    }


def lua_emulated(n, ts_ms):
    v = ScriptVehicle(time_ms=1000)
    v.upload(encode_trial(headings(n), ts_ms / 1000.0, 9))
    s = LuaScript(SCRIPT, v)
    s.advance_to(2000)
    v.params["SCR_USER1"] = 9.0
    s.advance_to(2000 + (n + 20) * ts_ms)
    (t0,) = [t for t, name, _ in v.named_floats if name == "ilc_start"]
    sent = {int(val): t for t, name, val in v.named_floats if name == "ilc_k"}
    end = "ilc_done" if any(name == "ilc_done" for _, name, _ in v.named_floats) else "ilc_stop"
    return [sent[k] - (t0 + k * ts_ms) for k in sorted(sent)], end


def _wait(c, cond, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = c.recv(timeout=0.1, cond=cond)
        if m is not None:
            return m
    raise RuntimeError("timed out")


def _named(m, *names):
    return m.get_type() == "NAMED_VALUE_FLOAT" and m.name in names


def companion(n, ts_ms):
    mock = start_mock("--autopilot", "px4", "--yaw-rate-limit-deg-s", "0")
    comp = CompanionProcess(mock.port)
    c = Client(comp.port)
    try:
        assert c.hello(timeout=5.0) is not None
        assert c.command(511, 245, 100000).result == 0
        assert c.command(400, 1).result == 0
        assert c.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == 0
        _wait(c, lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 2, 10)
        _wait(c, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == LOITER, 10)
        items = encode_trial(headings(n), ts_ms / 1000.0, 11)
        args = [
            (i, 0, it["command"], 0, 1, it["param1"], it["param2"], it["param3"],
             it["param4"], 0, 0, 0.0)
            for i, it in enumerate(items)
        ]  # fmt: skip
        assert upload_mission(c, args, timeout_s=0.3, target=(1, 191)) == 0
        c.mav.command_long_send(1, 191, 31010, 0, 11, 0, 0, 0, 0, 0, 0)
        start = _wait(c, lambda m: _named(m, "ilc_start"), 5)
        sent = {}
        end = _wait_collect(c, sent, n * ts_ms / 1000.0 + 5)
        assert end in ("ilc_done", "ilc_stop"), f"no end of trial: {comp.stderr_text()}"
        t0 = start.time_boot_ms
        return [sent[k] - (t0 + k * ts_ms) for k in sorted(sent)], end
    finally:
        c.close()
        comp.cleanup()
        mock.cleanup()


def lua_personality(n, ts_ms):
    mock = start_mock(
        "--autopilot", "ardupilot", "--lua-script", str(SCRIPT), "--yaw-rate-limit-deg-s", "0"
    )
    c = Client(mock.port)
    try:
        assert c.hello(timeout=5.0) is not None
        assert c.command(511, 245, 100000).result == 0
        assert c.command(176, 1, 4).result == 0  # GUIDED
        assert c.command(400, 1).result == 0
        assert c.command(22, 0, 0, 0, 0, 0, 0, 5.0).result == 0
        _wait(c, lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 2, 20)
        items = [(0, 0, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)]  # seq 0: home
        for i, it in enumerate(encode_trial(headings(n), ts_ms / 1000.0, 13), start=1):
            p = (it["param1"], it["param2"], it["param3"], it["param4"])
            items.append((i, 2, it["command"], 0, 1, *p, 0, 0, 0.0))
        assert upload_mission(c, items, timeout_s=0.3) == 0
        c.mav.param_set_send(1, 1, b"SCR_USER1", 13.0, 9)
        start = _wait(c, lambda m: _named(m, "ilc_start"), 5)
        sent = {}
        end = _wait_collect(c, sent, n * ts_ms / 1000.0 + 5)
        t0 = start.time_boot_ms
        return [sent[k] - (t0 + k * ts_ms) for k in sorted(sent)], end
    finally:
        c.close()
        mock.cleanup()


def _wait_collect(c, sent, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = c.recv(timeout=0.1, cond=lambda m: _named(m, "ilc_k", "ilc_done", "ilc_stop"))
        if m is None:
            continue
        if m.name == "ilc_k":
            sent[int(m.value)] = m.time_boot_ms
        else:
            return m.name
    return "timeout"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=251)
    p.add_argument("--sample-time-ms", type=int, nargs="+", default=[100, 20])
    args = p.parse_args()
    print(f"# {platform.python_version()} on {platform.machine()}, {args.samples} samples")
    print("| player | Ts (ms) | samples sent | end | p50 (ms) | p99 (ms) | max (ms) | min (ms) |")
    print("|---|---|---|---|---|---|---|---|")
    for ts in args.sample_time_ms:
        players = (
            ("lua-emulated", lua_emulated),
            ("lua in sitl-mock ardupilot", lua_personality),
            ("companion", companion),
        )
        for name, fn in players:
            dev, end = fn(args.samples, ts)
            s = stats(dev)
            end = "done" if end == "ilc_done" else "stopped"
            print(
                f"| {name} | {ts} | {s['n']}/{args.samples} | {end} | {s['p50']:.1f} | "
                f"{s['p99']:.1f} | "
                f"{s['max']:.1f} | {s['min']:.1f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
