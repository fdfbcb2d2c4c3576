"""A Lua-player campaign flown twice in lockstep, once with the ground station's reader slowed
while it waits on the player: the same steps in every wait on the player, byte-identical
samples and the same decisions. In lockstep the player's clock moves only by the ground's
TIMESYNC steps, so how many of them a wait takes must follow the vehicle's reports, never how
fast this process reads them (it did: a wait stopped at the first drain after a step's answer
that held the report it waited for, so a late reader made it step more)."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.link.clock import VehicleClock
from gcs_ilc.link.connection import ConnectionService
from gcs_ilc.link.players import PlayerTransport
from tests.onboard.test_upload_players import SCRIPT, _fly, _mission
from tests.reliability.own_vehicle import no_listen_window
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

DECISIONS = ("trial", "valid", "reason", "error_norm", "law_terms", "converged", "law_updated")
READER_LAG_S = 0.01  # the reader thread descheduled just after a TIMESYNC answer, as under load
WAITS = ("_wait_player_version", "_player_wait")


class _PlayerWaits:
    """Counts the TIMESYNC requests (one vehicle step each, lockstep) of every wait on the
    player (its version at connect, its reports in a trial); with ``lag``, the reader thread
    pauses READER_LAG_S after handing over each TIMESYNC answer during those waits, so the
    reports that follow the answer in the same datagram reach the waiting code later. The rest
    of the campaign is left alone: only the players' waits are under test."""

    def __init__(self, monkeypatch):
        self.lag = False
        self.steps: list[tuple[str, int]] = []
        waiting: list[str] = []
        dispatch = ConnectionService._dispatch
        send_timesync = VehicleClock._send_timesync

        def lagging_dispatch(link, msg, kind):
            dispatch(link, msg, kind)
            if self.lag and waiting and kind == "TIMESYNC" and msg.tc1 != 0:
                time.sleep(READER_LAG_S)

        def counted_send_timesync(link, ts1_ns):
            if waiting and threading.current_thread() is threading.main_thread():
                name, n = self.steps[-1]
                self.steps[-1] = (name, n + 1)
            send_timesync(link, ts1_ns)

        def flagged(name, wait):
            def run(link, *args, **kwargs):
                waiting.append(name)
                self.steps.append((name, 0))
                try:
                    return wait(link, *args, **kwargs)
                finally:
                    waiting.pop()

            return run

        monkeypatch.setattr(ConnectionService, "_dispatch", lagging_dispatch)
        monkeypatch.setattr(VehicleClock, "_send_timesync", counted_send_timesync)
        for name in WAITS:
            monkeypatch.setattr(
                PlayerTransport, name, flagged(name, getattr(PlayerTransport, name))
            )


def _mocks(mission: Path, count: int) -> list:
    """``count`` lockstep ArduPilot mocks with the Lua player, started side by side (each
    boot is a few seconds of imports; a lockstep vehicle waits, unmoved, until flown)."""
    args = (
        "--lockstep", "--autopilot", "ardupilot", "--mission", str(mission),
        "--lua-script", SCRIPT,
    )  # fmt: skip
    with ThreadPoolExecutor(count) as pool:
        futures = [pool.submit(start_mock, *args, trace=False) for _ in range(count)]
    started = [f.result() for f in futures if f.exception() is None]
    if len(started) < count:
        for mock in started:
            mock.cleanup()
        raise next(f.exception() for f in futures if f.exception() is not None)
    return started


def _campaign(mock, mission: Path, out: Path) -> None:
    with mock, no_listen_window():
        rc = _fly(mission, mock.url_for_pymavlink, out, "vehicle.lockstep=true")
    assert rc == 0, mock.stderr_text()


def _trials(out: Path) -> list[tuple[dict, dict]]:
    """(trial json, npz arrays) of each trial, vehicle times relative to the trial's t0 (the
    takeoff before the first trial is not the players' and is left out of the comparison)."""
    trials = []
    for path in sorted((out / "trials").glob("*.npz")):
        meta = json.loads(path.with_suffix(".json").read_text())
        with np.load(path) as z:
            arrays = {k: z[k].copy() for k in z.files}
        arrays["vehicle_time_ms"] = arrays["vehicle_time_ms"] - meta["link"]["vehicle_t0_ms"]
        trials.append((meta, arrays))
    return trials


def test_lua_player_waits_take_the_same_steps_with_a_slow_reader(tmp_path, monkeypatch):
    pytest.importorskip("lupa")
    mission = _mission(tmp_path, 2, ", rest_samples: 30")
    mocks = _mocks(mission, 2)
    try:
        waits = _PlayerWaits(monkeypatch)
        _campaign(mocks[0], mission, tmp_path / "a")
        steps_a, waits.steps, waits.lag = waits.steps, [], True
        _campaign(mocks[1], mission, tmp_path / "b")
    finally:
        for mock in mocks:
            mock.cleanup()
    # connect, then per trial: the start and the flight (no re-send asked)
    assert [name for name, _ in steps_a] == ["_wait_player_version"] + 2 * ["_player_wait"] * 2
    assert waits.steps == steps_a

    a, b = _trials(tmp_path / "a"), _trials(tmp_path / "b")
    assert len(a) == len(b) == 2
    for (ja, za), (jb, zb) in zip(a, b, strict=True):
        assert ja["valid"] and ja["link"]["player"] == "lua", ja["reason"]
        assert {k: ja.get(k) for k in DECISIONS} == {k: jb.get(k) for k in DECISIONS}
        assert za.keys() == zb.keys()
        for k in za:
            assert za[k].tobytes() == zb[k].tobytes(), f"trial {ja['trial']}: {k} differs"
    # the vehicle time from one trial's start to the next (its flight, the rest, the upload)
    assert (
        b[1][0]["link"]["vehicle_t0_ms"] - b[0][0]["link"]["vehicle_t0_ms"]
        == a[1][0]["link"]["vehicle_t0_ms"] - a[0][0]["link"]["vehicle_t0_ms"]
    )
    with np.load(tmp_path / "a" / "state.npz") as sa, np.load(tmp_path / "b" / "state.npz") as sb:
        for k in sa.files:
            assert sa[k].tobytes() == sb[k].tobytes(), f"state.npz: {k} differs"
